"""Compiled TIDBD step: Algorithm 1 of ``engine.horde`` in three short passes.

One file of about 480 lines: the passes share the row kernels below and numba compiles
them together; split, the proof that the merged pass gives the same bits would span files.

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
magnitude), so for ``theta <= 0.25`` it is a Taylor polynomial (degree 6 up to
``theta = 0.01``, 8 up to 0.05, 12 above), exact to rounding (truncation below 3e-18
relative) and vectorised; above 0.25, ``math.exp``.

No fast-math: the result is deterministic, bit for bit, for the same inputs. Arithmetic
is float64 whatever the state's dtype; float32 state is rounded once per store. Compiled
with numba's ``error_model="numpy"``: no division here can have a zero divisor (each is
guarded), so the per-division zero checks of the default model (a branch in every vector
loop) are dropped; IEEE results are the same bits (about 4 % off the update, A/B in one
process).

The selective Kanerva coder's compiled search is ``engine.coding_kernels``.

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

__all__ = ["AVAILABLE", "POLYNOMIAL_EXP_LIMIT", "advance_traces", "all_finite", "merge_support", "rescale_due",
           "sum_rows", "taylor_degree", "tidbd_lambda0", "tidbd_traced"]

AVAILABLE = numba is not None
# ``numba.literally``: compile a function for the value of an argument (a no-op in Python)
_literally = numba.literally if AVAILABLE else (lambda value: value)

#: Rows ahead of the one being computed whose cache lines are requested (software
#: prefetch). The support's rows are scattered through arrays of tens of MB, so each row
#: start is a cache miss the hardware prefetcher cannot foresee; asking for the row after
#: next while this one is computed hides most of that latency (measured about 30 % of the
#: update's time at the paper's size). A prefetch is only a hint: it changes no value.
PREFETCH_AHEAD = 2
_CACHE_LINE = 64


def _prefetch_row(array, row):
    """Hint the CPU to load every cache line of ``array[row]`` (a no-op in pure Python)."""


if AVAILABLE:
    from llvmlite import ir as _ir
    from numba.core import cgutils as _cgutils
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _prefetch_element(typingctx, array, row, column):
        """LLVM's ``llvm.prefetch`` (read, high locality, data) of ``&array[row, column]``."""
        signature = numba.types.void(array, numba.types.intp, numba.types.intp)

        def codegen(context, builder, sig, args):
            array_type = sig.args[0]
            view = context.make_array(array_type)(context, builder, args[0])
            pointer = _cgutils.get_item_pointer(context, builder, array_type, view, [args[1], args[2]],
                                                wraparound=False)
            byte_pointer = _ir.IntType(8).as_pointer()
            int32 = _ir.IntType(32)
            function = _cgutils.get_or_insert_function(
                builder.module, _ir.FunctionType(_ir.VoidType(), [byte_pointer, int32, int32, int32]),
                "llvm.prefetch.p0")
            builder.call(function, [builder.bitcast(pointer, byte_pointer), int32(0), int32(3), int32(1)])
            return context.get_dummy_value()

        return signature, codegen

    def _prefetch_row(array, row):  # noqa: F811 - the compiled form of the no-op above
        """Hint the CPU to load every cache line of ``array[row]``."""
        step = max(1, _CACHE_LINE // array.itemsize)
        for column in range(0, array.shape[1], step):
            _prefetch_element(array, row, column)

#: Largest theta for which the meta step's exponential is a Taylor polynomial (degree 6
#: up to ``_DEGREE_6_LIMIT``, 8 up to ``_DEGREE_8_LIMIT``, 12 above).
POLYNOMIAL_EXP_LIMIT = 0.25
_DEGREE_8_LIMIT = 0.05
_DEGREE_6_LIMIT = 0.01

# 1/k! for k = 12 .. 1, for Horner's scheme.
_C12, _C11, _C10, _C9 = 1 / 479001600, 1 / 39916800, 1 / 3628800, 1 / 362880
_C8, _C7, _C6, _C5 = 1 / 40320, 1 / 5040, 1 / 720, 1 / 120
_C4, _C3, _C2 = 1 / 24, 1 / 6, 1 / 2


def _exp_taylor(u, degree):
    """exp(u) for small |u|: the Taylor polynomial of ``degree`` (6, 8 or 12), or ``math.exp``
    (degree 0). The truncation stays below 3e-18 relative for ``|u| <=`` 0.01, 0.05 and 0.25
    respectively (``taylor_degree``): exact to rounding (within 1 ulp of ``math.exp``).

    Degree 6, the usual one, is evaluated by Estrin's scheme, the small terms summed before
    the 1 is added: its chain of dependent operations is about half of Horner's, and the
    meta step's loop is bound by that latency (7 % less time per update than Horner's
    degree 6, in-process A/B at the paper's size; 0.3 % of its values differ from
    ``math.exp``'s, by 1 ulp, as with Horner). Degrees 8 and 12 use Horner's scheme.
    """
    if degree == 6:
        u2 = u * u
        return 1.0 + (u + (u2 * (_C2 + _C3 * u) + (u2 * u2) * ((_C4 + _C5 * u) + u2 * _C6)))
    elif degree == 8:
        p = _C8
    elif degree == 12:
        p = _C12
        p = p * u + _C11
        p = p * u + _C10
        p = p * u + _C9
        p = p * u + _C8
    else:
        return math.exp(u)
    if degree >= 8:
        p = p * u + _C7
        p = p * u + _C6
    p = p * u + _C5
    p = p * u + _C4
    p = p * u + _C3
    p = p * u + _C2
    p = p * u + 1.0
    return p * u + 1.0


def taylor_degree(theta):
    """The degree of the meta step's exponential for this theta (``|u| <= |theta|``; 0: ``math.exp``).

    The kernels take it as an argument (the Horde computes it once): each degree is its
    own compiled loop, so the fewest multiplications serve the usual theta (the paper's
    0.01: degree 6, about 12 % of the update's time less than degree 8 at the paper's size).
    """
    if abs(theta) <= _DEGREE_6_LIMIT:
        return 6
    if abs(theta) <= _DEGREE_8_LIMIT:
        return 8
    if abs(theta) <= POLYNOMIAL_EXP_LIMIT:
        return 12
    return 0


def _meta_row_of(td_change, decay, share, h, xi, rel, theta, degree, effective):
    """Normaliser, meta step and share of ``M`` of one row, for every GVF (Algorithm 1).

    With ``c = gamma x_i(S_{t+1}) - x_i(S_t)``, ``z`` the trace and ``a`` the GVF's
    step-size scale: ``td_change = delta * c``, ``decay = a * c * z / tau`` and
    ``share = a * c * z``, constant over the rows of one kind. Per element::

        m = delta c h;  xi <- max(|m|, xi - alpha c z (|m| - xi) / tau)
        beta <- beta - theta m / xi  (as rel *= exp(-theta m / xi));  M += -alpha c z

    the products regrouped (``alpha = rel * a``), so one rounding apart from the
    printed order. ``degree`` is a compile-time constant (``_meta_row`` calls this with a
    literal): the polynomial's branch is then gone from the loop, which is vectorised.
    """
    _literally(degree)
    for g in range(td_change.shape[0]):
        normaliser = xi[g]
        meta_gradient = td_change[g] * h[g]
        magnitude = abs(meta_gradient)
        normaliser = max(magnitude, normaliser - rel[g] * decay[g] * (magnitude - normaliser))
        xi[g] = normaliser
        relative = rel[g] * _exp_taylor(-theta * (meta_gradient / (normaliser if normaliser > 0.0 else 1.0)),
                                        degree)
        rel[g] = relative
        effective[g] -= relative * share[g]


def _meta_row(td_change, decay, share, h, xi, rel, theta, degree, effective):
    """``_meta_row_of`` for ``degree`` (``taylor_degree(theta)``), each degree compiled apart.

    A degree tested inside the loop over the GVFs is not taken out of it by the compiler
    (the loop then ran 2.2x slower, measured): the branch is here, once per row.
    """
    if degree == 6:
        _meta_row_of(td_change, decay, share, h, xi, rel, theta, 6, effective)
    elif degree == 8:
        _meta_row_of(td_change, decay, share, h, xi, rel, theta, 8, effective)
    elif degree == 12:
        _meta_row_of(td_change, decay, share, h, xi, rel, theta, 12, effective)
    else:
        _meta_row_of(td_change, decay, share, h, xi, rel, theta, 0, effective)


def _weight_row(td_errors, step_scale, change, trace, w, h, rel):
    """Weights and update traces of one row: ``alpha = rel * step_scale`` (scale over M)."""
    for g in range(td_errors.shape[0]):
        step_size = rel[g] * step_scale[g]
        weight_step = step_size * td_errors[g] * trace[g]
        w[g] += weight_step
        h[g] = h[g] * max(1.0 + step_size * trace[g] * change[g], 0.0) + weight_step


def _prefetch_state_rows(feature, relative_step_sizes, update_traces, normalisers):
    """Prefetch the rows of ``feature`` that the meta step reads and writes."""
    _prefetch_row(relative_step_sizes, feature)
    _prefetch_row(update_traces, feature)
    _prefetch_row(normalisers, feature)


def _strictly_increasing_below(indices, limit):
    """Whether ``indices`` is strictly increasing, from at least 0 to below ``limit``."""
    previous = -1
    for index in indices:
        if index <= previous:
            return False
        previous = index
    return previous < limit


def _rescale_due(overshoot, log_step_size_scale, fold_limit):
    """Whether ``Horde._rescale`` has anything to do: an overshoot above 1, or a GVF's log
    scale beyond the fold limit. One loop instead of numpy's four calls on arrays of one
    value per GVF (``any``, a comparison, ``abs``, ``flatnonzero``: about 10 us a step);
    the rescale itself stays numpy (its ``log`` must be numpy's, bit for bit)."""
    for g in range(overshoot.shape[0]):
        if overshoot[g] > 1.0 or abs(log_step_size_scale[g]) > fold_limit:
            return True
    return False


def _all_finite(values):
    """``numpy.all(numpy.isfinite(values))`` for a 1-D array, in one loop: the checks of a
    reading's cumulants and TD errors (two numpy calls and a reduction's wrapper, about 3 us,
    for 108 values)."""
    for value in values:
        if not math.isfinite(value):
            return False
    return True


def _sum_rows(weights, rows, out):
    """``out[g] = sum over rows r of weights[r, g]``, in the weights' dtype, row after row:
    the order (and so the bits) of numpy's ``weights[rows].sum(axis=0)``, which adds the rows
    of a gathered C-ordered block one after the other, without gathering the block (at the
    paper's size 65 against 222 us per prediction). ``rows`` holds at least one index."""
    n = out.shape[0]
    first = weights[rows[0]]
    for g in range(n):
        out[g] = first[g]
    for k in range(1, rows.shape[0]):
        row = weights[rows[k]]
        for g in range(n):
            out[g] += row[g]
    return out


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
        if row + PREFETCH_AHEAD < n and kind[row + PREFETCH_AHEAD] & 3:
            _prefetch_row(weights, support[row + PREFETCH_AHEAD])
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
        if row + PREFETCH_AHEAD < n:
            ahead = support[row + PREFETCH_AHEAD]
            _prefetch_row(weights, ahead)
            if kind[row + PREFETCH_AHEAD] & 1:
                _prefetch_row(relative_step_sizes, ahead)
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
                   normalisers, visited, step_size_scale, gamma, theta, tau, support, kind, td_errors, degree):
    """One TIDBD(0) step (errata applied) in place; returns the overshoot ``M`` per GVF.

    With lambda = 0 the trace of a feature is its activity in S_t (erratum 1), so the
    support is ``S_t U S_{t+1}`` and no trace array is needed. ``td_errors`` receives the
    TD errors; ``support`` and ``kind`` are scratch of length at least
    ``len(active) + len(next_active)``; ``degree`` is ``taylor_degree(theta)``.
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
            if row + PREFETCH_AHEAD < n:
                # weights were read by pass 1, most likely still cached
                _prefetch_state_rows(support[row + PREFETCH_AHEAD], relative_step_sizes, update_traces,
                                     normalisers)
            feature = support[row]
            k = kind[row]
            h = update_traces[feature]
            rel = relative_step_sizes[feature]
            if k == 2:
                _meta_row(td_next, zeros, zeros, h, normalisers[feature], rel, theta, degree, effective)
                continue
            visited[feature] = True
            if k == 3:
                _meta_row(td_both, decay_both, share_both, h, normalisers[feature], rel, theta, degree, effective)
                _weight_row(td_errors, step_size_scale, change_both, ones, weights[feature], h, rel)
            else:
                _meta_row(td_active, decay_active, share_active, h, normalisers[feature], rel, theta,
                          degree, effective)
                _weight_row(td_errors, step_size_scale, change_active, ones, weights[feature], h, rel)
        return np.maximum(effective, 1.0)
    # Pass 2: normalisers, meta steps, the overshoot.
    for row in range(n):
        if row + PREFETCH_AHEAD < n:
            _prefetch_state_rows(support[row + PREFETCH_AHEAD], relative_step_sizes, update_traces,
                                 normalisers)
        feature = support[row]
        k = kind[row]
        h = update_traces[feature]
        xi = normalisers[feature]
        rel = relative_step_sizes[feature]
        if k == 3:
            _meta_row(td_both, decay_both, share_both, h, xi, rel, theta, degree, effective)
        elif k == 1:
            _meta_row(td_active, decay_active, share_active, h, xi, rel, theta, degree, effective)
        else:
            # Not in S_t: trace 0, so the decay term of xi and the share of M are 0.
            _meta_row(td_next, zeros, zeros, h, xi, rel, theta, degree, effective)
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
                  theta, tau, support, kind, td_errors, trace_row, degree):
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
        if row + PREFETCH_AHEAD < n and kind[row + PREFETCH_AHEAD] & 3:
            _prefetch_state_rows(support[row + PREFETCH_AHEAD], relative_step_sizes, update_traces,
                                 normalisers)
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
                  relative_step_sizes[feature], theta, degree, effective)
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


if AVAILABLE:
    _jit = numba.njit(cache=True, nogil=True, error_model="numpy")
    _prefetch_row = _jit(_prefetch_row)
    _prefetch_state_rows = _jit(_prefetch_state_rows)
    _exp_taylor = _jit(_exp_taylor)
    _meta_row_of = _jit(_meta_row_of)
    _meta_row = _jit(_meta_row)
    _weight_row = _jit(_weight_row)
    merge_support = _jit(_merge_support)
    strictly_increasing_below = _jit(_strictly_increasing_below)
    sum_rows = _jit(_sum_rows)
    rescale_due = _jit(_rescale_due)
    all_finite = _jit(_all_finite)
    _merge_support = merge_support
    _td_errors = _jit(_td_errors)
    _td_errors_and_bound = _jit(_td_errors_and_bound)
    tidbd_lambda0 = _jit(_tidbd_lambda0)
    advance_traces = _jit(_advance_traces)
    _merge_traced = _jit(_merge_traced)
    tidbd_traced = _jit(_tidbd_traced)
else:  # pragma: no cover - exercised where numba is not installed
    merge_support = _merge_support
    strictly_increasing_below = _strictly_increasing_below
    tidbd_lambda0 = tidbd_traced = advance_traces = sum_rows = rescale_due = None

    def all_finite(values):
        return bool(np.all(np.isfinite(values)))
