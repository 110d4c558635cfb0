"""Issue 18's scenario table: ``ugvlearn drive`` on an autopilot, and simrover checked against it.

For goals at 0, 45, 90, 135 and 180 degrees to the rover's heading (15 m away), in open space
and through a course of cylinders (``simrover.course_map``), with ``--fixed 1.5,6``,
``--fixed 3,6`` and the shipped policy, it runs ``ugvlearn drive`` as a user does and prints
what a user checks: the exit status, the travel time, where and how fast the rover is
afterwards (read back from the autopilot), the top speed, the median cross-track error to the
plan and the least clearance to the map. With ``--twin`` each course is also driven on
``simrover --autopilot ardupilot`` from the same pose (our test double against the
autopilot: travel times within 10 %, speed profiles correlated >= 0.9). The paper's Fig. 11
(the world the policy was trained in against the vehicle) is ``benchmarks/sim_to_real.py``.

    # ArduPilot Rover SITL running (loopback only) on tcp:127.0.0.1:5760, its EKF settled:
    python benchmarks/bench_autopilot.py --connect tcp:127.0.0.1:5760 --twin
    # the same against the simulator alone:
    python benchmarks/bench_autopilot.py --simrover
    # stopping by Ctrl-C and by --max-time, watched on SITL's second port:
    python benchmarks/bench_autopilot.py --connect tcp:127.0.0.1:5760 --stops tcp:127.0.0.1:5762

Each drive runs in real time (20-30 s): the whole table takes about 15 minutes (30 with
``--twin``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

from rover_helpers import read_pose, run_course, speed_correlation, tcp_simrover  # noqa: E402

from ugvlearn.autopilot.simrover import maps as sim_maps  # noqa: E402
from ugvlearn.demo import shipped_run  # noqa: E402

SHIPPED = shipped_run()
MODES = ("fixed 1.5,6", "fixed 3,6", f"policy {SHIPPED}")


def twin_run(row: dict, pose, angle, mode, use_map, workdir) -> dict:
    """The same course on an ArduPilot-flavoured simrover that starts at ``pose``."""
    p, yaw, _ = pose
    with tcp_simrover(sim_maps.course_map(p, yaw, math.radians(angle), 15.0,
                                   0.06 if use_map else 0.0, int(angle))) as (_, url):
        return run_course(url, angle, mode, use_map, workdir, pose=pose)


def stop_run(url: str, monitor: str, how: str, workdir) -> dict:
    """Drive straight on at ``--fixed 3,6`` and stop it by ``how`` ("ctrl-c" after 10 s, or
    "max-time" of 10 s), watching the vehicle on a second link (``monitor``, e.g. SITL's
    tcp:127.0.0.1:5762): the speed when the stop began, the distance until < 0.2 m/s, the
    braking distance at ATC_ACCEL_MAX, the top speed after the stop began, the final mode."""
    import signal
    import subprocess
    import threading
    import time

    import numpy as np

    from ugvlearn.autopilot.mavlink import client as mavlink
    from ugvlearn.autopilot.mavlink import protocol

    p, yaw, _ = read_pose(url)
    goal = p + 60.0 * np.array([math.cos(yaw), math.sin(yaw)])
    watch = mavlink.RoverClient(monitor, mavlink.ClientConfig(connect_timeout=20.0)).connect()
    rows, done = [], threading.Event()

    def sample():
        last = 0.0
        while not done.is_set():
            try:
                st = watch.wait_state(after=last, timeout=1.0)
            except protocol.MavlinkError:
                continue
            last = st.time
            rows.append((st.time, *st.position, st.speed))

    threading.Thread(target=sample, daemon=True).start()
    cmd = [sys.executable, "-m", "ugvlearn", "drive", "--connect", url, "--goal",
           f"{goal[0]:.2f},{goal[1]:.2f}", "--fixed", "3,6", "--out",
           os.path.join(workdir, "stop")]
    if how == "max-time":
        cmd += ["--max-time", "10"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if how == "ctrl-c":
        time.sleep(10.0 + 3.0)                 # about 10 s of driving after the start-up
        t_stop = time.monotonic()
        proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    time.sleep(1.0)
    done.set()
    mode, armed = watch.mode, watch.armed
    watch.close()
    r = np.array(rows)
    if how == "max-time":                     # the stop began where the last fall began
        k = int(np.nonzero(r[:, 3] >= 0.2)[0][-1])
        while k > 0 and r[k - 1, 3] > r[k, 3] + 0.01:      # falling, sample by sample
            k -= 1
        t_stop = r[k, 0]
    after = r[r[:, 0] >= t_stop]
    v0 = float(after[0, 3])
    i = int(np.argmax(after[:, 3] < 0.2))
    dist = float(np.sum(np.hypot(*np.diff(after[:i + 1, 1:3], axis=0).T)))
    return dict(how=how, exit=proc.returncode, v0=v0, dist=dist, seconds=after[i, 0] - t_stop,
                braking=v0 ** 2 / 2.0, top_after=float(after[:, 3].max()), mode=mode,
                armed=armed, output=out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", help="the autopilot, e.g. tcp:127.0.0.1:5760")
    ap.add_argument("--simrover", action="store_true", help="drive simrover alone")
    ap.add_argument("--twin", action="store_true", help="also drive each course on simrover")
    ap.add_argument("--angles", default="0,45,90,135,180")
    ap.add_argument("--modes", default="0,1,2", help="indices into fixed 1.5,6 / 3,6 / policy")
    ap.add_argument("--stops", metavar="MONITOR", help="instead: stop a drive by Ctrl-C and by "
                    "--max-time, watched on this second link (SITL: tcp:127.0.0.1:5762)")
    args = ap.parse_args(argv)
    if args.stops:
        print("| stopped by | exit | speed m/s | distance to < 0.2 m/s | seconds | braking "
              "distance at 1 m/s^2 | top speed after | then |")
        print("|---" * 8 + "|")
        with tempfile.TemporaryDirectory() as work:
            for how in ("ctrl-c", "max-time"):
                r = stop_run(args.connect, args.stops, how, work)
                print(f"| {how} | {r['exit']} | {r['v0']:.2f} | {r['dist']:.2f} m | "
                      f"{r['seconds']:.2f} | {r['braking']:.2f} m | {r['top_after']:.2f} | "
                      f"{r['mode']}, {'armed' if r['armed'] else 'disarmed'} |", flush=True)
        return 0
    if not args.connect and not args.simrover:
        ap.error("give --connect URL or --simrover")
    angles = [float(a) for a in args.angles.split(",")]
    modes = [MODES[int(i)] for i in args.modes.split(",")]
    print("| angle | mode | map | exit | travel s | end error m | end speed | top speed | "
          "cross-track m | clearance m |" + (" twin travel s | time diff | speed corr |"
                                              if args.twin else ""))
    print("|---" * (13 if args.twin else 10) + "|")
    with tempfile.TemporaryDirectory() as work:
        for use_map in (False, True):
            for mode in modes:
                for angle in angles:
                    if args.simrover:
                        wm_pose = ((0.0, 0.0), math.radians(95), 0.0)
                        with tcp_simrover(sim_maps.course_map((0.0, 0.0), wm_pose[1],
                                                       math.radians(angle), 15.0,
                                                       0.06 if use_map else 0.0,
                                                       int(angle))) as (_, url):
                            row = run_course(url, angle, mode, use_map, work, pose=wm_pose)
                    else:
                        pose = read_pose(args.connect)
                        row = run_course(args.connect, angle, mode, use_map, work, pose=pose)
                    name = "policy" if mode.startswith("policy") else mode[6:]
                    line = (f"| {angle:.0f} | {name} | {'map' if use_map else 'open'} | "
                            f"{row['exit']} | {row['travel']:.2f} | {row['end_error']:.2f} | "
                            f"{row['end_speed']:.2f} | {row['top_speed']:.2f} | "
                            f"{row['cross_track']:.3f} | {row['clearance']:.2f} |")
                    if args.twin and not args.simrover:
                        twin = twin_run(row, pose, angle, mode, use_map, work)
                        diff = (twin["travel"] - row["travel"]) / row["travel"]
                        corr = speed_correlation(row["track"], twin["track"])
                        line += f" {twin['travel']:.2f} | {diff:+.1%} | {corr:.3f} |"
                    print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
