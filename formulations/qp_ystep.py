"""The Y-step as a cvxpy QP (Clarabel), and an alternation built on it.

With the poses (R, T) fixed, F is a convex quadratic in Y (docs: formulation, production
path step 2). Here it is written as a plain sum of squares, term by term as in
:func:`pm3opt.problem.objective_terms`:

    F(Y) =   sum_ki d_ki m_ki |B_ki (y_ki - s_k)|^2                     data
           + w_t sum_k c_k sum_i sum_j a_j (y_{k+1,ij} - y_kij)^2         temporal
           + w_r sum_ki |y_ki - (R_k x_i + T_k)|^2                        rigid
           + sum_ki |C_i^T (y_ki - mu_i)|^2                               prior (optional)

``B_ki`` (2 x 3) has as rows an orthonormal basis of the plane normal to the ray
direction ``e_ki``, so ``B^T B = I - e e^T = P`` and ``|P r|^2 = |B r|^2``. The
motion-prior term is there only when the problem sets one; ``C_i`` is
:meth:`~pm3opt.problem.Problem.motion_prior_root` (``C_i C_i^T = Lambda_i``), so
``(y - mu_i)^T Lambda_i (y - mu_i) = |C_i^T (y - mu_i)|^2``, a sum of squares of an affine
expression with constant data (DCP and DPP). The rigid
targets ``R_k x_i + T_k`` are a cvxpy ``Parameter``: the problem is DPP, so cvxpy
compiles it once and re-solving for new poses only updates the parameter.

:class:`QPYStep` refuses every cvxpy status other than ``"optimal"``: an
``"optimal_inaccurate"`` solution raises :class:`~pm3opt.errors.SolverError` naming that
status, it is never returned as a success. The last status and objective stay readable
as :attr:`QPYStep.status` and :attr:`QPYStep.objective_value`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from pm3opt.alternation import Initial, solve_alternation
from pm3opt.errors import SolverError
from pm3opt.problem import DEFAULT_TOLERANCE, Problem
from pm3opt.result import Result, rebuild

__all__ = ["CLARABEL_SETTINGS", "QPYStep", "check_status", "ray_normal_bases", "solve_qp_alternation"]

#: Iteration cap of the QP-based alternation when ``max_iterations`` is None: it runs the
#: production iteration but pays a Clarabel solve per Y-step.
MAX_ITERATIONS = 2000

FloatArray = NDArray[np.float64]

#: Clarabel settings of the cross-check: tighter than its defaults (1e-8) so that the QP
#: agrees with the closed form to well below a micrometre.
CLARABEL_SETTINGS: dict[str, Any] = {
    "tol_gap_abs": 1e-12,
    "tol_gap_rel": 1e-12,
    "tol_feas": 1e-12,
    "max_iter": 200,
}


def ray_normal_bases(directions: ArrayLike) -> FloatArray:
    """Orthonormal bases of the planes normal to unit vectors, shape (..., 3) -> (..., 2, 3).

    The rows ``b1, b2`` of each basis satisfy ``b1 . e = b2 . e = 0`` and ``b1^T b1 + b2^T b2 =
    I - e e^T`` for a unit ``e``. ``b1 = e x a / |e x a|`` with ``a`` the coordinate axis least
    aligned with ``e`` (so ``|e x a| >= sqrt(2/3)``), ``b2 = e x b1``. A zero vector gives a
    zero basis.
    """
    e = np.asarray(directions, dtype=float)
    axis = np.argmin(np.abs(e), axis=-1)
    a = np.zeros_like(e)
    np.put_along_axis(a, axis[..., None], 1.0, axis=-1)
    b1 = np.cross(e, a)
    norm = np.linalg.norm(b1, axis=-1, keepdims=True)
    b1 = np.divide(b1, norm, out=np.zeros_like(b1), where=norm > 0)
    b2 = np.cross(e, b1)
    return np.stack([b1, b2], axis=-2)


def check_status(status: str | None, where: str = "QP Y-step") -> None:
    """Raise :class:`SolverError` unless cvxpy's ``status`` is ``"optimal"``."""
    if status != "optimal":
        raise SolverError(f"{where}: cvxpy status {status!r}, not 'optimal'; the solution is refused")


