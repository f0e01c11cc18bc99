"""Every float setting's bounds: NaN is refused, and inf is too unless the setting's description says what
inf means and a test here runs that meaning; every wait's largest accepted value is one its use can take.

The rule: bad input gets a clear error that names the problem; anything the server accepts must work.
Before these bounds ``HORDEWATCH_NO_DATA_CHECK_SECONDS=inf`` passed its ``gt=0`` bound and ended the no-data
watcher's thread at its first ``Event.wait`` (OverflowError); ``..._LEARN_INTERVAL_SECONDS=inf`` (the same
wait) and ``..._RETENTION_SECONDS=inf`` (the prune's ``timedelta``) failed every learner;
``..._HISTOGRAM_LOG10_MIN=nan`` had no bound at all, and a range of 0 to 5e-324 failed every snapshot.
"""

from __future__ import annotations

import asyncio
import math
import os
import select
import socket
import sys
import threading
import typing
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest
from annotated_types import Le, Lt
from pydantic import ValidationError

from app.config import ENV_PREFIX, MAX_WAIT_SECONDS, MIN_BIN_LOG10, Settings, describe_settings_error

#: The float settings that accept inf: what inf means (their description says so) and the test that
#: runs it. Every other float setting refuses it.
INF_ALLOWED = {
    # inf: no reading ever starts a new episode ("inf: never"): the gap limit is inf, the API's
    # max_gap_seconds and gap_limit_seconds read null ("null: no gaps at all").
    # test_an_infinite_max_gap_never_starts_an_episode
    "max_gap_seconds",
}


def _is_float(annotation) -> bool:
    return annotation is float or float in typing.get_args(annotation)


FLOAT_SETTINGS = [name for name, field in Settings.model_fields.items() if _is_float(field.annotation)]


def upper_bound(name: str) -> float | None:
    """The setting's largest accepted value (its ``le``; an ``lt`` one's nearest float below); None: unbounded."""
    for item in Settings.model_fields[name].metadata:
        if isinstance(item, Le):
            return float(item.le)
        if isinstance(item, Lt):
            return math.nextafter(item.lt, -math.inf)
    return None


def test_the_float_settings_are_all_found():
    assert len(FLOAT_SETTINGS) >= 50
    assert {"engine_alpha", "histogram_log10_min", "detection_tail_level", "no_data_check_seconds"} <= set(
        FLOAT_SETTINGS)
    assert INF_ALLOWED <= set(FLOAT_SETTINGS)


def refused_line(monkeypatch, name: str, value: str) -> str:
    """What `hordewatch serve` prints for ``HORDEWATCH_<NAME>=value``; fails if it is accepted."""
    variable = ENV_PREFIX + name.upper()
    monkeypatch.setenv(variable, value)
    with pytest.raises(ValidationError, match=name) as error:
        Settings(_env_file=None)
    (line,) = describe_settings_error(error.value).splitlines()
    return line


@pytest.mark.parametrize("name", FLOAT_SETTINGS)
def test_nan_and_minus_inf_are_refused_naming_the_variable(monkeypatch, name):
    variable = ENV_PREFIX + name.upper()
    for value in ("nan", "NaN", "-inf"):
        line = refused_line(monkeypatch, name, value)
        assert line.startswith(f"{variable}: Input should be ") and line.endswith(f"(got {value!r})"), line


@pytest.mark.parametrize("name", FLOAT_SETTINGS)
def test_inf_is_refused_unless_allowed(monkeypatch, name):
    variable = ENV_PREFIX + name.upper()
    for value in ("inf", "Infinity", "+inf"):
        if name in INF_ALLOWED:
            monkeypatch.setenv(variable, value)
            assert getattr(Settings(_env_file=None), name) == math.inf
        else:
            line = refused_line(monkeypatch, name, value)
            assert line.startswith(f"{variable}: Input should be ") and line.endswith(f"(got {value!r})"), line
    # The default is accepted, and is finite (inf, where it is allowed, is an operator's choice).
    monkeypatch.delenv(variable)
    assert math.isfinite(getattr(Settings(_env_file=None), name) or 0.0)


def test_a_setting_whose_description_gives_inf_a_meaning_is_allowed_it():
    """The allow-list is exactly the float settings documented with an ``inf:`` meaning."""
    documented = {name for name in FLOAT_SETTINGS if "inf:" in (Settings.model_fields[name].description or "")}
    assert documented == INF_ALLOWED


