"""engine.reading_checks.ReadingChecks: stuck, missing and out-of-range readings in device seconds,
calibrated per sensor; the UR3's quantised temperatures raise nothing over its healthy second session."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.shared_data import UR3_COBOTOPS
from engine.alerting import ALERT_KINDS, Condition
from engine.datasets import CsvDialect, read_csv
from engine.reading_checks import CHECK_KINDS, ReadingChecks

UR3_DIALECT = CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso",
                         ignore=("Num", "cycle", "Robot_ProtectiveStop", "grip_lost"))


def moving(k: int, rng) -> list[float]:
    return [30.0 + 0.0625 * (k // 20 % 2), float(rng.normal())]


def healthy_checks(seconds: int = 600, **kwargs) -> ReadingChecks:
    checks = ReadingChecks(["temperature", "current"], [0.0, -5.0], [80.0, 5.0], **kwargs)
    rng = np.random.default_rng(0)
    summaries = []
    for k in range(seconds):
        checks.update(float(k), moving(k, rng))
        if k % 30 == 29:
            summaries.append(checks.end_interval())
    return checks.fit(summaries)


def test_kinds_are_alert_kinds():
    assert CHECK_KINDS <= set(ALERT_KINDS)


def test_exact_constant_beyond_its_limit_is_stuck_and_names_the_sensor():
    checks = healthy_checks()
    # healthy: the temperature sits 19 s on a quantum, so its limit is the floor
    assert checks.healthy_constant_s.tolist() == [19.0, 0.0]
    assert checks.stuck_limit_s.tolist() == [180.0, 180.0]
    rng = np.random.default_rng(1)
    for k in range(600, 770):
        checks.update(float(k), [moving(k, rng)[0], 0.412])
    assert checks.conditions() == []  # 169 s: not yet
    for k in range(770, 800):
        checks.update(float(k), [moving(k, rng)[0], 0.412])
    (condition,) = checks.conditions()
    assert (condition.kind, condition.sensors, condition.statistic, condition.threshold) == (
        "stuck", ("current",), 199.0, 180.0)
    assert condition.evidence == "current constant at 0.412 for 3.3 min (longest while healthy: 0 s; limit 3.0 min)"


def test_a_dithering_or_missing_reading_is_not_a_constant_run():
    checks = healthy_checks()
    for k in range(600, 1000):  # within one quantum, but not exactly constant
        checks.update(float(k), [30.0, 0.412 + (1e-6 if k % 2 else 0.0)])
    assert [c.sensors for c in checks.conditions() if c.kind == "stuck"] == [("temperature",)]
    checks = healthy_checks()
    for k in range(600, 1000):  # missing readings neither break nor extend a run
        checks.update(float(k), [np.nan if k % 3 else 30.0, 0.412 + 1e-6 * (k % 2)])
    assert checks.constant_s()[0] == 999.0 - 600.0  # from its first reading at 600 to its last report at 999


def test_the_limit_is_the_healthy_longest_run_times_the_factor():
    checks = ReadingChecks(["slow"], [0.0], [1.0], stuck_floor_s=10.0, stuck_factor=3.0)
    summaries = []
    for k in range(600):  # steps every 60 s while healthy
        checks.update(float(k), [0.1 * (k // 60 % 2) + 0.5])
        if k % 50 == 49:
            summaries.append(checks.end_interval())
    checks.fit(summaries)
    assert checks.stuck_limit_s.tolist() == [3 * 59.0]


def test_a_sensor_that_never_moved_while_healthy_is_not_checked_for_stuck():
    checks = ReadingChecks(["switch", "current"], [0.0, -5.0], [1.0, 5.0])
    rng = np.random.default_rng(2)
    summaries = []
    for k in range(300):
        checks.update(float(k), [1.0 if k else 0.0, rng.normal()])  # one change at the very start only
        if k % 30 == 29:
            summaries.append(checks.end_interval())
    checks.fit(summaries)
    assert checks.checked.tolist() == [True, True]
    checks = ReadingChecks(["switch", "current"], [0.0, -5.0], [1.0, 5.0])
    summaries = []
    for k in range(300):
        checks.update(float(k), [1.0, rng.normal()])
        if k % 30 == 29:
            summaries.append(checks.end_interval())
    checks.fit(summaries)
    assert checks.stuck_limit_s.tolist() == [np.inf, 180.0]
    for k in range(300, 2000):
        checks.update(float(k), [1.0, rng.normal()])
    assert checks.conditions() == []
    assert checks.status()["not_checked_for_stuck"] == ["switch"]


def test_missing_beyond_its_limit_and_a_gap_restarts_every_run():
    checks = healthy_checks()
    rng = np.random.default_rng(3)
    for k in range(600, 640):
        checks.update(float(k), [moving(k, rng)[0], np.nan])
    (condition,) = checks.conditions()
    assert (condition.kind, condition.sensors, condition.statistic) == ("missing", ("current",), 39.0)
    assert condition.evidence.startswith("current missing for 39 s (longest while healthy: 0 s; limit 30 s)")
    # 5 hours later, a new episode: neither the missing stretch nor a constant run carries over
    checks.update(640.0 + 5 * 3600, [30.0, 0.5], new_episode=True)
    assert checks.conditions() == [] and checks.missing_s().tolist() == [0.0, 0.0]
    assert checks.constant_s().tolist() == [0.0, 0.0]
    # time going backwards is a new episode too
    checks.update(100.0, [30.0, 0.5])
    assert checks.constant_s().tolist() == [0.0, 0.0]


def test_out_of_range_needs_no_calibration():
    checks = ReadingChecks(["a", "b"], [0.0, 0.0], [1.0, 1.0])
    checks.update(0.0, [1.5, -3.0])
    conditions = checks.conditions(baseline_version=4)
    assert [(c.kind, c.sensors, c.severity, c.threshold, c.baseline_version) for c in conditions] == [
        ("out_of_range", ("a",), "warning", 1.0, 4), ("out_of_range", ("b",), "critical", 0.0, 4)]
    assert conditions[0].evidence == "a reads 1.5 outside its range [0, 1]"
    checks.update(1.0, [np.nan, 0.5])  # the last reported value counts
    assert [c.sensors for c in checks.conditions()] == [("a",)]


def test_state_round_trip_through_json_continues_the_same():
    checks = healthy_checks()
    rng = np.random.default_rng(4)
    for k in range(600, 700):
        checks.update(float(k), [np.nan, 0.25])
    again = ReadingChecks.from_state_dict(json.loads(json.dumps(checks.state_dict(), allow_nan=False)))
    for k in range(700, 900):
        values = [np.nan if k < 750 else 30.0, 0.25 if k < 850 else rng.normal()]
        checks.update(float(k), values)
        again.update(float(k), values)
        assert again.conditions() == checks.conditions()
    assert np.array_equal(again.end_interval(), checks.end_interval())
    unfitted = ReadingChecks(["a"], [0.0], [1.0])
    copy = ReadingChecks.from_state_dict(json.loads(json.dumps(unfitted.state_dict(), allow_nan=False)))
    assert not copy.fitted


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="high must be above"):
        ReadingChecks(["a"], [1.0], [1.0])
    with pytest.raises(ValueError, match="stuck_floor_s"):
        ReadingChecks(["a"], [0.0], [1.0], stuck_floor_s=0.0)
    checks = ReadingChecks(["a", "b"], [0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="2 values"):
        checks.update(0.0, [1.0])
    with pytest.raises(ValueError, match="interval summaries"):
        checks.fit(np.zeros((0, 3, 2)))


@pytest.fixture(scope="module")
def ur3():
    assert UR3_COBOTOPS.exists(), f"the UR3 recording is missing: {UR3_COBOTOPS}"
    return read_csv(UR3_COBOTOPS, UR3_DIALECT)


def test_ur3_healthy_second_session_raises_nothing_after_calibrating_on_a_span_of_the_first(ur3):
    """The quantised temperatures (0.0625 degC) sit 30-41 s on one step in the first session and up to
    107 s in the second; the speeds are exactly constant for up to 32 s at rest. Calibrated on ten
    minutes of the first session, nothing is stuck or missing over the whole second one, across its
    5-hour gap and its missing values."""
    times, values, names = ur3.times, ur3.values, list(ur3.sensor_names)
    split = int(np.argmax(np.diff(times))) + 1
    low, high = np.nanmin(values, axis=0) - 1.0, np.nanmax(values, axis=0) + 1.0  # registered ranges
    checks = ReadingChecks(names, low, high)
    summaries, raised = [], []
    for k in range(values.shape[0]):
        checks.update(times[k], values[k], new_episode=k == split)
        if k % 26 == 25:
            summary = checks.end_interval()
            if 900 <= k < 1500:
                summaries.append(summary)
            if k >= 1500 and not checks.fitted:
                checks.fit(summaries)
                assert checks.checked.all()
            elif checks.fitted:
                raised += checks.conditions()
    assert np.isnan(values[split:]).any(), "the second session has missing values"
    assert checks.fitted and raised == []
    assert max(checks.healthy_constant_s[[names.index(f"Temperature_J{j}") for j in range(1, 6)]]) < 60
    assert isinstance(Condition("stuck", ("a",), "warning", 1.0, 1.0), Condition)


def test_the_compiled_update_is_the_interpreted_one_bit_for_bit():
    """``_advance`` runs compiled where numba is installed and as Python where it is not: the same state."""
    from engine import reading_checks

    compiled = reading_checks._advance
    assert hasattr(compiled, "py_func"), "numba is installed here: the update must be the compiled one"
    rng = np.random.default_rng(11)
    n = 9
    states = []
    for advance in (compiled, compiled.py_func):
        run_value, run_start, run_last, last_value, missing_since = (np.full(n, np.nan) for _ in range(5))
        interval = np.zeros((3, n))
        history = []
        for k in range(400):
            x = np.round(rng.normal(0.0, 1.0, n), 1)  # coarse: values repeat, runs form
            x[rng.random(n) < 0.15] = np.nan  # missing
            x[:2] = 0.5 if k % 50 < 30 else x[:2]  # two sensors stuck for stretches
            advance(0.25 * k + 0.01 * rng.random(), x, run_value, run_start, run_last, last_value, missing_since,
                    interval)
            history.append(np.concatenate([run_value, run_start, run_last, last_value, missing_since, interval.ravel()]))
        states.append(np.array(history))
        rng = np.random.default_rng(11)  # the same readings for the second
    assert np.array_equal(states[0], states[1], equal_nan=True)
    assert states[0][-1, 5 * n:6 * n].max() > 5.0  # a constant run of seconds was measured
