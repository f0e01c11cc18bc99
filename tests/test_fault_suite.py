"""Tests of the fault suite (engine.faults: SensorProfile, the profile-relative faults, MotionRule and
draw_onsets), on synthetic streams with known noise and quantisation, on the UR3 CobotOps recording
(read by path: the tests that need it fail if it is missing) and on a simulated MPL session."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bench.shared_data import UR3_COBOTOPS
from engine.datasets import CsvDialect, read_csv
from engine.faults import (
    FAULT_SUITE, AddedNoise, BiasStep, BrokenNoise, Broken, Dropouts, FaultChain, GainChange, MotionRule,
    SensorProfile, SlowDrift, Spikes, Stuck, StuckAtLast, StuckAtLevel, draw_onsets, estimate_quantisation)
from engine.mpl import MPLSession, session_periods

UR3 = UR3_COBOTOPS
UR3_DIALECT = CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso",
                         ignore=("Num", "cycle", "Robot_ProtectiveStop", "grip_lost"))
SIGMA, STEP, PERIOD = 0.5, 0.1, 2.0


def synthetic(n: int, seed: int) -> np.ndarray:
    """Three sensors: a slow sine + N(0, SIGMA) quantised at STEP; the same continuous; and a
    temperature-like sensor quantised at STEP that rarely changes (a slow ramp)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    slow = 3.0 * np.sin(2 * np.pi * t / 2000.0)
    quantised = np.round((10.0 + slow + rng.normal(0, SIGMA, n)) / STEP) * STEP
    continuous = -5.0 + slow + rng.normal(0, SIGMA, n)
    temperature = np.round((30.0 + t / n) / STEP) * STEP
    return np.column_stack([quantised, continuous, temperature])


@pytest.fixture(scope="module")
def healthy():
    return synthetic(4000, seed=0)


@pytest.fixture(scope="module")
def profile(healthy):
    return SensorProfile.estimate(healthy, sample_period_s=PERIOD, sensor_names=["q", "c", "temp"])


@pytest.fixture(scope="module")
def stream():
    """Another healthy stretch of the same sensors, for the faults to act on."""
    return synthetic(4000, seed=1)


@pytest.fixture(scope="module")
def ur3():
    assert UR3.exists(), f"the UR3 CobotOps recording is needed at {UR3} (see its README)"
    return read_csv(UR3, UR3_DIALECT)


# ---------------------------------------------------------------------------- the profile
def test_profile_estimates_noise_quantisation_range_and_level(healthy, profile):
    # The MAD of first differences / sqrt(2): the white noise's std, within 5 % (4,000 readings).
    assert profile.noise[:2] == pytest.approx([SIGMA, SIGMA], rel=0.05)
    # Quantisation: exactly the grid step where there is one, 0 for the continuous sensor.
    assert profile.step[0] == pytest.approx(STEP, abs=1e-9) and profile.step[1] == 0.0
    assert profile.step[2] == pytest.approx(STEP, abs=1e-9)
    # A quantised sensor that rarely changes: the MAD is 0, the noise floor is step / sqrt(12).
    assert profile.noise[2] == pytest.approx(STEP / math.sqrt(12))
    assert np.array_equal(profile.level, np.median(healthy, axis=0))
    assert np.array_equal(profile.low, np.percentile(healthy, 1, axis=0))
    assert np.array_equal(profile.high, np.percentile(healthy, 99, axis=0))
    assert np.array_equal(profile.span, profile.high - profile.low)
    assert profile.sample_period_s == PERIOD
    again = SensorProfile.from_state_dict(profile.state_dict())
    assert again.state_dict() == profile.state_dict()


def test_profile_ignores_missing_values_and_differences_across_gaps():
    values = synthetic(3000, seed=2)
    times = np.arange(3000) * 1.0
    times[1500:] += 3600.0  # an hour's gap
    values[1500:, 1] += 100.0  # a jump across it: not noise
    values[::7, 0] = np.nan
    with_gap = SensorProfile.estimate(values, times=times)
    assert with_gap.sample_period_s == 1.0 and with_gap.noise[1] == pytest.approx(SIGMA, rel=0.06)
    assert np.isfinite(with_gap.noise).all() and with_gap.step[0] == pytest.approx(STEP, abs=1e-9)


def test_quantisation_ignores_float_noise_and_needs_a_grid():
    rng = np.random.default_rng(3)
    speeds = np.where(rng.random(2000) < 0.4, 1.4e-45, rng.normal(0, 0.3, 2000))  # the UR3's resting speeds
    assert estimate_quantisation(speeds) == 0.0
    grid = np.round(rng.normal(0, 1, 2000) / 0.25) * 0.25
    assert estimate_quantisation(grid) == 0.25
    assert estimate_quantisation(grid + 1e-3 * rng.normal(size=2000)) == 0.0  # off the grid: continuous


