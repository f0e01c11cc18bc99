"""What the dashboard's live feed (/ws/dashboard) sends, besides the REST shapes it reuses."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field

from app.alerts.schemas import SeverityCounts
from app.devices.schemas import DeviceStatus
from app.monitoring.schemas import BaselineStatus


class LastReading(BaseModel):
    seq: int
    t: float = Field(description="Device time of the newest stored reading.")
    received_at: datetime = Field(description="When the server stored it (wall clock, UTC).")


class FleetDevice(BaseModel):
    """One device as the fleet page shows it."""

    id: int
    name: str
    sensor_spec_name: str
    n_sensors: int
    gamma: float
    status: DeviceStatus
    state: Literal["streaming", "connected", "silent", "never streamed"] = Field(
        description="streaming: a reading arrived within dashboard_silent_after_seconds; connected: a socket "
        "is open but nothing arrived for that long; silent: no socket and nothing recent; never streamed.")
    last_reading: LastReading | None
    baseline: BaselineStatus = Field(description="As GET /api/devices/{id}/baseline-status.")
    open_alerts: SeverityCounts = Field(description="Open (pending or firing) alerts by severity.")


class Whoami(BaseModel):
    name: str = Field(description="The token's name: 'admin' and 'viewer' for the bootstrap tokens.")
    role: Literal["admin", "operator", "viewer"] = Field(
        description="admin: everything; operator: read, acknowledge, silences; viewer: read.")
