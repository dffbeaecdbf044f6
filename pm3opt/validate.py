"""Validators of arrays, in one place: the readers (:mod:`pm3opt.io`) and the
:class:`~pm3opt.problem.Problem` call them, so a check is written once.

Each ``check_*`` coerces to float64, checks shape and physics, and raises
:class:`~pm3opt.errors.InputError` saying what was expected and what came.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError

__all__ = [
    "check_angular_span",
    "check_motion_prior",
    "check_nonnegative",
    "check_reference_points",
    "check_shape",
    "check_strictly_increasing",
]

FloatArray = NDArray[np.float64]


def check_reference_points(points_mm: ArrayLike) -> FloatArray:
    """Validate reference points: shape (n, 3), n >= 3, finite, not collinear.

    Collinear means every point lies within 1e-6 of the spread of the points from the
    line through them (relative to that spread), which leaves the rotation about that line
    undetermined.
    """
    x = np.asarray(points_mm, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"Expected reference points of shape (n, 3), got {x.shape}")
    if x.shape[0] < 3:
        raise InputError(f"need at least 3 reference points, got {x.shape[0]}")
    if not np.all(np.isfinite(x)):
        raise InputError("reference points must be finite")
    centred = x - x.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[0] == 0 or singular[1] <= 1e-6 * singular[0]:
        raise InputError("reference points are collinear: the rotation about their line is undetermined")
    return x


def check_motion_prior(mean: Any, precision: Any, n_points: int) -> tuple[FloatArray, FloatArray] | None:
    """Validated ``(mu (n, 3), Lambda (n, 3, 3))`` of the motion-prior term, or None when absent.

    ``Lambda`` must be symmetric to 1e-9 of its largest entry (it is then symmetrised) and
    positive semi-definite to 1e-12 of its largest eigenvalue.
    """
    if mean is None and precision is None:
        return None
    if mean is None or precision is None:
        raise InputError("motion_prior_mean_mm and motion_prior_precision must be given together")
    mu = np.asarray(mean, dtype=float)
    lam = np.asarray(precision, dtype=float)
    if mu.shape != (n_points, 3):
        raise InputError(f"Expected motion_prior_mean_mm of shape ({n_points}, 3), got {mu.shape}")
    if lam.shape != (n_points, 3, 3):
        raise InputError(f"Expected motion_prior_precision of shape ({n_points}, 3, 3), got {lam.shape}")
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(lam))):
        raise InputError("motion_prior_mean_mm and motion_prior_precision must be finite")
    scale = float(np.max(np.abs(lam)))
    asymmetry = float(np.max(np.abs(lam - lam.transpose(0, 2, 1))))
    if asymmetry > 1e-9 * scale:
        raise InputError(f"motion_prior_precision must be symmetric; largest |L - L^T| is {asymmetry:.3g}")
    lam = 0.5 * (lam + lam.transpose(0, 2, 1))
    eigenvalues = np.linalg.eigvalsh(lam)
    if np.min(eigenvalues) < -1e-12 * max(float(np.max(eigenvalues)), 0.0):
        i = int(np.argmin(np.min(eigenvalues, axis=1)))
        raise InputError(
            f"motion_prior_precision must be positive semi-definite; point {i} has eigenvalue "
            f"{float(np.min(eigenvalues[i])):.3g}"
        )
    return mu, lam


def check_shape(name: str, value: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    """``value`` as float64 of exactly ``shape``."""
    array = np.asarray(value, dtype=float)
    if array.shape != shape:
        raise InputError(f"Expected {name} of shape {shape}, got {array.shape}")
    return array


def check_nonnegative(name: str, value: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    """``value`` of ``shape``, finite and >= 0 (a weight array)."""
    array = check_shape(name, value, shape)
    if not np.all(np.isfinite(array)) or np.any(array < 0):
        raise InputError(f"{name} must be finite and >= 0")
    return array


def check_strictly_increasing(name: str, value: ArrayLike, n: int) -> FloatArray:
    """``value`` of shape (n,), finite and strictly increasing (times)."""
    array = check_shape(name, value, (n,))
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} must be finite")
    if n > 1 and np.any(np.diff(array) <= 0):
        k = int(np.flatnonzero(np.diff(array) <= 0)[0])
        raise InputError(f"{name} must increase strictly; frame index {k + 1} is not after {k}")
    return array


#: Smallest spread of the kV source angles (degrees) with which the depth of a point along
#: the beam is determined by the data term alone: below it :func:`check_angular_span` refuses
#: (see the docs page "What pm3opt refuses, and why").
MIN_ANGULAR_SPAN_DEG = 1.0

#: Spread of the kV source angles (degrees) below which the depth is only weakly determined:
#: the reconstruction warns. At 10 degrees a 1 mm error across the beam (on the detector,
#: scaled to the isocentre) allows a depth error of about 1 / sin(10 deg) = 5.8 mm.
WEAK_ANGULAR_SPAN_DEG = 10.0


def angular_span_deg(phi_deg: ArrayLike) -> float:
    """Spread of source angles: 180 degrees less the largest gap between directions (mod 180).

    A ray and its opposite see the same depth, so angles count modulo 180 degrees; the
    span is the smallest arc (mod 180) holding every projection direction.
    """
    angles = np.sort(np.mod(np.asarray(phi_deg, dtype=float), 180.0))
    if angles.size < 2:
        return 0.0
    gaps = np.diff(np.concatenate([angles, [angles[0] + 180.0]]))
    return float(180.0 - np.max(gaps))


def check_angular_span(phi_deg: ArrayLike, source: str = "detections") -> float:
    """The angular span of the projections; an InputError below :data:`MIN_ANGULAR_SPAN_DEG`.

    With every ray in (nearly) one direction the points' depth along the beam is set by the
    temporal and rigid terms only: the solution slides along the rays (to the source).
    """
    span = angular_span_deg(phi_deg)
    if span < MIN_ANGULAR_SPAN_DEG:
        raise InputError(
            f"{source}: the kV source angles span {span:.3g} deg (modulo 180), less than the minimum "
            f"{MIN_ANGULAR_SPAN_DEG:g} deg: the depth along the beam is not determined"
        )
    return span
