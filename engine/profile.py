"""The engine profile: how a device's Horde is built, and the one place its bounds live.

Every consumer derives from :data:`PROFILE_FIELDS`: the service's settings
(``HORDEWATCH_ENGINE_*``), the REST device profile and its overrides (pydantic models built
from these fields, so a request outside a bound is a 422 naming the field), the detection
benchmark and ``hordewatch calibrate``. A bound is where a learner stops being one that
runs: the property test ``tests/test_engine_profile.py`` draws profiles at and beyond every
bound and checks that each is refused naming the setting or learns 1,000 readings, and that
the learners just beyond the bounds found below die.

Why each bound (found by running the pipeline on MPL and on random readings):

* ``prototypes`` in [1, 200,000], ``active_ratio`` in (0, 1]: ``n_active = max(1,
  round(prototypes * active_ratio))`` lies in [1, prototypes], and 1 prototype learns. At
  200,000 the MPL's 108 sensors already need 0.7 GB of TIDBD state (four ``prototypes x
  sensors`` float64 arrays), checkpointed whole; within the bound, :func:`state_bytes` for the
  device's own sensors is checked at device creation against the service's ``max_model_bytes``.
* ``gamma`` in [0, 1): a continuing GVF with gamma = 1 predicts a sum that grows with time
  and never converges (it does not crash within 1,000 readings: predictions grow linearly).
  Gamma just below 1 learns (predictions approach 1 / (1 - gamma); float32 rounds gamma to 1).
* ``alpha`` in [1e-9, 1 / n_active] (TIDBD), [1e-9, (1 - gamma * lam) / n_active] (TD):
  a binary feature vector has ``n_active`` ones, so ``alpha * n_active`` is the first update's
  size relative to the TD error. TD with lambda = 0 learns at 1 / n_active and diverges at
  2 / n_active (predictions of 281 after 1,000 random readings whose returns are below 10;
  4e17 at 4 / n_active). With lambda > 0 an accumulating trace of a feature active at every
  step reaches 1 / (1 - gamma * lam): TD at alpha = 1 / n_active with gamma = 0.99, lam = 1
  reached 1e20 and with gamma = 0.999999 overflowed to inf within 1,000 readings, so TD's
  bound (and its default) is ``(1 - gamma * lam) / n_active``, the paper's 1 / n_active at
  lambda = 0. TIDBD bounds its own effective step (AutoStep's overshoot guard), so it survived
  even alpha = 1e308, but an initial step size above 1 / n_active means nothing. Below
  1e-9 a prediction moves by a billionth of its error per reading (nothing is learned in a
  device's lifetime); TD in float32 at alpha = 1e-300 rounds every step size to 0.
* ``theta`` in (0, 0.05]: TIDBD's meta step multiplies a step size by at most exp(theta) per
  reading, and on unpredictable readings (a sensor gone to noise) it shrinks them steadily.
  At theta = 1 float32 step sizes underflowed to 0 (a dead learner: the detector's log step
  sizes are -inf) within 300 readings (all prototypes active, tau = 1, gamma near 1, lam = 1)
  and within 4,000 random readings with the defaults otherwise; at 0.3 they reached 6e-37 in
  20,000; at 0.1 they died after 80,000 random readings (5.5 h at 4 Hz) with the defaults
  otherwise, at 0.05 (5x the paper's 0.01) they stayed above 2e-4 for 100,000. The decline
  itself is the engine's, not a bound's: in the corner above, float32, even theta = 0.05 died
  after 66,000 random readings and 0.02 was at 2e-35 after 100,000 (0.01: 4e-18).
* ``tau`` in [1, 1e9]: the AutoStep normaliser's decay time in readings (paper: 1e4). Below 1
  reading it is not a decay time; above 1e9 readings (8 years at 4 Hz) it never acts. Both
  ends learned in the test.
* ``lam`` in [0, 1]: the trace-decay rate (the Horde refuses others).
* ``seed`` in [0, 2**63 - 1]: numpy's generator refuses negative seeds (the learner died with
  "expected non-negative integer") and the databases hold 64-bit integers.
* Every float must be finite (NaN compares false with every bound).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

__all__ = ["EngineProfile", "ProfileError", "ProfileField", "PROFILE_FIELDS", "FIELDS_BY_NAME", "MAX_SEED",
           "ALPHA_MIN", "state_bytes"]

MAX_SEED = 2**63 - 1


@dataclass(frozen=True)
class ProfileField:
    """One setting of the profile: its type, default, bounds and meaning.

    ``ge``/``gt``/``le``/``lt`` follow pydantic's names (inclusive / exclusive bounds);
    ``choices`` lists the allowed values of a string setting.
    """

    name: str
    type: type
    default: Any
    description: str
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple[str, ...] | None = None
    optional: bool = False

    def bounds(self) -> dict[str, float]:
        """The pydantic ``Field`` keyword arguments of the numeric bounds."""
        return {key: value for key in ("ge", "gt", "le", "lt") if (value := getattr(self, key)) is not None}

    def check(self, value: Any) -> str | None:
        """Why ``value`` is not allowed, or None."""
        if value is None:
            return None if self.optional else "is required"
        if self.choices is not None:
            return None if value in self.choices else f"must be one of {list(self.choices)}, got {value!r}"
        if self.type is int and (isinstance(value, bool) or not isinstance(value, int)):
            return f"must be an integer, got {value!r}"
        if self.type is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return f"must be a number, got {value!r}"
            if not math.isfinite(value):
                return f"must be finite, got {value!r}"
        for key, test, words in (("ge", lambda v, b: v >= b, ">="), ("gt", lambda v, b: v > b, ">"),
                                 ("le", lambda v, b: v <= b, "<="), ("lt", lambda v, b: v < b, "<")):
            bound = getattr(self, key)
            if bound is not None and not test(value, bound):
                return f"must be {words} {bound:g}, got {value!r}"
        return None


PROFILE_FIELDS: tuple[ProfileField, ...] = (
    ProfileField("prototypes", int, 4000, "Kanerva prototypes (paper: 30000).", ge=1, le=200_000),
    ProfileField("active_ratio", float, 0.032, "Fraction of prototypes active per reading (paper: 0.032).",
                 gt=0, le=1),
    ProfileField("learner", str, "tidbd", "tidbd: AutoStep TIDBD, a step size per feature per GVF; "
                 "td: TD with one fixed step size per GVF.", choices=("tidbd", "td")),
    ProfileField("gamma", float, 0.9, "Discount rate of every GVF.", ge=0, lt=1),
    ProfileField("lam", float, 0.0, "Trace-decay rate lambda.", ge=0, le=1),
    ProfileField("alpha", float, None, "Initial (TIDBD) or fixed (TD) step size; default and upper "
                 "bound 1 / n_active (the paper's), for TD (1 - gamma * lam) / n_active.", ge=1e-9, le=1,
                 optional=True),
    ProfileField("theta", float, 0.01, "TIDBD meta step size (paper: 0.01).", gt=0, le=0.05),
    ProfileField("tau", float, 1e4, "AutoStep normaliser decay (paper: 1e4).", ge=1, le=1e9),
    ProfileField("dtype", str, "float64", "Floating-point type of the learner's state.",
                 choices=("float64", "float32")),
    ProfileField("seed", int, 0, "Seed of the Kanerva prototypes.", ge=0, le=MAX_SEED),
)
FIELDS_BY_NAME = {spec.name: spec for spec in PROFILE_FIELDS}
ALPHA_MIN = FIELDS_BY_NAME["alpha"].ge


class ProfileError(ValueError):
    """A profile outside its bounds; ``field`` names the setting."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message


