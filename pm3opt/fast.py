"""A fast exact solver: damped Newton (Levenberg-Marquardt) on the joint problem, O(N) per step.

The alternation (:mod:`pm3opt.alternation`) is a block-coordinate method; when the depth
of the points along the rays is weakly constrained it needs thousands of iterations.
This module minimises the same objective (the docs' formulation page, with the problem's
optional weight arrays)

    F(Y, R, T) =   sum_ki d_ki m_ki |P_ki (y_ki - s_k)|^2
                 + w_t sum_k c_k sum_ij a_j (y_{k+1,ij} - y_kij)^2
                 + w_r sum_ki |y_ki - R_k x_i - T_k|^2

jointly over all unknowns, with second-order steps.

Step
----
The unknowns of frame k are ``z_k = (y_k1, ..., y_kn, w_k, T_k)`` (``m = 3 n + 6``
numbers), where ``w_k`` is a rotation increment: a step maps ``R_k -> R_k Exp(w_k)``
(Rodrigues' formula), so every iterate stays exactly in SO(3). Around the current point
(``w = 0``) the rigid residual is

    r_ki(w) = y_ki - R_k Exp(w_k) x_i - T_k
            = r_ki + R_k [x_i]_x w_k - 1/2 R_k [w_k]_x^2 x_i + O(|w|^3),

with ``[a]_x`` the cross-product matrix. The gradient and Hessian of ``F / 2`` are

    g_y  = P (y - s) + L y + w_r r,            g_w = w_r sum_i u_ki x x_i,   g_T = -w_r sum_i r_ki,
    H_yy = P + deg + w_r I,                    H_yw = w_r R_k [x_i]_x,       H_yT = -w_r I,
    H_ww = w_r sum_i (|x_i|^2 I - x_i x_i^T - sym(u_ki x_i^T) + (u_ki . x_i) I),
    H_wT = w_r [sum_i x_i]_x R_k^T,            H_TT = n w_r I,

With the problem's optional motion prior, ``F`` has the term
``sum_ki (y_ki - mu_i)^T Lambda_i (y_ki - mu_i)`` too: it adds ``Lambda_i (y_ki - mu_i)`` to
``g_y`` and ``Lambda_i`` to the diagonal 3x3 blocks of ``H_yy`` (nothing else changes, and
the closed-form Y-step of the point elimination includes it). Here
``u_ki = R_k^T r_ki``, ``P`` the weighted ray projectors ``d_ki m_ki P_ki``, ``L``
the weighted path Laplacian (``deg`` its diagonal) and ``sym(A) = (A + A^T) / 2``. The
last two terms of ``H_ww`` are the second-order part of the rotation (the exact Hessian);
``hessian="gauss-newton"`` drops them. Only the temporal term couples frames, and only
``y_k`` with ``y_{k+1}`` through diagonal entries, so with the unknowns ordered frame by
frame the Hessian is block tridiagonal (banded with ``m`` super-diagonals) and a step
costs O(N m^3). Three exact ways to solve it (``linear_solver``; ``"auto"``, the default,
takes the first for problems of :data:`POSE_SCHUR_MIN_POINTS` points or more, the second
otherwise), all with BLAS on one thread (:func:`~pm3opt.blocktridiag.single_threaded_blas`:
threads only add synchronisation on systems this small, and on a loaded machine they made
the same factorisation up to a thousand times slower):

- ``"pose-schur"`` (:class:`~pm3opt.poseschur.PoseSchurStep`): the points eliminated, the
  Schur complement on the poses (6 N unknowns) solved with a block-pentadiagonal
  approximation and refined to the exact solution; it relies on the temporal coupling
  being weak against the rigid term (the statistical model's problems) and hands any step
  it cannot vouch for to ``"banded"``;
- ``"banded"``: the whole band factored by LAPACK's banded Cholesky (``dpbtrf``, in place,
  from a template of the constant entries: only the pose columns change with the point);
- ``"cyclic-reduction"``: each frame's pose eliminated (a 6 x 6 Schur complement) and the
  points' block-tridiagonal system solved by block cyclic reduction
  (:func:`solve_block_tridiagonal`, batched over frames), the same step in more, smaller
  numpy operations.

Steps far from the optimum (the previous step changed Y by more than
:data:`CERTIFIED_CHANGE`) are inexact Newton steps on the pose path (its refinement
skipped, about 1e-6 of the step); the last ones, which decide the optimum and the
quadratic convergence, are exact.

Points eliminated
-----------------
Given the poses, F is a convex quadratic in Y minimised by the closed-form Y-step
(:class:`~pm3opt.ystep.YStep`, factored once). With ``eliminate_points=True`` (the
default) every trial pose gets that optimal Y rather than ``Y + dY``: the joint Newton
step with ``g_y = 0`` is the Newton step of the reduced function
``min_Y F(Y, R, T)`` (variable projection), F at the trial point is never higher, and
the curved valleys of the joint parameterisation where the rigid term dominates go away.

Damping and acceptance
----------------------
The step solves ``(H + lambda D) delta = -g`` with ``D`` the diagonal of the
Gauss-Newton Hessian (Marquardt's scaling, so ``lambda`` has no units). A step is
accepted only if it lowers F (monotone but for the last step, see the stopping rule; F by
:meth:`JointHessian.objective`, the problem's objective without the zero terms, equal to it
to rounding); ``lambda`` then shrinks by
``max(1/3, 1 - (2 rho - 1)^3)`` with ``rho`` the ratio of actual to predicted decrease
(``lambda`` starts at ``damping``, 1e-8), and grows by a doubling factor after every
rejection or failed factorisation (Nielsen's rule [1]_). Near the optimum the exact
Hessian is positive definite, ``lambda`` goes to zero and the convergence is quadratic.

Stopping rule
-------------
The solver stops with status ``"converged"`` at the first step whose relative change of
Y (the alternation's norm, ``max_ki |dy_ki| / max_ki |y_ki|``) is at most ``tol`` and
whose relative decrease of F is at most ``ftol`` (default 1e-12): either the actual
decrease of an accepted step, ``(F_old - F_new) <= ftol F_new``, or the decrease the
quadratic model predicts for an almost undamped step (``lambda <= 1``),
``pred <= ftol F``, which covers a step below the rounding of F. Such a step is taken
unless it raises F by more than ``ftol F``: from a point this close to the optimum an exact
Newton step lands closer still, while F, a sum of thousands of terms, is computed to about
1e-14 of itself and cannot tell (on the statistical model's problems its rounding was
2e-13 against a predicted decrease of 3e-13). Taken on F's comparison alone, the last step
would be a coin toss at the rounding level, and two exact linear solvers would return
points one step (up to ``tol``) apart. It stops with ``"stalled"`` when ``lambda`` exceeds 1e16
without an accepted step (F cannot be lowered further in floating point; "converged" when
F is then at most 1e-14 of its value at the start, that is zero to rounding) and with
``"max_iterations"`` at the cap. An iteration is one factorisation and trial step,
accepted or not.

The start is the alternation's (translation-only PM3 by default) followed by one
closed-form Y-step and one Horn pose step, so F at the first Newton step is already at
most F at the start.

References
----------
.. [1] K. Madsen, H. B. Nielsen, O. Tingleff, "Methods for non-linear least squares
       problems", 2nd ed., IMM, DTU (2004), section 3.2.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import LinAlgError
from scipy.linalg.lapack import dpbtrf, dpbtrs

from . import so3
from .alternation import Initial, check_stopping, check_tolerance, initial_pose, relative_change
from .blocktridiag import inverse_cholesky_factor, single_threaded_blas, solve_block_tridiagonal
from .errors import InputError
from .model import QuadraticModel, temporal_diagonal
from .pm3 import PM3_TEMPORAL_WEIGHT
from .poseschur import PoseSchurStep
from .problem import DEFAULT_TOLERANCE, Problem
from .result import Result, build_result
from .so3 import horn_absolute_orientation
from .ystep import YStep

__all__ = ["DEFAULT_FTOL", "JointHessian", "solve_fast"]

FloatArray = NDArray[np.float64]

#: Relative decrease of F below which a step counts as converged (see the module docstring).
DEFAULT_FTOL = 1e-12

_EYE3 = np.eye(3)

#: Iteration cap (trial steps) when ``max_iterations`` is None.
MAX_ITERATIONS = 1000

#: ``lambda`` above which the solver gives up lowering F (status ``"stalled"``).
MAX_DAMPING = 1e16

#: F at or below this fraction of F at the start counts as zero (noise-free data, one frame):
#: a stop without an accepted step is then "converged", not "stalled".
ZERO_OBJECTIVE = 1e-14

#: ``lambda`` at or below which a predicted decrease is trusted for the stopping rule.
TRUSTED_DAMPING = 1.0

#: Relative change of Y of the last step above which the next step need not be exact (the pose
#: path's refinement skipped, :meth:`~pm3opt.poseschur.PoseSchurStep.solve`); the steps from closer
#: to the optimum, the last ones, are exact.
CERTIFIED_CHANGE = 0.01

#: The linear algebra of a step (see :meth:`JointHessian.step`; ``"auto"`` chooses, :func:`solve_fast`).
LINEAR_SOLVERS = ("auto", "pose-schur", "banded", "cyclic-reduction")

#: Points from which ``linear_solver="auto"`` takes the pose path: with 9 points (33 unknowns a
#: frame) it took 0.3 ms a step against 0.5 ms for the banded factorisation; with the paper's 4
#: (18 a frame) the banded factorisation was the faster (2.6 against 3.2 ms a solve, TRM, N = 40).
POSE_SCHUR_MIN_POINTS = 6


def _as_slice(index: NDArray[np.intp]) -> Any:
    """``index`` as a slice when it is a contiguous range (a view instead of a copy), else itself."""
    if index.size and np.array_equal(index, np.arange(index[0], index[-1] + 1)):
        return slice(int(index[0]), int(index[-1]) + 1)
    return index


@lru_cache(maxsize=16)
def _band_indices(n_points: int) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """Indices ``(r, c)``, ``r <= c``, of a frame's Hessian block ``H[r, c]`` in the banded storage.

    Those of the pose columns (they change with the point) and those of the constant
    entries outside them (each point's 3x3 y-y block): ``(pose_r, pose_c, const_r, const_c)``.
    They depend on the number of points only, so they are made once per size.
    """
    m, w0 = 3 * n_points + 6, 3 * n_points
    rows, cols = np.triu_indices(m)  # the upper entries H[r, c], r <= c; stored as H[c, r]
    keep = cols >= w0  # those of the pose columns (the pose rows of the lower part)
    within = (~keep) & (rows // 3 == cols // 3)
    out = (rows[keep], cols[keep], rows[within], cols[within])
    for index in out:
        index.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Evaluation:
    """F at one point ``(Y, R, T)`` and the residuals its gradient reuses (:meth:`JointHessian.evaluate`).

    ``misfit`` is ``r_ki = y_ki - R_k x_i - T_k`` (N, n, 3), ``perp`` ``P_ki (y_ki - s_k)`` over
    the points with data, ``step`` ``y_{k+1} - y_k`` (N - 1, n, 3) and ``dev`` ``y_ki - mu_i``
    over the points with a prior (None without).
    """

    points: FloatArray
    rotations: FloatArray
    translations: FloatArray
    value: float
    misfit: FloatArray
    perp: FloatArray
    step: FloatArray
    dev: FloatArray | None


class JointHessian:
    """Gradient and banded Hessian of ``F / 2`` in ``(Y, w, T)``, frame by frame.

    The parts that depend only on the rays and weights are computed once.

    Parameters
    ----------
    problem : Problem
    exact : bool
        Include the second-order rotation terms in ``H_ww`` (Newton); otherwise
        Gauss-Newton.
    """

    def __init__(self, problem: Problem, exact: bool = True, model: QuadraticModel | None = None) -> None:
        self.problem = problem
        self.exact = exact
        n_frames, n = problem.n_frames, problem.n_points
        self.n_frames, self.n_points = n_frames, n
        self.block = m = 3 * n + 6
        model = QuadraticModel.from_problem(problem) if model is None else model
        self._projectors = model.projectors  # (N, n, 3, 3)
        # Y-terms of the model (the motion prior): Lambda_i (zero without) on the y-y diagonal blocks.
        prior = model.point_precision()
        self._prior = np.zeros((n, 3, 3)) if prior is None else prior  # (n, 3, 3)
        self._coupling = model.coupling  # (N-1, 3)
        w_r = problem.rigid_weight
        x = problem.reference_mm
        self._degree = temporal_diagonal(self._coupling, n_frames)  # (N, 3)
        self._const_blocks: FloatArray | None = None  # made when first needed (banded template, blocks)
        eye = np.eye(3)
        # The constant entries of the pose columns (N, m, 6): H_yT = -w_r I and H_TT = n w_r I.
        self._const_columns = np.zeros((n_frames, m, 6))
        self._const_columns[:, : 3 * n, 3:] = np.tile(-w_r * eye, (n, 1))
        self._const_columns[:, 3 * n + 3 :, 3:] = n * w_r * eye
        self._gram = w_r * (np.sum(x**2) * eye - x.T @ x)  # sum_i [x_i]_x^T [x_i]_x, weighted
        self._cross_x = w_r * so3.hat(x)  # (n, 3, 3)
        self._cross_wide = np.ascontiguousarray(self._cross_x.transpose(1, 0, 2).reshape(3, 3 * n))  # [a, 3i + c]
        self._cross_sum = w_r * so3.hat(x.sum(axis=0))
        # Temporal coupling of y_{k,i,j} with y_{k+1,i,j}, m places off the diagonal.
        self._off = -np.tile(self._coupling, (1, n))  # (N-1, 3n)
        # Points with data (the statistical model's virtual points have none): the data term's sums skip the others.
        self._data_points = _as_slice(np.flatnonzero(np.any(self._projectors != 0.0, axis=(0, 2, 3))))
        self._reference_t = np.ascontiguousarray(x.T)  # (3, n): R_k x_i by one batched product
        # The objective's constant arrays over the points with data (the others' data terms are zero).
        self._sources = problem.sources_mm[:, None, :]
        self._data_directions = np.ascontiguousarray(problem.directions[:, self._data_points])
        self._data_weights = np.ascontiguousarray(problem.data_weights[:, self._data_points])
        mean, precision = problem.motion_prior_mean_mm, problem.motion_prior_precision
        self._objective_prior: tuple[Any, FloatArray, FloatArray] | None = None
        if mean is not None and precision is not None:
            where = _as_slice(np.flatnonzero(np.any(precision != 0.0, axis=(1, 2))))
            self._objective_prior = (where, np.ascontiguousarray(mean[where]), np.ascontiguousarray(precision[where]))
        self._upper_points: FloatArray | None = None
        self._quadratic = model
        self._pose_schur: PoseSchurStep | None = None
        #: Steps the pose path could not vouch for, taken by the whole banded factorisation instead.
        self.pose_fallbacks = 0
        self._banded_template: FloatArray | None = None
        self._pose_rows = self._pose_cols = self._pose_offsets = self._pose_sources = np.zeros(0, dtype=int)
        self._work = np.zeros((0, 0))

    @property
    def _const(self) -> FloatArray:
        """The constant part of the diagonal blocks (N, m, m): everything except H_yw, H_wT, H_ww."""
        if self._const_blocks is None:
            n, m, w_r, eye = self.n_points, self.block, self.problem.rigid_weight, np.eye(3)
            const = np.zeros((self.n_frames, m, m))
            for i in range(n):  # loop over the few points, not over frames
                sl = slice(3 * i, 3 * i + 3)
                const[:, sl, sl] = self._projectors[:, i] + self._prior[i] + (self._degree[:, :, None] + w_r) * eye
            const[:, :, 3 * n :] = self._const_columns
            const[:, 3 * n :, : 3 * n] = self._const_columns[:, : 3 * n].transpose(0, 2, 1)
            self._const_blocks = const
        return self._const_blocks

    def gradient_and_blocks(
        self, points_mm: FloatArray, rotations: FloatArray, translations_mm: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Gradient (N, m) and diagonal Hessian blocks (N, m, m) of ``F / 2`` at ``w = 0``.

        Parameters
        ----------
        points_mm : ndarray, shape (N, n, 3)
        rotations : ndarray, shape (N, 3, 3)
        translations_mm : ndarray, shape (N, 3)
        """
        grad, columns = self._gradient_and_pose_columns(points_mm, rotations, translations_mm)
        return grad, self._blocks_from_columns(columns)

    def _blocks_from_columns(self, columns: FloatArray) -> FloatArray:
        """The diagonal blocks (N, m, m) from the pose columns (N, m, 6) and the constant y-y blocks."""
        blocks = self._const.copy()
        w0 = 3 * self.n_points
        blocks[:, :, w0:] = columns
        blocks[:, w0:, :w0] = columns[:, :w0].transpose(0, 2, 1)
        return blocks

    def _fill_banded(self, columns: FloatArray, damping: FloatArray) -> FloatArray:
        """``H + diag(damping)`` in lower banded storage (Fortran order, a reused buffer), from the pose columns.

        ``ab[r - c, c] = H[r, c]`` for ``0 <= r - c <= m`` (LAPACK's ``uplo = "L"``, which
        factored these matrices faster than the upper storage). Only the entries of the pose
        rows and columns change with the point; the rest is copied from a template made
        once. The buffer is LAPACK's layout, so ``dpbtrf`` factors it in place without a copy.
        """
        m, w0 = self.block, 3 * self.n_points
        if self._banded_template is None:
            pose_rows, pose_cols, const_rows, const_cols = _band_indices(self.n_points)
            self._pose_rows, self._pose_cols = pose_rows, pose_cols
            self._pose_offsets, self._pose_sources = pose_cols - pose_rows, pose_cols - w0
            # The constant entries outside them: each point's 3x3 y-y block, and the coupling of
            # y_{k, j} with y_{k+1, j} (m places below the diagonal, the band's last row).
            template = np.zeros((self.n_frames, m, m + 1))  # template[k, c, r - c] = H[km + r, km + c]
            template[:, const_rows, const_cols - const_rows] = self._const[:, const_cols, const_rows]
            template[:-1, :w0, m] = self._off
            self._banded_template = template.reshape(self.n_frames * m, m + 1)  # one unknown's band a row
            self._work = np.empty_like(self._banded_template)
        np.copyto(self._work, self._banded_template)
        band = self._work.reshape(self.n_frames, m, m + 1)  # band[k, c, r - c] = H[km + r, km + c]
        # H[col, row] = H[row, col] (symmetric)
        band[:, self._pose_rows, self._pose_offsets] = columns[:, self._pose_rows, self._pose_sources]
        band[:, :, 0] += damping
        return self._work.T

    def fitted(self, rotations: FloatArray, translations_mm: FloatArray) -> FloatArray:
        """``R_k x_i + T_k``, shape (N, n, 3) (one matrix product: the rows of all R_k times ``x^T``)."""
        rotated = (rotations.reshape(-1, 3) @ self._reference_t).reshape(self.n_frames, 3, self.n_points)
        return rotated.transpose(0, 2, 1) + translations_mm[:, None, :]

    def evaluate(
        self,
        points_mm: FloatArray,
        rotations: FloatArray,
        translations_mm: FloatArray,
        fitted: FloatArray | None = None,
    ) -> Evaluation:
        """F at a point, with the residuals the gradient reuses (:class:`Evaluation`).

        F is the sum of the terms of :func:`~pm3opt.problem.objective_terms` without the zero
        ones: the data term over the points with data only and the prior term over the points
        with a prior; it equals :func:`~pm3opt.problem.objective`'s to rounding. ``fitted``
        (:meth:`fitted` of the same pose) saves computing it again.
        """
        p, y = self.problem, points_mm
        rel = y[:, self._data_points] - self._sources
        e = self._data_directions
        along = np.einsum("kia,kia->ki", rel, e)
        perp = rel - along[..., None] * e  # P_ki (y_ki - s_k), without cancellation
        data = float(np.einsum("ki,kia,kia->", self._data_weights, perp, perp))
        step = y[1:] - y[:-1]
        temporal = float(np.einsum("k,kia,a->", p.interval_weights, step * step, p.temporal_axis_weights))
        misfit = y - (self.fitted(rotations, translations_mm) if fitted is None else fitted)
        total = data + p.temporal_weight * temporal + p.rigid_weight * float(np.vdot(misfit, misfit))
        dev = None
        if self._objective_prior is not None:
            where, mean, precision = self._objective_prior
            dev = y[:, where] - mean[None]
            total += float(np.einsum("kia,iab,kib->", dev, precision, dev))
        return Evaluation(points_mm, rotations, translations_mm, total, misfit, perp, step, dev)

    def objective(self, points_mm: FloatArray, rotations: FloatArray, translations_mm: FloatArray) -> float:
        """F at a point (:meth:`evaluate`)."""
        return self.evaluate(points_mm, rotations, translations_mm).value

    def gradient(self, points_mm: FloatArray, rotations: FloatArray, translations_mm: FloatArray) -> FloatArray:
        """Gradient of ``F / 2`` at ``w = 0``, shape (N, m)."""
        return self.gradient_at(self.evaluate(points_mm, rotations, translations_mm))

    def gradient_at(self, at: Evaluation) -> FloatArray:
        """:meth:`gradient` at an evaluated point."""
        return self._gradient(at)[0]

    def _gradient(self, at: Evaluation) -> tuple[FloatArray, FloatArray]:
        """Gradient (N, m) and ``u_ki = R_k^T r_ki`` (N, n, 3) at an evaluated point.

        ``g_y = d P (y - s) + L y + w_r r + Lambda (y - mu)`` from the residuals of the
        evaluation (the data term over the points with data, the prior over those with one).
        """
        w_r = self.problem.rigid_weight
        residual, rot = at.misfit, at.rotations  # r_ki
        g_y = w_r * residual
        g_y[:, self._data_points] += self._data_weights[..., None] * at.perp
        if at.dev is not None and self._objective_prior is not None:
            where, _, precision = self._objective_prior
            g_y[:, where] += (precision @ at.dev[..., None])[..., 0]
        if self.n_frames > 1:
            flow = self._coupling[:, None, :] * at.step  # (N-1, n, 3)
            g_y[:-1] -= flow
            g_y[1:] += flow
        u = residual @ rot  # u_ki = R_k^T r_ki
        grad = np.empty((self.n_frames, self.block))
        grad[:, : 3 * self.n_points] = g_y.reshape(self.n_frames, -1)
        grad[:, 3 * self.n_points : -3] = -(u.reshape(self.n_frames, -1) @ self._cross_wide.T)  # w_r sum u_ki x x_i
        grad[:, -3:] = -w_r * np.einsum("kia->ka", residual)  # the sum over points (einsum: fewer passes)
        return grad, u

    def _gradient_and_pose_columns(
        self, points_mm: FloatArray, rotations: FloatArray, translations_mm: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Gradient (N, m) and the Hessian's last six columns per frame, (N, m, 6): ``H[:, (w, T)]``."""
        return self.gradient_and_pose_columns_at(self.evaluate(points_mm, rotations, translations_mm))

    def gradient_and_pose_columns_at(self, at: Evaluation) -> tuple[FloatArray, FloatArray]:
        """:meth:`_gradient_and_pose_columns` at an evaluated point (its residuals reused)."""
        grad, u = self._gradient(at)
        n, w_r, x, rot = self.n_points, self.problem.rigid_weight, self.problem.reference_mm, at.rotations
        w0, t0 = 3 * n, 3 * n + 3
        columns = self._const_columns.copy()  # H_yT = -w_r I and H_TT = n w_r I
        h_yw = (rot.reshape(-1, 3) @ self._cross_wide).reshape(self.n_frames, 3, n, 3)  # w_r R_k [x_i]_x, [k, a, i, c]
        y_rows = columns[:, :w0, :3].reshape(self.n_frames, n, 3, 3)  # [k, i, a, c], a view of the buffer
        if np.may_share_memory(y_rows, columns):
            y_rows[...] = h_yw.transpose(0, 2, 1, 3)
        else:  # pragma: no cover - a C-ordered buffer's slice always reshapes to a view
            columns[:, :w0, :3] = h_yw.transpose(0, 2, 1, 3).reshape(self.n_frames, w0, 3)
        h_wt = self._cross_sum @ rot.transpose(0, 2, 1)  # w_r [sum x]_x R_k^T
        columns[:, w0:t0, 3:] = h_wt
        columns[:, t0:, :3] = h_wt.transpose(0, 2, 1)
        h_ww = np.broadcast_to(self._gram, (self.n_frames, 3, 3))
        if self.exact:
            ux = u.transpose(0, 2, 1) @ x  # sum_i u_ki x_i^T
            trace = ux[:, 0, 0] + ux[:, 1, 1] + ux[:, 2, 2]
            h_ww = h_ww - w_r * (0.5 * (ux + ux.transpose(0, 2, 1)) - trace[:, None, None] * _EYE3)
        columns[:, w0:t0, :3] = h_ww
        return grad, columns

    def gauss_newton_diagonal(self) -> FloatArray:
        """Diagonal of the Gauss-Newton Hessian, shape (N, m): the damping scale ``D``.

        It does not depend on the current point (``[x_i]_x^T [x_i]_x`` is rotation-free).
        """
        n, w_r = self.n_points, self.problem.rigid_weight
        diag = np.empty((self.n_frames, self.block))
        point_diagonal = np.diagonal(self._projectors, axis1=2, axis2=3) + np.diagonal(self._prior, axis1=1, axis2=2)
        diag[:, : 3 * n] = (point_diagonal + (self._degree + w_r)[:, None, :]).reshape(self.n_frames, 3 * n)
        diag[:, 3 * n : 3 * n + 3] = np.diag(self._gram)
        diag[:, 3 * n + 3 :] = n * w_r
        return diag

    def banded(self, blocks: FloatArray, damping: FloatArray) -> FloatArray:
        """Upper banded storage ``ab[m + r - c, c] = A[r, c]`` of ``H + diag(damping)``.

        Parameters
        ----------
        blocks : ndarray, shape (N, m, m)
        damping : ndarray, shape (N, m)

        Returns
        -------
        ab : ndarray, shape (m + 1, N m)
        """
        m = self.block
        rows, cols = np.triu_indices(m)
        ab = np.zeros((m + 1, self.n_frames, m))
        ab[m + rows - cols, :, cols] = blocks[:, rows, cols].T
        ab[m] += damping
        ab[0, 1:, : 3 * self.n_points] = self._off
        return ab.reshape(m + 1, -1)

    def upper_blocks(self) -> FloatArray:
        """Blocks ``H[k, k+1]``, shape (N - 1, m, m): ``-w_t c_k a_j`` on the y entries."""
        upper = np.zeros((self.n_frames - 1, self.block, self.block))
        idx = np.arange(3 * self.n_points)
        upper[:, idx, idx] = self._off
        return upper

    def gradient_and_hessian(
        self, points_mm: FloatArray, rotations: FloatArray, translations_mm: FloatArray, linear_solver: str
    ) -> tuple[FloatArray, FloatArray]:
        """Gradient and Hessian in the storage ``linear_solver`` takes in :meth:`step`.

        For ``"pose-schur"`` and ``"banded"`` only the pose columns (N, m, 6) (the rest of
        the matrix is constant, see :meth:`_fill_banded`), for ``"cyclic-reduction"`` the
        diagonal blocks (:meth:`gradient_and_blocks`).
        """
        return self.gradient_and_hessian_at(self.evaluate(points_mm, rotations, translations_mm), linear_solver)

    def gradient_and_hessian_at(self, at: Evaluation, linear_solver: str) -> tuple[FloatArray, FloatArray]:
        """:meth:`gradient_and_hessian` at an evaluated point (its residuals reused)."""
        grad, columns = self.gradient_and_pose_columns_at(at)
        if linear_solver in ("banded", "pose-schur"):
            return grad, columns
        return grad, self._blocks_from_columns(columns)

    def step(
        self, grad: FloatArray, hessian: FloatArray, damping: FloatArray, linear_solver: str, certify: bool = True
    ) -> FloatArray | None:
        """``delta = -(H + diag(damping))^{-1} g``, shape (N, m); None if not positive definite.

        ``hessian`` comes from :meth:`gradient_and_hessian` with the same ``linear_solver``.
        ``"banded"`` factors the whole banded matrix by LAPACK's banded Cholesky
        (``dpbtrf``, ``m`` super-diagonals, O(N m^2)) and back-substitutes (``dpbtrs``).
        ``"cyclic-reduction"`` first eliminates each frame's pose ``p_k = (w_k, T_k)``, which couples
        only to that frame's points: with ``H_pp = L_p L_p^T``, ``W = L_p^{-1} H_py`` and
        ``v = L_p^{-1} g_p``, the points solve the block-tridiagonal Schur complement
        ``(H_yy - W^T W) dy = -(g_y - W^T v)`` (blocks of ``3 n``, by
        :func:`solve_block_tridiagonal`), and then ``dp = -L_p^{-T} (v + W dy)``.
        """
        if linear_solver == "pose-schur":
            if self._pose_schur is None:
                self._pose_schur = PoseSchurStep(self._quadratic.point_blocks(), self._coupling)
            solution = self._pose_schur.solve(grad, hessian, damping, certify)
            if solution is not None:
                return solution
            self.pose_fallbacks += 1
            linear_solver = "banded"
        if linear_solver == "banded":
            factor, info = dpbtrf(self._fill_banded(hessian, damping), lower=1, overwrite_ab=1)
            if info != 0:
                return None
            solution, info = dpbtrs(factor, grad.reshape(-1), lower=1)
            return None if info != 0 else -solution.reshape(grad.shape)
        m, a = self.block, 3 * self.n_points
        try:
            if self._upper_points is None:
                self._upper_points = self.upper_blocks()[:, :a, :a]
            diagonal = hessian.copy()
            diagonal[:, np.arange(m), np.arange(m)] += damping
            inv_pose = inverse_cholesky_factor(diagonal[:, a:, a:])  # L_p^{-1}, (N, 6, 6)
            w = inv_pose @ diagonal[:, a:, :a]  # (N, 6, 3n)
            v = np.einsum("kab,kb->ka", inv_pose, grad[:, a:])
            w_t = w.transpose(0, 2, 1)
            schur = diagonal[:, :a, :a] - w_t @ w
            rhs = np.einsum("kab,kb->ka", w_t, v) - grad[:, :a]
            d_y = solve_block_tridiagonal(schur, self._upper_points, rhs)
            d_p = -np.einsum("kba,kb->ka", inv_pose, v + np.einsum("kab,kb->ka", w, d_y))
            return np.concatenate([d_y, d_p], axis=1)
        except LinAlgError:
            return None


def _split(step: FloatArray, n_points: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(dY (N, n, 3), w (N, 3), dT (N, 3))`` from a step of shape (N, m)."""
    w0 = 3 * n_points
    return step[:, :w0].reshape(step.shape[0], n_points, 3), step[:, w0 : w0 + 3], step[:, w0 + 3 :]


@dataclass
class _Iterate:
    """The Levenberg-Marquardt state of :func:`solve_fast` between steps (the current point: ``at``)."""

    at: Evaluation
    history: list[float]
    lam: float
    nu: float = 2.0
    iterations: int = 0
    accepted: int = 0
    decrease: float = np.inf
    change: float = np.inf
    status: str = "max_iterations"

    @property
    def value(self) -> float:
        """F at the current point."""
        return self.at.value

    def damp_more(self) -> bool:
        """Raise lambda after a rejected or failed step; True when it is past :data:`MAX_DAMPING`."""
        self.lam, self.nu = max(self.lam, 1e-12) * self.nu, 2.0 * self.nu
        if self.lam > MAX_DAMPING:
            self.status = "stalled"
            return True
        return False


def _check_fast_options(ftol: float, hessian: str, linear_solver: str, damping: float) -> None:
    check_tolerance(ftol, "ftol")
    if hessian not in ("exact", "gauss-newton"):
        raise InputError(f"hessian must be 'exact' or 'gauss-newton', got {hessian!r}")
    if linear_solver not in LINEAR_SOLVERS:
        choices = ", ".join(repr(name) for name in LINEAR_SOLVERS)
        raise InputError(f"linear_solver must be one of {choices}, got {linear_solver!r}")
    if not (np.isfinite(damping) and damping >= 0):
        raise InputError(f"damping must be finite and >= 0, got {damping!r}")


def _start(
    model: JointHessian, initial: Initial, pm3_temporal_weight: float, ystep: YStep, eliminate_points: bool
) -> tuple[Evaluation, list[float], str]:
    """The start pose, then one Y-step and one Horn step: ``(evaluation, [F_start, F], name)``."""
    problem = model.problem
    rotations, translations, start_name = initial_pose(problem, initial, pm3_temporal_weight)
    fitted = model.fitted(rotations, translations)
    first = model.evaluate(fitted, rotations, translations, fitted).value
    points = ystep.solve_fitted(fitted)
    rotations, translations = horn_absolute_orientation(problem.reference_mm, points)
    fitted = model.fitted(rotations, translations)
    if eliminate_points:
        points = ystep.solve_fitted(fitted)
    at = model.evaluate(points, rotations, translations, fitted)
    return at, [first, at.value], start_name


def _trial(model: JointHessian, ystep: YStep, at: Evaluation, step: FloatArray, eliminate_points: bool) -> Evaluation:
    """The point one step from ``at``: ``R_k Exp(w_k)``, ``T_k + dT_k`` and Y at its optimum (or ``Y + dY``)."""
    d_y, w, d_t = _split(step, model.n_points)
    rotations = at.rotations @ so3.exp(w)
    translations = at.translations + d_t
    fitted = model.fitted(rotations, translations)
    points = ystep.solve_fitted(fitted) if eliminate_points else at.points + d_y
    return model.evaluate(points, rotations, translations, fitted)


def _iterate(model: JointHessian, ystep: YStep, state: _Iterate, options: dict[str, Any]) -> None:
    """Damped Newton steps from ``state`` until a stopping rule holds (module docstring)."""
    tol, ftol, max_iterations = options["tol"], options["ftol"], options["max_iterations"]
    eliminate_points, linear_solver = options["eliminate_points"], options["linear_solver"]
    scale = model.gauss_newton_diagonal()
    grad, hessian = model.gradient_and_hessian_at(state.at, linear_solver)
    taken = True  # the last trial was taken (or this is the start)
    while state.iterations < max_iterations:
        state.iterations += 1
        # Far from the optimum (the last step, taken, changed Y by more than CERTIFIED_CHANGE; or the
        # first step) the pose path may skip its refinement: an inexact Newton step.
        certify = not (eliminate_points and taken and state.change > CERTIFIED_CHANGE)
        step = model.step(grad, hessian, state.lam * scale, linear_solver, certify)
        taken = False
        if step is None:  # H + lambda D not positive definite: damp more
            state.history.append(state.value)
            if state.damp_more():
                return
            continue
        # Predicted decrease of F (twice that of F / 2): -g.d - 1/2 d.H.d with H d = -g - lambda D d.
        predicted = float(-np.vdot(grad, step) + state.lam * np.vdot(scale * step, step))
        trial = _trial(model, ystep, state.at, step, eliminate_points)
        new_value = trial.value
        state.change = relative_change(trial.points, state.at.points)
        value = state.value
        negligible = state.lam <= TRUSTED_DAMPING and predicted <= ftol * value and state.change <= tol
        if new_value < value or (negligible and new_value <= value * (1.0 + ftol)):
            state.decrease = (value - new_value) / new_value if new_value > 0 else 0.0
            rho = (value - new_value) / predicted if predicted > 0 else 1.0
            state.at = trial
            state.accepted += 1
            taken = True
            state.history.append(new_value)
            state.lam, state.nu = state.lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 2.0
            if negligible or (state.decrease <= ftol and state.change <= tol):
                state.status = "converged"
                return
            grad, hessian = model.gradient_and_hessian_at(state.at, linear_solver)
        else:
            state.history.append(value)
            if negligible:
                state.status = "converged"
                return
            if state.damp_more():
                return


def _state_info(state: _Iterate, grad: FloatArray) -> dict[str, Any]:
    """The ``info`` entries of the final state (see :func:`solve_fast`)."""
    return {
        "accepted_steps": state.accepted,
        "final_damping": state.lam,
        "final_relative_decrease": float(state.decrease),
        "final_relative_change": float(state.change),
        "gradient_inf_norm": float(2.0 * np.max(np.abs(grad))),
        "stopping_norm": "max_ki |dy_ki| / max_ki |y_ki| <= tol and relative decrease of F <= ftol",
    }


def solve_fast(
    problem: Problem,
    *,
    initial: Initial = None,
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int | None = None,
    track_objective: bool = True,
    ftol: float = DEFAULT_FTOL,
    hessian: str = "exact",
    damping: float = 1e-8,
    pm3_temporal_weight: float = PM3_TEMPORAL_WEIGHT,
    eliminate_points: bool = True,
    linear_solver: str = "auto",
) -> Result:
    """Minimise F by damped Newton steps on the joint problem (see the module docstring).

    Parameters
    ----------
    problem : Problem
    initial : {"pm3", "identity"}, Result or (R, T), optional
        Starting pose, as for :func:`~pm3opt.alternation.solve_alternation`; Y starts at
        its closed-form optimum for that pose.
    tol : float
        Largest relative change of Y (the alternation's norm) of a converged step.
    max_iterations : int, optional
        Cap on the number of trial steps (factorisations), default :data:`MAX_ITERATIONS`.
    track_objective : bool
        Accepted for the solver contract; F is recorded at every step anyway (it decides
        acceptance).
    ftol : float
        Largest relative decrease of F of a converged step.
    hessian : {"exact", "gauss-newton"}
        Newton's Hessian (quadratic convergence) or the Gauss-Newton one.
    damping : float
        Initial Levenberg-Marquardt ``lambda`` (relative to the Hessian's diagonal).
    pm3_temporal_weight : float
        Temporal weight of the translation-only PM3 start.
    eliminate_points : bool
        Put Y at its optimum for every trial pose (variable projection) instead of ``Y + dY``.
    linear_solver : {"auto", "pose-schur", "banded", "cyclic-reduction"}
        The linear algebra of a step (:meth:`JointHessian.step`). ``"auto"``: ``"pose-schur"``
        for problems of at least :data:`POSE_SCHUR_MIN_POINTS` points (the statistical
        model's 9), where it is the fastest, else ``"banded"``.

    Returns
    -------
    Result
        ``solver="fast"``; ``info`` holds the accepted steps, the final ``lambda``, the
        last relative decrease and change, the gradient's infinity norm, the linear solver
        and (``"pose-schur"``) the steps it left to the banded factorisation.

    Examples
    --------
    >>> from pm3opt.simulate import simulate
    >>> problem = simulate("TRM", temporal_weight=1e-6, rigid_weight=1.0).problem
    >>> result = solve_fast(problem)
    >>> result.status, result.iterations < 50
    ('converged', True)
    """
    cap = check_stopping(tol, max_iterations, MAX_ITERATIONS)
    _check_fast_options(ftol, hessian, linear_solver, damping)
    if linear_solver == "auto":
        linear_solver = "pose-schur" if problem.n_points >= POSE_SCHUR_MIN_POINTS else "banded"
    start = time.perf_counter()
    options: dict[str, Any] = {"tol": tol, "ftol": ftol, "max_iterations": cap}
    with single_threaded_blas():
        quadratic = QuadraticModel.from_problem(problem)
        ystep = YStep(problem, quadratic)
        model = JointHessian(problem, exact=hessian == "exact", model=quadratic)
        at, history, start_name = _start(model, initial, pm3_temporal_weight, ystep, eliminate_points)
        state = _Iterate(at, history, float(damping))
        _iterate(model, ystep, state, {**options, "eliminate_points": eliminate_points,
                                       "linear_solver": linear_solver})  # fmt: skip
        grad = model.gradient_at(state.at)
    if state.status == "stalled" and state.value <= ZERO_OBJECTIVE * max(history[0], 1.0):
        state.status = "converged"  # F is zero to rounding (exact data): nothing is left to lower
    info = {**options, "initial": start_name, "hessian": hessian, **_state_info(state, grad),
            "linear_solver": linear_solver, "pose_fallbacks": model.pose_fallbacks}  # fmt: skip
    status, iterations = state.status, state.iterations
    at = state.at
    return build_result(
        "fast", at.points, at.rotations, at.translations, objective=state.value, history=state.history,
        iterations=iterations, status=status, started=start, info=info,
        log=(
            f"start: {start_name}, then one Y-step and one Horn step",
            f"{status} after {iterations} steps ({state.accepted} accepted), relative decrease "
            f"{state.decrease:.3g}, relative change {state.change:.3g}",
        ),
    )  # fmt: skip
