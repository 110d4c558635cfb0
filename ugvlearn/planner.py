"""A small 2-D EGO-style gradient planner: B-spline + {p, v} collision pairs + L-BFGS.

This is our planar version of EGO-Planner (Zhou et al., "EGO-Planner: An ESDF-free
Gradient-based Local Planner for Quadrotors", RA-L 2021). One call of :func:`replan`:

1. **Initial path** (EGO Sec. III-A): a reference polyline from the current position to a
   *local target* (the goal, or the point ``horizon`` metres toward it), either a straight
   line or the remainder of the previous trajectory extended to the new local target. It is
   timed with a trapezoidal speed profile (cruise ``spacing / ts = v_max / 1.2``), sampled
   every ``ts = spacing / v_max * 1.2`` and fitted by :func:`ugvlearn.bspline.fit_bspline`.
   The first three control points are fixed by the start state (p, v, a); when the local
   target is the goal, the last three too (at rest there). Toward an intermediate local
   target the end is left free (ours: EGO fixes it; a fixed end velocity just behind an
   obstacle forces a hook that often collides).
2. **Collision pairs** (EGO Sec. III-B): for every run of the control polygon that crosses an
   obstacle, an A* path on the grid goes around it; each control point ``Q_j`` of the run gets
   a pair ``{p, v}``: ``v`` is the unit direction from ``Q_j`` to where the line through ``Q_j``
   normal to the local tangent ``Q_{j+1} - Q_{j-1}`` meets the A* path, ``p`` the obstacle
   surface point found walking from that intersection back toward ``Q_j``.
3. **Optimisation** (EGO Eq. 2-9): ``f = l_s J_s + l_c J_c + l_d J_d`` over the free control
   points, with a small L-BFGS (memory 16, :func:`lbfgs`). **Rebound** (EGO Sec. III-C):
   after each convergence the curve is re-checked; newly colliding runs get pairs and the
   solver restarts warm; if no new pair can be made but the curve still collides, ``l_c``
   is doubled. A segment that only clips an obstacle between two free control points gets a
   pair from the local obstacle shape (ours). If the straight / previous path cannot be made
   collision-free, one retry starts from the shortened A* path (ours).
4. **Time reallocation and refine** (EGO Sec. IV): if the speed or acceleration limit is
   exceeded, time is stretched by ``ratio = max(v_peak / v_max, sqrt(a_peak / a_max))``, the
   curve refitted, and refined with ``l_s J_s + l_d J_d + l_f J_f`` (+ ``l_c J_c`` with the
   existing pairs: unlike EGO, whose refine step ignores obstacles, we keep the collision term
   and re-check the curve afterwards).
5. If nothing collision-free is found, an **emergency stop** (braking at ``a_max`` along the
   current heading) is returned with status ``"failed"``.

Speeds and accelerations are limited in Euclidean norm (see :mod:`ugvlearn.bspline`).
Off-map counts as occupied (the :class:`~ugvlearn.grid.OccupancyGrid` convention).
"""

from __future__ import annotations

import functools
import heapq
import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.linalg import solve_triangular

from .bspline import UniformBSpline, basis, boundary_control_points, fit_bspline
from .grid import OccupancyGrid

STATUSES = ("ok", "infeasible", "failed")


# =================================================================== data types
@dataclass
class PlanState:
    """The rover's state at the start of a plan: position, velocity, acceleration, each (2,)."""

    p: np.ndarray
    v: np.ndarray = field(default_factory=lambda: np.zeros(2))
    a: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self):
        for name in ("p", "v", "a"):
            x = np.array(getattr(self, name), dtype=float).reshape(-1)
            if x.shape != (2,) or not np.all(np.isfinite(x)):
                raise ValueError(f"PlanState.{name} must be 2 finite numbers; got {x}")
            setattr(self, name, x)


@dataclass
class PlannerConfig:
    """Planner parameters; defaults are EGO-Planner's where it has one."""

    lambda_smooth: float = 1.0
    """weight of the smoothness (jerk) cost J_s (EGO lambda_s)."""
    lambda_collision: float = 0.5
    """weight of the collision cost J_c (EGO lambda_c)."""
    lambda_feasibility: float = 0.1
    """weight of the speed / acceleration limit cost J_d (EGO lambda_d)."""
    lambda_fitness: float = 1.0
    """weight of the fitness cost J_f in the refine stage (EGO lambda_f)."""
    dist0: float = 0.5
    """clearance in metres that the collision cost asks for beyond the obstacle surface."""
    ctrl_pt_spacing: float = 0.4
    """control-point spacing in metres of the initial path (EGO ctrl_pt_dist)."""
    ts_factor: float = 1.2
    """ts = ctrl_pt_spacing / v_max * ts_factor; the initial path cruises at v_max / ts_factor."""
    horizon: float = 7.5
    """planning horizon in metres: the local target is at most this far from the start."""
    lbfgs_memory: int = 16
    """number of L-BFGS correction pairs (EGO: 16)."""
    max_iterations: int = 200
    """iteration cap of one L-BFGS run (EGO: 200)."""
    g_eps: float = 3e-2
    """L-BFGS stops when ||g|| <= g_eps * max(1, ||x||), rebound stage. EGO: 0.01, but its x
    are absolute map coordinates; ours are relative to the start, about 3x smaller."""
    refine_g_eps: float = 3e-3
    """the same for the refine stage (EGO: 0.001 on absolute coordinates)."""
    lbfgs_past: int = 3
    """L-BFGS also stops when f fell by less than lbfgs_delta * |f| over this many iterations."""
    lbfgs_delta: float = 1e-2
    """relative decrease for the test above (liblbfgs's past / delta, which EGO leaves off;
    0 disables it)."""
    max_rebounds: int = 6
    """optimisation rounds after the first that may add pairs or grow lambda_collision."""
    lambda_collision_growth: float = 2.0
    """factor on lambda_collision after a round whose collisions got no new pair (EGO: 2)."""
    max_reallocations: int = 3
    """time reallocation + refine rounds."""
    feasibility_tol: float = 0.05
    """a trajectory is within limits when peak speed/accel <= (1 + tol) * limit."""
    collision_step: float = 0.04
    """the curve and the control polygon are checked as polylines of pieces at most this long
    (metres; must be below the grid resolution, see OccupancyGrid.segments_hit)."""
    astar_margin: float = 2.0
    """A* searches a window around its two end points grown by this many metres."""
    astar_max_expansions: int = 20000
    """A* gives up after this many expanded cells."""
    previous_max_offset: float = 1.0
    """the previous trajectory is reused only if the rover is within this many metres of it."""
    astar_fallback: bool = True
    """if the first attempt fails, retry once from the (shortened) A* path (ours, not EGO's)."""
    precondition: bool = True
    """start L-BFGS from an approximate inverse Hessian (ours; EGO uses plain L-BFGS)."""
    record_history: bool = False
    """keep the control points after each optimisation round in PlanResult.history."""


class CollisionPairs(NamedTuple):
    """The {p, v} pairs of the collision cost; control point ``index[m]`` owns pair m.

    index: (M,) int control-point indices; p: (M, 2) obstacle-surface points; v: (M, 2) unit
    directions pointing from inside the obstacle toward free space.
    """

    index: np.ndarray
    p: np.ndarray
    v: np.ndarray

    @staticmethod
    def empty() -> CollisionPairs:
        return CollisionPairs(np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 2)))

    def __len__(self) -> int:
        return len(self.index)

    def extend(self, other: CollisionPairs) -> CollisionPairs:
        return CollisionPairs(np.concatenate([self.index, other.index]),
                              np.concatenate([self.p, other.p]), np.concatenate([self.v, other.v]))


