"""Per-device learner threads: they consume the readings log in seq order, off the event loop.

Ordering, which is what makes a restart bit-identical to a run that never stopped:

1. A reading is acknowledged only after its group commit into ``readings``.
2. A learner reads the log in seq order, after its own ``learned_seq``; it never sees a
   reading that was not committed, and never one twice.
3. Everything learning derives (predictions, step-size snapshots, checkpoints) is written
   by the learner after it has learned the chunk; a checkpoint records the seq it covers.
4. On start the learner loads the newest checkpoint, deletes the predictions and snapshots
   after the checkpoint's seq (a killed run may have written some of them), and replays the
   log from there: learning is deterministic, so it writes them again, identically.
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import threading
import time
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Callable

import numpy as np
from sqlalchemy import delete, func, insert, select, update
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.database import utc_now
from app.devices.schemas import EngineProfile
from app.ingest.model import DeviceModel
from app.ingest.models import VALUES_DTYPE, Checkpoint, Reading
from app.alerts.service import AlertTransition, observe_conditions
from app.monitoring.detection import DETECTOR_KINDS, DeviceMonitor, Observation
from app.monitoring.histograms import HistogramBins, step_size_histograms
from app.monitoring.models import Baseline, Prediction, StepSizeSnapshot

log = logging.getLogger("hordewatch.learner")


class BaselineUnavailable(ValueError):
    """Too few step-size snapshots to fit a baseline from."""


@dataclass
class CheckpointInfo:
    id: int
    seq: int
    steps: int
    state_sha256: str
    size_bytes: int


@dataclass
class ModelSnapshot:
    learned_seq: int | None
    steps: int
    state_sha256: str


class DeviceLearner:
    """One thread per device: restore, replay, then learn each new chunk of the log."""

    def __init__(self, device_id: int, sensors: list[dict], profile: EngineProfile,
                 settings: Settings, session_factory: sessionmaker[Session],
                 on_alert_transitions: Callable[[list[AlertTransition]], None] | None = None):
        self.device_id = device_id
        self.on_alert_transitions = on_alert_transitions
        self.sensors = sensors
        self.profile = profile
        self.settings = settings
        self.session_factory = session_factory
        self.bins = HistogramBins(settings.histogram_log10_min, settings.histogram_log10_max,
                                  settings.histogram_bins)
        self.model: DeviceModel | None = None
        self.monitor: DeviceMonitor | None = None
        self._newest_baseline_version = 0
        self.state = "starting"
        self.error: str | None = None
        # Held while the model changes, so that a digest is never taken halfway.
        self.model_lock = threading.Lock()
        self._new_readings = threading.Event()
        self._stopping = threading.Event()
        self._final_checkpoint = True
        # Work other threads hand to this one (checkpoints, baseline capture and reset): it
        # runs between chunks, so it never sees the model halfway through a reading.
        self._requests: queue.SimpleQueue[tuple[Callable[[], Any], concurrent.futures.Future]] = queue.SimpleQueue()
        self._last_checkpoint_steps = 0
        self._last_checkpoint_time = time.monotonic()
        self._last_prune_time = time.monotonic()
        # For /metrics: learning work since this process started (replay included).
        self.steps_learned_total = 0
        self.learn_seconds_total = 0.0
        self._thread = threading.Thread(target=self._run, name=f"learner-{device_id}", daemon=True)

    # -------------------------------------------------------------- control (any thread)
    def start(self) -> None:
        self._thread.start()

    def notify(self) -> None:
        """New readings were committed to the log."""
        self._new_readings.set()

    def begin_stop(self, final_checkpoint: bool = True) -> None:
        """Ask the thread to learn what is in the log, checkpoint (optionally) and end."""
        self._final_checkpoint = final_checkpoint
        self._stopping.set()
        self._new_readings.set()

    def stop(self, final_checkpoint: bool = True, timeout: float | None = None) -> None:
        self.begin_stop(final_checkpoint)
        self._thread.join(timeout)

    def request(self, action: Callable[[], Any]) -> concurrent.futures.Future:
        """Run ``action`` on the learner thread between chunks; the future gets its result."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        if not self._thread.is_alive():
            future.set_exception(RuntimeError(f"learner is {self.state}: {self.error or 'not running'}"))
            return future
        self._requests.put((action, future))
        self._new_readings.set()
        return future

    def request_checkpoint(self) -> concurrent.futures.Future:
        return self.request(self._write_checkpoint)

    @property
    def learned_seq(self) -> int | None:
        return self.model.learned_seq if self.model is not None else None

    @property
    def steps(self) -> int:
        return self.model.steps if self.model is not None else 0

    def snapshot(self) -> ModelSnapshot | None:
        if self.model is None:
            return None
        with self.model_lock:
            return ModelSnapshot(self.model.learned_seq, self.model.steps, self.model.digest())

    # ----------------------------------------------------------------- the thread
    def _run(self) -> None:
        try:
            self._restore_when_database_answers()
            while True:
                self._new_readings.clear()
                try:
                    learned_any = self._learn_chunk()
                    self._serve_requests()
                except DBAPIError as error:
                    self._recover_from(error)
                    continue
                if self._stopping.is_set():
                    break  # the rest of the log is replayed at the next start: stopping stays quick
                if learned_any == "full":
                    continue  # more is waiting: no pause
                if learned_any:
                    # Let readings gather: one chunk and one write of derived rows per interval
                    # instead of per reading, so learners contend less with the log writer.
                    self._stopping.wait(self.settings.learn_interval_seconds)
                    continue
                self._checkpoint_if_due(by_time=True)
                self._prune_if_due()
                self._new_readings.wait(timeout=1.0)
            if self._final_checkpoint and self.steps > self._last_checkpoint_steps:
                self._write_checkpoint()
            self.state = "stopped"
        except Exception as error:  # a learner failure must not take the server down
            self.state = "failed"
            self.error = f"{type(error).__name__}: {error}"
            log.exception("learner of device %s failed", self.device_id)
            while not self._requests.empty():
                self._requests.get()[1].set_exception(RuntimeError(self.error))

    def _restore_when_database_answers(self) -> None:
        while True:
            try:
                return self._restore()
            except DBAPIError as error:
                if self._stopping.is_set():
                    raise
                log.warning("learner of device %s waits for the database: %s", self.device_id, error)
                self.state = "waiting for database"
                time.sleep(1.0)

    def _recover_from(self, error: DBAPIError) -> None:
        # The model may be ahead of what its derived rows say; rather than reason about
        # which write failed, start again from the checkpoint: replay is exact.
        log.warning("learner of device %s lost the database, restarting from its checkpoint: %s",
                    self.device_id, error)
        time.sleep(1.0)
        self._restore_when_database_answers()

    def _restore(self) -> None:
        model = DeviceModel(self.sensors, self.profile)
        monitor = DeviceMonitor([sensor["name"] for sensor in self.sensors], self.settings)
        with self.session_factory() as session:
            newest = session.scalars(
                select(Checkpoint).where(Checkpoint.device_id == self.device_id)
                .order_by(Checkpoint.seq.desc()).limit(1)
            ).first()
            if newest is not None:
                model.restore(newest.state, newest.state_sha256)
                if newest.detector_state is not None:
                    monitor.load_state_dict(newest.detector_state)
                covered = newest.seq
            else:
                covered = -1
            # Derived rows after the checkpoint may exist (a kill between their commit and
            # the next checkpoint): replay writes them again, bit for bit.
            session.execute(delete(Prediction).where(Prediction.device_id == self.device_id,
                                                     Prediction.seq > covered))
            session.execute(delete(StepSizeSnapshot).where(StepSizeSnapshot.device_id == self.device_id,
                                                           StepSizeSnapshot.seq > covered))
            # Baselines are derived too (captured at the end of the warm-up sample); a captured
            # or reset baseline on request is checkpointed before the request returns.
            session.execute(delete(Baseline).where(Baseline.device_id == self.device_id, Baseline.seq > covered))
            self._newest_baseline_version = session.scalar(
                select(func.coalesce(func.max(Baseline.version), 0)).where(Baseline.device_id == self.device_id))
            session.commit()
        self._last_checkpoint_steps = model.steps
        with self.model_lock:
            self.model = model
            self.monitor = monitor
        self.state = "replaying"

    def _learn_chunk(self) -> str | None:
        """Learn the next chunk of the log: None if there was nothing, "full" if the chunk was full."""
        model = self.model
        after = -1 if model.learned_seq is None else model.learned_seq
        with self.session_factory() as session:
            rows = session.execute(
                select(Reading.seq, Reading.t, Reading.values)
                .where(Reading.device_id == self.device_id, Reading.seq > after)
                .order_by(Reading.seq).limit(self.settings.learn_chunk_readings)
            ).all()
        if not rows:
            if self.state == "replaying":
                self.state = "learning"
            return None
        predictions, snapshots, judged = [], [], []
        every_prediction = self.settings.predictions_every_steps
        every_histogram = self.settings.histogram_every_steps
        started = time.perf_counter()
        steps_before = model.steps
        with self.model_lock:
            for seq, t, values in rows:
                learned = model.learn(seq, t, np.frombuffer(values, dtype=VALUES_DTYPE))
                if model.steps % every_prediction == 0:
                    predictions.append({"device_id": self.device_id, "seq": seq, "t": t,
                                        "values": learned.predictions.astype(VALUES_DTYPE).tobytes()})
                if learned.took_step and model.steps % every_histogram == 0:
                    row, observation = self._snapshot_row(seq, t)
                    snapshots.append(row)
                    judged.append((row, observation))
        self.learn_seconds_total += time.perf_counter() - started
        self.steps_learned_total += model.steps - steps_before
        transitions: list[AlertTransition] = []
        with self.session_factory() as session:
            if predictions:
                session.execute(insert(Prediction), predictions)
            if snapshots:
                session.execute(insert(StepSizeSnapshot), snapshots)
            for row, observation in judged:  # in snapshot order: the alert lifecycle runs on device time
                transitions += self._record_observation(session, row, observation)
            session.commit()
        if transitions and self.on_alert_transitions is not None:
            self.on_alert_transitions(transitions)
        self._checkpoint_if_due(by_time=False)
        return "full" if len(rows) == self.settings.learn_chunk_readings else "partial"

    def _snapshot_row(self, seq: int, t: float) -> tuple[dict, Observation]:
        horde = self.model.horde
        updated = horde.updated_features()
        step_sizes = horde.step_sizes()
        counts = step_size_histograms(step_sizes, updated, self.bins)
        log_means, observation = self.monitor.observe_horde(horde, t, step_sizes, updated)
        if observation.fitted is not None:
            self._newest_baseline_version += 1
            self.monitor.baseline_version = self._newest_baseline_version
        score = observation.score
        row = {
            "device_id": self.device_id, "step": horde.steps, "seq": seq, "t": t, "created_at": utc_now(),
            "log10_min": self.bins.log10_min, "log10_max": self.bins.log10_max, "n_bins": self.bins.n_bins,
            "never_updated": int(updated.size - updated.sum()),
            "counts": counts.astype("<i4").tobytes(),
            "log_step_size_means": log_means.astype("<f8").tobytes(),
            "divergence": None if score is None else score.statistics.astype("<f8").tobytes(),
            "device_statistic": None if score is None else score.device_statistic,
            "threshold": None if score is None else score.threshold,
            "baseline_version": None if score is None else self.monitor.baseline_version,
        }
        return row, observation

    def _record_observation(self, session: Session, row: dict, observation: Observation) -> list[AlertTransition]:
        """A baseline fitted at this snapshot, and the alert conditions its score gives."""
        if observation.fitted is not None:
            start_step, start_t = self.monitor.sample_from
            session.add(self._baseline_row("warm-up", observation.fitted, start_step, start_t, row))
        if observation.score is None:
            return []
        settings = self.settings
        return observe_conditions(session, self.device_id, self.monitor.conditions(observation.score),
                                  set(DETECTOR_KINDS), device_t=row["t"], now=utc_now(),
                                  pending_seconds=settings.alert_pending_seconds,
                                  resolve_seconds=settings.alert_resolve_seconds)

    def _baseline_row(self, reason: str, fitted, step_from: int, t_from: float, snapshot: dict) -> Baseline:
        return Baseline(
            device_id=self.device_id, version=self.monitor.baseline_version, reason=reason,
            step_from=step_from, step_to=snapshot["step"], t_from=t_from, t_to=snapshot["t"], seq=snapshot["seq"],
            n_snapshots=fitted.n_snapshots, detector=fitted.state_dict(),
            log10_min=snapshot["log10_min"], log10_max=snapshot["log10_max"], n_bins=snapshot["n_bins"],
            counts=snapshot["counts"], created_at=utc_now(),
        )

    # ------------------------------------------------------------------ baseline requests
    def capture_baseline(self) -> int:
        """Fit a baseline now from the snapshots of the last ``baseline_span_steps`` (on this thread)."""
        steps = self.model.steps
        with self.session_factory() as session:
            recent = session.execute(
                select(StepSizeSnapshot).where(StepSizeSnapshot.device_id == self.device_id,
                                               StepSizeSnapshot.step > steps - self.settings.baseline_span_steps,
                                               StepSizeSnapshot.log_step_size_means.is_not(None))
                .order_by(StepSizeSnapshot.step)).scalars().all()
            needed = self.monitor.detector.window + 2
            if len(recent) < needed:
                raise BaselineUnavailable(
                    f"a baseline needs {needed} step-size snapshots in the last "
                    f"{self.settings.baseline_span_steps} steps; device {self.device_id} has {len(recent)}")
            log_means = np.array([np.frombuffer(snapshot.log_step_size_means, "<f8") for snapshot in recent])
            with self.model_lock:
                fitted = self.monitor.capture(log_means)
                self._newest_baseline_version += 1
                self.monitor.baseline_version = self._newest_baseline_version
            self._retire_active_baseline(session)
            newest = recent[-1]
            snapshot = {"step": newest.step, "t": newest.t, "seq": newest.seq, "log10_min": newest.log10_min,
                        "log10_max": newest.log10_max, "n_bins": newest.n_bins, "counts": newest.counts}
            # seq: the model's, so that a restart from an older checkpoint drops it with the rest.
            baseline = self._baseline_row("request", fitted, recent[0].step, recent[0].t,
                                          {**snapshot, "seq": self.model.learned_seq})
            session.add(baseline)
            session.commit()
        self._write_checkpoint()
        return self.monitor.baseline_version

    def reset_baseline(self) -> None:
        """Retire the baseline; a new one is captured ``baseline_span_steps`` from now.

        The open step-size alerts were judged against the retired baseline: they resolve now
        (an operator resets after a repair, or to accept a new normal)."""
        with self.session_factory() as session:
            with self.model_lock:
                self.monitor.reset(self.model.steps)
            self._retire_active_baseline(session)
            newest_t = session.scalar(select(Reading.t).where(Reading.device_id == self.device_id,
                                                              Reading.seq == self.model.learned_seq))
            transitions = observe_conditions(session, self.device_id, [], set(DETECTOR_KINDS),
                                             device_t=newest_t if newest_t is not None else 0.0, now=utc_now(),
                                             pending_seconds=self.settings.alert_pending_seconds,
                                             resolve_seconds=0.0)
            session.commit()
        if transitions and self.on_alert_transitions is not None:
            self.on_alert_transitions(transitions)
        self._write_checkpoint()

    def _retire_active_baseline(self, session: Session) -> None:
        session.execute(update(Baseline).where(Baseline.device_id == self.device_id, Baseline.retired_at.is_(None))
                        .values(retired_at=utc_now()))

    def _checkpoint_if_due(self, by_time: bool) -> None:
        progressed = self.steps - self._last_checkpoint_steps
        if progressed <= 0:
            return
        due_by_steps = progressed >= self.settings.checkpoint_every_steps
        due_by_time = by_time and (
            time.monotonic() - self._last_checkpoint_time >= self.settings.checkpoint_every_seconds
        )
        if due_by_steps or due_by_time:
            self._write_checkpoint()

    def _serve_requests(self) -> None:
        while not self._requests.empty():
            action, future = self._requests.get()
            try:
                future.set_result(action())
            except Exception as error:
                future.set_exception(error)

    def _write_checkpoint(self) -> CheckpointInfo:
        with self.model_lock:
            blob, digest = self.model.to_checkpoint()
            detector_state = self.monitor.state_dict()
            seq = -1 if self.model.learned_seq is None else self.model.learned_seq
            steps = self.model.steps
        with self.session_factory() as session:
            checkpoint = Checkpoint(device_id=self.device_id, seq=seq, steps=steps, state=blob,
                                    state_sha256=digest, detector_state=detector_state, created_at=utc_now())
            session.add(checkpoint)
            session.flush()
            kept = select(Checkpoint.id).where(Checkpoint.device_id == self.device_id) \
                .order_by(Checkpoint.seq.desc(), Checkpoint.id.desc()).limit(self.settings.checkpoints_kept)
            session.execute(delete(Checkpoint).where(Checkpoint.device_id == self.device_id,
                                                     Checkpoint.id.not_in(kept.scalar_subquery())))
            session.commit()
            info = CheckpointInfo(checkpoint.id, seq, steps, digest, len(blob))
        self._last_checkpoint_steps = steps
        self._last_checkpoint_time = time.monotonic()
        return info

    def _prune_if_due(self) -> None:
        if time.monotonic() - self._last_prune_time < self.settings.prune_every_seconds:
            return
        self._last_prune_time = time.monotonic()
        prune_readings(self.session_factory, self.device_id, self.settings.retention_seconds)


