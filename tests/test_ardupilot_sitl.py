"""``ugvlearn drive`` against the real autopilot: ArduPilot Rover SITL.

Skipped unless the machine has one (CI has none; ``tests/test_ardupilot_flavour.py`` checks
the same against ``simrover --autopilot ardupilot`` there). Two ways to give it one:

* ``UGVLEARN_ARDUPILOT_SITL=tcp:127.0.0.1:5760``: a running SITL (its EKF settled), started
  with ``ugvlearn/data/ardupilot/ugvlearn.parm`` after rover.parm among its defaults. The
  arrival scenarios (issue 18 criterion 1), stopping (2) and a course of the paper's
  real-world test (§V-C) run against it, the policies with the one shipped for ArduPilot.
* ``UGVLEARN_ARDUROVER=/path/to/ardurover`` (and ``UGVLEARN_ARDUPILOT_DEFAULTS=.../rover.parm``):
  the tests start their own instance (``-I 7``, TCP port 5830) to also check arming refused
  right after boot, a frozen (SIGSTOP / SIGCONT) and a killed autopilot (4; a refused
  connection and a silent port need no autopilot: ``test_ardupilot_flavour.py``). The
  binary must bind loopback only (ArduPilot's TCP ports listen on every interface unless
  built otherwise): the fixture refuses to go on if port 5830 is bound to anything but
  127.0.0.1.

Build and run notes, and the scenario table these tests print, are in
``benchmarks/RESULTS.md``. Each drive runs in real time (20-30 s).
"""

import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from rover_helpers import (
    course,
    drive_cli,
    load_benchmark,
    read_ardupilot_params,
    read_pose,
    run_course,
    speed_correlation,
    tcp_simrover,
    wait_until,
)

from ugvlearn.autopilot.mavlink import client as mavlink
from ugvlearn.autopilot.simrover.vehicle import SimRoverConfig
from ugvlearn.demo import shipped_run

SITL_URL = os.environ.get("UGVLEARN_ARDUPILOT_SITL")
ARDUROVER = os.environ.get("UGVLEARN_ARDUROVER")
SHIPPED = shipped_run("ardupilot")
"""The policy trained for this vehicle (the `ardupilot` preset)."""

needs_sitl = pytest.mark.skipif(not SITL_URL, reason="set UGVLEARN_ARDUPILOT_SITL=tcp:HOST:PORT "
                                "to a running ArduPilot Rover SITL")
needs_binary = pytest.mark.skipif(not ARDUROVER, reason="set UGVLEARN_ARDUROVER to an "
                                  "ardurover SITL binary (built to bind loopback only)")


def report(row: dict) -> None:
    print(f"\n| {row['angle']:>3} | {row['mode']:<14} | {'map' if row['map'] else 'open':<4} | "
          f"{row['exit']} | {row['travel']:6.2f} | {row['end_error']:.2f} | "
          f"{row['end_speed']:.2f} | {row['top_speed']:.2f} | {row['cross_track']:.3f} | "
          f"{row['clearance']:.2f} |")


def check(row: dict, max_speed: float = 4.5) -> None:
    assert row["exit"] == 0, row["output"][-1500:]
    assert "Traceback" not in row["output"]
    assert row["end_error"] <= 0.5 and row["end_speed"] < 0.2       # stopped inside
    assert row["top_speed"] <= max_speed + 0.3
    assert row["clearance"] > 0.25                                   # never in an obstacle


# ------------------------------------------------------------------- a running SITL
@needs_sitl
@pytest.mark.parametrize("angle,mode,use_map", [
    (90, "fixed 1.5,6", False), (180, "fixed 1.5,6", False), (45, "fixed 3,6", True),
    (135, "fixed 3,6", True), (0, f"policy {SHIPPED}", True), (90, f"policy {SHIPPED}", True)])
def test_sitl_arrives(tmp_path, angle, mode, use_map):
    row = run_course(SITL_URL, angle, mode, use_map, tmp_path)
    report(row)
    check(row)
    if mode == "fixed 1.5,6":
        assert row["cross_track"] <= 0.5


@needs_sitl
@pytest.mark.parametrize("angle,mode,use_map", [(90, "fixed 1.5,6", False),
                                                (90, f"policy {SHIPPED}", True)])
