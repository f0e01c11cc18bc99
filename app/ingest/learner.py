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

import numpy as np
from sqlalchemy import delete, func, insert, select
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.database import utc_now
from app.devices.schemas import EngineProfile
from app.ingest.model import DeviceModel
from app.ingest.models import VALUES_DTYPE, Checkpoint, Reading
from app.monitoring.histograms import HistogramBins, step_size_histograms
from app.monitoring.models import Prediction, StepSizeSnapshot

log = logging.getLogger("hordewatch.learner")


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
                 settings: Settings, session_factory: sessionmaker[Session]):
        self.device_id = device_id
        self.sensors = sensors
        self.profile = profile
        self.settings = settings
        self.session_factory = session_factory
        self.bins = HistogramBins(settings.histogram_log10_min, settings.histogram_log10_max,
                                  settings.histogram_bins)
        self.model: DeviceModel | None = None
        self.state = "starting"
        self.error: str | None = None
        # Held while the model changes, so that a digest is never taken halfway.
        self.model_lock = threading.Lock()
        self._new_readings = threading.Event()
        self._stopping = threading.Event()
        self._final_checkpoint = True
        self._checkpoint_requests: queue.SimpleQueue[concurrent.futures.Future] = queue.SimpleQueue()
        self._last_checkpoint_steps = 0
        self._last_checkpoint_time = time.monotonic()
        self._last_prune_time = time.monotonic()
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

    def request_checkpoint(self) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        if not self._thread.is_alive():
            future.set_exception(RuntimeError(f"learner is {self.state}: {self.error or 'not running'}"))
            return future
        self._checkpoint_requests.put(future)
        self._new_readings.set()
        return future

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
                    self._serve_checkpoint_requests()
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
            while not self._checkpoint_requests.empty():
                self._checkpoint_requests.get().set_exception(RuntimeError(self.error))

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
        with self.session_factory() as session:
            newest = session.scalars(
                select(Checkpoint).where(Checkpoint.device_id == self.device_id)
                .order_by(Checkpoint.seq.desc()).limit(1)
            ).first()
            if newest is not None:
                model.restore(newest.state, newest.state_sha256)
                covered = newest.seq
            else:
                covered = -1
            # Derived rows after the checkpoint may exist (a kill between their commit and
            # the next checkpoint): replay writes them again, bit for bit.
            session.execute(delete(Prediction).where(Prediction.device_id == self.device_id,
                                                     Prediction.seq > covered))
            session.execute(delete(StepSizeSnapshot).where(StepSizeSnapshot.device_id == self.device_id,
                                                           StepSizeSnapshot.seq > covered))
            session.commit()
        self._last_checkpoint_steps = model.steps
        with self.model_lock:
            self.model = model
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
        predictions, snapshots = [], []
        every_prediction = self.settings.predictions_every_steps
        every_histogram = self.settings.histogram_every_steps
        with self.model_lock:
            for seq, t, values in rows:
                learned = model.learn(seq, t, np.frombuffer(values, dtype=VALUES_DTYPE))
                if model.steps % every_prediction == 0:
                    predictions.append({"device_id": self.device_id, "seq": seq, "t": t,
                                        "values": learned.predictions.astype(VALUES_DTYPE).tobytes()})
                if learned.took_step and model.steps % every_histogram == 0:
                    snapshots.append(self._snapshot_row(seq, t))
        with self.session_factory() as session:
            if predictions:
                session.execute(insert(Prediction), predictions)
            if snapshots:
                session.execute(insert(StepSizeSnapshot), snapshots)
            session.commit()
        self._checkpoint_if_due(by_time=False)
        return "full" if len(rows) == self.settings.learn_chunk_readings else "partial"

    def _snapshot_row(self, seq: int, t: float) -> dict:
        horde = self.model.horde
        updated = horde.updated_features()
        counts = step_size_histograms(horde.step_sizes(), updated, self.bins)
        return {
            "device_id": self.device_id, "step": horde.steps, "seq": seq, "t": t, "created_at": utc_now(),
            "log10_min": self.bins.log10_min, "log10_max": self.bins.log10_max, "n_bins": self.bins.n_bins,
            "never_updated": int(updated.size - updated.sum()),
            "counts": counts.astype("<i4").tobytes(),
        }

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

    def _serve_checkpoint_requests(self) -> None:
        while not self._checkpoint_requests.empty():
            future = self._checkpoint_requests.get()
            try:
                future.set_result(self._write_checkpoint())
            except Exception as error:
                future.set_exception(error)

    def _write_checkpoint(self) -> CheckpointInfo:
        with self.model_lock:
            blob, digest = self.model.to_checkpoint()
            seq = -1 if self.model.learned_seq is None else self.model.learned_seq
            steps = self.model.steps
        with self.session_factory() as session:
            checkpoint = Checkpoint(device_id=self.device_id, seq=seq, steps=steps, state=blob,
                                    state_sha256=digest, created_at=utc_now())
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

    def __init__(self, settings: Settings, session_factory: sessionmaker[Session]):
        self.settings = settings
        self.session_factory = session_factory
        self._learners: dict[int, DeviceLearner] = {}
        self._lock = threading.Lock()

    def start(self, device_id: int, sensors: list[dict], profile: EngineProfile) -> DeviceLearner:
        with self._lock:
            learner = DeviceLearner(device_id, sensors, profile, self.settings, self.session_factory)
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
