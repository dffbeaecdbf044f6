"""Per-frame uncertainty of a solution: the inverse Hessian at the optimum, in O(N).

When a model's objective is ``sigma_d^2`` times twice a negative log-posterior (the
statistical model of :mod:`pm3opt.statistical`; for the paper's F, ``sigma_d`` estimated from
the residuals gives the same reading), the Laplace approximation of the posterior at a
minimum has covariance

    Cov(Y, w, T) = sigma_d^2 H^{-1},      H = Hessian of F / 2,

with ``w`` the rotation increment ``R_k -> R_k Exp(w_k)`` of the fast solver
(:class:`pm3opt.fast.JointHessian`, exact second-order rotation terms). Ordered frame by
frame, ``H`` is block tridiagonal (blocks of ``m = 3 n + 6``), and only the diagonal
blocks of ``H^{-1}`` are needed: the selected inversion of a block-tridiagonal matrix
(the Rauch–Tung–Striebel recursion),

    S_1 = D_1,   S_k = D_k - U_{k-1}^T S_{k-1}^{-1} U_{k-1}                (forward)
    C_N = S_N^{-1},   C_k = S_k^{-1} + S_k^{-1} U_k C_{k+1} U_k^T S_k^{-1}   (backward)

gives them in ``O(N m^3)`` (``D_k`` the diagonal, ``U_k = H[k, k+1]`` the upper blocks).
The pose part of ``C_k`` (its last six rows and columns) is the marginal covariance of
``(w_k, T_k)``; the rotation is reported about the patient axes, ``R_k w_k``. If the exact
Hessian is not positive definite at the returned point (a solver stopped short of a
minimum), the Gauss–Newton Hessian is used instead.

The Laplace covariance is the posterior's; the error of one estimate of a fixed motion is
the noise part plus the priors' bias. :func:`covariance_parts` splits it for study (the
sandwich variance ``sigma_d^2 H^-1 M H^-1`` over the 2D noise, by a central difference
of two more selected inversions, and the priors' pull ``H^-1 g_prior``), and
:func:`learnt_mean_covariances` adds the uncertainty of the priors' learnt means (the
arrow Hessian with the means as six more unknowns); all O(N). The statistical model's
reported sd come from :func:`pm3opt.statistical.reported_standard_deviations`: the
Hessian with the Cauchy loss's curvature (:func:`robust_curvature_blocks`), a per-frame
Birge widening and the calibration of
:func:`pm3opt.statistical.calibrated_standard_deviations` (docs/accuracy.md, "Per-frame
uncertainty" and "Calibration, re-chosen on seeded tuning arcs", say what was kept and why).
"""

from __future__ import annotations

import numpy as np
from numpy.linalg import LinAlgError
from numpy.typing import NDArray

from .blocktridiag import block_tridiagonal_inverse_diagonal, single_threaded_blas, solve_block_tridiagonal
from .errors import InputError
from .model import ray_residuals_mm
from .problem import Problem
from .result import Result

__all__ = [
    "block_tridiagonal_inverse_diagonal",
    "covariance_parts",
    "covariance_standard_deviations",
    "learnt_mean_covariances",
    "pose_covariance_pair",
    "pose_covariances",
    "pose_standard_deviations",
    "robust_curvature_blocks",
]

FloatArray = NDArray[np.float64]


