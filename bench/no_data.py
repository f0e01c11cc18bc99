"""The no-data watcher's look at the fleet, per check: ``app.alerts.watcher.last_readings`` (one
query for every device) against the per-device lookup it replaced (run here, in the same
process, as the baseline), on SQLite and on Postgres.

    python bench/no_data.py                         # 400 devices, 500 readings each
    python bench/no_data.py --devices 1000 --database postgresql+psycopg://postgres@127.0.0.1:5432/test

Each check runs in the server's no-data thread every ``no_data_check_seconds`` (5 s), holding
the GIL while SQLAlchemy builds and reads its queries: the CPU milliseconds per check are what
it takes from the server's ingest. Prints wall and CPU ms per check (best of ``--repeats``) and
the ratio. Every seventh device never streams (it has no reading to find).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if not __package__:  # run as a script (the tests import it as bench.no_data)
    sys.path[:1] = [str(REPO)]

from sqlalchemy import insert, select  # noqa: E402

from app.alerts.watcher import last_readings  # noqa: E402
from app.config import Settings  # noqa: E402
from app.database import make_engine, make_session_factory  # noqa: E402
from app.devices.models import Device  # noqa: E402
from app.ingest.models import Reading  # noqa: E402
from app.migrations import upgrade  # noqa: E402
from bench.machine import speed_line  # noqa: E402


def one_query_per_device(session, device_ids):
    """The lookup the watcher made before: the top of each device's log, one query per device
    (the baseline here, and the reference of tests/test_no_data_watcher.py)."""
    found = []
    for device_id in device_ids:
        row = session.execute(select(Reading.t, Reading.received_at).where(Reading.device_id == device_id)
                              .order_by(Reading.seq.desc()).limit(1)).first()
        if row is not None:
            found.append((device_id, *row))
    return found


def best_ms(run, repeats: int) -> tuple[float, float, object]:
    wall = cpu = float("inf")
    for _ in range(repeats):
        started, started_cpu = time.perf_counter(), time.thread_time()
        result = run()
        wall = min(wall, time.perf_counter() - started)
        cpu = min(cpu, time.thread_time() - started_cpu)
    return wall * 1e3, cpu * 1e3, result


def bench(url: str | None, n_devices: int, n_readings: int, repeats: int) -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_ingest", REPO / "bench" / "ingest.py")
    ingest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ingest)  # its fresh_database
    folder = Path(tempfile.mkdtemp(prefix="hordewatch-no-data-"))
    database_url, drop = ingest.fresh_database(url, folder)
    try:
        upgrade(database_url)
        engine = make_engine(Settings(database_url=database_url, data_dir=folder / "data"))
        factory = make_session_factory(engine)
        now = datetime.now(timezone.utc)
        with factory() as session:
            devices = [Device(name=f"arm-{i}", sensor_spec_name="custom", sensors=[], engine_profile={},
                              ingest_token_sha256=f"{i:064x}") for i in range(n_devices)]
            session.add_all(devices)
            session.flush()
            device_ids = [device.id for device in devices]
            session.execute(insert(Reading.__table__), [
                {"device_id": device_id, "seq": seq, "t": 0.25 * seq, "values": b"", "received_at": now}
                for k, device_id in enumerate(device_ids) if k % 7 for seq in range(n_readings)])
            session.commit()
        with factory() as session:
            new_wall, new_cpu, new = best_ms(lambda: last_readings(session), repeats)
            old_wall, old_cpu, old = best_ms(lambda: one_query_per_device(session, device_ids), repeats)
        assert new == old, "the two lookups disagree"
        print(f"{engine.dialect.name:>10} {n_devices:>7} {len(new):>8} {new_wall:>9.1f} {new_cpu:>8.1f} "
              f"{old_wall:>9.1f} {old_cpu:>8.1f} {new_cpu / old_cpu:>8.3f}x", flush=True)
        engine.dispose()
    finally:
        drop()
        shutil.rmtree(folder, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", type=int, default=400)
    parser.add_argument("--readings", type=int, default=500, help="readings per device that streams")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--database", action="append",
                        help="a Postgres URL (a fresh database is made in it; repeatable); default SQLite and "
                             "postgresql+psycopg://postgres@127.0.0.1:5432/test")
    args = parser.parse_args()
    print(speed_line())
    print(f"{'database':>10} {'devices':>7} {'streamed':>8} {'fleet ms':>9} {'cpu ms':>8} {'per-dev ms':>9} "
          f"{'cpu ms':>8} {'cpu ratio':>9}")
    for url in args.database or [None, "postgresql+psycopg://postgres@127.0.0.1:5432/test"]:
        bench(url, args.devices, args.readings, args.repeats)


if __name__ == "__main__":
    main()
