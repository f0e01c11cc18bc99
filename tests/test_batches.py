"""app.ops.batches.gather: what the log writer, the derived writer and the log reader batch by."""

from __future__ import annotations

import queue
import threading
import time

from app.ops.batches import gather


def test_it_takes_what_is_waiting_up_to_the_most_and_leaves_the_rest():
    source = queue.SimpleQueue()
    for item in range(2, 10):
        source.put(item)
    batch, stopping = gather(source, 1, 0.0, most=4)
    assert (batch, stopping) == ([1, 2, 3, 4], False)
    assert source.get_nowait() == 5


def test_sizes_add_up_to_the_most():
    source = queue.SimpleQueue()
    for rows in (["a"] * 3, ["b"] * 3, ["c"]):
        source.put(rows)
    batch, _ = gather(source, ["z"] * 2, 0.0, most=6, size=len)
    assert batch == [["z"] * 2, ["a"] * 3, ["b"] * 3]  # 2 + 3 < 6, then 8: full


def test_the_stop_mark_ends_the_batch_and_keeps_what_came_before():
    source = queue.SimpleQueue()
    for item in (2, None, 3):
        source.put(item)
    assert gather(source, 1, 1.0, most=100) == ([1, 2], True)
    assert source.get_nowait() == 3


def test_it_waits_for_late_items_only_within_its_seconds():
    source = queue.SimpleQueue()
    threading.Timer(0.05, source.put, args=("late",)).start()
    started = time.monotonic()
    assert gather(source, "first", 2.0, most=2) == (["first", "late"], False)  # full: no more waiting
    assert time.monotonic() - started < 1.5
    threading.Timer(0.3, source.put, args=("too late",)).start()
    assert gather(source, "first", 0.05, most=10) == (["first"], False)
    time.sleep(0.4)
    assert source.get_nowait() == "too late"
