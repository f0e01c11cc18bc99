"""Issue 15's backend features on a real server (SQLite and Postgres): named API tokens and
their roles, acknowledgement by a named operator, silences (marked in REST and in the dashboard
feed, no webhook sent, repeats skipped, notified again once expired), ingest token rotation,
the detection state in /metrics, and downsampled predictions."""

from __future__ import annotations

import asyncio
import hashlib
import json
import time
import uuid
from datetime import datetime, timedelta, timezone

import httpx
import pytest
from sqlalchemy import create_engine, text
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from webhook_receiver import HookReceiver
from conftest import ADMIN_TOKEN, stream_frames

VIEWER_TOKEN = "test-viewer-token-" + uuid.uuid4().hex
WARMUP, SPAN = 100, 400  # steps: a baseline early in a short stream (histograms every 50 steps)


@pytest.fixture(scope="module")
def hook():
    receiver = HookReceiver()
    yield receiver
    receiver.close()


@pytest.fixture(scope="module")
def server_env(hook):
    return {"HORDEWATCH_VIEWER_TOKEN": VIEWER_TOKEN, "HORDEWATCH_WEBHOOK_URLS": json.dumps([hook.url]),
            "HORDEWATCH_WEBHOOK_BACKOFF_SECONDS": "0.1", "HORDEWATCH_WEBHOOK_REPEAT_SECONDS": "1",
            "HORDEWATCH_NO_DATA_SECONDS": "1", "HORDEWATCH_NO_DATA_CHECK_SECONDS": "0.2",
            "HORDEWATCH_DASHBOARD_PUSH_INTERVAL_SECONDS": "0.2",
            "HORDEWATCH_BASELINE_WARMUP_STEPS": str(WARMUP), "HORDEWATCH_BASELINE_SPAN_STEPS": str(SPAN)}


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def wait_for(predicate, what: str, timeout: float = 60.0, server=None):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}" + (f"\n{server.log()}" if server else ""))
        time.sleep(0.05)


@pytest.fixture(scope="module")
def tokens(server):
    """A named operator and a named viewer token: {role: created response}."""
    made = {}
    with server.http() as http:
        for role in ("operator", "viewer"):
            response = http.post("/api/tokens", json={"name": f"{role}-{uuid.uuid4().hex[:6]}", "role": role})
            assert response.status_code == 201, response.text
            made[role] = response.json()
    return made


# ----------------------------------------------------------------------------- tokens
def test_a_named_token_is_created_shown_once_listed_and_stored_hashed(server, tokens):
    operator = tokens["operator"]
    assert set(operator) == {"id", "name", "role", "created_at", "token"} and operator["role"] == "operator"
    with server.http() as http:
        listed = {token["id"]: token for token in http.get("/api/tokens").json()}
        assert operator["id"] in listed and "token" not in listed[operator["id"]]
        assert listed[operator["id"]]["revoked_at"] is None
        # Using it records its use.
        assert http.get("/api/devices", headers=bearer(operator["token"])).status_code == 200
        used = {token["id"]: token for token in http.get("/api/tokens").json()}[operator["id"]]
        assert used["last_used_at"] is not None
        # Names are unique, and the bootstrap tokens' names are taken.
        for name in (operator["name"], "admin", "viewer"):
            response = http.post("/api/tokens", json={"name": name, "role": "viewer"})
            assert response.status_code == 409, response.text
        assert http.post("/api/tokens", json={"name": "x", "role": "root"}).status_code == 422
        assert http.post("/api/tokens", json={"name": "", "role": "viewer"}).status_code == 422
    engine = create_engine(server.database_url)
    try:
        with engine.connect() as connection:
            rows = [dict(row._mapping) for row in connection.execute(text("SELECT * FROM api_tokens"))]
    finally:
        engine.dispose()
    [row] = [row for row in rows if row["id"] == operator["id"]]
    assert row["token_sha256"] == hashlib.sha256(operator["token"].encode()).hexdigest()
    for stored in rows:
        assert all(operator["token"] not in str(value) for value in stored.values())


def test_whoami_names_the_token_and_its_role(server, tokens):
    with httpx.Client(base_url=server.base_url, timeout=30) as http:
        for headers, expected in ((server.admin, {"name": "admin", "role": "admin"}),
                                  (bearer(VIEWER_TOKEN), {"name": "viewer", "role": "viewer"}),
                                  (bearer(tokens["operator"]["token"]),
                                   {"name": tokens["operator"]["name"], "role": "operator"}),
                                  (bearer(tokens["viewer"]["token"]),
                                   {"name": tokens["viewer"]["name"], "role": "viewer"})):
            assert http.get("/api/dashboard/whoami", headers=headers).json() == expected


