"""Rigid transforms: Horn's quaternion pose step (batched) and the contract's angles.

Quaternions are scalar first, ``(w, x, y, z)``, as the contract writes them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "angles_deg_from_matrix",
    "horn_absolute_orientation",
    "matrix_from_angles_deg",
    "matrix_from_quaternion",
    "quaternion_from_matrix",
]

FloatArray = NDArray[np.float64]


def matrix_from_quaternion(quaternion: ArrayLike) -> FloatArray:
    """Rotation matrices from unit quaternions ``(w, x, y, z)``, shape (..., 4) -> (..., 3, 3)."""
    q = np.asarray(quaternion, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quaternion_from_matrix(rotations: ArrayLike) -> FloatArray:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0``, shape (..., 3, 3) -> (..., 4)."""
    from scipy.spatial.transform import Rotation

    r = np.asarray(rotations, dtype=float)
    xyzw = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat()
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return wxyz.reshape((*r.shape[:-2], 4))


def angles_deg_from_matrix(rotations: ArrayLike) -> FloatArray:
    """Contract angles ``(rot_lr_deg, rot_ap_deg, rot_si_deg)``, shape (..., 3, 3) -> (..., 3).

    ``R = Rz(si) Ry(ap) Rx(lr)`` on ``(lr, ap, si)`` vectors, i.e. scipy
    ``Rotation.from_euler("ZYX", [roll, yaw, pitch])``; returned in the order pitch
    (about lr), yaw (about ap), roll (about si).
    """
    from scipy.spatial.transform import Rotation

    r = np.asarray(rotations, dtype=float)
    zyx = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_euler("ZYX", degrees=True)
    return zyx[:, ::-1].reshape((*r.shape[:-2], 3))


def matrix_from_angles_deg(angles_deg: ArrayLike) -> FloatArray:
    """Inverse of :func:`angles_deg_from_matrix`: ``(lr, ap, si)`` degrees -> matrices."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(angles_deg, dtype=float)
    flat = a.reshape(-1, 3)[:, ::-1]
    return Rotation.from_euler("ZYX", flat, degrees=True).as_matrix().reshape((*a.shape[:-1], 3, 3))


def _horn_matrix_map() -> FloatArray:
    """Constant map from vec(S) (9,) to Horn's symmetric 4x4 matrix N (16,)."""
    c = np.zeros((3, 3, 4, 4))
    # (row, col) of N and the (a, b) entries of S with their signs, Horn (1987) eq. (4.5).
    entries = {
        (0, 0): [(0, 0, 1), (1, 1, 1), (2, 2, 1)],
        (0, 1): [(1, 2, 1), (2, 1, -1)],
        (0, 2): [(2, 0, 1), (0, 2, -1)],
        (0, 3): [(0, 1, 1), (1, 0, -1)],
        (1, 1): [(0, 0, 1), (1, 1, -1), (2, 2, -1)],
        (1, 2): [(0, 1, 1), (1, 0, 1)],
        (1, 3): [(2, 0, 1), (0, 2, 1)],
        (2, 2): [(0, 0, -1), (1, 1, 1), (2, 2, -1)],
        (2, 3): [(1, 2, 1), (2, 1, 1)],
        (3, 3): [(0, 0, -1), (1, 1, -1), (2, 2, 1)],
    }
    for (r, col), terms in entries.items():
        for a, b, sign in terms:
            c[a, b, r, col] = sign
            c[a, b, col, r] = sign
    return c.reshape(9, 16)


def _quaternion_matrix_map() -> FloatArray:
    """Constant map from the outer product q q^T (16,) to the rotation matrix (9,).

    ``R(q)`` of a unit quaternion ``(w, x, y, z)`` is quadratic in q:
    ``R = (w^2 - |v|^2) I + 2 v v^T + 2 w [v]_x``.
    """
    w, x, y, z = range(4)
    m = np.zeros((4, 4, 3, 3))
    squares = {0: (1, 1, -1, -1), 1: (1, -1, 1, -1), 2: (1, -1, -1, 1)}  # signs of w^2, x^2, y^2, z^2
    for i, signs in squares.items():
        for a, sign in enumerate(signs):
            m[a, a, i, i] = sign
    # 2 (v v^T)_ij + 2 w [v]_x ij for i != j, each product q_a q_b split over (a, b) and (b, a).
    products = {
        (0, 1): [((x, y), 1), ((w, z), -1)], (0, 2): [((x, z), 1), ((w, y), 1)],
        (1, 0): [((x, y), 1), ((w, z), 1)], (1, 2): [((y, z), 1), ((w, x), -1)],
        (2, 0): [((x, z), 1), ((w, y), -1)], (2, 1): [((y, z), 1), ((w, x), 1)],
    }  # fmt: skip
    for (i, j), terms in products.items():
        for (a, b), sign in terms:
            m[a, b, i, j] += sign
            m[b, a, i, j] += sign
    return m.reshape(16, 9)


_HORN_MAP = _horn_matrix_map()
_QUAT_MAP = _quaternion_matrix_map()


def horn_absolute_orientation(reference_mm: ArrayLike, points_mm: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Least-squares rigid poses, batched: ``min_{R,T} sum_i |y_ki - R x_i - T|^2`` per frame.

    Horn's closed form: with centred points, the optimal unit quaternion is the
    eigenvector of the largest eigenvalue of a symmetric 4x4 matrix ``N_k`` built from the
    cross-covariance ``S_k = sum_i (x_i - x_mean)(y_ki - y_mean_k)^T``; then
    ``T_k = y_mean_k - R_k x_mean``. All frames are solved in one batched call.

    Parameters
    ----------
    reference_mm : array_like, shape (n, 3)
        ``x_i``, the same for every frame.
    points_mm : array_like, shape (N, n, 3)
        ``y_ki``.

    Returns
    -------
    rotations : ndarray, shape (N, 3, 3)
    translations_mm : ndarray, shape (N, 3)

    References
    ----------
    .. [1] B. K. P. Horn, "Closed-form solution of absolute orientation using unit
           quaternions", J. Opt. Soc. Am. A 4(4), 629-642 (1987).
    """
    x = np.asarray(reference_mm, dtype=float)
    y = np.asarray(points_mm, dtype=float)
    n_frames = y.shape[0]
    x_mean = x.mean(axis=0)
    y_mean = y.mean(axis=1)
    s = np.matmul((x - x_mean).T, y - y_mean[:, None, :])  # S[k, a, b] = sum_i xc_ia yc_kib
    n_mat = (s.reshape(n_frames, 9) @ _HORN_MAP).reshape(n_frames, 4, 4)
    _, vectors = np.linalg.eigh(n_mat)  # batched; ascending eigenvalues
    q = vectors[:, :, -1]
    outer = (q[:, :, None] * q[:, None, :]).reshape(n_frames, 16)
    rotations = (outer @ _QUAT_MAP).reshape(n_frames, 3, 3)
    translations = y_mean - rotations @ x_mean
    return rotations, translations
