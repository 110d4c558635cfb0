# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 02 · Solutions to the exercises of "Soft Actor-Critic, one update at a time"
#
# Each answer rebuilds what it needs from `ugvlearn` (the tutorial's section-3 agent and batch,
# section 4's buffer) and asserts its result.

# %%
import math

import numpy as np

from ugvlearn import replay, sac
from ugvlearn import squashed_gaussian as sg
from ugvlearn.gradcheck import numeric_gradient, relative_error

cfg = sac.SACConfig(fc=(8, 8), dtype="float64", alpha0=0.2, gamma=0.99, tau=0.005)
agent = sac.SACAgent((3,), [-2.0], [2.0], cfg)
rng = np.random.default_rng(0)
batch = {"obs": rng.normal(size=(2, 3, 3)), "action": np.array([[[1.5], [-0.5], [0.0]]]),
         "reward": np.array([[-1.0, 0.5, 2.0]]), "terminated": np.array([[0.0, 1.0, 0.0]]),
         "starts": np.ones((2, 3), bool), "mask": np.ones((1, 3))}
eps = rng.normal(size=(2, 3, 1))
alpha, gamma = agent.alpha, cfg.gamma
pi = sac.policy_on_window(agent, batch, eps)
logp_pi, a2, logp_a2 = pi.logp[:1], pi.action[1:], pi.logp[1:]


def q_of(critic, obs, act):
    f, _ = critic.features(obs)
    return critic.q(f, agent.normalize(act))[0]


q1_targ = q_of(agent.critic1_targ, batch["obs"][1:], a2)
q2_targ = q_of(agent.critic2_targ, batch["obs"][1:], a2)

# %% [markdown]
# ## 1. A high target entropy
#
# $dJ/d\log\alpha = -\text{mean}(\log\pi + \bar{\mathcal H})$. The entropy estimate
# $-\text{mean}\log\pi$ is below a target of $+3$, so $\text{mean}(\log\pi) + 3 > 0$ and the
# gradient is negative: gradient descent *raises* $\log\alpha$, the entropy bonus grows, and
# the policy is pushed to spread out.

# %%
entropy = -float(np.mean(logp_pi))
_, g_high = sac.temperature_loss(math.log(alpha), logp_pi, +3.0)
print(f"entropy {entropy:.3f} < target 3: dJ/dlog(alpha) = {g_high:+.4f}")
assert entropy < 3.0 and g_high < 0
assert np.isclose(g_high, -(np.mean(logp_pi) + 3.0))

# %% [markdown]
# ## 2. Truncated, not terminated
#
# A time-limit truncation is not a terminal state: the return would have continued, so the
# target must bootstrap. `critic_backup` receives `terminated = 0` for that transition (the
# truncation flag never enters it), and its target is $r + \gamma(\min_j Q'_j - \alpha\log\pi')$.

# %%
y_trunc = sac.critic_backup(batch["reward"], np.zeros((1, 3)), q1_targ, q2_targ, logp_a2,
                            alpha, gamma)
by_hand = batch["reward"][0, 1] + gamma * (min(q1_targ[0, 1], q2_targ[0, 1])
                                           - alpha * logp_a2[0, 1])
y_term = sac.critic_backup(batch["reward"], batch["terminated"], q1_targ, q2_targ, logp_a2,
                           alpha, gamma)
print(f"transition 1: terminated target {y_term[0, 1]:+.4f} (= r), truncated {y_trunc[0, 1]:+.4f}")
assert np.isclose(y_trunc[0, 1], by_hand) and y_term[0, 1] == batch["reward"][0, 1]

# %% [markdown]
# ## 3. Eq. 5 as printed
#
# $J_{lit}(\alpha) = -\alpha\,g$ with $g = \text{mean}(\log\pi + \bar{\mathcal H})$ held
# constant. With $\alpha = e^{\log\alpha}$, $dJ_{lit}/d\log\alpha = -\alpha\,g$, while
# `temperature_loss`'s $J = -\log\alpha\cdot g$ has $dJ/d\log\alpha = -g$: the ratio is
# $\alpha > 0$, the same sign, so both move α the same way (and stop at the same target).

