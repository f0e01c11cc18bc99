"""Evaluation of GVF predictions against the true discounted returns of a finite stream.

Index convention
----------------
``cumulants[t]`` is the cumulant observed with state ``S_t`` (for the paper's Horde: the
reading of sensor *i* at step *t*). The prediction made at ``S_t`` (before the update of
the transition ``S_t -> S_{t+1}``, whose cumulant is ``C_{t+1} = cumulants[t+1]``)
estimates

    G_t = C_{t+1} + γ C_{t+2} + γ² C_{t+3} + ... = C_{t+1} + γ G_{t+1},

computed backward over the finite stream of ``n`` steps with ``G_{n-1} = 0``: the
returns are truncated at the end of the stream, so the last few ``1 / (1 - γ)`` steps
under-count the future and the last step has none (its return is exactly 0).

Errors
------
* :func:`paper_rmse`: the paper's RMSE per step, each error divided by ``|G_t^(i)|``
  exactly as printed. It explodes where a return is near zero. Only exact zeros are
  guarded: a sensor whose return is exactly 0 at step *t* is left out of that step's
  mean (a step where all are 0 gives NaN).
* :func:`normalised_rmse`: each error divided by that sensor's return standard
  deviation over the stream; sensors with constant returns are left out.

References
----------
Günther et al. (2020), Frontiers in Robotics and AI 7:34, Section 3, Eq. (1).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = [
    "discounted_returns",
    "relative_errors",
    "paper_rmse",
    "return_scale",
    "normalised_errors",
    "normalised_rmse",
    "rms_per_step",
    "per_period",
]


def discounted_returns(cumulants: np.ndarray, gamma: float) -> np.ndarray:
    """True discounted returns ``G_t = C_{t+1} + γ G_{t+1}``, backward, ``G_{n-1} = 0``.

    Parameters
    ----------
    cumulants
        ``(n_steps,)`` or ``(n_steps, n_gvfs)``; row *t* is observed with ``S_t``.
    gamma
        Discount rate in ``[0, 1)``.

    Returns
    -------
    numpy.ndarray
        Same shape as ``cumulants``.

    Examples
    --------
    >>> discounted_returns(np.array([5.0, 1.0, 2.0, 4.0]), 0.5).tolist()
    [3.0, 4.0, 4.0, 0.0]
    """
    cumulants = np.asarray(cumulants, dtype=np.float64)
    returns = np.zeros_like(cumulants)
    following = np.zeros_like(cumulants[0])
    for t in range(cumulants.shape[0] - 2, -1, -1):
        following = cumulants[t + 1] + gamma * following
        returns[t] = following
    return returns


def relative_errors(returns: np.ndarray, predictions: np.ndarray) -> np.ndarray:
    """``(G - V) / |G|`` elementwise, NaN where ``G`` is exactly 0 (the paper's normalisation)."""
    returns = np.asarray(returns, dtype=np.float64)
    errors = returns - np.asarray(predictions, dtype=np.float64)
    magnitude = np.abs(returns)
    return np.divide(errors, magnitude, out=np.full_like(errors, np.nan), where=magnitude != 0)


def rms_per_step(errors: np.ndarray) -> np.ndarray:
    """Root mean square over the last axis (the GVFs), ignoring NaN terms (NaN where all are).

    Examples
    --------
    >>> rms_per_step(np.array([[3.0, np.nan], [np.nan, np.nan]])).tolist()
    [3.0, nan]
    """
    squared = np.square(errors)
    counts = np.sum(~np.isnan(squared), axis=-1)
    total = np.nansum(squared, axis=-1)
    return np.sqrt(np.divide(total, counts, out=np.full(total.shape, np.nan), where=counts > 0))


def paper_rmse(returns: np.ndarray, predictions: np.ndarray) -> np.ndarray:
    """The paper's RMSE per step: ``sqrt(mean_i ((G_t^i - V_t^i) / |G_t^i|)²)``.

    Parameters
    ----------
    returns, predictions
        ``(n_steps, n_gvfs)``.

    Returns
    -------
    numpy.ndarray
        ``(n_steps,)``; terms with ``G_t^i == 0`` exactly are left out of the mean.

    Examples
    --------
    >>> paper_rmse(np.array([[2.0, -4.0], [0.0, 1.0]]), np.array([[1.0, -2.0], [3.0, 1.0]])).tolist()
    [0.5, 0.0]
    """
    return rms_per_step(relative_errors(returns, predictions))


def return_scale(returns: np.ndarray) -> np.ndarray:
    """Each GVF's return standard deviation over the stream (population, ``ddof=0``)."""
    return np.asarray(returns, dtype=np.float64).std(axis=0)


def normalised_errors(returns: np.ndarray, predictions: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """``(G - V) / scale`` elementwise, ``scale`` default :func:`return_scale`; NaN where scale is 0."""
    returns = np.asarray(returns, dtype=np.float64)
    scale = return_scale(returns) if scale is None else np.asarray(scale, dtype=np.float64)
    errors = returns - np.asarray(predictions, dtype=np.float64)
    scale = np.broadcast_to(scale, errors.shape)
    return np.divide(errors, scale, out=np.full_like(errors, np.nan), where=scale > 0)


def normalised_rmse(returns: np.ndarray, predictions: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """A well-behaved RMSE per step: each error divided by its GVF's return std over the stream.

    Parameters
    ----------
    returns, predictions
        ``(n_steps, n_gvfs)``.
    scale
        Per-GVF divisor; default the return standard deviation of ``returns``. GVFs with
        a zero scale (constant returns) are left out.

    Examples
    --------
    >>> G = np.array([[1.0, 10.0], [3.0, 30.0]])
    >>> normalised_rmse(G, G + np.array([1.0, 10.0])).tolist()
    [1.0, 1.0]
    """
    return rms_per_step(normalised_errors(returns, predictions, scale))


def per_period(per_step_errors: np.ndarray, periods: Sequence) -> dict[str, float | np.ndarray]:
    """Mean of per-step errors over each period (NaN steps ignored), keyed by period name.

    Parameters
    ----------
    per_step_errors
        ``(n_steps,)`` (gives floats) or ``(n_steps, k)`` (gives arrays of length k).
    periods
        Objects with ``name``, ``start`` and ``stop`` (e.g. :class:`engine.datasets.Period`).

    Examples
    --------
    >>> from engine.datasets import Period
    >>> per_period(np.array([1.0, 3.0, 10.0]), [Period("a", 0, 2), Period("b", 2, 3)])
    {'a': 2.0, 'b': 10.0}
    """
    errors = np.asarray(per_step_errors, dtype=np.float64)
    means = {}
    for period in periods:
        block = errors[period.start : period.stop]
        valid = np.sum(~np.isnan(block), axis=0)
        total = np.nansum(block, axis=0)
        mean = np.divide(total, valid, out=np.full(np.shape(total), np.nan), where=valid > 0)
        means[period.name] = float(mean) if np.ndim(mean) == 0 else mean
    return means
