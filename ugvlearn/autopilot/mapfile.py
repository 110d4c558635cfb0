"""The map file: what ``ugvlearn simrover --save-map`` writes and ``ugvlearn drive --map``
reads, a :class:`~ugvlearn.world.WorldMap` as an ``.npz`` of plain arrays (never pickles)."""

from __future__ import annotations

import zipfile

import numpy as np

from ugvlearn import world
from ugvlearn.grid import OccupancyGrid


def save_map(path, world_map: world.WorldMap) -> None:
    """Write a :class:`~ugvlearn.world.WorldMap` to an ``.npz`` (occupied, resolution, origin,
    start, goal, start_yaw, obstacles)."""
    g = world_map.grid
    np.savez_compressed(path, occupied=g.occupied, resolution=g.resolution,
                        origin=np.asarray(g.origin), start=world_map.start, goal=world_map.goal,
                        start_yaw=world_map.start_yaw, obstacles=world_map.obstacles)


def load_map(path) -> world.WorldMap:
    """Read a map written by :func:`save_map` (``allow_pickle=False``); a file that is not one
    raises one ``ValueError`` line naming the path (never numpy's own words: for a foreign file
    they suggest loading it unsafely, ``allow_pickle``)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            grid = OccupancyGrid(z["occupied"].astype(bool), float(z["resolution"]),
                                 tuple(z["origin"]))
            return world.WorldMap(grid=grid, start=z["start"].astype(float),
                                  goal=z["goal"].astype(float), start_yaw=float(z["start_yaw"]),
                                  obstacles=z["obstacles"])
    except FileNotFoundError:
        raise ValueError(f"no map file {str(path)!r}") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        raise ValueError(f"{str(path)!r} is not a ugvlearn map (maps are .npz files written by "
                         f"`ugvlearn simrover --save-map`)") from None
