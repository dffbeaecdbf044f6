"""LaTeX in the docs' Markdown, rendered to MathML at build time (offline, no JavaScript).

``$$ ... $$`` on lines of their own is display math; ``$...$`` inside a line (no space
after the opening or before the closing dollar) is inline math. Code blocks and inline
code are left alone, so shell prompts and ``$`` in code stay as they are. Browsers draw
MathML natively, so the site needs no CDN. :func:`render_math` is called by the
``on_page_markdown`` hook in ``hooks.py``.
"""

from __future__ import annotations

import re

from latex2mathml.converter import convert

_FENCE = re.compile(r"^(```|~~~)")
_DISPLAY = re.compile(r"^\s*\$\$\s*$")
_INLINE = re.compile(r"(?<![\\$\w])\$(?=\S)(?P<tex>[^$\n]*?\S)\$(?![\w$])")
_CODE_SPAN = re.compile(r"(`+)(?:.+?)\1")


def to_mathml(tex: str, display: bool) -> str:
    """MathML of one formula (``display="block"`` for display math), in a ``<span>``.

    The span keeps Markdown from taking a line that starts with ``<math`` (a block-level
    tag to it) for a raw HTML block, which would end an enclosing list item.
    """
    return '<span class="math">' + convert(tex.strip(), display="block" if display else "inline") + "</span>"


def _inline(line: str) -> str:
    """Inline formulas of a line, outside its code spans."""
    out, last = [], 0
    for span in _CODE_SPAN.finditer(line):
        out.append(_INLINE.sub(lambda m: to_mathml(m["tex"], False), line[last : span.start()]))
        out.append(span.group(0))
        last = span.end()
    out.append(_INLINE.sub(lambda m: to_mathml(m["tex"], False), line[last:]))
    return "".join(out)


def render_math(markdown: str) -> str:
    """``markdown`` with every formula replaced by MathML (see the module docstring)."""
    lines, out = markdown.split("\n"), []
    fence: str | None = None
    display: list[str] | None = None
    indent = ""
    for line in lines:
        if fence is not None:
            out.append(line)
            if line.strip().startswith(fence):
                fence = None
            continue
        if display is not None:
            if _DISPLAY.match(line):
                out.append(indent + to_mathml("\n".join(display), True))
                display = None
            else:
                display.append(line)
            continue
        opening = _FENCE.match(line.strip())
        if opening:
            fence = opening.group(1)
            out.append(line)
        elif _DISPLAY.match(line):
            display, indent = [], line[: len(line) - len(line.lstrip())]
        elif line.startswith("    ") and not line.strip().startswith(("-", "*")) and "$" not in line:
            out.append(line)
        else:
            out.append(_inline(line) if "$" in line else line)
    if display is not None:
        raise ValueError("unclosed $$ display formula")
    return "\n".join(out)
