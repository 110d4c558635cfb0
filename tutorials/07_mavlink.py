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
# The paper runs its policy on a real rover through PX4-ROS2 (the paper's §IV-C). We use
# MAVLink instead, the protocol every PX4 and ArduPilot vehicle speaks, through three
# small modules:
#
# * `ugvlearn.autopilot.mavlink.client` — a client (`RoverClient`) that connects, checks it is
#   talking to a ground rover, arms, switches to the mode that follows external setpoints, streams a
#   trajectory as `SET_POSITION_TARGET_LOCAL_NED` at 20 Hz, and stops the rover when anything looks
#   wrong. Its companions hold the rest: `protocol` (message ids, masks, modes, the NED ↔ world
#   frames, decoded telemetry), `setpoints` (what is sent), `stop` (the watchdog and the stop
#   sequence), `params` (parameters and the autopilot's limits) and `link` (the I/O thread, TCP
#   reconnects), all in `ugvlearn.autopilot.mavlink`;
# * `ugvlearn.autopilot.simrover.vehicle` — a simulated vehicle that speaks the same MAVLink, backed
#   by the very `world.World` the agent was trained in;
# * `ugvlearn.autopilot.drive.loop` — the deploy loop: telemetry → known map → observation → policy
#   → (v_max, a_max) → planner → setpoints, every 0.3 s, with the env's own step functions
#   (`probe.o_plan`, `probe.o_verdict`, `env.render_observation`, `env.plan_from`).
#
# The client knows nothing of the simulator, so the same loop drives a real autopilot: it is checked
# against ArduPilot Rover SITL (section 9), the simulator's ArduPilot flavour reproduces what that
# check found (`ugvlearn.guided`), and this is our version of the paper's
# zero-shot sim-to-real path.

# %%
import math
import os
import socket
import tempfile
import time

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import env, episodes, world
from ugvlearn.autopilot import mapfile
from ugvlearn.autopilot.drive import loop as drive
from ugvlearn.autopilot.mavlink import client as mavlink
from ugvlearn.autopilot.mavlink import protocol, setpoints
from ugvlearn.autopilot.simrover import maps as sim_maps
from ugvlearn.autopilot.simrover import vehicle as simrover
from ugvlearn.grid import OccupancyGrid

SMALL = os.environ.get("UGVLEARN_SMALL") == "1"

# %% [markdown]
# ## 1. Two frames, one conversion
#
# MAVLink's `MAV_FRAME_LOCAL_NED` is x **north**, y **east**, z down, yaw 0 = north and
# clockwise. Our world is x **east**, y **north**, yaw counter-clockwise from east. With the
# same origin the conversion is a swap of the axes and `yaw_world = pi/2 - yaw_ned`; it lives
# in exactly one place, `ugvlearn.autopilot.mavlink.protocol`. For a point (2,) or points (k, 2):
#
# $$\begin{pmatrix} x \\ y \end{pmatrix}_{world} = \begin{pmatrix} 0 & 1 \\ 1 & 0 \end{pmatrix}
#   \begin{pmatrix} n \\ e \end{pmatrix}_{NED}, \qquad \psi_{world} = \tfrac{\pi}{2} - \psi_{NED},
#   \qquad \dot\psi_{world} = -\dot\psi_{NED}$$

# %%
xy = np.array([3.0, 1.0])                               # 3 m east, 1 m north
print("NED [north, east]:", protocol.world_to_ned(xy))
assert np.allclose(protocol.world_to_ned(xy), [1.0, 3.0])
assert np.isclose(protocol.world_yaw_to_ned(0.0), np.pi / 2)   # facing east = 90 deg in NED
assert np.isclose(protocol.ned_yaw_to_world(protocol.world_yaw_to_ned(0.7)), 0.7)

