"""Map families: several kinds of random map, each with its own held-out sets.

Read ``ugvlearn.world`` (sections 1 and 2: maps, evaluation sets) first: this module builds on
its ``sample_start_goal``, ``sample_obstacles`` and ``rasterise``, and knows nothing of learning,
the planner or the env. Then read :func:`path_exists`, the generators, :func:`family_map`:

1. **Families**: each is a generator ``(rng, config) -> WorldMap`` with a config dataclass.
   ``scatter`` is the paper's map (``world.generate_map``, 250 obstacles); ``clutter`` hems a
   10-20 m course with small cylinders; ``gaps`` puts walls across the course with one narrow
   gap each; ``slalom`` puts long walls from alternate sides, so that the rover weaves.
   Every map but ``scatter``'s is redrawn until it has a way through (:func:`path_exists`).
2. **Sets**: ``FAMILY_SETS``, held-out seeds per family, disjoint from ``world.EVAL_SETS``
   (scatter's), from each other and from training. ``slalom`` is held out of training: its one
   set is for the claims. :func:`training_family` draws each episode's family from the others.

World frame: x east, y north, metres; headings in radians, counter-clockwise from +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ugvlearn import world
from ugvlearn.grid import OccupancyGrid

PATH_INFLATION = 0.35
"""Metres obstacles grow by for "a way through": the rover's radius 0.25 + the deploy margin 0.1."""

# --- 1. Families ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScatterConfig:
    """The paper's map: ``n_obstacles`` uniform cylinders and boxes (``world.generate_map``)."""

    n_obstacles: int = 250
    """Number of obstacles (the sets of ``world.EVAL_SETS`` use 250, Eq. 7's n_max)."""
    map: world.MapConfig = world.MapConfig()
    """Map size, obstacle shapes, start -> goal distance, clearances."""


@dataclass(frozen=True)
class ClutterConfig:
    """Dense small cylinders in a band along a short course."""

    density: float = 0.5
    """Cylinders per square metre of the band (scatter has 0.1 obstacles per square metre; at
    1.0 the planner finds no way in time on most maps: on 12 ``clutter-val`` maps the ArduPilot
    vehicle's baseline reached 5 goals at 1.0 and 11 at 0.5, ``benchmarks/RESULTS.md``)."""
    diameter: tuple[float, float] = (0.1, 0.2)
    """Range of cylinder diameters in metres (uniform)."""
    band_half_width: float = 6.0
    """The band reaches this far (metres) on either side of the start -> goal line."""
    band_overhang: float = 2.0
    """The band goes on this far (metres) behind the start and beyond the goal."""
    max_tries: int = 20
    """Draws before giving up on a map with a way through (``RuntimeError``)."""
    map: world.MapConfig = world.MapConfig(goal_distance=(10.0, 20.0))
    """Map size, start -> goal distance (10-20 m here), clearances."""


@dataclass(frozen=True)
class WallConfig:
    """Walls across the course (gaps: a gap in each; slalom: open at one end), a light scatter."""

    n_walls: tuple[int, int] = (3, 5)
    """Range of the number of walls (uniform integers, both ends included)."""
    wall_length: tuple[float, float] = (12.0, 20.0)
    """Range of a wall's length in metres (gaps: both pieces and the gap)."""
    thickness: float = 0.2
    """Thickness of a wall in metres."""
    opening: tuple[float, float] = (1.0, 2.0)
    """gaps: range of a gap's width (m); slalom: of how far past the course a wall reaches (m)."""
    gap_offset: float = 4.0
    """gaps: largest distance (metres) from the start -> goal line to a gap's centre."""
    max_tilt: float = 0.15
    """Largest angle (radians) between a wall and the perpendicular to the course."""
    end_clearance: float = 5.0
    """No wall crosses the course within this distance (metres) of the start or the goal."""
    n_scatter: int = 60
    """Number of scatter obstacles elsewhere (kept clear of the start, goal and openings)."""
    max_tries: int = 20
    """Draws before giving up on a map with a way through (``RuntimeError``)."""
    map: world.MapConfig = world.MapConfig()
    """Map size, scatter shapes, start -> goal distance, clearances."""


