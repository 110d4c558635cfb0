"""ugvlearn.planner, .planner_geometry, .lbfgs and .planner_extras: cost gradients, L-BFGS,
A*, {p, v} pairs, statuses, random maps, and each extra against the plain EGO path.

The random maps come from ``ugvlearn.world.generate_map`` at the densest curriculum level (250
obstacles on 50 m x 50 m); the planner sees the true map inflated by the rover's radius (all of
it known: the hardest case) and plans between free points 5-7 m apart.
"""

import numpy as np
import pytest

from ugvlearn import bspline, lbfgs, planner, planner_extras, planner_geometry
from ugvlearn.bspline import UniformBSpline, sampled_peak_speed_acceleration
from ugvlearn.grid import OccupancyGrid
from ugvlearn.world import RoverConfig, generate_map

N_MAPS = 100
N_OBSTACLES = 250


# ------------------------------------------------------------------------------ helpers
def rel_error(a, b):
    """max_i |a_i - b_i| / max(1e-8, |a_i| + |b_i|)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(1e-8, np.abs(a) + np.abs(b))))


def numerical_gradient(f, Q, h=1e-6):
    """Centred differences of a scalar f at Q (N, 2)."""
    g = np.zeros_like(Q)
    for idx in np.ndindex(Q.shape):
        Qp, Qm = Q.copy(), Q.copy()
        Qp[idx] += h
        Qm[idx] -= h
        g[idx] = (f(Qp) - f(Qm)) / (2 * h)
    return g


def empty_grid(size=20.0, res=0.1):
    n = int(round(size / res))
    return OccupancyGrid(np.zeros((n, n), dtype=bool), res, (0.0, 0.0))


def disc_grid(centre, radius, size=20.0, res=0.1):
    n = int(round(size / res))
    c = (np.arange(n) + 0.5) * res
    X, Y = np.meshgrid(c, c)
    occ = (X - centre[0]) ** 2 + (Y - centre[1]) ** 2 <= radius ** 2
    return OccupancyGrid(occ, res, (0.0, 0.0))


def dense_collides(spline, grid, step=0.002):
    """Independent check: the curve sampled every ~2 mm touches an occupied or off-map cell."""
    v = np.linalg.norm(spline.velocity_control_points(), axis=1).max()
    n = int(spline.duration * v / step) + 2
    return bool(grid.is_occupied(spline.position(np.linspace(0, spline.duration, n))).any())


@pytest.fixture(scope="module")
def problems():
    """N_MAPS seeded maps from world.generate_map, inflated, each with a start/goal pair."""
    out = []
    radius = RoverConfig().radius
    for seed in range(N_MAPS):
        rng = np.random.default_rng(1000 + seed)
        grid = generate_map(rng, N_OBSTACLES).grid.inflate(radius)
        start, goal = planner_extras.sample_start_goal(rng, grid, (5.0, 7.0))
        out.append((grid, start, goal))
    return out


# ------------------------------------------------------------------- gradient checks
def random_Q(rng, N=12):
    return np.cumsum(rng.normal(scale=0.4, size=(N, 2)), axis=0)


@pytest.mark.parametrize("seed", range(3))
def test_smoothness_gradient(seed):
    Q = random_Q(np.random.default_rng(seed))
    f, g = planner.smoothness_cost(Q)
    assert f > 0
    assert rel_error(g, numerical_gradient(lambda X: planner.smoothness_cost(X)[0], Q)) <= 1e-6


@pytest.mark.parametrize("seed", range(3))
def test_collision_gradient_both_regimes(seed):
    rng = np.random.default_rng(seed)
    Q = random_Q(rng)
    dist0 = 0.5
    idx = np.array([2, 3, 3, 5, 7, 8])
    v = rng.normal(size=(6, 2))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    # place p so that c = dist0 - (Q - p).v takes values in both pieces (cubic and quadratic)
    c_target = np.array([0.1, 0.3, 0.45, 0.7, 1.2, 2.0])
    p = Q[idx] - (dist0 - c_target)[:, None] * v
    pairs = planner.CollisionPairs(idx, p, v)
    f, g = planner.collision_cost(Q, pairs, dist0)
    expected = np.where(c_target <= dist0, c_target ** 3,
                        3 * dist0 * c_target ** 2 - 3 * dist0 ** 2 * c_target + dist0 ** 3)
    assert f == pytest.approx(expected.sum())
    num = numerical_gradient(lambda X: planner.collision_cost(X, pairs, dist0)[0], Q)
    assert rel_error(g, num) <= 1e-6
    assert np.all(g[[0, 1, 4, 6, 9, 10, 11]] == 0)     # points without pairs feel nothing


def test_collision_cost_is_c2_at_dist0():
    dist0 = 0.5
    v = np.array([[1.0, 0.0]])
    for c in (dist0 - 1e-7, dist0 + 1e-7):
        Q = np.array([[dist0 - c, 0.0]])
        pairs = planner.CollisionPairs(np.array([0]), np.zeros((1, 2)), v)
        f, g = planner.collision_cost(Q, pairs, dist0)
        assert f == pytest.approx(dist0 ** 3, rel=1e-5)
        assert g[0, 0] == pytest.approx(-3 * dist0 ** 2, rel=1e-5)


@pytest.mark.parametrize("seed", range(3))
def test_feasibility_gradient(seed):
    rng = np.random.default_rng(seed)
    Q = random_Q(rng, 14)
    ts = 0.3
    V = np.linalg.norm(np.diff(Q, axis=0), axis=1) / ts
    A = np.linalg.norm(np.diff(Q, n=2, axis=0), axis=1) / ts ** 2
    # limits half-way between two middle values: about half active, none at a kink
    Vs, As = np.sort(V), np.sort(A)
    v_max, a_max = Vs[len(Vs) // 2 - 1: len(Vs) // 2 + 1].mean(), As[len(As) // 2 - 1:
                                                                    len(As) // 2 + 1].mean()
    f, g = planner.feasibility_cost(Q, ts, v_max, a_max)
    assert f > 0
    num = numerical_gradient(lambda X: planner.feasibility_cost(X, ts, v_max, a_max)[0], Q)
    assert rel_error(g, num) <= 1e-6
    f0, g0 = planner.feasibility_cost(Q, ts, 10 * V.max(), 10 * A.max())
    assert f0 == 0 and not g0.any()


def test_feasibility_uses_the_euclidean_norm():
    ts = 1.0
    Q = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])   # |V| = sqrt 2, |V_x| = 1
    assert planner.feasibility_cost(Q, ts, 1.2, 100.0)[0] > 0        # per-axis limits would pass
    assert planner.feasibility_cost(Q, ts, 1.5, 100.0)[0] == 0


@pytest.mark.parametrize("seed", range(3))
def test_fitness_gradient_and_anisotropy(seed):
    rng = np.random.default_rng(seed)
    Q = random_Q(rng)
    R = (Q[:-2] + 4 * Q[1:-1] + Q[2:]) / 6 + rng.normal(scale=0.1, size=(len(Q) - 2, 2))
    f, g = planner.fitness_cost(Q, R)
    num = numerical_gradient(lambda X: planner.fitness_cost(X, R)[0], Q)
    assert rel_error(g, num) <= 1e-6
    # along the path is 25x cheaper than across it
    line = np.stack([np.linspace(0, 5, 10), np.zeros(10)], axis=1)
    Qline = np.concatenate([line[:1] * 2 - line[1:2], line, line[-1:] * 2 - line[-2:-1]])
    ref = (Qline[:-2] + 4 * Qline[1:-1] + Qline[2:]) / 6
    along = planner.fitness_cost(Qline + [0.1, 0.0], ref)[0]
    across = planner.fitness_cost(Qline + [0.0, 0.1], ref)[0]
    assert across == pytest.approx(25 * along)


def test_total_cost_gradient_with_every_term():
    rng = np.random.default_rng(7)
    Q = random_Q(rng, 16)
    idx = np.array([4, 5, 6])
    v = np.array([[0.0, 1.0], [0.6, 0.8], [1.0, 0.0]])
    pairs = planner.CollisionPairs(idx, Q[idx] + 0.2 * v, v)
    R = (Q[:-2] + 4 * Q[1:-1] + Q[2:]) / 6 + 0.05
    w = planner.CostWeights(0.25, 1.0, 3.0, 0.5, 1.0, 0.5, 0.1, 1.0, pairs, R,
                            planner_geometry.reference_tangents(R))
    f, g = planner.total_cost(Q, w)
    assert rel_error(g, numerical_gradient(lambda X: planner.total_cost(X, w)[0], Q)) <= 1e-6


# -------------------------------------------------------------------------------- L-BFGS
def test_lbfgs_minimises_rosenbrock():
    def rosen(x):
        f = np.sum(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2)
        g = np.zeros_like(x)
        g[:-1] = -400 * x[:-1] * (x[1:] - x[:-1] ** 2) - 2 * (1 - x[:-1])
        g[1:] += 200 * (x[1:] - x[:-1] ** 2)
        return f, g

    res = lbfgs.lbfgs(rosen, np.full(6, -1.2), max_iterations=500, g_eps=1e-8)
    assert res.converged
    np.testing.assert_allclose(res.x, 1.0, atol=1e-5)


def test_lbfgs_with_exact_preconditioner_solves_a_quadratic_in_one_step():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(8, 8))
    H = M @ M.T + 8 * np.eye(8)
    b = rng.normal(size=8)
    H_inv = np.linalg.inv(H)
    res = lbfgs.lbfgs(lambda x: (0.5 * x @ H @ x - b @ x, H @ x - b), np.zeros(8), g_eps=1e-10,
                  preconditioner=H_inv)
    np.testing.assert_allclose(res.x, np.linalg.solve(H, b), atol=1e-9)
    assert res.iterations <= 2
    plain = lbfgs.lbfgs(lambda x: (0.5 * x @ H @ x - b @ x, H @ x - b), np.zeros(8), g_eps=1e-10)
    assert plain.iterations > res.iterations


@pytest.mark.parametrize("m", [0, 1, 5, 16])
def test_compact_direction_equals_two_loop(m):
    rng = np.random.default_rng(m)
    n = 12
    M = rng.normal(size=(n, n))
    H = M @ M.T + n * np.eye(n)
    S = [rng.normal(size=n) for _ in range(m)]
    Y = [H @ s + 0.01 * rng.normal(size=n) for s in S]
    A = rng.normal(size=(n, n))
    H0 = 0.3 * (A @ A.T + np.eye(n))
    g = rng.normal(size=n)
    ref = lbfgs.two_loop_direction(g, S, Y, H0)
    np.testing.assert_allclose(planner_extras.compact_direction(g, S, Y, H0), ref, rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose(planner_extras.auto_direction(g, S, Y, H0), ref, rtol=1e-9,
                               atol=1e-12)
    if m:   # the secant condition H y = s holds for the newest pair
        np.testing.assert_allclose(planner_extras.compact_direction(Y[-1], S, Y, H0), S[-1],
                                   rtol=1e-8)


def test_preconditioner_is_the_inverse_smoothness_hessian():
    N, free = 12, (3, 9)
    Hinv = planner_extras.cost_preconditioner(N, free, 0.3, 1.0, 0.0, ridge=0.0)
    # Hessian of J_s in one coordinate over the free points, by differencing the gradient
    Q = np.zeros((N, 2))
    H = np.zeros((6, 6))
    for k in range(6):
        E = Q.copy()
        E[3 + k, 0] = 1.0
        H[:, k] = planner.smoothness_cost(E)[1][3:9, 0]
    np.testing.assert_allclose(Hinv @ H, np.eye(6), atol=1e-9)


def test_free_peaks_skip_only_the_boundary_derivatives():
    N, ts = 12, 0.5
    Q = np.zeros((N, 2))
    Q[:, 0] = np.arange(N) * 0.1
    base = bspline.free_peaks(Q, ts)
    np.testing.assert_allclose(base, [0.2, 0.0], atol=1e-12)
    # V_0, A_0 (start) and V_{N-2}, A_{N-3} (end) involve only fixed points: Q_0 and Q_{N-1}
    # appear in nothing else, so moving them changes nothing; every other point counts.
    for i in range(N):
        bumped = Q.copy()
        bumped[i, 1] += 1.0
        changed = not np.allclose(bspline.free_peaks(bumped, ts), base)
        assert changed == (1 <= i <= N - 2)
    rng = np.random.default_rng(0)
    R = rng.normal(size=(N, 2))
    V = np.linalg.norm(np.diff(R, axis=0), axis=1) / ts
    A = np.linalg.norm(np.diff(R, n=2, axis=0), axis=1) / ts ** 2
    np.testing.assert_allclose(bspline.free_peaks(R, ts), [V[2:N - 3].max(), A[1:N - 3].max()])


def test_grid_segments_hit_matches_fine_sampling():
    rng = np.random.default_rng(4)
    grid = OccupancyGrid(rng.random((30, 30)) < 0.2, 0.1, (0.3, -0.2))
    a = rng.uniform([0.0, -0.5], [3.6, 3.1], size=(2000, 2))        # partly off the map
    d = rng.normal(size=(2000, 2))
    d *= (rng.uniform(0, 0.095, 2000) / np.linalg.norm(d, axis=1))[:, None]
    got = np.array([grid.segments_hit(np.stack([p, p + dp]))[0] for p, dp in zip(a, d)])
    u = np.linspace(0, 1, 1001)[:, None, None]
    fine = grid.is_occupied(a[None] + u * d[None]).any(axis=0)
    assert np.array_equal(got, fine)
    assert got.any() and not got.all()
    cells = np.array([[0, 0], [-1, 3], [29, 29], [30, 0]])
    np.testing.assert_array_equal(grid.cell_occupied(cells),
                                  [grid.occupied[0, 0], True, grid.occupied[29, 29], True])


# ----------------------------------------------------------------------------- A* & pairs
def test_astar_goes_around_a_wall_without_cutting_corners():
    grid = empty_grid(10.0)
    occ = grid.occupied.copy()
    occ[20:80, 50] = True                    # a wall x = 5.0 .. 5.1, y = 2 .. 8
    grid = OccupancyGrid(occ, 0.1)
    path = planner_geometry.astar(grid, [3.0, 5.0], [7.0, 5.0], margin=4.0)
    assert path is not None
    assert not grid.is_occupied(path).any()
    assert np.abs(np.diff(grid.to_cell(path), axis=0)).max() == 1           # 8-connected
    assert path[:, 1].max() > 7.9 or path[:, 1].min() < 2.1                # around the wall
    # no diagonal step between two occupied side cells
    occ2 = np.zeros((10, 10), dtype=bool)
    occ2[5, 4] = occ2[4, 5] = True
    g2 = OccupancyGrid(occ2, 0.1)
    p2 = planner_geometry.astar(g2, [0.45, 0.45], [0.55, 0.55], margin=0.5)
    assert len(p2) > 2


def test_astar_reports_no_path():
    grid = disc_grid((5.0, 5.0), 2.0, size=10.0)
    occ = grid.occupied.copy()
    c = (np.arange(100) + 0.5) * 0.1
    X, Y = np.meshgrid(c, c)
    occ = ((X - 5) ** 2 + (Y - 5) ** 2 <= 4.0) & ((X - 5) ** 2 + (Y - 5) ** 2 >= 2.0)
    ring = OccupancyGrid(occ, 0.1)
    assert planner_geometry.astar(ring, [5.0, 5.0], [9.0, 9.0], margin=3.0) is None


def test_pair_points_out_of_the_obstacle_from_its_surface():
    grid = disc_grid((5.0, 5.0), 1.0)
    path = planner_geometry.astar(grid, [3.5, 5.0], [6.5, 5.0], margin=2.0)
    Qj = np.array([5.0, 5.3])                      # inside the disc, above its centre
    p, v = planner_geometry.pair_for_point(Qj, np.array([1.0, 0.0]), path, grid)
    assert v[1] > 0.99                              # the A* path went over the top
    assert not grid.is_occupied(p) and abs(np.linalg.norm(p - [5, 5]) - 1.0) < 0.15
    assert (Qj - p) @ v < 0                          # Qj is behind the surface: cost > 0


def test_make_pairs_only_for_colliding_runs():
    grid = disc_grid((5.0, 5.0), 0.8)
    Q = np.stack([np.linspace(1, 9, 21), np.full(21, 5.1)], axis=1)
    runs = planner_geometry.colliding_runs(Q, grid, 0.04)
    assert len(runs) == 1
    pairs, failed = planner_geometry.make_pairs(Q, grid, runs, (3, 18),
                                                planner.CollisionPairs.empty(),
                                                planner.PlannerConfig())
    assert failed == 0 and len(pairs) > 0
    a, b = runs[0]
    assert set(pairs.index) <= set(range(a, b + 1))
    assert np.all(pairs.v[:, 1] > 0)                  # all pushed to the same (upper) side
    # EGO's rebound rule: points already held by a pair get no new one
    again, _ = planner_geometry.make_pairs(Q, grid, runs, (3, 18), pairs, planner.PlannerConfig())
    assert len(again) == 0


def test_clip_pair_points_out_of_the_obstacle():
    grid = disc_grid((5.0, 5.0), 1.0)
    for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        radial = np.array([np.cos(ang), np.sin(ang)])
        c = np.array([5.0, 5.0]) + 0.95 * radial            # just inside the edge
        p, v = planner_extras.clip_pair(c, grid)
        assert v @ radial > 0.9                             # outward, not across the disc
        assert not grid.is_occupied(p) and np.linalg.norm(p - c) < 0.3


def test_a_segment_clipping_a_corner_gets_pairs_on_its_ends():
    grid = disc_grid((5.0, 5.0), 0.6)
    # a straight polygon at y = 5.45 whose segment Q_4 = (4.5, 5.45) -> Q_5 = (5.5, 5.45)
    # cuts through the top of the disc while both of its ends are free
    Q = np.stack([np.arange(10) + 0.5, np.full(10, 5.45)], axis=1)
    assert not grid.is_occupied(Q).any()
    runs = planner_geometry.colliding_runs(Q, grid, 0.04)
    assert runs == [(4, 5)]
    pairs, failed = planner_geometry.make_pairs(Q, grid, runs, (3, 7),
                                                planner.CollisionPairs.empty(),
                                                planner.PlannerConfig())
    assert failed == 0 and sorted(pairs.index) == [4, 5]
    assert np.all(pairs.v[:, 1] > 0.9)                      # both pushed up, away from the disc


def test_intermediate_local_target_leaves_the_end_free():
    disc = disc_grid((9.0, 1.3), 0.5)                       # beside the line, near the target
    res = planner.replan(planner.PlanState([1.0, 1.0]), [19.0, 1.0], disc, 2.0, 5.0)
    assert res.status == "ok"
    tr = res.trajectory
    end = tr.position(tr.duration)
    assert np.linalg.norm(end - res.local_target) < 1.0     # ends near the local target
    assert np.linalg.norm(tr.velocity(tr.duration)) > 0.5   # and keeps moving
    assert not dense_collides(tr, disc)


# -------------------------------------------------------------------------- statuses
def test_start_or_goal_in_obstacle_or_off_map_gives_a_clear_status():
    grid = disc_grid((5.0, 5.0), 1.0)
    cases = [([5.0, 5.0], [9.0, 9.0], "start_in_obstacle"),
             ([1.0, 1.0], [5.2, 5.0], "goal_in_obstacle"),
             ([-1.0, 1.0], [9.0, 9.0], "start_in_obstacle"),
             ([1.0, 1.0], [25.0, 1.0], "goal_in_obstacle")]
    for start, goal, reason in cases:
        res = planner.replan(planner.PlanState(start, [1.0, 0.0]), goal, grid, 2.0, 5.0)
        assert res.status == "infeasible" and res.reason == reason
        assert res.trajectory.velocity(res.trajectory.duration) == pytest.approx([0, 0], abs=1e-9)


def test_trapped_rover_gets_an_emergency_stop():
    c = (np.arange(200) + 0.5) * 0.1
    X, Y = np.meshgrid(c, c)
    r2 = (X - 10) ** 2 + (Y - 10) ** 2
    grid = OccupancyGrid((r2 <= 4.0) & (r2 >= 2.5), 0.1)     # a closed ring around the start
    state = planner.PlanState([10.0, 10.0], [1.0, 0.0])
    res = planner.replan(state, [18.0, 10.0], grid, 2.0, 4.0)
    assert res.status == "failed"
    traj = res.trajectory
    np.testing.assert_allclose(traj.position(0.0), state.p, atol=1e-9)
    np.testing.assert_allclose(traj.velocity(0.0), state.v, atol=1e-9)
    np.testing.assert_allclose(traj.acceleration(0.0), [-4.0, 0.0], atol=1e-9)
    assert np.linalg.norm(traj.velocity(traj.duration)) < 1e-9
    stop = traj.position(traj.duration)
    assert stop[0] == pytest.approx(10.0 + 1.0 / (2 * 4.0), abs=0.05)      # v^2 / (2 a)
    assert abs(stop[1] - 10.0) < 1e-9


def test_invalid_limits_raise_value_error():
    with pytest.raises(ValueError):
        planner.replan(planner.PlanState([1.0, 1.0]), [5.0, 5.0], empty_grid(), 0.0, 5.0)
    with pytest.raises(ValueError):
        planner.PlanState([1.0, np.nan])


@pytest.mark.parametrize("v_max", [1.0, 2.0, 4.5])
def test_plan_on_empty_map_starts_at_state_and_ends_at_goal_at_rest(v_max):
    state = planner.PlanState([2.0, 2.0], [0.5, 0.2], [0.3, -0.1])
    goal = np.array([7.0, 4.0])
    res = planner.replan(state, goal, empty_grid(), v_max, 5.0)
    assert res.status == "ok", res.reason
    v, a = sampled_peak_speed_acceleration(res.trajectory, 2000)
    assert v <= 1.05 * v_max and a <= 1.05 * 5.0
    tr = res.trajectory
    np.testing.assert_allclose(tr.position(0.0), state.p, atol=1e-9)
    np.testing.assert_allclose(tr.velocity(0.0), state.v, atol=1e-9)
    np.testing.assert_allclose(tr.acceleration(0.0), state.a, atol=1e-9)
    np.testing.assert_allclose(tr.position(tr.duration), goal, atol=1e-9)
    np.testing.assert_allclose(tr.velocity(tr.duration), 0.0, atol=1e-9)
    # ts starts at EGO's spacing / v_max * 1.2 and only grows by time reallocation
    assert tr.ts == pytest.approx(0.4 / v_max * 1.2) or (
        res.reallocations > 0 and tr.ts > 0.4 / v_max * 1.2)


def test_far_goal_gives_a_local_target_at_the_horizon():
    res = planner.replan(planner.PlanState([1.0, 1.0]), [19.0, 1.0], empty_grid(), 2.0, 5.0)
    assert res.status == "ok"
    assert res.local_target == pytest.approx([8.5, 1.0])
    end_v = res.trajectory.velocity(res.trajectory.duration)
    assert end_v[0] > 0.5 and abs(end_v[1]) < 1e-9                    # keeps going


def test_local_target_slides_out_of_an_obstacle_and_keeps_clearance():
    grid = disc_grid((8.5, 1.5), 0.5)
    start, goal = np.array([1.0, 1.5]), np.array([19.0, 1.5])
    target, is_goal = planner_geometry.local_target(start, goal, grid, 7.5)
    assert not is_goal and not grid.is_occupied(target)
    assert abs(target[1] - 1.5) < 1e-12 and 0.4 < abs(target[0] - 8.5) < 0.65   # nearest free
    target, _ = planner_geometry.local_target(start, goal, grid, 7.5, clearance=0.5)
    assert 0.95 < abs(target[0] - 8.5) < 1.2                     # 0.5 m from the disc edge


def test_rebound_goes_around_an_obstacle_on_the_line():
    grid = disc_grid((5.0, 5.05), 0.8)
    res = planner.replan(planner.PlanState([1.5, 5.0]), [8.5, 5.0], grid, 2.0, 5.0,
                   config=planner.PlannerConfig(record_history=True))
    assert res.status == "ok", res.reason
    assert len(res.pairs) > 0
    assert dense_collides(UniformBSpline(res.history[0][1], res.trajectory.ts), grid)
    assert not dense_collides(res.trajectory, grid)


# ------------------------------------------------------------------- receding horizon
def test_receding_horizon_reaches_a_far_goal(problems):
    grid = problems[0][0]
    start, goal = planner_extras.sample_start_goal(np.random.default_rng(5), grid, (14.0, 16.0))
    state, previous = planner.PlanState(start), None
    for _ in range(80):
        res = planner.replan(state, goal, grid, 2.5, 6.0, previous=previous)
        tr = res.trajectory
        if previous is not None and res.status == "ok":
            np.testing.assert_allclose(tr.position(0.0), state.p, atol=1e-9)
            np.testing.assert_allclose(tr.velocity(0.0), state.v, atol=1e-9)
        t = min(0.3, tr.duration)
        assert not dense_collides(UniformBSpline(tr.control_points, tr.ts), grid) or \
            res.status != "ok"
        state = planner.PlanState(tr.position(t), tr.velocity(t), tr.acceleration(t))
        previous = res
        if np.linalg.norm(state.p - goal) < 0.05:
            break
    assert np.linalg.norm(state.p - goal) < 0.05


# ------------------------------------------------------------------------ random maps
@pytest.mark.parametrize("v_max, a_max", [(1.0, 6.0), (2.5, 8.0), (4.5, 10.0)])
def test_random_maps_success_collision_and_limits(problems, v_max, a_max):
    n_ok, over = 0, []
    for grid, start, goal in problems:
        res = planner.replan(planner.PlanState(start), goal, grid, v_max, a_max)
        assert res.status in planner.STATUSES
        if res.status != "ok":
            continue
        assert not dense_collides(res.trajectory, grid)
        v, a = sampled_peak_speed_acceleration(res.trajectory, 2000)
        if v > 1.05 * v_max or a > 1.05 * a_max:
            over.append((v, a))
        n_ok += 1
    assert n_ok >= 0.95 * len(problems), f"only {n_ok}/{len(problems)} ok"
    assert not over, f"{len(over)} ok trajectories exceed the limits by > 5 %: {over[:3]}"


def test_higher_v_max_is_faster_and_higher_a_max_more_aggressive(problems):
    durations = {v: [] for v in (1.0, 2.5, 4.5)}
    subset = problems[:25]
    for grid, start, goal in subset:
        for v in durations:
            res = planner.replan(planner.PlanState(start), goal, grid, v, 6.0)
            durations[v].append(res.trajectory.duration if res.status == "ok" else np.nan)
    d = np.array([durations[v] for v in (1.0, 2.5, 4.5)])             # (3, n)
    ok = ~np.isnan(d).any(axis=0)
    assert ok.sum() >= 20
    assert np.all(d[0, ok] > d[1, ok]) and np.all(d[1, ok] > d[2, ok])
    peaks, times = {}, {}
    for a_max in (6.0, 10.0):
        peaks[a_max], times[a_max] = [], []
        for grid, start, goal in subset:
            res = planner.replan(planner.PlanState(start), goal, grid, 4.5, a_max)
            if res.status == "ok":
                peaks[a_max].append(sampled_peak_speed_acceleration(res.trajectory)[1])
                times[a_max].append(res.trajectory.duration)
    assert np.median(peaks[10.0]) > np.median(peaks[6.0])
    assert np.median(times[10.0]) < np.median(times[6.0])


# ------------------------------------------------------------- the plain EGO path and extras
@pytest.mark.parametrize("v_max, a_max", [(1.0, 6.0), (4.5, 10.0)])
def test_plain_ego_path_avoids_obstacles_within_the_limits(problems, v_max, a_max):
    """extras=False (no planner_extras at all) on the random maps: 93-95 % "ok" when measured;
    every ok plan collision-free and within 5 % of both limits."""
    plain = planner.PlannerConfig(extras=False)
    n_ok = 0
    for grid, start, goal in problems:
        res = planner.replan(planner.PlanState(start), goal, grid, v_max, a_max, config=plain)
        if res.status == "ok":
            n_ok += 1
            assert not dense_collides(res.trajectory, grid)
            v, a = sampled_peak_speed_acceleration(res.trajectory, 2000)
            assert v <= 1.05 * v_max and a <= 1.05 * a_max
    assert n_ok >= 0.85 * len(problems), f"only {n_ok}/{len(problems)} ok"


def colliding_problem(problems, k):
    """The k-th random problem whose initial path collides: (Q (N, 2), free, weights with the
    pairs of its collisions, grid)."""
    cfg = planner.PlannerConfig()
    found = 0
    for grid, start, goal in problems:
        state = planner.PlanState(start)
        ts = 0.4 / 2.5 * 1.2
        target, is_goal = planner_geometry.local_target(start, goal, grid, 7.5)
        path = planner_geometry.reference_path(start, target, None, 1.0)
        Q = planner_geometry.initial_spline(state, target, np.zeros(2), path, ts, 0.4 / ts,
                                            6.0 / 1.2, fix_end=True).control_points
        free = (3, len(Q) - 3)
        runs = planner_geometry.colliding_runs(Q, grid, cfg.collision_step)
        pairs, _ = planner_geometry.make_pairs(Q, grid, runs, free, planner.CollisionPairs.empty(),
                                               cfg)
        if len(pairs) == 0:
            continue
        if found == k:
            w = planner.CostWeights(ts, 2.5, 6.0, 0.5, 1.0, 0.5, 0.1, pairs=pairs)
            return Q, free, w, grid
        found += 1
    raise AssertionError("no colliding problem")


@pytest.mark.parametrize("k", range(4))
def test_preconditioner_and_compact_direction_reach_the_plain_optimum(problems, k):
    """The cost is convex in the free points (J_s strictly: the jerks fix them given Q_0..Q_2;
    J_c, J_d are convex in Q), so both solvers must meet at its one minimum; the extras
    (preconditioner + compact direction) in fewer iterations."""
    Q, free, w, _ = colliding_problem(problems, k)
    tight = dict(lbfgs_delta=0.0, max_iterations=5000)       # only the gradient test stops
    Qx, rx = planner.optimise(Q, free, w, 1e-6, planner.PlannerConfig(**tight))
    Qp, rp = planner.optimise(Q, free, w, 1e-6, planner.PlannerConfig(extras=False, **tight))
    assert rx.converged and rp.converged
    np.testing.assert_allclose(Qx, Qp, atol=2e-4)             # measured: <= 7e-5 m
    assert planner.total_cost(Qx, w)[0] == pytest.approx(planner.total_cost(Qp, w)[0], rel=1e-7)
    assert 3 * rx.iterations < rp.iterations                   # measured: 5-7x fewer


def test_lbfgs_direction_choice_does_not_change_the_iterates():
    """lbfgs with the compact direction follows the two-loop's path (same H g, up to rounding)."""
    rng = np.random.default_rng(2)
    M = rng.normal(size=(30, 30))
    H = M @ M.T + np.eye(30)
    b = rng.normal(size=30)

    def fun(x):
        return 0.5 * x @ H @ x - b @ x + 0.1 * np.sum(x ** 4), H @ x - b + 0.4 * x ** 3

    runs = [lbfgs.lbfgs(fun, np.zeros(30), g_eps=1e-9, max_iterations=400, direction=d)
            for d in (lbfgs.two_loop_direction, planner_extras.compact_direction,
                      planner_extras.auto_direction)]
    for r in runs[1:]:
        np.testing.assert_allclose(r.x, runs[0].x, atol=1e-7)
        assert abs(r.iterations - runs[0].iterations) <= 2


