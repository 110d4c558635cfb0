"""The world: random obstacle maps, the curriculum, the rover and its sensing.

This module replaces the paper's Gazebo + Swarm Playground + PX4 stack (``paper.txt`` IV-A,
IV-B-1). It knows nothing of learning or of the planner: ``ugvlearn.env`` joins the two.

Four parts, in the order a reader meets them:

1. **Maps** -- :func:`generate_map` draws ``n`` cylinders and boxes with centres uniform on the
   W x H = 50 m x 50 m map (``paper.txt`` Eq. 7, ``obs_j ~ U``), keeps a disc around the start
   and the goal clear, and rasterises them into an :class:`~ugvlearn.grid.OccupancyGrid`.
2. **Curriculum and seeds** -- :func:`curriculum_n_obstacles` is Eq. 7,
   ``n_i = min(ceil(n0 + k*i), n_max)``; :func:`training_seed` and :func:`evaluation_seeds`
   give map seeds whose ranges never overlap (training < 2**32 <= evaluation).
3. **The rover** -- a kinematic bicycle (``paper.txt`` Table 1: wheel base 0.31 m, steering
   limit 0.7854 rad) with a steering-rate limit, a motor acceleration / braking limit and a
   friction-circle grip limit, plus PX4-style L1 lateral guidance and a speed PI.
4. **Sensing** -- :class:`KnownMap` accumulates what the sensor sees of the true map: by
   default every obstacle within 5 m all around, as the paper's simulator (Swarm Playground's
   map server) reports it; a forward depth camera (87 deg field of view, line of sight) is a
   configuration away. What has not been seen counts as free. :class:`World` ties map,
   rover, controllers and sensing together and tests collisions against the *true* map.

World frame: x east, y north, metres; headings in radians, counter-clockwise from +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ugvlearn.grid import OccupancyGrid

# =============================================================================================
# 1. Maps
# =============================================================================================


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
    """Draw a start uniform on the map (inside the edge margin) and a goal at a distance drawn
    from ``config.goal_distance`` in a uniform random direction, also inside the margin.

    Returns (start (2,), goal (2,)) in metres. Rejection sampling; raises ``ValueError`` if the
    requested distance cannot fit on the map.
    """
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
    """Draw one random map with ``n_obstacles`` obstacles (``paper.txt`` Eq. 7).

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


# =============================================================================================
# 2. Curriculum and seeds
# =============================================================================================


@dataclass(frozen=True)
class CurriculumConfig:
    """Eq. 7 of ``paper.txt``: the number of obstacles grows with the episode index."""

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
"""Named held-out sets: name -> (set index, number of maps, number of obstacles).

* ``val``: model selection (``train.select_policy``) and tuning;
* ``test``: a *development* set. Sessions 1-9 measured every change on it and chose presets
  by it (``benchmarks/RESULTS.md``); kept for continuity with those tables, it is no longer
  held out from anything;
* ``bench``: the benchmarks' maps;
* ``final``: the maps the claims are measured on, and nothing else (``FINAL_SET``). Set
  index 7, not the next free index 4: seeds at ``EVAL_SEED_BASE * 5 + j`` are what a session
  reaching for "the next set" would have drawn ad hoc, and 5 and 6 are skipped for the same
  reason, so no development step can have seen these maps.
"""

FINAL_SET = "final"
"""The held-out set the claims are measured on: model selection refuses it
(``train.select_policy``), and nothing is tuned on it."""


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
    n = size if n is None else int(n)
    if not 0 <= n <= size:
        raise ValueError(f"set {name!r} has {size} maps; asked for {n}")
    return EVAL_SEED_BASE * (1 + index) + np.arange(n, dtype=np.int64)


def is_evaluation_seed(seed: int) -> bool:
    """True for a seed drawn from an evaluation set (never for a training seed)."""
    return int(seed) >= EVAL_SEED_BASE


def map_from_seed(seed: int, n_obstacles: int, config: MapConfig | None = None) -> WorldMap:
    """``generate_map(np.random.default_rng(seed), n_obstacles, config)``."""
    return generate_map(np.random.default_rng(int(seed)), n_obstacles, config)


