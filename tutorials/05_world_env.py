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
# The paper (*Real-Time Parameter Control for Trajectory Generation Using Reinforcement
# Learning With Zero-Shot Sim-to-Real Transfer*; `docs/paper.md`) trains its agent in Gazebo +
# Swarm Playground + PX4 (§IV-C). Here the whole simulator is a few small modules, and the
# POMDP that joins it to the planner one more:
#
# | module | what it is |
# |---|---|
# | `ugvlearn.world` | maps (Eq. 7), the evaluation sets, the kinematic rover, collisions |
# | `ugvlearn.control` | PX4's L1 guidance and speed PI, which make the rover follow a path |
# | `ugvlearn.sensing` | the known map: every obstacle within 5 m, as the paper's map server |
# | `ugvlearn.guided` | ArduPilot Rover's GUIDED mode on SITL's rover: the autopilot's vehicle |
# | `ugvlearn.env` | the POMDP `ParamControlEnv`: action → planner → rover → observation, Eq. 6 |
#
# This notebook walks through:
#
# 1. a random obstacle map and the curriculum of Eq. 7, and the other map families;
# 2. the rover: a kinematic bicycle with a grip limit, PX4's L1 guidance and a speed PI —
#    and a picture of why going fast cuts (or overshoots) corners;
# 3. the observation channels `o_map`, `o_path` and the laptop preset's `o_plan`;
# 4. the reward of Eq. 6 and one baseline episode (v_max = 1.5 m/s, a_max = 6 m/s², the
#    paper's EGO-Planner setting) with its velocity and yaw-rate plots;
# 5. the autopilot's vehicle: the same env on ArduPilot Rover's GUIDED mode.
#
# Each section gives the math, runs the code (imported from `ugvlearn`, never re-defined
# here) and checks it with asserts. The exercises at the end have their solutions apart, in
# `tutorials/solutions/05_world_env.py`.

# %%
import math
import os

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import control, families, world
from ugvlearn.env import EnvConfig, ParamControlEnv, action_to_params, params_to_action
from ugvlearn.episodes import FixedParamPolicy, rollout
from ugvlearn.planner import PlannerConfig

SMALL = os.environ.get("UGVLEARN_SMALL") == "1"
N_OBSTACLES = 120 if SMALL else 250
rng = np.random.default_rng(0)
# the column of each quantity in a drive's trace, by the names of world.TRACE_COLUMNS: t (s),
# x, y (m), yaw (rad), v (m/s), yaw_rate (rad/s); trace[:, COL["v"]] is the speed
COL = {name: i for i, name in enumerate(world.TRACE_COLUMNS)}
XY = [COL["x"], COL["y"]]

# %% [markdown]
# ## 1 · A random map and the curriculum
#
# **Math.** A map is W × H = 50 m × 50 m of 0.1 m cells: a `(500, 500)` boolean
# `OccupancyGrid` indexed `[iy, ix]` (row 0 is the south edge). Obstacle centres are uniform
# on the map (Eq. 7: $obs_j \sim U([0, W] \times [0, H])$); 70 % are cylinders of diameter
# 0.25–1.05 m, the rest rotated boxes of sides 0.3–1.0 m. The start and the goal (30–35 m
# apart) keep 1.5 m of clearance. Training episode $i$ has
#
# $$n_i = \min(\lceil n_0 + k\,i \rceil,\ n_{max}), \qquad n_0 = 50,\ k = 1,\ n_{max} = 250
# \qquad \text{(Eq. 7)}$$
#
# obstacles. **Code:** `world.generate_map(rng, n)` and `world.curriculum_n_obstacles(i)`.

# %%
wm = world.generate_map(rng, N_OBSTACLES)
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
ax[0].set(title=f"random map, {wm.n_obstacles} obstacles", xlabel="x, east (m)",
          ylabel="y, north (m)")
episodes = np.arange(400)
ax[1].plot(episodes, [world.curriculum_n_obstacles(i) for i in episodes])
ax[1].set_xlabel("training episode i")
ax[1].set_ylabel("n_i, obstacles on the map")
ax[1].set_title("Eq. 7: n_i = min(ceil(n0 + k i), n_max)")
plt.show()