# ------------------------------------------------------------------------ the allowed inf at work
SENSORS = [{"name": f"s{i}", "low": 0.0, "high": 1.0} for i in range(3)]


def learn_with_a_gap(settings: Settings):
    from app.monitoring.detection import monitor_for

    monitor = monitor_for(SENSORS, settings)
    rng = np.random.default_rng(3)
    times = np.arange(40) * 0.25
    times[20:] += 5 * 3600.0  # five hours without readings
    monitor.learn_batch(times, rng.random((40, len(SENSORS))))
    return monitor.pipeline


def test_an_infinite_max_gap_never_starts_an_episode():
    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    from app.learning.schemas import ModelState

    small = {"_env_file": None, "engine_prototypes": 200}
    default = learn_with_a_gap(Settings(**small))
    assert default.gaps == 1 and default.steps == 38  # the default: the five hours are a gap, not learned
    pipeline = learn_with_a_gap(Settings(**small, max_gap_seconds=math.inf))
    assert pipeline.gaps == 0 and pipeline.steps == 39  # every transition learned, across the five hours too
    assert pipeline.max_gap_s == math.inf and pipeline.gap_limit() == math.inf
    # GET /api/devices/{id}/model: inf is no JSON number; the answer says null ("null: no gaps at all").
    app = FastAPI()

    @app.get("/model", response_model=ModelState)
    def model() -> ModelState:
        return ModelState(device_id=1, learned_seq=39, last_stored_seq=39, steps=pipeline.steps,
                          state_sha256=pipeline.digest(), learner_state="learning", gaps=pipeline.gaps,
                          max_gap_seconds=pipeline.max_gap_s, sample_period_seconds=pipeline.sample_period_s,
                          gap_limit_seconds=pipeline.gap_limit())

    response = TestClient(app).get("/model")
    assert response.status_code == 200, response.text
    assert "Infinity" not in response.text
    assert response.json()["max_gap_seconds"] is None and response.json()["gap_limit_seconds"] is None


# ------------------------------------------------------------------------ the waits' upper bounds
def _thread_timeout(seconds: float) -> None:
    # Event.wait, Queue.get, Thread.join and Condition.wait all end in a lock's timed acquire, which
    # refuses a timeout above threading.TIMEOUT_MAX (OverflowError) before it waits: a free lock
    # answers at once.
    lock = threading.Lock()
    assert lock.acquire(True, seconds)
    lock.release()


def _select_timeout(seconds: float) -> None:
    read, write = os.pipe()
    try:
        os.write(write, b"\0")  # readable: the select answers at once, after checking its timeout
        assert select.select([read], [], [], seconds)[0] == [read]
    finally:
        os.close(read)
        os.close(write)


def _socket_timeout(seconds: float) -> None:
    with socket.socket() as sock:
        sock.settimeout(seconds)  # httpx's per-request timeout ends here


def _date(offset_seconds: float) -> None:
    datetime.now(timezone.utc) + timedelta(seconds=offset_seconds)  # OverflowError out of the datetime range


def _postgres_milliseconds(seconds: float) -> None:
    # FleetWorker: SET idle_in_transaction_session_timeout = int(lease_seconds * 1000), a Postgres int4
    assert int(seconds * 1000) <= 2**31 - 1