def evaluation_maps(name: str, n: int | None = None,
                    config: MapConfig | None = None) -> list[WorldMap]:
    """The first ``n`` maps of held-out set ``name``, at that set's obstacle count."""
    n_obs = EVAL_SETS[name][2] if name in EVAL_SETS else 0
    return [map_from_seed(s, n_obs, config) for s in evaluation_seeds(name, n)]


# =============================================================================================
# 3. The rover: kinematic bicycle, PX4-style L1 guidance and speed PI
# =============================================================================================

GRAVITY = 9.81
"""g in m/s^2."""


@dataclass(frozen=True)
class RoverConfig:
    """The rover's body and actuators (``paper.txt`` Table 1 where it gives a value)."""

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
    def heading(self) -> np.ndarray:
        """(2,) unit vector [cos psi, sin psi]."""
        return np.array([math.cos(self.yaw), math.sin(self.yaw)])

    @property
    def velocity(self) -> np.ndarray:
        """(2,) world velocity v * [cos psi, sin psi] in m/s."""
        return self.v * self.heading

    @property
    def acceleration(self) -> np.ndarray:
        """(2,) world acceleration: a_lon along the heading + v * psi-dot to its left, m/s^2."""
        h = self.heading
        return self.a_lon * h + self.v * self.yaw_rate * np.array([-h[1], h[0]])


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

    Args:
        state: current :class:`RoverState`.
        steer_cmd: steering angle command in radians.
        accel_cmd: longitudinal acceleration command in m/s^2.
        config: :class:`RoverConfig`.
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


@dataclass(frozen=True)
class ControllerConfig:
    """PX4-style rover position control (``paper.txt`` Table 1; GND_SP_CTRL_MODE = speed)."""

    l1_period: float = 1.0
    """GND_L1_PERIOD T in seconds."""
    l1_damping: float = 0.75
    """GND_L1_DAMPING zeta."""
    l1_min_distance: float = 0.4
    """Floor on the L1 distance in metres (PX4's L1 distance goes to 0 with the speed)."""
    min_guidance_speed: float = 0.3
    """Speed floor (m/s) used in the L1 equations so that they stay defined at standstill."""
    speed_kp: float = 3.0
    """Speed PI proportional gain, (m/s^2) per (m/s)."""
    speed_ki: float = 1.0
    """Speed PI integral gain, (m/s^2) per m."""
    speed_i_max: float = 2.0
    """Anti-windup clamp on the integral term, m/s^2."""
    search_window: int = 40
    """Path segments searched ahead of the last projection at every step (speed only)."""
    speed_lookahead: float = 0.33
    """Seconds ahead on a timed path at which the speed setpoint is read. With 1 / speed_kp
    this is acceleration feed-forward: kp (v(t + 1/kp) - v) ~ kp (v(t) - v) + dv/dt."""


@dataclass(frozen=True)
class Path:
    """A polyline to track with a speed setpoint per vertex.

    Attributes:
        points: (m, 2) vertices in metres, in driving order (m >= 1).
        speeds: (m,) speed setpoints in m/s at the vertices.
        times: optional (m,) increasing times in seconds of the vertices (a timed trajectory).
            With times the speed setpoint is read at the time since the path was set (like
            EGO-Planner's trajectory server); without, at the rover's projection on the path.
    """

    points: np.ndarray
    speeds: np.ndarray
    times: np.ndarray | None = None

    def __post_init__(self):
        pts = np.asarray(self.points, dtype=float).reshape(-1, 2)
        spd = np.asarray(self.speeds, dtype=float).reshape(-1)
        if len(pts) == 0 or len(pts) != len(spd):
            raise ValueError("Path needs m >= 1 points and as many speeds")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "speeds", spd)
        if self.times is not None:
            t = np.asarray(self.times, dtype=float).reshape(-1)
            if len(t) != len(pts):
                raise ValueError("Path.times needs one time per point")
            object.__setattr__(self, "times", t)

    def speed_setpoint(self, seg: int, u: float, t: float) -> float:
        """Speed setpoint in m/s: at time ``t`` (s since the path was set) for a timed path,
        else interpolated at the projection (segment ``seg``, fraction ``u``)."""
        if self.times is not None:
            return float(np.interp(t, self.times, self.speeds))
        spd = self.speeds
        return float(spd[seg] + u * (spd[min(seg + 1, len(spd) - 1)] - spd[seg]))