# %% [markdown]
# **Check:** the grid's shape, the goal distance, the clearance at the start and the goal
# (from the distance transform that the collision test uses), and Eq. 7 at a few episodes.

# %%
assert g.shape == (500, 500) and wm.obstacles.shape == (N_OBSTACLES, 6)
assert 30.0 <= np.linalg.norm(wm.goal - wm.start) <= 35.0
clear = g.distance_to_obstacle()                               # (500, 500) metres
for p in (wm.start, wm.goal):
    ix, iy = g.to_cell(p)
    assert clear[iy, ix] >= 1.5 - g.resolution
assert [world.curriculum_n_obstacles(i) for i in (0, 1, 199, 200, 399)] == [50, 51, 249, 250, 250]

# %% [markdown]
# Training maps and evaluation maps must never coincide. `world.training_seed(run, episode)`
# hashes into `[0, 2**32)`, every named held-out set (`val`, `test`, `bench`, `final`) lives at
# `>= 2**32`:

# %%
train_seeds = [world.training_seed(0, i) for i in range(5)]
held_out = world.evaluation_seeds("test", 5)
print("training seeds:", train_seeds)
print("test seeds:    ", held_out.tolist())
assert max(train_seeds) < world.EVAL_SEED_BASE <= held_out.min()

# %% [markdown]
# ### Map families
#
# The paper trains and tests on one kind of map, the scatter above. `ugvlearn.families` draws
# others, each a generator `(rng, config) -> WorldMap` on the same 50 m × 50 m grid:
#
# | family | what it is | role |
# |---|---|---|
# | `scatter` | `world.generate_map` with 250 obstacles; its sets are `world.EVAL_SETS` | training |
# | `clutter` | cylinders of 0.1–0.2 m, 0.5 per m², on a 12 m band by a 10–20 m course | training |
# | `gaps` | 3–5 walls across the course, each with a 1.0–2.0 m gap, a light scatter | training |
# | `slalom` | 4–6 walls from alternate sides, 1–3 m past the course, a light scatter | held out |
#
# A gap of 1.0 m leaves the rover (radius 0.25 m, plus 0.1 m of margin) 0.15 m on either side:
# it must slow to thread it. `slalom` is never drawn in training (`families.HELD_OUT_FAMILIES`):
# its one set, `slalom-final`, measures how a policy does on a kind of map it has never seen.
# Every map but scatter's is redrawn until a rover grown by 0.35 m has a way from the start to
# the goal (`families.path_exists`, a flood fill on `grid.inflate(0.35)`).

# %%

fig, axes = plt.subplots(1, len(families.FAMILIES), figsize=(16, 4.3))
family_maps = {}
for ax, name in zip(axes, families.FAMILIES):
    m = family_maps[name] = families.family_map(name, seed=4)
    ax.imshow(m.grid.occupied, origin="lower", extent=m.grid.extent, cmap="Greys")
    ax.plot(*m.start, "go")
    ax.plot(*m.goal, "r*", ms=12)
    role = "held out" if name in families.HELD_OUT_FAMILIES else "training"
    ax.set(title=f"{name} ({role}): {m.n_obstacles} obstacles", xlabel="x, east (m)",
           ylabel="y, north (m)")
plt.tight_layout()
plt.show()
for name, (family, index, size) in families.FAMILY_SETS.items():
    print(f"{name:>14}: family {family}, set index {index}, {size} maps")

# %% [markdown]
# **Check:** on each family's map the start and the goal are 1.5 m clear of every obstacle and
# there is a way through; the held-out family is not among the training ones, and no set
# shares a seed with another.

# %%
for name, m in family_maps.items():
    clear = m.grid.distance_to_obstacle()
    for p in (m.start, m.goal):
        ix, iy = m.grid.to_cell(p)
        assert clear[iy, ix] >= 1.5 - m.grid.resolution, name
    assert families.path_exists(m.grid, m.start, m.goal, inflation=0.35), name
assert not set(families.HELD_OUT_FAMILIES) & set(families.TRAINING_FAMILIES)
all_seeds = [families.family_seeds(name) for name in families.family_sets()]
assert len(set(np.concatenate(all_seeds).tolist())) == sum(len(x) for x in all_seeds)

