"""The one streaming pipeline from a raw reading to learning and to what detection reads.

A reading is min-max normalised with the sensors' declared ranges (clipped into [0, 1)),
coded by selective Kanerva coding, and learned by the Horde as the transition from the
previous reading's state, with the normalised reading as every GVF's cumulant (GVF i
predicts sensor i). Every ``snapshot_every`` learning steps the pipeline hands out a
:class:`StepSizeSnapshot` of the Horde's step sizes, which detection summarises.

The service's learner, ``hordewatch calibrate``, the detection benchmark, the paper's
reproduction and the test suite's reference all learn through :class:`HordePipeline`.

Invariants, which make a restarted learner bit-identical to one that never stopped:

1. One reading at a time: reading k (k >= 1) is the transition S_{k-1} -> S_k; the first
   reading only sets S_0. :meth:`HordePipeline.learn_batch` codes many readings in one
   matrix product and is proven equal to one at a time (``tests/test_pipeline.py``): the
   coder's float64 ranking makes the features independent of the batch.
2. The whole learning state is the Horde's state plus the last reading's features
   (:meth:`HordePipeline.state_dict`); :meth:`HordePipeline.digest` hashes exactly that.
3. A snapshot is taken after the step whose count is a multiple of ``snapshot_every``,
   never on the first reading (no step is taken there).
4. Rows changed since the last saved state (what an incremental checkpoint writes): a row
   of the Horde's per-feature state (an entry whose first dimension is ``n_features``)
   differs from the saved one only if it is in :meth:`HordePipeline.changed_rows`, which
   is the union of S_t and S_{t+1} of every step learned since :meth:`HordePipeline.mark_saved`
   (or since :meth:`HordePipeline.load_learning_state`), plus, with lambda > 0, every row
   whose eligibility trace was non-zero at that mark (a traced row's weights move while it
   is inactive; a row whose trace becomes non-zero after the mark was active in some S_t).
   It is None (every row may have changed) before the first mark, and after a step in which
   TIDBD folded a GVF's step-size scale into its relative step sizes (which rewrites that
   GVF's column in every row). The tracking is bookkeeping, not learning state: it is in
   neither :meth:`HordePipeline.state_dict` nor the digest.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from engine.coding import SelectiveKanervaCoder
from engine.datasets import MinMaxNormaliser
from engine.horde import Horde
from engine.profile import EngineProfile

__all__ = ["HordePipeline", "LearnedReading", "StepSizeSnapshot", "state_digest", "LAST_ACTIVE_KEY"]

#: The entry of a saved pipeline state that holds the last reading's features.
LAST_ACTIVE_KEY = "last_active"


def state_digest(horde_state: dict, last_active: np.ndarray | None) -> str:
    """sha256 of everything a pipeline needs to continue: the Horde's state and the last features.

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


@dataclass
class StepSizeSnapshot:
    """The Horde's step sizes after learning step ``step`` (device time ``t``).

    ``step_sizes`` is ``n_gvfs x n_features``; ``updated`` marks the features learned at
    least once (the others still hold the initial step size).
    """

    step: int
    t: float
    step_sizes: np.ndarray
    updated: np.ndarray


@dataclass
class LearnedReading:
    """What learning one reading gave: every GVF's prediction for the new state, each GVF's
    TD error (None on the first reading, where no step is taken) and the snapshot, if due."""

    t: float
    predictions: np.ndarray
    td_errors: np.ndarray | None
    snapshot: StepSizeSnapshot | None

    @property
    def took_step(self) -> bool:
        return self.td_errors is not None


