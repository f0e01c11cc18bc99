"""One stream, two paths, the same decisions: a real server (WebSocket ingestion, the learner,
the database) and the detection benchmark's in-memory path (bench/detection_streams.py's
MonitoredStream: engine.monitoring.HordeMonitor + engine.alerting.AlertBook, built from the
benchmark's BenchConfig) give the same step-size snapshots' statistics, the same baseline and
the same alert transitions, on SQLite and on Postgres.

The stream is a simulated MPL session whose elbow sensors break (N(centre, 3 x range)) for a
while and are then repaired, so that alerts open, fire and resolve. A small engine and a
short warm-up, baseline and pending time keep it to about a minute per database.
"""

from __future__ import annotations

import pytest

from bench.detection_streams import BenchConfig, MonitoredStream
from engine.faults import Broken
from engine.mpl import MPL_SENSORS, SENSOR_GROUPS, SENSOR_NAMES, MPLSession
from engine.profile import EngineProfile
from tests.conftest import SMALL_ENGINE, ServerProcess, frames_from_stream, stream_frames

WARMUP, SPAN, EVERY = 2000, 2000, 50
FAULT, REPAIR, N_STEPS = 5000, 6500, 8000
ELBOW = {MPL_SENSORS[i].name for i in SENSOR_GROUPS["elbow"]}
ENV = {
    "HORDEWATCH_BASELINE_WARMUP_STEPS": str(WARMUP),
    "HORDEWATCH_BASELINE_SPAN_STEPS": str(SPAN),
    "HORDEWATCH_DETECTION_WINDOW_SNAPSHOTS": "5",
    "HORDEWATCH_ALERT_PENDING_SECONDS": "20",
    "HORDEWATCH_ALERT_RESOLVE_SECONDS": "30",
    "HORDEWATCH_NO_DATA_SECONDS": "3600",  # the device stops at the end: not what this tests
}
# The same configuration as the server's environment (SMALL_ENGINE and ENV), as the benchmark spells it.
CONFIG = BenchConfig(profile=EngineProfile(prototypes=int(SMALL_ENGINE["HORDEWATCH_ENGINE_PROTOTYPES"]),
                                           active_ratio=float(SMALL_ENGINE["HORDEWATCH_ENGINE_ACTIVE_RATIO"])),
                     snapshot_every=int(SMALL_ENGINE["HORDEWATCH_HISTOGRAM_EVERY_STEPS"]), warmup_steps=WARMUP,
                     span_steps=SPAN, window=5, pending_s=20.0, resolve_s=30.0)


@pytest.fixture(scope="module")
def server_env():
    return ENV


@pytest.fixture(scope="module")
def stream():
    session = MPLSession(duration_s=N_STEPS * 0.265 + 1, seed=9).generate()
    values, times = session.values[:N_STEPS].copy(), session.times[:N_STEPS]
    broken = Broken.relative_to_range("elbow", start=FAULT, seed=13).apply(values)
    values[FAULT:REPAIR] = broken[FAULT:REPAIR]  # repaired at REPAIR: its alerts resolve
    return times, values


@pytest.fixture(scope="module")
def in_memory(stream):
    """The benchmark's path: the HordeMonitor and AlertBook bench/detection.py learns with."""
    times, values = stream
    device = MonitoredStream.for_benchmark(CONFIG, raw=False, keep_statistics=True)
    device.learn(times, values)
    return device


@pytest.fixture(scope="module")
def served(server: ServerProcess, stream):
    times, values = stream
    device, token = server.create_device(name="one-pipeline", sensor_spec="mpl-v3")
    stream_frames(server, device["id"], token, frames_from_stream(values, times), batch=50)
    server.wait_learned(device["id"], N_STEPS - 1, timeout=600)
    return device


def get(server: ServerProcess, path: str, **params) -> dict:
    with server.http() as http:
        response = http.get(path, params=params)
    assert response.status_code == 200, response.text
    return response.json()


