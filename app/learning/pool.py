"""The learners of all devices, and the engine's warm-up at server start."""

from __future__ import annotations

import threading
import time
from typing import Callable, Protocol

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.service import AlertTransition
from app.config import Settings
from app.learning.derived import DerivedWriter
from app.ingest.models import VALUES_DTYPE
from app.learning.learner import DeviceLearner
from app.learning.reader import LogReader
from engine.coding import SelectiveKanervaCoder
from engine.horde import Horde
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile
from engine.reading_checks import ReadingChecks


class DeviceLike(Protocol):
    """What a learner needs of a device row (``app.devices.models.Device`` has it)."""

    id: int
    sensors: list[dict]
    engine_profile: dict


def warm_up_engine() -> None:
    """Run one tiny Horde step and one tiny encoding, so that the engine's compiled kernels
    (numba, when present) are loaded at server start, not while the first device's readings
    wait: a first compilation holds the interpreter for seconds."""
    for dtype in (np.float64, np.float32):  # a profile may choose either; each compiles its own kernels
        horde = Horde(n_gvfs=2, n_features=4, learner="tidbd", n_active=2, dtype=dtype)
        horde.update(np.array([0, 1]), np.array([1, 2]), [0.5, 0.5])
        horde.predict(np.array([1, 2]))
        horde.step_sizes(np.array([0, 1]))
    # A reading's preparation (engine.reading_kernels), for the read-only arrays a learner
    # hands over (np.frombuffer of the log's bytes: numba compiles those apart).
    pipeline = HordePipeline([0.0] * 3, [1.0] * 3, EngineProfile(prototypes=50))
    for t in (0.0, 1.0):
        pipeline.learn(t, np.frombuffer(np.array([0.5, np.nan, 0.25]).tobytes(), dtype=VALUES_DTYPE))
    # The reading checks' per-reading update is compiled too (engine.reading_checks).
    ReadingChecks(["a", "b", "c"], [0.0] * 3, [1.0] * 3).update(0.0, [0.5, float("nan"), 0.5])
    # 4,000 prototypes: past the size where every key is computed exactly, so that the
    # quantised scan and the proven selection (the paths every real device takes) compile.
    coder = SelectiveKanervaCoder(n_dims=3, n_prototypes=4000, n_active=8, seed=0)
    coder.encode(np.full(3, 0.5))
    coder.encode_batch(np.full((2, 3), 0.25))


#: From this many prototypes on, ``HORDEWATCH_LEARNER_SLOTS=auto`` lets two learners learn at once.
AUTO_TWO_SLOTS_FROM_PROTOTYPES = 10_000
#: The databases on which 'auto' gives a worker process (``hordewatch worker``) two slots at any engine size.
AUTO_TWO_SLOTS_FOR_WORKERS_ON = ("postgresql",)


def learner_slots_for(settings: Settings, worker_database: str | None = None) -> int:
    """The chunk slots of a process's learners: the setting, or for 'auto' 2 from
    :data:`AUTO_TWO_SLOTS_FROM_PROTOTYPES` prototypes of the service's engine profile, 2 in a worker
    process (``worker_database``: its database's dialect name) on a database of
    :data:`AUTO_TWO_SLOTS_FOR_WORKERS_ON`, else 1.

    Between the two engine sizes measured (4,000: one is faster; 30,000: two are needed), a small
    engine's reading is half Python, which two threads only take turns at; a large one's is mostly
    compiled kernels that release the interpreter. A worker on Postgres is different again: its one
    slot's wall time, not its CPU, was the fleet's learning rate (a chunk's statements wait for
    Postgres's answers and the server's cores; the worker used 65 to 70 % of a core), and a second
    slot learns while the first waits (bench/fleet.py --binary, one worker, 400 devices, interleaved
    pairs: learner lag 1.2 to 2.2 s with two, 5.5 to 13.2 s with one). The server's own learners keep
    one: they share the interpreter with the event loop that acknowledges readings."""
    if settings.learner_slots != "auto":
        return settings.learner_slots
    large_engine = settings.engine_profile().prototypes >= AUTO_TWO_SLOTS_FROM_PROTOTYPES
    return 2 if large_engine or worker_database in AUTO_TWO_SLOTS_FOR_WORKERS_ON else 1


