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
# # 07 — Driving a rover over MAVLink
#
# The paper runs its policy on a real rover through PX4-ROS2 (``paper.txt`` IV-C). We use
# MAVLink instead, the protocol every PX4 and ArduPilot vehicle speaks, through three
# small modules:
#
# * `ugvlearn.mavlink` — a client (`RoverClient`) that connects, checks it is talking to a
#   ground rover, arms, switches to the mode that follows external setpoints, streams a
#   trajectory as `SET_POSITION_TARGET_LOCAL_NED` at 20 Hz, and stops the rover when anything
#   looks wrong;
# * `ugvlearn.simrover` — a simulated vehicle that speaks the same MAVLink, backed by the very
#   `world.World` the agent was trained in;
# * `ugvlearn.drive` — the deploy loop: telemetry → known map → observation → policy →
#   (v_max, a_max) → planner → setpoints, every 0.25 s, as in `ParamControlEnv.step`.
#
# The client knows nothing of the simulator, so the same loop drives a real rover: this is
# our version of the paper's zero-shot sim-to-real path.

# %%
import os
import socket
import time

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import drive as D
from ugvlearn import env as E
from ugvlearn import mavlink as M
from ugvlearn import simrover as S
from ugvlearn import world as W
from ugvlearn.grid import OccupancyGrid

SMALL = os.environ.get("UGVLEARN_SMALL") == "1"

# %% [markdown]
# ## 1. Two frames, one conversion
#
# MAVLink's `MAV_FRAME_LOCAL_NED` is x **north**, y **east**, z down, yaw 0 = north and
# clockwise. Our world is x **east**, y **north**, yaw counter-clockwise from east. With the
# same origin the conversion is a swap of the axes and `yaw_world = pi/2 - yaw_ned`; it lives
# in exactly one place, `ugvlearn.mavlink`.

# %%
xy = np.array([3.0, 1.0])                               # 3 m east, 1 m north
print("NED [north, east]:", M.world_to_ned(xy))
assert np.allclose(M.world_to_ned(xy), [1.0, 3.0])
assert np.isclose(M.world_yaw_to_ned(0.0), np.pi / 2)   # facing east = 90 deg in NED
assert np.isclose(M.ned_yaw_to_world(M.world_yaw_to_ned(0.7)), 0.7)

# %% [markdown]
# ## 2. The setpoint form depends on the autopilot
#
# `type_mask` bits say which fields of `SET_POSITION_TARGET_LOCAL_NED` to **ignore**
# (x 1, y 2, z 4, vx 8, vy 16, vz 32, ax 64, ay 128, az 256, yaw 1024, yaw rate 2048).
#
# | autopilot | what we send | mask |
# |---|---|---|
# | PX4 | position + velocity + acceleration | 3072 |
# | ArduPilot Rover | velocity only, `v_lead + k (p_ref - p)` | 3527 |
#
# PX4 takes the triple, and the position keeps the rover on the curve. ArduPilot rejects any
# mask that uses the acceleration, and a position would override the velocity (the rover
# would drive to the point at its own WP_SPEED, losing the planned speed profile).
#
# For both, the velocity's *magnitude* is read 0.33 s ahead on the trajectory: a rover's
# speed loop takes no acceleration, and the env's tracker reads its speed setpoint just as far
# ahead, so the rover gets the feed-forward it was trained with.

# %%
line = M.LineTrajectory((0.0, 0.0), (10.0, 0.0), speed=2.0, accel=1.0)
cfg = M.ClientConfig()
for ap in (M.AUTOPILOT_PX4, M.AUTOPILOT_ARDUPILOT):
    sp = M.trajectory_setpoint(ap, line, 1.0, np.array([0.4, 0.1]), cfg)
    print(M.AUTOPILOT_NAMES[ap], "mask", sp.type_mask, "p", sp.position, "v", sp.velocity.round(2))
assert M.trajectory_setpoint(M.AUTOPILOT_ARDUPILOT, line, 1.0, np.zeros(2), cfg).type_mask \
    & M.IGNORE_ACC == M.IGNORE_ACC

