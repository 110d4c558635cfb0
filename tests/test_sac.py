"""Unit tests of ugvlearn.sac and its parts (squashed_gaussian, replay, critic, rule_prior,
plumbing.checkpoint, sac_presets, sac_loop, atomic) and of ugvlearn.pendulum: math, gradients,
replay, checkpoints."""

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ugvlearn import critic, optim, replay, rule_prior, sac, sac_loop, sac_presets
from ugvlearn import squashed_gaussian as sg
from ugvlearn.pendulum import Pendulum
from ugvlearn.plumbing import atomic
from ugvlearn.plumbing import checkpoint as sac_checkpoint

pytestmark = pytest.mark.usefixtures("one_blas_thread")


# ============================================================================ squashed Gaussian


def test_stable_and_naive_squash_correction_agree():
    u = np.linspace(-10, 10, 2001)
    np.testing.assert_allclose(sg.squash_correction(u), sg.squash_correction_naive(u),
                               rtol=1e-6, atol=1e-6)
    # beyond that the naive formula breaks down, the stable one does not
    big = np.array([-30.0, 30.0])
    with np.errstate(divide="ignore"):
        assert np.all(np.isinf(sg.squash_correction_naive(big)))
    np.testing.assert_allclose(sg.squash_correction(big), 2 * (math.log(2) - 30), rtol=1e-12)


