"""Faults while a device streams: Postgres restarted, SIGKILL at random moments (10 per
database, 20 in the suite), SIGTERM. Acknowledged readings are never lost and the Horde
ends bit-identical to an uninterrupted run. Long versions: `python bench/chaos.py`."""

from __future__ import annotations

import asyncio
import os
import random
import signal
import subprocess
import time
import uuid
from pathlib import Path

import httpx
import psycopg
import pytest
from sqlalchemy.engine import make_url
from websockets.exceptions import ConnectionClosed, InvalidStatus

from app.ingest.client import IngestClient
from conftest import ServerProcess, _postgres_admin_url, reference_run, run
from test_crash_recovery import _send_all, log_contents, newest_checkpoint_seq

KILLS_PER_DATABASE = int(os.environ.get("HORDEWATCH_CHAOS_KILLS", "10"))
N_FRAMES = 600


async def _reconnect(client: IngestClient, timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return await client.connect()
        except (OSError, InvalidStatus, ConnectionClosed, asyncio.TimeoutError):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)


def test_sigkill_at_random_moments_loses_nothing_acknowledged(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, N_FRAMES)
    expected = {frame.seq: frame.values for frame in frames}
    rng = random.Random(7)
    thresholds = sorted(rng.sample(range(20, N_FRAMES - 20), KILLS_PER_DATABASE))

    async def scenario():
        client = IngestClient(server.ws_url(device["id"]), token)
        await client.connect()
        position, kills = 0, []
        for threshold in thresholds:
            sending = asyncio.create_task(_send_all(client, frames, position))
            while (client.acked_seq or -1) < threshold and not sending.done():
                await asyncio.sleep(0.001)
            await asyncio.sleep(rng.uniform(0, 0.05))  # a random moment: mid-commit, mid-learn...
            acked_at_kill = client.acked_seq
            await asyncio.to_thread(server.kill)
            position = await sending
            stored = await asyncio.to_thread(log_contents, server.database_url, device["id"])
            lost = [seq for seq in range(acked_at_kill + 1) if seq not in stored]
            kills.append({"acked": acked_at_kill, "lost": lost})
            await asyncio.to_thread(server.start)
            await _reconnect(client)
            await client.resend_unacked()
        await _send_all(client, frames, position)
        await client.wait_acked(frames[-1].seq, timeout=60)
        await client.close()
        return client, kills

    client, kills = run(scenario())
    assert len(kills) == KILLS_PER_DATABASE
    assert [kill["lost"] for kill in kills] == [[]] * KILLS_PER_DATABASE, kills
    assert client.stats.errors == []
    stored = log_contents(server.database_url, device["id"])
    assert sorted(stored) == list(expected)
    model = server.wait_learned(device["id"], frames[-1].seq)
    assert model["steps"] == N_FRAMES - 1
    assert model["state_sha256"] == reference_run(device, frames).digest()
    print(f"sigkill: {len(kills)} kills survived, 0 acknowledged readings lost")


# Both ways a learner commits its derived rows: in a transaction of its own, and gathered with the
# other learners' by the process's derived writer (app.learning.derived).
@pytest.mark.parametrize("derived_gather_seconds", ["0", "0.1"], ids=["own-commits", "group-commits"])
def test_sigterm_finishes_acknowledges_checkpoints_and_exits_in_bounded_time(database_url, tmp_path, mpl_session,
                                                                            derived_gather_seconds):
    server = ServerProcess(database_url, tmp_path / "data",
                           {"HORDEWATCH_DERIVED_GATHER_SECONDS": derived_gather_seconds})
    server.start()
    try:
        device, token = server.create_device()
        frames = mpl_session.frames(0, 400)

        async def scenario():
            client = IngestClient(server.ws_url(device["id"]), token)
            await client.connect()
            sending = asyncio.create_task(_send_all(client, frames, 0))
            while (client.acked_seq or -1) < 150:
                await asyncio.sleep(0.001)
            started = time.monotonic()
            server.process.send_signal(signal.SIGTERM)
            # It stops accepting: once a new connection is refused, none is accepted again.
            refused = accepted_after_refusal = False
            while server.process.poll() is None:
                try:
                    probe = IngestClient(server.ws_url(device["id"]), token)
                    await probe.connect()
                    await probe.close()
                    accepted_after_refusal |= refused
                except Exception:
                    refused = True
                await asyncio.sleep(0.02)
            assert not accepted_after_refusal
            returncode = await asyncio.to_thread(server.process.wait, 60)
            stop_seconds = time.monotonic() - started
            sending.cancel()
            await asyncio.gather(sending, return_exceptions=True)
            await client.close()
            return client, stop_seconds, refused, returncode

        client, stop_seconds, refused, returncode = run(scenario())
        print(f"sigterm: exited in {stop_seconds:.3f} s (code {returncode})")
        # uvicorn re-raises the signal once its shutdown (and the app's) is complete.
        assert returncode in (0, -signal.SIGTERM)
        assert refused, "a new connection should be refused once SIGTERM came"
        assert client.stats.errors == []
        stored = log_contents(server.database_url, device["id"])
        # Everything stored was acknowledged (the ack of a message being stored was still sent),
        # and everything acknowledged is stored.
        assert max(stored) == client.acked_seq
        assert sorted(stored) == list(range(client.acked_seq + 1))
        checkpoint_seq = newest_checkpoint_seq(server.database_url, device["id"])
        assert checkpoint_seq == client.acked_seq, f"final checkpoint at seq {checkpoint_seq}, acknowledged {client.acked_seq}"
        # Restart from that checkpoint: the same Horde as an uninterrupted run.
        server.start()
        resent = frames[:client.acked_seq + 1]
        assert server.wait_learned(device["id"], client.acked_seq)["state_sha256"] == reference_run(device, resent).digest()
        assert stop_seconds < 60  # bounded: the drain (10 s) plus uvicorn's graceful timeout (30 s)
    finally:
        server.stop()


