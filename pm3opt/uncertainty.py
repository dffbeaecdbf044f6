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
"""

from __future__ import annotations

import numpy as np
from numpy.linalg import LinAlgError
from numpy.typing import NDArray

from .blocktridiag import block_tridiagonal_inverse_diagonal, single_threaded_blas
from .errors import InputError
from .problem import Problem
from .result import Result

__all__ = ["block_tridiagonal_inverse_diagonal", "pose_covariances", "pose_standard_deviations"]

FloatArray = NDArray[np.float64]


def pose_covariances(problem: Problem, result: Result, noise_mm: float) -> FloatArray:
    """Marginal covariances of each frame's pose, shape (N, 6, 6).

    Order ``(rot_lr, rot_ap, rot_si)`` in rad (a small rotation about the patient axes)
    then ``(t_lr, t_ap, t_si)`` in mm.

    Parameters
    ----------
    problem : Problem
        The problem ``result`` minimises.
    result : Result
    noise_mm : float
        ``sigma_d``.
    """
    from .fast import JointHessian

    if not (np.isfinite(noise_mm) and noise_mm > 0):
        raise InputError(f"noise_mm must be positive, got {noise_mm!r}")
    a = 3 * problem.n_points
    blocks = None
    for exact in (True, False):
        hessian = JointHessian(problem, exact=exact)
        _, diagonal = hessian.gradient_and_blocks(result.points_mm, result.rotations, result.translations_mm)
        upper = hessian.upper_blocks() if problem.n_frames > 1 else np.zeros((0, hessian.block, hessian.block))
        try:
            with single_threaded_blas():  # N small matrices: threads only add overhead
                blocks = block_tridiagonal_inverse_diagonal(diagonal, upper)[:, a:, a:]
            break
        except LinAlgError:
            continue
    if blocks is None:
        raise InputError("the Hessian is singular at this solution: no per-frame uncertainty")
    rot = np.zeros((problem.n_frames, 6, 6))
    rot[:, :3, :3] = result.rotations  # w (body) -> R w (patient axes)
    rot[:, 3:, 3:] = np.eye(3)
    return float(noise_mm) ** 2 * (rot @ blocks @ rot.transpose(0, 2, 1))


def pose_standard_deviations(problem: Problem, result: Result, noise_mm: float) -> FloatArray:
    """Per-frame standard deviations in the contract's column order, shape (N, 6).

    ``t_lr_sd_mm, t_ap_sd_mm, t_si_sd_mm, rot_lr_sd_deg, rot_ap_sd_deg, rot_si_sd_deg``
    (the rotations as small angles about the patient axes).
    """
    var = np.einsum("kaa->ka", pose_covariances(problem, result, noise_mm))
    sd = np.sqrt(np.maximum(var, 0.0))
    return np.concatenate([sd[:, 3:], np.degrees(sd[:, :3])], axis=1)
