"""The device registry's REST shapes. The engine profile's two models (the profile a device
has, and the overrides a creation may give) are derived from ``engine.profile.PROFILE_FIELDS``:
their bounds and descriptions are the engine's own, never spelled here."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator, model_validator

from app.config import engine_env_name, profile_annotation, profile_field_info
from app.devices.specs import BUILTIN_SENSOR_SPECS
from engine.profile import PROFILE_FIELDS


def non_finite_as_text(value: Any) -> Any:
    """Infinity and NaN (JSON literals that FastAPI parses) as text, so that the float validation
    refuses them with an echo of the input a JSON response can hold: FastAPI's 422 handler
    cannot render a non-finite number (it answered 500)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    return value


class SensorSchema(BaseModel):
    """One sensor: one value of every frame, normalised by ``(x - low) / (high - low)``.

    The REST form of :class:`engine.mpl.SensorSpec` (same fields)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=100)
    unit: str = Field("", max_length=40)
    low: float = Field(allow_inf_nan=False)
    high: float = Field(allow_inf_nan=False)
    group: str = Field("", max_length=100)

    @field_validator("low", "high", mode="before")
    @classmethod
    def _finite_input(cls, value: Any) -> Any:
        return non_finite_as_text(value)

    @model_validator(mode="after")
    def _check_range(self) -> "SensorSchema":
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise ValueError(f"sensor {self.name!r}: low and high must be finite")
        if self.high <= self.low:
            raise ValueError(f"sensor {self.name!r}: high ({self.high}) must be above low ({self.low})")
        return self


def _profile_fields(overrides: bool) -> dict[str, tuple[Any, Any]]:
    fields = {}
    for spec in PROFILE_FIELDS:
        if overrides:
            description = f"{spec.description} Default: the server's {engine_env_name(spec.name)}."
            fields[spec.name] = (profile_annotation(spec, optional=True), profile_field_info(spec, None, description))
        else:
            # No bounds on what is read back: a device keeps the profile it was created with,
            # also one accepted under older, looser bounds, and listing it must not fail.
            fields[spec.name] = (profile_annotation(spec),
                                 profile_field_info(spec, None if spec.optional else ..., bounds=False))
    return fields


#: How a device's Horde is built (``engine.profile.EngineProfile`` as JSON); fixed when the
#: device is created. OpenAPI name: EngineProfile.
EngineProfileSchema = create_model(
    "EngineProfile", __config__=ConfigDict(extra="ignore"), __module__=__name__,
    __doc__="How a device's Horde is built (engine.profile.EngineProfile); fixed when the device is created.",
    **_profile_fields(overrides=False))

#: Any engine setting to use for a new device instead of the server's default. Rules between
#: settings (alpha against n_active) and the device's memory are checked against the merged
#: profile by ``app.devices.service.device_profile``.
EngineProfileOverrides = create_model(
    "EngineProfileOverrides", __config__=ConfigDict(extra="forbid"), __module__=__name__,
    __validators__={"_finite_input": field_validator(*(spec.name for spec in PROFILE_FIELDS), mode="before")(
        classmethod(lambda cls, value: non_finite_as_text(value)))},  # refused with a JSON-safe echo
    __doc__="Any engine setting to use for this device instead of the server's default "
    "(HORDEWATCH_ENGINE_*). The merged profile must also keep alpha at most 1 / n_active "
    "((1 - gamma * lam) / n_active for TD) and the learner state within HORDEWATCH_MAX_MODEL_BYTES.",
    **_profile_fields(overrides=True))


class DeviceCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=200)
    sensor_spec: str | None = Field(
        None, description=f"A built-in spec: one of {sorted(BUILTIN_SENSOR_SPECS)}. Default: mpl-v3 "
        "unless `sensors` is given."
    )
    sensors: list[SensorSchema] | None = Field(None, min_length=1, max_length=4096)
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
    learned_seq: int | None = Field(description="Highest seq the Horde has learned from (worker: the highest seq "
                                    "the workers' stored checkpoints, predictions and snapshots cover).")
    steps: int = Field(description="Learning steps (transitions) so far (worker: at the newest checkpoint).")
    learner_state: str = Field(description="server: starting, replaying, learning, stopped, fenced or failed. "
                               "worker: learning (a live worker holds the lease) or unassigned.")
    learner_error: str | None = None
    learned_by: Literal["server", "worker"] = Field(
        "server", description="Who learns the device: this server's learner, or a `hordewatch worker` "
        "(HORDEWATCH_LEARNERS=external; learned_seq, steps and learner_state are then read from what it stored).")
    worker_id: str | None = Field(None, description="worker: the worker holding the device's lease, if any.")
    lag_readings: int | None = Field(None, description="worker: readings stored and not yet learned.")


class DeviceRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    sensor_spec_name: str
    sensors: list[SensorSchema]
    engine_profile: EngineProfileSchema
    created_at: datetime
    status: DeviceStatus | None = None


class DeviceCreated(DeviceRead):
    ingest_token: str = Field(description="The device's ingest token. Shown only this once.")
