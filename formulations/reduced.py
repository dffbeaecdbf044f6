"""The reduced problem: F as a quadratic form in the rotations alone.

For fixed rotations ``R_k`` the objective (docs: formulation, "The objective", with the
problem's optional ``data_weights`` ``d_ki``, ``interval_weights`` ``c_k`` and
``temporal_axis_weights`` ``a_j``)

    F(Y, R, T) =   sum d_ki m_ki |P_ki (y_ki - s_k)|^2
                 + w_t sum_k c_k sum_i sum_j a_j (y_{k+1,ij} - y_kij)^2
                 + w_r sum |y_ki - R_k x_i - T_k|^2

is a convex quadratic in ``(Y, T)``, and ``R_k`` enters it linearly through
``R_k x_i = (x_i^T kron I_3) vec R_k`` (``vec`` stacks columns). Minimising over Y and
then over T in closed form leaves

    min_{Y, T} F(Y, R, T) = r^T Q r,     r = (vec R_1, ..., vec R_N, 1),

with a symmetric ``Q`` of size ``9N + 1`` (the last entry homogenises the linear and
constant parts). The joint problem is then the QCQP ``min r^T Q r`` over
``R_k in SO(3)`` (docs: certificate).

Construction
------------
Write ``u = (vec R_1..vec R_N, T_1..T_N)`` and, for point i, ``W_i = J_i u`` the stacked
``R_k x_i + T_k`` (3N). The Y-subproblem of point i is

    y_i^T H_i y_i - 2 (g_i + w_r J_i u)^T y_i + c_i + w_r |J_i u|^2,

with ``H_i = K_i + w_r I``, ``K_i = M_i + w_t L_w`` (``M_i = blockdiag_k(d_ki m_ki P_ki)``,
``L_w`` the weighted path Laplacian), ``g_i = stack_k(d_ki m_ki P_ki s_k)`` and
``c_i = sum_k d_ki m_ki s_k^T P_ki s_k``. The optional motion prior
``sum_k (y_ki - mu_i)^T Lambda_i (y_ki - mu_i)`` (quadratic in Y, free of R) adds
``Lambda_i`` to every diagonal block of ``K_i``, ``Lambda_i mu_i`` to ``g_i`` and
``N mu_i^T Lambda_i mu_i`` to ``c_i``. Its minimum over ``y_i`` is

    u^T [w_r J_i^T K_i H_i^{-1} J_i] u - 2 w_r u^T J_i^T H_i^{-1} g_i + c_i - g_i^T H_i^{-1} g_i

(``w_r J^T J - w_r^2 J^T H^{-1} J = w_r J^T K H^{-1} J`` because ``K`` and ``H^{-1}``
commute; this form avoids the cancellation of the first when ``w_r`` dominates).
``H_i^{-1}`` is applied by one banded Cholesky of the Y-system (the same block-tridiagonal
matrix as :class:`pm3opt.ystep.YStep`, three super-diagonals) with ``12N + 1`` right-hand
sides; T is then eliminated by a dense ``3N x 3N`` Cholesky (Schur complement).

Structure
---------
``Q`` is *not* block-banded in frames: ``H_i^{-1}`` of the block-tridiagonal Y-system is
dense (its entries decay with the frame distance at a rate set by ``w_t`` against the
data and rigid weights), and eliminating the translations couples all frames again.
What structure there is: ``Q`` is the Schur complement of a block-tridiagonal
(plus one dense homogenising row) matrix, so it is built from banded solves in
``O(n N^2)`` and stored dense (``(9N + 1)^2`` numbers, 1 MB at N = 40). See
:func:`band_fraction` for the measured decay.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve, cho_solve_banded
from scipy.sparse import csr_matrix

from pm3opt.errors import InputError, SolverError
from pm3opt.model import ray_projectors
from pm3opt.problem import Problem
from pm3opt.so3 import project as project_to_so3
from pm3opt.ystep import YStep

__all__ = ["ReducedProblem", "band_fraction", "project_to_so3", "reduced_problem", "rotation_vector"]

FloatArray = NDArray[np.float64]


def rotation_vector(rotations: ArrayLike) -> FloatArray:
    """``r = (vec R_1, ..., vec R_N, 1)``, column-major ``vec``, shape (9N + 1,).

    Parameters
    ----------
    rotations : array_like, shape (N, 3, 3)
    """
    r = np.asarray(rotations, dtype=float)
    if r.ndim != 3 or r.shape[1:] != (3, 3):
        raise InputError(f"Expected rotations of shape (N, 3, 3), got {r.shape}")
    return np.concatenate([r.transpose(0, 2, 1).reshape(-1), [1.0]])


def rotations_from_vector(vector: ArrayLike) -> FloatArray:
    """Inverse of :func:`rotation_vector` (ignores the homogenising entry), shape (N, 3, 3)."""
    v = np.asarray(vector, dtype=float)
    return v[:-1].reshape(-1, 3, 3).transpose(0, 2, 1)


@dataclass(frozen=True, eq=False)
class ReducedProblem:
    """``Q`` of ``min_{Y,T} F = r^T Q r`` and what is needed to recover ``(Y, T)``.

    Attributes
    ----------
    problem : Problem
    matrix : ndarray, shape (9N + 1, 9N + 1)
        ``Q``, symmetric, in ``r = (vec R_1, ..., vec R_N, 1)``.
    translation_map : ndarray, shape (3N, 9N + 1)
        ``T* = translation_map @ r``: the minimising translations for the rotations in r.
    """

    problem: Problem
    matrix: FloatArray
    translation_map: FloatArray

    @property
    def n_frames(self) -> int:
        """N."""
        return self.problem.n_frames

    def value(self, rotations: ArrayLike) -> float:
        """``r^T Q r`` = ``min_{Y,T} F(Y, R, T)`` for rotations of shape (N, 3, 3)."""
        r = rotation_vector(rotations)
        return float(r @ self.matrix @ r)

    def minimiser(self, rotations: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The ``(Y, T)`` minimising F for the given rotations.

        Returns
        -------
        points_mm : ndarray, shape (N, n, 3)
        translations_mm : ndarray, shape (N, 3)
        """
        rot = np.asarray(rotations, dtype=float)
        translations = (self.translation_map @ rotation_vector(rot)).reshape(-1, 3)
        points = YStep(self.problem).solve(rot, translations)
        return points, translations


