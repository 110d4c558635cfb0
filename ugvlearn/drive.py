"""The deploy loop behind ``ugvlearn drive``: the trained policy (or fixed limits) on a rover.

Every ``control_period`` (the env's step, 0.25 s), exactly as in ``ParamControlEnv.step``:

1. telemetry -> :class:`~ugvlearn.mavlink.VehicleState` (world frame);
2. known map: a given map file revealed within ``sensing_range`` (like ``world.KnownMap``),
   or the obstacles seen in OBSTACLE_DISTANCE accumulated on a grid (:class:`ScanMap`);
3. observation (``env.render_observation``) -> policy -> (v_max, a_max) (``--fixed`` skips
   the policy);
4. ``planner.replan`` from the rover's (p, v, a) on the known map inflated by the rover
   radius -> trajectory -> :meth:`RoverClient.follow` (streamed at 20 Hz by the client; the
   trajectory's time 0 is the instant of the telemetry sample it was planned from).

It stops at the goal (within ``goal_radius``), holds and disarms; Ctrl-C, a planner error or a
watchdog stop also end in stop + hold + disarm. A CSV track (time, position, velocity, yaw
rate, v_max, a_max) is written at the telemetry rate. The same loop drives ``ugvlearn
simrover`` and a real rover: that is the project's form of the paper's zero-shot sim-to-real.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from ugvlearn import env as E
from ugvlearn import mavlink as M
from ugvlearn import planner as P
from ugvlearn import world as W
from ugvlearn.grid import OccupancyGrid


@dataclass(frozen=True)
class DriveConfig:
    """The deploy loop's parameters (defaults: the env's)."""

    env: E.EnvConfig = field(default_factory=E.EnvConfig)
    """Observation size / resolution and the action -> (v_max, a_max) ranges."""
    control_period: float | None = None
    """Seconds between two replans (None: ``env.control_period``, 0.25 s)."""
    goal_radius: float | None = None
    """The goal counts as reached within this many metres (None: the env's, 0.5 m)."""
    max_time: float = 120.0
    """Give up (stop, hold, disarm) after this many seconds of driving."""
    settle_time: float = 3.0
    """After reaching the goal, seconds allowed to come to a stop before hold + disarm."""
    scan_margin: float = 15.0
    """A :class:`ScanMap` covers the start-goal bounding box grown by this many metres."""
    planner: P.PlannerConfig | None = None
    """Planner parameters (None: the planner's own, as in the env)."""
    progress_period: float = 1.0
    """Seconds between two progress lines (0: silent)."""

    @property
    def period(self) -> float:
        """The control period in seconds."""
        return self.env.control_period if self.control_period is None else self.control_period

    @property
    def radius(self) -> float:
        """The goal radius in metres."""
        return self.env.world.goal_radius if self.goal_radius is None else self.goal_radius


# ----------------------------------------------------------------------------- known maps
class FileMap:
    """A known map revealed from a given true map as the env's sensor would: within
    ``sensing_range``, and optionally a field of view ``fov`` (radians) and line of sight,
    as in :class:`world.WorldConfig` (defaults: the paper's all-around perception)."""

    def __init__(self, grid: OccupancyGrid, sensing_range: float, rover_radius: float,
                 fov: float = 2 * math.pi, line_of_sight: bool = False):
        self.known = W.KnownMap(grid, sensing_range, rover_radius, fov, line_of_sight)
        self.grid_like = grid

    @classmethod
    def for_world(cls, grid: OccupancyGrid, world: W.WorldConfig, rover_radius: float):
        """The sensor of ``world`` (range, field of view, line of sight) on ``grid``."""
        return cls(grid, world.sensing_range, rover_radius, world.sensing_fov,
                   world.line_of_sight)

    def update(self, state: M.VehicleState, scan: M.ObstacleScan | None) -> None:
        """Reveal what the sensor sees from the rover's pose (the scan is unused)."""
        self.known.sense(state.position, state.yaw)

    @property
    def occupied(self) -> np.ndarray:
        return self.known.occupied

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.grid_like.origin)

    @property
    def resolution(self) -> float:
        return self.grid_like.resolution

    def inflated_grid(self) -> OccupancyGrid:
        return self.known.inflated_grid


