"""The standard sensor monitors, as baselines for the step-size detector (pure numpy).

One class per method, named as in the literature, each used the same way: ``fit(healthy)``
on a healthy ``(steps, sensors)`` stretch, then ``score(reading)`` one reading at a time (or
``score_batch(values)``), which returns a :class:`Score`: a per-sensor statistic (for
attribution) and a device statistic (to threshold). :func:`calibrate_monitor` sets a
monitor's ``threshold`` for a target false-alarm rate from its device statistic on healthy
calibration runs, with :func:`engine.calibration.calibrate_threshold` (the detector's own
calibration). ``state_dict()`` / ``from_state_dict()`` save and restore a monitor, fitted
parameters and streaming state alike.

* :class:`RollingRule`: per sensor, the rolling variance against the healthy one, the
  flat-line run length and the out-of-range count.
* :class:`PCAMonitor`: PCA on standardised healthy data, Hotelling's T² and the Q
  statistic (SPE), with per-sensor contributions to both for attribution.

River's ``drift.ADWIN`` and ``drift.KSWIN`` per sensor, the third baseline, live in
``bench/detection_methods.py`` (the engine imports only numpy).

Missing values (NaN) are held values upstream (:class:`engine.datasets.MissingValueHold`);
a monitor given one holds the sensor's last value (:class:`RollingRule`) or imputes it from
the other sensors and blames it for nothing (:class:`PCAMonitor`).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from engine.calibration import TailCalibration, calibrate_threshold

__all__ = ["Score", "RollingRule", "PCAMonitor", "calibrate_monitor"]


class Score(NamedTuple):
    """A monitor's output for one reading (or, from ``score_batch``, for each reading).

    ``sensor``: per-sensor statistic ``(n_sensors,)`` (``(steps, n_sensors)``); ``device``:
    the device statistic, a float (``(steps,)``). Larger is more abnormal.
    """

    sensor: np.ndarray
    device: float | np.ndarray


def _as_2d(values) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise ValueError(f"expected a (steps, sensors) array, got shape {values.shape}")
    return values


def _hold_forward(values: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """NaN replaced by the same column's last finite value (before any: ``initial``)."""
    out = values.copy()
    last = np.asarray(initial, dtype=np.float64).copy()
    for t in range(out.shape[0]):
        row = out[t]
        missing = ~np.isfinite(row)
        row[missing] = last[missing]
        last = row.copy()
    return out


