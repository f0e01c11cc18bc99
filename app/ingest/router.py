from __future__ import annotations

import asyncio
import logging
import time

from fastapi import APIRouter, HTTPException, WebSocket, status
from fastapi.responses import JSONResponse
from starlette.websockets import WebSocketDisconnect

from app.deps import AfterSeqQuery, EndQuery, LimitQuery, ReaderDep, SessionDep, StartQuery
from app.devices.service import device_for_token, get_device
from app.ingest import service
from app.ingest.protocol import ErrorCode, FrameError, parse_message
from app.ops.stages import TOTALS as STAGES
from app.ops.stages import PER_MESSAGE_CPU_EVERY, clock
from app.ingest.schemas import ReadingsPage
from app.runtime import Runtime
from app.security import bearer_token

log = logging.getLogger("hordewatch.ingest")

router = APIRouter(tags=["ingest"])

INGEST_PATH = "/ws/devices/{device_id}/ingest"
POLICY_VIOLATION = 1008
#: Application close code (4000-4999) of an ingest socket that sent nothing for
#: ingest_idle_timeout_seconds (408: HTTP's request timeout).
IDLE_TIMEOUT = 4408


@router.get(INGEST_PATH, status_code=status.HTTP_426_UPGRADE_REQUIRED,
            responses={426: {"description": "This path is a WebSocket; connect with a WebSocket client."}})
def ingest_websocket_protocol(device_id: int) -> JSONResponse:
    """**WebSocket** (documented here because OpenAPI has no WebSockets): a device streams readings.

    Authenticate with the device's ingest token: `Authorization: Bearer <token>` or `?token=<token>`.
    A refused handshake is an HTTP 401 (missing or invalid token), 403 (another device's token) or
    404 (no such device) with a JSON `detail`.

    The server first sends `{"type": "hello", "device_id", "n_sensors", "sensors", "last_stored_seq",
    "max_message_bytes", "max_frames_per_message", "rate_limit_readings_per_second", "rate_limit_burst_readings",
    "max_seq_gap", "idle_timeout_seconds"}`. Then each message from the device is either
    - a text message: one frame `{"seq": int, "t": float, "values": [float, ...]}` (one value per sensor),
      a batch `{"frames": [frame, ...]}`, or a JSON list of frames; or
    - a binary message: whole records of little-endian `int64 seq, float64 t, float64 values[n_sensors]`.

    A sensor that did not report is `null` in a JSON frame and NaN in a binary record (a missing value:
    stored as NaN, learned as the sensor's last reported value; a frame with every value missing is
    stored and counted, not learned). The JSON literals `NaN`/`Infinity` and +-inf are `non_finite_value`.

    `seq` must increase, by at most `max_seq_gap` from the last stored seq (from -1 when nothing is
    stored) and between frames. `t` is the device's time in seconds: finite, `0 <= t <= 1e10`, and
    non-decreasing (within a message, and not below the last stored reading's t). Each key appears
    at most once in an object. Each message is answered, in order, by
    - `{"type": "ack", "seq": <last seq of the message>, "new": <frames newly stored>}` once its
      readings are committed to the readings log. Frames at or below the last stored seq that are exact
      resends of stored readings are acknowledged again and not learned twice (`new` counts the others);
    - or `{"type": "error", "seq": <offending seq or null>, "code": ..., "detail": ...}`: nothing of the
      message is stored. Codes: malformed_json, malformed_binary, message_too_large, too_many_frames,
      unknown_field, missing_field, duplicate_key, invalid_frame, wrong_value_count, non_finite_value,
      t_out_of_range, t_decreasing, seq_not_increasing, seq_gap_too_large, seq_conflict, storage_unavailable, rate_limited (over the device's readings/s;
      the detail names the limit and when to send again).

    While a device's readings waiting to be stored reach `max_queued_readings_per_device`, its sockets are
    not read (back-pressure) and get one `{"type": "slow_down", ...}` notice. On shutdown a socket finishes
    and acknowledges the message it is storing, then is closed with 1012 and a reason.

    After `max_consecutive_errors` refused messages in a row the server closes with 1008 (policy
    violation) and a reason; a message beyond 4 x `max_message_bytes` is cut by the WebSocket layer (1009).
    A socket that sends no message for `idle_timeout_seconds` (in the hello; 0: never) is closed with
    4408 and a reason; one that answers no ping for `ws_ping_timeout_seconds` is closed by the WebSocket
    layer (1011).
    """
    raise HTTPException(status.HTTP_426_UPGRADE_REQUIRED,
                        detail=f"{INGEST_PATH.format(device_id=device_id)} is a WebSocket endpoint")


