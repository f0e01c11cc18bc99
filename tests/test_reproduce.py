"""`hordewatch reproduce --tiny`: every file is written and the numbers have the right shapes."""

import json
import re

import numpy as np
import pytest

from engine.datasets import write_csv
from engine.paper.cli import main
from engine.paper.experiments import TINY, source
from engine.paper.runs import task_pipeline
from engine.paper.streams import load_stream, stream_ranges
from engine.paper.verdicts import VERDICTS
from engine.mpl import MPLSession, SENSOR_GROUPS


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["--tiny", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def results(tiny_run):
    return json.loads((tiny_run / "results.json").read_text())


def test_all_files_exist(tiny_run):
    for name in ("report.html", "report.md", "results.json"):
        assert (tiny_run / name).stat().st_size > 0
    assert list((tiny_run / "runs").glob("*.npz"))


def test_html_is_self_contained(tiny_run):
    html = (tiny_run / "report.html").read_text()
    assert re.findall(r"<script[^>]*>", html)[0] == '<script type="text/javascript">'  # plotly.js inline
    assert not re.findall(r"<script[^>]*\bsrc=", html) and not re.findall(r"<link[^>]*\bhref=", html)
    assert len(html) > 3_000_000  # plotly.js itself is in the page
    assert "Plotly.newPlot" in html and html.count("class=\"plotly-graph-div\"") >= 4


def test_sweep_shapes(results):
    sweep = results["sweep"]
    assert len(sweep["settings"]) == len(TINY.prototypes) * len(TINY.etas)
    for setting in sweep["settings"]:
        assert len(setting["td_paper"]) == len(setting["td_normalised"]) == len(TINY.alpha_factors)
    assert len(sweep["td_alpha_factor_per_gvf"]) == 108
    assert set(sweep["td_alpha_factor_per_gvf"]) <= set(TINY.alpha_factors)


def test_trials_have_one_value_per_trial_and_period(results):
    periods = [p["name"] for p in results["periods"]]
    assert periods == ["rest 1", "movement 1", "rest 2", "movement 2", "rest 3", "movement 3"]
    for learner in ("td", "tidbd"):
        errors = results["experiment1"][learner]["all"]
        assert len(errors["paper_mean"]) == TINY.n_trials
        assert list(errors["paper_per_period"]) == periods
        assert all(len(v) == TINY.n_trials for v in errors["normalised_per_period"].values())
        for fault in ("experiment2", "experiment3"):
            assert len(results[fault][learner]["working"]["paper_mean"]) == TINY.fault_trials
            assert len(results["comparison"][fault][learner]["working"]["paper_mean"]) == TINY.n_variant_trials
        assert len(results["experiment2_relative"][learner]["working"]["paper_mean"]) == TINY.n_variant_trials
        assert len(results["experiment1"][learner]["per_step_mean"]["paper"]) == results["config"]["n_steps"]


def test_step_size_snapshots(results):
    tidbd = results["experiment1"]["tidbd"]
    assert len(tidbd["snapshots"]) == TINY.n_trials and len(tidbd["snapshots"][0]) == 4
    bins = tidbd["bins"]
    first, last = tidbd["snapshots"][0][0], tidbd["snapshots"][0][-1]
    n_features = max(TINY.prototypes)
    assert sum(first["all"]["hist_never"]) == 108 * n_features  # nothing updated at initialisation
    assert sum(last["all"]["hist_updated"]) + sum(last["all"]["hist_never"]) == 108 * n_features
    assert sum(last["elbow"]["hist_updated"]) + sum(last["elbow"]["hist_never"]) == 4 * n_features
    assert len(last["all"]["hist_updated"]) == len(bins) - 1
    assert first["all"]["min"] == pytest.approx(first["all"]["max"])  # one initial step size


def test_sensitivity_curves(results):
    curves = results["experiment4"]["curves"]
    assert set(curves) == {"td"} | {f"tidbd theta={theta:g}" for theta in TINY.thetas}
    for curve in curves.values():
        assert len(curve["paper"]) == len(curve["normalised"]) == len(TINY.sensitivity_factors)
        assert np.all(np.isfinite(curve["normalised"]))


def test_sensitivity_curves_are_accumulated(results):
    curves = results["experiment4"]["curves"]
    for curve in curves.values():
        assert len(curve["paper_accumulated"]) == len(TINY.sensitivity_factors)
        # the accumulated RMSE is the mean over steps times the steps counted (NaN steps aside)
        assert curve["normalised_accumulated"][0] == pytest.approx(curve["normalised"][0] * results["config"]["n_steps"],
                                                                   rel=0.01)


def test_findings_carry_intervals_and_three_way_verdicts(results, tiny_run):
    rows = results["findings"]
    assert len(rows) >= 20
    fields = {"claim", "paper", "ours", "statistic", "estimate", "interval", "region", "basis", "verdict"}
    assert all(set(row) == fields for row in rows + results["variant_findings"])
    assert all(row["verdict"] in VERDICTS for row in rows)
    with_interval = [row for row in rows if row["interval"] is not None]
    assert len(with_interval) >= 15
    assert all(low <= high for low, high in (row["interval"] for row in with_interval))
    assert any("trials" in row["basis"] for row in rows) and any("time blocks" in row["basis"] for row in rows)
    tags = {row["claim"].rsplit("[", 1)[-1] for row in results["variant_findings"]}
    assert any("per-stream" in tag for tag in tags) and any("relative to the range" in tag for tag in tags)
    markdown = (tiny_run / "report.md").read_text()
    assert "| claim of the paper | paper | ours | statistic [95 % interval] | holds if | basis | verdict |" in markdown


def test_tiny_is_a_smoke_test_whose_verdicts_are_not_counted(results, tiny_run, capsys):
    assert results["smoke_test"] is True
    for name in ("report.md", "report.html"):
        text = (tiny_run / name).read_text()
        assert "SMOKE TEST" in text and "claims tested hold" not in text
    assert main(["--tiny", "--out", str(tiny_run)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("SMOKE TEST") and "claims tested hold" not in printed


def test_the_verdicts_are_deterministic(results, tiny_run):
    from engine.paper.findings import findings

    again = json.loads(json.dumps(findings(results)))  # the intervals are seeded
    assert [row["interval"] for row in again] == [row["interval"] for row in results["findings"]]


def test_the_report_says_which_normalisation_and_counts_the_clipped_readings(results, tiny_run):
    summary = results["normalisation"]
    assert (summary["name"], summary["comparison"]) == ("healthy-range", "per-stream")
    clipped = summary["clipped"]
    n = results["config"]["n_steps"]
    assert sum(clipped["broken"]["healthy-range"]) > 3 * n  # N(0, 10) lies almost wholly outside the ranges
    assert sum(clipped["stuck-relative"]["healthy-range"]) == 0  # mid-range, 0.5 % noise: never clipped
    assert all(count <= 1 for count in clipped["stuck"]["per-stream"])  # only the own maximum, mapped below 1
    markdown = (tiny_run / "report.md").read_text()
    assert "## Normalisation of the faulty streams" in markdown and "N(1, 0.5) inside the healthy range" in markdown


@pytest.mark.parametrize("normalisation", ["healthy-range", "per-stream"])
def test_stuck_and_broken_coder_inputs(normalisation):
    """Under the default (fixed ranges) the paper's stuck and broken elbows are different inputs to the
    coder; normalised per stream they are the same (to rounding) and code to the same features."""
    inputs, features = {}, {}
    for fault in ("stuck", "broken"):
        described = source(TINY, None, 0, fault, normalisation)
        stream = load_stream(described)
        pipeline = task_pipeline(stream_ranges(described, stream), {"n": 300, "eta": 0.05, "seed": 0},
                                 stream.sensor_names)
        inputs[fault] = pipeline.normalise(stream.values)
        features[fault] = pipeline.coder.encode_batch(inputs[fault])
    elbow = list(SENSOR_GROUPS["elbow"])
    difference = np.abs(inputs["stuck"] - inputs["broken"])
    assert difference[:, [i for i in range(108) if i not in elbow]].max() == 0.0  # the healthy sensors agree
    if normalisation == "healthy-range":
        assert difference[:, elbow].mean() > 0.1 and np.mean(difference[:, elbow] > 0.01) > 0.25
        assert not np.array_equal(features["stuck"], features["broken"])
    else:
        assert difference.max() < 1e-12
        assert np.array_equal(features["stuck"], features["broken"])


def test_rerun_resumes_without_redoing_runs(tiny_run, results, capsys):
    runs = sorted((tiny_run / "runs").glob("*.npz"))
    stamps = [path.stat().st_mtime_ns for path in runs]
    assert main(["--tiny", "--out", str(tiny_run)]) == 0
    assert "0 already done" not in capsys.readouterr().err
    assert [path.stat().st_mtime_ns for path in sorted((tiny_run / "runs").glob("*.npz"))] == stamps
    again = json.loads((tiny_run / "results.json").read_text())
    assert again["experiment1"]["tidbd"]["all"] == results["experiment1"]["tidbd"]["all"]


def test_reproduce_on_a_csv_file(tmp_path):
    stream = MPLSession(duration_s=1800.0, step_s=TINY.step_s, seed=0).generate()
    data = tmp_path / "session.csv"
    write_csv(data, stream)
    out = tmp_path / "out"
    assert main(["--tiny", "--data", str(data), "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["config"]["data"] == str(data)
    assert [p["name"] for p in results["periods"]][0] == "rest 1"


def _engine_imports():
    """Every import (module- or function-level) of each core engine module, by module."""
    import ast
    from pathlib import Path

    imports = {}
    for path in sorted((Path(__file__).parent.parent / "engine").glob("*.py")):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names.add(node.module)
        imports["engine" if path.stem == "__init__" else f"engine.{path.stem}"] = names
    return imports


def test_core_engine_imports_nothing_but_numpy_numba_and_the_stdlib():
    import sys

    from tests.test_imports import CORE_ENGINE_ALLOWED  # the one list (llvmlite: numba's code generator)

    allowed = set(sys.stdlib_module_names) | CORE_ENGINE_ALLOWED | {"engine"}
    imports = _engine_imports()
    assert {(module, name) for module, names in imports.items() for name in names
            if name.split(".")[0] not in allowed or name.startswith("engine.paper")} == set()
    graph = {module: {name for name in names if name.startswith("engine.")} for module, names in imports.items()}

    def reaches(start, target, seen):
        return any(dep == target or (dep not in seen and not seen.add(dep) and reaches(dep, target, seen))
                   for dep in graph.get(start, ()))

    assert [module for module in graph if reaches(module, module, set())] == []  # no import cycle


def test_importing_the_engine_loads_neither_the_paper_nor_plotly():
    import subprocess
    import sys

    code = "import sys, engine; print(sorted(m for m in sys.modules if m.startswith(('plotly', 'engine.paper'))))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "[]\n"
