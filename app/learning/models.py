from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, BigInteger, CheckConstraint, ForeignKey, Index, Integer, LargeBinary, String
from sqlalchemy.orm import Mapped, mapped_column

from app.database import Base, UtcDateTime, utc_now


class Checkpoint(Base):
    """A device's learner state after the reading ``seq``: ``np.savez`` of the Horde's arrays,
    whole (``kind`` "full") or the rows changed since the checkpoint ``base_id`` ("delta"; see
    :mod:`app.learning.checkpoints`)."""

    __tablename__ = "checkpoints"
    __table_args__ = (
        Index("ix_checkpoints_device_id_seq", "device_id", "seq"),
        CheckConstraint("kind IN ('full', 'delta')", name="kind"),
        # A delta always names its base; a full checkpoint never has one.
        CheckConstraint("(kind = 'full' AND base_id IS NULL) OR (kind = 'delta' AND base_id IS NOT NULL)",
                        name="delta_has_base"),
    )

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
    # Added by migration 0005 (incremental checkpoints); the checkpoints before it are full.
    kind: Mapped[str] = mapped_column(String(8), default="full", server_default="full")
    # The checkpoint a delta's rows apply to (full or delta, same device). Not a foreign key:
    # pruning keeps every base a kept delta needs, and a base gone anyway (a broken chain) is
    # found and skipped at restore rather than deleting its deltas behind it or blocking a delete.
    base_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
