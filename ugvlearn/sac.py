"""Soft Actor-Critic (Haarnoja et al. 2018) with a recurrent (GRU) actor and twin critics.

Read top to bottom (Spinning Up's order): the losses on arrays (``critic_backup``,
``critic_loss``, ``actor_loss``, ``temperature_loss``); the same on the networks, each with
its backward pass (``compute_loss_q`` / ``backward_q``, ``compute_loss_pi`` / ``backward_pi``),
which ``compute_losses`` runs on one batch; the networks and the config; the agent, whose
``update`` is one gradient step of critics, actor and temperature, then polyak. Beside it:
``sac_loop`` (the acting loop, shared with ``ugvlearn.train``), ``squashed_gaussian`` (the
policy's distribution), ``replay``, ``critic``, ``sac_presets`` (and ``plumbing.checkpoint``).

Eq. 3-5 and Algorithm 1 are the paper's (``docs/paper.md``); "the SAC paper" is arXiv:1812.05905.
The conventions (``docs/sac-conventions.md``): all three losses come from the same parameters, then
critics, actor, temperature and polyak step in Algorithm 1's order (steps 16-19), the actor loss
flowing through the pre-step critics' action input; the target is masked by ``terminated`` only (a
truncation bootstraps); the temperature loss is on log alpha (skrl / SB3). Sequences start from a
zero hidden state, and their ``burn_in`` steps only warm the GRUs up (R2D2). Arrays are time-major
``(T, B, ...)``; a feed-forward batch is a window of 2 steps.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ugvlearn import optim, rule_prior
from ugvlearn.critic import build_actor_critics
from ugvlearn.plumbing import checkpoint as sac_checkpoint
from ugvlearn.plumbing.arrays import loss_weights, same_shape
from ugvlearn.replay import ReplayBuffer, SequenceReplayBuffer
from ugvlearn.squashed_gaussian import (
    SquashCache,
    squashed_gaussian_backward,
    squashed_gaussian_forward,
)


# ============================================================================ losses
def critic_backup(reward, terminated, q1_targ, q2_targ, logp_a2, alpha, gamma):
    """The soft Bellman target of Eq. 3, held constant in the critic loss.

    backup = r + gamma * (1 - terminated) * (min(Q'1, Q'2)(o', a') - alpha * logp(a'|o'))

    Only ``terminated`` stops bootstrapping; a time-limit truncation bootstraps.
    All arrays share one shape, e.g. (T, B); returns that shape.
    """
    same_shape(reward=reward, terminated=terminated, q1_targ=q1_targ, q2_targ=q2_targ,
               logp_a2=logp_a2)
    q_pi_targ = np.minimum(q1_targ, q2_targ)
    not_done = 1.0 - np.asarray(terminated, dtype=q_pi_targ.dtype)
    return reward + gamma * not_done * (q_pi_targ - alpha * logp_a2)


def critic_loss(q1, q2, backup, weight=None):
    """Eq. 3 for both critics: J_Q = sum_i mean_w 1/2 (Q_i(o, u) - backup)^2.

    ``weight`` (same shape, e.g. the mask of trained steps) weights the mean.
    Returns (loss, dJ/dq1, dJ/dq2).
    """
    same_shape(q1=q1, q2=q2, backup=backup)
    w = loss_weights(q1, weight)
    n = max(float(w.sum()), 1.0)
    e1, e2 = q1 - backup, q2 - backup
    loss = 0.5 * float(np.sum(w * e1 * e1) + np.sum(w * e2 * e2)) / n
    return loss, w * e1 / n, w * e2 / n


def actor_loss(logp_pi, q1_pi, q2_pi, alpha, weight=None):
    """Eq. 4 (negated, to minimise): J_pi = mean_w(alpha * logp_pi - min(Q1, Q2)(o, a_pi)).

    Returns (loss, dJ/dlogp_pi, dJ/dq1_pi, dJ/dq2_pi); the min sends its gradient to the
    smaller critic (to Q1 on a tie).
    """
    same_shape(logp_pi=logp_pi, q1_pi=q1_pi, q2_pi=q2_pi)
    w = loss_weights(logp_pi, weight)
    n = max(float(w.sum()), 1.0)
    q_pi = np.minimum(q1_pi, q2_pi)
    loss = float(np.sum(w * (alpha * logp_pi - q_pi))) / n
    first = q1_pi <= q2_pi
    return loss, alpha * w / n, -w * first / n, -w * (~first) / n


def temperature_loss(log_alpha: float, logp_pi, target_entropy: float, weight=None):
    """Eq. 5 on log alpha, logp_pi held constant: J = -log(alpha) mean_w(logp_pi + H) (skrl /
    SB3; Adam steps log alpha, so alpha stays positive). Returns (loss, dJ/dlog alpha): alpha
    falls when the entropy -logp_pi is above the target H. (Eq. 5 as printed, -alpha mean(...),
    has the gradient alpha times this one: the same sign, the same fixed point.)"""
    w = loss_weights(logp_pi, weight)
    n = max(float(w.sum()), 1.0)
    gap = float(np.sum(w * (logp_pi + target_entropy))) / n  # = H - entropy estimate
    return -log_alpha * gap, -gap


# ============================================================================ losses on the nets
class PolicySample(NamedTuple):
    """The policy on every observation of a window: a_pi for t < T, a' for t >= 1."""

    action: np.ndarray  # (W, B, A) reparameterised sample, env units
    logp: np.ndarray  # (W, B) its log-density
    mu: np.ndarray  # (W, B, A) the Gaussian's mean, a prior's offset included
    residual: np.ndarray  # (W, B, A) the actor's mean output: mu less a prior's offset
    actor_cache: object  # the actor's forward cache
    squash_cache: SquashCache