# %% [markdown]
# ## 2. The setpoint form depends on the autopilot
#
# `type_mask` bits say which fields of `SET_POSITION_TARGET_LOCAL_NED` to **ignore**
# (x 1, y 2, z 4, vx 8, vy 16, vz 32, ax 64, ay 128, az 256, yaw 1024, yaw rate 2048).
#
# | autopilot | what we send | mask |
# |---|---|---|
# | PX4's legacy rover control (the paper's; `simrover`) | position + velocity + accel. | 3072 |
# | ArduPilot Rover; PX4's rover modules (v1.15 on) | a heading + speed (velocity only) | 3527 |
# | both, to stop | zero velocity with the heading in the yaw field | 2503 |
#
# We call the first the *trajectory form*, the second the *heading form*.
#
# The legacy PX4 rover control takes the triple, and the position keeps the rover on the
# curve. ArduPilot rejects any mask that uses the acceleration, and a position *overrides*
# the velocity: the rover would drive to the point at its own `WP_SPEED`; PX4's newer rover
# modules follow only the position, which a plan that starts at the rover puts under its
# wheels (the client tells them apart by their `RO_SPEED_LIM` parameter). For the same reason
# a position is never used to stop: a rover already past the point would turn round and speed
# up; and a zero velocity alone reads as "heading north" on both, so the stop sends the yaw.
#
# The heading cannot be the plan's direction "now": every replan starts at the rover's pose,
# so that direction is where the rover already points, and a rover asked for a goal at 90°
# would never turn. We aim instead at the plan point `aim_time` = 0.6 s ahead, and at least
# `aim_distance` = 0.6 m away (a pure pursuit on the plan; 1 s cut the corners of dense
# maps). The speed is the plan's, read 0.33 s ahead (the env's tracker reads its speed
# setpoint just as far ahead, so the rover gets the feed-forward it was trained with), plus
# `speed_gain` × (planned − measured speed), which holds back ArduPilot's speed loop (it
# overshoots a ramp by ~20 %).

# %%
Arc = setpoints.ArcTrajectory    # a quarter circle of radius 5 m from (0, 0) heading east, 2 m/s


cfg = mavlink.ClientConfig()
rover = protocol.VehicleState(0.0, np.zeros(2), np.array([2.0, 0.0]), 0.0, 0.0, 0.0)
for form in (setpoints.FORM_TRAJECTORY, setpoints.FORM_HEADING):
    sp = setpoints.trajectory_setpoint(form, Arc(), 0.0, rover, cfg)
    heading = np.degrees(np.arctan2(sp.velocity[1], sp.velocity[0]))
    print(f"{form:10s} mask {sp.type_mask}  v {sp.velocity.round(2)}  heading {heading:5.1f} deg")
ap = setpoints.trajectory_setpoint(setpoints.FORM_HEADING, Arc(), 0.0, rover, cfg)
assert ap.type_mask & protocol.IGNORE_ACC == protocol.IGNORE_ACC
assert ap.type_mask & protocol.IGNORE_POS
assert np.degrees(np.arctan2(ap.velocity[1], ap.velocity[0])) > 5      # it turns with the plan
stop = setpoints.trajectory_setpoint(setpoints.FORM_HEADING, Arc(), Arc().duration, rover, cfg)
print("at the end:", stop.type_mask, stop.velocity, "yaw", stop.yaw)
assert stop.type_mask == protocol.MASK_VEL_YAW and not stop.velocity.any()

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


wm = simrover.demo_map()                   # 10 m from start to goal, one cylinder in the way
port = free_port()
sim = simrover.SimRover(f"udpout:127.0.0.1:{port}", wm,
                        simrover.SimRoverConfig(autopilot="px4")).start()
client = mavlink.RoverClient(f"udpin:127.0.0.1:{port}", mavlink.ClientConfig(connect_timeout=5.0))
client.connect()
st = client.state()
print(f"{client.flavour} rover, system {client.target_system}, mode {client.mode}, "
      f"armed {client.armed}")
print(f"position {st.position} m (world), yaw {st.yaw:.2f} rad, speed {st.speed:.2f} m/s")
assert client.vehicle_type == protocol.TYPE_GROUND_ROVER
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
# `drive.drive` enters OFFBOARD (after streaming a stop for 1.2 s: PX4 refuses OFFBOARD
# without a stream), arms, replans every 0.3 s with (v_max, a_max) = (1.5, 6.0) — the
# paper's baseline — on the map seen by the lidar, stops inside the goal radius, and ends with
# the client's *stop sequence*: zero velocity until stopped, then HOLD, then disarm, each
# confirmed by the vehicle's heartbeat (`rep.stop`).

# %%
rep_fixed = drive.drive(client, wm.goal, fixed=(1.5, 6.0))
client.close()
sim.stop()
ref_fixed = episodes.rollout(env.ParamControlEnv(), episodes.FixedParamPolicy(1.5, 6.0),
                          options={"world_map": wm})
print(f"MAVLink {rep_fixed.travel_time:.2f} s, env {ref_fixed.time:.2f} s, "
      f"final error {rep_fixed.final_error:.2f} m")
