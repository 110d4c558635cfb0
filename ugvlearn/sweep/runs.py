"""``ugvlearn sweep``: every (seed x setting) of a preset as its own ``ugvlearn train`` run, each
a Ray task, and the table of their evaluations (``sweep.md``, ``sweep.json``).

Read ``train.py`` first (one run, its atomic checkpoints, Ctrl-C and ``--resume``), then
``evaluate.py`` (one run's report and its confidence intervals): this module only schedules
runs of ``train.train`` on Ray, evaluates each with ``evaluate.evaluate`` and tabulates the
reports. It and ``evaluate``'s ``backend='ray'`` reach Ray, an optional extra (``pip install
-e '.[cluster]'``), through ``raycluster``::

    ugvlearn sweep --preset laptop --seeds 0-3 --set sac.gamma=0.95,0.99 [--address ADDR]

Settings: ``--set key=v1,v2`` with several values is one axis of the sweep (commas inside
brackets do not split: ``--set env.v_max_levels=[2.5,4.0],[2.5,4.5]``); the configurations
are every combination of the axes, the first key varying slowest; a ``--set`` with one value
applies to every configuration. Every configuration runs every seed (``--seeds 0-3``,
``0,2,5``). The run ``(c, seed)`` is exactly ``ugvlearn train --preset P --set ... --set
seed=N``: trained with ``OPENBLAS_NUM_THREADS=1`` it is that run bit for bit.

A sweep directory::

    SWEEP/sweep-config.json            the SweepConfig (what --resume reads)
    SWEEP/sweep.md, sweep.json         the summary, rewritten whenever a run ends: every run's
                                       status and figures; per configuration the mean and
                                       95 % CI over seeds and how many seeds meet each
                                       criterion. sweep.json's finished runs are what
                                       --resume skips.
    SWEEP/c00-<setting>/seed-0/        a run directory as `ugvlearn train` writes it, with its
                                       evaluation in eval/ (as `ugvlearn train`'s: the
                                       baseline, or with --grid the whole fixed grid)
    SWEEP/c00-<setting>/seed-0.attempts.jsonl   one line per start of the run's task

Where it runs: with no address, a local Ray instance with every CPU of the machine; with
``--address`` (or ``RAY_ADDRESS``) the cluster there (``ray start --head`` on one machine,
``ray start --address HEAD:6379`` on the others). Each run is one task of ``--cpus-per-run``
CPUs; its evaluation's episodes are Ray tasks too, and while a run waits for them Ray lends its
CPU to them or to the next run (so a run's "finished" line may come after later runs').

Filesystem: the sweep directory is meant to be on a filesystem that the driver and every
worker share (one machine, or NFS on a cluster): a task writes its run where the driver reads
it, and a retried or resumed task continues from the checkpoint it finds there. A task checks
that it sees the driver's sweep directory (``.sweep-token``). Where it does not, it writes the
run under the same path on its own node and sends the run directory back through Ray's object
store when it ends (without its checkpoints), so that the driver's copy and sweep.md are
complete; but then a run retried on another node starts again from scratch, and the driver
prints no "started" lines (it reads them from the attempts files).

Faults: a run that raises is reported with its error and not retried (``retry_exceptions``
off); the others go on. A worker lost mid-run is retried by Ray (``max_retries``) and resumes
from its last checkpoint. Ctrl-C cancels the tasks: a queued run never starts, a training run
takes its own Ctrl-C path (finishes its episode, checkpoints, stops); a second Ctrl-C stops at
once, which leaves every run at its last complete checkpoint (train's are atomic). ``ugvlearn
sweep --resume SWEEP`` then skips the finished runs and resumes the others.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import secrets
import shutil
import tarfile
import time

import numpy as np

from ugvlearn import evaluate, train
from ugvlearn.plumbing import configs
from ugvlearn.plumbing.atomic import write_json_atomic, write_text_atomic
from ugvlearn.plumbing.progress import progress_bar
from ugvlearn.plumbing.raycluster import connect_ray, worker_runtime_env
from ugvlearn.plumbing.runlog import read_csv
from ugvlearn.sweep.plan import SweepConfig, SweepRun, plan_runs
from ugvlearn.sweep.summary import run_figures, write_summary

# ============================================================================ one run (a task)


def run_task(run: SweepRun, sc: SweepConfig, sweep_dir: str, token: str) -> dict:
    """The body of a run's Ray task: train the run (or resume it from its checkpoint),
    evaluate it, and return its figures (and its files when the driver cannot see them)."""
    t0 = time.perf_counter()
    shared = _sees_driver(sweep_dir, token)
    attempt = _record_attempt(run)
    policy = _train_or_resume(run)
    out = {"status": "interrupted", "attempt": attempt, "node": _node()}
    if os.path.exists(policy):
        out.update(status="finished", report=_evaluate_run(run, sc, policy),
                   **_train_figures(run.run_dir))
    out["task_wall"] = time.perf_counter() - t0
    if not shared:
        out["files"] = pack_run(run.run_dir)
    return out


def _sees_driver(sweep_dir: str, token: str) -> bool:
    try:
        with open(os.path.join(sweep_dir, ".sweep-token")) as f:
            return f.read().strip() == token
    except OSError:
        return False


def _node() -> str:
    import ray

    return ray.util.get_node_ip_address()


def _record_attempt(run: SweepRun) -> int:
    """Append this start of the run's task to its attempts file; returns its number."""
    path = run.run_dir + ".attempts.jsonl"
    os.makedirs(os.path.dirname(path), exist_ok=True)
    n = 1
    if os.path.exists(path):
        with open(path) as f:
            n += sum(1 for _ in f)
    with open(path, "a") as f:
        f.write(json.dumps({"attempt": n, "node": _node(), "pid": os.getpid(),
                            "from_step": checkpoint_step(run.run_dir),
                            "time": time.time()}) + "\n")
    return n


