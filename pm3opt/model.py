"""The quadratic model of F over (Y, T, vec R): the one place its equations are assembled.

For fixed rotations, F is a convex quadratic in the points ``Y`` and the translations
``T`` (and, with the rigid term, in ``vec R`` as :mod:`formulations.reduced` sees it).
Every solver builds its linear systems from the pieces here:

- the weighted ray projectors ``d_ki m_ki P_ki`` (:func:`ray_projectors`, the data term);
- the temporal coupling of consecutive frames and its path-Laplacian diagonal
  (:func:`temporal_diagonal`);
- the model's extra quadratic terms (:class:`QuadraticTerm`): today the motion prior on
  ``Y``; terms on ``T`` and ``R`` have their place in :attr:`QuadraticModel.terms` too;
- the banded storage of the block-tridiagonal systems and its Cholesky factor
  (:func:`banded_block_tridiagonal`, :func:`factor_banded`).

The Y-step (:class:`~pm3opt.ystep.YStep`), translation-only PM3 (:mod:`pm3opt.pm3`), the
fast solver (:mod:`pm3opt.fast`) and the reduced problem (:mod:`formulations.reduced`) read
:class:`QuadraticModel`; a new term written here reaches all of them. How to add one is
shown in the project's CONTRIBUTING.md.

The Y-system of point i (the docs' formulation page, Eq. 5), with ``L`` the weighted path
Laplacian over frames:

    (M_i + L + w_r I + Lambda_i) y_i = m_ki P_ki s_k + Lambda_i mu_i + w_r (R_k x_i + T_k).

Ordering the unknowns of point i as ``(k, axis)`` makes it banded with three
super-diagonals (:data:`BANDWIDTH`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import LinAlgError, cholesky_banded

from .errors import InputError, SolverError
from .problem import Problem

__all__ = [
    "BANDWIDTH",
    "QuadraticModel",
    "QuadraticTerm",
    "banded_block_tridiagonal",
    "factor_banded",
    "path_degree",
    "ray_projectors",
    "ray_residuals_mm",
    "temporal_diagonal",
]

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


def ray_residuals_mm(problem: Problem, points_mm: ArrayLike) -> FloatArray:
    """``P_ki (y_ki - s_k)``: each point's offset from its ray, perpendicular to it, shape (N, n, 3)
    (every ray, detected or not)."""
    rel = np.asarray(points_mm, dtype=float) - problem.sources_mm[:, None, :]
    e = problem.directions
    return np.asarray(rel - np.einsum("kia,kia->ki", rel, e)[..., None] * e)


def temporal_diagonal(coupling: FloatArray, n_frames: int) -> FloatArray:
    """Diagonal of the weighted path Laplacian per frame and axis, shape (N, 3).

    ``coupling`` (N-1, 3) holds the weight of each interval and axis; frame k gets the
    sum of the weights of the intervals it belongs to.
    """
    degree = np.zeros((n_frames, 3))
    degree[:-1] += coupling
    degree[1:] += coupling
    return degree


def path_degree(n_frames: int) -> FloatArray:
    """Degree of each frame in the temporal chain (diagonal of the path Laplacian)."""
    degree = np.full(n_frames, 2.0)
    degree[[0, -1]] = 1.0
    if n_frames == 1:
        degree[:] = 0.0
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


def factor_banded(ab: FloatArray, what: str) -> FloatArray:
    """Banded Cholesky factor, or a :class:`SolverError` saying why it failed."""
    try:
        return cholesky_banded(ab, lower=False, check_finite=False)
    except LinAlgError:
        raise SolverError(
            f"the {what} system is not positive definite: some frame is not constrained "
            "(no detections there and no temporal or rigid coupling)"
        ) from None


@dataclass(frozen=True, eq=False)
class QuadraticTerm:
    """A quadratic penalty ``sum (u - mean)^T precision (u - mean)`` on one block of unknowns.

    Attributes
    ----------
    variable : {"Y", "T", "R"}
        The unknowns it acts on: the points ``y_ki`` (precision and mean per point,
        shapes (n, 3, 3) and (n, 3), the same in every frame), the translations ``T_k``
        (shapes (N, 3, 3) and (N, 3)) or the rotations ``vec R_k`` (shapes (N, 9, 9) and
        (N, 9)).
    precision : ndarray
        Symmetric positive semi-definite blocks.
    mean : ndarray
    name : str
        What it models (for logs and docs).
    """

    variable: Literal["Y", "T", "R"]
    precision: FloatArray
    mean: FloatArray
    name: str = ""

    def __post_init__(self) -> None:
        size = {"Y": 3, "T": 3, "R": 9}.get(self.variable)
        if size is None:
            raise InputError(f"Expected variable 'Y', 'T' or 'R', got {self.variable!r}")
        p, m = np.asarray(self.precision, dtype=float), np.asarray(self.mean, dtype=float)
        if p.ndim != 3 or p.shape[1:] != (size, size) or m.shape != (p.shape[0], size):
            raise InputError(
                f"Expected precision (B, {size}, {size}) and mean (B, {size}) for a {self.variable} term, "
                f"got {p.shape} and {m.shape}"
            )

    @property
    def rhs(self) -> FloatArray:
        """``precision @ mean`` per block, the term's share of the right-hand side."""
        return np.einsum("iab,ib->ia", self.precision, self.mean)


