"""Fixtures for the app tests: a real database (SQLite and Postgres, both in every run) and a
real server (``hordewatch serve`` in a subprocess) that tests talk to over HTTP and WebSockets."""

from __future__ import annotations

import contextlib
import os

# The same BLAS threading as the server (app/cli.py), before numpy loads.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import asyncio  # noqa: E402
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import psycopg
import pytest
from sqlalchemy import create_engine
from sqlalchemy.engine import make_url

from app.ingest.client import Frame, IngestClient, frames_from_stream
from engine.horde import Horde
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile
from engine.mpl import MPLSession

REPO = Path(__file__).resolve().parent.parent
DEFAULT_POSTGRES_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
ADMIN_TOKEN = "test-admin-token-" + uuid.uuid4().hex

# A small engine so that the suite is quick; the mechanics are the same at any size.
SMALL_ENGINE = {
    "HORDEWATCH_ENGINE_PROTOTYPES": "500",
    "HORDEWATCH_ENGINE_ACTIVE_RATIO": "0.032",  # 16 active
    "HORDEWATCH_HISTOGRAM_EVERY_STEPS": "50",
    "HORDEWATCH_CHECKPOINT_EVERY_STEPS": "100",
    "HORDEWATCH_LEARN_CHUNK_READINGS": "64",
    "HORDEWATCH_LEARN_INTERVAL_SECONDS": "0.02",
    # Each learner commits its own derived rows: the default's group commits make every chunk wait
    # up to 50 ms for other learners' (about 1.5 min of a whole run). The group-commit path has its
    # own tests (test_faults_under_load.py's group-commits cases, on both databases).
    "HORDEWATCH_DERIVED_GATHER_SECONDS": "0",
}


def _postgres_admin_url() -> str:
    return os.environ.get("TEST_DATABASE_URL", DEFAULT_POSTGRES_URL)


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def database_url(request, tmp_path_factory):
    """A fresh, empty database for this test module; dropped afterwards.

    Postgres is never skipped: if it cannot be reached, the fixture raises and the tests fail.
    """
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path_factory.mktemp('sqlite') / 'hordewatch.db'}"
        return
    with fresh_postgres_database(request.module.__name__.split('.')[-1]) as url:
        yield url


