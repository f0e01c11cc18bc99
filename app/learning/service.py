"""The learning domain's REST services: model state, checkpoints, baseline status and requests.

Narrow dependencies: the learner pool, the ingest hub (for the top of the log) and a session.

With HORDEWATCH_LEARNERS=external the server holds no learner: reads (the model, device
status, baseline status) answer from what the workers stored (:func:`stored_learning`), with
``learned_by`` "worker"; requests that need the live learner (a checkpoint now, a baseline
capture or reset) become ``learner_requests`` rows that the worker holding the device's lease
runs on its learner (:func:`ask_worker`): the same learner methods, the same answer
(:func:`ask_learner`, :func:`learner_answer`, run by the worker), the same 409s; a request no
worker took in ``HORDEWATCH_REQUEST_TAKE_SECONDS`` is withdrawn (503), one taken and not finished in
:data:`REQUEST_TIMEOUT_SECONDS` answers 504.
"""

from __future__ import annotations

import concurrent.futures
import logging
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.database import utc_now
from app.devices.models import Device
from app.errors import Conflict, NotFound, TimedOut, Unavailable
from app.fleet import service as fleet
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

log = logging.getLogger("hordewatch.learning")

#: How long a REST request waits for its learner to serve it; with external workers, for a
#: request a worker took, counted from when it was asked.
REQUEST_TIMEOUT_SECONDS = 120
#: How often a server waiting for a worker reads its request's row.
REQUEST_POLL_SECONDS = 0.1


def external(learners: LearnerPool) -> bool:
    """Whether `hordewatch worker` processes learn (HORDEWATCH_LEARNERS=external): this server has no learners."""
    return getattr(getattr(learners, "settings", None), "learners", None) == "external"


def running_learner(learners: LearnerPool, device_id: int) -> DeviceLearner:
    learner = learners.get(device_id)
    if learner is None or learner.monitor is None:
        raise Conflict(f"the learner of device {device_id} is not running yet")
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
    return on_learner(learners, device.id, "checkpoint")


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


# ------------------------------------------------------------------ requests to the live learner
# action (a fleet.models.REQUEST_ACTIONS name) -> what its failure's 409 says before the error.
_FAILED = {"checkpoint": "checkpoint failed", "capture_baseline": "capture baseline failed",
           "reset_baseline": "reset baseline failed"}
_ASKED = {"checkpoint": "a checkpoint on request", "capture_baseline": "a baseline capture",
          "reset_baseline": "a baseline reset"}


def ask_learner(learners: LearnerPool, device_id: int, action: str) -> tuple[DeviceLearner, concurrent.futures.Future]:
    """Hand ``action`` to the device's running learner (it runs on the learner's thread, between
    chunks); the 409 if the learner is not running. The server's own learners and a worker's alike."""
    learner = running_learner(learners, device_id)
    if action == "checkpoint":
        return learner, learner.request_checkpoint()
    return learner, learner.request(getattr(learner, action))  # capture_baseline, reset_baseline


def learner_answer(learners: LearnerPool, device_id: int, action: str, future: concurrent.futures.Future):
    """What the learner's answer makes of the response: the new checkpoint (CheckpointRead), the
    captured baseline's version, or the baseline status after a reset; its error as the 409."""
    try:
        value = future.result(timeout=REQUEST_TIMEOUT_SECONDS)
    except BaselineUnavailable as error:
        raise Conflict(str(error))
    except Exception as error:
        raise Conflict(f"{_FAILED[action]}: {error}")
    if action == "checkpoint":
        return CheckpointRead(**vars(value))
    if action == "reset_baseline":
        return baseline_status(learners, device_id)
    return value


def encode_answer(action: str, answer) -> dict:
    """:func:`learner_answer`'s value as a request row's ``result`` (JSON)."""
    return {"version": answer} if action == "capture_baseline" else answer.model_dump(mode="json")


def _decode_answer(action: str, result: dict):
    if action == "checkpoint":
        return CheckpointRead.model_validate(result)
    if action == "reset_baseline":
        return BaselineStatus.model_validate(result)
    return result["version"]


