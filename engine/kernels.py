"""Compiled TIDBD step: Algorithm 1 of ``engine.horde`` in three short passes.

numba is optional. When it is importable, ``AVAILABLE`` is True and the functions here
are compiled; without it the Horde uses its numpy path (the same mathematics; the two
agree to rounding, about 1e-15 relative) and nothing here is called.

One step touches only the rows of the *support* (``engine.horde``). The kernels read
and write the state arrays in place at those rows, with no gathered copies and no
per-step allocation, in three passes over the support:

1. the two predictions (the weights of the rows of S_t and of S_{t+1}), hence the TD
   errors;
2. the normaliser and the meta step of every (feature, GVF), and ``M``;
3. the weights and the update traces of the rows whose trace is not zero.

``M`` is a sum over every row, needed by pass 3 before any weight can change. With
lambda = 0, pass 1 also bounds it: the meta step multiplies a step size by at most
``exp(theta)``, so ``M <= max(1, exp(theta) sum_{S_t} alpha |c|)``; when that bound
proves ``M = 1`` for every GVF (the usual case: ``alpha ~ 1 / n_active`` and S_t, S_{t+1}
overlapping), passes 2 and 3 are one pass, with the same bits. Otherwise pass 3 runs
over the rows in reverse, so that it starts with the rows pass 2 left in the cache. Every inner loop runs over the GVFs of one row
(contiguous memory) with no branch, so it is vectorised. The meta step's exponential
``exp(-theta * m / xi)`` has ``|m / xi| <= 1`` (the normaliser is at least the
magnitude), so for ``theta <= 0.25`` it is a Taylor polynomial (degree 8 up to
``theta = 0.05``, degree 12 above), exact to rounding (truncation below 1e-17 relative)
and vectorised; above 0.25, ``math.exp``.

No fast-math: the result is deterministic, bit for bit, for the same inputs. Arithmetic
is float64 whatever the state's dtype; float32 state is rounded once per store.

The second half of the module is the selective Kanerva coder's search
(``engine.coding``): the uint8 scan of the prototypes (the one kernel compiled with
floating-point contraction: its error bound holds for any order and fusing), and the
proven selection from approximate scores (histogram threshold, candidates, exact float64
keys in a fixed order, the proof, and the wider second round).

Examples
--------
The support of a transition with lambda = 0: ``S_t U S_{t+1}``, with each row's kind
(1: in S_t only, 2: in S_{t+1} only, 3: in both).

>>> import numpy as np
>>> support, kind = np.empty(6, np.int64), np.empty(6, np.int8)
>>> n = merge_support(np.array([1, 4, 6]), np.array([4, 5]), support, kind)
>>> support[:n].tolist(), kind[:n].tolist()
([1, 4, 5, 6], [1, 3, 2, 1])
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - exercised where numba is not installed
    numba = None

__all__ = ["AVAILABLE", "POLYNOMIAL_EXP_LIMIT", "SCAN_LANES", "advance_traces", "encode_one",
           "merge_support", "scan_u8", "select_rows", "tidbd_lambda0", "tidbd_traced"]

AVAILABLE = numba is not None

#: Largest theta for which the meta step's exponential is a Taylor polynomial (degree 8
#: up to ``_DEGREE_8_LIMIT``, degree 12 above).
POLYNOMIAL_EXP_LIMIT = 0.25
_DEGREE_8_LIMIT = 0.05

# 1/k! for k = 12 .. 1, for Horner's scheme.
_C12, _C11, _C10, _C9 = 1 / 479001600, 1 / 39916800, 1 / 3628800, 1 / 362880
_C8, _C7, _C6, _C5 = 1 / 40320, 1 / 5040, 1 / 720, 1 / 120
_C4, _C3, _C2 = 1 / 24, 1 / 6, 1 / 2


def _exp_8(u):
    """exp(u) for |u| <= 0.05: Taylor to degree 8 (remainder below 6e-18 relative)."""
    p = _C8
    p = p * u + _C7
    p = p * u + _C6
    p = p * u + _C5
    p = p * u + _C4
    p = p * u + _C3
    p = p * u + _C2
    p = p * u + 1.0
    return p * u + 1.0


def _exp_small(u):
    """exp(u) for |u| <= 0.25: Taylor to degree 12 (remainder below 3e-18 relative)."""
    p = _C12
    p = p * u + _C11
    p = p * u + _C10
    p = p * u + _C9
    p = p * u + _C8
    p = p * u + _C7
    p = p * u + _C6
    p = p * u + _C5
    p = p * u + _C4
    p = p * u + _C3
    p = p * u + _C2
    p = p * u + 1.0
    return p * u + 1.0


def _meta_row_degree8(td_change, decay, share, h, xi, rel, theta, effective):
    for g in range(td_change.shape[0]):
        normaliser = xi[g]
        meta_gradient = td_change[g] * h[g]
        magnitude = abs(meta_gradient)
        normaliser = max(magnitude, normaliser - rel[g] * decay[g] * (magnitude - normaliser))
        xi[g] = normaliser
        relative = rel[g] * _exp_8(-theta * (meta_gradient / (normaliser if normaliser > 0.0 else 1.0)))
        rel[g] = relative
        effective[g] -= relative * share[g]


def _meta_row_degree12(td_change, decay, share, h, xi, rel, theta, effective):
    for g in range(td_change.shape[0]):
        normaliser = xi[g]
        meta_gradient = td_change[g] * h[g]
        magnitude = abs(meta_gradient)
        normaliser = max(magnitude, normaliser - rel[g] * decay[g] * (magnitude - normaliser))
        xi[g] = normaliser
        relative = rel[g] * _exp_small(-theta * (meta_gradient / (normaliser if normaliser > 0.0 else 1.0)))
        rel[g] = relative
        effective[g] -= relative * share[g]


def _meta_row_exp(td_change, decay, share, h, xi, rel, theta, effective):
    for g in range(td_change.shape[0]):
        normaliser = xi[g]
        meta_gradient = td_change[g] * h[g]
        magnitude = abs(meta_gradient)
        normaliser = max(magnitude, normaliser - rel[g] * decay[g] * (magnitude - normaliser))
        xi[g] = normaliser
        relative = rel[g] * math.exp(-theta * (meta_gradient / (normaliser if normaliser > 0.0 else 1.0)))
        rel[g] = relative
        effective[g] -= relative * share[g]


def _meta_row(td_change, decay, share, h, xi, rel, theta, effective):
    """Normaliser, meta step and share of ``M`` of one row, for every GVF (Algorithm 1).

    With ``c = gamma x_i(S_{t+1}) - x_i(S_t)``, ``z`` the trace and ``a`` the GVF's
    step-size scale: ``td_change = delta * c``, ``decay = a * c * z / tau`` and
    ``share = a * c * z``, constant over the rows of one kind. Per element::

        m = delta c h;  xi <- max(|m|, xi - alpha c z (|m| - xi) / tau)
        beta <- beta - theta m / xi  (as rel *= exp(-theta m / xi));  M += -alpha c z

    the products regrouped (``alpha = rel * a``), so one rounding apart from the
    printed order.
    """
    if abs(theta) <= _DEGREE_8_LIMIT:
        _meta_row_degree8(td_change, decay, share, h, xi, rel, theta, effective)
    elif abs(theta) <= POLYNOMIAL_EXP_LIMIT:
        _meta_row_degree12(td_change, decay, share, h, xi, rel, theta, effective)
    else:
        _meta_row_exp(td_change, decay, share, h, xi, rel, theta, effective)


def _weight_row(td_errors, step_scale, change, trace, w, h, rel):
    """Weights and update traces of one row: ``alpha = rel * step_scale`` (scale over M)."""
    for g in range(td_errors.shape[0]):
        step_size = rel[g] * step_scale[g]
        weight_step = step_size * td_errors[g] * trace[g]
        w[g] += weight_step
        h[g] = h[g] * max(1.0 + step_size * trace[g] * change[g], 0.0) + weight_step


def _strictly_increasing_below(indices, limit):
    """Whether ``indices`` is strictly increasing, from at least 0 to below ``limit``."""
    previous = -1
    for index in indices:
        if index <= previous:
            return False
        previous = index
    return previous < limit


def _merge_support(active, next_active, support, kind):
    """Merge two sorted index arrays into ``support``; ``kind``: bit 1 in S_t, bit 2 in S_t+1."""
    n_a, n_b = active.shape[0], next_active.shape[0]
    i = j = n = 0
    while i < n_a and j < n_b:
        a = active[i]
        b = next_active[j]
        if a < b:
            support[n] = a
            kind[n] = 1
            i += 1
        elif b < a:
            support[n] = b
            kind[n] = 2
            j += 1
        else:
            support[n] = a
            kind[n] = 3
            i += 1
            j += 1
        n += 1
    while i < n_a:
        support[n] = active[i]
        kind[n] = 1
        i += 1
        n += 1
    while j < n_b:
        support[n] = next_active[j]
        kind[n] = 2
        j += 1
        n += 1
    return n


def _td_errors(support, kind, n, weights, cumulants, gamma, td_errors):
    """Pass 1: the predictions of S_t and S_{t+1} from the support rows, and the TD errors."""
    n_gvfs = gamma.shape[0]
    values = np.zeros(n_gvfs)
    next_values = np.zeros(n_gvfs)
    for row in range(n):
        k = kind[row]
        w = weights[support[row]]
        if k & 1:
            for g in range(n_gvfs):
                values[g] += w[g]
        if k & 2:
            for g in range(n_gvfs):
                next_values[g] += w[g]
    for g in range(n_gvfs):
        td_errors[g] = cumulants[g] + gamma[g] * next_values[g] - values[g]


def _td_errors_and_bound(support, kind, n, weights, relative_step_sizes, cumulants, gamma,
                         magnitude_active, magnitude_both, td_errors):
    """``_td_errors``, and per GVF ``sum rel |share|`` over the rows of S_t (before the step)."""
    n_gvfs = gamma.shape[0]
    values = np.zeros(n_gvfs)
    next_values = np.zeros(n_gvfs)
    bound = np.zeros(n_gvfs)
    for row in range(n):
        k = kind[row]
        w = weights[support[row]]
        if k & 1:
            rel = relative_step_sizes[support[row]]
            magnitude = magnitude_both if k == 3 else magnitude_active
            for g in range(n_gvfs):
                values[g] += w[g]
                bound[g] += rel[g] * magnitude[g]
        if k & 2:
            for g in range(n_gvfs):
                next_values[g] += w[g]
    for g in range(n_gvfs):
        td_errors[g] = cumulants[g] + gamma[g] * next_values[g] - values[g]
    return bound


def _tidbd_lambda0(active, next_active, cumulants, weights, relative_step_sizes, update_traces,
                   normalisers, visited, step_size_scale, gamma, theta, tau, support, kind, td_errors):
    """One TIDBD(0) step (errata applied) in place; returns the overshoot ``M`` per GVF.

    With lambda = 0 the trace of a feature is its activity in S_t (erratum 1), so the
    support is ``S_t U S_{t+1}`` and no trace array is needed. ``td_errors`` receives the
    TD errors; ``support`` and ``kind`` are scratch of length at least
    ``len(active) + len(next_active)``.
    """
    n_gvfs = gamma.shape[0]
    n = _merge_support(active, next_active, support, kind)
    change_active = np.full(n_gvfs, -1.0)
    change_both = gamma - 1.0
    share_active = step_size_scale * change_active
    share_both = step_size_scale * change_both
    # Pass 1, with a bound on M: M = max(1, sum of rel' |share|) over the rows of S_t, and
    # the meta step multiplies rel by at most exp(theta) (|m / xi| <= 1).
    bound = _td_errors_and_bound(support, kind, n, weights, relative_step_sizes, cumulants, gamma,
                                 -share_active, -share_both, td_errors)
    growth = math.exp(abs(theta)) * (1.0 + 1e-6)  # the polynomial and the sums' rounding, widely
    fused = True
    for g in range(n_gvfs):
        if bound[g] * growth >= 1.0:
            fused = False
    inv_tau = 1.0 / tau
    # Per kind of row (x, x') = (1, 0), (1, 1), (0, 1): c = gamma x' - x (bit for bit as
    # computed per element), and the constants of ``_meta_row``.
    ones = np.ones(n_gvfs)
    zeros = np.zeros(n_gvfs)
    td_active = td_errors * change_active
    td_both = td_errors * change_both
    td_next = td_errors * gamma
    decay_active = share_active * inv_tau
    decay_both = share_both * inv_tau
    effective = np.zeros(n_gvfs)
    if fused:
        # M = 1 for every GVF, proven before any step size moved: the weights can follow
        # each row's meta step at once, one pass instead of two, the same bits.
        for row in range(n):
            feature = support[row]
            k = kind[row]
            h = update_traces[feature]
            rel = relative_step_sizes[feature]
            if k == 2:
                _meta_row(td_next, zeros, zeros, h, normalisers[feature], rel, theta, effective)
                continue
            visited[feature] = True
            if k == 3:
                _meta_row(td_both, decay_both, share_both, h, normalisers[feature], rel, theta, effective)
                _weight_row(td_errors, step_size_scale, change_both, ones, weights[feature], h, rel)
            else:
                _meta_row(td_active, decay_active, share_active, h, normalisers[feature], rel, theta,
                          effective)
                _weight_row(td_errors, step_size_scale, change_active, ones, weights[feature], h, rel)
        return np.maximum(effective, 1.0)
    # Pass 2: normalisers, meta steps, the overshoot.
    for row in range(n):
        feature = support[row]
        k = kind[row]
        h = update_traces[feature]
        xi = normalisers[feature]
        rel = relative_step_sizes[feature]
        if k == 3:
            _meta_row(td_both, decay_both, share_both, h, xi, rel, theta, effective)
        elif k == 1:
            _meta_row(td_active, decay_active, share_active, h, xi, rel, theta, effective)
        else:
            # Not in S_t: trace 0, so the decay term of xi and the share of M are 0.
            _meta_row(td_next, zeros, zeros, h, xi, rel, theta, effective)
    overshoot = np.maximum(effective, 1.0)
    step_scale = step_size_scale / overshoot
    # Pass 3, rows in reverse (the last ones are still in the cache): weights, update traces.
    for row in range(n - 1, -1, -1):
        k = kind[row]
        if not k & 1:
            continue  # trace 0: nothing to add, and h * max(1, 0) is h
        feature = support[row]
        visited[feature] = True
        _weight_row(td_errors, step_scale, change_both if k == 3 else change_active, ones,
                    weights[feature], update_traces[feature], relative_step_sizes[feature])
    return overshoot


def _advance_traces(traced, n_traced, active, traces, decay, tolerance, out):
    """Decay the traces of the traced rows, cut them below ``tolerance``, add S_t.

    ``traced[:n_traced]`` is the sorted list of rows with a non-zero trace; ``out``
    receives the new list (rows whose traces all reached 0 leave it). Returns its length.
    The arithmetic is the numpy path's: ``z *= gamma * lambda``, cut, ``z += x``.
    """
    n_groups = decay.shape[0]
    n_a = active.shape[0]
    i = j = n = 0
    while i < n_traced or j < n_a:
        if j >= n_a or (i < n_traced and traced[i] < active[j]):
            feature = traced[i]
            is_active = False
            i += 1
        elif i >= n_traced or active[j] < traced[i]:
            feature = active[j]
            is_active = True
            j += 1
        else:
            feature = active[j]
            is_active = True
            i += 1
            j += 1
        z = traces[feature]
        alive = False
        for c in range(n_groups):
            value = z[c] * decay[c]
            if value < tolerance:
                value = 0.0
            if is_active:
                value += 1.0
            z[c] = value
            alive = alive or value != 0.0
        if alive:
            out[n] = feature
            n += 1
    return n


def _merge_traced(traced, n_traced, active, next_active, support, kind):
    """Support of a step with traces: ``traced U S_{t+1}``.

    ``kind``: bit 1 in S_t, bit 2 in S_{t+1}, bit 4 a non-zero trace (S_t is traced).
    """
    n_b = next_active.shape[0]
    n_a = active.shape[0]
    i = j = a = n = 0
    while i < n_traced or j < n_b:
        if j >= n_b or (i < n_traced and traced[i] < next_active[j]):
            feature = traced[i]
            k = 4
            i += 1
        elif i >= n_traced or next_active[j] < traced[i]:
            feature = next_active[j]
            k = 2
            j += 1
        else:
            feature = traced[i]
            k = 6
            i += 1
            j += 1
        while a < n_a and active[a] < feature:
            a += 1
        if a < n_a and active[a] == feature:
            k |= 1
        support[n] = feature
        kind[n] = k
        n += 1
    return n


def _tidbd_traced(traced, n_traced, active, next_active, cumulants, traces, trace_index, weights,
                  relative_step_sizes, update_traces, normalisers, visited, step_size_scale, gamma,
                  theta, tau, support, kind, td_errors, trace_row):
    """One TIDBD(lambda) step, traces already advanced (erratum 1); returns ``M`` per GVF.

    The support is ``traced U S_{t+1}``. A row in neither S_t nor S_{t+1} has change 0,
    so its normaliser, step size and share of ``M`` are exactly unchanged (pass 2 skips
    it); only its weights and update traces move. The cost is bounded by the support:
    ``O((n_traced + n_active) * n_gvfs)`` per step, no pass over all features.
    """
    n_gvfs = gamma.shape[0]
    n = _merge_traced(traced, n_traced, active, next_active, support, kind)
    _td_errors(support, kind, n, weights, cumulants, gamma, td_errors)
    inv_tau = 1.0 / tau
    change = np.empty(n_gvfs)
    td_change = np.empty(n_gvfs)
    decay = np.empty(n_gvfs)
    share = np.empty(n_gvfs)
    effective = np.zeros(n_gvfs)
    for row in range(n):
        k = kind[row]
        if not k & 3:
            continue  # change 0: xi, beta and M are left exactly as they are
        feature = support[row]
        x = 1.0 if k & 1 else 0.0
        x_next = 1.0 if k & 2 else 0.0
        z = traces[feature]
        for g in range(n_gvfs):
            c = x_next * gamma[g] - x
            td_change[g] = td_errors[g] * c
            share[g] = step_size_scale[g] * c * z[trace_index[g]]
            decay[g] = share[g] * inv_tau
        _meta_row(td_change, decay, share, update_traces[feature], normalisers[feature],
                  relative_step_sizes[feature], theta, effective)
    overshoot = np.maximum(effective, 1.0)
    step_scale = step_size_scale / overshoot
    for row in range(n - 1, -1, -1):
        k = kind[row]
        if not k & 4:
            continue  # trace 0: nothing to add, and h * max(1, 0) is h
        feature = support[row]
        if k & 1:
            visited[feature] = True
        z = traces[feature]
        x = 1.0 if k & 1 else 0.0
        x_next = 1.0 if k & 2 else 0.0
        for g in range(n_gvfs):
            change[g] = x_next * gamma[g] - x
            trace_row[g] = z[trace_index[g]]
        _weight_row(td_errors, step_scale, change, trace_row, weights[feature], update_traces[feature],
                    relative_step_sizes[feature])
    return overshoot


# --------------------------------------------------------------------------------------
# Selective Kanerva coding (engine.coding): the quantised scan and the proven selection.

#: Prototypes per block of the quantised layout (``engine.coding``).
SCAN_LANES = 32
#: Bins of the histogram that places the selection's threshold.
_BINS = 4096


def _scan_u8(blocks, x32, out):
    """``out[i] = sum_j q_ij x32_j`` in float32, for the blocked uint8 prototypes.

    ``blocks`` is ``n_blocks x n_dims x SCAN_LANES``: block b holds prototypes
    ``b * SCAN_LANES ...``, dimension-major, so the loop over the lanes is contiguous
    and vectorised. Compiled with floating-point contraction (FMA): the caller's error
    bound holds for any order and any fusing of the sum.
    """
    n_blocks, n_dims, lanes = blocks.shape
    acc = np.empty(lanes, np.float32)
    whole = n_dims - n_dims % 8
    for b in range(n_blocks):
        for lane in range(lanes):
            acc[lane] = 0.0
        # Eight dimensions per update of the accumulators: the sum's order differs from
        # left to right, which the bound allows, and the accumulators' store-to-load
        # chain is paid once per eight dimensions, not once per dimension.
        for j in range(0, whole, 8):
            x0, x1, x2, x3 = x32[j], x32[j + 1], x32[j + 2], x32[j + 3]
            x4, x5, x6, x7 = x32[j + 4], x32[j + 5], x32[j + 6], x32[j + 7]
            c0, c1, c2, c3 = blocks[b, j], blocks[b, j + 1], blocks[b, j + 2], blocks[b, j + 3]
            c4, c5, c6, c7 = blocks[b, j + 4], blocks[b, j + 5], blocks[b, j + 6], blocks[b, j + 7]
            for lane in range(lanes):
                acc[lane] += (
                    (np.float32(c0[lane]) * x0 + np.float32(c1[lane]) * x1)
                    + (np.float32(c2[lane]) * x2 + np.float32(c3[lane]) * x3)
                ) + (
                    (np.float32(c4[lane]) * x4 + np.float32(c5[lane]) * x5)
                    + (np.float32(c6[lane]) * x6 + np.float32(c7[lane]) * x7)
                )
        for j in range(whole, n_dims):
            xj = x32[j]
            column = blocks[b, j]
            for lane in range(lanes):
                acc[lane] += np.float32(column[lane]) * xj
        base = b * lanes
        for lane in range(lanes):
            out[base + lane] = acc[lane]


def _exact_key(prototypes, half_squared_norms, index, x):
    """The float64 ranking key ``0.5 |p|^2 - p.x`` of one prototype, in a fixed order.

    Eight running sums over ``j mod 8``, combined pairwise, then the remaining
    dimensions in order: the same bits for a prototype whatever else is computed
    (``engine.coding.exact_keys`` is the numpy transcription, bit for bit).
    """
    row = prototypes[index]
    n_dims = row.shape[0]
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    for block in range(n_dims // 8):
        j = 8 * block
        s0 += row[j] * x[j]
        s1 += row[j + 1] * x[j + 1]
        s2 += row[j + 2] * x[j + 2]
        s3 += row[j + 3] * x[j + 3]
        s4 += row[j + 4] * x[j + 4]
        s5 += row[j + 5] * x[j + 5]
        s6 += row[j + 6] * x[j + 6]
        s7 += row[j + 7] * x[j + 7]
    dot = ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))
    for j in range(8 * (n_dims // 8), n_dims):
        dot += row[j] * x[j]
    return half_squared_norms[index] - dot


def _exact_key4(prototypes, half_squared_norms, candidates, c, x, keys):
    """``_exact_key`` of candidates c .. c+3 in one loop, bit for bit the same per key:
    four rows' loads in flight at once (the rows are scattered: memory latency bound)."""
    r0 = prototypes[candidates[c]]
    r1 = prototypes[candidates[c + 1]]
    r2 = prototypes[candidates[c + 2]]
    r3 = prototypes[candidates[c + 3]]
    n_dims = r0.shape[0]
    a = np.zeros(8)
    b = np.zeros(8)
    e = np.zeros(8)
    f = np.zeros(8)
    for block in range(n_dims // 8):
        j = 8 * block
        for lane in range(8):
            a[lane] += r0[j + lane] * x[j + lane]
            b[lane] += r1[j + lane] * x[j + lane]
            e[lane] += r2[j + lane] * x[j + lane]
            f[lane] += r3[j + lane] * x[j + lane]
    for k in range(4):
        s = a if k == 0 else b if k == 1 else e if k == 2 else f
        row = r0 if k == 0 else r1 if k == 1 else r2 if k == 2 else r3
        dot = ((s[0] + s[1]) + (s[2] + s[3])) + ((s[4] + s[5]) + (s[6] + s[7]))
        for j in range(8 * (n_dims // 8), n_dims):
            dot += row[j] * x[j]
        keys[c + k] = half_squared_norms[candidates[c + k]] - dot


def _exact_keys_of(prototypes, half_squared_norms, candidates, m, x, keys):
    """``keys[c] = _exact_key(candidates[c])``, four rows at a time."""
    for c in range(0, m - 3, 4):
        _exact_key4(prototypes, half_squared_norms, candidates, c, x, keys)
    for c in range(m - m % 4, m):
        keys[c] = _exact_key(prototypes, half_squared_norms, candidates[c], x)


def _choose(keys, indices, m, n_active, out):
    """The ``n_active`` smallest of ``keys[:m]`` by (key, index), in index order.

    ``indices[:m]`` is increasing. Returns the largest chosen key.
    """
    worst = np.partition(keys[:m].copy(), n_active - 1)[n_active - 1]
    below = 0
    for c in range(m):
        if keys[c] < worst:
            below += 1
    ties = n_active - below
    n = 0
    for c in range(m):
        key = keys[c]
        if key < worst or (key == worst and ties > 0):
            if key == worst:
                ties -= 1
            out[n] = indices[c]
            n += 1
    return worst


def _approximate_scores(acc, scale, half_squared_norms, centring, shift, approx):
    """``approx_i = h_i - acc_i * scale - shift * centring_i``; returns their min and max.

    Eight running minima and maxima (one per lane), so the loop is vectorised without
    reordering any sum.
    """
    n = half_squared_norms.shape[0]
    lows = np.full(8, np.inf)
    highs = np.full(8, -np.inf)
    for start in range(0, n - 7, 8):
        for lane in range(8):
            i = start + lane
            a = half_squared_norms[i] - acc[i] * scale - shift * centring[i]
            approx[i] = a
            lows[lane] = min(lows[lane], a)
            highs[lane] = max(highs[lane], a)
    for i in range(n - n % 8, n):
        a = half_squared_norms[i] - acc[i] * scale - shift * centring[i]
        approx[i] = a
        lows[0] = min(lows[0], a)
        highs[0] = max(highs[0], a)
    return lows.min(), highs.max()


def _select(acc, scale, half_squared_norms, centring, shift, prototypes, x, bound, n_active, approx,
            candidates, keys, counts, out):
    """Exact nearest prototypes from approximate scores: ``out`` gets their sorted indices.

    The approximate score of prototype i is ``a_i = h_i - acc_i * scale - shift *
    centring_i``; the caller proves ``|a_i - k_i| <= bound`` for the exact float64 key
    ``k_i``. With the threshold
    ``tau`` placed by a histogram just above the ``n_active``-th smallest ``a_i`` plus
    ``2 bound``, the candidates are the prototypes with ``a_i <= tau``, ranked by their
    exact keys. Every other prototype has ``k_i > tau - bound``; if the worst chosen key
    is at most ``tau - bound``, no prototype left out ranks before it and the choice is
    the exact one (proven). Otherwise tau is raised to ``worst + 2 bound`` and the row
    is ranked again (at most twice), then over every prototype. Returns the number of
    rounds (1 when the first choice was proven; 0: every prototype was ranked).
    """
    low, high = _approximate_scores(acc, scale, half_squared_norms, centring, shift, approx)
    return _select_scored(approx, low, high, half_squared_norms, prototypes, x, bound, n_active,
                          candidates, keys, counts, out)


def _select_sure(approx, tau, sure, half_squared_norms, prototypes, x, bound, n_active, candidates,
                 keys, out):
    """The proven choice with exact keys only where the scores cannot decide.

    Candidates: ``a_i <= tau``. Of these, those with ``a_i < sure`` are taken without an
    exact key, the others (the band around the threshold) are ranked by their keys, and
    ``need = n_active - n_sure`` of them chosen. Proof, checked: every prototype left out
    has ``k_i >= a_i - bound > tau - bound >= worst``, and every one taken unranked has
    ``k_i <= a_i + bound < worst``; so the chosen are exactly the ``n_active`` smallest
    keys, ties to the lower index. Returns False (nothing proven) otherwise.
    """
    n_prototypes = approx.shape[0]
    m = 0
    n_band = 0
    sure_max = -np.inf
    for i in range(n_prototypes):
        a = approx[i]
        if a <= tau:
            candidates[m] = i
            m += 1
            if a < sure:
                sure_max = max(sure_max, a)
            else:
                n_band += 1
    need = n_active - (m - n_band)
    if need <= 0 or need > n_band:
        return False
    band = np.empty(n_band, np.int64)
    j = 0
    for c in range(m):
        if approx[candidates[c]] >= sure:
            band[j] = candidates[c]
            j += 1
    _exact_keys_of(prototypes, half_squared_norms, band, n_band, x, keys)
    worst = np.partition(keys[:n_band].copy(), need - 1)[need - 1]
    if not (worst <= tau - bound and sure_max + bound < worst):
        return False
    below = 0
    for j in range(n_band):
        if keys[j] < worst:
            below += 1
    ties = need - below
    n = 0
    j = 0
    for c in range(m):
        index = candidates[c]
        if approx[index] < sure:
            out[n] = index
            n += 1
            continue
        key = keys[j]
        j += 1
        if key < worst or (key == worst and ties > 0):
            if key == worst:
                ties -= 1
            out[n] = index
            n += 1
    return True


def _select_scored(approx, low, high, half_squared_norms, prototypes, x, bound, n_active, candidates,
                   keys, counts, out):
    """``_select`` once the approximate scores (and their min and max) are computed."""
    n_prototypes = half_squared_norms.shape[0]
    for b in range(_BINS):
        counts[b] = 0
    inverse_width = _BINS / (high - low) if high > low else 0.0
    for i in range(n_prototypes):
        b = int((approx[i] - low) * inverse_width)
        counts[min(b, _BINS - 1)] += 1
    total = 0
    top = 0
    for b in range(_BINS):
        total += counts[b]
        if total >= n_active:
            top = b
            break
    # Every a_i in bins <= top is at most this (one bin of slack for the rounding).
    threshold = low + (top + 2) / inverse_width if inverse_width > 0.0 else high
    tau = threshold + 2.0 * bound
    if inverse_width > 0.0 and top > 0:
        # At most the n_active-th smallest score (one bin of slack): a prototype scoring
        # 2 bounds below it is chosen whatever its exact key, and needs none.
        sure = low + (top - 1) / inverse_width - 2.0 * bound
        if _select_sure(approx, tau, sure, half_squared_norms, prototypes, x, bound, n_active,
                        candidates, keys, out):
            return 1
    for rounds in range(1, 4):
        m = 0
        for i in range(n_prototypes):
            if approx[i] <= tau:
                candidates[m] = i
                m += 1
        if m < n_active:  # cannot happen with a valid bound; widen
            tau = high + 2.0 * bound
            continue
        _exact_keys_of(prototypes, half_squared_norms, candidates, m, x, keys)
        worst = _choose(keys, candidates, m, n_active, out)
        if worst <= tau - bound:
            return rounds
        tau = worst + 2.0 * bound
    for i in range(n_prototypes):
        candidates[i] = i
        keys[i] = _exact_key(prototypes, half_squared_norms, i, x)
    _choose(keys, candidates, n_prototypes, n_active, out)
    return 0


def _scan_scores(blocks, x32, scale, half_squared_norms, centring, shift, approx):
    """``_scan_u8`` with the scores of ``_approximate_scores`` computed as each block ends
    (no pass over the products); returns the scores' min and max."""
    n_blocks, n_dims, lanes = blocks.shape
    n = half_squared_norms.shape[0]
    acc = np.empty(lanes, np.float32)
    lows = np.full(lanes, np.inf)
    highs = np.full(lanes, -np.inf)
    whole = n_dims - n_dims % 8
    for b in range(n_blocks):
        for lane in range(lanes):
            acc[lane] = 0.0
        for j in range(0, whole, 8):
            x0, x1, x2, x3 = x32[j], x32[j + 1], x32[j + 2], x32[j + 3]
            x4, x5, x6, x7 = x32[j + 4], x32[j + 5], x32[j + 6], x32[j + 7]
            c0, c1, c2, c3 = blocks[b, j], blocks[b, j + 1], blocks[b, j + 2], blocks[b, j + 3]
            c4, c5, c6, c7 = blocks[b, j + 4], blocks[b, j + 5], blocks[b, j + 6], blocks[b, j + 7]
            for lane in range(lanes):
                acc[lane] += (
                    (np.float32(c0[lane]) * x0 + np.float32(c1[lane]) * x1)
                    + (np.float32(c2[lane]) * x2 + np.float32(c3[lane]) * x3)
                ) + (
                    (np.float32(c4[lane]) * x4 + np.float32(c5[lane]) * x5)
                    + (np.float32(c6[lane]) * x6 + np.float32(c7[lane]) * x7)
                )
        for j in range(whole, n_dims):
            xj = x32[j]
            column = blocks[b, j]
            for lane in range(lanes):
                acc[lane] += np.float32(column[lane]) * xj
        base = b * lanes
        if base + lanes <= n:
            for lane in range(lanes):
                i = base + lane
                a = half_squared_norms[i] - acc[lane] * scale - shift * centring[i]
                approx[i] = a
                lows[lane] = min(lows[lane], a)
                highs[lane] = max(highs[lane], a)
        else:
            for lane in range(n - base):
                i = base + lane
                a = half_squared_norms[i] - acc[lane] * scale - shift * centring[i]
                approx[i] = a
                lows[lane] = min(lows[lane], a)
                highs[lane] = max(highs[lane], a)
    return lows.min(), highs.max()


def _encode_one(blocks, x32, scale, half_squared_norms, centring, shift, prototypes, x, bound,
                n_active, acc, approx, candidates, keys, counts, out):
    """The quantised scan of one observation, then the proven exact selection."""
    low, high = _scan_scores(blocks, x32, scale, half_squared_norms, centring, shift, approx)
    return _select_scored(approx, low, high, half_squared_norms, prototypes, x, bound, n_active,
                          candidates, keys, counts, out)


def _select_rows(acc, scale, half_squared_norms, centring, prototypes, observations, bounds, n_active,
                 approx, candidates, keys, counts, out, rounds):
    """``_select`` for every row of a matrix of approximate products (the batched path)."""
    for r in range(acc.shape[0]):
        rounds[r] = _select(acc[r], scale, half_squared_norms, centring, 0.0, prototypes,
                            observations[r], bounds[r], n_active, approx, candidates, keys, counts,
                            out[r])


if AVAILABLE:
    _jit = numba.njit(cache=True, nogil=True)
    _exp_small = _jit(_exp_small)
    _exp_8 = _jit(_exp_8)
    _meta_row_degree8 = _jit(_meta_row_degree8)
    _meta_row_degree12 = _jit(_meta_row_degree12)
    _meta_row_exp = _jit(_meta_row_exp)
    _meta_row = _jit(_meta_row)
    _weight_row = _jit(_weight_row)
    merge_support = _jit(_merge_support)
    strictly_increasing_below = _jit(_strictly_increasing_below)
    _merge_support = merge_support
    _td_errors = _jit(_td_errors)
    _td_errors_and_bound = _jit(_td_errors_and_bound)
    tidbd_lambda0 = _jit(_tidbd_lambda0)
    advance_traces = _jit(_advance_traces)
    _merge_traced = _jit(_merge_traced)
    tidbd_traced = _jit(_tidbd_traced)
    scan_u8 = numba.njit(cache=True, nogil=True, fastmath={"contract"})(_scan_u8)
    _scan_u8 = scan_u8
    _exact_key = _jit(_exact_key)
    _exact_key4 = _jit(_exact_key4)
    _exact_keys_of = _jit(_exact_keys_of)
    _approximate_scores = _jit(_approximate_scores)
    _choose = _jit(_choose)
    _select_sure = _jit(_select_sure)
    _select_scored = _jit(_select_scored)
    _select = _jit(_select)
    _scan_scores = numba.njit(cache=True, nogil=True, fastmath={"contract"})(_scan_scores)
    encode_one = _jit(_encode_one)
    select_rows = _jit(_select_rows)
else:  # pragma: no cover - exercised where numba is not installed
    merge_support = _merge_support
    strictly_increasing_below = _strictly_increasing_below
    tidbd_lambda0 = tidbd_traced = advance_traces = None
    scan_u8 = encode_one = select_rows = None
