from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, BigInteger, CheckConstraint, ForeignKey, Index, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from app.database import Base, UtcDateTime


class Lease(Base):
    """Which worker learns a device: ``owner`` (a worker id, None when free), ``epoch`` (the
    fencing token: incremented by every claim, so that a writer holding an older epoch is
    refused) and ``expires_at`` (after it, any worker may claim the device)."""

    __tablename__ = "leases"
    __table_args__ = (Index("ix_leases_owner", "owner"),)

    device_id: Mapped[int] = mapped_column(Integer, ForeignKey("devices.id", ondelete="CASCADE"), primary_key=True)
    owner: Mapped[str | None] = mapped_column(String(100), nullable=True)
    epoch: Mapped[int] = mapped_column(BigInteger, default=0, server_default="0")
    expires_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    acquired_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)


class Worker(Base):
    """A worker process's heartbeat: live while ``expires_at`` is in the future. The live
    workers' count sets each one's fair share of the devices."""

    __tablename__ = "workers"

    id: Mapped[str] = mapped_column(String(100), primary_key=True)
    started_at: Mapped[datetime] = mapped_column(UtcDateTime)
    heartbeat_at: Mapped[datetime] = mapped_column(UtcDateTime)
    expires_at: Mapped[datetime] = mapped_column(UtcDateTime)


#: What a server may ask of the worker learning a device (:mod:`app.learning.service`), and the
#: states of a request: pending (waiting for the device's worker), running (a worker took it),
#: then done, failed, or expired (nobody took it in time: it never runs).
REQUEST_ACTIONS = ("checkpoint", "capture_baseline", "reset_baseline")
REQUEST_STATES = ("pending", "running", "done", "failed", "expired")


class LearnerRequest(Base):
    """A REST request that needs a device's live learner, handed to the worker holding the
    device's lease (HORDEWATCH_LEARNERS=external). The server inserts it ``pending`` and waits;
    the worker takes it (``running``, its ``worker_id``) only while it is pending and before
    ``expires_at`` (the database's clock), runs it on the learner and writes ``result`` (the
    response's JSON) or ``error`` (the 409's detail); a server that waited in vain marks it
    ``expired``, and then it never runs. Each change of state is one conditional ``UPDATE``."""

    __tablename__ = "learner_requests"
    __table_args__ = (
        Index("ix_learner_requests_state_device_id", "state", "device_id"),
        CheckConstraint(f"action IN ({', '.join(repr(action) for action in REQUEST_ACTIONS)})", name="action"),
        CheckConstraint(f"state IN ({', '.join(repr(state) for state in REQUEST_STATES)})", name="state"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    device_id: Mapped[int] = mapped_column(Integer, ForeignKey("devices.id", ondelete="CASCADE"))
    action: Mapped[str] = mapped_column(String(16))
    state: Mapped[str] = mapped_column(String(8))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    expires_at: Mapped[datetime] = mapped_column(UtcDateTime)
    worker_id: Mapped[str | None] = mapped_column(String(100), nullable=True)
    result: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
