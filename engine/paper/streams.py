"""The streams of the reproduction: the simulated session (or a CSV), its faults, periods and snapshots.

A run's stream is described by a plain dict (its *source*), so that a worker process can
rebuild it and a run's cache key can hash it: ``{"kind": "mpl", "duration_s", "step_s",
"seed", "fault"}`` or ``{"kind": "csv", "path", "seed", "fault"}``, with ``fault`` one of
None, ``"stuck"`` (the paper's ``N(1, 0.5)``) and ``"broken"`` (``N(0, 10)``) on the four
elbow sensors from the first step.

Examples
--------
>>> stream = load_stream({"kind": "mpl", "duration_s": 60.0, "step_s": 0.265, "seed": 1, "fault": "stuck"})
>>> elbow_indices(stream.sensor_names), snapshot_steps(stream)
([12, 13, 14, 15], [0, 75, 150, 225])
"""

from __future__ import annotations

import numpy as np

from engine.datasets import Period, SensorStream, read_csv
from engine.faults import Broken, Stuck
from engine.mpl import SENSOR_GROUPS, SENSOR_NAMES, STEP_SECONDS, MPLSession, session_periods

__all__ = ["load_stream", "elbow_indices", "snapshot_steps", "SNAPSHOT_LABELS"]

#: What each of :func:`snapshot_steps`' four steps is.
SNAPSHOT_LABELS = ("initialisation", "after movement 1", "after movement 2", "end")


def load_stream(source: dict) -> SensorStream:
    """The healthy or faulty stream of one run, from its source description."""
    if source["kind"] == "csv":
        stream = read_csv(source["path"])
        if not stream.periods:
            stream.periods = _default_periods(stream)
    else:
        stream = MPLSession(duration_s=source["duration_s"], step_s=source["step_s"], seed=source["seed"]).generate()
    fault = source.get("fault")
    if fault:
        fault_class = {"stuck": Stuck, "broken": Broken}[fault]
        injected = fault_class(elbow_indices(stream.sensor_names), start=0, seed=source["seed"])
        stream = stream.with_values(injected.apply(stream.values))
    return stream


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
