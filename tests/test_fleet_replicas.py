"""Two ``hordewatch serve`` replicas (HORDEWATCH_LEARNERS=external) on one Postgres database and a
``hordewatch worker``: one device streams over the real WebSocket, reconnecting alternately to
the two servers mid-stream, resending readings it already sent (as a device that did not see
their ack does). Every acknowledged seq is stored exactly once, nothing acknowledged is lost,
the resends are answered as duplicates (an ack with ``new`` counting only the readings not yet
stored), each hello names the true top of the log, and the worker learns every reading.

Postgres only (several servers on one database is what it is for). Never skipped: an
unreachable Postgres fails the test.

And, on SQLite and Postgres: a server without learners (external) reads the device's model,
status and baseline status from what the worker stored (``learned_by`` "worker": the newest
checkpoint's seq, steps and digest, the learned seq, the lag, the lease's holder), and
hands the requests that need the live learner (a checkpoint now, a baseline reset) to the worker.

The measured figures are printed (``pytest -s``)."""

from __future__ import annotations

import asyncio
import json
import signal
import time

import numpy as np
import pytest
from sqlalchemy import create_engine, func, select
from websockets.asyncio.client import connect

from app.ingest.models import Reading
from app.monitoring.models import Prediction
from conftest import ServerProcess, fresh_postgres_database, reference_run, run, stream_frames
from test_fleet_workers import FLEET, START_S, WorkerProcess, wait_until

EXTERNAL = {"HORDEWATCH_LEARNERS": "external", **FLEET}
N_FRAMES = 600
BATCH = 5


@pytest.fixture(scope="module")
def postgres_url():
    """A fresh Postgres database for this module (dropped afterwards); fails if Postgres is away."""
    with fresh_postgres_database("fleet_replicas") as url:
        yield url


@pytest.fixture(scope="module")
def replicas(postgres_url, tmp_path_factory):
    """Two servers and one worker on the one database: (server A, server B, worker)."""
    first = ServerProcess(postgres_url, tmp_path_factory.mktemp("serve-a"), EXTERNAL)
    first.start()  # migrates the database; the second finds it at head
    second = ServerProcess(postgres_url, tmp_path_factory.mktemp("serve-b"), EXTERNAL)
    worker = WorkerProcess(postgres_url, tmp_path_factory.mktemp("worker"), "replicas")
    try:
        worker.start()
        second.start()
        yield first, second, worker
    finally:
        worker.stop()
        second.stop()
        first.stop()


class Device:
    """A device's side of the protocol, one message in flight at a time (or several, unread, then cut)."""

    def __init__(self, device_id: int, token: str, frames, top_of_log):
        self.device_id, self.token, self.frames, self.top_of_log = device_id, token, frames, top_of_log
        self.acked_seq = -1  # the last seq this device saw acknowledged
        self.acks: list[dict] = []  # every answer read: (server, first seq, last seq, the answer)
        self.hellos: list[tuple[str, int | None, int | None]] = []  # (server, hello's top, the log's top)

    def message(self, start: int, stop: int) -> str:
        return json.dumps({"frames": [frame.as_json() for frame in self.frames[start:stop]]})

    async def exchange(self, socket, name: str, start: int, stop: int) -> dict:
        """Send frames[start:stop] as one message and read its answer; ``expected_new``: how many
        of its frames the log did not hold when it was sent."""
        top = await asyncio.to_thread(self.top_of_log)
        await socket.send(self.message(start, stop))
        answer = json.loads(await asyncio.wait_for(socket.recv(), 30))
        expected_new = sum(1 for seq in range(start, stop) if top is None or seq > top)
        self.acks.append({"server": name, "first": start, "last": stop - 1, "expected_new": expected_new, **answer})
        if answer.get("type") == "ack":
            self.acked_seq = max(self.acked_seq, answer["seq"])
        return answer

    def connect(self, server: ServerProcess):
        return connect(server.ws_url(self.device_id), additional_headers={"Authorization": f"Bearer {self.token}"},
                       open_timeout=10, ping_interval=None, max_size=None)

    async def session(self, server: ServerProcess, name: str, resend: int, new_messages: int,
                      cut_with: int) -> None:
        """Connect; resend the last ``resend`` acknowledged readings, then one message straddling
        the acknowledged top; send ``new_messages`` more waiting for each ack; then fire
        ``cut_with`` messages without reading their acks and drop the connection."""
        async with self.connect(server) as socket:
            hello = json.loads(await socket.recv())
            assert hello["type"] == "hello", hello
            self.hellos.append((name, hello["last_stored_seq"], await asyncio.to_thread(self.top_of_log)))

            async def exchange(start: int, stop: int) -> dict:
                return await self.exchange(socket, name, start, stop)

            top = self.acked_seq
            if resend and top >= 0:
                await exchange(max(0, top + 1 - resend), top + 1)  # all stored: a duplicate
                await exchange(max(0, top - 2), min(len(self.frames), top + 4))  # 3 stored + 3 new
            start = self.acked_seq + 1
            for _ in range(new_messages):
                if start >= len(self.frames):
                    break
                await exchange(start, min(len(self.frames), start + BATCH))
                start = self.acked_seq + 1
            fired = None
            for _ in range(cut_with):  # stored, but their acks never read
                if start >= len(self.frames):
                    break
                fired = min(len(self.frames), start + BATCH) - 1
                await socket.send(self.message(start, fired + 1))
                start = fired + 1
        if fired is not None:
            # The server stores some of what was fired (those it read before the close): wait
            # until the log's top stays put, so that the next hello is compared with a still log.
            await asyncio.to_thread(wait_until, lambda: _still(self.top_of_log), 10, "the log's top to settle")


