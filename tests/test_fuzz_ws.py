"""WebSocket fuzzing over real connections to a running server: at least 10,000 malformed,
oversized, truncated and out-of-order messages, each answered by an error frame with the
expected code and a detail, in order; nothing is stored and the model's digest is exactly as
before. A message far beyond the limit is cut by the WebSocket layer (close 1009).
Long version: `python bench/fuzz.py --ws-messages N`."""

from __future__ import annotations

import asyncio
import json
import os
import random

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from conftest import run, stream_frames
from wsfuzz import generate

N_MESSAGES = int(os.environ.get("HORDEWATCH_FUZZ_WS_MESSAGES", "10000"))
CONNECTIONS = 10
MAX_BYTES = 65536
MAX_FRAMES = 20


@pytest.fixture(scope="module")
def server_env():
    return {"HORDEWATCH_MAX_MESSAGE_BYTES": str(MAX_BYTES), "HORDEWATCH_MAX_FRAMES_PER_MESSAGE": str(MAX_FRAMES),
            # every message here is bad on purpose: do not close the socket after 10 in a row
            "HORDEWATCH_MAX_CONSECUTIVE_ERRORS": str(N_MESSAGES + 1)}


async def fuzz_connection(url: str, token: str, messages: list) -> list[tuple[str, dict]]:
    """Send all messages (pipelined), then read one answer per message."""
    answers = []
    async with connect(url, additional_headers={"Authorization": f"Bearer {token}"}, max_size=None,
                       ping_interval=None) as socket:
        json.loads(await socket.recv())  # hello

        async def sender():
            for message, _ in messages:
                await socket.send(message)

        sending = asyncio.create_task(sender())
        for _, expected in messages:
            answers.append((expected, json.loads(await asyncio.wait_for(socket.recv(), 60))))
        await sending
    return answers


def test_ws_fuzz_every_bad_message_refused_with_its_reason_and_model_unchanged(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, 60)
    stream_frames(server, device["id"], token, frames)
    before = server.wait_learned(device["id"], frames[-1].seq)
    stored = {frame.seq: (frame.t, frame.values) for frame in frames}
    rng = random.Random(20240601)
    n_sensors = len(frames[0].values)
    messages = [generate(rng, n_sensors, frames[-1].seq, stored, MAX_BYTES, MAX_FRAMES) for _ in range(N_MESSAGES)]
    per = len(messages) // CONNECTIONS

    async def scenario():
        return await asyncio.gather(*(fuzz_connection(server.ws_url(device["id"]), token,
                                                      messages[i * per:(i + 1) * per if i < CONNECTIONS - 1 else None])
                                      for i in range(CONNECTIONS)))

    answers = [answer for batch in run(scenario()) for answer in batch]
    assert len(answers) == N_MESSAGES >= 10_000
    wrong = [(expected, got) for expected, got in answers
             if got.get("type") != "error" or got.get("code") != expected or not got.get("detail")]
    assert wrong == [], wrong[:5]
    codes = {expected for expected, _ in answers}
    assert len(codes) == 15, codes  # the 11 first codes, and duplicate_key, t_*, seq_gap_too_large (issue 15)
    print(f"ws fuzz: {len(answers)} bad messages refused, codes {sorted(codes)}")
    after = server.model(device["id"])
    assert after["state_sha256"] == before["state_sha256"]
    assert (after["last_stored_seq"], after["learned_seq"], after["steps"]) == \
        (before["last_stored_seq"], before["learned_seq"], before["steps"])
    with server.http() as http:
        readings = http.get(f"/api/devices/{device['id']}/readings", params={"limit": 1000}).json()
    assert readings["seq"] == [frame.seq for frame in frames]


def test_a_message_far_over_the_limit_is_cut_with_1009(server):
    device, token = server.create_device(sensor_spec="mpl-v3")

    async def scenario():
        async with connect(server.ws_url(device["id"]), additional_headers={"Authorization": f"Bearer {token}"},
                           max_size=None, ping_interval=None) as socket:
            await socket.recv()
            await socket.send("[" + " " * (4 * MAX_BYTES + 10) + "]")
            try:
                await asyncio.wait_for(socket.recv(), 30)
            except ConnectionClosed as closed:
                return closed.rcvd.code if closed.rcvd else None
        return None

    assert run(scenario()) == 1009
