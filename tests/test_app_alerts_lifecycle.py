"""The alert lifecycle against a real database (SQLite and Postgres): pending, firing,
resolved in device time, replay, the one-open-alert index under concurrency, no-data."""

from __future__ import annotations

import threading
import time
import uuid
from datetime import datetime, timedelta, timezone

import pytest
from sqlalchemy import event, select, text
from sqlalchemy.exc import IntegrityError

from app.alerts.models import Alert
from app.alerts.service import Condition, clear_no_data, observe_conditions, raise_no_data
from app.alerts.watcher import check_no_data
from app.database import make_session_factory
from app.devices.models import Device
from app.ingest.models import Reading
from conftest import add_bare_device

T0 = datetime(2026, 3, 1, 12, 0, tzinfo=timezone.utc)
DETECTOR_KINDS = {"rising", "falling"}
PENDING, RESOLVE = 60.0, 120.0


def at(seconds: float) -> datetime:
    return T0 + timedelta(seconds=seconds)


def rising(*sensors: str, severity: str = "warning", statistic: float = 3.0) -> Condition:
    return Condition("rising", tuple(sensors), severity, statistic, 2.5, 0.001, 1)


@pytest.fixture(scope="module")
def engine(migrated_engine):
    return migrated_engine


@pytest.fixture(scope="module")
def db(engine):
    return make_session_factory(engine)


@pytest.fixture
def device_id(db) -> int:
    return add_bare_device(db)


def observe(db, device_id, conditions, t, kinds=DETECTOR_KINDS, now=None):
    with db() as session:
        transitions = observe_conditions(session, device_id, conditions, kinds, t, now or at(t), PENDING, RESOLVE)
        session.commit()
    return transitions


def alerts_of(db, device_id) -> list[Alert]:
    with db() as session:
        return list(session.scalars(select(Alert).where(Alert.device_id == device_id).order_by(Alert.id)))


def rows_of(db, device_id) -> list[dict]:
    return [{column: getattr(alert, column) for column in Alert.__table__.columns.keys()}
            for alert in alerts_of(db, device_id)]


def states(transitions) -> list[tuple]:
    return [(transition.alert_id, transition.old_state, transition.new_state) for transition in transitions]


def test_pending_fires_after_pending_seconds_of_device_time_and_resolves_after_clearing(db, device_id):
    opened = observe(db, device_id, [rising("elbow_velocity", "elbow_position")], 0.0)
    [alert] = alerts_of(db, device_id)
    assert states(opened) == [(alert.id, None, "pending")]
    assert alert.sensors == ["elbow_position", "elbow_velocity"] and alert.sensors_key == "elbow_position,elbow_velocity"
    assert (alert.started_t, alert.started_at, alert.fired_at, alert.state) == (0.0, at(0), None, "pending")
    assert opened[0].device_name.startswith("arm-") and "elbow_position" in alert.summary

    # Repeats update the same alert; severity keeps the highest seen, the statistic the latest.
    assert observe(db, device_id, [rising("elbow_position", "elbow_velocity", severity="critical",
                                          statistic=7.0)], 30.0) == []
    assert observe(db, device_id, [rising("elbow_position", "elbow_velocity", statistic=4.0)], 59.5) == []
    [alert] = alerts_of(db, device_id)
    assert (alert.state, alert.severity, alert.statistic, alert.last_seen_t) == ("pending", "critical", 4.0, 59.5)

    # Wall-clock time is irrelevant: an hour later but only 60 s of device time, it fires.
    fired = observe(db, device_id, [rising("elbow_position", "elbow_velocity")], 60.0, now=at(3600))
    [alert] = alerts_of(db, device_id)
    assert states(fired) == [(alert.id, "pending", "firing")] and alert.fired_at == at(3600)
    assert fired[0].severity == "critical" and fired[0].fired_at == at(3600)

    # Absent for less than resolve_seconds of device time: still firing.
    assert observe(db, device_id, [], 60.0 + RESOLVE - 0.5) == []
    assert alerts_of(db, device_id)[0].state == "firing"
    resolved = observe(db, device_id, [], 60.0 + RESOLVE)
    [alert] = alerts_of(db, device_id)
    assert states(resolved) == [(alert.id, "firing", "resolved")]
    assert (alert.resolved_t, alert.resolved_at, alert.last_seen_t) == (180.0, at(180), 60.0)

    # The condition again: a new alert, the resolved one stays as it was.
    again = observe(db, device_id, [rising("elbow_position", "elbow_velocity")], 200.0)
    old, new = alerts_of(db, device_id)
    assert old.id == alert.id and old.state == "resolved" and states(again) == [(new.id, None, "pending")]


