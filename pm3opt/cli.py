"""The ``pm3opt`` command line: parse, call, print.

Each command lives in its own module ``pm3opt.commands.<name>`` with a function
``register(subparsers)`` that adds its parser and sets ``func`` (called with the parsed
arguments, returning an exit status). Errors of the package (:class:`InputError`,
:class:`SolverError`) are printed as one line, exit status 2, no traceback unless
``--debug``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from .errors import InputError, SolverError

#: Command modules, in the order ``--help`` lists them.
COMMANDS = [
    "simulate",
    "detect",
    "reconstruct",
    "bound",
    "evaluate",
    "demo",
    "import-kim",
    "compare",
    "certify",
    "reproduce",
]


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (also used to generate the docs' command reference)."""
    parser = argparse.ArgumentParser(
        prog="pm3opt",
        description=(
            "6-DoF Projection Marker Matching: reconstruct tumour translation and rotation "
            "from marker endpoints in kV projections."
        ),
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.add_argument("--version", action="version", version=f"pm3opt {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"pm3opt.commands.{name.replace('-', '_')}")
        module.register(sub)
    return parser


def _version() -> str:
    from . import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pm3opt`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (InputError, SolverError) as exc:
        if args.debug:
            raise
        print(f"pm3opt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pm3opt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
