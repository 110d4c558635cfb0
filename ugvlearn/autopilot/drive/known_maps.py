"""The deploy loop's known maps: what the rover knows of the obstacles around it.

Read :class:`FileMap` first (a given map file, revealed within the sensing range as in the env),
then :class:`ScanMap` (the obstacles seen in OBSTACLE_DISTANCE, accumulated on a grid) and
:func:`shift_map` (a map file placed in the autopilot's local frame). Both maps offer what
:func:`ugvlearn.autopilot.drive.loop.drive` uses: ``update(state, scan)``, ``occupied`` (ny, nx),
``grid``, ``inflated_grid()``, ``sensing_range`` (m) and ``clearance(p)``, the distance to the
nearest known obstacle (what decides a collision).
"""

from __future__ import annotations

import math

import numpy as np

from ugvlearn.autopilot.mavlink.protocol import ObstacleScan, VehicleState
from ugvlearn.grid import OccupancyGrid
from ugvlearn.world import KnownMap, WorldConfig, WorldMap


class FileMap:
    """A known map revealed from a given true map as the env's sensor would
    (:class:`world.KnownMap`): every obstacle within ``sensing_range`` metres, all around
    (the paper's perception)."""

    def __init__(self, grid: OccupancyGrid, sensing_range: float, rover_radius: float):
        self.known = KnownMap(grid, sensing_range, rover_radius)
        self.grid = grid
        self.sensing_range = sensing_range
        self._distance = grid.distance_to_obstacle()      # (ny, nx) m, the file's obstacles

    @classmethod
    def for_world(cls, grid: OccupancyGrid, world: WorldConfig, rover_radius: float):
        """The sensor of ``world`` (its range) on ``grid``."""
        return cls(grid, world.sensing_range, rover_radius)

    def update(self, state: VehicleState, scan: ObstacleScan | None) -> None:
        """Reveal what the sensor sees from the rover's pose (the scan is unused)."""
        self.known.sense(state.position)

    @property
    def occupied(self) -> np.ndarray:
        """(ny, nx) bool: the cells seen occupied so far."""
        return self.known.occupied

    def inflated_grid(self) -> OccupancyGrid:
        """The known map inflated by the rover radius, for the planner."""
        return self.known.inflated_grid

    def clearance(self, p) -> float:
        """Metres from ``p`` (2,) to the nearest obstacle of the map file (cell centres; inf
        off the map or without obstacles)."""
        ix, iy = self.grid.to_cell(np.asarray(p, dtype=float))
        ny, nx = self._distance.shape
        return float(self._distance[iy, ix]) if 0 <= ix < nx and 0 <= iy < ny else math.inf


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
        self.sensing_range: float | None = None        # the scans' range, once one arrives
        self._inflated = None
        self._last_scan = None

    @classmethod
    def around(cls, start, goal, margin: float, resolution: float, rover_radius: float):
        """A map covering the start-goal bounding box grown by ``margin`` metres."""
        lo = np.minimum(start, goal) - margin
        hi = np.maximum(start, goal) + margin
        lo = np.floor(lo / resolution) * resolution
        return cls((lo[0], hi[0], lo[1], hi[1]), resolution, rover_radius)

    def update(self, state: VehicleState, scan: ObstacleScan | None) -> None:
        """Mark the cells of the scan's hits (each scan once)."""
        if scan is None or scan is self._last_scan:
            return
        self._last_scan, self.sensing_range = scan, scan.max_distance
        hits = scan.hits_world(state.position, state.yaw)
        cells = self.grid.to_cell(hits)
        cells = cells[self.grid.in_bounds(cells)]
        new = ~self.grid.occupied[cells[:, 1], cells[:, 0]]
        if new.any():
            self.grid.occupied[cells[:, 1], cells[:, 0]] = True
            self._inflated = None

    @property
    def occupied(self) -> np.ndarray:
        """(ny, nx) bool: the cells seen occupied so far."""
        return self.grid.occupied

    def inflated_grid(self) -> OccupancyGrid:
        """The map inflated by the rover radius, for the planner (cached until a new hit)."""
        if self._inflated is None:
            self._inflated = self.grid.inflate(self.rover_radius)
        return self._inflated

    def clearance(self, p, within: float = 1.0) -> float:
        """Metres from ``p`` (2,) to the nearest obstacle seen (cell centres), looked for
        ``within`` metres around it (inf: none there)."""
        g, p = self.grid, np.asarray(p, dtype=float)
        lo = g.to_cell(p - within)
        hi = g.to_cell(p + within) + 1
        lo, hi = np.maximum(lo, 0), np.minimum(hi, [g.occupied.shape[1], g.occupied.shape[0]])
        iy, ix = np.nonzero(g.occupied[lo[1]:hi[1], lo[0]:hi[0]])
        if len(ix) == 0:
            return math.inf
        centres = np.asarray(g.origin) + (np.column_stack([ix + lo[0], iy + lo[1]]) + 0.5) * \
            g.resolution
        return float(np.min(np.hypot(*(centres - p).T)))


def shift_map(world_map: WorldMap, offset) -> WorldMap:
    """``world_map`` moved by ``offset`` (2,) metres: its grid origin, start, goal and
    obstacle centres (to place a map file in the autopilot's local frame)."""
    offset = np.asarray(offset, dtype=float).reshape(2)
    g = world_map.grid
    obstacles = np.array(world_map.obstacles, dtype=float, copy=True)
    if len(obstacles):
        obstacles[:, 1:3] += offset
    return WorldMap(grid=OccupancyGrid(g.occupied, g.resolution,
                                         tuple(np.asarray(g.origin) + offset)),
                      start=world_map.start + offset, goal=world_map.goal + offset,
                      start_yaw=world_map.start_yaw, obstacles=obstacles)
