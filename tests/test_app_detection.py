"""End to end, on a running server, SQLite and Postgres: simulated devices stream, the healthy
baseline is captured after the warm-up, and faults injected after it give alerts.

Three devices stream the same simulated MPL session at once: one healthy, one whose elbow
sensors break (N(centre, 3 x range)) and one whose elbow sensors stick (near-constant, at
95% of their range) ``FAULT_AFTER_BASELINE`` steps after the baseline. The engine profile is
the service's default (4,000 prototypes), as the detection benchmark measures it.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from engine.faults import Broken, Stuck
from engine.mpl import SENSOR_GROUPS, MPL_SENSORS, MPLSession
from tests.conftest import ServerProcess, frames_from_stream, stream_frames

WARMUP, SPAN = 6000, 4000
BASELINE_STEP = WARMUP + SPAN
FAULT_STEP = BASELINE_STEP + 500
N_STEPS = FAULT_STEP + 1800
# The documented detection delay the tests hold the detector to (README, "Detection"): an
# alert fires within 10 minutes of device time of the onset (the benchmark's p90 is far below).
MAX_DELAY_S = 600.0
ELBOW = {MPL_SENSORS[i].name for i in SENSOR_GROUPS["elbow"]}

DETECTION_ENV = {
    "HORDEWATCH_ENGINE_PROTOTYPES": "4000",
    "HORDEWATCH_HISTOGRAM_EVERY_STEPS": "100",
    "HORDEWATCH_CHECKPOINT_EVERY_STEPS": "2000",
    "HORDEWATCH_LEARN_CHUNK_READINGS": "256",
    "HORDEWATCH_LEARN_INTERVAL_SECONDS": "0.05",
    "HORDEWATCH_BASELINE_WARMUP_STEPS": str(WARMUP),
    "HORDEWATCH_BASELINE_SPAN_STEPS": str(SPAN),
    "HORDEWATCH_ALERT_PENDING_SECONDS": "60",
    "HORDEWATCH_ALERT_RESOLVE_SECONDS": "120",
    "HORDEWATCH_NO_DATA_SECONDS": "3600",  # the devices stop at the end: not what this tests
}


@pytest.fixture(scope="module")
def server_env():
    return DETECTION_ENV


@pytest.fixture(scope="module")
def streamed(server: ServerProcess):
    """Stream the three devices at once; return {scenario: (device, onset t)}."""
    session = MPLSession(duration_s=N_STEPS * 0.265 + 1, seed=5).generate()
    values, times = session.values[:N_STEPS], session.times[:N_STEPS]
    scenarios = {
        "healthy": values,
        "broken": Broken.relative_to_range("elbow", start=FAULT_STEP, seed=11).apply(values),
        "stuck": Stuck.relative_to_range("elbow", start=FAULT_STEP, level=0.95, std_fraction=0.005,
                                         seed=12).apply(values),
    }
    devices, errors = {}, []

    def stream(name, device, token, stream_values):
        try:
            stream_frames(server, device["id"], token, frames_from_stream(stream_values, times), batch=50)
        except Exception as error:  # surfaced below, in the test's thread
            errors.append((name, error))

    threads = []
    for name, stream_values in scenarios.items():
        device, token = server.create_device(name=f"{name}-{time.monotonic_ns()}", sensor_spec="mpl-v3")
        devices[name] = device
        threads.append(threading.Thread(target=stream, args=(name, device, token, stream_values)))
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors, errors
    for device in devices.values():
        server.wait_learned(device["id"], N_STEPS - 1, timeout=600)
    return {name: (device, float(times[FAULT_STEP])) for name, device in devices.items()}


def alerts(server: ServerProcess, **params) -> dict:
    with server.http() as http:
        response = http.get("/api/alerts", params={"limit": 500, **params})
    assert response.status_code == 200, response.text
    return response.json()


def test_the_baseline_is_captured_after_the_warm_up(server, streamed):
    for device, _ in streamed.values():
        with server.http() as http:
            baseline = http.get(f"/api/devices/{device['id']}/baseline").json()
            status = http.get(f"/api/devices/{device['id']}/baseline-status").json()
        assert baseline["version"] == 1 and baseline["state"] == "active" and baseline["reason"] == "warm-up"
        assert baseline["step_to"] == BASELINE_STEP and baseline["step_from"] == WARMUP + 100
        assert len(baseline["histograms"]) == 108 and len(baseline["scales"]) == 108
        assert status["state"] == "active" and status["version"] == 1


def test_a_healthy_run_gives_no_alert(server, streamed):
    device, _ = streamed["healthy"]
    page = alerts(server, device_id=device["id"])
    assert page["total"] == 0, page["items"]
    with server.http() as http:
        divergence = http.get(f"/api/devices/{device['id']}/divergence", params={"limit": 10_000}).json()
    judged = [s for s in divergence["statistic"] if s is not None]
    assert len(judged) > 0 and max(judged) < divergence["threshold"][-1]


@pytest.mark.parametrize("scenario, kind", [("broken", "falling"), ("stuck", "rising")])
def test_a_fault_fires_an_alert_of_its_kind_naming_elbow_sensors(server, streamed, scenario, kind):
    device, onset_t = streamed[scenario]
    firing = alerts(server, device_id=device["id"], kind=kind, state="firing")["items"]
    elbow_alerts = [alert for alert in firing if set(alert["sensors"]) & ELBOW]
    assert elbow_alerts, alerts(server, device_id=device["id"])["items"]
    first = min(elbow_alerts, key=lambda alert: alert["started_t"])
    assert onset_t <= first["started_t"] <= onset_t + MAX_DELAY_S
    assert first["baseline_version"] == 1 and first["statistic"] * (1 if kind == "rising" else -1) >= first["threshold"]
    assert 0 <= first["p_value"] <= 1
    # Nothing before the onset: every alert of the run started after the fault.
    assert all(alert["started_t"] >= onset_t for alert in alerts(server, device_id=device["id"])["items"])


def test_acknowledge_then_a_baseline_reset_resolves_the_fault_alerts(server, streamed):
    device, _ = streamed["broken"]
    open_alert = alerts(server, device_id=device["id"], kind="falling", state="firing")["items"][0]
    with server.http() as http:
        acknowledged = http.post(f"/api/alerts/{open_alert['id']}/acknowledge")
        assert acknowledged.status_code == 200, acknowledged.text
        assert acknowledged.json()["acknowledged_at"] is not None
        assert http.get(f"/api/alerts/{open_alert['id']}").json()["acknowledged_at"] is not None

        reset = http.delete(f"/api/devices/{device['id']}/baseline")
        assert reset.status_code == 200, reset.text
        assert reset.json()["state"] == "warming up"
        assert http.get(f"/api/devices/{device['id']}/baseline").status_code == 404
        retired = http.get(f"/api/devices/{device['id']}/baseline", params={"version": 1}).json()
        assert retired["state"] == "retired"
    remaining = alerts(server, device_id=device["id"], state=["pending", "firing"])
    assert remaining["total"] == 0, remaining["items"]
    resolved = alerts(server, device_id=device["id"], state="resolved")["items"]
    assert open_alert["id"] in {alert["id"] for alert in resolved}


def test_a_baseline_can_be_captured_on_request_and_is_versioned(server, streamed):
    device, _ = streamed["stuck"]
    with server.http() as http:
        captured = http.post(f"/api/devices/{device['id']}/baseline")
        assert captured.status_code == 201, captured.text
        assert captured.json()["version"] == 2 and captured.json()["reason"] == "request"
        assert http.get(f"/api/devices/{device['id']}/baseline", params={"version": 1}).json()["state"] == "retired"
        viewer_refused = http.post(f"/api/devices/{device['id']}/baseline", headers={"Authorization": "Bearer nope"})
        assert viewer_refused.status_code == 401


def test_the_snapshots_carry_the_statistics_the_alerts_were_judged_on(server, streamed):
    device, onset_t = streamed["broken"]
    with server.http() as http:
        page = http.get(f"/api/devices/{device['id']}/divergence",
                        params={"sensor": sorted(ELBOW), "limit": 10_000}).json()
    t = np.array(page["t"])
    first_fired = min(alert["fired_at_t"] if "fired_at_t" in alert else alert["started_t"]
                      for alert in alerts(server, device_id=device["id"], kind="falling")["items"])
    after = (t > first_fired) & (t <= t[-1])
    assert after.sum() >= 5
    statistics = np.array([[np.nan if s is None else s for s in series["statistic"]] for series in page["sensors"]])
    strongest_falling = np.nanmin(statistics[:, after], axis=0)
    threshold = page["threshold"][-1]
    # Latched: after the delay, some elbow sensor stays beyond the threshold, falling.
    assert np.mean(strongest_falling <= -threshold) >= 0.9
    assert {series["name"] for series in page["sensors"]} == ELBOW


@pytest.mark.parametrize("n_sensors", [1, 2, 3])
def test_residuals_enabled_never_break_a_small_device(n_sensors):
    # The residuals judge each GVF against the median GVF, so they need three sensors; with the
    # setting on, a one- or two-sensor device (which the server accepts) learns without them.
    from app.config import Settings
    from app.monitoring.detection import monitor_for

    sensors = [{"name": f"s{i}", "low": 0.0, "high": 1.0} for i in range(n_sensors)]
    monitor = monitor_for(sensors, Settings(residual_enabled=True, baseline_warmup_steps=100,
                                            baseline_span_steps=300, histogram_every_steps=50,
                                            engine_prototypes=200))
    assert (monitor.residuals is None) == (n_sensors < 3)
    rng = np.random.default_rng(n_sensors)
    for step in range(1500):  # past the baseline: warm-up 100 + 12 snapshots of 50
        monitor.learn(step * 0.5, rng.uniform(0.2, 0.8, n_sensors))
    status = monitor.detector_status()
    assert status["step_size"]["calibrated"] and status["checks"]["calibrated"] is not None
    assert (status["residuals"] is None) == (n_sensors < 3)
