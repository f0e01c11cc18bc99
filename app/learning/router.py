"""The learning routes: model state, checkpoints, baseline status and baseline requests.

Their URLs, shapes, auth and OpenAPI tags are those they had under ingest and monitoring.
"""

from __future__ import annotations

from fastapi import APIRouter, status

from app.deps import AdminDep, IngestHubDep, LearnersDep, ReaderDep, SessionDep
from app.devices.service import get_device
from app.learning import service
from app.learning.schemas import CheckpointRead, ModelState
from app.monitoring.schemas import BaselineRead, BaselineStatus

router = APIRouter()


@router.get("/api/devices/{device_id}/model", tags=["ingest"], dependencies=[ReaderDep])
def get_model_state(device_id: int, session: SessionDep, learners: LearnersDep, hub: IngestHubDep) -> ModelState:
    """Where the device's Horde is, with a digest of its whole state (for bit-identity checks)."""
    return service.model_state(session, learners, hub, get_device(session, device_id))


@router.post("/api/devices/{device_id}/checkpoints", status_code=status.HTTP_201_CREATED, tags=["ingest"],
             dependencies=[AdminDep])
def create_checkpoint(device_id: int, session: SessionDep, learners: LearnersDep) -> CheckpointRead:
    """Checkpoint the device's Horde now, at the last reading it has learned."""
    return service.checkpoint_now(learners, get_device(session, device_id))


@router.get("/api/devices/{device_id}/checkpoints", tags=["ingest"], dependencies=[ReaderDep])
def list_checkpoints(device_id: int, session: SessionDep) -> list[CheckpointRead]:
    """The device's kept checkpoints, newest first (metadata, not the state): each one's kind (full,
    or a delta of the rows changed since its base_id), size in bytes, seq and digest."""
    return service.list_checkpoints(session, get_device(session, device_id))


@router.get("/api/devices/{device_id}/baseline-status", tags=["monitoring"], dependencies=[ReaderDep])
def get_baseline_status(device_id: int, session: SessionDep, learners: LearnersDep) -> BaselineStatus:
    """Whether the device has a baseline, and when the next automatic one is captured."""
    return service.baseline_status(learners, get_device(session, device_id).id)


@router.post("/api/devices/{device_id}/baseline", status_code=201, tags=["monitoring"],
             dependencies=[ReaderDep, AdminDep])
def capture_baseline(device_id: int, session: SessionDep, learners: LearnersDep) -> BaselineRead:
    """Capture a new baseline now, from the step-size snapshots of the last baseline span (admin)."""
    return service.capture_baseline(session, learners, get_device(session, device_id))


@router.delete("/api/devices/{device_id}/baseline", tags=["monitoring"], dependencies=[ReaderDep, AdminDep])
def reset_baseline(device_id: int, session: SessionDep, learners: LearnersDep) -> BaselineStatus:
    """Retire the baseline; a new one is captured automatically one baseline span from now (admin)."""
    return service.reset_baseline(learners, get_device(session, device_id))