print(rep_fixed.stop.describe())
assert rep_fixed.outcome == "goal" and rep_fixed.final_error <= 0.5
assert rep_fixed.stop.confirmed and not sim.armed and sim.mode == "hold"

# %% [markdown]
# ## 5. Drive with a policy
#
# `ugvlearn drive --policy RUN` (a run directory or its `policy.npz`) loads a SAC checkpoint,
# keeps its GRU state along the drive, and reads the run's `config.json` for the env it was
# trained in (`drive.load_run_env`: observation channels, probe, v_max levels).
# The policy shipped with the package is used when there is one (or set `UGVLEARN_POLICY` to a
# trained run); otherwise we deploy an *untrained*
# laptop-preset actor (random weights: it just picks some fixed-ish limits) — enough to show
# that the whole `--policy` path runs and behaves the same in both worlds.

# %%
from ugvlearn import demo, sac, sac_presets  # noqa: E402

trained = os.environ.get("UGVLEARN_POLICY") or demo.shipped_run()
if trained:
    print("deploying the trained policy in", trained)
    make_policy = lambda: drive.load_policy(trained)  # noqa: E731
    env_cfg = drive.load_run_env(trained)
else:
    agent = sac.SACAgent((2, 42, 42), [-1, -1], [1, 1],
                         sac_presets.small_conv_config(buffer_size=10, seed=3))
    make_policy = lambda: sac.EpisodePolicy(agent)  # noqa: E731
    env_cfg = drive.env_config_for(make_policy())
port = free_port()
sim = simrover.SimRover(f"udpout:127.0.0.1:{port}", wm).start()
with mavlink.RoverClient(f"udpin:127.0.0.1:{port}") as client:
    rep_pol = drive.drive(client, wm.goal, policy=make_policy(),
                      known=drive.FileMap.for_world(wm.grid, env_cfg.world, env_cfg.rover.radius),
                      config=drive.DriveConfig(env=env_cfg), print_fn=None)
sim.stop()
ref_pol = episodes.rollout(env.ParamControlEnv(env_cfg), make_policy(), options={"world_map": wm})
print(f"policy: MAVLink {rep_pol.travel_time:.2f} s, env {ref_pol.time:.2f} s, "
      f"mean v_max {np.nanmean(rep_pol.track[:, drive.TRACK_COLUMNS.index('v_max')]):.2f} m/s")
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
# ## 7. ArduPilot: what a real autopilot does with a setpoint
#
# `simrover --autopilot ardupilot` runs a model of ArduPilot Rover's GUIDED mode
# (`ugvlearn.guided`), built from ArduPilot's source and checked against its
# SITL: the desired speed ramps at `ATC_ACCEL_MAX` (1 m/s² by default), the speed loop overshoots a
# ramp, a heading + speed target is dropped after 3 s, HOLD cuts the throttle (the rover coasts),
# and a position target is driven to at `WP_SPEED`. Three ways to "stop" a rover that drives at 2
# m/s, in the model:

# %%
from ugvlearn import guided  # noqa: E402


def model_run(target, v0=2.0, seconds=6.0):
    ctl, body = guided.GuidedController(), simrover.sitl_rover_config(guided.SitlRover())
    ctl.desired_speed, ctl.throttle = v0, 0.05 * v0            # cruising at v0
    st, speeds = world.RoverState(p=np.zeros(2), yaw=0.0, v=v0), []
    for _ in range(int(seconds / 0.02)):
        steer, accel = ctl.command(target, st.p, st.yaw, st.v, 0.02)
        st = world.bicycle_step(st, steer, accel, body)
        speeds.append(st.v)
    return np.array(speeds)


t = np.arange(1, 301) * 0.02
runs = {"zero velocity (our stop)": model_run(guided.GuidedTarget("stop")),
        "HOLD mode (coasts)": model_run(guided.GuidedTarget("coast")),
        "position 1 m behind (the old stop)": model_run(guided.GuidedTarget("position",
                                                                        position=(-1.0, 0.0)))}
for name, v in runs.items():
    plt.plot(t, v, label=name)
    print(f"{name:36s} speed after 3 s: {v[149]:.2f} m/s, top {v.max():.2f} m/s")
plt.xlabel("s")
plt.ylabel("speed m/s")
plt.legend()
plt.show()
assert runs["zero velocity (our stop)"][149] < 0.2
assert runs["position 1 m behind (the old stop)"].max() > 2.5     # it speeds up