def test_roles_limit_what_a_token_may_do(server, tokens):
    operator, viewer = bearer(tokens["operator"]["token"]), bearer(tokens["viewer"]["token"])
    with httpx.Client(base_url=server.base_url, timeout=30) as http:
        for headers in (operator, viewer):
            assert http.get("/api/alerts", headers=headers).status_code == 200
            assert http.get("/metrics", headers=headers).status_code == 200
            for method, path, body in (("POST", "/api/devices", {"name": "nope", "sensor_spec": "mpl-v3"}),
                                       ("POST", "/api/tokens", {"name": "escalate", "role": "admin"}),
                                       ("GET", "/api/tokens", None)):
                refused = http.request(method, path, json=body, headers=headers)
                assert refused.status_code == 403 and "admin" in refused.json()["detail"], refused.text
        ends = (datetime.now(timezone.utc) + timedelta(hours=1)).isoformat()
        silence = {"matchers": [{"name": "device", "value": "nobody"}], "ends_at": ends}
        assert http.post("/api/silences", json=silence, headers=viewer).status_code == 403
        created = http.post("/api/silences", json=silence, headers=operator)
        assert created.status_code == 201, created.text
        assert http.delete(f"/api/silences/{created.json()['id']}", headers=viewer).status_code == 403
        assert http.delete(f"/api/silences/{created.json()['id']}", headers=operator).json()["state"] == "expired"
        with server.http() as admin:
            assert http.get("/api/devices", headers=server.admin).status_code == 200
            assert admin.get("/api/silences", params={"state": "expired"}).json()[0]["id"] == created.json()["id"]


def test_a_revoked_token_is_refused_with_401(server):
    with server.http() as http:
        made = http.post("/api/tokens", json={"name": f"short-lived-{uuid.uuid4().hex[:6]}", "role": "admin"}).json()
        assert http.get("/api/devices", headers=bearer(made["token"])).status_code == 200
        assert http.delete(f"/api/tokens/{made['id']}").status_code == 204
        for method, path in (("GET", "/api/devices"), ("GET", "/api/tokens"), ("GET", "/api/dashboard/whoami")):
            refused = http.request(method, path, headers=bearer(made["token"]))
            assert refused.status_code == 401, refused.text
        assert {t["id"]: t for t in http.get("/api/tokens").json()}[made["id"]]["revoked_at"] is not None
        assert http.delete("/api/tokens/999999").status_code == 404


# --------------------------------------------------------- silences and acknowledging
@pytest.fixture(scope="module")
def silenced(server, hook, tokens, mpl_session):
    """A silence on one device's no_data alerts, made by the operator; that device and a control
    device each stream a few readings and go silent (no_data after 1 s)."""
    quiet, quiet_token = server.create_device(name=f"quiet-{uuid.uuid4().hex[:8]}")
    loud, loud_token = server.create_device(name=f"loud-{uuid.uuid4().hex[:8]}")
    ends = (datetime.now(timezone.utc) + timedelta(hours=1)).isoformat()
    with httpx.Client(base_url=server.base_url, timeout=30, headers=bearer(tokens["operator"]["token"])) as http:
        response = http.post("/api/silences", json={
            "matchers": [{"name": "device", "value": quiet["name"]},
                         {"name": "kind", "value": "no_.*", "is_regex": True}],
            "ends_at": ends, "comment": "maintenance"})
    assert response.status_code == 201, response.text
    silence = response.json()
    stream_frames(server, quiet["id"], quiet_token, mpl_session.frames(0, 5))
    stream_frames(server, loud["id"], loud_token, mpl_session.frames(0, 5))
    # The control device's alert is notified, and repeated (repeat interval 1 s).
    wait_for(lambda: len(hook.for_device(loud["name"])) >= 2, "the control device's notification and a repeat",
             server=server)
    return {"quiet": quiet, "loud": loud, "silence": silence}


def no_data_alert(server, device_id: int) -> dict:
    def find():
        with server.http() as http:
            items = http.get("/api/alerts", params={"device_id": device_id, "kind": "no_data"}).json()["items"]
        return items[0] if items and items[0]["state"] == "firing" else None
    return wait_for(find, f"device {device_id}'s firing no_data alert", server=server)


