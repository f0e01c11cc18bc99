"""The detection benchmark's methods and their calibration.

Each method turns a run's records (:func:`bench.detection_streams.run_session`) into alert
conditions, snapshot by snapshot, for :func:`bench.detection_scoring.alert_runs`:
:class:`StepSizeMethod` (the service's baseline policy and step-size detector over the recorded
log means), :class:`VarianceMethod` (the :class:`VarianceRule` on the block log std) and
:class:`AdwinMethod` (River's ADWIN drifts). The ``calibrate_*`` functions set each method's
threshold (or ADWIN's delta) on the healthy calibration sessions.

The standard monitors of issue 12, on the raw readings: :class:`ReadingMonitorMethod` runs any
monitor with ``fit`` / ``score`` (``engine.baselines.RollingRule``, ``engine.baselines.PCAMonitor``,
or :class:`RiverDriftMonitor`, River's ADWIN or KSWIN per sensor) as a method beside the others,
fitted on each session's own first ``baseline_steps`` readings; :func:`calibrate_reading_method`
(a threshold for the same false-alarm rate) and :func:`calibrate_river` (River's parameter from a
grid) calibrate them. ``bench/detection.py`` does not run them yet (its ``METHODS``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from app.config import Settings
from app.monitoring.detection import policy_from_settings
from bench.detection_scoring import post_baseline_hours, run_method
from bench.detection_streams import BenchConfig
from engine.alerting import Condition
from engine.detection import TailCalibration, calibrate_threshold
from engine.mpl import SENSOR_NAMES


def _condition(kind: str, sensor: int, statistic: float = 1.0, threshold: float = 1.0) -> Condition:
    return Condition(kind, (SENSOR_NAMES[sensor],), "warning", float(statistic), float(threshold))


class StepSizeMethod:
    """The service's baseline policy and detector (``policy_from_settings``) over a run's
    recorded log means: what the live HordeMonitor's policy would have decided."""

    name = "step_size"

    def __init__(self, config: BenchConfig, settings: Settings):
        self.config, self.settings = config, settings

    def start(self, session):
        return policy_from_settings(list(SENSOR_NAMES), self.settings)

    def save(self, policy):
        return copy.deepcopy(policy)

    def conditions(self, policy, session, records, k, position):
        observation = policy.observe(int(records["snapshot_index"][k]), float(records["snapshot_t"][k]),
                                     records["log_means"][k])
        return None if observation.score is None else policy.conditions(observation.score)


@dataclass
class VarianceRule:
    """Per-sensor flat-line / noise rule on the block log std (see ``bench/detection.py``'s docstring)."""

    low: np.ndarray
    high: np.ndarray
    spread: np.ndarray
    threshold: float = math.inf

    @classmethod
    def fit(cls, config: BenchConfig, block_log_stds: list[np.ndarray]) -> "VarianceRule":
        pooled = np.concatenate(block_log_stds)
        low, high = np.quantile(pooled, config.variance_quantiles, axis=0)
        spread = np.maximum(high - low, 0.5)  # at least a factor of 1.6 in std
        return cls(low, high, spread)

    def statistics(self, block_log_std: np.ndarray) -> np.ndarray:
        """Signed, per sensor: positive = std below the healthy range (stuck-like, "rising")."""
        below = np.maximum(self.low - block_log_std, 0.0)
        above = np.maximum(block_log_std - self.high, 0.0)
        return (below - above) / self.spread

    def conditions(self, block_log_std: np.ndarray) -> list[Condition]:
        stats = self.statistics(block_log_std)
        return ([_condition("rising", i, stats[i], self.threshold) for i in np.flatnonzero(stats >= self.threshold)]
                + [_condition("falling", i, stats[i], self.threshold)
                   for i in np.flatnonzero(-stats >= self.threshold)])


class VarianceMethod:
    name = "variance"

    def __init__(self, config: BenchConfig, rule: VarianceRule):
        self.config, self.rule = config, rule

    def start(self, session):
        return None

    def save(self, state):
        return None

    def conditions(self, state, session, records, k, position):
        if records["snapshot_index"][k] < self.config.baseline_steps:
            return None
        return self.rule.conditions(records["block_log_std"][k])


