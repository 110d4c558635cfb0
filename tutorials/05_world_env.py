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
# # 05 · The world and the POMDP: random forests, a PX4-style rover, and why speed is risky
#
# The paper trains its agent in Gazebo + Swarm Playground + PX4 (`paper.txt` IV-A). Here the
# whole simulator is `ugvlearn.world` (maps, rover, sensing) and `ugvlearn.env` (the POMDP that
# joins the world and the planner). This notebook walks through:
#
# 1. a random obstacle map and the curriculum of Eq. 7;
# 2. the rover: a kinematic bicycle with a grip limit, PX4's L1 guidance and a speed PI —
#    and a picture of why going fast cuts (or overshoots) corners;
# 3. the two observation channels `o_map` and `o_path`;
# 4. one baseline episode (v_max = 1.5 m/s, a_max = 6 m/s², the paper's EGO-Planner
#    setting) with its velocity and yaw-rate plots.
#
# Everything is imported from `ugvlearn`; nothing is re-defined here.

# %%
import math
import os

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import env as E
from ugvlearn import world as W

SMALL = os.environ.get("UGVLEARN_SMALL") == "1"
N_OBSTACLES = 120 if SMALL else 250
rng = np.random.default_rng(0)

# %% [markdown]
# ## 1 · A random map and the curriculum
#
# A map is W × H = 50 m × 50 m of 0.1 m cells, i.e. a `(500, 500)` boolean
# `OccupancyGrid` indexed `[iy, ix]`. Obstacle centres are uniform on the map
# (Eq. 7: `obs_j ~ U`); 70 % are cylinders of diameter 0.25–1.05 m, the rest rotated boxes.
# The start and the goal (30–35 m apart) keep 1.5 m of clearance.

# %%
wm = W.generate_map(rng, N_OBSTACLES)
g = wm.grid
print("grid", g.shape, "resolution", g.resolution, "m; obstacles", wm.n_obstacles,
      "; occupied fraction %.3f" % g.occupied.mean())
print("start", wm.start.round(2), "goal", wm.goal.round(2),
      "distance %.1f m" % np.linalg.norm(wm.goal - wm.start))

fig, ax = plt.subplots(1, 2, figsize=(11, 5))
ax[0].imshow(g.occupied, origin="lower", extent=g.extent, cmap="Greys")
ax[0].plot(*wm.start, "go", label="start")
ax[0].plot(*wm.goal, "r*", ms=12, label="goal")
ax[0].legend()
ax[0].set_title(f"random map, {wm.n_obstacles} obstacles")
episodes = np.arange(400)
ax[1].plot(episodes, [W.curriculum_n_obstacles(i) for i in episodes])
ax[1].set_xlabel("training episode i")
ax[1].set_ylabel("n_i")
ax[1].set_title("Eq. 7: n_i = min(ceil(n0 + k i), n_max)")
plt.show()

# %% [markdown]
# Training maps and evaluation maps must never coincide. `world.training_seed(run, episode)`
# hashes into `[0, 2**32)`, every named held-out set (`val`, `test`, `bench`, `final`) lives at
# `>= 2**32`:

# %%
train = [W.training_seed(0, i) for i in range(5)]
held_out = W.evaluation_seeds("test", 5)
print("training seeds:", train)
print("test seeds:    ", held_out.tolist())
assert max(train) < W.EVAL_SEED_BASE <= held_out.min()

# %% [markdown]
# ## 2 · The rover and its controllers
#
# **Bicycle** (state `p, ψ, v, δ`): `ψ' = v tan(δ) / L`, with `L = 0.31 m`, `|δ| ≤ 0.7854 rad`
# and a steering slew-rate limit. **Grip:** the tyres give at most `μ g` in total; if
# `v² κ > μ g` the rover slides wide (the path curvature saturates at `μ g / v²`), and what is
# left for braking is `sqrt((μ g)² − a_lat²)`. Once sliding, the tyres only give the kinetic
# `0.7 μ g` until the demand drops below it — a skid feeds itself. With the default
# `μ = 0.35` (small tyres on grass), `μ g = 3.4 m/s²`: less than any `a_max` the agent may
# give the planner (6–10 m/s²), so at high speed the planner asks for turns the tyres cannot
# make.
#
# **L1 guidance** (PX4, GND_L1_PERIOD T = 1.0, GND_L1_DAMPING ζ = 0.75): aim at the point of the
# path `L1 = ζ T V / π` ahead; `a_lat = 4 ζ² V² sin η / L1`, `δ = atan(L a_lat / V²)`.
# **Speed PI** on the trajectory's speed setpoint.
#
# The L1 distance grows linearly with speed, and the grip radius `v² / (μ g)` quadratically.
# Below: the same right-angle corner driven at three speeds.

