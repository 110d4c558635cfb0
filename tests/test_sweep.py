"""``ugvlearn sweep`` and ``evaluate``'s Ray backend: the plan, the summary, and on a local Ray
of 2 CPUs a 2 x 2 sweep, runs equal to the same runs trained alone, a failing run, an
interrupted and resumed sweep, a lost worker, and Ray episodes equal to the process pool's.

Every run is the tiny preset with 60 or 240 steps; one Ray instance serves the module.
"""

import csv
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import ugvlearn
from ugvlearn import cli, evaluate, train, world
from ugvlearn.plumbing import atomic, raycluster
from ugvlearn.sweep import plan as sweep_plan
from ugvlearn.sweep import runs as sweep_runs
from ugvlearn.sweep import summary as sweep_summary

REPO = os.path.dirname(os.path.dirname(os.path.abspath(ugvlearn.__file__)))
LONG = ["total_steps=240", "checkpoint_every=20", "eval_maps=0"]
"""A run long enough to be caught between its first checkpoint and its end."""


def rows(path, drop=("wall_time",)):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def assert_same_training(run_a, run_b):
    """Bit for bit: every array of policy.npz, and both logs but for their wall times."""
    a, b = atomic.load_npz(os.path.join(run_a, "policy.npz")), \
        atomic.load_npz(os.path.join(run_b, "policy.npz"))
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    for log in ("episodes.csv", "updates.csv"):
        assert rows(os.path.join(run_a, log)) == rows(os.path.join(run_b, log)), log


def attempts(run_dir):
    with open(run_dir + ".attempts.jsonl") as f:
        return [json.loads(line) for line in f]


def wait_for(condition, seconds, what):
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


# ============================================================================ without Ray


def test_seeds_values_and_the_plan(tmp_path):
    assert sweep_plan.parse_seeds("0-3") == (0, 1, 2, 3)
    assert sweep_plan.parse_seeds("0,2,5") == (0, 2, 5)
    assert sweep_plan.parse_seeds("1-2,7") == (1, 2, 7)
    for bad in ("3-1", "a", "1,1", ""):
        with pytest.raises(ValueError, match="--seeds"):
            sweep_plan.parse_seeds(bad)
    assert sweep_plan.split_values("[2.5,4.0],[2.5,4.5]") == ["[2.5,4.0]", "[2.5,4.5]"]
    assert sweep_plan.split_values('"a,b",c') == ['"a,b"', "c"]
    sc = sweep_plan.SweepConfig(preset="tiny", seeds=(0, 1),
                           sets=("total_steps=60", "sac.gamma=0.99,0.9",
                                 "env.v_max_levels=[2.5,4.0],[2.5,4.5]"))
    runs = sweep_plan.plan_runs(str(tmp_path), sc)
    assert len(runs) == 8 and len({r.run_dir for r in runs}) == 8
    assert [r.seed for r in runs] == [0, 1] * 4
    assert runs[0].setting == "sac.gamma=0.99 env.v_max_levels=[2.5,4.0]"     # first key slowest
    assert runs[2].setting == "sac.gamma=0.99 env.v_max_levels=[2.5,4.5]"
    assert runs[7].name.startswith("c03-") and runs[7].name.endswith("/seed-1")
    assert runs[7].config == train.make_config(
        "tiny", ["total_steps=60", "sac.gamma=0.9", "env.v_max_levels=[2.5,4.5]", "seed=1"])
    with pytest.raises(ValueError, match="--seeds"):
        sweep_plan.plan_runs(str(tmp_path), sweep_plan.SweepConfig(sets=("seed=1,2",)))
    with pytest.raises(ValueError, match="names a value twice"):
        sweep_plan.plan_runs(str(tmp_path), sweep_plan.SweepConfig(sets=("sac.gamma=0.9,0.9",)))
    with pytest.raises(ValueError, match="has no field 'gama'"):     # before anything runs
        sweep_plan.plan_runs(str(tmp_path), sweep_plan.SweepConfig(sets=("sac.gama=0.9,0.99",)))