# %%
target = agent.target_entropy
log_alpha = np.array([math.log(alpha)])
gap = float(np.mean(logp_pi + target))
literal = lambda: -math.exp(log_alpha[0]) * gap  # noqa: E731
g_lit = numeric_gradient(literal, log_alpha)[0]
_, g_log = sac.temperature_loss(float(log_alpha[0]), logp_pi, target)
print(f"literal Eq. 5: {g_lit:+.6f} = alpha * {g_log:+.6f} = {alpha * g_log:+.6f}")
assert np.isclose(g_lit, alpha * g_log, rtol=1e-9)

# %% [markdown]
# ## 4. The $-\bar\ell$ term of the log-std's gradient
#
# It is the derivative of the $-\log\sigma$ in $\log\mathcal N(u;\mu,\sigma) =
# -\tfrac12\varepsilon^2 - \log\sigma - \tfrac12\log 2\pi$: a wider Gaussian spreads its mass, so
# every sample's density falls by one unit per unit of $\log\sigma$. With $\varepsilon = 0$ the
# sample sits at $u = \mu$ and does not move with $\sigma$ (the $\bar u\,\sigma\varepsilon$ term
# vanishes), so with $\bar x = 0$, $\bar\ell = 1$: $\overline{\log\sigma} = -1$ exactly, and
# $\bar\rho = -\tfrac{l_{max}-l_{min}}{2}(1-\tanh^2\rho)$.

# %%
mu, raw = np.array([[0.4, -0.7]]), np.array([[0.3, -1.2]])
low, high = np.array([1.0, 6.0]), np.array([4.5, 10.0])
_, _, cache = sg.squashed_gaussian_forward(mu, raw, np.zeros((1, 2)), low, high)
_, d_raw = sg.squashed_gaussian_backward(np.zeros((1, 2)), np.ones(1), cache)
_, dlogstd_draw = sg.bounded_log_std(raw, -5.0, 2.0)
print("d_raw =", d_raw, " -d log_std / d raw =", -dlogstd_draw)
assert np.allclose(d_raw, -dlogstd_draw, rtol=1e-12)


def logp_sum():
    return float(sg.squashed_gaussian_forward(mu, raw, np.zeros((1, 2)), low, high)[1].sum())


assert relative_error(d_raw, numeric_gradient(logp_sum, raw)) < 1e-8

# %% [markdown]
# ## 5. What a recurrent batch trains on
#
# The mask has $T = \text{burn\_in} + \text{seq\_len} = 5$ rows per sequence. Its zeros are:
# the first `burn_in = 2` rows of every sequence (they only warm the GRUs up), and every
# episode's final-observation slot (an episode of $n$ steps has $n + 1$ observations; the last
# has no action, so no transition). The trained transitions are the ones left.

# %%
buf = replay.SequenceReplayBuffer(64, (2,), 1, rng=np.random.default_rng(1))
for e, n in enumerate([5, 3, 6, 4]):
    for t in range(n):
        buf.add(np.array([e, t], np.float32), np.zeros(1), 0.0, np.array([e, t + 1], np.float32),
                False, t == n - 1)
seq = buf.sample_sequences(4, 3, 2)
mask, obs = seq["mask"], seq["obs"]
final_slot = obs[1:, :, 0] != obs[:-1, :, 0]  # the slot before a new episode: no action
expected = np.ones_like(mask)
expected[:2] = 0.0
expected[final_slot] = 0.0
print(f"{int(mask.sum())} of {mask.size} transitions trained on; mask:\n{mask}")
np.testing.assert_array_equal(mask, expected)
assert int(mask.sum()) == 4 * 3 - int(final_slot[2:].sum())