# ---------------------------------------------------------------------------- magnitudes
START, END = 1000, 3000


def faulty_part(fault, stream):
    out = fault.apply(stream)
    return out[START:END, fault.sensors], stream[START:END, fault.sensors]


def test_stuck_at_last_is_exactly_flat_or_quantisation_noise(profile, stream):
    flat, _ = faulty_part(StuckAtLast([0, 1, 2], 0.0, profile, start=START, end=END), stream)
    assert np.array_equal(flat, np.broadcast_to(stream[START - 1], flat.shape))
    # magnitude 1: noise of the healthy level around the held value, on the sensor's grid.
    noisy, _ = faulty_part(StuckAtLast([0, 1], 1.0, profile, start=START, end=END, seed=4), stream)
    dither = noisy - stream[START - 1, :2]
    assert dither.std(axis=0) == pytest.approx(profile.noise[:2], rel=0.06)
    assert abs(dither.mean(axis=0)).max() < 4 * SIGMA / math.sqrt(END - START)
    on_grid = dither[:, 0] / STEP
    assert np.allclose(on_grid, np.round(on_grid), atol=1e-6)


def test_stuck_at_last_holds_the_last_finite_reading(profile, stream):
    values = stream.copy()
    values[START - 3 : START, 0] = np.nan
    out = StuckAtLast([0], 0.0, profile, start=START).apply(values)
    assert np.all(out[START:, 0] == stream[START - 4, 0])
    streamed = np.array([fault_row for fault_row in _stream(StuckAtLast([0], 0.0, profile, start=START), values)])
    assert np.array_equal(streamed, out, equal_nan=True)


@pytest.mark.parametrize("magnitude", [-0.3, 0.0, 0.25, 5.0])
def test_stuck_at_level_is_an_in_range_level_on_the_grid(profile, stream, magnitude):
    part, _ = faulty_part(StuckAtLevel([0, 1], magnitude, profile, start=START, end=END), stream)
    expected = np.clip(profile.level[:2] + magnitude * profile.span[:2], profile.low[:2], profile.high[:2])
    expected[0] = np.round(expected[0] / profile.step[0]) * profile.step[0]
    assert np.array_equal(part, np.broadcast_to(expected, part.shape))
    assert np.all(profile.low[:2] - STEP <= part) and np.all(part <= profile.high[:2] + STEP)


def test_broken_noise_is_magnitude_ranges_of_noise_around_the_level(profile, stream):
    part, _ = faulty_part(BrokenNoise([0, 1, 2], 2.0, profile, start=START, end=END, seed=5), stream)
    assert part.std(axis=0) / profile.span == pytest.approx([2.0] * 3, rel=0.06)
    assert np.all(np.abs(part.mean(axis=0) - profile.level) < 4 * 2 * profile.span / math.sqrt(END - START))


def test_added_noise_is_magnitude_noise_levels(profile, stream):
    fault = AddedNoise([0, 1], 2.0, profile, start=START, end=END, seed=6)
    part, clean = faulty_part(fault, stream)
    # The added noise's std is 2 x the healthy noise level ...
    assert (part - clean).std(axis=0) / profile.noise[:2] == pytest.approx([2.0, 2.0], rel=0.05)
    # ... so the reading's own noise (re-estimated on the faulty stretch) is sqrt(1 + 2**2) x.
    faulty = SensorProfile.estimate(fault.apply(stream)[START:END], sample_period_s=PERIOD)
    assert faulty.noise[:2] / profile.noise[:2] == pytest.approx([math.sqrt(5)] * 2, rel=0.08)


@pytest.mark.parametrize("unit, field", [("noise", "noise"), ("range", "span")])
def test_bias_step_adds_magnitude_noise_levels_or_ranges(profile, stream, unit, field):
    part, clean = faulty_part(BiasStep([0, 1, 2], 3.0, profile, unit=unit, start=START, end=END), stream)
    assert np.allclose(part - clean, 3.0 * getattr(profile, field), rtol=0, atol=1e-12)


def test_slow_drift_is_magnitude_ranges_per_hour_of_device_time(profile, stream):
    part, clean = faulty_part(SlowDrift([0, 1], 0.5, profile, start=START, end=END), stream)
    hours = np.arange(1, END - START + 1) * PERIOD / 3600
    assert np.allclose(part - clean, 0.5 * profile.span[:2] * hours[:, None], rtol=1e-12, atol=1e-12)
    one_hour = int(3600 / PERIOD) - 1  # the 1,800th faulty reading: an hour of device time
    assert np.allclose((part - clean)[one_hour], 0.5 * profile.span[:2])


