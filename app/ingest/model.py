"""A device's learning model: normaliser, Kanerva coder and Horde, and its exact saved form.

Pure computation, no database: the learner thread drives it, and the tests rebuild it from
the engine to check the service's Horde bit for bit.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass

import numpy as np

from app.devices.schemas import EngineProfile
from engine.coding import SelectiveKanervaCoder
from engine.datasets import MinMaxNormaliser
from engine.horde import Horde

#: Checkpoint entries that are not the Horde's own state.
LAST_ACTIVE_KEY = "last_active"
LEARNED_SEQ_KEY = "learned_seq"


def state_digest(horde_state: dict, last_active: np.ndarray | None) -> str:
    """sha256 of everything a Horde needs to continue: its state and the last state's features.

    Every entry is taken as a numpy array (a plain number becomes a 0-d one), so a state
    and the same state read back from a checkpoint give the same digest.
    """
    digest = hashlib.sha256()
    entries = dict(horde_state)
    entries[LAST_ACTIVE_KEY] = np.array([], dtype=np.int64) if last_active is None else last_active
    for key in sorted(entries):
        array = np.ascontiguousarray(np.asarray(entries[key]))
        digest.update(f"{key}|{array.dtype.str}|{array.shape}|".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def warm_up_engine() -> None:
    """Run one tiny Horde step, so that the engine's compiled kernels (numba, when present)
    are loaded at server start, not while the first device's readings wait for their ack."""
    horde = Horde(n_gvfs=2, n_features=4, learner="tidbd")
    horde.update(np.array([0, 1]), np.array([1, 2]), [0.5, 0.5])
    horde.step_sizes()


@dataclass
class LearnedReading:
    """What learning from one reading produced."""

    seq: int
    t: float
    predictions: np.ndarray
    took_step: bool


class DeviceModel:
    """One device's Horde over selective-Kanerva features of its min-max-normalised readings.

    Reading k (k >= 1) is the transition S_{k-1} -> S_k, with the normalised reading of
    S_k as every GVF's cumulant (one GVF per sensor). The first reading only sets S_0.
    """

    def __init__(self, sensors: list[dict], profile: EngineProfile):
        self.profile = profile
        self.sensor_names = [sensor["name"] for sensor in sensors]
        self.normaliser = MinMaxNormaliser.from_ranges(
            [sensor["low"] for sensor in sensors], [sensor["high"] for sensor in sensors], self.sensor_names
        )
        self.coder = SelectiveKanervaCoder(
            n_dims=len(sensors),
            n_prototypes=profile.prototypes,
            n_active=profile.n_active,
            seed=profile.seed,
        )
        self.horde = self.new_horde()
        self.last_active: np.ndarray | None = None
        self.learned_seq: int | None = None

    def new_horde(self) -> Horde:
        profile = self.profile
        return Horde(
            n_gvfs=len(self.sensor_names),
            n_features=self.coder.n_features,
            learner=profile.learner,
            gamma=profile.gamma,
            lam=profile.lam,
            alpha=profile.initial_alpha,
            theta=profile.theta,
            tau=profile.tau,
            dtype=np.dtype(profile.dtype),
        )

    @property
    def steps(self) -> int:
        return self.horde.steps

    def learn(self, seq: int, t: float, values: np.ndarray) -> LearnedReading:
        # One reading at a time, never a batch: a matrix product's rounding may depend on
        # the batch's size, and the features must not depend on how the log was chunked.
        observation = self.normaliser.transform(values, count_clipped=False)
        active = self.coder.encode(observation)
        took_step = self.last_active is not None
        if took_step:
            self.horde.update(self.last_active, active, observation)
        self.last_active = active
        self.learned_seq = seq
        return LearnedReading(seq, t, self.horde.predict(active), took_step)

    def digest(self) -> str:
        return state_digest(self.horde.state_dict(), self.last_active)

    def to_checkpoint(self) -> tuple[bytes, str]:
        """The ``np.savez`` bytes of the whole model state, and its digest."""
        state = self.horde.state_dict()
        arrays = {key: np.asarray(value) for key, value in state.items()}
        if self.last_active is not None:
            arrays[LAST_ACTIVE_KEY] = self.last_active
        arrays[LEARNED_SEQ_KEY] = np.asarray(-1 if self.learned_seq is None else self.learned_seq)
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return buffer.getvalue(), state_digest(state, self.last_active)

    def restore(self, blob: bytes, expected_digest: str) -> None:
        with np.load(io.BytesIO(blob), allow_pickle=False) as saved:
            arrays = {key: saved[key] for key in saved.files}
        learned_seq = int(arrays.pop(LEARNED_SEQ_KEY))
        last_active = arrays.pop(LAST_ACTIVE_KEY, None)
        horde = Horde.from_state_dict(arrays)
        found = state_digest(horde.state_dict(), last_active)
        if found != expected_digest:
            raise ValueError(f"checkpoint digest mismatch: stored {expected_digest}, loaded {found}")
        self.horde = horde
        self.last_active = last_active
        self.learned_seq = None if learned_seq < 0 else learned_seq