class QPYStep:
    """The Y-step of F as a cvxpy problem, compiled once, re-solved for new poses.

    Parameters
    ----------
    problem : Problem
    solver_settings : dict, optional
        Clarabel settings; :data:`CLARABEL_SETTINGS` by default (a given dict updates them).

    Attributes
    ----------
    cvxpy_problem : cvxpy.Problem
        DCP and DPP (checked at construction).
    status : str or None
        cvxpy status of the last solve.
    objective_value : float or None
        cvxpy's optimal value of the last solve: F(Y, R, T) for the fixed poses (with the
        motion-prior term when the problem sets one).

    Examples
    --------
    >>> import numpy as np
    >>> from pm3opt.simulate import simulate
    >>> problem = simulate("RM-si", temporal_weight=0.1, rigid_weight=1.0).problem
    >>> qp = QPYStep(problem)
    >>> rotations = np.broadcast_to(np.eye(3), (problem.n_frames, 3, 3))
    >>> qp.solve(rotations, np.zeros((problem.n_frames, 3))).shape
    (40, 4, 3)
    >>> qp.status
    'optimal'
    """

    def __init__(self, problem: Problem, solver_settings: dict[str, Any] | None = None) -> None:
        import cvxpy as cp

        self.problem = problem
        self.settings = {**CLARABEL_SETTINGS, **(solver_settings or {})}
        n_frames, n_points = problem.n_frames, problem.n_points
        size = 3 * n_frames * n_points  # unknowns ordered (k, i, axis)
        self._shape = (n_frames, n_points, 3)

        # Data: sqrt(d_ki) B_ki (y_ki - s_k) for every detected point with d_ki > 0.
        keep = problem.mask & (problem.data_weights > 0)
        flat = np.flatnonzero(keep.reshape(-1))  # index k n + i of each kept detection
        bases = ray_normal_bases(problem.directions.reshape(-1, 3)[flat])  # (D, 2, 3)
        bases = bases * np.sqrt(problem.data_weights.reshape(-1)[flat])[:, None, None]
        sources = np.repeat(problem.sources_mm, n_points, axis=0)[flat]  # (D, 3)
        rows = np.repeat(np.arange(2 * flat.size), 3)
        cols = (3 * flat[:, None, None] + np.arange(3)[None, None, :]).repeat(2, axis=1).reshape(-1)
        data_matrix = sp.csr_matrix((bases.reshape(-1), (rows, cols)), shape=(2 * flat.size, size))
        data_offset = np.einsum("dab,db->da", bases, sources).reshape(-1)

        # Temporal: sqrt(w_t c_k a_j) (y_{k+1,ij} - y_kij), rows ordered (k, i, axis).
        coupling = problem.temporal_coupling()  # (N-1, 3)
        root = np.sqrt(np.broadcast_to(coupling[:, None, :], (n_frames - 1, n_points, 3))).reshape(-1)
        step = n_points * 3
        index = np.arange(root.size)
        nonzero = root > 0
        index, root = index[nonzero], root[nonzero]
        rows_t = np.arange(index.size)
        temporal_matrix = sp.csr_matrix(
            (np.concatenate([root, -root]), (np.concatenate([rows_t, rows_t]), np.concatenate([index + step, index]))),
            shape=(index.size, size),
        )

        self._y = cp.Variable(size, name="Y")
        self._target = cp.Parameter(size, name="rigid_target")
        terms = [problem.rigid_weight * cp.sum_squares(self._y - self._target)]
        if flat.size:
            terms.append(cp.sum_squares(data_matrix @ self._y - data_offset))
        if index.size:
            terms.append(cp.sum_squares(temporal_matrix @ self._y))
        if problem.motion_prior_mean_mm is not None:
            # Prior: C_i^T (y_ki - mu_i), three rows per point and frame, ordered (k, i, axis).
            root_t = problem.motion_prior_root().transpose(0, 2, 1)  # (n, 3, 3), C_i^T
            count = n_frames * n_points
            blocks_p = np.broadcast_to(root_t[None], (n_frames, n_points, 3, 3)).reshape(count, 3, 3)
            base = 3 * np.arange(count)[:, None, None]
            rows_p = np.broadcast_to(base + np.arange(3)[None, :, None], blocks_p.shape)
            cols_p = np.broadcast_to(base + np.arange(3)[None, None, :], blocks_p.shape)
            prior_matrix = sp.csr_matrix(
                (blocks_p.reshape(-1), (rows_p.reshape(-1), cols_p.reshape(-1))), shape=(size, size)
            )
            prior_offset = np.tile(np.einsum("iab,ib->ia", root_t, problem.motion_prior_mean_mm), (n_frames, 1))
            terms.append(cp.sum_squares(prior_matrix @ self._y - prior_offset.reshape(-1)))
        self.cvxpy_problem = cp.Problem(cp.Minimize(cp.sum(cp.hstack(terms))))
        if not (self.cvxpy_problem.is_dcp() and self.cvxpy_problem.is_dpp()):  # pragma: no cover - by construction
            raise SolverError("QP Y-step: the cvxpy problem is not DCP/DPP")
        self.status: str | None = None
        self.objective_value: float | None = None
        self.solves = 0

    def solve(self, rotations: ArrayLike, translations_mm: ArrayLike) -> FloatArray:
        """Y minimising F for the given poses.

        Parameters
        ----------
        rotations : array_like, shape (N, 3, 3)
        translations_mm : array_like, shape (N, 3)

        Returns
        -------
        points_mm : ndarray, shape (N, n, 3)

        Raises
        ------
        SolverError
            If cvxpy's status is anything but ``"optimal"`` (including ``"optimal_inaccurate"``).
        """
        import cvxpy as cp

        r = np.asarray(rotations, dtype=float)
        t = np.asarray(translations_mm, dtype=float)
        fitted = np.einsum("kab,ib->kia", r, self.problem.reference_mm) + t[:, None, :]
        self._target.value = fitted.reshape(-1)
        try:
            self.cvxpy_problem.solve(solver=cp.CLARABEL, **self.settings)
        except cp.error.SolverError as exc:
            self.status, self.objective_value = "solver_error", None
            raise SolverError(f"QP Y-step: Clarabel failed ({exc})") from None
        self.solves += 1
        self.status = str(self.cvxpy_problem.status)
        value = self.cvxpy_problem.value
        self.objective_value = None if value is None else float(value)  # type: ignore[arg-type]
        check_status(self.status)
        return np.asarray(self._y.value, dtype=float).reshape(self._shape)


