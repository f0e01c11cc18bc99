"""The webhook notifier against a real local HTTP receiver: payloads, retries with backoff,
a hanging receiver that never holds up ``notify``, a full queue, absolute URLs, repeats of a
firing alert; and through a real server (SQLite and Postgres): a firing alert notified again
every repeat interval and after a restart."""

from __future__ import annotations

import json
import threading
import time
import uuid
from dataclasses import replace
from datetime import datetime, timezone
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from app.alerts.service import AlertTransition
from app.alerts.webhooks import NOT_ENDED, WebhookNotifier
from conftest import ServerProcess, stream_frames

STARTED = datetime(2026, 3, 1, 12, 0, 0, tzinfo=timezone.utc)
FIRED = datetime(2026, 3, 1, 12, 1, 0, tzinfo=timezone.utc)
RESOLVED = datetime(2026, 3, 1, 12, 5, 30, 250000, tzinfo=timezone.utc)


def transition(alert_id: int = 7, old: str | None = "pending", new: str = "firing", **changes) -> AlertTransition:
    base = AlertTransition(
        alert_id=alert_id, device_id=3, device_name="arm-1", kind="rising", sensors=("elbow_load", "elbow_position"),
        severity="critical", old_state=old, new_state=new, summary="arm-1: step sizes rising on elbow_load",
        statistic=4.25, threshold=3.0, p_value=0.0012, baseline_version=2, started_at=STARTED,
        fired_at=FIRED if new == "firing" or old == "firing" else None,
        resolved_at=RESOLVED if new == "resolved" else None, at=FIRED, device_t=60.0,
    )
    return replace(base, **changes)


class Receiver:
    """A webhook receiver over real HTTP. Paths: /ok answers 200; /flaky answers 503 to the
    first ``flaky_failures`` requests; /refuse answers 400; /hang waits for ``release``."""

    def __init__(self):
        self.requests: list[tuple[str, float, dict]] = []
        self.lock = threading.Lock()
        self.flaky_failures = 2
        self.release, self.arrived = threading.Event(), threading.Event()
        self.notify_returned = threading.Event()
        self.answered_after_notify_returned: list[bool] = []
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with receiver.lock:
                    receiver.requests.append((self.path, time.monotonic(), body))
                    n_seen = sum(1 for path, _, _ in receiver.requests if path == self.path)
                status = 200
                if self.path == "/flaky" and n_seen <= receiver.flaky_failures:
                    status = 503
                elif self.path == "/refuse":
                    status = 400
                elif self.path == "/hang":
                    receiver.arrived.set()
                    # Bounded, so that a notifier that (wrongly) waits for us cannot hang the test.
                    receiver.release.wait(20)
                    receiver.answered_after_notify_returned.append(receiver.notify_returned.is_set())
                self.send_response(status)
                self.send_header("Content-Length", "0")
                self.end_headers()

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.server.server_port}{path}"

    def received(self, path: str) -> list[tuple[float, dict]]:
        with self.lock:
            return [(at, body) for p, at, body in self.requests if p == path]

    def close(self):
        self.release.set()
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver():
    receiver = Receiver()
    yield receiver
    receiver.close()


@pytest.fixture
def make_notifier():
    made = []

    def make(*urls, **options) -> WebhookNotifier:
        notifier = WebhookNotifier(list(urls), **{"backoff_seconds": 0.05, "timeout_seconds": 30, **options})
        notifier.start()
        made.append(notifier)
        return notifier

    yield make
    for notifier in made:
        notifier.stop(timeout=5)


