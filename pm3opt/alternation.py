"""The production path: alternate the closed-form Y-step and Horn's pose step (Table 1).

Each iteration t:

1. ``Y_t = argmin_Y F(Y, R_{t-1}, T_{t-1})`` by :class:`~pm3opt.ystep.YStep` (factored once);
2. ``(R_t, T_t) = argmin F(Y_t, R, T)`` by Horn's method, batched over frames;
3. stop when ``max_ki |y_ki^t - y_ki^{t-1}| / max_ki |y_ki^t| <= tol``.

The stopping norm (step 3) is our reading of the paper's ``max(|Y_t - Y_{t-1}| / |Y_t|)``:
Euclidean norms per point, the largest change over all points and frames, divided by the
largest point distance from the isocentre (so that a point passing near the isocentre
does not make the ratio blow up). Every step minimises F over its block, so the
objective never increases.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError
from .pm3 import PM3_TEMPORAL_WEIGHT, pm3_translations
from .problem import DEFAULT_TOLERANCE, Problem, objective
from .result import Result, build_result
from .so3 import horn_absolute_orientation
from .ystep import YStep

__all__ = [
    "MAX_ITERATIONS",
    "PM3_TEMPORAL_WEIGHT",
    "check_stopping",
    "check_tolerance",
    "initial_pose",
    "relative_change",
    "solve_alternation",
]

#: Iteration cap of the alternation when ``max_iterations`` is None.
MAX_ITERATIONS = 20000

FloatArray = NDArray[np.float64]

Initial = str | Result | tuple[ArrayLike, ArrayLike] | None


def initial_pose(
    problem: Problem, initial: Initial = None, pm3_temporal_weight: float = PM3_TEMPORAL_WEIGHT
) -> tuple[FloatArray, FloatArray, str]:
    """Starting ``(R, T)`` and its description.

    ``initial`` is ``None`` or ``"pm3"`` (translation-only PM3 with temporal weight
    ``pm3_temporal_weight``, the paper's choice),
    ``"identity"`` (R = I, T = 0: the paper's trivial start), a :class:`Result`, or a
    pair ``(rotations (N, 3, 3), translations (N, 3))``.
    """
    n_frames = problem.n_frames
    identity = np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy()
    if initial is None or (isinstance(initial, str) and initial == "pm3"):
        return identity, pm3_translations(problem, pm3_temporal_weight), "pm3"
    if isinstance(initial, str):
        if initial in ("identity", "trivial"):
            return identity, np.zeros((n_frames, 3)), "identity"
        raise InputError(f"initial must be 'pm3', 'identity', a Result or (R, T), got {initial!r}")
    if isinstance(initial, Result):
        return np.array(initial.rotations, float), np.array(initial.translations_mm, float), initial.solver
    rotations, translations = (np.asarray(a, dtype=float) for a in initial)
    if rotations.shape != (n_frames, 3, 3) or translations.shape != (n_frames, 3):
        raise InputError(
            f"Expected initial (R, T) of shapes ({n_frames}, 3, 3) and ({n_frames}, 3), "
            f"got {rotations.shape} and {translations.shape}"
        )
    return rotations.copy(), translations.copy(), "given"


def check_tolerance(tol: float, name: str = "tol") -> None:
    """An InputError unless ``tol`` is finite and positive."""
    if not (np.isfinite(tol) and tol > 0):
        raise InputError(f"{name} must be positive, got {tol!r}")


def check_stopping(tol: float, max_iterations: int | None, default_cap: int) -> int:
    """Check the contract's ``tol`` and ``max_iterations``; the cap to use (``default_cap`` for None)."""
    check_tolerance(tol)
    cap = default_cap if max_iterations is None else max_iterations
    if cap < 1:
        raise InputError(f"max_iterations must be >= 1, got {max_iterations!r}")
    return int(cap)


def relative_change(new: FloatArray, old: FloatArray) -> float:
    """``max_ki |y_ki^t - y_ki^{t-1}| / max_ki |y_ki^t|`` (the stopping norm)."""
    delta = new - old
    change = np.sqrt(np.max(np.sum(delta * delta, axis=-1)))
    scale = np.sqrt(np.max(np.sum(new * new, axis=-1)))
    return float(change / scale) if scale > 0 else float(change)


def solve_alternation(
    problem: Problem,
    *,
    initial: Initial = None,
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int | None = None,
    track_objective: bool = True,
    pm3_temporal_weight: float = PM3_TEMPORAL_WEIGHT,
    ystep_factory: Callable[[Problem], Any] | None = None,
) -> Result:
    """Solve the problem by the paper's alternation.

    Parameters
    ----------
    problem : Problem
    initial : {"pm3", "identity"}, Result or (R, T), optional
        Starting pose; translation-only PM3 by default.
    tol : float
        Stopping threshold ``epsilon`` on :func:`relative_change`.
    max_iterations : int, optional
        Iteration cap (default :data:`MAX_ITERATIONS`); reaching it gives status ``"max_iterations"``.
    pm3_temporal_weight : float
        Temporal weight of the translation-only PM3 start (used when ``initial`` is PM3).
    ystep_factory : callable, optional
        ``factory(problem)`` returning an object with ``.solve(R, T) -> Y``; the closed-form
        :class:`~pm3opt.ystep.YStep` by default (the cvxpy cross-check passes its QP here).
    track_objective : bool
        Record F after every iteration (``objective_history``). Off, only the first and
        final values are recorded, which saves about a third of the time per iteration.

    Returns
    -------
    Result
    """
    max_iterations = check_stopping(tol, max_iterations, MAX_ITERATIONS)
    start = time.perf_counter()
    rotations, translations, start_name = initial_pose(problem, initial, pm3_temporal_weight)
    ystep = (ystep_factory or YStep)(problem)
    x = problem.reference_mm
    points = np.einsum("kab,ib->kia", rotations, x) + translations[:, None, :]
    history = [objective(problem, points, rotations, translations)]
    status, change, iterations = "max_iterations", np.inf, 0
    for iteration in range(1, max_iterations + 1):
        iterations = iteration
        new_points = ystep.solve(rotations, translations)
        rotations, translations = horn_absolute_orientation(x, new_points)
        change = relative_change(new_points, points)
        points = new_points
        if track_objective:
            history.append(objective(problem, points, rotations, translations))
        if change <= tol:
            status = "converged"
            break
    final = objective(problem, points, rotations, translations)
    if not track_objective:
        history.append(final)
    info: dict[str, Any] = {
        "tol": tol,
        "max_iterations": max_iterations,
        "initial": start_name,
        "final_relative_change": change,
        "stopping_norm": "max_ki |dy_ki| / max_ki |y_ki|",
    }
    return build_result(
        "alternation", points, rotations, translations, objective=final, history=history,
        iterations=iterations, status=status, started=start, info=info,
        log=(f"start: {start_name}", f"{status} after {iterations} iterations, relative change {change:.3g}"),
    )  # fmt: skip
