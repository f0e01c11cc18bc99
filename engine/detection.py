"""Sensor-fault detection from a Horde's step sizes: a baseline, a divergence statistic, calibration.

TIDBD adapts one step size per feature per GVF, and how those step sizes move is a
fingerprint of the GVF's sensor: a broken (noisy) sensor drives its own GVF's step sizes
down, a stuck one (a near-constant reading far from where it was) drives them up for a
while. Healthy learning moves step sizes too, and in two ways this module separates from
faults:

* **Every GVF together.** Step sizes spread out and drift over a session for all GVFs at
  once (they share the features and the same rest/movement cycle). The statistic works on
  each GVF's mean log step size *minus the median over all GVFs*, so what moves every
  GVF alike cancels.
* **Slowly.** What remains of healthy movement is slow. The statistic is the change of
  that relative level over a window of ``window`` snapshots, in units of the change the
  same GVF showed over windows of the same length while the device was healthy (the
  baseline). A fault moves its GVFs within a window, tens of baseline units; healthy
  drift over a window is a few units at most.

* **Over the same features.** A fault in one sensor group changes the inputs of the shared
  coder, so features that were rarely active start to learn, for every GVF; their step
  sizes start from the initial value and would move every GVF's mean, most of all those
  whose step sizes sit far from it. The mean is therefore taken over the features that had
  been updated when the healthy sample began, fixed until the next baseline.

The per-GVF summary is :func:`log_step_size_means`, taken at every step-size snapshot
(:meth:`StepSizeDivergence.update_step_sizes` picks the features and takes it).
:class:`StepSizeDivergence` holds the baseline and turns each new snapshot into signed
per-sensor statistics (positive: step sizes rising, stuck-like; negative: falling, broken
or noise-like), a device-level statistic (the largest absolute one), and the sensors it
implicates. The threshold comes from :func:`engine.calibration.calibrate_threshold`: healthy
sessions in, a threshold for a target number of false alarms per hour out. Because the device statistic
is the maximum over all sensors, a threshold on it bounds the family-wise false-alarm
rate over all sensors tested together (no separate multiple-testing correction needed), and
its p-value is family-wise.

References
----------
Günther, Ady, Kearney, Dawson, Pilarski (2020). Examining the Use of Temporal-Difference
Incremental Delta-Bar-Delta for Real-World Predictive Knowledge Architectures.
Frontiers in Robotics and AI 7:34.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The calibration lives in engine.calibration; it is re-exported here, where it was first.
from engine.calibration import TailCalibration, calibrate_threshold

__all__ = [
    "log_step_size_means",
    "relative_levels",
    "DivergenceBaseline",
    "DivergenceScore",
    "StepSizeDivergence",
    "TailCalibration",
    "calibrate_threshold",
]


def log_step_size_means(step_sizes: np.ndarray, updated: np.ndarray | None = None) -> np.ndarray:
    """Per GVF, the mean natural log of its step sizes over the features ever updated.

    Parameters
    ----------
    step_sizes
        ``n_gvfs x n_features`` (as :meth:`engine.horde.Horde.step_sizes` gives).
    updated
        Boolean, per feature: learned at least once. Features never updated still hold
        the initial step size and say nothing about the sensor; with none updated, every
        feature counts. None: every column of ``step_sizes`` counts (they are the chosen
        features' already, as :meth:`engine.pipeline.StepSizeSnapshot.step_sizes_of` gives).

    Examples
    --------
    >>> step_sizes = np.array([[1.0, np.e, 5.0], [np.e ** 2, 1.0, 5.0]])
    >>> log_step_size_means(step_sizes, np.array([True, True, False])).tolist()
    [0.5, 1.0]
    >>> log_step_size_means(step_sizes[:, :2]).tolist()
    [0.5, 1.0]
    """
    step_sizes = np.asarray(step_sizes)
    if updated is not None:
        selected = np.flatnonzero(updated) if np.any(updated) else np.arange(step_sizes.shape[1])
        step_sizes = step_sizes[:, selected]
    # C order, so that each GVF's row is logged and summed as one contiguous array: the same
    # bits as one GVF at a time (numpy's pairwise sum runs along the contiguous axis; a
    # column-ordered copy would be summed in another order).
    return np.log(np.ascontiguousarray(step_sizes, dtype=np.float64)).mean(axis=1)


def relative_levels(log_means: np.ndarray) -> np.ndarray:
    """Each GVF's mean log step size minus the median over all GVFs (per row, if 2-D).

    What moves every GVF alike (the shared drift of healthy learning) cancels.

    Examples
    --------
    >>> relative_levels(np.array([-5.0, -4.0, -4.5, -3.0])).tolist()
    [-0.75, 0.25, -0.25, 1.25]
    """
    log_means = np.asarray(log_means, dtype=np.float64)
    return log_means - np.median(log_means, axis=-1, keepdims=True)


@dataclass
class DivergenceBaseline:
    """What a healthy device looked like: per GVF, the scale of its windowed change.

    ``scales[i]`` is the standard deviation of GVF ``i``'s relative level's change over
    ``window`` snapshots while healthy, floored at ``min_scale_fraction`` of the median
    over GVFs (a GVF whose step sizes did not move at all while healthy would otherwise
    turn any later wobble into a huge statistic). ``reference`` is the relative level at
    the end of the baseline (for display: how far each GVF has moved since).
    """

    window: int
    scales: np.ndarray
    reference: np.ndarray
    n_snapshots: int

    def state_dict(self) -> dict:
        return {"window": self.window, "scales": self.scales.tolist(),
                "reference": self.reference.tolist(), "n_snapshots": self.n_snapshots}

    @classmethod
    def from_state_dict(cls, state: dict) -> "DivergenceBaseline":
        return cls(int(state["window"]), np.asarray(state["scales"], dtype=np.float64),
                   np.asarray(state["reference"], dtype=np.float64), int(state["n_snapshots"]))


@dataclass
class DivergenceScore:
    """One snapshot judged against the baseline.

    ``statistics``: signed, per sensor, in baseline units (positive: step sizes rising).
    ``device_statistic``: the largest absolute one. ``rising`` and ``falling``: indices of
    the sensors implicated, strongest first. ``p_value``: family-wise (over all sensors),
    per evaluation, from the calibrated tail; ``None`` without a tail.
    """

    statistics: np.ndarray
    device_statistic: float
    threshold: float
    rising: list[int] = field(default_factory=list)
    falling: list[int] = field(default_factory=list)
    p_value: float | None = None

    @property
    def diverged(self) -> bool:
        return bool(self.rising or self.falling)


class StepSizeDivergence:
    """Divergence of each GVF's step sizes from a healthy baseline, per step-size snapshot.

    Feed it each snapshot's :func:`log_step_size_means` with :meth:`update`. Before a
    baseline is in place it only remembers; :meth:`fit_baseline` captures one from the
    healthy snapshots seen so far; afterwards every :meth:`update` returns a
    :class:`DivergenceScore`.

    Per sensor ``i`` the statistic is ``(r_i(t) - r_i(t - window)) / scale_i``, where
    ``r_i`` is the GVF's relative level (:func:`relative_levels`) and ``scale_i`` the
    baseline's. A sensor is implicated when its statistic is beyond ``threshold`` and
    within ``attribution_ratio`` of the strongest one of the same sign: a fault in one
    sensor group perturbs the shared features and so, more weakly, every GVF.

    A windowed change fades once the step sizes have settled at their new level, while the
    fault may still be there. So an implicated sensor stays *latched*: it stays implicated
    while its relative level is still ``release_fraction`` thresholds (in its own baseline
    units) beyond where it was when the change began; its statistic is then that
    displacement. While latched it is never implicated with the other sign (the step sizes
    of a repaired sensor coming back is recovery, not a new fault).

    A latch is held at most ``hold`` snapshots after the windowed statistic last implicated
    the sensor, then released (its level then is its new normal). TIDBD's step sizes need
    not come back after a repair: a stuck sensor repaired and one still stuck look alike
    once the change is over, and without the bound a transient excursion, or a healthy
    one, would stay implicated, its alert firing, for ever.

    Parameters
    ----------
    window
        Snapshots over which the change is measured.
    threshold
        On the absolute statistic (calibrate with :func:`calibrate_threshold`).
    attribution_ratio
        Implicated sensors are at least this fraction of the strongest of their sign.
    min_scale_fraction
        Floor of a GVF's scale, as a fraction of the median scale over GVFs.
    release_fraction
        A latched sensor is released once its displacement is below this many thresholds.
    hold
        Snapshots a latch outlasts the windowed statistic's last implication (default:
        ``window``).
    tail
        The calibration, for p-values (optional).

    Examples
    --------
    >>> detector = StepSizeDivergence(window=2, threshold=6.0)
    >>> rng = np.random.default_rng(1)
    >>> healthy = [-5.0 + 0.01 * rng.standard_normal(4) for _ in range(12)]
    >>> for log_means in healthy:
    ...     detector.update(log_means)
    >>> baseline = detector.fit_baseline()
    >>> for _ in range(2):
    ...     score = detector.update(np.array([-5.0, -5.0, -5.0, -5.6]))
    >>> score.falling, score.rising
    ([3], [])

    The change has settled, but the level is still far from where it was: still implicated,
    for ``hold`` (here 2) snapshots after the change left the window, then released.

    >>> for _ in range(2):
    ...     score = detector.update(np.array([-5.0, -5.0, -5.0, -5.6]))
    >>> score.falling, detector.latched
    ([3], {3: -1})
    >>> score = detector.update(np.array([-5.0, -5.0, -5.0, -5.6]))
    >>> score.falling, detector.latched
    ([], {})
    """

    def __init__(self, window: int = 10, threshold: float = 12.0, attribution_ratio: float = 0.5,
                 min_scale_fraction: float = 0.5, tail: TailCalibration | None = None,
                 release_fraction: float = 0.5, hold: int | None = None):
        if window < 1:
            raise ValueError("window must be >= 1")
        if hold is not None and hold < 0:
            raise ValueError(f"hold must be >= 0 snapshots, got {hold}")
        if not 0 < attribution_ratio <= 1:
            raise ValueError("attribution_ratio must be in (0, 1]")
        self.window = int(window)
        self.threshold = float(threshold)
        self.attribution_ratio = float(attribution_ratio)
        self.min_scale_fraction = float(min_scale_fraction)
        self.tail = tail
        self.release_fraction = float(release_fraction)
        self.hold = self.window if hold is None else int(hold)
        self.baseline: DivergenceBaseline | None = None
        # Latched sensors: index -> (sign, relative level where the change began, snapshots
        # since the windowed statistic last implicated it).
        self._latched: dict[int, tuple[int, float, int]] = {}
        # Released sensors whose recovery is still inside the window: index -> (sign it was
        # latched with, snapshots left); not implicated with the other sign meanwhile.
        self._recovering: dict[int, tuple[int, int]] = {}
        # The features the means are taken over: those updated when the healthy sample began.
        self.features: np.ndarray | None = None
        self._levels: list[np.ndarray] = []  # relative levels of recent snapshots, oldest first
        self._healthy: list[np.ndarray] = []  # kept until a baseline is fitted

    # ------------------------------------------------------------------ feeding
    def update_step_sizes(self, step_sizes: np.ndarray, updated: np.ndarray) -> DivergenceScore | None:
        """Take one snapshot of the Horde's step sizes (``n_gvfs x n_features``) and the features
        updated so far; the means are over the sample's features (see the module docstring)."""
        return self.update(log_step_size_means(step_sizes, self.features_for(updated)))

    def features_for(self, updated: np.ndarray) -> np.ndarray:
        """The features to average over now: fixed at the first snapshot of a healthy sample."""
        if self.features is None:
            self.features = np.asarray(updated, dtype=bool).copy()
        return self.features

    def update(self, log_means: np.ndarray) -> DivergenceScore | None:
        """Take one snapshot's per-GVF mean log step sizes; score it once a baseline exists."""
        levels = relative_levels(log_means)
        if not np.all(np.isfinite(levels)):
            raise ValueError("log step-size means must be finite")
        if self._levels and levels.shape != self._levels[-1].shape:
            raise ValueError(f"expected {self._levels[-1].size} GVFs, got {levels.size}")
        self._levels.append(levels)
        del self._levels[:-(self.window + 1)]
        if self.baseline is None:
            self._healthy.append(levels)
            return None
        if len(self._levels) <= self.window:
            return None
        return self.score(self._levels[-1], self._levels[0])

    def score(self, levels: np.ndarray, window_start: np.ndarray) -> DivergenceScore:
        """Judge the relative levels now against those ``window`` snapshots ago and the latches."""
        statistics = (levels - window_start) / self.baseline.scales
        device_statistic = float(np.max(np.abs(statistics)))
        implicated = {+1: self._implicated(statistics), -1: self._implicated(-statistics)}
        for index, (sign, left) in list(self._recovering.items()):
            if index in implicated[-sign]:
                implicated[-sign].remove(index)
            if left <= 1:
                del self._recovering[index]
            else:
                self._recovering[index] = (sign, left - 1)
        for sign, indices in implicated.items():
            for index in indices:
                if index not in self._latched:
                    self._latched[index] = (sign, float(window_start[index]), 0)
        release = self.release_fraction * self.threshold
        for index, (sign, anchor, quiet) in list(self._latched.items()):
            displacement = sign * (levels[index] - anchor) / self.baseline.scales[index]
            if index in implicated[-sign]:
                implicated[-sign].remove(index)
            if index in implicated[sign]:
                self._latched[index] = (sign, anchor, 0)
                continue
            quiet += 1
            if displacement < release or quiet > self.hold:
                del self._latched[index]
                self._recovering[index] = (sign, self.window)
                continue
            self._latched[index] = (sign, anchor, quiet)
            implicated[sign].append(index)
            statistics[index] = sign * max(displacement, sign * statistics[index])
        for sign, indices in implicated.items():  # strongest first, whatever made them implicated
            indices.sort(key=lambda index: (-sign * statistics[index], index))
        return DivergenceScore(
            statistics=statistics, device_statistic=device_statistic, threshold=self.threshold,
            rising=implicated[+1], falling=implicated[-1],
            p_value=None if self.tail is None else self.tail.p_value(device_statistic),
        )

    def _implicated(self, signed: np.ndarray) -> list[int]:
        strongest = float(signed.max())
        if strongest < self.threshold:
            return []
        cut = max(self.threshold, self.attribution_ratio * strongest)
        chosen = np.flatnonzero(signed >= cut)
        return chosen[np.argsort(-signed[chosen], kind="stable")].tolist()

    @property
    def latched(self) -> dict[int, int]:
        """Latched sensors and the sign they are latched with."""
        return {index: sign for index, (sign, _, _) in self._latched.items()}

    # ------------------------------------------------------------------ the baseline
    def fit_baseline(self, healthy_log_means: np.ndarray | None = None) -> DivergenceBaseline:
        """Capture the baseline from the snapshots seen since the last (re)set, or from
        ``healthy_log_means`` (``n_snapshots x n_gvfs`` :func:`log_step_size_means`) if given."""
        if healthy_log_means is not None:
            healthy = relative_levels(healthy_log_means)
        else:
            healthy = np.asarray(self._healthy)
        if healthy.shape[0] < self.window + 2:
            raise ValueError(f"a baseline needs at least {self.window + 2} snapshots, "
                             f"have {healthy.shape[0]}")
        changes = healthy[self.window:] - healthy[:-self.window]
        scales = changes.std(axis=0)
        floor = self.min_scale_fraction * float(np.median(scales))
        scales = np.maximum(scales, max(floor, 1e-12))
        self.baseline = DivergenceBaseline(self.window, scales, healthy[-1].copy(), healthy.shape[0])
        self._healthy = []
        self._latched = {}
        self._recovering = {}
        return self.baseline

    def set_baseline(self, baseline: DivergenceBaseline | None) -> None:
        """Use a stored baseline (or none: collect healthy snapshots for a new one)."""
        if baseline is not None and baseline.window != self.window:
            raise ValueError(f"baseline window {baseline.window} != detector window {self.window}")
        self.baseline = baseline
        self._healthy = []
        self._latched = {}
        self._recovering = {}
        if baseline is None:
            self.features = None  # the next healthy sample picks its own

    @property
    def snapshots_collected(self) -> int:
        """Healthy snapshots gathered towards the next baseline."""
        return len(self._healthy)

    # ------------------------------------------------------------------ saving
    def state_dict(self) -> dict:
        return {
            "window": self.window, "threshold": self.threshold, "attribution_ratio": self.attribution_ratio,
            "min_scale_fraction": self.min_scale_fraction, "release_fraction": self.release_fraction,
            "hold": self.hold,
            "latched": [[index, sign, anchor, quiet] for index, (sign, anchor, quiet) in sorted(self._latched.items())],
            "recovering": [[index, sign, left] for index, (sign, left) in sorted(self._recovering.items())],
            "tail": None if self.tail is None else self.tail.state_dict(),
            "baseline": None if self.baseline is None else self.baseline.state_dict(),
            "levels": [levels.tolist() for levels in self._levels],
            "healthy": [levels.tolist() for levels in self._healthy],
            "features": None if self.features is None else
            {"n": int(self.features.size), "updated": np.flatnonzero(self.features).tolist()},
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> "StepSizeDivergence":
        tail = TailCalibration(**state["tail"]) if state["tail"] is not None else None
        detector = cls(state["window"], state["threshold"], state["attribution_ratio"],
                       state["min_scale_fraction"], tail, state["release_fraction"], state.get("hold"))
        detector.load_memory(state)
        return detector

    def load_memory(self, state: dict) -> None:
        """Take the baseline and the recent snapshots of a :meth:`state_dict`, keeping this
        detector's own threshold, attribution and calibration (a service may have changed them)."""
        if state["window"] != self.window:
            raise ValueError(f"saved window {state['window']} != detector window {self.window}")
        self.baseline = (DivergenceBaseline.from_state_dict(state["baseline"])
                         if state["baseline"] is not None else None)
        self._levels = [np.asarray(levels, dtype=np.float64) for levels in state["levels"]]
        self._healthy = [np.asarray(levels, dtype=np.float64) for levels in state["healthy"]]
        # a latch saved before ``hold`` existed ([index, sign, anchor]) counts as just implicated
        self._latched = {int(entry[0]): (int(entry[1]), float(entry[2]), int(entry[3]) if len(entry) > 3 else 0)
                         for entry in state["latched"]}
        self._recovering = {int(index): (int(sign), int(left)) for index, sign, left in state["recovering"]}
        self.features = None
        if state["features"] is not None:
            self.features = np.zeros(state["features"]["n"], dtype=bool)
            self.features[state["features"]["updated"]] = True
