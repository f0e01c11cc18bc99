"""One statement for the log reads of many learners: a process's group read of the readings log.

Each learner used to read its next chunk with a query of its own: a caught-up learner reads
every ``learn_interval_seconds``, so 400 devices were 800 queries a second, each paying one
statement's fixed cost (SQLite: about 90 us of CPU; Postgres: that and a round trip), and each
paid it holding its chunk slot (invariant 7 of :mod:`app.learning.learner`): on Postgres with
one slot, the round trips were most of what kept the other learners waiting.

With a :class:`LogReader` a learner says what it wants (:meth:`LogReader.want`: its device and
the seq it has learned to) before it waits for a slot, and reads (:meth:`LogReader.take`) once
it holds one. A take whose read was not done yet reads, in one statement
(:func:`app.ingest.service.logs_after`), for its learner and for every learner waiting for a slot
meanwhile; those find their rows read when their turn comes. Each learner gets the rows
:func:`app.ingest.service.log_after` gave at the moment of the group read: its next chunk, or a
prefix of it when more readings were committed while it waited (they are in its next chunk).
Learning is one reading at a time, so the chunking changes no model (tests/test_log_reader.py).

Why not a reader thread that gathers reads for a moment and answers them all: its answers woke
every learner of a group at once, all of them to queue for one slot; those wake-ups and the
interpreter's hand-offs between them took the cores from the server's event loop (Postgres, one
worker, 400 devices: p99 acknowledgement 58 to 242 ms against 29 to 46, interleaved with the code
before). Here the learners waiting for a slot are woken one at a time, by the slot.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import threading
from dataclasses import dataclass, field

from sqlalchemy import Engine

from app.ingest.service import LOGS_AFTER_MOST, logs_after
from app.ops.stages import TOTALS as STAGES
from app.ops.stages import clock


@dataclass(eq=False)
class Want:
    """A learner's next read: its device, the seq it has learned to and how many readings."""

    device_id: int
    after: int
    limit: int
    # Set when a group read took this want up (its rows, or what that read raised).
    rows: concurrent.futures.Future | None = field(default=None)


class LogReader:
    """The group reads of one process's learners (see the module's description).

    Parameters
    ----------
    engine
        The database the log is in (each group read on a connection of its own from its pool).
    most
        The most reads in one group read (one statement per :data:`app.ingest.service.LOGS_AFTER_MOST`).
    """

    def __init__(self, engine: Engine, most: int = 4 * LOGS_AFTER_MOST):
        self.engine = engine
        self.most = most
        self._lock = threading.Lock()
        self._waiting: dict[Want, None] = {}  # wants not read yet, oldest first
        self.groups = 0
        self.reads = 0

    def want(self, device_id: int, after: int, limit: int) -> Want:
        """Say what a learner will read (before it waits for its chunk slot)."""
        want = Want(device_id, after, limit)
        with self._lock:
            self._waiting[want] = None
        return want

    def forget(self, want: Want) -> None:
        """A want that will not be taken (its learner failed or stopped before its turn)."""
        with self._lock:
            self._waiting.pop(want, None)

    def take(self, want: Want) -> list:
        """The rows of ``want`` (rows of (seq, t, values) in seq order): read already with another
        learner's group read, or now, with every want still waiting; raises what the read raised."""
        with self._lock:
            if want.rows is None:
                self._waiting.pop(want, None)
                group = [want]
                for other in list(itertools.islice(self._waiting, self.most - 1)):  # not a copy of them all
                    del self._waiting[other]
                    group.append(other)
                for member in group:
                    member.rows = concurrent.futures.Future()
                mine = True
            else:
                mine = False
        if mine:
            self._read(group)
        return want.rows.result()

    def _read(self, group: list[Want]) -> None:
        started = clock()
        try:
            chunks = logs_after(self.engine, [(member.device_id, member.after, member.limit) for member in group])
        except Exception as error:  # each learner handles it as its own read's (a DBAPIError: it restores)
            for member in group:
                member.rows.set_exception(error)
            return
        self.groups += 1
        self.reads += len(group)
        STAGES.since("read_log", started, sum(len(chunk) for chunk in chunks))
        for member, chunk in zip(group, chunks):
            member.rows.set_result(chunk)
