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
    ({"flat_spread_ratio": 0.0}, "flat_spread_ratio"), ({"flat_spread_ratio": 1.5}, "flat_spread_ratio"),
    ({"flat_spread_ratio": float("nan")}, "flat_spread_ratio"),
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


# ---------------------------------------------------------------------------- FrozenModelResidualMonitor
from engine.pipeline import HordePipeline  # noqa: E402
from engine.profile import EngineProfile  # noqa: E402
from engine.residuals import FrozenModelResidualMonitor, drift_groups  # noqa: E402


def wave(rng, k, n=6, bias=0.0, sensor=2):
    """A healthy robot: every sensor on a 20 s cycle (its own phase), plus reading noise."""
    x = 0.5 + 0.3 * np.sin(2 * np.pi * k * PERIOD / 20.0 + np.arange(n)) + rng.normal(0.0, 0.01, n)
    x[sensor] += bias
    return x


def test_a_biased_gvf_stays_flagged_after_the_live_horde_has_learned_the_bias():
    """The live Horde's TD errors return to zero within a minute of a bias step; the frozen copy's do not."""
    rng = np.random.default_rng(0)
    n = 6
    pipeline = HordePipeline(np.zeros(n), np.ones(n), EngineProfile(prototypes=150), snapshot_every=50)
    live = TDResidualMonitor(n, window_s=30.0)
    frozen = FrozenModelResidualMonitor(n, gamma=pipeline.horde.gamma, window_s=30.0)

    def learn(k, bias=0.0):
        learned = pipeline.learn(k * PERIOD, wave(rng, k, n, bias))
        live.learn(learned)
        frozen.learn(learned, pipeline.last_active, pipeline.normalise(pipeline.hold.held))

    for k in range(1200):  # 10 min of learning, then the healthy model is frozen
        pipeline.learn(k * PERIOD, wave(rng, k, n))
    frozen.freeze(pipeline.horde.weights, pipeline.last_active)
    healthy_live, healthy_frozen = [], []
    for k in range(1200, 1800):
        learn(k)
        if frozen.features() is not None:
            healthy_live.append(live.features())
            healthy_frozen.append(frozen.features())
    live.fit(healthy_live)
    frozen.fit(healthy_frozen)
    live.thresholds = frozen.thresholds = [6.0, 6.0]
    assert frozen.score().implicated == [] and live.score().implicated == []
    for k in range(1800, 2400):  # 5 min of sensor 2 reading 0.05 high (5 noise stds)
        learn(k, bias=0.05)
    score, adapted = frozen.score(), live.score()
    # The live Horde has learned the new level: its residual is back within its healthy spread ...
    assert adapted.implicated == [] and abs(np.array(live._errors)[:, 2].mean()) < 0.01
    # ... while the frozen model's stays at the bias, flagged as a persistent mean shift on that sensor.
    assert score.implicated == [2] and score.kinds[2] == "biased" and score.statistics[2] > 6.0
    assert np.array(frozen._errors)[:, 2].mean() == pytest.approx(0.05, abs=0.01)
    text = score.evidence(2)
    assert text.startswith("sensor 2: prediction error against the healthy model ")
    assert text.endswith("healthy standard deviations above its level for 30 s (drifting/biased)")


def two_state_monitor(n=7, groups=None, seed=0, readings=600):
    """The doctest's model: two states of 4 features, every weight 0.5 (value 2), cumulant 0.2: TD error 0."""
    rng = np.random.default_rng(seed)
    states = [np.arange(4), np.arange(4, 8)]
    monitor = FrozenModelResidualMonitor(n, gamma=0.9, window_s=20.0, groups=groups)
    monitor.freeze(np.full((8, n), 0.5))
    healthy = []
    for k in range(readings):
        monitor.observe(k * PERIOD, states[k % 2], 0.2 + rng.normal(0.0, 0.01, n))
        if monitor.features() is not None:
            healthy.append(monitor.features())
    monitor.fit(healthy)
    monitor.thresholds = [6.0, 6.0]

    def feed(start, count, offset):
        for k in range(start, start + count):
            monitor.observe(k * PERIOD, states[k % 2], 0.2 + rng.normal(0.0, 0.01, n) + offset(k))
        return monitor.score()

    return monitor, feed, readings


def test_common_mode_shifts_are_not_flagged_and_groups_cancel_a_shared_drift():
    monitor, feed, k = two_state_monitor()
    common = feed(k, 80, lambda k: 0.05)  # every sensor reads high: the frozen model errs on every GVF alike
    assert common.implicated == [] and np.abs(common.components[0]).max() < 6.0
    one = feed(k + 80, 80, lambda k: 0.05 + 0.03 * (np.arange(7) == 4))
    assert one.implicated == [4] and one.kinds[4] == "biased"
    # Sensors 0-2 warm up together (0.1 per minute): relative to the median GVF they are all "biased";
    # relative to their group's median they cancel, and a fault on one of them still shows.
    warming = np.arange(7) < 3
    ramp = lambda k: warming * 0.1 * (k - 1000) * PERIOD / 60.0  # noqa: E731
    flat_monitor, flat_feed, k = two_state_monitor()
    assert set(flat_feed(1000, 240, ramp).implicated) == {0, 1, 2}
    grouped, grouped_feed, k = two_state_monitor(groups=[[0, 1, 2], [3, 4, 5, 6]])
    assert grouped_feed(1000, 240, ramp).implicated == []
    faulty = grouped_feed(1240, 80, lambda k: ramp(k) + 0.05 * (np.arange(7) == 1))
    assert faulty.implicated == [1] and faulty.kinds[1] == "biased"


