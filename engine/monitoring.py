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

import math
from dataclasses import dataclass, replace

import numpy as np

from engine.alerting import Condition
from engine.detection import (DivergenceBaseline, DivergenceScore, StepSizeDivergence, TailCalibration,
                              log_step_size_means)
from engine.pipeline import HordePipeline, LearnedReading, StepSizeSnapshot
from engine.reading_checks import CHECK_KINDS, ReadingChecks
from engine.residuals import COMPONENTS, RESIDUAL_KINDS, TDResidualMonitor

__all__ = ["DETECTOR_KINDS", "RESIDUAL_ALERT_KINDS", "MONITOR_KINDS", "Observation", "BaselinePolicy",
           "HordeMonitor", "MonitoredReading", "residuals_for", "checks_for"]

#: The alert kinds the step-size detector decides on.
DETECTOR_KINDS = frozenset({"rising", "falling"})
#: The alert kinds of the TD-error residuals (a moved mean; a spread that rose; one that fell).
RESIDUAL_ALERT_KINDS = frozenset(RESIDUAL_KINDS)
#: Every kind :class:`HordeMonitor` decides on (whichever of its detectors it has): the
#: step-size detector's, the residuals' and the reading checks'.
MONITOR_KINDS = DETECTOR_KINDS | RESIDUAL_ALERT_KINDS | CHECK_KINDS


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
        log_means = log_step_size_means(snapshot.step_sizes_of(self.detector.features_for(snapshot.updated)))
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
    """One reading learned and, at a snapshot, observed and judged.

    ``conditions``: None when nothing was evaluated at this reading; otherwise (at every step-size
    snapshot) the complete list of every detector's current conditions, possibly empty: the
    step-size detector's, then the TD-error residuals', then the reading checks'. A consumer
    observes it (``observe_conditions`` with :data:`MONITOR_KINDS`) once per reading where it is
    not None, in order.
    """

    learned: LearnedReading
    observation: Observation | None
    conditions: list[Condition] | None = None


def _jsonable(value):
    """numpy arrays and numbers as plain lists and floats; NaN as None, infinities as strings."""
    if isinstance(value, dict):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(item) for item in value]
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "biu" or (value.dtype.kind == "f" and np.isfinite(value).all()):
            # Plain numbers already (tolist gives Python floats, ints, bools): the common case,
            # without visiting each number in Python (a checkpoint's residual window and records
            # are tens of thousands; this was a fifth of a fleet worker's CPU, py-spy).
            return value.tolist()
        return _jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
        if math.isnan(value):
            return None
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return value
    return value


def _array(value) -> np.ndarray | None:
    """The inverse of :func:`_jsonable` for a float array (None stays None)."""
    if value is None:
        return None

    def number(x):
        if isinstance(x, list):
            return [number(item) for item in x]
        return math.nan if x is None else float(x)

    return np.array(number(list(value) if not isinstance(value, np.ndarray) else value.tolist()), dtype=np.float64)