#: Each setting that reaches a timed wait or a timedelta, and the calls its largest accepted value
#: must pass (where it is used).
WAITS = {
    # DeviceLearner: self._stopping.wait(learn_interval_seconds)
    "learn_interval_seconds": [_thread_timeout],
    # DerivedWriter and the log writer: self._queue.get(timeout=...) up to the gather time
    "derived_gather_seconds": [_thread_timeout],
    "log_gather_seconds": [_thread_timeout],
    # fleet.service.claim/renew/heartbeat: now + timedelta(lease), now - timedelta(10 x lease); the hand back's
    # join(lease / 2); a worker's Postgres idle_in_transaction_session_timeout (ms, an int4) is the lease
    "lease_seconds": [_thread_timeout, _date, lambda s: _date(-10 * s), _postgres_milliseconds],
    # FleetWorker._sleep: select(..., worker_poll_seconds); the listener's stopping.wait(worker_poll_seconds)
    "worker_poll_seconds": [_thread_timeout, _select_timeout],
    # LearnerPool.stop_some: learner.stop(timeout) -> Thread.join; the supervisor waits this + 5
    "worker_stop_seconds": [_thread_timeout, lambda s: _thread_timeout(s + 5.0)],
    # fleet.service.add_request: now + timedelta(request_take_seconds)
    "request_take_seconds": [_date],
    # checkpoints.prune_readings: utc_now() - timedelta(retention_seconds)
    "retention_seconds": [lambda s: _date(-s)],
    # NoDataWatcher: self._stopping.wait(no_data_check_seconds)
    "no_data_check_seconds": [_thread_timeout],
    # the webhook retries' stopping.wait(backoff x 2**(attempt - 1)): see the test of the longest below
    "webhook_backoff_seconds": [_thread_timeout],
    # httpx.Client(timeout=...) (a socket timeout); WebhookNotifier.stop joins its threads for timeout + 1
    "webhook_timeout_seconds": [_socket_timeout, lambda s: _thread_timeout(s + 1.0)],
    # sys.setswitchinterval: takes whole microseconds (inf became 0 there, not an error)
    "gil_switch_interval_s": [],
    "worker_gil_switch_interval_s": [],
}


#: What the largest value of a wait is accepted with (the rules between settings).
COMPANIONS = {
    "worker_poll_seconds": {"lease_seconds": MAX_WAIT_SECONDS},  # below lease_seconds
    "webhook_backoff_seconds": {"webhook_max_attempts": 2},  # the longest wait: backoff x 2**(attempts - 2)
}


@pytest.mark.parametrize("name", sorted(WAITS))
def test_the_largest_accepted_wait_is_one_its_use_takes(name):
    largest = upper_bound(name)
    assert largest is not None, f"{name} has no upper bound"
    companions = {"_env_file": None, **COMPANIONS.get(name, {})}
    if name == "worker_poll_seconds":  # the rule between the two: a worker renews at each poll
        largest = math.nextafter(companions["lease_seconds"], 0.0)
    assert getattr(Settings(**companions, **{name: largest}), name) == largest  # accepted
    assert largest <= MAX_WAIT_SECONDS or name == "retention_seconds"
    assert largest <= threading.TIMEOUT_MAX and largest <= timedelta.max.total_seconds()
    for check in WAITS[name]:
        check(largest)
    with pytest.raises(ValidationError, match=name):  # and just above it is refused, naming it
        Settings(**companions, **{name: math.nextafter(largest, math.inf)})


@pytest.mark.parametrize("name", ["gil_switch_interval_s", "worker_gil_switch_interval_s"])
def test_the_largest_switch_interval_is_the_interpreters(name):
    largest = upper_bound(name)
    before = sys.getswitchinterval()
    try:
        sys.setswitchinterval(largest)
        assert sys.getswitchinterval() == largest  # kept as given (inf was silently 0)
    finally:
        sys.setswitchinterval(before)


def test_the_longest_webhook_backoff_is_bounded_with_the_attempts():
    def longest(settings: Settings) -> float:
        if settings.webhook_backoff_seconds == 0:
            return 0.0
        return settings.webhook_backoff_seconds * 2.0 ** max(settings.webhook_max_attempts - 2, 0)

    for accepted in ({"webhook_backoff_seconds": MAX_WAIT_SECONDS, "webhook_max_attempts": 2},
                     {"webhook_backoff_seconds": 1.0, "webhook_max_attempts": 18},  # 2**16 s
                     {"webhook_backoff_seconds": 0.0, "webhook_max_attempts": 100},  # no waits at all
                     {"webhook_backoff_seconds": MAX_WAIT_SECONDS, "webhook_max_attempts": 1}):
        settings = Settings(_env_file=None, **accepted)
        assert longest(settings) <= MAX_WAIT_SECONDS
        _thread_timeout(longest(settings))
    # 40 attempts at 1 s: the wait before the 36th, 2**34 s, is beyond TIMEOUT_MAX: the delivery failed on
    # its OverflowError; 100 attempts at 2 s: 2**98 s.
    for refused in ({"webhook_backoff_seconds": 1.0, "webhook_max_attempts": 19},
                    {"webhook_backoff_seconds": 1.0, "webhook_max_attempts": 40},
                    {"webhook_backoff_seconds": 2.0, "webhook_max_attempts": 100},
                    {"webhook_backoff_seconds": MAX_WAIT_SECONDS, "webhook_max_attempts": 3}):
        with pytest.raises(ValidationError) as error:
            Settings(_env_file=None, **refused)
        (line,) = describe_settings_error(error.value).splitlines()
        assert line.startswith("webhook_backoff_seconds x 2**(webhook_max_attempts - 2), the wait before the "
                               "last attempt, must be at most 86400 s"), line


