"""Alerts: the lifecycle's decisions persisted in the ``alerts`` table, and the REST services.

Lifecycle. The rules are :mod:`engine.alerting`'s (pure code, the same the detection
benchmark runs in memory): a detector condition that holds opens an alert (``pending``); it
becomes ``firing`` once it has held for ``pending_seconds`` of device time and ``resolved``
once it has been absent for ``resolve_seconds`` of device time (a pending alert that clears
never fires). Device time, the readings' ``t``, decides, so that a learner replaying the log
after a crash takes the same decisions again; an observation at or before the device time an
alert already covers changes nothing (replay is idempotent). :func:`observe_conditions` reads
the open alerts, asks :func:`engine.alerting.plan_changes` what changes, and applies each
change to the rows.

At most one open alert per (device, kind, sensors): a partial unique index enforces it, and
an alert is opened with ``INSERT ... ON CONFLICT DO NOTHING`` on that index, so that of two
transactions opening the same alert at once the second waits for the first and then advances
its alert (:func:`engine.alerting.advance`) instead of failing or duplicating it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Iterable

from sqlalchemy import case, cast, column, exists, func, select, text
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.dialects.postgresql import insert as postgresql_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from app.alerts.models import KINDS, OPEN_PREDICATE, OPEN_STATES, Alert
from app.alerts.schemas import Alert as AlertRead
from app.alerts.schemas import AlertCounts, AlertsPage, SeverityCounts
from app.database import utc_now
from app.devices.models import Device
from app.errors import Invalid, NotFound
from engine.alerting import (SEVERITY_RANK, Condition, OpenAlert, advance, plan_changes, sensors_key,
                             strongest_conditions)

# Condition, sensors_key and SEVERITY_RANK are defined once, in engine.alerting; re-exported
# here for the callers that import them with observe_conditions.
__all__ = ["KINDS", "KIND_WORDS", "kind_words", "SEVERITY_RANK", "Condition", "AlertTransition", "sensors_key",
           "observe_conditions", "raise_no_data", "clear_no_data", "list_alerts", "alert_counts", "get_alert",
           "acknowledge"]

#: Each kind in an operator's words (summaries, webhook descriptions, the dashboard's kind column).
#: A kind the engine adds later without words here is shown by its name.
KIND_WORDS = {"rising": "step sizes rising (stuck-like)", "falling": "step sizes falling (broken or noisy)",
              "biased": "drifting or biased", "noisy": "noisy or broken", "flat": "flat (stuck)",
              "stuck": "stuck (reading constant)", "missing": "missing readings", "out_of_range": "out of range",
              "no_data": "no readings"}


def kind_words(kind: str) -> str:
    return KIND_WORDS.get(kind, kind.replace("_", " "))
#: no_data alerts concern the whole device, not some of its sensors.
NO_DATA_SEVERITY = "warning"
#: Ids are 32-bit integer columns: a larger id in a URL names nothing (and must not reach
#: Postgres, which would refuse to compare it).
MAX_ID = 2**31 - 1


@dataclass(frozen=True)
class AlertTransition:
    """One alert changing state, with what a webhook or a live feed needs to show it."""

    alert_id: int
    device_id: int
    device_name: str
    kind: str
    sensors: tuple[str, ...]
    severity: str
    old_state: str | None     # None: the alert was just opened
    new_state: str
    summary: str
    statistic: float
    threshold: float
    p_value: float | None
    baseline_version: int | None
    started_at: datetime
    fired_at: datetime | None
    resolved_at: datetime | None
    at: datetime              # wall-clock time of the change
    device_t: float           # device time of the change
    evidence: str | None = None  # what the detector saw, in an operator's words (the alert's latest)

    @property
    def fingerprint(self) -> str:
        """Stable per alert: the firing and the resolved notification of one alert share it."""
        key = f"{self.device_id}\x1f{self.kind}\x1f{','.join(self.sensors)}\x1f{self.alert_id}"
        return hashlib.sha256(key.encode()).hexdigest()[:16]


def _summary(kind: str, sensors: list[str], device_name: str) -> str:
    if kind == "no_data":
        return f"{device_name}: no readings"
    shown = ", ".join(sensors[:5]) + (f" (+{len(sensors) - 5} more)" if len(sensors) > 5 else "")
    return f"{device_name}: {kind_words(kind)} on {shown or 'no named sensor'}"[:500]


def _transition(alert: Alert, device_name: str, old_state: str | None, at: datetime,
                device_t: float) -> AlertTransition:
    return AlertTransition(
        alert_id=alert.id, device_id=alert.device_id, device_name=device_name, kind=alert.kind,
        sensors=tuple(alert.sensors), severity=alert.severity, old_state=old_state, new_state=alert.state,
        summary=alert.summary, statistic=alert.statistic, threshold=alert.threshold, p_value=alert.p_value,
        baseline_version=alert.baseline_version, started_at=alert.started_at, fired_at=alert.fired_at,
        resolved_at=alert.resolved_at, at=at, device_t=device_t, evidence=alert.evidence,
    )


def _open_alerts(session: Session, device_id: int, kinds: Iterable[str]) -> list[Alert]:
    # FOR UPDATE (Postgres; SQLite has one writer anyway): two evaluations of one device's
    # alerts take turns instead of both updating from what they read before the other wrote.
    return list(session.scalars(
        select(Alert).where(Alert.device_id == device_id, Alert.kind.in_(list(kinds)),
                            Alert.state.in_(OPEN_STATES))
        .order_by(Alert.id).with_for_update()
    ))


def _insert_open_alert(session: Session, values: dict) -> tuple[Alert, bool]:
    """Open an alert, or get the open one with the same key that another transaction opened.

    Returns (alert, created). Never raises IntegrityError for the open-alert key: the insert
    does nothing on that conflict (on Postgres it first waits for the other transaction's
    outcome), and the then visible open alert is returned to be updated.
    """
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        make_insert = postgresql_insert
    elif dialect == "sqlite":
        make_insert = sqlite_insert
    else:  # pragma: no cover - the app supports these two
        raise RuntimeError(f"alerts need SQLite or Postgres, not {dialect}")
    key = (Alert.device_id == values["device_id"], Alert.kind == values["kind"],
           Alert.sensors_key == values["sensors_key"], Alert.state.in_(OPEN_STATES))
    for _ in range(5):  # the winner's alert may resolve between our insert and our select
        statement = (make_insert(Alert).values(**values)
                     .on_conflict_do_nothing(index_elements=["device_id", "kind", "sensors_key"],
                                             index_where=text(OPEN_PREDICATE))
                     .returning(Alert.id))
        new_id = session.execute(statement).scalar_one_or_none()
        if new_id is not None:
            return session.get(Alert, new_id), True
        existing = session.scalars(select(Alert).where(*key).with_for_update()).first()
        if existing is not None:
            session.refresh(existing)  # another transaction wrote it: not what the identity map holds
            return existing, False
    raise RuntimeError(f"could not open or find the open {values['kind']} alert of device {values['device_id']}")


def _covered_until(session: Session, device_id: int, kind: str, key: str) -> float | None:
    """The latest device time the alerts of this key already account for (None: no alert yet)."""
    return session.scalar(
        select(func.max(func.coalesce(Alert.resolved_t, Alert.last_seen_t)))
        .where(Alert.device_id == device_id, Alert.kind == kind, Alert.sensors_key == key)
    )


def _evidence(condition: Condition) -> str | None:
    """The condition's evidence text, None when it gives none."""
    evidence = getattr(condition, "evidence", "") or ""
    return evidence.strip() or None


