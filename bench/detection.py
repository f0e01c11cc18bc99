"""Detection benchmark: step-size divergence against two raw-reading baselines, same streams.

Simulated MPL sessions (:class:`engine.mpl.MPLSession`) are learned by the service's own
code, in memory: each device is an :class:`engine.monitoring.HordeMonitor` (the pipeline with
the MPL's declared ranges, the baseline policy and detector, built by
``app.monitoring.detection.monitor_for`` as ``hordewatch calibrate`` builds them) and an
:class:`engine.alerting.AlertBook` (the lifecycle ``app.alerts.service`` persists).
:class:`BenchConfig`'s service-side fields default to :class:`app.config.Settings`' and become
a ``Settings`` (:meth:`BenchConfig.settings`). ``tests/test_one_pipeline.py`` streams one
recording through a real server and through :class:`MonitoredStream` and gets the same
snapshots, baselines and alert transitions.

Protocol
--------
* **Calibration** on separate healthy seeds, for 1 false alarm per 8 hours (the step-size
  method and the variance rule with :func:`engine.detection.calibrate_threshold`, ADWIN by
  choosing its ``delta`` from a grid).
* **Evaluation** on other seeds: a healthy run per seed (false alarms per hour after the
  baseline) and fault runs branched from it (the HordeMonitor and AlertBook deep-copied) at
  random times after the baseline, each continuing ``fault_minutes``: stuck and broken, in
  the elbow group and in another random joint group.
* **Learned once, judged many times.** Every run is learned live with the service's shipped
  detector settings and records each snapshot's per-GVF log step-size means. The calibrated
  threshold, the sweep and ``--from-records`` re-run the same policy (``policy_from_settings``)
  and AlertBook over the recorded means (they do not depend on threshold, window or
  attribution); every run checks that re-running the shipped settings gives the live alerts.
* **Faults**, relative to each sensor's declared range: broken = N(centre, 3 x range) (the
  paper's N(0, 10) on sensors of range about 3, clipped by the normaliser); stuck =
  N(low + u x range, 0.005 x range), u ~ U(0.05, 0.95) per fault instance.
* **Alerts**: one condition per (kind, sensor), firing once held for ``pending_s`` of device
  time, resolved once absent for ``resolve_s``. A fault is detected when an alert that
  implicates one of its sensors starts firing within 60 min of onset.

Baselines, on the pipeline's normalised readings (``HordePipeline.normalise``):

* ``variance``: per sensor, the log std of each snapshot interval's readings against that
  sensor's healthy [0.1 %, 99.9 %] quantiles, in units of its healthy spread: too low =
  stuck-like ("rising"), too high = broken-like ("falling"); the margin calibrated as above.
* ``adwin``: River's ADWIN per sensor on the log10 mean absolute increment of each
  ``adwin_block``-step block, mapped to [0, 1]; a drift is an alert at once (no pending
  time); kind from whether the level went down ("rising") or up ("falling").

One file over 400 lines: a script run on its own whose parts (fault drawing, the two
baselines, judging, scoring, tables) only this benchmark uses.

Usage::

    python bench/detection.py --quick            # a few minutes on one core
    python bench/detection.py --jobs 2 --out /tmp/detection

Writes ``DIR/results.json``, ``DIR/results.md`` and ``DIR/records.pkl``; prints the markdown table.
"""

from __future__ import annotations

import os

# One thread per process: the machine's cores are shared; parallelism is --jobs processes.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import multiprocessing  # noqa: E402
import pickle  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass, field, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.config import Settings  # noqa: E402
from app.monitoring.detection import monitor_for  # noqa: E402
from app.monitoring.detection import policy_from_settings  # noqa: E402
from engine.alerting import AlertBook, Condition, Transition  # noqa: E402
from engine.detection import TailCalibration, calibrate_threshold  # noqa: E402
from engine.faults import Broken, Stuck  # noqa: E402
from engine.monitoring import DETECTOR_KINDS, HordeMonitor  # noqa: E402
from engine.mpl import JOINTS, MPL_SENSORS, SENSOR_GROUPS, SENSOR_NAMES, STEP_SECONDS, MPLSession  # noqa: E402
from engine.profile import EngineProfile  # noqa: E402

LOW = np.array([spec.low for spec in MPL_SENSORS])
HIGH = np.array([spec.high for spec in MPL_SENSORS])
SENSOR_INDEX = {name: index for index, name in enumerate(SENSOR_NAMES)}
#: The MPL's sensors as a device's sensor spec (name and declared range).
MPL_SENSOR_SPECS = [{"name": spec.name, "low": spec.low, "high": spec.high} for spec in MPL_SENSORS]
FAULT_KINDS = ("stuck", "broken")
PLACES = ("elbow", "other")
#: The alert kind each fault should raise.
EXPECTED_KIND = {"stuck": "rising", "broken": "falling"}
#: Joint groups a fault "elsewhere" is drawn from (4 sensors each, like the elbow).
OTHER_GROUPS = tuple(joint.name for joint in JOINTS if joint.name != "elbow")
METHODS = ("step_size", "variance", "adwin")


