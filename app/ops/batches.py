"""Gathering a thread's queued work into batches: the group commits and the group log read.

The server's log writer (:class:`app.ingest.service.ReadingLogWriter`) and a process's derived
writer (:class:`app.learning.derived.DerivedWriter`) each take the first item waiting, then what
else comes for a moment, and do the batch at once: one commit's fixed cost is then shared by
every item in it.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Callable, TypeVar

Item = TypeVar("Item")


def gather(source: queue.SimpleQueue, first: Item, seconds: float, most: int,
           size: Callable[[Item], int] = lambda _item: 1) -> tuple[list[Item], bool]:
    """``first`` and the items ``source`` gives within ``seconds`` of now (0: only those waiting
    already), until their ``size`` adds up to ``most``; and whether the stop mark (``None``)
    was taken meanwhile (it ends the batch; what was gathered before it is still returned)."""
    batch, total = [first], size(first)
    deadline = time.monotonic() + seconds
    while total < most:
        wait = deadline - time.monotonic()
        try:
            item = source.get(timeout=wait) if wait > 0 else source.get_nowait()
        except queue.Empty:
            break
        if item is None:
            return batch, True
        batch.append(item)
        total += size(item)
    return batch, False


class BatchThread:
    """A daemon thread that does what other threads queue for it in batches (:func:`gather`):
    started by :meth:`start` or the first item, stopped after every item queued before :meth:`stop`
    is done.

    Subclasses say what a batch is: :meth:`_do` (each item's caller waits on a future of its own
    there), and may say how long to gather the next one (:meth:`_gather_seconds`) and what an item
    counts for against ``most`` (:meth:`_size`). :meth:`_queue_item` returns False once the thread
    is stopped: the caller then does its item alone on its own thread, or refuses it.
    """

    def __init__(self, name: str, gather_seconds: float, most: int):
        self.gather_seconds = gather_seconds
        self.most = most
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._lock = threading.Lock()
        self._started = False
        self._stopped = False

    def start(self) -> None:
        """Start the thread now rather than at the first item (idempotent; not after :meth:`stop`)."""
        with self._lock:
            self._start_locked()

    def _start_locked(self) -> None:
        if not self._started and not self._stopped:
            self._started = True
            self._thread.start()

    def _queue_item(self, item) -> bool:
        with self._lock:
            if self._stopped:
                return False
            self._start_locked()
            # Under the lock: every item queued is queued before stop()'s None, so the thread does
            # it before it ends (one put after the None would wait for ever).
            self._queue.put(item)
        return True

    def stop(self) -> None:
        with self._lock:
            self._stopped = True
            if not self._started:
                return
        self._queue.put(None)
        self._thread.join()

    def _run(self) -> None:
        stopping = False
        while not stopping:
            first = self._queue.get()
            if first is None:
                break
            batch, stopping = gather(self._queue, first, self._gather_seconds(), self.most, self._size)
            self._do(batch)

    def _gather_seconds(self) -> float:
        """How long the next batch may wait for more items after its first."""
        return self.gather_seconds

    @staticmethod
    def _size(item) -> int:
        """What ``item`` counts for against ``most``."""
        return 1

    def _do(self, batch: list) -> None:  # pragma: no cover - every subclass has its own
        raise NotImplementedError