# %% [markdown]
# ## 3. Start a simulated rover and connect
#
# The simrover sends to a client listening on a UDP port of 127.0.0.1 (like PX4 SITL sending
# to a GCS on 14550). It runs in a background thread here; from a shell it is
# `ugvlearn simrover --map demo` (and `--listen HOST:PORT`, `--speedup`, `--autopilot`).

# %%
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


wm = S.demo_map()                   # 10 m from start to goal, one cylinder in the way
port = free_port()
sim = S.SimRover(f"udpout:127.0.0.1:{port}", wm, S.SimRoverConfig(autopilot="px4")).start()
client = M.RoverClient(f"udpin:127.0.0.1:{port}", M.ClientConfig(connect_timeout=5.0))
client.connect()
st = client.state()
print(f"{client.flavour} rover, system {client.target_system}, mode {client.mode}, "
      f"armed {client.armed}")
print(f"position {st.position} m (world), yaw {st.yaw:.2f} rad, speed {st.speed:.2f} m/s")
assert client.vehicle_type == M.TYPE_GROUND_ROVER
assert np.allclose(st.position, wm.start, atol=0.05)

# %% [markdown]
# The client asked for `OBSTACLE_DISTANCE` at 10 Hz: 72 sectors of 5°, clockwise from the
# rover's nose, from a simulated 2-D lidar on the true map.

# %%
time.sleep(0.3)
scan = client.scan()
hits = scan.hits_world(st.position, st.yaw)
fig, ax = plt.subplots(figsize=(6, 3.6))
ax.imshow(wm.grid.occupied, origin="lower", extent=wm.grid.extent, cmap="Greys")
ax.plot(*st.position, "o", label="rover")
ax.plot(hits[:, 0], hits[:, 1], ".", ms=3, label="lidar hits")
ax.set_xlim(0, 20)
ax.set_ylim(0, 12)
ax.legend()
plt.show()
centre, radius = wm.obstacles[0, 1:3], wm.obstacles[0, 3] / 2
on_cylinder = np.abs(np.linalg.norm(hits - centre, axis=1) - radius) < 0.15
print(f"{len(hits)} hits, {on_cylinder.sum()} on the cylinder (the rest: the map's edge)")
assert on_cylinder.any()

# %% [markdown]
# ## 4. Drive with the fixed baseline, then in the env directly
#
# `drive.drive` arms, enters OFFBOARD (after streaming hold setpoints for 1.2 s: PX4 refuses
# OFFBOARD without a stream), replans every 0.25 s with (v_max, a_max) = (1.5, 6.0) — the
# paper's baseline — on the map seen by the lidar, and at the goal holds and disarms.

# %%
rep_fixed = D.drive(client, wm.goal, fixed=(1.5, 6.0), csv_path="track_fixed.csv")
client.close()
sim.stop()
ref_fixed = E.run_episode(E.ParamControlEnv(), E.FixedParamPolicy(1.5, 6.0),
                          options={"world_map": wm})
print(f"MAVLink {rep_fixed.travel_time:.2f} s, env {ref_fixed.time:.2f} s, "
      f"final error {rep_fixed.final_error:.2f} m")
assert rep_fixed.outcome == "goal" and rep_fixed.final_error <= 0.5
assert not sim.armed and sim.mode == "hold"

# %% [markdown]
# ## 5. Drive with a policy
#
# `ugvlearn drive --policy RUN` loads a SAC checkpoint and keeps its GRU state along the drive.
# The policy shipped with the package is used when there is one (or set `UGVLEARN_POLICY` to a
# trained run); otherwise we deploy an *untrained*
# laptop-preset actor (random weights: it just picks some fixed-ish limits) — enough to show
# that the whole `--policy` path runs and behaves the same in both worlds.

# %%
from ugvlearn import demo, sac  # noqa: E402

trained = os.environ.get("UGVLEARN_POLICY") or demo.shipped_run()
if trained:
    print("deploying the trained policy in", trained)
    make_policy = lambda: D.load_policy(trained)  # noqa: E731
else:
    agent = sac.SACAgent(sac.LAPTOP_OBS_SHAPE, [-1, -1], [1, 1],
                         sac.laptop_config(buffer_size=10, seed=3))
    make_policy = lambda: sac.EpisodePolicy(agent)  # noqa: E731
