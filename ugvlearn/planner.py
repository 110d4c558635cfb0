"""EGO-Planner in the plane: the cost over a B-spline's control points, rebound, reallocation.

Our planar EGO-Planner (Zhou et al., "EGO-Planner: An ESDF-free Gradient-based Local Planner
for Quadrotors", RA-L 2021). Read :func:`replan` first (the local target and the knot span),
then :func:`plan_to_target` and what it calls in order: the initial path (EGO III-A,
:mod:`ugvlearn.planner_geometry`); :func:`rebound_stage` (EGO III-B,
III-C: {p, v} pairs from A* paths around colliding runs, ``f = l_s J_s + l_c J_c + l_d J_d``
of :func:`total_cost` (EGO Eq. 2-9) minimised over the free control points by
:func:`~ugvlearn.lbfgs.lbfgs`; re-check, add pairs, repeat); :func:`reallocation_stage` (EGO
IV: stretch time, refit, refine with the fitness J_f); an emergency stop if all fails.

Ours, not EGO's: Euclidean speed and acceleration limits, J_c kept in the refine, a free end
toward an intermediate target. What was added for speed or while tuning is in
:mod:`ugvlearn.planner_extras`, used only with ``PlannerConfig.extras`` (the default);
``extras=False`` is the plain EGO path. Off-map counts as occupied.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ugvlearn import planner_extras, planner_geometry
from ugvlearn.bspline import UniformBSpline, fit_bspline, free_peaks, within_limits
from ugvlearn.grid import OccupancyGrid
from ugvlearn.lbfgs import LbfgsResult, lbfgs, two_loop_direction
from ugvlearn.planner_geometry import CollisionPairs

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
    """L-BFGS stops at ||g|| <= g_eps max(1, ||x||) (EGO: 0.01 on x 3x larger: map coordinates)."""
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
    """collision checks cut curve and polygon in pieces this long (metres, < grid resolution)."""
    astar_margin: float = 2.0
    """A* searches a window around its two end points grown by this many metres."""
    astar_max_expansions: int = 20000
    """A* gives up after this many expanded cells."""
    previous_max_offset: float = 1.0
    """the previous trajectory is reused only if the rover is within this many metres of it."""
    extras: bool = True
    """use ugvlearn.planner_extras (preconditioned L-BFGS, clip pairs, clear local target, A*
    retry, cheap lengthen); False: the plain EGO path."""
    record_history: bool = False
    """keep the control points after each optimisation round in PlanResult.history."""


class Counts(NamedTuple):
    """L-BFGS iterations and cost evaluations, rounds after the first (rebounds and refines),
    time reallocations. ``a + b`` adds field by field."""

    iterations: int = 0
    evaluations: int = 0
    rebounds: int = 0
    reallocations: int = 0

    def __add__(self, other):
        return Counts(*(a + b for a, b in zip(self, other)))


@dataclass
class PlanResult:
    """What :func:`replan` returns; ``iterations .. reallocations`` as in :class:`Counts`.

    status "ok": collision-free and within (1 + feasibility_tol) of the limits; "infeasible":
    start or goal in an obstacle or off the map (an emergency stop), or collision-free but
    over the limits; "failed": nothing collision-free found (an emergency stop)."""

    trajectory: UniformBSpline
    """the trajectory to follow, starting at the state's position at t = 0."""
    status: str
    """one of STATUSES."""
    reason: str
    """ok, at_goal, {start,goal}_in_obstacle, limits_exceeded, collision, numerical_error: .."""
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
    """EGO's smoothness: J_s = sum_i |Q_{i+3} - 3 Q_{i+2} + 3 Q_{i+1} - Q_i|^2.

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
    D = Q[pairs.index] - pairs.p
    c = dist0 - (D[:, 0] * pairs.v[:, 0] + D[:, 1] * pairs.v[:, 1])
    cc = np.maximum(c, 0.0)
    quad = c > dist0
    cost = np.where(quad, 3 * dist0 * c * c - 3 * dist0 ** 2 * c + dist0 ** 3, cc * cc * cc)
    dcost_dc = np.where(quad, 6 * dist0 * c - 3 * dist0 ** 2, 3 * cc * cc)
    N = len(Q)                                                    # dc/dQ = -v, summed per Q_i
    g[:, 0] = -np.bincount(pairs.index, dcost_dc * pairs.v[:, 0], N)
    g[:, 1] = -np.bincount(pairs.index, dcost_dc * pairs.v[:, 1], N)
    return float(cost.sum()), g


def _excess_norm(Z: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """e = max(|Z_i| - limit, 0) (M,) and de/dZ_i = Z_i / |Z_i| where e > 0 (M, 2); Z: (M, 2)."""
    n = np.sqrt(np.einsum("md,md->m", Z, Z))
    e = np.maximum(n - limit, 0.0)
    inv = np.where(e > 0.0, 1.0 / np.maximum(n, 1e-300), 0.0)
    return e, Z * inv[:, None]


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


def fitness_cost(Q: np.ndarray, reference: np.ndarray, tangents: np.ndarray | None = None,
                 axial_scale: float = 5.0) -> tuple[float, np.ndarray]:
    """EGO's refine fitness (Sec. IV): keep the knot points near a reference, sideways most.

    x_k = (Q_k + 4 Q_{k+1} + Q_{k+2})/6 - R_k, u_k the unit tangent of the reference there,
    f_k = (x_k . u_k)^2 / axial_scale^2 + (x_k x u_k)^2: sliding along is 25 times cheaper.
    Q: (N, 2); reference, tangents: (N - 2, 2). Returns (J_f, dJ_f/dQ (N, 2)).
    """
    u = planner_geometry.reference_tangents(reference) if tangents is None else tangents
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
    """f = l_s J_s + l_c J_c + l_d J_d (+ l_f J_f with a reference), and df/dQ (N, 2)."""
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


# ================================================================ optimisation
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
        P = np.kron(planner_extras.cost_preconditioner(len(Q), free, w.ts, w.lambda_smooth,
                                          w.lambda_feasibility), np.eye(2))
        direction = planner_extras.auto_direction
    res = lbfgs(fun, (Q[lo:hi] - origin).ravel(), config.lbfgs_memory, config.max_iterations,
                g_eps, preconditioner=P, past=config.lbfgs_past, delta=config.lbfgs_delta,
                direction=direction)
    Q[lo:hi] = res.x.reshape(-1, 2) + origin
    return Q, res


# ================================================================ the stages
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
    runs = planner_geometry.colliding_runs(Q, grid, config.collision_step)
    for rnd in range(config.max_rebounds + 1):
        if rnd > 0:
            if not runs:
                return Stage(Q, True, w, counts, history)
            counts += Counts(rebounds=1)
        new, _ = planner_geometry.make_pairs(Q, grid, runs, free, w.pairs, config)
        grow = config.lambda_collision_growth if rnd > 0 and len(new) == 0 else 1.0
        w = dataclasses.replace(w, pairs=w.pairs.extend(new),
                                lambda_collision=w.lambda_collision * grow)
        Q, res = optimise(Q, free, w, g_eps, config)
        counts += Counts(res.iterations, res.evaluations)
        history.append((f"{label} {rnd}", Q))
        runs = planner_geometry.colliding_runs(Q, grid, config.collision_step)
    return Stage(Q, not runs, w, counts, history)


def reallocation_stage(Q: np.ndarray, free: tuple[int, int], w: CostWeights,
                       grid: OccupancyGrid, state: PlanState, target: np.ndarray,
                       v_end: np.ndarray, config: PlannerConfig) -> Stage:
    """Time reallocation + refine (EGO IV) until the limits hold, at most a few rounds.

    Each round stretches time by ratio = max(v_peak / v_max, sqrt(a_peak / a_max)), refits
    the old knot points (N - 2, 2) with ts * ratio and the boundary states, and refines with
    J_s + J_d + J_f (to the old knots) + J_c (the pairs, then rebound); lambda_d doubles per
    round (the squared hinge balances J_s slightly above a limit). A refined curve that
    collides is dropped. With ``config.extras`` the same control points at ts * ratio are
    tried first (planner_extras.lengthen). Q: (N, 2); the Stage's weights.ts is its knot span;
    its history labels name the round: "reallocation 2: refine 0" is round 2's first refine.
    """
    counts, history, fix_end = Counts(), [], free[1] < len(Q)

    def pin(Q, ts):
        return planner_geometry.pin_boundary(Q, ts, state, target, v_end, fix_end)

    def acceptable(Q, ts):
        return within_limits(Q, ts, w.v_max, w.a_max, config.feasibility_tol, free) and \
            not planner_geometry.colliding_runs(Q, grid, config.collision_step)

    for k in range(config.max_reallocations):
        if within_limits(Q, w.ts, w.v_max, w.a_max, config.feasibility_tol, free):
            break
        counts += Counts(reallocations=1)
        v, a = free_peaks(Q, w.ts, free)
        ratio = max(v / w.v_max, math.sqrt(a / w.a_max))
        Q_slow = planner_extras.lengthen(Q, w.ts, ratio, pin, acceptable) \
            if config.extras else None
        if Q_slow is not None:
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
                                     tangents=planner_geometry.reference_tangents(reference))
        refit = fit_bspline(reference, refine.ts, state.v, state.a, v1, a1).control_points
        r = rebound_stage(pin(refit, refine.ts), free, refine, grid, config,
                          config.refine_g_eps, f"reallocation {k + 1}: refine")
        counts, history = counts + r.counts, history + r.history
        if not r.clear:
            break
        Q, w = r.Q, dataclasses.replace(r.weights, reference=None, tangents=None)
    return Stage(Q, True, w, counts, history)


def replan(state: PlanState, goal, grid: OccupancyGrid, v_max: float, a_max: float,
           previous: PlanResult | None = None, config: PlannerConfig | None = None
           ) -> PlanResult:
    """Plan a trajectory from ``state`` toward ``goal`` (one receding-horizon step): the local
    target and the knot span here, then :func:`plan_to_target`.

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
        spline = (planner_geometry.emergency_stop(state, a_max) if Q is None
                  else UniformBSpline(Q, ts))
        return PlanResult(spline, status, reason, *counts, time.perf_counter() - t0, **kw)

    for p, reason in ((state.p, "start_in_obstacle"), (goal, "goal_in_obstacle")):
        if grid.is_occupied(p):
            return result(None, 0, "infeasible", reason)
    ts = config.ctrl_pt_spacing / v_max * config.ts_factor       # EGO's knot span
    target, is_goal = planner_geometry.local_target(state.p, goal, grid, config.horizon,
                                                    config.dist0 if config.extras else 0.0)
    v_end = np.zeros(2) if is_goal else \
        (goal - target) / np.linalg.norm(goal - target) * config.ctrl_pt_spacing / ts
    if np.linalg.norm(target - state.p) < 0.5 * grid.resolution and np.linalg.norm(state.v) < 1e-3:
        return result(np.repeat(state.p[None], 7, axis=0), ts, "ok", "at_goal", local_target=target)
    return plan_to_target(state, target, is_goal, v_end, ts, grid, v_max, a_max, previous,
                          config, result)