def _update_from(alert: Alert, condition: Condition, device_t: float, now: datetime) -> None:
    alert.last_seen_t, alert.last_seen_at = device_t, now
    evidence = _evidence(condition)
    if evidence is not None:  # the latest evidence while the alert is open (a repeat without any keeps it)
        alert.evidence = evidence
    alert.statistic, alert.threshold = float(condition.statistic), float(condition.threshold)
    alert.p_value = None if condition.p_value is None else float(condition.p_value)
    alert.baseline_version = condition.baseline_version
    if SEVERITY_RANK[condition.severity] > SEVERITY_RANK[alert.severity]:
        alert.severity = condition.severity


def _check_now(now: datetime) -> None:
    if now.tzinfo is None:
        raise ValueError("now must be a timezone-aware datetime")


def _device_name(session: Session, device_id: int) -> str:
    name = session.scalar(select(Device.name).where(Device.id == device_id))
    if name is None:
        raise ValueError(f"no device with id {device_id}")
    return name


def observe_conditions(session: Session, device_id: int, conditions: list[Condition], kinds: set[str],
                       device_t: float, now: datetime, pending_seconds: float,
                       resolve_seconds: float) -> list[AlertTransition]:
    """Apply one evaluation of the detector to the device's alerts; flush, do not commit.

    Parameters
    ----------
    session
        The caller's session; its transaction takes the changes (commit them with the
        learner's other writes).
    device_id
        The device evaluated.
    conditions
        What holds now, at most one per (kind, sensors); duplicates keep the most severe.
    kinds
        The kinds this evaluation decided on: an open alert of one of these kinds whose
        condition is not in ``conditions`` is absent now. Alerts of other kinds are untouched.
    device_t
        The device time of the evaluation (the t of the last reading it saw).
    now
        The wall-clock time, timezone-aware (recorded in started_at, last_seen_at, ...).
    pending_seconds, resolve_seconds
        Device time a condition must hold before its alert fires, and be absent before it
        resolves.

    Returns
    -------
    list[AlertTransition]
        Every state change (opened, fired, resolved), for ``runtime.notifier.notify``.
    """
    _check_now(now)
    wanted = strongest_conditions(conditions, kinds)
    if not wanted and not kinds:
        return []
    device_name = _device_name(session, device_id)
    rows = {(alert.kind, alert.sensors_key): alert for alert in _open_alerts(session, device_id, kinds)}
    open_alerts = {key: _open_alert(alert) for key, alert in rows.items()}
    changes = plan_changes(open_alerts, wanted, device_t, pending_seconds, resolve_seconds,
                           lambda key: _covered_until(session, device_id, *key))
    transitions: list[AlertTransition] = []
    for change in changes:
        (kind, key), condition = change.key, change.condition
        if change.action == "open":
            sensors = sorted(set(condition.sensors))
            firing_now = change.new_state == "firing"
            alert, created = _insert_open_alert(session, dict(
                device_id=device_id, kind=kind, severity=condition.severity, state=change.new_state,
                sensors=sensors, sensors_key=key, statistic=float(condition.statistic),
                threshold=float(condition.threshold),
                p_value=None if condition.p_value is None else float(condition.p_value),
                baseline_version=condition.baseline_version, started_t=device_t, last_seen_t=device_t,
                started_at=now, last_seen_at=now, fired_at=now if firing_now else None,
                summary=_summary(kind, sensors, device_name), evidence=_evidence(condition),
            ))
            if created:
                transitions.append(_transition(alert, device_name, None, now, device_t))
                continue
            # Another transaction opened it meanwhile: this observation is a repeat for it.
            new_state = advance(_open_alert(alert), device_t, pending_seconds)
            if new_state is None:
                continue  # not newer than what that alert has seen
        elif change.action == "update":
            alert, new_state = rows[change.key], change.new_state
        else:
            alert = rows[change.key]
            alert.state, alert.resolved_t, alert.resolved_at = "resolved", device_t, now
            transitions.append(_transition(alert, device_name, change.old_state, now, device_t))
            continue
        _update_from(alert, condition, device_t, now)
        if new_state == "firing" and alert.state == "pending":
            alert.state, alert.fired_at = "firing", now
            transitions.append(_transition(alert, device_name, "pending", now, device_t))
    session.flush()
    return transitions


