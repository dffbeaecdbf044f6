"""Symmetric positive definite block-tridiagonal systems: block cyclic reduction, selected inversion.

The Hessian of F, with the unknowns ordered frame by frame, is block tridiagonal because
only the temporal term couples frames. :func:`solve_block_tridiagonal` (batched block
cyclic reduction, no Python loop over frames) is the fast solver's
``linear_solver="cyclic-reduction"`` (:mod:`pm3opt.fast`; its default steps are the pose
path of :mod:`pm3opt.poseschur` and LAPACK's banded Cholesky);
:func:`block_tridiagonal_inverse_diagonal` gives the diagonal blocks of the inverse for
per-frame uncertainty (a sequential recursion of N small factorisations);
:func:`single_threaded_blas` runs BLAS and LAPACK on one thread for such small systems."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from scipy.linalg.lapack import dpotrf, dtrtri

__all__ = [
    "block_tridiagonal_inverse_diagonal",
    "inverse_cholesky_factor",
    "single_threaded_blas",
    "solve_block_tridiagonal",
]

FloatArray = NDArray[np.float64]

#: Largest block inverted by one (augmented) batched Cholesky in
#: :func:`inverse_cholesky_factor`.
LEAF_SIZE = 6

#: Systems of at most this many blocks are solved by one dense Cholesky in
#: :func:`solve_block_tridiagonal` (the last levels of the reduction).
DENSE_BLOCKS = 4

_BLAS_LOCK = threading.Lock()
_BLAS_STATE: dict[str, Any] = {"controller": None, "depth": 0, "limit": None}


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """A context in which BLAS and LAPACK (numpy's and scipy's OpenBLAS) run on one thread.

    The systems here are small (a banded Cholesky of a few thousand unknowns with tens of
    super-diagonals takes about a millisecond on one core): splitting their many small
    level-2 and level-3 operations over threads only adds synchronisation, and on a shared,
    loaded machine OpenBLAS's spinning threads made the same factorisation up to a thousand
    times slower. The limit (``threadpoolctl``) is set on the first entry and lifted on the
    last exit, also when several Python threads or nested calls use it at once.
    """
    state = _BLAS_STATE
    with _BLAS_LOCK:
        if state["depth"] == 0:
            if state["controller"] is None:
                from threadpoolctl import ThreadpoolController

                state["controller"] = ThreadpoolController()
            state["limit"] = state["controller"].limit(limits=1, user_api="blas")
        state["depth"] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            state["depth"] -= 1
            if state["depth"] == 0:
                state["limit"].restore_original_limits()
                state["limit"] = None


def _inverse_cholesky_augmented(blocks: FloatArray) -> FloatArray:
    """``L^{-1}`` for SPD blocks ``A = L L^T`` from one Cholesky of ``[[A, I], [I, c I]]``.

    The lower-left block of that factor is ``L^{-T}`` (a triangular solve inside the
    factorisation); ``c`` only keeps the trailing block positive definite and is not used.
    """
    count, m = blocks.shape[:2]
    augmented = np.zeros((count, 2 * m, 2 * m))
    augmented[:, :m, :m] = blocks
    idx = np.arange(m)
    augmented[:, idx, m + idx] = 1.0
    augmented[:, m + idx, idx] = 1.0
    augmented[:, m + idx, m + idx] = 1e200
    return np.linalg.cholesky(augmented)[:, m:, :m].transpose(0, 2, 1)


def inverse_cholesky_factor(blocks: FloatArray) -> FloatArray:
    """Inverse Cholesky factors ``L^{-1}`` of a batch of SPD matrices, shape (K, m, m).

    Recursively split in halves,
    ``L^{-1} = [[L11^{-1}, 0], [-L22^{-1} L21 L11^{-1}, L22^{-1}]]`` with
    ``L21 = A21 L11^{-T}`` and ``L22`` the factor of the Schur complement
    ``A22 - L21 L21^T``, down to blocks of at most :data:`LEAF_SIZE` that go to
    :func:`_inverse_cholesky_augmented`. Batched Cholesky factorisations stay small
    (LAPACK's fast unblocked path); everything else is batched matrix products.

    Raises
    ------
    numpy.linalg.LinAlgError
        If a block is not positive definite.
    """
    m = blocks.shape[1]
    if m <= LEAF_SIZE:
        return _inverse_cholesky_augmented(blocks)
    h = m // 2
    inv11 = inverse_cholesky_factor(blocks[:, :h, :h])
    l21 = blocks[:, h:, :h] @ inv11.transpose(0, 2, 1)
    inv22 = inverse_cholesky_factor(blocks[:, h:, h:] - l21 @ l21.transpose(0, 2, 1))
    out = np.zeros_like(blocks)
    out[:, :h, :h] = inv11
    out[:, h:, h:] = inv22
    out[:, h:, :h] = -(inv22 @ (l21 @ inv11))
    return out


def solve_block_tridiagonal(diagonal: FloatArray, upper: FloatArray, rhs: FloatArray) -> FloatArray:
    """Solve a symmetric positive definite block-tridiagonal system by block cyclic reduction.

    Parameters
    ----------
    diagonal : ndarray, shape (K, m, m)
        Diagonal blocks ``A_k``.
    upper : ndarray, shape (K - 1, m, m)
        ``B_k``, the block in row k and column k + 1 (the one below the diagonal is ``B_k^T``).
    rhs : ndarray, shape (K, m)

    Returns
    -------
    x : ndarray, shape (K, m)

    Raises
    ------
    numpy.linalg.LinAlgError
        If the matrix is not positive definite.

    Notes
    -----
    The odd blocks are eliminated in favour of the even ones, which leaves a
    block-tridiagonal system of half the size with
    ``A'_j = A_2j - B_2j A_2j+1^-1 B_2j^T - B_2j-1^T A_2j-1^-1 B_2j-1`` and
    ``B'_j = -B_2j A_2j+1^-1 B_2j+1``; it is solved in the same way and the odd unknowns
    follow by back-substitution. This is block Cholesky in the odd-even order, so the
    pivots ``A_2j+1`` are all positive definite exactly when the matrix is (a failed
    batched Cholesky says it is not). The work is O(K m^3) in about ``log2 K`` batched
    passes, without a Python loop over blocks.
    """
    a, b, f = diagonal, upper, rhs
    count, m = a.shape[:2]
    if count <= max(DENSE_BLOCKS, 1):  # a few blocks left: one dense Cholesky
        dense = np.zeros((count, m, count, m))
        idx = np.arange(count)
        dense[idx, :, idx, :] = a
        dense[idx[:-1], :, idx[1:], :] = b
        dense[idx[1:], :, idx[:-1], :] = b.transpose(0, 2, 1)
        low = np.linalg.cholesky(dense.reshape(count * m, count * m))
        return scipy.linalg.cho_solve((low, True), f.reshape(-1), check_finite=False).reshape(count, m)
    inv = inverse_cholesky_factor(a[1::2])  # L_o^{-1}, odd blocks o = 2q + 1
    b_left, b_right = b[0::2], b[1::2]  # B_{o-1} (always there), B_o (when o + 1 < K)
    n_odd, n_right = inv.shape[0], b_right.shape[0]
    w_left = inv @ b_left.transpose(0, 2, 1)  # L_o^{-1} B_{o-1}^T
    w_right = inv[:n_right] @ b_right  # L_o^{-1} B_o
    w_rhs = np.einsum("qab,qb->qa", inv, f[1::2])  # L_o^{-1} f_o
    a_even, f_even = a[0::2].copy(), f[0::2].copy()
    a_even[:n_odd] -= w_left.transpose(0, 2, 1) @ w_left
    f_even[:n_odd] -= np.einsum("qba,qb->qa", w_left, w_rhs)
    a_even[1:] -= w_right.transpose(0, 2, 1) @ w_right
    f_even[1:] -= np.einsum("qba,qb->qa", w_right, w_rhs[:n_right])
    b_even = -(w_left[:n_right].transpose(0, 2, 1) @ w_right)
    x_even = solve_block_tridiagonal(a_even, b_even, f_even)
    v = w_rhs - np.einsum("qab,qb->qa", w_left, x_even[:n_odd])
    v[:n_right] -= np.einsum("qab,qb->qa", w_right, x_even[1 : n_right + 1])
    x = np.empty_like(f)
    x[0::2] = x_even
    x[1::2] = np.einsum("qba,qb->qa", inv, v)  # L_o^{-T} v
    return x


def block_tridiagonal_inverse_diagonal(diagonal: FloatArray, upper: FloatArray) -> FloatArray:
    """Diagonal blocks of the inverse of a symmetric positive definite block-tridiagonal matrix.

    Parameters
    ----------
    diagonal : ndarray, shape (N, m, m)
        ``D_k``.
    upper : ndarray, shape (N - 1, m, m)
        ``U_k = H[k, k+1]``.

    Returns
    -------
    ndarray, shape (N, m, m)
        ``(H^{-1})[k, k]``.

    Raises
    ------
    numpy.linalg.LinAlgError
        If a Schur complement is not positive definite.
    """
    n_frames = diagonal.shape[0]
    s_inv = np.empty_like(diagonal)
    current = diagonal[0]
    for k in range(n_frames):  # the recursion is sequential; N small matrices
        inv_factor = _inverse_cholesky_factor_one(current)  # S_k = L L^T, L^{-1}
        s_inv[k] = inv_factor.T @ inv_factor
        if k + 1 < n_frames:
            w = inv_factor @ upper[k]
            current = diagonal[k + 1] - w.T @ w  # D_{k+1} - U_k^T S_k^{-1} U_k
    out = np.empty_like(diagonal)
    out[-1] = s_inv[-1]
    for k in range(n_frames - 2, -1, -1):
        gain = s_inv[k] @ upper[k]
        out[k] = s_inv[k] + gain @ out[k + 1] @ gain.T
    return 0.5 * (out + out.transpose(0, 2, 1))


def _inverse_cholesky_factor_one(matrix: FloatArray) -> FloatArray:
    """``L^{-1}`` of one symmetric positive definite matrix ``A = L L^T`` (LAPACK potrf, trtri: no Python overhead).

    Raises
    ------
    numpy.linalg.LinAlgError
        If it is not positive definite.
    """
    factor, info = dpotrf(matrix, lower=1, clean=1)
    if info == 0:
        factor, info = dtrtri(factor, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError("the matrix is not positive definite")
    return np.asarray(factor)
