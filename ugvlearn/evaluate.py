"""The paper's comparison (the paper's §V, Fig. 7-8): the learned policy against fixed
(v_max, a_max) on held-out maps, with a table, paired confidence intervals and figures.

Methods compared on the *same* maps (never seen in training, densest curriculum level):

* ``policy``: the trained actor, deterministic actions (tanh of the mean);
* ``fixed v,a``: the planner with constant limits, the paper's baseline (1.5, 6.0) among them,
  over a grid of v_max x a_max (8 x 3 by default). The *best fixed setting* is the one with
  the highest mean score on the evaluated maps (ties: the first in grid order, lower v_max
  then lower a_max): chosen on the very maps it is compared on, so it flatters the fixed
  settings, not the policy;
* ``rule <name>``: the hand-written rules of :mod:`ugvlearn.rules` (``probe-2.5``,
  ``probe-levels`` when the env has ``v_max_levels``, ``replan``), which ask the planner the
  question of the agent's probe channel (``include_rules``; ``ugvlearn evaluate`` and
  ``ugvlearn demo`` run them by default, ``ugvlearn train``'s evaluation does not).

Per method: success / collision / timeout rates, mean travel time and mean speed of the
successful runs, and the success-weighted travel time score (SPL-style)::

    score_j = (d_j / v_limit) / t_j  if map j was reached, else 0;   score = mean_j score_j

where d_j is the straight start-goal distance and v_limit = 4.5 m/s the top of the action
range, so 1.0 is the physical limit. Differences of two methods are *paired* over maps:
mean_j (score_j^A - score_j^B) with a 95 % Student-t interval (within [-1, 1]; none on fewer
than 3 maps); the policy is paired with the baseline, the best fixed setting and every rule.

Fixed-setting and rule results do not depend on the policy; they are cached (``cache_dir``)
under a key made of the env configuration, the map seeds and the method (for a rule: its
name, version and parameters, :func:`ugvlearn.rules.rule_key`), so a second evaluation on
the same maps only runs the policy.

Read :func:`evaluate` first (what ``ugvlearn evaluate`` and ``train`` call), then
:func:`run_method` (one method on every map, cached), :func:`episode_metrics`, :func:`summarize`
and :func:`paired_ci`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import uuid
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy import stats

from ugvlearn.env import EnvConfig, ParamControlEnv
from ugvlearn.episodes import (
    FIXED_SETTING_IGNORES,
    FixedParamPolicy,
    fixed_setting_config,
    rollout_on_map,
    travel_score,
)
from ugvlearn.families import family_seeds, family_sets
from ugvlearn.fast.agent import load_agent
from ugvlearn.plumbing.progress import progress_bar
from ugvlearn.plumbing.tables import pipe_table
from ugvlearn.rules import RulePolicy, comparators, rule_key
from ugvlearn.sac import EpisodePolicy, SACAgent


@dataclass
class EvalConfig:
    """What ``ugvlearn evaluate`` compares, and on which maps."""

    maps: int = 200
    """Number of held-out maps."""
    eval_set: str = "test"
    """Name of the held-out map set (``families.family_sets()``: ``world.EVAL_SETS``, the
    paper's scatter, and the other families' own)."""
    n_obstacles: int = 250
    """Obstacles per map (the densest curriculum level)."""
    grid_v: tuple = (1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5)
    """v_max values of the fixed-parameter grid (m/s)."""
    grid_a: tuple = (6.0, 8.0, 10.0)
    """a_max values of the fixed-parameter grid (m/s^2)."""
    baseline: tuple = (1.5, 6.0)
    """The paper's baseline (v_max, a_max)."""
    workers: int = 2
    """Processes running episodes in parallel (``backend`` 'process')."""
    backend: str = "process"
    """Where episodes run: 'process' (a local process pool of ``workers``) or 'ray' (Ray
    tasks on the cluster ``ugvlearn.plumbing.raycluster.connect_ray`` joins; the same results)."""
    v_limit: float = 4.5
    """Speed defining score 1.0 (the top of the v_max range)."""
    figure_maps: int = 3
    """Maps whose trajectories and profiles are drawn (Fig. 7 and 8)."""


