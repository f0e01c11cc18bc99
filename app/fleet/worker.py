"""``hordewatch worker``: a process that learns the devices it holds leases on.

Every ``worker_poll_seconds`` (sooner on a Postgres ``NOTIFY`` of a new device, see
:data:`app.fleet.service.DEVICES_CHANNEL`) the worker, in one transaction: gives new devices
a lease row, renews its leases and its heartbeat (same expiry), and learns which leases it
lost. Then it
stops the learners of lost devices (without a final checkpoint: their writes would be refused
anyway), moves towards its fair share (``ceil(devices / live workers)``): it claims free or
expired leases up to it, or hands back what is above it (final checkpoint, then release), and
starts a learner, fenced by (worker id, epoch), for each device claimed. A learner resumes
from the device's newest checkpoint and replays the log: the same model, bit for bit, as if
it had never moved.

SIGTERM (or SIGINT): every learner stops after its chunk and writes its final checkpoint (in
parallel), then the leases are released and the heartbeat row deleted: the other workers
claim the devices at their next poll. The whole is bounded by ``worker_stop_seconds``: a
learner still running then is abandoned, and anything it writes later is refused.

Requests that need a device's live learner (a checkpoint now, a baseline capture or reset:
``learner_requests`` rows a server inserted, see :mod:`app.learning.service`) are taken at each
poll, and at once on a Postgres ``NOTIFY`` (:data:`app.fleet.service.REQUESTS_CHANNEL`): the
pending, unexpired ones of the devices this worker holds whose learner has restored, each with
one conditional ``UPDATE`` (so two workers never run one). Each runs on the learner's thread by
the same learner methods as in a server with its own learners; its answer or error is written
from a small thread when the learner's future completes, never in the lease loop. A learner that
lost its lease fails the request (its own write is refused); one that stopped before serving it
fails it as a stopped learner refuses a request.

Learners find new readings by polling the log (a caught-up learner looks once a second):
the server's log writer notifies only its own process's learners.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import faulthandler
import gc
import logging
import os
import select as fd_select  # sqlalchemy.select is "select" here
import signal
import socket
import sys
import threading
import time
import uuid
from datetime import timedelta

from sqlalchemy import event, select
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.silences import SilenceFilter
from app.alerts.webhooks import WebhookNotifier
from app.config import Settings
from app.database import SqliteWriteGate, make_engine, make_session_factory, write_gate
from app.devices.models import Device
from app.errors import ServiceError
from app.fleet import service
from app.fleet.supervisor import DUMP_STACKS_SIGNAL
from app.learning import service as learning
from app.learning.learner import DeviceLearner
from app.learning.pool import LearnerPool, learner_slots_for, warm_up_engine
from app.ops.collector import freeze_startup_objects

log = logging.getLogger("hordewatch.worker")

#: Request rows older than this are deleted (they were answered, withdrawn or abandoned long ago).
REQUESTS_KEPT_SECONDS = 24 * 3600.0


def new_worker_id() -> str:
    return f"{socket.gethostname()[:60]}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


class FleetWorker:
    """The lease loop around a :class:`LearnerPool` (see the module's docstring)."""

    def __init__(self, settings: Settings, worker_id: str | None = None):
        self.settings = settings
        self.worker_id = worker_id or new_worker_id()
        self.engine = make_engine(settings)
        if self.engine.dialect.name == "postgresql":
            # A worker paused inside a transaction (SIGSTOP, a lost host) must not keep its lease
            # row locked past the lease: the server ends such a session, its locks go with it.
            idle_ms = int(max(1.0, settings.lease_seconds) * 1000)

            @event.listens_for(self.engine, "connect")
            def _session_limits(dbapi_connection, _record):
                with dbapi_connection.cursor() as cursor:
                    cursor.execute(f"SET idle_in_transaction_session_timeout = {idle_ms}")
                dbapi_connection.commit()

        self.session_factory: sessionmaker[Session] = make_session_factory(self.engine)
        self.write_gate = write_gate(self.engine)  # SQLite's, around the lease poll's write transaction
        # The learners are held quiet through that transaction exactly when it queues at a real gate.
        self._quiet_for_lease_poll = isinstance(self.write_gate, SqliteWriteGate)
        # Alert notifications of this worker's learners; the repeats of firing alerts are the
        # server's (it reads them from the database), so none here.
        self.notifier = WebhookNotifier.from_settings(settings)
        self.notifier.firing_alerts = None
        self.silence_filter = SilenceFilter(self.session_factory, self.notifier)
        self.pool = LearnerPool(settings, self.session_factory, on_alert_transitions=self.silence_filter.notify,
                                slots=learner_slots_for(settings, worker_database=self.engine.dialect.name))
        self.held: dict[int, int] = {}  # device_id -> epoch
        self.stopping = threading.Event()
        # Wake-ups of the lease loop (a stop, a NOTIFY, a signal) are bytes on a pipe it selects on,
        # not an Event: a signal handler runs on the main thread between two bytecodes, and one
        # that set an Event while the loop's own wait held that Event's lock deadlocked the worker
        # (the handler waited for a lock its own thread held: a local worker that never stopped,
        # seen in tests/test_local_workers.py). The pipe needs no lock; ``run_worker`` also makes it
        # the interpreter's wakeup fd, so a signal received by any thread ends the select at once.
        self._wake_read, self._wake_write = os.pipe()
        os.set_blocking(self._wake_read, False)
        os.set_blocking(self._wake_write, False)
        self._stop_requested = False  # set by the signal handler: a plain assignment, no lock
        self._listener: threading.Thread | None = None
        # Requests taken and not yet answered: request id -> (device id, action, learner, its future).
        self._in_flight: dict[int, tuple[int, str, DeviceLearner, concurrent.futures.Future]] = {}
        self._in_flight_lock = threading.Lock()
        # Writes the answers (off the learner threads and the lease loop).
        self._answers = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="worker-answers")

    # ------------------------------------------------------------------ one poll
    def step(self) -> None:
        """Renew, drop what was lost, then claim up to (or hand back down to) the fair share."""
        settings = self.settings
        # On SQLite the one write transaction of the poll holds the database's write lock, which the
        # server's log writer needs for every acknowledgement: it goes through the write gate (queued in
        # the kernel beside the log writer and the derived writer, not in SQLite's busy sleeps), with
        # this process's learners held before their next chunk meanwhile (the derived writer's quiet)
        # so that its statements are not kept waiting for the interpreter. Measured: 100 to 190 ms of
        # wall time for 20 to 30 ms of CPU each second, ungated, at 400 devices; at times 0.8 to 1.8 s.
        quiet = self.pool.derived_writer.quiet() if self._quiet_for_lease_poll else contextlib.nullcontext()
        with quiet, self.write_gate, self.session_factory() as session:
            now = service.database_now(session)
            service.ensure_leases(session)
            lost = service.renew(session, self.worker_id, self.held, now, settings.lease_seconds)
            service.heartbeat(session, self.worker_id, now, settings.lease_seconds)
            service.forget_requests(session, now - timedelta(seconds=REQUESTS_KEPT_SECONDS))
            session.commit()
        for device_id in lost:
            log.warning("worker %s lost the lease of device %s (epoch %s): its learner stops",
                        self.worker_id, device_id, lost[device_id])
            self.held.pop(device_id, None)
            self.pool.abandon(device_id)
        for device_id, learner in self.pool.all().items():
            if learner.state == "fenced":  # its own write found the lease gone before the renew did
                self.held.pop(device_id, None)
                self.pool.abandon(device_id)
        with self.session_factory() as session:
            share = service.share_for(session, now)
        if len(self.held) > share:
            # Not longer than half a lease: the leases kept are renewed only at the next poll.
            self.hand_back(sorted(self.held)[share:], min(settings.worker_stop_seconds, settings.lease_seconds / 2))
        elif len(self.held) < share:
            self._claim(share - len(self.held))
        self._fail_unserved()
        self._take_requests()

    def _claim(self, wanted: int) -> None:
        with self.session_factory() as session:
            now = service.database_now(session)
            claimed = service.claim(session, self.worker_id, now, self.settings.lease_seconds, wanted)
            session.commit()
        if not claimed:
            return
        with self.session_factory() as session:
            devices = {device.id: device for device in
                       session.scalars(select(Device).where(Device.id.in_(list(claimed))))}
        for device_id, epoch in sorted(claimed.items()):
            device = devices.get(device_id)
            if device is None:  # deleted meanwhile (its lease went with it)
                continue
            self.held[device_id] = epoch
            log.info("worker %s learns device %s (epoch %s)", self.worker_id, device_id, epoch)
            self.pool.start_device(device, fence=service.Fence(device_id, self.worker_id, epoch))

    def hand_back(self, device_ids, timeout: float | None = None) -> None:
        """Final checkpoints of these devices' learners, then release their leases."""
        device_ids = [device_id for device_id in device_ids if device_id in self.held]
        if not device_ids:
            return
        timeout = self.settings.worker_stop_seconds if timeout is None else timeout
        still_running = self.pool.stop_some(device_ids, timeout)
        for learner in still_running:
            log.warning("worker %s: learner of device %s did not stop in %.1f s; its lease is released anyway "
                        "(its later writes are refused)", self.worker_id, learner.device_id, timeout)
        handed = {device_id: self.held.pop(device_id) for device_id in device_ids}
        with self.session_factory() as session:
            service.release(session, self.worker_id, handed)
            session.commit()
        log.info("worker %s handed back devices %s", self.worker_id, sorted(handed))

    # ------------------------------------------------------------------ learner requests
    def _take_requests(self) -> None:
        """Take the pending requests of the held devices whose learner has restored (or has
        ended: it refuses them as the server's own would), and hand each to its learner."""
        ready = [device_id for device_id in self.held
                 if (learner := self.pool.get(device_id)) is not None
                 and (learner.monitor is not None or not learner.is_alive())]
        if not ready:
            return
        with self.session_factory() as session:
            taken = service.take_requests(session, self.worker_id, ready, service.database_now(session))
            session.commit()
        for request_id, device_id, action in taken:
            log.info("worker %s runs request %s of device %s: %s", self.worker_id, request_id, device_id, action)
            try:
                learner, future = learning.ask_learner(self.pool, device_id, action)
            except ServiceError as refused:
                self._answers.submit(self._finish, request_id, None, refused.detail)
                continue
            with self._in_flight_lock:
                self._in_flight[request_id] = (device_id, action, learner, future)
            future.add_done_callback(lambda _done, request_id=request_id: self._answer_soon(request_id))

    def _answer_soon(self, request_id: int, future: concurrent.futures.Future | None = None) -> None:
        try:
            self._answers.submit(self._answer, request_id, future)
        except RuntimeError:  # shut down: the worker has stopped, and answered what it could
            pass

    def _answer(self, request_id: int, future: concurrent.futures.Future | None = None) -> None:
        """Write a taken request's answer: its learner's (``future``: instead of the learner's own)."""
        with self._in_flight_lock:
            taken = self._in_flight.pop(request_id, None)
        if taken is None:  # answered already
            return
        device_id, action, _learner, learned = taken
        try:
            answer = learning.learner_answer(self.pool, device_id, action, learned if future is None else future)
        except ServiceError as refused:
            return self._finish(request_id, None, refused.detail)
        self._finish(request_id, learning.encode_answer(action, answer), None)

    def _finish(self, request_id: int, result: dict | None, error: str | None) -> None:
        try:
            with self.session_factory() as session:
                service.finish_request(session, request_id, self.worker_id, service.database_now(session),
                                       result=result, error=error)
                session.commit()
        except Exception:  # the server waiting for it answers 504 at its bound
            log.exception("worker %s could not write the answer of request %s", self.worker_id, request_id)

    def _fail_unserved(self, stopping: bool = False) -> None:
        """Answer the requests whose learner ended without serving them (stopped, handed back,
        abandoned) as that learner refuses a request; ``stopping``: every one still unanswered."""
        with self._in_flight_lock:
            unserved = [(request_id, learner) for request_id, (_device_id, _action, learner, future)
                        in self._in_flight.items() if not future.done() and (stopping or not learner.is_alive())]
        for request_id, learner in unserved:
            if learner.is_alive():
                refusal: concurrent.futures.Future = concurrent.futures.Future()
                refusal.set_exception(RuntimeError(f"worker {self.worker_id} stopped before the learner served it"))
            else:
                refusal = learner.request(lambda: None)  # a stopped learner's refusal: "learner is stopped: ..."
            self._answer_soon(request_id, refusal)

    # ------------------------------------------------------------------ the process
    def run(self) -> None:
        # Not the server's short switch interval: every thread waiting for the GIL wakes once per
        # interval to ask for it, and a worker has a learner thread per device. At 0.5 ms, after any
        # pause (a collection, a write transaction) the learners whose waits had ended meanwhile (50
        # to 120 threads runnable at once, measured) woke 2,000 times a second each, and the thread
        # holding the GIL got a core so seldom that a gen-2 collection of 150 ms of CPU took 1.4 to
        # 1.6 s, with the derived writer's write gate held through it and the server's acks behind it.
        sys.setswitchinterval(self.settings.worker_gil_switch_interval_s)
        warm_up_engine()
        self.notifier.start()
        if self.engine.dialect.name == "postgresql":
            self._listener = threading.Thread(target=self._listen, name="worker-listen", daemon=True)
            self._listener.start()
        log.info("worker %s started (%d start-up objects frozen out of the collector's walks)", self.worker_id,
                 gc.get_freeze_count())
        # Heartbeat first and claim one poll later: workers started together then see each
        # other before claiming, instead of the first taking every device and handing most back.
        try:
            with self.session_factory() as session:
                service.heartbeat(session, self.worker_id, service.database_now(session), self.settings.lease_seconds)
                session.commit()
        except Exception as error:
            log.warning("worker %s: first heartbeat failed: %s", self.worker_id, error)
        self._sleep(self.settings.worker_poll_seconds)
        while not self._stopped():
            try:
                self.step()
            except Exception as error:  # the database may be away for a while: try again next poll
                log.warning("worker %s: lease poll failed: %s", self.worker_id, error)
            self._sleep(self.settings.worker_poll_seconds)
        self.stopping.set()  # here, not in the signal handler: the listener thread waits on it
        self.shutdown()

    def stop(self) -> None:
        """Stop the lease loop (from any thread; not from a signal handler: :meth:`request_stop`)."""
        self.stopping.set()
        self.wake()

    def request_stop(self) -> None:
        """:meth:`stop` for a signal handler: takes no lock (the loop's thread may hold any)."""
        self._stop_requested = True
        self.wake()

    def wake(self) -> None:
        """End the lease loop's current sleep (a byte on its pipe; a full pipe is a wake-up already)."""
        try:
            os.write(self._wake_write, b"\0")
        except BlockingIOError:
            pass

    def _stopped(self) -> bool:
        return self._stop_requested or self.stopping.is_set()

    def _sleep(self, seconds: float) -> None:
        """Wait up to ``seconds`` for a wake-up, then take every byte waiting."""
        if not self._stopped():
            fd_select.select([self._wake_read], [], [], seconds)
        try:
            while os.read(self._wake_read, 4096):
                pass
        except BlockingIOError:
            pass

    def shutdown(self) -> None:
        started = time.monotonic()
        try:
            self.hand_back(list(self.held), self.settings.worker_stop_seconds)
            self._fail_unserved(stopping=True)
            self._answers.shutdown(wait=True)
            with self.session_factory() as session:
                service.forget_worker(session, self.worker_id)
                session.commit()
        finally:
            self.notifier.stop(timeout=1.0)
            self.engine.dispose()
        log.info("worker %s stopped in %.2f s", self.worker_id, time.monotonic() - started)

    def _listen(self) -> None:
        """Postgres LISTEN on :data:`app.fleet.service.DEVICES_CHANNEL` and
        :data:`~app.fleet.service.REQUESTS_CHANNEL`: a new device or request wakes the lease loop at once."""
        import psycopg

        url = self.engine.url.set(drivername="postgresql").render_as_string(hide_password=False)
        while not self.stopping.is_set():
            try:
                with psycopg.connect(url, autocommit=True) as connection:
                    connection.execute(f"LISTEN {service.DEVICES_CHANNEL}")
                    connection.execute(f"LISTEN {service.REQUESTS_CHANNEL}")
                    while not self.stopping.is_set():
                        for _notice in connection.notifies(timeout=1.0):
                            self.wake()
            except Exception as error:  # reconnect after a pause; polling goes on meanwhile
                log.warning("worker %s: LISTEN failed: %s", self.worker_id, error)
                self.stopping.wait(self.settings.worker_poll_seconds)