class ScanMap:
    """Obstacles seen in OBSTACLE_DISTANCE accumulated on a grid (never forgotten).

    Args:
        extent: (x_min, x_max, y_min, y_max) world metres covered (beyond: occupied).
        resolution: metres per cell. rover_radius: inflation for the planner, metres.
    """

    def __init__(self, extent, resolution: float, rover_radius: float):
        x0, x1, y0, y1 = extent
        nx, ny = int(math.ceil((x1 - x0) / resolution)), int(math.ceil((y1 - y0) / resolution))
        self.grid = OccupancyGrid(np.zeros((ny, nx), dtype=bool), resolution, (x0, y0))
        self.rover_radius = rover_radius
        self._inflated = None
        self._last_scan = None

    @classmethod
    def around(cls, start, goal, margin: float, resolution: float, rover_radius: float):
        """A map covering the start-goal bounding box grown by ``margin`` metres."""
        lo = np.minimum(start, goal) - margin
        hi = np.maximum(start, goal) + margin
        lo = np.floor(lo / resolution) * resolution
        return cls((lo[0], hi[0], lo[1], hi[1]), resolution, rover_radius)

    def update(self, state: M.VehicleState, scan: M.ObstacleScan | None) -> None:
        """Mark the cells of the scan's hits (each scan once)."""
        if scan is None or scan is self._last_scan:
            return
        self._last_scan = scan
        hits = scan.hits_world(state.position, state.yaw)
        cells = self.grid.to_cell(hits)
        cells = cells[self.grid.in_bounds(cells)]
        new = ~self.grid.occupied[cells[:, 1], cells[:, 0]]
        if new.any():
            self.grid.occupied[cells[:, 1], cells[:, 0]] = True
            self._inflated = None

    @property
    def occupied(self) -> np.ndarray:
        return self.grid.occupied

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.grid.origin)

    @property
    def resolution(self) -> float:
        return self.grid.resolution

    def inflated_grid(self) -> OccupancyGrid:
        if self._inflated is None:
            self._inflated = self.grid.inflate(self.rover_radius)
        return self._inflated


# ------------------------------------------------------------------------------- policies
def load_policy(run: str):
    """An :class:`sac.EpisodePolicy` (deterministic) from a run directory written by
    ``ugvlearn train`` (its ``policy.npz``) or from a checkpoint ``.npz``."""
    from ugvlearn.sac import EpisodePolicy, SACAgent

    path = os.path.join(run, "policy.npz") if os.path.isdir(run) else run
    if not os.path.exists(path):
        raise FileNotFoundError(f"no trained policy at {path!r} (is the run finished?)")
    return EpisodePolicy(SACAgent.load(path))


def env_config_for(policy, base: E.EnvConfig | None = None) -> E.EnvConfig:
    """The env config whose observation matches the policy's input (C, S, S): the paper's
    8.4 m window at 8.4 / S metres per cell (S = 84: 0.1 m; the laptop preset's 42: 0.2 m),
    and the ``o_plan`` channel if C = 3 (``base.plan_horizon``, else ``env.PLAN_HORIZON``)."""
    base = base or E.EnvConfig()
    c, s = int(policy.agent.obs_shape[0]), int(policy.agent.obs_shape[-1])
    if c not in (2, 3):
        raise ValueError(f"the policy expects {c} observation channels; the rover's "
                         "observation has 2 or 3")
    horizon = 0.0 if c == 2 else (base.plan_horizon or E.PLAN_HORIZON)
    return dataclasses.replace(base, obs_size=s, obs_resolution=round(8.4 / s, 6),
                               plan_horizon=horizon)


def choose_limits(policy, known, state: M.VehicleState, goal: np.ndarray,
                  fixed: tuple[float, float], config: DriveConfig,
                  plan: tuple | None = None) -> tuple[float, float]:
    """(v_max m/s, a_max m/s^2): from ``policy(observation)`` or the fixed pair.
    ``plan``: what ``o_plan`` draws (world metres): ``env.plan_trace`` of the plan being
    followed, or ``env.probe_trace`` of the full-speed probe when ``config.env.plan_probe``."""
    if policy is None:
        return float(fixed[0]), float(fixed[1])
    o = known.origin
    plan = None if plan is None else (plan[0] - o, plan[1])
    obs = E.render_observation(known.occupied, known.resolution, state.position - o,
                               state.velocity, goal - o, config.env, plan)
    return E.action_to_params(policy(obs), config.env)


def plan_state(state: M.VehicleState, a_lon: float) -> P.PlanState:
    """The planner's (p, v, a) from telemetry: a = a_lon along the heading + v * yaw_rate to
    its left (as ``world.RoverState.acceleration``)."""
    h = np.array([math.cos(state.yaw), math.sin(state.yaw)])
    a = a_lon * h + state.speed * state.yaw_rate * np.array([-h[1], h[0]])
    return P.PlanState(p=state.position, v=state.velocity, a=a)


