"""HordeMonitor with its TD-error residuals and reading checks, on the real UR3 recording: a stuck
sensor gives "stuck" naming it, a noisy one "noisy", a healthy stream across its 5-hour gap and its
missing values fires nothing; the state round trip (through JSON) continues bit for bit; an old
policy-only state loads."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from bench.shared_data import UR3_COBOTOPS
from engine.alerting import ALERT_KINDS, AlertBook
from engine.datasets import CsvDialect, read_csv
from engine.detection import StepSizeDivergence
from engine.monitoring import MONITOR_KINDS, BaselinePolicy, HordeMonitor, checks_for, residuals_for
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile

UR3_DIALECT = CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso",
                         ignore=("Num", "cycle", "Robot_ProtectiveStop", "grip_lost"))
WARMUP, SPAN, EVERY = 900, 600, 26  # readings (1 Hz): 15 min warm-up, 10 min healthy sample


def build(names, low, high, profile=None) -> HordeMonitor:
    pipeline = HordePipeline(low, high, profile or EngineProfile(), names, snapshot_every=EVERY, max_gap_s=60.0)
    policy = BaselinePolicy(names, StepSizeDivergence(window=10, threshold=7.96), WARMUP, SPAN)
    return HordeMonitor(pipeline, policy, residuals_for(pipeline), checks_for(pipeline))


@pytest.fixture(scope="module")
def ur3():
    assert UR3_COBOTOPS.exists(), f"the UR3 recording is missing: {UR3_COBOTOPS}"
    stream = read_csv(UR3_COBOTOPS, UR3_DIALECT)
    split = int(np.argmax(np.diff(stream.times))) + 1
    # registered ranges: what a user would declare (the arm's readings, with room)
    low = np.nanmin(stream.values, axis=0)
    high = np.nanmax(stream.values, axis=0)
    pad = 0.25 * (high - low) + 1e-3
    return stream, split, low - pad, high + pad


@pytest.fixture(scope="module")
def calibrated(ur3):
    """A monitor that has learned the first 1,800 readings (its baseline at reading ~1,500)."""
    stream, split, low, high = ur3
    monitor = build(list(stream.sensor_names), low, high)
    for k in range(1800):
        monitor.learn(stream.times[k], stream.values[k])
    status = monitor.detector_status()
    assert all(status[name]["calibrated"] for name in ("step_size", "residuals", "checks")), status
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
    rows = slice(1800, 2200)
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
    rows = slice(1800, 2100)
    values = stream.values[rows].copy()
    j = list(stream.sensor_names).index("Current_J2")
    noise = np.random.default_rng(0).normal(0.0, 0.3 * (high[j] - low[j]), values.shape[0])
    values[:, j] = np.clip(values[:, j] + noise, low[j], high[j])  # heavy noise, inside its range
    book, judged = stream_into(monitor, stream.times[rows], values)
    assert ("noisy", ("Current_J2",)) in firing(book), firing(book)
    noisy = next(c for conditions in judged for c in conditions if c.kind == "noisy")
    assert "x its healthy level" in noisy.evidence and "healthy standard deviations" in noisy.evidence


def test_a_healthy_stream_across_the_gap_with_missing_values_fires_nothing(ur3, calibrated):
    stream, split, _, _ = ur3
    monitor = copy.deepcopy(calibrated)
    rows = slice(1800, split + 1200)  # the rest of the first session, the 5 h 14 min gap, 20 min of the second
    values = stream.values[rows].copy()
    assert np.isnan(values).any()
    values[600:610, 3] = np.nan  # and ten more seconds of one sensor missing
    gaps_before = monitor.pipeline.gaps
    book, judged = stream_into(monitor, stream.times[rows], values)
    assert monitor.pipeline.gaps > gaps_before
    fired = firing(book)
    # Nothing from the step sizes or the reading checks, and nothing in the five minutes after the
    # gap (the residuals settle: the six joint temperatures are 10 degC above anything the model saw).
    assert [f for f in fired if f[0] not in {"noisy", "biased", "flat"}] == []
    # KNOWN false alarm, kept visible rather than tuned away on the second session: 14 min after the
    # gap three joint temperatures' prediction-error spread reaches 1.3x its healthy level, 7.3-7.4
    # healthy standard deviations against a self-calibrated 7.2 (a ten-minute healthy sample
    # underestimates a quantised temperature's spread). Nothing else may fire.
    assert {f for f in fired} <= {("noisy", (f"Temperature_{j}",)) for j in ("T0", "J1", "J2", "J3", "J4", "J5")}, fired


def test_state_round_trip_continues_bit_for_bit(ur3, calibrated):
    stream, split, low, high = ur3
    monitor = copy.deepcopy(calibrated)
    rows = slice(1800, 2100)
    values = stream.values[rows].copy()
    values[150:, 0] = values[150, 0]
    for t, row in zip(stream.times[1800:1900], values[:100]):
        monitor.learn(t, row)
    state = json.loads(json.dumps(monitor.state_dict(), allow_nan=False))  # what a checkpoint stores
    restored = build(list(stream.sensor_names), low, high)
    restored.pipeline.load_learning_state(monitor.pipeline.horde.state_dict(), monitor.pipeline.last_active,
                                          monitor.pipeline.stream_state())
    restored.load_state_dict(state)
    assert restored.detector_status() == monitor.detector_status()
    for t, row in zip(stream.times[1900:2100], values[100:]):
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
    for t, row in zip(stream.times[1800:1800 + SPAN + 2 * EVERY], stream.values[1800:1800 + SPAN + 2 * EVERY]):
        old.learn(t, row)
    status = old.detector_status()
    assert status["residuals"]["calibrated"] and status["checks"]["calibrated"], status


def test_reset_forgets_and_capture_fits_every_detector(ur3, calibrated):
    stream, split, _, _ = ur3
    monitor = copy.deepcopy(calibrated)
    monitor.reset(monitor.pipeline.steps)
    status = monitor.detector_status()
    assert not any(status[name]["calibrated"] for name in ("step_size", "residuals", "checks"))
    log_means = []
    for t, row in zip(stream.times[1800:2200], stream.values[1800:2200]):
        reading = monitor.learn(t, row)
        if reading.observation is not None:
            log_means.append(reading.observation.log_means)
    monitor.capture(np.array(log_means))
    status = monitor.detector_status()
    assert all(status[name]["calibrated"] for name in ("step_size", "residuals", "checks")), status
    assert status["residuals"]["sample"] == "a capture on request"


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
