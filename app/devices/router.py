from __future__ import annotations

import anyio.from_thread
from fastapi import APIRouter, HTTPException, status

from app.deps import AdminDep, ReaderDep, RuntimeDep, SessionDep
from app.devices import service
from app.devices.schemas import DeviceCreate, DeviceCreated, DeviceRead, SensorSpec
from app.devices.specs import BUILTIN_SENSOR_SPECS

router = APIRouter(tags=["devices"])


@router.post("/api/devices", status_code=status.HTTP_201_CREATED, dependencies=[AdminDep])
def create_device(request: DeviceCreate, session: SessionDep, runtime: RuntimeDep) -> DeviceCreated:
    """Register a device. The response holds its ingest token, shown this once only."""
    return service.create_device(session, runtime, request)


@router.get("/api/devices", dependencies=[ReaderDep])
def list_devices(session: SessionDep, runtime: RuntimeDep) -> list[DeviceRead]:
    return service.list_devices(session, runtime)


@router.get("/api/devices/{device_id}", dependencies=[ReaderDep])
def get_device(device_id: int, session: SessionDep, runtime: RuntimeDep) -> DeviceRead:
    return service.read_device(session, runtime, service.get_device(session, device_id))


@router.delete("/api/devices/{device_id}", status_code=status.HTTP_204_NO_CONTENT, dependencies=[AdminDep])
def delete_device(device_id: int, session: SessionDep, runtime: RuntimeDep) -> None:
    """Delete a device with its readings, model, predictions and histograms; close its sockets."""
    service.delete_device(session, runtime, device_id)
    anyio.from_thread.run(runtime.ingest.forget, device_id, "device deleted")


@router.get("/api/sensor-specs/{spec_name}", tags=["devices"], dependencies=[ReaderDep])
def get_sensor_spec(spec_name: str) -> list[SensorSpec]:
    """A built-in sensor spec, e.g. mpl-v3 (the simulated Modular Prosthetic Limb)."""
    if spec_name not in BUILTIN_SENSOR_SPECS:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"no built-in sensor spec {spec_name!r}; there are {sorted(BUILTIN_SENSOR_SPECS)}")
    return [SensorSpec(**sensor) for sensor in BUILTIN_SENSOR_SPECS[spec_name]()]
