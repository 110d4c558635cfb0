"""Tests for ugvlearn.autopilot.mavlink.client (and its mavlink_* companions),
ugvlearn.autopilot.simrover.vehicle and ugvlearn.autopilot.drive.loop.

Every socket is a real UDP socket on 127.0.0.1; every wait has a deadline; simulated rovers
run in daemon threads (or subprocesses) and stop by themselves.
"""

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from rover_helpers import course, ignore_sigint

from ugvlearn import world
from ugvlearn.autopilot import mapfile
from ugvlearn.autopilot.drive import loop as drive
from ugvlearn.autopilot.mavlink import client as mavlink
from ugvlearn.autopilot.mavlink import params as mavlink_params
from ugvlearn.autopilot.mavlink import protocol, setpoints, stop
from ugvlearn.autopilot.mavlink.link import load_signing_key
from ugvlearn.autopilot.simrover import vehicle as simrover
from ugvlearn.grid import OccupancyGrid


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_map(width=60.0, height=12.0, start=(5.0, 6.0)) -> world.WorldMap:
    """An obstacle-free map, start heading east."""
    occ = np.zeros((int(height * 10), int(width * 10)), dtype=bool)
    return world.WorldMap(OccupancyGrid(occ), np.array(start), np.array([width - 5, start[1]]),
                      0.0, np.zeros((0, 6)))


@contextlib.contextmanager
def sim_and_client(autopilot="px4", world_map=None, sim_config=None, client_config=None,
                   key=None, client_key="same"):
    port = free_port()
    cfg = sim_config or simrover.SimRoverConfig(autopilot=autopilot)
    sim = simrover.SimRover(f"udpout:127.0.0.1:{port}", world_map or simrover.demo_map(), cfg,
                     signing_key=key).start()
    ck = key if client_key == "same" else client_key
    client = mavlink.RoverClient(f"udpin:127.0.0.1:{port}",
                           client_config or mavlink.ClientConfig(connect_timeout=5.0),
                           signing_key=ck)
    try:
        yield sim, client
    finally:
        client.close()
        sim.stop()


