from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import HTTPException, status
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.devices.models import Device
from app.devices.schemas import DeviceCreate, DeviceCreated, DeviceRead, DeviceStatus, EngineProfile
from app.devices.specs import BUILTIN_SENSOR_SPECS
from app.ingest.models import Reading
from app.security import new_token, token_sha256, tokens_equal

if TYPE_CHECKING:  # the runtime imports the services
    from app.runtime import Runtime


def get_device(session: Session, device_id: int) -> Device:
    device = session.get(Device, device_id)
    if device is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no device with id {device_id}")
    return device


def last_stored_seq(session: Session, runtime: Runtime, device_id: int) -> int | None:
    ingest = runtime.ingest.peek(device_id)
    if ingest is not None:
        return ingest.last_stored_seq
    return session.scalar(select(func.max(Reading.seq)).where(Reading.device_id == device_id))


def device_status(session: Session, runtime: Runtime, device_id: int) -> DeviceStatus:
    ingest = runtime.ingest.peek(device_id)
    learner = runtime.learners.get(device_id)
    last_stored = last_stored_seq(session, runtime, device_id)
    return DeviceStatus(
        connections=len(ingest.connections) if ingest is not None else 0,
        last_stored_seq=last_stored,
        learned_seq=learner.learned_seq if learner is not None else None,
        steps=learner.steps if learner is not None else 0,
        learner_state=learner.state if learner is not None else "stopped",
        learner_error=learner.error if learner is not None else None,
    )


def read_device(session: Session, runtime: Runtime, device: Device) -> DeviceRead:
    read = DeviceRead.model_validate(device)
    read.status = device_status(session, runtime, device.id)
    return read


def create_device(session: Session, runtime: Runtime, request: DeviceCreate) -> DeviceCreated:
    if request.sensors is not None:
        spec_name, sensors = "custom", [sensor.model_dump() for sensor in request.sensors]
    else:
        spec_name = request.sensor_spec or "mpl-v3"
        sensors = BUILTIN_SENSOR_SPECS[spec_name]()
    profile = EngineProfile.from_settings(runtime.settings)
    if request.engine is not None:
        profile = EngineProfile.model_validate(
            {**profile.model_dump(), **request.engine.model_dump(exclude_none=True)})
    token = new_token()
    device = Device(name=request.name, sensor_spec_name=spec_name, sensors=sensors,
                    engine_profile=profile.model_dump(), ingest_token_sha256=token_sha256(token))
    session.add(device)
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        raise HTTPException(status.HTTP_409_CONFLICT, detail=f"a device named {request.name!r} already exists")
    runtime.start_learner(device)
    return DeviceCreated(**read_device(session, runtime, device).model_dump(), ingest_token=token)


def list_devices(session: Session, runtime: Runtime) -> list[DeviceRead]:
    return [read_device(session, runtime, device) for device in session.scalars(select(Device).order_by(Device.id))]


def delete_device(session: Session, runtime: Runtime, device_id: int) -> None:
    device = get_device(session, device_id)
    runtime.learners.remove(device_id)
    session.delete(device)
    session.commit()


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
