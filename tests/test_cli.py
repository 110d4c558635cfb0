"""The ``ugvlearn`` command: help, version, one-line errors with exit status 2, and a Ctrl-C
or a kill in any phase of a command: one line, status 130 or 143."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from ugvlearn import __version__, cli


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("demo", "train", "evaluate", "simrover", "drive"):
        assert cmd in out


def test_version(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == __version__


def test_user_errors_are_one_line_and_exit_2(tmp_path, capsys):
    assert cli.main(["evaluate", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["train", "--set", "no_such_field=1", "--no-eval"]) == 2
    assert "has no field 'no_such_field'" in capsys.readouterr().err


def test_python_dash_m_is_the_same_command():
    r = subprocess.run([sys.executable, "-m", "ugvlearn", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "simrover" in r.stdout


def test_the_shipped_run_is_the_laptop_preset_and_the_demo_evaluates_it(tmp_path, capsys):
    """The package ships a run `ugvlearn train` (laptop preset) produced; `ugvlearn demo`
    compares its policy with the baseline, the best fixed setting and the rules, reading their
    results from the shipped precomputed ones (no fixed or rule episode is driven: the cache
    holds no more than what was copied), and writes the table and figures."""
    import dataclasses
    import os

    from ugvlearn import demo, train
    from ugvlearn.autopilot.drive.loop import env_config_for, load_policy, load_run_env
    from ugvlearn.plumbing import runlog

    run = demo.shipped_run()
    assert run is not None, "no trained policy ships with the package"
    shipped = train.load_run_config(run)
    # the seed chosen on `val` among the preset's training seeds 0-3 (benchmarks/RESULTS.md)
    assert shipped.seed in range(4)
    assert dataclasses.asdict(shipped) == dataclasses.asdict(
        train.make_config("laptop", [f"seed={shipped.seed}"]))
    log = runlog.read_csv(os.path.join(run, "episodes.csv"))
    assert int(log["step"][-1]) >= shipped.total_steps
    policy = load_policy(run)
    assert policy.agent.obs_shape == (3, 42, 42) and load_run_env(run) == shipped.env
    assert env_config_for(policy, shipped.env) == shipped.env
    cache = tmp_path / "cache"
    assert demo.run(out=str(tmp_path / "demo"), progress=False, cache_dir=str(cache)) == 0
    out = capsys.readouterr().out
    with open(demo.precomputed_path()) as f:
        assert len(list(cache.glob("*.json"))) == len(json.load(f)["entries"])
    rows = [line.split(" |")[0].rstrip() for line in out.splitlines() if line.startswith("| ")]
    assert {"| policy", "| fixed 1.5,6 (baseline)", "| rule probe-2.5", "| rule probe-levels",
            "| rule replan"} <= set(rows)
    assert sum(r.endswith("(best fixed)") for r in rows) == 1 and len(rows) == 1 + 6
    for label in ("baseline", "best fixed (fixed ", "rule probe-2.5", "rule replan"):
        assert f"score(policy) - score({label}" in out
    assert out.count("95 % CI") == 5
    for name in ("table.md", "trajectories.png", "profiles.png", "training_curve.png"):
        assert (tmp_path / "demo" / name).stat().st_size > 0
    table = (tmp_path / "demo" / "table.md").read_text()
    assert table.count("| fixed ") == 24
    # digit for digit the table of the shipped policy (issue 19: refactors move nothing); a
    # change that means to move it (a new shipped run) replaces tests/data/demo_table.md
    pinned = pathlib.Path(__file__).parent / "data" / "demo_table.md"
    assert table == pinned.read_text(), "the demo's table moved: diff it with " + str(pinned)


def test_the_demos_precomputed_results_are_what_evaluate_computes():
    """`ugvlearn/data/demo_results.json` holds, under the cache keys the demo's evaluation
    computes, every fixed setting and rule on the demo's maps; the baseline, the best fixed
    setting and the rules driven afresh on 2 of those maps give the same metrics."""
    from ugvlearn import demo, evaluate

    env, cfg, seeds = demo.demo_evaluation()
    with open(demo.precomputed_path()) as f:
        shipped = json.load(f)
    assert shipped["seeds"] == [int(s) for s in seeds]
    methods = {**evaluate.fixed_methods(cfg), **evaluate.rule_methods(env)}
    keys = {name: evaluate.cache_key(env, seeds, cfg, m) for name, m in methods.items()}
    assert set(keys.values()) == set(shipped["entries"]) and len(keys) == 24 + 3
    metrics = {shipped["entries"][k]["method"]: shipped["entries"][k]["metrics"]
               for k in keys.values()}
    assert {name: len(m) for name, m in metrics.items()} == {name: 20 for name in methods}
    best = evaluate.compare(metrics, cfg)["best_fixed"]
    again = [n for n in methods if n in ("fixed 1.5,6", best) or n.startswith("rule ")]
    fresh = evaluate.cached_results(env, {n: methods[n] for n in again}, seeds[:2], cfg, None)
    for name in again:
        assert fresh[name] == metrics[name][:2], name


def two_map_report() -> dict:
    """``evaluate.compare``'s report of a policy and the baseline that both reach the goal on
    two maps: what a stubbed ``evaluate.evaluate`` returns."""
    from ugvlearn import evaluate

    metrics = [{"outcome": "goal", "time": 9.0, "speed": 3.0, "score": 0.5, "mean_v_max": 3.0,
                "mean_a_max": 6.0}] * 2
    return evaluate.compare({"fixed 1.5,6": metrics, "policy": metrics}, evaluate.EvalConfig())


def test_evaluate_runs_the_rules_by_default_and_reads_the_final_set(tmp_path, monkeypatch,
                                                                    capsys):
    """`ugvlearn evaluate RUN` hands the rules, the set and its size to the evaluation:
    rules unless --no-rules, all maps of --set-name (final: 500) unless --maps."""
    from ugvlearn import demo, evaluate

    report = two_map_report()
    seen = []
    monkeypatch.setattr(evaluate, "evaluate", lambda policy, env, ecfg, out, **kw:
                        seen.append((ecfg.eval_set, ecfg.maps, kw["include_rules"])) or report)
    out = str(tmp_path / "eval")
    run = demo.shipped_run()
    assert cli.main(["evaluate", run, "--out", out, "--quiet"]) == 0
    assert cli.main(["evaluate", run, "--out", out, "--set-name", "final", "--no-rules"]) == 0
    assert cli.main(["evaluate", run, "--out", out, "--set-name", "final", "--maps", "7"]) == 0
    assert seen == [("test", 200, True), ("final", 500, False), ("final", 7, True)]
    with pytest.raises(SystemExit):
        cli.main(["evaluate", run, "--set-name", "finale"])
    assert "invalid choice: 'finale'" in capsys.readouterr().err


# ------------------------------------------------------------------- Ctrl-C and kill

REPO = pathlib.Path(__file__).resolve().parent.parent


def stopped(args, ready, signum, cwd, to_group=True, timeout=120):
    """Run ``python -m ugvlearn *args`` in ``cwd`` as a terminal runs a job (its own process
    group), wait until ``ready()``, then send ``signum`` to the whole group (what Ctrl-C in a
    terminal does: the command's worker processes get it too) or, with ``to_group`` False, to
    the command alone (what ``kill`` does). Returns (exit status, everything it printed)."""

    env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "ugvlearn", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert proc.poll() is None, "ended before the signal: " + proc.communicate()[0]
            assert time.monotonic() < deadline, "timed out before the signal"
            time.sleep(0.05)
        assert proc.poll() is None, "ended before the signal: " + proc.communicate()[0]
        if to_group:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            left = subprocess.run(["ps", "-o", "pid,stat,args", "--sid", str(proc.pid)],
                                  capture_output=True, text=True).stdout
            pytest.fail(f"{args}: still there 60 s after the signal (exited: {proc.poll()}):\n"
                        f"{left}")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    return proc.returncode, out


def latest_step(run):
    try:
        return int((run / "LATEST").read_text().strip()[len("ckpt-"):])
    except (OSError, ValueError):
        return 0


def test_train_stopped_in_any_phase_says_so_in_one_line_with_130_or_143(tmp_path):
    """SIGINT and SIGTERM end `ugvlearn train` with the shell's status for the signal and one
    line, never a traceback (from it or from its worker processes), whatever it is doing:
    training (a first Ctrl-C: the episode, a checkpoint), training (kill: at once), model
    selection, the final evaluation; `evaluate` too. The checkpoint stays intact and
    `--resume` goes on from it each time."""

    from ugvlearn import train

    run = tmp_path / "run"
    resume = ["train", "--resume", str(run), "--quiet"]
    status, out = stopped(["train", "--preset", "tiny", "--set", "select_maps=2", "--set",
                           "eval_maps=20", "--out", str(run), "--quiet"],
                          lambda: latest_step(run) > 0, signal.SIGINT, tmp_path)
    assert status == 130 and "Traceback" not in out, out
    assert f"saved a checkpoint at step {latest_step(run)}; continue with" in out
    first = latest_step(run)

    status, out = stopped(resume, lambda: latest_step(run) > first, signal.SIGTERM, tmp_path,
                          to_group=False)
    assert status == 143 and "Traceback" not in out, out
    assert f"SIGTERM: stopped; `ugvlearn train --resume {run}` continues from its last " \
           "checkpoint" in out
    train.load_checkpoint(str(run))                              # intact

    total = train.load_run_config(str(run)).total_steps
    status, out = stopped(resume, lambda: latest_step(run) >= total, signal.SIGINT,
                          tmp_path)                             # in model selection
    assert status == 130 and "Traceback" not in out, out
    assert not (run / "policy.npz").exists()

    seen = []

    def evaluating():                      # policy.npz is written last, then the evaluation
        if (run / "policy.npz").exists():
            seen.append(time.monotonic())
        return bool(seen) and time.monotonic() > seen[0] + 1

    status, out = stopped(resume, evaluating, signal.SIGINT, tmp_path)
    assert status == 130 and "Traceback" not in out, out
    assert f"stopped in the evaluation; the run is complete: `ugvlearn evaluate {run}`" in out

    t0 = time.monotonic()
    status, out = stopped(["evaluate", str(run), "--maps", "20", "--quiet"],
                          lambda: time.monotonic() > t0 + 4, signal.SIGTERM, tmp_path,
                          to_group=False)
    assert status == 143 and "Traceback" not in out, out
    assert "ugvlearn evaluate: SIGTERM: stopped" in out


def test_demo_stopped_by_ctrl_c_says_so_in_one_line_with_130(tmp_path):

    t0 = time.monotonic()
    status, out = stopped(["demo", "--out", str(tmp_path / "demo"), "--quiet"],
                          lambda: time.monotonic() > t0 + 4, signal.SIGINT, tmp_path)
    assert status == 130 and "Traceback" not in out, out
    assert out.strip().endswith("ugvlearn demo: SIGINT: stopped; run it again to finish "
                                "(what it finished is cached)")


def test_a_sweep_stopped_by_sigterm_exits_143(tmp_path, monkeypatch, capsys):
    """The sweep stops its runs on a SIGTERM as on a Ctrl-C (each at a checkpoint), and exits
    with SIGTERM's status."""
    pytest.importorskip("ray")
    from ugvlearn.sweep import runs as sweep_runs

    def run_sweep(out, sc, **kwargs):          # as the real one: stopped, it says so and
        assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None), \
            "a SIGTERM would kill the sweep, with no stop of its runs"
        try:                                   # returns its summary
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        except KeyboardInterrupt:
            print(f"stopped; continue with `ugvlearn sweep --resume {out}`")
        os.makedirs(out, exist_ok=True)
        pathlib.Path(out, "sweep.md").write_text("# Sweep\n")
        return {"runs": [{"status": "finished"}, {"status": "interrupted"}]}

    monkeypatch.setattr(sweep_runs, "run_sweep", run_sweep)
    assert cli.main(["sweep", "--preset", "tiny", "--out", str(tmp_path / "s")]) == 143
    assert "stopped; continue with `ugvlearn sweep --resume" in capsys.readouterr().out


