"""One transaction for the derived writes of many learners: a process's group commit of
predictions, step-size snapshots, baselines and alerts.

Each learner used to commit its chunk's derived rows on its own: two transactions a second per
device at the default cadence, each with its fsync (SQLite: its turn at the one write lock, for
which the log writer queued; 400 devices were 800 commits a second). A :class:`DerivedWriter` thread
takes the writes learners hand it (:meth:`DerivedWriter.submit`, which blocks the learner until
its rows are committed or refused), gathers them for up to ``gather_seconds`` and commits them
together.

Fencing is kept per device: a write is a ``fence`` (the learner's lease check, raising
:class:`app.fleet.service.LeaseLost`), its rows (predictions, snapshots) and a ``body`` (baselines,
alerts). In the shared transaction every fence is checked first, before anything is written
(the leases of all devices in one statement, :func:`app.fleet.service.check_fences`); a refused
fence drops that write alone, and the lease rows the others checked stay locked until the shared
commit (Postgres ``FOR SHARE``, SQLite the write lock), exactly as in a transaction of their own.
Then the accepted writes' rows go in one executemany per table, then their bodies in order. Anything else failing inside the shared transaction rolls it back
whole, and each write is tried again in a transaction of its own, so that one learner's failure
is its own.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import threading
from dataclasses import dataclass, field
from typing import Any, Callable

from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from app.database import discard_connection, write_gate
from app.fleet.service import Fence, LeaseLost, check_fences
from app.monitoring.service import store_derived
from app.ops.batches import BatchThread
from app.ops.stages import TOTALS as STAGES
from app.ops.stages import clock

log = logging.getLogger("hordewatch.learner")


@dataclass
class _Write:
    fence: Callable[[Session], None] | None
    body: Callable[[Session], Any] | None
    readings: int
    predictions: list[dict]
    snapshots: list[dict]
    done: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)


class DerivedWriter(BatchThread):
    """A thread that commits learners' derived writes in shared transactions."""

    def __init__(self, session_factory: sessionmaker[Session], gather_seconds: float, max_batch: int = 1000):
        super().__init__("derived-writer", gather_seconds, max_batch)
        self.session_factory = session_factory
        # Held while a shared transaction is open (and by anyone else in this process who holds the
        # database's write lock and wants the learners quiet meanwhile: quiet()).
        self._quiet = threading.Lock()
        self._connection = None  # the writer thread's own (see _session)
        self.commits = 0
        self.writes = 0

    def submit(self, fence: Callable[[Session], None] | None, body: Callable[[Session], Any] | None,
               readings: int = 0, predictions: list[dict] = (), snapshots: list[dict] = ()) -> Any:
        """Commit ``predictions`` and ``snapshots`` (rows of :func:`app.monitoring.service.store_derived`),
        then ``body``, after ``fence``, with the other learners' writes; returns what ``body``
        returned, or raises what the fence, the body or the commit raised."""
        write = _Write(fence, body, readings, list(predictions), list(snapshots))
        if not self._queue_item(write):  # a learner still running after its pool stopped: a transaction of its own
            value, error = self._alone(write)
            if error is not None:
                raise error
            return value
        return write.done.result()

    def stop(self) -> None:
        super().stop()
        if self._connection is not None:
            self._connection.close()
            self._connection = None

    def wait_quiet(self, timeout: float = 1.0) -> None:
        """Called by a learner before its next chunk: wait while a shared transaction is open.

        The transaction holds the database's write lock (SQLite: the whole database's, which the
        log writer of the server needs for every acknowledgement); each of its statements gives
        the GIL up and must win it back from every learner thread that is computing, so with a
        hundred of them it held the lock for most of each second. Learners that start no chunk
        meanwhile leave the GIL to it (one in the middle of a chunk finishes it).

        The waiters block on a lock, which the writer releases at the end of its transaction: each
        takes it and lets it go at once, so they go on one by one, after the commit, and ask for
        nothing while they wait. A flag polled in 2 ms sleeps (before) woke each waiting learner 500
        times a second to ask for the GIL while the writer held the write lock; an Event woke them all
        at once at every set(). Measured together with the lease poll's quiet and gate and the worker's
        switch interval (see README, stop 22): SQLite, one worker, 400 devices."""
        if self._quiet.acquire(timeout=timeout):
            self._quiet.release()

    @contextlib.contextmanager
    def quiet(self):
        """Hold the learners before their next chunk (:meth:`wait_quiet`) while the caller holds the
        write lock: the worker's lease transaction (:meth:`app.fleet.worker.FleetWorker.step`)."""
        with self._quiet:
            yield

    def _do(self, batch: list[_Write]) -> None:
        started = clock()
        self._quiet.acquire()
        try:
            results = self._together(batch)
        except Exception as error:
            if isinstance(error, DBAPIError):  # the connection may be broken: a new one for what follows
                self._drop_connection()
            if len(batch) == 1:
                results = [(None, error)]
            else:  # someone's body failed, or the commit: each on its own, so that it is its own failure
                log.info("derived writes of %d learners retried one by one: %s: %s", len(batch),
                         type(error).__name__, error)
                results = [self._alone(write) for write in batch]
        finally:
            self._quiet.release()
        self.commits += 1
        self.writes += len(batch)
        STAGES.since("derived", started, sum(write.readings for write in batch))
        for write, (value, error) in zip(batch, results):
            if error is None:
                write.done.set_result(value)
            else:
                write.done.set_exception(error)

    def _session(self) -> Session:
        """A session on this thread's own connection: the pool's are the learners' (a hundred learner
        threads reading the log kept it empty, and the writer, holding the write lock, queued for one)."""
        if self._connection is None or self._connection.invalidated or self._connection.closed:
            self._connection = self.session_factory.kw["bind"].connect()
            self._gate = write_gate(self._connection.engine)
        return Session(bind=self._connection, expire_on_commit=False)

    def _drop_connection(self) -> None:
        connection, self._connection = self._connection, None
        discard_connection(connection)

    def _together(self, batch: list[_Write]) -> list[tuple[Any, BaseException | None]]:
        refused: dict[int, BaseException] = {}
        with self._session() as session, self._gate:
            # The fences first, before anything is written: the leases' (owner, epoch) of every
            # device in one check (one statement on SQLite, two on Postgres), locked until the commit.
            batched, alone = {}, []
            for index, write in enumerate(batch):
                fence = write.fence
                if isinstance(fence, Fence) and fence.device_id not in batched:
                    batched[fence.device_id] = (index, fence)
                elif fence is not None:  # another kind of check, or a second learner of a device
                    alone.append(index)
            checked = check_fences(session, [fence for _, fence in batched.values()])
            for device_id, (index, _) in batched.items():
                if checked[device_id] is not None:
                    refused[index] = checked[device_id]
            for index in alone:
                try:
                    batch[index].fence(session)
                except LeaseLost as error:
                    refused[index] = error
            accepted = [write for index, write in enumerate(batch) if index not in refused]
            # Every accepted learner's rows in one executemany per table, then the rest in order.
            store_derived(session, [row for write in accepted for row in write.predictions],
                          [row for write in accepted for row in write.snapshots])
            values = {index: write.body(session) if write.body is not None else None
                      for index, write in enumerate(batch) if index not in refused}
            session.commit()
        return [(None, refused[index]) if index in refused else (values[index], None) for index in range(len(batch))]

    def _alone(self, write: _Write) -> tuple[Any, BaseException | None]:
        try:
            with self._session() as session:
                if write.fence is not None:
                    write.fence(session)
                store_derived(session, write.predictions, write.snapshots)
                value = write.body(session) if write.body is not None else None
                session.commit()
            return value, None
        except Exception as error:
            if isinstance(error, DBAPIError):
                self._drop_connection()
            return None, error
