"""Tests of fault injection."""

import numpy as np
import pytest

from engine.datasets import SensorStream
from engine.faults import Broken, Drift, FaultChain, Flatline, Stuck, apply_faults, resolve_sensors
from engine.mpl import SENSOR_GROUPS, MPLSession

ELBOW = list(SENSOR_GROUPS["elbow"])


@pytest.fixture(scope="module")
def values():
    return MPLSession(duration_s=1800.0, seed=2).generate().values


def make_faults():
    return [
        Stuck("elbow", start=100, seed=1),
        Broken(["elbow_position", "wrist_rotation_load"], start=2000, seed=2),
        Flatline([30, 31], start=50),
        Flatline([5], start=0, value=-2.5),
        Drift([70], start=300, rate=0.01),
    ]


@pytest.mark.parametrize(
    "fault, mean, std",
    [(Stuck("elbow", start=100, seed=1), 1.0, 0.5), (Broken("elbow", start=100, seed=3), 0.0, 10.0),
     (Stuck([3], start=10, mean=4.0, std=2.0), 4.0, 2.0)],
)
def test_gaussian_faults_have_the_stated_statistics(values, fault, mean, std):
    out = fault.apply(values)
    segment = out[fault.start :, fault.sensors]
    n = segment.size
    assert abs(segment.mean() - mean) < 4 * std / np.sqrt(n)
    assert abs(segment.std() - std) < 0.05 * std
    if len(fault.sensors) > 1:  # sensors get independent noise
        correlation = np.corrcoef(segment.T)
        assert np.abs(correlation[np.triu_indices(len(fault.sensors), 1)]).max() < 0.1


@pytest.mark.parametrize("fault", make_faults(), ids=repr)
def test_untouched_before_start_and_elsewhere_and_input_unchanged(values, fault):
    original = values.copy()
    out = fault.apply(values)
    assert np.array_equal(values, original)
    others = np.setdiff1d(np.arange(values.shape[1]), fault.sensors)
    assert np.array_equal(out[:, others], values[:, others])
    assert np.array_equal(out[: fault.start], values[: fault.start])
    assert not np.array_equal(out[fault.start :, fault.sensors], values[fault.start :, fault.sensors])


@pytest.mark.parametrize("fault", make_faults() + [FaultChain(make_faults())], ids=repr)
def test_streaming_equals_batch_bit_for_bit(values, fault):
    batch = fault.apply(values)
    streamed = np.array([fault(step, reading) for step, reading in enumerate(values)])
    assert np.array_equal(streamed, batch)


def test_flatline_holds_the_last_healthy_value_exactly(values):
    out = Flatline(ELBOW, start=500).apply(values)
    assert np.all(out[500:, ELBOW] == values[499, ELBOW])


def test_drift_adds_a_ramp(values):
    out = Drift([0], start=100, rate=0.002).apply(values)
    added = out[:, 0] - values[:, 0]
    assert np.all(added[:100] == 0)
    assert np.allclose(added[100:], 0.002 * np.arange(1, len(values) - 99))


def test_seeds_differ_and_repeat(values):
    a, b = Broken("elbow", seed=1).apply(values), Broken("elbow", seed=1).apply(values)
    c = Broken("elbow", seed=2).apply(values)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_noise_does_not_depend_on_where_the_stream_starts(values):
    fault = Broken("elbow", start=0, seed=9)
    tail = np.array([fault(step, values[step]) for step in range(1000, 1010)])
    assert np.array_equal(tail, fault.apply(values)[1000:1010])


def test_apply_faults_on_a_stream_keeps_its_metadata(values):
    stream = SensorStream(values, np.arange(len(values)) * 0.265, tuple(f"s{i}" for i in range(108)))
    out = apply_faults(stream, [Stuck([1], seed=0)])
    assert out.sensor_names == stream.sensor_names and not np.array_equal(out.values, stream.values)


def test_resolve_sensors_rejects_unknown_names():
    with pytest.raises(KeyError, match="nope"):
        resolve_sensors(["nope"])


def test_stuck_relative_to_the_range_is_nearly_constant_inside_it(values):
    from engine.mpl import MPL_SENSORS

    fault = Stuck.relative_to_range("elbow", level=0.5, seed=3)
    out = fault.apply(values)[:, ELBOW]
    for column, index in enumerate(ELBOW):
        spec = MPL_SENSORS[index]
        span = spec.high - spec.low
        assert abs(out[:, column].mean() - (spec.low + 0.5 * span)) < 0.001 * span
        assert out[:, column].std() == pytest.approx(0.005 * span, rel=0.05)  # 0.5 % of the range: nearly constant
        assert spec.low < out[:, column].min() and out[:, column].max() < spec.high


def test_stuck_relative_to_given_ranges():
    from collections import namedtuple

    Range = namedtuple("Range", "name low high")
    ranges = [Range("a", 0.0, 10.0), Range("b", -2.0, 2.0)]
    fault = Stuck.relative_to_range([1], level=0.25, specs=ranges, groups={})
    assert fault.mean.tolist() == [-1.0] and fault.std.tolist() == pytest.approx([0.02])


def test_the_papers_stuck_and_broken_against_the_elbow_ranges():
    """N(1, 0.5) sits outside the declared ranges' middle for most elbow sensors, and N(0, 10) is far wider
    than any of them: what the fixed-range normalisation clips (docs/reproduction.md states it)."""
    from engine.mpl import MPL_SENSORS

    spans = [MPL_SENSORS[i].high - MPL_SENSORS[i].low for i in ELBOW]
    assert max(spans) < 10 * 10  # N(0, 10)'s +/- 2 sigma (40) exceeds every elbow range but temperature's
    assert all(10.0 > 0.1 * span for span in spans)
