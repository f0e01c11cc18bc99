from __future__ import annotations

import math
from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from app.config import Settings
from app.devices.specs import BUILTIN_SENSOR_SPECS


class SensorSpec(BaseModel):
    """One sensor: one value of every frame, normalised by ``(x - low) / (high - low)``."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=100)
    unit: str = Field("", max_length=40)
    low: float
    high: float
    group: str = Field("", max_length=100)

    @model_validator(mode="after")
    def _check_range(self) -> "SensorSpec":
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise ValueError(f"sensor {self.name!r}: low and high must be finite")
        if self.high <= self.low:
            raise ValueError(f"sensor {self.name!r}: high ({self.high}) must be above low ({self.low})")
        return self


class EngineProfile(BaseModel):
    """How a device's Horde is built; fixed when the device is created."""

    model_config = ConfigDict(extra="forbid")

    prototypes: int = Field(ge=1, le=200_000)
    active_ratio: float = Field(gt=0, le=1)
    learner: Literal["tidbd", "td"]
    gamma: float = Field(ge=0, le=1)
    lam: float = Field(ge=0, le=1)
    alpha: float | None = Field(None, gt=0, description="Default: 1 / n_active (the paper's).")
    theta: float = Field(gt=0)
    tau: float = Field(gt=0)
    dtype: Literal["float64", "float32"]
    seed: int

    @property
    def n_active(self) -> int:
        return max(1, round(self.prototypes * self.active_ratio))

    @property
    def initial_alpha(self) -> float:
        return self.alpha if self.alpha is not None else 1.0 / self.n_active

    @classmethod
    def from_settings(cls, settings: Settings) -> "EngineProfile":
        return cls(
            prototypes=settings.engine_prototypes,
            active_ratio=settings.engine_active_ratio,
            learner=settings.engine_learner,
            gamma=settings.engine_gamma,
            lam=settings.engine_lambda,
            alpha=settings.engine_alpha,
            theta=settings.engine_theta,
            tau=settings.engine_tau,
            dtype=settings.engine_dtype,
            seed=settings.engine_seed,
        )


class EngineProfileOverrides(BaseModel):
    """Any engine setting to use for this device instead of the server's default."""

    model_config = ConfigDict(extra="forbid")

    prototypes: int | None = Field(None, ge=1, le=200_000)
    active_ratio: float | None = Field(None, gt=0, le=1)
    learner: Literal["tidbd", "td"] | None = None
    gamma: float | None = Field(None, ge=0, le=1)
    lam: float | None = Field(None, ge=0, le=1)
    alpha: float | None = Field(None, gt=0)
    theta: float | None = Field(None, gt=0)
    tau: float | None = Field(None, gt=0)
    dtype: Literal["float64", "float32"] | None = None
    seed: int | None = None


class DeviceCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=200)
    sensor_spec: str | None = Field(
        None, description=f"A built-in spec: one of {sorted(BUILTIN_SENSOR_SPECS)}. Default: mpl-v3 "
        "unless `sensors` is given."
    )
    sensors: list[SensorSpec] | None = Field(None, min_length=1, max_length=4096)
    engine: EngineProfileOverrides | None = None

    @field_validator("sensor_spec")
    @classmethod
    def _known_spec(cls, value: str | None) -> str | None:
        if value is not None and value not in BUILTIN_SENSOR_SPECS:
            raise ValueError(f"unknown sensor spec {value!r}; built-in specs: {sorted(BUILTIN_SENSOR_SPECS)}")
        return value

    @model_validator(mode="after")
    def _one_spec(self) -> "DeviceCreate":
        if self.sensor_spec is not None and self.sensors is not None:
            raise ValueError("give either sensor_spec (a built-in spec) or sensors, not both")
        if self.sensors is not None:
            names = [sensor.name for sensor in self.sensors]
            duplicates = sorted({name for name in names if names.count(name) > 1})
            if duplicates:
                raise ValueError(f"duplicate sensor names: {duplicates}")
        return self


class DeviceStatus(BaseModel):
    connections: int = Field(description="Open ingest WebSockets of this device.")
    last_stored_seq: int | None = Field(description="Highest seq in the readings log.")
    learned_seq: int | None = Field(description="Highest seq the Horde has learned from.")
    steps: int = Field(description="Learning steps (transitions) so far.")
    learner_state: str = Field(description="starting, replaying, learning, stopped or failed.")
    learner_error: str | None = None


class DeviceRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    sensor_spec_name: str
    sensors: list[SensorSpec]
    engine_profile: EngineProfile
    created_at: datetime
    status: DeviceStatus | None = None


class DeviceCreated(DeviceRead):
    ingest_token: str = Field(description="The device's ingest token. Shown only this once.")
