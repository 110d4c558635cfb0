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
# # 01 · Solutions to the exercises of "Neural networks by hand"
#
# Each answer rebuilds what it needs from `ugvlearn.nn` and asserts its result.

# %%
import numpy as np

from ugvlearn import nn
from ugvlearn.gradcheck import numeric_gradient, relative_error

rng = np.random.default_rng(0)

# %% [markdown]
# ## 1. `col2im` is the adjoint of `im2col`
#
# im2col is linear in x: cols = M x for a (0/1) matrix M that copies each input entry into
# every patch that reads it. Its adjoint Mᵀ adds each patch entry back onto the input entry it
# came from, which is what col2im does; so ⟨M x, c⟩ = ⟨x, Mᵀ c⟩ for every x and c.

# %%
x = rng.standard_normal((2, 3, 7, 8))
kh, kw, s = 3, 2, 2
cols = nn.im2col(x, kh, kw, s)
c = rng.standard_normal(cols.shape)
lhs = float(np.vdot(cols, c))
rhs = float(np.vdot(x, nn.col2im(c, x.shape, kh, kw, s)))
print(f"<im2col(x), c> = {lhs:.10f}, <x, col2im(c)> = {rhs:.10f}")
assert abs(lhs - rhs) < 1e-10 * max(1.0, abs(lhs))

# %% [markdown]
# ## 2. A sigmoid pair
#
# y = σ(x) has dy/dx = σ(x)(1 − σ(x)) = y(1 − y), so the cache needs only y, exactly like
# tanh's (whose derivative is 1 − y²).


# %%
def sigmoid_forward(x):
    """y = sigmoid(x), any shape. Returns y, ActivationCache(y)."""
    y = nn.sigmoid(x)
    return y, nn.ActivationCache(y)


def sigmoid_backward(dy, cache):
    """dx = dy y (1 - y). Returns (dx, {})."""
    return dy * cache.y * (1 - cache.y), {}


xs = rng.standard_normal((4, 5))
w = rng.standard_normal((4, 5))
y, cache = sigmoid_forward(xs)
dx, _ = sigmoid_backward(w, cache)
err = relative_error(dx, numeric_gradient(lambda: float(np.sum(w * sigmoid_forward(xs)[0])),
                                          xs))
print(f"sigmoid: relative error {err:.1e}")
assert err < 1e-8

# %% [markdown]
# ## 3. Why `dh0` vanishes for a row that starts at step 0
#
# `starts[0, b] = True` zeroes row b's hidden state *before* step 0: h = h0 · keep[0] with
# keep[0, b] = 0. Nothing after that reads h0[b], so the loss does not depend on it, and the
# backward pass multiplies the gradient flowing into h0 by the same keep = 0
# (`dh_next = dh_prev * keep[t]`).

# %%
T, B, I, H = 5, 3, 2, 4
gru = nn.GRU(I, H, rng=rng, dtype=np.float64)
xg, h0 = rng.standard_normal((T, B, I)), rng.standard_normal((B, H))
starts = np.zeros((T, B), bool)
starts[0, 1] = True  # row 1's episode starts at step 0
hs, c = gru.forward(xg, h0, starts)
_, dh0 = gru.backward(np.ones_like(hs), c)
print("dh0 per row:", np.abs(dh0).sum(axis=1))
assert np.all(dh0[1] == 0) and np.all(dh0[[0, 2]] != 0)

# %% [markdown]
# ## 4. A 1×1 convolution is a Linear layer at every pixel
#
# With kh = kw = 1 and s = 1, (C1) reads y[n, o, p, q] = b[o] + Σ_c x[n, c, p, q] W[o, c]:
# the pixel's C channels times W (O, C). Move the channels last, flatten the pixels to rows
# (N·H·W, C), apply `linear_forward`, and put the channels back.

# %%
N, C, Hh, Ww, O = 2, 3, 5, 4, 6
x1 = rng.standard_normal((N, C, Hh, Ww))
W1, b1 = rng.standard_normal((O, C, 1, 1)), rng.standard_normal(O)
y_conv, _ = nn.conv2d_forward(x1, W1, b1, stride=1)
pixels = x1.transpose(0, 2, 3, 1).reshape(-1, C)  # (N*H*W, C)
y_lin, _ = nn.linear_forward(pixels, W1.reshape(O, C), b1)
y_lin = y_lin.reshape(N, Hh, Ww, O).transpose(0, 3, 1, 2)
print("max |conv - linear| =", np.abs(y_conv - y_lin).max())
assert np.allclose(y_conv, y_lin, atol=1e-12)