def lower_priority(niceness: int) -> int:
    """Take at least ``niceness`` for this thread and those it starts (never a higher priority:
    that needs privileges); returns the niceness now."""
    current = os.getpriority(os.PRIO_PROCESS, 0)
    if niceness > current:
        os.setpriority(os.PRIO_PROCESS, 0, niceness)
    return os.getpriority(os.PRIO_PROCESS, 0)


def run_worker(settings: Settings) -> None:
    """Run a worker until SIGTERM or SIGINT (``hordewatch worker``), then end the process at once.

    Everything it did is committed by then (final checkpoints, leases released): the
    interpreter's teardown (the engine's compiled code, abandoned learner threads) is skipped,
    so that the process is gone soon after its leases are.
    """
    # Before any thread starts: on Linux a niceness is per thread, and threads inherit it.
    # 'auto' here is a worker of its own, which cannot know what shares its host: it keeps its niceness
    # (serve's local workers are given a number: app.fleet.supervisor.local_worker_niceness).
    lower_priority(0 if settings.worker_niceness == "auto" else settings.worker_niceness)
    # ``kill -USR1 <pid>`` writes every thread's stack to stderr, even with the interpreter stuck
    # (a C-level handler): what a worker that does not stop was doing (the supervisor asks for it).
    faulthandler.register(DUMP_STACKS_SIGNAL, all_threads=True)
    warm_up_engine()  # before the freeze, so that the compiled engine is frozen too (again in run: 3 ms)
    freeze_startup_objects()
    worker = FleetWorker(settings)
    # The handler takes no lock (see FleetWorker.__init__); the wakeup fd ends the loop's select
    # even when the kernel gives the signal to another thread than the one that runs the handler.
    signal.set_wakeup_fd(worker._wake_write, warn_on_full_buffer=False)
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: worker.request_stop())
    try:
        worker.run()
    except BaseException:
        log.exception("worker %s failed", worker.worker_id)
        logging.shutdown()
        os._exit(1)
    logging.shutdown()
    os._exit(0)
