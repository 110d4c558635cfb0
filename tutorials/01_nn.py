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
# # 01 · Neural networks by hand: Linear, Conv2d, GRU and backpropagation
#
# The paper (*Real-Time Parameter Control for Trajectory Generation Using Reinforcement
# Learning With Zero-Shot Sim-to-Real Transfer*, IEEE Access; `docs/paper.md` says what each
# of its sections, equations and tables is) gives its agent's actor in Table 3: a
# convolutional encoder, fully connected layers, a GRU and a fully connected head; section 4
# below lists its layers. This notebook builds each piece from `ugvlearn.nn` (the plain
# layers, written to be read), looks inside its forward and backward passes, checks every
# gradient numerically, and finally assembles the Table 3 actor (`ugvlearn.nets`) and trains
# it a few steps (`ugvlearn.optim.Adam`). The last section shows that `ugvlearn.fast.layers`,
# what the trainer runs, gives the same numbers.
#
# Every layer in `ugvlearn.nn` is a pair of functions:
#
# ```
# y, cache = layer_forward(x, params)      # cache: a NamedTuple of what backward needs
# dx, grads = layer_backward(dy, cache)    # dy = dL/dy  ->  dL/dx and dL/dparams
# ```
#
# Set `UGVLEARN_SMALL=1` to run everything at small sizes (that is what CI does).

# %%
import os
import time

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import nets, nn, optim
from ugvlearn.gradcheck import numeric_gradient, relative_error

SMALL = os.environ.get("UGVLEARN_SMALL") == "1"
rng = np.random.default_rng(0)

# %% [markdown]
# ## 1. Linear: y = x Wᵀ + b
#
# Shapes: x (N, in), W (out, in) — PyTorch's layout — b (out,), y (N, out).
# With upstream gradient dy (N, out), the chain rule gives
#
# * dx = dy W  (N, in)
# * dW = dyᵀ x  (out, in)
# * db = Σₙ dy  (out,)

# %%
x = rng.standard_normal((4, 3))
W = rng.standard_normal((2, 3))
b = rng.standard_normal(2)
y, cache = nn.linear_forward(x, W, b)
dy = rng.standard_normal(y.shape)
dx, grads = nn.linear_backward(dy, cache)
print("y", y.shape, "dx", dx.shape, "dW", grads["weight"].shape, "db", grads["bias"].shape)

# the loss L = sum(dy * y) has dL/dy = dy, so finite differences of L check every gradient
loss = lambda: float(np.sum(dy * nn.linear_forward(x, W, b)[0]))  # noqa: E731
for name, analytic, wrt in (("x", dx, x), ("W", grads["weight"], W), ("b", grads["bias"], b)):
    err = relative_error(analytic, numeric_gradient(loss, wrt))
    print(f"d/d{name}: relative error {err:.1e}")
    assert err < 1e-8

# %% [markdown]
# ## 2. Convolution as one matrix product: im2col
#
# A valid convolution (padding 0) with kernel (kh, kw) and stride s, images NCHW:
#
# (C1)  y[n, o, p, q] = b[o] + Σ_{c,i,j} x[n, c, p·s+i, q·s+j] W[o, c, i, j]
#
# Shapes: x (N, C, H, W), W (O, C, kh, kw), b (O,), y (N, O, Ho, Wo) with
# Ho = ⌊(H − kh)/s⌋ + 1. Each output pixel reads one C×kh×kw patch. `im2col` copies every patch
# into one row of a matrix `cols` (N·Ho·Wo, C·kh·kw), in the order of `W[o].ravel()`; (C1) is
# then a single matrix product, `cols @ W_mat + b` with `W_mat = W.reshape(O, -1).T`
# (C·kh·kw, O), whose rows are the output pixels (n, p, q).
#
# Below: a 6×6 one-channel image, a 3×3 kernel, stride 1 → 4×4 = 16 patches of 9 values.

# %%
img = np.arange(36, dtype=float).reshape(1, 1, 6, 6)  # NCHW
cols = nn.im2col(img, 3, 3, 1)
print("cols:", cols.shape)

fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
axes[0].imshow(img[0, 0], cmap="viridis")
axes[0].add_patch(plt.Rectangle((0.5, 0.5), 3, 3, fill=False, ec="w", lw=2))
axes[0].set_title("input; white: the patch of output pixel (1, 1)")
axes[0].set_xlabel("column (pixel)")
axes[0].set_ylabel("row (pixel)")
axes[1].imshow(cols, cmap="viridis", aspect="auto")
axes[1].axhline(5, color="w", lw=2)
axes[1].set_title("im2col: one row per output pixel; white: row 5")
axes[1].set_xlabel("patch entry i·kw + j")
axes[1].set_ylabel("output pixel p·Wo + q")
plt.tight_layout()
plt.show()
assert np.array_equal(cols[5], img[0, 0, 1:4, 1:4].ravel())  # row 5 = output pixel (1, 1)

