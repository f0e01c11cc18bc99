from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, BigInteger, Double, ForeignKey, Index, Integer, LargeBinary, String, UniqueConstraint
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
    # Detection (migration 0003): little-endian float64 per GVF, the mean natural log of its
    # step sizes over the updated features (what the detector reads) ...
    log_step_size_means: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    # ... and, once a baseline is in place, the signed divergence statistic per GVF (float64),
    # the device statistic (the largest absolute one), the threshold and the baseline judged against.
    divergence: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    device_statistic: Mapped[float | None] = mapped_column(Double, nullable=True)
    threshold: Mapped[float | None] = mapped_column(Double, nullable=True)
    baseline_version: Mapped[int | None] = mapped_column(Integer, nullable=True)


class Baseline(Base):
    """A device's healthy baseline of step-size distributions, versioned from 1 per device.

    ``detector`` is the engine's :class:`engine.detection.DivergenceBaseline` state (per GVF,
    the scale of its healthy windowed change); ``counts`` the step-size histograms of the
    last snapshot it covers (the reference the dashboard draws). At most one is active
    (``retired_at`` null) per device.
    """

    __tablename__ = "baselines"
    __table_args__ = (UniqueConstraint("device_id", "version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    device_id: Mapped[int] = mapped_column(Integer, ForeignKey("devices.id", ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(Integer)
    reason: Mapped[str] = mapped_column(String(20))  # "warm-up" or "request"
    step_from: Mapped[int] = mapped_column(BigInteger)
    step_to: Mapped[int] = mapped_column(BigInteger)
    t_from: Mapped[float] = mapped_column(Double)
    t_to: Mapped[float] = mapped_column(Double)
    seq: Mapped[int] = mapped_column(BigInteger)  # the reading after which it was captured
    n_snapshots: Mapped[int] = mapped_column(Integer)
    detector: Mapped[dict] = mapped_column(JSON)
    log10_min: Mapped[float] = mapped_column(Double)
    log10_max: Mapped[float] = mapped_column(Double)
    n_bins: Mapped[int] = mapped_column(Integer)
    counts: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)
    retired_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