def prune_readings(session_factory: sessionmaker[Session], device_id: int, retention_seconds: float) -> int:
    """Delete readings older than the retention window and covered by the oldest kept checkpoint.

    The oldest, not the newest: should the newest checkpoint fail to load, the one before it
    still has every reading it needs. Predictions go with their readings.
    """
    with session_factory() as session:
        covered = session.scalar(select(func.min(Checkpoint.seq)).where(Checkpoint.device_id == device_id))
        if covered is None:
            return 0
        cutoff = utc_now() - timedelta(seconds=retention_seconds)
        pruned = session.execute(delete(Reading).where(
            Reading.device_id == device_id, Reading.seq <= covered, Reading.received_at < cutoff)).rowcount
        first_kept = session.scalar(select(func.min(Reading.seq)).where(Reading.device_id == device_id))
        session.execute(delete(Prediction).where(
            Prediction.device_id == device_id, Prediction.seq <= covered,
            Prediction.seq < (first_kept if first_kept is not None else covered + 1)))
        session.commit()
        return pruned


class LearnerPool:
    """The learners of all devices, by device id."""

    def __init__(self, settings: Settings, session_factory: sessionmaker[Session],
                 on_alert_transitions: Callable[[list[AlertTransition]], None] | None = None):
        self.settings = settings
        self.session_factory = session_factory
        self.on_alert_transitions = on_alert_transitions
        self._learners: dict[int, DeviceLearner] = {}
        self._lock = threading.Lock()

    def start(self, device_id: int, sensors: list[dict], profile: EngineProfile) -> DeviceLearner:
        with self._lock:
            learner = DeviceLearner(device_id, sensors, profile, self.settings, self.session_factory,
                                    self.on_alert_transitions)
            self._learners[device_id] = learner
        learner.start()
        return learner

    def get(self, device_id: int) -> DeviceLearner | None:
        return self._learners.get(device_id)

    def notify(self, device_ids) -> None:
        for device_id in device_ids:
            learner = self._learners.get(device_id)
            if learner is not None:
                learner.notify()

    def remove(self, device_id: int) -> None:
        with self._lock:
            learner = self._learners.pop(device_id, None)
        if learner is not None:
            learner.stop(final_checkpoint=False)

    def stop_all(self) -> None:
        with self._lock:
            learners = list(self._learners.values())
            self._learners.clear()
        for learner in learners:  # all at once: the final checkpoints are written in parallel
            learner.begin_stop()
        for learner in learners:
            learner.stop()