# %% [markdown]
# The GEMM result equals the loop definition (C1), `nn.conv2d_forward_naive`:

# %%
x = rng.standard_normal((2, 3, 11, 9))
Wc = rng.standard_normal((4, 3, 3, 3))
bc = rng.standard_normal(4)
y_gemm, conv_cache = nn.conv2d_forward(x, Wc, bc, stride=2)
y_loop = nn.conv2d_forward_naive(x, Wc, bc, stride=2)
print("output", y_gemm.shape, "max |gemm - loop| =", np.abs(y_gemm - y_loop).max())
assert np.allclose(y_gemm, y_loop, atol=1e-12)

# %% [markdown]
# Backward. With dy (N, O, Ho, Wo) laid out as dy2 (N·Ho·Wo, O), rows like `cols`:
#
# * dW_mat = colsᵀ dy2  (C·kh·kw, O), reshaped to W's (O, C, kh, kw); db = Σ_rows dy2
# * dcols = dy2 W_matᵀ  (N·Ho·Wo, C·kh·kw), and dx = `col2im(dcols)` (N, C, H, W): every
#   patch gradient is added back where the patch came from (overlapping patches add up).
#
# `col2im` is the adjoint (transpose) of `im2col`. Check the whole backward pass against
# finite differences:

# %%
dy = rng.standard_normal(y_gemm.shape)
dx, grads = nn.conv2d_backward(dy, conv_cache)
loss = lambda: float(np.sum(dy * nn.conv2d_forward(x, Wc, bc, 2)[0]))  # noqa: E731
err_x = relative_error(dx, numeric_gradient(loss, x))
err_W = relative_error(grads["weight"], numeric_gradient(loss, Wc))
err_b = relative_error(grads["bias"], numeric_gradient(loss, bc))
print(f"conv: dx error {err_x:.1e}, dW error {err_W:.1e}, db error {err_b:.1e}")
assert max(err_x, err_W, err_b) < 1e-6

# %% [markdown]
# ## 3. The GRU and backpropagation through an episode reset
#
# One step, gate order (r, z, n) as PyTorch:
#
# * (G1) r = σ(W_ir x + b_ir + W_hr h + b_hr)
# * (G2) z = σ(W_iz x + b_iz + W_hz h + b_hz)
# * (G3) n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))
# * (G4) h' = (1 − z) ⊙ n + z ⊙ h
#
# Sequences are time-major, x (T, B, I). A replayed sequence may contain the start of a new
# episode; `starts[t, b] = True` zeroes the hidden state before step t, so memory never leaks
# from one episode into the next — and in backward no gradient flows through the reset.

# %%
T, B, I, H = 8, 1, 3, 4
gru = nn.GRU(I, H, rng=rng, dtype=np.float64)
xs = rng.standard_normal((T, B, I))
h0 = rng.standard_normal((B, H))
starts = np.zeros((T, B), bool)
starts[4] = True  # a new episode begins at step 4
hs, gru_cache = gru.forward(xs, h0, starts)

# gradient of the last hidden state's first unit w.r.t. every input step
dhs = np.zeros_like(hs)
dhs[-1, 0, 0] = 1.0
gru.zero_grad()
dxs, dh0 = gru.backward(dhs, gru_cache)
influence = np.abs(dxs[:, 0]).sum(axis=1)
plt.figure(figsize=(6, 2.5))
plt.bar(range(T), influence)
plt.axvline(3.5, color="r", ls="--", label="episode reset")
plt.xlabel("input step t")
plt.ylabel("Σ_i |∂h_T[0] / ∂x_t[i]|")
plt.legend()
plt.title("BPTT: steps before the reset have no influence")
plt.show()
assert np.all(influence[:4] == 0) and np.all(influence[4:] > 0) and np.all(dh0 == 0)

# %% [markdown]
# The vectorised GRU equals a step-by-step transcription of (G1)–(G4), and its gradients
# pass the finite-difference check (here with the reset moved to step 3 of 6 and h0 ≠ 0):

# %%
p = gru.params
ref = nn.gru_forward_naive(xs, h0, starts, p["weight_ih"], p["weight_hh"], p["bias_ih"],
                           p["bias_hh"])
