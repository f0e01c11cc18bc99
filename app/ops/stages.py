"""Where a reading's time goes: cumulative seconds per stage of the reading path, per process.

Stages (each a ``time.perf_counter`` sum and the count of readings that went through it):

- ``parse``: a message's decoding and shape checks (``parse_message``: JSON or binary into frames);
- ``validate``: the device's rules (rate limit, the queue bound, dedup against the log's top, resend checks);
- ``store``: the log writer's inserts and commit (its own thread; readings per group commit);
- ``ack``: sending the acknowledgement;
- ``read_log``: a learner reading its next chunk from the log;
- ``learn``: the learner's monitor steps (coding, the Horde, the detectors);
- ``derived``: writing what learning derived (predictions, snapshots, baselines, alerts; the fence
  check and the commit included);
- ``checkpoint``: encoding and writing checkpoints.

``TOTALS`` is this process's; the server exposes it as ``hordewatch_stage_seconds_total{stage}``,
``hordewatch_stage_cpu_seconds_total{stage}`` and ``hordewatch_stage_readings_total{stage}`` (:class:`StageCollector`), and any process (a worker
too) writes it every second to a JSON file in ``$HORDEWATCH_STAGE_STATS_DIR`` when that is set
(:func:`start_dump_from_environment`, for the benchmarks), beside its CPU seconds.
"""

from __future__ import annotations

import itertools
import json
import os
import threading
import time
from pathlib import Path

from prometheus_client.core import CounterMetricFamily

STAGES = ("parse", "validate", "store", "ack", "read_log", "learn", "derived", "checkpoint")
#: Where the benchmarks ask processes to write their stage totals (one file per process).
STATS_DIR_VARIABLE = "HORDEWATCH_STAGE_STATS_DIR"


#: The server's per-message stages read the thread's CPU clock on one message in this many
#: (``clock(every=...)``): ``time.thread_time()`` is a system call (2-4 us of CPU here, against
#: 0.3 for ``perf_counter``), and a message's stages read it eight times, about 35 us of CPU
#: per message on this machine. Stages per chunk or per commit read it every time.
PER_MESSAGE_CPU_EVERY = 8

_cpu_turns = itertools.count()  # next() on it is atomic under the GIL


def clock(every: int = 1) -> tuple[float, float | None, int]:
    """(wall, this thread's CPU or None, ``every``) now: ``time.perf_counter()``, and
    ``time.thread_time()`` on one call in ``every`` (always when 1).

    The CPU clock is read again at each :meth:`StageTotals.since` of the chain that starts
    here (a stage's end is the next one's start), so a chain is measured whole or not at all;
    a measured interval counts ``every`` times (each is one of ``every`` like it): the CPU
    totals are an unbiased estimate, exact with ``every`` = 1. Wall time is always exact.
    """
    wall = time.perf_counter()
    if every == 1 or next(_cpu_turns) % every == 0:
        return wall, time.thread_time(), every
    return wall, None, every


class StageTotals:
    """Per stage: wall seconds (perf_counter: includes waiting for the GIL, a lock or the disk),
    CPU seconds of the thread (thread_time, estimated from a sample where :func:`clock` was
    given ``every`` > 1) and readings. ``since`` costs about a microsecond without the CPU clock
    (a clock read and a lock), 3-5 with it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seconds = dict.fromkeys(STAGES, 0.0)
        self._cpu = dict.fromkeys(STAGES, 0.0)
        self._readings = dict.fromkeys(STAGES, 0)

    def since(self, stage: str, started: tuple[float, float | None, int],
              readings: int = 0) -> tuple[float, float | None, int]:
        """Add the time from ``started`` (a :func:`clock`, or what an earlier ``since`` returned)
        to now to ``stage``; returns now, in the same form (the CPU clock read only if it was
        read at ``started``)."""
        wall = time.perf_counter()
        started_wall, started_cpu, every = started
        cpu = None if started_cpu is None else time.thread_time()
        with self._lock:
            self._seconds[stage] += wall - started_wall
            if cpu is not None:
                self._cpu[stage] += (cpu - started_cpu) * every
            self._readings[stage] += readings
        return wall, cpu, every

    def snapshot(self) -> dict[str, dict[str, float]]:
        with self._lock:
            return {stage: {"seconds": self._seconds[stage], "cpu_seconds": self._cpu[stage],
                            "readings": self._readings[stage]} for stage in STAGES}


TOTALS = StageTotals()


class StageCollector:
    """``TOTALS`` as Prometheus counters, read at scrape time."""

    def __init__(self, totals: StageTotals = TOTALS):
        self.totals = totals

    def describe(self):
        return []

    def collect(self):
        seconds = CounterMetricFamily("hordewatch_stage_seconds", "Seconds spent in each stage of the reading "
                                      "path in this process (perf_counter sums).", labels=["stage"])
        cpu = CounterMetricFamily("hordewatch_stage_cpu_seconds", "CPU seconds of the threads in each stage "
                                  "of the reading path in this process (thread_time sums; the per-message stages parse, validate "
                                  "and ack estimated from one message in PER_MESSAGE_CPU_EVERY).", labels=["stage"])
        readings = CounterMetricFamily("hordewatch_stage_readings", "Readings that went through each stage in "
                                       "this process; rate(seconds) / rate(readings) is the cost per reading.",
                                       labels=["stage"])
        for stage, totals in self.totals.snapshot().items():
            seconds.add_metric([stage], totals["seconds"])
            cpu.add_metric([stage], totals["cpu_seconds"])
            readings.add_metric([stage], float(totals["readings"]))
        yield seconds
        yield cpu
        yield readings


def process_cpu_seconds() -> float:
    times = os.times()
    return times.user + times.system


def dump(path: Path, role: str, totals: StageTotals = TOTALS) -> None:
    body = {"role": role, "pid": os.getpid(), "time": time.time(), "cpu_seconds": process_cpu_seconds(),
            "stages": totals.snapshot()}
    temporary = path.with_suffix(".tmp")
    temporary.write_text(json.dumps(body))
    os.replace(temporary, path)


def start_dump_from_environment(role: str, every_seconds: float = 1.0) -> threading.Thread | None:
    """With ``$HORDEWATCH_STAGE_STATS_DIR`` set, write this process's totals to
    ``<dir>/<role>-<pid>.json`` every ``every_seconds`` (a daemon thread); otherwise nothing."""
    folder = os.environ.get(STATS_DIR_VARIABLE)
    if not folder:
        return None
    path = Path(folder) / f"{role}-{os.getpid()}.json"
    path.parent.mkdir(parents=True, exist_ok=True)

    def run() -> None:
        while True:
            try:
                dump(path, role)
            except OSError:
                pass
            time.sleep(every_seconds)

    thread = threading.Thread(target=run, name="stage-stats", daemon=True)
    thread.start()
    return thread


def read_dumps(folder: Path) -> list[dict]:
    """Every process's latest totals in ``folder`` (for the benchmarks)."""
    found = []
    for path in sorted(Path(folder).glob("*.json")):
        try:
            found.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            continue
    return found
