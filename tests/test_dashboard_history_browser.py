"""The dashboard's history, overlay, compare, alert links, silences and named acknowledgements in
a real browser (Playwright driving Debian's chromium) against a real server, on SQLite and on
Postgres; and issue 15's dashboard defects (items 9 and 10), each with an assertion that failed
before its fix.

Readings come from a simulated MPL (and a 6-sensor, 10 Hz device) streamed into the server. The
alerts this test looks at are raised through the alert service itself
(app.alerts.service.observe_conditions, as the learner calls it) at device times the test chooses,
so that a past window holds a known alert, a strong falling alert (-28.3) and a weaker rising one
(10) are there to sort, and two alerts start 20 s apart (their labels overlapped); the detector's
own alerts (it runs, on a small engine: false alarms possible) are allowed for in every check.
Webhooks of silenced alerts are tested by the backend's tests (tests/test_webhooks.py): the alerts
raised here are raised outside the server process, which never notifies them.
"""

from __future__ import annotations

import re
import uuid
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone

import numpy as np
import pytest
from sqlalchemy import create_engine
from sqlalchemy.orm import Session

from app.alerts.service import Condition, observe_conditions
from app.ingest.client import Frame
from conftest import ADMIN_TOKEN, stream_frames
from engine.mpl import MPLSession
from test_dashboard_browser import SCREENSHOTS, browser, fits_phone_width, page_problems, sign_in  # noqa: F401 (browser: a fixture)

UI_TIMEOUT_MS = 60_000
STEPS_A, STEPS_B = 4000, 1500
SIX = [{"name": f"joint_{i}", "unit": "rad", "low": -1.0, "high": 1.0, "group": "joints"} for i in range(6)]
SIX_HZ = 10.0


@pytest.fixture(scope="module")
def server_env() -> dict[str, str]:
    return {"HORDEWATCH_BASELINE_WARMUP_STEPS": "1000", "HORDEWATCH_BASELINE_SPAN_STEPS": "1000",
            "HORDEWATCH_ALERT_PENDING_SECONDS": "0", "HORDEWATCH_ALERT_RESOLVE_SECONDS": "600",
            "HORDEWATCH_NO_DATA_SECONDS": "36000", "HORDEWATCH_DASHBOARD_PUSH_INTERVAL_SECONDS": "0.5"}


def raise_alert(server, device_id: int, kind: str, sensors: tuple[str, ...], statistic: float, device_t: float,
                severity: str = "critical") -> None:
    engine = create_engine(server.database_url)
    try:
        with Session(engine) as session:
            observe_conditions(session, device_id, [Condition(
                kind=kind, sensors=sensors, severity=severity, statistic=statistic, threshold=7.96, p_value=None,
                baseline_version=None)], {kind}, device_t=device_t, now=datetime.now(timezone.utc),
                pending_seconds=0.0, resolve_seconds=1e9)
            session.commit()
    finally:
        engine.dispose()


def resolve_kind(server, device_id: int, kind: str, device_t: float) -> None:
    """One evaluation with nothing of ``kind`` holding: the open alerts of that kind resolve."""
    engine = create_engine(server.database_url)
    try:
        with Session(engine) as session:
            observe_conditions(session, device_id, [], {kind}, device_t=device_t, now=datetime.now(timezone.utc),
                               pending_seconds=0.0, resolve_seconds=0.0)
            session.commit()
    finally:
        engine.dispose()


def stream(server, device_id: int, token: str, frames: list[Frame], batch: int) -> None:
    """conftest.stream_frames in a thread of its own: it runs an event loop, and Playwright's
    (the browser fixture, alive across this module's two databases) runs in this one."""
    with ThreadPoolExecutor(1) as pool:
        pool.submit(stream_frames, server, device_id, token, frames, batch).result()


