"""Selective Kanerva coding: a state is the set of its nearest prototypes.

The representation of the paper (Günther et al., 2020, after Travnik and Pilarski,
2017): ``n_prototypes`` points drawn uniformly in the unit cube; an observation is
coded by the ``n_active`` prototypes closest to it in Euclidean distance, so exactly
``n_active`` binary features are on at every step.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SelectiveKanervaCoder"]

# Candidates beyond n_active that the float32 stage keeps for the exact float64 ranking.
_CANDIDATE_MARGIN = 64
# Observations ranked together in the float64 stage (bounds its temporary array).
_ROWS_PER_CHUNK = 16


class SelectiveKanervaCoder:
    """Binary features from the ``n_active`` prototypes nearest to an observation.

    Parameters
    ----------
    n_dims
        Length of an observation; observations are expected in ``[0, 1]^n_dims``
        (values outside are accepted, but no prototype lies there).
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
    ) -> None:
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
        self.prototypes = np.random.default_rng(self.seed).random((self.n_prototypes, self.n_dims))
        # |p - x|^2 = |p|^2 - 2 p.x + |x|^2; the last term is the same for every
        # prototype, so the ranking needs only the first two: one matrix-vector product.
        self._half_squared_norms = 0.5 * np.einsum("ij,ij->i", self.prototypes, self.prototypes)
        self._max_half_squared_norm = float(self._half_squared_norms.max())
        self._prototypes32 = self.prototypes.astype(np.float32)
        self._half_squared_norms32 = self._half_squared_norms.astype(np.float32)
        self.n_features = self.n_prototypes + int(self.bias)

    def state_dict(self) -> dict:
        """The settings that rebuild this coder exactly (the prototypes come from the seed)."""
        return {
            "n_dims": self.n_dims,
            "n_prototypes": self.n_prototypes,
            "n_active": self.n_active,
            "seed": self.seed,
            "bias": self.bias,
            "input_margin": self.input_margin,
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> "SelectiveKanervaCoder":
        return cls(**state)

    def __repr__(self) -> str:
        settings = ", ".join(f"{key}={value!r}" for key, value in self.state_dict().items())
        return f"{type(self).__name__}({settings})"

    def encode(self, observation) -> np.ndarray:
        """Sorted indices of the active features for one observation."""
        observation = self._validated(observation, batch=False)
        return self._nearest(observation[None, :])[0]

    def encode_batch(self, observations) -> np.ndarray:
        """Active feature indices for many observations: ``n_obs x n_active(+bias)``."""
        observations = self._validated(observations, batch=True)
        return self._nearest(observations)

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
        if self.input_margin:
            values = self.input_margin + (1.0 - 2.0 * self.input_margin) * values
        return values

    def _nearest(self, observations: np.ndarray) -> np.ndarray:
        if self.n_active + _CANDIDATE_MARGIN >= self.n_prototypes:
            nearest = self._nearest_exact(observations)
        else:
            nearest = np.vstack([
                self._nearest_two_stage(observations[start:start + _ROWS_PER_CHUNK])
                for start in range(0, len(observations), _ROWS_PER_CHUNK)
            ])
        nearest = np.sort(nearest, axis=1).astype(np.int64, copy=False)
        if self.bias:
            bias_column = np.full((len(nearest), 1), self.n_prototypes, dtype=np.int64)
            nearest = np.hstack([nearest, bias_column])
        return nearest

    def _nearest_exact(self, observations: np.ndarray) -> np.ndarray:
        # Ranking key: 0.5 |p|^2 - p.x, the squared distance halved, less 0.5 |x|^2.
        scores = self._half_squared_norms[None, :] - observations @ self.prototypes.T
        if self.n_active == self.n_prototypes:
            return np.broadcast_to(np.arange(self.n_prototypes), scores.shape)
        return np.argpartition(scores, self.n_active - 1, axis=1)[:, : self.n_active]

    def _nearest_two_stage(self, observations: np.ndarray) -> np.ndarray:
        """float32 scores pick candidates, float64 ranks them; proven exact or redone.

        Reading the prototypes in float32 halves the memory traffic of the one large
        product. The ``n_active + margin`` best float32 candidates are ranked again in
        float64. Every other prototype's float32 score is at least the partition's
        pivot, so its exact score is at least ``pivot - bound``, where ``bound`` bounds
        the float32 rounding; when the chosen ones' exact scores are all below that,
        no prototype left out can be nearer, and the answer is the exact one. Rows
        where that cannot be shown (near-ties at the boundary) are ranked in float64.
        """
        n_candidates = self.n_active + _CANDIDATE_MARGIN
        observations32 = observations.astype(np.float32)
        scores32 = self._half_squared_norms32[None, :] - observations32 @ self._prototypes32.T
        candidates = np.argpartition(scores32, n_candidates - 1, axis=1)[:, :n_candidates]
        pivot = np.take_along_axis(scores32, candidates, axis=1).max(axis=1).astype(np.float64)
        exact = self._half_squared_norms[candidates] - np.matmul(
            self.prototypes[candidates], observations[:, :, None]
        )[:, :, 0]
        best = np.argpartition(exact, self.n_active - 1, axis=1)[:, : self.n_active]
        worst_chosen = np.take_along_axis(exact, best, axis=1).max(axis=1)
        # Rounding of the float32 score, bounded generously: (n + 2) roundings of terms
        # no larger than |x|_1 * max|p| (prototypes lie in [0, 1)) plus the half norm.
        bound = 4.0 * (self.n_dims + 2) * 2.0**-24 * (
            np.abs(observations).sum(axis=1) + self._max_half_squared_norm
        )
        nearest = np.take_along_axis(candidates, best, axis=1)
        unproven = np.flatnonzero(worst_chosen > pivot - bound)
        if unproven.size:
            nearest[unproven] = self._nearest_exact(observations[unproven])
        return nearest