def _still(top_of_log) -> bool:
    before = top_of_log()
    time.sleep(0.3)
    return top_of_log() == before


def test_a_device_alternating_between_two_servers_is_stored_once_and_learned(replicas, mpl_session):
    first, second, worker = replicas
    device, token = first.create_device()
    device_id = device["id"]
    frames = mpl_session.frames(0, N_FRAMES)
    expected = {frame.seq: np.asarray(frame.values, dtype="<f8").tobytes() for frame in frames}
    engine = create_engine(first.database_url)

    def top_of_log():
        with engine.connect() as connection:
            return connection.scalar(select(func.max(Reading.seq)).where(Reading.device_id == device_id))

    def top_prediction():
        with engine.connect() as connection:
            return connection.scalar(select(func.coalesce(func.max(Prediction.seq), -1))
                                     .where(Prediction.device_id == device_id))

    client = Device(device_id, token, frames, top_of_log)
    servers = [(first, "A"), (second, "B")]
    started = time.monotonic()
    measured = {}

    async def scenario():
        session_index = 0
        while client.acked_seq < N_FRAMES - 1:
            server, name = servers[session_index % 2]
            if session_index == 4:
                # A socket left open on A (as a device's half-open one is) while the device streams
                # to B: A's top of the log is then behind. A message over both sides of B's top,
                # on the old socket, is refused by the log's key and sorted again: 5 resent, 3 new.
                async with client.connect(first) as stale:
                    json.loads(await stale.recv())
                    await client.session(second, "B", resend=7, new_messages=6, cut_with=0)
                    top = client.acked_seq
                    answer = await client.exchange(stale, "A (stale socket)", top - 4, top + 4)
                    assert answer.get("type") == "ack" and answer["new"] == 3, answer
                    measured["stale_socket_answer"] = answer
            # Every other session ends cut with readings in flight; every one after the first resends.
            await client.session(server, name, resend=7 if session_index else 0,
                                 new_messages=10 + 3 * (session_index % 3), cut_with=3 if session_index % 2 else 0)
            session_index += 1
            assert session_index < 60, "the device never got to the end"
        return session_index

    try:
        sessions = run(scenario())
        streamed_s = time.monotonic() - started
        errors = [answer for answer in client.acks if answer["type"] != "ack"]
        assert errors == [], errors[:5]
        assert sessions >= 6 and {name for name, _, _ in client.hellos} == {"A", "B"}
        # Each hello named the true top of the log (the other server's readings included).
        assert [hello for hello in client.hellos if hello[1] != hello[2]] == [], client.hellos
        # Duplicates answered as duplicates: each ack's `new` counts exactly the readings the log
        # did not hold when it was sent (the others are resends: acknowledged, not stored again).
        assert [answer for answer in client.acks if answer["new"] != answer["expected_new"]] == []
        whole_resends = [answer for answer in client.acks if answer["expected_new"] == 0]
        partial_resends = [answer for answer in client.acks
                           if 0 < answer["expected_new"] < answer["last"] - answer["first"] + 1]
        assert len(whole_resends) >= 5 and len(partial_resends) >= 5, client.acks
        # A message's new readings are its last `new` ones: no seq is ever counted new twice.
        counted = [seq for answer in client.acks for seq in range(answer["seq"] - answer["new"] + 1, answer["seq"] + 1)]
        assert len(counted) == len(set(counted)), sorted(seq for seq in set(counted) if counted.count(seq) > 1)
        # Every acknowledged seq stored exactly once, with the values sent; nothing lost.
        with engine.connect() as connection:
            stored = connection.execute(select(Reading.seq, Reading.values)
                                        .where(Reading.device_id == device_id).order_by(Reading.seq)).all()
        assert [seq for seq, _ in stored] == list(range(N_FRAMES))
        assert dict(stored) == expected
        for server in (first, second):  # and so says each server's REST view
            with server.http() as http:
                page = http.get(f"/api/devices/{device_id}/readings", params={"limit": 1000}).json()
            assert page["seq"] == list(range(N_FRAMES)) and page["next_after_seq"] is None
        # The worker learns every reading (one prediction per reading, the last one's included).
        learned_s = wait_until(lambda: top_prediction() == N_FRAMES - 1, 60, "the worker to learn every reading")
        # Learned once each, in seq order: every stored prediction is an uninterrupted run's.
        with engine.connect() as connection:
            predictions = dict(connection.execute(select(Prediction.seq, Prediction.values)
                                                  .where(Prediction.device_id == device_id)).all())
        assert predictions == {seq: values.astype("<f8").tobytes()
                               for seq, values in reference_run(device, frames).predictions.items()}
        # Either server reads the worker's progress from the database: the same answer from both.
        models = [server.wait_learned(device_id, N_FRAMES - 1, timeout=30) for server in (first, second)]
        for model in models:
            assert model["learned_by"] == "worker" and model["learned_seq"] == N_FRAMES - 1, model
            assert model["last_stored_seq"] == N_FRAMES - 1 and model["lag_readings"] == 0, model
    finally:
        engine.dispose()
    print(f"\nreplicas: {sessions} sessions alternating A/B, {len(client.acks)} acks ({len(whole_resends)} of "
          f"resends only, {len(partial_resends)} of resent and new readings), streamed in {streamed_s:.1f} s, "
          f"learned to the end {learned_s:.1f} s later; on a stale socket: {measured['stale_socket_answer']}")


