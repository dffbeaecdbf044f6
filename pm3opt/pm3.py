"""Translation-only PM3: the initial pose of the alternation (docs: formulation, step 1).

With ``R_k = I`` and ``y_ki = x_i + T_k``, the data and temporal terms of F become a
linear least-squares problem in T:

    min_T  sum_k sum_i m_ki |P_ki (x_i + T_k - s_k)|^2 + w_t n sum_{k<N} |T_{k+1} - T_k|^2,

whose normal equations are one 3N x 3N block-tridiagonal system
``(sum_i M_i + n w_t L) T = sum_i M_i (s - x_i)``, solved by one banded Cholesky. With the
problem's optional motion prior, the term ``sum_ki (x_i + T_k - mu_i)^T Lambda_i (x_i + T_k
- mu_i)`` adds ``sum_i Lambda_i`` to every diagonal block and ``sum_i Lambda_i (mu_i - x_i)``
to every frame's right-hand side.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_solve_banded

from .model import QuadraticModel, banded_block_tridiagonal, factor_banded
from .problem import DEFAULT_TOLERANCE, Problem, objective_terms
from .result import Result, build_result

__all__ = ["PM3_TEMPORAL_WEIGHT", "pm3_translations", "solve_pm3"]

FloatArray = NDArray[np.float64]

#: Temporal weight of translation-only PM3 when it starts the 6-DoF alternation. PM3 is a
#: method of its own with its own weight; tying it to the 6-DoF problem's temporal weight
#: (1e-6 in one reading of the paper) leaves the depth of each frame nearly free and the
#: start far from the optimum.
PM3_TEMPORAL_WEIGHT = 1.0


def pm3_translations(problem: Problem, temporal_weight: float | None = None) -> FloatArray:
    """Translations ``T_k`` of translation-only PM3, shape (N, 3).

    With a motion prior set on the problem, its term (with ``y_ki = x_i + T_k``) is included.

    Parameters
    ----------
    problem : Problem
    temporal_weight : float, optional
        Weight of the temporal term per point; the problem's ``temporal_weight`` by
        default.
    """
    w_t = problem.temporal_weight if temporal_weight is None else float(temporal_weight)
    blocks, coupling, rhs = QuadraticModel.from_problem(problem).translation_system(w_t)
    factor = factor_banded(banded_block_tridiagonal(blocks[None], coupling), "translation-only PM3")
    return cho_solve_banded((factor, False), rhs.reshape(-1), check_finite=False).reshape(-1, 3)


def solve_pm3(
    problem: Problem,
    *,
    initial: Any = None,
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int | None = None,
    track_objective: bool = True,
    pm3_temporal_weight: float = PM3_TEMPORAL_WEIGHT,
) -> Result:
    """Translation-only PM3 as a solver: ``R_k = I``, ``y_ki = x_i + T_k``.

    One banded solve: the common options ``initial``, ``tol``, ``max_iterations`` and
    ``track_objective`` of the solver contract (:mod:`pm3opt.solvers`) do not apply and
    are ignored. ``pm3_temporal_weight`` is PM3's own temporal weight (default
    :data:`PM3_TEMPORAL_WEIGHT`), not the 6-DoF problem's.
    The returned objective is the full F (with the rigid term, which is zero here).
    """
    del initial, tol, max_iterations, track_objective  # one linear solve: nothing to start, stop or track
    start = time.perf_counter()
    translations = pm3_translations(problem, pm3_temporal_weight)
    rotations = np.broadcast_to(np.eye(3), (problem.n_frames, 3, 3)).copy()
    points = problem.reference_mm[None, :, :] + translations[:, None, :]
    value = objective_terms(problem, points, rotations, translations)["objective"]
    return build_result(
        "pm3", points, rotations, translations, objective=value, started=start,
        log=("translation-only PM3 (one banded solve)",),
    )  # fmt: skip
