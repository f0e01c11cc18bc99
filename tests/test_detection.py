"""engine.detection: the statistic's invariances, attribution, latching, saving, calibration."""

from __future__ import annotations

import json

import numpy as np
import pytest

from engine.detection import StepSizeDivergence, TailCalibration, calibrate_threshold, log_step_size_means

N_GVFS = 12


def healthy_stream(n: int, seed: int = 0) -> np.ndarray:
    """Per-GVF mean log step sizes of a healthy device: per-GVF levels plus small wobble."""
    rng = np.random.default_rng(seed)
    levels = -4.7 + 0.1 * rng.standard_normal(N_GVFS)
    return levels + 0.002 * rng.standard_normal((n, N_GVFS))


FIT = 40


def fitted_detector(stream: np.ndarray, **kwargs) -> StepSizeDivergence:
    """A detector whose baseline is fitted on the first FIT snapshots of ``stream``."""
    detector = StepSizeDivergence(window=5, threshold=8.0, **kwargs)
    for log_means in stream[:FIT]:
        detector.update(log_means)
    detector.fit_baseline()
    return detector


def test_what_moves_every_gvf_alike_cancels():
    stream = healthy_stream(FIT + 30, seed=1)
    detector, shifted = fitted_detector(stream), fitted_detector(stream)
    for row, log_means in enumerate(stream[FIT:]):
        score = detector.update(log_means)
        # The same stream with every GVF's level drifting together, fast: the same statistics.
        shifted_score = shifted.update(log_means + 0.05 * row)
    assert np.allclose(score.statistics, shifted_score.statistics, atol=1e-9)
    assert not score.diverged


def test_a_falling_gvf_is_implicated_falling_and_a_rising_one_rising():
    stream = healthy_stream(FIT + 20, seed=2)
    detector = fitted_detector(stream)
    stream = stream[FIT:]
    stream[10:, 3] -= np.linspace(0.05, 0.5, 10)  # GVF 3's step sizes fall
    stream[10:, 7] += np.linspace(0.05, 0.5, 10)  # GVF 7's rise
    scores = [detector.update(log_means) for log_means in stream]
    assert all(not score.diverged for score in scores[:10])
    last = scores[-1]
    assert last.falling == [3] and last.rising == [7]
    assert last.statistics[3] < -last.threshold and last.statistics[7] > last.threshold
    assert last.device_statistic == pytest.approx(np.max(np.abs(last.statistics)))


def test_attribution_keeps_only_sensors_near_the_strongest():
    stream = healthy_stream(FIT + 12, seed=3)
    detector = fitted_detector(stream, attribution_ratio=0.5)
    stream = stream[FIT:]
    stream[6:, 0] -= 1.0   # the faulty sensor: a large fall
    stream[6:, 1] -= 0.15  # a bystander moved a little through the shared features
    score = [detector.update(log_means) for log_means in stream][8]  # the shift is inside the window
    assert abs(score.statistics[1]) > detector.threshold  # beyond the threshold on its own ...
    assert score.falling == [0]  # ... but far weaker than the strongest: not implicated


def test_a_settled_fault_stays_latched_and_recovery_is_not_a_new_fault():
    stream = healthy_stream(FIT + 8, seed=4)
    detector = fitted_detector(stream, hold=10)
    stream = list(stream[FIT:])
    fallen = stream[-1].copy()
    fallen[5] -= 0.6
    stream += [fallen] * 12  # falls, then stays down: the windowed change fades to zero
    scores = [detector.update(log_means) for log_means in stream]
    assert scores[-1].falling == [5] and detector.latched == {5: -1}
    recovered = fallen.copy()
    recovered[5] += 0.6
    after = [detector.update(recovered) for _ in range(8)]
    # Coming back up is a large rise over the window, but the sensor is latched falling.
    assert all(5 not in score.rising for score in after)
    assert after[-1].falling == [] and detector.latched == {}


def test_a_latch_is_released_a_hold_after_the_change_ended():
    # TIDBD's step sizes need not come back after a repair: a sensor that fell and stays
    # down is implicated while the change is in the window and for ``hold`` snapshots more,
    # then released (its new level is its normal), and does not come back on its own.
    stream = healthy_stream(FIT + 8, seed=4)
    detector = fitted_detector(stream, hold=3)
    stream = list(stream[FIT:])
    fallen = stream[-1].copy()
    fallen[5] -= 0.6
    scores = [detector.update(log_means) for log_means in stream + [fallen] * 20]
    implicated = [score is not None and 5 in score.falling for score in scores]
    fall = len(stream)  # the windowed change sees the fall for `window` snapshots, then the hold
    assert not any(implicated[:fall])
    assert all(implicated[fall:fall + detector.window + 3])
    assert not any(implicated[fall + detector.window + 3:]) and detector.latched == {}
    # a new change of the same sensor is implicated again
    again = fallen.copy()
    again[5] -= 0.6
    assert any(5 in detector.update(again).falling for _ in range(6))