def test_drift_groups_finds_the_sensors_that_drift_together():
    times = np.arange(0.0, 1800.0, 10.0)
    rng = np.random.default_rng(3)
    mean = rng.normal(0.0, 0.005, (times.size, 8))
    mean[:, [0, 2, 4]] += 0.01 * times[:, None] / 60  # warming together
    mean[:, 6] -= 0.01 * times / 60  # one sensor drifting down alone: no group of its own
    statistics = np.stack([mean, np.zeros_like(mean)], axis=1)
    groups, rates = drift_groups(times, statistics)
    assert groups == [[0, 2, 4], [1, 3, 5, 6, 7]]
    assert np.all(rates[[0, 2, 4]] > 50) and rates[6] < -50 and np.all(np.abs(rates[[1, 3, 5, 7]]) < 50)
    assert drift_groups(times, statistics, rate_per_hour=1e6)[0] is None  # nothing drifts that fast
    with pytest.raises(ValueError, match="min_size"):
        drift_groups(times, statistics, min_size=2)
    with pytest.raises(ValueError, match="rate_per_hour"):
        drift_groups(times, statistics, rate_per_hour=0.0)
    with pytest.raises(ValueError, match="window statistics"):
        drift_groups(times[:5], statistics)


def test_frozen_windows_reset_at_gaps_and_when_time_goes_back():
    monitor, feed, k = two_state_monitor()
    assert monitor.samples > 0 and monitor.observe(k * PERIOD, [0, 1, 2, 3], np.full(7, 0.2)) is not None
    resets = monitor.resets
    # A new episode (the pipeline's after_gap): no TD error across the gap, the window starts again.
    assert monitor.observe(k * PERIOD + 18000.0, [4, 5, 6, 7], np.full(7, 0.2), new_episode=True) is None
    assert monitor.samples == 0 and monitor.resets == resets + 1 and monitor.score() is None
    assert monitor.observe(k * PERIOD + 18000.5, [0, 1, 2, 3], np.full(7, 0.2)) is not None
    # Time going backwards is a new stream too.
    assert monitor.observe(10.0, [0, 1, 2, 3], np.full(7, 0.2)) is None and monitor.samples == 0
    # A LearnedReading: after_gap starts an episode, a skipped reading changes nothing.
    learned = SimpleNamespace(t=11.0, td_errors=None, after_gap=True, skipped=False)
    assert monitor.learn(learned, [0, 1, 2, 3], np.full(7, 0.2)) is None and monitor.samples == 0
    before = monitor.state_dict()
    assert monitor.learn(SimpleNamespace(t=11.5, td_errors=None, after_gap=False, skipped=True)) is None
    assert monitor.state_dict()["previous_t"] == before["previous_t"] == 11.0


def test_frozen_state_round_trip_is_exact():
    monitor, feed, k = two_state_monitor(groups=[[0, 1, 2], [3, 4, 5, 6]])
    feed(k, 30, lambda k: 0.0)
    again = FrozenModelResidualMonitor.from_state_dict(monitor.state_dict())
    assert again.groups == monitor.groups and np.array_equal(again.weights, monitor.weights)
    assert np.array_equal(again.gamma, monitor.gamma) and again.thresholds.tolist() == monitor.thresholds.tolist()
    rng = np.random.default_rng(9)
    for j in range(50):
        active, cumulants = [[0, 1, 2, 3], [4, 5, 6, 7]][j % 2], 0.2 + rng.normal(0.0, 0.01, 7)
        assert np.array_equal(monitor.observe((k + 30 + j) * PERIOD, active, cumulants),
                              again.observe((k + 30 + j) * PERIOD, active, cumulants))
    a, b = monitor.score(), again.score()
    assert np.array_equal(a.components, b.components) and a.implicated == b.implicated
    # Before any freeze, too.
    empty = FrozenModelResidualMonitor.from_state_dict(FrozenModelResidualMonitor(3).state_dict())
    assert not empty.frozen and not empty.fitted and empty.gamma.tolist() == [0.9] * 3
    state = monitor.state_dict()
    del state["weights"]
    with pytest.raises(ValueError, match="weights"):
        FrozenModelResidualMonitor.from_state_dict(state)


