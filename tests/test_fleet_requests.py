"""Requests that need a device's live learner (a checkpoint now, a baseline capture, a baseline
reset) with HORDEWATCH_LEARNERS=external: the server writes a ``learner_requests`` row, the
worker holding the device's lease runs it on its learner and writes the answer. Real server and
worker processes, SQLite and Postgres:

- each request answers what a server with its own learners answers for the same device state
  (an in-process server on a database of its own, fed the same readings): the same status, the
  same body (ids and times aside), the same 409 for the same cause; the checkpoint is the row
  it names, its digest the one GET .../model gives;
- an unknown device is a 404; a device deleted while its request waits is a 404;
- with no worker running, a request is withdrawn after the bound (503, naming the device and
  that no worker holds its lease), its row expired, and a worker started afterwards never runs it;
- the row transitions themselves (take only the pending, unexpired requests of the devices a
  worker holds, once; expire only a pending one), on the database directly.

The measured times are printed (``pytest -s``)."""

from __future__ import annotations

import concurrent.futures
import contextlib
import time
from datetime import timedelta

import httpx
import pydantic
import pytest
from sqlalchemy import create_engine, delete, select, update
from sqlalchemy.orm import sessionmaker

from app.config import Settings
from app.fleet import service as fleet
from app.fleet.models import LearnerRequest, Lease
from app.learning.models import Checkpoint
from app.monitoring.models import Baseline
from conftest import ServerProcess, fresh_postgres_database, stream_frames
from test_fleet_workers import FLEET, START_S, WorkerProcess, wait_until

# A baseline on request needs detection_window + 2 snapshots in the last span: with a snapshot
# every 50 steps (SMALL_ENGINE), 600 readings give 12 of the 7 needed, 100 readings 2. No
# automatic baseline during the test (the warm-up is far off): only the requests change it.
DETECTION = {"HORDEWATCH_BASELINE_WARMUP_STEPS": "100000", "HORDEWATCH_BASELINE_SPAN_STEPS": "600",
             "HORDEWATCH_DETECTION_WINDOW_SNAPSHOTS": "5"}
# The take bound shortened from its 30 s default, so that the withdrawal test waits less: a
# worker here takes a request within a poll (FLEET) of its learner's restore.
TAKE_SECONDS = 8
EXTERNAL = {"HORDEWATCH_LEARNERS": "external", "HORDEWATCH_REQUEST_TAKE_SECONDS": str(TAKE_SECONDS), **FLEET,
            **DETECTION}
N_FRAMES = 600
REQUESTS = (("POST", "checkpoints", "checkpoint"), ("POST", "baseline", "capture_baseline"),
            ("DELETE", "baseline", "reset_baseline"))
MEASURED: dict[str, list[float]] = {}


@pytest.fixture(scope="module")
def server_env():
    return dict(EXTERNAL)


@pytest.fixture(scope="module")
def in_process(database_url, tmp_path_factory):
    """A server with its own learners, on a database of its own (same backend as ``server``)."""
    data_dir = tmp_path_factory.mktemp("in-process")
    with contextlib.ExitStack() as stack:
        url = (f"sqlite:///{data_dir / 'in-process.db'}" if database_url.startswith("sqlite")
               else stack.enter_context(fresh_postgres_database("fleet_requests_in_process")))
        process = ServerProcess(url, data_dir, dict(DETECTION))
        stack.callback(process.stop)
        process.start()
        yield process


@pytest.fixture(scope="module")
def worker(server, tmp_path_factory):
    """One worker on the external server's database, started by the first test that needs it."""
    process = WorkerProcess(server.database_url, tmp_path_factory.mktemp("worker"), "requests")
    process.env.update(DETECTION)
    process.start()
    yield process
    process.stop()


@pytest.fixture(scope="module")
def database(server):
    engine = create_engine(server.database_url)
    yield sessionmaker(engine)
    engine.dispose()


def request_rows(database, device_id: int) -> list[tuple]:
    with database() as session:
        return [tuple(row) for row in session.execute(
            select(LearnerRequest.action, LearnerRequest.state, LearnerRequest.worker_id, LearnerRequest.error,
                   LearnerRequest.finished_at.is_not(None))
            .where(LearnerRequest.device_id == device_id).order_by(LearnerRequest.id))]


def ask(server: ServerProcess, method: str, path: str, device_id: int, measure: str | None = None) -> httpx.Response:
    started = time.monotonic()
    with server.http() as http:
        response = http.request(method, f"/api/devices/{device_id}/{path}", timeout=200)
    if measure is not None:
        MEASURED.setdefault(measure, []).append(round(time.monotonic() - started, 3))
    return response