def test_pending_that_clears_resolves_without_firing(db, device_id):
    observe(db, device_id, [rising("wrist_load")], 0.0)
    observe(db, device_id, [rising("wrist_load")], 10.0)
    assert observe(db, device_id, [], 10.0 + RESOLVE - 1) == []
    transitions = observe(db, device_id, [], 10.0 + RESOLVE)
    [alert] = alerts_of(db, device_id)
    assert states(transitions) == [(alert.id, "pending", "resolved")]
    assert alert.fired_at is None and alert.state == "resolved"


def test_kinds_and_sensors_are_separate_alerts_and_other_kinds_are_untouched(db, device_id):
    observe(db, device_id, [rising("a"), rising("a", "b"),
                            Condition("falling", ("a",), "critical", -4.0, 2.5, None, None)], 0.0)
    assert sorted((a.kind, a.sensors_key) for a in alerts_of(db, device_id)) == [
        ("falling", "a"), ("rising", "a"), ("rising", "a,b")]
    # An evaluation of rising only: the falling alert is not "absent".
    transitions = observe(db, device_id, [], 500.0, kinds={"rising"})
    assert sorted(t.sensors for t in transitions) == [("a",), ("a", "b")]
    assert {(a.kind, a.state) for a in alerts_of(db, device_id)} == {("rising", "resolved"), ("falling", "pending")}


def test_condition_validation_names_the_problem(db, device_id):
    with pytest.raises(ValueError, match="unknown alert kind 'jammed'"):
        Condition("jammed", ("a",), "warning", 1.0, 1.0, None, None)
    with pytest.raises(ValueError, match="unknown severity 'major'"):
        Condition("rising", ("a",), "major", 1.0, 1.0, None, None)
    with db() as session, pytest.raises(ValueError, match="kinds is"):
        observe_conditions(session, device_id, [rising("a")], {"falling"}, 0.0, at(0), PENDING, RESOLVE)
    with db() as session, pytest.raises(ValueError, match="timezone-aware"):
        observe_conditions(session, device_id, [rising("a")], DETECTOR_KINDS, 0.0, datetime(2026, 1, 1),
                           PENDING, RESOLVE)


SCRIPT = [  # (device t, sensors of the rising condition or None)
    (0.0, ("x",)), (20.0, ("x",)), (40.0, ("x", "y")), (65.0, ("x",)), (70.0, None), (100.0, ("x", "y")),
    (150.0, None), (190.0, None), (200.0, None), (230.0, ("x",)), (300.0, ("x",)),
]


def run_script(db, device_id, script, wall_offset: float = 0.0) -> list:
    transitions = []
    for t, sensors in script:
        conditions = [rising(*sensors, statistic=3.0 + t / 100)] if sensors else []
        transitions += observe(db, device_id, conditions, t, now=at(t + wall_offset))
    return transitions


def test_replay_after_a_crash_changes_nothing(db, device_id):
    first = run_script(db, device_id, SCRIPT)
    assert {(t.sensors, t.new_state) for t in first} >= {(("x",), "firing"), (("x",), "resolved"),
                                                          (("x", "y"), "resolved")}
    stored = rows_of(db, device_id)
    # The same device time observed twice:
    assert observe(db, device_id, [rising("x", statistic=6.0)], 300.0, now=at(9999)) == []
    # A learner restarted from an old checkpoint replays everything, a day later by the wall clock:
    assert run_script(db, device_id, SCRIPT, wall_offset=86400) == []
    assert run_script(db, device_id, SCRIPT[5:], wall_offset=2 * 86400) == []
    assert rows_of(db, device_id) == stored