SLALOM = WallConfig(n_walls=(4, 6), wall_length=(12.0, 12.0), thickness=0.5, opening=(1.0, 3.0),
                    n_scatter=40)
"""slalom's default: 4-6 walls 0.5 m thick, each 12 m long from its side to 1-3 m past the line."""


def path_exists(grid: OccupancyGrid, start: np.ndarray, goal: np.ndarray,
                inflation: float = PATH_INFLATION) -> bool:
    """Is there a 4-connected chain of free cells from ``start`` (2,) to ``goal`` (2,) (metres)
    on ``grid`` with every obstacle grown by ``inflation`` metres? A breadth-first flood fill:
    the set of reached cells grows by one cell in every direction per pass."""
    free = ~grid.inflate(inflation).occupied                            # (ny, nx)
    (sx, sy), (gx, gy) = grid.to_cell(start), grid.to_cell(goal)
    if not (grid.in_bounds(np.array([[sx, sy], [gx, gy]])).all() and free[sy, sx] & free[gy, gx]):
        return False
    reached = np.zeros_like(free)
    reached[sy, sx] = True
    while not reached[gy, gx]:
        grown = reached.copy()
        grown[1:] |= reached[:-1]
        grown[:-1] |= reached[1:]
        grown[:, 1:] |= reached[:, :-1]
        grown[:, :-1] |= reached[:, 1:]
        grown &= free
        if np.array_equal(grown, reached):
            return False
        reached = grown
    return True