def wait_until(pred, timeout, step=0.01):
    """Poll ``pred`` until true (returns the elapsed seconds) or raise after ``timeout``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return time.monotonic() - t0
        time.sleep(step)
    raise AssertionError(f"condition not met within {timeout} s")


# ------------------------------------------------------------------------------ pure parts
def test_frames_are_one_consistent_conversion():
    xy = np.array([[3.0, -2.0], [0.5, 7.0]])                  # world: east, north
    ne = protocol.world_to_ned(xy)
    assert np.allclose(ne, [[-2.0, 3.0], [7.0, 0.5]])         # NED: north, east
    assert np.allclose(protocol.ned_to_world(ne), xy)
    # yaw: east in the world (0) is 90 deg in NED; north (pi/2) is 0; west is 270 = -90
    assert math.isclose(protocol.world_yaw_to_ned(0.0), math.pi / 2)
    assert math.isclose(protocol.world_yaw_to_ned(math.pi / 2), 0.0, abs_tol=1e-12)
    assert math.isclose(protocol.world_yaw_to_ned(math.pi), -math.pi / 2)
    for yaw in np.linspace(-3.1, 3.1, 13):
        assert math.isclose(protocol.ned_yaw_to_world(protocol.world_yaw_to_ned(yaw)), yaw,
                            abs_tol=1e-12)


def test_masks_and_mode_numbers_match_the_mavlink_spec():
    assert (protocol.MASK_POS, protocol.MASK_POS_VEL, protocol.MASK_POS_VEL_ACC, protocol.MASK_VEL,
            protocol.MASK_VEL_YAW) == (
        3576, 3520, 3072, 3527, 2503)
    assert protocol.custom_mode_for(protocol.AUTOPILOT_PX4, "offboard") == 393216
    assert protocol.custom_mode_for(protocol.AUTOPILOT_ARDUPILOT, "guided") == 15
    assert protocol.mode_name(protocol.AUTOPILOT_PX4, 393216) == "offboard"


Arc = setpoints.ArcTrajectory    # a quarter circle of radius 5 m from (0, 0) heading east, 2 m/s


def test_arc_trajectory_velocity_is_the_derivative_of_its_position():
    arc = setpoints.ArcTrajectory()
    t = np.linspace(0.0, arc.duration, 7)
    h = 1e-6
    fd = (arc.position(t + h) - arc.position(t - h)) / (2 * h)
    np.testing.assert_allclose(arc.velocity(t), fd, atol=1e-6)
    np.testing.assert_allclose(arc.position(arc.duration), [5.0, 5.0], atol=1e-12)


def rover_at(p, yaw=0.0, speed=0.0):
    return protocol.VehicleState(0.0, np.asarray(p, float), speed * np.array([math.cos(yaw),
                                                                        math.sin(yaw)]),
                          yaw, 0.0, 0.0)


H, T = setpoints.FORM_HEADING, setpoints.FORM_TRAJECTORY


def test_setpoint_form_per_autopilot():
    traj = setpoints.LineTrajectory((0.0, 0.0), (10.0, 0.0), speed=2.0, accel=1.0)
    cfg = mavlink.ClientConfig()
    lead = cfg.velocity_lead                    # speed read lead s ahead, position at t
    px4 = setpoints.trajectory_setpoint(T, traj, 1.0, rover_at([0.5, 0.0], 0.0, 1.0), cfg)
    assert px4.type_mask == 3072 and np.allclose(px4.position, [0.5, 0])
    assert np.allclose(px4.velocity, [1.0 + lead, 0]) and np.allclose(px4.acceleration, [1, 0])
    ap = setpoints.trajectory_setpoint(H, traj, 1.0, rover_at([0.5, 0.3], 0, 0.8), cfg)
    assert ap.type_mask == protocol.MASK_VEL                               # heading + speed target
    speed = 1.0 + lead + cfg.speed_gain * (1.0 - 0.8)               # lead + speed feedback
    assert math.isclose(np.hypot(*ap.velocity), speed)
    aim = setpoints.aim_point(traj, 1.0, np.array([0.5, 0.3]), cfg)
    assert np.allclose(aim, traj.position(1.0 + cfg.aim_time))      # 1 s ahead on the plan
    assert np.allclose(ap.velocity / speed, (aim - [0.5, 0.3]) / np.hypot(*(aim - [0.5, 0.3])))
    for t, rover in ((99.0, rover_at([10.0, 0.0], 0.2)), (9.9, rover_at([10.4, 0.0], 0.2))):
        end = setpoints.trajectory_setpoint(H, traj, t, rover, cfg)
        assert end.type_mask == protocol.MASK_VEL_YAW and not end.velocity.any()   # a stop, not a
        assert end.yaw == 0.2                                               # position


def test_ardupilot_heading_aims_ahead_not_along_the_plan_now():
    """Issue 18: a replan starts at the rover's pose, so the plan's direction "now" is where
    the rover already points: a plan turning left must turn the commanded heading left."""
    cfg = mavlink.ClientConfig()
    sp = setpoints.trajectory_setpoint(H, Arc(), 0.0, rover_at([0, 0], 0, 2.0), cfg)
    heading = math.degrees(math.atan2(sp.velocity[1], sp.velocity[0]))
    chord = 2.0 * cfg.aim_time / 5.0 / 2     # to the point aim_time s (2 m/s) ahead on r = 5 m
    assert math.isclose(heading, math.degrees(chord))
    sp = setpoints.trajectory_setpoint(T, Arc(), 0.0, rover_at([0, 0], 0, 2.0), cfg)
    assert abs(sp.velocity[1]) < 1e-9           # PX4 gets the plan itself (position + v)


def test_speed_clamp_and_geofence_on_every_setpoint():
    cfg = mavlink.ClientConfig(max_speed=2.0, geofence=(0.0, 10.0, 0.0, 5.0))
    fast = setpoints.Setpoint(3072, np.array([5.0, 2.0]), np.array([3.0, 4.0]))
    sp = setpoints.apply_limits(fast, cfg)
    assert math.isclose(np.hypot(*sp.velocity), 2.0) and np.allclose(sp.position, [5, 2])
    outside = setpoints.Setpoint(3072, np.array([12.0, 2.0]), np.array([1.0, 0.0]),
                                 np.array([1.0, 0.0]))
    out = setpoints.apply_limits(outside, cfg)
    assert np.allclose(out.position, [10, 2]) and not out.velocity.any()
    assert setpoints.inside_fence([5, 2], cfg.geofence)
    assert not setpoints.inside_fence([5, 6], cfg.geofence)
    heading_only = setpoints.Setpoint(protocol.MASK_VEL, np.array([12.0, 2.0]),
                                      np.array([0.0, 1.0]))
    vel = setpoints.apply_limits(heading_only, cfg)   # ArduPilot: a stop that keeps the heading
    assert vel.type_mask == protocol.MASK_VEL_YAW and math.isclose(vel.yaw, math.pi / 2)


def test_watchdog_names_the_first_fault_in_order():
    cfg = mavlink.ClientConfig(geofence=(0.0, 4.0, 0.0, 10.0))
    st = protocol.VehicleState(10.0, np.array([5.0, 5.0]), np.zeros(2), 0.0, 0.0, 10.0)  # x > 4
    assert stop.watchdog_fault(10.1, st, 10.0, "closed", cfg) == "link lost: closed"
    assert stop.watchdog_fault(13.5, st, 10.0, None, cfg).startswith("vehicle HEARTBEAT lost")
    assert "LOCAL_POSITION_NED is 0.60 s old" in stop.watchdog_fault(10.6, st, 10.5, None, cfg)
    late = protocol.VehicleState(10.5, st.position, st.velocity, 0.0, 0.0, 10.0)
    assert "ATTITUDE is 0.60 s old" in stop.watchdog_fault(10.6, late, 10.5, None, cfg)
    assert stop.watchdog_fault(10.1, st, 10.0, None, cfg).startswith("geofence")
    assert stop.watchdog_fault(10.1, st, 10.0, None, mavlink.ClientConfig()) is None


def test_stop_sequence_step_by_step():
    """Brake until stopped, then HOLD every 0.5 s until a later heartbeat shows it, then
    disarm likewise; blind (stale telemetry) it sends nothing until ``blind_after``."""
    cfg = mavlink.ClientConfig(stop_deadline=10.0)
    def at(t, speed, age=0.0):
        return protocol.VehicleState(t - age, np.zeros(2), np.array([speed, 0.0]), 0.0, 0.0,
                                     t - age)
    seq = stop.StopSequence.begin("test", 0.0, at(0.0, 2.0), 1.0, cfg)
    assert (seq.brake_until, seq.blind_after) == (3.5, 5.0)      # 2 m/s at 1 m/s^2 + 1.5 s
    assert seq.advance(1.0, at(1.0, 1.0), 0.9, False, False, True, cfg) is None   # braking
    assert seq.advance(2.0, at(2.0, 0.05), 1.9, False, False, True, cfg) == "hold"
    assert seq.stopped and seq.phase == "hold"
    assert seq.advance(2.2, at(2.2, 0.0), 2.1, False, False, True, cfg) is None   # not due
    assert seq.advance(2.5, at(2.5, 0.0), 2.1, False, False, True, cfg) == "hold"  # again
    assert seq.advance(2.6, at(2.6, 0.0), 2.55, True, False, True, cfg) is None
    assert seq.phase == "disarm" and seq.hold
    assert seq.advance(3.0, at(3.0, 0.0), 2.55, True, False, True, cfg) == "disarm"
    report = seq.advance(3.2, at(3.2, 0.0), 3.1, True, True, True, cfg)
    assert report.confirmed and report.stopped and math.isclose(report.seconds, 3.2)
    blind = stop.StopSequence.begin("stale", 0.0, at(0.0, 2.0), 1.0, cfg)
    assert blind.advance(4.9, at(4.9, 0.0, age=4.9), 4.8, False, False, True, cfg) is None
    assert blind.advance(5.0, at(5.0, 0.0, age=5.0), 4.8, False, False, True, cfg) == "hold"
    assert blind.stopped is None                          # no telemetry to tell
    assert blind.advance(5.5, None, 5.4, False, False, False, cfg) is None   # link down
    late = blind.advance(10.1, None, 10.0, False, False, True, cfg)
    assert not late.confirmed and "HOLD and disarm NOT confirmed" in late.describe()


def test_px4_sends_integer_parameters_bytewise():
    from types import SimpleNamespace

    field_value, ptype = mavlink_params.encode_param(7, protocol.AUTOPILOT_PX4)
    assert ptype == protocol.mavlink.MAV_PARAM_TYPE_INT32 and field_value != 7.0   # the int's bytes
    msg = SimpleNamespace(param_value=field_value, param_type=ptype)
    assert mavlink_params.param_value(msg, protocol.AUTOPILOT_PX4) == 7.0
    ardupilot = protocol.AUTOPILOT_ARDUPILOT
    assert mavlink_params.param_value(msg, ardupilot) == field_value     # a plain float
    assert mavlink_params.encode_param(7, protocol.AUTOPILOT_ARDUPILOT) == (7.0, ptype)
    real32 = protocol.mavlink.MAV_PARAM_TYPE_REAL32
    assert mavlink_params.encode_param(0.5, protocol.AUTOPILOT_PX4) == (0.5, real32)
    lim = mavlink_params.read_limits({"WP_SPEED": 2.0, "ATC_ACCEL_MAX": 0.5,
                                      "ATC_DECEL_MAX": 0.0}.get, protocol.AUTOPILOT_ARDUPILOT)
    assert (lim.speed, lim.accel, lim.decel, lim.turn_rate) == (2.0, 0.5, 0.5, None)


def test_ardupilot_rules_in_the_simulated_vehicle():
    mav = protocol.mavlink.MAVLink(None)
    def msg(mask):
        return mav.set_position_target_local_ned_encode(0, 1, 1, 1, mask, 1, 2, 0, 0.5, 0, 0,
                                                        0, 0, 0, 0, 0)
    refused = simrover.interpret(msg(3072), protocol.AUTOPILOT_ARDUPILOT, 0.0)
    assert refused == (None, "set ACC_IGNORE in mask")
    tgt, _ = simrover.interpret(msg(3520), protocol.AUTOPILOT_ARDUPILOT, 0.0)
    assert tgt.kind == "position"                                   # position overrides v
    tgt, _ = simrover.interpret(msg(3072), protocol.AUTOPILOT_PX4, 0.0)
    assert tgt.kind == "track" and np.allclose(tgt.position, [2, 1])  # NED (1, 2) -> world


def test_lidar_and_obstacle_distance_round_trip():
    wm = simrover.demo_map()  # cylinder radius 0.5 at (10, 6.4); rover looks east
    p, yaw = np.array([7.0, 6.4]), 0.0
    d = simrover.lidar_scan(wm.grid, p, yaw, 5.0)
    assert d.shape == (72,)
    assert abs(d[0] - 2.5) < 0.1                                     # straight ahead
    assert np.isinf(d[36])                                           # behind: free to x = 2
    cm = simrover.obstacle_distance_cm(d, 10, 500)
    mav = protocol.mavlink.MAVLink(None)
    m = mav.obstacle_distance_encode(0, 0, cm, 5, 10, 500, 5.0, 0.0, 12)
    scan = protocol.parse_obstacle_distance(m, 0.0)
    hits = scan.hits_world(p, yaw)
    assert len(hits) > 0 and wm.grid.inflate(0.1).is_occupied(hits).all()


def test_map_file_round_trip(tmp_path):
    wm = world.map_from_seed(3, 20, world.MapConfig(width=20, height=20, goal_distance=(8, 10)))
    mapfile.save_map(tmp_path / "m.npz", wm)
    back = simrover.map_from_arg(str(tmp_path / "m.npz"))
    assert np.array_equal(back.grid.occupied, wm.grid.occupied)
    assert np.allclose(back.goal, wm.goal) and back.start_yaw == wm.start_yaw


def test_simrover_refuses_non_loopback():
    with pytest.raises(ValueError, match="loopback"):
        simrover.SimRover("udpout:192.0.2.1:14550")


# ------------------------------------------------------------------------------ end to end
@pytest.mark.parametrize("autopilot,map_source", [("px4", "scan"), ("ardupilot", "file")])
def test_drive_ten_metres_around_an_obstacle(autopilot, map_source, tmp_path):
    wm = simrover.demo_map()
    with sim_and_client(autopilot, wm) as (sim, client):
        t0 = time.monotonic()
        client.connect()
        assert client.flavour == autopilot and client.vehicle_type == 10
        known = drive.FileMap(wm.grid, 5.0, 0.25) if map_source == "file" else None
        rep = drive.drive(client, wm.goal, fixed=(1.5, 6.0), known=known,
                      config=drive.DriveConfig(max_time=40.0), out_dir=tmp_path / "t",
                      print_fn=None)
        wall = time.monotonic() - t0
        print(f"{autopilot}: travel {rep.travel_time:.2f} s, error {rep.final_error:.3f} m, "
              f"wall {wall:.1f} s")
        assert rep.outcome == "goal" and rep.final_error <= 0.5
        assert np.hypot(*(sim.world.state.p - wm.goal)) <= 0.5       # the vehicle agrees
        assert not sim.armed and sim.mode == "hold" and sim.world.state.v < 0.05
        assert sim.collisions == 0
        ys = rep.track[:, 2]
        assert ys.min() < 5.65               # went round south of the inflated cylinder (5.65)
        clear = [sim.world.clearance(p) for p in rep.track[:, 1:3]]
        assert min(clear) > 0.25
        assert rep.travel_time < 15.0
        rate = sim.setpoints_received / (rep.track[-1, 0] + 1.0)     # + 1 s of hold streaming
        assert rate >= 10.0                                          # the floor
        assert sim.rates[protocol.MSG_LOCAL_POSITION_NED] == 20.0           # interval honoured
        assert not any("ACC_IGNORE" in e for _, e in sim.events)
        header = (tmp_path / "t" / "track.csv").read_text().splitlines()[0]
        assert header == ",".join(drive.TRACK_COLUMNS)


def test_a_rover_that_overshot_the_goal_comes_back_at_the_return_speed(tmp_path):
    """On SITL at 8 / 10 m/s^2 a rover that overshot the goal came back at the policy's 4.4
    m/s and overshot again, four times in 16 s. Here a fixed 4.5 m/s from standstill 1.2 m
    before the goal, with a goal radius of 0.2 m, overshoots (the plan peaks near 2.7 m/s and
    the rover lags it); every plan made after the rover first entered the radius is at
    ``DriveConfig.return_speed`` (1.5 m/s), and it comes back and stops inside."""
    from ugvlearn.env import ugvlearn_autopilot

    wm = course(distance=1.2, density=0.0)
    cfg = simrover.SimRoverConfig(autopilot="ardupilot", ardupilot=ugvlearn_autopilot())
    with sim_and_client("ardupilot", wm, sim_config=cfg) as (sim, client):
        client.connect()
        rep = drive.drive(client, wm.goal, fixed=(4.5, 6.0),
                          known=drive.FileMap(wm.grid, 5.0, 0.25),
                          config=drive.DriveConfig(max_time=40.0, goal_radius=0.2),
                          print_fn=None)
        assert rep.outcome == "goal" and rep.final_error <= 0.2
        assert np.hypot(*(sim.world.state.p - wm.goal)) <= 0.25
    d = np.hypot(*(rep.track[:, 1:3] - wm.goal).T)
    first = np.argmax(d <= 0.2)
    assert d[first:].max() > 0.2                                    # it did overshoot
    chosen = rep.track[:, drive.TRACK_COLUMNS.index("v_max")]
    assert np.nanmax(chosen[:first]) == 4.5
    later = chosen[first:][np.isfinite(chosen[first:])]
    assert 1.5 in later and set(later) <= {4.5, 1.5} and later[-1] == 1.5


def test_cli_functions_drive_a_subprocess_simrover(tmp_path):
    """``simrover.run`` in a subprocess (listening), ``drive.run`` here (udpout)."""
    port = free_port()
    mapfile.save_map(tmp_path / "demo.npz", simrover.demo_map())
    sim = subprocess.Popen([sys.executable, "-m", "ugvlearn", "simrover", "--listen",
                            f"127.0.0.1:{port}", "--autopilot", "ardupilot", "--map",
                            str(tmp_path / "demo.npz"), "--duration", "40"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        import argparse
        p = argparse.ArgumentParser()
        drive.add_arguments(p)
        args = p.parse_args(["--connect", f"udpout:127.0.0.1:{port}", "--map",
                             str(tmp_path / "demo.npz"), "--fixed", "1.5,6",
                             "--out", str(tmp_path / "track"), "--max-time", "30"])
        assert drive.run(args) == 0
        track = drive.read_track(tmp_path / "track" / "track.csv")
        record = json.loads((tmp_path / "track" / "drive.json").read_text())
        assert record["outcome"] == "goal" and record["exit_status"] == 0
        assert record["autopilot"] == "ardupilot" and record["fixed"] == [1.5, 6.0]
        assert np.hypot(track[-1, 1] - 15.0, track[-1, 2] - 6.0) <= 0.5
    finally:
        sim.terminate()
        sim.wait(timeout=10)


# ---------------------------------------------------------------------------------- faults
CLIENT_SCRIPT = textwrap.dedent("""
    import sys, time
    from ugvlearn.autopilot.mavlink import client as mavlink, setpoints
    c = mavlink.RoverClient(sys.argv[1], mavlink.ClientConfig(connect_timeout=10)).connect()
    c.start_offboard()
    c.arm()
    p = c.state().position
    c.follow(setpoints.LineTrajectory(tuple(p), (p[0] + 40.0, p[1]), speed=1.5, accel=1.5))
    print("driving", flush=True)
    time.sleep(60)
