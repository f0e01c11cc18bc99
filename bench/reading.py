"""The per-reading cost of learning, as the service's learner pays it, by stage.

One device's :class:`engine.monitoring.HordeMonitor` (built by ``app.monitoring.detection.monitor_for``
with the default settings, as every learner's is) learns the simulated MPL stream one reading
at a time, on one core; then ``--devices`` monitors learn it round-robin (a worker's many
devices: each one's state is cold in the cache when its turn comes). Each stage is then timed
on its own over the same readings, in the same process:

- ``prepare``: the missing-value hold and the normaliser (``HordePipeline._fill_and_normalise``);
- ``encode``: the selective Kanerva coder (compiled scan and proven selection);
- ``update``: the Horde's TIDBD step (compiled), with ``predict`` the prediction after it;
- ``residuals`` and ``checks``: the TD-error residual monitor's and the reading checks' update.

Prints CPU microseconds per reading (this thread's CPU time, best of ``--repeats``), and the ratio
of the whole ``HordeMonitor.learn`` to its compiled kernels alone (``encode`` + ``update``): what
the Python around them costs. Run on a quiet machine:

    python bench/reading.py                  # default engine (4,000 prototypes), 1 and 300 devices
    python bench/reading.py --paper          # the paper's 30,000 prototypes

Last, the same devices on ``--threads`` threads at once (both cores, as a process with that many
learner slots): CPU and wall time per reading against one thread's.
"""

from __future__ import annotations

import os

for variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[variable] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.config import Settings  # noqa: E402
from bench.machine import speed_line  # noqa: E402
from app.monitoring.detection import monitor_for  # noqa: E402
from engine.mpl import MPL_SENSORS, MPLSession  # noqa: E402
from engine.pipeline import LearnedReading  # noqa: E402
from engine.profile import EngineProfile  # noqa: E402

SENSORS = [{"name": spec.name, "low": spec.low, "high": spec.high} for spec in MPL_SENSORS]


