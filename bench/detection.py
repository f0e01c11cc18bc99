"""Detection benchmark: step-size divergence against two raw-reading baselines, same streams.

Simulated MPL sessions (:class:`engine.mpl.MPLSession`) are learned exactly as the service
learns a device (min-max normalised with the sensors' declared ranges, clipped to
``[0, nextafter(1, 0)]``, selective Kanerva coding with 4,000 prototypes / 128 active /
seed 0, a TIDBD Horde with gamma 0.9, lambda 0, alpha 1/128, theta 0.01, tau 1e4, float64).
Every 100 steps a step-size snapshot (:func:`engine.detection.log_step_size_means`) goes to
:class:`engine.detection.StepSizeDivergence`; snapshots before step 6,000 are warm-up and
dropped, the baseline is fitted at step 10,000 (snapshots 6,000 .. 10,000), as the service does.

Protocol
--------
* **Calibration** on separate healthy seeds: each method's threshold is set for the same
  target, 1 false alarm per 8 hours (the step-size method and the variance rule with
  :func:`engine.detection.calibrate_threshold`, ADWIN by choosing its ``delta`` from a grid).
* **Evaluation** on other seeds: a healthy run per seed (false alarms per hour of healthy
  streaming after the baseline) and fault runs branched from that run's state (the Horde's
  ``state_dict`` deep-copied, the detector's and the alerts' state too) at random times
  after the baseline, each continuing ``fault_minutes`` after onset: stuck and broken, in
  the elbow group and in another random joint group.
* **Faults**, relative to each sensor's declared range (:meth:`engine.faults.Broken.relative_to_range`):
  broken = N(centre, 3 x range) (the paper's N(0, 10) on sensors of range about 3: noise far
  beyond the range, clipped by the normaliser); stuck = N(low + u x range, 0.005 x range),
  u ~ U(0.05, 0.95) drawn per fault instance.
* **Alerts** as the service's lifecycle makes them (``app.alerts.service.observe_conditions``):
  one condition per (kind, sensor); it fires once it has held for ``pending_s`` of device
  time and resolves once absent for ``resolve_s``. A fault is detected when an alert that
  implicates one of its sensors starts firing within 60 min of onset.

Baselines, on the same normalised readings
------------------------------------------
* ``variance``: per sensor, the log standard deviation of the readings of each 100-step block
  (the snapshot interval), against that sensor's healthy [0.1 %, 99.9 %] quantiles from the
  calibration runs; beyond them, in units of the sensor's healthy spread, too low = stuck-like
  ("rising"), too high = broken-like ("falling"). The margin is calibrated like the
  step-size threshold.
* ``adwin``: River's ADWIN per sensor on the log10 mean absolute increment ``|x_t - x_{t-1}|``
  of each ``adwin_block``-step block, mapped to [0, 1] (a variance proxy on the scale ADWIN's
  bound is made for); ``delta`` from a grid; a detected drift is an alert at once
  (no pending time: a drift is an event, not a state); kind from whether ADWIN's estimate
  went down (stuck-like, "rising") or up ("falling").

Usage::

    python bench/detection.py --quick            # about 1-2 minutes on one core
    python bench/detection.py --jobs 2 --out /tmp/detection

Writes ``DIR/results.json`` and ``DIR/results.md`` and prints the markdown table.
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

from engine.coding import SelectiveKanervaCoder  # noqa: E402
from engine.detection import StepSizeDivergence, calibrate_threshold, log_step_size_means  # noqa: E402
from engine.faults import Broken, Stuck  # noqa: E402
from engine.horde import Horde  # noqa: E402
from engine.mpl import JOINTS, MPL_SENSORS, SENSOR_GROUPS, SENSOR_NAMES, STEP_SECONDS, MPLSession  # noqa: E402

LOW = np.array([spec.low for spec in MPL_SENSORS])
HIGH = np.array([spec.high for spec in MPL_SENSORS])
JUST_BELOW_ONE = np.nextafter(1.0, 0.0)
FAULT_KINDS = ("stuck", "broken")
PLACES = ("elbow", "other")
#: The alert kind each fault should raise.
EXPECTED_KIND = {"stuck": "rising", "broken": "falling"}
#: Joint groups a fault "elsewhere" is drawn from (4 sensors each, like the elbow).
OTHER_GROUPS = tuple(joint.name for joint in JOINTS if joint.name != "elbow")
METHODS = ("step_size", "variance", "adwin")


@dataclass(frozen=True)
class BenchConfig:
    """Everything a benchmark run depends on (the defaults: the service's engine profile)."""

    n_prototypes: int = 4000
    n_active: int = 128
    coder_seed: int = 0
    gamma: float = 0.9
    lam: float = 0.0
    alpha: float = 1 / 128
    theta: float = 0.01
    tau: float = 1e4
    snapshot_every: int = 100
    warmup_steps: int = 6000
    baseline_steps: int = 10000
    window: int = 10
    attribution_ratio: float = 0.5
    pending_s: float = 60.0
    resolve_s: float = 120.0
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
    def pending_snapshots(self) -> int:
        """The pending time in snapshot intervals (60 s / 26.5 s -> 3)."""
        return math.ceil(self.pending_s / (self.snapshot_every * self.step_s))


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


def normalise(values: np.ndarray) -> np.ndarray:
    """As the service: min-max with the declared ranges, clipped to [0, nextafter(1, 0)]."""
    return np.clip((values - LOW) / (HIGH - LOW), 0.0, JUST_BELOW_ONE)


# ---------------------------------------------------------------------------- learning
def adwin_input(mean_increments: np.ndarray) -> np.ndarray:
    """What ADWIN is fed: the block's log10 mean absolute increment, mapped from [-9, 0] to [0, 1].

    ADWIN's cut bound is absolute (made for values in [0, 1], such as error rates): fed raw
    increments of 1e-4 it never cuts. On a log scale, the rest noise (about 1e-4), movement
    (1e-2) and a broken sensor (0.5) are all well inside [0, 1].
    """
    return np.clip((np.log10(mean_increments + 1e-9) + 9.0) / 9.0, 0.0, 1.0)



class StreamLearner:
    """One device's learning plus what the benchmark records, branchable at any reading.

    Records, at every snapshot (reading index a multiple of ``snapshot_every``): the
    per-GVF mean log step size, and per sensor the log std of the block's normalised
    readings; and every ADWIN drift (reading index, delta index, sensor, direction).
    """

    def __init__(self, config: BenchConfig, coder: SelectiveKanervaCoder, n_sensors: int = 108):
        from river.drift import ADWIN

        self.config = config
        self.coder = coder
        self.horde = Horde(n_gvfs=n_sensors, n_features=coder.n_features, learner="tidbd", gamma=config.gamma,
                           lam=config.lam, alpha=config.alpha, theta=config.theta, tau=config.tau,
                           dtype=np.float64)
        self.index = 0  # next reading's index
        self.last_active: np.ndarray | None = None
        self.previous: np.ndarray | None = None
        self.block = np.zeros((config.snapshot_every, n_sensors))
        self.block_fill = 0
        self.increment_sum = np.zeros(n_sensors)
        self.increment_count = 0
        self.adwin_fast = self.adwin_slow = np.zeros(n_sensors)
        self.adwin_fed = False
        self.adwins = [[ADWIN(delta=delta, clock=config.adwin_clock) for _ in range(n_sensors)]
                       for delta in config.adwin_deltas]
        self.snapshot_index: list[int] = []
        self.features: np.ndarray | None = None  # see _step
        self.log_means: list[np.ndarray] = []
        self.block_log_std: list[np.ndarray] = []
        self.adwin_events: list[tuple[int, int, int, int]] = []

    def clone(self) -> "StreamLearner":
        """A deep copy that continues from here, with empty records."""
        other = copy.copy(self)
        other.horde = Horde.from_state_dict(copy.deepcopy(self.horde.state_dict()))
        other.block = self.block.copy()
        other.increment_sum = self.increment_sum.copy()
        other.adwins = copy.deepcopy(self.adwins)
        other.snapshot_index, other.log_means, other.block_log_std, other.adwin_events = [], [], [], []
        return other

    def learn(self, normalised: np.ndarray, chunk: int = 2048) -> None:
        for start in range(0, len(normalised), chunk):
            rows = normalised[start:start + chunk]
            # Batch coding gives the same features as one reading at a time (the coder's float64
            # ranking is exact; tests/test_bench_detection.py checks it).
            for observation, active in zip(rows, self.coder.encode_batch(rows)):
                self._step(observation, active)

    def _step(self, observation: np.ndarray, active: np.ndarray) -> None:
        config = self.config
        if self.last_active is not None:
            self.horde.update(self.last_active, active, observation)
        self.last_active = active
        self.block[self.block_fill] = observation
        self.block_fill = (self.block_fill + 1) % config.snapshot_every
        if self.previous is not None:
            self.increment_sum += np.abs(observation - self.previous)
            self.increment_count += 1
            if self.increment_count == config.adwin_block:
                self._feed_adwin(adwin_input(self.increment_sum / self.increment_count))
                self.increment_sum[:] = 0.0
                self.increment_count = 0
        self.previous = observation
        index = self.index
        self.index += 1
        if index > 0 and index % config.snapshot_every == 0:
            self.snapshot_index.append(index)
            # As the service does (engine.detection, "Over the same features"): the means are
            # over the features updated when the healthy sample began (the first snapshot after
            # the warm-up), fixed from then on; the fault branches start after it, so they share it.
            updated = self.horde.updated_features()
            if index > config.warmup_steps and self.features is None:
                self.features = updated.copy()
            features = self.features if self.features is not None else updated
            self.log_means.append(log_step_size_means(self.horde.step_sizes(), features))
            self.block_log_std.append(np.log(self.block.std(axis=0) + 1e-12))

    def _feed_adwin(self, values: np.ndarray) -> None:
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
                    self.adwin_events.append((self.index, d, sensor, 1 if rising[sensor] else -1))
        self.adwin_slow = self.adwin_slow + (values - self.adwin_slow) / 64

    def records(self) -> dict:
        return {
            "snapshot_index": np.asarray(self.snapshot_index, dtype=np.int64),
            "log_means": np.asarray(self.log_means, dtype=np.float64).reshape(len(self.log_means), -1),
            "block_log_std": np.asarray(self.block_log_std).reshape(len(self.block_log_std), -1),
            "adwin_events": np.asarray(self.adwin_events, dtype=np.int64).reshape(-1, 4),
        }


def run_session(config: BenchConfig, seed: int, hours: float, faults: list[FaultSpec]) -> dict:
    """Learn one healthy session and, branched from it, each fault run; return the records."""
    started = time.perf_counter()
    n_healthy = int(math.floor(hours * 3600 / config.step_s + 1e-9))
    n_total = max([n_healthy] + [fault.onset + fault.duration for fault in faults])
    raw = MPLSession(duration_s=(n_total + 0.5) * config.step_s, seed=seed).generate().values
    coder = SelectiveKanervaCoder(n_dims=raw.shape[1], n_prototypes=config.n_prototypes,
                                  n_active=config.n_active, seed=config.coder_seed)
    learner = StreamLearner(config, coder, raw.shape[1])
    branches, steps, position = [], 0, 0
    for fault in sorted(faults, key=lambda fault: fault.onset):
        learner.learn(normalise(raw[position:fault.onset]))
        position = fault.onset
        branch = learner.clone()
        injected = fault.build()
        stop = fault.onset + fault.duration
        faulty = np.array([injected(step, raw[step]) for step in range(fault.onset, stop)])
        branch.learn(normalise(faulty))
        steps += fault.duration
        branches.append({"fault": asdict(fault), **branch.records()})
    learner.learn(normalise(raw[position:n_healthy]))
    steps += n_healthy
    return {"seed": seed, "hours": hours, "n_steps": n_healthy, "healthy": learner.records(),
            "branches": branches, "steps_learned": steps, "seconds": time.perf_counter() - started}


def _run_task(task):
    return run_session(*task)


# ---------------------------------------------------------------------------- alerts
class AlertBook:
    """The service's alert lifecycle for one device, per (kind, sensor), in device time.

    Mirrors ``app.alerts.service.observe_conditions``: a new condition opens a pending alert
    (firing at once when ``pending_s <= 0``); a pending alert seen again fires once
    ``t - started_t >= pending_s``; an open alert absent for ``resolve_s`` resolves.
    """

    def __init__(self, pending_s: float, resolve_s: float):
        self.pending_s, self.resolve_s = pending_s, resolve_s
        self.open: dict[tuple[str, int], dict] = {}

    def observe(self, t: float, conditions) -> list[tuple[str, int]]:
        """One evaluation; returns the (kind, sensor) alerts that started firing at ``t``."""
        fired = []
        for key in conditions:
            alert = self.open.get(key)
            if alert is None:
                firing = self.pending_s <= 0
                self.open[key] = {"started_t": t, "last_seen_t": t, "firing": firing}
                if firing:
                    fired.append(key)
                continue
            alert["last_seen_t"] = t
            if not alert["firing"] and t - alert["started_t"] >= self.pending_s:
                alert["firing"] = True
                fired.append(key)
        for key in [key for key in self.open if key not in conditions]:
            if t - self.open[key]["last_seen_t"] >= self.resolve_s:
                del self.open[key]
        return fired


# ---------------------------------------------------------------------------- methods
def step_size_detector(config: BenchConfig, window: int, threshold: float = math.inf,
                       ratio: float | None = None, tail=None) -> StepSizeDivergence:
    return StepSizeDivergence(window=window, threshold=threshold,
                              attribution_ratio=config.attribution_ratio if ratio is None else ratio, tail=tail)


def feed_step_size(config: BenchConfig, detector: StepSizeDivergence, index: int, log_means: np.ndarray):
    """The service's baseline protocol around one snapshot; the score (or None)."""
    if index == config.warmup_steps:
        detector.set_baseline(None)  # what came before was warm-up
    score = detector.update(log_means)
    if index == config.baseline_steps:
        detector.fit_baseline()
    return score


def step_size_conditions(score) -> set[tuple[str, int]]:
    if score is None:
        return set()
    return {("rising", int(i)) for i in score.rising} | {("falling", int(i)) for i in score.falling}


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

    def conditions(self, block_log_std: np.ndarray) -> set[tuple[str, int]]:
        stats = self.statistics(block_log_std)
        return ({("rising", int(i)) for i in np.flatnonzero(stats >= self.threshold)}
                | {("falling", int(i)) for i in np.flatnonzero(-stats >= self.threshold)})


def adwin_conditions_by_snapshot(events: np.ndarray, delta_index: int, snapshot_index: np.ndarray,
                                 after: int = -1) -> list[set[tuple[str, int]]]:
    """Per snapshot, the ADWIN drifts (of one delta) since the previous snapshot, as conditions.

    ``after``: only events at reading index > after count for the first snapshot's interval
    (the events of the interval before a branch belong to the branch's first snapshot).
    """
    chosen = events[events[:, 1] == delta_index] if len(events) else events
    out = []
    previous = after
    for index in snapshot_index:
        mask = (chosen[:, 0] > previous) & (chosen[:, 0] <= index) if len(chosen) else np.zeros(0, bool)
        conditions = {}
        for _, _, sensor, direction in chosen[mask]:
            conditions[int(sensor)] = "rising" if direction < 0 else "falling"
        out.append({(kind, sensor) for sensor, kind in conditions.items()})
        previous = index
    return out


# ---------------------------------------------------------------------------- evaluation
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


def evaluate(config: BenchConfig, sessions: list[dict], method) -> dict:
    """Healthy false alarms and fault outcomes of one method on the evaluation sessions.

    ``method``: ``start(session)`` gives a per-run state; ``healthy_conditions(state, session,
    position)`` the conditions at the healthy run's snapshot ``position``; ``save(state)`` a
    copy of the state to branch from; ``branch_conditions(state, session, branch, k,
    position)`` the conditions at the branch's snapshot ``k`` (``position``: where in the
    healthy run the branch left it).
    """
    false_alarms, hours, outcomes, alarms = 0, 0.0, [], []
    baseline_t = config.baseline_steps * config.step_s
    pending = 0.0 if method.name == "adwin" else config.pending_s
    for session in sessions:
        healthy = session["healthy"]
        onsets = sorted(((branch["fault"]["onset"], b) for b, branch in enumerate(session["branches"])))
        book = AlertBook(pending, config.resolve_s)
        state = method.start(session)
        saved = {}
        next_onset = 0
        for position, index in enumerate(healthy["snapshot_index"]):
            while next_onset < len(onsets) and onsets[next_onset][0] <= index:
                b = onsets[next_onset][1]
                saved[b] = (copy.deepcopy(book), method.save(state), position)
                next_onset += 1
            conditions = method.healthy_conditions(state, session, position)
            if index < config.baseline_steps:
                continue
            fired = book.observe(index * config.step_s, conditions)
            false_alarms += len(fired)
            alarms.extend({"seed": session["seed"], "step": int(index), "kind": kind, "sensor": SENSOR_NAMES[sensor]}
                          for kind, sensor in fired)
        hours += (session["n_steps"] - config.baseline_steps) * config.step_s / 3600
        for b, branch in enumerate(session["branches"]):
            book, branch_state, position = saved[b]
            fired_at = []
            for k, index in enumerate(branch["snapshot_index"]):
                conditions = method.branch_conditions(branch_state, session, branch, k, position)
                if index * config.step_s < baseline_t:
                    continue
                fired = book.observe(index * config.step_s, conditions)
                if fired:
                    fired_at.append((int(index), sorted(fired)))
            outcomes.append(judge_fault(branch["fault"], fired_at, config))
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


class StepSizeMethod:
    name = "step_size"

    def __init__(self, config, window, threshold, ratio, tail=None):
        self.config, self.window, self.threshold, self.ratio, self.tail = config, window, threshold, ratio, tail

    def start(self, session):
        return {"detector": step_size_detector(self.config, self.window, self.threshold, self.ratio, self.tail)}

    def save(self, state):
        # The detector's own saved form, deep-copied: what the service would checkpoint.
        return {"detector": StepSizeDivergence.from_state_dict(copy.deepcopy(state["detector"].state_dict()))}

    def healthy_conditions(self, state, session, position):
        return self._conditions(state, session["healthy"], position)

    def _conditions(self, state, records, position):
        score = feed_step_size(self.config, state["detector"], int(records["snapshot_index"][position]),
                               records["log_means"][position])
        return step_size_conditions(score)

    def branch_conditions(self, state, session, branch, k, position):
        return self._conditions(state, branch, k)


class VarianceMethod:
    name = "variance"

    def __init__(self, rule: VarianceRule):
        self.rule = rule

    def start(self, session):
        return None

    def save(self, state):
        return None

    def healthy_conditions(self, state, session, position):
        return self.rule.conditions(session["healthy"]["block_log_std"][position])

    def branch_conditions(self, state, session, branch, k, position):
        return self.rule.conditions(branch["block_log_std"][k])


class AdwinMethod:
    name = "adwin"

    def __init__(self, delta_index: int):
        self.delta_index = delta_index

    def start(self, session):
        healthy = session["healthy"]
        return adwin_conditions_by_snapshot(healthy["adwin_events"], self.delta_index, healthy["snapshot_index"])

    def save(self, state):
        return state

    def healthy_conditions(self, state, session, position):
        return state[position]

    def branch_conditions(self, state, session, branch, k, position):
        if k == 0:
            # Healthy drifts between the last snapshot before onset and onset, then the branch's.
            healthy = session["healthy"]
            before = int(healthy["snapshot_index"][position - 1]) if position > 0 else -1
            onset = branch["fault"]["onset"]
            events = healthy["adwin_events"]
            events = events[events[:, 0] < onset] if len(events) else events
            merged = np.concatenate([events, branch["adwin_events"]]) if len(events) else branch["adwin_events"]
            self._branch = adwin_conditions_by_snapshot(merged, self.delta_index, branch["snapshot_index"], before)
        return self._branch[k]


def run_method(config, sessions, method) -> dict:
    return evaluate(config, sessions, method)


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
def step_size_device_statistics(config, session, window) -> np.ndarray:
    detector = step_size_detector(config, window)
    healthy = session["healthy"]
    stats = []
    for index, log_means in zip(healthy["snapshot_index"], healthy["log_means"]):
        score = feed_step_size(config, detector, int(index), log_means)
        if score is not None:
            stats.append(score.device_statistic)
    return np.asarray(stats)


def post_baseline_hours(config, session) -> float:
    return (session["n_steps"] - config.baseline_steps) * config.step_s / 3600


def calibrate_step_size(config, calibration, window):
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
        summary = run_method(config, calibration, AdwinMethod(d))["healthy"]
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


def run_benchmark(config: BenchConfig, jobs: int = 1, log=print, sessions: list[dict] | None = None) -> dict:
    """Learn (or take ``sessions`` from :func:`learn_sessions`), calibrate, evaluate, sweep."""
    started = time.perf_counter()
    results = learn_sessions(config, jobs, log) if sessions is None else sessions
    learned = time.perf_counter()
    calibration = results[:len(config.calibration_seeds)]
    sessions = results[len(config.calibration_seeds):]

    tail = calibrate_step_size(config, calibration, config.window)
    rule, variance_tail = calibrate_variance(config, calibration)
    delta_index, adwin_calibration = calibrate_adwin(config, calibration)
    methods = {
        "step_size": run_method(config, sessions, StepSizeMethod(config, config.window, tail.threshold,
                                                                 config.attribution_ratio, tail)),
        "variance": run_method(config, sessions, VarianceMethod(rule)),
        "adwin": run_method(config, sessions, AdwinMethod(delta_index)),
    }
    sweep = []
    for window in config.sweep_windows:
        window_tail = tail if window == config.window else calibrate_step_size(config, calibration, window)
        for ratio in config.sweep_ratios:
            summary = run_method(config, sessions, StepSizeMethod(config, window, window_tail.threshold, ratio))
            sweep.append({"window": window, "attribution_ratio": ratio, "threshold": window_tail.threshold,
                          "per_8h": summary["healthy"]["per_8h"],
                          **{f"{c}:{key}": summary["faults"][c][key]
                             for c in ("stuck", "broken", "all")
                             for key in ("detection_rate", "delay_median_min", "attribution_precision",
                                         "attribution_recall", "kind_accuracy")}})
    evaluated = time.perf_counter()
    steps = sum(r["steps_learned"] for r in results)
    worker_seconds = sum(r["seconds"] for r in results)
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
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
    print(f"learning {len(config.calibration_seeds)} calibration + {len(config.eval_seeds)} evaluation sessions "
          f"with {args.jobs} job(s)", flush=True)
    sessions = None
    if args.from_records:
        with open(args.out / "records.pkl", "rb") as file:
            saved = pickle.load(file)
        if saved["config"] != replace(config, window=saved["config"].window,
                                      attribution_ratio=saved["config"].attribution_ratio,
                                      pending_s=saved["config"].pending_s, resolve_s=saved["config"].resolve_s):
            parser.error("records.pkl was learned with another configuration")
        sessions = saved["sessions"]
    results = run_benchmark(config, jobs=args.jobs, log=lambda message: print(message, flush=True),
                            sessions=sessions)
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
