"""The device registry: create, read, list and delete devices, and check ingest tokens.

Narrow dependencies: a session, the settings, and for a device's live status the ingest hub
(its open sockets, the top of its log) and the learner pool, each only as the few methods
read here (:class:`IngestHubView`, :class:`LearnerPoolView`); starting and stopping a learner
are callables. Nothing here imports the runtime, the hub or the pool.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.config import Settings
from app.devices.models import Device
from app.devices.schemas import DeviceCreate, DeviceCreated, DeviceRead, DeviceStatus
from app.devices.specs import BUILTIN_SENSOR_SPECS
from app.errors import Conflict, Invalid, NotFound
from app.security import new_token, token_sha256, tokens_equal
from engine.profile import EngineProfile, ProfileError, state_bytes


class IngestHubView(Protocol):
    """What device status reads from the ingest hub (``app.ingest.service.IngestHub``)."""

    def peek(self, device_id: int) -> Any:
        """The device's ingest state (``.connections``), or None if no socket opened it."""

    def last_stored_seq(self, session: Session, device_id: int) -> int | None:
        """The top of the device's readings log."""


class LearnerPoolView(Protocol):
    """What device status reads from the learner pool (``app.learning.pool.LearnerPool``); its
    ``settings.learners``, when it has them, says whether workers learn instead (external): the
    status is then read from what they stored (``app.learning.service.stored_learning``)."""

    def get(self, device_id: int) -> Any:
        """The device's learner (``.learned_seq``, ``.steps``, ``.state``, ``.error``), or None."""


def get_device(session: Session, device_id: int) -> Device:
    device = session.get(Device, device_id)
    if device is None:
        raise NotFound(f"no device with id {device_id}")
    return device


def device_status(session: Session, device_id: int, hub: IngestHubView, learners: LearnerPoolView) -> DeviceStatus:
    ingest = hub.peek(device_id)
    learner = learners.get(device_id)
    if learner is None and getattr(getattr(learners, "settings", None), "learners", None) == "external":
        # `hordewatch worker` processes learn: what they stored says how far (read here, not asked).
        from app.learning.service import stored_learning

        stored = stored_learning(session, device_id)
        return DeviceStatus(
            connections=len(ingest.connections) if ingest is not None else 0,
            last_stored_seq=hub.last_stored_seq(session, device_id), learned_seq=stored.learned_seq,
            steps=stored.steps, learner_state=stored.learner_state, learner_error=None, learned_by="worker",
            worker_id=stored.worker_id, lag_readings=stored.lag_readings)
    return DeviceStatus(
        connections=len(ingest.connections) if ingest is not None else 0,
        last_stored_seq=hub.last_stored_seq(session, device_id),
        learned_seq=learner.learned_seq if learner is not None else None,
        steps=learner.steps if learner is not None else 0,
        learner_state=learner.state if learner is not None else "stopped",
        learner_error=learner.error if learner is not None else None,
    )


def read_device(session: Session, device: Device, hub: IngestHubView, learners: LearnerPoolView) -> DeviceRead:
    read = DeviceRead.model_validate(device)
    read.status = device_status(session, device.id, hub, learners)
    return read


def list_devices(session: Session, hub: IngestHubView, learners: LearnerPoolView) -> list[DeviceRead]:
    return [read_device(session, device, hub, learners)
            for device in session.scalars(select(Device).order_by(Device.id))]


def device_profile(default: EngineProfile, overrides: dict[str, Any], n_sensors: int,
                   max_model_bytes: int) -> EngineProfile:
    """The engine profile of a new device: the server's default with the request's overrides.

    Raises :class:`engine.profile.ProfileError` naming the setting when the merged profile
    breaks a rule between settings (alpha against n_active) or its learner state for
    ``n_sensors`` sensors would exceed ``max_model_bytes`` (named ``prototypes``).
    """
    profile = default.with_overrides(**overrides)
    needed = state_bytes(profile, n_sensors)
    if needed > max_model_bytes:
        raise ProfileError("prototypes", f"{profile.prototypes} prototypes x {n_sensors} sensors need "
                           f"{needed / 2**30:.3g} GiB of learner state ({profile.learner}, {profile.dtype}), "
                           f"above the server's limit of {max_model_bytes / 2**30:.3g} GiB "
                           "(HORDEWATCH_MAX_MODEL_BYTES): use fewer prototypes or sensors")
    return profile


def _refused_engine(error: ProfileError, value: Any) -> Invalid:
    """A 422 in FastAPI's own shape (a list of errors) at ``body.engine.<field>``."""
    return Invalid([{"type": "value_error", "loc": ("body", "engine", error.field),
                                    "msg": f"engine.{error.field}: {error.reason}", "input": value}])


def create_device(session: Session, settings: Settings, request: DeviceCreate,
                  start_learner: Callable[[Device], None]) -> tuple[Device, str]:
    """Register a device and start its learner; the device and its ingest token (shown once).

    A request refused (its profile, or a duplicate name) changes nothing."""
    if request.sensors is not None:
        spec_name, sensors = "custom", [sensor.model_dump() for sensor in request.sensors]
    else:
        spec_name = request.sensor_spec or "mpl-v3"
        sensors = BUILTIN_SENSOR_SPECS[spec_name]()
    overrides = request.engine.model_dump(exclude_none=True) if request.engine is not None else {}
    try:
        profile = device_profile(settings.engine_profile(), overrides, len(sensors), settings.max_model_bytes)
    except ProfileError as error:
        raise _refused_engine(error, overrides.get(error.field)) from None
    token = new_token()
    device = Device(name=request.name, sensor_spec_name=spec_name, sensors=sensors,
                    engine_profile=profile.to_dict(), ingest_token_sha256=token_sha256(token))
    session.add(device)
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        raise Conflict(f"a device named {request.name!r} already exists")
    start_learner(device)
    return device, token


def created_device(session: Session, device: Device, token: str, hub: IngestHubView,
                   learners: LearnerPoolView) -> DeviceCreated:
    return DeviceCreated(**read_device(session, device, hub, learners).model_dump(), ingest_token=token)


def delete_device(session: Session, device_id: int, stop_learner: Callable[[int], None]) -> None:
    device = get_device(session, device_id)
    stop_learner(device_id)
    session.delete(device)
    session.commit()


def rotate_ingest_token(session: Session, device_id: int) -> str:
    """A new ingest token for the device (shown once); the old one opens nothing from now on.
    The device's readings, model and alerts are untouched."""
    if not 0 < device_id <= 2**31 - 1:  # a 32-bit id column: a larger id names nothing
        raise NotFound(f"no device with id {device_id}")
    device = get_device(session, device_id)
    token = new_token()
    device.ingest_token_sha256 = token_sha256(token)
    session.commit()
    return token


def device_for_token(session: Session, device_id: int, token: str | None) -> tuple[Device | None, int, str]:
    """The device an ingest token opens, or why not: (device, HTTP status, detail)."""
    if not token:
        return None, 401, "missing device token: send 'Authorization: Bearer <token>' or '?token=<token>'"
    device = session.get(Device, device_id)
    digest = token_sha256(token)
    if device is not None and tokens_equal(digest, device.ingest_token_sha256):
        return device, 200, ""
    owner = session.scalar(select(Device.id).where(Device.ingest_token_sha256 == digest))
    if owner is not None:
        return None, 403, f"this token belongs to another device, not to device {device_id}"
    if device is None:
        return None, 404, f"no device with id {device_id}"
    return None, 401, "invalid device token"
