"""Services raise domain errors (app/errors.py), not HTTP; the HTTP layer (app/main.py) maps them.

- Only the HTTP layer (routers, app/deps.py, app/main.py, app/ops/errors.py) imports FastAPI's HTTPException
  or RequestValidationError:
  read from the source with ``ast``.
- Every :class:`app.errors.ServiceError` subclass has its status, and its response is the one an
  ``HTTPException`` of that status and detail gave (status, headers, body), on a bare app.
- Through real requests on a running server (SQLite and Postgres): 404 (unknown device, alert,
  silence, token, sensor, baseline), 409 (a name taken), 503 (a request no worker took, with
  HORDEWATCH_LEARNERS=external and no worker running), each with today's ``{"detail": ...}``.
  A 504 needs a worker to sit on a request for 120 s: it is checked on the bare app only.
"""

from __future__ import annotations

import ast
import uuid
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI, HTTPException
from fastapi.exceptions import RequestValidationError

import app.errors
from app.errors import Invalid, NotFound, ServiceError
from app.main import SERVICE_ERROR_STATUS, service_error_response
from app.ops.errors import install_error_handlers
from conftest import run

REPO = Path(__file__).resolve().parent.parent
#: The HTTP layer: these may raise HTTPException (auth's 401/403, a WebSocket path's 426...).
HTTP_LAYER = {"app/deps.py", "app/main.py", "app/ops/errors.py"}
TAKE_SECONDS = 1
#: FastAPI's errors that only the HTTP layer raises (a service raises app.errors' Invalid for a 422).
HTTP_ERRORS = {"HTTPException", "RequestValidationError"}


def _is_http_layer(relative: str) -> bool:
    return relative in HTTP_LAYER or relative.endswith("/router.py")


def _uses_http_exception(path: Path) -> bool:
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and any(alias.name in HTTP_ERRORS for alias in node.names):
            return True
        if isinstance(node, ast.Attribute) and node.attr in HTTP_ERRORS:  # fastapi.HTTPException
            return True
    return False


def test_only_the_http_layer_imports_httpexception():
    using = {path.relative_to(REPO).as_posix() for path in (REPO / "app").rglob("*.py") if _uses_http_exception(path)}
    assert "app/deps.py" in using  # the walk sees what is there (auth's 401/403)
    assert sorted(module for module in using if not _is_http_layer(module)) == []


def test_every_service_error_has_a_status():
    kinds = {value for value in vars(app.errors).values()
             if isinstance(value, type) and issubclass(value, ServiceError) and value is not ServiceError}
    assert kinds == set(SERVICE_ERROR_STATUS)
    assert sorted(SERVICE_ERROR_STATUS.values()) == [404, 409, 422, 503, 504]


class _NoSuchWidget(NotFound):
    """A subclass takes its parent's status."""


class _Unmapped(ServiceError):
    """No status: a 500, as any unexpected error."""


KINDS = {kind.__name__: kind for kind in (*SERVICE_ERROR_STATUS, _NoSuchWidget, _Unmapped)}


INVALID = [{"type": "value_error", "loc": ("query", "sensor"), "msg": "no sensor 'elbow' on this device",
            "input": "elbow"}]


def _said(name: str) -> str:
    return f"what {name} says, 'quoted' and ünïcode"


