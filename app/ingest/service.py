"""Ingestion: the group-committing readings-log writer and each device's accept/dedup rules.

Ingest accepts, validates, stores and acknowledges; the learners (:mod:`app.learning`) read
what it stored, told by ``ReadingLogWriter.on_committed``.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from sqlalchemy import Engine, TextClause, bindparam, func, insert, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.database import discard_connection, in_range, one_page, utc_now, write_gate
from app.devices.models import Device
from app.ingest.models import VALUES_DTYPE, Reading, values_or_null
from app.ingest.protocol import ErrorCode, FrameError, Frames
from app.ingest.schemas import ReadingsPage
from app.ops.batches import BatchThread
from app.ops.limits import TokenBucket
from app.ops.metrics import IngestMetrics
from app.ops.stages import TOTALS as STAGES
from app.ops.stages import PER_MESSAGE_CPU_EVERY, clock

log = logging.getLogger("hordewatch.ingest")

SERVICE_RESTART = 1012
SHUTDOWN_REASON = "server shutting down; reconnect and resend what was not acknowledged"


class LogWriterStopped(RuntimeError):
    """An append came after the readings log writer stopped: nothing was stored."""


def _rows_of(pending: "_PendingAppend") -> int:
    return len(pending.rows)


@dataclass
class _PendingAppend:
    device_id: int
    rows: list[dict]
    loop: asyncio.AbstractEventLoop
    done: asyncio.Future


def _resolve(settled: list[tuple[_PendingAppend, BaseException | None]]) -> None:
    """Settle a group commit's appends on their event loops: one wake-up of each loop for the
    whole group, not one per append (each is a write to the loop's self-pipe and a turn of it)."""
    def settle(group) -> None:
        for pending, error in group:
            if pending.done.done():  # the connection went away meanwhile
                continue
            if error is None:
                pending.done.set_result(None)
            else:
                pending.done.set_exception(error)

    by_loop: dict[int, list] = {}
    for pending, error in settled:
        by_loop.setdefault(id(pending.loop), []).append((pending, error))
    for group in by_loop.values():
        group[0][0].loop.call_soon_threadsafe(settle, group)


_READINGS_INSERT = insert(Reading.__table__)


class ReadingLogWriter(BatchThread):
    """One thread that appends readings to the log in group commits.

    Every append waiting when a commit starts goes into that one transaction, so many
    devices share one fsync; each append's future resolves only after the commit. An append
    after :meth:`stop` is refused (:class:`LogWriterStopped`), never left waiting.
    """

    def __init__(self, session_factory: sessionmaker[Session], max_batch_rows: int,
                 on_committed: Callable[[set[int]], None], gather_seconds: float = 0.0):
        super().__init__("readings-log-writer", gather_seconds, max_batch_rows)
        self.session_factory = session_factory
        self._last_batch_started: float | None = None
        self.appends_per_second = 0.0  # over the last batch: its appends / the time since the one before
        self.commits = 0
        self.appends = 0
        self.on_committed = on_committed
        self._connection = None  # the writer thread's own, opened at its first commit

    def stop(self) -> None:
        super().stop()
        if self._connection is not None:
            self._connection.close()
            self._connection = None

    async def append(self, device_id: int, rows: list[dict]) -> None:
        loop = asyncio.get_running_loop()
        pending = _PendingAppend(device_id, rows, loop, loop.create_future())
        if not self._queue_item(pending):
            raise LogWriterStopped("the readings log writer has stopped (the server is shutting down)")
        await pending.done

    def _gather_seconds(self) -> float:
        # A commit's CPU is mostly per commit, not per row (SQLite, this machine: 165 us for one
        # row, 20 us a row at ten). Wait for more only while appends arrive faster than one per
        # gather time: a lone device's append is committed at once. Not "while the last commit
        # held more than one": many devices' messages arrive one at a time, 5 ms apart at 50
        # devices, so each commit found one waiting and every reading was committed alone
        # (bench/log_gather.py: 1.01 messages per commit under that rule, 1.47 under this one).
        return self.gather_seconds if self.appends_per_second * self.gather_seconds >= 1.0 else 0.0

    _size = staticmethod(_rows_of)

    def _do(self, batch: list[_PendingAppend]) -> None:
        started = time.monotonic()
        if self._last_batch_started is not None:
            self.appends_per_second = len(batch) / max(started - self._last_batch_started, 1e-6)
        self._last_batch_started = started
        self.commits += 1
        self.appends += len(batch)
        self._commit(batch)

    def _commit(self, batch: list[_PendingAppend]) -> None:
        try:
            self._insert([row for pending in batch for row in pending.rows])
            errors = {id(pending): None for pending in batch}
        except Exception as error:
            if len(batch) == 1:
                errors = {id(batch[0]): error}
            else:
                # One bad append must not fail the others: retry each on its own.
                errors = {}
                for pending in batch:
                    try:
                        self._insert(pending.rows)
                        errors[id(pending)] = None
                    except Exception as single_error:
                        errors[id(pending)] = single_error
        committed = {pending.device_id for pending in batch if errors[id(pending)] is None}
        if committed:
            self.on_committed(committed)
        for pending in batch:
            if errors[id(pending)] is not None:
                log.warning("readings of device %s not stored: %s", pending.device_id, errors[id(pending)])
        _resolve([(pending, errors[id(pending)]) for pending in batch])

    def _insert(self, rows: list[dict]) -> None:
        started = clock()
        # Core's executemany on the table over a connection this thread keeps, not an ORM session
        # per commit: the session, the pool checkout and the ORM's bulk path cost about 40 % of a
        # small group commit's CPU (measured: 104 against 64 us per row at 4 rows per commit).
        if self._connection is None:
            self._connection = self.session_factory.kw["bind"].connect()
            self._gate = write_gate(self._connection.engine)
        try:
            with self._gate, self._connection.begin():
                self._connection.execute(_READINGS_INSERT, rows)
        except IntegrityError:
            raise  # rolled back; the connection is fine
        except Exception:
            self._discard_connection()
            raise
        STAGES.since("store", started, len(rows))

    def _discard_connection(self) -> None:
        connection, self._connection = self._connection, None
        discard_connection(connection)


class _StoredElsewhere(Exception):
    """The log refused a seq as already stored (its primary key): another writer stored it."""


@dataclass
class DeviceIngest:
    """What the ingest side knows of one device: its sensors and the top of its log."""

    device_id: int
    sensor_names: list[str]
    last_stored_seq: int | None
    # The t of the last stored reading: a new reading's t may not be below it.
    last_stored_t: float | None = None
    # A new reading's seq may be at most this far above the last stored seq (None: no bound).
    max_seq_gap: int | None = None
    # Serialises accept-check-store for one device across its connections, so that two
    # sockets of one device can never both store the same seq.
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    connections: set = field(default_factory=set)
    deleted: bool = False
    # Limits: readings per second (shared by all sockets of the device), and readings
    # parsed and waiting to be stored (bounded: a socket over it is not read until room).
    bucket: TokenBucket | None = None
    max_queued_readings: int = 10_000
    queued_readings: int = 0
    room: asyncio.Condition = field(default_factory=asyncio.Condition)
    waiting_for_room: int = 0  # tasks in reserve's slow path (release notifies only then)


@dataclass
class Accepted:
    last_seq: int
    new_frames: int


class IngestHub:
    """The ingest state of every device that has connected since the server started."""

    def __init__(self, session_factory: sessionmaker[Session], writer: ReadingLogWriter):
        self.session_factory = session_factory
        self.writer = writer
        self._devices: dict[int, DeviceIngest] = {}
        self._loading = asyncio.Lock()
        self.metrics = IngestMetrics()
        # Graceful shutdown: once draining, sockets finish the message they are storing,
        # acknowledge it and close; ``busy`` holds the sockets in the middle of a message.
        self.draining = False
        self.busy: set = set()
        self.closing: set = set()

    async def device(self, device_id: int, sensor_names: list[str], settings=None) -> DeviceIngest:
        """The device's ingest state, its top of the log read from the database: at a new
        device's first connection here, and again at each later one (another server on the same
        database may have stored readings of the device since: a device reconnects anywhere)."""
        async with self._loading:
            state = self._devices.get(device_id)
            loaded = state is None
            if state is None:
                last, last_t = await asyncio.to_thread(self._top_of_log, device_id)
                state = DeviceIngest(device_id, sensor_names, last, last_t)
                if settings is not None:
                    state.max_seq_gap = settings.max_seq_gap
                    state.bucket = TokenBucket(settings.rate_limit_readings_per_second,
                                               settings.rate_limit_burst_readings)
                    state.max_queued_readings = settings.max_queued_readings_per_device
                self._devices[device_id] = state
        if not loaded:
            # Under the device's lock: not while one of its messages is being stored here.
            async with state.lock:
                try:
                    state.last_stored_seq, state.last_stored_t = await asyncio.to_thread(self._top_of_log,
                                                                                         device_id)
                except Exception as error:  # the store refuses a seq stored elsewhere anyway (see store)
                    log.warning("device %s: the top of its log could not be read again: %s", device_id, error)
        return state

    def check_rate(self, state: DeviceIngest, frames: Frames) -> None:
        """Refuse (error frame ``rate_limited``, nothing stored) a message over the device's rate."""
        if state.bucket is None:
            return
        n = len(frames.seqs)
        wait = state.bucket.take(n)
        if wait == 0.0:
            return
        limit = (f"the rate limit of {state.bucket.rate:g} readings/s with bursts of up to "
                 f"{state.bucket.burst:g} readings")
        if wait == float("inf"):
            detail = f"a message of {n} readings can never fit {limit}: send fewer readings per message"
        else:
            detail = f"device {state.device_id} is over {limit}; nothing was stored, send again in {wait:.3f} s"
        raise FrameError(ErrorCode.RATE_LIMITED, detail, int(frames.seqs[-1]))

    async def reserve(self, state: DeviceIngest, n_readings: int, on_wait=None) -> None:
        """Wait until ``n_readings`` more fit in the device's queue of readings waiting to be
        stored; the caller does not read its socket meanwhile (back-pressure to the sender).
        A message larger than the whole queue waits for it to be empty, then goes alone."""
        def full() -> bool:
            return bool(state.queued_readings) and state.queued_readings + n_readings > state.max_queued_readings

        if not full():  # the usual case: no await between the test and the count (one task runs at a time)
            state.queued_readings += n_readings
            return
        if on_wait is not None:  # outside the condition: a slow send must not block release()
            await on_wait(state.queued_readings, state.max_queued_readings)
        state.waiting_for_room += 1
        try:
            async with state.room:
                if full():
                    await state.room.wait_for(
                        lambda: not state.queued_readings
                        or state.queued_readings + n_readings <= state.max_queued_readings)
                state.queued_readings += n_readings
        finally:
            state.waiting_for_room -= 1

    async def release(self, state: DeviceIngest, n_readings: int) -> None:
        state.queued_readings -= n_readings
        if state.waiting_for_room:  # a waiter tests its condition under the lock before it sleeps
            async with state.room:
                state.room.notify_all()

    def open_sockets(self) -> list:
        return [websocket for state in list(self._devices.values()) for websocket in list(state.connections)]

    async def drain(self, timeout: float) -> int:
        """Stop ingesting: each socket finishes (and acknowledges) the message it is storing,
        idle ones are closed now (1012 with a reason). Returns the sockets still open at the
        deadline (0 when all finished)."""
        self.draining = True
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            sockets = self.open_sockets()
            for websocket in sockets:
                if websocket not in self.busy:
                    await self.close_for_shutdown(websocket)
            sockets = [websocket for websocket in self.open_sockets() if websocket not in self.closing]
            if not sockets or loop.time() >= deadline:
                return len(sockets)
            await asyncio.sleep(0.005)

    async def close_for_shutdown(self, websocket) -> None:
        if websocket in self.closing:
            return
        self.closing.add(websocket)
        try:
            await websocket.close(code=SERVICE_RESTART, reason=SHUTDOWN_REASON)
        except Exception:  # already closed by the peer
            pass

    def peek(self, device_id: int) -> DeviceIngest | None:
        return self._devices.get(device_id)

    def last_stored_seq(self, session: Session, device_id: int) -> int | None:
        """The top of the device's log: what this hub stored last while the device has a socket
        open here, else the database's (another server may be the one it streams to now)."""
        state = self._devices.get(device_id)
        if state is not None and state.connections:
            return state.last_stored_seq
        return _top_of_log(session, device_id)

    def _last_stored_seq(self, device_id: int) -> int | None:
        with self.session_factory() as session:
            return _top_of_log(session, device_id)

    def _top_of_log(self, device_id: int) -> tuple[int | None, float | None]:
        """(seq, t) of the device's last stored reading, (None, None) if none."""
        with self.session_factory() as session:
            row = session.execute(select(Reading.seq, Reading.t).where(Reading.device_id == device_id)
                                  .order_by(Reading.seq.desc()).limit(1)).first()
        if row is None:
            return None, None
        seq, t = row  # (not row.t: Row.t is the row as a tuple)
        return int(seq), float(t)

    async def forget(self, device_id: int, reason: str) -> None:
        """The device was deleted: close its sockets."""
        state = self._devices.pop(device_id, None)
        if state is None:
            return
        state.deleted = True
        for websocket in list(state.connections):
            try:
                await websocket.close(code=1008, reason=reason)
            except Exception:  # already closing
                pass

    async def store(self, state: DeviceIngest, frames: Frames) -> Accepted:
        """Append the frames not yet in the log; acknowledge the resent ones again.

        Frames at or below the log's top must be exact resends of stored readings (a device
        resending what it did not see acknowledged); they are not stored or learned again.

        The database decides what is stored: the readings' primary key (device, seq) refuses a
        seq stored meanwhile by another server (the device's other socket, or one this server's
        top of the log does not know of yet). Such a refusal reloads the top of the log and
        sorts the message again, once: its stored frames are then answered as resends.
        """
        try:
            return await self._store(state, frames)
        except _StoredElsewhere:
            async with state.lock:
                await self._reload_last_stored_seq(state)
            try:
                return await self._store(state, frames)
            except _StoredElsewhere:
                raise FrameError(ErrorCode.STORAGE_UNAVAILABLE,
                                 "the readings could not be stored; nothing was acknowledged, send them again",
                                 int(frames.seqs[-1])) from None

    async def _store(self, state: DeviceIngest, frames: Frames) -> Accepted:
        async with state.lock:
            if state.deleted:
                raise FrameError(ErrorCode.STORAGE_UNAVAILABLE, "this device was deleted")
            started = clock(PER_MESSAGE_CPU_EVERY)
            last = -1 if state.last_stored_seq is None else state.last_stored_seq
            n_resent = int(np.searchsorted(frames.seqs, last, side="right"))
            if n_resent:
                try:
                    await asyncio.to_thread(self._check_resent, state, frames, n_resent)
                except FrameError:
                    raise
                except Exception:
                    raise FrameError(ErrorCode.STORAGE_UNAVAILABLE,
                                     "the readings log could not be read; nothing was acknowledged, send again",
                                     int(frames.seqs[-1])) from None
            new = slice(n_resent, len(frames.seqs))
            if new.start < new.stop:
                self._check_new(state, frames, new.start)
                checked = STAGES.since("validate", started, len(frames.seqs))
                received_at = utc_now()
                rows = [
                    {"device_id": state.device_id, "seq": int(seq), "t": float(t),
                     "values": values.astype(VALUES_DTYPE).tobytes(), "received_at": received_at}
                    for seq, t, values in zip(frames.seqs[new], frames.times[new], frames.values[new])
                ]
                STAGES.since("store", checked)
                try:
                    await self.writer.append(state.device_id, rows)
                except IntegrityError:
                    raise _StoredElsewhere() from None
                except Exception:
                    await self._reload_last_stored_seq(state)
                    raise FrameError(ErrorCode.STORAGE_UNAVAILABLE,
                                     "the readings could not be stored; nothing was acknowledged, send them again",
                                     int(frames.seqs[-1])) from None
                state.last_stored_seq = int(frames.seqs[-1])
                state.last_stored_t = float(frames.times[-1])
            return Accepted(int(frames.seqs[-1]), new.stop - new.start)

    @staticmethod
    def _check_new(state: DeviceIngest, frames: Frames, first: int) -> None:
        """The first new frame continues the log: its seq at most ``max_seq_gap`` above the last
        stored seq (one jump to 2**63 - 1 would block the device for good), its t not below the
        last stored t (parse_message checked the frames after it against it)."""
        seq, t = int(frames.seqs[first]), float(frames.times[first])
        last = -1 if state.last_stored_seq is None else state.last_stored_seq
        if state.max_seq_gap is not None and seq - last > state.max_seq_gap:
            after = ("the last stored seq " + str(last)) if state.last_stored_seq is not None else \
                "-1 (nothing is stored yet: the first seq is counted from -1)"
            raise FrameError(ErrorCode.SEQ_GAP_TOO_LARGE,
                             f"frame {first} has seq {seq}, {seq - last} above {after}; the largest gap "
                             f"accepted is max_seq_gap = {state.max_seq_gap}", seq)
        if state.last_stored_t is not None and t < state.last_stored_t:
            raise FrameError(ErrorCode.T_DECREASING,
                             f"frame {first} (seq {seq}) has t {t!r}, below the last stored t {state.last_stored_t!r} "
                             f"(seq {state.last_stored_seq}); t (device time) must not decrease", seq)

    async def _reload_last_stored_seq(self, state: DeviceIngest) -> None:
        # A failed commit may still have landed (the connection died after COMMIT): read the
        # top of the log again, so that the resend is recognised as one.
        try:
            state.last_stored_seq, state.last_stored_t = await asyncio.to_thread(self._top_of_log, state.device_id)
        except Exception:
            pass

    def _check_resent(self, state: DeviceIngest, frames: Frames, n_resent: int) -> None:
        seqs = [int(seq) for seq in frames.seqs[:n_resent]]
        with self.session_factory() as session:
            stored = {
                seq: (t, values) for seq, t, values in session.execute(
                    select(Reading.seq, Reading.t, Reading.values)
                    .where(Reading.device_id == state.device_id, Reading.seq.in_(seqs)))
            }
        for index, seq in enumerate(seqs):
            if seq not in stored:
                raise FrameError(ErrorCode.SEQ_NOT_INCREASING,
                                 f"frame {index} has seq {seq}, not above the last stored seq "
                                 f"{state.last_stored_seq} and not a stored reading", seq)
            t, values = stored[seq]
            if t != frames.times[index] or values != frames.values[index].astype(VALUES_DTYPE).tobytes():
                raise FrameError(ErrorCode.SEQ_CONFLICT,
                                 f"seq {seq} is already stored with other t or values", seq)


# Built once, with bound parameters, and run on a plain connection: building the select per
# call and the ORM session around it were most of a learner's log read (on SQLite, 312 against
# 91 us of CPU per query of 64 rows; on Postgres 1,258 against 757).
_LOG_AFTER = (select(Reading.seq, Reading.t, Reading.values)
              .where(Reading.device_id == bindparam("device_id"), Reading.seq > bindparam("after"))
              .order_by(Reading.seq).limit(bindparam("limit")))


def log_after(engine: Engine, device_id: int, after: int, limit: int) -> list:
    """The next ``limit`` readings of a device's log after seq ``after``: rows of (seq, t, values),
    in seq order, read in a transaction of their own (none is left open on a kept snapshot)."""
    with engine.connect() as connection:
        return connection.execute(_LOG_AFTER, {"device_id": device_id, "after": after, "limit": limit}).all()


#: The most devices :func:`logs_after` reads in one statement (SQLite allows 500 terms in a compound select).
LOGS_AFTER_MOST = 200


@functools.lru_cache(maxsize=LOGS_AFTER_MOST)
def _logs_after_statement(n: int) -> TextClause:
    """:data:`_LOG_AFTER` ``n`` times in one statement: branch ``i`` (a column of its rows) binds
    ``d{i}``, ``a{i}`` and ``l{i}``. Each branch is the one-device query, index range and limit
    alike, so each gives exactly what :func:`log_after` gives. Text, not a select of ``n``
    subqueries: SQLAlchemy walks a select to find its cached compilation at every execution,
    which for a union of 50 cost more than the 50 queries it replaced."""
    branch = ('SELECT * FROM (SELECT {i} AS branch, seq, t, "values" FROM readings WHERE device_id = :d{i} '
              'AND seq > :a{i} ORDER BY seq LIMIT :l{i}) AS q{i}')
    return text(" UNION ALL ".join(branch.format(i=i) for i in range(n)))


def logs_after(engine: Engine, wanted: list[tuple[int, int, int]]) -> list[list]:
    """:func:`log_after` for many ``(device_id, after, limit)`` at once, in one statement per
    :data:`LOGS_AFTER_MOST`: for each, its rows of (seq, t, values) in seq order, the same rows
    as ``log_after`` would give (a group read costs one round trip and one statement's overhead
    instead of one per device: :mod:`app.learning.reader`)."""
    chunks: list[list] = [[] for _ in wanted]
    with engine.connect() as connection:
        for first in range(0, len(wanted), LOGS_AFTER_MOST):
            part = wanted[first:first + LOGS_AFTER_MOST]
            parameters = {}
            for i, (device_id, after, limit) in enumerate(part):
                parameters[f"d{i}"], parameters[f"a{i}"], parameters[f"l{i}"] = device_id, after, limit
            for branch, seq, t, values in connection.execute(_logs_after_statement(len(part)), parameters):
                chunks[first + branch].append((seq, t, values))
    for chunk in chunks:
        # A compound select's rows come branch by branch and each in seq order in practice; SQL
        # promises no order without an outer ORDER BY, so make sure (a no-op sort when they do).
        chunk.sort(key=_seq_of)
    return chunks


def _seq_of(row: tuple) -> int:
    return row[0]


def _top_of_log(session: Session, device_id: int) -> int | None:
    return session.scalar(select(func.max(Reading.seq)).where(Reading.device_id == device_id))


# ------------------------------------------------------------------------ REST services
def readings_page(session: Session, device: Device, start: float | None, end: float | None,
                  after_seq: int | None, limit: int) -> ReadingsPage:
    query = select(Reading.seq, Reading.t, Reading.values).where(Reading.device_id == device.id)
    query = in_range(query, Reading.t, Reading.seq, start, end, after_seq)
    rows, more = one_page(session.execute(query.order_by(Reading.seq).limit(limit + 1)).all(), limit)
    return ReadingsPage(
        device_id=device.id, sensors=[sensor["name"] for sensor in device.sensors],
        seq=[row.seq for row in rows], t=[row._mapping["t"] for row in rows],
        values=[values_or_null(np.frombuffer(row.values, dtype=VALUES_DTYPE)) for row in rows],
        next_after_seq=rows[-1].seq if more else None,
    )
