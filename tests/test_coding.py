import copy
import pickle

import numpy as np
import pytest

from engine.coding import SelectiveKanervaCoder


def brute_force_nearest(prototypes, observation, n_active):
    distances = np.sqrt(((prototypes - observation) ** 2).sum(axis=1))
    return distances, np.sort(np.argsort(distances, kind="stable")[:n_active])


@pytest.mark.parametrize("n_dims, n_prototypes, n_active", [(2, 100, 5), (108, 3000, 96), (7, 50, 50)])
def test_encode_returns_the_nearest_prototypes(n_dims, n_prototypes, n_active):
    coder = SelectiveKanervaCoder(n_dims, n_prototypes, n_active, seed=4)
    observations = np.random.default_rng(1).random((40, n_dims))
    batch = coder.encode_batch(observations)
    for observation, from_batch in zip(observations, batch):
        active = coder.encode(observation)
        np.testing.assert_array_equal(active, from_batch)
        distances, expected = brute_force_nearest(coder.prototypes, observation, n_active)
        assert active.shape == (n_active,) and np.all(np.diff(active) > 0)
        if not np.array_equal(active, expected):
            # Only an exact tie at the boundary may be ordered differently.
            inactive = np.setdiff1d(np.arange(n_prototypes), active)
            assert distances[active].max() <= distances[inactive].min() + 1e-12


def test_prototypes_are_uniform_in_the_unit_cube_and_seeded():
    coder = SelectiveKanervaCoder(3, 20_000, 10, seed=2)
    assert coder.prototypes.shape == (20_000, 3)
    assert coder.prototypes.min() >= 0 and coder.prototypes.max() < 1
    np.testing.assert_allclose(coder.prototypes.mean(axis=0), 0.5, atol=0.01)
    np.testing.assert_array_equal(coder.prototypes, np.random.default_rng(2).random((20_000, 3)))
    assert not np.array_equal(coder.prototypes, SelectiveKanervaCoder(3, 20_000, 10, seed=3).prototypes)


def test_bias_feature_is_always_on_and_counted():
    coder = SelectiveKanervaCoder(4, 30, 3, bias=True)
    assert coder.n_features == 31
    for observation in np.random.default_rng(0).random((10, 4)):
        active = coder.encode(observation)
        assert len(active) == 4 and active[-1] == 30


def test_input_margin_maps_into_the_inner_cube():
    plain = SelectiveKanervaCoder(2, 500, 5, seed=1)
    margined = SelectiveKanervaCoder(2, 500, 5, seed=1, input_margin=0.05)
    np.testing.assert_array_equal(margined.encode([0.0, 1.0]), plain.encode([0.05, 0.95]))


@pytest.mark.parametrize(
    "observation, message",
    [([0.1, 0.2], "n_dims=3, got shape \\(2,\\)"), ([0.1, float("nan"), 0.3], "index \\(1,\\) is not finite"),
     ([[0.1, 0.2, 0.3]], "shape \\(n_dims,\\)")],
)
def test_bad_observations_raise_a_clear_error(observation, message):
    with pytest.raises(ValueError, match=message):
        SelectiveKanervaCoder(3, 10, 2).encode(observation)


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="n_active"):
        SelectiveKanervaCoder(3, 10, 11)
    with pytest.raises(ValueError, match="n_active"):
        SelectiveKanervaCoder(3, 10, 0)


def test_the_float32_stage_is_checked_and_redone_where_it_cannot_be_proven():
    # Spoil the float32 copy the first stage ranks with: its candidates are then often
    # wrong, and only the proof-or-redo step keeps the answer exact.
    coder = SelectiveKanervaCoder(20, 2000, 30, seed=5)
    exact = SelectiveKanervaCoder(20, 2000, 30, seed=5)
    spoiled = np.random.default_rng(0).normal(0, 0.2, coder._prototypes32.shape)
    coder._prototypes32 = (coder._prototypes32 + spoiled).astype(np.float32)
    observations = np.random.default_rng(2).random((64, 20))
    for observation in observations:
        distances, _ = brute_force_nearest(coder.prototypes, observation, 30)
        active = coder.encode(observation)
        inactive = np.setdiff1d(np.arange(2000), active)
        assert distances[active].max() <= distances[inactive].min() + 1e-12
    np.testing.assert_array_equal(coder.encode_batch(observations), exact.encode_batch(observations))


