# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 02 · Soft Actor-Critic, one update at a time
#
# The paper's agent is a **Soft Actor-Critic** (SAC): an actor $\pi_\phi(u|o)$, two critics
# $Q_{\omega_1}, Q_{\omega_2}$, two slowly-following *target* critics $Q_{\bar\omega_i}$ and a
# temperature $\alpha$. This notebook takes **one SAC update on a tiny batch** apart: every
# equation of `paper.txt` (Eq. 3–5) is printed with its numbers next to the
# `ugvlearn.sac` function that computes it, so you can redo each number by hand. Then it shows
# the tanh-squash correction, and trains an agent on a pendulum.
#
# Everything is imported from `ugvlearn.sac`; nothing is re-defined here.

# %%
import contextlib
import math
import os

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import sac
from ugvlearn.pendulum import Pendulum

SMALL = os.environ.get("UGVLEARN_SMALL") == "1"
np.set_printoptions(precision=4, suppress=True)
try:  # tiny matrices run faster on one BLAS thread
    from threadpoolctl import threadpool_limits

    one_thread = threadpool_limits(1, user_api="blas")
except ImportError:
    one_thread = contextlib.nullcontext()

# %% [markdown]
# ## 1 · The policy: a tanh-squashed Gaussian
#
# The actor network outputs, per action dimension, a mean $\mu$ and a raw log-std $\rho$
# (shapes `(T, B, A)` each). The log-std is smoothly bounded,
# $\log\sigma = l_{min} + (l_{max}-l_{min})\,(\tanh\rho + 1)/2$ with $[l_{min}, l_{max}] = [-5, 2]$.
# A sample is reparameterised, squashed and rescaled to the environment's box:
#
# $$u = \mu + \sigma\,\varepsilon,\ \varepsilon\sim\mathcal N(0, 1),\qquad a = \tanh u,\qquad
#   x = \text{low} + (a + 1)\,s,\quad s = (\text{high} - \text{low})/2 .$$
#
# By the change of variables, $\log p(x) = \log\mathcal N(u;\mu,\sigma) - \log(1-\tanh^2 u) -
# \log s$, summed over dimensions; `ugvlearn` computes $\log(1-\tanh^2u)$ as
# $2(\log 2 - u - \mathrm{softplus}(-2u))$, which stays finite where $\tanh u$ rounds to 1.
# (The paper's rover actions: $v_{max}\in[1, 4.5]$, $a_{max}\in[6, 10]$.)

# %%
low, high = np.array([1.0, 6.0]), np.array([4.5, 10.0])
mu, raw, eps = np.array([[0.3, -1.0]]), np.array([[0.0, 0.5]]), np.array([[0.8, -0.2]])
action, logp, cache = sac.squashed_gaussian_forward(mu, raw, eps, low, high)
log_std, _ = sac.bounded_log_std(raw, -5.0, 2.0)
u = mu + np.exp(log_std) * eps
by_hand = np.sum(-0.5 * eps**2 - log_std - 0.5 * math.log(2 * math.pi)
                 - np.log(1 - np.tanh(u) ** 2) - np.log((high - low) / 2))
print("log_std =", log_std, " u =", u, " action (v_max, a_max) =", action)
print(f"log p = {logp[0]:.6f}  (by hand: {by_hand:.6f})")
assert np.isclose(logp[0], by_hand)

# %% [markdown]
# The correction term, stable and naive, and what the squash does to a wide Gaussian: the
# density piles up near the bounds, and the $-\log(1-\tanh^2u)$ term accounts for exactly that.

# %%
uu = np.linspace(-12, 12, 500)
with np.errstate(divide="ignore"):
    naive = sac.squash_correction_naive(uu)
fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
ax[0].plot(uu, sac.squash_correction(uu), label="stable 2(log 2 - u - softplus(-2u))")
ax[0].plot(uu, naive, "--", label="naive log(1 - tanh² u)")
ax[0].set(xlabel="u", ylabel="log(1 - tanh² u)", title="squash correction")
ax[0].legend()
xs = np.linspace(-0.999, 0.999, 400)[:, None]
for r in (-1.0, 0.3, 1.0):
    dens = np.exp(sac.gaussian_log_prob(xs, np.zeros((1, 1)), np.full((1, 1), r), [-1], [1]))
    ax[1].plot(xs[:, 0], dens, label=f"sigma = {math.exp(sac.bounded_log_std(r, -5, 2)[0]):.2f}")
ax[1].set(xlabel="a = tanh(u)", ylabel="density", title="squashed Gaussian, mu = 0")
ax[1].legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 2 · One update, step by step
#
# A tiny feed-forward agent (3-D observations, 1-D action in $[-2, 2]$, float64) and a batch of
# three transitions $(o, u, r, o', \text{terminated})$. The replay hands a feed-forward batch
# over as a window of two steps: `obs[0]` is $o$, `obs[1]` is $o'$ (time-major `(T, B, ...)`).

# %%
cfg = sac.SACConfig(fc=(8, 8), dtype="float64", alpha0=0.2, gamma=0.99, tau=0.005)
agent = sac.SACAgent((3,), [-2.0], [2.0], cfg)
rng = np.random.default_rng(0)
batch = {
    "obs": rng.normal(size=(2, 3, 3)),  # (W=2, B=3, obs_dim)
    "action": np.array([[[1.5], [-0.5], [0.0]]]),  # (T=1, B, A)
    "reward": np.array([[-1.0, 0.5, 2.0]]),  # (T, B)
    "terminated": np.array([[0.0, 1.0, 0.0]]),  # transition 1 ends its episode
    "starts": np.ones((2, 3), bool),
    "mask": np.ones((1, 3)),
}
eps = rng.normal(size=(2, 3, 1))  # the reparameterisation noise, one per step and sample
alpha, gamma = agent.alpha, cfg.gamma
A = agent.action_dim

# %% [markdown]
# **The policy on $o$ and $o'$.** One actor pass over both steps gives $a_\pi = $ the policy's
# action at $o$ (for Eq. 4 and 5) and $a'$ at $o'$ (for the target in Eq. 3).

# %%
out, _, _ = agent.actor.forward(batch["obs"])
act_all, logp_all, _ = sac.squashed_gaussian_forward(out[..., :A], out[..., A:], eps,
                                                     agent.low, agent.high)
a_pi, logp_pi = act_all[:1], logp_all[:1]
a2, logp_a2 = act_all[1:], logp_all[1:]
print("a_pi =", a_pi[0, :, 0], " log pi(a_pi|o) =", logp_pi[0])
print("a'   =", a2[0, :, 0], " log pi(a'|o')  =", logp_a2[0])

# %% [markdown]
# **Critic target (Eq. 3).** $y = r + \gamma\,(1-d)\,\big(\min_j Q_{\bar\omega_j}(o', a') -
# \alpha \log\pi(a'|o')\big)$ with $d$ = *terminated* only (a time-limit truncation
# bootstraps). Critics read the action rescaled to $[-1, 1]$.

# %%
def q_of(critic, obs, act):
    f, _ = critic.features(obs)
    return critic.q(f, agent.normalize(act))[0]


q1_targ = q_of(agent.critic1_targ, batch["obs"][1:], a2)
q2_targ = q_of(agent.critic2_targ, batch["obs"][1:], a2)
backup = sac.critic_backup(batch["reward"], batch["terminated"], q1_targ, q2_targ, logp_a2,
                           alpha, gamma)
