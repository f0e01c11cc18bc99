from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field


class ModelState(BaseModel):
    device_id: int
    learned_seq: int | None = Field(description="Highest seq learned from.")
    last_stored_seq: int | None = Field(description="Highest seq in the readings log.")
    steps: int
    state_sha256: str = Field(description="sha256 of the Horde's state and the last reading's features: "
                              "equal digests, bit-identical models.")
    learner_state: str


class CheckpointRead(BaseModel):
    id: int
    seq: int = Field(description="The checkpoint holds the model after learning this seq.")
    steps: int
    state_sha256: str
    size_bytes: int
    created_at: datetime | None = None