def _pg_cluster() -> str:
    return sorted(os.listdir("/etc/postgresql"))[0]


def _pg_ctl(action: str) -> None:
    subprocess.run(["pg_ctlcluster", "--skip-systemctl-redirect", _pg_cluster(), "main", action],
                   check=True, capture_output=True, timeout=120)


def _wait_postgres(up: bool, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready = subprocess.run(["pg_isready", "-h", "127.0.0.1", "-p", "5432", "-q"]).returncode == 0
        if ready == up:
            return
        time.sleep(0.2)
    raise AssertionError(f"postgres did not become {'ready' if up else 'unavailable'}")


@pytest.fixture()
def postgres_only_url():
    admin_url = make_url(_postgres_admin_url())
    name = f"hw_pgrestart_{uuid.uuid4().hex[:8]}"
    libpq = admin_url.set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(libpq, autocommit=True, connect_timeout=10) as connection:
        connection.execute(f'CREATE DATABASE "{name}"')
    yield admin_url.set(database=name).render_as_string(hide_password=False)
    _wait_postgres(True)
    with psycopg.connect(libpq, autocommit=True, connect_timeout=10) as connection:
        connection.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.mark.serial  # stops the shared PostgreSQL server: alone, after the other tests
def test_postgres_restart_while_streaming_refuses_without_ack_then_continues(postgres_only_url, tmp_path, mpl_session):
    server = ServerProcess(postgres_only_url, tmp_path / "data")
    server.start()
    try:
        device, token = server.create_device()
        frames = mpl_session.frames(0, 300)

        async def scenario():
            client = IngestClient(server.ws_url(device["id"]), token)
            await client.connect()
            position = 0
            while (client.acked_seq or -1) < 100:
                await client.send(frames[position:position + 5])
                position += 5
                await asyncio.sleep(0.01)
            await asyncio.to_thread(_pg_ctl, "stop")
            not_ready = await asyncio.to_thread(httpx.get, f"{server.base_url}/ready", timeout=30)
            assert not_ready.status_code == 503 and "database unreachable" in not_ready.json()["detail"]
            during = []
            for _ in range(5):  # while it is down: refused (storage_unavailable), never acknowledged
                await client.send(frames[position:position + 5])
                position += 5
                await asyncio.sleep(0.2)
            errors_while_down = list(client.stats.errors)
            acked_while_down = client.acked_seq
            await asyncio.to_thread(_pg_ctl, "start")
            await asyncio.to_thread(_wait_postgres, True)
            # The device resends what was refused, then streams on.
            deadline = time.monotonic() + 60
            while client.unacked_frames() and time.monotonic() < deadline:
                if not client.connected:
                    await _reconnect(client)
                await client.resend_unacked()
                await asyncio.sleep(0.5)
            await _send_all(client, frames, position)
            await client.wait_acked(frames[-1].seq, timeout=60)
            await client.close()
            return client, errors_while_down, acked_while_down

        client, errors_while_down, acked_while_down = run(scenario())
        assert errors_while_down and {e["code"] for e in errors_while_down} == {"storage_unavailable"}
        stored = log_contents(postgres_only_url, device["id"])
        assert sorted(stored) == [frame.seq for frame in frames]
        model = server.wait_learned(device["id"], frames[-1].seq, timeout=120)
        assert model["state_sha256"] == reference_run(device, frames).digest()
    finally:
        _pg_ctl("start") if subprocess.run(["pg_isready", "-h", "127.0.0.1", "-q"]).returncode else None
        _wait_postgres(True)
        server.stop()
