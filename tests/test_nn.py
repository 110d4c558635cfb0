"""Tests of ugvlearn.nn (the plain layers: finite-difference gradients in float64, naive vs
vectorised, state I/O and error cases), ugvlearn.nets (the networks and their builders),
ugvlearn.optim (Adam against a hand-computed step), the .npz files of ugvlearn.plumbing.atomic, and
ugvlearn.fast.layers (equal to the plain layers; threads, workspace and shared patches)."""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ugvlearn import nets, nn, optim, sac
from ugvlearn.fast import layers as nn_fast
from ugvlearn.fast.agent import accelerate
from ugvlearn.fast.nets import FastSequenceNet, from_plain
from ugvlearn.gradcheck import numeric_gradient, relative_error
from ugvlearn.plumbing import atomic

F64 = np.float64


def check_module(module, make_input, forward, backward, tol=1e-6):
    """Check d(loss)/d(input) and d(loss)/d(param) for loss = sum(w * out), w fixed random."""
    rng = np.random.default_rng(1)
    x = make_input()
    out = forward(x)[0]
    w = rng.standard_normal(out.shape)

    def loss():
        return float(np.sum(w * forward(x)[0]))

    module.zero_grad()
    y, cache = forward(x)
    dx = backward(w, cache)
    if dx is not None:
        assert relative_error(dx, numeric_gradient(loss, x)) <= tol
    for k, p in module.params.items():
        assert relative_error(module.grads[k], numeric_gradient(loss, p)) <= tol, k


# ------------------------------------------------------------------ gradient checks


def test_linear_gradients():
    rng = np.random.default_rng(0)
    m = nn.Linear(5, 4, rng=rng, dtype=F64)
    check_module(m, lambda: rng.standard_normal((3, 5)), m.forward, m.backward)


@pytest.mark.parametrize("layer", [nn.ReLU, nn_fast.ReLU, nn.Tanh],
                         ids=["relu", "relu-inplace", "tanh"])
def test_activation_gradients(layer):
    rng = np.random.default_rng(0)
    m = layer()
    # keep ReLU inputs away from the kink at 0, where the derivative is undefined
    x = rng.choice([-1, 1], size=(4, 6)) * rng.uniform(0.1, 2.0, size=(4, 6))
    check_module(m, lambda: x.copy(), m.forward, m.backward)


@pytest.mark.parametrize("layout", ["plain", "NHWC", "NCHW->NHWC"])
@pytest.mark.parametrize("k,s", [(3, 1), (4, 2), (3, 2), (8, 4)])
def test_conv2d_gradients(layout, k, s):
    rng = np.random.default_rng(0)
    m = nn.Conv2d(2, 3, k, s, rng=rng, dtype=F64)
    m = m if layout == "plain" else nn_fast.Conv2d(m, layout)
    shape = (2, 11, 10, 2) if layout == "NHWC" else (2, 2, 11, 10)
    check_module(m, lambda: rng.standard_normal(shape), m.forward, m.backward)


def test_gru_gradients_through_reset():
    """BPTT over 6 steps with a non-zero h0 and a reset mid-sequence in one row."""
    rng = np.random.default_rng(0)
    T, B, I, H = 6, 3, 4, 5
    m = nn.GRU(I, H, rng=rng, dtype=F64)
    h0 = rng.standard_normal((B, H))
    starts = np.zeros((T, B), bool)
    starts[3, 1] = True
    starts[0, 2] = True
    x = rng.standard_normal((T, B, I))
    w = rng.standard_normal((T, B, H))

    def loss():
        return float(np.sum(w * m.forward(x, h0, starts)[0]))

    m.zero_grad()
    hs, cache = m.forward(x, h0, starts)
    dx, dh0 = m.backward(w, cache)
    assert relative_error(dx, numeric_gradient(loss, x)) <= 1e-6
    assert relative_error(dh0, numeric_gradient(loss, h0)) <= 1e-6
    assert np.all(dh0[2] == 0)  # row 2 is reset before step 0: h0 cannot matter
    for k, p in m.params.items():
        assert relative_error(m.grads[k], numeric_gradient(loss, p)) <= 1e-6, k