def test_frozen_bad_parameters_are_named():
    for kwargs, word in (({"gamma": 1.0}, "gamma"), ({"gamma": [0.9, 0.9]}, "gamma"), ({"gamma": -0.1}, "gamma"),
                         ({"groups": [[0, 1], [2, 3, 4]]}, "groups"), ({"groups": [[0, 1, 2]]}, "groups"),
                         ({"groups": [[0, 1, 2], [2, 3, 4]]}, "groups"), ({"window_s": 0.0}, "window_s"),
                         ({"attribution_ratio": 0.0}, "attribution_ratio")):
        with pytest.raises(ValueError, match=word):
            FrozenModelResidualMonitor(5, **kwargs)
    monitor = FrozenModelResidualMonitor(5)
    with pytest.raises(ValueError, match="freeze"):
        monitor.observe(0.0, [0, 1], np.zeros(5))
    for weights in (np.zeros((10, 4)), np.zeros(5), np.full((10, 5), np.nan)):
        with pytest.raises(ValueError, match="weights"):
            monitor.freeze(weights)
    monitor.freeze(np.zeros((10, 5)))
    with pytest.raises(ValueError, match="active features"):
        monitor.observe(0.0, [0, 10], np.zeros(5))
    with pytest.raises(ValueError, match="cumulants"):
        monitor.observe(0.0, [0, 1], np.zeros(4))
    with pytest.raises(ValueError, match="cumulants"):
        monitor.learn(SimpleNamespace(t=0.0, after_gap=False, skipped=False), [0, 1], None)
    fitted, _, _ = two_state_monitor(n=7)
    with pytest.raises(ValueError, match="before fit"):
        fitted.groups = [[0, 1, 2], [3, 4, 5, 6]]


def test_no_sensor_s_spread_scale_is_below_the_median_sensor_s_by_default():
    rng = np.random.default_rng(3)
    quiet = np.ones(N)
    quiet[4] = 0.3  # one GVF's spread varies much less than the others' while healthy
    healthy = rng.normal(0.0, 1.0, (40, 2, N)) * quiet * np.array([[0.01], [0.05]])
    default = TDResidualMonitor(N).fit(healthy)
    median = np.median(healthy.std(axis=0), axis=1)
    assert default.scale[1, 4] == pytest.approx(median[1]) and np.all(default.scale[1] >= median[1] - 1e-15)
    assert default.scale[0, 4] == pytest.approx(healthy[:, 0, 4].std())  # the mean's own (0.3 > 0.1 x median)
    loose = TDResidualMonitor(N, spread_min_relative_scale=0.1).fit(healthy)
    assert loose.scale[1, 4] == pytest.approx(healthy[:, 1, 4].std())
    with pytest.raises(ValueError, match="spread_min_relative_scale"):
        TDResidualMonitor(N, spread_min_relative_scale=1.5)


def test_a_state_saved_before_the_spread_floor_existed_loads():
    monitor, rng, steps = fitted_monitor()
    state = monitor.state_dict()
    del state["spread_min_relative_scale"]
    again = TDResidualMonitor.from_state_dict(state)
    assert again.spread_min_relative_scale == 0.1  # what that state was fitted under
    assert np.array_equal(again.scale, monitor.scale)


def test_a_falling_spread_implicates_only_below_the_flat_ratio_and_a_rising_one_has_no_such_floor():
    # The healthy spread's scale is tiny (the same noise level all along), so a 0.7x spread is far
    # beyond the threshold in healthy standard deviations: it is still not a flat line.
    monitor, rng, k = fitted_monitor()
    monitor.thresholds = [4.0, 4.0]
    halfway = run(monitor, rng, k, 120, lambda e: np.where(np.arange(N) == 2, 0.65 * e, e))
    assert halfway.components[1, 2] < -4.0 and halfway.spread_ratios[2] == pytest.approx(0.65, rel=0.15)
    assert halfway.implicated == []
    # Its statistic and kind then come from the mean, not the spread that was not judged.
    assert halfway.kinds[2] == "biased"
    flat = run(monitor, rng, k + 120, 120, lambda e: np.where(np.arange(N) == 2, 0.2 * e, e))
    assert flat.implicated == [2] and flat.kinds[2] == "flat" and "0.2x its healthy level" in flat.evidence(2)
    # 1.5x is enough when the spread rises (added noise).
    noisy = run(monitor, rng, k + 240, 120, lambda e: np.where(np.arange(N) == 7, 1.5 * e, e))
    assert noisy.implicated == [7] and noisy.kinds[7] == "noisy"
    # With the floor at 1, any fall beyond the threshold counts (as before the floor existed).
    anyfall, rng, k = fitted_monitor(flat_spread_ratio=1.0)
    anyfall.thresholds = [4.0, 4.0]
    assert run(anyfall, rng, k, 120, lambda e: np.where(np.arange(N) == 2, 0.65 * e, e)).implicated == [2]


def test_a_state_saved_before_the_flat_ratio_existed_loads_with_no_floor():
    monitor, rng, steps = fitted_monitor()
    state = monitor.state_dict()
    assert state["flat_spread_ratio"] == 0.5
    del state["flat_spread_ratio"]
    assert TDResidualMonitor.from_state_dict(state).flat_spread_ratio == 1.0  # what that state was made under
