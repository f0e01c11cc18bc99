"""The server's fixed costs per ingest message, each beside the way it was paid before (the
baseline, run here in the same process): CPU microseconds per message, best of ``--repeats``.

- stage accounting: the router's and the store's ``clock``/``since`` calls for one message, the
  thread's CPU clock read on every message against one in ``PER_MESSAGE_CPU_EVERY``;
- idle timeout: ``asyncio.timeout`` around each receive against the socket's ``_IdleTimer``
  (on uvloop, the server's loop);
- write gate: opening, locking, unlocking and closing the gate file per commit against the
  thread's kept handle (``SqliteWriteGate``; per commit, not per message);
- one-record binary encode (the client's side): ``encode_binary`` against ``encode_one_binary``.

    python bench/message_path.py
"""

from __future__ import annotations

import argparse
import asyncio
import fcntl
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path[:1] = [str(REPO)]

import numpy as np  # noqa: E402
import uvloop  # noqa: E402

from app.database import SqliteWriteGate  # noqa: E402
from app.ingest.protocol import encode_binary, encode_one_binary  # noqa: E402
from app.ingest.router import _IdleTimer  # noqa: E402
from app.ops.stages import PER_MESSAGE_CPU_EVERY, StageTotals, clock  # noqa: E402
from bench.machine import speed_line  # noqa: E402


def cpu_us(run, n: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        started = time.thread_time()
        run(n)
        best = min(best, time.thread_time() - started)
    return best / n * 1e6


def stage_accounting(every: int):
    totals = StageTotals()

    def run(n: int) -> None:
        for _ in range(n):  # the calls of app/ingest/router.py and IngestHub._store for one message
            started = clock(every)
            parsed = totals.since("parse", started, 1)
            totals.since("validate", parsed)
            checked = totals.since("validate", clock(every), 1)
            totals.since("store", checked)
            totals.since("ack", clock(every), 1)
    return run


def idle_timeout(kind: str):
    def run(n: int) -> None:
        async def main() -> None:
            loop = asyncio.get_running_loop()
            ready = loop.create_future()
            ready.set_result(None)  # a receive that has its message at once
            if kind == "asyncio.timeout":
                for _ in range(n):
                    async with asyncio.timeout(60):
                        await ready
                return
            idle = _IdleTimer(loop, 60, asyncio.current_task())
            for _ in range(n):
                try:
                    idle.waiting_since = loop.time()
                    await ready
                finally:
                    idle.waiting_since = None
            idle.cancel()
        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
            runner.run(main())
    return run


def write_gate(kind: str, folder: Path):
    gate = SqliteWriteGate(str(folder / "bench.db"))

    def per_commit(n: int) -> None:
        for _ in range(n):
            handle = open(gate.path, "a+b")
            fcntl.flock(handle, fcntl.LOCK_EX)
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()

    def kept(n: int) -> None:
        for _ in range(n):
            with gate:
                pass
    return per_commit if kind == "open per commit" else kept


def encode(kind: str):
    values = np.random.default_rng(0).normal(size=108)

    def run(n: int) -> None:
        for seq in range(n):
            if kind == "encode_binary":
                encode_binary([seq], [0.25 * seq], [values])
            else:
                encode_one_binary(seq, 0.25 * seq, values)
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--messages", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="hordewatch-message-path-"))
    print(speed_line())
    print(f"{'cost per message (gate: per commit)':40s} {'before us':>10s} {'now us':>8s} {'ratio':>7s}")
    rows = [
        (f"stage accounting (CPU clock 1 in {PER_MESSAGE_CPU_EVERY})", stage_accounting(1),
         stage_accounting(PER_MESSAGE_CPU_EVERY)),
        ("idle timeout", idle_timeout("asyncio.timeout"), idle_timeout("idle timer")),
        ("SQLite write gate", write_gate("open per commit", folder), write_gate("kept", folder)),
        ("one-record binary encode (client)", encode("encode_binary"), encode("encode_one_binary")),
    ]
    for name, before, now in rows:
        b, a = cpu_us(before, args.messages, args.repeats), cpu_us(now, args.messages, args.repeats)
        print(f"{name:40s} {b:10.2f} {a:8.2f} {a / b:6.2f}x", flush=True)
    print(speed_line())


if __name__ == "__main__":
    main()