def test_reset_cuts_the_past():
    """After a reset, outputs do not depend on anything before it."""
    rng = np.random.default_rng(0)
    m = nn.GRU(3, 4, rng=rng, dtype=F64)
    x = rng.standard_normal((5, 1, 3))
    starts = np.zeros((5, 1), bool)
    starts[2] = True
    a = m.forward(x, rng.standard_normal((1, 4)), starts)[0]
    x2 = x.copy()
    x2[:2] += 1.0
    b = m.forward(x2, rng.standard_normal((1, 4)), starts)[0]
    assert not np.allclose(a[:2], b[:2])
    np.testing.assert_array_equal(a[2:], b[2:])


@pytest.mark.parametrize("fast", [False, True], ids=["plain", "fast"])
def test_recurrent_net_gradients(fast):
    """Every parameter of a small conv-GRU net, through an episode reset and a non-zero h0."""
    # seed chosen so that no ReLU input lies within 2*eps of its kink (finite differences
    # across a kink are meaningless); any seed checks the same code
    rng = np.random.default_rng(2)
    net = nets.conv_gru_net((2, 9, 9), 1, rng=rng, channels=(3, 2), kernels=(3, 2),
                            strides=(2, 1), fc=(6,), hidden=4, head=(5,), dtype=F64)
    net = from_plain(net) if fast else net
    T, B = 4, 2
    obs = rng.standard_normal((T, B, 2, 9, 9))
    h0 = rng.standard_normal((B, 4))
    starts = np.zeros((T, B), bool)
    starts[2, 0] = True
    w = rng.standard_normal((T, B, 1))

    def loss():
        return float(np.sum(w * net.forward(obs, h0, starts)[0]))

    net.zero_grad()
    out, h_last, cache = net.forward(obs, h0, starts)
    assert net.backward(w, cache) is None  # no gradient for the observations
    for k, p in net.params.items():
        assert relative_error(net.grads[k], numeric_gradient(loss, p)) <= 1e-6, k