@pytest.fixture(scope="module")
def fleet(server):
    """Device A (MPL, 4,000 readings) with three alerts raised at chosen times, device B (MPL,
    1,500 readings, for compare) and a 6-sensor device streaming at 10 Hz."""
    session = MPLSession(duration_s=STEPS_A * 0.265 + 5, seed=3).generate()
    a, token_a = server.create_device(name=f"arm-a-{uuid.uuid4().hex[:4]}", sensor_spec="mpl-v3")
    b, token_b = server.create_device(name=f"arm-b-{uuid.uuid4().hex[:4]}", sensor_spec="mpl-v3")
    six, token_six = server.create_device(name=f"six-{uuid.uuid4().hex[:4]}", sensors=SIX)
    times = session.times[:STEPS_A]
    frames = [Frame(i, float(times[i]), session.values[i].tolist()) for i in range(STEPS_A)]
    stream(server, a["id"], token_a, frames, batch=200)
    stream(server, b["id"], token_b, frames[:STEPS_B], batch=200)
    rng = np.random.default_rng(1)
    six_frames = [Frame(i, i / SIX_HZ, (0.5 * np.sin(np.arange(6) + i / 20) + 0.01 * rng.standard_normal(6)).tolist())
                  for i in range(400)]
    stream(server, six["id"], token_six, six_frames, batch=100)
    server.wait_learned(a["id"], STEPS_A - 1, timeout=300)
    server.wait_learned(b["id"], STEPS_B - 1, timeout=300)
    server.wait_learned(six["id"], 399, timeout=120)
    t1, t2 = float(times[800]), float(times[3000])
    # A past window's alert: falling, strong (|z| 28.3), resolved 53 s later.
    raise_alert(server, a["id"], "falling", ("elbow_position",), -28.3, t1)
    resolve_kind(server, a["id"], "falling", float(times[1000]))
    # Two alerts 20 s apart on the wrist (rising 10, then falling 12): their labels overlapped.
    raise_alert(server, a["id"], "rising", ("wrist_rotation_position",), 10.0, t2, severity="warning")
    raise_alert(server, a["id"], "falling", ("wrist_rotation_position", "wrist_rotation_velocity"), -12.0, t2 + 20.0)
    with server.http() as http:
        alerts = http.get("/api/alerts", params={"device_id": a["id"], "limit": 1000}).json()["items"]
    strong = next(x for x in alerts if x["statistic"] == -28.3)
    rising = next(x for x in alerts if x["statistic"] == 10.0)
    close = next(x for x in alerts if x["statistic"] == -12.0)
    assert strong["state"] == "resolved" and rising["state"] == "firing"
    return {"a": a, "b": b, "six": six, "times": times, "strong": strong, "rising": rising, "close": close,
            "alerts": alerts}


@pytest.fixture(scope="module")
def operator(server):
    name = f"night-operator-{uuid.uuid4().hex[:4]}"
    with server.http() as http:
        created = http.post("/api/tokens", json={"name": name, "role": "operator"})
    assert created.status_code == 201, created.text
    return created.json()


@pytest.fixture
def page(browser, server):  # noqa: F811 (the browser fixture)
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    page.set_default_timeout(UI_TIMEOUT_MS)
    page.problems = page_problems(page)
    sign_in(page, server, ADMIN_TOKEN)
    yield page
    context.close()


def shot(page, name: str) -> None:
    """A screenshot for the README (docs/screenshots/ with HORDEWATCH_UPDATE_SCREENSHOTS=1)."""
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=True)


def device_url(server, device_id: int, query: str = "") -> str:
    return f"{server.base_url}/dashboard/devices/{device_id}{query}"


def rest_window(server, device_id: int, sensors: list[str], start: float, end: float) -> dict:
    with server.http() as http:
        return http.get(f"/api/devices/{device_id}/predictions",
                        params={"sensor": sensors, "start": start, "end": end, "limit": 10_000}).json()


def overlaps(alert: dict, start: float, end: float) -> bool:
    return alert["started_t"] <= end and (alert["resolved_t"] if alert["resolved_t"] is not None else np.inf) >= start


def table_alert_ids(page, table: str = "#device-alerts") -> set[int]:
    return {int(x) for x in page.eval_on_selector_all(f"{table} tbody tr[data-alert-id]",
                                                       "rows => rows.map(r => r.dataset.alertId)")}


def wait_drawn(page, chart: str = "#chart-signal") -> None:
    page.wait_for_function(f"document.querySelector('{chart}').data !== undefined")
    page.wait_for_timeout(300)  # a requestAnimationFrame and plotly's drawing


def signal_traces(page) -> list[dict]:
    return page.evaluate("""() => document.querySelector('#chart-signal').data.map((t) => ({
        name: t.name, overlay: t.meta ? t.meta.overlay || null : null, n: t.x.length,
        xmin: Math.min(...t.x), xmax: Math.max(...t.x), ys: t.y.filter((y) => y !== null).length }))""")