def checkpoint_step(run_dir: str) -> int:
    """The step of the run's newest complete checkpoint (0: none)."""
    try:
        with open(os.path.join(run_dir, "LATEST")) as f:
            folder = os.path.join(run_dir, f.read().strip())
        with open(os.path.join(folder, "state.json")) as f:
            return int(json.load(f)["run"]["step"])
    except (OSError, KeyError, ValueError):
        return 0


def _train_or_resume(run: SweepRun) -> str:
    """Train the run, or continue it: from its checkpoint if it has one (a retried task, or
    --resume), not at all if it has its final policy; returns the policy's path."""
    d, cfg = run.run_dir, run.config
    policy = os.path.join(d, "policy.npz")
    if os.path.exists(os.path.join(d, "config.json")) and train.load_run_config(d) != cfg:
        raise ValueError(f"'{d}' holds another run than this sweep's {run.name}")
    selected = cfg.select_maps == 0 or os.path.exists(os.path.join(d, "selection.csv"))
    if os.path.exists(policy) and selected:
        return policy
    if os.path.exists(os.path.join(d, "LATEST")):
        return train.train(d, resume=True, progress=False)
    shutil.rmtree(d, ignore_errors=True)       # started, never checkpointed: nothing to keep
    return train.train(d, cfg, progress=False)


def _evaluate_run(run: SweepRun, sc: SweepConfig, policy: str) -> dict | None:
    """The run's evaluation, as ``ugvlearn train`` runs it, its episodes as Ray tasks."""
    cfg = run.config
    if cfg.eval_maps <= 0:
        return None
    ecfg = evaluate.EvalConfig(maps=cfg.eval_maps, backend="ray")
    return evaluate.evaluate(policy, cfg.env, ecfg, os.path.join(run.run_dir, "eval"),
                             cache_dir=sc.cache_dir,
                             episodes_csv=os.path.join(run.run_dir, "episodes.csv"),
                             include_grid=sc.grid, progress=False)


def _train_figures(run_dir: str) -> dict:
    log = read_csv(os.path.join(run_dir, "episodes.csv"))
    return {"steps": int(log["step"][-1]), "episodes": len(log["step"]),
            "train_wall": float(log["wall_time"][-1])}


