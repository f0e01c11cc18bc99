"""Webhook notifications: an Alertmanager-like POST when an alert fires and when it resolves.

Each receiver URL has its own thread and bounded queue: ``notify`` only puts on the queues
and returns, so a slow, failing or hanging receiver never holds up the learner that called
it, nor the other receivers. A delivery is retried with exponential backoff on connection
errors, timeouts, 408, 429 and 5xx; other answers are final. When a queue is full the new
notification is dropped, counted and logged.

Repeats (Alertmanager's ``repeat_interval``): an alert still firing ``repeat_seconds`` after
its last notification is notified again, and every alert firing when the server starts is
notified once soon after the start (the previous process may have died before delivering;
receivers deduplicate by fingerprint). The firing alerts are read from the database by
:class:`FiringAlerts`; when each was last notified is kept in memory only (no column), which
is why a restart notifies them all once.

``generatorURL`` is absolute (``external_url`` + ``/api/alerts/<id>``) and ``externalURL``
is ``external_url`` (the ``external_url`` setting, by default ``http://<host>:<port>``).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from datetime import datetime, timezone

import httpx
from sqlalchemy import select

from app.alerts.models import Alert
from app.alerts.service import AlertTransition, kind_words
from app.config import Settings
from app.database import make_engine, make_session_factory
from app.devices.models import Device

log = logging.getLogger("hordewatch.alerts.webhooks")

#: Alertmanager's "not ended" endsAt.
NOT_ENDED = "0001-01-01T00:00:00Z"
RETRIED_STATUSES = {408, 429}


def _rfc3339(moment: datetime | None) -> str:
    if moment is None:
        return NOT_ENDED
    return moment.astimezone(timezone.utc).isoformat().replace("+00:00", "Z")


def _text(value) -> str:
    # Alertmanager's labels and annotations are string to string; receivers built for it
    # (Go structs, templates) expect strings, so numbers are sent as text and None as "".
    return "" if value is None else str(value)


def alert_entry(transition: AlertTransition, external_url: str = "") -> dict:
    """One alert of a payload, as Alertmanager sends it."""
    status = "resolved" if transition.new_state == "resolved" else "firing"
    sensors = ",".join(transition.sensors)
    description = (f"Device {transition.device_name!r} (id {transition.device_id}): {kind_words(transition.kind)}"
                   + (f" on {', '.join(transition.sensors)}" if transition.sensors else "")
                   + (f": {transition.evidence}" if transition.evidence else "")
                   + f"; statistic {transition.statistic:.6g}, threshold {transition.threshold:.6g}"
                   + (f", p-value {transition.p_value:.3g}" if transition.p_value is not None else "")
                   + (f", baseline v{transition.baseline_version}" if transition.baseline_version is not None else "")
                   + f". Alert {transition.alert_id} {status}.")
    return {
        "status": status,
        "labels": {
            "alertname": f"hordewatch_{transition.kind}",
            "device_id": str(transition.device_id),
            "device": transition.device_name,
            "kind": transition.kind,
            "severity": transition.severity,
            "sensors": sensors,
        },
        "annotations": {
            "summary": transition.summary,
            "description": description,
            "statistic": _text(transition.statistic),
            "threshold": _text(transition.threshold),
            "p_value": _text(transition.p_value),
            "baseline_version": _text(transition.baseline_version),
            "evidence": _text(transition.evidence),
            "alert_id": str(transition.alert_id),
        },
        "startsAt": _rfc3339(transition.started_at),
        "endsAt": _rfc3339(transition.resolved_at if status == "resolved" else None),
        "generatorURL": f"{external_url}/api/alerts/{transition.alert_id}",
        "fingerprint": transition.fingerprint,
    }


def webhook_payload(transitions: list[AlertTransition], external_url: str = "") -> dict:
    """The Alertmanager webhook (version 4) body for these alerts, all of one status.
    ``external_url``: the server's URL (externalURL; generatorURL is built on it)."""
    external_url = external_url.rstrip("/")
    entries = [alert_entry(transition, external_url) for transition in transitions]
    status = "firing" if any(entry["status"] == "firing" for entry in entries) else "resolved"
    common = dict(entries[0]["labels"]) if entries else {}
    for entry in entries[1:]:
        common = {key: value for key, value in common.items() if entry["labels"].get(key) == value}
    return {
        "version": "4", "receiver": "hordewatch", "status": status, "alerts": entries,
        "groupKey": f"hordewatch:{status}", "groupLabels": {}, "commonLabels": common,
        "commonAnnotations": {}, "externalURL": external_url, "truncatedAlerts": 0,
    }


def notified(transitions: Iterable[AlertTransition]) -> tuple[list[AlertTransition], list[AlertTransition]]:
    """The transitions a receiver hears of: (became firing, resolved after firing).
    Opening a pending alert, and resolving one that never fired, are not sent."""
    firing, resolved = [], []
    for transition in transitions:
        if transition.new_state == "firing" and transition.old_state != "firing":
            firing.append(transition)
        elif transition.new_state == "resolved" and transition.fired_at is not None:
            resolved.append(transition)
    return firing, resolved


