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
# # 07 — Driving a rover over MAVLink: solutions to the exercises
#
# Each answer rebuilds what it needs and checks itself.

# %%
import math
import socket
import time

import numpy as np

from ugvlearn import world
from ugvlearn.autopilot.mavlink import client as mavlink
from ugvlearn.autopilot.mavlink import protocol, setpoints, stop
from ugvlearn.autopilot.simrover import vehicle as simrover
from ugvlearn.grid import OccupancyGrid


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# %% [markdown]
# ## 1. PX4's custom_mode for AUTO.LOITER
#
# PX4 packs its mode into `custom_mode` as `main << 16 | sub << 24`: main 4 (AUTO) gives
# 4 · 65536 = 262144, sub 3 (LOITER) gives 3 · 16777216 = 50331648; together 50593792. This is
# the number the client waits for in the heartbeat after commanding "hold".

# %%
by_hand = 4 * 65536 + 3 * 16777216
print("AUTO.LOITER custom_mode =", by_hand)
assert by_hand == 50593792 == protocol.px4_custom_mode(4, 3)
assert by_hand == protocol.custom_mode_for(protocol.AUTOPILOT_PX4, "hold")

# %% [markdown]
# ## 2. No velocity lead
#
# In the trajectory form the speed sent is the plan's speed `velocity_lead` s ahead. During a
# 1 m/s² ramp that is `a · lead` = 0.33 m/s more than the speed "now"; without the lead the
# rover's speed loop, which has no acceleration input, only starts to accelerate once the
# plan already goes faster, and lags the env, whose tracker reads its speed setpoint the same
# 0.33 s ahead (`world.ControllerConfig.speed_lookahead`).

# %%
ramp = setpoints.LineTrajectory((0.0, 0.0), (20.0, 0.0), speed=3.0, accel=1.0)
rover = protocol.VehicleState(0.0, np.zeros(2), np.zeros(2), 0.0, 0.0, 0.0)
lead, none = mavlink.ClientConfig(), mavlink.ClientConfig(velocity_lead=0.0)
for t in (0.2, 0.5, 0.9):
    fast = np.hypot(*setpoints.trajectory_setpoint(setpoints.FORM_TRAJECTORY, ramp, t, rover,
                                                   lead).velocity)
    slow = np.hypot(*setpoints.trajectory_setpoint(setpoints.FORM_TRAJECTORY, ramp, t, rover,
                                                   none).velocity)
    print(f"t {t} s: {fast:.2f} m/s with the lead, {slow:.2f} m/s without")
    assert math.isclose(fast - slow, 1.0 * lead.velocity_lead)
assert lead.velocity_lead == world.ControllerConfig().speed_lookahead


# %% [markdown]
# ## 3. Aiming almost at the rover
#
# With `aim_time = aim_distance = 0.1` the aim point is 0.2 m ahead on the arc (0.1 s at 2 m/s),
# so the heading is almost the plan's direction at the rover: about 1° of turn instead of about
# 7° (the default aims 0.6 s, 1.2 m, ahead: the chord of an arc of 1.2 m on a radius of 5 m
# turns by half its angle, 0.12 rad). Since
# every replan starts at the rover's pose, that direction is where the rover already points:
# a goal at 90° would be circled, never reached (issue 18).

# %%
Arc = setpoints.ArcTrajectory    # a quarter circle of radius 5 m from (0, 0) heading east, 2 m/s


moving = protocol.VehicleState(0.0, np.zeros(2), np.array([2.0, 0.0]), 0.0, 0.0, 0.0)
headings = {}
for name, cfg in (("default", mavlink.ClientConfig()),
                  ("short", mavlink.ClientConfig(aim_time=0.1, aim_distance=0.1))):
    v = setpoints.trajectory_setpoint(setpoints.FORM_HEADING, Arc(), 0.0, moving, cfg).velocity
    headings[name] = math.degrees(math.atan2(v[1], v[0]))
    print(f"{name}: heading {headings[name]:.1f} deg")
configs = {"default": mavlink.ClientConfig(),
           "short": mavlink.ClientConfig(aim_time=0.1, aim_distance=0.1)}
