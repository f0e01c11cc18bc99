from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from pydantic import AwareDatetime

from app.alerts import service
from app.alerts.schemas import Alert, AlertCounts, AlertKind, AlertSeverity, AlertSort, AlertsPage, AlertState
from app.deps import AdminDep, ReaderDep, SessionDep

router = APIRouter(tags=["alerts"])

StateQuery = Annotated[list[AlertState] | None, Query(description="Only these states (repeatable).")]
KindQuery = Annotated[AlertKind | None, Query(description="Only this kind.")]
SeverityQuery = Annotated[AlertSeverity | None, Query(description="Only this severity.")]
SensorQuery = Annotated[str | None, Query(min_length=1, max_length=100, pattern=r"^[^\x00]*$",
                                             description="Only alerts that implicate this sensor.")]
StartedFromQuery = Annotated[AwareDatetime | None, Query(
    description="Started at or after this time (ISO 8601 with a timezone, e.g. 2026-01-01T00:00:00Z).")]
StartedToQuery = Annotated[AwareDatetime | None, Query(description="Started at or before this time.")]
SortQuery = Annotated[AlertSort, Query(description="Sort key; ties are broken by id.")]
OrderQuery = Annotated[Literal["asc", "desc"], Query(description="Sort direction.")]
PageLimitQuery = Annotated[int, Query(ge=1, le=1000, description="Most alerts returned.")]
OffsetQuery = Annotated[int, Query(ge=0, le=2**31 - 1, description="Alerts skipped (paging).")]


@router.get("/api/alerts", dependencies=[ReaderDep])
def list_alerts(
    session: SessionDep,
    device_id: Annotated[int | None, Query(description="Only this device's alerts.")] = None,
    state: StateQuery = None, kind: KindQuery = None, severity: SeverityQuery = None, sensor: SensorQuery = None,
    start: StartedFromQuery = None, end: StartedToQuery = None, sort: SortQuery = "started_at",
    order: OrderQuery = "desc", limit: PageLimitQuery = 100, offset: OffsetQuery = 0,
) -> AlertsPage:
    """Alerts matching every filter given, newest first by default, with the total over all pages."""
    return service.list_alerts(session, device_id=device_id, states=state, kind=kind, severity=severity,
                               sensor=sensor, start=start, end=end, sort=sort, order=order, limit=limit,
                               offset=offset)


@router.get("/api/alerts/counts", dependencies=[ReaderDep])
def alert_counts(
    session: SessionDep, device_id: Annotated[int | None, Query(description="Only this device's alerts.")] = None,
) -> AlertCounts:
    """Alerts per state; open ones per severity and how many of them are acknowledged."""
    return service.alert_counts(session, device_id)


@router.get("/api/alerts/{alert_id}", dependencies=[ReaderDep])
def get_alert(alert_id: int, session: SessionDep) -> Alert:
    return Alert.model_validate(service.get_alert(session, alert_id))


@router.post("/api/alerts/{alert_id}/acknowledge", dependencies=[AdminDep])
def acknowledge_alert(alert_id: int, session: SessionDep) -> Alert:
    """Record that someone has seen the alert (the first time counts; the state is unchanged)."""
    return Alert.model_validate(service.acknowledge(session, alert_id))


@router.get("/api/devices/{device_id}/alerts", dependencies=[ReaderDep])
def list_device_alerts(
    device_id: int, session: SessionDep,
    state: StateQuery = None, kind: KindQuery = None, severity: SeverityQuery = None, sensor: SensorQuery = None,
    start: StartedFromQuery = None, end: StartedToQuery = None, sort: SortQuery = "started_at",
    order: OrderQuery = "desc", limit: PageLimitQuery = 100, offset: OffsetQuery = 0,
) -> AlertsPage:
    """The device's alerts: the same as ``/api/alerts?device_id=``."""
    return service.list_alerts(session, device_id=device_id, states=state, kind=kind, severity=severity,
                               sensor=sensor, start=start, end=end, sort=sort, order=order, limit=limit,
                               offset=offset)
