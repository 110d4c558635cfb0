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
# # 03 · Uniform cubic B-splines: the planner's trajectories
#
# EGO-Planner (Zhou et al., "EGO-Planner: An ESDF-free Gradient-based Local Planner for
# Quadrotors", IEEE RA-L 2021), the trajectory generator of the paper (*Real-Time Parameter
# Control for Trajectory Generation Using Reinforcement Learning With Zero-Shot Sim-to-Real
# Transfer*, §III-C; `docs/paper.md`), represents every trajectory as a **uniform
# cubic B-spline**: N control points $Q_0..Q_{N-1}$ (here in the plane, an `(N, 2)` array) and
# one knot span $t_s$ (seconds). The planner moves the control points; the two numbers the
# learned agent sets, $v_{max}$ and $a_{max}$, act on the spline's derivatives. This notebook
# builds the pieces from `ugvlearn.bspline`:
#
# 1. the basis and its matrix form, 2. derivatives and their control points,
# 3. a cross-check against SciPy, 4. fitting points with boundary conditions (EGO's
# `parameterizeToBspline`), 5. the feasibility check and time reallocation.
#
# Set `UGVLEARN_SMALL=1` to run at small sizes (CI does).

# %%
import os

import matplotlib.pyplot as plt
import numpy as np
from scipy.interpolate import BSpline

from ugvlearn import bspline

SMALL = os.environ.get("UGVLEARN_SMALL") == "1"
rng = np.random.default_rng(0)

# %% [markdown]
# ## 1. The basis: four cubics per segment
#
# With knots $u_i = (i - 3)\,t_s$ the usable time is $[0, (N-3)\,t_s]$: $N - 3$ segments.
# Segment $j$ covers $[j t_s, (j+1) t_s)$ and, with $s = t/t_s - j \in [0, 1)$,
#
# $$p(t) = [1, s, s^2, s^3]\; M \; [Q_j, Q_{j+1}, Q_{j+2}, Q_{j+3}]^T,\qquad
# M = \tfrac16\begin{bmatrix}1&4&1&0\\-3&0&3&0\\3&-6&3&0\\-1&3&-3&1\end{bmatrix}.$$
#
# Each point of the curve is a weighted average of four control points (the weights sum to 1
# and are never negative), so the curve stays inside the convex hull of every four
# consecutive control points.

# %%
print("M =\n", bspline.BASIS_MATRIX * 6, "/ 6")
s = np.linspace(0, 1, 101)
W = bspline.basis(s)                                   # (101, 4)
fig, ax = plt.subplots(figsize=(5, 3))
for k in range(4):
    ax.plot(s, W[:, k], label=f"weight of Q_(j+{k})")
ax.set_xlabel("s = t / t_s - j (position in the segment, no unit)")
ax.set_ylabel("weight (no unit)")
ax.legend(fontsize=8), ax.set_title("cubic B-spline basis on one segment")
plt.show()
assert np.allclose(W.sum(axis=1), 1.0) and W.min() >= -1e-12   # up to rounding

# %% [markdown]
# ## 2. A spline, its control polygon and its derivatives
#
# The derivatives are B-splines of lower degree with control points (EGO's notation)
#
# * $V_i = (Q_{i+1} - Q_i)/t_s$ — velocity, a quadratic spline, $(N-1, 2)$;
# * $A_i = (Q_{i+2} - 2Q_{i+1} + Q_i)/t_s^2$ — acceleration, a linear spline, $(N-2, 2)$;
# * $J_i = (Q_{i+3} - 3Q_{i+2} + 3Q_{i+1} - Q_i)/t_s^3$ — jerk, constant per segment.
#
# By the convex-hull property, $|v(t)| \le \max_i |V_i|$ and $|a(t)| \le \max_i |A_i|$ — the
# planner limits speed and acceleration through these control points.

# %%
Q = np.array([[0, 0], [1, 0.2], [2, 1.5], [3.5, 1.8], [4.5, 0.5], [5.5, 0.2], [7, 1.0],
              [8, 2.0]], dtype=float)
spline = bspline.UniformBSpline(Q, ts=0.5)
t = np.linspace(0, spline.duration, 400)
p, v, a = spline.position(t), spline.velocity(t), spline.acceleration(t)
knots = np.arange(spline.n_segments + 1) * spline.ts
print(spline, "| positions", p.shape, "velocities", v.shape)

fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
axes[0].plot(Q[:, 0], Q[:, 1], "o--", color="grey", label="control polygon")
axes[0].plot(p[:, 0], p[:, 1], label="curve")
axes[0].plot(*spline.knot_positions().T, "k.", label="knot points")
axes[0].set_aspect("equal")
axes[0].legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.6), ncol=3)
axes[0].set(xlabel="x (m)", ylabel="y (m)", title="the curve and its control points")
V, A = spline.velocity_control_points(), spline.acceleration_control_points()
axes[1].plot(t, np.linalg.norm(v, axis=1), label="|v(t)|")
axes[1].axhline(np.linalg.norm(V, axis=1).max(), ls=":", color="r", label="max |V_i|")
axes[1].set(xlabel="t (s)", ylabel="speed (m/s)", title="speed and its bound")
axes[1].legend(fontsize=8)
axes[2].plot(t, np.linalg.norm(a, axis=1), label="|a(t)|")
axes[2].plot(knots, np.linalg.norm(A, axis=1), "r.", label="|A_i| at the knots")
axes[2].set(xlabel="t (s)", ylabel="acceleration (m/s²)",
            title="acceleration: linear between the knots")
axes[2].legend(fontsize=8)
plt.tight_layout()
plt.show()

v_peak, a_peak = bspline.peak_speed_acceleration(spline)
v_seen, a_seen = bspline.sampled_peak_speed_acceleration(spline, 4000)
print(f"speed: sampled {v_seen:.3f} <= bound {v_peak:.3f}; accel: sampled {a_seen:.3f} "
      f"<= bound {a_peak:.3f}")
assert v_seen <= v_peak + 1e-9 and a_seen <= a_peak + 1e-9

# %% [markdown]
# ## 3. Cross-check against SciPy
#
# `scipy.interpolate.BSpline` with the same knot vector and coefficients is the same curve;
# positions and all derivatives agree to rounding error (the jerk only inside segments, it
# jumps at the knots).

# %%
ref = BSpline(spline.knots, Q, 3)
t_in = np.linspace(0, spline.duration * (1 - 1e-12), 500)
t_mid = (np.arange(spline.n_segments) + 0.37) * spline.ts
errors = [np.abs(spline.position(t_in) - ref(t_in)).max(),
          np.abs(spline.velocity(t_in) - ref(t_in, 1)).max(),
          np.abs(spline.acceleration(t_in) - ref(t_in, 2)).max(),
          np.abs(spline.jerk(t_mid) - ref(t_mid, 3)).max()]
print("max |ours - scipy| for p, v, a, j:", ["%.1e" % e for e in errors])
assert max(errors) < 1e-10

# %% [markdown]
# ## 4. Fitting points with boundary conditions
#
# The planner turns a path into a spline with EGO's `parameterizeToBspline`: K points
# $P_k$ meant for times $k\,t_s$, plus start and end velocity and acceleration, give K + 2
# control points by least squares over the $(K+4) \times (K+2)$ system
#
# * position rows $\tfrac16[1\;4\;1]$ on $Q_k, Q_{k+1}, Q_{k+2}$ (the curve at knot k),
# * velocity rows $\tfrac1{2t_s}[-1\;0\;1]$ at both ends,
# * acceleration rows $\tfrac1{t_s^2}[1\;-2\;1]$ at both ends.

# %%
K = 12 if SMALL else 25
ts = 0.3
tk = np.arange(K) * ts
points = np.stack([tk, np.sin(tk)], axis=1)          # a path sampled at the knot times
v0, a0 = np.array([1.0, 1.0]), np.array([0.0, 0.0])   # the path's own start derivatives
v1 = np.array([1.0, np.cos(tk[-1])])
a1 = np.array([0.0, -np.sin(tk[-1])])
fit = bspline.fit_bspline(points, ts, v0, a0, v1, a1)
print(bspline.fit_matrix(4, ts).round(2))                   # the system for K = 4
print(f"{K} points -> {len(fit.control_points)} control points, duration {fit.duration:.2f} s")

tt = np.linspace(0, fit.duration, 300)
fig, ax = plt.subplots(figsize=(7, 3))
ax.plot(*fit.control_points.T, "o--", color="grey", label="control points")
ax.plot(*fit.position(tt).T, label="fitted spline")
ax.plot(*points.T, "k.", label="points")
ax.legend(fontsize=8), ax.set_aspect("equal")
ax.set(xlabel="x (m)", ylabel="y (m)", title=f"{K} points of y = sin x fitted")
plt.show()

err_p = np.abs(fit.position(tk) - points).max()
err_v = np.abs(fit.velocity(0.0) - v0).max()
print(f"position error {err_p:.1e} m, start velocity error {err_v:.1e} m/s")
assert err_p < 2e-3 and err_v < 2e-2

# %% [markdown]
# The planner then overwrites the first three control points so the spline starts *exactly*
# at the rover's state: `boundary_control_points` inverts the three boundary rows.

# %%
p0, vv0, aa0 = np.array([1.0, 2.0]), np.array([0.5, 0.0]), np.array([0.0, 1.0])
Q3 = bspline.boundary_control_points(p0, vv0, aa0, ts)
exact = bspline.UniformBSpline(np.vstack([Q3, fit.control_points[3:]]), ts)
print(exact.position(0.0), exact.velocity(0.0), exact.acceleration(0.0))
assert np.allclose([exact.position(0.0), exact.velocity(0.0), exact.acceleration(0.0)],
                   [p0, vv0, aa0])