# %% [markdown]
# ## 2 · The rover and its controllers
#
# **Bicycle** (`world.bicycle_step`, state $p, \psi, v, \delta$):
# $\dot x = v\cos\psi,\ \dot y = v\sin\psi,\ \dot\psi = v\,\kappa$ with curvature
# $\kappa = \tan\delta / L$, $L = 0.31$ m, $|\delta| \le 0.7854$ rad and a steering slew-rate
# limit. **Grip:** the tyres give at most $\mu g$ in total; if $v^2 |\kappa| > \mu g$ the
# rover slides wide (the curvature saturates at $\mu g / v^2$), and what is left for braking is
# $\sqrt{(\mu g)^2 - a_{lat}^2}$. Once sliding, the tyres only give the kinetic
# $0.7\,\mu g$ until the demand drops below it — a skid feeds itself. With the default
# $\mu = 0.35$ (small tyres on grass), $\mu g = 3.4$ m/s²: less than any $a_{max}$ the agent
# may give the planner (6–10 m/s²), so at high speed the planner asks for turns the tyres
# cannot make.
#
# **L1 guidance** (`control.l1_steering`; PX4, GND_L1_PERIOD $T = 1.0$, GND_L1_DAMPING
# $\zeta = 0.75$): aim at the point of the path $L_1 = \zeta T V / \pi$ ahead;
# $a_{lat} = 4 \zeta^2 V^2 \sin\eta / L_1$, $\delta = \arctan(L\,a_{lat} / V^2)$, with $\eta$
# the angle from the heading to that point. **Speed PI** on the trajectory's speed setpoint.
# `world.World.drive(path, duration)` runs both at 50 Hz (`control.PathTracker`) and returns
# a `DriveResult` whose `trace` has one row per 50 Hz step; its columns are named in
# `world.TRACE_COLUMNS` (t, x, y, yaw, v, yaw_rate), and `COL` above looks them up by name.
#
# The L1 distance grows linearly with speed, and the grip radius $v^2 / (\mu g)$
# quadratically. Below: the same right-angle corner driven at three speeds.

# %%
rover = world.RoverConfig()
ctrl = control.ControllerConfig()
for v in (1.0, 2.5, 4.0):
    print(f"v = {v:.1f} m/s: L1 = {control.l1_distance(v, ctrl):.2f} m, "
          f"grip-limited radius = {v * v / (rover.mu * world.GRAVITY):.2f} m, "
          f"steering-limited radius = {rover.wheel_base / math.tan(rover.max_steer):.2f} m")

leg1 = np.column_stack([np.linspace(5, 20, 151), np.full(151, 5.0)])
leg2 = np.column_stack([np.full(151, 20.0), np.linspace(5, 20, 151)])
corner = np.vstack([leg1, leg2[1:]])
empty = world.WorldMap(world.rasterise(np.zeros((0, 6)), world.MapConfig()), np.array([5.0, 5.0]),
                   np.array([-50.0, -50.0]), 0.0, np.zeros((0, 6)))


def drive_corner(speed, mu=rover.mu):
    """Drive the corner at a constant speed setpoint; return the result and the worst error."""
    w = world.World(empty, rover=world.RoverConfig(mu=mu))
    w.state = world.RoverState(p=np.array([5.0, 5.0]), yaw=0.0, v=speed)
    res = w.drive(world.Path(corner, np.full(len(corner), speed)), 30.0 / speed)
    err = np.linalg.norm(res.trace[:, None, XY] - corner[None], axis=2).min(axis=1)
    return res, err.max()


fig, axes = plt.subplots(1, 2, figsize=(12, 6.5))
errors, slid, near_corner = {}, {}, []
for ax, mu, title in ((axes[0], 5.0, "L1 alone (mu = 5: grip never runs out)"),
                      (axes[1], rover.mu, f"L1 + grip limit (mu = {rover.mu})")):
    ax.plot(corner[:, 0], corner[:, 1], "k--", label="path")
    for v in (1.0, 2.5, 4.0):
        res, errors[mu, v] = drive_corner(v, mu)
        slid[mu, v] = res.slid
        xy = res.trace[:, XY]
        ax.plot(*xy.T, label=f"{v} m/s: max error {errors[mu, v]:.2f} m, sliding {res.slid} steps")
        near_corner.append(xy[xy[:, 0] > 14])                # what the rover did at the corner
    ax.set_aspect("equal")
    ax.set(title=title, xlabel="x, east (m)", ylabel="y, north (m)")
