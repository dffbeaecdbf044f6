"""Multi-start study: local solvers from PM3 and from random rotations, against the certified minimum.

For one problem: run each local solver from the PM3 start and from ``n_random`` random
starts (rotations drawn uniformly on SO(3), independently per frame, translations from
translation-only PM3), collect the final objectives, and compare them with the best
minimum found, which is then put through the certificate (:mod:`formulations.certificate`).

Every end point is also polished by Riemannian Newton on the reduced problem
(:func:`formulations.certificate.polish`), which tells "stopped early in the right basin"
(the alternation at its iteration cap) apart from "converged to another local minimum".

A start **reaches** the minimum when its final F is within ``relative_tolerance`` of the
best F found, and lies in its **basin** when its polished F is.

The local solvers are the alternation (:func:`pm3opt.alternation.solve_alternation`),
IPOPT on the joint problem (``formulations.ipopt_joint.solve_ipopt``) and the damped Newton
solver ``pm3opt.fast.solve_fast``; the latter two are used when their modules are present.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pm3opt import solvers as registry
from pm3opt.errors import InputError
from pm3opt.pm3 import PM3_TEMPORAL_WEIGHT, pm3_translations
from pm3opt.problem import Problem
from pm3opt.so3 import random as random_rotations

from .certificate import Certificate, certify, polish
from .reduced import ReducedProblem, reduced_problem

__all__ = ["MultiStart", "available_solvers", "multistart", "random_rotations"]

FloatArray = NDArray[np.float64]

#: Relative tolerance on F within which a start counts as reaching the best minimum.
DEFAULT_RELATIVE_TOLERANCE = 1e-6


def available_solvers() -> list[str]:
    """The registry's multi-start solvers (:func:`pm3opt.solvers.solver_names` with ``local=True``) that import."""
    names = []
    for name in registry.solver_names(local=True):
        try:
            registry.get_solver(name)
        except InputError:
            continue
        names.append(name)
    return names


@dataclass(frozen=True, eq=False)
class MultiStart:
    """Outcome of :func:`multistart`.

    Attributes
    ----------
    objectives : dict of str to ndarray, shape (S,)
        Final F per solver and start (start 0 is PM3, then the random ones).
    polished : dict of str to ndarray, shape (S,)
        ``r^T Q r`` after polishing each end point.
    seconds : dict of str to ndarray, shape (S,)
        Time of each solve.
    best_objective : float
        Lowest polished F over every solver and start.
    best_rotations : ndarray, shape (N, 3, 3)
    certificate : Certificate
        Of the best rotations.
    relative_tolerance : float
    """

    objectives: dict[str, FloatArray]
    polished: dict[str, FloatArray]
    seconds: dict[str, FloatArray]
    best_objective: float
    best_rotations: FloatArray
    certificate: Certificate
    relative_tolerance: float

    def _within(self, values: FloatArray) -> FloatArray:
        best = self.best_objective
        return np.asarray(values <= best + self.relative_tolerance * abs(best) + 1e-12, dtype=float)

    def reach_rate(self, solver: str) -> float:
        """Fraction of starts whose final F is within tolerance of the best minimum."""
        return float(self._within(self.objectives[solver]).mean())

    def basin_rate(self, solver: str) -> float:
        """Fraction of starts whose polished end point is within tolerance of the best minimum."""
        return float(self._within(self.polished[solver]).mean())

    def summary(self) -> dict[str, Any]:
        """JSON-ready fields."""
        out: dict[str, Any] = {"best_objective": self.best_objective, "certified": self.certificate.certified,
                               "min_eigenvalue": self.certificate.min_eigenvalue}  # fmt: skip
        for name in self.objectives:
            out[f"{name}_reach"] = self.reach_rate(name)
            out[f"{name}_basin"] = self.basin_rate(name)
            out[f"{name}_objectives"] = self.objectives[name].tolist()
            out[f"{name}_seconds"] = float(self.seconds[name].sum())
        return out


def multistart(
    problem: Problem,
    *,
    solvers: Sequence[str] | None = None,
    n_random: int = 10,
    seed: int = 0,
    solver_options: dict[str, dict[str, Any]] | None = None,
    relative_tolerance: float = DEFAULT_RELATIVE_TOLERANCE,
    reduced: ReducedProblem | None = None,
) -> MultiStart:
    """Run the local solvers from PM3 and from random rotations; certify the best minimum.

    Parameters
    ----------
    problem : Problem
    solvers : sequence of str, optional
        Names of the registry's multi-start solvers; all available ones by default.
    n_random : int
        Random starts (besides the PM3 start).
    seed : int
        Seed of the random rotations (the same starts for every solver).
    solver_options : dict, optional
        Per solver name, keyword options (for example ``{"alternation": {"max_iterations": 2000}}``).
    relative_tolerance : float
        Of "reaches the best minimum".
    reduced : ReducedProblem, optional
        Prebuilt reduced problem.

    Returns
    -------
    MultiStart
    """
    if n_random < 0:
        raise InputError(f"n_random must be >= 0, got {n_random!r}")
    names = list(solvers) if solvers is not None else available_solvers()
    options = solver_options or {}
    red = reduced if reduced is not None else reduced_problem(problem)
    rng = np.random.default_rng(seed)
    translations = pm3_translations(problem, PM3_TEMPORAL_WEIGHT)
    identity = np.broadcast_to(np.eye(3), (problem.n_frames, 3, 3)).copy()
    starts = [identity] + [random_rotations(problem.n_frames, rng) for _ in range(n_random)]
    objectives: dict[str, list[float]] = {}
    polished: dict[str, list[float]] = {}
    seconds: dict[str, list[float]] = {}
    best_value, best_rotations = np.inf, identity
    for name in names:
        local = registry.solver_names(local=True)
        if name not in local:
            raise InputError(f"unknown local solver {name!r}; choose from {', '.join(local)}")
        for rotations in starts:
            tic = time.perf_counter()
            result = registry.run(name, problem, initial=(rotations, translations), **options.get(name, {}))
            seconds.setdefault(name, []).append(time.perf_counter() - tic)
            objectives.setdefault(name, []).append(float(result.objective))
            refined, _ = polish(red, result.rotations)
            value = red.value(refined)
            polished.setdefault(name, []).append(value)
            if value < best_value:
                best_value, best_rotations = value, refined
    certificate = certify(red, best_rotations)
    return MultiStart(
        objectives={k: np.asarray(v) for k, v in objectives.items()},
        polished={k: np.asarray(v) for k, v in polished.items()},
        seconds={k: np.asarray(v) for k, v in seconds.items()},
        best_objective=float(best_value),
        best_rotations=best_rotations,
        certificate=certificate,
        relative_tolerance=relative_tolerance,
    )