def plan_to_target(state: PlanState, target, is_goal: bool, v_end, ts: float,
                   grid: OccupancyGrid, v_max: float, a_max: float, previous, config,
                   result) -> PlanResult:
    """:func:`replan`'s optimisation toward its local ``target`` (2,), ending at ``v_end``
    (2,) (zero at the goal): the initial path (EGO III-A), :func:`rebound_stage` on it (with
    ``config.extras``, once more from the shortened A* path if that fails), then
    :func:`reallocation_stage`. ``result(Q, ts, status, reason, counts, **kw)`` makes the
    PlanResult (Q None: an emergency stop)."""
    counts, history = Counts(), []
    try:
        for attempt in ("initial", "astar")[:1 + config.extras]:
            if attempt == "initial":
                prev = previous.trajectory if previous and previous.status == "ok" else None
                path = planner_geometry.reference_path(state.p, target, prev,
                                                       config.previous_max_offset)
            elif (path := planner_geometry.astar_reference(state.p, target, grid,
                                                           config)) is None:
                break
            Q = planner_geometry.initial_spline(state, target, v_end, path, ts,
                                                config.ctrl_pt_spacing / ts,
                                                a_max / config.ts_factor,
                                                fix_end=is_goal).control_points
            # toward an intermediate target the end is free (ours: a fixed one can force a hook)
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
