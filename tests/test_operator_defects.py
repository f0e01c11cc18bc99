"""Issue 15's defects, each reproduced against a real server (``hordewatch serve`` in a
subprocess, on SQLite and Postgres) or a real ``hordewatch demo``: bad input gets an error
that names the problem and changes nothing; the documented limits agree."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from app.config import Settings
from app.ingest.client import Frame
from conftest import REPO, SMALL_ENGINE, ServerProcess, free_port, run

MAX_SEQ_GAP = 1000
IDLE_SECONDS = 2.0


@pytest.fixture(scope="module")
def server(database_url, tmp_path_factory):
    """One server for the module, logging at debug (defect 4 reads its log), with a small
    seq-gap bound, a short ingest idle timeout and a quick no-data alert. Message limits are
    the defaults (defect 7b)."""
    process = ServerProcess(database_url, tmp_path_factory.mktemp("data"), {
        "HORDEWATCH_MAX_SEQ_GAP": str(MAX_SEQ_GAP),
        "HORDEWATCH_INGEST_IDLE_TIMEOUT_SECONDS": str(IDLE_SECONDS),
        "HORDEWATCH_NO_DATA_SECONDS": "1", "HORDEWATCH_NO_DATA_CHECK_SECONDS": "0.2",
    })
    process.env["HORDEWATCH_LOG_LEVEL"] = "debug"
    process.start()
    yield process
    process.stop()


def auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def strict_json(text: str):
    """JSON as a standard parser reads it: NaN and Infinity are not JSON."""
    def refuse(constant):
        raise ValueError(f"{constant} is not JSON")
    return json.loads(text, parse_constant=refuse)


def stored(server, device_id: int) -> list[tuple[int, float]]:
    with server.http() as http:
        page = http.get(f"/api/devices/{device_id}/readings", params={"limit": 1000}).json()
    return list(zip(page["seq"], page["t"]))


async def _exchange(server, device_id, token, messages: list[str]) -> list[dict]:
    """Send each message on one socket and collect its answer."""
    answers = []
    async with connect(server.ws_url(device_id), additional_headers=auth(token), max_size=None) as socket:
        json.loads(await socket.recv())  # hello
        for message in messages:
            await socket.send(message)
            answers.append(json.loads(await socket.recv()))
    return answers


def exchange(server, device_id, token, messages):
    return run(_exchange(server, device_id, token, messages))


def frame(seq: int, t: float, n: int = 108, value: float = 0.5) -> dict:
    return {"seq": seq, "t": t, "values": [value] * n}


# ------------------------------------------------------------------------------ 1: /docs offline
def test_docs_and_redoc_load_every_asset_from_this_server(server):
    with server.http() as http:
        for page, needle in (("/docs", "SwaggerUIBundle"), ("/redoc", "Redoc")):
            response = http.get(page)
            assert response.status_code == 200 and "text/html" in response.headers["content-type"]
            html = response.text
            assets = re.findall(r"""(?:src|href)=["']([^"']+)["']""", html)
            assert assets, html
            for asset in assets:
                assert asset.startswith("/") and not asset.startswith("//"), f"{page} loads {asset} from elsewhere"
            assert "fonts.googleapis" not in html and "cdn." not in html
            scripts = [asset for asset in assets if asset.endswith(".js")]
            assert scripts
            for asset in assets:
                fetched = http.get(asset)
                assert fetched.status_code == 200 and len(fetched.content) > 1000, asset
            assert any(needle in http.get(asset).text for asset in scripts)


def test_docs_and_redoc_render_in_a_browser_with_no_network(server):
    """Chromium (Debian's, as tests/test_dashboard_browser.py drives it) with every request to
    another host aborted: Swagger UI and ReDoc still render the API's title and routes."""
    playwright_api = pytest.importorskip("playwright.sync_api")
    chromium = Path("/usr/bin/chromium")
    if not chromium.exists():
        pytest.fail(f"{chromium} is missing: apt-get install -y --no-install-recommends chromium (.ci/run does)")
    here = f"http://127.0.0.1:{server.port}/"
    elsewhere: list[str] = []
    errors: list[str] = []

    def only_here(route):
        if route.request.url.startswith(here):
            route.continue_()
        else:
            elsewhere.append(route.request.url)
            route.abort()

    with playwright_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(chromium), args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.route("**/*", only_here)
            page.on("pageerror", lambda error: errors.append(str(error)))
            page.goto(here + "docs")
            page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
            assert "hordewatch" in page.inner_text(".swagger-ui .info .title")
            page.wait_for_selector(".opblock-summary-path", timeout=30_000)
            assert "/api/devices" in page.inner_text(".swagger-ui")
            assert page.locator(".btn.authorize").count() == 1  # the README's "Authorize"
            page.goto(here + "redoc")
            page.wait_for_selector("h1", timeout=30_000)
            page.wait_for_function("document.body.innerText.includes('/api/devices')", timeout=30_000)
            assert "hordewatch" in page.inner_text("h1")
        finally:
            browser.close()
    # ReDoc's sidebar footer tries its "by Redocly" logo from its CDN and hides it when that
    # fails (an onError in redoc.standalone.js): the one request that leaves, harmless offline.
    elsewhere = [url for url in elsewhere if url != "https://cdn.redoc.ly/redoc/logo-mini.svg"]
    assert errors == [] and elsewhere == [], (errors, elsewhere)


# ---------------------------------------------------------------------- 2: NaN in a REST body
@pytest.mark.parametrize("body", [
    '{"name": NaN}', '{"name": Infinity, "sensor_spec": "mpl-v3"}', 'NaN', '[-Infinity]',
    '{"name": "x", "sensor_spec": NaN}', '{"name": "x", "sensor_spec": "mpl-v3", "engine": NaN}',
    '{"name": "x", "sensors": [{"name": "a", "low": NaN, "high": Infinity}]}',
])
def test_a_non_finite_literal_in_a_rest_body_is_a_422_naming_it(server, body):
    with server.http() as http:
        before = http.get("/api/devices").json()
        response = http.post("/api/devices", content=body, headers={"content-type": "application/json"})
        after = http.get("/api/devices").json()
    assert response.status_code == 422, response.text
    detail = strict_json(response.text)["detail"]  # standard JSON: the NaN is echoed as text
    assert detail and all("loc" in problem and "msg" in problem for problem in detail)
    assert re.search(r"NaN|Infinity", response.text)
    assert after == before


# --------------------------------------------------------------------- 3: duplicate keys
@pytest.mark.parametrize("message, key", [
    ('{"seq": 0, "seq": 1, "t": 0.0, "values": %s}', "seq"),
    ('{"seq": 0, "t": 0.0, "t": 1.0, "values": %s}', "t"),
    ('{"frames": [{"seq": 0, "t": 0.0, "values": %s}], "frames": []}', "frames"),
    ('[{"seq": 0, "t": 0.0, "values": %s, "values": []}]', "values"),
])
def test_a_frame_with_a_duplicate_key_is_refused_naming_it(server, message, key):
    device, token = server.create_device(sensor_spec="mpl-v3")
    [answer] = exchange(server, device["id"], token, [message % json.dumps([0.5] * 108)])
    assert answer["type"] == "error" and answer["code"] == "duplicate_key", answer
    assert repr(key) in answer["detail"] or f'"{key}"' in answer["detail"], answer
    assert stored(server, device["id"]) == []


# --------------------------------------------------------- 4: no device token in the debug log
def test_a_device_token_sent_to_the_dashboard_socket_is_redacted_from_the_debug_log(server):
    device, token = server.create_device(sensor_spec="mpl-v3")

    async def scenario():
        url = f"ws://127.0.0.1:{server.port}/ws/dashboard"
        async with connect(url) as socket:
            await socket.send(json.dumps({"token": token}))
            try:
                await asyncio.wait_for(socket.recv(), 10)
            except ConnectionClosed as closed:
                return closed.rcvd.code if closed.rcvd else None
        return None

    assert run(scenario()) == 4401  # a device token is not a dashboard token
    time.sleep(0.5)
    log = server.log_path.read_text(errors="replace")
    assert "< TEXT" in log  # the frames are logged at debug level (what leaked the token)
    assert token not in log and token[:12] not in log
    assert '"token": "[redacted]' in log


# ------------------------------------------------------------------ 5: device time backwards
def test_device_time_going_backwards_or_out_of_range_is_refused_naming_it(server):
    device, token = server.create_device(sensor_spec="mpl-v3")
    answers = exchange(server, device["id"], token, [
        json.dumps(frame(0, 100.0)),
        json.dumps(frame(1, 50.0)),                      # below the last stored t
        json.dumps(frame(1, -1e300)),                    # out of range
        json.dumps(frame(1, 1e300)),                     # out of range
        json.dumps({"frames": [frame(1, 101.0), frame(2, 100.5)]}),  # backwards within a message
        json.dumps(frame(1, 100.0)),                     # the same t: accepted (non-decreasing)
    ])
    assert answers[0] == {"type": "ack", "seq": 0, "new": 1}
    assert answers[1]["code"] == "t_decreasing" and answers[1]["seq"] == 1
    assert "50" in answers[1]["detail"] and "100" in answers[1]["detail"]
    for answer in answers[2:4]:
        assert answer["code"] == "t_out_of_range" and "t" in answer["detail"], answer
    assert answers[4]["code"] == "t_decreasing" and answers[4]["seq"] == 2 and "100.5" in answers[4]["detail"]
    assert answers[5] == {"type": "ack", "seq": 1, "new": 1}
    assert stored(server, device["id"]) == [(0, 100.0), (1, 100.0)]


# ------------------------------------------------------------------------ 6: seq jump bound
def test_a_seq_jump_beyond_max_seq_gap_is_refused_and_the_device_goes_on(server):
    device, token = server.create_device(sensor_spec="mpl-v3")
    answers = exchange(server, device["id"], token, [
        json.dumps(frame(MAX_SEQ_GAP + 1, 0.0)),        # the first frame: counted from -1
        json.dumps(frame(0, 0.0)),
        json.dumps(frame(2**63 - 1, 1.0)),
        json.dumps({"frames": [frame(1, 1.0), frame(2 + MAX_SEQ_GAP, 1.0)]}),  # within a message
        json.dumps(frame(MAX_SEQ_GAP, 2.0)),            # a gap of exactly max_seq_gap
        json.dumps(frame(MAX_SEQ_GAP + 1, 3.0)),
    ])
    for index in (0, 2, 3):
        assert answers[index]["code"] == "seq_gap_too_large", answers[index]
        assert str(MAX_SEQ_GAP) in answers[index]["detail"]
    assert answers[1]["type"] == answers[4]["type"] == answers[5]["type"] == "ack"
    assert [seq for seq, _ in stored(server, device["id"])] == [0, MAX_SEQ_GAP, MAX_SEQ_GAP + 1]


# ------------------------------------------------------------------------ 7: idle sockets
def test_an_idle_ingest_socket_is_closed_with_a_reason(server):
    device, token = server.create_device(sensor_spec="mpl-v3")

    async def scenario():
        async with connect(server.ws_url(device["id"]), additional_headers=auth(token),
                           ping_interval=None) as socket:
            hello = json.loads(await socket.recv())
            started = time.monotonic()
            try:
                await asyncio.wait_for(socket.recv(), IDLE_SECONDS + 15)
            except ConnectionClosed as closed:
                return hello, time.monotonic() - started, closed.rcvd
            except asyncio.TimeoutError:
                return hello, None, None
        return hello, None, None

    hello, waited, close = run(scenario())
    assert hello["idle_timeout_seconds"] == IDLE_SECONDS
    assert waited is not None, "the idle socket was never closed"
    assert IDLE_SECONDS - 0.2 <= waited <= IDLE_SECONDS + 10
    assert close.code == 4408 and "idle" in close.reason and f"{IDLE_SECONDS:g}" in close.reason


def test_a_socket_that_sends_is_not_idle(server):
    device, token = server.create_device(sensor_spec="mpl-v3")

    async def scenario():
        answers = []
        async with connect(server.ws_url(device["id"]), additional_headers=auth(token)) as socket:
            json.loads(await socket.recv())
            for seq in range(4):  # 4 x 0.8 s: longer than the idle timeout in all
                await asyncio.sleep(IDLE_SECONDS * 0.4)
                await socket.send(json.dumps(frame(seq, float(seq))))
                answers.append(json.loads(await socket.recv()))
        return answers

    assert [answer["type"] for answer in run(scenario())] == ["ack"] * 4


def _half_open(port: int, device_id: int, token: str):
    """A WebSocket handshake over a raw TCP socket that then never answers anything (no pong):
    what a peer that vanished without a FIN looks like to the server."""
    import base64
    import socket as sockets

    raw = sockets.create_connection(("127.0.0.1", port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    raw.sendall((f"GET /ws/devices/{device_id}/ingest HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                 f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                 f"Sec-WebSocket-Version: 13\r\nAuthorization: Bearer {token}\r\n\r\n").encode())
    answer = b""
    while b"\r\n\r\n" not in answer:
        answer += raw.recv(4096)
    assert answer.startswith(b"HTTP/1.1 101"), answer
    return raw


def test_half_open_sockets_are_closed_by_the_ping_timeout(tmp_path):
    """With the idle timeout off, the WebSocket layer's ping (HORDEWATCH_WS_PING_*) still closes
    sockets whose peer answers nothing: 50 such sockets are all closed within interval + timeout."""
    process = ServerProcess(f"sqlite:///{tmp_path / 'ping.db'}", tmp_path / "data", {
        "HORDEWATCH_INGEST_IDLE_TIMEOUT_SECONDS": "0",
        "HORDEWATCH_WS_PING_INTERVAL_SECONDS": "0.5", "HORDEWATCH_WS_PING_TIMEOUT_SECONDS": "1"})
    process.start()
    try:
        device, token = process.create_device(sensor_spec="mpl-v3")
        sockets = [_half_open(process.port, device["id"], token) for _ in range(50)]
        started = time.monotonic()
        closed_after = []
        for raw in sockets:
            raw.settimeout(max(0.1, started + 20 - time.monotonic()))
            try:
                while raw.recv(65536):  # the hello, pings, then a close frame: EOF once the server drops it
                    pass
                closed_after.append(time.monotonic() - started)
            except TimeoutError:
                pass
            finally:
                raw.close()
        assert len(closed_after) == 50, f"{50 - len(closed_after)} half-open sockets still open after 20 s"
        assert max(closed_after) < 10
    finally:
        process.stop()


# ------------------------------------------------------------- 7b: the limits agree
def full_precision_batch(mpl_session, n: int) -> str:
    frames = mpl_session.frames(0, n)
    return json.dumps({"frames": [f.as_json() for f in frames]})


def test_the_default_limits_fit_max_frames_of_full_precision_mpl_readings(server, mpl_session):
    defaults = Settings(_env_file=None)
    message = full_precision_batch(mpl_session, defaults.max_frames_per_message)
    assert len(message.encode()) > 2_000_000  # 17 significant digits per value
    assert len(message.encode()) <= defaults.max_message_bytes
    device, token = server.create_device(sensor_spec="mpl-v3")
    [answer] = exchange(server, device["id"], token, [message])
    assert answer == {"type": "ack", "seq": defaults.max_frames_per_message - 1,
                      "new": defaults.max_frames_per_message}


# ------------------------------------------- 11: the demo announces alerts (against a server)
def test_the_demo_announces_an_alert_firing_and_resolving(server):
    from app.cli import AlertAnnouncer

    device, token = server.create_device(sensor_spec="mpl-v3")
    lines: list[str] = []

    async def scenario():
        announcer = AlertAnnouncer(device["id"], lines.append)
        async with httpx.AsyncClient(base_url=server.base_url, headers=server.admin) as http:
            await announcer.poll(http)  # nothing yet
            assert lines == []
            [ack] = await _exchange(server, device["id"], token, [json.dumps(frame(0, 0.0))])
            assert ack["type"] == "ack"
            deadline = time.monotonic() + 30
            while not lines and time.monotonic() < deadline:  # no readings for 1 s: no_data fires
                await asyncio.sleep(0.3)
                await announcer.poll(http)
            fired = list(lines)
            await _exchange(server, device["id"], token, [json.dumps(frame(1, 1.0))])
            while len(lines) == len(fired) and time.monotonic() < deadline:
                await asyncio.sleep(0.3)
                await announcer.poll(http)
            await announcer.poll(http)  # nothing is said twice
            return fired

    fired = run(scenario())
    assert len(fired) == 1 and "FIRING" in fired[0] and "no readings" in fired[0], lines
    assert len(lines) == 2 and "RESOLVED" in lines[1], lines


# --------------------------------------------------- 10, 11: the demo's console (SQLite only)
class Demo:
    def __init__(self, data_dir: Path):
        self.data_dir = data_dir
        self.port = free_port()
        self.env = {**os.environ, **SMALL_ENGINE, "HORDEWATCH_BASELINE_WARMUP_STEPS": "100",
                    "HORDEWATCH_BASELINE_SPAN_STEPS": "100"}
        for variable in ("HORDEWATCH_DATABASE_URL", "HORDEWATCH_ADMIN_TOKEN", "HORDEWATCH_LOG_LEVEL"):
            self.env.pop(variable, None)
        self.out = ""

    def run_until(self, text: str, timeout: float = 120) -> str:
        log = self.data_dir.parent / f"demo-{time.monotonic_ns()}.log"
        with open(log, "wb") as handle:
            process = subprocess.Popen(
                [sys.executable, "-m", "app.cli", "demo", "--data-dir", str(self.data_dir), "--port", str(self.port),
                 "--speed", "40", "--fault-after", "20"], cwd=REPO, env=self.env, stdout=handle, stderr=subprocess.STDOUT)
            try:
                deadline = time.monotonic() + timeout
                while text not in log.read_text(errors="replace"):
                    assert process.poll() is None, log.read_text(errors="replace")
                    assert time.monotonic() < deadline, log.read_text(errors="replace")
                    try:  # dashboard-like calls, each an access-log line if the access log were on
                        httpx.get(f"http://127.0.0.1:{self.port}/health", timeout=1)
                    except httpx.HTTPError:
                        pass
                    time.sleep(0.2)
                time.sleep(1.0)
            finally:
                process.send_signal(signal.SIGINT)
                try:
                    process.wait(60)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
        return log.read_text(errors="replace")


def test_the_demo_console_has_no_access_log_and_a_restart_tells_the_fault_is_on(tmp_path):
    demo = Demo(tmp_path / "my-demo")
    first = demo.run_until("the elbow sensors are broken from now on")
    assert "BREAKS THE ELBOW SENSORS" in first
    assert '"GET /health' not in first and "HTTP/1.1\" 200" not in first, first
    assert str((tmp_path / "my-demo" / "admin-token").resolve()) in first
    second = demo.run_until("streamed seq")
    assert "BREAKS THE ELBOW" not in second, second
    assert re.search(r"elbow sensors (have been|are) broken since reading 220", second), second
    assert '"GET /health' not in second
