"""MkDocs hooks of the pm3opt documentation (``hooks:`` in ``mkdocs.yml``).

- Optional pages: the nav in ``mkdocs.yml`` lists every page of the site, including the
  pages of capabilities still being written (:data:`OPTIONAL_PAGES`). An optional page
  whose file does not exist yet is dropped from the nav, and links to it from other
  pages become plain text, so ``mkdocs build --strict`` never fails on a page that is
  not there. A missing page that is *not* optional still fails the strict build.
- Generated pages: ``cli.md`` is rendered from ``pm3opt.cli.build_parser()`` (see
  ``gen_cli.py``), ``architecture.md`` (the module map) from the source
  (``architecture.py``), and the coordinate figures ``img/coordinates-*.png`` are drawn from
  :class:`pm3opt.geometry.Geometry` (see ``figures.py``) at every build. Neither is
  stored in the repository.
- Equations: LaTeX between ``$$`` lines (display) or ``$...$`` (inline) is rendered to
  MathML at build time, offline (``mathml.py``).
- Sphinx-style roles in docstrings (``:class:`Problem```, ``:func:`~pm3opt.x.y```)
  become cross-references to the API pages (plain code when the target is not
  documented).
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import pkgutil
import posixpath
import re
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

from mkdocs.structure.files import File, Files

log = logging.getLogger("mkdocs.hooks.pm3opt")

DOCS_DIR = Path(__file__).resolve().parent

#: Pages written with later capabilities; each is in the nav only once its file exists.
OPTIONAL_PAGES = (
    "formulations.md",
    "solver-fast.md",
    "identification.md",
    "certificate.md",
    "reproduce.md",
    "kim.md",
)

#: Pages generated at build time (not stored in the repository).
GENERATED_PAGES = ("cli.md", "api/more.md", "architecture.md")

#: Generated figures: site path -> name of the drawing function in ``figures.py``.
FIGURES = {
    "img/coordinates-transverse.png": "transverse_png",
    "img/coordinates-detector.png": "detector_png",
}


def _load(name: str) -> ModuleType:
    """Import a helper module that sits beside this file (the docs folder is no package)."""
    module_name = f"pm3opt_docs_{name}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    spec = importlib.util.spec_from_file_location(module_name, DOCS_DIR / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return module


def missing_optional_pages(docs_dir: Path) -> set[str]:
    """The optional pages whose files do not exist in ``docs_dir``."""
    return {page for page in OPTIONAL_PAGES if not (docs_dir / page).is_file()}


def prune_nav(nav: Any, missing: set[str]) -> Any:
    """The nav without entries pointing at ``missing`` pages (empty sections dropped too)."""
    if isinstance(nav, str):
        return None if nav in missing else nav
    if isinstance(nav, list):
        kept = [prune_nav(item, missing) for item in nav]
        return [item for item in kept if item not in (None, [], {})]
    if isinstance(nav, dict):
        out = {}
        for title, value in nav.items():
            pruned = prune_nav(value, missing)
            if pruned not in (None, [], {}):
                out[title] = pruned
        return out or None
    return nav


# ---------------------------------------------------------------------------- events
def on_config(config: Any) -> Any:
    missing = missing_optional_pages(Path(config["docs_dir"]))
    config["extra"]["pm3opt_missing_pages"] = sorted(missing)
    if config["nav"] is not None:
        config["nav"] = prune_nav(config["nav"], missing)
    if missing:
        log.info("optional pages not written yet (left out of the nav): %s", ", ".join(sorted(missing)))
    return config


#: Packages whose modules the API reference covers.
API_PACKAGES = ("pm3opt", "formulations")
#: Modules left out of the API reference: the command modules (see the command-line page).
API_SKIP = re.compile(r"(^|\.)(_[^.]*|__main__)$|^pm3opt\.commands(\.|$)")


def documented_modules(docs_dir: Path) -> set[str]:
    """Modules rendered by the hand-written API pages (their ``::: module`` lines)."""
    found: set[str] = set()
    for page in (docs_dir / "api").glob("*.md"):
        found.update(re.findall(r"^::: *([\w.]+)", page.read_text(encoding="utf-8"), flags=re.MULTILINE))
    return found


def undocumented_modules(docs_dir: Path) -> list[tuple[str, bool]]:
    """``(module, is_package)`` of the packages' modules that no hand-written API page renders."""
    covered = documented_modules(docs_dir)
    out = []
    for package_name in API_PACKAGES:
        try:
            package = importlib.import_module(package_name)
        except ImportError:
            continue
        entries = [(package_name, True)] + [
            (m.name, m.ispkg) for m in pkgutil.walk_packages(package.__path__, f"{package_name}.")
        ]
        for name, is_package in entries:
            if API_SKIP.search(name) or name in covered:
                continue
            if is_package and any(c.startswith(f"{name}.") for c in covered):
                continue
            out.append((name, is_package))
    return sorted(out)