box = np.vstack(near_corner + [corner[corner[:, 0] > 14]])   # every trace fits the same box
lo, hi = box.min(axis=0) - 0.5, box.max(axis=0) + 0.5
half = (hi - lo).max() / 2
for ax in axes:
    ax.set_xlim((lo[0] + hi[0]) / 2 - half, (lo[0] + hi[0]) / 2 + half)
    ax.set_ylim(max(lo[1], 2.0), max(lo[1], 2.0) + 2 * half)
    ax.legend(fontsize=8, loc="upper left")
plt.tight_layout()
plt.show()

# %% [markdown]
# **Check:** L1 cuts more at speed; with the real tyres the error grows with speed and the
# rover slides at 4 m/s, never with unlimited grip.

# %%
assert errors[5.0, 1.0] < errors[5.0, 4.0]
assert errors[rover.mu, 1.0] < errors[rover.mu, 2.5] < errors[rover.mu, 4.0]
assert slid[rover.mu, 4.0] > 0 and slid[5.0, 4.0] == 0

# %% [markdown]
# Left: with unlimited grip the only effect is the L1 look-ahead, which cuts the corner more
# the faster the rover goes. Right: with the real tyres, at 1 m/s the rover turns almost on the
# spot; at 4 m/s the grip runs out and it ends up more than a metre off the path — near an
# obstacle, that is a collision. This, not a penalty term, is what makes large `v_max` risky.
# The planner's trajectories are smooth, so the effect there is milder than at this sharp
# corner, but it grows the same way.
#
# Stopping distance grows with $v^2$ too, $d = v^2 / (2 \min(a_{brake}, \mu g))$: three
# times the speed, nine times the distance, against a sensing range of 5 m (and a window that
# shows 4.2 m ahead):

# %%
decel = min(rover.max_brake, rover.mu * world.GRAVITY)
braking = {v: v * v / (2 * decel) for v in (1.5, 3.0, 4.5)}
for v, d in braking.items():
    print(f"v = {v} m/s: braking distance {d:.2f} m "
          f"(sensing range {world.WorldConfig().sensing_range} m)")
assert math.isclose(braking[4.5] / braking[1.5], 9.0)
assert braking[4.5] < world.WorldConfig().sensing_range

# %% [markdown]
# ## 3 · The observation
#
# **Math.** $o_t$ is `(C, S, S)` float32 with $S = 84$ cells of 0.1 m: 8.4 m × 8.4 m around
# the rover, world-aligned (north up, row 0 = south, so we draw with `origin="lower"`); the
# rover sits in cell `(S // 2, S // 2)`.
#
# * channel 0, $o_{map}$: 1 where the rover *knows* of an obstacle (or the map ends). Like the
#   paper's simulator (Swarm Playground's map server), `sensing.KnownMap` reveals every
#   obstacle within 5 m all around; unknown space is free for the planner;
# * channel 1, $o_{path}$: +1 on the straight line to the goal, −1 on where the current
#   velocity takes the rover in 1 s (drawn second);
# * channel 2, $o_{plan}$ (`EnvConfig(plan_horizon=...)`, not in the paper; the laptop
#   preset's): the *probe*, the plan the planner would make from here at full speed
#   (4.5 m/s, a_max 6), its first `plan_horizon` seconds +1, or −1 where it needs more than
#   `plan_grip` m/s² of lateral acceleration, and −1 all along when the planner cannot make it
#   "ok". It asks at every step "is full speed safe here?"; the rover still follows the
#   agent's plan, at the price of one extra planner call per step.
#
# **Code:** `env.ParamControlEnv` steps; `env.render_observation` draws.

# %%
env = ParamControlEnv()
baseline = FixedParamPolicy(1.5, 6.0, env.config)
obs, info = env.reset(seed=1, options={"n_obstacles": N_OBSTACLES})
for _ in range(25):
    obs, r, term, trunc, info = env.step(baseline())