# ------------------------------------------------------------------------------------- history
def test_a_past_time_range_shows_that_windows_readings_and_alerts(server, fleet, page):
    a, times = fleet["a"], fleet["times"]
    page.goto(device_url(server, a["id"], "?sensor=elbow_position"))
    page.wait_for_selector("#range-mode[data-mode=live]")
    wait_drawn(page)
    # Live, the last 10 min of device time: up to the newest reading.
    page.wait_for_function(f"Number(document.querySelector('#chart-signal').dataset.end) === {float(times[-1])}")
    live = signal_traces(page)[0]
    assert live["xmax"] == pytest.approx(float(times[-1])) and live["xmin"] >= float(times[-1]) - 600

    # A custom past window: exactly that window's readings (the REST API's), and its alerts only.
    start, end = float(times[600]), float(times[1200])
    page.fill("#range-from", str(start))
    page.fill("#range-to", str(end))
    page.click("#range-apply")
    page.wait_for_selector("#range-mode[data-mode=history]")
    rest = rest_window(server, a["id"], ["elbow_position"], start, end)
    page.wait_for_function(f"Number(document.querySelector('#chart-signal').dataset.points) === {len(rest['seq'])}")
    reading = signal_traces(page)[0]
    assert reading["xmin"] >= start and reading["xmax"] <= end and reading["ys"] == len(rest["seq"])
    assert page.evaluate("document.querySelector('#chart-signal')._fullLayout.xaxis.range") == pytest.approx([start, end])
    assert re.search(r"from=[\d.]+&to=[\d.]+", page.url)
    wanted = {x["id"] for x in fleet["alerts"] if overlaps(x, start, end)}
    assert fleet["strong"]["id"] in wanted and fleet["rising"]["id"] not in wanted
    page.wait_for_function(f"document.querySelector(\"#device-alerts tr[data-alert-id='{fleet['strong']['id']}']\") !== null")
    assert table_alert_ids(page) == wanted
    # The alert's start is marked on the chart, labelled.
    assert page.locator("#chart-signal .annotation", has_text=f"falling #{fleet['strong']['id']}").count() == 1
    # The step sizes shown are the snapshot at the window's end, not the newest.
    page.wait_for_selector("#multiples-note:has-text('the last one in the range')")
    with server.http() as http:
        snapshot = http.get(f"/api/devices/{a['id']}/step-size-snapshots",
                            params={"end": end, "newest_first": True, "limit": 1}).json()[0]
    assert f"step {snapshot['step']:,}" in page.inner_text("#multiples-note")

    # Zoom: dragging across the chart selects that range.
    box = page.locator("#chart-signal .nsewdrag").first.bounding_box()
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + box["width"] * 0.25, y)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.5, y, steps=8)
    page.mouse.move(box["x"] + box["width"] * 0.75, y, steps=8)
    page.mouse.up()
    zoom_start = start + 0.25 * (end - start)
    page.wait_for_function(f"Math.abs(Number(document.querySelector('#chart-signal').dataset.start) - {zoom_start}) < {0.05 * (end - start)}")
    zoomed = signal_traces(page)[0]
    zoom = page.evaluate("[Number(document.querySelector('#chart-signal').dataset.start), Number(document.querySelector('#chart-signal').dataset.end)]")
    assert zoomed["xmin"] >= zoom[0] and zoomed["xmax"] <= zoom[1]
    assert zoomed["ys"] == len(rest_window(server, a["id"], ["elbow_position"], *zoom)["seq"])

    # Back to live with a preset (24 h): every reading, and the live feed subscribed again.
    page.click("#range-presets button[data-seconds='86400']")
    page.wait_for_selector("#range-mode[data-mode=live]")
    page.wait_for_function(f"Number(document.querySelector('#chart-signal').dataset.points) === {STEPS_A}")
    assert table_alert_ids(page) >= {fleet["strong"]["id"], fleet["rising"]["id"], fleet["close"]["id"]}
    assert page.problems == [], page.problems


