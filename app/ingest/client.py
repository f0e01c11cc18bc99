"""A device-side ingest client over a real WebSocket: used by the demo, the benchmark and the tests.

It keeps every message it sent until the server acknowledges it, so that after a lost
connection (or a server crash) ``unacked_frames()`` is exactly what must be sent again.
"""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass, field

import numpy as np
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from app.ingest.protocol import encode_binary, encode_one_binary


@dataclass
class Frame:
    seq: int
    t: float
    values: list[float]

    def as_json(self) -> dict:
        """The JSON frame: a missing value (NaN) is null (JSON has no NaN; the literal is refused)."""
        return {"seq": self.seq, "t": self.t, "values": [None if value != value else value for value in self.values]}


@dataclass
class _Sent:
    frames: list[Frame]
    sent_at: float


@dataclass
class ClientStats:
    ack_latencies_s: list[float] = field(default_factory=list)
    frames_acked: int = 0
    errors: list[dict] = field(default_factory=list)


class IngestClient:
    def __init__(self, url: str, token: str, binary: bool = False, token_in_query: bool = False):
        self.url = f"{url}?token={token}" if token_in_query else url
        self.headers = {} if token_in_query else {"Authorization": f"Bearer {token}"}
        self.binary = binary
        self.hello: dict | None = None
        self.stats = ClientStats()
        self.acked_seq: int | None = None
        self._pending: dict[int, _Sent] = {}  # by the last seq of the message, in send order
        self._socket: ClientConnection | None = None
        self._receiver: asyncio.Task | None = None
        self.acked = asyncio.Condition()  # notified at every message: callers may wait on it directly

    async def connect(self) -> dict:
        self._socket = await connect(self.url, additional_headers=self.headers, max_size=None,
                                     open_timeout=10, ping_interval=None)
        self.hello = json.loads(await self._socket.recv())
        self._receiver = asyncio.create_task(self._receive())
        return self.hello

    @property
    def connected(self) -> bool:
        return self._receiver is not None and not self._receiver.done()

    async def send(self, frames: list[Frame]) -> None:
        self._pending[frames[-1].seq] = _Sent(frames, time.perf_counter())
        if self.binary and len(frames) == 1:
            message = encode_one_binary(frames[0].seq, frames[0].t, frames[0].values)
        elif self.binary:
            message = encode_binary([f.seq for f in frames], [f.t for f in frames], [f.values for f in frames])
        elif len(frames) == 1:
            message = json.dumps(frames[0].as_json())
        else:
            message = json.dumps({"frames": [frame.as_json() for frame in frames]})
        await self._socket.send(message)

    def unacked_frames(self) -> list[Frame]:
        return [frame for sent in self._pending.values() for frame in sent.frames]

    async def resend_unacked(self) -> None:
        # Each message stays kept until it is acknowledged, so a drop during the resend loses
        # nothing: the next resend sends it again.
        for sent in sorted(self._pending.values(), key=lambda kept: kept.frames[-1].seq):
            await self.send(sent.frames)

    async def wait_acked(self, seq: int, timeout: float) -> None:
        async with self.acked:
            await asyncio.wait_for(self.acked.wait_for(
                lambda: (-1 if self.acked_seq is None else self.acked_seq) >= seq or not self.connected), timeout)

    async def _receive(self) -> None:
        try:
            async for raw in self._socket:
                message = json.loads(raw)
                if message.get("type") == "ack":
                    now = time.perf_counter()
                    for last_seq in [s for s in self._pending if s <= message["seq"]]:
                        sent = self._pending.pop(last_seq)
                        self.stats.frames_acked += len(sent.frames)
                        self.stats.ack_latencies_s.append(now - sent.sent_at)
                    self.acked_seq = message["seq"]
                elif message.get("type") == "error":
                    self.stats.errors.append(message)
                async with self.acked:
                    self.acked.notify_all()
        except ConnectionClosed:
            pass
        finally:
            async with self.acked:
                self.acked.notify_all()

    async def close(self) -> None:
        if self._socket is not None:
            await self._socket.close()
        if self._receiver is not None:
            await asyncio.gather(self._receiver, return_exceptions=True)


def frames_from_stream(values: np.ndarray, times: np.ndarray, first_seq: int = 0) -> list[Frame]:
    return [Frame(first_seq + i, float(t), row.tolist()) for i, (t, row) in enumerate(zip(times, values))]