for name, cfg in configs.items():             # the chord to the point aim_time * 2 m/s ahead
    assert math.isclose(headings[name], math.degrees(cfg.aim_time * 2.0 / 5.0 / 2)), name
assert headings["short"] < 1.5 < 5 < headings["default"]

# %% [markdown]
# ## 4. A stop with frozen telemetry
#
# Without fresh telemetry the sequence cannot tell whether the rover has stopped, and a
# vehicle whose telemetry is frozen may be frozen itself: commands would wait in its socket
# and a HOLD processed on waking would let it coast. So it keeps streaming the zero velocity
# and commands HOLD only at `blind_after = max(braking time, stop_deadline / 2)`: 7.5 s with
# the default 15 s deadline.

# %%
cfg = mavlink.ClientConfig()
frozen = protocol.VehicleState(0.0, np.zeros(2), np.array([2.0, 0.0]), 0.0, 0.0, 0.0)
seq = stop.StopSequence.begin("frozen", 0.0, frozen, 1.0, cfg)
first = next(t for t in np.arange(0.0, 10.0, 0.01).round(2)
             if seq.advance(t, frozen, t, False, False, True, cfg) == "hold")
print(f"HOLD first commanded at t = {first:.2f} s; stopped = {seq.stopped}")
assert first == seq.blind_after == 0.5 * cfg.stop_deadline and seq.stopped is None

# %% [markdown]
# ## 5. A PX4-style mask sent to ArduPilot
#
# ArduPilot refuses any SET_POSITION_TARGET_LOCAL_NED that does not ignore the acceleration
# and says so: "set ACC_IGNORE in mask". The rover does not move.

# %%
open_map = world.WorldMap(OccupancyGrid(np.zeros((120, 600), dtype=bool)), np.array([5.0, 6.0]),
                      np.array([55.0, 6.0]), 0.0, np.zeros((0, 6)))
port = free_port()
with simrover.SimRover(f"udpout:127.0.0.1:{port}", open_map,
                       simrover.SimRoverConfig(autopilot="ardupilot")):
    client = mavlink.RoverClient(f"udpin:127.0.0.1:{port}",
                                 mavlink.ClientConfig(connect_timeout=5.0))
    with client:
        client.set_mode("guided")
        client.arm()
        n, e = protocol.world_to_ned(client.state().position + [1.0, 0.0])
        for _ in range(5):
            client.link.conn.mav.set_position_target_local_ned_send(
                0, 1, 1, protocol.FRAME_LOCAL_NED, protocol.MASK_POS_VEL_ACC, n, e, 0, 0, 1.0, 0,
                0, 0.5, 0, 0, 0)
            time.sleep(0.05)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not any(
                "ACC_IGNORE" in text for _, _, text in client.statustext):
            time.sleep(0.02)
        said = [text for _, _, text in client.statustext]
        print("the vehicle says:", said[-1])
        assert "set ACC_IGNORE in mask" in said
        assert client.state().speed == 0.0
        client.stop_and_disarm()

# %% [markdown]
# ## 6. PX4's offboard-loss failsafe set to Disarm
#
# With `COM_OBL_RC_ACT = 7` the simrover disarms (and switches to Hold) once the setpoints
# have stopped for `COM_OF_LOSS_T` = 1 s: it ends disarmed, not just holding.

# %%
port = free_port()
sim = simrover.SimRover(f"udpout:127.0.0.1:{port}", open_map,
                 simrover.SimRoverConfig(autopilot="px4", offboard_loss_action="disarm")).start()
client = mavlink.RoverClient(f"udpin:127.0.0.1:{port}").connect()
client.start_offboard()
client.arm()
client.follow(setpoints.LineTrajectory((5.0, 6.0), (50.0, 6.0), speed=1.5, accel=1.5))
while sim.world.state.v < 1.4:
    time.sleep(0.01)
client.close()                                          # the client dies
t_crash = sim.now
while sim.world.state.v > 0.05 and sim.now - t_crash < 8.0:
    time.sleep(0.02)
sim.stop()
print(f"stopped {sim.now - t_crash:.2f} s after; armed {sim.armed}, mode {sim.mode}; "
      f"last event: {sim.events[-1][1]}")
assert not sim.armed and sim.mode == "hold"
assert any("offboard lost, disarm" in e for _, e in sim.events)
