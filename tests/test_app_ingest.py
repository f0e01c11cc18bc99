"""WebSocket ingestion against a running server: acks after commit, dedup, every refusal."""

from __future__ import annotations

import asyncio
import json
import math

import numpy as np
import pytest
from sqlalchemy import create_engine, select
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from app.ingest.client import Frame, IngestClient
from app.ingest.models import Reading
from app.ingest.protocol import encode_binary
from conftest import reference_run, run

MAX_MESSAGE_BYTES = 256 * 1024
MAX_FRAMES = 50
MAX_ERRORS = 5


@pytest.fixture(scope="module")
def server_env():
    return {"HORDEWATCH_MAX_MESSAGE_BYTES": str(MAX_MESSAGE_BYTES),
            "HORDEWATCH_MAX_FRAMES_PER_MESSAGE": str(MAX_FRAMES),
            "HORDEWATCH_MAX_CONSECUTIVE_ERRORS": str(MAX_ERRORS)}


@pytest.fixture(scope="module")
def db(server):
    engine = create_engine(server.database_url)
    yield engine
    engine.dispose()


def stored_readings(db, device_id: int) -> dict[int, tuple[float, bytes]]:
    with db.connect() as connection:
        rows = connection.execute(select(Reading.seq, Reading.t, Reading.values)
                                  .where(Reading.device_id == device_id))
        return {seq: (t, values) for seq, t, values in rows}


def as_stored(frame: Frame) -> tuple[float, bytes]:
    return frame.t, np.asarray(frame.values, dtype="<f8").tobytes()


async def _stream_and_check_each_ack(server, db, device_id, token, frames, batch_sizes):
    client = IngestClient(server.ws_url(device_id), token)
    await client.connect()
    position, sizes = 0, iter(batch_sizes * len(frames))
    while position < len(frames):
        batch = frames[position:position + next(sizes)]
        position += len(batch)
        await client.send(batch)
        await client.wait_acked(batch[-1].seq, timeout=30)
        # The ack came: the readings must already be committed.
        stored = await asyncio.to_thread(stored_readings, db, device_id)
        assert all(stored.get(frame.seq) == as_stored(frame) for frame in batch)
    await client.close()
    return client


def test_acks_only_stored_readings_and_learns_them_like_the_engine(server, db, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, 240)
    client = run(_stream_and_check_each_ack(server, db, device["id"], token, frames, [1, 7, 1, 32]))
    assert client.stats.errors == [] and client.stats.frames_acked == len(frames)
    model = server.wait_learned(device["id"], frames[-1].seq)
    assert model["steps"] == len(frames) - 1
    assert model["state_sha256"] == reference_run(device, frames).digest()


def test_binary_frames_and_token_in_query(server, db, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, 60)

    async def scenario():
        client = IngestClient(server.ws_url(device["id"]), token, binary=True, token_in_query=True)
        await client.connect()
        for start in range(0, len(frames), 20):
            await client.send(frames[start:start + 20])
        await client.wait_acked(frames[-1].seq, timeout=30)
        await client.close()
        return client

    client = run(scenario())
    assert client.stats.errors == []
    assert stored_readings(db, device["id"]) == {frame.seq: as_stored(frame) for frame in frames}
    assert server.wait_learned(device["id"], 59)["state_sha256"] == reference_run(device, frames).digest()


def test_resend_is_acknowledged_again_and_learned_once(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, 80)

    async def scenario():
        async with connect(server.ws_url(device["id"]), additional_headers=auth(token)) as socket:
            hello = json.loads(await socket.recv())
            assert hello["last_stored_seq"] is None
            await socket.send(batch_json(frames[:50]))
            first = json.loads(await socket.recv())
            await socket.send(batch_json(frames[40:80]))  # 40..49 resent, 50..79 new
            second = json.loads(await socket.recv())
            await socket.send(batch_json(frames[60:70]))  # all resent
            third = json.loads(await socket.recv())
        async with connect(server.ws_url(device["id"]), additional_headers=auth(token)) as socket:
            hello_again = json.loads(await socket.recv())
        return first, second, third, hello_again

    first, second, third, hello_again = run(scenario())
    assert first == {"type": "ack", "seq": 49, "new": 50}
    assert second == {"type": "ack", "seq": 79, "new": 30}
    assert third == {"type": "ack", "seq": 69, "new": 0}
    assert hello_again["last_stored_seq"] == 79
    model = server.wait_learned(device["id"], 79)
    assert model["steps"] == 79
    assert model["state_sha256"] == reference_run(device, frames).digest()


def auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def batch_json(frames: list[Frame]) -> str:
    return json.dumps({"frames": [frame.as_json() for frame in frames]})


def frame_json(seq: int, values: list, t: float = 0.0, **extra) -> str:
    return json.dumps({"seq": seq, "t": t, "values": values, **extra})


