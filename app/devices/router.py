from __future__ import annotations

import anyio.from_thread
from fastapi import APIRouter, HTTPException, status
from pydantic import BaseModel, Field

from app.deps import AdminDep, IngestHubDep, LearnersDep, ReaderDep, RuntimeDep, SessionDep, SettingsDep
from app.devices import service
from app.devices.schemas import DeviceCreate, DeviceCreated, DeviceRead, SensorSchema
from app.devices.specs import BUILTIN_SENSOR_SPECS

router = APIRouter(tags=["devices"])


@router.post("/api/devices", status_code=status.HTTP_201_CREATED, dependencies=[AdminDep])
def create_device(request: DeviceCreate, session: SessionDep, settings: SettingsDep, runtime: RuntimeDep,
                  hub: IngestHubDep, learners: LearnersDep) -> DeviceCreated:
    """Register a device. The response holds its ingest token, shown this once only.

    The engine profile is the server's (HORDEWATCH_ENGINE_*) with `engine`'s overrides; a
    profile outside the engine's bounds, or whose learner state would exceed
    HORDEWATCH_MAX_MODEL_BYTES, is a 422 naming the setting (e.g. `engine.alpha`)."""
    device, token = service.create_device(session, settings, request, runtime.start_learner)
    return service.created_device(session, device, token, hub, learners)


@router.get("/api/devices", dependencies=[ReaderDep])
def list_devices(session: SessionDep, hub: IngestHubDep, learners: LearnersDep) -> list[DeviceRead]:
    return service.list_devices(session, hub, learners)


@router.get("/api/devices/{device_id}", dependencies=[ReaderDep])
def get_device(device_id: int, session: SessionDep, hub: IngestHubDep, learners: LearnersDep) -> DeviceRead:
    return service.read_device(session, service.get_device(session, device_id), hub, learners)


@router.delete("/api/devices/{device_id}", status_code=status.HTTP_204_NO_CONTENT, dependencies=[AdminDep])
def delete_device(device_id: int, session: SessionDep, hub: IngestHubDep, learners: LearnersDep) -> None:
    """Delete a device with its readings, model, predictions and histograms; close its sockets."""
    service.delete_device(session, device_id, learners.remove)
    anyio.from_thread.run(hub.forget, device_id, "device deleted")


async def _close_sockets(hub: IngestHubDep, device_id: int, reason: str) -> None:
    """Close the device's open ingest sockets with 4401 (their token is no longer valid)."""
    state = hub.peek(device_id)
    for websocket in list(state.connections) if state is not None else []:
        try:
            await websocket.close(code=4401, reason=reason)
        except Exception:  # already closing
            pass


class IngestTokenRotated(BaseModel):
    # Here, not in app/devices/schemas.py, only because that file has another owner this session.
    ingest_token: str = Field(description="The device's new ingest token, shown this once only.")


@router.post("/api/devices/{device_id}/ingest-token", dependencies=[AdminDep])
def rotate_ingest_token(device_id: int, session: SessionDep, hub: IngestHubDep) -> IngestTokenRotated:
    """Give the device a new ingest token (a lost or leaked one): the old token is refused from
    now on (sockets open with it are closed, 4401) and its readings, model and alerts are kept."""
    token = service.rotate_ingest_token(session, device_id)
    anyio.from_thread.run(_close_sockets, hub, device_id, "ingest token rotated: connect with the new token")
    return IngestTokenRotated(ingest_token=token)


@router.get("/api/sensor-specs/{spec_name}", tags=["devices"], dependencies=[ReaderDep])
def get_sensor_spec(spec_name: str) -> list[SensorSchema]:
    """A built-in sensor spec, e.g. mpl-v3 (the simulated Modular Prosthetic Limb)."""
    if spec_name not in BUILTIN_SENSOR_SPECS:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"no built-in sensor spec {spec_name!r}; there are {sorted(BUILTIN_SENSOR_SPECS)}")
    return [SensorSchema(**sensor) for sensor in BUILTIN_SENSOR_SPECS[spec_name]()]
