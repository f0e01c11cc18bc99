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
