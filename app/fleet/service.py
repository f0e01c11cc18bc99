"""Leases and fencing: which worker learns which device, with the database as the coordinator.

A device's lease row has an ``owner`` (a worker id, None when free), an ``epoch`` and an
``expires_at``. The rules, each one statement or one transaction:

- **claim**: a worker takes free or expired leases with one conditional ``UPDATE``; each one
  taken gets ``epoch + 1``. On Postgres the rows are picked with ``SELECT ... FOR UPDATE SKIP
  LOCKED`` (workers claiming at once take different rows, none waits on another); on SQLite
  the single writer serialises the statement.
- **renew**: the owner pushes ``expires_at`` forward for the leases it holds (owner and epoch
  both still its own); those it no longer holds come back as lost.
- **release**: the owner frees its leases (after its final checkpoints); the next claim
  increments the epoch as after an expiry.
- **fence**: every derived write (predictions, snapshots, baselines, alerts, checkpoints,
  pruning) calls :func:`check_fence` inside its own transaction, before it writes. It raises
  :class:`LeaseLost` unless the lease is still (owner, epoch); and it holds the lease row until
  the transaction ends (Postgres: ``FOR SHARE``, which a claim's ``UPDATE`` must wait for,
  taken after the device row's ``FOR KEY SHARE``;
  SQLite: a no-op conditional ``UPDATE``, which takes the database's one write lock), so a
  takeover commits either before the write (which is then refused) or after it (and the new
  owner's restore sees it and replays over it). An expired lease nobody took is still the
  writer's: expiry only lets others claim it, the epoch decides who may write. A writer
  paused inside such a transaction keeps the row locked (a claim skips it): on Postgres the
  worker's sessions have ``idle_in_transaction_session_timeout`` = ``lease_seconds``, so the
  server ends it and the lock goes; on SQLite it holds the one write lock, and everything waits.

Times (``now``) are the coordinator's clock, :func:`database_now`: Postgres's own ``now()``,
one clock for every host; on SQLite, whose workers share one machine, that machine's. Clocks
only decide when a lease may be claimed; they never let two epochs write (the fence compares
epochs, not times).

Balance: a worker holds at most ``ceil(devices / live workers)`` (:func:`fair_share`); live
workers are those whose heartbeat row (``workers``) has not expired. A worker heartbeats in the
same transaction as it renews, with the same expiry, so a dead worker stops counting exactly
when its leases become claimable.

Every function takes the caller's session and flushes; the caller commits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import delete, func, insert, null, select, text, update
from sqlalchemy.orm import Session

from app.database import utc_now
from app.devices.models import Device
from app.fleet.models import LearnerRequest, Lease, Worker

#: The Postgres channel a server notifies when a device is created: workers listening on it
#: poll their leases at once instead of at their next poll.
DEVICES_CHANNEL = "hordewatch_devices"
#: The Postgres channel a server notifies when it asks a device's learner for something (a
#: ``learner_requests`` row): workers listening on it take their devices' requests at once
#: instead of at their next poll.
REQUESTS_CHANNEL = "hordewatch_requests"


class LeaseLost(RuntimeError):
    """A write refused: the device's lease is no longer held by this writer's (owner, epoch)."""

    def __init__(self, device_id: int, owner: str, epoch: int, found_owner: str | None, found_epoch: int | None):
        self.device_id, self.owner, self.epoch = device_id, owner, epoch
        self.found_owner, self.found_epoch = found_owner, found_epoch
        found = "no lease" if found_epoch is None else f"owner {found_owner!r} at epoch {found_epoch}"
        super().__init__(f"device {device_id}: write refused, the lease of {owner!r} at epoch {epoch} is gone "
                         f"({found})")


@dataclass(frozen=True)
class Fence:
    """What a learner's writes are checked against: callable on the write's session."""

    device_id: int
    owner: str
    epoch: int

    def __call__(self, session: Session) -> None:
        check_fence(session, self.device_id, self.owner, self.epoch)


def _dialect(session: Session) -> str:
    return session.get_bind().dialect.name


def database_now(session: Session) -> datetime:
    """The clock leases are read against: the database server's on Postgres, this machine's on SQLite."""
    if _dialect(session) == "postgresql":
        return session.scalar(select(func.now()))
    return utc_now()


def check_fence(session: Session, device_id: int, owner: str, epoch: int) -> None:
    """Raise :class:`LeaseLost` unless the device's lease is (owner, epoch); call it inside the
    transaction of the write it guards, before writing. The lease row stays locked against a
    takeover until that transaction ends."""
    if _dialect(session) == "sqlite":
        held = session.execute(update(Lease).where(Lease.device_id == device_id, Lease.owner == owner,
                                                   Lease.epoch == epoch).values(epoch=Lease.epoch)
                               .execution_options(synchronize_session=False)).rowcount
        if held == 1:
            return
        found = session.execute(select(Lease.owner, Lease.epoch).where(Lease.device_id == device_id)).first()
    else:
        # The device row first (FOR KEY SHARE, the lock the write's own foreign keys take anyway),
        # then the lease: the order a device's deletion takes them (the row, then its cascade to
        # the lease), so that a write and a deletion queue instead of deadlocking.
        session.execute(select(Device.id).where(Device.id == device_id).with_for_update(read=True, key_share=True))
        found = session.execute(select(Lease.owner, Lease.epoch).where(Lease.device_id == device_id)
                                .with_for_update(read=True)).first()
        if found is not None and found.owner == owner and found.epoch == epoch:
            return
    raise LeaseLost(device_id, owner, epoch, found.owner if found else None, found.epoch if found else None)


def check_fences(session: Session, fences: list[Fence]) -> dict[int, LeaseLost | None]:
    """:func:`check_fence` for many devices in one statement or two (a process's group commit of
    derived writes): by device id, None where the lease is still the fence's (owner, epoch), else
    the :class:`LeaseLost` to raise. The held leases stay locked until the transaction ends, as
    with :func:`check_fence` (SQLite: the no-op ``UPDATE`` takes the write lock; Postgres: the
    device rows ``FOR KEY SHARE``, then the leases ``FOR SHARE``, in device order)."""
    if not fences:
        return {}
    wanted = {fence.device_id: fence for fence in fences}
    if len(wanted) != len(fences):
        raise ValueError("one fence per device")
    ids = sorted(wanted)
    if _dialect(session) == "sqlite":
        rows = session.execute(
            update(Lease).where(Lease.device_id.in_(ids)).values(epoch=Lease.epoch)
            .returning(Lease.device_id, Lease.owner, Lease.epoch)
            .execution_options(synchronize_session=False)).all()
    else:
        session.execute(select(Device.id).where(Device.id.in_(ids)).order_by(Device.id)
                        .with_for_update(read=True, key_share=True))
        rows = session.execute(select(Lease.device_id, Lease.owner, Lease.epoch).where(Lease.device_id.in_(ids))
                               .order_by(Lease.device_id).with_for_update(read=True)).all()
    found = {device_id: (owner, epoch) for device_id, owner, epoch in rows}
    results: dict[int, LeaseLost | None] = {}
    for device_id, fence in wanted.items():
        owner, epoch = found.get(device_id, (None, None))
        if owner == fence.owner and epoch == fence.epoch:
            results[device_id] = None
        else:
            results[device_id] = LeaseLost(device_id, fence.owner, fence.epoch, owner,
                                           epoch if device_id in found else None)
    return results


# --------------------------------------------------------------------------- leases
def ensure_leases(session: Session) -> int:
    """Give every device without a lease row a free one (epoch 0); returns how many were added."""
    missing = select(Device.id).where(~select(Lease.device_id).where(Lease.device_id == Device.id).exists())
    if _dialect(session) == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as pg_insert

        statement = pg_insert(Lease).from_select(["device_id"], missing).on_conflict_do_nothing()
    else:
        from sqlalchemy.dialects.sqlite import insert as sqlite_insert

        statement = sqlite_insert(Lease).from_select(["device_id"], missing).on_conflict_do_nothing()
    return session.execute(statement).rowcount or 0


def claim(session: Session, worker_id: str, now: datetime, lease_seconds: float, limit: int) -> dict[int, int]:
    """Take up to ``limit`` free or expired leases; returns {device_id: new epoch}."""
    if limit <= 0:
        return {}
    claimable = (select(Lease.device_id)
                 .where((Lease.owner.is_(None)) | (Lease.expires_at.is_(None)) | (Lease.expires_at < now))
                 .order_by(Lease.device_id).limit(limit)
                 .with_for_update(skip_locked=True))  # (SQLite renders no FOR UPDATE: one writer anyway)
    rows = session.execute(
        update(Lease).where(Lease.device_id.in_(claimable.scalar_subquery()))
        .values(owner=worker_id, epoch=Lease.epoch + 1, expires_at=now + timedelta(seconds=lease_seconds),
                acquired_at=now)
        .returning(Lease.device_id, Lease.epoch)
        .execution_options(synchronize_session=False)).all()
    return {device_id: epoch for device_id, epoch in rows}


def renew(session: Session, worker_id: str, held: dict[int, int], now: datetime,
          lease_seconds: float) -> dict[int, int]:
    """Extend the leases in ``held`` ({device_id: epoch}) still ours at that epoch; returns
    the lost ones ({device_id: epoch}), taken over or deleted with their device."""
    if not held:
        return {}
    rows = session.execute(
        update(Lease).where(Lease.owner == worker_id, Lease.device_id.in_(list(held)))
        .values(expires_at=now + timedelta(seconds=lease_seconds))
        .returning(Lease.device_id, Lease.epoch)
        .execution_options(synchronize_session=False)).all()
    kept = {device_id for device_id, epoch in rows if held.get(device_id) == epoch}
    return {device_id: epoch for device_id, epoch in held.items() if device_id not in kept}


def release(session: Session, worker_id: str, held: dict[int, int]) -> int:
    """Free the leases in ``held`` ({device_id: epoch}) that are still ours; returns how many."""
    released = 0
    for device_id, epoch in held.items():
        released += session.execute(
            update(Lease).where(Lease.device_id == device_id, Lease.owner == worker_id, Lease.epoch == epoch)
            .values(owner=None, expires_at=None)
            .execution_options(synchronize_session=False)).rowcount
    return released


def leases(session: Session) -> list[Lease]:
    return list(session.scalars(select(Lease).order_by(Lease.device_id)))


def notify_devices_changed(session: Session) -> None:
    """On Postgres, wake the listening workers (delivered when the caller commits); elsewhere nothing."""
    _notify(session, DEVICES_CHANNEL)


def _notify(session: Session, channel: str) -> None:
    if _dialect(session) == "postgresql":
        session.execute(text(f"NOTIFY {channel}"))


# --------------------------------------------------------------------------- learner requests
# A request that needs a device's live learner (app.learning.service, HORDEWATCH_LEARNERS=external):
# pending -> running (a worker took it) -> done | failed, or pending -> expired (the server gave
# up waiting: it never runs). Every change is one conditional UPDATE, so that of a worker's take
# and a server's expiry exactly one wins, and two workers never both take a request.
def add_request(session: Session, device_id: int, action: str, now: datetime, wait_seconds: float) -> int:
    """A pending request, takeable until ``now + wait_seconds``; wakes the workers on Postgres
    (at the caller's commit). Returns its id."""
    request_id = session.scalar(insert(LearnerRequest).values(
        device_id=device_id, action=action, state="pending", created_at=now,
        expires_at=now + timedelta(seconds=wait_seconds)).returning(LearnerRequest.id))
    _notify(session, REQUESTS_CHANNEL)
    return request_id


def request_outcome(session: Session, request_id: int):
    """The request's (state, worker_id, result, error), or None once it is gone (its device deleted)."""
    return session.execute(select(LearnerRequest.state, LearnerRequest.worker_id, LearnerRequest.result,
                                  LearnerRequest.error).where(LearnerRequest.id == request_id)).first()


def expire_request(session: Session, request_id: int, now: datetime) -> bool:
    """Mark the request expired if it is still pending; whether it was (False: a worker took it, or it is gone)."""
    return session.execute(update(LearnerRequest).where(LearnerRequest.id == request_id,
                                                        LearnerRequest.state == "pending")
                           .values(state="expired", finished_at=now)
                           .execution_options(synchronize_session=False)).rowcount == 1


def take_requests(session: Session, worker_id: str, device_ids, now: datetime) -> list[tuple[int, int, str]]:
    """Take (pending -> running) the unexpired requests of these devices whose lease is still
    ``worker_id``'s; returns their (id, device_id, action), oldest first."""
    device_ids = list(device_ids)
    if not device_ids:
        return []
    ours = select(Lease.device_id).where(Lease.owner == worker_id, Lease.device_id.in_(device_ids))
    rows = session.execute(
        update(LearnerRequest).where(LearnerRequest.state == "pending", LearnerRequest.expires_at > now,
                                     LearnerRequest.device_id.in_(ours.scalar_subquery()))
        .values(state="running", worker_id=worker_id)
        .returning(LearnerRequest.id, LearnerRequest.device_id, LearnerRequest.action)
        .execution_options(synchronize_session=False)).all()
    return sorted((request_id, device_id, action) for request_id, device_id, action in rows)


def finish_request(session: Session, request_id: int, worker_id: str, now: datetime,
                   result: dict | None = None, error: str | None = None) -> bool:
    """Write a running request's result (done) or error (failed); whether it was still this worker's to finish."""
    return session.execute(
        update(LearnerRequest).where(LearnerRequest.id == request_id, LearnerRequest.state == "running",
                                     LearnerRequest.worker_id == worker_id)
        .values(state="failed" if error is not None else "done", result=null() if result is None else result,
                error=error, finished_at=now)
        .execution_options(synchronize_session=False)).rowcount == 1


def forget_requests(session: Session, before: datetime) -> int:
    """Delete the requests created before ``before`` (long answered, expired or abandoned)."""
    return session.execute(delete(LearnerRequest).where(LearnerRequest.created_at < before)).rowcount or 0


# --------------------------------------------------------------------------- workers, balance
def heartbeat(session: Session, worker_id: str, now: datetime, lease_seconds: float) -> None:
    """Say this worker is live until ``now + lease_seconds`` (same expiry as its renewed leases)."""
    expires = now + timedelta(seconds=lease_seconds)
    updated = session.execute(update(Worker).where(Worker.id == worker_id)
                              .values(heartbeat_at=now, expires_at=expires)
                              .execution_options(synchronize_session=False)).rowcount
    if not updated:
        session.execute(insert(Worker).values(id=worker_id, started_at=now, heartbeat_at=now, expires_at=expires))
    # Workers gone for a while (killed: they never said goodbye) are forgotten.
    session.execute(delete(Worker).where(Worker.expires_at < now - timedelta(seconds=10 * lease_seconds)))


def forget_worker(session: Session, worker_id: str) -> None:
    session.execute(delete(Worker).where(Worker.id == worker_id))


def live_workers(session: Session, now: datetime) -> int:
    return session.scalar(select(func.count()).select_from(Worker).where(Worker.expires_at >= now))


def fair_share(devices: int, live: int) -> int:
    """The most devices one of ``live`` workers takes: ceil(devices / live)."""
    return math.ceil(devices / max(1, live))


def share_for(session: Session, now: datetime) -> int:
    """This moment's fair share: ceil(devices with a lease row / live workers)."""
    devices = session.scalar(select(func.count()).select_from(Lease))
    return fair_share(devices, live_workers(session, now))
