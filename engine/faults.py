"""Sensor-fault injection as a reusable stream transform.

Each fault acts on a set of sensors (indices, names, or a group name such as the MPL's
``"elbow"``) from a given step on, and can be used two ways that give identical
numbers, bit for bit (names and groups are the MPL's, :data:`engine.mpl.SENSOR_NAMES` and
:data:`engine.mpl.SENSOR_GROUPS`, unless ``sensor_names`` and ``groups`` say otherwise):

* on a whole ``steps x sensors`` array: ``fault.apply(values)`` returns a new array
  (the input is never changed);
* streaming, one reading at a time: ``fault(step, reading)`` returns a new reading.

The random faults draw their noise from a counter-based generator keyed by
``(seed, step, sensor index)``, so a value does not depend on how the stream is cut.

===============  ================================================  =================
fault            injected value from ``start`` on                   default (paper)
===============  ================================================  =================
:class:`Stuck`    ``N(mean, std)`` (a stuck sensor: near-constant)   ``N(1, 0.5)``
:class:`Broken`   ``N(mean, std)`` (a broken sensor: pure noise)     ``N(0, 10)``
:class:`Flatline` an exact constant (default: last healthy value)    last value
:class:`Drift`    reading + ``rate * (step - start + 1)``             ``rate=1e-3``
===============  ================================================  =================

The fault suite
---------------
Faults defined relative to each sensor's healthy behaviour, a :class:`SensorProfile`
estimated from a healthy stretch (typical level, robust range ``[low, high]`` and its
``span``, robust noise level, quantisation step, sample period), each with ONE
``magnitude`` in the profile's units, so that a benchmark can draw a detectability curve
(fraction detected against magnitude). All take ``(sensors, magnitude, profile, start=,
end=, seed=)``; ``end`` (optional) is the first healthy step again (a repaired fault).

==================  ==========================================================  ==========================
fault               injected value in ``[start, end)``                         ``magnitude`` unit
==================  ==========================================================  ==========================
:class:`StuckAtLast`  last healthy value (+ dither ``N(0, m x noise)`` on the grid)   x noise (0: exactly flat)
:class:`StuckAtLevel` ``clip(level + m x span, low, high)`` on the grid               x range, signed
:class:`BrokenNoise`  ``N(level, m x span)``                                          x range (std)
:class:`AddedNoise`   reading + ``N(0, m x noise)``                                   x noise (std)
:class:`BiasStep`     reading + ``m x noise`` (or ``m x span``, ``unit="range"``)      x noise (or x range)
:class:`SlowDrift`    reading + ``m x span x hours`` since start (device time)        x range per hour
:class:`GainChange`   ``level + (1 + m) x (reading - level)``                         relative gain change
:class:`Dropouts`     NaN (missing) in bursts of ``length``, rate ``m``                fraction missing
:class:`Spikes`       reading ``± m x span`` at rate ``rate``                          x range
==================  ==========================================================  ==========================

:class:`MotionRule` and :func:`draw_onsets` draw random onsets while the robot moves or
rests (a reading-level test on the mean absolute first difference).

References
----------
Günther, Ady, Kearney, Dawson, Pilarski (2020). Examining the Use of Temporal-Difference
Incremental Delta-Bar-Delta for Real-World Predictive Knowledge Architectures.
Frontiers in Robotics and AI 7:34 (stuck: N(1, 0.5); broken: N(0, 10)).

Examples
--------
>>> values = np.zeros((5, 3))
>>> fault = Flatline([1], start=2, value=7.0)
>>> fault.apply(values)[:, 1].tolist()
[0.0, 0.0, 7.0, 7.0, 7.0]
>>> stuck = Stuck([0, 2], start=1, seed=4)
>>> streamed = np.array([stuck(step, row) for step, row in enumerate(values)])
>>> bool(np.array_equal(streamed, stuck.apply(values)))
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable, Mapping, Sequence

import numpy as np

from engine.datasets import SensorStream
from engine.mpl import MPL_SENSORS, SENSOR_GROUPS, SENSOR_NAMES

__all__ = ["Fault", "Stuck", "Broken", "Flatline", "Drift", "FaultChain", "apply_faults", "resolve_sensors",
           "counter_normal", "counter_uniform", "estimate_quantisation", "SensorProfile", "ProfileFault",
           "StuckAtLast", "StuckAtLevel", "BrokenNoise", "AddedNoise", "BiasStep", "SlowDrift", "GainChange",
           "Dropouts", "Spikes", "FAULT_SUITE", "MotionRule", "draw_onsets"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """The SplitMix64 finaliser, elementwise on uint64 (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        z = np.asarray(x, dtype=np.uint64) + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def _uniform(bits: np.ndarray) -> np.ndarray:
    """Map uint64 to floats in (0, 1]."""
    return ((bits >> np.uint64(11)).astype(np.float64) + 1.0) * 2.0**-53


def counter_normal(seed: int, steps: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """Standard normal draws keyed by ``(seed, step, column)``; shape ``(len(steps), len(columns))``.

    A Box-Muller transform of SplitMix64 hashes: the draw for one cell does not depend
    on which other cells are drawn with it.

    Examples
    --------
    >>> a = counter_normal(0, np.arange(4), np.array([2, 5]))
    >>> b = counter_normal(0, np.array([3]), np.array([5]))
    >>> bool(a[3, 1] == b[0, 0]), a.shape
    (True, (4, 2))
    """
    steps = np.asarray(steps, dtype=np.uint64)[:, None]
    columns = np.asarray(columns, dtype=np.uint64)[None, :]
    keyed = _splitmix64(_splitmix64(_splitmix64(np.uint64(seed)) ^ steps) ^ columns)
    radius = np.sqrt(-2.0 * np.log(_uniform(_splitmix64(keyed ^ np.uint64(1)))))
    return radius * np.cos(2.0 * np.pi * _uniform(_splitmix64(keyed ^ np.uint64(2))))


def resolve_sensors(sensors, sensor_names: Sequence[str] | None = None,
                    groups: Mapping[str, Sequence[int]] = SENSOR_GROUPS) -> np.ndarray:
    """Sensor indices from indices, sensor names, or a group name of ``groups``.

    ``sensor_names`` None means the MPL's (:data:`engine.mpl.SENSOR_NAMES`); ``groups``
    defaults to the MPL's (:data:`engine.mpl.SENSOR_GROUPS`). A sensor's own name wins
    over a group of the same name.

    Examples
    --------
    >>> resolve_sensors("elbow").tolist()
    [12, 13, 14, 15]
    >>> resolve_sensors(["b", 0], sensor_names=["a", "b"]).tolist()
    [1, 0]
    >>> resolve_sensors("arm", sensor_names=["a", "b", "c"], groups={"arm": (0, 2)}).tolist()
    [0, 2]
    """
    names = list(sensor_names) if sensor_names is not None else list(SENSOR_NAMES)
    if isinstance(sensors, (str, int, np.integer)):
        if isinstance(sensors, str) and sensors not in names and sensors in groups:
            return np.array(groups[sensors], dtype=np.intp)
        sensors = [sensors]
    lookup = {name: i for i, name in enumerate(names)}
    indices = []
    for sensor in sensors:
        if isinstance(sensor, str):
            if sensor not in lookup:
                raise KeyError(f"unknown sensor {sensor!r}")
            indices.append(lookup[sensor])
        else:
            indices.append(int(sensor))
    return np.array(indices, dtype=np.intp)


class Fault:
    """Base class: replaces (or alters) the readings of ``sensors`` from step ``start`` on.

    Subclasses implement :meth:`_faulty`, which maps the step indices and the healthy
    readings of the faulty sensors ``(len(steps), k)`` to the faulty readings; both
    :meth:`apply` and :meth:`__call__` go through it.

    Parameters
    ----------
    sensors
        Indices, names, or a group name of ``groups`` (e.g. the MPL's ``"elbow"``).
    start
        First faulty step (0-based).
    sensor_names
        Names used to resolve ``sensors`` given by name (None: the MPL sensors').
    groups
        Named groups of sensor indices (default: the MPL's :data:`engine.mpl.SENSOR_GROUPS`).
    end
        First step after the fault (a repaired fault: healthy again from ``end`` on);
        ``None`` (default): faulty to the end of the stream.
    """

    def __init__(self, sensors, start: int = 0, sensor_names: Sequence[str] | None = None,
                 groups: Mapping[str, Sequence[int]] = SENSOR_GROUPS, end: int | None = None):
        self.sensors = resolve_sensors(sensors, sensor_names, groups)
        self.start = int(start)
        if self.start < 0:
            raise ValueError("start must be >= 0")
        self.end = None if end is None else int(end)
        if self.end is not None and self.end <= self.start:
            raise ValueError(f"end ({self.end}) must be after start ({self.start})")

    def active(self, step: int) -> bool:
        """Whether ``step`` is faulty (``start <= step < end``)."""
        return step >= self.start and (self.end is None or step < self.end)

    def _faulty(self, steps: np.ndarray, healthy: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _prepare(self, values: np.ndarray) -> None:
        """Hook run by :meth:`apply` before the faulty block is computed."""

    def apply(self, values: np.ndarray) -> np.ndarray:
        """A faulty copy of a whole ``(steps, sensors)`` array (the input is not changed)."""
        out = np.array(values, dtype=np.float64, copy=True)
        if out.ndim != 2:
            raise ValueError(f"expected a 2-D array (steps x sensors), got shape {out.shape}")
        self._prepare(out)
        stop = out.shape[0] if self.end is None else min(self.end, out.shape[0])
        if self.start < stop:
            steps = np.arange(self.start, stop)
            out[self.start : stop, self.sensors] = self._faulty(steps, out[self.start : stop, self.sensors])
        return out

    def __call__(self, step: int, reading: np.ndarray) -> np.ndarray:
        """The faulty version of the reading at ``step`` (a new array)."""
        out = np.array(reading, dtype=np.float64, copy=True)
        if self.active(step):
            out[self.sensors] = self._faulty(np.array([step]), out[None, self.sensors])[0]
        return out

    def __repr__(self) -> str:
        end = "" if self.end is None else f", end={self.end}"
        return f"{type(self).__name__}(sensors={self.sensors.tolist()}, start={self.start}{end})"


class _GaussianReplacement(Fault):
    """Readings replaced by seeded Gaussian noise ``N(mean, std)``.

    Parameters
    ----------
    sensors, start, sensor_names, groups
        See :class:`Fault`.
    mean, std
        Of the replacement noise: one for all faulty sensors or one per faulty sensor (in
        the order of ``sensors``); ``None``: the subclass's default, the paper's.
    seed
        Seeds the noise (keyed by step and sensor index, see :func:`counter_normal`).

    Examples
    --------
    Per-sensor means and standard deviations, streaming and on the array alike:

    >>> fault = Broken([0, 2], start=1, mean=[0.0, 100.0], std=[1.0, 0.0], seed=3)
    >>> out = fault.apply(np.zeros((4, 3)))
    >>> out[1:, 2].tolist(), float(abs(out[:, 1]).max())
    ([100.0, 100.0, 100.0], 0.0)
    >>> bool(np.array_equal(np.array([fault(k, row) for k, row in enumerate(np.zeros((4, 3)))]), out))
    True
    """

    default_mean = 0.0
    default_std = 1.0
    default_std_fraction = 1.0

    def __init__(self, sensors, start=0, mean=None, std=None, seed=0, sensor_names=None, groups=SENSOR_GROUPS):
        super().__init__(sensors, start, sensor_names, groups)
        self.mean = self._per_sensor("mean", self.default_mean if mean is None else mean)
        self.std = self._per_sensor("std", self.default_std if std is None else std)
        if np.any(self.std < 0):
            raise ValueError(f"std must be >= 0, got {std}")
        self.seed = int(seed)

    def _per_sensor(self, name, value):
        """A float for a scalar, else a float array with one entry per faulty sensor."""
        array = np.asarray(value, dtype=np.float64)
        if array.ndim == 0:
            return float(array)
        if array.shape != self.sensors.shape:
            raise ValueError(f"{name} needs one value or {self.sensors.size} (one per faulty sensor), "
                             f"got shape {array.shape}")
        return array.copy()

    @classmethod
    def relative_to_range(cls, sensors, start=0, level=0.5, std_fraction=None, seed=0, specs=MPL_SENSORS,
                          groups=SENSOR_GROUPS):
        """The fault with its mean and std relative to each faulty sensor's declared range.

        ``mean = low + level * (high - low)`` and ``std = std_fraction * (high - low)``,
        per sensor (``level`` and ``std_fraction``: one for all or one per faulty sensor).

        Parameters
        ----------
        sensors, start, seed, groups
            See :class:`Fault` and above.
        level
            Where in its range each sensor reads (0: ``low``, 1: ``high``).
        std_fraction
            Noise standard deviation as a fraction of the range (``None``: the class's
            ``default_std_fraction``).
        specs
            The sensors' :class:`~engine.mpl.SensorSpec` (``low``, ``high``, ``name``),
            all of them, in stream order (default: the MPL's, :data:`engine.mpl.MPL_SENSORS`).

        Examples
        --------
        >>> fault = Broken.relative_to_range("elbow", start=0)   # N(centre, 3 x range)
        >>> np.round(fault.mean[:2], 6).tolist(), np.round(fault.std[:2], 6).tolist()
        ([1.2, 0.0], [7.2, 6.0])
        >>> Stuck.relative_to_range([12], level=0.25).mean.tolist()  # elbow_position in [0, 2.4]
        [0.6]
        """
        indices = resolve_sensors(sensors, [spec.name for spec in specs], groups)
        low = np.array([specs[i].low for i in indices], dtype=np.float64)
        span = np.array([specs[i].high for i in indices], dtype=np.float64) - low
        fraction = cls.default_std_fraction if std_fraction is None else std_fraction
        return cls(indices, start, mean=low + np.asarray(level, dtype=np.float64) * span,
                   std=np.asarray(fraction, dtype=np.float64) * span, seed=seed,
                   sensor_names=[spec.name for spec in specs], groups=groups)

    def _faulty(self, steps, healthy):
        return self.mean + self.std * counter_normal(self.seed, steps, self.sensors)


class Stuck(_GaussianReplacement):
    """A stuck sensor: readings replaced by low-variance noise ``N(mean, std)``, default ``N(1, 0.5)``.

    Parameters as :class:`_GaussianReplacement`; the defaults are the paper's, mean 1 and std 0.5.

    Examples
    --------
    >>> out = Stuck([0], start=10, seed=1).apply(np.zeros((20010, 2)))
    >>> round(float(out[10:, 0].mean()), 1), round(float(out[10:, 0].std()), 1), float(abs(out[:, 1]).max())
    (1.0, 0.5, 0.0)
    """

    default_mean = 1.0
    default_std = 0.5
    #: :meth:`relative_to_range`'s default: near-constant, 0.5 % of the range.
    default_std_fraction = 0.005


class Broken(_GaussianReplacement):
    """A broken sensor: readings replaced by high-variance noise, default ``N(0, 10)``.

    Parameters as :class:`_GaussianReplacement`; the defaults are the paper's, mean 0 and std 10.

    Examples
    --------
    >>> out = Broken("elbow", seed=2).apply(np.zeros((20000, 108)))
    >>> round(float(out[:, 12].std()))
    10
    """

    default_mean = 0.0
    default_std = 10.0
    #: :meth:`relative_to_range`'s default (with ``level=0.5``: the centre of the range): the
    #: paper's N(0, 10) on sensors of range about 3, noise far beyond the range.
    default_std_fraction = 3.0


class Flatline(Fault):
    """A flat-lined sensor: an exact constant from ``start`` on.

    Parameters
    ----------
    sensors, start, sensor_names, groups
        See :class:`Fault`.
    value
        The constant (one for all, or one per sensor). ``None`` (default): each sensor's
        last healthy reading, i.e. the reading at ``start - 1`` (at ``start == 0``, the
        first reading). Streaming, the fault remembers the last reading it saw before
        ``start`` (or the first faulty one if it saw none); :meth:`reset` forgets it.

    Examples
    --------
    >>> values = np.arange(8.0).reshape(4, 2)
    >>> Flatline([0], start=2).apply(values)[:, 0].tolist()
    [0.0, 2.0, 2.0, 2.0]
    """

    def __init__(self, sensors, start=0, value=None, sensor_names=None, groups=SENSOR_GROUPS):
        super().__init__(sensors, start, sensor_names, groups)
        self.value = None if value is None else np.broadcast_to(np.asarray(value, dtype=np.float64), self.sensors.shape)
        self._held = self.value

    def reset(self) -> None:
        """Forget the remembered last healthy reading (streaming use)."""
        self._held = self.value

    def _prepare(self, values):
        if self.value is None:
            self._held = values[max(self.start - 1, 0), self.sensors].copy()

    def __call__(self, step, reading):
        if self.value is None and (step < self.start or self._held is None):
            self._held = np.asarray(reading, dtype=np.float64)[self.sensors].copy()
        return super().__call__(step, reading)

    def _faulty(self, steps, healthy):
        return np.broadcast_to(self._held, healthy.shape).copy()


class Drift(Fault):
    """A drifting sensor: the reading plus a ramp ``rate * (step - start + 1)``.

    Parameters
    ----------
    sensors, start, sensor_names, groups
        See :class:`Fault`.
    rate
        Added per step, in the sensor's units (one for all, or one per sensor).

    Examples
    --------
    >>> Drift([0], start=1, rate=0.5).apply(np.zeros((4, 1)))[:, 0].tolist()
    [0.0, 0.5, 1.0, 1.5]
    """

    def __init__(self, sensors, start=0, rate=1e-3, sensor_names=None, groups=SENSOR_GROUPS):
        super().__init__(sensors, start, sensor_names, groups)
        self.rate = np.broadcast_to(np.asarray(rate, dtype=np.float64), self.sensors.shape)

    def _faulty(self, steps, healthy):
        return healthy + self.rate * (steps - self.start + 1.0)[:, None]


class FaultChain:
    """Several faults applied one after the other (later faults see earlier ones' output).

    Examples
    --------
    >>> chain = FaultChain([Flatline([0], value=2.0), Drift([0], start=1, rate=1.0)])
    >>> chain.apply(np.zeros((3, 1)))[:, 0].tolist()
    [2.0, 3.0, 4.0]
    >>> [float(chain(step, np.zeros(1))[0]) for step in range(3)]
    [2.0, 3.0, 4.0]
    """

    def __init__(self, faults: Iterable[Fault]):
        self.faults = list(faults)

    def __repr__(self) -> str:
        return f"FaultChain({self.faults!r})"

    def apply(self, values: np.ndarray) -> np.ndarray:
        out = np.array(values, dtype=np.float64, copy=True)
        for fault in self.faults:
            out = fault.apply(out)
        return out

    def __call__(self, step: int, reading: np.ndarray) -> np.ndarray:
        out = np.array(reading, dtype=np.float64, copy=True)
        for fault in self.faults:
            out = fault(step, out)
        return out


def apply_faults(data, faults: Iterable[Fault]):
    """Apply several faults to an array or a :class:`~engine.datasets.SensorStream` (a new one).

    Examples
    --------
    >>> apply_faults(np.zeros((2, 2)), [Flatline([1], value=3.0)]).tolist()
    [[0.0, 3.0], [0.0, 3.0]]
    """
    chain = FaultChain(faults)
    if isinstance(data, SensorStream):
        return data.with_values(chain.apply(data.values))
    return chain.apply(data)


# ------------------------------------------------------------------ the fault suite (issue 12)
def counter_uniform(seed: int, steps: np.ndarray, columns: np.ndarray, stream: int = 0) -> np.ndarray:
    """Uniform draws in (0, 1] keyed by ``(seed, step, column)``; shape ``(len(steps), len(columns))``.

    As :func:`counter_normal` (the draw for one cell does not depend on the others drawn with
    it), from other hash streams: ``stream`` picks one of several independent ones.

    Examples
    --------
    >>> a = counter_uniform(0, np.arange(4), np.array([2, 5]))
    >>> bool(a[3, 1] == counter_uniform(0, np.array([3]), np.array([5]))[0, 0]), bool(0 < a.min() <= a.max() <= 1)
    (True, True)
    >>> bool(np.array_equal(a, counter_uniform(0, np.arange(4), np.array([2, 5]), stream=1)))
    False
    """
    steps = np.asarray(steps, dtype=np.uint64)[:, None]
    columns = np.asarray(columns, dtype=np.uint64)[None, :]
    keyed = _splitmix64(_splitmix64(_splitmix64(np.uint64(seed)) ^ steps) ^ columns)
    return _uniform(_splitmix64(keyed ^ np.uint64(3 + 2 * int(stream))))


def _finite_diffs(values: np.ndarray, times=None, max_gap_s: float | None = None) -> np.ndarray:
    """First differences ``(steps - 1, sensors)``, NaN where either reading is missing or a time gap
    (:func:`engine.datasets.find_gaps`) separates them."""
    diffs = np.diff(values, axis=0)
    if times is not None and len(values) > 1:
        from engine.datasets import find_gaps

        for gap in find_gaps(times, max_gap_s):
            diffs[gap.index - 1] = np.nan
    return diffs


def estimate_quantisation(values, relative_tolerance: float = 1e-9, grid_tolerance: float = 0.01,
                          grid_fraction: float = 0.99) -> float:
    """The quantisation step of one sensor's readings, 0.0 if they look continuous.

    The candidate is the smallest non-zero absolute first difference larger than
    ``relative_tolerance`` x the readings' scale (so that float noise, e.g. the UR3 speeds'
    ``1e-45`` denormals at rest, is not a step). It is the step if at least ``grid_fraction``
    of those differences are within ``grid_tolerance`` steps of a whole number of steps (a
    gcd-like test: a grid, not just a smallest change); else the sensor is continuous.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> estimate_quantisation(np.round(rng.normal(30, 0.3, 2000) / 0.0625) * 0.0625)
    0.0625
    >>> estimate_quantisation(rng.normal(0, 1, 2000)), estimate_quantisation(np.ones(10))
    (0.0, 0.0)
    """
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size < 2:
        return 0.0
    scale = max(float(np.max(np.abs(x))), float(np.ptp(x)), np.finfo(float).tiny)
    d = np.abs(np.diff(x))
    d = d[d > relative_tolerance * scale]
    if d.size == 0:
        return 0.0
    step = float(d.min())
    ratio = d / step
    on_grid = np.abs(ratio - np.round(ratio)) <= grid_tolerance
    return step if on_grid.mean() >= grid_fraction else 0.0


@dataclass(frozen=True)
class SensorProfile:
    """Each sensor's healthy behaviour, the units in which the fault suite's magnitudes are given.

    Estimated from a healthy stretch by :meth:`estimate`; every field is per sensor
    (``(n_sensors,)`` arrays) but ``sample_period_s`` and ``sensor_names``.

    Attributes
    ----------
    level
        Typical level: the median reading.
    low, high
        Healthy range: robust percentiles of the readings (default the 1st and 99th).
    span
        ``high - low``, floored (a sensor constant in the healthy stretch gets a span of
        its quantisation step, else ``1e-9`` x max(1, |level|)), so that faults in units of
        the range are never empty.
    noise
        Robust noise level: the MAD of the first differences x 1.4826 / sqrt(2) (the standard
        deviation of white noise on a slowly varying signal), floored at ``step / sqrt(12)``
        (a quantised sensor that rarely changes: the quantisation noise). On a robot that
        moves between slow samples (the UR3 at 1 Hz) it includes the motion's own
        step-to-step change: an upper bound for the sensor noise.
    step
        Quantisation step (:func:`estimate_quantisation`), 0.0: continuous.
    sample_period_s
        Seconds between readings (the median time step, or given): device time for the
        faults given per hour (:class:`SlowDrift`).
    sensor_names
        Optional names (faults given sensors by name resolve them here).

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> values = np.round(rng.normal(20.0, 0.5, (5000, 2)) / [0.1, 1e-9]) * [0.1, 1e-9]
    >>> profile = SensorProfile.estimate(values, sample_period_s=1.0, sensor_names=["t", "c"])
    >>> np.round(profile.noise, 1).tolist(), np.round(profile.step, 9).tolist()
    ([0.5, 0.5], [0.1, 0.0])
    >>> bool(np.all(np.abs(profile.low - 18.84) < 0.1)), bool(np.all(np.abs(profile.high - 21.16) < 0.1))
    (True, True)

    Or given directly (the span is ``high - low``):

    >>> SensorProfile.manual(level=[1.0], low=[0.0], high=[2.0], noise=[0.1]).span.tolist()
    [2.0]
    """

    level: np.ndarray
    low: np.ndarray
    high: np.ndarray
    span: np.ndarray
    noise: np.ndarray
    step: np.ndarray
    sample_period_s: float
    sensor_names: tuple[str, ...] | None = None

    @property
    def n_sensors(self) -> int:
        return int(self.level.size)

    @classmethod
    def estimate(cls, data, times=None, sample_period_s: float | None = None,
                 sensor_names: Sequence[str] | None = None, percentiles: tuple[float, float] = (1.0, 99.0),
                 max_gap_s: float | None = None) -> "SensorProfile":
        """The profile of a healthy ``(steps, sensors)`` array or :class:`~engine.datasets.SensorStream`.

        Missing values (NaN) are left out; no difference is taken across a time gap
        (``times`` given or the stream's, :func:`engine.datasets.find_gaps` with
        ``max_gap_s``). ``sample_period_s``: default the median time step (1.0 without times).
        """
        if isinstance(data, SensorStream):
            times = data.times if times is None else times
            sensor_names = data.sensor_names if sensor_names is None else sensor_names
            data = data.values
        values = np.asarray(data, dtype=np.float64)
        if values.ndim != 2 or values.shape[0] < 3:
            raise ValueError(f"expected a (steps >= 3, sensors) array, got shape {values.shape}")
        if sample_period_s is None:
            sample_period_s = float(np.median(np.diff(times))) if times is not None else 1.0
        n = values.shape[1]
        if np.any(np.all(np.isnan(values), axis=0)):
            raise ValueError("a sensor has no value in the healthy stretch")
        level = np.nanmedian(values, axis=0)
        low, high = np.nanpercentile(values, percentiles, axis=0)
        step = np.array([estimate_quantisation(values[:, j]) for j in range(n)])
        diffs = _finite_diffs(values, times, max_gap_s)
        noise = np.zeros(n)
        for j in range(n):
            d = diffs[:, j][np.isfinite(diffs[:, j])]
            if d.size:
                noise[j] = 1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0)
        noise = np.maximum(noise, step / math.sqrt(12.0))
        floor = np.where(step > 0, step, 1e-9 * np.maximum(1.0, np.abs(level)))
        span = np.maximum(high - low, floor)
        return cls(level=level, low=low, high=high, span=span, noise=noise, step=step,
                   sample_period_s=float(sample_period_s),
                   sensor_names=None if sensor_names is None else tuple(sensor_names))

    @classmethod
    def manual(cls, level, low, high, noise, step=0.0, sample_period_s: float = 1.0,
               sensor_names: Sequence[str] | None = None) -> "SensorProfile":
        """A profile given directly (``step`` and scalars broadcast to every sensor)."""
        level = np.asarray(level, dtype=np.float64).ravel()
        low, high, noise, step = (np.broadcast_to(np.asarray(v, dtype=np.float64), level.shape).copy()
                                  for v in (low, high, noise, step))
        floor = np.where(step > 0, step, 1e-9 * np.maximum(1.0, np.abs(level)))
        return cls(level=level, low=low, high=high, span=np.maximum(high - low, floor), noise=noise, step=step,
                   sample_period_s=float(sample_period_s),
                   sensor_names=None if sensor_names is None else tuple(sensor_names))

    def take(self, field: str, sensors: np.ndarray) -> np.ndarray:
        """One field's values for the given sensor indices."""
        return np.asarray(getattr(self, field), dtype=np.float64)[sensors]

    def state_dict(self) -> dict:
        return {"level": self.level.tolist(), "low": self.low.tolist(), "high": self.high.tolist(),
                "span": self.span.tolist(), "noise": self.noise.tolist(), "step": self.step.tolist(),
                "sample_period_s": self.sample_period_s,
                "sensor_names": None if self.sensor_names is None else list(self.sensor_names)}

    @classmethod
    def from_state_dict(cls, state: dict) -> "SensorProfile":
        arrays = {k: np.asarray(state[k], dtype=np.float64) for k in ("level", "low", "high", "span", "noise", "step")}
        names = state.get("sensor_names")
        return cls(**arrays, sample_period_s=float(state["sample_period_s"]),
                   sensor_names=None if names is None else tuple(names))


class ProfileFault(Fault):
    """Base class of the fault suite: one ``magnitude``, in units of each sensor's :class:`SensorProfile`.

    Parameters
    ----------
    sensors
        Indices, or names of ``profile.sensor_names`` (a group of ``groups``).
    magnitude
        The fault's size; its unit is each class's (see the module's table).
    profile
        The healthy profile of the stream's sensors (all of them, in stream order).
    start, end
        First faulty step and first step after the fault (``None``: to the end).
    seed
        Seeds the random faults (keyed by step and sensor index: cut-independent).
    groups
        Named groups of sensor indices (default none: the profile's sensors are not the MPL's).
    """

    unit = ""

    def __init__(self, sensors, magnitude: float, profile: SensorProfile, start: int = 0, end: int | None = None,
                 seed: int = 0, groups: Mapping[str, Sequence[int]] | None = None):
        names = profile.sensor_names
        if names is None:
            names = [str(i) for i in range(profile.n_sensors)]
        super().__init__(sensors, start, names, {} if groups is None else groups, end)
        if np.any(self.sensors >= profile.n_sensors) or np.any(self.sensors < 0):
            raise IndexError(f"sensors {self.sensors.tolist()} outside the profile's {profile.n_sensors}")
        self.magnitude = float(magnitude)
        self.profile = profile
        self.seed = int(seed)

    def _p(self, field: str) -> np.ndarray:
        return self.profile.take(field, self.sensors)

    def _normal(self, steps: np.ndarray) -> np.ndarray:
        return counter_normal(self.seed, steps, self.sensors)

    def __repr__(self) -> str:
        end = "" if self.end is None else f", end={self.end}"
        return (f"{type(self).__name__}(sensors={self.sensors.tolist()}, magnitude={self.magnitude:g}, "
                f"start={self.start}{end})")


def _snap(values: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Values rounded to each sensor's quantisation grid (where it has one)."""
    safe = np.where(step > 0, step, 1.0)
    return np.where(step > 0, np.round(values / safe) * safe, values)


class _Held(ProfileFault):
    """Shared by the stuck faults: a held value per sensor (plus dither), set by :meth:`_hold`."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._held = None
        self._last = None

    def reset(self) -> None:
        """Forget what streaming remembered (the last healthy reading)."""
        self._held = None
        self._last = None

    def _hold(self, last: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _prepare(self, values):
        last = np.full(self.sensors.size, np.nan)
        block = values[: self.start, self.sensors]
        for column in range(self.sensors.size):
            finite = np.flatnonzero(np.isfinite(block[:, column]))
            if finite.size:
                last[column] = block[finite[-1], column]
        self._held = self._hold(last)

    def __call__(self, step, reading):
        if step < self.start:
            seen = np.asarray(reading, dtype=np.float64)[self.sensors]
            last = self._last if self._last is not None else np.full(self.sensors.size, np.nan)
            self._last = np.where(np.isfinite(seen), seen, last)
            self._held = None
        elif self._held is None:
            self._held = self._hold(np.full(self.sensors.size, np.nan) if self._last is None else self._last)
        return super().__call__(step, reading)

    def _dither(self, steps: np.ndarray, std: np.ndarray) -> np.ndarray:
        return _snap(std * self._normal(steps), self._p("step"))


class StuckAtLast(_Held):
    """Stuck at the last healthy value: flat, or with quantisation-level noise.

    ``magnitude``: the standard deviation of the noise around the held value, in units of
    the sensor's healthy noise level, rounded to its quantisation grid (0, the default: an
    exact constant; 1: as noisy as healthy, but no longer moving). The held value is the
    last finite reading before ``start`` (none: the profile's level); streaming, the fault
    remembers it (:meth:`reset` forgets).

    Examples
    --------
    >>> profile = SensorProfile.estimate(np.arange(20.0).reshape(10, 2))
    >>> StuckAtLast([1], 0.0, profile, start=4).apply(np.arange(20.0).reshape(10, 2))[3:6, 1].tolist()
    [7.0, 7.0, 7.0]
    """

    unit = "x noise (dither std)"

    def __init__(self, sensors, magnitude: float = 0.0, profile: SensorProfile | None = None, **kwargs):
        if profile is None:
            raise TypeError("StuckAtLast needs a profile")
        super().__init__(sensors, magnitude, profile, **kwargs)

    def _hold(self, last):
        return np.where(np.isfinite(last), last, self._p("level"))

    def _faulty(self, steps, healthy):
        held = np.broadcast_to(self._held, healthy.shape)
        if self.magnitude == 0:
            return held.copy()
        return held + self._dither(steps, self.magnitude * self._p("noise"))


class StuckAtLevel(_Held):
    """Stuck at another in-range level: ``level + magnitude x span``, clipped into ``[low, high]``.

    ``magnitude``: the distance of the stuck value from the sensor's typical (median) level,
    in units of its healthy range (signed; ``[-1, 1]`` covers the range), snapped to its
    quantisation grid. ``dither``: optional noise around it, in units of the noise level
    (as :class:`StuckAtLast`'s magnitude; default 0: exactly constant).

    Examples
    --------
    >>> profile = SensorProfile.manual(level=[5.0], low=[0.0], high=[10.0], noise=[0.1], step=0.5)
    >>> StuckAtLevel([0], 0.22, profile, start=1).apply(np.zeros((3, 1)))[:, 0].tolist()   # 7.2 on the grid
    [0.0, 7.0, 7.0]
    >>> StuckAtLevel([0], 0.9, profile).apply(np.zeros((1, 1)))[:, 0].tolist()   # clipped into the range
    [10.0]
    """

    unit = "x range (offset of the level from the median)"

    def __init__(self, sensors, magnitude: float, profile: SensorProfile, dither: float = 0.0, **kwargs):
        super().__init__(sensors, magnitude, profile, **kwargs)
        self.dither = float(dither)

    def _hold(self, last):
        value = np.clip(self._p("level") + self.magnitude * self._p("span"), self._p("low"), self._p("high"))
        return _snap(value, self._p("step"))

    def _prepare(self, values):
        self._held = self._hold(None)

    def __call__(self, step, reading):
        if self._held is None:
            self._held = self._hold(None)
        return Fault.__call__(self, step, reading)

    def _faulty(self, steps, healthy):
        held = np.broadcast_to(self._held, healthy.shape)
        if self.dither == 0:
            return held.copy()
        return held + self._dither(steps, self.dither * self._p("noise"))


class BrokenNoise(ProfileFault):
    """A broken sensor: readings replaced by ``N(level, magnitude x span)`` (heavy noise).

    ``magnitude``: the noise's standard deviation in units of the healthy range (the paper's
    N(0, 10) on the MPL's ranges of about 3 is a magnitude of about 3).

    Examples
    --------
    >>> profile = SensorProfile.estimate(np.linspace(0, 1, 101)[:, None])
    >>> out = BrokenNoise([0], 2.0, profile, seed=1).apply(np.zeros((20000, 1)))
    >>> round(float(out.std() / profile.span[0]), 1)
    2.0
    """

    unit = "x range (noise std)"

    def _faulty(self, steps, healthy):
        return self._p("level") + self.magnitude * self._p("span") * self._normal(steps)


class AddedNoise(ProfileFault):
    """Noise added to the healthy reading: ``reading + N(0, magnitude x noise)``.

    ``magnitude``: the added noise's standard deviation in units of the healthy noise level
    (the reading's own noise then grows from ``noise`` to ``sqrt(1 + magnitude**2) x noise``).

    Examples
    --------
    >>> profile = SensorProfile.estimate(np.random.default_rng(0).normal(0, 0.5, (4000, 1)))
    >>> out = AddedNoise([0], 3.0, profile, seed=2).apply(np.zeros((4000, 1)))
    >>> round(float(out.std() / profile.noise[0]), 1)
    3.0
    """

    unit = "x noise (added std)"

    def _faulty(self, steps, healthy):
        return healthy + self.magnitude * self._p("noise") * self._normal(steps)


class BiasStep(ProfileFault):
    """A bias: ``reading + magnitude x noise`` (``unit="noise"``, default) or ``x span`` (``unit="range"``).

    Examples
    --------
    >>> profile = SensorProfile.estimate(np.random.default_rng(0).normal(0, 0.5, (4000, 1)))
    >>> out = BiasStep([0], 4.0, profile, start=2).apply(np.zeros((3, 1)))
    >>> bool(out[1, 0] == 0.0), bool(out[2, 0] == 4.0 * profile.noise[0])
    (True, True)
    """

    def __init__(self, sensors, magnitude: float, profile: SensorProfile, unit: str = "noise", **kwargs):
        super().__init__(sensors, magnitude, profile, **kwargs)
        if unit not in ("noise", "range"):
            raise ValueError(f"unit must be 'noise' or 'range', got {unit!r}")
        self.unit = f"x {unit} (offset)"
        self._offset = self.magnitude * self._p("noise" if unit == "noise" else "span")

    def _faulty(self, steps, healthy):
        return healthy + self._offset


class SlowDrift(ProfileFault):
    """A slow drift: ``reading + magnitude x span x hours`` since ``start``, in device time.

    ``magnitude``: the drift rate in healthy ranges per hour; the time of step ``k`` is
    ``(k - start + 1) x profile.sample_period_s`` (readings x the sample period: the time of
    a gap in the recording does not count).

    Examples
    --------
    >>> profile = SensorProfile.manual(level=[1.0], low=[0.0], high=[2.0], noise=[0.1], sample_period_s=360.0)
    >>> np.round(SlowDrift([0], 0.5, profile, start=1).apply(np.zeros((4, 1)))[:, 0], 6).tolist()
    [0.0, 0.1, 0.2, 0.3]
    """

    unit = "x range per hour"

    def _faulty(self, steps, healthy):
        hours = (steps - self.start + 1.0) * (self.profile.sample_period_s / 3600.0)
        return healthy + (self.magnitude * self._p("span")) * hours[:, None]


class GainChange(ProfileFault):
    """A gain change around the typical level: ``level + (1 + magnitude) x (reading - level)``.

    ``magnitude``: the relative gain change (0.5: 50 % more gain; -1: stuck at the level).

    Examples
    --------
    >>> profile = SensorProfile.manual(level=[1.0], low=[0.0], high=[2.0], noise=[0.1])
    >>> GainChange([0], 0.5, profile).apply(np.array([[0.0], [1.0], [3.0]]))[:, 0].tolist()
    [-0.5, 1.0, 4.0]
    """

    unit = "relative gain change"

    def _faulty(self, steps, healthy):
        level = self._p("level")
        return level + (1.0 + self.magnitude) * (healthy - level)


class Dropouts(ProfileFault):
    """Intermittent dropouts: readings missing (NaN) at rate ``magnitude``, in bursts of ``length``.

    ``magnitude``: the fraction of the faulty readings that are missing (0..1). The faulty
    stretch is cut into blocks of ``length`` steps from ``start``; each block of each sensor
    is missing with probability ``magnitude`` (seeded, cut-independent). The pipeline holds
    a missing value (:class:`engine.datasets.MissingValueHold`): a dropout is seen as a
    sensor that did not move.

    Examples
    --------
    >>> profile = SensorProfile.manual(level=[1.0], low=[0.0], high=[2.0], noise=[0.1])
    >>> out = Dropouts([0], 0.25, profile, length=5, seed=1).apply(np.zeros((40000, 1)))
    >>> bool(abs(np.isnan(out).mean() - 0.25) < 0.02), bool(np.all(np.isnan(out[:, 0]).reshape(-1, 5).std(axis=1) == 0))
    (True, True)
    """

    unit = "fraction of readings missing"

    def __init__(self, sensors, magnitude: float, profile: SensorProfile, length: int = 1, **kwargs):
        super().__init__(sensors, magnitude, profile, **kwargs)
        if not 0.0 <= self.magnitude <= 1.0:
            raise ValueError("a dropout rate is in [0, 1]")
        self.length = int(length)
        if self.length < 1:
            raise ValueError("length must be >= 1")

    def _faulty(self, steps, healthy):
        blocks = (steps - self.start) // self.length
        missing = counter_uniform(self.seed, blocks, self.sensors) <= self.magnitude
        return np.where(missing, np.nan, healthy)


class Spikes(ProfileFault):
    """Intermittent spikes: at rate ``rate``, the reading plus ``± magnitude x span``.

    ``magnitude``: the spike's size in units of the healthy range (its sign is random);
    ``rate``: the fraction of faulty readings that spike (default 0.01), seeded and
    cut-independent.

    Examples
    --------
    >>> profile = SensorProfile.manual(level=[1.0], low=[0.2], high=[2.0], noise=[0.1])
    >>> out = Spikes([0], 1.5, profile, rate=0.1, seed=3).apply(np.zeros((20000, 1)))
    >>> sorted(set(np.round(out[:, 0], 6).tolist())), round(float((out != 0).mean()), 2)
    ([-2.7, 0.0, 2.7], 0.1)
    """

    unit = "x range (spike size)"

    def __init__(self, sensors, magnitude: float, profile: SensorProfile, rate: float = 0.01, **kwargs):
        super().__init__(sensors, magnitude, profile, **kwargs)
        self.rate = float(rate)
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError("a spike rate is in [0, 1]")

    def _faulty(self, steps, healthy):
        spike = counter_uniform(self.seed, steps, self.sensors, stream=0) <= self.rate
        sign = np.where(counter_uniform(self.seed, steps, self.sensors, stream=1) <= 0.5, -1.0, 1.0)
        return np.where(spike, healthy + sign * (self.magnitude * self._p("span")), healthy)


#: The fault suite's classes by name, for benchmarks that draw them.
FAULT_SUITE = {cls.__name__: cls for cls in (StuckAtLast, StuckAtLevel, BrokenNoise, AddedNoise, BiasStep,
                                             SlowDrift, GainChange, Dropouts, Spikes)}


# ------------------------------------------------------------------ onsets: moving and resting
@dataclass(frozen=True)
class MotionRule:
    """A reading-level test of whether the robot is moving, from the readings alone.

    Each sensor's *activity* at step ``t`` is the mean absolute first difference over the
    trailing ``window`` differences (those ending at ``t``; missing values and differences
    across a time gap are left out), divided by that sensor's healthy *scale*: the median of
    the same over a healthy stretch (:meth:`fit`). The device's activity is the median over
    ``sensors`` (default: every sensor with a non-zero scale) of the sensors' activities. A
    step is *moving* when the device activity is at least ``moving_above`` and *resting*
    when it is at most ``resting_below``; in between it is neither.

    On the MPL simulator (rest and movement alternate every 300 s) the defaults (window 10,
    1.0 / 1.0) agree with the simulator's periods on about 97 % of the readings; on the UR3
    (pick-and-place at 1 Hz, short pauses) about half the readings are "moving" by
    construction of the median scale.

    Examples
    --------
    >>> values = np.zeros((40, 2)); values[20:] = np.cumsum(np.ones((20, 2)), axis=0)
    >>> values += 0.01 * (np.arange(40) % 2)[:, None]   # a little noise at rest
    >>> rule = MotionRule(window=4).fit(values)
    >>> moving = rule.moving(values)
    >>> bool(moving[:20].any()), bool(moving[25:].all())
    (False, True)
    """

    window: int = 10
    moving_above: float = 1.0
    resting_below: float = 1.0
    sensors: tuple[int, ...] | None = None
    scale: tuple[float, ...] | None = None

    def _mean_abs_diff(self, values, times=None, max_gap_s=None) -> np.ndarray:
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2:
            raise ValueError(f"expected a (steps, sensors) array, got shape {values.shape}")
        d = np.abs(_finite_diffs(values, times, max_gap_s))
        d = np.vstack([np.full((1, values.shape[1]), np.nan), d])
        ok = np.isfinite(d)
        zeros = np.zeros((1, values.shape[1]))
        total = np.cumsum(np.vstack([zeros, np.where(ok, d, 0.0)]), axis=0)
        count = np.cumsum(np.vstack([zeros, ok.astype(np.float64)]), axis=0)
        upper = np.arange(1, len(values) + 1)
        lower = np.maximum(upper - self.window, 0)
        n = count[upper] - count[lower]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, (total[upper] - total[lower]) / np.maximum(n, 1), np.nan)

    def fit(self, healthy, times=None, max_gap_s: float | None = None) -> "MotionRule":
        """This rule with each sensor's scale from a healthy ``(steps, sensors)`` stretch (or stream)."""
        if isinstance(healthy, SensorStream):
            times, healthy = (healthy.times if times is None else times), healthy.values
        m = self._mean_abs_diff(healthy, times, max_gap_s)
        with np.errstate(all="ignore"):
            scale = np.nan_to_num(np.nanmedian(np.where(np.isfinite(m), m, np.nan), axis=0)
                                  if np.isfinite(m).any() else np.zeros(m.shape[1]))
        return replace(self, scale=tuple(float(s) for s in scale))

    def activity(self, values, times=None, max_gap_s: float | None = None) -> np.ndarray:
        """The device activity at every step (NaN where no sensor has a difference in its window)."""
        if isinstance(values, SensorStream):
            times, values = (values.times if times is None else times), values.values
        if self.scale is None:
            raise ValueError("MotionRule.fit it on a healthy stretch first")
        m = self._mean_abs_diff(values, times, max_gap_s)
        scale = np.asarray(self.scale)
        use = np.arange(scale.size) if self.sensors is None else np.asarray(self.sensors, dtype=np.intp)
        use = use[scale[use] > 0]
        if use.size == 0:
            raise ValueError("no sensor with a non-zero healthy activity scale")
        ratios = m[:, use] / scale[use]
        out = np.full(len(ratios), np.nan)
        rows = np.isfinite(ratios).any(axis=1)
        out[rows] = np.nanmedian(ratios[rows], axis=1)
        return out

    def moving(self, values, times=None, max_gap_s: float | None = None) -> np.ndarray:
        """Bool per step: device activity >= ``moving_above``."""
        a = self.activity(values, times, max_gap_s)
        return np.isfinite(a) & (a >= self.moving_above)

    def resting(self, values, times=None, max_gap_s: float | None = None) -> np.ndarray:
        """Bool per step: device activity <= ``resting_below`` (strictly below when the thresholds are equal)."""
        a = self.activity(values, times, max_gap_s)
        if self.resting_below == self.moving_above:
            return np.isfinite(a) & (a < self.resting_below)
        return np.isfinite(a) & (a <= self.resting_below)


def draw_onsets(values, n: int, state: str, rule: MotionRule, seed: int = 0, first: int = 0,
                last: int | None = None, times=None, max_gap_s: float | None = None) -> np.ndarray:
    """``n`` distinct random fault onsets (sorted) at which the robot is ``"moving"`` or ``"resting"``.

    An onset ``t`` qualifies when ``rule`` puts both ``t`` and ``t + rule.window`` in ``state``:
    the readings before the onset (the trailing window at ``t``) and the ``window`` readings
    from it (the window at ``t + window``) are in that state. Onsets are drawn uniformly
    without replacement among the qualifying steps in ``[first, last)`` (``last`` default:
    the end, less a window) by ``numpy.random.default_rng(seed)``; fewer than ``n``
    qualifying steps raise ``ValueError``. ``rule`` must be fitted (:meth:`MotionRule.fit`).

    Examples
    --------
    >>> values = np.zeros((60, 1)); values[30:, 0] = np.arange(30.0)
    >>> values[:, 0] += 0.01 * (np.arange(60) % 2)
    >>> rule = MotionRule(window=4).fit(values)
    >>> moving = draw_onsets(values, 3, "moving", rule, seed=0)
    >>> resting = draw_onsets(values, 3, "resting", rule, seed=0)
    >>> bool(moving.min() >= 34), bool(resting.max() < 26)
    (True, True)
    """
    if state not in ("moving", "resting"):
        raise ValueError(f"state must be 'moving' or 'resting', got {state!r}")
    if isinstance(values, SensorStream):
        times, values = (values.times if times is None else times), values.values
    mask = (rule.moving if state == "moving" else rule.resting)(values, times, max_gap_s)
    steps = len(mask)
    last = steps - rule.window if last is None else min(int(last), steps - rule.window)
    candidates = np.arange(max(int(first), 0), max(last, 0))
    candidates = candidates[mask[candidates] & mask[candidates + rule.window]]
    if candidates.size < n:
        raise ValueError(f"only {candidates.size} {state} onsets in [{first}, {last}), {n} asked")
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(candidates, size=n, replace=False))
