"""What a snapshot's step sizes are summarised into: the detector's log means and the stored
histograms, each one array for every GVF, the same bits as one GVF at a time."""

from __future__ import annotations

import numpy as np
import pytest

from app.monitoring.histograms import HistogramBins, step_size_histograms
from engine.detection import log_step_size_means
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile


def one_gvf_at_a_time_histograms(step_sizes, bins):
    """The reference: each GVF's counts on their own (the implementation before it was vectorised)."""
    counts = np.empty((step_sizes.shape[0], bins.n_bins + 2), dtype=np.int32)
    edges = bins.edges_log10
    for gvf, row in enumerate(np.asarray(step_sizes, dtype=np.float64)):
        with np.errstate(divide="ignore"):
            logs = np.log10(row)
        counts[gvf, 0] = np.sum(logs < edges[0])
        counts[gvf, -1] = np.sum(logs >= edges[-1])
        inside = logs[(logs >= edges[0]) & (logs < edges[-1])]
        position = np.floor((inside - bins.log10_min) * (bins.n_bins / (bins.log10_max - bins.log10_min)))
        counts[gvf, 1:-1] = np.bincount(np.minimum(position.astype(np.int64), bins.n_bins - 1),
                                        minlength=bins.n_bins)
    return counts


def step_sizes_like_a_horde(rng, shape, dtype=np.float64, order="C"):
    values = 10.0 ** rng.uniform(-7.0, 0.5, shape)  # beyond both ends of the bins
    values[0, :3] = 0.0  # log -inf: underflow
    values[1, 0] = 1e-6  # exactly an edge
    return np.asarray(values, dtype=dtype, order=order)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("order", ["C", "F"])
def test_histograms_count_as_one_gvf_at_a_time(dtype, order):
    rng = np.random.default_rng(5)
    bins = HistogramBins(-6.0, 0.0, 120)
    step_sizes = step_sizes_like_a_horde(rng, (11, 700), dtype, order)
    counts = step_size_histograms(step_sizes, bins)
    assert counts.dtype == np.int32 and counts.shape == (11, 122)
    assert np.array_equal(counts, one_gvf_at_a_time_histograms(step_sizes, bins))
    assert np.all(counts.sum(axis=1) == 700) and counts[0, 0] >= 3


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("order", ["C", "F"])
def test_log_means_are_the_bits_of_one_gvf_at_a_time(dtype, order):
    rng = np.random.default_rng(6)
    step_sizes = np.asarray(10.0 ** rng.uniform(-5.0, -1.0, (108, 963)), dtype=dtype, order=order)
    updated = rng.random(963) < 0.4
    expected = np.array([np.log(row[updated].astype(np.float64)).mean() for row in step_sizes])
    assert np.array_equal(log_step_size_means(step_sizes, updated), expected)  # bit for bit
    assert np.array_equal(log_step_size_means(step_sizes[:, updated]), expected)
    nothing = np.array([np.log(row.astype(np.float64)).mean() for row in step_sizes])
    assert np.array_equal(log_step_size_means(step_sizes, np.zeros(963, dtype=bool)), nothing)


def test_a_snapshot_holds_the_learned_features_step_sizes_and_any_subset_of_them():
    rng = np.random.default_rng(7)
    pipeline = HordePipeline([0.0] * 5, [1.0] * 5, EngineProfile(prototypes=300), snapshot_every=20)
    snapshot = None
    for k in range(41):
        learned = pipeline.learn(0.1 * k, rng.random(5))
        snapshot = learned.snapshot or snapshot
    whole = pipeline.horde.step_sizes()
    assert snapshot.step == 40 and 0 < snapshot.updated.sum() < 300
    assert np.array_equal(snapshot.updated, pipeline.horde.updated_features())
    assert snapshot.updated_step_sizes.flags.c_contiguous
    assert np.array_equal(snapshot.updated_step_sizes, whole[:, snapshot.updated])
    some = snapshot.updated.copy()
    some[np.flatnonzero(some)[::2]] = False
    assert np.array_equal(snapshot.step_sizes_of(some), whole[:, some])
    assert snapshot.step_sizes_of(snapshot.updated) is snapshot.updated_step_sizes
    with pytest.raises(ValueError, match="learned features only"):
        snapshot.step_sizes_of(np.ones(300, dtype=bool))
    with pytest.raises(ValueError, match="a mask of 300 features"):
        snapshot.step_sizes_of(np.ones(299, dtype=bool))
