"""The validated 6-DoF PM3 problem (docs: formulation, "Data and unknowns" and "The objective").

A :class:`Problem` holds the data and weights of

    F(Y, R, T) =   sum_k sum_i m_ki |P_ki (y_ki - s_k)|^2          (data)
                 + w_t sum_{k<N} sum_i |y_{k+1,i} - y_ki|^2          (temporal)
                 + w_r sum_k sum_i |y_ki - (R_k x_i + T_k)|^2        (rigid)

with ``P_ki = I - e_ki e_ki^T``. This is the paper's objective. Three optional weight
arrays generalise it without changing it at their defaults (all ones):

- ``data_weights`` ``d_ki >= 0`` multiply each data residual: ``sum d_ki m_ki |P_ki (y_ki - s_k)|^2``
  (for example a robust loss by reweighting);
- ``interval_weights`` ``c_k >= 0`` multiply the temporal term of the interval k -> k+1
  (time-aware weights for uneven frame spacing);
- ``temporal_axis_weights`` ``a = (a_lr, a_ap, a_si) >= 0`` weigh the temporal term per axis:
  ``w_t sum_k c_k sum_i sum_j a_j (y_{k+1,ij} - y_kij)^2``.

One optional term (absent by default) adds a Gaussian motion prior per point (for real
data; :mod:`pm3opt.variants`):

- ``motion_prior_mean_mm`` ``mu_i`` (n, 3) and ``motion_prior_precision`` ``Lambda_i``
  (n, 3, 3), symmetric positive semi-definite:
  ``prior = sum_k sum_i (y_ki - mu_i)^T Lambda_i (y_ki - mu_i)``, added to F with weight 1.

A problem is validated once at construction; every solver trusts it. Build one with
:meth:`Problem.from_arrays` (rays given) or :meth:`Problem.from_detections` /
:meth:`Problem.from_files` (pixels and geometry).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError
from .geometry import Geometry, kv_source_angle_deg
from .validate import (
    WEAK_ANGULAR_SPAN_DEG,
    check_angular_span,
    check_motion_prior,
    check_nonnegative,
    check_reference_points,
    check_shape,
    check_strictly_increasing,
)

__all__ = [
    "DEFAULT_TOLERANCE",
    "WEIGHT_READINGS",
    "Problem",
    "check_reference_points",
    "objective",
    "objective_terms",
]

FloatArray = NDArray[np.float64]

#: The paper reports alpha = 1, beta = 1e-6 as its best setting without fixing which
#: weight multiplies which term. Both readings, by meaning:
#:
#: - ``"paper-temporal"``: alpha = 1 on the temporal term, beta = 1e-6 on the rigid term
#:   (the order in which the paper introduces the terms);
#: - ``"paper-rigid"``: alpha = 1 on the rigid term, beta = 1e-6 on the temporal term.
WEIGHT_READINGS: dict[str, dict[str, float]] = {
    "paper-temporal": {"temporal_weight": 1.0, "rigid_weight": 1e-6},
    "paper-rigid": {"temporal_weight": 1e-6, "rigid_weight": 1.0},
}

#: Largest weight of the temporal or rigid term: the data term is of order 1 mm^2 per
#: detection, and a weight beyond 1e12 overflows the scale of the banded system in float64.
MAX_WEIGHT = 1e12

#: Smallest rigid weight (> 0 keeps the Y-system positive definite; below 1e-12 it is
#: singular to rounding).
MIN_RIGID_WEIGHT = 1e-12

#: The paper's stopping threshold epsilon.
DEFAULT_TOLERANCE = 5e-7


class DepthWarning(UserWarning):
    """The projections' angles leave the depth of the points along the beam poorly determined."""


def warn_weak_depth(phi_deg: ArrayLike, source: str) -> None:
    """Refuse an angular span below :data:`~pm3opt.validate.MIN_ANGULAR_SPAN_DEG`; warn below
    :data:`~pm3opt.validate.WEAK_ANGULAR_SPAN_DEG`, with the factor by which a 2D error grows
    along the beam (``1 / sin(span)``)."""
    span = check_angular_span(phi_deg, source)
    if span < WEAK_ANGULAR_SPAN_DEG:
        warnings.warn(
            f"{source}: the kV source angles span only {span:.3g} deg: the depth along the beam is poorly "
            f"determined (a 2D error grows about {1.0 / np.sin(np.deg2rad(span)):.0f}-fold along the beam)",
            DepthWarning,
            stacklevel=2,
        )