def test_gain_change_scales_around_the_level(profile, stream):
    part, clean = faulty_part(GainChange([0, 1], 0.5, profile, start=START, end=END), stream)
    assert np.allclose(part - profile.level[:2], 1.5 * (clean - profile.level[:2]), rtol=1e-12, atol=1e-12)
    assert part.std(axis=0) / clean.std(axis=0) == pytest.approx([1.5, 1.5], rel=1e-9)


@pytest.mark.parametrize("length", [1, 10])
def test_dropouts_miss_magnitude_of_the_readings_in_bursts(profile, stream, length):
    fault = Dropouts([0, 1], 0.2, profile, length=length, start=START, end=END, seed=7)
    part, clean = faulty_part(fault, stream)
    missing = np.isnan(part)
    assert abs(missing.mean() - 0.2) < 4 * math.sqrt(0.2 * 0.8 / (missing.size / length))
    assert np.array_equal(part[~missing], clean[~missing])
    blocks = missing[: (END - START) // length * length].reshape(-1, length, 2)
    assert np.all(blocks.all(axis=1) | ~blocks.any(axis=1))  # whole bursts of `length` readings


def test_spikes_add_magnitude_ranges_at_the_rate(profile, stream):
    part, clean = faulty_part(Spikes([0, 1], 1.0, profile, rate=0.05, start=START, end=END, seed=8), stream)
    added = part - clean
    spiked = added != 0
    assert abs(spiked.mean() - 0.05) < 4 * math.sqrt(0.05 * 0.95 / spiked.size)
    assert np.allclose(np.abs(added[spiked]), np.broadcast_to(profile.span[:2], added.shape)[spiked])
    assert 0.3 < (added[spiked] > 0).mean() < 0.7  # both signs


# ---------------------------------------------------------------------------- every class
def every_fault(profile, start=START, end=END, seed=1):
    return [
        StuckAtLast([0, 2], 0.0, profile, start=start, end=end),
        StuckAtLast(["q", "c"], 1.0, profile, start=start, end=end, seed=seed),
        StuckAtLevel([1], 0.3, profile, start=start, end=end, dither=0.5, seed=seed),
        BrokenNoise([0, 1, 2], 2.0, profile, start=start, end=end, seed=seed),
        AddedNoise([1], 2.0, profile, start=start, end=end, seed=seed),
        BiasStep([2], 4.0, profile, start=start, end=end),
        SlowDrift([0], 0.5, profile, start=start, end=end),
        GainChange([1], -0.5, profile, start=start, end=end),
        Dropouts([0, 1], 0.3, profile, length=3, start=start, end=end, seed=seed),
        Spikes([2], 1.5, profile, rate=0.1, start=start, end=end, seed=seed),
    ]


def _stream(fault, values):
    return [fault(step, row) for step, row in enumerate(values)]


def test_the_suite_lists_every_class(profile):
    assert {type(fault).__name__ for fault in every_fault(profile)} == set(FAULT_SUITE)


@pytest.mark.parametrize("index", range(10))
@pytest.mark.parametrize("end", [END, None])
def test_streaming_equals_the_whole_array_bit_for_bit(profile, stream, index, end):
    values = stream.copy()
    values[START - 5 : START + 5, 1] = np.nan  # missing values go through
    fault = every_fault(profile, end=end)[index]
    batch = fault.apply(values)
    assert np.array_equal(np.array(_stream(fault, values)), batch, equal_nan=True)
    # The noise does not depend on where the stream is cut (a stream that starts mid-fault).
    if not isinstance(fault, (StuckAtLast, StuckAtLevel)):
        tail = np.array([fault(step, values[step]) for step in range(2000, 2010)])
        assert np.array_equal(tail, batch[2000:2010], equal_nan=True)


def test_a_chain_streams_as_it_applies(profile, stream):
    chain = FaultChain(every_fault(profile)[:4] + [Broken([0], start=3500, seed=3)])
    assert np.array_equal(np.array(_stream(chain, stream)), chain.apply(stream), equal_nan=True)


@pytest.mark.parametrize("index", range(10))
def test_start_and_end_are_respected_and_the_input_unchanged(profile, stream, index):
    fault = every_fault(profile)[index]
    original = stream.copy()
    out = fault.apply(stream)
    assert np.array_equal(stream, original)
    assert np.array_equal(out[:START], stream[:START]) and np.array_equal(out[END:], stream[END:])
    others = np.setdiff1d(np.arange(3), fault.sensors)
    assert np.array_equal(out[:, others], stream[:, others])
    assert not np.array_equal(out[START:END, fault.sensors], stream[START:END, fault.sensors], equal_nan=True)


@pytest.mark.parametrize("index", [1, 2, 3, 4, 8, 9])
def test_random_faults_are_deterministic_by_seed(profile, stream, index):
    a, b = every_fault(profile, seed=11)[index].apply(stream), every_fault(profile, seed=11)[index].apply(stream)
    c = every_fault(profile, seed=12)[index].apply(stream)
    assert np.array_equal(a, b, equal_nan=True) and not np.array_equal(a, c, equal_nan=True)


def test_the_papers_stuck_and_broken_keep_their_numbers():
    """The reproduction uses Stuck and Broken: these are their values before the suite was added."""
    assert Stuck([0], start=0, seed=1).apply(np.zeros((3, 1)))[:, 0].tolist() == [
        0.23531109225056235, 0.6622028111726632, 1.027391295946591]
    assert Broken([0], seed=2).apply(np.zeros((2, 1)))[:, 0].tolist() == [3.900213834730284, 5.293250008913652]


def test_bad_parameters_are_refused(profile):
    with pytest.raises(ValueError, match="end"):
        BiasStep([0], 1.0, profile, start=10, end=10)
    with pytest.raises(ValueError, match="rate"):
        Dropouts([0], 1.5, profile)
    with pytest.raises(ValueError, match="unit"):
        BiasStep([0], 1.0, profile, unit="volts")
    with pytest.raises(IndexError):
        BiasStep([3], 1.0, profile)
    with pytest.raises(KeyError):
        BiasStep(["nope"], 1.0, profile)


# ---------------------------------------------------------------------------- onsets
def test_onsets_on_the_ur3_land_in_moving_and_resting_stretches(ur3):
    rule = MotionRule().fit(ur3)
    moving_mask, resting_mask = rule.moving(ur3), rule.resting(ur3)
    assert 0.3 < moving_mask.mean() < 0.8 and not np.any(moving_mask & resting_mask)
    speeds = [i for i, name in enumerate(ur3.sensor_names) if name.startswith("Speed_")]
    speed = np.abs(ur3.values[:, speeds])  # NaN where missing
    after = {}
    for state, mask in (("moving", moving_mask), ("resting", resting_mask)):
        onsets = draw_onsets(ur3, 30, state, rule, seed=3)
        assert len(set(onsets.tolist())) == 30 and np.all(np.diff(onsets) > 0)
        assert np.all(mask[onsets]) and np.all(mask[onsets + rule.window])
        assert np.array_equal(onsets, draw_onsets(ur3, 30, state, rule, seed=3))
        after[state] = np.nanmean(speed[np.concatenate([np.arange(t, t + rule.window) for t in onsets])])
    # An independent check: the joints turn faster after moving onsets than after resting ones.
    assert after["moving"] > 2 * after["resting"]


def test_onsets_on_a_simulated_mpl_session_match_its_rest_and_movement_periods():
    session = MPLSession(duration_s=1800.0, seed=4).generate()
    movement = np.zeros(session.n_steps, dtype=bool)
    for period in session_periods(session.n_steps):
        if period.name.startswith("movement"):
            movement[period.start : period.stop] = True
    rule = MotionRule().fit(session)
    assert (rule.moving(session) == movement).mean() > 0.9
    moving = draw_onsets(session, 30, "moving", rule, seed=5, first=200)
    resting = draw_onsets(session, 30, "resting", rule, seed=5, first=200)
    assert moving.min() >= 200 and movement[moving].mean() >= 0.9 and (~movement[resting]).mean() >= 0.9
    with pytest.raises(ValueError, match="onsets"):
        draw_onsets(session, 10_000, "moving", rule)


def test_ur3_profile_facts(ur3):
    """What the suite's units are on a real arm at 1 Hz (reported in the issue)."""
    profile = SensorProfile.estimate(ur3)
    names = ur3.sensor_names
    temperatures = [i for i, name in enumerate(names) if name.startswith("Temperature")]
    continuous = [i for i, name in enumerate(names) if not name.startswith("Temperature")]
    assert len(temperatures) == 6 and np.allclose(profile.step[temperatures], 0.0625)
    assert np.allclose(profile.noise[temperatures], 0.0625 / math.sqrt(12))
    assert np.all(profile.step[continuous] == 0.0) and np.all(profile.noise[continuous] > 0)
    assert profile.sample_period_s == pytest.approx(1.005, abs=1e-3)
    # A fault given by sensor name, on the recording, streams as it applies.
    fault = AddedNoise(["Current_J1", "Temperature_J1"], 3.0, profile, start=100, end=400, seed=1)
    values = ur3.values[:500]
    assert np.array_equal(np.array(_stream(fault, values)), fault.apply(values), equal_nan=True)