def render_more_modules(docs_dir: Path) -> str:
    """Markdown of ``api/more.md``: every module of the packages without a hand-written page."""
    parts = [
        "# More modules\n",
        "The modules below have no hand-written page in this reference; this page is generated at "
        "every build from the installed packages, so a new module appears here by itself. A "
        "package is shown by its own docstring, its modules one by one.\n",
    ]
    for name, is_package in undocumented_modules(docs_dir):
        options = "\n    options:\n      members: false" if is_package else ""
        parts.append(f"::: {name}{options}\n")
    return "\n".join(parts)


def on_files(files: Files, config: Any) -> Files:
    gen_cli = _load("gen_cli")
    files.append(File.generated(config, "cli.md", content=gen_cli.render_cli_reference()))
    files.append(File.generated(config, "api/more.md", content=render_more_modules(Path(config["docs_dir"]))))
    files.append(File.generated(config, "architecture.md", content=_load("architecture").render_architecture()))
    figures = _load("figures")
    for path, function in FIGURES.items():
        files.append(File.generated(config, path, content=getattr(figures, function)()))
    return files


_LINK = re.compile(r"\[(?P<text>[^\]]+)\]\((?P<target>[^)#\s]+)(?P<anchor>#[^)\s]*)?\)")


def on_page_markdown(markdown: str, page: Any, config: Any, files: Files) -> str:
    if "$" in markdown:
        markdown = _load("mathml").render_math(markdown)
    missing = set(config["extra"].get("pm3opt_missing_pages", ()))
    if not missing:
        return markdown
    here = posixpath.dirname(page.file.src_uri)

    def unlink(match: re.Match[str]) -> str:
        target = posixpath.normpath(posixpath.join(here, match["target"]))
        return match["text"] if target in missing else match[0]

    return _LINK.sub(unlink, markdown)


_ROLE = re.compile(
    r":(?:class|func|meth|data|mod|attr|obj|exc):<code>(?P<tilde>~?)(?P<name>[\w.]+?)(?P<call>\(\))?</code>"
)


def _public_names() -> dict[str, str]:
    """Short name -> dotted path of every public object of pm3opt's modules."""
    import pm3opt

    names: dict[str, str] = {}
    modules = [pm3opt.__name__] + [
        m.name for m in pkgutil.walk_packages(pm3opt.__path__, "pm3opt.") if not m.name.endswith("__main__")
    ]
    for module_name in modules:
        try:
            module = importlib.import_module(module_name)
        except Exception:  # an optional dependency missing: no cross-references into it
            continue
        names.setdefault(module_name.rsplit(".", 1)[-1], module_name)
        for attribute in getattr(module, "__all__", ()):
            obj = getattr(module, attribute, None)
            home = getattr(obj, "__module__", None)
            if home is not None:  # classes and functions know their home module
                if home == module_name or attribute not in names:
                    names[attribute] = f"{module_name}.{attribute}"
            elif attribute not in names or len(module_name) > len(names[attribute].rsplit(".", 1)[0]):
                names[attribute] = f"{module_name}.{attribute}"  # constants: the deepest module wins
    return names


_NAMES: dict[str, str] = {}


def on_page_content(html: str, page: Any, config: Any, files: Files) -> str:
    if ":<code>" not in html:
        return html
    if not _NAMES:
        _NAMES.update(_public_names())

    def role(match: re.Match[str]) -> str:
        name = match["name"]
        identifier = name if "." in name and name.startswith("pm3opt") else _NAMES.get(name.split(".")[0])
        if identifier and "." in name and not name.startswith("pm3opt"):
            identifier = f"{identifier}.{name.split('.', 1)[1]}"
        title = name.rsplit(".", 1)[-1] if match["tilde"] else name
        code = f"<code>{title}{match['call'] or ''}</code>"
        if identifier is None:
            return code
        return f'<autoref identifier="{identifier}" optional>{code}</autoref>'

    return _ROLE.sub(role, html)
