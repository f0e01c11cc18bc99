"""Alerts you can trust on a real robot, end to end (issue 12's acceptance): the UR3 arm through a real server.

The UR3 CobotOps recording (a real arm's controller telemetry, 19 sensors at 1 Hz; M. Tyrovolas,
K. Aliev, D. Antonelli, C. Stylios, UCI Machine Learning Repository 2024, doi:10.24432/C5J891,
CC BY 4.0) is read in place from ``../shared/data/ur3-cobotops/`` (bench/shared_data.py; never
copied into the repository) with the dialect of the README's "Bring your own robot". It has two
sessions: 0.80 h of healthy data, a 5 h 14 min gap, then 1.27 h more, with missing values in both.

On a real server (``hordewatch serve`` in a subprocess; SQLite and Postgres, Postgres never
skipped), three devices are registered with the sensors' ranges from the first session
(``hordewatch calibrate --ranges-from-data``'s logic, :func:`app.cli.ranges_from_data`), widened
by each sensor's span on both sides: the second session's temperatures lie up to 0.42 spans above
the first session's maxima (the joints warmed up), Speed_J1 0.52 above (asserted below), and an
out-of-range reading is a fault the reading checks report. The server's warm-up and baseline span
are shortened so that the baseline (step sizes, TD-error residuals, reading checks) is fitted
within the first, healthy session, and the residuals are enabled (``HORDEWATCH_RESIDUAL_ENABLED``,
the default). Each device streams the first session, then the second over the real WebSocket,
as fast as the server takes it:

(a) ``stuck``: from ``ONSET_ROW`` readings into the second session, ``STUCK_SENSOR`` is stuck at its
    last value (``engine.faults.StuckAtLast``, exactly constant): a firing alert names it, of kind
    ``stuck`` (or ``flat``), with evidence text naming it.
(b) ``noisy``: from the same reading, ``NOISY_SENSOR`` gets added noise of ``NOISE_SIGMAS`` healthy
    sigma (``engine.faults.AddedNoise``, the first session's noise level): a firing alert names it, of
    kind ``noisy``, with evidence.
(c) ``healthy``: the recording whole, its missing values and its 5-hour gap included: no alert fires,
    and none even opens (pending). Before ``HORDEWATCH_RESIDUAL_FLAT_SPREAD_RATIO`` (0.5) the residuals
    opened pending ``flat`` alerts on healthy Current_J0 and Current_J1 (spread 0.64-0.65x its healthy
    level, 8.1-8.5 healthy standard deviations below) 40-61 min into the second session.

Nothing fires before the onset and no fired alert names another sensor than the faulty one.

Faults are judged within ``MAX_DELAY_S`` of device time after the onset; each faulty stream is cut
``FAULT_ROWS`` readings after it (enough for that, and the test stays short).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from app.cli import ranges_from_data
from bench.shared_data import UR3_COBOTOPS
from engine.datasets import CsvDialect, SensorStream, find_gaps, read_csv
from engine.faults import AddedNoise, SensorProfile, StuckAtLast
from tests.conftest import ServerProcess, frames_from_stream, stream_frames

UR3_DIALECT = CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso",
                         ignore=("Num", "cycle", "Robot_ProtectiveStop", "grip_lost"))

#: The first session has 2,869 readings: warm-up + span (the automatic baseline) end well within it.
WARMUP_STEPS, SPAN_STEPS, SNAPSHOT_EVERY = 700, 1300, 50
#: Readings into the second session at which the faults start (10 min of device time: the robot moving).
ONSET_ROW = 600
#: Readings streamed after the onset (about 15 min of device time).
FAULT_ROWS = 900
#: An alert must open within this much device time of the onset (README: 10 minutes).
MAX_DELAY_S = 600.0
STUCK_SENSOR = "Current_J2"
NOISY_SENSOR = "Current_J1"
#: The added noise's sigma in units of the first session's noise level (engine.faults.SensorProfile.noise:
#: at 1 Hz it includes the arm's own step-to-step motion, an upper bound of the sensor noise). At 6 the
#: residuals' noisy alert on Current_J1 opens only 699 s after the onset, at 4 it never fires (the engine
#: at 8a94995); at 8 it opens 144 s after it. (8 sigma on Speed_J2 or Tool_current raises nothing at all.)
NOISE_SIGMAS = 8.0
PENDING_S, RESOLVE_S = 60.0, 120.0

UR3_ENV = {
    "HORDEWATCH_ENGINE_PROTOTYPES": "4000",  # the service's default engine (what the benchmark measures)
    "HORDEWATCH_HISTOGRAM_EVERY_STEPS": str(SNAPSHOT_EVERY),
    "HORDEWATCH_CHECKPOINT_EVERY_STEPS": "2000",
    "HORDEWATCH_LEARN_CHUNK_READINGS": "256",
    "HORDEWATCH_LEARN_INTERVAL_SECONDS": "0.05",
    "HORDEWATCH_BASELINE_WARMUP_STEPS": str(WARMUP_STEPS),
    "HORDEWATCH_BASELINE_SPAN_STEPS": str(SPAN_STEPS),
    "HORDEWATCH_ALERT_PENDING_SECONDS": str(PENDING_S),
    "HORDEWATCH_ALERT_RESOLVE_SECONDS": str(RESOLVE_S),
    "HORDEWATCH_NO_DATA_SECONDS": "3600",  # the streams end: not what this tests
    "HORDEWATCH_RESIDUAL_ENABLED": "true",  # the default (app/config.py), said here: the noisy case needs them
}


@pytest.fixture(scope="module")
def server_env():
    return UR3_ENV


class Recording:
    """The UR3 recording, split at its 5-hour gap, with the ranges and healthy profile of its first session."""

    def __init__(self, stream: SensorStream):
        self.stream = stream
        self.names = list(stream.sensor_names)
        gap = max(find_gaps(stream.times, 60.0), key=lambda gap: gap.seconds)
        assert gap.seconds > 5 * 3600, gap
        self.split = gap.index  # the first reading of the second session
        first = stream.select(np.arange(self.split))
        sensors, _ = ranges_from_data([first], self.names)
        for sensor in sensors:
            span = sensor["high"] - sensor["low"]
            sensor["low"], sensor["high"] = sensor["low"] - span, sensor["high"] + span
        self.sensors = sensors
        self.profile = SensorProfile.estimate(first, max_gap_s=60.0)
        self.onset = self.split + ONSET_ROW

    @property
    def values(self) -> np.ndarray:
        return self.stream.values

    @property
    def times(self) -> np.ndarray:
        return self.stream.times


@pytest.fixture(scope="module")
def ur3() -> Recording:
    assert UR3_COBOTOPS.is_file(), f"the UR3 recording is missing: {UR3_COBOTOPS} (see bench/shared_data.py)"
    recording = Recording(read_csv(UR3_COBOTOPS, UR3_DIALECT))
    assert recording.split == 2869 and len(recording.values) == 7409
    assert WARMUP_STEPS + SPAN_STEPS + 2 * SNAPSHOT_EVERY < recording.split  # the baseline, in the first session
    # The widened ranges hold the second session (nothing clipped, nothing out of range while healthy).
    low = np.array([sensor["low"] for sensor in recording.sensors])
    high = np.array([sensor["high"] for sensor in recording.sensors])
    with np.errstate(invalid="ignore"):
        assert not np.any((recording.values < low) | (recording.values > high))
    assert np.isnan(recording.values).any()  # the missing values go through
    return recording


def scenarios(ur3: Recording) -> dict[str, np.ndarray]:
    stop = ur3.onset + FAULT_ROWS
    stuck = StuckAtLast([STUCK_SENSOR], 0.0, ur3.profile, start=ur3.onset).apply(ur3.values)
    noisy = AddedNoise([NOISY_SENSOR], NOISE_SIGMAS, ur3.profile, start=ur3.onset, seed=7).apply(ur3.values)
    return {"stuck": stuck[:stop], "noisy": noisy[:stop], "healthy": ur3.values}


@pytest.fixture(scope="module")
def streamed(server: ServerProcess, ur3: Recording):
    """The three devices stream at once; returns {scenario: device}."""
    devices, errors, threads = {}, [], []
    started = time.monotonic()

    def stream(name, device, token, values):
        try:
            stream_frames(server, device["id"], token, frames_from_stream(values, ur3.times[:len(values)]),
                          batch=200)
        except Exception as error:  # surfaced below, in the test's thread
            errors.append((name, error))

    for name, values in scenarios(ur3).items():
        device, token = server.create_device(name=f"ur3-{name}-{time.monotonic_ns()}", sensors=ur3.sensors)
        devices[name] = device
        threads.append(threading.Thread(target=stream, args=(name, device, token, values)))
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors, errors
    for name, values in scenarios(ur3).items():
        server.wait_learned(devices[name]["id"], len(values) - 1, timeout=600)
    print(f"streamed and learned the three UR3 devices in {time.monotonic() - started:.1f} s")
    return devices


def alerts(server: ServerProcess, device_id: int) -> list[dict]:
    with server.http() as http:
        response = http.get("/api/alerts", params={"device_id": device_id, "limit": 1000, "order": "asc"})
    assert response.status_code == 200, response.text
    return response.json()["items"]


def shown(items: list[dict]) -> list[tuple]:
    """What an assertion message shows of each alert."""
    return [(a["id"], a["kind"], a["sensors"], a["state"], round(a["statistic"], 3), round(a["threshold"], 3),
             a["started_t"], a["evidence"]) for a in items]


def fired(items: list[dict]) -> list[dict]:
    return [a for a in items if a["fired_at"] is not None]


def test_the_baseline_is_fitted_in_the_first_session(server, streamed, ur3):
    for device in streamed.values():
        with server.http() as http:
            baseline = http.get(f"/api/devices/{device['id']}/baseline").json()
            status = http.get(f"/api/devices/{device['id']}/baseline-status").json()
        assert baseline["state"] == "active" and baseline["version"] == 1, baseline
        assert baseline["step_to"] < ur3.split, baseline
        assert status["state"] == "active", status
        assert {name: entry["calibrated"] for name, entry in status["detectors"].items()} == {
            "step_size": True, "residuals": True, "checks": True}, status
    # Every detector calibrated from that sample (the dashboard's device status carries each one's).
    with server.http() as http:
        fleet = {entry["id"]: entry for entry in http.get("/api/dashboard/fleet").json()}
    for device in streamed.values():
        detectors = fleet[device["id"]]["baseline"]["detectors"]
        assert {name: entry["calibrated"] for name, entry in detectors.items()} == {
            "step_size": True, "residuals": True, "checks": True}, detectors


def test_a_stuck_sensor_gives_a_firing_stuck_alert_naming_it(server, streamed, ur3):
    items = alerts(server, streamed["stuck"]["id"])
    onset_t = float(ur3.times[ur3.onset])
    assert all(a["started_t"] >= onset_t for a in fired(items)), shown(items)  # the healthy stretch before: none fired
    assert all(a["sensors"] == [STUCK_SENSOR] for a in fired(items)), shown(fired(items))  # no bystander fired
    named = [a for a in fired(items) if STUCK_SENSOR in a["sensors"] and a["kind"] in ("stuck", "flat")]
    assert named, f"no fired stuck/flat alert on {STUCK_SENSOR}; alerts: {shown(items)}"
    first = min(named, key=lambda a: a["started_t"])
    assert first["started_t"] - onset_t <= MAX_DELAY_S, shown([first])
    assert first["state"] == "firing", shown([first])  # still stuck at the end of the stream
    assert first["evidence"] and STUCK_SENSOR in first["evidence"], shown([first])


def test_a_noisy_sensor_gives_a_firing_noisy_alert_naming_it(server, streamed, ur3):
    items = alerts(server, streamed["noisy"]["id"])
    onset_t = float(ur3.times[ur3.onset])
    assert all(a["started_t"] >= onset_t for a in fired(items)), shown(items)
    assert all(a["sensors"] == [NOISY_SENSOR] for a in fired(items)), shown(fired(items))
    named = [a for a in fired(items) if NOISY_SENSOR in a["sensors"] and a["kind"] == "noisy"]
    assert named, f"no fired noisy alert on {NOISY_SENSOR}; alerts: {shown(items)}"
    first = min(named, key=lambda a: a["started_t"])
    assert first["started_t"] - onset_t <= MAX_DELAY_S, shown([first])
    assert first["evidence"] and NOISY_SENSOR in first["evidence"], shown([first])


def test_the_healthy_recording_with_its_missing_values_and_its_gap_fires_no_alert(server, streamed, ur3):
    device = streamed["healthy"]
    items = alerts(server, device["id"])
    assert fired(items) == [], shown(fired(items))
    model = server.model(device["id"])
    assert model["learned_seq"] == len(ur3.values) - 1
    assert model["gaps"] >= 1, model  # the 5-hour gap: a new episode, not 5 hours of a stuck robot
    assert sum(model["missing_by_sensor"].values()) > 0, model  # counted, never a silent zero


def test_the_healthy_recording_opens_no_alert_at_all(server, streamed, ur3):
    """Not even a pending one that clears: each would be an open alert on the dashboard meanwhile."""
    items = alerts(server, streamed["healthy"]["id"])
    assert items == [], shown(items)
