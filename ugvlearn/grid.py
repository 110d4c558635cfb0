"""The occupancy grid: one small data type shared by the world, the planner and the env.

Convention (used everywhere in ugvlearn):

* ``occupied`` is a boolean array of shape ``(ny, nx)`` indexed ``occupied[iy, ix]``:
  the row is the y index, the column the x index, so ``plt.imshow(grid.occupied,
  origin="lower", extent=grid.extent)`` draws the map the right way up.
* Cell ``(ix, iy)`` covers ``[x0 + ix*res, x0 + (ix+1)*res) x [y0 + iy*res, y0 + (iy+1)*res)``
  where ``(x0, y0) = origin`` is the world position of the map's lower-left corner.
* Anything off the map counts as occupied (a rover may not leave the map).

The world frame is x east, y north, metres (ENU in the plane); ``ugvlearn.autopilot.mavlink.client``
converts to and from NED in one place.

Read :class:`OccupancyGrid` first: ``to_cell``, ``is_occupied``, then ``inflate``. At the end,
:func:`draw_line` draws a segment on an image (the env draws its observation with it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class OccupancyGrid:
    """A 2-D boolean occupancy grid with a resolution and an origin.

    Attributes:
        occupied: (ny, nx) bool, ``True`` where a cell holds an obstacle.
        resolution: edge length of one square cell in metres (0.1 in the paper).
        origin: (x0, y0) world position of the lower-left corner of cell (0, 0), metres.
    """

    occupied: np.ndarray
    resolution: float = 0.1
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        occ = np.asarray(self.occupied)
        if occ.ndim != 2:
            raise ValueError(f"occupied must be 2-D (ny, nx); got shape {occ.shape}")
        if occ.dtype != np.bool_:
            raise ValueError(f"occupied must be a bool array; got dtype {occ.dtype}")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution must be a positive finite number; got {self.resolution}")
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))

    # ----------------------------------------------------------------- geometry
    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        return self.occupied.shape

    @property
    def size(self) -> tuple[float, float]:
        """(width, height) of the map in metres."""
        ny, nx = self.occupied.shape
        return nx * self.resolution, ny * self.resolution

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max), for ``plt.imshow(..., extent=grid.extent)``."""
        w, h = self.size
        x0, y0 = self.origin
        return x0, x0 + w, y0, y0 + h

    def to_cell(self, xy) -> np.ndarray:
        """World points (..., 2) [x, y] -> integer cells (..., 2) [ix, iy] (may be off-map)."""
        xy = np.asarray(xy, dtype=float)
        return np.floor((xy - np.asarray(self.origin)) / self.resolution).astype(np.int64)

    def to_world(self, cells) -> np.ndarray:
        """Integer cells (..., 2) [ix, iy] -> world positions (..., 2) of the cell centres."""
        cells = np.asarray(cells, dtype=float)
        return np.asarray(self.origin) + (cells + 0.5) * self.resolution

    def in_bounds(self, cells) -> np.ndarray:
        """Cells (..., 2) [ix, iy] -> bool (...), True where the cell lies on the map."""
        cells = np.asarray(cells)
        ny, nx = self.occupied.shape
        return (cells[..., 0] >= 0) & (cells[..., 0] < nx) & (cells[..., 1] >= 0) & (
            cells[..., 1] < ny)

    def cell_occupied(self, cells) -> np.ndarray:
        """Integer cells (..., 2) [ix, iy] -> bool (...): occupied, or off the map."""
        cells = np.asarray(cells)
        ix, iy = cells[..., 0], cells[..., 1]
        ny, nx = self.occupied.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        # look up clipped indices (no boolean compaction: this is the planner's hot path)
        return self.occupied[np.clip(iy, 0, ny - 1), np.clip(ix, 0, nx - 1)] | ~inside

    def is_occupied(self, xy) -> np.ndarray:
        """World points (..., 2) -> bool (...): occupied, or off the map."""
        return self.cell_occupied(self.to_cell(xy))

    def segments_hit(self, points) -> np.ndarray:
        """Polyline (M, 2) -> bool (M-1,): segment k from points[k] to points[k+1] touches an
        occupied (or off-map) cell.

        Exact for segments shorter than a cell (each then crosses at most one cell boundary per
        axis): a segment touches the cells of its two ends and, when it moves diagonally, the one
        of the two side cells it passes through (the axis whose boundary it crosses first).
        """
        p = np.asarray(points, dtype=float)
        c = self.to_cell(p)
        occ = self.cell_occupied(c)
        c0, c1, p0, p1 = c[:-1], c[1:], p[:-1], p[1:]
        hit = occ[:-1] | occ[1:]
        diag = (c0[:, 0] != c1[:, 0]) & (c0[:, 1] != c1[:, 1])
        if diag.any():
            c0, c1, p0, p1 = c0[diag], c1[diag], p0[diag], p1[diag]
            boundary = np.asarray(self.origin) + self.resolution * np.maximum(c0, c1)
            t = (boundary - p0) / (p1 - p0)                           # (D, 2) crossing times
            x_first = t[:, 0] < t[:, 1]
            side = np.where(x_first[:, None], np.stack([c1[:, 0], c0[:, 1]], 1),
                            np.stack([c0[:, 0], c1[:, 1]], 1))
            hit[np.nonzero(diag)[0]] |= self.cell_occupied(side)
        return hit

    # --------------------------------------------------------------- derived maps
    def inflate(self, radius: float) -> OccupancyGrid:
        """A new grid with every obstacle grown by ``radius`` metres (Euclidean).

        A free cell becomes occupied when its centre lies within ``radius`` of the centre of an
        occupied cell. ``radius <= 0`` returns an unchanged copy.
        """
        if radius <= 0 or not self.occupied.any():
            return OccupancyGrid(self.occupied.copy(), self.resolution, self.origin)
        dist = self.distance_to_obstacle()
        return OccupancyGrid(dist <= radius + 1e-9, self.resolution, self.origin)

    def distance_to_obstacle(self) -> np.ndarray:
        """(ny, nx) float: distance in metres from each cell centre to the nearest occupied
        cell centre (0 on obstacles; ``inf`` everywhere on a map without obstacles)."""
        if not self.occupied.any():
            return np.full(self.occupied.shape, np.inf)
        return ndimage.distance_transform_edt(~self.occupied) * self.resolution

    def copy(self) -> OccupancyGrid:
        return OccupancyGrid(self.occupied.copy(), self.resolution, self.origin)


