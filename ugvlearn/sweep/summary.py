"""The table of a sweep (``sweep.md``, ``sweep.json``): every run's figures and, per
configuration, the mean and 95 % CI over seeds (Student-t, clipped to the possible range,
none under 3 seeds: :data:`CI_METHOD`) and the seeds meeting each criterion.

Read :func:`summarize_sweep`, then :func:`format_summary`; :data:`CRITERIA` are the criteria a
run's evaluation is checked against.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass

import numpy as np

from ugvlearn import evaluate
from ugvlearn.plumbing.atomic import write_json_atomic, write_text_atomic
from ugvlearn.plumbing.tables import pipe_table
from ugvlearn.sweep.plan import SweepConfig


@dataclass(frozen=True)
class Criterion:
    """One of the results' criteria, as it can be checked on one run's evaluation."""

    key: str
    """Its name in sweep.json."""
    text: str
    """What it asks."""
    needs_grid: bool
    """Whether it needs the evaluation against the whole fixed grid (``--grid``)."""
    holds: typing.Callable
    """figures -> bool."""


CRITERIA = (
    Criterion("success", "success within 2 points of the baseline's", False,
              lambda f: f["success_gap"] >= -0.02 - 1e-9),
    Criterion("faster", "travel time >= 28 % shorter than the baseline's", False,
              lambda f: f["time_reduction"] >= 0.28),
    Criterion("beats_fixed", "score above every fixed setting, paired 95 % CI above zero",
              True, lambda f: f["vs_best_fixed"][1] > 0),
)
"""The laptop preset's criteria (README, ``benchmarks/RESULTS.md``), per seed."""

SEED_STATS = {"success": ((0.0, 1.0), "{:.1%}"), "travel_time": ((0.0, math.inf), "{:.2f}"),
              "score": ((0.0, 1.0), "{:.3f}"), "time_reduction": ((-math.inf, 1.0), "{:.1%}")}
"""The figures a configuration averages over its seeds: {key: (the range its mean can take,
so the bounds of its interval; how sweep.md writes it)}."""

CI_METHOD = ("95 % CI: Student-t over the seeds (a seed is one training run, the unit that "
             "varies), clipped to the range the mean can take (success and shorter-than-baseline "
             "at most 100 %, score in [0, 1], time >= 0; clipping loses no coverage); none with "
             f"fewer than {evaluate.MIN_CI_SAMPLES} seeds (n = seeds evaluated).")
"""sweep.md's note on its intervals (:func:`ugvlearn.evaluate.mean_ci`)."""


def run_figures(result: dict) -> dict | None:
    """A finished run's figures from its evaluation report (None: it was not evaluated)."""
    r = result.get("report")
    if r is None:
        return None
    s, base = r["summary"]["policy"], r["summary"][r["baseline"]]
    grid = r["best_fixed"] != r["baseline"]     # as format_table tells a grid
    return {"success": s["success"], "travel_time": s["travel_time"], "score": s["score"],
            "baseline_success": base["success"], "success_gap": r["success_gap_vs_baseline"],
            "time_reduction": r["time_reduction_vs_baseline"],
            "vs_baseline": list(r["policy_vs_baseline"]),
            "best_fixed": r["best_fixed"] if grid else None,
            "vs_best_fixed": list(r["policy_vs_best_fixed"]) if grid else None}


def criteria_of(figures: dict | None, grid: bool) -> dict:
    """{criterion: True / False, or None where this evaluation cannot tell: no evaluation, a
    criterion that needs the grid without it, or one of the two against the baseline (those
    without the grid) where the baseline reached no goal: its travel time is undefined (nan),
    and being within 2 points of its 0 % success says nothing. None is never met."""
    no_baseline = figures is not None and figures["baseline_success"] == 0
    return {c.key: None if figures is None or (c.needs_grid and not grid)
            or (no_baseline and not c.needs_grid) else bool(c.holds(figures))
            for c in CRITERIA}


def summarize_sweep(sc: SweepConfig, runs: list, results: dict) -> dict:
    """Every run's status and figures, and per configuration the mean and 95 % CI over its
    finished seeds and the number of seeds meeting each criterion."""
    rows = []
    for run in runs:
        result = results.get(run.name, {"status": "pending"})
        figures = run_figures(result) if result["status"] == "finished" else None
        rows.append({"name": run.name, "setting": run.setting, "seed": run.seed,
                     "status": result["status"], "figures": figures,
                     "criteria": criteria_of(figures, sc.grid), "result": result})
    computable = [c.key for c in CRITERIA if not (c.needs_grid and not sc.grid)]
    configs = []
    for setting in dict.fromkeys(r["setting"] for r in rows):
        mine = [r for r in rows if r["setting"] == setting]
        done = [r["figures"] for r in mine if r["figures"] is not None]
        stats = {k: evaluate.mean_ci([f[k] for f in done], bounds=bounds)
                 for k, (bounds, _) in SEED_STATS.items()}
        meeting = {k: sum(bool(r["criteria"][k]) for r in mine) if k in computable else None
                   for k in (c.key for c in CRITERIA)}
        configs.append({"setting": setting, "runs": len(mine), "evaluated": len(done),
                        "failed": sum(r["status"] == "failed" for r in mine),
                        **stats, "meeting": meeting})
    return {"sweep": dataclasses.asdict(sc), "runs": rows, "configurations": configs,
            "criteria": [{"key": c.key, "text": c.text, "computable": c.key in computable}
                         for c in CRITERIA]}