@dataclass
class PlanResult:
    """What :func:`replan` returns.

    status:
        ``"ok"``: collision-free on the given grid and within (1 + feasibility_tol) of the
        limits. ``"infeasible"``: the problem cannot be solved as posed: start or goal inside an
        obstacle / off the map (``trajectory`` is then an emergency stop), or a collision-free
        trajectory that still exceeds the limits after reallocation (``trajectory`` is that
        trajectory). ``"failed"``: no collision-free trajectory was found; ``trajectory`` is an
        emergency stop (braking at a_max along the current heading).
    """

    trajectory: UniformBSpline
    """the trajectory to follow, starting at the state's position at t = 0."""
    status: str
    """one of "ok", "infeasible", "failed" (see the class docstring)."""
    reason: str
    """a short machine-readable reason: "ok", "at_goal", "start_in_obstacle",
    "goal_in_obstacle", "limits_exceeded", "collision" or "numerical_error: ..."."""
    iterations: int = 0
    """L-BFGS iterations over all rounds."""
    evaluations: int = 0
    """cost function evaluations over all rounds."""
    rebounds: int = 0
    """optimisation rounds after the first one (rebound and refine rounds)."""
    reallocations: int = 0
    """time reallocations performed."""
    time_s: float = 0.0
    """wall-clock time of the call in seconds."""
    local_target: np.ndarray | None = None
    """(2,) the local target: the trajectory ends there when it is the goal, near it else."""
    pairs: CollisionPairs | None = None
    """the final {p, v} collision pairs (indices into trajectory.control_points)."""
    history: list = field(default_factory=list)
    """(label, (N, 2) control points) after each round when config.record_history is set."""


# ================================================================ cost terms
def smoothness_cost(Q: np.ndarray) -> tuple[float, np.ndarray]:
    """EGO's smoothness: J_s = sum_i |Q_{i+3} - 3 Q_{i+2} + 3 Q_{i+1} - Q_i|^2 (jerk, no ts).

    Q: (N, 2). Returns (J_s, dJ_s/dQ (N, 2)).
    """
    jerk = Q[3:] - 3.0 * Q[2:-1] + 3.0 * Q[1:-2] - Q[:-3]           # (N-3, 2)
    j2 = 2.0 * jerk
    g = np.zeros_like(Q)
    g[3:] += j2
    g[2:-1] -= 3.0 * j2
    g[1:-2] += 3.0 * j2
    g[:-3] -= j2
    return float(np.vdot(jerk, jerk)), g


def collision_cost(Q: np.ndarray, pairs: CollisionPairs, dist0: float) -> tuple[float, np.ndarray]:
    """EGO's collision cost over {p, v} pairs (EGO Eq. 4-6).

    d = (Q_i - p) . v is the signed distance of Q_i in front of the obstacle surface and
    c = dist0 - d; j(c) = 0 for c <= 0, c^3 for 0 < c <= dist0, and
    3 dist0 c^2 - 3 dist0^2 c + dist0^3 for c > dist0 (C2-continuous, quadratic growth).

    Q: (N, 2). Returns (J_c, dJ_c/dQ (N, 2)).
    """
    g = np.zeros_like(Q)
    if len(pairs) == 0:
        return 0.0, g
    X = Q[pairs.index] - pairs.p
    c = dist0 - (X[:, 0] * pairs.v[:, 0] + X[:, 1] * pairs.v[:, 1])
    cc = np.maximum(c, 0.0)
    quad = c > dist0
    cost = np.where(quad, 3 * dist0 * c * c - 3 * dist0 ** 2 * c + dist0 ** 3, cc * cc * cc)
    dcost_dc = np.where(quad, 6 * dist0 * c - 3 * dist0 ** 2, 3 * cc * cc)
    N = len(Q)                                                    # dc/dQ = -v, summed per Q_i
    g[:, 0] = -np.bincount(pairs.index, dcost_dc * pairs.v[:, 0], N)
    g[:, 1] = -np.bincount(pairs.index, dcost_dc * pairs.v[:, 1], N)
    return float(cost.sum()), g


