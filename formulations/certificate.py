"""Global-optimality certificate of a candidate solution (docs: certificate).

With Y and T eliminated (:mod:`formulations.reduced`), F is ``r^T Q r`` over
``r = (vec R_1, ..., vec R_N, h)``, ``h = 1``, ``R_k in SO(3)``. Relax SO(3) to the
orthogonality constraints ``R_k^T R_k = I`` (multipliers ``Lambda_k``, symmetric 3x3)
and ``h^2 = 1`` (multiplier ``mu``). The Lagrangian is

    r^T Q r - sum_k tr(Lambda_k (R_k^T R_k - I)) - mu (h^2 - 1)
      = r^T (Q - Lambda) r + sum_k tr(Lambda_k) + mu,
    Lambda = blockdiag(Lambda_1 kron I_3, ..., Lambda_N kron I_3, mu)

(column-major ``vec``: ``vec(R)^T (Lambda kron I_3) vec(R) = tr(Lambda R^T R)``). As in
certifiably-correct SLAM (SE-Sync [1]_), the first-order conditions ``(Q r)_k = (Lambda_k kron I_3) vec R_k``
give the multipliers of a candidate in closed form,

    Lambda_k = sym(R_k^T G_k),   mu = (Q r)_h,

where ``G_k`` is the 3x3 matrix whose column-major ``vec`` is the frame-k block of
``Q r``. The certificate matrix is ``S = Q - Lambda``; by construction ``r^T S r = 0``
for orthonormal ``R_k`` (stationary or not). For every feasible ``r'`` (``|r'|^2 = 3N + 1``)

    F(r') = r'^T S r' + sum_k tr(Lambda_k) + mu >= F(r) + (3N + 1) min(0, lambda_min(S)),

so ``lambda_min(S) >= 0`` proves the candidate globally optimal (over ``O(3)^N``, hence
over ``SO(3)^N``), and a negative ``lambda_min`` still bounds its suboptimality by
``(3N + 1) |lambda_min|``.

Redundant constraints
---------------------
The multipliers above are those of ``R_k^T R_k = I`` alone. When that test fails, the
candidate may still be the global minimum: the Lagrangian dual of the orthogonality
constraints alone can be weaker than the problem. The constraints that hold on
``SO(3)`` anyway (rows orthonormal, the cross products that encode ``det R_k = +1``, the
same set as the SDP relaxation, :func:`formulations.sdp.relaxation_constraints`) add
multipliers ``y`` that the first-order conditions no longer fix: every ``y`` with
``S(y) r = 0``, ``S(y) = Q - sum_j y_j A_j``, is a stationary multiplier. With
``redundant=True`` (the default: tried only when the plain test fails) the certificate
searches this affine family, ``y = y_0 + Z z`` (``y_0`` the least-squares solution of
``S(y) r = 0``, ``Z`` a null-space basis), for a PSD ``S(y)``, by minimising the smooth
``|min(S(y), 0)|_F^2`` (sum of squared negative eigenvalues) with L-BFGS. Whatever
``y`` it ends at, ``min r'^T Q r' >= b^T y + (3N + 1) min(0, lambda_min(S(y)))``
(:func:`formulations.sdp.dual_bound`) is a valid bound, and the verdict uses the better
of the two bounds. The search is skipped when two Newton steps from the candidate lower F
by more than the tolerance (``improvement``): such a candidate is provably not within the
tolerance of the minimum, whatever the multipliers.

Tolerance
---------
A computed ``lambda_min`` carries an absolute error of about ``p(m) eps |S|_2`` (a
backward-stable symmetric eigensolver, ``m = 9N + 1``); we take
``floor = m eps |S|_F`` (``|S|_F >= |S|_2``). The candidate is **certified** when the
bound above proves it within a relative gap ``delta`` of the global minimum:

    (3N + 1) max(0, -lambda_min) <= delta F(r) + (3N + 1) floor,

``delta = 1e-6`` by default: six significant digits, the precision to which the output
files reproduce the objective and finer than the paper's stopping threshold 5e-7 on Y
would resolve F. ``exact`` additionally reports ``lambda_min >= -floor`` (the candidate is
a first-order point whose certificate holds to rounding).

References
----------
.. [1] D. M. Rosen, L. Carlone, A. S. Bandeira, J. J. Leonard, "SE-Sync: A certifiably
       correct algorithm for synchronization over the special Euclidean group",
       Int. J. Robotics Research 38(2-3), 95-125 (2019).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import eigh

from pm3opt import so3
from pm3opt.alternation import initial_pose
from pm3opt.errors import InputError
from pm3opt.problem import DEFAULT_TOLERANCE, Problem, objective
from pm3opt.result import Result, build_result
from pm3opt.so3 import hat as cross_matrix

from .reduced import ReducedProblem, project_to_so3, reduced_problem, rotation_vector, rotations_from_vector
from .sdp import dual_bound, relaxation_constraints

__all__ = [
    "DEFAULT_RELATIVE_GAP",
    "Certificate",
    "SDPCheck",
    "certify",
    "certify_rotations",
    "multipliers",
    "polish",
    "sdp_check",
    "solve_polish",
]

FloatArray = NDArray[np.float64]

#: Relative gap ``delta`` within which a certified candidate is proven globally optimal.
DEFAULT_RELATIVE_GAP = 1e-6

# Generators of so(3): E_j v = e_j x v.
_GENERATORS = cross_matrix(np.eye(3))


@dataclass(frozen=True, eq=False)
class Certificate:
    """Outcome of :func:`certify`.

    Attributes
    ----------
    objective : float
        ``r^T Q r``: F at the candidate's rotations with (Y, T) at their minimiser.
    candidate_objective : float or None
        F as the candidate reported it (at its own Y, T), if given.
    min_eigenvalue : float
        ``lambda_min(S)``.
    eigenvalue_floor : float
        ``m eps |S|_F``, the rounding level of ``lambda_min``.
    lower_bound : float
        ``F(r) + (3N + 1) min(0, lambda_min)``: no rotations give a smaller F.
    suboptimality_bound : float
        ``F(r) - lower_bound``.
    relative_gap : float
        ``delta`` used for the verdict.
    certified : bool
        The bound proves the candidate within ``delta`` of the global minimum.
    exact : bool
        ``lambda_min >= -eigenvalue_floor`` for the multipliers the verdict used (the
        certificate matrix is PSD to rounding).
    gradient_norm : float
        Norm of the Riemannian gradient of ``r^T Q r`` on ``SO(3)^N`` at the candidate
        (zero at a stationary point).
    multipliers : ndarray, shape (N, 3, 3)
        ``Lambda_k``.
    homogenising_multiplier : float
        ``mu``.
    seconds : float
        Time of the certificate (multipliers, eigenvalues and the redundant search; ``Q`` excluded).
    build_seconds : float
        Time to build ``Q`` (0 when a prebuilt one was passed).
    redundant_min_eigenvalue : float
        ``lambda_min(S(y))`` with the redundant multipliers; NaN when not searched.
    redundant_iterations : int
        L-BFGS iterations of that search (0 when not searched).
    method : str
        ``"orthogonality"`` or ``"redundant"``: the multipliers whose bound the verdict used.
    improvement : float
        When the plain test fails: how much two Riemannian Newton steps lower F from the
        candidate. Above the tolerance, the candidate is provably not certifiable (a better
        point exists) and the redundant search is skipped; polish it first.
    """

    objective: float
    candidate_objective: float | None
    min_eigenvalue: float
    eigenvalue_floor: float
    lower_bound: float
    suboptimality_bound: float
    relative_gap: float
    certified: bool
    exact: bool
    gradient_norm: float
    multipliers: FloatArray
    homogenising_multiplier: float
    seconds: float
    build_seconds: float
    redundant_min_eigenvalue: float = float("nan")
    redundant_iterations: int = 0
    method: str = "orthogonality"
    improvement: float = 0.0

    @property
    def verdict(self) -> str:
        """``"certified global"`` or ``"not certified"``."""
        return "certified global" if self.certified else "not certified"

    def summary(self) -> dict[str, Any]:
        """JSON-ready fields (without the multipliers)."""
        return {
            "objective": self.objective,
            "candidate_objective": self.candidate_objective,
            "min_eigenvalue": self.min_eigenvalue,
            "eigenvalue_floor": self.eigenvalue_floor,
            "lower_bound": self.lower_bound,
            "suboptimality_bound": self.suboptimality_bound,
            "relative_gap": self.relative_gap,
            "certified": self.certified,
            "exact": self.exact,
            "verdict": self.verdict,
            "gradient_norm": self.gradient_norm,
            "seconds": self.seconds,
            "build_seconds": self.build_seconds,
            "redundant_min_eigenvalue": (
                None if np.isnan(self.redundant_min_eigenvalue) else self.redundant_min_eigenvalue
            ),
            "redundant_iterations": self.redundant_iterations,
            "method": self.method,
            "improvement": self.improvement,
        }


def _candidate_rotations(candidate: Result | ArrayLike, n_frames: int) -> tuple[FloatArray, float | None]:
    if isinstance(candidate, Result):
        rotations, value = np.asarray(candidate.rotations, float), float(candidate.objective)
    else:
        rotations, value = np.asarray(candidate, float), None
    if rotations.shape != (n_frames, 3, 3):
        raise InputError(f"Expected candidate rotations of shape ({n_frames}, 3, 3), got {rotations.shape}")
    if not np.all(np.isfinite(rotations)):
        raise InputError("candidate rotations must be finite")
    orthogonality = np.abs(np.einsum("kab,kac->kbc", rotations, rotations) - np.eye(3)).max()
    if orthogonality > 1e-6 or np.any(np.linalg.det(rotations) <= 0):
        raise InputError(f"candidate rotations must be rotations (largest |R^T R - I| is {orthogonality:.3g})")
    return project_to_so3(rotations), value


def multipliers(reduced: ReducedProblem, rotations: ArrayLike) -> tuple[FloatArray, float, FloatArray]:
    """``Lambda_k = sym(R_k^T G_k)``, ``mu = (Q r)_h`` and ``Q r`` at the rotations.

    Returns
    -------
    lambdas : ndarray, shape (N, 3, 3)
    mu : float
    qr : ndarray, shape (9N + 1,)
    """
    rot = np.asarray(rotations, dtype=float)
    r = rotation_vector(rot)
    qr = reduced.matrix @ r
    g = rotations_from_vector(qr)  # G_k, unvec column-major
    lam = np.einsum("kab,kac->kbc", rot, g)
    lam = 0.5 * (lam + lam.transpose(0, 2, 1))
    return lam, float(qr[-1]), qr


def _reduced_of(problem: Problem | ReducedProblem) -> tuple[ReducedProblem, float]:
    """The reduced problem (built unless given) and the seconds its build took."""
    if isinstance(problem, ReducedProblem):
        return problem, 0.0
    build = time.perf_counter()
    reduced = reduced_problem(problem)
    return reduced, time.perf_counter() - build


def _certificate_matrix(reduced: ReducedProblem, lam: FloatArray, mu: float) -> FloatArray:
    """``S = Q - blockdiag(Lambda_k kron I_3, mu)``, the certificate matrix."""
    n_frames = reduced.n_frames
    s = reduced.matrix.copy()
    diag = np.zeros_like(s)
    blocks = np.kron(lam, np.eye(3))  # (N, 9, 9): Lambda_k kron I_3
    idx = np.arange(9 * n_frames).reshape(n_frames, 9)
    diag[idx[:, :, None], idx[:, None, :]] = blocks
    diag[-1, -1] = mu
    s -= diag
    return s


def _smallest_eigenvalue(s: FloatArray) -> tuple[float, float]:
    """``lambda_min(S)`` and its rounding floor ``m eps |S|_F``."""
    lam_min = float(eigh(s, eigvals_only=True, subset_by_index=[0, 0], check_finite=False)[0])
    return lam_min, float(s.shape[0] * np.finfo(float).eps * np.linalg.norm(s))


def certify(
    problem: Problem | ReducedProblem,
    candidate: Result | ArrayLike,
    *,
    relative_gap: float = DEFAULT_RELATIVE_GAP,
    redundant: bool = True,
    max_iterations: int = 50,
) -> Certificate:
    """Certify (or fail to certify) a candidate's rotations as the global minimum of F.

    Parameters
    ----------
    problem : Problem or ReducedProblem
        A prebuilt :class:`~formulations.reduced.ReducedProblem` saves building ``Q``.
    candidate : Result or array_like, shape (N, 3, 3)
        A solver's result, or its rotations (re-orthonormalised by SVD).
    relative_gap : float
        ``delta`` of the verdict (see the module docstring).
    redundant : bool
        When the plain test fails, search multipliers of the redundant constraints too.
    max_iterations : int
        L-BFGS iterations of that search.

    Returns
    -------
    Certificate
    """
    if not (np.isfinite(relative_gap) and relative_gap >= 0):
        raise InputError(f"relative_gap must be >= 0, got {relative_gap!r}")
    reduced, build_seconds = _reduced_of(problem)
    start = time.perf_counter()
    n_frames = reduced.n_frames
    rot, candidate_value = _candidate_rotations(candidate, n_frames)
    r = rotation_vector(rot)
    lam, mu, qr = multipliers(reduced, rot)
    lam_min, floor = _smallest_eigenvalue(_certificate_matrix(reduced, lam, mu))
    value = float(r @ qr)
    n_norm = 3 * n_frames + 1  # |r'|^2 for every feasible r'
    lower = value + n_norm * min(0.0, lam_min)
    gap = value - lower
    tolerance = relative_gap * abs(value) + n_norm * floor
    certified = gap <= tolerance
    method, redundant_lam, redundant_iterations, improvement = "orthogonality", float("nan"), 0, 0.0
    if not certified:
        # A candidate that two Newton steps improve by more than the tolerance is provably
        # not within it of the global minimum: no multipliers can certify it, skip the search.
        stepped, _ = polish(reduced, rot, max_iterations=2)
        improvement = max(0.0, value - reduced.value(stepped))
    if redundant and not certified and improvement <= tolerance:
        bound, redundant_lam, redundant_iterations = _redundant_bound(
            reduced, r, qr, max_iterations, tolerance / n_norm
        )
        if bound > lower:
            lower, method = bound, "redundant"
            gap = value - lower
            certified = gap <= tolerance
    # Riemannian gradient: d/d omega_kj of r^T Q r along R_k exp(omega E_j) is 2 <G_k, R_k E_j>.
    grad = 2.0 * np.einsum("kab,kac,jcb->kj", rotations_from_vector(qr), rot, _GENERATORS)
    seconds = time.perf_counter() - start
    return Certificate(
        objective=value,
        candidate_objective=candidate_value,
        min_eigenvalue=lam_min,
        eigenvalue_floor=floor,
        lower_bound=lower,
        suboptimality_bound=gap,
        relative_gap=relative_gap,
        certified=bool(certified),
        exact=bool(lam_min >= -floor or (method == "redundant" and redundant_lam >= -floor)),
        gradient_norm=float(np.linalg.norm(grad)),
        multipliers=lam,
        homogenising_multiplier=mu,
        seconds=seconds,
        build_seconds=build_seconds,
        redundant_min_eigenvalue=redundant_lam,
        redundant_iterations=redundant_iterations,
        method=method,
        improvement=improvement,
    )


def _redundant_bound(
    reduced: ReducedProblem, r: FloatArray, qr: FloatArray, max_iterations: int, eigenvalue_tol: float
) -> tuple[float, float, int]:
    """Search stationary multipliers of all the relaxation's constraints for a PSD ``S(y)``.

    Returns the bound :func:`formulations.sdp.dual_bound` gives at the final ``y``, its
    ``lambda_min`` and the iterations (see the module docstring).
    """
    from scipy.optimize import minimize

    q = reduced.matrix
    n_frames = reduced.n_frames
    cons = relaxation_constraints(n_frames)
    gradients = cons.apply(r)  # column j: A_j r; stationarity is gradients @ y = Q r
    # The constraints of frame k touch only rows 9k..9k+8 of the gradients and the
    # homogenising row h, and the multiplier of X_hh = 1 enters row h alone (A_h r = e_h).
    # So the stationary y are: per frame, a particular solution plus the null space of a
    # 9 x 30 block (batched SVD), and y_h fixed by row h.
    h = cons.size - 1
    frame_of = np.empty(cons.count, dtype=np.int64)
    frame_of[cons.term_constraint] = cons.term_row // 9
    order = np.argsort(frame_of, kind="stable")[:-1].reshape(n_frames, -1)  # (N, 30)
    rows = np.arange(9 * n_frames).reshape(n_frames, 9)
    blocks = gradients[rows[:, :, None], order[:, None, :]]  # (N, 9, 30)
    _, _, vt = np.linalg.svd(blocks, full_matrices=True)
    y0 = np.zeros(cons.count)
    y0[order] = np.einsum("kcr,kr->kc", np.linalg.pinv(blocks), qr[:-1].reshape(n_frames, 9))
    null = vt[:, 9:, :]  # (N, 21, 30), assuming each block has full row rank 9 (else a smaller, still valid search)
    width = null.shape[1]
    basis = np.zeros((cons.count, n_frames * width))
    columns = np.arange(n_frames * width).reshape(n_frames, width)
    basis[order[:, :, None], columns[:, None, :]] = null.transpose(0, 2, 1)
    others = np.arange(cons.count) != cons.count - 1
    y0[-1] = qr[h] - gradients[h, others] @ y0[others]
    basis[-1] = -gradients[h, others] @ basis[others]

    def negative_part(z: FloatArray) -> tuple[float, FloatArray]:
        y = y0 + basis @ z
        w, v = np.linalg.eigh(q - cons.combination(y))
        # Penalise eigenvalues below -eigenvalue_tol / 10: the verdict allows -eigenvalue_tol,
        # and S(y) r = 0 keeps one eigenvalue at zero, so the cone's interior is out of reach.
        neg = np.minimum(w + 0.1 * eigenvalue_tol, 0.0)
        s_neg = (v * neg) @ v.T
        return float(neg @ neg), basis.T @ (-2.0 * cons.adjoint(s_neg))

    found = minimize(negative_part, np.zeros(basis.shape[1]), jac=True, method="L-BFGS-B",
                     options={"maxiter": max_iterations, "gtol": 0.0, "ftol": 0.0})  # fmt: skip
    bound, lam_min = dual_bound(q, cons, y0 + basis @ found.x)
    return bound, lam_min, int(found.nit)


def polish(
    reduced: ReducedProblem,
    rotations: ArrayLike,
    *,
    max_iterations: int = 100,
    gradient_tol: float = 1e-10,
) -> tuple[FloatArray, int]:
    """Riemannian Newton on ``r^T Q r`` over ``SO(3)^N`` from the given rotations.

    Steps ``R_k <- R_k exp([omega_k]_x)`` with ``omega`` from the Levenberg-damped Newton
    system in rotation-vector coordinates (gradient ``2 D^T Q r``, Hessian
    ``2 D^T Q D`` plus the curvature term of ``exp``), accepted only when F decreases, so
    F never increases. Used to bring a candidate that stopped early (for example at the
    alternation's iteration cap) to the stationary point it was heading for, and by the
    multi-start study as a third local solver.

    Parameters
    ----------
    reduced : ReducedProblem
    rotations : array_like, shape (N, 3, 3)
    max_iterations : int
    gradient_tol : float
        Stop when the gradient norm is below ``gradient_tol max|Q_RR|`` (the scale of F's
        dependence on the rotations, which is ``w_r |x|^2`` and can be far below F).

    Returns
    -------
    rotations : ndarray, shape (N, 3, 3)
    iterations : int
    """
    rot = project_to_so3(np.asarray(rotations, dtype=float))
    n_frames = rot.shape[0]
    q = reduced.matrix
    qrr = q[:-1, :-1]
    value = reduced.value(rot)
    gradient_scale = float(np.abs(qrr).max()) or 1.0  # F's sensitivity to the rotations
    damping = 1e-9 * gradient_scale
    sym = np.einsum("jab,lbc->jlac", _GENERATORS, _GENERATORS)
    sym = 0.5 * (sym + sym.transpose(1, 0, 2, 3))  # (E_j E_l + E_l E_j) / 2
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        r = rotation_vector(rot)
        qr = q @ r
        g = rotations_from_vector(qr)  # G_k
        re = np.einsum("kab,jbc->kjac", rot, _GENERATORS)  # R_k E_j, (N, 3, 3, 3)
        d = re.transpose(0, 1, 3, 2).reshape(n_frames, 3, 9)  # vec(R_k E_j), column-major
        grad = 2.0 * np.einsum("kjp,kp->kj", d, qr[:-1].reshape(n_frames, 9)).reshape(-1)
        if np.linalg.norm(grad) <= gradient_tol * gradient_scale:
            break
        dmat = np.zeros((9 * n_frames, 3 * n_frames))
        for j in range(3):  # three generators, not frames
            dmat[np.arange(9 * n_frames), np.repeat(3 * np.arange(n_frames) + j, 9)] = d[:, j, :].reshape(-1)
        hess = 2.0 * dmat.T @ qrr @ dmat
        curvature = 2.0 * np.einsum("kab,kac,jlcb->kjl", g, rot, sym)
        blocks = np.arange(3 * n_frames).reshape(n_frames, 3)
        hess[blocks[:, :, None], blocks[:, None, :]] += curvature
        hess = 0.5 * (hess + hess.T)
        accepted = False
        for _ in range(30):
            try:
                step = -np.linalg.solve(hess + damping * np.eye(3 * n_frames), grad)
            except np.linalg.LinAlgError:
                damping *= 10.0
                continue
            trial = rot @ so3.exp(step.reshape(n_frames, 3))
            trial_value = reduced.value(trial)
            if trial_value <= value:
                rot, value, accepted = trial, trial_value, True
                damping = max(damping / 10.0, 1e-12)
                break
            damping *= 10.0
        if not accepted:
            break
    return rot, iterations


def solve_polish(
    problem: Problem,
    *,
    initial: Any = None,
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int | None = None,
    track_objective: bool = True,
) -> Result:
    """:func:`polish` as a registered solver: Riemannian Newton on ``r^T Q r`` from ``initial``.

    The start's rotations come from :func:`~pm3opt.alternation.initial_pose` (identity
    rotations for the default PM3 start); ``(Y, T)`` are the minimisers for the polished
    rotations. ``tol`` is not used (the stopping rule is :func:`polish`'s gradient test)
    and ``track_objective`` has nothing to track; ``max_iterations`` defaults to 100.
    """
    del tol, track_objective  # the contract's options that do not apply here
    start = time.perf_counter()
    rotations, _, start_name = initial_pose(problem, initial)
    reduced = reduced_problem(problem)
    polished, iterations = polish(reduced, rotations, max_iterations=100 if max_iterations is None else max_iterations)
    points, translations = reduced.minimiser(polished)
    value = objective(problem, points, polished, translations)
    return build_result(
        "polish", points, polished, translations, objective=value, iterations=iterations, started=start,
        log=(f"start: {start_name}", f"Riemannian Newton on r^T Q r, {iterations} iterations"),
    )  # fmt: skip


def certify_rotations(
    problem: Problem, rotations: ArrayLike, *, polish_first: bool = False, relative_gap: float = DEFAULT_RELATIVE_GAP
) -> tuple[Certificate, ReducedProblem, FloatArray, float]:
    """Eliminate Y and T, optionally polish the rotations, and certify them (``pm3opt certify``).

    Returns
    -------
    certificate : Certificate
    reduced : ReducedProblem
    rotations : ndarray, shape (N, 3, 3)
        The certified rotations (polished when asked).
    build_seconds : float
        Time to build the reduced problem.
    """
    tic = time.perf_counter()
    reduced = reduced_problem(problem)
    build_seconds = time.perf_counter() - tic
    rot = np.asarray(rotations, dtype=float)
    if polish_first:
        rot, _ = polish(reduced, rot)
    return certify(reduced, rot, relative_gap=relative_gap), reduced, rot, build_seconds


@dataclass(frozen=True, eq=False)
class SDPCheck:
    """The SDP bound on the first frames and the candidate's objective there (:func:`sdp_check`).

    Attributes
    ----------
    frames : int
    bound : SDPBound
    candidate_objective : float
        ``r^T Q r`` of the candidate cut to ``frames`` (polished there when cut).
    gap : float
        ``candidate_objective - bound.bound``.
    cut : bool
        Whether the problem was cut (fewer frames than it has).
    """

    frames: int
    bound: Any
    candidate_objective: float
    gap: float
    cut: bool

    def summary(self) -> dict[str, Any]:
        """The JSON fields of ``pm3opt certify --sdp-frames``."""
        b = self.bound
        return {
            "sdp_frames": self.frames,
            "sdp_bound": b.bound,
            "sdp_gap": self.gap,
            "sdp_rank": b.rank,
            "sdp_status": b.status,
            "sdp_seconds": b.seconds,
            "sdp_candidate_objective": self.candidate_objective,
        }


def sdp_check(problem: Problem, reduced: ReducedProblem, rotations: ArrayLike, frames: int) -> SDPCheck:
    """Shor's relaxation on the first ``frames`` frames and the candidate's gap to its bound.

    When the problem is cut, the candidate's rotations are cut too and polished there (the
    cut problem's own local minimum near the candidate).
    """
    from .sdp import first_frames, sdp_bound

    cut = frames < problem.n_frames
    sub_reduced = reduced_problem(first_frames(problem, frames)) if cut else reduced
    bound = sdp_bound(sub_reduced)
    sub_rotations = np.asarray(rotations, dtype=float)[:frames]
    if cut:
        sub_rotations, _ = polish(sub_reduced, sub_rotations)
    value = sub_reduced.value(sub_rotations)
    return SDPCheck(frames, bound, value, value - bound.bound, cut)