def wait_for(predicate, what: str, timeout: float = 30.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_firing_and_resolved_payloads_carry_the_alert(receiver, make_notifier):
    notifier = make_notifier(receiver.url("/ok"))
    notifier.notify([transition(old=None, new="pending"), transition()])  # opened, then fired
    wait_for(lambda: len(receiver.received("/ok")) == 1, "the firing notification")
    notifier.notify([transition(old="firing", new="resolved")])
    wait_for(lambda: len(receiver.received("/ok")) == 2, "the resolved notification")
    (_, firing), (_, resolved) = receiver.received("/ok")

    assert firing["version"] == "4" and firing["status"] == "firing" and len(firing["alerts"]) == 1
    [alert] = firing["alerts"]
    assert alert["status"] == "firing"
    assert alert["labels"] == {"alertname": "hordewatch_rising", "device_id": "3", "device": "arm-1",
                               "kind": "rising", "severity": "critical", "sensors": "elbow_load,elbow_position"}
    annotations = alert["annotations"]
    assert annotations["summary"] == "arm-1: step sizes rising on elbow_load"
    assert (annotations["statistic"], annotations["threshold"], annotations["p_value"],
            annotations["baseline_version"]) == ("4.25", "3.0", "0.0012", "2")
    assert "arm-1" in annotations["description"] and "elbow_position" in annotations["description"]
    assert alert["startsAt"] == "2026-03-01T12:00:00Z" and alert["endsAt"] == NOT_ENDED

    assert resolved["status"] == "resolved"
    [ended] = resolved["alerts"]
    assert ended["status"] == "resolved" and ended["endsAt"] == "2026-03-01T12:05:30.250000Z"
    assert ended["startsAt"] == alert["startsAt"] and ended["labels"] == alert["labels"]
    assert ended["fingerprint"] == alert["fingerprint"]
    assert notifier.stats["delivered"] == 2 and notifier.stats["failed"] == 0


def test_alerts_that_never_fired_are_not_sent(receiver, make_notifier):
    notifier = make_notifier(receiver.url("/ok"))
    notifier.notify([transition(alert_id=1, old=None, new="pending")])
    notifier.notify([transition(alert_id=1, old="pending", new="resolved")])
    notifier.notify([transition(alert_id=2, old=None, new="firing", p_value=None, baseline_version=None)])
    wait_for(lambda: notifier.stats["delivered"] == 1, "the one notification")
    [(_, body)] = receiver.received("/ok")  # one receiver queue, in order: nothing came before
    [alert] = body["alerts"]
    assert alert["annotations"]["alert_id"] == "2"
    assert alert["annotations"]["p_value"] == "" and alert["annotations"]["baseline_version"] == ""
    assert notifier.stats["queued"] == 1


def test_a_failing_receiver_gets_it_on_the_third_attempt_with_backoff(receiver, make_notifier):
    notifier = make_notifier(receiver.url("/flaky"), backoff_seconds=0.2, max_attempts=5)
    notifier.notify([transition()])
    wait_for(lambda: notifier.stats["delivered"] == 1, "the delivery")
    attempts = receiver.received("/flaky")
    assert len(attempts) == 3
    assert attempts[0][1] == attempts[1][1] == attempts[2][1]  # the same notification each time
    (first, _), (second, _), (third, _) = attempts
    assert second - first >= 0.2 and third - second >= 0.4  # the backoff doubles
    assert notifier.stats == {"queued": 1, "delivered": 1, "retried": 2, "failed": 0, "dropped": 0, "repeated": 0}


def test_attempts_stop_at_max_attempts_and_a_refusal_is_not_retried(receiver, make_notifier):
    receiver.flaky_failures = 10
    flaky = make_notifier(receiver.url("/flaky"), max_attempts=3)
    refusing = make_notifier(receiver.url("/refuse"), max_attempts=3)
    flaky.notify([transition()])
    refusing.notify([transition()])
    wait_for(lambda: flaky.stats["failed"] == 1 and refusing.stats["failed"] == 1, "both to give up")
    assert len(receiver.received("/flaky")) == 3
    assert len(receiver.received("/refuse")) == 1  # 400: sending it again would not help


def test_a_hanging_receiver_does_not_hold_up_notify_nor_the_other_receivers(receiver, make_notifier):
    notifier = make_notifier(receiver.url("/hang"), receiver.url("/ok"))
    notifier.notify([transition(alert_id=1)])
    receiver.notify_returned.set()
    assert receiver.arrived.wait(30), "the hanging receiver never got the request"
    wait_for(lambda: len(receiver.received("/ok")) == 1, "the other receiver's delivery")
    assert receiver.answered_after_notify_returned == []  # /hang is still holding its answer
    notifier.notify([transition(alert_id=2)])  # queued behind the hanging one, returns at once too
    receiver.release.set()
    wait_for(lambda: len(receiver.received("/hang")) == 2, "the queued delivery to /hang")
    wait_for(lambda: notifier.stats["delivered"] == 4, "every delivery")
    assert receiver.answered_after_notify_returned[0] is True


def test_a_full_queue_drops_and_counts(receiver, make_notifier):
    notifier = make_notifier(receiver.url("/hang"), queue_size=1)
    notifier.notify([transition(alert_id=1)])
    assert receiver.arrived.wait(30)  # the worker holds it: the queue is empty again
    for alert_id in (2, 3, 4):
        notifier.notify([transition(alert_id=alert_id)])
    assert notifier.stats["queued"] == 2 and notifier.stats["dropped"] == 2
    receiver.release.set()
    wait_for(lambda: notifier.stats["delivered"] == 2, "the two queued deliveries")
    delivered = [body["alerts"][0]["annotations"]["alert_id"] for _, body in receiver.received("/hang")]
    assert delivered == ["1", "2"]


def test_stop_gives_up_retrying(receiver):
    receiver.flaky_failures = 100
    notifier = WebhookNotifier([receiver.url("/flaky")], max_attempts=50, backoff_seconds=30, timeout_seconds=5)
    notifier.start()
    notifier.notify([transition()])
    wait_for(lambda: len(receiver.received("/flaky")) == 1, "the first attempt")
    notifier.stop(timeout=10)  # without giving up, the next attempt would come in 30 s
    assert notifier.stats["failed"] == 1 and len(receiver.received("/flaky")) == 1


def test_generator_url_is_absolute_and_external_url_is_the_servers(receiver, make_notifier):
    notifier = make_notifier(receiver.url("/ok"), external_url="https://hordewatch.example.org/")
    notifier.notify([transition(alert_id=7)])
    wait_for(lambda: len(receiver.received("/ok")) == 1, "the notification")
    [(_, body)] = receiver.received("/ok")
    assert body["externalURL"] == "https://hordewatch.example.org"
    assert body["alerts"][0]["generatorURL"] == "https://hordewatch.example.org/api/alerts/7"


def test_the_settings_give_the_external_url_default_and_set():
    from app.config import Settings

    notifier = WebhookNotifier.from_settings(Settings(_env_file=None, host="10.1.2.3", port=8123))
    assert notifier.external_url == "http://10.1.2.3:8123"
    notifier = WebhookNotifier.from_settings(Settings(_env_file=None, external_url="https://hw.example.org/x/"))
    assert notifier.external_url == "https://hw.example.org/x"
    with pytest.raises(ValueError, match="external URL"):
        Settings(_env_file=None, external_url="hw.example.org")


def test_a_firing_alert_is_notified_again_each_repeat_interval_until_it_resolves(receiver, make_notifier):
    firing = [transition(alert_id=7, old="firing", new="firing")]
    notifier = make_notifier(receiver.url("/ok"), repeat_seconds=0.5, firing_alerts=lambda: list(firing))
    # Found firing at the first look after start (as after a restart): notified at once.
    wait_for(lambda: len(receiver.received("/ok")) == 1, "the notification at start")
    wait_for(lambda: len(receiver.received("/ok")) == 3, "two repeats")
    times = [at for at, _ in receiver.received("/ok")]
    # Queued 0.5 s apart; delivered with some latency each (not every 0.05 s look, not in a burst).
    assert all(later - earlier >= 0.3 for earlier, later in zip(times, times[1:])), times
    for _, body in receiver.received("/ok"):
        assert body["status"] == "firing" and [a["annotations"]["alert_id"] for a in body["alerts"]] == ["7"]
    firing.clear()
    notifier.notify([transition(alert_id=7, old="firing", new="resolved")])
    wait_for(lambda: receiver.received("/ok")[-1][1]["status"] == "resolved", "the resolved notification")
    count = len(receiver.received("/ok"))
    time.sleep(1.5)
    assert len(receiver.received("/ok")) == count  # no repeat after it resolved
    assert notifier.stats["repeated"] == 3


def test_a_fresh_firing_notification_restarts_the_repeat_interval(receiver, make_notifier):
    firing: list = []
    notifier = make_notifier(receiver.url("/ok"), repeat_seconds=1.0, firing_alerts=lambda: list(firing))
    time.sleep(0.3)
    firing.append(transition(alert_id=9, old="firing", new="firing"))
    notifier.notify([transition(alert_id=9, old="pending", new="firing")])
    wait_for(lambda: len(receiver.received("/ok")) == 2, "the firing notification and one repeat")
    (first, _), (second, _) = receiver.received("/ok")
    assert second - first >= 0.95  # the repeat waited a whole interval after the firing one


# ------------------------------------------------------------- through a real server
@pytest.fixture
def hook_server(database_url, tmp_path, receiver):
    servers = []

    def start(**env) -> ServerProcess:
        process = ServerProcess(database_url, tmp_path / "data", {
            "HORDEWATCH_WEBHOOK_URLS": json.dumps([receiver.url("/ok")]),
            "HORDEWATCH_EXTERNAL_URL": "https://hordewatch.example.org",
            "HORDEWATCH_NO_DATA_SECONDS": "1", "HORDEWATCH_NO_DATA_CHECK_SECONDS": "0.2", **env})
        process.start()
        servers.append(process)
        return process

    yield start
    for process in servers:
        process.stop()


def test_a_firing_alert_is_notified_again_by_the_server_and_after_its_restart(hook_server, receiver, mpl_session):
    server = hook_server(HORDEWATCH_WEBHOOK_REPEAT_SECONDS="2")
    device, token = server.create_device(name=f"hooked-{uuid.uuid4().hex[:6]}")
    stream_frames(server, device["id"], token, mpl_session.frames(0, 5))

    def notifications():
        return [body for _, body in receiver.received("/ok")
                if body["alerts"][0]["labels"]["device_id"] == str(device["id"])]

    wait_for(lambda: len(notifications()) >= 1, "the no_data alert's notification")  # silent for 1 s
    wait_for(lambda: len(notifications()) >= 2, "its repeat 2 s later")
    first, repeat = notifications()[:2]
    assert first["status"] == repeat["status"] == "firing"
    assert first["externalURL"] == "https://hordewatch.example.org"
    [alert] = first["alerts"]
    assert alert["labels"]["kind"] == "no_data"
    assert alert["generatorURL"] == f"https://hordewatch.example.org/api/alerts/{alert['annotations']['alert_id']}"
    assert repeat["alerts"][0]["fingerprint"] == alert["fingerprint"]
    server.stop()

    before = len(notifications())
    again = hook_server(HORDEWATCH_WEBHOOK_REPEAT_SECONDS="3600")  # no repeat due: the restart notifies
    wait_for(lambda: len(notifications()) > before, "the notification after the restart")
    after_restart = notifications()[before]
    assert after_restart["status"] == "firing"
    assert after_restart["alerts"][0]["fingerprint"] == alert["fingerprint"]
    # Readings again: resolved, notified once, and never repeated after.
    stream_frames(again, device["id"], token, mpl_session.frames(5, 10))
    wait_for(lambda: notifications()[-1]["status"] == "resolved", "the resolved notification")
