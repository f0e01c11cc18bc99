"""``/ready`` and ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.deps import BearerDep, RuntimeDep, require_reader
from app.ops.service import readiness

router = APIRouter(tags=["health"])


@router.get("/ready", responses={503: {"description": "Not ready: the database is unreachable or its "
                                        "schema is not at the code's migration head."}})
def ready(runtime: RuntimeDep) -> JSONResponse:
    """Ready to serve: the database answers and its schema is at the migration head (no credential)."""
    state = readiness(runtime.engine)
    body = {"status": "ready" if state.ready else "not ready", "database": state.database,
            "revision": state.revision, "head": state.head}
    if not state.ready:
        reason = (f"database {state.database}" if state.database != "ok"
                  else f"schema at revision {state.revision}, the code needs {state.head}: run `hordewatch migrate`")
        return JSONResponse({**body, "detail": f"not ready: {reason}"}, status_code=503)
    return JSONResponse(body)


def _metrics_access(request: Request, runtime: RuntimeDep, credentials: BearerDep) -> None:
    # Public only if the operator says so (a scraper inside a private network); otherwise a
    # reader token (any role), which Prometheus sends with `authorization: {credentials: ...}`.
    if not runtime.settings.metrics_public:
        require_reader(request, runtime, credentials)


@router.get("/metrics", dependencies=[Depends(_metrics_access)], response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format."}})
def metrics(runtime: RuntimeDep) -> Response:
    """Prometheus text format: readings received/accepted, rejections by reason, ack latency, learner
    work, per-device lag; per device its detection state (`hordewatch_device_statistic`,
    `hordewatch_device_threshold`, `hordewatch_device_baseline_active`, `hordewatch_device_baseline_version`,
    labels device_id and device); open alerts by device, kind, severity and state (`hordewatch_alerts_open`);
    webhook notifications muted by silences (`hordewatch_webhook_notifications_silenced_total`).
    Needs a reader token (any role) unless `HORDEWATCH_METRICS_PUBLIC=true`."""
    return Response(runtime.ingest.metrics.exposition(), media_type=CONTENT_TYPE_LATEST)
