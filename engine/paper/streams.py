"""The streams of the reproduction: the simulated session (or a CSV), its faults, periods and snapshots.

A run's stream is described by a plain dict (its *source*), so that a worker process can
rebuild it and a run's cache key can hash it: ``{"kind": "mpl", "duration_s", "step_s",
"seed", "fault"}`` or ``{"kind": "csv", "path", "seed", "fault"}`` (a CSV in the default
dialect, :class:`engine.datasets.CsvDialect`: ``hordewatch reproduce`` converts another one;
missing values are held at the sensor's last value and readings with none dropped,
:func:`engine.datasets.fill_missing`), with ``fault`` one of
None, ``"stuck"`` (the paper's ``N(1, 0.5)``), ``"broken"`` (``N(0, 10)``) and
``"stuck-relative"`` (a nearly constant reading: the middle of each sensor's healthy range,
noise 0.5 % of it; :meth:`engine.faults.Stuck.relative_to_range`) on the four elbow sensors
from the first step.

Normalisation (``source["normalisation"]``, see :func:`stream_ranges`): the ranges the coder's
normaliser maps into [0, 1), readings outside them clipped (and counted:
:func:`clipped_counts`):

- ``"healthy-range"`` (the default of ``hordewatch reproduce``): fixed ranges, each sensor's
  minimum and maximum over the *healthy* session of the same seed, as a deployed system
  calibrated on a healthy recording normalises (the service: declared ranges, clipped). A
  healthy stream's own ranges are these, so its runs are the same under both.
- ``"per-stream"``: each stream over its own minima and maxima, faulty values included
  (the reproduction before issue 16). With the paper's faults that maps ``N(1, 0.5)`` and
  ``N(0, 10)`` of the same seed onto the same inputs (to rounding, 1e-16: the same features).

(The service normalises with the declared ranges of :data:`engine.mpl.MPL_SENSORS`; the
reproduction takes the healthy session's, which are narrower, so that a healthy run is the
same under both options and only the faulty streams differ.)

Recorded data (``"kind": "csv"``) is not the MPL, and nothing here assumes it is:

- **The fault group** (:func:`fault_group`): the sensors the faults go into, the paper's
  elbow. On the MPL (its sensor names) the four elbow sensors; on a Universal Robots arm
  (``Current_J<k>``, ``Speed_J<k>``, ``Temperature_J<k>``, as the UR3 CobotOps recording
  names them) joint J2, which is a UR arm's elbow: its current (the analogue of the elbow's
  load), speed (velocity) and temperature (a UR controller reports no joint position in this
  recording); ``source["fault_sensors"]`` (``hordewatch reproduce --fault-sensors``) names
  them explicitly; otherwise the first four columns, and the report says so.
- **Gaps** (:func:`recording_gaps`): a time step over :data:`engine.datasets.GAP_FACTOR`
  sample periods (``engine.datasets.find_gaps``: 31 s and 5 h 14 min in the UR3 file) starts
  a new episode in every run's pipeline (``max_gap_s``, invariant 6 of
  :mod:`engine.pipeline`), and the true returns are computed per stretch between gaps
  (:func:`segment_returns`): no transition, trace or return crosses a gap, and nothing is filled
  in (a 5-hour gap is not 5 hours of a robot holding still). Missing values are held per
  stretch (``fill_missing`` starts a new segment at each gap).
- **Periods and snapshots** in the recording's own terms: the stretches between its gaps
  (named with their device time), not the MPL's 5-minute rest/movement schedule, which only
  a recording with the MPL's sensor names and no gaps keeps; snapshots at a third and two
  thirds of the readings (:func:`snapshot_labels`).
- **Units** from the UR names (A, rad/s, °C: :func:`recording_units`).
- ``source["min_step_s"]`` (``--tiny`` on a recording: the coarse step of the simulated
  ``--tiny``, in seconds): readings are thinned so that kept ones are at least that far apart
  in device time (:func:`thin_to_step`).

A source without the key is normalised per stream: so the cache keys of healthy runs and
of per-stream fault runs are those of before the option existed (a ``"healthy-range"``
healthy source carries no key either, its ranges being its own).

Examples
--------
>>> stream = load_stream({"kind": "mpl", "duration_s": 60.0, "step_s": 0.265, "seed": 1, "fault": "stuck"})
>>> elbow_indices(stream.sensor_names), snapshot_steps(stream)
([12, 13, 14, 15], [0, 75, 150, 225])

Stuck and broken are the same coder input per stream (to rounding: the active features
are the same), and different ones with fixed ranges:

>>> def inputs(fault, normalisation):
...     source = {"kind": "mpl", "duration_s": 60.0, "step_s": 0.265, "seed": 1, "fault": fault,
...               "normalisation": normalisation}
...     stream = load_stream(source)
...     low, high = stream_ranges(source, stream)
...     return MinMaxNormaliser.from_ranges(low, high).transform(stream.values, count_clipped=False)
>>> float(abs(inputs("stuck", "per-stream") - inputs("broken", "per-stream")).max()) < 1e-12
True
>>> float(abs(inputs("stuck", "healthy-range") - inputs("broken", "healthy-range")).max()) > 0.5
True
"""

