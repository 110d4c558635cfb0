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
# # 02 · Soft Actor-Critic, one update at a time
#
# The paper (*Real-Time Parameter Control for Trajectory Generation Using Reinforcement
# Learning With Zero-Shot Sim-to-Real Transfer*, IEEE Access, §III-B; `docs/paper.md`) trains
# its agent with **Soft Actor-Critic** (SAC; Haarnoja et al., "Soft Actor-Critic Algorithms and
# Applications", arXiv:1812.05905): an actor $\pi_\phi(u|o)$, two critics
# $Q_{\omega_1}, Q_{\omega_2}$, two slowly-following *target* critics $Q_{\bar\omega_i}$ and a
# temperature $\alpha$. Each of the paper's equations is stated below where it is used, so
# the paper need not be open. This notebook takes SAC apart in the order of the code:
#
# 1. the policy's distribution, a tanh-squashed Gaussian (`ugvlearn.squashed_gaussian`), and
#    its **backward pass**, checked against finite differences;
# 2. **one update** on a tiny feed-forward batch: every equation of the paper's SAC (Eq. 3–5)
#    printed with its numbers beside the `ugvlearn.sac` function that computes it;
# 3. a **recurrent batch with burn-in**, as the rover's GRU agent trains on it
#    (`ugvlearn.replay`);
# 4. the acting loop (`ugvlearn.sac_loop`) learning a pendulum;
# 5. a hand-written rule as the policy's prior (`ugvlearn.rule_prior`).
#
# Everything is imported from `ugvlearn`; nothing is re-defined here, and nothing here runs
# the speed-up code of `ugvlearn.fast`: what you step into in a debugger is the plain code
# you read. Read `ugvlearn/sac.py` top to bottom beside it (`docs/sac-conventions.md` says
# where it follows which library, and why). The exercises at the end have their answers in
# `tutorials/solutions/02_sac.py`.

# %%
import contextlib
import math
import os

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import replay, rule_prior, sac, sac_loop, sac_presets
from ugvlearn import squashed_gaussian as sg
from ugvlearn.gradcheck import numeric_gradient, relative_error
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
# **Math.** The actor network outputs, per action dimension, a mean $\mu$ and a raw log-std
# $\rho$ (each `(..., A)`). The log-std is smoothly bounded,
# $\log\sigma = l_{min} + (l_{max}-l_{min})\,(\tanh\rho + 1)/2$ with $[l_{min}, l_{max}] =
# [-5, 2]$. A sample is reparameterised, squashed and rescaled to the environment's box:
#
# $$u = \mu + \sigma\,\varepsilon,\ \varepsilon\sim\mathcal N(0, 1),\qquad a = \tanh u,\qquad
#   x = \text{low} + (a + 1)\,s,\quad s = (\text{high} - \text{low})/2 .$$
#
# By the change of variables ($dx/du = s\,(1-\tanh^2 u)$ per dimension),
#
# $$\log p(x) = \sum_A \Big[\log\mathcal N(u;\mu,\sigma) - \log(1-\tanh^2 u) - \log s\Big],
#   \qquad \log\mathcal N = -\tfrac12\varepsilon^2 - \log\sigma - \tfrac12\log 2\pi ,$$
#
# a `(...)` array. `ugvlearn` computes $\log(1-\tanh^2u)$ as $2(\log 2 - u -
# \mathrm{softplus}(-2u))$, which stays finite where $\tanh u$ rounds to 1. (The paper's
# rover actions: $v_{max}\in[1, 4.5]$, $a_{max}\in[6, 10]$.)
#
# **Code.** `sg.squashed_gaussian_forward(mu, raw, eps, low, high) -> (x, logp, cache)`.
#
# **Check.** The log-density by hand:

# %%
low, high = np.array([1.0, 6.0]), np.array([4.5, 10.0])
mu, raw, eps = np.array([[0.3, -1.0]]), np.array([[0.0, 0.5]]), np.array([[0.8, -0.2]])
action, logp, cache = sg.squashed_gaussian_forward(mu, raw, eps, low, high)
log_std, _ = sg.bounded_log_std(raw, -5.0, 2.0)
u = mu + np.exp(log_std) * eps
by_hand = np.sum(-0.5 * eps**2 - log_std - 0.5 * math.log(2 * math.pi)
                 - np.log(1 - np.tanh(u) ** 2) - np.log((high - low) / 2))
print("log_std =", log_std, " u =", u, " action (v_max, a_max) =", action)
print(f"log p = {logp[0]:.6f}  (by hand: {by_hand:.6f})")
assert np.isclose(logp[0], by_hand, rtol=1e-12)

