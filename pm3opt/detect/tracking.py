"""Tracking-aided second pass: re-identification in a tight window around the endpoints
predicted from a first reconstruction.

:func:`predict_with_sd` reconstructs the arc from the first pass's detections (those at
or above a confidence; by default with the statistical model,
:func:`pm3opt.statistical.fit_statistical`, whose robust loss down-weights gross
detections; ``prediction="paper"``: the paper's objective, :func:`predict_endpoints`) and
projects each frame's rigid pose ``R_k x + T_k`` of the reference, with the pose
covariance propagated to a per-end sd: since every pose is pulled by the neighbouring
frames (the temporal term), a frame is not read in isolation. Each frame's search windows
are sized by that sd (:meth:`ReidentifySettings.for_prediction_sd`), and by default the
second pass's ends are reconstructed, predicted and re-identified twice more
(``iterations``). :func:`reidentify` then finds each marker again in that frame, starting
from its predicted ends instead of the groups of step 4:

0. the markers not kept from the first pass are placed together, as one rigid template of
   their predicted layout, where it matches the ridge image best (``pair_search``,
   :func:`~.joint.best_pair_shift`), then each across itself;
1. the sub-pixel profile refinement of step 5 (:func:`~.endpoints.refine_endpoints_profile`)
   along the predicted segment, with a length prior tightened to the predicted projected
   length (``0.85 L - 2`` to ``1.15 L + 2`` px);
2. where the markers touch or cross (segments within ``joint_refinement_px``), each is
   refined again with a model of the other subtracted (as in the first pass);
3. a marker seen nearly end-on (predicted length below ``short_px``) or whose refinement
   fails is placed by shifting its predicted ends to the ridge's centroid near the
   predicted centre;
4. a marker found again although its first-pass ends are self-consistent (length,
   direction and position as predicted) gets them back when the two-marker image model
   fits them at least as well (the second pass never overrules a consistent first pass on
   a poor prediction alone);
5. the ends are named by the prediction (the permutation nearer to the predicted ends),
   so markers cannot be swapped;
6. the final ends are fitted to the raw image under a Gaussian prior on the predicted
   layout (each marker's length and direction, their offset; ``layout_prior``,
   :class:`~.rawfit.LayoutPrior`): the MAP ends and the posterior's sd;
7. each end's uncertainty and confidence come from the two-marker model
   (:mod:`.joint`), the distance from the prediction and, after the last round, the
   distance from the reprojection of the statistical model fitted to the final ends
   (whose robust loss down-weights a gross end; :mod:`.confidence`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from ..geometry import Geometry, segment_distance_px
from .endpoints import refine_endpoints_profile, refine_ends_local, subtract_marker

__all__ = [
    "FRAME_PREDICTIONS",
    "PREDICTIONS",
    "ArcReidentification",
    "FrameReidentification",
    "LeaveOutCheck",
    "Prediction",
    "ReidentifySettings",
    "consistent_with_prediction",
    "fifth_round_settings",
    "leave_end_out",
    "leave_out_check",
    "mend_frames",
    "predict_endpoints",
    "predict_with_sd",
    "project_pose",
    "reidentify",
    "reidentify_arc",
    "reidentify_frame",
    "reidentify_image",
    "second_pass",
    "sixth_round_settings",
    "trajectory_prediction",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ReidentifySettings:
    """Settings of the second pass.

    Attributes
    ----------
    window_px : float
        Half-size of the search window around the predicted markers.
    short_px : float
        Below this predicted length a marker is placed by the ridge centroid only.
    joint_refinement_px : float
        Markers closer than this are refined again with the other subtracted.
    min_confidence : float
        First-pass detections below this confidence are left out of the reconstruction
        that makes the prediction.
    search_px : int
        Each marker's predicted ends are first moved across the marker (within this) to
        where the ridge along the predicted segment is highest.
    local_ends, end_search_px : bool, float
        Each end found by a blurred-step fit within ``end_search_px`` of its (shifted)
        prediction (:func:`~.endpoints.refine_ends_local`); False: the first pass's
        profile refinement with the length prior tightened to the predicted length.
    joint_fit : bool
        Touching or crossing markers are finally fitted jointly by the two-marker model.
    gate_px : float
        A marker whose first-pass ends both lie within this distance of the prediction
        keeps them.
    refit_kept : bool
        Whether touching markers that both kept their first-pass ends are still refined
        jointly (else they are left as the first pass found them).
    keep_consistent, length_tol_px, angle_tol_deg : bool, float, float
        A marker found again from the prediction gets its first-pass ends back when they
        are self-consistent (length within ``max(length_tol_px, 15 %)`` of the predicted
        length, direction within ``angle_tol_deg``, centre within ``window_px``) and the
        two-marker image model fits them at least as well as the re-identified ends.
    raw_fit : bool
        The final ends and their sd from the model fitted to the raw attenuation image
        (:func:`~.rawfit.refine_raw`, the first pass's settings; both markers at once where
        they come within ``joint_refinement_px``); where it is not accepted the ends stay
        and the sd is the two-marker ridge model's.
    prediction : str
        How the ends are predicted (:func:`predict_with_sd`, :data:`PREDICTIONS`):
        ``"statistical"`` (default since the fifth round), ``"statistical-loo"`` or
        ``"paper"`` (the fourth round's).
    gate_sd, min_gate_px, max_search_px, max_end_search_px : float
        With ``gate_sd > 0`` each frame's windows are sized by the larger sd of its
        prediction (:meth:`for_prediction_sd`): the gate ``gate_sd * sd`` within
        ``[min_gate_px, gate_px]``, the across search within ``[1, max_search_px]`` and
        the end search within ``[2, max_end_search_px]``; 0: the fixed ``gate_px``,
        ``search_px`` and ``end_search_px``.
    iterations, refit_min_confidence : int, float
        Rounds of predict and re-identify; from the second on, the prediction is made
        from the previous round's ends whose confidence (the ``"selection"`` coefficients
        of :mod:`.confidence`) is at least ``refit_min_confidence`` (each round starts
        again from the first pass's ends).
    confidence_model : str
        The confidence's coefficients (:data:`~.confidence.CONFIDENCE_MODELS`).
    pair_search, pair_refine_px : bool, int
        The markers not kept are first placed together by the predicted layout as one
        rigid template (:func:`~.joint.best_pair_shift` on the ridge image, both directions
        within ``search_px``; a marker kept lends its offset from the prediction to the
        other); the across search per marker then runs within ``pair_refine_px`` only.
        False: the across search per marker alone (the fifth round, :func:`fifth_round_settings`).
    layout_prior, prior_sd_scale, prior_floor_px, prior_max_move_px, prior_together_px : bool and floats
        The raw-image end fit is the MAP fit under a Gaussian prior on the predicted layout
        (:class:`~.rawfit.LayoutPrior`: each marker's projected length and direction, the
        offset between the markers), each sd ``prior_sd_scale`` times the larger predicted
        sd of the ends concerned and at least ``prior_floor_px``; it is accepted when no end
        moves more than ``prior_max_move_px``; with the prior the two markers are fitted
        together (their offset's prior used) where they come within ``prior_together_px``.
        False: maximum likelihood (the first pass's limit on the move).
    leave_out, frame_prediction, leave_out_folds : bool, str, int
        The leave-out check of the final ends (:func:`leave_out_check`, seventh round): each
        frame predicted without its own ends (``frame_prediction``, :data:`FRAME_PREDICTIONS`:
        ``"refit"``, the default, ``leave_out_folds`` refits of the statistical model, every
        ``leave_out_folds``-th frame left out of each; ``"trajectory"``, its translation from
        the neighbouring frames' fitted trajectory, :func:`trajectory_prediction`, tighter
        where the motion between frames is predictable) and each end by the final fit's
        cavity without that end (:func:`leave_end_out`).
    frame_z_cap, end_z_cap, end_floor_px : float
        An end more than ``frame_z_cap`` (resp. ``end_z_cap``) sd from its frame's (resp. its
        own) leave-out prediction is flagged (``frame_z_cap`` is off, inf, by default: on the
        tuning scenes it flagged ends within 1 px and no gross one); the cavity residual's sd
        is floored at ``end_floor_px``
        (:func:`~.confidence.cap_above`). Needs the final reconstruction (a confidence model
        with ``z_final``); False: the sixth round's output.
    mend, mend_z, mend_ends : bool, float, bool
        With ``leave_out``: a frame that the check contradicts as a whole (an end more than
        ``mend_z`` sd from the frame's leave-out prediction; with ``mend_ends`` also one with
        an end beyond ``end_z_cap`` from its cavity) is re-identified once more around the
        leave-out prediction (:func:`mend_frames`) and the new ends kept where they agree
        better with it and the two-marker image model fits them at least as well.
    """

    window_px: float = 12.0
    short_px: float = 8.0
    joint_refinement_px: float = 6.0
    min_confidence: float = 0.0
    search_px: int = 4
    local_ends: bool = True
    end_search_px: float = 3.0
    joint_fit: bool = True
    gate_px: float = 5.0
    refit_kept: bool = True
    keep_consistent: bool = True
    length_tol_px: float = 2.5
    angle_tol_deg: float = 15.0
    raw_fit: bool = True
    prediction: str = "statistical"
    gate_sd: float = 3.0
    min_gate_px: float = 1.5
    max_search_px: float = 10.0
    max_end_search_px: float = 8.0
    iterations: int = 3
    refit_min_confidence: float = 0.3
    confidence_model: str = "fifth"
    pair_search: bool = True
    pair_refine_px: int = 2
    layout_prior: bool = True
    prior_sd_scale: float = 1.0
    prior_floor_px: float = 0.5
    prior_max_move_px: float = 8.0
    prior_together_px: float = 6.0
    leave_out: bool = True
    frame_prediction: str = "refit"
    leave_out_folds: int = 5
    frame_z_cap: float = float("inf")
    end_z_cap: float = 4.0
    end_floor_px: float = 0.15
    mend: bool = True
    mend_z: float = 3.0
    mend_ends: bool = False

    def __post_init__(self) -> None:
        from .confidence import CONFIDENCE_MODELS

        if self.prediction not in PREDICTIONS:
            raise InputError(f"unknown prediction {self.prediction!r}; choose one of {', '.join(PREDICTIONS)}")
        if self.confidence_model not in CONFIDENCE_MODELS:
            raise InputError(f"unknown confidence model {self.confidence_model!r}; choose one of "
                             f"{', '.join(CONFIDENCE_MODELS)}")  # fmt: skip
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise InputError(f"iterations must be a whole number >= 1, got {self.iterations!r}")
        if not (0.0 <= self.refit_min_confidence < 1.0):
            raise InputError(f"refit_min_confidence must be in [0, 1), got {self.refit_min_confidence!r}")
        if not (np.isfinite(self.gate_sd) and self.gate_sd >= 0):
            raise InputError(f"gate_sd must be a number >= 0, got {self.gate_sd!r}")
        self._check_prior_settings()

    def _check_prior_settings(self) -> None:
        """The pair search's and layout prior's settings (one InputError naming the field)."""
        for name in ("prior_sd_scale", "prior_floor_px"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{name} must be a number > 0, got {value!r}")
        for name in ("prior_max_move_px", "prior_together_px"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be a number >= 0, got {value!r}")
        if not (isinstance(self.pair_refine_px, int) and self.pair_refine_px >= 0):
            raise InputError(f"pair_refine_px must be a whole number >= 0, got {self.pair_refine_px!r}")
        if self.frame_prediction not in FRAME_PREDICTIONS:
            raise InputError(f"unknown frame_prediction {self.frame_prediction!r}; choose one of "
                             f"{', '.join(FRAME_PREDICTIONS)}")  # fmt: skip
        if not (isinstance(self.leave_out_folds, int) and self.leave_out_folds >= 2):
            raise InputError(f"leave_out_folds must be a whole number >= 2, got {self.leave_out_folds!r}")
        for name in ("frame_z_cap", "end_z_cap", "end_floor_px", "mend_z"):
            value = getattr(self, name)
            if not (value > 0):  # inf switches a cap off
                raise InputError(f"{name} must be a number > 0, got {value!r}")

    def for_prediction_sd(self, sd_px: float) -> ReidentifySettings:
        """These settings with the windows sized by a frame's predicted sd (px): the gate
        ``gate_sd * sd`` within ``[min_gate_px, gate_px]``, the across search and the end
        search no larger than it (``gate_sd`` 0 or an sd not known: unchanged)."""
        from dataclasses import replace

        if self.gate_sd <= 0 or not np.isfinite(sd_px):
            return self
        reach = self.gate_sd * sd_px
        gate = float(np.clip(reach, self.min_gate_px, self.gate_px))
        search = int(np.ceil(np.clip(reach, 1.0, self.max_search_px)))
        return replace(self, gate_px=gate, search_px=search,
                       end_search_px=float(np.clip(reach, 2.0, self.max_end_search_px)))  # fmt: skip


def fifth_round_settings() -> ReidentifySettings:
    """The fifth round's second pass (its addendum's confidence): no pair search, no layout
    prior, two rounds."""
    return ReidentifySettings(pair_search=False, layout_prior=False, iterations=2, leave_out=False)


def sixth_round_settings() -> ReidentifySettings:
    """The sixth round's second pass: no leave-out check, no mend."""
    return ReidentifySettings(leave_out=False)


def fourth_round_settings() -> ReidentifySettings:
    """The fourth round's second pass: the paper's prediction, fixed windows, one iteration
    and the fourth round's confidence coefficients (``--prediction paper``)."""
    return ReidentifySettings(prediction="paper", gate_sd=0.0, iterations=1, confidence_model="fourth",
                              pair_search=False, layout_prior=False, leave_out=False)  # fmt: skip


#: Predictions of the second pass (:func:`predict_with_sd`); the first is the default.
PREDICTIONS = ("statistical", "statistical-loo", "paper")

#: Leave-frame-out predictions of the check (:func:`leave_out_check`); the first is the default.
FRAME_PREDICTIONS = ("refit", "trajectory")


@dataclass(frozen=True)
class Prediction:
    """Each frame's predicted endpoints and their standard deviations (geometry pixels).

    Attributes
    ----------
    pixels, sd_px : ndarray, shape (N, 4, 2)
        Predicted ends and the sd (col, row) of the prediction, propagated from the
        reconstruction's per-frame pose covariance (:func:`pm3opt.uncertainty.pose_covariances`).
    method : str
        One of :data:`PREDICTIONS`.
    rotations, translations_mm : ndarray, shape (N, 3, 3) and (N, 3), or None
        The poses projected.
    """

    pixels: FloatArray
    sd_px: FloatArray
    method: str
    rotations: FloatArray | None = None
    translations_mm: FloatArray | None = None


def predict_endpoints(
    geometry: Geometry,
    reference_mm: ArrayLike,
    pixels: ArrayLike,
    time_s: ArrayLike,
    gantry_deg: ArrayLike,
    kv_source_deg: ArrayLike | None = None,
    *,
    usable: ArrayLike | None = None,
    temporal_weight: float = 0.01,
) -> FloatArray:
    """Endpoints (geometry pixel coordinates) predicted by the paper's objective, shape (N, 4, 2).

    (The third and fourth rounds' prediction, ``prediction="paper"`` of
    :func:`predict_with_sd`.) ``pixels`` (N, 4, 2) are the first pass's detections (NaN
    where missing); ``usable`` (N, 4) selects those entering the reconstruction (default:
    all finite ones). The reconstruction's temporal weight is lower than the paper's (0.01
    instead of 1): at 0.5 s between frames the paper's weight smooths the breathing away
    (measured on the tuning scenes: 90th percentile of the predicted ends' error 9 px at
    1, 3.6 px at 0.01).
    """
    return predict_with_sd(geometry, reference_mm, pixels, time_s, gantry_deg, kv_source_deg, usable=usable,
                           method="paper", temporal_weight=temporal_weight, with_sd=False).pixels  # fmt: skip


def predict_with_sd(
    geometry: Geometry,
    reference_mm: ArrayLike,
    pixels: ArrayLike,
    time_s: ArrayLike,
    gantry_deg: ArrayLike,
    kv_source_deg: ArrayLike | None = None,
    *,
    usable: ArrayLike | None = None,
    method: str = "statistical",
    temporal_weight: float = 0.01,
    folds: int = 5,
    with_sd: bool = True,
) -> Prediction:
    """Each frame's endpoints predicted from a reconstruction of the first pass, with sd.

    ``method`` (:data:`PREDICTIONS`): ``"statistical"`` fits the statistical model
    (:func:`pm3opt.statistical.fit_statistical`: weights estimated from the arc, a robust
    loss that down-weights gross detections); ``"statistical-loo"`` the same, but each
    frame predicted by a fit without its own detections (``folds`` fits, every
    ``folds``-th frame left out of each: a gross first-pass end cannot pull its own
    prediction); ``"paper"`` the paper's objective with ``temporal_weight`` (the
    fourth round's prediction, :func:`predict_endpoints`). Each frame's rigid pose
    ``R_k x + T_k`` of the reference is projected; the sd is the pose covariance
    propagated through the projection (``with_sd=False``: NaN).
    """
    from ..geometry import kv_source_angle_deg
    from ..problem import Problem

    if method not in PREDICTIONS:
        raise InputError(f"unknown prediction {method!r}; choose one of {', '.join(PREDICTIONS)}")
    px = np.array(pixels, dtype=float)
    if usable is not None:
        px[~np.asarray(usable, dtype=bool)] = np.nan
    x = np.asarray(reference_mm, dtype=float)
    phi = kv_source_angle_deg(np.asarray(gantry_deg, float), geometry.kv_offset_deg, kv_source_deg)

    def fit(p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        problem = Problem.from_detections(geometry, x, p, time_s, gantry_deg, kv_source_deg,
                                          temporal_weight=temporal_weight, rigid_weight=1e-6)  # fmt: skip
        return _pose_fit(problem, "paper" if method == "paper" else "statistical", with_sd)

    if method == "statistical-loo" and px.shape[0] >= 2 * folds:
        rot, trans, cov = np.empty((px.shape[0], 3, 3)), np.empty((px.shape[0], 3)), np.empty((px.shape[0], 6, 6))
        for f in range(folds):
            out = np.arange(f, px.shape[0], folds)
            held = px.copy()
            held[out] = np.nan
            r, t, c = fit(held)
            rot[out], trans[out] = r[out], t[out]
            cov[out] = np.nan if c is None else c[out]
    else:
        rot, trans, c = fit(px)
        cov = np.full((px.shape[0], 6, 6), np.nan) if c is None else c
    pred, sd = project_pose(geometry, x, rot, trans, phi, cov)
    return Prediction(pred, sd, method, rot, trans)


def _pose_fit(problem: Any, model: str, with_sd: bool) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Rotations (N, 3, 3), translations (N, 3) and pose covariances (N, 6, 6) or None."""
    from ..fast import solve_fast
    from ..statistical import fit_statistical, residual_noise_mm
    from ..uncertainty import pose_covariances

    if model == "statistical":
        fitted = fit_statistical(problem)
        result, final, noise = fitted.solution, fitted.problem, fitted.noise_mm
    else:
        result = solve_fast(problem)
        final, noise = problem, residual_noise_mm(problem, result) if with_sd else 0.0
    cov = None
    if with_sd and np.isfinite(noise) and noise > 0:
        try:
            cov = pose_covariances(final, result, noise)
        except InputError:
            cov = None
    return np.asarray(result.rotations, float), np.asarray(result.translations_mm, float), cov


def project_pose(
    geometry: Geometry,
    reference_mm: FloatArray,
    rotations: FloatArray,
    translations_mm: FloatArray,
    phi_deg: FloatArray,
    covariances: FloatArray,
    step: float = 1e-4,
) -> tuple[FloatArray, FloatArray]:
    """Projected ends ``R_k x + T_k`` (N, 4, 2) and their sd (N, 4, 2) under the pose
    covariances (N, 6, 6; rotation about the patient axes in rad, then translation in mm),
    by a central-difference Jacobian of the projection."""
    body = np.einsum("kij,nj->kni", rotations, reference_mm)
    points = body + translations_mm[:, None, :]
    pixels = np.asarray(geometry.project(points, phi_deg[:, None]), dtype=float)
    directions = np.concatenate([np.cross(np.eye(3)[:, None, None, :], body[None]), np.broadcast_to(
        np.eye(3)[:, None, None, :], (3, *body.shape))])  # (6, N, 4, 3): d points / d pose  # fmt: skip
    plus = geometry.project(points[None] + step * directions, phi_deg[None, :, None])
    minus = geometry.project(points[None] - step * directions, phi_deg[None, :, None])
    jac = np.moveaxis((np.asarray(plus) - np.asarray(minus)) / (2 * step), 0, -1)  # (N, 4, 2, 6)
    var = np.einsum("knap,kpq,knaq->kna", jac, covariances, jac)
    return pixels, np.sqrt(np.maximum(var, 0.0))


def _segment_pixels(ends: FloatArray, box_shape: tuple[int, int]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Whole pixels along a segment (a stand-in for a step 4 group), inside the box."""
    length = float(np.linalg.norm(ends[1] - ends[0]))
    t = np.linspace(0.0, 1.0, max(int(np.ceil(length * 2)), 2))
    pts = np.rint(ends[0][None, :] + t[:, None] * (ends[1] - ends[0])[None, :]).astype(np.int64)
    h, w = box_shape
    pts[:, 0] = np.clip(pts[:, 0], 0, w - 1)
    pts[:, 1] = np.clip(pts[:, 1], 0, h - 1)
    pts = np.unique(pts, axis=0)
    return pts[:, 0], pts[:, 1]


def _centroid_shift(ridge: NDArray[np.float32], ends: FloatArray, reach_px: float = 4.0) -> FloatArray:
    """The predicted ends moved to the ridge's weighted centroid near the predicted centre."""
    centre = ends.mean(axis=0)
    h, w = ridge.shape
    c0, c1 = int(max(np.floor(centre[0] - reach_px), 0)), int(min(np.ceil(centre[0] + reach_px), w - 1))
    r0, r1 = int(max(np.floor(centre[1] - reach_px), 0)), int(min(np.ceil(centre[1] + reach_px), h - 1))
    patch = ridge[r0 : r1 + 1, c0 : c1 + 1].astype(float)
    patch = np.maximum(patch - np.percentile(patch, 75), 0.0)
    if patch.sum() <= 0:
        return ends.copy()
    yy, xx = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
    found = np.array([np.sum(patch * xx), np.sum(patch * yy)]) / patch.sum()
    return ends + (found - centre)[None, :]


def _shift_search(ridge: NDArray[np.float32], pred: FloatArray, search_px: int) -> FloatArray:
    """Each marker's predicted ends moved across the marker (along its normal) to the offset,
    within ``search_px``, where the median ridge value along the segment is largest (the
    position along the marker is left to the end fits: a bar matches itself shifted along)."""
    from .endpoints import _sample

    out = pred.copy()
    offsets = np.arange(-search_px, search_px + 0.01, 0.5)
    t = np.linspace(0.1, 0.9, 17)
    for j in range(2):
        a, b = pred[j]
        length = float(np.linalg.norm(b - a))
        if length < 2.0:
            continue
        normal = np.array([-(b - a)[1], (b - a)[0]]) / length
        base = a[None, :] + t[:, None] * (b - a)[None, :]
        pts = base[None, :, :] + offsets[:, None, None] * normal[None, None, :]
        score = np.median(_sample(ridge, pts[..., 0], pts[..., 1]), axis=1)
        k = int(np.argmax(score))
        shift = float(offsets[k])
        if 0 < k < offsets.size - 1:
            denom = score[k - 1] - 2 * score[k] + score[k + 1]
            if denom < 0:
                shift += 0.5 * 0.5 * (score[k - 1] - score[k + 1]) / denom
        out[j] = pred[j] + shift * normal[None, :]
    return out


def _refine_one(
    fine: NDArray[np.float32], lap: NDArray[np.float32], pred: FloatArray, settings: ReidentifySettings
) -> FloatArray:
    """One marker's ends from its predicted ends: local end fits (``local_ends``) or the
    first pass's profile refinement with a tightened length prior."""
    if settings.local_ends:
        return refine_ends_local(fine, pred, search_px=settings.end_search_px)
    length = float(np.linalg.norm(pred[1] - pred[0]))
    cols, rows = _segment_pixels(pred, fine.shape)
    new, _, ok = refine_endpoints_profile(
        fine, lap, cols, rows, pred, extension_px=6.0, min_length_px=max(2.0, 0.85 * length - 2.0),
        max_length_px=1.15 * length + 2.0,
    )  # fmt: skip
    return _name_ends(new, pred) if ok else pred.copy()


def _name_ends(ends: FloatArray, predicted: FloatArray) -> FloatArray:
    """The two ends in the order of the predicted ones (the nearer permutation)."""
    straight = np.linalg.norm(ends - predicted, axis=1).sum()
    swapped = np.linalg.norm(ends[::-1] - predicted, axis=1).sum()
    return ends if straight <= swapped else ends[::-1]


def reidentify(
    fine: NDArray[np.float32],
    lap: NDArray[np.float32],
    ridge: NDArray[np.float32],
    predicted_px: FloatArray,
    settings: ReidentifySettings | None = None,
    first_px: FloatArray | None = None,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Re-identify both markers from their predicted ends (module notes), box coordinates.

    Parameters
    ----------
    fine, lap, ridge : ndarray of float32, shape (h, w)
        The box's lightly smoothed attenuation image, its Laplacian and ridge image.
    predicted_px : ndarray, shape (4, 2)
    first_px : ndarray, shape (4, 2), optional
        The first pass's ends (NaN where not found). A marker whose first-pass ends both lie
        within ``gate_px`` of the prediction keeps them (refined jointly if the markers
        touch); the others are found again from the prediction.

    Returns
    -------
    ends : ndarray, shape (4, 2)
        In the reference order.
    kept : ndarray of bool, shape (2,)
        Whether each marker kept its first-pass ends.
    """
    settings = settings or ReidentifySettings()
    pred = np.asarray(predicted_px, dtype=float).reshape(2, 2, 2)
    first = np.full((2, 2, 2), np.nan) if first_px is None else np.asarray(first_px, dtype=float).reshape(2, 2, 2)
    with np.errstate(invalid="ignore"):
        kept = np.all(np.linalg.norm(first - pred, axis=-1) <= settings.gate_px, axis=1)
    start = pred
    if settings.pair_search and settings.search_px > 0 and not kept.all():
        start = _pair_start(ridge, pred, first, kept, settings)
    elif settings.search_px > 0:
        start = _shift_search(ridge, pred, settings.search_px)
    start = np.where(kept[:, None, None], first, start)
    ends = start.copy()
    long = np.linalg.norm(start[:, 1] - start[:, 0], axis=1) >= settings.short_px
    for j in np.flatnonzero(~kept):
        ends[j] = _refine_one(fine, lap, start[j], settings) if long[j] else _centroid_shift(ridge, start[j])
    if kept.all() and not settings.refit_kept:
        return ends.reshape(4, 2), kept
    if long.all() and float(segment_distance_px(ends[0], ends[1])) <= settings.joint_refinement_px:
        for _ in range(2):
            for j in np.flatnonzero(~kept):
                ends[j] = _refine_one(subtract_marker(fine, ends[1 - j]), lap, start[j], settings)
        if settings.joint_fit:
            ends = _joint_fit(fine, ends, settings.end_search_px)
    if settings.keep_consistent:
        ends, kept = _prefer_first(fine, ends, first, pred, kept, settings)
    return ends.reshape(4, 2), kept


def _pair_start(
    ridge: NDArray[np.float32],
    pred: FloatArray,
    first: FloatArray,
    kept: NDArray[np.bool_],
    settings: ReidentifySettings,
) -> FloatArray:
    """The markers not kept moved together as one rigid template of the predicted layout
    (:func:`~.joint.best_pair_shift`, within ``search_px`` in both directions), then each
    across itself within ``pair_refine_px`` (:func:`_shift_search`). A kept marker's offset
    from its prediction moves the other's template first (the layout holds; the image
    decides the rest)."""
    from .joint import best_pair_shift

    free = ~kept
    moved = pred.copy()
    if kept.any():
        moved[free] += (first[kept].mean(axis=(0, 1)) - pred[kept].mean(axis=(0, 1)))[None, None, :]
    moved[free] += best_pair_shift(ridge, moved[free], settings.search_px)[None, None, :]
    if settings.pair_refine_px > 0:
        moved = _shift_search(ridge, moved, settings.pair_refine_px)
    return moved


def consistent_with_prediction(first: FloatArray, pred: FloatArray, settings: ReidentifySettings) -> NDArray[np.bool_]:
    """Whether each first-pass marker (2, 2, 2) is self-consistent with the predicted layout:
    found, its projected length within ``max(length_tol_px, 15 %)`` of the predicted one, its
    centre within ``window_px`` of the predicted centre and (markers longer than 15 px) its
    direction within ``angle_tol_deg`` of the predicted direction."""
    with np.errstate(invalid="ignore"):
        d1, dp = first[:, 1] - first[:, 0], pred[:, 1] - pred[:, 0]
        l1, lp = np.linalg.norm(d1, axis=1), np.linalg.norm(dp, axis=1)
        ok_len = np.abs(l1 - lp) <= np.maximum(settings.length_tol_px, 0.15 * lp)
        ok_pos = np.linalg.norm(first.mean(axis=1) - pred.mean(axis=1), axis=1) <= settings.window_px
        cos = np.abs(np.sum(d1 * dp, axis=1)) / np.maximum(l1 * lp, 1e-9)
        ok_dir = (lp < 15.0) | (cos >= np.cos(np.radians(settings.angle_tol_deg)))
        return np.all(np.isfinite(first), axis=(1, 2)) & ok_len & ok_pos & ok_dir


def _prefer_first(
    fine: NDArray[np.float32],
    ends: FloatArray,
    first: FloatArray,
    pred: FloatArray,
    kept: NDArray[np.bool_],
    settings: ReidentifySettings,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """A re-identified marker whose first-pass ends are self-consistent
    (:func:`consistent_with_prediction`) gets them back when the two-marker image model
    fits them at least as well (:func:`~.joint.model_residuals`): the second pass does not
    overrule a consistent first pass on the strength of a poor prediction alone."""
    from .filters import ridge_image
    from .joint import model_residuals

    candidates = np.flatnonzero(~kept & consistent_with_prediction(first, pred, settings))
    if candidates.size == 0:
        return ends, kept
    image = ridge_image(fine, 7)
    ends, kept = ends.copy(), kept.copy()
    for j in candidates:
        trial = ends.copy()
        trial[j] = first[j]
        rss = model_residuals(image, np.stack([ends, trial]))
        if np.isfinite(rss[1]) and rss[1] <= rss[0]:
            ends, kept[j] = trial, True
    return ends, kept


def _joint_fit(fine: NDArray[np.float32], ends: FloatArray, max_move_px: float) -> FloatArray:
    """Touching or crossing markers: the two-marker model (:func:`~.joint.fit_marker_pair`)
    fitted from the separately refined ends, kept when no end moves more than ``max_move_px``."""
    from .filters import ridge_image
    from .joint import fit_marker_pair

    fit = fit_marker_pair(ridge_image(fine, 7), ends, reach_px=3.0)
    if fit.ok and float(np.max(np.linalg.norm(fit.ends_px - ends, axis=-1))) <= max_move_px:
        return np.asarray(fit.ends_px, dtype=float)
    return ends


@dataclass(frozen=True)
class FrameReidentification:
    """The second pass on one image (image pixel coordinates).

    Attributes
    ----------
    pixels, sd_px : ndarray, shape (4, 2)
        Ends and their standard deviations (col, row): from the raw-image fit where it
        was accepted, else from the two-marker ridge model.
    kept : ndarray of bool, shape (2,)
        Whether each marker kept its first-pass ends.
    moved_px : ndarray, shape (4,)
        Distance of each end from its prediction.
    snr : ndarray, shape (2,)
        Each marker's amplitude over the residual level of the two-marker model.
    ridge_sd_px : ndarray, shape (4, 2), or None
        The two-marker ridge model's sd of the ends, the calibrated confidence's input.
    """

    pixels: FloatArray
    sd_px: FloatArray
    kept: NDArray[np.bool_]
    moved_px: FloatArray
    snr: FloatArray
    ridge_sd_px: FloatArray | None = None


def reidentify_image(
    image: ArrayLike,
    predicted_px: ArrayLike,
    *,
    first_px: ArrayLike | None = None,
    predicted_sd_px: ArrayLike | None = None,
    smoothing_px: float = 1.5,
    refine_smoothing_px: float = 0.7,
    tophat_px: int = 7,
    settings: ReidentifySettings | None = None,
) -> FrameReidentification:
    """The second pass on one whole image (:class:`FrameReidentification`);
    ``predicted_sd_px`` (4, 2), the prediction's sd, sizes the layout prior
    (``settings.layout_prior``; without it no prior is used)."""
    from .filters import attenuation_image, laplacian, ridge_image, smooth_image
    from .joint import end_uncertainty

    settings = settings or ReidentifySettings()
    img = np.asarray(image)
    pred = np.asarray(predicted_px, dtype=float).reshape(4, 2)
    pad = settings.window_px + 12
    lo = np.floor(pred.min(axis=0) - pad).astype(int)
    hi = np.ceil(pred.max(axis=0) + pad).astype(int)
    c0, r0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    c1, r1 = min(int(hi[0]), img.shape[1] - 1), min(int(hi[1]), img.shape[0] - 1)
    nan4 = np.full((4, 2), np.nan)
    if c1 - c0 < 16 or r1 - r0 < 16 or not np.all(np.isfinite(pred)):
        return FrameReidentification(nan4, nan4, np.zeros(2, bool), np.full(4, np.nan), np.zeros(2))
    box = img[r0 : r1 + 1, c0 : c1 + 1]
    raw = attenuation_image(box, 0.0)
    ridge = ridge_image(smooth_image(raw, smoothing_px), tophat_px)
    fine = smooth_image(raw, refine_smoothing_px)
    lap = laplacian(ridge)
    origin = np.array([c0, r0], dtype=float)
    first = None if first_px is None else np.asarray(first_px, dtype=float).reshape(4, 2) - origin
    ends, kept = reidentify(fine, lap, ridge, pred - origin, settings, first)
    sd, snr = end_uncertainty(ridge_image(fine, tophat_px), ends.reshape(2, 2, 2))
    ridge_sd = sd.reshape(4, 2)
    final, final_sd = ends, ridge_sd
    if settings.raw_fit:
        prior = None
        if settings.layout_prior and predicted_sd_px is not None:
            prior = _layout_prior(ends, pred - origin, np.asarray(predicted_sd_px, dtype=float), settings)
        together = settings.joint_refinement_px if prior is None else settings.prior_together_px
        final, final_sd = _raw_fit(raw, box, ends, ridge_sd, together, prior, settings.prior_max_move_px)
    pixels = final + origin
    moved = np.linalg.norm(pixels - pred, axis=1)
    return FrameReidentification(pixels, final_sd, kept, moved, snr, ridge_sd)


@functools.lru_cache(maxsize=1)
def _first_pass_defaults() -> Any:
    """The first pass's default :class:`~.pipeline.DetectorSettings` (made once: read per frame)."""
    from .pipeline import DetectorSettings

    return DetectorSettings()


def _layout_prior(
    ends: FloatArray, pred: FloatArray, pred_sd: FloatArray, settings: ReidentifySettings
) -> tuple[FloatArray, FloatArray] | None:
    """The layout prior's predicted ends (2, 2, 2; each marker's named like its found ends)
    and sd (3: each marker's, then the offset's; ``prior_sd_scale`` times the larger
    predicted sd concerned, floored at ``prior_floor_px``); None where the sd is not known."""
    sd = np.asarray(pred_sd, dtype=float).reshape(2, 2, 2)
    if not np.all(np.isfinite(sd)):
        return None
    found = ends.reshape(2, 2, 2)
    named = np.stack([_name_ends(pred.reshape(2, 2, 2)[j], found[j]) for j in range(2)])
    per_marker = np.r_[sd.reshape(2, 4).max(axis=1), sd.max()]
    return named, np.maximum(settings.prior_sd_scale * per_marker, settings.prior_floor_px)


def _raw_fit(
    raw: NDArray[np.float32],
    box: NDArray[Any],
    ends: FloatArray,
    sd: FloatArray,
    reach_px: float,
    prior: tuple[FloatArray, FloatArray] | None = None,
    prior_max_move_px: float = 2.5,
) -> tuple[FloatArray, FloatArray]:
    """The found markers' ends (4, 2) and sd from the raw-image fit (:func:`~.rawfit.refine_markers`,
    :func:`~.pipeline.raw_fit_options` of the default :class:`~.pipeline.DetectorSettings`),
    both together where they come within ``reach_px``; the given sd where a fit is not
    accepted. ``prior``: the layout prior's predicted ends and sd (:func:`_layout_prior`), the
    fit then MAP and accepted within ``prior_max_move_px``."""
    from .pipeline import raw_fit_options
    from .rawfit import refine_markers

    d = _first_pass_defaults()
    options = raw_fit_options(d)
    predicted, prior_sd = (None, None) if prior is None else prior
    if prior is not None:
        options["max_move_px"] = prior_max_move_px
    new, new_sd, ok = refine_markers(raw, box if d.raw_fit_weighted else None, ends.reshape(2, 2, 2),
                                     together_px=reach_px, prior_sd_px=prior_sd, predicted_px=predicted,
                                     **options)  # fmt: skip
    out_sd = np.where(ok[:, None, None], new_sd, sd.reshape(2, 2, 2))
    return new.reshape(4, 2), out_sd.reshape(4, 2)


def reidentify_frame(
    image: ArrayLike,
    predicted_px: ArrayLike,
    *,
    first_px: ArrayLike | None = None,
    predicted_sd_px: ArrayLike | None = None,
    settings: ReidentifySettings | None = None,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], FloatArray]:
    """The second pass on one whole image (image pixel coordinates): ``pixels`` (4, 2),
    ``sd_px`` (4, 2), ``kept`` (2,) and ``moved_px`` (4,) of :func:`reidentify_image`."""
    r = reidentify_image(image, predicted_px, first_px=first_px, predicted_sd_px=predicted_sd_px, settings=settings)
    return r.pixels, r.sd_px, r.kept, r.moved_px


@dataclass(frozen=True)
class ArcReidentification:
    """The second pass over an arc (geometry pixel coordinates).

    Attributes
    ----------
    pixels, sd_px, predicted : ndarray, shape (N, 4, 2)
    confidence : ndarray, shape (N, 4)
        Calibrated (:mod:`.confidence`), NaN where not found.
    seconds : ndarray, shape (N,)
        Re-identification time per frame (the reconstructions' share included).
    snr : ndarray, shape (N, 2)
        Each marker's signal-to-noise ratio under the two-marker model.
    predicted_sd : ndarray, shape (N, 4, 2), or None
        The sd of the (last) prediction, NaN where not known.
    ridge_sd_px : ndarray, shape (N, 4, 2), or None
        The two-marker ridge model's sd of the ends (a feature of the confidence).
    final_px, final_sd_px : ndarray, shape (N, 4, 2), or None
        The reprojection of the statistical model fitted to the final ends and its sd
        (the ``z_final`` feature of the confidence; None where that is not used).
    check : LeaveOutCheck or None
        The leave-out check of the final ends (``settings.leave_out``; None where off).
    """

    pixels: FloatArray
    sd_px: FloatArray
    predicted: FloatArray
    confidence: FloatArray
    seconds: FloatArray
    snr: FloatArray
    predicted_sd: FloatArray | None = None
    ridge_sd_px: FloatArray | None = None
    final_px: FloatArray | None = None
    final_sd_px: FloatArray | None = None
    check: LeaveOutCheck | None = None


def reidentify_arc(
    images: Sequence[Callable[[], NDArray[Any]]],
    geometry: Geometry,
    reference_mm: ArrayLike,
    first_px: ArrayLike,
    first_confidence: ArrayLike,
    time_s: ArrayLike,
    gantry_deg: ArrayLike,
    kv_source_deg: ArrayLike | None = None,
    *,
    shifts: Sequence[FloatArray | None] | None = None,
    settings: ReidentifySettings | None = None,
) -> ArcReidentification:
    """Predict every frame's endpoints from the first pass and re-identify each frame around
    them (module notes); with ``settings.iterations`` 2 or more, the result is reconstructed,
    predicted and re-identified again (each time from the first pass's ends). ``images``
    give each frame's image (callables; with iterations the images are kept in memory);
    ``shifts`` each image's pixel shift from the geometry (DICOM piercing points)."""
    import time

    from .confidence import cap_above, uses_final

    settings = settings or ReidentifySettings()
    first = np.asarray(first_px, dtype=float)
    conf = np.asarray(first_confidence, dtype=float)
    n = len(images)
    cache: dict[int, NDArray[Any]] = {}

    def load(k: int) -> NDArray[Any]:
        if settings.iterations == 1:
            return images[k]()
        if k not in cache:
            cache[k] = images[k]()
        return cache[k]

    current, usable = first, np.isfinite(conf) & (conf >= settings.min_confidence)
    seconds = np.zeros(n)
    for round_ in range(settings.iterations):
        start = time.perf_counter()
        pred = predict_with_sd(geometry, reference_mm, current, time_s, gantry_deg, kv_source_deg, usable=usable,
                               method=settings.prediction, with_sd=settings.gate_sd > 0)  # fmt: skip
        share = (time.perf_counter() - start) / max(n, 1)
        pixels, sd, snr, ridge_sd, frame_seconds = _reidentify_frames(load, n, pred, first, shifts, settings)
        seconds += frame_seconds + share
        if round_ == settings.iterations - 1:
            break  # the next round's starting ends are not needed after the last one
        current, usable = pixels, np.all(np.isfinite(pixels), axis=-1)
        if settings.refit_min_confidence > 0:
            c = _confidence(pixels, sd, ridge_sd, pred, first, conf, snr, "selection")
            usable &= np.nan_to_num(c) >= settings.refit_min_confidence
    final, check = None, None
    if uses_final(settings.confidence_model):
        start = time.perf_counter()
        fit = functools.partial(_final_and_check, geometry, reference_mm, time_s, gantry_deg, kv_source_deg, settings)
        (pixels, sd, ridge_sd, snr), final, check = _final_stage(fit, load, (pixels, sd, ridge_sd, snr), shifts,
                                                                 settings)  # fmt: skip
        seconds += (time.perf_counter() - start) / max(n, 1)
    confidence = _confidence(pixels, sd, ridge_sd, pred, first, conf, snr, settings.confidence_model, final)
    if check is not None:
        confidence = cap_above(cap_above(confidence, check.z_frame, settings.frame_z_cap), check.z_end,
                               settings.end_z_cap)  # fmt: skip
    return ArcReidentification(pixels, sd, pred.pixels, confidence, seconds, snr, pred.sd_px, ridge_sd,
                               final_px=None if final is None else final.pixels,
                               final_sd_px=None if final is None else final.sd_px, check=check)  # fmt: skip


_Ends = tuple[FloatArray, FloatArray, FloatArray, FloatArray]


def _final_stage(
    fit: Callable[[FloatArray, FloatArray], tuple[Prediction, LeaveOutCheck | None]],
    load: Callable[[int], NDArray[Any]],
    ends: _Ends,
    shifts: Sequence[FloatArray | None] | None,
    settings: ReidentifySettings,
) -> tuple[_Ends, Prediction, LeaveOutCheck | None]:
    """The final fit and the leave-out check of the final ``ends`` (pixels, sd, ridge sd, snr),
    the contradicted frames mended (``settings.mend``) and, where any was, both again."""
    from dataclasses import replace

    final, check = fit(ends[0], ends[1])
    if check is None or not settings.mend or not check.contradicted(settings).any():
        return ends, final, check
    *mended_ends, mended = mend_frames(load, *ends, check, shifts, settings)
    if not mended.any():
        return ends, final, check
    final, check = fit(mended_ends[0], mended_ends[1])
    assert check is not None
    return (mended_ends[0], mended_ends[1], mended_ends[2], mended_ends[3]), final, replace(check, mended=mended)


def _final_and_check(
    geometry: Geometry,
    reference_mm: ArrayLike,
    time_s: ArrayLike,
    gantry_deg: ArrayLike,
    kv_source_deg: ArrayLike | None,
    settings: ReidentifySettings,
    pixels: FloatArray,
    sd: FloatArray,
) -> tuple[Prediction, LeaveOutCheck | None]:
    """The statistical model fitted to the final ends, and the leave-out check (``settings.leave_out``)."""
    final = predict_with_sd(geometry, reference_mm, pixels, time_s, gantry_deg, kv_source_deg)
    if not settings.leave_out:
        return final, None
    check = leave_out_check(geometry, reference_mm, pixels, sd, time_s, gantry_deg, kv_source_deg, final=final,
                            frame_prediction=settings.frame_prediction, folds=settings.leave_out_folds,
                            exclude_z=min(settings.frame_z_cap, settings.mend_z),
                            floor_px=settings.end_floor_px)  # fmt: skip
    return final, check


@dataclass(frozen=True)
class LeaveOutCheck:
    """The leave-out check of an arc's final ends (geometry pixels; :func:`leave_out_check`).

    Attributes
    ----------
    frame_px, frame_sd_px : ndarray, shape (N, 4, 2)
        Each frame's ends predicted by the statistical model refitted without that frame's
        ends (its neighbours' prediction), and the sd of that prediction.
    z_frame : ndarray, shape (N, 4)
        Each end's distance from ``frame_px`` over the combined sd (larger of col and row;
        :func:`~.confidence.normalised_distance`, clipped at 10).
    end_px, end_sd_px : ndarray, shape (N, 4, 2)
        Each end predicted by the final fit without that end (its cavity,
        :func:`leave_end_out`), and the sd.
    z_end : ndarray, shape (N, 4)
        Each end's distance from ``end_px`` over its sd with the arc's noise level.
    noise_px : float
        The arc's noise level of an end about the final fit (px).
    mended : ndarray of bool, shape (N,)
        Frames whose ends :func:`mend_frames` replaced.
    """

    frame_px: FloatArray
    frame_sd_px: FloatArray
    z_frame: FloatArray
    end_px: FloatArray
    end_sd_px: FloatArray
    z_end: FloatArray
    noise_px: float
    mended: NDArray[np.bool_]

    def contradicted(self, settings: ReidentifySettings) -> NDArray[np.bool_]:
        """Frames (N,) to mend: an end beyond ``settings.mend_z`` from the frame's leave-out
        prediction or (``settings.mend_ends``) beyond ``settings.end_z_cap`` from its cavity."""
        with np.errstate(invalid="ignore"):
            far = self.z_frame > settings.mend_z
            if settings.mend_ends:
                far |= self.z_end > settings.end_z_cap
        return np.asarray(np.any(far, axis=1))


def leave_end_out(
    pixels: ArrayLike, final_px: ArrayLike, final_sd_px: ArrayLike, floor_px: float = 0.15
) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """Each end's cavity of the final fit: the prediction of the end by the fit without it.

    For an end ``y`` with residual ``r = y - f`` from the final reprojection ``f`` (sd ``s``
    per axis) and noise variance ``R`` (the arc's: the robust mean square residual plus the
    median ``s^2``, the same for every end), the linear-Gaussian leave-one-out identities
    give, per axis, the residual's variance ``R - s^2``, the cavity prediction
    ``y - r R / (R - s^2)`` and its variance ``s^2 R / (R - s^2)``. Where ``R - s^2`` is below
    ``floor_px^2`` (the fit leaves the end little redundancy, or its sd is larger than the
    arc's scatter) the residual's sd is taken as ``floor_px`` and the cavity is NaN. Returns
    the cavity predictions (N, 4, 2), their sd, ``z`` (N, 4: the larger over col and row of
    ``|r| / sqrt(R - s^2)``, clipped at 10, NaN where not found) and ``sqrt(R)`` (px).
    """
    px, fin = np.asarray(pixels, dtype=float), np.asarray(final_px, dtype=float)
    s2 = np.asarray(final_sd_px, dtype=float) ** 2
    res = px - fin
    ok = np.isfinite(res) & np.isfinite(s2)
    if not ok.any():
        nan = np.full(px.shape, np.nan)
        return nan, nan, np.full(px.shape[:-1], np.nan), float("nan")
    noise2 = float(np.median(res[ok] ** 2) / 0.4549 + np.median(s2[ok]))  # 0.4549: median of chi-square(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        redundant = noise2 - s2 >= floor_px**2
        var = np.where(redundant, noise2 - s2, floor_px**2)
        cavity = np.where(redundant, px - res * noise2 / var, np.nan)  # little redundancy: no cavity prediction
        cavity_sd = np.where(redundant, np.sqrt(s2 * noise2 / var), np.nan)
        z = np.clip(np.max(np.abs(res) / np.sqrt(var), axis=-1), 0.0, 10.0)
    return cavity, cavity_sd, z, float(np.sqrt(noise2))


def leave_out_check(
    geometry: Geometry,
    reference_mm: ArrayLike,
    pixels: ArrayLike,
    sd_px: ArrayLike,
    time_s: ArrayLike,
    gantry_deg: ArrayLike,
    kv_source_deg: ArrayLike | None = None,
    *,
    final: Prediction | None = None,
    frame_prediction: str = "refit",
    folds: int = 5,
    exclude_z: float = 3.0,
    floor_px: float = 0.15,
) -> LeaveOutCheck:
    """The leave-out check of final ends ``pixels`` (N, 4, 2; ``sd_px`` their sd): each frame
    against a prediction without its own ends (a frame misplaced as a whole is contradicted
    by its neighbours even where the final fit follows it): ``"refit"`` (``folds`` exact
    refits, :func:`predict_with_sd` ``"statistical-loo"``) or ``"trajectory"``
    (:func:`trajectory_prediction`, the frames with an end beyond ``exclude_z`` left out of the
    neighbours' trajectory and every frame predicted again); and each end against the final
    fit's cavity without it (:func:`leave_end_out` with ``floor_px``). ``final``: the final
    fit's reprojection (fitted here when not given)."""
    from .confidence import normalised_distance

    if frame_prediction not in FRAME_PREDICTIONS:
        raise InputError(f"unknown frame_prediction {frame_prediction!r}; choose one of {', '.join(FRAME_PREDICTIONS)}")
    px, sd = np.asarray(pixels, dtype=float), np.asarray(sd_px, dtype=float)
    if final is None:
        final = predict_with_sd(geometry, reference_mm, px, time_s, gantry_deg, kv_source_deg)
    found = np.all(np.isfinite(px), axis=-1)
    if frame_prediction == "refit":
        frame = predict_with_sd(geometry, reference_mm, px, time_s, gantry_deg, kv_source_deg,
                                method="statistical-loo", folds=folds)  # fmt: skip
        frame_px, frame_sd = frame.pixels, frame.sd_px
    else:
        frame_px, frame_sd = trajectory_prediction(geometry, reference_mm, final, time_s, gantry_deg, kv_source_deg)
        far = np.any(normalised_distance(px, frame_px, frame_sd, sd) > exclude_z, axis=1)
        if far.any():  # a misplaced frame pulls its neighbours' predictions: left out of the trajectory
            frame_px, frame_sd = trajectory_prediction(geometry, reference_mm, final, time_s, gantry_deg,
                                                       kv_source_deg, exclude=far)  # fmt: skip
    z_frame = np.where(found, normalised_distance(px, frame_px, frame_sd, sd), np.nan)
    end_px, end_sd, z_end, noise = leave_end_out(px, final.pixels, final.sd_px, floor_px)
    return LeaveOutCheck(frame_px, frame_sd, z_frame, end_px, end_sd, z_end, noise, np.zeros(px.shape[0], bool))


def trajectory_prediction(
    geometry: Geometry,
    reference_mm: ArrayLike,
    final: Prediction,
    time_s: ArrayLike,
    gantry_deg: ArrayLike,
    kv_source_deg: ArrayLike | None = None,
    *,
    halfwidth: int = 2,
    exclude: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Each frame's ends predicted from its neighbours' fitted trajectory, without its own ends:
    the translation ``T_k`` of the final fit's poses (``final.rotations, final.translations_mm``)
    replaced by the least-squares polynomial in time (degree 2, 1 with two neighbours) through
    the translations of the frames within ``halfwidth`` of it (``exclude``: frames (N,) not
    used as neighbours), its own rotation kept (the layout is its own data's; the translation
    is what a frame misplaced as a whole gets wrong), projected with the sd per axis of ``T_k``
    about its prediction: the larger of the arc's robust spread (1.4826 MAD) and the mean square
    over the frames within ``2 halfwidth`` (not the frame and its two nearest: a misplaced frame
    pulls theirs). NaN where fewer than two neighbours are left."""
    from ..geometry import kv_source_angle_deg

    if final.rotations is None or final.translations_mm is None:
        raise InputError("the trajectory prediction needs the final fit's poses")
    trans, t = np.asarray(final.translations_mm, float), np.asarray(time_s, dtype=float)
    n = trans.shape[0]
    skip = np.zeros(n, bool) if exclude is None else np.asarray(exclude, dtype=bool)
    predicted = np.full_like(trans, np.nan)
    for k in range(n):
        near = [j for j in range(max(k - halfwidth, 0), min(k + halfwidth + 1, n)) if j != k and not skip[j]]
        if len(near) >= 2:
            design = np.vander(t[near] - t[k], min(3, len(near)))
            predicted[k] = np.linalg.lstsq(design, trans[near], rcond=None)[0][-1]
    ok = np.all(np.isfinite(predicted), axis=1) & ~skip
    cov = np.full((n, 6, 6), np.nan)
    if ok.sum() >= 3:
        d = np.where(ok[:, None], trans - predicted, np.nan)
        overall = (1.4826 * np.nanmedian(np.abs(d - np.nanmedian(d, axis=0)), axis=0)) ** 2
        cov[:] = 0.0
        for k in range(n):  # where the motion is fast its frames are predicted worse: the local spread
            near = [j for j in range(max(k - 2 * halfwidth, 0), min(k + 2 * halfwidth + 1, n)) if abs(j - k) > 1]
            local = d[near][np.all(np.isfinite(d[near]), axis=1)]
            spread = np.mean(local**2, axis=0) if local.shape[0] >= 2 else overall
            cov[k, 3:, 3:] = np.diag(np.maximum(overall, spread))
    phi = kv_source_angle_deg(np.asarray(gantry_deg, float), geometry.kv_offset_deg, kv_source_deg)
    body = np.where(np.isfinite(predicted), predicted, trans)
    pixels, sd = project_pose(geometry, np.asarray(reference_mm, float), np.asarray(final.rotations, float), body,
                              phi, cov)  # fmt: skip
    missing = ~np.all(np.isfinite(predicted), axis=1)
    pixels[missing], sd[missing] = np.nan, np.nan
    return pixels, sd


def mend_frames(
    load: Callable[[int], NDArray[Any]],
    pixels: FloatArray,
    sd: FloatArray,
    ridge_sd: FloatArray,
    snr: FloatArray,
    check: LeaveOutCheck,
    shifts: Sequence[FloatArray | None] | None,
    settings: ReidentifySettings,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """The frames the check contradicts (:meth:`LeaveOutCheck.contradicted`) re-identified once
    more (:func:`reidentify_image`) around the leave-out prediction: the frame's
    (``frame_px``, its sd) where an end exceeds ``mend_z``, else the final ends with
    each contradicted end moved to its cavity (``end_px``); the markers of the contradicted
    ends are found again, the others may keep their ends. The new ends are kept when (1) their
    largest distance from that prediction over the combined sd is smaller than the old
    ends' and (2) the two-marker model fits them on the ridge image at least as well
    (:func:`~.joint.model_residuals` on the same pixels). A frame with a marker missing is
    left as it is (the two cannot be compared). Returns the arrays, the mended ones replaced,
    and which frames were mended."""
    from .confidence import normalised_distance

    pixels, sd, ridge_sd, snr = pixels.copy(), sd.copy(), ridge_sd.copy(), snr.copy()
    mended = np.zeros(pixels.shape[0], dtype=bool)
    for k in map(int, np.flatnonzero(check.contradicted(settings))):
        whole = bool(np.any(check.z_frame[k] > settings.mend_z))
        bad = check.z_frame[k] > settings.mend_z if whole else check.z_end[k] > settings.end_z_cap
        if whole:
            pred, pred_sd = check.frame_px[k], check.frame_sd_px[k]
        else:
            pred = np.where(bad[:, None], check.end_px[k], pixels[k])
            pred_sd = np.where(bad[:, None], check.end_sd_px[k], sd[k])
        if not np.all(np.isfinite(pixels[k])):
            continue  # a marker missing: the image test cannot compare the old ends with new ones
        shift = np.zeros(2) if shifts is None or shifts[k] is None else np.asarray(shifts[k], float)
        image = load(k)
        with np.errstate(invalid="ignore"):
            inside = np.all((pred + shift >= 0) & (pred + shift <= np.array(image.shape[::-1]) - 1))
        if not (inside and np.all(np.isfinite(pred_sd))):
            continue  # no usable prediction of this frame
        first = pixels[k].copy()
        first[np.repeat(bad.reshape(2, 2).any(axis=1), 2)] = np.nan  # the contradicted markers found again
        r = reidentify_image(image, pred + shift, first_px=first + shift, predicted_sd_px=pred_sd,
                             settings=settings.for_prediction_sd(float(np.max(pred_sd))))  # fmt: skip
        new = r.pixels - shift
        if not np.all(np.isfinite(new)):
            continue
        z_old = normalised_distance(pixels[k], pred, pred_sd, sd[k])[bad].max()
        z_new = normalised_distance(new, pred, pred_sd, r.sd_px)[bad].max()
        if z_new < z_old and _image_prefers(image, pixels[k] + shift, r.pixels):
            pixels[k], sd[k], snr[k], mended[k] = new, r.sd_px, r.snr, True
            ridge_sd[k] = r.sd_px if r.ridge_sd_px is None else r.ridge_sd_px
    return pixels, sd, ridge_sd, snr, mended


def _image_prefers(image: NDArray[Any], old_px: FloatArray, new_px: FloatArray, pad: float = 12.0) -> bool:
    """Whether the two-marker model on the ridge image of the box around both sets of ends
    (image pixels, (4, 2) each) fits ``new_px`` at least as well as ``old_px``."""
    from .filters import attenuation_image, ridge_image, smooth_image
    from .joint import model_residuals

    both = np.concatenate([old_px, new_px])
    lo = np.maximum(np.floor(both.min(axis=0) - pad).astype(int), 0)
    hi = np.minimum(np.ceil(both.max(axis=0) + pad).astype(int), np.array(image.shape[::-1]) - 1)
    box = np.asarray(image)[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
    ridge = ridge_image(smooth_image(attenuation_image(box, 0.0), 0.7), 7)
    rss = model_residuals(ridge, np.stack([old_px - lo, new_px - lo]).reshape(2, 2, 2, 2))
    return bool(np.isfinite(rss[1]) and rss[1] <= rss[0])


def _reidentify_frames(
    load: Callable[[int], NDArray[Any]],
    n: int,
    pred: Prediction,
    first: FloatArray,
    shifts: Sequence[FloatArray | None] | None,
    settings: ReidentifySettings,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Every frame re-identified around its prediction, windows sized by its predicted sd:
    pixels, sd, snr, the ridge model's sd and seconds per frame."""
    import time

    pixels, sd, seconds = np.full((n, 4, 2), np.nan), np.full((n, 4, 2), np.nan), np.zeros(n)
    snr, ridge_sd = np.zeros((n, 2)), np.full((n, 4, 2), np.nan)
    for k in range(n):
        image = load(k)
        t0 = time.perf_counter()
        shift = np.zeros(2) if shifts is None or shifts[k] is None else np.asarray(shifts[k], float)
        frame_settings = settings.for_prediction_sd(float(np.max(pred.sd_px[k])))
        r = reidentify_image(image, pred.pixels[k] + shift, first_px=first[k] + shift, predicted_sd_px=pred.sd_px[k],
                             settings=frame_settings)  # fmt: skip
        pixels[k], sd[k], snr[k] = r.pixels - shift, r.sd_px, r.snr
        ridge_sd[k] = r.sd_px if r.ridge_sd_px is None else r.ridge_sd_px
        seconds[k] = time.perf_counter() - t0
    return pixels, sd, snr, ridge_sd, seconds


def _confidence(
    pixels: FloatArray,
    sd: FloatArray,
    ridge_sd: FloatArray,
    pred: Prediction,
    first: FloatArray,
    conf: FloatArray,
    snr: FloatArray,
    model: str,
    final: Prediction | None = None,
) -> FloatArray:
    """The calibrated confidence of the ends (:mod:`.confidence`), NaN where not found;
    ``final`` the final reconstruction's reprojection (the ``z_final`` feature and its cap)."""
    from .confidence import calibrated_confidence, cap_by_final, end_features

    features = end_features(pixels, ridge_sd, pred.pixels, first, conf, snr, fit_sd_px=sd, predicted_sd_px=pred.sd_px,
                            final_px=None if final is None else final.pixels,
                            final_sd_px=None if final is None else final.sd_px)  # fmt: skip
    confidence = calibrated_confidence(features, model=model)
    if final is not None:
        confidence = cap_by_final(confidence, features)
    confidence[~np.all(np.isfinite(pixels), axis=-1)] = np.nan
    return confidence


def second_pass(
    run: Any,
    loaders: Sequence[Callable[[], NDArray[Any]]],
    geometry: Geometry,
    reference_mm: ArrayLike,
    *,
    shifts: Sequence[FloatArray | None] | None = None,
    settings: ReidentifySettings | None = None,
) -> Any:
    """The tracking-aided second pass over a first pass's :class:`~.pipeline.DetectionRun`
    (:func:`reidentify_arc`); returns a new run whose detections are the second pass's,
    with ``first_pass`` and ``predicted`` kept. A run of fewer than 3 frames or 6 usable
    endpoints is returned unchanged."""
    from dataclasses import replace

    from .pipeline import FrameDetection

    settings = settings or ReidentifySettings()
    first, conf = run.pixels, run.confidence
    if first.shape[0] < 3 or np.sum(np.isfinite(conf) & (conf >= settings.min_confidence)) < 6:
        return run
    arc = reidentify_arc(loaders, geometry, reference_mm, first, conf, run.time_s, run.gantry_deg,
                         run.kv_source_deg, shifts=shifts, settings=settings)  # fmt: skip
    detections = []
    for k in range(first.shape[0]):
        found = np.all(np.isfinite(arc.pixels[k]), axis=1).reshape(2, 2).all(axis=1)
        detections.append(FrameDetection(
            pixels=arc.pixels[k], confidence=arc.confidence[k], found=found, threshold=np.nan, n_groups=0,
            seconds=float(arc.seconds[k]), sd_px=arc.sd_px[k],
        ))  # fmt: skip
    return replace(run, detections=detections, first_pass=first, predicted=arc.predicted)