def test_every_commands_help_gives_its_exit_statuses(capsys):
    for command in ("train", "evaluate", "sweep", "demo", "notebooks"):
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        out = capsys.readouterr().out
        assert "exit status:" in out, command
        assert "130  interrupted (Ctrl-C, SIGINT)" in out and "143  SIGTERM (kill)" in out


def test_a_stop_raised_where_python_drops_exceptions_comes_again(capsys):
    """A signal handled inside a ``__del__`` (or a hook run at a fork: a pool starting its
    workers) raises its KeyboardInterrupt where Python prints and drops it; the stop is not
    lost: the signal comes again a moment later, and nothing is printed."""

    class Dropper:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)                       # the handler runs here

    with pytest.raises(KeyboardInterrupt), cli._stop_on_signals() as caught:
        Dropper()
        time.sleep(5)
        pytest.fail("the stop was lost")
    assert caught.signum == signal.SIGINT
    assert "Exception ignored" not in capsys.readouterr().err


NO_ORPHAN = """
import multiprocessing, os, signal, time, types
from multiprocessing import popen_fork
from ugvlearn import cli

def close_after_kill(fd, armed=[True]):       # popen_fork's first os.close after the fork:
    if armed[0]:                               # the signal comes there, in Process.start
        armed[0] = False
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.2)
    os.close(fd)

popen_fork.os = types.SimpleNamespace(**{**vars(os), "close": close_after_kill})
try:
    with cli._stop_on_signals():
        multiprocessing.get_context("fork").Process(target=time.sleep, args=(20,)).start()
        time.sleep(10)
    print("not stopped")
except KeyboardInterrupt:
    try:
        os.waitpid(-1, os.WNOHANG)             # (0, 0): a child still runs
        print("stopped; a child is still there")
    except ChildProcessError:
        print("stopped; no child left")
"""


