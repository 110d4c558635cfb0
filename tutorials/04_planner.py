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
# # 04 · An EGO-style gradient planner in 2-D
#
# The paper (*Real-Time Parameter Control for Trajectory Generation Using Reinforcement
# Learning With Zero-Shot Sim-to-Real Transfer*, §III-C; `docs/paper.md`) drives its rover
# with **EGO-Planner** (Zhou et al., "EGO-Planner: An ESDF-free Gradient-based Local Planner
# for Quadrotors", IEEE RA-L 2021) and lets the learned agent choose the planner's $v_{max}$
# and $a_{max}$ at every step. `ugvlearn.planner` is a small planar version of it. One call
# of `replan(state, goal, grid, v_max, a_max)`:
#
# 1. **initial path** (`ugvlearn.planner_geometry`) — a straight line (or the rest of the
#    previous plan) to a local target at most 7.5 m away, timed with the knot span
#    $t_s = 0.4\,\text{m} / v_{max} \cdot 1.2$ and fitted as a B-spline (notebook 03); the
#    first three control points are fixed by the rover's state;
# 2. **{p, v} pairs** — for every run of the control polygon through an obstacle, an A* path
#    around it gives each control point an obstacle-surface point p and a push direction v;
# 3. **optimisation** of $f = \lambda_s J_s + \lambda_c J_c + \lambda_d J_d$ with L-BFGS
#    (`ugvlearn.lbfgs`);
# 4. **rebound** — re-check the curve, add pairs for new collisions, optimise again;
# 5. **time reallocation and refine** if $v_{max}$ or $a_{max}$ is exceeded;
# 6. an **emergency stop** when all of that fails.
#
# What the planner adds to EGO for speed or from tuning is in `ugvlearn.planner_extras` and
# on by default; `PlannerConfig(extras=False)` is the plain EGO path, which sections 5 and 7
# step through by hand. Set `UGVLEARN_SMALL=1` for small sizes.
#
# **The 1.2, `PlannerConfig.ts_factor`.** The initial path puts one control point every
# `ctrl_pt_spacing` = 0.4 m and one knot span $t_s$ between them, so it cruises at
# $0.4 / t_s = v_{max} / 1.2$: EGO's margin below the limit. The optimiser may then make the
# curve faster (bending it around an obstacle puts more metres into the same knot spans) up
# to $v_{max}$, where the feasibility cost stops it. So on open ground a plan, and the rover
# that follows it (notebook 05), cruises at about $v_{max}/1.2$: 1.25 m/s for the paper's
# baseline $v_{max} = 1.5$ m/s. Section 8 measures it.

# %%
import os
import time

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import bspline, lbfgs, planner, planner_extras, planner_geometry
from ugvlearn.bspline import UniformBSpline, curve_points, sampled_peak_speed_acceleration
from ugvlearn.gradcheck import numeric_gradient, relative_error
from ugvlearn.grid import OccupancyGrid
from ugvlearn.world import RoverConfig, generate_map

SMALL = os.environ.get("UGVLEARN_SMALL") == "1"
N_MAPS = 12 if SMALL else 100
RADIUS = RoverConfig().radius


def problem(seed, distance=(6.0, 7.0)):
    """A 250-obstacle map from world.generate_map, inflated by the rover radius, and a free
    start/goal pair ``distance`` metres apart."""
    rng = np.random.default_rng(seed)
    grid = generate_map(rng, 250).grid.inflate(RADIUS)
    start, goal = planner_extras.sample_start_goal(rng, grid, distance)
    return grid, start, goal


def show_map(ax, grid, start, goal, pad=1.5):
    """The inflated obstacles (grey) in a square around start and goal, in map metres."""
    ax.imshow(grid.occupied, origin="lower", extent=grid.extent, cmap="Greys", alpha=0.8)
    ax.plot(*start, "go", label="start")
    ax.plot(*goal, "r*", ms=10, label="goal")
    centre, half = (start + goal) / 2, np.abs(goal - start).max() / 2 + pad
    ax.set_xlim(centre[0] - half, centre[0] + half), ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x, east (m)"), ax.set_ylabel("y, north (m)")


def curve(Q, n=300):
    return UniformBSpline(Q, 1.0).sample(n)[1]       # the geometry does not depend on ts


# %% [markdown]
# ## 1. A problem that needs the rebound
#
# The maps are the densest curriculum level of the paper (250 obstacles on 50 m x 50 m,
# cylinders and boxes), inflated by the rover's radius, which is what the environment hands the
# planner. We look for a problem whose straight line hits obstacles so that the optimiser
# needs several rebound rounds, and keep every round with `record_history=True`.

# %%
config = planner.PlannerConfig(record_history=True)
for seed in range(100):
    grid, start, goal = problem(seed)
    result = planner.replan(planner.PlanState(start), goal, grid, 2.5, 6.0, config=config)
    if result.status == "ok" and result.rebounds >= 2:
        break