print("obs", obs.shape, obs.dtype, "values in channel 1:", np.unique(obs[1]))
print("position", info["position"].round(2), "speed %.2f m/s" % info["speed"],
      "planner", info["planner_status"])

fig, ax = plt.subplots(1, 3, figsize=(14, 4.5))
ext = [-4.2, 4.2, -4.2, 4.2]
ax[0].imshow(obs[0], origin="lower", cmap="Greys", extent=ext)
ax[0].set_title("o_map (known obstacles: black)")
im = ax[1].imshow(obs[1], origin="lower", cmap="bwr_r", vmin=-1, vmax=1, extent=ext)
fig.colorbar(im, ax=ax[1], fraction=0.046, label="cell value")
ax[1].set_title("o_path (+1 to goal, -1 heading 1 s)")
for a in ax[:2]:
    a.set(xlabel="east of the rover (m)", ylabel="north of the rover (m)")
known, truth = env.world.known.occupied, env.world.map.grid.occupied
ax[2].imshow(truth.astype(float) * 0.3 + known * 0.7, origin="lower", cmap="Greys",
             extent=env.world.map.grid.extent)
ax[2].plot(*info["position"], "bo", label="rover")
ax[2].legend(fontsize=8)
ax[2].set(title="true map (grey) and known map (black)", xlabel="x, east (m)",
          ylabel="y, north (m)")
plt.tight_layout()
plt.show()

# %% [markdown]
# **Check:** the shape and values, the rover's cell on the −1 line, and what the rover knows:
# only true obstacles, and among them every one within 4.5 m of where it is now (it sensed
# within 5 m at most 0.1 s ago).

# %%
assert obs.shape == (2, 84, 84) and obs.dtype == np.float32
assert set(np.unique(obs[1])) <= {-1.0, 0.0, 1.0} and obs[1, 42, 42] == -1.0
assert np.all(truth[known])                                    # nothing seen that is not there
iy, ix = np.nonzero(truth)
near = np.hypot(*(env.world.map.grid.to_world(np.column_stack([ix, iy])) - info["position"]).T)
assert known[iy[near < 4.5], ix[near < 4.5]].all()

# %% [markdown]
# The probe channel, as the laptop preset draws it (2 s, marked −1 above 3 m/s² of lateral
# acceleration; the tyres give 3.4). The same fixed actions in a two-channel env drive the
# same: the probe is only looked at.

# %%
probing = EnvConfig(plan_horizon=2.0, plan_grip=3.0)
env3, env2 = ParamControlEnv(probing), ParamControlEnv()
obs3, _ = env3.reset(seed=1, options={"n_obstacles": N_OBSTACLES})
obs2, _ = env2.reset(seed=1, options={"n_obstacles": N_OBSTACLES})
for _ in range(10):
    obs3, *_ = env3.step(params_to_action(3.0, 6.0, probing))
    obs2, *_ = env2.step(params_to_action(3.0, 6.0, env2.config))
probe = env3.probe()
print("obs", obs3.shape, "- probe:", probe.status, "- cells +1:", int((obs3[2] == 1).sum()),
      "-1:", int((obs3[2] == -1).sum()))
fig, ax = plt.subplots(figsize=(4.5, 4.5))
im = ax.imshow(obs3[0] * 0.4 + obs3[2], origin="lower", cmap="bwr_r", vmin=-1, vmax=1,
               extent=ext)
fig.colorbar(im, ax=ax, fraction=0.046, label="0.4 o_map + o_plan")
ax.set(title="o_map (pale) and o_plan, the full-speed probe", xlabel="east of the rover (m)",
       ylabel="north of the rover (m)")
plt.show()
assert obs3.shape == (3, 84, 84) and np.array_equal(obs3[:2], obs2)
assert np.array_equal(env3.world.state.p, env2.world.state.p)
assert np.any(obs3[2] != 0)

# %% [markdown]
# The window shows the probe's first 4.2 m, but at 4.5 m/s its 2 s are 9 m long. The verdict
# channel (`verdict_levels`, not in the paper) gives the agent the whole answer, one band of
# rows per speed: all +1 where the plan at that speed is "ok" and under 3 m/s² of lateral
# acceleration for its 2 s (`probe.plan_is_safe`, the test of the hand-written rules in
# `ugvlearn.rules`), all −1 where not. The top speed's band is the probe itself (no extra
# planner call); each other speed costs one call per step.

