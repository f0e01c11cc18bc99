from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.deps import AfterSeqQuery, EndQuery, LimitQuery, ReaderDep, SessionDep, StartQuery
from app.devices.service import get_device
from app.monitoring import service
from app.monitoring.schemas import BaselineRead, DivergencePage, PredictionsPage, SnapshotJudged, SnapshotSummary

router = APIRouter(tags=["monitoring"], dependencies=[ReaderDep])

MaxPointsQuery = Annotated[int | None, Query(ge=2, le=10_000, description=(
    "Downsample: at most this many rows, evenly spaced over the range (every k-th reading, the first kept). "
    "Default: every row."))]
# The baseline status and the baseline requests (capture, reset) are the learner's: app/learning/router.py.


@router.get("/api/devices/{device_id}/predictions")
def get_predictions(
    device_id: int, session: SessionDep,
    sensor: list[str] | None = Query(None, description="Sensor name(s); default: all."),
    start: StartQuery = None, end: EndQuery = None, after_seq: AfterSeqQuery = None, limit: LimitQuery = 1000,
    max_points: MaxPointsQuery = None,
) -> PredictionsPage:
    """Readings and each GVF's prediction per sensor over a time range, in seq order. With
    `max_points`, at most that many rows, evenly spaced over the range (every k-th, k = ceil(rows in
    range / max_points)): a 24 h range draws fast. `limit` still bounds the page: pass
    `max_points` <= `limit` to get the whole range thinned in one page."""
    return service.predictions_page(session, get_device(session, device_id), sensor, start, end, after_seq, limit,
                                    max_points)


@router.get("/api/devices/{device_id}/step-size-snapshots")
def list_step_size_snapshots(
    device_id: int, session: SessionDep, start: StartQuery = None, end: EndQuery = None, limit: LimitQuery = 1000,
    newest_first: bool = Query(False, description="Newest first (limit=1: the latest snapshot)."),
) -> list[SnapshotSummary]:
    """The device's step-size snapshots (one every K learning steps) over a time range."""
    return service.list_snapshots(session, get_device(session, device_id), start, end, limit, newest_first)


@router.get("/api/devices/{device_id}/step-size-snapshots/{snapshot_id}")
def get_step_size_snapshot(
    device_id: int, snapshot_id: int, session: SessionDep,
    sensor: str | None = Query(None, description="One sensor's GVF only; default: every GVF."),
) -> SnapshotJudged:
    """One snapshot's histograms of log10 step size, for every GVF or one sensor's."""
    return service.snapshot_detail(session, get_device(session, device_id), snapshot_id, sensor)


@router.get("/api/devices/{device_id}/divergence")
def get_divergence(
    device_id: int, session: SessionDep,
    sensor: list[str] | None = Query(None, description="Sensors whose own statistic to include; default: none."),
    start: StartQuery = None, end: EndQuery = None, limit: LimitQuery = 1000,
    newest: bool = Query(False, description="The latest `limit` snapshots instead of the first."),
) -> DivergencePage:
    """The step-size divergence statistic per snapshot, with its threshold and baseline version."""
    return service.divergence_page(session, get_device(session, device_id), sensor, start, end, limit, newest)


@router.get("/api/devices/{device_id}/baseline")
def get_baseline(
    device_id: int, session: SessionDep,
    version: int | None = Query(None, ge=1, description="A given version (default: the active one)."),
) -> BaselineRead:
    """The device's healthy step-size baseline: 404 while it is warming up."""
    return service.active_baseline(session, get_device(session, device_id), version)
