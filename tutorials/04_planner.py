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
# The paper drives its rover with **EGO-Planner** and lets the learned agent choose the
# planner's $v_{max}$ and $a_{max}$ at every step. `ugvlearn.planner` is a small planar
# version of it. One call of `replan(state, goal, grid, v_max, a_max)`:
#
# 1. **initial path** — a straight line (or the rest of the previous plan) to a local target at
#    most 7.5 m away, timed with $t_s = 0.4\,\text{m} / v_{max} \cdot 1.2$ and fitted as a
#    B-spline (notebook 03); the first three control points are fixed by the rover's state;
# 2. **{p, v} pairs** — for every run of the control polygon through an obstacle, an A* path
#    around it gives each control point an obstacle-surface point p and a push direction v;
# 3. **optimisation** of $f = \lambda_s J_s + \lambda_c J_c + \lambda_d J_d$ with L-BFGS;
# 4. **rebound** — re-check the curve, add pairs for new collisions, optimise again;
# 5. **time reallocation and refine** if $v_{max}$ or $a_{max}$ is exceeded;
# 6. an **emergency stop** when all of that fails.
#
# We draw every cost term on a map, the pairs as arrows, the rebound rounds frame by frame,
# and how $v_{max}$ and $a_{max}$ change the result. Set `UGVLEARN_SMALL=1` for small sizes.

# %%
import os
import time

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import planner as P
from ugvlearn.bspline import UniformBSpline, sampled_peak_speed_acceleration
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
    start, goal = P.sample_start_goal(rng, grid, distance)
    return grid, start, goal


def show_map(ax, grid, start, goal, pad=1.5):
    ax.imshow(grid.occupied, origin="lower", extent=grid.extent, cmap="Greys", alpha=0.8)
    ax.plot(*start, "go", label="start")
    ax.plot(*goal, "r*", ms=10, label="goal")
    lo, hi = np.minimum(start, goal) - pad, np.maximum(start, goal) + pad
    ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_aspect("equal")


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
config = P.PlannerConfig(record_history=True)
for seed in range(100):
    grid, start, goal = problem(seed)
    result = P.replan(P.PlanState(start), goal, grid, 2.5, 6.0, config=config)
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
# `colliding_runs` samples the control polygon (and the curve) and returns runs
# `(in_id, out_id)`: the last free control point before an obstacle and the first one after.
# A* (8-connected, on the grid, inside a window around the two points) finds a way around.

# %%
Q0 = result.history[0][1]
runs = P.colliding_runs(Q0, grid, config.collision_step)
print("colliding runs (in_id, out_id):", runs)
fig, ax = plt.subplots(figsize=(7, 7))
show_map(ax, grid, start, goal)
ax.plot(*Q0.T, "o--", color="grey", ms=3, label="initial control polygon")
for a, b in runs:
    path = P.astar(grid, Q0[a], Q0[b], config.astar_margin)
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
pairs, _ = P.make_pairs(Q0, grid, runs, (3, len(Q0) - 3), P.CollisionPairs.empty(), config)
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
one = P.CollisionPairs(np.zeros(len(c), dtype=int), np.zeros((len(c), 2)),
                       np.tile([1.0, 0.0], (len(c), 1)))
costs = [P.collision_cost(np.array([[config.dist0 - ci, 0.0]]),
                          P.CollisionPairs(np.array([0]), np.zeros((1, 2)),
                                           np.array([[1.0, 0.0]])), config.dist0)[0]
         for ci in c]
axes[0].plot(c, costs), axes[0].axvline(config.dist0, ls=":", color="k")
axes[0].set_xlabel("c = dist0 - d"), axes[0].set_title("collision cost of one pair")
m = 0
X, Y = np.meshgrid(np.linspace(-1.5, 1.5, 120) + pairs.p[m, 0],
                   np.linspace(-1.5, 1.5, 120) + pairs.p[m, 1])
pair_m = P.CollisionPairs(np.array([0]), pairs.p[m:m + 1], pairs.v[m:m + 1])
field = np.array([[P.collision_cost(np.array([[x, y]]), pair_m, config.dist0)[0]
                   for x, y in zip(xr, yr)] for xr, yr in zip(X, Y)])
show_map(axes[1], grid, start, goal)
im = axes[1].contourf(X, Y, field, levels=20, alpha=0.6, cmap="Reds")
axes[1].quiver(*pairs.p[m], *pairs.v[m], color="b", scale=8)
axes[1].set_xlim(X.min(), X.max()), axes[1].set_ylim(Y.min(), Y.max())
axes[1].set_title(f"cost of moving Q_{pairs.index[m]} (pair {m})")
plt.colorbar(im, ax=axes[1])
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
axes[0].set_title("|third difference| per segment"), axes[0].legend(fontsize=8)
speed = np.linspace(0, 4, 200)
axes[1].plot(speed, [P.feasibility_cost(np.array([[0, 0], [s * ts, 0], [2 * s * ts, 0]]), ts,
                                        2.5, 1e9)[0] for s in speed])
