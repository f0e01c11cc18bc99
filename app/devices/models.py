from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from app.database import Base, UtcDateTime, utc_now


class Device(Base):
    """A robot that streams readings; its sensor spec and engine profile are fixed at creation."""

    __tablename__ = "devices"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    # "mpl-v3" for the built-in Modular Prosthetic Limb spec, "custom" otherwise.
    sensor_spec_name: Mapped[str] = mapped_column(String(64))
    # [{"name", "unit", "low", "high", "group"}, ...]: one entry per value of a frame.
    sensors: Mapped[list] = mapped_column(JSON)
    # The engine settings in force when the device was created, kept with the device so that
    # changing the server's settings never changes how an existing Horde continues.
    engine_profile: Mapped[dict] = mapped_column(JSON)
    ingest_token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)