# --------------------------------------------------------------------------------------
# Exactness of the fast paths against the float64 reference, near-ties, batch sizes.

from engine import coding_kernels as kernels  # noqa: E402
from engine.coding import encode_pending, exact_keys  # noqa: E402


def reference_nearest(coder, observation):
    """The float64 reference: the n_active smallest exact keys, ties to the lower index."""
    observation = np.asarray(observation, dtype=np.float64)
    if coder.input_margin:
        observation = coder.input_margin + (1.0 - 2.0 * coder.input_margin) * observation
    keys = exact_keys(coder.prototypes, coder._half_squared_norms, observation)
    order = np.lexsort((np.arange(coder.n_prototypes), keys))
    return np.sort(order[: coder.n_active])


def observations_of_every_kind(n_dims, rng):
    walk = np.clip(np.cumsum(rng.normal(0, 0.02, (40, n_dims)), axis=0) + 0.5, 0, 1)
    return np.vstack([
        rng.random((30, n_dims)),                     # anywhere in the cube
        walk,                                         # a moving arm
        np.repeat(walk[-1:], 5, axis=0) + rng.normal(0, 1e-9, (5, n_dims)),  # resting
        np.full((2, n_dims), 0.5), np.zeros((1, n_dims)), np.ones((1, n_dims)),
        rng.normal(0.5, 1.0, (5, n_dims)),            # outside the cube
    ])


@pytest.mark.parametrize("n_dims, n_prototypes, n_active", [(108, 6000, 192), (5, 4000, 7), (30, 9000, 900)])
def test_fast_paths_equal_the_float64_reference_exactly(n_dims, n_prototypes, n_active):
    coder = SelectiveKanervaCoder(n_dims, n_prototypes, n_active, seed=3, out_of_range="accept")  # the observations leave the cube
    observations = observations_of_every_kind(n_dims, np.random.default_rng(n_dims))
    batch = coder.encode_batch(observations)
    for observation, from_batch in zip(observations, batch):
        expected = reference_nearest(coder, observation)
        np.testing.assert_array_equal(coder.encode(observation), expected)
        np.testing.assert_array_equal(from_batch, expected)


def test_exact_keys_are_the_compiled_keys_bit_for_bit():
    # numba is a dependency (pyproject.toml): these tests of the compiled path never skip.
    assert kernels.AVAILABLE, "numba is not installed, but it is a dependency of hordewatch"
    coder = SelectiveKanervaCoder(108, 3000, 96, seed=1)
    x = np.random.default_rng(0).random(108)
    keys = exact_keys(coder.prototypes, coder._half_squared_norms, x)
    compiled = np.array([kernels._exact_key(coder.prototypes, coder._half_squared_norms, i, x) for i in range(3000)])
    assert compiled.tobytes() == keys.tobytes()
    fours = np.empty(3000)
    kernels._exact_keys_of(coder.prototypes, coder._half_squared_norms, np.arange(3000), 3000, x, fours)
    assert fours.tobytes() == keys.tobytes()