def _frozen(array: NDArray[Any]) -> NDArray[Any]:
    array = np.ascontiguousarray(array)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Problem:
    """One 6-DoF PM3 problem: rays, detection mask, reference, times and weights.

    Attributes
    ----------
    reference_mm : ndarray, shape (n, 3)
        Reference points ``x_i`` (planning CT, relative to the isocentre).
    sources_mm : ndarray, shape (N, 3)
        Source position ``s_k`` of each projection.
    directions : ndarray, shape (N, n, 3)
        Unit ray direction ``e_ki`` from the source through the detection; zero where
        the point was not detected.
    mask : ndarray of bool, shape (N, n)
        ``m_ki``: whether point i was detected in frame k.
    time_s : ndarray, shape (N,)
        Acquisition times, strictly increasing.
    temporal_weight, rigid_weight : float
        ``w_t >= 0`` and ``w_r > 0`` (named by meaning; see :data:`WEIGHT_READINGS`).
    frame : ndarray of int, shape (N,)
        Frame numbers (for output files).
    gantry_deg, kv_source_deg : ndarray, shape (N,)
        Gantry angle and kV source angle ``phi_k`` of each projection.
    geometry : Geometry or None
        The imager geometry the rays came from, if known.
    pixels : ndarray, shape (N, n, 2) or None
        The detections in pixels (NaN where missing), if known.
    data_weights : ndarray, shape (N, n)
        ``d_ki >= 0`` on the data residuals (default ones; zero where not detected).
    interval_weights : ndarray, shape (N - 1,)
        ``c_k >= 0`` on the temporal term of each interval (default ones).
    temporal_axis_weights : ndarray, shape (3,)
        ``(a_lr, a_ap, a_si) >= 0`` on the temporal term per axis (default ones).
    motion_prior_mean_mm : ndarray, shape (n, 3), or None
        ``mu_i`` of the optional motion-prior term (None: no such term, the paper's F).
    motion_prior_precision : ndarray, shape (n, 3, 3), or None
        ``Lambda_i``, symmetric positive semi-definite, in the data term's units (mm^-2
        times mm^2: the term is a squared distance in mm^2); given together with the mean.
    """

    reference_mm: FloatArray
    sources_mm: FloatArray
    directions: FloatArray
    mask: NDArray[np.bool_]
    time_s: FloatArray
    temporal_weight: float = 1.0
    rigid_weight: float = 1e-6
    frame: NDArray[np.int64] = field(default=None)  # type: ignore[assignment, arg-type]
    gantry_deg: FloatArray = field(default=None)  # type: ignore[assignment, arg-type]
    kv_source_deg: FloatArray = field(default=None)  # type: ignore[assignment, arg-type]
    geometry: Geometry | None = None
    pixels: FloatArray | None = None
    data_weights: FloatArray = field(default=None)  # type: ignore[assignment, arg-type]
    interval_weights: FloatArray = field(default=None)  # type: ignore[assignment, arg-type]
    temporal_axis_weights: FloatArray = field(default=None)  # type: ignore[assignment, arg-type]
    motion_prior_mean_mm: FloatArray | None = None
    motion_prior_precision: FloatArray | None = None

    def __post_init__(self) -> None:
        x = check_reference_points(self.reference_mm)
        s, e, m = self._checked_rays(x.shape[0])
        N, n = m.shape
        t = check_strictly_increasing("time_s", self.time_s, N)
        w_t, w_r = float(self.temporal_weight), float(self.rigid_weight)
        if not (np.isfinite(w_t) and 0 <= w_t <= MAX_WEIGHT):
            raise InputError(f"temporal_weight must be in [0, {MAX_WEIGHT:g}], got {self.temporal_weight!r}")
        if not (np.isfinite(w_r) and MIN_RIGID_WEIGHT <= w_r <= MAX_WEIGHT):
            raise InputError(
                f"rigid_weight must be in [{MIN_RIGID_WEIGHT:g}, {MAX_WEIGHT:g}], got {self.rigid_weight!r}"
            )
        self._set_labels(N, n)
        self._set_weight_arrays(m)
        prior = check_motion_prior(self.motion_prior_mean_mm, self.motion_prior_precision, n)
        set_ = object.__setattr__
        set_(self, "motion_prior_mean_mm", None if prior is None else _frozen(prior[0]))
        set_(self, "motion_prior_precision", None if prior is None else _frozen(prior[1]))
        for name, value in (("reference_mm", x), ("sources_mm", s), ("directions", e), ("mask", m), ("time_s", t)):
            set_(self, name, _frozen(value))
        set_(self, "temporal_weight", w_t)
        set_(self, "rigid_weight", w_r)

    def _checked_rays(self, n: int) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Sources (N, 3), unit directions (N, n, 3) zeroed where not detected, mask (N, n)."""
        s = np.asarray(self.sources_mm, dtype=float)
        if s.ndim != 2 or s.shape[1] != 3:
            raise InputError(f"Expected sources_mm of shape (N, 3), got {s.shape}")
        N = s.shape[0]
        if N < 1:
            raise InputError("need at least one frame")
        e = check_shape("directions", self.directions, (N, n, 3))
        m = np.asarray(self.mask)
        if m.shape != (N, n):
            raise InputError(f"Expected mask of shape ({N}, {n}), got {m.shape}")
        m = m.astype(bool)
        if not np.all(np.isfinite(s)):
            raise InputError("sources_mm must be finite")
        e = np.where(m[..., None], e, 0.0)
        if not np.all(np.isfinite(e)):
            raise InputError("directions must be finite where detected")
        norms = np.linalg.norm(e[m], axis=-1)
        if norms.size and np.max(np.abs(norms - 1.0)) > 1e-9:
            raise InputError(
                f"directions must be unit vectors where detected; largest | |e| - 1 | is "
                f"{np.max(np.abs(norms - 1.0)):.3g}"
            )
        if not m.any():
            raise InputError("no point is detected in any frame")
        return s, e, m

    def _set_labels(self, N: int, n: int) -> None:
        """Frame numbers, gantry and kV angles, pixels: checked and frozen."""
        frame = np.arange(N) if self.frame is None else np.asarray(self.frame)
        if frame.shape != (N,) or (N > 1 and np.any(np.diff(frame) <= 0)):
            raise InputError(f"frame must be {N} increasing integers")
        gantry = np.full(N, np.nan) if self.gantry_deg is None else np.asarray(self.gantry_deg, float)
        kv = np.full(N, np.nan) if self.kv_source_deg is None else np.asarray(self.kv_source_deg, float)
        if gantry.shape != (N,) or kv.shape != (N,):
            raise InputError(f"gantry_deg and kv_source_deg must have shape ({N},)")
        if self.pixels is not None:
            object.__setattr__(self, "pixels", _frozen(check_shape("pixels", self.pixels, (N, n, 2))))
        object.__setattr__(self, "frame", _frozen(frame.astype(np.int64)))
        object.__setattr__(self, "gantry_deg", _frozen(gantry))
        object.__setattr__(self, "kv_source_deg", _frozen(kv))

    def _set_weight_arrays(self, m: NDArray[np.bool_]) -> None:
        """``data_weights`` (zero where not detected), ``interval_weights``, ``temporal_axis_weights``."""
        N, n = m.shape
        d = np.ones((N, n)) if self.data_weights is None else self.data_weights
        c = np.ones(max(N - 1, 0)) if self.interval_weights is None else self.interval_weights
        a = np.ones(3) if self.temporal_axis_weights is None else self.temporal_axis_weights
        d = check_nonnegative("data_weights", d, (N, n))
        object.__setattr__(self, "data_weights", _frozen(np.where(m, d, 0.0)))
        object.__setattr__(
            self, "interval_weights", _frozen(check_nonnegative("interval_weights", c, (max(N - 1, 0),)))
        )
        object.__setattr__(self, "temporal_axis_weights", _frozen(check_nonnegative("temporal_axis_weights", a, (3,))))

    # ------------------------------------------------------------------ shape
    @property
    def n_frames(self) -> int:
        """N, the number of projections."""
        return int(self.sources_mm.shape[0])

    @property
    def n_points(self) -> int:
        """n, the number of reference points."""
        return int(self.reference_mm.shape[0])

    @property
    def frames_without_detection(self) -> int:
        """How many frames have no detected point (they keep only temporal and rigid terms)."""
        return int(np.sum(~self.mask.any(axis=1)))

    def with_weights(self, temporal_weight: float | None = None, rigid_weight: float | None = None) -> Problem:
        """A copy with other weights (the data are shared, not copied)."""
        return replace(
            self,
            temporal_weight=self.temporal_weight if temporal_weight is None else temporal_weight,
            rigid_weight=self.rigid_weight if rigid_weight is None else rigid_weight,
        )

    @property
    def is_paper_objective(self) -> bool:
        """True when the optional weight arrays are at their defaults and no motion prior is set (the paper's F)."""
        return bool(
            np.all(self.data_weights[self.mask] == 1.0)
            and np.all(self.interval_weights == 1.0)
            and np.all(self.temporal_axis_weights == 1.0)
            and self.motion_prior_precision is None
        )

    @property
    def has_motion_prior(self) -> bool:
        """True when the optional motion-prior term is set."""
        return self.motion_prior_precision is not None

    def motion_prior_root(self) -> FloatArray:
        """``C_i`` with ``C_i C_i^T = Lambda_i``, shape (n, 3, 3), so the prior is ``sum |C_i^T (y_ki - mu_i)|^2``.

        From the eigen-decomposition ``Lambda_i = V diag(w) V^T``: ``C_i = V diag(sqrt(w))``
        (works for a singular ``Lambda_i``). Zeros when no prior is set.
        """
        if self.motion_prior_precision is None:
            return np.zeros((self.n_points, 3, 3))
        w, v = np.linalg.eigh(self.motion_prior_precision)
        return np.asarray(v * np.sqrt(np.maximum(w, 0.0))[:, None, :], dtype=np.float64)

    def temporal_coupling(self, temporal_weight: float | None = None) -> FloatArray:
        """``w_t c_k a_j``: weight of the temporal difference of interval k on axis j, shape (N-1, 3)
        (``w_t`` the problem's temporal weight, or the one given)."""
        w = self.temporal_weight if temporal_weight is None else temporal_weight
        return w * self.interval_weights[:, None] * self.temporal_axis_weights[None, :]

    def with_options(self, **changes: Any) -> Problem:
        """A copy with other weights or weight arrays (``data_weights``, ``interval_weights``,
        ``temporal_axis_weights``, ``temporal_weight``, ``rigid_weight``) or motion prior
        (``motion_prior_mean_mm`` and ``motion_prior_precision``; both None removes it)."""
        allowed = {
            "data_weights", "interval_weights", "temporal_axis_weights", "temporal_weight", "rigid_weight",
            "motion_prior_mean_mm", "motion_prior_precision",
        }  # fmt: skip
        unknown = set(changes) - allowed
        if unknown:
            raise InputError(f"unknown problem option(s) {', '.join(sorted(unknown))}")
        return replace(self, **changes)

    def with_mask(self, mask: ArrayLike) -> Problem:
        """A copy in which only the detections where ``mask`` is true are kept."""
        keep = np.asarray(mask, dtype=bool) & self.mask
        pixels = None if self.pixels is None else np.where(keep[..., None], self.pixels, np.nan)
        return replace(self, mask=keep, pixels=pixels, data_weights=np.where(keep, self.data_weights, 0.0))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(
        cls,
        reference_mm: ArrayLike,
        sources_mm: ArrayLike,
        directions: ArrayLike,
        time_s: ArrayLike,
        mask: ArrayLike | None = None,
        *,
        temporal_weight: float = 1.0,
        rigid_weight: float = 1e-6,
        **metadata: Any,
    ) -> Problem:
        """Build from rays directly.

        Parameters
        ----------
        reference_mm : array_like, shape (n, 3)
            Reference points ``x_i``.
        sources_mm : array_like, shape (N, 3)
            Source position ``s_k`` of each frame.
        directions : array_like, shape (N, n, 3)
            Unit ray directions ``e_ki``; NaN or zero where the point was not detected.
        time_s : array_like, shape (N,)
            Acquisition times, strictly increasing.
        mask : array_like of bool, shape (N, n), optional
            ``m_ki``; by default "detected wherever the direction is finite and non-zero".
        temporal_weight, rigid_weight : float
            ``w_t`` and ``w_r``.
        **metadata
            Further :class:`Problem` fields (``frame``, ``gantry_deg``, ``kv_source_deg``,
            ``geometry``, ``pixels``, ``data_weights``, ``interval_weights``,
            ``temporal_axis_weights``, ``motion_prior_mean_mm``, ``motion_prior_precision``).

        Returns
        -------
        Problem
        """
        e = np.asarray(directions, dtype=float)
        if mask is None:
            mask = np.all(np.isfinite(e), axis=-1) & (np.nan_to_num(np.abs(e)).sum(axis=-1) > 0)
        return cls(
            reference_mm=np.asarray(reference_mm, float),
            sources_mm=np.asarray(sources_mm, float),
            directions=np.nan_to_num(e),
            mask=np.asarray(mask, bool),
            time_s=np.asarray(time_s, float),
            temporal_weight=temporal_weight,
            rigid_weight=rigid_weight,
            **metadata,
        )

    @classmethod
    def from_detections(
        cls,
        geometry: Geometry,
        reference_mm: ArrayLike,
        pixels: ArrayLike,
        time_s: ArrayLike,
        gantry_deg: ArrayLike,
        kv_source_deg: ArrayLike | None = None,
        *,
        frame: ArrayLike | None = None,
        temporal_weight: float = 1.0,
        rigid_weight: float = 1e-6,
    ) -> Problem:
        """Build from pixel detections (NaN where missing) and the imager geometry.

        Parameters
        ----------
        geometry : Geometry
        reference_mm : array_like, shape (n, 3)
        pixels : array_like, shape (N, n, 2)
            ``(col, row)`` of each point in each frame, NaN where not detected.
        time_s, gantry_deg : array_like, shape (N,)
        kv_source_deg : array_like, shape (N,), optional
            Wins over ``gantry_deg + kv_offset_deg`` where finite.
        """
        px = np.asarray(pixels, dtype=float)
        gantry = np.asarray(gantry_deg, dtype=float)
        phi = kv_source_angle_deg(gantry, geometry.kv_offset_deg, kv_source_deg)
        if px.ndim != 3 or px.shape[-1] != 2 or px.shape[0] != phi.shape[0]:
            raise InputError(f"Expected pixels of shape ({phi.shape[0]}, n, 2), got {px.shape}")
        mask = np.all(np.isfinite(px), axis=-1)
        sources, directions = geometry.backproject(np.nan_to_num(px), phi[:, None])
        return cls(
            reference_mm=np.asarray(reference_mm, float),
            sources_mm=sources[:, 0, :],
            directions=np.where(mask[..., None], directions, 0.0),
            mask=mask,
            time_s=np.asarray(time_s, float),
            temporal_weight=temporal_weight,
            rigid_weight=rigid_weight,
            frame=None if frame is None else np.asarray(frame),  # type: ignore[arg-type]
            gantry_deg=gantry,
            kv_source_deg=phi,
            geometry=geometry,
            pixels=px,
        )

    @classmethod
    def from_files(
        cls,
        geometry: str | Path,
        reference: str | Path,
        detections: str | Path,
        *,
        temporal_weight: float = 1.0,
        rigid_weight: float = 1e-6,
        min_confidence: float | None = None,
    ) -> Problem:
        """Build from the contract files ``geometry.toml``, ``reference.csv``, ``detections.csv``.

        Parameters
        ----------
        geometry, reference, detections : str or Path
            The three files; each is validated, and bad content raises
            :class:`~pm3opt.errors.InputError` naming the file, row and field.
        temporal_weight, rigid_weight : float
            ``w_t`` and ``w_r``.
        min_confidence : float, optional
            Leave out (as not detected) the detections whose ``confidence`` column, as
            written by ``pm3opt detect``, is below this value or empty; the file must then
            have that column.

        Returns
        -------
        Problem
        """
        from .io import read_detections, read_reference

        geo = Geometry.from_toml(geometry)
        ref = read_reference(reference)
        det = read_detections(detections, ref.points_mm.shape[0])
        pixels = det.pixels
        if min_confidence is not None:
            if "confidence" not in det.extra:
                raise InputError(f"{detections}: no confidence column (needed for a minimum confidence)")
            confident = det.extra["confidence"] >= min_confidence  # NaN (empty) is below
            pixels = np.where(confident[..., None], pixels, np.nan)
            if not np.isfinite(pixels).all(axis=-1).any():
                raise InputError(f"{detections}: no detection has a confidence of at least {min_confidence:g}")
        if not det.mask.any():
            raise InputError(f"{detections}: no point is detected in any frame")
        phi = kv_source_angle_deg(det.gantry_deg, geo.kv_offset_deg, det.kv_source_deg)
        warn_weak_depth(phi[np.isfinite(pixels).all(axis=-1).any(axis=-1)], str(detections))
        return cls.from_detections(
            geo,
            ref.points_mm,
            pixels,
            det.time_s,
            det.gantry_deg,
            det.kv_source_deg,
            frame=det.frame,
            temporal_weight=temporal_weight,
            rigid_weight=rigid_weight,
        )


# ---------------------------------------------------------------------------- objective
def objective_terms(
    problem: Problem, points_mm: ArrayLike, rotations: ArrayLike, translations_mm: ArrayLike
) -> dict[str, float]:
    """The terms of F, unweighted, and F.

    Parameters
    ----------
    problem : Problem
    points_mm : array_like, shape (N, n, 3)
        ``Y``.
    rotations : array_like, shape (N, 3, 3)
        ``R_k``.
    translations_mm : array_like, shape (N, 3)
        ``T_k``.

    Returns
    -------
    dict
        ``data`` (``sum d_ki m_ki |P_ki (y_ki - s_k)|^2``), ``temporal``
        (``sum_k c_k sum_ij a_j (y_{k+1,ij} - y_kij)^2``), ``rigid`` (sum of squares),
        ``prior`` (``sum_k sum_i (y_ki - mu_i)^T Lambda_i (y_ki - mu_i)``, 0.0 without a
        motion prior) and ``objective = data + w_t temporal + w_r rigid + prior``.
    """
    y = np.asarray(points_mm, dtype=float)
    r = np.asarray(rotations, dtype=float)
    t = np.asarray(translations_mm, dtype=float)
    e = problem.directions
    rel = y - problem.sources_mm[:, None, :]
    along = np.sum(rel * e, axis=-1)
    perp = rel - along[..., None] * e  # P_ki (y_ki - s_k), without cancellation
    data = float(np.sum(problem.data_weights * np.sum(perp * perp, axis=-1)))  # d_ki is 0 where undetected
    step = y[1:] - y[:-1]
    diff2 = np.sum(step * step, axis=1)  # (N-1, 3): summed over points
    temporal = float(problem.interval_weights @ diff2 @ problem.temporal_axis_weights) if diff2.size else 0.0
    fitted = np.matmul(r, problem.reference_mm.T).transpose(0, 2, 1) + t[:, None, :]
    misfit = y - fitted
    rigid = float(np.sum(misfit * misfit))
    prior = 0.0
    if problem.motion_prior_precision is not None and problem.motion_prior_mean_mm is not None:
        dev = y - problem.motion_prior_mean_mm[None]
        prior = float(np.einsum("kia,iab,kib->", dev, problem.motion_prior_precision, dev))
    total = data + problem.temporal_weight * temporal + problem.rigid_weight * rigid + prior
    return {"data": data, "temporal": temporal, "rigid": rigid, "prior": prior, "objective": total}


def objective(problem: Problem, points_mm: ArrayLike, rotations: ArrayLike, translations_mm: ArrayLike) -> float:
    """F(Y, R, T) for the problem's weights (see :func:`objective_terms`)."""
    return objective_terms(problem, points_mm, rotations, translations_mm)["objective"]
