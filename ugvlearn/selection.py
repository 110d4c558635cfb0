"""Model selection: which of a run's policy snapshots becomes its ``policy.npz``.

Read :func:`select_policy`. ``ugvlearn.train`` keeps the actor of every checkpoint in
``RUN/policies/``; with ``select_maps > 0`` the run ends here, scoring each snapshot on
held-out *validation* maps (``SELECTION_SET``, and each training family's ``-val`` set for a
run on several families: :func:`selection_sets`) with ``ugvlearn.evaluate`` and copying the best.
"""

from __future__ import annotations

import dataclasses
import math
import os

from ugvlearn import evaluate, families, world
from ugvlearn.plumbing.atomic import copy_file_atomic
from ugvlearn.plumbing.progress import progress_bar
from ugvlearn.plumbing.runlog import CsvLog

SELECTION_SET = "val"
"""The held-out set model selection scores snapshots on for the ``scatter`` family (the
paper's maps); never ``world.FINAL_SET``, whose maps only measure the claims
(:func:`select_policy` refuses it)."""


def selection_sets(map_families=()) -> list[str]:
    """The validation sets of a run trained on ``map_families`` (``TrainConfig.map_families``;
    empty: the paper's maps): :data:`SELECTION_SET` for ``scatter``, ``<family>-val`` for each
    other family (``families.FAMILY_SETS``), in the run's order."""
    return [SELECTION_SET if f == "scatter" else f"{f}-val" for f in map_families or ("scatter",)]


def score_snapshot(path: str, env_cfg, sets, n: int, workers: int, bar=None) -> dict:
    """The policy at ``path`` on the first ``n`` maps of each set in ``sets``: success,
    travel_time and score over all its maps, selected (0), and ``score <set>`` per set when
    there are several."""
    per_set = {}
    for eval_set in sets:
        ecfg = evaluate.EvalConfig(maps=n, eval_set=eval_set, workers=workers)
        per_set[eval_set] = evaluate.run_method(env_cfg, ("policy",),
                                                families.family_seeds(eval_set, n), ecfg,
                                                path, bar)
    r = evaluate.summarize([m for ms in per_set.values() for m in ms])
    row = {"success": r["success"], "travel_time": r["travel_time"], "score": r["score"],
           "selected": 0}
    if len(sets) > 1:
        row.update({f"score {k}": evaluate.summarize(ms)["score"] for k, ms in per_set.items()})
    return row


def select_policy(run_dir: str, cfg, progress: bool = True) -> list[dict]:
    """Model selection on held-out *validation* maps; ``cfg`` is the run's ``TrainConfig``.

    RL policies change a lot from one checkpoint to the next, so the last one is not
    necessarily the best. Every snapshot ``RUN/policies/policy-<step>.npz`` runs
    deterministically on the first ``cfg.select_maps`` maps of the ``SELECTION_SET``
    (``val``, densest level) or, for a run on several map families, on the first
    ``ceil(select_maps / K)`` maps of each of the K :func:`selection_sets`, so that every
    family weighs alike; the one with the highest mean score (success-weighted travel time,
    as ``evaluate``) is copied to ``RUN/policy.npz`` and the table goes to
    ``RUN/selection.csv``, each atomically, the table first. Returns its rows: step, success,
    travel_time, score (over all its maps), selected, and with K > 1 ``score <set>`` per set.
    Interrupted, it leaves ``policy.npz`` as it was (a training run has none yet); run again,
    it scores every snapshot again (its episodes are deterministic: the same table, the same
    choice). A ``SELECTION_SET`` that is ``world.FINAL_SET`` raises ``ValueError`` before any
    episode (the other families' sets are their ``-val`` ones, never a ``-final``).
    """
    if SELECTION_SET == world.FINAL_SET:
        raise ValueError(f"model selection may not read the {world.FINAL_SET!r} maps: they "
                         f"measure the claims (use 'val')")
    sets = selection_sets(cfg.map_families)
    folder = os.path.join(run_dir, "policies")
    snaps = sorted(f for f in os.listdir(folder)
                   if f.startswith("policy-") and f.endswith(".npz"))
    if not snaps:
        raise ValueError(f"'{folder}' holds no policy snapshots to select from")
    env_cfg = dataclasses.replace(cfg.env, info_timing=False,
                                  n_obstacles=cfg.curriculum.n_max)
    n = math.ceil(cfg.select_maps / len(sets))                # maps per set
    bar = progress_bar(len(snaps) * n * len(sets), progress, unit="episode", desc="select")
    rows = []
    try:
        for name in snaps:
            rows.append({"step": int(name[len("policy-"):-len(".npz")]),
                         **score_snapshot(os.path.join(folder, name), env_cfg, sets, n,
                                          cfg.select_workers, bar)})
    finally:
        bar.close()
    best = max(range(len(rows)), key=lambda i: (rows[i]["score"], rows[i]["step"]))
    rows[best]["selected"] = 1
    table = os.path.join(run_dir, "selection.csv")
    if os.path.exists(table + ".tmp"):
        os.remove(table + ".tmp")
    log = CsvLog(table + ".tmp", list(rows[0]))
    for row in rows:
        log.write(row)
    log.close()
    os.replace(table + ".tmp", table)           # the table, then the config, then the weights:
    for ext in (".json", ""):                   # a run with a policy.npz is a finished run
        copy_file_atomic(os.path.join(folder, snaps[best] + ext),
                         os.path.join(run_dir, "policy.npz" + ext))
    return rows