def l1_distance(speed: float, config: ControllerConfig) -> float:
    """PX4's L1 distance ``L1 = zeta * T * V / pi`` (floored at ``l1_min_distance``), metres."""
    v = max(speed, config.min_guidance_speed)
    return max(config.l1_damping * config.l1_period * v / math.pi, config.l1_min_distance)


def l1_steering(eta: float, speed: float, l1: float, wheel_base: float,
                config: ControllerConfig) -> tuple[float, float]:
    """L1 guidance law: ``a_lat = 4 zeta^2 V^2 sin(eta) / L1`` and ``delta = atan(L a_lat / V^2)``.

    Args:
        eta: angle (rad) from the velocity vector to the L1 reference point, clipped to +-pi/2.
        speed: V in m/s (floored at ``min_guidance_speed``).
        l1: L1 distance in metres.
        wheel_base: L in metres.
    Returns (a_lat in m/s^2, steering command delta in rad, not yet clipped).
    """
    v = max(speed, config.min_guidance_speed)
    eta = min(max(eta, -math.pi / 2), math.pi / 2)
    a_lat = 4.0 * config.l1_damping ** 2 * v * v * math.sin(eta) / l1
    return a_lat, math.atan(wheel_base * a_lat / (v * v))


def project_on_path(p: np.ndarray, points: np.ndarray, start: int = 0,
                    window: int | None = None) -> tuple[int, float]:
    """Closest point on the polyline ``points`` (m, 2) to ``p`` (2,), searching segments
    ``start, ..., start + window - 1`` only (progress never goes backwards; ``window=None``:
    to the end).

    Returns (segment index i, fraction u in [0, 1]); the point is ``P_i + u (P_{i+1} - P_i)``.
    A one-point path returns (0, 0.0).
    """
    if len(points) < 2:
        return 0, 0.0
    stop = len(points) if window is None else min(start + window + 1, len(points))
    a, b = points[start:stop - 1], points[start + 1:stop]
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    u = np.clip(np.einsum("ij,ij->i", p - a, ab) / L2, 0.0, 1.0)
    d2 = np.sum((a + u[:, None] * ab - p) ** 2, axis=1)
    k = int(np.argmin(d2))
    return start + k, float(u[k])


def l1_reference_point(p: np.ndarray, points: np.ndarray, seg: int, u: float,
                       l1: float, window: int = 64) -> np.ndarray:
    """The L1 reference point: the first intersection, beyond the projection (seg, u), of the
    path with the circle of radius ``l1`` around ``p``. If the rover is more than ``l1`` off the
    path, the projection itself; if the path ends inside the circle, its last point. (2,).
    The next ``window`` vertices are searched first, then the rest."""
    q = points[seg] + u * (points[min(seg + 1, len(points) - 1)] - points[seg])
    dq = q - p
    if dq[0] * dq[0] + dq[1] * dq[1] >= l1 * l1:
        return q
    rest = points[seg + 1:seg + 1 + window]
    beyond = np.einsum("ij,ij->i", rest - p, rest - p) >= l1 * l1
    if not beyond.any() and seg + 1 + window < len(points):
        rest = points[seg + 1:]
        beyond = np.einsum("ij,ij->i", rest - p, rest - p) >= l1 * l1
    if not beyond.any():
        return points[-1]
    j = seg + 1 + int(np.argmax(beyond))                 # first vertex outside the circle
    a = q if j == seg + 1 else points[j - 1]               # inside, b outside: one root in (0,1]
    d = points[j] - a
    f = a - p
    A, B, C = d @ d, 2 * f @ d, f @ f - l1 * l1
    t = (-B + math.sqrt(max(B * B - 4 * A * C, 0.0))) / (2 * A)
    return a + min(max(t, 0.0), 1.0) * d