""")


@pytest.mark.parametrize("autopilot,limit", [("px4", 1.0), ("ardupilot", 3.0)])
def test_killed_client_rover_stops_within_failsafe_timeout(autopilot, limit):
    port = free_port()
    sim = simrover.SimRover(f"udpout:127.0.0.1:{port}", open_map(),
                     simrover.SimRoverConfig(autopilot=autopilot)).start()
    proc = subprocess.Popen([sys.executable, "-c", CLIENT_SCRIPT, f"udpin:127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: sim.world.state.v > 1.4, 20.0)
        os.kill(proc.pid, signal.SIGKILL)
        t_kill, sim_kill = time.monotonic(), sim.now
        wall = wait_until(lambda: sim.world.state.v < 0.05, limit + 3.0)
        stopped = sim.now - sim_kill                                 # on the vehicle's clock
        braking = (1.5 / sim.config.ardupilot.ATC_ACCEL_MAX + 0.5 if autopilot == "ardupilot"
                   else 1.5 / min(sim.world.rover.max_brake, sim.world.rover.mu * world.GRAVITY))
        print(f"{autopilot}: stopped {stopped:.2f} s (vehicle clock; wall {wall:.2f} s) after "
              f"the kill (timeout {limit} s, braking {braking:.2f} s)")
        assert limit - 0.1 <= stopped <= limit + braking + 0.4
        if autopilot == "px4":
            assert sim.mode == "hold"
            assert any("offboard lost" in e for _, e in sim.events)
        else:
            assert any("target not received last 3secs" in e for _, e in sim.events)
        assert time.monotonic() - t_kill < limit + 3.0
    finally:
        proc.kill()
        proc.wait(timeout=5)
        sim.stop()


@pytest.mark.parametrize("sig,started_ignoring", [(signal.SIGINT, False),
                                                  (signal.SIGINT, True),
                                                  (signal.SIGTERM, False)],
                         ids=["SIGINT", "SIGINT-started-ignored", "SIGTERM"])
def test_ctrl_c_stops_holds_and_disarms(tmp_path, sig, started_ignoring):
    """SIGINT to ``ugvlearn drive`` mid-drive: stop, HOLD, disarm, exit 130. Also when it was
    started with SIGINT ignored (on SITL, 2026-12-17: such a drive drove on to its goal), and for
    SIGTERM (exit 143)."""
    port = free_port()
    sim = simrover.SimRover(f"udpout:127.0.0.1:{port}", open_map()).start()
    proc = subprocess.Popen([sys.executable, "-m", "ugvlearn", "drive", "--connect",
                             f"udpin:127.0.0.1:{port}", "--goal", "55,6", "--fixed", "1.5,6",
                             "--out", str(tmp_path / "t")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=ignore_sigint if started_ignoring else None)
    try:
        wait_until(lambda: sim.world.state.v > 1.2, 20.0)
        proc.send_signal(sig)
        stopped = wait_until(lambda: sim.world.state.v < 0.05, 3.0)
        out, _ = proc.communicate(timeout=15)
        print(f"{sig.name}: rover stopped {stopped:.2f} s after the signal")
        assert proc.returncode == 128 + sig, out
        assert f"interrupted ({sig.name}): stopped, HOLD and disarm confirmed" in out
        assert not sim.armed and sim.mode == "hold"
        assert stopped < 1.0                                         # no failsafe needed
        assert (tmp_path / "t" / "track.csv").read_text().count("\n") > 10   # track written
    finally:
        proc.kill()
        proc.wait(timeout=5)
        sim.stop()


def test_speedup_runs_the_vehicle_clock_faster():
    port = free_port()
    sim = simrover.SimRover(f"udpout:127.0.0.1:{port}", open_map(),
                            simrover.SimRoverConfig(speedup=3.0))
    t0 = time.monotonic()
    sim.run(duration=1.0)
    wall = time.monotonic() - t0
    assert abs(sim.now - 3.0 * wall) < 0.3


def test_stale_telemetry_stops_the_rover_and_reports():
    with sim_and_client("px4", open_map()) as (sim, client):
        client.connect()
        client.start_offboard()
        client.arm()
        p = client.state().position
        client.follow(setpoints.LineTrajectory(tuple(p), (p[0] + 40, p[1]), 1.5, 1.5))
        wait_until(lambda: sim.world.state.v > 1.4, 10.0)
        sim.mute_telemetry = True
        t_mute = time.monotonic()
        latency = wait_until(lambda: client.fault is not None, 2.0)
        print(f"stale telemetry detected after {latency:.2f} s")
        assert "telemetry stale" in client.fault
        assert 0.45 <= latency <= 0.8
        wait_until(lambda: sim.world.state.v < 0.05, 2.0)           # the zero velocity stops it
        print(f"rover stopped {time.monotonic() - t_mute:.2f} s after telemetry stopped")
        with pytest.raises(protocol.SafetyStop, match="telemetry stale"):
            client.follow(setpoints.LineTrajectory((0, 0), (1, 0)))
        time.sleep(1.0)
        assert sim.armed and sim.mode == "offboard"      # no blind HOLD while it cannot see
        sim.mute_telemetry = False                       # telemetry back: stopped -> HOLD, disarm
        report = client.stop_and_disarm()
        assert report.confirmed and report.stopped and report.reason.startswith("telemetry")
        assert not sim.armed and sim.mode == "hold"


def test_lost_heartbeat_stops_the_rover():
    cfg = mavlink.ClientConfig(connect_timeout=5.0, heartbeat_timeout=1.5)
    with sim_and_client("ardupilot", open_map(), client_config=cfg) as (sim, client):
        client.connect()
        client.start_offboard()
        client.arm()
        sim.mute_heartbeat = True
        t = wait_until(lambda: client.fault is not None, 3.5)
        assert "HEARTBEAT lost" in client.fault and t <= 2.6
        wait_until(lambda: sim.mode == "hold", 2.0)


def test_rover_outside_the_geofence_is_stopped():
    cfg = mavlink.ClientConfig(connect_timeout=5.0, geofence=(0.0, 4.0, 0.0, 12.0))  # start x = 5
    with sim_and_client("ardupilot", open_map(), client_config=cfg) as (sim, client):
        client.connect()
        client.start_offboard()
        wait_until(lambda: client.fault is not None, 1.0)
        assert "geofence" in client.fault
        wait_until(lambda: sim.mode == "hold", 2.0)


def test_no_heartbeat_is_a_clear_error_within_the_timeout():
    port = free_port()
    client = mavlink.RoverClient(f"udpin:127.0.0.1:{port}",
                                 mavlink.ClientConfig(connect_timeout=1.0))
    t0 = time.monotonic()
    with pytest.raises(protocol.NoHeartbeatError, match="no vehicle HEARTBEAT"):
        client.connect()
    assert 1.0 <= time.monotonic() - t0 < 1.6


def test_non_rover_is_refused():
    with sim_and_client(sim_config=simrover.SimRoverConfig(vehicle_type=2)) as (sim, client):
        with pytest.raises(protocol.NotARoverError, match="not a ground rover"):
            client.connect()


def test_garbage_and_foreign_systems_are_ignored():
    port = free_port()
    sim = simrover.SimRover(f"udpout:127.0.0.1:{port}", open_map()).start()
    client = mavlink.RoverClient(f"udpin:127.0.0.1:{port}",
                                 mavlink.ClientConfig(connect_timeout=5.0))
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # after the rover is known: garbage, a foreign quadrotor, foreign positions
        foreign = protocol.mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        rng = np.random.default_rng(0)
        def inject():
            intruder.sendto(rng.integers(0, 256, 300, dtype=np.uint8).tobytes(),
                            ("127.0.0.1", port))
            intruder.sendto(foreign.heartbeat_encode(2, 12, 0, 0, 4).pack(foreign),
                            ("127.0.0.1", port))
            intruder.sendto(foreign.local_position_ned_encode(0, 99, 99, 0, 5, 5, 0)
                            .pack(foreign), ("127.0.0.1", port))
            intruder.sendto(b"\xfd\x09\x00\x00" + bytes(40), ("127.0.0.1", port))
        client.connect()
        for _ in range(20):
            inject()
            time.sleep(0.01)
        time.sleep(0.2)
        st = client.state()
        assert client.target_system == 1 and client.fault is None
        assert np.hypot(*(st.position - sim.world.state.p)) < 0.1   # not (99, 99)
        assert client.ignored["foreign"] > 0 and client.ignored["bad_data"] > 0
        client.start_offboard()                                       # still fully working
        assert client.mode == "offboard"
    finally:
        intruder.close()
        client.close()
        sim.stop()


def test_px4_refuses_offboard_without_a_stream_and_arducopter_style_masks():
    with sim_and_client("px4", open_map()) as (sim, client):
        client.connect()
        with pytest.raises(protocol.CommandError, match="TEMPORARILY_REJECTED"):
            client.set_mode("offboard")                              # nothing streamed yet
    with sim_and_client("ardupilot", open_map()) as (sim, client):
        client.connect()
        client.set_mode("guided")
        client.arm()
        n, e = protocol.world_to_ned(client.state().position + [1.0, 0.0])
        for _ in range(5):                          # PX4-form setpoints (3072) to ArduPilot
            client.link.conn.mav.set_position_target_local_ned_send(
                0, 1, 1, protocol.FRAME_LOCAL_NED, protocol.MASK_POS_VEL_ACC, n, e, 0, 0, 1.0, 0,
                0, 0.5, 0, 0, 0)
            time.sleep(0.05)
        wait_until(lambda: any(t[2] == "set ACC_IGNORE in mask" for t in client.statustext),
                   2.0)
        assert sim.world.state.v == 0.0 and sim.target is None       # ignored
        client.stop_and_disarm()


def test_message_interval_request_is_honoured():
    with sim_and_client("px4", simrover.demo_map()) as (sim, client):
        client.connect()                         # requests 20 Hz position, 10 Hz obstacles
        n0 = sim.sent[protocol.MSG_OBSTACLE_DISTANCE]
        time.sleep(1.0)
        n = sim.sent[protocol.MSG_OBSTACLE_DISTANCE] - n0
        assert 8 <= n <= 12
        scan = client.scan()
        assert scan is not None and scan.distances.shape == (72,)
        assert np.isfinite(scan.distances).any()                    # sees the cylinder
        msgs = client.link.conn.messages                                 # what a GCS would show
        gpi = msgs["GLOBAL_POSITION_INT"]
        lat0, lon0, _ = sim.config.home
        north = (gpi.lat / 1e7 - lat0) * math.pi / 180 * simrover.EARTH_RADIUS
        assert abs(north - sim.world.state.p[1]) < 0.05             # y world = north
        assert abs(gpi.hdg / 100 - 90.0) < 0.5                      # facing east
        assert msgs["SYS_STATUS"].voltage_battery > 0


def test_signing_key_from_file_or_env(tmp_path, monkeypatch):
    (tmp_path / "k").write_text("00" * 31 + "ff\n")
    assert load_signing_key(str(tmp_path / "k")) == bytes(31) + b"\xff"
    monkeypatch.setenv("UGVLEARN_MAVLINK_KEY", "a passphrase")
    key = load_signing_key()
    assert len(key) == 32 and key != load_signing_key(str(tmp_path / "k"))
    monkeypatch.delenv("UGVLEARN_MAVLINK_KEY")
    assert load_signing_key() is None


def test_signing_same_key_works_wrong_key_is_ignored():
    key = bytes(range(32))
    with sim_and_client("px4", open_map(), key=key) as (sim, client):
        client.connect()
        client.arm()
        assert sim.armed
    cfg = mavlink.ClientConfig(connect_timeout=1.0, ack_timeout=0.3, command_retries=1)
    with sim_and_client("px4", open_map(), key=key, client_key=bytes(32),
                        client_config=cfg) as (sim, client):
        with pytest.raises(protocol.MavlinkError):
            client.connect()
            client.arm()
        assert not sim.armed


# ------------------------------------------------------------------- sim-to-real consistency
def resample(t, y, grid):
    return np.interp(grid, t, y)


def test_same_setting_same_map_env_vs_mavlink_simrover(tmp_path):
    """The paper's Fig. 11 analog: the fixed baseline (1.5 m/s, 6 m/s^2) on one map, once in
    ``ParamControlEnv`` and once through MAVLink + simrover + the deploy loop."""
    from ugvlearn.env import ParamControlEnv
    from ugvlearn.episodes import FixedParamPolicy, rollout

    wm = simrover.demo_map()
    env = ParamControlEnv()
    ref = rollout(env, FixedParamPolicy(1.5, 6.0), options={"world_map": wm})
    assert ref.outcome == "goal"
    with sim_and_client("px4", wm) as (sim, client):
        client.connect()
        rep = drive.drive(client, wm.goal, fixed=(1.5, 6.0), known=drive.FileMap(wm.grid, 5.0,
                                                                                 0.25),
                      print_fn=None)
    assert rep.outcome == "goal"
    rel = abs(rep.travel_time - ref.time) / ref.time
    T = min(rep.travel_time, ref.time)
    grid = np.arange(0.0, T, 0.05)
    v_env = resample(ref.trace[:, 0], ref.trace[:, 4], grid)
    v_mav = resample(rep.track[:, 0], rep.track[:, 5], grid)
    corr = float(np.corrcoef(v_env, v_mav)[0, 1])
    print(f"travel time env {ref.time:.2f} s, MAVLink {rep.travel_time:.2f} s ({rel:.1%}); "
          f"speed correlation {corr:.3f}")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
    a1.imshow(wm.grid.occupied, origin="lower", extent=wm.grid.extent, cmap="Greys")
    a1.plot(ref.trace[:, 1], ref.trace[:, 2], label="ParamControlEnv")
    a1.plot(rep.track[:, 1], rep.track[:, 2], "--", label="MAVLink + simrover")
    a1.legend()
    a2.plot(grid, v_env, label="env")
    a2.plot(grid, v_mav, "--", label="MAVLink")
    a2.set_xlabel("t [s]")
    a2.set_ylabel("speed [m/s]")
    fig.savefig(tmp_path / "sim_to_real.png")
    plt.close(fig)
    assert (tmp_path / "sim_to_real.png").stat().st_size > 0
    assert rel <= 0.10
    assert corr >= 0.9


def test_env_config_for_rejects_other_channel_counts():
    import types

    policy = types.SimpleNamespace(agent=types.SimpleNamespace(obs_shape=(4, 42, 42)))
    with pytest.raises(ValueError, match="4 observation channels"):
        drive.env_config_for(policy)


@pytest.mark.parametrize("channels", [2, 3])
def test_same_policy_env_vs_mavlink_and_the_policy_path(tmp_path, channels):
    """The --policy path: an (untrained, laptop-preset) SAC actor saved and loaded as a run,
    deployed through MAVLink and run in the env on the same map: same travel time (10 %) and
    speed profile (correlation 0.9), and the (v_max, a_max) it chose are in the track.
    With 3 channels the observation includes o_plan, the full-speed probe (a 3-channel policy
    without its run's config is refused: the probe's horizon is the run's)."""
    from ugvlearn import sac, sac_presets
    from ugvlearn.env import EnvConfig, ParamControlEnv
    from ugvlearn.episodes import rollout

    agent = sac.SACAgent((channels, 42, 42), [-1, -1], [1, 1],
                         sac_presets.small_conv_config(buffer_size=10, seed=3))
    (tmp_path / "run").mkdir()
    agent.save(tmp_path / "run" / "policy.npz")  # the layout `ugvlearn train` writes
    runner = drive.load_policy(str(tmp_path / "run"))
    assert drive.load_run_env(str(tmp_path / "run")) is None    # no config.json: guessed below
    if channels == 3:
        with pytest.raises(ValueError, match="config.json"):
            drive.env_config_for(runner)
    env_cfg = drive.env_config_for(runner, EnvConfig(plan_horizon=2.0, plan_grip=3.0))
    assert env_cfg.obs_size == 42 and math.isclose(env_cfg.obs_resolution, 0.2)
    assert env_cfg.plan_horizon == (0.0 if channels == 2 else 2.0)
    wm = simrover.demo_map()
    ref_policy = drive.load_policy(str(tmp_path / "run"))
    ref = rollout(ParamControlEnv(env_cfg), ref_policy, options={"world_map": wm})
    assert ref.outcome == "goal"
    with sim_and_client("px4", wm) as (sim, client):
        client.connect()
        rep = drive.drive(client, wm.goal, policy=runner, known=drive.FileMap(wm.grid, 5.0, 0.25),
                      config=drive.DriveConfig(env=env_cfg), print_fn=None)
    assert rep.outcome == "goal"
    v_chosen = rep.track[np.isfinite(rep.track[:, 8]), 8]
    assert np.allclose(v_chosen.mean(), ref.actions[:, 0].mean(), rtol=0.05)
    rel = abs(rep.travel_time - ref.time) / ref.time
    grid = np.arange(0.0, min(rep.travel_time, ref.time), 0.05)
    corr = float(np.corrcoef(resample(ref.trace[:, 0], ref.trace[:, 4], grid),
                             resample(rep.track[:, 0], rep.track[:, 5], grid))[0, 1])
    print(f"policy: env {ref.time:.2f} s, MAVLink {rep.travel_time:.2f} s ({rel:.1%}), "
          f"v_max ~ {v_chosen.mean():.2f} m/s, speed correlation {corr:.3f}")
    assert rel <= 0.10 and corr >= 0.9


def test_failsafe_parameters_are_read_checked_and_live():
    with sim_and_client("px4", open_map()) as (sim, client):
        client.connect()
        assert client.check_failsafes() == []                       # 1 s, Hold
        assert client.read_param("GND_L1_PERIOD") == 1.0            # Table 1
        assert client.set_param("COM_OF_LOSS_T", 5.0) == 5.0
        assert sim.params["COM_OF_LOSS_T"] == 5.0
        assert any("COM_OF_LOSS_T" in w for w in client.check_failsafes())
        assert client.read_param("NO_SUCH_PARAM", timeout=0.2) is None
    with sim_and_client("ardupilot", open_map()) as (sim, client):
        client.connect()
        assert any("FS_GCS_ENABLE" in w for w in client.check_failsafes())
        client.set_param("FS_GCS_ENABLE", 1)
        assert client.check_failsafes() == []


def test_file_map_senses_like_the_world_config():
    """FileMap.for_world uses the world's sensor: what world.KnownMap reveals with the
    world's range (all around, none further)."""
    from types import SimpleNamespace

    wm = world.generate_map(np.random.default_rng(4), 250)
    pose = SimpleNamespace(position=np.asarray(wm.start, float), yaw=0.0)
    seen = drive.FileMap.for_world(wm.grid, world.WorldConfig(sensing_range=4.0), 0.25)
    seen.update(pose, None)
    ref = world.KnownMap(wm.grid, 4.0, 0.25)
    ref.sense(pose.position)
    assert seen.occupied.any() and np.array_equal(seen.occupied, ref.occupied)
    assert np.array_equal(seen.inflated_grid().occupied, ref.inflated_grid.occupied)
    iy, ix = np.nonzero(seen.occupied)
    res = wm.grid.resolution
    rel = (np.column_stack([ix, iy]) + 0.5) * res - pose.position
    assert np.all(np.hypot(rel[:, 0], rel[:, 1]) <= 4.0 + res)
    assert (rel[:, 0] < 0).any() and (rel[:, 0] > 0).any()          # behind and ahead
