"""The paper's error measures (docs: reproduce).

- RMS error per axis and 3D, over all points and frames;
- percentage of (frame, point) samples whose 3D error exceeds 1.0, 1.5, 2.0 and 3.0 mm
  (the paper's "percentage of time");
- mean and standard deviation of the rotation-angle errors per axis: the contract angles
  of the estimate minus those of the truth (pitch about lr, yaw about ap, roll about si),
  and of the total angle of ``R_est R_true^T``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError
from .so3 import angles_deg_from_matrix

__all__ = ["THRESHOLDS_MM", "angle_differences_deg", "point_errors", "rotation_errors", "trajectory_errors"]

#: The paper's 3D error thresholds, mm: the percentage of samples above each is reported.
THRESHOLDS_MM = (1.0, 1.5, 2.0, 3.0)
AXES = ("lr", "ap", "si")


def trajectory_errors(estimate_mm: ArrayLike, truth_mm: ArrayLike) -> dict[str, Any]:
    """RMS errors and exceedance percentages of a trajectory against the truth.

    Parameters
    ----------
    estimate_mm, truth_mm : array_like, shape (N, n, 3)
        Samples that are NaN in either are left out.

    Returns
    -------
    dict
        ``rms_lr_mm``, ``rms_ap_mm``, ``rms_si_mm``, ``rms_3d_mm``, ``mean_lr_mm`` ...
        (signed mean error), ``max_3d_mm``, ``pct_over_1.0mm`` ... and ``samples``.
    """
    est = np.asarray(estimate_mm, dtype=float)
    tru = np.asarray(truth_mm, dtype=float)
    if est.shape != tru.shape or est.shape[-1:] != (3,):
        raise InputError(f"estimate and truth must have the same shape (..., 3), got {est.shape} and {tru.shape}")
    err = (est - tru).reshape(-1, 3)
    err = err[np.all(np.isfinite(err), axis=1)]
    if err.shape[0] == 0:
        raise InputError("no sample is present in both estimate and truth")
    norm = np.linalg.norm(err, axis=1)
    out: dict[str, Any] = {}
    for a, axis in enumerate(AXES):
        out[f"rms_{axis}_mm"] = float(np.sqrt(np.mean(err[:, a] ** 2)))
    out["rms_3d_mm"] = float(np.sqrt(np.mean(norm**2)))
    for a, axis in enumerate(AXES):
        out[f"mean_{axis}_mm"] = float(np.mean(err[:, a]))
    out["max_3d_mm"] = float(np.max(norm))
    for threshold in THRESHOLDS_MM:
        out[f"pct_over_{threshold:.1f}mm"] = float(100.0 * np.mean(norm > threshold))
    out["samples"] = int(err.shape[0])
    return out


def point_errors(estimate_mm: ArrayLike, truth_mm: ArrayLike) -> dict[str, Any]:
    """Alias of :func:`trajectory_errors`."""
    return trajectory_errors(estimate_mm, truth_mm)


def angle_differences_deg(estimate: ArrayLike, truth: ArrayLike) -> NDArray[np.float64]:
    """Contract angles of ``estimate`` minus those of ``truth``, wrapped to [-180, 180) deg, shape (N, 3)."""
    diff = angles_deg_from_matrix(np.asarray(estimate, dtype=float)) - angles_deg_from_matrix(
        np.asarray(truth, dtype=float)
    )
    return np.asarray((diff + 180.0) % 360.0 - 180.0, dtype=np.float64)


def rotation_errors(estimate: ArrayLike, truth: ArrayLike) -> dict[str, Any]:
    """Rotation-angle errors, mean and standard deviation per axis, degrees.

    Parameters
    ----------
    estimate, truth : array_like, shape (N, 3, 3)
        Rotation matrices of each frame.
    """
    r_est = np.asarray(estimate, dtype=float)
    r_tru = np.asarray(truth, dtype=float)
    if r_est.shape != r_tru.shape or r_est.shape[-2:] != (3, 3):
        raise InputError(f"rotations must both have shape (N, 3, 3), got {r_est.shape} and {r_tru.shape}")
    diff = angle_differences_deg(r_est, r_tru)
    relative = np.einsum("kab,kcb->kac", r_est, r_tru)
    cos_total = np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    total = np.degrees(np.arccos(cos_total))
    out: dict[str, Any] = {}
    for a, axis in enumerate(AXES):
        out[f"rot_{axis}_mean_deg"] = float(np.mean(diff[:, a]))
        out[f"rot_{axis}_std_deg"] = float(np.std(diff[:, a]))
        out[f"rot_{axis}_max_abs_deg"] = float(np.max(np.abs(diff[:, a])))
    out["rot_total_mean_deg"] = float(np.mean(total))
    out["rot_total_max_deg"] = float(np.max(total))
    return out
