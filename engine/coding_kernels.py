"""Compiled search of the selective Kanerva coder (``engine.coding``): scan and proven selection.

The uint8 scan of the prototypes (the one kernel compiled with floating-point contraction:
its error bound holds for any order and fusing), and the proven selection from approximate
scores (histogram threshold, candidates, exact float64 keys in a fixed order, the proof,
and the wider second round), over every score or over the shortlist a scan keeps. ``engine.coding`` documents the exactness scheme and has the
numpy transcription used where numba is not installed.
"""

from __future__ import annotations

import numpy as np

from engine.kernels import AVAILABLE, _prefetch_row, numba

__all__ = ["SCAN_LANES", "observation_sums", "scan_scores", "select_exact", "select_rows", "select_scored", "shortlist"]


#: Prototypes per block of the quantised layout (``engine.coding``).
SCAN_LANES = 32
#: Bins of the histogram that places the selection's threshold.
_BINS = 4096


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
    """``keys[c] = _exact_key(candidates[c])``, four rows at a time.

    The next four rows are prefetched while four are summed: the candidates are scattered
    through the float64 prototypes (26 MB at the paper's size), so each row is a cache miss
    whose latency the arithmetic of the current four can hide. A prefetch changes no value.
    """
    for c in range(0, m - 3, 4):
        for ahead in range(c + 4, min(c + 8, m)):
            _prefetch_row(prototypes, candidates[ahead])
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
            every_index, candidates, keys, counts, out):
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
    return _select_scored(approx, low, high, every_index, np.inf, half_squared_norms, prototypes, x, bound,
                          n_active, candidates, keys, counts, out)


def _select_sure(approx, index_of, tau, sure, half_squared_norms, prototypes, x, bound, n_active,
                 candidates, keys, out):
    """The proven choice with exact keys only where the scores cannot decide.

    ``approx[k]`` is the score of prototype ``index_of[k]`` (``index_of`` increasing), and
    every prototype scoring at most ``tau`` is among them. Candidates: ``a <= tau``. Of
    these, those with ``a < sure`` are taken without an exact key, the others (the band
    around the threshold) are ranked by their keys, and ``need = n_active - n_sure`` of
    them chosen. Proof, checked: every prototype left out has ``k_i >= a_i - bound >
    tau - bound >= worst``, and every one taken unranked has ``k_i <= a_i + bound <
    worst``; so the chosen are exactly the ``n_active`` smallest keys, ties to the lower
    index. Returns False (nothing proven) otherwise.
    """
    n_scores = approx.shape[0]
    m = 0
    n_band = 0
    sure_max = -np.inf
    for k in range(n_scores):
        a = approx[k]
        if a <= tau:
            candidates[m] = k  # a position in ``approx``, mapped to a prototype below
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
            band[j] = index_of[candidates[c]]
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
        position = candidates[c]
        if approx[position] < sure:
            out[n] = index_of[position]
            n += 1
            continue
        key = keys[j]
        j += 1
        if key < worst or (key == worst and ties > 0):
            if key == worst:
                ties -= 1
            out[n] = index_of[position]
            n += 1
    return True


def _select_scored(approx, low, high, index_of, limit, half_squared_norms, prototypes, x, bound, n_active,
                   candidates, keys, counts, out):
    """``_select`` once the approximate scores (and their min and max) are computed.

    ``approx[k]`` is the score of prototype ``index_of[k]`` (increasing): every prototype,
    with ``limit = inf``, or a shortlist that holds every prototype scoring at most
    ``limit``. A choice is made only from what the scores prove: when the shortlist
    cannot prove it (too few entries, or a threshold above ``limit``), returns -1 and
    ``out`` means nothing. Otherwise the number of rounds (0: every prototype ranked).
    """
    n_scores = approx.shape[0]
    if n_scores < n_active:
        return -1
    for b in range(_BINS):
        counts[b] = 0
    inverse_width = _BINS / (high - low) if high > low else 0.0
    for k in range(n_scores):
        b = int((approx[k] - low) * inverse_width)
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
    if tau > limit:
        return -1
    if inverse_width > 0.0 and top > 0:
        # At most the n_active-th smallest score (one bin of slack): a prototype scoring
        # 2 bounds below it is chosen whatever its exact key, and needs none.
        sure = low + (top - 1) / inverse_width - 2.0 * bound
        if _select_sure(approx, index_of, tau, sure, half_squared_norms, prototypes, x, bound, n_active,
                        candidates, keys, out):
            return 1
    for rounds in range(1, 4):
        m = 0
        for k in range(n_scores):
            if approx[k] <= tau:
                candidates[m] = index_of[k]
                m += 1
        if m < n_active:  # cannot happen with a valid bound; widen
            tau = high + 2.0 * bound
            if tau > limit:
                return -1
            continue
        _exact_keys_of(prototypes, half_squared_norms, candidates, m, x, keys)
        worst = _choose(keys, candidates, m, n_active, out)
        if worst <= tau - bound:
            return rounds
        tau = worst + 2.0 * bound
        if tau > limit:
            return -1
    if limit < np.inf:
        return -1
    n_prototypes = half_squared_norms.shape[0]
    for i in range(n_prototypes):
        candidates[i] = i
        keys[i] = _exact_key(prototypes, half_squared_norms, i, x)
    _choose(keys, candidates, n_prototypes, n_active, out)
    return 0


