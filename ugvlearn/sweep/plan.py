"""The plan of a sweep: its config, and the runs it makes (every setting x seed).

Read :func:`plan_runs`: :func:`setting_axes` turns the ``--set key=v1,v2`` overrides into
axes, their combinations are the configurations, and every configuration runs every seed of
:func:`parse_seeds`; each run is a :class:`SweepRun`, exactly the ``ugvlearn train`` run of
its overrides and seed.
"""

from __future__ import annotations

import itertools
import os
import re
import typing
from dataclasses import dataclass, field

from ugvlearn import train
from ugvlearn.plumbing import cachedir


@dataclass
class SweepConfig:
    """One sweep: which runs, how each is evaluated, and how much of the cluster each takes."""

    preset: str = "laptop"
    """The preset every run starts from (``train.PRESETS``)."""
    seeds: tuple = (0,)
    """The seeds every configuration runs."""
    sets: tuple = ()
    """The ``key=v1,v2,...`` overrides; one with several values is an axis of the sweep."""
    grid: bool = False
    """Evaluate every run against the 8 x 3 fixed grid too (else against the baseline only)."""
    cache_dir: str = field(default_factory=cachedir.cache_dir)
    """Where the fixed settings' evaluation results are cached (as for ``ugvlearn train``: the
    user's cache directory, or ``UGVLEARN_CACHE``). On a cluster every worker writes there: a
    path on a filesystem they share lets the runs share their results."""
    cpus_per_run: int = 1
    """CPUs that each run's task reserves (Ray's ``num_cpus``)."""
    max_retries: int = 3
    """How often Ray re-runs a task whose worker was lost (a run's own errors: never)."""


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: a configuration and a seed."""

    name: str
    """``c00-<setting>/seed-0``: its place in the sweep directory."""
    setting: str
    """The configuration's overrides ('preset' when the sweep has no axis)."""
    seed: int
    """The run's seed."""
    run_dir: str
    """Its run directory (absolute)."""
    config: train.TrainConfig
    """Its resolved TrainConfig."""


# ============================================================================ the plan


def parse_seeds(text: str) -> tuple:
    """``'0-3'`` -> (0, 1, 2, 3); ``'0,2,5'``; ``'0-1,7'``."""
    seeds = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if m is None or (m[2] is not None and int(m[2]) < int(m[1])):
            raise ValueError(f"--seeds {text!r}: expected seeds like 0-3 or 0,2,5")
        seeds += range(int(m[1]), int(m[2] or m[1]) + 1)
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text!r} names a seed twice")
    return tuple(seeds)


def split_values(text: str) -> list:
    """The values of ``v1,v2,...``, split at the commas outside brackets and quotes."""
    values, depth, quote, start = [], 0, None, 0
    for i, ch in enumerate(text):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            values.append(text[start:i])
            start = i + 1
    return values + [text[start:]]


def setting_axes(sets: typing.Sequence[str]) -> tuple[list, list]:
    """The overrides common to every run, and the axes: [(key, [value, ...]), ...]."""
    common, axes = [], []
    for item in sets:
        if "=" not in item:
            raise ValueError(f"--set {item!r} is not of the form key=value[,value...]")
        key, text = (s.strip() for s in item.split("=", 1))
        if key == "seed":
            raise ValueError("--set seed=...: give the seeds with --seeds")
        values = split_values(text)
        if len(set(values)) != len(values):
            raise ValueError(f"--set {item!r} names a value twice")
        if len(values) == 1:
            common.append(f"{key}={text}")
        else:
            axes.append((key, values))
    return common, axes


def plan_runs(sweep_dir: str, sc: SweepConfig) -> list[SweepRun]:
    """Every run of the sweep, configuration by configuration, each with its TrainConfig
    (a bad override raises ValueError here, before anything runs)."""
    common, axes = setting_axes(sc.sets)
    combos = itertools.product(*[[f"{k}={v}" for v in values] for k, values in axes])
    runs = []
    for i, combo in enumerate(combos):
        setting = " ".join(combo) or "preset"
        folder = f"c{i:02d}-" + re.sub(r"[^A-Za-z0-9._=,+-]+", "_", "+".join(combo) or
                                         "preset")[:80]
        for seed in sc.seeds:
            cfg = train.make_config(sc.preset, [*common, *combo, f"seed={seed}"])
            runs.append(SweepRun(f"{folder}/seed-{seed}", setting, seed,
                                 os.path.join(sweep_dir, folder, f"seed-{seed}"), cfg))
    return runs