example_seed = seed
print(f"seed {seed}: status {result.status}, {result.rebounds} rebounds, "
      f"{len(result.pairs)} pairs, {result.iterations} L-BFGS iterations, "
      f"{result.time_s * 1e3:.1f} ms")
print("rounds:", [label for label, _ in result.history])
assert result.status == "ok" and result.rebounds >= 1

# %% [markdown]
# ## 2. The initial path and its colliding runs
#
# `planner_geometry.colliding_runs` samples the control polygon (and the curve) and returns runs
# `(in_id, out_id)`: the last free control point before an obstacle and the first one after.
# A* (8-connected, on the grid, inside a window around the two points) finds a way around.

# %%
Q0 = result.history[0][1]
runs = planner_geometry.colliding_runs(Q0, grid, config.collision_step)
print("colliding runs (in_id, out_id):", runs)
fig, ax = plt.subplots(figsize=(7, 7))
show_map(ax, grid, start, goal)
ax.plot(*Q0.T, "o--", color="grey", ms=3, label="initial control polygon")
for a, b in runs:
    path = planner_geometry.astar(grid, Q0[a], Q0[b], config.astar_margin)
    ax.plot(*Q0[a:b + 1].T, "r-", lw=2)
    if path is not None:
        ax.plot(*path.T, "c-", lw=1.5, label=f"A* path for run {a}-{b}")
ax.legend(fontsize=8)
plt.show()
assert runs, "the initial path of this problem collides"

# %% [markdown]
# ## 3. The {p, v} pairs
#
# For each control point $Q_j$ of a run, the line through $Q_j$ normal to the local tangent
# $Q_{j+1} - Q_{j-1}$ meets the A* path; $v$ is the unit vector from $Q_j$ toward that
# intersection and $p$ the obstacle surface, found by walking from the intersection back to
# $Q_j$ until the first occupied cell. $d = (Q_j - p)\cdot v$ is then a signed distance to the
# obstacle *along v*: negative inside it. EGO-Planner needs no distance field: only these pairs.

# %%
pairs, _ = planner_geometry.make_pairs(Q0, grid, runs, free=(3, len(Q0) - 3),
                                       pairs=planner.CollisionPairs.empty(), config=config)
d = np.einsum("md,md->m", Q0[pairs.index] - pairs.p, pairs.v)
print("control points with pairs:", pairs.index, "\nd = (Q - p).v:", d.round(2))
fig, ax = plt.subplots(figsize=(7, 7))
show_map(ax, grid, start, goal)
ax.plot(*Q0.T, "o--", color="grey", ms=3)
ax.quiver(*pairs.p.T, *pairs.v.T, color="r", scale=12, width=0.006, label="v at p")
ax.plot(*Q0[pairs.index].T, "bx", label="Q_j with a pair")
ax.legend(fontsize=8)
plt.show()
assert np.allclose(np.linalg.norm(pairs.v, axis=1), 1.0)

# %% [markdown]
# ## 4. The cost terms
#
# **Collision** (EGO Eq. 4–6), per pair: with $c = d_0 - d$ (clearance $d_0 = 0.5$ m),
# $j(c) = c^3$ for $0 < c \le d_0$ and $3d_0c^2 - 3d_0^2c + d_0^3$ beyond — zero once the point
# is $d_0$ in front of the surface, smooth, and only quadratic deep inside (so gradients stay
# moderate). Below: $j$ over $c$, and the cost one pair puts on a control point anywhere in
# the plane.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
c = np.linspace(-0.3, 1.5, 300)
surface_at_0 = planner.CollisionPairs(index=np.array([0]), p=np.zeros((1, 2)),
                                      v=np.array([[1.0, 0.0]]))     # one pair: p = 0, v = +x
costs = [planner.collision_cost(np.array([[config.dist0 - ci, 0.0]]), surface_at_0,
                                config.dist0)[0] for ci in c]
axes[0].plot(c, costs, label="j(c)")
axes[0].axvline(0.0, ls="--", color="g", label="c = 0: d = dist0 in front of the surface")
axes[0].axvline(config.dist0, ls=":", color="k", label="c = dist0: on the surface (d = 0)")
axes[0].set(xlabel="c = dist0 - d (m)", ylabel="j(c) (m³)", title="collision cost of one pair")
axes[0].legend(fontsize=8)
m = 0
Xc, Yc = np.meshgrid(np.linspace(-1.5, 1.5, 120) + pairs.p[m, 0],
                   np.linspace(-1.5, 1.5, 120) + pairs.p[m, 1])
pair_m = planner.CollisionPairs(np.array([0]), pairs.p[m:m + 1], pairs.v[m:m + 1])
field = np.array([[planner.collision_cost(np.array([[x, y]]), pair_m, config.dist0)[0]
                   for x, y in zip(xr, yr)] for xr, yr in zip(Xc, Yc)])