def _result(success, base_success, time_reduction, vs_best=None):
    summary = {"policy": {"success": success, "travel_time": 10.0, "score": success / 2},
               "fixed 1.5,6": {"success": base_success}}
    report = {"summary": summary, "baseline": "fixed 1.5,6",
              "best_fixed": "fixed 4,6" if vs_best else "fixed 1.5,6",
              "success_gap_vs_baseline": success - base_success,
              "time_reduction_vs_baseline": time_reduction,
              "policy_vs_baseline": (0.2, 0.1, 0.3), "policy_vs_best_fixed": vs_best}
    return {"status": "finished", "report": report, "steps": 60, "train_wall": 1.0,
            "task_wall": 2.0}


def test_summary_means_intervals_and_criteria(tmp_path):
    sc = sweep_plan.SweepConfig(preset="tiny", seeds=(0, 1, 2), sets=("sac.gamma=0.99,0.9",))
    runs = sweep_plan.plan_runs(str(tmp_path), sc)
    results = {runs[0].name: _result(0.98, 0.995, 0.5),        # within 2 points, faster
               runs[1].name: _result(0.975, 0.995, 0.2),       # exactly 2 points, not faster
               runs[2].name: _result(0.90, 0.995, 0.6),
               runs[3].name: {"status": "failed", "error": "ValueError: boom"}}
    s = sweep_summary.summarize_sweep(sc, runs, results)
    assert len(s["runs"]) == 6 and len(s["configurations"]) == 2
    first, second = s["configurations"]
    assert first["evaluated"] == 3 and second["failed"] == 1 and second["evaluated"] == 0
    m, lo, hi = first["success"]
    assert m == pytest.approx(np.mean([0.98, 0.975, 0.90])) and lo < m < hi
    # Student-t over 3 seeds would reach 1.06: a success rate's interval stops at 100 %
    assert hi == 1.0 and (m, lo, hi) == evaluate.mean_ci([0.98, 0.975, 0.90], bounds=(0, 1))
    assert first["meeting"] == {"success": 2, "faster": 2, "beats_fixed": None}
    assert s["runs"][0]["criteria"] == {"success": True, "faster": True, "beats_fixed": None}
    assert [c["computable"] for c in s["criteria"]] == [True, True, False]
    assert [r["status"] for r in s["runs"][3:]] == ["failed", "pending", "pending"]
    md = sweep_summary.format_summary(s)
    assert "beats_fixed needs `--grid`" in md and "ValueError: boom" in md
    assert md.count("| c0") == 6
    graded = dict(sc.__dict__, grid=True)
    s = sweep_summary.summarize_sweep(sweep_plan.SweepConfig(**graded), runs[:1],
                              {runs[0].name: _result(0.98, 0.995, 0.5, (0.03, 0.01, 0.05))})
    assert s["runs"][0]["criteria"]["beats_fixed"] is True
    assert all(c["computable"] for c in s["criteria"])


def squeeze(md):
    """``md`` with every run of spaces one space (sweep.md pads its columns)."""
    return re.sub(" +", " ", md)


def tables(md):
    """The pipe tables of a Markdown text, each as its list of lines."""
    out, block = [], []
    for line in md.splitlines() + [""]:
        if line.startswith("|"):
            block.append(line)
        elif block:
            out, block = out + [block], []
    return out


def test_two_seeds_get_a_mean_and_n_no_impossible_interval_and_aligned_columns(tmp_path):
    """Issue 31: two seeds printed success `0.833 [-1.284, 2.951]`. With fewer than 3 seeds a
    configuration shows its mean and n=2; every interval stays where the mean can be; success
    is a percentage in every table; sweep.md names the method and its columns line up."""
    sc = sweep_plan.SweepConfig(preset="tiny", seeds=(0, 1, 2), sets=("sac.gamma=0.99,0.9",))
    runs = sweep_plan.plan_runs(str(tmp_path), sc)
    results = {runs[0].name: _result(1.0, 1.0, 0.10), runs[1].name: _result(0.6667, 1.0, 0.9),
               runs[3].name: _result(0.3, 1.0, 0.5), runs[4].name: _result(0.25, 1.0, 0.6),
               runs[5].name: _result(0.05, 1.0, 0.99)}
    s = sweep_summary.summarize_sweep(sc, runs, results)
    two, three = s["configurations"]
    assert two["evaluated"] == 2 and np.isnan(two["success"][1]) and np.isnan(two["score"][2])
    assert two["success"][0] == pytest.approx(0.83335)
    lo, hi = three["success"][1:]
    assert lo == 0.0 and 0 < hi < 1                   # the raw Student-t goes below 0
    assert three["time_reduction"][2] == 1.0           # "shorter than baseline": at most 100 %
    md = sweep_summary.format_summary(s)
    row = next(line for line in md.splitlines() if line.startswith("| sac.gamma=0.99 "))
    assert "83.3% (n=2)" in row and "[" not in row
    row = next(line for line in md.splitlines() if line.startswith("| sac.gamma=0.9 "))
    assert "20.0% [0.0%, 52.9%]" in row and "0.100 [0.000, 0.264]" in row
    assert "| 100.0% |" in squeeze(md)                 # a run's success: a percentage too
    assert "Student-t over the seeds" in md and "fewer than 3 seeds" in md
    assert len(tables(md)) == 2
    for table in tables(md):
        assert len({len(line) for line in table}) == 1, table
        bars = {tuple(i for i, ch in enumerate(line) if ch == "|") for line in table}
        assert len(bars) == 1, table