# %% [markdown]
# **Why the stable formula.** Written as it reads, $\log(1-\tanh^2u)$ first computes
# $\tanh u$, which rounds to exactly ±1 once $|u|$ is large, and then takes the log of 0:
# $-\infty$, and the actor loss with it. Before that it loses digits, since
# $1 - \tanh^2 u$ cancels. Such $u$ are not rare: $u = \mu + \sigma\varepsilon$ with
# $\sigma$ up to $e^2 \approx 7.4$, and the agent trains in float32. Below, the naive and the
# stable formula against the exact value (the stable one in float64), in float32 and float64.
# Over $|u| \le 12$ in float64 the two differ by less than $10^{-6}$, invisible on a plot of
# the values; the error plot (log scale: the worst error up to each $u$) shows where the naive
# one fails: in float32 it is off by 0.06 at $u = 8$ and $-\infty$ from $u \approx 10$; in
# float64 off by 0.04 at $u = 18$ and $-\infty$ from $u \approx 19$. The stable one stays at
# its dtype's rounding error. Right: what the squash does to a wide Gaussian: the density piles
# up near the bounds, and the $-\log(1-\tanh^2u)$ term accounts for exactly that.

# %%
uu = np.linspace(0.0, 25.0, 2501)
exact = sg.squash_correction(uu)                            # float64, stable: the reference
fig, ax = plt.subplots(1, 3, figsize=(15, 3.8))
ax[0].plot(uu, exact, "k-", lw=3, alpha=0.4, label="stable (both dtypes)")
first_inf = {}
for dt, style in ((np.float32, "r:"), (np.float64, "b--")):
    with np.errstate(divide="ignore"):
        naive = sg.squash_correction_naive(uu.astype(dt)).astype(np.float64)
    first_inf[dt.__name__] = float(uu[np.isneginf(naive)][0])
    worst = np.maximum.accumulate(np.abs(naive - exact))      # inf once naive is -inf
    ax[0].plot(uu, naive, style, label=f"naive, {dt.__name__}")
    ax[1].semilogy(uu, np.where(np.isfinite(worst), worst, np.nan), style,
                   label=f"naive, {dt.__name__}: -inf from u = {first_inf[dt.__name__]:.1f}")
    ax[1].axvline(first_inf[dt.__name__], color=style[0], lw=0.8)
stable32 = sg.squash_correction(uu.astype(np.float32)).astype(np.float64)
ax[1].semilogy(uu[1:], np.maximum.accumulate(np.abs(stable32 - exact))[1:], "g-", lw=3,
               alpha=0.4, label="stable, float32 (float64: the reference)")
ax[0].set(xlabel="u (the correction is even in u)", ylabel="log(1 - tanh² u)",
          title="the correction's values", ylim=(-50, 2))
ax[0].legend(fontsize=8)
ax[1].set(xlabel="u", ylabel="worst |formula - exact| on [0, u]", ylim=(1e-17, 10),
          title="the error (log scale); vertical lines: naive = -inf")
ax[1].legend(fontsize=7)
xs = np.linspace(-0.999, 0.999, 400)[:, None]
for r in (-1.0, 0.3, 1.0):
    dens = np.exp(sg.squashed_gaussian_log_prob(xs, np.zeros((1, 1)), np.full((1, 1), r), [-1],
                                                [1]))
    ax[2].plot(xs[:, 0], dens, label=f"sigma = {math.exp(sg.bounded_log_std(r, -5, 2)[0]):.2f}")
ax[2].set(xlabel="a = tanh(u) (action in [-1, 1])", ylabel="density p(a)",
          title="squashed Gaussian, mu = 0")
ax[2].legend(fontsize=8)
plt.tight_layout()
plt.show()
print("the naive formula is -inf from u =", first_inf)
assert np.all(np.isfinite(sg.squash_correction(uu.astype(np.float32))))
assert 8.0 < first_inf["float32"] < 11.0 and 18.0 < first_inf["float64"] < 20.0
with np.errstate(divide="ignore"):
    small_u = np.abs(sg.squash_correction_naive(uu[uu <= 12]) - exact[uu <= 12]).max()
assert small_u < 1e-6                                        # the old plot's range: no difference

