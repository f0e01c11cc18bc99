"""engine.residuals.TDResidualMonitor: attribution and kinds, common-mode cancelling, windows in device
seconds, gaps, the exact state round trip and parameter checks."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from engine.residuals import COMPONENTS, TDResidualMonitor

N = 12
PERIOD = 0.5


def healthy_errors(rng, k):
    """A healthy TD-error vector at reading k: noise plus a slow wave every GVF shares, partly."""
    return rng.normal(0.0, 0.02, N) + 0.01 * np.sin(k / 40.0 + np.arange(N))


def fitted_monitor(seed=0, minutes=10.0, **params):
    rng = np.random.default_rng(seed)
    monitor = TDResidualMonitor(N, **{"window_s": 60.0, **params})
    healthy = []
    steps = int(minutes * 60 / PERIOD)
    for k in range(steps):
        monitor.update(k * PERIOD, healthy_errors(rng, k))
        features = monitor.features()
        if features is not None:
            healthy.append(features)
    monitor.fit(healthy)
    monitor.thresholds = [6.0, 6.0]
    return monitor, rng, steps


def run(monitor, rng, start, readings, change):
    """Feed ``readings`` readings from reading ``start``, each healthy vector passed through ``change``."""
    for k in range(start, start + readings):
        monitor.update(k * PERIOD, change(healthy_errors(rng, k)))
    return monitor.score()


def test_one_biased_gvf_is_flagged_with_its_kind_and_common_mode_shifts_are_not():
    monitor, rng, k = fitted_monitor()
    score = run(monitor, rng, k, 120, lambda e: e)  # a healthy minute more
    assert score.implicated == [] and score.device_statistic < 6.0
    # Every GVF's residuals shifted by the same amount (a protective stop), then all three times noisier.
    common = run(monitor, rng, k + 120, 120, lambda e: e + 0.08)
    assert common.implicated == [] and np.abs(common.components[0]).max() < 6.0
    noisy_all = run(monitor, rng, k + 240, 120, lambda e: 3.0 * e)
    assert noisy_all.implicated == [] and np.abs(noisy_all.components[1]).max() < 6.0
    # One GVF's residuals get a bias (of three healthy noise stds): flagged, that sensor only, "biased".
    biased = run(monitor, rng, k + 360, 120, lambda e: e + 0.06 * (np.arange(N) == 3))
    assert biased.implicated == [3] and biased.kinds[3] == "biased" and biased.statistics[3] > 6.0
    assert biased.component_statistics[0] == pytest.approx(biased.statistics[3])
    text = biased.evidence(3)
    assert text.startswith("sensor 3: prediction error ") and "healthy standard deviations above its level" in text
    assert text.endswith("for 60 s (drifting/biased)")
    # ... the same with a common-mode shift on top: still that sensor alone.
    both = run(monitor, rng, k + 480, 120, lambda e: e + 0.08 + 0.06 * (np.arange(N) == 3))
    assert both.implicated == [3] and both.kinds[3] == "biased"
    # A negative bias is signed.
    below = run(monitor, rng, k + 600, 120, lambda e: e - 0.06 * (np.arange(N) == 5))
    assert below.implicated == [5] and below.statistics[5] < -6.0 and "below its level" in below.evidence(5)


def test_noise_and_a_flat_line_get_their_kinds():
    monitor, rng, k = fitted_monitor()
    noisy = run(monitor, rng, k, 120, lambda e: np.where(np.arange(N) == 7, 4.0 * e, e))
    assert noisy.implicated == [7] and noisy.kinds[7] == "noisy" and noisy.statistics[7] > 0
    assert "prediction-error spread" in noisy.evidence(7) and "(noisy/broken)" in noisy.evidence(7)
    flat = run(monitor, rng, k + 120, 120, lambda e: np.where(np.arange(N) == 2, 0.0, e))
    assert 2 in flat.implicated and flat.kinds[2] == "flat" and flat.statistics[2] < 0


def step_stream(period, seconds=200.0, step_at=100.0):
    """Sensor 0's TD error is 0 before ``step_at`` and 1 from it; the others are 0."""
    times = np.arange(0.0, seconds, period)
    errors = np.zeros((times.size, 4))
    errors[times >= step_at, 0] = 1.0
    return times, errors


@pytest.mark.parametrize("period", [0.1, 1.0])
def test_the_window_is_in_seconds_of_device_time_at_any_sample_rate(period):
    monitor = TDResidualMonitor(4, window_s=60.0)
    times, errors = step_stream(period)
    means = {}
    for t, e in zip(times, errors):
        monitor.update(t, e)
        if math.isclose(t, 130.0) or math.isclose(t, 160.0):
            means[round(t)] = monitor.features()[0, 0]
            assert monitor.samples == round(60.0 / period)  # the last 60 s, whatever the rate
    # 30 s after the step, half of the 60 s window has it (to one reading); 60 s after, all of it.
    assert means[130] == pytest.approx(0.5, abs=period / 60.0 + 1e-9)
    assert means[160] == 1.0
    assert monitor.covered_s == pytest.approx(60.0 - period)