def cpu_us_per_reading(run, n_readings: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        started = time.thread_time()
        run()
        best = min(best, time.thread_time() - started)
    return 1e6 * best / n_readings


def whole(monitors, stream, start: int, steps: int) -> float:
    """HordeMonitor.learn over ``steps`` readings per monitor, round-robin; CPU us per reading."""
    started = time.thread_time()
    for k in range(start, start + steps):
        t, values = float(stream.times[k]), stream.values[k]
        for monitor in monitors:
            monitor.learn(t, values)
    return 1e6 * (time.thread_time() - started) / (steps * len(monitors))


def threaded(monitors, stream, start: int, steps: int, n_threads: int) -> tuple[float, float]:
    """The monitors split over ``n_threads`` threads learning at once (numba's kernels release the
    GIL): CPU us per reading (all threads) and wall us per reading."""
    cpu = []

    def learn(group):
        started = time.thread_time()
        for k in range(start, start + steps):
            t, values = float(stream.times[k]), stream.values[k]
            for monitor in group:
                monitor.learn(t, values)
        cpu.append(time.thread_time() - started)

    threads = [threading.Thread(target=learn, args=(monitors[i::n_threads],)) for i in range(n_threads)]
    started = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    n = steps * len(monitors)
    return 1e6 * sum(cpu) / n, 1e6 * (time.perf_counter() - started) / n


def stages(monitor, stream, start: int, steps: int, repeats: int) -> dict[str, float]:
    """Each stage alone over the same readings, on copies of one monitor's parts."""
    pipeline = monitor.pipeline
    rows = range(start, start + steps)
    raw = [stream.values[k] for k in rows]
    observations = [pipeline._fill_and_normalise(values) for values in raw]
    coder = pipeline.coder
    features = [coder.encode(observation) for observation in observations]
    horde = pipeline.horde
    saved = horde.state_dict()
    td_errors = []
    for before, after, cumulants in zip(features, features[1:], observations[1:]):
        td_errors.append(horde.update(before, after, cumulants))
    learned = [LearnedReading(float(stream.times[k]), None, errors, None) for k, errors in zip(rows, td_errors)]

    def prepare():
        for values in raw:
            pipeline._fill_and_normalise(values)

    def encode():
        for observation in observations:
            coder.encode(observation)

    def update():
        restored = type(horde).from_state_dict(saved)
        for before, after, cumulants in zip(features, features[1:], observations[1:]):
            restored.update(before, after, cumulants)
            restored.predict(after)

    def residuals():
        for reading in learned:
            monitor.residuals.learn(reading)

    def checks():
        for k, values in zip(rows, raw):
            monitor.checks.update(float(stream.times[k]), values)

    n = len(raw)
    return {"prepare": cpu_us_per_reading(prepare, n, repeats), "encode": cpu_us_per_reading(encode, n, repeats),
            "update": cpu_us_per_reading(update, n - 1, repeats),
            "residuals": cpu_us_per_reading(residuals, n - 1, repeats),
            "checks": cpu_us_per_reading(checks, n, repeats)}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--paper", action="store_true", help="the paper's engine: 30,000 prototypes")
    parser.add_argument("--devices", type=int, default=300, help="monitors learning round-robin")
    parser.add_argument("--steps", type=int, default=2000, help="readings timed for one device")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2,
                        help="then the devices on this many threads at once (unpinned: both cores)")
    args = parser.parse_args(argv)
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if cores:
        os.sched_setaffinity(0, {min(cores)})
    settings = Settings()
    profile = EngineProfile(prototypes=30_000) if args.paper else settings.engine_profile()
    stream = MPLSession(duration_s=3600.0, seed=11).generate()
    print(f"hordewatch per-reading benchmark: {len(SENSORS)} sensors, {profile.prototypes:,d} prototypes, "
          f"{profile.n_active} active; load average {os.getloadavg()[0]:.1f}")
    warm = 200  # past the first readings (compilation, the first scans)
    one = monitor_for(SENSORS, settings, profile)
    whole([one], stream, 0, warm)
    # best of consecutive stretches (the machine is shared; the least disturbed one counts)
    alone = min(whole([one], stream, warm + k * args.steps, args.steps) for k in range(args.repeats))
    warm += (args.repeats - 1) * args.steps
    parts = stages(one, stream, warm + args.steps, min(args.steps, 1000), args.repeats)
    kernels = parts["encode"] + parts["update"]
    print(f"\n{'one device, CPU us per reading':40s} {'us':>8s}")
    print(f"{'HordeMonitor.learn (everything)':40s} {alone:8.1f}")
    for name, value in parts.items():
        print(f"  {name:38s} {value:8.1f}")
    print(f"{'  rest (glue: pipeline, monitor, snapshots)':40s} {alone - sum(parts.values()):8.1f}")
    print(f"whole / compiled kernels alone (encode + update): {alone / kernels:.2f}x")
    if args.devices > 1:
        monitors = [monitor_for(SENSORS, settings, profile) for _ in range(args.devices)]
        steps = max(4, 4000 // args.devices)
        whole(monitors, stream, 0, 50)
        many = min(whole(monitors, stream, 50 + k * steps, steps) for k in range(args.repeats))
        print(f"\n{args.devices} devices round-robin ({steps} readings each): {many:.1f} us per reading, "
              f"{many / alone:.2f}x one device's")
        if args.threads > 1:
            if cores:
                os.sched_setaffinity(0, cores)
            start = 50 + args.repeats * steps
            cpu, wall = threaded(monitors, stream, start, steps, args.threads)
            print(f"the same devices on {args.threads} threads (as {args.threads} learner slots): {cpu:.1f} us of CPU "
                  f"per reading ({cpu / many:.2f}x one thread's), {wall:.1f} us of wall time per reading "
                  f"({many / wall:.2f}x one thread's readings per second)")
    print(f"load average at the end: {os.getloadavg()[0]:.1f}; {speed_line()}")


if __name__ == "__main__":
    main()
