"""Tests for ugvlearn.families: the map families, their held-out sets, the training draw."""

import functools
import math

import numpy as np
import pytest
from scipy import ndimage

from ugvlearn import families, world
from ugvlearn.grid import OccupancyGrid

SETS = families.family_sets()
FIRST = 6
"""Maps checked at the head of every set."""


@functools.lru_cache(maxsize=None)
def cached_map(family: str, seed: int) -> world.WorldMap:
    return families.family_map(family, seed)


def set_maps(name: str, n: int = FIRST) -> list[world.WorldMap]:
    return [cached_map(SETS[name][0], int(s)) for s in families.family_seeds(name, n)]


def connected(grid: OccupancyGrid, a: np.ndarray, b: np.ndarray, inflation: float) -> bool:
    """An independent check of families.path_exists: scipy's labelling of the free cells
    (4-connected) of the inflated grid; a and b in the same component."""
    labels, _ = ndimage.label(~grid.inflate(inflation).occupied)
    (ax, ay), (bx, by) = grid.to_cell(a), grid.to_cell(b)
    return labels[ay, ax] != 0 and labels[ay, ax] == labels[by, bx]


def walls(m: world.WorldMap, config: families.WallConfig) -> np.ndarray:
    """The wall rows (k, 6) that gaps and slalom list first: boxes of the wall thickness."""
    n = int(np.cumprod(m.obstacles[:, 4] == config.thickness).sum())
    return m.obstacles[:n]


# ------------------------------------------------------------------------------ generators
def test_scatter_is_the_paper_map():
    for seed in families.family_seeds("val", 2):
        a, b = families.family_map("scatter", seed), world.map_from_seed(seed, 250)
        assert np.array_equal(a.grid.occupied, b.grid.occupied)
        assert np.array_equal(a.obstacles, b.obstacles) and a.start_yaw == b.start_yaw


@pytest.mark.parametrize("family", sorted(families.FAMILIES))
def test_same_seed_same_map_other_seed_other_map(family):
    a, b = families.family_map(family, 5), families.family_map(family, 5)
    assert np.array_equal(a.grid.occupied, b.grid.occupied)
    assert np.array_equal(a.obstacles, b.obstacles) and np.array_equal(a.goal, b.goal)
    c = families.family_map(family, 6)
    assert not np.array_equal(a.grid.occupied, c.grid.occupied)


@pytest.mark.parametrize("name", sorted(SETS))
def test_start_and_goal_are_clear_and_there_is_a_way_through(name):
    """On the first maps of every set: start and goal inside the map's margin, 1.5 m from any
    obstacle, the rover heading at the goal, and a way through for a rover of 0.35 m."""
    cfg = world.MapConfig()
    for m in set_maps(name):
        clear = m.grid.distance_to_obstacle()
        for p in (m.start, m.goal):
            assert np.all(p >= cfg.edge_margin) and np.all(p <= cfg.width - cfg.edge_margin)
            ix, iy = m.grid.to_cell(p)
            assert clear[iy, ix] >= cfg.clear_radius - m.grid.resolution
        d = m.goal - m.start
        assert math.isclose(m.start_yaw, math.atan2(d[1], d[0]))
        assert connected(m.grid, m.start, m.goal, families.PATH_INFLATION)


def test_path_exists_agrees_with_a_labelling_and_sees_a_closed_wall():
    occ = np.zeros((200, 200), dtype=bool)
    occ[:, 100:102] = True                                   # a wall from edge to edge at x = 10 m
    grid = OccupancyGrid(occ)
    a, b, c = np.array([3.0, 10.0]), np.array([17.0, 10.0]), np.array([3.0, 18.0])
    assert not families.path_exists(grid, a, b) and families.path_exists(grid, a, c)
    occ[95:105, 100:102] = False                             # a 1.0 m gap: open for 0.35 m
    assert families.path_exists(grid, a, b) and not families.path_exists(grid, a, b, 0.55)
    m = cached_map("gaps", int(families.family_seeds("gaps-val", 1)[0]))
    for inflation in (0.35, 1.0):
        assert families.path_exists(m.grid, m.start, m.goal, inflation) == connected(
            m.grid, m.start, m.goal, inflation)


def test_clutter_is_small_cylinders_on_a_band_along_a_short_course():
    cfg = families.ClutterConfig()
    for m in set_maps("clutter-val"):
        kind, xy, diameter = m.obstacles[:, 0], m.obstacles[:, 1:3], m.obstacles[:, 3]
        length = np.linalg.norm(m.goal - m.start)
        band = 2 * cfg.band_half_width * (length + 2 * cfg.band_overhang)    # m^2
        assert np.all(kind == world.CYLINDER) and m.n_obstacles > 0.6 * cfg.density * band
        assert np.all((diameter >= cfg.diameter[0]) & (diameter <= cfg.diameter[1]))
        assert cfg.map.goal_distance[0] <= length <= cfg.map.goal_distance[1]
        u = (m.goal - m.start) / length
        along, across = (xy - m.start) @ u, (xy - m.start) @ np.array([-u[1], u[0]])
        assert np.all(np.abs(across) <= cfg.band_half_width + 1e-9)
        assert np.all((along >= -cfg.band_overhang - 1e-9)
                      & (along <= length + cfg.band_overhang + 1e-9))