def test_an_old_latch_without_its_hold_count_is_restored():
    stream = healthy_stream(FIT + 15, seed=5)
    detector = fitted_detector(stream)
    stream = stream[FIT:]
    stream[5:, 2] -= 0.5
    for log_means in stream[:8]:
        detector.update(log_means)
    state = json.loads(json.dumps(detector.state_dict()))
    assert state["latched"] and all(len(entry) == 4 for entry in state["latched"])
    del state["hold"]
    state["latched"] = [entry[:3] for entry in state["latched"]]  # as saved before the hold existed
    restored = StepSizeDivergence.from_state_dict(state)
    assert restored.latched == detector.latched and restored.hold == restored.window


def test_the_state_round_trips_through_json_and_continues_bit_for_bit():
    stream = healthy_stream(FIT + 15, seed=5)
    detector = fitted_detector(stream)
    detector.features_for(np.array([True, False, True, True]))
    stream = stream[FIT:]
    stream[5:, 2] -= 0.5
    for log_means in stream[:8]:
        detector.update(log_means)
    restored = StepSizeDivergence.from_state_dict(json.loads(json.dumps(detector.state_dict())))
    assert restored.latched == detector.latched
    assert np.array_equal(restored.features, detector.features)
    for log_means in stream[8:]:
        a, b = detector.update(log_means), restored.update(log_means)
        assert np.array_equal(a.statistics, b.statistics) and a.falling == b.falling


def test_the_means_are_over_the_features_fixed_when_the_sample_began():
    detector = StepSizeDivergence(window=2)
    step_sizes = np.array([[0.01, 0.01, 1.0], [0.02, 0.02, 1.0]])
    detector.update_step_sizes(step_sizes, np.array([True, True, False]))
    # A feature updated later (step size 1.0) stays out of the means until the next baseline.
    detector.update_step_sizes(step_sizes, np.array([True, True, True]))
    assert detector.features.tolist() == [True, True, False]
    assert np.allclose(detector._levels[-1], detector._levels[0])
    detector.set_baseline(None)
    assert detector.features is None


def test_log_step_size_means_needs_no_updated_feature():
    step_sizes = np.full((2, 3), np.exp(-4.0))
    assert log_step_size_means(step_sizes, np.zeros(3, dtype=bool)).tolist() == [-4.0, -4.0]


def test_bad_input_is_refused_and_changes_nothing():
    detector = fitted_detector(healthy_stream(FIT))
    before = json.dumps(detector.state_dict())
    with pytest.raises(ValueError, match="finite"):
        detector.update(np.full(N_GVFS, np.nan))
    with pytest.raises(ValueError, match=f"expected {N_GVFS} GVFs"):
        detector.update(np.zeros(N_GVFS + 1))
    assert json.dumps(detector.state_dict()) == before
    with pytest.raises(ValueError, match="at least"):
        StepSizeDivergence(window=5).fit_baseline()


def test_calibration_meets_its_false_alarm_target_on_fresh_healthy_data():
    """Calibrate on some healthy runs, count excursions above the threshold on others."""
    rng = np.random.default_rng(6)

    def run(n):  # a correlated, heavy-ish tailed healthy device statistic
        noise = np.abs(rng.standard_t(5, n))
        return np.convolve(noise, np.ones(3) / 3, mode="same") * 2

    per_hour = 136  # snapshots per hour at the MPL's rate
    calibration = [run(per_hour * 8) for _ in range(20)]
    tail = calibrate_threshold(calibration, hours=160.0, false_alarms_per_hour=1 / 8)
    assert isinstance(tail, TailCalibration) and tail.threshold > tail.level
    fresh = [run(per_hour * 8) for _ in range(60)]
    excursions = sum(int(np.sum(np.diff((r > tail.threshold).astype(int)) == 1) + (r[0] > tail.threshold))
                     for r in fresh)
    rate = excursions / 480.0
    assert rate <= 3 * (1 / 8)  # within the sampling error of 480 h at a target of 1 per 8 h
    assert tail.p_value(tail.threshold) == pytest.approx((1 / 8) / tail.snapshots_per_hour)
    assert tail.p_value(0.0) <= 1.0