def fixed_name(v: float, a: float) -> str:
    return f"fixed {v:g},{a:g}"


def rule_name(rule) -> str:
    return f"rule {rule.name}"


# ============================================================================ episodes

_WORKER: dict = {}


def _init_worker(env_config: EnvConfig, policy_path: str | None) -> None:
    _WORKER["env"] = ParamControlEnv(env_config)
    _WORKER["agent"] = None
    if policy_path is not None:
        _WORKER["agent"] = load_agent(policy_path)


def episode_metrics(result, world_map, v_limit: float) -> dict:
    """One episode -> outcome, travel time, distance driven, mean speed, score."""
    d = float(np.linalg.norm(world_map.goal - world_map.start))
    xy = result.trace[:, 1:3]
    driven = float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
    ok = result.outcome == "goal"
    return {"outcome": result.outcome, "time": float(result.time), "distance": d,
            "driven": driven, "speed": driven / max(result.time, 1e-9),
            "score": travel_score(world_map, result.time, v_limit) if ok else 0.0,
            "mean_v_max": float(np.mean(result.actions[:, 0])),
            "mean_a_max": float(np.mean(result.actions[:, 1]))}


def _job(args) -> dict:
    method, seed, n_obstacles, family, v_limit = args
    env = _WORKER["env"]
    if method[0] == "fixed":
        policy = FixedParamPolicy(method[1], method[2], env.config)
    elif method[0] == "rule":
        policy = RulePolicy(method[1], env)
    else:
        policy = EpisodePolicy(_WORKER["agent"])
    result = rollout_on_map(env, policy, seed, n_obstacles, family)
    return episode_metrics(result, env.world.map, v_limit)


