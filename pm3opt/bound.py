"""The Cramér–Rao bound of the pose from one projection (docs: the formulation, its statistical reading).

What one kV projection can tell about the 6-DoF pose of a marker configuration: the
Fisher information of the six pose parameters from the ``2 n`` projected endpoint
coordinates, with independent Gaussian 2D noise of ``noise_px`` pixels per coordinate,

    J_k = (1 / sigma_px^2) sum_i m_ki G_ki^T D_ki^T D_ki G_ki,                      (1)

where ``D_ki = d p / d y`` (2 x 3) is the Jacobian of the cone-beam projection
``p(y) = (col, row)`` at the point ``y_ki = R_k x_i + T_k``, and ``G_ki = d y / d theta =
[-[R_k x_i]_x, I]`` (3 x 6) its Jacobian with respect to the pose
``theta = (w, T)``, ``R -> Exp(w) R`` (a small rotation ``w`` about the patient axes lr, ap,
si, about the isocentre, in radians; ``T`` in mm). For any unbiased estimator of the pose
from this projection alone, ``Cov(theta) >= J_k^{-1}`` (the CRB). Reported:

- ``sd``: ``sqrt(diag J_k^{-1})`` per parameter (rotations converted to degrees);
- ``rotation_3d_deg``: ``sqrt(trace of the rotation block)``: the RMS of the 3D rotation
  angle error an efficient estimator would make;
- ``along_beam_mm``: ``sqrt(b^T C_TT b)`` with ``b`` the unit source direction: the depth.

With a prior (the model's, :mod:`pm3opt.statistical`), the posterior (Bayesian) bound is the
inverse of ``J_k + J_prior`` (Van Trees): ``J_prior`` is the information of the prior
on the pose, given directly (6 x 6) or from a Gaussian prior on the points
``sum_i (y_i - mu_i)^T Lambda_i (y_i - mu_i) / sigma_d^2`` as ``sum_i G_i^T Lambda_i G_i /
sigma_d^2`` (:func:`point_prior_information`).

``D_ki`` is computed by central differences of :meth:`Geometry.project` (step 1e-3 mm; the
projection's second derivative is of order 1/SAD, so the error is below 1e-9 relative).

A frame with fewer than three detected points has a singular ``J_k`` (the rotation about
the line through two points is not seen): its bound is ``inf``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError
from .geometry import Geometry
from .so3 import hat

__all__ = [
    "PoseBound",
    "point_prior_information",
    "pose_bound",
    "pose_fisher_information",
    "projection_jacobian",
]

FloatArray = NDArray[np.float64]

_STEP_MM = 1e-3


def projection_jacobian(geometry: Geometry, points_mm: ArrayLike, phi_deg: ArrayLike) -> FloatArray:
    """``d (col, row) / d y`` of the cone-beam projection, shape ``points.shape[:-1] + (2, 3)``, px/mm.

    Parameters
    ----------
    geometry : Geometry
    points_mm : array_like, shape (..., 3)
    phi_deg : array_like, broadcastable to ``points_mm.shape[:-1]``
        kV source angle of each point's projection.
    """
    y = np.asarray(points_mm, dtype=float)
    if y.shape[-1:] != (3,):
        raise InputError(f"Expected points of shape (..., 3), got {y.shape}")
    phi = np.broadcast_to(np.asarray(phi_deg, dtype=float), y.shape[:-1])
    columns = []
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = _STEP_MM
        ahead, behind = geometry.project(y + step, phi), geometry.project(y - step, phi)
        columns.append((ahead - behind) / (2.0 * _STEP_MM))
    return np.stack(columns, axis=-1)


def _pose_jacobian(reference_mm: FloatArray, rotations: FloatArray) -> FloatArray:
    """``G_ki = d y_ki / d (w, T) = [-[R_k x_i]_x, I]``, shape (N, n, 3, 6)."""
    rotated = np.einsum("kab,ib->kia", rotations, reference_mm)
    g = np.zeros((*rotated.shape[:2], 3, 6))
    g[..., :3] = -hat(rotated)
    g[..., 3:] = np.eye(3)
    return g


def _check_poses(
    reference_mm: ArrayLike, rotations: ArrayLike, translations_mm: ArrayLike, kv_source_deg: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    x = np.asarray(reference_mm, dtype=float)
    r = np.asarray(rotations, dtype=float)
    t = np.asarray(translations_mm, dtype=float)
    phi = np.asarray(kv_source_deg, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"Expected reference_mm of shape (n, 3), got {x.shape}")
    n_frames = t.shape[0] if t.ndim == 2 else -1
    if t.shape != (n_frames, 3) or r.shape != (n_frames, 3, 3) or phi.shape != (n_frames,):
        raise InputError(
            f"Expected translations (N, 3), rotations (N, 3, 3), kv_source_deg (N,); got {t.shape}, {r.shape}, "
            f"{phi.shape}"
        )
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(r)) and np.all(np.isfinite(t)) and np.all(np.isfinite(phi))):
        raise InputError("reference, poses and kv_source_deg must be finite")
    return x, r, t, phi


def pose_fisher_information(
    geometry: Geometry,
    reference_mm: ArrayLike,
    rotations: ArrayLike,
    translations_mm: ArrayLike,
    kv_source_deg: ArrayLike,
    noise_px: float,
    mask: ArrayLike | None = None,
) -> FloatArray:
    """``J_k`` of eq. (1), shape (N, 6, 6), parameters ``(w_lr, w_ap, w_si)`` in rad and ``T`` in mm.

    Parameters
    ----------
    geometry : Geometry
    reference_mm : array_like, shape (n, 3)
    rotations : array_like, shape (N, 3, 3)
    translations_mm : array_like, shape (N, 3)
    kv_source_deg : array_like, shape (N,)
    noise_px : float
        sd of the 2D detection error per image coordinate, pixels (> 0).
    mask : array_like of bool, shape (N, n), optional
        Which points are detected (all by default).
    """
    x, r, t, phi = _check_poses(reference_mm, rotations, translations_mm, kv_source_deg)
    if not (np.isfinite(noise_px) and noise_px > 0):
        raise InputError(f"noise_px must be positive, got {noise_px!r}")
    m = np.ones((t.shape[0], x.shape[0]), bool) if mask is None else np.asarray(mask, bool)
    if m.shape != (t.shape[0], x.shape[0]):
        raise InputError(f"Expected mask of shape {(t.shape[0], x.shape[0])}, got {m.shape}")
    points = np.einsum("kab,ib->kia", r, x) + t[:, None, :]
    d = projection_jacobian(geometry, points, phi[:, None])  # (N, n, 2, 3)
    a = np.einsum("kipa,kiab->kipb", d, _pose_jacobian(x, r))  # (N, n, 2, 6)
    return np.einsum("ki,kipa,kipb->kab", m.astype(float), a, a) / float(noise_px) ** 2


def point_prior_information(
    reference_mm: ArrayLike, rotations: ArrayLike, precision: ArrayLike, noise_mm: float
) -> FloatArray:
    """Pose information of a Gaussian prior on the points, shape (N, 6, 6).

    The prior ``sum_i (y_i - mu_i)^T Lambda_i (y_i - mu_i) / sigma_d^2`` (the model's
    motion term, ``Lambda_i`` in the data term's units) seen through ``y_i = R x_i + T``:
    ``sum_i G_i^T Lambda_i G_i / sigma_d^2``.

    Parameters
    ----------
    reference_mm : array_like, shape (n, 3)
    rotations : array_like, shape (N, 3, 3)
    precision : array_like, shape (n, 3, 3)
        ``Lambda_i``.
    noise_mm : float
        ``sigma_d``, the data term's noise (mm at the point).
    """
    x = np.asarray(reference_mm, dtype=float)
    lam = np.asarray(precision, dtype=float)
    if lam.shape != (x.shape[0], 3, 3):
        raise InputError(f"Expected precision of shape {(x.shape[0], 3, 3)}, got {lam.shape}")
    g = _pose_jacobian(x, np.asarray(rotations, dtype=float))
    return np.einsum("kiab,iac,kicd->kbd", g, lam, g) / float(noise_mm) ** 2


@dataclass(frozen=True)
class PoseBound:
    """Per-frame bound of the pose.

    Attributes
    ----------
    covariance : ndarray, shape (N, 6, 6)
        ``J^{-1}`` (rad and mm; ``inf`` on the diagonal where ``J`` is singular).
    sd : ndarray, shape (N, 6)
        ``(rot_lr_deg, rot_ap_deg, rot_si_deg, t_lr_mm, t_ap_mm, t_si_mm)`` standard deviations.
    rotation_3d_deg : ndarray, shape (N,)
        ``sqrt(trace)`` of the rotation block, degrees.
    along_beam_mm : ndarray, shape (N,)
        sd of the translation along the central ray.
    """

    covariance: FloatArray
    sd: FloatArray
    rotation_3d_deg: FloatArray
    along_beam_mm: FloatArray

    def summary(self) -> dict[str, float]:
        """Median and maximum over the finite frames of the 3D rotation and depth bounds."""
        rot, depth = self.rotation_3d_deg, self.along_beam_mm
        ok = np.isfinite(rot)
        if not ok.any():
            return {"frames": 0}
        return {
            "frames": int(ok.sum()),
            "rotation_3d_deg_median": float(np.median(rot[ok])),
            "rotation_3d_deg_rms": float(np.sqrt(np.mean(rot[ok] ** 2))),
            "rotation_3d_deg_max": float(np.max(rot[ok])),
            "along_beam_mm_median": float(np.median(depth[ok])),
            "along_beam_mm_max": float(np.max(depth[ok])),
            **{f"sd_{name}_median": float(np.median(self.sd[ok, j])) for j, name in enumerate(SD_NAMES)},
        }


#: Names of the six standard deviations, in :attr:`PoseBound.sd` order.
SD_NAMES = ("rot_lr_deg", "rot_ap_deg", "rot_si_deg", "t_lr_mm", "t_ap_mm", "t_si_mm")


def bound_from_information(information: ArrayLike, kv_source_deg: ArrayLike) -> PoseBound:
    """The :class:`PoseBound` of per-frame information matrices (N, 6, 6) at the given source angles."""
    info = np.asarray(information, dtype=float)
    n_frames = info.shape[0]
    cov = np.full((n_frames, 6, 6), np.inf)
    scale = np.sqrt(np.maximum(np.einsum("kaa->ka", info), 1e-300))
    normalised = info / scale[:, :, None] / scale[:, None, :]
    cond = np.linalg.cond(normalised)
    ok = np.isfinite(cond) & (cond < 1e12)
    if ok.any():
        cov[ok] = np.linalg.inv(normalised[ok]) / scale[ok, :, None] / scale[ok, None, :]
    var = np.einsum("kaa->ka", cov)
    sd = np.sqrt(np.maximum(var, 0.0))
    sd[:, :3] = np.degrees(sd[:, :3])
    rot = np.degrees(np.sqrt(np.maximum(var[:, :3].sum(axis=1), 0.0)))
    phi = np.radians(np.asarray(kv_source_deg, dtype=float))
    beam = np.stack([np.sin(phi), np.cos(phi), np.zeros_like(phi)], axis=1)
    depth = np.sqrt(
        np.maximum(np.einsum("ka,kab,kb->k", beam, np.where(ok[:, None, None], cov[:, 3:, 3:], 0), beam), 0)
    )
    depth = np.where(ok, depth, np.inf)
    return PoseBound(covariance=cov, sd=sd, rotation_3d_deg=rot, along_beam_mm=depth)


def pose_bound(
    geometry: Geometry,
    reference_mm: ArrayLike,
    rotations: ArrayLike,
    translations_mm: ArrayLike,
    kv_source_deg: ArrayLike,
    noise_px: float,
    *,
    mask: ArrayLike | None = None,
    prior_information: ArrayLike | None = None,
) -> PoseBound:
    """Per-frame Cramér–Rao bound of the pose (eq. (1)); with ``prior_information`` the posterior bound.

    Parameters
    ----------
    geometry, reference_mm, rotations, translations_mm, kv_source_deg, noise_px, mask
        As :func:`pose_fisher_information`.
    prior_information : array_like, shape (6, 6) or (N, 6, 6), optional
        Information of a prior on ``(w, T)`` (rad, mm), added to ``J_k``.

    Returns
    -------
    PoseBound

    Examples
    --------
    >>> import numpy as np
    >>> from pm3opt.geometry import Geometry
    >>> from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM
    >>> b = pose_bound(Geometry(), TWO_MARKER_REFERENCE_MM, np.eye(3)[None], np.zeros((1, 3)), [90.0], 0.3)
    >>> bool(0.5 < b.rotation_3d_deg[0] < 2.0)
    True
    """
    info = pose_fisher_information(geometry, reference_mm, rotations, translations_mm, kv_source_deg, noise_px, mask)
    if prior_information is not None:
        prior = np.asarray(prior_information, dtype=float)
        if prior.shape not in ((6, 6), (info.shape[0], 6, 6)):
            raise InputError(f"Expected prior_information of shape (6, 6) or {info.shape}, got {prior.shape}")
        info = info + prior
    return bound_from_information(info, kv_source_deg)
