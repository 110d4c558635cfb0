"""The paper's POMDP (the paper's §IV-A, Algorithm 1 lines 8-13) as a Gymnasium-style env.

Read first :meth:`ParamControlEnv.step`, then :func:`render_observation`. One step:

1. map the agent's tanh output ``u in [-1, 1]^2`` linearly to ``(v_max, a_max)`` (and v_max to
   the nearest of ``EnvConfig.v_max_levels``, if given): :func:`action_to_params`;
2. replan from the rover's current state with those limits on the rover's *known* map
   inflated by its radius (:func:`plan_from`, which calls ``ugvlearn.planner.replan``);
3. drive the rover along the new trajectory for a fixed ``control_period`` (``world.World``:
   bicycle + L1 + speed PI at 50 Hz, re-sensing, collisions against the *true* map);
4. return the observation ``o_t = (o_map, o_path)``, the reward of Eq. 6 and the flags.

Observation (float32, ``(C, S, S)``, S = 84 cells of 0.1 m by default, indexed ``[c, iy, ix]``
like :class:`~ugvlearn.grid.OccupancyGrid`, i.e. row 0 is the *south* edge; draw with
``imshow(obs[c], origin="lower")``). The rover is in cell ``(S // 2, S // 2)``; the window is
world-aligned (north up):

* channel 0, ``o_map``: 1 where the known map holds an obstacle (or the map ends), else 0;
* channel 1, ``o_path``: +1 on the straight line rover -> goal (clipped to the window), -1 on the
  line rover -> its position 1 s ahead at its current velocity (drawn second, so it wins where
  the two cross), 0 elsewhere;
* channel 2, ``o_plan`` (only if ``EnvConfig.plan_horizon > 0``; not in the paper; the laptop
  preset's): the *probe*, the plan the planner makes from here at full speed (the top of
  ``v_max_range``, the bottom of ``a_max_range``), its first ``plan_horizon`` seconds drawn +1,
  or -1 where its lateral acceleration exceeds ``plan_grip``, and -1 all along if the planner
  cannot make it "ok". It asks at every step "is full speed safe here?"; the rover still
  follows the agent's plan.
* last channel, ``o_verdict`` (only if ``EnvConfig.verdict_levels``; not in the paper): one
  band of rows per level v, all +1 where the plan from here at v is safe for its first
  ``plan_horizon`` seconds (``ugvlearn.probe.plan_is_safe``: "ok", under ``plan_grip``), all
  -1 where not: the rules' test (``ugvlearn.rules``), judged on the whole plan where
  ``o_plan`` shows only the part inside the window.

Reward (Eq. 6): +1 goal reached, ``reward_collision`` (-1) collision, -1 step limit exceeded
(``truncated``), -0.1 otherwise, plus ``EnvConfig.reward_progress`` per metre made good toward
the goal (0 by default). Gymnasium is optional (``ugvlearn.plumbing.gym_compat``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from ugvlearn import families, guided, planner
from ugvlearn.grid import draw_line
from ugvlearn.planner import PlannerConfig
from ugvlearn.plumbing.gym_compat import EnvBase, gymnasium, make_box
from ugvlearn.probe import o_plan, o_verdict, planned_limits, probe_limits, probe_plans
from ugvlearn.world import (
    EVAL_SEED_BASE,
    TRACE_COLUMNS,
    ControllerConfig,
    MapConfig,
    Path,
    RoverConfig,
    World,
    WorldConfig,
    map_from_seed,
)


@dataclass(frozen=True)
class EnvConfig:
    """Everything the POMDP adds on top of the world and the planner."""

    v_max_range: tuple[float, float] = (1.0, 4.5)
    """v_max in m/s reached at u_0 = -1 and u_0 = +1 (paper: [1.0, 4.5])."""
    a_max_range: tuple[float, float] = (6.0, 10.0)
    """a_max in m/s^2 reached at u_1 = -1 and u_1 = +1 (paper: [6.0, 10.0])."""
    v_max_levels: tuple = ()
    """If given, the speeds (m/s) v_max is snapped to, the nearest after the linear map of
    ``v_max_range`` (empty: the paper's continuous v_max; the laptop preset's (2.5, 4.0): a
    careful and a fast speed). Fixed settings are never snapped (:func:`fixed_setting_config`)."""
    control_period: float = 0.3
    """Seconds the rover drives between two actions, a multiple of ``rover.dt`` (a baseline
    episode at 1.5 m/s over 30-35 m then takes about 80-110 steps)."""
    max_steps: int = 300
    """Episode step limit; exceeding it is the -1 ``truncated`` outcome of Eq. 6."""
    stall_steps: int = 0
    """End the episode the same way (truncated, -1) once the rover has stood still, under
    :data:`STALL_SPEED` all through, for this many steps in a row (0: never; not in the paper).
    A stopped rover whose planner finds no way on replans every step until ``max_steps``; a
    training-time saving, so evaluation turns it off (``evaluate.evaluation_env``)."""
    obs_size: int = 84
    """S, observation side in cells (paper: 84, from the actor's 3136 = 64*7*7 flatten)."""
    obs_resolution: float = 0.1
    """Metres per observation cell; an integer multiple of the map resolution (max-pooled)."""
    heading_horizon: float = 1.0
    """Seconds ahead for the -1 heading line of o_path (paper: 1 s)."""
    n_obstacles: int = 250
    """Obstacles per map when ``reset`` is not told otherwise (n_max of Eq. 7)."""
    path_sample_dt: float = 0.05
    """Seconds between the trajectory samples handed to the L1 tracker."""
    map: MapConfig = field(default_factory=MapConfig)
    """How maps are drawn."""
    rover: RoverConfig = field(default_factory=RoverConfig)
    """The rover's body and actuators."""
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    """L1 guidance and speed PI."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """Sensing range, sensor rate, goal radius."""
    info_timing: bool = False
    """Put the planner's wall-clock time in ``info["planner_time_s"]`` (off: None, so that
    ``info`` is deterministic as ``gymnasium.utils.env_checker`` demands)."""
    planner: PlannerConfig | None = None
    """``planner.PlannerConfig`` passed to every replan (None: the planner's defaults)."""
    plan_horizon: float = 0.0
    """Seconds of the full-speed probe drawn as a third observation channel ``o_plan`` (0: the
    paper's two channels; >0: one extra planner call per step; see the module docstring and
    ``benchmarks/RESULTS.md``)."""
    plan_grip: float = 0.0
    """Lateral acceleration (m/s^2) above which ``o_plan`` marks the probe -1 instead of +1
    (0: never; the tyres give ``rover.mu * g`` = 3.4 m/s^2 by default)."""
    verdict_levels: tuple = ()
    """Speeds (m/s) whose plans from here are judged, each drawn as one band of a last channel
    ``o_verdict`` (empty: no such channel; not in the paper): +1 where the plan at that v_max
    (and the bottom of ``a_max_range``) is :func:`probe.plan_is_safe` for ``plan_horizon`` seconds
    under ``plan_grip``, -1 where not. The top of ``v_max_range`` is the probe, judged whole
    where ``o_plan`` shows only the part inside the window; every other speed costs one
    planner call per step. It gives the agent what the rules of ``ugvlearn.rules`` read."""
    reward_collision: float = -1.0
    """Reward of a collision (Eq. 6: -1). Eq. 6 prices a crash like 20 steps of driving; a
    larger penalty makes the agent value safety more (see ``train.laptop_preset``)."""
    vehicle: str = "px4"
    """The vehicle the plans are driven on: "px4", the paper's (the kinematic bicycle with grip
    of ``rover``, under the PX4-style L1 and speed control of ``controller``), or "ardupilot":
    ArduPilot Rover's GUIDED mode on SITL's rover with the parameters ``autopilot``
    (``ugvlearn.guided``: what ``ugvlearn drive`` drives on ArduPilot Rover SITL), its plans
    capped as the drive caps them (``guided.ardupilot_caps``; ``rover`` gives the footprint's
    radius only)."""
    clearance_margin: float = 0.0
    """Metres added to the rover's radius where the known map is inflated for the planner (0:
    the paper's; the deploy loop adds 0.1, ``DriveConfig.clearance_margin``, as a real
    autopilot tracks its plans to a few centimetres)."""
    autopilot: guided.ArduRoverParams = field(default_factory=lambda: ugvlearn_autopilot())
    """The ArduPilot parameters of the "ardupilot" vehicle (default: the project's
    ``ugvlearn/data/ardupilot/ugvlearn.parm`` on top of SITL's rover.parm)."""
    reward_progress: float = 0.0
    """Reward per metre the rover came closer to the goal during the step, added to Eq. 6's
    (0: Eq. 6 alone): shaping by the potential ``-reward_progress * distance to goal`` (Ng et
    al. 1999, with gamma taken as 1, so for gamma < 1 only nearly policy-invariant). Over an
    episode it adds ``reward_progress`` times the distance made good, whatever the way; what
    it changes is *when* the agent learns that speed pays (the window rarely shows the goal).
    ``0.1 / (v_max_range[1] * control_period)`` (0.074) pays back the step cost at full speed
    straight at the goal."""

    @property
    def v_max_choices(self) -> tuple:
        """The speeds (m/s) the agent chooses among: its ``v_max_levels``, or without levels
        the two ends of ``v_max_range``."""
        return tuple(self.v_max_levels) or tuple(self.v_max_range)


VEHICLES = ("px4", "ardupilot")
"""The values of ``EnvConfig.vehicle``."""
AUTOPILOT_PARAMS = "data/ardupilot/ugvlearn.parm"
"""The project's ArduPilot parameter file, in the package (``ugvlearn/``)."""


@functools.lru_cache(maxsize=1)
def ugvlearn_autopilot() -> guided.ArduRoverParams:
    """The parameters of :data:`AUTOPILOT_PARAMS`, on top of rover.parm's."""
    path = resources.files("ugvlearn") / AUTOPILOT_PARAMS
    return guided.params_from(guided.read_parm(str(path)))


REWARD_GOAL, REWARD_COLLISION, REWARD_TIMEOUT, REWARD_STEP = 1.0, -1.0, -1.0, -0.1
"""The paper's Eq. 6 (the collision reward is ``EnvConfig.reward_collision``, default
``REWARD_COLLISION``)."""
STALL_SPEED = 0.05
"""m/s under which the rover counts as standing still (``EnvConfig.stall_steps``)."""


def action_to_params(action, config: EnvConfig) -> tuple[float, float]:
    """Map ``u in [-1, 1]^2`` (clipped) to ``(v_max m/s, a_max m/s^2)``: ``param = lo + (u + 1)
    / 2 * (hi - lo)``, then v_max snapped to the nearest of ``config.v_max_levels`` if any.
    A NaN, infinite or non-(2,) action raises ``ValueError``."""
    u = np.asarray(action, dtype=float)
    if u.shape != (2,):
        raise ValueError(f"action must have shape (2,); got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"action must be finite; got {u}")
    u = np.clip(u, -1.0, 1.0)
    (v0, v1), (a0, a1) = config.v_max_range, config.a_max_range
    v_max = v0 + 0.5 * (u[0] + 1) * (v1 - v0)
    if config.v_max_levels:
        v_max = min(config.v_max_levels, key=lambda level: abs(level - v_max))
    return float(v_max), float(a0 + 0.5 * (u[1] + 1) * (a1 - a0))


def params_to_action(v_max: float, a_max: float, config: EnvConfig) -> np.ndarray:
    """Inverse of :func:`action_to_params`: (2,) float32 action for fixed limits."""
    (v0, v1), (a0, a1) = config.v_max_range, config.a_max_range
    u = np.array([2 * (v_max - v0) / (v1 - v0) - 1, 2 * (a_max - a0) / (a1 - a0) - 1])
    return np.clip(u, -1.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------- observation
def observation_channels(config: EnvConfig) -> int:
    """2 (the paper's ``o_map``, ``o_path``), one more with ``o_plan`` when ``plan_horizon >
    0``, one more with ``o_verdict`` when ``verdict_levels`` are given."""
    return 2 + (config.plan_horizon > 0) + bool(config.verdict_levels)


def render_observation(known: np.ndarray, map_resolution: float, p: np.ndarray,
                       velocity: np.ndarray, goal: np.ndarray, config: EnvConfig,
                       plan: tuple | None = None, verdict=None,
                       map_origin=(0.0, 0.0)) -> np.ndarray:
    """The observation ``(C, S, S)`` float32, C = :func:`observation_channels` (see the module
    docstring).

    Args:
        known: (ny, nx) bool known map, ``map_resolution`` metres per cell, its cell (0, 0)'s
            corner at ``map_origin`` (2,) m (the training maps': (0, 0)).
        p: (2,) rover position, m. velocity: (2,) m/s. goal: (2,) m.
        plan: ``(points (k, 2) m, values (k-1,))`` from :func:`probe.probe_trace`, drawn in
            channel 2 when ``config.plan_horizon > 0`` (None: nothing drawn).
        verdict: (K,) from :func:`o_verdict`, drawn in the last channel when
            ``config.verdict_levels``: band k, rows ``[k S // K, (k+1) S // K)``, all
            ``verdict[k]``.
    """
    s = config.obs_size
    map_origin = np.asarray(map_origin, dtype=float)        # from here on, the map's frame
    p, goal = p - map_origin, goal - map_origin
    if plan is not None:
        plan = (np.asarray(plan[0], float) - map_origin, plan[1])
    f = int(round(config.obs_resolution / map_resolution))
    if f < 1 or not math.isclose(f * map_resolution, config.obs_resolution):
        raise ValueError("obs_resolution must be an integer multiple of the map resolution")
    n = s * f                                               # window side in map cells
    cx, cy = (np.floor(p / map_resolution).astype(np.int64) // f) * f   # rover's block
    x0, y0 = cx - (s // 2) * f, cy - (s // 2) * f           # window's lower-left map cell
    win = np.ones((n, n), dtype=bool)                       # off the map counts as occupied
    ny, nx = known.shape
    xs, xe, ys, ye = max(x0, 0), min(x0 + n, nx), max(y0, 0), min(y0 + n, ny)
    if xs < xe and ys < ye:
        win[ys - y0:ye - y0, xs - x0:xe - x0] = known[ys:ye, xs:xe]
    if f > 1:
        win = win.reshape(s, f, s, f).any(axis=(1, 3))
    obs = np.zeros((observation_channels(config), s, s), dtype=np.float32)
    obs[0] = win
    origin = np.array([x0, y0]) * map_resolution            # world position of the corner
    q = (p - origin) / config.obs_resolution                # rover in observation cells
    draw_line(obs[1], q, (goal - origin) / config.obs_resolution, 1.0)
    ahead = p + velocity * config.heading_horizon
    draw_line(obs[1], q, (ahead - origin) / config.obs_resolution, -1.0)
    if config.plan_horizon > 0 and plan is not None:
        points, values = plan
        cells = (np.asarray(points, float) - origin) / config.obs_resolution
        for a, b, value in zip(cells[:-1], cells[1:], values):
            draw_line(obs[2], a, b, float(value))
    if config.verdict_levels and verdict is not None:
        k = len(verdict)
        for i, value in enumerate(verdict):
            obs[-1, i * s // k:(i + 1) * s // k] = value
    return obs


# --------------------------------------------------------------------------------- step
def sitl_rover_config(vehicle: guided.SitlRover, radius: float = 0.25) -> RoverConfig:
    """The :class:`world.RoverConfig` of ArduPilot SITL's rover: its turning circle, a motor
    whose acceleration :class:`guided.GuidedController` computes, instant steering and no
    grip limit (SITL's rover never slides); ``radius`` is the footprint on the map."""
    return RoverConfig(wheel_base=vehicle.wheel_base, max_steer=vehicle.max_wheel_turn,
                       max_steer_rate=100.0, max_accel=vehicle.max_accel,
                       max_brake=2 * vehicle.max_accel, max_speed=vehicle.max_speed,
                       mu=100.0, radius=radius)


def make_world(world_map, config: EnvConfig) -> World:
    """The world of one episode on ``world_map``, with the rover of ``config.vehicle``."""
    c = config
    inflation = c.rover.radius + c.clearance_margin
    if c.vehicle == "px4":
        return World(world_map, c.rover, c.controller, c.world, inflation=inflation)
    if c.vehicle != "ardupilot":
        raise ValueError(f"unknown vehicle {c.vehicle!r}; known: {', '.join(VEHICLES)}")
    rover = sitl_rover_config(guided.SitlRover(), c.rover.radius)
    tracker = guided.GuidedTracker(rover.dt, c.autopilot)
    return World(world_map, rover, config=c.world, tracker=tracker, inflation=inflation)


def trajectory_to_path(traj, dt: float) -> Path:
    """Sample a planned trajectory (``.position(t)``, ``.velocity(t)``, ``.duration``) every
    ``dt`` seconds into a timed :class:`world.Path` (points (m, 2), speeds (m,), times (m,))."""
    t = np.append(np.arange(0.0, traj.duration, dt), traj.duration)
    return Path(traj.position(t), np.linalg.norm(traj.velocity(t), axis=1), t)


def plan_from(p: np.ndarray, v: np.ndarray, goal: np.ndarray, grid, v_max: float, a_max: float,
              previous=None, t_previous: float = 0.0, planner_config=None, replan=None):
    """One replan of the POMDP's step (Algorithm 1 line 9), shared by :class:`ParamControlEnv` and
    the deploy loop (``ugvlearn.autopilot.drive.loop``): from the rover's measured position ``p``
    (2,) and velocity ``v`` (2,), with the *planned* acceleration of ``previous`` at its time
    ``t_previous`` (clipped to ``a_max``; zero without one), as EGO-Planner continues its previous
    command -- the measured acceleration lags the plan, and planning from it makes every new plan
    start too slowly. ``grid``: the known map inflated by the rover's radius. Returns the planner's
    ``PlanResult``."""
    a = np.zeros(2)
    if previous is not None:
        a = np.asarray(previous.trajectory.acceleration(t_previous), dtype=float).reshape(2)
        norm = float(np.linalg.norm(a))
        if norm > a_max:
            a = a * (a_max / norm)
    state = planner.PlanState(p=np.array(p, dtype=float), v=np.asarray(v, dtype=float), a=a)
    return (replan or planner.replan)(state, goal, grid, v_max, a_max, previous=previous,
                                config=planner_config)


class ParamControlEnv(EnvBase):
    """The POMDP of the paper's §IV-A: choose (v_max, a_max) every ``control_period``.

    Args: ``config`` (:class:`EnvConfig`) and ``replan``, the planner ``replan(state, goal,
    grid, v_max, a_max, previous=None, config=None) -> PlanResult`` (``planner.replan``).

    ``reset(seed=None, options=None)``: options may hold ``"n_obstacles"`` (int, e.g. from
    :func:`world.curriculum_n_obstacles`), ``"map_seed"`` (int, e.g. from
    :func:`world.evaluation_seeds`) or ``"world_map"`` (a ready :class:`world.WorldMap`).
    Without a map seed, one is drawn from the env's generator (< 2**32: a training seed).
    """

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | None = None, replan=None):
        self.config = config or EnvConfig()
        self._replan = replan or planner.replan
        c = self.config
        n_sub = c.control_period / c.rover.dt
        if c.control_period <= 0 or abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError("control_period must be a positive multiple of rover.dt")
        if c.verdict_levels and c.plan_horizon <= 0:
            raise ValueError("verdict_levels judge plan_horizon seconds of each plan; set "
                             "plan_horizon > 0")
        s = self.config.obs_size
        self.observation_space = make_box(-1.0, 1.0, (observation_channels(c), s, s),
                                          np.float32)
        self.action_space = make_box(-1.0, 1.0, (2,), np.float32)
        if gymnasium is None:                           # gymnasium.Env provides np_random
            self.np_random = np.random.default_rng()  # pragma: no cover
        self.world: World | None = None
        self.plan = None

    # ------------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode on a new map. Returns ``(obs, info)``. ``options``: ``world_map``
        (a :class:`world.WorldMap`), or ``map_seed`` (default: drawn), ``n_obstacles``
        (default: ``config.n_obstacles``) and ``family`` (a ``families.FAMILIES`` name; default
        "scatter", the paper's map of ``n_obstacles``; the others ignore ``n_obstacles``)."""
        if gymnasium is not None:
            super().reset(seed=seed)                   # seeds self.np_random (Gymnasium)
        elif seed is not None:                         # pragma: no cover
            self.np_random = np.random.default_rng(seed)
        if seed is not None:
            self.action_space.seed(int(seed))
        options = options or {}
        if "world_map" in options:
            wm = options["world_map"]
            self.map_seed = None
        else:
            self.map_seed = int(options.get("map_seed",
                                            self.np_random.integers(0, EVAL_SEED_BASE)))
            n = int(options.get("n_obstacles", self.config.n_obstacles))
            family = options.get("family", "scatter")
            wm = map_from_seed(self.map_seed, n, self.config.map) if family == "scatter" \
                else families.family_map(family, self.map_seed)
        self.world = make_world(wm, self.config)
        self.plan, self.steps, self.still_steps = None, 0, 0
        self.v_max = self.a_max = self.v_plan = self.a_plan = float("nan")
        return self.observe(), self._info()

    def step(self, action):
        """Apply ``action`` (2,) in [-1, 1]: replan, drive ``control_period``, observe.

        Returns ``(obs, reward, terminated, truncated, info)``: ``obs`` as
        ``observation_space``, (C, S, S) float32; the reward of Eq. 6 (plus ``reward_progress``
        times the metres made good toward the goal, if set).
        """
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        self.v_max, self.a_max = action_to_params(action, self.config)
        d_before = self._distance_to_goal()
        # always followed: on "failed" the planner returns an emergency stop (braking at
        # a_max), on "infeasible" its best trajectory or a stop
        self.v_plan, self.a_plan = planned_limits(self.v_max, self.a_max, self.config)
        self.plan = self.plan_from_here(self.v_plan, self.a_plan)
        traj = self.plan.trajectory       # the PX4-style tracker follows it sampled, GUIDED whole
        path = trajectory_to_path(traj, self.config.path_sample_dt) \
            if self.config.vehicle == "px4" else traj
        drive = self.world.drive(path, self.config.control_period)
        self.steps += 1
        self.last_drive = drive
        terminated = drive.collided or drive.reached
        stalled = False
        if self.config.stall_steps:                  # off by default: nothing to count
            still = np.all(np.abs(drive.trace[:, TRACE_COLUMNS.index("v")]) < STALL_SPEED)
            self.still_steps = self.still_steps + 1 if still else 0
            stalled = self.still_steps >= self.config.stall_steps
        truncated = (not terminated) and (self.steps >= self.config.max_steps or stalled)
        if drive.reached:
            reward = REWARD_GOAL
        elif drive.collided:
            reward = self.config.reward_collision
        elif truncated:
            reward = REWARD_TIMEOUT
        else:
            reward = REWARD_STEP
        info = self._info()
        reward += self.config.reward_progress * (d_before - info["distance_to_goal"])
        info.update(collided=drive.collided, reached=drive.reached, slid_steps=drive.slid)
        return self.observe(), reward, terminated, truncated, info

    def _distance_to_goal(self) -> float:
        return float(np.linalg.norm(self.world.map.goal - self.world.state.p))

    # ------------------------------------------------------------------------ helpers
    def plan_from_here(self, v_max: float, a_max: float):
        """The planner's result for limits ``(v_max, a_max)`` from the rover's current state,
        on the known map inflated by the rover's radius (nothing follows it by itself).

        The start state is the rover's measured position and velocity and the *planned*
        acceleration of the previous trajectory at the current time (zero at the first step),
        as EGO-Planner continues its previous command (:func:`plan_from`)."""
        s = self.world.state
        return plan_from(s.p, s.velocity, self.world.map.goal, self.world.known.inflated_grid,
                         v_max, a_max, self.plan, self.world.tracker.clock,
                         self.config.planner, self._replan)

    def probe(self):
        """The probe that ``o_plan`` draws: the planner result at :func:`probe_limits` from
        here; it does not change what the rover follows."""
        return self.plan_from_here(*probe_limits(self.config))

    def observe(self) -> np.ndarray:
        """The observation of the current state, (C, S, S) float32, as ``reset`` and ``step``
        return it (with ``o_plan``: one planner call, the probe; with ``o_verdict``, one more
        per level below the top of ``v_max_range``)."""
        s, c = self.world.state, self.config
        probe, plan_at = probe_plans(c, self.plan_from_here)
        grid = self.world.map.grid
        return render_observation(self.world.known.occupied, grid.resolution, s.p, s.velocity,
                                  self.world.map.goal, c, o_plan(c, probe),
                                  o_verdict(c, plan_at), grid.origin)

    def _info(self) -> dict:
        s, w = self.world.state, self.world
        res = self.plan
        return {
            "position": s.p.copy(), "velocity": s.velocity, "speed": s.v, "heading": s.yaw,
            "yaw_rate": s.yaw_rate, "time": w.time, "step": self.steps,
            "v_max": self.v_max, "a_max": self.a_max,           # chosen
            "v_plan": self.v_plan, "a_plan": self.a_plan,       # planned with (the caps applied)
            "goal": w.map.goal.copy(), "distance_to_goal": self._distance_to_goal(),
            "planner_status": None if res is None else res.status,
            "planner_reason": None if res is None else res.reason,
            "planner_time_s": None if res is None or not self.config.info_timing
            else res.time_s,
        }
