"""ugvlearn.evaluate as a user meets it (issue 31): intervals that stay where the mean can be,
aligned terminal tables, a bar that counts the work left, bad input stopped before any work,
a rule left out said, figures a reader need not guess at; and mapfile.load_map's one line, the
licence."""

import dataclasses
import os
import pathlib
import shutil
import types
import zipfile

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg

import ugvlearn
from ugvlearn import cli, demo, evaluate, figures, world
from ugvlearn.autopilot import mapfile
from ugvlearn.env import EnvConfig, action_to_params, params_to_action
from ugvlearn.episodes import fixed_setting_config

REPO = pathlib.Path(ugvlearn.__file__).parent.parent


def metrics(scores):
    """Per-map metrics with these scores (0: a collision)."""
    return [{"outcome": "goal" if s > 0 else "collision", "time": 10.0, "speed": 3.0,
             "score": float(s), "mean_v_max": 3.0, "mean_a_max": 6.0} for s in scores]


# ============================================================================ intervals


def test_intervals_stay_where_the_mean_can_be_and_need_three_samples():
    """Student-t, clipped to the range the mean can take (which keeps its coverage); with
    fewer than 3 samples a mean and no interval."""
    m, lo, hi = evaluate.mean_ci([0.9, 1.0, 1.0], bounds=(0.0, 1.0))
    assert m == pytest.approx(29 / 30) and 0 < lo < m and hi == 1.0   # unclipped: 1.11
    _, lo_raw, hi_raw = evaluate.mean_ci([0.9, 1.0, 1.0])
    assert hi_raw > 1 and lo_raw == lo
    m, lo, hi = evaluate.mean_ci([0.5, 1.0])
    assert m == 0.75 and np.isnan(lo) and np.isnan(hi)
    assert np.isnan(evaluate.mean_ci([])[0])
    # a score difference lies in [-1, 1]
    d, lo, hi = evaluate.paired_ci([1.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    assert d == pytest.approx(1 / 3) and (lo, hi) == (-1.0, 1.0)


def test_the_table_aligns_for_a_terminal_and_stays_compact_markdown_in_the_file():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 0.3, 5)
    results = {"fixed 1.5,6": metrics(base), "fixed 4,6": metrics(base + 0.3),
               "rule replan": metrics(base + 0.35), "policy": metrics(base + 0.4)}
    report = evaluate.compare(results, evaluate.EvalConfig(grid_v=(1.5, 4.0), grid_a=(6.0,)))
    compact = evaluate.format_table(report)
    assert compact.startswith("| method | success | collision |") and "|---|---|" in compact
    assert "| policy | 100.0% |" in compact
    aligned = evaluate.format_table(report, aligned=True).splitlines()
    table = [line for line in aligned if line.startswith("|")]
    assert len(table) == 2 + 4
    assert len({len(line) for line in table}) == 1
    assert len({tuple(i for i, c in enumerate(line) if c == "|") for line in table}) == 1
    assert aligned[len(table):] == compact.splitlines()[len(table):]   # the CI lines as they are
    # two maps: a mean, no interval
    two = evaluate.compare({k: v[:2] for k, v in results.items()}, evaluate.EvalConfig())
    text = evaluate.format_table(two)
    assert "95 % CI" not in text and "nan" not in text
    assert "score(policy) - score(baseline) = +0.400 (too few maps for an interval)" in text


# ============================================================================ the progress bar


class Bar:
    """A stand-in for the tqdm bar: its total, title and the updates it received."""

    def __init__(self, total, enabled=True, desc="", **kw):
        self.total, self.desc, self.n = total, desc, 0

    def update(self, n=1):
        self.n += n

    def close(self):
        pass


@pytest.fixture
def no_episodes(monkeypatch):
    """``run_method`` without episodes (each map: score 0.5, one bar update); no figures.
    Returns the methods it was asked to run."""
    ran = []

    def run_method(env_config, method, seeds, cfg, policy_path=None, progress=None):
        ran.append(method)
        for _ in seeds:
            if progress is not None:
                progress.update(1)
        return metrics([0.5] * len(seeds))

    monkeypatch.setattr(evaluate, "run_method", run_method)
    monkeypatch.setattr(figures, "write_all", lambda *a, **k: [])
    return ran


def test_a_fixed_setting_keeps_its_speed_when_the_agent_has_a_narrower_range():
    """An agent trained on v_max in [3.0, 4.5] is compared with the baseline at 1.5 m/s, not
    with 1.5 clipped to 3.0; the comparators' results are cached under the paper's ranges."""
    narrow = EnvConfig(v_max_range=(3.0, 4.5))
    assert action_to_params(params_to_action(1.5, 6.0, narrow), narrow) == (3.0, 6.0)
    fixed = fixed_setting_config(narrow)
    assert action_to_params(params_to_action(1.5, 6.0, fixed), fixed) == pytest.approx((1.5, 6.0))
    cfg = evaluate.EvalConfig(maps=2)
    seeds = world.evaluation_seeds(cfg.eval_set, cfg.maps)
    baseline = ("fixed", 1.5, 6.0)
    assert evaluate.cache_key(narrow, seeds, cfg, baseline) == \
        evaluate.cache_key(EnvConfig(), seeds, cfg, baseline)


def test_evaluation_drives_every_episode_to_its_end_whatever_the_runs_stall_rule():
    cfg = evaluate.EvalConfig(maps=3)
    assert evaluate.evaluation_env(EnvConfig(stall_steps=10), cfg).stall_steps == 0
    assert evaluate.evaluation_env(EnvConfig(stall_steps=10), cfg) == \
        evaluate.evaluation_env(EnvConfig(), cfg)


def test_the_bar_counts_the_episodes_to_drive_not_the_cached_ones(tmp_path, monkeypatch,
                                                                    no_episodes):
    """Issue 31: the demo's bar jumped to 541/560 in 2 s (cached results counted as work),
    then waited. Its total is what is driven; its title says how many methods were cached."""
    bars = []
    monkeypatch.setattr(evaluate, "progress_bar", lambda *a, **k: bars.append(Bar(*a, **k))
                        or bars[-1])
    cfg = evaluate.EvalConfig(maps=3, grid_v=(1.5, 4.0), grid_a=(6.0,))
    env = evaluate.evaluation_env(EnvConfig(), cfg)
    seeds = world.evaluation_seeds(cfg.eval_set, cfg.maps)
    cache = str(tmp_path / "cache")
    baseline = ("fixed", 1.5, 6.0)
    key = evaluate.cache_key(env, seeds, cfg, baseline)
    evaluate.cache_store(os.path.join(cache, f"{key}.json"), metrics([0.3] * 3))
    policy = os.path.join(demo.shipped_run(), "policy.npz")
    evaluate.evaluate(policy, EnvConfig(), cfg, str(tmp_path / "eval"), cache_dir=cache)
    (bar,) = bars
    assert no_episodes == [("fixed", 4.0, 6.0), ("policy",)]
    assert bar.total == bar.n == 2 * 3                      # fixed 4,6 and the policy
    assert bar.desc == "evaluate (1 of 2 methods cached)"


# ============================================================================ bad input, said


def test_a_corrupt_policy_stops_evaluate_before_any_episode(tmp_path, monkeypatch, capsys):
    """Issue 31: `evaluate` on a corrupt policy.npz drove the baseline and the rules first and
    failed at 75 %. It loads the policy first: one line, status 2, no episode."""
    def no_episode(*args, **kwargs):
        raise AssertionError("an episode was driven before the policy was checked")

    monkeypatch.setattr(evaluate, "run_method", no_episode)
    monkeypatch.chdir(tmp_path)                 # nothing of this test lands in the working tree
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(os.path.join(demo.shipped_run(), "config.json"), run / "config.json")
    good = pathlib.Path(demo.shipped_run(), "policy.npz").read_bytes()
    (run / "policy.npz").write_bytes(good[: len(good) // 2])
    assert cli.main(["evaluate", str(run), "--quiet", "--maps", "2"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "policy.npz" in err


def test_evaluate_says_when_it_leaves_probe_levels_out(tmp_path, capsys, no_episodes):
    """Issue 31: a run without v_max levels lost the probe-levels rule without a word."""
    cfg = evaluate.EvalConfig(maps=2)
    evaluate.evaluate(None, EnvConfig(v_max_levels=()), cfg, str(tmp_path / "a"),
                      include_grid=False, include_rules=True, progress=False)
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and "rule probe-levels left out" in out
    assert [m[1].name for m in no_episodes if m[0] == "rule"] == ["probe-2.5", "replan"]
    evaluate.evaluate(None, EnvConfig(v_max_levels=(2.5, 4.0)), cfg, str(tmp_path / "b"),
                      include_grid=False, include_rules=True, progress=False)
    assert capsys.readouterr().out == ""


def test_a_file_that_is_not_a_map_is_one_line_that_never_suggests_allow_pickle(tmp_path):
    """Issue 31: `drive --map /etc/passwd` passed on numpy's hint to load it with
    allow_pickle; a truncated .npz raised BadZipFile."""
    text = tmp_path / "passwd"
    text.write_text("root:x:0:0:root:/root:/bin/bash\n")
    broken = tmp_path / "broken.npz"
    with zipfile.ZipFile(broken, "w") as z:
        z.writestr("occupied.npy", b"x" * 1000)
    broken.write_bytes(broken.read_bytes()[:200])
    for path in (text, broken, pathlib.Path(demo.shipped_run(), "policy.npz")):
        with pytest.raises(ValueError) as e:
            mapfile.load_map(str(path))
        message = str(e.value)
        assert message.startswith(f"'{path}' is not a ugvlearn map") and "\n" not in message
        assert "pickle" not in message


def test_the_licence_setup_cfg_names_is_there():
    licence = (REPO / "LICENSE").read_text()
    assert licence.startswith("MIT License\n\nCopyright (c) 2026 the ugvlearn authors\n")
    assert 'THE SOFTWARE IS PROVIDED "AS IS"' in licence
    assert "license = MIT" in (REPO / "setup.cfg").read_text()


# ============================================================================ figures


def fake_runs(n=2):
    """Runs as ``figures.drive_maps`` returns them, on real maps, with straight-line traces:
    the baseline, then the policy along the very same path."""
    runs = []
    for seed in range(n):
        wm = world.map_from_seed(seed, 60)
        t = np.linspace(0.0, 10.0, 101)
        xy = wm.start + np.outer(t / 10.0, wm.goal - wm.start)
        trace = np.column_stack([t, xy, np.zeros_like(t), np.full_like(t, 2.0),
                                 np.zeros_like(t)])
        run = types.SimpleNamespace(outcome="goal", time=10.0, trace=trace,
                                    actions=np.tile([1.5, 6.0], (25, 1)))
        runs.append((seed, wm, {"baseline 1.5,6": run, "policy": run}))
    return runs


def test_trajectories_have_units_a_full_legend_off_the_map_and_both_paths_visible(tmp_path):
    """Issue 31: no axis labels or units, start and goal not in the legend, the legend over
    the goal, the baseline hidden under the policy."""
    fig = figures.plot_trajectories(fake_runs(), str(tmp_path / "t.png"))
    canvas = FigureCanvasAgg(fig)               # the figure comes back closed: draw it again
    canvas.draw()
    renderer = canvas.get_renderer()
    for ax in fig.axes:
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)")
        legend = ax.get_legend()
        labels = [t.get_text() for t in legend.get_texts()]
        assert {"start", "goal", "obstacle"} <= set(labels)
        assert any(x.startswith("baseline 1.5,6: goal, 10.0 s") for x in labels)
        # below the map: it covers neither the start, the goal nor a path
        assert legend.get_window_extent(renderer).y1 <= ax.get_window_extent(renderer).y0
        baseline, policy = ax.get_lines()[:2]
        assert baseline.get_linewidth() > 2 * policy.get_linewidth()     # shows around it
        assert baseline.get_zorder() < policy.get_zorder()
    assert (tmp_path / "t.png").stat().st_size > 0


def test_the_training_curve_labels_both_panels_and_explains_its_smoothing(tmp_path):
    """Issue 31: the right panel had no y label and "EW" was not explained."""
    log = {"step": np.arange(1.0, 41.0) * 50, "reward": np.linspace(-3, 0, 40),
           "outcome": np.array(["goal", "collision"] * 20),
           "mean_v_max": np.full(40, 3.0)}
    fig = figures.plot_training_curve(log, str(tmp_path / "c.png"))
    for ax in fig.axes:
        assert ax.get_xlabel() == "environment step" and ax.get_ylabel()
    assert "%" in fig.axes[1].get_ylabel()
    words = " ".join(t.get_text() for t in fig.findobj(lambda a: hasattr(a, "get_text")))
    assert "exponentially weighted moving average" in words and "EW" not in words
    assert "α = 0.05" in words


def test_the_profiles_label_every_panel_with_its_unit(tmp_path):
    fig = figures.plot_profiles(fake_runs(1), str(tmp_path / "p.png"))
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels == ["speed (m/s)", "yaw rate (rad/s)", "commanded v_max (m/s)",
                      "commanded a_max (m/s²)"]
    assert fig.axes[-1].get_xlabel() == "time (s)"
    words = " ".join(t.get_text() for t in fig.findobj(lambda a: hasattr(a, "get_text")))
    assert "Gaussian-smoothed (σ = 0.2 s)" in words


def test_a_family_set_is_driven_on_its_familys_maps_and_listed_by_the_cli():
    from ugvlearn import families
    env = dataclasses.replace(EnvConfig(), max_steps=3)
    cfg = evaluate.EvalConfig(maps=2, eval_set="gaps-val", workers=1)
    out = evaluate.run_method(env, ("fixed", 1.5, 6.0), families.family_seeds("gaps-val", 2), cfg)
    for seed, m in zip(families.family_seeds("gaps-val", 2), out):
        wm = families.family_map("gaps", int(seed))
        assert m["distance"] == pytest.approx(float(np.linalg.norm(wm.goal - wm.start)))
    parser = cli.build_parser()
    assert parser.parse_args(["evaluate", "RUN", "--set-name", "slalom-final"]).set_name == \
        "slalom-final"
