from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field


class SensorSeries(BaseModel):
    name: str
    unit: str
    reading: list[float]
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