class HordeMonitor:
    """A pipeline and its detectors: the one path from a raw reading to alert conditions.

    ``learn`` learns the reading; every learned reading also feeds the optional TD-error residual
    monitor (its ``td_errors``) and the optional reading checks (the raw values and ``t``); at each
    step-size snapshot the policy observes the step sizes (and numbers a baseline fitted there:
    :attr:`BaselinePolicy.versions_issued`) and every detector is evaluated
    (:attr:`MonitoredReading.conditions`).

    The residuals and the checks are calibrated per device from the *same healthy sample as the
    step-size baseline*: at each snapshot the monitor records the residual window's statistics
    and the checks' interval summary; when the policy fits its baseline (automatically, after
    the warm-up), the records of its sample fit the residuals' healthy level and scale and the
    checks' longest healthy runs; :meth:`capture` fits all three from the last ``span_steps`` of
    records, :meth:`reset` forgets all three (a new sample starts). The residuals then keep
    calibrating for ``residual_calibration_s`` seconds of healthy device time (time gaps and the
    settling after them not counted; not judged meanwhile): at its end their healthy level and
    scale are fitted again on the records of the sample *and* that extension, and their thresholds
    set on the same records, per component ``max(residual_floor, residual_margin x the largest
    healthy |z|)`` (:meth:`engine.residuals.TDResidualMonitor.calibrate_thresholds`). Before they
    are calibrated, residuals and stuck/missing checks give no condition (out of range does:
    it needs no calibration); :meth:`detector_status` says why.

    Parameters
    ----------
    pipeline, policy
        The device's pipeline and baseline policy.
    residuals
        Optional :class:`engine.residuals.TDResidualMonitor` over the pipeline's GVFs
        (:func:`residuals_for` builds the default). Its kinds: ``biased``, ``noisy``, ``flat``.
    checks
        Optional :class:`engine.reading_checks.ReadingChecks` over the pipeline's sensors
        (:func:`checks_for`). Its kinds: ``stuck``, ``missing``, ``out_of_range``.
    settle_s
        After a time gap (a new episode) the residuals are not judged for this many seconds of
        device time: the model meets a robot in a state it last saw hours before (cooled, or
        warmed up) and its TD errors are those of relearning. The reading checks are judged.
    residual_margin, residual_floor
        The residual thresholds' margin on the largest healthy ``|z|`` and their floor (defaults 2
        and 6, chosen on the UR3 recording's *calibration* session only).
    residual_calibration_s
        Seconds of healthy device time after the baseline's sample over which the residuals go on
        calibrating before they are judged (0: level, scale and thresholds from the sample alone).
        Default 600, chosen on the UR3 recording's *calibration* session only (bench suite's
        detector spans: a 574-reading sample, 1,434 readings of the session after it): fitted on the
        sample alone (23 snapshots) the spread's healthy scale is too small, and over the rest of
        the session the largest ``|z|`` held for 3 snapshots (what outlasts the alerts' pending
        time) is 6.6 (Temperature_T0, against thresholds 6.4 and 7.2); fitted on the sample and 600 s
        more (45 snapshots), it is 3.8 over the remaining 32 snapshots, against thresholds 7.7 and
        7.4 (900 s: 3.7; 1,200 s: 2.3 over too few snapshots to tell).

    Examples
    --------
    >>> from engine.detection import StepSizeDivergence
    >>> from engine.profile import EngineProfile
    >>> names = ["a", "b", "c", "d"]
    >>> pipeline = HordePipeline([0.0] * 4, [1.0] * 4, EngineProfile(prototypes=200), names, snapshot_every=20)
    >>> policy = BaselinePolicy(names, StepSizeDivergence(window=3, threshold=6.0), warmup_steps=200, span_steps=400)
    >>> monitor = HordeMonitor(pipeline, policy, residuals_for(pipeline, window_s=10.0), checks_for(pipeline),
    ...                        residual_calibration_s=60.0)
    >>> rng = np.random.default_rng(0)
    >>> for k in range(700):
    ...     reading = monitor.learn(float(k), 0.5 + 0.1 * np.sin(k / 7 + np.arange(4)) + rng.normal(0, 0.01, 4))
    >>> {name: status["calibrated"] for name, status in monitor.detector_status().items()}
    {'step_size': True, 'residuals': True, 'checks': True}
    >>> judged = []
    >>> for k in range(700, 1000):   # sensor c sticks
    ...     values = 0.5 + 0.1 * np.sin(k / 7 + np.arange(4)) + rng.normal(0, 0.01, 4)
    ...     values[2] = 0.42
    ...     reading = monitor.learn(float(k), values)
    ...     if reading.conditions is not None:   # at each snapshot
    ...         judged.append(reading.conditions)
    >>> [(c.kind, c.sensors) for c in judged[-1] if c.kind == "stuck"]
    [('stuck', ('c',))]
    >>> [c.evidence for c in judged[-1] if c.kind == "stuck"]
    ['c constant at 0.42 for 4.7 min (longest while healthy: 0 s; limit 3.0 min); step-size statistic +0.6 (threshold 6.00)']
    >>> again = HordeMonitor(HordePipeline.from_state_dict(pipeline.state_dict()),
    ...                      BaselinePolicy(names, StepSizeDivergence(window=3, threshold=6.0), 200, 400),
    ...                      residuals_for(pipeline, window_s=10.0), checks_for(pipeline), residual_calibration_s=60.0)
    >>> again.load_state_dict(monitor.state_dict())
    >>> for k in range(1000, 1040):
    ...     a, b = monitor.learn(float(k), np.full(4, 0.42)), again.learn(float(k), np.full(4, 0.42))
    >>> a.conditions == b.conditions
    True
    """

    #: state_dict's format (a policy-only dict, the format before it, loads too).
    STATE_FORMAT = 2

    def __init__(self, pipeline: HordePipeline, policy: BaselinePolicy, residuals: TDResidualMonitor | None = None,
                 checks: ReadingChecks | None = None, residual_margin: float = 2.0, residual_floor: float = 6.0,
                 settle_s: float = 300.0, residual_calibration_s: float = 600.0):
        if len(policy.sensor_names) != pipeline.horde.n_gvfs:
            raise ValueError(f"the policy names {len(policy.sensor_names)} sensors, "
                             f"the pipeline has {pipeline.horde.n_gvfs} GVFs")
        if residuals is not None and residuals.n_sensors != pipeline.horde.n_gvfs:
            raise ValueError(f"the residual monitor has {residuals.n_sensors} sensors, "
                             f"the pipeline {pipeline.horde.n_gvfs} GVFs")
        if checks is not None and checks.n_sensors != pipeline.n_sensors:
            raise ValueError(f"the checks have {checks.n_sensors} sensors, the pipeline {pipeline.n_sensors}")
        self.pipeline = pipeline
        self.policy = policy
        self.residuals = residuals
        self.checks = checks
        self.residual_margin = float(residual_margin)
        self.residual_floor = float(residual_floor)
        self.settle_s = float(settle_s)
        self.residual_calibration_s = float(residual_calibration_s)
        if not self.residual_calibration_s >= 0 or not math.isfinite(self.residual_calibration_s):
            raise ValueError(f"residual_calibration_s must be a finite number >= 0, got {residual_calibration_s!r}")
        # While the residuals go on calibrating after a fit: {"after_step", "sample", "healthy_s",
        # "last_t"}; None otherwise.
        self._extension: dict | None = None
        self._episode_t: float | None = None  # device time of the last episode started at a gap
        # Per snapshot (step, t, residual window statistics or None, checks' interval summary or
        # None), back to the start of the healthy sample and at least span_steps.
        self._records: list[tuple[int, float, np.ndarray | None, np.ndarray | None]] = []
        # What the last fit of the residuals and checks gave (for detector_status).
        self._fits: dict[str, dict | None] = {"residuals": None, "checks": None}
        # A fit due at this step (a state saved before residuals and checks existed): None if none.
        self._fit_due_step: int | None = None

    # ------------------------------------------------------------------ learning
    def learn(self, t: float, values) -> MonitoredReading:
        return self._observed(self.pipeline.learn(t, values), values)

    def learn_batch(self, times, values) -> list[MonitoredReading]:
        raw = np.asarray(values, dtype=np.float64).reshape(-1, self.pipeline.n_sensors)
        return [self._observed(learned, row) for learned, row in zip(self.pipeline.learn_batch(times, raw), raw)]

    def _observed(self, learned: LearnedReading, values) -> MonitoredReading:
        if learned.after_gap:
            self._episode_t = learned.t
        if self.residuals is not None:
            self.residuals.learn(learned)
        if self.checks is not None:
            new_episode = learned.after_gap
            if learned.skipped and self.checks.t is not None:  # the pipeline tests gaps on learned readings only
                limit = self.pipeline.gap_limit()
                new_episode = limit is not None and learned.t - self.checks.t > limit
            self.checks.update(learned.t, values, new_episode=new_episode)
        if learned.snapshot is None:
            return MonitoredReading(learned, None)
        observation = self.policy.observe_snapshot(learned.snapshot)
        self._record(learned.snapshot.step, learned.t)
        if observation.fitted is not None:
            self._fit_detectors(self.policy.sample_after_step, "the automatic baseline's healthy sample")
        elif self._fit_due_step is not None and learned.snapshot.step >= self._fit_due_step:
            self._fit_detectors(learned.snapshot.step - self.policy.span_steps, "the last span after an upgrade")
        elif self._extension is not None:
            self._extend(learned.t)
        return MonitoredReading(learned, observation, self.evaluate(observation.score))

    def _settling(self) -> bool:
        """Whether the residuals are in the settling time after a gap (not judged, not calibrated on)."""
        return bool(self._episode_t is not None and self.residuals is not None and self.residuals.samples
                    and self.residuals._times[-1] - self._episode_t < self.settle_s)

    def _record(self, step: int, t: float) -> None:
        # A residual window in the settling time after a gap is relearning, not healthy behaviour:
        # no calibration uses it.
        features = self.residuals.features() if self.residuals is not None and not self._settling() else None
        summary = self.checks.end_interval() if self.checks is not None else None
        self._records.append((int(step), float(t), features, summary))
        keep_after = step - self.policy.span_steps
        if self.policy.detector.baseline is None:
            keep_after = min(keep_after, self.policy.sample_after_step)
        if self._fit_due_step is not None:
            keep_after = min(keep_after, self._fit_due_step - self.policy.span_steps)
        if self._extension is not None:
            keep_after = min(keep_after, self._extension["after_step"])
        while self._records and self._records[0][0] <= keep_after:
            self._records.pop(0)

    # ------------------------------------------------------------------ calibration
    def _fit_detectors(self, after_step: int, sample: str) -> None:
        """Fit the residuals and checks from the records of snapshots after ``after_step``."""
        self._fit_due_step = None
        records = [record for record in self._records if record[0] > after_step]
        span_s = records[-1][1] - records[0][1] if records else 0.0
        steps = [int(after_step), records[-1][0] if records else int(after_step)]
        if self.residuals is not None:
            features = [record[2] for record in records if record[2] is not None]
            self._extension = None
            if len(features) >= 2 and self.residual_calibration_s > 0:
                # Provisional level and scale (the window statistics are standardised meanwhile);
                # no threshold, no judging, until the extension ends (:meth:`_extend`).
                self.residuals.fit(features)
                self.residuals.thresholds = [math.inf] * len(COMPONENTS)
                self._extension = {"after_step": int(after_step), "sample": sample, "healthy_s": 0.0,
                                   "last_t": records[-1][1]}
                self._fits["residuals"] = {
                    "calibrated": False, "sample": sample, "steps": steps, "span_s": span_s, "windows": len(features),
                    "reason": self._extension_reason()}
            elif len(features) >= 2:
                self._fit_residuals(records, sample, int(after_step))
            else:
                self.residuals.unfit()
                needs = self.residuals.min_coverage * self.residuals.window_s
                self._fits["residuals"] = {
                    "calibrated": False, "sample": sample, "steps": steps, "span_s": span_s, "windows": len(features),
                    "reason": (f"the healthy sample ({span_s:.0f} s, {len(records)} snapshots) had {len(features)} "
                               f"full residual windows, at least 2 are needed (a window needs {needs:.0f} s of TD "
                               f"errors without a gap): capture a baseline over a longer healthy span")}
        if self.checks is not None:
            if records:
                self.checks.fit([record[3] for record in records])
                self._fits["checks"] = {"calibrated": True, "sample": sample, "steps": steps, "span_s": span_s}
            else:
                self.checks.forget()
                self._fits["checks"] = {"calibrated": False, "sample": sample, "steps": steps, "span_s": 0.0,
                                        "reason": "the healthy sample held no snapshot"}

    def _fit_residuals(self, records, sample: str, after_step: int, extended_s: float = 0.0) -> None:
        """Level, scale and thresholds of the residuals from these records' window statistics."""
        features = [record[2] for record in records if record[2] is not None]
        self.residuals.fit(features)
        thresholds = self.residuals.calibrate_thresholds(features, self.residual_margin, self.residual_floor)
        self._fits["residuals"] = {"calibrated": True, "sample": sample,
                                   "steps": [after_step, records[-1][0]],
                                   "span_s": records[-1][1] - records[0][1], "windows": len(features),
                                   "extended_s": extended_s,
                                   "thresholds": dict(zip(COMPONENTS, thresholds.tolist()))}

    def _extension_reason(self) -> str:
        extension = self._extension
        return (f"calibrating the thresholds: {extension['healthy_s']:.0f} s of healthy device time after "
                f"{extension['sample']}, of {self.residual_calibration_s:.0f} s (time gaps and the "
                f"{self.settle_s:.0f} s after each not counted)")

    def _extend(self, t: float) -> None:
        """One more snapshot of the residuals' calibration after a fit; at its end, fit them on
        the sample and the extension."""
        extension = self._extension
        gap = self._episode_t is not None and self._episode_t > extension["last_t"]
        if not gap and not self._settling():
            extension["healthy_s"] += max(0.0, t - extension["last_t"])
        extension["last_t"] = float(t)
        if extension["healthy_s"] < self.residual_calibration_s:
            if self._fits.get("residuals") is not None:
                self._fits["residuals"]["reason"] = self._extension_reason()
            return
        self._extension = None
        records = [record for record in self._records if record[0] > extension["after_step"]]
        sample = f"{extension['sample']} and {extension['healthy_s']:.0f} s of healthy device time after it"
        self._fit_residuals(records, sample, extension["after_step"], extension["healthy_s"])

    def capture(self, healthy_log_means: np.ndarray) -> DivergenceBaseline:
        """Fit a step-size baseline from the given snapshots (``n x n_gvfs``, the last
        ``span_steps``' as the service passes them), and the residuals and checks from the same
        span's records, replacing the current ones. (The caller numbers the baseline.)"""
        fitted = self.policy.capture(healthy_log_means)
        self._fit_detectors(self.pipeline.steps - self.policy.span_steps, "a capture on request")
        return fitted

    def reset(self, step: int) -> None:
        """Drop the baseline and the residuals' and checks' calibrations; a new healthy sample
        starts after ``step``."""
        self.policy.reset(step)
        self._fit_due_step = None
        self._extension = None
        if self.residuals is not None:
            self.residuals.unfit()
        if self.checks is not None:
            self.checks.forget()
        self._fits = {"residuals": None, "checks": None}

    # ------------------------------------------------------------------ judging
    def evaluate(self, score: DivergenceScore | None) -> list[Condition]:
        """Every detector's current conditions (the step-size ones from ``score``)."""
        version = self.policy.baseline_version
        step_note = self._step_size_note(score)
        conditions = [self._with_step_evidence(c, score) for c in self.policy.conditions(score)]
        if (self.residuals is not None and self.residuals.fitted and self._extension is None
                and not self._settling()):
            residual = self.residuals.score()
            if residual is not None:
                component = {"biased": 0, "noisy": 1, "flat": 1}
                for i in residual.implicated:
                    kind = residual.kinds[i]
                    statistic = float(residual.statistics[i])
                    threshold = float(residual.thresholds[component[kind]])
                    severity = "critical" if abs(statistic) >= self.policy.critical_factor * threshold else "warning"
                    conditions.append(Condition(kind, (self.policy.sensor_names[i],), severity, statistic, threshold,
                                                baseline_version=version,
                                                evidence=residual.evidence(i) + step_note(i)))
        if self.checks is not None:
            names = {name: i for i, name in enumerate(self.checks.sensor_names)}
            for c in self.checks.conditions(version, self.policy.critical_factor):
                conditions.append(replace(c, evidence=c.evidence + step_note(names[c.sensors[0]])))
        return conditions

    def _step_size_note(self, score: DivergenceScore | None):
        if score is None:
            return lambda i: ""
        return lambda i: f"; step-size statistic {float(score.statistics[i]):+.1f} (threshold {score.threshold:.2f})"

    def _with_step_evidence(self, condition: Condition, score: DivergenceScore) -> Condition:
        period = self.pipeline.sample_period_s
        span = "" if period is None else \
            f" in {self.policy.detector.window * self.pipeline.snapshot_every * period / 60:.1f} min"
        direction = "rising (stuck-like)" if condition.kind == "rising" else "falling (noise-like)"
        held = "" if abs(condition.statistic) >= condition.threshold else "; held: beyond its level before the change"
        evidence = (f"{condition.sensors[0]}: step sizes {direction} {abs(condition.statistic):.1f} healthy units"
                    f"{span} (threshold {condition.threshold:.2f}){held}")
        return replace(condition, evidence=evidence)

    # ------------------------------------------------------------------ status
    def detector_status(self) -> dict:
        """JSON-able: for each detector (``step_size``, ``residuals``, ``checks``; None when the
        monitor has no such detector), whether it is calibrated and, if not, why."""
        policy = self.policy
        if policy.detector.baseline is not None:
            step_size = {"calibrated": True, "baseline_version": policy.baseline_version, "reason": None}
        elif self.pipeline.steps <= policy.sample_after_step:
            step_size = {"calibrated": False, "baseline_version": None,
                         "reason": f"warming up: the healthy sample starts after step {policy.sample_after_step} "
                                   f"(now {self.pipeline.steps})"}
        else:
            step_size = {"calibrated": False, "baseline_version": None,
                         "reason": f"collecting the healthy sample: the baseline is fitted at step "
                                   f"{policy.steps_to_baseline} at the earliest (now {self.pipeline.steps})"}
        status = {"step_size": step_size, "residuals": None, "checks": None}
        for name, detector in (("residuals", self.residuals), ("checks", self.checks)):
            if detector is None:
                continue
            fit = self._fits[name]
            if fit is not None:
                entry = dict(fit)
                entry.setdefault("reason", None)
            elif self._fit_due_step is not None:
                entry = {"calibrated": False, "reason": f"calibrated at step {self._fit_due_step} from the span "
                                                        f"before it (the detector state predates it)"}
            else:
                entry = {"calibrated": False, "reason": "calibrated with the step-size baseline: "
                                                        + (step_size["reason"] or "not yet")}
            if name == "checks" and detector.fitted:
                entry.update({k: v for k, v in detector.status().items() if k != "calibrated"})
            status[name] = entry
        return status

    # ------------------------------------------------------------------ saving
    def state_dict(self) -> dict:
        """JSON-safe: the policy's state, the residuals' and the checks', and the snapshot records."""
        return {"format": self.STATE_FORMAT, "policy": self.policy.state_dict(),
                "residuals": None if self.residuals is None else _jsonable(self.residuals.state_dict()),
                "checks": None if self.checks is None else self.checks.state_dict(),
                "records": [[step, t, _jsonable(features), _jsonable(summary)]
                            for step, t, features, summary in self._records],
                "fits": _jsonable(self._fits), "fit_due_step": self._fit_due_step, "episode_t": self._episode_t,
                "residual_extension": None if self._extension is None else dict(self._extension)}

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict`'s state, or from a policy-only one (saved before the
        residuals and checks): then they start fresh and, if the policy has a baseline, are fitted
        one span from now on the readings after the restore."""
        if "policy" not in state:
            self.policy.load_state_dict(state)
            self._records, self._fits = [], {"residuals": None, "checks": None}
            self._extension = None
            self._fit_due_step = (self.pipeline.steps + self.policy.span_steps
                                  if self.policy.detector.baseline is not None else None)
            return
        self.policy.load_state_dict(state["policy"])
        if self.residuals is not None:
            saved = state.get("residuals")
            if saved is None:
                self.residuals.unfit()
            else:
                arrays = {key: _array(saved[key]) for key in ("thresholds", "level", "scale", "times", "errors")}
                self.residuals.load_state_dict({**saved, **arrays})
        if self.checks is not None:
            saved = state.get("checks")
            if saved is None:
                self.checks.forget()
            else:
                self.checks.load_state_dict(saved)
        self._records = [(int(step), float(t), _array(features), _array(summary))
                         for step, t, features, summary in state.get("records", [])]
        fits = state.get("fits") or {}
        self._fits = {"residuals": fits.get("residuals") if self.residuals is not None else None,
                      "checks": fits.get("checks") if self.checks is not None else None}
        self._fit_due_step = state.get("fit_due_step")
        self._episode_t = state.get("episode_t")
        # A state saved before the extension existed: its residuals were calibrated on the sample alone.
        extension = state.get("residual_extension")
        self._extension = None if extension is None or self.residuals is None else dict(extension)
        missing = [name for name, detector in (("residuals", self.residuals), ("checks", self.checks))
                   if detector is not None and state.get(name) is None]
        if missing and self.policy.detector.baseline is not None and self._fit_due_step is None:
            self._fit_due_step = self.pipeline.steps + self.policy.span_steps

    @property
    def versions_issued(self) -> int:
        return self.policy.versions_issued

    @versions_issued.setter
    def versions_issued(self, value: int) -> None:
        self.policy.versions_issued = int(value)

    def issue_version(self) -> int:
        """A new baseline version for a baseline fitted on request."""
        return self.policy.issue_version()


def residuals_for(pipeline: HordePipeline, window_s: float = 60.0, attribution_ratio: float = 0.5,
                  **kwargs) -> TDResidualMonitor:
    """The default TD-error residual monitor over a pipeline's GVFs (``window_s`` of device time)."""
    names = pipeline.normaliser.sensor_names or None
    return TDResidualMonitor(pipeline.horde.n_gvfs, window_s=window_s, attribution_ratio=attribution_ratio,
                             sensor_names=names, **kwargs)


def checks_for(pipeline: HordePipeline, **kwargs) -> ReadingChecks:
    """The default reading checks over a pipeline's sensors and their registered ranges."""
    names = pipeline.normaliser.sensor_names or tuple(str(i) for i in range(pipeline.n_sensors))
    return ReadingChecks(names, pipeline.normaliser.low, pipeline.normaliser.high, **kwargs)


def tail_from_values(threshold: float, level: float, scale: float, excursions_per_hour: float,
                     snapshots_per_hour: float) -> TailCalibration:
    """A :class:`TailCalibration` from its stored parameters (a service's configured calibration)."""
    return TailCalibration(threshold=threshold, level=level, scale=scale, excursions_per_hour=excursions_per_hour,
                           hours=0.0, false_alarms_per_hour=0.0, snapshots_per_hour=snapshots_per_hour,
                           healthy_maximum=0.0)
