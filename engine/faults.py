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

from typing import Iterable, Mapping, Sequence

import numpy as np

from engine.datasets import SensorStream
from engine.mpl import MPL_SENSORS, SENSOR_GROUPS, SENSOR_NAMES

__all__ = ["Fault", "Stuck", "Broken", "Flatline", "Drift", "FaultChain", "apply_faults", "resolve_sensors"]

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
    """

    def __init__(self, sensors, start: int = 0, sensor_names: Sequence[str] | None = None,
                 groups: Mapping[str, Sequence[int]] = SENSOR_GROUPS):
        self.sensors = resolve_sensors(sensors, sensor_names, groups)
        self.start = int(start)
        if self.start < 0:
            raise ValueError("start must be >= 0")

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
        if self.start < out.shape[0]:
            steps = np.arange(self.start, out.shape[0])
            out[self.start :, self.sensors] = self._faulty(steps, out[self.start :, self.sensors])
        return out

    def __call__(self, step: int, reading: np.ndarray) -> np.ndarray:
        """The faulty version of the reading at ``step`` (a new array)."""
        out = np.array(reading, dtype=np.float64, copy=True)
        if step >= self.start:
            out[self.sensors] = self._faulty(np.array([step]), out[None, self.sensors])[0]
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(sensors={self.sensors.tolist()}, start={self.start})"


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
