"""Training (Algorithm 1): logs, checkpoints, resume == uninterrupted, errors."""

import csv
import dataclasses
import json

import numpy as np
import pytest

from ugvlearn import selection, train
from ugvlearn.plumbing import atomic


def small_config(**over):
    cfg = train.make_config("tiny", [f"{k}={json.dumps(v)}" for k, v in over.items()])
    return cfg


def rows(path, drop=("wall_time",)):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "full"
    policy = train.train(str(run), small_config(total_steps=160), progress=False)
    return run, policy


def test_run_writes_logs_checkpoint_and_config(uninterrupted):
    run, policy = uninterrupted
    eps = rows(run / "episodes.csv")
    assert len(eps) >= 2 and int(eps[-1]["step"]) >= 160
    assert {r["outcome"] for r in eps} <= {"goal", "collision", "timeout"}
    assert sum(int(r["steps"]) for r in eps) == int(eps[-1]["step"])
    upd = rows(run / "updates.csv")
    # one update per env step from learning_starts on (tiny preset: 50)
    assert len(upd) == int(eps[-1]["step"]) - 50 + 1
    assert all(np.isfinite(float(r["loss_q"])) for r in upd)
    cfg = train.load_run_config(str(run))
    assert cfg.total_steps == 160 and cfg.preset == "tiny"
    assert (run / (run / "LATEST").read_text().strip() / "replay.npz").exists()
    assert atomic.load_npz(policy)  # a readable .npz


def test_resume_equals_uninterrupted(uninterrupted, tmp_path):
    full, full_policy = uninterrupted
    run = tmp_path / "resumed"
    train.train(str(run), small_config(total_steps=160), progress=False, stop_after_steps=70)
    first = rows(run / "episodes.csv")
    assert int(first[-1]["step"]) < 160
    policy = train.train(str(run), resume=True, progress=False)
    assert rows(run / "episodes.csv") == rows(full / "episodes.csv")
    assert rows(run / "updates.csv") == rows(full / "updates.csv")
    a, b = atomic.load_npz(policy), atomic.load_npz(full_policy)
    assert a.keys() == b.keys()
    for k in a:
        if k != "meta":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


SELECTING = {"select_maps": 2, "select_workers": 1}
"""The tiny preset (300 steps, a checkpoint every 100) with model selection on 2 val maps."""


@pytest.fixture(scope="module")
def selected(tmp_path_factory):
    """The uninterrupted run with model selection, and its episodes' last steps."""
    run = tmp_path_factory.mktemp("runs") / "selected"
    train.train(str(run), small_config(**SELECTING), progress=False)
    return run, [int(r["step"]) for r in rows(run / "episodes.csv")]


def assert_same_result(run, full):
    """What an interruption must not change: the snapshots (names, then bytes), selection.csv
    and policy.npz's bytes."""
    def names(r):
        return sorted(p.name for p in (r / "policies").iterdir())

    assert names(run) == names(full)
    for name in names(full):
        assert (run / "policies" / name).read_bytes() == \
            (full / "policies" / name).read_bytes(), name
    assert (run / "selection.csv").read_text() == (full / "selection.csv").read_text()
    assert (run / "policy.npz").read_bytes() == (full / "policy.npz").read_bytes()


def interrupted_in_selection(run, monkeypatch):
    """Resume ``run`` and stop it (as a Ctrl-C would) while model selection scores its
    second snapshot: nothing of the selection is left."""
    from ugvlearn import evaluate

    real, calls = evaluate.run_method, []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate, "run_method", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train.train(str(run), resume=True, progress=False)
    monkeypatch.undo()
    assert len(calls) == 2
    assert not (run / "policy.npz").exists() and not (run / "selection.csv").exists()


@pytest.mark.parametrize("where", ["between snapshots, at the last episode",
                                   "at the scheduled checkpoints"])