axes[1].axvline(2.5, ls=":", color="k"), axes[1].set_xlabel("|V_i| (v_max = 2.5)")
axes[1].set_title("feasibility cost of one velocity")
R = curve(Qf, len(Qf) - 2)
Xg, Yg = np.meshgrid(np.linspace(-1, 1, 101), np.linspace(-1, 1, 101))
k = len(R) // 2
u = P.reference_tangents(R)[k]
along, across = Xg * u[0] + Yg * u[1], Xg * u[1] - Yg * u[0]
axes[2].contour(Xg, Yg, along ** 2 / 25 + across ** 2, levels=[0.01, 0.04, 0.09, 0.16])
axes[2].quiver(0, 0, *u, color="r", scale=4), axes[2].set_aspect("equal")
axes[2].set_title("fitness per knot: ellipses, 5x longer along the path")
plt.show()

# %% [markdown]
# Every term has an analytic gradient; here is the finite-difference check of each (float64).

# %%
ref_pts = UniformBSpline(Qf, ts).knot_positions() + 0.05
terms = {
    "smoothness": lambda Q: P.smoothness_cost(Q),
    "collision": lambda Q: P.collision_cost(Q, pairs, config.dist0),
    "feasibility": lambda Q: P.feasibility_cost(Q, ts, 1.7, 4.0),   # low limits: active
    "fitness": lambda Q: P.fitness_cost(Q, ref_pts),
}
Qc = Q0.copy()
for name, term in terms.items():
    analytic = term(Qc)[1]
    numeric = numeric_gradient(lambda term=term: term(Qc)[0], Qc)   # five-point, eps 1e-4
    err = relative_error(analytic, numeric)
    print(f"{name:12s} cost {term(Qc)[0]:9.4f}  max rel. error {err:.1e}")
    assert err < 1e-6

# %% [markdown]
# ## 5. Rebound, frame by frame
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
    pts = P.curve_points(Q, config.collision_step)
    hit = grid.segments_hit(pts)                                  # the planner's own test
    ax.plot(*pts.T, "b-")
    ax.plot(*(0.5 * (pts[1:] + pts[:-1]))[hit].T, "r.", ms=3)
    n_runs = len(P.colliding_runs(Q, grid, config.collision_step))
    ax.set_title(f"{label}: {n_runs} colliding runs", fontsize=9)
plt.show()
assert not P.trajectory_collides(result.trajectory, grid, 0.02)

# %% [markdown]
# ## 6. The agent's two knobs: $v_{max}$ and $a_{max}$
#
# $t_s$ is proportional to $1/v_{max}$, so a higher $v_{max}$ gives a shorter trajectory over
# the same control points; $a_{max}$ limits how fast it may speed up and brake.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 3.5))
durations = {}
for v_max in (1.0, 2.5, 4.5):
    r = P.replan(P.PlanState(start), goal, grid, v_max, 6.0)
    tt = np.linspace(0, r.trajectory.duration, 300)
    axes[0].plot(tt, np.linalg.norm(r.trajectory.velocity(tt), axis=1), label=f"v_max {v_max}")
    durations[v_max] = r.trajectory.duration
for a_max in (6.0, 10.0):
    r = P.replan(P.PlanState(start), goal, grid, 4.5, a_max)
    tt = np.linspace(0, r.trajectory.duration, 300)
    axes[1].plot(tt, np.linalg.norm(r.trajectory.velocity(tt), axis=1), label=f"a_max {a_max}")
    durations[("a", a_max)] = r.trajectory.duration
axes[0].set_title("speed, a_max = 6"), axes[1].set_title("speed, v_max = 4.5")
axes[0].legend(), axes[1].legend(), axes[0].set_xlabel("t [s]"), axes[1].set_xlabel("t [s]")
plt.show()
print({k: round(v, 2) for k, v in durations.items()})
assert durations[1.0] > durations[2.5] > durations[4.5]
assert durations[("a", 10.0)] <= durations[("a", 6.0)]

# %% [markdown]
# ## 7. Success and time over many maps
#
# The targets: on random 250-obstacle maps with start and goal 5–7 m apart, at least
# 95 % "ok" plans, collision-free and within 5 % of both limits, in a few milliseconds each
# (`benchmarks/bench_planner.py` measures this on 100 maps; here `N_MAPS`).

# %%
for v_max in (1.0, 2.5, 4.5):
    times, ok, over = [], 0, 0
    for i in range(N_MAPS):
        g, s, gl = problem(1000 + i, (5.0, 7.0))
        r = P.replan(P.PlanState(s), gl, g, v_max, 6.0)
        times.append(r.time_s * 1e3)
        if r.status == "ok":
            ok += 1
            assert not P.trajectory_collides(r.trajectory, g, 0.01)
            vp, ap = sampled_peak_speed_acceleration(r.trajectory)
            over += vp > 1.05 * v_max or ap > 1.05 * 6.0
    print(f"v_max {v_max}: ok {ok}/{N_MAPS}, over the limits {over}, "
          f"median {np.median(times):.1f} ms, max {np.max(times):.1f} ms")
    assert over == 0 and ok >= 0.8 * N_MAPS