assert np.allclose(hs, ref, atol=1e-12)

xs6, starts6 = xs[:6].copy(), np.zeros((6, B), bool)
starts6[3] = True
w = rng.standard_normal((6, B, H))
loss = lambda: float(np.sum(w * gru.forward(xs6, h0, starts6)[0]))  # noqa: E731
gru.zero_grad()
_, c6 = gru.forward(xs6, h0, starts6)
dx6, dh06 = gru.backward(w, c6)
errors = {"x": relative_error(dx6, numeric_gradient(loss, xs6)),
          "h0": relative_error(dh06, numeric_gradient(loss, h0))}
errors.update({k: relative_error(gru.grads[k], numeric_gradient(loss, v))
               for k, v in gru.params.items()})
for k, e in errors.items():
    print(f"GRU d/d{k:9s} relative error {e:.1e}")
assert max(errors.values()) < 1e-6

# %% [markdown]
# ## 4. Modules, and the paper's actor (Table 3)
#
# The module classes wrap the pairs: each has `params` and `grads` dicts (same keys,
# torch-style names), `forward(x) -> (y, cache)` and `backward(dy, cache)`, which
# **accumulates** into `grads` (call `zero_grad()` first). `nets.SequenceNet` chains an
# encoder, fully connected layers, a GRU and a head over (T, B) sequences. Table 3 of the
# paper, the actor on a `(2, 84, 84)` observation (two 8.4 m × 8.4 m channels of 0.1 m cells):
#
# * encoder: Conv(2→32, 8×8, stride 4), Conv(32→64, 4×4, stride 2), Conv(64→64, 3×3,
#   stride 1), each + ReLU; the sizes follow Ho = ⌊(H − kh)/s⌋ + 1: 84 → 20 → 9 → 7, so the
#   flattened features are 64·7·7 = 3136;
# * fc: Linear 3136→512, Linear 512→256, each + ReLU;
# * GRU: one layer, hidden size 512, (G1)–(G4) of section 3;
# * head: Linear 512→256, Linear 256→128 (+ ReLU), Linear 128→2 + Tanh.
#
# `nets.paper_actor` builds it from the plain layers above:

# %%
actor = nets.paper_actor(rng=np.random.default_rng(0))
print(actor.encoder)
print(f"{actor.num_params():,} parameters")
Tn, Bn = (2, 2) if SMALL else (8, 4)
obs = (rng.random((Tn, Bn, 2, 84, 84)) < 0.1).astype(np.float32)
out, h_last, cache = actor.forward(obs)
print("outputs", out.shape, "hidden", h_last.shape)
assert out.shape == (Tn, Bn, 2) and np.all(np.abs(out) <= 1)
assert actor.params["pre.0.weight"].shape == (512, 3136)  # 64 * 7 * 7 features

# %% [markdown]
# Table 3's two tanh outputs are not yet SAC's actions. A SAC actor outputs the parameters of
# a distribution: for each of the dim(A) = 2 action dimensions (v_max, a_max) a mean μ and a
# raw log-std ρ, so 2·dim(A) = 4 outputs, with no tanh on them. The action is drawn from that
# Gaussian and *then* squashed by tanh and rescaled to [1, 4.5] m/s × [6, 10] m/s² (tutorial
# 02, section 1). `nets.paper_actor(out_dim=4, final_tanh=False)` is that actor (what
# `ugvlearn.sac` builds for the paper's preset):

# %%
sac_actor = nets.paper_actor(4, rng=np.random.default_rng(0), final_tanh=False)
out_sac, _, _ = sac_actor.forward(obs)
mu, raw_log_std = out_sac[..., :2], out_sac[..., 2:]
print("SAC actor outputs", out_sac.shape, "-> mean", mu.shape, "and raw log-std",
      raw_log_std.shape, "; head:", sac_actor.head.layers[-1])
assert out_sac.shape == (Tn, Bn, 4)
assert sac_actor.num_params() == actor.num_params() + 2 * (128 + 1)  # 2 more output units

# %% [markdown]
# One training step: forward, a loss gradient, backward, Adam (`ugvlearn.optim`). Here the
# "loss" pulls Table 3's first output at every step towards +0.5; a few Adam steps move it
# there.

# %%
opt = optim.Adam(actor.params, actor.grads, lr=1e-3)
target = 0.5
for step in range(3 if SMALL else 20):
    out, _, cache = actor.forward(obs)
    loss = float(np.mean((out[..., 0] - target) ** 2))
    dout = np.zeros_like(out)
    dout[..., 0] = 2 * (out[..., 0] - target) / out[..., 0].size
    actor.zero_grad()
    actor.backward(dout, cache)
    opt.step()
    if step == 0:
        first_loss = loss
