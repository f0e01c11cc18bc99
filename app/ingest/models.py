from __future__ import annotations

from datetime import datetime

import numpy as np
from sqlalchemy import JSON, BigInteger, Double, ForeignKey, Index, Integer, LargeBinary, String
from sqlalchemy.orm import Mapped, mapped_column

from app.database import Base, UtcDateTime, utc_now


#: How ``values`` columns store a vector: little-endian float64.
VALUES_DTYPE = np.dtype("<f8")


class PerReadingRow:
    """Columns of a row per (device, reading seq): the reading's device time and a vector of
    little-endian float64, one per sensor."""

    device_id: Mapped[int] = mapped_column(
        Integer, ForeignKey("devices.id", ondelete="CASCADE"), primary_key=True
    )
    seq: Mapped[int] = mapped_column(BigInteger, primary_key=True, autoincrement=False)
    t: Mapped[float] = mapped_column(Double)
    values: Mapped[bytes] = mapped_column(LargeBinary)


class Reading(PerReadingRow, Base):
    """The append-only readings log: every reading acknowledged to a device, its values
    stored bit for bit as received."""

    __tablename__ = "readings"
    __table_args__ = (Index("ix_readings_device_id_t", "device_id", "t"),)

    received_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)


class Checkpoint(Base):
    """A device's learner state after the reading ``seq``: ``np.savez`` of the Horde's arrays."""

    __tablename__ = "checkpoints"
    __table_args__ = (Index("ix_checkpoints_device_id_seq", "device_id", "seq"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    device_id: Mapped[int] = mapped_column(Integer, ForeignKey("devices.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(BigInteger)
    steps: Mapped[int] = mapped_column(BigInteger)
    state: Mapped[bytes] = mapped_column(LargeBinary)
    state_sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)
    # The step-size detector's state at the same seq (engine.detection.StepSizeDivergence's
    # state_dict: its recent snapshots and baseline), so that a restart continues detection
    # exactly where the checkpoint's model is. Added by migration 0003.
    detector_state: Mapped[dict | None] = mapped_column(JSON, nullable=True)