def pack_run(run_dir: str) -> bytes:
    """The run directory as a .tar.gz in memory, without its checkpoint folders."""
    def keep(info):
        top = info.name.split("/")[1] if "/" in info.name else ""
        return None if top.startswith("ckpt-") or top == "LATEST" else info

    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(run_dir, arcname=".", filter=keep)
    return buf.getvalue()


def unpack_run(blob: bytes, run_dir: str) -> None:
    """Write a run directory packed by :func:`pack_run` to ``run_dir``."""
    os.makedirs(run_dir, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        safe = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}  # Python 3.11.4+
        tar.extractall(run_dir, **safe)


# ============================================================================ the driver


def run_sweep(sweep_dir: str, sc: SweepConfig | None = None, *, resume: bool = False,
              address: str | None = None, progress: bool = True, say=None) -> dict:
    """Run (or with ``resume`` continue) the sweep in ``sweep_dir``; returns its summary.

    Args:
        sweep_dir: the sweep's folder (must not hold a sweep unless ``resume``).
        sc: what to run (with ``resume``: None for the sweep's own; its ``cpus_per_run`` and
            ``max_retries`` may differ, the rest must not).
        address: the Ray cluster to join (None: ``RAY_ADDRESS``, else a local instance).
        progress: the overall bar (:class:`StepBar`, in training steps).
        say: where the one-line messages go (``tqdm.write``).
    """
    sweep_dir = os.path.abspath(sweep_dir)
    sc, runs, results = _open_sweep(sweep_dir, sc, resume)
    say = say or _tqdm_write
    ray = connect_ray(address)
    token = _token(sweep_dir)
    todo = [r for r in runs if results.get(r.name, {}).get("status") != "finished"]
    for r in runs:
        if r in todo:
            results[r.name] = {"status": "pending"}
        else:
            say(f"skipped  {r.name} (finished)")
    task = ray.remote(run_task).options(num_cpus=sc.cpus_per_run, max_retries=sc.max_retries,
                                        retry_exceptions=False,
                                        runtime_env=worker_runtime_env())
    # At most as many runs in flight as the cluster has slots: a run blocked on its
    # evaluation lends its CPU to Ray, and a queued training task would take it, leaving the
    # evaluation's episodes (Ray tasks too) to wait for a whole run.
    slots = max(1, int(ray.cluster_resources().get("CPU", 1) // sc.cpus_per_run))
    queue, refs, pending = list(todo), {}, []

    def submit() -> None:
        run = queue.pop(0)
        ref = task.remote(run, sc, sweep_dir, token)
        refs[ref] = run
        pending.append(ref)

    watch = _StartWatch(todo, say)
    for _ in range(min(slots, len(queue))):
        submit()
    bar = StepBar(runs, ended=[r.name for r in runs if r not in todo], enabled=progress)
    t0, interrupted = time.perf_counter(), False
    try:
        try:
            _collect(ray, pending, refs, results, bar, watch, say, sweep_dir, sc, runs,
                     queue=queue, submit=submit)
        except KeyboardInterrupt:
            interrupted = True
            _stop(ray, pending, refs, results, bar, watch, say, sweep_dir, sc, runs)
    finally:
        bar.close()
    summary = write_summary(sweep_dir, sc, runs, results,
                            wall_time=time.perf_counter() - t0)
    if interrupted:
        say(f"stopped; continue with `ugvlearn sweep --resume {sweep_dir}`")
    say(f"summary: {os.path.join(sweep_dir, 'sweep.md')}")
    return summary


def _open_sweep(sweep_dir: str, sc: SweepConfig | None, resume: bool):
    """(config, runs, results so far) of the sweep in ``sweep_dir``: a new one (its config
    written once its runs are planned: a bad override stops before anything is written) or,
    with ``resume``, the one there."""
    config_path = os.path.join(sweep_dir, "sweep-config.json")
    if resume:
        sc = _resumed_config(sweep_dir, sc)
    elif os.path.exists(config_path):
        raise ValueError(f"'{sweep_dir}' already holds a sweep; use --resume to continue it")
    else:
        sc = dataclasses.replace(sc, cache_dir=os.path.abspath(sc.cache_dir))
    runs = plan_runs(sweep_dir, sc)
    results = _results_so_far(sweep_dir) if resume else {}
    if not resume:
        os.makedirs(sweep_dir, exist_ok=True)
        write_json_atomic(config_path, dataclasses.asdict(sc))
    return sc, runs, results


def _tqdm_write(msg: str) -> None:
    from tqdm.auto import tqdm

    tqdm.write(msg)


def load_sweep_config(sweep_dir: str) -> SweepConfig:
    """The SweepConfig saved in ``sweep_dir``."""
    path = os.path.join(sweep_dir, "sweep-config.json")
    if not os.path.exists(path):
        raise ValueError(f"'{sweep_dir}' holds no sweep (no sweep-config.json)")
    with open(path) as f:
        return configs.from_dict(SweepConfig, json.load(f))


def _resumed_config(sweep_dir: str, sc: SweepConfig | None) -> SweepConfig:
    """The sweep's saved config; ``sc`` may change only where the runs run."""
    saved = load_sweep_config(sweep_dir)
    where = {"cpus_per_run": saved.cpus_per_run, "max_retries": saved.max_retries}
    if sc is not None and dataclasses.replace(sc, **where) != saved:
        raise ValueError(f"'{sweep_dir}': a resumed sweep runs the runs it planned (only "
                         f"cpus_per_run and max_retries may change)")
    return sc or saved


def _results_so_far(sweep_dir: str) -> dict:
    """{run name: result} from the sweep's sweep.json (finished runs are not run again)."""
    path = os.path.join(sweep_dir, "sweep.json")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return {r["name"]: r["result"] for r in json.load(f)["runs"]}


def _token(sweep_dir: str) -> str:
    path = os.path.join(sweep_dir, ".sweep-token")
    if not os.path.exists(path):
        write_text_atomic(path, secrets.token_hex(16) + "\n")
    with open(path) as f:
        return f.read().strip()


def logged_step(run_dir: str) -> int:
    """The env step of the run's last logged episode (the last complete line of its
    episodes.csv; 0: none yet), read from the end of the file: a long log costs no more."""
    try:
        with open(os.path.join(run_dir, "episodes.csv"), "rb") as f:
            header = f.readline().decode().strip().split(",")
            f.seek(max(f.seek(0, os.SEEK_END) - 4096, 0))
            lines = f.read().decode(errors="replace").split("\n")[:-1]   # complete lines
        return int(float(lines[-1].split(",")[header.index("step")]))
    except (OSError, ValueError, IndexError):
        return 0


class StepBar:
    """The sweep's progress bar, in training steps: a run counts the steps logged in its
    episodes.csv (:func:`logged_step`, at most its ``total_steps``) while it runs, and all its
    steps once it has ended (finished, failed or stopped), so the bar moves while the first
    runs train and ends at its total; its postfix counts the runs that have ended. A stopped
    run keeps its logged steps. (A worker that cannot see the sweep directory writes its log
    elsewhere: its run moves the bar only when it ends.)"""

    def __init__(self, runs: list, ended: list, enabled: bool = True):
        self.total = {r.name: r.config.total_steps for r in runs}
        self.done = {r.name: self.total[r.name] if r.name in ended
                     else min(logged_step(r.run_dir), self.total[r.name]) for r in runs}
        self.ended_runs = set(ended)
        self.bar = progress_bar(sum(self.total.values()), enabled,
                                initial=sum(self.done.values()), unit="step", desc="sweep")
        self._postfix()

    def poll(self, running) -> None:
        """Read the steps of the ``running`` runs from their logs."""
        for run in running:
            self._advance(run.name, logged_step(run.run_dir))

    def ended(self, run: SweepRun, status: str) -> None:
        """The run's task has ended with ``status``: all its steps are done (no more to wait
        for) unless it was stopped ("interrupted")."""
        self.ended_runs.add(run.name)
        if status != "interrupted":
            self._advance(run.name, self.total[run.name])
        self._postfix()

    def _advance(self, name: str, step: int) -> None:
        step = min(step, self.total[name])
        if step > self.done[name]:
            self.bar.update(step - self.done[name])
            self.done[name] = step

    def _postfix(self) -> None:
        self.bar.set_postfix_str(f"{len(self.ended_runs)}/{len(self.total)} runs ended")

    def close(self) -> None:
        self.bar.close()


class _StartWatch:
    """Says when a run's task starts, from the lines it appends to its attempts file."""

    def __init__(self, runs: list, say):
        self.runs, self.say = runs, say
        self.seen = {r.name: len(self._lines(r)) for r in runs}   # earlier sweeps' starts

    @staticmethod
    def _lines(run: SweepRun) -> list:
        try:
            with open(run.run_dir + ".attempts.jsonl") as f:
                return [line for line in f if line.endswith("\n")]
        except OSError:
            return []

    def poll(self) -> None:
        for run in self.runs:
            lines = self._lines(run)
            for line in lines[self.seen[run.name]:]:
                a = json.loads(line)
                start = f"from step {a['from_step']}" if a["from_step"] else "from scratch"
                self.say(f"started  {run.name} {start} (attempt {a['attempt']}, "
                         f"node {a['node']})")
            self.seen[run.name] = len(lines)


def _collect(ray, pending: list, refs: dict, results: dict, bar, watch, say, *summary_args,
             queue=(), submit=None):
    """Wait for the runs in ``pending`` (emptied as they end): a line and the summary each;
    each run that ends makes room for the next of ``queue`` (``submit``)."""
    while pending:
        ready, pending[:] = ray.wait(pending, num_returns=1, timeout=1.0)
        watch.poll()
        bar.poll(refs[ref] for ref in pending)
        for ref in ready:
            run = refs[ref]
            results[run.name] = _result_of(ray, ref, run)
            say(_end_line(run, results[run.name]))
            bar.ended(run, results[run.name]["status"])
            write_summary(*summary_args, results)
            if queue:
                submit()


def _stop(ray, pending: list, refs: dict, results: dict, bar, watch, say, *summary_args):
    """Ctrl-C: cancel every task (a training run checkpoints at the end of its episode) and
    wait for them; a second Ctrl-C stops them at once."""
    say("Ctrl-C: stopping the runs; each saves a checkpoint at the end of its episode "
        "(Ctrl-C again to stop at once)")
    for ref in pending:
        ray.cancel(ref)
    try:
        _collect(ray, pending, refs, results, bar, watch, say, *summary_args)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        for ref in pending:
            results[refs[ref].name] = {"status": "interrupted"}


def _result_of(ray, ref, run: SweepRun) -> dict:
    """The task's result, or what became of it: failed (with its error) or interrupted."""
    try:
        result = ray.get(ref)
    except ray.exceptions.TaskCancelledError:
        return {"status": "interrupted"}
    except ray.exceptions.RayTaskError as e:      # the run's own error: its traceback
        cause = e.cause
        return {"status": "failed", "error": f"{type(cause).__name__}: {cause}",
                "traceback": str(e)}
    except ray.exceptions.RayError as e:     # e.g. the worker was lost more than max_retries
        return {"status": "failed", "error": f"{type(e).__name__}: {str(e).splitlines()[0]}"}
    if "files" in result:                    # the worker did not see the sweep directory
        unpack_run(result.pop("files"), run.run_dir)
    return result


def _end_line(run: SweepRun, result: dict) -> str:
    status = result["status"]
    if status == "failed":
        return f"FAILED   {run.name}: {result['error']}"
    if status == "interrupted":
        return f"stopped  {run.name} (resumable)"
    line = f"finished {run.name} in {result['task_wall']:.0f} s, {result['steps']} steps"
    figures = run_figures(result)
    if figures is not None:
        line += f": success {figures['success']:.1%}, score {figures['score']:.3f}"
        if not np.isnan(figures["time_reduction"]):
            line += f", {figures['time_reduction']:.1%} shorter than the baseline"
    return line