def _mean_cell(key: str, stat, n: int) -> str:
    """A configuration's mean of ``key`` over its ``n`` seeds, with its interval if it has
    one (else "n=2")."""
    m, lo, hi = stat
    fmt = SEED_STATS[key][1].format
    if np.isnan(m):
        return "-"
    return f"{fmt(m)} (n={n})" if np.isnan(lo) else f"{fmt(m)} [{fmt(lo)}, {fmt(hi)}]"


def format_summary(summary: dict) -> str:
    """sweep.md: the runs, the configurations and the criteria, as Markdown tables whose
    columns line up (``ugvlearn sweep`` prints it)."""
    sc = summary["sweep"]
    crit = summary["criteria"]
    yes = [c for c in crit if c["computable"]]
    lines = [f"# Sweep: preset {sc['preset']}, seeds {', '.join(map(str, sc['seeds']))}",
             "", "Each run evaluated as `ugvlearn train` does (its `eval_maps` `test` maps), "
             "against " + ("the whole fixed grid." if sc["grid"] else "the baseline only."),
             "Criteria, per seed: " + "; ".join(f"**{c['key']}**: {c['text']}" for c in crit)
             + ". Computable here: " + ", ".join(c["key"] for c in yes)
             + ("" if len(yes) == len(crit) else " (beats_fixed needs `--grid`)") + ".",
             "", "## Configurations (mean [95 % CI] over the evaluated seeds)", ""]
    header = ["configuration", "runs", "evaluated", "failed", "success", "travel time (s)",
              "score", "shorter than baseline",
              "seeds meeting " + " / ".join(c["key"] for c in yes)]
    rows = [[c["setting"], str(c["runs"]), str(c["evaluated"]), str(c["failed"]),
             *(_mean_cell(k, c[k], c["evaluated"]) for k in SEED_STATS),
             " / ".join(str(c["meeting"][k["key"]]) for k in yes)]
            for c in summary["configurations"]]
    lines += pipe_table(header, rows, aligned=True)
    lines += ["", CI_METHOD, "", "## Runs (vs: the paired score difference over maps, "
              "95 % CI)", ""]
    header = ["run", "status", "steps", "train wall (s)", "success", "travel time (s)",
              "score", "vs baseline", "vs best fixed", "criteria met"]
    lines += pipe_table(header, [_run_row(r) for r in summary["runs"]], aligned=True)
    failed = [r for r in summary["runs"] if r["status"] == "failed"]
    if failed:
        lines += ["", "## Failed runs", ""]
        lines += [f"- {r['name']}: {r['result']['error']}" for r in failed]
    if "wall_time" in summary:
        lines += ["", f"Wall time of the last `ugvlearn sweep` on it: "
                      f"{summary['wall_time']:.0f} s."]
    return "\n".join(lines) + "\n"


def _paired_cell(d) -> str:
    if d is None:
        return "-"
    return f"{d[0]:+.3f}" if np.isnan(d[1]) else f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]"


def _run_row(row: dict) -> list[str]:
    res, f = row["result"], row["figures"]
    cells = [row["name"], row["status"], str(res.get("steps", "")),
             f"{res['train_wall']:.0f}" if "train_wall" in res else ""]
    if f is None:
        return cells + [""] * 6
    met = ", ".join(k for k, v in row["criteria"].items() if v) or "none"
    return cells + [f"{f['success']:.1%}", f"{f['travel_time']:.2f}", f"{f['score']:.3f}",
                    _paired_cell(f["vs_baseline"]), _paired_cell(f["vs_best_fixed"]), met]


def write_summary(sweep_dir: str, sc: SweepConfig, runs: list, results: dict,
                  wall_time: float | None = None) -> dict:
    """Write sweep.json and sweep.md (atomically); returns the summary."""
    summary = summarize_sweep(sc, runs, results)
    if wall_time is not None:
        summary["wall_time"] = wall_time
    write_json_atomic(os.path.join(sweep_dir, "sweep.json"), summary)
    write_text_atomic(os.path.join(sweep_dir, "sweep.md"), format_summary(summary))
    return summary