def held_by_worker(server: ServerProcess, device_id: int) -> bool:
    return server.model(device_id)["learner_state"] == "learning"


# ------------------------------------------------------------------ no worker running
def test_a_device_deleted_while_its_request_waits_is_a_404(server, database):
    device, _token = server.create_device()
    device_id = device["id"]
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        waiting = pool.submit(ask, server, "POST", "checkpoints", device_id)
        wait_until(lambda: request_rows(database, device_id), 10, "the request row")
        asked = time.monotonic()
        with server.http() as http:
            assert http.delete(f"/api/devices/{device_id}").status_code == 204
        answer = waiting.result(timeout=TAKE_SECONDS)
    assert time.monotonic() - asked < 5, "answered at the deletion, not at the bound"
    assert answer.status_code == 404, answer.text
    assert answer.json() == {"detail": f"no device with id {device_id}"}
    assert request_rows(database, device_id) == []  # gone with the device


def test_with_no_worker_a_request_is_withdrawn_after_the_bound_and_never_runs(server, database, mpl_session,
                                                                               request):
    device, token = server.create_device()
    device_id = device["id"]
    stream_frames(server, device_id, token, mpl_session.frames(0, N_FRAMES))
    started = time.monotonic()
    with concurrent.futures.ThreadPoolExecutor(len(REQUESTS)) as pool:
        answers = list(pool.map(lambda spec: ask(server, spec[0], spec[1], device_id), REQUESTS))
    waited = time.monotonic() - started
    assert TAKE_SECONDS <= waited < TAKE_SECONDS + 5, waited
    for answer in answers:
        assert answer.status_code == 503, answer.text
        detail = answer.json()["detail"]
        assert detail.startswith(f"device {device_id}: no worker took a ") and f"within {TAKE_SECONDS} s" in detail, detail
        assert "will not run" in detail and "no worker holds the device's lease (0 live workers)" in detail, detail
    assert sorted(request_rows(database, device_id)) == sorted(
        (action, "expired", None, None, True) for _method, _path, action in REQUESTS)

    # A worker started now learns the device and runs none of them.
    worker = request.getfixturevalue("worker")
    wait_until(lambda: server.model(device_id)["learned_seq"] == N_FRAMES - 1, START_S, "the worker to learn")
    time.sleep(2 * float(FLEET["HORDEWATCH_WORKER_POLL_SECONDS"]) + 0.5)  # a few more polls
    assert sorted(request_rows(database, device_id)) == sorted(
        (action, "expired", None, None, True) for _method, _path, action in REQUESTS)
    with database() as session:
        assert session.scalars(select(Baseline.reason).where(Baseline.device_id == device_id)).all() == []
    assert "runs request" not in worker.log()
    with server.http() as http:  # nothing reset, captured or checkpointed on request: the status as stored
        status = http.get(f"/api/devices/{device_id}/baseline-status").json()
    assert (status["state"], status["version"], status["detectors"]) == ("warming up", None, None), status


# ------------------------------------------------------------------ against an in-process server
def _without(body: dict, *keys: str) -> dict:
    return {key: value for key, value in body.items() if key not in keys}