@router.websocket(INGEST_PATH)
async def ingest(websocket: WebSocket, device_id: int) -> None:
    runtime: Runtime = websocket.app.state.runtime
    hub = runtime.ingest
    if hub.draining:
        await websocket.send_denial_response(JSONResponse(
            {"detail": "the server is shutting down; connect again shortly"}, status_code=503))
        return
    token = bearer_token(websocket.headers.get("authorization")) or websocket.query_params.get("token")
    device, refusal_status, detail = await asyncio.to_thread(_authenticate, runtime, device_id, token)
    if device is None:
        await websocket.send_denial_response(JSONResponse({"detail": detail}, status_code=refusal_status))
        return
    settings = runtime.settings
    metrics = hub.metrics
    sensor_names = [sensor["name"] for sensor in device["sensors"]]
    state = await hub.device(device_id, sensor_names, settings)
    await websocket.accept()
    state.connections.add(websocket)
    metrics.connections.inc()
    # Before the try: its finally cancels the timer even if the hello cannot be sent.
    idle_timeout = settings.ingest_idle_timeout_seconds
    idle = _IdleTimer(asyncio.get_running_loop(), idle_timeout, asyncio.current_task())

    async def tell_to_slow_down(queued: int, limit: int) -> None:
        await websocket.send_json({"type": "slow_down", "queued_readings": queued, "limit": limit,
                                   "detail": f"device {device_id} has {queued} readings waiting to be stored "
                                             f"(limit {limit}); this socket is not read until there is room"})

    try:
        await websocket.send_json({
            "type": "hello", "device_id": device_id, "n_sensors": len(sensor_names), "sensors": sensor_names,
            "last_stored_seq": state.last_stored_seq, "max_message_bytes": settings.max_message_bytes,
            "max_frames_per_message": settings.max_frames_per_message,
            "rate_limit_readings_per_second": settings.rate_limit_readings_per_second,
            "rate_limit_burst_readings": settings.rate_limit_burst_readings,
            "max_seq_gap": settings.max_seq_gap, "idle_timeout_seconds": settings.ingest_idle_timeout_seconds,
        })
        consecutive_errors = 0
        while True:
            try:
                idle.waiting_since = idle.loop.time()
                message = await websocket.receive()
            except asyncio.CancelledError:
                if not idle.fired:
                    raise
                asyncio.current_task().uncancel()
                await websocket.close(IDLE_TIMEOUT, f"idle: no message for {idle_timeout:g} s "
                                                    f"(ingest_idle_timeout_seconds); reconnect to send again")
                break
            finally:
                idle.waiting_since = None
            if message["type"] == "websocket.disconnect":
                break
            if hub.draining:  # not started: the device resends it after reconnecting
                await hub.close_for_shutdown(websocket)
                break
            hub.busy.add(websocket)
            received_at = time.perf_counter()
            metrics.messages_received.inc()
            data = message.get("text")
            if data is None:
                data = message.get("bytes") or b""
            try:
                started = clock(PER_MESSAGE_CPU_EVERY)
                frames = parse_message(data, sensor_names, settings.max_message_bytes,
                                       settings.max_frames_per_message, settings.max_seq_gap)
                parsed = STAGES.since("parse", started, len(frames.seqs))
                del data, message  # the parsed frames are what is kept while waiting
                metrics.readings_received.inc(len(frames.seqs))
                hub.check_rate(state, frames)
                STAGES.since("validate", parsed)
                await hub.reserve(state, len(frames.seqs), tell_to_slow_down)
                try:
                    accepted = await hub.store(state, frames)
                finally:
                    await hub.release(state, len(frames.seqs))
            except FrameError as error:
                metrics.messages_rejected.labels(error.code).inc()
                # The server's own trouble (storage) is not the device's abuse.
                consecutive_errors += error.code != ErrorCode.STORAGE_UNAVAILABLE
                await websocket.send_json(error.as_message())
                hub.busy.discard(websocket)
                if consecutive_errors >= settings.max_consecutive_errors:
                    await websocket.close(POLICY_VIOLATION,
                                          f"{consecutive_errors} invalid messages in a row; last: {error.code}")
                    break
                if hub.draining:
                    await hub.close_for_shutdown(websocket)
                    break
                continue
            consecutive_errors = 0
            metrics.readings_accepted.inc(accepted.new_frames)
            sending = clock(PER_MESSAGE_CPU_EVERY)
            # send_json's bytes (compact separators), without a json.dumps per reading
            await websocket.send_text(f'{{"type":"ack","seq":{accepted.last_seq},"new":{accepted.new_frames}}}')
            acked_at = STAGES.since("ack", sending, accepted.new_frames)
            metrics.ack_latency.observe(acked_at[0] - received_at)
            hub.busy.discard(websocket)
            if hub.draining:  # acknowledged what it had: now close
                await hub.close_for_shutdown(websocket)
                break
    except (WebSocketDisconnect, RuntimeError):
        # RuntimeError: the socket was closed under us (device deleted, server stopping).
        pass
    finally:
        idle.cancel()
        hub.busy.discard(websocket)
        hub.closing.discard(websocket)
        state.connections.discard(websocket)
        metrics.connections.dec()