@pytest.fixture(scope="module")
def streaming_device(server, mpl_session):
    """A device with readings 0..9 stored and learned."""
    device, token = server.create_device()

    async def scenario():
        client = IngestClient(server.ws_url(device["id"]), token)
        await client.connect()
        await client.send(mpl_session.frames(0, 10))
        await client.wait_acked(9, timeout=30)
        await client.close()

    run(scenario())
    server.wait_learned(device["id"], 9)
    return device, token


def _rejections(values: list[float]):
    """(name, message, expected code, expected seq) for every kind of refused message."""
    n = len(values)
    big = [1.0] * n
    return [
        ("too few values", frame_json(10, values[:-1]), "wrong_value_count", 10),
        ("too many values", frame_json(10, values + [0.5]), "wrong_value_count", 10),
        ("NaN value", frame_json(10, values[:3] + [math.nan] + values[4:]), "non_finite_value", 10),
        ("infinite value", frame_json(10, values[:-1] + [math.inf]), "non_finite_value", 10),
        ("value beyond float64", frame_json(10, values[:-1] + [1e400]).replace("Infinity", "1e400"),
         "non_finite_value", 10),
        ("infinite t", frame_json(10, values, t=math.inf), "non_finite_value", 10),
        ("seq repeated in a batch",
         json.dumps([json.loads(frame_json(10, values)), json.loads(frame_json(10, values))]),
         "seq_not_increasing", 10),
        ("seq decreasing in a batch",
         json.dumps([json.loads(frame_json(12, values)), json.loads(frame_json(11, values))]),
         "seq_not_increasing", 11),
        ("stored seq with other values", frame_json(5, big), "seq_conflict", 5),
        ("unknown field in a frame", frame_json(10, values, extra=1), "unknown_field", 10),
        ("unknown field in a batch", json.dumps({"frames": [json.loads(frame_json(10, values))], "device": 3}),
         "unknown_field", None),
        ("missing field", json.dumps({"seq": 10, "values": values}), "missing_field", 10),
        ("seq not an integer", frame_json(10.0, values), "invalid_frame", None),
        ("value not a number", frame_json(10, ["1.0"] + values[1:]), "invalid_frame", 10),
        ("value a boolean", frame_json(10, [True] + values[1:]), "invalid_frame", 10),
        ("malformed JSON", frame_json(10, values)[:-7], "malformed_json", None),
        ("not a frame", json.dumps("hello"), "invalid_frame", None),
        ("empty batch", json.dumps({"frames": []}), "invalid_frame", None),
        ("too many frames", json.dumps([json.loads(frame_json(10 + i, values)) for i in range(MAX_FRAMES + 1)]),
         "too_many_frames", None),
        ("message too large", frame_json(10, values) + " " * MAX_MESSAGE_BYTES, "message_too_large", None),
        ("binary of a wrong length", encode_binary([10], [0.0], [values])[:-3], "malformed_binary", None),
        # NaN in a binary record (null in JSON) is a missing value, accepted (tests/test_missing_and_gaps.py)
        ("binary with an infinity", encode_binary([10], [0.0], [values[:-1] + [math.inf]]), "non_finite_value", 10),
        ("binary with -infinity", encode_binary([10], [0.0], [[-math.inf] + values[1:]]), "non_finite_value", 10),
        ("binary with a NaN t", encode_binary([10], [math.nan], [values]), "non_finite_value", 10),
        ("JSON Infinity literal", frame_json(10, values[:-1] + [math.inf]).replace("Infinity", "-Infinity"),
         "non_finite_value", 10),
    ]


REJECTION_NAMES = [case[0] for case in _rejections([0.0] * 5)]


@pytest.mark.parametrize("case", REJECTION_NAMES)
def test_refused_message_names_the_problem_and_changes_nothing(case, server, db, streaming_device, mpl_session):
    device, token = streaming_device
    values = mpl_session.frames(10, 11)[0].values
    name, message, code, seq = next(c for c in _rejections(values) if c[0] == case)
    before = server.wait_learned(device["id"], 9)
    stored_before = stored_readings(db, device["id"])

    async def scenario():
        async with connect(server.ws_url(device["id"]), additional_headers=auth(token), max_size=None) as socket:
            json.loads(await socket.recv())
            await socket.send(message)
            refusal = json.loads(await socket.recv())
            # The socket stays usable; a valid resend of a stored reading is acknowledged.
            await socket.send(json.dumps(mpl_session.frames(9, 10)[0].as_json()))
            return refusal, json.loads(await socket.recv())

    refusal, ack = run(scenario())
    assert refusal["type"] == "error" and refusal["code"] == code and refusal["seq"] == seq
    assert isinstance(refusal["detail"], str) and len(refusal["detail"]) > 10
    assert ack == {"type": "ack", "seq": 9, "new": 0}
    assert stored_readings(db, device["id"]) == stored_before
    assert server.model(device["id"]) == before