def _course(start: np.ndarray, goal: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Length D (m), unit vector u (2,) along start -> goal, unit normal n (2,) to its left."""
    length = float(np.hypot(*(goal - start)))
    u = (goal - start) / length
    return length, u, np.array([-u[1], u[0]])


def _finish(start: np.ndarray, goal: np.ndarray, obs: np.ndarray, c: world.MapConfig):
    """Rasterise obstacles (n, 6) and head the rover at the goal: the :class:`WorldMap`."""
    yaw = float(math.atan2(goal[1] - start[1], goal[0] - start[0]))
    return world.WorldMap(world.rasterise(obs, c), start, goal, yaw, obs)


def _with_a_way_through(draw, rng: np.random.Generator, max_tries: int, name: str):
    """The first of up to ``max_tries`` maps ``draw(rng)`` on which :func:`path_exists`
    (``draw`` returns None for a draw it rejects itself)."""
    for _ in range(max_tries):
        m = draw(rng)
        if m is not None and path_exists(m.grid, m.start, m.goal):
            return m
    raise RuntimeError(f"{name}: no map with a way through in {max_tries} draws (too dense?)")


def scatter_map(rng: np.random.Generator, config: ScatterConfig | None = None) -> world.WorldMap:
    """The paper's map, ``world.generate_map(rng, config.n_obstacles, config.map)``: 50 m x 50 m,
    start -> goal 30-35 m; unchecked for a way through, so ``world.EVAL_SETS`` stay as they were."""
    config = config or ScatterConfig()
    return world.generate_map(rng, config.n_obstacles, config.map)


def clutter_map(rng: np.random.Generator, config: ClutterConfig | None = None) -> world.WorldMap:
    """Small cylinders (diameter ``config.diameter``, metres) at ``config.density`` per m^2,
    uniform on a band 2 x ``band_half_width`` wide around the start -> goal line (10-20 m).

    The band is drawn by ``world.sample_obstacles`` on a map of the band's size, then turned and
    moved onto the course; cylinders off the map are dropped. Returns a :class:`WorldMap`
    whose obstacles (n, 6) are all cylinders."""
    c = config or ClutterConfig()

    def draw(rng):
        start, goal = world.sample_start_goal(rng, c.map)
        length, u, n = _course(start, goal)
        band = world.MapConfig(width=length + 2 * c.band_overhang, height=2 * c.band_half_width,
                               cylinder_fraction=1.0, cylinder_diameter=c.diameter,
                               clear_radius=c.map.clear_radius)
        ends = np.array([[c.band_overhang, c.band_half_width],
                         [c.band_overhang + length, c.band_half_width]])   # start, goal
        count = int(round(c.density * band.width * band.height))
        obs = world.sample_obstacles(rng, count, band, keep_clear=ends)
        corner = start - c.band_overhang * u - c.band_half_width * n     # band's (0, 0)
        obs[:, 1:3] = corner + obs[:, 1:2] * u + obs[:, 2:3] * n
        on_map = np.all((obs[:, 1:3] >= 0) & (obs[:, 1:3] <= [c.map.width, c.map.height]), 1)
        return _finish(start, goal, obs[on_map], c.map)

    return _with_a_way_through(draw, rng, c.max_tries, "clutter")


def _wall_piece(centre: np.ndarray, along: np.ndarray, lo: float, hi: float,
                thickness: float) -> np.ndarray:
    """One box row (6,) ``[BOX, x, y, hi - lo, thickness, yaw]`` covering ``centre + s * along``
    for s in [lo, hi] (metres; ``along`` (2,) a unit vector)."""
    mid = centre + 0.5 * (lo + hi) * along
    yaw = math.atan2(along[1], along[0])
    return np.array([world.BOX, mid[0], mid[1], hi - lo, thickness, yaw])


def _wall_course(rng: np.random.Generator, c: WallConfig, slalom: bool) -> world.WorldMap | None:
    """One draw of ``gaps`` (or of ``slalom``): the course, k walls crossing it evenly spaced
    between ``end_clearance`` (metres) from either end, each within ``max_tilt`` of the normal,
    then the scatter, kept clear of the start, the goal and the openings (a gap's centre; 1 m
    beyond a slalom wall's free end). None if an opening is off the map."""
    start, goal = world.sample_start_goal(rng, c.map)
    length, u, n = _course(start, goal)
    k = int(rng.integers(c.n_walls[0], c.n_walls[1] + 1))
    s = c.end_clearance + (np.arange(k) + 0.5) * (length - 2 * c.end_clearance) / k
    tilt = rng.uniform(-c.max_tilt, c.max_tilt, size=k)
    side = rng.choice([-1.0, 1.0])                           # the side the first wall goes to
    rows, openings = [], [start, goal]
    for i in range(k):
        centre = start + s[i] * u
        along = side * (math.cos(tilt[i]) * n - math.sin(tilt[i]) * u)     # unit, (2,)
        if slalom:      # from wall_length out on alternate sides to `opening` past the line
            along = along if i % 2 == 0 else -along
            past = rng.uniform(*c.opening)
            rows.append(_wall_piece(centre, along, -past, rng.uniform(*c.wall_length),
                                    c.thickness))
            openings.append(centre - (past + 1.0) * along)
        else:           # wall_length long, with a gap `opening` wide within gap_offset
            half, width = 0.5 * rng.uniform(*c.wall_length), rng.uniform(*c.opening)
            off = float(np.clip(rng.uniform(-c.gap_offset, c.gap_offset),
                                -half + width / 2 + 1.0, half - width / 2 - 1.0))  # pieces >= 1 m
            rows += [_wall_piece(centre, along, -half, off - width / 2, c.thickness),
                     _wall_piece(centre, along, off + width / 2, half, c.thickness)]
            openings.append(centre + off * along)
    openings, r = np.stack(openings), c.map.clear_radius
    if np.any(openings < r) or np.any(openings > np.array([c.map.width, c.map.height]) - r):
        return None
    scatter = world.sample_obstacles(rng, c.n_scatter, c.map, openings)
    return _finish(start, goal, np.vstack(rows + [scatter]), c.map)


def gaps_map(rng: np.random.Generator, config: WallConfig | None = None) -> world.WorldMap:
    """Walls (``config.n_walls`` of them, ``wall_length`` long, metres) across the 30-35 m
    course, each with one gap ``opening`` wide whose centre lies within ``gap_offset`` of the
    line, and ``n_scatter`` obstacles elsewhere. The obstacles (n, 6) list the walls first, two
    box rows each (the piece before the gap, then the one after), then the scatter."""
    c = config or WallConfig()
    return _with_a_way_through(lambda r: _wall_course(r, c, False), rng, c.max_tries, "gaps")


def slalom_map(rng: np.random.Generator, config: WallConfig | None = None) -> world.WorldMap:
    """Walls from alternate sides of the 30-35 m course, each ``wall_length`` long (metres) on
    its side and ``opening`` past the line, so that the rover weaves round their ends, and
    ``n_scatter`` obstacles elsewhere. The obstacles (n, 6) list the walls first, one box row
    each, then the scatter. Default config: :data:`SLALOM`."""
    c = config or SLALOM
    return _with_a_way_through(lambda r: _wall_course(r, c, True), rng, c.max_tries, "slalom")


FAMILIES = {"scatter": (scatter_map, ScatterConfig), "clutter": (clutter_map, ClutterConfig),
            "gaps": (gaps_map, WallConfig), "slalom": (slalom_map, lambda: SLALOM)}
"""name -> (generator, its default config's maker)."""

TRAINING_FAMILIES = ("scatter", "clutter", "gaps")
"""The families training draws its maps from (:func:`training_family`)."""

HELD_OUT_FAMILIES = ("slalom",)
"""Families no training episode ever sees: their sets measure the claims and nothing else."""

# --- 2. Held-out sets ----------------------------------------------------------------------------

FAMILY_SETS: dict[str, tuple[str, int, int]] = {
    "clutter-val": ("clutter", 11, 100),
    "clutter-final": ("clutter", 12, 250),
    "gaps-val": ("gaps", 13, 100),
    "gaps-final": ("gaps", 14, 250),
    "slalom-final": ("slalom", 15, 250),
}
"""The new families' held-out sets: name -> (family, set index, number of maps), seeds
``world.EVAL_SEED_BASE * (1 + index) + j`` as ``world.evaluation_seeds``'; indices from 11, above
``world.EVAL_SETS``' (1, 2, 3, 7) and the unused 4-6, so no two sets and no training seed meet.
``-val``: model selection and tuning; ``-final``: the claims only (held-out ``slalom``'s one)."""


def family_sets() -> dict[str, tuple[str, int, int]]:
    """Every held-out set of every family: name -> (family, set index, number of maps), that is
    ``world.EVAL_SETS`` (the ``scatter`` family's, under their own names) and ``FAMILY_SETS``."""
    scatter = {name: ("scatter", index, size) for name, (index, size, _) in world.EVAL_SETS.items()}
    return {**scatter, **FAMILY_SETS}


def family_seeds(name: str, n: int | None = None) -> np.ndarray:
    """The first ``n`` (default: all) map seeds (int64 array) of set ``name`` of
    :func:`family_sets`, by ``world.evaluation_seeds``' formula (the same seeds for its sets);
    ``KeyError`` for an unknown name, ``ValueError`` for ``n`` out of range."""
    sets = family_sets()
    if name not in sets:
        raise KeyError(f"unknown map set {name!r}; known: {sorted(sets)}")
    _, index, size = sets[name]
    return world.set_seeds(name, index, size, n)


def family_map(family: str, seed: int, config=None) -> world.WorldMap:
    """The map of ``family`` drawn from ``np.random.default_rng(seed)`` (``config``: the
    family's config, its default if None); ``family_map("scatter", s)`` is
    ``world.map_from_seed(s, 250)``. ``KeyError`` for an unknown family."""
    if family not in FAMILIES:
        raise KeyError(f"unknown map family {family!r}; known: {sorted(FAMILIES)}")
    generate, default = FAMILIES[family]
    return generate(np.random.default_rng(int(seed)), config or default())


def training_family(run_seed: int, episode: int, names=TRAINING_FAMILIES) -> str:
    """The family of training episode ``episode`` in a run seeded ``run_seed``: uniform over
    ``names`` ("scatter" if empty; ``ValueError`` for a held-out or unknown one), hashed from
    (run_seed, episode) by a :class:`numpy.random.SeedSequence` with its own tag, so that it
    does not depend on the episode's map seed (``world.training_seed(run_seed, episode)``,
    which draws the map within the family)."""
    if not names:
        return "scatter"
    if not set(names) <= set(TRAINING_FAMILIES):
        raise ValueError(f"training draws from {TRAINING_FAMILIES} only; got {tuple(names)} "
                         f"({', '.join(HELD_OUT_FAMILIES)} held out)")
    ss = np.random.SeedSequence([int(run_seed), int(episode), 0xFA17])
    return names[int(ss.generate_state(1, dtype=np.uint32)[0]) % len(names)]
