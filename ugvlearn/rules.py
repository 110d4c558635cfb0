"""Hand-written v_max rules: the comparators a learned policy has to beat.

Read first :meth:`ugvlearn.env.ParamControlEnv.probe`: the plan the planner makes from the
rover's current state at full speed (the top of ``v_max_range``, the bottom of
``a_max_range``), which is what the agent's third observation channel ``o_plan`` draws
(``EnvConfig.plan_horizon > 0``). Each rule here asks the planner that same question -- is
full speed safe from here? -- and answers it by hand, with a test a student can read::

    safe(plan) = plan.status == "ok"  and  max_{0 <= t <= 2 s} |v x a| / |v|  <=  GRIP_MARGIN

(the tyres give mu g = 3.4 m/s^2; GRIP_MARGIN = 3.0 is a little under). The rules:

  probe-2.5     4.5 m/s if safe(probe) else 2.5 m/s: one planner call per step, the probe
  probe-levels  the same at the agent's own action set: the highest of the env's
                ``v_max_levels`` if safe(probe), else the lowest (laptop preset: 4.0 / 2.5).
                Same information as the agent, same choices, written by hand
  replan        the fastest of ``CANDIDATES`` (4.5 / 3.5 / 2.5 / 1.5 m/s) whose own plan is
                safe: up to 4 planner calls per step, a stronger reference than one probe

Every rule commands a_max at the bottom of ``a_max_range`` (6 m/s^2, what the probe plans
with). A rule is a callable ``rule(env) -> v_max`` that reads the env only through its public
planner calls (``env.probe()``, ``env.plan_from_here(v_max, a_max)``): the rover's measured
state, its *known* map and the plan it follows, nothing the agent could not know. One
difference remains: a rule tests the probe's first 2 s whole, while the agent's 8.4 m window
shows the 4.2 m ahead (at 4.5 m/s the 2 s probe is 9 m long). :class:`RulePolicy` makes a rule
a ``policy(obs) -> action`` that ``episodes.rollout`` and ``ugvlearn evaluate`` run like the
trained policy. :func:`prior_table` writes a rule as the table of a prior an agent starts
from and is pulled back to (``SACConfig.prior_table``, ``ugvlearn.rule_prior``).

They come from ``benchmarks/bench_adaptive.py`` (its 2026-12-12 results in
``benchmarks/RESULTS.md``), which keeps the rules that are not comparators: the nearest obstacle,
the followed plan, the visible stretch, and the rollout oracles that simulate ahead.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ugvlearn import probe
from ugvlearn.env import EnvConfig, params_to_action
from ugvlearn.probe import probe_limits

GRIP_MARGIN = 3.0
"""Lateral acceleration (m/s^2) a safe plan stays under: a little under mu g = 3.4."""
SAFE_HORIZON = 2.0
"""Seconds of a plan, from its start, that :func:`plan_is_safe` tests."""
CANDIDATES = (4.5, 3.5, 2.5, 1.5)
"""The speeds (m/s) ``replan`` tries, fastest first."""


def plan_is_safe(plan) -> bool:
    """A planner result is "ok" and under ``GRIP_MARGIN`` of lateral acceleration for its
    first ``SAFE_HORIZON`` seconds (:func:`ugvlearn.probe.plan_is_safe`: what the agent's
    ``o_verdict`` channel shows when the env's ``plan_grip`` and ``plan_horizon`` are these)."""
    return probe.plan_is_safe(plan, GRIP_MARGIN, SAFE_HORIZON)


@dataclass(frozen=True)
class ProbeRule:
    """v_max = ``fast`` where the probe (the plan at full speed) is safe, else ``slow``."""

    name: str
    """The rule's name in tables (``rule <name>``) and in ``evaluate``'s cache key."""
    fast: float = 4.5
    """v_max (m/s) where ``plan_is_safe(env.probe())``."""
    slow: float = 2.5
    """v_max (m/s) elsewhere."""
    version: ClassVar[int] = 1
    """Raised whenever the rule decides differently (a new cache key)."""

    def __call__(self, env) -> float:
        """v_max (m/s) from the env's current state: one planner call."""
        return self.fast if plan_is_safe(env.probe()) else self.slow

    def verdict_speeds(self, levels: tuple, v_probe: float) -> tuple:
        """(K + 1,) v_max (m/s) for each verdict outcome (:func:`prior_table`): ``fast``
        where the first band is safe, ``slow`` elsewhere. The first level must be the probe's
        speed ``v_probe`` (then band 0 is the probe's verdict)."""
        if not levels or levels[0] != v_probe:
            raise ValueError(f"{self.name} as a prior needs the probe's speed {v_probe} as "
                             f"the first verdict level; got {levels}")
        return (self.fast,) + (self.slow,) * len(levels)


@dataclass(frozen=True)
class ReplanRule:
    """v_max = the fastest of ``candidates`` whose plan from here is safe (else the
    slowest)."""

    name: str = "replan"
    """The rule's name in tables (``rule <name>``) and in ``evaluate``'s cache key."""
    candidates: tuple = CANDIDATES
    """Speeds (m/s) to try, fastest first."""
    version: ClassVar[int] = 1
    """Raised whenever the rule decides differently (a new cache key)."""

    def __call__(self, env) -> float:
        """v_max (m/s) from the env's current state: one planner call per candidate tried."""
        a_max = probe_limits(env.config)[1]
        for v in self.candidates:
            if plan_is_safe(env.plan_from_here(v, a_max)):
                return v
        return self.candidates[-1]

    def verdict_speeds(self, levels: tuple, v_probe: float) -> tuple:
        """(K + 1,) v_max (m/s) for each verdict outcome (:func:`prior_table`): the k-th
        level where its band is the first safe one, the slowest candidate where none is. The
        levels must be the first candidates, fastest first."""
        if not levels or levels != self.candidates[:len(levels)]:
            raise ValueError(f"{self.name} as a prior needs verdict_levels among its first "
                             f"candidates {self.candidates}; got {levels}")
        return (*levels, self.candidates[-1])


PROBE_2_5 = ProbeRule("probe-2.5", fast=4.5, slow=2.5)
"""Full speed unless the probe fails, then 2.5 m/s (``benchmarks/RESULTS.md``, 2026-12-12)."""
REPLAN = ReplanRule()
"""The stronger reference: the fastest candidate whose own plan is safe."""


def levels_rule(config: EnvConfig) -> ProbeRule:
    """``probe-levels``: :data:`PROBE_2_5` at the agent's action set, the highest and lowest
    of ``config.v_max_levels`` (at least two) for the fast and the slow speed."""
    if len(config.v_max_levels) < 2:
        raise ValueError(f"probe-levels needs two v_max levels; got {config.v_max_levels}")
    return ProbeRule("probe-levels", fast=float(max(config.v_max_levels)),
                     slow=float(min(config.v_max_levels)))


def comparators(config: EnvConfig) -> tuple:
    """The rules a policy trained in ``config`` is compared with: probe-2.5, probe-levels
    (only when ``config`` has ``v_max_levels``: the agent's own speeds) and replan."""
    levels = (levels_rule(config),) if len(config.v_max_levels) >= 2 else ()
    return (PROBE_2_5, *levels, REPLAN)


def prior_table(rule, config: EnvConfig) -> tuple:
    """``rule`` as the table of a prior (``SACConfig.prior_table``, ``ugvlearn.rule_prior``):
    row k its action where the plan at the k-th of ``config.verdict_levels`` is the first
    safe one, the last row where none is; a_max the probe's. The rule's choice must be a
    function of the verdicts (``verdict_speeds``: tests/test_rules.py drives both rules so)."""
    v_probe, a_max = probe_limits(config)
    speeds = rule.verdict_speeds(tuple(float(v) for v in config.verdict_levels), v_probe)
    return tuple(tuple(round(float(u), 6) for u in params_to_action(v, a_max, config))
                 for v in speeds)


def rule_key(rule) -> list:
    """What identifies a rule's decisions (JSON): its class, version and fields (name
    included)."""
    return [type(rule).__name__, rule.version, dataclasses.asdict(rule)]


@dataclass(frozen=True)
class RulePolicy:
    """A rule as ``policy(obs) -> action`` for one episode of ``env``: the observation is
    ignored, the rule reads the env's state, and a_max is the probe's (the bottom of
    ``a_max_range``)."""

    rule: object
    """``rule(env) -> v_max`` (m/s), e.g. :data:`PROBE_2_5`."""
    env: object
    """The :class:`~ugvlearn.env.ParamControlEnv` the episode runs in."""

    def __call__(self, obs=None) -> np.ndarray:
        """(2,) float32 action in [-1, 1]."""
        config = self.env.config
        return params_to_action(self.rule(self.env), probe_limits(config)[1], config)
