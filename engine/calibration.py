"""Calibrating a detector's threshold for a target false-alarm rate from healthy streaming.

The device statistic's excursions above a high quantile of its healthy values are fitted
with an exponential tail (peaks over a threshold); the threshold is where the expected
number of excursions per hour reaching it equals the target. With few excursions (a few per
hour of healthy data) the fit uses upper confidence bounds of the rate and the scale, so
that little calibration data errs towards fewer false alarms.

References
----------
Coles (2001). An Introduction to Statistical Modeling of Extreme Values. Springer
(peaks over a threshold with an exponential tail).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["TailCalibration", "calibrate_threshold"]


@dataclass(frozen=True)
class TailCalibration:
    """An exponential tail fitted to the healthy device statistic's excursions above ``level``.

    Excursions (runs of consecutive snapshots above ``level``) happen ``excursions_per_hour``
    times per hour of healthy streaming; an excursion's peak exceeds ``level + x`` with
    probability ``exp(-x / scale)``. ``threshold`` is where the expected number of
    excursions per hour reaching it equals the target false-alarm rate.
    """

    threshold: float
    level: float
    scale: float
    excursions_per_hour: float
    hours: float
    false_alarms_per_hour: float
    snapshots_per_hour: float
    healthy_maximum: float

    def exceedances_per_hour(self, statistic: float) -> float:
        """Expected healthy excursions per hour that reach ``statistic``."""
        return self.excursions_per_hour * math.exp(-max(statistic - self.level, 0.0) / self.scale)

    def p_value(self, statistic: float) -> float:
        """Probability that one healthy evaluation reaches ``statistic`` (family-wise)."""
        return min(1.0, self.exceedances_per_hour(statistic) / self.snapshots_per_hour)

    def state_dict(self) -> dict:
        return asdict(self)


def _chi2_quantile(probability: float, dof: float) -> float:
    """The chi-square quantile by the Wilson-Hilferty approximation (good to ~1% for dof >= 2)."""
    z = _normal_quantile(probability)
    return dof * (1 - 2 / (9 * dof) + z * math.sqrt(2 / (9 * dof))) ** 3


def _normal_quantile(probability: float) -> float:
    """The standard normal quantile (Acklam's rational approximation, relative error < 1.2e-9)."""
    a = (-3.969683028665376e+01, 2.209460984245205e+02, -2.759285104469687e+02, 1.383577518672690e+02,
         -3.066479806614716e+01, 2.506628277459239e+00)
    b = (-5.447609879822406e+01, 1.615858368580409e+02, -1.556989798598866e+02, 6.680131188771972e+01,
         -1.328068155288572e+01)
    c = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e+00, -2.549732539343734e+00,
         4.374664141464968e+00, 2.938163982698783e+00)
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e+00, 3.754408661907416e+00)
    if probability < 0.02425:
        q = math.sqrt(-2 * math.log(probability))
        return (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / \
            ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1)
    if probability > 1 - 0.02425:
        return -_normal_quantile(1 - probability)
    q = probability - 0.5
    r = q * q
    return (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q / \
        (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1)


def calibrate_threshold(healthy_statistics, hours: float, false_alarms_per_hour: float,
                        level_quantile: float = 0.99, confidence: float = 0.95) -> TailCalibration:
    """The device-statistic threshold for a target false-alarm rate, from healthy streaming.

    Parameters
    ----------
    healthy_statistics
        Device statistics (one per snapshot, after each run's baseline) of healthy runs:
        one array per run, so that excursions never span two runs.
    hours
        Hours of healthy streaming those statistics cover, all runs together.
    false_alarms_per_hour
        Target: expected excursions above the threshold per hour of healthy streaming
        (1 per 8 hours: ``1 / 8``). A false alarm also needs the condition to hold for the
        alert's pending time, so the achieved rate is at most this.
    level_quantile
        Quantile of all healthy statistics above which excursions are fitted.
    confidence
        The tail is fitted from few excursions (a few per hour of healthy data), so the
        threshold uses upper confidence bounds at this level of both the excursion rate
        (Poisson) and the exponential scale (chi-square): with little calibration data
        it errs towards fewer false alarms. ``0.5`` gives (nearly) the point estimates.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> runs = [np.abs(rng.standard_normal(3600)) for _ in range(4)]
    >>> tail = calibrate_threshold(runs, hours=4.0, false_alarms_per_hour=0.125)
    >>> bool(tail.level < tail.threshold), bool(tail.healthy_maximum < tail.threshold + 1)
    (True, True)
    >>> round(tail.exceedances_per_hour(tail.threshold), 3)
    0.125
    >>> loose = calibrate_threshold(runs, hours=4.0, false_alarms_per_hour=0.125, confidence=0.5)
    >>> bool(loose.threshold < tail.threshold)
    True
    """
    runs = [np.asarray(run, dtype=np.float64) for run in healthy_statistics]
    pooled = np.concatenate(runs)
    if pooled.size < 10 or hours <= 0:
        raise ValueError("calibration needs at least 10 healthy statistics and hours > 0")
    level = float(np.quantile(pooled, level_quantile))
    peaks = []
    for run in runs:
        above = run > level
        # Runs of consecutive snapshots above the level: each is one excursion, one peak.
        edges = np.flatnonzero(np.diff(np.concatenate([[False], above, [False]]).astype(np.int8)))
        peaks.extend(run[start:stop].max() for start, stop in zip(edges[::2], edges[1::2]))
    peaks = np.asarray(peaks)
    n = peaks.size
    # Upper bounds: Poisson rate, chi2(2n + 2) / 2 events; exponential mean, 2 n mean / chi2_low(2n).
    excursions_per_hour = _chi2_quantile(confidence, 2 * n + 2) / 2 / hours
    scale = 2 * float(np.sum(peaks - level)) / _chi2_quantile(1 - confidence, 2 * n) if n else 1.0
    scale = max(scale, 1e-9)
    if excursions_per_hour > false_alarms_per_hour:
        threshold = level + scale * math.log(excursions_per_hour / false_alarms_per_hour)
    else:
        threshold = level
    return TailCalibration(
        threshold=float(threshold), level=level, scale=scale, excursions_per_hour=float(excursions_per_hour),
        hours=float(hours), false_alarms_per_hour=float(false_alarms_per_hour),
        snapshots_per_hour=float(pooled.size / hours), healthy_maximum=float(pooled.max()),
    )