def test_two_sensors_overlaid_on_one_chart(server, fleet, page):
    a, times = fleet["a"], fleet["times"]
    start, end = float(times[2900]), float(times[3300])  # after the baseline, the wrist alerts inside
    page.goto(device_url(server, a["id"], f"?sensor=elbow_position&from={start}&to={end}"))
    wait_drawn(page)
    page.select_option("#overlay-add", "elbow_load")
    page.wait_for_selector("#overlay-chips .chip[data-sensor=elbow_load]")
    page.select_option("#overlay-add", "shoulder_flexion_position")
    page.wait_for_function("document.querySelector('#chart-signal').dataset.sensors === 'elbow_position,elbow_load,shoulder_flexion_position'")
    rest = rest_window(server, a["id"], ["elbow_position", "elbow_load", "shoulder_flexion_position"], start, end)
    page.wait_for_function("document.querySelector('#chart-signal').data.filter((t) => t.meta && t.meta.overlay).length === 2")
    traces = {t["overlay"]: t for t in signal_traces(page) if t["overlay"]}
    assert set(traces) == {"elbow_load", "shoulder_flexion_position"}
    for name in traces:
        assert traces[name]["ys"] == len(rest["seq"])
    drawn = page.evaluate("""() => document.querySelector('#chart-signal').data.filter((t) => t.meta && t.meta.overlay)
        .map((t) => [t.meta.overlay, t.yaxis || 'y', t.y.slice(0, 3)])""")
    by_name = {name: (axis, ys) for name, axis, ys in drawn}
    load = next(s for s in rest["sensors"] if s["name"] == "elbow_load")
    assert by_name["elbow_load"][1] == pytest.approx(load["reading"][:3])
    # elbow_load is in N (another unit than rad): on the right axis; shoulder_flexion_position (rad) on the left.
    assert by_name["elbow_load"][0] == "y2" and by_name["shoulder_flexion_position"][0] == "y"
    assert "overlay=elbow_load%2Cshoulder_flexion_position" in page.url or "overlay=elbow_load,shoulder_flexion_position" in page.url
    page.wait_for_selector("#chart-divergence .main-svg")
    page.wait_for_selector("#multiples .multiple")
    shot(page, "history")
    assert fits_phone_width(page)
    # Removing one takes it off the chart.
    page.click("#overlay-chips .chip[data-sensor=elbow_load] button")
    page.wait_for_function("document.querySelector('#chart-signal').dataset.sensors === 'elbow_position,shoulder_flexion_position'")
    assert page.problems == [], page.problems


def test_one_sensor_compared_across_devices(server, fleet, page):
    a, b = fleet["a"], fleet["b"]
    page.goto(f"{server.base_url}/static/dashboard/compare.html?sensor=elbow_position&devices={a['id']},{b['id']}&range=86400")
    page.wait_for_function(f"document.querySelector('#chart-compare').dataset.devices === '{a['id']},{b['id']}'")
    # What the REST API gives for the same request (the page asks for at most 2,000 points a device).
    with server.http() as http:
        expected = sum(len(http.get(f"/api/devices/{d['id']}/predictions", params={
            "sensor": "elbow_position", "start": float(fleet["times"][-1]) - 86400, "limit": 10_000,
            "max_points": 2000}).json()["seq"]) for d in (a, b))
    assert expected == 2000 + STEPS_B  # device A's 4,000 downsampled to every 2nd
    page.wait_for_function(f"Number(document.querySelector('#chart-compare').dataset.points) === {expected}")
    names = page.evaluate("document.querySelector('#chart-compare').data.map((t) => t.name)")
    assert names == [a["name"], b["name"]]
    shot(page, "compare")
    assert fits_phone_width(page)
    # The six-sensor device has no elbow_position: it is not offered.
    assert page.locator(f"#compare-devices [data-device-id='{fleet['six']['id']}']").count() == 0
    page.uncheck(f"#compare-devices [data-device-id='{b['id']}'] input")
    page.wait_for_function(f"document.querySelector('#chart-compare').dataset.devices === '{a['id']}'")
    assert page.problems == [], page.problems


