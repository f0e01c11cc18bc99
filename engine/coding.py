"""Selective Kanerva coding: a state is the set of its nearest prototypes.

The representation of the paper (Günther et al., 2020, after Travnik and Pilarski,
2017): ``n_prototypes`` points drawn uniformly in the unit cube; an observation is
coded by the ``n_active`` prototypes closest to it in Euclidean distance, so exactly
``n_active`` binary features are on at every step.

One file of about 450 lines: the coder, its quantised layout and the numpy transcription
of the compiled selection (``engine.coding_kernels``) share one exactness proof, which is
written once, below, and must be read with both.

Exactness
---------
The reference is float64: prototype i's key is ``0.5 |p_i|^2 - p_i . x`` (the squared
distance halved, less ``0.5 |x|^2``), computed by ``exact_keys`` in one fixed order of
operations, and the active features are the ``n_active`` smallest keys, ties to the
lower index. Every path returns exactly that:

- ``encode`` (one reading, numba): the prototypes, quantised to uint8, are scanned
  once (3.2 MB at the paper's size, a quarter of float32's traffic); each approximate
  score is within a proven bound ``B`` of its key; the prototypes within ``2 B`` of
  the ``n_active``-th best score are ranked by their exact keys, and the choice is
  proven (no prototype left out can rank before the worst chosen) or ranked again with
  a wider limit. No full sort or partition over all prototypes.
- ``encode_batch`` / ``encode_pending`` (many readings, and ``encode`` without numba):
  one float32 matrix product per chunk of rows, then the same proof per row with the
  float32 product's bound. The bound holds for any summation order, so for any BLAS
  kernel and batch size; the exact keys do not depend on the batch; so a row's
  features do not depend on the batch it was encoded in.
"""

from __future__ import annotations

import threading
import weakref
from typing import NamedTuple, Sequence

import numpy as np

from engine import coding_kernels as kernels

__all__ = ["SelectiveKanervaCoder", "encode_pending", "exact_keys"]

# Up to this many prototypes every key is computed exactly: no approximate stage.
_EXACT_UP_TO = 2048
#: One observation reuses the last scan's scores while their keys can have moved by at most
#: this fraction of the scan's bound: the band of prototypes ranked by exact keys then widens
#: by at most half (about 220 more rows at the paper's size, some 50 us, against a 200-350 us
#: scan). A robot at rest stays well inside it (sensor noise of 1e-4 of the range on 108
#: sensors: about 0.28 of the bound); a moving one gets a new scan at every reading.
_RESCAN_AT = 0.5
# Observations per matrix product in the batched stage (bounds its temporary array).
_ROWS_PER_CHUNK = 64
# Levels of the uint8 quantisation of the prototypes (q = round(255 p), p in [0, 1)).
_LEVELS = 255
_U32 = 2.0**-24
_U64 = 2.0**-53


#: What :class:`SelectiveKanervaCoder` does with an observation outside [0, 1].
OUT_OF_RANGE_POLICIES = ("raise", "clip", "accept")


def _gamma(n: int, unit: float) -> float:
    """Higham's gamma_n = n u / (1 - n u): the relative error bound of an n-term sum."""
    return n * unit / (1.0 - n * unit)


def exact_keys(prototypes, half_squared_norms, observation, rows=None) -> np.ndarray:
    """The float64 ranking keys ``0.5 |p_i|^2 - p_i . x`` in one fixed order of operations.

    The reference of the coder: the nearest prototypes are the ``n_active`` smallest keys,
    ties to the lower index. Each key is the same bits however many are computed and in
    whichever batch (eight running sums over ``j mod 8``, combined pairwise, then the
    remaining dimensions), and the compiled selection (``engine.coding_kernels``) computes the
    same bits.

    Examples
    --------
    >>> prototypes = np.array([[0.0, 0.0], [1.0, 1.0]])
    >>> exact_keys(prototypes, 0.5 * (prototypes**2).sum(axis=1), np.array([0.25, 0.5]))
    array([0.  , 0.25])
    """
    prototypes = prototypes if rows is None else prototypes[rows]
    norms = half_squared_norms if rows is None else half_squared_norms[rows]
    n_dims = prototypes.shape[1]
    blocks = n_dims // 8
    sums = np.zeros((prototypes.shape[0], 8))
    for block in range(blocks):
        sums += prototypes[:, 8 * block:8 * block + 8] * observation[8 * block:8 * block + 8]
    dot = ((sums[:, 0] + sums[:, 1]) + (sums[:, 2] + sums[:, 3])) + (
        (sums[:, 4] + sums[:, 5]) + (sums[:, 6] + sums[:, 7]))
    for j in range(8 * blocks, n_dims):
        dot += prototypes[:, j] * observation[j]
    return norms - dot


