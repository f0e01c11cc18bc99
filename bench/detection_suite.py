"""The fault-suite benchmark: every fault class of ``engine.faults.FAULT_SUITE``, one sensor at a time,
on any recording, against every method, through the service's own detector.

Run as ``python bench/detection.py suite [...]`` (or ``python bench/detection_suite.py [...]``).

Datasets
--------
* **Simulated MPL** (``--mpl-seeds``): one :class:`engine.mpl.MPLSession` per seed; its first
  ``--mpl-calibration-hours`` are the calibration stretch, the next ``--mpl-evaluation-hours``
  the evaluation stretch (the sensors' declared ranges are the pipeline's).
* **The UR3 recording** (``--ur3``, default ``bench.shared_data.UR3_COBOTOPS``: ``../shared/data/ur3-cobotops/`` beside the repository):
  calibrated on its first session, evaluated on its second (split at its longest gap, 5 h 14 min).
  Source: M. Tyrovolas, K. Aliev, D. Antonelli and C. Stylios, "UR3 CobotOps", UCI Machine
  Learning Repository, 2024, https://doi.org/10.24432/C5J891 (CC BY 4.0).
* **Any recording** (``--data CSV`` with the CSV dialect flags): split at ``--split-hours`` of
  device time from its start, or at its longest gap (default; half-way in time if it has none),
  or by file (``--calibration-data CSV``: calibration file, then the evaluation file).

A recording's sensor ranges (the pipeline's ``low``/``high``, the ranges a device is registered with)
are registered as a user would with no datasheet at hand: its calibration stretch's minimum and maximum
(``hordewatch calibrate --ranges-from-data``'s rule, missing values left out) widened by that span on
each side (the UR3's joint temperatures rose by their whole span over the 49-minute calibration session
and were still rising at its end: a tighter range would call a warm joint out of range; the same rule
as the service's end-to-end UR3 test). Before, they were the 0.1 %/99.9 % quantiles widened by
10 % of the span, and the warm second session's temperatures read out of range (6 of hordewatch's 10
false alarms there).

Protocol (per dataset)
----------------------
* **Calibration stretch only** (rows ``[0, split)``): the Horde detector learns it from scratch
  (warm-up, then its automatic baseline at ``baseline_step``); the raw-reading monitors are fitted on
  rows ``[0, baseline_step)``, the readings the Horde's baseline has seen. Every method's threshold is
  then set on rows ``[baseline_step, split)`` for ``--false-alarms-per-24h`` (default 1):
  :func:`engine.calibration.calibrate_threshold` on the device statistic per snapshot interval
  (Horde: the service's own, ``policy_from_settings`` with the calibrated tail replacing the policy,
  its memory kept, as a restart does; RollingRule and PCA: the largest device statistic of the
  interval's readings), :func:`bench.detection_methods.calibrate_river` for ADWIN's ``delta`` and
  KSWIN's ``alpha`` (their grids below). The motion rule and every sensor's :class:`SensorProfile`
  (the faults' units) are also estimated on the calibration stretch.
* **Evaluation stretch** (rows ``[split, n)``), never seen by any calibration: each method streams it
  healthy, continuing from its calibrated state (false alarms: alerts that fire, per 24 h of its
  device time); fault runs branch from the method's state (and its alert book) at an onset and run
  ``fault_s`` of device time with the fault injected into ONE sensor, then end.
* **Onsets**: ``onsets`` per state (moving and resting, :func:`engine.faults.draw_onsets` with a
  :class:`MotionRule` fitted on the calibration stretch), in ``[split + 1, n - fault rows)``; onset
  ``i`` gets one sensor (drawn among the sensors with a non-constant calibration stretch); every
  class and magnitude is injected at the same onsets into the same sensors (a paired design).
* **horde_td** (:class:`HordeTDDetector`): the same service Horde's TD errors, one per GVF per learned
  reading, into :class:`engine.residuals.TDResidualMonitor` (``td_window_s`` seconds, common-mode cancelled
  by the median GVF); its healthy level and scale are fitted on every reading's window statistics in rows
  ``[warmup_steps, baseline_step)`` and frozen, then its two thresholds (windowed mean, log spread) are set
  on rows ``[baseline_step, split)`` for half the target rate each. Kinds: a moved mean or a fallen spread
  is scored as ``rising`` (stuck-like), a risen spread as ``falling`` (noise-like).
* **horde_frozen** (:class:`HordeFrozenDetector`): the same service Horde, whose weights are copied and
  frozen at ``baseline_step`` (the end of the healthy span); every later learned reading gives each GVF's TD
  error under the frozen copy, :class:`engine.residuals.FrozenModelResidualMonitor` (the same windows,
  components, kinds and alert mapping as horde_td). Its healthy level and scale, and its common-mode groups
  (:func:`engine.residuals.drift_groups`: sensors whose frozen residual drifts together beyond
  ``frozen_drift_rate`` healthy standard deviations per hour), are fitted on the first
  ``frozen_fit_fraction`` of rows ``[baseline_step, split)``, its two thresholds on the rest.
  Every firing alert of horde_td and horde_frozen also records its residual kind (biased, noisy, flat),
  scored as ``residual_kind_accuracy`` against :data:`EXPECTED_RESIDUAL_KIND`.
* **Alerts**: every method's conditions are evaluated once per snapshot interval (the Horde's
  ``histogram_every_steps``) and go through :class:`engine.alerting.AlertBook` with the service's
  pending and resolve times (60 s, 120 s).

Scoring (per dataset x class x method)
--------------------------------------
* *detected*: an alert naming the faulty sensor fires within ``detect_within_s`` (600 s) of device
  time of the onset; *delay*: its firing time less the onset's (median and p90 of detected faults);
* *attribution*, over every alert that fires in the fault run until the fault ends (alerts already
  firing at onset excluded): precision = alerts naming the faulty sensor / alerts, pooled over
  runs; recall = the share of runs whose alerts name the faulty sensor at all;
* *kind accuracy*, where the method gives a kind (Horde: ``rising`` = step sizes rising, stuck-like;
  ``falling`` = noisy; RollingRule: its flat-line component = ``rising``) and the class has an
  expected kind (:data:`EXPECTED_KIND`): the share of correctly attributed alerts of that kind;
* *false alarms per 24 h* of the healthy evaluation stretch, with its hours and the one-sided 95 %
  Poisson upper bound (``-ln(0.05) = 3.0`` alarms over those hours when the count is 0);
* *detectability*: per magnitude, the fraction detected; the magnitude at which 90 % are detected,
  linearly interpolated along the grid (ordered from mild to severe), or "not reached".

Magnitude grids (:data:`MAGNITUDES`, mild to severe, each in its class's unit: ``engine/faults.py``)
----------------------------------------------------------------------------------------------------
StuckAtLast: dither x noise (1, 0.5, 0.25, 0: exactly flat); StuckAtLevel: offset of the held level
from the median x range (0, 0.1, 0.25, 0.5); BrokenNoise: std x range (0.1, 0.3, 1, 3); AddedNoise:
std x noise (1, 3, 10, 30); BiasStep: offset x noise (3, 10, 30, 100); SlowDrift: x range per hour
(0.1, 0.3, 1, 3); GainChange: relative gain change (0.1, 0.25, 0.5, 1); Dropouts: fraction missing
(0.1, 0.25, 0.5, 0.9); Spikes: spike size x range at rate 0.01 (0.25, 0.5, 1, 2). ``--quick``: the
2nd and 4th of each, every other value of the River grids, KSWIN fed every 10 s, one MPL seed of
0.75 h + 0.4 h, 10-minute faults at 1 moving + 1 resting onset (a smoke test, not the acceptance run).

Defaults (the full run): MPL seeds 1, 2, 3 of 4 h + 8 h, the UR3 file, 5 + 5 onsets, 15-minute
faults, KSWIN fed every 5 s (ADWIN every reading), ADWIN deltas 1e-1..1e-20, KSWIN alphas 1e-3..1e-10.
The tail calibration runs at ``calibration_confidence`` 0.5 (point estimates): at its default 0.95
the UR3's 0.4 h of calibration (one or two excursions) inflates every threshold many-fold.
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402
from dataclasses import asdict, dataclass, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.config import Settings  # noqa: E402
from bench.shared_data import UR3_COBOTOPS  # noqa: E402
from app.monitoring.detection import monitor_for, policy_from_settings  # noqa: E402
from engine.alerting import AlertBook, Condition  # noqa: E402
from engine.baselines import PCAMonitor, RollingRule  # noqa: E402
from engine.calibration import calibrate_threshold  # noqa: E402
from engine.datasets import (  # noqa: E402
    CsvDialect, SensorStream, add_dialect_arguments, dialect_from_args, find_gaps, read_csv)
from engine.faults import FAULT_SUITE, MotionRule, SensorProfile, draw_onsets  # noqa: E402
from engine.monitoring import DETECTOR_KINDS, MONITOR_KINDS, HordeMonitor, checks_for, residuals_for  # noqa: E402
from engine.profile import EngineProfile  # noqa: E402

UR3_PATH = UR3_COBOTOPS
UR3_DIALECT = CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso",
                         ignore=("Num", "cycle", "Robot_ProtectiveStop", "grip_lost"))
UR3_SOURCE = ('M. Tyrovolas, K. Aliev, D. Antonelli and C. Stylios, "UR3 CobotOps", UCI Machine Learning '
              'Repository, 2024, https://doi.org/10.24432/C5J891 (CC BY 4.0)')

#: Per class, the magnitude grid from mild to severe (in the class's unit, see the module docstring).
MAGNITUDES: dict[str, tuple[float, ...]] = {
    "StuckAtLast": (1.0, 0.5, 0.25, 0.0),
    "StuckAtLevel": (0.0, 0.1, 0.25, 0.5),
    "BrokenNoise": (0.1, 0.3, 1.0, 3.0),
    "AddedNoise": (1.0, 3.0, 10.0, 30.0),
    "BiasStep": (3.0, 10.0, 30.0, 100.0),
    "SlowDrift": (0.1, 0.3, 1.0, 3.0),
    "GainChange": (0.1, 0.25, 0.5, 1.0),
    "Dropouts": (0.1, 0.25, 0.5, 0.9),
    "Spikes": (0.25, 0.5, 1.0, 2.0),
}
UNITS = {name: cls.unit if isinstance(cls.unit, str) and cls.unit else "x noise (offset)"
         for name, cls in FAULT_SUITE.items()}
#: The alert kind each class should raise (stuck-like: the step sizes rise; noise-like: they fall);
#: classes without one are not scored for kind.
EXPECTED_KIND = {"StuckAtLast": "rising", "StuckAtLevel": "rising", "Dropouts": "rising",
                 "BrokenNoise": "falling", "AddedNoise": "falling", "Spikes": "falling"}
METHODS = ("horde", "horde_td", "horde_frozen", "hordewatch", "rolling", "pca", "adwin", "kswin")
KINDED = {"horde", "horde_td", "horde_frozen", "hordewatch", "rolling"}
#: hordewatch's kinds (``engine.monitoring.MONITOR_KINDS``) that describe each class rightly (stuck/flat,
#: noisy/broken, drifting/biased, missing); a class absent here is not scored for kind.
EXPECTED_MONITOR_KINDS = {"StuckAtLast": {"stuck", "flat", "rising"}, "StuckAtLevel": {"stuck", "flat", "rising"},
                          "BrokenNoise": {"noisy", "falling", "out_of_range"}, "AddedNoise": {"noisy", "falling"},
                          "Spikes": {"noisy", "falling"}, "BiasStep": {"biased"}, "SlowDrift": {"biased"},
                          "Dropouts": {"missing"}}
#: The residual monitors' own kinds (``engine.residuals.RESIDUAL_KINDS``) each class should give; scored as
#: ``residual_kind_accuracy`` for the methods that have them.
EXPECTED_RESIDUAL_KIND = {"StuckAtLast": "flat", "StuckAtLevel": "flat", "Dropouts": "flat",
                          "BrokenNoise": "noisy", "AddedNoise": "noisy", "Spikes": "noisy",
                          "BiasStep": "biased", "SlowDrift": "biased"}
RESIDUAL_KINDED = {"horde_td", "horde_frozen"}
#: horde_td's residual kinds as alert kinds: a moved mean (bias, drift, stuck level) and a spread that
#: fell are scored as stuck-like ("rising"), a spread that rose as noise-like ("falling").
TD_ALERT_KINDS = {"biased": "rising", "flat": "rising", "noisy": "falling"}
ADWIN_DELTAS = (1e-1, 1e-2, 1e-3, 1e-5, 1e-8, 1e-12, 1e-20)
KSWIN_ALPHAS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-8, 1e-10)
POISSON_ZERO_95 = -math.log(0.05)  # 2.996: the one-sided 95 % upper bound of a Poisson mean after 0 events


@dataclass(frozen=True)
class SuiteConfig:
    """The suite's own settings; the detector's are the service's, converted from seconds of device time."""

    false_alarms_per_24h: float = 1.0
    detect_within_s: float = 600.0
    fault_s: float = 900.0
    onsets: int = 5  # per state (moving, resting)
    quick: bool = False
    snapshot_s: float = 26.5  # the service's 100 steps at the MPL's 0.265 s
    warmup_s: float = 1590.0  # the service's 6,000 steps at 0.265 s
    span_s: float = 1060.0  # the service's 4,000 steps at 0.265 s
    max_baseline_fraction: float = 0.5  # warm-up + span take at most this share of the calibration stretch
    window: int = Settings.model_fields["detection_window_snapshots"].default
    attribution_ratio: float = Settings.model_fields["detection_attribution_ratio"].default
    pending_s: float = Settings.model_fields["alert_pending_seconds"].default
    resolve_s: float = Settings.model_fields["alert_resolve_seconds"].default
    profile: EngineProfile | None = None  # None: the service's default
    methods: tuple[str, ...] = METHODS
    classes: tuple[str, ...] = tuple(FAULT_SUITE)
    kswin_period_s: float = 5.0  # KSWIN fed at most once per this many seconds (a KS test per update)
    # calibrate_threshold's confidence: 0.95 (its default) multiplies the tail's scale by up to 20 when
    # the calibration stretch has one or two excursions (the UR3's 0.4 h); 0.5 takes the point estimates.
    calibration_confidence: float = 0.5
    td_window_s: float = 60.0  # horde_td, horde_frozen: the TD-error window, seconds of device time
    # horde_frozen: the share of the post-freeze calibration rows its healthy level and scale (and groups)
    # are fitted on (the rest sets its thresholds), and drift_groups' rate (None: the median GVF only).
    frozen_fit_fraction: float = 0.5
    frozen_drift_rate: float | None = 50.0
    seed: int = 0

    def magnitudes(self, name: str) -> tuple[float, ...]:
        grid = MAGNITUDES[name]
        return (grid[1], grid[3]) if self.quick else grid