def test_a_silence_is_created_with_its_author_and_validated(server, silenced, tokens):
    silence = silenced["silence"]
    assert silence["created_by"] == tokens["operator"]["name"] and silence["state"] == "active"
    assert silence["comment"] == "maintenance" and silence["matchers"][1]["is_regex"] is True
    now = datetime.now(timezone.utc)
    with server.http() as http:
        assert http.get(f"/api/silences/{silence['id']}").json() == silence
        assert silence["id"] in [s["id"] for s in http.get("/api/silences", params={"state": "active"}).json()]
        for body, fragment in (
            ({"matchers": [], "ends_at": (now + timedelta(hours=1)).isoformat()}, "matchers"),
            ({"matchers": [{"name": "kind", "value": "("}], "is_regex": True,
              "ends_at": (now + timedelta(hours=1)).isoformat()}, "is_regex"),
            ({"matchers": [{"name": "kind", "value": "(", "is_regex": True}],
              "ends_at": (now + timedelta(hours=1)).isoformat()}, "regular expression"),
            # Matching runs in the learners' threads without a timeout: no catastrophic backtracking.
            ({"matchers": [{"name": "device", "value": "(a+)+$", "is_regex": True}],
              "ends_at": (now + timedelta(hours=1)).isoformat()}, "repetition inside a repetition"),
            ({"matchers": [{"name": "colour", "value": "red"}], "ends_at": (now + timedelta(hours=1)).isoformat()},
             "colour"),
            ({"matchers": [{"name": "kind", "value": "rising"}], "starts_at": (now + timedelta(hours=2)).isoformat(),
              "ends_at": (now + timedelta(hours=1)).isoformat()}, "after starts_at"),
            ({"matchers": [{"name": "kind", "value": "rising"}], "ends_at": "2026-01-01T00:00:00"}, "timezone"),
        ):
            response = http.post("/api/silences", json=body)
            assert response.status_code == 422, (body, response.text)
            assert fragment in json.dumps(response.json()["detail"]), (fragment, response.text)
        pending = http.post("/api/silences", json={"matchers": [{"name": "kind", "value": "rising"}],
                                                   "starts_at": (now + timedelta(hours=1)).isoformat(),
                                                   "ends_at": (now + timedelta(hours=2)).isoformat()}).json()
        assert pending["state"] == "pending"
        assert http.delete(f"/api/silences/{pending['id']}").json()["state"] == "expired"
        assert http.get("/api/silences/999999").status_code == 404


def test_a_silenced_alert_is_marked_and_not_notified_nor_repeated(server, hook, silenced):
    quiet, loud, silence = silenced["quiet"], silenced["loud"], silenced["silence"]
    alert = no_data_alert(server, quiet["id"])
    assert alert["silenced"] is True and alert["silenced_by"] == [silence["id"]]
    other = no_data_alert(server, loud["id"])
    assert other["silenced"] is False and other["silenced_by"] == []
    with server.http() as http:
        assert http.get(f"/api/alerts/{alert['id']}").json()["silenced_by"] == [silence["id"]]
        assert http.get(f"/api/devices/{quiet['id']}/alerts").json()["items"][0]["silenced"] is True
    # Two more repeat intervals: the control device is notified again, the silenced one never.
    seen = len(hook.for_device(loud["name"]))
    wait_for(lambda: len(hook.for_device(loud["name"])) >= seen + 2, "two more repeats of the control alert")
    assert hook.for_device(quiet["name"]) == []
    with server.http() as http:
        metrics = http.get("/metrics").text
    [line] = [line for line in metrics.splitlines() if line.startswith("hordewatch_webhook_notifications_silenced_total")]
    assert float(line.split()[-1]) >= 1


def test_the_dashboard_feed_marks_the_silenced_alert(server, silenced):
    alert = no_data_alert(server, silenced["quiet"]["id"])
    url = f"{server.base_url.replace('http://', 'ws://')}/ws/dashboard?token={ADMIN_TOKEN}"

    async def feed():
        async with connect(url, open_timeout=10) as socket:
            await socket.send(json.dumps({"type": "subscribe"}))
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                message = json.loads(await asyncio.wait_for(socket.recv(), 30))
                if message["type"] == "alerts":
                    for item in message["items"]:
                        if item["id"] == alert["id"]:
                            return item
        raise AssertionError("the feed never pushed the alert")

    item = asyncio.run(feed())
    assert item["silenced"] is True and item["silenced_by"] == [silenced["silence"]["id"]]