def run_method(env_config: EnvConfig, method: tuple, seeds, cfg: EvalConfig,
               policy_path: str | None = None, progress=None) -> list[dict]:
    """Metrics of ``method`` (("fixed", v, a), ("rule", rule) or ("policy",)) on every map
    seed, in order."""
    family = family_sets()[cfg.eval_set][0]
    jobs = [(method, int(s), cfg.n_obstacles, family, cfg.v_limit) for s in seeds]
    if cfg.backend not in ("process", "ray"):
        raise ValueError(f"unknown evaluation backend {cfg.backend!r}; known: process, ray")
    if policy_path is not None and (cfg.workers > 1 or cfg.backend == "ray"):
        SACAgent.load(policy_path)  # an unreadable file: a clear error here, not in a worker
    if cfg.backend == "ray":
        return _run_on_ray(env_config, jobs, policy_path, progress)
    if cfg.workers <= 1:
        _init_worker(env_config, policy_path)
        out = []
        for j in jobs:
            out.append(_job(j))
            if progress is not None:
                progress.update(1)
        return out
    with ProcessPoolExecutor(cfg.workers, initializer=_init_worker,
                             initargs=(env_config, policy_path)) as pool:
        out = []
        for m in pool.map(_job, jobs, chunksize=max(1, len(jobs) // (4 * cfg.workers))):
            out.append(m)
            if progress is not None:
                progress.update(1)
        return out


def _episode_chunk(env_config: EnvConfig, policy_bytes: bytes | None, jobs: list) -> list:
    """A Ray task: the episodes ``jobs`` in one worker, as ``_init_worker`` + ``_job`` do in
    the process pool. The policy comes as the bytes of its ``.npz`` (no shared filesystem
    needed)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        policy_path = None
        if policy_bytes is not None:
            policy_path = os.path.join(tmp, "policy.npz")
            with open(policy_path, "wb") as f:
                f.write(policy_bytes)
        _init_worker(env_config, policy_path)
        return [_job(j) for j in jobs]


def _run_on_ray(env_config: EnvConfig, jobs: list, policy_path: str | None, progress) -> list:
    """``run_method``'s episodes as Ray tasks, about four chunks per CPU of the cluster."""
    from ugvlearn.plumbing import raycluster

    ray = raycluster.connect_ray()
    policy_bytes = None
    if policy_path is not None:
        with open(policy_path, "rb") as f:
            policy_bytes = ray.put(f.read())
    cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    size = max(1, len(jobs) // (4 * cpus))
    chunks = [jobs[i:i + size] for i in range(0, len(jobs), size)]
    task = ray.remote(_episode_chunk).options(num_cpus=1, max_retries=3,
                                              runtime_env=raycluster.worker_runtime_env())
    refs = [task.remote(env_config, policy_bytes, c) for c in chunks]
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        if progress is not None:
            progress.update(len(ray.get(ready[0])))
    return [m for chunk in ray.get(refs) for m in chunk]


# ============================================================================ statistics


def summarize(metrics: list[dict]) -> dict:
    """Rates, means over successful runs, and the mean score of one method."""
    outcomes = np.array([m["outcome"] for m in metrics])
    ok = outcomes == "goal"
    times = np.array([m["time"] for m in metrics])
    speeds = np.array([m["speed"] for m in metrics])
    return {"n": len(metrics), "success": float(ok.mean()),
            "collision": float((outcomes == "collision").mean()),
            "timeout": float((outcomes == "timeout").mean()),
            "travel_time": float(times[ok].mean()) if ok.any() else float("nan"),
            "speed": float(speeds[ok].mean()) if ok.any() else float("nan"),
            "score": float(np.mean([m["score"] for m in metrics])),
            "mean_v_max": float(np.mean([m["mean_v_max"] for m in metrics])),
            "mean_a_max": float(np.mean([m["mean_a_max"] for m in metrics]))}


MIN_CI_SAMPLES = 3
"""Fewer samples than this get a mean and no interval: with two, Student's t_0.975 is 12.7
and the interval says nothing."""


def paired_ci(a, b, level: float = 0.95) -> tuple[float, float, float]:
    """Mean of the paired differences a - b of two scores in [0, 1] and its Student-t
    ``level`` interval (:func:`mean_ci`, within [-1, 1], the range a difference can take)."""
    return mean_ci(np.asarray(a, float) - np.asarray(b, float), level, bounds=(-1.0, 1.0))


def mean_ci(x, level: float = 0.95, bounds=(-math.inf, math.inf)) -> tuple[float, float, float]:
    """Mean of the samples ``x`` and its Student-t ``level`` interval, clipped to ``bounds``
    (lo, hi): the range the mean can take (a rate: (0, 1)). Clipping costs no coverage: a mean
    inside ``bounds`` is inside the interval exactly when it is inside the clipped one. With
    fewer than :data:`MIN_CI_SAMPLES` samples the interval is (nan, nan)."""
    d = np.asarray(x, float)
    mean = float(d.mean()) if d.size else float("nan")
    if d.size < MIN_CI_SAMPLES:
        return mean, float("nan"), float("nan")
    half = stats.t.ppf(0.5 + level / 2, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)
    return mean, float(max(mean - half, bounds[0])), float(min(mean + half, bounds[1]))


def travel_time_reduction(a: list[dict], b: list[dict]) -> float:
    """1 - mean time(a) / mean time(b) over the maps that both methods completed."""
    both = [(x["time"], y["time"]) for x, y in zip(a, b)
            if x["outcome"] == "goal" and y["outcome"] == "goal"]
    if not both:
        return float("nan")
    ta, tb = np.array(both).T
    return float(1 - ta.mean() / tb.mean())


# ============================================================================ the comparison


_KEY_WORLD_SENSOR = {"sensing_fov": 2 * math.pi, "line_of_sight": False}
"""The sensor fields ``world.WorldConfig`` had until camera sensing was removed (after commit
08f2ded), at the values of the all-around sensor that remains: the key still holds them, so
that caches written before (``ugvlearn/data/demo_results.json``) keep their names."""


def cache_key(env_config: EnvConfig, seeds, cfg: EvalConfig, method) -> str:
    """The name (16 hex digits) under which ``method``'s metrics on ``seeds`` are cached: a
    hash of the env fields it depends on, the seeds, the obstacle count, ``v_limit`` and the
    method (("fixed", v, a) as it is; ("rule", rule) as ``["rule", *rules.rule_key(rule)]``)."""
    world = {k: v for k, v in dataclasses.asdict(fixed_setting_config(env_config)).items()
             if k not in FIXED_SETTING_IGNORES}
    world["world"] = {**world["world"], **_KEY_WORLD_SENSOR}
    if not env_config.stall_steps:       # came later: keys without it stay as they were
        del world["stall_steps"]
    if env_config.vehicle == "px4":      # its keys stay as they were before "ardupilot" came
        del world["vehicle"], world["autopilot"]
        if env_config.clearance_margin == 0.0:
            del world["clearance_margin"]
    what = ["rule", *rule_key(method[1])] if method[0] == "rule" else list(method)
    blob = json.dumps([world, [int(s) for s in seeds],
                       cfg.n_obstacles, cfg.v_limit, what], sort_keys=True,
                      default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def fixed_methods(cfg: EvalConfig) -> dict:
    """{name: ("fixed", v, a)} for the grid of ``cfg`` and the baseline."""
    settings = [(v, a) for v in cfg.grid_v for a in cfg.grid_a]
    if tuple(cfg.baseline) not in settings:
        settings.append(tuple(cfg.baseline))
    return {fixed_name(v, a): ("fixed", float(v), float(a)) for v, a in settings}


def rule_methods(env_config: EnvConfig) -> dict:
    """{name: ("rule", rule)} for the comparators of a policy trained in ``env_config``
    (:func:`ugvlearn.rules.comparators`)."""
    return {rule_name(r): ("rule", r) for r in comparators(env_config)}


def cache_path(cache_dir: str | None, env_config: EnvConfig, seeds, cfg: EvalConfig,
               method) -> str | None:
    """``cache_dir/<cache_key>.json``, where ``method``'s metrics on ``seeds`` are cached
    (None without a cache)."""
    if cache_dir is None:
        return None
    return os.path.join(cache_dir, f"{cache_key(env_config, seeds, cfg, method)}.json")


def uncached(env_config: EnvConfig, methods: dict, seeds, cfg: EvalConfig,
             cache_dir: str | None) -> dict:
    """The ``methods`` ({name: method}) whose results are not in ``cache_dir``: the ones
    :func:`cached_results` will drive."""
    out = {}
    for name, method in methods.items():
        path = cache_path(cache_dir, env_config, seeds, cfg, method)
        if path is None or not os.path.exists(path):
            out[name] = method
    return out


def cached_results(env_config: EnvConfig, methods: dict, seeds, cfg: EvalConfig,
                   cache_dir: str | None, progress=None) -> dict:
    """{name: metrics list} of policy-free ``methods`` ({name: method}), each read from
    ``cache_dir/<cache_key>.json`` if there, else run in the env of a fixed setting
    (``episodes.fixed_setting_config``: no probe in the observation, no v_max levels) and
    cached. ``progress`` counts the episodes driven (a bar of :func:`uncached`'s episodes)."""
    run_env = fixed_setting_config(env_config)
    out = {}
    for name, method in methods.items():
        path = cache_path(cache_dir, env_config, seeds, cfg, method)
        if path is not None and os.path.exists(path):
            with open(path) as f:
                out[name] = json.load(f)
            continue
        out[name] = run_method(run_env, method, seeds, cfg, progress=progress)
        if path is not None:
            cache_store(path, out[name])
    return out


def cache_store(path: str, metrics: list[dict]) -> None:
    """Write one method's metrics to the cache file ``path`` (``<cache_dir>/<key>.json``)
    through a unique temp file: runs of a sweep may write one key at once."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.{uuid.uuid4().hex}.tmp"
    with open(tmp, "w") as f:
        json.dump(metrics, f)
    os.replace(tmp, path)


def fixed_results(env_config: EnvConfig, seeds, cfg: EvalConfig, cache_dir: str | None,
                  progress=None) -> dict:
    """{name: metrics list} for every fixed setting of the grid (and the baseline), cached."""
    return cached_results(env_config, fixed_methods(cfg), seeds, cfg, cache_dir, progress)


def rule_results(env_config: EnvConfig, seeds, cfg: EvalConfig, cache_dir: str | None,
                 progress=None) -> dict:
    """{name: metrics list} for every comparator rule (:func:`rule_methods`), cached."""
    return cached_results(env_config, rule_methods(env_config), seeds, cfg, cache_dir,
                          progress)


def compare(results: dict, cfg: EvalConfig) -> dict:
    """The table: a summary per method, paired score differences of the policy against the
    baseline, the best fixed setting (the highest mean score of the fixed settings in
    ``results``) and every rule (``policy_vs_rules``: {name: (d, lo, hi)}), and the
    travel-time reduction."""
    base = fixed_name(*cfg.baseline)
    summary = {name: summarize(m) for name, m in results.items()}
    fixed = [n for n in results if n.startswith("fixed")]
    best = max(fixed, key=lambda n: summary[n]["score"])
    rules = [n for n in results if n.startswith("rule ")]
    report = {"summary": summary, "baseline": base, "best_fixed": best, "rules": rules}
    if "policy" in results:
        pol = results["policy"]
        score = lambda name: [m["score"] for m in results[name]]  # noqa: E731
        report["policy_vs_baseline"] = paired_ci(score("policy"), score(base))
        report["policy_vs_best_fixed"] = paired_ci(score("policy"), score(best))
        report["policy_vs_rules"] = {n: paired_ci(score("policy"), score(n)) for n in rules}
        report["time_reduction_vs_baseline"] = travel_time_reduction(pol, results[base])
        report["success_gap_vs_baseline"] = summary["policy"]["success"] - \
            summary[base]["success"]
    return report


def format_ci(label: str, d: float, lo: float, hi: float) -> str:
    """One line of a paired difference: the mean and its 95 % CI, or why it has none."""
    if np.isnan(lo):
        return f"{label} = {d:+.3f} (too few maps for an interval)"
    return f"{label} = {d:+.3f}, 95 % CI [{lo:+.3f}, {hi:+.3f}] (paired over maps)"


def format_table(report: dict, brief: bool = False, aligned: bool = False) -> str:
    """The comparison as a Markdown table, best score first, with the paired intervals
    (``brief``: only the policy, the baseline, the best fixed setting and the rules;
    ``aligned``: columns padded for a terminal, ``plumbing.tables.pipe_table``)."""
    s = report["summary"]
    header = ["method", "success", "collision", "timeout", "travel time (s)", "speed (m/s)",
              "score", "mean v_max", "mean a_max"]
    shown = [n for n in s if not brief or not n.startswith("fixed")
             or n in (report["baseline"], report["best_fixed"])]
    rows = []
    for name in sorted(shown, key=lambda n: -s[n]["score"]):
        r = s[name]
        tag = " (baseline)" if name == report["baseline"] else \
            " (best fixed)" if name == report["best_fixed"] else ""
        rows.append([f"{name}{tag}", f"{r['success']:.1%}", f"{r['collision']:.1%}",
                     f"{r['timeout']:.1%}", f"{r['travel_time']:.2f}", f"{r['speed']:.2f}",
                     f"{r['score']:.3f}", f"{r['mean_v_max']:.2f}", f"{r['mean_a_max']:.2f}"])
    lines = pipe_table(header, rows, aligned)
    if "policy_vs_baseline" in report:
        pairs = [("baseline", report["policy_vs_baseline"])]
        if report["best_fixed"] != report["baseline"]:     # a grid was run
            pairs.append((f"best fixed ({report['best_fixed']})",
                          report["policy_vs_best_fixed"]))
        pairs += list(report.get("policy_vs_rules", {}).items())
        lines.append("")
        for label, (d, lo, hi) in pairs:
            lines.append(format_ci(f"score(policy) - score({label})", d, lo, hi))
        lines.append(f"travel time vs baseline (maps both completed): "
                     f"{report['time_reduction_vs_baseline']:.1%} shorter; success "
                     f"{report['success_gap_vs_baseline']:+.1%} points")
    return "\n".join(lines) + "\n"


def evaluation_env(env_config: EnvConfig, cfg: EvalConfig) -> EnvConfig:
    """The env every method of an evaluation drives in: ``env_config`` at ``cfg``'s obstacle
    count, without the planner's wall-clock times (so that episodes are deterministic) and
    without the stall rule (``EnvConfig.stall_steps``: it saves training time, but a rover
    can start again: ``replan`` stood still for 3 s on a ``gaps-val`` map and then arrived)."""
    return dataclasses.replace(env_config, info_timing=False, stall_steps=0,
                               n_obstacles=cfg.n_obstacles)


def evaluate(policy_path: str | None, env_config: EnvConfig, cfg: EvalConfig, out_dir: str,
             *, cache_dir: str | None = None, episodes_csv: str | None = None,
             include_grid: bool = True, include_rules: bool = False,
             progress: bool = True) -> dict:
    """Run the comparison and write ``table.md``, ``results.json`` and the figures.

    The policy is loaded first (an unreadable one stops before any episode); the progress bar
    counts the episodes to drive (cached methods are not work: its title says how many).

    Args:
        policy_path: a ``policy.npz`` written by ``train`` (None: fixed settings only).
        env_config: the env the policy was trained in (its observation must match).
        cfg: EvalConfig.  out_dir: where the table and figures go.
        cache_dir: where fixed-setting and rule results are cached (None: no cache).
        episodes_csv: the training log, for the training-curve figure.
        include_grid: run the whole fixed grid (else only the baseline).
        include_rules: run the comparator rules too (:func:`rule_methods`; off by default,
            so that ``ugvlearn train``'s and a sweep's evaluations stay as they were).
    Returns the report dict (see :func:`compare`).
    """
    if policy_path is not None:
        SACAgent.load(policy_path)    # an unreadable policy: its one line now, before any work
    env_config = evaluation_env(env_config, cfg)
    seeds = family_seeds(cfg.eval_set, cfg.maps)
    grid_cfg = cfg if include_grid else dataclasses.replace(cfg, grid_v=(), grid_a=())
    methods = fixed_methods(grid_cfg)
    if include_rules:
        methods.update(rule_methods(env_config))
        if "rule probe-levels" not in methods:
            print("rule probe-levels left out: this run has no v_max_levels to probe between")
    to_drive = len(uncached(env_config, methods, seeds, grid_cfg, cache_dir))
    cached = len(methods) - to_drive
    desc = f"evaluate ({cached} of {len(methods)} methods cached)" if cached else "evaluate"
    bar = progress_bar((to_drive + (policy_path is not None)) * len(seeds), progress,
                       unit="episode", desc=desc)
    try:
        results = cached_results(env_config, methods, seeds, grid_cfg, cache_dir, bar)
        if policy_path is not None:
            results["policy"] = run_method(env_config, ("policy",), seeds, cfg, policy_path,
                                           bar)
    finally:
        bar.close()
    report = compare(results, cfg)
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "table.md"), "w") as f:
        f.write(format_table(report))
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump({"report": report, "seeds": [int(s) for s in seeds],
                   "per_map": results}, f, indent=1)
    from ugvlearn import figures

    figures.write_all(out_dir, env_config, seeds[:cfg.figure_maps], cfg, policy_path,
                      episodes_csv)
    return report