# %%
from ugvlearn.probe import plan_is_safe

judging = EnvConfig(plan_horizon=2.0, plan_grip=3.0, verdict_levels=(4.5, 2.5))
env4 = ParamControlEnv(judging)
obs4, _ = env4.reset(seed=1, options={"n_obstacles": N_OBSTACLES})
for _ in range(10):
    obs4, *_ = env4.step(params_to_action(3.0, 6.0, judging))
safe = [plan_is_safe(env4.plan_from_here(v, 6.0), 3.0, 2.0) for v in (4.5, 2.5)]
print("obs", obs4.shape, "- verdict bands (4.5, 2.5 m/s):", obs4[-1, 0, 0], obs4[-1, -1, 0],
      "- safe:", safe)
assert obs4.shape == (4, 84, 84)
assert [obs4[-1, 0, 0] > 0, obs4[-1, -1, 0] > 0] == safe

# %% [markdown]
# ## 4 · The reward and a baseline episode
#
# **Math.** Each env step replans with the action's limits, drives `control_period = 0.3 s`
# at 50 Hz and observes. The action maps linearly onto `v_max_range` × `a_max_range`,
# $v_{max} = 1.0 + \tfrac{u_0 + 1}{2} (4.5 - 1.0)$ (with `v_max_levels` snapped to the nearest
# of a few speeds: the laptop preset's 2.5 or 4.0 m/s). The reward of Eq. 6 is
#
# $$r_t = \begin{cases} +1 & \text{goal reached} \\ -1 & \text{collision
# (\texttt{reward\_collision})} \\ -1 & \text{step limit exceeded} \\ -0.1 & \text{otherwise}
# \end{cases}$$
#
# so an episode that reaches the goal after $T$ steps returns $1 - 0.1\,(T - 1)$. The paper's
# baseline is EGO-Planner with fixed $(v_{max}, a_{max}) = (1.5, 6.0)$.
#
# **How fast is "v_max = 1.5"?** Not 1.5 m/s: the planner times its initial path to cruise at
# $v_{max}$ / `PlannerConfig.ts_factor` $= 1.5 / 1.2 = 1.25$ m/s (notebook 04, section 1: EGO's
# margin below the limit), and only where it bends a plan around an obstacle may the plan get
# faster, up to $v_{max}$. The rover follows the plan's speed. So the baseline cruises at
# about 1.25 m/s, and the agent's $v_{max}$ of 4.5 m/s means a cruise of about 3.75 m/s.

# %%
levels = EnvConfig(v_max_levels=(2.5, 4.0))
for u in (-1.0, 0.3, 0.5, 1.0):
    print(f"u_0 = {u:+.1f}: continuous {action_to_params([u, 0.0], EnvConfig())[0]:.2f} m/s,"
          f" with levels {action_to_params([u, 0.0], levels)[0]:.1f} m/s")
assert action_to_params([0.3, 0.0], levels)[0] == 4.0

# %% [markdown]
# Wall-clock times are not part of a result, so the env leaves them out of `info` unless
# asked (`EnvConfig(info_timing=True)`); without them two runs of the same seed give equal
# infos, which Gymnasium's `check_env` tests. We ask here, to see what a replan costs.

# %%
timed = ParamControlEnv(EnvConfig(info_timing=True))
result = rollout(timed, baseline, seed=3, options={"n_obstacles": N_OBSTACLES})
print(f"outcome {result.outcome}, {result.steps} steps, {result.time:.1f} s simulated, "
      f"return {result.ret:.1f}, mean replan {1000 * result.planner_times.mean():.1f} ms")
tr = result.trace
fig, ax = plt.subplots(1, 2, figsize=(13, 4.5))
wmap = timed.world.map
ax[0].imshow(wmap.grid.occupied, origin="lower", extent=wmap.grid.extent, cmap="Greys")
ax[0].plot(tr[:, 1], tr[:, 2], "b-")
ax[0].plot(*wmap.start, "go")
ax[0].plot(*wmap.goal, "r*", ms=12)
ax[0].set(title=f"baseline path ({result.outcome})", xlabel="x, east (m)",
          ylabel="y, north (m)")