# ------------------------------------------------------------------------------------- alert links
def test_an_alert_link_selects_its_sensor_and_zooms_to_its_time(server, fleet, page):
    a, rising = fleet["a"], fleet["rising"]
    page.goto(f"{server.base_url}/dashboard/alerts?state=pending&state=firing&state=resolved&device_id={a['id']}")
    row = page.locator(f"#alerts tbody tr[data-alert-id='{rising['id']}']")
    link = row.locator("a.sensor-link", has_text="wrist_rotation_position")
    href = link.get_attribute("href")
    assert href.startswith(f"/dashboard/devices/{a['id']}?") and "sensor=wrist_rotation_position" in href and "t=" in href
    link.click()
    page.wait_for_url(re.compile(rf"/dashboard/devices/{a['id']}\?"))
    page.wait_for_function("document.querySelector('#sensor-select').value === 'wrist_rotation_position'")
    page.wait_for_selector("#range-mode[data-mode=history]")
    wait_drawn(page)
    t = rising["started_t"]
    window = page.evaluate("[Number(document.querySelector('#chart-signal').dataset.start), Number(document.querySelector('#chart-signal').dataset.end)]")
    assert window[0] < t < window[1] and window[1] - window[0] <= 600 + 1e-6
    assert page.evaluate("document.querySelector('#chart-signal').dataset.sensors") == "wrist_rotation_position"
    page.wait_for_selector(f"#device-alerts tr.focused[data-alert-id='{rising['id']}']")
    # The chart is scrolled into view.
    top = page.evaluate("document.querySelector('#chart-signal').getBoundingClientRect().top")
    assert 0 <= top < 800
    # Inside the device page, a sensor link of the other alert follows it without a reload.
    page.evaluate("window.__same_page = true")
    page.locator(f"#device-alerts tr[data-alert-id='{fleet['close']['id']}'] a.sensor-link",
                 has_text="wrist_rotation_velocity").click()
    page.wait_for_function("document.querySelector('#sensor-select').value === 'wrist_rotation_velocity'")
    page.wait_for_selector(f"#device-alerts tr.focused[data-alert-id='{fleet['close']['id']}']")
    assert page.evaluate("window.__same_page") is True
    assert page.problems == [], page.problems


# ------------------------------------------------------------------------------------- issue 15 defects
def test_alert_marker_labels_do_not_overlap(server, fleet, page):
    """Two alerts 20 s apart in a 600 s window: their labels ('rising #n', 'falling #m') were
    drawn 3.3 % of the width (about 37 px) apart, overlapping ("no_no_data #5")."""
    a, rising, close = fleet["a"], fleet["rising"], fleet["close"]
    page.goto(device_url(server, a["id"], f"?sensor=wrist_rotation_position&t={rising['started_t']}"))
    wait_drawn(page)
    page.wait_for_function("document.querySelectorAll('#chart-signal .annotation').length >= 2")
    boxes = page.evaluate("""() => [...document.querySelectorAll('#chart-signal .annotation .annotation-text-g')]
        .map((g) => { const r = g.getBoundingClientRect(); return [g.textContent, r.left, r.top, r.right, r.bottom]; })""")
    texts = [b[0] for b in boxes]
    assert f"rising #{rising['id']}" in texts and f"falling #{close['id']}" in texts, texts
    for i, (_, l1, t1, r1, b1) in enumerate(boxes):
        for _, l2, t2, r2, b2 in boxes[i + 1:]:
            assert l1 >= r2 or l2 >= r1 or t1 >= b2 or t2 >= b1, boxes


def test_threshold_drawn_at_plus_and_minus_with_the_axis_covering_both(server, fleet, page):
    a = fleet["a"]
    with server.http() as http:
        assert http.get(f"/api/devices/{a['id']}/baseline-status").json()["state"] == "active"
    page.goto(device_url(server, a["id"], "?sensor=elbow_position&range=86400"))
    page.wait_for_function("Number(document.querySelector('#chart-divergence').dataset.points) > 0")
    wait_drawn(page, "#chart-divergence")
    drawn = page.evaluate("""() => { const c = document.querySelector('#chart-divergence');
        const pick = (sign) => c.data.find((t) => t.meta && t.meta.threshold === sign);
        const last = (t) => t.y.filter((y) => y !== null).slice(-1)[0];
        return { plus: last(pick('+')), minus: last(pick('-')), range: c._fullLayout.yaxis.range,
                 legend: [...c.querySelectorAll('.legendtext')].map((x) => x.textContent) }; }""")
    assert drawn["plus"] > 0 and drawn["minus"] == pytest.approx(-drawn["plus"])
    assert drawn["range"][0] < -drawn["plus"] and drawn["range"][1] > drawn["plus"], drawn
    assert sum("threshold" in x for x in drawn["legend"]) == 1


