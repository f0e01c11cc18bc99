"""Leases and fencing (app.fleet.service) on SQLite and Postgres: claim, renew, expiry and
takeover (each claim increments the epoch), balance, concurrent claims, and a learner whose
lease was taken over: its writes are refused, nothing of it is stored, and the new owner's
model is the uninterrupted one."""

from __future__ import annotations

import threading
import time
import uuid
from datetime import timedelta

import numpy as np
import pytest
from sqlalchemy import delete, func, inspect, select

from app.config import Settings
from app.database import make_engine, make_session_factory, utc_now
from app.devices.models import Device
from app.devices.specs import BUILTIN_SENSOR_SPECS
from app.fleet import service
from app.fleet.models import Lease, Worker
from app.ingest.models import Reading
from app.learning.learner import DeviceLearner
from app.learning.models import Checkpoint
from app.migrations import downgrade, upgrade
from app.monitoring.models import Prediction
from conftest import SMALL_ENGINE, reference_run

LEASE = 10.0


def small_settings(database_url: str, tmp_path) -> Settings:
    engine_settings = {key.removeprefix("HORDEWATCH_").lower(): value for key, value in SMALL_ENGINE.items()}
    return Settings(database_url=database_url, data_dir=tmp_path, **engine_settings)


@pytest.fixture(scope="module")
def db(database_url, tmp_path_factory):
    upgrade(database_url)
    settings = small_settings(database_url, tmp_path_factory.mktemp("fleet"))
    engine = make_engine(settings)
    yield settings, make_session_factory(engine)
    engine.dispose()


@pytest.fixture
def sessions(db):
    """A session factory on an empty fleet: no devices, leases or workers."""
    settings, session_factory = db
    with session_factory() as session:
        session.execute(delete(Worker))
        session.execute(delete(Lease))
        session.execute(delete(Device))
        session.commit()
    return session_factory


def add_devices(session_factory, n: int, settings: Settings | None = None) -> list[int]:
    profile = (settings or Settings()).engine_profile().to_dict()
    with session_factory() as session:
        devices = [Device(name=f"arm-{uuid.uuid4().hex[:8]}", sensor_spec_name="mpl-v3",
                          sensors=BUILTIN_SENSOR_SPECS["mpl-v3"](), engine_profile=profile,
                          ingest_token_sha256=uuid.uuid4().hex) for _ in range(n)]
        session.add_all(devices)
        session.flush()
        ids = [device.id for device in devices]
        service.ensure_leases(session)
        session.commit()
    return ids


def lease_of(session_factory, device_id: int) -> tuple[str | None, int]:
    with session_factory() as session:
        row = session.execute(select(Lease.owner, Lease.epoch).where(Lease.device_id == device_id)).one()
        return row.owner, row.epoch


def test_claim_renew_expiry_and_takeover_increment_the_epoch(sessions):
    (device,) = add_devices(sessions, 1)
    assert lease_of(sessions, device) == (None, 0)
    with sessions() as session:  # the coordinator's clock (Postgres's own on Postgres), timezone-aware
        assert abs((service.database_now(session) - utc_now()).total_seconds()) < 5
    now = utc_now()
    with sessions() as session:
        assert service.claim(session, "a", now, LEASE, 5) == {device: 1}
        session.commit()
    with sessions() as session:  # held and not expired: nobody else gets it
        assert service.claim(session, "b", now + timedelta(seconds=LEASE - 1), LEASE, 5) == {}
        session.commit()
    with sessions() as session:  # renewed at +8: still a's at +15
        assert service.renew(session, "a", {device: 1}, now + timedelta(seconds=8), LEASE) == {}
        session.commit()
    with sessions() as session:
        assert service.claim(session, "b", now + timedelta(seconds=15), LEASE, 5) == {}
        session.commit()
    with sessions() as session:  # expired at +18: b takes it over, epoch 2
        assert service.claim(session, "b", now + timedelta(seconds=18.5), LEASE, 5) == {device: 2}
        session.commit()
    assert lease_of(sessions, device) == ("b", 2)
    with sessions() as session:  # a's renew finds it lost and changes nothing
        assert service.renew(session, "a", {device: 1}, now + timedelta(seconds=19), LEASE) == {device: 1}
        session.commit()
    assert lease_of(sessions, device) == ("b", 2)
    with sessions() as session:  # a's release of an epoch it no longer holds frees nothing
        assert service.release(session, "a", {device: 1}) == 0
        assert service.release(session, "b", {device: 2}) == 1
        session.commit()
    assert lease_of(sessions, device) == (None, 2)
    with sessions() as session:  # released: claimable at once, epoch 3
        assert service.claim(session, "a", now + timedelta(seconds=19), LEASE, 5) == {device: 3}
        session.commit()