# %% [markdown]
# ## 2 · The squashed Gaussian's backward pass
#
# **Math.** The actor loss reaches the network through both outputs of the sample: the action
# $x$ (through the critics) and $\log p$ (the entropy term). With $\varepsilon$ **held fixed**
# (the reparameterisation trick), $u = \mu + \sigma\varepsilon$ is a smooth function of $\mu$
# and $\log\sigma$, and for a loss $L$ with upstream gradients $\bar x = \partial L/\partial x$
# `(..., A)` and $\bar\ell = \partial L/\partial\log p$ `(...)`:
#
# $$\frac{\partial x}{\partial u} = s\,(1 - a^2), \qquad
#   \frac{\partial \log p}{\partial u} = -\frac{d}{du}\log(1-\tanh^2 u) = 2\tanh u = 2a ,$$
#
# $$\bar u = \bar x\, s\,(1-a^2) + \bar\ell\, 2a, \qquad \bar\mu = \bar u, \qquad
#   \overline{\log\sigma} = \bar u\,\sigma\varepsilon - \bar\ell ,$$
#
# the $-\bar\ell$ from the $-\log\sigma$ in $\log\mathcal N$ (the $-\tfrac12\varepsilon^2$
# term does not move: $\varepsilon$ is fixed). Last, the smooth bound:
# $\bar\rho = \overline{\log\sigma}\cdot\tfrac{l_{max}-l_{min}}{2}(1-\tanh^2\rho)$.
#
# The middle formula is the *squash correction's* gradient: $-\log(1-\tanh^2u)$ grows by
# $2\tanh u$ per unit of $u$, so maximising entropy pushes $u$ back toward 0, away from the
# flat ends of the tanh where the action stops moving.
#
# **Code.** `sg.squashed_gaussian_backward(d_action, d_logp, cache) -> (d_mu, d_raw)`.
#
# **Check.** First the correction's gradient alone, numerically on the stable formula; then
# the whole backward pass against five-point finite differences of
# $L = \sum c_x\, x + \sum c_\ell \log p$, in float64.

# %%
u_grid = np.linspace(-6, 6, 13)
minus_corr = lambda: float(np.sum(-sg.squash_correction(u_grid)))  # noqa: E731
d_corr = numeric_gradient(minus_corr, u_grid)
print("d/du -log(1 - tanh^2 u):", d_corr[::3], " 2 tanh(u):", 2 * np.tanh(u_grid[::3]))
assert relative_error(d_corr, 2 * np.tanh(u_grid)) < 1e-8

rng = np.random.default_rng(3)
mu_b, raw_b, eps_b = rng.normal(size=(3, 4, 2))  # (B=4, A=2) each
c_x, c_l = rng.normal(size=(4, 2)), rng.normal(size=4)


def loss():
    x, lp, _ = sg.squashed_gaussian_forward(mu_b, raw_b, eps_b, low, high)
    return float(np.sum(c_x * x) + np.sum(c_l * lp))


_, _, cache_b = sg.squashed_gaussian_forward(mu_b, raw_b, eps_b, low, high)
d_mu, d_raw = sg.squashed_gaussian_backward(c_x, c_l, cache_b)
err_mu = relative_error(d_mu, numeric_gradient(loss, mu_b))
err_raw = relative_error(d_raw, numeric_gradient(loss, raw_b))
print(f"relative error: d_mu {err_mu:.1e}, d_raw {err_raw:.1e}")
assert err_mu < 1e-7 and err_raw < 1e-7

# %% [markdown]
# ## 3 · One update, step by step
#
# A tiny feed-forward agent (3-D observations, 1-D action in $[-2, 2]$, float64) and a batch of
# three transitions $(o, u, r, o', \text{terminated})$. The replay hands a feed-forward batch
# over as a window of two steps: `obs[0]` is $o$, `obs[1]` is $o'$ (time-major, `(W=2, B, ...)`;
# per-transition arrays are `(T=1, B)`).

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

# %% [markdown]
# In training, batches come from the agent's own replay (`agent.buffer`, section 4), sampled
# by `agent.sample_batch()`. It stores observations in the agent's dtype, so this float64
# agent keeps them exactly; here each transition is stored as an episode of its own:

# %%
for b in range(3):
    agent.buffer.add(batch["obs"][0, b], batch["action"][0, b], batch["reward"][0, b],
                     batch["obs"][1, b], bool(batch["terminated"][0, b]), True)
replayed = agent.sample_batch()
print("replay holds", len(agent.buffer), "transitions in", agent.buffer.obs.dtype,
      "; a sampled batch:", {k: v.shape for k, v in replayed.items()})
assert agent.buffer.obs.dtype == np.float64
stored = {tuple(o) for o in batch["obs"][0]}
assert all(tuple(o) in stored for o in replayed["obs"][0])      # exactly the numbers stored

# %% [markdown]
# **The policy on $o$ and $o'$.** One actor pass over both steps (`sac.policy_on_window`)
# gives $a_\pi$, the policy's action at $o$ (for Eq. 4 and 5), and $a'$ at $o'$ (for the
# target in Eq. 3).

