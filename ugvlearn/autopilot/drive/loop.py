"""The deploy loop behind ``ugvlearn drive``: the trained policy (or fixed limits) on a rover.

Read :func:`drive` first. Every ``control_period`` (the env's step, 0.3 s), with the env's own
step functions (:func:`probe.o_plan`, :func:`probe.o_verdict`, :func:`env.render_observation`,
:func:`env.action_to_params`, :func:`env.plan_from`):

1. telemetry -> :class:`~ugvlearn.autopilot.mavlink.client.VehicleState` (world frame);
2. known map: a given map file revealed within ``sensing_range`` (like ``world.KnownMap``),
   or the obstacles seen in OBSTACLE_DISTANCE accumulated on a grid (:class:`ScanMap`);
3. observation -> policy -> (v_max, a_max) (``--fixed`` skips the policy), then capped by
   what the autopilot allows (:func:`plan_caps`, the env's "ardupilot" caps too); the
   start-up says in one line what the policy can still choose where a cap bites, and every
   progress line shows the limits the planner was given;
4. replan from the rover's (p, v) and the previous plan's acceleration on the known map
   inflated by the rover radius -> trajectory -> :meth:`RoverClient.follow` (streamed at
   20 Hz by the client; the trajectory's time 0 is the instant of the telemetry sample it
   was planned from).

Inside ``goal_radius`` it stops; the drive has reached the goal only once the rover stands
still inside the radius (if it stops outside, it plans on). A rover within its radius of a
known obstacle has collided, and a drive without an "ok" plan for ``no_plan_timeout``
seconds stops ("no plan from here"). Every way out -- the goal, a collision, no plan, the
time limit, a watchdog stop, Ctrl-C -- ends in the client's stop sequence (zero velocity,
HOLD, disarm); ``ugvlearn drive`` treats SIGTERM and SIGHUP as a Ctrl-C, and hears a Ctrl-C
even where its shell had it ignored (:mod:`ugvlearn.autopilot.drive.signals`). With ``--out
DIR`` the drive is recorded there: the track (:data:`TRACK_COLUMNS`) at the telemetry rate
and ``drive.json`` (:func:`write_record`). The same loop drives ``ugvlearn simrover`` and a
real rover.

``ugvlearn drive`` exits with one of :data:`EXIT_CODES`, and prints one line for each error.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from ugvlearn import guided
from ugvlearn.autopilot import mapfile
from ugvlearn.autopilot.drive.known_maps import FileMap, ScanMap, shift_map
from ugvlearn.autopilot.drive.policy import env_config_for, load_policy, load_run_env
from ugvlearn.autopilot.drive.signals import stop_on_signals
from ugvlearn.autopilot.mavlink import client as mavlink
from ugvlearn.autopilot.mavlink import protocol, setpoints
from ugvlearn.autopilot.mavlink.link import load_signing_key
from ugvlearn.autopilot.mavlink.stop import StopReport
from ugvlearn.env import EnvConfig, action_to_params, plan_from, render_observation
from ugvlearn.planner import PlannerConfig
from ugvlearn.plumbing.atomic import write_json_atomic
from ugvlearn.probe import o_plan, o_verdict, probe_plans

EXIT_CODES = {0: "goal reached, rover stopped inside the goal radius",
              1: "goal not reached in --max-time (rover stopped)",
              2: "bad arguments or unreadable files",
              3: "no link: connection refused, no heartbeat, no position, or not a rover",
              4: "the vehicle refused to arm or to change mode",
              5: "stopped by a fault during the drive (stale telemetry, lost link, geofence)",
              6: "the stop could not be confirmed: HOLD or disarm not acknowledged",
              7: "collision: the rover came within its radius of a known obstacle (stopped)",
              8: "no plan from here: the planner found no safe plan for no_plan_timeout s "
                 "(stopped)",
              129: "SIGHUP (terminal closed); rover stopped",
              130: "interrupted (Ctrl-C, SIGINT); rover stopped",
              143: "SIGTERM (kill); rover stopped"}
"""What each exit status of ``ugvlearn drive`` means."""


@dataclass(frozen=True)
class DriveConfig:
    """The deploy loop's parameters (defaults: the env's)."""

    env: EnvConfig = field(default_factory=EnvConfig)
    """Observation size / resolution and the action -> (v_max, a_max) ranges."""
    control_period: float | None = None
    """Seconds between two replans (None: ``env.control_period``, 0.3 s)."""
    goal_radius: float | None = None
    """The goal counts as reached within this many metres (None: the env's, 0.5 m)."""
    max_time: float = 120.0
    """Give up (stop, hold, disarm) after this many seconds of driving."""
    scan_margin: float = 15.0
    """A :class:`ScanMap` covers the start-goal bounding box grown by this many metres."""
    planner: PlannerConfig | None = None
    """Planner parameters (None: the planner's own, as in the env)."""
    accel_share: float = 0.75
    """Plans use this share of the autopilot's acceleration limit: its speed target ramps at
    exactly the limit and its speed loop lags behind, so a plan at the limit arrives too fast
    (on ArduPilot SITL a 1 m/s^2 plan entered the goal at 1.5 m/s and overshot by 0.6 m)."""
    clearance_margin: float = 0.1
    """The planner's map is inflated by the rover's radius plus this many metres: on a real
    autopilot the rover tracks its plan only to a few centimetres, and plans may skim the
    inflated obstacles."""
    sensing_margin: float = 1.5
    """Plans stop this many metres short of the sensing range: v_max <= sqrt(2 d (range -
    margin)) at the autopilot's deceleration d, so that an obstacle seen at the edge of the
    range can still be stopped for."""
    ready_timeout: float = 0.0
    """Seconds to keep waiting for position telemetry and retrying a refused arming (an
    ArduPilot EKF settles ~20-60 s after boot)."""
    progress_period: float = 1.0
    """Seconds between two progress lines (0: silent)."""
    no_plan_timeout: float = 5.0
    """Stop ("no plan from here") after this many seconds without an "ok" plan."""
    return_speed: float = 1.5
    """Once the rover has been inside the goal radius, every plan is made at this v_max (and
    a_max 6), whatever the policy or ``--fixed`` asks: a rover that overshot the goal comes
    back slowly and stops inside. (The env ends an episode on entering the radius, so the
    policy never learned to stop; on SITL at 8 / 10 m/s^2 a rover that came back at the
    policy's 4.4 m/s overshot again, four times in 16 s.)"""

    @property
    def period(self) -> float:
        """The control period in seconds."""
        return self.env.control_period if self.control_period is None else self.control_period

    @property
    def inflation(self) -> float:
        """Metres the planner's map is inflated by: the rover's radius + ``clearance_margin``."""
        return self.env.rover.radius + self.clearance_margin

    @property
    def radius(self) -> float:
        """The goal radius in metres."""
        return self.env.world.goal_radius if self.goal_radius is None else self.goal_radius


# ------------------------------------------------------------------------------- limits
def plan_caps(client: mavlink.RoverClient, sensing_range: float | None,
              config: DriveConfig) -> tuple[list, list]:
    """What bounds the plans on this autopilot: ([(v cap m/s, why)], [(a cap m/s^2, why)]),
    from the client's ``max_speed`` and :func:`guided.plan_caps` of the autopilot's limits
    (the env's "ardupilot" vehicle is capped by the same function)."""
    lim = client.limits
    speed = [(client.config.max_speed, "--max-speed")]
    if lim.speed:
        speed.append((lim.speed, "the autopilot's speed limit"))
    if lim.decel and sensing_range:
        v, _ = guided.plan_caps(None, None, lim.decel, sensing_range, config.accel_share,
                                config.sensing_margin)
        speed.append((v, f"stopping within the {sensing_range:g} m sensing range (less "
                         f"{config.sensing_margin:g} m) at {config.accel_share:g} x the "
                         f"deceleration {lim.decel:g} m/s^2"))
    accel = []
    if lim.accel:
        accel.append((config.accel_share * lim.accel,
                      f"{config.accel_share:g} x the acceleration {lim.accel:g} m/s^2"))
    return speed, accel


def plan_limits(v_max: float, a_max: float, client: mavlink.RoverClient,
                sensing_range: float | None, config: DriveConfig) -> tuple[float, float]:
    """(v, a) the planner gets for the chosen (v_max, a_max): each no higher than any of
    :func:`plan_caps`."""
    speed, accel = plan_caps(client, sensing_range, config)
    return min([v_max] + [c for c, _ in speed]), min([a_max] + [c for c, _ in accel])


def choices_line(policy_env, fixed, client, sensing_range, config) -> str | None:
    """One line saying what the policy (or ``fixed``) can still choose where a cap falls
    below a value it can choose; None where no cap does. ``policy_env``: the policy's
    EnvConfig (None: ``fixed``)."""
    speed, accel = plan_caps(client, sensing_range, config)
    v_cap, v_why = min(speed, default=(math.inf, ""))
    a_cap, a_why = min(accel, default=(math.inf, ""))
    if policy_env is None:
        who, vs, a_lo, a_hi = "fixed", [float(fixed[0])], float(fixed[1]), float(fixed[1])
    else:
        who = "the policy"
        vs = list(policy_env.v_max_choices)
        a_lo, a_hi = policy_env.a_max_range
    parts = []
    if max(vs) > v_cap:
        kept = sorted({round(min(v, v_cap), 2) for v in vs})
        what = "levels" if policy_env is not None and policy_env.v_max_levels else "v_max"
        parts.append(f"{who}'s {what} {', '.join(f'{v:g}' for v in vs)} m/s plan at "
                     f"{', '.join(f'{v:g}' for v in kept)} m/s (cap {v_cap:.2f} m/s: {v_why})")
    if a_hi > a_cap:
        kept = sorted({round(min(a, a_cap), 2) for a in (a_lo, a_hi)})
        parts.append(f"a_max {a_lo:g}-{a_hi:g} m/s^2 plans at "
                     f"{'-'.join(f'{a:g}' for a in kept)} m/s^2 (cap {a_cap:.2f}: {a_why})")
    if not parts:
        return None
    n = len({round(min(v, v_cap), 2) for v in vs})
    return "caps: " + "; ".join(parts) + f"; {who} can still choose {n} speed(s)"


def distance_to_curve(traj, p: np.ndarray, dt: float = 0.05) -> float:
    """Metres from ``p`` (2,) to the trajectory's curve (sampled every ``dt`` s)."""
    t = np.append(np.arange(0.0, traj.duration, dt), traj.duration)
    return float(np.min(np.hypot(*(traj.position(t) - p).T)))


# ------------------------------------------------------------------------------ the loop
@dataclass
class DriveReport:
    """What a drive did.

    Attributes:
        outcome: "goal" (stopped inside ``goal_radius``), "timeout", "collision" (within the
            rover's radius of a known obstacle), "no_plan" (no "ok" plan for
            ``no_plan_timeout`` s), "fault" or "interrupted".
        travel_time: seconds from the first setpoint until first within ``goal_radius``
            (nan if never).
        final_error: metres from the goal after stopping.
        track: (k, len(TRACK_COLUMNS)) rows of :data:`TRACK_COLUMNS`.
        steps: number of replans. statuses: planner status -> count.
        fault: the watchdog's message, if any.
        stop: the client's ``StopReport`` of the final stop.
    """

    outcome: str
    travel_time: float
    final_error: float
    track: np.ndarray
    steps: int
    statuses: dict
    fault: str | None = None
    stop: StopReport | None = None

    @property
    def min_clearance(self) -> float:
        """Metres from the rover's centre to the nearest known obstacle, least over the drive
        (inf: none known)."""
        c = self.track[:, TRACK_COLUMNS.index("clearance")]
        return float(np.min(c)) if len(c) else math.inf


TRACK_COLUMNS = ("time", "x", "y", "vx", "vy", "speed", "yaw", "yaw_rate", "v_max", "a_max",
                 "v_plan", "a_plan", "cross_track", "cmd_speed", "clearance")
"""Columns of the track (``track.csv`` of ``--out``): s since start, world m, m/s, m/s, rad,
rad/s; the (v_max, a_max) the policy (or ``--fixed``) chose, m/s and m/s^2, and those the
planner was given (the caps applied); metres to the plan being followed, the last commanded
speed in m/s, metres to the nearest known obstacle."""


def drive(client: mavlink.RoverClient, goal, policy=None, fixed=(1.5, 6.0), known=None,
          config: DriveConfig | None = None, out_dir: str | None = None,
          print_fn=print) -> DriveReport:
    """Drive a connected rover to ``goal`` (2,) world metres; see the module docstring.

    Args:
        client: a connected :class:`~ugvlearn.autopilot.mavlink.client.RoverClient` (not yet
            armed).
        policy: ``obs (C, S, S) -> action (2,) in [-1, 1]`` (e.g. :class:`sac.EpisodePolicy`),
            or None for the ``fixed`` (v_max, a_max).
        known: a :class:`FileMap` or :class:`ScanMap` (None: a ScanMap around start and goal).
        out_dir: write the track there (``track.csv``; :func:`write_record` adds the rest).
    Returns a :class:`DriveReport`; the rover has been through the stop sequence. Errors
    before the drive (arming or mode refused) raise ``mavlink.CommandError`` and
    ``KeyboardInterrupt`` is re-raised, both after the stop sequence.
    """
    config = config or DriveConfig()
    say = print_fn or (lambda *_: None)
    goal = np.asarray(goal, dtype=float).reshape(2)
    # the speed feed-forward the rover was trained with (see mavlink.trajectory_setpoint)
    client.config = dataclasses.replace(client.config,
                                        velocity_lead=config.env.controller.speed_lookahead)
    if known is None:
        known = ScanMap.around(client.state().position, goal, config.scan_margin,
                               config.env.map.resolution, config.inflation)
    run = _Run(goal, policy, fixed, known, config)
    try:
        _announce(client, run, say)
        client.start_offboard()
        client.arm(config.ready_timeout)
        _drive_to_goal(client, run, say)
    except protocol.SafetyStop as e:
        run.outcome, run.fault = "fault", str(e)
    except KeyboardInterrupt:
        run.outcome = "interrupted"
        raise
    finally:
        report = _finish(client, run, out_dir, say)
    return report


@dataclass
class _Run:
    """What one drive knows and has done so far (:func:`drive`'s state)."""

    goal: np.ndarray
    policy: object
    fixed: tuple
    known: object
    config: DriveConfig
    rows: list = field(default_factory=list)  # the track, one row per telemetry sample
    statuses: dict = field(default_factory=dict)  # planner status -> count
    steps: int = 0  # replans
    outcome: str = "timeout"
    fault: str | None = None
    travel: float = math.nan  # seconds to the goal radius
    plan: object = None  # the _Plan being followed
    last_ok: float = 0.0  # s since start of the last "ok" plan


def _drive_to_goal(client: mavlink.RoverClient, run: _Run, say) -> None:
    """The loop of :func:`drive`, once per telemetry sample until the goal, a collision, no
    plan or the time limit: record the track; inside the goal radius brake, and end once
    stopped there; every ``period`` seconds replan (:func:`_step`) and follow the plan."""
    config = run.config
    t_start = time.monotonic()
    next_step, next_print, last, plan_t0, braking = t_start, t_start, t_start, 0.0, False
    while True:
        st = client.wait_state(after=last, timeout=2 * client.config.telemetry_timeout)
        last, t = st.time, st.time - t_start
        run.known.update(st, client.scan())
        d = _record(client, run, st, t)
        if d <= config.radius and math.isnan(run.travel):
            run.travel = t
        if d <= config.radius and not braking:
            client.stop()                     # brake inside the goal radius
            braking = True
        if braking and st.speed < client.config.stop_speed:
            if d <= config.radius:
                run.outcome = "goal"
                return
            braking = False                   # stopped outside: plan on
        if _ended(run, t, say):
            return
        if st.time >= next_step and not braking:
            policy, fixed = _chooser(run)
            run.plan = _step(client, run.known, st, run.goal, policy, fixed, run.plan,
                             st.time - plan_t0, config)
            plan_t0 = st.time
            run.statuses[run.plan.status] = run.statuses.get(run.plan.status, 0) + 1
            run.last_ok = t if run.plan.status == "ok" else run.last_ok
            client.follow(run.plan.trajectory, t0=st.time)
            run.steps += 1
            next_step = max(next_step + config.period, st.time)
        if config.progress_period and st.time >= next_print:
            next_print += config.progress_period
            say(_progress(run, st, t, d))


def _chooser(run: _Run) -> tuple:
    """(policy, fixed) for the next plan: the drive's own, or, once the rover has been inside
    the goal radius, the fixed ``(config.return_speed, 6.0)``."""
    if math.isnan(run.travel):
        return run.policy, run.fixed
    return None, (run.config.return_speed, 6.0)


def _record(client: mavlink.RoverClient, run: _Run, st, t: float) -> float:
    """Append the track's row for telemetry sample ``st`` at ``t`` s; the distance to goal."""
    plan = run.plan
    xt = math.nan if plan is None else distance_to_curve(plan.trajectory, st.position)
    chosen, planned = (plan.limits, plan.planned) if plan else ((math.nan,) * 2, (math.nan,) * 2)
    cmd = client.sent_speeds[-1] if client.sent_speeds else 0.0
    run.rows.append((t, *st.position, *st.velocity, st.speed, st.yaw, st.yaw_rate, *chosen,
                     *planned, xt, cmd, run.known.clearance(st.position)))
    return float(np.hypot(*(run.goal - st.position)))


def _ended(run: _Run, t: float, say) -> bool:
    """Whether the drive ends here: a collision, no plan for ``no_plan_timeout`` s, or
    ``max_time`` (``run.outcome`` says which; the first two say so in one line)."""
    c = run.config
    clearance = run.rows[-1][-1]
    if clearance <= c.env.rover.radius:
        run.outcome = "collision"
        say(f"COLLISION: the rover is {clearance:.2f} m from a known obstacle (its radius "
            f"{c.env.rover.radius:g} m) at ({run.rows[-1][1]:.2f}, {run.rows[-1][2]:.2f}); "
            "stopping")
        return True
    if run.steps and t - run.last_ok > c.no_plan_timeout:
        run.outcome = "no_plan"
        say(f"no plan from here: no safe plan for {t - run.last_ok:.1f} s "
            f"({run.statuses}); stopping")
        return True
    return t > c.max_time


def _progress(run: _Run, st, t: float, d: float) -> str:
    """One progress line: where, how fast, and the limits the planner was given (the
    chosen ones when a cap lowered them)."""
    chosen, planned = (run.plan.limits, run.plan.planned) if run.plan else ((math.nan,) * 2,
                                                                            (math.nan,) * 2)
    capped = "" if np.allclose(chosen, planned, equal_nan=True) else \
        f" (chose {chosen[0]:.2f}, {chosen[1]:.2f})"
    return (f"t {t:6.2f} s  pos ({st.position[0]:6.2f}, {st.position[1]:6.2f})  speed "
            f"{st.speed:4.2f}  planned v_max {planned[0]:4.2f}  a_max {planned[1]:4.2f}{capped}"
            f"  to goal {d:6.2f} m")


def _finish(client: mavlink.RoverClient, run: _Run, out_dir: str | None,
            say) -> DriveReport:
    """The stop sequence, then the track (written into ``out_dir``) and the report."""
    stop = client.stop_and_disarm("goal" if run.outcome == "goal" else run.outcome)
    track = np.array(run.rows, dtype=float).reshape(-1, len(TRACK_COLUMNS))
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        write_csv(os.path.join(out_dir, "track.csv"), track)
    try:
        err = float(np.hypot(*(run.goal - client.state().position)))
    except protocol.MavlinkError:
        err = math.nan
    report = DriveReport(run.outcome, run.travel, err, track, run.steps, run.statuses,
                         run.fault or client.fault, stop)
    if run.config.progress_period and run.rows:
        say(f"{run.outcome}: travel time {run.travel:.2f} s, final error {err:.2f} m, "
            f"{run.steps} replans {run.statuses}")
    return report


class _Plan:
    """A planner result with the (v_max, a_max) the policy (or the fixed pair) chose and
    those it was planned with (the caps applied)."""

    def __init__(self, result, limits, planned):
        self.trajectory, self.status, self.limits = result.trajectory, result.status, limits
        self.result, self.planned = result, planned


def _step(client, known, st: protocol.VehicleState, goal, policy, fixed, plan, t_plan: float,
          config: DriveConfig) -> _Plan:
    """One control step, the env's: observe -> act -> replan (module docstring)."""
    grid, cfg = known.inflated_grid(), config.env
    previous = None if plan is None else plan.result
    if policy is None:
        v_max, a_max = float(fixed[0]), float(fixed[1])
    else:
        probe, plan_at = probe_plans(cfg, lambda v, a: plan_from(
            st.position, st.velocity, goal, grid, v, a, previous, t_plan, config.planner))
        obs = render_observation(known.occupied, known.grid.resolution, st.position,
                                 st.velocity, goal, cfg, o_plan(cfg, probe),
                                 o_verdict(cfg, plan_at), known.grid.origin)
        v_max, a_max = action_to_params(policy(obs), cfg)
    v, a = plan_limits(v_max, a_max, client, known.sensing_range, config)
    result = plan_from(st.position, st.velocity, goal, grid, v, a, previous, t_plan,
                       config.planner)
    return _Plan(result, (v_max, a_max), (v, a))


def _announce(client: mavlink.RoverClient, run: _Run, say) -> None:
    """Read the autopilot's limits and failsafes and say what the drive will respect: the
    limits, and in one line what the policy can still choose where a cap bites."""
    for w in client.check_failsafes():
        say(f"warning: {w}")
    lim = client.read_limits()
    known, config = run.known, run.config
    if lim.params:
        v, a = plan_limits(math.inf, math.inf, client, known.sensing_range, config)
        say(f"autopilot limits: {lim.describe()}; planning with v_max <= {v:.2f} m/s "
            f"and a_max <= {a:.2f} m/s^2")
    line = choices_line(None if run.policy is None else config.env, run.fixed, client,
                        known.sensing_range, config)
    if line:
        say(line)
    if isinstance(known, ScanMap) and client.obstacle_distance:
        say(f"warning: no OBSTACLE_DISTANCE ({client.obstacle_distance}): without --map "
            "the planner sees no obstacles")


def write_csv(path: str, track: np.ndarray) -> None:
    """Write a track (k, len(TRACK_COLUMNS)) with a :data:`TRACK_COLUMNS` header."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(TRACK_COLUMNS)
        w.writerows([[f"{x:.4f}" for x in row] for row in track])


def read_track(path: str) -> np.ndarray:
    """The (k, len(TRACK_COLUMNS)) track of a ``track.csv`` (:func:`write_csv`)."""
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    if tuple(header) != TRACK_COLUMNS:
        raise ValueError(f"{path}: not a drive track (columns {header})")
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


# ------------------------------------------------------------------------------- the cli
def _numbers(n: int, what: str):
    def parse(text: str) -> tuple[float, ...]:
        try:
            parts = tuple(float(x) for x in text.split(","))
        except ValueError:
            parts = ()
        if len(parts) != n or not all(map(math.isfinite, parts)):
            raise argparse.ArgumentTypeError(f"expected {what}; got {text!r}")
        return parts
    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``ugvlearn drive`` (and its exit statuses, in the help's epilog)."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "exit status:\n" + "\n".join(f"  {code:3d}  {what}"
                                                 for code, what in EXIT_CODES.items())
    parser.add_argument("--connect", required=True,
                        help="pymavlink URL: tcp:127.0.0.1:5760 (ArduPilot SITL), "
                             "udpin:127.0.0.1:14550 (PX4 SITL, simrover), /dev/ttyUSB0")
    parser.add_argument("--goal", type=_numbers(2, "X,Y"), default=None, metavar="X,Y",
                        help="goal in the autopilot's local frame, metres (x east, y north; "
                             "default: the map's goal)")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--policy", default=None,
                   help="a trained run directory, or its policy.npz (its config.json is read)")
    g.add_argument("--fixed", type=_numbers(2, "V,A"), default=None, metavar="V,A",
                   help="fixed v_max,a_max (default 1.5,6.0: the paper's baseline)")
    parser.add_argument("--map", default=None,
                        help="map .npz (as simrover --save-map); default: OBSTACLE_DISTANCE")
    m = parser.add_mutually_exclusive_group()
    m.add_argument("--map-offset", type=_numbers(2, "DX,DY"), default=None, metavar="DX,DY",
                   help="where the map's (0, 0) lies in the autopilot's local frame, metres")
    m.add_argument("--map-at-rover", action="store_true",
                   help="place the map so that its start is where the rover is")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="record the drive in DIR: track.csv (TRACK_COLUMNS) and "
                             "drive.json (what was driven, how it ended); default: no files")
    parser.add_argument("--max-time", type=float, default=120.0, metavar="S",
                        help="stop after S s of driving (default 120)")
    parser.add_argument("--max-speed", type=float, default=4.5, help="setpoint clamp, m/s")
    parser.add_argument("--geofence", type=_numbers(4, "X0,X1,Y0,Y1"), default=None,
                        metavar="X0,X1,Y0,Y1",
                        help="world metres (default: the known map's extent)")
    parser.add_argument("--wait-ready", type=float, default=0.0, metavar="S",
                        help="keep waiting up to S s for position telemetry and retry a "
                             "refused arming (ArduPilot's EKF settles 20-60 s after boot)")
    parser.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                        help="seconds to wait for the vehicle's heartbeat (default 10)")
    parser.add_argument("--stop-deadline", type=float, default=15.0, metavar="S",
                        help="seconds the stop sequence keeps trying to get HOLD and disarm "
                             "confirmed, also over a lost link (default 15)")
    parser.add_argument("--label", default=None,
                        help="a name for the drive, kept in drive.json (e.g. course and run)")
    parser.add_argument("--baud", type=int, default=57600)
    parser.add_argument("--signing-key", default=None, help="file with a MAVLink 2 key")


def run(args: argparse.Namespace) -> int:
    """``ugvlearn drive``: one line per error, an exit status of :data:`EXIT_CODES`."""
    try:
        wm = mapfile.load_map(args.map) if args.map else None
        policy = load_policy(args.policy) if args.policy else None
        run_env = load_run_env(args.policy) if args.policy else None
        key = load_signing_key(args.signing_key)
    except (OSError, ValueError, KeyError) as e:
        print(f"ugvlearn drive: error: {e}")
        return 2
    if args.goal is None and wm is None:
        print("ugvlearn drive: error: --goal X,Y is needed without a --map")
        return 2
    config = DriveConfig(max_time=args.max_time, ready_timeout=args.wait_ready)
    if policy is not None:
        if run_env is None:
            print(f"warning: no config.json beside {args.policy!r}: the env config is guessed "
                  "from the policy's input shape (give the run directory)")
        env = run_env or env_config_for(policy)
        config = dataclasses.replace(config, env=env)
    cc = mavlink.ClientConfig(baud=args.baud, max_speed=args.max_speed,
                        connect_timeout=args.connect_timeout, stop_deadline=args.stop_deadline)
    if not logging.getLogger().handlers:           # the watchdog's alarms, one line each
        logging.basicConfig(level=logging.WARNING, format="ugvlearn drive: %(message)s")
    client = mavlink.RoverClient(args.connect, cc, signing_key=key)
    with stop_on_signals() as caught:       # Ctrl-C, kill, hang-up: all end in a stop
        try:
            try:
                client.connect(config.ready_timeout)
            except protocol.MavlinkError as e:
                print(f"ugvlearn drive: {e}")
                return 3
            with client:
                report = _run_connected(client, args, wm, policy, config)
        except KeyboardInterrupt:
            print(f"interrupted ({caught.name}): " + (
                client.stop_report.describe() if client.stop_report
                else "while connecting; nothing was commanded"))
            return caught.exit_status
        except protocol.CommandError as e:
            print(f"ugvlearn drive: {e}")
            return 4
        except protocol.MavlinkError as e:
            print(f"ugvlearn drive: {e}")
            return 5
    if report.stop is not None:
        print(report.stop.describe())
    status = exit_status(report)
    if args.out:
        write_record(args.out, args, report, status, client)
        print(f"drive recorded in {args.out}")
    return status


def exit_status(report: DriveReport) -> int:
    """The :data:`EXIT_CODES` status of a finished drive."""
    if report.stop is not None and not report.stop.confirmed:
        return 6
    return {"goal": 0, "fault": 5, "collision": 7, "no_plan": 8}.get(report.outcome, 1)


def write_record(out_dir: str, args, report: DriveReport, status: int, client) -> None:
    """``out_dir/drive.json``: what was driven (the command line's choices, the autopilot and
    its limits), how it ended and its figures, beside the ``track.csv`` the drive wrote."""
    rec = {"format": "ugvlearn.drive/1", "connect": args.connect, "map": args.map,
           "goal": None if args.goal is None else list(args.goal),
           "mode": "policy" if args.policy else "fixed", "policy": args.policy,
           "fixed": list(args.fixed or (1.5, 6.0)), "label": args.label,
           "autopilot": client.flavour, "limits": client.limits.params,
           "max_speed": args.max_speed, "outcome": report.outcome, "exit_status": status,
           "travel_time": report.travel_time, "final_error": report.final_error,
           "min_clearance": report.min_clearance, "replans": report.steps,
           "statuses": report.statuses}
    write_json_atomic(os.path.join(out_dir, "drive.json"),
                      {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                       for k, v in rec.items()})


def _run_connected(client: mavlink.RoverClient, args, wm, policy, config) -> DriveReport:
    """Place the map, choose the goal, known map and geofence for :func:`run`; then drive."""
    st = client.state()
    known = None
    if wm is not None:
        if args.map_at_rover:
            wm = shift_map(wm, st.position - wm.start)
        elif args.map_offset is not None:
            wm = shift_map(wm, args.map_offset)
        known = FileMap.for_world(wm.grid, config.env.world, config.inflation)
    goal = np.asarray(args.goal if args.goal is not None else wm.goal, dtype=float)
    if known is None:
        known = ScanMap.around(st.position, goal, config.scan_margin,
                               config.env.map.resolution, config.inflation)
    fence = args.geofence or known.grid.extent
    if not setpoints.inside_fence(st.position, fence) or not setpoints.inside_fence(goal, fence):
        raise protocol.MavlinkError(f"the rover {np.round(st.position, 2)} or the goal "
                             f"{np.round(goal, 2)} is outside the geofence / map {fence} "
                             "(place the map with --map-offset or --map-at-rover)")
    client.config = dataclasses.replace(client.config, geofence=tuple(fence))
    return drive(client, goal, policy, args.fixed or (1.5, 6.0), known, config, args.out)


def join_negative_values(argv: list[str]) -> list[str]:
    """``--goal -10,3`` -> ``--goal=-10,3``: argparse takes a value that starts with '-'
    and is not a plain number for an option, so numeric lists are joined to their flag."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if (a.startswith("--") and "=" not in a and i + 1 < len(argv)
                and argv[i + 1][:1] == "-" and _is_number_list(argv[i + 1])):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _is_number_list(text: str) -> bool:
    try:
        [float(x) for x in text.split(",")]
    except ValueError:
        return False
    return True
