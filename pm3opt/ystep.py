"""The Y-step in closed form, factored once (the production path's step 2, docs: formulation).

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
banded matrix (points do not couple), assembled by :class:`~pm3opt.model.QuadraticModel` and
factored by one banded Cholesky (:func:`scipy.linalg.cholesky_banded`) at construction; each Y-step is then one banded
back-substitution of cost O(N n).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpbtrs

from .model import (
    BANDWIDTH,
    QuadraticModel,
    banded_block_tridiagonal,
    factor_banded,
    path_degree,
    ray_projectors,
    temporal_diagonal,
)
from .problem import Problem

# The helpers of the quadratic model live in :mod:`pm3opt.model`; they are re-exported
# here under their earlier names.
__all__ = [
    "BANDWIDTH",
    "YStep",
    "banded_block_tridiagonal",
    "factor_banded",
    "path_degree",
    "ray_projectors",
    "temporal_diagonal",
]

FloatArray = NDArray[np.float64]


class YStep:
    """Closed-form minimiser of F over Y for fixed (R, T); factored once.

    Parameters
    ----------
    problem : Problem
    model : QuadraticModel, optional
        The quadratic model to solve, :meth:`QuadraticModel.from_problem` of ``problem`` by
        default (pass one with more terms to try a new term; see CONTRIBUTING.md).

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

    def __init__(self, problem: Problem, model: QuadraticModel | None = None) -> None:
        self.problem = problem
        model = QuadraticModel.from_problem(problem) if model is None else model
        self.factor = model.point_factor()
        # Constant part of b: m_ki P_ki s_k (+ Lambda_i mu_i), ordered (i, k, axis).
        self.data_rhs = model.point_rhs()
        self._shape = (problem.n_points, problem.n_frames, 3)
        self._reference_t = np.ascontiguousarray(problem.reference_mm.T)  # (3, n), for one batched product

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
        # R_k x_i + T_k, (N, n, 3)
        fitted = np.matmul(rotations, self._reference_t).transpose(0, 2, 1) + translations_mm[:, None, :]
        return self.solve_fitted(fitted)

    def solve_fitted(self, fitted_mm: FloatArray) -> FloatArray:
        """Y minimising F for the poses whose rigid positions ``R_k x_i + T_k`` are ``fitted_mm``, (N, n, 3)."""
        rhs = self.data_rhs + self.problem.rigid_weight * fitted_mm.transpose(1, 0, 2)
        y, info = dpbtrs(self.factor, rhs.reshape(-1), lower=0)  # cho_solve_banded without its wrapper
        if info != 0:
            raise ValueError(f"dpbtrs: illegal value in argument {-info}")
        return y.reshape(self._shape).transpose(1, 0, 2)
