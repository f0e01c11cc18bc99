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


def step_size_histograms(step_sizes: np.ndarray, updated: np.ndarray, bins: HistogramBins) -> np.ndarray:
    """Per GVF, counts of log10 step size over the updated features.

    ``step_sizes`` is ``n_gvfs x n_features``; ``updated`` marks the features learned at
    least once. Returns int32 ``n_gvfs x (n_bins + 2)``: column 0 counts step sizes below
    ``10**log10_min``, column ``n_bins + 1`` those at or above ``10**log10_max``.
    """
    n_gvfs = step_sizes.shape[0]
    counts = np.empty((n_gvfs, bins.n_bins + 2), dtype=np.int32)
    scale = bins.n_bins / (bins.log10_max - bins.log10_min)
    selected = np.flatnonzero(updated)
    # One GVF at a time: short numpy calls, between which the server's event loop gets the
    # GIL; one call over the whole n_gvfs x n_features array would hold it for tens of ms.
    for gvf in range(n_gvfs):
        with np.errstate(divide="ignore"):  # a step size of 0 has log -inf: underflow
            position = np.log10(step_sizes[gvf, selected].astype(np.float64))
        position -= bins.log10_min
        position *= scale
        # Bin b (1-based) holds [edge_{b-1}, edge_b); below the first edge is column 0 and at
        # or above the last is column n_bins + 1.
        np.clip(position, -1.0, bins.n_bins, out=position)
        np.floor(position, out=position)
        counts[gvf] = np.bincount(position.astype(np.int64) + 1, minlength=bins.n_bins + 2)
    return counts