def test_the_server_runs_the_benchmarks_configuration(served):
    assert EngineProfile.from_dict(served["engine_profile"]) == CONFIG.profile
    assert [(s["name"], s["low"], s["high"]) for s in served["sensors"]] == [
        (s.name, s.low, s.high) for s in MPL_SENSORS]


def test_the_same_snapshots_statistics(server, served, in_memory):
    page = get(server, f"/api/devices/{served['id']}/divergence", limit=10_000, sensor=list(SENSOR_NAMES))
    snapshots = in_memory.snapshots
    assert len(snapshots) == (N_STEPS - 1) // EVERY
    assert page["step"] == [s[0] for s in snapshots]
    assert page["t"] == [s[1] for s in snapshots]
    assert page["statistic"] == [s[2] for s in snapshots]
    assert page["threshold"] == [s[3] for s in snapshots]
    assert page["baseline_version"] == [s[4] for s in snapshots]
    judged = [k for k, statistics in enumerate(in_memory.statistics) if statistics is not None]
    assert judged and judged[0] == (WARMUP + SPAN) // EVERY  # scored from the snapshot after the baseline
    for k, statistics in enumerate(in_memory.statistics):
        served_statistics = [series["statistic"][k] for series in page["sensors"]]
        if statistics is None:
            assert served_statistics == [None] * len(SENSOR_NAMES)
        else:
            assert served_statistics == statistics.tolist()


def test_the_same_baseline(server, served, in_memory):
    baseline = get(server, f"/api/devices/{served['id']}/baseline")
    (expected,) = in_memory.baselines
    assert baseline["state"] == "active" and baseline["reason"] == "warm-up"
    assert {key: baseline[key] for key in ("version", "step_from", "t_from", "step_to", "t_to", "n_snapshots")} == {
        key: expected[key] for key in ("version", "step_from", "t_from", "step_to", "t_to", "n_snapshots")}
    assert (baseline["version"], baseline["step_from"], baseline["step_to"]) == (1, WARMUP + EVERY, WARMUP + SPAN)
    assert baseline["scales"] == expected["scales"].tolist()


def alerts_from_transitions(device) -> list[tuple]:
    """Each alert the AlertBook made: (kind, sensors, started_t, fired, state, resolved_t, last_seen_t or None)."""
    alerts, open_by_key = [], {}
    for transition in device.transitions:
        key = (transition.kind, transition.sensors)
        if transition.old_state is None:
            open_by_key[key] = len(alerts)
            alerts.append([transition.kind, list(transition.sensors), transition.device_t,
                           transition.new_state == "firing", transition.new_state, None, None])
            continue
        alert = alerts[open_by_key[key]]
        alert[4] = transition.new_state
        if transition.new_state == "firing":
            alert[3] = True
        else:
            alert[5] = transition.device_t
            del open_by_key[key]
    for (kind, key), held in device.book.open.items():
        alerts[open_by_key[(kind, held.sensors)]][6] = held.alert.last_seen_t
    return [tuple(alert) for alert in alerts]


def test_the_same_alert_transitions(server, served, in_memory):
    expected = alerts_from_transitions(in_memory)
    fault_t, repair_t = FAULT * 0.265, REPAIR * 0.265
    # Not vacuous: the broken elbow fired alerts naming elbow sensors; alerts resolved after the
    # repair, and some pending ones resolved without firing.
    assert any(alert[3] and fault_t <= alert[2] < repair_t and set(alert[1]) & ELBOW for alert in expected)
    assert any(alert[4] == "resolved" and alert[5] > repair_t for alert in expected)
    assert any(alert[4] == "resolved" and not alert[3] for alert in expected)
    page = get(server, "/api/alerts", device_id=served["id"], limit=500, sort="id", order="asc")
    assert page["total"] == len(page["items"]) == len(expected)
    served_alerts = [(item["kind"], item["sensors"], item["started_t"], item["fired_at"] is not None, item["state"],
                      item["resolved_t"], None if item["state"] == "resolved" else item["last_seen_t"])
                     for item in page["items"]]
    assert served_alerts == expected
