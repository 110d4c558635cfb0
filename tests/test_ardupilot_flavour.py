"""``ugvlearn drive`` against ``simrover --autopilot ardupilot`` over TCP, as against ArduPilot
Rover SITL (``tcp:127.0.0.1:5760``): the behaviours of issue 18's table, each checked the way
a user would meet it (the CLI in a subprocess, its exit status and output, the vehicle's own
state). ``tests/test_ardupilot_sitl.py`` drives the real autopilot through the same.

The GUIDED model itself (``ugvlearn.guided``) is checked first against the
facts measured on SITL (``benchmarks/RESULTS.md``).
"""

import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from rover_helpers import (
    SpeedLog,
    column,
    course,
    drive_cli,
    free_port,
    ignore_sigint,
    read_track,
    tcp_simrover,
    wait_until,
)

from ugvlearn import guided, world
from ugvlearn.autopilot import mapfile
from ugvlearn.autopilot.drive import loop as drive
from ugvlearn.autopilot.mavlink import client as mavlink
from ugvlearn.autopilot.mavlink import protocol
from ugvlearn.autopilot.simrover import targets as sim_targets
from ugvlearn.autopilot.simrover import vehicle as simrover
from ugvlearn.demo import shipped_run
from ugvlearn.grid import OccupancyGrid

SHIPPED = shipped_run()
DT = 0.02


# ------------------------------------------------------------------- the GUIDED model
def run_model(target, steps, v0=0.0, params=None):
    """Drive the model's SITL rover from (0, 0) heading east at ``v0``; returns (k, 3)
    [x, y, speed] per 50 Hz step."""
    ctl = guided.GuidedController(params)
    ctl.desired_speed = ctl.throttle = 0.0
    rover = simrover.sitl_rover_config(guided.SitlRover())
    st = world.RoverState(p=np.zeros(2), yaw=0.0, v=v0)
    if v0 > 0:                              # in steady state at v0: throttle and desired speed
        ctl.desired_speed, ctl.throttle = v0, v0 * 0.05
    rows = []
    for _ in range(steps):
        tgt = target(st) if callable(target) else target
        steer, accel = ctl.command(tgt, st.p, st.yaw, st.v, DT)
        st = world.bicycle_step(st, steer, accel, rover)
        rows.append((*st.p, st.v))
    return np.array(rows)


def test_model_speed_loop_overshoots_a_ramp_as_sitl_does():
    """SITL: a 2.0 m/s heading + speed target peaks at about 2.45 m/s (rover.parm's cruise
    throttle is too high for its rover); the desired speed ramps at ATC_ACCEL_MAX."""
    r = run_model(guided.GuidedTarget("heading", yaw=0.0, speed=2.0), 600)
    assert 2.3 <= r[:, 2].max() <= 2.6
    assert abs(r[-1, 2] - 2.0) < 0.05                        # the integrator catches up
    t_half = np.argmax(r[:, 2] > 1.0) * DT
    assert 0.8 <= t_half <= 1.6                              # 1 m/s^2 ramp plus the lag


def test_model_speed_integrator_does_not_wind_up_while_the_motor_is_at_its_limit():
    """SITL with ugvlearn.parm but ATC_ACCEL_MAX 8, ATC_DECEL_MAX 10: a 4.5 m/s target from
    standstill peaks at 4.55 m/s (``benchmarks/RESULTS.md``, 2026-12-24). While the throttle
    is slewed or clipped ArduPilot's PID holds its integrator (AC_PID's limit flag); an
    integrator that kept growing overshot to 5.5 m/s."""
    params = dataclasses.replace(guided.params_from(guided.read_parm(os.path.join(
        os.path.dirname(guided.__file__), "data", "ardupilot", "ugvlearn.parm"))),
        ATC_ACCEL_MAX=8.0, ATC_DECEL_MAX=10.0)
    r = run_model(guided.GuidedTarget("heading", yaw=0.0, speed=4.5), 300, params=params)
    assert 4.45 <= r[:, 2].max() <= 4.7
    assert abs(r[-1, 2] - 4.5) < 0.05


