"""Ingestion benchmark: D simulated devices at 4 Hz each over real WebSockets to one server.

D rises (1, 5, 10, 20, ...) until the server falls behind. For each D it prints the sustained
acknowledged readings/s (and its ratio to the offered load), ack latency p50/p99, frames
never acknowledged, the learners' backlog at the end of the window (readings stored but not
yet learned) and the server's CPU use. "Behind" means p99 ack > 250 ms, a frame lost, or a
learner backlog of more than 5 s of readings.

    python bench/ingest.py                      # default engine (4,000 prototypes), SQLite
    python bench/ingest.py --paper              # the paper's 30,000 prototypes, 960 active
    python bench/ingest.py --paper --database postgresql+psycopg://postgres@127.0.0.1:5432/test

The server is `hordewatch serve` in a subprocess with a fresh database; the clients run in
this process (so both share this machine's cores).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import numpy as np
import psycopg
from sqlalchemy.engine import make_url

REPO = Path(__file__).resolve().parent.parent
# Not bench/ itself first on the path: bench/engine.py would shadow the engine package.
sys.path[:1] = [str(REPO), str(REPO / "tests")]
from conftest import SMALL_ENGINE, ServerProcess  # noqa: E402  (the same server launcher as the tests)

from app.ingest.client import Frame, IngestClient  # noqa: E402
from app.ops.stages import STAGES, STATS_DIR_VARIABLE, read_dumps  # noqa: E402
from bench.machine import speed_line  # noqa: E402
from engine.mpl import MPLSession  # noqa: E402

P99_LIMIT_S = 0.250
BACKLOG_LIMIT_S = 5.0


def fresh_database(url: str | None, folder: Path) -> tuple[str, callable]:
    if url is None or url.startswith("sqlite"):
        return f"sqlite:///{folder / 'bench.db'}", lambda: None
    admin = make_url(url)
    libpq = admin.set(drivername="postgresql").render_as_string(hide_password=False)
    name = f"hw_bench_{uuid.uuid4().hex[:8]}"
    with psycopg.connect(libpq, autocommit=True) as connection:
        connection.execute(f'CREATE DATABASE "{name}"')

    def drop():
        with psycopg.connect(libpq, autocommit=True) as connection:
            connection.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    return admin.set(database=name).render_as_string(hide_password=False), drop


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class SimulatedDevice:
    def __init__(self, server: ServerProcess, device: dict, token: str, stream, offset: int, binary: bool = False):
        """``binary``: send the protocol's binary records (``app.ingest.protocol.encode_binary``)
        instead of JSON frames."""
        self.client = IngestClient(server.ws_url(device["id"]), token, binary=binary)
        self.device_id = device["id"]
        self.stream, self.offset = stream, offset
        self.next_seq = 0

    def frame(self) -> Frame:
        row = (self.offset + self.next_seq) % len(self.stream.values)
        values = self.stream.values[row]  # encode_binary takes the array as it is; JSON needs a list
        frame = Frame(self.next_seq, self.next_seq * 0.25, values if self.client.binary else values.tolist())
        self.next_seq += 1
        return frame

    async def run(self, start_at: float, seconds: float, rate_hz: float) -> int:
        """Send on a fixed schedule; returns frames sent."""
        if not self.client.connected:
            await self.client.connect()
        sent, period = 0, 1.0 / rate_hz
        while True:
            due = start_at + sent * period
            if due >= start_at + seconds:
                return sent
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            await self.client.send([self.frame()])
            sent += 1



async def settled_acks(devices, wait_s: float = 10.0) -> tuple[list[float], int]:
    """Wait (at most ``wait_s``) for the devices' last acknowledgements; their ack latencies
    in seconds and how many frames were acknowledged."""
    deadline = time.perf_counter() + wait_s
    for device in devices:
        while device.client.unacked_frames() and time.perf_counter() < deadline:
            await asyncio.sleep(0.05)
    latencies = [s for d in devices for s in d.client.stats.ack_latencies_s]
    return latencies, sum(d.client.stats.frames_acked for d in devices)

def stage_totals(folder: Path) -> dict:
    """Sum of every process's stage totals in ``folder`` (what they last wrote), by role too:
    {"stages": {stage: {seconds, cpu_seconds, readings}}, "cpu": {role: CPU seconds}}."""
    stages = {stage: {"seconds": 0.0, "cpu_seconds": 0.0, "readings": 0} for stage in STAGES}
    cpu: dict[str, float] = {}
    for found in read_dumps(folder):
        cpu[found["role"]] = cpu.get(found["role"], 0.0) + found["cpu_seconds"]
        for stage, totals in found["stages"].items():
            if stage in stages:
                for key in stages[stage]:
                    stages[stage][key] += totals.get(key, 0)
    return {"stages": stages, "cpu": cpu}


def fresh_stage_totals(folder: Path, wait_s: float = 1.5) -> dict:
    """The totals once every process has written after now (they write every second)."""
    time.sleep(wait_s)
    return stage_totals(folder)


LEARNER_STAGES = ("read_log", "learn", "derived", "checkpoint")


def stage_lines(before: dict, after: dict, acked: int) -> list[str]:
    """Microseconds per reading by stage over a level (wall: perf_counter, including waits for
    the GIL, locks and the disk; cpu: the thread's CPU), and each role's CPU per reading.

    A stage is divided by the readings it handled (learner stages: the readings learned; the
    checkpoint by the readings learned), so the learner's figures hold even when it lags."""
    learned = after["stages"]["learn"]["readings"] - before["stages"]["learn"]["readings"]
    walls, cpus = [], []
    for stage in STAGES:
        a, b = after["stages"][stage], before["stages"][stage]
        n = a["readings"] - b["readings"]
        if stage == "checkpoint" or n <= 0:
            n = learned if stage in LEARNER_STAGES else acked
        if n <= 0:
            walls.append(f"{stage} -")
            cpus.append(f"{stage} -")
            continue
        walls.append(f"{stage} {(a['seconds'] - b['seconds']) / n * 1e6:.0f}")
        cpus.append(f"{stage} {(a['cpu_seconds'] - b['cpu_seconds']) / n * 1e6:.0f}")
    roles = []
    for role in sorted(after["cpu"]):
        spent = after["cpu"][role] - before["cpu"].get(role, 0.0)
        roles.append(f"{role} {spent / max(1, acked) * 1e6:.0f}")
    return [f"      us/reading wall: {', '.join(walls)}",
            f"      us/reading cpu:  {', '.join(cpus)}; process CPU per acked reading: {', '.join(roles)}"]


async def run_level(server: ServerProcess, devices: list[SimulatedDevice], seconds: float, rate_hz: float,
                    stats_dir: Path | None = None) -> dict:
    for device in devices:
        device.client.stats.ack_latencies_s.clear()
        device.client.stats.frames_acked = 0
    stages_before = await asyncio.to_thread(fresh_stage_totals, stats_dir) if stats_dir else None
    cpu_before, wall_before = cpu_seconds(server.process.pid), time.perf_counter()
    start_at = time.perf_counter() + 0.5
    # Spread the devices over one period, as independent robots would be.
    sent = await asyncio.gather(*[d.run(start_at + i / (rate_hz * len(devices)), seconds, rate_hz)
                                  for i, d in enumerate(devices)])
    cpu = (cpu_seconds(server.process.pid) - cpu_before) / (time.perf_counter() - wall_before)
    async with httpx.AsyncClient(base_url=server.base_url, headers=server.admin, timeout=60) as http:
        models = [(await http.get(f"/api/devices/{d.device_id}/model")).json() for d in devices]
    latencies, acked = await settled_acks(devices)
    stages_after = await asyncio.to_thread(fresh_stage_totals, stats_dir) if stats_dir else None
    backlog = [(m["last_stored_seq"] or 0) - (m["learned_seq"] or 0) for m in models]
    return {
        "devices": len(devices), "offered": len(devices) * rate_hz, "sent": sum(sent), "acked": acked,
        "sustained": acked / seconds, "p50": statistics.median(latencies) if latencies else float("nan"),
        "p99": float(np.percentile(latencies, 99)) if latencies else float("nan"),
        "lost": sum(sent) - acked, "errors": sum(len(d.client.stats.errors) for d in devices),
        "max_backlog": max(backlog), "cpu": cpu,
        "stage_lines": stage_lines(stages_before, stages_after, acked) if stats_dir else [],
    }


async def bench(args) -> None:
    folder = Path(tempfile.mkdtemp(prefix="hordewatch-bench-"))
    database_url, drop = fresh_database(args.database, folder)
    env = {"HORDEWATCH_ENGINE_PROTOTYPES": str(30000 if args.paper else args.prototypes),
           "HORDEWATCH_ENGINE_ACTIVE_RATIO": "0.032"}
    if args.checkpoint_every_seconds:
        env["HORDEWATCH_CHECKPOINT_EVERY_SECONDS"] = str(args.checkpoint_every_seconds)
    stats_dir = folder / "stages"
    env[STATS_DIR_VARIABLE] = str(stats_dir)
    env.update(dict(item.split("=", 1) for item in args.env))
    server = ServerProcess(database_url, folder / "data", env)
    # The launcher's defaults are the tests' small engine and quick cadences: the benchmark
    # runs the server's own defaults instead, with only its env on top.
    for name in SMALL_ENGINE:
        server.env.pop(name, None)
    server.env.update(env)
    server.start()
    stream = MPLSession(duration_s=1800.0, seed=11).generate()
    print(speed_line(), flush=True)
    print(f"engine: {env['HORDEWATCH_ENGINE_PROTOTYPES']} prototypes, active ratio 0.032; "
          f"database: {make_url(database_url).get_backend_name()}; {'binary' if args.binary else 'JSON'} frames; "
          f"{args.seconds:.0f} s per level at "
          f"{args.rate:g} Hz per device; cores: {os.cpu_count()}", flush=True)
    print(f"{'D':>4} {'offered/s':>9} {'sustained/s':>11} {'ratio':>6} {'p50 ms':>7} {'p99 ms':>7} "
          f"{'lost':>5} {'errors':>6} {'backlog':>7} {'cpu':>5}  verdict", flush=True)
    devices: list[SimulatedDevice] = []
    try:
        for level in args.devices:
            while len(devices) < level:
                created, token = server.create_device()
                devices.append(SimulatedDevice(server, created, token, stream, offset=len(devices) * 997,
                                               binary=args.binary))
            result = await run_level(server, devices[:level], args.seconds, args.rate, stats_dir)
            behind = (result["p99"] > args.p99_limit_ms / 1e3 or result["lost"] > 0
                      or result["max_backlog"] > BACKLOG_LIMIT_S * args.rate)
            print(f"{level:>4} {result['offered']:>9.0f} {result['sustained']:>11.1f} "
                  f"{result['sustained'] / result['offered']:>6.3f} {result['p50'] * 1e3:>7.1f} "
                  f"{result['p99'] * 1e3:>7.1f} {result['lost']:>5} {result['errors']:>6} "
                  f"{result['max_backlog']:>7} {result['cpu']:>5.0%}  {'BEHIND' if behind else 'ok'}", flush=True)
            for line in result["stage_lines"]:
                print(line, flush=True)
            if behind and not args.keep_going:
                break
    finally:
        for device in devices:
            await device.client.close()
        server.stop()
        drop()
    print(speed_line(), flush=True)


def run(main) -> None:
    """Run the benchmark's clients on uvloop (uvicorn[standard]'s loop, the one the server runs):
    the simulated devices share this machine's two cores with what they measure, and on the
    standard loop their sockets cost about as much CPU as the server's."""
    import uvloop

    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        runner.run(main)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", type=lambda s: [int(x) for x in s.split(",")], default=[1, 5, 10, 20, 30, 40, 60, 80])
    parser.add_argument("--seconds", type=float, default=30.0, help="measured window per level")
    parser.add_argument("--rate", type=float, default=4.0, help="readings per second per device")
    parser.add_argument("--paper", action="store_true", help="the paper's engine: 30,000 prototypes")
    parser.add_argument("--prototypes", type=int, default=4000)
    parser.add_argument("--database", help="a Postgres URL (a fresh database is made in it); default SQLite")
    parser.add_argument("--checkpoint-every-seconds", type=float, help="server checkpoint cadence (default 300)")
    parser.add_argument("--keep-going", action="store_true", help="run every level even when behind")
    parser.add_argument("--binary", action="store_true",
                        help="devices send binary records (int64 seq, float64 t, float64 values) instead of JSON")
    parser.add_argument("--p99-limit-ms", type=float, default=P99_LIMIT_S * 1e3,
                        help="p99 ack above this is behind (default 250; issue 13's bar is 100)")
    parser.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                        help="an extra setting for the server (repeatable), e.g. HORDEWATCH_LEARN_INTERVAL_SECONDS=1")
    run(bench(parser.parse_args()))


if __name__ == "__main__":
    main()
