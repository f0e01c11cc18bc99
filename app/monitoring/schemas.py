from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, Field


class SensorSeries(BaseModel):
    name: str
    unit: str
    reading: list[float | None] = Field(description="The stored reading; null where the sensor did not report.")
    prediction: list[float] = Field(description="The GVF's prediction: the discounted sum of future "
                                    "normalised readings, sum_k gamma^k c_{t+k+1}.")
    prediction_in_sensor_units: list[float] = Field(
        description="(1 - gamma) x prediction mapped back to the sensor's range: comparable with the reading.")


class PredictionsPage(BaseModel):
    device_id: int
    gamma: float
    seq: list[int]
    t: list[float]
    sensors: list[SensorSeries]
    next_after_seq: int | None


class SnapshotSummary(BaseModel):
    id: int
    step: int = Field(description="Learning steps when the snapshot was taken.")
    seq: int
    t: float = Field(description="Device time of the reading at that step.")
    created_at: datetime


class GvfHistogram(BaseModel):
    sensor: str
    gvf_index: int
    underflow: int = Field(description="Updated features with a step size below 10**log10_min.")
    counts: list[int] = Field(description="Updated features per bin of log10 step size.")
    overflow: int = Field(description="Updated features with a step size at or above 10**log10_max.")


class SnapshotDetail(SnapshotSummary):
    device_id: int
    bin_edges_log10: list[float]
    n_features: int
    never_updated: int = Field(description="Features never active so far (left out of every histogram).")
    histograms: list[GvfHistogram]


class GvfDivergence(GvfHistogram):
    divergence: float | None = Field(
        None, description="Signed divergence statistic of this GVF at the snapshot, in baseline units "
        "(positive: step sizes rising, stuck-like; negative: falling, broken-like); null before a baseline.")


class SnapshotJudged(SnapshotDetail):
    histograms: list[GvfDivergence]
    device_statistic: float | None = Field(None, description="The largest absolute divergence statistic.")
    threshold: float | None = None
    baseline_version: int | None = None


class BaselineRead(BaseModel):
    device_id: int
    version: int
    state: str = Field(description="active, or retired (replaced by a newer one or reset).")
    reason: str = Field(description="warm-up (captured automatically) or request (POST .../baseline).")
    created_at: datetime
    retired_at: datetime | None
    step_from: int
    step_to: int
    t_from: float
    t_to: float
    n_snapshots: int
    bin_edges_log10: list[float]
    histograms: list[GvfHistogram] = Field(description="Step-size histograms of the last snapshot it covers.")
    scales: list[float] = Field(description="Per GVF: the healthy windowed change of its relative log step size "
                                "level, the statistic's unit.")


class BaselineStatus(BaseModel):
    device_id: int
    state: str = Field(description="warming up (no baseline yet), active, or unavailable (learner not running).")
    version: int | None
    steps: int = Field(description="Learning steps so far.")
    capture_at_step: int | None = Field(description="Step at which the next baseline is captured automatically.")
    detectors: dict[str, Any] | None = Field(
        None, description="Each detector of the device (step_size, residuals, checks; null: not enabled): "
        "whether it is calibrated from the device's healthy sample and, if not, why (engine.monitoring."
        "HordeMonitor.detector_status); null when no learner of this server runs the device.")


class DivergenceSeries(BaseModel):
    name: str
    statistic: list[float | None]


class DivergencePage(BaseModel):
    device_id: int
    step: list[int]
    t: list[float]
    statistic: list[float | None] = Field(description="Device statistic per snapshot (null before a baseline).")
    threshold: list[float | None]
    baseline_version: list[int | None]
    sensors: list[DivergenceSeries]
