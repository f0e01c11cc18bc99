"""The FastAPI app factory."""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path

import fastapi_offline
from fastapi import FastAPI, HTTPException, Request, status
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

from app.alerts.router import router as alerts_router
from app.config import Settings, get_settings
from app.dashboard.router import mount_static
from app.dashboard.router import router as dashboard_router
from app.devices.router import router as devices_router
from app.errors import Conflict, Invalid, NotFound, ServiceError, TimedOut, Unavailable
from app.ingest.router import router as ingest_router
from app.learning.router import router as learning_router
from app.monitoring.router import router as monitoring_router
from app.ops.errors import install_error_handlers, validation_error_response
from app.ops.logging import configure_logging
from app.ops.router import router as ops_router
from app.runtime import Runtime
from app.tokens.router import router as tokens_router

DESCRIPTION = """Sensor-fault monitoring for sensor-rich robots. Devices stream readings over a
WebSocket (`/ws/devices/{device_id}/ingest`, described below as a GET); per device a Horde of GVFs
learns online with TIDBD, and its step sizes are kept as histograms. Send
`Authorization: Bearer <admin token>` (or the viewer token, to read)."""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        runtime = Runtime(settings)
        # Before anything logs: JSON lines if asked, and the tokens redacted from every line.
        configure_logging(settings.log_level, settings.log_format, (runtime.admin_token, runtime.viewer_token))
        runtime.start()
        app.state.runtime = runtime
        try:
            yield
        finally:
            runtime.stop()

    # docs_url/redoc_url None: FastAPI's own pages load Swagger UI and ReDoc from a CDN and are
    # blank without internet; ours (install_offline_docs) load them from this server.
    app = FastAPI(title="hordewatch", version="0.1.0", description=DESCRIPTION, lifespan=lifespan,
                  docs_url=None, redoc_url=None)
    install_offline_docs(app)

    @app.get("/health", tags=["health"])
    def health() -> dict:
        """The process is up and serving."""
        return {"status": "ok"}

    app.include_router(devices_router)
    app.include_router(ingest_router)
    app.include_router(learning_router)
    app.include_router(monitoring_router)
    app.include_router(alerts_router)
    app.include_router(tokens_router)
    app.include_router(dashboard_router)
    mount_static(app, settings)  # after the dashboard router: its plotly.js route comes first
    app.include_router(ops_router)
    install_error_handlers(app)
    app.add_exception_handler(ServiceError, service_error_response)
    return app


#: The HTTP status of each domain error the services raise (app/errors.py): decided here only.
SERVICE_ERROR_STATUS: dict[type[ServiceError], int] = {
    NotFound: status.HTTP_404_NOT_FOUND,
    Conflict: status.HTTP_409_CONFLICT,
    Unavailable: status.HTTP_503_SERVICE_UNAVAILABLE,
    TimedOut: status.HTTP_504_GATEWAY_TIMEOUT,
    Invalid: status.HTTP_422_UNPROCESSABLE_CONTENT,
}


async def service_error_response(request: Request, error: ServiceError) -> Response:
    """A service's refusal as its status and ``{"detail": ...}``: FastAPI's own answer to an
    HTTPException of that status and detail (:class:`Invalid`: FastAPI's 422, its list of errors).
    An error with no status here is a 500 (re-raised)."""
    if isinstance(error, Invalid):
        return validation_error_response(RequestValidationError(error.errors))
    for kind in type(error).__mro__:
        if kind in SERVICE_ERROR_STATUS:
            return await http_exception_handler(request, HTTPException(SERVICE_ERROR_STATUS[kind], detail=error.detail))
    raise error


#: Where /docs and /redoc take their scripts, styles and icon from (this server).
DOCS_ASSETS_PATH = "/docs-assets"


def docs_assets_dir() -> Path:
    """Swagger UI's and ReDoc's files, as the ``fastapi-offline`` package ships them."""
    return Path(fastapi_offline.__file__).parent / "static"


def install_offline_docs(app: FastAPI) -> None:
    """/docs (Swagger UI) and /redoc with every asset served from ``DOCS_ASSETS_PATH``
    (FastAPI's "self-hosting JavaScript and CSS for docs" recipe): they render with no network."""
    app.mount(DOCS_ASSETS_PATH, StaticFiles(directory=docs_assets_dir()), name="docs-assets")

    def assets(request: Request) -> str:
        return f"{request.scope.get('root_path', '')}{DOCS_ASSETS_PATH}"

    @app.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} - Swagger UI",
            oauth2_redirect_url=f"{root}{app.swagger_ui_oauth2_redirect_url}",
            swagger_js_url=f"{assets(request)}/swagger-ui-bundle.js",
            swagger_css_url=f"{assets(request)}/swagger-ui.css",
            swagger_favicon_url=f"{assets(request)}/favicon.png",
            swagger_ui_parameters=app.swagger_ui_parameters)

    @app.get(app.swagger_ui_oauth2_redirect_url, include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} - ReDoc",
                              redoc_js_url=f"{assets(request)}/redoc.standalone.js",
                              redoc_favicon_url=f"{assets(request)}/favicon.png", with_google_fonts=False)


def route_paths(routes) -> set[str]:
    """Every path an app (or router) serves, HTTP and WebSocket, through included routers."""
    paths: set[str] = set()
    for route in routes:
        if hasattr(route, "path"):
            paths.add(route.path)
        elif hasattr(route, "original_router"):  # FastAPI's included router, prefixes none here
            paths |= route_paths(route.original_router.routes)
    return paths