def test_an_interrupted_run_resumes_to_the_uninterrupted_result(selected, tmp_path,
                                                                monkeypatch, where):
    """Stopped (``stop_after_steps``, as a Ctrl-C stops: after the episode, with a checkpoint)
    before the first snapshot, right after one, at the last episode, or right at the
    scheduled checkpoints, and then in model selection, and resumed each time: the same
    snapshots, selection.csv and policy.npz (bytes) as the uninterrupted run."""
    full, ends = selected
    snaps = sorted(int(p.stem[len("policy-"):]) for p in (full / "policies").glob("*.npz"))
    assert len(snaps) == 3 and snaps[-1] == ends[-1]   # every 100 steps, and the end
    if where.startswith("between"):
        after_first = ends[ends.index(snaps[0]) + 1]
        stops = [ends[0], after_first, ends[-1]]
        assert ends[0] < snaps[0] < after_first < snaps[1]
    else:
        stops = snaps[:2]
    run = tmp_path / "run"
    train.train(str(run), small_config(**SELECTING), progress=False, stop_after_steps=stops[0])
    for previous, stop in zip(stops, stops[1:]):
        assert (run / "LATEST").read_text().strip() == f"ckpt-{previous:08d}"
        train.train(str(run), resume=True, progress=False, stop_after_steps=stop)
    assert (run / "LATEST").read_text().strip() == f"ckpt-{stops[-1]:08d}"
    interrupted_in_selection(run, monkeypatch)
    train.train(str(run), resume=True, progress=False)
    assert_same_result(run, full)
    assert rows(run / "episodes.csv") == rows(full / "episodes.csv")


def test_snapshots_and_model_selection_on_validation_maps(uninterrupted, tmp_path,
                                                          monkeypatch):
    import shutil

    full, _ = uninterrupted
    run = tmp_path / "copy"
    shutil.copytree(full, run)
    snaps = sorted((run / "policies").glob("policy-*.npz"))
    assert len(snaps) >= 2                       # one per checkpoint (every 100 steps + end)
    cfg = train.load_run_config(str(run))
    cfg = train.apply_override(train.apply_override(cfg, "select_maps=2"),
                               "select_workers=1")
    table = selection.select_policy(str(run), cfg, progress=False)
    assert [r["step"] for r in table] == [int(p.stem[len("policy-"):]) for p in snaps]
    assert all(0 <= r["success"] <= 1 and r["score"] >= 0 for r in table)
    best = [r for r in table if r["selected"]]
    assert len(best) == 1 and best[0]["score"] == max(r["score"] for r in table)
    chosen = run / "policies" / f"policy-{best[0]['step']:08d}.npz"
    assert (run / "policy.npz").read_bytes() == chosen.read_bytes()
    assert len(rows(run / "selection.csv", drop=())) == len(snaps)
    # the claims' maps never choose a policy: a selection set made 'final' stops at once
    assert selection.SELECTION_SET == "val"
    monkeypatch.setattr(selection, "SELECTION_SET", "final")
    before = (run / "selection.csv").read_bytes(), (run / "policy.npz").read_bytes()
    with pytest.raises(ValueError, match="may not read the 'final' maps"):
        selection.select_policy(str(run), cfg, progress=False)
    assert ((run / "selection.csv").read_bytes(), (run / "policy.npz").read_bytes()) == before
    monkeypatch.undo()
    for p in snaps:
        p.unlink()
    with pytest.raises(ValueError, match="no policy snapshots"):
        selection.select_policy(str(run), cfg, progress=False)


