"""The readings log writer's group commits under many devices' one-reading messages: when it waits
for more before committing (``ReadingLogWriter._gather_seconds``, now: while appends arrive faster
than one per gather time) against the rule it replaced (wait only when the last commit held more
than one message; run here, in the same process, as the baseline), interleaved, on SQLite or Postgres.

    python bench/log_gather.py                                  # 50 and 250 devices at 4 Hz
    python bench/log_gather.py --devices 1,400 --database postgresql+psycopg://postgres@127.0.0.1:5432/test
    python bench/log_gather.py --devices 400 --gather-seconds 0.01 --against-gather 0.005   # one rule, two gathers

D devices each append one reading (108 sensors) every 0.25 s, evenly spread, from tasks on one
uvloop event loop (as the server's sockets do) to one writer on a fresh database, for ``--seconds``.
Prints per way: commits per second, messages per commit, the writer's CPU per reading (the "store"
stage, as the server counts it), the append's wall time until committed (p50, p99: the part of an
acknowledgement's latency that the log owes), and the ratios of now to before.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if not __package__:  # run as a script
    sys.path[:1] = [str(REPO)]

import numpy as np  # noqa: E402
import uvloop  # noqa: E402

from app.config import Settings  # noqa: E402
from app.database import make_engine, make_session_factory, utc_now  # noqa: E402
from app.devices.models import Device  # noqa: E402
from app.ingest.models import VALUES_DTYPE  # noqa: E402
from app.ingest.service import ReadingLogWriter  # noqa: E402
from app.migrations import upgrade  # noqa: E402
from app.ops.stages import TOTALS as STAGES  # noqa: E402
from bench.machine import speed_line  # noqa: E402

N_SENSORS = 108


class BeforeReadingLogWriter(ReadingLogWriter):
    """The rule this replaced: wait for more only when the last commit held more than one message."""

    def _gather_seconds(self) -> float:
        return self.gather_seconds if self._last_appends > 1 else 0.0

    def _do(self, batch) -> None:
        self._last_appends = len(batch)
        super()._do(batch)

    _last_appends = 0


def run_way(writer_class, sessions, device_ids: list[int], first_seq: int, seconds: float, rate: float,
            gather_seconds: float) -> dict:
    writer = writer_class(sessions, max_batch_rows=2000, on_committed=lambda _ids: None,
                          gather_seconds=gather_seconds)
    writer.start()
    values = np.linspace(0.0, 1.0, N_SENSORS, dtype=VALUES_DTYPE).tobytes()
    latencies: list[float] = []

    async def device(index: int, device_id: int, started: float) -> None:
        period = 1.0 / rate
        due = started + period * index / len(device_ids)  # evenly spread, as independent devices are
        seq = first_seq
        while due < started + seconds:
            await asyncio.sleep(max(0.0, due - time.perf_counter()))
            row = {"device_id": device_id, "seq": seq, "t": 0.25 * seq, "values": values, "received_at": utc_now()}
            sent = time.perf_counter()
            await writer.append(device_id, [row])
            latencies.append(time.perf_counter() - sent)
            seq += 1
            due += period

    async def all_devices() -> None:
        started = time.perf_counter()
        await asyncio.gather(*(device(i, d, started) for i, d in enumerate(device_ids)))

    store_before = STAGES.snapshot()["store"]
    uvloop.run(all_devices())
    writer.stop()
    store_after = STAGES.snapshot()["store"]
    readings = store_after["readings"] - store_before["readings"]
    latencies.sort()
    return {
        "commits_per_s": writer.commits / seconds,
        "per_commit": writer.appends / max(writer.commits, 1),
        "cpu_us": 1e6 * (store_after["cpu_seconds"] - store_before["cpu_seconds"]) / max(readings, 1),
        "p50_ms": 1e3 * latencies[len(latencies) // 2],
        "p99_ms": 1e3 * latencies[int(len(latencies) * 0.99)],
        "readings": readings,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", type=lambda s: [int(x) for x in s.split(",")], default=[50, 250])
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--rate", type=float, default=4.0, help="messages per second per device")
    parser.add_argument("--repeats", type=int, default=3, help="rounds of both ways, interleaved")
    parser.add_argument("--gather-seconds", type=float, default=Settings().log_gather_seconds)
    parser.add_argument("--against-gather", type=float, default=None, metavar="SECONDS",
                        help="the baseline is the current rule with this gather time, not the old rule")
    parser.add_argument("--database", help="a Postgres URL (a fresh database is made in it); default SQLite")
    args = parser.parse_args()
    if args.against_gather is None:
        ways = (("before", BeforeReadingLogWriter, args.gather_seconds), ("now", ReadingLogWriter, args.gather_seconds))
    else:
        ways = ((f"{args.against_gather * 1e3:g} ms", ReadingLogWriter, args.against_gather),
                (f"{args.gather_seconds * 1e3:g} ms", ReadingLogWriter, args.gather_seconds))

    spec = importlib.util.spec_from_file_location("bench_ingest", REPO / "bench" / "ingest.py")
    ingest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ingest)  # its fresh_database
    folder = Path(tempfile.mkdtemp(prefix="hordewatch-log-gather-"))
    database_url, drop = ingest.fresh_database(args.database, folder)
    print(speed_line())
    try:
        upgrade(database_url)
        engine = make_engine(Settings(database_url=database_url, data_dir=folder / "data"))
        sessions = make_session_factory(engine)
        print(f"{engine.dialect.name}; gather {args.gather_seconds * 1e3:g} ms; {args.seconds:g} s per run at "
              f"{args.rate:g} Hz per device; best CPU and median latency of {args.repeats} rounds")
        print(f"{'D':>4} {'way':>7} {'commits/s':>10} {'msgs/commit':>12} {'CPU us/reading':>15} "
              f"{'p50 ms':>7} {'p99 ms':>7}")
        with sessions() as session:
            devices = [Device(name=f"arm-{i}", sensor_spec_name="custom", sensors=[], engine_profile={},
                              ingest_token_sha256=f"{i:064x}") for i in range(max(args.devices))]
            session.add_all(devices)
            session.commit()
            device_ids = [device.id for device in devices]
        next_seq = 0
        for n_devices in args.devices:
            results: dict[str, list[dict]] = {way: [] for way, _, _ in ways}
            for _ in range(args.repeats):
                for way, writer_class, gather_seconds in ways:
                    results[way].append(run_way(writer_class, sessions, device_ids[:n_devices], next_seq,
                                                args.seconds, args.rate, gather_seconds))
                    next_seq += int(args.seconds * args.rate) + 2
            summary = {}
            for way, runs in results.items():
                summary[way] = {
                    "commits_per_s": statistics.median(r["commits_per_s"] for r in runs),
                    "per_commit": statistics.median(r["per_commit"] for r in runs),
                    "cpu_us": min(r["cpu_us"] for r in runs),
                    "p50_ms": statistics.median(r["p50_ms"] for r in runs),
                    "p99_ms": statistics.median(r["p99_ms"] for r in runs),
                }
                s = summary[way]
                print(f"{n_devices:>4} {way:>7} {s['commits_per_s']:>10.0f} {s['per_commit']:>12.2f} "
                      f"{s['cpu_us']:>15.1f} {s['p50_ms']:>7.2f} {s['p99_ms']:>7.2f}", flush=True)
            before, now = summary[ways[0][0]], summary[ways[1][0]]
            print(f"{n_devices:>4} {'ratio':>7} {now['commits_per_s'] / before['commits_per_s']:>9.2f}x "
                  f"{now['per_commit'] / before['per_commit']:>11.2f}x {now['cpu_us'] / before['cpu_us']:>14.2f}x "
                  f"{now['p50_ms'] / before['p50_ms']:>6.2f}x {now['p99_ms'] / before['p99_ms']:>6.2f}x", flush=True)
        engine.dispose()
    finally:
        drop()
        shutil.rmtree(folder, ignore_errors=True)
    print(speed_line())


if __name__ == "__main__":
    main()