def test_fast_conv_layouts_equal_the_plain_conv():
    """nn_fast.Conv2d in both layouts computes nn.Conv2d's convolution (values, dx, grads)."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 3, 12, 11))
    dy = rng.standard_normal((2, 4, 5, 4))  # (N, O, Ho, Wo)
    plain = nn.Conv2d(3, 4, 4, 2, rng=np.random.default_rng(5), dtype=F64)
    y_ref, c = plain.forward(x)
    dx_ref = plain.backward(dy, c)
    ref = (y_ref, dx_ref, plain.grads["weight"].copy(), plain.grads["bias"].copy())
    for layout in nn_fast.Conv2d.LAYOUTS:
        plain.zero_grad()
        m = nn_fast.Conv2d(plain, layout)
        assert m.params["weight"] is plain.params["weight"]  # the same arrays
        y, c = m.forward(x.transpose(0, 2, 3, 1).copy() if layout == "NHWC" else x)
        dx = m.backward(dy.transpose(0, 2, 3, 1).copy(), c)
        dx = dx.transpose(0, 3, 1, 2) if layout == "NHWC" else dx
        res = (y.transpose(0, 3, 1, 2), dx, m.grads["weight"], m.grads["bias"])
        for a, b in zip(res, ref):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=layout)
    with pytest.raises(ValueError, match="layout must be one of"):
        nn_fast.Conv2d(plain, "NCHW")


def _sac_config(plain_nn, **kw):
    return sac.SACConfig(conv=True, channels=(3, 4), kernels=(4, 3), strides=(2, 1), fc=(8,),
                         gru_hidden=6, head=(5,), dtype="float64", plain_nn=plain_nn, **kw)


def test_fast_and_plain_sac_networks_agree():
    """The conv+GRU actor and critic of ``critic.build_actor_critics`` (plain) and their fast twins
    (``accelerate``), built from the same seed: same parameters, and outputs and gradients
    equal to rounding (float64); the fast ones share one im2col, the plain ones recompute it."""
    obs_shape, A, T, B = (3, 13, 13), 2, 4, 3
    rng = np.random.default_rng(0)
    obs = rng.choice([-1.0, 0.0, 1.0], size=(T, B, *obs_shape))
    starts = rng.random((T, B)) < 0.3
    a = rng.uniform(-1, 1, (T, B, A))
    dout, dq = rng.standard_normal((T, B, 2 * A)), rng.standard_normal((T, B))
    results = []
    for plain in (False, True):
        agent = sac.SACAgent(obs_shape, [-1] * A, [1] * A, _sac_config(plain))
        assert not isinstance(agent.actor, FastSequenceNet)  # sac builds the plain layers
        accelerate(agent)  # and keeps them with plain_nn
        actor, critic = agent.actor, agent.critic1
        assert isinstance(actor, FastSequenceNet) != plain
        assert isinstance(critic.body, FastSequenceNet) != plain
        pat = actor.input_patches(obs)
        assert (pat is None) == plain
        out, h, c = actor.forward(obs, None, starts, patches=pat)
        actor.zero_grad()
        actor.backward(dout, c)
        f, cf = critic.features(obs, starts, patches=pat)
        q, cq = critic.q(f, a)
        critic.zero_grad()
        dfeat, da = critic.backward_q(dq, cq)
        critic.backward_features(dfeat, cf)
        results.append({"out": out, "h": h, "q": q, "da": da,
                        **{f"actor.{k}": v for k, v in actor.params.items()},
                        **{f"actor.d{k}": v.copy() for k, v in actor.grads.items()},
                        **{f"critic.{k}": v for k, v in critic.params.items()},
                        **{f"critic.d{k}": v.copy() for k, v in critic.grads.items()}})
    fast, plain = results
    assert set(fast) == set(plain)
    for k in fast:
        if "." in k and ".d" not in k:  # parameters: the same numbers
            np.testing.assert_array_equal(fast[k], plain[k], err_msg=k)
        np.testing.assert_allclose(fast[k], plain[k], rtol=1e-10, atol=1e-13, err_msg=k)


def test_plain_agent_updates_like_the_fast_one():
    """One SAC update with ``plain_nn`` gives the fast agent's losses (float64)."""
    infos = []
    for plain in (False, True):
        agent = accelerate(sac.SACAgent((3, 13, 13), [-1, -1], [1, 1], _sac_config(
            plain, batch_size=3, seq_len=3, burn_in=1, learning_starts=0)))
        rng = np.random.default_rng(3)
        for t in range(20):
            o, o2 = (rng.choice([-1.0, 0.0, 1.0], size=(3, 13, 13)) for _ in range(2))
            agent.buffer.add(o, rng.uniform(-1, 1, 2), rng.standard_normal(), o2, t == 9, False)
        infos.append(agent.update())
    for k in infos[0]:
        assert infos[1][k] == pytest.approx(infos[0][k], rel=1e-10, abs=1e-13), k
    with pytest.raises(ValueError, match="takes no patches"):
        agent.actor.forward(np.zeros((1, 1, 3, 13, 13)), patches=object())