def test_model_stop_brakes_at_the_accel_limit_and_hold_coasts():
    stop = run_model(guided.GuidedTarget("stop"), 250, v0=2.0)
    t_stop = np.argmax(stop[:, 2] < 0.2) * DT
    assert 1.5 <= t_stop <= 2.6                              # 2 m/s at 1 m/s^2, + the lag
    assert stop[np.argmax(stop[:, 2] < 0.2), 0] <= 2.0 ** 2 / 2 + 0.6
    coast = run_model(guided.GuidedTarget("coast"), 50, v0=2.0)
    assert coast[-1, 2] > 1.0                                # HOLD is no brake


def test_model_position_target_is_not_a_brake():
    """SITL: a position target at the rover's own position while it drives at 3 m/s (the old
    stop) made it speed up to 3.96 m/s, stop 12.3 m on, turn round and come back; a point 5 m
    behind a rover at 2 m/s is driven back to at up to WP_SPEED."""
    hold = run_model(guided.GuidedTarget("position", position=(0.0, 0.0)), 1000, v0=3.0)
    assert 3.7 <= hold[:, 2].max() <= 4.4 and hold[:, 0].max() > 8.0
    assert np.hypot(*hold[-1, :2]) < 3.0 and hold[-1, 2] < 0.2       # came back, stopped
    back = run_model(guided.GuidedTarget("position", position=(-5.0, 0.0)), 600, v0=2.0)
    assert back[:, 2].max() > 3.5 and back[-1, 0] < -2.0             # turned round


def test_guided_target_rules():
    assert sim_targets.guided_target(protocol.MASK_POS_VEL_ACC, np.zeros(2), np.ones(2), 0.0,
                                     0.0) == (
        None, "set ACC_IGNORE in mask")
    tgt, _ = sim_targets.guided_target(protocol.MASK_POS_VEL, np.array([1.0, 2.0]), np.ones(2),
                                       0.0, 0.0)
    assert tgt.kind == "position" and tgt.position == (1.0, 2.0)   # position overrides v
    tgt, _ = sim_targets.guided_target(protocol.MASK_VEL, np.zeros(2), np.array([0.0, -2.0]), 0.0,
                                       0.0)
    assert tgt.kind == "heading" and math.isclose(tgt.yaw, -math.pi / 2) and tgt.speed == 2.0
    tgt, _ = sim_targets.guided_target(protocol.MASK_VEL, np.zeros(2), np.zeros(2), 0.0, 0.0)
    assert math.isclose(tgt.yaw, math.pi / 2)                 # zero velocity = "go north"
    tgt, _ = sim_targets.guided_target(protocol.MASK_VEL_YAW, np.zeros(2), np.zeros(2),
                             protocol.world_yaw_to_ned(0.3), 0.0)
    assert math.isclose(tgt.yaw, 0.3) and tgt.speed == 0.0   # the client's stop


# ------------------------------------------------------------------------ arriving
def arrive(tmp_path, angle, fixed=None, policy=None, density=0.06, max_speed=4.5,
           distance=15.0, seed=0, extra=()):
    """Drive a course (goal at ``angle`` deg to the heading) with the CLI; returns
    (process, sim, track, speed log)."""
    wm = course(angle=angle, distance=distance, density=density, seed=seed)
    mapfile.save_map(tmp_path / "course.npz", wm)
    with tcp_simrover(wm) as (sim, url):
        log = SpeedLog(sim)
        args = ["--connect", url, "--map", str(tmp_path / "course.npz"), "--out",
                str(tmp_path / "t"), "--max-time", "60", "--max-speed", str(max_speed),
                *extra]
        args += ["--fixed", fixed] if fixed else ["--policy", policy]
        proc = drive_cli(args, timeout=120)
        time.sleep(1.0)                                  # the vehicle stays where it stopped
        rows = log.stop()
        state = (sim.armed, sim.mode, sim.world.state.v, np.array(sim.world.state.p))
        clearance = min(sim.world.clearance(p) for p in rows[:, 1:3])
    return proc, state, read_track(tmp_path / "t" / "track.csv"), rows, clearance, wm


def check_arrival(proc, state, track, rows, clearance, wm, max_speed):
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert "Traceback" not in out
    armed, mode, speed, p = state
    assert not armed and mode == "hold" and speed < 0.2
    assert np.hypot(*(p - wm.goal)) <= 0.5                  # stopped inside the goal radius
    assert clearance > 0.25                                  # never inside an inflated obstacle
    assert rows[:, 3].max() <= max_speed + 0.3               # the vehicle's own speed
    assert column(track, "cmd_speed").max() <= max_speed + 1e-9
    return out