@dataclass(frozen=True)
class EngineProfile:
    """How a device's Horde is built: coder size, learner and its parameters.

    Parameters
    ----------
    prototypes, active_ratio
        Selective Kanerva coder: ``n_active = max(1, round(prototypes * active_ratio))``.
    learner
        ``"tidbd"`` or ``"td"``.
    gamma, lam, alpha, theta, tau
        As :class:`engine.horde.Horde`; ``alpha`` None means ``1 / n_active``.
    dtype
        ``"float64"`` or ``"float32"``.
    seed
        Seed of the prototypes.

    Examples
    --------
    >>> profile = EngineProfile(prototypes=30_000)
    >>> profile.n_active, profile.initial_alpha == 1 / 960
    (960, True)
    >>> EngineProfile(gamma=1.0)
    Traceback (most recent call last):
    ...
    engine.profile.ProfileError: gamma: must be < 1, got 1.0
    """

    prototypes: int = 4000
    active_ratio: float = 0.032
    learner: str = "tidbd"
    gamma: float = 0.9
    lam: float = 0.0
    alpha: float | None = None
    theta: float = 0.01
    tau: float = 1e4
    dtype: str = "float64"
    seed: int = 0

    def __post_init__(self) -> None:
        for spec in PROFILE_FIELDS:
            problem = spec.check(getattr(self, spec.name))
            if problem is not None:
                raise ProfileError(spec.name, problem)
        if self.alpha is not None and self.alpha > self.max_alpha:
            raise ProfileError("alpha", f"must be at most {self._max_alpha_rule} = {self.max_alpha:.6g} "
                               f"({self.n_active} active features), got {self.alpha!r}")
        if self.max_alpha < ALPHA_MIN:
            raise ProfileError("alpha", f"no step size is left: {self._max_alpha_rule} = {self.max_alpha:.3g} "
                               f"is below the smallest allowed, {ALPHA_MIN:g} (lower gamma or lam, or fewer "
                               "active prototypes)")

    @property
    def n_active(self) -> int:
        return max(1, round(self.prototypes * self.active_ratio))

    @property
    def max_alpha(self) -> float:
        """The largest allowed ``alpha``: 1 / n_active (TIDBD), (1 - gamma * lam) / n_active (TD)."""
        if self.learner == "td":
            return (1.0 - self.gamma * self.lam) / self.n_active
        return 1.0 / self.n_active

    @property
    def _max_alpha_rule(self) -> str:
        return "(1 - gamma * lam) / n_active (TD)" if self.learner == "td" else "1 / n_active"

    @property
    def initial_alpha(self) -> float:
        """``alpha``, or its default: the largest allowed (the paper's 1 / n_active; TD with lambda > 0:
        (1 - gamma * lam) / n_active, which does not diverge with traces)."""
        return self.alpha if self.alpha is not None else self.max_alpha

    def with_overrides(self, **overrides: Any) -> "EngineProfile":
        """This profile with the given settings changed (None leaves a setting as it is)."""
        return replace(self, **{key: value for key, value in overrides.items() if value is not None})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "EngineProfile":
        unknown = set(values) - {spec.name for spec in fields(cls)}
        if unknown:
            raise ProfileError(sorted(unknown)[0], "is not an engine setting")
        return cls(**values)


def state_bytes(profile: EngineProfile, n_sensors: int) -> int:
    """Bytes of a Horde's learner state for ``n_sensors`` GVFs under ``profile`` (what a
    checkpoint holds): four per-feature arrays for TIDBD, one for TD, plus traces with lambda > 0."""
    itemsize = 8 if profile.dtype == "float64" else 4
    arrays = 4 if profile.learner == "tidbd" else 1
    traces = 1 if profile.lam > 0 else 0
    return itemsize * profile.prototypes * (arrays * n_sensors + traces)
