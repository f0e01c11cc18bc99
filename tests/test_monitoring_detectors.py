"""HordeMonitor with its TD-error residuals and reading checks, on the real UR3 recording: a stuck
sensor gives "stuck" naming it, a noisy one "noisy", the healthy rest of the recording, across its
5-hour gap and with its missing values, gives no condition at all; the state round trip (through JSON)
continues bit for bit; an old policy-only state loads.

The device is registered as a user would from its first session only: each sensor's minimum and
maximum there, widened by that span on each side (``bench.detection_suite.ranges_from``; the joint
temperatures rose by their whole span during that session and were still rising)."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from bench.shared_data import UR3_COBOTOPS
from bench.detection_suite import ranges_from
from engine.alerting import ALERT_KINDS, AlertBook
from engine.datasets import CsvDialect, read_csv
from engine.detection import StepSizeDivergence
from engine.monitoring import MONITOR_KINDS, BaselinePolicy, HordeMonitor, checks_for, residuals_for
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile

UR3_DIALECT = CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso",
                         ignore=("Num", "cycle", "Robot_ProtectiveStop", "grip_lost"))
WARMUP, SPAN, EVERY = 900, 600, 26  # readings (1 Hz): 15 min warm-up, 10 min healthy sample
#: Readings learned before the tests start: the baseline at ~1,500, the residuals' 600 s of
#: calibration after it (HordeMonitor's default residual_calibration_s), all in the first session.
CALIBRATED = 2200


def build(names, low, high, profile=None) -> HordeMonitor:
    pipeline = HordePipeline(low, high, profile or EngineProfile(), names, snapshot_every=EVERY, max_gap_s=60.0)
    policy = BaselinePolicy(names, StepSizeDivergence(window=10, threshold=7.96), WARMUP, SPAN)
    return HordeMonitor(pipeline, policy, residuals_for(pipeline), checks_for(pipeline))


@pytest.fixture(scope="module")
def ur3():
    assert UR3_COBOTOPS.exists(), f"the UR3 recording is missing: {UR3_COBOTOPS}"
    stream = read_csv(UR3_COBOTOPS, UR3_DIALECT)
    split = int(np.argmax(np.diff(stream.times))) + 1
    # registered ranges: what a user would declare from the first session (its readings, with room)
    low, high = ranges_from(stream.values[:split])
    return stream, split, low, high


@pytest.fixture(scope="module")
def calibrated(ur3):
    """A monitor that has learned the first 2,200 readings (its baseline at reading ~1,500, the
    residuals calibrated 600 s later)."""
    stream, split, low, high = ur3
    monitor = build(list(stream.sensor_names), low, high)
    for k in range(1560):  # the baseline at the first snapshot after step 1,500
        monitor.learn(stream.times[k], stream.values[k])
    status = monitor.detector_status()
    assert status["step_size"]["calibrated"] and status["checks"]["calibrated"], status
    assert not status["residuals"]["calibrated"] and "calibrating the thresholds" in status["residuals"]["reason"]
    for k in range(1560, CALIBRATED):
        monitor.learn(stream.times[k], stream.values[k])
    status = monitor.detector_status()
    assert all(status[name]["calibrated"] for name in ("step_size", "residuals", "checks")), status
    assert status["residuals"]["extended_s"] >= 600.0 and "after it" in status["residuals"]["sample"]
    return monitor


def stream_into(monitor, times, values, book=None):
    book = book or AlertBook(pending_seconds=60.0, resolve_seconds=120.0)
    judged = []
    for t, row in zip(times, values):
        reading = monitor.learn(t, row)
        if reading.conditions is not None:
            judged.append(reading.conditions)
            book.observe(reading.conditions, MONITOR_KINDS, float(t))
    return book, judged


def firing(book):
    return sorted({(tr.kind, tr.sensors) for tr in book.transitions if tr.new_state == "firing"})


def test_monitor_kinds_are_alert_kinds():
    assert MONITOR_KINDS <= set(ALERT_KINDS)
    assert MONITOR_KINDS == {"rising", "falling", "biased", "noisy", "flat", "stuck", "missing", "out_of_range"}


def test_a_stuck_sensor_gives_stuck_naming_it(ur3, calibrated):
    stream, split, _, _ = ur3
    monitor = copy.deepcopy(calibrated)
    rows = slice(CALIBRATED, CALIBRATED + 400)
    values = stream.values[rows].copy()
    j = list(stream.sensor_names).index("Current_J2")
    values[:, j] = values[0, j]  # stuck at its last value, exactly
    book, judged = stream_into(monitor, stream.times[rows], values)
    stuck = [c for conditions in judged for c in conditions if c.kind == "stuck"]
    assert stuck and {c.sensors for c in stuck} == {("Current_J2",)}
    assert ("stuck", ("Current_J2",)) in firing(book)
    assert stuck[0].evidence.startswith(f"Current_J2 constant at {values[0, j]:.4g} for 3.")
    assert "step-size statistic" in stuck[0].evidence


def test_a_noisy_sensor_gives_noisy_naming_it(ur3, calibrated):
    stream, split, low, high = ur3
    monitor = copy.deepcopy(calibrated)
    rows = slice(CALIBRATED, CALIBRATED + 300)
    values = stream.values[rows].copy()
    j = list(stream.sensor_names).index("Current_J2")
    noise = np.random.default_rng(0).normal(0.0, 0.3 * (high[j] - low[j]), values.shape[0])
    values[:, j] = np.clip(values[:, j] + noise, low[j], high[j])  # heavy noise, inside its range
    book, judged = stream_into(monitor, stream.times[rows], values)
    assert ("noisy", ("Current_J2",)) in firing(book), firing(book)
    noisy = next(c for conditions in judged for c in conditions if c.kind == "noisy")
    assert "x its healthy level" in noisy.evidence and "healthy standard deviations" in noisy.evidence


def test_the_healthy_rest_of_the_recording_across_the_gap_gives_no_condition_at_all(ur3, calibrated):
    stream, split, _, _ = ur3
    monitor = copy.deepcopy(calibrated)
    rows = slice(CALIBRATED, stream.n_steps)  # the rest of the first session, the 5 h 14 min gap, the second
    values = stream.values[rows].copy()
    assert np.isnan(values).any()
    values[300:310, 3] = np.nan  # and ten more seconds of one sensor missing
    gaps_before = monitor.pipeline.gaps
    book, judged = stream_into(monitor, stream.times[rows], values)
    assert monitor.pipeline.gaps > gaps_before
    assert len(judged) > 150  # every snapshot was judged
    # No condition at all (not even one that would clear before the pending time), so no alert.
    assert [c for conditions in judged for c in conditions] == []
    assert book.transitions == []


def test_state_round_trip_continues_bit_for_bit(ur3, calibrated):
    stream, split, low, high = ur3
    monitor = copy.deepcopy(calibrated)
    rows = slice(CALIBRATED, CALIBRATED + 300)
    values = stream.values[rows].copy()
    values[150:, 0] = values[150, 0]
    for t, row in zip(stream.times[CALIBRATED:CALIBRATED + 100], values[:100]):
        monitor.learn(t, row)
    state = json.loads(json.dumps(monitor.state_dict(), allow_nan=False))  # what a checkpoint stores
    restored = build(list(stream.sensor_names), low, high)
    restored.pipeline.load_learning_state(monitor.pipeline.horde.state_dict(), monitor.pipeline.last_active,
                                          monitor.pipeline.stream_state())
    restored.load_state_dict(state)
    assert restored.detector_status() == monitor.detector_status()
    for t, row in zip(stream.times[CALIBRATED + 100:CALIBRATED + 300], values[100:]):
        a, b = monitor.learn(t, row), restored.learn(t, row)
        assert a.conditions == b.conditions
    assert json.dumps(monitor.state_dict()) == json.dumps(restored.state_dict())


def test_an_old_policy_only_state_loads_and_the_new_detectors_calibrate_one_span_later(ur3, calibrated):
    stream, split, low, high = ur3
    monitor = copy.deepcopy(calibrated)
    old = build(list(stream.sensor_names), low, high)
    old.pipeline.load_learning_state(monitor.pipeline.horde.state_dict(), monitor.pipeline.last_active,
                                     monitor.pipeline.stream_state())
    old.load_state_dict(json.loads(json.dumps(monitor.policy.state_dict())))
    status = old.detector_status()
    assert status["step_size"]["calibrated"] and not status["residuals"]["calibrated"]
    assert "predates" in status["residuals"]["reason"]
    end = CALIBRATED + SPAN + 2 * EVERY
    for t, row in zip(stream.times[CALIBRATED:end], stream.values[CALIBRATED:end]):
        old.learn(t, row)
    status = old.detector_status()
    assert status["checks"]["calibrated"], status
    assert not status["residuals"]["calibrated"] and "calibrating the thresholds" in status["residuals"]["reason"]
    for t, row in zip(stream.times[end:split + 1200], stream.values[end:split + 1200]):  # across the gap
        old.learn(t, row)
    status = old.detector_status()
    assert status["residuals"]["calibrated"] and status["residuals"]["extended_s"] >= 600.0, status


def test_reset_forgets_and_capture_fits_every_detector(ur3, calibrated):
    stream, split, _, _ = ur3
    monitor = copy.deepcopy(calibrated)
    monitor.reset(monitor.pipeline.steps)
    status = monitor.detector_status()
    assert not any(status[name]["calibrated"] for name in ("step_size", "residuals", "checks"))
    log_means = []
    for t, row in zip(stream.times[CALIBRATED:CALIBRATED + 400], stream.values[CALIBRATED:CALIBRATED + 400]):
        reading = monitor.learn(t, row)
        if reading.observation is not None:
            log_means.append(reading.observation.log_means)
    monitor.capture(np.array(log_means))
    status = monitor.detector_status()
    assert status["step_size"]["calibrated"] and status["checks"]["calibrated"], status
    assert status["residuals"]["sample"] == "a capture on request"
    assert not status["residuals"]["calibrated"] and "calibrating the thresholds" in status["residuals"]["reason"]
    for t, row in zip(stream.times[CALIBRATED + 400:split + 1200], stream.values[CALIBRATED + 400:split + 1200]):
        monitor.learn(t, row)
    status = monitor.detector_status()
    assert status["residuals"]["calibrated"], status
    assert status["residuals"]["sample"].startswith("a capture on request and ")


def test_too_short_a_healthy_span_says_why():
    names = ["a", "b", "c", "d"]
    pipeline = HordePipeline([0.0] * 4, [1.0] * 4, EngineProfile(prototypes=200), names, snapshot_every=10)
    policy = BaselinePolicy(names, StepSizeDivergence(window=2, threshold=6.0), warmup_steps=20, span_steps=40)
    monitor = HordeMonitor(pipeline, policy, residuals_for(pipeline, window_s=600.0), checks_for(pipeline))
    assert "warming up" in monitor.detector_status()["step_size"]["reason"]
    rng = np.random.default_rng(0)
    for k in range(80):
        monitor.learn(float(k), rng.uniform(0.2, 0.8, 4))
    status = monitor.detector_status()
    assert status["step_size"]["calibrated"] and status["checks"]["calibrated"]
    assert not status["residuals"]["calibrated"] and "at least 2 are needed" in status["residuals"]["reason"]
    json.dumps(status)


def synthetic_monitor(**params):
    names = ["a", "b", "c", "d"]
    pipeline = HordePipeline([0.0] * 4, [1.0] * 4, EngineProfile(prototypes=200), names, snapshot_every=20,
                             max_gap_s=60.0)
    policy = BaselinePolicy(names, StepSizeDivergence(window=3, threshold=6.0), warmup_steps=200, span_steps=400)
    return HordeMonitor(pipeline, policy, residuals_for(pipeline, window_s=10.0), checks_for(pipeline), **params)


def healthy_row(rng, k):
    return 0.5 + 0.1 * np.sin(k / 7 + np.arange(4)) + rng.normal(0, 0.01, 4)


def test_the_residuals_go_on_calibrating_for_their_span_of_healthy_device_time_gaps_not_counted():
    rng = np.random.default_rng(0)
    monitor = synthetic_monitor(residual_calibration_s=200.0, settle_s=50.0)
    at_once = synthetic_monitor(residual_calibration_s=0.0)
    t = 0.0
    for k in range(640):  # the baseline is fitted at step 620
        row = healthy_row(rng, k)
        monitor.learn(t, row), at_once.learn(t, row)
        t += 1.0
    assert at_once.detector_status()["residuals"]["calibrated"]  # 0: from the sample alone, as before
    status = monitor.detector_status()["residuals"]
    assert not status["calibrated"] and "calibrating the thresholds" in status["reason"]
    assert not np.any(np.isfinite(monitor.residuals.thresholds))
    for k in range(640, 740):
        monitor.learn(t, healthy_row(rng, k))
        t += 1.0
    state = json.loads(json.dumps(monitor.state_dict(), allow_nan=False))  # mid-calibration, through JSON
    healthy_s = state["residual_extension"]["healthy_s"]
    assert 100.0 <= healthy_s < 200.0
    t += 3600.0  # an hour's gap, then the settling time: neither counts
    for k in range(740, 800):
        reading = monitor.learn(t, healthy_row(rng, k))
        t += 1.0
        if reading.conditions is not None:
            assert reading.conditions == []  # not judged while calibrating
    assert monitor.pipeline.gaps == 1
    extension = monitor.state_dict()["residual_extension"]
    assert extension is not None and extension["healthy_s"] <= healthy_s + 20.0
    restored = synthetic_monitor(residual_calibration_s=200.0, settle_s=50.0)
    restored.pipeline.load_learning_state(monitor.pipeline.horde.state_dict(), monitor.pipeline.last_active,
                                          monitor.pipeline.stream_state())
    restored.load_state_dict(json.loads(json.dumps(monitor.state_dict(), allow_nan=False)))
    for k in range(800, 960):
        row = healthy_row(rng, k)
        a, b = monitor.learn(t, row), restored.learn(t, row)
        assert a.conditions == b.conditions
        t += 1.0
    status = monitor.detector_status()["residuals"]
    assert status["calibrated"] and status["extended_s"] >= 200.0, status
    assert status == restored.detector_status()["residuals"]
    assert np.all(np.isfinite(monitor.residuals.thresholds))
    monitor.reset(monitor.pipeline.steps)
    assert monitor.state_dict()["residual_extension"] is None
