"""A simulated MPL device streaming into the service in real time (the demo's robot)."""

from __future__ import annotations

import asyncio

from websockets.exceptions import ConnectionClosed

from app.ingest.client import IngestClient, frames_from_stream
from engine.mpl import STEP_SECONDS, MPLSession

# Generated an hour at a time: the session with the same seed and a longer duration
# starts with the shorter one's readings, so each hour continues the last one (its
# temperatures, rest/movement cycle and rest-3 drift), not a fresh session.
CHUNK_SECONDS = 3600.0


def simulated_frames(seed: int, chunk: int) -> list:
    """The frames of hour ``chunk`` of the simulated session with ``seed`` (seq from 0 at its start)."""
    chunk_steps = int(CHUNK_SECONDS / STEP_SECONDS)
    session = MPLSession(duration_s=(chunk + 1) * CHUNK_SECONDS, seed=seed).generate()
    first = chunk * chunk_steps
    return frames_from_stream(session.values[first:first + chunk_steps],
                              session.times[first:first + chunk_steps], first_seq=first)


async def stream_simulated_mpl(url: str, token: str, seed: int = 0, speed: float = 1.0,
                               on_progress=None) -> None:
    """Stream one endless simulated MPL session, one frame per step at ``speed`` x real time,
    resuming after the last stored seq; reconnects."""
    client = IngestClient(url, token)
    hello = await client.connect()
    next_seq = (hello["last_stored_seq"] or -1) + 1
    chunk_steps = int(CHUNK_SECONDS / STEP_SECONDS)
    while True:
        chunk, offset = divmod(next_seq, chunk_steps)
        frames = simulated_frames(seed, chunk)
        for frame in frames[offset:]:
            while not client.connected:
                await asyncio.sleep(1.0)
                try:
                    await client.connect()
                    await client.resend_unacked()
                except OSError:
                    continue
            try:
                await client.send([frame])
            except ConnectionClosed:
                pass  # kept as unacknowledged: resent after the reconnect
            next_seq = frame.seq + 1
            if on_progress is not None:
                on_progress(frame.seq, client)
            await asyncio.sleep(STEP_SECONDS / speed)
