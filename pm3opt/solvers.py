"""The one registry of solvers, read by the command line, ``compare``, ``certify``, the
multi-start study and the studies.

The contract
------------
Every registered solver is called the same way::

    run(problem, *, initial=None, tol=DEFAULT_TOLERANCE, max_iterations=None,
        track_objective=True, **options) -> Result

and the common options (:data:`COMMON_OPTIONS`) mean the same everywhere:

- ``initial``: the starting pose, ``"pm3"`` (default), ``"identity"``, a
  :class:`~pm3opt.result.Result` or a pair ``(R (N, 3, 3), T (N, 3))``;
- ``tol``: the project's stopping tolerance on the relative change of Y,
  ``max_ki |dy_ki| / max_ki |y_ki|`` (a solver with a criterion of its own, such as IPOPT,
  takes that one under another name, ``ipopt_tol``);
- ``max_iterations``: the iteration cap, ``None`` for the solver's own default;
- ``track_objective``: record F after every iteration where that costs time.

A solver ignores a common option that does not apply to it (translation-only PM3 has no
iterations) and says so in its docstring. Every solver returns its
:class:`~pm3opt.result.Result` through :func:`~pm3opt.result.build_result`.

Registration
------------
The production solvers are registered here. Other packages register theirs through the
entry-point group :data:`ENTRY_POINT_GROUP` (``pm3opt.solvers``) in their
``pyproject.toml``: each entry names a function that calls :func:`register`. The
project's own cross-checks (``formulations``) do so, so the core never names them, and
``--solver ipopt`` works once the project is installed. Entries are imported only when
used, so heavy dependencies (casadi, cvxpy) stay at the edges.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

from .errors import InputError

__all__ = [
    "COMMON_OPTIONS",
    "ENTRY_POINT_GROUP",
    "SolverEntry",
    "get_solver",
    "load",
    "register",
    "registered",
    "run",
    "solver_names",
]

#: Options every solver accepts, with the same meaning (see the module docstring).
COMMON_OPTIONS = ("initial", "tol", "max_iterations", "track_objective")

#: Entry-point group through which other packages register their solvers.
ENTRY_POINT_GROUP = "pm3opt.solvers"


@dataclass(frozen=True)
class SolverEntry:
    """One registered solver.

    Attributes
    ----------
    name : str
    target : str or callable
        ``"module:function"`` (imported when first used) or the function itself.
    formulation : bool
        Whether it minimises the full F over (Y, R, T) (``compare`` runs these; translation-only
        PM3 does not).
    local : bool
        Whether the multi-start study runs it from random rotations.
    options : tuple of str
        Its own options besides :data:`COMMON_OPTIONS` (so that one call can carry options
        for several solvers, each taking its own).
    summary : str
        One line for ``--help`` and the docs.
    """

    name: str
    target: str | Callable[..., Any]
    formulation: bool = True
    local: bool = True
    options: tuple[str, ...] = ()
    summary: str = ""


_ENTRIES: dict[str, SolverEntry] = {}
_PLUGINS_LOADED = False


def load(target: str | Callable[..., Any]) -> Callable[..., Any]:
    """The function named by ``"module:function"`` (the project's one such loader)."""
    if callable(target):
        return target
    module, _, attribute = target.partition(":")
    try:
        function: Callable[..., Any] = getattr(importlib.import_module(module), attribute)
    except (ImportError, AttributeError) as exc:
        raise InputError(f"cannot load {target!r}: {exc}") from None
    return function


def register(
    name: str,
    target: str | Callable[..., Any],
    *,
    formulation: bool = True,
    local: bool = True,
    options: tuple[str, ...] = (),
    summary: str = "",
) -> SolverEntry:
    """Add (or replace) the solver ``name``; see :class:`SolverEntry` for the fields."""
    if not name or not isinstance(name, str):
        raise InputError(f"Expected a solver name, got {name!r}")
    entry = SolverEntry(name, target, formulation, local, tuple(options), summary)
    _ENTRIES[name] = entry
    return entry


def unregister(name: str) -> None:
    """Remove ``name`` from the registry (for tests that register a temporary solver)."""
    _ENTRIES.pop(name, None)


def _load_plugins() -> None:
    """Run every registration function of the :data:`ENTRY_POINT_GROUP` group, once."""
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
    for point in entry_points(group=ENTRY_POINT_GROUP):
        point.load()()


def registered() -> dict[str, SolverEntry]:
    """Every registered solver by name, production solvers first."""
    _load_plugins()
    return dict(_ENTRIES)


def solver_names(*, formulation: bool | None = None, local: bool | None = None) -> list[str]:
    """Registered names, optionally only the formulations of F or the multi-start solvers."""
    return [
        name
        for name, entry in registered().items()
        if (formulation is None or entry.formulation == formulation) and (local is None or entry.local == local)
    ]


def _entry(name: str) -> SolverEntry:
    entries = registered()
    if name not in entries:
        raise InputError(f"unknown solver {name!r}; choose one of {', '.join(entries)}")
    return entries[name]


def get_solver(name: str) -> Callable[..., Any]:
    """The solver function registered under ``name``."""
    return load(_entry(name).target)


def run(name: str, problem: Any, *, initial: Any = None, **options: Any) -> Any:
    """Run the solver ``name`` on ``problem`` under the contract (module docstring).

    ``options`` may hold the common options and the own options of any registered solver;
    each solver gets the common ones and its own, and an option no registered solver
    declares is an error.
    """
    entry = _entry(name)
    known = set(COMMON_OPTIONS).union(*(e.options for e in registered().values()))
    unknown = sorted(set(options) - known)
    if unknown:
        raise InputError(f"unknown solver option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    mine = {key: value for key, value in options.items() if key in COMMON_OPTIONS or key in entry.options}
    return load(entry.target)(problem, initial=initial, **mine)


register(
    "alternation", "pm3opt.alternation:solve_alternation", options=("pm3_temporal_weight", "ystep_factory"),
    summary="the paper's alternation of the closed-form Y-step and Horn's pose step (production)",
)  # fmt: skip
register(
    "pm3", "pm3opt.pm3:solve_pm3", formulation=False, local=False, options=("pm3_temporal_weight",),
    summary="translation only (R = I): one banded solve, the alternation's start",
)  # fmt: skip
register(
    "fast", "pm3opt.fast:solve_fast",
    options=("ftol", "hessian", "damping", "pm3_temporal_weight", "eliminate_points", "linear_solver"),
    summary="damped Newton on the joint problem, O(N) per step, the same minimum",
)  # fmt: skip