def test_from_plain_keeps_the_parameters_and_their_names():
    plain = nets.conv_gru_net((2, 20, 20), 2, rng=np.random.default_rng(0), channels=(4, 4),
                              kernels=(4, 3), strides=(2, 1), fc=(8,), hidden=5, head=(6,))
    fast = from_plain(plain)
    assert all(fast.grads[k] is plain.grads[k] for k in plain.grads)
    assert list(fast.params) == list(plain.params)
    assert all(fast.params[k] is plain.params[k] for k in plain.params)
    assert [type(m).__name__ for m in fast.encoder.layers] == \
        ["Conv2d", "ReLU", "Conv2d", "ReLU", "ToNCHW", "Flatten"]
    assert [m.layout for m in fast.encoder.layers[::2][:2]] == ["NCHW->NHWC", "NHWC"]
    obs = np.random.default_rng(1).standard_normal((2, 3, 2, 20, 20)).astype(np.float32)
    np.testing.assert_allclose(fast.forward(obs)[0], plain.forward(obs)[0], rtol=1e-5,
                               atol=1e-6)
    with pytest.raises(ValueError, match="no NHWC version"):
        from_plain(nets.SequenceNet(nn.Sequential(plain.encoder.layers[0], nn.Tanh()),
                                          nn.Sequential(), None, nn.Sequential()))


def test_nn_alone_imports_nothing_else():
    """A student reading nn.py meets no machinery: importing it in a fresh interpreter loads
    no other ugvlearn module (the other import rules are import-linter's contracts, in
    setup.cfg)."""
    code = ("import sys, ugvlearn.nn; loaded = sorted(m for m in sys.modules "
            "if m.split('.')[0] == 'ugvlearn'); assert loaded == ['ugvlearn', 'ugvlearn.nn'], "
            "loaded")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_shared_patches_give_the_same_results_and_check_their_geometry():
    """Nets that read the same images through the same first convolution can share one
    im2col (``input_patches``): outputs and gradients are bit-identical to their own."""
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((3, 2, 2, 20, 20)).astype(np.float32)  # (T, B, C, H, W)
    pair = [from_plain(nets.conv_gru_net((2, 20, 20), 2, rng=np.random.default_rng(s),
                                         channels=(4, 4), kernels=(4, 3), strides=(2, 1),
                                         fc=(8,), hidden=5, head=())) for s in (1, 2)]
    pat = pair[0].input_patches(obs)
    for net in pair:
        for T, p in ((3, pat), (2, pat.first(2 * 2))):  # the first T steps: the first rows
            out, _, cache = net.forward(obs[:T], patches=p)
            ref, _, ref_cache = net.forward(obs[:T])
            np.testing.assert_array_equal(out, ref)
            dout = np.ones_like(out)
            net.zero_grad()
            net.backward(dout, cache)
            g = {k: v.copy() for k, v in net.grads.items()}
            net.zero_grad()
            net.backward(dout, ref_cache)
            for k in g:
                np.testing.assert_array_equal(g[k], net.grads[k], err_msg=k)
    with pytest.raises(ValueError, match="made from images"):
        pair[0].forward(obs[:2], patches=pat)
    other = from_plain(nets.conv_gru_net((2, 20, 20), 2, rng=rng, channels=(4,), kernels=(5,),
                                         strides=(2,), fc=(8,), hidden=0, head=()))
    with pytest.raises(ValueError, match="kernel 4, stride 2"):
        other.forward(obs, patches=pat)
    with pytest.raises(ValueError, match="n must be in"):
        pat.first(0)
    with pytest.raises(ValueError, match="expected dtype float32"):
        pair[0].forward(obs, patches=pat._replace(cols=pat.cols.astype(np.float64)))


@pytest.mark.parametrize("layout", ["NHWC", "NCHW"])
def test_input_grad_equals_col2im_of_patch_gradient(layout):
    """nn_fast.conv2d_input_grad == nn.col2im(dy2 W_mat^T), the plain conv's dx."""
    rng = np.random.default_rng(0)
    W = rng.standard_normal((4, 3, 4, 3))
    Ho, Wo = nn.conv_output_size(13, 4, 2), nn.conv_output_size(11, 3, 2)
    dy2 = rng.standard_normal((2 * Ho * Wo, 4))
    ref = nn.col2im(dy2 @ W.reshape(4, -1), (2, 3, 13, 11), 4, 3, 2)  # NCHW
    if layout == "NHWC":
        ref = ref.transpose(0, 2, 3, 1)
    np.testing.assert_allclose(nn_fast.conv2d_input_grad(dy2, W, ref.shape, 2, layout), ref,
                               rtol=1e-12, atol=1e-12)