def _hessian_blocks(problem: Problem, result: Result) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Gradient (N, m), diagonal (N, m, m) and upper (N - 1, m, m) blocks of ``H``, and a check that it is
    positive definite: the exact Hessian, else the Gauss–Newton one. Raises InputError when neither is."""
    from .fast import JointHessian

    for exact in (True, False):
        hessian = JointHessian(problem, exact=exact)
        grad, diagonal = hessian.gradient_and_blocks(result.points_mm, result.rotations, result.translations_mm)
        upper = hessian.upper_blocks() if problem.n_frames > 1 else np.zeros((0, hessian.block, hessian.block))
        try:
            with single_threaded_blas():  # N small matrices: threads only add overhead
                inverse = block_tridiagonal_inverse_diagonal(diagonal, upper)
        except LinAlgError:
            continue
        return grad, diagonal, upper, inverse
    raise InputError("the Hessian is singular at this solution: no per-frame uncertainty")


def _to_patient_axes(result: Result, blocks: FloatArray) -> FloatArray:
    """Pose covariances (N, 6, 6) in ``(w, T)`` with ``w`` the body increment -> rotations about the patient axes."""
    rot = np.zeros((blocks.shape[0], 6, 6))
    rot[:, :3, :3] = result.rotations  # w (body) -> R w (patient axes)
    rot[:, 3:, 3:] = np.eye(3)
    return np.asarray(rot @ blocks @ rot.transpose(0, 2, 1))


def pose_covariances(
    problem: Problem, result: Result, noise_mm: float, point_blocks: FloatArray | None = None
) -> FloatArray:
    """Marginal covariances of each frame's pose (the Laplace posterior ``sigma_d^2 H^-1``), shape (N, 6, 6).

    Order ``(rot_lr, rot_ap, rot_si)`` in rad (a small rotation about the patient axes)
    then ``(t_lr, t_ap, t_si)`` in mm.

    Parameters
    ----------
    problem : Problem
        The problem ``result`` minimises.
    result : Result
    noise_mm : float
        ``sigma_d``.
    point_blocks : ndarray, shape (N, n, 3, 3), optional
        Added to the Hessian's per-point blocks (:func:`robust_curvature_blocks`); the exact
        (else Gauss–Newton) Hessian alone when None.
    """
    return pose_covariance_pair(problem, result, noise_mm, point_blocks)[1]


def pose_covariance_pair(
    problem: Problem, result: Result, noise_mm: float, point_blocks: FloatArray | None
) -> tuple[FloatArray, FloatArray]:
    """:func:`pose_covariances` without and with ``point_blocks`` (the same when None), from one Hessian."""
    _check_noise(noise_mm)
    a = 3 * problem.n_points
    _, diagonal, upper, inverse = _hessian_blocks(problem, result)
    plain = float(noise_mm) ** 2 * _to_patient_axes(result, inverse[:, a:, a:])
    if point_blocks is None:
        return plain, plain
    try:
        with single_threaded_blas():
            corrected = block_tridiagonal_inverse_diagonal(_on_points(diagonal, point_blocks), upper)
    except LinAlgError:
        return plain, plain  # the correction made H indefinite: keep the fixed-weight Hessian's inverse
    return plain, float(noise_mm) ** 2 * _to_patient_axes(result, corrected[:, a:, a:])


def _check_noise(noise_mm: float) -> None:
    if not (np.isfinite(noise_mm) and noise_mm > 0):
        raise InputError(f"noise_mm must be positive, got {noise_mm!r}")


def pose_standard_deviations(problem: Problem, result: Result, noise_mm: float) -> FloatArray:
    """Per-frame standard deviations of the Laplace posterior in the contract's column order, shape (N, 6).

    ``t_lr_sd_mm, t_ap_sd_mm, t_si_sd_mm, rot_lr_sd_deg, rot_ap_sd_deg, rot_si_sd_deg``
    (the rotations as small angles about the patient axes).
    """
    return covariance_standard_deviations(pose_covariances(problem, result, noise_mm))


def covariance_standard_deviations(covariances: FloatArray) -> FloatArray:
    """Pose covariances (N, 6, 6) in :func:`pose_covariances`' order -> sd in the contract's order (N, 6)."""
    var = np.einsum("kaa->ka", covariances)
    sd = np.sqrt(np.maximum(var, 0.0))
    return np.concatenate([sd[:, 3:], np.degrees(sd[:, :3])], axis=1)


def robust_curvature_blocks(problem: Problem, result: Result, scale_mm: float) -> FloatArray:
    """The Cauchy loss's curvature in place of its IRLS weight, as per-point corrections (N, n, 3, 3) of ``H``.

    The data term ``d_ki |P_ki (y_ki - s_k)|^2`` of the fixed-weight problem stands for the
    robust loss ``2 rho(r_ki)``, ``rho(r) = c^2 / 2 log(1 + r^2 / c^2)`` (``c = scale_mm``,
    the robust threshold times ``sigma_d``), whose IRLS weight is ``w = rho'(r) / r =
    1 / (1 + r^2 / c^2)``. The Hessian of ``rho(|P v|)`` is ``w P + (rho'' - w) n n^T``
    (``n`` the unit residual), ``rho'' = (1 - r^2 / c^2) / (1 + r^2 / c^2)^2``, below ``w``
    along the residual for every ``r > 0``. Returned: that Hessian, ``rho''`` clipped at 0
    (a positive semi-definite term), minus the problem's ``d_ki P_ki``, on the detected rays.
    """
    _check_noise(scale_mm)
    u = problem.directions
    perp = ray_residuals_mm(problem, result.points_mm)
    r2 = np.einsum("kia,kia->ki", perp, perp)
    q = r2 / float(scale_mm) ** 2
    weight = 1.0 / (1.0 + q)
    curvature = np.maximum((1.0 - q) / (1.0 + q) ** 2, 0.0)
    unit = perp / np.sqrt(np.maximum(r2, 1e-300))[..., None]
    projector = np.eye(3) - np.einsum("kia,kib->kiab", u, u)
    blocks = (weight - problem.data_weights)[..., None, None] * projector
    blocks += (curvature - weight)[..., None, None] * np.einsum("kia,kib->kiab", unit, unit)
    used = problem.mask & (problem.data_weights > 0)
    return np.where(used[..., None, None], blocks, 0.0)


def _data_projectors(problem: Problem, power: float) -> FloatArray:
    """``d_ki^power (I - u_ki u_ki^T)`` on the detected rays, shape (N, n, 3, 3)."""
    u = problem.directions
    weights = np.where(problem.mask, problem.data_weights, 0.0) ** power
    return weights[..., None, None] * (np.eye(3) - np.einsum("kia,kib->kiab", u, u))


def _on_points(blocks: FloatArray, point_blocks: FloatArray) -> FloatArray:
    """Frame blocks (N, m, m) plus per-point 3x3 blocks (N, n, 3, 3) on their y-y diagonal."""
    out = blocks.copy()
    for i in range(point_blocks.shape[1]):  # the few points, not the frames
        out[:, 3 * i : 3 * i + 3, 3 * i : 3 * i + 3] += point_blocks[:, i]
    return out


def covariance_parts(problem: Problem, result: Result, noise_mm: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The Laplace covariance, the sandwich variance and the prior's pull per frame, about the patient axes.

    Returns ``(laplace, variance, pull)``: (N, 6, 6), (N, 6, 6), (N, 6), in
    :func:`pose_covariances`' order and units. ``variance`` is the estimate's covariance over
    the 2D noise alone, ``sigma_d^2 (H^-1 M H^-1)_kk`` with ``M = sum d_ki^2 P_ki`` (the data
    gradient's covariance under the robust weights ``d_ki``; the other terms are fixed
    penalties), from ``d/dt (H + t M)^-1 = -(H + t M)^-1 M (H + t M)^-1`` by a central
    difference of two more selected inversions (O(N)). ``pull`` is ``H^-1 g``, ``g`` the
    gradient of the prior terms (random walk and the virtual points' Gaussian; not the
    rigid term, which rigid markers satisfy) at the solution: the Newton step that takes the
    priors' pull out, the plug-in estimate of the estimate's bias from the priors.
    """
    _check_noise(noise_mm)
    a = 3 * problem.n_points
    grad, diagonal, upper, inverse = _hessian_blocks(problem, result)
    noise = _data_projectors(problem, 2.0)
    step = VARIANCE_STEP
    with single_threaded_blas():
        lower = block_tridiagonal_inverse_diagonal(_on_points(diagonal, -step * noise), upper)
        higher = block_tridiagonal_inverse_diagonal(_on_points(diagonal, step * noise), upper)
        prior = _prior_gradient(problem, result, grad)
        pull = solve_block_tridiagonal(diagonal, upper, prior)[:, a:]
    variance = (lower - higher)[:, a:, a:] / (2.0 * step)
    noise2 = float(noise_mm) ** 2
    pull = np.concatenate([np.einsum("kab,kb->ka", result.rotations, pull[:, :3]), pull[:, 3:]], axis=1)
    return noise2 * _to_patient_axes(result, inverse[:, a:, a:]), noise2 * _to_patient_axes(result, variance), pull


