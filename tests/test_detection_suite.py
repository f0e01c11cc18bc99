"""The fault-suite benchmark's machinery (bench/detection_suite.py) on tiny configurations, and an
end-to-end ``--quick`` run on the UR3 recording (which must be there: the test fails, not skips)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bench import detection as bench
from bench import detection_suite as suite
from bench.shared_data import UR3_COBOTOPS
from engine.datasets import SensorStream
from engine.faults import FAULT_SUITE, SensorProfile

UR3 = UR3_COBOTOPS


def synthetic(n=4000, sensors=4, seed=0, period=1.0) -> suite.Dataset:
    """A stream that alternates rest and movement every 100 readings, split half-way."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * period
    moving = (np.arange(n) // 100) % 2 == 1
    base = np.cumsum(np.where(moving[:, None], rng.normal(0, 1.0, (n, sensors)), 0.0), axis=0) * 0.1
    values = np.sin(base) + 0.01 * rng.normal(size=(n, sensors))
    stream = SensorStream(values, t, tuple(f"s{j}" for j in range(sensors)))
    return suite.recording_dataset("synthetic", stream, split=n // 2)


TINY = suite.SuiteConfig(onsets=2, fault_s=120.0, quick=True, snapshot_s=10.0, warmup_s=300.0, span_s=300.0,
                         window=5, pending_s=10.0, resolve_s=20.0)


def test_the_driver_injects_exactly_one_sensor_per_run():
    dataset = synthetic()
    values = dataset.stream.values
    profile = SensorProfile.estimate(values[:dataset.split])
    runs, plan = suite.plan_faults(TINY, dataset, profile)
    assert len(runs) == 2 * TINY.onsets * sum(len(TINY.magnitudes(c)) for c in FAULT_SUITE)
    assert {r.fault_class for r in runs} == set(FAULT_SUITE)
    for run in runs:
        faulty = run.faulty_readings(values, profile)
        healthy = values[run.onset:run.end]
        assert faulty.shape == healthy.shape
        changed = np.flatnonzero(np.any(~((faulty == healthy) | (np.isnan(faulty) & np.isnan(healthy))), axis=0))
        assert set(changed.tolist()) <= {run.sensor}, run
        if run.fault_class != "Spikes" and (run.fault_class != "Dropouts" or run.magnitude >= 0.5):
            assert changed.tolist() == [run.sensor], run
    # Paired design: every class and magnitude at the same onsets and sensors.
    assert {(r.onset, r.sensor) for r in runs} == set(zip([o for o, _ in plan["onsets"]], plan["sensors"]))
    assert {r.state for r in runs} == {"moving", "resting"}


SEEN: list[tuple[str, float]] = []


class Spy:
    """A detector recording every row it is shown (by its device time)."""

    name = "spy"

    def calibrate(self, times, values, baseline_step, rate, period_s):
        SEEN.extend(("calibrate", float(t)) for t in times)
        return {"rows": len(values)}

    def step(self, t, reading):
        SEEN.append(("step", float(t)))
        return []


def test_calibration_never_sees_evaluation_data():
    dataset = synthetic()
    steps = suite.detector_steps(TINY, dataset)
    assert steps.baseline_step <= TINY.max_baseline_fraction * dataset.split + steps.snapshot_every
    SEEN.clear()
    info = suite.calibrate_detector(Spy(), dataset, steps, TINY)
    times = dataset.stream.times
    calibration = [t for kind, t in SEEN if kind == "calibrate"]
    assert info["rows"] == dataset.split and max(calibration) == times[dataset.split - 1]
    profile = SensorProfile.estimate(dataset.stream.values[:dataset.split])
    runs, _ = suite.plan_faults(TINY, dataset, profile)
    assert min(r.onset for r in runs) > dataset.split
    SEEN.clear()
    suite.run_method(Spy(), dataset, runs[:3], profile, TINY)
    assert min(t for _, t in SEEN) == times[dataset.split]
    # The real methods: each records the row ranges it was fitted and calibrated on.
    for method in ("horde", "horde_td", "rolling", "pca", "adwin"):
        detector = suite.make_detector(method, TINY, dataset, steps)
        info = suite.calibrate_detector(detector, dataset, steps, TINY)
        assert info["calibrated_on_rows"] == [steps.baseline_step, dataset.split], method
        assert info.get("fitted_on_rows", [0, steps.baseline_step])[1] <= dataset.split
        if method == "horde":  # the calibrated policy is in force, with the baseline learned before it
            policy = detector.monitor.policy
            assert policy.detector.threshold == info["threshold"] and policy.detector.baseline is not None
            assert detector.monitor.pipeline.snapshot_every == steps.snapshot_every
        if method == "horde_td":  # fitted after the warm-up, thresholds on the rest of the calibration stretch
            assert info["fitted_on_rows"] == [steps.warmup_steps, steps.baseline_step]
            assert detector.residuals.fitted and np.all(np.isfinite(detector.residuals.thresholds))
            assert list(detector.residuals.thresholds) == [info["threshold"]["mean"], info["threshold"]["spread"]]


def test_horde_td_runs_on_the_service_horde_s_own_td_errors():
    """horde_td learns through the service's monitor (one learner: its TD errors feed the residuals),
    and runs the whole suite on a tiny configuration."""
    from dataclasses import replace

    dataset = synthetic()
    config = replace(TINY, methods=("horde_td",), td_window_s=30.0)
    steps = suite.detector_steps(config, dataset)
    detector = suite.make_detector("horde_td", config, dataset, steps)
    seen = []
    learn = detector.monitor.pipeline.learn
    detector.monitor.pipeline.learn = lambda t, values: seen.append(t) or learn(t, values)
    suite.calibrate_detector(detector, dataset, steps, config)
    assert len(seen) == dataset.split and detector.monitor.pipeline.steps == dataset.split - 1
    assert detector.residuals.window_s == 30.0 and detector.residuals.samples > 0
    result = suite.run_dataset(dataset, config, log=lambda message: None)
    scored = result["methods"]["horde_td"]
    assert set(scored["classes"]) == set(FAULT_SUITE)
    assert all(c["runs"] == 2 * TINY.onsets * 2 for c in scored["classes"].values())
    for raw in scored["raw_runs"]:
        assert all(alert["kind"] in ("rising", "falling") for alert in raw["fired"])


def test_horde_frozen_freezes_the_service_horde_at_the_baseline_and_calibrates_after_it():
    """horde_frozen: one learner (the service's, which keeps adapting); a copy of its weights frozen at
    baseline_step gives the residuals; level, scale and groups on the first half of the rest of the
    calibration stretch, thresholds on the second half; never an evaluation row."""
    from dataclasses import replace

    from app.monitoring.detection import monitor_for

    dataset = synthetic()
    config = replace(TINY, methods=("horde_frozen",), td_window_s=30.0, classes=("BiasStep", "StuckAtLast"))
    steps = suite.detector_steps(config, dataset)
    detector = suite.make_detector("horde_frozen", config, dataset, steps)
    info = suite.calibrate_detector(detector, dataset, steps, config)
    fit_end = steps.baseline_step + (dataset.split - steps.baseline_step) // 2
    assert info["frozen_at_row"] == steps.baseline_step
    assert info["fitted_on_rows"] == [steps.baseline_step, fit_end]
    assert info["calibrated_on_rows"] == [fit_end, dataset.split]
    residuals, pipeline = detector.residuals, detector.monitor.pipeline
    assert residuals.fitted and np.all(np.isfinite(residuals.thresholds))
    assert list(residuals.thresholds) == [info["threshold"]["mean"], info["threshold"]["spread"]]
    # W0 is the live Horde's weights after learning rows [0, baseline_step), and the live Horde moved on.
    reference = monitor_for(detector.sensors, suite.settings_for(config, steps), config.profile)
    for t, row in zip(dataset.stream.times[:steps.baseline_step], dataset.stream.values[:steps.baseline_step]):
        reference.learn(float(t), row)
    assert np.array_equal(residuals.weights, reference.pipeline.horde.weights)
    assert not np.array_equal(residuals.weights, pipeline.horde.weights)
    # Each residual is the frozen model's TD error on the reading's features and normalised values.
    previous = residuals.value(pipeline.last_active)
    row = dataset.split
    detector.step(dataset.stream.times[row], dataset.stream.values[row])
    cumulants = pipeline.normalise(dataset.stream.values[row])
    expected = cumulants + pipeline.horde.gamma * residuals.weights[pipeline.last_active].sum(axis=0) - previous
    assert np.allclose(residuals._errors[-1], expected, rtol=0, atol=1e-12)
    # The whole suite on a tiny configuration; firing alerts carry the residual kind.
    result = suite.run_dataset(dataset, config, log=lambda message: None)
    scored = result["methods"]["horde_frozen"]
    assert set(scored["classes"]) == {"BiasStep", "StuckAtLast"}
    for raw in scored["raw_runs"]:
        assert all(alert["kind"] in ("rising", "falling") for alert in raw["fired"])
        assert all(alert.get("residual_kind") in ("biased", "noisy", "flat") for alert in raw["fired"])
    assert "| BiasStep | horde_frozen |" in suite.markdown([result], config)


def test_the_false_alarm_upper_bound():
    zero = suite.false_alarm_rate(0, 10.0)
    assert zero["per_24h"] == 0.0
    assert zero["upper_95_per_24h"] == pytest.approx(3.0 / 10.0 * 24.0, rel=2e-3)
    assert suite.poisson_upper(0) == pytest.approx(-math.log(0.05))
    # Exact one-sided 95 % bounds (Garwood): 1 event -> 4.744, 5 -> 10.513.
    assert suite.poisson_upper(1) == pytest.approx(4.744, abs=2e-3)
    assert suite.poisson_upper(5) == pytest.approx(10.513, abs=2e-3)
    assert suite.false_alarm_rate(2, 48.0)["per_24h"] == pytest.approx(1.0)


def test_the_90_percent_magnitude_is_interpolated():
    assert suite.magnitude_at([1.0, 2.0, 4.0], [0.5, 0.8, 1.0]) == pytest.approx(3.0)
    assert suite.magnitude_at([1.0, 2.0], [0.95, 1.0]) == 1.0
    assert suite.magnitude_at([1.0, 2.0], [0.0, 0.5]) is None
    # A grid from mild to severe may decrease (StuckAtLast's dither): interpolated along the grid.
    assert suite.magnitude_at([1.0, 0.5, 0.0], [0.0, 0.8, 1.0]) == pytest.approx(0.25)


def test_attribution_counts_every_alert_until_the_fault_ends():
    names = ("a", "b", "c")
    run = {"fault_class": "StuckAtLast", "sensor": 1, "state": "moving", "fired": [
        {"kind": "falling", "sensors": ["a"], "t": 30.0},       # a wrong first alert
        {"kind": "rising", "sensors": ["b"], "t": 700.0},       # right, but after 10 min
        {"kind": "falling", "sensors": ["b"], "t": 800.0},      # right sensor, wrong kind
    ]}
    verdict = suite.judge_run(run, names, 600.0)
    assert verdict["detected"] is False and verdict["named"] is True
    assert (verdict["alerts"], verdict["correct"], verdict["kind_right"]) == (3, 2, 1)
    config = suite.SuiteConfig(classes=("StuckAtLast",), quick=True)
    grid = config.magnitudes("StuckAtLast")
    runs = [{**run, "magnitude": grid[0]},
            {"fault_class": "StuckAtLast", "sensor": 0, "magnitude": grid[1], "state": "resting",
             "fired": [{"kind": "rising", "sensors": ["a"], "t": 120.0}]}]
    dataset = suite.recording_dataset("abc", SensorStream(np.zeros((10, 3)), np.arange(10.0), names), split=5)
    scored = suite.score({"healthy_fired": 0, "runs": runs}, dataset, config, "horde", 1.0)["classes"]["StuckAtLast"]
    assert scored["attribution_precision"] == pytest.approx(3 / 4)
    assert scored["attribution_recall"] == 1.0 and scored["detected"] == 0.5
    assert scored["kind_accuracy"] == pytest.approx(2 / 3)
    assert scored["curve"] == [0.0, 1.0] and scored["delay_median_s"] == 120.0
    assert (scored["detected_moving"], scored["detected_resting"]) == (0.0, 1.0)


def test_a_quick_run_on_the_ur3_recording(tmp_path):
    assert UR3.exists(), f"the UR3 recording is missing: {UR3}"
    out = tmp_path / "suite"
    assert bench.main(["suite", "--quick", "--mpl-seeds", "--ur3", str(UR3), "--out", str(out)]) == 0
    text = (out / "results.md").read_text()
    assert "UR3 CobotOps" in text and "doi.org/10.24432/C5J891" in text
    for method in suite.METHODS:
        assert f"| {method} |" in text
    results = json.loads((out / "results.json").read_text())["results"]
    (ur3,) = results
    assert ur3["split"] == 2869 and ur3["sensors"] == 19
    assert set(ur3["methods"]) == set(suite.METHODS)
    for method, scored in ur3["methods"].items():
        assert set(scored["classes"]) == set(FAULT_SUITE)
        for c in scored["classes"].values():
            assert c["runs"] == 2 * 2 and len(c["curve"]) == 2
        assert ur3["calibration"][method]["calibrated_on_rows"][1] == 2869
    assert min(o for o, _ in ur3["plan"]["onsets"]) > 2869


def test_the_splits_by_gap_by_time_and_by_file():
    times = np.concatenate([np.arange(100.0), 5000.0 + np.arange(50.0), 12000.0 + np.arange(80.0)])
    stream = SensorStream(np.random.default_rng(0).normal(size=(230, 2)), times, ("a", "b"))
    assert suite.recording_dataset("gap", stream).split == 150  # the longest gap (6,951 s), not the first (4,901 s)
    assert suite.recording_dataset("hours", stream, split_hours=0.5).split == 100  # 1,800 s from the start
    calibration = SensorStream(np.zeros((40, 2)), np.arange(40.0), ("a", "b"))
    evaluation = SensorStream(np.ones((30, 2)), np.arange(30.0), ("a", "b"))
    dataset = suite.by_file_dataset("files", calibration, evaluation)
    assert dataset.split == 40 and dataset.n == 70
    assert np.all(np.diff(dataset.stream.times) > 0) and np.all(dataset.stream.values[40:] == 1.0)
    with pytest.raises(ValueError):
        suite.by_file_dataset("x", calibration, SensorStream(np.ones((3, 1)), np.arange(3.0), ("a",)))


def test_any_recording_with_any_number_of_sensors(tmp_path):
    dataset = synthetic(n=5000, sensors=3, seed=2)
    path = tmp_path / "rec.csv"
    rows = ["t;x;y;z"] + [f"{int(t)};" + ";".join(f"{v:.6f}".replace(".", ",") for v in row)
                          for t, row in zip(dataset.stream.times, dataset.stream.values)]
    path.write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    assert bench.main(["suite", "--quick", "--mpl-seeds", "--ur3", "none", "--data", str(path), "--split-hours", "0.7",
                       "--separator", ";", "--decimal", ",", "--time-column", "t", "--methods", "horde", "rolling",
                       "--classes", "StuckAtLast", "BrokenNoise", "--out", str(out)]) == 0
    (result,) = json.loads((out / "results.json").read_text())["results"]
    assert result["sensors"] == 3 and result["split"] == 2520 and set(result["methods"]) == {"horde", "rolling"}
    assert "| StuckAtLast | horde |" in (out / "results.md").read_text()


def test_a_recording_is_registered_with_its_calibration_range_and_a_span_of_headroom():
    values = np.array([[0.0, 10.0], [2.0, 10.0], [np.nan, 10.0], [1.0, 10.0]])
    low, high = suite.ranges_from(values)
    assert low.tolist() == [-2.0, 0.0] and high.tolist() == [4.0, 20.0]  # a constant sensor: |value| of room
    stream = SensorStream(np.vstack([values, [[50.0, 50.0]]]), np.arange(5.0), ("a", "b"))
    dataset = suite.recording_dataset("r", stream, split=4)  # the evaluation row is not looked at
    assert dataset.ranges[0].tolist() == [-2.0, 0.0] and dataset.ranges[1].tolist() == [4.0, 20.0]
