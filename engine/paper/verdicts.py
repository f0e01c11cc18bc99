"""Verdicts with their uncertainty: a statistic, its bootstrap interval, a tolerance, three outcomes.

A claim of the paper is a *region* of a statistic (e.g. "TIDBD / TD within [0.8, 1.25]", "the
faulty maximum / the normal one >= 1.5", "rest 3 / rest 2 > 1 + tolerance"); the statistic
is computed from units that vary independently, resampled with replacement:

- the **trials** (experiments 1 to 3: trial *k* of every learner and fault shares the
  session seed *k*, so paired statistics resample the same trials for both sides);
- where the paper's protocol has one run (the sweep and experiment 4 are trial 0), the
  **time blocks** of that run: the session cut into :data:`N_BLOCKS` contiguous blocks,
  each block's mean of the per-step RMSE the unit (a block bootstrap; it says how much the
  verdict depends on which stretches of the session weigh in, not how it varies over
  sessions).

:func:`bootstrap` gives the percentile interval (:data:`LEVEL`, :data:`N_RESAMPLES`
resamples, seeded: the same numbers give the same interval). :func:`verdict`:
**holds** if the whole interval lies in the claim's region, **does not hold** if none of
it does, **inconclusive** otherwise. With two or three trials the interval is crude (a
bootstrap of three values has at most ten distinct means); ``--tiny``'s verdicts are a
smoke test and not counted.

Examples
--------
>>> values = np.array([1.0, 1.2, 0.9, 1.1, 1.05])
>>> low, high = bootstrap([values], lambda v: float(v.mean()))
>>> bool(low < values.mean() < high), verdict((low, high), lower=0.8, upper=1.25)
(True, 'holds')
>>> verdict((0.5, 0.9), lower=1.0), verdict((0.9, 1.1), lower=1.0), verdict((1.1, 1.3), lower=1.0)
('does not hold', 'inconclusive', 'holds')
>>> block_means(np.arange(40.0), n_blocks=4)
[4.5, 14.5, 24.5, 34.5]
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

__all__ = ["N_BLOCKS", "LEVEL", "N_RESAMPLES", "SEED", "VERDICTS", "block_means", "bootstrap", "verdict",
           "resample_indices"]

#: Contiguous time blocks of a single run's session (the unit of a single run's interval).
N_BLOCKS = 20
#: The interval's coverage.
LEVEL = 0.95
N_RESAMPLES = 2000
SEED = 20200403
VERDICTS = ("holds", "does not hold", "inconclusive", "not tested")


def block_means(per_step, n_blocks: int = N_BLOCKS) -> list[float]:
    """The mean (NaN steps ignored) of ``per_step`` over each of ``n_blocks`` contiguous blocks."""
    values = np.asarray(per_step, dtype=np.float64)
    means = []
    for block in np.array_split(values, n_blocks):
        finite = block[np.isfinite(block)]
        means.append(float(finite.mean()) if finite.size else float("nan"))
    return means


def resample_indices(n_units: int, n_resamples: int = N_RESAMPLES, seed: int = SEED) -> np.ndarray:
    """``n_resamples x n_units`` indices drawn with replacement (row 0: the units themselves)."""
    rng = np.random.default_rng(seed)
    indices = rng.integers(0, n_units, size=(n_resamples, n_units))
    indices[0] = np.arange(n_units)
    return indices


def bootstrap(samples: Sequence, statistic: Callable, level: float = LEVEL, n_resamples: int = N_RESAMPLES,
              seed: int = SEED) -> tuple[float, float]:
    """Percentile interval of ``statistic(*resampled)``: every array of ``samples`` is resampled
    along its first axis with the *same* indices (paired units; they must have the same length).

    A statistic that is NaN on a resample is left out; all NaN gives (nan, nan).
    """
    arrays = [np.asarray(sample, dtype=np.float64) for sample in samples]
    n_units = arrays[0].shape[0]
    if any(a.shape[0] != n_units for a in arrays):
        raise ValueError("paired samples need the same number of units")
    if n_units == 0:
        return float("nan"), float("nan")
    values = np.array([statistic(*(a[rows] for a in arrays)) for rows in resample_indices(n_units, n_resamples, seed)],
                      dtype=np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return float("nan"), float("nan")
    tail = (1.0 - level) / 2.0
    return float(np.quantile(values, tail)), float(np.quantile(values, 1.0 - tail))


def verdict(interval: tuple[float, float], lower: float = -math.inf, upper: float = math.inf) -> str:
    """``holds`` if the interval lies in ``[lower, upper]``, ``does not hold`` if it misses it, else ``inconclusive``."""
    low, high = interval
    if math.isnan(low) or math.isnan(high):
        return "inconclusive"
    if low >= lower and high <= upper:
        return "holds"
    if high < lower or low > upper:
        return "does not hold"
    return "inconclusive"
