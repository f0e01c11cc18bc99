from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, CheckConstraint, Double, ForeignKey, Index, Integer, String, Text, text
from sqlalchemy.orm import Mapped, mapped_column

from app.database import Base, UtcDateTime
from engine.alerting import ALERT_KINDS as KINDS
from engine.alerting import SENSORS_KEY_MAX_CHARS, SEVERITIES

# The kinds, severities and the sensors key's length are the alert lifecycle's
# (engine.alerting); the table checks them. SENSORS_KEY_MAX_CHARS: Postgres refuses btree
# index entries above ~2700 bytes; a longer key (a device with very many or long sensor
# names) is stored as "sha256:<hex>" of the joined names, still one key per set of sensors.
__all__ = ["KINDS", "SEVERITIES", "STATES", "OPEN_STATES", "OPEN_PREDICATE", "SENSORS_KEY_MAX_CHARS", "Alert",
           "Silence", "MATCHER_NAMES"]

STATES = ("pending", "firing", "resolved")
OPEN_STATES = ("pending", "firing")

#: The partial unique index's predicate. The same text is the ON CONFLICT target's WHERE
#: (app/alerts/service.py): both databases infer the arbiter index only from an identical
#: predicate, and only from literals (a bound parameter cannot prove the implication).
OPEN_PREDICATE = "state IN ('pending', 'firing')"


def _one_of(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(value) for value in values)})"


class Alert(Base):
    """One alert: a detector condition (or a device's silence) from when it started until it
    cleared. At most one open (pending or firing) alert per (device, kind, sensors): repeats
    of the condition update it."""

    __tablename__ = "alerts"
    __table_args__ = (
        Index("uq_alerts_open_device_id_kind_sensors_key", "device_id", "kind", "sensors_key", unique=True,
              sqlite_where=text(OPEN_PREDICATE), postgresql_where=text(OPEN_PREDICATE)),
        Index("ix_alerts_device_id_started_at", "device_id", "started_at"),
        Index("ix_alerts_state_started_at", "state", "started_at"),
        CheckConstraint(_one_of("kind", KINDS), name="kind"),
        CheckConstraint(_one_of("severity", SEVERITIES), name="severity"),
        CheckConstraint(_one_of("state", STATES), name="state"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    device_id: Mapped[int] = mapped_column(Integer, ForeignKey("devices.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(16))
    severity: Mapped[str] = mapped_column(String(16))
    state: Mapped[str] = mapped_column(String(16))
    # The implicated sensor names, sorted; empty for no_data (the whole device).
    sensors: Mapped[list] = mapped_column(JSON)
    sensors_key: Mapped[str] = mapped_column(String(SENSORS_KEY_MAX_CHARS))
    statistic: Mapped[float] = mapped_column(Double)
    threshold: Mapped[float] = mapped_column(Double)
    p_value: Mapped[float | None] = mapped_column(Double, nullable=True)
    baseline_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    # Device time (the readings' t): what the lifecycle is decided on, so that a replay
    # after a crash decides the same way.
    started_t: Mapped[float] = mapped_column(Double)
    last_seen_t: Mapped[float] = mapped_column(Double)
    resolved_t: Mapped[float | None] = mapped_column(Double, nullable=True)
    # Wall-clock times, for people and for the webhook payload.
    started_at: Mapped[datetime] = mapped_column(UtcDateTime)
    last_seen_at: Mapped[datetime] = mapped_column(UtcDateTime)
    fired_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    resolved_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    acknowledged_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    # Who acknowledged (the API token's name) and why; set with acknowledged_at, the first time.
    acknowledged_by: Mapped[str | None] = mapped_column(String(100), nullable=True)
    acknowledge_comment: Mapped[str | None] = mapped_column(String(500), nullable=True)
    summary: Mapped[str] = mapped_column(String(500))
    # What the detector saw, in an operator's words ("reading constant for 3 min", "noise 12x
    # its healthy level"): the latest evidence while the alert was open; None when the detector
    # gives none (the step-size kinds before 0007, no_data).
    evidence: Mapped[str | None] = mapped_column(Text, nullable=True)


#: What a silence's matchers may name: the alert's labels (as in its webhook notification).
MATCHER_NAMES = ("device", "device_id", "sensor", "kind", "severity")


class Silence(Base):
    """An Alertmanager-style silence: alerts matching every matcher, while it is active
    (starts_at <= now < ends_at), are marked silenced and not notified. Expiring one sets
    ends_at to now; silences are never deleted."""

    __tablename__ = "silences"
    __table_args__ = (
        Index("ix_silences_ends_at", "ends_at"),
        CheckConstraint("ends_at > starts_at", name="ends_after_start"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    # [{"name": one of MATCHER_NAMES, "value": str, "is_regex": bool}, ...]
    matchers: Mapped[list] = mapped_column(JSON)
    starts_at: Mapped[datetime] = mapped_column(UtcDateTime)
    ends_at: Mapped[datetime] = mapped_column(UtcDateTime)
    comment: Mapped[str] = mapped_column(String(500))
    created_by: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