# %%
rover = W.RoverConfig()
ctrl = W.ControllerConfig()
for v in (1.0, 2.5, 4.0):
    print(f"v = {v:.1f} m/s: L1 = {W.l1_distance(v, ctrl):.2f} m, "
          f"grip-limited radius = {v * v / (rover.mu * W.GRAVITY):.2f} m, "
          f"steering-limited radius = {rover.wheel_base / math.tan(rover.max_steer):.2f} m")

leg1 = np.column_stack([np.linspace(5, 20, 151), np.full(151, 5.0)])
leg2 = np.column_stack([np.full(151, 20.0), np.linspace(5, 20, 151)])
corner = np.vstack([leg1, leg2[1:]])
empty = W.WorldMap(W.rasterise(np.zeros((0, 6)), W.MapConfig()), np.array([5.0, 5.0]),
                   np.array([-50.0, -50.0]), 0.0, np.zeros((0, 6)))


def drive_corner(speed, mu=rover.mu):
    """Drive the corner at a constant speed setpoint; return the trace and the worst error."""
    w = W.World(empty, rover=W.RoverConfig(mu=mu))
    w.state = W.RoverState(p=np.array([5.0, 5.0]), yaw=0.0, v=speed)
    res = w.drive(W.Path(corner, np.full(len(corner), speed)), 30.0 / speed)
    err = np.linalg.norm(res.trace[:, None, 1:3] - corner[None], axis=2).min(axis=1)
    return res, err.max()


fig, axes = plt.subplots(1, 2, figsize=(12, 6))
errors = {}
for ax, mu, title in ((axes[0], 5.0, "L1 alone (mu = 5: grip never runs out)"),
                      (axes[1], rover.mu, f"L1 + grip limit (mu = {rover.mu})")):
    ax.plot(corner[:, 0], corner[:, 1], "k--", label="path")
    for v in (1.0, 2.5, 4.0):
        res, errors[mu, v] = drive_corner(v, mu)
        ax.plot(res.trace[:, 1], res.trace[:, 2],
                label=f"{v} m/s: max error {errors[mu, v]:.2f} m, sliding {res.slid} steps")
    ax.set_xlim(14, 24)
    ax.set_ylim(2, 12)
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    ax.set_title(title)
plt.show()
assert errors[5.0, 1.0] < errors[5.0, 4.0]                 # L1 cuts more at speed
assert errors[rover.mu, 1.0] < errors[rover.mu, 2.5] < errors[rover.mu, 4.0]

# %% [markdown]
# Left: with unlimited grip the only effect is the L1 look-ahead, which cuts the corner more
# the faster the rover goes. Right: with the real tyres, at 1 m/s the rover turns almost on the
# spot; at 4 m/s the grip runs out and it ends up more than a metre off the path — near an
# obstacle, that is a collision. This, not a penalty term, is what makes large `v_max` risky.
# The planner's trajectories are smooth, so the effect there is milder than at this sharp
# corner, but it grows the same way.
#
# Stopping distance grows with `v²` too:

# %%
for v in (1.5, 3.0, 4.5):
    decel = min(rover.max_brake, rover.mu * W.GRAVITY)
    print(f"v = {v} m/s: braking distance {v * v / (2 * decel):.2f} m "
          f"(sensing range {W.WorldConfig().sensing_range} m)")

# %% [markdown]
# ## 3 · The observation
#
# `o_t` is `(2, 84, 84)` float32: 8.4 m × 8.4 m around the rover, world-aligned (north up,
# row 0 = south, so we draw with `origin="lower"`). Channel 0 is what the rover *knows* of
# the map: like the paper's simulator (Swarm Playground's map server), its sensor reports every
# obstacle within 5 m all around (`WorldConfig(sensing_fov=math.radians(87),
# line_of_sight=True)` would make it a forward depth camera); unknown space is free for the
# planner.
# Channel 1 has +1 on the straight line to the goal and −1 on where its current velocity
# takes it in 1 s.

# %%
env = E.ParamControlEnv()
baseline = E.FixedParamPolicy(1.5, 6.0, env.config)
obs, info = env.reset(seed=1, options={"n_obstacles": N_OBSTACLES})
for _ in range(25):
    obs, r, term, trunc, info = env.step(baseline())