@pytest.mark.parametrize("angle", [90, 180])
def test_open_space_goal_to_the_side_and_behind(tmp_path, angle):
    """Issue 18: with each replan starting at the rover's pose, the plan's direction "now" is
    where the rover points, so it circled a goal at 90 degrees; aiming 1 s ahead arrives."""
    run = arrive(tmp_path, angle, fixed="1.5,6", density=0.0)
    check_arrival(*run, max_speed=4.5)
    xt = column(run[2], "cross_track")
    print(f"{angle} deg: cross-track median {np.nanmedian(xt):.3f} m, max {np.nanmax(xt):.3f}")
    assert np.nanmedian(xt) <= 0.5


@pytest.mark.parametrize("angle,fixed", [(45, "3,6"), (135, "3,6")])
def test_through_a_map_at_an_angle(tmp_path, angle, fixed):
    check_arrival(*arrive(tmp_path, angle, fixed=fixed, seed=angle), max_speed=4.5)


def test_shipped_policy_through_a_map_stops_at_the_goal(tmp_path):
    """Issue 18: the shipped policy said "goal" while passing at 3.3 m/s, then the position
    hold drove the rover away at 5.45 m/s. Now it stops there, and nothing speeds it up."""
    proc, state, track, rows, clearance, wm = arrive(tmp_path, 0, policy=SHIPPED, seed=3)
    out = check_arrival(proc, state, track, rows, clearance, wm, max_speed=4.5)
    assert "planning with v_max <= 2.29 m/s and a_max <= 0.75 m/s^2" in out   # the limits
    assert "ATC_DECEL_MAX 0 (= ATC_ACCEL_MAX, 1 m/s^2)" in out        # read as ArduPilot does
    caps = [ln for ln in out.splitlines() if ln.startswith("caps:")]   # no silent flattening
    assert len(caps) == 1 and "the policy's levels 2.5, 4 m/s plan at 2.29 m/s" in caps[0]
    assert "the policy can still choose 1 speed(s)" in caps[0]
    progress = [ln for ln in out.splitlines() if ln.startswith("t ") and "planned" in ln]
    assert progress and all("planned v_max 2.29" in ln or "planned v_max  nan" in ln
                            for ln in progress)
    assert any("(chose 4.00" in ln for ln in progress)          # what the policy asked for
    planned = column(track, "v_plan")
    assert np.nanmax(planned) <= 2.2913 and np.nanmax(column(track, "v_max")) == 4.0
    reached = np.argmax(np.hypot(*(rows[:, 1:3] - wm.goal).T) <= 0.5)
    assert rows[reached:, 3].max() <= rows[reached, 3] + 0.05               # no speed-up


def test_max_speed_is_never_exceeded_and_the_goal_means_stopped(tmp_path):
    """Issue 18: --fixed 4,6 --max-speed 2: the commands stayed <= 2 but the rover reached
    2.45 m/s, and "goal" was printed while passing through at 1.9 m/s."""
    proc, state, track, rows, clearance, wm = arrive(tmp_path, 0, fixed="4,6", density=0.0,
                                                     max_speed=2.0, distance=20.0)
    check_arrival(proc, state, track, rows, clearance, wm, max_speed=2.0)
    print(f"max speed {rows[:, 3].max():.2f} m/s for --max-speed 2")


# -------------------------------------------------------------------------- stopping
def braking_ok(rows, decel=1.0, reaction=0.5):
    """From the first zero-speed target while moving: speed < 0.2 within the braking distance
    at ``decel`` plus ``reaction`` s of travel (the client's period and the autopilot's lag),
    and never faster than when the stop began."""
    begin = int(np.argmax((rows[:, 4] == 0.0) & (rows[:, 3] > 0.5)))
    after = rows[begin:]
    v0 = after[0, 3]
    assert v0 > 0.5, "no stop while moving"
    i = int(np.argmax(after[:, 3] < 0.2))
    assert after[i, 3] < 0.2, "never stopped"
    dist = float(np.sum(np.hypot(*np.diff(after[:i + 1, 1:3], axis=0).T)))
    bound = v0 ** 2 / (2 * decel) + reaction * v0
    print(f"stop from {v0:.2f} m/s: {dist:.2f} m in {after[i, 0] - after[0, 0]:.2f} s "
          f"(braking distance {v0 ** 2 / (2 * decel):.2f} m, bound {bound:.2f} m)")
    assert dist <= bound
    assert after[:, 3].max() <= v0 + 0.1