def test_webhook_attempts_are_bounded_even_without_a_backoff():
    # With no backoff any number was accepted: a million attempts in a row against a dead receiver.
    assert Settings(_env_file=None, webhook_backoff_seconds=0.0, webhook_max_attempts=100).webhook_max_attempts == 100
    for attempts in (101, 1_000_000):
        with pytest.raises(ValidationError) as error:
            Settings(_env_file=None, webhook_backoff_seconds=0.0, webhook_max_attempts=attempts)
        (line,) = describe_settings_error(error.value).splitlines()
        assert line.startswith("HORDEWATCH_WEBHOOK_MAX_ATTEMPTS: Input should be less than or equal to 100"), line


#: The settings timed on the event loop (loop.call_later / call_at, asyncio.sleep, asyncio.wait_for) or
#: only compared with a clock: no upper bound, since the loop takes any finite delay (it selects for at
#: most a day and looks again).
LOOP_TIMED = ["ingest_idle_timeout_seconds", "ws_ping_interval_seconds", "ws_ping_timeout_seconds",
              "shutdown_drain_seconds", "dashboard_push_interval_seconds", "dashboard_auth_timeout_seconds"]


@pytest.mark.parametrize("loop_kind", ["asyncio", "uvloop"])
def test_the_event_loop_takes_the_largest_finite_delay(loop_kind):
    largest = sys.float_info.max
    for name in LOOP_TIMED:
        assert upper_bound(name) is None and getattr(Settings(_env_file=None, **{name: largest}), name) == largest
    loop = asyncio.new_event_loop() if loop_kind == "asyncio" else pytest.importorskip("uvloop").new_event_loop()

    async def main() -> None:
        # _IdleTimer: call_later(seconds), then call_at(waiting_since + seconds)
        loop.call_later(largest, lambda: None).cancel()
        loop.call_at(loop.time() + largest, lambda: None).cancel()
        assert await asyncio.wait_for(asyncio.sleep(0, "done"), largest) == "done"  # dashboard auth and push
        sleeping = asyncio.ensure_future(asyncio.sleep(largest))  # the WebSocket layer's keepalive
        await asyncio.sleep(0.01)
        assert not sleeping.done()
        sleeping.cancel()

    try:
        loop.run_until_complete(main())
    finally:
        loop.close()


# ------------------------------------------------------------------------ the histogram's range
def test_the_histogram_bounds_accepted_at_their_extremes_bin_step_sizes():
    from app.monitoring.histograms import HistogramBins, step_size_histograms

    step_sizes = np.array([[0.0, 5e-324, 1e-300, 1e-6, 0.01, 1.0, 1e300, 1.7e308]])
    for low, high, bins in ((-324.0, 309.0, 120), (-324.0, 309.0, 1), (0.0, 120 * MIN_BIN_LOG10, 120),
                            (-6.0, 0.0, 120), (-6.0, 0.0, 1000)):
        settings = Settings(_env_file=None, histogram_log10_min=low, histogram_log10_max=high, histogram_bins=bins)
        histogram_bins = HistogramBins(settings.histogram_log10_min, settings.histogram_log10_max,
                                       settings.histogram_bins)
        edges = histogram_bins.edges_log10
        assert np.isfinite(edges).all() and (np.diff(edges) > 0).all(), (low, high, bins)
        counts = step_size_histograms(step_sizes, histogram_bins)
        assert counts.shape == (1, bins + 2) and counts.sum() == step_sizes.size, (low, high, bins)