def test_gaps_are_narrow_open_and_in_their_range():
    """Each wall's two pieces are collinear; their gap is 1-2 m wide, open on the grid for the
    inflated rover, and narrower than the typical free space of a scatter map."""
    cfg = families.WallConfig()
    widths = []
    for m in set_maps("gaps-val"):
        rows = walls(m, cfg)
        assert len(rows) % 2 == 0 and cfg.n_walls[0] <= len(rows) // 2 <= cfg.n_walls[1]
        clear, free = m.grid.distance_to_obstacle(), ~m.grid.inflate(0.35).occupied
        for before, after in zip(rows[::2], rows[1::2]):
            assert before[5] == after[5]
            along = np.array([math.cos(before[5]), math.sin(before[5])])
            gap = (after[1:3] - before[1:3]) @ along - 0.5 * (before[3] + after[3])
            assert cfg.opening[0] <= gap <= cfg.opening[1] and gap >= 2 * 0.35
            widths.append(gap)
            ix, iy = m.grid.to_cell(before[1:3] + (0.5 * before[3] + 0.5 * gap) * along)
            assert abs(clear[iy, ix] - gap / 2) <= 2 * m.grid.resolution and free[iy, ix]
    scatter = cached_map("scatter", int(families.family_seeds("val", 1)[0]))
    typical = 2 * np.median(scatter.grid.distance_to_obstacle()[~scatter.grid.occupied])
    assert max(widths) < typical                                 # measured: 2.0 < 2.5 m


def test_slalom_walls_cross_the_course_from_alternate_sides():
    cfg = families.SLALOM
    for m in set_maps("slalom-final", 5):
        rows = walls(m, cfg)
        assert cfg.n_walls[0] <= len(rows) <= cfg.n_walls[1]
        u = (m.goal - m.start) / np.linalg.norm(m.goal - m.start)
        sides = np.sign((rows[:, 1:3] - m.start) @ np.array([-u[1], u[0]]))
        assert np.all(sides[1:] == -sides[:-1])                  # centres alternate sides
        line = m.start + np.linspace(0, 1, 2000)[:, None] * (m.goal - m.start)
        assert m.grid.is_occupied(line).any()                    # no straight way through


def test_a_config_without_a_way_through_raises():
    with pytest.raises(RuntimeError, match="clutter: no map with a way through in 2 draws"):
        families.family_map("clutter", 1, families.ClutterConfig(density=8.0, max_tries=2))


# ------------------------------------------------------------------------------------ sets
def test_sets_are_disjoint_from_each_other_and_from_training():
    seeds = {name: set(families.family_seeds(name).tolist()) for name in SETS}
    assert set(world.EVAL_SETS) <= set(SETS)
    names = sorted(seeds)
    for i, a in enumerate(names):
        assert min(seeds[a]) >= world.EVAL_SEED_BASE and len(seeds[a]) == SETS[a][2]
        for b in names[i + 1:]:
            assert not seeds[a] & seeds[b], (a, b)
    used = {index for index, _, _ in world.EVAL_SETS.values()} | {4, 5, 6}
    assert all(index > max(used) for _, index, _ in families.FAMILY_SETS.values())
    assert max(world.training_seed(r, e) for r in range(3) for e in range(100)) < 2**32


def test_every_family_has_a_final_set_and_the_held_out_one_nothing_else():
    for family in families.FAMILIES:
        assert any(f == family and name.endswith("final") for name, (f, _, _) in SETS.items())
    for family in families.HELD_OUT_FAMILIES:
        assert family not in families.TRAINING_FAMILIES
        assert all(name.endswith("-final") for name, (f, _, _) in SETS.items() if f == family)
    assert set(families.TRAINING_FAMILIES) | set(families.HELD_OUT_FAMILIES) == set(
        families.FAMILIES)


def test_unknown_names_raise_with_the_known_ones():
    with pytest.raises(KeyError) as e:
        families.family_map("forest", 1)
    assert all(f in str(e.value) for f in families.FAMILIES)
    with pytest.raises(KeyError) as e:
        families.family_seeds("gaps-test")
    assert all(name in str(e.value) for name in SETS)
    with pytest.raises(ValueError, match="has 100 maps; asked for 101"):
        families.family_seeds("clutter-val", 101)
    with pytest.raises(ValueError, match="has 100 maps"):
        families.family_seeds("val", -1)
    assert np.array_equal(families.family_seeds("final", 3), world.evaluation_seeds("final", 3))


def test_training_family_is_deterministic_uniform_and_never_held_out():
    picks = [families.training_family(0, e) for e in range(3000)]
    assert picks == [families.training_family(0, e) for e in range(3000)]
    assert picks != [families.training_family(1, e) for e in range(3000)]
    counts = {f: picks.count(f) for f in families.TRAINING_FAMILIES}
    assert sum(counts.values()) == 3000
    assert all(abs(k - 1000) < 100 for k in counts.values()), counts   # ~4 standard deviations