def test_each_request_answers_what_an_in_process_server_answers(server, in_process, worker, database, mpl_session):
    frames = mpl_session.frames(0, N_FRAMES)
    ids = {}
    for name, target in (("external", server), ("in-process", in_process)):
        device, token = target.create_device(name="arm")
        ids[name] = device["id"]
        stream_frames(target, device["id"], token, frames)
        target.wait_learned(device["id"], N_FRAMES - 1, timeout=START_S)
    external_id, in_process_id = ids["external"], ids["in-process"]
    wait_until(lambda: held_by_worker(server, external_id), 30, "the worker's lease")

    # A checkpoint now: the model after the last reading, the same on both; the row it names.
    made = ask(server, "POST", "checkpoints", external_id, f"checkpoint ({server.database_url.split(':')[0]})")
    reference = ask(in_process, "POST", "checkpoints", in_process_id, "checkpoint (in-process)")
    assert (made.status_code, reference.status_code) == (201, 201), (made.text, reference.text)
    checkpoint = made.json()
    assert set(checkpoint) == set(reference.json())
    assert checkpoint["seq"] == N_FRAMES - 1
    assert (checkpoint["seq"], checkpoint["steps"], checkpoint["state_sha256"]) == \
        (reference.json()["seq"], reference.json()["steps"], reference.json()["state_sha256"])
    with database() as session:
        row = session.get(Checkpoint, checkpoint["id"])
        assert (row.device_id, row.seq, row.steps, row.state_sha256, row.kind, row.base_id) == \
            (external_id, checkpoint["seq"], checkpoint["steps"], checkpoint["state_sha256"], checkpoint["kind"],
             checkpoint["base_id"])
    model = server.model(external_id)
    assert model["state_sha256"] == checkpoint["state_sha256"] == in_process.model(in_process_id)["state_sha256"]
    assert model["checkpoint"]["id"] == checkpoint["id"]

    # A baseline captured now: the same baseline (version, span, histograms, scales) on both.
    captured = ask(server, "POST", "baseline", external_id, f"capture ({server.database_url.split(':')[0]})")
    reference = ask(in_process, "POST", "baseline", in_process_id, "capture (in-process)")
    assert (captured.status_code, reference.status_code) == (201, 201), (captured.text, reference.text)
    assert _without(captured.json(), "device_id", "created_at") == _without(reference.json(), "device_id",
                                                                            "created_at")
    assert captured.json()["reason"] == "request" and captured.json()["version"] == 1
    with database() as session:
        assert session.execute(select(Baseline.version, Baseline.reason, Baseline.retired_at.is_(None))
                               .where(Baseline.device_id == external_id)).all() == [(1, "request", True)]

    # A reset: the live learner's status after it (the detectors' calibration included), the same on both.
    reset = ask(server, "DELETE", "baseline", external_id, f"reset ({server.database_url.split(':')[0]})")
    reference = ask(in_process, "DELETE", "baseline", in_process_id, "reset (in-process)")
    assert (reset.status_code, reference.status_code) == (200, 200), (reset.text, reference.text)
    assert _without(reset.json(), "device_id") == _without(reference.json(), "device_id")
    assert reset.json()["state"] == "warming up" and reset.json()["detectors"] is not None, reset.text
    with database() as session:
        assert session.scalar(select(Baseline.retired_at).where(Baseline.device_id == external_id)) is not None
    assert [row[1:3] for row in request_rows(database, external_id)] == [("done", model["worker_id"])] * 3

    # The same refusal for the same cause: too few snapshots for a baseline (100 readings: 2 of 7).
    refusals = {}
    for name, target in (("external", server), ("in-process", in_process)):
        device, token = target.create_device(name="young arm")
        stream_frames(target, device["id"], token, frames[:100])
        target.wait_learned(device["id"], 99, timeout=START_S)
        if name == "external":
            wait_until(lambda: held_by_worker(server, device["id"]), 30, "the worker's lease")
        refused = ask(target, "POST", "baseline", device["id"])
        assert refused.status_code == 409, refused.text
        refusals[name] = refused.json()["detail"].replace(f"device {device['id']} ", "device <id> ")
    assert refusals["external"] == refusals["in-process"], refusals
    assert refusals["external"].startswith("a baseline needs 7 step-size snapshots"), refusals


def test_an_unknown_device_is_a_404_as_in_process(server, in_process, worker):
    for method, path, _action in REQUESTS:
        answers = [ask(target, method, path, 999_999) for target in (server, in_process)]
        assert [answer.status_code for answer in answers] == [404, 404], [answer.text for answer in answers]
        assert answers[0].json() == answers[1].json() == {"detail": "no device with id 999999"}


def test_requests_are_answered_quickly_and_once_each(server, worker, database, mpl_session):
    """Sequential requests on one device: each answered in well under the bound (printed), each
    row taken by one worker and done."""
    device, token = server.create_device()
    device_id = device["id"]
    stream_frames(server, device_id, token, mpl_session.frames(0, 200))
    server.wait_learned(device_id, 199, timeout=START_S)
    wait_until(lambda: held_by_worker(server, device_id), 30, "the worker's lease")
    backend = server.database_url.split(":")[0]
    for _round in range(5):
        made = ask(server, "POST", "checkpoints", device_id, f"checkpoint ({backend})")
        assert made.status_code == 201, made.text
        reset = ask(server, "DELETE", "baseline", device_id, f"reset ({backend})")
        assert reset.status_code == 200, reset.text
    rows = request_rows(database, device_id)
    assert len(rows) == 10 and {row[1] for row in rows} == {"done"} and len({row[2] for row in rows}) == 1
    print(f"\nlearner requests, seconds per request: {MEASURED}")