QUICK = dict(fault_s=600.0, onsets=1, quick=True, kswin_period_s=10.0)


# ---------------------------------------------------------------------------- datasets
@dataclass
class Dataset:
    """One recording and its split: rows ``[0, split)`` calibrate, rows ``[split, n)`` evaluate."""

    name: str
    stream: SensorStream
    split: int
    ranges: tuple[np.ndarray, np.ndarray]
    source: str
    split_rule: str

    @property
    def n(self) -> int:
        return self.stream.n_steps

    @property
    def period_s(self) -> float:
        return float(self.stream.sample_period_s)

    def hours(self, rows: slice) -> float:
        return len(range(*rows.indices(self.n))) * self.period_s / 3600.0


#: A recording's registered ranges: its calibration stretch's min and max widened by this many spans on each side.
RANGE_HEADROOM = 1.0


def ranges_from(values: np.ndarray, headroom: float = RANGE_HEADROOM) -> tuple[np.ndarray, np.ndarray]:
    """The ranges a user registers from a healthy recording: min and max, widened by ``headroom`` spans."""
    low, high = np.nanmin(values, axis=0), np.nanmax(values, axis=0)
    span = np.where(high > low, high - low, np.maximum(np.abs(high), 1.0))
    return low - headroom * span, high + headroom * span


