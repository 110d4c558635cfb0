"""Model selection: which of a run's policy snapshots becomes its ``policy.npz``.

Read :func:`select_policy`. ``ugvlearn.train`` keeps the actor of every checkpoint in
``RUN/policies/``; with ``select_maps > 0`` the run ends here, scoring each snapshot on
held-out *validation* maps (``SELECTION_SET``) with ``ugvlearn.evaluate`` and copying the best.
"""

from __future__ import annotations

import dataclasses
import os

from ugvlearn import evaluate, world
from ugvlearn.plumbing.atomic import copy_file_atomic
from ugvlearn.plumbing.progress import progress_bar
from ugvlearn.plumbing.runlog import CsvLog

SELECTION_SET = "val"
"""The held-out set model selection scores snapshots on; never ``world.FINAL_SET``, whose
maps only measure the claims (:func:`select_policy` refuses it)."""


def select_policy(run_dir: str, cfg, progress: bool = True) -> list[dict]:
    """Model selection on held-out *validation* maps; ``cfg`` is the run's ``TrainConfig``.

    RL policies change a lot from one checkpoint to the next, so the last one is not
    necessarily the best. Every snapshot ``RUN/policies/policy-<step>.npz`` runs
    deterministically on the first ``cfg.select_maps`` maps of the ``SELECTION_SET``
    (``val``, densest level); the one with the highest mean score (success-weighted travel
    time, as ``evaluate``) is copied to ``RUN/policy.npz`` and the table goes to
    ``RUN/selection.csv``, each atomically, the table first. Returns its rows: step, success,
    travel_time, score, selected. Interrupted, it leaves ``policy.npz`` as it was (a
    training run has none yet); run again, it scores every snapshot again (its episodes are
    deterministic: the same table, the same choice). A selection set that is
    ``world.FINAL_SET`` raises ``ValueError`` before any episode.
    """
    if SELECTION_SET == world.FINAL_SET:
        raise ValueError(f"model selection may not read the {world.FINAL_SET!r} maps: they "
                         f"measure the claims (use 'val')")
    folder = os.path.join(run_dir, "policies")
    snaps = sorted(f for f in os.listdir(folder)
                   if f.startswith("policy-") and f.endswith(".npz"))
    if not snaps:
        raise ValueError(f"'{folder}' holds no policy snapshots to select from")
    env_cfg = dataclasses.replace(cfg.env, info_timing=False,
                                  n_obstacles=cfg.curriculum.n_max)
    ecfg = evaluate.EvalConfig(maps=cfg.select_maps, eval_set=SELECTION_SET,
                               workers=cfg.select_workers)
    seeds = world.evaluation_seeds(SELECTION_SET, cfg.select_maps)
    bar = progress_bar(len(snaps) * len(seeds), progress, unit="episode", desc="select")
    rows = []
    try:
        for name in snaps:
            m = evaluate.run_method(env_cfg, ("policy",), seeds, ecfg,
                                    os.path.join(folder, name), bar)
            r = evaluate.summarize(m)
            rows.append({"step": int(name[len("policy-"):-len(".npz")]),
                         "success": r["success"], "travel_time": r["travel_time"],
                         "score": r["score"], "selected": 0})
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