def test_alerts_sorted_by_strength_and_shown_against_the_threshold(server, fleet, page):
    """Sorting by the statistic: the strongest falling alert (-28.3) first, not last, and shown as
    '|z| 28.3 / 7.96' (it read '-28.3 / 7.96': below the threshold)."""
    a, strong, rising = fleet["a"], fleet["strong"], fleet["rising"]
    page.goto(f"{server.base_url}/dashboard/alerts?state=pending&state=firing&state=resolved&device_id={a['id']}")
    page.locator(f"#alerts tbody tr[data-alert-id='{strong['id']}']").wait_for()
    page.click("th button[data-sort=statistic]")
    page.wait_for_url(re.compile(r"sort=statistic"))
    page.wait_for_selector("th button[data-sort=statistic][aria-sort=descending]")
    page.wait_for_timeout(500)
    ids = [int(x) for x in page.eval_on_selector_all("#alerts tbody tr[data-alert-id]", "rows => rows.map(r => r.dataset.alertId)")]
    strengths = [float(re.search(r"\|z\| ([\d.,]+)", x).group(1).replace(",", ""))
                 for x in page.eval_on_selector_all("#alerts tbody [data-testid=strength]", "cells => cells.map(c => c.textContent)")]
    assert strengths == sorted(strengths, reverse=True), strengths
    assert ids.index(strong["id"]) < ids.index(rising["id"])
    assert page.locator(f"#alerts tbody tr[data-alert-id='{strong['id']}'] [data-testid=strength]").inner_text() == "|z| 28.3 / 7.96"


def test_small_multiple_labels_are_not_cut(server, fleet, page):
    """thumb_accel_x, _y and _z all read "thumb_ac..." in their tiles."""
    page.goto(device_url(server, fleet["a"]["id"]))
    page.wait_for_selector("#multiples .multiple[data-sensor=thumb_accel_x]")
    cut = page.evaluate("""() => [...document.querySelectorAll('#multiples .multiple .label')]
        .filter((l) => l.scrollWidth > l.clientWidth + 1 || l.scrollHeight > l.clientHeight + 1).map((l) => l.textContent)""")
    assert cut == []
    assert page.inner_text("#multiples .multiple[data-sensor=thumb_accel_x] .label").replace("\n", "") == "thumb_accel_x"
    assert page.get_attribute("#multiples .multiple[data-sensor=thumb_accel_x]", "title").startswith("thumb_accel_x")


def test_texts_speak_of_this_device_not_the_mpl(server, fleet, page):
    six = fleet["six"]
    page.goto(device_url(server, six["id"]))
    wait_drawn(page)
    assert page.get_attribute("#sensor-search", "placeholder") == "search 6 sensors or a group…"
    page.wait_for_selector("#signal-note:has-text('sample period')")
    note = page.inner_text("#signal-note")
    assert "MPL" not in note and "measured sample period of 0.1 s" in note, note
    page.wait_for_selector("#facts:has-text('sample period: 0.1 s')")


def test_sign_in_hint_names_no_demo_folder(server, browser):  # noqa: F811
    context = browser.new_context()
    page = context.new_page()
    try:
        page.goto(server.base_url + "/dashboard/sign-in")
        assert "hordewatch-demo" not in page.content()
        hint = page.inner_text("#token-hint")
        assert "HORDEWATCH_ADMIN_TOKEN" in hint and "data directory" in hint
    finally:
        context.close()