def test_the_sweep_bar_counts_each_runs_steps_as_it_trains(tmp_path, monkeypatch):
    """Issue 31: the sweep's bar sat at 0 % until a run ended. It counts training steps: each
    run's logged steps (episodes.csv, at most its total) while it runs, all of them once it
    has ended, none added for a stopped run."""
    class Bar:
        def __init__(self, total, enabled, initial=0, **kw):
            self.total, self.n, self.postfix = total, initial, ""

        def update(self, n):
            self.n += n

        def set_postfix_str(self, s):
            self.postfix = s

    monkeypatch.setattr(sweep_runs, "progress_bar", Bar)
    sc = sweep_plan.SweepConfig(preset="tiny", seeds=(0, 1, 2), sets=("total_steps=240",))
    runs = sweep_plan.plan_runs(str(tmp_path), sc)
    header = "episode,step,n_obstacles,reward\n"
    os.makedirs(runs[0].run_dir)
    with open(os.path.join(runs[0].run_dir, "episodes.csv"), "w") as f:
        f.write(header + "0,43,50,-0.8\n1,100,51,-1.0\n2,1")      # the last row half written
    assert sweep_runs.logged_step(runs[0].run_dir) == 100
    assert sweep_runs.logged_step(runs[1].run_dir) == 0
    bar = sweep_runs.StepBar(runs, ended=[runs[2].name])
    assert (bar.bar.total, bar.bar.n, bar.bar.postfix) == (720, 100 + 240, "1/3 runs ended")
    with open(os.path.join(runs[0].run_dir, "episodes.csv"), "a") as f:
        f.write("90,150,52,-1.0\n3,300,53,-0.5\n")    # training overshoots its total
    os.makedirs(runs[1].run_dir)
    with open(os.path.join(runs[1].run_dir, "episodes.csv"), "w") as f:
        f.write(header + "0,60,50,-0.8\n")
    bar.poll(runs[:2])
    assert bar.bar.n == 240 + 60 + 240
    bar.ended(runs[1], "interrupted")
    assert bar.bar.n == 540 and bar.bar.postfix == "2/3 runs ended"
    bar.ended(runs[0], "finished")
    assert bar.bar.n == 540


def test_a_run_comes_back_without_its_checkpoints(tmp_path):
    run = tmp_path / "run"
    (run / "ckpt-00000100").mkdir(parents=True)
    (run / "ckpt-00000100" / "replay.npz").write_bytes(b"big")
    (run / "LATEST").write_text("ckpt-00000100\n")
    (run / "eval").mkdir()
    (run / "eval" / "table.md").write_text("| policy |")
    (run / "policy.npz").write_bytes(b"weights")
    back = tmp_path / "back"
    sweep_runs.unpack_run(sweep_runs.pack_run(str(run)), str(back))
    assert sorted(p.relative_to(back).as_posix() for p in back.rglob("*")) == \
        ["eval", "eval/table.md", "policy.npz"]
    assert (back / "policy.npz").read_bytes() == b"weights"


def test_without_ray_the_commands_say_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)          # `import ray` raises ImportError
    assert cli.main(["sweep", "--preset", "tiny", "--out", str(tmp_path / "s")]) == 2
    assert capsys.readouterr().err == "ugvlearn sweep needs Ray: pip install -e '.[cluster]'\n"
    assert cli.main(["evaluate", str(tmp_path), "--backend", "ray"]) == 2
    assert "ugvlearn evaluate --backend ray needs Ray" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
    imported = subprocess.run(
        [sys.executable, "-c", "import sys, ugvlearn.cli, ugvlearn.sweep.runs, ugvlearn.evaluate; "
         "print('ray' in sys.modules)"], capture_output=True, text=True, timeout=60,
        env=dict(os.environ, PYTHONPATH=REPO))
    assert imported.stdout.strip() == "False"          # only the Ray code paths import it


