"""The documentation runs: every example executes, every command parses, the site is complete.

- Every fenced ```python block of ``README.md`` and ``docs/**/*.md`` is executed, the
  blocks of one page in order in one namespace (a page reads as one session), in a
  fresh temporary folder. A failing example fails the test with the page and line.
  The ``>>>`` examples of the docstrings (shown in the API reference) run as doctests.
- Every ``pm3opt ...`` command in a shell block (``bash``, ``sh``, ``shell``,
  ``console``) must parse with the real parser, ``pm3opt.cli.build_parser()``; every
  inline ``pm3opt COMMAND --option`` span must name a command and options that exist.
  (The README's ``pm3opt demo`` itself runs in CI.)
- The generated command-line page covers every command and option; the figure code
  draws the contract's geometry; every page in ``docs/`` is in the nav of ``mkdocs.yml``
  and optional pages drop out of the nav while missing.
"""

from __future__ import annotations

import argparse
import contextlib
import doctest
import importlib.util
import io
import pkgutil
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from pm3opt.cli import COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted(DOCS.rglob("*.md"))]
SHELL_LANGUAGES = {"bash", "sh", "shell", "console"}
SHELL_STOPS = {"&&", "||", "|", ";", ">", ">>", "2>", "2>&1", "&"}


@dataclass(frozen=True)
class Block:
    """One fenced code block of a Markdown page."""

    page: Path
    line: int  # 1-based line of the first line of code
    language: str
    code: str

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


_FENCE = re.compile(r"^(?P<indent>\s*)(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`]*)$")


def fenced_blocks(page: Path) -> list[Block]:
    """The fenced code blocks of ``page``, with their language (first word of the info string)."""
    blocks: list[Block] = []
    lines = page.read_text(encoding="utf-8").splitlines()
    opened: tuple[str, str, int, str] | None = None  # fence, language, first line, indent
    body: list[str] = []
    for number, text in enumerate(lines, start=1):
        match = _FENCE.match(text)
        if opened is None:
            if match:
                info = match["info"].strip().lstrip("{").lstrip(".")
                language = info.split()[0].lower().rstrip("}") if info else ""
                opened, body = (match["fence"], language, number + 1, match["indent"]), []
            continue
        fence, language, first, indent = opened
        if match and match["fence"].startswith(fence) and not match["info"].strip():
            blocks.append(Block(page, first, language, "\n".join(body) + "\n"))
            opened = None
        else:
            body.append(text[len(indent) :] if text.startswith(indent) else text.lstrip())
    return blocks


def prose(page: Path) -> str:
    """The page without its fenced blocks (for inline code spans)."""
    lines = page.read_text(encoding="utf-8").splitlines()
    kept, inside = [], None
    for text in lines:
        match = _FENCE.match(text)
        if inside is None and match:
            inside = match["fence"]
        elif inside is not None and match and match["fence"].startswith(inside) and not match["info"].strip():
            inside = None
        elif inside is None:
            kept.append(text)
    return "\n".join(kept)


def shell_commands(block: Block) -> list[tuple[int, list[str]]]:
    """``pm3opt`` command lines of a shell block as token lists (continuations joined)."""
    commands = []
    pending, start = "", 0
    for offset, raw in enumerate(block.code.splitlines()):
        text = raw.strip()
        if not pending:
            start = block.line + offset
            text = text.removeprefix("$ ")
        if text.endswith("\\"):
            pending += text[:-1] + " "
            continue
        line, pending = pending + text, ""
        if not line or line.startswith("#"):
            continue
        tokens = shlex.split(line, comments=True)
        for stop, token in enumerate(tokens):
            if token in SHELL_STOPS:
                tokens = tokens[:stop]
                break
        if tokens and tokens[0] == "pm3opt":
            commands.append((start, tokens[1:]))
    return commands


def _ids(pages: list[Path]) -> list[str]:
    return [str(p.relative_to(ROOT)) for p in pages]


PYTHON_PAGES = [p for p in PAGES if any(b.language in ("python", "py") for b in fenced_blocks(p))]
SHELL_PAGES = [p for p in PAGES if any(b.language in SHELL_LANGUAGES for b in fenced_blocks(p))]


