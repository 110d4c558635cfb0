"""Soft Actor-Critic (Haarnoja et al. 2018) with recurrent (GRU) actor and twin critics.

One fixed layout, top to bottom (Spinning Up's): the squashed Gaussian policy head -> the
losses as module-level functions -> polyak -> replay buffers -> networks -> the agent
(``update`` = one gradient step of the critics, the actor and the temperature, then polyak)
-> a generic Gymnasium training loop -> checkpoints. Equations are cited by number: Eq. 3-5
are ``paper.txt``'s (critic, actor, temperature losses); "the SAC paper" is Haarnoja et al.,
"Soft Actor-Critic Algorithms and Applications" (2018, arXiv:1812.05905).

Conventions (the choices where the paper and the libraries differ; see
``notes/sac-conventions.md``):

* **Policy.** Tanh-squashed Gaussian, SB3 / Spinning Up style (skrl samples a clipped Gaussian
  instead): ``u = mu + sigma * eps``, ``a = tanh(u)``, ``action = low + (a + 1) * scale`` with
  ``scale = (high - low) / 2``. The log-std is *smoothly* bounded,
  ``log_std = lo + (hi - lo) * (tanh(raw) + 1) / 2`` with (lo, hi) = (-5, 2) by default
  (CleanRL's bound; it keeps a gradient everywhere, unlike a clamp). ``logp`` is the log-density
  of the *rescaled* action, so it includes ``-sum(log scale)`` (CleanRL #524 discusses both
  readings; ours is the true density of what the environment receives, checked numerically in
  the tests). The stable change-of-variables term is ``log(1 - tanh(u)^2) =
  2 (log 2 - u - softplus(-2u))`` (the SAC paper's Appendix C; Spinning Up), computed from the
  pre-squash ``u``, never from ``atanh(a)``.
* **Critic target** (Eq. 3): ``backup = r + gamma (1 - terminated) (min_j Q'_j(o', a') - alpha
  logp(a'|o'))``, masked by ``terminated`` only: a time-limit truncation bootstraps.
* **Critic loss** (Eq. 3): ``sum_i mean 1/2 (Q_i - backup)^2`` (the paper's 1/2, summed over
  the two critics).
* **Actor loss** (Eq. 4, negated to minimise): ``mean(alpha logp_pi - min_j Q_j(o, a_pi))``.
* **Temperature loss** (Eq. 5): on ``log alpha`` by default, ``-log(alpha) mean(logp_pi + H)``
  (skrl / SB3; Adam steps log alpha, so alpha stays positive), or literally Eq. 5
  ``-alpha mean(logp_pi + H)`` with ``alpha_loss="alpha"``; either way the parameter stepped is
  ``log alpha`` and alpha falls when the entropy ``-logp`` is above the target ``H``.
* **"Target entropy 0.2"** (Table 4): SPEC.md reads it as skrl's *initial* alpha, 0.2, with the
  usual target ``-dim(A)``; that is ``entropy_reading="alpha0"``, what the ``paper`` preset
  uses. ``entropy_reading="target"`` takes it literally: ``H = +0.2``, alpha0 = 0.2 too.
* **One update** computes all three losses from the same parameters (as in the original
  softlearning code), then applies Algorithm 1's steps 16-19 in order: critics, actor,
  temperature, polyak. The actor's loss flows through the (pre-step) critics' action input.
* **Recurrent critics** have their own GRU, as the paper says; their GRU reads the observations
  and the action joins *after* the GRU: ``Q(o_<=t, a) = head([h_t, a])``. Then the critic can be
  evaluated at the replayed action, at the policy's action and (target critic) at the next
  action from the same hidden states -- exact, where feeding the action into the GRU (skrl)
  would put sampled actions into the whole history.
* **Sequences** start from a zero hidden state with a burn-in prefix (R2D2's burn-in, not its
  stored state): a window holds ``burn_in + seq_len`` transitions plus one observation; the
  burn-in steps warm the GRUs up and are masked out of every loss. Nothing is stored per step
  for the hidden state (memory), and actor and critics are treated alike (their GRU sizes may
  differ). Inside a window the hidden state is zeroed at every episode start.
* Arrays are time-major: ``(T, B, ...)``; a feed-forward batch is a window of two steps
  (obs, next obs), so one ``update`` serves both kinds of agent.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ugvlearn import nn

LOG2 = math.log(2.0)

# ============================================================================ squashed Gaussian


def softplus(x: np.ndarray) -> np.ndarray:
    """log(1 + exp(x)) without overflow."""
    return np.logaddexp(0.0, x)


def squash_correction(u: np.ndarray) -> np.ndarray:
    """log(1 - tanh(u)^2) computed stably as 2 (log 2 - u - softplus(-2u)); elementwise."""
    return 2.0 * (LOG2 - u - softplus(-2.0 * u))


def squash_correction_naive(u: np.ndarray) -> np.ndarray:
    """log(1 - tanh(u)^2) as written; loses precision (then -inf) for |u| beyond ~9 in float64."""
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


def gaussian_log_prob(action, mu, log_std_raw, low, high, log_std_min=-5.0, log_std_max=2.0):
    """Log-density of a given in-box action (inverts the squash; for checks, not training)."""
    log_std, _ = bounded_log_std(log_std_raw, log_std_min, log_std_max)
    low = np.asarray(low, dtype=float)
    scale = (np.asarray(high, dtype=float) - low) / 2
    a = (action - low) / scale - 1.0
    u = np.arctanh(a)
    eps = (u - mu) / np.exp(log_std)
    logp_gauss = -0.5 * eps * eps - log_std - 0.5 * math.log(2 * math.pi)
    return np.sum(logp_gauss - squash_correction(u) - np.log(scale), axis=-1)


# ============================================================================ losses


def _weights(x: np.ndarray, weight) -> np.ndarray:
    if weight is None:
        return np.ones_like(x)
    weight = np.asarray(weight, dtype=x.dtype)
    if weight.shape != x.shape:
        raise ValueError(f"weight shape {weight.shape} != value shape {x.shape}")
    return weight


def _same_shape(**arrays) -> None:
    """Refuse (B, 1) vs (B,) style broadcasting, which silently gives a B x B loss."""
    shapes = {k: np.shape(v) for k, v in arrays.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"shapes must be equal, received {shapes}")


def critic_backup(reward, terminated, q1_targ, q2_targ, logp_a2, alpha, gamma):
    """The soft Bellman target of Eq. 3, held constant in the critic loss.

    backup = r + gamma * (1 - terminated) * (min(Q'1, Q'2)(o', a') - alpha * logp(a'|o'))

    Only ``terminated`` stops bootstrapping; a time-limit truncation bootstraps.
    All arrays share one shape, e.g. (T, B); returns that shape.
    """
    _same_shape(reward=reward, terminated=terminated, q1_targ=q1_targ, q2_targ=q2_targ,
                logp_a2=logp_a2)
    q_pi_targ = np.minimum(q1_targ, q2_targ)
    not_done = 1.0 - np.asarray(terminated, dtype=q_pi_targ.dtype)
    return reward + gamma * not_done * (q_pi_targ - alpha * logp_a2)


def critic_loss(q1, q2, backup, weight=None):
    """Eq. 3 for both critics: J_Q = sum_i mean_w 1/2 (Q_i(o, u) - backup)^2.

    ``weight`` (same shape, e.g. the mask of trained steps) weights the mean.
    Returns (loss, dJ/dq1, dJ/dq2).
    """
    _same_shape(q1=q1, q2=q2, backup=backup)
    w = _weights(q1, weight)
    n = max(float(w.sum()), 1.0)
    e1, e2 = q1 - backup, q2 - backup
    loss = 0.5 * float(np.sum(w * e1 * e1) + np.sum(w * e2 * e2)) / n
    return loss, w * e1 / n, w * e2 / n


def actor_loss(logp_pi, q1_pi, q2_pi, alpha, weight=None):
    """Eq. 4 (negated, to minimise): J_pi = mean_w(alpha * logp_pi - min(Q1, Q2)(o, a_pi)).

    Returns (loss, dJ/dlogp_pi, dJ/dq1_pi, dJ/dq2_pi); the min sends its gradient to the
    smaller critic (to Q1 on a tie).
    """
    _same_shape(logp_pi=logp_pi, q1_pi=q1_pi, q2_pi=q2_pi)
    w = _weights(logp_pi, weight)
    n = max(float(w.sum()), 1.0)
    q_pi = np.minimum(q1_pi, q2_pi)
    loss = float(np.sum(w * (alpha * logp_pi - q_pi))) / n
    first = q1_pi <= q2_pi
    return loss, alpha * w / n, -w * first / n, -w * (~first) / n


def temperature_loss(log_alpha: float, logp_pi, target_entropy: float, weight=None,
                     on: str = "log_alpha"):
    """Eq. 5 with logp_pi held constant; returns (loss, dJ/dlog_alpha).

    on="log_alpha": J = -log(alpha) * mean_w(logp_pi + H)   (skrl / SB3)
    on="alpha":     J = -alpha * mean_w(logp_pi + H)        (Eq. 5 as printed; the SAC paper's)
    Both step log alpha; both lower alpha when the entropy -logp_pi exceeds the target H.
    """
    w = _weights(logp_pi, weight)
    n = max(float(w.sum()), 1.0)
    gap = float(np.sum(w * (logp_pi + target_entropy))) / n  # = H - entropy estimate
    if on == "log_alpha":
        return -log_alpha * gap, -gap
    if on == "alpha":
        alpha = math.exp(log_alpha)
        return -alpha * gap, -alpha * gap
    raise ValueError(f"on must be 'log_alpha' or 'alpha', received {on!r}")


def polyak_update(target: dict, online: dict, tau: float) -> None:
    """target <- tau * online + (1 - tau) * target, in place (Algorithm 1 step 19)."""
    if set(target) != set(online):
        raise ValueError("polyak_update: target and online params have different keys")
    for k, t in target.items():
        t *= 1.0 - tau
        t += tau * online[k]


# ============================================================================ replay


class ReplayBuffer:
    """Flat replay of transitions, storing every observation once.

    Storage is a stream of observation *slots*: slot i holds ``obs[i]`` and, if
    ``valid[i]``, the transition taken from it (``action, reward, terminated, truncated``);
    its next observation is ``obs[i + 1]``. When an episode ends its final observation gets a
    slot of its own with ``valid=False`` (no action from it), and the next episode begins in
    the slot after (``start=True``). The slot at the write head holds the latest observation
    and is never valid, so a transition never joins data either side of the write position.
    Memory: one observation per step (+1 per episode), in ``obs_dtype`` (e.g. int8 for the
    {-1, 0, 1} rover observations; ``add`` refuses values the dtype cannot hold exactly).

    Args:
        capacity: number of slots (about the number of steps kept).
        obs_shape: shape of one observation.  action_dim: size of the action vector.
        obs_dtype: storage dtype of observations.  rng: for sampling.
        check_exact: verify on ``add`` that observations survive ``obs_dtype`` unchanged.
    """

    def __init__(self, capacity: int, obs_shape, action_dim: int, *, obs_dtype=np.float32,
                 rng: np.random.Generator, check_exact: bool = True):
        if capacity < 3:
            raise ValueError("capacity must be at least 3")
        self.capacity = capacity
        self.obs_shape = tuple(obs_shape)
        self.obs = np.zeros((capacity, *self.obs_shape), dtype=obs_dtype)
        self.action = np.zeros((capacity, action_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=bool)
        self.truncated = np.zeros(capacity, dtype=bool)
        self.valid = np.zeros(capacity, dtype=bool)  # slot holds a transition (has an action)
        self.start = np.zeros(capacity, dtype=bool)  # first observation of an episode
        self.episode = np.full(capacity, -1, dtype=np.int64)  # episode id of each slot
        self.time = np.full(capacity, -1, dtype=np.int64)  # global write counter of each slot
        self.rng = rng
        self.check_exact = check_exact
        self.head = -1  # slot holding the latest observation
        self.n_slots = 0  # slots written so far (<= capacity)
        self._writes = 0
        self._episodes = 0
        self._in_episode = False

    def state(self) -> tuple[dict, dict]:
        """Everything needed to continue exactly: (arrays, JSON-able scalars incl. the RNG)."""
        arrays, scalars = {}, {}
        for k, v in vars(self).items():
            if isinstance(v, np.ndarray):
                arrays[k] = v
            elif isinstance(v, np.random.Generator):
                scalars[k] = {"__rng__": v.bit_generator.state}
            elif isinstance(v, (bool, int, float, str, tuple)) or v is None:
                scalars[k] = list(v) if isinstance(v, tuple) else v
        return arrays, scalars

    def load_state(self, arrays: dict, scalars: dict) -> None:
        """Restore what :meth:`state` returned; a shape mismatch is a ``ValueError``."""
        for k, v in arrays.items():
            if getattr(self, k).shape != v.shape:
                raise ValueError(f"replay state: '{k}' has shape {v.shape}, the buffer "
                                 f"expects {getattr(self, k).shape} (a different config?)")
        for k, v in arrays.items():
            getattr(self, k)[...] = v
        for k, v in scalars.items():
            if isinstance(v, dict) and "__rng__" in v:
                getattr(self, k).bit_generator.state = v["__rng__"]
            else:
                setattr(self, k, tuple(v) if isinstance(getattr(self, k), tuple) else v)

    def __len__(self) -> int:
        """Number of valid transitions stored."""
        return int(self.valid.sum())

    def _check_obs(self, obs) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.shape != self.obs_shape:
            raise ValueError(f"observation shape {obs.shape} != buffer's {self.obs_shape}")
        stored = obs.astype(self.obs.dtype)
        if self.check_exact and stored.dtype != obs.dtype and not np.array_equal(stored, obs):
            raise ValueError(f"observation values are not exact in {self.obs.dtype}")
        return stored

    def _write_obs(self, obs: np.ndarray, start: bool) -> None:
        self.head = (self.head + 1) % self.capacity
        i = self.head
        self.obs[i] = obs
        self.valid[i] = False
        self.start[i] = start
        self.episode[i] = self._episodes
        self.time[i] = self._writes
        self.terminated[i] = self.truncated[i] = False
        self.reward[i] = 0.0
        self.action[i] = 0.0
        self._writes += 1
        self.n_slots = min(self.n_slots + 1, self.capacity)

    def add(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        """Store one transition (Gymnasium's step outputs). ``obs`` is written only at an
        episode start; inside an episode it is the previous call's ``next_obs``."""
        next_obs = self._check_obs(next_obs)  # both checked before anything is written
        if not self._in_episode:
            obs = self._check_obs(obs)
            self._episodes += 1
            self._write_obs(obs, start=True)
            self._in_episode = True
        i = self.head
        self.action[i] = action
        self.reward[i] = reward
        self.terminated[i] = terminated
        self.truncated[i] = truncated
        self._write_obs(next_obs, start=False)  # moves the head; slot i is now complete
        self.valid[i] = True
        if terminated or truncated:
            self._in_episode = False

    def _sample_valid(self, n: int) -> np.ndarray:
        """n uniform indices of valid transitions (rejection sampling over written slots)."""
        if len(self) == 0:
            raise ValueError("the buffer holds no transition yet")
        idx = self.rng.integers(0, self.n_slots, size=n)
        bad = ~self.valid[idx]
        while bad.any():
            idx[bad] = self.rng.integers(0, self.n_slots, size=int(bad.sum()))
            bad = ~self.valid[idx]
        return idx

    def sample(self, batch_size: int, dtype=np.float32) -> dict:
        """A batch of transitions as a two-step window (T = 1), the layout ``update`` takes.

        Returns a dict: obs (2, N, *obs_shape) (obs[0] = o, obs[1] = o'), action (1, N, A),
        reward (1, N), terminated (1, N), starts (2, N) bool, mask (1, N) and index (2, N).
        """
        idx = self._sample_valid(batch_size)
        return self._window(np.stack([idx, (idx + 1) % self.capacity]), 0, dtype)

    def _window(self, index: np.ndarray, burn_in: int, dtype) -> dict:
        """Gather a (W, B) array of slot indices into a batch dict."""
        T = index.shape[0] - 1
        tr = index[:-1]
        mask = self.valid[tr].astype(dtype)
        mask[:burn_in] = 0.0
        starts = self.start[index].copy()
        starts[0] = True  # every window starts from a zero hidden state
        return {"obs": self.obs[index].astype(dtype), "action": self.action[tr].astype(dtype),
                "reward": self.reward[tr].astype(dtype),
                "terminated": self.terminated[tr].astype(dtype), "starts": starts,
                "mask": mask.reshape(T, -1), "index": index}


class SequenceReplayBuffer(ReplayBuffer):
    """Replay of windows of consecutive steps, for recurrent agents (same storage).

    ``sample_sequences(B, seq_len, burn_in)`` draws B windows of ``W = burn_in + seq_len + 1``
    consecutive slots, uniformly among the windows that lie wholly in the written data in
    time order, i.e. that do not contain the write position (where the newest slot meets the
    oldest). A window may run across an episode boundary: the episode's final-observation slot
    is masked out (it has no action) and the next slot has ``starts=True``, so the GRUs zero
    their hidden state there. The first ``burn_in`` transitions are masked out too.
    """

    def sample_sequences(self, batch_size: int, seq_len: int, burn_in: int = 0,
                         dtype=np.float32) -> dict:
        """Returns the dict of :meth:`ReplayBuffer.sample` with T = burn_in + seq_len."""
        W = burn_in + seq_len + 1
        n_windows = self.n_slots - W + 1
        if n_windows < 1 or len(self) == 0:
            raise ValueError(f"the buffer holds {self.n_slots} slots, fewer than a window "
                             f"of {W}")
        oldest = 0 if self.n_slots < self.capacity else (self.head + 1) % self.capacity
        first = (oldest + self.rng.integers(0, n_windows, size=batch_size)) % self.capacity
        index = (first[None, :] + np.arange(W)[:, None]) % self.capacity
        return self._window(index, burn_in, dtype)


# ============================================================================ networks


class Critic(nn.Module):
    """Q(o_<=t, a) = head([body(o)_t, a]); body: encoder (+ fc + GRU for a recurrent critic).

    ``body`` is a ``RecurrentNet`` with an empty head (its output is the GRU state, the
    encoder's features, or the raw flat observation); ``head`` is a ``Sequential`` ending in one
    output. Params are ``"body.<...>"`` and ``"head.<...>"``.
    """

    def __init__(self, body: nn.RecurrentNet, head: nn.Sequential):
        self.body, self.head = body, head
        self.params = {**{f"body.{k}": v for k, v in body.params.items()},
                       **{f"head.{k}": v for k, v in head.params.items()}}
        self.grads = {**{f"body.{k}": v for k, v in body.grads.items()},
                      **{f"head.{k}": v for k, v in head.grads.items()}}

    def features(self, obs, starts=None, patches=None):
        """obs (T, B, *obs_shape) -> (features (T, B, F), cache); ``patches``: see
        ``nn.RecurrentNet.forward``."""
        f, _, cache = self.body.forward(obs, None, starts, patches=patches)
        return f, cache

    def q(self, feats, a_norm):
        """features (T, B, F), action in [-1, 1] (T, B, A) -> (q (T, B), cache)."""
        T, B, F = feats.shape
        x = np.concatenate([feats, a_norm], axis=-1).reshape(T * B, -1)
        q, cache = self.head.forward(x)
        return q.reshape(T, B), (cache, T, B, F)

    def backward_q(self, dq, cache, param_grads=True):
        """dq (T, B) -> (d features (T, B, F), d action (T, B, A))."""
        c, T, B, F = cache
        dx = self.head.backward(dq.reshape(T * B, 1), c, param_grads)
        dx = dx.reshape(T, B, -1)
        return dx[..., :F], dx[..., F:]

    def backward_features(self, dfeats, cache) -> None:
        if self.body.params:
            self.body.backward(np.ascontiguousarray(dfeats), cache)


def build_networks(obs_shape, action_dim: int, cfg: "SACConfig", rng: np.random.Generator):
    """Actor ``RecurrentNet`` (-> 2A: mean and raw log-std) and two ``Critic``s, per cfg
    (``cfg.plain_nn``: from ``nn``'s plain layers instead of the default ``nn_fast`` ones)."""
    dtype = np.dtype(cfg.dtype)
    A = action_dim
    fast = not cfg.plain_nn

    def trunk(out_dim, fc, hidden, head):
        if cfg.conv:
            return nn.conv_gru_net(tuple(obs_shape), out_dim, rng=rng, channels=cfg.channels,
                                   kernels=cfg.kernels, strides=cfg.strides,
                                   fc=fc, hidden=hidden, head=head, dtype=dtype, fast=fast)
        if len(obs_shape) != 1:
            raise ValueError(f"an MLP agent needs flat observations, received {obs_shape}; "
                             "set conv=True for images")
        return nn.mlp_net(obs_shape[0], out_dim, rng=rng, fc=fc, hidden=hidden, head=head,
                          dtype=dtype, fast=fast)

    actor = trunk(2 * A, cfg.fc, cfg.gru_hidden, cfg.head)
    critics = []
    for _ in range(2):
        if cfg.gru_hidden:  # recurrent: body = encoder + fc + GRU, head on [h, a]
            t = trunk(1, cfg.fc, cfg.gru_hidden, ())
            body = type(t)(t.encoder, t.pre, t.gru, nn.Sequential())  # plain or fast, as t
            n_in, widths = cfg.gru_hidden, cfg.head
        else:  # feed-forward: body = encoder only, every fc layer on [features, a]
            t = trunk(1, (), 0, ())
            body = type(t)(t.encoder, nn.Sequential(), None, nn.Sequential())
            n_in = t.head.layers[0].in_features
            widths = tuple(cfg.fc) + tuple(cfg.head)
        layers = []
        n_in += A
        for w in widths:
            layers += [nn.Linear(n_in, w, rng=rng, dtype=dtype), nn.ReLU()]
            n_in = w
        layers.append(nn.Linear(n_in, 1, rng=rng, dtype=dtype))
        critics.append(Critic(body, nn.Sequential(*layers)))
    return actor, critics[0], critics[1]


# ============================================================================ config


@dataclass
class SACConfig:
    """Hyper-parameters of the agent; saved beside every checkpoint (JSON)."""

    conv: bool = False
    """Use the paper's conv encoder (Table 3) on (C, 84, 84) observations."""
    channels: tuple = (32, 64, 64)
    """Output channels of the conv layers when ``conv`` (Table 3: 32, 64, 64)."""
    kernels: tuple = (8, 4, 3)
    """Kernel sizes of the conv layers (Table 3: 8, 4, 3)."""
    strides: tuple = (4, 2, 1)
    """Strides of the conv layers (Table 3: 4, 2, 1)."""
    fc: tuple = (256, 256)
    """Widths of the fully connected layers before the GRU (all of them without a GRU)."""
    gru_hidden: int = 0
    """GRU hidden size; 0 gives a feed-forward agent (flat replay)."""
    head: tuple = ()
    """Widths of the fully connected layers after the GRU."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate: target <- tau * online + (1 - tau) * target."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor (lambda_pi)."""
    critic_lr: float = 1e-3
    """Adam learning rate of each critic (lambda_Q)."""
    alpha_lr: float = 1e-3
    """Adam learning rate of log alpha (lambda_alpha)."""
    alpha0: float = 1.0
    """Initial temperature alpha."""
    target_entropy: float | None = None
    """Target entropy H of Eq. 5; None means -dim(A)."""
    alpha_loss: str = "log_alpha"
    """Temperature loss: 'log_alpha' (-log a (logp + H)) or 'alpha' (Eq. 5 as printed)."""
    learn_alpha: bool = True
    """Tune alpha by Eq. 5; False keeps alpha0."""
    log_std_min: float = -5.0
    """Lower bound of the policy's log-std (smooth tanh bound)."""
    log_std_max: float = 2.0
    """Upper bound of the policy's log-std."""
    max_grad_norm: float | None = None
    """Clip each network's global gradient norm to this (None: no clipping)."""
    batch_size: int = 256
    """Transitions per update (feed-forward) or sequences per update (recurrent)."""
    seq_len: int = 8
    """Trained steps per sequence (recurrent)."""
    burn_in: int = 0
    """Steps before each sequence that only warm the GRUs up (recurrent)."""
    buffer_size: int = 100_000
    """Replay capacity in steps."""
    obs_dtype: str = "float32"
    """Storage dtype of observations in replay ('int8' is exact for the rover's {-1, 0, 1})."""
    learning_starts: int = 1000
    """Environment steps with uniform random actions before the first update."""
    update_every: int = 1
    """Environment steps between rounds of updates."""
    updates_per_step: float = 1.0
    """Gradient steps per environment step (a round does update_every * this many)."""
    seed: int = 0
    """Seed of every random number (nets, exploration, replay sampling)."""
    dtype: str = "float32"
    """Network dtype ('float64' for gradient checks)."""
    plain_nn: bool = False
    """Build the networks from nn.py's plain layers (slower; what the tutorials step through)."""

    @property
    def recurrent(self) -> bool:
        return self.gru_hidden > 0

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    @classmethod
    def from_dict(cls, d: dict) -> "SACConfig":
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(f"unknown SACConfig fields {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def paper_config(entropy_reading: str = "alpha0", **overrides) -> SACConfig:
    """Table 3 networks, Table 4 values; "target entropy 0.2" read as ``entropy_reading``.

    'alpha0' (default, SPEC.md's reading): alpha0 = 0.2 (skrl's initial entropy coefficient),
    target entropy -dim(A). 'target': target entropy +0.2, alpha0 = 0.2.
    Not in the paper (our choices, skrl's defaults where it has one): gamma 0.99, batch 32
    sequences of 8 steps + 4 burn-in, replay 30k steps (about the whole run of Fig. 5) as
    int8, 1000 random steps first.
    """
    if entropy_reading not in ("alpha0", "target"):
        raise ValueError("entropy_reading must be 'alpha0' or 'target'")
    cfg = SACConfig(conv=True, channels=(32, 64, 64), fc=(512, 256), gru_hidden=512,
                    head=(256, 128), actor_lr=1e-3, critic_lr=1e-4, alpha_lr=1e-3, tau=0.005,
                    alpha0=0.2, target_entropy=None if entropy_reading == "alpha0" else 0.2,
                    gamma=0.99, batch_size=32, seq_len=8, burn_in=4, buffer_size=30_000,
                    obs_dtype="int8", learning_starts=1000)
    return dataclasses.replace(cfg, **overrides)


LAPTOP_OBS_SHAPE = (2, 42, 42)
"""The laptop preset's observation: the paper's 8.4 m x 8.4 m window at 0.2 m per cell."""


def laptop_config(**overrides) -> SACConfig:
    """A small recurrent conv agent for the rover on a 2-core laptop, for observations of
    ``LAPTOP_OBS_SHAPE`` (2 x 42 x 42, the paper's window at half the resolution):
    Conv(2->8, k6 s3) -> 13x13, Conv(8->16, k4 s2) -> 5x5, Conv(16->16, k3 s1) -> 3x3,
    fc 256, GRU 128, head 128; batch 16 sequences x (8 + 4 burn-in) steps; Table 4's learning
    rates, tau and the 'alpha0' reading of "target entropy 0.2"."""
    cfg = SACConfig(conv=True, channels=(8, 16, 16), kernels=(6, 4, 3), strides=(3, 2, 1),
                    fc=(256,), gru_hidden=128, head=(128,),
                    actor_lr=1e-3, critic_lr=1e-4, alpha_lr=1e-3, tau=0.005, alpha0=0.2,
                    gamma=0.99, batch_size=16, seq_len=8, burn_in=4, buffer_size=20_000,
                    obs_dtype="int8", learning_starts=500)
    return dataclasses.replace(cfg, **overrides)


def pendulum_config(recurrent: bool = False, **overrides) -> SACConfig:
    """Pendulum settings (rl-zoo-like rates, small nets so CI stays fast)."""
    if recurrent:
        cfg = SACConfig(fc=(64,), gru_hidden=64, head=(64,), batch_size=32, seq_len=8,
                        burn_in=4, learning_starts=1000, gamma=0.98)
    else:
        cfg = SACConfig(fc=(64, 64), batch_size=128, learning_starts=1000, gamma=0.98)
    return dataclasses.replace(cfg, **overrides)


PRESETS = {"paper": paper_config, "laptop": laptop_config, "pendulum": pendulum_config}


# ============================================================================ the agent


class SACAgent:
    """SAC agent: actor, twin critics, twin target critics, log alpha, their Adams, replay.

    Args:
        obs_shape: shape of one observation.  action_low, action_high: (A,) bounds of the box.
        config: SACConfig.
    """

    def __init__(self, obs_shape, action_low, action_high, config: SACConfig | None = None):
        cfg = config or SACConfig()
        self.config = cfg
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.dtype = np.dtype(cfg.dtype)
        self.low = np.asarray(action_low, dtype=self.dtype).reshape(-1)
        self.high = np.asarray(action_high, dtype=self.dtype).reshape(-1)
        if not (np.all(np.isfinite(self.low)) and np.all(self.high > self.low)):
            raise ValueError("the action box needs finite bounds with high > low")
        self.action_dim = A = self.low.size
        self.scale = (self.high - self.low) / 2
        seeds = np.random.SeedSequence(cfg.seed).spawn(3)
        self.rng = np.random.default_rng(seeds[0])  # exploration and reparameterisation noise
        self.actor, self.critic1, self.critic2 = build_networks(
            self.obs_shape, A, cfg, np.random.default_rng(seeds[1]))
        _, self.critic1_targ, self.critic2_targ = build_networks(
            self.obs_shape, A, cfg, np.random.default_rng(seeds[1]))
        self.critic1_targ.load_state_dict(self.critic1.state_dict())
        self.critic2_targ.load_state_dict(self.critic2.state_dict())
        self.log_alpha = np.array([math.log(cfg.alpha0)], dtype=np.float64)
        self.log_alpha_grad = np.zeros(1)
        self.target_entropy = float(-A if cfg.target_entropy is None else cfg.target_entropy)
        g = cfg.max_grad_norm
        self.actor_opt = nn.Adam(self.actor.params, self.actor.grads, cfg.actor_lr,
                                 max_grad_norm=g)
        self.critic1_opt = nn.Adam(self.critic1.params, self.critic1.grads, cfg.critic_lr,
                                   max_grad_norm=g)
        self.critic2_opt = nn.Adam(self.critic2.params, self.critic2.grads, cfg.critic_lr,
                                   max_grad_norm=g)
        self.alpha_opt = nn.Adam({"log_alpha": self.log_alpha},
                                 {"log_alpha": self.log_alpha_grad}, cfg.alpha_lr)
        buffer_cls = SequenceReplayBuffer if cfg.recurrent else ReplayBuffer
        self.buffer = buffer_cls(cfg.buffer_size, self.obs_shape, A,
                                 obs_dtype=np.dtype(cfg.obs_dtype),
                                 rng=np.random.default_rng(seeds[2]))
        self.updates = 0

    # ------------------------------------------------------------------ acting
    @property
    def alpha(self) -> float:
        return float(np.exp(self.log_alpha[0]))

    def initial_hidden(self, batch: int | None = None):
        """Zero actor hidden state ((H,) or (B, H)), or None for a feed-forward agent."""
        h = self.actor.initial_state(1 if batch is None else batch)
        if h is None:
            return None
        return h[0] if batch is None else h

    def act(self, obs, hidden=None, deterministic: bool = False):
        """Choose an action. obs: obs_shape or (B, *obs_shape); hidden: the state returned by
        the previous call of this episode (None or ``initial_hidden()`` at its start).

        Returns (action (A,) or (B, A) in [low, high], next hidden (same batching) or None).
        """
        obs = np.asarray(obs)
        single = obs.shape == self.obs_shape
        x = obs[None] if single else obs
        h0 = None if hidden is None else np.asarray(hidden, dtype=self.dtype).reshape(
            x.shape[0], -1)
        out, h, _ = self.actor.forward(x[None].astype(self.dtype), h0)
        mu, raw = out[0, :, :self.action_dim], out[0, :, self.action_dim:]
        eps = np.zeros_like(mu) if deterministic else \
            self.rng.standard_normal(mu.shape).astype(self.dtype)
        action, _, _ = squashed_gaussian_forward(mu, raw, eps, self.low, self.high,
                                                 self.config.log_std_min,
                                                 self.config.log_std_max)
        action = np.clip(action, self.low, self.high)  # tanh may round to +-1 in float32
        if single:
            return action[0], None if h is None else h[0]
        return action, h

    def random_action(self) -> np.ndarray:
        return self.rng.uniform(self.low, self.high).astype(self.dtype)

    def normalize(self, action):
        """Env action -> [-1, 1] (what the critics read)."""
        return (action - self.low) / self.scale - 1.0

    # ------------------------------------------------------------------ learning
    def sample_batch(self) -> dict:
        cfg = self.config
        if cfg.recurrent:
            return self.buffer.sample_sequences(cfg.batch_size, cfg.seq_len, cfg.burn_in,
                                                self.dtype)
        return self.buffer.sample(cfg.batch_size, self.dtype)

    def compute_losses(self, batch: dict, eps: np.ndarray) -> dict:
        """All three losses of one update and their gradients, without stepping anything.

        Fills ``actor.grads``, ``critic{1,2}.grads`` and ``log_alpha_grad``.
        Args:
            batch: dict from the replay (obs (W, B, ...), action/reward/terminated/mask (T, B),
                starts (W, B), with T = W - 1).
            eps: (W, B, A) the policy's reparameterisation noise.
        Returns: dict of scalars (losses, alpha, mean Q) for logging and checks.
        """
        cfg, A = self.config, self.action_dim
        obs, starts, mask = batch["obs"], batch["starts"], batch["mask"]
        W = obs.shape[0]
        T = W - 1
        alpha = self.alpha

        # the five nets start with the same convolution of the same obs: one im2col for all
        pat = self.actor.input_patches(obs)
        pat_T = None if pat is None else pat.first(T * obs.shape[1])

        # the policy on every observation of the window: a_pi for t < T, a' for t >= 1
        out, _, c_actor = self.actor.forward(obs, None, starts, patches=pat)
        action_all, logp_all, c_sq = squashed_gaussian_forward(
            out[..., :A], out[..., A:], eps, self.low, self.high, cfg.log_std_min,
            cfg.log_std_max)
        a_pi, logp_pi = action_all[:T], logp_all[:T]
        a2, logp_a2 = action_all[1:], logp_all[1:]

        # critic target (Eq. 3): target critics at (o', a'); constant for the losses below
        q_targ = []
        for net in (self.critic1_targ, self.critic2_targ):
            f, _ = net.features(obs, starts, pat)
            q_targ.append(net.q(f[1:], self.normalize(a2))[0])
        backup = critic_backup(batch["reward"], batch["terminated"], q_targ[0], q_targ[1],
                               logp_a2, alpha, cfg.gamma)

        # critic loss (Eq. 3) and the critics at the policy's action (for Eq. 4)
        feats, q, q_pi = [], [], []
        for net in (self.critic1, self.critic2):
            f, c_body = net.features(obs[:T], starts[:T], pat_T)
            qi, c_q = net.q(f, self.normalize(batch["action"]))
            qpi, c_qpi = net.q(f, self.normalize(a_pi))
            feats.append(c_body)
            q.append((qi, c_q))
            q_pi.append((qpi, c_qpi))
        loss_q, dq1, dq2 = critic_loss(q[0][0], q[1][0], backup, mask)
        loss_pi, dlogp_pi, dq1_pi, dq2_pi = actor_loss(logp_pi, q_pi[0][0], q_pi[1][0],
                                                       alpha, mask)

        # backward: critics (their own loss only)
        for net, c_body, (_, c_q), dq in ((self.critic1, feats[0], q[0], dq1),
                                          (self.critic2, feats[1], q[1], dq2)):
            net.zero_grad()
            dfeat, _ = net.backward_q(dq, c_q)
            net.backward_features(dfeat, c_body)
        # backward: actor, through the critics' action input (no critic grads) and logp
        d_action = np.zeros_like(action_all)
        for net, (_, c_qpi), dqpi in ((self.critic1, q_pi[0], dq1_pi),
                                      (self.critic2, q_pi[1], dq2_pi)):
            _, da = net.backward_q(dqpi, c_qpi, param_grads=False)
            d_action[:T] += da / self.scale  # d normalize(a) / d a = 1 / scale
        d_logp = np.zeros_like(logp_all)
        d_logp[:T] = dlogp_pi
        d_mu, d_raw = squashed_gaussian_backward(d_action, d_logp, c_sq)
        self.actor.zero_grad()
        self.actor.backward(np.concatenate([d_mu, d_raw], axis=-1), c_actor)

        # temperature loss (Eq. 5), logp_pi held constant
        loss_alpha, dla = temperature_loss(float(self.log_alpha[0]), logp_pi,
                                           self.target_entropy, mask, cfg.alpha_loss)
        self.log_alpha_grad[0] = dla if cfg.learn_alpha else 0.0
        n = max(float(mask.sum()), 1.0)
        return {"loss_q": loss_q, "loss_pi": loss_pi, "loss_alpha": loss_alpha,
                "alpha": alpha, "q1": float(np.sum(q[0][0] * mask)) / n,
                "entropy": -float(np.sum(logp_pi * mask)) / n}

    def update(self, batch: dict | None = None) -> dict:
        """One gradient step of the critics (Eq. 3), the actor (Eq. 4) and the temperature
        (Eq. 5), then polyak (Algorithm 1 steps 16-19). ``batch`` defaults to a replay sample."""
        if batch is None:
            batch = self.sample_batch()
        eps = self.rng.standard_normal((*batch["obs"].shape[:2], self.action_dim)).astype(
            self.dtype)
        info = self.compute_losses(batch, eps)
        self.critic1_opt.step()
        self.critic2_opt.step()
        self.actor_opt.step()
        if self.config.learn_alpha:
            self.alpha_opt.step()
        polyak_update(self.critic1_targ.params, self.critic1.params, self.config.tau)
        polyak_update(self.critic2_targ.params, self.critic2.params, self.config.tau)
        self.updates += 1
        return info

    # ------------------------------------------------------------------ checkpoints
    def _modules(self):
        return {"actor": self.actor, "critic1": self.critic1, "critic2": self.critic2,
                "critic1_targ": self.critic1_targ, "critic2_targ": self.critic2_targ}

    def _optimizers(self):
        return {"actor_opt": self.actor_opt, "critic1_opt": self.critic1_opt,
                "critic2_opt": self.critic2_opt, "alpha_opt": self.alpha_opt}

    def save(self, path, actor_only: bool = False) -> None:
        """Write networks, optimisers, log alpha, RNG state and config to one ``.npz``
        atomically (temp file + rename); the config also goes to ``<path>.json`` beside it.
        The replay buffer is not saved. ``actor_only`` writes just what acting needs (the
        actor, log alpha, the config): a small file to deploy, not one to resume training."""
        arrays = {}
        parts = {"actor": self.actor} if actor_only else {**self._modules(),
                                                           **self._optimizers()}
        for name, m in parts.items():
            for k, v in m.state_dict().items():
                arrays[f"{name}/{k}"] = v
        arrays["log_alpha"] = self.log_alpha.copy()
        meta = {"format": CHECKPOINT_FORMAT, "config": dataclasses.asdict(self.config),
                "obs_shape": list(self.obs_shape), "low": self.low.tolist(),
                "high": self.high.tolist(), "updates": self.updates,
                "rng": self.rng.bit_generator.state, "actor_only": actor_only}
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        nn.save_npz(path, arrays)
        _atomic_write_text(os.fspath(path) + ".json", self.config.to_json())

    @classmethod
    def load(cls, path) -> "SACAgent":
        """Rebuild an agent saved by :meth:`save` (``allow_pickle=False``). A missing,
        truncated or foreign file raises ``ValueError`` naming the problem."""
        arrays = nn.load_npz(path)
        if "meta" not in arrays or arrays["meta"].dtype != np.uint8:
            raise ValueError(f"'{path}' is not a ugvlearn SAC checkpoint (no 'meta' entry)")
        try:
            meta = json.loads(arrays.pop("meta").tobytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"'{path}': corrupt checkpoint metadata ({e})") from e
        if meta.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"'{path}': checkpoint format {meta.get('format')!r}, "
                             f"expected {CHECKPOINT_FORMAT!r}")
        try:
            config = SACConfig.from_dict(meta["config"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"'{path}': unreadable agent config ({e})") from e
        agent = cls(meta["obs_shape"], meta["low"], meta["high"], config)
        parts = {"actor": agent.actor} if meta.get("actor_only") else \
            {**agent._modules(), **agent._optimizers()}
        for name, m in parts.items():
            prefix = name + "/"
            m.load_state_dict({k[len(prefix):]: v for k, v in arrays.items()
                               if k.startswith(prefix)})
        agent.log_alpha[...] = arrays["log_alpha"]
        agent.updates = meta["updates"]
        agent.rng.bit_generator.state = meta["rng"]
        return agent


class EpisodePolicy:
    """A trained agent as ``policy(obs) -> action`` for one episode: carries the GRU state
    from call to call (deterministic by default: tanh of the mean). Make a new one per
    episode."""

    def __init__(self, agent: "SACAgent", deterministic: bool = True):
        self.agent, self.deterministic = agent, deterministic
        self.hidden = agent.initial_hidden()

    def __call__(self, obs) -> np.ndarray:
        action, self.hidden = self.agent.act(obs, self.hidden, self.deterministic)
        return action


CHECKPOINT_FORMAT = "ugvlearn.sac/1"


def _atomic_write_text(path: str, text: str) -> None:
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=os.path.dirname(os.path.abspath(path)))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ============================================================================ training loop


@dataclass
class TrainLog:
    """What ``train`` returns: one entry per finished episode."""

    episode_returns: list = field(default_factory=list)
    """Undiscounted return of each finished episode."""
    episode_end_steps: list = field(default_factory=list)
    """Environment step count at which each episode ended."""


def train(agent: SACAgent, env, total_steps: int, *, seed: int | None = None,
          callback=None) -> TrainLog:
    """Run ``agent`` in a Gymnasium-API ``env`` for ``total_steps`` steps, learning online.

    ``env.reset(seed=...)`` -> (obs, info); ``env.step(a)`` -> (obs, reward, terminated,
    truncated, info). Uniform random actions for ``learning_starts`` steps, then the policy;
    every ``update_every`` steps, ``update_every * updates_per_step`` updates.
    ``callback(step, log)`` is called after every episode.
    """
    cfg = agent.config
    log = TrainLog()
    obs, _ = env.reset(seed=cfg.seed if seed is None else seed)
    hidden, ep_ret, debt = None, 0.0, 0.0
    for step in range(1, total_steps + 1):
        if step <= cfg.learning_starts:
            action = agent.random_action()
        else:
            action, hidden = agent.act(obs, hidden)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        agent.buffer.add(obs, action, reward, next_obs, terminated, truncated)
        ep_ret += float(reward)
        obs = next_obs
        if terminated or truncated:
            log.episode_returns.append(ep_ret)
            log.episode_end_steps.append(step)
            if callback is not None:
                callback(step, log)
            obs, _ = env.reset()
            hidden, ep_ret = None, 0.0
        if step >= cfg.learning_starts and step % cfg.update_every == 0:
            debt += cfg.update_every * cfg.updates_per_step
            while debt >= 1.0:
                agent.update()
                debt -= 1.0
    return log


def evaluate(agent: SACAgent, env, episodes: int, *, seed: int = 0,
             deterministic: bool = True) -> list:
    """Returns of ``episodes`` episodes with the (deterministic) policy; no learning."""
    returns = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        hidden, total, done = None, 0.0, False
        while not done:
            action, hidden = agent.act(obs, hidden, deterministic)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns
