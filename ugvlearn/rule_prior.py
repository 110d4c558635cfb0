"""A hand-written rule as the policy's prior: where the actor outputs zero, the agent drives
the rule, and RL learns what to add (issue 32's "the rule as a prior").

The rule reads the verdict channel ``o_verdict`` (``ugvlearn.env``), the last channel of the
observation: K bands, band k the rows ``[k S // K, (k + 1) S // K)``, all +1 where the plan at
the k-th verdict level is safe, all -1 where not. ``replan`` (``ugvlearn.rules``) is "the
fastest level whose band reads +1, else the slowest candidate", so it is a table of K + 1
actions, one per outcome (``rules.prior_table``; ``probe-2.5`` is one too). The actor's
Gaussian mean is offset by it, before the squash:

    k(o)  = the first band of o that reads +1 (K where none does)
    mu(o) = actor(o)_mu + atanh(table[k(o)])                       (T, B, A)

so that an actor whose mean output is zero drives the table's action, deterministically. The
offset is a constant of o: the actor's backward pass and Eq. 4's density are unchanged. It is
residual policy learning (Silver et al. 2018, arXiv:1812.06298) with the residual added before
the tanh rather than after it, so the action stays inside the box.

A prior that only sets the start is soon forgotten: the critic tells fast from slow on a clear
way by a few hundredths, and an actor following its noise drifts from the rule everywhere at
once. :func:`penalty` keeps a pull toward the rule in Eq. 4, as behaviour cloning's term keeps
TD3+BC's actor near its data (Fujimoto and Gu 2021, arXiv:2106.06860), here on the residual:

    J_pi <- J_pi + lambda mean_w |actor(o)_mu|^2                   (SACConfig.prior_weight)

so RL leaves the rule only where the critic's gain outweighs lambda times the squared step.

A pull is two-sided: it holds the policy back from driving slower than the rule as much as
from driving faster. A ceiling (in :func:`pull`) prices only the step up, past a second table of
the same outcomes (``SACConfig.ceiling_table``, e.g. ``replan``'s: the fastest level that reads
safe), an entry of 1 meaning no ceiling:

    c(o)  = atanh(ceiling[k(o)])
    J_pi <- J_pi + lambda_c mean_w |max(0, mu(o) - c(o))|^2         (SACConfig.ceiling_weight)

so the policy may slow down wherever the critic asks, and speeds up past a verdict only where
the critic's gain outweighs lambda_c times the squared overshoot.
"""

from __future__ import annotations

import numpy as np

LIMIT = 0.97
"""Largest |entry| of a table: atanh(0.97) = 2.09 is finite, and tanh of it is the action 1.5 %
of the box from its end."""


def check_table(table, obs_shape, action_dim: int, dtype=np.float64,
                name: str = "prior_table") -> np.ndarray:
    """The table as a (K + 1, A) array of ``dtype``, or (0, A) for no prior. A table that is not
    (K + 1, A), holds NaN or leaves [-1, 1], or an observation without bands to read (not
    (C, S, S) with S >= K), raises ``ValueError`` naming the field ``name``."""
    t = np.asarray(table, dtype=float)
    if t.size == 0:
        return np.zeros((0, action_dim), dtype)
    if t.ndim != 2 or t.shape[1] != action_dim or len(t) < 2:
        raise ValueError(f"{name} must be (K + 1, {action_dim}) with K >= 1; received "
                         f"shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.abs(t) > 1.0):
        raise ValueError(f"{name} entries must be finite actions in [-1, 1]; received {t}")
    if len(obs_shape) != 3 or obs_shape[1] < len(t) - 1:
        raise ValueError(f"a prior reads {len(t) - 1} bands of the last channel of (C, S, S) "
                         f"observations; received observations of shape {tuple(obs_shape)}")
    return t.astype(dtype)


def check_prior(cfg, obs_shape, action_dim: int, dtype):
    """A ``SACConfig``'s prior, checked (:func:`check_table`, :func:`check_weight`): (prior
    table (K + 1, A), lambda, ceiling table (K' + 1, A), lambda_c), each table (0, A) if none."""
    table = check_table(cfg.prior_table, obs_shape, action_dim, dtype)
    ceiling = check_table(cfg.ceiling_table, obs_shape, action_dim, dtype, "ceiling_table")
    return (table, check_weight(cfg.prior_weight, table, "prior_weight"), ceiling,
            check_weight(cfg.ceiling_weight, ceiling, "ceiling_weight"))


def check_weight(lam, table: np.ndarray, name: str) -> float:
    """A penalty's lambda as a float: NaN, negative, or nonzero without its table to pull
    toward (an empty ``table``) raises ``ValueError`` naming the field ``name``."""
    lam = float(lam)
    if not np.isfinite(lam) or lam < 0:
        raise ValueError(f"{name} must be finite and >= 0; received {lam}")
    if lam > 0 and len(table) == 0:
        raise ValueError(f"{name} {lam} has no table to pull toward")
    return lam


def first_safe_band(obs, K: int) -> np.ndarray:
    """k(o) of every observation: obs (..., C, S, S) -> (...) int in [0, K]."""
    S = obs.shape[-2]
    bands = obs[..., -1, np.arange(K) * S // K, 0] > 0          # (..., K): each band's first row
    return np.where(bands.any(axis=-1), bands.argmax(axis=-1), K)


def mean_offset(obs, table: np.ndarray):
    """atanh(table[k(o)]): obs (..., C, S, S) -> (..., A) in the table's dtype; 0.0 without
    a prior (an empty table)."""
    if len(table) == 0:
        return 0.0
    u = np.clip(table[first_safe_band(obs, len(table) - 1)], -LIMIT, LIMIT)
    return np.arctanh(u)


def ceiling_offset(obs, ceiling: np.ndarray):
    """c(o) = atanh(ceiling[k(o)]), +inf where the entry is 1: obs (..., C, S, S) -> (..., A)."""
    u = ceiling[first_safe_band(obs, len(ceiling) - 1)]
    with np.errstate(divide="ignore"):
        return np.where(u >= 1.0, np.inf, np.arctanh(np.clip(u, -LIMIT, LIMIT)))


def pull(residual, mu, obs, ceiling: np.ndarray, lam: float, lam_c: float, mask):
    """The prior's penalties in Eq. 4, the pull on the residual r and the ceiling on the mean mu,
    and their gradient w.r.t. mu: r and mu (T, B, A), obs (T, B, C, S, S), the checked ceiling
    table, mask (T, B). Returns (loss, dloss/dmu (T, B, A)); d mu / d r = 1, as the offset is a
    constant of o."""
    loss, d_mu = penalty(residual, lam, mask)
    if len(ceiling):
        over = np.maximum(mu - ceiling_offset(obs, ceiling), 0.0)
        loss_c, d_over = penalty(over, lam_c, mask)
        loss, d_mu = loss + loss_c, d_mu + d_over   # d over / d mu = 1 where over > 0, else 0
    return loss, d_mu


def penalty(residual, weight: float, mask):
    """lambda mean_w |r|^2 over the trained steps, and its gradient: residual r (T, B, A),
    mask (T, B). Returns (loss, dloss/dr (T, B, A))."""
    n = max(float(mask.sum()), 1.0)
    w = weight * np.asarray(mask, dtype=residual.dtype)[..., None] / n
    return float(np.sum(w * residual * residual)), 2.0 * w * residual
