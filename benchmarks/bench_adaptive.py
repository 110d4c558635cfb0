"""How much can *any* state-dependent choice of v_max gain over a fixed one in this world?

    python benchmarks/bench_adaptive.py [--maps 50] [--set test] [--workers 2]
    python benchmarks/bench_adaptive.py --preset ardupilot --set val --maps 60 --fixed 3 4 4.5 \
        --rules rollout-known --candidates 4.0 2.5     # the ArduPilot vehicle, at its levels
    python benchmarks/bench_adaptive.py --preset ardupilot ... \
        --override env.autopilot.ATC_ACCEL_MAX=5       # a field of the preset, as train --set
    python benchmarks/bench_adaptive.py --preset ardupilot --set gaps-val --maps 30 ...
                                                       # another family's set (ugvlearn.families)

Before asking a learned policy to beat every fixed setting (issue 6), this measures what
hand-written rules get on the same held-out maps and env as ``ugvlearn evaluate`` (laptop
preset, 250 obstacles, a_max 6 throughout), with the same score (success-weighted travel
time, 1.0 = the straight distance at 4.5 m/s):

  fixed v        the planner with constant v_max (the baseline is 1.5)
  nearest        v_max from the distance to the nearest *known* obstacle: 1.5 m/s at
                 <= 0.6 m, 4.5 m/s at >= 2 m, linear between
  plan           4.5 m/s unless the plan being followed asks, within the next 1.5 s, for a
                 lateral acceleration above 3 m/s^2 (the tyres give 3.4): then 2.5 m/s
  replan         the fastest of 4.5 / 3.5 / 2.5 / 1.5 m/s whose new plan is "ok" and
                 stays under 3 m/s^2 lateral for 2 s (one planner call per candidate)
  probe-v        4.5 m/s if the plan at 4.5 m/s passes replan's test, else v: what the
                 ``o_plan`` channel shows (the probe; one planner call)
  probe-levels   the same at the laptop preset's two speeds, 4.0 / 2.5 m/s

replan, probe-2.5 and probe-levels live in ``ugvlearn.rules`` (``ugvlearn evaluate`` compares
policies with them); the others are this benchmark's.
  visible        replan's v, capped so that the rover could stop inside the stretch of its
                 plan the sensor sees free *now* (within range, not behind a known obstacle)
  rollout-known  an oracle that *simulates* each candidate 2 steps ahead (then 3 steps at
                 1.5 m/s) on a copy of the env whose world is only the known map, and takes
                 the fastest that does not crash: the best use of what the rover knows
  rollout-true   the same on the true map: it sees obstacles the sensor has not seen yet
                 (an upper bound no policy can reach)

The rules only read the env's state; they are not policies a rover could run as such (rollouts need
a simulator), but they show whether the information to beat fixed settings is there, and where the
remaining failures come from. The first runs (2026-12-12) also ran these rules with a forward depth
camera (87 deg field of view, line of sight; ``--camera``, removed with camera sensing after commit
08f2ded).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ugvlearn import families, rules, train
from ugvlearn.env import ParamControlEnv, params_to_action
from ugvlearn.episodes import fixed_setting_config, travel_score
from ugvlearn.grid import OccupancyGrid
from ugvlearn.probe import peak_lateral_acceleration
from ugvlearn.rules import CANDIDATES, GRIP_MARGIN


def preset_env(preset: str = "laptop", overrides=()):
    """The preset's world (with ``key=value`` overrides, as ``ugvlearn train --set``). The rules
    read no observation (they call env.probe() themselves) and choose v_max themselves, so
    they drive in the env of a fixed setting (no levels)."""
    return dataclasses.replace(fixed_setting_config(train.make_config(preset, overrides).env),
                               n_obstacles=250)


def rule_nearest(env) -> float:
    known, res = env.world.known.occupied, env.world.map.grid.resolution
    ix, iy = (env.world.state.p / res).astype(int)
    r = int(2.0 / res) + 1
    y0, x0 = max(iy - r, 0), max(ix - r, 0)
    yy, xx = np.nonzero(known[y0:iy + r + 1, x0:ix + r + 1])
    d = 2.0 if len(yy) == 0 else float(np.hypot((yy + y0 - iy) * res,
                                                (xx + x0 - ix) * res).min())
    return 1.5 + 3.0 * float(np.clip((d - 0.6) / 1.4, 0, 1))


def rule_plan(env) -> float:
    if env.plan is None:
        return 4.5
    tc = env.world.tracker.clock
    traj = env.plan.trajectory
    if tc < traj.duration and peak_lateral_acceleration(traj, tc, 1.5) > GRIP_MARGIN:
        return 2.5
    return 4.5


def _survives(env, v: float, known_only: bool) -> bool:
    e = copy.deepcopy(env)
    if known_only:  # the world becomes what the rover knows: no surprises
        g = OccupancyGrid(e.world.known.occupied.copy(), e.world.map.grid.resolution,
                          e.world.map.grid.origin)
        e.world.set_truth(g)
    for u in (v, v, 1.5, 1.5, 1.5):
        _, _, term, trunc, info = e.step(params_to_action(u, 6.0, e.config))
        if info["collided"]:
            return False
        if term or trunc:
            return True
    return True


def visible_free_distance(env, reach: float = 6.0) -> float:
    """Arc length (m) along the plan ahead that the sensor sees *now* as free: the first
    point of the plan that is out of range or behind a known obstacle (ray sampled every half
    cell) ends it."""
    w = env.world
    p, yaw, res = w.state.p, w.state.yaw, w.map.grid.resolution
    if env.plan is None:
        ahead = p + np.outer(np.linspace(0, reach, 31), [np.cos(yaw), np.sin(yaw)])
    else:
        traj = env.plan.trajectory
        t = np.linspace(w.tracker.clock, traj.duration, 60)
        ahead = np.vstack([p, traj.position(t)])
    seg = np.linalg.norm(np.diff(ahead, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    c = w.config
    occ = w.known.occupied
    for q, sq in zip(ahead[1:], s[1:]):
        rel = q - p
        d = float(np.hypot(*rel))
        if d > c.sensing_range:
            return float(sq)
        ray = p + np.outer(np.linspace(0, 1, max(2, int(d / (0.5 * res)) + 1)), rel)
        cells = np.clip((ray / res).astype(int), 0, [occ.shape[1] - 1, occ.shape[0] - 1])
        if occ[cells[:, 1], cells[:, 0]].any():
            return float(sq)
        if sq >= reach:
            break
    return float(s[-1])


def rule_visible(env, margin: float = 0.5, tau: float = 0.4, brake: float = 3.0) -> float:
    """The replan rule's v, but at most the v that stops inside the plan's visible free
    stretch (minus ``margin`` m) when braking at ``brake`` m/s^2 after ``tau`` s:
    v tau + v^2 / (2 brake) = d.  Clipped to 1.5-4.5 m/s."""
    d = max(visible_free_distance(env) - margin, 0.0)
    v = brake * (-tau + math.sqrt(tau ** 2 + 2 * d / brake))
    return min(float(np.clip(v, 1.5, 4.5)), rules.REPLAN(env))


def rule_rollout(env, known_only: bool, candidates=CANDIDATES) -> float:
    """The fastest of ``candidates`` (fastest first) that :func:`_survives`."""
    for v in candidates:
        if _survives(env, v, known_only):
            return v
    return candidates[-1]


RULES = {"nearest": rule_nearest, "plan": rule_plan, "replan": rules.REPLAN,
         "probe-2.5": rules.PROBE_2_5,
         "probe-3.5": rules.ProbeRule("probe-3.5", fast=4.5, slow=3.5),
         "probe-levels": rules.levels_rule(train.make_config("laptop").env),
         "visible": rule_visible,
         "rollout-known": lambda env: rule_rollout(env, True),
         "rollout-true": lambda env: rule_rollout(env, False)}


def episode(job) -> tuple[bool, float, float, float]:
    """(reached, travel time, score, mean v_max) of one rule on one map of ``family``."""
    seed, family, rule, config, candidates = job
    env = ParamControlEnv(config)
    env.reset(seed=int(seed) % 2**31,
              options={"map_seed": int(seed), "n_obstacles": 250, "family": family})
    done, vs = False, []
    while not done:
        if isinstance(rule, float):
            v = rule
        elif rule.startswith("rollout-"):
            v = rule_rollout(env, rule == "rollout-known", candidates)
        else:
            v = RULES[rule](env)
        vs.append(v)
        _, _, term, trunc, info = env.step(params_to_action(v, 6.0, config))
        done = term or trunc
    ok = bool(info["reached"])
    score = travel_score(env.world.map, env.world.time, config.v_max_range[1])
    return ok, env.world.time, score if ok else 0.0, float(np.mean(vs))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=50)
    ap.add_argument("--set", default="test",
                    help="held-out map set of any family (families.family_sets)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fixed", type=float, nargs="*", default=[1.5, 2.0, 2.5, 3.0, 3.5, 4.0,
                                                               4.5])
    ap.add_argument("--rules", nargs="*", default=list(RULES))
    ap.add_argument("--preset", default="laptop", help="whose env (train.PRESETS)")
    ap.add_argument("--candidates", type=float, nargs="+", default=list(CANDIDATES),
                    help="the speeds the rollout rules try, fastest first")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                    help="a field of the preset's config, e.g. env.autopilot.ATC_ACCEL_MAX=5")
    args = ap.parse_args(argv)
    config = preset_env(args.preset, args.override)
    candidates = tuple(sorted(args.candidates, reverse=True))
    seeds = families.family_seeds(args.set, args.maps)       # KeyError for an unknown set
    family = families.family_sets()[args.set][0]
    print(f"{args.maps} maps of set {args.set!r} (family {family}), a_max 6, sensing all around, "
          f"the {args.preset} preset's env (vehicle {config.vehicle}); rollouts try "
          f"{', '.join(f'{v:g}' for v in candidates)} m/s")
    print("| rule | success | travel time of successes (s) | score | mean v_max |")
    print("|---|---|---|---|---|")
    with ProcessPoolExecutor(args.workers) as pool:
        for rule in [float(v) for v in args.fixed] + list(args.rules):
            out = list(pool.map(episode, [(s, family, rule, config, candidates) for s in seeds],
                                chunksize=2))
            ok = np.array([o[0] for o in out])
            t = np.array([o[1] for o in out])
            name = f"fixed {rule:g}" if isinstance(rule, float) else rule
            print(f"| {name} | {ok.mean():.0%} | {t[ok].mean():.2f} | "
                  f"{np.mean([o[2] for o in out]):.3f} | {np.mean([o[3] for o in out]):.2f} |",
                  flush=True)


if __name__ == "__main__":
    main()