@pytest.fixture(scope="module")
def bare():
    """GET on a bare app with the handler: each route raises a service error or the HTTPException it replaces."""
    served = FastAPI()
    served.add_exception_handler(ServiceError, service_error_response)

    install_error_handlers(served)  # the app's own 422 (what a RequestValidationError answers)

    @served.get("/service/{name}")
    def service(name: str):
        if KINDS[name] is Invalid:
            raise Invalid(INVALID)
        raise KINDS[name](_said(name))

    @served.get("/validation")
    def validation():
        raise RequestValidationError(INVALID)

    @served.get("/http/{name}")
    def http(name: str):
        raise HTTPException(SERVICE_ERROR_STATUS[KINDS[name]], detail=_said(name))

    async def get(path: str) -> httpx.Response:
        transport = httpx.ASGITransport(app=served, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://bare") as client:
            return await client.get(path)

    return lambda path: run(get(path))


def test_invalid_answers_fastapis_422_with_its_list_of_errors(bare):
    raised, before = bare("/service/Invalid"), bare("/validation")
    assert raised.status_code == before.status_code == 422
    assert raised.json() == {"detail": [{**INVALID[0], "loc": list(INVALID[0]["loc"])}]}
    assert raised.content == before.content


@pytest.mark.parametrize("kind", [kind for kind in SERVICE_ERROR_STATUS if kind is not Invalid],
                         ids=lambda kind: kind.__name__)
def test_a_service_error_answers_what_its_httpexception_did(bare, kind):
    raised, before = bare(f"/service/{kind.__name__}"), bare(f"/http/{kind.__name__}")
    assert raised.status_code == before.status_code == SERVICE_ERROR_STATUS[kind]
    assert raised.json() == {"detail": _said(kind.__name__)}
    assert raised.content == before.content
    assert dict(raised.headers) == dict(before.headers)


def test_a_subclass_takes_its_parents_status_and_an_unmapped_error_is_a_500(bare):
    widget = bare("/service/_NoSuchWidget")
    assert widget.status_code == 404 and widget.json() == {"detail": _said("_NoSuchWidget")}
    assert bare("/service/_Unmapped").status_code == 500


# ------------------------------------------------------------------ a running server
@pytest.fixture(scope="module")
def server_env():
    # External learners and no worker: a checkpoint request is withdrawn after TAKE_SECONDS (503).
    return {"HORDEWATCH_LEARNERS": "external", "HORDEWATCH_REQUEST_TAKE_SECONDS": str(TAKE_SECONDS)}


@pytest.fixture(scope="module")
def device(server):
    created, _token = server.create_device(sensor_spec="mpl-v3")
    return created


def _answers(server, method: str, path: str, code: int, detail: str, json: dict | None = None) -> None:
    with server.http() as http:
        response = http.request(method, path, json=json)
    assert response.status_code == code, response.text
    assert response.headers["content-type"] == "application/json"
    assert response.json() == {"detail": detail}


@pytest.mark.parametrize("method, path, detail", [
    ("GET", "/api/devices/424242", "no device with id 424242"),  # devices
    ("DELETE", "/api/devices/424242", "no device with id 424242"),
    ("GET", "/api/alerts?device_id=424242", "no device with id 424242"),  # alerts
    ("GET", "/api/alerts/424242", "no alert with id 424242"),
    ("GET", "/api/silences/424242", "no silence with id 424242"),  # silences
    ("DELETE", "/api/tokens/424242", "no token with id 424242"),  # tokens
    ("POST", "/api/devices/424242/checkpoints", "no device with id 424242"),  # learning, via devices
])
def test_what_does_not_exist_is_a_404(server, method, path, detail):
    _answers(server, method, path, 404, detail)


def test_an_unknown_sensor_or_a_missing_baseline_is_a_404(server, device):
    device_id = device["id"]
    _answers(server, "GET", f"/api/devices/{device_id}/predictions?sensor=tail_wag", 404,
             f"device {device_id} has no sensor(s) ['tail_wag']")
    _answers(server, "GET", f"/api/devices/{device_id}/baseline", 404,
             f"device {device_id} has no active baseline (it is still warming up)")


def test_a_name_taken_is_a_409(server, device):
    name = f"taken-{uuid.uuid4().hex[:6]}"
    with server.http() as http:
        assert http.post("/api/tokens", json={"name": name, "role": "viewer"}).status_code == 201
    _answers(server, "POST", "/api/tokens", 409, f"a token named {name!r} already exists",
             json={"name": name, "role": "viewer"})
    _answers(server, "POST", "/api/tokens", 409, "'admin' is the name of a bootstrap token; choose another",
             json={"name": "admin", "role": "viewer"})
    _answers(server, "POST", "/api/devices", 409, f"a device named {device['name']!r} already exists",
             json={"name": device["name"], "sensor_spec": "mpl-v3"})


def test_a_request_no_worker_took_is_a_503(server, device):
    device_id = device["id"]
    _answers(server, "POST", f"/api/devices/{device_id}/checkpoints", 503,
             f"device {device_id}: no worker took a checkpoint on request within {TAKE_SECONDS:g} s, so it was "
             "withdrawn and will not run; no worker holds the device's lease (0 live workers)")
