"""The SAC policy's action distribution: a tanh-squashed Gaussian, rescaled to the action box.

Read :func:`squashed_gaussian_forward`, then :func:`squashed_gaussian_backward` (its
gradient, with the noise held fixed: the reparameterisation trick), then
:func:`squashed_gaussian_log_prob` (the same density for a given action, for checks).

    log_std = lo + (hi - lo) (tanh(raw) + 1) / 2       smooth bound, (lo, hi) = (-5, 2)
    u = mu + sigma eps,  eps ~ N(0, 1)                  sigma = exp(log_std)
    a = tanh(u),  action = low + (a + 1) scale          scale = (high - low) / 2
    log p(action) = sum_A [log N(u; mu, sigma) - log(1 - tanh(u)^2) - log scale]

The change-of-variables term is computed stably as ``log(1 - tanh(u)^2) = 2 (log 2 - u -
softplus(-2u))`` (the SAC paper's Appendix C, arXiv:1812.05905; Spinning Up), from the
pre-squash ``u``, never from ``atanh(a)``. ``logp`` is the density of the *rescaled* action,
so it includes ``-sum(log scale)``: the true density of what the environment receives
(``docs/sac-conventions.md``). The bound on the log-std is CleanRL's: smooth, so it keeps a
gradient everywhere, unlike a clamp.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

LOG2 = math.log(2.0)


def softplus(x: np.ndarray) -> np.ndarray:
    """log(1 + exp(x)) without overflow."""
    return np.logaddexp(0.0, x)


def squash_correction(u: np.ndarray) -> np.ndarray:
    """log(1 - tanh(u)^2) computed stably as 2 (log 2 - u - softplus(-2u)); elementwise."""
    return 2.0 * (LOG2 - u - softplus(-2.0 * u))


def squash_correction_naive(u: np.ndarray) -> np.ndarray:
    """log(1 - tanh(u)^2) as written; loses precision as |u| grows, then is -inf where tanh(u)
    rounds to +-1: past |u| ~ 9 in float32, ~ 19 in float64 (tutorial 02 plots it)."""
    return np.log(1.0 - np.tanh(u) ** 2)


class SquashCache(NamedTuple):
    u: np.ndarray  # (..., A) pre-squash sample mu + sigma * eps
    a: np.ndarray  # (..., A) tanh(u), in (-1, 1)
    sigma: np.ndarray  # (..., A) exp(log_std)
    eps: np.ndarray  # (..., A) the standard-normal noise
    dlogstd_draw: np.ndarray  # (..., A) d log_std / d raw of the smooth bound
    scale: np.ndarray  # (A,) (high - low) / 2


def bounded_log_std(raw: np.ndarray, log_std_min: float, log_std_max: float):
    """Smoothly map raw network outputs to [log_std_min, log_std_max]; returns (log_std, d/draw)."""
    t = np.tanh(raw)
    half = 0.5 * (log_std_max - log_std_min)
    return log_std_min + half * (t + 1.0), half * (1.0 - t * t)


def squashed_gaussian_forward(mu, log_std_raw, eps, low, high, log_std_min=-5.0,
                              log_std_max=2.0):
    """Reparameterised sample of the tanh-squashed, rescaled Gaussian and its log-density.

    Args:
        mu, log_std_raw: (..., A) network outputs (the log-std before its smooth bound).
        eps: (..., A) standard-normal noise (zeros give the deterministic action tanh(mu)).
        low, high: (A,) bounds of the action box.
    Returns:
        action: (..., A) in [low, high].
        logp: (...,) log-density of ``action`` (summed over A, includes -sum log scale).
        cache: SquashCache.
    """
    log_std, dlogstd_draw = bounded_log_std(log_std_raw, log_std_min, log_std_max)
    sigma = np.exp(log_std)
    u = mu + sigma * eps
    a = np.tanh(u)
    low = np.asarray(low, dtype=mu.dtype)
    scale = (np.asarray(high, dtype=mu.dtype) - low) / 2
    action = low + (a + 1.0) * scale
    # log N(u; mu, sigma) - log|d action/du| = Gaussian - log(1 - tanh^2) - log scale (SAC App. C)
    logp_gauss = -0.5 * eps * eps - log_std - 0.5 * math.log(2 * math.pi)
    logp = np.sum(logp_gauss - squash_correction(u) - np.log(scale), axis=-1)
    return action, logp, SquashCache(u, a, sigma, eps, dlogstd_draw, scale)


def squashed_gaussian_backward(d_action, d_logp, cache: SquashCache):
    """Gradients through sample, squash and log-prob (eps held fixed: reparameterisation).

    Args:
        d_action: (..., A) dL/d action (env units).  d_logp: (...,) dL/d logp.
    Returns:
        d_mu, d_log_std_raw: (..., A).
    """
    u, a, sigma, eps, dlogstd_draw, scale = cache
    d_logp = d_logp[..., None]
    # d action/du = scale (1 - a^2);  d logp/du = -d/du log(1 - tanh^2 u) = 2 tanh(u)
    d_u = d_action * scale * (1.0 - a * a) + d_logp * 2.0 * a
    d_mu = d_u
    d_log_std = d_u * sigma * eps - d_logp  # u depends on log_std via sigma; logp has -log_std
    return d_mu, d_log_std * dlogstd_draw


def squashed_gaussian_log_prob(action, mu, log_std_raw, low, high, log_std_min=-5.0,
                               log_std_max=2.0):
    """Log-density of a given in-box action (inverts the squash; for checks, not training)."""
    log_std, _ = bounded_log_std(log_std_raw, log_std_min, log_std_max)
    low = np.asarray(low, dtype=float)
    scale = (np.asarray(high, dtype=float) - low) / 2
    a = (action - low) / scale - 1.0
    u = np.arctanh(a)
    eps = (u - mu) / np.exp(log_std)
    logp_gauss = -0.5 * eps * eps - log_std - 0.5 * math.log(2 * math.pi)
    return np.sum(logp_gauss - squash_correction(u) - np.log(scale), axis=-1)
