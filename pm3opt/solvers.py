"""Registry of solvers by name, for the command line and studies.

Each entry is ``"module:function"``; the function is ``run(problem, **options) -> Result``.
Entries are imported only when used, so heavy dependencies (casadi, cvxpy) stay at the
edges. Other packages (``formulations``) add their solvers here by name.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from .errors import InputError

__all__ = ["SOLVER_PATHS", "get_solver", "solver_names"]

#: Solver name -> ``"module:function"``; the function is ``run(problem, **options) -> Result``.
SOLVER_PATHS: dict[str, str] = {
    "alternation": "pm3opt.alternation:solve_alternation",
    "pm3": "pm3opt.pm3:solve_pm3",
    "fast": "pm3opt.fast:solve_fast",
    "ipopt": "formulations.ipopt_joint:solve_ipopt",
}


def solver_names() -> list[str]:
    """Names accepted by :func:`get_solver`."""
    return list(SOLVER_PATHS)


def get_solver(name: str) -> Callable[..., Any]:
    """The solver function registered under ``name``."""
    try:
        path = SOLVER_PATHS[name]
    except KeyError:
        raise InputError(f"unknown solver {name!r}; choose one of {', '.join(SOLVER_PATHS)}") from None
    module, _, attribute = path.partition(":")
    return getattr(importlib.import_module(module), attribute)