def test_log_prob_is_the_density_of_the_rescaled_action():
    """exp(logp) integrates to 1 over [low, high], matches the change-of-variables density
    computed with a numeric derivative, and matches a histogram of samples."""
    rng = np.random.default_rng(0)
    low, high = np.array([1.0]), np.array([4.5])
    mu, raw = np.array([[0.4]]), np.array([[0.3]])
    # density on a grid of actions
    grid = np.linspace(low[0], high[0], 200_001)[1:-1]
    logp = sg.squashed_gaussian_log_prob(grid[:, None], mu, raw, low, high)
    dens = np.exp(logp)
    assert abs(np.trapezoid(dens, grid) - 1.0) < 1e-4
    # change of variables with a numeric Jacobian: p(x) = N(u) / (dx/du)
    log_std, _ = sg.bounded_log_std(raw[0, 0], -5.0, 2.0)
    sigma = math.exp(log_std)
    scale = (high[0] - low[0]) / 2
    u = np.arctanh((grid - low[0]) / scale - 1)
    h = 1e-6
    dxdu = (scale * (np.tanh(u + h) - np.tanh(u - h))) / (2 * h)
    normal = np.exp(-0.5 * ((u - mu[0, 0]) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
    inner = slice(1000, -1000)  # away from the edges where dx/du underflows
    np.testing.assert_allclose(dens[inner], (normal / dxdu)[inner], rtol=1e-5)
    # samples from the forward pass follow the same density
    eps = rng.standard_normal((200_000, 1))
    act, logp_s, _ = sg.squashed_gaussian_forward(np.repeat(mu, len(eps), 0),
                                                   np.repeat(raw, len(eps), 0), eps, low, high)
    np.testing.assert_allclose(logp_s, sg.squashed_gaussian_log_prob(act, mu, raw, low, high),
                               atol=1e-6)
    hist, edges = np.histogram(act[:, 0], bins=20, range=(low[0], high[0]), density=True)
    which = np.digitize(grid, edges) - 1  # the density averaged over each bin
    ref = np.array([np.trapezoid(dens[which == i], grid[which == i]) for i in range(20)])
    np.testing.assert_allclose(hist, ref / np.diff(edges), rtol=0.05, atol=0.01)


def test_log_prob_sums_over_action_dimensions_and_includes_log_scale():
    rng = np.random.default_rng(1)
    low, high = np.array([1.0, 6.0]), np.array([4.5, 10.0])
    mu, raw, eps = rng.normal(size=(3, 5, 2))
    _, logp, _ = sg.squashed_gaussian_forward(mu, raw, eps, low, high)
    per_dim = [sg.squashed_gaussian_forward(mu[:, i:i + 1], raw[:, i:i + 1], eps[:, i:i + 1],
                                             low[i:i + 1], high[i:i + 1])[1] for i in range(2)]
    np.testing.assert_allclose(logp, per_dim[0] + per_dim[1], rtol=1e-12)
    _, logp_unit, _ = sg.squashed_gaussian_forward(mu, raw, eps, -np.ones(2), np.ones(2))
    np.testing.assert_allclose(logp, logp_unit - np.log(1.75) - np.log(2.0), rtol=1e-12)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_actions_stay_inside_the_box_even_when_saturated(dtype):
    rng = np.random.default_rng(2)
    low, high = np.array([1.0, 6.0], dtype), np.array([4.5, 10.0], dtype)
    mu = (rng.normal(size=(1000, 2)) * 50).astype(dtype)
    raw = (rng.normal(size=(1000, 2)) * 5).astype(dtype)
    eps = rng.normal(size=(1000, 2)).astype(dtype)
    act, logp, _ = sg.squashed_gaussian_forward(mu, raw, eps, low, high)
    assert np.all(act >= low) and np.all(act <= high)
    assert np.all(np.isfinite(logp))
    det, _, _ = sg.squashed_gaussian_forward(mu, raw, np.zeros_like(eps), low, high)
    np.testing.assert_allclose(det, low + (np.tanh(mu) + 1) * (high - low) / 2, rtol=1e-6)


def test_log_std_is_smoothly_bounded():
    raw = np.linspace(-50, 50, 101)
    log_std, d = sg.bounded_log_std(raw, -5.0, 2.0)
    assert log_std.min() >= -5.0 and log_std.max() <= 2.0
    assert np.all(np.diff(log_std) >= 0) and np.all(d >= 0)
    assert sg.bounded_log_std(np.array(0.0), -5.0, 2.0)[0] == pytest.approx(-1.5)


def _num_grad(f, x, h=1e-6):
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        old = x[i]
        x[i] = old + h
        fp = f()
        x[i] = old - h
        fm = f()
        x[i] = old
        g[i] = (fp - fm) / (2 * h)
    return g


def _rel_err(a, b):
    return np.linalg.norm(a - b) / max(np.linalg.norm(a) + np.linalg.norm(b), 1e-12)


def test_squashed_gaussian_backward_matches_finite_differences():
    rng = np.random.default_rng(3)
    low, high = np.array([-2.0, 6.0]), np.array([2.0, 10.0])
    mu, raw, eps = rng.normal(size=(3, 4, 3, 2))
    ca, cl = rng.normal(size=(4, 3, 2)), rng.normal(size=(4, 3))

    def loss():
        act, logp, _ = sg.squashed_gaussian_forward(mu, raw, eps, low, high)
        return float(np.sum(ca * act) + np.sum(cl * logp))

    _, _, cache = sg.squashed_gaussian_forward(mu, raw, eps, low, high)
    d_mu, d_raw = sg.squashed_gaussian_backward(ca, cl, cache)
    assert _rel_err(d_mu, _num_grad(loss, mu)) < 1e-7
    assert _rel_err(d_raw, _num_grad(loss, raw)) < 1e-7


# ============================================================================ losses


def test_backup_masks_terminated_only():
    r, q1, q2, logp = (np.array([1.0, 1.0]), np.array([10.0, 10.0]), np.array([12.0, 8.0]),
                       np.array([-1.0, -1.0]))
    b = sac.critic_backup(r, np.array([0.0, 0.0]), q1, q2, logp, alpha=0.5, gamma=0.9)
    np.testing.assert_allclose(b, [1 + 0.9 * (10 + 0.5), 1 + 0.9 * (8 + 0.5)])
    b = sac.critic_backup(r, np.array([1.0, 0.0]), q1, q2, logp, alpha=0.5, gamma=0.9)
    np.testing.assert_allclose(b, [1.0, 1 + 0.9 * 8.5])
    with pytest.raises(ValueError, match="shapes"):  # (B, 1) vs (B,) would broadcast to B x B
        sac.critic_backup(r[:, None], r, q1, q2, logp, 0.5, 0.9)


def test_critic_and_actor_loss_gradients():
    rng = np.random.default_rng(4)
    q1, q2, y, logp = rng.normal(size=(4, 6, 5))
    w = (rng.random((6, 5)) > 0.3).astype(float)
    loss, dq1, dq2 = sac.critic_loss(q1, q2, y, w)
    assert loss == pytest.approx(0.5 * (np.sum(w * (q1 - y) ** 2) + np.sum(w * (q2 - y) ** 2))
                                 / w.sum())
    assert _rel_err(dq1, _num_grad(lambda: sac.critic_loss(q1, q2, y, w)[0], q1)) < 1e-8
    assert _rel_err(dq2, _num_grad(lambda: sac.critic_loss(q1, q2, y, w)[0], q2)) < 1e-8
    f = lambda: sac.actor_loss(logp, q1, q2, 0.3, w)[0]  # noqa: E731
    _, dlogp, dq1p, dq2p = sac.actor_loss(logp, q1, q2, 0.3, w)
    assert _rel_err(dlogp, _num_grad(f, logp)) < 1e-8
    assert _rel_err(dq1p, _num_grad(f, q1)) < 1e-8
    assert _rel_err(dq2p, _num_grad(f, q2)) < 1e-8
    assert np.all((dq1p != 0) == ((q1 <= q2) & (w > 0)))


def test_alpha_falls_above_the_target_entropy_and_rises_below():
    target = -2.0
    for entropy, direction in ((4.0, -1), (-6.0, +1)):
        log_alpha = np.array([math.log(0.2)])
        grad = np.zeros(1)
        opt = optim.Adam({"a": log_alpha}, {"a": grad}, lr=1e-2)
        logp = np.full(64, -entropy)
        start = log_alpha[0]
        for _ in range(20):
            _, grad[0] = sac.temperature_loss(float(log_alpha[0]), logp, target)
            opt.step()
        assert np.sign(log_alpha[0] - start) == direction
    # the gradient is the derivative of the loss
    logp = np.random.default_rng(5).normal(size=10)
    la = np.array([0.3])
    loss, g = sac.temperature_loss(0.3, logp, target)
    num = _num_grad(lambda: sac.temperature_loss(float(la[0]), logp, target)[0], la)
    assert g == pytest.approx(num[0], rel=1e-7)


def test_polyak_moves_the_target_a_fraction_tau():
    rng = np.random.default_rng(6)
    online = {"w": rng.normal(size=(3, 4)), "b": rng.normal(size=4)}
    target = {"w": rng.normal(size=(3, 4)), "b": rng.normal(size=4)}
    before = {k: v.copy() for k, v in target.items()}
    w_ref = target["w"]
    optim.polyak_update(target, online, 0.005)
    assert target["w"] is w_ref  # in place
    for k in online:
        np.testing.assert_allclose(target[k] - before[k], 0.005 * (online[k] - before[k]),
                                   rtol=1e-10, atol=1e-14)
    optim.polyak_update(target, online, 1.0)
    for k in online:
        np.testing.assert_array_equal(target[k], online[k])


# ============================================================================ replay


def _fill(buf, episode_lengths, obs_dim=2, terminate_every_other=True):
    """Write episodes whose observations encode (episode, step); returns the transitions."""
    transitions = []
    for e, n in enumerate(episode_lengths):
        for t in range(n):
            obs = np.array([e, t], np.float32)[:obs_dim]
            nxt = np.array([e, t + 1], np.float32)[:obs_dim]
            term = terminate_every_other and e % 2 == 1 and t == n - 1
            trunc = not term and t == n - 1
            buf.add(obs, np.array([e + t / 100], np.float32), float(e * 1000 + t), nxt,
                    term, trunc)
            transitions.append((obs, nxt, term))
    return transitions


def test_flat_replay_returns_true_transitions_and_stores_each_observation_once():
    buf = replay.ReplayBuffer(50, (2,), 1, rng=np.random.default_rng(0))
    _fill(buf, [7, 5, 30, 12, 9])  # 63 steps + 5 final slots > 50: wraps
    assert not hasattr(buf, "next_obs")
    assert buf.obs.shape == (50, 2)
    b = buf.sample(4000)
    assert b["obs"].shape == (2, 4000, 2) and b["action"].shape == (1, 4000, 1)
    o, o2 = b["obs"][0], b["obs"][1]
    e, t = o[:, 0], o[:, 1]
    np.testing.assert_array_equal(o2[:, 0], e)  # same episode
    np.testing.assert_array_equal(o2[:, 1], t + 1)  # the next step
    np.testing.assert_allclose(b["reward"][0], e * 1000 + t)
    np.testing.assert_allclose(b["action"][0, :, 0], e + t / 100, rtol=1e-6)
    assert np.all(b["mask"] == 1)
    lengths = {0: 7, 1: 5, 2: 30, 3: 12, 4: 9}
    last = np.array([t_ == lengths[int(e_)] - 1 for e_, t_ in zip(e, t)])
    np.testing.assert_array_equal(b["terminated"][0] == 1, last & (e % 2 == 1))
    # only transitions still stored are returned: the oldest ones were overwritten
    assert e.min() >= 2
    assert len(np.unique(b["index"][0])) == len(buf)


def test_replay_int8_storage_is_exact_and_refuses_lossy_values():
    buf = replay.ReplayBuffer(10, (2, 3, 3), 2, obs_dtype=np.int8, rng=np.random.default_rng(0))
    o = np.zeros((2, 3, 3), np.float32)
    o[0, 1, 1], o[1, 0, 2] = 1, -1
    buf.add(o, np.zeros(2), 0.0, -o, False, False)
    assert buf.obs.dtype == np.int8 and buf.obs.nbytes == 10 * 18
    b = buf.sample(3)
    np.testing.assert_array_equal(b["obs"][0, 0], o)
    np.testing.assert_array_equal(b["obs"][1, 0], -o)
    with pytest.raises(ValueError, match="not exact"):
        buf.add(o, np.zeros(2), 0.0, o + 0.5, False, False)
    assert len(buf) == 1 and buf.head == 1  # a refused step leaves the buffer as it was


def test_the_agent_stores_observations_in_its_own_dtype_unless_told():
    """A float64 agent (gradient checks, tutorial 02) keeps float64 observations exactly; a
    float32 one stores float32; an explicit ``obs_dtype`` wins."""
    o = np.array([0.1, 1 / 3, np.pi])                    # not exact in float32
    for dtype, obs_dtype, want in (("float64", None, np.float64), ("float32", None, np.float32),
                                   ("float64", "float32", np.float32)):
        cfg = sac.SACConfig(fc=(4,), dtype=dtype, obs_dtype=obs_dtype, buffer_size=8)
        agent = sac.SACAgent((3,), [-1.0], [1.0], cfg)
        assert agent.buffer.obs.dtype == want
        if want == np.float64:
            agent.buffer.add(o, [0.0], 0.0, 2 * o, False, False)
            np.testing.assert_array_equal(agent.buffer.sample(1, np.float64)["obs"][:, 0],
                                          [o, 2 * o])
        else:
            with pytest.raises(ValueError, match="not exact in float32"):
                agent.buffer.add(o, [0.0], 0.0, 2 * o, False, False)


@pytest.mark.parametrize("burn_in", [0, 3])
def test_sequences_never_cross_episodes_without_reset_nor_the_write_position(burn_in):
    rng = np.random.default_rng(7)
    buf = replay.SequenceReplayBuffer(64, (2,), 1, rng=rng)
    lengths = list(rng.integers(1, 12, size=40))
    _fill(buf, lengths)
    L = 5
    b = buf.sample_sequences(500, L, burn_in)
    W = burn_in + L + 1
    idx = b["index"]
    assert idx.shape == (W, 500) and b["obs"].shape == (W, 500, 2)
    assert b["mask"].shape == b["reward"].shape == (W - 1, 500)
    times = buf.time[idx]
    # consecutive writes in time order, so never across the write position (where the newest
    # slot meets the oldest) and never into a slot written later
    assert np.all(np.diff(times, axis=0) == 1)
    assert np.all(times <= buf.time[buf.head])
    starts, ep = b["starts"], buf.episode[idx]
    assert np.all(starts[0])
    changed = ep[1:] != ep[:-1]
    assert np.all(starts[1:][changed])  # a new episode always resets the hidden state
    assert np.all(b["obs"][1:, :, 1][changed] == 0)  # ... and really is its first step
    # the final observation of an episode has no action: it is masked, as is the burn-in
    assert np.all(b["mask"][:burn_in] == 0)
    np.testing.assert_array_equal(b["mask"][burn_in:] == 1, buf.valid[idx[:-1]][burn_in:])
    assert changed.any() and (b["mask"] == 0).any()
    # every trained transition's next observation is its successor in the same episode
    tr = b["mask"] == 1
    assert np.all(ep[1:][tr] == ep[:-1][tr])
    assert np.all(b["obs"][1:, :, 1][tr] == b["obs"][:-1, :, 1][tr] + 1)


@settings(max_examples=60, deadline=None)
@given(capacity=st.integers(8, 60), lengths=st.lists(st.integers(1, 15), min_size=1,
                                                      max_size=30),
       seq_len=st.integers(1, 4), burn_in=st.integers(0, 2), seed=st.integers(0, 1000))
def test_sequence_sampling_invariants_property(capacity, lengths, seq_len, burn_in, seed):
    buf = replay.SequenceReplayBuffer(capacity, (2,), 1, rng=np.random.default_rng(seed))
    _fill(buf, lengths)
    W = burn_in + seq_len + 1
    if buf.n_slots < W:
        with pytest.raises(ValueError):
            buf.sample_sequences(4, seq_len, burn_in)
        return
    b = buf.sample_sequences(50, seq_len, burn_in)
    idx = b["index"]
    assert np.all(np.diff(buf.time[idx], axis=0) == 1)  # contiguous, never across the head
    ep = buf.episode[idx]
    assert np.all(b["starts"][1:][ep[1:] != ep[:-1]])
    tr = b["mask"] == 1
    assert np.all(ep[1:][tr] == ep[:-1][tr])
    assert np.all(b["obs"][1:, :, 1][tr] == b["obs"][:-1, :, 1][tr] + 1)
    f = buf.sample(20)  # flat: true (o, o') pairs
    assert np.all(f["obs"][1, :, 1] == f["obs"][0, :, 1] + 1)
    assert np.all(f["obs"][1, :, 0] == f["obs"][0, :, 0])


def test_sequence_buffer_before_it_wraps_and_too_short():
    buf = replay.SequenceReplayBuffer(100, (2,), 1, rng=np.random.default_rng(8))
    _fill(buf, [3])
    with pytest.raises(ValueError, match="fewer than a window"):
        buf.sample_sequences(2, 4, 0)
    _fill(buf, [4])
    b = buf.sample_sequences(200, 4, 0)  # 9 slots written, windows of 5
    assert b["index"].min() >= 0 and b["index"].max() <= buf.head


def test_replay_state_round_trip_continues_identically():
    a = replay.SequenceReplayBuffer(30, (2,), 1, rng=np.random.default_rng(8))
    _fill(a, [7, 9, 12])  # wraps the circular buffer
    arrays, scalars = a.state()
    b = replay.SequenceReplayBuffer(30, (2,), 1, rng=np.random.default_rng(99))
    b.load_state({k: v.copy() for k, v in arrays.items()}, json.loads(json.dumps(scalars)))
    sa, sb = a.sample_sequences(5, 3, 1), b.sample_sequences(5, 3, 1)
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)
    small = replay.SequenceReplayBuffer(20, (2,), 1, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="different config"):
        small.load_state(arrays, scalars)


# ============================================================================ agent gradients


def _tiny_config(kind, **kw):
    base = dict(dtype="float64", batch_size=3, seq_len=4, burn_in=1, buffer_size=100,
                learning_starts=10, alpha0=0.3)
    if kind == "mlp":
        base.update(fc=(5, 4))
    elif kind == "gru":
        base.update(fc=(5,), gru_hidden=4, head=(3,))
    elif kind.startswith("conv"):
        base.update(conv=True, channels=(4, 4, 6), fc=(4,), gru_hidden=3, head=(3,))
    if kind == "conv-prior":                  # two bands, three rows (ugvlearn.rule_prior)
        base.update(prior_table=((0.5, 0.2), (-0.3, 0.9), (0.0, -0.5)), prior_weight=0.7,
                    ceiling_table=((0.2, 1.0), (-0.5, 0.1), (-0.9, 1.0)), ceiling_weight=0.9)
    base.update(kw)
    return sac.SACConfig(**base)


def _tiny_batch(kind, rng, W, B, obs_shape):
    obs = rng.normal(size=(W, B, *obs_shape))
    starts = np.zeros((W, B), bool)
    starts[0] = True
    mask = np.ones((W - 1, B))
    if W > 2:
        starts[2, 1] = True  # an episode start inside a sequence
        mask[0] = 0.0  # burn-in
        mask[1, 1] = 0.0  # the final observation of the first episode of sequence 1
    return {"obs": obs, "action": rng.uniform(-1, 2, size=(W - 1, B, 2)),
            "reward": rng.normal(size=(W - 1, B)),
            "terminated": (rng.random((W - 1, B)) < 0.3).astype(float), "starts": starts,
            "mask": mask}


@pytest.mark.parametrize("kind", ["mlp", "gru", "conv", "conv-prior"])
def test_every_loss_gradient_matches_finite_differences(kind):
    """Critic loss w.r.t. both critics, actor loss w.r.t. the actor (through the critics'
    action input, the squash, the log-prob and, for recurrent agents, a GRU sequence with a
    reset; with a rule's prior on the mean and a ceiling above it), temperature loss w.r.t.
    log alpha: float64, relative error <= 1e-6."""
    rng = np.random.default_rng(9)
    obs_shape = (2, 36, 36) if kind.startswith("conv") else (3,)
    agent = sac.SACAgent(obs_shape, [-1.0, 0.0], [1.0, 2.0], _tiny_config(kind))
    W = 6 if kind != "mlp" else 2
    batch = _tiny_batch(kind, rng, W, 3, obs_shape)
    eps = rng.normal(size=(W, 3, 2))
    # make the target critics differ from the online ones
    for t in (agent.critic1_targ, agent.critic2_targ):
        for v in t.params.values():
            v += 0.1 * rng.normal(size=v.shape)
    sac.compute_losses(agent, batch, eps)
    grads = {name: {k: g.copy() for k, g in net.grads.items()}
             for name, net in (("actor", agent.actor), ("critic1", agent.critic1),
                               ("critic2", agent.critic2))}
    la_grad = agent.log_alpha_grad.copy()
    loss_of = {"actor": "loss_pi", "critic1": "loss_q", "critic2": "loss_q"}
    sub = np.random.default_rng(10)
    for name, net in (("actor", agent.actor), ("critic1", agent.critic1),
                      ("critic2", agent.critic2)):
        for k, p in net.params.items():
            flat = p.reshape(-1)
            pick = sub.choice(flat.size, size=min(flat.size, 15 if "conv" in kind else 40),
                              replace=False)
            num = np.zeros(len(pick))
            for j, i in enumerate(pick):
                old = flat[i]
                vals = []
                for h in (1e-6, -1e-6):
                    flat[i] = old + h
                    vals.append(getattr(sac.compute_losses(agent, batch, eps), loss_of[name]))
                flat[i] = old
                num[j] = (vals[0] - vals[1]) / 2e-6
            ana = grads[name][k].reshape(-1)[pick]
            assert _rel_err(ana, num) <= 1e-6, (name, k, ana, num)
            assert np.abs(ana).max() > 0, (name, k)  # every parameter is trained
    old = agent.log_alpha[0]
    vals = []
    for h in (1e-6, -1e-6):
        agent.log_alpha[0] = old + h
        # the temperature loss holds logp fixed; alpha also enters the other losses
        vals.append(sac.compute_losses(agent, batch, eps).loss_alpha)
    agent.log_alpha[0] = old
    assert la_grad[0] == pytest.approx((vals[0] - vals[1]) / 2e-6, rel=1e-6)


def test_the_prior_offsets_the_mean_by_the_first_band_that_reads_plus_one():
    """``rule_prior``: each observation's first +1 band (K where none) picks a table row; the
    actor's mean moves by its atanh, so an actor with zero output acts the table."""
    table = ((0.5, 0.2), (-0.3, 0.9), (0.0, -0.5))
    agent = sac.SACAgent((2, 36, 36), [-1.0, 0.0], [1.0, 2.0],
                         _tiny_config("conv", prior_table=table))
    for v in agent.actor.params.values():
        v[...] = 0.0
    obs = -np.ones((4, 2, 36, 36))
    obs[0, -1, :18] = 1.0                              # band 0 safe
    obs[1, -1, 18:] = 1.0                              # band 1 only
    obs[2, -1] = 1.0                                   # both: the first wins
    assert rule_prior.first_safe_band(obs, 2).tolist() == [0, 1, 0, 2]
    action, _ = agent.act(obs, agent.initial_hidden(4), deterministic=True)
    want = np.array(table)[[0, 1, 0, 2]]
    assert np.allclose(agent.normalize(action), want, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(K \+ 1, 2\)"):
        sac.SACAgent((2, 36, 36), [-1, 0], [1, 2], _tiny_config("conv", prior_table=((0.5,),)))
    with pytest.raises(ValueError, match="in \\[-1, 1\\]"):
        sac.SACAgent((2, 36, 36), [-1, 0], [1, 2],
                     _tiny_config("conv", prior_table=((1.5, 0), (0, 0))))
    with pytest.raises(ValueError, match="bands of the last channel"):
        sac.SACAgent((3,), [-1, 0], [1, 2], _tiny_config("mlp", prior_table=table))


def test_the_ceiling_prices_only_the_mean_above_it():
    """``rule_prior.pull`` with no two-sided pull (lambda 0): a mean below its outcome's
    ceiling costs nothing, one above costs lambda_c times the squared overshoot (atanh space),
    and an entry of 1 is no ceiling at all."""
    cfg = _tiny_config("conv", prior_table=((0.0, 0.0),) * 3, prior_weight=0.0,
                       ceiling_table=((0.5, 1.0), (-0.5, 1.0), (-0.9, 1.0)), ceiling_weight=2.0)
    agent = sac.SACAgent((2, 36, 36), [-1.0, 0.0], [1.0, 2.0], cfg)
    obs = -np.ones((1, 3, 2, 36, 36))
    obs[0, 0, -1, :18] = 1.0                           # band 0: ceiling atanh(0.5) = 0.549
    obs[0, 1, -1, 18:] = 1.0                           # band 1: ceiling -0.549
    r = np.array([[[0.3, 9.0], [0.0, 9.0], [-2.0, 9.0]]])   # below, above by 0.549, below
    mu = r + rule_prior.mean_offset(obs, agent.prior_table)     # the zero table: mu = r
    loss, d_mu = rule_prior.pull(r, mu, obs, agent.ceiling_table, 0.0, 2.0, np.ones((1, 3)))
    over = np.arctanh(0.5)
    assert loss == pytest.approx(2.0 * over ** 2 / 3, rel=1e-12)
    assert np.allclose(d_mu, [[[0, 0], [2 * 2.0 * over / 3, 0], [0, 0]]], atol=1e-12)
    with pytest.raises(ValueError, match="ceiling_table must be"):
        sac.SACAgent((2, 36, 36), [-1, 0], [1, 2], _tiny_config("conv", ceiling_table=((1,),)))
    for bad, match in [(dict(ceiling_weight=-0.1), "ceiling_weight must be finite and >= 0"),
                       (dict(prior_weight=float("nan")), "prior_weight must be finite"),
                       (dict(ceiling_table=(), ceiling_weight=0.5), "no table to pull toward")]:
        with pytest.raises(ValueError, match=match):
            sac.SACAgent((2, 36, 36), [-1, 0], [1, 2], dataclasses.replace(cfg, **bad))


def test_only_the_critics_step_before_actor_starts():
    rng = np.random.default_rng(12)
    agent = sac.SACAgent((3,), [-1.0, 0.0], [1.0, 2.0], _tiny_config("gru", actor_starts=2))
    batch = _tiny_batch("gru", rng, 6, 3, (3,))
    actor0, critic0 = agent.actor.state_dict(), agent.critic1.state_dict()
    log_alpha0 = agent.log_alpha[0]
    for _ in range(2):
        agent.update(batch)
    assert all(np.array_equal(v, agent.actor.state_dict()[k]) for k, v in actor0.items())
    assert agent.log_alpha[0] == log_alpha0
    assert not all(np.array_equal(v, agent.critic1.state_dict()[k]) for k, v in critic0.items())
    agent.update(batch)
    assert not all(np.array_equal(v, agent.actor.state_dict()[k]) for k, v in actor0.items())
    assert agent.log_alpha[0] != log_alpha0


def test_actor_gradient_flows_through_the_critics_action_input():
    """With alpha = 0 the actor's only gradient is dQ/da; it must be non-zero and correct."""
    rng = np.random.default_rng(11)
    agent = sac.SACAgent((3,), [-1.0, 0.0], [1.0, 2.0], _tiny_config("gru", alpha0=1e-300))
    batch = _tiny_batch("gru", rng, 6, 3, (3,))
    eps = rng.normal(size=(6, 3, 2))
    sac.compute_losses(agent, batch, eps)
    g = agent.actor.grads["head.2.weight"].copy()
    assert np.abs(g).max() > 1e-6
    p = agent.actor.params["head.2.weight"]
    num = _num_grad(lambda: sac.compute_losses(agent, batch, eps).loss_pi, p)
    assert _rel_err(g, num) <= 1e-6


def test_gru_reset_inside_a_sequence_cuts_the_gradient():
    """The actor loss after a reset does not depend on the observations before it."""
    rng = np.random.default_rng(12)
    agent = sac.SACAgent((3,), [-1.0, 0.0], [1.0, 2.0], _tiny_config("gru"))
    batch = _tiny_batch("gru", rng, 6, 3, (3,))
    batch["mask"][:] = 0.0
    batch["mask"][3:, 1] = 1.0  # train only steps 3.. of sequence 1, which restarts at step 2
    eps = rng.normal(size=(6, 3, 2))
    ref = sac.compute_losses(agent, batch, eps)
    batch["obs"][:2, 1] += 10.0  # change sequence 1 before its reset
    again = sac.compute_losses(agent, batch, eps)
    assert again.loss_pi == ref.loss_pi and again.loss_q == ref.loss_q
    batch["obs"][2, 1] += 1.0  # ... and after it
    assert sac.compute_losses(agent, batch, eps).loss_pi != ref.loss_pi


def test_an_update_with_given_noise_is_reproducible_and_keeps_eq_3_to_5():
    """``update(batch, eps)`` is the update a student can step through: the record it keeps
    is, to the last digit, what ``compute_losses`` computes for the same batch and noise on an
    identical agent, its Bellman target is Eq. 3's from the record's own numbers, and it
    returns the record's scalars."""
    rng = np.random.default_rng(21)
    stepped, looked = (sac.SACAgent((3,), [-1.0, 0.0], [1.0, 2.0], _tiny_config("gru"))
                       for _ in range(2))
    batch = _tiny_batch("gru", rng, 6, 3, (3,))
    eps = rng.normal(size=(6, 3, 2))
    ref = sac.compute_losses(looked, batch, eps)
    out = stepped.update(batch, eps)
    rec = stepped.last_update
    for name, value in ref._asdict().items():
        np.testing.assert_array_equal(getattr(rec, name), value, err_msg=name)
    np.testing.assert_array_equal(rec.eps, eps)
    backup = sac.critic_backup(batch["reward"], batch["terminated"], *rec.q_targ, rec.logp[1:],
                               rec.alpha, stepped.config.gamma)
    np.testing.assert_array_equal(rec.backup, backup)
    assert out == rec.scalars(batch["mask"]) and out["loss_q"] == ref.loss_q
    assert not np.array_equal(rec.q[0], stepped.critic1.q(  # the critics did step
        stepped.critic1.features(batch["obs"][:5], batch["starts"][:5])[0],
        stepped.normalize(batch["action"]))[0])
    with pytest.raises(ValueError, match="update eps: expected shape"):
        stepped.update(batch, eps[:, :2])


# ============================================================================ agent, config, I/O


def test_presets():
    p = sac_presets.paper_config()
    assert (p.actor_lr, p.critic_lr, p.alpha_lr, p.tau, p.gru_hidden) == (1e-3, 1e-4, 1e-3,
                                                                          0.005, 512)
    assert p.alpha0 == 0.2 and p.target_entropy is None
    assert sac_presets.paper_config(target_entropy=0.2).target_entropy == 0.2
    actor, c1, _ = critic.build_actor_critics((2, 84, 84), 2, p, np.random.default_rng(0))
    shapes = [v.shape for v in actor.params.values()]
    assert (32, 2, 8, 8) in shapes and (512, 3136) in shapes and (1536, 256) in shapes
    assert shapes[-2:] == [(4, 128), (4,)]  # mean and log-std of 2 actions, no final Tanh
    assert c1.body.gru.hidden_size == 512 and c1.head.params["0.weight"].shape == (256, 514)
    small = sac_presets.small_conv_config()
    assert (small.actor_lr, small.critic_lr) == (p.actor_lr, p.critic_lr)  # Table 4's rates
    w = sac_presets.SMALL_CONV_WINDOW
    a_lap, _, _ = critic.build_actor_critics((3, w, w), 2, small, np.random.default_rng(0))
    assert a_lap.num_params() < actor.num_params() / 4
    for cfg in (p, small, sac_presets.pendulum_config(), sac_presets.pendulum_config(True)):
        assert sac.SACConfig.from_dict(json.loads(cfg.to_json())) == cfg


def test_config_fields_each_have_a_docstring():
    import inspect

    src = inspect.getsource(sac.SACConfig)
    for f in dataclasses.fields(sac.SACConfig):
        i = src.index(f"    {f.name}:")
        assert src[i:].splitlines()[1].strip().startswith('"""'), f.name


def test_act_batched_and_single_and_recurrent_hidden():
    agent = sac.SACAgent((3,), [-2.0], [2.0], _tiny_config("gru", dtype="float32"))
    o = np.ones(3, np.float32)
    a, h = agent.act(o)
    assert a.shape == (1,) and h.shape == (4,) and -2 <= a[0] <= 2
    a2, h2 = agent.act(o, h, deterministic=True)
    a3, h3 = agent.act(o, h, deterministic=True)
    np.testing.assert_array_equal(a2, a3)
    np.testing.assert_array_equal(h2, h3)
    assert not np.array_equal(h2, h)  # the memory moves
    ab, hb = agent.act(np.ones((5, 3), np.float32))
    assert ab.shape == (5, 1) and hb.shape == (5, 4)
    h0 = agent.initial_hidden(5)
    assert h0.shape == (5, 4) and not h0.any() and agent.initial_hidden().shape == (4,)
    np.testing.assert_array_equal(agent.act(np.ones((5, 3), np.float32), h0, True)[1],
                                  agent.act(np.ones((5, 3), np.float32), None, True)[1])
    ff = sac.SACAgent((3,), [-2.0], [2.0], _tiny_config("mlp", dtype="float32"))
    assert ff.act(o)[1] is None and ff.initial_hidden() is None


def _short_run(cfg, steps=120):
    env = Pendulum(observe_velocity=not cfg.recurrent)
    agent = sac.SACAgent(env.observation_space.shape, env.action_space.low,
                         env.action_space.high, cfg)
    log = sac_loop.learn(agent, env, steps)
    return agent, log


@pytest.mark.parametrize("kind", ["mlp", "gru"])
def test_same_seed_same_results_bit_for_bit(kind):
    cfg = _tiny_config(kind, dtype="float32", learning_starts=30, buffer_size=200, seed=3)
    a1, l1 = _short_run(cfg)
    a2, l2 = _short_run(cfg)
    assert a1.updates == a2.updates == 91
    assert l1.episode_returns == l2.episode_returns
    for m1, m2 in zip(sac_checkpoint.parts(a1).values(), sac_checkpoint.parts(a2).values()):
        for k in getattr(m1, "params", {}):
            np.testing.assert_array_equal(m1.params[k], m2.params[k])
    assert a1.log_alpha[0] == a2.log_alpha[0]
    a3, _ = _short_run(dataclasses.replace(cfg, seed=4))
    assert not np.array_equal(a3.actor.params["head.0.weight"],
                              a1.actor.params["head.0.weight"])


def test_checkpoint_round_trip_and_clear_errors(tmp_path):
    cfg = _tiny_config("gru", dtype="float32", learning_starts=30, buffer_size=200)
    agent, _ = _short_run(cfg, 60)
    path = tmp_path / "agent.npz"
    agent.save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.npz", "agent.npz.json"]
    assert sac.SACConfig.from_dict(json.loads((tmp_path / "agent.npz.json").read_text())) == cfg
    back = sac.SACAgent.load(path)
    parts, back_parts = sac_checkpoint.parts(agent), sac_checkpoint.parts(back)
    assert list(parts) == list(back_parts) and len(parts) == 9
    for name, m1 in parts.items():
        s1, s2 = m1.state_dict(), back_parts[name].state_dict()
        assert s1.keys() == s2.keys() and s1, name
        for k in s1:
            np.testing.assert_array_equal(s1[k], s2[k], err_msg=f"{name} {k}")
    assert all(parts[n].t == back_parts[n].t > 0 for n in parts if n.endswith("_opt"))
    assert back.log_alpha[0] == agent.log_alpha[0] and back.config == cfg
    o = np.ones(2, np.float32)
    np.testing.assert_array_equal(agent.act(o)[0], back.act(o)[0])  # RNG state restored too
    # a truncated file, a foreign .npz and a non-archive all give a clear ValueError
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.npz"):
        sac.SACAgent.load(tmp_path / "cut.npz")
    atomic.save_npz(tmp_path / "other.npz", {"x": np.zeros(3)})
    with pytest.raises(ValueError, match="not a ugvlearn SAC checkpoint"):
        sac.SACAgent.load(tmp_path / "other.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ValueError, match="text.npz"):
        sac.SACAgent.load(tmp_path / "text.npz")
    with pytest.raises(ValueError, match="no such file"):
        sac.SACAgent.load(tmp_path / "missing.npz")
    # a checkpoint from another version of the config (an unknown field) names the file
    arrays = atomic.load_npz(path)
    meta = json.loads(arrays["meta"].tobytes().decode())
    meta["config"]["no_such_field"] = 1
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    atomic.save_npz(tmp_path / "newer.npz", arrays)
    with pytest.raises(ValueError, match=r"newer.npz.*unknown SACConfig fields \['no_such"):
        sac.SACAgent.load(tmp_path / "newer.npz")


def test_actor_only_checkpoint_is_small_and_acts_the_same(tmp_path):
    cfg = _tiny_config("gru", dtype="float32", learning_starts=30, buffer_size=200)
    agent, _ = _short_run(cfg, 60)
    agent.save(tmp_path / "full.npz")
    agent.save(tmp_path / "actor.npz", actor_only=True)
    full, small = (tmp_path / "full.npz").stat().st_size, (tmp_path / "actor.npz").stat().st_size
    assert small < full / 4
    back = sac.SACAgent.load(tmp_path / "actor.npz")
    for k in agent.actor.params:
        np.testing.assert_array_equal(agent.actor.params[k], back.actor.params[k])
    obs = np.ones(2, np.float32)
    h_a = h_b = None
    for _ in range(3):  # deterministic actions agree step by step, hidden state carried
        a, h_a = agent.act(obs, h_a, deterministic=True)
        b, h_b = back.act(obs, h_b, deterministic=True)
        np.testing.assert_array_equal(a, b)


# ============================================================================ pendulum + gymnasium


@pytest.mark.parametrize("seed", [0, 5])
def test_pendulum_matches_gymnasium_step_for_step(seed):
    gym = pytest.importorskip("gymnasium")
    ref = gym.make("Pendulum-v1")
    ours = Pendulum()
    blind = Pendulum(observe_velocity=False)
    o_ref, _ = ref.reset(seed=seed)
    np.testing.assert_array_equal(ours.reset(seed=seed)[0], o_ref)
    np.testing.assert_array_equal(blind.reset(seed=seed)[0], o_ref[:2])
    rng = np.random.default_rng(seed)
    for _ in range(200):
        a = rng.uniform(-3, 3, size=1).astype(np.float32)
        r_ref, r_ours, r_blind = ref.step(a), ours.step(a), blind.step(a)
        np.testing.assert_array_equal(r_ours[0], r_ref[0])
        np.testing.assert_array_equal(r_blind[0], r_ref[0][:2])
        assert r_ours[1] == r_ref[1] and r_ours[2:4] == r_ref[2:4]
    assert r_ours[3] and not r_ours[2]
    assert ours.observation_space.shape == (3,) and blind.observation_space.shape == (2,)
    np.testing.assert_array_equal(ours.action_space.high, ref.action_space.high)


def test_agent_runs_on_a_real_gymnasium_environment():
    gym = pytest.importorskip("gymnasium")
    env = gym.make("MountainCarContinuous-v0", max_episode_steps=60)
    cfg = _tiny_config("mlp", dtype="float32", learning_starts=50, buffer_size=500)
    agent = sac.SACAgent(env.observation_space.shape, env.action_space.low,
                         env.action_space.high, cfg)
    log = sac_loop.learn(agent, env, 150)
    assert agent.updates == 101 and len(log.episode_returns) == 2
    assert len(agent.buffer) == 150
    for r in sac_loop.episode_returns(agent, env, 1):
        assert np.isfinite(r)


def test_burn_in_warms_the_hidden_state_but_carries_no_loss():
    """Burn-in steps have zero weight, yet their observations shape the later steps' losses
    through the GRUs; the window starts from a zero hidden state (nothing before it counts)."""
    rng = np.random.default_rng(13)
    agent = sac.SACAgent((3,), [-1.0, 0.0], [1.0, 2.0], _tiny_config("gru"))
    batch = _tiny_batch("gru", rng, 6, 3, (3,))
    batch["starts"][:] = False
    batch["starts"][0] = True
    batch["mask"][:] = 1.0
    batch["mask"][:2] = 0.0  # two burn-in steps
    eps = rng.normal(size=(6, 3, 2))
    ref = sac.compute_losses(agent, batch, eps)
    changed = dict(batch, reward=batch["reward"].copy(), action=batch["action"].copy())
    changed["reward"][:2] += 100.0  # burn-in rewards and actions are not trained on
    changed["action"][:2] = 0.5
    again = sac.compute_losses(agent, changed, eps)
    assert again.loss_q == ref.loss_q and again.loss_pi == ref.loss_pi
    warm = dict(batch, obs=batch["obs"].copy())
    warm["obs"][0] += 1.0  # the burn-in observations do reach the trained steps
    out = sac.compute_losses(agent, warm, eps)
    assert out.loss_q != ref.loss_q and out.loss_pi != ref.loss_pi


# ============================================================================ the parts


def test_each_backward_pass_fills_only_its_own_networks_grads():
    """backward_q trains the critics only, backward_pi the actor only (the actor loss reaches
    the critics' action input, never their weights)."""
    rng = np.random.default_rng(14)
    agent = sac.SACAgent((3,), [-1.0, 0.0], [1.0, 2.0], _tiny_config("gru"))
    batch = _tiny_batch("gru", rng, 6, 3, (3,))
    eps = rng.normal(size=(6, 3, 2))
    pi = sac.policy_on_window(agent, batch, eps)
    loss_q, q_cache = sac.compute_loss_q(agent, batch, pi, agent.alpha)
    loss_pi, pi_cache = sac.compute_loss_pi(agent, batch, pi, agent.alpha, q_cache.feats)
    nets = (agent.actor, agent.critic1, agent.critic2)

    def grads():
        return [{k: g.copy() for k, g in n.grads.items()} for n in nets]

    for n in nets:
        for g in n.grads.values():
            g[...] = 7.0  # a sentinel the passes must overwrite or leave alone
    sac.backward_q(agent, q_cache)
    after_q = grads()
    assert all(np.all(g == 7.0) for g in after_q[0].values())  # actor untouched
    assert all(not np.all(g == 7.0) for d in after_q[1:] for g in d.values())
    sac.backward_pi(agent, pi, pi_cache)
    after_pi = grads()
    for d_q, d_pi in zip(after_q[1:], after_pi[1:]):  # critics' grads unchanged
        for k in d_q:
            np.testing.assert_array_equal(d_q[k], d_pi[k])
    assert all(not np.all(g == 7.0) for g in after_pi[0].values())
    # the pieces add up to what compute_losses returns, and give the same gradients
    record = sac.compute_losses(agent, batch, eps)
    assert (record.loss_q, record.loss_pi) == (loss_q, loss_pi)
    for d, n in zip(after_pi, nets):
        for k in d:
            np.testing.assert_array_equal(d[k], n.grads[k])


def test_atomic_write_replaces_whole_files_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "f.txt"
    atomic.write_text_atomic(path, "old\n")
    atomic.write_text_atomic(path, "new\n")
    assert path.read_text() == "new\n"
    with pytest.raises(TypeError):  # a write that fails half-way keeps the old file
        atomic.write_text_atomic(path, 12345)
    assert path.read_text() == "new\n"
    atomic.write_json_atomic(tmp_path / "d.json", {"a": [1, 2]})
    assert json.loads((tmp_path / "d.json").read_text()) == {"a": [1, 2]}
    atomic.copy_file_atomic(path, tmp_path / "copy.txt")
    assert (tmp_path / "copy.txt").read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.txt", "d.json", "f.txt"]


class _CountEnv:
    """Episodes of ``length`` steps (the last truncated), observation = step in the episode."""

    def __init__(self, length):
        self.length, self.t = length, 0

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return (np.full(1, self.t, np.float32), 1.0, False, self.t >= self.length,
                {"t": self.t})


@pytest.mark.parametrize("updates_per_step", [1.0, 0.5])
def test_run_episode_acts_stores_and_updates_on_schedule(updates_per_step):
    cfg = _tiny_config("mlp", dtype="float32", learning_starts=7,
                       updates_per_step=updates_per_step)
    agent = sac.SACAgent((1,), [-1.0], [1.0], cfg)
    env, loop, seen, losses = _CountEnv(5), sac_loop.LoopState(), [], []
    obs, _ = env.reset()
    ret, done, info = sac_loop.learn_episode(agent, env, obs, loop, on_step=seen.append,
                                           on_update=losses.append)
    assert (ret, done, info["t"], loop.step) == (5.0, True, 5, 5)
    assert [i["t"] for i in seen] == [1, 2, 3, 4, 5] and not losses  # before learning_starts
    obs, _ = env.reset()
    ret, done, _ = sac_loop.learn_episode(agent, env, obs, loop, until_step=8,
                                        on_update=losses.append)
    assert (ret, done, loop.step, len(agent.buffer)) == (3.0, False, 8, 8)  # cut mid-episode
    # steps 7 and 8 are at or after learning_starts: 2 x updates_per_step updates
    assert len(losses) == agent.updates == int(2 * updates_per_step)
    assert loop.update_debt == 2 * updates_per_step - agent.updates
    assert set(losses[0]) == {"loss_q", "loss_pi", "loss_alpha", "alpha", "q1", "entropy"}