def adwin_conditions_by_snapshot(events: np.ndarray, delta_index: int, snapshot_index: np.ndarray,
                                 after: int = -1) -> list[list[Condition]]:
    """Per snapshot, the ADWIN drifts (of one delta) since the previous snapshot, as conditions.

    ``after``: only events at reading index > after count for the first snapshot's interval
    (the events of the interval before a branch belong to the branch's first snapshot).
    """
    chosen = events[events[:, 1] == delta_index] if len(events) else events
    out = []
    previous = after
    for index in snapshot_index:
        mask = (chosen[:, 0] > previous) & (chosen[:, 0] <= index) if len(chosen) else np.zeros(0, bool)
        kinds = {}
        for _, _, sensor, direction in chosen[mask]:
            kinds[int(sensor)] = "rising" if direction < 0 else "falling"
        out.append([_condition(kind, sensor) for sensor, kind in sorted(kinds.items())])
        previous = index
    return out


class AdwinMethod:
    name = "adwin"

    def __init__(self, config: BenchConfig, delta_index: int):
        self.config, self.delta_index = config, delta_index

    def start(self, session):
        healthy = session["healthy"]
        return adwin_conditions_by_snapshot(healthy["adwin_events"], self.delta_index, healthy["snapshot_index"])

    def save(self, state):
        return state

    def conditions(self, state, session, records, k, position):
        if records is session["healthy"]:
            by_snapshot = state
        else:
            if k == 0:
                # Healthy drifts between the last snapshot before onset and onset, then the branch's.
                healthy = session["healthy"]
                before = int(healthy["snapshot_index"][position - 1]) if position > 0 else -1
                events = healthy["adwin_events"]
                events = events[events[:, 0] < records["fault"]["onset"]] if len(events) else events
                merged = np.concatenate([events, records["adwin_events"]]) if len(events) else records["adwin_events"]
                self._branch = adwin_conditions_by_snapshot(merged, self.delta_index, records["snapshot_index"],
                                                            before)
            by_snapshot = self._branch
        if records["snapshot_index"][k] < self.config.baseline_steps:
            return None
        return by_snapshot[k]


def step_size_device_statistics(config: BenchConfig, session: dict, window: int) -> np.ndarray:
    """The device statistic at every scored snapshot of a healthy run, under window ``window``."""
    policy = policy_from_settings(list(SENSOR_NAMES), config.settings(window=window))
    healthy = session["healthy"]
    stats = []
    for index, t, log_means in zip(healthy["snapshot_index"], healthy["snapshot_t"], healthy["log_means"]):
        score = policy.observe(int(index), float(t), log_means).score
        if score is not None:
            stats.append(score.device_statistic)
    return np.asarray(stats)


def calibrate_step_size(config, calibration, window) -> TailCalibration:
    runs = [step_size_device_statistics(config, session, window) for session in calibration]
    hours = sum(post_baseline_hours(config, session) for session in calibration)
    return calibrate_threshold(runs, hours=hours, false_alarms_per_hour=config.false_alarms_per_hour)


def calibrate_variance(config, calibration):
    blocks = []
    for session in calibration:
        healthy = session["healthy"]
        blocks.append(healthy["block_log_std"][healthy["snapshot_index"] > config.baseline_steps])
    rule = VarianceRule.fit(config, blocks)
    runs = [np.abs(np.array([rule.statistics(b) for b in run])).max(axis=1) for run in blocks]
    hours = sum(post_baseline_hours(config, session) for session in calibration)
    tail = calibrate_threshold(runs, hours=hours, false_alarms_per_hour=config.false_alarms_per_hour)
    rule.threshold = max(tail.threshold, 1e-9)
    return rule, tail


def calibrate_adwin(config, calibration):
    """The largest delta (most sensitive) whose calibration alerts stay within the target."""
    grid = []
    for d, delta in enumerate(config.adwin_deltas):
        summary = run_method(config, calibration, AdwinMethod(config, d))["healthy"]
        grid.append({"delta": delta, "false_alarms": summary["false_alarms"], "per_hour": summary["per_hour"]})
    meeting = [d for d, row in enumerate(grid) if row["per_hour"] <= config.false_alarms_per_hour]
    if meeting:
        chosen, reached = max(meeting, key=lambda d: config.adwin_deltas[d]), True
    else:
        chosen, reached = min(range(len(grid)), key=lambda d: (grid[d]["per_hour"], config.adwin_deltas[d])), False
    return chosen, {"delta": config.adwin_deltas[chosen], "target_reached": reached, "grid": grid}