def policy_on_window(agent: "SACAgent", batch: dict, eps: np.ndarray, patches=None):
    """Run the actor over ``batch["obs"]`` (W, B, ...) and sample with ``eps`` (W, B, A)."""
    A = agent.action_dim
    out, _, c_actor = agent.actor.forward(batch["obs"], None, batch["starts"], patches=patches)
    mu = out[..., :A] + rule_prior.mean_offset(batch["obs"], agent.prior_table)
    action, logp, c_sq = squashed_gaussian_forward(mu, out[..., A:], eps, agent.low, agent.high)
    return PolicySample(action, logp, mu, out[..., :A], c_actor, c_sq)


class QCache(NamedTuple):
    """What ``compute_loss_q`` computed: Eq. 3's values, and what the critics' backward pass
    (and the actor loss) need."""

    q_targ: list  # per target critic: Q'_i(o', a') (T, B)
    backup: np.ndarray  # (T, B) the soft Bellman target of Eq. 3, held constant
    q: list  # per critic: Q_i(o, u) (T, B) at the replayed action
    dq: list  # per critic: dJ_Q / dQ_i (T, B)
    feats: list  # per critic: features (T, B, F) of o_<=t
    body_caches: list  # per critic: the body's forward cache
    head_caches: list  # per critic: the head's cache at the replayed action


def compute_loss_q(agent: "SACAgent", batch: dict, pi: PolicySample, alpha: float,
                   patches=None, patches_T=None):
    """Eq. 3: the target critics give ``backup`` at (o', a'), the critics regress on it.

    ``patches`` / ``patches_T``: the first convolution's patches of all W / the first T
    observations (None: each net computes its own). Returns (loss_q, QCache).
    """
    obs, starts, T = batch["obs"], batch["starts"], batch["obs"].shape[0] - 1
    a2, logp_a2 = pi.action[1:], pi.logp[1:]
    q_pi_targ = []
    for net in (agent.critic1_targ, agent.critic2_targ):
        f, _ = net.features(obs, starts, patches)
        q_pi_targ.append(net.q(f[1:], agent.normalize(a2))[0])
    backup = critic_backup(batch["reward"], batch["terminated"], q_pi_targ[0], q_pi_targ[1],
                           logp_a2, alpha, agent.config.gamma)
    feats, bodies, heads, q = [], [], [], []
    for net in (agent.critic1, agent.critic2):
        f, c_body = net.features(obs[:T], starts[:T], patches_T)
        qi, c_q = net.q(f, agent.normalize(batch["action"]))
        feats.append(f)
        bodies.append(c_body)
        heads.append(c_q)
        q.append(qi)
    loss_q, dq1, dq2 = critic_loss(q[0], q[1], backup, batch["mask"])
    return loss_q, QCache(q_pi_targ, backup, q, [dq1, dq2], feats, bodies, heads)


