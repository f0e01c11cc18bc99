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
2. The whole learning state is the Horde's state, the last reading's features and the
   stream state (:meth:`HordePipeline.stream_state`: the missing-value hold, the last
   learned reading's time, the gap count) (:meth:`HordePipeline.state_dict`);
   :meth:`HordePipeline.digest` hashes the first two, and the stream state from the first
   missing value or gap on (:func:`stream_in_use`). Until then the stream state is the last
   learned reading's raw values and time only (the reading ``last_active`` codes); leaving
   it out keeps every digest stored before missing values and gaps existed valid. It is
   saved and restored with the rest all the same (checkpoints hold it whole).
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
   neither :meth:`HordePipeline.state_dict` nor the digest. A new episode (invariant 6)
   zeroes the traces, which only touches rows already counted (traced at the mark, or
   active since).
5. Missing values (NaN in a raw reading) never reach the normaliser and never become 0:
   :class:`engine.datasets.MissingValueHold`, owned by the pipeline, replaces each by its
   sensor's last reported value (before a first report, and after a gap, the middle of the
   declared range) and counts them per sensor. A reading with *every* value missing is
   skipped: counted (``skipped_readings``), not learned, no transition, no time for the
   gap test, and the previous features stay (:attr:`LearnedReading.skipped`). A reading
   without a missing value goes through the hold unchanged, bit for bit.
6. Time gaps: a learned reading more than the gap limit after the previous *learned* one
   (``t - previous_t > gap_limit()``; skipped readings do not count) starts a new episode,
   as the first reading does: no transition and no TD step from the features before the
   gap, eligibility traces zeroed (none carries over the gap), the hold holds nothing from
   before it (:meth:`~engine.datasets.MissingValueHold.start_segment`), and ``gaps`` counts
   it (:attr:`LearnedReading.after_gap`). ``max_gap_s=None`` never starts one. Five hours
   without readings are not learned as one step of a robot that stood still. What an
   episode keeps: the weights, step sizes and meta-learning state (TIDBD's ``h``).
7. The gap limit is the device's own: ``max(max_gap_s, GAP_FACTOR x its sample period)``,
   the sample period measured as the median of the first :data:`PERIOD_SAMPLES` intervals
   between learned readings (once :data:`MIN_PERIOD_SAMPLES` are known; ``max_gap_s`` alone
   before). A device that reports once a minute is not cut into one-reading episodes by a
   60 s floor: after its first intervals its limit is ten minutes. The intervals are part of
   the stream state, so the limit a restarted learner applies is the one it had.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from engine.coding import SelectiveKanervaCoder
from engine import reading_kernels
from engine.datasets import BELOW_ONE, GAP_FACTOR, MinMaxNormaliser, MissingValueHold
from engine.horde import Horde
from engine.profile import EngineProfile

__all__ = ["HordePipeline", "LearnedReading", "StepSizeSnapshot", "state_digest", "stream_in_use",
           "LAST_ACTIVE_KEY", "STREAM_KEYS"]

#: The entry of a saved pipeline state that holds the last reading's features.
LAST_ACTIVE_KEY = "last_active"
#: The entries of the stream state (invariants 5 and 6), as :meth:`HordePipeline.stream_state`
#: gives them and checkpoints store them: the hold's held values, which sensors have reported,
#: the missing values per sensor, the readings skipped, the last learned reading's time (NaN
#: before the first) and the episodes started at a gap.
STREAM_KEYS = ("stream_held", "stream_reported", "stream_missing_counts", "stream_skipped_readings",
               "stream_previous_t", "stream_gaps", "stream_intervals", "stream_n_intervals")
#: Intervals between learned readings kept to measure a device's sample period (invariant 7).
PERIOD_SAMPLES = 64
#: Intervals needed before the measured period raises the gap limit.
MIN_PERIOD_SAMPLES = 8


def stream_in_use(stream: dict | None) -> bool:
    """Whether a stream state has ever changed learning: a value was missing, or a gap started
    an episode. Only then is it part of the digest (invariant 2)."""
    if not stream:
        return False
    return bool(np.any(np.asarray(stream["stream_missing_counts"]))
                or int(np.asarray(stream["stream_skipped_readings"])) > 0
                or int(np.asarray(stream["stream_gaps"])) > 0)


def state_digest(horde_state: dict, last_active: np.ndarray | None, stream: dict | None = None) -> str:
    """sha256 of everything a pipeline needs to continue: the Horde's state, the last features
    and (once in use, :func:`stream_in_use`) the stream state.

    Every entry is taken as a numpy array (a plain number becomes a 0-d one), so a state
    and the same state read back from a checkpoint give the same digest. A stream state
    that was never in use adds nothing: the digest is the one of a pipeline without it.
    """
    digest = hashlib.sha256()
    entries = dict(horde_state)
    entries[LAST_ACTIVE_KEY] = np.array([], dtype=np.int64) if last_active is None else last_active
    if stream_in_use(stream):
        entries.update({key: stream[key] for key in STREAM_KEYS})
    for key in sorted(entries):
        array = np.ascontiguousarray(np.asarray(entries[key]))
        digest.update(f"{key}|{array.dtype.str}|{array.shape}|".encode())
        # the array's own buffer where it has one (no copy of a 100 MB state); the same bytes
        digest.update(memoryview(array).cast("B") if array.ndim and array.dtype.kind in "biuf" else array.tobytes())
    return digest.hexdigest()


@dataclass
class StepSizeSnapshot:
    """The Horde's step sizes after learning step ``step`` (device time ``t``), of the features
    learned so far.

    ``updated`` marks the features learned at least once (``n_features``); ``updated_step_sizes``
    is ``n_gvfs x updated.sum()``, C-ordered: the step sizes of those features, in feature
    order. The others still hold their initial relative step size and say nothing about a
    sensor, and no consumer reads them (the detector's means and the histograms are over
    learned features): most of a 4,000-prototype Horde's features are never active on one
    robot's readings (the MPL: 362 after 8,000 readings). :meth:`step_sizes_of` gives any
    subset of them.
    """

    step: int
    t: float
    updated_step_sizes: np.ndarray
    updated: np.ndarray

    def step_sizes_of(self, features) -> np.ndarray:
        """``n_gvfs x features.sum()``: the step sizes of the features a boolean mask marks,
        all of them learned (within ``updated``)."""
        features = np.asarray(features, dtype=bool)
        if features.shape != self.updated.shape:
            raise ValueError(f"expected a mask of {self.updated.size} features, got shape {features.shape}")
        if np.any(features & ~self.updated):
            raise ValueError("the snapshot holds the step sizes of learned features only")
        if np.array_equal(features, self.updated):
            return self.updated_step_sizes
        columns = np.cumsum(self.updated)[features] - 1  # each feature's column among the learned
        return np.ascontiguousarray(self.updated_step_sizes[:, columns])


@dataclass
class LearnedReading:
    """What learning one reading gave: every GVF's prediction for the new state, each GVF's
    TD error (None on the first reading, where no step is taken) and the snapshot, if due.

    ``skipped``: every value was missing; nothing was learned and ``predictions`` are those
    of the previous reading's state (invariant 5). ``after_gap``: the reading came more than
    ``max_gap_s`` after the previous learned one and started a new episode (invariant 6).
    """

    t: float
    predictions: np.ndarray
    td_errors: np.ndarray | None
    snapshot: StepSizeSnapshot | None
    skipped: bool = False
    after_gap: bool = False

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
    max_gap_s
        A learned reading more than this many seconds after the previous learned one starts
        a new episode (invariant 6); None (default): never.

    Examples
    --------
    >>> from engine.mpl import MPL_SENSORS, MPLSession
    >>> stream = MPLSession(duration_s=30.0, seed=1).generate()
    >>> pipeline = HordePipeline([s.low for s in MPL_SENSORS], [s.high for s in MPL_SENSORS],
    ...                          EngineProfile(prototypes=500), snapshot_every=50)
    >>> snapshots = [learned.snapshot for learned in
    ...              (pipeline.learn(t, values) for t, values in zip(stream.times, stream.values))
    ...              if learned.snapshot is not None]
    >>> pipeline.steps, [snapshot.step for snapshot in snapshots], snapshots[0].updated.shape
    (112, [50, 100], (500,))
    >>> snapshots[0].updated_step_sizes.shape == (108, snapshots[0].updated.sum())
    True
    >>> restored = HordePipeline.from_state_dict(pipeline.state_dict())
    >>> restored.digest() == pipeline.digest()
    True
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], profile: EngineProfile | None = None,
                 sensor_names: Sequence[str] | None = None, snapshot_every: int = 100, horde: Horde | None = None,
                 max_gap_s: float | None = None):
        self.profile = EngineProfile() if profile is None else profile
        if int(snapshot_every) < 1:
            raise ValueError(f"snapshot_every must be >= 1, got {snapshot_every}")
        self.snapshot_every = int(snapshot_every)
        if max_gap_s is not None and not float(max_gap_s) > 0:  # NaN fails too
            raise ValueError(f"max_gap_s must be positive (or None: never), got {max_gap_s!r}")
        self.max_gap_s = None if max_gap_s is None else float(max_gap_s)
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
        # Invariants 5 and 6: the stream state (see stream_state).
        self.hold = MissingValueHold(self.normaliser.low, self.normaliser.high, self.normaliser.sensor_names)
        self.previous_t: float | None = None
        self.gaps = 0
        self.intervals = np.full(PERIOD_SAMPLES, np.nan)
        self.n_intervals = 0
        self._period: float | None = None  # the cached sample_period_s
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

        ``values``: one per sensor, NaN where a sensor did not report (invariant 5).
        ``cumulants``: what the GVFs predict the discounted sum of (one per GVF); default, as
        the service learns, the normalised reading (GVF i predicts sensor i), held values
        included.
        """
        t = float(t)
        raw = np.asarray(values, dtype=np.float64)
        if raw.shape != (self.n_sensors,):
            raise ValueError(f"expected {self.n_sensors} values, got shape {raw.shape}")
        if np.isnan(raw).all():
            self.hold.fill(raw)  # counted; the held values do not change
            return self._skipped(t)
        after_gap = self._advance_clock(t)
        if after_gap:
            self.hold.start_segment()
            self._start_episode()
        observation = self._fill_and_normalise(raw)
        return self._learn_features(t, self.coder.encode(observation),
                                    observation if cumulants is None else cumulants, after_gap)

    def _fill_and_normalise(self, raw: np.ndarray) -> np.ndarray:
        """One reading through the hold and the normaliser (the clipped values are not counted,
        as :meth:`normalise` does not): one compiled pass where numba is installed, the same
        bits as the numpy path (``tests/test_reading_kernels.py``)."""
        hold, normaliser = self.hold, self.normaliser
        if not (reading_kernels.AVAILABLE and type(hold) is MissingValueHold
                and type(normaliser) is MinMaxNormaliser and raw.flags.c_contiguous):
            filled, _ = hold.fill(raw)
            return self.normalise(filled)
        observation, held = np.empty(raw.shape[0]), np.empty(raw.shape[0])
        n_missing = reading_kernels.fill_and_normalise(
            raw, hold.held, hold.reported, hold.missing_counts, normaliser.low, normaliser._scale,
            normaliser._constant, BELOW_ONE, held, observation)
        hold.held = held
        hold.skipped_readings += n_missing == raw.shape[0]
        return observation

    def learn_batch(self, times, values, cumulants=None) -> list[LearnedReading]:
        """Learn many readings in order; the same model as :meth:`learn` one at a time.

        One :class:`LearnedReading` per reading, skipped ones included. The gap test and the
        hold's segments are those :meth:`learn` applies reading by reading; only the learned
        readings are coded, in one matrix product.
        """
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        raw = np.asarray(values, dtype=np.float64)
        raw = raw.reshape(-1, self.n_sensors) if raw.ndim == 1 and raw.size == self.n_sensors else raw
        if raw.ndim != 2 or raw.shape != (times.size, self.n_sensors):
            raise ValueError(f"expected {times.size} readings of {self.n_sensors} values, got shape {raw.shape}")
        skipped = np.isnan(raw).all(axis=1)
        kept = np.flatnonzero(~skipped)
        # The clock in time order, as one at a time: the gap test and the measured period.
        starts = np.array([self._advance_clock(float(t)) for t in times[kept]], dtype=bool)
        # Fill in time order, a new hold segment at each gap: rows before a gap's first
        # reading (skipped ones too) are filled with what was held before it, as one at a time.
        filled = np.empty_like(raw)
        bounds = [0] + kept[starts].tolist() + [raw.shape[0]]
        for segment, (start, stop) in enumerate(zip(bounds, bounds[1:])):
            if segment:
                self.hold.start_segment()
            filled[start:stop], _ = self.hold.fill(raw[start:stop])
        everything = kept.size == raw.shape[0]  # the common case: no copies of the inputs
        observations = self.normalise(filled if everything else filled[kept])
        features = self.coder.encode_batch(observations) if kept.size else None
        if cumulants is None:
            cumulants = observations
        elif not everything:
            cumulants = np.asarray(cumulants)[kept]
        learned, k = [], 0
        for index in range(raw.shape[0]):
            t = float(times[index])
            if skipped[index]:
                learned.append(self._skipped(t))
                continue
            if starts[k]:
                self._start_episode()
            learned.append(self._learn_features(t, features[k], cumulants[k], bool(starts[k])))
            k += 1
        return learned

    @property
    def sample_period_s(self) -> float | None:
        """The measured sample period (median of the first intervals), None before any."""
        if not self.n_intervals:
            return None
        # The median of at most PERIOD_SAMPLES intervals, fixed once they are known: computed
        # once per new interval (every writer of the intervals sets _period to None), not at
        # every reading's gap test.
        if self._period is None:
            self._period = float(np.median(self.intervals[: self.n_intervals]))
        return self._period

    def gap_limit(self) -> float | None:
        """Seconds after which a reading starts a new episode (invariant 7); None: never."""
        if self.max_gap_s is None:
            return None
        if self.n_intervals < MIN_PERIOD_SAMPLES:
            return self.max_gap_s
        return max(self.max_gap_s, GAP_FACTOR * self.sample_period_s)

    def _advance_clock(self, t: float) -> bool:
        """Whether the learned reading at ``t`` starts a new episode; records its interval."""
        previous_t, self.previous_t = self.previous_t, t
        if previous_t is None:
            return False
        limit = self.gap_limit()  # from the intervals before this one
        if self.n_intervals < PERIOD_SAMPLES:
            self.intervals[self.n_intervals] = t - previous_t
            self.n_intervals += 1
            self._period = None
        return limit is not None and t - previous_t > limit

    def _skipped(self, t: float) -> LearnedReading:
        return LearnedReading(t, self.predict(), None, None, skipped=True)

    def _start_episode(self) -> None:
        """Invariant 6: the next reading only sets S_0 again, and no trace crosses the gap.
        (The caller starts the hold's segment: in a batch it does so while filling.)"""
        self.gaps += 1
        self.last_active = None
        traces = getattr(self.horde, "traces", None)
        if traces is not None and traces.any():
            self.horde.clear_traces()  # the rows were traced, so invariant 4 has them already

    def _learn_features(self, t: float, active: np.ndarray, cumulants, after_gap: bool = False) -> LearnedReading:
        td_errors = None
        if self.last_active is not None:
            folds_before = self.horde.scale_folds
            td_errors = self.horde.update(self.last_active, active, cumulants)
            if self._rows_changed is not None:
                self._rows_changed[self.last_active] = True
                self._rows_changed[active] = True
                if self.horde.scale_folds != folds_before:  # a fold rescaled every row
                    self._rows_changed = None
        self.last_active = active
        snapshot = None
        if td_errors is not None and self.horde.steps % self.snapshot_every == 0:
            snapshot = self.snapshot(t)
        return LearnedReading(t, self.horde.predict(active), td_errors, snapshot, after_gap=after_gap)

    def snapshot(self, t: float) -> StepSizeSnapshot:
        """The step sizes now (also between cadences, e.g. for a display)."""
        updated = self.horde.updated_features()
        return StepSizeSnapshot(self.horde.steps, float(t), self.horde.step_sizes(np.flatnonzero(updated)), updated)

    def predict(self) -> np.ndarray:
        """Every GVF's prediction for the last reading's state (zeros before the first)."""
        if self.last_active is None:
            return np.zeros(self.horde.n_gvfs)
        return self.horde.predict(self.last_active)

    # ------------------------------------------------------------------ saving
    def state_dict(self) -> dict[str, Any]:
        """The whole state: the profile, ranges, cadence, gap limit, the Horde's arrays, the
        last features and the stream state."""
        return {"profile": self.profile.to_dict(), "low": self.normaliser.low.copy(),
                "high": self.normaliser.high.copy(), "sensor_names": self.normaliser.sensor_names,
                "snapshot_every": self.snapshot_every, "max_gap_s": self.max_gap_s,
                "horde": self.horde.state_dict(),
                LAST_ACTIVE_KEY: None if self.last_active is None else self.last_active.copy(),
                "stream": self.stream_state()}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> "HordePipeline":
        missing = {"profile", "low", "high", "horde", LAST_ACTIVE_KEY} - set(state)
        if missing:
            raise KeyError(f"pipeline state lacks {sorted(missing)}")
        pipeline = cls(state["low"], state["high"], EngineProfile.from_dict(state["profile"]),
                       state.get("sensor_names"), state.get("snapshot_every", 100), max_gap_s=state.get("max_gap_s"))
        pipeline.load_learning_state(state["horde"], state[LAST_ACTIVE_KEY], state.get("stream"))
        return pipeline

    def load_learning_state(self, horde_state: dict[str, Any], last_active: np.ndarray | None,
                            stream: dict[str, Any] | None = None) -> None:
        """Continue from a saved Horde state, last features and stream state (the rest is this
        pipeline's). ``stream`` None (a state saved before missing values and gaps were
        handled): a new hold, no previous time, no gaps."""
        horde = Horde.from_state_dict(horde_state)
        if horde.n_features != self.coder.n_features:
            raise ValueError(f"saved Horde has {horde.n_features} features, this pipeline's coder "
                             f"{self.coder.n_features}")
        self.horde = horde
        self.last_active = None if last_active is None else np.asarray(last_active)
        self.load_stream_state(stream)
        self.mark_saved()

    def stream_state(self) -> dict[str, np.ndarray]:
        """The stream state (invariants 5 and 6) as arrays, keyed by :data:`STREAM_KEYS`."""
        hold = self.hold
        return {"stream_held": hold.held.copy(), "stream_reported": hold.reported.copy(),
                "stream_missing_counts": hold.missing_counts.copy(),
                "stream_skipped_readings": np.asarray(hold.skipped_readings, dtype=np.int64),
                "stream_previous_t": np.asarray(np.nan if self.previous_t is None else self.previous_t,
                                                dtype=np.float64),
                "stream_gaps": np.asarray(self.gaps, dtype=np.int64),
                "stream_intervals": self.intervals.copy(),
                "stream_n_intervals": np.asarray(self.n_intervals, dtype=np.int64)}

    def load_stream_state(self, stream: dict[str, Any] | None) -> None:
        """Set the stream state from :meth:`stream_state`'s entries (None: a new one)."""
        hold = MissingValueHold(self.normaliser.low, self.normaliser.high, self.normaliser.sensor_names)
        self.intervals, self.n_intervals, self._period = np.full(PERIOD_SAMPLES, np.nan), 0, None
        if stream is None:
            self.hold, self.previous_t, self.gaps = hold, None, 0
            return
        if "stream_intervals" in stream:
            intervals = np.asarray(stream["stream_intervals"], dtype=np.float64)
            if intervals.shape != (PERIOD_SAMPLES,):
                raise ValueError(f"stream state's intervals have shape {intervals.shape}, expected ({PERIOD_SAMPLES},)")
            self.intervals, self.n_intervals = intervals.copy(), int(np.asarray(stream["stream_n_intervals"]))
        else:  # saved before the measured period (invariant 7): measured again from here on
            stream = {**stream, "stream_intervals": None, "stream_n_intervals": None}
        absent = [key for key in STREAM_KEYS if key not in stream]
        if absent:
            raise KeyError(f"stream state lacks {absent}")
        held = np.asarray(stream["stream_held"], dtype=np.float64)
        reported = np.asarray(stream["stream_reported"], dtype=bool)
        counts = np.asarray(stream["stream_missing_counts"], dtype=np.int64)
        for name, array in (("held", held), ("reported", reported), ("missing_counts", counts)):
            if array.shape != (self.n_sensors,):
                raise ValueError(f"stream state's {name} has shape {array.shape}, this pipeline "
                                 f"{self.n_sensors} sensors")
        hold.held, hold.reported, hold.missing_counts = held.copy(), reported.copy(), counts.copy()
        hold.skipped_readings = int(np.asarray(stream["stream_skipped_readings"]))
        previous_t = float(np.asarray(stream["stream_previous_t"]))
        self.hold = hold
        self.previous_t = None if np.isnan(previous_t) else previous_t
        self.gaps = int(np.asarray(stream["stream_gaps"]))

    def missing_by_sensor(self) -> dict[str, int]:
        """Missing values seen per sensor, every sensor (by name, or index without names)."""
        names = self.normaliser.sensor_names or tuple(str(i) for i in range(self.n_sensors))
        return {name: int(count) for name, count in zip(names, self.hold.missing_counts)}

    @property
    def skipped_readings(self) -> int:
        """Readings seen with every value missing (not learned)."""
        return self.hold.skipped_readings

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
        return state_digest(self.horde.state_dict(copy=False), self.last_active, self.stream_state())

    def __repr__(self) -> str:
        p = self.profile
        return (f"HordePipeline({self.n_sensors} sensors, {p.prototypes} prototypes / {p.n_active} active, "
                f"{p.learner}, gamma={p.gamma}, steps={self.steps})")

