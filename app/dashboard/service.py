"""What the dashboard reads: the fleet summary and the changes its live feed pushes.

Everything here is synchronous database work, run by the feed in a worker thread. Narrow
dependencies: a session, the settings, and for live status the ingest hub and the learner pool.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session

from app.alerts.models import OPEN_STATES, Alert
from app.alerts.schemas import Alert as AlertRead
from app.alerts.schemas import SeverityCounts
from app.alerts.silences import mark_silenced
from app.config import Settings
from app.dashboard.schemas import FleetDevice, LastReading
from app.devices.models import Device
from app.devices.service import device_status
from app.ingest.models import Reading
from app.learning import service as learning
from app.monitoring import service as monitoring
from app.monitoring.models import StepSizeSnapshot
from app.monitoring.schemas import BaselineStatus, DivergencePage, PredictionsPage, SnapshotSummary
from app.ingest.service import IngestHub
from app.learning.pool import LearnerPool
from app.tokens.service import bootstrap_caller, identify

#: Most prediction rows one push carries; a longer backlog follows on the next pushes.
PREDICTIONS_PER_PUSH = 2000
#: Most divergence points one push carries (the first push: the newest this many).
DIVERGENCE_PER_PUSH = 2000


def role_for_token(token: str | None, admin_token: str | None, viewer_token: str | None,
                   session_factory=None) -> str | None:
    """The role ("admin", "operator" or "viewer") of a valid dashboard token, None otherwise (the
    same tokens as REST). Without ``session_factory`` only the two bootstrap tokens are known."""
    if not token:
        return None
    caller = bootstrap_caller(token, admin_token, viewer_token)
    if caller is None and session_factory is not None:
        caller = identify(session_factory, token, admin_token, viewer_token)
    return caller.role if caller is not None else None


def last_reading(session: Session, device_id: int, seq: int | None) -> LastReading | None:
    if seq is None:
        return None
    row = session.execute(select(Reading.seq, Reading.t, Reading.received_at)
                          .where(Reading.device_id == device_id, Reading.seq == seq)).first()
    # By name through _mapping: a Row's own ``.t`` is its tuple, not the column t.
    return LastReading(**row._mapping) if row is not None else None


def streaming_state(connections: int, last: LastReading | None, now: datetime, silent_after_seconds: float) -> str:
    if last is None:
        return "connected" if connections else "never streamed"
    recent = (now - last.received_at).total_seconds() <= silent_after_seconds
    if recent:
        return "streaming"
    return "connected" if connections else "silent"


def fleet(session: Session, hub: IngestHub, learners: LearnerPool, settings: Settings,
          now: datetime) -> list[FleetDevice]:
    """Every device with its state, learning progress, newest reading, baseline and open alerts."""
    devices = session.scalars(select(Device).order_by(Device.id)).all()
    open_alerts = open_alerts_by_device(session)
    summaries = []
    for device in devices:
        status = device_status(session, device.id, hub, learners)
        last = last_reading(session, device.id, status.last_stored_seq)
        summaries.append(FleetDevice(
            id=device.id, name=device.name, sensor_spec_name=device.sensor_spec_name,
            n_sensors=len(device.sensors), gamma=float(device.engine_profile["gamma"]),
            status=status, state=streaming_state(status.connections, last, now, settings.dashboard_silent_after_seconds),
            last_reading=last, baseline=baseline_state(learners, device),
            open_alerts=open_alerts.get(device.id, SeverityCounts()),
        ))
    return summaries


def new_predictions(session: Session, device: Device, sensor: str, after_seq: int | None) -> PredictionsPage:
    """The chosen sensor's readings and predictions after ``after_seq`` (the same shape as REST)."""
    return monitoring.predictions_page(session, device, [sensor], None, None, after_seq, PREDICTIONS_PER_PUSH)


