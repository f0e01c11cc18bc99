"""Sensor streams in and out: the stream container, CSV files and the min-max normaliser.

A :class:`SensorStream` holds one recording (or one simulated session): a
``n_steps x n_sensors`` float64 array of raw readings, the time of each step, the
sensor names and the named step ranges (:class:`Period`) such as ``"rest 1"`` or
``"movement 2"``.

CSV files have a header row of sensor names, one row per step and one column per
sensor, plus an optional time column (``"t"`` by default). :func:`read_csv` raises a
:class:`CsvFormatError` naming the line (1-based, the header is line 1) and the column
(name and 0-based index) of the first bad cell.

:class:`MinMaxNormaliser` maps raw readings into ``[0, 1)`` for the Kanerva coder.

Out-of-range rule
-----------------
A reading below its sensor's ``low`` maps to ``0.0``; a reading at or above ``high``
maps to ``numpy.nextafter(1.0, 0.0)`` (the largest float64 below 1), so every output is
in ``[0, 1)``. The normaliser counts clipped values per sensor in ``clipped_counts``.
A NaN reading raises ``ValueError`` naming the sensor.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "Period",
    "SensorStream",
    "CsvFormatError",
    "read_csv",
    "write_csv",
    "MinMaxNormaliser",
]

#: The largest float64 below 1: the top of the normaliser's output range.
BELOW_ONE = float(np.nextafter(1.0, 0.0))


@dataclass(frozen=True)
class Period:
    """A named half-open range of steps ``[start, stop)`` of a stream.

    Examples
    --------
    >>> p = Period("rest 1", 0, 1133)
    >>> len(p), p.slice
    (1133, slice(0, 1133, None))
    """

    name: str
    start: int
    stop: int

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass
class SensorStream:
    """One recording: raw readings, their times, sensor names and named periods.

    Parameters
    ----------
    values
        ``(n_steps, n_sensors)`` float64 array of raw readings.
    times
        ``(n_steps,)`` time of each step in seconds.
    sensor_names
        One name per column of ``values``.
    periods
        Named step ranges, e.g. ``Period("rest 1", 0, 1133)``; may be empty.
    units
        Optional unit per sensor.

    Examples
    --------
    >>> s = SensorStream(np.zeros((3, 2)), np.arange(3) * 0.5, ("a", "b"))
    >>> s.n_steps, s.n_sensors, s.index_of(["b"])
    (3, 2, [1])
    """

    values: np.ndarray
    times: np.ndarray
    sensor_names: tuple[str, ...]
    periods: list[Period] = field(default_factory=list)
    units: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        self.values = np.asarray(self.values, dtype=np.float64)
        self.times = np.asarray(self.times, dtype=np.float64)
        self.sensor_names = tuple(self.sensor_names)
        if self.values.ndim != 2:
            raise ValueError(f"values must be 2-D (steps x sensors), got shape {self.values.shape}")
        if self.times.shape != (self.values.shape[0],):
            raise ValueError(f"times has shape {self.times.shape}, expected ({self.values.shape[0]},)")
        if len(self.sensor_names) != self.values.shape[1]:
            raise ValueError(
                f"{len(self.sensor_names)} sensor names for {self.values.shape[1]} columns"
            )

    @property
    def n_steps(self) -> int:
        return self.values.shape[0]

    @property
    def n_sensors(self) -> int:
        return self.values.shape[1]

    def index_of(self, names: Iterable[str]) -> list[int]:
        """Column indices of the given sensor names (``KeyError`` for an unknown name)."""
        lookup = {name: i for i, name in enumerate(self.sensor_names)}
        return [lookup[name] for name in names]

    def with_values(self, values: np.ndarray) -> "SensorStream":
        """A copy of this stream with other readings (same times, names and periods)."""
        return SensorStream(values, self.times.copy(), self.sensor_names, list(self.periods), self.units)

    def period(self, name: str) -> Period:
        """The period called ``name`` (``KeyError`` if there is none)."""
        for period in self.periods:
            if period.name == name:
                return period
        raise KeyError(name)


class CsvFormatError(ValueError):
    """A malformed sensor CSV file; the message names the line and the column."""


def _column_label(names: Sequence[str], index: int) -> str:
    name = names[index] if index < len(names) else "?"
    return f"column {name!r} (index {index})"


def _parse_row(row: list[str], line: int, header: Sequence[str]) -> list[float]:
    if len(row) != len(header):
        raise CsvFormatError(
            f"line {line}: {len(row)} cells, expected {len(header)} (one per header column); "
            f"first missing or extra cell at {_column_label(header, min(len(row), len(header)))}"
        )
    parsed = []
    for index, cell in enumerate(row):
        try:
            number = float(cell)
        except ValueError:
            raise CsvFormatError(
                f"line {line}, {_column_label(header, index)}: not a number: {cell!r}"
            ) from None
        if not math.isfinite(number):
            raise CsvFormatError(f"line {line}, {_column_label(header, index)}: not finite: {cell!r}")
        parsed.append(number)
    return parsed


def _check_header(header: list[str]) -> list[str]:
    names = [name.strip() for name in header]
    seen: dict[str, int] = {}
    for index, name in enumerate(names):
        if name == "":
            raise CsvFormatError(f"line 1, column index {index}: empty column name")
        if name in seen:
            raise CsvFormatError(
                f"line 1, {_column_label(names, index)}: duplicate header, "
                f"same name as column index {seen[name]}"
            )
        seen[name] = index
    return names


def read_csv(path: str | Path, time_column: str | None = "t", step_s: float = 0.265) -> SensorStream:
    """Read a sensor CSV file into a :class:`SensorStream`.

    Parameters
    ----------
    path
        The file: a header row of names, then one row of numbers per step.
    time_column
        Name of the optional time column (seconds). If the header has no such column,
        times are ``row index * step_s``. ``None`` means never look for one.
    step_s
        Step length used when there is no time column.

    Raises
    ------
    CsvFormatError
        Empty file, duplicate or empty header name, a row with the wrong number of
        cells, a non-numeric cell, or NaN/inf; the message names the line (1-based,
        header = line 1) and the column (name and 0-based index).

    Examples
    --------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "s.csv")
    >>> _ = open(p, "w").write("t,a,b\\n0.0,1.5,2\\n0.5,1.25,3\\n")
    >>> s = read_csv(p)
    >>> s.sensor_names, s.values.tolist(), s.times.tolist()
    (('a', 'b'), [[1.5, 2.0], [1.25, 3.0]], [0.0, 0.5])
    """
    with open(path, newline="") as handle:
        rows = csv.reader(handle)
        header = next(rows, None)
        if header is None:
            raise CsvFormatError(f"line 1: empty file {str(path)!r}, expected a header row of sensor names")
        header = _check_header(header)
        data = [_parse_row(row, line, header) for line, row in enumerate(rows, start=2) if row]
    if not data:
        raise CsvFormatError(f"line 2: no data rows after the header in {str(path)!r}")
    table = np.array(data, dtype=np.float64)
    if time_column is not None and time_column in header:
        time_index = header.index(time_column)
        times = table[:, time_index]
        keep = [i for i in range(len(header)) if i != time_index]
        return SensorStream(table[:, keep], times, tuple(header[i] for i in keep))
    if len(header) == 0:
        raise CsvFormatError("line 1: the header names no sensor columns")
    return SensorStream(table, np.arange(len(table)) * step_s, tuple(header))


def write_csv(
    path: str | Path,
    stream_or_array: SensorStream | np.ndarray,
    sensor_names: Sequence[str] | None = None,
    times: np.ndarray | None = None,
    time_column: str = "t",
) -> None:
    """Write a stream (or a bare ``steps x sensors`` array) as CSV, floats at repr precision.

    Reading the file back with :func:`read_csv` gives bit-identical values.

    Parameters
    ----------
    path
        Target file.
    stream_or_array
        A :class:`SensorStream` (its names and times are used) or a 2-D array.
    sensor_names
        Column names for a bare array (default ``s0, s1, ...``).
    times
        Times for a bare array; without them no time column is written.
    time_column
        Name of the time column.

    Examples
    --------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "s.csv")
    >>> write_csv(p, np.array([[0.1, 1 / 3]]), sensor_names=["a", "b"])
    >>> open(p).read()
    'a,b\\n0.1,0.3333333333333333\\n'
    """
    if isinstance(stream_or_array, SensorStream):
        values = stream_or_array.values
        names = list(stream_or_array.sensor_names)
        times = stream_or_array.times
    else:
        values = np.asarray(stream_or_array, dtype=np.float64)
        if values.ndim != 2:
            raise ValueError(f"expected a 2-D array (steps x sensors), got shape {values.shape}")
        names = list(sensor_names) if sensor_names is not None else [f"s{i}" for i in range(values.shape[1])]
    if len(names) != values.shape[1]:
        raise ValueError(f"{len(names)} names for {values.shape[1]} columns")
    header = names if times is None else [time_column, *names]
    table = values if times is None else np.column_stack([np.asarray(times, dtype=np.float64), values])
    with open(path, "w", newline="") as handle:
        handle.write(",".join(header) + "\n")
        for row in table.tolist():
            handle.write(",".join(map(repr, row)) + "\n")


class MinMaxNormaliser:
    """Min-max normalisation of raw readings into ``[0, 1)`` for the Kanerva coder.

    ``x -> (x - low) / (high - low)``, then clipped into ``[0, nextafter(1, 0)]``: a
    reading below ``low`` becomes 0, one at or above ``high`` becomes the largest float
    below 1. Each clipped value is counted per sensor in ``clipped_counts``. A sensor
    whose range is empty (``high == low``, e.g. a constant calibration column) maps to
    0 for readings at or below ``low`` and to the top value above it.

    Parameters
    ----------
    low, high
        Per-sensor bounds of the declared (or calibrated) range.
    sensor_names
        Optional names, used in error messages.

    Examples
    --------
    >>> norm = MinMaxNormaliser.from_ranges([0.0, -1.0], [10.0, 1.0])
    >>> norm.transform([5.0, 0.0]).tolist()
    [0.5, 0.5]
    >>> out = norm.transform([[12.0, -3.0]])
    >>> bool(out[0, 0] < 1.0), float(out[0, 1]), norm.clipped_counts.tolist()
    (True, 0.0, [1, 1])
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], sensor_names: Sequence[str] | None = None):
        self.low = np.asarray(low, dtype=np.float64).copy()
        self.high = np.asarray(high, dtype=np.float64).copy()
        if self.low.shape != self.high.shape or self.low.ndim != 1:
            raise ValueError("low and high must be 1-D arrays of the same length")
        if np.any(self.high < self.low):
            bad = int(np.argmax(self.high < self.low))
            raise ValueError(f"sensor {self._name(bad)}: high {self.high[bad]} < low {self.low[bad]}")
        self.sensor_names = tuple(sensor_names) if sensor_names is not None else None
        span = self.high - self.low
        self._scale = np.divide(1.0, span, out=np.zeros_like(span), where=span > 0)
        self._constant = span == 0
        self.clipped_counts = np.zeros(self.low.shape, dtype=np.int64)

    @property
    def n_sensors(self) -> int:
        return self.low.shape[0]

    def _name(self, index: int) -> str:
        if getattr(self, "sensor_names", None):
            return f"{self.sensor_names[index]!r} (index {index})"
        return f"index {index}"

    @classmethod
    def from_ranges(cls, low, high, sensor_names=None) -> "MinMaxNormaliser":
        """From declared physical ranges (e.g. a data sheet)."""
        return cls(low, high, sensor_names)

    @classmethod
    def from_specs(cls, specs) -> "MinMaxNormaliser":
        """From sensor specs with ``name``, ``low`` and ``high``, in stream order.

        The specs are an explicit argument (for the MPL: ``engine.mpl.MPL_SENSORS``); this
        module knows no robot, so :mod:`engine.mpl` can import it without a cycle.

        Examples
        --------
        >>> from collections import namedtuple
        >>> Spec = namedtuple("Spec", "name low high")
        >>> MinMaxNormaliser.from_specs([Spec("a", 0.0, 2.0)]).transform([1.0]).tolist()
        [0.5]
        """
        specs = list(specs)
        return cls([s.low for s in specs], [s.high for s in specs], [s.name for s in specs])

    @classmethod
    def from_calibration(cls, values, sensor_names=None) -> "MinMaxNormaliser":
        """From the column minima and maxima of a calibration window ``(steps, sensors)``.

        Constant columns get an empty range (see the class docstring).
        """
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[0] == 0:
            raise ValueError(f"calibration window must be a non-empty 2-D array, got shape {values.shape}")
        normaliser = cls(values.min(axis=0), values.max(axis=0), sensor_names)
        normaliser._check_nan(values)
        return normaliser

    def _check_nan(self, values: np.ndarray) -> None:
        nan_columns = np.isnan(values).reshape(-1, self.n_sensors).any(axis=0)
        if nan_columns.any():
            raise ValueError(f"NaN reading for sensor {self._name(int(np.argmax(nan_columns)))}")

    def transform(self, values, count_clipped: bool = True) -> np.ndarray:
        """Normalise one reading ``(n_sensors,)`` or a batch ``(steps, n_sensors)`` into [0, 1)."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape[-1] != self.n_sensors:
            raise ValueError(f"expected {self.n_sensors} sensors, got shape {values.shape}")
        self._check_nan(values)
        scaled = (values - self.low) * self._scale
        scaled = np.where(self._constant & (values > self.low), 1.0, scaled)
        outside = (scaled < 0.0) | (scaled > BELOW_ONE)
        if count_clipped:
            self.clipped_counts += outside.reshape(-1, self.n_sensors).sum(axis=0)
        return np.clip(scaled, 0.0, BELOW_ONE)

    def state_dict(self) -> dict:
        """Plain-Python state (JSON-serialisable)."""
        return {
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "sensor_names": list(self.sensor_names) if self.sensor_names is not None else None,
            "clipped_counts": self.clipped_counts.tolist(),
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> "MinMaxNormaliser":
        """Rebuild a normaliser saved with :meth:`state_dict`."""
        normaliser = cls(state["low"], state["high"], state.get("sensor_names"))
        normaliser.clipped_counts = np.asarray(state.get("clipped_counts", normaliser.clipped_counts), dtype=np.int64)
        return normaliser
