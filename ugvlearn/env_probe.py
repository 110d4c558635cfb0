"""The probe of ``EnvConfig.plan_horizon``, beside :mod:`ugvlearn.env`: the plan at full speed
that the third observation channel ``o_plan`` draws. Shared by
:class:`~ugvlearn.env.ParamControlEnv` and the deploy loop (``ugvlearn.drive``); ``env``
re-exports every name.

Read :func:`plan_trace` first: a trajectory's first ``plan_horizon`` seconds, marked -1 where
its lateral acceleration ``|v x a| / |v|`` exceeds ``plan_grip``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ugvlearn.env import EnvConfig


def probe_limits(config: EnvConfig) -> tuple[float, float]:
    """The (v_max, a_max) of the probe that ``o_plan`` draws: full speed, the top of
    ``v_max_range``, at the bottom of ``a_max_range``."""
    return config.v_max_range[1], config.a_max_range[0]


def plan_trace(traj, config: EnvConfig, dt: float = 0.1):
    """What ``o_plan`` draws of a trajectory: its positions (k, 2) from its start to
    ``plan_horizon`` seconds (clipped to its duration) every ``dt`` seconds, and a value
    (k-1,) per segment: +1, or -1 where ``config.plan_grip > 0`` and the lateral acceleration
    ``|v x a| / |v|`` at either end of the segment exceeds it."""
    t1 = min(config.plan_horizon, traj.duration)
    t = np.append(np.arange(0.0, t1, dt), t1)
    values = np.ones(len(t) - 1)
    if config.plan_grip > 0:
        v, a = traj.velocity(t), traj.acceleration(t)
        lateral = np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / \
            np.maximum(np.linalg.norm(v, axis=1), 1e-6)
        over = lateral > config.plan_grip
        values[over[:-1] | over[1:]] = -1.0
    return traj.position(t), values


def probe_trace(result, config: EnvConfig):
    """``o_plan`` of a probe (a planner ``PlanResult``): :func:`plan_trace` of its
    trajectory, all -1 if its status is not "ok"."""
    points, values = plan_trace(result.trajectory, config)
    return points, values if result.status == "ok" else -np.ones_like(values)


def o_plan(config: EnvConfig, probe):
    """What the third channel draws, shared by :class:`ParamControlEnv` and the deploy loop
    (``ugvlearn.drive``): None without ``plan_horizon``, else the :func:`probe_trace` of
    ``probe()``, a callable that plans at :func:`probe_limits` from here (called only then)."""
    if config.plan_horizon <= 0:
        return None
    return probe_trace(probe(), config)
