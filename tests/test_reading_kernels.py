"""engine.reading_kernels: one compiled pass gives the numpy path's bits (hold, then normaliser).

HordePipeline.learn prepares every reading with the compiled pass; learn_batch, the hold and
the normaliser keep the numpy path. Here the two are compared value by value, signs of zeros
included, and on the state the hold keeps.
"""

from __future__ import annotations

import numpy as np
import pytest

from engine import reading_kernels
from engine.datasets import MinMaxNormaliser, MissingValueHold
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile

pytestmark = pytest.mark.skipif(not reading_kernels.AVAILABLE, reason="numba is a dependency: CI has it")

LOW = np.array([0.0, -1.0, 2.0, 5.0, 0.0, -3.0])
HIGH = np.array([1.0, 1.0, 2.0, 9.0, 1e-300, 3.0])  # sensor 2 has an empty range, sensor 4 a tiny one


def special_readings(rng, n=400):
    values = rng.uniform(-4.0, 10.0, size=(n, LOW.size))
    choices = np.array([np.nan, -0.0, 0.0, np.inf, -np.inf, 2.0, 1.0, -1.0, 5e-324, -5e-324, 9.0, 1e-300])
    special = rng.random(values.shape) < 0.3
    values[special] = rng.choice(choices, size=int(special.sum()))
    values[7] = np.nan  # a reading with every value missing
    return values


def numpy_path(hold, normaliser, raw):
    filled, _ = hold.fill(raw)
    with np.errstate(invalid="ignore"):  # inf x 0 (an infinite reading, sensor 2's empty range), on purpose
        return normaliser.transform(filled, count_clipped=False)


def compiled_path(pipeline, raw):
    return pipeline._fill_and_normalise(raw)


def same_bits(a, b):
    return np.array_equal(np.asarray(a).view(np.uint64), np.asarray(b).view(np.uint64))


def test_the_compiled_pass_gives_the_numpy_paths_bits_and_hold_state():
    rng = np.random.default_rng(12)
    pipeline = HordePipeline(LOW, HIGH, EngineProfile(prototypes=50))
    hold = MissingValueHold(LOW, HIGH)
    normaliser = MinMaxNormaliser.from_ranges(LOW, HIGH)
    for row, raw in enumerate(special_readings(rng)):
        if row == 200:  # a new segment in both: the held values go back to the middle of the ranges
            pipeline.hold.start_segment()
            hold.start_segment()
        previous_held = pipeline.hold.held
        expected = numpy_path(hold, normaliser, raw)
        got = compiled_path(pipeline, raw)
        assert same_bits(got, expected), (row, raw, got, expected)
        assert same_bits(pipeline.hold.held, hold.held), row
        assert pipeline.hold.held is not previous_held  # a new array: a saved state sharing the old one keeps it
        assert np.array_equal(pipeline.hold.reported, hold.reported)
        assert np.array_equal(pipeline.hold.missing_counts, hold.missing_counts)
        assert pipeline.hold.skipped_readings == hold.skipped_readings
    assert hold.missing_counts.sum() > 40 and hold.skipped_readings == 1


def test_a_negative_zero_stays_negative_as_numpy_clip_keeps_it():
    pipeline = HordePipeline([0.0, 0.0], [1.0, 0.0], EngineProfile(prototypes=10))
    got = compiled_path(pipeline, np.array([-0.0, -0.0]))
    expected = MinMaxNormaliser.from_ranges([0.0, 0.0], [1.0, 0.0]).transform([-0.0, -0.0], count_clipped=False)
    assert np.signbit(expected).tolist() == [True, True]  # what numpy does, so what must be kept
    assert same_bits(got, expected)


def test_a_read_only_reading_from_a_buffer_is_prepared_as_a_copy_is():
    """The service's learner hands the pipeline ``np.frombuffer`` views (read-only)."""
    raw = np.array([0.5, np.nan, 2.0, 7.0, 0.0, 1.0])
    view = np.frombuffer(raw.tobytes(), dtype="<f8")
    assert not view.flags.writeable
    a = HordePipeline(LOW, HIGH, EngineProfile(prototypes=50))
    b = HordePipeline(LOW, HIGH, EngineProfile(prototypes=50))
    assert same_bits(compiled_path(a, view), compiled_path(b, raw.copy()))
    assert same_bits(a.hold.held, b.hold.held)