def test_the_fence_refuses_every_epoch_but_the_current_and_a_refused_write_changes_nothing(sessions):
    (device,) = add_devices(sessions, 1)
    now = utc_now()
    with sessions() as session:
        service.claim(session, "a", now, LEASE, 1)
        session.commit()
    with sessions() as session:  # an expired lease nobody took is still a's to write with
        service.check_fence(session, device, "a", 1)
        session.commit()
    with sessions() as session:
        service.claim(session, "b", now + timedelta(seconds=2 * LEASE), LEASE, 1)
        session.commit()
    for owner, epoch in (("a", 1), ("b", 1), ("a", 2), ("b", 3)):
        with sessions() as session:
            session.add(Prediction(device_id=device, seq=7, t=0.0, values=b"\0" * 8))
            session.flush()
            with pytest.raises(service.LeaseLost) as refused:
                service.check_fence(session, device, owner, epoch)
            assert (refused.value.found_owner, refused.value.found_epoch) == ("b", 2)
            session.rollback()
    with sessions() as session:
        assert session.scalar(select(func.count()).select_from(Prediction).where(Prediction.device_id == device)) == 0
        service.check_fence(session, device, "b", 2)
        session.commit()
    with sessions() as session:  # a deleted device's lease goes with it: every write is refused
        session.execute(delete(Device).where(Device.id == device))
        session.commit()
    with sessions() as session, pytest.raises(service.LeaseLost, match="no lease"):
        service.check_fence(session, device, "b", 2)


def test_balance_takes_at_most_the_fair_share_of_the_live_workers(sessions):
    add_devices(sessions, 7)
    now = utc_now()
    assert [service.fair_share(7, n) for n in (0, 1, 2, 3, 7, 8)] == [7, 7, 4, 3, 1, 1]
    with sessions() as session:
        for worker in ("a", "b", "c"):
            service.heartbeat(session, worker, now, LEASE)
        session.commit()
    taken = {}
    with sessions() as session:
        assert service.share_for(session, now) == 3
        for worker in ("a", "b", "c"):
            taken[worker] = service.claim(session, worker, now, LEASE, service.share_for(session, now))
        session.commit()
    assert [len(taken[worker]) for worker in "abc"] == [3, 3, 1]
    assert not set(taken["a"]) & set(taken["b"]) and len(set(taken["a"]) | set(taken["b"]) | set(taken["c"])) == 7
    with sessions() as session:  # c leaves: two live workers, a share of 4 each
        service.forget_worker(session, "c")
        assert service.share_for(session, now) == 4
        # a dead worker stops counting when its heartbeat expires (with its leases)
        assert service.live_workers(session, now + timedelta(seconds=LEASE + 1)) == 0
        session.commit()


