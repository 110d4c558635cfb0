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
# # 03 · Solutions to the B-spline exercises
#
# Each answer rebuilds what it needs from `ugvlearn.bspline` and checks itself.

# %%
import numpy as np

from ugvlearn import bspline

Q = np.array([[0, 0], [1, 0.2], [2, 1.5], [3.5, 1.8], [4.5, 0.5], [5.5, 0.2], [7, 1.0],
              [8, 2.0]], dtype=float)                   # the spline of section 2
spline = bspline.UniformBSpline(Q, ts=0.5)
t = np.linspace(0, spline.duration, 400)
p = spline.position(t)

# %% [markdown]
# ## 1. Affine invariance
#
# Each point of the curve is $\sum_k w_k Q_{j+k}$ with weights summing to 1, so
# $\sum_k w_k (Q_{j+k} + d) = p(t) + d$.

# %%
d = np.array([3.0, -1.0])
moved = bspline.UniformBSpline(Q + d, spline.ts)
assert np.allclose(moved.position(t), p + d)
print("translated by", d, "- max error", np.abs(moved.position(t) - p - d).max())

# %% [markdown]
# ## 2. Local support
#
# $Q_5$ enters segments $j = 2 .. 5$ (those that blend $Q_j .. Q_{j+3}$ with
# $j \le 5 \le j + 3$), times $[2 t_s, 6 t_s]$; the spline has only 5 segments, so here
# $[1.0, 2.5]$ s.

# %%
Q5 = Q.copy()
Q5[5] += [0.0, 1.0]
changed = np.abs(bspline.UniformBSpline(Q5, spline.ts).position(t) - p).max(axis=1) > 1e-12
t_changed = t[changed]
print(f"moving Q_5 changes t in [{t_changed.min():.2f}, {t_changed.max():.2f}] s")
assert t_changed.min() >= (5 - 3) * spline.ts - 1e-9 and t_changed.max() <= 6 * spline.ts

# %% [markdown]
# ## 3. Reallocation multiplies the duration by r
#
# `reallocate_time` keeps the number of segments and multiplies the knot span by r,
# so the duration $(N - 3)\,t_s$ grows by exactly r.

# %%
theta = np.linspace(0, 1.5 * np.pi, 20)
circle = 2.0 * np.stack([np.cos(theta), np.sin(theta)], axis=1)
fast = bspline.fit_bspline(circle, 0.12)
assert np.isclose(bspline.reallocate_time(fast, 1.7).duration, 1.7 * fast.duration)
print(f"{fast.duration:.3f} s -> {bspline.reallocate_time(fast, 1.7).duration:.3f} s")
