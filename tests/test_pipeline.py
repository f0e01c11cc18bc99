"""engine.pipeline.HordePipeline: the batch form equals one reading at a time, and the pipeline
equals its parts (normaliser, coder, Horde) driven by hand.

The detection benchmark and ``hordewatch calibrate`` learn with ``learn_batch`` for speed;
the service learns one reading at a time. These tests are what allows that.
"""

from __future__ import annotations

import numpy as np
import pytest

from engine.coding import SelectiveKanervaCoder
from engine.datasets import MinMaxNormaliser
from engine.horde import Horde
from engine.mpl import MPL_SENSORS, SENSOR_NAMES, MPLSession
from engine.pipeline import HordePipeline, state_digest
from engine.profile import EngineProfile

LOW = [spec.low for spec in MPL_SENSORS]
HIGH = [spec.high for spec in MPL_SENSORS]


@pytest.fixture(scope="module")
def stream():
    session = MPLSession(duration_s=120.0, seed=4).generate()
    values = session.values.copy()
    # Some readings outside the declared ranges, so that clipping is part of what is compared.
    values[50:60, :4] = np.array(HIGH[:4]) + 5.0
    values[70:75, 4:8] = np.array(LOW[4:8]) - 5.0
    return session.times, values


def pipeline_of(profile: EngineProfile, snapshot_every: int = 50) -> HordePipeline:
    return HordePipeline(LOW, HIGH, profile, SENSOR_NAMES, snapshot_every=snapshot_every)


def assert_same_reading(a, b):
    assert (a.t, a.skipped, a.after_gap) == (b.t, b.skipped, b.after_gap)
    assert np.array_equal(a.predictions, b.predictions)
    assert (a.td_errors is None) == (b.td_errors is None)
    if a.td_errors is not None:
        assert np.array_equal(a.td_errors, b.td_errors)
    assert (a.snapshot is None) == (b.snapshot is None)
    if a.snapshot is not None:
        assert (a.snapshot.step, a.snapshot.t) == (b.snapshot.step, b.snapshot.t)
        assert np.array_equal(a.snapshot.updated_step_sizes, b.snapshot.updated_step_sizes)
        assert np.array_equal(a.snapshot.updated, b.snapshot.updated)


@pytest.mark.parametrize("profile", [
    EngineProfile(),                                      # the service's default (4,000 prototypes)
    EngineProfile(prototypes=600, dtype="float32", seed=3),
    EngineProfile(prototypes=600, learner="td", lam=0.5),
], ids=["default", "float32", "td-lambda"])
def test_learn_batch_equals_learn_one_reading_at_a_time(stream, profile):
    times, values = stream
    one = pipeline_of(profile)
    singles = [one.learn(t, row) for t, row in zip(times, values)]
    batched = pipeline_of(profile)
    readings = []
    # Uneven batches, one of a single reading: the batch boundaries must not matter.
    for start, stop in ((0, 1), (1, 64), (64, 65), (65, 300), (300, len(times))):
        readings += batched.learn_batch(times[start:stop], values[start:stop])
    assert len(readings) == len(singles) == len(times)
    for a, b in zip(singles, readings):
        assert_same_reading(a, b)
    assert sum(reading.snapshot is not None for reading in readings) == (len(times) - 1) // 50
    assert batched.steps == one.steps == len(times) - 1
    assert batched.digest() == one.digest()
    assert np.array_equal(batched.predict(), one.predict())


@pytest.mark.parametrize("profile", [EngineProfile(), EngineProfile(prototypes=600, learner="td", lam=0.5)],
                         ids=["default", "td-lambda"])
