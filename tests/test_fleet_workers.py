"""Real ``hordewatch worker`` processes beside a server that has no learners of its own
(HORDEWATCH_LEARNERS=external), on SQLite and Postgres:

- SIGKILL of a worker while devices stream: its devices learn again on the other worker
  within 15 s, nothing acknowledged is lost, and after two more handovers (a worker joining,
  then SIGTERM of the first) every model and every stored prediction is the uninterrupted
  run's, bit for bit;
- SIGTERM hands a worker's devices over (final checkpoints, leases released) in under 5 s;
- a SIGSTOPped worker whose lease was taken over has its writes refused after SIGCONT, and
  the new owner's rows are unchanged by it.

The measured times are printed (``pytest -s``)."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import create_engine, func, select, text
from sqlalchemy.engine import make_url

from app.alerts.models import Alert
from app.config import Settings
from app.fleet.models import Lease, Worker
from app.ingest.client import IngestClient
from app.ingest.models import Reading
from app.learning.models import Checkpoint
from app.monitoring.models import Prediction
from conftest import ADMIN_TOKEN, REPO, SMALL_ENGINE, reference_run, run

FLEET = {"HORDEWATCH_LEASE_SECONDS": "3", "HORDEWATCH_WORKER_POLL_SECONDS": "0.5",
         "HORDEWATCH_WORKER_STOP_SECONDS": "4"}
N_DEVICES = 4
#: A worker compiles the engine's kernels before it heartbeats: the first one after an engine
#: change, on a loaded machine, has taken over 60 s (numba's cache makes the next ones quick).
START_S = 180
N_FRAMES = 450
FRAMES_PER_SECOND = 30.0  # per device: 120 readings/s in all, 15 s of streaming
BATCH = 5


@pytest.fixture(scope="module")
def server_env():
    return {"HORDEWATCH_LEARNERS": "external", **FLEET}


class WorkerProcess:
    """``python -m app.cli worker`` in a subprocess."""

    def __init__(self, database_url: str, data_dir: Path, name: str):
        self.env = {**os.environ, **SMALL_ENGINE, **FLEET, "HORDEWATCH_DATABASE_URL": database_url,
                    "HORDEWATCH_DATA_DIR": str(data_dir), "HORDEWATCH_ADMIN_TOKEN": ADMIN_TOKEN,
                    "HORDEWATCH_LOG_LEVEL": "info"}
        self.log_path = data_dir / f"worker-{name}.log"
        self.process: subprocess.Popen | None = None

    def start(self) -> "WorkerProcess":
        self.process = subprocess.Popen([sys.executable, "-m", "app.cli", "worker"], cwd=REPO, env=self.env,
                                        stdout=open(self.log_path, "ab"), stderr=subprocess.STDOUT)
        return self

    @property
    def pid(self) -> int:
        return self.process.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def signal(self, signum: int) -> None:
        self.process.send_signal(signum)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGCONT)
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


class Fleet:
    """What the test reads of the database (the server has no learner to ask)."""

    def __init__(self, database_url: str):
        self.url = database_url
        self.engine = create_engine(database_url)

    def scalar(self, query):
        with self.engine.connect() as connection:
            return connection.scalar(query)

    def owners(self) -> dict[int, tuple[str | None, int]]:
        with self.engine.connect() as connection:
            return {row.device_id: (row.owner, row.epoch)
                    for row in connection.execute(select(Lease.device_id, Lease.owner, Lease.epoch))}

    def worker_ids(self) -> dict[int, str]:
        """pid -> worker id of the workers with a heartbeat row (ids end in -<pid>-<random>)."""
        with self.engine.connect() as connection:
            return {int(worker_id.rsplit("-", 2)[1]): worker_id for worker_id in connection.scalars(select(Worker.id))}

    def top_prediction(self, device_id: int) -> int:
        return self.scalar(select(func.coalesce(func.max(Prediction.seq), -1)).where(Prediction.device_id == device_id))

    def predictions(self, device_id: int) -> dict[int, bytes]:
        with self.engine.connect() as connection:
            return dict(connection.execute(select(Prediction.seq, Prediction.values)
                                           .where(Prediction.device_id == device_id)).all())

    def checkpoints(self, device_id: int) -> list[tuple]:
        with self.engine.connect() as connection:
            return [tuple(row) for row in connection.execute(
                select(Checkpoint.id, Checkpoint.seq, Checkpoint.state_sha256)
                .where(Checkpoint.device_id == device_id).order_by(Checkpoint.id))]

    def alerts(self, device_id: int) -> list[tuple]:
        with self.engine.connect() as connection:
            return [tuple(row) for row in connection.execute(
                select(Alert.id, Alert.state, Alert.last_seen_t).where(Alert.device_id == device_id))]

    def log(self, device_id: int) -> dict[int, bytes]:
        with self.engine.connect() as connection:
            return dict(connection.execute(select(Reading.seq, Reading.values)
                                           .where(Reading.device_id == device_id)).all())

    def is_writable(self) -> bool:
        """Can a write start at once? (A process stopped inside a write holds SQLite's lock.)"""
        url = make_url(self.url)
        if url.get_backend_name() == "sqlite":
            connection = sqlite3.connect(url.database, timeout=0.5)
            try:
                connection.execute("BEGIN IMMEDIATE")
                connection.rollback()
                return True
            except sqlite3.OperationalError:
                return False
            finally:
                connection.close()
        with self.engine.connect() as connection:
            try:
                connection.execute(text("SET LOCAL lock_timeout = '500ms'"))
                connection.execute(select(Lease.device_id).with_for_update())
                return True
            except Exception:
                return False
            finally:
                connection.rollback()


@pytest.fixture(scope="module")
def fleet(server):
    database = Fleet(server.database_url)
    yield database
    database.engine.dispose()


def thread_niceness(pid: int) -> dict[int, int]:
    """The niceness of each thread of a process (field 19 of /proc/<pid>/task/<tid>/stat)."""
    found = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            found[int(task.name)] = int((task / "stat").read_text().rsplit(")", 1)[1].split()[16])
        except (FileNotFoundError, ProcessLookupError):  # a thread that ended meanwhile
            pass
    return found


def wait_until(condition, timeout: float, what: str, every: float = 0.05) -> float:
    """Poll until ``condition()`` holds; returns the seconds it took."""
    started = time.monotonic()
    while not condition():
        assert time.monotonic() - started < timeout, f"timed out after {timeout} s waiting for {what}"
        time.sleep(every)
    return time.monotonic() - started


def held_by(fleet: Fleet, worker_id: str) -> set[int]:
    return {device for device, (owner, _epoch) in fleet.owners().items() if owner == worker_id}


async def stream(server, device_id: int, token: str, frames, per_second: float) -> IngestClient:
    client = IngestClient(server.ws_url(device_id), token)
    await client.connect()
    for start in range(0, len(frames), BATCH):
        await client.send(frames[start:start + BATCH])
        await asyncio.sleep(BATCH / per_second)
    await client.wait_acked(frames[-1].seq, timeout=60)
    await client.close()
    return client


def test_sigkill_fails_over_within_15_s_and_sigterm_hands_over_within_5_s_all_bit_identical(
        server, fleet, mpl_session, tmp_path):
    devices = [server.create_device() for _ in range(N_DEVICES)]
    ids = [device["id"] for device, _token in devices]
    frames = mpl_session.frames(0, N_FRAMES)
    expected_log = {frame.seq: np.asarray(frame.values, dtype="<f8").tobytes() for frame in frames}
    reference = reference_run(devices[0][0], frames)  # same sensors, profile and readings for every device
    first, second = (WorkerProcess(server.database_url, tmp_path, name).start() for name in ("1", "2"))
    third = WorkerProcess(server.database_url, tmp_path, "3")
    measured = {}
    try:
        # Balanced: two devices each (one may take all at first and hand two back).
        wait_until(lambda: {first.pid, second.pid} <= set(fleet.worker_ids()), START_S, "both workers to start")
        ids_of = fleet.worker_ids()
        wait_until(lambda: len(held_by(fleet, ids_of[first.pid])) == len(held_by(fleet, ids_of[second.pid])) == 2,
                   30, f"2 devices per worker: {fleet.owners()}")
        victims = sorted(held_by(fleet, ids_of[first.pid]))

        async def scenario():
            streams = [asyncio.create_task(stream(server, device["id"], token, frames, FRAMES_PER_SECOND))
                       for device, token in devices]
            # Under load: kill once every device has a checkpoint and is well into the stream.
            await asyncio.to_thread(wait_until, lambda: all(
                fleet.checkpoints(device_id) and fleet.top_prediction(device_id) >= 150 for device_id in ids),
                60, "a checkpoint and 150 readings learned on every device")
            first.signal(signal.SIGKILL)
            killed_at = time.monotonic()
            first.process.wait(10)
            top_at_kill = {device_id: fleet.top_prediction(device_id) for device_id in victims}
            # Learning again: a prediction past anything the dead worker wrote, under the other's lease.
            await asyncio.to_thread(wait_until, lambda: all(
                fleet.owners()[device_id][0] == ids_of[second.pid]
                and fleet.top_prediction(device_id) > top_at_kill[device_id] for device_id in victims),
                30, "the killed worker's devices to learn again on the other worker")
            measured["failover_s"] = time.monotonic() - killed_at
            measured["unlearned_at_kill"] = {device_id: N_FRAMES - 1 - top for device_id, top in top_at_kill.items()}
            return await asyncio.gather(*streams)

        clients = run(scenario())
        assert measured["unlearned_at_kill"] and all(n > 0 for n in measured["unlearned_at_kill"].values()), \
            "the stream should still be running at the failover"
        assert measured["failover_s"] < 15, measured
        for client in clients:
            assert client.stats.errors == [] and client.acked_seq == frames[-1].seq
        # 0 acknowledged readings lost (the server stores; workers only read).
        for device_id in ids:
            assert fleet.log(device_id) == expected_log, device_id

        # A worker joins: the survivor hands two devices back (final checkpoint, release).
        third.start()
        wait_until(lambda: third.pid in fleet.worker_ids(), START_S, "the third worker to start")
        ids_of = fleet.worker_ids()
        wait_until(lambda: len(held_by(fleet, ids_of[third.pid])) == 2, 30, f"rebalance: {fleet.owners()}")
        held_by_second = held_by(fleet, ids_of[second.pid])
        assert len(held_by_second) == 2

        wait_until(lambda: all(fleet.top_prediction(device_id) == frames[-1].seq for device_id in held_by_second),
                   60, "the second worker to learn its devices to the end")
        # SIGTERM: the second worker's devices are released (after final checkpoints) in < 5 s.
        second.signal(signal.SIGTERM)
        sent = time.monotonic()
        wait_until(lambda: not held_by(fleet, ids_of[second.pid]), 10, "the SIGTERMed worker to release its leases",
                   every=0.02)
        measured["sigterm_handover_s"] = time.monotonic() - sent
        second.process.wait(10)
        measured["sigterm_exit_s"] = time.monotonic() - sent
        assert second.process.returncode == 0, second.log()[-3000:]
        assert measured["sigterm_handover_s"] < 5, measured
        for device_id in held_by_second:  # its final checkpoints cover all it learned (not the last 100-step one)
            assert fleet.checkpoints(device_id)[-1][1] == frames[-1].seq, fleet.checkpoints(device_id)
        wait_until(lambda: len(held_by(fleet, ids_of[third.pid])) == N_DEVICES, 30, "the third to take all")
        wait_until(lambda: all(fleet.top_prediction(device_id) == frames[-1].seq for device_id in ids), 60,
                   "every device learned to the end")
        third.signal(signal.SIGTERM)
        third.process.wait(10)
        assert third.process.returncode == 0, third.log()[-3000:]
    finally:
        for worker in (first, second, third):
            worker.stop()
    print(f"\nfleet failover ({server.database_url.split(':')[0]}): {measured}")

    # Every model is the uninterrupted run's, and so is every prediction stored for it.
    digest = reference.digest()
    expected_predictions = {seq: values.astype("<f8").tobytes() for seq, values in reference.predictions.items()}
    for device_id in ids:
        checkpoints = fleet.checkpoints(device_id)
        assert checkpoints[-1][1:] == (frames[-1].seq, digest), (device_id, checkpoints)
        assert fleet.predictions(device_id) == expected_predictions, device_id
    logs = first.log() + second.log() + third.log()
    assert "write refused" not in logs, "no worker here should have been fenced"


def settled(read, quiet_s: float, timeout: float):
    """``read()`` once two reads ``quiet_s`` apart agree (nothing is being written any more)."""
    deadline = time.monotonic() + timeout
    previous = read()
    while True:
        time.sleep(quiet_s)
        current = read()
        if current == previous:
            return current
        if time.monotonic() > deadline:
            pytest.fail(f"the writes did not settle within {timeout} s")
        previous = current


def test_a_paused_worker_whose_lease_was_taken_has_every_write_refused(server, fleet, mpl_session, tmp_path):
    with server.http() as http:  # every other device goes (with its lease): one device, no rebalancing
        listed = http.get("/api/devices")
        assert listed.status_code == 200, listed.text
        for listed_device in listed.json():
            assert http.delete(f"/api/devices/{listed_device['id']}").status_code == 204
    device, token = server.create_device()
    device_id = device["id"]
    frames = mpl_session.frames(0, 400)
    paused = WorkerProcess(server.database_url, tmp_path, "paused").start()
    other = WorkerProcess(server.database_url, tmp_path, "other")
    measured = {}
    try:
        wait_until(lambda: paused.pid in fleet.worker_ids(), START_S, "the worker to start")
        paused_id = fleet.worker_ids()[paused.pid]
        wait_until(lambda: fleet.owners().get(device_id, (None, 0))[0] == paused_id, 30, "the worker to claim")
        first_epoch = fleet.owners()[device_id][1]
        run(stream(server, device_id, token, frames[:200], 1000.0))
        wait_until(lambda: fleet.top_prediction(device_id) == 199, 60, "the first 200 readings learned")
        for _attempt in range(20):  # pause it outside any write (SQLite: it would hold the lock)
            paused.signal(signal.SIGSTOP)
            time.sleep(0.05)
            if fleet.is_writable():
                break
            paused.signal(signal.SIGCONT)
            time.sleep(0.2)
        else:
            pytest.fail("the worker was always inside a write when paused")
        stopped = time.monotonic()
        other.start()
        run(stream(server, device_id, token, frames[200:], 1000.0))
        wait_until(lambda: fleet.owners()[device_id][0] not in (None, paused_id), 30, "the takeover")
        measured["takeover_s"] = time.monotonic() - stopped
        other_id, epoch = fleet.owners()[device_id]
        assert epoch == first_epoch + 1
        wait_until(lambda: fleet.top_prediction(device_id) == frames[-1].seq, 60, "the new owner to learn all")
        # The new owner's writes after its last predictions (a checkpoint that fell due with them
        # lands after their commit) are its own: "before" is what it wrote once it went quiet.
        before = settled(lambda: (fleet.predictions(device_id), fleet.checkpoints(device_id),
                                  fleet.alerts(device_id)), quiet_s=1.0, timeout=30)

        paused.signal(signal.SIGCONT)
        resumed = time.monotonic()
        # It wakes with 200 readings to learn: it learns a chunk, and its write is refused.
        wait_until(lambda: f"device {device_id}: write refused" in paused.log(), 15, "the refused write")
        measured["refused_after_sigcont_s"] = time.monotonic() - resumed
        wait_until(lambda: "lost the lease" in paused.log(), 15, "the worker to see its lease lost")
        time.sleep(1.5)  # a few more polls of the resumed worker: still nothing written
        assert (fleet.predictions(device_id), fleet.checkpoints(device_id), fleet.alerts(device_id)) == before
        assert fleet.owners()[device_id] == (other_id, epoch)

        other.signal(signal.SIGTERM)
        other.process.wait(10)
        paused.signal(signal.SIGTERM)
        paused.process.wait(10)
        assert (other.process.returncode, paused.process.returncode) == (0, 0)
    finally:
        paused.stop()
        other.stop()
    print(f"\nfleet fencing ({server.database_url.split(':')[0]}): {measured}")
    reference = reference_run(device, frames)
    assert fleet.checkpoints(device_id)[-1][1:] == (frames[-1].seq, reference.digest())
    assert fleet.predictions(device_id) == {seq: values.astype("<f8").tobytes()
                                            for seq, values in reference.predictions.items()}
    assert "write refused" not in other.log()


def test_a_worker_takes_the_niceness_it_is_given_on_every_thread(server, fleet, tmp_path):
    """HORDEWATCH_WORKER_NICENESS: every thread of a worker (learners, derived writer, lease polls,
    LISTEN) runs at that niceness, or at the one it was started with if that is higher."""
    device, _token = server.create_device()
    worker = WorkerProcess(server.database_url, tmp_path, "nice")
    worker.env["HORDEWATCH_WORKER_NICENESS"] = "7"
    worker.start()
    try:
        wait_until(lambda: worker.pid in fleet.worker_ids(), START_S, "the worker to heartbeat")
        ids_of = fleet.worker_ids()
        wait_until(lambda: device["id"] in held_by(fleet, ids_of[worker.pid]), 30, "the worker to lease the device")
        # the lease is written before the learner's thread starts
        wait_until(lambda: len(thread_niceness(worker.pid)) > 1, 30, "the device's learner thread to start")
        found = thread_niceness(worker.pid)
        assert set(found.values()) == {max(os.getpriority(os.PRIO_PROCESS, 0), 7)}, found
    finally:
        worker.stop()
    # 'auto' (the default): a worker of its own keeps the niceness it was started with (serve's local
    # workers are given one: tests/test_local_workers.py)
    assert Settings().worker_niceness == "auto"
    plain = WorkerProcess(server.database_url, tmp_path, "plain")
    plain.env.pop("HORDEWATCH_WORKER_NICENESS", None)
    plain.start()
    try:
        wait_until(lambda: plain.pid in fleet.worker_ids(), START_S, "the plain worker to heartbeat")
        assert set(thread_niceness(plain.pid).values()) == {os.getpriority(os.PRIO_PROCESS, 0)}
    finally:
        plain.stop()


def test_a_worker_freezes_its_start_up_objects(server, fleet, tmp_path):
    """A worker freezes what start-up left alive (app.ops.collector): its start line says how many
    objects every full collection no longer walks (over 200,000 here). The server's: test_cli_serve.py."""
    worker = WorkerProcess(server.database_url, tmp_path, "frozen").start()
    try:
        wait_until(lambda: worker.pid in fleet.worker_ids(), START_S, "the worker to heartbeat")
        wait_until(lambda: "start-up objects frozen" in worker.log(), 30, "the worker's start line")
    finally:
        worker.stop()
    assert int(re.search(r"\((\d+) start-up objects frozen", worker.log()).group(1)) > 100_000


def test_a_worker_stops_cleanly_however_many_sigterms_arrive_and_on_whichever_thread(server, fleet, tmp_path):
    """The supervisor's SIGTERM and the kernel's (PR_SET_PDEATHSIG, when the thread that started a
    local worker ends) can come a moment apart. A handler that set an Event deadlocked when the
    second one ran inside the first, which held that Event's lock: the worker never stopped
    (seen in tests/test_local_workers.py: 2 of 18 runs under load; here the burst deadlocked the
    worker before the handler took no lock). Here: a burst of SIGTERMs, and
    one given to a thread other than the main one (the handler runs on the main thread, which must
    wake from its sleep at once)."""
    device, _token = server.create_device()
    for burst in (True, False):
        worker = WorkerProcess(server.database_url, tmp_path, f"burst-{burst}").start()
        try:
            wait_until(lambda: worker.pid in fleet.worker_ids(), START_S, "the worker to heartbeat")
            worker_id = fleet.worker_ids()[worker.pid]
            wait_until(lambda: device["id"] in held_by(fleet, worker_id), 30, "the worker to lease the device")
            if burst:  # as fast as they can be sent for half a second: each handler is run into by the next
                until = time.monotonic() + 0.5
                while time.monotonic() < until:
                    os.kill(worker.pid, signal.SIGTERM)
            else:  # the lease row is written before the learner's thread starts
                wait_until(lambda: len(thread_niceness(worker.pid)) > 1, 30, "the device's learner thread to start")
                other = sorted(tid for tid in thread_niceness(worker.pid) if tid != worker.pid)[0]
                tgkill = {"x86_64": 234, "aarch64": 131}[os.uname().machine]
                libc = __import__("ctypes").CDLL(None, use_errno=True)
                assert libc.syscall(tgkill, worker.pid, other, signal.SIGTERM) == 0
            started = time.monotonic()
            assert worker.process.wait(15) == 0, worker.log()[-3000:]
            assert time.monotonic() - started < 6  # the final checkpoint within worker_stop_seconds (4)
            assert worker.pid not in fleet.worker_ids()  # it said goodbye
            assert device["id"] not in held_by(fleet, worker_id)  # and released the lease
        finally:
            worker.stop()


def test_the_worker_niceness_setting_is_bounded():
    """0 to 19, the range of a Linux niceness a process may take without privileges."""
    import pydantic

    for refused in (-1, 20, "high"):
        with pytest.raises(pydantic.ValidationError, match="worker_niceness"):
            Settings(worker_niceness=refused)
    assert Settings(worker_niceness=19).worker_niceness == 19
    assert Settings(worker_niceness="auto").worker_niceness == "auto"