# ------------------------------------------------------------------------------ the loop
@dataclass
class DriveReport:
    """What a drive did.

    Attributes:
        outcome: "goal", "timeout", "fault" or "interrupted".
        travel_time: seconds from the first setpoint until within ``goal_radius`` (nan if not).
        final_error: metres from the goal after stopping.
        track: (k, 10) rows of :data:`TRACK_COLUMNS`.
        steps: number of replans. statuses: planner status -> count.
        fault: the watchdog's message, if any.
    """

    outcome: str
    travel_time: float
    final_error: float
    track: np.ndarray
    steps: int
    statuses: dict
    fault: str | None = None


TRACK_COLUMNS = ("time", "x", "y", "vx", "vy", "speed", "yaw", "yaw_rate", "v_max", "a_max")
"""Columns of the CSV track: s since start, world m, m/s, m/s, rad, rad/s, m/s, m/s^2."""


def drive(client: M.RoverClient, goal, policy=None, fixed=(1.5, 6.0), known=None,
          config: DriveConfig | None = None, csv_path: str | None = None,
          print_fn=print) -> DriveReport:
    """Drive a connected rover to ``goal`` (2,) world metres; see the module docstring.

    Args:
        client: a connected :class:`~ugvlearn.mavlink.RoverClient` (not yet armed).
        policy: ``obs (2, S, S) -> action (2,) in [-1, 1]`` (e.g. :class:`sac.EpisodePolicy`), or
            None for the ``fixed`` (v_max, a_max).
        known: a :class:`FileMap` or :class:`ScanMap` (None: a ScanMap around start and goal).
        csv_path: write the track there.
    Returns a :class:`DriveReport`. The rover is stopped, in HOLD and disarmed on return;
    ``KeyboardInterrupt`` is re-raised after that.
    """
    config = config or DriveConfig()
    goal = np.asarray(goal, dtype=float).reshape(2)
    # the speed feed-forward the rover was trained with (see mavlink.trajectory_setpoint)
    lead = getattr(config.env.controller, "speed_lookahead", client.config.velocity_lead)
    client.config = dataclasses.replace(client.config, velocity_lead=float(lead))
    start = client.state()
    if known is None:
        known = ScanMap.around(start.position, goal, config.scan_margin,
                               config.env.map.resolution, config.env.rover.radius)
    rows, statuses, steps = [], {}, 0
    outcome, fault, travel = "timeout", None, math.nan
    v_max = a_max = math.nan
    try:
        for w in client.check_failsafes():
            if print_fn is not None:
                print_fn(f"warning: {w}")
        client.start_offboard()
        client.arm()
        t_start = time.monotonic()
        next_step, next_print, last, prev = t_start, t_start, t_start, None
        plan, plan_t0 = None, 0.0
        while True:
            st = client.wait_state(after=last, timeout=2 * client.config.telemetry_timeout)
            last = st.time
            known.update(st, client.scan())
            rows.append((st.time - t_start, *st.position, *st.velocity, st.speed, st.yaw,
                         st.yaw_rate, v_max, a_max))
            d = float(np.hypot(*(goal - st.position)))
            if d <= config.radius:
                outcome, travel = "goal", st.time - t_start
                break
            if st.time - t_start > config.max_time:
                break
            if st.time >= next_step:
                a_lon = 0.0 if prev is None else (st.speed - prev.speed) / max(
                    st.time - prev.time, 1e-3)
                prev = st
                trace, grid, start = None, known.inflated_grid(), plan_state(st, a_lon)
                if policy is not None and config.env.plan_horizon > 0:    # o_plan
                    if config.env.plan_probe:
                        probe = P.replan(start, goal, grid, *E.probe_limits(config.env),
                                         previous=plan, config=config.planner)
                        trace = E.probe_trace(probe, config.env)
                    elif plan is not None:
                        trace = E.plan_trace(plan.trajectory, st.time - plan_t0, config.env)
                v_max, a_max = choose_limits(policy, known, st, goal, fixed, config, trace)
                plan_t0 = st.time
                plan = P.replan(start, goal, grid, v_max, a_max, previous=plan,
                                config=config.planner)
                statuses[plan.status] = statuses.get(plan.status, 0) + 1
                client.follow(plan.trajectory, t0=st.time)
                steps += 1
                next_step = max(next_step + config.period, st.time)
            if print_fn and config.progress_period and st.time >= next_print:
                next_print += config.progress_period
                print_fn(f"t {st.time - t_start:6.2f} s  pos ({st.position[0]:6.2f}, "
                         f"{st.position[1]:6.2f})  speed {st.speed:4.2f}  v_max {v_max:4.2f}  "
                         f"a_max {a_max:4.2f}  to goal {d:6.2f} m")
        if outcome == "goal":
            client.wait_stopped(config.settle_time)       # the last plan ends at the goal
    except M.SafetyStop as e:
        outcome, fault = "fault", str(e)
    except KeyboardInterrupt:
        outcome = "interrupted"
        raise
    finally:
        client.stop_and_disarm()
        track = np.array(rows, dtype=float).reshape(-1, len(TRACK_COLUMNS))
        if csv_path:
            write_csv(csv_path, track)
        st = client._state
        err = float(np.hypot(*(goal - st.position))) if st is not None else math.nan
        report = DriveReport(outcome, travel, err, track, steps, statuses, fault or client.fault)
        if print_fn is not None and config.progress_period:
            print_fn(f"{outcome}: travel time {travel:.2f} s, final error {err:.2f} m, "
                     f"{steps} replans {statuses}" + (f", fault: {report.fault}"
                                                      if report.fault else ""))
    return report


