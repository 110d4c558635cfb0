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
# # 04 · Solutions to the planner exercises
#
# Each answer rebuilds what it needs from `ugvlearn` and checks itself.

# %%
import numpy as np

from ugvlearn import lbfgs, planner, planner_extras, planner_geometry
from ugvlearn.bspline import UniformBSpline, sampled_peak_speed_acceleration
from ugvlearn.grid import OccupancyGrid
from ugvlearn.world import RoverConfig, generate_map


def problem(seed, distance=(6.0, 7.0)):
    """The tutorial's problems: a 250-obstacle map, inflated, and a free start/goal pair."""
    rng = np.random.default_rng(seed)
    grid = generate_map(rng, 250).grid.inflate(RoverConfig().radius)
    start, goal = planner_extras.sample_start_goal(rng, grid, distance)
    return grid, start, goal


for seed in range(100):                             # section 1's problem
    grid, start, goal = problem(seed)
    result = planner.replan(planner.PlanState(start), goal, grid, 2.5, 6.0,
                      config=planner.PlannerConfig(record_history=True))
    if result.status == "ok" and result.rebounds >= 2:
        break

# %% [markdown]
# ## 1. Without the collision term
#
# Without the collision term nothing pushes the curve out of the obstacles: the
# rebound rounds add pairs, but with $\lambda_c = 0$ they weigh nothing (doubling 0 stays 0),
# so the curve stays where smoothness and feasibility put it, through the obstacle, and the
# planner returns an emergency stop with status "failed" (reason "collision").

# %%
blind = planner.replan(planner.PlanState(start), goal, grid, 2.5, 6.0,
                 config=planner.PlannerConfig(lambda_collision=0.0, extras=False))
print("without the collision term:", blind.status, blind.reason)
assert blind.status == "failed" and blind.reason == "collision"

# %% [markdown]
# ## 2. The emergency stop's distance
#
# From 2 m/s at 4 m/s² the rover stops after $v^2 / (2a) = 0.5$ m.

# %%
cc = (np.arange(200) + 0.5) * 0.1
XX, YY = np.meshgrid(cc, cc)
r2 = (XX - 10) ** 2 + (YY - 10) ** 2
ring = OccupancyGrid((r2 <= 4.0) & (r2 >= 2.5), 0.1)
stop = planner.replan(planner.PlanState([10.0, 10.0], [2.0, 0.0]), [18.0, 10.0], ring, 2.5,
                      4.0).trajectory
travel = np.linalg.norm(stop.position(stop.duration) - [10.0, 10.0])
print(f"stopping distance {travel:.3f} m")
assert abs(travel - 2.0 ** 2 / (2 * 4.0)) < 0.05

# %% [markdown]
# ## 3. A short horizon
#
# The local target is 3 m along the line, (5, 2). Toward an intermediate target only
# the first three control points are fixed, so the plan ends near it, still moving toward
# the goal, not at rest on it.

# %%
empty = OccupancyGrid(np.zeros((200, 200), dtype=bool), 0.1)
short = planner.replan(planner.PlanState([2.0, 2.0]), [8.0, 2.0], empty, 2.0, 6.0,
                 config=planner.PlannerConfig(horizon=3.0))
end = short.trajectory.position(short.trajectory.duration)
v_end = short.trajectory.velocity(short.trajectory.duration)
print("local target", short.local_target, "plan ends at", end.round(2), "moving at",
      v_end.round(2))
assert np.allclose(short.local_target, [5.0, 2.0])
assert np.linalg.norm(end - short.local_target) < 0.75 and v_end[0] > 0.5

# %% [markdown]
# ## 4. Which speed limit: v_max or sqrt(2) v_max?
#
# $v_{max}$. With `ts_factor=0.6` the initial path cruises at $2.0 / 0.6 = 3.33$ m/s, above
# both candidates ($v_{max} = 2$, $\sqrt2\,v_{max} = 2.83$). The feasibility cost then pulls
# the speed down, and it stops where its penalty stops: at $|V_i| = v_{max}$, the Euclidean
# norm. The plan's peak speed ends at $v_{max}$, with $v_{max}/\sqrt2 = 1.41$ m/s per axis;
# under EGO's per-axis box each axis could reach 2 m/s, a speed of 2.83 m/s.