def on_learner(learners: LearnerPool, device_id: int, action: str):
    """Run ``action`` on the device's live learner, this server's or (external) a worker's."""
    if external(learners):
        return _decode_answer(action, ask_worker(learners.session_factory, device_id, action,
                                                   learners.settings.request_take_seconds))
    _learner, future = ask_learner(learners, device_id, action)
    return learner_answer(learners, device_id, action, future)


def _no_device(device_id: int) -> NotFound:
    return NotFound(f"no device with id {device_id}")


def ask_worker(session_factory: sessionmaker[Session], device_id: int, action: str,
               take_seconds: float) -> dict[str, Any]:
    """Hand ``action`` to the worker holding the device's lease (HORDEWATCH_LEARNERS=external)
    through a ``learner_requests`` row, and wait for its answer (the row's ``result``).

    Its error is the 409 the server's own learner would have given; a device deleted meanwhile
    (its request goes with it) is a 404; a request no worker took in ``take_seconds`` (HORDEWATCH_REQUEST_TAKE_SECONDS)
    is withdrawn (a conditional ``UPDATE`` to expired: no worker takes it later) and answers 503;
    one a worker took and did not finish by :data:`REQUEST_TIMEOUT_SECONDS` answers 504 (it may
    still complete)."""
    try:
        with session_factory() as session:
            request_id = fleet.add_request(session, device_id, action, database_now(session), take_seconds)
            session.commit()
    except IntegrityError:  # the device was deleted since the route found it
        raise _no_device(device_id) from None
    asked = time.monotonic()
    taken_by = None
    while True:
        time.sleep(REQUEST_POLL_SECONDS)
        with session_factory() as session:
            outcome = fleet.request_outcome(session, request_id)
        waited = time.monotonic() - asked
        if outcome is None:
            raise _no_device(device_id)
        if outcome.state == "done":
            return outcome.result
        if outcome.state == "failed":
            raise Conflict(outcome.error)
        if outcome.state == "running":
            taken_by = outcome.worker_id
            if waited >= REQUEST_TIMEOUT_SECONDS:
                log.warning("device %s: worker %s did not finish request %s (%s) in %s s", device_id, taken_by,
                            request_id, action, REQUEST_TIMEOUT_SECONDS)
                raise TimedOut(
                    f"device {device_id}: worker {taken_by} took {_ASKED[action]} but did not finish it within "
                    f"{REQUEST_TIMEOUT_SECONDS} s of the request; it may still complete (GET "
                    f".../checkpoints and .../baseline-status show what the workers stored)")
        elif outcome.state == "expired" or (outcome.state == "pending" and waited >= take_seconds):
            with session_factory() as session:
                withdrawn = (fleet.expire_request(session, request_id, database_now(session))
                             or outcome.state == "expired")
                holder = _lease_holder(session, device_id)
                session.commit()
            if withdrawn:
                log.warning("device %s: no worker took request %s (%s) in %s s: %s", device_id, request_id, action,
                            take_seconds, holder)
                raise Unavailable(
                    f"device {device_id}: no worker took {_ASKED[action]} within {take_seconds:g} s, so it "
                    f"was withdrawn and will not run; {holder}")
            # else a worker took it at the last moment (or the device went): read it again


def _lease_holder(session: Session, device_id: int) -> str:
    """Who holds the device's lease, for a 503's detail."""
    now = database_now(session)
    lease = session.execute(select(Lease.owner, Lease.epoch, Lease.expires_at)
                            .where(Lease.device_id == device_id)).first()
    live = fleet.live_workers(session, now)
    workers = f"{live} live worker{'' if live == 1 else 's'}"
    if lease is None or lease.owner is None:
        return f"no worker holds the device's lease ({workers})"
    if lease.expires_at is None or lease.expires_at < now:
        return (f"no worker holds the device's lease: worker {lease.owner}'s expired at "
                f"{lease.expires_at.isoformat() if lease.expires_at else 'an unknown time'} ({workers})")
    return (f"worker {lease.owner} holds the device's lease (epoch {lease.epoch}) but its learner did not take the "
            f"request (still restoring, or the worker is stalled; {workers})")


def capture_baseline(session: Session, learners: LearnerPool, device: Device) -> BaselineRead:
    version = on_learner(learners, device.id, "capture_baseline")
    return monitoring.active_baseline(session, device, version)


def reset_baseline(learners: LearnerPool, device: Device) -> BaselineStatus:
    return on_learner(learners, device.id, "reset_baseline")
