"""Compiled TIDBD step: the numpy step of ``engine.horde`` fused into two loops.

numba is optional. When it is importable, ``tidbd_step`` is the compiled kernel and
``AVAILABLE`` is True; without it the Horde uses its numpy path (the same mathematics;
the two agree to rounding, about 1e-15 relative). The kernel reads and writes the
state arrays in place at the support rows, so it needs no gathered copies and no
temporaries: at the paper's size it is several times faster than the numpy path.
No fast-math: the result is deterministic, bit for bit, for the same inputs.
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - exercised where numba is not installed
    numba = None

__all__ = ["AVAILABLE", "tidbd_step"]

AVAILABLE = numba is not None


def _tidbd_step(
    support,
    is_active,
    is_next,
    traces,
    trace_index,
    weights,
    relative_step_sizes,
    update_traces,
    normalisers,
    step_size_scale,
    gamma,
    td_errors,
    theta,
    tau,
    step_size_scratch,
):
    """Algorithm 1 (errata applied) on the support rows, in place.

    ``traces`` is ``n_features x n_trace_gammas``, or an empty ``0 x 0`` array when
    lambda is 0 (then the trace of a feature is its activity in S_t). The step size of
    feature i in GVF g is ``relative_step_sizes[i, g] * step_size_scale[g]``. Returns
    the overshoot ``M`` of every GVF; the caller folds ``1 / M`` into the scale.
    """
    n_gvfs = gamma.shape[0]
    dense_traces = traces.shape[0] > 0
    effective = np.zeros(n_gvfs)
    for row in range(support.shape[0]):
        feature = support[row]
        x = 1.0 if is_active[row] else 0.0
        x_next = 1.0 if is_next[row] else 0.0
        for gvf in range(n_gvfs):
            trace = traces[feature, trace_index[gvf]] if dense_traces else x
            change = x_next * gamma[gvf] - x
            relative = relative_step_sizes[feature, gvf]
            step_size = relative * step_size_scale[gvf]
            normaliser = normalisers[feature, gvf]
            meta_gradient = td_errors[gvf] * change * update_traces[feature, gvf]
            magnitude = abs(meta_gradient)
            decayed = normaliser - (step_size * change * trace) * (magnitude - normaliser) / tau
            normaliser = max(magnitude, decayed)
            normalisers[feature, gvf] = normaliser
            if normaliser > 0 and meta_gradient != 0:
                # beta -= theta * meta_gradient / xi, taken on the step size itself.
                relative *= math.exp(-theta * (meta_gradient / normaliser))
                relative_step_sizes[feature, gvf] = relative
                step_size = relative * step_size_scale[gvf]
            step_size_scratch[row, gvf] = step_size
            effective[gvf] -= step_size * change * trace
    overshoot = np.maximum(effective, 1.0)
    for row in range(support.shape[0]):
        feature = support[row]
        x = 1.0 if is_active[row] else 0.0
        x_next = 1.0 if is_next[row] else 0.0
        for gvf in range(n_gvfs):
            trace = traces[feature, trace_index[gvf]] if dense_traces else x
            if trace == 0.0:
                continue  # nothing to add, and h * max(1, 0) is h
            step_size = step_size_scratch[row, gvf] / overshoot[gvf]
            weight_step = step_size * td_errors[gvf] * trace
            weights[feature, gvf] += weight_step
            change = x_next * gamma[gvf] - x
            update_traces[feature, gvf] = (
                update_traces[feature, gvf] * max(1.0 + step_size * trace * change, 0.0) + weight_step
            )
    return overshoot


tidbd_step = numba.njit(cache=True, nogil=True)(_tidbd_step) if AVAILABLE else None