from __future__ import annotations

import math

import numpy as np

from collections import namedtuple

import re

from engine.datasets import (MinMaxNormaliser, Period, SensorStream, default_max_gap_s, fill_missing, find_gaps,
                             read_csv, segment_slices)
from engine.evaluation import discounted_returns
from engine.faults import Broken, Stuck
from engine.mpl import SENSOR_GROUPS, SENSOR_NAMES, STEP_SECONDS, MPLSession, session_periods

__all__ = ["load_stream", "healthy_source", "stream_ranges", "clipped_counts", "elbow_indices", "fault_indices",
           "fault_group", "snapshot_steps", "snapshot_labels", "recording_gaps", "gap_limit_s", "segment_returns",
           "recording_units", "thin_to_step", "SNAPSHOT_LABELS", "NORMALISATIONS", "FAULTS", "RELATIVE_STUCK_LEVEL"]

#: The coder's normalisations (see the module docstring); the first is the default.
NORMALISATIONS = ("healthy-range", "per-stream")
#: The faults, as a source names them.
FAULTS = ("stuck", "broken", "stuck-relative")
#: ``"stuck-relative"``: where in its healthy range a stuck sensor reads (its noise: Stuck's
#: ``default_std_fraction`` of the range, 0.5 %).
RELATIVE_STUCK_LEVEL = 0.5

_Range = namedtuple("_Range", "name low high")

#: What each of :func:`snapshot_steps`' four steps is, on the MPL's schedule (:func:`snapshot_labels`).
SNAPSHOT_LABELS = ("initialisation", "after movement 1", "after movement 2", "end")
#: The same, on a recording without the MPL's schedule.
RECORDING_SNAPSHOT_LABELS = ("initialisation", "after a third of the readings", "after two thirds", "end")
#: A Universal Robots arm's joints (the UR3 CobotOps names: ``Current_J2``, ``Speed_J2``, ``Temperature_J2``).
UR_JOINTS = ("base", "shoulder", "elbow", "wrist 1", "wrist 2", "wrist 3")
_UR_NAME = re.compile(r"^(Current|Speed|Temperature)_[JT]([0-5])$")
#: The UR joint standing in for the MPL's elbow: joint 2 is a UR arm's elbow.
UR_ELBOW_JOINT = 2


def load_stream(source: dict) -> SensorStream:
    """The healthy or faulty stream of one run, from its source description."""
    if source["kind"] == "csv":
        stream = read_csv(source["path"])
        if stream.missing_counts().any():  # min, max and learning need every value; held per stretch between gaps
            stream, _ = fill_missing(stream)
        if source.get("min_step_s"):
            stream = thin_to_step(stream, source["min_step_s"])
        if stream.units is None:
            stream.units = recording_units(stream.sensor_names)
        if not stream.periods:
            stream.periods = _default_periods(stream)
    else:
        stream = MPLSession(duration_s=source["duration_s"], step_s=source["step_s"], seed=source["seed"]).generate()
    fault = source.get("fault")
    if fault:
        elbow = fault_indices(source, stream.sensor_names)
        if fault == "stuck-relative":
            ranges = [_Range(name, low, high) for name, low, high
                      in zip(stream.sensor_names, stream.values.min(axis=0), stream.values.max(axis=0))]
            injected = Stuck.relative_to_range(elbow, start=0, level=RELATIVE_STUCK_LEVEL, seed=source["seed"],
                                               specs=ranges, groups={})
        else:
            injected = {"stuck": Stuck, "broken": Broken}[fault](elbow, start=0, seed=source["seed"])
        stream = stream.with_values(injected.apply(stream.values))
    return stream