# ------------------------------------------------------------------ the row transitions
def test_a_request_is_taken_once_by_its_devices_worker_and_only_while_pending_and_unexpired(server, database):
    device, _token = server.create_device()
    device_id = device["id"]
    with database() as session:
        now = fleet.database_now(session)
        # The device's lease, held by a worker of this test for an hour (the real worker cannot take it).
        fleet.ensure_leases(session)
        session.execute(update(Lease).where(Lease.device_id == device_id)
                        .values(owner="holder", epoch=Lease.epoch + 1, expires_at=now + timedelta(hours=1)))
        fresh = fleet.add_request(session, device_id, "checkpoint", now, 60)
        stale = fleet.add_request(session, device_id, "reset_baseline", now - timedelta(seconds=120), 60)
        withdrawn = fleet.add_request(session, device_id, "capture_baseline", now, 60)
        assert fleet.expire_request(session, withdrawn, now)
        assert not fleet.expire_request(session, withdrawn, now)  # expired once
        session.commit()
        assert fleet.take_requests(session, "other", [device_id], now) == []  # not the lease's holder
        assert fleet.take_requests(session, "holder", [device_id], now) == [(fresh, device_id, "checkpoint")]
        assert fleet.take_requests(session, "holder", [device_id], now) == []  # taken once
        assert not fleet.expire_request(session, fresh, now)  # running: no longer withdrawn
        assert not fleet.finish_request(session, fresh, "other", now, result={"x": 1})  # not its taker
        assert fleet.finish_request(session, fresh, "holder", now, error="checkpoint failed: no")
        assert not fleet.finish_request(session, fresh, "holder", now, result={"x": 1})  # finished once
        session.commit()
        states = dict(session.execute(select(LearnerRequest.id, LearnerRequest.state)
                                      .where(LearnerRequest.device_id == device_id)).all())
        assert states == {fresh: "failed", stale: "pending", withdrawn: "expired"}
        assert fleet.forget_requests(session, now - timedelta(seconds=60)) >= 1  # the stale one (and older tests')
        assert set(session.scalars(select(LearnerRequest.id).where(LearnerRequest.device_id == device_id))) == \
            {fresh, withdrawn}
        session.execute(delete(Lease).where(Lease.device_id == device_id))
        session.commit()
    with server.http() as http:
        assert http.delete(f"/api/devices/{device_id}").status_code == 204


# ------------------------------------------------------------------ the migration
def test_0008_adds_the_requests_table_with_its_checks_and_goes_back(database_url, tmp_path):
    """On a database of its own (the module's server uses the other): 0007 -> 0008 -> 0007."""
    from sqlalchemy import inspect, text
    from sqlalchemy.exc import IntegrityError

    from app.migrations import downgrade, upgrade

    with contextlib.ExitStack() as stack:
        url = (f"sqlite:///{tmp_path / 'migrations.db'}" if database_url.startswith("sqlite")
               else stack.enter_context(fresh_postgres_database("fleet_requests_migration")))
        upgrade(url, "0007")
        engine = create_engine(url)
        stack.callback(engine.dispose)
        assert "learner_requests" not in inspect(engine).get_table_names()
        upgrade(url, "0008")
        with engine.begin() as connection:
            connection.execute(text(
                "INSERT INTO devices (id, name, sensor_spec_name, sensors, engine_profile, ingest_token_sha256, "
                "created_at) VALUES (1, 'arm', 'custom', '[]', '{}', 'x', CURRENT_TIMESTAMP)"))
            connection.execute(text(
                "INSERT INTO learner_requests (device_id, action, state, created_at, expires_at) "
                "VALUES (1, 'checkpoint', 'pending', CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)"))
        for column, value in (("action", "retrain"), ("state", "lost")):
            values = {"action": "checkpoint", "state": "pending", column: value}
            with pytest.raises(IntegrityError), engine.begin() as connection:
                connection.execute(text(
                    "INSERT INTO learner_requests (device_id, action, state, created_at, expires_at) "
                    "VALUES (1, :action, :state, CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)"), values)
        with engine.connect() as connection:  # the requests go with their device
            if engine.dialect.name == "sqlite":
                connection.exec_driver_sql("PRAGMA foreign_keys=ON")  # outside a transaction, as the app's engine
            connection.execute(text("DELETE FROM devices WHERE id = 1"))
            connection.commit()
            assert connection.scalar(text("SELECT count(*) FROM learner_requests")) == 0
        assert {index["name"] for index in inspect(engine).get_indexes("learner_requests")} == \
            {"ix_learner_requests_state_device_id"}
        downgrade(url, "0007")
        assert "learner_requests" not in inspect(engine).get_table_names()


@pytest.mark.parametrize("value", ["0", "-1", "121", "nan", "inf"])
def test_a_take_bound_outside_0_to_120_s_is_refused_naming_the_setting(value, monkeypatch):
    """Above 120 s a pending request would outwait the answer's own bound (REQUEST_TIMEOUT_SECONDS)."""
    monkeypatch.setenv("HORDEWATCH_REQUEST_TAKE_SECONDS", value)
    with pytest.raises(pydantic.ValidationError, match="request_take_seconds"):
        Settings()
    monkeypatch.setenv("HORDEWATCH_REQUEST_TAKE_SECONDS", "120")
    assert Settings().request_take_seconds == 120