def solve_qp_alternation(
    problem: Problem,
    *,
    initial: Initial = None,
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int | None = None,
    track_objective: bool = True,
    solver_settings: dict[str, Any] | None = None,
) -> Result:
    """The paper's alternation with the Y-step solved by the cvxpy QP (:class:`QPYStep`).

    The same iteration and stopping rule as :func:`pm3opt.alternation.solve_alternation`
    (Horn's pose step, ``max_ki |dy_ki| / max_ki |y_ki| <= tol``); only the Y-step
    differs, so the two agree to the QP's accuracy.

    Parameters
    ----------
    problem : Problem
    initial : {"pm3", "identity"}, Result or (R, T), optional
        Starting pose; translation-only PM3 by default.
    tol : float
        Stopping threshold on the relative change of Y.
    max_iterations : int, optional
        Iteration cap (status ``"max_iterations"`` when reached), default :data:`MAX_ITERATIONS`
        (one Clarabel solve per iteration).
    track_objective : bool
        As for the alternation.
    solver_settings : dict, optional
        Clarabel settings for :class:`QPYStep`.

    Returns
    -------
    Result
        ``solver="qp-alternation"``; ``info["qp_status"]`` is cvxpy's status of the last Y-step.
    """
    steps: list[QPYStep] = []

    def factory(p: Problem) -> QPYStep:
        steps.append(QPYStep(p, solver_settings))
        return steps[-1]

    result = solve_alternation(
        problem, initial=initial, tol=tol, max_iterations=MAX_ITERATIONS if max_iterations is None else max_iterations,
        track_objective=track_objective, ystep_factory=factory,
    )  # fmt: skip
    return rebuild(
        result, "qp-alternation", log=(*result.log, f"{steps[0].solves} Clarabel solves"),
        info={**result.info, "qp_status": steps[0].status, "clarabel_settings": steps[0].settings},
    )  # fmt: skip