def test_the_index_allows_one_open_alert_per_key(db, device_id):
    def add(state: str, key: str = "s") -> None:
        with db() as session:
            session.add(Alert(device_id=device_id, kind="rising", severity="warning", state=state, sensors=[key],
                              sensors_key=key, statistic=1.0, threshold=1.0, started_t=0.0, last_seen_t=0.0,
                              started_at=at(0), last_seen_at=at(0), summary="test"))
            session.commit()

    add("resolved")
    add("resolved")  # any number of resolved ones
    add("pending")
    for state in ("pending", "firing"):
        with pytest.raises(IntegrityError):
            add(state)
    add("firing", key="t")  # another sensors key
    assert sorted((a.sensors_key, a.state) for a in alerts_of(db, device_id)) == [
        ("s", "pending"), ("s", "resolved"), ("s", "resolved"), ("t", "firing")]


class InsertGate:
    """Holds one thread's INSERT INTO alerts until released, and says when it got there."""

    def __init__(self, engine, thread_name: str):
        self.engine, self.thread_name = engine, thread_name
        self.reached, self.release = threading.Event(), threading.Event()

    def __call__(self, conn, cursor, statement, parameters, context, executemany):
        if threading.current_thread().name == self.thread_name and statement.lstrip().startswith("INSERT INTO alerts"):
            self.reached.set()
            assert self.release.wait(60)

    def __enter__(self):
        event.listen(self.engine, "before_cursor_execute", self)
        return self

    def __exit__(self, *exc):
        event.remove(self.engine, "before_cursor_execute", self)


def run_in_thread(name: str, function) -> tuple[threading.Thread, dict]:
    outcome: dict = {}

    def target():
        try:
            outcome["value"] = function()
        except BaseException as error:  # reported by the test, not lost in the thread
            outcome["error"] = error

    thread = threading.Thread(target=target, name=name)
    thread.start()
    return thread, outcome


def test_loser_of_a_race_updates_the_winners_alert(engine, db, device_id):
    """B reads "no open alert", then A opens one and commits, then B inserts: B must update A's."""
    with InsertGate(engine, "observer-b") as gate:
        thread_b, b = run_in_thread("observer-b", lambda: observe(db, device_id, [rising("k", statistic=9.0)], 5.0))
        assert gate.reached.wait(60)
        opened = observe(db, device_id, [rising("k", statistic=3.0)], 1.0)
        gate.release.set()
        thread_b.join(60)
    assert "error" not in b, b.get("error")
    [alert] = alerts_of(db, device_id)
    assert states(opened) == [(alert.id, None, "pending")] and b["value"] == []
    assert (alert.statistic, alert.last_seen_t, alert.started_t) == (9.0, 5.0, 1.0)


def _someone_waits_to_insert_an_alert(db) -> bool:
    with db() as session:
        return bool(session.scalar(text(
            "SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() "
            "AND wait_event_type = 'Lock' AND query LIKE 'INSERT INTO alerts%'")))


def test_truly_concurrent_open_waits_for_the_other_transaction(engine, db, device_id, database_url):
    """A has inserted (not committed) when B inserts the same key: B blocks on A's transaction
    (Postgres: on A's index entry; SQLite: on the write lock), then updates A's alert."""
    with db() as session_a:
        opened = observe_conditions(session_a, device_id, [rising("m", statistic=3.0)], DETECTOR_KINDS, 1.0,
                                    at(1), PENDING, RESOLVE)
        with InsertGate(engine, "observer-b") as gate:
            gate.release.set()  # only to know when B got to its INSERT
            thread_b, b = run_in_thread("observer-b",
                                        lambda: observe(db, device_id, [rising("m", statistic=8.0)], 2.0))
            assert gate.reached.wait(60)
            if database_url.startswith("postgresql"):
                deadline = time.monotonic() + 30
                while not _someone_waits_to_insert_an_alert(db):
                    assert time.monotonic() < deadline, "B never waited for A's uncommitted alert"
                    time.sleep(0.02)
            else:
                thread_b.join(0.5)
            assert thread_b.is_alive(), f"B did not wait for A's transaction: {b}"
            session_a.commit()
            thread_b.join(60)
    assert "error" not in b, b.get("error")
    [alert] = alerts_of(db, device_id)
    assert states(opened) == [(alert.id, None, "pending")] and b["value"] == []
    assert (alert.statistic, alert.last_seen_t) == (8.0, 2.0)


