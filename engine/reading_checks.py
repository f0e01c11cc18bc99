"""Reading-level facts a fault leaves, in device seconds, calibrated per sensor (pure numpy).

A sensor that is stuck repeats its value; one that is disconnected stops reporting; one that is
broken or clipped reads outside its range. None of these needs a model: they are facts about the
raw readings. What needs calibrating is how long is *too* long, because healthy sensors repeat
themselves too (a temperature quantised to 0.0625 degC sits on one step for a minute or more), and
healthy devices drop a reading now and then. :class:`ReadingChecks` measures, for each sensor, the
longest constant run and the longest missing stretch over the device's own healthy span, and
judges the current ones against a multiple of that.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from engine.alerting import Condition

__all__ = ["ReadingChecks", "CHECK_KINDS", "SUMMARY_ROWS"]

try:
    import numba
except ImportError:  # pragma: no cover - exercised where numba is not installed
    numba = None

#: The kinds :class:`ReadingChecks` decides on.
CHECK_KINDS = frozenset({"stuck", "missing", "out_of_range"})
#: The rows of an interval summary (:meth:`ReadingChecks.end_interval`), per sensor: the longest
#: constant run reached (s), the longest missing stretch reached (s), the value changes seen.
SUMMARY_ROWS = ("constant_s", "missing_s", "changes")


def _duration(seconds: float) -> str:
    """``40 s``, ``3.2 min``, ``1.5 h``."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _value(x: float) -> str:
    return f"{x:.4g}"


def _floats(values, n: int, name: str) -> np.ndarray:
    array = np.array(values, dtype=np.float64).reshape(-1)
    if array.shape != (n,):
        raise ValueError(f"{name} must have {n} values, got {array.size}")
    return array


def _advance(t, x, run_value, run_start, run_last, last_value, missing_since, interval):
    """One reading's update of every sensor's runs and the interval summary, in place.

    One loop over the sensors, compiled by numba where it is installed (about 20 numpy calls
    per reading before, some 60 us at 108 sensors; the same arithmetic, so the same bits) and
    run as plain Python where it is not. A NaN value: the sensor did not report.
    """
    for i in range(x.shape[0]):
        value = x[i]
        if value == value:  # reported
            if value != run_value[i]:  # a new run (NaN run_value: none yet)
                if last_value[i] == last_value[i]:
                    interval[2, i] += 1.0  # a change of value, not the first report
                run_value[i] = value
                run_start[i] = t
            run_last[i] = t
            last_value[i] = value
            missing_since[i] = math.nan
        elif missing_since[i] != missing_since[i]:
            missing_since[i] = t  # a missing stretch starts
        constant = run_last[i] - run_start[i]
        if constant == constant and constant > interval[0, i]:
            interval[0, i] = constant
        missing = t - missing_since[i]
        if missing == missing and missing > interval[1, i]:
            interval[1, i] = missing


if numba is not None:
    _advance = numba.njit(cache=True, nogil=True)(_advance)


def _encode(array: np.ndarray) -> list:
    """A float array as a JSON-safe list (NaN and infinities as None and strings)."""
    return [None if math.isnan(x) else ("inf" if x == math.inf else ("-inf" if x == -math.inf else float(x)))
            for x in np.asarray(array, dtype=np.float64).reshape(-1).tolist()]


def _decode(values) -> np.ndarray:
    return np.array([math.nan if x is None else float(x) for x in values], dtype=np.float64)


