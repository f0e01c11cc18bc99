"""`hordewatch reproduce --tiny --data <the UR3 file>`: the paper's experiments on a real arm.

The UR3 CobotOps recording (../shared/data/ur3-cobotops/, CC BY 4.0; read in place, never copied)
is not the MPL: 19 sensors at about 1 s, two sessions 5 h 14 min apart, missing values. The
faults go into the UR3's elbow (joint J2: current, speed, temperature), the gaps start new
episodes (and cut the returns) instead of being learned across, and the claims the recording
cannot test are inconclusive, saying why. ``--tiny`` thins the recording to its 2.65 s step
(2,469 readings): about 10 s.
"""

import json

import numpy as np
import pytest

from bench.shared_data import UR3_COBOTOPS
from engine.datasets import find_gaps
from engine.paper.cli import main
from engine.paper.experiments import TINY, source
from engine.paper.runs import GAMMA
from engine.paper.streams import fault_group, load_stream, segment_returns
from engine.paper.verdicts import VERDICTS

DIALECT = ["--separator", ";", "--decimal", ",", "--time-column", "Timestamp", "--time-format", "iso",
           "--ignore", "Num,cycle,Robot_ProtectiveStop,grip_lost"]
ELBOW = ["Current_J2", "Speed_J2", "Temperature_J2"]
FIVE_HOURS = 5 * 3600.0


@pytest.fixture(scope="module")
def ur3_run(tmp_path_factory):
    assert UR3_COBOTOPS.is_file(), f"the UR3 recording is missing: {UR3_COBOTOPS} (see bench/shared_data.py)"
    out = tmp_path_factory.mktemp("reproduce-ur3")
    assert main(["--tiny", "--data", str(UR3_COBOTOPS), *DIALECT, "--workers", "1", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def results(ur3_run):
    return json.loads((ur3_run / "results.json").read_text())


def test_the_faults_go_into_the_ur3_elbow_and_the_report_names_them(results, ur3_run):
    group = results["recording"]["fault_group"]
    assert group["names"] == ELBOW and group["label"] == "elbow (J2)"
    assert [results["sensor_names"][i] for i in results["elbow"]] == ELBOW
    assert results["normalisation"]["elbow_names"] == ELBOW
    assert results["normalisation"]["units"] == ["A", "rad/s", "°C"]
    markdown = (ur3_run / "report.md").read_text()
    assert "**Faults injected into the elbow (J2)**: Current_J2, Speed_J2, Temperature_J2" in markdown
    assert "Faults injected into the elbow (J2)" in (ur3_run / "report.html").read_text()
    # The faulty streams really are faulty in those three columns and only there.
    healthy = load_stream(source(TINY, results["config"]["data"], 0))
    broken = load_stream(source(TINY, results["config"]["data"], 0, "broken"))
    changed = np.flatnonzero((healthy.values != broken.values).any(axis=0)).tolist()
    assert sorted(healthy.sensor_names[i] for i in changed) == sorted(ELBOW)


def test_nothing_assumes_the_mpl(results, ur3_run):
    recording = results["recording"]
    assert recording["kind"] == "csv" and recording["n_sensors"] == 19 and len(results["sensor_names"]) == 19
    # --tiny thins the recording to its coarse step in device seconds (2.65 s: every third reading at 1.005 s)
    assert 2.65 <= results["config"]["step_s"] < 3.1 and recording["sample_period_s"] == results["config"]["step_s"]
    assert 2400 < results["config"]["n_steps"] < 2500
    assert recording["horizon_seconds"] == pytest.approx(10 * recording["sample_period_s"])
    assert [p["name"].split(" (")[0] for p in results["periods"]] == ["stretch 1", "stretch 2", "stretch 3"]
    assert recording["snapshot_labels"][1] == "after a third of the readings"
    rows = results["findings"] + results["variant_findings"]
    claims = " ".join(row["claim"] for row in rows)
    assert "104" not in claims and "108" not in claims and "the other 16" in claims
    assert all("Stuck elbow (J2)" in row["claim"] or "Broken elbow (J2)" in row["claim"]
               for row in rows if "tuck" in row["claim"].split(":")[0] or "roken" in row["claim"].split(":")[0])
    markdown = (ur3_run / "report.md").read_text()
    assert markdown.startswith("# hordewatch reproduce: TIDBD on a recording") and "on the 16 working sensors" in markdown


def test_the_gap_is_a_new_episode_not_hours_of_a_robot_holding_still(results):
    recording = results["recording"]
    gaps = recording["gaps"]
    assert len(gaps) == 2 and gaps[1]["seconds"] > FIVE_HOURS and 30 < gaps[0]["seconds"] < 32
    # every run of every experiment started exactly one new episode per gap (none learned across it)
    for experiment in ("experiment1", "experiment2", "experiment3", "experiment2_relative"):
        for learner in ("td", "tidbd"):
            assert results[experiment][learner]["episodes_at_gaps"] == [2] * len(
                results[experiment][learner]["seconds_per_step"])
    # nothing is filled into the gap: no reading lies inside it, and the learned time is the readings'
    stream = load_stream(source(TINY, results["config"]["data"], 0))
    inside = (stream.times > stream.times[0] + gaps[1]["t_before"] + 1e-6) & (
        stream.times < stream.times[0] + gaps[1]["t_before"] + gaps[1]["seconds"] - 1e-6)
    assert not inside.any()
    assert recording["learned_seconds"] < 3 * 3600 < recording["device_seconds"]
    assert [g.index for g in find_gaps(stream.times)] == [g["index"] for g in gaps]
    # no return crosses the gap: the reading before it has return 0, the one after starts afresh
    returns = segment_returns(source(TINY, results["config"]["data"], 0), stream, GAMMA)
    for gap in gaps:
        assert np.all(returns[gap["index"] - 1] == 0.0) and np.any(returns[gap["index"]] != 0.0)
    # and no period spans a gap
    starts = {g["index"] for g in gaps}
    assert all(not any(p["start"] < s < p["stop"] for s in starts) for p in results["periods"])


def test_a_verdict_for_every_claim_and_inconclusive_where_the_recording_cannot_test_it(results, ur3_run):
    rows = results["findings"]
    assert len(rows) >= 30 and all(row["verdict"] in VERDICTS for row in rows + results["variant_findings"])
    periodic = [row for row in rows if "rest 1" in row["claim"] or "rest 3" in row["claim"]
                or "movements 1, 2, 3" in row["claim"]]
    assert len(periodic) == 6  # three claims x two RMSEs, none silently dropped
    assert all(row["verdict"] == "inconclusive" and row["basis"].startswith("not testable on this recording")
               for row in periodic)
    trial_rows = [row for row in rows if "trial" in row["basis"] and "time blocks" not in row["basis"]]
    assert trial_rows and all("of one recording" in row["basis"] for row in trial_rows)
    for name in ("report.md", "report.html"):
        assert "SMOKE TEST" in (ur3_run / name).read_text()


def test_fault_sensors_can_be_named_and_a_wrong_name_is_refused(tmp_path):
    names = ["Current_J0", "Temperature_T0", "Current_J1", "Speed_J1"]
    assert fault_group(names)["label"] == "first four columns"  # said so, not silently the MPL's elbow
    assert fault_group(names, ["Speed_J1"])["indices"] == [3]
    with pytest.raises(SystemExit, match="no sensor named 'Speed_J9'"):
        main(["--tiny", "--data", str(UR3_COBOTOPS), *DIALECT, "--fault-sensors", "Speed_J9",
              "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--fault-sensors is for a recording"):
        main(["--tiny", "--fault-sensors", "elbow_load", "--out", str(tmp_path)])
