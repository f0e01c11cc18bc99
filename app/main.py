"""The FastAPI app factory."""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI

from app.alerts.router import router as alerts_router
from app.config import Settings, get_settings
from app.dashboard.router import mount_static
from app.dashboard.router import router as dashboard_router
from app.devices.router import router as devices_router
from app.ingest.router import router as ingest_router
from app.learning.router import router as learning_router
from app.monitoring.router import router as monitoring_router
from app.ops.errors import install_error_handlers
from app.ops.logging import configure_logging
from app.ops.router import router as ops_router
from app.runtime import Runtime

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

    app = FastAPI(title="hordewatch", version="0.1.0", description=DESCRIPTION, lifespan=lifespan)

    @app.get("/health", tags=["health"])
    def health() -> dict:
        """The process is up and serving."""
        return {"status": "ok"}

    app.include_router(devices_router)
    app.include_router(ingest_router)
    app.include_router(learning_router)
    app.include_router(monitoring_router)
    app.include_router(alerts_router)
    app.include_router(dashboard_router)
    mount_static(app, settings)  # after the dashboard router: its plotly.js route comes first
    app.include_router(ops_router)
    install_error_handlers(app)
    return app


def route_paths(routes) -> set[str]:
    """Every path an app (or router) serves, HTTP and WebSocket, through included routers."""
    paths: set[str] = set()
    for route in routes:
        if hasattr(route, "path"):
            paths.add(route.path)
        elif hasattr(route, "original_router"):  # FastAPI's included router, prefixes none here
            paths |= route_paths(route.original_router.routes)
    return paths
