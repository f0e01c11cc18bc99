"""The dashboard's server side against a real server, on SQLite and on Postgres: its pages and
plotly.js are served, its tokens are the REST API's, and its live feed (/ws/dashboard) refuses a
bad token with 4401, pushes the fleet, the subscribed sensor's predictions, snapshots and alert
changes. The browser itself is driven in test_dashboard_browser.py."""

from __future__ import annotations

import json
import time
import uuid
from datetime import datetime, timezone

import pytest
from sqlalchemy import create_engine
from sqlalchemy.orm import Session
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from app.alerts.service import Condition, observe_conditions
from conftest import ADMIN_TOKEN, stream_frames

VIEWER_TOKEN = "test-viewer-token-" + uuid.uuid4().hex


@pytest.fixture(scope="module")
def server_env() -> dict[str, str]:
    # No baseline (so no detector alerts) and no no-data alerts during this module: the alerts
    # it sees are the ones it raises itself.
    return {"HORDEWATCH_VIEWER_TOKEN": VIEWER_TOKEN, "HORDEWATCH_DASHBOARD_PUSH_INTERVAL_SECONDS": "0.2",
            "HORDEWATCH_BASELINE_WARMUP_STEPS": "1000000", "HORDEWATCH_NO_DATA_SECONDS": "3600",
            "HORDEWATCH_DASHBOARD_AUTH_TIMEOUT_SECONDS": "2"}


@pytest.fixture(scope="module")
def device(server, mpl_session):
    created, token = server.create_device(sensor_spec="mpl-v3")
    stream_frames(server, created["id"], token, mpl_session.frames(0, 120))
    server.wait_learned(created["id"], 119)
    return created


def feed_url(server, token: str | None = None) -> str:
    url = f"ws://127.0.0.1:{server.port}/ws/dashboard"
    return url if token is None else f"{url}?token={token}"