def thin_to_step(stream: SensorStream, min_step_s: float) -> SensorStream:
    """The readings at least ``min_step_s`` seconds of device time after the previous kept one (the first kept).

    Examples
    --------
    >>> s = SensorStream(np.arange(8.0)[:, None], [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 100.0, 101.0], ("a",))
    >>> thin_to_step(s, 2.5).times.tolist()
    [0.0, 3.0, 100.0]
    """
    keep, last = [], -math.inf
    for i, t in enumerate(stream.times):
        if t - last >= min_step_s - 1e-9:
            keep.append(i)
            last = t
    return stream.select(np.array(keep, dtype=np.int64))


def recording_units(sensor_names) -> tuple[str, ...] | None:
    """Units of a UR arm's sensors by name (``Current_*``, ``Tool_current``: A; ``Speed_*``: rad/s;
    ``Temperature_*``: °C); None if a name is not one of them.

    >>> recording_units(["Current_J0", "Speed_J2", "Temperature_T0", "Tool_current"])
    ('A', 'rad/s', '°C', 'A')
    >>> recording_units(["a"]) is None
    True
    """
    units = []
    for name in sensor_names:
        if name.startswith("Current_") or name == "Tool_current":
            units.append("A")
        elif name.startswith("Speed_"):
            units.append("rad/s")
        elif name.startswith("Temperature_"):
            units.append("°C")
        else:
            return None
    return tuple(units)


def gap_limit_s(source: dict, stream: SensorStream) -> float | None:
    """The gap limit of a source's runs: None for the simulated session (no gaps, no episodes: the
    runs of before), :func:`engine.datasets.default_max_gap_s` (10 sample periods) for a recording."""
    if source["kind"] != "csv" or stream.n_steps < 2:
        return None
    return default_max_gap_s(stream.times)


def recording_gaps(source: dict, stream: SensorStream) -> list:
    """The gaps at which the runs start a new episode (:func:`gap_limit_s`; none for the simulated session)."""
    limit = gap_limit_s(source, stream)
    return [] if limit is None else find_gaps(stream.times, limit)


def segment_returns(source: dict, stream: SensorStream, gamma: float, cumulants: np.ndarray | None = None) -> np.ndarray:
    """True discounted returns, each stretch between gaps on its own (a return never crosses a gap:
    the last reading before a gap has return 0, as the last reading of the stream does).

    >>> s = SensorStream(np.ones((5, 1)), [0.0, 1.0, 2.0, 60.0, 61.0], ("a",))
    >>> segment_returns({"kind": "csv"}, s, 0.5).ravel().tolist()
    [1.5, 1.0, 0.0, 1.0, 0.0]
    """
    values = stream.values if cumulants is None else cumulants
    limit = gap_limit_s(source, stream)
    if limit is None:
        return discounted_returns(values, gamma)
    returns = np.empty_like(np.asarray(values, dtype=np.float64))
    for part in segment_slices(stream.times, limit):
        returns[part] = discounted_returns(values[part], gamma)
    return returns


def healthy_source(source: dict) -> dict:
    """The source of the same session without its fault (the normalisation key dropped)."""
    return {k: v for k, v in source.items() if k != "normalisation"} | {"fault": None}