@contextlib.contextmanager
def fresh_postgres_database(label: str):
    """The URL of a new, empty Postgres database named after ``label``, dropped on exit;
    raises (never skips) if Postgres cannot be reached."""
    admin_url = make_url(_postgres_admin_url())
    name = f"hw_{label}_{uuid.uuid4().hex[:8]}".lower()
    libpq = admin_url.set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(libpq, autocommit=True, connect_timeout=10) as connection:
        connection.execute(f'CREATE DATABASE "{name}"')
    try:
        yield admin_url.set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(libpq, autocommit=True, connect_timeout=10) as connection:
            connection.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class ServerProcess:
    """``python -m app.cli serve`` in a subprocess, as a user would start it."""

    def __init__(self, database_url: str, data_dir: Path, extra_env: dict[str, str] | None = None):
        self.database_url = database_url
        self.data_dir = data_dir
        self.port = free_port()
        self.env = {**os.environ, **SMALL_ENGINE, **(extra_env or {}),
                    "HORDEWATCH_DATABASE_URL": database_url, "HORDEWATCH_DATA_DIR": str(data_dir),
                    "HORDEWATCH_ADMIN_TOKEN": ADMIN_TOKEN, "HORDEWATCH_LOG_LEVEL": "warning"}
        self.process: subprocess.Popen | None = None
        self.log_path = data_dir / "server.log"
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}

    def start(self) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")
        self.process = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(self.port)],
                                        cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited with {self.process.returncode}:\n{self.log()}")
            try:
                if httpx.get(f"{self.base_url}/health", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError(f"server did not come up in 60 s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-5000:]

    def kill(self) -> None:
        """SIGKILL: no shutdown, no final checkpoint, nothing flushed."""
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(30)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(60)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def ws_url(self, device_id: int) -> str:
        return f"ws://127.0.0.1:{self.port}/ws/devices/{device_id}/ingest"

    def http(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, headers=self.admin, timeout=60)

    def create_device(self, name: str | None = None, **body) -> tuple[dict, str]:
        body = {"name": name or f"device-{uuid.uuid4().hex[:8]}", **body}
        with self.http() as http:
            response = http.post("/api/devices", json=body)
        assert response.status_code == 201, response.text
        created = response.json()
        return created, created["ingest_token"]

    def model(self, device_id: int) -> dict:
        with self.http() as http:
            response = http.get(f"/api/devices/{device_id}/model")
        assert response.status_code == 200, response.text
        return response.json()

    def wait_learned(self, device_id: int, seq: int, timeout: float = 60) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.http() as http:
                response = http.get(f"/api/devices/{device_id}/model")
            # 409 while a (re)started server's learner is still restoring its checkpoint and replay:
            # /health answers before the learners are up, so a restart is followed by a short wait.
            if response.status_code == 409 and "not running yet" in response.text:
                time.sleep(0.05)
                continue
            assert response.status_code == 200, response.text
            model = response.json()
            if model["learned_seq"] is not None and model["learned_seq"] >= seq:
                return model
            time.sleep(0.05)
        raise AssertionError(f"device {device_id} did not learn up to seq {seq}: {self.model(device_id)}")


@pytest.fixture(scope="module")
def server_env() -> dict[str, str]:
    """Extra HORDEWATCH_ settings for this module's server (a module may override this fixture)."""
    return {}


@pytest.fixture(scope="module")
def migrated_engine(database_url, tmp_path_factory):
    """The module's database at the head revision, through the server's own engine set-up (WAL and
    busy timeout on SQLite, a pool on Postgres)."""
    from app.config import Settings
    from app.database import make_engine
    from app.migrations import upgrade

    upgrade(database_url)
    engine = make_engine(Settings(database_url=database_url, data_dir=tmp_path_factory.mktemp("data")))
    yield engine
    engine.dispose()


def add_bare_device(session_factory) -> int:
    """A device row without sensors or profile (what tests of the database alone need): its id."""
    from app.devices.models import Device

    with session_factory() as session:
        device = Device(name=f"arm-{uuid.uuid4().hex[:8]}", sensor_spec_name="custom", sensors=[],
                        engine_profile={}, ingest_token_sha256=uuid.uuid4().hex)
        session.add(device)
        session.commit()
        return device.id


@pytest.fixture(scope="module")
def server(database_url, server_env, tmp_path_factory):
    process = ServerProcess(database_url, tmp_path_factory.mktemp("data"), server_env)
    process.start()
    yield process
    process.stop()


@dataclass
class Session:
    values: np.ndarray
    times: np.ndarray

    def frames(self, start: int = 0, stop: int | None = None) -> list[Frame]:
        stop = len(self.values) if stop is None else stop
        return frames_from_stream(self.values[start:stop], self.times[start:stop], first_seq=start)


@pytest.fixture(scope="session")
def mpl_session() -> Session:
    stream = MPLSession(duration_s=300.0, seed=7).generate()
    return Session(stream.values, stream.times)


@dataclass
class ReferenceRun:
    pipeline: HordePipeline
    predictions: dict[int, np.ndarray]  # by seq

    @property
    def horde(self) -> Horde:
        return self.pipeline.horde

    def digest(self) -> str:
        return self.pipeline.digest()


def reference_run(device: dict, frames: list[Frame]) -> ReferenceRun:
    """An uninterrupted in-process run over the same readings through the engine's one
    pipeline (engine.pipeline.HordePipeline), built from what the server reports of the device."""
    sensors = device["sensors"]
    pipeline = HordePipeline([s["low"] for s in sensors], [s["high"] for s in sensors],
                             EngineProfile.from_dict(device["engine_profile"]))
    predictions = {}
    for frame in frames:
        predictions[frame.seq] = pipeline.learn(frame.t, np.asarray(frame.values, dtype=np.float64)).predictions
    return ReferenceRun(pipeline, predictions)


def run(coroutine):
    return asyncio.run(coroutine)


def stream_frames(server: ServerProcess, device_id: int, token: str, frames: list[Frame], batch: int = 10):
    """Send the frames over one connection in batches, without waiting; return once all are acked."""

    async def scenario():
        client = IngestClient(server.ws_url(device_id), token)
        await client.connect()
        for start in range(0, len(frames), batch):
            await client.send(frames[start:start + batch])
        await client.wait_acked(frames[-1].seq, timeout=60)
        await client.close()
        return client

    return run(scenario())
