"""A simulated MPL device streaming into the service in real time (the demo's robot)."""

from __future__ import annotations

import asyncio

from websockets.exceptions import ConnectionClosed

from app.ingest.client import IngestClient, frames_from_stream
from engine.mpl import STEP_SECONDS, MPLSession

CHUNK_SECONDS = 600.0


async def stream_simulated_mpl(url: str, token: str, seed: int = 0, speed: float = 1.0,
                               on_progress=None) -> None:
    """Stream an endless simulated MPL session (10-minute chunks, seeds seed, seed+1, ...), one
    frame per step at ``speed`` x real time, resuming after the last stored seq; reconnects."""
    client = IngestClient(url, token)
    hello = await client.connect()
    next_seq = (hello["last_stored_seq"] or -1) + 1
    chunk_steps = int(CHUNK_SECONDS / STEP_SECONDS)
    while True:
        chunk, offset = divmod(next_seq, chunk_steps)
        stream = MPLSession(duration_s=CHUNK_SECONDS, seed=seed + chunk).generate()
        times = stream.times + chunk * chunk_steps * STEP_SECONDS
        frames = frames_from_stream(stream.values, times, first_seq=chunk * chunk_steps)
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