show_map(axes[1], grid, start, goal)
im = axes[1].contourf(Xc, Yc, field, levels=20, alpha=0.6, cmap="Reds")
axes[1].quiver(*pairs.p[m], *pairs.v[m], color="b", scale=8)
axes[1].set_xlim(Xc.min(), Xc.max()), axes[1].set_ylim(Yc.min(), Yc.max())
axes[1].set_title(f"cost of moving Q_{pairs.index[m]} (pair {m})")
plt.colorbar(im, ax=axes[1], label="j of the pair (m³)")
plt.tight_layout()
plt.show()

# %% [markdown]
# **Smoothness** $J_s = \sum_i |Q_{i+3} - 3Q_{i+2} + 3Q_{i+1} - Q_i|^2$ (the jerk control
# points times $t_s^3$), **feasibility** $J_d = \sum_i \max(|V_i| - v_{max}, 0)^2/t_s^2 +
# \sum_i \max(|A_i| - a_{max}, 0)^2$ (norms, not EGO's per-axis box), and — in the refine
# stage after a time reallocation — **fitness**, which keeps the knot points near the old
# curve: sliding along it is 25 times cheaper than leaving it sideways.

# %%
Qf = result.trajectory.control_points
ts = result.trajectory.ts
jerk0 = np.linalg.norm(np.diff(Q0, n=3, axis=0), axis=1)
jerkf = np.linalg.norm(np.diff(Qf, n=3, axis=0), axis=1)
fig, axes = plt.subplots(1, 3, figsize=(15, 4))
axes[0].bar(np.arange(len(jerk0)) - 0.2, jerk0, 0.4, label=f"initial, J_s={np.sum(jerk0**2):.3f}")
axes[0].bar(np.arange(len(jerkf)) + 0.2, jerkf, 0.4, label=f"final, J_s={np.sum(jerkf**2):.3f}")
axes[0].set(title="|third difference| per segment", xlabel="segment i",
            ylabel="|Q_i+3 - 3Q_i+2 + 3Q_i+1 - Q_i| (m)")
axes[0].legend(fontsize=8)
speed = np.linspace(0, 4, 200)
axes[1].plot(speed, [planner.feasibility_cost(np.array([[0, 0], [s * ts, 0], [2 * s * ts, 0]]),
                                              ts, v_max=2.5, a_max=1e9)[0] for s in speed])
axes[1].axvline(2.5, ls=":", color="k", label="v_max = 2.5 m/s")
axes[1].set(xlabel="|V_i| (m/s)", ylabel="J_d (m²/s⁴)", title="feasibility cost of one velocity")
axes[1].legend(fontsize=8)
R = curve(Qf, len(Qf) - 2)
Xg, Yg = np.meshgrid(np.linspace(-1, 1, 101), np.linspace(-1, 1, 101))
k = len(R) // 2
u = planner_geometry.reference_tangents(R)[k]
along, across = Xg * u[0] + Yg * u[1], Xg * u[1] - Yg * u[0]
contours = axes[2].contour(Xg, Yg, along ** 2 / 25 + across ** 2,
                           levels=[0.01, 0.04, 0.09, 0.16])
axes[2].clabel(contours, fontsize=7)                     # J_f of one knot (m²)
axes[2].quiver(0, 0, *u, color="r", scale=4), axes[2].set_aspect("equal")
axes[2].set(title="fitness per knot: ellipses, 5x longer along the path",
            xlabel="knot's offset east (m)", ylabel="knot's offset north (m)")
plt.tight_layout()
plt.show()

# %% [markdown]
# Every term has an analytic gradient; here is the finite-difference check of each (float64).

# %%
ref_pts = UniformBSpline(Qf, ts).knot_positions() + 0.05
terms = {
    "smoothness": lambda Q: planner.smoothness_cost(Q),
    "collision": lambda Q: planner.collision_cost(Q, pairs, config.dist0),
    "feasibility": lambda Q: planner.feasibility_cost(Q, ts, 1.7, 4.0),   # low limits: active
    "fitness": lambda Q: planner.fitness_cost(Q, ref_pts),
}
Qc = Q0.copy()
for name, term in terms.items():
    analytic = term(Qc)[1]
    numeric = numeric_gradient(lambda term=term: term(Qc)[0], Qc)   # five-point, eps 1e-4
    err = relative_error(analytic, numeric)
    print(f"{name:12s} cost {term(Qc)[0]:9.4f}  max rel. error {err:.1e}")
    assert err < 1e-6