#: Relative step of the central difference in :func:`covariance_parts` (the data's share of ``H`` is
#: changed by this fraction: truncation error about its square, well below the sd's own precision).
VARIANCE_STEP = 1e-3


def _prior_gradient(problem: Problem, result: Result, grad: FloatArray) -> FloatArray:
    """The gradient of ``F / 2``'s prior terms (N, m): the total minus the data and rigid terms, on the points."""
    y = result.points_mm
    data = np.einsum("kiab,kib->kia", _data_projectors(problem, 1.0), y - problem.sources_mm[:, None, :])
    rigid = y - np.einsum("kab,ib->kia", result.rotations, problem.reference_mm) - result.translations_mm[:, None]
    out = np.zeros_like(grad)
    a = 3 * problem.n_points
    out[:, :a] = grad[:, :a] - (data + problem.rigid_weight * rigid).reshape(problem.n_frames, a)
    return out


def _mean_jacobians(problem: Problem) -> tuple[FloatArray, FloatArray] | None:
    """``J_i`` (n, 3, 6) and ``G = d g / d theta`` (N, m, 6), ``theta`` a common shift and turn of the prior means.

    Shifting the means ``mu_i`` of the motion prior by ``delta + phi x (mu_i - p)`` (``p`` their
    average: any pivot spans the same six directions) changes the gradient of ``F / 2`` on
    ``y_ki`` by ``-Lambda_i J_i`` with ``J_i = [I, -[mu_i - p]x]``, the same in every frame.
    None without a motion prior.
    """
    from .so3 import hat

    mean, precision = problem.motion_prior_mean_mm, problem.motion_prior_precision
    if mean is None or precision is None:
        return None
    carried = np.any(precision != 0.0, axis=(1, 2))
    pivot = mean[carried].mean(axis=0)
    jac = np.concatenate([np.broadcast_to(np.eye(3), (mean.shape[0], 3, 3)), -hat(mean - pivot)], axis=2)
    columns = -(precision @ jac).reshape(3 * problem.n_points, 6)  # (3n, 6)
    out = np.zeros((problem.n_frames, 3 * problem.n_points + 6, 6))
    out[:, : 3 * problem.n_points] = columns
    return jac, out