def test_timeout_stops_like_a_stop(tmp_path):
    """Issue 18: after --max-time the rover reached 5.26 m/s and tripped the geofence."""
    wm = course(angle=0, distance=40.0, density=0.0)
    mapfile.save_map(tmp_path / "m.npz", wm)
    with tcp_simrover(wm) as (sim, url):
        log = SpeedLog(sim)
        proc = drive_cli(["--connect", url, "--map", str(tmp_path / "m.npz"), "--fixed", "3,6",
                          "--max-time", "6", "--out", str(tmp_path / "t")])
        time.sleep(1.0)
        rows = log.stop()
        assert proc.returncode == 1, proc.stdout + proc.stderr
        assert not sim.armed and sim.mode == "hold"
    braking_ok(rows)


def test_ctrl_c_stops_within_the_braking_distance(tmp_path):
    wm = course(angle=0, distance=40.0, density=0.0)
    mapfile.save_map(tmp_path / "m.npz", wm)
    with tcp_simrover(wm) as (sim, url):
        log = SpeedLog(sim)
        proc = subprocess.Popen([sys.executable, "-m", "ugvlearn", "drive", "--connect", url,
                                 "--map", str(tmp_path / "m.npz"), "--fixed", "3,6",
                                 "--out", str(tmp_path / "t")],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            wait_until(lambda: sim.world.state.v > 2.0, 30.0)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=20)
        finally:
            proc.kill()
        rows = log.stop()
        assert proc.returncode == 130, out
        assert "Traceback" not in out and "interrupted" in out
        assert not sim.armed and sim.mode == "hold" and sim.world.state.v < 0.2
    braking_ok(rows)


# ----------------------------------------------------------------------- failing clearly
def lines(proc) -> list[str]:
    return [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]


def test_arming_refused_gives_the_autopilot_reason(tmp_path):
    """Issue 18: right after boot, arming was refused with a traceback and a summary saying
    "timeout"; the reason was only in STATUSTEXT."""
    with tcp_simrover(simrover.demo_map(), simrover.SimRoverConfig(autopilot="ardupilot",
                                                                   arm_delay=60)
                      ) as (sim, url):
        t0 = time.monotonic()
        proc = drive_cli(["--connect", url, "--goal", "10,6", "--fixed", "1.5,6",
                          "--out", str(tmp_path / "t")])
        took = time.monotonic() - t0
        assert not sim.armed
    out = proc.stdout + proc.stderr
    assert proc.returncode == 4, out
    assert "Traceback" not in out
    assert [ln for ln in lines(proc) if "arming" in ln] == [
        "ugvlearn drive: arming refused by the vehicle (MAV_RESULT_FAILED): "
        + simrover.ARM_REFUSED_TEXT]
    assert took < 12


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_while_waiting_to_arm_ends_at_once(tmp_path, sig):
    """On SITL (2026-12-17; fixed in 21566ca) a Ctrl-C during the drive's start-up was lost: the
    drive had been started with SIGINT ignored. Here SIGINT arrives ignored at start-up too, and the
    signal comes while the drive retries a refused arming: it ends at once, never armed."""
    with tcp_simrover(simrover.demo_map(), simrover.SimRoverConfig(autopilot="ardupilot",
                                                                   arm_delay=60)
                      ) as (sim, url):
        proc = subprocess.Popen([sys.executable, "-m", "ugvlearn", "drive", "--connect", url,
                                 "--goal", "10,6", "--fixed", "1.5,6", "--wait-ready", "60",
                                 "--out", str(tmp_path / "t")],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                preexec_fn=ignore_sigint)
        try:
            wait_until(lambda: any(e == simrover.ARM_REFUSED_TEXT for _, e in sim.events), 30.0)
            proc.send_signal(sig)
            t_sig = time.monotonic()
            out, _ = proc.communicate(timeout=20)
            took = time.monotonic() - t_sig
        finally:
            proc.kill()
        assert not sim.armed and sim.mode == "hold"
    assert proc.returncode == 128 + sig, out
    assert "Traceback" not in out
    assert f"interrupted ({sig.name}): stopped, HOLD and disarm confirmed" in out
    assert took < 5.0


