"""Alerts resolve once the evidence is gone: a healthy stream with a transient excursion, end to end.

On a real server (``hordewatch serve`` in a subprocess; SQLite and Postgres, Postgres never
skipped: tests/conftest.py), a simulated MPL streams over the real WebSocket. Its elbow sensors
stick (near-constant at 95 % of their range) for ``EXCURSION_READINGS`` readings (26.5 s of device
time) after the healthy baseline, then read healthy again for ``AFTER_READINGS`` (6.6 min, many
times ``alert_resolve_seconds``). A small engine (500 prototypes, a snapshot every 50 readings,
warm-up and baseline span 1,000 readings each, pending 10 s, resolve 30 s) keeps it under a minute
per database.

The excursion raises alerts on the elbow's sensors and they fire (REST /api/alerts); once the
elbow is healthy again every alert must reach ``resolved`` (in device time, after the repair and
before the stream ends) and none may be open at the end (issue 12, "Alerts resolve").

Found with this test (engine/detection.py at bed8956): the alerts stayed ``firing`` to the end of
the stream. The detector's windowed change falls back to healthy (device
statistic about 1 against a threshold of 7.96) within a window, but each implicated sensor is
*latched* by ``engine.detection.StepSizeDivergence`` until its relative step-size level comes
back within half a threshold of where it was before the change, and TIDBD's step sizes do not
come back after a repair: the latched displacement stays at its peak (about 24 baseline units
here, 22 after only 13 s stuck), so the detector keeps reporting the condition and
``engine.alerting`` (correctly, given the condition) never resolves it. Since 989c573 a latch is
held at most ``hold`` snapshots (one window) after the windowed statistic last implicated the
sensor, and the test passes on both databases.
"""

from __future__ import annotations

import time

import pytest

from engine.faults import Stuck
from engine.mpl import MPL_SENSORS, SENSOR_GROUPS, MPLSession
from tests.conftest import SMALL_ENGINE, ServerProcess, frames_from_stream, stream_frames

WARMUP, SPAN, EVERY = 1000, 1000, 50
BASELINE_STEP = WARMUP + SPAN
ONSET = BASELINE_STEP + 500
EXCURSION_READINGS = 100          # 26.5 s of device time at the MPL's 0.265 s
REPAIR = ONSET + EXCURSION_READINGS
AFTER_READINGS = 1500             # 6.6 min of healthy device time after the repair
N_STEPS = REPAIR + AFTER_READINGS
PENDING_S, RESOLVE_S = 10.0, 30.0
ELBOW = {MPL_SENSORS[i].name for i in SENSOR_GROUPS["elbow"]}

TRANSIENT_ENV = {
    **SMALL_ENGINE,
    "HORDEWATCH_HISTOGRAM_EVERY_STEPS": str(EVERY),
    "HORDEWATCH_CHECKPOINT_EVERY_STEPS": "1000",
    "HORDEWATCH_LEARN_CHUNK_READINGS": "256",
    "HORDEWATCH_BASELINE_WARMUP_STEPS": str(WARMUP),
    "HORDEWATCH_BASELINE_SPAN_STEPS": str(SPAN),
    "HORDEWATCH_ALERT_PENDING_SECONDS": str(PENDING_S),
    "HORDEWATCH_ALERT_RESOLVE_SECONDS": str(RESOLVE_S),
    "HORDEWATCH_NO_DATA_SECONDS": "3600",  # the device stops at the end: not what this tests
}


@pytest.fixture(scope="module")
def server_env():
    return TRANSIENT_ENV


@pytest.fixture(scope="module")
def streamed(server: ServerProcess):
    """One device streams the healthy session with the transient stuck elbow; returns (device, onset t, repair t)."""
    session = MPLSession(duration_s=N_STEPS * 0.265 + 1, seed=3).generate()
    values, times = session.values[:N_STEPS], session.times[:N_STEPS]
    stuck = Stuck.relative_to_range("elbow", start=ONSET, level=0.95, std_fraction=0.005, seed=12).apply(values)
    transient = values.copy()
    transient[ONSET:REPAIR] = stuck[ONSET:REPAIR]  # stuck for a while, then healthy again
    assert (transient[REPAIR:] == values[REPAIR:]).all() and (transient[:ONSET] == values[:ONSET]).all()
    device, token = server.create_device(name=f"transient-{time.monotonic_ns()}", sensor_spec="mpl-v3")
    started = time.monotonic()
    stream_frames(server, device["id"], token, frames_from_stream(transient, times), batch=100)
    server.wait_learned(device["id"], N_STEPS - 1, timeout=300)
    print(f"streamed and learned {N_STEPS} readings in {time.monotonic() - started:.1f} s")
    return device, float(times[ONSET]), float(times[REPAIR]), float(times[-1])


def alerts(server: ServerProcess, **params) -> dict:
    with server.http() as http:
        response = http.get("/api/alerts", params={"limit": 500, **params})
    assert response.status_code == 200, response.text
    return response.json()


def test_the_baseline_is_captured_before_the_excursion(server, streamed):
    device, _, _, _ = streamed
    with server.http() as http:
        baseline = http.get(f"/api/devices/{device['id']}/baseline").json()
    assert baseline["state"] == "active" and baseline["step_to"] == BASELINE_STEP


def test_the_excursion_fires_an_alert_on_the_elbow_and_nothing_before_it(server, streamed):
    device, onset_t, repair_t, _ = streamed
    every = alerts(server, device_id=device["id"])["items"]
    assert every, "the transient excursion raised no alert"
    assert all(alert["started_t"] >= onset_t for alert in every), every  # the healthy stretch before: nothing
    fired = [alert for alert in every if alert["state"] in ("firing", "resolved") and alert["fired_at"] is not None]
    elbow = [alert for alert in fired if set(alert["sensors"]) & ELBOW]
    assert elbow, every
    first = min(elbow, key=lambda alert: alert["started_t"])
    assert onset_t <= first["started_t"] <= repair_t + PENDING_S + 60, first  # while stuck, or right after


def test_once_the_elbow_is_healthy_again_every_alert_resolves(server, streamed):
    device, _, repair_t, end_t = streamed
    assert end_t - repair_t > 10 * RESOLVE_S
    still_open = alerts(server, device_id=device["id"], state=["pending", "firing"])
    assert still_open["total"] == 0, [(a["id"], a["kind"], a["sensors"], a["state"], a["statistic"])
                                      for a in still_open["items"]]
    resolved = alerts(server, device_id=device["id"], state="resolved")["items"]
    assert any(set(alert["sensors"]) & ELBOW and alert["fired_at"] is not None for alert in resolved)
    for alert in resolved:  # each ended after the repair, in device time, at least resolve_seconds after its evidence
        assert repair_t <= alert["resolved_t"] <= end_t, alert
        assert alert["resolved_t"] - alert["last_seen_t"] >= RESOLVE_S, alert