def _excess_norm(X: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """e = max(|X_i| - limit, 0) (M,) and de/dX_i = X_i / |X_i| where e > 0 (M, 2); X: (M, 2)."""
    n = np.sqrt(np.einsum("md,md->m", X, X))
    e = np.maximum(n - limit, 0.0)
    inv = np.where(e > 0.0, 1.0 / np.maximum(n, 1e-300), 0.0)
    return e, X * inv[:, None]


def feasibility_cost(Q: np.ndarray, ts: float, v_max: float, a_max: float
                     ) -> tuple[float, np.ndarray]:
    """Speed and acceleration limit penalty on the derivative control points (EGO Eq. 8-9).

    J_d = sum_i max(|V_i| - v_max, 0)^2 / ts^2 + sum_i max(|A_i| - a_max, 0)^2, with
    V_i = (Q_{i+1} - Q_i)/ts and A_i = (Q_{i+2} - 2Q_{i+1} + Q_i)/ts^2. Euclidean norms, where
    EGO penalises each axis separately (so its box allows sqrt(2) v_max diagonally); the
    1/ts^2 factor on the speed term is EGO's.

    Q: (N, 2). Returns (J_d, dJ_d/dQ (N, 2)).
    """
    g = np.zeros_like(Q)
    cost = 0.0
    dQ = Q[1:] - Q[:-1]
    ddQ = dQ[1:] - dQ[:-1]
    if np.einsum("md,md->m", dQ, dQ).max() > (v_max * ts) ** 2:   # some |V_i| > v_max
        ev, dev = _excess_norm(dQ / ts, v_max)
        gV = (2.0 / ts ** 3) * ev[:, None] * dev                   # dJ/dV_i * dV_i/dQ_{i+1}
        g[1:] += gV
        g[:-1] -= gV
        cost += np.vdot(ev, ev) / ts ** 2
    if np.einsum("md,md->m", ddQ, ddQ).max() > (a_max * ts * ts) ** 2:   # some |A_i| > a_max
        ea, dea = _excess_norm(ddQ / ts ** 2, a_max)
        gA = (2.0 / ts ** 2) * ea[:, None] * dea                   # dJ/dA_i * dA_i/dQ_{i+2}
        g[2:] += gA
        g[1:-1] -= 2.0 * gA
        g[:-2] += gA
        cost += np.vdot(ea, ea)
    return float(cost), g


def reference_tangents(reference: np.ndarray) -> np.ndarray:
    """(K, 2) unit tangents of a reference polyline (K, 2) by central differences
    (one-sided at the ends); (1, 0) where the reference does not move."""
    R = np.asarray(reference, dtype=float)
    if len(R) < 2:
        return np.tile([1.0, 0.0], (len(R), 1))
    t = np.gradient(R, axis=0)
    n = np.linalg.norm(t, axis=1, keepdims=True)
    return np.where(n > 1e-9, t / np.maximum(n, 1e-12), np.array([1.0, 0.0]))


def fitness_cost(Q: np.ndarray, reference: np.ndarray, tangents: np.ndarray | None = None,
                 axial_scale: float = 5.0) -> tuple[float, np.ndarray]:
    """EGO's refine fitness: keep the knot points near a reference, radial error costs most.

    x_k = (Q_k + 4 Q_{k+1} + Q_{k+2})/6 - R_k is the error of knot k, u_k the unit tangent of
    the reference (:func:`reference_tangents`), and
    f_k = (x_k . u_k)^2 / axial_scale^2 + (x_k x u_k)^2: sliding along the path is
    axial_scale^2 = 25 times cheaper than leaving it sideways.

    Q: (N, 2); reference: (N - 2, 2) points R_k; tangents: (N - 2, 2) or None (computed).
    Returns (J_f, dJ_f/dQ (N, 2)).
    """
    u = reference_tangents(reference) if tangents is None else tangents
    x = (Q[:-2] + 4.0 * Q[1:-1] + Q[2:]) / 6.0 - reference            # (N-2, 2)
    along = x[:, 0] * u[:, 0] + x[:, 1] * u[:, 1]
    across = x[:, 0] * u[:, 1] - x[:, 1] * u[:, 0]
    cost = np.vdot(along, along) / axial_scale ** 2 + np.vdot(across, across)
    gx = (2.0 / axial_scale ** 2) * along[:, None] * u + (2.0 * across)[:, None] * np.stack(
        [u[:, 1], -u[:, 0]], axis=1)
    g = np.zeros_like(Q)
    g[:-2] += gx / 6.0
    g[1:-1] += gx * (4.0 / 6.0)
    g[2:] += gx / 6.0
    return float(cost), g


@dataclass
class CostWeights:
    """The weights and data of one optimisation stage (see :func:`total_cost`)."""

    ts: float
    v_max: float
    a_max: float
    dist0: float
    lambda_smooth: float
    lambda_collision: float
    lambda_feasibility: float
    lambda_fitness: float = 0.0
    pairs: CollisionPairs = field(default_factory=CollisionPairs.empty)
    reference: np.ndarray | None = None
    tangents: np.ndarray | None = None


def total_cost(Q: np.ndarray, w: CostWeights) -> tuple[float, np.ndarray]:
    """f = l_s J_s + l_c J_c + l_d J_d (+ l_f J_f when a reference is set), and df/dQ (N, 2)."""
    f, g = smoothness_cost(Q)
    if w.lambda_smooth != 1.0:
        f, g = w.lambda_smooth * f, w.lambda_smooth * g
    if len(w.pairs) and w.lambda_collision:
        fc, gc = collision_cost(Q, w.pairs, w.dist0)
        f += w.lambda_collision * fc
        g += w.lambda_collision * gc
    if w.lambda_feasibility:
        fd, gd = feasibility_cost(Q, w.ts, w.v_max, w.a_max)
        f += w.lambda_feasibility * fd
        g += w.lambda_feasibility * gd
    if w.reference is not None and w.lambda_fitness:
        ff, gf = fitness_cost(Q, w.reference, w.tangents)
        f += w.lambda_fitness * ff
        g += w.lambda_fitness * gf
    return f, g


# ================================================================ grid helpers
def points_collide(grid: OccupancyGrid, points: np.ndarray) -> np.ndarray:
    """(M, 2) world points -> (M,) bool occupied (off-map counts as occupied)."""
    return grid.is_occupied(points)


def polygon_points(Q: np.ndarray, step: float) -> np.ndarray:
    """(M, 2) points along the control polygon Q (N, 2): each segment cut into the same number
    k = ceil(max segment length / step) of pieces, then Q_{N-1}; M = (N-1) k + 1."""
    d = Q[1:] - Q[:-1]
    k = max(int(np.ceil(np.sqrt(np.einsum("nd,nd->n", d, d).max()) / step)), 1)
    pts = Q[:-1, None, :] + (np.arange(k) / k)[None, :, None] * d[:, None, :]
    return np.concatenate([pts.reshape(-1, 2), Q[-1:]])


def polygon_hits(Q: np.ndarray, grid: OccupancyGrid, step: float) -> np.ndarray:
    """(N-1,) bool: which segments Q_i -> Q_{i+1} of the control polygon touch an obstacle.

    The pieces of :func:`polygon_points` (<= ``step`` < one cell) are checked at once with
    :meth:`OccupancyGrid.segments_hit` (exact for straight pieces).
    """
    return grid.segments_hit(polygon_points(Q, step)).reshape(len(Q) - 1, -1).any(axis=1)


@functools.lru_cache(maxsize=64)
def _span_basis(k: int) -> np.ndarray:
    """(k, 4) basis weights at s = 0, 1/k, ..., (k-1)/k, shared by every span (read-only)."""
    W = basis(np.arange(k) / k)
    W.setflags(write=False)
    return W


def curve_points(Q: np.ndarray, step: float) -> np.ndarray:
    """(M, 2) points along the curve of control points Q (N, 2), at most ``step`` metres apart.

    Every span is sampled at the same k local parameters (plus the curve's end point), with
    k = ceil(max_i |Q_{i+1} - Q_i| / step): a span is no longer than the longest polygon segment
    (its velocity lies in the hull of the V_i), so consecutive points are <= step apart.
    """
    seg = np.sqrt(np.einsum("nd,nd->n", np.diff(Q, axis=0), np.diff(Q, axis=0)).max())
    k = max(int(np.ceil(seg / step)), 1)
    windows = np.lib.stride_tricks.sliding_window_view(Q, 4, axis=0)      # (N-3, 2, 4)
    pts = np.einsum("kc,jdc->jkd", _span_basis(k), windows).reshape(-1, 2)
    end = (Q[-3] + 4.0 * Q[-2] + Q[-1]) / 6.0
    return np.concatenate([pts, end[None]])


def curve_hits(Q: np.ndarray, grid: OccupancyGrid, step: float) -> np.ndarray:
    """(N-1,) bool: polygon segments Q_{j+1} -> Q_{j+2} whose curve span j touches an obstacle.

    The polyline through :func:`curve_points` (pieces <= step, shorter than a cell) is checked
    with :meth:`OccupancyGrid.segments_hit`; the curve deviates from it by less than a
    millimetre at step = 4 cm.
    """
    pts = curve_points(Q, step)
    n_spans = len(Q) - 3
    span_hit = grid.segments_hit(pts).reshape(n_spans, -1).any(axis=1)
    hits = np.zeros(len(Q) - 1, dtype=bool)
    hits[1:n_spans + 1] = span_hit
    return hits


def trajectory_collides(spline: UniformBSpline, grid: OccupancyGrid, step: float) -> bool:
    """True when the curve touches an occupied (or off-map) cell: the polyline through
    :func:`curve_points` (pieces <= ``step`` < one cell) checked with
    :meth:`OccupancyGrid.segments_hit`."""
    return bool(grid.segments_hit(curve_points(spline.control_points, step)).any())


_SQRT2 = math.sqrt(2.0)
_NEIGHBOURS = [(1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0),
               (1, 1, _SQRT2), (1, -1, _SQRT2), (-1, 1, _SQRT2), (-1, -1, _SQRT2)]


def astar(grid: OccupancyGrid, start, goal, margin: float = 2.0, max_expansions: int = 20000
          ) -> np.ndarray | None:
    """8-connected A* on the grid between two world points, inside a window.

    The search is restricted to the bounding box of the two cells grown by ``margin`` metres
    (clipped to the map); diagonal moves may not cut an occupied corner; the heuristic is the
    octile distance. Occupied end cells are allowed (the search starts/ends there) so that a
    path can leave or enter an obstacle the control polygon is stuck in.

    Args:
        start, goal: (2,) world points.
    Returns:
        (M, 2) world positions of the cell centres from start to goal, or None if no path.
    """
    (sx, sy), (gx, gy) = grid.to_cell(start), grid.to_cell(goal)
    ny, nx = grid.shape
    m = int(math.ceil(margin / grid.resolution))
    x0, x1 = max(min(sx, gx) - m, 0), min(max(sx, gx) + m + 1, nx)
    y0, y1 = max(min(sy, gy) - m, 0), min(max(sy, gy) + m + 1, ny)
    if not (x0 <= sx < x1 and y0 <= sy < y1 and x0 <= gx < x1 and y0 <= gy < y1):
        return None                                                  # an end is off the map
    W, H = x1 - x0, y1 - y0
    free = (~grid.occupied[y0:y1, x0:x1]).ravel().tolist()
    s, g = (sy - y0) * W + (sx - x0), (gy - y0) * W + (gx - x0)
    free[s] = free[g] = True
    gxl, gyl = gx - x0, gy - y0

    def h(ix, iy):
        dx, dy = abs(ix - gxl), abs(iy - gyl)
        return (dx + dy) + (_SQRT2 - 2.0) * min(dx, dy)

    cost = {s: 0.0}
    parent = {s: -1}
    closed = bytearray(W * H)
    heap = [(h(sx - x0, sy - y0), 0.0, s)]
    expansions = 0
    while heap:
        _, gc, u = heapq.heappop(heap)
        if closed[u]:
            continue
        if u == g:
            break
        closed[u] = 1
        expansions += 1
        if expansions > max_expansions:
            return None
        uy, ux = divmod(u, W)
        for dx, dy, c in _NEIGHBOURS:
            vx, vy = ux + dx, uy + dy
            if not (0 <= vx < W and 0 <= vy < H):
                continue
            v = vy * W + vx
            if closed[v] or not free[v]:
                continue
            if dx and dy and not (free[uy * W + vx] and free[vy * W + ux]):
                continue                                             # no corner cutting
            ng = gc + c
            if ng < cost.get(v, math.inf):
                cost[v] = ng
                parent[v] = u
                heapq.heappush(heap, (ng + 1.0001 * h(vx, vy), ng, v))
    else:
        return None
    path = [g]
    while parent[path[-1]] != -1:
        path.append(parent[path[-1]])
    cells = np.array(path[::-1])
    iy, ix = np.divmod(cells, W)
    return grid.to_world(np.stack([ix + x0, iy + y0], axis=1))


# ================================================================ {p, v} pairs
def colliding_runs(Q: np.ndarray, grid: OccupancyGrid, step: float) -> list[tuple[int, int]]:
    """Runs of the control polygon through obstacles, as (in_id, out_id) control-point indices.

    A run is a maximal chain of colliding segments; ``in_id`` is moved back and ``out_id``
    forward over occupied control points, so that Q_in and Q_out are free where possible.
    Besides the polygon itself, the curve is checked too (it lies inside the polygon's convex
    hull and can clip an obstacle the polygon misses): a colliding curve point in span j marks
    the segment Q_{j+1} -> Q_{j+2} of its two dominant control points.
    """
    poly, crv = polygon_points(Q, step), curve_points(Q, step)
    hit = grid.segments_hit(np.concatenate([poly, crv]))         # one call for both polylines
    hits = hit[:len(poly) - 1].reshape(len(Q) - 1, -1).any(axis=1)
    n_spans = len(Q) - 3
    hits[1:n_spans + 1] |= hit[len(poly):].reshape(n_spans, -1).any(axis=1)   # see curve_hits
    if not hits.any():
        return []
    occ = grid.is_occupied(Q)
    runs = []
    i, N = 0, len(Q)
    while i < len(hits):
        if not hits[i]:
            i += 1
            continue
        j = i
        while j + 1 < len(hits) and hits[j + 1]:
            j += 1
        a, b = i, j + 1
        while a > 0 and occ[a]:
            a -= 1
        while b < N - 1 and occ[b]:
            b += 1
        if runs and a <= runs[-1][1]:                                # overlapping: merge
            runs[-1] = (runs[-1][0], b)
        else:
            runs.append((a, b))
        i = j + 1
    return runs


def _surface_point(Qj: np.ndarray, inter: np.ndarray, length: float, grid: OccupancyGrid
                   ) -> np.ndarray:
    """Walk from ``inter`` toward Qj in grid-resolution steps; return the last free point
    before the first occupied one (the obstacle surface), or Qj if none is occupied."""
    res = grid.resolution
    a = np.arange(length, 0.0, -res)                                  # from inter toward Qj
    occ = grid.is_occupied(Qj + (a / length)[:, None] * (inter - Qj))
    first = np.nonzero(occ)[0]
    if len(first) == 0:
        return Qj.copy()
    return Qj + (min(a[first[0]] + res, length) / length) * (inter - Qj)


def pair_for_point(Qj: np.ndarray, tangent: np.ndarray, path: np.ndarray, grid: OccupancyGrid
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """EGO's {p, v} for one control point from an A* path around the obstacle.

    The line through Qj normal to ``tangent`` cuts the polyline ``path`` (M, 2); for an
    intersection, v = unit(intersection - Qj) and p = the last free point walking from the
    intersection toward Qj in grid-resolution steps (the obstacle surface), or Qj itself when
    no occupied cell lies in between. When the line cuts the path more than once we take the
    intersection whose surface point is nearest to Qj (the least push; then the nearest
    intersection) — EGO takes the first along the path, which can lie across the obstacle.
    Returns (p, v), or None if there is no intersection (or Qj lies on the path).
    """
    s = (path - Qj) @ tangent                                         # signed, along tangent
    k = np.nonzero((s[:-1] == 0) | (s[:-1] * s[1:] < 0))[0]
    if len(k) == 0:
        return None
    same = s[k] == s[k + 1]
    frac = np.where(same, 0.0, s[k] / np.where(same, 1.0, s[k] - s[k + 1]))
    hits = path[k] + frac[:, None] * (path[k + 1] - path[k])
    dist = np.linalg.norm(hits - Qj, axis=1)
    best = None
    for i in np.argsort(dist):
        if dist[i] < 0.5 * grid.resolution:                          # Qj is on the path itself
            continue
        p = _surface_point(Qj, hits[i], dist[i], grid)
        key = (round(float(np.linalg.norm(p - Qj)), 6), dist[i])
        if best is None or key < best[0]:
            best = (key, p, (hits[i] - Qj) / dist[i])
    return None if best is None else (best[1], best[2])


def _clip_point(Q: np.ndarray, i: int, grid: OccupancyGrid, step: float) -> np.ndarray | None:
    """The midpoint of a colliding piece nearest to the centroid of the colliding pieces of
    polygon segment Q_i -> Q_{i+1} and of the nearby curve spans; None if none."""
    n = int(np.ceil(np.linalg.norm(Q[i + 1] - Q[i]) / step)) + 1
    pts = [Q[i] + np.linspace(0.0, 1.0, n)[:, None] * (Q[i + 1] - Q[i])]
    lo, hi = max(i - 3, 0), min(i + 4, len(Q))
    if hi - lo >= 4:
        pts.append(curve_points(Q[lo:hi], step))
    hit = np.concatenate([grid.segments_hit(p) for p in pts])
    mids = np.concatenate([0.5 * (p[1:] + p[:-1]) for p in pts])
    occ = mids[hit]                                              # the test colliding_runs uses
    if len(occ) == 0:
        return None
    return occ[np.argmin(np.linalg.norm(occ - occ.mean(axis=0), axis=1))]


def _clip_pair(c: np.ndarray, grid: OccupancyGrid, radius: float = 0.3
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """{p, v} for a point c where a curve only clips an obstacle: v points from the centroid of
    the occupied cells within ``radius`` to c (out of the obstacle), p is the first free point
    from c along v (at least half a cell out). None when c is not near an edge."""
    res = grid.resolution
    k = np.arange(-int(radius / res), int(radius / res) + 1) * res
    offsets = np.stack(np.meshgrid(k, k), axis=-1).reshape(-1, 2)
    offsets = offsets[np.linalg.norm(offsets, axis=1) <= radius + 1e-9]
    occ = grid.is_occupied(c + offsets)
    if occ.all() or not occ.any():
        return None
    n = -offsets[occ].mean(axis=0)
    if np.linalg.norm(n) < 1e-9:
        return None
    v = n / np.linalg.norm(n)
    a = np.arange(1, int(2 * radius / (0.5 * res)) + 2) * (0.5 * res)
    out = ~grid.is_occupied(c + a[:, None] * v)
    if not out.any():
        return None
    return c + a[np.argmax(out)] * v, v


def make_pairs(Q: np.ndarray, grid: OccupancyGrid, runs: list[tuple[int, int]],
               free: tuple[int, int], pairs: CollisionPairs, config: PlannerConfig
               ) -> tuple[CollisionPairs, int]:
    """New {p, v} pairs for the colliding runs (EGO's construction and rebound rule).

    A control point gets a new pair only if it is not already held by an existing pair of the
    same obstacle, i.e. if (Q_j - p) . v >= resolution for all its existing pairs.

    Args:
        Q: (N, 2) control points; runs: from :func:`colliding_runs`;
        free: [lo, hi) indices of the optimised control points; pairs: the existing pairs.
    Returns:
        (new pairs, number of runs for which no pair could be made).
    """
    lo, hi = free
    idx, ps, vs = [], [], []
    n_failed = 0
    for a, b in runs:
        ids = [j for j in range(a + 1, b) if lo <= j < hi]
        clip = None
        if not ids:
            # one segment clips an obstacle between two free control points (ours; EGO has
            # no pair for it): both end points get the pair of the clipped point, whose
            # direction comes from the local obstacle shape (too shallow for A* cells)
            ids = [j for j in (a, b) if lo <= j < hi]
            clip = _clip_point(Q, a, grid, config.collision_step)
            if clip is None or not ids:
                n_failed += 1
                continue
        held = []
        for j in ids:
            mine = pairs.index == j
            held.append(mine.any() and bool(np.all(
                np.einsum("md,md->m", Q[j] - pairs.p[mine], pairs.v[mine]) < grid.resolution)))
        ids = [j for j, h in zip(ids, held) if not h]
        if not ids:
            continue
        if clip is not None:
            pv = _clip_pair(clip, grid)
            if pv is None:
                n_failed += 1
                continue
            for j in ids:
                idx.append(j)
                ps.append(pv[0])
                vs.append(pv[1])
            continue
        path = astar(grid, Q[a], Q[b], config.astar_margin, config.astar_max_expansions)
        if path is None:
            path = astar(grid, Q[a], Q[b], 2.5 * config.astar_margin, config.astar_max_expansions)
        if path is None or len(path) < 2:
            n_failed += 1
            continue
        found = {}
        for j in ids:
            tangent = Q[min(j + 1, len(Q) - 1)] - Q[max(j - 1, 0)]
            pv = pair_for_point(Q[j], tangent, path, grid)
            if pv is not None:
                found[j] = pv
        if not found:
            n_failed += 1
            continue
        for j in ids:                        # a point without an intersection copies a neighbour
            if j not in found:
                nearest = min(found, key=lambda k: abs(k - j))
                p, v = found[nearest]
                found[j] = (p + (Q[j] - Q[nearest]) - ((Q[j] - Q[nearest]) @ v) * v, v)
        for j, (p, v) in found.items():
            idx.append(j)
            ps.append(p)
            vs.append(v)
    if not idx:
        return CollisionPairs.empty(), n_failed
    return CollisionPairs(np.array(idx), np.array(ps), np.array(vs)), n_failed


# ================================================================ initial path
def _disc_offsets(radius: float, spacing: float) -> np.ndarray:
    """(D, 2) the centre and points on circles of radius radius/3, 2radius/3, radius, about
    ``spacing`` apart: enough to find grid obstacles (>= one cell) within ``radius``."""
    pts = [np.zeros((1, 2))]
    for r in radius * np.array([1 / 3, 2 / 3, 1.0]):
        n = max(int(np.ceil(2 * np.pi * r / spacing)), 4)
        ang = np.arange(n) * 2 * np.pi / n
        pts.append(r * np.stack([np.cos(ang), np.sin(ang)], axis=1))
    return np.concatenate(pts)


def local_target(start: np.ndarray, goal: np.ndarray, grid: OccupancyGrid, horizon: float,
                 clearance: float = 0.0, search: float = 2.0) -> tuple[np.ndarray, bool]:
    """The local target: the goal if within ``horizon``, else a point on the line to the goal.

    That point is the one nearest to ``horizon`` metres from start (within +-``search``) with no
    obstacle within ``clearance`` — the last three control points are fixed there, so it should
    not hug an obstacle; failing that, the first free point from the horizon toward the goal.
    Returns ((2,) target, True when the target is the goal).
    """
    d = goal - start
    dist = float(np.linalg.norm(d))
    if dist <= horizon:
        return goal.copy(), True
    u = d / dist
    res = grid.resolution
    s = np.arange(max(horizon - search, res), min(horizon + search, dist), res / 2)
    s = s[np.argsort(np.abs(s - horizon), kind="stable")]
    centres = start + s[:, None] * u
    if clearance > 0:
        disc = _disc_offsets(clearance, res)
        clear = ~grid.is_occupied(centres[:, None, :] + disc[None]).any(axis=1)
    else:
        clear = ~grid.is_occupied(centres)
    if clear.any():
        return centres[np.argmax(clear)], False
    s = np.arange(horizon, dist, res / 2)
    free = ~grid.is_occupied(start + s[:, None] * u)
    if not free.any():
        return goal.copy(), True
    return start + s[np.argmax(free)] * u, False


def time_polyline(path: np.ndarray, ts: float, v0: float, v_ref: float, a_ref: float,
                  v_end: float) -> np.ndarray:
    """Sample a polyline every ts seconds along a trapezoidal speed profile.

    The speed starts at v0, moves toward v_ref at a_ref, and brakes at a_ref to v_end at the
    end (the classic forward/backward pass over arc length). Args: path (L, 2).
    Returns (K, 2) points at times 0, ts, ..., K >= 2, the last one the end of the path.
    """
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s_path = np.concatenate([[0.0], np.cumsum(seg)])
    S = s_path[-1]
    if S < 1e-9:
        return np.stack([path[0], path[-1]])
    s = np.linspace(0.0, S, max(int(S / 0.02), 20) + 1)
    if v0 <= v_ref:
        fwd = np.minimum(np.sqrt(v0 ** 2 + 2 * a_ref * s), v_ref)
    else:
        fwd = np.maximum(np.sqrt(np.maximum(v0 ** 2 - 2 * a_ref * s, 0.0)), v_ref)
    speed = np.minimum(fwd, np.sqrt(v_end ** 2 + 2 * a_ref * (S - s)))
    speed = np.maximum(speed, 1e-3)
    t = np.concatenate([[0.0], np.cumsum(np.diff(s) / (0.5 * (speed[1:] + speed[:-1])))])
    K = int(np.ceil(t[-1] / ts)) + 1
    s_k = np.interp(np.arange(K) * ts, t, s)
    return np.stack([np.interp(s_k, s_path, path[:, 0]), np.interp(s_k, s_path, path[:, 1])], 1)


def _closest_time(spline: UniformBSpline, p: np.ndarray) -> tuple[float, float]:
    """(t, distance) of the point of ``spline`` closest to p (dense sampling)."""
    n = max(50, int(spline.duration / 0.02))
    t, pts = spline.sample(n)
    d = np.linalg.norm(pts - p, axis=1)
    i = int(np.argmin(d))
    return float(t[i]), float(d[i])


def reference_path(state: PlanState, target: np.ndarray, previous: PlanResult | None,
                   t_previous: float | None, config: PlannerConfig) -> np.ndarray:
    """(L, 2) reference polyline from the state's position to the local target.

    Straight, or (receding horizon, EGO's replan) the rest of the previous trajectory after
    ``t_previous`` (default: the time of its point closest to the rover) followed by a straight
    line from its end to the new target.
    """
    p = state.p
    if previous is not None and previous.status == "ok":
        spline = previous.trajectory
        t_prev, offset = _closest_time(spline, p)
        if t_previous is not None:
            t_prev = float(np.clip(t_previous, 0.0, spline.duration))
            offset = float(np.linalg.norm(spline.position(t_prev) - p))
        if offset <= config.previous_max_offset and t_prev < spline.duration - 1e-9:
            n = max(int((spline.duration - t_prev) / 0.05), 2) + 1
            rest = spline.position(np.linspace(t_prev, spline.duration, n))
            pts = [p[None], rest[1:]]
            if np.linalg.norm(rest[-1] - target) > 1e-6:
                pts.append(target[None])
            return np.concatenate(pts)
    return np.stack([p, target])


def initial_spline(state: PlanState, target: np.ndarray, v_end: np.ndarray, path: np.ndarray,
                   ts: float, v_max: float, a_max: float, config: PlannerConfig,
                   fix_end: bool = True) -> UniformBSpline:
    """Fit the timed reference path; the first (and if fix_end the last) three control points
    are pinned to the boundary states."""
    v_ref = config.ctrl_pt_spacing / ts
    a_ref = a_max / config.ts_factor
    pts = time_polyline(path, ts, float(np.linalg.norm(state.v)), v_ref, a_ref,
                        float(np.linalg.norm(v_end)))
    if len(pts) < 5:                                   # at least one free control point (N >= 7)
        t = np.linspace(0.0, 1.0, 5)[:, None]
        pts = pts[0] + t * (pts[-1] - pts[0])
    spline = fit_bspline(pts, ts, state.v, state.a, v_end, np.zeros(2))
    return _with_boundary(spline.control_points, ts, state, target, v_end, fix_end)


def _with_boundary(Q: np.ndarray, ts: float, state: PlanState, target: np.ndarray,
                   v_end: np.ndarray, fix_end: bool = True) -> UniformBSpline:
    """Pin the first three control points to the start state (and, if fix_end, the last three
    to the target at velocity v_end, zero acceleration) exactly."""
    Q = Q.copy()
    Q[:3] = boundary_control_points(state.p, state.v, state.a, ts)
    if fix_end:
        Q[-3:] = boundary_control_points(target, v_end, np.zeros(2), ts)
    return UniformBSpline(Q, ts)


def emergency_stop(state: PlanState, a_max: float, ts: float = 0.1) -> UniformBSpline:
    """Brake at a_max along the current heading (direction of v) to a stop, then hold.

    Returns a spline starting at (p, v) with acceleration -a_max * v/|v|, ending at rest.
    """
    speed = float(np.linalg.norm(state.v))
    if speed < 1e-6:
        return UniformBSpline(np.repeat(state.p[None], 5, axis=0), ts)
    u = state.v / speed
    T = speed / a_max
    t = np.arange(int(np.ceil(T / ts)) + 3) * ts
    tb = np.minimum(t, T)
    pts = state.p + (speed * tb - 0.5 * a_max * tb ** 2)[:, None] * u
    spline = fit_bspline(pts, ts, state.v, -a_max * u)
    Q = spline.control_points
    Q[:3] = boundary_control_points(state.p, state.v, -a_max * u, ts)
    Q[-3:] = pts[-1]
    return UniformBSpline(Q, ts)


# ================================================================ optimisation
class LbfgsResult(NamedTuple):
    """x: the final point; f: its value; iterations / evaluations: counts; converged: bool."""

    x: np.ndarray
    f: float
    iterations: int
    evaluations: int
    converged: bool


def two_loop_direction(g: np.ndarray, S: list, Y: list, H0: np.ndarray) -> np.ndarray:
    """H g by L-BFGS's two-loop recursion (Nocedal & Wright, Algorithm 7.4); the reference.

    g: (n,); S, Y: lists of the m most recent (n,) pairs s_k, y_k, oldest first;
    H0: (n, n) initial inverse Hessian. Returns (n,).
    """
    q = g.copy()
    alphas = []
    for s, y in zip(reversed(S), reversed(Y)):
        a = (s @ q) / (y @ s)
        alphas.append(a)
        q -= a * y
    r = H0 @ q
    for s, y, a in zip(S, Y, reversed(alphas)):
        r += (a - (y @ r) / (y @ s)) * s
    return r


def compact_direction(g: np.ndarray, S: list, Y: list, H0: np.ndarray) -> np.ndarray:
    """H g by the compact representation of the L-BFGS matrix; same result as the two-loop.

    Byrd, Nocedal & Schnabel (1994), Eq. 3.1, with S = [s_k] and Y = [y_k] as (n, m)
    matrices, R = triu(S^T Y) and D = diag(S^T Y):
        H = H0 + [S, H0 Y] [[R^-T (D + Y^T H0 Y) R^-1, -R^-T], [-R^-1, 0]] [S^T; Y^T H0].
    About fifteen array operations whatever m, instead of the two-loop's 4 m.
    """
    if not S:
        return H0 @ g
    Sm, Ym = np.array(S).T, np.array(Y).T                       # (n, m)
    SY = Sm.T @ Ym
    R = np.triu(SY)
    H0Y = H0 @ Ym
    Ria = solve_triangular(R, Sm.T @ g, check_finite=False)    # R^-1 S^T g
    inner = (np.diag(np.diag(SY)) + Ym.T @ H0Y) @ Ria - H0Y.T @ g
    top = solve_triangular(R, inner, trans="T", check_finite=False)
    return H0 @ g + Sm @ top - H0Y @ Ria


def auto_direction(g: np.ndarray, S: list, Y: list, H0: np.ndarray) -> np.ndarray:
    """H g by whichever of the two equivalent forms is cheaper here: the two-loop recursion
    for fewer than 8 pairs, the compact representation from 8 on (measured on this code)."""
    return (two_loop_direction if len(S) < 8 else compact_direction)(g, S, Y, H0)


def lbfgs(fun, x0: np.ndarray, memory: int = 16, max_iterations: int = 200,
          g_eps: float = 1e-2, c1: float = 1e-4, max_backtracks: int = 30,
          preconditioner: np.ndarray | None = None, past: int = 0, delta: float = 0.0,
          direction=auto_direction) -> LbfgsResult:
    """Minimise ``fun(x) -> (f, g)`` with limited-memory BFGS and a backtracking line search.

    Direction: d = -H g with the L-BFGS matrix H of the last ``memory`` pairs
    (s_k = x_{k+1} - x_k, y_k = g_{k+1} - g_k; pairs with s.y <= 0 are skipped), built on
    H0 = gamma P, gamma = s.y / y.P y for the newest pair (P = I without a preconditioner;
    the very first step uses P, or I / |g|). Step: start at 1 and shrink by quadratic
    interpolation (to 10-50 %) until the Armijo condition f(x + a d) <= f(x) + c1 a g.d holds.
    Stop, like EGO-Planner's liblbfgs, when ||g|| <= g_eps * max(1, ||x||), or (liblbfgs's
    ``past`` / ``delta`` test, if past > 0) when f decreased by less than delta * |f| over the
    last ``past`` iterations.

    (Our own L-BFGS instead of SciPy's L-BFGS-B: for the 20-80 variables here SciPy's
    per-iteration overhead was 10-100x the cost evaluation on this machine.)

    Args:
        fun: x (n,) -> (f float, g (n,)).
        x0: (n,) starting point.
        preconditioner: optional (n, n) symmetric positive definite P ~ (Hessian)^-1.
        direction: how H g is computed (:func:`auto_direction`, :func:`two_loop_direction`
            or :func:`compact_direction`; all give the same result).
    """
    x = np.array(x0, dtype=float)
    n = len(x)
    P = np.eye(n) if preconditioner is None else preconditioner
    f, g = fun(x)
    evaluations = 1
    S, Y = [], []
    f_hist = [f]
    for it in range(max_iterations):
        g_norm = math.sqrt(g @ g)
        if g_norm <= g_eps * max(1.0, math.sqrt(x @ x)):
            return LbfgsResult(x, f, it, evaluations, True)
        if past and len(f_hist) > past and f_hist[-past - 1] - f <= delta * abs(f):
            return LbfgsResult(x, f, it, evaluations, True)
        if S:
            gamma = (S[-1] @ Y[-1]) / (Y[-1] @ P @ Y[-1])
        else:
            gamma = 1.0 if preconditioner is not None else 1.0 / max(g_norm, 1.0)
        d = -direction(g, S, Y, gamma * P)
        slope = g @ d
        if slope >= 0:                                        # not a descent direction: reset
            S, Y = [], []
            d = -g / max(g_norm, 1.0)
            slope = g @ d
        step = 1.0
        for _ in range(max_backtracks):
            x_new = x + step * d
            f_new, g_new = fun(x_new)
            evaluations += 1
            if f_new <= f + c1 * step * slope:
                break
            # minimiser of the quadratic through f, slope and f_new, kept in [0.1, 0.5] step
            denom = 2.0 * (f_new - f - slope * step)
            trial = -slope * step * step / denom if denom > 0 else 0.5 * step
            step = min(max(trial, 0.1 * step), 0.5 * step)
        else:
            return LbfgsResult(x, f, it, evaluations, False)  # line search failed
        s, y = x_new - x, g_new - g
        if s @ y > 1e-12:
            S.append(s)
            Y.append(y)
            if len(S) > memory:
                del S[0], Y[0]
        x, f, g = x_new, f_new, g_new
        f_hist.append(f)
    return LbfgsResult(x, f, max_iterations, evaluations, False)


@functools.lru_cache(maxsize=256)
def _free_grams(N: int, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(D1_f^T D1_f, D2_f^T D2_f, D3_f^T D3_f): Gram matrices (m, m) of the free columns of the
    first-, second- and third-difference matrices of N points (read-only, cached)."""
    out = []
    for order in (1, 2, 3):
        D = np.diff(np.eye(N), n=order, axis=0)[:, lo:hi]
        G = D.T @ D
        G.setflags(write=False)
        out.append(G)
    return tuple(out)


def cost_preconditioner(N: int, free: tuple[int, int], w: CostWeights,
                        ridge: float = 1e-3) -> np.ndarray:
    """(m, m) approximate inverse Hessian of the cost over the free control points.

    The smoothness term's Hessian per coordinate is 2 l_s D3_f^T D3_f (D3_f: the free columns of
    the third-difference matrix). The feasibility term is a hinge, so its Hessian depends on
    which limits are active; we add it as if all were (2 l_d / ts^4 (D1_f^T D1_f + D2_f^T D2_f)),
    which keeps the first steps from overshooting the limits; plus ``ridge`` times the mean
    diagonal. L-BFGS starts from (a multiple of) this matrix and corrects it from its updates.
    """
    G1, G2, G3 = _free_grams(N, *free)
    H = 2.0 * w.lambda_smooth * G3
    if w.lambda_feasibility:
        H = H + 2.0 * w.lambda_feasibility / w.ts ** 4 * (G1 + G2)
    H = H + ridge * max(np.mean(np.diag(H)), 1e-12) * np.eye(len(H))
    return np.linalg.inv(H)


def optimise(Q: np.ndarray, free: tuple[int, int], weights: CostWeights, g_eps: float,
             config: PlannerConfig) -> tuple[np.ndarray, LbfgsResult]:
    """Minimise total_cost over Q[lo:hi] with :func:`lbfgs`; the other control points stay fixed.

    The variables are the free control points relative to Q_1 (near the start), so that the
    stopping test ||g|| <= g_eps max(1, ||x||) does not depend on where the map's origin is.
    Q: (N, 2). Returns (optimised (N, 2), the solver's result).
    """
    lo, hi = free
    Q = Q.copy()
    origin = Q[1].copy()

    def fun(x):
        Q[lo:hi] = x.reshape(-1, 2) + origin
        f, g = total_cost(Q, weights)
        return f, g[lo:hi].ravel()

    P = None
    if config.precondition:         # the same matrix for x and y: kron with I_2 (x is [x0, y0, ..])
        P = np.kron(cost_preconditioner(len(Q), free, weights), np.eye(2))
    res = lbfgs(fun, (Q[lo:hi] - origin).ravel(), config.lbfgs_memory, config.max_iterations,
                g_eps, preconditioner=P, past=config.lbfgs_past, delta=config.lbfgs_delta)
    Q[lo:hi] = res.x.reshape(-1, 2) + origin
    return Q, res


def free_peaks(Q: np.ndarray, ts: float, free: tuple[int, int] | None = None
               ) -> tuple[float, float]:
    """(peak |V_i|, peak |A_i|) over the derivative control points that involve a free point.

    With free = [lo, hi) (default [3, N-3]: both ends fixed) these are V_i for
    i in [lo-1, hi-1] and A_i for i in [lo-2, hi-1]; the others are fixed by the boundary
    states (a rover already faster than a new v_max cannot be slower at t = 0). Q: (N, 2).
    """
    N = len(Q)
    lo, hi = free if free is not None else (3, N - 3)
    V = np.diff(Q, axis=0)[max(lo - 1, 0):hi] / ts
    A = np.diff(Q, n=2, axis=0)[max(lo - 2, 0):hi] / ts ** 2
    v = float(np.sqrt(np.einsum("md,md->m", V, V).max())) if len(V) else 0.0
    a = float(np.sqrt(np.einsum("md,md->m", A, A).max())) if len(A) else 0.0
    return v, a


def _within_limits(Q, ts, v_max, a_max, tol, free=None) -> bool:
    v, a = free_peaks(Q, ts, free)
    return v <= (1.0 + tol) * v_max and a <= (1.0 + tol) * a_max


def _free_ratio(Q: np.ndarray, ts: float, v_max: float, a_max: float, free=None) -> float:
    """EGO's reallocation ratio max(v_peak / v_max, sqrt(a_peak / a_max)) over free_peaks."""
    v, a = free_peaks(Q, ts, free)
    return max(v / v_max, math.sqrt(a / a_max))


def _stop_result(state, a_max, status, reason, t0, **kw) -> PlanResult:
    return PlanResult(emergency_stop(state, a_max), status, reason,
                      time_s=time.perf_counter() - t0, **kw)


def replan(state: PlanState, goal, grid: OccupancyGrid, v_max: float, a_max: float,
           previous: PlanResult | None = None, config: PlannerConfig | None = None,
           t_previous: float | None = None) -> PlanResult:
    """Plan a trajectory from ``state`` toward ``goal`` (one receding-horizon step).

    Args:
        state: the rover's current position, velocity and acceleration.
        goal: (2,) world position of the final goal.
        grid: the known occupancy grid, already inflated by the rover's radius.
        v_max, a_max: speed (m/s) and acceleration (m/s^2) limits (Euclidean norms).
        previous: the last PlanResult; if it was "ok" and the rover is within
            ``config.previous_max_offset`` of it, its remainder seeds the new initial path.
        config: planner parameters (EGO defaults).
        t_previous: the time along ``previous.trajectory`` of the current state; by default
            the time of its point closest to ``state.p``.
    Returns:
        a PlanResult (see its docstring for the meaning of each status).
    """
    t0 = time.perf_counter()
    config = config or PlannerConfig()
    if not isinstance(state, PlanState):
        state = PlanState(*state)
    goal = np.asarray(goal, dtype=float).reshape(2)
    if not (np.isfinite(v_max) and v_max > 0 and np.isfinite(a_max) and a_max > 0):
        raise ValueError(f"v_max and a_max must be positive; got {v_max}, {a_max}")
    if not np.all(np.isfinite(goal)):
        raise ValueError(f"goal must be finite; got {goal}")
    if not 0 < config.collision_step < grid.resolution:
        raise ValueError("config.collision_step must be positive and below the grid resolution")
    if grid.is_occupied(state.p):
        return _stop_result(state, a_max, "infeasible", "start_in_obstacle", t0)
    if grid.is_occupied(goal):
        return _stop_result(state, a_max, "infeasible", "goal_in_obstacle", t0)

    ts = config.ctrl_pt_spacing / v_max * config.ts_factor
    target, is_goal = local_target(state.p, goal, grid, config.horizon, config.dist0)
    if is_goal:
        v_end = np.zeros(2)
    else:
        u = goal - target
        v_end = u / np.linalg.norm(u) * config.ctrl_pt_spacing / ts
    if np.linalg.norm(target - state.p) < 0.5 * grid.resolution and np.linalg.norm(state.v) < 1e-3:
        hold = UniformBSpline(np.repeat(state.p[None], 7, axis=0), ts)
        return PlanResult(hold, "ok", "at_goal", time_s=time.perf_counter() - t0,
                          local_target=target)

    stats = dict(iterations=0, evaluations=0, rebounds=0, reallocations=0)
    history = []
    try:
        # EGO's initial path; if that fails, (ours: EGO has no fallback) the A* path
        for attempt in ("initial", "astar")[:1 + config.astar_fallback]:
            if attempt == "initial":
                path = reference_path(state, target, previous, t_previous, config)
            else:
                path = astar_reference(state.p, target, grid, config)
                if path is None:
                    break
            spline = initial_spline(state, target, v_end, path, ts, v_max, a_max, config,
                                    fix_end=is_goal)
            Q = spline.control_points
            # both ends fixed at the goal; toward an intermediate local target the end is
            # free (ours): a fixed end velocity just behind an obstacle would force a hook
            free = (3, len(Q) - 3) if is_goal else (3, len(Q))
            if config.record_history:
                history.append((attempt, Q.copy()))
            weights = CostWeights(ts, v_max, a_max, config.dist0, config.lambda_smooth,
                                  config.lambda_collision, config.lambda_feasibility,
                                  config.lambda_fitness)
            Q, clear = rebound_stage(Q, free, weights, grid, config, config.g_eps, stats,
                                     history, "rebound")
            if clear:
                break
        if not clear:
            return _stop_result(state, a_max, "failed", "collision", t0, local_target=target,
                                pairs=weights.pairs, history=history, **stats)
        Q = reallocation_stage(Q, free, weights, grid, state, target, v_end, config, stats,
                               history)
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as err:
        return _stop_result(state, a_max, "failed", f"numerical_error: {err}", t0,
                            local_target=target, **stats)

    within = _within_limits(Q, weights.ts, v_max, a_max, config.feasibility_tol, free)
    return PlanResult(UniformBSpline(Q, weights.ts), "ok" if within else "infeasible",
                      "ok" if within else "limits_exceeded", time_s=time.perf_counter() - t0,
                      local_target=target, pairs=weights.pairs, history=history, **stats)


def rebound_stage(Q: np.ndarray, free: tuple[int, int], weights: CostWeights,
                  grid: OccupancyGrid, config: PlannerConfig, g_eps: float, stats: dict,
                  history: list, label: str) -> tuple[np.ndarray, bool]:
    """Optimise, re-check the curve, add {p, v} pairs for new collisions, repeat (EGO rebound).

    Round 0 optimises from Q (with pairs for its collisions, if any). Each later round happens
    only if the curve still collides: new pairs are added (EGO's rule, :func:`make_pairs`), or,
    if none can be made, lambda_collision grows by ``config.lambda_collision_growth``.
    ``weights.pairs`` and ``weights.lambda_collision`` are updated in place; ``stats`` and
    ``history`` too.

    Returns ((N, 2) control points, True if the curve is collision-free).
    """
    runs = colliding_runs(Q, grid, config.collision_step)
    for rnd in range(config.max_rebounds + 1):
        if rnd > 0:
            if not runs:
                return Q, True
            stats["rebounds"] += 1
        new, _ = make_pairs(Q, grid, runs, free, weights.pairs, config)
        if rnd > 0 and len(new) == 0:
            weights.lambda_collision *= config.lambda_collision_growth
        weights.pairs = weights.pairs.extend(new)
        Q, res = optimise(Q, free, weights, g_eps, config)
        stats["iterations"] += res.iterations
        stats["evaluations"] += res.evaluations
        if config.record_history:
            history.append((f"{label} {rnd}", Q.copy()))
        runs = colliding_runs(Q, grid, config.collision_step)
    return Q, not runs


def reallocation_stage(Q: np.ndarray, free: tuple[int, int], weights: CostWeights,
                       grid: OccupancyGrid, state: PlanState, target: np.ndarray,
                       v_end: np.ndarray, config: PlannerConfig, stats: dict, history: list
                       ) -> np.ndarray:
    """Time reallocation + refine (EGO Sec. IV) until the limits hold, at most a few rounds.

    Each round stretches time by ratio = max(v_peak / v_max, sqrt(a_peak / a_max)). If simply
    using ts * ratio (same control points, boundary points re-pinned to the start state) is
    collision-free and within the limits, that is the result (ours: it keeps the optimised
    path exactly). Otherwise, as EGO, it refits the
    old knot points with the new ts and the boundary states, and refines with smoothness,
    fitness (to the old knots), feasibility and collision (the existing pairs, then rebound).
    The squared-hinge penalty balances smoothness slightly above a limit, so each round also
    doubles lambda_d (as EGO doubles lambda_c for collisions). A refined curve that collides is
    discarded: the last collision-free one is kept (and ``weights.ts`` restored).

    Returns the (N, 2) control points; ``weights.ts`` is their knot span.
    """
    w = weights
    for _ in range(config.max_reallocations):
        if _within_limits(Q, w.ts, w.v_max, w.a_max, config.feasibility_tol, free):
            break
        stats["reallocations"] += 1
        ratio = _free_ratio(Q, w.ts, w.v_max, w.a_max, free)
        fix_end = free[1] < len(Q)
        # first the cheap way (ours): the same control points with ts * ratio are the same
        # path exactly ratio times slower; only the pinned boundary points change with ts
        Q_slow = _with_boundary(Q, w.ts * ratio, state, target, v_end, fix_end).control_points
        if _within_limits(Q_slow, w.ts * ratio, w.v_max, w.a_max, config.feasibility_tol,
                          free) and not colliding_runs(Q_slow, grid, config.collision_step):
            w.ts *= ratio
            Q = Q_slow
            if config.record_history:
                history.append(("lengthen", Q.copy()))
            break
        old = UniformBSpline(Q, w.ts)
        v1, a1 = (v_end, np.zeros(2)) if fix_end else (
            old.velocity(old.duration) / ratio, old.acceleration(old.duration) / ratio ** 2)
        ts_old, lambda_d_old = w.ts, w.lambda_feasibility
        reference = UniformBSpline(Q, w.ts).knot_positions()
        w.ts, w.lambda_feasibility = w.ts * ratio, 2.0 * w.lambda_feasibility
        refit = fit_bspline(reference, w.ts, state.v, state.a, v1, a1)
        Q_new = _with_boundary(refit.control_points, w.ts, state, target, v_end,
                               fix_end).control_points
        w.reference, w.tangents = reference, reference_tangents(reference)
        Q_new, clear = rebound_stage(Q_new, free, w, grid, config, config.refine_g_eps, stats,
                                     history, "refine")
        w.reference = w.tangents = None
        if not clear:
            w.ts, w.lambda_feasibility = ts_old, lambda_d_old
            break
        Q = Q_new
    return Q


def astar_reference(start: np.ndarray, target: np.ndarray, grid: OccupancyGrid,
                    config: PlannerConfig) -> np.ndarray | None:
    """(L, 2) fallback reference path: A* from start to target, shortened by line of sight.

    Greedy shortcut: from each kept point jump to the farthest later A* point whose straight
    segment is free. Used when the straight / previous initial path could not be made
    collision-free. Returns None if A* finds no path.
    """
    path = astar(grid, start, target, 1.5 * config.astar_margin, 5 * config.astar_max_expansions)
    if path is None:
        return None
    path[0], path[-1] = start, target
    keep, i = [0], 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and polygon_hits(path[[i, j]], grid, config.collision_step)[0]:
            j -= 1
        keep.append(j)
        i = j
    return path[keep]


def sample_start_goal(rng: np.random.Generator, grid: OccupancyGrid,
                      distance: tuple[float, float] = (5.0, 7.0), margin: float = 1.0,
                      max_tries: int = 10_000) -> tuple[np.ndarray, np.ndarray]:
    """A random planning problem on a grid: free start and goal ``distance`` metres apart.

    The start is uniform on the map (``margin`` metres from the edge), the goal at a uniform
    distance in ``distance`` and a uniform direction; both must be free cells of ``grid``.
    Returns (start (2,), goal (2,)).
    """
    x_min, x_max, y_min, y_max = grid.extent
    lo, hi = np.array([x_min + margin, y_min + margin]), np.array([x_max - margin, y_max - margin])
    for _ in range(max_tries):
        start = rng.uniform(lo, hi)
        ang = rng.uniform(-np.pi, np.pi)
        goal = start + rng.uniform(*distance) * np.array([np.cos(ang), np.sin(ang)])
        if np.all(goal >= lo) and np.all(goal <= hi) and not grid.is_occupied(
                np.stack([start, goal])).any():
            return start, goal
    raise ValueError("no free start/goal pair found")