def coder_with_ties_at_the_boundary(observation, kind, n_dims=40, n_prototypes=5000, n_active=50):
    """A coder whose prototypes around the n_active-th nearest are exact or near ties."""
    coder = SelectiveKanervaCoder(n_dims, n_prototypes, n_active, seed=11)
    coder.prototypes = coder.prototypes.copy()  # the shared draw is read-only: changed ones are the coder's own
    keys = exact_keys(coder.prototypes, coder._half_squared_norms, observation)
    order = np.lexsort((np.arange(n_prototypes), keys))
    boundary = order[n_active - 1]
    rng = np.random.default_rng(5)
    # Ten prototypes from beyond the boundary become copies (exact ties) or copies moved by
    # one to a few ulps (near-ties), on both sides of the boundary.
    for k, index in enumerate(order[n_active + 5:n_active + 15]):
        copy = coder.prototypes[boundary].copy()
        if kind == "near":
            j = rng.integers(n_dims)
            copy[j] = np.nextafter(copy[j], np.inf if k % 2 else -np.inf)
            if k % 3 == 0:
                copy[j] = np.nextafter(copy[j], np.inf if k % 2 else -np.inf)
        coder.prototypes[index] = copy
    coder._derive()
    return coder


@pytest.mark.parametrize("kind", ["exact", "near"])
def test_ties_and_near_ties_at_the_boundary_are_decided_as_the_reference(kind):
    x = np.random.default_rng(8).random(40)
    coder = coder_with_ties_at_the_boundary(x, kind)
    expected = reference_nearest(coder, x)
    np.testing.assert_array_equal(coder.encode(x), expected)
    for size in (1, 2, 7, 64, 65):
        batch = coder.encode_batch(np.vstack([x] + [np.random.default_rng(size).random(40)] * (size - 1)))
        np.testing.assert_array_equal(batch[0], expected)
    if kind == "exact":  # copies tie exactly: the lower indices win
        keys = exact_keys(coder.prototypes, coder._half_squared_norms, x)
        worst = keys[expected].max()
        tied = np.flatnonzero(keys == worst)
        assert tied.size > 1 and set(expected) & set(tied) == set(tied[: len(set(expected) & set(tied))])


def test_batch_size_and_grouping_do_not_change_the_features():
    coder = SelectiveKanervaCoder(108, 6000, 192, seed=0, out_of_range="accept")
    rng = np.random.default_rng(1)
    observations = observations_of_every_kind(108, rng)[:70]
    one_at_a_time = np.array([coder.encode(o) for o in observations])
    for size in (1, 3, 16, 63, 64, 65, 70):
        batched = np.vstack([coder.encode_batch(observations[i:i + size]) for i in range(0, 70, size)])
        np.testing.assert_array_equal(batched, one_at_a_time)
    shuffled = rng.permutation(70)
    np.testing.assert_array_equal(coder.encode_batch(observations[shuffled]), one_at_a_time[shuffled])
    groups = [observations[:1], observations[1:40], observations[40:40], observations[40:]]
    pending = coder.encode_pending(groups)
    assert [len(p) for p in pending] == [1, 39, 0, 30]
    np.testing.assert_array_equal(np.vstack(pending), one_at_a_time)
    twins = [SelectiveKanervaCoder(108, 6000, 192, seed=0, out_of_range="accept") for _ in range(4)]
    np.testing.assert_array_equal(np.vstack(encode_pending(twins, groups)), one_at_a_time)
    with pytest.raises(ValueError, match="settings"):
        encode_pending([coder, SelectiveKanervaCoder(108, 6000, 192, seed=1)], groups[:2])


def test_the_quantised_scan_is_checked_and_ranked_again_where_its_choice_is_not_proven():
    # numba is a dependency (pyproject.toml): these tests of the compiled path never skip.
    assert kernels.AVAILABLE, "numba is not installed, but it is a dependency of hordewatch"
    # Make the proof's first threshold fail: a bound far too small for the uint8 scan.
    coder = SelectiveKanervaCoder(20, 4000, 30, seed=5)
    original = coder._bound_of  # what the scan's bound and the batched one are computed by
    coder._bound_of = lambda abs_sum, centred_norm: original(abs_sum, centred_norm) * 1e-6
    for observation in np.random.default_rng(2).random((20, 20)):
        np.testing.assert_array_equal(coder.encode(observation), reference_nearest(coder, observation))


