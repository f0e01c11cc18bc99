"""Named API tokens: who calls the REST API and with which role. Only the sha256 is stored."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import CheckConstraint, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from app.database import Base, UtcDateTime, utc_now

#: admin: everything; operator: read, acknowledge, silences; viewer: read.
ROLES = ("admin", "operator", "viewer")
#: The bootstrap tokens' names (HORDEWATCH_ADMIN_TOKEN / admin-token file, HORDEWATCH_VIEWER_TOKEN):
#: no named token may take them, so that a recorded name says which token acted.
RESERVED_NAMES = ("admin", "viewer")
NAME_MAX_CHARS = 100


class ApiToken(Base):
    __tablename__ = "api_tokens"
    __table_args__ = (CheckConstraint("role IN ('admin', 'operator', 'viewer')", name="role"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_MAX_CHARS), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime, default=utc_now)
    revoked_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    last_used_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
