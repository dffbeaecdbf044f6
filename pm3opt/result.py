"""The one result type every solver returns, production path or cross-check."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .so3 import angles_deg_from_matrix, quaternion_from_matrix

__all__ = ["Result", "build_result", "rebuild"]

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


def build_result(
    solver: str,
    points_mm: ArrayLike,
    rotations: ArrayLike,
    translations_mm: ArrayLike,
    *,
    objective: float,
    history: ArrayLike | None = None,
    iterations: int = 0,
    status: str = "converged",
    started: float | None = None,
    seconds: float | None = None,
    converged: bool | None = None,
    log: Sequence[str] = (),
    info: dict[str, Any] | None = None,
) -> Result:
    """The one way every solver makes its :class:`Result`.

    Parameters
    ----------
    solver : str
        Registry name (a wrapper names itself after what it wraps, e.g. ``"robust(fast)"``).
    points_mm, rotations, translations_mm : array_like, shapes (N, n, 3), (N, 3, 3), (N, 3)
    objective : float
        F at the returned point.
    history : array_like, optional
        F at the start and after each iteration; ``[objective]`` when not given.
    iterations : int
    status : str
        ``"converged"``, ``"max_iterations"``, ``"stalled"`` or a modelling-language
        solver's own status.
    started : float, optional
        :func:`time.perf_counter` at the start of the solve; ``seconds`` is measured from it.
    seconds : float, optional
        Wall-clock time, when not measured from ``started`` (0 when neither is given).
    converged : bool, optional
        The solver's own success flag; ``status == "converged"`` by default.
    log : sequence of str
    info : dict, optional
    """
    if seconds is None:
        seconds = 0.0 if started is None else time.perf_counter() - started
    return Result(
        solver=solver,
        points_mm=np.asarray(points_mm, dtype=float),
        rotations=np.asarray(rotations, dtype=float),
        translations_mm=np.asarray(translations_mm, dtype=float),
        objective=float(objective),
        objective_history=np.asarray([objective] if history is None else history, dtype=float),
        iterations=int(iterations),
        status=str(status),
        converged=status == "converged" if converged is None else bool(converged),
        seconds=float(seconds),
        log=tuple(log),
        info=dict(info or {}),
    )


def rebuild(
    result: Result,
    solver: str,
    *,
    log: Sequence[str] | None = None,
    info: dict[str, Any] | None = None,
    started: float | None = None,
) -> Result:
    """``result`` under another solver name (a wrapper's), through :func:`build_result`.

    ``log`` and ``info`` replace the wrapped result's when given; ``started`` re-measures
    the time from the wrapper's start (the wrapped result's seconds otherwise).
    """
    return build_result(
        solver, result.points_mm, result.rotations, result.translations_mm, objective=result.objective,
        history=result.objective_history, iterations=result.iterations, status=result.status,
        started=started, seconds=None if started is not None else result.seconds, converged=result.converged,
        log=result.log if log is None else log, info=result.info if info is None else info,
    )  # fmt: skip