def _open_alert(alert: Alert) -> OpenAlert:
    return OpenAlert(alert.state, alert.started_t, alert.last_seen_t)


# ------------------------------------------------------------------------------ no data
def raise_no_data(session: Session, device_id: int, now: datetime, silent_seconds: float,
                  threshold_seconds: float, last_t: float) -> AlertTransition | None:
    """Open a firing no_data alert for a silent device (none if one is open already); flush.

    ``silent_seconds``: wall-clock seconds since its last reading was received;
    ``last_t``: the device time of that reading (the alert's started_t and last_seen_t).
    """
    _check_now(now)
    device_name = _device_name(session, device_id)
    alert, created = _insert_open_alert(session, dict(
        device_id=device_id, kind="no_data", severity=NO_DATA_SEVERITY, state="firing", sensors=[],
        sensors_key="", statistic=float(silent_seconds), threshold=float(threshold_seconds), p_value=None,
        baseline_version=None, started_t=last_t, last_seen_t=last_t, started_at=now, last_seen_at=now,
        fired_at=now, summary=f"{device_name}: no readings for {silent_seconds:.0f} s",
    ))
    session.flush()
    return _transition(alert, device_name, None, now, last_t) if created else None


def clear_no_data(session: Session, device_id: int, now: datetime, resumed_t: float) -> AlertTransition | None:
    """Resolve the device's open no_data alert, if any: readings arrive again; flush.

    ``resumed_t``: the device time of the newest reading.
    """
    _check_now(now)
    alert = session.scalars(select(Alert).where(
        Alert.device_id == device_id, Alert.kind == "no_data", Alert.state.in_(OPEN_STATES)).with_for_update()).first()
    if alert is None:
        return None
    old_state = alert.state
    alert.state, alert.resolved_t, alert.resolved_at = "resolved", resumed_t, now
    session.flush()
    return _transition(alert, _device_name(session, device_id), old_state, now, resumed_t)


