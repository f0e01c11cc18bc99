"""The device registry over REST, on a running server."""

from __future__ import annotations

import asyncio
import hashlib
import json
from dataclasses import asdict

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine, text
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from app.ingest.client import Frame
from app.main import create_app, route_paths
from conftest import reference_run, run, stream_frames
from engine.mpl import MPL_SENSORS

CUSTOM_SENSORS = [
    {"name": "hip_angle", "unit": "rad", "low": -1.0, "high": 1.0, "group": "hip"},
    {"name": "hip_load", "unit": "N·m", "low": 0.0, "high": 40.0, "group": "hip"},
    {"name": "battery", "unit": "V", "low": 20.0, "high": 26.0, "group": ""},
]


def test_create_returns_the_token_once_and_stores_only_its_hash(server):
    device, token = server.create_device(name="arm-1", sensor_spec="mpl-v3")
    assert device["sensors"] == [asdict(spec) for spec in MPL_SENSORS]
    assert device["engine_profile"]["prototypes"] == 500  # from the server's settings
    with server.http() as http:
        fetched = http.get(f"/api/devices/{device['id']}").json()
        listed = http.get("/api/devices").json()
    assert "ingest_token" not in fetched and all("ingest_token" not in d for d in listed)
    assert device["id"] in [d["id"] for d in listed]
    engine = create_engine(server.database_url)
    with engine.connect() as connection:
        row = connection.execute(text("SELECT * FROM devices WHERE id = :id"), {"id": device["id"]}).mappings().one()
    engine.dispose()
    assert row["ingest_token_sha256"] == hashlib.sha256(token.encode()).hexdigest()
    assert token not in json.dumps({key: str(value) for key, value in row.items()})


def test_custom_spec_and_engine_overrides(server):
    device, _ = server.create_device(sensors=CUSTOM_SENSORS, engine={"prototypes": 64, "gamma": 0.5})
    assert device["sensor_spec_name"] == "custom"
    assert [sensor["name"] for sensor in device["sensors"]] == [s["name"] for s in CUSTOM_SENSORS]
    assert device["engine_profile"]["prototypes"] == 64 and device["engine_profile"]["gamma"] == 0.5
    assert device["status"]["connections"] == 0


@pytest.mark.parametrize("body, status, fragment", [
    ({"sensor_spec": "mpl-v3"}, 422, "name"),
    ({"name": "x", "sensor_spec": "nope"}, 422, "unknown sensor spec"),
    ({"name": "x", "sensor_spec": "mpl-v3", "sensors": CUSTOM_SENSORS}, 422, "not both"),
    ({"name": "x", "sensors": CUSTOM_SENSORS + CUSTOM_SENSORS[:1]}, 422, "duplicate sensor names"),
    ({"name": "x", "sensors": [{**CUSTOM_SENSORS[0], "high": -1.0}]}, 422, "must be above low"),
    ({"name": "x", "sensors": []}, 422, "sensors"),
    ({"name": "x", "colour": "red"}, 422, "colour"),
    ({"name": "x", "engine": {"prototypes": 0}}, 422, "prototypes"),
    ({"name": "x", "engine": {"learner": "sgd"}}, 422, "learner"),
])
def test_invalid_create_is_refused_with_a_named_problem(server, body, status, fragment):
    with server.http() as http:
        before = http.get("/api/devices").json()
        response = http.post("/api/devices", json=body)
        after = http.get("/api/devices").json()
    assert response.status_code == status
    assert fragment in json.dumps(response.json()["detail"])
    assert after == before


# What a new user tried (issue 11): each answered 201 and left a dead learner, or a 500.
ENGINE_REFUSALS = [
    ('{"seed": -1}', "seed"),
    ('{"theta": Infinity}', "theta"),                 # JSON's non-standard literals: FastAPI parses them
    ('{"theta": NaN}', "theta"),
    ('{"seed": -Infinity}', "seed"),
    ('{"theta": 1}', "theta"),                        # kills float32 TIDBD within 300 readings
    ('{"alpha": 1e308}', "alpha"),
    ('{"alpha": 0.1}', "alpha"),                      # above 1 / n_active: 500 prototypes x 0.032 = 16 active
    ('{"learner": "td", "lam": 0.5, "alpha": 0.05}', "alpha"),  # TD: above (1 - gamma * lam) / n_active
    ('{"prototypes": 300000}', "prototypes"),
    ('{"prototypes": 200000, "dtype": "float64"}', "prototypes"),  # 4096 sensors: 26 GB of learner state
]


@pytest.mark.parametrize("engine, field", ENGINE_REFUSALS, ids=[engine for engine, _ in ENGINE_REFUSALS])
def test_an_engine_profile_out_of_bounds_is_a_422_naming_the_field_and_creates_nothing(server, engine, field):
    many = '"prototypes": 200000' in engine
    sensors = [{"name": f"s{i}", "low": 0.0, "high": 1.0} for i in range(4096)] if many else CUSTOM_SENSORS
    body = f'{{"name": "bad-engine", "sensors": {json.dumps(sensors)}, "engine": {engine}}}'
    with server.http() as http:
        before = http.get("/api/devices").json()
        response = http.post("/api/devices", content=body, headers={"Content-Type": "application/json"})
        after = http.get("/api/devices").json()
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert [error["loc"] for error in detail] == [["body", "engine", field]], detail
    assert f"engine.{field}" in detail[0]["msg"] or field in json.dumps(detail)
    assert after == before