def problem_terms(problem: Problem) -> tuple[QuadraticTerm, ...]:
    """The quadratic terms the problem carries besides data, temporal and rigid ones."""
    if problem.motion_prior_precision is None or problem.motion_prior_mean_mm is None:
        return ()
    return (QuadraticTerm("Y", problem.motion_prior_precision, problem.motion_prior_mean_mm, "motion prior"),)


@dataclass(frozen=True, eq=False)
class QuadraticModel:
    """The pieces of F's quadratic structure for one problem, computed once.

    Attributes
    ----------
    problem : Problem
    projectors : ndarray, shape (N, n, 3, 3)
        :func:`ray_projectors`.
    coupling : ndarray, shape (N - 1, 3)
        Temporal weight per interval and axis, ``w_t c_k a_j``.
    terms : tuple of QuadraticTerm
        Extra terms (the motion prior, when set).
    """

    problem: Problem
    projectors: FloatArray
    coupling: FloatArray
    terms: tuple[QuadraticTerm, ...] = field(default=())

    @classmethod
    def from_problem(cls, problem: Problem) -> QuadraticModel:
        """The model of ``problem``."""
        return cls(problem, ray_projectors(problem), problem.temporal_coupling(), problem_terms(problem))

    def terms_on(self, variable: str) -> tuple[QuadraticTerm, ...]:
        """The extra terms acting on ``variable`` ("Y", "T" or "R")."""
        return tuple(term for term in self.terms if term.variable == variable)

    def _sum_over_y_terms(self, part: str) -> FloatArray | None:
        terms = self.terms_on("Y")
        if not terms:
            return None
        total: FloatArray = getattr(terms[0], part)
        for term in terms[1:]:
            total = total + getattr(term, part)
        return total

    def point_precision(self) -> FloatArray | None:
        """Sum of the Y-terms' precisions, shape (n, 3, 3), or None without Y-terms."""
        return self._sum_over_y_terms("precision")

    def point_term_rhs(self) -> FloatArray | None:
        """Sum of the Y-terms' ``Lambda_i mu_i``, shape (n, 3), or None without Y-terms."""
        return self._sum_over_y_terms("rhs")

    def point_blocks(self) -> FloatArray:
        """Diagonal blocks of the Y-system, shape (n, N, 3, 3), ordered (point, frame).

        ``d_ki m_ki P_ki + (deg_k + w_r) I + Lambda_i``: data, the temporal Laplacian's
        diagonal, the rigid term and the Y-terms. Computed once per model (the Y-step and the
        fast solver's pose path both need them) and returned read-only.
        """
        cached = self.__dict__.get("_point_blocks")
        if cached is None:
            cached = self._point_blocks_uncached()
            cached.setflags(write=False)
            self.__dict__["_point_blocks"] = cached  # frozen dataclass: the cache bypasses __setattr__
        return cached

    def _point_blocks_uncached(self) -> FloatArray:
        shift = temporal_diagonal(self.coupling, self.problem.n_frames) + self.problem.rigid_weight  # (N, 3)
        blocks = self.projectors.transpose(1, 0, 2, 3) + shift[None, :, :, None] * np.eye(3)
        precision = self.point_precision()
        if precision is not None:
            blocks = blocks + precision[:, None]  # Lambda_i in every frame of point i
        return blocks

    def point_rhs(self) -> FloatArray:
        """Constant part of the Y-system's right-hand side, shape (n, N, 3): ``m_ki P_ki s_k + Lambda_i mu_i``."""
        rhs = np.einsum("kiab,kb->ika", self.projectors, self.problem.sources_mm)
        extra = self.point_term_rhs()
        if extra is not None:
            rhs = rhs + extra[:, None, :]
        return rhs

    def point_factor(self) -> FloatArray:
        """Upper banded Cholesky factor of the stacked Y-systems (points do not couple)."""
        return factor_banded(banded_block_tridiagonal(self.point_blocks(), self.coupling), "Y-step")

    def translation_system(self, temporal_weight: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The system of translation-only PM3 (``R_k = I``, ``y_ki = x_i + T_k``).

        Returns
        -------
        blocks : ndarray, shape (N, 3, 3)
            ``sum_i M_ki (+ sum_i Lambda_i) + n deg_k I``.
        coupling : ndarray, shape (N - 1, 3)
            ``n w_t c_k a_j`` with the given temporal weight.
        rhs : ndarray, shape (N, 3)
            ``sum_i M_ki (s_k - x_i) (+ sum_i Lambda_i (mu_i - x_i))``.
        """
        problem = self.problem
        coupling = problem.n_points * problem.temporal_coupling(temporal_weight)
        degree = temporal_diagonal(coupling, problem.n_frames)
        blocks = self.projectors.sum(axis=1) + degree[:, :, None] * np.eye(3)
        rel = problem.sources_mm[:, None, :] - problem.reference_mm[None, :, :]
        rhs = np.einsum("kiab,kib->ka", self.projectors, rel)
        for term in self.terms_on("Y"):
            blocks = blocks + term.precision.sum(axis=0)
            rhs = rhs + np.einsum("iab,ib->a", term.precision, term.mean - problem.reference_mm)
        return blocks, coupling, rhs
