from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Body, Query, status
from pydantic import AwareDatetime

from app.alerts import service, silences
from app.alerts.schemas import (AcknowledgeRequest, Alert, AlertCounts, AlertKind, AlertSeverity, AlertSort,
                                AlertsPage, AlertState, SilenceCreate, SilenceRead, SilenceState)
from app.deps import OperatorCaller, OperatorDep, ReaderDep, SessionDep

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


def _marked(session, page: AlertsPage) -> AlertsPage:
    silences.mark_silenced(session, page.items)
    return page


def _one(session, alert) -> Alert:
    return silences.mark_silenced(session, [Alert.model_validate(alert)])[0]


@router.get("/api/alerts", dependencies=[ReaderDep])
def list_alerts(
    session: SessionDep,
    device_id: Annotated[int | None, Query(description="Only this device's alerts.")] = None,
    state: StateQuery = None, kind: KindQuery = None, severity: SeverityQuery = None, sensor: SensorQuery = None,
    start: StartedFromQuery = None, end: StartedToQuery = None, sort: SortQuery = "started_at",
    order: OrderQuery = "desc", limit: PageLimitQuery = 100, offset: OffsetQuery = 0,
) -> AlertsPage:
    """Alerts matching every filter given, newest first by default, with the total over all pages.
    Each carries `silenced`/`silenced_by` against the silences active now."""
    return _marked(session, service.list_alerts(
        session, device_id=device_id, states=state, kind=kind, severity=severity, sensor=sensor, start=start,
        end=end, sort=sort, order=order, limit=limit, offset=offset))


@router.get("/api/alerts/counts", dependencies=[ReaderDep])
def alert_counts(
    session: SessionDep, device_id: Annotated[int | None, Query(description="Only this device's alerts.")] = None,
) -> AlertCounts:
    """Alerts per state; open ones per severity and how many of them are acknowledged."""
    return service.alert_counts(session, device_id)


@router.get("/api/alerts/{alert_id}", dependencies=[ReaderDep])
def get_alert(alert_id: int, session: SessionDep) -> Alert:
    return _one(session, service.get_alert(session, alert_id))


@router.post("/api/alerts/{alert_id}/acknowledge")
def acknowledge_alert(alert_id: int, session: SessionDep, caller: OperatorCaller,
                      request: Annotated[AcknowledgeRequest | None, Body()] = None) -> Alert:
    """Record that someone has seen the alert: when, who (the token's name) and an optional
    comment; the first time counts; the state is unchanged. Operator or admin."""
    comment = request.comment if request is not None else None
    return _one(session, service.acknowledge(session, alert_id, caller.name, comment))


@router.get("/api/devices/{device_id}/alerts", dependencies=[ReaderDep])
def list_device_alerts(
    device_id: int, session: SessionDep,
    state: StateQuery = None, kind: KindQuery = None, severity: SeverityQuery = None, sensor: SensorQuery = None,
    start: StartedFromQuery = None, end: StartedToQuery = None, sort: SortQuery = "started_at",
    order: OrderQuery = "desc", limit: PageLimitQuery = 100, offset: OffsetQuery = 0,
) -> AlertsPage:
    """The device's alerts: the same as ``/api/alerts?device_id=``."""
    return _marked(session, service.list_alerts(
        session, device_id=device_id, states=state, kind=kind, severity=severity, sensor=sensor, start=start,
        end=end, sort=sort, order=order, limit=limit, offset=offset))


# ------------------------------------------------------------------------ silences
@router.post("/api/silences", status_code=status.HTTP_201_CREATED, tags=["silences"])
def create_silence(request: SilenceCreate, session: SessionDep, caller: OperatorCaller) -> SilenceRead:
    """A silence (Alertmanager-style): alerts matching EVERY matcher, while it is active
    (starts_at <= now < ends_at), are marked silenced and their webhook notifications are not
    sent. Records the token's name as created_by. Operator or admin."""
    return silences.create_silence(session, request, caller.name)


@router.get("/api/silences", dependencies=[ReaderDep], tags=["silences"])
def list_silences(session: SessionDep, state: Annotated[SilenceState | None, Query(
        description="Only pending, active or expired silences.")] = None) -> list[SilenceRead]:
    """Silences, newest first."""
    return silences.list_silences(session, state)


@router.get("/api/silences/{silence_id}", dependencies=[ReaderDep], tags=["silences"])
def get_silence(silence_id: int, session: SessionDep) -> SilenceRead:
    return silences.get_silence(session, silence_id)


@router.delete("/api/silences/{silence_id}", dependencies=[OperatorDep], tags=["silences"])
def expire_silence(silence_id: int, session: SessionDep) -> SilenceRead:
    """Expire the silence now (ends_at = now); it is kept, as expired. Operator or admin."""
    return silences.expire_silence(session, silence_id)
