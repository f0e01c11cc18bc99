"""The vectorised Horde against a plain per-GVF, per-element transcription of the algorithm."""

import math

import numpy as np
import pytest

from engine import kernels
from engine.horde import Horde


class LoopHorde:
    """Algorithm 1 (with the errata of shared/paper/README.md) and TD(lambda), element by element."""

    def __init__(self, n_gvfs, n_features, learner, gamma, lam, alpha, theta, tau):
        self.learner, self.lam, self.theta, self.tau = learner, lam, theta, tau
        self.gamma = list(np.broadcast_to(gamma, (n_gvfs,)).astype(float))
        alphas = list(np.broadcast_to(alpha, (n_gvfs,)).astype(float))
        self.alpha = alphas
        self.w = [[0.0] * n_features for _ in range(n_gvfs)]
        self.beta = [[math.log(a)] * n_features for a in alphas]
        self.h = [[0.0] * n_features for _ in range(n_gvfs)]
        self.xi = [[0.0] * n_features for _ in range(n_gvfs)]
        self.z = [[0.0] * n_features for _ in range(n_gvfs)]
        self.n_features = n_features

    def update(self, active, next_active, cumulants):
        n = self.n_features
        x = [1.0 if i in set(active) else 0.0 for i in range(n)]
        xn = [1.0 if i in set(next_active) else 0.0 for i in range(n)]
        errors = []
        for g, gamma in enumerate(self.gamma):
            w, beta, h, xi, z = self.w[g], self.beta[g], self.h[g], self.xi[g], self.z[g]
            value = sum(w[i] * x[i] for i in range(n))
            next_value = sum(w[i] * xn[i] for i in range(n))
            delta = cumulants[g] + gamma * next_value - value
            errors.append(delta)
            for i in range(n):  # erratum 1: the trace first
                z[i] = gamma * self.lam * z[i] + x[i]
            if self.learner == "td":
                for i in range(n):
                    w[i] += self.alpha[g] * delta * z[i]
                continue
            for i in range(n):
                change = gamma * xn[i] - x[i]
                alpha_i = math.exp(beta[i])
                magnitude = abs(delta * change * h[i])  # erratum 2: same magnitude twice
                xi[i] = max(magnitude, xi[i] - (1 / self.tau) * alpha_i * change * z[i] * (magnitude - xi[i]))
                if xi[i] != 0:
                    beta[i] -= self.theta * (1 / xi[i]) * delta * change * h[i]
            m = max(-sum(math.exp(beta[i]) * (gamma * xn[i] - x[i]) * z[i] for i in range(n)), 1.0)
            for i in range(n):
                beta[i] -= math.log(m)
                alpha_i = math.exp(beta[i])
                w[i] += alpha_i * delta * z[i]
                h[i] = h[i] * max(1 + alpha_i * z[i] * (gamma * xn[i] - x[i]), 0) + alpha_i * delta * z[i]
        return np.array(errors)


def feature_stream(rng, n_features, n_active, n_steps, rest_every=60, rest_length=40):
    """Random active sets with long stretches of one repeated state (a resting arm)."""
    states, cumulant_rows = [], []
    state = np.sort(rng.choice(n_features, n_active, replace=False))
    cumulant = rng.normal(size=3)
    for step in range(n_steps):
        resting = step % rest_every < rest_length
        if not resting:
            state = np.sort(rng.choice(n_features, n_active, replace=False))
            cumulant = rng.normal(scale=2.0, size=3)
        states.append(state)
        cumulant_rows.append(cumulant.copy())
    return states, cumulant_rows


BACKENDS = ["numpy", "numba"]