def test_selection_on_several_families_reads_each_familys_val_set(uninterrupted, tmp_path,
                                                                   monkeypatch):
    """A run trained on scatter and gaps is selected on its 2 maps shared between ``val`` and
    ``gaps-val``: one map of each per snapshot, ``score <set>`` its score there, ``score``
    their mean (the families weigh alike)."""
    import shutil

    from ugvlearn import evaluate, families

    full, _ = uninterrupted
    run = tmp_path / "families"
    shutil.copytree(full, run)
    for p in sorted((run / "policies").glob("policy-*.npz"))[:-2]:     # keep the last two
        p.unlink()
        p.with_name(p.name + ".json").unlink()
    cfg = dataclasses.replace(train.load_run_config(str(run)), map_families=("scatter", "gaps"),
                              select_maps=2, select_workers=1)
    read, run_method = [], evaluate.run_method

    def reading(env_cfg, method, seeds, ecfg, *args):
        read.append((ecfg.eval_set, list(seeds)))
        return run_method(env_cfg, method, seeds, ecfg, *args)

    monkeypatch.setattr(evaluate, "run_method", reading)
    table = selection.select_policy(str(run), cfg, progress=False)
    assert selection.selection_sets(cfg.map_families) == ["val", "gaps-val"]
    assert read == [("val", list(families.family_seeds("val", 1))),
                    ("gaps-val", list(families.family_seeds("gaps-val", 1)))] * 2
    for r in table:
        assert r["score"] == pytest.approx((r["score val"] + r["score gaps-val"]) / 2)
    assert list(rows(run / "selection.csv", drop=())[0]) == ["step", "success", "travel_time",
                                                            "score", "selected", "score val",
                                                            "score gaps-val"]


