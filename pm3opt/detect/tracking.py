"""Tracking-aided second pass: re-identification in a tight window around the endpoints
predicted from a first reconstruction.

:func:`predict_endpoints` reconstructs the arc from the first pass's detections (those at
or above a confidence, through the package's reconstruction, :func:`pm3opt.fast.solve_fast`
by default) and projects each frame's rigid pose ``R_k x + T_k`` of the reference: since
every pose is pulled by the neighbouring frames (the temporal term), a frame is not read in
isolation. :func:`reidentify` then finds each marker again in that frame, starting from its
predicted ends instead of the groups of step 4:

1. the sub-pixel profile refinement of step 5 (:func:`~.endpoints.refine_endpoints_profile`)
   along the predicted segment, with a length prior tightened to the predicted projected
   length (``0.85 L - 2`` to ``1.15 L + 2`` px);
2. where the markers touch or cross (segments within ``joint_refinement_px``), each is
   refined again with a model of the other subtracted (as in the first pass);
3. a marker seen nearly end-on (predicted length below ``short_px``) or whose refinement
   fails is placed by shifting its predicted ends to the ridge's centroid near the
   predicted centre;
4. the ends are named by the prediction (the permutation nearer to the predicted ends),
   so markers cannot be swapped;
5. each end's uncertainty and confidence come from the two-marker model
   (:mod:`.joint`) and the distance from the prediction (:mod:`.confidence`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..geometry import Geometry, segment_distance_px
from .endpoints import refine_endpoints_profile, subtract_marker

__all__ = ["ReidentifySettings", "end_confidence", "predict_endpoints", "reidentify", "reidentify_frame", "second_pass"]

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
        Each marker's predicted ends are first moved by the best whole-pixel shift (within
        this) of a model of the marker matched to the ridge image, the other subtracted.
    """

    window_px: float = 12.0
    short_px: float = 8.0
    joint_refinement_px: float = 6.0
    min_confidence: float = 0.0
    search_px: int = 6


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
    """Endpoints (geometry pixel coordinates) predicted by a reconstruction, shape (N, 4, 2).

    ``pixels`` (N, 4, 2) are the first pass's detections (NaN where missing); ``usable``
    (N, 4) selects those entering the reconstruction (default: all finite ones). The
    reconstruction's temporal weight is lower than the paper's (0.01 instead of 1): at
    0.5 s between frames the paper's weight smooths the breathing away (measured on the
    tuning scenes: 90th percentile of the predicted ends' error 9 px at 1, 3.6 px at 0.01).
    """
    from ..fast import solve_fast
    from ..geometry import kv_source_angle_deg
    from ..problem import Problem

    px = np.array(pixels, dtype=float)
    if usable is not None:
        px[~np.asarray(usable, dtype=bool)] = np.nan
    x = np.asarray(reference_mm, dtype=float)
    problem = Problem.from_detections(
        geometry, x, px, time_s, gantry_deg, kv_source_deg, temporal_weight=temporal_weight, rigid_weight=1e-6
    )
    result = solve_fast(problem)
    phi = kv_source_angle_deg(np.asarray(gantry_deg, float), geometry.kv_offset_deg, kv_source_deg)
    pose_points = np.einsum("kij,nj->kni", result.rotations, x) + result.translations_mm[:, None, :]
    return np.asarray(geometry.project(pose_points, phi[:, None]), dtype=float)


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
    """Both markers' predicted ends moved by the best whole-pixel shift of a model of each
    (:func:`~.joint.marker_model`), one at a time with the other subtracted, twice."""
    from .joint import best_shift, ridge_height, subtract_model

    params = [np.r_[pred[j].ravel(), 0.0, -np.inf, 0.0] for j in range(2)]  # amplitude 0 until placed
    for _ in range(2):
        for j in range(2):
            params[j] = best_shift(subtract_model(ridge, params[1 - j], 4.0), params[j], search_px)
            params[j][5] = np.log(max(ridge_height(ridge, params[j][:4].reshape(2, 2)), 1e-6))
    return np.stack([params[j][:4].reshape(2, 2) for j in range(2)])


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
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Re-identify both markers from their predicted ends (module notes), box coordinates.

    Parameters
    ----------
    fine, lap, ridge : ndarray of float32, shape (h, w)
        The box's lightly smoothed attenuation image, its Laplacian and ridge image.
    predicted_px : ndarray, shape (4, 2)

    Returns
    -------
    ends : ndarray, shape (4, 2)
        In the reference order.
    refined : ndarray of bool, shape (2,)
        Whether each marker's profile refinement succeeded (else centroid-placed).
    """
    settings = settings or ReidentifySettings()
    pred = np.asarray(predicted_px, dtype=float).reshape(2, 2, 2)
    ends = pred.copy()
    refined = np.zeros(2, dtype=bool)
    if settings.search_px > 0:
        pred = _shift_search(ridge, pred, settings.search_px)
    args = []
    for j in range(2):
        length = float(np.linalg.norm(pred[j, 1] - pred[j, 0]))
        lo, hi = max(2.0, 0.85 * length - 2.0), 1.15 * length + 2.0
        args.append((lo, hi))
        if length < settings.short_px:
            ends[j] = _centroid_shift(ridge, pred[j])
            continue
        cols, rows = _segment_pixels(pred[j], fine.shape)
        new, _, ok = refine_endpoints_profile(
            fine, lap, cols, rows, pred[j], extension_px=6.0, min_length_px=lo, max_length_px=hi
        )
        if ok:
            ends[j], refined[j] = _name_ends(new, pred[j]), True
        else:
            ends[j] = _centroid_shift(ridge, pred[j])
    if refined.all() and float(segment_distance_px(ends[0], ends[1])) <= settings.joint_refinement_px:
        for _ in range(2):
            for j in (0, 1):
                clean = subtract_marker(fine, ends[1 - j])
                cols, rows = _segment_pixels(ends[j], fine.shape)
                new, _, ok = refine_endpoints_profile(
                    clean, lap, cols, rows, ends[j], extension_px=6.0, min_length_px=args[j][0],
                    max_length_px=args[j][1],
                )  # fmt: skip
                if ok:
                    ends[j] = _name_ends(new, pred[j])
    return ends.reshape(4, 2), refined


def reidentify_frame(
    image: ArrayLike,
    predicted_px: ArrayLike,
    *,
    smoothing_px: float = 1.5,
    refine_smoothing_px: float = 0.7,
    tophat_px: int = 7,
    settings: ReidentifySettings | None = None,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], FloatArray]:
    """The second pass on one whole image (image pixel coordinates).

    Returns
    -------
    pixels : ndarray, shape (4, 2)
    sd_px : ndarray, shape (4, 2)
        Standard deviations (col, row) from the two-marker model.
    refined : ndarray of bool, shape (2,)
    moved_px : ndarray, shape (4,)
        Distance of each end from its prediction.
    """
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
        return nan4, nan4, np.zeros(2, bool), np.full(4, np.nan)
    box = img[r0 : r1 + 1, c0 : c1 + 1]
    raw = attenuation_image(box, 0.0)
    ridge = ridge_image(smooth_image(raw, smoothing_px), tophat_px)
    fine = smooth_image(raw, refine_smoothing_px)
    lap = laplacian(ridge)
    origin = np.array([c0, r0], dtype=float)
    ends, refined = reidentify(fine, lap, ridge, pred - origin, settings)
    sd, _ = end_uncertainty(ridge_image(fine, tophat_px), ends.reshape(2, 2, 2))
    pixels = ends + origin
    return pixels, sd.reshape(4, 2), refined, np.linalg.norm(pixels - pred, axis=1)


#: Confidence model of the second pass: an end's error is taken as Gaussian per axis with
#: ``sigma^2 = sd^2 + (MOVE_FRACTION * moved)^2 + FLOOR_PX^2`` (``sd`` from the two-marker
#: model, ``moved`` the distance from the prediction) and the confidence is the chance
#: that both ``|e_u|, |e_v| <= 1 px``. Chosen on the tuning scenes (the project's simulator).
MOVE_FRACTION = 0.3
FLOOR_PX = 0.2


def end_confidence(sd_px: FloatArray, moved_px: FloatArray) -> FloatArray:
    """Confidence per end (module constants), shape ``moved_px.shape``; NaN where unknown."""
    from scipy.special import erf

    sd = np.asarray(sd_px, dtype=float)
    sigma = np.sqrt(sd**2 + (MOVE_FRACTION * np.asarray(moved_px, float))[..., None] ** 2 + FLOOR_PX**2)
    with np.errstate(invalid="ignore"):
        p = erf(1.0 / (np.sqrt(2.0) * sigma))
    return np.asarray(np.prod(p, axis=-1), dtype=float)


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
    (module notes); returns a new run whose detections are the second pass's, with
    ``first_pass`` and ``predicted`` kept. ``loaders`` give each frame's image again;
    ``shifts`` each image's pixel shift from the geometry (DICOM piercing points)."""
    import time
    from dataclasses import replace

    from .pipeline import FrameDetection

    settings = settings or ReidentifySettings()
    first = run.pixels
    conf = run.confidence
    usable = np.isfinite(conf) & (conf >= settings.min_confidence)
    if first.shape[0] < 3 or usable.sum() < 6:
        return run
    pred = predict_endpoints(geometry, reference_mm, first, run.time_s, run.gantry_deg, run.kv_source_deg,
                             usable=usable)  # fmt: skip
    detections = []
    for k, load in enumerate(loaders):
        start = time.perf_counter()
        shift = np.zeros(2) if shifts is None or shifts[k] is None else np.asarray(shifts[k], float)
        pixels, sd, _, moved = reidentify_frame(load(), pred[k] + shift, settings=settings)
        found = np.all(np.isfinite(pixels), axis=1).reshape(2, 2).all(axis=1)
        confidence = np.where(np.repeat(found, 2), end_confidence(sd, moved), np.nan)
        detections.append(FrameDetection(
            pixels=pixels - shift, confidence=confidence, found=found, threshold=np.nan, n_groups=0,
            seconds=time.perf_counter() - start, sd_px=sd,
        ))  # fmt: skip
    return replace(run, detections=detections, first_pass=first, predicted=pred)