print("obs", obs.shape, obs.dtype, "values in channel 1:", np.unique(obs[1]))
print("position", info["position"].round(2), "speed %.2f m/s" % info["speed"],
      "planner", info["planner_status"], "%.1f ms" % (1000 * info["planner_time_s"]))

fig, ax = plt.subplots(1, 3, figsize=(14, 4.5))
ext = [-4.2, 4.2, -4.2, 4.2]
ax[0].imshow(obs[0], origin="lower", cmap="Greys", extent=ext)
ax[0].set_title("o_map (known obstacles)")
im = ax[1].imshow(obs[1], origin="lower", cmap="bwr_r", vmin=-1, vmax=1, extent=ext)
fig.colorbar(im, ax=ax[1], fraction=0.046)
ax[1].set_title("o_path (+1 to goal, -1 heading 1 s)")
known, truth = env.world.known.occupied, env.world.map.grid.occupied
ax[2].imshow(truth.astype(float) * 0.3 + known * 0.7, origin="lower", cmap="Greys",
             extent=env.world.map.grid.extent)
ax[2].plot(*info["position"], "bo")
ax[2].set_title("true map (grey) and known map (black)")
plt.show()

# %% [markdown]
# An optional third channel, `o_plan` (`EnvConfig(plan_horizon=1.5)`; not in the paper), marks
# the next 1.5 s of the trajectory the rover is following: its length shows the planned speed
# and its bends the turns ahead, i.e. when the plan asks for more grip than the tyres have.
# With `plan_grip=3.0` the stretches that need more than 3 m/s² of lateral acceleration (the
# tyres give 3.4) are drawn −1 instead of +1.

# %%
env3 = E.ParamControlEnv(E.EnvConfig(plan_horizon=1.5, plan_grip=3.0))
obs3, _ = env3.reset(seed=1, options={"n_obstacles": N_OBSTACLES})
for _ in range(10):
    obs3, *_ = env3.step(E.params_to_action(3.0, 6.0, env3.config))
print("obs", obs3.shape, "- o_plan cells:", int(obs3[2].sum()))
fig, ax = plt.subplots(figsize=(4.5, 4.5))
ax.imshow(obs3[0] * 0.4 + obs3[2], origin="lower", cmap="bwr_r", vmin=-1, vmax=1,
          extent=ext)
ax.set_title("o_map (pale) and o_plan (blue +1, red -1) at 3 m/s")
plt.show()

# %% [markdown]
# With `plan_probe=True`, `o_plan` shows instead the *probe*: the plan the planner would make
# from here at full speed (4.5 m/s, a_max 6). The followed plan already reflects the agent's
# last choice (slow down and its marks go away); the probe asks the same question at every
# step, "is full speed safe here?", and a probe that is not "ok" is drawn −1 all along. The
# rover still follows the agent's plan: the probe is one extra planner call per step.

# %%
probing = E.EnvConfig(plan_horizon=1.5, plan_grip=3.0, plan_probe=True)
env4 = E.ParamControlEnv(probing)
obs4, _ = env4.reset(seed=1, options={"n_obstacles": N_OBSTACLES})
for _ in range(10):
    obs4, *_ = env4.step(E.params_to_action(3.0, 6.0, probing))
probe = env4.probe()
print("probe:", probe.status, "- cells +1:", int((obs4[2] == 1).sum()),
      "-1:", int((obs4[2] == -1).sum()))
assert np.array_equal(obs4[:2], obs3[:2])      # same drive as above: only o_plan differs
fig, ax = plt.subplots(figsize=(4.5, 4.5))
ax.imshow(obs4[0] * 0.4 + obs4[2], origin="lower", cmap="bwr_r", vmin=-1, vmax=1, extent=ext)
ax.set_title("o_plan as the full-speed probe")
plt.show()

# %% [markdown]
# ## 4 · A baseline episode
#
# The paper's baseline is EGO-Planner with fixed `(v_max, a_max) = (1.5, 6.0)`. Each env step:
# replan with those limits, drive `control_period = 0.3 s` at 50 Hz, observe. Reward (Eq. 6):
# −0.1 per step, +1 at the goal, −1 for a collision or for exceeding the step limit.
#
# The action maps linearly onto `v_max_range` × `a_max_range`; with `v_max_levels` the env
# snaps v_max to the nearest of a few speeds (the laptop preset: 2.5 or 4.0 m/s).

