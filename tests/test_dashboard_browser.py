"""The dashboard in a real browser (Playwright driving Debian's chromium) against a real server
with a simulated MPL streaming into it: sign in, the fleet page, the device page's charts
drawing and growing, a broken elbow injected, its alert shown live on the page, acknowledged
there, the REST API agreeing; the alerts page; the page reconnecting after a server restart.
Screenshots of the three pages go to a temporary folder, or, with
HORDEWATCH_UPDATE_SCREENSHOTS=1, to docs/screenshots/ (the README's).

The browser is /usr/bin/chromium (`apt-get install chromium`; .ci/run installs it). It is never
downloaded, and its absence fails the test rather than skipping it.

One database (SQLite): the browser adds nothing database-specific; the dashboard's server side
runs on SQLite and Postgres in test_dashboard_live.py. The detector's settings live in
``server_env`` (warm-up, baseline span, pending time), to tune in one place.
"""

from __future__ import annotations

import asyncio
import os
import re
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed

from app.ingest.client import Frame, IngestClient
from conftest import ADMIN_TOKEN, REPO, ServerProcess
from engine.faults import Broken
from engine.mpl import MPL_SENSORS, SENSOR_GROUPS, STEP_SECONDS, MPLSession

CHROMIUM = Path("/usr/bin/chromium")
# The README's screenshots are refreshed only when asked for (HORDEWATCH_UPDATE_SCREENSHOTS=1),
# so that a test run never changes tracked files; otherwise they go to a folder of their own.
SCREENSHOTS = (REPO / "docs" / "screenshots" if os.environ.get("HORDEWATCH_UPDATE_SCREENSHOTS") == "1"
               else Path(tempfile.gettempdir()) / "hordewatch-screenshots")
ELBOW = {MPL_SENSORS[i].name for i in SENSOR_GROUPS["elbow"]}

#: The detector's defaults (what its threshold is calibrated with); shorter ones gave false alarms.
WARMUP_STEPS, SPAN_STEPS = 6000, 4000
BASELINE_STEP = WARMUP_STEPS + SPAN_STEPS
#: Healthy readings after the baseline before the fault: the detector's window fills with them.
HEALTHY_AFTER_BASELINE = 200
#: Readings streamed at most: the fault's alert must come before the stream ends.
SESSION_STEPS = BASELINE_STEP + HEALTHY_AFTER_BASELINE + 4000
#: Streaming pace: a batch of readings, then a pause (about 250 readings a second, 66 x real time).
BATCH, PAUSE_S = 25, 0.1
#: Playwright's own wait limit (ms) for the page to show something once it is there to show.
UI_TIMEOUT_MS = 60_000


@pytest.fixture(scope="module")
def database_url(tmp_path_factory):
    """SQLite only (see the module docstring)."""
    return f"sqlite:///{tmp_path_factory.mktemp('sqlite') / 'hordewatch.db'}"


@pytest.fixture(scope="module")
def server_env() -> dict[str, str]:
    """The server's settings: the default engine (4,000 prototypes) and detector (warm-up and
    baseline span: what its threshold is calibrated for), alerts that fire at once, and no
    no-data alerts (the stream pauses during the restart)."""
    return {
        "HORDEWATCH_ENGINE_PROTOTYPES": "4000",
        "HORDEWATCH_HISTOGRAM_EVERY_STEPS": "100",
        "HORDEWATCH_CHECKPOINT_EVERY_STEPS": "2000",
        "HORDEWATCH_LEARN_CHUNK_READINGS": "256",
        "HORDEWATCH_LEARN_INTERVAL_SECONDS": "0.05",
        "HORDEWATCH_BASELINE_WARMUP_STEPS": str(WARMUP_STEPS),
        "HORDEWATCH_BASELINE_SPAN_STEPS": str(SPAN_STEPS),
        "HORDEWATCH_ALERT_PENDING_SECONDS": "0",
        "HORDEWATCH_ALERT_RESOLVE_SECONDS": "600",
        "HORDEWATCH_NO_DATA_SECONDS": "3600",
        "HORDEWATCH_DASHBOARD_PUSH_INTERVAL_SECONDS": "0.5",
    }