# %%
v_max = 2.0
eager = planner.PlannerConfig(ts_factor=0.6)
diag = planner.replan(planner.PlanState([1.0, 1.0]), [15.0, 15.0], empty, v_max, 6.0,
                      config=eager)
tt = np.linspace(0.0, diag.trajectory.duration, 2001)
vel = diag.trajectory.velocity(tt)
v_peak = np.linalg.norm(vel, axis=1).max()
axis_peak = np.abs(vel).max()
print(f"initial path cruises at {v_max / eager.ts_factor:.2f} m/s; the plan's peak speed "
      f"{v_peak:.3f} m/s, per axis {axis_peak:.3f} m/s (v_max = {v_max}, sqrt(2) v_max = "
      f"{np.sqrt(2) * v_max:.2f})")
assert diag.status == "ok"
assert 0.95 * v_max <= v_peak <= 1.05 * v_max              # the limit is reached: v_max ...
assert v_peak < 0.8 * np.sqrt(2) * v_max                   # ... and not sqrt(2) v_max
assert abs(axis_peak - v_max / np.sqrt(2)) < 0.05 * v_max  # each axis below v_max

# %% [markdown]
# ## 5. L-BFGS with one correction pair
#
# With one pair L-BFGS still converges (the cost is convex, and every step is a
# descent step), to the same cost, but it needs more evaluations than with 16: its H knows
# only the last step's curvature.

# %%
Q0 = result.history[0][1]
cfg = planner.PlannerConfig()
lo, hi = 3, len(Q0) - 3
runs = planner_geometry.colliding_runs(Q0, grid, cfg.collision_step)
pairs, _ = planner_geometry.make_pairs(Q0, grid, runs, free=(lo, hi),
                                       pairs=planner.CollisionPairs.empty(), config=cfg)
ts0 = cfg.ctrl_pt_spacing / 2.5 * cfg.ts_factor
w0 = planner.CostWeights(ts=ts0, v_max=2.5, a_max=6.0, dist0=cfg.dist0,
                         lambda_smooth=cfg.lambda_smooth, lambda_collision=cfg.lambda_collision,
                         lambda_feasibility=cfg.lambda_feasibility, pairs=pairs)


def f_free(x):
    Q = Q0.copy()
    Q[lo:hi] = x.reshape(-1, 2)
    f, g = planner.total_cost(Q, w0)
    return f, g[lo:hi].ravel()


runs_m = {m: lbfgs.lbfgs(f_free, Q0[lo:hi].ravel(), memory=m, g_eps=1e-6, max_iterations=5000)
          for m in (1, 16)}
for m, r in runs_m.items():
    print(f"memory {m:2d}: f {r.f:.6f} after {r.evaluations} evaluations")
assert all(r.converged for r in runs_m.values())
assert abs(runs_m[1].f - runs_m[16].f) <= 1e-5 * runs_m[16].f     # measured: 4e-6
assert runs_m[1].evaluations > runs_m[16].evaluations

# %% [markdown]
# ## 6. Stretching the knot span
#
# The same control points with knot span $1.5\,t_s$ trace the same path 1.5 times more
# slowly: speeds divide by 1.5, accelerations by $1.5^2 = 2.25$, the duration multiplies by
# 1.5 — the reason EGO's ratio has a square root on the acceleration.

# %%
tr = planner.replan(planner.PlanState(start), goal, grid, 4.5, 6.0).trajectory
slow = UniformBSpline(tr.control_points, 1.5 * tr.ts)
(v0, a0), (v1, a1) = (sampled_peak_speed_acceleration(sp, 3001) for sp in (tr, slow))
print(f"speed x{v1 / v0:.4f}, acceleration x{a1 / a0:.4f}, duration x"
      f"{slow.duration / tr.duration:.4f}")
assert np.isclose(v1 / v0, 1 / 1.5) and np.isclose(a1 / a0, 1 / 2.25)
assert np.isclose(slow.duration, 1.5 * tr.duration)