def test_stages_return_what_they_change():
    grid = disc_grid((5.0, 5.05), 0.8)
    Q = np.stack([np.linspace(1.5, 8.5, 20), np.full(20, 5.0)], axis=1)
    w = planner.CostWeights(0.2, 2.0, 5.0, 0.5, 1.0, 0.5, 0.1)
    r = planner.rebound_stage(Q, (3, 17), w, grid, planner.PlannerConfig(), 3e-2, "rebound")
    assert r.clear and len(r.weights.pairs) > 0 and r.counts.iterations > 0
    assert len(w.pairs) == 0 and w.lambda_collision == 0.5           # the input is untouched
    assert [label for label, _ in r.history][0] == "rebound 0"
    assert r.counts.rebounds == len(r.history) - 1


def test_lengthen_keeps_the_path_and_slows_it_down():
    rng = np.random.default_rng(1)
    Q = np.cumsum(rng.uniform(0.3, 0.5, size=(12, 2)), axis=0)
    state = planner.PlanState(Q[1], [1.0, 0.5])
    ratio = 1.6

    def pin(Q, ts):
        return planner_geometry.pin_boundary(Q, ts, state, Q[-2], np.zeros(2), fix_end=False)

    slow = planner_extras.lengthen(Q, 0.2, ratio, pin, lambda Q, ts: True)
    np.testing.assert_array_equal(slow[3:], Q[3:])                  # the same free points
    spline = UniformBSpline(slow, 0.2 * ratio)
    np.testing.assert_allclose(spline.velocity(0.0), state.v, atol=1e-12)
    assert planner_extras.lengthen(Q, 0.2, ratio, pin, lambda Q, ts: False) is None


def test_shortcut_path_keeps_the_ends_and_only_free_segments():
    grid = disc_grid((5.0, 5.0), 1.0)
    path = planner_geometry.astar(grid, [2.0, 5.0], [8.0, 5.0], margin=2.0)
    short = planner_extras.shortcut_path(path, grid, 0.04)
    np.testing.assert_array_equal(short[[0, -1]], path[[0, -1]])
    assert 2 < len(short) < len(path) / 4
    for a, b in zip(short[:-1], short[1:]):
        assert not dense_collides(UniformBSpline(np.stack([a, a, b, b]), 1.0), grid)


def test_extras_rescue_a_problem_the_plain_path_fails(problems):
    """What the extras buy on the random maps: they succeed where the plain path does not at
    least once, and the reverse is rarer."""
    plain, gained, lost = planner.PlannerConfig(extras=False), 0, 0
    for grid, start, goal in problems[:60]:
        a = planner.replan(planner.PlanState(start), goal, grid, 2.5, 8.0).status == "ok"
        b = planner.replan(planner.PlanState(start), goal, grid, 2.5, 8.0,
                           config=plain).status == "ok"
        gained += a and not b
        lost += b and not a
    assert gained >= 1 and lost < gained