def _service(name: str):
    """The service's default for a setting (app.config.Settings), never the environment's."""
    return Settings.model_fields[name].default


#: The shipped calibration (app/config.py): what the live runs are learned with.
SHIPPED_CALIBRATION = {name: _service(name) for name in (
    "detection_threshold", "detection_tail_level", "detection_tail_scale",
    "detection_tail_excursions_per_hour", "detection_tail_snapshots_per_hour")}


@dataclass(frozen=True)
class BenchConfig:
    """Everything a benchmark run depends on.

    The first block is the service's side, each defaulting to the service's setting
    (``profile``: :class:`engine.profile.EngineProfile`'s defaults, which are the service's
    ``Settings().engine_profile()``); :meth:`settings` turns it into the ``Settings`` a server
    would run with. The rest is the benchmark's own.
    """

    profile: EngineProfile = EngineProfile()
    snapshot_every: int = _service("histogram_every_steps")
    warmup_steps: int = _service("baseline_warmup_steps")
    span_steps: int = _service("baseline_span_steps")
    window: int = _service("detection_window_snapshots")
    attribution_ratio: float = _service("detection_attribution_ratio")
    critical_factor: float = _service("detection_critical_factor")
    pending_s: float = _service("alert_pending_seconds")
    resolve_s: float = _service("alert_resolve_seconds")

    false_alarms_per_hour: float = 1 / 8
    detect_within_s: float = 3600.0
    calibration_seeds: tuple[int, ...] = (101, 102, 103)
    calibration_hours: float = 4.0
    eval_seeds: tuple[int, ...] = (1, 2, 3)
    healthy_hours: float = 8.0
    faults_per_category: int = 4
    fault_minutes: float = 60.0
    fault_seed: int = 0
    variance_quantiles: tuple[float, float] = (0.001, 0.999)
    adwin_block: int = 10
    adwin_clock: int = 4
    adwin_deltas: tuple[float, ...] = (1e-1, 1e-2, 1e-3, 1e-5, 1e-8, 1e-12, 1e-20, 1e-40)
    sweep_windows: tuple[int, ...] = (5, 10, 20)
    sweep_ratios: tuple[float, ...] = (0.3, 0.5, 0.8)
    step_s: float = STEP_SECONDS

    @property
    def baseline_steps(self) -> int:
        """The learning step at which the automatic baseline is fitted (warm-up + span)."""
        return self.warmup_steps + self.span_steps

    @property
    def pending_snapshots(self) -> int:
        """The pending time in snapshot intervals (60 s / 26.5 s -> 3)."""
        return math.ceil(self.pending_s / (self.snapshot_every * self.step_s))

    def settings(self, window: int | None = None, attribution_ratio: float | None = None,
                 tail: TailCalibration | None = None) -> Settings:
        """The service's settings for this configuration (optionally another window, attribution
        ratio or calibration; without ``tail``, the shipped calibration). Every setting the
        detector and the alerts read is given, so the environment changes none of them."""
        calibration = SHIPPED_CALIBRATION if tail is None else {
            "detection_threshold": tail.threshold, "detection_tail_level": tail.level,
            "detection_tail_scale": tail.scale, "detection_tail_excursions_per_hour": tail.excursions_per_hour,
            "detection_tail_snapshots_per_hour": tail.snapshots_per_hour}
        return Settings(
            _env_file=None, histogram_every_steps=self.snapshot_every, baseline_warmup_steps=self.warmup_steps,
            baseline_span_steps=self.span_steps,
            detection_window_snapshots=self.window if window is None else window,
            detection_attribution_ratio=self.attribution_ratio if attribution_ratio is None else attribution_ratio,
            detection_critical_factor=self.critical_factor, alert_pending_seconds=self.pending_s,
            alert_resolve_seconds=self.resolve_s, **calibration)


QUICK = dict(calibration_seeds=(101, 102), calibration_hours=2.0, eval_seeds=(1,), healthy_hours=3.0,
             faults_per_category=2, fault_minutes=20.0, sweep_windows=(5, 10, 20), sweep_ratios=(0.5,))


@dataclass(frozen=True)
class FaultSpec:
    """One fault instance of an evaluation run."""

    kind: str  # "stuck" | "broken"
    place: str  # "elbow" | "other"
    group: str  # the SENSOR_GROUPS name
    onset: int  # first faulty reading (index in the stream)
    duration: int  # readings after onset the fault run continues
    level: float | None  # stuck: where in its range each sensor reads
    seed: int

    @property
    def sensors(self) -> tuple[int, ...]:
        return tuple(SENSOR_GROUPS[self.group])

    @property
    def category(self) -> str:
        return f"{self.kind}/{self.place}"

    def build(self):
        if self.kind == "stuck":
            return Stuck.relative_to_range(self.group, start=self.onset, level=self.level, seed=self.seed)
        return Broken.relative_to_range(self.group, start=self.onset, seed=self.seed)