class HordePipeline:
    """Normaliser, selective Kanerva coder and Horde, fed one raw reading at a time.

    Parameters
    ----------
    low, high
        Each sensor's declared range; readings are normalised by ``(x - low) / (high - low)``
        and clipped into ``[0, 1)``.
    profile
        The coder's and learner's settings (:class:`engine.profile.EngineProfile`).
    sensor_names
        Optional, for error messages.
    snapshot_every
        Learning steps between step-size snapshots.
    horde
        A Horde built elsewhere, over this pipeline's features, to learn instead of the
        profile's (a research run with settings a profile does not express: one step size per
        GVF, several GVFs per sensor, a meta step size beyond the service's bound). The
        profile still sets the coder.

    Examples
    --------
    >>> from engine.mpl import MPL_SENSORS, MPLSession
    >>> stream = MPLSession(duration_s=30.0, seed=1).generate()
    >>> pipeline = HordePipeline([s.low for s in MPL_SENSORS], [s.high for s in MPL_SENSORS],
    ...                          EngineProfile(prototypes=500), snapshot_every=50)
    >>> snapshots = [learned.snapshot for learned in
    ...              (pipeline.learn(t, values) for t, values in zip(stream.times, stream.values))
    ...              if learned.snapshot is not None]
    >>> pipeline.steps, [snapshot.step for snapshot in snapshots], snapshots[0].step_sizes.shape
    (112, [50, 100], (108, 500))
    >>> restored = HordePipeline.from_state_dict(pipeline.state_dict())
    >>> restored.digest() == pipeline.digest()
    True
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], profile: EngineProfile | None = None,
                 sensor_names: Sequence[str] | None = None, snapshot_every: int = 100, horde: Horde | None = None):
        self.profile = EngineProfile() if profile is None else profile
        if int(snapshot_every) < 1:
            raise ValueError(f"snapshot_every must be >= 1, got {snapshot_every}")
        self.snapshot_every = int(snapshot_every)
        self.normaliser = MinMaxNormaliser.from_ranges(low, high, sensor_names)
        n_sensors = self.normaliser.n_sensors
        self.coder = SelectiveKanervaCoder(n_dims=n_sensors, n_prototypes=self.profile.prototypes,
                                           n_active=self.profile.n_active, seed=self.profile.seed)
        if horde is None:
            horde = Horde(n_gvfs=n_sensors, n_features=self.coder.n_features, learner=self.profile.learner,
                          gamma=self.profile.gamma, lam=self.profile.lam, alpha=self.profile.initial_alpha,
                          theta=self.profile.theta, tau=self.profile.tau, dtype=np.dtype(self.profile.dtype))
        elif horde.n_features != self.coder.n_features:
            raise ValueError(f"the Horde has {horde.n_features} features, the coder {self.coder.n_features}")
        self.horde = horde
        self.last_active: np.ndarray | None = None
        # Invariant 4: rows that may differ from the last saved state; None: no saved state to
        # differ from (or every row may differ).
        self._rows_changed: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return self.horde.steps

    @property
    def n_sensors(self) -> int:
        return self.normaliser.n_sensors

    # ------------------------------------------------------------------ learning
    def normalise(self, values) -> np.ndarray:
        """Readings (one, or ``n x n_sensors``) mapped into [0, 1) as the coder takes them."""
        return self.normaliser.transform(np.asarray(values, dtype=np.float64), count_clipped=False)

    def learn(self, t: float, values, cumulants=None) -> LearnedReading:
        """Learn one raw reading taken at device time ``t``.

        ``cumulants``: what the GVFs predict the discounted sum of (one per GVF); default, as
        the service learns, the normalised reading (GVF i predicts sensor i).
        """
        observation = self.normalise(values)
        return self._learn_features(float(t), self.coder.encode(observation),
                                    observation if cumulants is None else cumulants)

    def learn_batch(self, times, values, cumulants=None) -> list[LearnedReading]:
        """Learn many readings in order; the same model as :meth:`learn` one at a time."""
        observations = self.normalise(np.atleast_2d(values))
        features = self.coder.encode_batch(observations)
        cumulants = observations if cumulants is None else cumulants
        return [self._learn_features(float(t), active, cumulant)
                for t, active, cumulant in zip(times, features, cumulants)]

    def _learn_features(self, t: float, active: np.ndarray, cumulants) -> LearnedReading:
        td_errors = None
        if self.last_active is not None:
            scale_before = getattr(self.horde, "log_step_size_scale", None)
            scale_before = None if scale_before is None or self._rows_changed is None else scale_before.copy()
            td_errors = self.horde.update(self.last_active, active, cumulants)
            if self._rows_changed is not None:
                self._rows_changed[self.last_active] = True
                self._rows_changed[active] = True
                if scale_before is not None and _scale_folded(scale_before, self.horde.log_step_size_scale):
                    self._rows_changed = None
        self.last_active = active
        snapshot = None
        if td_errors is not None and self.horde.steps % self.snapshot_every == 0:
            snapshot = self.snapshot(t)
        return LearnedReading(t, self.horde.predict(active), td_errors, snapshot)

    def snapshot(self, t: float) -> StepSizeSnapshot:
        """The step sizes now (also between cadences, e.g. for a display)."""
        return StepSizeSnapshot(self.horde.steps, float(t), self.horde.step_sizes(), self.horde.updated_features())

    def predict(self) -> np.ndarray:
        """Every GVF's prediction for the last reading's state (zeros before the first)."""
        if self.last_active is None:
            return np.zeros(self.horde.n_gvfs)
        return self.horde.predict(self.last_active)

    # ------------------------------------------------------------------ saving
    def state_dict(self) -> dict[str, Any]:
        """The whole state: the profile, ranges, cadence, the Horde's arrays and the last features."""
        return {"profile": self.profile.to_dict(), "low": self.normaliser.low.copy(),
                "high": self.normaliser.high.copy(), "sensor_names": self.normaliser.sensor_names,
                "snapshot_every": self.snapshot_every, "horde": self.horde.state_dict(),
                LAST_ACTIVE_KEY: None if self.last_active is None else self.last_active.copy()}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> "HordePipeline":
        missing = {"profile", "low", "high", "horde", LAST_ACTIVE_KEY} - set(state)
        if missing:
            raise KeyError(f"pipeline state lacks {sorted(missing)}")
        pipeline = cls(state["low"], state["high"], EngineProfile.from_dict(state["profile"]),
                       state.get("sensor_names"), state.get("snapshot_every", 100))
        pipeline.load_learning_state(state["horde"], state[LAST_ACTIVE_KEY])
        return pipeline

    def load_learning_state(self, horde_state: dict[str, Any], last_active: np.ndarray | None) -> None:
        """Continue from a saved Horde state and last features (the rest is this pipeline's)."""
        horde = Horde.from_state_dict(horde_state)
        if horde.n_features != self.coder.n_features:
            raise ValueError(f"saved Horde has {horde.n_features} features, this pipeline's coder "
                             f"{self.coder.n_features}")
        self.horde = horde
        self.last_active = None if last_active is None else np.asarray(last_active)
        self.mark_saved()

    # ------------------------------------------------------- incremental saving (invariant 4)
    def changed_rows(self) -> np.ndarray | None:
        """Sorted indices of the feature rows that may differ from the last saved state.

        None while there is no saved state to compare with (a new pipeline, before its first
        :meth:`mark_saved`) or after a step that changed every row (a step-size scale fold):
        the next checkpoint must then hold the whole state. Not cleared here: the caller
        clears it with :meth:`mark_saved` once the checkpoint is stored, so that a failed
        write loses no row.
        """
        return None if self._rows_changed is None else np.flatnonzero(self._rows_changed)

    def mark_saved(self) -> None:
        """The current learning state is saved: count changed rows from here.

        With lambda > 0 the rows whose trace is non-zero now are counted as changed at
        once: their weights move at the next steps although they may never be active.
        """
        changed = np.zeros(self.horde.n_features, dtype=bool)
        traces = self.horde.traces
        if traces is not None:
            changed |= traces.any(axis=1)
        self._rows_changed = changed

    def digest(self) -> str:
        return state_digest(self.horde.state_dict(), self.last_active)

    def __repr__(self) -> str:
        p = self.profile
        return (f"HordePipeline({self.n_sensors} sensors, {p.prototypes} prototypes / {p.n_active} active, "
                f"{p.learner}, gamma={p.gamma}, steps={self.steps})")


def _scale_folded(before: np.ndarray, after: np.ndarray) -> bool:
    """Whether a TIDBD step may have folded a GVF's log step-size scale into every row.

    Without a fold the scale only falls (it loses ``log M`` with overshoot ``M >= 1``); a
    fold sets it to exactly 0. So a scale that rose, or that is 0 and was 0 (a fold from 0,
    or ``M = 1`` after an earlier fold: taken as a fold, which costs a full checkpoint and
    never a missed row), means every row may have changed.
    """
    return bool(np.any((after > before) | ((after == 0.0) & (before == 0.0))))