# %% [markdown]
# ## 5. L-BFGS: the two-loop recursion
#
# The optimiser's variables are the free control points, flattened: $x \in \mathbb{R}^n$
# ($n = 2 \times$ the number of free points). A quasi-Newton method steps along
# $d_k = -H_k g_k$ with $g_k = \nabla f(x_k)$ and $H_k$ an estimate of the inverse Hessian,
# which it corrects after every step from $s_k = x_{k+1} - x_k$ and $y_k = g_{k+1} - g_k$
# (BFGS; Nocedal & Wright, *Numerical Optimization*, Eq. 6.17):
#
# $$H_{k+1} = (I - \rho_k s_k y_k^T)\, H_k\, (I - \rho_k y_k s_k^T) + \rho_k s_k s_k^T,
# \qquad \rho_k = \frac{1}{y_k^T s_k},$$
#
# so that $H_{k+1} y_k = s_k$ (the secant condition). **L-BFGS** keeps only the last $m$
# pairs (EGO: $m = 16$) and rebuilds $H_k g_k$ from $H^0 = \gamma I$,
# $\gamma = s^T y / y^T y$ of the newest pair, by the **two-loop recursion**
# (`lbfgs.two_loop_direction`, N&W Algorithm 7.4), $O(mn)$ work and no $n \times n$ matrix:
#
# $$q \leftarrow g;\quad \text{for } i = k-1, \dots, k-m:\ \alpha_i = \rho_i s_i^T q,\
# q \leftarrow q - \alpha_i y_i;$$
# $$r \leftarrow H^0 q;\quad \text{for } i = k-m, \dots, k-1:\ \beta = \rho_i y_i^T r,\
# r \leftarrow r + (\alpha_i - \beta)\, s_i;\qquad r = H_k g.$$
#
# `lbfgs.lbfgs` then tries the step $x + a d$ from $a = 1$, shrinking $a$ until the Armijo
# condition $f(x + a d) \le f(x) + c_1 a\, g^T d$ holds, and stops when
# $\|g\| \le \epsilon \max(1, \|x\|)$. First a check that the recursion is the BFGS matrix:

# %%
rng = np.random.default_rng(0)
n, m = 10, 5
A = rng.normal(size=(n, n))
hess = A @ A.T + n * np.eye(n)                     # a convex quadratic's Hessian
S = [rng.normal(size=n) for _ in range(m)]
Y = [hess @ s for s in S]                          # its exact gradient differences
gamma = (S[-1] @ Y[-1]) / (Y[-1] @ Y[-1])
H = gamma * np.eye(n)
for s, y in zip(S, Y):                             # the BFGS updates, oldest first
    rho = 1.0 / (y @ s)
    V = np.eye(n) - rho * np.outer(y, s)
    H = V.T @ H @ V + rho * np.outer(s, s)
g = rng.normal(size=n)
r = lbfgs.two_loop_direction(g, S, Y, gamma * np.eye(n))
print("max |two-loop - H g| =", np.abs(r - H @ g).max())
assert np.allclose(r, H @ g, rtol=1e-10, atol=1e-12)
assert np.allclose(lbfgs.two_loop_direction(Y[-1], S, Y, gamma * np.eye(n)), S[-1])   # secant

# %% [markdown]
# Now the planner's own problem: the initial path of section 2 with its pairs, minimised over
# the free control points by the plain `lbfgs` (what `planner.optimise` does with
# `extras=False`; it also shifts x to the start, which does not change the minimiser).
#
# What one optimisation reads is a `planner.CostWeights`: the knot span `ts`, the limits
# `v_max`, `a_max`, the clearance `dist0`, the weights $\lambda_s, \lambda_c, \lambda_d$
# (and $\lambda_f$ with a `reference` for the refine) and the {p, v} `pairs`;
# `planner.total_cost(Q, weights)` returns $f$ and $\partial f/\partial Q$ `(N, 2)`. The first
# and last three control points are pinned by the boundary states (the target here is the
# goal), so the free ones are `Q[3:N-3]`.

# %%
ts0 = config.ctrl_pt_spacing / 2.5 * config.ts_factor          # the knot span at v_max 2.5
w0 = planner.CostWeights(ts=ts0, v_max=2.5, a_max=6.0, dist0=config.dist0,
                         lambda_smooth=config.lambda_smooth,
                         lambda_collision=config.lambda_collision,
                         lambda_feasibility=config.lambda_feasibility, pairs=pairs)
lo, hi = 3, len(Q0) - 3
trace = []


def f_free(x):
    Q = Q0.copy()
    Q[lo:hi] = x.reshape(-1, 2)
    f, g = planner.total_cost(Q, w0)
    trace.append(f)
    return f, g[lo:hi].ravel()


res = lbfgs.lbfgs(f_free, Q0[lo:hi].ravel(), memory=16, g_eps=1e-4)
Q_opt = Q0.copy()
Q_opt[lo:hi] = res.x.reshape(-1, 2)
print(f"{res.iterations} iterations, {res.evaluations} evaluations: "
      f"f {trace[0]:.3f} -> {res.f:.4f}; J_c {planner.collision_cost(Q0, pairs, 0.5)[0]:.3f} -> "
      f"{planner.collision_cost(Q_opt, pairs, 0.5)[0]:.4f}")
fig, axes = plt.subplots(1, 2, figsize=(12, 4))
axes[0].semilogy(trace)
axes[0].set(xlabel="cost evaluation", ylabel="f = l_s J_s + l_c J_c + l_d J_d (log scale)",
            title="L-BFGS on the planner's cost")
