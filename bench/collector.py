"""A full garbage collection in a started worker's heap, before and after
``app.ops.collector.freeze_startup_objects`` (the baseline: the same heap, the same process).

The process imports what ``hordewatch worker`` and ``hordewatch serve`` import, loads the compiled
engine (``warm_up_engine``) and builds ``--devices`` learners' monitors (``monitor_for``, the
default settings and engine) that learn ``--readings`` readings each, as a worker holding that
many devices would. Then a full collection (``gc.collect(2)``) is timed, CPU of this thread,
best of ``--repeats``; the start-up objects are frozen and it is timed again.

    python bench/collector.py                     # 400 devices
    python bench/collector.py --devices 50

Prints the tracked objects and the milliseconds per full collection each way, and the ratio.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if not __package__:  # run as a script
    sys.path[:1] = [str(REPO)]

import app.cli  # noqa: E402,F401  (what both processes import)
import app.fleet.worker  # noqa: E402,F401
import app.main  # noqa: E402,F401
from app.config import Settings  # noqa: E402
from app.learning.pool import warm_up_engine  # noqa: E402
from app.monitoring.detection import monitor_for  # noqa: E402
from app.ops.collector import freeze_startup_objects  # noqa: E402
from bench.machine import speed_line  # noqa: E402
from engine.mpl import MPL_SENSORS, MPLSession  # noqa: E402


def full_collection_ms(repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        started = time.thread_time()
        gc.collect(2)
        best = min(best, time.thread_time() - started)
    return best * 1e3


def devices(n: int, readings: int, sensors, stream, settings) -> list:
    """``n`` monitors that learned ``readings`` readings each (a worker's devices)."""
    monitors = [monitor_for(sensors, settings) for _ in range(n)]
    for k in range(readings):
        for monitor in monitors:
            monitor.learn(float(stream.times[k]), stream.values[k])
    return monitors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", type=int, default=400)
    parser.add_argument("--readings", type=int, default=20, help="readings each monitor learns")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(speed_line(), flush=True)
    warm_up_engine()
    sensors = [{"name": spec.name, "low": spec.low, "high": spec.high} for spec in MPL_SENSORS]
    stream = MPLSession(duration_s=60.0, seed=11).generate()
    settings = Settings()
    gc.collect()
    startup_objects, startup = len(gc.get_objects()), full_collection_ms(args.repeats)
    monitors = devices(args.devices, args.readings, sensors, stream, settings)
    before_objects, before = len(gc.get_objects()), full_collection_ms(args.repeats)
    del monitors
    gc.collect()
    # As the processes do: freeze once start-up is over, before the devices come.
    frozen = freeze_startup_objects()
    kept = devices(args.devices, args.readings, sensors, stream, settings)
    after_objects, after = len(gc.get_objects()), full_collection_ms(args.repeats)
    print(f"start-up: {startup_objects:,} tracked objects; a full collection {startup:.1f} ms of CPU")
    print(f"+ {args.devices} devices' monitors: {before_objects:,} tracked; a full collection {before:.1f} ms")
    print(f"start-up frozen ({frozen:,} objects), then the same devices: {after_objects:,} tracked; "
          f"a full collection {after:.1f} ms ({after / before:.3f}x)")
    del kept
    print(speed_line(), f"load average {os.getloadavg()[0]:.1f}", flush=True)


if __name__ == "__main__":
    main()