# %% [markdown]
# The client therefore stops with a zero velocity until the speed is below 0.1 m/s, and only
# then commands HOLD and disarm. It also reads the limits the autopilot imposes and plans
# within them: at 75 % of `ATC_ACCEL_MAX` (the autopilot's ramp is exactly the limit and its
# loop lags, so a plan at the limit arrives too fast), no faster than `WP_SPEED` and
# `--max-speed`, and slow enough to stop for an obstacle first seen at the edge of the 5 m
# sensing range. ArduPilot also sends no `OBSTACLE_DISTANCE`: give it the map (`--map`).
# Here is a drive over TCP, exactly as against ArduPilot SITL:

# %%
course = sim_maps.course_map(np.zeros(2), np.radians(95), np.radians(90), 10.0 if SMALL else 15.0,
                      seed=1)
workdir = tempfile.mkdtemp(prefix="ugvlearn-tutorial07-")     # files of this notebook
mapfile.save_map(os.path.join(workdir, "course.npz"), course)   # what `drive --map` reads
port = free_port()
with simrover.SimRover(f"tcpin:127.0.0.1:{port}", course,
                simrover.SimRoverConfig(autopilot="ardupilot")) as sim:
    with mavlink.RoverClient(f"tcp:127.0.0.1:{port}") as client:
        rep_ap = drive.drive(client, course.goal, fixed=(1.5, 6.0),
                         known=drive.FileMap(course.grid, 5.0, drive.DriveConfig().inflation),
                         print_fn=lambda line: None if line.startswith("t ") else print(line))
print(rep_ap.outcome, f"travel {rep_ap.travel_time:.1f} s,", rep_ap.stop.describe())
assert rep_ap.outcome == "goal" and rep_ap.stop.confirmed and rep_ap.final_error <= 0.5
xt = rep_ap.track[:, drive.TRACK_COLUMNS.index("cross_track")]
print(f"cross-track error to the plan: median {np.nanmedian(xt):.3f} m")
plt.imshow(course.grid.occupied, origin="lower", extent=course.grid.extent, cmap="Greys")
plt.plot(rep_ap.track[:, 1], rep_ap.track[:, 2], label="rover")
plt.plot(*course.goal, "r*", ms=12, label="goal")
plt.xlabel("x east (m)")
plt.ylabel("y north (m)")
plt.legend()
plt.show()

# %% [markdown]
# ## 8. The failsafe: what happens when the client dies
#
# We start a drive on an empty map and then close the client in the middle (as if the
# companion computer crashed). The setpoints stop; after `COM_OF_LOSS_T` = 1 s the PX4-style
# simrover switches to Hold and brakes. (The ArduPilot flavour stops after its 3 s GUIDED
# timeout, braking at `ATC_ACCEL_MAX`; run it with `autopilot="ardupilot"` below when not in
# small mode.)

# %%
empty = world.WorldMap(OccupancyGrid(np.zeros((120, 600), dtype=bool)), np.array([5.0, 6.0]),
                   np.array([55.0, 6.0]), 0.0, np.zeros((0, 6)))
flavours = ["px4"] if SMALL else ["px4", "ardupilot"]
for flavour in flavours:
    port = free_port()
    sim = simrover.SimRover(f"udpout:127.0.0.1:{port}", empty,
                            simrover.SimRoverConfig(autopilot=flavour))
    sim.start()
    client = mavlink.RoverClient(f"udpin:127.0.0.1:{port}").connect()
    client.start_offboard()
    client.arm()
    client.follow(setpoints.LineTrajectory((5.0, 6.0), (50.0, 6.0), speed=1.5, accel=1.5))
    while sim.world.state.v < 1.4:
        time.sleep(0.01)
    client.close()                                     # the "crash": no more setpoints
    t_crash, speeds = sim.now, []
    while sim.world.state.v > 0.05 and sim.now - t_crash < 8.0:
        speeds.append((sim.now - t_crash, sim.world.state.v))
        time.sleep(0.02)
    stop = sim.now - t_crash
    sim.stop()
    print(f"{flavour}: stopped {stop:.2f} s after the client died; last event: {sim.events[-1]}")
    limit = sim.config.offboard_loss_timeout if flavour == "px4" else sim.config.guided_timeout
    braking = 0.8 if flavour == "px4" else 1.5 / sim.config.ardupilot.ATC_ACCEL_MAX + 0.5
    assert limit - 0.1 <= stop <= limit + braking
    plt.plot(*np.array(speeds).T, label=flavour)