def _load_docs_module(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"pm3opt_docs_{name}", DOCS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------------------- examples run
@pytest.mark.parametrize("page", PYTHON_PAGES, ids=_ids(PYTHON_PAGES))
def test_python_examples_run(page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict[str, object] = {"__name__": "__docs_example__"}
    for block in fenced_blocks(page):
        if block.language not in ("python", "py"):
            continue
        code = compile("\n" * (block.line - 1) + block.code, str(page), "exec")
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                exec(code, namespace)
            except Exception as exc:
                raise AssertionError(f"example at {block.where} failed: {type(exc).__name__}: {exc}") from exc


def test_every_page_has_been_scanned() -> None:
    """The scanner sees the fenced blocks of this project's own pages (not an empty walk)."""
    assert ROOT / "README.md" in SHELL_PAGES
    assert ROOT / "CONTRIBUTING.md" in PYTHON_PAGES  # the worked examples of a new solver and a new term
    assert DOCS / "formulation.md" in PYTHON_PAGES and DOCS / "coordinates.md" in PYTHON_PAGES


def test_fence_parser_reads_language_line_and_code(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("text\n\n```python\nx = 1\n  y = 2\n```\n\n~~~ bash\npm3opt demo\n~~~\n", encoding="utf-8")
    blocks = fenced_blocks(page)
    assert [(b.language, b.line, b.code) for b in blocks] == [
        ("python", 4, "x = 1\n  y = 2\n"),
        ("bash", 9, "pm3opt demo\n"),
    ]


def test_a_failing_example_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    page = tmp_path / "broken.md"
    page.write_text("```python\nassert 1 + 1 == 3\n```\n", encoding="utf-8")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    with pytest.raises(AssertionError, match=r"broken.md:2 failed"):
        test_python_examples_run(page, tmp_path, monkeypatch)


def _modules_with_examples() -> list[str]:
    """Modules of the API reference whose docstrings hold ``>>>`` examples (found without importing them)."""
    names = []
    for package in ("pm3opt", "formulations"):
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.submodule_search_locations:
            continue
        for info in pkgutil.walk_packages(list(spec.submodule_search_locations), f"{package}."):
            if info.name.endswith("__main__") or ".commands" in info.name:
                continue
            found = importlib.util.find_spec(info.name)
            origin = Path(found.origin) if found and found.origin else None
            if origin and origin.suffix == ".py" and ">>> " in origin.read_text(encoding="utf-8"):
                names.append(info.name)
        init = Path(spec.origin) if spec.origin else None
        if init and ">>> " in init.read_text(encoding="utf-8"):
            names.append(package)
    return sorted(names)


DOCTEST_MODULES = _modules_with_examples()


@pytest.mark.parametrize("module_name", DOCTEST_MODULES)
def test_docstring_examples_run(module_name: str) -> None:
    """The ``Examples`` sections shown in the API reference run and print what they say."""
    module = importlib.import_module(module_name)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    output = io.StringIO()
    tests = [t for t in doctest.DocTestFinder(exclude_empty=True).find(module, module_name) if t.examples]
    assert tests, f"{module_name}: no examples found although its source has '>>> '"
    for test in tests:
        runner.run(test, out=output.write)
    assert runner.failures == 0, output.getvalue()


# ---------------------------------------------------------------------------- commands parse
def _parse(tokens: list[str]) -> str | None:
    """None if ``pm3opt *tokens`` parses, else argparse's message."""
    parser = build_parser()
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            parser.parse_args(tokens)
    except SystemExit as exc:
        if exc.code not in (0, None):
            return stderr.getvalue().strip().splitlines()[-1]
    return None


@pytest.mark.parametrize("page", SHELL_PAGES, ids=_ids(SHELL_PAGES))
def test_shell_commands_parse(page: Path) -> None:
    problems = []
    for block in fenced_blocks(page):
        if block.language not in SHELL_LANGUAGES:
            continue
        for line, tokens in shell_commands(block):
            message = _parse(tokens)
            if message:
                problems.append(f"{page.relative_to(ROOT)}:{line}: pm3opt {' '.join(tokens)}: {message}")
    assert not problems, "\n".join(problems)


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    return _load_docs_module("gen_cli").subcommands(build_parser())


_INLINE = re.compile(r"`pm3opt( [^`]*)?`")


@pytest.mark.parametrize("page", PAGES, ids=_ids(PAGES))
def test_inline_commands_exist(page: Path) -> None:
    """Inline ``pm3opt COMMAND --option`` spans name real commands and options."""
    commands = _subparsers()
    problems = []
    for match in _INLINE.finditer(prose(page)):
        words = (match[1] or "").split()
        if not words or words[0].startswith("-") or words[0].isupper():  # `pm3opt`, `pm3opt --help`, `pm3opt COMMAND`
            continue
        name, rest = words[0], words[1:]
        if name not in commands:
            problems.append(f"{match[0]}: no command {name!r}")
            continue
        known = {s for action in commands[name]._actions for s in action.option_strings}
        problems += [
            f"{match[0]}: no option {w!r}" for w in rest if w.startswith("--") and w.split("=")[0] not in known
        ]
    assert not problems, f"{page.relative_to(ROOT)}: " + "; ".join(problems)


def test_shell_scanner_finds_commands_and_rejects_wrong_ones(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text(
        "```bash\n$ pm3opt simulate --scenario TM \\\n    --out arc && ls arc\npm3opt simulate --bogus 1\n```\n",
        encoding="utf-8",
    )
    (block,) = fenced_blocks(page)
    commands = shell_commands(block)
    assert commands == [(2, ["simulate", "--scenario", "TM", "--out", "arc"]), (4, ["simulate", "--bogus", "1"])]
    assert _parse(commands[0][1]) is None
    assert "required: --scenario" in (_parse(commands[1][1]) or "")
    assert "unrecognized arguments: --bogus" in (_parse([*commands[0][1], "--bogus", "1"]) or "")
    assert _parse(["reconstruct", "--help"]) is None


# ---------------------------------------------------------------------------- generated pages
def test_cli_reference_covers_every_command_and_option() -> None:
    page = _load_docs_module("gen_cli").render_cli_reference()
    commands = _subparsers()
    assert list(commands) == COMMANDS
    for name, sub in commands.items():
        assert f"## `pm3opt {name}`" in page
        for action in sub._actions:
            for option in action.option_strings:
                assert option in page, f"{option} of {name} missing from the CLI reference"


def test_coordinate_figures_follow_the_geometry() -> None:
    from pm3opt import Geometry

    figures = _load_docs_module("figures")
    geometry = Geometry(sad_mm=900.0, sid_mm=1600.0, kv_offset_deg=-90.0)
    for phi in (0.0, 37.0, 300.0):
        source = geometry.source_mm(phi)
        edges = figures.detector_edges_mm(geometry, phi)
        centre = edges.mean(axis=0)
        # the detector lies SID from the source, perpendicular to the central ray, as wide as the panel
        assert np.isclose(np.linalg.norm(centre - source), geometry.sid_mm)
        assert np.isclose(np.dot(edges[1] - edges[0], centre - source), 0.0, atol=1e-9)
        assert np.isclose(np.linalg.norm(edges[1] - edges[0]), geometry.columns * geometry.pixel_mm)
    for make in (figures.transverse_png, figures.detector_png):
        assert make().startswith(b"\x89PNG\r\n\x1a\n")


def test_griffe_reads_comment_docstrings() -> None:
    griffe = pytest.importorskip("griffe")
    extension = _load_docs_module("griffe_comments").SphinxCommentDocstrings()
    module = griffe.load("pm3opt.problem", extensions=griffe.load_extensions(extension), search_paths=[str(ROOT)])
    assert "alpha = 1" in module["WEIGHT_READINGS"].docstring.value
    assert module["DEFAULT_TOLERANCE"].docstring.value == "The paper's stopping threshold epsilon."


# ---------------------------------------------------------------------------- site structure
def _nav_pages(nav: object) -> list[str]:
    if isinstance(nav, str):
        return [nav]
    if isinstance(nav, list):
        return [p for item in nav for p in _nav_pages(item)]
    if isinstance(nav, dict):
        return [p for value in nav.values() for p in _nav_pages(value)]
    return []


def _mkdocs_config() -> dict:
    import yaml  # a dependency of mkdocs (the dev extra)

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_constructor("!relative", lambda loader, node: loader.construct_scalar(node))
    return yaml.load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"), Loader=Loader)


def test_every_page_is_in_the_nav() -> None:
    nav = _nav_pages(_mkdocs_config()["nav"])
    hooks = _load_docs_module("hooks")
    pages = sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md"))
    assert not [p for p in pages if p not in nav], "pages missing from the nav of mkdocs.yml"
    assert set(hooks.OPTIONAL_PAGES) <= set(nav)
    missing_required = [
        p for p in nav if p not in pages and p not in hooks.GENERATED_PAGES and p not in hooks.OPTIONAL_PAGES
    ]
    assert not missing_required


def test_missing_optional_pages_leave_the_nav_and_lose_their_links(tmp_path: Path) -> None:
    hooks = _load_docs_module("hooks")
    (tmp_path / "kim.md").write_text("# KIM\n", encoding="utf-8")
    missing = hooks.missing_optional_pages(tmp_path)
    assert "kim.md" not in missing and "certificate.md" in missing
    nav = [{"Home": "index.md"}, {"Solvers": [{"Overview": "solvers.md"}, {"Global": "certificate.md"}]},
           {"Identification": "identification.md"}, {"KIM": "kim.md"}]  # fmt: skip
    assert hooks.prune_nav(nav, missing) == [
        {"Home": "index.md"},
        {"Solvers": [{"Overview": "solvers.md"}]},
        {"KIM": "kim.md"},
    ]

    class _File:
        src_uri = "api/solvers.md"

    class _Page:
        file = _File()

    config = {"extra": {"pm3opt_missing_pages": ["certificate.md"]}}
    text = "See [the certificate](../certificate.md#test) and [solvers](../solvers.md)."
    assert hooks.on_page_markdown(text, _Page(), config, None) == "See the certificate and [solvers](../solvers.md)."


# ---------------------------------------------------------------------------- measured table
@pytest.mark.slow
@pytest.mark.parametrize(("solver", "table"), [("alternation", 0), ("fast", 1)])
def test_weights_tables_in_the_formulation_page_are_reproduced(solver: str, table: int) -> None:
    """Rerun ``docs/weights_study.py --solver S``; every column except the time matches the page."""
    study = _load_docs_module("weights_study")
    fresh = study.markdown(study.rows(solver=solver)).splitlines()
    page = (DOCS / "formulation.md").read_text(encoding="utf-8").splitlines()
    starts = [k for k, line in enumerate(page) if line == fresh[0]]
    assert len(starts) == 2, "the formulation page holds the alternation's and the fast solver's table"
    stored = page[starts[table] : starts[table] + len(fresh)]

    def without_time(row: str) -> list[str]:
        return row.split("|")[1:-2]

    assert [without_time(r) for r in stored] == [without_time(r) for r in fresh]


# ---------------------------------------------------------------------------- equations
def test_the_formulation_page_has_its_equations_in_latex_rendered_to_mathml() -> None:
    mathml = _load_docs_module("mathml")
    source = (DOCS / "formulation.md").read_text(encoding="utf-8")
    assert source.count("$$") >= 4, "the objective and the Y-step are display equations"
    rendered = mathml.render_math(source)
    assert rendered.count("<math") >= 5 and "$$" not in rendered
    assert '<math xmlns="http://www.w3.org/1998/Math/MathML" display="block">' in rendered
    # Code is left alone: a dollar inside inline code or a fenced block is not math.
    assert mathml.render_math("`echo $HOME` and $x$") == "`echo $HOME` and " + mathml.to_mathml("x", False)
    assert mathml.render_math("```sh\necho $a$\n```") == "```sh\necho $a$\n```"
    with pytest.raises(ValueError, match="unclosed"):
        mathml.render_math("$$\nx")


def test_a_site_built_with_the_hooks_draws_the_math_offline(tmp_path: Path) -> None:
    """A small site through the project's hooks: the HTML carries MathML, no script or CDN."""
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text("# Page\n\n$$\nF = \\sum_k \\|y_k - s_k\\|^2\n$$\n\nInline $w_t$.\n")
    config = tmp_path / "mkdocs.yml"
    config.write_text(
        f"site_name: t\ndocs_dir: docs\nsite_dir: site\nhooks:\n  - {DOCS / 'hooks.py'}\n"
        "nav:\n  - index.md\nvalidation:\n  omitted_files: ignore\n  not_in_nav: ignore\n"
    )
    subprocess.run([sys.executable, "-m", "mkdocs", "build", "-q", "-f", str(config)], check=True, cwd=tmp_path)
    html = (tmp_path / "site" / "index.html").read_text(encoding="utf-8")
    assert html.count("<math") == 2 and 'display="block"' in html and "<msub>" in html
    assert "mathjax" not in html.lower() and "katex" not in html.lower()
    architecture = (tmp_path / "site" / "architecture" / "index.html").read_text(encoding="utf-8")
    assert "pm3opt.solvers" in architecture and "imports no module of" in architecture
