"""The command-line reference page, rendered from the program's own parser.

``render_cli_reference()`` returns the Markdown of ``cli.md``: the ``--help`` text of
``pm3opt`` and of every command registered in ``pm3opt.cli.COMMANDS``, exactly as
``pm3opt COMMAND --help`` prints it (80 columns). The docs build calls it (see
``hooks.py``); running this file prints the page::

    python docs/gen_cli.py
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator
from contextlib import contextmanager

HELP_COLUMNS = 80


@contextmanager
def _columns(width: int) -> Iterator[None]:
    """argparse wraps help to ``$COLUMNS``; fix it so the page does not depend on the terminal."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(width)
    try:
        yield
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The sub-parsers of ``parser`` by command name, in ``--help`` order."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _block(text: str) -> str:
    return "```text\n" + text.rstrip() + "\n```\n"


def render_cli_reference() -> str:
    """Markdown of the command-line reference page."""
    from pm3opt.cli import build_parser

    with _columns(HELP_COLUMNS):
        parser = build_parser()
        commands = subcommands(parser)
        parts = [
            "# Command-line reference\n",
            "This page is generated from the program itself (`pm3opt.cli.build_parser()`) at every "
            "build of the documentation, so it always matches the installed version. Each section "
            "is what `pm3opt COMMAND --help` prints.\n",
            "Every command exits with status 0 on success and 2 on bad input, with a one-line "
            "message naming the file, row or field (`--debug` shows the traceback instead). "
            "File formats and coordinates are described in [Coordinates and geometry](coordinates.md).\n",
            "## `pm3opt`\n",
            _block(parser.format_help()),
        ]
        for name, sub in commands.items():
            parts += [f"## `pm3opt {name}`\n", _block(sub.format_help())]
    return "\n".join(parts)


if __name__ == "__main__":
    print(render_cli_reference())