def recording_dataset(name: str, stream: SensorStream, split: int | None = None, split_hours: float | None = None,
                      source: str = "", max_gap_s: float = 60.0) -> Dataset:
    """A recording split at ``split`` (a row), ``split_hours`` from its start, or its longest gap."""
    times = stream.times
    if split is not None:
        rule = f"row {split}"
    elif split_hours is not None:
        split = int(np.searchsorted(times, times[0] + split_hours * 3600.0))
        rule = f"{split_hours:g} h of device time from the start (row {split})"
    else:
        gaps = find_gaps(times, max_gap_s)
        if gaps:
            gap = max(gaps, key=lambda g: g.t_after - g.t_before)
            split = gap.index
            rule = f"its longest gap ({(gap.t_after - gap.t_before) / 3600:.2f} h, before row {split})"
        else:
            split = int(np.searchsorted(times, 0.5 * (times[0] + times[-1])))
            rule = f"half-way in device time (row {split})"
    if not 0 < split < stream.n_steps:
        raise ValueError(f"{name}: the split (row {split}) leaves no calibration or no evaluation rows")
    return Dataset(name, stream, split, ranges_from(stream.values[:split]), source, rule)


def by_file_dataset(name: str, calibration: SensorStream, evaluation: SensorStream, source: str = "",
                    gap_s: float = 3600.0) -> Dataset:
    """A calibration file followed by an evaluation file (times shifted to start ``gap_s`` after it)."""
    if list(calibration.sensor_names) != list(evaluation.sensor_names):
        raise ValueError("the calibration and evaluation files must have the same sensors, in order")
    shift = calibration.times[-1] + gap_s - evaluation.times[0]
    stream = SensorStream(np.vstack([calibration.values, evaluation.values]),
                          np.concatenate([calibration.times, evaluation.times + shift]), calibration.sensor_names)
    split = calibration.n_steps
    return Dataset(name, stream, split, ranges_from(calibration.values), source,
                   f"by file (calibration: {calibration.n_steps} rows, evaluation: {evaluation.n_steps} rows)")


def mpl_dataset(seed: int, calibration_hours: float, evaluation_hours: float) -> Dataset:
    from engine.mpl import MPL_SENSORS, MPLSession

    stream = MPLSession(duration_s=(calibration_hours + evaluation_hours) * 3600.0, seed=seed).generate()
    split = int(np.searchsorted(stream.times, stream.times[0] + calibration_hours * 3600.0))
    ranges = (np.array([s.low for s in MPL_SENSORS]), np.array([s.high for s in MPL_SENSORS]))
    return Dataset(f"MPL (simulated, seed {seed})", SensorStream(stream.values, stream.times, stream.sensor_names),
                   split, ranges, "engine.mpl.MPLSession (simulated)",
                   f"first {calibration_hours:g} h calibrate, next {evaluation_hours:g} h evaluate")


def ur3_dataset(path: Path = UR3_PATH, max_gap_s: float = 60.0) -> Dataset:
    stream = read_csv(path, UR3_DIALECT)
    dataset = recording_dataset("UR3 CobotOps (real)", stream, source=UR3_SOURCE, max_gap_s=max_gap_s)
    dataset.split_rule = "first session calibrates, second evaluates: " + dataset.split_rule
    return dataset


# ---------------------------------------------------------------------------- the detector's settings
@dataclass(frozen=True)
class DetectorSteps:
    """The service's detector settings for one dataset, from seconds of device time to its readings."""

    snapshot_every: int
    warmup_steps: int
    span_steps: int

    @property
    def baseline_step(self) -> int:
        return self.warmup_steps + self.span_steps


def detector_steps(config: SuiteConfig, dataset: Dataset) -> DetectorSteps:
    period = dataset.period_s
    calibration_s = dataset.split * period
    scale = min(1.0, config.max_baseline_fraction * calibration_s / (config.warmup_s + config.span_s))
    every = max(1, round(config.snapshot_s / period))
    span = max(round(scale * config.span_s / period), (config.window + 3) * every)
    return DetectorSteps(every, round(scale * config.warmup_s / period), span)


def settings_for(config: SuiteConfig, steps: DetectorSteps, tail=None) -> Settings:
    extra = {} if tail is None else {
        "detection_threshold": tail.threshold, "detection_tail_level": tail.level,
        "detection_tail_scale": tail.scale, "detection_tail_excursions_per_hour": tail.excursions_per_hour,
        "detection_tail_snapshots_per_hour": tail.snapshots_per_hour}
    return Settings(_env_file=None, histogram_every_steps=steps.snapshot_every,
                    baseline_warmup_steps=steps.warmup_steps, baseline_span_steps=steps.span_steps,
                    detection_window_snapshots=config.window, detection_attribution_ratio=config.attribution_ratio,
                    alert_pending_seconds=config.pending_s, alert_resolve_seconds=config.resolve_s, **extra)


# ---------------------------------------------------------------------------- methods
def _conditions(names, kinds: dict[int, str]) -> list[Condition]:
    return [Condition(kind, (names[i],), "warning", 1.0, 1.0) for i, kind in sorted(kinds.items())]


class HordeDetector:
    """The service's detector: ``monitor_for`` (the pipeline and baseline policy), calibrated by replacing
    its policy with the calibrated one (``policy_from_settings``), memory kept."""

    name = "horde"

    def __init__(self, config: SuiteConfig, dataset: Dataset, steps: DetectorSteps):
        self.config, self.steps, self.names = config, steps, list(dataset.stream.sensor_names)
        low, high = dataset.ranges
        self.sensors = [{"name": n, "low": float(a), "high": float(b)} for n, a, b in zip(self.names, low, high)]
        settings = settings_for(config, steps)
        self.monitor = monitor_for(self.sensors, settings, config.profile)
        self.info: dict = {}

    def calibrate(self, times: np.ndarray, values: np.ndarray, false_alarms_per_hour: float) -> dict:
        statistics, fitted_at = [], None
        for t, row in zip(times, values):
            observation = self.monitor.learn(float(t), row).observation
            if observation is None:
                continue
            if observation.fitted is not None:
                fitted_at = observation.step
            elif observation.score is not None and fitted_at is not None:
                statistics.append(observation.score.device_statistic)
        if fitted_at is None or not statistics:
            raise ValueError("the Horde's baseline was not fitted within the calibration stretch")
        hours = len(statistics) * self.steps.snapshot_every * self._period(times) / 3600.0
        tail = calibrate_threshold([np.asarray(statistics)], hours=hours, false_alarms_per_hour=false_alarms_per_hour,
                                   confidence=self.config.calibration_confidence)
        policy = policy_from_settings(self.names, settings_for(self.config, self.steps, tail))
        policy.load_state_dict(self.monitor.policy.state_dict())
        policy.versions_issued = self.monitor.policy.versions_issued
        self.monitor.policy = policy
        self.info = {"threshold": tail.threshold, "baseline_fitted_at_step": int(fitted_at),
                     "calibrated_on_rows": [int(self.steps.baseline_step), len(values)], "hours": hours}
        return self.info

    @staticmethod
    def _period(times):
        return float(np.median(np.diff(times))) if len(times) > 1 else 1.0

    def _set_component_thresholds(self, statistics, times, false_alarms_per_hour: float) -> dict:
        """A residual monitor's two thresholds (mean and spread), each for half the target
        rate, from its statistics per snapshot over the calibration span; what was fitted."""
        from engine.residuals import COMPONENTS

        statistics = np.asarray(statistics)
        hours = len(statistics) * self.steps.snapshot_every * self._period(times) / 3600.0
        tails = [calibrate_threshold([statistics[:, c]], hours=hours, false_alarms_per_hour=false_alarms_per_hour / 2,
                                     confidence=self.config.calibration_confidence) for c in range(len(COMPONENTS))]
        self.residuals.thresholds = [tail.threshold for tail in tails]
        return {"threshold": {c: tail.threshold for c, tail in zip(COMPONENTS, tails)},
                "tail": {c: {"level": tail.level, "scale": tail.scale, "excursions_per_hour": tail.excursions_per_hour}
                         for c, tail in zip(COMPONENTS, tails)},
                "healthy_maximum": dict(zip(COMPONENTS, statistics.max(axis=0).tolist())), "hours": hours}

    def step(self, t: float, reading: np.ndarray):
        observation = self.monitor.learn(float(t), reading).observation
        if observation is None or observation.score is None:
            return None
        return self.monitor.policy.conditions(observation.score)