# ---------------------------------------------------------------------------- raw-reading baselines
# The standard monitors of issue 12 on the raw readings (not the pipeline's normalised ones):
# engine.baselines' RollingRule and PCAMonitor (numpy) and River's ADWIN and KSWIN per sensor
# (RiverDriftMonitor, here because the engine imports only numpy). ReadingMonitorMethod runs any
# of them as a benchmark method beside the step-size detector: fitted on each session's own
# first baseline_steps readings (the readings the Horde's baseline sees), thresholded at a
# level calibrated on the calibration sessions for the same false-alarm rate
# (calibrate_reading_method; River's detectors fire or not: their parameter is chosen from a grid,
# calibrate_river).

class RiverDriftMonitor:
    """River's ``drift.ADWIN`` or ``drift.KSWIN``, one per sensor, on each reading mapped into [0, 1].

    ``fit(healthy)`` sets each sensor's healthy range (its 0.1 % and 99.9 % quantiles); a
    reading is fed as ``clip((x - low) / (high - low), 0, 1)`` (ADWIN's bound is absolute,
    made for values in [0, 1]; KSWIN is rank-based and does not mind). The per-sensor
    statistic is 1.0 where that sensor's detector reports a drift at this reading, else 0.0;
    the device statistic is their maximum. A missing value (NaN) is not fed. ``stride``:
    feed every ``stride``-th reading only (KSWIN runs a Kolmogorov-Smirnov test per update,
    about 0.6 ms: 108 sensors at the MPL's rate is 0.25 s of CPU per second of data).

    Parameters
    ----------
    detector
        ``"ADWIN"`` or ``"KSWIN"``.
    stride
        Readings per update (1: every reading).
    **params
        The River detector's parameters (ADWIN: ``delta``, ``clock``...; KSWIN: ``alpha``,
        ``window_size``, ``stat_size``, ``seed``: sensor ``j`` gets ``seed + j``).

    References
    ----------
    Bifet & Gavaldà (2007). Learning from time-changing data with adaptive windowing. SDM (ADWIN).
    Raab, Heusinger & Schleif (2020). Reactive soft prototype computing for concept drift streams.
    Neurocomputing 416, 340-351 (KSWIN).
    Montiel et al. (2021). River: machine learning for streaming data in Python. JMLR 22(110).
    """

    def __init__(self, detector: str = "ADWIN", stride: int = 1, **params):
        if detector not in ("ADWIN", "KSWIN"):
            raise ValueError(f"detector must be 'ADWIN' or 'KSWIN', got {detector!r}")
        self.detector, self.stride, self.params = detector, int(stride), dict(params)
        self.threshold = 0.5  # a drift (1.0) is an alarm
        self.fitted = False

    def _make(self, sensor: int):
        from river import drift

        if self.detector == "ADWIN":
            return drift.ADWIN(**self.params)
        params = dict(self.params)
        params["seed"] = int(params.get("seed", 0)) + sensor
        return drift.KSWIN(**params)

    def fit(self, healthy) -> "RiverDriftMonitor":
        values = np.asarray(healthy, dtype=np.float64)
        low, high = np.nanquantile(values, [0.001, 0.999], axis=0)
        self.low, self.span = low, np.where(high > low, high - low, 1.0)
        self.fitted = True
        self.reset()
        return self

    def reset(self) -> None:
        self._detectors = [self._make(j) for j in range(self.low.size)]
        self._count = 0

    def score(self, reading):
        from engine.baselines import Score

        x = np.clip((np.asarray(reading, dtype=np.float64) - self.low) / self.span, 0.0, 1.0)
        sensor = np.zeros(x.size)
        if self._count % self.stride == 0:
            for j, detector in enumerate(self._detectors):
                if np.isfinite(x[j]):
                    detector.update(float(x[j]))
                    sensor[j] = 1.0 if detector.drift_detected else 0.0
        self._count += 1
        return Score(sensor, float(sensor.max()) if sensor.size else 0.0)

    def score_batch(self, values):
        from engine.baselines import Score

        values = np.asarray(values, dtype=np.float64)
        sensors = np.array([self.score(row).sensor for row in values]).reshape(values.shape)
        return Score(sensors, sensors.max(axis=1) if sensors.size else np.zeros(0))

    def state_dict(self) -> dict:
        return {"detector": self.detector, "stride": self.stride, "params": dict(self.params),
                "threshold": self.threshold, "fitted": self.fitted,
                **({"low": self.low.copy(), "span": self.span.copy(), "count": self._count,
                    "detectors": copy.deepcopy(self._detectors)} if self.fitted else {})}

    @classmethod
    def from_state_dict(cls, state: dict) -> "RiverDriftMonitor":
        monitor = cls(state["detector"], state["stride"], **state["params"])
        monitor.threshold, monitor.fitted = state["threshold"], state["fitted"]
        if monitor.fitted:
            monitor.low, monitor.span = np.array(state["low"]), np.array(state["span"])
            monitor._count, monitor._detectors = int(state["count"]), copy.deepcopy(state["detectors"])
        return monitor