def test_concurrent_claims_never_give_a_device_to_two_workers(sessions):
    devices = add_devices(sessions, 12)
    start = utc_now()
    results: dict[str, list[dict[int, int]]] = {}
    barrier = threading.Barrier(4)

    def worker(name: str, round_now) -> None:
        barrier.wait()
        got = {}
        for _ in range(6):
            with sessions() as session:
                got.update(service.claim(session, name, round_now, LEASE, 2))
                session.commit()
        results.setdefault(name, []).append(got)

    for round_number in range(2):  # then all expire and are taken again: epoch 2 everywhere
        round_now = start + timedelta(seconds=round_number * 2 * LEASE)
        threads = [threading.Thread(target=worker, args=(f"w{i}", round_now)) for i in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        claimed = [results[f"w{i}"][round_number] for i in range(4)]
        owners = {}
        for i, got in enumerate(claimed):
            for device_id, epoch in got.items():
                assert device_id not in owners, f"device {device_id} claimed twice in round {round_number}"
                owners[device_id] = (f"w{i}", epoch)
        assert sorted(owners) == devices
        assert {epoch for _owner, epoch in owners.values()} == {round_number + 1}
        for device_id, (owner, epoch) in owners.items():
            assert lease_of(sessions, device_id) == (owner, epoch)


def test_a_new_device_notifies_listening_workers_on_postgres(db, sessions, database_url):
    settings, _ = db
    with sessions() as session:
        dialect = session.get_bind().dialect.name
    if dialect != "postgresql":  # SQLite: nothing to listen on, workers poll
        with sessions() as session:
            service.notify_devices_changed(session)
            session.commit()
        return
    import psycopg
    from sqlalchemy.engine import make_url

    libpq = make_url(database_url).set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(libpq, autocommit=True) as listener:
        listener.execute(f"LISTEN {service.DEVICES_CHANNEL}")
        with sessions() as session:
            service.notify_devices_changed(session)
            session.commit()
        notices = list(listener.notifies(timeout=5.0, stop_after=1))
    assert [notice.channel for notice in notices] == [service.DEVICES_CHANNEL]


# ------------------------------------------------------------------ a learner that is fenced
def add_readings(session_factory, device_id: int, frames) -> None:
    with session_factory() as session:
        session.add_all([Reading(device_id=device_id, seq=frame.seq, t=frame.t,
                                 values=np.asarray(frame.values, dtype="<f8").tobytes(), received_at=utc_now())
                         for frame in frames])
        session.commit()


def wait_for(condition, timeout: float = 30.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def derived(session_factory, device_id: int) -> tuple:
    with session_factory() as session:
        predictions = dict(session.execute(select(Prediction.seq, Prediction.values)
                                           .where(Prediction.device_id == device_id)).all())
        checkpoints = session.execute(select(Checkpoint.id, Checkpoint.seq, Checkpoint.state_sha256)
                                      .where(Checkpoint.device_id == device_id).order_by(Checkpoint.id)).all()
        return predictions, [tuple(row) for row in checkpoints]


def test_a_learner_whose_lease_was_taken_writes_nothing_and_the_new_owner_continues_exactly(db, sessions,
                                                                                         mpl_session):
    settings, _ = db
    (device_id,) = add_devices(sessions, 1, settings)
    with sessions() as session:
        device = session.get(Device, device_id)
        device_dict = {"sensors": device.sensors, "engine_profile": device.engine_profile}
    frames = mpl_session.frames(0, 330)
    add_readings(sessions, device_id, frames[:230])
    now = utc_now()
    with sessions() as session:
        (epoch,) = service.claim(session, "a", now, LEASE, 1).values()
        session.commit()
    old = DeviceLearner(device_id, device_dict["sensors"], device_dict["engine_profile"], settings, sessions,
                        fence=service.Fence(device_id, "a", epoch))
    old.start()
    wait_for(lambda: old.learned_seq == 229 and old.state == "learning", what="the first owner to learn 230 readings")
    before = derived(sessions, device_id)
    assert len(before[0]) == 230 and before[1], "predictions and a checkpoint (every 100 steps) were stored"

    with sessions() as session:  # b takes the device over (a's lease expired: a paused, say)
        (new_epoch,) = service.claim(session, "b", now + timedelta(seconds=2 * LEASE), LEASE, 1).values()
        session.commit()
    assert new_epoch == epoch + 1
    add_readings(sessions, device_id, frames[230:])
    old.notify()
    wait_for(lambda: old.state == "fenced", what="the old owner's write to be refused")
    assert old.writes_refused == 1 and "write refused" in old.error
    assert derived(sessions, device_id) == before, "a refused write left something behind"
    assert not old.is_alive()

    new = DeviceLearner(device_id, device_dict["sensors"], device_dict["engine_profile"], settings, sessions,
                        fence=service.Fence(device_id, "b", new_epoch))
    new.start()
    wait_for(lambda: new.learned_seq == frames[-1].seq, what="the new owner to learn everything")
    new.stop()
    assert new.state == "stopped" and new.writes_refused == 0
    reference = reference_run(device_dict, frames)
    assert new.snapshot().state_sha256 == reference.digest()
    predictions, checkpoints = derived(sessions, device_id)
    assert checkpoints[-1][1:] == (frames[-1].seq, reference.digest())
    assert sorted(predictions) == list(range(len(frames)))
    for seq, values in predictions.items():
        assert values == reference.predictions[seq].astype("<f8").tobytes(), seq


def test_deleting_a_device_while_its_learner_writes_neither_fails_nor_leaves_rows(db, sessions, mpl_session):
    """The deletion cascades to the lease; the learner's next write is refused (or it had
    nothing left to write). Neither side deadlocks or errs, at whatever moment the deletion
    comes (the fence takes the device row before the lease, as the deletion's cascade does)."""
    settings, _ = db
    frames = mpl_session.frames(0, 330)
    for delay in (0.0, 0.05, 0.15, 0.3):
        (device_id,) = add_devices(sessions, 1, settings)
        with sessions() as session:
            device = session.get(Device, device_id)
            sensors, profile = device.sensors, device.engine_profile
        add_readings(sessions, device_id, frames)
        with sessions() as session:
            (epoch,) = service.claim(session, "a", utc_now(), LEASE, 1).values()
            session.commit()
        learner = DeviceLearner(device_id, sensors, profile, settings, sessions,
                                fence=service.Fence(device_id, "a", epoch))
        learner.start()
        time.sleep(delay)
        with sessions() as session:
            session.execute(delete(Device).where(Device.id == device_id))
            session.commit()
        learner.notify()
        learner.stop(timeout=30)
        assert not learner.is_alive()
        assert learner.state in ("fenced", "stopped"), (delay, learner.state, learner.error)
        assert learner.state == "stopped" or "write refused" in learner.error
        predictions, checkpoints = derived(sessions, device_id)
        assert predictions == {} and checkpoints == [], delay
        with sessions() as session:
            assert session.scalar(select(func.count()).select_from(Lease).where(Lease.device_id == device_id)) == 0


def test_0006_down_and_up_again(database_url, db):
    """Below 0006 there are no leases; up again they are empty (runs last: it drops the tables)."""
    downgrade(database_url, "0005")
    _, session_factory = db
    with session_factory() as session:
        tables = set(inspect(session.get_bind()).get_table_names())
    assert not {"leases", "workers"} & tables and "checkpoints" in tables
    upgrade(database_url)
    with session_factory() as session:
        assert session.scalar(select(func.count()).select_from(Lease)) == 0


class CountingSlots:
    """A semaphore that remembers how many holders it had at most, and how often it was taken."""

    def __init__(self, slots: int):
        self._semaphore = threading.Semaphore(slots)
        self._lock = threading.Lock()
        self.holders = self.most_holders = self.acquisitions = 0

    def acquire(self):
        self._semaphore.acquire()
        with self._lock:
            self.holders += 1
            self.acquisitions += 1
            self.most_holders = max(self.most_holders, self.holders)
        time.sleep(0.002)  # widen the window a second holder would be seen in

    def release(self):
        with self._lock:
            self.holders -= 1
        self._semaphore.release()

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc_info):
        self.release()


@pytest.mark.parametrize("gather_seconds", [0.0, 0.05], ids=["own-commits", "group-commits"])
def test_learners_sharing_one_chunk_slot_learn_one_at_a_time_and_exactly(db, sessions, mpl_session, gather_seconds):
    """HORDEWATCH_LEARNER_SLOTS (LearnerPool's chunk slots, the learner's invariant 7): with one
    slot, three learners with a backlog each are never in a chunk together, and each ends with
    the model of an uninterrupted run; with group commits a learner gives its slot up while it
    waits for the commit (else the three would take turns of one gather time each)."""
    from app.learning.derived import DerivedWriter

    settings, _ = db
    frames = mpl_session.frames(0, 300)
    device_ids = add_devices(sessions, 3, settings)
    slots = CountingSlots(1)
    writer = DerivedWriter(sessions, gather_seconds) if gather_seconds > 0 else None
    learners = []
    for device_id in device_ids:
        add_readings(sessions, device_id, frames)
        with sessions() as session:
            device = session.get(Device, device_id)
            sensors, profile = device.sensors, device.engine_profile
        learners.append(DeviceLearner(device_id, sensors, profile, settings, sessions, derived_writer=writer,
                                      chunk_slots=slots))
    try:
        for learner in learners:
            learner.start()
        for learner in learners:
            wait_for(lambda: learner.learned_seq == frames[-1].seq, what=f"device {learner.device_id} to learn")
    finally:
        for learner in learners:
            learner.stop(timeout=30)
        if writer is not None:
            writer.stop()
    assert slots.most_holders == 1 and slots.holders == 0
    assert slots.acquisitions >= 3 * -(-len(frames) // settings.learn_chunk_readings)
    for learner in learners:
        reference = reference_run({"sensors": learner.sensors, "engine_profile": learner.profile}, frames)
        assert learner.snapshot().state_sha256 == reference.digest(), learner.device_id


def test_the_learner_slots_setting_is_bounded():
    from app.learning.pool import learner_slots_for

    assert Settings(learner_slots=0).learner_slots == 0  # no bound
    for value in (-1, 1025, "two"):
        with pytest.raises(ValueError, match="learner_slots"):
            Settings(learner_slots=value)
    # 'auto', the default: one slot for a small engine, two for the paper's
    assert Settings().learner_slots == "auto" and learner_slots_for(Settings()) == 1
    assert learner_slots_for(Settings(engine_prototypes=30_000)) == 2
    assert learner_slots_for(Settings(engine_prototypes=30_000, learner_slots=1)) == 1
    assert learner_slots_for(Settings(learner_slots=3)) == 3
    # a worker process on Postgres: two at any engine size; on SQLite, and the server's own learners: as above
    assert learner_slots_for(Settings(), worker_database="postgresql") == 2
    assert learner_slots_for(Settings(), worker_database="sqlite") == 1
    assert learner_slots_for(Settings(learner_slots=1), worker_database="postgresql") == 1


def test_a_worker_takes_the_learner_slots_of_its_database(db):
    """FleetWorker builds its pool with learner_slots_for(settings, its dialect): what 'auto' means
    depends on the database the worker is on (2 on Postgres, 1 on SQLite at the default engine)."""
    from app.fleet.worker import FleetWorker

    settings, _ = db
    settings = settings.model_copy(update={"learner_slots": "auto", "engine_prototypes": 4000})
    worker = FleetWorker(settings)
    try:
        expected = 2 if worker.engine.dialect.name == "postgresql" else 1
        assert worker.pool.slots == expected
        assert worker.pool.chunk_slots.acquire(blocking=False)
        assert worker.pool.chunk_slots.acquire(blocking=False) == (expected == 2)
    finally:
        worker.notifier.stop(timeout=1.0)
        worker._answers.shutdown()
        worker.engine.dispose()


@pytest.mark.parametrize("variable, refused, accepted", [
    # The log writer's wait for more appends (app.ingest): 0 to 1 s, finite.
    ("HORDEWATCH_LOG_GATHER_SECONDS", ["-1", "2", "inf", "nan", "abc"], ["0", "0.005", "1"]),
    # The derived writer's group commits: 0 to 1 s, finite (each chunk waits up to this long).
    ("HORDEWATCH_DERIVED_GATHER_SECONDS", ["-1", "2", "3600", "inf", "nan", "abc"], ["0", "0.005", "1"]),
], ids=["log", "derived"])
def test_the_gather_settings_are_bounded_and_a_bad_one_is_refused_naming_its_variable(monkeypatch, variable,
                                                                                       refused, accepted):
    from pydantic import ValidationError

    from app.config import describe_settings_error

    field = variable.removeprefix("HORDEWATCH_").lower()
    for value in refused:
        monkeypatch.setenv(variable, value)
        with pytest.raises(ValidationError, match=field) as error:
            Settings(_env_file=None)
        # What `hordewatch serve` prints before it exits: the variable, the problem, the value.
        (line,) = describe_settings_error(error.value).splitlines()
        assert line.startswith(f"{variable}: Input should be ") and line.endswith(f"(got {value!r})"), line
    for value in accepted:
        monkeypatch.setenv(variable, value)
        assert getattr(Settings(_env_file=None), field) == float(value)


def test_a_chunk_slot_is_given_up_for_the_group_commit_and_taken_again_only_when_asked():
    """app.learning.learner.ChunkSlot: one acquisition per chunk, none after the group commit
    unless a checkpoint is due (learner invariant 7)."""
    import threading

    from app.learning.learner import ChunkSlot

    semaphore = threading.Semaphore(1)
    with ChunkSlot(semaphore) as slot:
        assert slot.held and not semaphore.acquire(blocking=False)  # taken on entry
        slot.give_up()
        assert not slot.held and semaphore.acquire(blocking=False)  # free for another learner
        semaphore.release()
        slot.give_up()  # twice: still released once
        assert semaphore.acquire(blocking=False)
        semaphore.release()
    assert semaphore.acquire(blocking=False)  # exit after a give-up releases nothing more
    semaphore.release()
    with ChunkSlot(semaphore) as slot:
        slot.give_up()
        slot.take()  # a checkpoint due: taken again
        assert slot.held and not semaphore.acquire(blocking=False)
    assert semaphore.acquire(blocking=False)  # and released on exit
    semaphore.release()
    with ChunkSlot(None) as slot:  # no bound: nothing to take
        slot.take()
        slot.give_up()
        assert not slot.held
