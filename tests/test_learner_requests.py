"""DeviceLearner.request (the learner's invariant 8) on SQLite and Postgres: a request is either
run by the learner's thread or failed at once with the learner's state and error, never left for
its caller's timeout (120 s in the learning service, then an empty error): after a stop, in the
race between request's check and the thread's end, and on a fenced learner (its lease taken over),
whose queued and later requests fail with the fence's refusal."""

from __future__ import annotations

import concurrent.futures
import queue
import sys
import threading
import time
from datetime import timedelta

import pytest

from app.database import utc_now
from app.devices.models import Device
from app.fleet import service
from app.fleet.service import LeaseLost
from app.learning.learner import DeviceLearner
from test_fleet_leases import LEASE, add_devices, db, sessions  # noqa: F401  (db, sessions: the fixtures)

STOPS = 10  # learners stopped under a stream of requests (the loop test)


@pytest.fixture
def device(db, sessions):
    """A new device (with its free lease) on an empty fleet: its id, sensors and engine profile."""
    settings, _ = db
    (device_id,) = add_devices(sessions, 1, settings)
    with sessions() as session:
        row = session.get(Device, device_id)
        return device_id, row.sensors, row.engine_profile


def learning(db, device, **kwargs) -> DeviceLearner:
    """A started learner of ``device`` that has restored and looked at its (empty) log."""
    settings, sessions = db
    device_id, sensors, profile = device
    learner = DeviceLearner(device_id, sensors, profile, settings, sessions, **kwargs)
    learner.start()
    deadline = time.monotonic() + 30
    while learner.state != "learning":
        assert learner.is_alive() and time.monotonic() < deadline, (learner.state, learner.error)
        time.sleep(0.01)
    return learner


def refusal(future: concurrent.futures.Future) -> str:
    """The message of a request's failure, which must be there already (no wait)."""
    assert future.done(), "the request waits instead of failing at once"
    error = future.exception(timeout=0)
    assert isinstance(error, RuntimeError), repr(error)
    return str(error)


def test_a_request_to_a_stopped_learner_fails_at_once_naming_its_state(db, device):
    learner = learning(db, device)
    assert learner.request(lambda: 42).result(timeout=10) == 42  # a running learner serves it
    learner.stop(timeout=30)
    assert not learner.is_alive() and learner.state == "stopped"
    assert refusal(learner.request(lambda: 42)) == f"learner is stopped: device {device[0]} is not learning"
    assert refusal(learner.request_checkpoint()).startswith("learner is stopped")


def test_a_request_before_the_learner_started_fails_at_once(db, device):
    settings, sessions = db
    learner = DeviceLearner(device[0], device[1], device[2], settings, sessions)
    assert refusal(learner.request(lambda: 42)).startswith("learner is starting")


class PutAfterTheEnd(queue.SimpleQueue):
    """The learner's request queue, whose put waits (up to ``wait`` s) for the learner's thread to
    end first: the race of a request that passed its check just before the thread's last drain and
    is put after it, made certain. Nothing of the learner's own logic is replaced."""

    def __init__(self, learner: DeviceLearner, wait: float):
        self.learner, self.wait = learner, wait

    def put(self, item, block=True, timeout=None):
        self.learner._thread.join(self.wait)
        super().put(item, block, timeout)


def test_a_request_racing_the_learners_end_is_failed_not_left_pending(db, device):
    learner = learning(db, device)
    learner._requests = PutAfterTheEnd(learner, wait=0.3)
    late: list[concurrent.futures.Future] = []
    requester = threading.Thread(target=lambda: late.append(learner.request(lambda: 42)))
    requester.start()
    time.sleep(0.05)  # the requester is in put, past request's check, waiting for the thread to end
    learner.stop(timeout=30)
    requester.join(10)
    assert not learner.is_alive() and learner.state == "stopped"
    (future,) = late
    # Not queued after the last drain: the drain waited for the put (and failed it), or the check refused it.
    assert refusal_within(future, 1.0).startswith("learner is stopped")


def refusal_within(future: concurrent.futures.Future, seconds: float) -> str:
    try:
        error = future.exception(timeout=seconds)
    except concurrent.futures.TimeoutError:
        raise AssertionError(f"a request is still pending {seconds} s after its learner stopped") from None
    assert isinstance(error, RuntimeError), repr(error)
    return str(error)


def test_requests_made_in_a_loop_while_learners_stop_all_settle(db, device):
    """The race without any help: requests in a tight loop from another thread across the stop,
    with a short GIL switch interval so that the threads interleave often, over several learners
    (the old request, unlocked, left one pending in about one stop of eight here)."""
    for _ in range(STOPS):
        learner = learning(db, device)
        futures: list[concurrent.futures.Future] = []
        done = threading.Event()

        def ask():
            while not done.is_set():
                futures.append(learner.request(lambda: None))

        interval = sys.getswitchinterval()
        sys.setswitchinterval(1e-6)
        try:
            requester = threading.Thread(target=ask)
            requester.start()
            time.sleep(0.02)
            learner.stop(timeout=30)
            time.sleep(0.02)  # requests after the end as well
            done.set()
            requester.join(10)
        finally:
            sys.setswitchinterval(interval)
        assert learner.state == "stopped" and futures
        refused = 0
        for future in futures:
            try:
                future.result(timeout=1.0)
            except concurrent.futures.TimeoutError:
                raise AssertionError("a request is still pending 1 s after its learner stopped") from None
            except RuntimeError as error:
                assert str(error).startswith("learner is stopped"), error
                refused += 1
        assert refused > 0  # those after the end


def test_a_fenced_learner_fails_queued_and_later_requests_at_once_with_the_fences_refusal(db, device):
    _, sessions = db
    device_id = device[0]
    now = utc_now()
    with sessions() as session:
        (epoch,) = service.claim(session, "a", now, LEASE, 1).values()
        session.commit()
    learner = learning(db, device, fence=service.Fence(device_id, "a", epoch))
    # Hold the learner's thread in a request while the lease is taken over and more are queued.
    entered, gate = threading.Event(), threading.Event()
    holding = learner.request(lambda: (entered.set(), gate.wait(30))[1])
    assert entered.wait(10)
    with sessions() as session:  # b takes the device over (a's lease expired)
        (new_epoch,) = service.claim(session, "b", now + timedelta(seconds=2 * LEASE), LEASE, 1).values()
        session.commit()
    assert new_epoch == epoch + 1
    checkpoint = learner.request_checkpoint()  # its write is refused: the learner is fenced
    queued = [learner.request(lambda: "never") for _ in range(3)]
    gate.set()
    assert holding.result(timeout=10) is True
    lost = checkpoint.exception(timeout=10)
    assert isinstance(lost, LeaseLost) and lost.found_owner == "b" and lost.found_epoch == new_epoch
    fence_error = str(lost)
    for future in queued:  # failed by the thread's last drain, not left for a timeout
        assert refusal_within(future, 1.0) == f"learner is fenced: {fence_error}"
    learner._thread.join(10)
    assert not learner.is_alive() and learner.state == "fenced" and learner.error == fence_error
    assert learner.writes_refused == 1
    assert refusal(learner.request(lambda: "never")) == f"learner is fenced: {fence_error}"
    assert "write refused" in refusal(learner.request_checkpoint())