CASES = [
    pytest.param(learner, gamma, lam, id=f"{learner}-gamma{gamma}-lam{lam}")
    for learner in ("tidbd", "td")
    for gamma in (0.0, 0.9)
    for lam in (0.0, 0.9)
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("learner, gamma, lam", CASES)
def test_vectorised_horde_equals_loop_transcription(learner, gamma, lam, backend):
    rng = np.random.default_rng(7)
    n_features, n_active, n_steps = 24, 4, 360
    alpha = 0.05 if learner == "td" else 1 / n_active
    horde = Horde(3, n_features, learner=learner, gamma=gamma, lam=lam, alpha=alpha, theta=0.05, tau=100.0,
                  backend=backend)
    loop = LoopHorde(3, n_features, learner, gamma, lam, alpha, theta=0.05, tau=100.0)
    states, cumulants = feature_stream(rng, n_features, n_active, n_steps + 1)
    for t in range(n_steps):
        vectorised_errors = horde.update(states[t], states[t + 1], cumulants[t])
        loop_errors = loop.update(list(states[t]), list(states[t + 1]), cumulants[t])
        np.testing.assert_allclose(vectorised_errors, loop_errors, rtol=1e-9, atol=1e-12)
    assert_same_state(horde, loop)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("learner", ["tidbd", "td"])
@pytest.mark.parametrize("lam", [0.0, 0.9])
def test_per_gvf_gamma_and_alpha_equal_loop_transcription(learner, lam, backend):
    rng = np.random.default_rng(11)
    gamma = np.array([0.0, 0.5, 0.9])
    alpha = np.array([0.02, 0.1, 0.3]) if learner == "td" else np.array([0.05, 0.1, 0.25])
    horde = Horde(3, 20, learner=learner, gamma=gamma, lam=lam, alpha=alpha, theta=0.02, tau=1e4,
                  backend=backend)
    loop = LoopHorde(3, 20, learner, gamma, lam, alpha, theta=0.02, tau=1e4)
    states, cumulants = feature_stream(rng, 20, 3, 301, rest_every=50, rest_length=30)
    for t in range(300):
        np.testing.assert_allclose(
            horde.update(states[t], states[t + 1], cumulants[t]),
            loop.update(list(states[t]), list(states[t + 1]), cumulants[t]),
            rtol=1e-9, atol=1e-12,
        )
    assert_same_state(horde, loop)


def assert_same_state(horde, loop):
    weights = np.array(loop.w)
    scale = max(1.0, np.abs(weights).max())
    np.testing.assert_allclose(horde.weights.T, weights, rtol=1e-9, atol=1e-12 * scale)
    if horde.learner == "tidbd":
        np.testing.assert_allclose(horde.step_sizes(), np.exp(np.array(loop.beta)), rtol=1e-9)
        np.testing.assert_allclose(horde.update_traces.T, np.array(loop.h), rtol=1e-9, atol=1e-12 * scale)
        np.testing.assert_allclose(horde.normalisers.T, np.array(loop.xi), rtol=1e-9, atol=1e-12 * scale)


def test_step_sizes_move_in_tidbd_and_only_for_visited_features():
    rng = np.random.default_rng(3)
    horde = Horde(2, 30, learner="tidbd", alpha=0.1)
    states, cumulants = feature_stream(rng, 15, 3, 201)  # features 15..29 never active
    for t in range(200):
        horde.update(states[t], states[t + 1], cumulants[t][:2])
    step_sizes = horde.step_sizes()
    visited = horde.updated_features()
    assert visited[:15].any() and not visited[15:].any()
    assert not np.allclose(step_sizes[:, visited], 0.1)
    np.testing.assert_array_equal(step_sizes[:, 15:], np.full((2, 15), step_sizes[0, 15]))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("learner", ["tidbd", "td"])
@pytest.mark.parametrize("kind", ["constant", "broken"])
def test_no_nan_or_inf_after_a_hundred_thousand_steps(learner, kind, backend):
    rng = np.random.default_rng(5)
    n_gvfs, n_features, n_active = 4, 64, 8
    horde = Horde(n_gvfs, n_features, learner=learner, gamma=0.9, alpha=1 / n_active, backend=backend)
    if kind == "constant":
        state = np.arange(n_active)
        for _ in range(100_000):
            horde.update(state, state, np.ones(n_gvfs))
        np.testing.assert_allclose(horde.predict(state), 10.0, rtol=1e-6)
    else:
        states = [np.sort(rng.choice(n_features, n_active, replace=False)) for _ in range(64)]
        noise = rng.normal(0.0, 10.0, size=(100_000, n_gvfs))
        for t in range(100_000):
            horde.update(states[t % 64], states[(t + 1) % 64], noise[t])
    state = horde.state_dict()
    for name, value in state.items():
        if isinstance(value, np.ndarray) and value.dtype.kind == "f":
            assert np.all(np.isfinite(value)), name
    assert np.all(np.isfinite(horde.step_sizes())) and np.all(horde.step_sizes() > 0)


@pytest.mark.parametrize("learner, lam", [("tidbd", 0.0), ("tidbd", 0.9), ("td", 0.9)])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("backend", BACKENDS)
def test_state_round_trip_continues_bit_identically(learner, lam, dtype, backend):
    rng = np.random.default_rng(9)
    states, cumulants = feature_stream(rng, 40, 5, 401)
    original = Horde(3, 40, learner=learner, lam=lam, alpha=0.1, dtype=dtype, backend=backend)
    for t in range(200):
        original.update(states[t], states[t + 1], cumulants[t])
    saved = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in original.state_dict().items()}
    np.savez(buffer := __import__("io").BytesIO(), **saved)
    buffer.seek(0)
    with np.load(buffer) as loaded:
        restored = Horde.from_state_dict({k: loaded[k][()] if loaded[k].ndim == 0 else loaded[k] for k in loaded})
    assert restored.backend == backend
    for t in range(200, 400):
        a = original.update(states[t], states[t + 1], cumulants[t])
        b = restored.update(states[t], states[t + 1], cumulants[t])
        assert a.tobytes() == b.tobytes()
    for name, value in original.state_dict().items():
        other = restored.state_dict()[name]
        if isinstance(value, np.ndarray):
            assert value.dtype == other.dtype and value.tobytes() == other.tobytes(), name
        else:
            assert value == other, name


