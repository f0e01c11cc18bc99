from __future__ import annotations

from datetime import datetime

import numpy as np
from sqlalchemy import BigInteger, Double, ForeignKey, Index, Integer, LargeBinary
from sqlalchemy.orm import Mapped, mapped_column

from app.database import Base, UtcDateTime, utc_now


#: How ``values`` columns store a vector: little-endian float64; a missing value (a sensor that
#: did not report) is NaN (app.ingest.protocol.MISSING).
VALUES_DTYPE = np.dtype("<f8")


def values_or_null(values: np.ndarray) -> list[float | None]:
    """A stored vector as JSON can carry it: a missing value (NaN) is None (null)."""
    return [None if value != value else value for value in values.tolist()]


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
