"""The simulated rover's test maps and its lidar (``ugvlearn simrover``).

Read :func:`demo_map` first (the map the tests and tutorial 07 drive), then
:func:`course_map` (a course around wherever a rover stands, as SITL's rover after boot), then
:func:`lidar_scan` and :func:`obstacle_distance_cm` (what OBSTACLE_DISTANCE carries).
"""

from __future__ import annotations

import math

import numpy as np

from ugvlearn import world
from ugvlearn.autopilot import mapfile
from ugvlearn.grid import OccupancyGrid


def demo_map() -> world.WorldMap:
    """The test map: 20 m x 12 m, start (5, 6), goal (15, 6) 10 m east, one 1 m cylinder
    at (10, 6.4), 0.4 m off the straight line between them: the line cuts it, so the
    rover must drive around it, and the south side is clearly the shorter way."""
    cfg = world.MapConfig(width=20.0, height=12.0)
    obstacles = np.array([[world.CYLINDER, 10.0, 6.4, 1.0, 0.0, 0.0]])
    return world.WorldMap(grid=world.rasterise(obstacles, cfg), start=np.array([5.0, 6.0]),
                      goal=np.array([15.0, 6.0]), start_yaw=0.0, obstacles=obstacles)


def placed_map(obstacles: np.ndarray, origin, config: world.MapConfig, start, goal,
               yaw: float) -> world.WorldMap:
    """A map of ``config``'s size whose lower-left corner is at ``origin`` (2,) in world
    metres, with ``obstacles`` (n, 6) given in world metres: a course laid out wherever a rover
    stands (the grid keeps ``origin``; ``obstacles`` are kept as given)."""
    local = np.array(obstacles, dtype=float).reshape(-1, 6)
    local[:, 1:3] -= origin
    g = world.rasterise(local, config)
    grid = OccupancyGrid(g.occupied, g.resolution, (float(origin[0]), float(origin[1])))
    return world.WorldMap(grid=grid, start=np.asarray(start, float), goal=np.asarray(goal, float),
                          start_yaw=float(yaw), obstacles=obstacles)


def course_map(start, yaw: float, angle: float, distance: float, density: float = 0.06,
               seed: int = 0, margin: float = 8.0) -> world.WorldMap:
    """A test course around a rover at ``start`` (2,) heading ``yaw`` (world, rad): the goal
    ``distance`` m away at ``angle`` rad to the heading (counter-clockwise), cylinders of
    0.4-1.0 m at ``density`` per m^2 around both, none within 2.5 m of the start or 1.5 m of
    the goal, and (if ``density > 0``) one 1 m cylinder 0.3 m beside the straight line half
    way, so that the straight line is blocked. The map covers both points with ``margin`` m
    around them (its edge is a wall). Same arguments -> same map."""
    start = np.asarray(start, dtype=float).reshape(2)
    goal = start + distance * np.array([math.cos(yaw + angle), math.sin(yaw + angle)])
    origin = np.floor((np.minimum(start, goal) - margin) * 10) / 10
    size = np.maximum(start, goal) + margin - origin
    cfg = world.MapConfig(width=float(size[0]), height=float(size[1]), cylinder_fraction=1.0,
                      cylinder_diameter=(0.4, 1.0), clear_radius=1.5)
    rng = np.random.default_rng(seed)
    n = int(density * size[0] * size[1])
    obstacles = world.sample_obstacles(rng, n, cfg, np.stack([start, goal]) - origin)
    obstacles[:, 1:3] += origin
    clear = np.hypot(*(obstacles[:, 1:3] - start).T) - 0.5 * obstacles[:, 3] > 2.5
    side = np.array([-math.sin(yaw + angle), math.cos(yaw + angle)])
    blocker = np.array([[world.CYLINDER, *(0.5 * (start + goal) + 0.3 * side), 1.0, 0.0, 0.0]])
    obstacles = np.vstack([obstacles[clear], blocker if density > 0 else blocker[:0]])
    return placed_map(obstacles, origin, cfg, start, goal, yaw)


def map_from_arg(spec: str | None, n_obstacles: int = 50) -> world.WorldMap:
    """``--map``: None or "demo" -> :func:`demo_map`; an integer -> the random map of that seed
    with ``n_obstacles``; anything else -> a file read by ``mapfile.load_map``."""
    if spec is None or spec == "demo":
        return demo_map()
    try:
        seed = int(spec)
    except ValueError:
        return mapfile.load_map(spec)
    return world.map_from_seed(seed, n_obstacles)


# ------------------------------------------------------------------------------ sensing
def lidar_scan(grid: OccupancyGrid, p: np.ndarray, yaw: float, max_range: float,
               n_sectors: int = 72, step: float = 0.05, min_range: float = 0.1) -> np.ndarray:
    """A 2-D lidar on the true map: (n_sectors,) distances in metres, ``inf`` if nothing
    within ``max_range``. Sector k looks at body angle ``k * 360 / n_sectors`` degrees
    clockwise from forward (FRD), i.e. world direction ``yaw - theta_k``. Off the map counts
    as an obstacle (the map's edge is a wall)."""
    theta = np.radians(np.arange(n_sectors) * 360.0 / n_sectors)
    ang = yaw - theta                                           # (S,) world directions
    r = np.arange(min_range, max_range + 1e-9, step)            # (R,)
    pts = p[None, None, :] + r[None, :, None] * np.stack([np.cos(ang), np.sin(ang)],
                                                         axis=-1)[:, None, :]
    hit = grid.is_occupied(pts)                                 # (S, R)
    first = np.where(hit.any(axis=1), r[np.argmax(hit, axis=1)], np.inf)
    return first


def obstacle_distance_cm(d: np.ndarray, min_cm: int, max_cm: int) -> list[int]:
    """Metres -> OBSTACLE_DISTANCE's uint16 centimetres (nothing seen -> max_cm + 1)."""
    cm = np.where(np.isfinite(d), np.clip(np.round(d * 100), min_cm, max_cm), max_cm + 1)
    return [int(x) for x in cm]
