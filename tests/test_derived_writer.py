"""The group commit of learners' derived writes (app.learning.derived) and the batched lease check
(app.fleet.service.check_fences), on SQLite and Postgres: in one shared transaction a write whose
lease was taken over is refused and stores nothing, the others are committed; a failing body is
its own learner's failure only."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from sqlalchemy import func, select

from app.fleet import service
from app.fleet.service import Fence, LeaseLost
from app.learning.derived import DerivedWriter
from app.monitoring.models import Prediction
from app.monitoring.service import prediction_row
from test_fleet_leases import add_devices, db, sessions  # noqa: F401  (the fixtures)


def claim_all(sessions, worker: str, n: int) -> dict[int, int]:
    with sessions() as session:
        claimed = service.claim(session, worker, service.database_now(session), 30.0, n)
        session.commit()
    return claimed


def predictions_of(sessions, device_id: int) -> list[int]:
    with sessions() as session:
        return list(session.scalars(select(Prediction.seq).where(Prediction.device_id == device_id)
                                    .order_by(Prediction.seq)))


def rows(device_id: int, seqs) -> list[dict]:
    return [prediction_row(device_id, seq, seq * 0.25, np.full(3, float(seq))) for seq in seqs]


def test_check_fences_finds_each_lost_lease(sessions):
    devices = add_devices(sessions, 3)
    epochs = claim_all(sessions, "w1", 3)
    with sessions() as session:  # device 1 taken over by w2 (its lease expired)
        session.execute(service.update(service.Lease).where(service.Lease.device_id == devices[1])
                        .values(owner="w2", epoch=service.Lease.epoch + 1))
        session.commit()
    fences = [Fence(device_id, "w1", epochs[device_id]) for device_id in devices]
    with sessions() as session:
        checked = service.check_fences(session, fences)
        session.rollback()
    assert checked[devices[0]] is None and checked[devices[2]] is None
    lost = checked[devices[1]]
    assert isinstance(lost, LeaseLost) and lost.found_owner == "w2" and lost.found_epoch == epochs[devices[1]] + 1


def test_one_refused_write_in_a_shared_transaction_stores_nothing_and_the_others_commit(sessions):
    devices = add_devices(sessions, 3)
    epochs = claim_all(sessions, "w1", 3)
    stale = Fence(devices[1], "w1", epochs[devices[1]] - 1)  # an epoch the lease has left behind
    writer = DerivedWriter(sessions, gather_seconds=0.5)
    outcomes: dict[int, object] = {}

    def learner(device_id: int, fence: Fence) -> None:
        try:
            outcomes[device_id] = writer.submit(fence, lambda session: f"body {device_id}", 3,
                                                rows(device_id, range(3)), [])
        except Exception as error:
            outcomes[device_id] = error

    threads = [threading.Thread(target=learner, args=(devices[0], Fence(devices[0], "w1", epochs[devices[0]]))),
               threading.Thread(target=learner, args=(devices[1], stale)),
               threading.Thread(target=learner, args=(devices[2], Fence(devices[2], "w1", epochs[devices[2]])))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    writer.stop()
    assert writer.commits == 1 and writer.writes == 3  # gathered into one transaction
    assert outcomes[devices[0]] == f"body {devices[0]}" and outcomes[devices[2]] == f"body {devices[2]}"
    assert isinstance(outcomes[devices[1]], LeaseLost)
    assert predictions_of(sessions, devices[0]) == [0, 1, 2] == predictions_of(sessions, devices[2])
    assert predictions_of(sessions, devices[1]) == []


def test_a_failing_body_fails_its_own_write_only(sessions):
    devices = add_devices(sessions, 2)
    epochs = claim_all(sessions, "w1", 2)
    writer = DerivedWriter(sessions, gather_seconds=0.5)
    outcomes: dict[int, object] = {}

    def body_of(device_id: int):
        def body(session):
            if device_id == devices[0]:
                raise RuntimeError("a bug in one learner's alerts")
            return "ok"
        return body

    def learner(device_id: int) -> None:
        try:
            outcomes[device_id] = writer.submit(Fence(device_id, "w1", epochs[device_id]), body_of(device_id), 2,
                                                rows(device_id, range(2)), [])
        except Exception as error:
            outcomes[device_id] = error

    threads = [threading.Thread(target=learner, args=(device_id,)) for device_id in devices]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    writer.stop()
    assert isinstance(outcomes[devices[0]], RuntimeError) and outcomes[devices[1]] == "ok"
    assert predictions_of(sessions, devices[0]) == []  # its transaction rolled back whole
    assert predictions_of(sessions, devices[1]) == [0, 1]
    with sessions() as session:
        assert session.scalar(select(func.count()).select_from(Prediction)
                              .where(Prediction.device_id.in_(devices))) == 2


def test_after_stop_a_write_commits_on_its_own(sessions):
    (device,) = add_devices(sessions, 1)
    epochs = claim_all(sessions, "w1", 1)
    writer = DerivedWriter(sessions, gather_seconds=0.0)
    writer.stop()
    assert writer.submit(Fence(device, "w1", epochs[device]), None, 1, rows(device, [5]), []) is None
    assert predictions_of(sessions, device) == [5]
    with pytest.raises(LeaseLost):
        writer.submit(Fence(device, "w1", epochs[device] + 7), None, 1, rows(device, [6]), [])
    assert predictions_of(sessions, device) == [5]


def test_while_the_quiet_is_held_no_shared_transaction_opens_and_learners_wait_for_its_end(sessions):
    """The worker's lease poll holds the quiet around its write transaction (SQLite): the derived
    writer opens none meanwhile, and a learner's wait_quiet returns only once it is let go."""
    (device,) = add_devices(sessions, 1)
    epochs = claim_all(sessions, "w1", 1)
    writer = DerivedWriter(sessions, gather_seconds=0.0)
    writer.start()
    let_go = threading.Event()
    waited, submitted = [], []
    try:
        with writer.quiet():
            learner = threading.Thread(target=lambda: (writer.wait_quiet(timeout=60), waited.append(let_go.is_set())))
            submitter = threading.Thread(target=lambda: submitted.append(
                writer.submit(Fence(device, "w1", epochs[device]), None, 1, rows(device, [3]), [])))
            learner.start()
            submitter.start()
            submitter.join(0.5)
            assert learner.is_alive() and submitter.is_alive()  # both held
            assert predictions_of(sessions, device) == []  # nothing committed while the quiet is held
            let_go.set()
        learner.join(30)
        submitter.join(30)
        assert waited == [True] and submitted == [None]
        assert predictions_of(sessions, device) == [3]
        writer.wait_quiet(timeout=60)  # nothing held: at once
        with writer.quiet():  # held past a learner's timeout: it goes on anyway
            timed_out = threading.Thread(target=writer.wait_quiet, kwargs={"timeout": 0.05})
            timed_out.start()
            timed_out.join(30)
            assert not timed_out.is_alive()
    finally:
        let_go.set()
        writer.stop()