def test_sitl_and_simrover_agree(tmp_path, angle, mode, use_map):
    """Our test double against the autopilot (the paper's Fig. 11, the training env against
    it, is ``test_sitl_sim_to_real_on_a_course_of_the_paper``): the same course from the same
    pose on SITL and on ``simrover --autopilot ardupilot``: travel times within 10 %, speed
    profiles correlated >= 0.9. (On a turn-round or a close call between two ways round an
    obstacle SITL differs from itself by more than that from one run to the next; these two
    courses it repeats: benchmarks/RESULTS.md.) What is checked is that the twin tells the
    truth, arrival or not: the policy's course, from the pose earlier tests leave SITL in, can
    end stuck at a narrow gap on both (the planner fails there on the partly sensed map), and
    then both must end stuck at the same place; arrivals are ``test_sitl_arrives``'s."""
    twin = SimRoverConfig(autopilot="ardupilot", ardupilot=read_ardupilot_params(SITL_URL))
    pose = read_pose(SITL_URL)
    real = run_course(SITL_URL, angle, mode, use_map, tmp_path, pose=pose)
    p, yaw, _ = pose
    with tcp_simrover(course(p, yaw, angle, 15.0, 0.06 if use_map else 0.0, int(angle)),
                      twin) as (_, url):
        sim = run_course(url, angle, mode, use_map, tmp_path, pose=pose)
    diff = (sim["travel"] - real["travel"]) / real["travel"]
    corr = speed_correlation(real["track"], sim["track"])
    print(f"\n{angle} deg {mode}: SITL {real['travel']:.2f} s, simrover {sim['travel']:.2f} s "
          f"({diff:+.1%}), speed correlation {corr:.3f}")
    for row in (real, sim):
        assert "Traceback" not in row["output"] and row["end_speed"] < 0.2
    assert real["exit"] == sim["exit"], (real["output"][-800:], sim["output"][-800:])
    assert corr >= 0.9
    if real["exit"] == 0:
        assert abs(diff) <= 0.10
    else:                                       # both stuck: at the same place
        assert abs(real["end_error"] - sim["end_error"]) <= 1.0


@needs_sitl
@pytest.mark.parametrize("name", ["two obstacles"])
def test_sitl_sim_to_real_on_a_course_of_the_paper(tmp_path, name):
    """The paper's real-world test and its sim-to-real check (§V-C, §V-D) on one of its
    courses, three runs per mode, as ``benchmarks/sim_to_real.py`` drives all three courses
    (needs SITL with ``ugvlearn/data/ardupilot/ugvlearn.parm`` among its defaults; about 6
    min): the ArduPilot policy reaches the goal clear of the obstacles, >= 20 % faster than the
    baseline and >= 5 % faster than its slowest level, and its twins in the training env take
    within 10 % of its time with speed profiles correlated >= 0.9, on the mean over the runs
    (one run alone may correlate less: its choice can flip near an obstacle in one world and
    not in the other; 0.86-1.00 in the records of benchmarks/data/sim2real/)."""
    from ugvlearn.autopilot import sim_to_real as s2r
    from ugvlearn.env import ugvlearn_autopilot

    script = load_benchmark("sim_to_real")
    policy = shipped_run("ardupilot")
    script.main(["drive", "--connect", SITL_URL, "--courses", name, "--runs", "3",
                 "--policy", policy, "--out", str(tmp_path)])
    recs = s2r.read_records(str(tmp_path))
    assert recs[0].meta["limits"]["ATC_ACCEL_MAX"] == ugvlearn_autopilot().ATC_ACCEL_MAX, \
        "start SITL with ugvlearn.parm among its defaults"
    script.main(["env", "--policy", policy, "--out", str(tmp_path)])
    print(s2r.format_tables(s2r.read_records(str(tmp_path))))
    [row] = s2r.criteria(s2r.read_records(str(tmp_path)))
    assert row["met"], row


@needs_sitl
def test_sitl_max_speed_and_goal_means_stopped(tmp_path):
    row = run_course(SITL_URL, 0, "fixed 4,6", False, tmp_path, distance=20.0, max_speed=2.0)
    report(row)
    check(row, max_speed=2.0)