def _select_exact(approx, low, high, shortlist, n_short, limit, every_index, half_squared_norms, prototypes,
                  x, bound, n_active, short_scores, candidates, keys, counts, out):
    """The exact choice from one scan's scores: from its shortlist when that proves it, else
    from every score. Returns the largest score among the chosen (at least the
    ``n_active``-th smallest score, and within ``2 bound`` of it) and whether the
    shortlist sufficed.

    ``shortlist[:n_short]`` holds, in increasing order, every prototype whose score is at
    most ``limit`` (``_scan_scores``); the proofs of ``_select_scored`` then need only
    those, a few per cent of the prototypes instead of all of them.
    """
    rounds = -1
    if n_short >= n_active:
        short_high = -np.inf
        for k in range(n_short):
            a = approx[shortlist[k]]
            short_scores[k] = a
            short_high = max(short_high, a)
        rounds = _select_scored(short_scores[:n_short], low, short_high, shortlist[:n_short], limit,
                                half_squared_norms, prototypes, x, bound, n_active, candidates, keys, counts,
                                out)
    if rounds < 0:
        _select_scored(approx, low, high, every_index, np.inf, half_squared_norms, prototypes, x, bound,
                       n_active, candidates, keys, counts, out)
    largest = -np.inf
    for c in range(n_active):
        largest = max(largest, approx[out[c]])
    return largest, rounds >= 0


def _shortlist(approx, cutoff, shortlist, n_short):
    """Keep in ``shortlist`` the indices whose score is at most ``cutoff``, in order; returns
    how many. ``n_short < 0``: choose among every index (``shortlist`` is then written
    from the start), else among ``shortlist[:n_short]`` (narrowed in place)."""
    kept = 0
    if n_short < 0:
        for i in range(approx.shape[0]):
            if approx[i] <= cutoff:
                shortlist[kept] = i
                kept += 1
        return kept
    for k in range(n_short):
        i = shortlist[k]
        if approx[i] <= cutoff:
            shortlist[kept] = i
            kept += 1
    return kept


def _scan_scores(blocks, x32, scale, half_squared_norms, centring, shift, approx, cutoff, shortlist):
    """The uint8 scan: ``acc_i = sum_j q_ij x32_j`` in float32 for the blocked prototypes,
    and the scores of ``_approximate_scores`` computed from it as each block ends (no pass
    over the products).

    ``blocks`` is ``n_blocks x n_dims x SCAN_LANES``: block b holds prototypes
    ``b * SCAN_LANES ...``, dimension-major, so the loop over the lanes is contiguous and
    vectorised. Eight dimensions per update of the accumulators: the sum's order differs
    from left to right, which the caller's error bound allows (it holds for any order and
    any fusing: this kernel is compiled with floating-point contraction), and the
    accumulators' store-to-load chain is paid once per eight dimensions. ``shortlist`` receives, in increasing order, every
    prototype scoring at most ``cutoff`` (none for ``-inf``); returns the scores' min and
    max and the shortlist's length."""
    n_blocks, n_dims, lanes = blocks.shape
    n = half_squared_norms.shape[0]
    acc = np.empty(lanes, np.float32)
    lows = np.full(lanes, np.inf)
    highs = np.full(lanes, -np.inf)
    n_short = 0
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
        for i in range(base, min(base + lanes, n)):
            if approx[i] <= cutoff:
                shortlist[n_short] = i
                n_short += 1
    return lows.min(), highs.max(), n_short


def _select_rows(acc, scale, half_squared_norms, centring, prototypes, observations, bounds, n_active,
                 approx, every_index, candidates, keys, counts, out, rounds):
    """``_select`` for every row of a matrix of approximate products (the batched path)."""
    for r in range(acc.shape[0]):
        rounds[r] = _select(acc[r], scale, half_squared_norms, centring, 0.0, prototypes,
                            observations[r], bounds[r], n_active, approx, every_index, candidates, keys,
                            counts, out[r])


def _observation_sums(x, previous, out):
    """Whether one observation is finite and within [0, 1]; and, in ``out``, the sums the
    coder's bounds need: ``|x|_1``, ``mean(x)``, ``|x - mean(x)|_2`` and ``|x - previous|_2``.

    Each sum in index order: ``engine.coding``'s bounds hold for any summation order (their
    slack is far above the difference), so they need not be numpy's pairwise bits; the
    features do not depend on the bounds' bits either (every selection is proven exact).
    """
    n = x.shape[0]
    ok = True
    abs_sum = 0.0
    total = 0.0
    drift = 0.0
    for j in range(n):
        value = x[j]
        if not (0.0 <= value <= 1.0):  # NaN fails too
            ok = False
        abs_sum += abs(value)
        total += value
        step = value - previous[j]
        drift += step * step
    mean = total / n
    centred = 0.0
    for j in range(n):
        deviation = x[j] - mean
        centred += deviation * deviation
    out[0] = abs_sum
    out[1] = mean
    out[2] = np.sqrt(centred)
    out[3] = np.sqrt(drift)
    return ok


if AVAILABLE:
    _jit = numba.njit(cache=True, nogil=True, error_model="numpy")
    observation_sums = _jit(_observation_sums)
    _exact_key = _jit(_exact_key)
    _exact_key4 = _jit(_exact_key4)
    _exact_keys_of = _jit(_exact_keys_of)
    _approximate_scores = _jit(_approximate_scores)
    _choose = _jit(_choose)
    _select_sure = _jit(_select_sure)
    _select_scored = _jit(_select_scored)
    _select_exact = _jit(_select_exact)
    _shortlist = _jit(_shortlist)
    _select = _jit(_select)
    _scan_scores = numba.njit(cache=True, nogil=True, fastmath={"contract"})(_scan_scores)
    select_rows = _jit(_select_rows)
    scan_scores, select_scored, select_exact, shortlist = _scan_scores, _select_scored, _select_exact, _shortlist
else:  # pragma: no cover - exercised where numba is not installed
    select_rows = scan_scores = select_scored = select_exact = shortlist = observation_sums = None
