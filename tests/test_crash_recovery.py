"""kill -9 the server mid-stream, restart, resend what was not acknowledged: nothing
acknowledged is lost and the Horde ends bit-identical to an uninterrupted run."""

from __future__ import annotations

import asyncio
import time

import numpy as np
from sqlalchemy import create_engine, select
from websockets.exceptions import ConnectionClosed

from app.ingest.client import IngestClient
from app.ingest.models import Reading
from app.learning.models import Checkpoint
from conftest import ServerProcess, reference_run, run, stream_frames

N_FRAMES = 700
BATCH = 5
KILL_AFTER_ACKED = (230, 480)  # two kills: the second soon after a restart, while replaying


def log_contents(database_url: str, device_id: int) -> dict[int, bytes]:
    engine = create_engine(database_url)
    try:
        with engine.connect() as connection:
            rows = connection.execute(select(Reading.seq, Reading.values).where(Reading.device_id == device_id))
            return dict(rows.all())
    finally:
        engine.dispose()


def newest_checkpoint_seq(database_url: str, device_id: int) -> int | None:
    engine = create_engine(database_url)
    try:
        with engine.connect() as connection:
            return connection.scalar(select(Checkpoint.seq).where(Checkpoint.device_id == device_id)
                                     .order_by(Checkpoint.seq.desc()).limit(1))
    finally:
        engine.dispose()


async def _send_all(client: IngestClient, frames, start: int) -> int:
    """Send from ``start`` on, without waiting for acks; return where it stopped (a lost socket)."""
    position = start
    while position < len(frames):
        try:
            await client.send(frames[position:position + BATCH])
        except ConnectionClosed:
            return position + BATCH  # that batch is kept as unacknowledged, resent later
        position += BATCH
        await asyncio.sleep(0.01)
    return position


def test_kill_9_mid_stream_loses_nothing_acknowledged_and_ends_bit_identical(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, N_FRAMES)
    expected = {frame.seq: np.asarray(frame.values, dtype="<f8").tobytes() for frame in frames}

    async def scenario():
        client = IngestClient(server.ws_url(device["id"]), token)
        await client.connect()
        position = 0
        kills = []
        for kill_number, threshold in enumerate(KILL_AFTER_ACKED):
            sending = asyncio.create_task(_send_all(client, frames, position))
            while (client.acked_seq or 0) < threshold:
                await asyncio.sleep(0.001)
            while kill_number == 0 and await asyncio.to_thread(
                    newest_checkpoint_seq, server.database_url, device["id"]) is None:
                await asyncio.sleep(0.001)  # the first kill must find a checkpoint to restart from
            acked_at_kill = client.acked_seq
            await asyncio.to_thread(server.kill)
            position = await sending
            # Everything acknowledged before the kill is in the log, before anything is resent.
            log = await asyncio.to_thread(log_contents, server.database_url, device["id"])
            lost = [seq for seq in range(acked_at_kill + 1) if log.get(seq) != expected[seq]]
            kills.append({"acked_at_kill": acked_at_kill, "lost": lost, "unacked": len(client.unacked_frames()),
                          "checkpoint_seq": await asyncio.to_thread(newest_checkpoint_seq, server.database_url,
                                                                    device["id"])})
            await asyncio.to_thread(server.start)
            hello = await client.connect()
            assert hello["last_stored_seq"] >= acked_at_kill
            await client.resend_unacked()
        await _send_all(client, frames, position)
        await client.wait_acked(frames[-1].seq, timeout=60)
        await client.close()
        return client, kills

    client, kills = run(scenario())
    for kill in kills:
        assert kill["lost"] == [], kill
        assert kill["unacked"] > 0, "the kill should have left messages unacknowledged"
    assert kills[0]["checkpoint_seq"] is not None, "the first kill should come after a checkpoint"
    assert client.stats.errors == []
    assert log_contents(server.database_url, device["id"]) == expected
    model = server.wait_learned(device["id"], frames[-1].seq)
    assert model["steps"] == N_FRAMES - 1
    assert model["state_sha256"] == reference_run(device, frames).digest()


def test_clean_stop_checkpoints_and_restart_continues_exactly(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, 330)

    stream_frames(server, device["id"], token, frames[:170])
    server.wait_learned(device["id"], 169)
    server.stop()  # SIGTERM: a final checkpoint at the last learned reading
    assert newest_checkpoint_seq(server.database_url, device["id"]) == 169
    server.start()
    assert server.wait_learned(device["id"], 169)["state_sha256"] == reference_run(device, frames[:170]).digest()
    stream_frames(server, device["id"], token, frames[170:])
    model = server.wait_learned(device["id"], frames[-1].seq)
    assert model["state_sha256"] == reference_run(device, frames).digest()


def test_pruned_log_still_recovers_exactly(database_url, tmp_path, mpl_session):
    """Readings older than the retention window and covered by the oldest kept checkpoint are
    pruned; a kill -9 after that still restarts bit-identically from the checkpoint."""
    server = ServerProcess(database_url, tmp_path / "data", {
        "HORDEWATCH_RETENTION_SECONDS": "0.2", "HORDEWATCH_PRUNE_EVERY_SECONDS": "0.2",
        "HORDEWATCH_CHECKPOINT_EVERY_STEPS": "100000"})
    server.start()
    try:
        device, token = server.create_device()
        frames = mpl_session.frames(0, 200)
        stream_frames(server, device["id"], token, frames[:80])
        server.wait_learned(device["id"], 79)
        with server.http() as http:
            first = http.post(f"/api/devices/{device['id']}/checkpoints").json()
            stream_frames(server, device["id"], token, frames[80:120])
            server.wait_learned(device["id"], 119)
            second = http.post(f"/api/devices/{device['id']}/checkpoints").json()
            assert (first["seq"], second["seq"]) == (79, 119)
            deadline = time.monotonic() + 30
            while min(log_contents(server.database_url, device["id"]), default=0) <= first["seq"]:
                assert time.monotonic() < deadline, "readings were not pruned"
                time.sleep(0.1)
            readings = http.get(f"/api/devices/{device['id']}/readings").json()
        # Only what the oldest kept checkpoint covers is gone; everything after it is kept.
        assert readings["seq"] == list(range(first["seq"] + 1, 120))
        server.kill()
        server.start()
        stream_frames(server, device["id"], token, frames[120:])
        model = server.wait_learned(device["id"], frames[-1].seq)
        assert model["state_sha256"] == reference_run(device, frames).digest()
    finally:
        server.stop()
