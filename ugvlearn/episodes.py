"""One episode of the env with a given policy, and what it is scored against.

Read :func:`rollout` first: ``policy(obs) -> action`` driven through a
:class:`~ugvlearn.env.ParamControlEnv` episode, its trace kept as an :class:`EpisodeResult`
(what ``ugvlearn.evaluate`` and the figures read). Then the fixed settings the paper compares
with (:class:`FixedParamPolicy`, the baseline (1.5 m/s, 6 m/s^2) among them, in the env of
:func:`fixed_setting_config`) and :func:`travel_score`, the per-map score of a success.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ugvlearn.env import EnvConfig, ParamControlEnv, params_to_action


def travel_score(world_map, time: float, v_limit: float) -> float:
    """``(d / v_limit) / t``: the time the straight start-goal distance d of ``world_map``
    takes at ``v_limit`` m/s, over the travel time ``t`` s (1.0: the physical limit); the
    per-map score of ``ugvlearn.evaluate`` for a success."""
    d = float(np.linalg.norm(world_map.goal - world_map.start))
    return (d / v_limit) / max(time, 1e-9)


FIXED_SETTING_IGNORES = ("obs_size", "obs_resolution", "heading_horizon", "plan_horizon",
                         "plan_grip", "reward_collision", "reward_progress", "info_timing",
                         "v_max_levels", "verdict_levels")
"""The :class:`EnvConfig` fields a fixed (v_max, a_max) or a rule (``ugvlearn.rules``) does
not depend on: it reads no observation and no reward (a rule calls the probe itself), and
chooses its own v_max, never snapped to ``v_max_levels`` (the baseline's 1.5 m/s would become
2.5). The one place that says so: :func:`fixed_setting_config` resets them, and
``evaluate.cache_key`` leaves them out (policies with other observations share results)."""


ACTION_RANGES = ("v_max_range", "a_max_range")
"""The fields that decode an action: a fixed setting (or a rule) is decoded with their
defaults, so that an agent trained on a narrower range (say v_max in [3.0, 4.5]) is compared
with the baseline's 1.5 m/s, not with 1.5 clipped to 3.0."""


def fixed_setting_config(config: EnvConfig) -> EnvConfig:
    """The env a fixed setting (or a rule) drives in: ``config`` with every field of
    :data:`FIXED_SETTING_IGNORES` and :data:`ACTION_RANGES` at its default: no ``o_plan`` or
    ``o_verdict`` (so no probe call per step: it never changes the drive,
    ``tests/test_env.py``), no v_max levels, no timing, the paper's action ranges."""
    default = EnvConfig()
    return replace(config, **{k: getattr(default, k)
                              for k in FIXED_SETTING_IGNORES + ACTION_RANGES})


@dataclass(frozen=True)
class FixedParamPolicy:
    """A policy that always asks for the same (v_max, a_max); the paper's baseline is
    (1.5 m/s, 6.0 m/s^2)."""

    v_max: float = 1.5
    """Fixed maximum velocity, m/s."""
    a_max: float = 6.0
    """Fixed maximum acceleration, m/s^2."""
    config: EnvConfig = field(default_factory=EnvConfig)
    """The env config whose action ranges define the mapping."""

    def __call__(self, obs=None) -> np.ndarray:
        """(2,) float32 action in [-1, 1] (``obs`` is ignored)."""
        return params_to_action(self.v_max, self.a_max, self.config)


@dataclass
class EpisodeResult:
    """Outcome of one episode.

    Attributes:
        outcome: "goal", "collision" or "timeout". steps: env steps. time: simulated seconds.
        ret: undiscounted return. trace: (k, 6) per 50 Hz step, the columns of
        ``world.TRACE_COLUMNS``: ``[t, x, y, yaw, v, yaw_rate]``.
        actions: (steps, 2) the (v_max, a_max) applied.
        planner_times: (steps,) seconds spent in ``replan``.
    """

    outcome: str
    steps: int
    time: float
    ret: float
    trace: np.ndarray
    actions: np.ndarray
    planner_times: np.ndarray


def rollout(env: ParamControlEnv, policy, seed: int | None = None,
            options: dict | None = None) -> EpisodeResult:
    """Roll out ``policy(obs) -> action`` for one episode and collect its trace."""
    obs, _ = env.reset(seed=seed, options=options)
    done, ret, traces, acts, times = False, 0.0, [], [], []
    while not done:
        obs, r, term, trunc, info = env.step(policy(obs))
        ret += r
        done = term or trunc
        traces.append(env.last_drive.trace)
        acts.append((info["v_max"], info["a_max"]))
        times.append(info["planner_time_s"] or 0.0)
    outcome = "goal" if info["reached"] else "collision" if info["collided"] else "timeout"
    return EpisodeResult(outcome, env.steps, env.world.time, ret, np.vstack(traces),
                         np.array(acts), np.array(times))


def rollout_on_map(env: ParamControlEnv, policy, map_seed: int, n_obstacles: int,
                   family: str = "scatter") -> EpisodeResult:
    """:func:`rollout` on the map ``map_seed`` of ``family`` (a held-out set's map:
    ``families.family_seeds``), as ``ugvlearn.evaluate`` drives it and its figures redraw it:
    the env's own seed is the map seed mod 2**31."""
    return rollout(env, policy, seed=int(map_seed) % 2**31,
                   options={"map_seed": int(map_seed), "n_obstacles": n_obstacles,
                            "family": family})
