from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field


class ModelState(BaseModel):
    device_id: int
    learned_seq: int | None = Field(description="Highest seq learned from.")
    last_stored_seq: int | None = Field(description="Highest seq in the readings log.")
    steps: int
    state_sha256: str = Field(description="sha256 of the Horde's state and the last reading's features (and, "
                              "from the first missing value or time gap on, of the missing-value hold and "
                              "the gap state): equal digests, bit-identical models.")
    learner_state: str
    missing_by_sensor: dict[str, int] = Field(
        default_factory=dict, description="Per sensor, the values learned as missing (null in a JSON frame, NaN "
        "in a binary one): each was held at the sensor's last reported value, never 0.")
    skipped_readings: int = Field(0, description="Readings with every value missing: counted, not learned.")
    gaps: int = Field(0, description="Readings that started a new episode: more than gap_limit_seconds after the "
                      "previous learned reading (no transition is learned across a gap).")
    max_gap_seconds: float | None = Field(None, description="The floor of the gap limit "
                                          "(HORDEWATCH_MAX_GAP_SECONDS); null: no gaps at all.")
    sample_period_seconds: float | None = Field(None, description="The device's sample period as measured: the "
                                                "median of its first 64 intervals between learned readings.")
    gap_limit_seconds: float | None = Field(None, description="The gap limit applied now: the larger of "
                                            "max_gap_seconds and 10 x the measured sample period (once 8 "
                                            "intervals are known).")


class CheckpointRead(BaseModel):
    id: int
    seq: int = Field(description="The checkpoint holds the model after learning this seq.")
    steps: int
    state_sha256: str = Field(description="sha256 of the whole state the checkpoint restores to (a delta's "
                              "too: its chain's result).")
    size_bytes: int = Field(description="Bytes stored: the whole state (full) or the changed rows (delta).")
    kind: Literal["full", "delta"] = Field("full", description="full: the whole state; delta: the feature rows "
                                           "changed since the checkpoint base_id, applied to it at restore.")
    base_id: int | None = Field(None, description="A delta's base checkpoint (full or delta); null for full.")
    created_at: datetime | None = None