class _IdleTimer:
    """Cancels the socket's task once it has waited ``seconds`` for a message (the handler then
    closes with IDLE_TIMEOUT), timing only the waits, as ``asyncio.timeout`` around each receive
    did; but one timer per socket, re-armed lazily, instead of a timer made and cancelled per
    message (10-14 us of CPU per message on uvloop here). ``seconds`` 0: never fires (no timer).

    Invariant: ``waiting_since`` is the loop time the current receive began, None while a
    message is being handled; the timer fires only during a wait, after ``seconds`` of it.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, seconds: float, task: asyncio.Task):
        self.loop, self.seconds, self.task = loop, seconds, task
        self.waiting_since: float | None = None
        self.fired = False
        self._handle = loop.call_later(seconds, self._check) if seconds else None

    def _check(self) -> None:
        now = self.loop.time()
        if self.waiting_since is not None and now >= self.waiting_since + self.seconds:
            self.fired = True
            self.task.cancel()
            return
        # busy with a message (look again a full period on) or a wait that began later
        due = now + self.seconds if self.waiting_since is None else self.waiting_since + self.seconds
        self._handle = self.loop.call_at(due, self._check)

    def cancel(self) -> None:
        if self._handle is not None:
            self._handle.cancel()


def _authenticate(runtime: Runtime, device_id: int, token: str | None):
    with runtime.session_factory() as session:
        device, refusal_status, detail = device_for_token(session, device_id, token)
        if device is None:
            return None, refusal_status, detail
        return {"id": device.id, "sensors": device.sensors}, 200, ""


@router.get("/api/devices/{device_id}/readings", dependencies=[ReaderDep])
def list_readings(device_id: int, session: SessionDep, start: StartQuery = None, end: EndQuery = None,
                  after_seq: AfterSeqQuery = None, limit: LimitQuery = 1000) -> ReadingsPage:
    """The readings log of a device, in seq order."""
    return service.readings_page(session, get_device(session, device_id), start, end, after_seq, limit)