def test_numba_and_numpy_backends_agree_at_a_larger_size():
    rng = np.random.default_rng(21)
    states, cumulants = feature_stream(rng, 2000, 60, 301)
    cumulants = [np.resize(c, 50) for c in cumulants]
    hordes = [Horde(50, 2000, alpha=1 / 60, backend=b) for b in BACKENDS]
    for t in range(300):
        errors = [h.update(states[t], states[t + 1], cumulants[t]) for h in hordes]
        np.testing.assert_allclose(errors[0], errors[1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(hordes[0].step_sizes(), hordes[1].step_sizes(), rtol=1e-9)
    np.testing.assert_allclose(hordes[0].weights, hordes[1].weights, rtol=1e-9, atol=1e-12)


def test_float32_tracks_float64():
    rng = np.random.default_rng(13)
    states, cumulants = feature_stream(rng, 40, 5, 501)
    exact, compact = Horde(3, 40, alpha=0.2), Horde(3, 40, alpha=0.2, dtype=np.float32)
    for t in range(500):
        exact.update(states[t], states[t + 1], cumulants[t])
        compact.update(states[t], states[t + 1], cumulants[t])
    assert compact.weights.dtype == np.float32 and compact.nbytes < 0.6 * exact.nbytes
    np.testing.assert_allclose(compact.weights, exact.weights, rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize(
    "active, next_active, cumulants, message",
    [
        ([0, 1], [1, 2], [1.0], "expected 2 cumulants"),
        ([0, 1], [1, 2], [1.0, float("nan")], "cumulant 1 is not finite"),
        ([0, 10], [1, 2], [1.0, 2.0], "outside [0, 10)"),
        ([0, -1], [1, 2], [1.0, 2.0], "outside [0, 10)"),
        ([0, 0], [1, 2], [1.0, 2.0], "feature index 0 twice"),
        ([3, 1], [1, 2], [1.0, 2.0], "gives them.: 3 comes before 1"),
        ([], [1, 2], [1.0, 2.0], "active holds no feature index"),
        ([0, 1], np.array([], dtype=np.int64), [1.0, 2.0], "next_active holds no feature index"),
        ([0.5, 1.0], [1, 2], [1.0, 2.0], "feature indices"),
    ],
)
def test_bad_input_raises_and_leaves_the_model_untouched(active, next_active, cumulants, message):
    horde = Horde(2, 10, alpha=0.1)
    horde.update([0, 1], [1, 2], [1.0, 2.0])
    before = horde.state_dict()
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace(")", r"\)")):
        horde.update(active, next_active, cumulants)
    after = horde.state_dict()
    for name, value in before.items():
        if isinstance(value, np.ndarray):
            assert value.tobytes() == after[name].tobytes(), name
        else:
            assert value == after[name]


def test_constructor_rejects_bad_settings():
    with pytest.raises(ValueError, match="learner"):
        Horde(2, 10, learner="sarsa")
    with pytest.raises(ValueError, match="one per GVF"):
        Horde(2, 10, gamma=[0.9, 0.9, 0.9])
    with pytest.raises(ValueError, match="gamma"):
        Horde(2, 10, gamma=1.5)
    with pytest.raises(ValueError, match="alpha"):
        Horde(2, 10, alpha=0.0)
    with pytest.raises(ValueError, match="pass alpha, or n_active"):
        Horde(2, 10)
    with pytest.raises(ValueError, match="n_active must lie in"):
        Horde(2, 10, n_active=11)


def test_the_default_alpha_is_the_papers_one_over_n_active():
    horde = Horde(3, 30_000, n_active=960)
    # TIDBD keeps log(alpha) as a per-GVF scale: exp(log(1/960)) is 1/960 to within rounding
    np.testing.assert_allclose(horde.step_sizes(), np.full((3, 30_000), 1 / 960), rtol=1e-15)
    np.testing.assert_array_equal(Horde(3, 100, learner="td", n_active=4).step_sizes(), np.full((3, 100), 0.25))
    # alpha given wins over the default
    np.testing.assert_allclose(Horde(1, 100, alpha=0.01, n_active=4).step_sizes(), 0.01, rtol=1e-15)


@pytest.mark.parametrize("learner, lam", [("tidbd", 0.0), ("tidbd", 0.9), ("td", 0.0)])
def test_an_incomplete_state_names_every_missing_entry(learner, lam):
    horde = Horde(2, 10, learner=learner, lam=lam, alpha=0.1)
    horde.update([0, 1], [1, 2], [1.0, 2.0])
    state = horde.state_dict()
    dropped = ["weights", "traces" if lam else "visited"]
    for key in dropped:
        del state[key]
    with pytest.raises(ValueError, match="incomplete Horde state: missing " + ", ".join(f"'{k}'" for k in sorted(dropped))):
        Horde.from_state_dict(state)


def test_repr_says_the_settings_and_steps():
    horde = Horde(3, 50, gamma=[0.9, 0.9, 0.5], alpha=0.1, lam=0.5)
    horde.update([0, 1], [1, 2], [1.0, 2.0, 3.0])
    assert repr(horde) == ("Horde(n_gvfs=3, n_features=50, learner='tidbd', gamma=<3 values>, lam=0.5, "
                           "theta=0.01, tau=10000.0, dtype='float64', steps=1)")


def test_the_engine_works_without_numba():
    # A fresh interpreter where importing numba fails, as on a machine without it.
    import subprocess
    import sys

    script = """
import sys
sys.modules["numba"] = None
import numpy as np
from engine import Horde, kernels
assert not kernels.AVAILABLE
horde = Horde(2, 6, alpha=0.2)
assert horde.backend == "numpy"
for _ in range(50):
    horde.update(np.array([0, 2]), np.array([2, 4]), [1.0, 0.5])
print(repr(horde.predict(np.array([0, 2])).tolist()))
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    reference = Horde(2, 6, alpha=0.2, backend="numpy")
    for _ in range(50):
        reference.update(np.array([0, 2]), np.array([2, 4]), [1.0, 0.5])
    assert eval(result.stdout) == reference.predict(np.array([0, 2])).tolist()


@pytest.mark.parametrize("backend", BACKENDS)
def test_float32_profile_stays_within_its_stated_tolerance_over_a_long_stream(backend):
    # The tolerance of the float32 profile (Horde docstring): predictions within 1e-4 of
    # float64, relative to max(1, |prediction|), step sizes within 1e-3 relative.
    rng = np.random.default_rng(17)
    n_gvfs, n_features, n_active, n_steps = 6, 300, 12, 10_000
    states, cumulants = feature_stream(rng, n_features, n_active, n_steps + 1, rest_every=200, rest_length=120)
    cumulants = [np.resize(c, n_gvfs) * 3.0 for c in cumulants]
    exact = Horde(n_gvfs, n_features, gamma=0.9, alpha=1 / n_active, backend=backend)
    compact = Horde(n_gvfs, n_features, gamma=0.9, alpha=1 / n_active, backend=backend, dtype=np.float32)
    worst_prediction = worst_step_size = 0.0
    for t in range(n_steps):
        exact.update(states[t], states[t + 1], cumulants[t])
        compact.update(states[t], states[t + 1], cumulants[t])
        if t % 50 == 49:
            reference = exact.predict(states[t + 1])
            difference = np.abs(compact.predict(states[t + 1]) - reference)
            worst_prediction = max(worst_prediction, float((difference / np.maximum(1.0, np.abs(reference))).max()))
            alphas = exact.step_sizes()
            worst_step_size = max(worst_step_size, float((np.abs(compact.step_sizes() - alphas) / alphas).max()))
    assert compact.nbytes < 0.6 * exact.nbytes
    assert worst_prediction < 1e-4 and worst_step_size < 1e-3, (worst_prediction, worst_step_size)


def test_truncated_traces_bound_the_support_and_both_backends_agree():
    rng = np.random.default_rng(23)
    n_features, n_active, tolerance, decay = 400, 6, 1e-3, 0.9 * 0.9
    states, cumulants = feature_stream(rng, n_features, n_active, 601, rest_every=30, rest_length=10)
    hordes = [Horde(3, n_features, lam=0.9, gamma=0.9, alpha=0.1, trace_tolerance=tolerance, backend=b)
              for b in BACKENDS]
    window = math.ceil(math.log(tolerance * (1 - decay)) / math.log(decay))
    for t in range(600):
        errors = [h.update(states[t], states[t + 1], cumulants[t]) for h in hordes]
        np.testing.assert_allclose(errors[0], errors[1], rtol=1e-9, atol=1e-12)
        traced = np.flatnonzero(hordes[0].traces.any(axis=1))
        assert traced.size <= n_active * window
        if hordes[1].backend == "numba":
            assert hordes[1]._n_traced == traced.size
    np.testing.assert_array_equal(hordes[0].traces, hordes[1].traces)
    np.testing.assert_allclose(hordes[0].weights, hordes[1].weights, rtol=1e-9, atol=1e-12)


def test_the_fused_lambda0_pass_gives_the_bits_of_the_two_pass_step():
    # With M proven to be 1 the lambda = 0 kernel updates the weights in the same pass as
    # the step sizes; the traced kernel (traces = x(S_t)) always takes two passes.
    from engine import kernels

    # numba is a dependency (pyproject.toml): these tests of the compiled path never skip.
    assert kernels.AVAILABLE, "numba is not installed, but it is a dependency of hordewatch"
    rng = np.random.default_rng(31)
    n_features, n_gvfs = 500, 7
    gamma = rng.uniform(0, 1, n_gvfs)
    state = [rng.normal(0, 0.1, (n_features, n_gvfs)), rng.uniform(0.5, 2, (n_features, n_gvfs)),
             rng.normal(0, 0.1, (n_features, n_gvfs)), rng.uniform(0, 0.1, (n_features, n_gvfs))]
    fused = [a.copy() for a in state]
    two_pass = [a.copy() for a in state]
    for step in range(30):
        active = np.sort(rng.choice(n_features, 20, replace=False))
        next_active = np.sort(np.concatenate([active[:15], rng.choice(np.setdiff1d(np.arange(n_features), active), 5,
                                                                        replace=False)]))
        cumulants = rng.normal(size=n_gvfs)
        scale = np.full(n_gvfs, 1e-3 if step % 2 else 0.2)  # M = 1 proven, then not
        td_a, td_b = np.empty(n_gvfs), np.empty(n_gvfs)
        m_a = kernels.tidbd_lambda0(active, next_active, cumulants, *fused, np.zeros(n_features, bool), scale, gamma,
                                    0.02, 100.0, np.empty(60, np.int64), np.empty(60, np.int8), td_a,
                                    kernels.taylor_degree(0.02))
        traces = np.zeros((n_features, n_gvfs))
        traces[active] = 1.0
        m_b = kernels.tidbd_traced(active, active.size, active, next_active, cumulants, traces, np.arange(n_gvfs),
                                   *two_pass, np.zeros(n_features, bool), scale, gamma, 0.02, 100.0,
                                   np.empty(60, np.int64), np.empty(60, np.int8), td_b, np.empty(n_gvfs),
                                   kernels.taylor_degree(0.02))
        assert m_a.tobytes() == m_b.tobytes() and td_a.tobytes() == td_b.tobytes()
        for a, b in zip(fused, two_pass):
            assert a.tobytes() == b.tobytes()
        if step % 2 == 0:
            assert m_a.max() > 1.0  # the unfused branch was taken too


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("theta", [0.005, 0.01, 0.03, 0.1, 0.25, 0.6, -0.1])
def test_every_meta_step_exponential_equals_loop_transcription(theta, backend):
    # The compiled meta step's exp(-theta m / xi) is a degree-6 polynomial up to
    # |theta| = 0.01, degree 8 up to 0.05, 12 up to 0.25, math.exp above: all to rounding.
    rng = np.random.default_rng(29)
    horde = Horde(3, 24, gamma=0.9, alpha=0.25, theta=theta, tau=100.0, backend=backend)
    loop = LoopHorde(3, 24, "tidbd", 0.9, 0.0, 0.25, theta=theta, tau=100.0)
    states, cumulants = feature_stream(rng, 24, 4, 301)
    for t in range(300):
        np.testing.assert_allclose(horde.update(states[t], states[t + 1], cumulants[t]),
                                   loop.update(list(states[t]), list(states[t + 1]), cumulants[t]),
                                   rtol=1e-9, atol=1e-12)
    assert_same_state(horde, loop)


@pytest.mark.parametrize("degree, limit", [(6, 0.01), (8, 0.05), (12, 0.25)])
def test_the_meta_step_polynomials_are_within_one_ulp_of_exp(degree, limit):
    # Each polynomial serves |u| <= its limit (kernels.taylor_degree): evaluated as compiled
    # (Estrin's scheme for degree 6, Horner's above), within 1 ulp of math.exp at every point.
    from engine import kernels

    assert kernels.taylor_degree(limit) == degree and kernels.taylor_degree(limit * 1.001) != degree
    u = np.concatenate([np.linspace(-limit, limit, 20_001), np.random.default_rng(7).uniform(-limit, limit, 20_000)])
    compiled = np.array([kernels._exp_taylor(value, degree) for value in u])
    exact = np.exp(u)
    assert np.max(np.abs(compiled - exact) / np.spacing(exact)) <= 1.0


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("n_features, n_active, n_gvfs", [(4000, 128, 108), (30000, 960, 108), (300, 1, 3),
                                                          (5000, 2000, 19)])
def test_the_compiled_prediction_is_the_bits_of_numpy_s_sum(dtype, n_features, n_active, n_gvfs):
    assert kernels.AVAILABLE, "numba is installed here: predict must take the compiled sum"
    rng = np.random.default_rng(n_features + n_active)
    horde = Horde(n_gvfs=n_gvfs, n_features=n_features, n_active=n_active, dtype=dtype)
    # Weights of many magnitudes and signs: any other order of the additions rounds differently.
    horde.weights[:] = (rng.normal(0.0, 1.0, horde.weights.shape) * 10.0 ** rng.uniform(-3, 3, horde.weights.shape))
    active = np.sort(rng.choice(n_features, n_active, replace=False)).astype(np.int64)
    predicted = horde.predict(active)
    assert predicted.dtype == horde.weights.dtype
    assert np.array_equal(predicted, horde.weights[active].sum(axis=0))