def _apply_k(
    problem: Problem, projectors: FloatArray, coupling: FloatArray, precision: FloatArray, z: FloatArray
) -> FloatArray:
    """``K_i z_i = (M_i + w_t L_w + blockdiag_k Lambda_i) z_i`` for every point, z of shape (n, N, 3, C)."""
    out = np.einsum("kiab,ikbc->ikac", projectors, z) + np.einsum("iab,ikbc->ikac", precision, z)
    if problem.n_frames > 1:
        diff = z[:, 1:] - z[:, :-1]  # (n, N-1, 3, C)
        flow = coupling[None, :, :, None] * diff
        out[:, :-1] -= flow
        out[:, 1:] += flow
    return out


def reduced_problem(problem: Problem) -> ReducedProblem:
    """Build ``Q`` (and the translation map) for a problem; see the module docstring.

    Parameters
    ----------
    problem : Problem

    Returns
    -------
    ReducedProblem

    Raises
    ------
    SolverError
        If the Y-system or the translation block is not positive definite (a frame that
        nothing constrains).
    """
    n_frames, n_points = problem.n_frames, problem.n_points
    w_r = problem.rigid_weight
    x = problem.reference_mm
    projectors = ray_projectors(problem)  # (N, n, 3, 3), d_ki m_ki P_ki
    coupling = problem.temporal_coupling()  # (N-1, 3), w_t c_k a_j
    # The optional motion prior (zeros without one): Lambda_i in every frame of point i.
    mean, precision = problem.motion_prior_mean_mm, problem.motion_prior_precision
    if mean is None or precision is None:
        mean, precision = np.zeros((n_points, 3)), np.zeros((n_points, 3, 3))
    ystep = YStep(problem)  # H_i factored, and g_i (prior included)

    # Right-hand sides per point i: J_i = [A_i (rotation part), I (translation part)] and g_i.
    # A_i maps vec R_k (9, ordered column b then row a) to R_k x_i: entry (k a, k b a) = x_ib.
    n_rot, n_u = 9 * n_frames, 12 * n_frames
    n_cols = n_u + 1
    rhs = np.zeros((n_points, n_frames, 3, n_cols))
    frames = np.arange(n_frames)
    for a in range(3):  # the three rows of R_k x_i; a loop over axes, not frames
        for b in range(3):
            rhs[:, frames, a, 9 * frames + 3 * b + a] = x[:, b][:, None]
        rhs[:, frames, a, n_rot + 3 * frames + a] = 1.0
    data_rhs = ystep.data_rhs  # g_i, (n, N, 3)
    rhs[..., -1] = data_rhs
    z = cho_solve_banded((ystep.factor, False), rhs.reshape(-1, n_cols), check_finite=False)
    z = z.reshape(n_points, n_frames, 3, n_cols)  # H_i^{-1} [J_i, g_i]

    # J_i has four non-zeros per row (three rotation entries and one translation entry):
    # multiply by it as a sparse matrix, one point at a time (a loop over points, not frames).
    kz = _apply_k(problem, projectors, coupling, precision, z[..., :n_u]).reshape(n_points, 3 * n_frames, n_u)
    zg = z[..., -1].reshape(n_points, 3 * n_frames)
    quu = np.zeros((n_u, n_u))
    qu = np.zeros(n_u)
    for i in range(n_points):
        j_i = csr_matrix(rhs[i, ..., :n_u].reshape(3 * n_frames, n_u))
        quu += w_r * (j_i.T @ kz[i])
        qu -= w_r * (j_i.T @ zg[i])
    quu = 0.5 * (quu + quu.T)
    c = np.einsum("kb,kiab,ka->", problem.sources_mm, projectors, problem.sources_mm)
    c += n_frames * float(np.einsum("ia,iab,ib->", mean, precision, mean))
    g = data_rhs.reshape(n_points, -1)
    q0 = float(c - np.einsum("ip,ip->", g, zg))

    # Eliminate T: full quadratic in (rho, T, 1); Schur complement onto (rho, 1).
    keep = np.r_[np.arange(n_rot), n_u]
    full = np.zeros((n_cols, n_cols))
    full[:n_u, :n_u] = quu
    full[:n_u, n_u] = full[n_u, :n_u] = qu
    full[n_u, n_u] = q0
    qtt = full[n_rot:n_u, n_rot:n_u]
    qtk = full[n_rot:n_u][:, keep]
    try:
        chol = cho_factor(qtt, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        raise SolverError("the translation block of the reduced problem is not positive definite") from None
    t_map = -cho_solve(chol, qtk, check_finite=False)  # (3N, 9N+1)
    q = full[np.ix_(keep, keep)] + qtk.T @ t_map
    q = 0.5 * (q + q.T)
    return ReducedProblem(problem=problem, matrix=q, translation_map=t_map)


def band_fraction(matrix: ArrayLike, n_frames: int, bandwidth: int = 1) -> float:
    """Share of ``|Q|_F^2`` (rotation block) outside the block band ``|k - l| <= bandwidth``.

    A measure of how far ``Q`` is from block-banded in frames (0 means banded).
    """
    q = np.asarray(matrix, dtype=float)[:-1, :-1].reshape(n_frames, 9, n_frames, 9)
    energy = np.einsum("kalb->kl", q**2)
    k, l = np.indices((n_frames, n_frames))
    total = float(energy.sum())
    return float(energy[np.abs(k - l) > bandwidth].sum() / total) if total > 0 else 0.0
