"""``ugvlearn demo``: the shipped trained policy against the paper's baseline on held-out maps.

The package ships the laptop-preset run that produced the figures in ``benchmarks/RESULTS.md``
(``ugvlearn/data/laptop/``: ``policy.npz``, ``config.json``, ``episodes.csv``). The demo
evaluates it against the fixed baseline (1.5 m/s, 6.0 m/s^2) on ``maps`` held-out maps of the
densest level and writes the table and the figures (training curve, trajectories, velocity /
yaw-rate profiles). Without a shipped policy it compares fixed settings only.
"""

from __future__ import annotations

import os
from importlib import resources

from ugvlearn import evaluate
from ugvlearn.env import EnvConfig


def shipped_run() -> str | None:
    """Folder of the shipped laptop run, or None if this installation has none."""
    path = resources.files("ugvlearn") / "data" / "laptop"
    return str(path) if (path / "policy.npz").is_file() else None


def run(out: str = "runs/demo", maps: int = 20, workers: int = 2, progress: bool = True) -> int:
    run_dir = shipped_run()
    if run_dir is None:
        print("no trained policy ships with this installation: comparing fixed settings")
        cfg = evaluate.EvalConfig(maps=maps, workers=workers, grid_v=(1.5, 2.5, 3.5, 4.5),
                                  grid_a=(6.0, 10.0))
        report = evaluate.evaluate(None, EnvConfig(), cfg, out, progress=progress)
    else:
        from ugvlearn.train import load_run_config

        train_cfg = load_run_config(run_dir)
        cfg = evaluate.EvalConfig(maps=maps, workers=workers)
        report = evaluate.evaluate(os.path.join(run_dir, "policy.npz"), train_cfg.env, cfg,
                                   out, episodes_csv=os.path.join(run_dir, "episodes.csv"),
                                   include_grid=False, progress=progress)
    print(evaluate.format_table(report))
    print(f"table and figures written to {out}/")
    return 0