plt.xlabel("s since the client died")
plt.ylabel("speed m/s")
plt.legend()
plt.show()

# %% [markdown]
# ## 8b. The client's own stop, step by step
#
# When the client itself stops the rover (the goal, a fault, Ctrl-C), it runs the *stop sequence* of
# `ugvlearn.autopilot.mavlink.stop`: a plain object the I/O thread steps every 10 ms with what it
# has heard. Brake (a zero velocity) until the speed is below `stop_speed`, or for the braking time
# `v / decel + 1.5 s`; then command HOLD every 0.5 s until a heartbeat *after* that phase began
# shows it; then disarm the same way; give up at `stop_deadline`. We can step it by hand, with no
# vehicle at all:

# %%
from ugvlearn.autopilot.mavlink.stop import StopReport, StopSequence  # noqa: E402

cfg = mavlink.ClientConfig()
def seen(t, speed):                      # telemetry at time t: fresh, rover at the origin
    return protocol.VehicleState(t, np.zeros(2), np.array([speed, 0.0]), 0.0, 0.0, t)


# the rover slows at 1 m/s^2 from 2 m/s; its heartbeat (every step, 0.05 s old) shows HOLD
# from t = 2.7 s and disarmed from t = 3.2 s
seq = StopSequence.begin("demo", 0.0, seen(0.0, 2.0), 1.0, cfg)
commands = []
for t in np.arange(0.0, 4.0, 0.1).round(1):
    what = seq.advance(t, seen(t, max(2.0 - t, 0.0)), t - 0.05, t > 2.6, t > 3.1, True, cfg)
    if isinstance(what, StopReport):
        print(f"t {t:.1f} s: {what.describe()}")
        break
    if what is not None:
        print(f"t {t:.1f} s: command {what.upper()}")
        commands.append((float(t), what))
assert commands == [(2.0, "hold"), (2.5, "hold"), (3.0, "disarm")]  # stopped at t = 2 s
assert what.confirmed and what.stopped and math.isclose(what.seconds, 3.2)

# %% [markdown]
# ## 9. Driving ArduPilot Rover SITL end to end
#
# ArduPilot's software-in-the-loop build runs the real autopilot code against a simulated
# rover. Build it outside this repository as ArduPilot's SITL setup guide describes. **Its TCP
# ports listen on every interface** unless you change that: make them loopback-only before
# running it (the listen socket in `libraries/AP_HAL_SITL/UARTDriver.cpp` binds `INADDR_ANY`),
# or run it where no network can reach it. Then, from a scratch directory, start it with its
# rover defaults followed by ours (later files win), and drive:
#
# ```bash
# ardurover --model rover --defaults ROVER_PARM,UGVLEARN_PARM -I0      # TCP 5760
# ugvlearn drive --connect tcp:127.0.0.1:5760 --wait-ready 90 --goal=-10,12 --fixed 1.5,6
# ```
#
# where `ROVER_PARM` is ArduPilot's `Tools/autotest/default_params/rover.parm` and
# `UGVLEARN_PARM` is our `ugvlearn/data/ardupilot/ugvlearn.parm` (the vehicle the ardupilot
# policy was trained for: section 10).
#
# * **Wait for the EKF.** SITL starts its main loop only when a client connects to 5760; its
#   EKF has an origin ~20 s later and accepts arming ~30-60 s after boot. Before that,
#   arming is refused with ArduPilot's reason ("Arm: Accels inconsistent", ...), which the
#   client prints on one line (exit 4). `--wait-ready 90` waits and retries instead.
# * **Positions** are relative to the EKF origin (where the rover booted), x east / y north
#   in our frame. A map file is placed with `--map-offset DX,DY` (where its (0, 0) lies) or
#   `--map-at-rover` (its start where the rover stands); `--goal` is in the autopilot's frame.
# * **Read the record.** `--out DIR` writes `DIR/track.csv` (time, position, velocity, yaw,
#   yaw rate, the chosen and the planned v_max / a_max, the cross-track error, the commanded
#   speed and the clearance to the known map) and `DIR/drive.json` (how it ended).
# * **Exit status** (`drive.EXIT_CODES`): 0 stopped inside the goal radius, 1 not reached in
#   `--max-time`, 2 bad arguments, 3 no link, 4 arming or mode refused, 5 a fault stopped the
#   drive, 6 the stop was not confirmed, 7 a collision with the known map, 8 no plan from
#   here for `no_plan_timeout` s, 130 Ctrl-C, 143 SIGTERM, 129 SIGHUP.
#
# Parameters that matter (`ugvlearn.parm` values over rover.parm's): `WP_SPEED` 5 m/s (caps
# GUIDED speed), `ATC_ACCEL_MAX` 8 / `ATC_DECEL_MAX` 10 m/s² (the speed ramp, which the plans
# respect at 75 %; rover.parm's 1 and 0 = "as ATC_ACCEL_MAX"), `ATC_STR_ANG_P` 4 and
# `ATC_STR_ACC_MAX` 360 °/s² (how hard it turns to a heading), `CRUISE_SPEED` 5 /
# `CRUISE_THROTTLE` 25 % (the throttle feed-forward), `FS_GCS_ENABLE` 1 with `FS_GCS_TIMEOUT` 2
# s (hold if our client falls silent; rover.parm has it off). With `UGVLEARN_ARDUPILOT_SITL`
# set, `tests/test_ardupilot_sitl.py` drives it through the scenarios of
# `benchmarks/RESULTS.md`; the cell below drives a running SITL once.