def write_csv(path: str, track: np.ndarray) -> None:
    """Write a track (k, 10) with a :data:`TRACK_COLUMNS` header."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(TRACK_COLUMNS)
        w.writerows([[f"{x:.4f}" for x in row] for row in track])


# ------------------------------------------------------------------------------- the cli
def _pair(text: str) -> tuple[float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected X,Y; got {text!r}")
    return parts[0], parts[1]


def _four(text: str) -> tuple[float, float, float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"expected X0,X1,Y0,Y1; got {text!r}")
    return tuple(parts)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``ugvlearn drive``."""
    parser.add_argument("--connect", required=True,
                        help="pymavlink URL, e.g. udpin:127.0.0.1:14550 or /dev/ttyUSB0")
    parser.add_argument("--goal", type=_pair, default=None,
                        help="X,Y in world metres (x east, y north; default: the map's goal)")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--policy", default=None, help="trained run directory or checkpoint .npz")
    g.add_argument("--fixed", type=_pair, default=None, metavar="V,A",
                   help="fixed v_max,a_max (default 1.5,6.0: the paper's baseline)")
    parser.add_argument("--map", default=None,
                        help="map .npz (as simrover --save-map); default: OBSTACLE_DISTANCE")
    parser.add_argument("--csv", default="drive_track.csv", help="track CSV path")
    parser.add_argument("--max-time", type=float, default=120.0)
    parser.add_argument("--max-speed", type=float, default=4.5, help="setpoint clamp, m/s")
    parser.add_argument("--geofence", type=_four, default=None, metavar="X0,X1,Y0,Y1",
                        help="world metres (default: the known map's extent)")
    parser.add_argument("--baud", type=int, default=57600)
    parser.add_argument("--signing-key", default=None, help="file with a MAVLink 2 key")


def run(args: argparse.Namespace) -> int:
    """``ugvlearn drive``. Returns 0 at the goal, 1 otherwise."""
    from ugvlearn.simrover import load_map

    wm = load_map(args.map) if args.map else None
    goal = args.goal if args.goal is not None else (None if wm is None else tuple(wm.goal))
    if goal is None:
        raise SystemExit("ugvlearn drive: --goal X,Y is needed without a --map")
    policy = load_policy(args.policy) if args.policy else None
    config = DriveConfig(max_time=args.max_time)
    if policy is not None:
        base = None
        if os.path.isfile(os.path.join(args.policy, "config.json")):   # a run directory
            from ugvlearn.train import load_run_config
            base = load_run_config(args.policy).env
        config = dataclasses.replace(config, env=env_config_for(policy, base))
    cc = M.ClientConfig(baud=args.baud, max_speed=args.max_speed)
    client = M.RoverClient(args.connect, cc, signing_key=M.load_signing_key(args.signing_key))
    try:
        with client:
            report = _run_connected(client, args, wm, goal, policy, config)
    except KeyboardInterrupt:
        print("interrupted: the rover was stopped, put in HOLD and disarmed")
        return 130
    print(f"track written to {args.csv}")
    return 0 if report.outcome == "goal" else 1


def _run_connected(client, args, wm, goal, policy, config) -> DriveReport:
    """The known map and geofence (default: the map's extent) for ``run``, then ``drive``."""
    st = client.state()
    if wm is not None:
        known = FileMap.for_world(wm.grid, config.env.world, config.env.rover.radius)
    else:
        known = ScanMap.around(st.position, np.asarray(goal), config.scan_margin,
                               config.env.map.resolution, config.env.rover.radius)
    fence = args.geofence
    if fence is None:
        fence = (known.grid_like if wm is not None else known.grid).extent
    client.config = dataclasses.replace(client.config, geofence=tuple(fence))
    return drive(client, goal, policy, args.fixed or (1.5, 6.0), known, config, args.csv)


def main(argv: list[str] | None = None) -> int:
    """``python -m ugvlearn.drive ...`` (the same as ``ugvlearn drive``)."""
    p = argparse.ArgumentParser(prog="ugvlearn drive", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