def _rolling_sum(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing sums over ``window`` rows (fewer at the start)."""
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    upper = np.arange(1, x.shape[0] + 1)
    return c[upper] - c[np.maximum(upper - window, 0)]


class RollingRule:
    """Per-sensor rule monitor: rolling variance, flat-line run length and out-of-range count.

    For each sensor, on the trailing ``window`` readings:

    * *variance*: ``|log s - m| / h``, with ``s`` the window's standard deviation, ``m`` the
      median of ``log s`` over the healthy stretch and ``h`` the healthy ``variance_quantile``
      of ``|log s - m|`` (at least 0.1): 1 is the healthy extreme (too flat or too noisy);
      0 until the window is full (after :meth:`reset`); the variance has a floor, the larger
      of (1e-3 x the healthy median window std)² and a quantised sensor's step² / 12;
    * *flat line*: the number of consecutive identical readings divided by ``flat_run``;
    * *range*: the number of readings in the window outside the healthy range (its
      ``range_quantiles``, widened by ``range_margin`` x its span each side) divided by
      ``range_count`` (fitted: one more than the most in any healthy window).

    The per-sensor statistic is the largest of the three (its components are kept in
    :attr:`components`, rows ``variance``, ``flat``, ``range``); the device statistic is the
    largest per-sensor one. A missing value (NaN) holds the sensor's last value.

    Parameters
    ----------
    window
        Readings in the rolling window.
    flat_run
        Identical readings in a row that make a flat line (statistic 1). ``None``: fitted,
        ``ceil(flat_factor x`` the longest healthy run ``)``, at least ``min_flat_run``.
    flat_factor, min_flat_run
        See ``flat_run``.
    variance_quantile
        Healthy quantile of the variance deviation that maps to 1.
    range_quantiles, range_margin
        The healthy range's quantiles and margin (a fraction of the range, each side).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> healthy = rng.normal(0.0, 1.0, (2000, 3))
    >>> rule = RollingRule(window=20, flat_run=10).fit(healthy)
    >>> scores = rule.score_batch(np.vstack([rng.normal(0.0, 1.0, (50, 3)), np.full((15, 3), 0.3)]))
    >>> bool(scores.device[:50].max() < 1.5), float(scores.sensor[-1, 0])   # 15 identical: 1.5 flat runs
    (True, 1.5)
    >>> again = RollingRule.from_state_dict(rule.state_dict())
    >>> float(again.score(np.full(3, 0.3)).device), float(rule.score(np.full(3, 0.3)).device)
    (1.6, 1.6)

    References
    ----------
    Isermann (2006). Fault-Diagnosis Systems: An Introduction from Fault Detection to Fault
    Tolerance. Springer (limit and trend checking of single signals, ch. 7).
    """

    COMPONENTS = ("variance", "flat", "range")

    def __init__(self, window: int = 30, flat_run: int | None = None, flat_factor: float = 2.0,
                 min_flat_run: int = 5, variance_quantile: float = 0.999,
                 range_quantiles: tuple[float, float] = (0.001, 0.999), range_margin: float = 0.05):
        if window < 2:
            raise ValueError("window must be >= 2")
        self.window = int(window)
        self.flat_run = None if flat_run is None else int(flat_run)
        self.flat_factor = float(flat_factor)
        self.min_flat_run = int(min_flat_run)
        self.variance_quantile = float(variance_quantile)
        self.range_quantiles = tuple(float(q) for q in range_quantiles)
        self.range_margin = float(range_margin)
        self.threshold = math.inf
        self.fitted = False

    # ------------------------------------------------------------------ fitting
    def fit(self, healthy) -> "RollingRule":
        """Fit the healthy limits on a ``(steps, sensors)`` stretch (at least ``window`` readings)."""
        values = _as_2d(healthy)
        if values.shape[0] < self.window:
            raise ValueError(f"the healthy stretch ({values.shape[0]}) is shorter than the window ({self.window})")
        if np.any(np.all(~np.isfinite(values), axis=0)):
            raise ValueError("a sensor has no value in the healthy stretch")
        first = np.array([col[np.isfinite(col)][0] for col in values.T])
        held = _hold_forward(values, first)
        n = held.shape[1]
        lo, hi = np.quantile(held, self.range_quantiles, axis=0)
        span = hi - lo
        self.low = lo - self.range_margin * span
        self.high = hi + self.range_margin * span
        # Rolling standard deviation (full windows only), its log and its healthy spread.
        s1, s2 = _rolling_sum(held, self.window), _rolling_sum(held * held, self.window)
        var = np.maximum(s2 / self.window - (s1 / self.window) ** 2, 0.0)[self.window - 1:]
        std = np.sqrt(var)
        median_std = np.median(std, axis=0)
        scale = np.where(median_std > 0, median_std, np.where(span > 0, 1e-3 * span, 1e-12))
        # A variance floor: a quantised sensor's flat window is its quantisation noise, not log 0.
        from engine.faults import estimate_quantisation

        steps = np.array([estimate_quantisation(held[:, j]) for j in range(n)])
        self.var_floor = np.maximum((1e-3 * scale) ** 2, steps**2 / 12.0)
        log_std = 0.5 * np.log(var + self.var_floor)
        self.log_std_median = np.median(log_std, axis=0)
        deviation = np.abs(log_std - self.log_std_median)
        self.log_std_spread = np.maximum(np.quantile(deviation, self.variance_quantile, axis=0), 0.1)
        # Flat-line runs.
        if self.flat_run is None:
            longest = np.ones(n, dtype=np.int64)
            run = np.ones(n, dtype=np.int64)
            for t in range(1, held.shape[0]):
                run = np.where(held[t] == held[t - 1], run + 1, 1)
                longest = np.maximum(longest, run)
            self.flat_runs = np.maximum(np.ceil(self.flat_factor * longest), self.min_flat_run).astype(np.float64)
        else:
            self.flat_runs = np.full(n, float(self.flat_run))
        outside = ((held < self.low) | (held > self.high)).astype(np.float64)
        self.range_count = _rolling_sum(outside, self.window).max(axis=0) + 1.0
        self.initial = first
        self.fitted = True
        self.reset()
        return self

    @property
    def n_sensors(self) -> int:
        return int(self.low.size)

    # ------------------------------------------------------------------ streaming
    def reset(self) -> None:
        """Forget the streaming state (the windows, runs and last values); keep the fit."""
        n = self.n_sensors
        self._buffer = np.zeros((self.window, n))
        self._outside = np.zeros((self.window, n))
        self._filled = 0
        self._position = 0
        self._run = np.zeros(n)
        self._last = self.initial.copy()
        self.components = np.zeros((3, n))

    def score(self, reading) -> Score:
        """Score one reading (``(n_sensors,)``; NaN holds the last value)."""
        if not self.fitted:
            raise ValueError("fit the rule on a healthy stretch first")
        x = np.asarray(reading, dtype=np.float64).copy()
        missing = ~np.isfinite(x)
        x[missing] = self._last[missing]
        self._run = np.where((x == self._last) & (self._filled > 0), self._run + 1.0, 1.0)
        self._last = x
        self._buffer[self._position] = x
        self._outside[self._position] = (x < self.low) | (x > self.high)
        self._position = (self._position + 1) % self.window
        self._filled = min(self._filled + 1, self.window)
        window = self._buffer[: self._filled]
        if self._filled == self.window:
            var = np.var(window, axis=0)
            variance = np.abs(0.5 * np.log(var + self.var_floor) - self.log_std_median) / self.log_std_spread
        else:
            variance = np.zeros(self.n_sensors)
        flat = self._run / self.flat_runs
        out_of_range = self._outside[: self._filled].sum(axis=0) / self.range_count
        self.components = np.vstack([variance, flat, out_of_range])
        sensor = self.components.max(axis=0)
        return Score(sensor, float(sensor.max()))

    def score_batch(self, values) -> Score:
        """:meth:`score` on each reading in turn (the streaming state carries on)."""
        values = _as_2d(values)
        sensors = np.empty(values.shape)
        for t, row in enumerate(values):
            sensors[t] = self.score(row).sensor
        return Score(sensors, sensors.max(axis=1) if sensors.size else np.zeros(0))

    # ------------------------------------------------------------------ state
    _PARAMS = ("window", "flat_run", "flat_factor", "min_flat_run", "variance_quantile", "range_margin",
               "threshold", "fitted")
    _ARRAYS = ("low", "high", "var_floor", "log_std_median", "log_std_spread", "flat_runs", "range_count",
               "initial", "_buffer", "_outside", "_run", "_last", "components")

    def state_dict(self) -> dict:
        state = {name: getattr(self, name) for name in self._PARAMS}
        state["range_quantiles"] = list(self.range_quantiles)
        if self.fitted:
            state.update({name: np.array(getattr(self, name)) for name in self._ARRAYS})
            state.update(_filled=self._filled, _position=self._position)
        return state

    @classmethod
    def from_state_dict(cls, state: dict) -> "RollingRule":
        rule = cls(window=state["window"], flat_run=state["flat_run"], flat_factor=state["flat_factor"],
                   min_flat_run=state["min_flat_run"], variance_quantile=state["variance_quantile"],
                   range_quantiles=tuple(state["range_quantiles"]), range_margin=state["range_margin"])
        rule.threshold = float(state["threshold"])
        rule.fitted = bool(state["fitted"])
        if rule.fitted:
            for name in cls._ARRAYS:
                setattr(rule, name, np.array(state[name], dtype=np.float64))
            rule._filled, rule._position = int(state["_filled"]), int(state["_position"])
        return rule


class PCAMonitor:
    """PCA process monitor: Hotelling's T² and the Q statistic (SPE), with contributions.

    Fitted on standardised healthy data (each sensor's mean and standard deviation; a
    constant sensor gets a scale of 1, in its own units, and falls in the residual space).
    The principal components kept are the fewest whose cumulative share of the variance
    reaches ``variance`` (at least one, at most the number of sensors less one, so that the
    residual space is never empty, and only components of non-zero variance). For a reading
    ``x``, ``z = (x - mean) / scale``, scores ``t = P' z`` and residual ``r = z - P t``:

    * ``T² = sum_k t_k² / lambda_k`` (the variation inside the model);
    * ``Q = |r|²`` (the squared prediction error, off the model);
    * contributions to Q: ``r_j²`` (they sum to Q); to T²: ``(D^½ z)_j²`` with
      ``D^½ = P Λ^-½ P'`` (the complete decomposition: non-negative, summing to T²).

    The device statistic is the combined index ``T² / T²_lim + Q / Q_lim``, with the limits
    the healthy ``limit_quantile`` of each over the fit data; the per-sensor statistic is
    each sensor's share ``c_T² / T²_lim + c_Q / Q_lim`` (they sum to the device statistic).
    A missing value (NaN) is imputed from the reading's other sensors by projection to the
    model plane (Nelson, Taylor & MacGregor 1996) and blamed for nothing (Q is over the
    observed sensors); rows with one are left out of the fit.

    Parameters
    ----------
    variance
        Cumulative share of the healthy variance the kept components explain (0.9: 90 %).
    limit_quantile
        Healthy quantile of T² and of Q that maps to 1 in the combined index.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> latent = rng.normal(size=(3000, 2))
    >>> healthy = latent @ rng.normal(size=(2, 6)) + 0.1 * rng.normal(size=(3000, 6))
    >>> monitor = PCAMonitor(variance=0.95).fit(healthy)
    >>> monitor.n_components
    2
    >>> reading = healthy[0].copy(); reading[4] += 2.0        # a bias on sensor 4
    >>> score = monitor.score(reading)
    >>> int(np.argmax(score.sensor)), bool(score.device > 1)    # beyond the healthy 99 % limits
    (4, True)
    >>> parts = monitor.decompose(reading[None])
    >>> bool(np.isclose(parts["q_contributions"].sum(), parts["q"][0]))
    True
    >>> again = PCAMonitor.from_state_dict(monitor.state_dict())
    >>> bool(np.array_equal(again.score(reading).sensor, score.sensor))
    True

    References
    ----------
    Jackson & Mudholkar (1979). Control procedures for residuals associated with principal
    component analysis. Technometrics 21(3), 341-349 (the Q statistic).
    MacGregor & Kourti (1995). Statistical process control of multivariate processes.
    Control Engineering Practice 3(3), 403-414 (T² and SPE monitoring, contribution plots).
    Yue & Qin (2001). Reconstruction-based fault identification using a combined index.
    Industrial & Engineering Chemistry Research 40(20), 4403-4414 (the combined index).
    Nelson, Taylor & MacGregor (1996). Missing data methods in PCA and PLS: score calculations
    with incomplete observations. Chemometrics and Intelligent Laboratory Systems 35, 45-65.
    Alcala & Qin (2009). Reconstruction-based contribution for process monitoring.
    Automatica 45(7), 1593-1600 (the complete decomposition of T²).
    """

    def __init__(self, variance: float = 0.9, limit_quantile: float = 0.99):
        if not 0.0 < variance <= 1.0:
            raise ValueError("variance is a share in (0, 1]")
        self.variance = float(variance)
        self.limit_quantile = float(limit_quantile)
        self.threshold = math.inf
        self.fitted = False

    def fit(self, healthy) -> "PCAMonitor":
        """Fit the model on a healthy ``(steps, sensors)`` stretch."""
        values = _as_2d(healthy)
        rows = np.all(np.isfinite(values), axis=1)
        values = values[rows]
        n, m = values.shape
        if n < 3 or m < 2:
            raise ValueError(f"PCA needs at least 3 complete healthy readings of 2 sensors, got {n} of {m}")
        self.mean = values.mean(axis=0)
        std = values.std(axis=0, ddof=1)
        self.constant = ~(std > 1e-12 * np.maximum(1.0, np.abs(self.mean)))
        self.scale = np.where(self.constant, 1.0, std)
        z = (values - self.mean) / self.scale
        eigenvalues, eigenvectors = np.linalg.eigh(z.T @ z / (n - 1))
        order = np.argsort(eigenvalues)[::-1]
        eigenvalues, eigenvectors = np.maximum(eigenvalues[order], 0.0), eigenvectors[:, order]
        # A deterministic sign: each loading's largest entry positive.
        signs = np.sign(eigenvectors[np.argmax(np.abs(eigenvectors), axis=0), np.arange(m)])
        eigenvectors = eigenvectors * np.where(signs == 0, 1.0, signs)
        total = eigenvalues.sum()
        usable = int(np.sum(eigenvalues > 1e-10 * max(total, 1e-300)))
        if total <= 0 or usable == 0:
            k = 0
        else:
            k = int(np.searchsorted(np.cumsum(eigenvalues) / total, self.variance - 1e-12) + 1)
            k = max(1, min(k, usable, m - 1))
        self.n_components = k
        self.eigenvalues = eigenvalues
        self.loadings = eigenvectors[:, :k].copy()
        self.lambdas = eigenvalues[:k].copy()
        self._d_half = (self.loadings / np.sqrt(self.lambdas)) @ self.loadings.T if k else np.zeros((m, m))
        self.fitted = True
        parts = self.decompose(values)
        self.t2_limit = max(float(np.quantile(parts["t2"], self.limit_quantile)), 1e-12) if k else 1.0
        self.q_limit = max(float(np.quantile(parts["q"], self.limit_quantile)), 1e-12)
        return self

    @property
    def n_sensors(self) -> int:
        return int(self.mean.size)

    def standardise(self, values) -> tuple[np.ndarray, np.ndarray]:
        """``z = (x - mean) / scale`` and the mask of missing values (NaN), which are imputed from the
        reading's other sensors by projection to the model plane: ``t`` the least-squares scores
        of the observed entries, the missing ones ``P_missing t`` (the mean where nothing is observed)."""
        z = (_as_2d(values) - self.mean) / self.scale
        missing = ~np.isfinite(z)
        z = np.where(missing, 0.0, z)
        if self.n_components:
            for row in np.flatnonzero(missing.any(axis=1)):
                seen = ~missing[row]
                if seen.any():
                    scores, *_ = np.linalg.lstsq(self.loadings[seen], z[row, seen], rcond=None)
                    z[row, ~seen] = self.loadings[~seen] @ scores
        return z, missing

    def decompose(self, values) -> dict:
        """T², Q and the per-sensor contributions of each reading of ``values`` ``(steps, sensors)``."""
        if not self.fitted:
            raise ValueError("fit the monitor on a healthy stretch first")
        z, missing = self.standardise(values)
        t = z @ self.loadings
        t2 = np.sum(t * t / self.lambdas, axis=1) if self.n_components else np.zeros(len(z))
        residual = np.where(missing, 0.0, z - t @ self.loadings.T)  # Q over the observed sensors
        t2_contributions = (z @ self._d_half) ** 2
        if missing.any():  # a missing sensor is blamed for nothing; T² shared among the others
            kept = np.where(missing, 0.0, t2_contributions)
            total = kept.sum(axis=1, keepdims=True)
            t2_contributions = np.where(total > 0, kept * (t2[:, None] / np.where(total > 0, total, 1.0)), 0.0)
        return {"t2": t2, "q": np.sum(residual * residual, axis=1), "scores": t,
                "t2_contributions": t2_contributions, "q_contributions": residual * residual}

    def score_batch(self, values) -> Score:
        parts = self.decompose(values)
        sensor = parts["t2_contributions"] / self.t2_limit + parts["q_contributions"] / self.q_limit
        return Score(sensor, parts["t2"] / self.t2_limit + parts["q"] / self.q_limit)

    def score(self, reading) -> Score:
        """Score one reading (stateless: the same as :meth:`score_batch` on a one-row array)."""
        out = self.score_batch(np.asarray(reading, dtype=np.float64)[None])
        return Score(out.sensor[0], float(out.device[0]))

    def reset(self) -> None:
        """No streaming state (each reading is scored on its own)."""

    _ARRAYS = ("mean", "scale", "constant", "eigenvalues", "loadings", "lambdas", "_d_half")

    def state_dict(self) -> dict:
        state = {"variance": self.variance, "limit_quantile": self.limit_quantile, "threshold": self.threshold,
                 "fitted": self.fitted}
        if self.fitted:
            state.update({name: np.array(getattr(self, name)) for name in self._ARRAYS})
            state.update(n_components=self.n_components, t2_limit=self.t2_limit, q_limit=self.q_limit)
        return state

    @classmethod
    def from_state_dict(cls, state: dict) -> "PCAMonitor":
        monitor = cls(variance=state["variance"], limit_quantile=state["limit_quantile"])
        monitor.threshold = float(state["threshold"])
        monitor.fitted = bool(state["fitted"])
        if monitor.fitted:
            for name in cls._ARRAYS:
                setattr(monitor, name, np.array(state[name]))
            monitor.n_components = int(state["n_components"])
            monitor.t2_limit, monitor.q_limit = float(state["t2_limit"]), float(state["q_limit"])
        return monitor


def calibrate_monitor(monitor, healthy_runs: Sequence, sample_period_s: float, false_alarms_per_hour: float,
                      **kwargs) -> TailCalibration:
    """Set ``monitor.threshold`` for a target false-alarm rate from healthy calibration runs.

    Each run (a ``(steps, sensors)`` array) is scored from a fresh streaming state
    (``monitor.reset()``); the device statistics, one array per run, and the hours they
    cover (readings x ``sample_period_s``) go to :func:`engine.calibration.calibrate_threshold`
    (``kwargs``: its ``level_quantile``, ``confidence``). Returns the fitted tail.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> monitor = PCAMonitor().fit(rng.normal(size=(2000, 4)))
    >>> tail = calibrate_monitor(monitor, [rng.normal(size=(3600, 4)) for _ in range(2)], 1.0, 0.5)
    >>> bool(monitor.threshold == tail.threshold > tail.level)
    True
    """
    statistics = []
    readings = 0
    for run in healthy_runs:
        monitor.reset()
        statistics.append(np.asarray(monitor.score_batch(run).device, dtype=np.float64))
        readings += len(run)
    monitor.reset()
    tail = calibrate_threshold(statistics, hours=readings * sample_period_s / 3600.0,
                               false_alarms_per_hour=false_alarms_per_hour, **kwargs)
    monitor.threshold = tail.threshold
    return tail