# ------------------------------------------------------------------ drawing on an image
def clip_segment(q0: np.ndarray, q1: np.ndarray, size: float) -> tuple[float, float] | None:
    """Liang-Barsky: the parameter interval [t0, t1] of ``q0 + t (q1 - q0)``, t in [0, 1],
    that lies inside the box [0, size]^2; ``None`` if the segment misses the box."""
    t0, t1 = 0.0, 1.0
    d = q1 - q0
    for k in range(2):
        for p, q in ((-d[k], q0[k]), (d[k], size - q0[k])):
            if p == 0.0:
                if q < 0:
                    return None
                continue
            t = q / p
            if p < 0:
                t0 = max(t0, t)
            else:
                t1 = min(t1, t)
    return (t0, t1) if t0 <= t1 else None


def draw_line(img: np.ndarray, q0: np.ndarray, q1: np.ndarray, value: float) -> None:
    """Set ``img[iy, ix] = value`` on the cells under the segment q0 -> q1.

    ``q0, q1``: (2,) [x, y] in *cell units* of ``img`` (S, S) (cell (ix, iy) covers
    [ix, ix+1) x [iy, iy+1)). The segment is clipped to the image (Liang-Barsky) and sampled
    every 1/4 cell; each sample marks the cell it falls in (a corner barely grazed by the
    segment may be skipped).
    """
    s = img.shape[0]
    span = clip_segment(q0, q1, float(s))
    if span is None:
        return
    a, b = q0 + span[0] * (q1 - q0), q0 + span[1] * (q1 - q0)
    n = int(math.ceil(4 * np.abs(b - a).max())) + 1
    pts = np.floor(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)).astype(np.int64)
    pts = np.clip(pts, 0, s - 1)
    img[pts[:, 1], pts[:, 0]] = value