class HordeTDDetector(HordeDetector):
    """TD-error residuals of the service's own Horde (:class:`engine.residuals.TDResidualMonitor`).

    The same ``monitor_for`` pipeline as ``horde`` learns every reading; its learned readings' TD
    errors feed the residual monitor (no second learner). Calibration stretch only: the healthy
    level and scale are fitted on the window statistics of every reading in rows
    ``[warmup_steps, baseline_step)`` (after the learner's warm-up, the span the step-size baseline
    sees) and frozen; each component's threshold (mean, spread) is then set on rows
    ``[baseline_step, split)`` for half the target rate, on that component's largest ``|z|`` at each
    snapshot (the evaluation cadence). Conditions: the implicated sensors, their kinds mapped by
    :data:`TD_ALERT_KINDS`.
    """

    name = "horde_td"

    def __init__(self, config: SuiteConfig, dataset: Dataset, steps: DetectorSteps):
        from engine.residuals import TDResidualMonitor

        super().__init__(config, dataset, steps)
        self.residuals = TDResidualMonitor(len(self.names), window_s=config.td_window_s,
                                           attribution_ratio=config.attribution_ratio, sensor_names=self.names)

    def calibrate(self, times: np.ndarray, values: np.ndarray, false_alarms_per_hour: float) -> dict:
        fit_rows = range(self.steps.warmup_steps, self.steps.baseline_step)
        healthy, statistics = [], []
        for row, (t, reading) in enumerate(zip(times, values)):
            learned = self.monitor.learn(float(t), reading).learned
            self.residuals.learn(learned)
            if row in fit_rows:
                features = self.residuals.features()
                if features is not None:
                    healthy.append(features)
            elif row >= self.steps.baseline_step and learned.snapshot is not None:
                if not self.residuals.fitted:
                    if len(healthy) < 2:
                        raise ValueError("the residual monitor had no healthy window before the calibration span")
                    self.residuals.fit(healthy)
                score = self.residuals.score()
                if score is not None:
                    statistics.append(score.component_statistics)
        if not statistics:
            raise ValueError("no residual statistic in the calibration span")
        self.info = {**self._set_component_thresholds(statistics, times, false_alarms_per_hour),
                     "window_s": self.residuals.window_s,
                     "fitted_on_rows": [int(self.steps.warmup_steps), int(self.steps.baseline_step)],
                     "fit_windows": len(healthy), "calibrated_on_rows": [int(self.steps.baseline_step), len(values)]}
        return self.info

    def step(self, t: float, reading: np.ndarray):
        learned = self.monitor.learn(float(t), reading).learned
        self.residuals.learn(learned)
        if learned.snapshot is None:
            return None
        score = self.residuals.score()
        if score is None:
            return None
        return self._residual_conditions(float(t), score)

    def _residual_conditions(self, t: float, score) -> list[Condition]:
        """The implicated sensors' conditions; each one's residual kind is kept in ``kind_at``
        (``(t, sensor) -> kind``) for the residual-kind accuracy."""
        component = {"biased": 0, "noisy": 1, "flat": 1}
        kind_at = self.__dict__.setdefault("kind_at", {})
        out = []
        for i in score.implicated:
            kind_at[(t, self.names[i])] = score.kinds[i]
            out.append(Condition(TD_ALERT_KINDS[score.kinds[i]], (self.names[i],), "warning",
                                 float(abs(score.statistics[i])), float(score.thresholds[component[score.kinds[i]]])))
        return out


class HordeFrozenDetector(HordeDetector):
    """Residuals of a frozen copy of the service's Horde (:class:`engine.residuals.FrozenModelResidualMonitor`).

    The same ``monitor_for`` pipeline as ``horde`` learns every reading (the live Horde adapts to faults as it
    always does); at ``baseline_step`` (the end of the healthy span) a copy of its weights is frozen, and every
    later learned reading gives each GVF's TD error under that copy (the reading's active features and its
    normalised, held values as cumulants, taken from the pipeline: ``last_active`` and ``hold.held``, since
    ``LearnedReading`` does not carry them). Calibration stretch only: window statistics of every reading in
    the first ``frozen_fit_fraction`` of rows ``[baseline_step, split)`` propose the common-mode groups
    (:func:`engine.residuals.drift_groups`, ``frozen_drift_rate``) and fit the healthy level and scale; each
    component's threshold is set on the remaining rows, per snapshot, for half the target rate.
    """

    name = "horde_frozen"

    def __init__(self, config: SuiteConfig, dataset: Dataset, steps: DetectorSteps):
        from engine.residuals import FrozenModelResidualMonitor

        super().__init__(config, dataset, steps)
        self.residuals = FrozenModelResidualMonitor(len(self.names), gamma=self.monitor.pipeline.horde.gamma,
                                                    window_s=config.td_window_s,
                                                    attribution_ratio=config.attribution_ratio,
                                                    sensor_names=self.names)

    def _observe(self, t: float, reading: np.ndarray):
        learned = self.monitor.learn(float(t), reading).learned
        if self.residuals.frozen and not learned.skipped:
            pipeline = self.monitor.pipeline
            self.residuals.learn(learned, pipeline.last_active, pipeline.normalise(pipeline.hold.held))
        return learned

    def calibrate(self, times: np.ndarray, values: np.ndarray, false_alarms_per_hour: float) -> dict:
        from engine.residuals import drift_groups

        freeze_row = self.steps.baseline_step
        if not freeze_row < len(values) - 2:
            raise ValueError("the calibration stretch ends before the frozen model could be calibrated")
        fit_end = freeze_row + int(self.config.frozen_fit_fraction * (len(values) - freeze_row))
        fit_times, fit_statistics, statistics, rates = [], [], [], None
        for row, (t, reading) in enumerate(zip(times, values)):
            if row == freeze_row:
                pipeline = self.monitor.pipeline
                self.residuals.freeze(pipeline.horde.weights, pipeline.last_active)
            learned = self._observe(t, reading)
            if freeze_row <= row < fit_end:
                window = self.residuals.window_statistics()
                if window is not None:
                    fit_times.append(float(t))
                    fit_statistics.append(window)
            elif row >= fit_end:
                if not self.residuals.fitted:
                    if len(fit_statistics) < 3:
                        raise ValueError("the frozen-model monitor had too few healthy windows to fit")
                    if self.config.frozen_drift_rate is not None:
                        groups, rates = drift_groups(fit_times, fit_statistics, self.config.frozen_drift_rate)
                        self.residuals.groups = groups
                    self.residuals.fit(self.residuals.relative(np.asarray(fit_statistics)))
                if learned.snapshot is not None:
                    score = self.residuals.score()
                    if score is not None:
                        statistics.append(score.component_statistics)
        if not statistics:
            raise ValueError("no frozen-model residual statistic in the calibration span")
        groups = self.residuals.groups
        self.info = {**self._set_component_thresholds(statistics, times, false_alarms_per_hour),
                     "window_s": self.residuals.window_s, "frozen_at_row": int(freeze_row),
                     "fitted_on_rows": [int(freeze_row), int(fit_end)], "fit_windows": len(fit_statistics),
                     "groups": None if groups is None else [[self.names[i] for i in g] for g in groups],
                     "drift_rates_per_hour": None if rates is None else dict(zip(self.names, np.round(rates, 2).tolist())),
                     "drift_rate_limit": self.config.frozen_drift_rate,
                     "calibrated_on_rows": [int(fit_end), len(values)]}
        return self.info

    def step(self, t: float, reading: np.ndarray):
        learned = self._observe(t, reading)
        if learned.snapshot is None:
            return None
        score = self.residuals.score()
        if score is None:
            return None
        return HordeTDDetector._residual_conditions(self, float(t), score)