# %%
pi = sac.policy_on_window(agent, batch, eps)
a_pi, logp_pi = pi.action[:1], pi.logp[:1]
a2, logp_a2 = pi.action[1:], pi.logp[1:]
print("a_pi =", a_pi[0, :, 0], " log pi(a_pi|o) =", logp_pi[0])
print("a'   =", a2[0, :, 0], " log pi(a'|o')  =", logp_a2[0])

# %% [markdown]
# **Critic target (Eq. 3).** $y = r + \gamma\,(1-d)\,\big(\min_j Q_{\bar\omega_j}(o', a') -
# \alpha \log\pi(a'|o')\big)$ with $d$ = *terminated* only (a time-limit truncation
# bootstraps). Critics read the action rescaled to $[-1, 1]$ (`agent.normalize`).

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
# y\big)^2$; its gradient w.r.t. each $Q_i$ is $(Q_i - y)/B$, which `sac.backward_q` carries
# into the critic's weights. `sac.compute_loss_q` runs the target critics, `critic_backup`
# and `critic_loss` in one call; it must give the same number.

# %%
q1 = q_of(agent.critic1, batch["obs"][:1], batch["action"])
q2 = q_of(agent.critic2, batch["obs"][:1], batch["action"])
loss_q, dq1, dq2 = sac.critic_loss(q1, q2, backup)
print("Q1(o,u) =", q1[0], " Q2(o,u) =", q2[0], " y =", backup[0])
print(f"J_Q = 0.5 * mean((Q1 - y)^2) + 0.5 * mean((Q2 - y)^2) = {loss_q:.6f}")
assert np.isclose(loss_q, 0.5 * np.mean((q1 - backup) ** 2) + 0.5 * np.mean((q2 - backup) ** 2))
loss_q_net, q_cache = sac.compute_loss_q(agent, batch, pi, alpha)
assert np.isclose(loss_q_net, loss_q, rtol=1e-12)

# %% [markdown]
# **Actor loss (Eq. 4, negated).** $J_\pi = \frac1B\sum_b \big(\alpha \log\pi(a_\pi|o) -
# \min_j Q_{\omega_j}(o, a_\pi)\big)$: its gradient reaches the actor through $\log\pi$ and
# through the critics' *action input* (`sac.backward_pi`; the critics' own weights are not
# changed by it), then through the squashed Gaussian's backward pass of section 2.

# %%
q1_pi = q_of(agent.critic1, batch["obs"][:1], a_pi)
q2_pi = q_of(agent.critic2, batch["obs"][:1], a_pi)
loss_pi, dlogp, dq1_pi, dq2_pi = sac.actor_loss(logp_pi, q1_pi, q2_pi, alpha)
print(f"J_pi = mean({alpha:.2f} * {logp_pi[0]} - min({q1_pi[0]}, {q2_pi[0]})) = {loss_pi:.6f}")
assert np.isclose(loss_pi, np.mean(alpha * logp_pi - np.minimum(q1_pi, q2_pi)))
loss_pi_net, pi_cache = sac.compute_loss_pi(agent, batch, pi, alpha, q_cache.feats)
assert np.isclose(loss_pi_net, loss_pi, rtol=1e-12)

# %% [markdown]
# **Temperature loss (Eq. 5).** The paper's Eq. 5 is $J(\alpha) = \mathbb E\big[-\alpha
# \log\pi(u|o) - \alpha\bar{\mathcal H}\big]$, with a target entropy $\bar{\mathcal H}$ and
# $\log\pi$ held constant. We minimise it on $\log\alpha$ (the skrl / SB3 convention: Adam
# steps $\log\alpha$, so α stays positive):
# $J(\alpha) = -\log\alpha\cdot\frac1B\sum_b(\log\pi(a_\pi|o) + \bar{\mathcal H})$, with
# $\bar{\mathcal H} = -\dim A = -1$ here. Its gradient $-\text{mean}(\log\pi + \bar{\mathcal H})$
# is positive (α falls) when the entropy $-\log\pi$ is above the target (exercise 3 compares
# the two forms).

# %%
loss_a, dlog_alpha = sac.temperature_loss(math.log(alpha), logp_pi, agent.target_entropy)
print(f"entropy estimate {-logp_pi.mean():.4f} vs target {agent.target_entropy}: "
      f"J(alpha) = {loss_a:.6f}, dJ/dlog(alpha) = {dlog_alpha:+.4f}")
assert np.isclose(dlog_alpha, -np.mean(logp_pi + agent.target_entropy))