# ------------------------------------------------------------------------------------- silences and acknowledgements
def test_operator_silences_an_alert_and_acknowledges_it_by_name(server, fleet, operator, browser):  # noqa: F811
    a, rising, strong = fleet["a"], fleet["rising"], fleet["strong"]
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    page.set_default_timeout(UI_TIMEOUT_MS)
    problems = page_problems(page)
    try:
        sign_in(page, server, operator["token"])
        page.wait_for_selector("#live-status[data-state=live]")  # the feed takes a named token
        assert operator["name"] in page.inner_text("#role") and "operator" in page.inner_text("#role")

        # From the alert's row, "silence..." opens the silences page with matchers for it.
        page.goto(f"{server.base_url}/dashboard/alerts?device_id={a['id']}")
        page.locator(f"#alerts tbody tr[data-alert-id='{rising['id']}'] a.silence-link").click()
        page.wait_for_url(re.compile(r"/static/dashboard/silences.html\?"))
        values = page.eval_on_selector_all("#matchers .matcher", """rows => rows.map((r) => [
            r.querySelector('[name=matcher-name]').value, r.querySelector('[name=matcher-value]').value])""")
        assert values == [["device_id", str(a["id"])], ["sensor", "wrist_rotation_position"], ["kind", "rising"]]
        page.fill("input[name=comment]", "wrist maintenance")
        page.click("#duration-presets button[data-hours='1']")
        page.click("#create-silence")
        page.wait_for_selector("#create-note:has-text('created (active)')")
        row = page.locator("#silences tbody tr[data-state=active]").filter(has_text="wrist maintenance")
        row.wait_for()
        assert row.locator("[data-testid=created-by]").inner_text() == operator["name"]
        row.get_by_role("link", name=f"rising #{rising['id']}").wait_for()
        shot(page, "silences")
        assert fits_phone_width(page)
        with server.http() as http:
            silence = next(s for s in http.get("/api/silences", params={"state": "active"}).json()
                           if s["comment"] == "wrist maintenance")
            assert silence["created_by"] == operator["name"]
            assert http.get(f"/api/alerts/{rising['id']}").json()["silenced_by"] == [silence["id"]]
            assert http.get(f"/api/alerts/{strong['id']}").json()["silenced"] is False

        # The alert is marked silenced on the alerts page and on its device's page; the other is not.
        page.goto(f"{server.base_url}/dashboard/alerts?state=pending&state=firing&state=resolved&device_id={a['id']}")
        page.locator(f"#alerts tbody tr[data-alert-id='{rising['id']}'][data-silenced=yes] [data-testid=silenced]").wait_for()
        assert page.locator(f"#alerts tbody tr[data-alert-id='{strong['id']}'][data-silenced=no]").count() == 1
        page.goto(device_url(server, a["id"], f"?sensor=wrist_rotation_position&t={rising['started_t']}"))
        page.locator(f"#device-alerts tr[data-alert-id='{rising['id']}'] [data-testid=silenced]").wait_for()

        # Acknowledge as the operator, with a comment: its name and the comment shown, and kept.
        ack_row = page.locator(f"#device-alerts tr[data-alert-id='{rising['id']}']")
        ack_row.get_by_role("button", name="Acknowledge").click()
        ack_row.locator("input.ack-comment").fill("checked: cable loose")
        ack_row.locator("button.ack-confirm").click()
        ack_row.locator(f"[data-testid=acknowledged]:has-text('acknowledged by {operator['name']}')").wait_for()
        assert "checked: cable loose" in ack_row.inner_text()
        with server.http() as http:
            acknowledged = http.get(f"/api/alerts/{rising['id']}").json()
        assert acknowledged["acknowledged_by"] == operator["name"]
        assert acknowledged["acknowledge_comment"] == "checked: cable loose"
        page.goto(f"{server.base_url}/dashboard/alerts?device_id={a['id']}")
        page.locator(f"#alerts tbody tr[data-alert-id='{rising['id']}'] [data-testid=acknowledged]"
                     f":has-text('by {operator['name']}')").wait_for()

        # Expire the silence: the mark goes.
        page.goto(f"{server.base_url}/static/dashboard/silences.html")
        page.locator(f"#silences tbody tr[data-silence-id='{silence['id']}'] button.expire").click()
        page.select_option("#state-filter", "expired")
        page.locator(f"#silences tbody tr[data-silence-id='{silence['id']}'][data-state=expired]").wait_for()
        with server.http() as http:
            assert http.get(f"/api/alerts/{rising['id']}").json()["silenced"] is False
        assert problems == [], problems
    finally:
        context.close()


def test_fleet_row_says_reconnecting_while_the_page_reconnects(server, fleet, page):
    """The fleet row said "streaming" while the page's own socket was reconnecting (stale)."""
    six = fleet["six"]
    # Keep device six streaming so that its row says "streaming" before the restart.
    page.goto(server.base_url + "/dashboard/")
    page.wait_for_selector("#live-status[data-state=live]")
    row = page.locator(f"#fleet-body tr[data-device-id='{fleet['a']['id']}'] [data-testid=device-state]")
    row.wait_for()
    assert row.inner_text() != "reconnecting"
    server.stop()
    try:
        page.wait_for_selector("#live-status[data-state=reconnecting]")
        page.wait_for_selector(f"#fleet-body tr[data-device-id='{six['id']}'] [data-testid=device-state]:text-is('reconnecting')")
        assert set(page.eval_on_selector_all("#fleet-body [data-testid=device-state]", "xs => xs.map(x => x.textContent)")) == {"reconnecting"}
    finally:
        server.start()
    page.wait_for_selector("#live-status[data-state=live]")
    page.wait_for_function(f"""document.querySelector("#fleet-body tr[data-device-id='{six['id']}'] [data-testid=device-state]")
        .textContent !== 'reconnecting'""")