def test_an_operator_acknowledges_with_its_name_and_comment(server, tokens, silenced):
    alert = no_data_alert(server, silenced["loud"]["id"])
    operator = bearer(tokens["operator"]["token"])
    with httpx.Client(base_url=server.base_url, timeout=30) as http:
        refused = http.post(f"/api/alerts/{alert['id']}/acknowledge", headers=bearer(tokens["viewer"]["token"]))
        assert refused.status_code == 403
        too_long = http.post(f"/api/alerts/{alert['id']}/acknowledge", headers=operator, json={"comment": "x" * 501})
        assert too_long.status_code == 422
        acknowledged = http.post(f"/api/alerts/{alert['id']}/acknowledge", headers=operator,
                                 json={"comment": "cable reseated, watching it"})
        assert acknowledged.status_code == 200, acknowledged.text
        body = acknowledged.json()
        assert body["acknowledged_by"] == tokens["operator"]["name"]
        assert body["acknowledge_comment"] == "cable reseated, watching it" and body["acknowledged_at"]
        again = http.get(f"/api/alerts/{alert['id']}", headers=operator).json()
        assert (again["acknowledged_by"], again["acknowledge_comment"]) == (body["acknowledged_by"],
                                                                            body["acknowledge_comment"])


def test_an_expired_silence_unmarks_the_alert_and_it_is_notified_again(server, hook, silenced):
    quiet, silence = silenced["quiet"], silenced["silence"]
    alert = no_data_alert(server, quiet["id"])
    with server.http() as http:
        expired = http.delete(f"/api/silences/{silence['id']}")
        assert expired.status_code == 200 and expired.json()["state"] == "expired"
        assert datetime.fromisoformat(expired.json()["ends_at"]) <= datetime.now(timezone.utc)
        again = http.get(f"/api/alerts/{alert['id']}").json()
        assert again["silenced"] is False and again["silenced_by"] == []
        assert http.delete(f"/api/silences/{silence['id']}").json()["ends_at"] == expired.json()["ends_at"]
    # The repeat thread's next look finds it firing, not silenced, never notified: notified now.
    [(status, notified)] = wait_for(lambda: hook.for_device(quiet["name"]), "the notification after expiry")[:1]
    assert status == "firing" and notified["annotations"]["alert_id"] == str(alert["id"])


# --------------------------------------------------------------------- token rotation
def test_rotating_the_ingest_token_refuses_the_old_one_and_keeps_the_data(server, mpl_session):
    device, old_token = server.create_device(name=f"rotated-{uuid.uuid4().hex[:8]}")
    stream_frames(server, device["id"], old_token, mpl_session.frames(0, 20))
    url = server.ws_url(device["id"])

    async def scenario():
        async with connect(url, additional_headers=bearer(old_token), open_timeout=10) as socket:
            assert json.loads(await socket.recv())["type"] == "hello"
            async with httpx.AsyncClient(base_url=server.base_url, headers=server.admin, timeout=30) as http:
                viewer = await http.post(f"/api/devices/{device['id']}/ingest-token", headers=bearer(VIEWER_TOKEN))
                assert viewer.status_code == 403
                rotated = await http.post(f"/api/devices/{device['id']}/ingest-token")
                assert rotated.status_code == 200, rotated.text
            try:
                await asyncio.wait_for(socket.recv(), 10)
                raise AssertionError("the socket opened with the old token stayed open")
            except ConnectionClosed as closed:
                assert closed.rcvd is not None and closed.rcvd.code == 4401 and "rotated" in closed.rcvd.reason
        try:
            async with connect(url, additional_headers=bearer(old_token), open_timeout=10):
                raise AssertionError("the old token opened a socket")
        except InvalidStatus as refused:
            assert refused.response.status_code == 401
        return rotated.json()["ingest_token"]

    new_token = asyncio.run(scenario())
    assert new_token != old_token
    stream_frames(server, device["id"], new_token, mpl_session.frames(20, 40))
    with server.http() as http:
        readings = http.get(f"/api/devices/{device['id']}/readings").json()
        assert readings["seq"] == list(range(40))  # the readings before the rotation are kept
        assert http.post("/api/devices/999999/ingest-token").status_code == 404


# ------------------------------------------------------------------ metrics, history
@pytest.fixture(scope="module")
def learned(server, mpl_session):
    """A device that streamed past its warm-up and baseline span (a baseline is active)."""
    device, token = server.create_device(name=f"metered-{uuid.uuid4().hex[:8]}")
    n = WARMUP + SPAN + 300
    stream_frames(server, device["id"], token, mpl_session.frames(0, n), batch=50)
    server.wait_learned(device["id"], n - 1, timeout=300)

    def baseline():
        with server.http() as http:
            status = http.get(f"/api/devices/{device['id']}/baseline-status").json()
        return status if status["state"] == "active" else None

    status = wait_for(baseline, "an active baseline", server=server)
    return device, n, status


def metric(text_: str, name: str, **labels) -> float | None:
    for line in text_.splitlines():
        if line.startswith(name + "{") and all(f'{key}="{value}"' in line for key, value in labels.items()):
            return float(line.rsplit(" ", 1)[1])
    return None


