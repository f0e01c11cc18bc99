from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, BigInteger, ForeignKey, Index, Integer, LargeBinary, String
from sqlalchemy.orm import Mapped, mapped_column

from app.database import Base, UtcDateTime, utc_now


class Checkpoint(Base):
    """A device's learner state after the reading ``seq``: ``np.savez`` of the Horde's arrays
    (see :mod:`app.learning.checkpoints`)."""

    __tablename__ = "checkpoints"
    __table_args__ = (Index("ix_checkpoints_device_id_seq", "device_id", "seq"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    device_id: Mapped[int] = mapped_column(Integer, ForeignKey("devices.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(BigInteger)
    steps: Mapped[int] = mapped_column(BigInteger)
    state: Mapped[bytes] = mapped_column(LargeBinary)
    state_sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)
    # The baseline policy's state at the same seq (engine.monitoring.BaselinePolicy's
    # state_dict: the detector's recent snapshots and baseline, the sample's bounds), so that a
    # restart continues detection exactly where the checkpoint's model is. Added by migration 0003.
    detector_state: Mapped[dict | None] = mapped_column(JSON, nullable=True)
