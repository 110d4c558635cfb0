"""``ugvlearn demo``: the shipped trained policy against the baseline, the best fixed setting
and the hand-written rules, on held-out maps.

The package ships the laptop-preset run that produced the figures in ``benchmarks/RESULTS.md``
(``ugvlearn/data/laptop/``: ``policy.npz``, ``config.json``, ``episodes.csv``). The demo
evaluates it on ``maps`` maps of the ``test`` set at the densest level against the fixed
baseline (1.5 m/s, 6.0 m/s^2), the 8 x 3 grid of fixed settings (the table shows the best
one) and the rules of :mod:`ugvlearn.rules` (probe-2.5, probe-levels, replan), each with the
paired 95 % CI of the policy's score minus theirs, and writes the table and the figures
(training curve, trajectories, velocity / yaw-rate profiles). Without a shipped policy it
compares fixed settings only.

The fixed settings and the rules do not depend on the policy, and on the demo's 20 maps they
take minutes to drive (8 min of CPU, 5 min wall on 2 cores), so their results ship too:
``ugvlearn/data/demo_results.json``, written by :func:`write_precomputed` (command in the
file's ``produced_by``). :func:`seed_cache` copies them into the evaluation cache (the user's
cache directory, ``plumbing.cachedir``, as ``ugvlearn evaluate`` uses) before the evaluation,
which then finds them under the keys it computes and only drives the policy. If the env or the
maps differ (another ``--maps``, a changed world), the keys differ too and everything is
computed afresh.
``tests/test_cli.py`` checks the shipped results against a fresh computation on 2 maps.

Read :func:`run` first; :func:`demo_evaluation` says which maps and settings.
"""

from __future__ import annotations

import json
import os
import subprocess
from importlib import resources

from ugvlearn import evaluate, world
from ugvlearn.env import EnvConfig
from ugvlearn.plumbing import cachedir
from ugvlearn.plumbing.progress import progress_bar

MAPS = 20
"""Held-out maps of the demo (the first of the ``test`` set)."""


SHIPPED_RUNS = {"px4": ("laptop",), "ardupilot": ("ardupilot", "run")}
"""Where each vehicle's shipped run lies under ``ugvlearn/data/``: ``px4`` the laptop preset's
(the env's PX4-style rover, the paper's; the demo's), ``ardupilot`` the ardupilot preset's
(ArduPilot Rover with ``ugvlearn/data/ardupilot/ugvlearn.parm``: ``train.ardupilot_preset``)."""


def shipped_run(vehicle: str = "px4") -> str | None:
    """Folder of the run shipped for ``vehicle`` (:data:`SHIPPED_RUNS`), or None if this
    installation has none."""
    path = resources.files("ugvlearn").joinpath("data", *SHIPPED_RUNS[vehicle])
    return str(path) if (path / "policy.npz").is_file() else None


def precomputed_path() -> str:
    """The shipped fixed-setting and rule results on the demo's maps
    (``ugvlearn/data/demo_results.json``)."""
    return str(resources.files("ugvlearn") / "data" / "demo_results.json")


def demo_evaluation(maps: int = MAPS, workers: int = 2) -> tuple:
    """``(env_config, eval_config, seeds)`` of the demo's evaluation of the shipped run: the
    run's env as :func:`evaluate.evaluate` drives it, the default 8 x 3 grid, and the map
    seeds."""
    from ugvlearn.train import load_run_config

    cfg = evaluate.EvalConfig(maps=maps, workers=workers)
    env = evaluate.evaluation_env(load_run_config(shipped_run()).env, cfg)
    return env, cfg, world.evaluation_seeds(cfg.eval_set, cfg.maps)


def seed_cache(cache_dir: str) -> int:
    """Copy every shipped result (:func:`precomputed_path`) into ``cache_dir`` that is not
    there yet; returns how many were copied (0 without the file)."""
    if not os.path.exists(precomputed_path()):
        return 0
    with open(precomputed_path()) as f:
        entries = json.load(f)["entries"]
    copied = 0
    for key, entry in entries.items():
        path = os.path.join(cache_dir, f"{key}.json")
        if not os.path.exists(path):
            evaluate.cache_store(path, entry["metrics"])
            copied += 1
    return copied


def write_precomputed(path: str | None = None, maps: int = MAPS, workers: int = 2,
                      cache_dir: str | None = None) -> str:
    """Drive every fixed setting of the grid and every rule on the demo's maps and write
    ``{"produced_by", "commit", "maps", "seeds", "entries": {cache key: {"method", "metrics"}}}``
    to ``path`` (default: :func:`precomputed_path`). ``cache_dir``: read (and fill) an
    evaluation cache on the way."""
    env, cfg, seeds = demo_evaluation(maps, workers)
    methods = {**evaluate.fixed_methods(cfg), **evaluate.rule_methods(env)}
    to_drive = evaluate.uncached(env, methods, seeds, cfg, cache_dir)
    bar = progress_bar(len(to_drive) * len(seeds), True, unit="episode", desc="precompute")
    try:
        results = evaluate.cached_results(env, methods, seeds, cfg, cache_dir, bar)
    finally:
        bar.close()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=os.path.dirname(__file__)).stdout.strip()
    entries = {evaluate.cache_key(env, seeds, cfg, m): {"method": name, "metrics": results[name]}
               for name, m in methods.items()}
    out = {"produced_by": "OPENBLAS_NUM_THREADS=1 python -c 'from ugvlearn import demo; "
                          "demo.write_precomputed()'",
           "commit": commit, "maps": maps, "seeds": [int(s) for s in seeds],
           "entries": entries}
    path = path or precomputed_path()
    with open(path, "w") as f:
        json.dump(out, f, separators=(",", ":"))
        f.write("\n")
    return path


def run(out: str = "runs/demo", maps: int = MAPS, workers: int = 2, progress: bool = True,
        cache_dir: str | None = None) -> int:
    """Evaluate, print the short table (the policy, the baseline, the best fixed setting, the
    rules, the paired CIs) and write the full one and the figures to ``out``; the fixed
    settings and rules are read from (and stored in) ``cache_dir`` (default: the user's cache
    directory, :func:`cachedir.cache_dir`)."""
    cache_dir = cache_dir or cachedir.cache_dir()
    run_dir = shipped_run()
    if run_dir is None:
        print("no trained policy ships with this installation: comparing fixed settings")
        cfg = evaluate.EvalConfig(maps=maps, workers=workers, grid_v=(1.5, 2.5, 3.5, 4.5),
                                  grid_a=(6.0, 10.0))
        report = evaluate.evaluate(None, EnvConfig(), cfg, out, progress=progress)
        print(evaluate.format_table(report, aligned=True))
    else:
        env, cfg, _ = demo_evaluation(maps, workers)
        seed_cache(cache_dir)
        report = evaluate.evaluate(os.path.join(run_dir, "policy.npz"), env, cfg,
                                   out, cache_dir=cache_dir,
                                   episodes_csv=os.path.join(run_dir, "episodes.csv"),
                                   include_grid=True, include_rules=True, progress=progress)
        print(evaluate.format_table(report, brief=True, aligned=True))
        print(f"the policy: {run_dir}, trained for the env's PX4-style rover (the paper's); "
              "the one for ArduPilot Rover with ugvlearn.parm is "
              f"{shipped_run('ardupilot') or 'not shipped here'}")
    print(f"table and figures written to {out}/ (the full table: {out}/table.md)")
    return 0
