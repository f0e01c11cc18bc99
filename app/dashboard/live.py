"""The dashboard's live feed: one WebSocket per open page, pushing what changed about every second.

The server polls the database (and the runtime's in-memory status) for each connection; no
learner or ingest code knows about the dashboard, so a slow or stuck page can never slow
ingestion or learning. Protocol (JSON text messages):

client -> server
    ``{"token": "..."}``  first, unless the URL had ``?token=``; then, any number of times,
    ``{"type": "subscribe", "device_id": int | null, "sensor": str | null, "sensors": [str] | null,
    "after_seq": int | null, "after_snapshot_id": int | null, "after_divergence_step": int | null}``:
    what the page shows (a device page: its device, its sensor and the sensors overlaid on its
    chart, at most MAX_OVERLAY; the fleet and alerts pages, and a device page showing a past time
    range: no device) and what it already has (the cursors; after a reconnect the page resumes
    from them).

server -> client
    ``hello`` (role, push interval), ``fleet`` (every device, when anything changed),
    ``predictions`` (the subscribed sensor's new rows, and the overlaid ``sensors``' in the same
    rows, the REST ``PredictionsPage`` shape),
    ``snapshots`` (new step-size snapshot summaries of the subscribed device),
    ``divergence`` (new points of the subscribed device's divergence statistic),
    ``alerts`` (alerts that opened or changed state, severity or acknowledgement),
    ``error`` (a subscribe that names an unknown device or sensor; the socket stays open).

A missing or invalid token closes the socket with code 4401 and a reason.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from typing import Literal

from fastapi import WebSocket
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy.orm import Session, sessionmaker
from starlette.websockets import WebSocketDisconnect, WebSocketState

from app.config import Settings
from app.dashboard import service
from app.database import utc_now
from app.devices.models import Device
from app.ingest.service import IngestHub
from app.learning.pool import LearnerPool
from app.monitoring import service as monitoring
from app.runtime import Runtime
from app.security import bearer_token

log = logging.getLogger("hordewatch.dashboard")

#: Application close code (4000-4999) for a refused token, after HTTP 401; a browser sees it.
UNAUTHORISED = 4401
#: How far before the last poll alert changes are looked for (see DashboardFeed._alert_messages).
ALERT_COMMIT_MARGIN = timedelta(seconds=30)
#: Sensors a page may overlay on its chart besides the subscribed one.
MAX_OVERLAY = 16


class Subscribe(BaseModel):
    model_config = ConfigDict(extra="forbid")

    type: Literal["subscribe"] = "subscribe"
    device_id: int | None = None
    sensor: str | None = None
    sensors: list[str] | None = Field(None, max_length=MAX_OVERLAY)
    after_seq: int | None = None
    after_snapshot_id: int | None = None
    after_divergence_step: int | None = None


@dataclass(frozen=True)
class View:
    """What one page shows and the cursors of what it already has."""

    device_id: int | None = None
    sensor: str | None = None
    after_seq: int | None = None
    after_snapshot_id: int | None = None
    after_divergence_step: int | None = None
    generation: int = 0
    overlay: tuple[str, ...] = ()


class DashboardFeed:
    """One connection's view and the changes not yet pushed to it. ``poll`` runs in a thread."""

    def __init__(self, session_factory: sessionmaker[Session], settings: Settings, hub: IngestHub,
                 learners: LearnerPool):
        self.session_factory = session_factory
        self.settings = settings
        self.hub = hub
        self.learners = learners
        self._lock = threading.Lock()
        self._view = View()
        self._last_fleet: str | None = None
        self._alert_marks: dict[int, tuple] = {}
        self._alerts_polled_at: datetime | None = None
        self._failing: set[str] = set()

    def subscribe(self, request: Subscribe) -> None:
        with self._lock:
            overlay = tuple(dict.fromkeys(name for name in request.sensors or () if name != request.sensor))
            self._view = View(request.device_id, request.sensor, request.after_seq, request.after_snapshot_id,
                              request.after_divergence_step, self._view.generation + 1, overlay)

    def _advance(self, view: View, **cursors) -> None:
        # A subscribe that arrived during the poll wins over the poll's cursors.
        with self._lock:
            if self._view.generation == view.generation:
                self._view = replace(self._view, **cursors)

    def poll(self) -> list[dict]:
        """The messages to push now: what changed since the last poll.

        Each part is read on its own: should one fail (a database hiccup, a bug in one of the
        services read), the others still reach the page, and the failure is logged and sent
        to the page once (not every second) until that part works again.
        """
        with self._lock:
            view = self._view
        messages: list[dict] = []
        with self.session_factory() as session:
            self._part("fleet", session, messages, lambda: self._fleet_messages(session))
            self._part("alerts", session, messages, lambda: self._alert_messages(session))
            if view.device_id is None:
                return messages
            device = session.get(Device, view.device_id)
            if device is None:
                self._reject(view, f"no device with id {view.device_id}", messages)
                return messages
            names = [sensor["name"] for sensor in device.sensors]
            unknown = [name for name in (view.sensor, *view.overlay) if name is not None and name not in names]
            if unknown:
                self._reject(view, f"device {device.id} has no sensor {unknown[0]!r}", messages)
                return messages
            if view.sensor is not None:
                self._part("predictions", session, messages, lambda: self._prediction_messages(session, device, view))
            self._part("snapshots", session, messages, lambda: self._snapshot_messages(session, device, view))
            self._part("divergence", session, messages, lambda: self._divergence_messages(session, device, view))
        return messages

    def _part(self, name: str, session, messages: list[dict], read) -> None:
        try:
            messages += read()
        except Exception as error:
            session.rollback()  # Postgres: the failed statement aborted the transaction
            if name not in self._failing:
                self._failing.add(name)
                log.exception("dashboard feed: reading %s failed", name)
                messages.append({"type": "error", "part": name,
                                 "detail": f"the server could not read {name}: {type(error).__name__}"})
        else:
            self._failing.discard(name)

    def _fleet_messages(self, session) -> list[dict]:
        fleet = [device.model_dump(mode="json") for device in
                 service.fleet(session, self.hub, self.learners, self.settings, utc_now())]
        encoded = json.dumps(fleet, sort_keys=True)
        if encoded == self._last_fleet:
            return []
        self._last_fleet = encoded
        return [{"type": "fleet", "devices": fleet}]

    def _prediction_messages(self, session, device: Device, view: View) -> list[dict]:
        if view.overlay:
            page = monitoring.predictions_page(session, device, [view.sensor, *view.overlay], None, None,
                                               view.after_seq, service.PREDICTIONS_PER_PUSH)
        else:
            page = service.new_predictions(session, device, view.sensor, view.after_seq)
        if not page.seq:
            return []
        self._advance(view, after_seq=page.seq[-1])
        return [{"type": "predictions", "device_id": device.id, "sensor": view.sensor, "sensors": list(view.overlay),
                 "page": page.model_dump(mode="json")}]

    def _snapshot_messages(self, session, device: Device, view: View) -> list[dict]:
        snapshots = service.new_snapshots(session, device.id, view.after_snapshot_id)
        if not snapshots:
            return []
        self._advance(view, after_snapshot_id=snapshots[-1].id)
        return [{"type": "snapshots", "device_id": device.id,
                 "items": [snapshot.model_dump(mode="json") for snapshot in snapshots]}]

    def _divergence_messages(self, session, device: Device, view: View) -> list[dict]:
        points = service.new_divergence(session, device, view.sensor, view.after_divergence_step)
        if not points.step:
            return []
        self._advance(view, after_divergence_step=points.step[-1])
        return [{"type": "divergence", "device_id": device.id, "sensor": view.sensor,
                 "points": points.model_dump(mode="json")}]

    def _reject(self, view: View, detail: str, messages: list[dict]) -> None:
        messages.append({"type": "error", "detail": detail})
        # Stop polling the bad view: the page has to subscribe again.
        self._advance(view, device_id=None, sensor=None, overlay=())

    def _alert_messages(self, session) -> list[dict]:
        # Rows are stamped with a wall-clock time before their transaction commits, so look a
        # margin further back than the last poll; the fingerprints drop what was pushed already.
        now = utc_now()
        since = (self._alerts_polled_at or now) - ALERT_COMMIT_MARGIN
        alerts = service.alerts_changed_since(session, since)
        marks = {alert.id: service.alert_fingerprint(alert) for alert in alerts}
        # The first poll sends every open alert and the recent changes: whatever the page
        # loaded over REST, it merges them by id, so a change between the two is not lost.
        changed = [alert for alert in alerts if self._alert_marks.get(alert.id) != marks[alert.id]]
        self._alert_marks, self._alerts_polled_at = marks, now
        if not changed:
            return []
        return [{"type": "alerts", "items": [alert.model_dump(mode="json") for alert in changed]}]