class PathTracker:
    """PX4-style position control along a :class:`Path`: L1 lateral guidance + speed PI.

    State (explicit, reset by :meth:`set_path`): the progress segment index and the speed PI's
    integral. Call :meth:`command` once per integration step.
    """

    def __init__(self, rover: RoverConfig, config: ControllerConfig | None = None):
        self.rover = rover
        self.config = config or ControllerConfig()
        self.path: Path | None = None
        self.seg = 0
        self.clock = 0.0
        self.integral = 0.0

    def set_path(self, path: Path, keep_integral: bool = True) -> None:
        """Track a new path from its start (the speed PI integral is kept by default)."""
        self.path, self.seg, self.clock = path, 0, 0.0
        if not keep_integral:
            self.integral = 0.0

    def command(self, state: RoverState) -> tuple[float, float, dict]:
        """Return (steering command rad, acceleration command m/s^2, debug dict).

        With no path (or a one-point path) the rover brakes with the wheels straight ahead.
        """
        c = self.config
        if self.path is None or len(self.path.points) < 2:
            return 0.0, -self.rover.max_brake, {"speed_sp": 0.0}
        pts = self.path.points
        self.seg, u = project_on_path(state.p, pts, self.seg, window=c.search_window)
        self.clock += self.rover.dt
        speed_sp = self.path.speed_setpoint(self.seg, u, self.clock + c.speed_lookahead)
        l1 = l1_distance(state.v, c)
        ref = l1_reference_point(state.p, pts, self.seg, u, l1)
        to_ref = ref - state.p
        eta = math.atan2(to_ref[1], to_ref[0]) - state.yaw
        eta = (eta + math.pi) % (2 * math.pi) - math.pi
        a_lat, steer_cmd = l1_steering(eta, state.v, l1, self.rover.wheel_base, c)
        # Speed PI (GND_SP_CTRL_MODE = speed): a = kp * e + ki * integral(e dt), clamped.
        err = speed_sp - state.v
        self.integral = min(max(self.integral + c.speed_ki * err * self.rover.dt,
                                -c.speed_i_max), c.speed_i_max)
        accel_cmd = c.speed_kp * err + self.integral
        return steer_cmd, accel_cmd, {"speed_sp": speed_sp, "l1": l1, "eta": eta,
                                      "a_lat_cmd": a_lat, "ref": ref}


def save_map(path, world_map: WorldMap) -> None:
    """Write a :class:`world.WorldMap` to an ``.npz`` (occupied, resolution, origin, start,
    goal, start_yaw, obstacles)."""
    g = world_map.grid
    np.savez_compressed(path, occupied=g.occupied, resolution=g.resolution,
                        origin=np.asarray(g.origin), start=world_map.start, goal=world_map.goal,
                        start_yaw=world_map.start_yaw, obstacles=world_map.obstacles)


def load_map(path) -> WorldMap:
    """Read a map written by :func:`save_map` (``allow_pickle=False``); a file that is not one
    raises ``ValueError`` naming the path and what is wrong."""
    try:
        with np.load(path, allow_pickle=False) as z:
            grid = OccupancyGrid(z["occupied"].astype(bool), float(z["resolution"]),
                                 tuple(z["origin"]))
            return WorldMap(grid=grid, start=z["start"].astype(float),
                            goal=z["goal"].astype(float), start_yaw=float(z["start_yaw"]),
                            obstacles=z["obstacles"])
    except FileNotFoundError:
        raise ValueError(f"no map file {str(path)!r}") from None
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise ValueError(f"{str(path)!r} is not a map written by `ugvlearn simrover "
                         f"--save-map` ({type(e).__name__}: {e})") from None


# =============================================================================================
# 4. Sensing and the simulated world
# =============================================================================================


def disk_offsets(radius: float, resolution: float) -> np.ndarray:
    """(2R+1, 2R+1) bool mask of cell offsets whose centre distance is <= ``radius`` metres,
    with R = floor(radius / resolution)."""
    r = int(math.floor(radius / resolution + 1e-9))
    k = np.arange(-r, r + 1) * resolution
    return k[None, :] ** 2 + k[:, None] ** 2 <= radius * radius + 1e-9


