"""Per-device learner threads: they consume the readings log in seq order, off the event loop.

Ordering, which is what makes a restart bit-identical to a run that never stopped:

1. A reading is acknowledged only after its group commit into ``readings``.
2. A learner reads the log in seq order, after its own ``learned_seq``; it never sees a
   reading that was not committed, and never one twice.
3. Everything learning derives (predictions, step-size snapshots, checkpoints) is written
   by the learner after it has learned the chunk; a checkpoint records the seq it covers.
4. On start the learner loads the newest checkpoint that restores with its digest (a full
   one, or a delta chain: its full checkpoint and deltas; see :mod:`app.learning.checkpoints`),
   deletes the predictions and snapshots after the checkpoint's seq (a killed run may have
   written some of them), and replays the log from there: learning is deterministic, so it
   writes them again, identically.
5. A checkpoint is a delta on the learner's previous one only when that one is the device's
   newest and what this learner stored or restored; the pipeline's changed rows are cleared
   only once the checkpoint is committed, so a failed write never loses a row.
6. With a ``fence`` (a learner in a ``hordewatch worker``, :class:`app.fleet.service.Fence`),
   every transaction that writes (the restore's deletions, derived rows and alerts,
   baselines, checkpoints, pruning) first checks the device's lease is still the learner's
   epoch; a refused write (:class:`app.fleet.service.LeaseLost`) rolls back whole and the
   learner stops ("fenced"), writing nothing more: another worker has the device and
   continues from the last committed checkpoint. Without a fence (the server's own learners)
   nothing is checked.
7. At most ``learner_slots`` learners of one process are in a chunk at once (learning it,
   writing what was derived, a due checkpoint): the pool's semaphore. It orders nothing (each
   learner's readings are still learned in seq order, by its own thread) and so changes no
   model; it keeps a hundred threads from all asking for the interpreter at once, which made
   every chunk wait 25 to 30 x its CPU time and a learner holding SQLite's write lock wait with
   it. A learner reads its chunk in its slot, through the pool's :class:`app.learning.reader.LogReader`
   (one of its own if built alone): one statement for it and every learner waiting for a slot
   meanwhile, which then find their rows read (each the rows a read of its own gave at that
   moment). It gives its slot up while it waits for a group commit, and takes one again only for a
   checkpoint due by steps (:class:`ChunkSlot`).
8. A request (:meth:`DeviceLearner.request`) is either run by the learner's thread or failed at
   once, never left waiting for its caller's timeout: ``request`` puts it on the queue under
   ``_requests_lock``, and the thread's last act (stopped, fenced or failed alike) takes the same
   lock, marks the learner closed and fails what is queued with the learner's state and error. A
   request that finds the learner closed (or its thread not running) fails at once with them.

Each learner drives one :class:`engine.monitoring.HordeMonitor` (the engine's
:class:`~engine.pipeline.HordePipeline`, :class:`~engine.monitoring.BaselinePolicy` and, unless
disabled, the TD-error residuals and the reading checks), one reading at a time; the rows it
derives are written through :mod:`app.monitoring.service`, and every reading's
``MonitoredReading.conditions`` (every detector's, at each snapshot) is judged by
:func:`app.alerts.service.observe_conditions`. The monitor's whole detector state goes into
every checkpoint.
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from sqlalchemy import select
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.service import AlertTransition, observe_conditions
from app.config import Settings
from app.database import utc_now
from app.fleet.service import LeaseLost
from app.ingest.models import VALUES_DTYPE, Reading
from app.learning import checkpoints
from app.learning.checkpoints import ChainPosition, CheckpointInfo
from app.learning.derived import DerivedWriter
from app.learning.reader import LogReader
from app.monitoring import service as monitoring
from app.monitoring.detection import monitor_for
from app.monitoring.histograms import HistogramBins
from app.ops.stages import TOTALS as STAGES
from app.ops.stages import clock
from engine.monitoring import MONITOR_KINDS, BaselinePolicy, HordeMonitor
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile

log = logging.getLogger("hordewatch.learner")

#: A stopping learner (with a final checkpoint) keeps learning the log until it has caught up,
#: or for at most this long after it was told to stop (LearnerPool.stop_some passes its own bound).
STOP_CATCH_UP_SECONDS = 10.0


class BaselineUnavailable(ValueError):
    """Too few step-size snapshots to fit a baseline from."""


@dataclass
class ModelSnapshot:
    learned_seq: int | None
    steps: int
    state_sha256: str
    missing_by_sensor: dict[str, int] = field(default_factory=dict)
    skipped_readings: int = 0
    gaps: int = 0
    max_gap_s: float | None = None
    sample_period_s: float | None = None
    gap_limit_s: float | None = None


class ChunkSlot:
    """A learner's hold on one of its pool's chunk slots (invariant 7) for one chunk: taken on entry,
    given up (:meth:`give_up`) while the chunk's derived rows wait for their group commit, and taken
    again (:meth:`take`) only for a checkpoint due by steps; released on exit if held. Taking it back
    after every group commit, to leave it at once, made each learner queue twice per chunk behind
    every other learner waiting (a semaphore acquisition and a thread wake-up more per chunk).
    ``slots`` None: no bound, nothing is taken."""

    def __init__(self, slots: threading.Semaphore | None):
        self.slots = slots
        self.held = False

    def __enter__(self) -> "ChunkSlot":
        self.take()
        return self

    def __exit__(self, *exc_info) -> None:
        self.give_up()

    def take(self) -> None:
        if self.slots is not None and not self.held:
            self.slots.acquire()
            self.held = True

    def give_up(self) -> None:
        if self.held:
            self.slots.release()
            self.held = False


class DeviceLearner:
    """One thread per device: restore, replay, then learn each new chunk of the log.

    ``profile`` is the device's engine profile (an :class:`engine.profile.EngineProfile` or
    its dict); a profile the engine refuses fails this learner, not the server.
    """

    def __init__(self, device_id: int, sensors: list[dict], profile: EngineProfile | dict,
                 settings: Settings, session_factory: sessionmaker[Session],
                 on_alert_transitions: Callable[[list[AlertTransition]], None] | None = None,
                 fence: Callable[[Session], None] | None = None, derived_writer: DerivedWriter | None = None,
                 chunk_slots: threading.Semaphore | None = None, log_reader: LogReader | None = None):
        self.device_id = device_id
        # Reads each chunk with the reads of the learners waiting for a slot (the pool's); a learner
        # built alone has a reader of its own, whose group is always just its own read.
        self.log_reader = log_reader if log_reader is not None else LogReader(session_factory.kw["bind"])
        # Commits the derived rows of each chunk with other learners' (None: in a transaction of its own).
        self.derived_writer = derived_writer
        # Shared by the pool's learners: held for a chunk (invariant 7); None: no bound.
        self.chunk_slots = chunk_slots
        # Called inside every writing transaction, before it writes (invariant 6); None: no check.
        self.fence = fence
        self.writes_refused = 0
        self.on_alert_transitions = on_alert_transitions
        self.sensors = sensors
        self.profile = profile
        self.settings = settings
        self.session_factory = session_factory
        self.bins = HistogramBins(settings.histogram_log10_min, settings.histogram_log10_max,
                                  settings.histogram_bins)
        self.monitor: HordeMonitor | None = None
        self.learned_seq: int | None = None
        self.state = "starting"
        self.error: str | None = None
        # Held while the model changes, so that a digest is never taken halfway.
        self.model_lock = threading.Lock()
        self._new_readings = threading.Event()
        self._stopping = threading.Event()
        self._final_checkpoint = True
        self._catch_up_deadline: float | None = None  # set by the first begin_stop
        # Work other threads hand to this one (checkpoints, baseline capture and reset): it
        # runs between chunks, so it never sees the model halfway through a reading.
        self._requests: queue.SimpleQueue[tuple[Callable[[], Any], concurrent.futures.Future]] = queue.SimpleQueue()
        # Held by request's put and the thread's last drain; _closed: that drain happened (invariant 8).
        self._requests_lock = threading.Lock()
        self._closed = False
        self._last_checkpoint_steps = 0
        self._last_checkpoint_time = time.monotonic()
        # The checkpoint the next delta applies to; None: the next checkpoint is full.
        self._checkpoint_base: ChainPosition | None = None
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

    def begin_stop(self, final_checkpoint: bool = True, catch_up_seconds: float | None = None) -> None:
        """Ask the thread to learn what is in the log (with a final checkpoint: until it has read
        to the end of it, for at most ``catch_up_seconds``, default :data:`STOP_CATCH_UP_SECONDS`,
        from the first call), checkpoint (optionally) and end."""
        self._final_checkpoint = final_checkpoint
        if self._catch_up_deadline is None:
            self._catch_up_deadline = time.monotonic() + (
                STOP_CATCH_UP_SECONDS if catch_up_seconds is None else catch_up_seconds)
        self._stopping.set()
        self._new_readings.set()

    def stop(self, final_checkpoint: bool = True, timeout: float | None = None) -> None:
        self.begin_stop(final_checkpoint)
        self._thread.join(timeout)

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def request(self, action: Callable[[], Any]) -> concurrent.futures.Future:
        """Run ``action`` on the learner thread between chunks; the future gets its result."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        with self._requests_lock:  # invariant 8: queued before the last drain, or refused here
            if self._closed or not self._thread.is_alive():
                future.set_exception(self._refusal())
                return future
            self._requests.put((action, future))
        self._new_readings.set()
        return future

    def _refusal(self) -> RuntimeError:
        """Why a request is not served: the learner's state and error (a fenced learner's: the fence's)."""
        return RuntimeError(f"learner is {self.state}: {self.error or f'device {self.device_id} is not learning'}")

    def request_checkpoint(self) -> concurrent.futures.Future:
        return self.request(self._write_checkpoint)

    @property
    def pipeline(self) -> HordePipeline | None:
        return self.monitor.pipeline if self.monitor is not None else None

    @property
    def policy(self) -> BaselinePolicy | None:
        return self.monitor.policy if self.monitor is not None else None

    @property
    def steps(self) -> int:
        return self.monitor.pipeline.steps if self.monitor is not None else 0

    def detector_status(self) -> dict | None:
        """Each detector's calibration (calibrated, or why not): ``HordeMonitor.detector_status``."""
        if self.monitor is None:
            return None
        with self.model_lock:
            return self.monitor.detector_status()

    def snapshot(self) -> ModelSnapshot | None:
        if self.monitor is None:
            return None
        with self.model_lock:
            pipeline = self.monitor.pipeline
            return ModelSnapshot(self.learned_seq, pipeline.steps, pipeline.digest(), pipeline.missing_by_sensor(),
                                 pipeline.skipped_readings, pipeline.gaps, pipeline.max_gap_s,
                                 pipeline.sample_period_s, pipeline.gap_limit())

    # ----------------------------------------------------------------- the thread
    def _run(self) -> None:
        try:
            self._restore_when_database_answers()
            while True:
                stop_seen = self._stopping.is_set()
                self._new_readings.clear()
                try:
                    learned_any = self._read_and_learn_chunk()
                    self._serve_requests()
                except DBAPIError as error:
                    self._recover_from(error)
                    continue
                if self._stopping.is_set():
                    # Invariant (the final checkpoint covers every reading acknowledged before the
                    # stop): the server stops its log writer before its learners, so every reading
                    # it acknowledged is in the log when begin_stop is called. A learner therefore
                    # stops only after a chunk *read after the stop was seen* came back not full:
                    # that read reached the end of the log. One chunk after the stop is not enough:
                    # a learner can be more than a chunk behind (the derived writer's group commits
                    # make each chunk wait up to the gather time, so a fast stream outruns it; the
                    # SIGTERM test then checkpointed seq 132 of 164 acknowledged). The catch-up is
                    # bounded (STOP_CATCH_UP_SECONDS, or the caller's): past it, what is left is
                    # replayed at the next start. Without a final checkpoint (device deleted, lease
                    # lost) there is nothing to catch up for.
                    if not self._final_checkpoint:
                        break
                    if stop_seen and (learned_any != "full" or time.monotonic() >= self._catch_up_deadline):
                        break
                    continue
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
        except LeaseLost as error:  # another worker has the device: stop, write nothing more
            self.writes_refused += 1
            self.state = "fenced"
            self.error = str(error)
            log.warning("learner of device %s stops: %s", self.device_id, error)
        except Exception as error:  # a learner failure must not take the server down
            self.state = "failed"
            self.error = f"{type(error).__name__}: {error}"
            log.exception("learner of device %s failed", self.device_id)
        finally:
            self._close_requests()

    def _close_requests(self) -> None:
        """The thread's last act (invariant 8): no request is queued after this, and those queued fail
        now with the learner's state and error (else they would wait for their caller's timeout, 120 s
        in the learning service, and answer with an empty error)."""
        with self._requests_lock:
            self._closed = True
            if self.state not in ("stopped", "fenced", "failed"):  # pragma: no cover - a BaseException
                self.state = "failed"
            while not self._requests.empty():
                self._requests.get()[1].set_exception(self._refusal())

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

    def _check_fence(self, session: Session) -> None:
        if self.fence is not None:
            self.fence(session)

    def _new_monitor(self) -> HordeMonitor:
        profile = self.profile if isinstance(self.profile, EngineProfile) else EngineProfile.from_dict(self.profile)
        return monitor_for(self.sensors, self.settings, profile)

    def _restore(self) -> None:
        monitor = self._new_monitor()
        learned_seq = None
        base = None
        with self.session_factory() as session:
            restored = checkpoints.restore_newest(session, monitor.pipeline, self.device_id)
            if restored is not None:
                learned_seq = restored.learned_seq
                if restored.detector_state is not None:
                    # The monitor's whole detector state (a policy-only one, saved before the
                    # residuals and reading checks, loads too).
                    monitor.load_state_dict(restored.detector_state)
                covered = restored.seq
                # Deltas continue the chain restored from only if it is the newest: after a
                # fallback past a broken one the next checkpoint starts a clean chain.
                base = restored.position if restored.newest else None
            else:
                covered = -1
            self._check_fence(session)
            # Derived rows after the checkpoint may exist (a kill between their commit and
            # the next checkpoint): replay writes them again, bit for bit. Baselines are
            # derived too (fitted at the end of the warm-up sample); a baseline captured or
            # reset on request is checkpointed before the request returns.
            monitoring.forget_derived_after(session, self.device_id, covered)
            # Baseline versions continue from the stored ones (a version is never reused).
            monitor.versions_issued = monitoring.newest_baseline_version(session, self.device_id)
            session.commit()
        self._last_checkpoint_steps = monitor.pipeline.steps
        self._checkpoint_base = base
        with self.model_lock:
            self.monitor = monitor
            self.learned_seq = learned_seq
        self.state = "replaying"

    def _read_and_learn_chunk(self) -> str | None:
        """Read the next chunk of the log after ``learned_seq`` and learn it, in a chunk slot
        (invariant 7): see :meth:`_learn_chunk`."""
        after = -1 if self.learned_seq is None else self.learned_seq
        if self.derived_writer is not None:
            self.derived_writer.wait_quiet()  # not while the process's derived writes hold the write lock
        limit = self.settings.learn_chunk_readings
        want = self.log_reader.want(self.device_id, after, limit)  # before the wait: read with the others'
        try:
            with ChunkSlot(self.chunk_slots) as slot:
                return self._learn_chunk(self.log_reader.take(want), slot)
        finally:
            self.log_reader.forget(want)

    def _learn_chunk(self, rows: list, slot: ChunkSlot) -> str | None:
        """Learn ``rows``, the next chunk of the log: None if there were none, "full" if the chunk was full.

        ``slot``: this chunk's hold on a chunk slot (invariant 7), given up for the group commit."""
        monitor, pipeline = self.monitor, self.monitor.pipeline
        learn_started = clock()
        if not rows:
            if self.state == "replaying":
                self.state = "learning"
            return None
        predictions, snapshots, judged = [], [], []
        every_prediction = self.settings.predictions_every_steps
        started = time.perf_counter()
        steps_before = pipeline.steps
        with self.model_lock:
            for seq, t, values in rows:
                # One reading at a time, never a batch (invariant 1 of engine.pipeline). NaN
                # is a missing value: the pipeline holds it, or skips an all-missing reading
                # (invariant 5), which has no prediction of its own to store.
                reading = monitor.learn(t, np.frombuffer(values, dtype=VALUES_DTYPE))
                self.learned_seq = seq
                if not reading.learned.skipped and pipeline.steps % every_prediction == 0:
                    predictions.append(monitoring.prediction_row(self.device_id, seq, t,
                                                                 reading.learned.predictions))
                observation, row = reading.observation, None
                version = monitor.policy.baseline_version
                if observation is not None:
                    row = monitoring.snapshot_row(self.device_id, seq, reading.learned.snapshot, observation,
                                                  self.bins, version)
                    snapshots.append(row)
                # reading.conditions: every detector's conditions at this reading (None: nothing was
                # evaluated; at each snapshot a complete list), judged below in order, in device time.
                if observation is not None or reading.conditions is not None:
                    judged.append((float(t), row, observation, version, reading.conditions))
            # Still under the model lock: a reader of the model (REST /model, a checkpoint) sees
            # learned_seq only once the predictions, snapshots and alerts derived up to it are
            # committed (a group commit can take the derived writer's gather time).
            self.learn_seconds_total += time.perf_counter() - started
            self.steps_learned_total += pipeline.steps - steps_before
            STAGES.since("learn", learn_started, len(rows))

            def write_judged(session: Session) -> list[AlertTransition]:
                transitions: list[AlertTransition] = []
                for device_t, row, observation, version, conditions in judged:  # in order: alerts run on device time
                    if observation is not None and observation.fitted is not None:
                        step_from, t_from = observation.sample_from
                        monitoring.add_baseline(session, self.device_id, version, "warm-up", observation.fitted,
                                                step_from, t_from, row)
                    if conditions is not None:
                        transitions += observe_conditions(
                            session, self.device_id, conditions, set(MONITOR_KINDS), device_t=device_t, now=utc_now(),
                            pending_seconds=self.settings.alert_pending_seconds,
                            resolve_seconds=self.settings.alert_resolve_seconds)
                return transitions

            transitions: list[AlertTransition] = []
            if not (predictions or snapshots or judged):
                pass  # nothing derived (every reading skipped, or predictions thinned out): no transaction
            elif self.derived_writer is not None:
                # Committed with the other learners' derived writes (app.learning.derived), fenced per device.
                # Not in a chunk slot meanwhile: the group commit waits up to the gather time for the
                # other learners' chunks, which need the slots to come.
                slot.give_up()
                transitions = self.derived_writer.submit(self.fence, write_judged if judged else None,
                                                         len(rows), predictions, snapshots)
            else:
                writing = clock()
                with self.session_factory() as session:
                    self._check_fence(session)
                    monitoring.store_derived(session, predictions, snapshots)
                    transitions = write_judged(session)
                    session.commit()
                STAGES.since("derived", writing, len(rows))
        if transitions and self.on_alert_transitions is not None:
            self.on_alert_transitions(transitions)
        if self._checkpoint_due(by_time=False):
            slot.take()  # a checkpoint due by steps is written in a slot, as the chunk was learned
            self._write_checkpoint()
        return "full" if len(rows) == self.settings.learn_chunk_readings else "partial"

    # ------------------------------------------------------------------ baseline requests
    def capture_baseline(self) -> int:
        """Fit a baseline now from the snapshots of the last ``baseline_span_steps`` (on this thread)."""
        monitor = self.monitor
        span = self.settings.baseline_span_steps
        with self.session_factory() as session:
            recent = monitoring.snapshots_since(session, self.device_id, monitor.pipeline.steps - span)
            needed = monitor.policy.detector.window + 2
            if len(recent) < needed:
                raise BaselineUnavailable(
                    f"a baseline needs {needed} step-size snapshots in the last "
                    f"{span} steps; device {self.device_id} has {len(recent)}")
            log_means = np.array([np.frombuffer(snapshot.log_step_size_means, "<f8") for snapshot in recent])
            self._check_fence(session)  # before the model changes: a refused capture changes nothing
            with self.model_lock:
                fitted = monitor.capture(log_means)  # the step-size baseline, the residuals and the checks
                version = monitor.issue_version()
            monitoring.retire_active_baseline(session, self.device_id)
            newest = recent[-1]
            # seq: the model's, so that a restart from an older checkpoint drops it with the rest.
            snapshot = {"step": newest.step, "t": newest.t, "seq": self.learned_seq, "log10_min": newest.log10_min,
                        "log10_max": newest.log10_max, "n_bins": newest.n_bins, "counts": newest.counts}
            monitoring.add_baseline(session, self.device_id, version, "request", fitted, recent[0].step,
                                    recent[0].t, snapshot)
            session.commit()
        self._write_checkpoint()
        return version

    def reset_baseline(self) -> None:
        """Retire the baseline; a new one is captured ``baseline_span_steps`` from now.

        The step-size baseline, the residuals' healthy statistics and the reading checks' healthy
        runs are forgotten together, and every open detector alert resolves now (an operator resets
        after a repair, or to accept a new normal); a condition that still holds (a reading still
        out of range) opens a new alert at the next snapshot."""
        with self.session_factory() as session:
            self._check_fence(session)
            with self.model_lock:
                self.monitor.reset(self.monitor.pipeline.steps)
            monitoring.retire_active_baseline(session, self.device_id)
            newest_t = session.scalar(select(Reading.t).where(Reading.device_id == self.device_id,
                                                              Reading.seq == self.learned_seq))
            transitions = observe_conditions(session, self.device_id, [], set(MONITOR_KINDS),
                                             device_t=newest_t if newest_t is not None else 0.0, now=utc_now(),
                                             pending_seconds=self.settings.alert_pending_seconds,
                                             resolve_seconds=0.0)
            session.commit()
        if transitions and self.on_alert_transitions is not None:
            self.on_alert_transitions(transitions)
        self._write_checkpoint()

    # ------------------------------------------------------------ checkpoints, pruning
    def _checkpoint_due(self, by_time: bool) -> bool:
        progressed = self.steps - self._last_checkpoint_steps
        if progressed <= 0:
            return False
        due_by_steps = progressed >= self.settings.checkpoint_every_steps
        return due_by_steps or (by_time and (
            time.monotonic() - self._last_checkpoint_time >= self.settings.checkpoint_every_seconds))

    def _checkpoint_if_due(self, by_time: bool) -> None:
        if self._checkpoint_due(by_time):
            self._write_checkpoint()

    def _serve_requests(self) -> None:
        while not self._requests.empty():
            action, future = self._requests.get()
            try:
                future.set_result(action())
            except LeaseLost as error:  # the requester hears why, and the learner stops
                future.set_exception(error)
                raise
            except Exception as error:
                future.set_exception(error)

    def _write_checkpoint(self) -> CheckpointInfo:
        # Only this thread changes the model, so nothing is learned between the encoding and
        # mark_saved below: the rows counted from there are those changed after this checkpoint.
        pipeline, base = self.monitor.pipeline, self._checkpoint_base
        started = clock()
        with self.model_lock:
            encoded = checkpoints.encode_next(pipeline, base, self.settings.checkpoint_full_every, self.learned_seq)
            kind = encoded.kind
            detector_state = self.monitor.state_dict()
            seq = -1 if self.learned_seq is None else self.learned_seq
            steps = pipeline.steps
        kept = self.settings.checkpoints_kept
        try:
            info = checkpoints.save_checkpoint(self.session_factory, self.device_id, seq, steps, encoded,
                                               base.checkpoint_id if kind == checkpoints.DELTA else None,
                                               detector_state, kept, fence=self.fence)
        except checkpoints.BrokenChain as error:
            log.warning("learner of device %s writes a full checkpoint instead: %s", self.device_id, error)
            with self.model_lock:
                encoded = checkpoints.encode_full(pipeline, self.learned_seq)
            info = checkpoints.save_checkpoint(self.session_factory, self.device_id, seq, steps, encoded, None,
                                               detector_state, kept, fence=self.fence)
        pipeline.mark_saved()
        self._checkpoint_base = ChainPosition(
            info.id, 0 if info.kind == checkpoints.FULL else base.deltas_since_full + 1)
        self._last_checkpoint_steps = steps
        self._last_checkpoint_time = time.monotonic()
        STAGES.since("checkpoint", started)
        return info

    def _prune_if_due(self) -> None:
        if time.monotonic() - self._last_prune_time < self.settings.prune_every_seconds:
            return
        self._last_prune_time = time.monotonic()
        checkpoints.prune_readings(self.session_factory, self.device_id, self.settings.retention_seconds,
                                   fence=self.fence)