def draw_faults(config: BenchConfig, seed: int, n_healthy: int) -> list[FaultSpec]:
    """Fault instances for one evaluation seed: ``faults_per_category`` of each category."""
    rng = np.random.default_rng([config.fault_seed, seed])
    duration = int(round(config.fault_minutes * 60 / config.step_s))
    first = config.baseline_steps + config.window * config.snapshot_every  # the detector is scoring
    last = max(first + 1, n_healthy - duration)
    faults = []
    for kind in FAULT_KINDS:
        for place in PLACES:
            for _ in range(config.faults_per_category):
                group = "elbow" if place == "elbow" else str(rng.choice(OTHER_GROUPS))
                level = float(rng.uniform(0.05, 0.95)) if kind == "stuck" else None
                onset = int(rng.integers(first, last))
                faults.append(FaultSpec(kind, place, group, onset, duration, level, int(rng.integers(2**31))))
    return sorted(faults, key=lambda fault: fault.onset)


# ---------------------------------------------------------------------------- learning
def adwin_input(mean_increments: np.ndarray) -> np.ndarray:
    """What ADWIN is fed: the block's log10 mean absolute increment, mapped from [-9, 0] to [0, 1].

    ADWIN's cut bound is absolute (made for values in [0, 1], such as error rates): fed raw
    increments of 1e-4 it never cuts. On a log scale, the rest noise (about 1e-4), movement
    (1e-2) and a broken sensor (0.5) are all well inside [0, 1].
    """
    return np.clip((np.log10(mean_increments + 1e-9) + 9.0) / 9.0, 0.0, 1.0)


class RawBaselines:
    """The raw-reading baselines' state, fed the pipeline's normalised readings one at a time:
    the current block of readings (variance rule) and one ADWIN per delta and sensor."""

    def __init__(self, config: BenchConfig, n_sensors: int):
        from river.drift import ADWIN

        self.config = config
        self.block = np.zeros((config.snapshot_every, n_sensors))
        self.block_fill = 0
        self.previous: np.ndarray | None = None
        self.increment_sum = np.zeros(n_sensors)
        self.increment_count = 0
        self.adwin_fast = self.adwin_slow = np.zeros(n_sensors)
        self.adwin_fed = False
        self.adwins = [[ADWIN(delta=delta, clock=config.adwin_clock) for _ in range(n_sensors)]
                       for delta in config.adwin_deltas]
        self.events: list[tuple[int, int, int, int]] = []  # (reading index, delta index, sensor, direction)

    def see(self, index: int, observation: np.ndarray) -> None:
        self.block[self.block_fill] = observation
        self.block_fill = (self.block_fill + 1) % self.config.snapshot_every
        if self.previous is not None:
            self.increment_sum += np.abs(observation - self.previous)
            self.increment_count += 1
            if self.increment_count == self.config.adwin_block:
                self._feed_adwin(index, adwin_input(self.increment_sum / self.increment_count))
                self.increment_sum[:] = 0.0
                self.increment_count = 0
        self.previous = observation

    def block_log_std(self) -> np.ndarray:
        return np.log(self.block.std(axis=0) + 1e-12)

    def _feed_adwin(self, index: int, values: np.ndarray) -> None:
        # A drift's direction: the recent level (a fast running mean, this block included)
        # against the level before (a slow one). ADWIN's own estimate is no use for it: after
        # a cut it still averages mostly the old regime.
        if not self.adwin_fed:
            self.adwin_fast, self.adwin_slow, self.adwin_fed = values.copy(), values.copy(), True
        self.adwin_fast = self.adwin_fast + (values - self.adwin_fast) / 4
        rising = (self.adwin_fast > self.adwin_slow).tolist()
        inputs = values.tolist()
        for d, bank in enumerate(self.adwins):
            for sensor, detector in enumerate(bank):
                detector.update(inputs[sensor])
                if detector.drift_detected:
                    self.events.append((index, d, sensor, 1 if rising[sensor] else -1))
        self.adwin_slow = self.adwin_slow + (values - self.adwin_slow) / 64