def backward_q(agent: "SACAgent", cache: QCache) -> None:
    """The critics' backward pass of J_Q: fills ``critic{1,2}.grads`` (their own loss only)."""
    for net, c_body, c_q, dq in zip((agent.critic1, agent.critic2), cache.body_caches,
                                    cache.head_caches, cache.dq):
        net.zero_grad()
        dfeat, _ = net.backward_q(dq, c_q)
        net.backward_features(dfeat, c_body)


class PiCache(NamedTuple):
    """What ``compute_loss_pi`` computed: Eq. 4's values, and what the actor's backward pass
    needs."""

    q_pi: list  # per critic: Q_i(o, a_pi) (T, B)
    dq_pi: list  # per critic: dJ_pi / dQ_i(o, a_pi) (T, B)
    dlogp_pi: np.ndarray  # (T, B) dJ_pi / dlogp_pi
    d_mu: np.ndarray  # (T, B, A) dJ_pi / d mu of a prior's pull (rule_prior.pull)
    head_caches: list  # per critic: the head's cache at the policy's action


def compute_loss_pi(agent: "SACAgent", batch: dict, pi: PolicySample, alpha: float,
                    feats: list):
    """Eq. 4 (negated), returned with its PiCache: the critics, on their features ``feats`` of
    o_<=t (from ``compute_loss_q``), score a_pi; plus a prior's pull (``rule_prior.pull``)."""
    T = batch["obs"].shape[0] - 1
    q_pi, heads = [], []
    for net, f in zip((agent.critic1, agent.critic2), feats):
        qpi, c_qpi = net.q(f, agent.normalize(pi.action[:T]))
        q_pi.append(qpi)
        heads.append(c_qpi)
    loss_pi, dlogp_pi, dq1_pi, dq2_pi = actor_loss(pi.logp[:T], q_pi[0], q_pi[1], alpha,
                                                   batch["mask"])
    loss_prior, d_mu = rule_prior.pull(pi.residual[:T], pi.mu[:T], batch["obs"][:T],
                                       agent.ceiling_table, agent.prior_weight,
                                       agent.ceiling_weight, batch["mask"])
    return loss_pi + loss_prior, PiCache(q_pi, [dq1_pi, dq2_pi], dlogp_pi, d_mu, heads)


def backward_pi(agent: "SACAgent", pi: PolicySample, cache: PiCache) -> None:
    """The actor's backward pass of J_pi, into ``actor.grads``: through the critics' action input
    (their weights get no gradient), the squash, the log-prob and a prior's pull on the mean."""
    T = len(cache.dlogp_pi)
    d_action = np.zeros_like(pi.action)
    for net, c_qpi, dqpi in zip((agent.critic1, agent.critic2), cache.head_caches,
                                cache.dq_pi):
        _, da = net.backward_q(dqpi, c_qpi, param_grads=False)
        d_action[:T] += da / agent.scale  # d normalize(a) / d a = 1 / scale
    d_logp = np.zeros_like(pi.logp)
    d_logp[:T] = cache.dlogp_pi
    d_mu, d_raw = squashed_gaussian_backward(d_action, d_logp, pi.squash_cache)
    d_mu[:T] += cache.d_mu
    agent.actor.zero_grad()
    agent.actor.backward(np.concatenate([d_mu, d_raw], axis=-1), pi.actor_cache)