def test_threads_give_bit_identical_results():
    """Splitting the conv copies over threads changes nothing: forward and every gradient of a
    conv net are bit-for-bit those of the one-thread run (batch big enough to be split)."""
    rng = np.random.default_rng(1)
    net = from_plain(nets.conv_gru_net((2, 84, 84), 2, rng=rng, channels=(8, 16, 16), fc=(16,),
                                       hidden=8, head=(8,)))
    obs = (rng.random((2, 24, 2, 84, 84)) < 0.2).astype(np.float32)
    w = rng.standard_normal((2, 24, 2)).astype(np.float32)
    runs = []
    before = nn_fast.num_threads()
    try:
        for k in (1, 3):
            nn_fast.set_num_threads(k)
            out, _, cache = net.forward(obs)
            net.zero_grad()
            net.backward(w, cache)
            runs.append((out.copy(), {n: g.copy() for n, g in net.grads.items()}))
    finally:
        nn_fast.set_num_threads(before)
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    for n in runs[0][1]:
        np.testing.assert_array_equal(runs[0][1][n], runs[1][1][n], err_msg=n)
    with pytest.raises(ValueError, match="n >= 1"):
        nn_fast.set_num_threads(0)


def test_workspace_never_hands_out_live_memory():
    """Two forward passes, then both backward passes: each cache keeps its own patches."""
    rng = np.random.default_rng(0)
    net = from_plain(nets.conv_gru_net((2, 84, 84), 2, rng=rng, fc=(8,), hidden=0, head=()))
    a = rng.random((1, 4, 2, 84, 84)).astype(np.float32)
    b = rng.random((1, 4, 2, 84, 84)).astype(np.float32)
    w = np.ones((1, 4, 2), np.float32)
    out_a, _, ca = net.forward(a)
    out_b, _, cb = net.forward(b)
    net.zero_grad()
    net.backward(w, ca)
    ga = {k: g.copy() for k, g in net.grads.items()}
    net.zero_grad()
    out_a2, _, ca2 = net.forward(a)
    del ca2
    net.backward(w, cb)
    gb = {k: g.copy() for k, g in net.grads.items()}
    # reference: each pass alone, from scratch
    for obs, out, grads in ((a, out_a, ga), (b, out_b, gb)):
        nn_fast.WORKSPACE.clear()
        o, _, c = net.forward(obs)
        np.testing.assert_array_equal(o, out)
        net.zero_grad()
        net.backward(w, c)
        for k in grads:
            np.testing.assert_array_equal(net.grads[k], grads[k], err_msg=k)


def test_backward_accumulates():
    rng = np.random.default_rng(0)
    m = nn.Linear(3, 2, rng=rng, dtype=F64)
    x = rng.standard_normal((4, 3))
    y, c = m.forward(x)
    m.zero_grad()
    m.backward(np.ones_like(y), c)
    once = m.grads["weight"].copy()
    m.backward(np.ones_like(y), c)
    np.testing.assert_allclose(m.grads["weight"], 2 * once)


# ------------------------------------------------------------------ naive vs vectorised


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 2), c=st.integers(1, 3), o=st.integers(1, 3), k=st.integers(1, 4),
       s=st.integers(1, 3), extra_h=st.integers(0, 6), extra_w=st.integers(0, 6),
       seed=st.integers(0, 2**16))
def test_conv2d_matches_naive(n, c, o, k, s, extra_h, extra_w, seed):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, c, k + extra_h, k + extra_w))
    W = rng.standard_normal((o, c, k, k))
    b = rng.standard_normal(o)
    y, _ = nn.conv2d_forward(x, W, b, s)
    np.testing.assert_allclose(y, nn.conv2d_forward_naive(x, W, b, s), rtol=1e-12, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 2), c=st.integers(1, 3), k=st.integers(1, 4), s=st.integers(1, 3),
       extra_h=st.integers(0, 6), extra_w=st.integers(0, 6), seed=st.integers(0, 2**16))