show_map(axes[1], grid, start, goal)
axes[1].plot(*curve(Q0).T, "--", color="grey", label="initial")
axes[1].plot(*curve(Q_opt).T, "b-", label="after one L-BFGS run")
axes[1].legend(fontsize=8)
plt.show()
assert res.converged and res.f < 0.5 * trace[0]
# planner_extras' preconditioner and compact direction reach the same minimum, faster
tight = dict(lbfgs_delta=0.0, max_iterations=5000)          # stop on the gradient test only
Qx, rx = planner.optimise(Q0, (lo, hi), w0, g_eps=1e-6, config=planner.PlannerConfig(**tight))
Qp, rp = planner.optimise(Q0, (lo, hi), w0, g_eps=1e-6,
                          config=planner.PlannerConfig(extras=False, **tight))
print(f"to ||g|| <= 1e-6: {rx.iterations} iterations with the extras, {rp.iterations} without")
assert abs(rx.f - rp.f) <= 1e-6 * abs(rp.f) and rx.iterations < rp.iterations

# %% [markdown]
# ## 6. Rebound, frame by frame
#
# Round 0 optimises from the initial path with the pairs of its collisions. After each round
# the curve is checked again; newly colliding runs get pairs (only for control points not
# already held by a pair of the same obstacle, EGO's rule) and L-BFGS restarts warm. The
# check cuts the curve into pieces of at most 4 cm and tests every grid cell each piece
# passes through (`OccupancyGrid.segments_hit`), so a curve cannot slip past a cell corner.

# %%
frames = [h for h in result.history if h[0].startswith(("initial", "rebound"))]
fig, axes = plt.subplots(1, len(frames), figsize=(4 * len(frames), 4))
for ax, (label, Q) in zip(np.atleast_1d(axes), frames):
    show_map(ax, grid, start, goal, pad=0.8)
    ax.plot(*Q.T, "o--", color="grey", ms=2)
    pts = curve_points(Q, config.collision_step)
    hit = grid.segments_hit(pts)                                  # the planner's own test
    ax.plot(*pts.T, "b-")
    ax.plot(*(0.5 * (pts[1:] + pts[:-1]))[hit].T, "r.", ms=3)
    n_runs = len(planner_geometry.colliding_runs(Q, grid, config.collision_step))
    ax.set_title(f"{label}: {n_runs} colliding runs", fontsize=9)
plt.tight_layout()
plt.show()
assert not planner_geometry.trajectory_collides(result.trajectory, grid, 0.02)

# %% [markdown]
# ## 7. Time reallocation and refine
#
# The rebound only keeps the curve out of the obstacles; the feasibility term $J_d$ is a soft
# penalty, so the result can still be too fast. With $v_{peak} = \max_i |V_i|$ and
# $a_{peak} = \max_i |A_i|$ over the free part, the same control points with knot span
# $r\,t_s$ have $V/r$ and $A/r^2$ (notebook 03), so
#
# $$r = \max\big(v_{peak}/v_{max},\ \sqrt{a_{peak}/a_{max}}\big)$$
#
# is the smallest stretch that fits. The start state is physical, though (the first three
# control points depend on $t_s$), so EGO *refits*: the old knot points $P_k$ become the
# targets at times $k\,r\,t_s$, `fit_bspline` keeps the start (and end) state, and a **refine**
# minimises $\lambda_s J_s + \lambda_d J_d + \lambda_f J_f$ (+ $\lambda_c J_c$, ours) with the
# fitness $J_f$ of section 4 pulling the knots back to the old path. `reallocation_stage`
# repeats this (doubling $\lambda_d$) up to three times.
#
# We run the plain stages by hand on problems at $v_{max} = 4.5$, $a_{max} = 3$, until one
# whose rebound curve is too fast. These are the steps `replan` takes for a goal within the
# horizon, each one a function you can call:
#
# * `planner_geometry.local_target(start, goal, grid, horizon)` → `(target, is_goal)`: the
#   goal itself when it is within `horizon` (7.5 m), else a point on the way;
# * `planner_geometry.reference_path(p, target, previous, max_offset)` → `(L, 2)`: a straight
#   line to the target (with no `previous` plan to continue);
# * `planner_geometry.initial_spline(state, target, v_end, path, ts, v_ref, a_ref)`: the path
#   timed to cruise at `v_ref` $= 0.4 / t_s = v_{max}/1.2$ and to speed up and brake at
#   `a_ref` $= a_{max}/1.2$ (the same margin), fitted (notebook 03) and pinned to the start
#   state and to the target at the end velocity `v_end` (zero at the goal);
# * a `CostWeights` (section 5) without pairs, and `planner.rebound_stage(Q, free, weights,
#   grid, config, g_eps, label)`: section 6's rounds, returning a `Stage` (`Q`, `clear`: no
#   collision left, the `weights` it ended with, `counts`, `history`);
# * `bspline.free_peaks(Q, ts, free)` → $(v_{peak}, a_{peak})$ over the free part, and
#   `bspline.within_limits(Q, ts, v_max, a_max, tol, free)`: both within $(1 + tol)$ of the
#   limits (tol 5 %);
# * `planner.reallocation_stage(Q, free, weights, grid, state, target, v_end, config)`: the
#   stretch, refit and refine rounds above, another `Stage` (its `weights.ts`: the new knot
#   span; its history: "reallocation k: refine j", round k's j-th rebound round).

