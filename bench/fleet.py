"""Fleet benchmark: one server without learners (HORDEWATCH_LEARNERS=external) and W
``hordewatch worker`` processes; D simulated devices at 4 Hz each over real WebSockets.

For each W (default 1 and 2) and each D it prints the acknowledged readings/s, ack latency
p50/p99, frames never acknowledged, the learner lag at the end of the window (the largest
over devices of readings stored but not yet learned, in seconds of readings; the median over
devices beside it) and the CPU use
of the server, of the workers and of this process's simulated devices (the clients), and the
load average (1 min) at the end of the window; "ok" means p99 ack <= 100 ms, nothing lost and a lag of at
most 5 s (issue 13's bar). The last line per W is the most devices that were ok.

    python bench/fleet.py                                   # default engine, SQLite
    python bench/fleet.py --paper --devices 20,40,60        # the paper's 30,000 prototypes
    python bench/fleet.py --database postgresql+psycopg://postgres@127.0.0.1:5432/test

Everything runs on this machine (clients, server, workers and the database share its cores:
run it on a quiet machine, the load average beside the figures); each W gets a fresh database. Devices are added between levels and the workers' leases spread them
before a level is measured.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from sqlalchemy import create_engine, func, select
from sqlalchemy.engine import make_url
from websockets.exceptions import ConnectionClosed

REPO = Path(__file__).resolve().parent.parent
# Not bench/ itself first on the path: bench/engine.py would shadow the engine package.
sys.path[:1] = [str(REPO), str(REPO / "tests")]
from conftest import SMALL_ENGINE, ServerProcess  # noqa: E402  (the tests' server launcher)

from app.fleet.models import Lease  # noqa: E402
from app.fleet.supervisor import local_worker_niceness  # noqa: E402
from app.ingest.models import Reading  # noqa: E402
from app.monitoring.models import Prediction  # noqa: E402
from bench.machine import speed_line  # noqa: E402
from engine.mpl import MPLSession  # noqa: E402

_spec = importlib.util.spec_from_file_location("bench_ingest", REPO / "bench" / "ingest.py")
ingest = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ingest)  # fresh_database, cpu_seconds, SimulatedDevice: the ingest benchmark's

P99_LIMIT_S = 0.100
LAG_LIMIT_S = 5.0


class Worker:
    def __init__(self, env: dict[str, str], log_path: Path):
        self.process = subprocess.Popen([sys.executable, "-m", "app.cli", "worker"], cwd=REPO, env=env,
                                        stdout=open(log_path, "ab"), stderr=subprocess.STDOUT)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def learner_lag(engine, device_ids: list[int]) -> tuple[int, float]:
    """The largest and the median count over devices of readings stored but without a prediction yet
    (the bar is the largest; the median beside it shows how evenly the learners keep up)."""
    with engine.connect() as connection:
        stored = dict(connection.execute(select(Reading.device_id, func.max(Reading.seq))
                                         .where(Reading.device_id.in_(device_ids)).group_by(Reading.device_id)).all())
        learned = dict(connection.execute(select(Prediction.device_id, func.max(Prediction.seq))
                                          .where(Prediction.device_id.in_(device_ids))
                                          .group_by(Prediction.device_id)).all())
    lags = [top - learned.get(device_id, -1) for device_id, top in stored.items()] or [0]
    return max(lags), statistics.median(lags)


def all_leased(engine, n: int, n_workers: int = 1) -> bool:
    """Every device leased and the leases balanced (no worker above its fair share, so that no
    handover, with its final checkpoint, falls into the measured window)."""
    with engine.connect() as connection:
        held = dict(connection.execute(select(Lease.owner, func.count()).where(Lease.owner.is_not(None))
                                       .group_by(Lease.owner)).all())
    return sum(held.values()) >= n and max(held.values(), default=0) <= -(-n // n_workers)


async def connect_all(devices, at_once: int = 25) -> None:
    """Open every device's socket before the level (a fleet connects once, then streams): 25
    handshakes at a time, outside the measured window."""
    waiting = [d for d in devices if not d.client.connected]
    for first in range(0, len(waiting), at_once):
        await asyncio.gather(*[d.client.connect() for d in waiting[first:first + at_once]])


async def run_level(server, workers, engine, devices, seconds: float, rate_hz: float, stats_dir: Path,
                    warmup_s: float = 0.0) -> dict:
    """Stream ``warmup_s`` + ``seconds`` at ``rate_hz`` from every device without a pause; measure
    the last ``seconds``: the acknowledgements of the frames sent in them, the CPU, the stage
    totals and the learner lag at their end. Lost: every frame sent (warm-up included) less
    every frame acknowledged."""
    await connect_all(devices)
    for device in devices:
        device.client.stats.ack_latencies_s.clear()
        device.client.stats.frames_acked = 0
    pids = [server.process.pid] + [worker.process.pid for worker in workers]
    start_at = time.perf_counter() + 0.5
    window_at = start_at + warmup_s
    streaming = asyncio.gather(*[d.run(start_at + i / (rate_hz * len(devices)), warmup_s + seconds, rate_hz)
                                 for i, d in enumerate(devices)])
    # The window opens once the stage totals written after the warm-up are read (they are
    # written every second): the CPU clocks start then too.
    await asyncio.sleep(max(0.0, window_at - 1.5 - time.perf_counter()))
    stages_before = await asyncio.to_thread(ingest.fresh_stage_totals, stats_dir)
    first_ack = [len(d.client.stats.ack_latencies_s) for d in devices]
    cpu_before, wall_before = [ingest.cpu_seconds(pid) for pid in pids], time.perf_counter()
    own_before = os.times()
    sent = await streaming
    wall = time.perf_counter() - wall_before
    own = os.times()
    clients_cpu = (own.user + own.system - own_before.user - own_before.system) / wall
    cpu = [(ingest.cpu_seconds(pid) - before) / wall for pid, before in zip(pids, cpu_before)]
    lag, median_lag = await asyncio.to_thread(learner_lag, engine, [d.device_id for d in devices])
    _, acked_total = await ingest.settled_acks(devices)
    latencies = [s for d, first in zip(devices, first_ack) for s in d.client.stats.ack_latencies_s[first:]]
    acked = len(latencies)  # one frame per message: the window's acknowledged frames
    stages_after = await asyncio.to_thread(ingest.fresh_stage_totals, stats_dir)
    return {"stage_lines": ingest.stage_lines(stages_before, stages_after, acked), "sustained": acked / wall,
            "p50": statistics.median(latencies) if latencies else float("nan"),
            "p99": float(np.percentile(latencies, 99)) if latencies else float("nan"),
            "lost": sum(sent) - acked_total, "errors": sum(len(d.client.stats.errors) for d in devices),
            "lag_s": lag / rate_hz, "median_lag_s": median_lag / rate_hz, "cpu_server": cpu[0], "cpu_workers": sum(cpu[1:]), "cpu_clients": clients_cpu,
            "load": os.getloadavg()[0]}


def result_line(level: int, rate: float, result: dict, verdict: str) -> str:
    return (f"{level:>4} {level * rate:>9.0f} {result['sustained']:>8.1f} {result['p50'] * 1e3:>7.1f} "
            f"{result['p99'] * 1e3:>7.1f} {result['lost']:>5.0f} {result['errors']:>6.0f} {result['lag_s']:>6.1f} "
            f"{result['median_lag_s']:>6.1f} {result['cpu_server']:>7.0%} {result['cpu_workers']:>7.0%} {result['cpu_clients']:>7.0%} "
            f"{result['load']:>5.1f}  {verdict}")


async def bench_workers(args, n_workers: int, stream) -> int:
    folder = Path(tempfile.mkdtemp(prefix="hordewatch-fleet-"))
    database_url, drop = ingest.fresh_database(args.database, folder)
    env = {"HORDEWATCH_ENGINE_PROTOTYPES": str(30000 if args.paper else args.prototypes),
           "HORDEWATCH_ENGINE_ACTIVE_RATIO": "0.032", "HORDEWATCH_LEARNERS": "external"}
    stats_dir = folder / "stages"
    env[ingest.STATS_DIR_VARIABLE] = str(stats_dir)
    env.update(dict(item.split("=", 1) for item in args.env))
    server = ServerProcess(database_url, folder / "data", env)
    for name in SMALL_ENGINE:  # the server's own defaults, not the tests' small engine
        server.env.pop(name, None)
    server.env.update(env)
    server.start()
    # The workers share this host with the server, as serve's local workers do: the niceness those get
    # (HORDEWATCH_WORKER_NICENESS=auto: 10 from two workers on), unless --env gives one.
    niceness = env.get("HORDEWATCH_WORKER_NICENESS", str(local_worker_niceness("auto", n_workers)))
    workers = [Worker({**server.env, "HORDEWATCH_LOG_LEVEL": "warning", "HORDEWATCH_WORKER_NICENESS": niceness},
                      folder / f"worker-{i}.log") for i in range(n_workers)]
    engine = create_engine(database_url)
    devices, best = [], 0
    print(f"--- {n_workers} worker(s); engine {env['HORDEWATCH_ENGINE_PROTOTYPES']} prototypes; database "
          f"{make_url(database_url).get_backend_name()}; {'binary' if args.binary else 'JSON'} frames; "
          f"{args.warmup_seconds:.0f} s warm-up + {args.seconds:.0f} s per level at {args.rate:g} Hz; "
          f"worker niceness {niceness}; cores {os.cpu_count()}", flush=True)
    print(f"{'D':>4} {'offered/s':>9} {'acked/s':>8} {'p50 ms':>7} {'p99 ms':>7} {'lost':>5} {'errors':>6} "
          f"{'lag s':>6} {'med s':>6} {'cpu srv':>7} {'cpu wrk':>7} {'cpu cli':>7} {'load':>5}  verdict", flush=True)
    try:
        for level in args.devices:
            while len(devices) < level:
                created, token = server.create_device()
                devices.append(ingest.SimulatedDevice(server, created, token, stream, offset=len(devices) * 997,
                                                      binary=args.binary))
            deadline = time.monotonic() + 60
            while not all_leased(engine, level, n_workers) and time.monotonic() < deadline:
                await asyncio.sleep(0.2)
            await asyncio.sleep(2.0)  # the new learners' restore and first chunks, outside the window
            windows = []
            for window in range(args.repeats):
                try:
                    # each window its own warm-up: the stream pauses between windows (the last acks, the
                    # stage totals), and the learners catch up meanwhile
                    result = await run_level(server, workers, engine, devices[:level], args.seconds, args.rate,
                                             stats_dir, args.warmup_seconds)
                except (OSError, TimeoutError, ConnectionClosed) as error:  # a server too busy to accept or keep every socket
                    print(f"{level:>4} {level * args.rate:>9.0f}  connection failed: {type(error).__name__}: {error}  "
                          "BEHIND", flush=True)
                    windows = []
                    break
                result["ok"] = result["p99"] <= P99_LIMIT_S and result["lost"] == 0 and result["lag_s"] <= LAG_LIMIT_S
                windows.append(result)
                print(result_line(level, args.rate, result, "ok" if result["ok"] else "BEHIND"), flush=True)
                for line in result["stage_lines"]:
                    print(line, flush=True)
            if not windows:
                break
            # A level is ok when most of its windows are (a shared machine has bad minutes).
            ok = sum(result["ok"] for result in windows) * 2 > len(windows)
            if len(windows) > 1:
                median = {key: statistics.median(result[key] for result in windows)
                          for key in windows[0] if isinstance(windows[0][key], (int, float))}
                print(result_line(level, args.rate, median, f"{'ok' if ok else 'BEHIND'} (median of {len(windows)} "
                                  f"windows; {sum(r['ok'] for r in windows)} ok)"), flush=True)
            best = level if ok else best
            if not ok and not args.keep_going:
                break
    finally:
        for device in devices:
            await device.client.close()
        for worker in workers:
            worker.stop()
        server.stop()
        engine.dispose()
        drop()
        shutil.rmtree(folder, ignore_errors=True)
    print(f"most devices ok with {n_workers} worker(s): {best}", flush=True)
    return best


async def bench(args) -> None:
    stream = MPLSession(duration_s=1800.0, seed=11).generate()
    print(speed_line(), flush=True)
    results = {n: await bench_workers(args, n, stream) for n in args.workers}
    print(speed_line(), flush=True)
    print("summary: " + ", ".join(f"{n} worker(s): {best} devices" for n, best in results.items()), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", type=lambda s: [int(x) for x in s.split(",")], default=[25, 50, 100, 200, 400])
    parser.add_argument("--workers", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2])
    parser.add_argument("--seconds", type=float, default=20.0, help="measured window per level")
    parser.add_argument("--warmup-seconds", type=float, default=10.0,
                        help="streaming before each window, at the same rate and without a pause, not measured")
    parser.add_argument("--rate", type=float, default=4.0, help="readings per second per device")
    parser.add_argument("--repeats", type=int, default=1,
                        help="measured windows per level, back to back; the level is ok when most are, and a "
                             "line of their medians follows")
    parser.add_argument("--paper", action="store_true", help="the paper's engine: 30,000 prototypes")
    parser.add_argument("--prototypes", type=int, default=4000)
    parser.add_argument("--database", help="a Postgres URL (a fresh database is made in it); default SQLite")
    parser.add_argument("--keep-going", action="store_true", help="run every level even when behind")
    parser.add_argument("--binary", action="store_true",
                        help="devices send binary records (int64 seq, float64 t, float64 values) instead of JSON")
    parser.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                        help="an extra setting for the server and workers (repeatable)")
    ingest.run(bench(parser.parse_args()))


if __name__ == "__main__":
    main()