def test_mode_refused_is_one_line(tmp_path):
    with tcp_simrover(simrover.demo_map(), simrover.SimRoverConfig(autopilot="ardupilot",
                                                                   guided_delay=60)
                      ) as (sim, url):
        proc = drive_cli(["--connect", url, "--goal", "10,6", "--fixed", "1.5,6",
                          "--out", str(tmp_path / "t")])
    out = proc.stdout + proc.stderr
    assert proc.returncode == 4, out
    assert "Traceback" not in out
    assert [ln for ln in lines(proc) if "mode guided" in ln] == [
        "ugvlearn drive: vehicle acknowledged but its heartbeat does not show mode guided "
        "after 3.0 s: Flight mode change failed"]


def test_wrong_port_and_silent_port_are_one_line_each(tmp_path):
    """Issue 18: a wrong port and nothing on udpin gave tracebacks."""
    port = free_port(socket.SOCK_STREAM)
    t0 = time.monotonic()
    proc = drive_cli(["--connect", f"tcp:127.0.0.1:{port}", "--goal", "5,0"])
    assert time.monotonic() - t0 < 5 and proc.returncode == 3
    assert lines(proc) == [f"ugvlearn drive: cannot open 'tcp:127.0.0.1:{port}': connection "
                           "refused (is the autopilot running, and is this its address and "
                           "port?)"]
    proc = drive_cli(["--connect", f"udpin:127.0.0.1:{free_port()}", "--goal", "5,0",
                      "--connect-timeout", "1"])
    assert proc.returncode == 3 and len(lines(proc)) == 1
    assert "no vehicle HEARTBEAT" in proc.stdout and "Traceback" not in proc.stdout


