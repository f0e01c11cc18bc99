"""The learners of all devices, and the engine's warm-up at server start."""

from __future__ import annotations

import threading
from typing import Callable, Protocol

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.service import AlertTransition
from app.config import Settings
from app.learning.learner import DeviceLearner
from engine.coding import SelectiveKanervaCoder
from engine.horde import Horde
from engine.profile import EngineProfile


class DeviceLike(Protocol):
    """What a learner needs of a device row (``app.devices.models.Device`` has it)."""

    id: int
    sensors: list[dict]
    engine_profile: dict


def warm_up_engine() -> None:
    """Run one tiny Horde step and one tiny encoding, so that the engine's compiled kernels
    (numba, when present) are loaded at server start, not while the first device's readings
    wait: a first compilation holds the interpreter for seconds."""
    horde = Horde(n_gvfs=2, n_features=4, learner="tidbd", n_active=2)
    horde.update(np.array([0, 1]), np.array([1, 2]), [0.5, 0.5])
    horde.step_sizes()
    # 4,000 prototypes: past the size where every key is computed exactly, so that the
    # quantised scan and the proven selection (the paths every real device takes) compile.
    coder = SelectiveKanervaCoder(n_dims=3, n_prototypes=4000, n_active=8, seed=0)
    coder.encode(np.full(3, 0.5))
    coder.encode_batch(np.full((2, 3), 0.25))


class LearnerPool:
    """The learners of all devices, by device id."""

    def __init__(self, settings: Settings, session_factory: sessionmaker[Session],
                 on_alert_transitions: Callable[[list[AlertTransition]], None] | None = None):
        self.settings = settings
        self.session_factory = session_factory
        self.on_alert_transitions = on_alert_transitions
        self._learners: dict[int, DeviceLearner] = {}
        self._lock = threading.Lock()

    def start(self, device_id: int, sensors: list[dict], profile: EngineProfile | dict) -> DeviceLearner:
        with self._lock:
            learner = DeviceLearner(device_id, sensors, profile, self.settings, self.session_factory,
                                    self.on_alert_transitions)
            self._learners[device_id] = learner
        learner.start()
        return learner

    def start_device(self, device: DeviceLike) -> DeviceLearner:
        """Start the learner of a device row (its sensors and stored engine profile)."""
        return self.start(device.id, device.sensors, device.engine_profile)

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

    def stop_all(self) -> None:
        with self._lock:
            learners = list(self._learners.values())
            self._learners.clear()
        for learner in learners:  # all at once: the final checkpoints are written in parallel
            learner.begin_stop()
        for learner in learners:
            learner.stop()