def test_a_non_finite_sensor_range_is_a_422_not_a_500(server):
    body = '{"name": "bad-range", "sensors": [{"name": "a", "low": -Infinity, "high": NaN}]}'
    with server.http() as http:
        response = http.post("/api/devices", content=body, headers={"Content-Type": "application/json"})
    assert response.status_code == 422, response.text
    assert {tuple(error["loc"][-2:]) for error in response.json()["detail"]} == {(0, "low"), (0, "high")}


def test_a_good_engine_override_learns(server):
    engine = {"prototypes": 200, "active_ratio": 0.05, "learner": "td", "gamma": 0.95, "lam": 0.9,
              "dtype": "float32", "seed": 2**63 - 1, "tau": 1.0}
    device, token = server.create_device(sensors=CUSTOM_SENSORS, engine=engine)
    assert {key: device["engine_profile"][key] for key in engine} == engine
    rng = np.random.default_rng(3)
    low, high = np.array([s["low"] for s in CUSTOM_SENSORS]), np.array([s["high"] for s in CUSTOM_SENSORS])
    values = low + (high - low) * rng.random((300, len(CUSTOM_SENSORS)))
    frames = [Frame(seq, 0.265 * seq, row.tolist()) for seq, row in enumerate(values)]
    stream_frames(server, device["id"], token, frames, batch=50)
    model = server.wait_learned(device["id"], frames[-1].seq)
    assert model["steps"] == len(frames) - 1
    with server.http() as http:
        status = http.get(f"/api/devices/{device['id']}").json()["status"]
    assert status["learner_state"] == "learning" and status["learner_error"] is None, status
    # The server learned what the engine learns from the same readings.
    assert model["state_sha256"] == reference_run(device, frames).digest()


def test_duplicate_name_conflicts(server):
    server.create_device(name="twin")
    with server.http() as http:
        response = http.post("/api/devices", json={"name": "twin"})
    assert response.status_code == 409 and "twin" in response.json()["detail"]


@pytest.mark.parametrize("headers", [{}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic abc"}])
def test_admin_routes_refuse_missing_or_wrong_tokens(server, headers):
    device, token = server.create_device()
    with httpx.Client(base_url=server.base_url, headers=headers) as http:
        for method, path in [("GET", "/api/devices"), ("POST", "/api/devices"), ("GET", f"/api/devices/{device['id']}"),
                             ("DELETE", f"/api/devices/{device['id']}")]:
            response = http.request(method, path, json={"name": "intruder"} if method == "POST" else None)
            assert response.status_code == 401, (method, path)
            assert "token" in response.json()["detail"] or "credentials" in response.json()["detail"]
    # A device's own ingest token is no admin token.
    with httpx.Client(base_url=server.base_url, headers={"Authorization": f"Bearer {token}"}) as http:
        assert http.get("/api/devices").status_code == 401
    with server.http() as http:
        assert http.get(f"/api/devices/{device['id']}").status_code == 200


def test_get_and_delete_unknown_device_is_404(server):
    with server.http() as http:
        assert "no device" in http.get("/api/devices/424242").json()["detail"]
        assert http.delete("/api/devices/424242").status_code == 404


def test_delete_removes_the_device_and_closes_its_socket(server, mpl_session):
    device, token = server.create_device()

    async def scenario():
        async with connect(server.ws_url(device["id"]), additional_headers={"Authorization": f"Bearer {token}"}) as ws:
            await ws.recv()
            await ws.send(json.dumps(mpl_session.frames(0, 1)[0].as_json()))
            await ws.recv()
            with server.http() as http:
                response = await asyncio.to_thread(http.delete, f"/api/devices/{device['id']}")
            assert response.status_code == 204
            with pytest.raises(ConnectionClosed) as closed:
                await ws.recv()
            return closed.value.rcvd

    close = run(scenario())
    assert close.code == 1008 and "deleted" in close.reason
    with server.http() as http:
        assert http.get(f"/api/devices/{device['id']}").status_code == 404
    engine = create_engine(server.database_url)
    with engine.connect() as connection:
        remaining = connection.execute(text("SELECT count(*) FROM readings WHERE device_id = :id"),
                                       {"id": device["id"]}).scalar()
    engine.dispose()
    assert remaining == 0


def test_builtin_spec_and_health_and_docs(server):
    with server.http() as http:
        spec = http.get("/api/sensor-specs/mpl-v3").json()
        assert [s["name"] for s in spec] == [s.name for s in MPL_SENSORS]
        assert http.get("/api/sensor-specs/nope").status_code == 404
        assert http.get("/health").json() == {"status": "ok"}
        assert http.get("/docs").status_code == 200
        paths = http.get("/openapi.json").json()["paths"]
    documentation = {"/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc", "/docs-assets"}
    # The dashboard's pages and assets hold no data (they call the API like any client): the
    # only routes not in the API's description.
    pages = {"/", "/dashboard", "/dashboard/", "/dashboard/sign-in", "/dashboard/devices/{device_id}",
             "/dashboard/alerts", "/static/vendor/plotly.min.js", "/static"}
    routes = route_paths(create_app().routes) - documentation
    assert "/ws/devices/{device_id}/ingest" in routes
    assert routes - pages == set(paths)
    assert not pages & set(paths)