class UpdateRecord(NamedTuple):
    """Every number of one update's Eq. 3-5, as :func:`compute_losses` computed it (kept by
    ``SACAgent.update`` as ``agent.last_update``): what a tutorial prints and what a
    debugger shows are the same arrays. T = W - 1 trained steps of B windows."""

    eps: np.ndarray  # (W, B, A) the reparameterisation noise
    action: np.ndarray  # (W, B, A) the policy's sample at every o: a_pi for t < T, a' for t >= 1
    logp: np.ndarray  # (W, B) its log-density
    q_targ: tuple  # (Q'_1, Q'_2)(o', a'), each (T, B)
    backup: np.ndarray  # (T, B) Eq. 3's target: r + gamma (1 - d) (min Q' - alpha logp(a'|o'))
    q: tuple  # (Q_1, Q_2)(o, u) at the replayed action, each (T, B)
    q_pi: tuple  # (Q_1, Q_2)(o, a_pi), each (T, B): Eq. 4's critics
    alpha: float  # the temperature the losses used
    loss_q: float  # Eq. 3, both critics
    loss_pi: float  # Eq. 4, negated
    loss_alpha: float  # Eq. 5 on log alpha
    entropy: float  # -mean_w logp(a_pi | o), the entropy estimate Eq. 5 compares with H

    def scalars(self, mask) -> dict:
        """The logged numbers: losses, alpha, the mean of Q_1 over the trained steps
        (``mask`` (T, B)), the entropy estimate."""
        n = max(float(mask.sum()), 1.0)
        return {"loss_q": self.loss_q, "loss_pi": self.loss_pi, "loss_alpha": self.loss_alpha,
                "alpha": self.alpha, "q1": float(np.sum(self.q[0] * mask)) / n,
                "entropy": self.entropy}


