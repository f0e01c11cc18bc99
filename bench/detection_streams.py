"""The detection benchmark's streams: its configuration, its faults and the learning of its sessions.

:class:`BenchConfig` (the service's settings the benchmark runs with, and its own), the fault
instances (:class:`FaultSpec`, :func:`draw_faults`), the raw-reading baselines' running state
(:class:`RawBaselines`), one device as the service runs it in memory (:class:`MonitoredStream`:
a HordeMonitor and its AlertBook, branchable at any reading) and :func:`run_session`, which
learns a healthy session and each fault run branched from it and returns what they recorded.
The protocol is described in ``bench/detection.py``, the benchmark's entry point.

A session is simulated (:class:`engine.mpl.MPLSession`) or, with ``python bench/detection.py
--data``, a recording (:func:`load_recording`: a CSV read with a dialect,
:class:`engine.datasets.CsvDialect`, of the MPL's 108 sensors, since the faults and the
scoring are the MPL's sensor groups; missing values held at the sensor's last value and
readings with none skipped, :func:`engine.datasets.fill_missing`).
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from app.config import Settings
from app.monitoring.detection import monitor_for
from engine.datasets import CsvDialect, MissingValueHold, SensorStream, fill_missing, read_csv
from engine.alerting import AlertBook, Transition
from engine.detection import TailCalibration
from engine.faults import Broken, Stuck
from engine.monitoring import DETECTOR_KINDS, MONITOR_KINDS, HordeMonitor
from engine.mpl import JOINTS, MPL_SENSORS, SENSOR_GROUPS, SENSOR_NAMES, STEP_SECONDS, MPLSession
from engine.profile import EngineProfile

LOW = np.array([spec.low for spec in MPL_SENSORS])
HIGH = np.array([spec.high for spec in MPL_SENSORS])
SENSOR_INDEX = {name: index for index, name in enumerate(SENSOR_NAMES)}
#: The MPL's sensors as a device's sensor spec (name and declared range).
MPL_SENSOR_SPECS = [{"name": spec.name, "low": spec.low, "high": spec.high} for spec in MPL_SENSORS]
FAULT_KINDS = ("stuck", "broken")
PLACES = ("elbow", "other")
#: Joint groups a fault "elsewhere" is drawn from (4 sensors each, like the elbow).
OTHER_GROUPS = tuple(joint.name for joint in JOINTS if joint.name != "elbow")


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
        self.step_size_only = False  # True: alerts from the step-size conditions alone
        self.index = 0  # next reading's index in the stream
        self._empty_records()

    @classmethod
    def for_benchmark(cls, config: BenchConfig, raw: bool = True, keep_statistics: bool = False,
                      step_size_only: bool = False) -> "MonitoredStream":
        """A new MPL device under ``config``, with the shipped calibration (and the raw baselines).
        Its alerts are every detector's, as the service's (``step_size_only``: the step-size
        detector's alone, what the step-size benchmark re-judges from the recorded snapshots)."""
        settings = config.settings()
        device = cls(monitor_for(MPL_SENSOR_SPECS, settings, config.profile),
                     AlertBook(settings.alert_pending_seconds, settings.alert_resolve_seconds),
                     RawBaselines(config, len(SENSOR_NAMES)) if raw else None, keep_statistics)
        device.step_size_only = bool(step_size_only)
        return device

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
                if self.step_size_only:
                    made = (self.book.observe(policy.conditions(score), DETECTOR_KINDS, observation.t)
                            if score is not None else [])
                else:  # as the learner: every detector's conditions, at each snapshot
                    made = self.book.observe(reading.conditions, MONITOR_KINDS, observation.t)
                if made:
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


def load_recording(recording: dict) -> SensorStream:
    """A recorded session, ``{"path", "dialect": CsvDialect.to_dict()}``, ready to learn.

    It must have the MPL's sensors, in order (the faults and the scoring are the MPL's sensor
    groups); missing values are held at the sensor's last value (before its first: the
    middle of its declared range) and readings with none are dropped.
    """
    stream = read_csv(recording["path"], CsvDialect.from_dict(recording["dialect"]))
    if list(stream.sensor_names) != list(SENSOR_NAMES):
        extra = [name for name in stream.sensor_names if name not in SENSOR_INDEX]
        missing = [name for name in SENSOR_NAMES if name not in stream.sensor_names]
        raise ValueError(f"{recording['path']}: the detection benchmark's faults and scoring are the MPL's 108 "
                         f"sensors, in order; this recording differs (missing: {missing[:5]}, not the MPL's: "
                         f"{extra[:5]}); leave other columns out with --ignore")
    stream, _ = fill_missing(stream, MissingValueHold(LOW, HIGH, SENSOR_NAMES))
    return stream


def recorded_sessions(config: BenchConfig, eval_paths: list[str], calibration_paths: list[str],
                      dialect: CsvDialect) -> tuple[BenchConfig, dict[int, dict]]:
    """The configuration and recordings of a benchmark on recorded sessions (``--data``).

    Calibration recordings get seeds 101, 102, ... and evaluation ones 1, 2, ... (the seeds
    only key the fault draws and the report); the step is the recordings' sample period
    (they must agree within 2 %). Each recording must hold the baseline, the detector's
    window and a fault run (``fault_minutes``), or ``ValueError`` says which is short.
    """
    streams = {path: load_recording({"path": path, "dialect": dialect.to_dict()})
               for path in [*calibration_paths, *eval_paths]}
    periods = {path: stream.sample_period_s for path, stream in streams.items()}
    step_s = float(np.median(list(periods.values())))
    odd = [f"{path} ({period:.4g} s)" for path, period in periods.items() if abs(period / step_s - 1) > 0.02]
    if odd:
        raise ValueError(f"the recordings' sample periods differ (median {step_s:.4g} s): {', '.join(odd)}")
    config = replace(config, step_s=step_s, calibration_seeds=tuple(range(101, 101 + len(calibration_paths))),
                     eval_seeds=tuple(range(1, 1 + len(eval_paths))))
    needed = (config.baseline_steps + config.window * config.snapshot_every
              + int(round(config.fault_minutes * 60 / step_s)))
    short = [f"{path} ({stream.n_steps})" for path, stream in streams.items() if stream.n_steps <= needed]
    if short:
        raise ValueError(f"recordings shorter than the baseline, the window and a fault run ({needed} readings at "
                         f"{step_s:.4g} s): {', '.join(short)}")
    recordings = {seed: {"path": path, "dialect": dialect.to_dict()}
                  for seeds, paths in ((config.calibration_seeds, calibration_paths), (config.eval_seeds, eval_paths))
                  for seed, path in zip(seeds, paths)}
    return config, recordings


def run_session(config: BenchConfig, seed: int, hours: float, faults: list[FaultSpec],
                recording: dict | None = None) -> dict:
    """Learn one healthy session and, branched from it, each fault run; return the records.

    ``recording``: a recorded session (:func:`load_recording`) instead of the simulated one
    of ``seed``; it is all learned (``hours`` is its length), a fault run ends with it.
    """
    started = time.perf_counter()
    if recording is None:
        n_healthy = int(math.floor(hours * 3600 / config.step_s + 1e-9))
        n_total = max([n_healthy] + [fault.onset + fault.duration for fault in faults])
        stream = MPLSession(duration_s=(n_total + 0.5) * config.step_s, seed=seed).generate()
    else:
        stream = load_recording(recording)
        n_healthy = stream.n_steps
        hours = n_healthy * config.step_s / 3600
    times, values = stream.times, stream.values
    # The step-size benchmark: its methods and its re-judging of the recorded snapshots are the
    # step-size detector's (the fault suite, bench/detection_suite.py, judges every detector).
    device = MonitoredStream.for_benchmark(config, step_size_only=True)
    branches, steps, position = [], 0, 0
    for fault in sorted(faults, key=lambda fault: fault.onset):
        device.learn(times[position:fault.onset], values[position:fault.onset])
        position = fault.onset
        branch = device.clone()
        stop = min(fault.onset + fault.duration, len(values))
        injected = fault.build()
        branch.learn(times[fault.onset:stop], np.array([injected(step, values[step])
                                                        for step in range(fault.onset, stop)]))
        steps += stop - fault.onset
        branches.append({"fault": asdict(fault), **branch.records()})
    device.learn(times[position:n_healthy], values[position:n_healthy])
    steps += n_healthy
    return {"seed": seed, "hours": hours, "n_steps": n_healthy, "healthy": device.records(),
            "branches": branches, "steps_learned": steps, "seconds": time.perf_counter() - started}
