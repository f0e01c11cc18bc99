"""The learning domain's REST services: model state, checkpoints, baseline status and requests.

Narrow dependencies: the learner pool, the ingest hub (for the top of the log) and a session.
"""

from __future__ import annotations

from fastapi import HTTPException, status
from sqlalchemy.orm import Session

from app.devices.models import Device
from app.ingest.service import IngestHub
from app.learning import checkpoints
from app.learning.learner import BaselineUnavailable, DeviceLearner
from app.learning.pool import LearnerPool
from app.learning.schemas import CheckpointRead, ModelState
from app.monitoring import service as monitoring
from app.monitoring.schemas import BaselineRead, BaselineStatus

#: How long a REST request waits for its learner to serve it.
REQUEST_TIMEOUT_SECONDS = 120


def running_learner(learners: LearnerPool, device_id: int) -> DeviceLearner:
    learner = learners.get(device_id)
    if learner is None and learners.settings.learners == "external":
        raise HTTPException(status.HTTP_409_CONFLICT, detail=f"device {device_id} is learned by a `hordewatch worker` "
                            "(HORDEWATCH_LEARNERS=external): this server holds no learner to ask")
    if learner is None or learner.monitor is None:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=f"the learner of device {device_id} is not running yet")
    return learner


def model_state(session: Session, learners: LearnerPool, hub: IngestHub, device: Device) -> ModelState:
    learner = running_learner(learners, device.id)
    snapshot = learner.snapshot()
    return ModelState(device_id=device.id, learned_seq=snapshot.learned_seq,
                      last_stored_seq=hub.last_stored_seq(session, device.id),
                      steps=snapshot.steps, state_sha256=snapshot.state_sha256, learner_state=learner.state,
                      missing_by_sensor=snapshot.missing_by_sensor, skipped_readings=snapshot.skipped_readings,
                      gaps=snapshot.gaps, max_gap_seconds=snapshot.max_gap_s,
                      sample_period_seconds=snapshot.sample_period_s, gap_limit_seconds=snapshot.gap_limit_s)


def checkpoint_now(learners: LearnerPool, device: Device) -> CheckpointRead:
    try:
        info = running_learner(learners, device.id).request_checkpoint().result(timeout=REQUEST_TIMEOUT_SECONDS)
    except HTTPException:
        raise
    except Exception as error:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=f"checkpoint failed: {error}")
    return CheckpointRead(**vars(info))


def list_checkpoints(session: Session, device: Device) -> list[CheckpointRead]:
    return checkpoints.list_checkpoints(session, device.id)


def baseline_status(learners: LearnerPool, device_id: int) -> BaselineStatus:
    learner = learners.get(device_id)
    policy = learner.policy if learner is not None else None
    if policy is None:
        return BaselineStatus(device_id=device_id, state="unavailable", version=None, steps=0, capture_at_step=None)
    return BaselineStatus(device_id=device_id, state="active" if policy.baseline_version else "warming up",
                          version=policy.baseline_version, steps=learner.steps,
                          capture_at_step=policy.steps_to_baseline)


def _on_learner(learners: LearnerPool, device_id: int, action_name: str):
    learner = running_learner(learners, device_id)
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
