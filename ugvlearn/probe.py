"""The probe: the plan the planner would make from here at full speed, drawn for the agent
(``o_plan``) and judged for it (``o_verdict``).

Read :func:`o_plan` first, then :func:`plan_is_safe` and :func:`o_verdict`. The env
(``ugvlearn.env``) puts what they return into its observation, the deploy loop
(``ugvlearn.autopilot.drive.loop``) into the same observation on the vehicle, and the
hand-written rules (``ugvlearn.rules``) ask the same planner the same question: is full speed
safe from here? Not in the paper (see ``EnvConfig.plan_horizon`` and ``verdict_levels``).

``config`` is an :class:`ugvlearn.env.EnvConfig` throughout; a plan is a planner
``PlanResult`` (``.status``, ``.trajectory`` with ``.position(t)``, ``.velocity(t)``,
``.acceleration(t)``, ``.duration``).
"""

from __future__ import annotations

import functools

import numpy as np

from ugvlearn import guided


def planned_limits(v_max: float, a_max: float, config) -> tuple[float, float]:
    """The (v_max, a_max) the planner gets for the chosen ones: as chosen on the "px4"
    vehicle; on "ardupilot", capped by :func:`guided.ardupilot_caps` as the drive caps them."""
    if config.vehicle != "ardupilot":
        return v_max, a_max
    v_cap, a_cap = guided.ardupilot_caps(config.autopilot, config.world.sensing_range)
    return min(v_max, v_cap), min(a_max, a_cap)


def probe_limits(config) -> tuple[float, float]:
    """The (v_max, a_max) of the probe that ``o_plan`` draws: full speed, the top of
    ``v_max_range``, at the bottom of ``a_max_range`` (as the vehicle allows:
    :func:`planned_limits`)."""
    return planned_limits(config.v_max_range[1], config.a_max_range[0], config)


def lateral_acceleration(traj, t: np.ndarray) -> np.ndarray:
    """|v x a| / |v| (m/s^2) of a trajectory at the times ``t`` (k,) s: (k,); ``traj`` has
    ``.velocity(t)`` and ``.acceleration(t)`` ((k,) -> (k, 2))."""
    v, a = traj.velocity(t), traj.acceleration(t)
    return np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / \
        np.maximum(np.linalg.norm(v, axis=1), 1e-6)


def plan_trace(traj, config, dt: float = 0.1):
    """What ``o_plan`` draws of a trajectory: its positions (k, 2) from its start to
    ``plan_horizon`` seconds (clipped to its duration) every ``dt`` seconds, and a value
    (k-1,) per segment: +1, or -1 where ``config.plan_grip > 0`` and the lateral acceleration
    ``|v x a| / |v|`` at either end of the segment exceeds it."""
    t1 = min(config.plan_horizon, traj.duration)
    t = np.append(np.arange(0.0, t1, dt), t1)
    values = np.ones(len(t) - 1)
    if config.plan_grip > 0:
        over = lateral_acceleration(traj, t) > config.plan_grip
        values[over[:-1] | over[1:]] = -1.0
    return traj.position(t), values


def probe_trace(result, config):
    """``o_plan`` of a probe (a planner ``PlanResult``): :func:`plan_trace` of its
    trajectory, all -1 if its status is not "ok"."""
    points, values = plan_trace(result.trajectory, config)
    return points, values if result.status == "ok" else -np.ones_like(values)


def o_plan(config, probe):
    """What the third channel draws, shared by :class:`ParamControlEnv` and the deploy loop
    (``ugvlearn.autopilot.drive.loop``): None without ``plan_horizon``, else the
    :func:`probe_trace` of ``probe()``, a callable that plans at :func:`probe_limits` from
    here (called only then)."""
    if config.plan_horizon <= 0:
        return None
    return probe_trace(probe(), config)


def peak_lateral_acceleration(traj, t0: float, horizon: float) -> float:
    """The largest :func:`lateral_acceleration` (m/s^2) of a trajectory over [t0, t0 +
    horizon] s (clipped to its ``.duration``), sampled at 40 times."""
    t = np.linspace(t0, min(t0 + horizon, traj.duration), 40)
    return float(np.max(lateral_acceleration(traj, t)))


def plan_is_safe(result, grip: float, horizon: float) -> bool:
    """A planner result is "ok" and its lateral acceleration stays under ``grip`` (m/s^2)
    for its first ``horizon`` seconds."""
    return result.status == "ok" and \
        peak_lateral_acceleration(result.trajectory, 0.0, horizon) <= grip


def o_verdict(config, plan_at):
    """What the verdict channel holds, shared by :class:`ParamControlEnv` and the deploy loop:
    None without ``verdict_levels``, else (K,) float, +1 where the plan ``plan_at(v)`` at each
    of the K levels v is :func:`plan_is_safe` (``plan_grip``, ``plan_horizon``), else -1.
    ``plan_at(v)`` plans from here at :func:`planned_limits` ``(v, a_max_range[0])``."""
    if not config.verdict_levels:
        return None
    return np.array([1.0 if plan_is_safe(plan_at(v), config.plan_grip, config.plan_horizon)
                     else -1.0 for v in config.verdict_levels])


def probe_plans(config, plan):
    """``plan_at(v)`` for :func:`o_verdict`, remembered per speed, from ``plan(v_max, a_max)``
    (a planner call from here), and the probe of :func:`o_plan` as ``plan_at``'s top speed:
    one planner call for both. Returns (probe, plan_at), two callables."""
    plan_at = functools.cache(
        lambda v: plan(*planned_limits(v, config.a_max_range[0], config)))
    return (lambda: plan_at(config.v_max_range[1])), plan_at
