"""Compiled preparation of one reading: the missing-value hold and the min-max normaliser in one pass.

:meth:`engine.pipeline.HordePipeline.learn` fills a reading's missing values from
:class:`engine.datasets.MissingValueHold` and normalises it with
:class:`engine.datasets.MinMaxNormaliser`: about ten numpy calls on arrays of one value per
sensor, each a few microseconds of call overhead for nanoseconds of arithmetic (33 of a
reading's 330 us of learning at the MPL's 108 sensors, the benchmark's
``python bench/engine.py --reading``). Here they are one loop.

The same bits as the numpy path, value for value (``tests/test_reading_kernels.py`` proves it
on readings with missing values, signed zeros, values outside the range, infinities and
sensors of empty range): each value goes through the same IEEE operations in the same order,
``(x - low) * scale``, then the empty range's ``1.0`` above ``low``, then the clip, which like
``numpy.clip`` keeps a value that is neither below 0 nor above the top as it is (``-0.0``
stays ``-0.0``). No fast-math.

numba is optional: without it ``AVAILABLE`` is False and the pipeline keeps its numpy path.

Examples
--------
>>> import numpy as np
>>> held, reported, counts = np.array([0.5, 0.5]), np.zeros(2, bool), np.zeros(2, np.int64)
>>> out, new_held = np.empty(2), np.empty(2)
>>> missing = fill_and_normalise(np.array([3.0, np.nan]), held, reported, counts, np.zeros(2),
...                              np.array([0.25, 1.0]), np.zeros(2, bool), np.nextafter(1.0, 0.0), new_held, out)
>>> int(missing), out.tolist(), new_held.tolist(), reported.tolist(), counts.tolist()
(1, [0.75, 0.5], [3.0, 0.5], [True, False], [0, 1])
"""

from __future__ import annotations

from engine.kernels import AVAILABLE, numba

__all__ = ["AVAILABLE", "fill_and_normalise"]


def _fill_and_normalise(values, held, reported, missing_counts, low, scale, constant, top, new_held, out):
    """Fill ``values`` from ``held`` where NaN, count, and normalise into ``out``.

    ``new_held`` receives the filled reading (the hold's next ``held``: a new array, as
    :meth:`engine.datasets.MissingValueHold.fill` makes one, so a saved state that shares the
    old one is never changed); ``reported`` and ``missing_counts`` are updated in place.
    Returns how many values were missing.
    """
    n_missing = 0
    for i in range(values.shape[0]):
        value = values[i]
        if value != value:  # NaN: the sensor did not report
            value = held[i]
            missing_counts[i] += 1
            n_missing += 1
        else:
            reported[i] = True
        new_held[i] = value
        scaled = (value - low[i]) * scale[i]
        if constant[i] and value > low[i]:
            scaled = 1.0
        if scaled < 0.0:
            scaled = 0.0
        elif scaled > top:
            scaled = top
        out[i] = scaled
    return n_missing


if AVAILABLE:
    fill_and_normalise = numba.njit(cache=True, nogil=True, error_model="numpy")(_fill_and_normalise)
else:  # pragma: no cover - exercised where numba is not installed
    fill_and_normalise = _fill_and_normalise