# %% [markdown]
# **The backward passes, and the whole update.** `backward_q` fills the critics' gradients,
# `backward_pi` the actor's. `sac.compute_losses(agent, batch, eps)` runs all of the above in
# one call and returns an `UpdateRecord` of every number it computed (the target `backup`
# included); `agent.update(batch, eps)` computes the same record, keeps it as
# `agent.last_update`, then applies the gradient step of the paper's Algorithm 1 (§IV-C):
#
# * line 16: update the critics by Eq. 3 (an Adam step on each $\omega_i$);
# * line 17: update the actor by Eq. 4 (an Adam step on $\phi$);
# * line 18: update the temperature by Eq. 5 (an Adam step on $\log\alpha$);
# * line 19: move the target critics, $\bar\omega_i \leftarrow \tau\,\omega_i +
#   (1-\tau)\,\bar\omega_i$ (polyak averaging, $\tau = 0.005$).
#
# All three losses are computed from the same parameters before any step. Given the same
# `eps`, the update is the one printed above.

# %%
sac.backward_q(agent, q_cache)
sac.backward_pi(agent, pi, pi_cache)
g_actor = agent.actor.grads["head.0.weight"].copy()
record = sac.compute_losses(agent, batch, eps)
print({k: round(v, 6) for k, v in record.scalars(batch["mask"]).items()})
assert np.isclose(record.loss_q, loss_q) and np.isclose(record.loss_pi, loss_pi)
assert np.isclose(record.loss_alpha, loss_a)
np.testing.assert_allclose(record.backup, backup, rtol=1e-12)
np.testing.assert_array_equal(agent.actor.grads["head.0.weight"], g_actor)

targ_before = agent.critic1_targ.params["head.0.weight"].copy()
agent.update(batch, eps)
np.testing.assert_array_equal(agent.last_update.backup, record.backup)  # the same update
online = agent.critic1.params["head.0.weight"]
moved = agent.critic1_targ.params["head.0.weight"] - targ_before
print("target moved by tau * (online - target):",
      np.allclose(moved, cfg.tau * (online - targ_before)))
assert np.allclose(moved, cfg.tau * (online - targ_before))

# %% [markdown]
# **Stepping through an update in pdb.** Every number above is a local variable of a plain
# function in `ugvlearn/sac.py`, so a debugger shows it where it is computed. Give pdb the
# breakpoint by *absolute* path: under an editable install (`pip install -e .`)
# `b ugvlearn/sac.py:NN` is looked up relative to `sys.path` and fails. Find the line with
# `inspect` (line numbers move when the file changes), then in a notebook cell or a script:
#
# ```
# import pdb
# pdb.runcall(sac.compute_losses, agent, batch, eps)   # stops at its first line
# (Pdb) b /abs/path/to/ugvlearn/sac.py:NN               # the line printed below
# (Pdb) c                                               # continue to the breakpoint
# (Pdb) p backup                                        # Eq. 3's target, (T, B)
# (Pdb) n                                               # next line; s steps into critic_loss
# (Pdb) c                                               # run to the end
# ```
#
# Here pdb reads those commands from a script instead of the keyboard, so the notebook runs
# through; the check is that what pdb printed is the update's own target.

# %%
import ast  # noqa: E402
import inspect  # noqa: E402
import io  # noqa: E402
import pdb  # noqa: E402

lines, first = inspect.getsourcelines(sac.compute_loss_q)
line = first + next(i for i, text in enumerate(lines) if "critic_loss(" in text)
where = f"{inspect.getsourcefile(sac)}:{line}"           # absolute, whatever the install
print("breakpoint", where, "\n  ", lines[line - first].strip())
commands = [f"break {where}", "continue", "p backup.tolist()", "where", "continue"]
transcript = io.StringIO()
debugger = pdb.Pdb(stdin=io.StringIO("\n".join(commands) + "\n"), stdout=transcript,
                   readrc=False)
stepped = debugger.runcall(sac.compute_losses, agent, batch, eps)
debugger.clear_all_breaks()
print(transcript.getvalue())
printed = next(ast.literal_eval(text[text.index("[["):])
               for text in transcript.getvalue().splitlines() if "[[" in text)
np.testing.assert_allclose(printed, stepped.backup, rtol=1e-12)   # pdb saw the real target

