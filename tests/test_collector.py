"""app.ops.collector: start-up's objects leave the collector's full walks; what comes after is
collected as before. That ``hordewatch worker`` and ``hordewatch serve`` freeze at start:
tests/test_fleet_workers.py and tests/test_cli_serve.py."""

from __future__ import annotations

import gc
import weakref

import pytest

from app.ops.collector import freeze_startup_objects


@pytest.fixture
def unfrozen_after():
    yield
    gc.unfreeze()  # the test process goes on: give the objects back to the collector


class Node:
    def __init__(self):
        self.other = None


def test_freeze_takes_what_is_alive_and_leaves_later_cycles_collectable(unfrozen_after):
    alive_before = Node()
    frozen = freeze_startup_objects()
    assert frozen == gc.get_freeze_count() > 0
    assert alive_before not in gc.get_objects()  # frozen: no collection walks it

    first, second = Node(), Node()  # a cycle made after the freeze, then dropped
    first.other, second.other = second, first
    collected = []
    weakref.finalize(first, collected.append, "first")
    assert first in gc.get_objects()
    del first, second
    gc.collect()
    assert collected == ["first"]


def test_a_full_collection_walks_only_what_came_after_the_freeze(unfrozen_after):
    gc.collect()
    tracked_before = len(gc.get_objects())
    freeze_startup_objects()
    later = [Node() for _ in range(100)]
    assert len(gc.get_objects()) < tracked_before / 2  # the start-up heap is out of every walk
    assert all(node in gc.get_objects() for node in later[:3])