# %%
plain = planner.PlannerConfig(extras=False)
v_hi, a_lo = 4.5, 3.0
at_rest = np.zeros(2)                                        # v_end: stop at the goal
ts_r = plain.ctrl_pt_spacing / v_hi * plain.ts_factor
weights = planner.CostWeights(ts=ts_r, v_max=v_hi, a_max=a_lo, dist0=plain.dist0,
                              lambda_smooth=plain.lambda_smooth,
                              lambda_collision=plain.lambda_collision,
                              lambda_feasibility=plain.lambda_feasibility,
                              lambda_fitness=plain.lambda_fitness)
for seed in range(200):
    g_r, s_r, goal_r = problem(seed)
    state_r = planner.PlanState(s_r)
    target, is_goal = planner_geometry.local_target(s_r, goal_r, g_r, horizon=plain.horizon)
    path = planner_geometry.reference_path(s_r, target, previous=None,
                                           max_offset=plain.previous_max_offset)
    Q_i = planner_geometry.initial_spline(state_r, target, v_end=at_rest, path=path, ts=ts_r,
                                          v_ref=plain.ctrl_pt_spacing / ts_r,
                                          a_ref=a_lo / plain.ts_factor).control_points
    free_r = (3, len(Q_i) - 3)                               # first and last three: pinned
    reb = planner.rebound_stage(Q_i, free_r, weights, g_r, config=plain, g_eps=plain.g_eps,
                                label="rebound")
    too_fast = not bspline.within_limits(reb.Q, ts_r, v_hi, a_lo, tol=plain.feasibility_tol,
                                         free=free_r)
    if not (is_goal and reb.clear and too_fast):
        continue
    real = planner.reallocation_stage(reb.Q, free_r, reb.weights, g_r, state=state_r,
                                      target=target, v_end=at_rest, config=plain)
    if bspline.within_limits(real.Q, real.weights.ts, v_hi, a_lo, tol=plain.feasibility_tol,
                             free=free_r):
        break
v_pk, a_pk = bspline.free_peaks(reb.Q, ts_r, free=free_r)
ratio = max(v_pk / v_hi, np.sqrt(a_pk / a_lo))
labels = [label for label, _ in real.history]
print(f"seed {seed}: after the rebound v_peak {v_pk:.2f} m/s (limit {v_hi}), a_peak "
      f"{a_pk:.2f} m/s² (limit {a_lo}): ratio {ratio:.3f}")
print(f"{real.counts.reallocations} reallocation(s): ts {ts_r:.4f} -> {real.weights.ts:.4f} s; "
      f"rounds {labels}")
before, after = UniformBSpline(reb.Q, ts_r), UniformBSpline(real.Q, real.weights.ts)
fig, axes = plt.subplots(1, 3, figsize=(15, 4))
for sp, name in [(before, "after the rebound"), (after, "after reallocation + refine")]:
    tt = np.linspace(0, sp.duration, 400)
    axes[0].plot(tt, np.linalg.norm(sp.velocity(tt), axis=1), label=name)
    axes[1].plot(tt, np.linalg.norm(sp.acceleration(tt), axis=1), label=name)
    axes[2].plot(*sp.position(tt).T, label=name)
axes[0].axhline(v_hi, ls=":", color="r", label="v_max")
axes[1].axhline(a_lo, ls=":", color="r", label="a_max")
axes[0].set(xlabel="t (s)", ylabel="speed (m/s)", title="speed")
axes[1].set(xlabel="t (s)", ylabel="acceleration (m/s²)", title="acceleration")
axes[0].legend(fontsize=8), axes[1].legend(fontsize=8)
show_map(axes[2], g_r, s_r, goal_r)
axes[2].legend(fontsize=8)
plt.tight_layout()
plt.show()
assert ratio > 1 and real.weights.ts >= ratio * ts_r * (1 - 1e-12)   # the first refine kept
assert not planner_geometry.colliding_runs(real.Q, g_r, plain.collision_step)
v_s, a_s = sampled_peak_speed_acceleration(after, 2000)
assert v_s <= 1.05 * v_hi and a_s <= 1.05 * a_lo
first_rounds = [label for label in labels if label.endswith("refine 0")]
assert first_rounds == [f"reallocation {k + 1}: refine 0"
                        for k in range(real.counts.reallocations)]   # one per round, numbered

