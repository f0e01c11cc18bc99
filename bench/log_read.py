"""The learners' log reads, per reading: one process's reads gathered into one statement
(``app.ingest.service.logs_after``, what ``app.learning.reader.LogReader`` runs) against one
query per learner (``log_after``, what each learner ran before; run here, in the same process,
as the baseline), on SQLite and on Postgres.

    python bench/log_read.py                        # 400 devices, groups of 1, 10, 50 and 200 reads
    python bench/log_read.py --devices 100 --chunk 8 --database postgresql+psycopg://postgres@127.0.0.1:5432/test

A caught-up learner reads every ``learn_interval_seconds`` (0.5 s): at 4 Hz a chunk of two readings,
``--chunk``. Every device's log holds ``--readings``; the reads start at random points of it. Prints
wall and CPU microseconds per reading read (best of ``--repeats`` rounds over every device), the
one-query-per-learner baseline first, then each group size, with the CPU ratio against the baseline.
Both ways return the same rows (checked here, and in tests/test_log_reader.py).
"""

from __future__ import annotations

import argparse
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if not __package__:  # run as a script
    sys.path[:1] = [str(REPO)]

import numpy as np  # noqa: E402
from sqlalchemy import insert  # noqa: E402

from app.config import Settings  # noqa: E402
from app.database import make_engine, make_session_factory  # noqa: E402
from app.devices.models import Device  # noqa: E402
from app.ingest.models import VALUES_DTYPE, Reading  # noqa: E402
from app.ingest.service import log_after, logs_after  # noqa: E402
from app.migrations import upgrade  # noqa: E402
from bench.machine import speed_line  # noqa: E402


def best_us_per_reading(read_all, repeats: int) -> tuple[float, float, list]:
    wall = cpu = float("inf")
    for _ in range(repeats):
        started, started_cpu = time.perf_counter(), time.thread_time()
        chunks = read_all()
        wall = min(wall, time.perf_counter() - started)
        cpu = min(cpu, time.thread_time() - started_cpu)
    n = sum(len(chunk) for chunk in chunks)
    return wall / n * 1e6, cpu / n * 1e6, chunks


def bench(url: str | None, n_devices: int, n_readings: int, n_sensors: int, chunk: int, groups: list[int],
          repeats: int) -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_ingest", REPO / "bench" / "ingest.py")
    ingest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ingest)  # its fresh_database
    folder = Path(tempfile.mkdtemp(prefix="hordewatch-log-read-"))
    database_url, drop = ingest.fresh_database(url, folder)
    try:
        upgrade(database_url)
        engine = make_engine(Settings(database_url=database_url, data_dir=folder / "data"))
        with make_session_factory(engine)() as session:
            devices = [Device(name=f"arm-{i}", sensor_spec_name="custom", sensors=[], engine_profile={},
                              ingest_token_sha256=f"{i:064x}") for i in range(n_devices)]
            session.add_all(devices)
            session.flush()
            values = np.linspace(0.0, 1.0, n_sensors, dtype=VALUES_DTYPE).tobytes()
            session.execute(insert(Reading.__table__), [
                {"device_id": device.id, "seq": seq, "t": 0.25 * seq, "values": values}
                for device in devices for seq in range(n_readings)])
            session.commit()
        rng = random.Random(0)
        wanted = [(device.id, rng.randrange(n_readings - chunk), chunk) for device in devices]
        base_wall, base_cpu, base = best_us_per_reading(lambda: [log_after(engine, *w) for w in wanted], repeats)
        name = engine.dialect.name
        print(f"{name:>10} {'one each':>9} {base_wall:>8.1f} {base_cpu:>8.1f} {1.0:>8.3f}x", flush=True)
        for group in groups:
            wall, cpu, chunks = best_us_per_reading(
                lambda: [c for first in range(0, len(wanted), group) for c in logs_after(engine, wanted[first:first + group])],
                repeats)
            assert [[tuple(row) for row in c] for c in chunks] == [[tuple(row) for row in c] for c in base], \
                "the group read disagrees with the one-device reads"
            print(f"{name:>10} {group:>9} {wall:>8.1f} {cpu:>8.1f} {cpu / base_cpu:>8.3f}x", flush=True)
        engine.dispose()
    finally:
        drop()
        shutil.rmtree(folder, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", type=int, default=400)
    parser.add_argument("--readings", type=int, default=200, help="readings in each device's log")
    parser.add_argument("--sensors", type=int, default=108)
    parser.add_argument("--chunk", type=int, default=2, help="readings each learner reads")
    parser.add_argument("--groups", type=lambda s: [int(x) for x in s.split(",")], default=[1, 10, 50, 200])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--database", action="append",
                        help="a Postgres URL (a fresh database is made in it; repeatable); default SQLite and "
                             "postgresql+psycopg://postgres@127.0.0.1:5432/test")
    args = parser.parse_args()
    print(speed_line())
    print(f"{'database':>10} {'reads per':>9} {'wall us':>8} {'cpu us':>8} {'cpu ratio':>9}")
    print(f"{'':>10} {'statement':>9} {'/reading':>8} {'/reading':>8}")
    for url in args.database or [None, "postgresql+psycopg://postgres@127.0.0.1:5432/test"]:
        bench(url, args.devices, args.readings, args.sensors, args.chunk, args.groups, args.repeats)
    print(speed_line())


if __name__ == "__main__":
    main()
