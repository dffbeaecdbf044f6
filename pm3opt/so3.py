"""SO(3), the one home for rotations: hat, exp/log, Horn's pose step, angles, distances.

Every solver, cross-check and study takes its rotation helpers from here:

- :func:`hat` (``[a]_x``), :func:`exp` (Rodrigues), :func:`log` (rotation vector),
  :func:`project` (nearest rotation), :func:`random` (Haar);
- :func:`horn_absolute_orientation`, the batched closed-form pose step [1]_;
- the contract's angles (:func:`angles_deg_from_matrix`, :func:`matrix_from_angles_deg`)
  and quaternions (scalar first, ``(w, x, y, z)``, as the contract writes them);
- :func:`angle_between_deg`, the angle of ``R_a^T R_b``.

Public functions check their inputs the way :mod:`scipy.spatial.transform` does and raise
:class:`~pm3opt.errors.InputError` (a ``ValueError``) saying what was expected and what came.

References
----------
.. [1] B. K. P. Horn, "Closed-form solution of absolute orientation using unit
       quaternions", J. Opt. Soc. Am. A 4(4), 629-642 (1987).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError

__all__ = [
    "angle_between_deg",
    "angles_deg_from_matrix",
    "check_matrices",
    "exp",
    "hat",
    "horn_absolute_orientation",
    "log",
    "matrix_from_angles_deg",
    "matrix_from_quaternion",
    "project",
    "quaternion_from_matrix",
    "random",
]

FloatArray = NDArray[np.float64]

#: Rotation angle (rad) below which :func:`exp` uses the Taylor series of its coefficients.
SMALL_ANGLE = 1e-4

#: Smallest spread of the reference points, relative to their size, that fixes a rotation in
#: :func:`horn_absolute_orientation` (the second singular value of the centred points).
COLLINEAR_TOLERANCE = 1e-9


def _as_float(value: ArrayLike, name: str) -> FloatArray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"Expected `{name}` to be an array of numbers") from None
    if not np.all(np.isfinite(array)):
        raise InputError(f"Expected `{name}` to be finite")
    return array


def check_vectors(vectors: ArrayLike, name: str = "vectors") -> FloatArray:
    """``vectors`` as float64 of shape (..., 3), or an InputError saying what came."""
    a = _as_float(vectors, name)
    if a.ndim < 1 or a.shape[-1] != 3:
        raise InputError(f"Expected `{name}` to have shape (..., 3), got {a.shape}")
    return a


def check_matrices(matrices: ArrayLike, name: str = "rotations") -> FloatArray:
    """``matrices`` as float64 of shape (..., 3, 3), or an InputError saying what came."""
    m = _as_float(matrices, name)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise InputError(f"Expected `{name}` to have shape (..., 3, 3), got {m.shape}")
    return m


def hat(vectors: ArrayLike) -> FloatArray:
    """Cross-product matrices ``[a]_x`` with ``[a]_x b = a x b``, shape (..., 3) -> (..., 3, 3).

    Examples
    --------
    >>> hat([1.0, 2.0, 3.0]) @ [0.0, 0.0, 1.0]
    array([ 2., -1.,  0.])
    """
    a = check_vectors(vectors)
    out = np.zeros((*a.shape, 3))
    out[..., 0, 1], out[..., 0, 2] = -a[..., 2], a[..., 1]
    out[..., 1, 0], out[..., 1, 2] = a[..., 2], -a[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -a[..., 1], a[..., 0]
    return out


def exp(rotation_vectors: ArrayLike) -> FloatArray:
    """``Exp(w)``: rotation matrices from rotation vectors (radians), shape (..., 3) -> (..., 3, 3).

    Rodrigues' formula ``I + sin(t)/t [w]_x + (1 - cos t)/t^2 [w]_x^2`` with ``t = |w|``;
    below ``t = 1e-4`` (:data:`SMALL_ANGLE`) the coefficients are their Taylor series
    (exact to rounding).

    Examples
    --------
    >>> import numpy as np
    >>> np.round(exp([0.0, 0.0, np.pi / 2]) @ [1.0, 0.0, 0.0], 12) + 0.0
    array([0., 1., 0.])
    """
    w = check_vectors(rotation_vectors, "rotation_vectors")
    theta2 = np.einsum("...a,...a->...", w, w)
    theta = np.sqrt(theta2)
    small = theta < SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = hat(w)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def log(rotations: ArrayLike) -> FloatArray:
    """``Log(R)``: rotation vectors (radians, angle in [0, pi]), shape (..., 3, 3) -> (..., 3).

    Computed through the quaternion (:class:`scipy.spatial.transform.Rotation`), which stays
    accurate near the identity and near a half turn.
    """
    from scipy.spatial.transform import Rotation

    r = check_matrices(rotations)
    return Rotation.from_matrix(r.reshape(-1, 3, 3)).as_rotvec().reshape((*r.shape[:-2], 3))


def project(matrices: ArrayLike) -> FloatArray:
    """Nearest rotations (Frobenius norm) to 3x3 matrices, batched, shape (..., 3, 3)."""
    m = check_matrices(matrices, "matrices")
    u, _, vt = np.linalg.svd(m)
    sign = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= sign[..., None]
    return u @ vt


def random(count: int, rng: np.random.Generator) -> FloatArray:
    """Rotations uniform on SO(3) (Haar measure), independent, shape (count, 3, 3)."""
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.random(count, random_state=rng).as_matrix(), dtype=float)


def angle_between_deg(rotations_a: ArrayLike, rotations_b: ArrayLike) -> FloatArray:
    """Angle of ``R_a^T R_b`` in degrees, shape (..., 3, 3) x 2 -> (...).

    Raises
    ------
    InputError
        If the two stacks differ in shape.
    """
    from scipy.spatial.transform import Rotation

    a, b = check_matrices(rotations_a, "rotations_a"), check_matrices(rotations_b, "rotations_b")
    if a.shape != b.shape:
        raise InputError(f"Expected rotations of equal shapes, got {a.shape} and {b.shape}")
    relative = np.einsum("...ba,...bc->...ac", a, b)
    angle = Rotation.from_matrix(relative.reshape(-1, 3, 3)).magnitude()
    return np.degrees(angle).reshape(a.shape[:-2])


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

    r = check_matrices(rotations)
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


def _check_horn_input(reference_mm: ArrayLike, points_mm: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The inputs of :func:`horn_absolute_orientation` as float64, checked."""
    x = _as_float(reference_mm, "reference_mm")
    y = _as_float(points_mm, "points_mm")
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"Expected `reference_mm` to have shape (n, 3), got {x.shape}")
    if y.ndim != 3 or y.shape[1:] != x.shape:
        raise InputError(f"Expected `points_mm` to have shape (N, {x.shape[0]}, 3), got {y.shape}")
    if x.shape[0] < 3:
        raise InputError(f"Expected at least 3 reference points, got {x.shape[0]}")
    centred = x - x.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[1] <= COLLINEAR_TOLERANCE * max(singular[0], 1e-300):
        raise InputError("Expected `reference_mm` not collinear: the rotation about their line is not fixed")
    return x, y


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

    Raises
    ------
    InputError
        If the shapes do not match, a value is not finite, or the reference points are
        fewer than three or collinear (then no rotation about their line is fixed).

    Examples
    --------
    >>> import numpy as np
    >>> x = np.array([[0.0, 0, 0], [10, 0, 0], [0, 5, 0], [0, 0, 8]])
    >>> turn = exp([0.0, 0.0, 0.3])
    >>> rotations, translations = horn_absolute_orientation(x, [x @ turn.T + [1.0, 2.0, 3.0]])
    >>> bool(np.allclose(rotations[0], turn)), np.round(translations[0], 9) + 0.0
    (True, array([1., 2., 3.]))
    """
    x, y = _check_horn_input(reference_mm, points_mm)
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
