"""One statement for the log reads of many learners: a process's group read of the readings log.

Each learner used to read its next chunk with a query of its own: a caught-up learner reads
every ``learn_interval_seconds``, so 400 devices were 800 queries a second, each paying one
statement's fixed cost (SQLite: about 90 us of CPU; Postgres: that and a round trip), and the
learner paid it holding its chunk slot (invariant 7 of :mod:`app.learning.learner`): on Postgres
with one slot, the round trips were most of what kept the other learners waiting.

A :class:`LogReader` thread takes the reads learners ask for (:meth:`LogReader.read`, which blocks
the learner until its rows are read), gathers those that come within ``gather_seconds`` and reads
them in one statement (:func:`app.ingest.service.logs_after`): every learner gets exactly the rows
:func:`app.ingest.service.log_after` would have given it (tests/test_log_reader.py), so no model
changes. Learners ask before they take a chunk slot: the read waits for no slot, and no slot
waits for a read.
"""

from __future__ import annotations

import concurrent.futures
import logging
from dataclasses import dataclass, field

from sqlalchemy import Engine

from app.ingest.service import LOGS_AFTER_MOST, logs_after
from app.ops.batches import BatchThread
from app.ops.stages import TOTALS as STAGES
from app.ops.stages import clock

log = logging.getLogger("hordewatch.learner")


@dataclass
class _Read:
    device_id: int
    after: int
    limit: int
    done: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)


class LogReader(BatchThread):
    """A thread that reads learners' next chunks of the log together.

    Parameters
    ----------
    engine
        The database the log is in (each group read on a connection of its own from its pool).
    gather_seconds
        How long after the first read asked for it waits for others (0: only those waiting already).
    max_batch
        The most reads in one group (one statement per :data:`app.ingest.service.LOGS_AFTER_MOST`).
    """

    def __init__(self, engine: Engine, gather_seconds: float, max_batch: int = LOGS_AFTER_MOST):
        super().__init__("log-reader", gather_seconds, max_batch)
        self.engine = engine
        self.groups = 0
        self.reads = 0

    def read(self, device_id: int, after: int, limit: int) -> list:
        """The next ``limit`` readings of a device's log after seq ``after`` (rows of (seq, t, values)
        in seq order: :func:`app.ingest.service.log_after`'s), read with the other learners' reads;
        raises what the read raised."""
        request = _Read(device_id, after, limit)
        if not self._queue_item(request):  # a learner still running after its pool stopped: a read of its own
            return logs_after(self.engine, [(device_id, after, limit)])[0]
        return request.done.result()

    def _do(self, batch: list[_Read]) -> None:
        started = clock()
        try:
            chunks = logs_after(self.engine, [(read.device_id, read.after, read.limit) for read in batch])
        except Exception as error:  # each learner handles it as its own read's (a DBAPIError: it restores)
            log.debug("group read of %d learners failed: %s: %s", len(batch), type(error).__name__, error)
            for read in batch:
                read.done.set_exception(error)
            return
        self.groups += 1
        self.reads += len(batch)
        STAGES.since("read_log", started, sum(len(chunk) for chunk in chunks))
        for read, chunk in zip(batch, chunks):
            read.done.set_result(chunk)