def test_a_bad_override_stops_the_sweep_before_it_starts(tmp_path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "s"
    assert cli.main(["sweep", "--preset", "tiny", "--set", "sac.gama=0.9,0.99",
                     "--out", str(out), "--quiet"]) == 2
    assert "has no field 'gama'" in capsys.readouterr().err
    assert not out.exists()                   # so the corrected command can use the same --out


# ============================================================================ on Ray


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray of 2 CPUs whose workers would inherit 2 BLAS threads: the tasks' runtime
    env must bring them down to one."""
    ray = pytest.importorskip("ray")
    inherited = os.environ.get("OPENBLAS_NUM_THREADS")
    os.environ["OPENBLAS_NUM_THREADS"] = "2"
    try:
        ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR",
                 log_to_driver=False)
    finally:
        if inherited is None:
            del os.environ["OPENBLAS_NUM_THREADS"]
        else:
            os.environ["OPENBLAS_NUM_THREADS"] = inherited
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def alone(tmp_path_factory, one_blas_thread):
    """Runs trained alone in this process, with one BLAS thread: the short one the 2 x 2
    sweep has, and the long one the interrupted and the killed sweeps have."""
    root = tmp_path_factory.mktemp("alone")
    short = train.make_config("tiny", ["total_steps=60", "eval_maps=1", "sac.gamma=0.99",
                                       "seed=1"])
    train.train(str(root / "short"), short, progress=False)
    train.train(str(root / "long"), train.make_config("tiny", LONG + ["seed=1"]),
                progress=False)
    return {"short": str(root / "short"), "long": str(root / "long")}


def test_workers_run_this_tree_with_one_blas_thread(ray_local):
    info = ray_local.get(ray_local.remote(raycluster.worker_info).options(
        runtime_env=raycluster.worker_runtime_env()).remote())
    assert info["ugvlearn"] == ugvlearn.__file__
    assert info["OPENBLAS_NUM_THREADS"] == "1" and set(info["blas_threads"]) == {1}
    plain = ray_local.get(ray_local.remote(raycluster.worker_info).remote())
    assert set(plain["blas_threads"]) == {2}         # what the runtime env changed


def test_two_seeds_by_two_settings(ray_local, alone, tmp_path):
    lines = []
    sc = sweep_plan.SweepConfig(preset="tiny", seeds=(0, 1),
                           sets=("total_steps=60", "eval_maps=1", "sac.gamma=0.99,0.9"),
                           cache_dir=str(tmp_path / "cache"))
    summary = sweep_runs.run_sweep(str(tmp_path / "s"), sc, progress=False, say=lines.append)
    assert [r["status"] for r in summary["runs"]] == ["finished"] * 4
    assert [c["setting"] for c in summary["configurations"]] == \
        ["sac.gamma=0.99", "sac.gamma=0.9"]
    assert all(c["evaluated"] == 2 for c in summary["configurations"])
    assert sum(line.startswith("started  ") for line in lines) == 4
    assert sum(line.startswith("finished ") for line in lines) == 4
    # two runs in flight on 2 CPUs: the third starts only once one has finished (else it
    # takes the CPU a run lends Ray while it waits for its evaluation's episodes)
    starts = [i for i, line in enumerate(lines) if line.startswith("started  ")]
    ends = [i for i, line in enumerate(lines) if line.startswith("finished ")]
    assert starts[2] > ends[0] and starts[3] > ends[1]
    on_disk = json.loads((tmp_path / "s" / "sweep.json").read_text())
    assert [r["name"] for r in on_disk["runs"]] == [r["name"] for r in summary["runs"]]
    for r in summary["runs"]:
        report = json.loads((tmp_path / "s" / r["name"] / "eval" / "results.json")
                            .read_text())["report"]
        assert r["figures"]["score"] == report["summary"]["policy"]["score"]
    for c in summary["configurations"]:
        scores = [r["figures"]["score"] for r in summary["runs"] if r["setting"] == c["setting"]]
        assert c["score"][0] == pytest.approx(np.mean(scores))
    md = (tmp_path / "s" / "sweep.md").read_text()
    assert md.count("| c00-sac.gamma=0.99/seed-") == 2
    assert "| sac.gamma=0.9 | 2 | 2 | 0 |" in squeeze(md)
    with pytest.raises(ValueError, match="already holds a sweep"):
        sweep_runs.run_sweep(str(tmp_path / "s"), sc, progress=False)
    with pytest.raises(ValueError, match="runs the runs it planned"):
        sweep_runs.run_sweep(str(tmp_path / "s"), dataclasses.replace(sc, seeds=(0,)), resume=True)
    # the run inside the sweep is the same run trained alone
    run = tmp_path / "s" / "c00-sac.gamma=0.99" / "seed-1"
    assert train.load_run_config(str(run)) == train.load_run_config(alone["short"])
    assert_same_training(str(run), alone["short"])


def test_a_failing_run_is_reported_and_the_others_finish(ray_local, tmp_path):
    lines = []
    sc = sweep_plan.SweepConfig(preset="tiny", sets=("total_steps=60", "eval_maps=0",
                                                "env.obs_size=4,42"))
    summary = sweep_runs.run_sweep(str(tmp_path / "s"), sc, progress=False, say=lines.append)
    bad, good = summary["runs"]
    assert bad["status"] == "failed" and good["status"] == "finished"
    assert "ValueError: observation (2, 4, 4) is too small" in bad["result"]["error"]
    assert any(line.startswith("FAILED   c00-env.obs_size=4/seed-0: ValueError")
               for line in lines)
    assert len(attempts(str(tmp_path / "s" / bad["name"]))) == 1       # not retried
    assert (tmp_path / "s" / good["name"] / "policy.npz").exists()
    assert "## Failed runs" in (tmp_path / "s" / "sweep.md").read_text()


def test_an_interrupted_sweep_resumes(ray_local, alone, tmp_path):
    """SIGINT to a sweep (a second Ray driver, joining this cluster with --address) once its
    short run has finished and its long run has a checkpoint; --resume skips the first and
    continues the second from its checkpoint, to the result of an uninterrupted run."""
    out = tmp_path / "s"
    address = ray_local.get_runtime_context().gcs_address
    env = dict(os.environ, PYTHONPATH=REPO, OPENBLAS_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "ugvlearn", "sweep", "--preset", "tiny", "--seeds", "1",
           "--set", "checkpoint_every=20", "--set", "eval_maps=0", "--set",
           "total_steps=60,240", "--address", address, "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    short, long_ = out / "c00-total_steps=60" / "seed-1", out / "c01-total_steps=240" / "seed-1"

    def short_done_long_mid():
        try:
            done = json.loads((out / "sweep.json").read_text())["runs"][0]["status"]
        except (OSError, ValueError, KeyError):
            return False
        return done == "finished" and sweep_runs.checkpoint_step(str(long_)) > 0

    try:
        wait_for(short_done_long_mid, 120, "the short run to finish and the long one to "
                                           "checkpoint")
        assert not (long_ / "policy.npz").exists(), "the long run ended before the Ctrl-C"
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, text
    assert "Ctrl-C: stopping the runs" in text and f"--resume {out}" in text
    assert not (long_ / "policy.npz").exists()
    stopped_at = sweep_runs.checkpoint_step(str(long_))
    assert 0 < stopped_at < 240
    short_policy = (short / "policy.npz").stat().st_mtime_ns

    lines = []
    summary = sweep_runs.run_sweep(str(out), resume=True, progress=False, say=lines.append)
    assert [r["status"] for r in summary["runs"]] == ["finished", "finished"]
    assert f"skipped  {summary['runs'][0]['name']} (finished)" in lines
    assert (short / "policy.npz").stat().st_mtime_ns == short_policy and \
        len(attempts(str(short))) == 1                                   # not retrained
    assert [a["from_step"] for a in attempts(str(long_))] == [0, stopped_at]
    assert_same_training(str(long_), alone["long"])


def test_a_lost_worker_is_retried_and_resumes_from_its_checkpoint(ray_local, alone, tmp_path):
    run = tmp_path / "s" / "c00-preset" / "seed-1"
    killed = []

    def kill_after_first_checkpoint():
        wait_for(lambda: sweep_runs.checkpoint_step(str(run)) > 0, 120, "a checkpoint")
        pid = attempts(str(run))[0]["pid"]
        os.kill(pid, signal.SIGKILL)                   # the worker this test's Ray started
        killed.append(sweep_runs.checkpoint_step(str(run)))

    killer = threading.Thread(target=kill_after_first_checkpoint, daemon=True)
    killer.start()
    sc = sweep_plan.SweepConfig(preset="tiny", seeds=(1,), sets=tuple(LONG))
    summary = sweep_runs.run_sweep(str(tmp_path / "s"), sc, progress=False, say=lambda s: None)
    killer.join(timeout=5)
    assert killed and summary["runs"][0]["status"] == "finished"
    tries = attempts(str(run))
    assert len(tries) == 2 and tries[1]["from_step"] >= killed[0] > 0
    assert summary["runs"][0]["result"]["attempt"] == 2
    assert_same_training(str(run), alone["long"])


def test_a_worker_that_cannot_see_the_sweep_sends_the_run_back(ray_local, tmp_path):
    """A task that does not find the driver's token (no shared filesystem) returns its run
    directory, checkpoints left out, for the driver to unpack."""
    sc = sweep_plan.SweepConfig(preset="tiny", sets=("total_steps=60", "eval_maps=0"))
    run, = sweep_plan.plan_runs(str(tmp_path / "worker"), sc)
    result = sweep_runs.run_task(run, sc, str(tmp_path / "worker"), token="not the driver's")
    assert result["status"] == "finished" and result["steps"] >= 60
    back = tmp_path / "driver"
    sweep_runs.unpack_run(result["files"], str(back))
    assert (back / "policy.npz").read_bytes() == \
        open(os.path.join(run.run_dir, "policy.npz"), "rb").read()
    assert (back / "episodes.csv").exists() and not list(back.glob("ckpt-*"))


def test_ray_episodes_give_the_process_pools_table(ray_local, alone, monkeypatch, capsys):
    """Episodes as Ray tasks give the process pool's per-map results, report and table to the
    byte (two fixed settings and the policy on 2 maps); `ugvlearn evaluate --backend ray` hands
    that backend to the evaluation."""
    cfg = train.load_run_config(alone["short"])
    policy = os.path.join(alone["short"], "policy.npz")
    env = dataclasses.replace(cfg.env, info_timing=False, n_obstacles=250)
    seeds = world.evaluation_seeds("test", 2)
    per_map, reports = {}, {}
    for backend in ("process", "ray"):
        ecfg = evaluate.EvalConfig(grid_v=(4.5,), grid_a=(6.0,), workers=2, backend=backend)
        results = evaluate.fixed_results(env, seeds, ecfg, None)
        results["policy"] = evaluate.run_method(env, ("policy",), seeds, ecfg, policy)
        per_map[backend] = json.dumps(results, sort_keys=True)
        reports[backend] = evaluate.compare(results, ecfg)
    assert per_map["ray"] == per_map["process"]
    assert json.dumps(reports["ray"]) == json.dumps(reports["process"])
    table = evaluate.format_table(reports["ray"], aligned=True)     # as the command prints it
    assert table == evaluate.format_table(reports["process"], aligned=True)
    assert "| policy " in table
    seen = []
    monkeypatch.setattr(evaluate, "evaluate", lambda policy, env, ecfg, out, **kw:
                        seen.append(ecfg) or reports["ray"])
    assert cli.main(["evaluate", alone["short"], "--maps", "3", "--backend", "ray"]) == 0
    assert [c.backend for c in seen] == ["ray"] and table in capsys.readouterr().out


def test_a_sweep_caches_where_the_other_commands_do_and_refuses_sac_seed(tmp_path,
                                                                         monkeypatch):
    """Issue 31: a sweep cached in `runs/.cache` under the current directory; it uses the
    user's cache directory (`plumbing.cachedir`, here UGVLEARN_CACHE), as train, evaluate and
    demo do. A `--set sac.seed=...` axis is refused, as `train` refuses it (the run's seed is
    `seed`: `--seeds`)."""
    monkeypatch.setenv("UGVLEARN_CACHE", str(tmp_path / "cache"))
    assert sweep_plan.SweepConfig().cache_dir == str(tmp_path / "cache")
    sc = sweep_plan.SweepConfig(preset="tiny", sets=("sac.seed=1,2",))
    with pytest.raises(ValueError, match=r"'sac\.seed': the run sets it from 'seed'"):
        sweep_plan.plan_runs(str(tmp_path / "s"), sc)