@pytest.mark.parametrize("low, high, bins, problem", [
    (-1e308, 0.0, 120, "HORDEWATCH_HISTOGRAM_LOG10_MIN: Input should be greater than or equal to -324"),
    (-6.0, 400.0, 120, "HORDEWATCH_HISTOGRAM_LOG10_MAX: Input should be less than or equal to 309"),
    # 0 to 5e-324 was accepted, and every snapshot's histogram raised (its scale overflowed to inf: NaN bins)
    (0.0, 5e-324, 120, "the step-size histogram's bins must be at least 1e-06 (log10) wide"),
    (0.0, 1e-5, 120, "the step-size histogram's bins must be at least 1e-06 (log10) wide"),
    (0.0, 0.0, 120, "histogram_log10_min must be below histogram_log10_max"),
    # any number of bins was accepted: a billion made every snapshot allocate GVFs x 1e9 counts
    (-6.0, 0.0, 1001, "HORDEWATCH_HISTOGRAM_BINS: Input should be less than or equal to 1000"),
    (-6.0, 0.0, 0, "HORDEWATCH_HISTOGRAM_BINS: Input should be greater than or equal to 1"),
])
def test_a_histogram_range_that_cannot_bin_is_refused(low, high, bins, problem):
    with pytest.raises(ValidationError) as error:
        Settings(_env_file=None, histogram_log10_min=low, histogram_log10_max=high, histogram_bins=bins)
    (line,) = describe_settings_error(error.value).splitlines()
    assert line.startswith(problem), line


@pytest.mark.parametrize("url, problem", [
    # make_engine failed on its pool arguments (TypeError), and no worker process could share it anyway
    ("sqlite://", "in-memory SQLite"),
    ("sqlite:///:memory:", "in-memory SQLite"),
    ("mysql://hordewatch@db/hordewatch", "SQLite or Postgres"),
    ("postgresql+psycopg2://postgres@127.0.0.1/test", "postgresql+psycopg"),  # not installed: a traceback at start
    ("postgresql+asyncpg://postgres@127.0.0.1/test", "postgresql+psycopg"),
    ("not a url", "not a database URL"),
], ids=["sqlite-memory", "sqlite-memory-path", "mysql", "psycopg2", "asyncpg", "garbage"])
def test_a_database_url_the_service_cannot_run_on_is_refused_naming_its_variable_and_the_problem(monkeypatch, url,
                                                                                                   problem):
    monkeypatch.setenv("HORDEWATCH_DATABASE_URL", url)
    with pytest.raises(ValidationError, match="database_url") as error:
        Settings(_env_file=None)
    (line,) = describe_settings_error(error.value).splitlines()
    assert line.startswith("HORDEWATCH_DATABASE_URL: ") and problem in line, line
    assert url == "not a url" or line.endswith(f"(got {url!r})"), line  # what was given (no password here)


def test_a_postgres_url_without_a_driver_gets_the_installed_one_and_sqlite_file_urls_are_kept(tmp_path):
    from app.database import make_engine

    for plain in ("postgresql://postgres@127.0.0.1:5432/test", "postgres://postgres@127.0.0.1:5432/test"):
        settings = Settings(_env_file=None, database_url=plain)
        assert settings.resolved_database_url == "postgresql+psycopg://postgres@127.0.0.1:5432/test"
    for kept in (f"sqlite:///{tmp_path / 'a.db'}", "postgresql+psycopg://u:p%40ss@db:5432/hordewatch?sslmode=require"):
        assert Settings(_env_file=None, database_url=kept).resolved_database_url == kept
    engine = make_engine(Settings(_env_file=None, database_url="postgresql://postgres@127.0.0.1:5432/test"))
    assert engine.dialect.driver == "psycopg"  # built without importing psycopg2 (not installed)
    engine.dispose()


def test_a_refused_database_url_never_shows_its_password():
    with pytest.raises(ValidationError) as error:
        Settings(_env_file=None, database_url="mysql://hordewatch:s3cret-pw@db/hordewatch")
    (line,) = describe_settings_error(error.value).splitlines()
    assert "s3cret-pw" not in line and "hordewatch:***@db" in line, line
    with pytest.raises(ValidationError) as error:
        Settings(_env_file=None, database_url="postgresql//hordewatch:s3cret-pw@db/hordewatch")  # no scheme
    (line,) = describe_settings_error(error.value).splitlines()
    assert "s3cret-pw" not in line and line.startswith("HORDEWATCH_DATABASE_URL: not a database URL"), line