class HordewatchDetector(HordeDetector):
    """The product's detector: a :class:`engine.monitoring.HordeMonitor` with the step-size policy, the
    TD-error residuals (:func:`engine.monitoring.residuals_for`, ``td_window_s``) and the reading checks
    (:func:`engine.monitoring.checks_for`, the dataset's ranges as the registered ones), judged by exactly
    its :attr:`~engine.monitoring.MonitoredReading.conditions` over :data:`engine.monitoring.MONITOR_KINDS`:
    what the service would alert.

    Calibration stretch only. The residuals and checks calibrate themselves on the step-size baseline's
    healthy sample (rows ``[warmup_steps, baseline_step)``), the residuals also on the
    ``residual_calibration_s`` (600 s) of device time after it, thresholds included, as the service does;
    the suite sets nothing of theirs. The step-size threshold is set as ``horde``'s (what ``hordewatch
    calibrate`` on a healthy recording gives): on rows ``[baseline_step, split)``. The largest residual
    ``|z|`` per component on those rows is recorded (``info``) against the self-calibrated thresholds: the
    margin a device's own sample leaves, measured out of sample but still on calibration rows.
    """

    name = "hordewatch"
    kinds = MONITOR_KINDS

    def __init__(self, config: SuiteConfig, dataset: Dataset, steps: DetectorSteps):
        super().__init__(config, dataset, steps)
        pipeline = self.monitor.pipeline
        self.monitor = HordeMonitor(pipeline, self.monitor.policy,
                                    residuals_for(pipeline, window_s=config.td_window_s,
                                                  attribution_ratio=config.attribution_ratio),
                                    checks_for(pipeline))

    def calibrate(self, times: np.ndarray, values: np.ndarray, false_alarms_per_hour: float) -> dict:
        statistics, residual_maxima, fitted_at, held = [], [], None, []
        for t, row in zip(times, values):
            reading = self.monitor.learn(float(t), row)
            observation = reading.observation
            if observation is None:
                continue
            if observation.fitted is not None:
                fitted_at = observation.step
            elif observation.score is not None and fitted_at is not None:
                statistics.append(observation.score.device_statistic)
                if self.monitor.residuals.fitted:
                    score = self.monitor.residuals.score()
                    if score is not None:
                        residual_maxima.append(score.component_statistics)
                held.append(sorted({(c.kind, c.sensors[0]) for c in reading.conditions}))
        if fitted_at is None or not statistics:
            raise ValueError("the Horde's baseline was not fitted within the calibration stretch")
        hours = len(statistics) * self.steps.snapshot_every * self._period(times) / 3600.0
        tail = calibrate_threshold([np.asarray(statistics)], hours=hours, false_alarms_per_hour=false_alarms_per_hour,
                                   confidence=self.config.calibration_confidence)
        policy = policy_from_settings(self.names, settings_for(self.config, self.steps, tail))
        policy.load_state_dict(self.monitor.policy.state_dict())
        policy.versions_issued = self.monitor.policy.versions_issued
        self.monitor.policy = policy
        conditions_seen: dict[str, int] = {}
        for snapshot in held:
            for kind, _ in snapshot:
                conditions_seen[kind] = conditions_seen.get(kind, 0) + 1
        self.info = {"threshold": tail.threshold, "baseline_fitted_at_step": int(fitted_at),
                     "calibrated_on_rows": [int(self.steps.baseline_step), len(values)], "hours": hours,
                     "status": self.monitor.detector_status(),
                     "residual_maxima_after_baseline": (np.max(residual_maxima, axis=0).tolist()
                                                        if residual_maxima else None),
                     "conditions_after_baseline": conditions_seen}
        return self.info

    def step(self, t: float, reading: np.ndarray):
        return self.monitor.learn(float(t), reading).conditions


class ReadingDetector:
    """A raw-reading monitor (``fit``/``score``), evaluated once per snapshot interval: an interval alerts
    on the sensors implicated by any of its readings whose device statistic reaches the threshold."""

    def __init__(self, name: str, monitor, names, every: int, attribution_ratio: float, calibration,
                 confidence: float = 0.5):
        self.name, self.monitor, self.names, self.every = name, monitor, list(names), int(every)
        self.confidence = confidence
        self.ratio, self.calibration = attribution_ratio, calibration
        self.threshold = math.inf
        self._count, self._kinds = 0, {}
        self.info: dict = {}

    def _kind_of(self) -> list[str]:
        components = getattr(self.monitor, "components", None)
        if components is None:
            return ["falling"] * len(self.names)
        flat = components[1] >= components[[0, 2]].max(axis=0)
        return ["rising" if f else "falling" for f in flat]

    def calibrate(self, times, values, baseline_step: int, false_alarms_per_hour: float, period_s: float) -> dict:
        from bench.detection_methods import calibrate_river

        fit, rest = values[:baseline_step], values[baseline_step:]
        hours = len(rest) * period_s / 3600.0
        if self.calibration == "threshold":
            self.monitor.fit(fit)
            device = np.asarray(self.monitor.score_batch(rest).device)
            maxima = np.array([device[a:a + self.every].max() for a in range(0, len(device), self.every)])
            tail = calibrate_threshold([maxima], hours=hours, false_alarms_per_hour=false_alarms_per_hour,
                                       confidence=self.confidence)
            self.threshold = tail.threshold
            self.info = {"threshold": tail.threshold}
        else:  # River: its parameter from a grid; a drift is an alarm
            detector, parameter, grid = self.calibration
            params = {"stride": self.monitor.stride}
            chosen, rows = calibrate_river(detector, parameter, grid, [rest], fit, period_s, false_alarms_per_hour,
                                           **params)
            from bench.detection_methods import RiverDriftMonitor

            self.monitor = RiverDriftMonitor(detector, **{k: v for k, v in chosen.items() if k != "target_reached"})
            self.monitor.fit(fit)
            self.monitor.score_batch(rest)
            self.threshold = 0.5
            self.info = {parameter: chosen[parameter], "target_reached": chosen["target_reached"], "grid": rows}
        self.info.update(fitted_on_rows=[0, int(baseline_step)], calibrated_on_rows=[int(baseline_step), len(values)],
                         hours=hours)
        self._count, self._kinds = 0, {}
        return self.info

    def step(self, t: float, reading: np.ndarray):
        score = self.monitor.score(reading)
        if score.device >= self.threshold:
            top = float(np.max(score.sensor))
            if top > 0:
                kinds = self._kind_of()
                for i in np.flatnonzero(score.sensor >= self.ratio * top):
                    self._kinds.setdefault(int(i), kinds[i])
        self._count += 1
        if self._count % self.every:
            return None
        out, self._kinds = _conditions(self.names, self._kinds), {}
        return out


