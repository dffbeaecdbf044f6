"""The one result type every solver returns, production path or cross-check."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .rigid import angles_deg_from_matrix, quaternion_from_matrix

__all__ = ["Result"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Result:
    """Solution of a :class:`~pm3opt.problem.Problem` by one solver.

    Attributes
    ----------
    solver : str
        Registry name of the solver that produced it.
    points_mm : ndarray, shape (N, n, 3)
        ``Y``, the reconstructed point positions.
    rotations : ndarray, shape (N, 3, 3)
        ``R_k``.
    translations_mm : ndarray, shape (N, 3)
        ``T_k``.
    objective : float
        ``F(Y, R, T)`` at the returned point, for the problem's weights.
    objective_history : ndarray, shape (iterations + 1,)
        ``F`` at the start and after each iteration (solvers without iterations of their
        own give what they can, at least the final value).
    iterations : int
    status : str
        ``"converged"`` or ``"max_iterations"`` for the project's own solvers; a
        modelling-language solver's own status (for example IPOPT's) otherwise.
    converged : bool
        Whether the solver's own success criterion was met.
    seconds : float
        Wall-clock time of the solve, set-up included.
    log : tuple of str
        Human-readable notes from the run.
    info : dict
        Solver-specific extras (tolerances, norms, ...), JSON-serialisable.
    """

    solver: str
    points_mm: FloatArray
    rotations: FloatArray
    translations_mm: FloatArray
    objective: float
    objective_history: FloatArray
    iterations: int
    status: str
    converged: bool
    seconds: float
    log: tuple[str, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def quaternions(self) -> FloatArray:
        """``(w, x, y, z)`` of each ``R_k``, shape (N, 4), ``w >= 0``."""
        return quaternion_from_matrix(self.rotations)

    @property
    def angles_deg(self) -> FloatArray:
        """Contract angles ``(rot_lr, rot_ap, rot_si)`` in degrees, shape (N, 3)."""
        return angles_deg_from_matrix(self.rotations)

    def summary(self) -> dict[str, Any]:
        """The JSON-ready summary (without the arrays)."""
        return {
            "solver": self.solver,
            "status": self.status,
            "converged": bool(self.converged),
            "objective": float(self.objective),
            "iterations": int(self.iterations),
            "seconds": float(self.seconds),
            "log": list(self.log),
            **self.info,
        }