def learnt_mean_covariances(problem: Problem, result: Result, noise_mm: float) -> FloatArray | None:
    """The pose covariance the learnt means of the priors add, shape (N, 6, 6), or None without a motion prior.

    The priors' means (the pose Gaussian's ``m`` and the rotation's ``R_bar``, learnt from the
    same arc) are read as six more unknowns ``theta`` with a flat prior: the Laplace
    covariance of ``(x, theta)`` has the arrow Hessian ``[[H, G], [G^T, H_tt]]``, and the
    marginal covariance of the frames' unknowns is
    ``H^-1 + (H^-1 G) S^-1 (H^-1 G)^T``, ``S = H_tt - G^T H^-1 G`` (six banded solves, O(N)).
    This returns ``sigma_d^2`` times the second term's pose blocks, about the patient axes.
    """
    _check_noise(noise_mm)
    parts = _mean_jacobians(problem)
    if parts is None:
        return None
    jac, cross = parts
    _, diagonal, upper, _ = _hessian_blocks(problem, result)
    precision = problem.motion_prior_precision
    assert precision is not None
    h_tt = problem.n_frames * np.einsum("iba,ibc,icd->ad", jac, precision, jac)  # N sum_i J_i^T Lambda_i J_i
    with single_threaded_blas():
        solved = np.stack([solve_block_tridiagonal(diagonal, upper, cross[..., c]) for c in range(6)], axis=2)
    schur = h_tt - np.einsum("kac,kad->cd", cross, solved)
    pose = solved[:, 3 * problem.n_points :]  # (N, 6, 6): (w, T) rows, theta columns
    try:
        extra = pose @ np.linalg.solve(0.5 * (schur + schur.T), pose.transpose(0, 2, 1))
    except LinAlgError:
        return None
    return float(noise_mm) ** 2 * _to_patient_axes(result, 0.5 * (extra + extra.transpose(0, 2, 1)))


#: Frames whose data-only variance of a component exceeds this multiple of the arc's median
#: (too few detections) are left out of :func:`prior_misfit_variance` for that component.
MISFIT_WEAK_RATIO = 100.0