class DeviceStreamer:
    """Streams a simulated MPL session into the server from a background thread, paced, and
    reconnecting (resending what was not acknowledged) after a server restart. A fault injected
    with :meth:`inject` applies to every frame streamed after that point."""

    def __init__(self, server: ServerProcess, device_id: int, token: str, steps: int, seed: int = 5):
        session = MPLSession(duration_s=steps * STEP_SECONDS + 1, seed=seed).generate()
        self.values, self.times = session.values[:steps], session.times[:steps]
        self.url, self.token = server.ws_url(device_id), token
        self.fault = None
        self.next_seq = 0
        self.error: BaseException | None = None
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), name="streamer", daemon=True)

    def start(self) -> "DeviceStreamer":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stopping.set()
        self._thread.join(30)

    def inject(self, make_fault) -> int:
        """Apply ``make_fault(start)`` to the frames from the next one on; return that start seq."""
        with self._lock:
            start = self.next_seq
            self.fault = make_fault(start)
            return start

    def _frames(self) -> list[Frame]:
        with self._lock:
            seqs = range(self.next_seq, min(self.next_seq + BATCH, len(self.values)))
            fault = self.fault
            frames = [Frame(seq, float(self.times[seq]),
                            (fault(seq, self.values[seq]) if fault is not None else self.values[seq]).tolist())
                      for seq in seqs]
            self.next_seq = seqs.stop
            return frames

    async def _connect(self, client: IngestClient) -> None:
        while not self._stopping.is_set():
            try:
                await client.connect()
                await client.resend_unacked()
                return
            except (OSError, ConnectionClosed, asyncio.TimeoutError):
                await asyncio.sleep(0.5)

    async def _run(self) -> None:
        client = IngestClient(self.url, self.token)
        try:
            await self._connect(client)
            while not self._stopping.is_set() and self.next_seq < len(self.values):
                if not client.connected:
                    await self._connect(client)
                    continue
                frames = self._frames()
                try:
                    await client.send(frames)
                except ConnectionClosed:
                    pass  # kept as unacknowledged: resent after the reconnect
                await asyncio.sleep(PAUSE_S)
            await client.close()
        except BaseException as error:  # surfaced by the test
            self.error = error


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: install Debian's chromium (apt-get install -y --no-install-recommends "
                    "chromium; .ci/run does). The browser test never downloads a browser.")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        # --no-sandbox: CI runs as root, where chromium's sandbox refuses to start.
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        yield browser
        browser.close()


def page_problems(page) -> list[str]:
    """Collect the page's uncaught errors (and failed requests other than the expected 404s)."""
    problems: list[str] = []
    page.on("pageerror", lambda error: problems.append(f"uncaught: {error}"))
    page.on("console", lambda message: problems.append(f"console: {message.text}")
            if message.type == "error" and "404" not in message.text else None)
    return problems


def sign_in(page, server: ServerProcess, token: str) -> None:
    page.goto(server.base_url + "/")
    page.wait_for_url(re.compile(r"/dashboard/sign-in"))
    page.fill("#token", token)
    page.click("#sign-in-button")
    page.wait_for_url(re.compile(r"/dashboard/$"))


def screenshot(page, name: str) -> None:
    page.evaluate("window.scrollTo(0, 0)")  # the sticky top bar stays at the top of a full-page shot
    page.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=True)


def fits_phone_width(page) -> bool:
    """At 375 px wide nothing sticks out sideways (wide tables scroll inside their own box)."""
    page.set_viewport_size({"width": 375, "height": 740})
    page.wait_for_timeout(500)  # plotly resizes its charts on the resize event
    fits = page.evaluate("document.documentElement.scrollWidth") <= 375
    page.set_viewport_size({"width": 1280, "height": 800})
    return fits


def points(page, chart: str) -> int:
    return int(page.get_attribute(chart, "data-points") or 0)


def wait_baseline(server: ServerProcess, device_id: int, timeout: float = 600) -> dict:
    deadline = time.monotonic() + timeout
    with server.http() as http:
        while time.monotonic() < deadline:
            status = http.get(f"/api/devices/{device_id}/baseline-status").json()
            if status["state"] == "active":
                return status
            time.sleep(0.5)
        raise AssertionError(f"no baseline after {timeout} s: {status}")


