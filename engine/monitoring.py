"""A device's detector as every consumer runs it: the baseline policy, scoring and conditions.

:class:`BaselinePolicy` wraps :class:`engine.detection.StepSizeDivergence` with the rules
of when a healthy baseline is gathered and fitted; :class:`HordeMonitor` feeds it from a
:class:`engine.pipeline.HordePipeline`. The service's learner, ``hordewatch calibrate`` and
the detection benchmark all call :meth:`HordeMonitor.learn`; the service persists what it
returns (snapshots, baselines, alert conditions), the benchmark keeps it in memory.

Baseline policy: a new device's snapshots up to ``warmup_steps`` are left out (step sizes
move fast while learning starts); the snapshots after it are the healthy sample, and the
baseline is fitted at the first snapshot at least ``span_steps`` past the warm-up that has
``window + 2`` sample snapshots. A reset starts a new sample at once (no second warm-up); a
capture on request fits from given snapshots, whatever the state.

Its whole state goes into every checkpoint (:meth:`BaselinePolicy.state_dict`), so that a
restart continues detection exactly where the checkpoint's model is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from engine.alerting import Condition
from engine.detection import (DivergenceBaseline, DivergenceScore, StepSizeDivergence, TailCalibration,
                              log_step_size_means)
from engine.pipeline import HordePipeline, LearnedReading, StepSizeSnapshot

__all__ = ["DETECTOR_KINDS", "Observation", "BaselinePolicy", "HordeMonitor", "MonitoredReading"]

#: The alert kinds the step-size detector decides on.
DETECTOR_KINDS = frozenset({"rising", "falling"})


@dataclass
class Observation:
    """What one snapshot gave: the per-GVF log means, the score (once a baseline exists) and a
    baseline fitted at this snapshot (with where its sample began)."""

    step: int
    t: float
    log_means: np.ndarray
    score: DivergenceScore | None
    fitted: DivergenceBaseline | None
    sample_from: tuple[int, float] | None = None


class BaselinePolicy:
    """The detector of one device, fed one step-size snapshot at a time.

    Parameters
    ----------
    sensor_names
        One per GVF, in order (conditions name them).
    detector
        The statistic, its threshold, attribution and calibrated tail.
    warmup_steps
        Snapshots at or before this step are not part of the healthy sample.
    span_steps
        Learning steps of the healthy sample before the baseline is fitted.
    critical_factor
        A condition is critical when its statistic is this many thresholds.

    Examples
    --------
    >>> policy = BaselinePolicy(["a", "b", "c", "d"], StepSizeDivergence(window=2, threshold=6.0),
    ...                         warmup_steps=100, span_steps=1000)
    >>> rng = np.random.default_rng(1)
    >>> fitted = [policy.observe(step, step / 10, -5 + 0.01 * rng.standard_normal(4)).fitted
    ...           for step in range(100, 1300, 100)]
    >>> [index for index, baseline in enumerate(fitted) if baseline is not None], policy.sample_from
    ([10], None)
    >>> for step in (1300, 1400):
    ...     observation = policy.observe(step, step / 10, np.array([-5.0, -5.0, -5.0, -5.6]))
    >>> [(c.kind, c.sensors) for c in policy.conditions(observation.score)]
    [('falling', ('d',))]
    """

    def __init__(self, sensor_names, detector: StepSizeDivergence, warmup_steps: int, span_steps: int,
                 critical_factor: float = 2.0):
        self.sensor_names = list(sensor_names)
        self.detector = detector
        self.warmup_steps = int(warmup_steps)
        self.span_steps = int(span_steps)
        self.critical_factor = float(critical_factor)
        self.baseline_version: int | None = None
        # Baseline versions handed out so far (a service starts it from its stored baselines):
        # a baseline fitted at a snapshot, or captured on request, gets the next one.
        self.versions_issued = 0
        self.sample_after_step = self.warmup_steps
        self.sample_from: tuple[int, float] | None = None  # (step, t) of the sample's first snapshot

    # ------------------------------------------------------------------ per snapshot
    def observe_snapshot(self, snapshot: StepSizeSnapshot) -> Observation:
        """Summarise the step sizes over the sample's features and observe them."""
        log_means = log_step_size_means(snapshot.step_sizes, self.detector.features_for(snapshot.updated))
        return self.observe(snapshot.step, snapshot.t, log_means)

    def observe(self, step: int, t: float, log_means: np.ndarray) -> Observation:
        score = self.detector.update(log_means)
        fitted, sample_from = None, None
        if self.detector.baseline is None:
            if step <= self.sample_after_step:
                self.detector.set_baseline(None)  # drops the warm-up snapshot just taken
                self.sample_from = None
            else:
                if self.sample_from is None:
                    self.sample_from = (step, t)
                if (step - self.sample_after_step >= self.span_steps
                        and self.detector.snapshots_collected >= self.detector.window + 2):
                    fitted, sample_from = self.detector.fit_baseline(), self.sample_from
                    self.sample_from = None
                    self.issue_version()
        return Observation(step, t, log_means, score, fitted, sample_from)

    def issue_version(self) -> int:
        """The next baseline version, now in force."""
        self.versions_issued += 1
        self.baseline_version = self.versions_issued
        return self.versions_issued

    def conditions(self, score: DivergenceScore | None) -> list[Condition]:
        """One condition per implicated (kind, sensor): an alert per sensor keeps its key stable
        while the set of implicated sensors changes from one snapshot to the next."""
        if score is None:
            return []
        conditions = []
        for kind, indices in (("rising", score.rising), ("falling", score.falling)):
            for index in indices:
                statistic = float(score.statistics[index])
                severity = "critical" if abs(statistic) >= self.critical_factor * score.threshold else "warning"
                conditions.append(Condition(kind=kind, sensors=(self.sensor_names[index],), severity=severity,
                                            statistic=statistic, threshold=score.threshold,
                                            p_value=self.p_value(statistic), baseline_version=self.baseline_version))
        return conditions

    def p_value(self, statistic: float) -> float | None:
        """Family-wise (over all sensors) probability that one healthy evaluation reaches |statistic|."""
        return None if self.detector.tail is None else self.detector.tail.p_value(abs(statistic))

    # ------------------------------------------------------------------ requests
    def capture(self, healthy_log_means: np.ndarray) -> DivergenceBaseline:
        """Fit a baseline from the given snapshots (``n x n_gvfs``), replacing the current one."""
        fitted = self.detector.fit_baseline(healthy_log_means)
        self.sample_from = None
        return fitted

    def reset(self, step: int) -> None:
        """Drop the baseline; a new healthy sample starts after ``step``."""
        self.detector.set_baseline(None)
        self.baseline_version = None
        self.sample_after_step = step
        self.sample_from = None

    @property
    def steps_to_baseline(self) -> int | None:
        """The learning step of the automatic baseline, or None when one is in place."""
        if self.detector.baseline is not None:
            return None
        return self.sample_after_step + self.span_steps

    # ------------------------------------------------------------------ saving
    def state_dict(self) -> dict:
        return {"detector": self.detector.state_dict(), "baseline_version": self.baseline_version,
                "sample_after_step": self.sample_after_step,
                "sample_from": None if self.sample_from is None else list(self.sample_from)}

    def load_state_dict(self, state: dict) -> None:
        # The calibration and attribution in force are this policy's, not the saved ones; the
        # memory (recent snapshots, healthy sample, baseline) is the checkpoint's.
        self.detector.load_memory(state["detector"])
        self.baseline_version = state["baseline_version"]
        self.sample_after_step = state["sample_after_step"]
        self.sample_from = tuple(state["sample_from"]) if state["sample_from"] is not None else None