class MonitoredStream:
    """One device as the service runs it, in memory: a HordeMonitor and its AlertBook, fed raw
    readings; what it records; branchable (:meth:`clone`) at any reading.

    At every snapshot it records the step, device time, per-GVF log means, the device
    statistic, threshold and baseline version (as the service's ``step_size_snapshots`` row),
    and with ``keep_statistics`` the per-sensor statistics; each fitted baseline (version,
    steps and times of its sample, scales); every alert transition, and the snapshots at which
    alerts started firing. ``raw`` (optional) also feeds the raw-reading baselines.
    """

    def __init__(self, monitor: HordeMonitor, book: AlertBook, raw: RawBaselines | None = None,
                 keep_statistics: bool = False, chunk: int = 2048):
        self.monitor, self.book, self.raw = monitor, book, raw
        self.keep_statistics, self.chunk = keep_statistics, chunk
        self.index = 0  # next reading's index in the stream
        self._empty_records()

    @classmethod
    def for_benchmark(cls, config: BenchConfig, raw: bool = True, keep_statistics: bool = False) -> "MonitoredStream":
        """A new MPL device under ``config``, with the shipped calibration (and the raw baselines)."""
        settings = config.settings()
        return cls(monitor_for(MPL_SENSOR_SPECS, settings, config.profile),
                   AlertBook(settings.alert_pending_seconds, settings.alert_resolve_seconds),
                   RawBaselines(config, len(SENSOR_NAMES)) if raw else None, keep_statistics)

    def _empty_records(self) -> None:
        self.snapshots: list[tuple[int, float, float | None, float | None, int | None]] = []
        self.log_means: list[np.ndarray] = []
        self.statistics: list[np.ndarray | None] = []
        self.block_log_std: list[np.ndarray] = []
        self.baselines: list[dict] = []
        self.transitions: list[Transition] = []
        self.fired: list[tuple[int, list[tuple[str, int]]]] = []
        self._events_from = 0 if self.raw is None else len(self.raw.events)

    def clone(self) -> "MonitoredStream":
        """A deep copy (HordeMonitor, AlertBook, raw baselines) that continues from here, with empty records."""
        other = copy.copy(self)
        other.monitor, other.book, other.raw = copy.deepcopy((self.monitor, self.book, self.raw))
        other._empty_records()
        return other

    def learn(self, times, values) -> None:
        """Learn raw readings (``n x n_sensors``) taken at device times ``times``."""
        times, values = np.asarray(times, dtype=np.float64), np.asarray(values, dtype=np.float64)
        pipeline, policy = self.monitor.pipeline, self.monitor.policy
        for start in range(0, len(values), self.chunk):
            rows = values[start:start + self.chunk]
            normalised = pipeline.normalise(rows) if self.raw is not None else None
            for k, reading in enumerate(self.monitor.learn_batch(times[start:start + self.chunk], rows)):
                if self.raw is not None:
                    self.raw.see(self.index, normalised[k])
                self.index += 1
                observation = reading.observation
                if observation is None:
                    continue
                score = observation.score
                if observation.fitted is not None:
                    (step_from, t_from), fitted = observation.sample_from, observation.fitted
                    self.baselines.append({"version": policy.baseline_version, "step_from": step_from,
                                           "t_from": t_from, "step_to": observation.step, "t_to": observation.t,
                                           "n_snapshots": fitted.n_snapshots, "scales": fitted.scales.copy()})
                self.snapshots.append((observation.step, observation.t,
                                       None if score is None else score.device_statistic,
                                       None if score is None else score.threshold,
                                       None if score is None else policy.baseline_version))
                self.log_means.append(observation.log_means)
                if self.keep_statistics:
                    self.statistics.append(None if score is None else score.statistics.copy())
                if self.raw is not None:
                    self.block_log_std.append(self.raw.block_log_std())
                if score is not None:  # as the learner: the lifecycle runs at every scored snapshot
                    made = self.book.observe(policy.conditions(score), DETECTOR_KINDS, observation.t)
                    self.transitions.extend(made)
                    keys = firing_keys(made)
                    if keys:
                        self.fired.append((observation.step, keys))

    def records(self) -> dict:
        n = len(self.snapshots)
        events = [] if self.raw is None else self.raw.events[self._events_from:]
        return {
            "snapshot_index": np.array([s[0] for s in self.snapshots], dtype=np.int64),
            "snapshot_t": np.array([s[1] for s in self.snapshots], dtype=np.float64),
            "log_means": np.asarray(self.log_means, dtype=np.float64).reshape(n, -1),
            "block_log_std": np.asarray(self.block_log_std).reshape(len(self.block_log_std), -1),
            "adwin_events": np.asarray(events, dtype=np.int64).reshape(-1, 4),
            "baselines": self.baselines,
            "fired": self.fired,
        }


def firing_keys(transitions: list[Transition]) -> list[tuple[str, int]]:
    """The (kind, sensor index) of the alerts that started firing, sorted."""
    return sorted((t.kind, SENSOR_INDEX[name]) for t in transitions if t.new_state == "firing" for name in t.sensors)


def run_session(config: BenchConfig, seed: int, hours: float, faults: list[FaultSpec]) -> dict:
    """Learn one healthy session and, branched from it, each fault run; return the records."""
    started = time.perf_counter()
    n_healthy = int(math.floor(hours * 3600 / config.step_s + 1e-9))
    n_total = max([n_healthy] + [fault.onset + fault.duration for fault in faults])
    stream = MPLSession(duration_s=(n_total + 0.5) * config.step_s, seed=seed).generate()
    times, values = stream.times, stream.values
    device = MonitoredStream.for_benchmark(config)
    branches, steps, position = [], 0, 0
    for fault in sorted(faults, key=lambda fault: fault.onset):
        device.learn(times[position:fault.onset], values[position:fault.onset])
        position = fault.onset
        branch = device.clone()
        stop = fault.onset + fault.duration
        injected = fault.build()
        branch.learn(times[fault.onset:stop], np.array([injected(step, values[step])
                                                        for step in range(fault.onset, stop)]))
        steps += fault.duration
        branches.append({"fault": asdict(fault), **branch.records()})
    device.learn(times[position:n_healthy], values[position:n_healthy])
    steps += n_healthy
    return {"seed": seed, "hours": hours, "n_steps": n_healthy, "healthy": device.records(),
            "branches": branches, "steps_learned": steps, "seconds": time.perf_counter() - started}