# ----------------------------------------------------------------------- REST services
def _sensor_implicated(session: Session, sensor: str):
    """A WHERE clause: the alert's sensors list holds exactly this name."""
    if session.get_bind().dialect.name == "postgresql":
        return cast(Alert.sensors, JSONB).contains([sensor])
    entries = func.json_each(Alert.sensors).table_valued("value")
    return exists(select(1).select_from(entries).where(column("value") == sensor))


def _invalid_query(name: str, message: str, value: str) -> Invalid:
    """A 422 in FastAPI's own shape (a list of errors), as the OpenAPI description promises."""
    return Invalid([{"type": "value_error", "loc": ("query", name), "msg": message,
                                    "input": value}])


def _check_device(session: Session, device_id: int) -> None:
    if not 0 < device_id <= MAX_ID or session.get(Device, device_id) is None:
        raise NotFound(f"no device with id {device_id}")


def list_alerts(session: Session, *, device_id: int | None = None, states: list[str] | None = None,
                kind: str | None = None, severity: str | None = None, sensor: str | None = None,
                start: datetime | None = None, end: datetime | None = None, sort: str = "started_at",
                order: str = "desc", limit: int = 100, offset: int = 0) -> AlertsPage:
    """Alerts matching every filter given (start/end bound started_at, inclusive), one page."""
    for name, moment in (("start", start), ("end", end)):
        try:
            moment is not None and moment.astimezone(timezone.utc)
        except OverflowError:
            raise _invalid_query(name, f"{name} ({moment.isoformat()}) is out of the range of dates",
                                 moment.isoformat()) from None
    if start is not None and end is not None and start > end:
        raise _invalid_query("end", f"start ({start.isoformat()}) is after end ({end.isoformat()})", end.isoformat())
    if device_id is not None:
        _check_device(session, device_id)
    where = []
    if device_id is not None:
        where.append(Alert.device_id == device_id)
    if states:
        where.append(Alert.state.in_(states))
    if kind is not None:
        where.append(Alert.kind == kind)
    if severity is not None:
        where.append(Alert.severity == severity)
    if sensor is not None:
        where.append(_sensor_implicated(session, sensor))
    if start is not None:
        where.append(Alert.started_at >= start)
    if end is not None:
        where.append(Alert.started_at <= end)
    total = session.scalar(select(func.count()).select_from(Alert).where(*where))
    sort_column = {
        "started_at": Alert.started_at, "last_seen_at": Alert.last_seen_at, "statistic": Alert.statistic,
        "id": Alert.id, "severity": case({"critical": 2}, value=Alert.severity, else_=1),
    }[sort]
    direction = (lambda c: c.desc()) if order == "desc" else (lambda c: c.asc())
    rows = session.scalars(select(Alert).where(*where).order_by(direction(sort_column), direction(Alert.id))
                           .limit(limit).offset(offset)).all()
    return AlertsPage(total=total, items=[AlertRead.model_validate(row) for row in rows], limit=limit, offset=offset)


def alert_counts(session: Session, device_id: int | None = None) -> AlertCounts:
    if device_id is not None:
        _check_device(session, device_id)
    query = select(Alert.state, Alert.severity, Alert.acknowledged_at.is_not(None), func.count()).group_by(
        Alert.state, Alert.severity, Alert.acknowledged_at.is_not(None))
    if device_id is not None:
        query = query.where(Alert.device_id == device_id)
    counts, by_severity = AlertCounts(), SeverityCounts()
    for state, severity, acknowledged, n in session.execute(query):
        setattr(counts, state, getattr(counts, state) + n)
        if state in OPEN_STATES:
            setattr(by_severity, severity, getattr(by_severity, severity) + n)
            if acknowledged:
                counts.acknowledged_open += n
    counts.by_severity = by_severity
    return counts


def get_alert(session: Session, alert_id: int) -> Alert:
    alert = session.get(Alert, alert_id) if 0 < alert_id <= MAX_ID else None
    if alert is None:
        raise NotFound(f"no alert with id {alert_id}")
    return alert


def acknowledge(session: Session, alert_id: int, by: str, comment: str | None = None,
                now: datetime | None = None) -> Alert:
    """Mark the alert seen by ``by`` (an API token's name), with an optional comment.
    Acknowledging again keeps the first time, name and comment."""
    alert = get_alert(session, alert_id)
    if alert.acknowledged_at is None:
        alert.acknowledged_at = now or utc_now()
        alert.acknowledged_by = by
        alert.acknowledge_comment = comment
        session.commit()
    return alert