def test_dashboard_in_a_browser(server, browser):
    started = time.monotonic()
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    device, token = server.create_device(name="mpl-arm-1", sensor_spec="mpl-v3")
    device_id = device["id"]
    idle, _ = server.create_device(name="mpl-arm-2", sensor_spec="mpl-v3")  # registered, never streamed
    streamer = DeviceStreamer(server, device_id, token, SESSION_STEPS).start()
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    page.set_default_timeout(UI_TIMEOUT_MS)
    problems = page_problems(page)
    try:
        # --- sign-in: a wrong token is refused on the page, the admin token is kept for the session
        page.goto(server.base_url + "/dashboard/alerts")
        page.wait_for_url(re.compile(r"/dashboard/sign-in\?next="))
        page.fill("#token", "not-the-token")
        page.click("#sign-in-button")
        page.wait_for_selector("#reason:has-text('neither the admin nor the viewer token')")
        sign_in(page, server, ADMIN_TOKEN)
        assert page.evaluate("sessionStorage.getItem('hordewatch.token')") == ADMIN_TOKEN
        problems.clear()  # the refused token's 401, logged by the browser, was the point

        # --- the fleet page shows the device, streaming, with its steps going up
        row = page.locator(f"#fleet-body tr[data-device-id='{device_id}']")
        row.get_by_text("mpl-arm-1").wait_for()
        row.locator("[data-testid=device-state]:has-text('streaming')").wait_for()
        page.wait_for_selector("#live-status[data-state=live]")
        page.locator(f"#fleet-body tr[data-device-id='{idle['id']}'] [data-testid=device-state]:has-text('never streamed')").wait_for()
        first_steps = int(row.locator("[data-testid=steps]").inner_text().split()[0].replace(",", ""))
        page.wait_for_function(
            f"""() => Number(document.querySelector("#fleet-body tr[data-device-id='{device_id}'] [data-testid=steps]")
                    .innerText.split(' ')[0].replace(/,/g, '')) > {first_steps}""")

        # --- the device page: pick an elbow sensor with the searchable picker; the charts draw and grow
        row.get_by_role("link", name="mpl-arm-1").click()
        page.wait_for_url(re.compile(rf"/dashboard/devices/{device_id}"))
        page.wait_for_function("document.querySelectorAll('#sensor-select option').length === 108")
        assert page.locator("#sensor-select optgroup").count() == len({s.group for s in MPL_SENSORS})
        page.fill("#sensor-search", "elbow")
        assert page.locator("#sensor-select option").count() == 4 + 1  # the 4 elbow sensors and the current one
        page.select_option("#sensor-select", "elbow_position")
        page.wait_for_function("new URLSearchParams(location.search).get('sensor') === 'elbow_position'")
        page.wait_for_function("Number(document.querySelector('#chart-signal').dataset.points) > 0")
        # Live: the window (the last 10 min of device time) slides as readings arrive.
        before = float(page.get_attribute("#chart-signal", "data-end"))
        page.wait_for_function(f"Number(document.querySelector('#chart-signal').dataset.end) > {before + 10}")
        assert page.get_attribute("#range-mode", "data-mode") == "live"
        assert "elbow_position (rad)" in page.locator("#chart-signal .ytitle").text_content()
        assert "device time t (s)" in page.locator("#chart-signal .xtitle").text_content()
        # Three traces: reading, prediction, realised return (which lags, so it has fewer points).
        traces = page.evaluate("""() => document.querySelector('#chart-signal').data.map(
            (trace) => trace.y.filter((y) => y !== null).length)""")
        assert len(traces) == 3 and traces[0] > 0 and traces[1] == traces[0]
        page.wait_for_selector("#chart-histogram .main-svg")
        page.wait_for_selector("#multiples .multiple[data-sensor='elbow_position'].selected")
        assert page.locator("#multiples .multiple").count() == 108

        # --- the baseline is captured after the warm-up: the divergence chart starts
        wait_baseline(server, device_id)
        page.wait_for_function("Number(document.querySelector('#chart-divergence').dataset.points) > 0")
        divergence_before = float(page.get_attribute("#chart-divergence", "data-end"))
        page.wait_for_function(
            f"Number(document.querySelector('#chart-divergence').dataset.end) > {divergence_before}")
        assert page.locator("#chart-divergence .legendtext:has-text('threshold')").count() == 1

        # --- the fault: the elbow's four sensors break, from the next streamed frame on
        fault_seq = streamer.inject(lambda start: Broken.relative_to_range("elbow", start=start, seed=11))
        with server.http() as http:
            before_fault = http.get("/api/alerts", params={"device_id": device_id}).json()
            # The alerts themselves in the message: a false alarm here was seen once under a full -n 2 run
            # (3 alerts), never alone; which detector and sensor it was is what to look at.
            assert before_fault["total"] == 0, \
                f"an alert opened before the fault (a false alarm): see server_env; {before_fault}"

        # --- wait for the alert to show on the device page, pushed by the live feed (no reload)
        # The elbow's alert (the detector may name other sensors too: this test is about the page).
        alert_row = (page.locator("#device-alerts tbody tr[data-alert-id]").filter(has_text="falling")
                     .filter(has_text=re.compile(r"\belbow_")).first)
        alert_row.wait_for(timeout=300_000)
        alert_id = int(alert_row.get_attribute("data-alert-id"))
        # From here on this alert's row, wherever newer alerts push it in the table.
        alert_row = page.locator(f"#device-alerts tbody tr[data-alert-id='{alert_id}']")
        with server.http() as http:
            alert = http.get(f"/api/alerts/{alert_id}").json()
        assert alert["device_id"] == device_id and alert["kind"] == "falling"
        assert set(alert["sensors"]) & ELBOW, alert
        assert alert["started_t"] >= float(streamer.times[fault_seq])
        assert alert["acknowledged_at"] is None
        # The row shows the kind (a badge, its meaning in the title) and the detector's evidence.
        assert alert["evidence"] and any(name in alert["evidence"] for name in alert["sensors"]), alert
        assert alert_row.locator("[data-testid=kind] .badge.kind-falling").count() == 1
        assert "step sizes falling" in alert_row.locator("[data-testid=kind]").get_attribute("title")
        alert_row.locator(f"[data-testid=evidence]:has-text({alert['evidence'][:40]!r})").wait_for()
        # Alert markers: on the divergence chart every alert's start; on the signal chart those of
        # the chosen sensor: pick the alerting elbow sensor by its small multiple.
        page.wait_for_selector("#chart-divergence .shapelayer path", state="attached")
        alerting = sorted(set(alert["sensors"]) & ELBOW)[0]
        page.click(f"#multiples .multiple[data-sensor='{alerting}']")
        page.wait_for_function(f"new URLSearchParams(location.search).get('sensor') === '{alerting}'")
        page.wait_for_selector("#chart-signal .shapelayer path", state="attached")
        assert page.locator(f"#multiples .multiple[data-sensor='{alerting}']").get_attribute("data-direction") == "falling"
        page.wait_for_timeout(1500)  # let a few more points land before the screenshot
        streamer.stop()
        assert streamer.error is None, streamer.error

        # --- acknowledge it on the page; the REST API agrees
        alert_row.get_by_role("button", name="Acknowledge").click()
        alert_row.locator("input.ack-comment").fill("seen in the browser test")
        alert_row.locator("button.ack-confirm").click()
        alert_row.locator("[data-testid=acknowledged]:has-text('acknowledged by admin')").wait_for()
        with server.http() as http:
            acknowledged = http.get(f"/api/alerts/{alert_id}").json()
        assert acknowledged["acknowledged_at"] is not None and acknowledged["state"] == alert["state"]
        screenshot(page, "device")

        assert fits_phone_width(page)

        # --- the alerts page lists it, acknowledged, with the open filters
        page.get_by_role("link", name="Alerts").click()
        page.wait_for_url(re.compile(r"/dashboard/alerts"))
        listed = page.locator(f"#alerts tbody tr[data-alert-id='{alert_id}']")
        listed.locator("[data-testid=acknowledged]").wait_for()
        page.locator("#alert-counts:has-text('1 open acknowledged')").wait_for()
        screenshot(page, "alerts")
        assert fits_phone_width(page)
        page.locator("th button[data-sort=statistic]").click()
        page.wait_for_url(re.compile(r"sort=statistic"))
        listed.wait_for()
        page.select_option("select[name=kind]", "no_data")
        page.locator("#alerts tbody:has-text('No alerts match these filters')").wait_for()
        page.select_option("select[name=kind]", "")
        listed.wait_for()

        # --- the fleet page shows the open alert
        page.get_by_role("link", name="Fleet").click()
        page.locator(f"#fleet-body tr[data-device-id='{device_id}'] .badge.critical, "
                     f"#fleet-body tr[data-device-id='{device_id}'] .badge.warning").first.wait_for()
        screenshot(page, "fleet")
        assert fits_phone_width(page)

        assert problems == [], problems

        # --- a server restart: the page shows it is reconnecting, then is live again by itself
        # (the browser logs the refused connections meanwhile: not counted as problems)
        server.stop()
        page.wait_for_selector("#live-status[data-state=reconnecting]")
        server.start()
        page.wait_for_selector("#live-status[data-state=live]")
        page.locator(f"#fleet-body tr[data-device-id='{device_id}']").wait_for()
    finally:
        streamer.stop()
        context.close()
        print(f"browser test: {time.monotonic() - started:.0f} s")