#: :func:`prior_misfit_variance` keeps a component's estimate only above this many of its standard errors.
MISFIT_SIGNIFICANCE = 2.0


def _sd_order(covariances: FloatArray) -> FloatArray:
    """Diagonals of pose covariances (N, 6, 6) in the contract's sd order: t (mm^2), then rotations (deg^2)."""
    diag = np.diagonal(covariances, axis1=1, axis2=2)
    return np.concatenate([diag[:, 3:], diag[:, :3] * np.degrees(1.0) ** 2], axis=1)


def data_only_poses(
    problem: Problem, rotations: FloatArray, translations_mm: FloatArray, iterations: int = 3
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Each frame's rigid pose from its own rays alone (no prior), by Gauss-Newton from a given pose.

    Minimises ``sum_i d_ki |P_ki (R_k x_i + T_k - s_k)|^2`` per frame (batched), the pose
    perturbed as ``R -> Exp(w) R``, ``T -> T + t`` (rotations about the patient axes, as
    :func:`pose_covariances`). Returns the rotations (N, 3, 3), translations (N, 3) and the
    information ``J_k = sum_i d_ki G_ki^T P_ki G_ki`` (N, 6, 6) at the result (``G = [-[R x]_x,
    I]``; the data-only covariance is ``sigma_d^2 J_k^{-1}``). Started near the optimum (a
    model's solution) a few steps reach it to second order in the distance.
    """
    from .bound import _pose_jacobian
    from .model import ray_projectors
    from .so3 import exp

    rot, trans = np.array(rotations, dtype=float), np.array(translations_mm, dtype=float)
    proj = ray_projectors(problem)
    ridge = 1e-12 * np.eye(6)
    info = np.zeros((problem.n_frames, 6, 6))
    for _ in range(iterations + 1):
        moved = np.einsum("kab,ib->kia", rot, problem.reference_mm)
        jac = _pose_jacobian(problem.reference_mm, rot)
        resid = moved + trans[:, None, :] - problem.sources_mm[:, None, :]
        info = np.einsum("kiax,kiab,kiby->kxy", jac, proj, jac)
        if _ == iterations:
            break
        grad = np.einsum("kiax,kiab,kib->kx", jac, proj, resid)
        scale = np.trace(info, axis1=1, axis2=2)[:, None, None] + 1.0
        step = -np.linalg.solve(info + ridge * scale, grad[..., None])[..., 0]
        rot = np.einsum("kab,kbc->kac", exp(step[:, :3]), rot)
        trans = trans + step[:, 3:]
    return rot, trans, info


def prior_misfit_variance(data_problem: Problem, problem: Problem, result: Result, noise_mm: float) -> FloatArray:
    """The priors' bias on this arc as a variance per pose component, shape (6,) (mm^2, deg^2; sd order).

    ``z_k`` is each frame's pose from its own rays alone (:func:`data_only_poses` on
    ``data_problem``: the rays, reference points and robust weights of the data, started at
    ``result``), covariance ``C_k = sigma_d^2 J_k^{-1}``; ``x_k`` the model's solution
    ``result`` of ``problem``, Laplace covariance ``P_k`` (:func:`pose_covariances`). Per
    frame, to first order, ``x_k = P_k C_k^{-1} z_k + (I - P_k C_k^{-1}) mu_k`` (``mu_k`` what
    the priors predict) shrinks ``z_k`` toward the priors, so that for one fixed motion
    ``d_k = z_k - x_k`` has covariance ``V_k = (C_k - P_k) C_k^{-1} (C_k - P_k)`` from the
    noise, plus ``b_k b_k^T`` from the bias ``b_k`` the priors put on ``x_k``. The mean over
    frames of ``d_kc^2 - V_k,cc`` estimates the mean ``b_kc^2`` of component ``c``: an arc
    whose motion the priors describe gets about zero, one they over-smooth a positive
    variance. Kept only where it exceeds :data:`MISFIT_SIGNIFICANCE` standard errors (its
    scatter over the frames used), else 0; frames with fewer than three detections, or a
    data-only variance above :data:`MISFIT_WEAK_RATIO` times the median, are left out.
    Exact rays give ``d = V = 0``: no widening.
    """
    from .so3 import log

    _check_noise(noise_mm)
    rot, trans, info = data_only_poses(data_problem, result.rotations, result.translations_mm)
    used = data_problem.mask & (data_problem.data_weights > 0)
    seen = used.sum(axis=1) >= 3
    data_cov = np.zeros(info.shape)
    data_cov[seen] = float(noise_mm) ** 2 * np.linalg.inv(info[seen])
    model_cov = pose_covariances(problem, result, noise_mm)
    gap = data_cov[seen] - model_cov[seen]
    noise_part = _sd_order(gap @ np.linalg.solve(data_cov[seen], gap))
    diff = np.concatenate(
        [trans - result.translations_mm, np.degrees(log(np.einsum("kab,kcb->kac", rot, result.rotations)))], axis=1
    )[seen]
    data_var = _sd_order(data_cov[seen])
    frames = data_var <= MISFIT_WEAK_RATIO * np.median(data_var, axis=0)
    out = np.zeros(6)
    for c in range(6):
        excess = (diff[:, c] ** 2 - noise_part[:, c])[frames[:, c]]
        if excess.size < 3:
            continue
        mean, error = float(np.mean(excess)), float(np.std(excess)) / np.sqrt(excess.size)
        out[c] = mean if mean > MISFIT_SIGNIFICANCE * error else 0.0
    return out


def frame_jitter_variance(data_problem: Problem, problem: Problem, result: Result, noise_mm: float) -> FloatArray:
    """Per frame and pose component, the variance of an error common to the frame's rays, shape (N, 6).

    An identification error shared by all ends of a frame (a common shift of the found
    ends) moves the pose and leaves no residual, so ``sigma_d`` (read from the residuals)
    does not see it. It shows across frames: each frame's pose from its own rays alone
    (:func:`data_only_poses`, ``z_k``, covariance ``C_k``) jitters about the motion by more
    than ``C_k``. For a motion that persists from frame to frame plus white errors of
    variance ``v_c``, the steps ``dz_k = z_{k+1} - z_k`` have ``E dz_k,c dz_{k+1},c = -v_c``
    (the lag-one moment, as :func:`pm3opt.statistical.rotation_step_variance` reads it); the
    excess ``tau_c^2 = v_c - mean_k C_k,cc`` is kept where it exceeds
    :data:`MISFIT_SIGNIFICANCE` standard errors (of the mean of the products), else 0. A
    persistent motion makes the lag-one product positive, so the estimate errs low. Frame
    ``k``'s model estimate follows that error by ``P_k,cc / C_k,cc`` (its Laplace variance over
    the data-only one, at most 1): the variance added is ``tau_c^2 (P_k,cc / C_k,cc)^2``.
    Frames with fewer than three detections are left out of the estimate and get none.
    Exact rays give ``z = x``... and no jitter: zeros.
    """
    from .so3 import log

    _check_noise(noise_mm)
    rot, trans, info = data_only_poses(data_problem, result.rotations, result.translations_mm)
    used = data_problem.mask & (data_problem.data_weights > 0)
    seen = used.sum(axis=1) >= 3
    out = np.zeros((data_problem.n_frames, 6))
    if int(seen.sum()) < 4:
        return out
    data_var = np.zeros((data_problem.n_frames, 6))
    data_var[seen] = _sd_order(float(noise_mm) ** 2 * np.linalg.inv(info[seen]))
    model_var = _sd_order(pose_covariances(problem, result, noise_mm))
    steps = np.concatenate(
        [np.diff(trans, axis=0), np.degrees(log(np.einsum("kab,kcb->kac", rot[1:], rot[:-1])))], axis=1
    )
    pair = seen[:-2] & seen[1:-1] & seen[2:]
    if int(pair.sum()) < 3:
        return out
    products = -(steps[:-1] * steps[1:])[pair]
    mean, error = products.mean(axis=0), products.std(axis=0) / np.sqrt(products.shape[0])
    excess = mean - data_var[seen].mean(axis=0)
    tau2 = np.where(excess > MISFIT_SIGNIFICANCE * error, excess, 0.0)
    share = np.zeros_like(model_var)
    share[seen] = np.clip(model_var[seen] / data_var[seen], 0.0, 1.0)
    out[seen] = tau2 * share[seen] ** 2
    return out