class KnownMap:
    """What the rover has seen: the true map revealed around its path.

    ``occupied`` (ny, nx) bool accumulates; unknown cells are free. ``inflated`` is
    ``occupied`` grown by ``inflate_radius`` (same rule as :meth:`OccupancyGrid.inflate`),
    kept up to date incrementally because dilation distributes over union.

    The sensor sees occupied cells within ``sensing_range``; optionally only inside a
    field of view ``fov`` (radians, centred on the heading; ``2*pi`` = all around) and only
    where the line of sight is clear (``line_of_sight``, see :func:`visible_cells`).
    """

    def __init__(self, true_grid: OccupancyGrid, sensing_range: float = 5.0,
                 inflate_radius: float = 0.0, fov: float = 2 * math.pi,
                 line_of_sight: bool = False):
        self.true = true_grid
        self.occupied = np.zeros(true_grid.shape, dtype=bool)
        self.inflated = np.zeros(true_grid.shape, dtype=bool)
        self.sensing_range = sensing_range
        self.fov = fov
        self.line_of_sight = line_of_sight
        self._sense_mask = disk_offsets(sensing_range, true_grid.resolution)
        self._inflate_mask = disk_offsets(inflate_radius, true_grid.resolution)

    @property
    def grid(self) -> OccupancyGrid:
        """The known map as an :class:`OccupancyGrid` (a copy)."""
        return OccupancyGrid(self.occupied.copy(), self.true.resolution, self.true.origin)

    @property
    def inflated_grid(self) -> OccupancyGrid:
        """The known map inflated by the rover radius, for the planner (a copy)."""
        return OccupancyGrid(self.inflated.copy(), self.true.resolution, self.true.origin)

    def sense(self, p: np.ndarray, yaw: float = 0.0) -> int:
        """Reveal what the sensor at ``p`` (2,) facing ``yaw`` (rad) sees (range measured from
        the centre of ``p``'s cell). Returns the number of newly seen occupied cells."""
        cell = self.true.to_cell(p)
        seen, (y0, x0) = _stamp(self.true.occupied, self._sense_mask, cell)
        if seen.size and (self.fov < 2 * math.pi or self.line_of_sight):
            iy, ix = np.nonzero(seen)
            rel = self.true.to_world(np.column_stack([ix + x0, iy + y0])) - \
                self.true.to_world(cell)
            keep = visible_cells(rel, yaw, self.fov, self.line_of_sight,
                                 self.true.resolution)
            seen = np.zeros_like(seen)
            seen[iy[keep], ix[keep]] = True
        new = seen & ~self.occupied[y0:y0 + seen.shape[0], x0:x0 + seen.shape[1]]
        n = int(new.sum())
        if n:
            self.occupied[y0:y0 + new.shape[0], x0:x0 + new.shape[1]] |= new
            self._dilate_into(new, y0, x0)
        return n

    def _dilate_into(self, new: np.ndarray, y0: int, x0: int) -> None:
        """``inflated |= dilate(new)``: OR the inflation disc onto every new cell (few cells
        per update, so this beats a full morphological dilation)."""
        mask = self._inflate_mask
        r = mask.shape[0] // 2
        ny, nx = self.inflated.shape
        for iy, ix in zip(*np.nonzero(new)):
            cy, cx = iy + y0, ix + x0
            ys, ye = max(cy - r, 0), min(cy + r + 1, ny)
            xs, xe = max(cx - r, 0), min(cx + r + 1, nx)
            self.inflated[ys:ye, xs:xe] |= mask[ys - cy + r:ye - cy + r, xs - cx + r:xe - cx + r]


def visible_cells(rel: np.ndarray, yaw: float, fov: float, line_of_sight: bool,
                  resolution: float, bin_width: float = math.radians(1.0)) -> np.ndarray:
    """Which occupied cells a sensor at the origin facing ``yaw`` sees.

    Args:
        rel: (k, 2) occupied cell centres relative to the sensor, metres.
        fov: field of view in radians centred on ``yaw`` (``>= 2*pi``: all around).
        line_of_sight: if True, a cell is seen only if no occupied cell lies in front of it:
            a polar z-buffer with bins of ``bin_width`` holds the nearest occupied distance
            over each cell's angular extent ``+-atan(res / 2 / d)``, and a cell is visible
            when it is within one cell of the z-buffer at its centre angle (so the front
            faces of obstacles are seen, what hides behind them is not).
    Returns (k,) bool.
    """
    d = np.hypot(rel[:, 0], rel[:, 1])
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    keep = np.ones(len(rel), dtype=bool)
    if fov < 2 * math.pi:
        off = (ang - yaw + math.pi) % (2 * math.pi) - math.pi
        keep &= np.abs(off) <= 0.5 * fov
    if line_of_sight and keep.any():                 # occluders outside the FOV are ignored
        idx = np.flatnonzero(keep)
        dk = d[idx]
        n_bins = int(math.ceil(2 * math.pi / bin_width))
        centre = np.floor((ang[idx] + math.pi) / bin_width).astype(np.int64) % n_bins
        half = np.arctan2(0.5 * resolution, np.maximum(dk, 1e-9))
        span = np.ceil(half / bin_width).astype(np.int64)
        zbuf = np.full(n_bins, np.inf)
        for k in range(-int(span.max()), int(span.max()) + 1):
            m = np.abs(k) <= span
            np.minimum.at(zbuf, (centre[m] + k) % n_bins, dk[m])
        keep[idx] = dk <= zbuf[centre] + resolution
    return keep