def _run_task(task):
    return run_session(*task)


# ---------------------------------------------------------------------------- judging again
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
    """Per-sensor flat-line / noise rule on the block log std (see the module docstring)."""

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


def alert_runs(config: BenchConfig, sessions: list[dict], method) -> list[dict]:
    """Run ``method``'s conditions through an AlertBook per run: per session, the snapshots at
    which alerts started firing in the healthy run and in each branch (branched, with the
    method's state and the AlertBook deep-copied, where the learning branched)."""
    pending = 0.0 if method.name == "adwin" else config.pending_s
    runs = []
    for session in sessions:
        healthy = session["healthy"]
        onsets = sorted((branch["fault"]["onset"], b) for b, branch in enumerate(session["branches"]))
        book, state, saved, next_onset = AlertBook(pending, config.resolve_s), method.start(session), {}, 0
        fired_healthy = []
        for position, index in enumerate(healthy["snapshot_index"]):
            while next_onset < len(onsets) and onsets[next_onset][0] <= index:
                saved[onsets[next_onset][1]] = (copy.deepcopy(book), method.save(state), position)
                next_onset += 1
            fired_healthy += _judge(method, book, state, session, healthy, position, position)
        branches = []
        for b, branch in enumerate(session["branches"]):
            book, branch_state, position = saved[b]
            branches.append([fired for k in range(len(branch["snapshot_index"]))
                             for fired in _judge(method, book, branch_state, session, branch, k, position)])
        runs.append({"healthy": fired_healthy, "branches": branches})
    return runs


def _judge(method, book, state, session, records, k, position) -> list:
    conditions = method.conditions(state, session, records, k, position)
    if conditions is None:
        return []
    keys = firing_keys(book.observe(conditions, DETECTOR_KINDS, float(records["snapshot_t"][k])))
    return [(int(records["snapshot_index"][k]), keys)] if keys else []


def live_runs(sessions: list[dict]) -> list[dict]:
    """The alerts the live runs (learned with the shipped settings) fired."""
    return [{"healthy": list(s["healthy"]["fired"]), "branches": [list(b["fired"]) for b in s["branches"]]}
            for s in sessions]


# ---------------------------------------------------------------------------- scoring
@dataclass
class Outcome:
    """What one method did on one fault run."""

    category: str
    detected: bool
    any_alert: bool
    delay_steps: int | None = None
    kind_correct: bool | None = None
    precision: float | None = None
    recall: float | None = None
    first_alerts: list = field(default_factory=list)
    group: str = ""
    onset: int = 0


def judge_fault(fault: dict, fired_at: list[tuple[int, list[tuple[str, int]]]], config: BenchConfig) -> Outcome:
    """From the alerts that started firing after onset (reading index, keys), one outcome."""
    faulty = set(SENSOR_GROUPS[fault["group"]])
    within = fault["onset"] + config.detect_within_s / config.step_s
    fired_at = [(index, keys) for index, keys in fired_at if index <= within]
    category = f"{fault['kind']}/{fault['place']}"
    if not fired_at:
        return Outcome(category, False, False, group=fault["group"], onset=fault["onset"])
    first_index, first_keys = fired_at[0]
    implicated = {sensor for _, sensor in first_keys}
    hits = implicated & faulty
    outcome = Outcome(category, False, True, precision=len(hits) / len(implicated), recall=len(hits) / len(faulty),
                      first_alerts=[(kind, SENSOR_NAMES[sensor]) for kind, sensor in first_keys],
                      group=fault["group"], onset=fault["onset"])
    for index, keys in fired_at:
        detecting = [kind for kind, sensor in keys if sensor in faulty]
        if detecting:
            outcome.detected = True
            outcome.delay_steps = int(index - fault["onset"])
            outcome.kind_correct = EXPECTED_KIND[fault["kind"]] in detecting
            break
    return outcome


def evaluate(config: BenchConfig, sessions: list[dict], runs: list[dict]) -> dict:
    """Healthy false alarms and fault outcomes from the alerts of :func:`alert_runs`."""
    false_alarms, hours, outcomes, alarms = 0, 0.0, [], []
    for session, run in zip(sessions, runs):
        for index, keys in run["healthy"]:
            false_alarms += len(keys)
            alarms.extend({"seed": session["seed"], "step": int(index), "kind": kind, "sensor": SENSOR_NAMES[sensor]}
                          for kind, sensor in keys)
        hours += post_baseline_hours(config, session)
        outcomes.extend(judge_fault(branch["fault"], fired, config)
                        for branch, fired in zip(session["branches"], run["branches"]))
    summary = summarise(config, false_alarms, hours, outcomes)
    summary["healthy"]["alarms"] = alarms
    # Episodes: alarms of one seed less than resolve_s apart count once (what an operator
    # would see as one incident with several alerts).
    episodes, last = 0, {}
    for alarm in sorted(alarms, key=lambda a: (a["seed"], a["step"])):
        previous = last.get(alarm["seed"])
        if previous is None or (alarm["step"] - previous) * config.step_s > config.resolve_s:
            episodes += 1
        last[alarm["seed"]] = alarm["step"]
    summary["healthy"]["episodes"] = episodes
    summary["healthy"]["episodes_per_8h"] = 8 * episodes / hours if hours else None
    return summary