# %%
sitl = os.environ.get("UGVLEARN_ARDUPILOT_SITL")
if sitl:
    client = mavlink.RoverClient(sitl,
                                 mavlink.ClientConfig(connect_timeout=20)).connect(ready_timeout=90)
    try:
        st = client.state()
        goal = st.position + 10.0 * np.array([np.cos(st.yaw + 1.57), np.sin(st.yaw + 1.57)])
        rep_sitl = drive.drive(client, goal, fixed=(1.5, 6.0),
                           config=drive.DriveConfig(ready_timeout=90), print_fn=None)
    finally:
        client.close()
    print("ArduPilot SITL:", rep_sitl.outcome, f"{rep_sitl.travel_time:.1f} s,",
          rep_sitl.stop.describe())
else:
    print("UGVLEARN_ARDUPILOT_SITL is not set: no SITL drive here")

# %% [markdown]
# ## 10. Sim-to-real, measured: the paper's Fig. 11 from recorded drives
#
# The paper's second claim (§V-D, Fig. 11) is that the policy drives the real vehicle as it
# drove in training: the same velocity and yaw-rate pattern along the same course. Here the
# "vehicle" is ArduPilot Rover SITL with `ugvlearn.parm`, and the training world is the env
# with `vehicle="ardupilot"` (tutorial 05, section 5), the world the shipped ArduPilot policy
# (`ugvlearn/data/ardupilot/run`) was trained in. `ugvlearn.autopilot.sim_to_real` lays out
# the paper's three courses (§V-C: one obstacle on 14 m, two on 15 m, two widely spaced) ahead
# of the rover, and reads *records*: a folder per drive with `drive.json`, `track.csv` and the
# course, as `ugvlearn drive --out` writes them. `benchmarks/sim_to_real.py` drove each course
# three times per mode on SITL and then the same course from the same start in the env; the
# records ship in `benchmarks/data/sim2real/`. The check: for the policy, the env's mean
# travel time within 10 % of SITL's, and the speed profiles over distance correlated >= 0.9.

# %%
import ugvlearn  # noqa: E402
from ugvlearn.autopilot import sim_to_real as s2r  # noqa: E402

recorded = os.path.join(os.path.dirname(os.path.dirname(ugvlearn.__file__)), "benchmarks",
                        "data", "sim2real")
records = s2r.read_records(recorded) if os.path.isdir(recorded) else []
print(f"{len(records)} recorded drives under {recorded}")
for row in s2r.criteria(records):
    print(f"{row['course']:>14}: env vs SITL time {row['env vs vehicle']:+.1%}, speed "
          f"correlation {row['speed correlation']:.3f}, policy {row['vs baseline']:.0%} "
          f"shorter than the baseline")
    assert abs(row["env vs vehicle"]) <= 0.10 and row["speed correlation"] >= 0.9
if records:
    s2r.plot_sim_to_real(records)
    plt.show()