env_cfg = D.env_config_for(make_policy())
port = free_port()
sim = S.SimRover(f"udpout:127.0.0.1:{port}", wm).start()
with M.RoverClient(f"udpin:127.0.0.1:{port}") as client:
    rep_pol = D.drive(client, wm.goal, policy=make_policy(),
                      known=D.FileMap.for_world(wm.grid, env_cfg.world, env_cfg.rover.radius),
                      config=D.DriveConfig(env=env_cfg), print_fn=None)
sim.stop()
ref_pol = E.run_episode(E.ParamControlEnv(env_cfg), make_policy(), options={"world_map": wm})
print(f"policy: MAVLink {rep_pol.travel_time:.2f} s, env {ref_pol.time:.2f} s, "
      f"mean v_max {np.nanmean(rep_pol.track[:, 8]):.2f} m/s")
assert rep_pol.outcome == "goal"

# %% [markdown]
# ## 6. Tracks and speed profiles against the direct simulation (the paper's Fig. 11 analog)

# %%
def correlation(ref, rep):
    t = np.arange(0.0, min(ref.time, rep.travel_time), 0.05)
    a = np.interp(t, ref.trace[:, 0], ref.trace[:, 4])
    b = np.interp(t, rep.track[:, 0], rep.track[:, 5])
    return t, a, b, float(np.corrcoef(a, b)[0, 1])


