"""The ``pm3opt`` command line: parse, call, print.

Each command lives in its own module ``pm3opt.commands.<name>`` with a function
``register(subparsers)`` that adds its parser and sets ``func`` (called with the parsed
arguments, returning an exit status). Errors of the package (:class:`InputError`,
:class:`SolverError`) are printed as one line, exit status 2, no traceback unless
``--debug``; so are operating-system errors (exit status 2) and, as "internal error",
any other exception (exit status 3). Python warnings raised during a command are collected
and printed after it as one line each (at most :data:`MAX_WARNINGS`), and not at all beside
an error.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import NoReturn

from .errors import InputError, SolverError

#: Command modules, in the order ``--help`` lists them.
COMMANDS = [
    "simulate",
    "detect",
    "reconstruct",
    "bound",
    "track",
    "evaluate",
    "demo",
    "import-kim",
    "compare",
    "certify",
    "reproduce",
]


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line too (the usage is in ``--help``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (also used to generate the docs' command reference)."""
    parser = _Parser(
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
    caught: list[str] = []
    handler = _LogCollector(caught)
    logging.getLogger().addHandler(handler)  # library log records (pydicom) are not printed as they come
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _collector(caught)
            code = _run(args)
    finally:
        logging.getLogger().removeHandler(handler)
    if code == 0:  # beside an error, only the error line(s)
        _print_warnings(args.command, caught)
    return code


def _run(args: argparse.Namespace) -> int:
    """Run the command; every failure becomes one line on stderr and a non-zero status."""
    try:
        return int(args.func(args) or 0)
    except (InputError, SolverError) as exc:
        if args.debug:
            raise
        print(f"pm3opt {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pm3opt {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        if args.debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"pm3opt {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a defect of pm3opt: still one line, the traceback with --debug
        if args.debug:
            raise
        print(
            f"pm3opt {args.command}: internal error: {type(exc).__name__}: {_one_line(exc)} "
            "(please report it; --debug shows the traceback)",
            file=sys.stderr,
        )
        return 3


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


class _LogCollector(logging.Handler):
    """Collects library log records of level WARNING and above instead of printing them."""

    def __init__(self, caught: list[str]) -> None:
        super().__init__(logging.WARNING)
        self.caught = caught

    def emit(self, record: logging.LogRecord) -> None:
        self.caught.append(f"{record.name}: {_one_line(Exception(record.getMessage()))}")


def _collector(caught: list[str]) -> Callable[..., None]:
    def collect(message: Warning | str, category: type[Warning], *args: object, **kwargs: object) -> None:
        caught.append(f"{category.__name__}: {_one_line(message) if isinstance(message, Warning) else message}")

    return collect


#: Distinct warnings printed after a successful command (one line each); more are counted.
MAX_WARNINGS = 5


def _print_warnings(command: str, caught: list[str]) -> None:
    by_text: dict[str, str] = {}  # one line per message, whether it came as a warning or a log record
    for line in caught:
        by_text.setdefault(line.split(": ", 1)[-1], line)
    distinct = list(by_text.values())
    for text in distinct[:MAX_WARNINGS]:
        print(f"pm3opt {command}: warning: {text}", file=sys.stderr)
    if len(distinct) > MAX_WARNINGS:
        print(f"pm3opt {command}: warning: {len(distinct) - MAX_WARNINGS} more distinct warning(s)", file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
