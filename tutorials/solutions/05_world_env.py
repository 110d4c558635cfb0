# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 05 · The world and the POMDP — solutions to the exercises
#
# Each answer rebuilds what it needs from `ugvlearn` and checks itself with asserts.

# %%
import numpy as np

from ugvlearn import env, episodes, world
from ugvlearn.planner import PlannerConfig

COL = {name: i for i, name in enumerate(world.TRACE_COLUMNS)}   # trace columns by name
XY = [COL["x"], COL["y"]]

leg1 = np.column_stack([np.linspace(5, 20, 151), np.full(151, 5.0)])
leg2 = np.column_stack([np.full(151, 20.0), np.linspace(5, 20, 151)])
corner = np.vstack([leg1, leg2[1:]])                       # the tutorial's right-angle corner
empty = world.WorldMap(world.rasterise(np.zeros((0, 6)), world.MapConfig()), np.array([5.0, 5.0]),
                   np.array([-50.0, -50.0]), 0.0, np.zeros((0, 6)))


def drive_corner(speed, rover=None):
    """The corner driven at a constant speed setpoint: (DriveResult, worst error in m)."""
    w = world.World(empty, rover=rover)
    w.state = world.RoverState(p=np.array([5.0, 5.0]), yaw=0.0, v=speed)
    res = w.drive(world.Path(corner, np.full(len(corner), speed)), 30.0 / speed)
    err = np.linalg.norm(res.trace[:, None, XY] - corner[None], axis=2).min(axis=1)
    return res, err.max()


# %% [markdown]
# ## 1 · A slippery surface
#
# With $\mu = 0.25$ the tyres give $\mu g = 2.45$ m/s² instead of 3.4: the grip-limited
# radius $v^2 / (\mu g)$ at 2.5 m/s grows from 1.8 m to 2.6 m, so the rover runs wider.

# %%
_, slippery = drive_corner(2.5, world.RoverConfig(mu=0.25))
_, normal = drive_corner(2.5)
print(f"max error at 2.5 m/s: mu = 0.35 {normal:.2f} m, mu = 0.25 {slippery:.2f} m")
assert slippery > normal

# %% [markdown]
# ## 2 · The slowest speed that slides at the corner
#
# Sliding is monotone in speed here (the demand $v^2 \kappa$ grows with $v$), so bisection
# on "did any integration step slide?" finds the threshold.

# %%
def slides(speed):
    return drive_corner(speed)[0].slid > 0


lo, hi = 0.5, 4.0
assert not slides(lo) and slides(hi)
for _ in range(12):
    mid = 0.5 * (lo + hi)
    lo, hi = (lo, mid) if slides(mid) else (mid, hi)
print(f"the corner starts to slide at about {hi:.2f} m/s")
assert 0.5 < hi < 4.0 and hi - lo < 1e-3 and slides(hi) and not slides(lo)

# %% [markdown]
# ## 3 · Cells of the heading line
#
# At 2 m/s the point 1 s ahead is 2 m = 20 cells north of the rover's cell centre; the line
# covers the rover's own cell and the 20 above it: 21 cells.

# %%
known = np.zeros((500, 500), dtype=bool)
o = env.render_observation(known, 0.1, np.array([25.05, 25.05]), np.array([0.0, 2.0]),
                         np.array([25.05, 10.05]), env.EnvConfig())
assert (o[1] == -1).sum() == round(2.0 * 1.0 / 0.1) + 1
assert np.argwhere(o[1] == -1)[:, 1].tolist() == [42] * 21          # one column, north

# %% [markdown]
# ## 4 · What changes a fixed setting's drive
#
# The probe does not: it is drawn into the observation, which a fixed setting never reads,
# and the rover follows the plan of the chosen limits either way (section 3 showed the same
# for ten steps; here for a whole episode, trace for trace). The levels do: the env snaps the
# action's $v_{max}$ to the nearest level, so the baseline's 1.5 m/s becomes 2.5 m/s, and the
# rover cruises at about $2.5 / 1.2 = 2.08$ m/s instead of $1.5 / 1.2 = 1.25$ m/s (the
# planner's `ts_factor`). That is why `episodes.fixed_setting_config` resets both (and the
# other fields of `episodes.FIXED_SETTING_IGNORES`) before a fixed setting is scored: the
# probe only costs a planner call per step, the levels would change the result.

# %%
def cruise(result):
    """Median speed (m/s) of a drive, its first and last 3 s (start, stop) left out."""
    t, v = result.trace[:, COL["t"]], result.trace[:, COL["v"]]
    return float(np.median(v[(t > 3.0) & (t < t[-1] - 3.0)]))


n_obstacles = 120
configs = {"default": env.EnvConfig(), "probe": env.EnvConfig(plan_horizon=2.0, plan_grip=3.0),
           "levels": env.EnvConfig(v_max_levels=(2.5, 4.0))}
runs = {name: episodes.rollout(env.ParamControlEnv(cfg), episodes.FixedParamPolicy(1.5, 6.0, cfg),
                               seed=3, options={"n_obstacles": n_obstacles})
        for name, cfg in configs.items()}
for name, r in runs.items():
    print(f"{name:8s}: {r.outcome} in {r.time:.1f} s, v_max applied "
          f"{np.unique(r.actions[:, 0].round(2))} m/s, cruising at {cruise(r):.2f} m/s")
ts_factor = PlannerConfig().ts_factor
assert np.array_equal(runs["probe"].trace, runs["default"].trace)        # the probe: no change
assert np.all(runs["levels"].actions[:, 0] == 2.5)                       # 1.5 snapped to 2.5
assert runs["levels"].time < runs["default"].time
assert abs(cruise(runs["default"]) - 1.5 / ts_factor) < 0.05 * 1.5 / ts_factor
assert abs(cruise(runs["levels"]) - 2.5 / ts_factor) < 0.1 * 2.5 / ts_factor
print("all exercise checks passed")