# %% [markdown]
# ## 8. The agent's two knobs: $v_{max}$ and $a_{max}$
#
# $t_s = 0.4 \cdot 1.2 / v_{max}$ is proportional to $1/v_{max}$, so a higher $v_{max}$ gives a
# shorter trajectory over the same control points; $a_{max}$ limits how fast it may speed up
# and brake. The plans cruise between $v_{max}/1.2$ (the initial path's speed, dashed) and
# $v_{max}$ (dotted): above $v_{max}/1.2$ where the rebound lengthened the path around the
# obstacles of section 1.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 3.5))
durations, cruise = {}, {}
for v_max, colour in ((1.0, "C0"), (2.5, "C1"), (4.5, "C2")):
    r = planner.replan(planner.PlanState(start), goal, grid, v_max, 6.0)
    tt = np.linspace(0, r.trajectory.duration, 300)
    speed = np.linalg.norm(r.trajectory.velocity(tt), axis=1)
    axes[0].plot(tt, speed, color=colour, label=f"v_max {v_max} m/s")
    axes[0].axhline(v_max / config.ts_factor, color=colour, ls="--", lw=0.8)
    axes[0].axhline(v_max, color=colour, ls=":", lw=0.8)
    durations[v_max] = r.trajectory.duration
    cruise[v_max] = float(np.median(speed[(tt > 0.25 * tt[-1]) & (tt < 0.75 * tt[-1])]))
for a_max in (6.0, 10.0):
    r = planner.replan(planner.PlanState(start), goal, grid, 4.5, a_max)
    tt = np.linspace(0, r.trajectory.duration, 300)
    axes[1].plot(tt, np.linalg.norm(r.trajectory.velocity(tt), axis=1),
                 label=f"a_max {a_max} m/s²")
    durations[("a", a_max)] = r.trajectory.duration
axes[0].set(title="speed, a_max = 6 m/s² (dashed v_max/1.2, dotted v_max)", xlabel="t (s)",
            ylabel="speed (m/s)")
axes[1].set(title="speed, v_max = 4.5 m/s", xlabel="t (s)", ylabel="speed (m/s)")
axes[0].legend(fontsize=8), axes[1].legend(fontsize=8)
plt.show()
print("durations (s):", {k: round(v, 2) for k, v in durations.items()})
print("cruise (median speed over the middle half), m/s:", {k: round(v, 2) for k, v in
                                                             cruise.items()})
assert durations[1.0] > durations[2.5] > durations[4.5]
assert durations[("a", 10.0)] <= durations[("a", 6.0)]
for v_max, v in cruise.items():
    assert 0.95 * v_max / config.ts_factor <= v <= 1.05 * v_max

# %% [markdown]
# ## 9. Success and time over many maps
#
# On random 250-obstacle maps with start and goal 5–7 m apart, every "ok" plan must be
# collision-free and within 5 % of both limits. With the default config (extras on) we
# measured 98–99 % "ok" on the 100 maps (`benchmarks/bench_planner.py`, the same seeds) and
# 12 of 12 on the small set; the check below asks for at least 90 % of `N_MAPS`.

# %%
for v_max in (1.0, 2.5, 4.5):
    times, ok, over = [], 0, 0
    for i in range(N_MAPS):
        g, s, gl = problem(1000 + i, (5.0, 7.0))
        r = planner.replan(planner.PlanState(s), gl, g, v_max, 6.0)
        times.append(r.time_s * 1e3)
        if r.status == "ok":
            ok += 1
            assert not planner_geometry.trajectory_collides(r.trajectory, g, 0.01)
            vp, ap = sampled_peak_speed_acceleration(r.trajectory)
            over += vp > 1.05 * v_max or ap > 1.05 * 6.0
    print(f"v_max {v_max}: ok {ok}/{N_MAPS}, over the limits {over}, "
          f"median {np.median(times):.1f} ms, max {np.max(times):.1f} ms")
    assert over == 0 and ok >= 0.9 * N_MAPS

# %% [markdown]
# ## 10. Receding horizon
#
# The environment calls `replan` at every step with the previous `PlanResult`; the planner
# continues the previous trajectory from the point closest to the rover (or from
# `t_previous`) and extends it to the new local target. Here the "rover" follows each plan
# perfectly for 0.5 s toward a goal 15 m away, twice the planning horizon.

# %%
grid, start, goal = problem(example_seed, (14.0, 16.0))
state, previous, driven, plans = planner.PlanState(start), None, [start], []
t0 = time.perf_counter()
n_replans = 0
while n_replans < 60 and np.linalg.norm(state.p - goal) >= 0.05:
    n_replans += 1
    res = planner.replan(state, goal, grid, 2.5, 6.0, previous=previous)
    tr = res.trajectory
    plans.append(curve(tr.control_points))
    t = min(0.5, tr.duration)
    driven.extend(tr.position(np.linspace(0, t, 10)[1:]))
    state, previous = planner.PlanState(tr.position(t), tr.velocity(t), tr.acceleration(t)), res
