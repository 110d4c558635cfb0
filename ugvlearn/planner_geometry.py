"""The geometry of the EGO planner: local target, initial path, collision checks, A*, pairs.

Read :mod:`ugvlearn.planner` first; this module holds what its :func:`~ugvlearn.planner.replan`
needs from the map and from the spline (EGO-Planner Sec. III-A and III-B). In the order
``replan`` uses them: :func:`local_target`, :func:`reference_path` and :func:`initial_spline`
(the initial path), :func:`colliding_runs` (where the control polygon crosses obstacles),
:func:`astar` and :func:`make_pairs` (the {p, v} pairs of the collision cost), and
:func:`emergency_stop`. It knows nothing of the cost or the solver; the few additions of ours
it uses (``extras``) are in :mod:`ugvlearn.planner_extras`. Off-map counts as occupied.
"""

from __future__ import annotations

import heapq
import math
from typing import NamedTuple

import numpy as np

from ugvlearn import planner_extras
from ugvlearn.bspline import (
    UniformBSpline,
    boundary_control_points,
    curve_points,
    fit_bspline,
    polygon_points,
)
from ugvlearn.grid import OccupancyGrid


class CollisionPairs(NamedTuple):
    """The {p, v} pairs of the collision cost; control point ``index[m]`` owns pair m.

    index: (M,) int; p: (M, 2) obstacle-surface points; v: (M, 2) unit directions from inside
    the obstacle toward free space.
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
        return CollisionPairs(*(np.concatenate([a, b]) for a, b in zip(self, other)))


# ================================================================ initial path (EGO III-A)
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
        disc = planner_extras.disc_offsets(clearance, res)              # ours: see planner_extras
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


def reference_path(p: np.ndarray, target: np.ndarray, previous: UniformBSpline | None,
                   max_offset: float) -> np.ndarray:
    """(L, 2) reference polyline from the position p (2,) to the local target (2,).

    Straight, or (receding horizon, EGO's replan) the rest of the ``previous`` trajectory after
    its point closest to p (if p is within ``max_offset`` metres of it), then straight on to
    the new target.
    """
    if previous is not None:
        t, pts = previous.sample(max(50, int(previous.duration / 0.02)))
        d = np.linalg.norm(pts - p, axis=1)
        t_prev, offset = float(t[np.argmin(d)]), float(d.min())
        if offset <= max_offset and t_prev < previous.duration - 1e-9:
            n = max(int((previous.duration - t_prev) / 0.05), 2) + 1
            rest = previous.position(np.linspace(t_prev, previous.duration, n))
            pts = [p[None], rest[1:]]
            if np.linalg.norm(rest[-1] - target) > 1e-6:
                pts.append(target[None])
            return np.concatenate(pts)
    return np.stack([p, target])


def reference_tangents(reference: np.ndarray) -> np.ndarray:
    """(K, 2) unit tangents of a polyline (K, 2) by central differences; (1, 0) where still."""
    R = np.asarray(reference, dtype=float)
    if len(R) < 2:
        return np.tile([1.0, 0.0], (len(R), 1))
    t = np.gradient(R, axis=0)
    n = np.linalg.norm(t, axis=1, keepdims=True)
    return np.where(n > 1e-9, t / np.maximum(n, 1e-12), np.array([1.0, 0.0]))


def pin_boundary(Q: np.ndarray, ts: float, state, target: np.ndarray, v_end: np.ndarray,
                 fix_end: bool = True) -> np.ndarray:
    """(N, 2) a copy of Q (N, 2) whose first three control points give the start ``state``
    (a planner.PlanState: p, v, a) exactly and, if fix_end, the last three the target at
    velocity v_end and zero acceleration (:func:`~ugvlearn.bspline.boundary_control_points`)."""
    Q = Q.copy()
    Q[:3] = boundary_control_points(state.p, state.v, state.a, ts)
    if fix_end:
        Q[-3:] = boundary_control_points(target, v_end, np.zeros(2), ts)
    return Q


def initial_spline(state, target: np.ndarray, v_end: np.ndarray, path: np.ndarray, ts: float,
                   v_ref: float, a_ref: float, fix_end: bool = True) -> UniformBSpline:
    """The initial trajectory: the path (L, 2) timed by :func:`time_polyline` (cruise v_ref,
    acceleration a_ref), fitted with knot span ts (:func:`~ugvlearn.bspline.fit_bspline`),
    pinned to the start ``state`` (p, v, a) and, if fix_end, the target (:func:`pin_boundary`)."""
    pts = time_polyline(path, ts, float(np.linalg.norm(state.v)), v_ref, a_ref,
                        float(np.linalg.norm(v_end)))
    if len(pts) < 5:                                   # at least one free control point (N >= 7)
        t = np.linspace(0.0, 1.0, 5)[:, None]
        pts = pts[0] + t * (pts[-1] - pts[0])
    spline = fit_bspline(pts, ts, state.v, state.a, v_end, np.zeros(2))
    return UniformBSpline(pin_boundary(spline.control_points, ts, state, target, v_end, fix_end),
                          ts)


def emergency_stop(state, a_max: float, ts: float = 0.1) -> UniformBSpline:
    """Brake at a_max along the current heading (the direction of ``state.v``) to a stop.

    Returns a spline starting at (p, v) with acceleration -a_max v/|v|, ending at rest.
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


def astar_reference(start: np.ndarray, target: np.ndarray, grid: OccupancyGrid, config
                    ) -> np.ndarray | None:
    """(L, 2) the reference of the extras' retry (ours): :func:`astar` from start (2,) to
    target (2,) in a wider window, shortened by line of sight
    (:func:`~ugvlearn.planner_extras.shortcut_path`); None if A* finds no path."""
    path = astar(grid, start, target, 1.5 * config.astar_margin, 5 * config.astar_max_expansions)
    if path is None:
        return None
    path[0], path[-1] = start, target
    return planner_extras.shortcut_path(path, grid, config.collision_step)


# ================================================================ collisions and pairs (EGO III-B)
def trajectory_collides(spline: UniformBSpline, grid: OccupancyGrid, step: float) -> bool:
    """True when the curve, as pieces <= ``step`` (< one cell, :func:`curve_points`), touches
    an occupied or off-map cell (:meth:`OccupancyGrid.segments_hit`)."""
    return bool(grid.segments_hit(curve_points(spline.control_points, step)).any())


_NEIGHBOURS = [(1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0), (1, 1, math.sqrt(2.0)),
               (1, -1, math.sqrt(2.0)), (-1, 1, math.sqrt(2.0)), (-1, -1, math.sqrt(2.0))]


def astar(grid: OccupancyGrid, start, goal, margin: float = 2.0, max_expansions: int = 20000
          ) -> np.ndarray | None:
    """8-connected A* between two world points (2,) in the window of their cells grown by
    ``margin`` metres; no corner cutting, octile heuristic; occupied end cells are allowed (a
    run may start or end inside an obstacle). Returns (M, 2) cell centres, or None."""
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
        return (dx + dy) + (math.sqrt(2.0) - 2.0) * min(dx, dy)

    cost, parent, closed = {s: 0.0}, {s: -1}, bytearray(W * H)
    heap, expansions = [(h(sx - x0, sy - y0), 0.0, s)], 0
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
            v = vy * W + vx
            if not (0 <= vx < W and 0 <= vy < H) or closed[v] or not free[v]:
                continue
            if dx and dy and not (free[uy * W + vx] and free[vy * W + ux]):
                continue                                             # no corner cutting
            ng = gc + c
            if ng < cost.get(v, math.inf):
                cost[v], parent[v] = ng, u
                heapq.heappush(heap, (ng + 1.0001 * h(vx, vy), ng, v))
    else:
        return None
    path = [g]
    while parent[path[-1]] != -1:
        path.append(parent[path[-1]])
    iy, ix = np.divmod(np.array(path[::-1]), W)
    return grid.to_world(np.stack([ix + x0, iy + y0], axis=1))


def colliding_runs(Q: np.ndarray, grid: OccupancyGrid, step: float) -> list[tuple[int, int]]:
    """Runs of the control polygon Q (N, 2) through obstacles, as (in_id, out_id) indices.

    A run is a maximal chain of colliding segments, widened over occupied control points so
    that Q_in and Q_out are free where possible. The curve is checked too (it can clip an
    obstacle the polygon misses): a hit in span j marks the segment Q_{j+1} -> Q_{j+2}.
    """
    poly, crv = polygon_points(Q, step), curve_points(Q, step)
    hit = grid.segments_hit(np.concatenate([poly, crv]))         # one call for both polylines
    hits = hit[:len(poly) - 1].reshape(len(Q) - 1, -1).any(axis=1)
    n_spans = len(Q) - 3
    hits[1:n_spans + 1] |= hit[len(poly):].reshape(n_spans, -1).any(axis=1)
    if not hits.any():
        return []
    occ, runs, i, N = grid.is_occupied(Q), [], 0, len(Q)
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


def pair_for_point(Qj: np.ndarray, tangent: np.ndarray, path: np.ndarray, grid: OccupancyGrid
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """EGO's {p, v} for one control point Qj (2,) from an A* path (M, 2) around the obstacle.

    The line through Qj normal to ``tangent`` cuts the path; v = unit(intersection - Qj) and
    p = the last free point walking from the intersection toward Qj in grid-resolution steps
    (the obstacle surface; Qj if none is occupied). Of several intersections we take the one
    whose p is nearest to Qj (EGO: the first along the path, which can lie across the obstacle).
    Returns (p, v), or None without an intersection (or when Qj lies on the path).
    """
    s = (path - Qj) @ tangent                                         # signed, along tangent
    k = np.nonzero((s[:-1] == 0) | (s[:-1] * s[1:] < 0))[0]
    if len(k) == 0:
        return None
    same = s[k] == s[k + 1]
    frac = np.where(same, 0.0, s[k] / np.where(same, 1.0, s[k] - s[k + 1]))
    hits = path[k] + frac[:, None] * (path[k + 1] - path[k])
    dist = np.linalg.norm(hits - Qj, axis=1)
    best, res = None, grid.resolution
    for i in np.argsort(dist):
        if dist[i] < 0.5 * res:                                      # Qj is on the path itself
            continue
        a = np.arange(dist[i], 0.0, -res)                             # from the hit toward Qj
        first = np.nonzero(grid.is_occupied(Qj + (a / dist[i])[:, None] * (hits[i] - Qj)))[0]
        p = Qj.copy() if len(first) == 0 else \
            Qj + (min(a[first[0]] + res, dist[i]) / dist[i]) * (hits[i] - Qj)
        key = (round(float(np.linalg.norm(p - Qj)), 6), dist[i])
        if best is None or key < best[0]:
            best = (key, p, (hits[i] - Qj) / dist[i])
    return None if best is None else (best[1], best[2])


def _held(Q: np.ndarray, j: int, pairs: CollisionPairs, resolution: float) -> bool:
    """EGO's rebound rule: Q_j (of Q (N, 2)) needs no new pair when it has pairs and
    (Q_j - p) . v < resolution for all of them (it is still behind that obstacle)."""
    mine = pairs.index == j
    return mine.any() and bool(np.all(
        np.einsum("md,md->m", Q[j] - pairs.p[mine], pairs.v[mine]) < resolution))


def _astar_pairs(Q: np.ndarray, a: int, b: int, ids: list, grid: OccupancyGrid, margin: float,
                 max_expansions: int) -> dict:
    """{j: (p, v)} for the points ``ids`` of the run (a, b) of Q (N, 2), from the A* path
    Q_a -> Q_b (:func:`pair_for_point`); a point without an intersection copies its nearest
    neighbour's pair, moved along the obstacle surface. {} if A* or every intersection fails."""
    path = astar(grid, Q[a], Q[b], margin, max_expansions)
    if path is None:                                  # ours: once more in a wider window
        path = astar(grid, Q[a], Q[b], 2.5 * margin, max_expansions)
    if path is None or len(path) < 2:
        return {}
    found = {}
    for j in ids:
        pv = pair_for_point(Q[j], Q[min(j + 1, len(Q) - 1)] - Q[max(j - 1, 0)], path, grid)
        if pv is not None:
            found[j] = pv
    for j in ids if found else []:
        if j not in found:
            k = min(found, key=lambda k: abs(k - j))
            p, v = found[k]
            found[j] = (p + (Q[j] - Q[k]) - ((Q[j] - Q[k]) @ v) * v, v)
    return found


def make_pairs(Q: np.ndarray, grid: OccupancyGrid, runs: list[tuple[int, int]],
               free: tuple[int, int], pairs: CollisionPairs, config) -> tuple[CollisionPairs, int]:
    """New {p, v} pairs for the colliding runs of Q (N, 2) (EGO III-B and the rebound rule).

    The free points [lo, hi) strictly inside a run that are not :func:`_held` get pairs from
    :func:`_astar_pairs`; with ``config.extras`` a run without inner points (a segment that
    clips an obstacle) gets :func:`~ugvlearn.planner_extras.clip_pair` on its end points.
    config: a ``planner.PlannerConfig``. Returns (new pairs, number of runs that got none).
    """
    lo, hi = free
    idx, ps, vs, n_failed = [], [], [], 0
    for a, b in runs:
        ids, clip = [j for j in range(a + 1, b) if lo <= j < hi], None
        if not ids and config.extras:      # a segment only clips an obstacle: planner_extras
            ids = [j for j in (a, b) if lo <= j < hi]
            clip = planner_extras.clip_point(Q, a, grid, config.collision_step)
            ids = ids if clip is not None else []
        if not ids:
            n_failed += 1
            continue
        ids = [j for j in ids if not _held(Q, j, pairs, grid.resolution)]
        if not ids:
            continue
        if clip is None:
            found = _astar_pairs(Q, a, b, ids, grid, config.astar_margin,
                                     config.astar_max_expansions)
        else:
            pv = planner_extras.clip_pair(clip, grid)
            found = {} if pv is None else {j: pv for j in ids}
        n_failed += not found
        for j, (p, v) in found.items():
            idx.append(j)
            ps.append(p)
            vs.append(v)
    if not idx:
        return CollisionPairs.empty(), n_failed
    return CollisionPairs(np.array(idx), np.array(ps), np.array(vs)), n_failed