fig, axes = plt.subplots(2, 2, figsize=(11, 6))
for row, (name, ref, rep) in enumerate([("baseline", ref_fixed, rep_fixed),
                                        ("policy", ref_pol, rep_pol)]):
    t, a, b, r = correlation(ref, rep)
    ax = axes[row, 0]
    ax.imshow(wm.grid.occupied, origin="lower", extent=wm.grid.extent, cmap="Greys")
    ax.plot(ref.trace[:, 1], ref.trace[:, 2], label="env")
    ax.plot(rep.track[:, 1], rep.track[:, 2], "--", label="MAVLink + simrover")
    ax.set_title(f"{name}: tracks")
    ax.legend()
    ax = axes[row, 1]
    ax.plot(t, a, label="env")
    ax.plot(t, b, "--", label="MAVLink")
    ax.set_title(f"{name}: speed, correlation {r:.3f}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("m/s")
    print(f"{name}: travel time {ref.time:.2f} vs {rep.travel_time:.2f} s, correlation {r:.3f}")
    assert abs(rep.travel_time - ref.time) / ref.time <= 0.10 and r >= 0.9
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 7. The failsafe: what happens when the client dies
#
# We start a drive on an empty map and then close the client in the middle (as if the
# companion computer crashed). The setpoints stop; after `COM_OF_LOSS_T` = 1 s the PX4-style
# simrover switches to Hold and brakes. (The ArduPilot flavour stops after its 3 s GUIDED
# timeout; run it with `autopilot="ardupilot"` below when not in small mode.)

# %%
empty = W.WorldMap(OccupancyGrid(np.zeros((120, 600), dtype=bool)), np.array([5.0, 6.0]),
                   np.array([55.0, 6.0]), 0.0, np.zeros((0, 6)))
flavours = ["px4"] if SMALL else ["px4", "ardupilot"]
for flavour in flavours:
    port = free_port()
    sim = S.SimRover(f"udpout:127.0.0.1:{port}", empty, S.SimRoverConfig(autopilot=flavour))
    sim.start()
    client = M.RoverClient(f"udpin:127.0.0.1:{port}").connect()
    client.start_offboard()
    client.arm()
    client.follow(M.LineTrajectory((5.0, 6.0), (50.0, 6.0), speed=1.5, accel=1.5))
    while sim.world.state.v < 1.4:
        time.sleep(0.01)
    client.close()                                     # the "crash": no more setpoints
    t_crash, speeds = sim.now, []
    while sim.world.state.v > 0.05 and sim.now - t_crash < 6.0:
        speeds.append((sim.now - t_crash, sim.world.state.v))
        time.sleep(0.02)
    stop = sim.now - t_crash
    sim.stop()
    print(f"{flavour}: stopped {stop:.2f} s after the client died; last event: {sim.events[-1]}")
    limit = sim.config.offboard_loss_timeout if flavour == "px4" else sim.config.guided_timeout
    assert limit - 0.1 <= stop <= limit + 0.8
    plt.plot(*np.array(speeds).T, label=flavour)
plt.xlabel("s since the client died")
plt.ylabel("speed m/s")
plt.legend()
plt.show()

# %% [markdown]
# ## 8. What changes on a real rover
#
# **PX4 parameters** (``paper.txt`` Table 1, legacy `rover_pos_control`): `GND_L1_PERIOD 1.0`,
# `GND_L1_DAMPING 0.75`, `GND_MAX_ANG 0.7854`, `GND_WHEEL_BASE 0.31`, `GND_SP_CTRL_MODE 1`
# (speed PID on GPS ground speed). These are the values `world.ControllerConfig` and
# `world.RoverConfig` mimic; a different rover needs its own, and the agent was trained with
# these.
#
# **Failsafes that back the client up** (the client never leaves a rover driving on its own):
#
# * PX4: `COM_OF_LOSS_T` (s without setpoints in OFFBOARD) → `COM_OBL_RC_ACT` (5 Hold,
#   7 Disarm); `COM_RCL_EXCEPT = 4` to run OFFBOARD without an RC link (then keep an RC
#   kill switch anyway); `NAV_DLL_ACT` for the data link.
# * ArduPilot Rover: GUIDED speed/heading targets time out after 3 s; set `FS_GCS_ENABLE = 1`,
#   `FS_GCS_TIMEOUT`, `FS_ACTION = 2` (Hold) — GCS failsafe is *off* by default.
# * Client side: telemetry older than 0.5 s or a lost heartbeat → zero-velocity hold + HOLD
#   mode + a clear error; a geofence and a speed clamp on every setpoint; Ctrl-C → stop, hold,
#   disarm.
#
# **Checklist before the first real drive**
#
# 1. Wheels off the ground: arm, `ugvlearn drive --fixed 1.0,6.0` a 2 m goal, watch the
#    setpoints in QGroundControl's MAVLink inspector; disarm.
# 2. Check the frames: push the rover north by hand; `client.state().position[1]` must grow.
# 3. Set and test the vehicle failsafes above (pull the companion's link while it drives).
# 4. A clear area larger than `--geofence`, a person with the RC kill switch, `--max-speed`
#    low (e.g. 1.5) for the first runs; only then raise it to the policy's 4.5 m/s.
# 5. Local position must be valid (EKF origin set; ArduPilot ignores GUIDED targets without).
# 6. Message signing (`--signing-key`) if the link is a radio others can reach.

# %% [markdown]
# ## Summary
#
# * The same deploy loop drives the simulated and a real rover; only the connection string
#   changes.
# * NED ↔ world is one swap of axes plus `yaw_world = pi/2 - yaw_ned`, done in one place.
# * PX4 gets position + velocity + acceleration (3072); ArduPilot gets velocity only (3527)
#   with position feedback, because it refuses acceleration and lets a position override a
#   velocity.
# * Travel time and speed profile through MAVLink match the direct simulation (within a few
#   per cent, correlation ≈ 0.99 here).
# * Safety is layered: client watchdog, then the vehicle's own failsafes.
#
# ## Exercises
#
# 1. What is PX4's `HEARTBEAT.custom_mode` for AUTO.LOITER (main 4, sub 3)? Compute it by
#    hand, then check with `M.px4_custom_mode`.
# 2. Set `ClientConfig(velocity_lead=0.0)` and drive again: how much does the speed
#    correlation with the env drop, and why?
# 3. Give the simrover `SimRoverConfig(offboard_loss_action="disarm")` and repeat section 7.
# 4. Drive the ArduPilot flavour with a PX4-style mask (3072) and read the STATUSTEXT.

# %%
# Check for exercise 1 (fill in your hand computation):
my_answer = (4 << 16) | (3 << 24)
assert my_answer == M.px4_custom_mode(4, 3) == M.custom_mode_for(M.AUTOPILOT_PX4, "hold")
print("AUTO.LOITER custom_mode =", my_answer)