class LearnerPool:
    """The learners of all devices, by device id."""

    def __init__(self, settings: Settings, session_factory: sessionmaker[Session],
                 on_alert_transitions: Callable[[list[AlertTransition]], None] | None = None,
                 slots: int | None = None):
        self.settings = settings
        self.session_factory = session_factory
        self.on_alert_transitions = on_alert_transitions
        self._learners: dict[int, DeviceLearner] = {}
        self._lock = threading.Lock()
        # Every learner of this pool commits its derived rows through this one writer (group commits).
        self.derived_writer = DerivedWriter(session_factory, settings.derived_gather_seconds)
        # Every learner of this pool reads its chunks of the log through this one reader (group reads).
        self.log_reader = LogReader(session_factory.kw["bind"])
        # At most ``slots`` (default learner_slots_for(settings)) of these learners in a chunk at once
        # (DeviceLearner, invariant 7); 0: no bound.
        self.slots = slots = learner_slots_for(settings) if slots is None else slots
        self.chunk_slots = threading.Semaphore(slots) if slots > 0 else None

    def start(self, device_id: int, sensors: list[dict], profile: EngineProfile | dict,
              fence: Callable[[Session], None] | None = None) -> DeviceLearner:
        """Start a device's learner; ``fence``: checked in each of its writing transactions (a worker's lease)."""
        with self._lock:
            learner = DeviceLearner(device_id, sensors, profile, self.settings, self.session_factory,
                                    self.on_alert_transitions, fence=fence,
                                    derived_writer=self.derived_writer if self.settings.derived_gather_seconds > 0 else None,
                                    chunk_slots=self.chunk_slots, log_reader=self.log_reader)
            self._learners[device_id] = learner
        learner.start()
        return learner

    def start_device(self, device: DeviceLike, fence: Callable[[Session], None] | None = None) -> DeviceLearner:
        """Start the learner of a device row (its sensors and stored engine profile)."""
        return self.start(device.id, device.sensors, device.engine_profile, fence)

    def get(self, device_id: int) -> DeviceLearner | None:
        return self._learners.get(device_id)

    def all(self) -> dict[int, DeviceLearner]:
        """A consistent copy of every learner by device id (devices come and go meanwhile)."""
        with self._lock:
            return dict(self._learners)

    def notify(self, device_ids) -> None:
        for device_id in device_ids:
            learner = self._learners.get(device_id)
            if learner is not None:
                learner.notify()

    def remove(self, device_id: int) -> None:
        with self._lock:
            learner = self._learners.pop(device_id, None)
        if learner is not None:
            learner.stop(final_checkpoint=False)

    def abandon(self, device_id: int) -> DeviceLearner | None:
        """Tell a device's learner to stop without a final checkpoint, and forget it without
        waiting (a worker that lost the lease: whatever it still tries to write is fenced)."""
        with self._lock:
            learner = self._learners.pop(device_id, None)
        if learner is not None:
            learner.begin_stop(final_checkpoint=False)
        return learner

    def stop_some(self, device_ids, timeout: float | None = None) -> list[DeviceLearner]:
        """Stop these devices' learners with final checkpoints, in parallel; wait at most
        ``timeout`` seconds in all. Returns those still running after it."""
        with self._lock:
            learners = [self._learners.pop(device_id) for device_id in list(device_ids) if device_id in self._learners]
        # Half the time for learning the rest of the log, the rest for the final checkpoints.
        catch_up = None if timeout is None else timeout / 2
        for learner in learners:  # all at once: the final checkpoints are written in parallel
            learner.begin_stop(catch_up_seconds=catch_up)
        deadline = None if timeout is None else time.monotonic() + timeout
        for learner in learners:
            learner.stop(timeout=None if deadline is None else max(0.0, deadline - time.monotonic()))
        return [learner for learner in learners if learner.is_alive()]

    def stop_all(self) -> None:
        with self._lock:
            learners = list(self._learners.values())
            self._learners.clear()
        for learner in learners:  # all at once: the final checkpoints are written in parallel
            learner.begin_stop()
        for learner in learners:
            learner.stop()
        self.derived_writer.stop()  # after the learners: their last chunks' rows go through it