# ------------------------------------------------------------------ a stateless server reads
@pytest.fixture(scope="module")
def server_env():
    return dict(EXTERNAL)


def test_a_server_without_learners_reads_the_model_from_what_the_worker_stored(server, mpl_session, tmp_path):
    device, token = server.create_device()
    device_id = device["id"]
    frames = mpl_session.frames(0, 300)
    with server.http() as http:
        def model() -> dict:
            response = http.get(f"/api/devices/{device_id}/model")
            assert response.status_code == 200, response.text
            return response.json()

        def status() -> dict:
            response = http.get(f"/api/devices/{device_id}")
            assert response.status_code == 200, response.text
            return response.json()["status"]

        # No worker yet: nothing learned, nobody holds the lease.
        before = model()
        assert (before["learned_by"], before["learned_seq"], before["learner_state"], before["state_sha256"],
                before["checkpoint"], before["worker_id"], before["lag_readings"]) == \
            ("worker", None, "unassigned", None, None, None, 0), before
        stream_frames(server, device_id, token, frames)
        waiting = model()
        assert waiting["last_stored_seq"] == 299 and waiting["lag_readings"] == 300, waiting
        assert waiting["lag_seconds"] > 0, waiting
        assert status()["learned_by"] == "worker" and status()["lag_readings"] == 300

        worker = WorkerProcess(server.database_url, tmp_path, "reads").start()
        try:
            wait_until(lambda: model()["learned_seq"] == 299 and model()["worker_id"] is not None, START_S,
                       "the worker to learn every reading")
            learning = model()
            assert learning["learner_state"] == "learning" and learning["lag_readings"] == 0, learning
            assert learning["lag_seconds"] == 0 and learning["lease_epoch"] >= 1, learning
            assert f"-{worker.pid}-" in learning["worker_id"], learning  # ids: <host>-<pid>-<random>
            newest = http.get(f"/api/devices/{device_id}/checkpoints").json()[0]
            assert learning["checkpoint"] == newest, (learning, newest)
            assert (learning["state_seq"], learning["steps"], learning["state_sha256"]) == \
                (newest["seq"], newest["steps"], newest["state_sha256"])
            device_status = status()
            assert (device_status["learned_by"], device_status["learned_seq"], device_status["learner_state"],
                    device_status["worker_id"]) == ("worker", 299, "learning", learning["worker_id"]), device_status

            # Requests that need the live learner are run by the worker (tests/test_fleet_requests.py):
            # a checkpoint now is the model the worker learned, a reset answers the live status.
            checkpoint = http.post(f"/api/devices/{device_id}/checkpoints")
            assert checkpoint.status_code == 201, checkpoint.text
            assert checkpoint.json()["seq"] == 299, checkpoint.text
            assert checkpoint.json()["state_sha256"] == reference_run(device, frames).digest(), checkpoint.text
            reset = http.delete(f"/api/devices/{device_id}/baseline")
            assert reset.status_code == 200 and reset.json()["state"] == "warming up", reset.text
            assert reset.json()["detectors"] is not None, reset.text  # the live learner's answer, not the stored one
            baseline = http.get(f"/api/devices/{device_id}/baseline-status")
            assert baseline.status_code == 200, baseline.text
            assert baseline.json()["state"] in ("warming up", "active")
            assert baseline.json()["steps"] == checkpoint.json()["steps"]  # the newest checkpoint's: the one asked for

            # SIGTERM: the final checkpoint covers every reading; its digest is the uninterrupted run's.
            worker.signal(signal.SIGTERM)
            worker.process.wait(20)
        finally:
            worker.stop()
        after = model()
        assert (after["learner_state"], after["worker_id"], after["learned_seq"], after["state_seq"]) == \
            ("unassigned", None, 299, 299), after
        assert after["state_sha256"] == reference_run(device, frames).digest()
        assert status()["learner_state"] == "unassigned"