def test_gaps_reset_the_window_and_readings_without_a_step_add_nothing():
    monitor = TDResidualMonitor(4, window_s=10.0, min_samples=3)
    for k in range(30):
        monitor.update(k * 1.0, np.full(4, 0.1 * k))
    assert monitor.samples == 10 and monitor.features() is not None
    monitor.update(30.0, None)  # a skipped reading: nothing added, nothing forgotten
    assert monitor.samples == 10
    # A new episode (the pipeline's after_gap): its reading has no TD error; the window restarts.
    monitor.learn(SimpleNamespace(t=4000.0, td_errors=None, after_gap=True))
    assert monitor.samples == 0 and monitor.features() is None and monitor.resets == 1
    for k in range(1, 5):
        monitor.learn(SimpleNamespace(t=4000.0 + k, td_errors=np.full(4, 7.0), after_gap=False))
    assert monitor.features() is None  # 3 s covered: less than half the window
    for k in range(5, 8):
        monitor.update(4000.0 + k, np.full(4, 7.0))
    assert monitor.samples == 7 and monitor.features() is not None
    # Nothing from before the gap is in the window: every GVF's errors are 7 there, so all relative 0.
    assert np.all(monitor.features()[0] == 0.0)
    monitor.update(10.0, np.zeros(4))  # time going backwards: a new window too
    assert monitor.samples == 1 and monitor.resets == 2


def test_the_state_round_trips_exactly_and_continues_identically():
    monitor, rng, k = fitted_monitor(seed=3, minutes=4.0)
    run(monitor, rng, k, 50, lambda e: e)
    state = monitor.state_dict()
    copy = TDResidualMonitor.from_state_dict(state)
    assert copy.state_dict().keys() == state.keys()
    for key, value in copy.state_dict().items():
        assert np.array_equal(np.asarray(value), np.asarray(state[key])), key
    follow = np.random.default_rng(9).normal(0.0, 0.03, (200, N))
    for j, e in enumerate(follow):
        t = (k + 50 + j) * PERIOD
        monitor.update(t, e, new_episode=(j == 150))
        copy.update(t, e, new_episode=(j == 150))
        a, b = monitor.score(), copy.score()
        assert (a is None) == (b is None)
        if a is not None:
            assert np.array_equal(a.components, b.components) and a.implicated == b.implicated
            assert a.kinds == b.kinds and a.device_statistic == b.device_statistic
    # Before a fit too.
    fresh = TDResidualMonitor(5, window_s=3.0, sensor_names=list("abcde"))
    fresh.update(1.0, np.arange(5.0))
    again = TDResidualMonitor.from_state_dict(fresh.state_dict())
    assert not again.fitted and again.samples == 1 and again.sensor_names == tuple("abcde")
    assert np.all(np.isinf(again.thresholds))


@pytest.mark.parametrize("params, named", [
    ({"n_sensors": 2}, "n_sensors"), ({"n_sensors": 4.5}, "n_sensors"),
    ({"window_s": 0.0}, "window_s"), ({"window_s": -5.0}, "window_s"), ({"window_s": float("nan")}, "window_s"),
    ({"window_s": float("inf")}, "window_s"), ({"min_coverage": 0.0}, "min_coverage"),
    ({"min_coverage": 1.5}, "min_coverage"), ({"min_samples": 1}, "min_samples"),
    ({"spread_floor": 0.0}, "spread_floor"), ({"min_relative_scale": 2.0}, "min_relative_scale"),
    ({"attribution_ratio": 0.0}, "attribution_ratio"), ({"sensor_names": ["a", "b"]}, "sensor_names"),
])
def test_bad_parameters_raise_naming_the_problem(params, named):
    with pytest.raises(ValueError, match=named):
        TDResidualMonitor(**{"n_sensors": 4, **params})


def test_bad_inputs_raise_naming_the_problem():
    monitor = TDResidualMonitor(4, window_s=10.0)
    with pytest.raises(ValueError, match="4 TD errors"):
        monitor.update(0.0, np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        monitor.update(0.0, [0.0, np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="not fitted"):
        monitor.score()
    with pytest.raises(ValueError, match="window statistics"):
        monitor.fit(np.zeros((5, 3, 4)))
    with pytest.raises(ValueError, match="at least 2"):
        monitor.fit(np.zeros((1, len(COMPONENTS), 4)))
    with pytest.raises(ValueError, match="thresholds"):
        monitor.thresholds = [1.0, -1.0]
    with pytest.raises(ValueError, match="thresholds"):
        monitor.thresholds = [1.0]
    state = monitor.state_dict()
    del state["level"]
    with pytest.raises(ValueError, match="level"):
        TDResidualMonitor.from_state_dict(state)