def test_signal_while_connecting_is_one_line(tmp_path):
    """SIGTERM while the drive waits for a heartbeat (its own heartbeats reach our socket, so
    it is connecting): one line, exit 143, no traceback."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        silent.settimeout(30.0)
        proc = subprocess.Popen([sys.executable, "-m", "ugvlearn", "drive", "--connect",
                                 f"udpout:127.0.0.1:{silent.getsockname()[1]}", "--goal", "5,0",
                                 "--connect-timeout", "30"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            silent.recv(1024)                                  # the drive's first heartbeat
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=10)
        finally:
            proc.kill()
    assert proc.returncode == 143, out
    assert out.splitlines() == ["interrupted (SIGTERM): while connecting; nothing was commanded"]


def drive_in_background(url, tmp_path, *extra):
    return subprocess.Popen([sys.executable, "-m", "ugvlearn", "drive", "--connect", url,
                             "--goal", "0,40", "--fixed", "2,6", "--out",
                             str(tmp_path / "t"), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_frozen_autopilot_is_held_and_disarmed_when_it_wakes(tmp_path):
    """Issue 18: after SIGSTOP / SIGCONT the autopilot was still GUIDED and armed, drove 3 s
    more until its own timeout, and stayed armed. Now the client keeps commanding HOLD and
    disarm until the vehicle answers, and says so."""
    wm = course(angle=0, distance=40.0, density=0.0)
    with tcp_simrover(wm) as (sim, url):
        proc = drive_in_background(url, tmp_path)
        try:
            wait_until(lambda: sim.world.state.v > 1.5, 30.0)
            sim.frozen = True
            t_freeze = time.monotonic()
            time.sleep(4.0)
            sim.frozen = False
            out, _ = proc.communicate(timeout=30)
        finally:
            proc.kill()
        wait_until(lambda: not sim.armed, 2.0)
        assert sim.mode == "hold" and sim.world.state.v < 0.2
    assert proc.returncode == 5, out
    assert "Traceback" not in out
    alarm = [ln for ln in out.splitlines() if "SAFETY STOP: telemetry stale" in ln]
    assert len(alarm) == 1
    assert "HOLD and disarm confirmed" in out
    print(out[-400:], f"(frozen {time.monotonic() - t_freeze:.1f} s ago)")


def test_killed_autopilot_is_reported_and_retried_until_the_deadline(tmp_path):
    """Issue 18: a killed autopilot gave chained tracebacks and 13 s to exit."""
    port = free_port(socket.SOCK_STREAM)
    mapfile.save_map(tmp_path / "m.npz", course(angle=0, distance=40.0, density=0.0))
    sim = subprocess.Popen([sys.executable, "-m", "ugvlearn", "simrover", "--autopilot",
                            "ardupilot", "--listen", f"tcp:127.0.0.1:{port}", "--map",
                            str(tmp_path / "m.npz"), "--duration", "60"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(1.5)
        proc = drive_in_background(f"tcp:127.0.0.1:{port}", tmp_path, "--stop-deadline", "4")
        time.sleep(6.0)                                       # driving by now
        assert proc.poll() is None, proc.communicate()[0]
        os.kill(sim.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        out, _ = proc.communicate(timeout=20)
        took = time.monotonic() - t_kill
    finally:
        sim.kill()
        proc.kill()
    assert proc.returncode == 6, out
    assert "Traceback" not in out
    alarm = [ln for ln in out.splitlines() if "SAFETY STOP" in ln]
    assert len(alarm) == 1 and alarm[0].startswith("ugvlearn drive: SAFETY STOP: link lost: ")
    assert "HOLD and disarm NOT confirmed" in out
    assert took < 4 + 2.5 + 2


def test_a_rover_within_its_radius_of_a_known_obstacle_has_collided(tmp_path):
    """A rover closer to a known obstacle than its radius is a collision: the drive says so in
    one line, stops (HOLD, disarm) and exits 7, whatever the planner still makes of it."""
    wm = course(density=0.0)
    hit = wm.obstacles[:0].tolist() + [[world.CYLINDER, *(wm.start + [0.3, 0.0]), 0.4, 0, 0]]
    blocked = world.WorldMap(world.rasterise(np.array(hit) - [0, *wm.grid.origin, 0, 0, 0],
                                             world.MapConfig(width=wm.grid.size[0],
                                                             height=wm.grid.size[1])),
                             wm.start, wm.goal, wm.start_yaw, np.array(hit))
    blocked = world.WorldMap(OccupancyGrid(blocked.grid.occupied, 0.1, wm.grid.origin),
                             wm.start, wm.goal, wm.start_yaw, np.array(hit))
    mapfile.save_map(tmp_path / "hit.npz", blocked)
    with tcp_simrover(wm) as (sim, url):
        proc = drive_cli(["--connect", url, "--map", str(tmp_path / "hit.npz"), "--fixed",
                          "1.5,6", "--out", str(tmp_path / "t")])
        assert not sim.armed and sim.mode == "hold"
    out = proc.stdout + proc.stderr
    assert proc.returncode == 7, out
    assert sum(ln.startswith("COLLISION: the rover is") for ln in out.splitlines()) == 1
    assert "stopped, HOLD and disarm confirmed" in out and "Traceback" not in out
    record = json.loads((tmp_path / "t" / "drive.json").read_text())
    assert record["outcome"] == "collision" and record["exit_status"] == 7
    assert record["min_clearance"] <= 0.25


def test_no_plan_from_here_stops_instead_of_waiting_for_max_time(tmp_path):
    """A goal the planner can never reach (inside an obstacle): after ``no_plan_timeout``
    (5 s) without an "ok" plan the drive says "no plan from here", stops and exits 8, long
    before --max-time."""
    wm = course(density=0.0)
    goal = wm.start + [8.0, 0.0]
    ring = [[world.CYLINDER, *goal, 1.0, 0, 0]]
    local = np.array(ring) - [0, *wm.grid.origin, 0, 0, 0]
    g = world.rasterise(local, world.MapConfig(width=wm.grid.size[0], height=wm.grid.size[1]))
    closed = world.WorldMap(OccupancyGrid(g.occupied, 0.1, wm.grid.origin), wm.start, goal,
                            wm.start_yaw, np.array(ring))
    mapfile.save_map(tmp_path / "closed.npz", closed)
    with tcp_simrover(wm) as (sim, url):
        t0 = time.monotonic()
        proc = drive_cli(["--connect", url, "--map", str(tmp_path / "closed.npz"), "--fixed",
                          "1.5,6", "--max-time", "60"])
        took = time.monotonic() - t0
        assert not sim.armed
    out = proc.stdout + proc.stderr
    assert proc.returncode == 8, out
    assert sum(ln.startswith("no plan from here") for ln in out.splitlines()) == 1
    assert took < 20


# ------------------------------------------------------------------- maps, goals, limits
def test_negative_goal_and_map_placement(tmp_path):
    """``--goal -10,3`` works; ``--map-at-rover`` puts a map's start where the rover is."""
    assert drive.join_negative_values(["--goal", "-10,3", "--fixed", "1.5,6", "-v"]) == [
        "--goal=-10,3", "--fixed", "1.5,6", "-v"]
    from ugvlearn import cli

    args = cli.build_parser().parse_args(drive.join_negative_values(
        ["drive", "--connect", "x", "--goal", "-10,3", "--map-offset", "-5,-6"]))
    assert args.goal == (-10.0, 3.0) and args.map_offset == (-5.0, -6.0)
    moved = drive.shift_map(simrover.demo_map(), (-5.0, -6.0))
    assert np.allclose(moved.start, 0.0) and np.allclose(moved.goal, [10.0, 0.0])
    assert np.allclose(moved.grid.origin, [-5.0, -6.0]) and moved.grid.is_occupied([5.0, 0.4])
    mapfile.save_map(tmp_path / "demo.npz", simrover.demo_map())
    start = course(density=0.0)                    # an open map: the rover starts at (0, 0)
    with tcp_simrover(start) as (sim, url):
        proc = drive_cli(["--connect", url, "--map", str(tmp_path / "demo.npz"),
                          "--map-at-rover", "--fixed", "1.5,6", "--out", str(tmp_path / "t")])
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert np.hypot(*(sim.world.state.p - [10.0, 0.0])) <= 0.5     # the moved goal
    track = read_track(tmp_path / "t" / "track.csv")
    ys = column(track, "y")
    assert ys.min() < -0.5 or ys.max() > 0.9          # went round the moved cylinder


