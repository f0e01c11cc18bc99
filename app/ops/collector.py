"""The garbage collector's full collections, kept off what a process holds for its lifetime.

A full (generation 2) collection of CPython's cyclic collector walks every tracked object while it
holds the interpreter. A worker or a server holds about 228,000 tracked objects before its first
device (the modules of SQLAlchemy, FastAPI, numba and the engine: their functions, tuples, dicts),
and a full collection of them took 144 ms of CPU here (2026-12-17, ``python bench/collector.py``).
In a worker those pauses stop every learner, and the derived writer while it holds SQLite's write
lock, which the server's acknowledgements wait for.

:func:`freeze_startup_objects` moves what is alive once a process has started (imports done, the
engine's kernels compiled and loaded) into the collector's permanent generation, which no
collection walks. Those objects live as long as the process, so nothing collectable is hidden;
what the process makes afterwards (learners, sockets, rows) is collected as before.

Measured: ``python bench/collector.py`` (400 devices' monitors, same process): a full collection
136 ms before, 1.6 ms after (0.012x). In a live worker (bench/fleet.py, one worker, 400 devices,
SQLite; ``gc.callbacks`` timing each full collection's CPU) 123-188 ms before, 60-139 ms after: a
live worker keeps about 78,000 objects of its own (a thread, its locks and events per device, the
statements of its sessions), which are walked still.
"""

from __future__ import annotations

import gc


def freeze_startup_objects() -> int:
    """Collect what is garbage now, then freeze every object still tracked; returns how many
    objects the permanent generation holds.

    Call it once start-up is over and before the work starts: objects frozen are never walked
    again, and a cycle among them that later became garbage would never be freed (start-up's
    objects do not become garbage: modules, classes, compiled functions, settings).
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
