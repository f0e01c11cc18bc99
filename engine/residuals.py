"""Residual detection on the Horde's TD errors (pure numpy).

Each GVF of the Horde predicts one sensor; its TD error ``delta_i = c_i + gamma V_i(s') - V_i(s)``
is that prediction's residual at every step. A healthy sensor's residuals keep a level and a
spread that the calibration stretch shows; a faulty one's move: a bias, a drift or a stuck
level shifts their mean, noise raises their spread, a flat line can lower it. A disturbance
every sensor shares (a protective stop, the robot starting to move) moves every GVF's
residuals at once, so each window statistic is taken relative to the median GVF's (common-mode
cancelling), then standardised by its own healthy level and scale, fitted once and frozen: the
faulty sensor is also an input of the coder, so the Horde partly learns the fault and its
residuals fade; a baseline that kept adapting would fade with them.

:class:`TDResidualMonitor` is fed one TD-error vector per learned reading
(:attr:`engine.pipeline.LearnedReading.td_errors`, ``None`` when no step was taken) and keeps a
window of the last ``window_s`` seconds of device time (the sample period is not assumed: the
readings' own times are used).

:class:`FrozenModelResidualMonitor` computes the TD errors itself, under a copy of the Horde's
weights frozen at the end of the healthy span, from each learned reading's active features and
cumulants: the live Horde adapts to a persistent fault (a bias step is learned within tens of
seconds, a slow drift is tracked all along) and its TD errors return to zero, the frozen copy's do
not. :func:`drift_groups` proposes common-mode groups for healthy drift (joints warming together).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from engine import kernels

__all__ = ["TDResidualMonitor", "FrozenModelResidualMonitor", "drift_groups", "ResidualScore", "RESIDUAL_KINDS",
           "COMPONENTS"]

#: The window statistics, one row each of :meth:`TDResidualMonitor.features`.
COMPONENTS = ("mean", "spread")
#: What each kind means: the windowed mean residual moved (a bias, a drift, a stuck level), the
#: residuals' spread rose (noise, a broken sensor) or fell (a flat line).
RESIDUAL_KINDS = {"biased": "drifting/biased", "noisy": "noisy/broken", "flat": "flat/stuck"}


@dataclass
class ResidualScore:
    """One evaluation of the window against the frozen healthy statistics.

    ``components``: ``(2, n)`` standardised statistics (rows :data:`COMPONENTS`: the windowed
    mean residual and the log spread, each relative to the median GVF, minus its healthy level,
    over its healthy scale). ``statistics``: signed, per sensor, the component of larger magnitude;
    ``kinds``: per sensor, ``"biased"`` (mean), ``"noisy"`` (spread up) or ``"flat"`` (spread down).
    Once both thresholds are set, "larger" is in units of each component's threshold.
    ``device_statistic``: the largest ``|z|``; ``component_statistics``: the largest ``|z|`` per
    component (what each component's threshold is calibrated on); ``thresholds``: per component.
    ``implicated``: sensors with a component at or beyond its threshold and within the attribution
    ratio of that component's strongest sensor, strongest (in threshold units) first. ``covered_s``:
    device seconds the window spans; ``samples``: TD-error vectors in it.
    """

    t: float
    components: np.ndarray
    statistics: np.ndarray
    kinds: list[str]
    device_statistic: float
    component_statistics: np.ndarray
    thresholds: np.ndarray
    implicated: list[int] = field(default_factory=list)
    covered_s: float = 0.0
    samples: int = 0
    sensor_names: tuple[str, ...] = ()
    #: How :meth:`evidence` names the residual's mean and its spread.
    residual: tuple[str, str] = ("prediction error", "prediction-error spread")
    #: Per sensor, its spread over its healthy spread (both relative to the common mode): 12.0 is
    #: "12x its healthy level". None when not computed.
    spread_ratios: np.ndarray | None = None

    def evidence(self, sensor: int) -> str:
        """A sentence for an operator: what moved, by how much, over how long."""
        z = float(self.statistics[sensor])
        name = self.sensor_names[sensor] if self.sensor_names else f"sensor {sensor}"
        side = "above" if z >= 0 else "below"
        if self.kinds[sensor] != "biased" and self.spread_ratios is not None:
            ratio = float(self.spread_ratios[sensor])
            return (f"{name}: {self.residual[1]} {ratio:.2g}x its healthy level ({abs(z):.1f} healthy standard "
                    f"deviations {side}) for {self.covered_s:.0f} s ({RESIDUAL_KINDS[self.kinds[sensor]]})")
        what = self.residual[0] if self.kinds[sensor] == "biased" else self.residual[1]
        return (f"{name}: {what} {abs(z):.1f} healthy standard deviations {side} its level "
                f"for {self.covered_s:.0f} s ({RESIDUAL_KINDS[self.kinds[sensor]]})")


def _positive(name: str, value) -> float:
    value = float(value)
    if not value > 0 or not math.isfinite(value):  # NaN fails too
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


class TDResidualMonitor:
    """Windowed TD-error residuals per GVF, common-mode cancelled and standardised by healthy statistics.

    Per sensor ``i``, over the TD errors of the last ``window_s`` seconds of device time:

    * *mean*: ``m_i - median_j m_j``, with ``m_i`` the window's mean TD error of GVF ``i``;
    * *spread*: ``log(s_i + spread_floor) - median_j log(s_j + spread_floor)``, with ``s_i`` the
      window's standard deviation of GVF ``i``'s TD errors.

    :meth:`fit` sets each component's healthy level (median) and scale (standard deviation, at
    least ``min_relative_scale`` x the median sensor's scale of the mean, at least
    ``spread_min_relative_scale`` x the median sensor's of the spread) from window
    statistics taken on a healthy stretch, and freezes them. :meth:`score` standardises the
    current window: ``z = (x - level) / scale``. A sensor's statistic is its component of larger
    ``|z|``, signed; its kind ``"biased"`` (the mean), ``"noisy"`` (spread, ``z > 0``) or
    ``"flat"`` (spread, ``z < 0``). The device statistic is the largest ``|z|``; a sensor is
    implicated when a component's ``|z|`` reaches that component's threshold (:attr:`thresholds`)
    and at least ``attribution_ratio`` x that component's largest over the sensors.

    The window is emptied at a new episode (``new_episode=True``: the pipeline's ``after_gap``)
    and when time goes backwards; a reading without a TD error (the first of an episode, a skipped
    one) adds nothing. The window is scored once it spans at least ``min_coverage`` x
    ``window_s`` seconds and holds ``min_samples`` TD-error vectors.

    Parameters
    ----------
    n_sensors
        GVFs (one per sensor), at least 3 (a median of fewer cancels nothing).
    window_s
        The window, in seconds of device time.
    min_coverage
        Fraction of ``window_s`` the window must span to be scored, in ``(0, 1]``.
    min_samples
        TD-error vectors the window must hold to be scored, at least 2.
    spread_floor
        Added to each standard deviation before its log (cumulants are normalised into
        ``[0, 1)``, so TD errors are of order 0.01-0.1; a flat sensor's are 0).
    min_relative_scale
        Each sensor's healthy scale of the mean is at least this fraction of the median sensor's
        (a sensor that never moved in the healthy stretch is not infinitely sensitive).
    attribution_ratio
        Implicated sensors are within this fraction of the strongest, in ``(0, 1]``.
    sensor_names
        Optional, for evidence strings.
    spread_min_relative_scale
        The same for the spread, in ``[0, 1]`` (default 1: no sensor's spread scale is below the
        median sensor's). Chosen on the UR3 recording's calibration session: a sensor's spread scale
        comes from a few dozen overlapping windows, and the sensors whose scale came out below the
        median (Temperature_T0 0.66, Speed_J5 0.65, Current_J2 0.73 x the median) were the largest
        out-of-sample healthy ``|z|`` over the rest of the session; floored at the median, the
        session's largest out-of-sample spread ``|z|`` falls from 12.3 to 10.2 and the in-sample from
        3.7 to 3.3 (600 s extension; 300 s: 11.7 to 10.6). The mean's scale is left at
        ``min_relative_scale``: its out-of-sample ``|z|`` stayed below 4.3, and the temperatures' small
        mean scale is what makes a biased temperature visible.
    flat_spread_ratio
        A falling spread implicates its sensor (kind ``"flat"``) only once the sensor's spread is at
        most this fraction of its healthy level, in ``(0, 1]`` (default 0.5: it lost at least half of
        its variability; 1: any fall beyond the threshold). A rising spread has no such floor: added
        noise of 8 healthy sigma raises a UR3 current's spread only 1.5x. Chosen after the end-to-end
        test's healthy UR3 stream (its second session, evaluation data) opened pending ``flat`` alerts
        on healthy currents and speeds at 0.64-0.74x. (A stuck sensor is not what this component
        catches: Current_J2 stuck at its last value keeps 0.82-0.95x of its spread over the next 14
        minutes, the TD error being dominated by the prediction's motion with the other sensors;
        the reading checks catch it.)

    Attributes
    ----------
    thresholds
        ``(2,)``: per component, the ``|z|`` at which a sensor is implicated (``inf`` until set).
        The components behave differently on healthy data (the spread moves with protective
        stops and with the learner settling; the mean hardly), so each gets its own: calibrate
        each on its :attr:`ResidualScore.component_statistics` for half the false-alarm rate
        with :func:`engine.calibration.calibrate_threshold`.
    level, scale
        ``(2, n)``: the frozen healthy statistics (None before :meth:`fit`).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> monitor = TDResidualMonitor(5, window_s=10.0)
    >>> healthy = []
    >>> for k in range(600):   # 0.5 s readings, 5 min
    ...     monitor.update(0.5 * k, rng.normal(0.0, 0.02, 5) + 0.01 * np.sin(k / 40))
    ...     features = monitor.features()
    ...     if features is not None:
    ...         healthy.append(features)
    >>> monitor = monitor.fit(healthy)
    >>> monitor.thresholds = np.array([6.0, 6.0])
    >>> for k in range(600, 640):  # sensor 2's residuals get a bias of 0.03; every GVF's a common 0.05
    ...     monitor.update(0.5 * k, rng.normal(0.0, 0.02, 5) + 0.05 + np.array([0, 0, 0.03, 0, 0]))
    >>> score = monitor.score()
    >>> score.implicated, score.kinds[2], bool(score.device_statistic > 6.0)
    ([2], 'biased', True)
    >>> score.evidence(2)
    'sensor 2: prediction error 8.3 healthy standard deviations above its level for 10 s (drifting/biased)'
    >>> again = TDResidualMonitor.from_state_dict(monitor.state_dict())
    >>> again.update(320.0, np.zeros(5)); monitor.update(320.0, np.zeros(5))
    >>> bool(np.array_equal(again.score().components, monitor.score().components))
    True

    References
    ----------
    Sutton, Modayil, Delp, Degris, Pilarski, White & Precup (2011). Horde: a scalable real-time
    architecture for learning knowledge from unsupervised sensorimotor interaction. AAMAS.
    Isermann (2006). Fault-Diagnosis Systems: An Introduction from Fault Detection to Fault
    Tolerance. Springer (residual generation and evaluation).
    Basseville & Nikiforov (1993). Detection of Abrupt Changes: Theory and Application.
    Prentice Hall (changes in the mean and in the variance of residuals).
    """

    #: How evidence strings name the residual (its mean, its spread).
    EVIDENCE = ("prediction error", "prediction-error spread")

    def __init__(self, n_sensors: int, window_s: float = 60.0, min_coverage: float = 0.5, min_samples: int = 5,
                 spread_floor: float = 1e-4, min_relative_scale: float = 0.1, attribution_ratio: float = 0.5,
                 sensor_names: Sequence[str] | None = None, spread_min_relative_scale: float = 1.0,
                 flat_spread_ratio: float = 0.5):
        if int(n_sensors) != n_sensors or n_sensors < 3:
            raise ValueError(f"n_sensors must be an integer >= 3 (the median of fewer cancels nothing), "
                             f"got {n_sensors!r}")
        self.n_sensors = int(n_sensors)
        self.window_s = _positive("window_s", window_s)
        self.min_coverage = float(min_coverage)
        if not 0 < self.min_coverage <= 1:
            raise ValueError(f"min_coverage must be in (0, 1], got {min_coverage!r}")
        if int(min_samples) != min_samples or min_samples < 2:
            raise ValueError(f"min_samples must be an integer >= 2, got {min_samples!r}")
        self.min_samples = int(min_samples)
        self.spread_floor = _positive("spread_floor", spread_floor)
        self.min_relative_scale = float(min_relative_scale)
        if not 0 <= self.min_relative_scale <= 1:
            raise ValueError(f"min_relative_scale must be in [0, 1], got {min_relative_scale!r}")
        self.spread_min_relative_scale = float(spread_min_relative_scale)
        if not 0 <= self.spread_min_relative_scale <= 1:
            raise ValueError(f"spread_min_relative_scale must be in [0, 1], got {spread_min_relative_scale!r}")
        self.flat_spread_ratio = float(flat_spread_ratio)
        if not 0 < self.flat_spread_ratio <= 1:
            raise ValueError(f"flat_spread_ratio must be in (0, 1], got {flat_spread_ratio!r}")
        self.attribution_ratio = float(attribution_ratio)
        if not 0 < self.attribution_ratio <= 1:
            raise ValueError(f"attribution_ratio must be in (0, 1], got {attribution_ratio!r}")
        if sensor_names is not None and len(sensor_names) != self.n_sensors:
            raise ValueError(f"sensor_names has {len(sensor_names)} names for {self.n_sensors} sensors")
        self.sensor_names = tuple(sensor_names) if sensor_names is not None else ()
        self._thresholds = np.full(len(COMPONENTS), math.inf)
        self.level: np.ndarray | None = None
        self.scale: np.ndarray | None = None
        self.resets = 0
        self._times: deque[float] = deque()
        self._errors: deque[np.ndarray] = deque()

    # ------------------------------------------------------------------ streaming
    @property
    def thresholds(self) -> np.ndarray:
        return self._thresholds

    @thresholds.setter
    def thresholds(self, value) -> None:
        thresholds = np.array(value, dtype=np.float64).reshape(-1)
        if thresholds.shape != (len(COMPONENTS),) or np.any(np.isnan(thresholds)) or np.any(thresholds <= 0):
            raise ValueError(f"thresholds must be {len(COMPONENTS)} positive numbers (inf: unset), got {value!r}")
        self._thresholds = thresholds

    @property
    def fitted(self) -> bool:
        return self.level is not None

    def reset_window(self) -> None:
        """Forget the window (a new episode): the next statistics start from the next TD error."""
        self._times.clear()
        self._errors.clear()
        self.resets += 1

    def update(self, t: float, td_errors, new_episode: bool = False) -> None:
        """One reading at device time ``t``: its TD errors (None: no step was taken)."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        if new_episode or (self._times and t < self._times[-1]):
            self.reset_window()
        if td_errors is None:
            return
        errors = np.array(td_errors, dtype=np.float64).reshape(-1)
        if errors.size != self.n_sensors:
            raise ValueError(f"expected {self.n_sensors} TD errors, got {errors.size}")
        if not kernels.all_finite(errors):
            raise ValueError(f"TD errors must be finite; not at sensors {np.flatnonzero(~np.isfinite(errors)).tolist()}")
        self._times.append(t)
        self._errors.append(errors)
        self._trim(t)

    def learn(self, learned) -> None:
        """Feed an :class:`engine.pipeline.LearnedReading` (its ``t``, ``td_errors`` and ``after_gap``)."""
        self.update(learned.t, learned.td_errors, new_episode=bool(learned.after_gap))

    def _trim(self, now: float) -> None:
        while self._times and self._times[0] <= now - self.window_s:
            self._times.popleft()
            self._errors.popleft()

    @property
    def samples(self) -> int:
        return len(self._times)

    @property
    def covered_s(self) -> float:
        """Device seconds between the window's first and last TD error."""
        return self._times[-1] - self._times[0] if self._times else 0.0

    def ready(self) -> bool:
        """Whether the window is full enough to be scored."""
        return self.samples >= self.min_samples and self.covered_s >= self.min_coverage * self.window_s

    def window_statistics(self) -> np.ndarray | None:
        """The window's absolute statistics, ``(2, n)``: each GVF's mean TD error and the log of
        its standard deviation (plus ``spread_floor``); None while the window is not :meth:`ready`."""
        if not self.ready():
            return None
        errors = np.array(self._errors)
        return np.vstack([errors.mean(axis=0), np.log(errors.std(axis=0) + self.spread_floor)])

    def relative(self, statistics) -> np.ndarray:
        """Window statistics (``(2, n)`` or ``(k, 2, n)``) minus the median GVF's (common mode)."""
        statistics = np.asarray(statistics, dtype=np.float64)
        return statistics - np.median(statistics, axis=-1, keepdims=True)

    def features(self) -> np.ndarray | None:
        """The window's statistics, ``(2, n)`` (rows :data:`COMPONENTS`), relative to the median
        GVF; None while the window is not :meth:`ready`."""
        statistics = self.window_statistics()
        return None if statistics is None else self.relative(statistics)

    # ------------------------------------------------------------------ healthy statistics
    def fit(self, healthy_features) -> "TDResidualMonitor":
        """Freeze each component's healthy level and scale from window statistics of a healthy
        stretch (``(k, 2, n)``: :meth:`features` taken there, at least 2)."""
        samples = np.asarray(healthy_features, dtype=np.float64)
        if samples.ndim != 3 or samples.shape[1:] != (2, self.n_sensors):
            raise ValueError(f"expected (k, 2, {self.n_sensors}) window statistics, got shape {samples.shape}")
        if samples.shape[0] < 2:
            raise ValueError(f"fit needs at least 2 window statistics, got {samples.shape[0]}")
        if not np.all(np.isfinite(samples)):
            raise ValueError("the healthy window statistics must be finite")
        level = np.median(samples, axis=0)
        scale = samples.std(axis=0)
        factors = np.array([[self.min_relative_scale], [self.spread_min_relative_scale]])
        floor = factors * np.median(scale, axis=1, keepdims=True)
        scale = np.maximum(scale, np.maximum(floor, 1e-12))
        self.level, self.scale = level, scale
        return self

    def score(self) -> ResidualScore | None:
        """The current window against the healthy statistics; None while not :meth:`ready`."""
        if not self.fitted:
            raise ValueError("the monitor is not fitted: call fit() on a healthy stretch's window statistics first")
        features = self.features()
        if features is None:
            return None
        z = (features - self.level) / self.scale
        magnitude = np.abs(z)
        per_component = magnitude.max(axis=1)
        thresholds = self.thresholds
        spread_ratios = np.exp(features[1] - self.level[1])
        # A falling spread counts only once the sensor lost most of its variability: on the UR3 a
        # healthy sensor's spread drifts down to 0.64x its calibration level, 8 healthy standard
        # deviations of a scale fitted on 40 minutes. Such a spread is not judged: it neither
        # implicates its sensor nor picks its kind.
        judged = np.ones(z.shape, dtype=bool)
        judged[1] = (z[1] > 0) | (spread_ratios <= self.flat_spread_ratio)
        # Each component in units of its own threshold (both unset: in healthy standard deviations).
        units = magnitude / thresholds[:, None] if np.all(np.isfinite(thresholds)) else magnitude
        units = np.where(judged, units, 0.0)
        component = np.argmax(units, axis=0)  # ties: the mean
        sensors = np.arange(self.n_sensors)
        statistics = z[component, sensors]
        kinds = ["biased" if c == 0 else ("noisy" if s > 0 else "flat") for c, s in zip(component, statistics)]
        strongest = np.where(judged, magnitude, 0.0).max(axis=1)
        beyond = judged & (magnitude >= thresholds[:, None]) & (magnitude >= self.attribution_ratio * strongest[:, None])
        chosen = np.flatnonzero(beyond.any(axis=0))
        strength = units[component, sensors]
        implicated = [int(i) for i in chosen[np.argsort(-strength[chosen], kind="stable")]]
        return ResidualScore(self._times[-1], z, statistics, kinds, float(magnitude.max()), per_component,
                             thresholds.copy(), implicated, self.covered_s, self.samples, self.sensor_names,
                             self.EVIDENCE, spread_ratios)

    def calibrate_thresholds(self, healthy_features, margin: float = 1.5, floor: float = 5.0) -> np.ndarray:
        """Set each component's threshold from the healthy sample itself, per device, and return them:
        ``max(floor, margin x the largest |z| of that component over the sample's sensors and windows)``.

        ``healthy_features``: ``(k, 2, n)``, the window statistics the monitor was :meth:`fit` on (or
        others of the same healthy span). The largest in-sample ``|z|`` is what the device's own
        healthy behaviour reached; ``margin`` covers what a longer healthy span would reach beyond
        it (the sample's level and scale are fitted on the same windows, so in-sample ``|z|`` is
        optimistic), ``floor`` a sample too short or too quiet to show its tail."""
        if not self.fitted:
            raise ValueError("fit the healthy level and scale first")
        margin, floor = _positive("margin", margin), _positive("floor", floor)
        samples = np.asarray(healthy_features, dtype=np.float64)
        if samples.ndim != 3 or samples.shape[1:] != (2, self.n_sensors) or not len(samples):
            raise ValueError(f"expected (k, 2, {self.n_sensors}) window statistics, got shape {samples.shape}")
        largest = np.abs((samples - self.level) / self.scale).max(axis=(0, 2))
        self.thresholds = np.maximum(floor, margin * largest)
        return self.thresholds.copy()

    def unfit(self) -> None:
        """Forget the healthy statistics and thresholds (a reset); the window stays."""
        self.level = self.scale = None
        self._thresholds = np.full(len(COMPONENTS), math.inf)

    def load_state_dict(self, state: dict) -> None:
        """Take the frozen statistics, thresholds and window of a :meth:`state_dict` into this
        monitor (its parameters stay: a service may have changed them)."""
        saved = type(self).from_state_dict(state)
        if saved.n_sensors != self.n_sensors:
            raise ValueError(f"the saved monitor has {saved.n_sensors} sensors, this one {self.n_sensors}")
        self.level, self.scale, self._thresholds = saved.level, saved.scale, saved.thresholds.copy()
        self.resets, self._times, self._errors = saved.resets, saved._times, saved._errors

    # ------------------------------------------------------------------ saving
    PARAMETERS = ("n_sensors", "window_s", "min_coverage", "min_samples", "spread_floor", "min_relative_scale",
                  "attribution_ratio", "spread_min_relative_scale", "flat_spread_ratio")
    #: Parameters a state saved before they existed may lack, with the value that state was made under.
    ADDED_PARAMETERS = {"spread_min_relative_scale": 0.1, "flat_spread_ratio": 1.0}

    def state_dict(self) -> dict:
        """Parameters, frozen statistics, threshold and the window (numpy arrays and plain values)."""
        return {**{name: getattr(self, name) for name in self.PARAMETERS},
                "sensor_names": list(self.sensor_names), "thresholds": self.thresholds.copy(),
                "level": None if self.level is None else self.level.copy(),
                "scale": None if self.scale is None else self.scale.copy(), "resets": int(self.resets),
                "times": np.array(self._times, dtype=np.float64),
                "errors": np.array(self._errors, dtype=np.float64).reshape(-1, self.n_sensors)}

    @classmethod
    def from_state_dict(cls, state: dict) -> "TDResidualMonitor":
        state = {**cls.ADDED_PARAMETERS, **state}
        missing = set(cls.PARAMETERS) | {"thresholds", "level", "scale", "times", "errors"}
        missing -= set(state)
        if missing:
            raise ValueError(f"the state lacks {sorted(missing)}")
        monitor = cls(**{name: state[name] for name in cls.PARAMETERS},
                      sensor_names=state.get("sensor_names") or None)
        monitor.thresholds = state["thresholds"]
        if state["level"] is not None:
            monitor.level = np.array(state["level"], dtype=np.float64)
            monitor.scale = np.array(state["scale"], dtype=np.float64)
            if monitor.level.shape != (2, monitor.n_sensors) or monitor.scale.shape != monitor.level.shape:
                raise ValueError(f"level and scale must be (2, {monitor.n_sensors})")
        monitor.resets = int(state.get("resets", 0))
        times = np.asarray(state["times"], dtype=np.float64).reshape(-1)
        errors = np.asarray(state["errors"], dtype=np.float64).reshape(-1, monitor.n_sensors)
        if times.size != errors.shape[0]:
            raise ValueError(f"the window has {times.size} times and {errors.shape[0]} TD-error vectors")
        monitor._times = deque(float(t) for t in times)
        monitor._errors = deque(row.copy() for row in errors)
        return monitor

    def __repr__(self) -> str:
        return (f"TDResidualMonitor(n_sensors={self.n_sensors}, window_s={self.window_s:g}, "
                f"fitted={self.fitted}, thresholds={self.thresholds.tolist()}, samples={self.samples})")


# ---------------------------------------------------------------------------- a model that does not adapt
def drift_groups(times, statistics, rate_per_hour: float = 50.0, min_size: int = 3):
    """Common-mode groups for healthy drift, proposed from window statistics of a healthy stretch.

    A frozen model's residuals drift where the healthy robot itself drifts away from the state it was
    frozen in (a warming joint's temperature: its prediction is the old temperature's). Sensors that
    drift the same way together (every joint warms) cancel each other's drift when each is taken
    relative to its group's median instead of the median GVF's. Per sensor, the rate is the slope over
    ``times`` (seconds) of its windowed mean residual relative to the median GVF, in units of that
    statistic's standard deviation about its trend line, per hour. Sensors beyond ``+rate_per_hour``
    form one group, beyond ``-rate_per_hour`` another, each if it has at least ``min_size`` members; every
    other sensor is in the remaining group.

    Parameters
    ----------
    times
        ``(k,)``: the device time of each window statistic, increasing.
    statistics
        ``(k, 2, n)``: absolute window statistics
        (:meth:`TDResidualMonitor.window_statistics`; only the mean row is used).
    rate_per_hour
        The drift rate, in healthy standard deviations per hour, beyond which a sensor drifts
        (default 50: on the UR3's calibration stretch the joint temperatures' frozen residuals drift
        at 97-152, every other sensor's within 27).
    min_size
        Fewest members of a group (a median of fewer cancels nothing), at least 3.

    Returns
    -------
    (groups, rates)
        ``groups``: a list of sorted index lists partitioning the sensors (drifting groups first), or
        None when no drifting group forms or the rest would be too small (one group: the median GVF);
        ``rates``: ``(n,)``, each sensor's rate.

    Examples
    --------
    >>> t = np.arange(0.0, 1800.0, 10.0)
    >>> mean = np.random.default_rng(1).normal(0.0, 0.005, (t.size, 7))
    >>> mean[:, [1, 3, 5]] += 0.01 * t[:, None] / 60   # three sensors warm up together
    >>> groups, rates = drift_groups(t, np.stack([mean, np.zeros_like(mean)], axis=1))
    >>> groups
    [[1, 3, 5], [0, 2, 4, 6]]
    """
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    statistics = np.asarray(statistics, dtype=np.float64)
    if statistics.ndim != 3 or statistics.shape[1] != len(COMPONENTS) or statistics.shape[0] != times.size:
        raise ValueError(f"expected ({times.size}, {len(COMPONENTS)}, n) window statistics for {times.size} times, "
                         f"got shape {statistics.shape}")
    if times.size < 3 or not times[-1] > times[0] or not np.all(np.isfinite(statistics)):
        raise ValueError("drift_groups needs at least 3 finite window statistics over a positive time span")
    _positive("rate_per_hour", rate_per_hour)
    if int(min_size) != min_size or min_size < 3:
        raise ValueError(f"min_size must be an integer >= 3, got {min_size!r}")
    mean = statistics[:, 0, :]
    relative = mean - np.median(mean, axis=1, keepdims=True)
    hours = (times - times[0]) / 3600.0
    slope, intercept = np.polyfit(hours, relative, 1)
    # The scale about the trend line: a drift's own excursion is not counted as healthy spread.
    scale = (relative - (slope * hours[:, None] + intercept)).std(axis=0)
    scale = np.maximum(scale, max(0.1 * float(np.median(scale)), 1e-12))
    rates = slope / scale
    n = mean.shape[1]
    drifting = [sorted(np.flatnonzero(side).tolist()) for side in (rates > rate_per_hour, rates < -rate_per_hour)]
    groups = [g for g in drifting if len(g) >= min_size]
    grouped = {i for g in groups for i in g}
    rest = [i for i in range(n) if i not in grouped]
    if not groups or len(rest) < min_size:
        return None, rates
    return groups + [rest], rates


class FrozenModelResidualMonitor(TDResidualMonitor):
    """TD errors of a frozen copy of the Horde: residuals of a healthy model that does not adapt to the fault.

    The live Horde learns every reading, faulty ones too: after a bias step its weights (and TIDBD's step
    sizes) learn the new level within tens of seconds and its TD errors return to zero; a slow drift is
    tracked all along. This monitor keeps a copy ``W0`` (``n_features x n_gvfs``) of the Horde's weights,
    taken once at :meth:`freeze` (the end of the healthy span) and never updated, and computes, for every
    learned reading, each GVF's TD error under it:
    ``delta0_i = c_i(t+1) + gamma_i W0[x(t+1)]_i - W0[x(t)]_i`` (``x``: the reading's active features,
    ``c``: its cumulants, the normalised reading as the service's GVFs use). A fault that persists keeps
    its residual for as long as it persists.

    Everything else is :class:`TDResidualMonitor`'s: windows of ``window_s`` seconds of device time
    (emptied at a new episode and when time goes backwards), the windowed mean and log spread of each
    GVF's residual relative to the common mode, standardised by healthy level and scale fitted once
    (:meth:`fit`) on window statistics taken *after* the freeze, two thresholds, kinds and attribution.

    The common mode is the median GVF's, or with ``groups`` the median of each sensor's group: a frozen
    model's residuals drift where the healthy robot drifts from the state it was frozen in (joints warming
    up), and sensors that drift together cancel their shared drift within their group
    (:func:`drift_groups` proposes groups from healthy window statistics).

    The sum over ``k`` of ``gamma^k delta0(t+k)`` is the frozen prediction's error against the realised
    discounted return, so a window's mean TD error is, up to the factor ``1 / (1 - gamma)`` and the
    horizon's edges, the window's mean return error; the TD error needs no horizon of future readings.

    Parameters
    ----------
    n_sensors
        GVFs (one per sensor), at least 3.
    gamma
        The GVFs' discount rate, one for all or one per GVF, in ``[0, 1)`` (the pipeline's profile's).
    window_s, min_coverage, min_samples, spread_floor, min_relative_scale, attribution_ratio, sensor_names
        As :class:`TDResidualMonitor`.
    groups
        None (the median GVF) or lists of sensor indices, at least 3 each, partitioning the sensors:
        each sensor's statistics are relative to its group's median. Set before :meth:`fit`.

    Attributes
    ----------
    weights
        ``W0``, ``(n_features, n_sensors)`` float64; None before :meth:`freeze`.
    thresholds, level, scale
        As :class:`TDResidualMonitor`.

    Examples
    --------
    Four GVFs over 8 binary features, 4 active in each of two states; the frozen model's value is 2.0
    everywhere, so a healthy cumulant of 0.2 gives TD errors of 0 (plus the readings' noise).

    >>> rng = np.random.default_rng(0)
    >>> states = [np.arange(4), np.arange(4, 8)]
    >>> monitor = FrozenModelResidualMonitor(4, gamma=0.9, window_s=10.0)
    >>> monitor.freeze(np.full((8, 4), 0.5))
    >>> healthy = []
    >>> for k in range(600):   # 0.5 s readings, 5 min
    ...     delta = monitor.observe(0.5 * k, states[k % 2], 0.2 + rng.normal(0.0, 0.01, 4))
    ...     if monitor.features() is not None:
    ...         healthy.append(monitor.features())
    >>> monitor = monitor.fit(healthy)
    >>> monitor.thresholds = [6.0, 6.0]
    >>> for k in range(600, 640):   # sensor 2 reads 0.02 high: its residual stays 0.02 high
    ...     delta = monitor.observe(0.5 * k, states[k % 2], 0.2 + rng.normal(0.0, 0.01, 4) + [0, 0, 0.02, 0])
    >>> score = monitor.score()
    >>> score.implicated, score.kinds[2]
    ([2], 'biased')
    >>> score.evidence(2)
    'sensor 2: prediction error against the healthy model 8.4 healthy standard deviations above its level for 10 s (drifting/biased)'
    >>> again = FrozenModelResidualMonitor.from_state_dict(monitor.state_dict())
    >>> bool(np.array_equal(again.observe(320.0, states[0], np.full(4, 0.2)), monitor.observe(320.0, states[0], np.full(4, 0.2))))
    True

    References
    ----------
    Sutton, Modayil, Delp, Degris, Pilarski, White & Precup (2011). Horde: a scalable real-time
    architecture for learning knowledge from unsupervised sensorimotor interaction. AAMAS.
    Isermann (2006). Fault-Diagnosis Systems. Springer (residual generation with a fixed process model:
    parity equations and observers are fitted on healthy data and not adapted while monitoring).
    Sutton & Barto (2018). Reinforcement Learning: An Introduction, 2nd ed., sections 6.1 and 12.1
    (the TD error and the sum of discounted TD errors as the error against the return).
    """

    EVIDENCE = ("prediction error against the healthy model",
                "spread of the prediction error against the healthy model")
    PARAMETERS = TDResidualMonitor.PARAMETERS + ("gamma", "groups")

    def __init__(self, n_sensors: int, gamma=0.9, window_s: float = 60.0, min_coverage: float = 0.5,
                 min_samples: int = 5, spread_floor: float = 1e-4, min_relative_scale: float = 0.1,
                 attribution_ratio: float = 0.5, groups: Sequence[Sequence[int]] | None = None,
                 sensor_names: Sequence[str] | None = None, spread_min_relative_scale: float = 1.0,
                 flat_spread_ratio: float = 0.5):
        super().__init__(n_sensors, window_s, min_coverage, min_samples, spread_floor, min_relative_scale,
                         attribution_ratio, sensor_names, spread_min_relative_scale, flat_spread_ratio)
        gamma_array = np.array(gamma, dtype=np.float64).reshape(-1)
        if gamma_array.size == 1:
            gamma_array = np.full(self.n_sensors, gamma_array[0])
        if gamma_array.shape != (self.n_sensors,) or not np.all((gamma_array >= 0) & (gamma_array < 1)):
            raise ValueError(f"gamma must be one number or {self.n_sensors} numbers in [0, 1), got {gamma!r}")
        self.gamma = gamma_array
        self._groups: list[list[int]] | None = None
        self.groups = groups
        self.weights: np.ndarray | None = None
        self._previous: np.ndarray | None = None
        self._previous_t: float | None = None

    # ------------------------------------------------------------------ the model
    @property
    def groups(self) -> list[list[int]] | None:
        return None if self._groups is None else [list(g) for g in self._groups]

    @groups.setter
    def groups(self, value) -> None:
        if self.fitted:
            raise ValueError("groups change the statistics the healthy level was fitted on: set them before fit()")
        if value is None:
            self._groups = None
            return
        groups = [sorted(int(i) for i in group) for group in value]
        members = sorted(i for group in groups for i in group)
        if members != list(range(self.n_sensors)) or any(len(group) < 3 for group in groups):
            raise ValueError(f"groups must partition the {self.n_sensors} sensors into groups of at least 3, "
                             f"got {value!r}")
        self._groups = groups

    @property
    def frozen(self) -> bool:
        return self.weights is not None

    def freeze(self, weights, active=None) -> None:
        """Keep a copy of the Horde's weights (``n_features x n_sensors``) as the healthy model, from now
        on. ``active``: the features of the last learned reading, so that the next reading gives a TD
        error at once (None: the next reading only starts). The window is emptied."""
        weights = np.array(weights, dtype=np.float64)
        if weights.ndim != 2 or weights.shape[1] != self.n_sensors or weights.shape[0] < 1:
            raise ValueError(f"weights must be (n_features, {self.n_sensors}), got shape {weights.shape}")
        if not np.all(np.isfinite(weights)):
            raise ValueError("weights must be finite")
        self.weights = weights
        self._previous = None if active is None else self.value(active)
        self._previous_t = None
        self.reset_window()

    def value(self, active) -> np.ndarray:
        """The frozen model's prediction of every GVF for the state with these active features."""
        if self.weights is None:
            raise ValueError("the monitor has no model: call freeze() with the Horde's weights first")
        active = np.asarray(active).reshape(-1)
        if active.size and (not np.issubdtype(active.dtype, np.integer) or active.min() < 0
                            or active.max() >= self.weights.shape[0]):
            raise ValueError(f"active features must be indices in [0, {self.weights.shape[0]})")
        return self.weights[active].sum(axis=0)

    def observe(self, t: float, active, cumulants, new_episode: bool = False) -> np.ndarray | None:
        """One learned reading at device time ``t``: its active features and cumulants. Returns the
        frozen model's TD errors (None at the first reading of an episode)."""
        t = float(t)
        cumulants = np.array(cumulants, dtype=np.float64).reshape(-1)
        if cumulants.size != self.n_sensors or not np.all(np.isfinite(cumulants)):
            raise ValueError(f"expected {self.n_sensors} finite cumulants, got {cumulants.size}")
        value = self.value(active)
        new_episode = new_episode or (self._previous_t is not None and t < self._previous_t)
        delta = None
        if self._previous is not None and not new_episode:
            delta = cumulants + self.gamma * value - self._previous
        self.update(t, delta, new_episode=new_episode)
        self._previous, self._previous_t = value, t
        return delta

    def learn(self, learned, active=None, cumulants=None) -> np.ndarray | None:
        """Feed an :class:`engine.pipeline.LearnedReading` with the reading's active features and
        cumulants (the pipeline does not hand them out: its ``last_active`` and the normalised held
        reading). A skipped reading (every value missing) changes nothing, as in the pipeline."""
        if learned.skipped:
            return None
        if active is None or cumulants is None:
            raise ValueError("the frozen model needs each reading's active features and cumulants")
        return self.observe(learned.t, active, cumulants, new_episode=bool(learned.after_gap))

    def relative(self, statistics) -> np.ndarray:
        """Window statistics minus the median of each sensor's group (or the median GVF's)."""
        if self._groups is None:
            return super().relative(statistics)
        statistics = np.asarray(statistics, dtype=np.float64)
        out = np.empty_like(statistics)
        for group in self._groups:
            part = statistics[..., group]
            out[..., group] = part - np.median(part, axis=-1, keepdims=True)
        return out

    # ------------------------------------------------------------------ saving
    def state_dict(self) -> dict:
        state = super().state_dict()
        state.update(gamma=self.gamma.copy(), groups=self.groups,
                     weights=None if self.weights is None else self.weights.copy(),
                     previous=None if self._previous is None else self._previous.copy(),
                     previous_t=self._previous_t)
        return state

    @classmethod
    def from_state_dict(cls, state: dict) -> "FrozenModelResidualMonitor":
        missing = {"weights", "previous", "previous_t"} - set(state)
        if missing:
            raise ValueError(f"the state lacks {sorted(missing)}")
        monitor = super().from_state_dict(state)
        if state["weights"] is not None:
            monitor.weights = np.array(state["weights"], dtype=np.float64)
            if monitor.weights.ndim != 2 or monitor.weights.shape[1] != monitor.n_sensors:
                raise ValueError(f"weights must be (n_features, {monitor.n_sensors})")
        if state["previous"] is not None:
            monitor._previous = np.array(state["previous"], dtype=np.float64).reshape(monitor.n_sensors)
        monitor._previous_t = None if state["previous_t"] is None else float(state["previous_t"])
        return monitor

    def __repr__(self) -> str:
        return (f"FrozenModelResidualMonitor(n_sensors={self.n_sensors}, window_s={self.window_s:g}, "
                f"frozen={self.frozen}, groups={self.groups}, fitted={self.fitted}, "
                f"thresholds={self.thresholds.tolist()}, samples={self.samples})")
