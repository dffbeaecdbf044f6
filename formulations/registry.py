"""The cross-checks' registration with the core registry, and the side-by-side comparison.

The formulations of this package register themselves with :mod:`pm3opt.solvers` through
the ``pm3opt.solvers`` entry-point group (``pyproject.toml`` names
:func:`register_solvers`), so the core never names them. :data:`FORMULATIONS` is a view
of that one registry: every solver that minimises the full F.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pm3opt import solvers
from pm3opt.errors import InputError
from pm3opt.so3 import angle_between_deg

__all__ = [
    "COMPARISON_COLUMNS",
    "FORMULATIONS",
    "Comparison",
    "compare_formulations",
    "formulation_names",
    "register_solvers",
    "run_formulation",
]


def register_solvers() -> None:
    """Register this package's solvers with :mod:`pm3opt.solvers` (the entry point)."""
    solvers.register(
        "qp-alternation", "formulations.qp_ystep:solve_qp_alternation", local=False, options=("solver_settings",),
        summary="the alternation with the Y-step as a cvxpy/Clarabel QP (cross-check)",
    )  # fmt: skip
    solvers.register(
        "ipopt", "formulations.ipopt_joint:solve_ipopt", options=("ipopt_tol", "ipopt_options"),
        summary="the joint problem (Y, R, T) in casadi, solved by IPOPT (cross-check)",
    )  # fmt: skip
    solvers.register(
        "polish", "formulations.certificate:solve_polish", formulation=False, local=False,
        summary="Riemannian Newton on the reduced problem r^T Q r from a start (certificate tool)",
    )  # fmt: skip


class _Registry(Mapping[str, Callable[..., Any]]):
    """Read-only mapping ``name -> run`` over the formulations of :mod:`pm3opt.solvers`."""

    def __getitem__(self, name: str) -> Callable[..., Any]:
        if name not in formulation_names():
            raise KeyError(name)
        return solvers.get_solver(name)

    def __iter__(self) -> Iterator[str]:
        return iter(formulation_names())

    def __len__(self) -> int:
        return len(formulation_names())

    def __repr__(self) -> str:
        return f"FORMULATIONS({', '.join(formulation_names())})"


#: Every formulation by name: ``run(problem, **options) -> Result``.
FORMULATIONS: Mapping[str, Callable[..., Any]] = _Registry()


def formulation_names() -> list[str]:
    """Names of the registered solvers that minimise F, production solvers first."""
    return solvers.solver_names(formulation=True)


def run_formulation(name: str, problem: Any, **options: Any) -> Any:
    """Run one formulation under the solver contract (:func:`pm3opt.solvers.run`)."""
    if name not in formulation_names():
        raise InputError(f"unknown formulation {name!r}; choose one of {', '.join(formulation_names())}")
    return solvers.run(name, problem, **options)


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
        Options for every formulation: the contract's common ones and any solver's own, each
        solver taking the common ones and its own (:func:`pm3opt.solvers.run`).
    """
    available = formulation_names()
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
                "max_rotation_diff_deg": float(np.max(angle_between_deg(result.rotations, base.rotations))),
                "iterations": int(result.iterations),
                "seconds": float(result.seconds),
            }
        )
    return Comparison(baseline=baseline, results=results, rows=rows)
