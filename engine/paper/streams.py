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

import numpy as np

from collections import namedtuple

from engine.datasets import MinMaxNormaliser, Period, SensorStream, fill_missing, read_csv
from engine.faults import Broken, Stuck
from engine.mpl import SENSOR_GROUPS, SENSOR_NAMES, STEP_SECONDS, MPLSession, session_periods

__all__ = ["load_stream", "healthy_source", "stream_ranges", "clipped_counts", "elbow_indices", "snapshot_steps",
           "SNAPSHOT_LABELS", "NORMALISATIONS", "FAULTS", "RELATIVE_STUCK_LEVEL"]

#: The coder's normalisations (see the module docstring); the first is the default.
NORMALISATIONS = ("healthy-range", "per-stream")
#: The faults, as a source names them.
FAULTS = ("stuck", "broken", "stuck-relative")
#: ``"stuck-relative"``: where in its healthy range a stuck sensor reads (its noise: Stuck's
#: ``default_std_fraction`` of the range, 0.5 %).
RELATIVE_STUCK_LEVEL = 0.5

_Range = namedtuple("_Range", "name low high")

#: What each of :func:`snapshot_steps`' four steps is.
SNAPSHOT_LABELS = ("initialisation", "after movement 1", "after movement 2", "end")


def load_stream(source: dict) -> SensorStream:
    """The healthy or faulty stream of one run, from its source description."""
    if source["kind"] == "csv":
        stream = read_csv(source["path"])
        if stream.missing_counts().any():  # min, max and learning need every value
            stream, _ = fill_missing(stream)
        if not stream.periods:
            stream.periods = _default_periods(stream)
    else:
        stream = MPLSession(duration_s=source["duration_s"], step_s=source["step_s"], seed=source["seed"]).generate()
    fault = source.get("fault")
    if fault:
        elbow = elbow_indices(stream.sensor_names)
        if fault == "stuck-relative":
            ranges = [_Range(name, low, high) for name, low, high
                      in zip(stream.sensor_names, stream.values.min(axis=0), stream.values.max(axis=0))]
            injected = Stuck.relative_to_range(elbow, start=0, level=RELATIVE_STUCK_LEVEL, seed=source["seed"],
                                               specs=ranges, groups={})
        else:
            injected = {"stuck": Stuck, "broken": Broken}[fault](elbow, start=0, seed=source["seed"])
        stream = stream.with_values(injected.apply(stream.values))
    return stream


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
    """The paper's schedule where the recording has its step length, else thirds."""
    step = float(np.median(np.diff(stream.times))) if stream.n_steps > 1 else STEP_SECONDS
    periods = session_periods(stream.n_steps, step)
    if len(periods) >= 4:
        return periods
    third = stream.n_steps // 3
    return [Period("part 1", 0, third), Period("part 2", third, 2 * third), Period("part 3", 2 * third, stream.n_steps)]


def elbow_indices(sensor_names) -> list[int]:
    """The elbow sensors by MPL name, or the first four columns of other data."""
    names = list(sensor_names)
    elbow = [SENSOR_NAMES[i] for i in SENSOR_GROUPS["elbow"]]
    if all(name in names for name in elbow):
        return [names.index(name) for name in elbow]
    return list(range(min(4, len(names))))


def snapshot_steps(stream: SensorStream) -> list[int]:
    """Steps (number of updates done) of the four step-size snapshots."""
    names = {period.name: period for period in stream.periods}
    ends = [names[f"movement {k}"].stop if f"movement {k}" in names else stream.n_steps * k // 3 for k in (1, 2)]
    return [0, *ends, stream.n_steps - 1]