def _choose(keys, indices, n_active):
    """The ``n_active`` smallest keys by (key, index); ``indices`` increasing. (numpy path)"""
    worst = np.partition(keys, n_active - 1)[n_active - 1]
    chosen = keys < worst
    ties = np.flatnonzero(keys == worst)[: n_active - int(chosen.sum())]
    chosen[ties] = True
    return indices[chosen], worst


class _Scan(NamedTuple):
    """The last quantised scan of ``SelectiveKanervaCoder._nearest_one``: a cache, never state.

    ``scores`` are the approximate keys of ``observation`` within ``bound``;
    ``shortlist`` holds (increasing) every prototype scoring at most ``cutoff``;
    ``largest`` is the largest score among the chosen prototypes and ``shift`` how far
    that moved between recent scans (decaying).
    """

    observation: np.ndarray
    scores: np.ndarray
    low: float
    high: float
    bound: float
    shortlist: np.ndarray
    cutoff: float
    largest: float
    shift: float

    def next_cutoff(self, bound: float) -> float:
        """The next scan's shortlist cutoff: a guess, checked by the selection.

        The next scan's ``n_active``-th score lies near this one's (``largest``, moved by
        about ``shift``); its candidates reach 2 of its bounds above that, and those of a
        reading reusing it up to 3 (``_RESCAN_AT``); plus the histogram's bins of slack.
        A cutoff too low costs a pass over every score, never a wrong feature.
        """
        return self.cutoff_at(self.largest, self.low, bound, self.shift)

    @staticmethod
    def cutoff_at(largest: float, low: float, bound: float, shift: float) -> float:
        return largest + 4.0 * shift + 3.5 * bound + 0.002 * (largest - low)


