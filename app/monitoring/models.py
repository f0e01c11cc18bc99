from __future__ import annotations

from datetime import datetime

from sqlalchemy import BigInteger, Double, ForeignKey, Index, Integer, LargeBinary, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from app.database import Base, UtcDateTime, utc_now
from app.ingest.models import PerReadingRow


class Prediction(PerReadingRow, Base):
    """Every GVF's prediction (``values``: one per GVF, i.e. per sensor) for the state of
    reading ``seq``, after learning from it."""

    __tablename__ = "predictions"
    __table_args__ = (Index("ix_predictions_device_id_t", "device_id", "t"),)


class StepSizeSnapshot(Base):
    """Histograms of log10 step size, one per GVF, taken after ``step`` learning steps."""

    __tablename__ = "step_size_snapshots"
    __table_args__ = (
        UniqueConstraint("device_id", "step"),
        Index("ix_step_size_snapshots_device_id_t", "device_id", "t"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    device_id: Mapped[int] = mapped_column(Integer, ForeignKey("devices.id", ondelete="CASCADE"))
    step: Mapped[int] = mapped_column(BigInteger)
    seq: Mapped[int] = mapped_column(BigInteger)
    t: Mapped[float] = mapped_column(Double)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)
    log10_min: Mapped[float] = mapped_column(Double)
    log10_max: Mapped[float] = mapped_column(Double)
    n_bins: Mapped[int] = mapped_column(Integer)
    # Features never active so far: their step sizes are still the initial one, and they
    # are left out of every histogram (the same count for all GVFs: they share features).
    never_updated: Mapped[int] = mapped_column(Integer)
    # little-endian int32, n_gvfs x (n_bins + 2): underflow, the bins, overflow.
    counts: Mapped[bytes] = mapped_column(LargeBinary)
