from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field


class ModelState(BaseModel):
    """A device's model. Asked of the server's own learner (``learned_by`` "server"), or, with
    HORDEWATCH_LEARNERS=external, read from what the workers stored (``learned_by`` "worker"):
    the newest checkpoint, the predictions and step-size snapshots, the lease."""

    device_id: int
    learned_by: Literal["server", "worker"] = Field(
        "server", description="Who learns the device: this server's learner (HORDEWATCH_LEARNERS=in-process), or "
        "a `hordewatch worker` (external), in which case this answer is read from what the workers stored.")
    learned_seq: int | None = Field(description="Highest seq learned from. worker: the highest seq the stored "
                                    "checkpoints, predictions and step-size snapshots cover (readings with every "
                                    "value missing, learned as skipped, show only at the next checkpoint).")
    last_stored_seq: int | None = Field(description="Highest seq in the readings log.")
    steps: int = Field(description="Learning steps of the model state_sha256 describes (at state_seq).")
    state_sha256: str | None = Field(description="sha256 of the Horde's state and the last reading's features (and, "
                                     "from the first missing value or time gap on, of the missing-value hold and "
                                     "the gap state): equal digests, bit-identical models. worker: the newest "
                                     "checkpoint's (the model after state_seq); null before the first checkpoint.")
    state_seq: int | None = Field(None, description="The seq state_sha256 and steps describe: learned_seq "
                                  "(server), the newest checkpoint's seq (worker).")
    learner_state: str = Field(description="server: starting, replaying, learning, stopped, fenced or failed. "
                               "worker: learning (a live worker holds the device's lease) or unassigned (no "
                               "worker holds it: none is running, or its lease expired and none took it yet).")
    lag_readings: int | None = Field(None, description="Readings stored and not yet learned (above learned_seq).")
    lag_seconds: float | None = Field(None, description="How long the oldest reading not yet learned has been "
                                      "stored (0 when none waits).")
    worker_id: str | None = Field(None, description="worker: the worker holding the device's lease, if any.")
    lease_epoch: int | None = Field(None, description="worker: the lease's fencing epoch (one more per takeover).")
    lease_expires_at: datetime | None = Field(None, description="worker: when the lease ends unless renewed.")
    checkpoint: "CheckpointRead | None" = Field(None, description="The newest stored checkpoint (worker).")
    missing_by_sensor: dict[str, int] | None = Field(
        default_factory=dict, description="Per sensor, the values learned as missing (null in a JSON frame, NaN "
        "in a binary one): each was held at the sensor's last reported value, never 0. worker: null (only the "
        "learner knows).")
    skipped_readings: int | None = Field(0, description="Readings with every value missing: counted, not learned. "
                                         "worker: null.")
    gaps: int | None = Field(0, description="Readings that started a new episode: more than gap_limit_seconds "
                             "after the previous learned reading (no transition is learned across a gap). "
                             "worker: null.")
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


ModelState.model_rebuild()