# %% [markdown]
# The env's half of that comparison is cheap to redo here: drive the first recorded SITL run
# of the one-obstacle course again in the env, from the same start, with the shipped policy,
# and compare its speed profile with the SITL record's. The env is deterministic, so the twin
# driven now is the recorded one to the last sample. One run may agree less than the mean
# over three (the check above): in this one a replan on SITL failed beside the obstacle, where
# the rover had come 0.3 m from it, and SITL's rover braked to 1 m/s; its twin in the env, which
# tracks its plans a few centimetres closer, drove on.

# %%
from ugvlearn.autopilot.drive.policy import load_policy, load_run_env  # noqa: E402

ardupilot_run = demo.shipped_run("ardupilot")
sitl_runs = s2r.group(records, world="sitl", course="one obstacle", mode="policy")
if ardupilot_run and sitl_runs:
    real = sitl_runs[0]
    twin_root = os.path.join(workdir, "twin")
    twin_dir = s2r.record_dir(twin_root, "env", "one obstacle", "policy", 0)
    s2r.env_record(twin_dir, load_run_env(ardupilot_run), real.world_map,
                   load_policy(ardupilot_run))
    twin = s2r.read_records(twin_root)[0]
    corr = s2r.correlation(real, twin)
    print(f"SITL {real.travel_time:.2f} s, env now {twin.travel_time:.2f} s, speed "
          f"correlation {corr:.3f}")
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for rec, label in ((real, "ArduPilot SITL (recorded)"), (twin, "env (driven now)")):
        ax.plot(*s2r.profile(rec, "speed"), label=label)
    ax.set(xlabel="along the course (m)", ylabel="speed (m/s)",
           title="the policy on the one-obstacle course")
    ax.legend()
    plt.show()
    recorded, = s2r.group(records, world="env", course="one obstacle", mode="policy", run=0)
    assert np.array_equal(twin.track, recorded.track, equal_nan=True)   # the recorded twin
    assert twin.reached and real.meta["statuses"].get("failed", 0) >= 1

# %% [markdown]
# ## 11. What changes on a real rover
#
# **PX4 parameters** (the paper's Table 1, legacy `rover_pos_control`): `GND_L1_PERIOD 1.0`,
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
# * Client side: telemetry older than 0.5 s, a lost heartbeat or TCP link → a clear error and the
#   stop sequence (zero velocity until stopped, HOLD, disarm, retried until confirmed or
#   `--stop-deadline`); a geofence and a speed clamp on every setpoint; Ctrl-C, `kill` and a closed
#   terminal → the same (`ugvlearn.autopilot.drive.signals`: heard even where the shell ignored
#   SIGINT).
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
#   aimed 0.6 s ahead on the plan, because it refuses acceleration and lets a position override
#   a velocity; a stop is a zero velocity, never a position.
# * The autopilot's limits (`WP_SPEED`, `ATC_ACCEL_MAX`) are read and planned within.
# * Travel time and speed profile through MAVLink match the direct simulation (within a few
#   per cent, correlation ≈ 0.99 here).
# * Safety is layered: client watchdog, then the vehicle's own failsafes.
#
# ## What you should now be able to do
#
# * compute an autopilot's mode number from its MAVLink fields by hand (exercise 1);
# * explain how a plan becomes setpoints: the speed lead and the heading's aim point
#   (exercises 2 and 3);
# * say what the stop sequence does when the telemetry stops (exercise 4);
# * read what the autopilot refuses and what its failsafe does (exercises 5 and 6).
#
# ## Exercises
#
# Answers, each checked, are in `tutorials/solutions/07_mavlink.py`.
#
# 1. What is PX4's `HEARTBEAT.custom_mode` for AUTO.LOITER (main 4, sub 3)? Compute it by
#    hand, then check with `MP.px4_custom_mode`.
# 2. Set `ClientConfig(velocity_lead=0.0)`: how much slower is the trajectory-form speed than
#    before in the first second of a plan that ramps at 1 m/s², and why does the rover then
#    lag the env's?
# 3. Give the heading form `ClientConfig(aim_time=0.1, aim_distance=0.1)` on section 2's arc:
#    which heading does it command, and what would the rover do with a goal at 90°?
# 4. Freeze the telemetry at the start of a stop (step a `StopSequence` with a stale state):
#    when is HOLD first commanded with the default `stop_deadline`, and why not at once?
# 5. Drive the ArduPilot flavour with a PX4-style mask (3072) and read the STATUSTEXT.
# 6. Give the simrover `SimRoverConfig(offboard_loss_action="disarm")` and repeat section 8
#    for PX4: what is the vehicle's state once it has stopped?
