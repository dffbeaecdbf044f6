"""The fast solver's Newton system solved through the poses: exact Schur complement, iterative refinement.

The damped Newton system of :mod:`pm3opt.fast` has, with the unknowns split into the points
``Y`` and the poses ``p = (w, T)``, the form

    [ A    B ] [d_y]     [g_y]
    [ B^T  C ] [d_p] = - [g_p],

where ``A`` (the y-y part: data, temporal, rigid and prior terms, plus the damping) does
not depend on the poses, couples the frames only through the temporal term (diagonal
``E_k = -diag(w_t c_k a_j)`` between frames k and k + 1) and separates by point; ``B`` is
frame-local (``B_ki = w_r [R_k [x_i]_x, -I]``) and ``C`` block diagonal (6 x 6 per frame).
The poses solve the Schur complement ``S d_p = -(g_p - B^T A^{-1} g_y)`` with
``S = C - B^T A^{-1} B``, and then ``d_y = -A^{-1} (g_y + B d_p)``.

``S`` is dense (``A^{-1}`` couples every pair of frames), but with ``D_k`` the diagonal
3 x 3 blocks of ``A``, ``A^{-1} = D^{-1} - D^{-1} E D^{-1} + D^{-1} E D^{-1} E D^{-1} - ...``
with ``eps = max ||D_k^{-1}|| (|E_{k-1}| + |E_k|)`` (:attr:`PoseSchurStep.coupling_ratio`,
bounded by Gershgorin's discs): where the rigid term dominates the temporal one (the
statistical model: ``w_r`` about 500, ``w_t`` about 5e-4, ``eps`` about 2e-6) the entries
of ``S`` fall off by about ``eps`` per frame of distance. The first three terms give the
block-pentadiagonal ``S_b`` (:meth:`PoseSchurStep._pose_factor`; 6 x 6 blocks, a band of
17 sub-diagonals over 6 N unknowns), which is factored; what it leaves out is of order
``eps^3``. The exact solution follows by iterative refinement: with
``s = A^{-1} (g_y + B d_p)`` (:meth:`PoseSchurStep.solve_points`, the series to
:data:`SERIES_ERROR`, three terms here), the residual of the pose rows is
``r = -g_p - C d_p + B^T s`` exactly, and ``d_p <- d_p + S_b^{-1} r``. The error contracts
by the spectral radius of ``I - S_b^{-1} S`` per correction; the refinement stops after
the first pass when its correction is at most :data:`ONE_PASS` of the step (the usual case:
the step is then exact to the rounding of a direct solve), or later when a correction is at
most :data:`REFINED` of the step and :data:`CONTRACTION` of the previous one; and
``d_y = -(s + W dd_p)`` (``W = D^{-1} B``) takes the last correction ``dd_p`` through
``D^{-1}`` (its error ``eps |dd_p|``, far below rounding). With ``certify=False`` (the
fast solver's steps far from the optimum) only the block-tridiagonal part of ``S`` is
factored and no refinement is made: an inexact Newton step, about 1e-6 of the step away.

Where ``eps`` exceeds :data:`MAX_COUPLING` (a strong temporal term: the paper-temporal
reading), a factorisation fails (``H + lambda D`` not positive definite, or too close to
it) or the refinement does not contract, :meth:`PoseSchurStep.solve` returns None and the
caller takes the whole banded factorisation, which decides. The cost per exact step: one
banded Cholesky of ``S_b`` (6 N unknowns), batched 3 x 3 and 6 x 6 products over frames and
points and one refinement pass, instead of one banded Cholesky of ``(3 n + 6) N`` unknowns
with ``3 n + 6`` sub-diagonals (33 for the statistical model's 9 points).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpbtrf, dpbtrs

__all__ = ["CONTRACTION", "MAX_COUPLING", "REFINED", "PoseSchurStep", "symmetric_inverse_3x3"]

FloatArray = NDArray[np.float64]

#: A refinement stops when its correction is at most this share of the pose step ...
REFINED = 1e-9

#: ... and at most this share of the previous correction (the measured contraction).
CONTRACTION = 1e-2

#: Refinement passes before giving up (the caller then factors the whole band).
MAX_PASSES = 4

#: Largest coupling ratio ``eps`` for which the pose path is tried at all.
MAX_COUPLING = 1e-3

#: Relative error of the series for ``A^{-1}`` (:meth:`PoseSchurStep.solve_points`): an error
#: ``delta`` of ``s = A^{-1} v`` reaches the pose step amplified by about ``|C| / lambda_min(S)``
#: (3e4 on the statistical model, where ``eps`` is 2e-6 and three terms leave 7e-18), so
#: 1e-17 keeps it below 1e-12 of the step.
SERIES_ERROR = 1e-17

#: Pose unknowns per frame (rotation increment, translation).
POSE = 6

#: Rows of ``S_b``'s lower banded storage: the diagonal and 17 sub-diagonals (two frames).
BAND_ROWS = 3 * POSE

#: After the first refinement pass, a correction at most this share of the pose step ends it.
ONE_PASS = 1e-10

_POSE_DIAGONAL = np.arange(POSE)
_POINT_DIAGONAL = np.arange(3)


def symmetric_inverse_3x3(blocks: FloatArray) -> FloatArray:
    """Inverses of symmetric 3 x 3 matrices by their adjugate, batched: shape (..., 3, 3).

    Only the upper triangle is read. Meant for well-conditioned blocks (here diagonal blocks
    dominated by ``w_r I``); there it equals ``numpy.linalg.inv`` to rounding, at a fifth of
    its cost on a few hundred blocks.
    """
    entries = np.ascontiguousarray(blocks.reshape(-1, 9).T)  # one contiguous row per entry
    a00, a01, a02, _, a11, a12, _, _, a22 = entries
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    scale = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    out = np.empty_like(entries)
    for row, cofactor in ((0, c00), (1, c01), (2, c02), (4, c11), (5, c12), (8, c22)):
        np.multiply(cofactor, scale, out=out[row])
    out[3], out[6], out[7] = out[1], out[2], out[5]
    return np.ascontiguousarray(out.T).reshape(blocks.shape)


#: Where the blocks of ``S_b`` go in its lower banded storage ``band[k, c, r - c]``: the lower
#: triangle of each diagonal block (rows, columns), and every entry of ``S_{k+1, k}`` (rows of
#: frame k + 1, columns of frame k, offsets 1 to 11).
_DIAGONAL_ENTRIES = np.tril_indices(POSE)
_LOWER_ENTRIES = tuple(index.ravel() for index in np.indices((POSE, POSE)))


class PoseSchurStep:
    """The Newton step of :class:`~pm3opt.fast.JointHessian` through the poses (module docstring).

    Parameters
    ----------
    point_blocks : ndarray, shape (n, N, 3, 3)
        Diagonal blocks of ``A`` without damping, ordered (point, frame), as
        :meth:`~pm3opt.model.QuadraticModel.point_blocks` gives them.
    coupling : ndarray, shape (N - 1, 3)
        ``w_t c_k a_j``: ``A[k, k+1] = -diag(coupling[k])`` for every point.
    """

    def __init__(self, point_blocks: FloatArray, coupling: FloatArray) -> None:
        n, n_frames = point_blocks.shape[:2]
        self.n_points, self.n_frames = n, n_frames
        self._blocks = np.ascontiguousarray(point_blocks.transpose(1, 0, 2, 3))  # D_k without damping, (N, n, 3, 3)
        self._coupling = np.ascontiguousarray(coupling[:, None, :])  # -E_k, the same for every point, (N - 1, 1, 3)
        self._off = -np.tile(coupling, (1, n))[:, :, None]  # E_k on the y entries, (N - 1, 3n, 1)
        (self._d_rows, self._d_cols), (self._o_rows, self._o_cols) = _DIAGONAL_ENTRIES, _LOWER_ENTRIES
        self._d_offsets = self._d_rows - self._d_cols
        self._o_offsets = POSE + self._o_rows - self._o_cols
        self.coupling_ratio = _coupling_ratio(self._blocks, coupling)
        #: Terms of the series for ``A^{-1}``: ``eps^terms <= SERIES_ERROR``.
        self.terms = _series_terms(self.coupling_ratio)

    def solve_points(self, inverse_blocks: FloatArray, values: FloatArray) -> FloatArray:
        """``A^{-1} v`` for ``v`` of shape (N, n, 3), by the series ``sum_j (-D^{-1} E)^j D^{-1} v``.

        ``inverse_blocks`` holds ``D_k^{-1}`` per frame and point, (N, n, 3, 3). After
        :attr:`terms` terms the error is at most ``eps^terms / (1 - eps)`` of ``|D^{-1} v|``
        (:data:`SERIES_ERROR`, below rounding).
        """
        first = np.einsum("kiab,kib->kia", inverse_blocks, values)
        out, shifted = first, np.empty_like(values)
        for _ in range(self.terms - 1):
            # (-E x)_k = c_{k-1} x_{k-1} + c_k x_{k+1}: the temporal coupling of frame k with its neighbours
            shifted[0] = 0.0
            np.multiply(self._coupling, out[:-1], out=shifted[1:])
            shifted[:-1] += self._coupling * out[1:]
            out = first + np.einsum("kiab,kib->kia", inverse_blocks, shifted)
        return out

    def _pose_factor(
        self,
        b: FloatArray,
        c: FloatArray,
        damping_p: FloatArray,
        w: FloatArray,
        inverse: FloatArray,
        second_order: bool = True,
    ) -> FloatArray | None:
        """Banded Cholesky factor of the block-pentadiagonal ``S_b`` (lower, 17 sub-diagonals).

        With ``U_k = E_k W_k``, ``V_k = E_k W_{k+1}`` (both for the interval k, k + 1):
        ``S_kk = C_k - W_k^T B_k - U_k^T D_{k+1}^{-1} U_k - V_{k-1}^T D_{k-1}^{-1} V_{k-1}``,
        ``S_{k+1,k} = W_{k+1}^T U_k`` and ``S_{k+2,k} = -V_{k+1}^T D_{k+1}^{-1} U_k``: the
        terms of ``A^{-1} = D^{-1} - D^{-1} E D^{-1} + D^{-1} E D^{-1} E D^{-1}``; what is left
        is of order ``eps^3`` relative. ``second_order=False`` keeps the first two terms only
        (block tridiagonal, ``eps^2`` left; the third block row of the band stays zero).
        """
        n_frames, n, a = self.n_frames, self.n_points, 3 * self.n_points
        diagonal = c - b.transpose(0, 2, 1) @ w  # C_k - B_k^T D_k^{-1} B_k
        diagonal[:, _POSE_DIAGONAL, _POSE_DIAGONAL] += damping_p
        band = np.zeros((n_frames, POSE, BAND_ROWS))  # band[k, c, r - c] = S[6k + r, 6k + c]
        if n_frames > 1 and not second_order:
            lower = w[1:].transpose(0, 2, 1) @ (self._off * w[:-1])  # S_{k+1,k} = W_{k+1}^T E_k W_k
            band[:-1, self._o_cols, self._o_offsets] = lower[:, self._o_rows, self._o_cols]
        elif n_frames > 1:
            u, v = self._off * w[:-1], self._off * w[1:]  # E_k W_k, E_k W_{k+1}
            p = (inverse[1:] @ u.reshape(n_frames - 1, n, 3, POSE)).reshape(n_frames - 1, a, POSE)
            q = (inverse[:-1] @ v.reshape(n_frames - 1, n, 3, POSE)).reshape(n_frames - 1, a, POSE)
            diagonal[:-1] -= u.transpose(0, 2, 1) @ p
            diagonal[1:] -= v.transpose(0, 2, 1) @ q
            lower = w[1:].transpose(0, 2, 1) @ u  # S_{k+1,k}
            band[:-1, self._o_cols, self._o_offsets] = lower[:, self._o_rows, self._o_cols]
            if n_frames > 2:
                second = -(v[1:].transpose(0, 2, 1) @ p[:-1])  # S_{k+2,k}
                band[:-2, self._o_cols, self._o_offsets + POSE] = second[:, self._o_rows, self._o_cols]
        band[:, self._d_cols, self._d_offsets] = diagonal[:, self._d_rows, self._d_cols]
        factor, info = dpbtrf(band.reshape(n_frames * POSE, BAND_ROWS).T, lower=1, overwrite_ab=1)
        return None if info != 0 else factor

    def solve(
        self, grad: FloatArray, columns: FloatArray, damping: FloatArray, certify: bool = True
    ) -> FloatArray | None:
        """``-(H + diag(damping))^{-1} g``, shape (N, m); None where it cannot vouch for the result.

        Parameters
        ----------
        grad : ndarray, shape (N, m)
            The gradient, ``m = 3 n + 6`` entries per frame ordered ``(y_k1..y_kn, w_k, T_k)``.
        columns : ndarray, shape (N, m, 6)
            The Hessian's pose columns per frame (:meth:`~pm3opt.fast.JointHessian.gradient_and_hessian`
            with ``"banded"``): ``B_k`` on the y rows, ``C_k`` on the pose rows.
        damping : ndarray, shape (N, m)
        certify : bool
            Refine until the result is exact to rounding (the default). False: the solution
            with the block-tridiagonal ``S_b`` alone and ``d_y = -D^{-1} (g_y + B d_p)``,
            without a refinement pass (an inexact Newton step, for steps far from the optimum:
            its error, about 1e-6 of the step on the statistical model's problems, only
            changes the path, not the optimum; see :func:`pm3opt.fast.solve_fast`).

        Returns
        -------
        ndarray, shape (N, m), or None
            None when the coupling is too strong for the series, ``S_b`` is not positive
            definite or the refinement does not contract as required (then the whole banded
            factorisation decides).
        """
        n_frames, n, a = self.n_frames, self.n_points, 3 * self.n_points
        if self.coupling_ratio > MAX_COUPLING:
            return None
        b, c = columns[:, :a, :], columns[:, a:, :]
        blocks = self._blocks.copy()
        blocks[:, :, _POINT_DIAGONAL, _POINT_DIAGONAL] += damping[:, :a].reshape(n_frames, n, 3)
        inverse = symmetric_inverse_3x3(blocks)
        w = (inverse @ b.reshape(n_frames, n, 3, POSE)).reshape(n_frames, a, POSE)
        factor = self._pose_factor(b, c, damping[:, a:], w, inverse, second_order=certify)
        if factor is None:
            return None
        if not certify:
            g_y, g_p = grad[:, :a], grad[:, a:]
            y_part = np.einsum("kiab,kib->kia", inverse, g_y.reshape(n_frames, n, 3)).reshape(n_frames, a)
            rhs = (b.transpose(0, 2, 1) @ y_part[:, :, None])[..., 0] - g_p
            d_p = dpbtrs(factor, rhs.reshape(-1), lower=1)[0].reshape(n_frames, POSE)
            return np.concatenate([-(y_part + (w @ d_p[:, :, None])[..., 0]), d_p], axis=1)
        return self._refine(grad, columns, damping[:, a:], w, inverse, factor)

    def _refine(
        self,
        grad: FloatArray,
        columns: FloatArray,
        damping_p: FloatArray,
        w: FloatArray,
        inverse: FloatArray,
        factor: FloatArray,
    ) -> FloatArray | None:
        """Iterative refinement of the pose step on the exact Schur complement (module docstring)."""
        n_frames, n, a = self.n_frames, self.n_points, 3 * self.n_points
        g_y, g_p = grad[:, :a], grad[:, a:]
        b_t = columns[:, :a].transpose(0, 2, 1)
        # First solve with D^{-1} for A^{-1} in the right-hand side (g_y is zero to rounding after a Y-step).
        rhs = (w.transpose(0, 2, 1) @ g_y[:, :, None])[..., 0] - g_p
        d_p = dpbtrs(factor, rhs.reshape(-1), lower=1)[0].reshape(n_frames, POSE)
        previous = np.inf
        for _ in range(MAX_PASSES):
            product = (columns @ d_p[:, :, None])[..., 0]  # (B d_p, C d_p)
            s = self.solve_points(inverse, (g_y + product[:, :a]).reshape(n_frames, n, 3)).reshape(n_frames, a)
            # The pose rows' residual with d_y = -s = -A^{-1} (g_y + B d_p), which solves the y rows exactly.
            residual = (b_t @ s[:, :, None])[..., 0] - g_p - product[:, a:] - damping_p * d_p
            correction = dpbtrs(factor, residual.reshape(-1), lower=1)[0].reshape(n_frames, POSE)
            d_p = d_p + correction
            size, scale = float(np.abs(correction).max()), float(np.abs(d_p).max())
            if size <= (ONE_PASS if previous == np.inf else REFINED) * scale and (
                previous == np.inf or size <= CONTRACTION * previous or previous <= REFINED * scale
            ):
                d_y = -(s + (w @ correction[:, :, None])[..., 0])
                return np.concatenate([d_y, d_p], axis=1)
            if previous < np.inf and size > 0.5 * previous:
                return None  # not contracting: not a problem for the pose path
            previous = size
        return None


def _series_terms(ratio: float) -> int:
    """Terms of the series for ``A^{-1}`` such that ``ratio^terms <= SERIES_ERROR`` (1 when uncoupled)."""
    if ratio <= 0.0:
        return 1
    if ratio >= 1.0:
        return 0
    return max(1, int(np.ceil(np.log(SERIES_ERROR) / np.log(ratio))))


def _coupling_ratio(blocks: FloatArray, coupling: FloatArray) -> float:
    """``eps``, bounded by ``max_k,i (|E_{k-1}| + |E_k|) / lambda_min(D_ki)``, ``lambda_min`` by Gershgorin's discs.

    ``D_ki`` without damping: the damping only raises ``lambda_min``. Infinite where a disc
    reaches zero (the bound says nothing; the caller does not try the pose path).
    """
    n_frames = blocks.shape[0]
    if n_frames < 2:
        return 0.0
    degree = np.zeros(n_frames)
    strength = np.max(np.abs(coupling), axis=1)
    degree[:-1] += strength
    degree[1:] += strength
    magnitude = np.abs(blocks)
    row_sums = magnitude[..., 0] + magnitude[..., 1] + magnitude[..., 2]  # (N, n, 3)
    diagonal = np.diagonal(blocks, axis1=2, axis2=3)
    discs = diagonal - (row_sums - np.abs(diagonal))  # Gershgorin: lambda_min >= the smallest of these
    if np.any(discs <= 0):
        return np.inf
    return float(np.max(degree[:, None, None] / discs))