def compute_losses(agent: "SACAgent", batch: dict, eps: np.ndarray) -> UpdateRecord:
    """All three losses of one update and their gradients (into ``actor.grads``,
    ``critic{1,2}.grads``, ``log_alpha_grad``), without stepping anything.

    batch: from the replay: obs (W, B, ...), starts (W, B), action (T, B, A) and reward,
    terminated, mask (T, B), with T = W - 1.  eps: (W, B, A) the reparameterisation noise.
    Returns the :class:`UpdateRecord` of every intermediate (copies: nothing a later update
    overwrites).
    """
    mask, T = batch["mask"], batch["obs"].shape[0] - 1
    alpha = agent.alpha
    # one im2col for the five nets, where their first convolution can share it (the fast
    # twins, ugvlearn.fast.nets); None for the plain nets, each of which computes its own
    pat = agent.actor.input_patches(batch["obs"])
    pat_T = None if pat is None else pat.first(T * batch["obs"].shape[1])
    pi = policy_on_window(agent, batch, eps, pat)
    loss_q, q_cache = compute_loss_q(agent, batch, pi, alpha, pat, pat_T)
    loss_pi, pi_cache = compute_loss_pi(agent, batch, pi, alpha, q_cache.feats)
    backward_q(agent, q_cache)
    backward_pi(agent, pi, pi_cache)
    # temperature (Eq. 5): its gradient is one number, dJ/dlog alpha (0 if alpha is fixed)
    loss_alpha, dla = temperature_loss(float(agent.log_alpha[0]), pi.logp[:T],
                                       agent.target_entropy, mask)
    agent.log_alpha_grad[0] = dla if agent.config.learn_alpha else 0.0
    n = max(float(mask.sum()), 1.0)

    def kept(arrays):
        return tuple(np.array(a) for a in arrays)

    return UpdateRecord(np.array(eps), np.array(pi.action), np.array(pi.logp),
                        kept(q_cache.q_targ), np.array(q_cache.backup), kept(q_cache.q),
                        kept(pi_cache.q_pi), alpha, loss_q, loss_pi, loss_alpha,
                        -float(np.sum(pi.logp[:T] * mask)) / n)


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
    learn_alpha: bool = True
    """Tune alpha by Eq. 5; False keeps alpha0."""
    batch_size: int = 256
    """Transitions per update (feed-forward) or sequences per update (recurrent)."""
    seq_len: int = 8
    """Trained steps per sequence (recurrent)."""
    burn_in: int = 0
    """Steps before each sequence that only warm the GRUs up (recurrent)."""
    buffer_size: int = 100_000
    """Replay capacity in steps."""
    obs_dtype: str | None = None
    """Replay's observation dtype ('int8' is exact for the rover's {-1, 0, 1}); None: ``dtype``."""
    learning_starts: int = 1000
    """Environment steps with uniform random actions before the first update."""
    updates_per_step: float = 1.0
    """Gradient steps per environment step (from ``learning_starts`` on)."""
    seed: int = 0
    """Seed of every random number (nets, exploration, replay sampling)."""
    dtype: str = "float32"
    """Network dtype ('float64' for gradient checks)."""
    prior_table: tuple = ()
    """A rule as the policy's prior (``ugvlearn.rule_prior``; empty: none): (K + 1, A) actions,
    row k the rule's where the k-th band of the last channel is the first to read +1, row K
    where none does; the actor's mean is offset by their atanh."""
    prior_weight: float = 0.0
    """lambda of the prior's pull on the residual in Eq. 4 (0: the prior only sets the start)."""
    ceiling_table: tuple = ()
    """(K + 1, A) ceilings of the mean per outcome, 1 for none (``rule_prior.pull``)."""
    ceiling_weight: float = 0.0
    """lambda_c of the ceiling's one-sided penalty, added to Eq. 4."""
    actor_starts: int = 0
    """Updates in which only the critics step before the actor and alpha join (a critic
    warm-up: an untrained critic would move a prior's policy at random)."""
    plain_nn: bool = False
    """Keep ``nn``'s plain layers where the trainer and the evaluation would run the fast
    twins (``ugvlearn.fast.agent``; this module always builds the plain ones)."""

    @property
    def recurrent(self) -> bool:
        return self.gru_hidden > 0

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    @classmethod
    def from_dict(cls, d: dict) -> "SACConfig":
        """The config of ``dataclasses.asdict``; an unknown field is a ``ValueError``."""
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown SACConfig fields {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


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
        (self.prior_table, self.prior_weight, self.ceiling_table,
         self.ceiling_weight) = rule_prior.check_prior(cfg, self.obs_shape, A, self.dtype)
        seeds = np.random.SeedSequence(cfg.seed).spawn(3)
        self.rng = np.random.default_rng(seeds[0])  # exploration and reparameterisation noise
        self.actor, self.critic1, self.critic2 = build_actor_critics(
            self.obs_shape, A, cfg, np.random.default_rng(seeds[1]))
        _, self.critic1_targ, self.critic2_targ = build_actor_critics(
            self.obs_shape, A, cfg, np.random.default_rng(seeds[1]))
        self.critic1_targ.load_state_dict(self.critic1.state_dict())
        self.critic2_targ.load_state_dict(self.critic2.state_dict())
        self.log_alpha = np.array([math.log(cfg.alpha0)], dtype=np.float64)
        self.log_alpha_grad = np.zeros(1)
        self.target_entropy = float(-A if cfg.target_entropy is None else cfg.target_entropy)
        self.actor_opt = optim.Adam(self.actor.params, self.actor.grads, cfg.actor_lr)
        self.critic1_opt = optim.Adam(self.critic1.params, self.critic1.grads, cfg.critic_lr)
        self.critic2_opt = optim.Adam(self.critic2.params, self.critic2.grads, cfg.critic_lr)
        self.alpha_opt = optim.Adam({"log_alpha": self.log_alpha},
                                    {"log_alpha": self.log_alpha_grad}, cfg.alpha_lr)
        buffer_cls = SequenceReplayBuffer if cfg.recurrent else ReplayBuffer
        self.buffer = buffer_cls(cfg.buffer_size, self.obs_shape, A,
                                 obs_dtype=np.dtype(cfg.obs_dtype or cfg.dtype),
                                 rng=np.random.default_rng(seeds[2]))
        self.updates = 0
        self.last_update: UpdateRecord | None = None  # the record of the latest update

    @property
    def alpha(self) -> float:
        return float(np.exp(self.log_alpha[0]))

    def initial_hidden(self, batch: int | None = None):
        """Zero actor hidden state ((H,) or (B, H)), or None for a feed-forward agent."""
        h = self.actor.initial_state(1 if batch is None else batch)
        return h if h is None or batch is not None else h[0]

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
        mu = out[0, :, :self.action_dim] + rule_prior.mean_offset(x, self.prior_table)
        raw = out[0, :, self.action_dim:]
        eps = np.zeros_like(mu) if deterministic else \
            self.rng.standard_normal(mu.shape).astype(self.dtype)
        action, _, _ = squashed_gaussian_forward(mu, raw, eps, self.low, self.high)
        action = np.clip(action, self.low, self.high)  # tanh may round to +-1 in float32
        if single:
            return action[0], None if h is None else h[0]
        return action, h

    def random_action(self) -> np.ndarray:
        return self.rng.uniform(self.low, self.high).astype(self.dtype)

    def normalize(self, action):
        """Env action -> [-1, 1] (what the critics read)."""
        return (action - self.low) / self.scale - 1.0

    def sample_batch(self) -> dict:
        """A replay batch: windows of burn_in + seq_len steps (recurrent), or transitions."""
        c = self.config
        if c.recurrent:
            return self.buffer.sample_sequences(c.batch_size, c.seq_len, c.burn_in, self.dtype)
        return self.buffer.sample(c.batch_size, self.dtype)

    def update(self, batch: dict | None = None, eps: np.ndarray | None = None) -> dict:
        """One gradient step of the critics (Eq. 3), the actor (Eq. 4) and the temperature
        (Eq. 5), then polyak (Algorithm 1 steps 16-19). ``batch`` defaults to a replay sample,
        ``eps`` (W, B, A) to fresh noise from the agent's generator: given both, an update is
        reproducible. Keeps :func:`compute_losses`' :class:`UpdateRecord` as
        ``self.last_update``; returns its logged scalars."""
        if batch is None:
            batch = self.sample_batch()
        if eps is None:
            eps = self.rng.standard_normal((*batch["obs"].shape[:2], self.action_dim))
        eps = np.asarray(eps, dtype=self.dtype)
        want = (*batch["obs"].shape[:2], self.action_dim)
        if eps.shape != want:
            raise ValueError(f"update eps: expected shape {want}, received {eps.shape}")
        self.last_update = compute_losses(self, batch, eps)
        self.critic1_opt.step()
        self.critic2_opt.step()
        if self.updates >= self.config.actor_starts:
            self.actor_opt.step()
            if self.config.learn_alpha:
                self.alpha_opt.step()
        optim.polyak_update(self.critic1_targ.params, self.critic1.params, self.config.tau)
        optim.polyak_update(self.critic2_targ.params, self.critic2.params, self.config.tau)
        self.updates += 1
        return self.last_update.scalars(batch["mask"])

    def save(self, path, actor_only: bool = False) -> None:
        """Write a checkpoint (``sac_checkpoint.save_agent``; ``actor_only``: just the actor)."""
        sac_checkpoint.save_agent(self, path, actor_only)

    @classmethod
    def load(cls, path) -> "SACAgent":
        """The agent :meth:`save` wrote (``sac_checkpoint.load_agent``; clear ``ValueError``s)."""
        return sac_checkpoint.load_agent(path, lambda meta: cls(
            meta["obs_shape"], meta["low"], meta["high"], SACConfig.from_dict(meta["config"])))


class EpisodePolicy:
    """A trained agent as ``policy(obs) -> action`` for one episode: carries the GRU state
    from call to call (deterministic by default: tanh of the mean). Make a new one per
    episode."""

    def __init__(self, agent: SACAgent, deterministic: bool = True):
        self.agent, self.deterministic = agent, deterministic
        self.hidden = agent.initial_hidden()

    def __call__(self, obs) -> np.ndarray:
        action, self.hidden = self.agent.act(obs, self.hidden, self.deterministic)
        return action