def new_snapshots(session: Session, device_id: int, after_id: int | None) -> list[SnapshotSummary]:
    query = select(StepSizeSnapshot.id, StepSizeSnapshot.step, StepSizeSnapshot.seq, StepSizeSnapshot.t,
                   StepSizeSnapshot.created_at).where(StepSizeSnapshot.device_id == device_id)
    if after_id is not None:
        query = query.where(StepSizeSnapshot.id > after_id)
    return [SnapshotSummary(**row._mapping) for row in session.execute(query.order_by(StepSizeSnapshot.id))]


def newest_snapshot_id(session: Session, device_id: int) -> int | None:
    return session.scalar(select(StepSizeSnapshot.id).where(StepSizeSnapshot.device_id == device_id)
                          .order_by(StepSizeSnapshot.id.desc()).limit(1))


# ------------------------------------------------------------ alerts and detection
def open_alerts_by_device(session: Session) -> dict[int, SeverityCounts]:
    """Open (pending or firing) alerts per device and severity."""
    counts: dict[int, SeverityCounts] = {}
    rows = session.execute(select(Alert.device_id, Alert.severity, func.count())
                           .where(Alert.state.in_(OPEN_STATES)).group_by(Alert.device_id, Alert.severity))
    for device_id, severity, n in rows:
        setattr(counts.setdefault(device_id, SeverityCounts()), severity, n)
    return counts


def alerts_changed_since(session: Session, since: datetime) -> list[AlertRead]:
    """Alerts that opened, fired, resolved or were acknowledged at or after ``since`` (wall clock),
    and every open one."""
    changed = or_(Alert.state.in_(OPEN_STATES), Alert.started_at >= since, Alert.fired_at >= since,
                  Alert.resolved_at >= since, Alert.acknowledged_at >= since)
    alerts = [AlertRead.model_validate(alert) for alert in session.scalars(select(Alert).where(changed).order_by(Alert.id))]
    return mark_silenced(session, alerts)  # silenced, silenced_by: against the silences active now


def alert_fingerprint(alert: AlertRead) -> tuple:
    """What the dashboard shows changing about an alert (its statistic moves every evaluation:
    pushing that would be a push per alert per second for nothing)."""
    return (alert.state, alert.severity, alert.acknowledged_at, alert.acknowledged_by, alert.resolved_t,
            tuple(alert.silenced_by))


def baseline_state(learners: LearnerPool, device: Device) -> BaselineStatus:
    """The detector's baseline status: state (warming up, active, unavailable), version, steps,
    capture_at_step, and each detector's calibration (from the device's learner, when it runs here)."""
    status = learning.baseline_status(learners, device.id)
    learner = learners.get(device.id)
    if status.detectors is None and learner is not None and hasattr(learner, "detector_status"):
        status.detectors = learner.detector_status()
    return status


def new_divergence(session: Session, device: Device, sensor: str | None, after_step: int | None) -> DivergencePage:
    """The divergence statistic of the snapshots after step ``after_step`` (if None: the newest
    DIVERGENCE_PER_PUSH), with the chosen sensor's own signed statistic; the REST
    ``DivergencePage`` shape."""
    start = None
    if after_step is not None:
        # The newest snapshot at or before the cursor (after a restart the cursor's own snapshot
        # may be deleted until the learner's replay writes it again).
        start = session.scalar(select(func.max(StepSizeSnapshot.t)).where(StepSizeSnapshot.device_id == device.id,
                                                                          StepSizeSnapshot.step <= after_step))
    page = monitoring.divergence_page(session, device, [sensor] if sensor else None, start, None,
                                      DIVERGENCE_PER_PUSH, newest=after_step is None)
    keep = [i for i, step in enumerate(page.step) if after_step is None or step > after_step]
    if len(keep) == len(page.step):
        return page

    def pick(values: list) -> list:
        return [values[i] for i in keep]

    return page.model_copy(update={
        "step": pick(page.step), "t": pick(page.t), "statistic": pick(page.statistic),
        "threshold": pick(page.threshold), "baseline_version": pick(page.baseline_version),
        "sensors": [series.model_copy(update={"statistic": pick(series.statistic)}) for series in page.sensors]})