def test_col2im_is_the_adjoint_of_im2col(n, c, k, s, extra_h, extra_w, seed):
    """<im2col(x), d> = <x, col2im(d)> for every x and d: col2im is im2col's transpose."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, c, k + extra_h, k + extra_w + 1))
    cols = nn.im2col(x, k, k + 1, s)
    d = rng.standard_normal(cols.shape)
    assert np.vdot(cols, d) == pytest.approx(np.vdot(x, nn.col2im(d, x.shape, k, k + 1, s)),
                                             rel=1e-12, abs=1e-12)


@settings(max_examples=25, deadline=None)
@given(T=st.integers(1, 6), B=st.integers(1, 3), I=st.integers(1, 4), H=st.integers(1, 5),
       seed=st.integers(0, 2**16))
def test_gru_matches_naive(T, B, I, H, seed):
    rng = np.random.default_rng(seed)
    m = nn.GRU(I, H, rng=rng, dtype=F64)
    x = rng.standard_normal((T, B, I))
    h0 = rng.standard_normal((B, H))
    starts = rng.random((T, B)) < 0.3
    p = m.params
    hs, _ = m.forward(x, h0, starts)
    ref = nn.gru_forward_naive(x, h0, starts, p["weight_ih"], p["weight_hh"], p["bias_ih"],
                               p["bias_hh"])
    np.testing.assert_allclose(hs, ref, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ the paper's actor


def test_paper_actor_shapes_and_size():
    rng = np.random.default_rng(0)
    net = nets.paper_actor(rng=rng)
    shapes = {k: v.shape for k, v in net.params.items()}
    assert shapes["encoder.0.weight"] == (32, 2, 8, 8)
    assert shapes["encoder.2.weight"] == (64, 32, 4, 4)
    assert shapes["encoder.4.weight"] == (64, 64, 3, 3)
    assert shapes["pre.0.weight"] == (512, 3136)
    assert shapes["pre.2.weight"] == (256, 512)
    assert shapes["gru.weight_ih"] == (3 * 512, 256)
    assert shapes["head.4.weight"] == (2, 128)
    obs = rng.random((3, 2, 2, 84, 84)).astype(np.float32)
    out, h, _ = net.forward(obs)
    assert out.shape == (3, 2, 2) and h.shape == (2, 512)
    assert out.dtype == np.float32 and np.all(np.abs(out) <= 1)


def test_default_init_bounds_follow_torch():
    rng = np.random.default_rng(0)
    lin = nn.Linear(400, 10, rng=rng)
    b = 1 / np.sqrt(400)
    assert np.abs(lin.params["weight"]).max() <= b
    assert np.abs(lin.params["weight"]).max() > 0.95 * b
    gru = nn.GRU(7, 64, rng=rng)
    assert np.abs(gru.params["weight_ih"]).max() <= 1 / 8


# ------------------------------------------------------------------ Adam


def test_adam_matches_hand_computed_steps():
    p = {"w": np.array([1.0, -2.0])}
    g = {"w": np.array([0.5, -1.0])}
    opt = optim.Adam(p, g, lr=0.1)
    opt.step()
    # step 1: m = 0.1 g, v = 0.001 g^2; m_hat = g, v_hat = g^2 -> p -= lr * g / (|g| + eps)
    np.testing.assert_allclose(p["w"], [1.0 - 0.1 * 0.5 / (0.5 + 1e-8),
                                        -2.0 + 0.1 * 1.0 / (1.0 + 1e-8)], rtol=1e-12)
    g["w"][:] = [1.0, 0.0]
    opt.step()
    m = 0.9 * 0.1 * 0.5 + 0.1 * 1.0
    v = 0.999 * 0.001 * 0.25 + 0.001 * 1.0
    expected0 = p_prev0 = 1.0 - 0.1 * 0.5 / (0.5 + 1e-8)
    expected0 = p_prev0 - 0.1 * (m / (1 - 0.9**2)) / (np.sqrt(v / (1 - 0.999**2)) + 1e-8)
    np.testing.assert_allclose(p["w"][0], expected0, rtol=1e-10)


def test_adam_clips_global_norm():
    p = {"a": np.zeros(2), "b": np.zeros(1)}
    g = {"a": np.array([3.0, 0.0]), "b": np.array([4.0])}
    opt = optim.Adam(p, g, lr=1.0, max_grad_norm=1.0)
    assert opt.step() == pytest.approx(5.0)
    # Adam's first step is lr * sign(g) whatever the scale, but its moments see clipped grads
    np.testing.assert_allclose(opt.m["a"], [0.1 * 3 / 5, 0], rtol=1e-5)
    np.testing.assert_allclose(opt.m["b"], [0.1 * 4 / 5], rtol=1e-5)


def test_adam_state_round_trip():
    rng = np.random.default_rng(0)
    a, b = nn.Linear(3, 2, rng=rng), nn.Linear(3, 2, rng=rng)
    b.load_state_dict(a.state_dict())
    oa, ob = optim.Adam(a.params, a.grads), optim.Adam(b.params, b.grads)
    for g in a.grads.values():
        g[...] = 1.0
    oa.step()
    ob.load_state_dict(oa.state_dict())
    b.load_state_dict(a.state_dict())
    for m in (a, b):
        for g in m.grads.values():
            g[...] = 0.3
    oa.step()
    ob.step()
    for k in a.params:
        np.testing.assert_array_equal(a.params[k], b.params[k])


# ------------------------------------------------------------------ state I/O and errors


def test_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    net = nets.mlp_net(3, 2, rng=rng, fc=(4,), hidden=5)
    path = tmp_path / "w.npz"
    atomic.save_npz(path, net.state_dict())
    other = nets.mlp_net(3, 2, rng=np.random.default_rng(1), fc=(4,), hidden=5)
    other.load_state_dict(atomic.load_npz(path))
    for k in net.params:
        np.testing.assert_array_equal(net.params[k], other.params[k])

    class Unwritable:  # fails while save_npz is writing: the old file stays whole
        def __array__(self, *args, **kwargs):
            raise RuntimeError("cannot be an array")

    with pytest.raises(RuntimeError, match="cannot be an array"):
        atomic.save_npz(path, {"weight": np.zeros(3), "broken": Unwritable()})
    assert set(atomic.load_npz(path)) == set(net.params)
    assert not list(tmp_path.glob("*.tmp"))


def test_load_state_dict_errors_name_the_problem():
    rng = np.random.default_rng(0)
    net = nn.Linear(3, 2, rng=rng)
    sd = net.state_dict()
    del sd["bias"]
    with pytest.raises(ValueError, match="missing keys \\['bias'\\]"):
        net.load_state_dict(sd)
    sd = net.state_dict()
    sd["weight"] = np.zeros((2, 4), np.float32)
    before = net.params["bias"].copy()
    sd["bias"] = before + 1
    with pytest.raises(ValueError, match="'weight' has shape \\(2, 4\\).*expects \\(2, 3\\)"):
        net.load_state_dict(sd)
    np.testing.assert_array_equal(net.params["bias"], before)  # nothing half-loaded


def test_load_npz_rejects_bad_files(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file at all")
    with pytest.raises(ValueError, match="not a readable .npz"):
        atomic.load_npz(bad)
    good = tmp_path / "good.npz"
    atomic.save_npz(good, {"a": np.arange(1000.0)})
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(good.read_bytes()[:300])
    with pytest.raises(ValueError, match="trunc.npz"):
        atomic.load_npz(trunc)
    with pytest.raises(ValueError, match="no such file"):
        atomic.load_npz(tmp_path / "missing.npz")


def test_wrong_shape_and_dtype_errors():
    rng = np.random.default_rng(0)
    lin = nn.Linear(3, 2, rng=rng)
    with pytest.raises(ValueError, match=r"expected shape \(\*, 3\), received \(4, 5\)"):
        lin.forward(np.zeros((4, 5), np.float32))
    with pytest.raises(ValueError, match="expected dtype float32, received float64"):
        lin.forward(np.zeros((4, 3)))
    conv = nn.Conv2d(2, 4, 3, rng=rng)
    with pytest.raises(ValueError, match=r"expected shape \(\*, 2, \*, \*\)"):
        conv.forward(np.zeros((1, 3, 8, 8), np.float32))
    gru = nn.GRU(3, 4, rng=rng)
    with pytest.raises(ValueError, match=r"h0 \(B, H\): expected shape \(2, 4\)"):
        gru.forward(np.zeros((5, 2, 3), np.float32), np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match="starts"):
        gru.forward(np.zeros((5, 2, 3), np.float32), None, np.zeros((5, 3), bool))
    with pytest.raises(ValueError, match="too small"):
        nets.conv_gru_net((2, 10, 10), 2, rng=rng)


# ------------------------------------------------------------------ torch cross-check


@pytest.mark.parametrize("fast", [False, True], ids=["plain", "fast"])
def test_matches_torch_autograd(fast):
    """Forward outputs and every gradient of the Table 3 layout equal torch's (float64)."""
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    net = nets.conv_gru_net((2, 20, 20), 2, rng=rng, channels=(4, 6), kernels=(8, 3),
                            strides=(4, 1), fc=(10,), hidden=7, head=(5,), final_tanh=True,
                            dtype=F64)
    net = from_plain(net) if fast else net
    p = {k: torch.tensor(v, requires_grad=True) for k, v in net.params.items()}
    T, B = 5, 3
    obs = rng.standard_normal((T, B, 2, 20, 20))
    h0 = rng.standard_normal((B, 7))
    starts = np.zeros((T, B), bool)
    starts[2, 1] = True
    w = rng.standard_normal((T, B, 2))

    F = torch.nn.functional
    x = torch.tensor(obs.reshape(T * B, 2, 20, 20))
    x = F.relu(F.conv2d(x, p["encoder.0.weight"], p["encoder.0.bias"], stride=4))
    x = F.relu(F.conv2d(x, p["encoder.2.weight"], p["encoder.2.bias"], stride=1))
    x = F.relu(F.linear(x.flatten(1), p["pre.0.weight"], p["pre.0.bias"])).reshape(T, B, -1)
    gru = torch.nn.GRU(10, 7).double()
    with torch.no_grad():
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(gru, name + "_l0").copy_(p["gru." + name])
    h, outs = torch.tensor(h0)[None], []
    for t in range(T):  # torch's GRU has no resets: run it step by step
        h = h * torch.tensor(~starts[t], dtype=torch.float64)[None, :, None]
        o, h = gru(x[t:t + 1], h)
        outs.append(o)
    y = F.relu(F.linear(torch.cat(outs), p["head.0.weight"], p["head.0.bias"]))
    y = torch.tanh(F.linear(y, p["head.2.weight"], p["head.2.bias"]))
    (y * torch.tensor(w)).sum().backward()
    tgrads = {k: v.grad.numpy() for k, v in p.items() if not k.startswith("gru.")}
    tgrads.update({f"gru.{n}": getattr(gru, n + "_l0").grad.numpy()
                   for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")})

    out, _, cache = net.forward(obs, h0, starts)
    np.testing.assert_allclose(out, y.detach().numpy(), rtol=1e-10, atol=1e-12)
    net.zero_grad()
    net.backward(w, cache)
    for k in net.params:
        np.testing.assert_allclose(net.grads[k], tgrads[k], rtol=1e-9, atol=1e-12, err_msg=k)
