from __future__ import annotations

from pydantic import BaseModel, Field


class ReadingsPage(BaseModel):
    """Readings in columns: ``values[i][j]`` is sensor ``sensors[j]`` at ``t[i]``; null where the
    sensor did not report (a missing value)."""

    device_id: int
    sensors: list[str]
    seq: list[int]
    t: list[float]
    values: list[list[float | None]]
    next_after_seq: int | None = Field(description="Pass as after_seq for the next page; null at the end.")
