"""The detection benchmark's methods and their calibration.

Each method turns a run's records (:func:`bench.detection_streams.run_session`) into alert
conditions, snapshot by snapshot, for :func:`bench.detection_scoring.alert_runs`:
:class:`StepSizeMethod` (the service's baseline policy and step-size detector over the recorded
log means), :class:`VarianceMethod` (the :class:`VarianceRule` on the block log std) and
:class:`AdwinMethod` (River's ADWIN drifts). The ``calibrate_*`` functions set each method's
threshold (or ADWIN's delta) on the healthy calibration sessions.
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