print(f"loss {first_loss:.4f} -> {loss:.4f}")
assert loss < first_loss

# %% [markdown]
# ## 5. The same numbers, computed for speed: `ugvlearn.fast.layers`
#
# The trainer runs the fast twin of its networks, built beside the plain ones:
# `ugvlearn.fast.nets.from_plain` rebuilds a plain net from `ugvlearn.fast.layers`, sharing
# the same parameter arrays, computed in an NHWC layout (one convolution's GEMM output is the
# next one's input), with reused buffers, in-place ReLUs, threads over the batch and one
# im2col shared by the SAC agent's five networks. The outputs agree to float32 rounding;
# `SACConfig.plain_nn = True` (`ugvlearn train --set sac.plain_nn=true`) trains with the plain
# layers instead.
#
# How much faster depends on the batch and on the machine: the threads pay off on a training
# batch when cores are free, and gain nothing on a tiny batch or a busy machine. So the timing
# below uses a batch of 8 steps × 4 sequences in every mode, takes the best of three runs,
# and is *this machine's, now*; `python benchmarks/bench_nn.py --plain` measures it with
# care. The check is that both give the same numbers.

# %%
from ugvlearn.fast.nets import from_plain  # noqa: E402  (the speed-up, named as such)

plain = nets.paper_actor(rng=np.random.default_rng(1))
fast = from_plain(nets.paper_actor(rng=np.random.default_rng(1)))
print(type(fast).__name__, fast.encoder.layers[0])
obs_t = (rng.random((8, 4, 2, 84, 84)) < 0.1).astype(np.float32)   # the same size in any mode
times = {}
for name, net in (("plain", plain), ("fast", fast)):
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        out, _, cache = net.forward(obs_t)
        net.zero_grad()
        net.backward(np.ones_like(out), cache)
        runs.append(time.perf_counter() - t0)
    times[name] = min(runs)
    print(f"{name}: forward + backward, best of 3: {1e3 * times[name]:.0f} ms")
print(f"plain / fast = {times['plain'] / times['fast']:.2f} on this machine now")
np.testing.assert_allclose(fast.forward(obs_t)[0], plain.forward(obs_t)[0], rtol=1e-4,
                           atol=1e-5)
np.testing.assert_allclose(fast.grads["encoder.0.weight"], plain.grads["encoder.0.weight"],
                           rtol=1e-3, atol=1e-5)

# %% [markdown]
# ## Summary
#
# * Each layer is a forward/backward pair with a named cache; modules add parameter dicts
#   and accumulate gradients.
# * A convolution is im2col + one GEMM; its input gradient is col2im, the adjoint of im2col,
#   of the patch gradients.
# * A GRU over a sequence is one GEMM for all input projections, then a loop over time;
#   BPTT runs the loop backwards, and `starts` cuts both the memory and its gradient.
# * Finite differences in float64 check every gradient to ~1e-8.
# * Table 3's actor ends in 2 tanh outputs; SAC's actor is the same network with 2·dim(A)
#   outputs (mean and raw log-std) and no tanh: the squash comes after sampling (tutorial 02).
# * `ugvlearn.fast` computes the same layers for speed, beside the plain ones, on the same
#   parameter arrays.
#
# ## What you should now be able to do
#
# * state the shapes of a layer's input, parameters and output, and derive its backward pass
#   with the chain rule (exercises 2 and 4);
# * explain im2col and col2im as a linear map and its adjoint (exercise 1);
# * check any backward pass with `numeric_gradient` and `relative_error` (exercise 2);
# * say what an episode reset does to the GRU's memory and gradient (exercise 3).
#
# ## Exercises
#
# Solutions: `tutorials/solutions/01_nn.py`.
#
# 1. Show numerically that `col2im` is the adjoint of `im2col`: ⟨im2col(x), c⟩ = ⟨x, col2im(c)⟩
#    for random x (N, C, H, W) and c of im2col's output shape.
# 2. Write a sigmoid forward/backward pair in the style of `relu_forward` / `relu_backward`
#    (use `nn.sigmoid`) and check its backward pass with `numeric_gradient`.
# 3. Why is the GRU's `dh0` exactly zero for a row whose episode starts at step 0? Check it.
# 4. A 1×1 convolution with stride 1 is a `Linear` layer applied at every pixel. Show that
#    `conv2d_forward` with W (O, C, 1, 1) equals `linear_forward` on the pixels (N·H·W, C).