def redacted(url: str) -> str:
    """scheme://host[:port] only: a receiver URL may carry a secret in its path or query."""
    try:
        parsed = httpx.URL(url)
        return f"{parsed.scheme}://{parsed.host}" + (f":{parsed.port}" if parsed.port else "")
    except Exception:
        return "<invalid url>"


class _Receiver:
    """One receiver URL: its queue, its thread and its HTTP client."""

    def __init__(self, notifier: "WebhookNotifier", url: str, queue_size: int):
        self.notifier = notifier
        self.url = url
        self.queue: queue.Queue[dict] = queue.Queue(maxsize=queue_size)
        self.thread = threading.Thread(target=self._run, name=f"webhook {redacted(url)}", daemon=True)

    def _run(self) -> None:
        notifier = self.notifier
        with httpx.Client(timeout=notifier.timeout_seconds, follow_redirects=False) as client:
            while True:
                try:
                    payload = self.queue.get(timeout=0.1)
                except queue.Empty:
                    if notifier._stopping.is_set():
                        return
                    continue
                try:
                    self._deliver(client, payload)
                except Exception:  # a bug here must not end deliveries for good
                    log.exception("webhook delivery to %s failed unexpectedly", redacted(self.url))
                    notifier._count("failed")

    def _deliver(self, client: httpx.Client, payload: dict) -> None:
        notifier = self.notifier
        body = json.dumps(payload).encode()
        reason = ""
        for attempt in range(1, notifier.max_attempts + 1):
            if attempt > 1:
                notifier._count("retried")
            try:
                response = client.post(self.url, content=body, headers={"Content-Type": "application/json"})
                if response.is_success:
                    notifier._count("delivered")
                    return
                reason = f"HTTP {response.status_code}"
                if response.status_code < 500 and response.status_code not in RETRIED_STATUSES:
                    break  # the receiver refuses this request: sending it again will not help
            except httpx.HTTPError as error:
                reason = f"{type(error).__name__}: {error}"
            if attempt < notifier.max_attempts:
                # Waiting on the stop event: at shutdown the retries are given up at once.
                if notifier._stopping.wait(notifier.backoff_seconds * 2 ** (attempt - 1)):
                    break
        notifier._count("failed")
        log.warning("webhook %s to %s not delivered after %d attempt(s): %s", payload["status"],
                    redacted(self.url), attempt, reason)


def firing_transition(alert: Alert, device_name: str, at: datetime) -> AlertTransition:
    """A firing alert as a notification of it (firing -> firing: a repeat)."""
    return AlertTransition(
        alert_id=alert.id, device_id=alert.device_id, device_name=device_name, kind=alert.kind,
        sensors=tuple(alert.sensors), severity=alert.severity, old_state="firing", new_state="firing",
        summary=alert.summary, statistic=alert.statistic, threshold=alert.threshold, p_value=alert.p_value,
        baseline_version=alert.baseline_version, started_at=alert.started_at, fired_at=alert.fired_at,
        resolved_at=None, at=at, device_t=alert.last_seen_t, evidence=alert.evidence)