def test_policy_file_uses_its_runs_env_config():
    """Issue 18: ``--policy RUN/policy.npz`` built its env from defaults (wrong third channel,
    unsnapped v_max). Either form now reads the run's config.json."""
    for path in (SHIPPED, os.path.join(SHIPPED, "policy.npz")):
        env = drive.load_run_env(path)
        assert env.plan_horizon == 2.0 and env.v_max_levels == (2.5, 4.0)
        assert drive.load_policy(path).agent.obs_shape[0] == 3


def test_limits_are_read_printed_and_planned_within(tmp_path):
    params = guided.ArduRoverParams(WP_SPEED=2.0, ATC_ACCEL_MAX=0.5)
    with tcp_simrover(course(density=0.0), simrover.SimRoverConfig(autopilot="ardupilot",
                                                            ardupilot=params)) as (sim, url):
        client = mavlink.RoverClient(url, mavlink.ClientConfig(connect_timeout=5.0)).connect()
        lim = client.read_limits()
        assert (lim.speed, lim.accel, lim.decel) == (2.0, 0.5, 0.5)
        assert math.isclose(lim.turn_rate, math.radians(120.0))
        v, a = drive.plan_limits(4.0, 6.0, client, 9.0, drive.DriveConfig(accel_share=1.0))
        assert (v, a) == (2.0, 0.5)
        v, a = drive.plan_limits(4.0, 6.0, client, 3.0, drive.DriveConfig())
        assert math.isclose(a, 0.75 * 0.5)
        assert math.isclose(v, math.sqrt(2 * 0.75 * 0.5 * 1.5))   # stop within the range
        assert client.obstacle_distance is not None             # ArduPilot sends none
        client.close()
        proc = drive_cli(["--connect", url, "--goal", "-1.3,14.9", "--fixed", "4,6",
                          "--max-time", "3", "--out", str(tmp_path / "t")])
    out = proc.stdout
    assert "autopilot limits: WP_SPEED 2 m/s, ATC_ACCEL_MAX 0.5 m/s^2" in out
    assert out.count("no OBSTACLE_DISTANCE") == 1 and "sees no obstacles" in out
