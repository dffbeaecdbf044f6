"""The architecture page (``architecture.md``), generated from the code at every docs build.

The module map is read from the source with :mod:`ast` (no import of the modules): for each
module of ``pm3opt`` and ``formulations``, the project modules it imports, at module level
or inside a function (heavy dependencies are imported inside functions, at the edges).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("pm3opt", "formulations")

#: The pipeline's layers, in the order data flows; a module's layer is its first match.
LAYERS = (
    ("errors, files, geometry", ("pm3opt.errors", "pm3opt.io", "pm3opt.geometry", "pm3opt.kim", "pm3opt.data")),
    ("detection", ("pm3opt.detect",)),
    ("problem and model", ("pm3opt.problem", "pm3opt.model", "pm3opt.so3", "pm3opt.rigid", "pm3opt.blocktridiag")),
    (
        "solvers",
        (
            "pm3opt.solvers",
            "pm3opt.result",
            "pm3opt.ystep",
            "pm3opt.pm3",
            "pm3opt.alternation",
            "pm3opt.fast",
            "pm3opt.poseschur",
            "pm3opt.variants",
        ),
    ),
    ("cross-checks", ("formulations",)),
    ("metrics, simulation, studies", ("pm3opt.metrics", "pm3opt.simulate", "pm3opt.studies", "pm3opt.figures")),
    ("command line", ("pm3opt.cli", "pm3opt.commands", "pm3opt.__main__")),
)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def imports_of(path: Path) -> set[str]:
    """Project modules imported by the file at ``path`` (resolved relative imports)."""
    module, is_package = module_name(path), path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node, is_package)
            found.add(target)
            found.update(f"{target}.{alias.name}" for alias in node.names)
    return found


def module_map() -> dict[str, list[str]]:
    """``module -> sorted project modules it imports``, for every module of the packages."""
    files = sorted(f for package in PACKAGES for f in (ROOT / package).rglob("*.py"))
    modules = {module_name(f): f for f in files}
    out: dict[str, list[str]] = {}
    for name, path in modules.items():
        targets = {t for t in imports_of(path) if t in modules and t != name}
        out[name] = sorted(targets)
    return out


def layer_of(module: str) -> str:
    for title, prefixes in LAYERS:
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return title
    return "other"


def render_architecture() -> str:
    """Markdown of the architecture page."""
    graph = module_map()
    importers: dict[str, list[str]] = {name: [] for name in graph}
    for name, targets in graph.items():
        for target in targets:
            importers[target].append(name)
    core_to_formulations = sorted(
        f"{a} -> {b}" for a, targets in graph.items() if a.startswith("pm3opt") and layer_of(a) != "command line"
        for b in targets if b.startswith("formulations")
    )  # fmt: skip
    lines = [
        "# Architecture",
        "",
        "The layout follows the pipeline: files and geometry, detection, the validated problem and its",
        "quadratic model, the solvers (one contract, one registry, one result type), the cross-check",
        "formulations, then metrics, studies and the command line. Data flows one way: files -> "
        "[`Problem`][pm3opt.problem.Problem] -> solver -> [`Result`][pm3opt.result.Result] -> metrics and files.",
        "",
        "- One registry of solvers, [`pm3opt.solvers`][pm3opt.solvers]: the command line, `compare`, `certify`,",
        "  the multi-start study and the studies read it; the cross-checks register themselves through the",
        "  `pm3opt.solvers` entry point.",
        "- One quadratic model, [`pm3opt.model`][pm3opt.model]; one home for rotations, [`pm3opt.so3`][pm3opt.so3];",
        "  the block-tridiagonal solver in [`pm3opt.blocktridiag`][pm3opt.blocktridiag].",
        "- How to add a solver or a model term: the project's `CONTRIBUTING.md`.",
        "",
        f"This page is generated from the source at every docs build ({len(graph)} modules). "
        + (
            "The core (`pm3opt` without its command line) imports no module of `formulations`; of the "
            "command line, only "
            + ", ".join(
                sorted(
                    f"`{a}`"
                    for a, t in graph.items()
                    if layer_of(a) == "command line" and any(b.startswith("formulations") for b in t)
                )
            )
            + " do, the commands that run the cross-checks."
            if not core_to_formulations
            else "Imports from the core into `formulations`: " + ", ".join(core_to_formulations) + "."
        ),
        "",
        "## Layers",
        "",
        "![Imports between the layers](img/architecture-layers.png)",
        "",
        "Each cell counts the module imports from a layer (row) into another (column). Below the diagonal "
        "a layer uses earlier ones, the direction data flows; a red count above it is an earlier layer "
        "reaching a later one (each is listed in the module map below).",
        "",
        "## Module map",
        "",
        "Who imports whom (module level and inside functions), by layer.",
    ]
    for title, _ in (*LAYERS, ("other", ())):
        members = [name for name in graph if layer_of(name) == title]
        if not members:
            continue
        lines += ["", f"### {title.capitalize()}", "", "| module | imports | imported by |", "| --- | --- | --- |"]
        for name in members:
            uses = ", ".join(f"`{t}`" for t in graph[name]) or "-"
            used = ", ".join(f"`{t}`" for t in sorted(importers[name])) or "-"
            lines.append(f"| `{name}` | {uses} | {used} |")
    return "\n".join(lines) + "\n"


def layer_edges(graph: dict[str, list[str]]) -> dict[tuple[str, str], int]:
    """``(importing layer, imported layer) -> number of module imports`` between different layers."""
    edges: dict[tuple[str, str], int] = {}
    for name, targets in graph.items():
        for target in targets:
            pair = (layer_of(name), layer_of(target))
            if pair[0] != pair[1] and "other" not in pair:
                edges[pair] = edges.get(pair, 0) + 1
    return edges


def layers_png() -> bytes:
    """PNG of the imports between layers: importing layer (rows) x imported layer (columns)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    graph = module_map()
    titles = [title for title, _ in LAYERS]
    counts = np.zeros((len(titles), len(titles)))
    for (a, b), n in layer_edges(graph).items():
        counts[titles.index(a), titles.index(b)] = n
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    ax.imshow(np.where(counts > 0, counts, np.nan), cmap="Blues", vmin=0)
    for (row, col), n in np.ndenumerate(counts):
        if n:
            ax.text(col, row, f"{int(n)}", ha="center", va="center", fontsize=9,
                    color="tab:red" if col > row else "black")  # fmt: skip
    sizes = [sum(1 for m in graph if layer_of(m) == t) for t in titles]
    ax.set_xticks(range(len(titles)), titles, rotation=35, ha="right", fontsize=8)
    ax.set_yticks(range(len(titles)), [f"{t} ({k})" for t, k in zip(titles, sizes, strict=True)], fontsize=8)
    ax.set_xlabel("imported layer")
    ax.set_ylabel("importing layer (modules)")
    ax.set_title("Module imports between layers, in pipeline order\n"
                 "below the diagonal: towards earlier layers; red, above: towards later ones", fontsize=9)  # fmt: skip
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buffer.getvalue()