def receive_until(socket, wanted, timeout: float = 30.0) -> dict:
    """The first message for which ``wanted(message)`` holds (others are skipped)."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError("the feed did not send the expected message in time")
        message = json.loads(socket.recv(timeout=left))
        if wanted(message):
            return message


def closed_with(socket) -> tuple[int, str]:
    with pytest.raises(ConnectionClosed) as closed:
        for _ in range(10):
            socket.recv(timeout=15)
    return closed.value.rcvd.code, closed.value.rcvd.reason


# ------------------------------------------------------------------ pages and assets
def test_root_redirects_to_the_dashboard_and_its_pages_are_served(server):
    with server.http() as http:
        root = http.get("/", follow_redirects=False)
        assert root.status_code == 307 and root.headers["location"] == "/dashboard/"
        for path, marker in [("/dashboard/", "fleet.js"), ("/dashboard/sign-in", "sign-in.js"),
                             ("/dashboard/devices/1", "device.js"), ("/dashboard/alerts", "alerts.js")]:
            page = http.get(path, headers={"Authorization": ""})  # pages hold no data: no token needed
            assert page.status_code == 200, path
            assert page.headers["content-type"].startswith("text/html")
            assert marker in page.text
        for asset in ("/static/dashboard/common.js", "/static/dashboard/style.css"):
            assert http.get(asset).status_code == 200, asset
        assert http.get("/static/dashboard/no-such-file.js").status_code == 404


def test_plotly_comes_from_the_installed_plotly_package(server):
    import importlib.resources

    shipped = (importlib.resources.files("plotly") / "package_data" / "plotly.min.js").read_bytes()
    with server.http() as http:
        served = http.get("/static/vendor/plotly.min.js")
    assert served.status_code == 200
    assert served.headers["content-type"].startswith("text/javascript")
    assert served.content == shipped


def test_whoami_tells_the_two_tokens_apart_and_refuses_others(server):
    with server.http() as http:
        assert http.get("/api/dashboard/whoami").json() == {"name": "admin", "role": "admin"}
        viewer = http.get("/api/dashboard/whoami", headers={"Authorization": f"Bearer {VIEWER_TOKEN}"})
        assert viewer.json() == {"name": "viewer", "role": "viewer"}
        for headers in ({"Authorization": "Bearer wrong"}, {"Authorization": ""}):
            refused = http.get("/api/dashboard/whoami", headers=headers)
            assert refused.status_code == 401 and "detail" in refused.json()
        # The viewer reads the fleet but cannot acknowledge.
        assert http.get("/api/dashboard/fleet", headers={"Authorization": f"Bearer {VIEWER_TOKEN}"}).status_code == 200
        assert http.post("/api/alerts/1/acknowledge", headers={"Authorization": f"Bearer {VIEWER_TOKEN}"}).status_code == 403


def test_fleet_lists_the_device_with_its_newest_reading(server, device, mpl_session):
    with server.http() as http:
        fleet = http.get("/api/dashboard/fleet").json()
    mine = next(entry for entry in fleet if entry["id"] == device["id"])
    assert mine["name"] == device["name"] and mine["n_sensors"] == 108
    assert mine["last_reading"]["seq"] == 119
    assert mine["last_reading"]["t"] == pytest.approx(float(mpl_session.times[119]))
    assert mine["status"]["learned_seq"] == 119
    assert mine["state"] in ("streaming", "silent")  # silent once 10 s have passed since the stream
    assert mine["baseline"]["state"] == "warming up"
    assert mine["open_alerts"] == {"warning": 0, "critical": 0}


# ------------------------------------------------------------------ the live feed: tokens
@pytest.mark.parametrize("how", ["query", "first message", "header"])
def test_feed_takes_the_admin_or_viewer_token(server, how):
    for token, role in ((ADMIN_TOKEN, "admin"), (VIEWER_TOKEN, "viewer")):
        url = feed_url(server, token if how == "query" else None)
        headers = {"Authorization": f"Bearer {token}"} if how == "header" else None
        with connect(url, additional_headers=headers) as socket:
            if how == "first message":
                socket.send(json.dumps({"token": token}))
            hello = receive_until(socket, lambda m: True)
            assert hello["type"] == "hello" and hello["role"] == role


def test_feed_takes_a_named_operator_token_and_refuses_it_once_revoked(server):
    with server.http() as http:
        created = http.post("/api/tokens", json={"name": f"operator-{uuid.uuid4().hex[:6]}", "role": "operator"})
        assert created.status_code == 201, created.text
        token = created.json()
        with connect(feed_url(server)) as socket:
            socket.send(json.dumps({"token": token["token"]}))
            hello = receive_until(socket, lambda m: True)
            assert hello["type"] == "hello" and hello["role"] == "operator"
        assert http.delete(f"/api/tokens/{token['id']}").status_code == 204
    with connect(feed_url(server, token["token"])) as socket:
        code, reason = closed_with(socket)
    assert code == 4401 and reason.startswith("invalid token")


@pytest.mark.parametrize("first_message", [json.dumps({"token": "wrong"}), "not json", json.dumps(["token"]),
                                           json.dumps({"token": 7})])
def test_feed_refuses_a_bad_first_message_with_4401(server, first_message):
    with connect(feed_url(server)) as socket:
        socket.send(first_message)
        code, reason = closed_with(socket)
    assert code == 4401 and "token" in reason


def test_feed_refuses_a_wrong_query_token_with_4401(server):
    with connect(feed_url(server, "wrong")) as socket:
        code, reason = closed_with(socket)
    assert code == 4401 and reason.startswith("invalid token")


def test_feed_closes_a_socket_that_sends_no_token(server):
    # dashboard_auth_timeout_seconds is 2 s here (server_env).
    with connect(feed_url(server)) as socket:
        code, reason = closed_with(socket)
    assert code == 4401 and reason.startswith("no token")


# ------------------------------------------------------------------ the live feed: data
def test_feed_pushes_the_fleet_and_the_subscribed_sensors_predictions(server, device):
    with server.http() as http:
        rest = http.get(f"/api/devices/{device['id']}/predictions", params={"sensor": "elbow_load", "limit": 10_000}).json()
        snapshots = http.get(f"/api/devices/{device['id']}/step-size-snapshots").json()
    with connect(feed_url(server, VIEWER_TOKEN)) as socket:
        fleet = receive_until(socket, lambda m: m["type"] == "fleet")
        assert device["id"] in [entry["id"] for entry in fleet["devices"]]
        socket.send(json.dumps({"type": "subscribe", "device_id": device["id"], "sensor": "elbow_load",
                                "after_seq": 99}))
        pushed = receive_until(socket, lambda m: m["type"] == "predictions")
        assert pushed["device_id"] == device["id"] and pushed["sensor"] == "elbow_load"
        page = pushed["page"]
        assert page["seq"] == list(range(100, 120))
        # The same numbers as the REST API's.
        assert page["sensors"][0]["prediction"] == rest["sensors"][0]["prediction"][100:120]
        assert page["sensors"][0]["reading"] == rest["sensors"][0]["reading"][100:120]
        pushed_snapshots = receive_until(socket, lambda m: m["type"] == "snapshots")
        assert [s["id"] for s in pushed_snapshots["items"]] == [s["id"] for s in snapshots]
        divergence = receive_until(socket, lambda m: m["type"] == "divergence")
        assert divergence["points"]["step"] == [s["step"] for s in snapshots]
        assert divergence["points"]["statistic"] == [None] * len(snapshots)  # no baseline yet

        # A bad view gets an error; the socket stays open and takes the next subscribe.
        socket.send(json.dumps({"type": "subscribe", "device_id": device["id"], "sensor": "no_such_sensor"}))
        error = receive_until(socket, lambda m: m["type"] == "error")
        assert "no_such_sensor" in error["detail"]
        socket.send(json.dumps({"type": "subscribe", "device_id": 999_999}))
        assert "999999" in receive_until(socket, lambda m: m["type"] == "error")["detail"]
        socket.send(json.dumps({"type": "subscribe", "device_id": device["id"], "sensor": "elbow_load",
                                "after_seq": 118, "after_snapshot_id": snapshots[0]["id"],
                                "after_divergence_step": snapshots[0]["step"]}))
        assert receive_until(socket, lambda m: m["type"] == "predictions")["page"]["seq"] == [119]
        resumed = receive_until(socket, lambda m: m["type"] == "snapshots")
        assert [s["id"] for s in resumed["items"]] == [s["id"] for s in snapshots[1:]]
        resumed = receive_until(socket, lambda m: m["type"] == "divergence")
        assert resumed["points"]["step"] == [s["step"] for s in snapshots[1:]]
        assert [series["name"] for series in resumed["points"]["sensors"]] == ["elbow_load"]
        # Sensors overlaid on the page's chart come in the same rows as the subscribed one's.
        socket.send(json.dumps({"type": "subscribe", "device_id": device["id"], "sensor": "elbow_load",
                                "sensors": ["elbow_position", "elbow_load", "wrist_rotation_position"],
                                "after_seq": 116}))
        overlaid = receive_until(socket, lambda m: m["type"] == "predictions")
        assert overlaid["sensor"] == "elbow_load"
        assert overlaid["sensors"] == ["elbow_position", "wrist_rotation_position"]
        assert overlaid["page"]["seq"] == [117, 118, 119]
        assert [x["name"] for x in overlaid["page"]["sensors"]] == ["elbow_load", "elbow_position", "wrist_rotation_position"]
        socket.send(json.dumps({"type": "subscribe", "device_id": device["id"], "sensor": "elbow_load",
                                "sensors": ["no_such_overlay"]}))
        assert "no_such_overlay" in receive_until(socket, lambda m: m["type"] == "error")["detail"]
        socket.send(json.dumps({"type": "unsubscribe"}))
        assert "subscribe" in receive_until(socket, lambda m: m["type"] == "error")["detail"]


def test_feed_pushes_new_alerts_and_their_acknowledgement(server, device):
    with connect(feed_url(server, ADMIN_TOKEN)) as socket:
        receive_until(socket, lambda m: m["type"] == "fleet")
        engine = create_engine(server.database_url)
        try:
            with Session(engine) as session:
                observe_conditions(session, device["id"], [Condition(
                    kind="falling", sensors=("elbow_position",), severity="critical", statistic=40.0,
                    threshold=15.0, p_value=None, baseline_version=None)], {"falling"}, device_t=30.0,
                    now=datetime.now(timezone.utc), pending_seconds=0.0, resolve_seconds=1e9)
                session.commit()
        finally:
            engine.dispose()
        opened = receive_until(socket, lambda m: m["type"] == "alerts")["items"]
        assert [(a["device_id"], a["kind"], a["state"], a["sensors"]) for a in opened] == [
            (device["id"], "falling", "firing", ["elbow_position"])]
        fleet = receive_until(socket, lambda m: m["type"] == "fleet"
                              and next(d for d in m["devices"] if d["id"] == device["id"])["open_alerts"]["critical"])
        assert next(d for d in fleet["devices"] if d["id"] == device["id"])["open_alerts"] == {"warning": 0, "critical": 1}
        with server.http() as http:
            assert http.post(f"/api/alerts/{opened[0]['id']}/acknowledge").status_code == 200
        acknowledged = receive_until(socket, lambda m: m["type"] == "alerts")["items"]
        assert [a["id"] for a in acknowledged] == [opened[0]["id"]] and acknowledged[0]["acknowledged_at"]