def test_a_stop_while_a_worker_is_being_started_leaves_no_worker_behind(tmp_path):
    """A signal that comes between the fork of a worker and the line where multiprocessing
    records it waits for that line: stopped there, the worker would be known to no one and
    stay (idle, holding the terminal's output) after the command has ended."""
    out = tmp_path / "out"                    # not a pipe: a worker left behind holds it
    with open(out, "w") as f:
        subprocess.run([sys.executable, "-c", NO_ORPHAN], cwd=tmp_path, stdout=f,
                       stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONPATH=str(REPO)),
                       timeout=60)
    assert out.read_text().strip() == "stopped; no child left", out.read_text()


# ------------------------------------------------------------------- one name per thing (issue 31)


@pytest.mark.parametrize("argv, unknown", [(["train", "--bogus"], "--bogus"),
                                           (["train", "--run", "x", "--preset", "none"],
                                            "--run x"),
                                           (["evaluate", "RUN", "--bogus"], "--bogus"),
                                           (["sweep", "--bogus"], "--bogus"),
                                           (["demo", "--bogus"], "--bogus")])
def test_a_wrong_flag_prints_its_subcommands_usage(argv, unknown, capsys):
    """Issue 31: `ugvlearn train --out DIR` (then unknown) failed with the top-level usage,
    `usage: ugvlearn [-h] [--version] COMMAND ...`, which shows no flag of train's. An argument
    a subcommand does not know is its error, with its usage (train's `--run` is gone: `--out`)."""
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: ugvlearn {argv[0]} ")
    assert err.endswith(f"ugvlearn {argv[0]}: error: unrecognized arguments: {unknown}\n")