def make_detector(name: str, config: SuiteConfig, dataset: Dataset, steps: DetectorSteps):
    from bench.detection_methods import RiverDriftMonitor

    names = dataset.stream.sensor_names
    if name == "horde":
        return HordeDetector(config, dataset, steps)
    if name == "horde_td":
        return HordeTDDetector(config, dataset, steps)
    if name == "horde_frozen":
        return HordeFrozenDetector(config, dataset, steps)
    if name == "hordewatch":
        return HordewatchDetector(config, dataset, steps)
    if name == "rolling":
        return ReadingDetector(name, RollingRule(), names, steps.snapshot_every, config.attribution_ratio, "threshold",
                               config.calibration_confidence)
    if name == "pca":
        return ReadingDetector(name, PCAMonitor(), names, steps.snapshot_every, config.attribution_ratio, "threshold",
                               config.calibration_confidence)
    thin = (lambda grid: grid[::2]) if config.quick else (lambda grid: grid)
    if name == "adwin":
        return ReadingDetector(name, RiverDriftMonitor("ADWIN"), names, steps.snapshot_every, 0.5,
                               ("ADWIN", "delta", thin(ADWIN_DELTAS)))
    if name == "kswin":
        stride = max(1, round(config.kswin_period_s / dataset.period_s))
        return ReadingDetector(name, RiverDriftMonitor("KSWIN", stride=stride), names, steps.snapshot_every, 0.5,
                               ("KSWIN", "alpha", thin(KSWIN_ALPHAS)))
    raise ValueError(f"unknown method {name!r}; methods: {list(METHODS)}")


def calibrate_detector(detector, dataset: Dataset, steps: DetectorSteps, config: SuiteConfig) -> dict:
    """Calibrate on the calibration stretch ONLY (rows ``[0, split)``: only those rows are passed)."""
    rows = slice(0, dataset.split)
    times, values = dataset.stream.times[rows], dataset.stream.values[rows]
    rate = config.false_alarms_per_24h / 24.0
    if isinstance(detector, HordeDetector):
        return detector.calibrate(times, values, rate)
    return detector.calibrate(times, values, steps.baseline_step, rate, dataset.period_s)


# ---------------------------------------------------------------------------- faults
@dataclass(frozen=True)
class FaultRun:
    """One injected fault: a class and magnitude, ONE sensor, rows ``[onset, end)``."""

    fault_class: str
    magnitude: float
    sensor: int
    onset: int
    end: int
    state: str  # "moving" | "resting"
    seed: int

    def build(self, profile: SensorProfile):
        """The fault on a slice of the stream starting one row before onset (its row 0 is healthy)."""
        cls = FAULT_SUITE[self.fault_class]
        return cls([self.sensor], self.magnitude, profile, start=1, seed=self.seed)

    def faulty_readings(self, values: np.ndarray, profile: SensorProfile) -> np.ndarray:
        """Rows ``[onset, end)`` with the fault injected (only column ``sensor`` differs)."""
        return self.build(profile).apply(values[self.onset - 1:self.end])[1:]


def plan_faults(config: SuiteConfig, dataset: Dataset, profile: SensorProfile) -> tuple[list[FaultRun], dict]:
    stream, split = dataset.stream, dataset.split
    times = stream.times
    rule = MotionRule().fit(stream.values[:split], times[:split], 60.0)
    fault_rows = int(np.ceil(config.fault_s / dataset.period_s))
    last = stream.n_steps - fault_rows - 1
    onsets = []
    for s, state in enumerate(("moving", "resting")):
        drawn = draw_onsets(stream.values, config.onsets, state, rule, seed=config.seed + s, first=split + 1,
                            last=last, times=times, max_gap_s=60.0)
        onsets += [(int(o), state) for o in drawn]
    movable = np.flatnonzero(profile.span > np.maximum(profile.step, 1e-12))
    rng = np.random.default_rng(config.seed + 1000)
    sensors = rng.choice(movable, size=len(onsets), replace=len(movable) < len(onsets))
    runs = []
    for i, ((onset, state), sensor) in enumerate(zip(onsets, sensors)):
        end = int(np.searchsorted(times, times[onset] + config.fault_s))
        end = min(max(end, onset + 1), stream.n_steps)
        for name in config.classes:
            for m, magnitude in enumerate(config.magnitudes(name)):
                seed = zlib.crc32(f"{config.seed}:{i}:{name}:{m}".encode())
                runs.append(FaultRun(name, float(magnitude), int(sensor), onset, end, state, seed))
    return runs, {"onsets": onsets, "sensors": [int(s) for s in sensors], "motion_rule_window": rule.window}


# ---------------------------------------------------------------------------- running
def run_method(detector, dataset: Dataset, runs: list[FaultRun], profile: SensorProfile, config: SuiteConfig) -> dict:
    """Stream the evaluation stretch healthy (false alarms), and each fault run from its onset's state."""
    stream = dataset.stream
    times, values = stream.times, stream.values
    book = AlertBook(config.pending_s, config.resolve_s)
    kinds = getattr(detector, "kinds", DETECTOR_KINDS)
    by_onset: dict[int, list[FaultRun]] = {}
    for run in runs:
        by_onset.setdefault(run.onset, []).append(run)
    saved = {}
    for row in range(dataset.split, stream.n_steps):
        if row in by_onset:
            saved[row] = (copy.deepcopy(detector), copy.deepcopy(book))
        conditions = detector.step(times[row], values[row])
        if conditions is not None:
            book.observe(conditions, kinds, float(times[row]))
    healthy_firing = [tr for tr in book.transitions if tr.new_state == "firing"]
    results = []
    for onset, group in by_onset.items():
        for run in group:
            branch, branch_book = copy.deepcopy(saved[onset][0]), copy.deepcopy(saved[onset][1])
            before = len(branch_book.transitions)
            faulty = run.faulty_readings(values, profile)
            for k, row in enumerate(range(run.onset, run.end)):
                conditions = branch.step(times[row], faulty[k])
                if conditions is not None:
                    branch_book.observe(conditions, kinds, float(times[row]))
            kind_at = getattr(branch, "kind_at", None)
            fired = [{"kind": tr.kind, "sensors": list(tr.sensors), "t": tr.device_t - float(times[onset]),
                      **({} if kind_at is None or len(tr.sensors) != 1 else
                         {"residual_kind": kind_at.get((float(tr.device_t), tr.sensors[0]))})}
                     for tr in branch_book.transitions[before:] if tr.new_state == "firing"]
            results.append({**asdict(run), "fired": fired})
    return {"healthy_fired": len(healthy_firing), "runs": results,
            "healthy_alerts": [{"kind": tr.kind, "sensors": list(tr.sensors), "t": tr.device_t} for tr in healthy_firing]}


# ---------------------------------------------------------------------------- scoring
def poisson_upper(count: int, confidence: float = 0.95) -> float:
    """One-sided upper bound of a Poisson mean after ``count`` events (0 events: -ln(0.05) = 3.0)."""
    if count == 0:
        return -math.log(1.0 - confidence)
    low, high = float(count), float(count) + 10.0 * math.sqrt(count) + 10.0

    def cdf(mean):
        term, total = math.exp(-mean), math.exp(-mean)
        for k in range(1, count + 1):
            term *= mean / k
            total += term
        return total

    for _ in range(200):
        middle = 0.5 * (low + high)
        low, high = (middle, high) if cdf(middle) > 1.0 - confidence else (low, middle)
    return 0.5 * (low + high)


def false_alarm_rate(count: int, hours: float) -> dict:
    return {"count": int(count), "hours": hours, "per_24h": count / hours * 24.0,
            "upper_95_per_24h": poisson_upper(count) / hours * 24.0}


