"""The Y-step in closed form, factored once (FORMULATION.md, production path step 2).

With (R, T) fixed, F is a convex quadratic in Y that separates by point i:

    (M_i + w_t L + w_r I) y_i = b_i,
    M_i = blockdiag_k(m_ki P_ki),   b_i = stack_k(m_ki P_ki s_k + w_r (R_k x_i + T_k)),

with ``L`` the path-graph Laplacian over frames (Kronecker I3). With the problem's
optional weight arrays, ``m_ki P_ki`` carries ``d_ki`` and ``L`` becomes the weighted
Laplacian with edge weights ``c_k a_j`` per interval and axis. The optional motion-prior
term ``sum_k (y_ki - mu_i)^T Lambda_i (y_ki - mu_i)`` adds ``Lambda_i`` to every 3x3
diagonal block of point i and ``Lambda_i mu_i`` to each frame's right-hand side, which
leaves the band unchanged. Ordering the unknowns of
point i as ``(k, axis)`` makes each system banded: the 3x3 diagonal blocks reach two
places off the diagonal and the temporal coupling ``-w_t`` sits exactly three places
off it, so the matrix has three super-diagonals. The n systems are stacked into one
banded matrix (points do not couple), factored by one banded Cholesky
(:func:`scipy.linalg.cholesky_banded`) at construction; each Y-step is then one banded
back-substitution of cost O(N n).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import LinAlgError, cho_solve_banded, cholesky_banded

from .errors import SolverError
from .problem import Problem

__all__ = ["YStep", "banded_block_tridiagonal", "path_degree", "ray_projectors", "temporal_diagonal"]

FloatArray = NDArray[np.float64]

#: Super-diagonals of the block-tridiagonal systems (see the module docstring).
BANDWIDTH = 3


def ray_projectors(problem: Problem) -> FloatArray:
    """``d_ki m_ki P_ki = d_ki m_ki (I - e_ki e_ki^T)``, shape (N, n, 3, 3); zero where not detected.

    ``d_ki`` are the problem's ``data_weights`` (ones for the paper's objective).
    """
    e = problem.directions
    eye = np.eye(3)
    p = eye - e[..., :, None] * e[..., None, :]
    weight = np.where(problem.mask, problem.data_weights, 0.0)
    return weight[..., None, None] * p


def temporal_diagonal(coupling: FloatArray, n_frames: int) -> FloatArray:
    """Diagonal of the weighted path Laplacian per frame and axis, shape (N, 3).

    ``coupling`` (N-1, 3) holds the weight of each interval and axis; frame k gets the
    sum of the weights of the intervals it belongs to.
    """
    degree = np.zeros((n_frames, 3))
    degree[:-1] += coupling
    degree[1:] += coupling
    return degree


def banded_block_tridiagonal(diagonal_blocks: FloatArray, coupling: float | FloatArray) -> FloatArray:
    """Upper banded storage of stacked block-tridiagonal systems.

    Parameters
    ----------
    diagonal_blocks : ndarray, shape (B, N, 3, 3)
        Symmetric diagonal blocks of B independent systems, each over N frames.
    coupling : float or ndarray, shape (N - 1, 3)
        ``c`` in the off-diagonal blocks ``-diag(c_k)`` between frames k and k+1 (a
        scalar means ``c I`` for every interval).

    Returns
    -------
    ab : ndarray, shape (4, 3 B N)
        ``ab[3 + r - j, j] = A[r, j]`` for ``r <= j``, as
        :func:`scipy.linalg.cholesky_banded` expects, with unknowns ordered (system,
        frame, axis).
    """
    d = diagonal_blocks
    b_count, n_frames = d.shape[:2]
    ab = np.zeros((BANDWIDTH + 1, b_count, n_frames, 3))
    ab[3] = np.diagonal(d, axis1=-2, axis2=-1)
    ab[2, :, :, 1] = d[:, :, 0, 1]
    ab[2, :, :, 2] = d[:, :, 1, 2]
    ab[1, :, :, 2] = d[:, :, 0, 2]
    ab[0, :, 1:, :] = -np.broadcast_to(np.asarray(coupling, dtype=float), (n_frames - 1, 3))
    return ab.reshape(BANDWIDTH + 1, -1)


def path_degree(n_frames: int) -> FloatArray:
    """Degree of each frame in the temporal chain (diagonal of the path Laplacian)."""
    degree = np.full(n_frames, 2.0)
    degree[[0, -1]] = 1.0
    if n_frames == 1:
        degree[:] = 0.0
    return degree


def factor_banded(ab: FloatArray, what: str) -> FloatArray:
    """Banded Cholesky factor, or a :class:`SolverError` saying why it failed."""
    try:
        return cholesky_banded(ab, lower=False, check_finite=False)
    except LinAlgError:
        raise SolverError(
            f"the {what} system is not positive definite: some frame is not constrained "
            "(no detections there and no temporal or rigid coupling)"
        ) from None


class YStep:
    """Closed-form minimiser of F over Y for fixed (R, T); factored once.

    Parameters
    ----------
    problem : Problem

    Attributes
    ----------
    factor : ndarray
        Upper banded Cholesky factor of the stacked system, for ``cho_solve_banded``.
    data_rhs : ndarray, shape (n, N, 3)
        Constant part of the right-hand side, ``m_ki P_ki s_k (+ Lambda_i mu_i)``.

    Examples
    --------
    >>> from pm3opt.simulate import simulate_problem
    >>> problem = simulate_problem("RM-si").problem
    >>> ystep = YStep(problem)
    >>> import numpy as np
    >>> rotations = np.broadcast_to(np.eye(3), (problem.n_frames, 3, 3))
    >>> ystep.solve(rotations, np.zeros((problem.n_frames, 3))).shape
    (40, 4, 3)
    """

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        projectors = ray_projectors(problem)  # (N, n, 3, 3)
        n_frames, n_points = problem.n_frames, problem.n_points
        coupling = problem.temporal_coupling()  # (N-1, 3)
        shift = temporal_diagonal(coupling, n_frames) + problem.rigid_weight  # (N, 3)
        blocks = projectors.transpose(1, 0, 2, 3) + shift[None, :, :, None] * np.eye(3)
        if problem.motion_prior_precision is not None and problem.motion_prior_mean_mm is not None:
            blocks = blocks + problem.motion_prior_precision[:, None]  # Lambda_i in every frame of point i
        self.factor = factor_banded(banded_block_tridiagonal(blocks, coupling), "Y-step")
        # Constant part of b: m_ki P_ki s_k (+ Lambda_i mu_i), ordered (i, k, axis).
        self.data_rhs = np.einsum("kiab,kb->ika", projectors, problem.sources_mm)
        if problem.motion_prior_precision is not None and problem.motion_prior_mean_mm is not None:
            prior_rhs = np.einsum("iab,ib->ia", problem.motion_prior_precision, problem.motion_prior_mean_mm)
            self.data_rhs = self.data_rhs + prior_rhs[:, None, :]
        self._shape = (n_points, n_frames, 3)

    def solve(self, rotations: FloatArray, translations_mm: FloatArray) -> FloatArray:
        """Y minimising F for the given poses.

        Parameters
        ----------
        rotations : ndarray, shape (N, 3, 3)
        translations_mm : ndarray, shape (N, 3)

        Returns
        -------
        points_mm : ndarray, shape (N, n, 3)
        """
        x = self.problem.reference_mm
        fitted = np.einsum("kab,ib->ika", rotations, x) + translations_mm[None, :, :]
        rhs = self.data_rhs + self.problem.rigid_weight * fitted
        y = cho_solve_banded((self.factor, False), rhs.reshape(-1), check_finite=False)
        return y.reshape(self._shape).transpose(1, 0, 2)
