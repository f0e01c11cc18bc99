"""Tests of returns and error measures."""

import numpy as np
import pytest

from engine.datasets import Period
from engine.evaluation import discounted_returns, normalised_rmse, paper_rmse, per_period


def brute_force_returns(cumulants, gamma):
    n = len(cumulants)
    returns = np.zeros_like(cumulants)
    for t in range(n):
        for k in range(n - t - 1):
            returns[t] += gamma**k * cumulants[t + k + 1]
    return returns


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9])
def test_returns_match_a_forward_sum(gamma):
    cumulants = np.random.default_rng(1).normal(size=(60, 3))
    assert np.allclose(discounted_returns(cumulants, gamma), brute_force_returns(cumulants, gamma))


def test_returns_of_a_constant_approach_c_over_one_minus_gamma_and_truncate_at_the_end():
    returns = discounted_returns(np.full(500, 2.0), 0.9)
    assert abs(returns[0] - 20.0) < 1e-9
    assert returns[-1] == 0.0 and returns[-2] == 2.0


def test_paper_rmse_divides_each_error_by_the_return():
    returns = np.array([[1.0, 100.0], [-2.0, 4.0]])
    predictions = np.array([[0.0, 100.0], [-1.0, 2.0]])
    expected = [np.sqrt((1.0 + 0.0) / 2), np.sqrt((0.25 + 0.25) / 2)]
    assert np.allclose(paper_rmse(returns, predictions), expected)


def test_paper_rmse_leaves_out_exact_zero_returns_only():
    returns = np.array([[0.0, 2.0], [1e-12, 2.0], [0.0, 0.0]])
    predictions = np.array([[5.0, 1.0], [1.0, 2.0], [1.0, 1.0]])
    out = paper_rmse(returns, predictions)
    assert out[0] == pytest.approx(0.5)
    assert out[1] > 1e11  # a near-zero return explodes, as in the paper
    assert np.isnan(out[2])


def test_normalised_rmse_is_scale_free():
    rng = np.random.default_rng(2)
    returns = rng.normal(size=(200, 2))
    predictions = returns + rng.normal(scale=0.1, size=(200, 2))
    scaled = np.array([1.0, 1000.0])
    assert np.allclose(normalised_rmse(returns, predictions), normalised_rmse(returns * scaled, predictions * scaled))


def test_normalised_rmse_ignores_constant_returns():
    returns = np.column_stack([np.arange(4.0), np.ones(4)])
    out = normalised_rmse(returns, returns + [returns[:, 0].std(), 5.0])
    assert np.allclose(out, 1.0)


def test_per_period_means_ignore_nan():
    errors = np.array([1.0, np.nan, 3.0, 4.0, 6.0])
    means = per_period(errors, [Period("a", 0, 3), Period("b", 3, 5)])
    assert means == {"a": 2.0, "b": 5.0}
    per_sensor = per_period(np.column_stack([errors, 2 * errors]), [Period("a", 0, 3)])
    assert per_sensor["a"].tolist() == [2.0, 4.0]