# %% [markdown]
# ## 4 · A recurrent batch with burn-in
#
# **Math.** The rover's actor and critics carry a GRU state $h_t$ over the episode, so they
# train on *sequences*. A replayed window holds $W = \text{burn\_in} + \text{seq\_len} + 1$
# consecutive observations, `obs (W, B, ...)`, and $T = W - 1$ transitions `(T, B)`. The GRUs
# start the window from $h = 0$ (nothing is stored per step), run over the first `burn_in`
# steps only to warm their state up, and then every loss of section 3 is the
# **mask-weighted** mean over the trained steps:
#
# $$J = \frac{\sum_{t,b} m_{tb}\, \ell_{tb}}{\sum_{t,b} m_{tb}}, \qquad m_{tb} = 0
#   \text{ for } t < \text{burn\_in} \text{ and where slot } t \text{ has no action}$$
#
# (an episode's final observation). Where a new episode begins inside the window,
# `starts[t, b]` is True and the GRUs zero their state there.
#
# **Code.** `replay.SequenceReplayBuffer.sample_sequences(B, seq_len, burn_in)` returns that
# batch; `sac.compute_losses` takes it unchanged.
#
# **Check.** Fill a buffer with short episodes whose observation is (episode, step), sample,
# and look.

# %%
buf = replay.SequenceReplayBuffer(64, (2,), 1, rng=np.random.default_rng(1))
for e, n in enumerate([5, 3, 6, 4]):
    for t in range(n):
        buf.add(np.array([e, t], np.float32), np.zeros(1), 0.0, np.array([e, t + 1], np.float32),
                False, t == n - 1)
burn_in, seq_len = 2, 3
seq = buf.sample_sequences(4, seq_len, burn_in)
W = burn_in + seq_len + 1
print("obs", seq["obs"].shape, " mask", seq["mask"].shape, " starts", seq["starts"].shape)
print("episode of each slot (W x B):\n", seq["obs"][:, :, 0])
print("starts:\n", seq["starts"].astype(int))
print("mask (T x B):\n", seq["mask"])
assert seq["obs"].shape == (W, 4, 2) and seq["mask"].shape == (W - 1, 4)
assert np.all(seq["mask"][:burn_in] == 0) and np.all(seq["starts"][0])
new_episode = seq["obs"][1:, :, 0] != seq["obs"][:-1, :, 0]
assert np.all(seq["starts"][1:][new_episode])  # the GRU is reset wherever an episode begins
assert np.all(seq["mask"][new_episode] == 0)  # the final observation before it has no action

# %% [markdown]
# Now a small GRU agent on a hand-made window (float64). The burn-in steps carry no loss, yet
# their observations reach the trained steps through the GRU; and the gradient of the actor
# loss still matches finite differences through the sequence, the reset and the mask.

# %%
gru = sac.SACAgent((3,), [-1.0, 0.0], [1.0, 2.0],
                   sac.SACConfig(fc=(5,), gru_hidden=4, head=(3,), dtype="float64", alpha0=0.3))
rng = np.random.default_rng(12)
W, B = 6, 3
win = {"obs": rng.normal(size=(W, B, 3)), "action": rng.uniform(-1, 2, size=(W - 1, B, 2)),
       "reward": rng.normal(size=(W - 1, B)), "terminated": np.zeros((W - 1, B)),
       "starts": np.zeros((W, B), bool), "mask": np.ones((W - 1, B))}
win["starts"][0] = True
win["mask"][:2] = 0.0  # burn_in = 2
eps_w = rng.normal(size=(W, B, 2))
ref = sac.compute_losses(gru, win, eps_w)
g = gru.actor.grads["gru.weight_hh"].copy()
no_burn_loss = dict(win, reward=win["reward"].copy())
no_burn_loss["reward"][:2] += 100.0  # burn-in rewards are not trained on ...
assert sac.compute_losses(gru, no_burn_loss, eps_w).loss_q == ref.loss_q
warm = dict(win, obs=win["obs"].copy())
warm["obs"][:2] += 1.0  # ... but burn-in observations warm the state the trained steps see
assert sac.compute_losses(gru, warm, eps_w).loss_pi != ref.loss_pi
w_h = gru.actor.params["gru.weight_hh"]
num = numeric_gradient(lambda: sac.compute_losses(gru, win, eps_w).loss_pi, w_h)
print(f"actor GRU weights: relative error of dJ_pi/dW_hh {relative_error(g, num):.1e}")
assert relative_error(g, num) < 1e-6