def test_the_coder_works_without_numba_and_gives_the_same_features():
    import subprocess
    import sys

    script = """
import sys
sys.modules["numba"] = None
import numpy as np
from engine import kernels
from engine.coding import SelectiveKanervaCoder
assert not kernels.AVAILABLE
coder = SelectiveKanervaCoder(108, 6000, 192, seed=0)
x = np.random.default_rng(4).random((6, 108))
print([coder.encode(o).tolist() for o in x] + coder.encode_batch(x).tolist())
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    coder = SelectiveKanervaCoder(108, 6000, 192, seed=0)
    x = np.random.default_rng(4).random((6, 108))
    expected = [reference_nearest(coder, o).tolist() for o in x]
    assert eval(result.stdout) == expected + expected


@pytest.mark.parametrize("policy", ["raise", "clip", "accept"])
def test_values_outside_the_unit_cube_follow_the_coders_policy(policy):
    coder = SelectiveKanervaCoder(3, 400, 5, seed=2, out_of_range=policy)
    observation = np.array([0.2, 1.3, 0.5])
    if policy == "raise":
        with pytest.raises(ValueError, match=r"index \(1,\) is 1.3, outside \[0, 1\]"):
            coder.encode(observation)
        with pytest.raises(ValueError, match=r"index \(1, 0\) is -0.25, outside"):
            coder.encode_batch([[0.2, 0.3, 0.5], [-0.25, 0.5, 0.5]])
        assert coder.encode([0.0, 1.0, 0.5]).size == 5  # the cube's faces are inside
    elif policy == "clip":
        np.testing.assert_array_equal(coder.encode(observation), coder.encode([0.2, 1.0, 0.5]))
    else:
        np.testing.assert_array_equal(coder.encode(observation), reference_nearest(coder, observation))
    assert SelectiveKanervaCoder.from_state_dict(coder.state_dict()).out_of_range == policy
    with pytest.raises(ValueError, match="out_of_range must be one of"):
        SelectiveKanervaCoder(3, 400, 5, out_of_range="ignore")


def test_a_wrong_coder_state_names_what_is_missing_or_unknown():
    state = SelectiveKanervaCoder(3, 400, 5, seed=2).state_dict()
    del state["seed"]
    state["n_prototype"] = 10
    with pytest.raises(ValueError, match="missing 'seed'; unknown 'n_prototype'"):
        SelectiveKanervaCoder.from_state_dict(state)


def test_a_resting_observation_reuses_the_last_scan_and_gets_the_exact_features():
    coder = SelectiveKanervaCoder(108, 6000, 192, seed=4)
    rng = np.random.default_rng(8)
    resting = np.clip(rng.random(108), 0, 1)
    readings = [np.clip(resting + rng.normal(0, 1e-4, 108), 0, 1) for _ in range(20)]
    moved = np.clip(resting + rng.normal(0, 0.05, 108), 0, 1)
    for reading in readings + [moved] + readings[:3]:
        np.testing.assert_array_equal(coder.encode(reading), reference_nearest(coder, reading))
    # at rest the scan is made once and reused; the move forces a new one, and the readings
    # after it are far from the move's scan again (a second new scan, then reuse)
    assert coder.scans_reused == len(readings) - 1 + 2


def test_the_reused_scan_stays_exact_at_near_ties():
    # Copies of a prototype, one or two ulps apart, straddling the choice's boundary: the
    # reused scores' widened bound must still send them to exact ranking.
    coder = SelectiveKanervaCoder(20, 4000, 30, seed=5)
    observation = np.random.default_rng(3).random(20)
    first = reference_nearest(coder, observation)
    keys = exact_keys(coder.prototypes, coder._half_squared_norms, observation)
    outside = np.argsort(keys)[30]
    coder.prototypes = coder.prototypes.copy()  # the shared draw is read-only
    coder.prototypes[outside] = coder.prototypes[first[-1]]
    coder.prototypes[first[0]] = np.nextafter(coder.prototypes[first[-1]], 1.0)
    coder._derive()  # also forgets the last scan
    assert coder._last_scan is None
    for step in range(5):
        reading = observation + step * 1e-6
        np.testing.assert_array_equal(coder.encode(reading), reference_nearest(coder, reading))
    assert coder.scans_reused == 4  # one scan, four reuses at the near-tie


def test_the_shortlist_guess_serves_smooth_motion_and_a_wrong_guess_costs_no_feature():
    # A moving arm, a rest, a jump (a gap in the readings), a stall and a near-tie: every
    # reading gets the reference's features, whether the scan's shortlist (guessed from
    # the last scan) proved the choice or the selection fell back to every score.
    coder = SelectiveKanervaCoder(108, 6000, 192, seed=4)
    rng = np.random.default_rng(12)
    position = rng.random(108)
    readings = []
    for _ in range(30):  # moving
        position = np.clip(position + rng.normal(0, 0.01, 108), 0, 1)
        readings.append(position.copy())
    readings += [np.clip(position + rng.normal(0, 1e-4, 108), 0, 1) for _ in range(10)]  # resting
    readings += [rng.random(108) for _ in range(3)]  # jumps: the guess is wrong
    readings += [readings[-1].copy() for _ in range(3)]  # a stalled sensor: identical readings
    for reading in readings:
        np.testing.assert_array_equal(coder.encode(reading), reference_nearest(coder, reading))
        shortlist = coder._last_scan.shortlist
        assert np.all(np.diff(shortlist) > 0) and np.all(coder._last_scan.scores[shortlist] <= coder._last_scan.cutoff)
    # the smooth stretches were served by the shortlist, the jumps were not
    assert len(readings) - 6 <= coder.selections_shortlisted < len(readings) - 1
    # and the shortlist is a small part of the prototypes
    assert coder._last_scan.shortlist.size < coder.n_prototypes // 4


def test_a_shortlist_that_cannot_prove_the_choice_falls_back_to_every_score():
    # A cutoff far too low: the shortlist holds fewer than n_active prototypes, or its
    # threshold lies above the cutoff; the choice is then made from every score.
    coder = SelectiveKanervaCoder(20, 4000, 30, seed=5)
    observations = np.random.default_rng(2).random((12, 20))
    coder.encode(observations[0])
    for observation in observations[1:]:
        scan = coder._last_scan
        coder._last_scan = scan._replace(largest=scan.largest - 1e3, shift=0.0)  # a guess far too low
        np.testing.assert_array_equal(coder.encode(observation), reference_nearest(coder, observation))
    assert coder.selections_shortlisted == 0


def test_coders_of_one_draw_share_their_prototypes_and_a_changed_one_gets_its_own():
    """Every device of a profile has the same draw: one read-only copy serves them all (at 300
    devices of the default engine, 1 GB less per worker), and changing one coder's prototypes
    leaves the others' as they were."""
    a, b = SelectiveKanervaCoder(12, 3000, 20, seed=4), SelectiveKanervaCoder(12, 3000, 20, seed=4)
    other = SelectiveKanervaCoder(12, 3000, 20, seed=5)
    assert a.prototypes is b.prototypes and a._quantisation()[0] is b._quantisation()[0]
    assert other.prototypes is not a.prototypes
    assert np.array_equal(a.prototypes, np.random.default_rng(4).random((3000, 12)))
    with pytest.raises(ValueError, match="read-only"):
        a.prototypes[0, 0] = 0.5
    x = np.random.default_rng(1).random(12)
    before = b.encode(x)
    for copied in (copy.deepcopy(a), pickle.loads(pickle.dumps(a))):  # a copied monitor's coder
        assert copied._layout is a._layout and np.array_equal(copied.encode(x), before)
    assert copy.deepcopy(a).prototypes is a.prototypes
    a.prototypes = a.prototypes.copy()
    a.prototypes[before[0]] = 1.0 - a.prototypes[before[0]]  # far from x now
    a._derive()
    assert a._half_squared_norms is not b._half_squared_norms
    assert before[0] not in a.encode(x) and np.array_equal(b.encode(x), before)
    np.testing.assert_array_equal(a.encode(x), reference_nearest(a, x))
