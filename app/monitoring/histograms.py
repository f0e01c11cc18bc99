"""Step-size histograms: fixed log-spaced bins, under- and overflow, features never updated."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HistogramBins:
    """``n_bins`` equal bins of log10(step size) over ``[log10_min, log10_max)``."""

    log10_min: float
    log10_max: float
    n_bins: int

    @property
    def edges_log10(self) -> np.ndarray:
        return np.linspace(self.log10_min, self.log10_max, self.n_bins + 1)


def step_size_histograms(step_sizes: np.ndarray, bins: HistogramBins) -> np.ndarray:
    """Per GVF, counts of log10 step size over the given features.

    ``step_sizes`` is ``n_gvfs x k``: the step sizes of the features to count (a snapshot's
    learned ones, :attr:`engine.pipeline.StepSizeSnapshot.updated_step_sizes`). Returns int32
    ``n_gvfs x (n_bins + 2)``: column 0 counts step sizes below ``10**log10_min``, column
    ``n_bins + 1`` those at or above ``10**log10_max``.
    """
    n_gvfs, width = step_sizes.shape[0], bins.n_bins + 2
    scale = bins.n_bins / (bins.log10_max - bins.log10_min)
    # One array for every GVF (the ufuncs release the GIL while they run), C-ordered so that
    # each row's log10 is the same bits as taken one GVF at a time.
    with np.errstate(divide="ignore"):  # a step size of 0 has log -inf: underflow
        position = np.log10(np.ascontiguousarray(step_sizes, dtype=np.float64))
    position -= bins.log10_min
    position *= scale
    # Bin b (1-based) holds [edge_{b-1}, edge_b); below the first edge is column 0 and at
    # or above the last is column n_bins + 1. Each GVF's bins are offset by its row.
    np.clip(position, -1.0, bins.n_bins, out=position)
    np.floor(position, out=position)
    index = position.astype(np.int64) + 1 + (width * np.arange(n_gvfs))[:, None]
    return np.bincount(index.ravel(), minlength=n_gvfs * width).astype(np.int32).reshape(n_gvfs, width)