def test_many_threads_opening_one_alert_make_exactly_one(db):
    for round_ in range(3):
        with db() as session:
            device = Device(name=f"race-{uuid.uuid4().hex[:8]}", sensor_spec_name="custom", sensors=[],
                            engine_profile={}, ingest_token_sha256=uuid.uuid4().hex)
            session.add(device)
            session.commit()
            device_id = device.id
        barrier = threading.Barrier(6)

        def contender(index: int):
            barrier.wait(30)
            return observe(db, device_id, [rising("p", "q", statistic=float(index))], float(index))

        threads = [run_in_thread(f"contender-{i}", lambda i=i: contender(i)) for i in range(6)]
        for thread, _ in threads:
            thread.join(120)
        errors = [outcome["error"] for _, outcome in threads if "error" in outcome]
        assert errors == []
        [alert] = alerts_of(db, device_id)
        opened = [t for _, outcome in threads for t in outcome["value"]]
        assert states(opened) == [(alert.id, None, "pending")], round_
        assert alert.state == "pending"


# ------------------------------------------------------------------------------ no data
def add_reading(db, device_id: int, seq: int, t: float, received_at: datetime) -> None:
    with db() as session:
        session.add(Reading(device_id=device_id, seq=seq, t=t, values=b"", received_at=received_at))
        session.commit()


def check(db, device_id: int, now: datetime, watching_since: datetime = T0 - timedelta(hours=1)):
    """One check of every device; what changed for this one."""
    with db() as session:
        transitions = check_no_data(session, now, 60.0, watching_since)
        session.commit()
    return [(t.device_id, t.old_state, t.new_state) for t in transitions if t.device_id == device_id]


def test_no_data_fires_for_a_silent_device_and_resolves_when_it_streams_again(db, device_id):
    assert check(db, device_id, at(1000)) == []  # never streamed: not silent
    add_reading(db, device_id, 0, 5.0, at(0))
    assert check(db, device_id, at(59)) == []
    assert check(db, device_id, at(61)) == [(device_id, None, "firing")]
    [alert] = alerts_of(db, device_id)
    assert (alert.kind, alert.state, alert.sensors, alert.started_t, alert.fired_at) == (
        "no_data", "firing", [], 5.0, at(61))
    assert alert.statistic == pytest.approx(61.0) and alert.threshold == 60.0
    assert check(db, device_id, at(90)) == []  # still silent: the same alert
    add_reading(db, device_id, 1, 6.0, at(100))
    assert check(db, device_id, at(101)) == [(device_id, "firing", "resolved")]
    [alert] = alerts_of(db, device_id)
    assert (alert.state, alert.resolved_t, alert.resolved_at) == ("resolved", 6.0, at(101))
    assert check(db, device_id, at(150)) == []
    assert check(db, device_id, at(161)) == [(device_id, None, "firing")]  # silent again: a new alert
    assert [a.state for a in alerts_of(db, device_id)] == ["resolved", "firing"]


def test_no_data_counts_silence_from_when_the_watcher_started(db, device_id):
    add_reading(db, device_id, 0, 1.0, at(0))
    assert check(db, device_id, at(100), watching_since=at(90)) == []  # the server just started: devices reconnect
    assert check(db, device_id, at(151), watching_since=at(90)) == [(device_id, None, "firing")]


def test_raise_and_clear_no_data_are_idempotent(db, device_id):
    with db() as session:
        first = raise_no_data(session, device_id, at(0), 70.0, 60.0, 3.0)
        again = raise_no_data(session, device_id, at(5), 75.0, 60.0, 3.0)
        session.commit()
    assert first.new_state == "firing" and again is None
    with db() as session:
        resolved = clear_no_data(session, device_id, at(10), 4.0)
        session.commit()
    with db() as session:
        assert clear_no_data(session, device_id, at(11), 5.0) is None
    assert resolved.old_state == "firing" and [a.state for a in alerts_of(db, device_id)] == ["resolved"]
