"""A device's step-size detector as the learner thread runs it: baseline policy, scoring, conditions.

Pure computation over the engine's :class:`engine.detection.StepSizeDivergence`, no
database: the learner writes what :meth:`DeviceMonitor.observe` returns. Its whole state
goes into every checkpoint, so that a restart continues detection exactly where the
checkpoint's model is (replay then gives the same statistics, baselines and alerts).

Baseline policy: a new device's snapshots before ``baseline_warmup_steps`` are left out
(step sizes move fast while learning starts); the snapshots of the next
``baseline_span_steps`` are the healthy sample, and the baseline is fitted at the end of
it. A reset starts a new sample at once (no second warm-up); a capture on request fits
from the snapshots of the last span, whatever the state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.alerts.service import Condition
from app.config import Settings
from engine.detection import (DivergenceBaseline, DivergenceScore, StepSizeDivergence, TailCalibration,
                              log_step_size_means)
from engine.horde import Horde

DETECTOR_KINDS = frozenset({"rising", "falling"})


@dataclass
class Observation:
    """What one snapshot gave: its score (once a baseline exists) and a baseline fitted now."""

    score: DivergenceScore | None
    fitted: DivergenceBaseline | None


class DeviceMonitor:
    """The detector of one device, fed one step-size snapshot at a time."""

    def __init__(self, sensor_names: list[str], settings: Settings):
        self.sensor_names = sensor_names
        self.settings = settings
        tail = TailCalibration(
            threshold=settings.detection_threshold, level=settings.detection_tail_level,
            scale=settings.detection_tail_scale,
            excursions_per_hour=settings.detection_tail_excursions_per_hour, hours=0.0,
            false_alarms_per_hour=0.0, snapshots_per_hour=settings.detection_tail_snapshots_per_hour,
            healthy_maximum=0.0,
        )
        self.detector = StepSizeDivergence(
            window=settings.detection_window_snapshots, threshold=settings.detection_threshold,
            attribution_ratio=settings.detection_attribution_ratio, tail=tail,
        )
        self.baseline_version: int | None = None
        # Snapshots at or before this step are not part of the healthy sample.
        self.sample_after_step = settings.baseline_warmup_steps
        self.sample_from: tuple[int, float] | None = None  # (step, t) of the sample's first snapshot

    # ------------------------------------------------------------------ per snapshot
    def observe_horde(self, horde: Horde, t: float, step_sizes: np.ndarray | None = None,
                      updated: np.ndarray | None = None) -> tuple[np.ndarray, Observation]:
        """Summarise the Horde's step sizes now (over the sample's features) and observe them;
        returns the per-GVF log means with the observation. The service's learner and
        ``hordewatch calibrate`` both go through here."""
        step_sizes = horde.step_sizes() if step_sizes is None else step_sizes
        updated = horde.updated_features() if updated is None else updated
        log_means = log_step_size_means(step_sizes, self.detector.features_for(updated))
        return log_means, self.observe(horde.steps, t, log_means)

    def observe(self, step: int, t: float, log_means: np.ndarray) -> Observation:
        score = self.detector.update(log_means)
        fitted = None
        if self.detector.baseline is None:
            if step <= self.sample_after_step:
                self.detector.set_baseline(None)  # drops the warm-up snapshot just taken
                self.sample_from = None
            else:
                if self.sample_from is None:
                    self.sample_from = (step, t)
                if (step - self.sample_after_step >= self.settings.baseline_span_steps
                        and self.detector.snapshots_collected >= self.detector.window + 2):
                    fitted = self.detector.fit_baseline()
        return Observation(score, fitted)

    def conditions(self, score: DivergenceScore) -> list[Condition]:
        """One condition per implicated (kind, sensor): an alert per sensor keeps its key stable
        while the set of implicated sensors changes from one snapshot to the next."""
        conditions = []
        for kind, indices in (("rising", score.rising), ("falling", score.falling)):
            for index in indices:
                statistic = float(score.statistics[index])
                severity = ("critical" if abs(statistic) >= self.settings.detection_critical_factor * score.threshold
                            else "warning")
                conditions.append(Condition(kind=kind, sensors=(self.sensor_names[index],), severity=severity,
                                            statistic=statistic, threshold=score.threshold,
                                            p_value=self.p_value(statistic), baseline_version=self.baseline_version))
        return conditions

    def p_value(self, statistic: float) -> float:
        """Family-wise (over all sensors) probability that one healthy evaluation reaches |statistic|."""
        return self.detector.tail.p_value(abs(statistic))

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
        """Learning steps until the automatic baseline, or None when one is in place."""
        if self.detector.baseline is not None:
            return None
        return self.sample_after_step + self.settings.baseline_span_steps

    # ------------------------------------------------------------------ saving
    def state_dict(self) -> dict:
        return {"detector": self.detector.state_dict(), "baseline_version": self.baseline_version,
                "sample_after_step": self.sample_after_step,
                "sample_from": None if self.sample_from is None else list(self.sample_from)}

    def load_state_dict(self, state: dict) -> None:
        # The calibration and attribution in force are the settings', not the saved ones; the
        # memory (recent snapshots, healthy sample, baseline) is the checkpoint's.
        self.detector.load_memory(state["detector"])
        self.baseline_version = state["baseline_version"]
        self.sample_after_step = state["sample_after_step"]
        self.sample_from = tuple(state["sample_from"]) if state["sample_from"] is not None else None
