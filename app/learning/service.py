"""The learning domain's REST services: model state, checkpoints, baseline status and requests.

Narrow dependencies: the learner pool, the ingest hub (for the top of the log) and a session.

With HORDEWATCH_LEARNERS=external the server holds no learner: reads (the model, device
status, baseline status) answer from what the workers stored (:func:`stored_learning`), with
``learned_by`` "worker"; requests that need the live learner (a checkpoint now, a baseline
capture or reset) answer 409 saying so.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone

from fastapi import HTTPException, status
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.database import utc_now
from app.devices.models import Device
from app.fleet.models import Lease
from app.fleet.service import database_now
from app.ingest.models import Reading
from app.ingest.service import IngestHub
from app.learning import checkpoints
from app.learning.models import Checkpoint
from app.learning.learner import BaselineUnavailable, DeviceLearner
from app.learning.pool import LearnerPool
from app.learning.schemas import CheckpointRead, ModelState
from app.monitoring import service as monitoring
from app.monitoring.models import Baseline, Prediction, StepSizeSnapshot
from app.monitoring.schemas import BaselineRead, BaselineStatus

#: How long a REST request waits for its learner to serve it.
REQUEST_TIMEOUT_SECONDS = 120


def external(learners: LearnerPool) -> bool:
    """Whether `hordewatch worker` processes learn (HORDEWATCH_LEARNERS=external): this server has no learners."""
    return getattr(getattr(learners, "settings", None), "learners", None) == "external"


def running_learner(learners: LearnerPool, device_id: int, action: str = "this request") -> DeviceLearner:
    learner = learners.get(device_id)
    if learner is None and external(learners):
        raise HTTPException(status.HTTP_409_CONFLICT, detail=(
            f"{action} needs device {device_id}'s live learner, and a `hordewatch worker` learns it "
            "(HORDEWATCH_LEARNERS=external): this server holds no learner to ask. Reads (GET .../model, "
            ".../checkpoints, .../baseline-status) answer from what the workers stored."))
    if learner is None or learner.monitor is None:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=f"the learner of device {device_id} is not running yet")
    return learner


@dataclass
class StoredLearning:
    """What the workers stored of a device's learning (HORDEWATCH_LEARNERS=external), read without a learner."""

    learned_seq: int | None
    checkpoint: CheckpointRead | None
    lag_readings: int
    lag_seconds: float
    worker_id: str | None  # the lease's owner while the lease is live
    lease_epoch: int | None
    lease_expires_at: datetime | None
    steps: int

    @property
    def learner_state(self) -> str:
        return "learning" if self.worker_id is not None else "unassigned"


def stored_learning(session: Session, device_id: int) -> StoredLearning:
    """The device's learning as stored: the highest seq its checkpoints, predictions and step-size
    snapshots cover, its newest checkpoint, the readings above that seq (the lag) and its lease."""
    newest = session.execute(
        select(Checkpoint.id, Checkpoint.seq, Checkpoint.steps, Checkpoint.state_sha256, Checkpoint.created_at,
               Checkpoint.kind, Checkpoint.base_id, func.length(Checkpoint.state).label("size_bytes"))
        .where(Checkpoint.device_id == device_id).order_by(Checkpoint.seq.desc(), Checkpoint.id.desc()).limit(1)
    ).first()
    checkpoint = CheckpointRead(**newest._mapping) if newest is not None else None
    covered = [checkpoint.seq if checkpoint is not None else -1,
               session.scalar(select(func.max(Prediction.seq)).where(Prediction.device_id == device_id)),
               session.scalar(select(StepSizeSnapshot.seq).where(StepSizeSnapshot.device_id == device_id)
                              .order_by(StepSizeSnapshot.step.desc()).limit(1))]
    top = max(seq for seq in covered if seq is not None)
    learned_seq = top if top >= 0 else None
    lag_readings, oldest = session.execute(
        select(func.count(), func.min(Reading.received_at)).where(Reading.device_id == device_id, Reading.seq > top)
    ).one()
    if isinstance(oldest, str):  # SQLite's func.min gives the stored text, not the column's type
        oldest = datetime.fromisoformat(oldest)
    if oldest is not None and oldest.tzinfo is None:
        oldest = oldest.replace(tzinfo=timezone.utc)
    lag_seconds = max(0.0, (utc_now() - oldest).total_seconds()) if oldest is not None else 0.0
    lease = session.execute(select(Lease.owner, Lease.epoch, Lease.expires_at)
                            .where(Lease.device_id == device_id)).first()
    live = (lease is not None and lease.owner is not None and lease.expires_at is not None
            and lease.expires_at >= database_now(session))
    return StoredLearning(learned_seq=learned_seq, checkpoint=checkpoint, lag_readings=int(lag_readings),
                          lag_seconds=lag_seconds, worker_id=lease.owner if live else None,
                          lease_epoch=lease.epoch if lease is not None else None,
                          lease_expires_at=lease.expires_at if live else None,
                          steps=checkpoint.steps if checkpoint is not None else 0)