# %% [markdown]
# ## 8. Receding horizon
#
# The environment calls `replan` at every step with the previous `PlanResult`; the planner
# continues the previous trajectory from the point closest to the rover (or from
# `t_previous`) and extends it to the new local target. Here the "rover" follows each plan
# perfectly for 0.5 s toward a goal 15 m away, twice the planning horizon.

# %%
grid, start, goal = problem(example_seed, (14.0, 16.0))
state, previous, driven, plans = P.PlanState(start), None, [start], []
t0 = time.perf_counter()
n_replans = 0
while n_replans < 60 and np.linalg.norm(state.p - goal) >= 0.05:
    n_replans += 1
    res = P.replan(state, goal, grid, 2.5, 6.0, previous=previous)
    tr = res.trajectory
    plans.append(curve(tr.control_points))
    t = min(0.5, tr.duration)
    driven.extend(tr.position(np.linspace(0, t, 10)[1:]))
    state, previous = P.PlanState(tr.position(t), tr.velocity(t), tr.acceleration(t)), res
driven = np.array(driven)
print(f"{n_replans} replans in {time.perf_counter() - t0:.2f} s; "
      f"final distance {np.linalg.norm(state.p - goal):.3f} m")
fig, ax = plt.subplots(figsize=(7, 7))
show_map(ax, grid, start, goal)
for pl in plans[::3]:
    ax.plot(*pl.T, color="orange", lw=0.8)
ax.plot(*driven.T, "b-", lw=2, label="driven")
ax.legend()
plt.show()
assert np.linalg.norm(state.p - goal) < 0.05 and not grid.is_occupied(driven).any()

# %% [markdown]
# ## 9. When everything fails
#
# A start or goal inside an obstacle (or off the map) gets status `"infeasible"` with a reason;
# a problem with no collision-free solution (here: a rover inside a closed ring) gets
# `"failed"`. Both return an emergency stop — braking at $a_{max}$ along the heading.

# %%
cc = (np.arange(200) + 0.5) * 0.1
XX, YY = np.meshgrid(cc, cc)
r2 = (XX - 10) ** 2 + (YY - 10) ** 2
ring = OccupancyGrid((r2 <= 4.0) & (r2 >= 2.5), 0.1)
stuck = P.replan(P.PlanState([10.0, 10.0], [2.0, 0.0]), [18.0, 10.0], ring, 2.5, 4.0)
inside = P.replan(P.PlanState([10.0, 11.8]), [18.0, 10.0], ring, 2.5, 4.0)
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
# * $v_{max}$ sets the knot span ($t_s = 0.48/v_{max}$) and, with $a_{max}$, the feasibility
#   penalty and the time reallocation — the learned agent's two knobs change the trajectory.
# * Ours, not EGO's: Euclidean speed/acceleration limits, a preconditioned L-BFGS of our own,
#   collision terms kept in the refine stage, and one retry from the A* path when all fails.
#
# ## Exercises
#
# 1. Set `lambda_collision=0` on the problem of section 1: what happens, and why?
# 2. The emergency stop brakes at $a_{max}$: check its stopping distance $v^2 / (2a_{max})$.
# 3. Shorten the planning horizon to 3 m for a goal 6 m away: where is the local target, and
#    where does the plan end? (Toward an intermediate target the end is free, not fixed.)
# 4. Plan diagonally on an empty map: is the speed limit $v_{max}$ or $\sqrt2\,v_{max}$?

# %%
grid, start, goal = problem(example_seed)                                  # exercise 1
blind = P.replan(P.PlanState(start), goal, grid, 2.5, 6.0,
                 config=P.PlannerConfig(lambda_collision=0.0, astar_fallback=False))
print("without the collision term:", blind.status, blind.reason)
assert blind.status == "failed"

travel = np.linalg.norm(stop.position(stop.duration) - [10.0, 10.0])       # exercise 2
assert abs(travel - 2.0 ** 2 / (2 * 4.0)) < 0.05

empty = OccupancyGrid(np.zeros((200, 200), dtype=bool), 0.1)              # exercise 3
short = P.replan(P.PlanState([2.0, 2.0]), [8.0, 2.0], empty, 2.0, 6.0,
                 config=P.PlannerConfig(horizon=3.0))
end = short.trajectory.position(short.trajectory.duration)
print("local target", short.local_target, "plan ends at", end.round(2), "still moving at",
      short.trajectory.velocity(short.trajectory.duration).round(2))
assert np.allclose(short.local_target, [5.0, 2.0])
assert np.linalg.norm(end - short.local_target) < 0.75     # a free end: near, not on it

diag = P.replan(P.PlanState([1.0, 1.0]), [15.0, 15.0], empty, 2.0, 6.0)  # exercise 4
v_peak = sampled_peak_speed_acceleration(diag.trajectory)[0]
print(f"diagonal peak speed {v_peak:.2f} m/s for v_max = 2.0")
assert v_peak <= 2.0 * 1.05