def test_seq_at_or_below_the_log_top_that_was_never_stored_is_refused(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, 30)

    async def scenario():
        async with connect(server.ws_url(device["id"]), additional_headers=auth(token)) as socket:
            json.loads(await socket.recv())
            await socket.send(json.dumps(frames[0].as_json()))
            await socket.recv()
            await socket.send(json.dumps(frames[20].as_json()))  # a gap is allowed: 1..19 never sent
            await socket.recv()
            await socket.send(json.dumps(frames[15].as_json()))
            return json.loads(await socket.recv())

    refusal = run(scenario())
    assert refusal["code"] == "seq_not_increasing" and refusal["seq"] == 15
    assert "20" in refusal["detail"]
    model = server.wait_learned(device["id"], 20)
    assert model["state_sha256"] == reference_run(device, [frames[0], frames[20]]).digest()


def test_a_message_beyond_the_protocol_limit_closes_with_1009(server, streaming_device):
    device, token = streaming_device
    before = server.model(device["id"])

    async def scenario():
        async with connect(server.ws_url(device["id"]), additional_headers=auth(token), max_size=None) as socket:
            await socket.recv()
            # The server may close while the 4 MB are still going out: then send raises, with the
            # close frame received all the same.
            with pytest.raises(ConnectionClosed) as closed:
                await socket.send("[" + " " * (4 * MAX_MESSAGE_BYTES + 10) + "]")
                await socket.recv()
            return closed.value.rcvd

    close = run(scenario())
    assert close.code == 1009
    assert server.model(device["id"]) == before


def test_persistent_abuse_closes_with_policy_violation(server, streaming_device, mpl_session):
    device, token = streaming_device
    good = json.dumps(mpl_session.frames(9, 10)[0].as_json())

    async def scenario():
        async with connect(server.ws_url(device["id"]), additional_headers=auth(token)) as socket:
            await socket.recv()
            # A valid message in between resets the count: still open after 2 x (limit - 1) errors.
            for message in ["{"] * (MAX_ERRORS - 1) + [good] + ["{"] * (MAX_ERRORS - 1):
                await socket.send(message)
                await socket.recv()
            await socket.send("{")
            last_error = json.loads(await socket.recv())
            with pytest.raises(ConnectionClosed) as closed:
                await socket.recv()
            return last_error, closed.value.rcvd

    last_error, close = run(scenario())
    assert last_error["code"] == "malformed_json"
    assert close.code == 1008 and f"{MAX_ERRORS} invalid messages in a row" in close.reason


def _refusal(url: str, headers: dict) -> tuple[int, str]:
    async def scenario():
        with pytest.raises(InvalidStatus) as refused:
            async with connect(url, additional_headers=headers):
                pass
        response = refused.value.response
        return response.status_code, json.loads(response.body)["detail"]

    return run(scenario())


def test_tokens_are_checked_per_device(server, streaming_device):
    device, token = streaming_device
    other, other_token = server.create_device()
    url = server.ws_url(device["id"])
    assert _refusal(url, {}) [0] == 401
    status, detail = _refusal(url, auth("not-a-token"))
    assert status == 401 and "invalid" in detail
    status, detail = _refusal(url, auth(other_token))
    assert status == 403 and "another device" in detail
    status, detail = _refusal(server.ws_url(other["id"]), auth(token))
    assert status == 403
    status, detail = _refusal(server.ws_url(999_999), auth(token))
    assert status in (403, 404)
    status, _ = _refusal(url + "?token=not-a-token", {})
    assert status == 401


def test_http_get_on_the_socket_path_explains_itself(server, streaming_device):
    with server.http() as http:
        response = http.get(f"/ws/devices/{streaming_device[0]['id']}/ingest")
    assert response.status_code == 426 and "WebSocket" in response.json()["detail"]


def test_other_devices_are_acknowledged_while_one_horde_learns(server, mpl_session):
    # A heavier Horde for the busy device, so that its learner is still working when the
    # other device's acks come back.
    busy, busy_token = server.create_device(engine={"prototypes": 8000})
    quiet, quiet_token = server.create_device()
    frames = mpl_session.frames(0, 1000)

    async def scenario():
        busy_client = IngestClient(server.ws_url(busy["id"]), busy_token)
        quiet_client = IngestClient(server.ws_url(quiet["id"]), quiet_token)
        await busy_client.connect()
        await quiet_client.connect()
        for start in range(0, len(frames), MAX_FRAMES):
            await busy_client.send(frames[start:start + MAX_FRAMES])
        await busy_client.wait_acked(frames[-1].seq, timeout=60)
        for frame in frames[:5]:
            await quiet_client.send([frame])
            await quiet_client.wait_acked(frame.seq, timeout=10)
        busy_model = await asyncio.to_thread(server.model, busy["id"])
        await busy_client.close()
        await quiet_client.close()
        return busy_model

    busy_model = run(scenario())
    assert busy_model["learned_seq"] is None or busy_model["learned_seq"] < frames[-1].seq, busy_model
    server.wait_learned(busy["id"], frames[-1].seq, timeout=120)
    server.wait_learned(quiet["id"], 4)
