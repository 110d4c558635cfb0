"""The ``ugvlearn`` command line: one subcommand per job.

    ugvlearn demo                      the shipped policy vs the baseline, the best fixed
                                       setting and the rules on 20 held-out maps
    ugvlearn train [--preset laptop] [--set key=value ...] [--out DIR] [--resume DIR]
    ugvlearn evaluate RUN [--set-name test|val|final|bench|FAMILY-val|FAMILY-final]
                      [--maps N] [--workers 2] [--grid] [--no-rules] [--backend process|ray]
                      [--out DIR]
    ugvlearn sweep [--preset laptop] --seeds 0-3 [--set key=v1,v2 ...] [--address ADDR]
                   [--cpus-per-run 1] [--grid] [--out DIR] [--resume DIR]
    ugvlearn simrover [--autopilot px4|ardupilot] [--map SEED|FILE] [--listen HOST:PORT]
    ugvlearn drive --connect URL --goal X,Y [--policy RUN | --fixed V,A] [--map FILE]
    ugvlearn notebooks DIR [--execute] [--small]   the tutorials as .ipynb files

Each subcommand is a small ``_cmd_*`` function; the parser is built in :func:`build_parser`.
``--out DIR`` is, in every command that has it, the directory the command writes into. An
argument a subcommand does not know is its error, shown with its usage (:class:`_CommandParser`).
``demo``, ``train``, ``evaluate`` and ``sweep`` cache the results of the fixed settings and
the rules in the user's cache directory (``plumbing.cachedir``; ``UGVLEARN_CACHE`` moves it).
Errors that name a user's mistake (a bad path, a bad override) are printed on one line and
exit with status 2. A Ctrl-C (SIGINT) or a ``kill`` (SIGTERM), in whatever phase of a
command, ends it with one line and the shell's status for the signal, 130 or 143
(:func:`_stop_on_signals`; ``drive`` and ``simrover`` handle their signals themselves); each
command's ``--help`` lists its statuses.
"""

from __future__ import annotations

import argparse
import concurrent.futures.process as futures_process
import contextlib
import dataclasses
import multiprocessing
import os
import signal
import sys
import textwrap
import threading
import time

from ugvlearn.autopilot.drive.signals import Caught
from ugvlearn.plumbing import cachedir

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals that stop a command with one line (:func:`_stop_on_signals`)."""

EXIT_STATUSES = {
    "train": {0: "trained (and evaluated, unless --no-eval)",
              2: "bad arguments, or a run directory that cannot be read or resumed",
              130: "interrupted (Ctrl-C, SIGINT); in training the first Ctrl-C finishes the "
                   "episode and checkpoints, a second stops at once. `--resume RUN` "
                   "continues to the result of an uninterrupted run; a run stopped in its "
                   "evaluation is complete (`ugvlearn evaluate RUN`)",
              143: "SIGTERM (kill): stopped at once; the same"},
    "evaluate": {0: "evaluated", 2: "bad arguments or an unreadable run",
                 130: "interrupted (Ctrl-C, SIGINT): stopped; the fixed settings and rules "
                      "it finished are cached for the next run",
                 143: "SIGTERM (kill): the same"},
    "sweep": {0: "every run finished", 1: "a run failed (the others went on)",
              2: "bad arguments, no Ray, or a sweep directory that cannot be resumed",
              130: "interrupted (Ctrl-C, SIGINT): every run stopped at a checkpoint; "
                   "`--resume DIR` continues",
              143: "SIGTERM (kill): the same"},
    "demo": {0: "table and figures written", 2: "bad arguments",
             130: "interrupted (Ctrl-C, SIGINT): stopped; what it finished is cached",
             143: "SIGTERM (kill): the same"},
    "notebooks": {0: "notebooks written", 2: "bad arguments or no tutorials",
                  130: "interrupted (Ctrl-C, SIGINT): the notebooks written so far are "
                       "complete",
                  143: "SIGTERM (kill): the same"},
}
"""What each exit status of each command but ``drive`` (``drive.loop.EXIT_CODES``) and
``simrover`` means; shown in the command's ``--help``."""

