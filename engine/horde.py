"""A Horde of linear GVFs over one shared binary feature vector, learned together.

One GVF per cumulant, all updated at once by TD(lambda) with a fixed step size per GVF
or by TD(lambda) with AutoStep TIDBD(lambda), which learns one step size per feature
per GVF (Algorithm 1 of Günther et al., 2020, with its two errata: see
``docs/algorithm.md``, "Algorithm 1 as implemented, with the errata").

One file of about 500 lines: the learner's state, its numpy transcription of the step and
the validation of what enters it are one algorithm's invariants, read together (the
compiled step is ``engine.kernels``).

Layout and sparsity
-------------------
Per-feature state is stored feature-major, ``n_features x n_gvfs``, so that the rows
of the features a transition touches are contiguous and every GVF is updated in the
same vectorised operation. A feature whose trace is zero and which is active in
neither S_t nor S_{t+1} is left exactly as it was by every line of the algorithm, so
only the rows of the *support* (features with a non-zero trace, plus the features of
S_{t+1}) are read and written. With lambda = 0 the support is ``active U next_active``.

Step sizes are kept as ``alpha = relative_step_sizes * exp(log_step_size_scale)``: the
meta step ``beta <- beta - theta * ...`` multiplies a feature's relative step size by
``exp(-theta * ...)`` (one exponential per touched element, where ``beta`` would take
two), and the AutoStep step ``beta <- beta - log(M)``, which reaches every feature of a
GVF, subtracts ``log M`` from that GVF's scale, so it costs nothing per feature. A
scale that has drifted far from 0 is folded back into the relative step sizes
(rarely, and deterministically).

Eligibility traces (lambda > 0) are accumulating traces of binary features, so they
depend on the GVF only through its gamma: one trace vector is kept per distinct gamma.
A trace leaves the support when it decays to zero (floating-point underflow, exact) or,
with ``trace_tolerance > 0``, when it falls below the tolerance (truncated traces:
faster, no longer exactly the algorithm).

Cost of lambda > 0. The compiled backend keeps the sorted list of rows with a non-zero
trace and touches only those and S_{t+1}: a step is ``O((n_traced + n_active) *
n_gvfs)``, with no pass over all features; a row in neither S_t nor S_{t+1} (change 0)
skips the normaliser and meta step and only has its weights and update traces moved.
A trace is at most ``1 / (1 - gamma lambda)``, so it falls below a tolerance ``e``
within ``K = ceil(log(e (1 - gamma lambda)) / log(gamma lambda))`` steps of the
feature's last activity, and ``n_traced <= n_active * K`` (at gamma lambda = 0.81 and
``e = 1e-8``: K = 96). With exact traces (tolerance 0) a trace lasts until it
underflows, about 3,500 steps at gamma lambda = 0.81, so every feature active in that
window stays in the support: bounded by ``min(n_features, n_active * 3,500)`` only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from engine import kernels

__all__ = ["Horde"]

LEARNERS = ("tidbd", "td")
# |log scale| beyond which it is folded into the relative step sizes, long before
# float32 relative step sizes (range about 1e+-38) could overflow or underflow.
_SCALE_FOLD_LIMIT = 20.0
BACKENDS = ("auto", "numba", "numpy")


class Horde:
    """Many GVFs with one shared binary feature vector, updated together.

    Parameters
    ----------
    n_gvfs
        Number of GVFs (one per cumulant; on the MPL one per sensor).
    n_features
        Length of the shared binary feature vector.
    learner
        ``"tidbd"``: TD(lambda) with AutoStep TIDBD(lambda), one step size per
        feature per GVF. ``"td"``: classic TD(lambda) with accumulating traces and a
        fixed step size per GVF.
    gamma
        Discount rate, one float for all GVFs or one per GVF.
    lam
        Trace-decay rate lambda, shared by all GVFs.
    alpha
        TIDBD's initial step size or TD's fixed step size; one float or one per GVF.
        Defaults to the paper's ``1 / n_active``, which needs ``n_active``.
    n_active
        Number of active features in every state (the coder's ``n_active``): gives the
        default ``alpha``. One of ``alpha`` and ``n_active`` is required; with both,
        ``alpha`` is used as given.
    theta
        TIDBD's meta step size.
    tau
        TIDBD's decay parameter of the AutoStep normaliser.
    dtype
        ``numpy.float64`` (the reference) or ``numpy.float32``: half the memory and half
        the memory traffic per step. The arithmetic is float64 either way; float32 state
        is rounded once per store. Tolerance of the float32 profile: predictions within
        1e-4 of float64's, relative to ``max(1, |prediction|)``, and step sizes within
        1e-3 relative, over 10,000 steps (tested; measured 2e-5 and 2.7e-6). The
        predictions' deviation is a random walk of roundings and grows with the stream:
        over 100,000 steps ``bench/float32_drift.py`` measures at most 1.04e-4 and
        1.2e-5 (random states) and 4.0e-5 and 1.1e-4 (a Kanerva-coded moving/resting
        arm), the same on both backends; allow 2e-4 and 1e-3 there.
    trace_tolerance
        With lambda > 0, traces below this value are cut to zero; 0 keeps the exact
        algorithm.
    backend
        ``"numba"``: TIDBD's step as a compiled kernel (``engine.kernels``);
        ``"numpy"``: plain numpy; ``"auto"`` (default): numba where it is installed.
        The two agree to rounding (about 1e-15 relative), not bit for bit, so a saved
        state continues bit-identically under the backend that produced it.

    Examples
    --------
    Two GVFs over eight features; the cumulants are 1 and 0 at every step.

    >>> horde = Horde(n_gvfs=2, n_features=8, learner="tidbd", gamma=0.5, alpha=0.25)
    >>> state = np.array([0, 3])
    >>> for _ in range(300):
    ...     td_errors = horde.update(state, state, cumulants=[1.0, 0.0])
    >>> np.round(horde.predict(state), 3)   # the returns: 1 / (1 - 0.5) and 0
    array([2., 0.])
    >>> horde.step_sizes().shape
    (2, 8)
    >>> restored = Horde.from_state_dict(horde.state_dict())
    >>> bool(np.array_equal(restored.step_sizes(), horde.step_sizes()))
    True
    >>> restored
    Horde(n_gvfs=2, n_features=8, learner='tidbd', gamma=0.5, lam=0.0, theta=0.01, tau=10000.0, dtype='float64', steps=300)

    Without ``alpha``, the initial step size is the paper's ``1 / n_active``:

    >>> round(float(Horde(n_gvfs=1, n_features=100, n_active=4).step_sizes()[0, 0]), 12)
    0.25

    References
    ----------
    Sutton, R. S., et al. (2011). Horde: a scalable real-time architecture for learning
    knowledge from unsupervised sensorimotor interaction. AAMAS 2011.

    Kearney, A., Veeriah, V., Travnik, J., Pilarski, P. M., and Sutton, R. S. (2019).
    Learning feature relevance through step size adaptation in temporal-difference
    learning. arXiv:1903.03252.

    Mahmood, A. R., Sutton, R. S., Degris, T., and Pilarski, P. M. (2012). Tuning-free
    step-size adaptation. ICASSP 2012.

    Günther, J., Ady, N. M., Kearney, A., Dawson, M. R., and Pilarski, P. M. (2020).
    Examining the use of temporal-difference incremental delta-bar-delta for
    real-world predictive knowledge architectures. Frontiers in Robotics and AI 7:34.
    """

    def __init__(
        self,
        n_gvfs: int,
        n_features: int,
        learner: str = "tidbd",
        gamma=0.9,
        lam: float = 0.0,
        alpha=None,
        n_active: int | None = None,
        theta: float = 0.01,
        tau: float = 1e4,
        dtype=np.float64,
        trace_tolerance: float = 0.0,
        backend: str = "auto",
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "numba" and not kernels.AVAILABLE:
            raise ValueError("backend 'numba' asked for, but numba is not installed")
        self.backend = "numba" if backend == "auto" and kernels.AVAILABLE else backend
        self.backend = "numpy" if self.backend == "auto" else self.backend
        if learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {learner!r}")
        if n_gvfs < 1 or n_features < 1:
            raise ValueError(f"n_gvfs and n_features must be positive, got {n_gvfs}, {n_features}")
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.float64, np.float32):
            raise ValueError(f"dtype must be float64 or float32, got {self.dtype}")
        self.learner = learner
        self.n_gvfs = int(n_gvfs)
        self.n_features = int(n_features)
        self.lam = _in_range("lam", lam, 0.0, 1.0)
        self.theta = float(theta)
        self.tau = float(tau)
        if self.tau <= 0:
            raise ValueError(f"tau must be positive, got {tau}")
        self.trace_tolerance = _in_range("trace_tolerance", trace_tolerance, 0.0, 1.0)
        self.gamma = self._per_gvf("gamma", gamma)
        if np.any((self.gamma < 0) | (self.gamma > 1)):
            raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
        if alpha is None:
            if n_active is None:
                raise ValueError("pass alpha, or n_active for the paper's default alpha = 1 / n_active")
            if not 1 <= int(n_active) <= self.n_features:
                raise ValueError(f"n_active must lie in [1, n_features={self.n_features}], got {n_active}")
            alpha = 1.0 / int(n_active)
        initial_alpha = self._per_gvf("alpha", alpha)
        if np.any(initial_alpha <= 0):
            raise ValueError(f"alpha must be positive, got {alpha}")

        shape = (self.n_features, self.n_gvfs)
        self.weights = np.zeros(shape, dtype=self.dtype)
        # Features active in S_t at least once: the only ones whose step sizes moved.
        self.visited = np.zeros(self.n_features, dtype=bool)
        if learner == "tidbd":
            self.relative_step_sizes = np.ones(shape, dtype=self.dtype)
            self.log_step_size_scale = np.log(initial_alpha)
            self.update_traces = np.zeros(shape, dtype=self.dtype)
            self.normalisers = np.zeros(shape, dtype=self.dtype)
        else:
            self.step_size = initial_alpha.astype(self.dtype)
        # One accumulating trace per distinct gamma (traces of binary features depend
        # on the GVF only through its gamma).
        self.trace_gammas, self.trace_index = np.unique(self.gamma, return_inverse=True)
        self.traces = (
            np.zeros((self.n_features, len(self.trace_gammas)), dtype=self.dtype)
            if self.lam > 0
            else None
        )
        self.steps = 0
        # Folds of a step-size scale into every row (``_rescale``), counted over this
        # object's life (not state): a caller that tracks changed rows learns from it that
        # a step changed every row.
        self.scale_folds = 0
        # Scratch of the compiled step, and the number of rows with a non-zero trace
        # (derived from ``traces``; None: to be counted).
        self._scratch = None
        self._n_traced = None

    # ------------------------------------------------------------------ public API
    def update(self, active, next_active, cumulants) -> np.ndarray:
        """Learn from the transition S_t -> S_{t+1} with cumulants C_{t+1}.

        Parameters
        ----------
        active, next_active
            Indices of the active binary features of S_t and S_{t+1}.
        cumulants
            One cumulant per GVF.

        Returns
        -------
        numpy.ndarray
            The TD error of each GVF.
        """
        active = self._validated_indices("active", active)
        next_active = self._validated_indices("next_active", next_active)
        cumulants = self._validated_cumulants(cumulants)

        if self.learner == "tidbd" and self.backend == "numba":
            td_errors = self._numba_step(active, next_active, cumulants)
            self.steps += 1
            return td_errors
        support, is_active, is_next = self._advance_traces(active, next_active)
        # Arithmetic in float64 whatever the state's dtype (float32 state is rounded once
        # per store), as in the compiled kernels.
        gamma = self.gamma
        values = self.weights[active].sum(axis=0, dtype=np.float64)
        next_values = self.weights[next_active].sum(axis=0, dtype=np.float64)
        td_errors = cumulants.astype(np.float64, copy=False) + gamma * next_values - values
        if self.learner == "td":
            weights = self.weights[support]
            weights += (self.step_size * td_errors) * self._support_traces(support, is_active)
            self.weights[support] = weights
        else:
            self._rescale(self._tidbd_step(support, is_active, is_next, td_errors, gamma))
        td_errors = td_errors.astype(self.dtype, copy=False)
        self.visited[active] = True
        self.steps += 1
        return td_errors

    def clear_traces(self) -> None:
        """Zero every eligibility trace, as at the start of an episode (lambda > 0; else a no-op)."""
        if self.traces is not None:
            self.traces[...] = 0
            self._n_traced = None  # the compiled step's list of traced rows: counted again (none)

    def predict(self, active) -> np.ndarray:
        """The prediction of every GVF for the state whose active features are given."""
        active = self._validated_indices("active", active)
        if kernels.AVAILABLE:  # the same bits as the numpy sum below (tested), without the gathered copy
            return kernels.sum_rows(self.weights, active, np.empty(self.n_gvfs, dtype=self.weights.dtype))
        return self.weights[active].sum(axis=0)

    def step_sizes(self, features=None) -> np.ndarray:
        """The ``n_gvfs x n_features`` array of step sizes (TD: each GVF's constant), C-ordered.

        ``features``: indices of the features to give (columns in that order), default all: a
        snapshot that needs a few hundred features does not build all of them (3.2 M values
        at the paper's size). Each value is the same bits either way.
        """
        if self.learner == "td":
            count = self.n_features if features is None else len(features)
            return np.repeat(self.step_size[:, None], count, axis=1)
        rows = self.relative_step_sizes if features is None else self.relative_step_sizes[np.asarray(features)]
        return np.ascontiguousarray((rows.T * np.exp(self.log_step_size_scale)[:, None]).astype(self.dtype))

    def updated_features(self) -> np.ndarray:
        """Boolean mask of the features that have been active, so learned, at least once."""
        return self.visited.copy()

    def state_dict(self, copy: bool = True) -> dict[str, Any]:
        """The whole state: numpy arrays, plain numbers and the learner's name.

        ``copy=False`` gives the live arrays themselves, for a caller that only reads them
        before the next update (a checkpoint's encoding, a digest, under the caller's lock):
        no copy of the whole state (104 MB at the paper's size) per checkpoint.
        """
        own = (lambda array: array.copy()) if copy else (lambda array: array)
        state: dict[str, Any] = {
            "learner": self.learner,
            "n_gvfs": self.n_gvfs,
            "n_features": self.n_features,
            "lam": self.lam,
            "theta": self.theta,
            "tau": self.tau,
            "trace_tolerance": self.trace_tolerance,
            "dtype": self.dtype.name,
            "backend": self.backend,
            "steps": self.steps,
            "gamma": own(self.gamma),
            "weights": own(self.weights),
            "visited": own(self.visited),
        }
        if self.traces is not None:
            state["traces"] = own(self.traces)
        if self.learner == "tidbd":
            state["relative_step_sizes"] = own(self.relative_step_sizes)
            state["log_step_size_scale"] = own(self.log_step_size_scale)
            state["update_traces"] = own(self.update_traces)
            state["normalisers"] = own(self.normalisers)
        else:
            state["step_size"] = own(self.step_size)
        return state

    def __repr__(self) -> str:
        gamma = self.gamma
        gamma_text = repr(float(gamma[0])) if np.all(gamma == gamma[0]) else f"<{self.n_gvfs} values>"
        return (f"{type(self).__name__}(n_gvfs={self.n_gvfs}, n_features={self.n_features}, "
                f"learner={self.learner!r}, gamma={gamma_text}, lam={self.lam!r}, theta={self.theta!r}, "
                f"tau={self.tau!r}, dtype={self.dtype.name!r}, steps={self.steps})")

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], backend: str | None = None) -> "Horde":
        """A Horde that continues exactly where the saved one stopped.

        ``backend`` defaults to the one the state was saved under (or "auto" where
        that one is not installed here). A state missing an entry raises ValueError
        naming every missing one.
        """
        missing = sorted(set(_required_entries(state.get("learner"), state.get("lam"))) - set(state))
        if missing:
            raise ValueError(f"incomplete Horde state: missing {', '.join(map(repr, missing))}")
        if backend is None:
            backend = str(state.get("backend", "auto"))
            backend = backend if backend != "numba" or kernels.AVAILABLE else "auto"
        horde = cls(
            alpha=1.0,  # replaced by the saved step sizes below
            n_gvfs=int(state["n_gvfs"]),
            n_features=int(state["n_features"]),
            learner=str(state["learner"]),
            gamma=np.asarray(state["gamma"], dtype=np.float64),
            lam=float(state["lam"]),
            theta=float(state["theta"]),
            tau=float(state["tau"]),
            dtype=np.dtype(str(state["dtype"])),
            trace_tolerance=float(state["trace_tolerance"]),
            backend=backend,
        )
        horde.steps = int(state["steps"])
        array_names = ["weights", "visited"]
        if horde.traces is not None:
            array_names.append("traces")
        if horde.learner == "tidbd":
            array_names += ["relative_step_sizes", "log_step_size_scale", "update_traces", "normalisers"]
        else:
            array_names.append("step_size")
        for name in array_names:
            current = getattr(horde, name)
            saved = np.asarray(state[name])
            if saved.shape != current.shape:
                raise ValueError(f"state {name!r} has shape {saved.shape}, expected {current.shape}")
            setattr(horde, name, saved.astype(current.dtype, copy=True))
        return horde

    @property
    def nbytes(self) -> int:
        """Bytes of learner state held in numpy arrays."""
        return sum(value.nbytes for value in self.state_dict().values() if isinstance(value, np.ndarray))

    # ----------------------------------------------------------------- the learning
    def _numba_step(self, active, next_active, cumulants):
        """The TIDBD step as the compiled kernels of ``engine.kernels`` (same mathematics)."""
        scratch = self._scratch
        if scratch is None or scratch[0].size < self.n_features + active.size + next_active.size:
            size = 2 * self.n_features + 2
            # support, kind, td errors, one trace row, and the traced rows (two buffers)
            scratch = (np.empty(size, np.int64), np.empty(size, np.int8), np.empty(self.n_gvfs),
                       np.empty(self.n_gvfs), np.empty(self.n_features, np.int64),
                       np.empty(self.n_features, np.int64))
            self._scratch = scratch
            self._n_traced = None
        support, kind, td_errors, trace_row = scratch[:4]
        scale = np.exp(self.log_step_size_scale)
        if self.traces is None:
            overshoot = kernels.tidbd_lambda0(
                active, next_active, cumulants, self.weights, self.relative_step_sizes,
                self.update_traces, self.normalisers, self.visited, scale, self.gamma,
                self.theta, self.tau, support, kind, td_errors, kernels.taylor_degree(self.theta),
            )
        else:
            traced, spare = scratch[4], scratch[5]
            if self._n_traced is None:  # a new or restored Horde: the rows with a trace
                rows = np.flatnonzero(self.traces.any(axis=1))
                traced[: rows.size] = rows
                self._n_traced = rows.size
            decay = (self.trace_gammas * self.lam).astype(self.dtype)
            n_traced = kernels.advance_traces(
                traced, self._n_traced, active, self.traces, decay, self.trace_tolerance, spare
            )
            self._scratch = scratch[:4] + (spare, traced)
            self._n_traced = n_traced
            overshoot = kernels.tidbd_traced(
                spare, n_traced, active, next_active, cumulants, self.traces, self.trace_index,
                self.weights, self.relative_step_sizes, self.update_traces, self.normalisers,
                self.visited, scale, self.gamma, self.theta, self.tau, support, kind, td_errors,
                trace_row, kernels.taylor_degree(self.theta),
            )
        if kernels.rescale_due(overshoot, self.log_step_size_scale, _SCALE_FOLD_LIMIT):
            self._rescale(overshoot)
        return td_errors.astype(self.dtype)

    def _advance_traces(self, active, next_active):
        """Decay and bump the traces; return the support and its rows' x(S_t), x(S_t+1)."""
        if self.traces is None:
            support = np.union1d(active, next_active)
            is_active = _membership(support, active)
        else:
            self.traces *= (self.trace_gammas * self.lam).astype(self.dtype)
            if self.trace_tolerance > 0:
                self.traces[self.traces < self.trace_tolerance] = 0
            self.traces[active] += 1
            traced = np.flatnonzero(self.traces.any(axis=1))
            support = np.union1d(traced, next_active)
            is_active = _membership(support, active)
        is_next = _membership(support, next_active)
        return support, is_active, is_next

    def _support_traces(self, support, is_active):
        """z at the support rows: one column, or one per GVF where lambda > 0."""
        if self.traces is None:
            return is_active.astype(self.dtype)[:, None]
        return self.traces[support][:, self.trace_index]

    def _tidbd_step(self, support, is_active, is_next, td_errors, gamma):
        """Algorithm 1 on the support rows, trace already updated (erratum 1).

        Returns the overshoot ``M`` of every GVF, for ``_rescale``.
        """
        dtype = np.dtype(np.float64)  # the arithmetic's; the state's is self.dtype
        traces = np.asarray(self._support_traces(support, is_active), dtype=dtype)
        weights = np.asarray(self.weights[support], dtype=dtype)
        # gamma x_i(S_{t+1}) - x_i(S_t) for every support row and GVF.
        feature_change = is_next.astype(dtype)[:, None] * gamma - is_active.astype(dtype)[:, None]
        relative_step_sizes = np.asarray(self.relative_step_sizes[support], dtype=dtype)
        update_traces = np.asarray(self.update_traces[support], dtype=dtype)
        normalisers = np.asarray(self.normalisers[support], dtype=dtype)
        scale = np.exp(self.log_step_size_scale)

        step_sizes = relative_step_sizes * scale
        meta_gradient = td_errors * feature_change * update_traces
        update_magnitude = np.abs(meta_gradient)
        # Erratum 2: the decay term uses the same update magnitude as the first term.
        decayed = normalisers - (step_sizes * feature_change * traces) * (
            update_magnitude - normalisers
        ) / dtype.type(self.tau)
        normalisers = np.maximum(update_magnitude, decayed)
        # Where the normaliser is still 0 the meta-gradient is 0 too: skip, never divide.
        meta_step = np.divide(
            meta_gradient, normalisers, out=np.zeros_like(meta_gradient), where=normalisers > 0
        )
        relative_step_sizes *= np.exp(-dtype.type(self.theta) * meta_step)

        step_sizes = relative_step_sizes * scale
        effective = -(step_sizes * feature_change * traces).sum(axis=0)
        overshoot = np.maximum(effective, 1.0)
        step_sizes /= overshoot

        weight_step = step_sizes * td_errors * traces
        weights += weight_step
        update_traces *= np.maximum(1 + step_sizes * traces * feature_change, 0)
        update_traces += weight_step

        self.weights[support] = weights
        self.relative_step_sizes[support] = relative_step_sizes
        self.update_traces[support] = update_traces
        self.normalisers[support] = normalisers
        return overshoot

    def _rescale(self, overshoot: np.ndarray) -> None:
        """beta <- beta - log(M) for every feature, as the GVF's scale; fold a far scale."""
        if np.any(overshoot > 1.0):  # else M = 1 everywhere (the common case): log M = 0 would change no bit
            self.log_step_size_scale -= np.log(overshoot.astype(np.float64))
        far = np.flatnonzero(np.abs(self.log_step_size_scale) > _SCALE_FOLD_LIMIT)
        if far.size:
            self.relative_step_sizes[:, far] *= np.exp(self.log_step_size_scale[far]).astype(self.dtype)
            self.log_step_size_scale[far] = 0.0
            self.scale_folds += 1

    # ------------------------------------------------------------------ validation
    def _per_gvf(self, name: str, value) -> np.ndarray:
        values = np.asarray(value, dtype=np.float64)
        if values.ndim == 0:
            values = np.full(self.n_gvfs, float(values))
        if values.shape != (self.n_gvfs,):
            raise ValueError(
                f"{name} must be one float or one per GVF ({self.n_gvfs}), got shape {values.shape}"
            )
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name} must be finite, got {value}")
        return values

    def _validated_indices(self, name: str, indices) -> np.ndarray:
        if (kernels.AVAILABLE and type(indices) is np.ndarray and indices.dtype == np.int64
                and indices.ndim == 1 and indices.size and kernels.strictly_increasing_below(indices, self.n_features)):
            return indices  # the coder's output: already sorted, unique and in range
        indices = np.asarray(indices)
        # Every state activates at least one feature (the coder's n_active >= 1): an empty
        # list is a caller's bug, which would otherwise learn nothing in silence.
        if indices.ndim == 1 and indices.size == 0:
            raise ValueError(f"{name} holds no feature index: a state activates at least one feature")
        if indices.ndim != 1 or not np.issubdtype(indices.dtype, np.integer):
            raise ValueError(
                f"{name} must be a 1-D array of feature indices, got dtype {indices.dtype} "
                f"and shape {indices.shape}"
            )
        if indices.min() < 0 or indices.max() >= self.n_features:
            raise ValueError(f"{name} holds an index outside [0, {self.n_features})")
        gaps = np.diff(indices)
        if np.any(gaps == 0):
            position = int(np.flatnonzero(gaps == 0)[0])
            raise ValueError(f"{name} holds the feature index {int(indices[position])} twice")
        if np.any(gaps < 0):
            position = int(np.flatnonzero(gaps < 0)[0])
            raise ValueError(f"{name} must be sorted ascending (as the coder gives them): "
                             f"{int(indices[position])} comes before {int(indices[position + 1])}")
        return indices.astype(np.int64, copy=False)

    def _validated_cumulants(self, cumulants) -> np.ndarray:
        cumulants = np.asarray(cumulants, dtype=self.dtype)
        if cumulants.shape != (self.n_gvfs,):
            raise ValueError(
                f"expected {self.n_gvfs} cumulants (one per GVF), got shape {cumulants.shape}"
            )
        if not kernels.all_finite(cumulants):
            raise ValueError(f"cumulant {int(np.argmin(np.isfinite(cumulants)))} is not finite")
        return cumulants


def _required_entries(learner, lam) -> list[str]:
    """The entries a saved state of this learner must hold (see :meth:`Horde.state_dict`)."""
    entries = ["learner", "n_gvfs", "n_features", "lam", "theta", "tau", "trace_tolerance", "dtype",
               "steps", "gamma", "weights", "visited"]
    if learner == "tidbd":
        entries += ["relative_step_sizes", "log_step_size_scale", "update_traces", "normalisers"]
    elif learner == "td":
        entries.append("step_size")
    if lam is not None and float(lam) > 0:
        entries.append("traces")
    return entries


def _membership(sorted_support: np.ndarray, members: np.ndarray) -> np.ndarray:
    """Boolean mask over a sorted support array of the entries found in ``members``."""
    positions = np.searchsorted(sorted_support, members)
    mask = np.zeros(sorted_support.size, dtype=bool)
    mask[positions] = True
    return mask


def _in_range(name: str, value, low: float, high: float) -> float:
    value = float(value)
    if not low <= value <= high:
        raise ValueError(f"{name} must lie in [{low}, {high}], got {value}")
    return value