def test_out_is_the_directory_every_command_writes_into(tmp_path, monkeypatch):
    """Issue 31: `train --run DIR` but `evaluate --out DIR`, `sweep --out DIR`, `demo --out
    DIR`: one name now, `--out`, and `ugvlearn train --out DIR` trains into DIR."""
    from ugvlearn import train

    parser = cli.build_parser()
    for argv in (["train"], ["evaluate", "RUN"], ["sweep"], ["demo"]):
        assert parser.parse_args([*argv, "--out", "D"]).out == "D", argv
    seen = []

    def fake_train(run_dir, cfg=None, **kwargs):
        seen.append(run_dir)
        pathlib.Path(run_dir).mkdir()
        (pathlib.Path(run_dir) / "policy.npz").write_bytes(b"")
        return os.path.join(run_dir, "policy.npz")

    monkeypatch.setattr(train, "train", fake_train)
    out = str(tmp_path / "run")
    assert cli.main(["train", "--preset", "tiny", "--out", out, "--no-eval", "--quiet"]) == 0
    assert seen == [out]


def test_the_evaluation_cache_is_where_cachedir_says(tmp_path, monkeypatch):
    """Issue 31: `demo`, `train` and `evaluate` cached in `runs/.cache` under the current
    directory; they use the user's cache directory (here the tests' UGVLEARN_CACHE)."""
    from ugvlearn import demo, evaluate, train
    from ugvlearn.plumbing import cachedir

    report = two_map_report()
    seen = []
    monkeypatch.setattr(evaluate, "evaluate", lambda policy, env, ecfg, out, **kw:
                        seen.append(kw["cache_dir"]) or report)
    monkeypatch.setattr(train, "train", lambda run_dir, cfg=None, **kw: demo.shipped_run()
                        + "/policy.npz")
    cache = os.environ["UGVLEARN_CACHE"]
    assert cachedir.cache_dir() == cache
    assert cli.main(["evaluate", demo.shipped_run(), "--out", str(tmp_path / "e"),
                     "--quiet"]) == 0
    assert seen == [cache]
    assert cli.main(["train", "--preset", "tiny", "--out", str(tmp_path / "t"),
                     "--quiet"]) == 0
    assert seen == [cache] * 2

    class Seeded(Exception):
        pass

    def seed_cache(cache_dir):
        seen.append(cache_dir)
        raise Seeded

    monkeypatch.setattr(demo, "seed_cache", seed_cache)
    with pytest.raises(Seeded):
        demo.run(out=str(tmp_path / "demo"), progress=False)
    assert seen == [cache] * 3


