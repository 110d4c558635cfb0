"""The ``ugvlearn`` command line: one subcommand per job.

Each subcommand lives in a small ``_cmd_*`` function that parses nothing itself; the parser is
built in :func:`build_parser`. Subcommands arrive as the modules behind them land.
"""

from __future__ import annotations

import argparse
import sys


def _cmd_demo(args: argparse.Namespace) -> int:
    from ugvlearn import demo

    return demo.run(out=args.out, small=args.small)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ugvlearn",
        description="Learned real-time v_max / a_max control for rover trajectory planning.",
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("demo", help="run the most complete demo of what exists so far")
    p.add_argument("--out", default="runs/demo", help="directory for the demo's figures")
    p.add_argument("--small", action="store_true", help="tiny sizes (for tests)")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from ugvlearn import __version__

        print(__version__)
        return 0
    if args.command is None:
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