@needs_sitl
def test_sitl_ctrl_c_stops_holds_and_disarms(tmp_path):
    p, yaw, _ = read_pose(SITL_URL)
    goal = p + 40.0 * np.array([math.cos(yaw), math.sin(yaw)])
    proc = subprocess.Popen([sys.executable, "-m", "ugvlearn", "drive", "--connect", SITL_URL,
                             "--goal", f"{goal[0]:.2f},{goal[1]:.2f}", "--fixed", "3,6",
                             "--out", str(tmp_path / "t")], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    time.sleep(9.0)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "Traceback" not in out, out
    assert "HOLD and disarm confirmed" in out
    client = mavlink.RoverClient(SITL_URL).connect()
    try:
        assert client.state().speed < 0.2 and not client.armed and client.mode == "hold"
    finally:
        client.close()


# ------------------------------------------------------------- an instance of our own
def listeners(port: int) -> set[str]:
    """Local addresses bound to TCP ``port`` (from /proc/net/tcp)."""
    found = set()
    with open("/proc/net/tcp", encoding="ascii") as f:
        for line in f.readlines()[1:]:
            local = line.split()[1]
            host, p = local.split(":")
            if int(p, 16) == port:
                found.add(".".join(str(int(host[i:i + 2], 16)) for i in (6, 4, 2, 0)))
    return found


@pytest.fixture
def own_sitl(tmp_path):
    """A fresh ArduPilot Rover SITL (instance 7: TCP 5830), parameters wiped; yields
    (process, url). It waits for its first client, so this fixture does not wait for it."""
    defaults = os.environ.get("UGVLEARN_ARDUPILOT_DEFAULTS")
    cmd = [ARDUROVER, "--model", "rover", "-I", "7", "-w"]
    if defaults:
        cmd += ["--defaults", defaults]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        wait_until(lambda: listeners(5830), 10.0, step=0.1)
        if listeners(5830) != {"127.0.0.1"}:
            pytest.fail(f"SITL listens on {listeners(5830)}: build it to bind 127.0.0.1 only")
        yield proc, "tcp:127.0.0.1:5830"
    finally:
        for sig in (signal.SIGCONT, signal.SIGKILL):
            if proc.poll() is None:
                proc.send_signal(sig)
        proc.wait(timeout=10)


@needs_binary
def test_own_sitl_boot_refusal_freeze_and_kill(own_sitl, tmp_path):
    """Right after boot: arming refused with ArduPilot's own reason (exit 4). Once settled:
    a drive whose autopilot is frozen for 4 s is held and disarmed when it wakes (exit 5);
    one whose autopilot is killed is reported at once and ends unconfirmed (exit 6)."""
    proc, url = own_sitl
    r = drive_cli(["--connect", url, "--goal", "0,10", "--fixed", "1.5,6", "--connect-timeout",
                   "30", "--wait-ready", "30", "--out", str(tmp_path / "a")], timeout=120)
    out = r.stdout + r.stderr
    print(out[-600:])
    assert "Traceback" not in out
    assert r.returncode in (3, 4), out            # no position yet (3) or arming refused (4)
    if r.returncode == 4:
        assert "arming refused by the vehicle (MAV_RESULT_FAILED): " in out
    read_pose(url, ready=120)                     # wait for its EKF
    time.sleep(40.0)                              # arming checks settle ~30-60 s after boot

    def drive(*extra):
        return subprocess.Popen([sys.executable, "-m", "ugvlearn", "drive", "--connect", url,
                                 "--goal", "0,40", "--fixed", "2,6", "--wait-ready", "60",
                                 "--out", str(tmp_path / "b"), *extra],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    d = drive()
    time.sleep(12.0)
    proc.send_signal(signal.SIGSTOP)
    time.sleep(4.0)
    proc.send_signal(signal.SIGCONT)
    out, _ = d.communicate(timeout=40)
    print(out[-600:])
    assert d.returncode == 5 and "Traceback" not in out, out
    assert "SAFETY STOP: telemetry stale" in out and "HOLD and disarm confirmed" in out
    client = mavlink.RoverClient(url).connect()
    assert not client.armed and client.mode == "hold" and client.state().speed < 0.2
    client.close()
    time.sleep(0.5)

    d = drive("--stop-deadline", "4")
    time.sleep(12.0)
    proc.kill()
    t_kill = time.monotonic()
    out, _ = d.communicate(timeout=30)
    print(out[-600:])
    assert d.returncode == 6 and "Traceback" not in out, out
    assert "SAFETY STOP: link lost" in out and "NOT confirmed" in out
    assert time.monotonic() - t_kill < 4 + 4