# %% [markdown]
# ## 5. Feasibility and time reallocation
#
# A trajectory is feasible when $\max_i |V_i| \le v_{max}$ and $\max_i |A_i| \le a_{max}$ —
# Euclidean norms (a rover's speed), where EGO-Planner limits each axis separately and so
# allows $\sqrt2\,v_{max}$ diagonally. Slowing a spline down by a factor r (same control
# points, $t_s \to r\,t_s$) divides $V$ by r and $A$ by $r^2$, so
#
# $$r = \max\big(v_{peak}/v_{max},\ \sqrt{a_{peak}/a_{max}}\big)$$
#
# is the smallest stretch that makes it feasible. EGO then *refits* the stretched curve with
# the new uniform $t_s$ and the boundary conditions (the rover's start state does not scale).

# %%
# three quarters of a circle of radius 2 m at about 4 m/s: too fast for v_max = 2 m/s
theta = np.linspace(0, 1.5 * np.pi, 20)
w = (theta[1] - theta[0]) / 0.12                               # angular rate, rad/s
circle = 2.0 * np.stack([np.cos(theta), np.sin(theta)], axis=1)
vel = lambda th: 2.0 * w * np.array([-np.sin(th), np.cos(th)])         # noqa: E731
acc = lambda th: -2.0 * w ** 2 * np.array([np.cos(th), np.sin(th)])    # noqa: E731
fast = bspline.fit_bspline(circle, 0.12, vel(theta[0]), acc(theta[0]), vel(theta[-1]),
                           acc(theta[-1]))
v_max, a_max = 2.0, 6.0
ratio = bspline.feasibility_ratio(fast, v_max, a_max)
slow = bspline.reallocate_time(fast, ratio)
for _ in range(3):                      # the refit can overshoot a little: repeat if needed
    r = bspline.feasibility_ratio(slow, v_max, a_max)
    if r <= 1.0:
        break
    slow = bspline.reallocate_time(slow, r)
print(f"ratio {ratio:.2f}: duration {fast.duration:.2f} s -> {slow.duration:.2f} s")

fig, axes = plt.subplots(1, 2, figsize=(11, 3))
for sp, name in [(fast, "before"), (slow, "after")]:
    tt = np.linspace(0, sp.duration, 500)
    axes[0].plot(tt, np.linalg.norm(sp.velocity(tt), axis=1), label=name)
    axes[1].plot(tt, np.linalg.norm(sp.acceleration(tt), axis=1), label=name)
axes[0].axhline(v_max, color="r", ls=":", label="v_max")
axes[1].axhline(a_max, color="r", ls=":", label="a_max")
axes[0].set(xlabel="t (s)", ylabel="speed (m/s)", title="speed, before and after")
axes[1].set(xlabel="t (s)", ylabel="acceleration (m/s²)", title="acceleration, before and after")
axes[0].legend(), axes[1].legend()
plt.tight_layout()
plt.show()
v_s, a_s = bspline.sampled_peak_speed_acceleration(slow, 4000)
print(f"after: peak speed {v_s:.2f} (limit {v_max}), peak accel {a_s:.2f} (limit {a_max})")
assert v_s <= 1.05 * v_max and a_s <= 1.05 * a_max

# %% [markdown]
# ## Summary
#
# * A uniform cubic B-spline is N control points and one knot span; segment j blends
#   $Q_j..Q_{j+3}$ with the basis matrix M; the duration is $(N-3)\,t_s$.
# * Velocity, acceleration and jerk have their own control points; the convex hull bounds
#   speed and acceleration by them, which is how the planner enforces $v_{max}, a_{max}$.
# * `fit_bspline` is EGO's least-squares fit with boundary velocity/acceleration rows;
#   `boundary_control_points` pins the start state exactly.
# * Time reallocation stretches time by $r = \max(v_{peak}/v_{max}, \sqrt{a_{peak}/a_{max}})$
#   and refits; our feasibility uses Euclidean norms, not EGO's per-axis box.
#
# ## What you should now be able to do
#
# * evaluate a uniform cubic B-spline by hand from its basis matrix, and say why it keeps
#   every translation of its control points (exercise 1);
# * say which part of a curve one control point moves (exercise 2);
# * bound a spline's speed and acceleration by its derivative control points, and compute
#   the time stretch that makes it feasible (exercise 3).
#
# ## Exercises
#
# Answers: `tutorials/solutions/03_bspline.py`.
#
# 1. Translating every control point by d translates the curve by d (affine invariance).
# 2. Show that moving one control point changes the curve on at most four segments
#    (local support): find which times change when you move $Q_5$.
# 3. Reallocating by r multiplies the duration by exactly r; check it.