cruise_plan = 1.5 / PlannerConfig().ts_factor                 # the initial path's speed
ax[1].plot(tr[:, COL["t"]], tr[:, COL["v"]], label="speed (m/s)")
ax[1].plot(tr[:, COL["t"]], tr[:, COL["yaw_rate"]], label="yaw rate (rad/s)", alpha=0.7)
ax[1].axhline(1.5, color="k", ls=":", label="v_max = 1.5 m/s")
ax[1].axhline(cruise_plan, color="g", ls="--", label=f"v_max / 1.2 = {cruise_plan:.2f} m/s")
ax[1].set(xlabel="time (s)", ylabel="speed (m/s), yaw rate (rad/s)",
          title="velocity and yaw rate")
ax[1].legend(fontsize=8)
plt.show()
t_, v_ = tr[:, COL["t"]], tr[:, COL["v"]]
cruising = v_[(t_ > 3.0) & (t_ < t_[-1] - 3.0)]               # without start and stop
print(f"speed while cruising: median {np.median(cruising):.2f} m/s, max {v_.max():.2f} m/s")

# %% [markdown]
# **Check:** the return is Eq. 6's; the rover cruises at about $v_{max}/1.2$ = 1.25 m/s, not at
# $v_{max}$; its speed stays below $v_{max}$ but for the speed PI's small overshoot; and every
# replan was timed.

# %%
if result.outcome == "goal":
    assert math.isclose(result.ret, 1.0 - 0.1 * (result.steps - 1))
assert abs(np.median(cruising) - cruise_plan) < 0.05 * cruise_plan      # measured: 1.25
assert v_.max() <= 1.5 * 1.15 and np.all(result.planner_times > 0)

# %% [markdown]
# ## 5 · The autopilot's vehicle: `EnvConfig(vehicle="ardupilot")`
#
# The rover above is the paper's: PX4's L1 loop on a bicycle with grip. The trained policy is
# driven on a real autopilot too (tutorial 07), and a policy drives best on the vehicle it was
# trained on. `vehicle="ardupilot"` swaps in ArduPilot Rover's GUIDED mode on SITL's rover
# (`ugvlearn.guided`, with the parameters of `ugvlearn/data/ardupilot/ugvlearn.parm`): the
# client aims a heading + speed target 0.6 s ahead on the plan, ArduPilot's speed PI ramps at
# `ATC_ACCEL_MAX` / `ATC_DECEL_MAX`, its steering follows the heading error at `ATC_STR_ANG_P`,
# and the plans are capped as `ugvlearn drive` caps them on that autopilot
# (`guided.ardupilot_caps`: WP_SPEED, 75 % of the ramps, a stop within the sensing range). The
# speed lag and turn-rate constants that are no ArduPilot parameter were fitted to logs of
# SITL (`benchmarks/fit_vehicle.py`). `info["v_plan"]`, `info["a_plan"]` are the limits the
# planner got; `info["v_max"]`, `info["a_max"]` those chosen.

# %%
from ugvlearn.probe import planned_limits  # noqa: E402

fast = FixedParamPolicy(4.0, 6.0)
runs = {}
for vehicle in ("px4", "ardupilot"):
    cfg = EnvConfig(vehicle=vehicle, clearance_margin=0.1 if vehicle == "ardupilot" else 0.0)
    e = ParamControlEnv(cfg)
    runs[vehicle] = rollout(e, fast, seed=3, options={"n_obstacles": N_OBSTACLES})
    print(f"{vehicle:>9}: chose (4.0, 6.0), planned with {planned_limits(4.0, 6.0, cfg)}: "
          f"{runs[vehicle].outcome} in {runs[vehicle].time:.1f} s")
fig, ax = plt.subplots(figsize=(8, 3.5))
for vehicle, r in runs.items():
    ax.plot(r.trace[:, COL["t"]], r.trace[:, COL["v"]], label=vehicle)
ax.set(xlabel="time (s)", ylabel="speed (m/s)")
ax.legend()
ax.set_title("the same map and choice on the two vehicles")
plt.show()

