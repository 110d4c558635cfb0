"""Runs of the ``ardupilot`` preset (or its comparators alone) on a map set, as RESULTS.md's
tables of the ArduPilot vehicle compare them:

    python benchmarks/eval_sets.py --set val --maps 100 RUN [RUN ...]
    python benchmarks/eval_sets.py --set gaps-val --maps 50            # the comparators alone
    python benchmarks/eval_sets.py --set gaps-val --maps 30 --override env.autopilot.ATC_ACCEL_MAX=5
    python benchmarks/eval_sets.py --set val --maps 100 --grid 4.0 RUN  # one fixed setting only

Each run is evaluated by ``ugvlearn.evaluate.evaluate`` with the fixed settings at a_max 6
(a_max is capped at 2.25 m/s^2 on this vehicle, so every a_max of ``ugvlearn evaluate``'s grid
plans alike, and the grid's other two columns would only repeat it), the rules and the
baseline; their results are cached (``UGVLEARN_CACHE``), so they are driven once per set.
Without a run, the comparators are driven in the preset's env with ``--levels`` as the
agent's speeds (what ``probe-levels`` probes between). The table of each goes to
``OUT/<run name>/table.md`` and to the terminal.
"""

from __future__ import annotations

import argparse
import math
import os

from ugvlearn import evaluate, train
from ugvlearn.plumbing import cachedir

GRID_V = (1.5, 2.5, 3.0, 3.5, 4.0, 4.5)
"""The fixed v_max settings (m/s), each at a_max 6 m/s^2."""


def speeds(text: str) -> tuple[float, ...]:
    """``--grid``'s "V,V,..." as a tuple of positive, finite speeds (m/s)."""
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not comma-separated numbers: {text!r}") from None
    if not all(math.isfinite(x) and x > 0 for x in v):
        raise argparse.ArgumentTypeError(f"every speed must be finite and > 0: {text!r}")
    return v


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="*", help="run directories (none: the comparators alone)")
    ap.add_argument("--set", default="val", help="map set (families.family_sets())")
    ap.add_argument("--maps", type=int, default=100, help="its first N maps")
    ap.add_argument("--levels", default="2.5,4.5",
                    help="without a run: the agent's v_max levels for probe-levels")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                    help="without a run: a field of the preset's config (as train --set)")
    ap.add_argument("--grid", type=speeds, default=GRID_V,
                    help="the fixed v_max settings to drive (m/s, comma-separated), each at a_max "
                         "6, besides the baseline; fewer saves time when the rest are known")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="runs/eval-sets")
    args = ap.parse_args(argv)
    cfg = evaluate.EvalConfig(maps=args.maps, eval_set=args.set, workers=args.workers,
                              grid_v=args.grid, grid_a=(6.0,))
    jobs = [(run, train.load_run_config(run).env, os.path.join(run, "policy.npz"))
            for run in args.runs]
    if not jobs:
        levels = f"env.v_max_levels=[{args.levels}]"
        jobs = [("comparators", train.make_config("ardupilot", [levels, *args.override]).env,
                 None)]
    for name, env, policy in jobs:
        out = os.path.join(args.out, args.set, os.path.basename(os.path.normpath(name)))
        report = evaluate.evaluate(policy, env, cfg, out, cache_dir=cachedir.cache_dir(),
                                   include_grid=True, include_rules=True, progress=False)
        print(f"## {name} on {args.maps} maps of {args.set}", flush=True)
        print(evaluate.format_table(report), flush=True)


if __name__ == "__main__":
    main()