class ReadingChecks:
    """Stuck, missing and out-of-range readings per sensor, in device seconds.

    * **stuck**: a sensor's reading has been *exactly* the same value for longer than its limit,
      ``max(stuck_floor_s, stuck_factor x the longest such run while healthy)``. Exactly: a run
      continues while the raw value equals the run's first value bit for bit (a missing value
      neither breaks nor extends it). Exact equality is the right test for quantised sensors: a
      stuck one repeats its quantum, a healthy one steps between neighbouring quanta, and its
      healthy runs on one quantum (a UR3 joint temperature: 30-41 s in its first session, up to
      107 s in its second) are what the calibration measures and the floor covers. A stuck sensor
      that dithers (noise around a held value) is not "stuck" here: the TD-error residuals see its
      spread fall (``flat``).
    * **missing**: the sensor's raw reading has been NaN at every reading since the first missing
      one for longer than ``max(missing_floor_s, missing_factor x the longest such stretch while
      healthy)``.
    * **out_of_range**: the sensor's last reported raw value lies outside its registered
      ``[low, high]``. Needs no calibration: it holds from the first reading.

    A run's length is the device time from its first reading to the latest one. A new episode
    (``new_episode=True``: the pipeline's ``after_gap``, or time going backwards) starts every run
    again: a 5-hour gap is not 5 hours of a stuck robot.

    Calibration: :meth:`end_interval` closes an interval (the monitor calls it at every step-size
    snapshot) and returns its summary, per sensor, of the longest constant run and missing
    stretch reached in it and the value changes seen (:data:`SUMMARY_ROWS`). :meth:`fit` takes
    the summaries of a healthy span. A sensor whose value never changed in that span is not
    checked for stuck (it has never been seen moving: a constant there is no evidence).

    Parameters
    ----------
    sensor_names
        One per sensor (evidence names them).
    low, high
        Each sensor's registered range (the pipeline's).
    stuck_floor_s, stuck_factor
        The stuck limit's floor (s) and its factor on the longest healthy constant run.
    missing_floor_s, missing_factor
        The same for missing stretches.

    Examples
    --------
    A quantised temperature that steps every 30 s while healthy, and a current that always moves:

    >>> checks = ReadingChecks(["temperature", "current"], low=[0.0, -5.0], high=[80.0, 5.0])
    >>> rng = np.random.default_rng(0)
    >>> healthy = []
    >>> for k in range(600):   # 10 min at 1 Hz
    ...     checks.update(float(k), [30.0 + 0.0625 * (k // 30 % 2), rng.normal()])
    ...     if k % 60 == 59:
    ...         healthy.append(checks.end_interval())
    >>> checks.fit(healthy).stuck_limit_s.tolist()
    [180.0, 180.0]
    >>> for k in range(600, 900):   # the current sticks at its last value for 5 min
    ...     checks.update(float(k), [30.0 + 0.0625 * (k // 30 % 2), -0.25])
    >>> [(c.kind, c.sensors) for c in checks.conditions()]
    [('stuck', ('current',))]
    >>> checks.conditions()[0].evidence
    'current constant at -0.25 for 5.0 min (longest while healthy: 0 s; limit 3.0 min)'
    >>> checks.update(4 * 3600.0, [95.0, 0.1], new_episode=True)   # after a gap, and too hot
    >>> [(c.kind, c.sensors, c.evidence) for c in checks.conditions()]
    [('out_of_range', ('temperature',), 'temperature reads 95 outside its range [0, 80]')]
    >>> again = ReadingChecks.from_state_dict(checks.state_dict())
    >>> again.conditions() == checks.conditions()
    True

    References
    ----------
    Isermann (2006). Fault-Diagnosis Systems. Springer (limit checking and plausibility checks of
    measured signals, before model-based residuals).
    """

    PARAMETERS = ("stuck_floor_s", "stuck_factor", "missing_floor_s", "missing_factor")

    def __init__(self, sensor_names: Sequence[str], low, high, stuck_floor_s: float = 180.0,
                 stuck_factor: float = 3.0, missing_floor_s: float = 30.0, missing_factor: float = 3.0):
        self.sensor_names = tuple(str(name) for name in sensor_names)
        n = len(self.sensor_names)
        if n < 1:
            raise ValueError("ReadingChecks needs at least one sensor")
        self.low, self.high = _floats(low, n, "low"), _floats(high, n, "high")
        if not np.all(self.high > self.low):
            raise ValueError("every sensor's high must be above its low")
        for name in self.PARAMETERS:
            value = float(locals()[name])
            if not value > 0 or not math.isfinite(value):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
            setattr(self, name, value)
        self.healthy_constant_s: np.ndarray | None = None  # longest healthy runs, once fitted
        self.healthy_missing_s: np.ndarray | None = None
        self.checked: np.ndarray | None = None  # sensors the stuck check applies to
        self._start_stream()
        self._start_interval()

    @property
    def n_sensors(self) -> int:
        return len(self.sensor_names)

    # ------------------------------------------------------------------ streaming
    def _start_stream(self) -> None:
        n = self.n_sensors
        self.t: float | None = None
        self.run_value = np.full(n, np.nan)     # the value of the current constant run (NaN: none yet)
        self.run_start = np.full(n, np.nan)     # the time of its first reading
        self.run_last = np.full(n, np.nan)      # the time of its latest reading
        self.missing_since = np.full(n, np.nan)  # the time of the first missing reading (NaN: reporting)
        self.last_value = np.full(n, np.nan)    # the last reported raw value

    def _start_interval(self) -> None:
        n = self.n_sensors
        self.interval = np.zeros((len(SUMMARY_ROWS), n))

    def start_episode(self) -> None:
        """Every run starts again at the next reading (a time gap)."""
        self.run_value[:] = np.nan
        self.run_start[:] = np.nan
        self.run_last[:] = np.nan
        self.missing_since[:] = np.nan
        self.last_value[:] = np.nan

    def update(self, t: float, values, new_episode: bool = False) -> None:
        """One raw reading at device time ``t`` (NaN: the sensor did not report)."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        x = _floats(values, self.n_sensors, "values")
        if new_episode or (self.t is not None and t < self.t):
            self.start_episode()
        self.t = t
        _advance(t, x, self.run_value, self.run_start, self.run_last, self.last_value, self.missing_since,
                 self.interval)

    def constant_s(self) -> np.ndarray:
        """Each sensor's current constant run, in seconds (0 without one)."""
        return np.nan_to_num(self.run_last - self.run_start, nan=0.0)

    def missing_s(self) -> np.ndarray:
        """Each sensor's current missing stretch, in seconds (0 while reporting)."""
        if self.t is None:
            return np.zeros(self.n_sensors)
        return np.nan_to_num(self.t - self.missing_since, nan=0.0)

    def end_interval(self) -> np.ndarray:
        """The summary of the interval since the previous call (``(3, n)``, rows :data:`SUMMARY_ROWS`)."""
        summary = self.interval.copy()
        self._start_interval()
        return summary

    # ------------------------------------------------------------------ calibration
    @property
    def fitted(self) -> bool:
        return self.healthy_constant_s is not None

    def fit(self, summaries) -> "ReadingChecks":
        """Set each sensor's longest healthy constant run and missing stretch from the interval
        summaries of a healthy span (``(k, 3, n)``, at least one)."""
        summaries = np.asarray(summaries, dtype=np.float64)
        if summaries.ndim != 3 or summaries.shape[1:] != (len(SUMMARY_ROWS), self.n_sensors) or not len(summaries):
            raise ValueError(f"expected (k >= 1, {len(SUMMARY_ROWS)}, {self.n_sensors}) interval summaries, "
                             f"got shape {summaries.shape}")
        if not np.all(np.isfinite(summaries)):
            raise ValueError("interval summaries must be finite")
        self.healthy_constant_s = summaries[:, 0].max(axis=0)
        self.healthy_missing_s = summaries[:, 1].max(axis=0)
        self.checked = summaries[:, 2].sum(axis=0) > 0
        return self

    def forget(self) -> None:
        """Drop the calibration (a reset): stuck and missing are not judged until the next fit."""
        self.healthy_constant_s = self.healthy_missing_s = self.checked = None

    @property
    def stuck_limit_s(self) -> np.ndarray | None:
        """Per sensor, the constant run beyond which it is stuck (inf: not checked); None unfitted."""
        if not self.fitted:
            return None
        limit = np.maximum(self.stuck_floor_s, self.stuck_factor * self.healthy_constant_s)
        return np.where(self.checked, limit, np.inf)

    @property
    def missing_limit_s(self) -> np.ndarray | None:
        if not self.fitted:
            return None
        return np.maximum(self.missing_floor_s, self.missing_factor * self.healthy_missing_s)

    # ------------------------------------------------------------------ judging
    def conditions(self, baseline_version: int | None = None, critical_factor: float = 2.0) -> list[Condition]:
        """What holds now: stuck and missing (once fitted), out of range (always); by sensor, in
        that order. ``statistic``/``threshold``: the run and its limit (s), or the value and the
        bound it crossed. Critical at ``critical_factor`` x the limit (out of range: beyond the
        range by more than its span)."""
        out: list[Condition] = []
        names = self.sensor_names
        if self.fitted:
            constant, limit = self.constant_s(), self.stuck_limit_s
            for i in np.flatnonzero(constant > limit):
                severity = "critical" if constant[i] >= critical_factor * limit[i] else "warning"
                evidence = (f"{names[i]} constant at {_value(self.run_value[i])} for {_duration(constant[i])} "
                            f"(longest while healthy: {_duration(self.healthy_constant_s[i])}; "
                            f"limit {_duration(limit[i])})")
                out.append(Condition("stuck", (names[i],), severity, float(constant[i]), float(limit[i]),
                                     baseline_version=baseline_version, evidence=evidence))
            missing, limit = self.missing_s(), self.missing_limit_s
            for i in np.flatnonzero(missing > limit):
                severity = "critical" if missing[i] >= critical_factor * limit[i] else "warning"
                evidence = (f"{names[i]} missing for {_duration(missing[i])} (longest while healthy: "
                            f"{_duration(self.healthy_missing_s[i])}; limit {_duration(limit[i])})")
                out.append(Condition("missing", (names[i],), severity, float(missing[i]), float(limit[i]),
                                     baseline_version=baseline_version, evidence=evidence))
        value = self.last_value
        with np.errstate(invalid="ignore"):
            outside = np.flatnonzero((value < self.low) | (value > self.high))
        span = self.high - self.low
        for i in outside:
            bound = self.low[i] if value[i] < self.low[i] else self.high[i]
            severity = "critical" if abs(value[i] - bound) > span[i] else "warning"
            evidence = (f"{names[i]} reads {_value(value[i])} outside its range "
                        f"[{_value(self.low[i])}, {_value(self.high[i])}]")
            out.append(Condition("out_of_range", (names[i],), severity, float(value[i]), float(bound),
                                 baseline_version=baseline_version, evidence=evidence))
        return out

    def status(self) -> dict:
        """JSON-able: whether calibrated, and each sensor's limits (None: not checked)."""
        if not self.fitted:
            return {"calibrated": False}
        stuck, missing = self.stuck_limit_s, self.missing_limit_s
        return {"calibrated": True,
                "stuck_limit_s": {n: (float(s) if math.isfinite(s) else None) for n, s in zip(self.sensor_names, stuck)},
                "missing_limit_s": {n: float(s) for n, s in zip(self.sensor_names, missing)},
                "not_checked_for_stuck": [n for n, c in zip(self.sensor_names, self.checked) if not c]}

    # ------------------------------------------------------------------ saving
    def state_dict(self) -> dict:
        """JSON-safe (plain lists; NaN as None): parameters, calibration, runs and the open interval."""
        return {**{name: getattr(self, name) for name in self.PARAMETERS},
                "sensor_names": list(self.sensor_names), "low": _encode(self.low), "high": _encode(self.high),
                "healthy_constant_s": None if not self.fitted else _encode(self.healthy_constant_s),
                "healthy_missing_s": None if not self.fitted else _encode(self.healthy_missing_s),
                "checked": None if not self.fitted else [bool(c) for c in self.checked],
                "t": self.t, "run_value": _encode(self.run_value), "run_start": _encode(self.run_start),
                "run_last": _encode(self.run_last), "missing_since": _encode(self.missing_since),
                "last_value": _encode(self.last_value), "interval": [_encode(row) for row in self.interval]}

    def load_state_dict(self, state: dict) -> None:
        """Take the calibration, runs and open interval of a :meth:`state_dict` (this instance's
        parameters and ranges stay: a service may have changed them)."""
        if list(state["sensor_names"]) != list(self.sensor_names):
            raise ValueError("the saved checks are of other sensors")
        if state["healthy_constant_s"] is None:
            self.forget()
        else:
            self.healthy_constant_s = _decode(state["healthy_constant_s"])
            self.healthy_missing_s = _decode(state["healthy_missing_s"])
            self.checked = np.array(state["checked"], dtype=bool)
        self.t = None if state["t"] is None else float(state["t"])
        for name in ("run_value", "run_start", "run_last", "missing_since", "last_value"):
            setattr(self, name, _decode(state[name]))
        self.interval = np.array([_decode(row) for row in state["interval"]])

    @classmethod
    def from_state_dict(cls, state: dict) -> "ReadingChecks":
        checks = cls(state["sensor_names"], _decode(state["low"]), _decode(state["high"]),
                     **{name: state[name] for name in cls.PARAMETERS})
        checks.load_state_dict(state)
        return checks

    def __repr__(self) -> str:
        return f"ReadingChecks({self.n_sensors} sensors, fitted={self.fitted})"