def run_method(config, sessions, method) -> dict:
    return evaluate(config, sessions, alert_runs(config, sessions, method))


def _rate(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _delays(outcomes, config):
    steps = np.array([o.delay_steps for o in outcomes if o.detected], dtype=np.float64)
    if steps.size == 0:
        return {"delay_median_min": None, "delay_p90_min": None, "delay_median_steps": None, "delay_p90_steps": None}
    median, p90 = np.median(steps), np.quantile(steps, 0.9)
    return {"delay_median_min": median * config.step_s / 60, "delay_p90_min": p90 * config.step_s / 60,
            "delay_median_steps": float(median), "delay_p90_steps": float(p90)}


def summarise_outcomes(config, outcomes) -> dict:
    return {
        "n_faults": len(outcomes),
        "detected": int(sum(o.detected for o in outcomes)),
        "detection_rate": _rate([float(o.detected) for o in outcomes]),
        "any_alert_rate": _rate([float(o.any_alert) for o in outcomes]),
        **_delays(outcomes, config),
        "attribution_precision": _rate([o.precision for o in outcomes]),
        "attribution_recall": _rate([o.recall for o in outcomes]),
        "kind_accuracy": _rate([None if o.kind_correct is None else float(o.kind_correct) for o in outcomes]),
    }


def summarise(config, false_alarms, hours, outcomes) -> dict:
    categories = [f"{kind}/{place}" for kind in FAULT_KINDS for place in PLACES]
    by_category = {c: summarise_outcomes(config, [o for o in outcomes if o.category == c]) for c in categories}
    for kind in FAULT_KINDS:
        by_category[kind] = summarise_outcomes(config, [o for o in outcomes if o.category.startswith(kind + "/")])
    by_category["all"] = summarise_outcomes(config, outcomes)
    return {
        "healthy": {"false_alarms": false_alarms, "hours": hours,
                    "per_hour": false_alarms / hours if hours else None,
                    "per_8h": 8 * false_alarms / hours if hours else None},
        "faults": by_category,
        "first_alerts": [{"category": o.category, "group": o.group, "onset": o.onset, "detected": o.detected,
                          "delay_steps": o.delay_steps, "alerts": o.first_alerts} for o in outcomes],
    }


# ---------------------------------------------------------------------------- calibration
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


def post_baseline_hours(config, session) -> float:
    return (session["n_steps"] - config.baseline_steps) * config.step_s / 3600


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


# ---------------------------------------------------------------------------- the whole benchmark
def learn_sessions(config: BenchConfig, jobs: int = 1, log=print) -> list[dict]:
    """Learn every calibration and evaluation session (calibration ones first)."""
    tasks = [(config, seed, config.calibration_hours, []) for seed in config.calibration_seeds]
    for seed in config.eval_seeds:
        n_healthy = int(math.floor(config.healthy_hours * 3600 / config.step_s + 1e-9))
        tasks.append((config, seed, config.healthy_hours, draw_faults(config, seed, n_healthy)))
    # Longest first, so that the pool's last task is a short one.
    order = sorted(range(len(tasks)), key=lambda t: -(tasks[t][2] + sum(f.duration for f in tasks[t][3])
                                                       * config.step_s / 3600))
    results = [None] * len(tasks)
    if jobs > 1:
        with multiprocessing.get_context("fork").Pool(jobs) as pool:
            for t, result in zip(order, pool.imap(_run_task, [tasks[t] for t in order])):
                results[t] = result
                log(f"  seed {result['seed']}: {result['steps_learned']} steps in {result['seconds']:.1f} s")
    else:
        for t in order:
            results[t] = _run_task(tasks[t])
            log(f"  seed {results[t]['seed']}: {results[t]['steps_learned']} steps in {results[t]['seconds']:.1f} s")
    return results


def run_benchmark(config: BenchConfig, jobs: int = 1, log=print, sessions: list[dict] | None = None,
                  live_config: BenchConfig | None = None) -> dict:
    """Learn (or take ``sessions`` from :func:`learn_sessions`, learned under ``live_config``),
    calibrate, evaluate, sweep."""
    started = time.perf_counter()
    results = learn_sessions(config, jobs, log) if sessions is None else sessions
    learned = time.perf_counter()
    calibration = results[:len(config.calibration_seeds)]
    sessions = results[len(config.calibration_seeds):]

    # The re-run with the shipped settings must give the live runs' alerts, or the figures
    # below would not be the service's.
    live_config = config if live_config is None else live_config
    shipped = alert_runs(live_config, sessions, StepSizeMethod(live_config, live_config.settings()))
    if shipped != live_runs(sessions):
        raise AssertionError("re-judging the recorded snapshots with the shipped settings did not give "
                             "the live runs' alerts")
    tail = calibrate_step_size(config, calibration, config.window)
    rule, variance_tail = calibrate_variance(config, calibration)
    delta_index, adwin_calibration = calibrate_adwin(config, calibration)
    methods = {
        "step_size": run_method(config, sessions, StepSizeMethod(config, config.settings(tail=tail))),
        "variance": run_method(config, sessions, VarianceMethod(config, rule)),
        "adwin": run_method(config, sessions, AdwinMethod(config, delta_index)),
    }
    sweep = []
    for window in config.sweep_windows:
        window_tail = tail if window == config.window else calibrate_step_size(config, calibration, window)
        for ratio in config.sweep_ratios:
            settings = config.settings(window=window, attribution_ratio=ratio, tail=window_tail)
            summary = run_method(config, sessions, StepSizeMethod(config, settings))
            sweep.append({"window": window, "attribution_ratio": ratio, "threshold": window_tail.threshold,
                          "per_8h": summary["healthy"]["per_8h"],
                          **{f"{c}:{key}": summary["faults"][c][key]
                             for c in ("stuck", "broken", "all")
                             for key in ("detection_rate", "delay_median_min", "attribution_precision",
                                         "attribution_recall", "kind_accuracy")}})
    evaluated = time.perf_counter()
    steps = sum(r["steps_learned"] for r in results)
    worker_seconds = sum(r["seconds"] for r in results)
    shipped_summary = evaluate(live_config, sessions, shipped)
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v.to_dict() if isinstance(v, EngineProfile) else v)
                   for k, v in ((f, getattr(config, f)) for f in config.__dataclass_fields__)},
        "baseline_steps": config.baseline_steps,
        "pending_snapshots": config.pending_snapshots,
        "fault_definitions": {
            "broken": "N(low + 0.5 x range, 3 x range) per sensor, clipped by the normaliser",
            "stuck": "N(low + u x range, 0.005 x range), u ~ U(0.05, 0.95) per fault instance",
            "groups": {"elbow": list(SENSOR_GROUPS["elbow"]), "other": list(OTHER_GROUPS)},
        },
        "faults": [b["fault"] for s in sessions for b in s["branches"]],
        "calibration": {
            "step_size": tail.state_dict(),
            "variance": {**variance_tail.state_dict(), "quantiles": list(config.variance_quantiles)},
            "adwin": adwin_calibration,
        },
        "methods": methods,
        "shipped": {"threshold": SHIPPED_CALIBRATION["detection_threshold"], **shipped_summary},
        "sweep": sweep,
        "sessions": results,
        "timing": {
            "steps_learned": steps, "worker_seconds": worker_seconds,
            "steps_per_second_per_process": steps / worker_seconds if worker_seconds else None,
            "learning_wall_seconds": learned - started, "evaluation_seconds": evaluated - learned,
            "total_seconds": evaluated - started, "jobs": jobs,
        },
    }