def stored_model_state(session: Session, hub: IngestHub, device: Device) -> ModelState:
    stored = stored_learning(session, device.id)
    checkpoint = stored.checkpoint
    return ModelState(device_id=device.id, learned_by="worker", learned_seq=stored.learned_seq,
                      last_stored_seq=hub.last_stored_seq(session, device.id), steps=stored.steps,
                      state_sha256=checkpoint.state_sha256 if checkpoint is not None else None,
                      state_seq=checkpoint.seq if checkpoint is not None else None,
                      learner_state=stored.learner_state, lag_readings=stored.lag_readings,
                      lag_seconds=stored.lag_seconds, worker_id=stored.worker_id, lease_epoch=stored.lease_epoch,
                      lease_expires_at=stored.lease_expires_at, checkpoint=checkpoint,
                      missing_by_sensor=None, skipped_readings=None, gaps=None,
                      max_gap_seconds=None, sample_period_seconds=None, gap_limit_seconds=None)


def model_state(session: Session, learners: LearnerPool, hub: IngestHub, device: Device) -> ModelState:
    if learners.get(device.id) is None and external(learners):
        return stored_model_state(session, hub, device)
    learner = running_learner(learners, device.id)
    snapshot = learner.snapshot()
    return ModelState(device_id=device.id, learned_seq=snapshot.learned_seq,
                      last_stored_seq=hub.last_stored_seq(session, device.id), state_seq=snapshot.learned_seq,
                      steps=snapshot.steps, state_sha256=snapshot.state_sha256, learner_state=learner.state,
                      missing_by_sensor=snapshot.missing_by_sensor, skipped_readings=snapshot.skipped_readings,
                      gaps=snapshot.gaps, max_gap_seconds=snapshot.max_gap_s,
                      sample_period_seconds=snapshot.sample_period_s, gap_limit_seconds=snapshot.gap_limit_s)


def checkpoint_now(learners: LearnerPool, device: Device) -> CheckpointRead:
    try:
        info = running_learner(learners, device.id, "a checkpoint on request").request_checkpoint().result(
            timeout=REQUEST_TIMEOUT_SECONDS)
    except HTTPException:
        raise
    except Exception as error:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=f"checkpoint failed: {error}")
    return CheckpointRead(**vars(info))


def list_checkpoints(session: Session, device: Device) -> list[CheckpointRead]:
    return checkpoints.list_checkpoints(session, device.id)


def baseline_status(learners: LearnerPool, device_id: int) -> BaselineStatus:
    learner = learners.get(device_id)
    if learner is None and external(learners):
        return stored_baseline_status(learners, device_id)
    policy = learner.policy if learner is not None else None
    if policy is None:
        return BaselineStatus(device_id=device_id, state="unavailable", version=None, steps=0, capture_at_step=None)
    return BaselineStatus(device_id=device_id, state="active" if policy.baseline_version else "warming up",
                          version=policy.baseline_version, steps=learner.steps,
                          capture_at_step=policy.steps_to_baseline, detectors=learner.detector_status())


def stored_baseline_status(learners: LearnerPool, device_id: int) -> BaselineStatus:
    """From what the workers stored: the active baseline's version, the steps of the newest
    checkpoint; when the next automatic capture comes only the learner knows (null)."""
    with learners.session_factory() as session:
        version = session.scalar(select(Baseline.version).where(Baseline.device_id == device_id,
                                                                Baseline.retired_at.is_(None))
                                 .order_by(Baseline.version.desc()).limit(1))
        steps = session.scalar(select(Checkpoint.steps).where(Checkpoint.device_id == device_id)
                               .order_by(Checkpoint.seq.desc(), Checkpoint.id.desc()).limit(1))
    return BaselineStatus(device_id=device_id, state="active" if version else "warming up", version=version,
                          steps=steps or 0, capture_at_step=None)


def _on_learner(learners: LearnerPool, device_id: int, action_name: str):
    learner = running_learner(learners, device_id, f"a baseline {action_name.split('_')[0]}")
    try:
        return learner.request(getattr(learner, action_name)).result(timeout=REQUEST_TIMEOUT_SECONDS)
    except BaselineUnavailable as error:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(error))
    except Exception as error:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=f"{action_name.replace('_', ' ')} failed: {error}")


def capture_baseline(session: Session, learners: LearnerPool, device: Device) -> BaselineRead:
    version = _on_learner(learners, device.id, "capture_baseline")
    return monitoring.active_baseline(session, device, version)


def reset_baseline(learners: LearnerPool, device: Device) -> BaselineStatus:
    _on_learner(learners, device.id, "reset_baseline")
    return baseline_status(learners, device.id)