def calibrate_river(detector: str, parameter: str, grid, healthy_runs, fit_on, sample_period_s: float,
                    false_alarms_per_hour: float, **params) -> tuple[dict, list[dict]]:
    """The most sensitive ``parameter`` value of ``grid`` whose drifts on healthy runs stay within
    the target rate (ADWIN's ``delta``, KSWIN's ``alpha``: larger is more sensitive).

    ``fit_on``: the healthy readings each run's monitor is fitted on (one per run, or one for
    all). A drift at any sensor counts as one alarm. Returns the chosen parameters (with
    ``target_reached``) and the grid's rows (value, alarms, per hour).
    """
    hours = sum(len(run) for run in healthy_runs) * sample_period_s / 3600
    rows = []
    for value in grid:
        alarms = 0
        for r, run in enumerate(healthy_runs):
            fit = fit_on[r] if isinstance(fit_on, (list, tuple)) else fit_on
            monitor = RiverDriftMonitor(detector, **{**params, parameter: value}).fit(fit)
            alarms += int(np.sum(monitor.score_batch(run).device > 0))
        rows.append({parameter: value, "false_alarms": alarms, "per_hour": alarms / hours})
    meeting = [row for row in rows if row["per_hour"] <= false_alarms_per_hour]
    chosen = (max(meeting, key=lambda row: row[parameter]) if meeting
              else min(rows, key=lambda row: (row["per_hour"], row[parameter])))
    return {**params, parameter: chosen[parameter], "target_reached": bool(meeting)}, rows


def simulated_readings(config: BenchConfig, session: dict) -> np.ndarray:
    """A simulated session's healthy readings, regenerated as ``run_session`` generated them."""
    from engine.mpl import MPLSession

    n_total = max([session["n_steps"]] + [b["fault"]["onset"] + b["fault"]["duration"]
                                          for b in session["branches"]])
    return MPLSession(duration_s=(n_total + 0.5) * config.step_s, seed=session["seed"]).generate().values


def recorded_readings(recordings: dict[int, dict]):
    """A ``readings`` function for recorded sessions (``--data``): the recording of the session's seed."""
    from bench.detection_streams import load_recording

    return lambda config, session: load_recording(recordings[session["seed"]]).values


def _kinds(monitor, n: int) -> list[str]:
    """Per sensor, the condition kind: a RollingRule's flat-line is stuck-like ("rising"), anything
    else deviation-like ("falling"; PCA and River have no kind of their own)."""
    components = getattr(monitor, "components", None)
    if components is None:
        return ["falling"] * n
    flat = components[1] >= components[[0, 2]].max(axis=0)
    return ["rising" if f else "falling" for f in flat]


def score_readings(monitor, values: np.ndarray, attribution_ratio: float) -> list[dict]:
    """Stream ``values`` through ``monitor``; per reading, the device statistic and the implicated
    sensors (per-sensor statistic at least ``attribution_ratio`` x the largest) with their kinds."""
    out = []
    for row in values:
        score = monitor.score(row)
        top = float(np.max(score.sensor)) if score.sensor.size else 0.0
        implicated = np.flatnonzero(score.sensor >= attribution_ratio * top) if top > 0 else np.zeros(0, int)
        kinds = _kinds(monitor, score.sensor.size)
        out.append({"device": float(score.device), "sensors": {int(i): kinds[i] for i in implicated}})
    return out