def magnitude_at(magnitudes, fractions, target: float = 0.9):
    """The magnitude at which ``target`` are detected: linear between the grid points (mild to severe)
    where the curve first reaches it; the mildest if it does there; None if never ("not reached")."""
    for i, fraction in enumerate(fractions):
        if fraction >= target:
            if i == 0:
                return float(magnitudes[0])
            f0, f1 = fractions[i - 1], fraction
            m0, m1 = magnitudes[i - 1], magnitudes[i]
            return float(m0 + (target - f0) / (f1 - f0) * (m1 - m0))
    return None


def judge_run(run: dict, names, detect_within_s: float) -> dict:
    """A fault run's verdict over every alert that fired in it, until its end."""
    target = names[run["sensor"]]
    naming = [a for a in run["fired"] if target in a["sensors"]]
    in_time = [a["t"] for a in naming if 0.0 <= a["t"] <= detect_within_s]
    expected = EXPECTED_KIND.get(run["fault_class"])
    if run.get("method") == "hordewatch":
        monitor_kinds = EXPECTED_MONITOR_KINDS.get(run["fault_class"])
        return {"detected": bool(in_time), "delay_s": min(in_time) if in_time else None,
                "alerts": len(run["fired"]), "correct": len(naming), "named": bool(naming),
                "kind_right": sum(a["kind"] in monitor_kinds for a in naming) if monitor_kinds else None,
                "residual_kind_right": None, "residual_kinds": [], "kinds": [a["kind"] for a in naming]}
    residual = EXPECTED_RESIDUAL_KIND.get(run["fault_class"])
    return {"detected": bool(in_time), "delay_s": min(in_time) if in_time else None,
            "alerts": len(run["fired"]), "correct": len(naming), "named": bool(naming),
            "kind_right": sum(a["kind"] == expected for a in naming) if expected else None,
            "residual_kind_right": sum(a.get("residual_kind") == residual for a in naming) if residual else None,
            "residual_kinds": [a.get("residual_kind") for a in naming], "kinds": [a["kind"] for a in naming]}


def score(method_results: dict, dataset: Dataset, config: SuiteConfig, method: str, hours: float) -> dict:
    names = dataset.stream.sensor_names
    out = {"false_alarms": false_alarm_rate(method_results["healthy_fired"], hours), "classes": {}}
    by_kind: dict[str, int] = {}
    for alert in method_results.get("healthy_alerts", []):
        by_kind[alert["kind"]] = by_kind.get(alert["kind"], 0) + 1
    out["false_alarms"]["by_kind"] = by_kind
    out["false_alarms"]["alerts"] = method_results.get("healthy_alerts", [])
    for name in config.classes:
        runs = [r for r in method_results["runs"] if r["fault_class"] == name]
        verdicts = [judge_run({**r, "method": method}, names, config.detect_within_s) for r in runs]
        delays = [v["delay_s"] for v in verdicts if v["detected"]]
        alerts, correct = sum(v["alerts"] for v in verdicts), sum(v["correct"] for v in verdicts)
        grid = config.magnitudes(name)
        curve = [float(np.mean([v["detected"] for r, v in zip(runs, verdicts) if r["magnitude"] == m]))
                 for m in grid]
        kind = residual_kind = None
        expected = EXPECTED_MONITOR_KINDS if method == "hordewatch" else EXPECTED_KIND
        if method in KINDED and name in expected and correct:
            kind = sum(v["kind_right"] for v in verdicts) / correct
        if method in RESIDUAL_KINDED and name in EXPECTED_RESIDUAL_KIND and correct:
            residual_kind = sum(v["residual_kind_right"] for v in verdicts) / correct
        residual_kinds, alert_kinds = {}, {}
        for v in verdicts:
            for k in v.get("kinds", []):
                alert_kinds[k] = alert_kinds.get(k, 0) + 1
            for k in v["residual_kinds"]:
                if k is not None:
                    residual_kinds[k] = residual_kinds.get(k, 0) + 1
        by_state = {state: [v["detected"] for r, v in zip(runs, verdicts) if r["state"] == state]
                    for state in ("moving", "resting")}
        out["classes"][name] = {
            "runs": len(runs), "detected": float(np.mean([v["detected"] for v in verdicts])) if runs else None,
            **{f"detected_{state}": float(np.mean(d)) if d else None for state, d in by_state.items()},
            "delay_median_s": float(np.median(delays)) if delays else None,
            "delay_p90_s": float(np.percentile(delays, 90)) if delays else None,
            "attribution_precision": correct / alerts if alerts else None,
            "attribution_recall": float(np.mean([v["named"] for v in verdicts])) if runs else None,
            "kind_accuracy": kind, "residual_kind_accuracy": residual_kind,
            "residual_kinds": residual_kinds if method in RESIDUAL_KINDED else None, "alert_kinds": alert_kinds,
            "magnitudes": list(grid), "curve": curve,
            "magnitude_90": magnitude_at(grid, curve),
        }
    return out


# ---------------------------------------------------------------------------- the driver
def run_dataset(dataset: Dataset, config: SuiteConfig, log=print) -> dict:
    started = time.perf_counter()
    steps = detector_steps(config, dataset)
    calibration_rows = slice(0, dataset.split)
    profile = SensorProfile.estimate(dataset.stream.values[calibration_rows], dataset.stream.times[calibration_rows],
                                     sensor_names=dataset.stream.sensor_names, max_gap_s=60.0)
    runs, plan = plan_faults(config, dataset, profile)
    evaluation_hours = dataset.hours(slice(dataset.split, dataset.n))
    result = {"dataset": dataset.name, "source": dataset.source, "split_rule": dataset.split_rule,
              "rows": dataset.n, "sensors": dataset.stream.n_sensors, "sample_period_s": dataset.period_s,
              "split": dataset.split, "calibration_hours": dataset.hours(calibration_rows),
              "evaluation_hours": evaluation_hours, "detector_steps": asdict(steps),
              "plan": {**plan, "runs": len(runs)}, "calibration": {}, "methods": {}, "seconds": {}}
    log(f"{dataset.name}: {dataset.n} rows x {dataset.stream.n_sensors} sensors, split at row {dataset.split} "
        f"({result['calibration_hours']:.2f} h calibrate, {evaluation_hours:.2f} h evaluate), {len(runs)} fault runs")
    for method in config.methods:
        t0 = time.perf_counter()
        detector = make_detector(method, config, dataset, steps)
        result["calibration"][method] = calibrate_detector(detector, dataset, steps, config)
        raw = run_method(detector, dataset, runs, profile, config)
        result["methods"][method] = score(raw, dataset, config, method, evaluation_hours)
        result["methods"][method]["raw_runs"] = raw["runs"]
        result["seconds"][method] = time.perf_counter() - t0
        fa = result["methods"][method]["false_alarms"]
        log(f"  {method}: {fa['count']} false alarms in {fa['hours']:.2f} h, "
            f"{result['seconds'][method]:.1f} s")
    result["seconds"]["total"] = time.perf_counter() - started
    return result


def _f(value, fmt="{:.2f}", none="—"):
    return none if value is None else fmt.format(value)