driven = np.array(driven)
print(f"{n_replans} replans in {time.perf_counter() - t0:.2f} s; "
      f"final distance {np.linalg.norm(state.p - goal):.3f} m")
fig, ax = plt.subplots(figsize=(7, 7))
show_map(ax, grid, start, goal)
for i, pl in enumerate(plans[::3]):
    ax.plot(*pl.T, color="orange", lw=0.8, label="every third plan" if i == 0 else None)
ax.plot(*driven.T, "b-", lw=2, label="driven")
ax.legend(fontsize=8)
plt.show()
assert np.linalg.norm(state.p - goal) < 0.05 and not grid.is_occupied(driven).any()

# %% [markdown]
# ## 11. When everything fails
#
# A start or goal inside an obstacle (or off the map) gets status `"infeasible"` with a reason;
# a problem with no collision-free solution (here: a rover inside a closed ring) gets
# `"failed"`. Both return an emergency stop — braking at $a_{max}$ along the heading.

# %%
cc = (np.arange(200) + 0.5) * 0.1
XX, YY = np.meshgrid(cc, cc)
r2 = (XX - 10) ** 2 + (YY - 10) ** 2
ring = OccupancyGrid((r2 <= 4.0) & (r2 >= 2.5), 0.1)
stuck = planner.replan(planner.PlanState([10.0, 10.0], [2.0, 0.0]), [18.0, 10.0], ring, 2.5, 4.0)
inside = planner.replan(planner.PlanState([10.0, 11.8]), [18.0, 10.0], ring, 2.5, 4.0)
print(stuck.status, stuck.reason, "|", inside.status, inside.reason)
stop = stuck.trajectory
print("stops after", stop.position(stop.duration) - [10, 10], "m")
assert stuck.status == "failed" and inside.reason == "start_in_obstacle"

# %% [markdown]
# ## Summary
#
# * EGO's idea: no distance field — collisions enter the cost through {p, v} pairs built from
#   an A* path around each colliding run, and the *rebound* adds pairs as new collisions show.
# * $f = \lambda_s J_s + \lambda_c J_c + \lambda_d J_d$ (+ $\lambda_f J_f$ when refining),
#   EGO's weights 1.0 / 0.5 / 0.1 / 1.0 and clearance 0.5 m; all gradients are analytic.
# * L-BFGS steps along $-H g$, $H$ the BFGS inverse-Hessian estimate of the last $m$ steps,
#   computed by the two-loop recursion in $O(mn)$; a backtracking search picks the step.
# * Time reallocation stretches time by $r = \max(v_{peak}/v_{max}, \sqrt{a_{peak}/a_{max}})$,
#   refits the old knots and refines with the fitness term; $v_{max}$ sets the knot span
#   ($t_s = 0.4 \cdot 1.2/v_{max}$, `ts_factor` 1.2): plans cruise between $v_{max}/1.2$ and
#   $v_{max}$, and the learned agent's two knobs change the trajectory.
# * Ours, not EGO's: Euclidean limits, J_c kept in the refine; and, in `planner_extras`
#   (`extras=True`, the default), a preconditioned L-BFGS, clip pairs, a clear local target,
#   one retry from the A* path and the cheap lengthen.
#
# ## What you should now be able to do
#
# * say what each cost term does and what happens without one (exercise 1);
# * predict a plan's timing from $v_{max}$, $a_{max}$ and the knot span: stopping distance,
#   peak speed and acceleration under a time stretch (exercises 2 and 6);
# * find the local target and say where a plan toward it ends (exercise 3);
# * tell from the numbers which speed limit the planner enforces (exercise 4);
# * run L-BFGS on the planner's cost and compare settings by their evaluations (exercise 5).
#
# ## Exercises
#
# Answers: `tutorials/solutions/04_planner.py`.
#
# 1. Set `lambda_collision=0` (and `extras=False`) on the problem of section 1: what happens,
#    and why?
# 2. The emergency stop of section 11 brakes at $a_{max}$: check its stopping distance
#    $v^2 / (2a_{max})$.
# 3. Shorten the planning horizon to 3 m for a goal 6 m away on an empty map: where is the
#    local target, and where does the plan end?
# 4. Plan diagonally on an empty map: is the speed limit $v_{max}$ or $\sqrt2\,v_{max}$ (what a
#    per-axis limit, EGO's, allows)? A default plan cruises at $v_{max}/1.2$, below both, so it
#    cannot tell: plan with `PlannerConfig(ts_factor=0.6)`, whose initial path cruises at
#    $v_{max}/0.6$, above both. Where does the plan's peak speed end, and its per-axis peak?
# 5. Run section 5's `lbfgs` with `memory=1` instead of 16: does it reach the same cost, and
#    in how many evaluations?
# 6. Take a plan from section 8 and multiply its knot span by 1.5 without changing the
#    control points: by what factors do its peak speed, peak acceleration and duration change?
