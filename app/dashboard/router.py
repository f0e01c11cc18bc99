"""The browser dashboard: its pages, plotly.js from the installed plotly package, the live feed."""

from __future__ import annotations

import importlib.resources
from pathlib import Path

from fastapi import APIRouter, FastAPI, HTTPException, Request, WebSocket, status
from fastapi.responses import FileResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles

from app.config import Settings
from app.dashboard import live, service
from app.dashboard.schemas import FleetDevice, Whoami
from app.database import utc_now
from app.deps import IngestHubDep, LearnersDep, ReaderCaller, ReaderDep, SessionDep, SettingsDep

router = APIRouter(tags=["dashboard"])

DASHBOARD_WS_PATH = "/ws/dashboard"
PAGES = {"fleet": "fleet.html", "device": "device.html", "alerts": "alerts.html", "sign-in": "sign-in.html"}
# Pages and scripts change with the code: the browser revalidates them (cheap: ETag).
NO_CACHE = {"Cache-Control": "no-cache"}


def static_dir(settings: Settings) -> Path:
    """Where the dashboard's files are: the setting, else static/ beside the app package
    (a source checkout), else ./static (the Docker image copies it into its working folder)."""
    if settings.static_dir is not None:
        return settings.static_dir
    beside_package = Path(__file__).resolve().parents[2] / "static"
    return beside_package if beside_package.is_dir() else Path("static").resolve()


def _page(request: Request, name: str) -> FileResponse:
    path = static_dir(request.app.state.runtime.settings) / "dashboard" / PAGES[name]
    if not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"dashboard page {PAGES[name]} is not installed at {path}")
    return FileResponse(path, media_type="text/html", headers=NO_CACHE)


@router.get("/", include_in_schema=False)
def root() -> RedirectResponse:
    return RedirectResponse("/dashboard/", status_code=status.HTTP_307_TEMPORARY_REDIRECT)


@router.get("/dashboard", include_in_schema=False)
def dashboard_without_slash() -> RedirectResponse:
    return RedirectResponse("/dashboard/", status_code=status.HTTP_307_TEMPORARY_REDIRECT)


@router.get("/dashboard/", include_in_schema=False)
def fleet_page(request: Request) -> FileResponse:
    return _page(request, "fleet")


@router.get("/dashboard/sign-in", include_in_schema=False)
def sign_in_page(request: Request) -> FileResponse:
    return _page(request, "sign-in")


@router.get("/dashboard/devices/{device_id}", include_in_schema=False)
def device_page(request: Request, device_id: int) -> FileResponse:
    # The page loads the device over the API with the user's token; an unknown id shows there.
    return _page(request, "device")


@router.get("/dashboard/alerts", include_in_schema=False)
def alerts_page(request: Request) -> FileResponse:
    return _page(request, "alerts")


@router.get("/static/vendor/plotly.min.js", include_in_schema=False)
def plotly_js() -> Response:
    """plotly.js as shipped inside the installed plotly package: no CDN, works offline."""
    resource = importlib.resources.files("plotly") / "package_data" / "plotly.min.js"
    with importlib.resources.as_file(resource) as path:
        return FileResponse(path, media_type="text/javascript", headers={"Cache-Control": "max-age=86400"})


@router.get("/api/dashboard/whoami")
def whoami(caller: ReaderCaller) -> Whoami:
    """The caller's token name and role: the dashboard shows acknowledge and silences to operators
    and admins, the other admin actions to admins only."""
    return Whoami(name=caller.name, role=caller.role)


@router.get("/api/dashboard/fleet", dependencies=[ReaderDep])
def get_fleet(session: SessionDep, hub: IngestHubDep, learners: LearnersDep,
              settings: SettingsDep) -> list[FleetDevice]:
    """Every device as the fleet page shows it: status, streaming state, newest reading, baseline,
    open alerts by severity (the live feed pushes the same list when it changes)."""
    return service.fleet(session, hub, learners, settings, utc_now())


@router.get(DASHBOARD_WS_PATH, status_code=status.HTTP_426_UPGRADE_REQUIRED,
            responses={426: {"description": "This path is a WebSocket; connect with a WebSocket client."}})
def dashboard_websocket_protocol() -> Response:
    """**WebSocket** (documented here because OpenAPI has no WebSockets): the dashboard's live feed.

    Authenticate with an API token of any role (admin, operator, viewer): `?token=<token>`, `Authorization: Bearer <token>`,
    or a first message `{"token": "<token>"}` within `dashboard_auth_timeout_seconds`. A missing or
    invalid token closes the socket with code **4401** and a reason.

    The server sends `{"type": "hello", "role", "push_interval_seconds"}`, then about every
    `dashboard_push_interval_seconds` what changed:
    `{"type": "fleet", "devices": [...]}` (every device: status, streaming state, newest reading,
    baseline, open alerts by severity), and for the view the client subscribed to with
    `{"type": "subscribe", "device_id", "sensor", "after_seq", "after_snapshot_id", "after_divergence_step"}`:
    `{"type": "predictions", "device_id", "sensor", "page": <PredictionsPage>}`,
    `{"type": "snapshots", "device_id", "items": [<SnapshotSummary>]}`,
    `{"type": "divergence", "device_id", "points": {...}}`; and `{"type": "alerts", "items": [<Alert>]}`
    for alerts that opened or changed. A bad subscribe gets `{"type": "error", "detail"}`.
    """
    raise HTTPException(status.HTTP_426_UPGRADE_REQUIRED, detail=f"{DASHBOARD_WS_PATH} is a WebSocket endpoint")


@router.websocket(DASHBOARD_WS_PATH)
async def dashboard_websocket(websocket: WebSocket) -> None:
    await live.serve(websocket, websocket.app.state.runtime)


class _RevalidatedStaticFiles(StaticFiles):
    def file_response(self, *args, **kwargs) -> Response:
        response = super().file_response(*args, **kwargs)
        response.headers.update(NO_CACHE)
        return response


def mount_static(app: FastAPI, settings: Settings) -> None:
    """Serve static/ (the dashboard's scripts and styles) at /static; call after including the router,
    whose /static/vendor/plotly.min.js comes first."""
    app.mount("/static", _RevalidatedStaticFiles(directory=static_dir(settings), check_dir=False), name="static")