def _stamp(true: np.ndarray, mask: np.ndarray, cell: np.ndarray):
    """Cells of ``true & mask`` in the mask's window centred on ``cell`` [ix, iy], clipped to
    the map. Returns (cells (h, w) bool, (y0, x0) of the window)."""
    r = mask.shape[0] // 2
    ny, nx = true.shape
    ix, iy = int(cell[0]), int(cell[1])
    x0, x1 = max(ix - r, 0), min(ix + r + 1, nx)
    y0, y1 = max(iy - r, 0), min(iy + r + 1, ny)
    if x0 >= x1 or y0 >= y1:
        return np.zeros((0, 0), dtype=bool), (0, 0)
    m = mask[y0 - (iy - r):y1 - (iy - r), x0 - (ix - r):x1 - (ix - r)]
    return true[y0:y1, x0:x1] & m, (y0, x0)


@dataclass(frozen=True)
class WorldConfig:
    """The simulated world around the rover."""

    sensing_range: float = 5.0
    """Obstacles are perceived within this distance in metres (EGO's sensing horizon)."""
    sensing_fov: float = 2 * math.pi
    """Horizontal field of view in radians centred on the heading. 2*pi (all around) is the
    paper's perception: Swarm Playground's map server publishes every obstacle point within
    the sensing range of the vehicle. ``math.radians(87)`` models a RealSense-class depth
    camera instead."""
    line_of_sight: bool = False
    """Obstacles hide what is behind them (a depth camera) if True; the paper's map server
    has no occlusion."""
    sense_period: float = 0.1
    """Seconds between two sensor updates (a 10 Hz sensor)."""
    goal_radius: float = 0.5
    """The goal counts as reached within this distance in metres."""


@dataclass
class DriveResult:
    """What happened while driving for one period.

    Attributes:
        collided: the footprint touched an obstacle (or left the map).
        reached: the rover came within ``goal_radius`` of the goal.
        duration: simulated seconds actually driven (stops early on collision / goal).
        trace: (k, 6) rows ``[t, x, y, yaw, v, yaw_rate]`` at every integration step.
        slid: number of integration steps at the grip limit.
    """

    collided: bool
    reached: bool
    duration: float
    trace: np.ndarray
    slid: int


class World:
    """A :class:`WorldMap`, the rover on it and what the rover knows.

    ``drive(path, duration)`` integrates the rover under its :class:`PathTracker` at
    ``1 / rover.dt`` Hz, re-senses every ``sense_period``, and tests the circular footprint
    against the *true* map at every step.
    """

    def __init__(self, world_map: WorldMap, rover: RoverConfig | None = None,
                 controller: ControllerConfig | None = None, config: WorldConfig | None = None):
        self.map = world_map
        self.rover = rover or RoverConfig()
        self.config = config or WorldConfig()
        self.tracker = PathTracker(self.rover, controller)
        self.state = RoverState(p=np.asarray(world_map.start, float).copy(),
                                yaw=world_map.start_yaw)
        self.time = 0.0
        c = self.config
        self.known = KnownMap(world_map.grid, c.sensing_range, self.rover.radius,
                              c.sensing_fov, c.line_of_sight)
        self._clearance = world_map.grid.distance_to_obstacle()   # (ny, nx) metres
        self._since_sense = 0.0
        self.known.sense(self.state.p, self.state.yaw)

    def clearance(self, p: np.ndarray) -> float:
        """Distance (m) from the cell containing ``p`` to the nearest true obstacle cell centre
        (0 off the map)."""
        ix, iy = self.map.grid.to_cell(p)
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
                self.known.sense(s.p, s.yaw)
                self._since_sense = 0.0
            if self.in_collision(s.p):
                collided = True
                break
            if self.at_goal(s.p):
                reached = True
                break
        return DriveResult(collided, reached, len(rows) * dt, np.array(rows), slid)
