"""The registry of formulations and the side-by-side comparison (see :mod:`formulations`)."""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pm3opt import solvers
from pm3opt.errors import InputError

__all__ = [
    "COMPARISON_COLUMNS",
    "CROSS_CHECKS",
    "EXCLUDED_SOLVERS",
    "FORMULATIONS",
    "Comparison",
    "compare_formulations",
    "formulation_names",
    "run_formulation",
]

#: Formulations of this package, ``name -> "module:function"``.
CROSS_CHECKS: dict[str, str] = {
    "qp-alternation": "formulations.qp_ystep:solve_qp_alternation",
    "ipopt": "formulations.ipopt_joint:solve_ipopt",
}

#: Production solvers that do not solve F over (Y, R, T) and so are not formulations.
EXCLUDED_SOLVERS = frozenset({"pm3"})


def _paths() -> dict[str, str]:
    """Current ``name -> "module:function"``: production solvers first, then the cross-checks."""
    production = solvers.SOLVER_PATHS.items()
    paths = {name: path for name, path in production if name not in EXCLUDED_SOLVERS and name not in CROSS_CHECKS}
    paths.update(CROSS_CHECKS)
    return paths


def _load(path: str) -> Callable[..., Any]:
    module, _, attribute = path.partition(":")
    function: Callable[..., Any] = getattr(importlib.import_module(module), attribute)
    return function


class _Registry(Mapping[str, Callable[..., Any]]):
    """Read-only mapping ``name -> run``, recomputed from :data:`pm3opt.solvers.SOLVER_PATHS` on each use."""

    def __getitem__(self, name: str) -> Callable[..., Any]:
        paths = _paths()
        if name not in paths:
            raise KeyError(name)
        return _load(paths[name])

    def __iter__(self) -> Iterator[str]:
        return iter(_paths())

    def __len__(self) -> int:
        return len(_paths())

    def __repr__(self) -> str:
        return f"FORMULATIONS({', '.join(_paths())})"


#: Every formulation by name: ``run(problem, **options) -> Result``.
FORMULATIONS: Mapping[str, Callable[..., Any]] = _Registry()


def formulation_names() -> list[str]:
    """Names in :data:`FORMULATIONS`, production solvers first."""
    return list(_paths())


def run_formulation(name: str, problem: Any, **options: Any) -> Any:
    """Run one formulation, passing only the options its function accepts.

    Options such as ``tol``, ``max_iterations`` or ``initial`` mean the same for every
    solver that takes them; a solver without such a parameter (for example one added to
    the production registry later) runs with its own default.
    """
    if name not in _paths():
        raise InputError(f"unknown formulation {name!r}; choose one of {', '.join(_paths())}")
    run = FORMULATIONS[name]
    parameters = inspect.signature(run).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        options = {key: value for key, value in options.items() if key in parameters}
    return run(problem, **options)


#: Columns of the comparison table (CSV header, JSON keys).
COMPARISON_COLUMNS = (
    "formulation",
    "status",
    "converged",
    "objective",
    "objective_rel_diff",
    "max_point_diff_mm",
    "max_rotation_diff_deg",
    "iterations",
    "seconds",
)


def rotation_difference_deg(rotations_a: Any, rotations_b: Any) -> Any:
    """Angle of ``R_a^T R_b`` per frame, degrees, shape (N, 3, 3) x 2 -> (N,)."""
    from scipy.spatial.transform import Rotation

    relative = np.einsum("kba,kbc->kac", np.asarray(rotations_a, float), np.asarray(rotations_b, float))
    return np.degrees(Rotation.from_matrix(relative).magnitude())


@dataclass(frozen=True, eq=False)
class Comparison:
    """The same problem through several formulations, against one baseline.

    Attributes
    ----------
    baseline : str
        Name of the formulation the differences are taken to (the production solver).
    results : dict
        ``name -> Result``, in the order run.
    rows : list of dict
        One row per formulation with the keys of :data:`COMPARISON_COLUMNS`:
        ``objective_rel_diff = (F - F_baseline) / |F_baseline|`` (None when ``F_baseline = 0``), ``max_point_diff_mm =
        max_ki |y_ki - y_ki^baseline|``, ``max_rotation_diff_deg = max_k angle(R_k^T
        R_k^baseline)``.
    """

    baseline: str
    results: dict[str, Any]
    rows: list[dict[str, Any]]


def compare_formulations(
    problem: Any,
    names: Sequence[str] | None = None,
    *,
    baseline: str = "alternation",
    options: Mapping[str, Mapping[str, Any]] | None = None,
    common: Mapping[str, Any] | None = None,
) -> Comparison:
    """Run formulations on one problem and tabulate them against ``baseline``.

    Parameters
    ----------
    problem : Problem
    names : sequence of str, optional
        Formulations to run (all of :data:`FORMULATIONS` by default); the baseline is run
        first in any case.
    baseline : str
        The reference for the differences (the production solver by default).
    options : mapping, optional
        ``name -> options`` for single formulations (win over ``common``).
    common : mapping, optional
        Options passed to every formulation that accepts them (see :func:`run_formulation`).
    """
    available = _paths()
    chosen = list(available) if names is None else list(names)
    for name in [baseline, *chosen]:
        if name not in available:
            raise InputError(f"unknown formulation {name!r}; choose one of {', '.join(available)}")
    order = [baseline, *[name for name in chosen if name != baseline]]
    results: dict[str, Any] = {}
    for name in order:
        settings = {**(common or {}), **((options or {}).get(name, {}))}
        results[name] = run_formulation(name, problem, **settings)
    base = results[baseline]
    rows = []
    for name, result in results.items():
        rel = (result.objective - base.objective) / abs(base.objective) if base.objective else None
        rows.append(
            {
                "formulation": name,
                "status": result.status,
                "converged": bool(result.converged),
                "objective": float(result.objective),
                "objective_rel_diff": None if rel is None else float(rel),
                "max_point_diff_mm": float(np.max(np.linalg.norm(result.points_mm - base.points_mm, axis=-1))),
                "max_rotation_diff_deg": float(np.max(rotation_difference_deg(result.rotations, base.rotations))),
                "iterations": int(result.iterations),
                "seconds": float(result.seconds),
            }
        )
    return Comparison(baseline=baseline, results=results, rows=rows)
