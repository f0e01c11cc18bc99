"""Authorisation sweep over every route of the app, found from the app itself (so routes
added later are covered without editing this file): each refuses a missing, a wrong and a
revoked credential, the ingest socket refuses another device's token, the viewer tokens
(bootstrap and named) can change nothing, an operator token can only acknowledge and manage
silences, and every route declares the role it needs (reader, operator, admin: app/deps.py). Public by design: /health, /ready, the OpenAPI docs, static assets and the
dashboard's HTML/JS page shells (they hold no data; the data they show comes from the API).
/metrics needs a reader token unless HORDEWATCH_METRICS_PUBLIC=true (checked below both ways).
Also: no token appears in the server's log, even at debug level."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
import uuid

import httpx
import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute
from starlette.routing import Mount
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from app.main import create_app
from conftest import ADMIN_TOKEN, ServerProcess

VIEWER_TOKEN = "test-viewer-token-" + uuid.uuid4().hex
WRONG_TOKEN = "wrong-token-" + uuid.uuid4().hex
PUBLIC_PATHS = {"/health", "/ready", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"}
MUTATING = {"POST", "PUT", "PATCH", "DELETE"}


def all_routes(routes, prefix: str = ""):
    """(kind, path, methods) of every route, through included routers and mounts."""
    for route in routes:
        if isinstance(route, APIWebSocketRoute) or type(route).__name__ == "WebSocketRoute":
            yield "ws", prefix + route.path, set()
        elif isinstance(route, Mount):
            yield "mount", prefix + route.path, {"GET"}
        elif hasattr(route, "methods") and hasattr(route, "path"):
            yield "http", prefix + route.path, set(route.methods or {"GET"}) - {"HEAD", "OPTIONS"}
        elif hasattr(route, "original_router"):
            yield from all_routes(route.original_router.routes, prefix)


def is_page_path(path: str) -> bool:
    """Dashboard pages and static files: everything outside the API, the sockets and /metrics."""
    return not (path.startswith("/api/") or path.startswith("/ws/") or path == "/metrics")


def fill(path: str, device_id: int) -> str:
    """Path parameters: device ids get a real device, others a plausible value."""
    return re.sub(r"\{([^}:]+)(:[^}]*)?\}", lambda m: str(device_id) if "device" in m.group(1) else "1", path)


@pytest.fixture(scope="module")
def server_env():
    return {"HORDEWATCH_VIEWER_TOKEN": VIEWER_TOKEN}


@pytest.fixture(scope="module")
def devices(server):
    first, first_token = server.create_device(sensor_spec="mpl-v3")
    second, second_token = server.create_device(sensor_spec="mpl-v3")
    return first, first_token, second, second_token


#: What an operator token may change (besides reading); every other mutating route is admin-only.
OPERATOR_ROUTES = {("POST", "/api/alerts/{alert_id}/acknowledge"), ("POST", "/api/silences"),
                   ("DELETE", "/api/silences/{silence_id}")}
#: Reads that only an admin may make.
ADMIN_READS = {("GET", "/api/tokens")}


def required_role(path: str, method: str) -> str:
    if (method, path) in OPERATOR_ROUTES:
        return "operator"
    if method in MUTATING or (method, path) in ADMIN_READS:
        return "admin"
    return "reader"


@pytest.fixture(scope="module")
def named(server):
    """Named tokens made through the API: an operator, a viewer, and one revoked at once."""
    made = {}
    with server.http() as http:
        for name, role in (("sweep-operator", "operator"), ("sweep-viewer", "viewer"), ("sweep-revoked", "admin")):
            response = http.post("/api/tokens", json={"name": f"{name}-{uuid.uuid4().hex[:6]}", "role": role})
            assert response.status_code == 201, response.text
            made[name] = response.json()
        assert http.delete(f"/api/tokens/{made['sweep-revoked']['id']}").status_code == 204
    return {name: {"Authorization": f"Bearer {token['token']}"} for name, token in made.items()}


def http_routes():
    return [(path, method) for kind, path, methods in all_routes(create_app().routes) if kind == "http"
            for method in sorted(methods)]


def test_the_sweep_sees_every_route_of_the_app():
    """A guard on the sweep itself: it finds the ingest socket and the REST routes."""
    found = {(kind, path) for kind, path, _ in all_routes(create_app().routes)}
    assert ("ws", "/ws/devices/{device_id}/ingest") in found
    assert ("http", "/api/devices/{device_id}") in found
    assert ("http", "/metrics") in found and ("http", "/ready") in found


def _declared_roles(dependant) -> set[str]:
    """The require_<role> dependencies of a route, through nested dependencies."""
    found = set()
    for dependency in dependant.dependencies:
        name = getattr(dependency.call, "__name__", "")
        if name in ("require_viewer", "require_operator", "require_admin"):
            found.add({"require_viewer": "reader"}.get(name, name.removeprefix("require_")))
        found |= _declared_roles(dependency)
    return found


def test_every_api_route_declares_the_role_it_needs():
    """From the app's routes: each /api route's strongest role dependency is the role the table
    above gives it (admin for every mutating route unless it is an operator's; reader for reads)."""
    def api_routes(routes):
        for route in routes:
            if isinstance(route, APIRoute):
                yield route
            elif hasattr(route, "original_router"):
                yield from api_routes(route.original_router.routes)

    checked = 0
    for route in api_routes(create_app().routes):
        if not route.path.startswith("/api/"):
            continue
        declared = _declared_roles(route.dependant)
        for method in sorted(set(route.methods) - {"HEAD", "OPTIONS"}):
            # The strongest one counts (a router may require a reader, one of its routes an admin).
            strongest = max(declared, key=["reader", "operator", "admin"].index) if declared else None
            assert strongest == required_role(route.path, method), (method, route.path, declared)
            checked += 1
    assert checked > 30


def _call(http: httpx.Client, method: str, url: str, headers: dict) -> httpx.Response:
    return http.request(method, url, headers=headers, json={} if method in MUTATING else None)


def test_every_http_route_refuses_a_missing_wrong_or_revoked_credential(server, devices, named):
    first = devices[0]
    checked = []
    with httpx.Client(base_url=server.base_url, timeout=30) as http:
        for path, method in http_routes():
            url = fill(path, first["id"])
            if path in PUBLIC_PATHS:
                continue
            anonymous = _call(http, method, url, {})
            if method == "GET" and is_page_path(path):
                # A page shell, a static asset or a redirect: public, but it never serves data.
                assert not (anonymous.status_code == 200 and "json" in anonymous.headers.get("content-type", "")), \
                    (path, anonymous.text[:200])
                continue
            if anonymous.status_code == 426:
                continue  # the OpenAPI placeholder of a WebSocket (426 for everyone; swept as a socket below)
            wrong = _call(http, method, url, {"Authorization": f"Bearer {WRONG_TOKEN}"})
            revoked = _call(http, method, url, named["sweep-revoked"])
            for name, response in (("missing", anonymous), ("wrong", wrong), ("revoked", revoked)):
                expected = (401,) if name == "revoked" else (401, 403)
                assert response.status_code in expected, (method, path, name, response.status_code, response.text)
                assert response.json()["detail"], (method, path, name)
            checked.append((method, path))
    assert ("DELETE", "/api/devices/{device_id}") in checked and ("GET", "/metrics") in checked
    # the device is untouched by all those refused calls
    with server.http() as http:
        assert http.get(f"/api/devices/{first['id']}").status_code == 200


def test_the_viewer_tokens_cannot_call_any_mutating_route(server, devices, named):
    first = devices[0]
    mutating = [(path, method) for path, method in http_routes()
                if method in MUTATING or (method, path) in ADMIN_READS]
    assert mutating, "there should be mutating routes to check"
    with httpx.Client(base_url=server.base_url, timeout=30) as http:
        for viewer in ({"Authorization": f"Bearer {VIEWER_TOKEN}"}, named["sweep-viewer"]):
            for path, method in mutating:
                response = _call(http, method, fill(path, first["id"]), viewer)
                assert response.status_code == 403, (method, path, response.status_code, response.text)
            # ...but it can read
            assert http.get(f"/api/devices/{first['id']}", headers=viewer).status_code == 200
            assert http.get("/metrics", headers=viewer).status_code == 200
    with server.http() as http:
        assert http.get(f"/api/devices/{first['id']}").status_code == 200


def test_an_operator_token_can_only_acknowledge_and_manage_silences(server, devices, named):
    first = devices[0]
    operator = named["sweep-operator"]
    admin_only = [(path, method) for path, method in http_routes() if required_role(path, method) == "admin"]
    assert ("DELETE", "/api/devices/{device_id}") in {(m, p) for p, m in admin_only}
    with httpx.Client(base_url=server.base_url, timeout=30) as http:
        for path, method in admin_only:
            response = _call(http, method, fill(path, first["id"]), operator)
            assert response.status_code == 403, (method, path, response.status_code, response.text)
        for method, path in sorted(OPERATOR_ROUTES):
            response = _call(http, method, fill(path, first["id"]), operator)
            # Let through (the ids are made up, the body empty): a 404 or a 422, never a refusal.
            assert response.status_code not in (401, 403), (method, path, response.status_code, response.text)
        assert http.get(f"/api/devices/{first['id']}", headers=operator).status_code == 200
    with server.http() as http:
        assert http.get(f"/api/devices/{first['id']}").status_code == 200


async def _handshake_status(url: str, headers: dict) -> int:
    try:
        async with connect(url, additional_headers=headers, open_timeout=10):
            return 101
    except InvalidStatus as refused:
        return refused.response.status_code


REFUSAL_CLOSE_CODES = {1008, 4401, 4403}


async def _socket_outcome(url: str, headers: dict) -> tuple:
    """("refused", how) when the server refuses the handshake (401/403) or, having accepted it,
    closes with a refusal code and a reason before sending any data; ("open", first message)
    when it serves the caller."""
    try:
        async with connect(url, additional_headers=headers, open_timeout=10) as socket:
            try:
                # No credential in the URL or headers: a socket that authenticates by a first
                # message gets one without a token.
                await socket.send(json.dumps({"type": "subscribe"}))
                first = await asyncio.wait_for(socket.recv(), 15)
            except ConnectionClosed as closed:
                code, reason = closed.rcvd.code if closed.rcvd else None, closed.rcvd.reason if closed.rcvd else ""
                if code in REFUSAL_CLOSE_CODES and reason:
                    return "refused", f"close {code}: {reason}"
                return "closed oddly", f"{code} {reason!r}"
            return "open", first
    except InvalidStatus as refused:
        status = refused.response.status_code
        return ("refused", f"HTTP {status}") if status in (401, 403) else ("other status", status)


def test_every_websocket_route_refuses_missing_wrong_and_other_device_tokens(server, devices):
    first, first_token, second, second_token = devices
    sockets = [path for kind, path, _ in all_routes(create_app().routes) if kind == "ws"]
    assert "/ws/devices/{device_id}/ingest" in sockets
    base = server.base_url.replace("http://", "ws://")

    async def sweep():
        results = {}
        for path in sockets:
            url = base + fill(path, first["id"])
            attempts = {"missing": ({}, ""), "wrong": ({"Authorization": f"Bearer {WRONG_TOKEN}"}, ""),
                        "wrong in query": ({}, f"?token={WRONG_TOKEN}")}
            if "{device_id}" in path:
                # A device's socket: another device's token, and the admin token, open nothing.
                attempts["other device"] = ({"Authorization": f"Bearer {second_token}"}, "")
                attempts["other device in query"] = ({}, f"?token={second_token}")
                attempts["admin token"] = ({"Authorization": f"Bearer {ADMIN_TOKEN}"}, "")
            for name, (headers, query) in attempts.items():
                results[(path, name)] = await _socket_outcome(url + query, headers)
        own = await _socket_outcome(base + fill("/ws/devices/{device_id}/ingest", first["id"]),
                                    {"Authorization": f"Bearer {first_token}"})
        return results, own

    results, own = asyncio.run(sweep())
    assert own[0] == "open" and json.loads(own[1])["type"] == "hello", own
    for (path, name), outcome in results.items():
        assert outcome[0] == "refused", (path, name, outcome)
    assert results[("/ws/devices/{device_id}/ingest", "other device")] == ("refused", "HTTP 403")


def test_metrics_public_by_setting(database_url, tmp_path):
    server = ServerProcess(database_url, tmp_path / "data", {"HORDEWATCH_METRICS_PUBLIC": "true"})
    server.start()
    try:
        response = httpx.get(f"{server.base_url}/metrics", timeout=30)
        assert response.status_code == 200
        assert "hordewatch_readings_received_total" in response.text
    finally:
        server.stop()


def test_no_token_or_secret_appears_in_the_server_log(database_url, tmp_path):
    """Debug-level server; authenticated and refused calls over HTTP and the socket, the device
    token in the header and in the query string; then the whole log is searched for every secret."""
    server = ServerProcess(database_url, tmp_path / "data", {"HORDEWATCH_VIEWER_TOKEN": VIEWER_TOKEN})
    server.env["HORDEWATCH_LOG_LEVEL"] = "debug"
    server.start()
    try:
        device, device_token = server.create_device(sensor_spec="mpl-v3")
        with server.http() as http:
            created = http.post("/api/tokens", json={"name": "logged-operator", "role": "operator"})
            assert created.status_code == 201, created.text
            named_token = created.json()["token"]
        with httpx.Client(base_url=server.base_url, timeout=30) as http:
            for token in (ADMIN_TOKEN, VIEWER_TOKEN, WRONG_TOKEN, device_token, named_token):
                http.get(f"/api/devices/{device['id']}", headers={"Authorization": f"Bearer {token}"})
                http.post("/api/devices", headers={"Authorization": f"Bearer {token}"}, json={"name": 1})
                http.get(f"/api/devices/{device['id']}/model?token={token}")
        url = f"{server.base_url.replace('http://', 'ws://')}/ws/devices/{device['id']}/ingest"

        async def sockets():
            statuses = []
            for token in (device_token, WRONG_TOKEN, ADMIN_TOKEN):
                statuses.append(await _handshake_status(url, {"Authorization": f"Bearer {token}"}))
                statuses.append(await _handshake_status(f"{url}?token={token}", {}))
            return statuses

        assert asyncio.run(sockets()) == [101, 101, 401, 401, 401, 401]
    finally:
        server.stop()
    log = server.log_path.read_text(errors="replace")
    assert "WebSocket" in log and "GET /api/devices" in log, "the debug log should record the calls"
    assert "token=[redacted]" in log, "the query-string tokens should have reached the log, redacted"
    for name, secret in (("admin", ADMIN_TOKEN), ("viewer", VIEWER_TOKEN), ("wrong", WRONG_TOKEN),
                         ("device", device_token), ("named", named_token)):
        assert secret not in log, f"the {name} token appears in the server log"