def test_bad_paths_and_overrides(tmp_path, uninterrupted):
    with pytest.raises(ValueError, match="does not exist"):
        train.train(str(tmp_path / "nope"), resume=True, progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no config.json"):
        train.train(str(tmp_path / "empty"), resume=True, progress=False)
    full, _ = uninterrupted
    with pytest.raises(ValueError, match="already holds a run"):
        train.train(str(full), small_config(), progress=False)
    with pytest.raises(ValueError, match="has no field 'batch_sise'"):
        train.make_config("tiny", ["sac.batch_sise=3"])
    with pytest.raises(ValueError, match="expected an integer"):
        train.make_config("tiny", ["total_steps=1.5"])
    with pytest.raises(ValueError, match="key=value"):
        train.make_config("tiny", ["total_steps"])
    with pytest.raises(ValueError, match="unknown preset"):
        train.make_config("huge")


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    run = tmp_path / "r"
    train.train(str(run), small_config(total_steps=60), progress=False)
    folder = run / (run / "LATEST").read_text().strip()
    (folder / "agent.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="agent.npz"):
        train.train(str(run), resume=True, progress=False)


def test_unreadable_policy_is_a_clear_error_before_any_worker_starts(uninterrupted, tmp_path):
    from ugvlearn import evaluate

    run, policy = uninterrupted
    bad = tmp_path / "policy.npz"
    bad.write_bytes(b"garbage")
    cfg = train.load_run_config(str(run))
    ecfg = evaluate.EvalConfig(maps=2, workers=2)
    with pytest.raises(ValueError, match="policy.npz"):
        evaluate.run_method(cfg.env, ("policy",), [1, 2], ecfg, str(bad))


def test_override_reaches_nested_configs():
    cfg = train.make_config("tiny", ["env.control_period=0.4", "sac.gru_hidden=8",
                                     "env.rover.mu=0.7", "curriculum.n0=10"])
    assert cfg.env.control_period == 0.4 and cfg.sac.gru_hidden == 8
    assert cfg.env.rover.mu == 0.7 and cfg.curriculum.n0 == 10
    again = train.config_from_dict(json.loads(json.dumps(train.config_to_dict(cfg))))
    assert again == cfg


def test_evaluation_writes_table_and_figures(uninterrupted, tmp_path):
    from ugvlearn import evaluate

    run, policy = uninterrupted
    cfg = train.load_run_config(str(run))
    ecfg = evaluate.EvalConfig(maps=3, grid_v=(1.5, 4.5), grid_a=(6.0,), workers=1,
                               figure_maps=2)
    out = tmp_path / "eval"
    report = evaluate.evaluate(policy, cfg.env, ecfg, str(out), cache_dir=str(tmp_path / "c"),
                               episodes_csv=str(run / "episodes.csv"), progress=False)
    table = (out / "table.md").read_text()
    assert "policy" in table and "fixed 1.5,6 (baseline)" in table
    for name in ("training_curve.png", "trajectories.png", "profiles.png"):
        assert (out / name).stat().st_size > 10_000
    s = report["summary"]
    assert set(s) == {"policy", "fixed 1.5,6", "fixed 4.5,6"}
    for r in s.values():
        assert r["n"] == 3
        assert abs(r["success"] + r["collision"] + r["timeout"] - 1) < 1e-12
    # a second evaluation reads the fixed settings from the cache: same numbers
    cached = list((tmp_path / "c").glob("*.json"))
    assert len(cached) == 2
    again = evaluate.evaluate(None, cfg.env, ecfg, str(tmp_path / "again"),
                              cache_dir=str(tmp_path / "c"), progress=False)
    for k, v in s["fixed 1.5,6"].items():
        np.testing.assert_equal(again["summary"]["fixed 1.5,6"][k], v)


def test_paired_ci_and_score():
    from ugvlearn import evaluate

    rng = np.random.default_rng(0)
    a = rng.normal(0.5, 0.1, 400)
    d, lo, hi = evaluate.paired_ci(a + 0.05, a)
    assert abs(d - 0.05) < 1e-12 and lo <= d <= hi and hi - lo < 1e-9
    b = a + rng.normal(0.02, 0.05, 400)
    d, lo, hi = evaluate.paired_ci(b, a)
    assert lo < 0.02 < hi and lo > 0


def test_fixed_cache_key_ignores_what_a_fixed_policy_ignores():
    import dataclasses

    from ugvlearn import evaluate, world
    from ugvlearn.env import EnvConfig

    seeds, cfg, m = world.evaluation_seeds("test", 3), evaluate.EvalConfig(), ("fixed", 1.5, 6.0)
    key = evaluate.cache_key(EnvConfig(), seeds, cfg, m)
    other_obs = EnvConfig(obs_size=42, obs_resolution=0.2, plan_horizon=1.5, plan_grip=3.0,
                          reward_collision=-8.0, info_timing=True,
                          reward_progress=0.07, v_max_levels=(2.5, 4.5))
    assert evaluate.cache_key(other_obs, seeds, cfg, m) == key
    slippery = EnvConfig(rover=dataclasses.replace(world.RoverConfig(), mu=0.3))
    assert evaluate.cache_key(slippery, seeds, cfg, m) != key
    assert evaluate.cache_key(EnvConfig(max_steps=100), seeds, cfg, m) != key
    assert evaluate.cache_key(EnvConfig(), seeds[:2], cfg, m) != key


def test_fixed_settings_are_never_snapped_to_the_policys_levels():
    from ugvlearn import evaluate, world
    from ugvlearn.env import EnvConfig

    seeds = world.evaluation_seeds("test", 1)
    cfg = evaluate.EvalConfig(grid_v=(1.5,), grid_a=(6.0,), workers=1)
    plain = evaluate.fixed_results(EnvConfig(max_steps=20), seeds, cfg, None)
    levels = evaluate.fixed_results(EnvConfig(max_steps=20, v_max_levels=(2.5, 4.5)), seeds,
                                    cfg, None)
    assert levels == plain
    assert plain["fixed 1.5,6"][0]["mean_v_max"] == pytest.approx(1.5)   # not 2.5


def test_the_figures_baseline_is_never_snapped_either():
    from ugvlearn import evaluate, figures, world
    from ugvlearn.env import EnvConfig

    seeds, cfg = world.evaluation_seeds("test", 1), evaluate.EvalConfig()
    (_, _, res), = figures.drive_maps(EnvConfig(max_steps=10, v_max_levels=(2.5, 4.0)),
                                      seeds, cfg)
    assert np.allclose(res["baseline 1.5,6"].actions, (1.5, 6.0))


def test_the_figures_draw_the_maps_of_the_sets_family():
    """A family set's figures show its family's maps, not scatter maps of the same seeds."""
    from ugvlearn import evaluate, families, figures
    from ugvlearn.env import EnvConfig

    seed, = families.family_seeds("clutter-val", 1)
    cfg = evaluate.EvalConfig(eval_set="clutter-val")
    (_, drawn, _), = figures.drive_maps(EnvConfig(max_steps=2), [seed], cfg)
    assert np.array_equal(drawn.grid.occupied, families.family_map("clutter", seed).grid.occupied)


def test_training_acts_through_the_one_acting_loop(monkeypatch, tmp_path):
    """train.train's episodes are sac_loop.learn_episode's (the loop sac_loop.learn runs too)."""
    from ugvlearn import sac_loop

    calls = []
    real = sac_loop.learn_episode

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(sac_loop, "learn_episode", counting)
    run = tmp_path / "r"
    train.train(str(run), small_config(total_steps=60), progress=False)
    assert len(calls) == len(rows(run / "episodes.csv")) >= 1


def test_an_override_through_a_none_config_starts_from_its_defaults():
    """`--set env.planner.extras=false` switches the trainer to the plain EGO planner although
    the presets leave `env.planner` None (the planner's defaults)."""
    from ugvlearn import planner

    assert train.make_config("tiny").env.planner is None
    cfg = train.make_config("tiny", ["env.planner.extras=false"])
    assert cfg.env.planner == dataclasses.replace(planner.PlannerConfig(), extras=False)
    with pytest.raises(ValueError, match="int has no fields"):
        train.make_config("tiny", ["seed.x=1"])


def test_the_tiny_presets_table_has_a_baseline_that_arrives():
    """The smoke preset's episodes are long enough for its evaluation's comparators: the
    baseline (1.5 m/s) and the slowest setting of the grid reach their goals on every one of
    its evaluation maps (with 60 steps, 18 s, the baseline timed out on all of them and the
    table read "0 %" and "nan% shorter")."""
    from ugvlearn import evaluate, world

    cfg = train.make_config("tiny")
    ecfg = evaluate.EvalConfig(maps=cfg.eval_maps, workers=1)
    seeds = world.evaluation_seeds(ecfg.eval_set, cfg.eval_maps)
    for v in (ecfg.baseline[0], min(ecfg.grid_v)):
        metrics = evaluate.run_method(cfg.env, ("fixed", v, ecfg.baseline[1]), seeds, ecfg)
        assert [m["outcome"] for m in metrics] == ["goal"] * cfg.eval_maps, v
    base = evaluate.summarize(metrics)
    assert base["success"] == 1 and np.isfinite(base["travel_time"])


def test_no_criterion_is_met_against_a_baseline_that_never_arrived(tmp_path):
    """A sweep's criteria against the baseline cannot tell (None, never met) where the
    baseline reached no goal: its travel time, and the policy's reduction of it, are nan."""
    from ugvlearn.sweep import plan as sweep_plan
    from ugvlearn.sweep import summary as sweep_summary

    def result(base_success, base_time):
        policy = {"success": 1.0, "travel_time": 12.0, "score": 0.5}
        base = {"success": base_success, "travel_time": base_time, "score": 0.1}
        reduction = 1 - 12.0 / base_time if base_success else float("nan")
        report = {"summary": {"policy": policy, "fixed 1.5,6": base}, "baseline": "fixed 1.5,6",
                  "best_fixed": "fixed 1.5,6", "success_gap_vs_baseline": 1.0 - base_success,
                  "time_reduction_vs_baseline": reduction,
                  "policy_vs_baseline": (0.4, 0.3, 0.5), "policy_vs_best_fixed": None}
        return {"status": "finished", "report": report, "steps": 300, "train_wall": 1.0,
                "task_wall": 2.0}

    sc = sweep_plan.SweepConfig(preset="tiny", seeds=(0, 1))
    runs = sweep_plan.plan_runs(str(tmp_path), sc)
    s = sweep_summary.summarize_sweep(sc, runs, {runs[0].name: result(0.0, float("nan")),
                                                 runs[1].name: result(1.0, 25.0)})
    assert s["runs"][0]["criteria"] == {"success": None, "faster": None, "beats_fixed": None}
    assert s["runs"][1]["criteria"] == {"success": True, "faster": True, "beats_fixed": None}
    assert s["configurations"][0]["meeting"] == {"success": 1, "faster": 1, "beats_fixed": None}


# ============================================================================ issue 31


def test_sac_seed_is_refused_naming_the_runs_seed(capsys):
    """Issue 31: `--set sac.seed=5` was accepted, recorded in config.json and ignored (the
    agent gets the run's `seed`). It is refused in one line that names the field to set;
    the shipped run's config.json, which holds a `sac.seed`, still loads."""
    from ugvlearn import cli, demo
    from ugvlearn.env import ParamControlEnv

    with pytest.raises(ValueError, match=r"'sac\.seed': the run sets it from 'seed'"):
        train.make_config("tiny", ["sac.seed=5"])
    assert cli.main(["train", "--preset", "tiny", "--set", "sac.seed=5", "--no-eval"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "(seed=N)" in err
    cfg = train.make_config("tiny", ["seed=5"])
    assert train.make_agent(cfg, ParamControlEnv(cfg.env)).config.seed == 5
    shipped = train.load_run_config(demo.shipped_run())
    assert shipped.sac.seed != shipped.seed         # the field that was never the seed


class FakeBar:
    """A progress bar that records how far past its total it ever went."""

    def __init__(self, total, enabled=True, initial=0, **kwargs):
        self.total, self.n, self.past = total, initial, 0

    def update(self, n=1):
        self.n += n
        self.past = max(self.past, self.n - self.total)

    def set_postfix_str(self, s):
        pass

    def close(self):
        pass


def test_the_training_bar_ends_at_its_total(tmp_path, monkeypatch):
    """Issue 31: the bar ran past its total (299/300, then "301it ... 304it" with no total):
    the last episode ends past total_steps. The bar's total grows to the last step instead."""
    bars = []
    monkeypatch.setattr(train, "progress_bar", lambda *a, **kw: bars.append(FakeBar(*a, **kw))
                        or bars[-1])
    run = tmp_path / "r"
    train.train(str(run), small_config(total_steps=60), progress=True)
    last = int(rows(run / "episodes.csv")[-1]["step"])
    assert last > 60                              # the case of the issue: an overshoot
    assert len(bars) == 1 and bars[0].n == bars[0].total == last and bars[0].past == 0


def test_training_draws_each_episodes_map_family_and_logs_it(tmp_path):
    from ugvlearn import families
    run = tmp_path / "fam"
    cfg = small_config(total_steps=40, map_families=["scatter", "gaps"], eval_maps=0)
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, max_steps=5))
    train.train(str(run), cfg, progress=False)
    logged = rows(run / "episodes.csv")
    want = [families.training_family(0, i, ("scatter", "gaps")) for i in range(len(logged))]
    assert [r["family"] for r in logged] == want and set(want) == {"scatter", "gaps"}
    for r in logged:                              # the map of that family and seed, no other
        n = families.family_map(r["family"], int(r["map_seed"])).n_obstacles \
            if r["family"] != "scatter" else train.world.curriculum_n_obstacles(
                int(r["episode"]), cfg.curriculum)
        assert int(r["n_obstacles"]) == n
    with pytest.raises(ValueError, match="slalom held out"):
        train.train(str(tmp_path / "held"), small_config(map_families=["slalom"]),
                    progress=False)