async def _authenticate(websocket: WebSocket, runtime: Runtime) -> str | None:
    """The caller's role, or None after closing the socket with 4401 and a reason."""
    token = websocket.query_params.get("token") or bearer_token(websocket.headers.get("authorization"))
    if token is None:
        try:
            first = await asyncio.wait_for(websocket.receive_text(), runtime.settings.dashboard_auth_timeout_seconds)
            token = json.loads(first).get("token")
        except asyncio.TimeoutError:
            await websocket.close(UNAUTHORISED, "no token: send {\"token\": \"...\"} first or connect with ?token=")
            return None
        except (ValueError, AttributeError, KeyError):
            await websocket.close(UNAUTHORISED, "the first message must be {\"token\": \"...\"}")
            return None
        if not isinstance(token, str):
            await websocket.close(UNAUTHORISED, "the first message must be {\"token\": \"...\"}")
            return None
    # With the session factory: named API tokens too (an operator's page has a feed as well).
    role = await asyncio.to_thread(service.role_for_token, token, runtime.admin_token, runtime.viewer_token,
                                   runtime.session_factory)
    if role is None:
        await websocket.close(UNAUTHORISED, "invalid token: the dashboard takes an API token (admin, operator or "
                              "viewer), revoked ones refused")
    return role


async def serve(websocket: WebSocket, runtime: Runtime) -> None:
    """Run one dashboard connection until the page goes away or the server stops."""
    await websocket.accept()
    try:
        role = await _authenticate(websocket, runtime)
    except WebSocketDisconnect:
        return
    if role is None:
        return
    interval = runtime.settings.dashboard_push_interval_seconds
    feed = DashboardFeed(runtime.session_factory, runtime.settings, runtime.ingest, runtime.learners)
    wake = asyncio.Event()

    async def receive() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            try:
                request = Subscribe.model_validate_json(message.get("text") or "")
            except ValidationError as error:
                await websocket.send_json({"type": "error", "detail": "expected a subscribe message: "
                                           + "; ".join(e["msg"] for e in error.errors()[:3])})
                continue
            feed.subscribe(request)
            wake.set()  # push the new view's data now, not at the next tick

    async def push() -> None:
        await websocket.send_json({"type": "hello", "role": role, "push_interval_seconds": interval})
        while True:
            for message in await asyncio.to_thread(feed.poll):
                await websocket.send_json(message)
            try:
                await asyncio.wait_for(wake.wait(), interval)
            except asyncio.TimeoutError:
                pass
            wake.clear()

    tasks = [asyncio.create_task(receive()), asyncio.create_task(push())]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            error = task.exception()
            if error is not None and not isinstance(error, (WebSocketDisconnect, RuntimeError)):
                log.warning("dashboard feed ended: %r", error)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if websocket.client_state == WebSocketState.CONNECTED:
            try:
                await websocket.close()
            except RuntimeError:
                pass