# %% [markdown]
# ## 5 · The acting loop: learning Pendulum
#
# `ugvlearn.pendulum.Pendulum` has Gymnasium Pendulum-v1's dynamics and reward (a random
# policy scores about −1200 per 200-step episode; the swing-up is around −150).
# `sac_loop.learn_episode` is Algorithm 1's loop over the steps of an episode: the action
# $u_t$ from the actor (line 9); the environment's step, which for the rover is plan, drive
# and observe (lines 10–13); store $(o_t, u_t, r_t, o_{t+1})$ in the replay (line 14); the
# gradient step of section 3 (lines 16–19). For the first `learning_starts = 1000` steps it
# acts uniformly at random and does not update, so the first 5 episodes are a random policy's.
# `sac_loop.learn` runs it episode after episode (`ugvlearn.train` runs the same function on
# the rover). Full size: 15,000 steps (about half a minute); with `UGVLEARN_SMALL=1`, 6,000
# steps (about 12 s), enough for the same story: the first episodes after `learning_starts`
# are no better than random (about −1200) while the critics learn, then within some 15
# episodes the returns climb to the swing-up's (above −200) and stay there, with an
# occasional bad episode.

# %%
steps = 6_000 if SMALL else 15_000
learning_starts = 1000
env = Pendulum()
pend = sac.SACAgent(env.observation_space.shape, env.action_space.low, env.action_space.high,
                    sac_presets.pendulum_config(seed=0, learning_starts=learning_starts))
with one_thread:
    log = sac_loop.learn(pend, env, steps)
returns = np.array(log.episode_returns)
random_return = returns[:learning_starts // 200].mean()      # episodes of uniform actions
last = np.median(returns[-10:])
plt.figure(figsize=(10, 3.5))
plt.plot(log.episode_end_steps, returns, "o-", label="SAC, one episode = 200 steps")
plt.axhline(random_return, color="r", ls=":",
            label=f"random policy (episodes 1-5): {random_return:.0f}")
plt.axhline(-200, color="gray", ls="--", label="swung up and held: above -200")
plt.axvline(learning_starts, color="k", lw=0.8, label="learning_starts: updates begin")
plt.xlabel("environment steps")
plt.ylabel("episode return")
plt.title("SAC on Pendulum")
plt.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))       # beside the data
plt.tight_layout()
plt.show()
print("episode returns:", np.round(returns, 0))
print(f"random policy {random_return:.0f}; median of the last 10 episodes {last:.0f}")
assert len(returns) == steps // 200
assert pend.updates == steps - learning_starts + 1  # one update per step from then on
assert -1500 < random_return < -900 and last > -400       # measured: -1217, then -130

# %% [markdown]
# ## 6 · A rule as the policy's prior
#
# A hand-written rule can give SAC a place to start and a pull back toward it
# (`ugvlearn.rule_prior`). The rule here reads the last channel of an image observation: K
# bands of ±1, band k all +1 where the rule's k-th test passes (on the rover, the verdict
# channel of tutorial 05: is the plan at the k-th speed safe?). Its choice is then one of
# K + 1 actions, a table $T$: row k where band k is the first to read +1, row K where none
# does. The agent offsets its Gaussian mean by the table's atanh, before the squash:
#
# $$\mu(o) = \mathrm{actor}(o)_\mu + \operatorname{atanh} T_{k(o)}$$
#
# so an actor whose output is zero acts the table. The offset is a constant of $o$: the
# backward pass is as before. A start alone is soon forgotten, so Eq. 4 gains a penalty on the
# residual, $\lambda\,\mathrm{mean}_w |\mathrm{actor}(o)_\mu|^2$ (`SACConfig.prior_weight`):
# RL leaves the rule only where the critic's gain outweighs it. `SACConfig.actor_starts`
# holds the actor still for the first updates, while the critics learn.
#
# **Check.** Three observations, their bands (+1, −1), (−1, +1) and (−1, −1), and an actor
# whose weights are all zero: it acts rows 0, 1 and 2. Then the penalty's gradient, $2\lambda
# r / n$ over the $n$ trained steps.

# %%
table = ((0.9, -0.5), (0.0, -0.5), (-0.9, -0.5))
prior_agent = sac.SACAgent((2, 12, 12), [-1.0, -1.0], [1.0, 1.0], sac.SACConfig(
    conv=True, channels=(2,), kernels=(3,), strides=(1,), fc=(4,), prior_table=table,
    prior_weight=0.01, dtype="float64"))
for v in prior_agent.actor.params.values():
    v[...] = 0.0
bands = -np.ones((3, 2, 12, 12))
bands[0, -1, :6] = 1.0                       # band 0 passes
bands[1, -1, 6:] = 1.0                       # band 1 only
action, _ = prior_agent.act(bands, deterministic=True)
print("first band that reads +1:", rule_prior.first_safe_band(bands, 2))
print("actions:\n", action)
assert np.allclose(action, table)
residual, mask = np.full((2, 3, 2), 0.5), np.ones((2, 3))
loss, d_residual = rule_prior.penalty(residual, 0.01, mask)
print(f"penalty {loss:.4f}, its gradient {d_residual[0, 0]}")
assert math.isclose(loss, 0.01 * 0.25 * 2) and np.allclose(d_residual, 2 * 0.01 * 0.5 / 6)