for b in range(3):
    r, d = batch["reward"][0, b], batch["terminated"][0, b]
    m = min(q1_targ[0, b], q2_targ[0, b])
    print(f"y[{b}] = {r:+.2f} + {gamma} * (1 - {d:.0f}) * (min({q1_targ[0, b]:+.4f}, "
          f"{q2_targ[0, b]:+.4f}) - {alpha:.2f} * {logp_a2[0, b]:+.4f}) = {backup[0, b]:+.4f}")
    assert np.isclose(backup[0, b], r + gamma * (1 - d) * (m - alpha * logp_a2[0, b]))

# %% [markdown]
# **Critic loss (Eq. 3).** $J_Q = \sum_{i=1,2} \frac1B\sum_b \tfrac12\big(Q_{\omega_i}(o,u) -
# y\big)^2$; its gradient w.r.t. each $Q_i$ is $(Q_i - y)/B$, which backpropagation carries into
# the critic's weights.

# %%
q1 = q_of(agent.critic1, batch["obs"][:1], batch["action"])
q2 = q_of(agent.critic2, batch["obs"][:1], batch["action"])
loss_q, dq1, dq2 = sac.critic_loss(q1, q2, backup)
print("Q1(o,u) =", q1[0], " Q2(o,u) =", q2[0], " y =", backup[0])
print(f"J_Q = 0.5 * mean((Q1 - y)^2) + 0.5 * mean((Q2 - y)^2) = {loss_q:.6f}")
assert np.isclose(loss_q, 0.5 * np.mean((q1 - backup) ** 2) + 0.5 * np.mean((q2 - backup) ** 2))

# %% [markdown]
# **Actor loss (Eq. 4, negated).** $J_\pi = \frac1B\sum_b \big(\alpha \log\pi(a_\pi|o) -
# \min_j Q_{\omega_j}(o, a_\pi)\big)$: its gradient reaches the actor through $\log\pi$ and
# through the critics' *action input* (the critics' own weights are not changed by it).

# %%
q1_pi = q_of(agent.critic1, batch["obs"][:1], a_pi)
q2_pi = q_of(agent.critic2, batch["obs"][:1], a_pi)
loss_pi, dlogp, dq1_pi, dq2_pi = sac.actor_loss(logp_pi, q1_pi, q2_pi, alpha)
print(f"J_pi = mean({alpha:.2f} * {logp_pi[0]} - min({q1_pi[0]}, {q2_pi[0]})) = {loss_pi:.6f}")
assert np.isclose(loss_pi, np.mean(alpha * logp_pi - np.minimum(q1_pi, q2_pi)))

# %% [markdown]
# **Temperature loss (Eq. 5).** On $\log\alpha$ (skrl / SB3 convention):
# $J(\alpha) = -\log\alpha\cdot\frac1B\sum_b(\log\pi(a_\pi|o) + \bar{\mathcal H})$, with
# $\bar{\mathcal H} = -\dim A = -1$ here. Its gradient $-\text{mean}(\log\pi + \bar{\mathcal H})$
# is positive (α falls) when the entropy $-\log\pi$ is above the target.

# %%
loss_a, dlog_alpha = sac.temperature_loss(math.log(alpha), logp_pi, agent.target_entropy)
print(f"entropy estimate {-logp_pi.mean():.4f} vs target {agent.target_entropy}: "
      f"J(alpha) = {loss_a:.6f}, dJ/dlog(alpha) = {dlog_alpha:+.4f}")
assert np.isclose(dlog_alpha, -np.mean(logp_pi + agent.target_entropy))

# %% [markdown]
# **The agent does all of this in one call.** `compute_losses(batch, eps)` runs the same
# functions and fills every gradient; `update` then applies Algorithm 1's steps 16–19: Adam on
# the critics, the actor, $\log\alpha$, and the polyak step
# $\bar\omega \leftarrow \tau\,\omega + (1-\tau)\,\bar\omega$.

# %%
info = agent.compute_losses(batch, eps)
print({k: round(v, 6) for k, v in info.items()})
assert np.isclose(info["loss_q"], loss_q) and np.isclose(info["loss_pi"], loss_pi)
assert np.isclose(info["loss_alpha"], loss_a)