# %%
levels = E.EnvConfig(v_max_levels=(2.5, 4.0))
for u in (-1.0, 0.3, 0.5, 1.0):
    print(f"u_0 = {u:+.1f}: continuous {E.action_to_params([u, 0.0], E.EnvConfig())[0]:.2f} m/s,"
          f" with levels {E.action_to_params([u, 0.0], levels)[0]:.1f} m/s")

# %%
result = E.run_episode(env, baseline, seed=3, options={"n_obstacles": N_OBSTACLES})
print(f"outcome {result.outcome}, {result.steps} steps, {result.time:.1f} s simulated, "
      f"return {result.ret:.1f}, mean replan {1000 * result.planner_times.mean():.1f} ms")
tr = result.trace
fig, ax = plt.subplots(1, 2, figsize=(13, 4.5))
wmap = env.world.map
ax[0].imshow(wmap.grid.occupied, origin="lower", extent=wmap.grid.extent, cmap="Greys")
ax[0].plot(tr[:, 1], tr[:, 2], "b-")
ax[0].plot(*wmap.start, "go")
ax[0].plot(*wmap.goal, "r*", ms=12)
ax[0].set_title(f"baseline path ({result.outcome})")
ax[1].plot(tr[:, 0], tr[:, 4], label="speed (m/s)")
ax[1].plot(tr[:, 0], tr[:, 5], label="yaw rate (rad/s)", alpha=0.7)
ax[1].axhline(1.5, color="k", ls=":", label="v_max")
ax[1].set_xlabel("time (s)")
ax[1].legend()
ax[1].set_title("velocity and yaw rate")
plt.show()

# %% [markdown]
# ## Summary
#
# * `world.generate_map(rng, n)` draws a 50 m × 50 m map with `n` uniformly placed obstacles;
#   `world.curriculum_n_obstacles(i)` is Eq. 7; evaluation seeds never meet training seeds.
# * The rover is a kinematic bicycle with steering-rate, motor and friction-circle limits,
#   tracked by PX4-style L1 guidance and a speed PI at 50 Hz. Its look-ahead grows with `v`,
#   its grip-limited radius and its braking distance with `v²`: speed is physically risky.
# * It senses the true map within 5 m all around, as the paper's simulator does; unknown
#   space is free for the planner; collisions are tested against the true map.
# * `env.ParamControlEnv` is the POMDP: action in [−1, 1]² → (v_max, a_max) → replan → drive
#   0.3 s → `(2, 84, 84)` observation and the reward of Eq. 6.
#
# ## Exercises
#
# 1. Halve the friction coefficient (`RoverConfig(mu=0.25)`) and drive the corner at 2.5 m/s
#    again. Does the error grow? (Check below.)
# 2. With the default rover, what is the lowest constant speed at which the corner makes the
#    rover slide? Find it by bisection between 0.5 and 4 m/s.
# 3. Show that the −1 line of `o_path` has `round(v * 1 s / 0.1 m) + 1` cells for a rover at
#    a cell centre heading north at speed `v` (try 2 m/s).

# %%
# Exercise 1: a slippery surface
def corner_error(mu, speed):
    w = W.World(empty, rover=W.RoverConfig(mu=mu))
    w.state = W.RoverState(p=np.array([5.0, 5.0]), yaw=0.0, v=speed)
    res = w.drive(W.Path(corner, np.full(len(corner), speed)), 30.0 / speed)
    return np.linalg.norm(res.trace[:, None, 1:3] - corner[None], axis=2).min(axis=1).max()


assert corner_error(0.25, 2.5) > corner_error(rover.mu, 2.5)

# Exercise 2: the slowest speed that slides at the corner
def slides(speed):
    w = W.World(empty)
    w.state = W.RoverState(p=np.array([5.0, 5.0]), yaw=0.0, v=speed)
    return w.drive(W.Path(corner, np.full(len(corner), speed)), 30.0 / speed).slid > 0


lo, hi = 0.5, 4.0
assert not slides(lo) and slides(hi)
for _ in range(12):
    mid = 0.5 * (lo + hi)
    lo, hi = (lo, mid) if slides(mid) else (mid, hi)
print(f"the corner starts to slide at about {hi:.2f} m/s")
assert 0.5 < hi < 4.0

# Exercise 3: cells of the heading line
known = np.zeros((500, 500), dtype=bool)
o = E.render_observation(known, 0.1, np.array([25.05, 25.05]), np.array([0.0, 2.0]),
                         np.array([25.05, 10.05]), E.EnvConfig())
assert (o[1] == -1).sum() == round(2.0 * 1.0 / 0.1) + 1
print("all exercise checks passed")