def test_learn_batch_equals_learn_with_missing_values_and_gaps(stream, profile):
    """Invariants 5 and 6 in a batch: NaN held, all-missing readings skipped, a new episode
    after each gap, the same as one reading at a time (more cases: tests/test_missing_and_gaps.py)."""
    times, values = stream[0].copy(), stream[1].copy()
    rng = np.random.default_rng(8)
    values[rng.random(values.shape) < 0.1] = np.nan
    values[[0, 64, 65, 200]] = np.nan  # whole readings missing: the first, at a batch edge, inside one
    times[66:] += 120.0                # a gap right after two skipped readings, at a batch's start
    times[301:] += 30.0                # and one inside a batch
    one, batched = (HordePipeline(LOW, HIGH, profile, SENSOR_NAMES, snapshot_every=50, max_gap_s=5.0)
                    for _ in range(2))
    singles = [one.learn(t, row) for t, row in zip(times, values)]
    readings = []
    for start, stop in ((0, 1), (1, 64), (64, 66), (66, 300), (300, len(times))):
        readings += batched.learn_batch(times[start:stop], values[start:stop])
    for a, b in zip(singles, readings):
        assert_same_reading(a, b)
        assert (a.skipped, a.after_gap) == (b.skipped, b.after_gap)
    assert [index for index, reading in enumerate(readings) if reading.after_gap] == [66, 301]
    assert (batched.gaps, batched.skipped_readings) == (one.gaps, one.skipped_readings) == (2, 4)
    assert batched.steps == one.steps == len(times) - 4 - 3
    assert batched.digest() == one.digest()


def test_the_pipeline_is_its_parts_driven_one_reading_at_a_time(stream):
    """Not the docstring's example: the normaliser, coder and Horde wired by hand give the
    pipeline's predictions, snapshots and digest (so the digest of crash recovery is unchanged)."""
    times, values = stream
    profile = EngineProfile(prototypes=800, seed=5)
    pipeline = pipeline_of(profile, snapshot_every=40)
    batched = pipeline_of(profile, snapshot_every=40)
    batched.learn_batch(times, values)

    normaliser = MinMaxNormaliser.from_ranges(LOW, HIGH)
    coder = SelectiveKanervaCoder(n_dims=len(LOW), n_prototypes=800, n_active=profile.n_active, seed=5)
    horde = Horde(n_gvfs=len(LOW), n_features=coder.n_features, learner="tidbd", gamma=profile.gamma,
                  lam=profile.lam, alpha=1 / profile.n_active, theta=profile.theta, tau=profile.tau)
    last = None
    for t, row in zip(times, values):
        learned = pipeline.learn(t, row)
        observation = np.clip((row - np.array(LOW)) / (np.array(HIGH) - np.array(LOW)), 0.0,
                              np.nextafter(1.0, 0.0))
        assert np.allclose(pipeline.normalise(row), observation, rtol=0, atol=1e-15)
        observation = normaliser.transform(row, count_clipped=False)
        active = coder.encode(observation)
        if last is not None:
            td_errors = horde.update(last, active, observation)
            assert np.array_equal(learned.td_errors, td_errors)
        last = active
        assert np.array_equal(learned.predictions, horde.predict(active))
        if learned.snapshot is not None:
            assert horde.steps % 40 == 0 and learned.snapshot.step == horde.steps
            # the learned features' columns of the whole matrix, bit for bit
            assert np.array_equal(learned.snapshot.updated_step_sizes, horde.step_sizes()[:, horde.updated_features()])
            assert np.array_equal(learned.snapshot.updated, horde.updated_features())
    assert pipeline.digest() == state_digest(horde.state_dict(), last) == batched.digest()


def test_a_restored_pipeline_continues_bit_for_bit(stream):
    times, values = stream
    profile = EngineProfile(prototypes=600)
    whole = pipeline_of(profile)
    whole.learn_batch(times, values)
    first = pipeline_of(profile)
    first.learn_batch(times[:200], values[:200])
    restored = HordePipeline.from_state_dict(first.state_dict())
    assert restored.digest() == first.digest()
    restored.learn_batch(times[200:], values[200:])
    assert restored.digest() == whole.digest()