targ_before = agent.critic1_targ.params["head.0.weight"].copy()
agent.update(batch)
online = agent.critic1.params["head.0.weight"]
moved = agent.critic1_targ.params["head.0.weight"] - targ_before
print("target moved by tau * (online - target):",
      np.allclose(moved, cfg.tau * (online - targ_before)))
assert np.allclose(moved, cfg.tau * (online - targ_before))

# %% [markdown]
# ## 3 · Learning Pendulum
#
# `ugvlearn.pendulum.Pendulum` has Gymnasium Pendulum-v1's dynamics and reward (a random
# policy scores about −1200 per 200-step episode; the swing-up is around −150). `sac.train`
# is the loop: act, store, update. Full size: 15,000 steps (about a minute on one core);
# with `UGVLEARN_SMALL=1`, 2,500 steps, which shows only the start of learning.

# %%
steps = 2_500 if SMALL else 15_000
env = Pendulum()
pend = sac.SACAgent(env.observation_space.shape, env.action_space.low, env.action_space.high,
                    sac.pendulum_config(seed=0, learning_starts=1000))
with one_thread:
    log = sac.train(pend, env, steps)
plt.figure(figsize=(6, 3.5))
plt.plot(log.episode_end_steps, log.episode_returns, "o-")
plt.axhline(-200, color="gray", ls="--", label="-200")
plt.xlabel("environment steps")
plt.ylabel("episode return")
plt.title("SAC on Pendulum")
plt.legend()
plt.show()
print("episode returns:", np.round(log.episode_returns, 0))
assert len(log.episode_returns) == steps // 200
if not SMALL:
    assert np.mean(log.episode_returns[-10:]) > -400

# %% [markdown]
# ## Summary
#
# * The policy is a tanh-squashed Gaussian rescaled to the action box; its log-density uses
#   the stable correction $2(\log 2 - u - \mathrm{softplus}(-2u))$ and includes $-\log s$.
# * One update: target $y$ (Eq. 3, masked by *terminated* only) → critic loss (Eq. 3) →
#   actor loss through the critics' action input (Eq. 4) → temperature loss on $\log\alpha$
#   (Eq. 5) → polyak. Each is a module-level function in `ugvlearn.sac`.
# * The recurrent agent (`gru_hidden > 0`) uses the same update on replayed *sequences*: the
#   GRUs start from zero, warm up over `burn_in` masked steps and reset at episode starts.
#
# ## Exercises (each cell checks your answer)
#
# 1. Set a *high* target entropy (e.g. `+3`) and predict the sign of $dJ/d\log\alpha$ for the
#    batch above. Check with `sac.temperature_loss`.
# 2. Make transition 0 *truncated* instead of terminated: what must `critic_backup` receive?
#    Compute its target with `terminated = 0` and compare with $r + \gamma(\ldots)$.
# 3. Take the literal Eq. 5 (`on="alpha"`): show its gradient w.r.t. $\log\alpha$ is $\alpha$
#    times the log-α version's.

# %%
_, g_high = sac.temperature_loss(math.log(alpha), logp_pi, +3.0)
assert g_high < 0, "entropy below a high target: the gradient is negative, so alpha rises"
y_trunc = sac.critic_backup(batch["reward"], np.zeros((1, 3)), q1_targ, q2_targ, logp_a2,
                            alpha, gamma)
assert np.isclose(y_trunc[0, 1], batch["reward"][0, 1] + gamma * (min(q1_targ[0, 1],
                  q2_targ[0, 1]) - alpha * logp_a2[0, 1]))
_, g_lit = sac.temperature_loss(math.log(alpha), logp_pi, -1.0, on="alpha")
_, g_log = sac.temperature_loss(math.log(alpha), logp_pi, -1.0)
assert np.isclose(g_lit, alpha * g_log)
print("all exercise checks pass")