@pytest.mark.parametrize("command", ["evaluate", "demo", "train", "sweep"])
def test_the_help_says_where_the_cache_is_and_that_it_may_go(command, capsys):
    from ugvlearn.plumbing import cachedir

    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    out = " ".join(capsys.readouterr().out.split())      # unwrapped
    assert f"evaluation cache: {cachedir.cache_dir()} ($UGVLEARN_CACHE" in out
    assert "delete it at any time" in out


def test_the_cache_directory_of_each_platform(tmp_path, monkeypatch):
    """`cachedir.cache_dir`: UGVLEARN_CACHE first, then the platform's user cache directory
    (Linux: an absolute XDG_CACHE_HOME, else ~/.cache; macOS ~/Library/Caches; Windows
    %LOCALAPPDATA%\\ugvlearn\\Cache)."""
    from ugvlearn.plumbing.cachedir import cache_dir

    home = tmp_path / "home"
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("UGVLEARN_CACHE", str(tmp_path / "mine"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("LOCALAPPDATA", str(tmp_path / "local"))
    for platform in ("linux", "darwin", "win32"):
        assert cache_dir(platform) == str(tmp_path / "mine")
    monkeypatch.setenv("UGVLEARN_CACHE", "")                 # empty: not set
    assert cache_dir("linux") == str(tmp_path / "xdg" / "ugvlearn")
    assert cache_dir("darwin") == str(home / "Library" / "Caches" / "ugvlearn")
    assert cache_dir("win32") == os.path.join(tmp_path / "local", "ugvlearn", "Cache")
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/xdg")     # ignored, as XDG says
    assert cache_dir("linux") == str(home / ".cache" / "ugvlearn")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.delenv("UGVLEARN_CACHE")
    assert cache_dir("linux") == str(home / ".cache" / "ugvlearn")
    monkeypatch.delenv("LOCALAPPDATA")
    assert cache_dir("win32") == os.path.join(home, "AppData", "Local", "ugvlearn", "Cache")