class FiringAlerts:
    """Reads the alerts firing now from the database (its own small engine, made on first use)."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self._engine = None
        self._session_factory = None

    def __call__(self) -> list[AlertTransition]:
        if self._session_factory is None:
            self._engine = make_engine(self.settings)
            self._session_factory = make_session_factory(self._engine)
        now = datetime.now(timezone.utc)
        with self._session_factory() as session:
            rows = session.execute(select(Alert, Device.name).join(Device, Device.id == Alert.device_id)
                                   .where(Alert.state == "firing").order_by(Alert.id)).all()
            return [firing_transition(alert, name, now) for alert, name in rows]

    def close(self) -> None:
        if self._engine is not None:
            self._engine.dispose()


class WebhookNotifier:
    """Sends alert notifications to every configured receiver, never blocking the caller.

    ``stats`` counts queued, delivered, retried (attempts after the first), failed and
    dropped (queue full, or still queued at shutdown) notifications, over all receivers, and
    repeated (repeat notifications queued, each counted in queued too).

    ``firing_alerts`` (with ``repeat_seconds``): a callable returning the alerts firing now;
    a thread re-notifies each one ``repeat_seconds`` after its last notification, and every
    one it finds at its first look after start.
    """

    def __init__(self, urls: list[str], max_attempts: int = 5, backoff_seconds: float = 1.0,
                 timeout_seconds: float = 5.0, queue_size: int = 1000, external_url: str = "",
                 repeat_seconds: float | None = None,
                 firing_alerts: Callable[[], list[AlertTransition]] | None = None):
        self.max_attempts = max_attempts
        self.backoff_seconds = backoff_seconds
        self.timeout_seconds = timeout_seconds
        self.external_url = external_url.rstrip("/")
        self.repeat_seconds = repeat_seconds
        self.firing_alerts = firing_alerts
        self._stopping = threading.Event()
        self._stats_lock = threading.Lock()
        self.stats = {"queued": 0, "delivered": 0, "retried": 0, "failed": 0, "dropped": 0, "repeated": 0}
        self._receivers = [_Receiver(self, url, queue_size) for url in urls]
        self._started = False
        # Repeats: when each firing alert was last notified (monotonic), and the alerts whose
        # resolution was notified (a repeat read before it must not follow it).
        self._notified_lock = threading.Lock()
        self._last_notified: dict[int, float] = {}
        self._resolved: set[int] = set()
        self._repeater = threading.Thread(target=self._repeat, name="webhook repeats", daemon=True)

    @classmethod
    def from_settings(cls, settings: Settings) -> "WebhookNotifier":
        return cls(settings.webhook_urls, settings.webhook_max_attempts, settings.webhook_backoff_seconds,
                   settings.webhook_timeout_seconds, settings.webhook_queue_size,
                   external_url=settings.resolved_external_url, repeat_seconds=settings.webhook_repeat_seconds,
                   firing_alerts=FiringAlerts(settings) if settings.webhook_urls else None)

    def _count(self, what: str, n: int = 1) -> None:
        with self._stats_lock:
            self.stats[what] += n

    def start(self) -> None:
        self._started = True
        for receiver in self._receivers:
            receiver.thread.start()
        if self._receivers and self.firing_alerts is not None and self.repeat_seconds:
            self._repeater.start()

    def notify(self, transitions: Iterable[AlertTransition]) -> None:
        """Queue the notifications these transitions call for, to every receiver; return at once."""
        if not self._receivers or self._stopping.is_set():
            return
        firing, resolved = notified(transitions)
        with self._notified_lock:
            now = time.monotonic()
            for transition in firing:
                self._last_notified[transition.alert_id] = now
            for transition in resolved:
                self._last_notified.pop(transition.alert_id, None)
                self._resolved.add(transition.alert_id)
            for group in (firing, resolved):
                if group:
                    self._queue(webhook_payload(group, self.external_url))

    def _repeat_due(self) -> None:
        """Queue one notification of the firing alerts not notified for repeat_seconds (all of
        them at the first look after start)."""
        firing = self.firing_alerts()
        with self._notified_lock:
            now = time.monotonic()
            ids = {transition.alert_id for transition in firing}
            for alert_id in [alert_id for alert_id in self._last_notified if alert_id not in ids]:
                del self._last_notified[alert_id]  # resolved (or deleted) meanwhile
            due = [transition for transition in firing if transition.alert_id not in self._resolved
                   and now - self._last_notified.get(transition.alert_id, -float("inf")) >= self.repeat_seconds]
            # A resolution notified while the database still read firing is kept until it reads
            # resolved too (then no repeat can follow it): the set stays as small as that.
            self._resolved &= ids
            if not due:
                return
            for transition in due:
                self._last_notified[transition.alert_id] = now
            self._count("repeated", len(due))
            self._queue(webhook_payload(due, self.external_url))

    def _repeat(self) -> None:
        # A short look-again period, so that a repeat is late by at most a tenth of the interval.
        every = min(self.repeat_seconds / 10, 10.0)
        failing = False
        while not self._stopping.is_set():
            try:
                self._repeat_due()
                failing = False
            except Exception as error:  # the database may be away for a while: try again
                if not failing:
                    log.warning("webhook repeats: could not read the firing alerts: %s", error)
                failing = True
            if self._stopping.wait(every):
                return

    def _queue(self, payload: dict) -> None:
        for receiver in self._receivers:
            try:
                receiver.queue.put_nowait(payload)
                self._count("queued")
            except queue.Full:
                self._count("dropped")
                log.warning("webhook queue of %s is full (%d): a %s notification of %d alert(s) was dropped",
                            redacted(receiver.url), receiver.queue.maxsize, payload["status"],
                            len(payload["alerts"]))

    def stop(self, timeout: float | None = None) -> None:
        """Send what is queued (one attempt each, no more retries) for up to ``timeout`` seconds
        (default: the request timeout plus one second), then give up on the rest."""
        self._stopping.set()
        if isinstance(self.firing_alerts, FiringAlerts):
            if self._repeater.is_alive():
                self._repeater.join(5.0)
            self.firing_alerts.close()
        if not self._started:
            return
        deadline = time.monotonic() + (self.timeout_seconds + 1.0 if timeout is None else timeout)
        for receiver in self._receivers:
            receiver.thread.join(max(0.0, deadline - time.monotonic()))
        left = sum(receiver.queue.qsize() for receiver in self._receivers)
        if left:
            self._count("dropped", left)
            log.warning("%d webhook notification(s) not delivered at shutdown", left)