def test_metrics_carry_each_devices_detection_state_and_open_alerts(server, learned, silenced):
    device, _, status = learned
    with server.http() as http:
        divergence = http.get(f"/api/devices/{device['id']}/divergence", params={"newest": "true", "limit": 1}).json()
        metrics = http.get("/metrics").text
        fresh, _ = server.create_device(name=f"fresh-{uuid.uuid4().hex[:8]}")
        fresh_metrics = http.get("/metrics").text
    labels = {"device_id": device["id"], "device": device["name"]}
    assert divergence["statistic"][-1] is not None
    assert metric(metrics, "hordewatch_device_statistic", **labels) == pytest.approx(divergence["statistic"][-1])
    assert metric(metrics, "hordewatch_device_threshold", **labels) == pytest.approx(divergence["threshold"][-1])
    assert metric(metrics, "hordewatch_device_baseline_active", **labels) == 1
    assert metric(metrics, "hordewatch_device_baseline_version", **labels) == status["version"]
    fresh_labels = {"device_id": fresh["id"], "device": fresh["name"]}
    assert metric(fresh_metrics, "hordewatch_device_baseline_active", **fresh_labels) == 0
    assert metric(fresh_metrics, "hordewatch_device_statistic", **fresh_labels) is None
    loud = silenced["loud"]
    assert metric(metrics, "hordewatch_alerts_open", device_id=loud["id"], kind="no_data", severity="warning",
                  state="firing") == 1
    assert metric(metrics, "hordewatch_alerts_open", device_id=loud["id"], kind="rising", severity="critical",
                  state="firing") == 0


def test_predictions_are_downsampled_to_at_most_max_points(server, learned):
    device, n, _ = learned
    path = f"/api/devices/{device['id']}/predictions"
    with server.http() as http:
        full = http.get(path, params={"limit": 10_000, "sensor": device["sensors"][0]["name"]}).json()
        assert len(full["seq"]) == n
        thinned = http.get(path, params={"limit": 10_000, "max_points": 100,
                                         "sensor": device["sensors"][0]["name"]}).json()
        k = -(-n // 100)
        assert thinned["seq"] == full["seq"][::k] and len(thinned["seq"]) <= 100
        by_seq = dict(zip(full["seq"], full["sensors"][0]["reading"]))
        assert thinned["sensors"][0]["reading"] == [by_seq[seq] for seq in thinned["seq"]]
        assert thinned["next_after_seq"] is None
        # Within a time range; more points asked than there are: every row.
        start, end = full["t"][100], full["t"][199]
        ranged = http.get(path, params={"start": start, "end": end, "max_points": 10}).json()
        assert ranged["seq"] == full["seq"][100:200:10]
        assert http.get(path, params={"start": start, "end": end, "max_points": 1000}).json()["seq"] == \
            full["seq"][100:200]
        assert http.get(path, params={"max_points": 1}).status_code == 422


def test_odd_inputs_are_refused_not_failed(server):
    """A NUL (Postgres refuses it in text), ids beyond the 32-bit columns, dates at the ends of
    the calendar: 4xx with a detail, never a 500."""
    ends = (datetime.now(timezone.utc) + timedelta(hours=1)).isoformat()
    with server.http() as http:
        for method, path, body, expected in (
            ("POST", "/api/silences", {"matchers": [{"name": "kind", "value": "rising"}], "ends_at": ends,
                                       "comment": "a\x00b"}, 422),
            ("POST", "/api/silences", {"matchers": [{"name": "kind", "value": "a\x00"}], "ends_at": ends}, 422),
            ("POST", "/api/silences", {"matchers": [{"name": "kind", "value": "rising"}],
                                       "starts_at": "0001-01-01T00:00:00+14:00", "ends_at": ends}, 422),
            ("POST", "/api/silences", {"matchers": [{"name": "kind", "value": "rising"}],
                                       "ends_at": "9999-12-31T23:59:59-14:00"}, 422),
            ("POST", "/api/alerts/1/acknowledge", {"comment": "a\x00b"}, 422),
            ("POST", "/api/tokens", {"name": "a\x00b", "role": "viewer"}, 422),
            ("DELETE", f"/api/tokens/{2**40}", None, 404),
            ("GET", f"/api/silences/{2**40}", None, 404),
            ("DELETE", f"/api/silences/{2**40}", None, 404),
            ("POST", f"/api/devices/{2**40}/ingest-token", None, 404),
        ):
            response = http.request(method, path, json=body)
            assert response.status_code == expected, (method, path, body, response.status_code, response.text)
            assert response.json()["detail"]