def _fmt(value, digits=2, percent=False):
    if value is None:
        return "-"
    return f"{100 * value:.0f}%" if percent else f"{value:.{digits}f}"


def markdown(results: dict) -> str:
    cfg = results["config"]
    lines = ["# Detection benchmark", ""]
    timing = results["timing"]
    n_faults = results["methods"]["step_size"]["faults"]["all"]["n_faults"]
    lines.append(f"Eval seeds {cfg['eval_seeds']} ({cfg['healthy_hours']} h healthy each, {n_faults} fault runs of "
                 f"{cfg['fault_minutes']} min), calibration seeds {cfg['calibration_seeds']} "
                 f"({cfg['calibration_hours']} h each); target {cfg['false_alarms_per_hour']:.3f} false alarms/h; "
                 f"pending {cfg['pending_s']} s ({results['pending_snapshots']} snapshot intervals), "
                 f"resolve {cfg['resolve_s']} s; window {cfg['window']}, attribution_ratio {cfg['attribution_ratio']}.")
    lines.append("")
    lines.append("| method | faults | detected | any alert | median delay min (steps) | p90 delay min (steps) "
                 "| attr. precision | attr. recall | kind accuracy | false alarms /8 h (n, hours) |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for name, result in results["methods"].items():
        healthy = result["healthy"]
        for category in ("stuck/elbow", "stuck/other", "broken/elbow", "broken/other", "stuck", "broken", "all"):
            row = result["faults"][category]
            delay = (f"{_fmt(row['delay_median_min'], 1)} ({_fmt(row['delay_median_steps'], 0)})"
                     if row["delay_median_min"] is not None else "-")
            p90 = (f"{_fmt(row['delay_p90_min'], 1)} ({_fmt(row['delay_p90_steps'], 0)})"
                   if row["delay_p90_min"] is not None else "-")
            alarms = (f"{_fmt(healthy['per_8h'])} ({healthy['false_alarms']} alerts in {healthy['episodes']} "
                      f"episodes, {healthy['hours']:.1f} h)" if category == "all" else "")
            lines.append(f"| {name} | {category} | {row['detected']}/{row['n_faults']} "
                         f"({_fmt(row['detection_rate'], percent=True)}) | {_fmt(row['any_alert_rate'], percent=True)} "
                         f"| {delay} | {p90} | {_fmt(row['attribution_precision'])} | "
                         f"{_fmt(row['attribution_recall'])} | {_fmt(row['kind_accuracy'], percent=True)} | {alarms} |")
    lines.append("")
    tail = results["calibration"]["step_size"]
    lines.append("Step-size calibration: " + ", ".join(f"{k}={v:.4g}" for k, v in tail.items()))
    shipped = results["shipped"]
    lines.append(f"Live runs, with the service's shipped threshold {shipped['threshold']:.4g}: "
                 f"{shipped['faults']['all']['detected']}/{shipped['faults']['all']['n_faults']} faults detected, "
                 f"{shipped['healthy']['false_alarms']} false alarms in {shipped['healthy']['hours']:.1f} h healthy")
    variance = results["calibration"]["variance"]
    lines.append(f"Variance rule: margin threshold {variance['threshold']:.4g} healthy spreads beyond the "
                 f"per-sensor {variance['quantiles']} quantiles of the block log std")
    adwin = results["calibration"]["adwin"]
    grid = ", ".join(f"{row['delta']:.0e}: {row['per_hour']:.2f}/h" for row in adwin["grid"])
    lines.append(f"ADWIN: delta {adwin['delta']:.0e} (target reached: {adwin['target_reached']}); "
                 f"calibration false alarms per delta: {grid}")
    lines.append("")
    lines.append("Step-size sweep (each window calibrated on the calibration seeds to the same target):")
    lines.append("")
    lines.append("| window | attribution_ratio | threshold | false alarms /8 h | stuck det. | broken det. "
                 "| median delay min | precision | recall | kind acc. |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for row in results["sweep"]:
        lines.append(f"| {row['window']} | {row['attribution_ratio']} | {row['threshold']:.2f} | {_fmt(row['per_8h'])} "
                     f"| {_fmt(row['stuck:detection_rate'], percent=True)} "
                     f"| {_fmt(row['broken:detection_rate'], percent=True)} | {_fmt(row['all:delay_median_min'], 1)} "
                     f"| {_fmt(row['all:attribution_precision'])} | {_fmt(row['all:attribution_recall'])} "
                     f"| {_fmt(row['all:kind_accuracy'], percent=True)} |")
    lines.append("")
    lines.append(f"Timing: {timing['steps_learned']} steps learned at {timing['steps_per_second_per_process']:.0f} "
                 f"steps/s per process ({timing['jobs']} jobs); learning {timing['learning_wall_seconds']:.1f} s wall, "
                 f"evaluation {timing['evaluation_seconds']:.1f} s, total {timing['total_seconds']:.1f} s.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer, shorter sessions (a few minutes)")
    parser.add_argument("--seeds", type=int, nargs="+", help="evaluation seeds")
    parser.add_argument("--calibration-seeds", type=int, nargs="+", help="calibration seeds (disjoint)")
    parser.add_argument("--faults-per-category", type=int)
    parser.add_argument("--pending", type=float, help="alert pending time, s of device time")
    parser.add_argument("--resolve", type=float, help="alert resolve time, s of device time")
    parser.add_argument("--window", type=int)
    parser.add_argument("--attribution-ratio", type=float)
    parser.add_argument("--out", type=Path, default=Path("bench-results/detection"))
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--from-records", action="store_true",
                        help="re-evaluate the sessions learned by an earlier run (DIR/records.pkl): "
                             "change --window, --attribution-ratio, --pending, --resolve without re-learning")
    args = parser.parse_args(argv)
    config = BenchConfig(**QUICK) if args.quick else BenchConfig()
    overrides = {"eval_seeds": args.seeds and tuple(args.seeds),
                 "calibration_seeds": args.calibration_seeds and tuple(args.calibration_seeds),
                 "faults_per_category": args.faults_per_category, "pending_s": args.pending,
                 "resolve_s": args.resolve, "window": args.window, "attribution_ratio": args.attribution_ratio}
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    if set(config.eval_seeds) & set(config.calibration_seeds):
        parser.error("evaluation and calibration seeds must differ")
    sessions, live_config = None, None
    if args.from_records:
        with open(args.out / "records.pkl", "rb") as file:
            saved = pickle.load(file)
        live_config = saved["config"]
        if live_config != replace(config, window=live_config.window, attribution_ratio=live_config.attribution_ratio,
                                  pending_s=live_config.pending_s, resolve_s=live_config.resolve_s):
            parser.error("records.pkl was learned with another configuration")
        sessions = saved["sessions"]
    else:
        print(f"learning {len(config.calibration_seeds)} calibration + {len(config.eval_seeds)} evaluation sessions "
              f"with {args.jobs} job(s)", flush=True)
    results = run_benchmark(config, jobs=args.jobs, log=lambda message: print(message, flush=True),
                            sessions=sessions, live_config=live_config)
    sessions = results.pop("sessions")
    text = markdown(results)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.from_records:
        with open(args.out / "records.pkl", "wb") as file:
            pickle.dump({"config": config, "sessions": sessions}, file)
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    (args.out / "results.md").write_text(text)
    print(f"wrote {args.out / 'results.json'} and {args.out / 'results.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