ON_STOP = {"train": "stopped before it began; nothing was written",
           "evaluate": "stopped; run it again to finish (what it finished is cached)",
           "sweep": "stopped before it began; nothing was written",
           "demo": "stopped; run it again to finish (what it finished is cached)",
           "notebooks": "stopped; the notebooks written so far are complete"}
"""The line a command that a signal stopped ends with: ``args.on_stop`` starts as this, and
a command keeps it up to date as it goes (``train``: where its run is; '' once the command
has said it)."""


@contextlib.contextmanager
def _stop_on_signals():
    """Within the block, each SIGINT or SIGTERM raises ``KeyboardInterrupt`` in the main
    thread (``train`` and ``sweep`` take a second Ctrl-C to mean "at once"); yields the
    ``Caught`` that records the first (its ``exit_status``: 130 or 143, as ``drive``'s).

    The worker processes this one has forked (an evaluation's process pool) are ended first
    (:func:`_end_workers`): the command does not wait for the episodes they were running.
    They inherit this handler; in them it exits at once (status 128 + N), so that a Ctrl-C,
    which a terminal sends to every process of the job, prints no traceback from them.
    Two moments put the stop off by 50 ms (the signal comes again from a timer thread):
    inside ``multiprocessing``'s ``Process.start``, whose child is not yet known to this
    process (stopped there, it would outlive it, idle), and where Python cannot let a
    ``KeyboardInterrupt`` out (it prints and drops it: in a ``__del__``, say). Outside the
    main thread it does nothing (signals reach only the main thread)."""
    caught = Caught()
    parent, active = os.getpid(), [True]

    def later(signum):
        def again():
            if active[0]:
                os.kill(parent, signum)

        threading.Timer(0.05, again).start()

    def handler(signum, frame):
        if os.getpid() != parent:                 # a forked worker: its parent stops too
            os._exit(128 + signum)
        if caught.signum is None:
            caught.signum = signum
        if _starting_a_process(frame):
            later(signum)
            return
        _end_workers()
        raise KeyboardInterrupt

    def unraisable(info):
        if issubclass(info.exc_type, KeyboardInterrupt) and caught.signum is not None:
            later(caught.signum)
        else:
            hook(info)

    if threading.current_thread() is not threading.main_thread():
        yield caught
        return
    before, hook = {s: signal.signal(s, handler) for s in STOP_SIGNALS}, sys.unraisablehook
    sys.unraisablehook = unraisable
    try:
        yield caught
    finally:
        active[0] = False
        sys.unraisablehook = hook
        for s, h in before.items():
            signal.signal(s, h)


def _starting_a_process(frame) -> bool:
    """Whether ``frame`` (a signal handler's) is within ``multiprocessing``'s
    ``Process.start``: from the fork to the line that records the child."""
    while frame is not None:
        if frame.f_code is multiprocessing.process.BaseProcess.start.__code__:
            return True
        frame = frame.f_back
    return False


def _end_workers(timeout: float = 5.0) -> None:
    """Terminate the worker processes this process forked, and wait (up to ``timeout`` s
    each) for them and for every process pool's manager thread, which then fails the work its
    pool had pending and ends. It must be done before a ``KeyboardInterrupt`` unwinds the
    pool: work cancelled under it makes it die with a traceback (CPython gh-107219, Python
    3.11)."""
    children = multiprocessing.active_children()
    for child in children:
        child.terminate()
    for child in children:
        child.join(timeout)
    for thread in threading.enumerate():
        if isinstance(thread, futures_process._ExecutorManagerThread):
            thread.join(timeout)


def _cmd_demo(args: argparse.Namespace) -> int:
    from ugvlearn import demo

    return demo.run(out=args.out, maps=args.maps, workers=args.workers,
                    progress=not args.quiet)