def stream_ranges(source: dict, stream: SensorStream | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ``(low, high)`` the coder's normaliser uses for this source's stream (see the module).

    ``stream``: the source's stream if already loaded (per-stream ranges are its own).
    """
    normalisation = source.get("normalisation", "per-stream")
    if normalisation == "per-stream":
        stream = load_stream(source) if stream is None else stream
        return stream.values.min(axis=0), stream.values.max(axis=0)
    if normalisation == "healthy-range":
        healthy = load_stream(healthy_source(source)) if source.get("fault") or stream is None else stream
        return healthy.values.min(axis=0), healthy.values.max(axis=0)
    raise ValueError(f"unknown normalisation {normalisation!r}; one of {NORMALISATIONS}")


def clipped_counts(source: dict) -> np.ndarray:
    """Per sensor, how many of the stream's readings fall outside its normalisation range (clipped)."""
    stream = load_stream(source)
    normaliser = MinMaxNormaliser.from_ranges(*stream_ranges(source, stream))
    normaliser.transform(stream.values)
    return normaliser.clipped_counts


def _default_periods(stream: SensorStream) -> list[Period]:
    """A recording's periods: the MPL's rest/movement schedule only for a recording of the MPL (its sensor
    names, no gaps); otherwise the stretches between its gaps, named with their device time (thirds of the
    readings if it has none)."""
    step = float(np.median(np.diff(stream.times))) if stream.n_steps > 1 else STEP_SECONDS
    gaps = find_gaps(stream.times) if stream.n_steps > 1 else []
    if tuple(stream.sensor_names) == SENSOR_NAMES and not gaps:
        periods = session_periods(stream.n_steps, step)
        if len(periods) >= 4:
            return periods
    if gaps:
        periods = []
        for k, part in enumerate(segment_slices(stream.times), 1):
            t0, t1 = stream.times[part.start] - stream.times[0], stream.times[part.stop - 1] - stream.times[0]
            periods.append(Period(f"stretch {k} ({_clock(t0)}-{_clock(t1)})", part.start, part.stop))
        return periods
    third = stream.n_steps // 3
    return [Period("part 1", 0, third), Period("part 2", third, 2 * third), Period("part 3", 2 * third, stream.n_steps)]


def _clock(seconds: float) -> str:
    """Device time since the first reading as ``h:mm``."""
    minutes = int(round(seconds / 60.0))
    return f"{minutes // 60}:{minutes % 60:02d}"


def fault_group(sensor_names, requested=None) -> dict:
    """The sensors the paper's faults go into (its elbow): ``{"label", "indices", "names", "how"}``.

    ``requested``: sensor names given explicitly (``--fault-sensors``); else the MPL's elbow (by its
    sensor names), a Universal Robots arm's joint J2 (its elbow: current, speed, temperature), or
    the first four columns (said so in ``how``).

    >>> fault_group(["Current_J1", "Current_J2", "Temperature_J2", "Speed_J2", "x"])["names"]
    ['Current_J2', 'Speed_J2', 'Temperature_J2']
    >>> fault_group(SENSOR_NAMES)["indices"], fault_group(["a", "b"], ["b"])["indices"]
    ([12, 13, 14, 15], [1])
    """
    names = list(sensor_names)
    if requested:
        unknown = [name for name in requested if name not in names]
        if unknown:
            raise ValueError(f"--fault-sensors: no sensor named {', '.join(map(repr, unknown))}; the sensors are "
                             f"{', '.join(names)}")
        indices = [names.index(name) for name in requested]
        return {"label": "the given sensors", "indices": indices, "names": [names[i] for i in indices],
                "how": "named with --fault-sensors"}
    elbow = [SENSOR_NAMES[i] for i in SENSOR_GROUPS["elbow"]]
    if all(name in names for name in elbow):
        indices = [names.index(name) for name in elbow]
        return {"label": "elbow", "indices": indices, "names": elbow,
                "how": "the MPL's elbow (engine.mpl.SENSOR_GROUPS['elbow']: position, velocity, load, temperature), "
                       "as in the paper"}
    joint = {}
    for i, name in enumerate(names):
        match = _UR_NAME.match(name)
        if match and int(match.group(2)) == UR_ELBOW_JOINT:
            joint[match.group(1)] = i
    if len(joint) == 3:
        indices = [joint["Current"], joint["Speed"], joint["Temperature"]]
        return {"label": f"elbow (J{UR_ELBOW_JOINT})", "indices": indices, "names": [names[i] for i in indices],
                "how": f"a Universal Robots arm's joint J{UR_ELBOW_JOINT} is its elbow, the joint the paper breaks on "
                       "the MPL: its motor current (the analogue of the MPL elbow's load), speed (velocity) and "
                       "temperature; the recording has no joint position, so three sensors where the MPL's elbow has four"}
    indices = list(range(min(4, len(names))))
    return {"label": "first four columns", "indices": indices, "names": [names[i] for i in indices],
            "how": "no joint group recognised in the sensor names: the first four columns (name the sensors with "
                   "--fault-sensors)"}


def fault_indices(source: dict, sensor_names) -> list[int]:
    """The fault group's columns for a run's source (``source["fault_sensors"]`` if given, see :func:`fault_group`)."""
    return fault_group(sensor_names, source.get("fault_sensors"))["indices"]


def elbow_indices(sensor_names) -> list[int]:
    """The fault group's columns by sensor names alone (see :func:`fault_group`)."""
    return fault_group(sensor_names)["indices"]


def snapshot_steps(stream: SensorStream) -> list[int]:
    """Steps (number of updates done) of the four step-size snapshots (:func:`snapshot_labels`)."""
    names = {period.name: period for period in stream.periods}
    ends = [names[f"movement {k}"].stop if f"movement {k}" in names else stream.n_steps * k // 3 for k in (1, 2)]
    return [0, *ends, stream.n_steps - 1]


def snapshot_labels(stream: SensorStream) -> tuple[str, ...]:
    """What the four snapshots of :func:`snapshot_steps` are on this stream."""
    names = {period.name for period in stream.periods}
    return SNAPSHOT_LABELS if {"movement 1", "movement 2"} <= names else RECORDING_SNAPSHOT_LABELS
