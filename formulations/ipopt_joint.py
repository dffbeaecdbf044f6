"""The joint problem (Y, R, T) as one NLP in casadi, solved by IPOPT with the exact Hessian.

Unknowns: the points ``y_ki``, a rotation vector ``w_k`` and a translation ``T_k`` per
frame; ``R_k = R(w_k)`` by Rodrigues' formula

    R(w) = I + A(t) [w]x + B(t) [w]x^2,   t = |w|^2,
    A(t) = sin(sqrt t) / sqrt t,   B(t) = (1 - cos(sqrt t)) / t.

Near ``w = 0`` both quotients are 0/0, and their derivatives in t lose all digits to
cancellation well before that (the Hessian of B at t = 1e-4 has only about two correct
digits). Below ``t = SMALL_ANGLE_T`` (rad^2) they are therefore replaced by their Taylor
series to ``t^5`` (:data:`A_SERIES`, :data:`B_SERIES`), and the exact branch is
evaluated at ``t = 1`` there (the "double where": a branch that is not taken never sees
0/0, so neither the value nor any derivative becomes NaN). At the switch the series'
truncation error is below 1e-22 and the exact branch (``B = 2 sin^2(r/2) / t``, without
the cancellation of ``1 - cos r``) has value, gradient and Hessian to about 1e-8
relative, so all three are continuous across it to that accuracy.

The objective is F exactly as :func:`pm3opt.problem.objective_terms` writes it, with the
optional weights: data ``sum d_ki m_ki |B_ki (y_ki - s_k)|^2`` (``B_ki`` the orthonormal
basis normal to the ray, as in :mod:`formulations.qp_ystep`), temporal
``sum_k sum_i sum_j w_t c_k a_j (y_{k+1,ij} - y_kij)^2``, rigid
``w_r sum |y_ki - R(w_k) x_i - T_k|^2``, and, when the problem sets a motion prior, the
prior ``sum_ki |C_i^T (y_ki - mu_i)|^2`` with ``C_i C_i^T = Lambda_i``
(:meth:`~pm3opt.problem.Problem.motion_prior_root`). The problem is unconstrained (rotation vectors
cover SO(3) without constraints), and the solver's own return status (``"Solve_Succeeded"``,
``"Maximum_Iterations_Exceeded"``, ...) is passed through as the Result's status.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pm3opt import so3
from pm3opt.alternation import Initial, check_tolerance, initial_pose
from pm3opt.errors import InputError, SolverError
from pm3opt.problem import DEFAULT_TOLERANCE, Problem, objective
from pm3opt.result import Result, build_result

from .qp_ystep import ray_normal_bases

__all__ = [
    "A_SERIES",
    "B_SERIES",
    "IPOPT_TOLERANCE",
    "SMALL_ANGLE_T",
    "build_nlp",
    "rodrigues_coefficients",
    "solve_ipopt",
]

FloatArray = NDArray[np.float64]

#: Below this ``|w|^2`` (rad^2; an angle of 0.1 rad, 5.7 deg) Rodrigues' coefficients use
#: their Taylor series.
SMALL_ANGLE_T = 1e-2

#: Taylor coefficients in t of ``sin(r)/r = sum (-t)^j / (2j+1)!``, j = 0..5.
A_SERIES = (1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800)
#: Taylor coefficients in t of ``(1 - cos r)/r^2 = sum (-t)^j / (2j+2)!``, j = 0..5.
B_SERIES = (1 / 2, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800, -1 / 479001600)

#: IPOPT's ``tol`` (its scaled optimality error) used by default; tight, because this is the
#: accuracy baseline.
IPOPT_TOLERANCE = 1e-12

#: IPOPT's ``max_iter`` when ``max_iterations`` is None.
MAX_ITERATIONS = 3000


def rodrigues_coefficients(t: Any) -> tuple[Any, Any]:
    """``A(t) = sin(r)/r`` and ``B(t) = (1 - cos r)/r^2`` with ``r = sqrt(t)``, safe at ``t = 0``.

    Works on casadi symbols and on numbers (casadi's ``if_else`` and ``sin``); see the
    module docstring for the series and the switch.
    """
    import casadi as ca

    small = t < SMALL_ANGLE_T
    t_exact = ca.if_else(small, 1.0, t)
    r = ca.sqrt(t_exact)
    a_exact = ca.sin(r) / r
    b_exact = 2 * ca.sin(r / 2) ** 2 / t_exact

    def horner(coefficients: tuple[float, ...]) -> Any:
        value: Any = coefficients[-1]
        for c in coefficients[-2::-1]:
            value = value * t + c
        return value

    return ca.if_else(small, horner(A_SERIES), a_exact), ca.if_else(small, horner(B_SERIES), b_exact)


def build_nlp(problem: Problem) -> tuple[dict[str, Any], tuple[int, int, int]]:
    """The casadi NLP ``{"x": ..., "f": ...}`` of F and the sizes of (Y, w, T).

    The variable vector is ``(vec Y, vec w, vec T)``: ``Y`` in (k, i, axis) order (as
    ``points_mm.reshape(-1)``), then ``w`` and ``T`` in (k, axis) order. Everything is
    built from whole rows of casadi SX (one expression per detection, interval and point),
    without a Python loop over frames.
    """
    import casadi as ca

    n_frames, n_points = problem.n_frames, problem.n_points
    count = n_frames * n_points  # columns j = k n + i
    sizes = (3 * count, 3 * n_frames, 3 * n_frames)
    z = ca.SX.sym("z", sum(sizes))
    y = ca.reshape(z[: sizes[0]], 3, count)  # column j is y_ki
    w = ca.reshape(z[sizes[0] : sizes[0] + sizes[1]], 3, n_frames)
    t = ca.reshape(z[sizes[0] + sizes[1] :], 3, n_frames)

    # Data: sqrt(d_ki) B_ki (y_ki - s_k), two residual rows per kept detection.
    keep = np.flatnonzero((problem.mask & (problem.data_weights > 0)).reshape(-1))
    bases = ray_normal_bases(problem.directions.reshape(-1, 3)[keep])
    bases = bases * np.sqrt(problem.data_weights.reshape(-1)[keep])[:, None, None]  # (D, 2, 3)
    sources = np.repeat(problem.sources_mm, n_points, axis=0)[keep]
    offset = np.einsum("dab,db->da", bases, sources)  # (D, 2)
    y_kept = y[:, keep.tolist()]
    data: Any = 0
    for row in range(2 if keep.size else 0):  # the two basis rows (none if every d_ki = 0)
        residual = ca.sum1(ca.DM(bases[:, row, :].T) * y_kept) - ca.DM(offset[:, row]).T
        data += ca.sumsqr(residual)

    # Temporal: sqrt(w_t c_k a_j) (y_{k+1,ij} - y_kij); w_t is inside the coupling.
    temporal: Any = 0
    if n_frames > 1:
        coupling = np.repeat(problem.temporal_coupling(), n_points, axis=0)  # (N-1) n x 3
        diff = y[:, n_points:] - y[:, :-n_points]
        temporal = ca.sumsqr(ca.DM(np.sqrt(coupling).T) * diff)

    # Rigid: y_ki - R(w_k) x_i - T_k, R by Rodrigues on rows of length N.
    angle2 = ca.sum1(w**2)
    coef_a, coef_b = rodrigues_coefficients(angle2)
    wx, wy, wz = w[0, :], w[1, :], w[2, :]
    cross = [[0, -wz, wy], [wz, 0, -wx], [-wy, wx, 0]]
    wvec = [wx, wy, wz]

    def spread(row: Any) -> Any:
        """A row over frames, each entry repeated for the n points: (1, N) -> (1, N n)."""
        return ca.reshape(ca.repmat(row, n_points, 1), 1, count)

    x_tiled = np.tile(problem.reference_mm, (n_frames, 1))  # (N n, 3), row j = x_i
    rigid: Any = 0
    for a in range(3):
        fitted = spread(t[a, :])
        for b in range(3):
            # R_ab = delta_ab + A [w]x_ab + B (w_a w_b - t delta_ab)
            entry = coef_a * cross[a][b] + coef_b * wvec[a] * wvec[b]
            if a == b:
                entry = entry + 1 - coef_b * angle2
            fitted = fitted + spread(entry) * ca.DM(x_tiled[:, b]).T
        rigid += ca.sumsqr(y[a, :] - fitted)

    # Prior (optional): C_i^T (y_ki - mu_i), three residual rows per point and frame.
    prior: Any = 0
    if problem.motion_prior_mean_mm is not None:
        root_t = np.tile(problem.motion_prior_root().transpose(0, 2, 1), (n_frames, 1, 1))  # (N n, 3, 3)
        prior_offset = np.einsum("jab,jb->ja", root_t, np.tile(problem.motion_prior_mean_mm, (n_frames, 1)))
        for row in range(3):
            residual = ca.sum1(ca.DM(root_t[:, row, :].T) * y) - ca.DM(prior_offset[:, row]).T
            prior += ca.sumsqr(residual)

    f = data + temporal + problem.rigid_weight * rigid + prior
    return {"x": z, "f": f}, sizes


def _check_options(tol: float, ipopt_tol: float, max_iterations: int | None) -> int:
    """Check the contract's and IPOPT's tolerances; IPOPT's ``max_iter``."""
    check_tolerance(tol)
    check_tolerance(ipopt_tol, "ipopt_tol")
    cap = MAX_ITERATIONS if max_iterations is None else max_iterations
    if cap < 0:
        raise InputError(f"max_iterations must be >= 0, got {max_iterations!r}")
    return int(cap)


def _start_vector(problem: Problem, initial: Initial) -> tuple[FloatArray, str]:
    """IPOPT's start ``z0 = (Y, w, T)`` and the start's name; Y from a Result, else ``R x + T``."""
    rotations, translations, start_name = initial_pose(problem, initial)
    if isinstance(initial, Result):
        points0 = np.asarray(initial.points_mm, dtype=float)
    else:
        points0 = np.einsum("kab,ib->kia", rotations, problem.reference_mm) + translations[:, None, :]
    w0 = so3.log(rotations)
    return np.concatenate([points0.reshape(-1), w0.reshape(-1), translations.reshape(-1)]), start_name


def _unpack(problem: Problem, z: FloatArray, sizes: tuple[int, int, int]) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(Y (N, n, 3), w (N, 3), T (N, 3))`` from IPOPT's solution vector."""
    points = z[: sizes[0]].reshape(problem.n_frames, problem.n_points, 3)
    w = z[sizes[0] : sizes[0] + sizes[1]].reshape(-1, 3)
    return points, w, z[sizes[0] + sizes[1] :].reshape(-1, 3)


def solve_ipopt(
    problem: Problem,
    *,
    initial: Initial = None,
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int | None = None,
    track_objective: bool = True,
    ipopt_tol: float = IPOPT_TOLERANCE,
    ipopt_options: dict[str, Any] | None = None,
) -> Result:
    """Minimise F over (Y, R, T) jointly with IPOPT (exact Hessian).

    Parameters
    ----------
    problem : Problem
    initial : {"pm3", "identity"}, Result or (R, T), optional
        Starting pose; translation-only PM3 by default. The starting points are the given
        Result's points, or ``R_k x_i + T_k`` otherwise.
    tol : float
        The project's stopping tolerance of the solver contract. IPOPT stops by its own
        criterion (``ipopt_tol``), so ``tol`` is only recorded in ``info``.
    max_iterations : int, optional
        IPOPT's ``max_iter`` (default :data:`MAX_ITERATIONS`).
    track_objective : bool
        Accepted for the contract; IPOPT records its objective per iteration anyway.
    ipopt_tol : float
        IPOPT's own ``tol``, its scaled NLP error (default :data:`IPOPT_TOLERANCE`).
    ipopt_options : dict, optional
        Further IPOPT options (names without the ``ipopt.`` prefix).

    Returns
    -------
    Result
        ``solver="ipopt"``, ``status`` IPOPT's return status, ``converged`` its success
        flag, ``objective`` F recomputed by :func:`pm3opt.problem.objective` (IPOPT's own
        value is ``info["ipopt_objective"]``), ``objective_history`` IPOPT's objective per
        iteration.
    """
    import casadi as ca

    max_iterations = _check_options(tol, ipopt_tol, max_iterations)
    start = time.perf_counter()
    z0, start_name = _start_vector(problem, initial)
    nlp, sizes = build_nlp(problem)
    options = {
        "tol": ipopt_tol,
        "max_iter": int(max_iterations),
        "hessian_approximation": "exact",
        "print_level": 0,
        "sb": "yes",
        **(ipopt_options or {}),
    }
    solver = ca.nlpsol("pm3_joint", "ipopt", nlp, {"print_time": False, "ipopt": options})
    built = time.perf_counter()
    try:
        solution = solver(x0=z0)
    except RuntimeError as exc:  # pragma: no cover - casadi raises only on internal failures
        raise SolverError(f"IPOPT failed: {exc}") from None
    stats = solver.stats()
    points, w, translations = _unpack(problem, np.asarray(solution["x"], dtype=float).reshape(-1), sizes)
    rotations = so3.exp(w)
    value = objective(problem, points, rotations, translations)
    history = np.asarray(stats.get("iterations", {}).get("obj", [value]), dtype=float)
    status = str(stats["return_status"])
    iterations = int(stats["iter_count"])
    info: dict[str, Any] = {
        "tol": tol,
        "ipopt_tol": ipopt_tol,
        "max_iterations": int(max_iterations),
        "initial": start_name,
        "ipopt_objective": float(solution["f"]),
        "setup_seconds": built - start,
        "largest_rotation_deg": float(np.degrees(np.max(np.linalg.norm(w, axis=1)))),
    }
    return build_result(
        "ipopt", points, rotations, translations, objective=value, history=history, iterations=iterations,
        status=status, converged=bool(stats["success"]), started=start, info=info,
        log=(f"start: {start_name}", f"IPOPT {status} after {iterations} iterations"),
    )  # fmt: skip