def markdown(results: list[dict], config: SuiteConfig) -> str:
    lines = [f"Fault suite ({'quick' if config.quick else 'full'}): detected within "
             f"{config.detect_within_s / 60:g} min of device time, every method calibrated on the calibration "
             f"stretch for {config.false_alarms_per_24h:g} false alarm per 24 h; one sensor per fault; "
             f"{config.onsets} moving + {config.onsets} resting onsets; faults last {config.fault_s / 60:g} min.", ""]
    for r in results:
        lines += [f"### {r['dataset']}", "",
                  f"{r['rows']} rows x {r['sensors']} sensors at {r['sample_period_s']:.3f} s; split: {r['split_rule']}; "
                  f"calibration {r['calibration_hours']:.2f} h (rows 0-{r['split'] - 1}), evaluation "
                  f"{r['evaluation_hours']:.2f} h (rows {r['split']}-{r['rows'] - 1}). Detector: snapshot every "
                  f"{r['detector_steps']['snapshot_every']} readings, warm-up {r['detector_steps']['warmup_steps']}, "
                  f"span {r['detector_steps']['span_steps']}. Source: {r['source']}.", "",
                  "| method | false alarms | healthy eval h | per 24 h | 95 % upper per 24 h |", "|---|---|---|---|---|"]
        for method, m in r["methods"].items():
            fa = m["false_alarms"]
            kinds = ", ".join(f"{k} {n}" for k, n in sorted(fa.get("by_kind", {}).items()))
            lines.append(f"| {method} | {fa['count']}{f' ({kinds})' if kinds else ''} | {fa['hours']:.2f} | "
                         f"{fa['per_24h']:.1f} | {fa['upper_95_per_24h']:.1f} |")
        lines += ["", "| class | method | detected ≤ 10 min | moving / resting | delay median s | p90 s | "
                      "attr. precision | attr. recall | kind acc. | curve (magnitude: fraction) | 90 % at |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for name in config.classes:
            for method, m in r["methods"].items():
                c = m["classes"][name]
                curve = ", ".join(f"{g:g}: {f:.2f}" for g, f in zip(c["magnitudes"], c["curve"]))
                lines.append(f"| {name} | {method} | {_f(c['detected'])} | {_f(c['detected_moving'])} / "
                             f"{_f(c['detected_resting'])} | {_f(c['delay_median_s'], '{:.0f}')} | "
                             f"{_f(c['delay_p90_s'], '{:.0f}')} | {_f(c['attribution_precision'])} | "
                             f"{_f(c['attribution_recall'])} | {_f(c['kind_accuracy'])} | {curve} | "
                             f"{_f(c['magnitude_90'], '{:.3g}', 'not reached')} |")
        residual = [(name, method, m["classes"][name]) for name in config.classes for method, m in r["methods"].items()
                    if method in RESIDUAL_KINDED and m["classes"][name].get("residual_kinds")]
        if residual:
            lines += ["", "Residual kinds of the alerts naming the faulty sensor (expected: "
                      + ", ".join(f"{k} {v}" for k, v in EXPECTED_RESIDUAL_KIND.items() if k in config.classes) + "):",
                      "", "| class | method | residual kind acc. | kinds (alerts) |", "|---|---|---|---|"]
            for name, method, c in residual:
                kinds = ", ".join(f"{k} {n}" for k, n in sorted(c["residual_kinds"].items()))
                lines.append(f"| {name} | {method} | {_f(c.get('residual_kind_accuracy'))} | {kinds} |")
        lines.append("")
    lines += ["Magnitude units: " + "; ".join(f"{k}: {UNITS[k]}" for k in config.classes), ""]
    return "\n".join(lines)


_FACTORIES: list = []
_CONFIG: SuiteConfig | None = None


def _run_factory(index: int) -> dict:
    return run_dataset(_FACTORIES[index](), _CONFIG, log=lambda message: print(message, flush=True))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="bench/detection.py suite", description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 magnitudes per class, 1+1 onsets, 10-min faults, "
                        "a short MPL stretch (a few minutes)")
    parser.add_argument("--mpl-seeds", type=int, nargs="*", help="simulated MPL sessions (default 1 2 3; quick: 1)")
    parser.add_argument("--mpl-calibration-hours", type=float)
    parser.add_argument("--mpl-evaluation-hours", type=float)
    parser.add_argument("--ur3", type=Path, default=UR3_PATH, help="the UR3 CobotOps CSV ('none': leave it out)")
    parser.add_argument("--data", type=Path, nargs="*", default=[], metavar="CSV", help="more recordings (dialect flags)")
    parser.add_argument("--calibration-data", type=Path, nargs="*", metavar="CSV",
                        help="with --data: one calibration file per --data file (split by file)")
    parser.add_argument("--split-hours", type=float, help="with --data: calibration = the first H hours")
    parser.add_argument("--onsets", type=int, help="onsets per state (moving, resting)")
    parser.add_argument("--fault-minutes", type=float)
    parser.add_argument("--methods", nargs="+", choices=METHODS)
    parser.add_argument("--classes", nargs="+", choices=list(FAULT_SUITE))
    parser.add_argument("--false-alarms-per-24h", type=float)
    parser.add_argument("--kswin-period", type=float, help="seconds of device time between KSWIN updates")
    parser.add_argument("--frozen-drift-rate", help="horde_frozen: drift_groups' rate in healthy standard deviations "
                        "per hour (default 50; 'none': every sensor relative to the median GVF)")
    parser.add_argument("--jobs", type=int, default=1, help="datasets learned in parallel processes")
    parser.add_argument("--out", type=Path, default=Path("bench-results/detection-suite"),
                        help="writes DIR/results.json and DIR/results.md")
    add_dialect_arguments(parser)
    args = parser.parse_args(argv)
    config = SuiteConfig(**QUICK) if args.quick else SuiteConfig()
    overrides = {"onsets": args.onsets, "fault_s": args.fault_minutes and args.fault_minutes * 60,
                 "methods": args.methods and tuple(args.methods), "classes": args.classes and tuple(args.classes),
                 "false_alarms_per_24h": args.false_alarms_per_24h, "kswin_period_s": args.kswin_period}
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    if args.frozen_drift_rate is not None:
        rate = None if args.frozen_drift_rate.lower() == "none" else float(args.frozen_drift_rate)
        if rate is not None and not rate > 0:
            parser.error("--frozen-drift-rate must be positive or 'none'")
        config = replace(config, frozen_drift_rate=rate)
    seeds = args.mpl_seeds if args.mpl_seeds is not None else ([1] if args.quick else [1, 2, 3])
    cal_h = args.mpl_calibration_hours or (0.75 if args.quick else 4.0)
    eval_h = args.mpl_evaluation_hours or (0.4 if args.quick else 8.0)
    datasets = [lambda seed=seed: mpl_dataset(seed, cal_h, eval_h) for seed in seeds]
    if str(args.ur3).lower() != "none":
        if not args.ur3.exists():
            parser.error(f"{args.ur3} not found (--ur3 none to leave the UR3 recording out)")
        datasets.append(lambda: ur3_dataset(args.ur3))
    if args.calibration_data and len(args.calibration_data) != len(args.data):
        parser.error("--calibration-data needs one file per --data file")
    if args.data:
        dialect = dialect_from_args(args)
        for i, path in enumerate(args.data):
            if args.calibration_data:
                datasets.append(lambda p=path, c=args.calibration_data[i]: by_file_dataset(
                    p.name, read_csv(c, dialect), read_csv(p, dialect), source=str(p)))
            else:
                datasets.append(lambda p=path: recording_dataset(p.name, read_csv(p, dialect),
                                                                 split_hours=args.split_hours, source=str(p)))
    started = time.perf_counter()
    global _FACTORIES, _CONFIG
    _FACTORIES, _CONFIG = datasets, config
    if args.jobs > 1 and len(datasets) > 1:  # one dataset per process (fork: the factories are inherited)
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(min(args.jobs, len(datasets))) as pool:
            results = pool.map(_run_factory, range(len(datasets)), chunksize=1)
    else:
        results = [_run_factory(i) for i in range(len(datasets))]
    text = markdown(results, config)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps({"config": {k: v for k, v in asdict(config).items()
                                                                  if k != "profile"},
                                                       "results": results,
                                                       "seconds": time.perf_counter() - started},
                                                      indent=1, default=float))
    (args.out / "results.md").write_text(text)
    print(f"wrote {args.out / 'results.json'} and {args.out / 'results.md'} "
          f"in {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
