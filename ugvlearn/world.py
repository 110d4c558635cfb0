"""The world: random obstacle maps, the evaluation sets, the rover and its collisions.

This module replaces the paper's Gazebo + Swarm Playground + PX4 stack (the paper's §IV-C,
IV-B-1); it knows nothing of learning or of the planner (``ugvlearn.env`` joins the two).
Read first :func:`generate_map`, then :func:`bicycle_step`, then :meth:`World.drive`:

1. **Maps**: ``n`` cylinders and boxes with centres uniform on the W x H = 50 m x 50 m map
   (Eq. 7, ``obs_j ~ U``), a clear disc around the start and the goal, rasterised into an
   :class:`~ugvlearn.grid.OccupancyGrid`.
2. **Curriculum and evaluation sets**: Eq. 7, ``n_i = min(ceil(n0 + k*i), n_max)``, and map
   seeds whose ranges never overlap (training < 2**32 <= evaluation).
3. **The rover**: a kinematic bicycle (Table 1: wheel base 0.31 m, steering limit 0.7854
   rad) with steering-rate, motor, braking and friction-circle grip limits.
4. **The world**: :class:`World` drives the rover under its PX4-style controller (L1, speed
   PI: ``ugvlearn.control``), senses every obstacle within 5 m as the paper's map server does
   (``ugvlearn.sensing``) and tests the footprint against the *true* map's clearance.

World frame: x east, y north, metres; headings in radians, counter-clockwise from +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ugvlearn.control import ControllerConfig, Path, PathTracker
from ugvlearn.grid import OccupancyGrid
from ugvlearn.sensing import KnownMap

# --- 1. Maps -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MapConfig:
    """How a random obstacle map is drawn (defaults: the paper's 50 m x 50 m, 0.1 m cells)."""

    width: float = 50.0
    """W, map width in metres (x)."""
    height: float = 50.0
    """H, map height in metres (y)."""
    resolution: float = 0.1
    """Edge length of one grid cell in metres."""
    cylinder_fraction: float = 0.7
    """Probability that an obstacle is a cylinder (otherwise a rotated box)."""
    cylinder_diameter: tuple[float, float] = (0.25, 1.05)
    """Range of cylinder diameters in metres (uniform), as in EGO-Planner's random forest."""
    box_side: tuple[float, float] = (0.3, 1.0)
    """Range of box side lengths in metres (uniform, each side drawn independently)."""
    goal_distance: tuple[float, float] = (30.0, 35.0)
    """Range of the straight-line start -> goal distance in metres (uniform)."""
    edge_margin: float = 3.0
    """Start and goal lie at least this far (metres) from the map's edge."""
    clear_radius: float = 1.5
    """No obstacle comes within this distance (metres) of the start or the goal."""


@dataclass(frozen=True)
class WorldMap:
    """One random map: the true occupancy, the obstacles, a start and a goal.

    Attributes:
        grid: the true :class:`OccupancyGrid`, (ny, nx) = (H/res, W/res) cells.
        start: (2,) start position [x, y] in metres.
        goal: (2,) goal position [x, y] in metres.
        start_yaw: initial heading in radians (towards the goal).
        obstacles: (n, 6) float rows ``[kind, x, y, a, b, yaw]``: kind 0 = cylinder
            (a = diameter, b unused), 1 = box (a, b = side lengths); centre (x, y) in metres;
            yaw in radians.
    """

    grid: OccupancyGrid
    start: np.ndarray
    goal: np.ndarray
    start_yaw: float
    obstacles: np.ndarray = field(repr=False)

    @property
    def n_obstacles(self) -> int:
        """Number of obstacles on the map."""
        return int(self.obstacles.shape[0])


CYLINDER, BOX = 0, 1


def sample_start_goal(rng: np.random.Generator, config: MapConfig) -> tuple[np.ndarray, np.ndarray]:
    """A start uniform on the map inside the edge margin, and a goal at a distance drawn from
    ``config.goal_distance`` in a uniform direction, also inside: (start (2,), goal (2,)) in
    metres (rejection sampling; ``ValueError`` if the distance cannot fit on the map)."""
    m = config.edge_margin
    lo, hi = np.array([m, m]), np.array([config.width - m, config.height - m])
    if np.hypot(*(hi - lo)) < config.goal_distance[0]:
        raise ValueError("goal_distance does not fit on the map inside edge_margin")
    for _ in range(10_000):
        start = rng.uniform(lo, hi)
        d = rng.uniform(*config.goal_distance)
        ang = rng.uniform(-np.pi, np.pi)
        goal = start + d * np.array([np.cos(ang), np.sin(ang)])
        if np.all(goal >= lo) and np.all(goal <= hi):
            return start, goal
    raise ValueError("could not place a goal at the requested distance")  # pragma: no cover


def sample_obstacles(rng: np.random.Generator, n: int, config: MapConfig,
                     keep_clear: np.ndarray) -> np.ndarray:
    """Draw ``n`` obstacles with centres ``~ U([0, W] x [0, H])`` (Eq. 7).

    An obstacle whose bounding circle comes within ``config.clear_radius`` of any point of
    ``keep_clear`` (k, 2) is redrawn, so exactly ``n`` obstacles are returned.

    Returns (n, 6) rows ``[kind, x, y, a, b, yaw]`` (see :class:`WorldMap`).
    """
    out = np.zeros((n, 6))
    filled = 0
    while filled < n:
        m = n - filled
        kind = (rng.random(m) >= config.cylinder_fraction).astype(float)
        xy = rng.uniform([0.0, 0.0], [config.width, config.height], size=(m, 2))
        diam = rng.uniform(*config.cylinder_diameter, size=m)
        sides = rng.uniform(*config.box_side, size=(m, 2))
        yaw = rng.uniform(-np.pi, np.pi, size=m)
        a = np.where(kind == CYLINDER, diam, sides[:, 0])
        b = np.where(kind == CYLINDER, 0.0, sides[:, 1])
        bound = np.where(kind == CYLINDER, 0.5 * diam, 0.5 * np.hypot(sides[:, 0], sides[:, 1]))
        dist = np.linalg.norm(xy[:, None, :] - keep_clear[None, :, :], axis=-1).min(axis=1)
        ok = dist - bound > config.clear_radius
        rows = np.column_stack([kind, xy, a, b, yaw])[ok]
        out[filled:filled + len(rows)] = rows
        filled += len(rows)
    return out


def rasterise(obstacles: np.ndarray, config: MapConfig) -> OccupancyGrid:
    """Burn obstacles (n, 6) into a bool grid: a cell is occupied when its centre lies inside
    a cylinder (distance to centre <= d/2) or inside a rotated box (|local x| <= a/2 and
    |local y| <= b/2). Returns the (ny, nx) :class:`OccupancyGrid`."""
    res = config.resolution
    nx, ny = int(round(config.width / res)), int(round(config.height / res))
    occ = np.zeros((ny, nx), dtype=bool)
    for kind, x, y, a, b, yaw in obstacles:
        r = 0.5 * a if kind == CYLINDER else 0.5 * math.hypot(a, b)
        ix0, ix1 = max(int((x - r) / res), 0), min(int((x + r) / res) + 1, nx)
        iy0, iy1 = max(int((y - r) / res), 0), min(int((y + r) / res) + 1, ny)
        if ix0 >= ix1 or iy0 >= iy1:
            continue
        cx = (np.arange(ix0, ix1) + 0.5) * res - x          # (w,) cell centres relative to obs
        cy = (np.arange(iy0, iy1) + 0.5) * res - y          # (h,)
        dx, dy = np.meshgrid(cx, cy)                        # (h, w)
        if kind == CYLINDER:
            inside = dx * dx + dy * dy <= r * r
        else:
            c, s = math.cos(yaw), math.sin(yaw)
            inside = (np.abs(c * dx + s * dy) <= 0.5 * a) & (np.abs(-s * dx + c * dy) <= 0.5 * b)
        occ[iy0:iy1, ix0:ix1] |= inside
    return OccupancyGrid(occ, res, (0.0, 0.0))


def generate_map(rng: np.random.Generator, n_obstacles: int,
                 config: MapConfig | None = None) -> WorldMap:
    """Draw one random map with ``n_obstacles`` obstacles (the paper's Eq. 7).

    Args:
        rng: the only source of randomness (same generator state -> identical map).
        n_obstacles: number of obstacles n_i (see :func:`curriculum_n_obstacles`).
        config: :class:`MapConfig`; the paper's 50 m x 50 m map by default.

    Returns a :class:`WorldMap` whose start and goal lie in free space with
    ``config.clear_radius`` of clearance and whose start heading points at the goal.
    """
    config = config or MapConfig()
    if n_obstacles < 0:
        raise ValueError(f"n_obstacles must be >= 0; got {n_obstacles}")
    start, goal = sample_start_goal(rng, config)
    obstacles = sample_obstacles(rng, int(n_obstacles), config, np.stack([start, goal]))
    grid = rasterise(obstacles, config)
    d = goal - start
    return WorldMap(grid=grid, start=start, goal=goal,
                    start_yaw=float(math.atan2(d[1], d[0])), obstacles=obstacles)


# --- 2. Curriculum and evaluation sets -----------------------------------------------------------


@dataclass(frozen=True)
class CurriculumConfig:
    """The paper's Eq. 7: the number of obstacles grows with the episode index."""

    n0: float = 50
    """Initial number of obstacles n_0."""
    k: float = 1.0
    """Growth rate k (obstacles per episode)."""
    n_max: int = 250
    """Maximum number of obstacles n_max."""


def curriculum_n_obstacles(i: int, config: CurriculumConfig | None = None) -> int:
    """Eq. 7: ``n_i = min(ceil(n0 + k*i), n_max)`` for training episode ``i`` (0-based)."""
    c = config or CurriculumConfig()
    if i < 0:
        raise ValueError(f"episode index must be >= 0; got {i}")
    return int(min(math.ceil(c.n0 + c.k * i), c.n_max))


EVAL_SEED_BASE = 2**32
"""Every evaluation seed is >= this; every training seed is < it (so they never overlap)."""

EVAL_SETS: dict[str, tuple[int, int, int]] = {
    "val": (1, 100, 250),
    "test": (2, 200, 250),
    "bench": (3, 1000, 250),
    "final": (7, 500, 250),
}
"""Named held-out sets: name -> (set index, number of maps, number of obstacles). ``val``: model
selection (``selection.select_policy``) and tuning. ``test``: a *development* set (every change up
to 2026-12-13 was measured and presets were chosen on it, ``benchmarks/RESULTS.md``; kept for those
tables, it is held out from nothing). ``bench``: the benchmarks' maps. ``final``: the maps the
claims are measured on, and nothing else (``FINAL_SET``); index 7, not the next free 4, because 4-6
are what anyone reaching for "the next set" would have drawn ad hoc, so no development step can have
seen these maps."""

FINAL_SET = "final"
"""The held-out set the claims are measured on: model selection refuses it
(``selection.select_policy``), and nothing is tuned on it."""


def training_seed(run_seed: int, episode: int) -> int:
    """The map seed of training episode ``episode`` in a run seeded ``run_seed``.

    Hashes (run_seed, episode) with :class:`numpy.random.SeedSequence` into [0, 2**32), which
    is disjoint from every evaluation seed (>= ``EVAL_SEED_BASE``).
    """
    ss = np.random.SeedSequence([int(run_seed), int(episode), 0x7A11])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def evaluation_seeds(name: str, n: int | None = None) -> np.ndarray:
    """The first ``n`` (default: all) map seeds (int64 array) of held-out set ``name``.

    Seeds are ``EVAL_SEED_BASE * (1 + set index) + j``, so they are >= 2**32 and sets are
    disjoint from each other and from training.
    """
    if name not in EVAL_SETS:
        raise KeyError(f"unknown evaluation set {name!r}; known: {sorted(EVAL_SETS)}")
    index, size, _ = EVAL_SETS[name]
    return set_seeds(name, index, size, n)


def set_seeds(name: str, index: int, size: int, n: int | None = None) -> np.ndarray:
    """The first ``n`` (default: all ``size``) seeds of the held-out set ``name`` with set
    index ``index``: ``EVAL_SEED_BASE * (1 + index) + j`` (int64); ``ValueError`` for ``n``
    out of range."""
    n = size if n is None else int(n)
    if not 0 <= n <= size:
        raise ValueError(f"set {name!r} has {size} maps; asked for {n}")
    return EVAL_SEED_BASE * (1 + index) + np.arange(n, dtype=np.int64)


def map_from_seed(seed: int, n_obstacles: int, config: MapConfig | None = None) -> WorldMap:
    """``generate_map(np.random.default_rng(seed), n_obstacles, config)``."""
    return generate_map(np.random.default_rng(int(seed)), n_obstacles, config)


# --- 3. The rover: a kinematic bicycle with a grip limit -----------------------------------------

GRAVITY = 9.81
"""g in m/s^2."""


@dataclass(frozen=True)
class RoverConfig:
    """The rover's body and actuators (the paper's Table 1 where it gives a value)."""

    wheel_base: float = 0.31
    """L, GND_WHEEL_BASE in metres."""
    max_steer: float = 0.7854
    """GND_MAX_ANG, maximum steering angle in radians."""
    max_steer_rate: float = 6.0
    """Steering servo slew-rate limit in rad/s (a hobby servo: about 0.17 s per 60 deg)."""
    max_accel: float = 4.0
    """Motor acceleration limit in m/s^2 (forward)."""
    max_brake: float = 6.0
    """Braking deceleration limit in m/s^2."""
    max_speed: float = 6.0
    """Top speed of the motor in m/s."""
    mu: float = 0.35
    """Tyre-ground friction coefficient: total (lateral + longitudinal) acceleration <= mu*g
    (0.35: small tyres on grass or loose gravel; mu*g = 3.4 m/s^2 also caps the braking)."""
    mu_slide_ratio: float = 0.7
    """Kinetic / static friction: while sliding the grip drops to ``mu_slide_ratio * mu * g``
    until the demand falls below it (1.0: no drop)."""
    radius: float = 0.25
    """Radius of the circular footprint in metres (collision test and planner inflation)."""
    dt: float = 0.02
    """Integration step in seconds (0.02 s = 50 Hz)."""


@dataclass(frozen=True)
class RoverState:
    """The rover's state (world frame).

    Attributes:
        p: (2,) position [x, y] in metres.
        yaw: heading psi in radians.
        v: forward speed in m/s (>= 0; the rover does not reverse).
        steer: current steering angle delta in radians.
        yaw_rate: psi-dot of the last step in rad/s.
        a_lon: longitudinal acceleration of the last step in m/s^2.
        sliding: True if the last step hit the grip limit.
    """

    p: np.ndarray
    yaw: float
    v: float = 0.0
    steer: float = 0.0
    yaw_rate: float = 0.0
    a_lon: float = 0.0
    sliding: bool = False

    @property
    def velocity(self) -> np.ndarray:
        """(2,) world velocity v * [cos psi, sin psi] in m/s."""
        return self.v * np.array([math.cos(self.yaw), math.sin(self.yaw)])


def bicycle_step(state: RoverState, steer_cmd: float, accel_cmd: float,
                 config: RoverConfig) -> RoverState:
    """Advance the kinematic bicycle by one step ``config.dt`` with a grip limit.

    1. Steering slews towards ``steer_cmd`` at most ``max_steer_rate * dt`` and is clipped to
       ``+-max_steer``.
    2. Kinematic curvature ``kappa = tan(delta) / L`` (turning radius ``L / tan(delta)``).
    3. Grip: if the lateral acceleration ``v^2 * |kappa|`` exceeds ``mu*g`` the tyres slide and
       the path curvature saturates at ``mu*g / v^2`` -- the rover runs wide (understeer).
       Once sliding, the limit is the kinetic ``mu_slide_ratio * mu * g`` until grip returns.
    4. Longitudinal acceleration is the command clipped to the motor / brake limits and to what
       the friction circle leaves, ``sqrt((mu*g)^2 - a_lat^2)``.
    5. Midpoint integration of ``x' = v cos psi, y' = v sin psi, psi' = v * kappa``.

    Args: the current :class:`RoverState`, the steering angle command (rad), the longitudinal
    acceleration command (m/s^2) and the :class:`RoverConfig`.
    """
    c, dt = config, config.dt
    rate = c.max_steer_rate * dt
    steer = state.steer + min(max(steer_cmd - state.steer, -rate), rate)
    steer = min(max(steer, -c.max_steer), c.max_steer)
    kappa = math.tan(steer) / c.wheel_base
    grip = c.mu * GRAVITY * (c.mu_slide_ratio if state.sliding else 1.0)
    v2 = state.v * state.v
    sliding = v2 * abs(kappa) > grip
    if sliding:
        kappa = math.copysign(grip / v2, kappa)
    a_lat = v2 * abs(kappa)
    a_lon_cap = math.sqrt(max(grip * grip - a_lat * a_lat, 0.0))
    a = min(max(accel_cmd, -c.max_brake, -a_lon_cap), c.max_accel, a_lon_cap)
    v_new = min(max(state.v + a * dt, 0.0), c.max_speed)
    v_mid = 0.5 * (state.v + v_new)
    yaw_rate = v_mid * kappa
    yaw_mid = state.yaw + 0.5 * yaw_rate * dt
    p = state.p + v_mid * dt * np.array([math.cos(yaw_mid), math.sin(yaw_mid)])
    yaw = (state.yaw + yaw_rate * dt + math.pi) % (2 * math.pi) - math.pi
    return RoverState(p=p, yaw=yaw, v=v_new, steer=steer, yaw_rate=yaw_rate,
                      a_lon=(v_new - state.v) / dt, sliding=sliding)


# --- 4. The world: driving, sensing, collisions --------------------------------------------------


@dataclass(frozen=True)
class WorldConfig:
    """The simulated world around the rover."""

    sensing_range: float = 5.0
    """Obstacles are perceived within this distance in metres, all around and without
    occlusion, as the paper's map server reports them (EGO's sensing horizon)."""
    sense_period: float = 0.1
    """Seconds between two sensor updates (a 10 Hz sensor)."""
    goal_radius: float = 0.5
    """The goal counts as reached within this distance in metres."""


TRACE_COLUMNS = ("t", "x", "y", "yaw", "v", "yaw_rate")
"""The columns of a drive's trace (:class:`DriveResult`, ``episodes.EpisodeResult``): time s,
position m (x east, y north), yaw rad (0 east, counter-clockwise), speed m/s, yaw rate rad/s;
``trace[:, TRACE_COLUMNS.index("v")]`` is the speed."""


@dataclass
class DriveResult:
    """What happened while driving for one period.

    Attributes:
        collided: the footprint touched an obstacle (or left the map).
        reached: the rover came within ``goal_radius`` of the goal.
        duration: simulated seconds actually driven (stops early on collision / goal).
        trace: (k, 6) rows ``[t, x, y, yaw, v, yaw_rate]`` (:data:`TRACE_COLUMNS`) at every
            integration step.
        slid: number of integration steps at the grip limit.
    """

    collided: bool
    reached: bool
    duration: float
    trace: np.ndarray
    slid: int


class World:
    """A :class:`WorldMap`, the rover on it and what the rover knows.

    ``drive(path, duration)`` integrates the rover under its tracker (a
    :class:`~ugvlearn.control.PathTracker` unless one is given: anything with ``set_path``,
    ``command(state) -> (steer, accel, info)`` and ``clock``) at ``1 / rover.dt`` Hz, re-senses
    every ``sense_period``, and tests the circular footprint against the *true* map at every
    step.

    Attributes: ``map`` (:class:`WorldMap`), ``state`` (:class:`RoverState`), ``time`` (s
    driven), ``tracker`` (:class:`~ugvlearn.control.PathTracker`; its ``clock``: s since the
    path was set), ``known`` (:class:`~ugvlearn.sensing.KnownMap`) and ``truth``, the grid
    collisions are tested against (``map.grid`` unless :meth:`set_truth` replaced it). The
    known map is inflated for the planner by ``inflation`` metres (default: the rover's
    radius).
    """

    def __init__(self, world_map: WorldMap, rover: RoverConfig | None = None,
                 controller: ControllerConfig | None = None, config: WorldConfig | None = None,
                 tracker=None, inflation: float | None = None):
        self.map = world_map
        self.rover = rover or RoverConfig()
        self.config = config or WorldConfig()
        self.tracker = tracker or PathTracker(self.rover, controller)
        self.state = RoverState(p=np.asarray(world_map.start, float).copy(),
                                yaw=world_map.start_yaw)
        self.time = 0.0
        self.known = KnownMap(world_map.grid, self.config.sensing_range,
                              self.rover.radius if inflation is None else inflation)
        self._since_sense = 0.0
        self.set_truth(world_map.grid)
        self.known.sense(self.state.p)

    def set_truth(self, grid: OccupancyGrid) -> None:
        """Collide with and sense ``grid`` from now on (same shape, resolution and origin as
        ``map.grid``). ``World`` sets the map's true grid; a rollout on what the rover knows
        (``benchmarks/bench_adaptive.py``) sets the known map, so that nothing surprises it."""
        self.truth = grid
        self.known.true = grid
        self._clearance = grid.distance_to_obstacle()              # (ny, nx) metres

    def clearance(self, p: np.ndarray) -> float:
        """Distance (m) from the cell containing ``p`` to the nearest true obstacle cell centre
        (0 off the map)."""
        ix, iy = self.truth.to_cell(p)
        ny, nx = self._clearance.shape
        if not (0 <= ix < nx and 0 <= iy < ny):
            return 0.0
        return float(self._clearance[iy, ix])

    def in_collision(self, p: np.ndarray) -> bool:
        """True if the footprint (radius ``rover.radius``) centred at ``p`` covers the centre
        of an occupied true cell, or ``p`` is off the map."""
        return self.clearance(p) <= self.rover.radius

    def at_goal(self, p: np.ndarray) -> bool:
        """True within ``goal_radius`` of the goal."""
        return float(np.linalg.norm(p - self.map.goal)) <= self.config.goal_radius

    def drive(self, path: Path | None, duration: float) -> DriveResult:
        """Follow ``path`` for ``duration`` seconds, rounded to whole integration steps
        (``None`` keeps the current path). Stops early on a collision or at the goal."""
        if path is not None:
            self.tracker.set_path(path)
        dt = self.rover.dt
        n = max(int(round(duration / dt)), 1)
        rows, slid, collided, reached = [], 0, False, False
        for _ in range(n):
            steer, accel, _ = self.tracker.command(self.state)
            self.state = bicycle_step(self.state, steer, accel, self.rover)
            self.time += dt
            slid += self.state.sliding
            s = self.state
            rows.append((self.time, s.p[0], s.p[1], s.yaw, s.v, s.yaw_rate))
            self._since_sense += dt
            if self._since_sense >= self.config.sense_period - 1e-9:
                self.known.sense(s.p)
                self._since_sense = 0.0
            if self.in_collision(s.p):
                collided = True
                break
            if self.at_goal(s.p):
                reached = True
                break
        return DriveResult(collided, reached, len(rows) * dt, np.array(rows), slid)
