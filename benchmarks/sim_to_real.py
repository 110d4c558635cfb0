"""The paper's real-world test (§V-C, Fig. 9-10) on an autopilot, and its sim-to-real check
(§V-D, Fig. 11) against the training env: drive, replay in the env, report.

    python benchmarks/sim_to_real.py drive --connect tcp:127.0.0.1:5760 --policy RUN --out DIR
    python benchmarks/sim_to_real.py drive --simrover --policy RUN --out DIR   # no autopilot
    python benchmarks/sim_to_real.py env --policy RUN --out DIR
    python benchmarks/sim_to_real.py report DIR          # the table and the three figures
    python benchmarks/sim_to_real.py spread --policy RUN # the env against itself, no vehicle

``drive`` drives each of the three courses (``ugvlearn.autopilot.sim_to_real.COURSES``)
``--runs`` times in each mode -- the policy, the baseline (1.5, 6) and a fixed setting at each
of the policy's v_max levels (or each end of its v_max range) -- with ``ugvlearn drive`` as a
user runs it (``--map`` the course, laid out ahead of wherever the rover stands, ``--out`` the
record), modes interleaved run by run. The autopilot is started beforehand as its own
documentation says; for ArduPilot Rover SITL with ``ugvlearn/data/ardupilot/ugvlearn.parm``
among its defaults (the limits the drive reads are checked against the file's).
``--simrover`` drives ``ugvlearn simrover --autopilot ardupilot`` instead, with the same
parameters (what CI runs). ``env`` drives every recorded course in the training env from the
same start: the policy's twin runs.
``report`` prints the table, writes it to ``DIR/sim_to_real.md`` and draws
``DIR/fig9_paths.png``, ``fig10_profiles.png`` and ``fig11_sim_to_real.png``.

``spread`` asks, before any vehicle is driven, how far the env agrees with itself: it drives
each course ``--starts`` times from starts a few centimetres and a degree apart (``--jitter``,
``--yaw-jitter``) and prints the mean and least speed correlation between those runs. Where a
policy's choice flips on such a difference, its twins on the vehicle cannot agree better.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import numpy as np  # noqa: E402
from rover_helpers import drive_cli, read_pose, tcp_simrover  # noqa: E402

from ugvlearn import env, guided  # noqa: E402
from ugvlearn.autopilot import mapfile  # noqa: E402
from ugvlearn.autopilot import sim_to_real as s2r  # noqa: E402
from ugvlearn.autopilot.drive.policy import load_policy, load_run_env  # noqa: E402
from ugvlearn.autopilot.simrover.vehicle import SimRoverConfig  # noqa: E402
from ugvlearn.episodes import fixed_setting_config  # noqa: E402


def modes_of(policy: str) -> dict:
    """mode name -> None (the policy) or a fixed (v_max, a_max): the policy, the baseline and
    a fixed setting at each of the policy's levels (a policy without levels: at each end of
    its v_max range)."""
    cfg = load_run_env(policy)
    levels = cfg.v_max_choices if cfg else ()
    return {**s2r.MODES, **s2r.level_modes(levels)}


def drive_one(url: str | None, course: str, mode: str, fixed, policy: str, rec_dir: str,
              params: guided.ArduRoverParams) -> int:
    """One drive of ``course`` into ``rec_dir``: on the autopilot at ``url`` (the course laid
    out ahead of the rover), or on a fresh ArduPilot-flavoured simrover (``url`` None)."""
    os.makedirs(rec_dir, exist_ok=True)
    how = ["--policy", policy] if fixed is None else ["--fixed", f"{fixed[0]:g},{fixed[1]:g}"]
    label = f"{course} / {mode} / {os.path.basename(rec_dir)}"

    def run(u: str, wm) -> int:
        mapfile.save_map(os.path.join(rec_dir, "course.npz"), wm)
        proc = drive_cli(["--connect", u, "--map", os.path.join(rec_dir, "course.npz"),
                          "--out", rec_dir, "--label", label, "--max-time", "90",
                          "--wait-ready", "120", *how], timeout=300)
        said = [ln for ln in proc.stdout.splitlines() if "travel time" in ln] or [proc.stdout]
        print(f"{label}: exit {proc.returncode}; {said[-1].strip()}", flush=True)
        return proc.returncode

    if url is not None:
        p, yaw, _ = read_pose(url)
        return run(url, s2r.course_map(course, p, yaw))
    wm = s2r.course_map(course, (0.0, 0.0), 0.0)
    with tcp_simrover(wm, SimRoverConfig(autopilot="ardupilot", ardupilot=params,
                                         gcs_failsafe=True, gcs_timeout=2.0)) as (_, u):
        return run(u, wm)


def cmd_drive(args) -> None:
    params = guided.params_from(guided.read_parm(args.params))
    modes = modes_of(args.policy)
    if args.modes:
        unknown = set(args.modes) - set(modes)
        if unknown:
            raise SystemExit(f"unknown modes {sorted(unknown)}; this policy's: {list(modes)}")
        modes = {m: modes[m] for m in args.modes}
    world_name = "simrover" if args.simrover else args.world
    for course in args.courses:
        for k in range(args.runs):
            for mode, fixed in modes.items():
                drive_one(None if args.simrover else args.connect, course, mode, fixed,
                          args.policy, s2r.record_dir(args.out, world_name, course, mode, k),
                          params)
    for r in s2r.read_records(args.out):
        lim = r.meta.get("limits") or {}
        off = {k: v for k, v in lim.items() if k in guided.ArduRoverParams.__annotations__
               and v is not None and not math.isclose(v, getattr(params, k), rel_tol=1e-5)}
        if off:
            print(f"warning: {r.course} / {r.mode}: the autopilot's {off} differ from "
                  f"{args.params}")
            break


def cmd_env(args) -> None:
    cfg = load_run_env(args.policy)
    n = s2r.env_twins(args.out, cfg, lambda: load_policy(args.policy), args.world)
    print(f"{n} env records under {os.path.join(args.out, 'env')}")


def cmd_report(args) -> None:
    print(s2r.report(args.dir, args.plots, args.world))


def cmd_spread(args) -> None:
    cfg = load_run_env(args.policy)
    fixed = None if args.fixed is None else (args.fixed, 6.0)
    mode = "policy" if fixed is None else f"fixed {args.fixed:g}"
    cfg = cfg if fixed is None else fixed_setting_config(cfg)
    rng = np.random.default_rng(args.seed)
    print(f"{mode} of {args.policy}: {args.starts} starts per course, "
          f"{args.jitter:g} m and {args.yaw_jitter:g} deg apart (std)")
    with tempfile.TemporaryDirectory(prefix="spread-") as root:
        for course, k in itertools.product(s2r.COURSES, range(args.starts)):
            wm = s2r.course_map(course, np.zeros(2), 0.0)
            wm = dataclasses.replace(wm, start=wm.start + rng.normal(0, args.jitter, 2),
                                     start_yaw=rng.normal(0, math.radians(args.yaw_jitter)))
            policy = load_policy(args.policy) if fixed is None else None   # fresh per episode
            s2r.env_record(s2r.record_dir(root, "env", course, mode, k), cfg, wm, policy,
                           fixed or (1.5, 6.0))
        records = s2r.read_records(root)
    for course in s2r.COURSES:
        recs = s2r.group(records, course=course)
        cs = [s2r.correlation(a, b) for a, b in itertools.combinations(recs, 2)]
        times = [r.travel_time for r in recs if r.reached]
        print(f"  {course:14s} speed correlation between runs {np.mean(cs):.3f} (least "
              f"{min(cs):.3f}); reached {len(times)}/{len(recs)}, travel time "
              f"{np.mean(times):.2f} +- {np.std(times):.2f} s")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("drive", help="drive the courses on an autopilot (or simrover)")
    d.add_argument("--connect", help="the autopilot's pymavlink URL")
    d.add_argument("--simrover", action="store_true", help="a fresh simrover per drive")
    d.add_argument("--policy", default=os.path.join(HERE, "..", "ugvlearn", "data",
                                                    "ardupilot", "run"))
    d.add_argument("--params", default=os.path.join(os.path.dirname(env.__file__),
                                                    env.AUTOPILOT_PARAMS))
    d.add_argument("--out", required=True)
    d.add_argument("--runs", type=int, default=3)
    d.add_argument("--courses", nargs="+", default=list(s2r.COURSES), choices=list(s2r.COURSES))
    d.add_argument("--modes", nargs="+", default=None,
                   help="only these modes (default: all: policy, baseline, fixed V per level)")
    d.add_argument("--world", default="sitl", help="the records' world name (default sitl)")
    d.set_defaults(func=cmd_drive)
    e = sub.add_parser("env", help="the same courses from the same starts in the training env")
    e.add_argument("--policy", default=os.path.join(HERE, "..", "ugvlearn", "data",
                                                    "ardupilot", "run"))
    e.add_argument("--out", required=True)
    e.add_argument("--world", default="sitl", help="whose records to replay (default sitl)")
    e.set_defaults(func=cmd_env)
    r = sub.add_parser("report", help="the table and the figures of the records in DIR")
    r.add_argument("dir")
    r.add_argument("--plots", default=None, help="where the table and figures go (default DIR)")
    r.add_argument("--world", default="sitl", help="the vehicle's world name (default sitl)")
    r.set_defaults(func=cmd_report)
    sp = sub.add_parser("spread", help="the env against itself: each course from nearby starts")
    sp.add_argument("--policy", default=os.path.join(HERE, "..", "ugvlearn", "data",
                                                     "ardupilot", "run"))
    sp.add_argument("--fixed", type=float, default=None, metavar="V",
                    help="a fixed v_max (a_max 6) in the policy's env instead of the policy")
    sp.add_argument("--starts", type=int, default=4)
    sp.add_argument("--jitter", type=float, default=0.05, help="m, std of the start (0.05)")
    sp.add_argument("--yaw-jitter", type=float, default=1.0, help="deg, std (1.0)")
    sp.add_argument("--seed", type=int, default=0)
    sp.set_defaults(func=cmd_spread)
    args = ap.parse_args(argv)
    if args.cmd == "drive" and not (args.connect or args.simrover):
        ap.error("drive needs --connect URL or --simrover")
    args.func(args)


if __name__ == "__main__":
    main()
