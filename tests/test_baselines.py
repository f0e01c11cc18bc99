"""Tests of the standard monitors (engine.baselines: RollingRule, PCAMonitor, calibrate_monitor) and of
River's ADWIN/KSWIN wrappers and the raw-reading benchmark methods (bench/detection_methods.py)."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest

from bench import detection_methods as methods
from bench import detection_scoring as scoring
from bench import detection_streams as streams
from engine.baselines import PCAMonitor, RollingRule, calibrate_monitor


def correlated(n: int, seed: int, sensors: int = 8, factors: int = 2, noise: float = 0.1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mixing = np.random.default_rng(99).normal(size=(factors, sensors))
    return rng.normal(size=(n, factors)) @ mixing + noise * rng.normal(size=(n, sensors)) + np.arange(sensors)


@pytest.fixture(scope="module")
def healthy():
    return correlated(3000, seed=0)


# ---------------------------------------------------------------------------- PCAMonitor
def test_t2_and_q_against_a_direct_computation(healthy):
    monitor = PCAMonitor(variance=0.9).fit(healthy)
    # Direct: the SVD of the standardised data.
    mean, std = healthy.mean(axis=0), healthy.std(axis=0, ddof=1)
    z = (healthy - mean) / std
    _, singular, vt = np.linalg.svd(z, full_matrices=False)
    eigenvalues = singular**2 / (len(z) - 1)
    k = int(np.argmax(np.cumsum(eigenvalues) / eigenvalues.sum() >= 0.9) + 1)
    assert monitor.n_components == k == 2
    test = correlated(200, seed=1)
    zt = (test - mean) / std
    scores = zt @ vt[:k].T
    t2 = np.sum(scores**2 / eigenvalues[:k], axis=1)
    q = np.sum((zt - scores @ vt[:k]) ** 2, axis=1)
    parts = monitor.decompose(test)
    assert np.allclose(parts["t2"], t2, rtol=1e-9) and np.allclose(parts["q"], q, rtol=1e-9)
    # Contributions sum to their statistic; the device statistic is the combined index.
    assert np.allclose(parts["q_contributions"].sum(axis=1), q, rtol=1e-9)
    assert np.allclose(parts["t2_contributions"].sum(axis=1), t2, rtol=1e-9)
    assert np.all(parts["t2_contributions"] >= 0)
    score = monitor.score_batch(test)
    assert np.allclose(score.device, t2 / monitor.t2_limit + q / monitor.q_limit, rtol=1e-12)
    assert np.allclose(score.sensor.sum(axis=1), score.device, rtol=1e-9)
    # The limits are the healthy 99 % quantiles.
    fit = monitor.decompose(healthy)
    assert monitor.q_limit == pytest.approx(np.quantile(fit["q"], 0.99))
    assert monitor.t2_limit == pytest.approx(np.quantile(fit["t2"], 0.99))
    # One reading at a time: the batch's numbers.
    single = monitor.score(test[7])
    assert np.allclose(single.sensor, score.sensor[7], rtol=1e-12) and single.device == pytest.approx(score.device[7])


@pytest.mark.parametrize("sensor", [0, 3, 6])
def test_attribution_picks_the_biased_sensor(healthy, sensor):
    monitor = PCAMonitor(variance=0.9).fit(healthy)
    faulty = correlated(500, seed=2)
    faulty[:, sensor] += 1.0  # 10 x its noise, a fraction of its healthy spread
    score = monitor.score_batch(faulty)
    assert np.median(score.device) > 1.0  # beyond the healthy limits
    assert np.mean(np.argmax(score.sensor, axis=1) == sensor) > 0.95
    assert np.mean(np.argmax(monitor.decompose(faulty)["q_contributions"], axis=1) == sensor) > 0.95


def test_constant_columns_and_missing_values_do_not_break_it(healthy):
    values = np.column_stack([healthy, np.full(len(healthy), 5.0)])
    values[::50, 2] = np.nan  # rows left out of the fit
    monitor = PCAMonitor().fit(values)
    assert monitor.constant.tolist() == [False] * 8 + [True] and monitor.scale[-1] == 1.0
    test = np.column_stack([correlated(100, seed=3), np.full(100, 5.0)])
    test[5, 1] = np.nan
    score = monitor.score_batch(test)
    assert np.all(np.isfinite(score.sensor)) and np.all(np.isfinite(score.device))
    parts = monitor.decompose(test)
    assert parts["q_contributions"][5, 1] == 0.0 and parts["t2_contributions"][5, 1] == 0.0  # imputed
    assert parts["q"][5] < 3 * monitor.q_limit and parts["t2"][5] < 3 * monitor.t2_limit  # no false outlier
    # The constant sensor moving: flagged, and blamed.
    test[:, -1] = 6.0
    moved = monitor.score_batch(test)
    assert np.all(moved.device > 1) and np.all(np.argmax(moved.sensor, axis=1) == 8)
    # Every sensor constant: nothing to model, no crash.
    flat = PCAMonitor().fit(np.ones((50, 3)))
    assert flat.n_components == 0 and flat.score(np.ones(3)).device == 0.0


def test_pca_state_round_trip(healthy):
    monitor = PCAMonitor(variance=0.95, limit_quantile=0.995).fit(healthy)
    monitor.threshold = 3.5
    again = PCAMonitor.from_state_dict(monitor.state_dict())
    test = correlated(50, seed=4)
    assert np.array_equal(again.score_batch(test).sensor, monitor.score_batch(test).sensor)
    assert again.threshold == 3.5 and again.n_components == monitor.n_components
    assert not PCAMonitor.from_state_dict(PCAMonitor().state_dict()).fitted


def test_pca_is_deterministic(healthy):
    a, b = PCAMonitor().fit(healthy), PCAMonitor().fit(healthy.copy())
    assert np.array_equal(a.loadings, b.loadings) and a.q_limit == b.q_limit


# ---------------------------------------------------------------------------- RollingRule
def noise(n, seed, sensors=3):
    return np.random.default_rng(seed).normal(0.0, 1.0, (n, sensors))


def test_rolling_rule_flags_a_flat_line_after_the_configured_run():
    rule = RollingRule(window=20, flat_run=8).fit(noise(2000, 0))
    healthy = rule.score_batch(noise(300, 1))
    assert healthy.device.max() < 1.5  # near the healthy limits (the 99.9 % quantile, the longest run)
    stuck = np.tile(noise(1, 2)[0], (12, 1))
    stuck[:, 1] = noise(12, 3)[:, 1]  # sensor 1 keeps moving
    run, flagged = [], []
    for row in stuck:
        score = rule.score(row)
        run.append(rule.components[1, 0])
        flagged.append(score.sensor[0] >= 1.0)
    # The first stuck reading starts the run (it differs from the last healthy one): run k of 8.
    assert np.allclose(run, np.arange(1, 13) / 8)
    assert all(flagged[7:]) and np.argmax(np.array(run) >= 1.0) == 7  # a flat line at the 8th identical reading
    assert rule.components[1, 1] < 1.0  # the moving sensor: no flat line
    assert rule.components[1, 0] == run[-1]


def test_rolling_rule_fits_the_flat_run_and_flags_noise_and_range():
    quantised = np.round(noise(3000, 4, sensors=2) * 2) / 2  # repeats happen in healthy data
    rule = RollingRule(window=30).fit(quantised)
    assert np.all(rule.flat_runs >= 5) and np.all(rule.flat_runs % 1 == 0)
    rule.reset()
    rule.score_batch(noise(100, 5, sensors=2))
    noisy = rule.score_batch(noise(60, 6, sensors=2) * np.array([1.0, 8.0]))
    assert noisy.sensor[-1, 1] > 1.0 and rule.components[0, 1] > 1.0  # the variance rule
    assert rule.components[2, 1] > 1.0  # and out of range, most of the window
    assert noisy.sensor[-1, 0] < 1.0


def test_rolling_rule_holds_missing_values_and_round_trips_mid_stream():
    rule = RollingRule(window=10, flat_run=6).fit(noise(500, 7))
    rule.score_batch(noise(25, 8))
    again = RollingRule.from_state_dict(rule.state_dict())
    rest = noise(30, 9)
    rest[3:5, 2] = np.nan
    a, b = rule.score_batch(rest), again.score_batch(rest)
    assert np.array_equal(a.sensor, b.sensor) and np.all(np.isfinite(a.sensor))
    # Two missing readings hold the last value: a run of 3 identical readings.
    assert rule.components is not again.components
    fresh = RollingRule.from_state_dict(rule.state_dict())
    fresh.reset()
    held = fresh.score_batch(np.array([[0.0, 0, 0], [np.nan, 1, 1], [np.nan, 2, 2]]))
    assert held.sensor[2, 0] == pytest.approx(3 / 6)


def test_calibrate_monitor_sets_the_threshold_from_healthy_runs(healthy):
    monitor = PCAMonitor().fit(healthy)
    tail = calibrate_monitor(monitor, [correlated(3600, seed=s) for s in (10, 11)], 1.0, 0.5)
    assert monitor.threshold == tail.threshold and tail.hours == 2.0
    fresh = correlated(3600, seed=12)
    assert np.sum(monitor.score_batch(fresh).device >= monitor.threshold) < 20  # a handful, not hundreds
    shifted = fresh.copy()
    shifted[:, 2] += 1.0
    assert np.mean(monitor.score_batch(shifted).device >= monitor.threshold) > 0.9


# ---------------------------------------------------------------------------- River
@pytest.mark.parametrize("detector, params", [("ADWIN", {"delta": 0.002}), ("KSWIN", {"alpha": 1e-4, "seed": 3})])
def test_river_wrappers_flag_a_mean_shift_on_its_sensor(detector, params):
    rng = np.random.default_rng(0)
    healthy = rng.normal(0.0, 1.0, (1000, 3))
    monitor = methods.RiverDriftMonitor(detector, **params).fit(healthy)
    before = monitor.score_batch(rng.normal(0.0, 1.0, (400, 3)))
    shifted = rng.normal(0.0, 1.0, (400, 3))
    shifted[:, 1] += 2.0
    after = monitor.score_batch(shifted)
    assert before.sensor.sum() <= 1  # quiet on healthy data
    assert after.sensor[:200, 1].sum() >= 1 and after.sensor[:, [0, 2]].sum() <= 1
    assert np.array_equal(after.device, after.sensor.max(axis=1))
    again = methods.RiverDriftMonitor.from_state_dict(monitor.state_dict())
    more = rng.normal(0.0, 1.0, (50, 3))
    assert np.array_equal(again.score_batch(more).sensor, monitor.score_batch(more).sensor)


def test_calibrate_river_picks_the_most_sensitive_delta_within_the_target():
    rng = np.random.default_rng(1)
    runs = [rng.normal(0.0, 1.0, (1500, 2)) for _ in range(2)]
    chosen, rows = methods.calibrate_river("ADWIN", "delta", (0.5, 1e-3, 1e-6), runs, runs[0], 1.0, 30.0)
    assert [row["delta"] for row in rows] == [0.5, 1e-3, 1e-6]
    assert chosen["target_reached"] and rows[1]["per_hour"] <= 30.0 and chosen["delta"] >= 1e-3
    assert rows[0]["false_alarms"] >= rows[2]["false_alarms"]


# ---------------------------------------------------------------------------- as benchmark methods
SMALL = streams.BenchConfig(snapshot_every=25, warmup_steps=200, span_steps=600, pending_s=10.0, resolve_s=20.0,
                            detect_within_s=300.0, false_alarms_per_hour=1.0)


def fake_session(config, seed, n_steps, faults):
    """A session's records as the benchmark keeps them, without learning (the raw-reading
    methods read only the snapshot indices, times and faults)."""
    def snapshots(first, last):
        index = np.arange(first, last, config.snapshot_every)
        return {"snapshot_index": index, "snapshot_t": index * config.step_s}

    branches = [{"fault": asdict(f), **snapshots((f.onset // config.snapshot_every + 1) * config.snapshot_every,
                                                  f.onset + f.duration)} for f in faults]
    return {"seed": seed, "n_steps": n_steps, "hours": n_steps * config.step_s / 3600,
            "healthy": snapshots(config.snapshot_every - 1, n_steps), "branches": branches}


def test_pca_runs_as_a_benchmark_method_beside_the_others():
    calibration = [fake_session(SMALL, 101, 2000, [])]
    make = lambda: PCAMonitor(variance=0.9)  # noqa: E731
    tail = methods.calibrate_reading_method(SMALL, calibration, make)
    assert np.isfinite(tail.threshold) and tail.threshold > 0
    broken = streams.FaultSpec("broken", "elbow", "elbow", onset=1200, duration=300, level=None, seed=5)
    session = fake_session(SMALL, 1, 1800, [broken])
    method = methods.ReadingMonitorMethod("pca", SMALL, make, tail.threshold)
    (run,) = scoring.alert_runs(SMALL, [session], method)
    (fired,) = run["branches"]
    implicated = {sensor for _, keys in fired for _, sensor in keys}
    assert fired and fired[0][0] >= broken.onset and implicated & set(broken.sensors)
    # The healthy run, judged by the same method, fires less (within 1,000 readings after the baseline).
    assert len(run["healthy"]) <= 2
