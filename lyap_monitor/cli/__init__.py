"""The ``lyap`` command: offline analysis, figures and optimisation.

Each subcommand lives in its own module of this package and defines
``add_parser(subparsers)``, which registers an ``argparse`` sub-parser whose
``func(args) -> int`` runs it.  User errors (unknown system, bad parameter
file, invalid value) raise `UsageError` or `ValueError`/`KeyError` and end
with a one-line message on stderr and exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = ("spectrum", "optimize", "analyze", "figure", "bag")


class UsageError(Exception):
    """A problem with the user's input; reported in one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lyap", description="Lyapunov-exponent robustness analysis of robots and dynamical systems.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMANDS:
        importlib.import_module(f"lyap_monitor.cli.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from lyap_monitor import parallel
        parallel.initialize_distributed()  # multi-host runs: see README "Several GPUs and hosts"
        return int(args.func(args) or 0)
    except (UsageError, ValueError, KeyError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"lyap {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