@dataclass
class MonitoredReading:
    """One reading learned and, at a snapshot, observed."""

    learned: LearnedReading
    observation: Observation | None


class HordeMonitor:
    """A pipeline and its detector: the one path from a raw reading to alert conditions.

    ``learn`` learns the reading; at each snapshot the policy observes the step sizes (and
    numbers a baseline fitted there: :attr:`BaselinePolicy.versions_issued`).
    """

    def __init__(self, pipeline: HordePipeline, policy: BaselinePolicy):
        if len(policy.sensor_names) != pipeline.horde.n_gvfs:
            raise ValueError(f"the policy names {len(policy.sensor_names)} sensors, "
                             f"the pipeline has {pipeline.horde.n_gvfs} GVFs")
        self.pipeline = pipeline
        self.policy = policy

    def learn(self, t: float, values) -> MonitoredReading:
        return self._observed(self.pipeline.learn(t, values))

    def learn_batch(self, times, values) -> list[MonitoredReading]:
        return [self._observed(learned) for learned in self.pipeline.learn_batch(times, values)]

    def _observed(self, learned: LearnedReading) -> MonitoredReading:
        if learned.snapshot is None:
            return MonitoredReading(learned, None)
        return MonitoredReading(learned, self.policy.observe_snapshot(learned.snapshot))

    @property
    def versions_issued(self) -> int:
        return self.policy.versions_issued

    @versions_issued.setter
    def versions_issued(self, value: int) -> None:
        self.policy.versions_issued = int(value)

    def issue_version(self) -> int:
        """A new baseline version for a baseline fitted on request."""
        return self.policy.issue_version()


def tail_from_values(threshold: float, level: float, scale: float, excursions_per_hour: float,
                     snapshots_per_hour: float) -> TailCalibration:
    """A :class:`TailCalibration` from its stored parameters (a service's configured calibration)."""
    return TailCalibration(threshold=threshold, level=level, scale=scale, excursions_per_hour=excursions_per_hour,
                           hours=0.0, false_alarms_per_hour=0.0, snapshots_per_hour=snapshots_per_hour,
                           healthy_maximum=0.0)