# %% [markdown]
# **Check:** on the ArduPilot vehicle a_max is capped at 75 % of `ATC_ACCEL_MAX` (8 m/s²:
# 6 m/s², the bottom of the policy's a_max range), v_max only by WP_SPEED (5 m/s; a stop from
# 7.2 m/s would fit in the sensing range at 75 % of `ATC_DECEL_MAX` 10 m/s²), and its speed
# ramps up more slowly than the PX4 rover's (SITL's motor lags 2 s).

# %%
cfg_a = EnvConfig(vehicle="ardupilot")
assert planned_limits(4.0, 9.0, cfg_a) == (4.0, 6.0)
assert planned_limits(4.0, 9.0, EnvConfig()) == (4.0, 9.0)
t_px4, t_ap = (np.argmax(runs[v].trace[:, COL["v"]] > 3.0) for v in ("px4", "ardupilot"))
assert runs["ardupilot"].trace[t_ap, COL["t"]] > runs["px4"].trace[t_px4, COL["t"]]

# %% [markdown]
# ## Summary
#
# * `world.generate_map(rng, n)` draws a 50 m × 50 m map with `n` uniformly placed obstacles;
#   `world.curriculum_n_obstacles(i)` is Eq. 7; evaluation seeds never meet training seeds.
# * `families.family_map(name, seed)` draws the other kinds of map (`clutter`, `gaps`, and
#   `slalom`, which training never sees), each with held-out sets (`families.family_sets()`).
# * The rover (`world.bicycle_step`) is a kinematic bicycle with steering-rate, motor and
#   friction-circle limits, tracked by PX4-style L1 guidance and a speed PI at 50 Hz
#   (`control`). Its look-ahead grows with $v$, its grip-limited radius and its braking
#   distance with $v^2$: speed is physically risky.
# * It senses the true map within 5 m all around (`sensing.KnownMap`), as the paper's
#   simulator does; unknown space is free for the planner; collisions are tested against the
#   true map (`World.in_collision`, a distance transform).
# * `env.ParamControlEnv` is the POMDP: action in [−1, 1]² → (v_max, a_max) → replan → drive
#   0.3 s → `(2, 84, 84)` observation (3 channels with the probe) and the reward of Eq. 6.
# * `EnvConfig(vehicle="ardupilot")` drives the plans on ArduPilot Rover's GUIDED mode
#   (`ugvlearn.guided`), capped as the autopilot's limits require: the vehicle that the
#   `ardupilot` preset trains for and `ugvlearn drive` drives on SITL.
# * A fixed $v_{max}$ is a limit, not a speed: the planner cruises at $v_{max}/1.2$
#   (`ts_factor`), the baseline at 1.25 m/s.
#
# ## What you should now be able to do
#
# * say why speed is risky for this rover: grip, look-ahead and braking distance, and find
#   where grip runs out (exercises 1 and 2);
# * read an observation channel cell by cell (exercise 3);
# * tell which settings of the env change a fixed setting's drive and which only change what
#   the agent sees, and predict the speed a fixed $v_{max}$ cruises at (exercise 4).
#
# ## Exercises
#
# Solutions: `tutorials/solutions/05_world_env.py`.
#
# 1. Lower the friction coefficient (`RoverConfig(mu=0.25)`) and drive the corner at 2.5 m/s
#    again. Does the error grow?
# 2. With the default rover, what is the lowest constant speed at which the corner makes the
#    rover slide? Find it by bisection between 0.5 and 4 m/s.
# 3. Show that the −1 line of `o_path` has `round(v * 1 s / 0.1 m) + 1` cells for a rover at
#    a cell centre heading north at speed `v` (try 2 m/s).
# 4. The laptop preset's env draws the probe channel (`plan_horizon=2.0, plan_grip=3.0`,
#    section 3) and snaps $v_{max}$ to `v_max_levels=(2.5, 4.0)` (section 4). Drive the
#    baseline `FixedParamPolicy(1.5, 6.0, cfg)` with `rollout` on the same map in three envs:
#    the default one, one with the probe, one with the levels. Which setting changes the
#    baseline's drive, which does not, and why?