# %% [markdown]
# A pull is two-sided: it holds the actor back from going slower than the rule as much as
# from going faster. A *ceiling* prices only the step up: a second table $C$ of the same
# outcomes, and $\lambda_c\,\mathrm{mean}_w |\max(0, \mu(o) - \operatorname{atanh}
# C_{k(o)})|^2$ in Eq. 4 (`SACConfig.ceiling_table`, `ceiling_weight`; an entry of 1 is no
# ceiling). `rule_prior.pull` adds both, here with $\lambda = 0$ and $\lambda_c = 1$.
# **Check**, with the first action capped at 0 where band 0 passes and uncapped elsewhere:
# only the mean above its ceiling costs anything.

# %%
ceiling = rule_prior.check_table(
    ((0.0, 1.0), (1.0, 1.0), (1.0, 1.0)), (2, 12, 12), 2, name="ceiling_table")
mu_table = rule_prior.mean_offset(bands[None], prior_agent.prior_table)  # (1, 3, 2): mu at r = 0
loss, d_mu = rule_prior.pull(np.zeros((1, 3, 2)), mu_table, bands[None], ceiling, 0.0, 1.0,
                             np.ones((1, 3)))
print(f"mu {mu_table[0, :, 0].round(3)}: ceiling penalty {loss:.4f}, gradient {d_mu[0, :, 0]}")
assert math.isclose(loss, np.arctanh(0.9) ** 2 / 3) and np.all(d_mu[0, 1:] == 0)

# %% [markdown]
# ## Summary
#
# * The policy is a tanh-squashed Gaussian rescaled to the action box; its log-density uses
#   the stable correction $2(\log 2 - u - \mathrm{softplus}(-2u))$ and includes $-\log s$.
#   Its backward pass holds $\varepsilon$ fixed; the correction's gradient is $2\tanh u$.
# * One update: target $y$ (Eq. 3, masked by *terminated* only) → critic loss (Eq. 3,
#   `compute_loss_q` / `backward_q`) → actor loss through the critics' action input (Eq. 4,
#   `compute_loss_pi` / `backward_pi`) → temperature loss on $\log\alpha$ (Eq. 5) → Adam and
#   polyak (`SACAgent.update`).
# * The recurrent agent trains on windows of `burn_in + seq_len + 1` observations: the GRUs
#   start from zero, warm up over masked burn-in steps and reset at episode starts; every loss
#   is a mask-weighted mean.
# * A rule can be the policy's prior: its table offsets the mean before the squash, a
#   penalty on the residual keeps the actor near it, and a ceiling prices only the mean above
#   a second table (`rule_prior.pull`).
# * `pdb.runcall` with a breakpoint by absolute path stops inside any of these functions.
#
# ## What you should now be able to do
#
# * compute each term of Eq. 3–5 for a batch by hand and say which way each gradient moves
#   its parameter (exercises 1 and 3);
# * say why a truncated transition bootstraps and a terminated one does not (exercise 2);
# * derive the squashed Gaussian's backward pass, term by term (exercise 4);
# * read a recurrent batch's `starts` and `mask` and count what it trains on (exercise 5).
#
# ## Exercises
#
# Answers, each checked by an assert: `tutorials/solutions/02_sac.py`.
#
# 1. Set a *high* target entropy (e.g. `+3`) and predict the sign of $dJ/d\log\alpha$ for the
#    batch of section 3. Check with `sac.temperature_loss`.
# 2. Make transition 1 *truncated* instead of terminated: what must `critic_backup` receive?
#    Compute its target and compare with $r + \gamma(\ldots)$ by hand.
# 3. Eq. 5 as printed is $J = -\alpha\,\text{mean}(\log\pi + \bar{\mathcal H})$, on $\alpha$
#    itself. Show (numerically) that its gradient w.r.t. $\log\alpha$ is $\alpha$ times the
#    one `sac.temperature_loss` returns, so both move α the same way.
# 4. In section 2's backward pass, the log-std's gradient has a term $-\bar\ell$. Which term of
#    $\log p$ does it come from? Check it: with $\bar x = 0$, $\bar\ell = 1$ and
#    $\varepsilon = 0$, what is $\overline{\log\sigma}$?
# 5. How many transitions does a batch of section 4 train on? Count them from the mask of
#    `buf.sample_sequences(4, 3, 2)` and explain each zero.
