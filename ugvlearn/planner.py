"""EGO-Planner in the plane: a B-spline, {p, v} collision pairs, L-BFGS, rebound, reallocation.

Our planar version of EGO-Planner (Zhou et al., "EGO-Planner: An ESDF-free Gradient-based
Local Planner for Quadrotors", RA-L 2021). Read :func:`replan` first, then its stages in order:

1. **Initial path** (EGO III-A, :func:`reference_path`, :func:`initial_spline`): a polyline to
   a *local target* at most ``horizon`` metres away (a straight line, or the rest of the
   previous plan), timed at cruise speed ``v_max / 1.2`` and fitted as a B-spline with knot
   span ``ts = spacing / v_max * 1.2``. The first three control points are fixed by the start
   state; toward the goal the last three too (toward an intermediate target the end is free).
2. **Pairs** (EGO III-B, :func:`colliding_runs`, :func:`make_pairs`): every run of the control
   polygon through an obstacle gets an :func:`astar` path around it; each control point Q_j of
   the run gets an obstacle-surface point p and a unit push direction v.
3. **Cost** (EGO Eq. 2-9, :func:`total_cost`): ``f = l_s J_s + l_c J_c + l_d J_d``, minimised
   over the free control points by :func:`lbfgs` (the two-loop recursion,
   :func:`two_loop_direction`). **Rebound** (EGO III-C, :func:`rebound_stage`): re-check the
   curve, add pairs for new collisions (or double l_c), optimise again.
4. **Time reallocation** (EGO IV, :func:`reallocation_stage`): over a limit, stretch time by
   ``ratio = max(v_peak / v_max, sqrt(a_peak / a_max))``, refit and refine with the fitness
   term J_f (we keep J_c in the refine and re-check collisions; EGO does not).
5. When nothing collision-free is found, an :func:`emergency_stop`, status ``"failed"``.

What was added for speed or while tuning lives in :mod:`ugvlearn.planner_extras` and runs
only with ``PlannerConfig.extras`` (the default); ``extras=False`` is the plain EGO path.
Speeds and accelerations are limited in Euclidean norm; off-map counts as occupied.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import planner_extras as X
from . import planner_geometry as G
from .bspline import UniformBSpline, fit_bspline
from .grid import OccupancyGrid
from .planner_geometry import CollisionPairs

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
    """L-BFGS stops when ||g|| <= g_eps max(1, ||x||) (rebound). EGO: 0.01 on absolute map
    coordinates; ours are relative to the start, about 3x smaller."""
    refine_g_eps: float = 3e-3
    """the same for the refine stage (EGO: 0.001)."""
    lbfgs_past: int = 3
    """L-BFGS also stops when f fell by less than lbfgs_delta |f| over this many iterations."""
    lbfgs_delta: float = 1e-2
    """relative decrease of that test (liblbfgs's past / delta, which EGO leaves off; 0: off)."""
    max_rebounds: int = 6
    """optimisation rounds after the first that may add pairs or grow lambda_collision."""
    lambda_collision_growth: float = 2.0
    """factor on lambda_collision after a round whose collisions got no new pair (EGO: 2)."""
    max_reallocations: int = 3
    """time reallocation + refine rounds."""
    feasibility_tol: float = 0.05
    """a trajectory is within limits when peak speed/accel <= (1 + tol) * limit."""
    collision_step: float = 0.04
    """the curve and the control polygon are checked in pieces at most this long (metres;
    below the grid resolution, see OccupancyGrid.segments_hit)."""
    astar_margin: float = 2.0
    """A* searches a window around its two end points grown by this many metres."""
    astar_max_expansions: int = 20000
    """A* gives up after this many expanded cells."""
    previous_max_offset: float = 1.0
    """the previous trajectory is reused only if the rover is within this many metres of it."""
    extras: bool = True
    """use ugvlearn.planner_extras: the preconditioned, faster L-BFGS, clip pairs, a clear local
    target, the A* retry and the cheap lengthen (False: the plain EGO path)."""
    record_history: bool = False
    """keep the control points after each optimisation round in PlanResult.history."""


class Counts(NamedTuple):
    """Work done: L-BFGS iterations and cost evaluations, rounds after the first
    (rebounds and refines) and time reallocations. ``a + b`` adds field by field."""

    iterations: int = 0
    evaluations: int = 0
    rebounds: int = 0
    reallocations: int = 0

    def __add__(self, other):
        return Counts(*(a + b for a, b in zip(self, other)))


@dataclass
class PlanResult:
    """What :func:`replan` returns; ``iterations .. reallocations`` as in :class:`Counts`.

    status: ``"ok"``: collision-free and within (1 + feasibility_tol) of the limits.
    ``"infeasible"``: start or goal in an obstacle / off the map (``trajectory`` is an emergency
    stop), or a collision-free trajectory still over the limits after reallocation.
    ``"failed"``: nothing collision-free was found; ``trajectory`` is an emergency stop.
    """

    trajectory: UniformBSpline
    """the trajectory to follow, starting at the state's position at t = 0."""
    status: str
    """one of STATUSES."""
    reason: str
    """"ok", "at_goal", "start_in_obstacle", "goal_in_obstacle", "limits_exceeded",
    "collision" or "numerical_error: ..."."""
    iterations: int = 0
    evaluations: int = 0
    rebounds: int = 0
    reallocations: int = 0
    time_s: float = 0.0
    """wall-clock time of the call in seconds."""
    local_target: np.ndarray | None = None
    """(2,) the local target: the trajectory ends there when it is the goal, near it else."""
    pairs: CollisionPairs | None = None
    """the {p, v} pairs of the returned trajectory's last optimisation."""
    history: list = field(default_factory=list)
    """(label, (N, 2) control points) after each round when config.record_history is set."""


# ================================================================ cost terms
def smoothness_cost(Q: np.ndarray) -> tuple[float, np.ndarray]:
    """EGO's smoothness (Eq. 3): J_s = sum_i |Q_{i+3} - 3 Q_{i+2} + 3 Q_{i+1} - Q_i|^2.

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
    """EGO's collision cost over {p, v} pairs (Eq. 4-6).

    d = (Q_i - p) . v is the signed distance of Q_i in front of the obstacle surface and
    c = dist0 - d; j(c) = 0 for c <= 0, c^3 for 0 < c <= dist0, and
    3 dist0 c^2 - 3 dist0^2 c + dist0^3 for c > dist0 (C2, quadratic growth).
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
    """Speed and acceleration limit penalty (EGO Eq. 8-9) on the derivative control points.

    J_d = sum_i max(|V_i| - v_max, 0)^2 / ts^2 + sum_i max(|A_i| - a_max, 0)^2 with
    V_i = (Q_{i+1} - Q_i)/ts, A_i = (Q_{i+2} - 2Q_{i+1} + Q_i)/ts^2: Euclidean norms (EGO:
    each axis, which allows sqrt(2) v_max diagonally). Q: (N, 2). Returns (J_d, dJ_d/dQ (N, 2)).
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
    """(K, 2) unit tangents of a polyline (K, 2) by central differences; (1, 0) where still."""
    R = np.asarray(reference, dtype=float)
    if len(R) < 2:
        return np.tile([1.0, 0.0], (len(R), 1))
    t = np.gradient(R, axis=0)
    n = np.linalg.norm(t, axis=1, keepdims=True)
    return np.where(n > 1e-9, t / np.maximum(n, 1e-12), np.array([1.0, 0.0]))


def fitness_cost(Q: np.ndarray, reference: np.ndarray, tangents: np.ndarray | None = None,
                 axial_scale: float = 5.0) -> tuple[float, np.ndarray]:
    """EGO's refine fitness (Sec. IV): keep the knot points near a reference, sideways most.

    x_k = (Q_k + 4 Q_{k+1} + Q_{k+2})/6 - R_k, u_k the unit tangent of the reference, and
    f_k = (x_k . u_k)^2 / axial_scale^2 + (x_k x u_k)^2: sliding along is 25 times cheaper.
    Q: (N, 2); reference, tangents: (N - 2, 2). Returns (J_f, dJ_f/dQ (N, 2)).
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


@dataclass(frozen=True)
class CostWeights:
    """The weights and data of one optimisation stage (see :func:`total_cost`); stages make
    changed copies with ``dataclasses.replace``. reference, tangents: (N - 2, 2) or None."""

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
    """f = l_s J_s + l_c J_c + l_d J_d (+ l_f J_f with a reference; EGO Eq. 2), df/dQ (N, 2)."""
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


# ================================================================ L-BFGS
class LbfgsResult(NamedTuple):
    """x: (n,) the final point; f: its value; iterations / evaluations: counts; converged."""

    x: np.ndarray
    f: float
    iterations: int
    evaluations: int
    converged: bool


def two_loop_direction(g: np.ndarray, S: list, Y: list, H0: np.ndarray) -> np.ndarray:
    """r = H g by L-BFGS's two-loop recursion (Nocedal & Wright, Algorithm 7.4).

    With rho_k = 1 / (y_k . s_k), H is the BFGS update of H0 by the pairs oldest to newest:
        H <- (I - rho_k s_k y_k^T) H (I - rho_k y_k s_k^T) + rho_k s_k s_k^T,
    applied to g without forming a matrix: q = g; newest to oldest a_k = rho_k s_k . q,
    q -= a_k y_k; r = H0 q; oldest to newest r += (a_k - rho_k y_k . r) s_k.
    g: (n,); S, Y: lists of the m most recent (n,) s_k, y_k, oldest first; H0: (n, n).
    Returns (n,).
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


def lbfgs(fun, x0: np.ndarray, memory: int = 16, max_iterations: int = 200,
          g_eps: float = 1e-2, c1: float = 1e-4, max_backtracks: int = 30,
          preconditioner: np.ndarray | None = None, past: int = 0, delta: float = 0.0,
          direction=two_loop_direction) -> LbfgsResult:
    """Minimise ``fun(x) -> (f, g (n,))`` from x0 (n,) by L-BFGS with a backtracking search.

    Direction d = -H g (``direction``, the two-loop recursion) over the last ``memory`` pairs
    s_k = x_{k+1} - x_k, y_k = g_{k+1} - g_k (pairs with s.y <= 0 are skipped), on
    H0 = gamma P with gamma = s.y / (y.P y) of the newest pair (N&W Eq. 7.20; P = I unless a
    ``preconditioner`` is given). Step: from 1, shrunk by quadratic interpolation (to 10-50 %)
    until f(x + a d) <= f(x) + c1 a g.d (Armijo). Stop, like EGO's liblbfgs, when
    ||g|| <= g_eps max(1, ||x||), or when f fell by less than delta |f| over ``past`` steps.
    (Our own: SciPy's per-iteration overhead was 10-100x this small cost on this machine.)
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
            denom = 2.0 * (f_new - f - slope * step)          # minimiser of the quadratic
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


def optimise(Q: np.ndarray, free: tuple[int, int], w: CostWeights, g_eps: float,
             config: PlannerConfig) -> tuple[np.ndarray, LbfgsResult]:
    """Minimise total_cost over Q[lo:hi] (the other points stay) with :func:`lbfgs`.

    The variables are the free points relative to Q_1, so that the stopping test does not
    depend on the map's origin. With ``config.extras``: a preconditioner and the compact
    direction (planner_extras; the same optimum). Q: (N, 2). Returns ((N, 2), the result).
    """
    lo, hi = free
    Q = Q.copy()
    origin = Q[1].copy()

    def fun(x):
        Q[lo:hi] = x.reshape(-1, 2) + origin
        f, g = total_cost(Q, w)
        return f, g[lo:hi].ravel()

    P, direction = None, two_loop_direction
    if config.extras:             # the same matrix for x and y: kron with I_2 (x is [x0, y0, ..])
        P = np.kron(X.cost_preconditioner(len(Q), free, w.ts, w.lambda_smooth,
                                          w.lambda_feasibility), np.eye(2))
        direction = functools.partial(X.auto_direction, two_loop=two_loop_direction)
    res = lbfgs(fun, (Q[lo:hi] - origin).ravel(), config.lbfgs_memory, config.max_iterations,
                g_eps, preconditioner=P, past=config.lbfgs_past, delta=config.lbfgs_delta,
                direction=direction)
    Q[lo:hi] = res.x.reshape(-1, 2) + origin
    return Q, res


# ================================================================ the stages
def free_peaks(Q: np.ndarray, ts: float, free: tuple[int, int] | None = None
               ) -> tuple[float, float]:
    """(peak |V_i|, peak |A_i|) over the derivative control points that involve a free point.

    With free = [lo, hi) (default [3, N-3]) these are V_i for i in [lo-1, hi-1] and A_i for
    i in [lo-2, hi-1]; the others are fixed by the boundary states (a rover already faster
    than a new v_max cannot be slower at t = 0). Q: (N, 2).
    """
    lo, hi = free if free is not None else (3, len(Q) - 3)
    V = np.diff(Q, axis=0)[max(lo - 1, 0):hi] / ts
    A = np.diff(Q, n=2, axis=0)[max(lo - 2, 0):hi] / ts ** 2
    v = float(np.sqrt(np.einsum("md,md->m", V, V).max())) if len(V) else 0.0
    a = float(np.sqrt(np.einsum("md,md->m", A, A).max())) if len(A) else 0.0
    return v, a


def within_limits(Q, ts, v_max, a_max, tol, free=None) -> bool:
    """free_peaks within (1 + tol) of v_max and a_max."""
    v, a = free_peaks(Q, ts, free)
    return v <= (1.0 + tol) * v_max and a <= (1.0 + tol) * a_max


class Stage(NamedTuple):
    """What a stage returns: Q (N, 2) and whether its curve is collision-free, the weights it
    ended with (pairs, lambdas, ts), its Counts and its (label, Q) history."""

    Q: np.ndarray
    clear: bool
    weights: CostWeights
    counts: Counts
    history: list


def rebound_stage(Q: np.ndarray, free: tuple[int, int], w: CostWeights, grid: OccupancyGrid,
                  config: PlannerConfig, g_eps: float, label: str) -> Stage:
    """Optimise, re-check the curve, add {p, v} pairs for new collisions, repeat (EGO III-C).

    Round 0 optimises from Q (N, 2) with pairs for its collisions. A later round runs only
    while the curve collides: new pairs are added (:func:`~ugvlearn.planner_geometry.make_pairs`)
    or, if none can be made, lambda_collision grows by ``config.lambda_collision_growth``.
    """
    counts, history = Counts(), []
    runs = G.colliding_runs(Q, grid, config.collision_step)
    for rnd in range(config.max_rebounds + 1):
        if rnd > 0:
            if not runs:
                return Stage(Q, True, w, counts, history)
            counts += Counts(rebounds=1)
        new, _ = G.make_pairs(Q, grid, runs, free, w.pairs, config)
        grow = config.lambda_collision_growth if rnd > 0 and len(new) == 0 else 1.0
        w = dataclasses.replace(w, pairs=w.pairs.extend(new),
                                lambda_collision=w.lambda_collision * grow)
        Q, res = optimise(Q, free, w, g_eps, config)
        counts += Counts(res.iterations, res.evaluations)
        history.append((f"{label} {rnd}", Q))
        runs = G.colliding_runs(Q, grid, config.collision_step)
    return Stage(Q, not runs, w, counts, history)


def reallocation_stage(Q: np.ndarray, free: tuple[int, int], w: CostWeights,
                       grid: OccupancyGrid, state: PlanState, target: np.ndarray,
                       v_end: np.ndarray, config: PlannerConfig) -> Stage:
    """Time reallocation + refine (EGO IV) until the limits hold, at most a few rounds.

    Each round stretches time by ratio = max(v_peak / v_max, sqrt(a_peak / a_max)) (EGO
    Eq. 13), refits the old knot points (N - 2, 2) with ts * ratio and the boundary states and
    refines with J_s + J_d + J_f (to the old knots) + J_c (the pairs, then rebound); lambda_d
    doubles per round (the squared hinge balances J_s slightly above a limit). A refined curve
    that collides is dropped: the last collision-free one is kept. With ``config.extras`` the
    same control points at ts * ratio are tried first (planner_extras.lengthen).
    """
    counts, history, fix_end = Counts(), [], free[1] < len(Q)

    def pin(Q, ts):
        return G.pin_boundary(Q, ts, state, target, v_end, fix_end)

    def acceptable(Q, ts):
        return within_limits(Q, ts, w.v_max, w.a_max, config.feasibility_tol, free) and \
            not G.colliding_runs(Q, grid, config.collision_step)

    for _ in range(config.max_reallocations):
        if within_limits(Q, w.ts, w.v_max, w.a_max, config.feasibility_tol, free):
            break
        counts += Counts(reallocations=1)
        v, a = free_peaks(Q, w.ts, free)
        ratio = max(v / w.v_max, math.sqrt(a / w.a_max))
        if config.extras and (Q_slow := X.lengthen(Q, w.ts, ratio, pin, acceptable)) is not None:
            w = dataclasses.replace(w, ts=w.ts * ratio)
            Q = Q_slow
            history.append(("lengthen", Q))
            break
        old = UniformBSpline(Q, w.ts)
        v1, a1 = (v_end, np.zeros(2)) if fix_end else (
            old.velocity(old.duration) / ratio, old.acceleration(old.duration) / ratio ** 2)
        reference = old.knot_positions()
        refine = dataclasses.replace(w, ts=w.ts * ratio, lambda_feasibility=2.0 *
                                     w.lambda_feasibility, reference=reference,
                                     tangents=reference_tangents(reference))
        refit = fit_bspline(reference, refine.ts, state.v, state.a, v1, a1).control_points
        r = rebound_stage(pin(refit, refine.ts), free, refine, grid, config,
                          config.refine_g_eps, "refine")
        counts, history = counts + r.counts, history + r.history
        if not r.clear:
            break
        Q, w = r.Q, dataclasses.replace(r.weights, reference=None, tangents=None)
    return Stage(Q, True, w, counts, history)


def replan(state: PlanState, goal, grid: OccupancyGrid, v_max: float, a_max: float,
           previous: PlanResult | None = None, config: PlannerConfig | None = None
           ) -> PlanResult:
    """Plan a trajectory from ``state`` toward ``goal`` (one receding-horizon step).

    Args:
        state: the rover's position, velocity and acceleration (a PlanState or (p, v, a)).
        goal: (2,) world position of the final goal.
        grid: the known occupancy grid, already inflated by the rover's radius.
        v_max, a_max: speed (m/s) and acceleration (m/s^2) limits (Euclidean norms).
        previous: the last PlanResult; if "ok", its rest seeds the initial path.
        config: planner parameters (EGO defaults).
    Returns:
        a PlanResult (see its docstring for the meaning of each status).
    """
    t0 = time.perf_counter()
    config = config or PlannerConfig()
    state = state if isinstance(state, PlanState) else PlanState(*state)
    goal = np.asarray(goal, dtype=float).reshape(2)
    if not (np.isfinite(v_max) and v_max > 0 and np.isfinite(a_max) and a_max > 0):
        raise ValueError(f"v_max and a_max must be positive; got {v_max}, {a_max}")
    if not np.all(np.isfinite(goal)):
        raise ValueError(f"goal must be finite; got {goal}")
    if not 0 < config.collision_step < grid.resolution:
        raise ValueError("config.collision_step must be positive and below the grid resolution")

    def result(Q, ts, status, reason, counts=(0, 0, 0, 0), **kw):   # Q None: an emergency stop
        spline = G.emergency_stop(state, a_max) if Q is None else UniformBSpline(Q, ts)
        return PlanResult(spline, status, reason, *counts, time.perf_counter() - t0, **kw)

    for p, reason in ((state.p, "start_in_obstacle"), (goal, "goal_in_obstacle")):
        if grid.is_occupied(p):
            return result(None, 0, "infeasible", reason)
    ts = config.ctrl_pt_spacing / v_max * config.ts_factor       # EGO's knot span
    target, is_goal = G.local_target(state.p, goal, grid, config.horizon,
                                     config.dist0 if config.extras else 0.0)
    v_end = np.zeros(2) if is_goal else \
        (goal - target) / np.linalg.norm(goal - target) * config.ctrl_pt_spacing / ts
    if np.linalg.norm(target - state.p) < 0.5 * grid.resolution and np.linalg.norm(state.v) < 1e-3:
        return result(np.repeat(state.p[None], 7, axis=0), ts, "ok", "at_goal", local_target=target)
    counts, history = Counts(), []
    try:
        # the initial path; if that fails, with extras, one retry from the shortened A* path
        for attempt in ("initial", "astar")[:1 + config.extras]:
            if attempt == "initial":
                prev = previous.trajectory if previous and previous.status == "ok" else None
                path = G.reference_path(state.p, target, prev, config.previous_max_offset)
            else:
                path = G.astar(grid, state.p, target, 1.5 * config.astar_margin,
                               5 * config.astar_max_expansions)
                if path is None:
                    break
                path[0], path[-1] = state.p, target
                path = X.shortcut_path(path, grid, config.collision_step)
            Q = G.initial_spline(state, target, v_end, path, ts, config.ctrl_pt_spacing / ts,
                                 a_max / config.ts_factor, fix_end=is_goal).control_points
            # toward an intermediate local target the end is free (ours: a fixed end velocity
            # just behind an obstacle would force a hook)
            free = (3, len(Q) - 3) if is_goal else (3, len(Q))
            w = CostWeights(ts, v_max, a_max, config.dist0, config.lambda_smooth,
                            config.lambda_collision, config.lambda_feasibility,
                            config.lambda_fitness)
            r = rebound_stage(Q, free, w, grid, config, config.g_eps, "rebound")
            counts, history = counts + r.counts, history + [(attempt, Q)] + r.history
            if r.clear:
                break
        keep = dict(local_target=target, pairs=r.weights.pairs,
                    history=history if config.record_history else [])
        if not r.clear:
            return result(None, 0, "failed", "collision", counts, **keep)
        r = reallocation_stage(r.Q, free, r.weights, grid, state, target, v_end, config)
        counts, history = counts + r.counts, history + r.history
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as err:
        return result(None, 0, "failed", f"numerical_error: {err}", counts, local_target=target)
    keep.update(pairs=r.weights.pairs, history=history if config.record_history else [])
    ok = within_limits(r.Q, r.weights.ts, v_max, a_max, config.feasibility_tol, free)
    return result(r.Q, r.weights.ts, "ok" if ok else "infeasible",
                  "ok" if ok else "limits_exceeded", counts, **keep)
