"""Griffe extension: ``#:`` comments document module and class attributes.

The package documents its constants the Sphinx way, with ``#:`` comment lines just above
the assignment (or one after it on the same line)::

    #: The paper's stopping threshold epsilon.
    DEFAULT_TOLERANCE = 5e-7

Griffe reads only string docstrings below an assignment; this extension turns those
comments into the attribute's docstring (parsed in the configured numpy style), so the
API reference shows them and cross-references to them resolve.
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Any

import griffe


class SphinxCommentDocstrings(griffe.Extension):
    """Use ``#:`` comments as docstrings of attributes that have none."""

    def __init__(self) -> None:
        super().__init__()
        self._lines: dict[Path, list[str]] = {}

    def _source(self, path: Path) -> list[str]:
        if path not in self._lines:
            try:
                self._lines[path] = path.read_text(encoding="utf-8").splitlines()
            except OSError:
                self._lines[path] = []
        return self._lines[path]

    def on_attribute_instance(self, *, node: Any, attr: griffe.Attribute, agent: Any, **kwargs: Any) -> None:
        if attr.docstring is not None or not isinstance(node, ast.AST) or not attr.lineno:
            return
        filepath = attr.filepath
        if isinstance(filepath, list) or filepath is None:
            return
        lines = self._source(Path(filepath))
        if not lines or attr.lineno > len(lines):
            return
        text: list[str] = []
        row = attr.lineno - 2  # the line above the assignment, 0-based
        while row >= 0 and lines[row].strip().startswith("#:"):
            text.insert(0, lines[row].strip()[2:].removeprefix(" "))
            row -= 1
        if not text:
            _, sep, trailing = lines[attr.lineno - 1].partition("#:")
            if sep:
                text = [trailing.strip()]
        if not text:
            return
        attr.docstring = griffe.Docstring(
            "\n".join(text).strip(),
            lineno=row + 2,
            endlineno=attr.lineno - 1,
            parent=attr,
            parser=getattr(agent, "docstring_parser", None),
            parser_options=getattr(agent, "docstring_options", None),
        )
