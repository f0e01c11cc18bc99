"""A group commit on SQLite while another thread of the process computes: rows in multi-VALUES
INSERT statements (what ``app.database.make_engine`` sets up) against the DBAPI's executemany (the
baseline, run here in the same process on the same file, interleaved).

The derived writer of a worker commits its learners' predictions while a learner computes; the
server's log writer commits readings while the event loop parses. sqlite3 gives the interpreter up
and takes it back around every row of an executemany; each take waits its turn behind the thread
that computes, all while the transaction holds the database's write lock, which the other
processes' writers (the acknowledgements) wait for.

    python bench/group_commit.py                    # 100-row commits of prediction rows
    python bench/group_commit.py --rows 20 --commits 200

Prints the wall milliseconds of a commit (median, p90, max over ``--commits``) alone and beside a
thread learning ``--devices`` monitors round-robin (``HordeMonitor.learn``, the default engine),
each way, and the ratios (multi-VALUES / executemany); and the committing thread's CPU per row alone.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if not __package__:  # run as a script
    sys.path[:1] = [str(REPO)]

import numpy as np  # noqa: E402
from sqlalchemy import insert  # noqa: E402

from app.config import Settings  # noqa: E402
from app.database import make_engine, make_session_factory  # noqa: E402
from app.devices.models import Device  # noqa: E402
from app.migrations import upgrade  # noqa: E402
from app.monitoring.detection import monitor_for  # noqa: E402
from app.monitoring.models import Prediction  # noqa: E402
from bench.machine import speed_line  # noqa: E402
from engine.mpl import MPL_SENSORS, MPLSession  # noqa: E402

INSERT = insert(Prediction.__table__)


class Committer:
    """Commits of ``rows`` new prediction rows of one device through ``engine``."""

    def __init__(self, engine, device_id: int, first_seq: int, rows: int):
        self.engine, self.device_id, self.seq, self.rows = engine, device_id, first_seq, rows
        self.values = np.zeros(len(MPL_SENSORS)).tobytes()
        self.cpu_seconds = 0.0  # this thread's CPU in the commits, rows built before

    def commit_ms(self) -> float:
        rows = [{"device_id": self.device_id, "seq": self.seq + i, "t": 0.25 * (self.seq + i), "values": self.values}
                for i in range(self.rows)]
        self.seq += self.rows
        started, cpu = time.perf_counter(), time.thread_time()
        with self.engine.begin() as connection:
            connection.execute(INSERT, rows)
        self.cpu_seconds += time.thread_time() - cpu
        return (time.perf_counter() - started) * 1e3


def summary(times: list[float]) -> tuple[float, float, float]:
    times = sorted(times)
    return times[len(times) // 2], times[int(len(times) * 0.9)], times[-1]


def measure(committers: dict[str, Committer], commits: int) -> dict[str, list[float]]:
    """Commits of each way, interleaved: one of each in turn."""
    times = {name: [] for name in committers}
    for _ in range(commits):
        for name, committer in committers.items():
            times[name].append(committer.commit_ms())
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=100, help="rows per commit")
    parser.add_argument("--commits", type=int, default=100, help="commits of each way, each condition")
    parser.add_argument("--devices", type=int, default=50, help="monitors the computing thread learns")
    args = parser.parse_args()
    print(speed_line(), flush=True)
    folder = Path(tempfile.mkdtemp(prefix="hordewatch-group-commit-"))
    try:
        url = f"sqlite:///{folder / 'bench.db'}"
        upgrade(url)
        settings = Settings(database_url=url, data_dir=folder)
        sys.setswitchinterval(settings.gil_switch_interval_s)  # as the server and the workers
        multi = make_engine(settings)
        baseline = make_engine(settings)
        baseline.dialect.use_insertmanyvalues_wo_returning = False  # the DBAPI's executemany
        with make_session_factory(multi)() as session:
            device = Device(name=f"bench-{uuid.uuid4().hex[:8]}", sensor_spec_name="custom", sensors=[],
                            engine_profile={}, ingest_token_sha256=uuid.uuid4().hex)
            session.add(device)
            session.commit()
            device_id = device.id
        span = 10 ** 9  # each way its own seqs
        committers = {"executemany": Committer(baseline, device_id, 0, args.rows),
                      "multi-VALUES": Committer(multi, device_id, span, args.rows)}
        alone = measure(committers, args.commits)
        cpu_per_row = {name: 1e6 * committer.cpu_seconds / (args.commits * args.rows)
                       for name, committer in committers.items()}

        sensors = [{"name": spec.name, "low": spec.low, "high": spec.high} for spec in MPL_SENSORS]
        stream = MPLSession(duration_s=600.0, seed=11).generate()
        monitors = [monitor_for(sensors, settings) for _ in range(args.devices)]
        stop = threading.Event()

        def learn() -> None:
            k = 0
            while not stop.is_set():
                for monitor in monitors:
                    monitor.learn(float(stream.times[k % len(stream.times)]), stream.values[k % len(stream.times)])
                k += 1

        learner = threading.Thread(target=learn, daemon=True)
        learner.start()
        time.sleep(0.5)
        try:
            beside = measure(committers, args.commits)
        finally:
            stop.set()
            learner.join()
        print(f"{args.rows}-row commits of prediction rows, {args.commits} of each way per condition (interleaved); "
              "wall ms median / p90 / max")
        for condition, times in (("alone", alone), (f"beside a thread learning {args.devices} monitors", beside)):
            cells = {name: summary(values) for name, values in times.items()}
            line = "   ".join(f"{name} {m:.2f} / {p:.2f} / {x:.1f}" for name, (m, p, x) in cells.items())
            base, new = cells["executemany"], cells["multi-VALUES"]
            print(f"  {condition}: {line}   ratio median {new[0] / base[0]:.2f}x, p90 {new[1] / base[1]:.2f}x")
        print(f"  CPU per row alone: executemany {cpu_per_row['executemany']:.1f} us, multi-VALUES "
              f"{cpu_per_row['multi-VALUES']:.1f} us ({cpu_per_row['multi-VALUES'] / cpu_per_row['executemany']:.2f}x)")
        multi.dispose()
        baseline.dispose()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(speed_line(), f"load average {os.getloadavg()[0]:.1f}", flush=True)


if __name__ == "__main__":
    main()