def _by_snapshot(scored: list[dict], first_index: int, snapshot_index, threshold: float, after: int) -> list:
    """Per snapshot, the conditions of the readings since the previous snapshot (``scored[i]`` is reading
    ``first_index + i``; the first interval starts after reading ``after``)."""
    out, previous = [], after
    for index in snapshot_index:
        kinds = {}
        for reading in range(max(previous + 1, first_index), int(index) + 1):
            entry = scored[reading - first_index]
            if entry["device"] >= threshold:
                for sensor, kind in entry["sensors"].items():
                    kinds.setdefault(sensor, kind)
        out.append([_condition(kind, sensor, 1.0, 1.0) for sensor, kind in sorted(kinds.items())])
        previous = int(index)
    return out


class ReadingMonitorMethod:
    """A raw-reading monitor as a benchmark method (``start``/``save``/``conditions``, as the others).

    Per session: ``make_monitor()`` is fitted on the session's first ``config.baseline_steps``
    readings and streams the whole healthy run; each fault run continues from the monitor's
    state at its onset on the faulty readings (``FaultSpec.build``). A snapshot's conditions
    are the sensors implicated by any reading since the previous snapshot whose device
    statistic reaches ``threshold``. ``readings(config, session)``: the session's healthy
    readings (default :func:`simulated_readings`; :func:`recorded_readings` for ``--data``).
    """

    def __init__(self, name: str, config: BenchConfig, make_monitor, threshold: float,
                 readings=simulated_readings, attribution_ratio: float = 0.5):
        self.name, self.config, self.make_monitor = name, config, make_monitor
        self.threshold, self.readings, self.attribution_ratio = float(threshold), readings, attribution_ratio

    def start(self, session):
        from bench.detection_streams import FaultSpec

        values = self.readings(self.config, session)
        monitor = self.make_monitor().fit(values[: self.config.baseline_steps])
        onsets = sorted({int(b["fault"]["onset"]) for b in session["branches"]})
        n = session["n_steps"]
        scored, saved = [], {}
        for onset in onsets + [n]:
            scored += score_readings(monitor, values[len(scored):min(onset, n)], self.attribution_ratio)
            if onset < n:
                saved[onset] = copy.deepcopy(monitor)
        healthy = session["healthy"]
        state = {"healthy": _by_snapshot(scored, 0, healthy["snapshot_index"], self.threshold, -1), "branches": {}}
        for b, branch in enumerate(session["branches"]):
            fault = FaultSpec(**branch["fault"])
            stop = min(fault.onset + fault.duration, len(values))
            injected = fault.build()
            faulty = np.array([injected(step, values[step]) for step in range(fault.onset, stop)])
            branch_scored = scored[:fault.onset] + score_readings(copy.deepcopy(saved[fault.onset]), faulty,
                                                                  self.attribution_ratio)
            snapshot_index = healthy["snapshot_index"]
            position = int(np.searchsorted(snapshot_index, fault.onset))
            before = int(snapshot_index[position - 1]) if position > 0 else -1
            state["branches"][b] = _by_snapshot(branch_scored, 0, branch["snapshot_index"], self.threshold, before)
        return state

    def save(self, state):
        return state

    def conditions(self, state, session, records, k, position):
        if records["snapshot_index"][k] < self.config.baseline_steps:
            return None
        if records is session["healthy"]:
            return state["healthy"][k]
        branch = next(b for b, candidate in enumerate(session["branches"]) if candidate is records)
        return state["branches"][branch][k]


def calibrate_reading_method(config: BenchConfig, calibration: list[dict], make_monitor,
                             readings=simulated_readings) -> TailCalibration:
    """The device-statistic threshold of a raw-reading monitor for the benchmark's false-alarm rate.

    Per calibration session: fitted on its first ``baseline_steps`` readings, streamed over
    the rest; the statistic per snapshot interval is the largest device statistic of its
    readings (an interval alerts if any reading does), after the baseline, as
    :func:`calibrate_variance`'s; :func:`engine.detection.calibrate_threshold` on those.
    """
    runs = []
    for session in calibration:
        values = readings(config, session)[: session["n_steps"]]
        monitor = make_monitor().fit(values[: config.baseline_steps])
        device = np.asarray(monitor.score_batch(values).device)
        index = session["healthy"]["snapshot_index"]
        index = index[index > config.baseline_steps]
        edges = np.concatenate([[config.baseline_steps], index + 1])
        runs.append(np.array([device[a:b].max() for a, b in zip(edges[:-1], edges[1:]) if b > a]))
    hours = sum(post_baseline_hours(config, session) for session in calibration)
    return calibrate_threshold(runs, hours=hours, false_alarms_per_hour=config.false_alarms_per_hour)
