"""A simulated MPL device streaming into the service in real time (the demo's robot)."""

from __future__ import annotations

import asyncio

from websockets.exceptions import ConnectionClosed

import numpy as np

from app.ingest.client import Frame, IngestClient, frames_from_stream
from engine.faults import Fault
from engine.mpl import STEP_SECONDS, MPLSession

# Generated an hour at a time: the session with the same seed and a longer duration
# starts with the shorter one's readings, so each hour continues the last one (its
# temperatures, rest/movement cycle and rest-3 drift), not a fresh session.
CHUNK_SECONDS = 3600.0
# Frames per message while fast-forwarding (each message waits for its acknowledgement).
FAST_BATCH = 50


def simulated_frames(seed: int, chunk: int) -> list:
    """The frames of hour ``chunk`` of the simulated session with ``seed`` (seq from 0 at its start)."""
    chunk_steps = int(CHUNK_SECONDS / STEP_SECONDS)
    session = MPLSession(duration_s=(chunk + 1) * CHUNK_SECONDS, seed=seed).generate()
    first = chunk * chunk_steps
    return frames_from_stream(session.values[first:first + chunk_steps],
                              session.times[first:first + chunk_steps], first_seq=first)


def with_fault(frame: Frame, fault: Fault | None) -> Frame:
    """The frame as a faulty sensor would send it (the fault acts from its start seq on)."""
    if fault is None or frame.seq < fault.start:
        return frame
    return Frame(frame.seq, frame.t, fault(frame.seq, np.asarray(frame.values)).tolist())


async def stream_simulated_mpl(url: str, token: str, seed: int = 0, speed: float = 1.0,
                               on_progress=None, fast_until_seq: int = 0, fault: Fault | None = None) -> None:
    """Stream one endless simulated MPL session, one frame per step at ``speed`` x real time,
    resuming after the last stored seq; reconnects.

    Frames before ``fast_until_seq`` go as fast as the server acknowledges them (the demo
    fast-forwards through the warm-up and baseline); ``fault`` alters the frames from its
    start seq on.
    """
    client = IngestClient(url, token)
    hello = await client.connect()
    next_seq = (hello["last_stored_seq"] or -1) + 1
    chunk_steps = int(CHUNK_SECONDS / STEP_SECONDS)
    batch: list[Frame] = []
    while True:
        chunk, offset = divmod(next_seq, chunk_steps)
        for frame in simulated_frames(seed, chunk)[offset:]:
            batch.append(with_fault(frame, fault))
            next_seq = frame.seq + 1
            fast = frame.seq < fast_until_seq
            if fast and len(batch) < FAST_BATCH and next_seq < fast_until_seq:
                continue  # fast-forwarding: one message per FAST_BATCH frames
            await _send(client, batch, wait_ack=fast)
            if on_progress is not None:
                for sent in batch:
                    on_progress(sent.seq, client)
            batch = []
            if not fast:
                await asyncio.sleep(STEP_SECONDS / speed)


async def _send(client: IngestClient, frames: list[Frame], wait_ack: bool) -> None:
    """Send one message (reconnecting first if need be); optionally wait for its ack, so that
    a fast-forward is never more than a message ahead of the server."""
    while not client.connected:
        await asyncio.sleep(1.0)
        try:
            await client.connect()
            await client.resend_unacked()
        except OSError:
            continue
    try:
        await client.send(frames)
    except ConnectionClosed:
        return  # kept as unacknowledged: resent after the reconnect
    if wait_ack:
        try:
            await client.wait_acked(frames[-1].seq, timeout=30)
        except asyncio.TimeoutError:
            pass