def _cmd_train(args: argparse.Namespace) -> int:
    from ugvlearn import evaluate, train

    if args.resume:
        run_dir = args.resume
        cfg = train.load_run_config(run_dir)
    else:
        cfg = train.make_config(args.preset, args.set)
        run_dir = args.out or os.path.join(
            "runs", f"{cfg.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
        print(f"training run: {run_dir}")
    args.on_stop = (f"stopped; `ugvlearn train --resume {run_dir}` continues from its last "
                    f"checkpoint")          # training, its checkpoints, model selection
    if args.resume:
        policy = train.train(run_dir, resume=True, progress=not args.quiet)
    else:
        policy = train.train(run_dir, cfg, progress=not args.quiet)
    if not os.path.exists(policy):      # the first Ctrl-C: checkpointed, and train said so
        args.on_stop = ""
        raise KeyboardInterrupt
    if cfg.eval_maps > 0 and not args.no_eval:
        args.on_stop = (f"stopped in the evaluation; the run is complete: `ugvlearn evaluate "
                        f"{run_dir}` evaluates it")
        ecfg = evaluate.EvalConfig(maps=cfg.eval_maps, workers=args.workers)
        report = evaluate.evaluate(policy, cfg.env, ecfg, os.path.join(run_dir, "eval"),
                                   cache_dir=cachedir.cache_dir(),
                                   episodes_csv=os.path.join(run_dir, "episodes.csv"),
                                   include_grid=False, progress=not args.quiet)
        print(evaluate.format_table(report, aligned=True))
        print(f"table and figures: {os.path.join(run_dir, 'eval')}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from ugvlearn import evaluate, families, train
    from ugvlearn.plumbing import raycluster

    if args.backend == "ray":
        try:
            raycluster.import_ray("ugvlearn evaluate --backend ray")
        except raycluster.RayMissing as e:
            print(e, file=sys.stderr)
            return 2
    cfg = train.load_run_config(args.run)
    policy = os.path.join(args.run, "policy.npz")
    if not os.path.exists(policy):
        raise ValueError(f"'{args.run}' has no policy.npz yet (is the run finished? "
                         f"`ugvlearn train --resume {args.run}` completes it)")
    maps = families.family_sets()[args.set_name][2] if args.maps is None else args.maps
    ecfg = evaluate.EvalConfig(maps=maps, workers=args.workers, eval_set=args.set_name,
                               backend=args.backend)
    out = args.out or os.path.join(args.run, "eval")
    report = evaluate.evaluate(policy, cfg.env, ecfg, out, cache_dir=cachedir.cache_dir(),
                               episodes_csv=os.path.join(args.run, "episodes.csv"),
                               include_grid=args.grid, include_rules=not args.no_rules,
                               progress=not args.quiet)
    print(evaluate.format_table(report, aligned=True))
    print(f"table and figures: {out}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from ugvlearn.plumbing import raycluster
    from ugvlearn.sweep import plan as sweep_plan
    from ugvlearn.sweep import runs as sweep_runs

    try:
        raycluster.import_ray()
    except raycluster.RayMissing as e:
        print(e, file=sys.stderr)
        return 2
    where = {k: v for k, v in (("cpus_per_run", args.cpus_per_run),
                               ("max_retries", args.max_retries)) if v is not None}
    if args.resume:
        out = args.resume
        sc = dataclasses.replace(sweep_runs.load_sweep_config(out), **where)
    else:
        sc = sweep_plan.SweepConfig(preset=args.preset, seeds=sweep_plan.parse_seeds(args.seeds),
                               sets=tuple(args.set), grid=args.grid, **where)
        out = args.out or os.path.join(
            "runs", f"sweep-{sc.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
        print(f"sweep: {out}")
    args.on_stop = f"stopped; `ugvlearn sweep --resume {out}` continues it"
    summary = sweep_runs.run_sweep(out, sc, resume=bool(args.resume), address=args.address,
                                   progress=not args.quiet)
    with open(os.path.join(out, "sweep.md")) as f:
        print(f.read())
    status = {r["status"] for r in summary["runs"]}
    if status & {"interrupted", "pending"}:    # stopped: the sweep has said so
        args.on_stop = ""
        raise KeyboardInterrupt
    return 1 if "failed" in status else 0


def _cmd_simrover(args: argparse.Namespace) -> int:
    from ugvlearn.autopilot.simrover import vehicle as simrover

    return simrover.run(args)


def _cmd_drive(args: argparse.Namespace) -> int:
    from ugvlearn.autopilot.drive import loop as drive

    return drive.run(args)


def _cmd_notebooks(args: argparse.Namespace) -> int:
    from ugvlearn.plumbing import notebooks

    paths = notebooks.write_notebooks(args.dir, source=args.source, execute=args.execute,
                                      small=args.small)
    print(f"{len(paths)} notebooks written to {args.dir}/ (solutions in {args.dir}/solutions/)")
    return 0


class _CommandParser(argparse.ArgumentParser):
    """The parser of one subcommand: an argument it does not know is its error, with its
    usage (argparse leaves such an argument to the top-level parser, whose usage and error
    name no subcommand: ``usage: ugvlearn [-h] [--version] COMMAND ...``)."""

    def parse_known_args(self, args=None, namespace=None):
        namespace, extras = super().parse_known_args(args, namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace, extras


CACHING = ("demo", "train", "evaluate", "sweep")
"""The commands that cache fixed-setting and rule results (``plumbing.cachedir``)."""


def _with_exit_statuses(p: argparse.ArgumentParser, command: str) -> None:
    """End the command's ``--help`` with where its evaluation cache is (the commands of
    :data:`CACHING`) and with its :data:`EXIT_STATUSES`."""
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    cache = [textwrap.fill(cachedir.describe(), 88) + "\n\n"] if command in CACHING else []
    p.epilog = "".join(cache) + "exit status:\n" + "\n".join(
        textwrap.fill(what, 88, initial_indent=f"  {code:3d}  ", subsequent_indent=" " * 7)
        for code, what in EXIT_STATUSES[command].items())


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="evaluate the shipped policy against the baseline, the "
                                    "best fixed setting and the rules")
    _with_exit_statuses(p, "demo")
    p.add_argument("--out", metavar="DIR", default=os.path.join("runs", "demo"),
                   help="directory for the table and figures (default: runs/demo)")
    p.add_argument("--maps", type=int, default=20,
                   help="held-out maps (default 20, whose fixed-setting and rule results ship "
                        "with the package; other counts drive them afresh: minutes)")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_demo)


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train an agent (Algorithm 1), then evaluate it")
    _with_exit_statuses(p, "train")
    p.add_argument("--preset", default="laptop",
                   help="laptop (default), ardupilot, paper or tiny (a smoke test)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. total_steps=5000, sac.batch_size=32, "
                        "env.control_period=0.4 (repeatable)")
    p.add_argument("--out", metavar="DIR",
                   help="run directory to write (default: runs/<preset>-<date>)")
    p.add_argument("--resume", metavar="RUN", help="continue the run in RUN")
    p.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    p.add_argument("--workers", type=int, default=2, help="evaluation processes (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)


def _add_evaluate(sub) -> None:
    from ugvlearn import families

    p = sub.add_parser("evaluate", help="compare a trained policy with fixed parameters and "
                                        "the hand-written rules")
    _with_exit_statuses(p, "evaluate")
    p.add_argument("run", help="a run directory written by `ugvlearn train`")
    p.add_argument("--set-name", default="test", choices=sorted(families.family_sets()),
                   help="held-out map set (default: test, a development set; final: the "
                        "maps the claims are measured on, never used for selection; "
                        "FAMILY-val, FAMILY-final: the other map families')")
    p.add_argument("--maps", type=int,
                   help="its first N maps (default: all of them; test 200, final 500)")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument("--grid", action="store_true",
                   help="also the 8 x 3 grid of fixed (v_max, a_max) (default: the baseline)")
    p.add_argument("--no-rules", action="store_true",
                   help="leave out the rules probe-2.5, probe-levels and replan (default: "
                        "run them, cached like the fixed settings)")
    p.add_argument("--out", metavar="DIR",
                   help="directory for the table and figures (default: RUN/eval)")
    p.add_argument("--backend", choices=("process", "ray"), default="process",
                   help="run the episodes in a local process pool (default) or as Ray tasks "
                        "(a local Ray, or the cluster at RAY_ADDRESS; same results)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_evaluate)


def _add_sweep(sub) -> None:
    p = sub.add_parser("sweep", help="train and evaluate seeds x settings as Ray tasks")
    _with_exit_statuses(p, "sweep")
    p.add_argument("--preset", default="laptop",
                   help="laptop (default), ardupilot, paper or tiny (a smoke test)")
    p.add_argument("--seeds", default="0", help="seeds of every configuration: 0-3, 0,2,5 "
                                                "(default 0)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=V1[,V2...]",
                   help="override a config field; several values make an axis of the sweep, "
                        "axes combine into every configuration (repeatable)")
    p.add_argument("--address", help="Ray cluster to join (default: RAY_ADDRESS, else a local "
                                     "Ray with every CPU)")
    p.add_argument("--cpus-per-run", type=int, help="CPUs each run reserves (default 1)")
    p.add_argument("--max-retries", type=int,
                   help="re-runs of a run whose worker was lost (default 3)")
    p.add_argument("--grid", action="store_true",
                   help="evaluate every run against the 8 x 3 fixed grid (default: baseline)")
    p.add_argument("--out", metavar="DIR",
                   help="sweep directory to write (default: runs/sweep-<preset>-<date>)")
    p.add_argument("--resume", metavar="DIR", help="continue the sweep in DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sweep)


def _add_simrover(sub) -> None:
    from ugvlearn.autopilot.simrover import vehicle as simrover

    p = sub.add_parser("simrover", help="a simulated rover that speaks MAVLink (loopback)")
    simrover.add_arguments(p)
    p.set_defaults(func=_cmd_simrover)


def _add_drive(sub) -> None:
    from ugvlearn.autopilot.drive import loop as drive

    p = sub.add_parser("drive", help="drive a rover over MAVLink with a policy or fixed limits")
    drive.add_arguments(p)
    p.set_defaults(func=_cmd_drive)


def _add_notebooks(sub) -> None:
    p = sub.add_parser("notebooks", help="write the tutorials (and their solutions) as "
                                         "Jupyter notebooks")
    _with_exit_statuses(p, "notebooks")
    p.add_argument("dir", help="output directory")
    p.add_argument("--from", dest="source",
                   help="tutorials directory (default: tutorials/ of the source tree)")
    p.add_argument("--execute", action="store_true",
                   help="run each notebook so that it carries its outputs (needs nbclient and "
                        "ipykernel, in the test extra: pip install -e '.[test]')")
    p.add_argument("--small", action="store_true",
                   help="with --execute: the small sizes CI uses (UGVLEARN_SMALL=1)")
    p.set_defaults(func=_cmd_notebooks)

def build_parser() -> argparse.ArgumentParser:
    """The parser of every subcommand (each one built by its ``_add_<command>``)."""
    parser = argparse.ArgumentParser(
        prog="ugvlearn",
        description="Learned real-time v_max / a_max control for rover trajectory planning.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_CommandParser)
    for add in (_add_demo, _add_train, _add_evaluate, _add_sweep, _add_simrover, _add_drive,
                _add_notebooks):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ugvlearn.autopilot.drive.loop import join_negative_values

    parser = build_parser()
    args = parser.parse_args(join_negative_values(sys.argv[1:] if argv is None else argv))
    if args.version:
        from ugvlearn import __version__

        print(__version__)
        return 0
    if args.command is None:
        parser.print_help()
        return 0
    stoppable = args.command in EXIT_STATUSES      # not drive, simrover: they stop themselves
    args.on_stop = ON_STOP.get(args.command, "stopped")
    with _stop_on_signals() if stoppable else contextlib.nullcontext(Caught()) as caught:
        try:
            return int(args.func(args) or 0)
        except (KeyboardInterrupt, Exception) as e:
            # after a stop signal, whatever comes out is the stop's (a process pool whose
            # workers it ended raises BrokenProcessPool, say)
            if caught.signum is None and not isinstance(e, KeyboardInterrupt):
                if not isinstance(e, ValueError):
                    raise
                print(f"ugvlearn {args.command}: error: {e}", file=sys.stderr)
                return 2
            if args.on_stop:
                print(f"ugvlearn {args.command}: {caught.name}: {args.on_stop}")
            return caught.exit_status


if __name__ == "__main__":
    sys.exit(main())
