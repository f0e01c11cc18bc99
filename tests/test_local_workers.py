"""`hordewatch serve` on SQLite with HORDEWATCH_LOCAL_WORKERS: the server starts and supervises its
own `hordewatch worker` processes (restarted when one dies, stopped cleanly with the server)."""

from __future__ import annotations

import asyncio
import os
import signal
import time

from sqlalchemy import create_engine, func, select

from app.fleet.models import Lease, Worker
from app.fleet.supervisor import SHARED_HOST_NICENESS, local_worker_count, local_worker_niceness, worker_environment
from app.ingest.client import IngestClient
from app.monitoring.models import Prediction
from conftest import ServerProcess

FAST_LEASES = {"HORDEWATCH_LEASE_SECONDS": "3", "HORDEWATCH_WORKER_POLL_SECONDS": "0.5"}


def wait_until(condition, timeout: float, what: str, every: float = 0.1) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(every)
    raise AssertionError(f"not within {timeout} s: {what}")


def children(pid: int) -> set[int]:
    found = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.add(int(entry))
    return found


def alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_local_worker_count():
    assert local_worker_count(None, cpu_count=2) == 2
    assert local_worker_count(-1, cpu_count=8) == 8
    assert local_worker_count(0, cpu_count=8) == 0
    assert local_worker_count(3, cpu_count=8) == 3


def niceness(pid: int) -> int:
    """A process's niceness (field 19 of /proc/<pid>/stat)."""
    return int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[16])


def test_local_workers_are_niced_from_two_on_unless_a_niceness_is_set():
    """HORDEWATCH_WORKER_NICENESS=auto: two or more workers beside the server let it run first; a lone
    worker's one chunk slot is the fleet's learning rate and keeps its priority; a number is kept."""
    assert [local_worker_niceness("auto", count) for count in (1, 2, 8)] == [0, SHARED_HOST_NICENESS,
                                                                           SHARED_HOST_NICENESS]
    assert local_worker_niceness(0, 2) == 0 and local_worker_niceness(3, 1) == 3
    env = worker_environment({"HORDEWATCH_WORKER_NICENESS": "auto", "PATH": "/bin"}, "sqlite:///x.db", 10)
    assert env["HORDEWATCH_WORKER_NICENESS"] == "10" and env["HORDEWATCH_LEARNERS"] == "external"


def test_serve_on_sqlite_starts_supervises_and_stops_its_local_workers(tmp_path, mpl_session):
    database_url = f"sqlite:///{tmp_path / 'hordewatch.db'}"
    server = ServerProcess(database_url, tmp_path / "data", {"HORDEWATCH_LOCAL_WORKERS": "2", **FAST_LEASES})
    server.start()
    engine = create_engine(database_url)

    def worker_rows() -> list[str]:
        with engine.connect() as connection:
            return list(connection.scalars(select(Worker.id)))

    try:
        wait_until(lambda: len(children(server.process.pid)) == 2, 60, "two worker processes")
        first = children(server.process.pid)
        # two workers beside the server: niced (HORDEWATCH_WORKER_NICENESS=auto), never above their start
        nice = max(os.getpriority(os.PRIO_PROCESS, 0), SHARED_HOST_NICENESS)
        wait_until(lambda: all(niceness(pid) == nice for pid in first), 30, f"the local workers at niceness {nice}")
        assert niceness(server.process.pid) == os.getpriority(os.PRIO_PROCESS, 0)  # the server keeps its own
        device, token = server.create_device(sensor_spec="mpl-v3")
        frames = mpl_session.frames(0, 80)

        async def send(batch):
            client = IngestClient(server.ws_url(device["id"]), token)
            await client.connect()
            await client.send(batch)
            await client.wait_acked(batch[-1].seq, timeout=30)
            await client.close()

        asyncio.run(send(frames[:40]))
        with server.http() as http:  # the server learns nothing itself: a worker does
            wait_until(lambda: http.get(f"/api/devices/{device['id']}/model").json().get("learned_seq") == 39, 90,
                       "the device learned by a local worker")
            assert http.get(f"/api/devices/{device['id']}/model").json()["learned_by"] == "worker"

        victim = sorted(first)[0]
        os.kill(victim, signal.SIGKILL)
        wait_until(lambda: len(children(server.process.pid) - {victim}) == 2 and victim not in
                   children(server.process.pid), 30, "the killed worker replaced")
        asyncio.run(send(frames[40:]))
        with engine.connect() as connection:
            wait_until(lambda: connection.scalar(select(func.max(Prediction.seq))
                                                 .where(Prediction.device_id == device["id"])) == 79, 90,
                       "the rest learned after the restart")

        workers = children(server.process.pid)
        started = time.monotonic()
        server.stop()
        assert server.process.returncode in (0, -signal.SIGTERM)  # uvicorn re-raises the SIGTERM it handled
        assert not any(alive(pid) for pid in workers), "a local worker outlived the server"
        assert time.monotonic() - started < 30
        with engine.connect() as connection:  # the workers released their leases and said goodbye
            assert connection.scalar(select(func.count()).select_from(Lease).where(Lease.owner.is_not(None))) == 0
        # The stopped workers said goodbye; only the SIGKILLed one's heartbeat row is left (it expires).
        assert [worker_id.split("-")[-2] for worker_id in worker_rows()] == [str(victim)]
    finally:
        server.stop()
        engine.dispose()


def test_a_killed_server_takes_its_local_workers_with_it(tmp_path):
    database_url = f"sqlite:///{tmp_path / 'hordewatch.db'}"
    server = ServerProcess(database_url, tmp_path / "data", {"HORDEWATCH_LOCAL_WORKERS": "1", **FAST_LEASES})
    server.start()
    engine = create_engine(database_url)
    try:
        wait_until(lambda: len(children(server.process.pid)) == 1, 60, "one worker process")
        (worker,) = children(server.process.pid)
        with engine.connect() as connection:  # it takes its niceness before its first heartbeat
            wait_until(lambda: any(worker_id.split("-")[-2] == str(worker)
                                   for worker_id in connection.scalars(select(Worker.id))), 60, "its heartbeat")
        assert niceness(worker) == os.getpriority(os.PRIO_PROCESS, 0)  # a lone worker is not niced ('auto')
        server.kill()
        wait_until(lambda: not alive(worker), 30, "the orphaned worker gone (SIGTERM on its parent's death)")
    finally:
        server.stop()
        engine.dispose()
