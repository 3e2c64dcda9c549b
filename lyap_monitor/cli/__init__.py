"""The ``lyap`` command: offline analysis, figures and optimisation.

Each subcommand lives in its own module of this package and defines
``add_parser(subparsers)``, which registers an ``argparse`` sub-parser whose
``func(args) -> int`` runs it.  User errors (unknown system, bad parameter
file, invalid value) raise a `lyap_monitor.errors.UserError` (`UsageError`
for the command line's own checks) and end with a one-line message on stderr
and exit status 2; any other exception is a bug and keeps its traceback.
Building the parser imports no JAX or MuJoCo (the subcommand modules import
them in the functions that run), so ``--help`` and ``--version`` are fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

import lyap_monitor
from lyap_monitor.errors import UserError

SUBCOMMANDS = ("spectrum", "optimize", "analyze", "figure", "bag")


class UsageError(UserError):
    """A command-line argument that cannot be used; reported in one line, exit status 2."""


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds "(default: X)" to an option's help only where the help does not state its default itself
    and X is a value (not None or False)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or any(action.default is v for v in (None, False, argparse.SUPPRESS)):
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lyap", description="Lyapunov-exponent robustness analysis of robots and dynamical systems. "
                                 "In a colcon workspace: ros2 run lyap_monitor lyap <command> ...")
    parser.add_argument("--version", action="version", version=f"lyap (lyap_monitor) {lyap_monitor.__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="<command>",
                                help="one of the following; lyap <command> --help lists its options")
    for name in SUBCOMMANDS:
        importlib.import_module(f"lyap_monitor.cli.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _use_compile_cache()
    try:
        from lyap_monitor import parallel
        parallel.initialize_distributed()  # multi-host runs: see README "Several GPUs and hosts"
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"lyap {args.command}: error: {exc}", file=sys.stderr)
        return 2


def _use_compile_cache() -> None:
    """JAX's persistent compilation cache in `compile_cache.default_dir` (``$LYAP_MONITOR_COMPILE_CACHE``;
    ``""`` turns it off), so that a second run loads its programs; a directory that cannot be
    created only costs the cache (one line on stderr)."""
    from lyap_monitor import compile_cache
    try:
        compile_cache.configure(compile_cache.default_dir(), min_compile_s=compile_cache.CLI_MIN_COMPILE_S)
    except OSError as exc:
        print(f"lyap: warning: no compilation cache ({exc})", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
