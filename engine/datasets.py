"""Sensor streams in and out: the stream container, CSV files, missing values, time gaps
and the min-max normaliser.

A :class:`SensorStream` holds one recording (or one simulated session): a
``n_steps x n_sensors`` float64 array of raw readings (NaN where a value is missing), the
time of each step, the sensor names and the named step ranges (:class:`Period`) such as
``"rest 1"`` or ``"movement 2"``.

CSV files have a header row of names, one row per step and one column per sensor, plus a
time column. :class:`CsvDialect` says how a file is written (separator, decimal mark, time
column and format, columns to leave out, or the sample period when there is no time
column); :func:`read_csv` raises a :class:`CsvFormatError` naming the line (1-based, the
header is line 1) and the column (name and 0-based index) of the first bad cell, and, for
a file that looks written in another dialect, what it saw and which flag to pass.
:func:`add_dialect_arguments` and :func:`dialect_from_args` are the command-line flags of
a dialect, shared by ``hordewatch calibrate``, ``hordewatch reproduce`` and the benchmarks.

Missing values
--------------
An empty field, ``nan``, ``null`` or ``NA`` (any case) is a missing value: NaN in
``SensorStream.values``, counted per sensor by :meth:`SensorStream.missing_counts`. Nothing
turns it into a number silently: the normaliser refuses NaN, and :class:`MissingValueHold`
is the learning policy (the sensor's last reported value; a reading with every sensor
missing is skipped), stateful and saveable, with its own counts. A missing *time* is an
error naming the line.

Time gaps
---------
:attr:`SensorStream.sample_period_s` is the median positive time step. A step longer than
``max_gap_s`` (default :data:`GAP_FACTOR` x the sample period) is a gap: :func:`find_gaps`
says where, :func:`segment_slices` and :func:`split_at_gaps` cut a stream into the
stretches between gaps, so that the first reading after a gap can start a new episode
(nothing is filled in across a gap: 5 hours without readings are not 5 hours of a stuck
robot). Times that do not increase are an error naming the line.

:class:`MinMaxNormaliser` maps raw readings into ``[0, 1)`` for the Kanerva coder.

Out-of-range rule
-----------------
A reading below its sensor's ``low`` maps to ``0.0``; a reading at or above ``high``
maps to ``numpy.nextafter(1.0, 0.0)`` (the largest float64 below 1), so every output is
in ``[0, 1)``. The normaliser counts clipped values per sensor in ``clipped_counts``.
A NaN reading raises ``ValueError`` naming the sensor.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "Period",
    "SensorStream",
    "CsvFormatError",
    "CsvDialect",
    "read_csv",
    "write_csv",
    "MinMaxNormaliser",
    "MissingValueHold",
    "fill_missing",
    "Gap",
    "sample_period",
    "find_gaps",
    "segment_slices",
    "split_at_gaps",
    "add_dialect_arguments",
    "dialect_from_args",
    "MISSING_MARKERS",
    "GAP_FACTOR",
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

    def missing_counts(self) -> np.ndarray:
        """Per sensor, how many readings are missing (NaN): ``(n_sensors,)`` int64."""
        return np.isnan(self.values).sum(axis=0).astype(np.int64)

    def missing_by_sensor(self) -> dict[str, int]:
        """The sensors with missing readings and how many, by name (none: ``{}``)."""
        return {name: int(count) for name, count in zip(self.sensor_names, self.missing_counts()) if count}

    @property
    def sample_period_s(self) -> float:
        """The median positive time step in seconds (``ValueError`` if there is none)."""
        return sample_period(self.times)

    def gaps(self, max_gap_s: float | None = None) -> list["Gap"]:
        """Where the time steps are longer than ``max_gap_s`` (see :func:`find_gaps`)."""
        return find_gaps(self.times, max_gap_s)

    def segments(self, max_gap_s: float | None = None) -> list["SensorStream"]:
        """The stretches between gaps, each a stream (see :func:`split_at_gaps`)."""
        return split_at_gaps(self, max_gap_s)

    def select(self, rows) -> "SensorStream":
        """The stream of some of its readings (a boolean mask or increasing indices); the
        periods are re-indexed onto the rows kept (a period with none left is dropped)."""
        rows = np.asarray(rows)
        kept = np.flatnonzero(rows) if rows.dtype == bool else rows.astype(np.int64)
        if kept.size > 1 and not np.all(np.diff(kept) > 0):
            raise ValueError("rows must be increasing")
        periods = []
        for period in self.periods:
            start, stop = np.searchsorted(kept, [period.start, period.stop])
            if stop > start:
                periods.append(Period(period.name, int(start), int(stop)))
        return SensorStream(self.values[kept], self.times[kept], self.sensor_names, periods, self.units)


class CsvFormatError(ValueError):
    """A malformed sensor CSV file; the message names the line and the column, and for a file
    that looks written in another dialect, what was seen and which flag to pass."""


#: Separators a :class:`CsvDialect` may have.
SEPARATORS = (",", ";", "\t")
#: Field values read as missing (compared after stripping blanks, in any case).
MISSING_MARKERS = frozenset({"", "nan", "null", "na"})
#: A gap is a time step longer than this many sample periods (unless ``max_gap_s`` is given).
GAP_FACTOR = 10.0

_DECIMAL_COMMA_NUMBER = re.compile(r"^[+-]?(\d+,\d*|,\d+)([eE][+-]?\d+)?$")
_DECIMAL_POINT_NUMBER = re.compile(r"^[+-]?(\d+\.\d*|\.\d+)([eE][+-]?\d+)?$")
_ISO_LIKE = re.compile(r"^\d{4}-\d{2}-\d{2}[T ]\d")


def _flag_value(text: str) -> str:
    return "'\\t'" if text == "\t" else repr(text)


@dataclass(frozen=True)
class CsvDialect:
    """How a sensor CSV file is written; each field is the command-line flag of the same name.

    Parameters
    ----------
    separator
        Field separator: ``","`` (default), ``";"`` or ``"\\t"`` (``--separator``).
    decimal
        Decimal mark of the numbers: ``"."`` (default) or ``","`` (``--decimal``; with
        ``","`` the separator must be another one). With a decimal comma a ``"."`` in a
        number is refused: it may be a thousands separator (``1.500`` for 1500).
    time_column
        Name of the time column (``--time-column``), ``"t"`` by default; ``None``: the
        file has none. Without a time column in the file, ``step_s`` is required.
    time_format
        ``"seconds"`` (default: numbers in seconds, kept as they are), ``"iso"`` (ISO 8601
        timestamps such as ``2022-10-26T08:17:21.847Z``, read as seconds since the first
        row's) or a ``strptime`` pattern such as ``"%d/%m/%Y %H:%M:%S"`` (also seconds since
        the first row's) (``--time-format``).
    ignore
        Column names left out, e.g. label or row-number columns (``--ignore``; names are
        compared after stripping blanks, as the header's are). Naming a column the file
        does not have is an error.
    step_s
        The sample period in seconds when the file has no time column (``--step``): times
        are ``row index x step_s``. There is no default: a wrong one makes every duration
        (calibrated hours, p-values) wrong by the same factor. Given while the file has
        its time column, it is an error.

    A column with an empty header name whose every field is empty (a spreadsheet's
    trailing ``;;;;``) is left out; one holding a value is an error. A row whose fields
    are all empty is a blank line.

    Examples
    --------
    >>> CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso",
    ...            ignore=("Num", "cycle")).flags()
    "--separator ';' --decimal ',' --time-column Timestamp --time-format iso --ignore Num,cycle"
    >>> CsvDialect(time_column=None, step_s=0.5).flags()
    '--time-column none --step 0.5'
    >>> CsvDialect(decimal=",")
    Traceback (most recent call last):
    ...
    ValueError: decimal ',' needs another separator than ','; pass --separator ';' (or '\\t')
    """

    separator: str = ","
    decimal: str = "."
    time_column: str | None = "t"
    time_format: str = "seconds"
    ignore: tuple[str, ...] = ()
    step_s: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.ignore, str):
            raise ValueError("ignore must be a sequence of column names, not one string")
        object.__setattr__(self, "ignore", tuple(name.strip() for name in self.ignore))
        if self.separator not in SEPARATORS:
            raise ValueError(f"separator {self.separator!r} is not one of {', '.join(map(_flag_value, SEPARATORS))}")
        if self.decimal not in (".", ","):
            raise ValueError(f"decimal {self.decimal!r} is not '.' or ','")
        if self.decimal == "," and self.separator == ",":
            raise ValueError("decimal ',' needs another separator than ','; pass --separator ';' (or '\\t')")
        if self.time_format not in ("seconds", "iso") and "%" not in self.time_format:
            raise ValueError(f"time format {self.time_format!r} is not 'seconds', 'iso' or a strptime pattern "
                             "(such as '%Y-%m-%d %H:%M:%S')")
        if self.step_s is not None and not (math.isfinite(self.step_s) and self.step_s > 0):
            raise ValueError(f"step {self.step_s!r} s must be a positive number of seconds")
        if self.time_column is not None and self.time_column.strip() == "":
            raise ValueError("time column name is empty; pass a name, or none and --step SECONDS")

    def flags(self) -> str:
        """The command-line flags that give this dialect (the defaults left out)."""
        parts = []
        if self.separator != ",":
            parts.append(f"--separator {_flag_value(self.separator)}")
        if self.decimal != ".":
            parts.append(f"--decimal {self.decimal!r}")
        if self.time_column != "t":
            parts.append(f"--time-column {self.time_column if self.time_column is not None else 'none'}")
        if self.time_format != "seconds":
            parts.append(f"--time-format {self.time_format if ' ' not in self.time_format else repr(self.time_format)}")
        if self.ignore:
            parts.append(f"--ignore {','.join(self.ignore)}")
        if self.step_s is not None:
            parts.append(f"--step {self.step_s:g}")
        return " ".join(parts)

    def to_dict(self) -> dict:
        """Plain-Python form (JSON-serialisable), for a run's description."""
        return {"separator": self.separator, "decimal": self.decimal, "time_column": self.time_column,
                "time_format": self.time_format, "ignore": list(self.ignore), "step_s": self.step_s}

    @classmethod
    def from_dict(cls, state: dict) -> "CsvDialect":
        """The dialect of :meth:`to_dict`."""
        return cls(**{**state, "ignore": tuple(state.get("ignore", ()))})


def _column_label(names: Sequence[str], index: int) -> str:
    name = names[index] if index < len(names) else "?"
    return f"column {name!r} (index {index})"


def _is_missing(cell: str) -> bool:
    return cell.strip().lower() in MISSING_MARKERS


def _check_header(header: list[str], path, dialect: CsvDialect) -> list[str]:
    names = [name.strip() for name in header]
    if len(names) == 1:
        seen = [candidate for candidate in SEPARATORS if candidate != dialect.separator and candidate in names[0]]
        if seen:
            likely = max(seen, key=names[0].count)
            shown = names[0] if len(names[0]) <= 80 else names[0][:77] + "..."
            raise CsvFormatError(f"line 1: the header has one column {shown!r}: the separator looks like "
                                 f"{_flag_value(likely)} (pass --separator {_flag_value(likely)})")
    seen_names: dict[str, int] = {}
    for index, name in enumerate(names):
        if name == "":
            continue  # left out if its column is empty (checked row by row)
        if name in seen_names:
            raise CsvFormatError(
                f"line 1, {_column_label(names, index)}: duplicate header, "
                f"same name as column index {seen_names[name]}"
            )
        seen_names[name] = index
    unknown = [name for name in dialect.ignore if name not in seen_names]
    if unknown:
        raise CsvFormatError(f"line 1: --ignore names {', '.join(map(repr, unknown))}, not in the header of "
                             f"{str(path)!r} (its columns: {', '.join(name for name in names if name)})")
    return names


def _time_parser(dialect: CsvDialect):
    """A function ``cell -> float`` (seconds) or ``datetime``; ValueError if it does not parse."""
    if dialect.time_format == "seconds":
        return lambda cell: _number(cell, dialect.decimal)
    if dialect.time_format == "iso":
        return lambda cell: datetime.fromisoformat(cell.strip())
    return lambda cell: datetime.strptime(cell.strip(), dialect.time_format)


def _number(cell: str, decimal: str) -> float:
    if decimal == ",":
        if "." in cell:
            raise ValueError(cell)
        cell = cell.replace(",", ".")
    return float(cell)


def _time_error(line: int, header: Sequence[str], index: int, cell: str, dialect: CsvDialect) -> CsvFormatError:
    where = f"line {line}, time {_column_label(header, index)}"
    if _is_missing(cell):
        return CsvFormatError(f"{where}: the time is missing; every row needs one")
    if dialect.time_format == "seconds":
        hint = ("it looks like an ISO 8601 timestamp: pass --time-format iso" if _ISO_LIKE.match(cell.strip())
                else "pass --time-format iso for ISO 8601 timestamps or --time-format PATTERN (strptime, e.g. "
                     "'%d/%m/%Y %H:%M:%S')")
        if dialect.decimal == "." and _DECIMAL_COMMA_NUMBER.match(cell.strip()):
            hint = "the decimal mark looks like ',': pass --decimal ','"
        return CsvFormatError(f"{where}: {cell!r} is not a number of seconds (--time-format seconds); {hint}")
    if dialect.time_format == "iso":
        return CsvFormatError(f"{where}: {cell!r} is not an ISO 8601 timestamp (--time-format iso expects e.g. "
                              "2022-10-26T08:17:21.847Z); for another format pass --time-format PATTERN (strptime) "
                              "or, for seconds, --time-format seconds")
    return CsvFormatError(f"{where}: {cell!r} does not match --time-format {dialect.time_format!r} (a strptime "
                          "pattern); pass the pattern the file's times are written in")


def _cells_error(line: int, header: Sequence[str], bad: list[tuple[int, str]], dialect: CsvDialect) -> CsvFormatError:
    """The message for cells that are not numbers: a dialect hint if they look like one."""
    listed = ", ".join(f"{_column_label(header, index)} {cell!r}" for index, cell in bad[:5])
    more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
    cells = [cell.strip() for _, cell in bad]
    if dialect.decimal == "." and any(_DECIMAL_COMMA_NUMBER.match(cell) for cell in cells):
        hint = "the decimal mark looks like ',' (pass --decimal ',')"
    elif dialect.decimal == "," and any(_DECIMAL_POINT_NUMBER.match(cell) for cell in cells):
        hint = ("a '.' in a number where the decimal mark is ',' (pass --decimal '.' if '.' is the decimal mark; "
                "thousands separators are not read)")
    elif any(cell.lower() in ("inf", "+inf", "-inf", "infinity", "+infinity", "-infinity") for cell in cells):
        hint = "not finite: a reading must be a finite number (leave the field empty if it is missing)"
    else:
        names = ",".join(header[index] for index, _ in bad)
        hint = (f"if {'it is not a sensor' if len(bad) == 1 else 'they are not sensors'} (a label, a row number), "
                f"pass --ignore {names}")
    return CsvFormatError(f"line {line}, not a number: {listed}{more}; {hint}")


def read_csv(path: str | Path, dialect: CsvDialect | None = None, *, time_column: str | None | object = ...,
             step_s: float | None | object = ...) -> SensorStream:
    """Read a sensor CSV file into a :class:`SensorStream`.

    Parameters
    ----------
    path
        The file: a header row of names, then one row per step.
    dialect
        How the file is written (:class:`CsvDialect`; default: ``,``-separated, decimal
        point, a time column ``t`` in seconds).
    time_column, step_s
        Shortcuts that override the dialect's fields of the same name.

    Returns
    -------
    SensorStream
        Every column but the time column and the ignored ones is a sensor; missing values
        (empty, ``nan``, ``null``, ``NA``) are NaN, counted by ``missing_counts()``.

    Raises
    ------
    CsvFormatError
        Empty file, duplicate header name, a row with the wrong number of cells, a
        non-numeric or infinite cell, a missing or unreadable time, times that do not
        increase, no time column and no ``step_s``, or both; the message names the line
        (1-based, header = line 1) and the column (name and 0-based index), and for a
        dialect mismatch what it saw and the flag to pass.

    Examples
    --------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "s.csv")
    >>> _ = open(p, "w").write("t,a,b\\n0.0,1.5,2\\n0.5,,3\\n")
    >>> s = read_csv(p)
    >>> s.sensor_names, s.values.tolist(), s.times.tolist(), s.missing_counts().tolist()
    (('a', 'b'), [[1.5, 2.0], [nan, 3.0]], [0.0, 0.5], [1, 0])
    >>> q = os.path.join(tempfile.mkdtemp(), "s.csv")
    >>> _ = open(q, "w").write("when;a;label\\n2022-10-26T08:17:21.847Z;0,5;x\\n2022-10-26T08:17:22.852Z;1,5;y\\n")
    >>> read_csv(q)
    Traceback (most recent call last):
    ...
    engine.datasets.CsvFormatError: line 1: the header has one column 'when;a;label': the separator looks like ';' (pass --separator ';')
    >>> s = read_csv(q, CsvDialect(separator=";", decimal=",", time_column="when", time_format="iso",
    ...                            ignore=("label",)))
    >>> s.sensor_names, s.values.ravel().tolist(), s.times.tolist()
    (('a',), [0.5, 1.5], [0.0, 1.005])
    """
    dialect = CsvDialect() if dialect is None else dialect
    overrides = {name: value for name, value in (("time_column", time_column), ("step_s", step_s))
                 if value is not ...}
    if overrides:
        dialect = replace(dialect, **overrides)
    with open(path, newline="", encoding="utf-8-sig") as handle:
        rows = csv.reader(handle, delimiter=dialect.separator)
        header = next(rows, None)
        if header is None:
            raise CsvFormatError(f"line 1: empty file {str(path)!r}, expected a header row of sensor names")
        header = _check_header(header, path, dialect)
        time_index = header.index(dialect.time_column) if (
            dialect.time_column is not None and dialect.time_column in header
            and dialect.time_column not in dialect.ignore) else None
        if time_index is None and dialect.step_s is None:
            named = "no time column" if dialect.time_column is None else f"no time column {dialect.time_column!r} found"
            raise CsvFormatError(f"line 1: {named} in {str(path)!r} (its columns: "
                                 f"{', '.join(name for name in header if name)}); "
                                 "pass --time-column NAME or --step SECONDS")
        if time_index is not None and dialect.step_s is not None:
            raise CsvFormatError(f"line 1: the file has its time column {dialect.time_column!r} and a step "
                                 f"({dialect.step_s:g} s) was given too: drop --step, or pass --ignore "
                                 f"{dialect.time_column} to use the step instead")
        blank_columns = [i for i, name in enumerate(header) if name == ""]
        sensor_columns = [i for i, name in enumerate(header)
                          if name != "" and i != time_index and name not in dialect.ignore]
        if not sensor_columns:
            raise CsvFormatError("line 1: the header names no sensor columns")
        parse_time = _time_parser(dialect) if time_index is not None else None
        decimal = dialect.decimal
        data, raw_times, lines = [], [], []
        for line, row in enumerate(rows, start=2):
            if not row or all(cell.strip() == "" for cell in row):
                continue  # a blank line
            if len(row) < len(header) and all(header[i] == "" for i in range(len(row), len(header))):
                row = row + [""] * (len(header) - len(row))  # the trailing blank columns left off
            if len(row) != len(header):
                raise CsvFormatError(
                    f"line {line}: {len(row)} cells, expected {len(header)} (one per header column); "
                    f"first missing or extra cell at {_column_label(header, min(len(row), len(header)))}"
                )
            for i in blank_columns:
                if row[i].strip() != "":
                    raise CsvFormatError(f"line {line}, column index {i}: value {row[i]!r} under an empty "
                                         "header name; name the column in the header (and --ignore it if it is "
                                         "not a sensor)")
            cells = [row[i] for i in sensor_columns]
            try:  # the common case, fast: every cell a number (float reads 'nan' as NaN)
                if decimal == ",":
                    if any("." in cell for cell in cells):
                        raise ValueError
                    parsed = [float(cell.replace(",", ".")) for cell in cells]
                else:
                    parsed = [float(cell) for cell in cells]
            except ValueError:
                parsed, bad = [], []
                for i, cell in zip(sensor_columns, cells):
                    if _is_missing(cell):
                        parsed.append(math.nan)
                        continue
                    try:
                        parsed.append(_number(cell, decimal))
                    except ValueError:
                        bad.append((i, cell))
                if bad:
                    raise _cells_error(line, header, bad, dialect) from None
            if parse_time is not None:
                cell = row[time_index]
                try:
                    raw_times.append(parse_time(cell))
                except ValueError:
                    raise _time_error(line, header, time_index, cell, dialect) from None
            data.append(parsed)
            lines.append(line)
    if not data:
        raise CsvFormatError(f"line 2: no data rows after the header in {str(path)!r}")
    table = np.array(data, dtype=np.float64)
    infinite = np.isinf(table)
    if infinite.any():
        row_index, column = np.argwhere(infinite)[0]
        raise CsvFormatError(f"line {lines[row_index]}, {_column_label(header, sensor_columns[column])}: not finite: "
                             f"{float(table[row_index, column])!r}; a reading must be a finite number (leave the field "
                             "empty if it is missing)")
    if parse_time is None:
        times = np.arange(len(table)) * dialect.step_s
    else:
        times = _times_in_seconds(raw_times, lines, _column_label(header, time_index), dialect)
    return SensorStream(table, times, tuple(header[i] for i in sensor_columns))


def _times_in_seconds(raw_times: list, lines: list[int], column: str, dialect: CsvDialect) -> np.ndarray:
    """Seconds (timestamps: since the first row's); times that do not increase are an error."""
    if dialect.time_format == "seconds":
        times = np.asarray(raw_times, dtype=np.float64)
        if not np.all(np.isfinite(times)):
            k = int(np.argmin(np.isfinite(times)))
            raise CsvFormatError(f"line {lines[k]}, time {column}: {raw_times[k]!r} is not a finite time")
    else:
        first = raw_times[0]
        try:
            times = np.array([(stamp - first).total_seconds() for stamp in raw_times], dtype=np.float64)
        except TypeError:  # aware and naive timestamps mixed
            k = next(i for i, stamp in enumerate(raw_times) if (stamp.tzinfo is None) != (first.tzinfo is None))
            raise CsvFormatError(f"line {lines[k]}, time {column}: {raw_times[k].isoformat()} has "
                                 f"{'no ' if raw_times[k].tzinfo is None else 'a '}time zone and line {lines[0]}'s "
                                 f"{'has' if first.tzinfo is not None else 'has none'}") from None
    steps = np.diff(times)
    if steps.size and not np.all(steps > 0):
        k = int(np.argmax(~(steps > 0)))
        kind = "the same time as" if steps[k] == 0 else "earlier than"
        raise CsvFormatError(f"line {lines[k + 1]}, time {column}: time {float(times[k + 1])!r} s is {kind} line "
                             f"{lines[k]}'s ({float(times[k])!r} s): times must increase (sort the file or drop the "
                             "repeated rows)")
    return times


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


# ---------------------------------------------------------------------------- time gaps
def sample_period(times) -> float:
    """The median positive step of ``times`` (seconds): the sample period, robust to gaps.

    Examples
    --------
    >>> sample_period([0.0, 1.0, 2.0, 3.0, 400.0])
    1.0
    """
    steps = np.diff(np.asarray(times, dtype=np.float64))
    positive = steps[steps > 0]
    if positive.size == 0:
        raise ValueError("no positive time step: a sample period needs two increasing times")
    return float(np.median(positive))


@dataclass(frozen=True)
class Gap:
    """A time step longer than the gap limit: readings ``index - 1`` and ``index`` are
    ``seconds`` apart (``t_before`` and ``t_after``)."""

    index: int
    t_before: float
    t_after: float

    @property
    def seconds(self) -> float:
        return self.t_after - self.t_before


def default_max_gap_s(times) -> float:
    """The default gap limit: :data:`GAP_FACTOR` x the sample period."""
    return GAP_FACTOR * sample_period(times)


def _gap_limit(times: np.ndarray, max_gap_s: float | None) -> float:
    steps = np.diff(times)
    if steps.size and not np.all(steps > 0):
        k = int(np.argmax(~(steps > 0)))
        raise ValueError(f"times must increase: reading {k + 1} at {float(times[k + 1])!r} s, "
                         f"reading {k} at {float(times[k])!r} s")
    if max_gap_s is None:
        return default_max_gap_s(times) if steps.size else math.inf
    if not max_gap_s > 0:
        raise ValueError(f"max_gap_s must be positive, got {max_gap_s!r}")
    return float(max_gap_s)


def find_gaps(times, max_gap_s: float | None = None) -> list[Gap]:
    """The gaps of ``times``: steps longer than ``max_gap_s`` (default :data:`GAP_FACTOR` x
    the sample period). Times that do not increase raise ``ValueError`` naming the reading.

    Examples
    --------
    >>> [(gap.index, gap.seconds) for gap in find_gaps([0.0, 1.0, 2.0, 60.0, 61.0])]
    [(3, 58.0)]
    >>> find_gaps([0.0, 1.0, 60.0], max_gap_s=100.0)
    []
    """
    times = np.asarray(times, dtype=np.float64)
    limit = _gap_limit(times, max_gap_s)
    return [Gap(int(i) + 1, float(times[i]), float(times[i + 1])) for i in np.flatnonzero(np.diff(times) > limit)]


def segment_slices(times, max_gap_s: float | None = None) -> list[slice]:
    """The readings between gaps as slices ``[start, stop)``, in order, covering every reading.

    A learner starts a new episode at each slice's ``start``: the reading there has no
    predecessor to bootstrap a transition from. Per reading, the same test is
    ``t - previous_t > max_gap_s``.

    Examples
    --------
    >>> segment_slices([0.0, 1.0, 2.0, 60.0, 61.0])
    [slice(0, 3, None), slice(3, 5, None)]
    """
    times = np.asarray(times, dtype=np.float64)
    starts = [0] + [gap.index for gap in find_gaps(times, max_gap_s)]
    return [slice(start, stop) for start, stop in zip(starts, starts[1:] + [len(times)])]


def split_at_gaps(stream: SensorStream, max_gap_s: float | None = None) -> list[SensorStream]:
    """The stream cut at its gaps (:func:`find_gaps`): one stream per stretch between gaps,
    times unchanged, periods re-indexed onto each (and clipped to it). Nothing is filled in
    across a gap.

    Examples
    --------
    >>> s = SensorStream(np.arange(5.0)[:, None], [0.0, 1.0, 2.0, 60.0, 61.0], ("a",))
    >>> [part.times.tolist() for part in split_at_gaps(s)]
    [[0.0, 1.0, 2.0], [60.0, 61.0]]
    """
    return [stream.select(np.arange(part.start, part.stop)) for part in segment_slices(stream.times, max_gap_s)]


# ---------------------------------------------------------------------------- missing values
class MissingValueHold:
    """The learning policy for missing values: hold each sensor's last reported value.

    A missing value (NaN) is replaced by the same sensor's last reported value; before its
    first report, by the middle of its declared range ``(low + high) / 2``. Every missing
    value is counted per sensor (``missing_counts``). A reading in which *every* sensor is
    missing carries no information: it is to be skipped (not learned, not a transition),
    and is counted in ``skipped_readings``; its values are counted as missing too.
    Holding a value is not a fault: the learner sees a sensor that did not move, for the
    few readings it is missing. Nothing is held across a time gap (:func:`find_gaps`): the
    caller calls :meth:`start_segment` at the first reading after one, and a value missing
    there is the middle of its range again, as before a first report. The state (held
    values, counts) is saveable (:meth:`state_dict`), so a restarted learner holds the same
    values.

    Parameters
    ----------
    low, high
        Per-sensor declared (or calibrated) range; its middle is held before a sensor's
        first report.
    sensor_names
        Optional names, for :meth:`missing_by_sensor`.

    Attributes
    ----------
    held
        ``(n_sensors,)``: what a missing value of each sensor becomes now.
    reported
        ``(n_sensors,)`` bool: whether the sensor has reported a value yet.
    missing_counts
        ``(n_sensors,)`` int64: missing values seen per sensor.
    skipped_readings
        Readings seen with every sensor missing.

    Examples
    --------
    >>> hold = MissingValueHold(low=[0.0, 0.0], high=[10.0, 2.0], sensor_names=["a", "b"])
    >>> filled, missing = hold.fill([3.0, np.nan])        # b has not reported: its middle
    >>> filled.tolist(), missing.tolist()
    ([3.0, 1.0], [False, True])
    >>> filled, missing = hold.fill([[np.nan, 0.5], [np.nan, np.nan], [4.0, np.nan]])
    >>> filled.tolist()                                    # a holds 3.0, b holds 0.5
    [[3.0, 0.5], [3.0, 0.5], [4.0, 0.5]]
    >>> hold.skip(missing).tolist()                        # the all-missing reading: skip it
    [False, True, False]
    >>> hold.missing_by_sensor(), hold.skipped_readings
    ({'a': 2, 'b': 3}, 1)
    >>> again = MissingValueHold.from_state_dict(hold.state_dict())
    >>> again.fill([np.nan, np.nan])[0].tolist(), again.skipped_readings
    ([4.0, 0.5], 2)
    >>> again.start_segment()                              # after a time gap
    >>> again.fill([np.nan, 1.5])[0].tolist()
    [5.0, 1.5]
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], sensor_names: Sequence[str] | None = None):
        low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        if low.shape != high.shape or low.ndim != 1:
            raise ValueError("low and high must be 1-D arrays of the same length")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError("low and high must be finite")
        self.low, self.high = low.copy(), high.copy()
        self.sensor_names = tuple(sensor_names) if sensor_names is not None else None
        if self.sensor_names is not None and len(self.sensor_names) != low.size:
            raise ValueError(f"{len(self.sensor_names)} sensor names for {low.size} sensors")
        self.held = (low + high) / 2
        self.reported = np.zeros(low.shape, dtype=bool)
        self.missing_counts = np.zeros(low.shape, dtype=np.int64)
        self.skipped_readings = 0

    @property
    def n_sensors(self) -> int:
        return self.low.shape[0]

    @classmethod
    def for_stream(cls, stream: SensorStream) -> "MissingValueHold":
        """A hold whose ranges are the stream's own minima and maxima (NaN left out).

        A sensor with no value in the whole stream has no range: ``ValueError`` naming it.
        """
        present = ~np.isnan(stream.values)
        if not present.any(axis=0).all():
            empty = [name for name, any_value in zip(stream.sensor_names, present.any(axis=0)) if not any_value]
            raise ValueError(f"sensor(s) {', '.join(map(repr, empty[:5]))} have no value in the recording: no "
                             "range to hold a missing value in; leave them out (--ignore)")
        return cls(np.nanmin(stream.values, axis=0), np.nanmax(stream.values, axis=0), stream.sensor_names)

    def fill(self, values) -> tuple[np.ndarray, np.ndarray]:
        """Fill one reading ``(n_sensors,)`` or a batch ``(steps, n_sensors)``, in time order.

        Returns ``(filled, missing_mask)``: the readings with each NaN replaced by its
        sensor's held value (within a batch, the last value reported before it), and where
        they were missing. Rows of ``missing_mask`` that are all true are readings to skip
        (:meth:`skip`); they are filled too, so that nothing downstream sees NaN.
        """
        values = np.asarray(values, dtype=np.float64)
        if values.shape[-1] != self.n_sensors or values.ndim not in (1, 2):
            raise ValueError(f"expected {self.n_sensors} sensors, got shape {values.shape}")
        if values.ndim == 1:
            return self._fill_one(values)
        batch = values.reshape(-1, self.n_sensors)
        missing = np.isnan(batch)
        # Forward fill: each value's source row is the last row at or before it with a value,
        # row 0 being the values held so far.
        stacked = np.vstack([self.held[None, :], batch])
        source = np.where(np.vstack([np.ones((1, self.n_sensors), dtype=bool), ~missing]),
                          np.arange(stacked.shape[0])[:, None], 0)
        np.maximum.accumulate(source, axis=0, out=source)
        filled = stacked[source, np.arange(self.n_sensors)][1:]
        if filled.shape[0]:
            self.held = filled[-1].copy()
        self.reported |= (~missing).any(axis=0)
        self.missing_counts += missing.sum(axis=0)
        self.skipped_readings += int(missing.all(axis=1).sum())
        return filled.reshape(values.shape), missing.reshape(values.shape)

    def _fill_one(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`fill` of one reading (what a learner does at every reading): the batch's
        forward fill with one row is "the value, or the held one where it is missing", without
        the stacking and the accumulation (the same result; tested against the batch)."""
        missing = np.isnan(values)
        filled = np.where(missing, self.held, values)
        self.held = filled.copy()
        self.reported |= ~missing
        self.missing_counts += missing
        self.skipped_readings += int(missing.all())
        return filled, missing

    def start_segment(self) -> None:
        """The next reading follows a time gap: hold nothing from before it (each sensor's
        held value is the middle of its range until it reports again; counts are kept)."""
        self.held = (self.low + self.high) / 2

    @staticmethod
    def skip(missing_mask: np.ndarray) -> np.ndarray | bool:
        """Which readings to skip: those with every sensor missing (a bool per reading)."""
        return np.asarray(missing_mask).all(axis=-1)

    def missing_by_sensor(self) -> dict[str, int]:
        """The sensors with missing values and how many, by name (or index)."""
        names = self.sensor_names or tuple(str(i) for i in range(self.n_sensors))
        return {name: int(count) for name, count in zip(names, self.missing_counts) if count}

    def state_dict(self) -> dict:
        """Plain-Python state (JSON-serialisable)."""
        return {"low": self.low.tolist(), "high": self.high.tolist(),
                "sensor_names": list(self.sensor_names) if self.sensor_names is not None else None,
                "held": self.held.tolist(), "reported": self.reported.tolist(),
                "missing_counts": self.missing_counts.tolist(), "skipped_readings": self.skipped_readings}

    @classmethod
    def from_state_dict(cls, state: dict) -> "MissingValueHold":
        """Rebuild a hold saved with :meth:`state_dict`."""
        hold = cls(state["low"], state["high"], state.get("sensor_names"))
        hold.held = np.asarray(state["held"], dtype=np.float64)
        hold.reported = np.asarray(state["reported"], dtype=bool)
        hold.missing_counts = np.asarray(state["missing_counts"], dtype=np.int64)
        hold.skipped_readings = int(state["skipped_readings"])
        return hold


def fill_missing(stream: SensorStream, hold: MissingValueHold | None = None,
                 max_gap_s: float | None = None) -> tuple[SensorStream, MissingValueHold]:
    """A whole recording through :class:`MissingValueHold`: ``(filled stream, hold)``.

    The readings with every sensor missing are dropped (their times with them; periods
    re-indexed); the hold's counts say how many values and readings there were. At each
    gap (:func:`segment_slices` with ``max_gap_s``) the hold starts a new segment.
    ``hold``: default :meth:`MissingValueHold.for_stream` (the recording's own ranges).

    Examples
    --------
    >>> s = SensorStream([[1.0, np.nan], [np.nan, np.nan], [np.nan, 4.0]], [0.0, 1.0, 2.0], ("a", "b"))
    >>> filled, hold = fill_missing(s)
    >>> filled.values.tolist(), filled.times.tolist(), hold.missing_by_sensor(), hold.skipped_readings
    ([[1.0, 4.0], [1.0, 4.0]], [0.0, 2.0], {'a': 2, 'b': 2}, 1)
    """
    hold = MissingValueHold.for_stream(stream) if hold is None else hold
    filled, missing = np.empty_like(stream.values), np.empty(stream.values.shape, dtype=bool)
    for index, part in enumerate(segment_slices(stream.times, max_gap_s) if stream.n_steps > 1 else [slice(0, 1)]):
        if index:
            hold.start_segment()
        filled[part], missing[part] = hold.fill(stream.values[part])
    keep = ~hold.skip(missing)
    return stream.with_values(filled).select(keep), hold


# ---------------------------------------------------------------------------- command line
def _separator_flag(text: str) -> str:
    return {"\\t": "\t", "tab": "\t", "semicolon": ";", "comma": ","}.get(text, text)


def add_dialect_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the CSV dialect flags (:class:`CsvDialect`'s fields) to a command's parser.

    Examples
    --------
    >>> parser = argparse.ArgumentParser()
    >>> add_dialect_arguments(parser)
    >>> args = parser.parse_args(["--separator", ";", "--decimal", ",", "--time-column", "Timestamp",
    ...                           "--time-format", "iso", "--ignore", "Num,cycle", "--ignore", "grip_lost"])
    >>> dialect_from_args(args).ignore
    ('Num', 'cycle', 'grip_lost')
    >>> dialect_from_args(parser.parse_args(["--time-column", "none", "--step", "0.5"])).time_column
    """
    group = parser.add_argument_group("CSV dialect (how the recordings are written)")
    group.add_argument("--separator", type=_separator_flag, default=",",
                       help="field separator: ',' (default), ';' or a tab ('\\t' or tab)")
    group.add_argument("--decimal", choices=(".", ","), default=".", help="decimal mark (default '.')")
    group.add_argument("--time-column", default="t", metavar="NAME",
                       help="the time column (default t); none: the file has none (then --step)")
    group.add_argument("--time-format", default="seconds", metavar="FORMAT",
                       help="seconds (default), iso (ISO 8601 timestamps) or a strptime pattern such as "
                            "'%%d/%%m/%%Y %%H:%%M:%%S'; timestamps become seconds since the first row")
    group.add_argument("--ignore", action="append", default=[], metavar="NAMES",
                       help="columns to leave out (labels, row numbers): comma-separated, repeatable")
    group.add_argument("--step", type=float, default=None, metavar="SECONDS",
                       help="the sample period when the file has no time column (required then: no default)")


def dialect_from_args(args: argparse.Namespace) -> CsvDialect:
    """The :class:`CsvDialect` of the flags of :func:`add_dialect_arguments` (``ValueError``
    for a refused combination, e.g. decimal ',' with separator ',')."""
    ignore = tuple(name.strip() for value in args.ignore for name in value.split(",") if name.strip())
    time_column = None if args.time_column.strip().lower() == "none" else args.time_column
    return CsvDialect(separator=args.separator, decimal=args.decimal, time_column=time_column,
                      time_format=args.time_format, ignore=ignore, step_s=args.step)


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