class _PrototypeLayout:
    """Prototypes and what the search derives from them, computed once and then only read.

    :meth:`shared` gives every coder of the same ``(n_dims, n_prototypes, seed)`` the same
    layout (their prototypes are the same draw), for as long as one of them holds it. The
    prototypes are read-only; a coder whose prototypes are changed (a test's ties) makes a
    layout of its own (``SelectiveKanervaCoder._derive``). The lazily built parts are made
    under a lock: the learners of one process encode on several threads.
    """

    _shared: "weakref.WeakValueDictionary[tuple[int, int, int], _PrototypeLayout]" = weakref.WeakValueDictionary()
    _shared_lock = threading.Lock()

    def __init__(self, prototypes: np.ndarray):
        self.prototypes = prototypes
        # |p - x|^2 = |p|^2 - 2 p.x + |x|^2; the last term is the same for every
        # prototype, so the ranking needs only the first two: one matrix-vector product.
        self.half_squared_norms = 0.5 * np.einsum("ij,ij->i", prototypes, prototypes)
        self.max_half_squared_norm = float(self.half_squared_norms.max())
        self.zeros = np.zeros(prototypes.shape[0])
        self.every_index = np.arange(prototypes.shape[0], dtype=np.int64)
        self.max_prototype_norm = float(np.sqrt(2.0 * self.max_half_squared_norm)) * (1.0 + 1e-12)
        for array in (self.half_squared_norms, self.zeros, self.every_index):
            array.flags.writeable = False
        self._quantised = None  # blocked uint8 prototypes and their error norm, on first use
        self._prototypes32 = None
        self._lock = threading.Lock()
        self.key: tuple[int, int, int] | None = None  # (n_dims, n_prototypes, seed) of a shared draw

    @classmethod
    def shared(cls, n_dims: int, n_prototypes: int, seed: int) -> "_PrototypeLayout":
        key = (n_dims, n_prototypes, seed)
        with cls._shared_lock:
            layout = cls._shared.get(key)
            if layout is None:
                prototypes = np.random.default_rng(seed).random((n_prototypes, n_dims))
                prototypes.flags.writeable = False
                layout = cls(prototypes)
                layout.key = key
                cls._shared[key] = layout
            return layout

    def __deepcopy__(self, memo):
        # Never changed once made: a copied coder (a copied monitor) shares it, and the arrays
        # its coder points at, as the original does.
        for array in (self.prototypes, self.half_squared_norms, self.zeros, self.every_index):
            memo[id(array)] = array
        return self

    def __reduce__(self):
        if self.key is not None:
            return type(self).shared, self.key
        return type(self), (self.prototypes,)

    def prototypes32(self) -> np.ndarray:
        """float32 prototypes, for the batched (matrix-product) stage; made on first use."""
        if self._prototypes32 is None:
            with self._lock:
                if self._prototypes32 is None:
                    self._prototypes32 = self.prototypes.astype(np.float32)
        return self._prototypes32

    def quantisation(self):
        """uint8 prototypes ``q = round(255 p)`` blocked for the scan, the bound E, sum(e_i).

        With ``e_i = p_i - q_i / 255``: ``e_i . x = mean(x) sum(e_i) + (e_i - mean(e_i)) . (x - mean(x))``
        (the cross terms vanish), so E is the largest ``|e_i - mean(e_i)|_2``.
        """
        if self._quantised is None:
            with self._lock:
                if self._quantised is None:
                    self._quantised = self._quantise()
        return self._quantised

    @property
    def max_abs_centring(self) -> float:
        """A constant of the bound (computed per reading it was a third of ``_bounds``)."""
        return self.quantisation()[3]

    def _quantise(self):
        lanes = kernels.SCAN_LANES
        n_prototypes, n_dims = self.prototypes.shape
        q = np.rint(self.prototypes * _LEVELS)
        residual = self.prototypes - q / _LEVELS
        # p.x = q.x / 255 + e.x, and e.x = mean(x) sum(e) + e.(x - mean(x)): the first
        # term is computed (``centring`` = sum(e)), the second bounded.
        centring = residual.sum(axis=1)
        residual -= residual.mean(axis=1, keepdims=True)
        error = float(np.sqrt((residual**2).sum(axis=1)).max())
        n_blocks = -(-n_prototypes // lanes)
        padded = np.zeros((n_blocks * lanes, n_dims), dtype=np.uint8)
        padded[:n_prototypes] = q.astype(np.uint8)
        blocks = np.ascontiguousarray(padded.reshape(n_blocks, lanes, n_dims).transpose(0, 2, 1))
        return blocks, error * (1.0 + 1e-9), centring, float(np.abs(centring).max())


class SelectiveKanervaCoder:
    """Binary features from the ``n_active`` prototypes nearest to an observation.

    Parameters
    ----------
    n_dims
        Length of an observation; observations lie in ``[0, 1]^n_dims``, where the
        prototypes are (see ``out_of_range``).
    n_prototypes
        Number of prototypes, drawn uniformly from ``[0, 1]^n_dims`` with
        ``numpy.random.default_rng(seed)``.
    n_active
        Number of prototypes active for every observation (the paper's
        ``round(n * eta)``).
    seed
        Seed of the prototype draw: the same seed gives the same prototypes.
    bias
        Add one always-on feature, index ``n_prototypes``, as the authors' code
        does. Off by default: the paper's features are exactly the prototypes.
    input_margin
        Map each input linearly from ``[0, 1]`` into ``[m, 1 - m]`` before coding,
        so that the prototypes surround the data (the authors' code uses 0.05).
        0 (the default) codes the observation as given.
    out_of_range
        What an observation value outside ``[0, 1]`` does: ``"raise"`` (the default) a
        ValueError naming it, since it usually means readings that were not normalised;
        ``"clip"`` it into ``[0, 1]``; ``"accept"`` code it as given (the nearest
        prototypes are then all on the cube's face).

    Attributes
    ----------
    prototypes
        The ``n_prototypes x n_dims`` array of prototype positions.
    n_features
        Length of the binary feature vector: ``n_prototypes`` plus one with ``bias``.

    Examples
    --------
    >>> coder = SelectiveKanervaCoder(n_dims=2, n_prototypes=50, n_active=3, seed=1)
    >>> active = coder.encode([0.2, 0.7])
    >>> len(active), coder.n_features
    (3, 50)
    >>> distances = np.linalg.norm(coder.prototypes - [0.2, 0.7], axis=1)
    >>> bool(distances[active].max() <= np.delete(distances, active).min())
    True
    >>> coder.encode_batch([[0.2, 0.7], [0.9, 0.1]]).shape
    (2, 3)
    >>> same = SelectiveKanervaCoder.from_state_dict(coder.state_dict())
    >>> bool(np.array_equal(same.prototypes, coder.prototypes))
    True

    References
    ----------
    Travnik, J. B., and Pilarski, P. M. (2017). Representing high-dimensional data to
    intelligent prostheses and other wearable assistive robots: a first comparison of
    tile coding and selective Kanerva coding. ICORR 2017.

    Günther, J., Ady, N. M., Kearney, A., Dawson, M. R., and Pilarski, P. M. (2020).
    Examining the use of temporal-difference incremental delta-bar-delta for
    real-world predictive knowledge architectures. Frontiers in Robotics and AI 7:34.
    """

    def __init__(
        self,
        n_dims: int,
        n_prototypes: int,
        n_active: int,
        seed: int = 0,
        bias: bool = False,
        input_margin: float = 0.0,
        out_of_range: str = "raise",
    ) -> None:
        if out_of_range not in OUT_OF_RANGE_POLICIES:
            raise ValueError(f"out_of_range must be one of {OUT_OF_RANGE_POLICIES}, got {out_of_range!r}")
        if n_dims < 1:
            raise ValueError(f"n_dims must be at least 1, got {n_dims}")
        if not 1 <= n_active <= n_prototypes:
            raise ValueError(
                f"n_active must be between 1 and n_prototypes={n_prototypes}, got {n_active}"
            )
        if not 0.0 <= input_margin < 0.5:
            raise ValueError(f"input_margin must be in [0, 0.5), got {input_margin}")
        self.n_dims = int(n_dims)
        self.n_prototypes = int(n_prototypes)
        self.n_active = int(n_active)
        self.seed = int(seed)
        self.bias = bool(bias)
        self.input_margin = float(input_margin)
        self.out_of_range = out_of_range
        # The same draw for every coder of these sizes and seed (every device of a profile), so
        # one read-only copy and what the search derives from it serve them all: at 300 devices of
        # the default engine 1 GB of prototypes less per worker, and a scan that finds them cached.
        self._layout = _PrototypeLayout.shared(self.n_dims, self.n_prototypes, self.seed)
        self.prototypes = self._layout.prototypes
        self.n_features = self.n_prototypes + int(self.bias)
        self._derive()

    def _derive(self) -> None:
        """Everything computed from ``prototypes`` (call again after changing them: changed
        prototypes get a layout of their own, the shared one is left as it was)."""
        if self._layout is None or self._layout.prototypes is not self.prototypes:
            self._layout = _PrototypeLayout(self.prototypes)
        layout = self._layout
        self._half_squared_norms = layout.half_squared_norms
        self._max_half_squared_norm = layout.max_half_squared_norm
        self._prototypes32_cache = None  # this coder's own float32 prototypes (a test spoils them); else the layout's
        self._zeros = layout.zeros
        self._every_index = layout.every_index
        self._max_prototype_norm = layout.max_prototype_norm
        # The last quantised scan (observation, scores, their min and max, bound), reused while
        # the observation stays close to it (``_nearest_one``); a cache, never state.
        self._last_scan = None
        self.scans_reused = 0
        # selections proven from a shortlist alone (scans and reuses): the guess's hit count
        self.selections_shortlisted = 0

    @property
    def _prototypes32(self) -> np.ndarray:
        """float32 prototypes, for the batched (matrix-product) stage; made on first use."""
        if self._prototypes32_cache is None:
            return self._layout.prototypes32()
        return self._prototypes32_cache

    @_prototypes32.setter
    def _prototypes32(self, value) -> None:
        self._prototypes32_cache = np.asarray(value, dtype=np.float32)

    def _quantisation(self):
        """uint8 prototypes ``q = round(255 p)`` blocked for the scan, the bound E, sum(e_i)
        (:meth:`_PrototypeLayout.quantisation`)."""
        return self._layout.quantisation()[:3]

    @property
    def _max_abs_centring(self) -> float:
        return self._layout.max_abs_centring

    def state_dict(self) -> dict:
        """The settings that rebuild this coder exactly (the prototypes come from the seed)."""
        return {
            "n_dims": self.n_dims,
            "n_prototypes": self.n_prototypes,
            "n_active": self.n_active,
            "seed": self.seed,
            "bias": self.bias,
            "input_margin": self.input_margin,
            "out_of_range": self.out_of_range,
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> "SelectiveKanervaCoder":
        """The coder a :meth:`state_dict` describes; ValueError names missing or unknown entries."""
        required = {"n_dims", "n_prototypes", "n_active", "seed"}
        known = required | {"bias", "input_margin", "out_of_range"}
        missing, unknown = sorted(required - set(state)), sorted(set(state) - known)
        if missing or unknown:
            problems = ([f"missing {', '.join(map(repr, missing))}"] if missing else []) + \
                       ([f"unknown {', '.join(map(repr, unknown))}"] if unknown else [])
            raise ValueError(f"incomplete or wrong coder state: {'; '.join(problems)}")
        return cls(**state)

    def __repr__(self) -> str:
        settings = ", ".join(f"{key}={value!r}" for key, value in self.state_dict().items())
        return f"{type(self).__name__}({settings})"

    def encode(self, observation) -> np.ndarray:
        """Sorted indices of the active features for one observation.

        Exactly the reference: the ``n_active`` smallest float64 keys of ``exact_keys``
        (ties to the lower index), whatever the path that found them.
        """
        last_scan = self._last_scan  # read once: another thread may replace it meanwhile
        if (kernels.AVAILABLE and self.n_prototypes > _EXACT_UP_TO and not self.input_margin
                and type(observation) is np.ndarray and observation.dtype == np.float64
                and observation.shape == (self.n_dims,)):
            # One compiled pass checks the observation and sums what the bounds need (the
            # pipeline's readings: finite and in [0, 1]); anything else is checked below.
            sums = np.empty(4)
            if kernels.observation_sums(observation, observation if last_scan is None else last_scan.observation,
                                        sums):
                return self._finish(self._nearest_one(observation, last_scan, sums)[None, :])[0]
        observation = self._validated(observation, batch=False)
        return self._finish(self._nearest_one(observation, last_scan)[None, :])[0]

    def encode_batch(self, observations) -> np.ndarray:
        """Active feature indices for many observations: ``n_obs x n_active(+bias)``.

        One matrix product per chunk of rows; row k is exactly ``encode(observations[k])``
        whatever the batch's size (the product's rounding is bounded, and every row's
        choice is proven or ranked again, see ``encode``).
        """
        observations = self._validated(observations, batch=True)
        return self._finish(self._nearest_many(observations))

    def encode_pending(self, pending: Sequence) -> list[np.ndarray]:
        """Encode the pending readings of several devices that share this coder, together.

        ``pending`` holds one ``n_k x n_dims`` array (or list of readings) per device; all
        are encoded as one batch (one matrix product per chunk of rows), and the result is
        split back: one ``n_k x n_active(+bias)`` array per device, each row exactly what
        ``encode`` gives for it alone (proven, see ``encode_batch``), so the features do not
        depend on how readings were grouped.

        Examples
        --------
        >>> coder = SelectiveKanervaCoder(n_dims=3, n_prototypes=4000, n_active=40, seed=2)
        >>> readings = np.random.default_rng(0).random((5, 3))
        >>> first, second = coder.encode_pending([readings[:2], readings[2:]])
        >>> first.shape, second.shape
        ((2, 40), (3, 40))
        >>> all(np.array_equal(row, coder.encode(r)) for row, r in zip(second, readings[2:]))
        True
        """
        arrays = [np.asarray(readings, dtype=np.float64).reshape(-1, self.n_dims) for readings in pending]
        sizes = [len(array) for array in arrays]
        if not arrays or sum(sizes) == 0:
            return [np.empty((0, self.n_active + int(self.bias)), dtype=np.int64) for _ in arrays]
        everything = self.encode_batch(np.vstack(arrays))
        return np.split(everything, np.cumsum(sizes)[:-1])

    def _finish(self, nearest: np.ndarray) -> np.ndarray:
        nearest = nearest.astype(np.int64, copy=False)
        if self.bias:
            bias_column = np.full((len(nearest), 1), self.n_prototypes, dtype=np.int64)
            nearest = np.hstack([nearest, bias_column])
        return nearest

    def _validated(self, values, batch: bool) -> np.ndarray:
        values = np.asarray(values, dtype=np.float64)
        expected_ndim = 2 if batch else 1
        if values.ndim != expected_ndim or values.shape[-1] != self.n_dims:
            shape = "(n_observations, n_dims)" if batch else "(n_dims,)"
            raise ValueError(
                f"expected observations of shape {shape} with n_dims={self.n_dims}, "
                f"got shape {values.shape}"
            )
        finite = np.isfinite(values)
        if not finite.all():
            position = np.argwhere(~finite)[0]
            raise ValueError(
                f"observation value at index {tuple(int(p) for p in position)} is not finite: "
                f"{values[tuple(position)]!r}"
            )
        outside = (values < 0.0) | (values > 1.0)
        if outside.any():
            if self.out_of_range == "raise":
                position = tuple(int(p) for p in np.argwhere(outside)[0])
                raise ValueError(
                    f"observation value at index {position} is {float(values[position])!r}, outside [0, 1]: "
                    "normalise readings into [0, 1] first (engine.datasets.MinMaxNormaliser), or build "
                    "the coder with out_of_range='clip' or 'accept'")
            if self.out_of_range == "clip":
                values = np.clip(values, 0.0, 1.0)
        if self.input_margin:
            values = self.input_margin + (1.0 - 2.0 * self.input_margin) * values
        return values

    # ------------------------------------------------------------------ the search
    def _bounds(self, observations: np.ndarray, quantised: bool) -> np.ndarray:
        """``B`` per row with ``|a_i - k_i| <= B`` for every prototype (see ``_nearest_one``).

        k_i is the float64 key (``exact_keys``); its own error against the exact real
        ``0.5 |p_i|^2 - p_i . x`` is at most ``gamma_{d+2} (h_max + |x|_1)`` in float64
        (prototypes lie in [0, 1)). The approximate score a_i is float32 work:

        - uint8 scan: ``a_i = h_i - (q_i . x32) / 255 - mean(x) sum(e_i)`` with
          ``q_i = round(255 p_i)``, ``e_i = p_i - q_i/255``. The rest of ``e_i . x`` is
          ``(e_i - mean(e_i)) . (x - mean(x))``, at most ``E |x - mean(x)|_2``
          (Cauchy-Schwarz, E the largest ``|e_i - mean(e_i)|_2``);
          ``|q_i/255 . (x - x32)| <= u |x|_1``; the float32 sum, in any order and
          fused or not, is within ``gamma_d |x32|_1`` (q_i <= 255).
        - float32 product: ``a_i = h_i - p32_i . x32``: ``u |x|_1`` for p32, ``u |x|_1``
          for x32 and ``gamma_d |x32|_1`` for the sum, whatever the BLAS kernel or batch.

        Both sides' float64 terms are bounded together, generously, and the whole is
        widened by 1e-6 relative.
        """
        abs_sum = np.abs(observations).sum(axis=-1)
        if not quantised:
            return self._bound_of(abs_sum, None)
        centred = observations - observations.mean(axis=-1, keepdims=True)
        return self._bound_of(abs_sum, np.sqrt((centred**2).sum(axis=-1)))

    def _bound_of(self, abs_sum, centred_norm):
        """:meth:`_bounds` from ``|x|_1`` and ``|x - mean(x)|_2`` (None: the float32 product's
        bound), each a float or one per row, summed in any order (the factors below cover it)."""
        d = self.n_dims
        x1 = abs_sum * (1.0 + 4 * _U32)
        float64_terms = 4.0 * _gamma(d + 4, _U64) * (self._max_half_squared_norm + x1 + 1.0)
        float32_sum = _gamma(d, _U32) * (1.0 + _U32) * x1
        if centred_norm is not None:
            error, max_centring = self._quantisation()[1], self._max_abs_centring
            x2 = centred_norm * (1.0 + 4 * d * _U64)
            # the float64 centring term: |mean(x) sum(e_i)| <= |x|_1 max|sum(e_i)| / d
            centring_terms = 4 * _gamma(d + 4, _U64) * x1 * (max_centring + 1.0)
            bound = error * x2 + _U32 * x1 + float32_sum + float64_terms + centring_terms
        else:
            bound = 2.0 * _U32 * x1 + float32_sum + float64_terms
        return bound * (1.0 + 1e-6)

    def _nearest_one(self, observation: np.ndarray, last_scan: "_Scan | None" = None,
                     sums: np.ndarray | None = None) -> np.ndarray:
        """The exact nearest prototypes of one observation, by a proven approximate scan.

        The scan reads the prototypes quantised to uint8 (a quarter of float32's memory
        traffic) and scores them approximately, within a proven bound ``B`` of their
        float64 keys. The prototypes scoring within ``2 B`` of the ``n_active``-th best
        are ranked by their exact keys; the choice is proven exact when the worst chosen
        key is at most ``tau - B`` (``tau`` the candidates' score limit: every other
        prototype's key exceeds it), and otherwise ranked again with a wider limit.

        The scan also keeps a shortlist: every prototype scoring at most a cutoff guessed
        from the last scan (``_Scan.next_cutoff``). The selection works on it alone when
        its threshold stays below the cutoff (every prototype outside scores above it, so
        the proof is the same), and on every score otherwise: the guess costs time when
        wrong, never exactness.

        ``last_scan``: the scan to reuse (the caller read ``_last_scan`` once); ``sums``: what
        ``coding_kernels.observation_sums`` gave for this observation and that scan's.
        """
        if self.n_prototypes <= _EXACT_UP_TO:
            return self._nearest_reference(observation)
        if not kernels.AVAILABLE:
            return self._nearest_many(observation[None, :])[0]
        out = np.empty(self.n_active, dtype=np.int64)
        acc, approx, candidates, keys, counts = self._buffers()
        if sums is None:
            sums = np.empty(4)
            kernels.observation_sums(observation, observation if last_scan is None else last_scan.observation, sums)
        abs_sum, mean, centred_norm, step_norm = (float(value) for value in sums)
        cutoff = -np.inf
        if last_scan is not None:
            drift = self._drift_of(step_norm, abs_sum)
            if drift <= _RESCAN_AT * last_scan.bound:
                shortlisted = kernels.select_exact(
                    last_scan.scores, last_scan.low, last_scan.high, last_scan.shortlist, last_scan.shortlist.size,
                    last_scan.cutoff, self._every_index, self._half_squared_norms, self.prototypes, observation,
                    last_scan.bound + drift, self.n_active, approx, candidates, keys, counts, out)[1]
                self.scans_reused += 1
                self.selections_shortlisted += shortlisted
                return out
        blocks, _, centring = self._quantisation()
        bound = float(self._bound_of(abs_sum, centred_norm))
        if last_scan is not None:
            cutoff = last_scan.next_cutoff(bound)
        shortlist = np.empty(self.n_prototypes, dtype=np.int64)
        low, high, n_short = kernels.scan_scores(blocks, observation.astype(np.float32), 1.0 / _LEVELS,
                                                 self._half_squared_norms, centring, mean,
                                                 approx, cutoff, shortlist)
        largest, shortlisted = kernels.select_exact(
            approx, low, high, shortlist, n_short, cutoff, self._every_index, self._half_squared_norms,
            self.prototypes, observation, bound, self.n_active, np.empty(self.n_prototypes), candidates, keys,
            counts, out)
        # Kept for the readings that reuse this scan: the shortlist their candidates need
        # (``_Scan.cutoff_at`` with no shift), from every score when the guess was too low
        # (a first scan, or a jump), else narrowed from the guess's.
        tight = _Scan.cutoff_at(largest, low, bound, 0.0)
        self.selections_shortlisted += shortlisted
        if not shortlisted or cutoff > tight:
            n_short = kernels.shortlist(approx, tight, shortlist, n_short if shortlisted else -1)
            cutoff = tight
        shift = 0.0
        if last_scan is not None:
            # how far the threshold moved, learnt only from scans the guess served: a jump
            # (a gap in the readings) says nothing of the next step
            moved = abs(largest - last_scan.largest) if shortlisted else 0.0
            shift = max(moved, 0.5 * last_scan.shift)
        # ``approx`` is this call's own array, never written again: safe to share read-only.
        self._last_scan = _Scan(observation.copy(), approx, low, high, bound, shortlist[:n_short], cutoff,
                                largest, shift)
        return out

    def _drift_of(self, step_norm: float, abs_sum: float) -> float:
        """A bound on how far every exact key moved from a scan's observation ``s`` to ``x``,
        from ``|x - s|_2`` and ``|x|_1`` (summed in any order).

        ``k_i(x') - k_i(x) = -p_i . (x' - x)``, at most ``max_i |p_i|_2 |x' - x|_2``
        (Cauchy-Schwarz), plus the rounding of both float64 keys; widened by 1e-6 relative.
        So the scores of the last scan, with their bound plus this drift, bound the keys of
        ``observation`` as the scan's own bound does its own: the proven selection applies
        unchanged, and the features are exactly the reference's.
        """
        step = step_norm * (1.0 + 4 * self.n_dims * _U64)
        rounding = 4.0 * _gamma(self.n_dims + 4, _U64) * (self._max_half_squared_norm + abs_sum + 1.0)
        return (self._max_prototype_norm * step + rounding) * (1.0 + 1e-6)

    def _nearest_many(self, observations: np.ndarray) -> np.ndarray:
        """Exact nearest prototypes of many observations: float32 products, proven choices."""
        if self.n_prototypes <= _EXACT_UP_TO:
            return np.array([self._nearest_reference(row) for row in observations],
                            dtype=np.int64).reshape(len(observations), self.n_active)
        nearest = np.empty((len(observations), self.n_active), dtype=np.int64)
        for start in range(0, len(observations), _ROWS_PER_CHUNK):
            rows = observations[start:start + _ROWS_PER_CHUNK]
            products = rows.astype(np.float32) @ self._prototypes32.T
            bounds = self._bounds(rows, quantised=False)
            if kernels.AVAILABLE:
                kernels.select_rows(
                    products, 1.0, self._half_squared_norms, self._zeros, self.prototypes, rows, bounds,
                    self.n_active, self._buffers()[1], self._every_index, *self._buffers()[2:],
                    nearest[start:start + len(rows)],
                    np.empty(len(rows), dtype=np.int64),
                )
            else:
                for k, row in enumerate(rows):
                    nearest[start + k] = self._select_numpy(products[k], row, bounds[k])
        return nearest

    def _buffers(self):
        """Scratch of the compiled scan and selection (fresh per call: thread-safe)."""
        n = self.n_prototypes
        n_scanned = -(-n // kernels.SCAN_LANES) * kernels.SCAN_LANES
        return (np.empty(n_scanned, np.float32), np.empty(n), np.empty(n, np.int64), np.empty(n),
                np.empty(4096, np.int64))

    def _select_numpy(self, products, observation, bound):
        """The numpy transcription of ``kernels._select`` (same proof, same result)."""
        approx = self._half_squared_norms - products.astype(np.float64)
        tau = np.partition(approx, self.n_active - 1)[self.n_active - 1] + 2.0 * bound
        for _ in range(3):
            candidates = np.flatnonzero(approx <= tau)
            keys = exact_keys(self.prototypes, self._half_squared_norms, observation, candidates)
            chosen, worst = _choose(keys, candidates, self.n_active)
            if worst <= tau - bound:
                return chosen
            tau = worst + 2.0 * bound
        return self._nearest_reference(observation)

    def _nearest_reference(self, observation: np.ndarray) -> np.ndarray:
        """The reference itself: every key in float64, the ``n_active`` smallest."""
        keys = exact_keys(self.prototypes, self._half_squared_norms, observation)
        if self.n_active == self.n_prototypes:
            return np.arange(self.n_prototypes)
        return _choose(keys, np.arange(self.n_prototypes), self.n_active)[0]


def encode_pending(coders: Sequence[SelectiveKanervaCoder], pending: Sequence) -> list[np.ndarray]:
    """Encode the pending readings of several devices whose coders are the same, together.

    ``coders[k]`` is device k's coder and ``pending[k]`` its readings; the coders must
    have the same settings (seed, sizes, dims, bias, margin), so the same prototypes.
    All readings are encoded by the first coder as one batch
    (``SelectiveKanervaCoder.encode_pending``), each row exactly as ``encode`` alone.

    Examples
    --------
    >>> a = SelectiveKanervaCoder(n_dims=2, n_prototypes=3000, n_active=20, seed=7)
    >>> b = SelectiveKanervaCoder(n_dims=2, n_prototypes=3000, n_active=20, seed=7)
    >>> out = encode_pending([a, b], [[[0.1, 0.2]], [[0.3, 0.4], [0.5, 0.6]]])
    >>> [o.shape for o in out]
    [(1, 20), (2, 20)]
    >>> bool(np.array_equal(out[1][0], b.encode([0.3, 0.4])))
    True
    """
    if len(coders) != len(pending):
        raise ValueError(f"expected one coder per device, got {len(coders)} coders and {len(pending)} devices")
    if not coders:
        return []
    settings = coders[0].state_dict()
    for k, coder in enumerate(coders[1:], start=1):
        if coder.state_dict() != settings:
            raise ValueError(f"coder {k} has settings {coder.state_dict()}, not those of coder 0: {settings}")
    return coders[0].encode_pending(pending)
