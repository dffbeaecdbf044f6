"""The seven steps for one projection, and for a folder of projections.

:func:`identify_endpoints` runs steps 1-6 on one image (modules :mod:`.roi`,
:mod:`.filters`, :mod:`.groups`, :mod:`.endpoints`); :func:`detect_images` runs it over
the frames of an image folder (:mod:`.readers`) and :func:`write_detections` writes the
contract's ``detections.csv`` with an extra ``confidence`` column.

A marker is reported only when its group passes plausibility checks (line fit
``R^2 >= min_r2``, projected length within ``min_length_fraction`` to
``max_length_fraction`` of the planned projection, centre inside an ROI circle, and the
pair consistent with the planned vector between the markers);
otherwise it is left out, never guessed. Where steps 4-5 leave a marker missing, a matched
filter of a bar of its planned length looks for it where the other marker and the planned
layout put it (else in its ROI circle); what it finds passes the same checks
(``DetectorSettings.line_search_min_z``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from ..geometry import Geometry, segment_distance_px
from .endpoints import (
    MarkerFit,
    assign_markers,
    coarse_endpoints,
    order_ends,
    refine_endpoints,
    refine_endpoints_profile,
    subtract_marker,
)
from .filters import (
    attenuation_image,
    bar_templates,
    laplacian,
    line_responses,
    match_orientations,
    ridge_image,
    smooth_image,
)
from .groups import find_groups
from .joint import _point_segment_px
from .roi import marker_roi, roi_radius_px

__all__ = [
    "PLACEMENT_SETTINGS",
    "DetectorSettings",
    "FrameDetection",
    "detect_images",
    "identify_endpoints",
    "placement_detector",
    "sixth_round_detector",
    "write_detections",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DetectorSettings:
    """Settings of the identification (defaults: the paper's values where it gives them).

    Attributes
    ----------
    motion_range_mm : float
        Expected motion range ``Delta`` of the ROI radius (paper: 30 mm).
    marker_length_mm : float or None
        ``l`` of the ROI radius; None: the length of each reference marker.
    smoothing_px : float
        Gaussian smoothing of the attenuation image before steps 2-3.
    template_px : int
        Template size (paper: 17 x 17).
    n_orientations : int
        Template orientations (paper: 8, 22.5 deg apart).
    merge_max_px, merge_min_r2 : int, float
        Step 4 iii (paper: < 60 px, R^2 > 0.6).
    min_groups, max_groups : int
        Step 4 stopping range (paper: 2-5).
    min_group_px : int
        Smallest group counted in step 4.
    min_score : float
        Step 4 i: smallest template score of a candidate pixel (an addition to the paper).
    merge_gap_px : int
        Step 4 iii: gap between groups bridged when looking for groups to merge.
    refine : bool
        Sub-pixel refinement of the endpoints.
    min_r2, min_length_px, min_length_fraction, max_length_fraction, length_slack_px : float
        Plausibility checks before a marker is reported: line fit, and a projected
        length between ``min_length_fraction`` and ``max_length_fraction`` times the
        marker's planned projection at this angle (at least ``min_length_px``, at most
        the longest possible projection plus ``length_slack_px``). The defaults allow
        rotations of about 25 deg for markers inclined like the two-marker reference.
    min_confidence, confident_group_px : float, int
        A marker whose confidence (template score times ``min(1, CNR/10)``) is lower than
        ``min_confidence`` is not reported unless its group has at least
        ``confident_group_px`` pixels (with the profile refinement, noise alone can give a
        plateau, but from a small group; touching markers have a low CNR but large groups).
    max_pair_mismatch_mm : float
        Step 6: largest change (mm at the isocentre) of the vector between the two
        markers' centres from its planned projection; beyond it the pair is inconsistent.
    tophat_px : int
        Disc of the white top-hat that makes the ridge image of steps 2-3 (0: steps 2-3
        on the smoothed attenuation image itself, as in the paper).
    tophat_laplacian : bool
        Whether step 2 takes the Laplacian of the ridge image (else of the attenuation
        image; step 3 always matches the ridge image when ``tophat_px > 0``).
    refine_smoothing_px : float
        Gaussian smoothing of the attenuation image sampled by the sub-pixel refinement.
    joint_refinement_px : float
        When the two found markers come within this distance (px), each is refined again
        with a model of the other subtracted (0: never).
    max_rotation_deg : float
        Largest rotation of a marker from its planned orientation that the length checks
        allow for (:func:`length_range`; 0: the fractions of the planned length only).
    raw_fit : bool
        Final ends from the model fitted to the raw attenuation image (:mod:`.rawfit`;
        both markers at once where they come within ``joint_refinement_px``).
    raw_fit_reach_px, raw_fit_degree, raw_fit_weighted : float, int, bool
        That fit's window (pixels within this distance of the segments), the degree of its
        polynomial background, and whether pixels carry Poisson weights.
    raw_fit_iterations, raw_fit_solver : int, str
        Its largest number of model evaluations where the second pass refines its ends
        (:mod:`.tracking`, which reads the default settings' value, not a caller's) and its
        solver (``"normal"`` or ``"scipy"``, :func:`~.rawfit.refine_raw`).
    raw_fit_first_iterations : int
        The same number in the first pass (20; :data:`PLACEMENT_SETTINGS` use 60: 20 stopped
        the fit short of convergence on about a third of the quarter-dose markers, whose ends
        were then the profile's).
    raw_fit_scan_px, raw_fit_blur_px, raw_fit_bend : float, float, bool
        That fit's scan of each lone marker's ends along its axis before it starts (within
        this many px; 0: none), its blur held at this value (0: fitted) and whether it
        fits a bend (:func:`~.rawfit.refine_raw`; seventh round).
    raw_fit_scan_max_cnr : float
        The scan only for markers whose profile CNR is below this (inf: all; 8 gave the
        tuning scenes' and the separate simulation's ends of inf, at less cost: a marker
        that bright is placed by the profile to well within the scan's grid).
    line_search_min_z : float
        Where steps 4-5 leave a marker missing, it is looked for by a matched filter of a
        bar of its planned projected length (:func:`~.filters.line_responses`, directions
        allowed by ``max_rotation_deg``), near where the other marker and the planned
        layout put it (else in its ROI circle); the best response is taken when it stands
        this many robust standard deviations above the search window's (0: never). Only
        where the ends are refined (``refine`` and ``profile_ends`` both on).
    line_search_alone_min_z : float
        The same where neither marker was found, so that the search covers the whole ROI
        circle (more positions, more chance of a line of the anatomy standing out).
    line_search_step_deg : float
        Angle step of that search.
    line_search_min_cnr : float
        Smallest contrast-to-noise ratio of the profile refinement's plateau
        (:func:`~.endpoints.refine_endpoints_profile`) for a marker found by that search
        (0: no such check; docs/identification.md, sixth round, gives what 3 and 4 do).
    line_search_max_blur_px, line_search_min_amplitude : float
        The test that a line found by that search is a marker (seventh round): the
        raw-image fit of it (:func:`~.rawfit.refine_raw`) must be accepted with a blur (the
        bar's width) of at most ``line_search_max_blur_px`` and an amplitude (the bar's
        contrast in ``-log I``) of at least ``line_search_min_amplitude`` (0: off; either
        one on asks for the accepted fit).
    """

    motion_range_mm: float = 30.0
    marker_length_mm: float | None = None
    smoothing_px: float = 1.5
    template_px: int = 17
    n_orientations: int = 8
    merge_max_px: int = 60
    merge_min_r2: float = 0.6
    min_groups: int = 2
    max_groups: int = 5
    min_group_px: int = 5
    min_score: float = 0.4
    merge_gap_px: int = 1
    refine: bool = True
    profile_ends: bool = True
    min_r2: float = 0.6
    min_length_px: float = 4.0
    min_length_fraction: float = 0.45
    max_length_fraction: float = 1.35
    length_slack_px: float = 6.0
    max_pair_mismatch_mm: float = 8.0
    min_confidence: float = 0.15
    tophat_px: int = 7
    refine_smoothing_px: float = 0.7
    joint_refinement_px: float = 6.0
    confident_group_px: int = 15
    tophat_laplacian: bool = True
    max_rotation_deg: float = 30.0
    raw_fit: bool = True
    raw_fit_reach_px: float = 6.0
    raw_fit_degree: int = 2
    raw_fit_weighted: bool = True
    raw_fit_iterations: int = 20
    raw_fit_first_iterations: int = 20
    raw_fit_solver: str = "normal"
    raw_fit_scan_px: float = 0.0
    raw_fit_scan_max_cnr: float = 8.0
    raw_fit_blur_px: float = 0.0
    raw_fit_bend: bool = True
    line_search_min_z: float = 4.0
    line_search_alone_min_z: float = 6.0
    line_search_step_deg: float = 5.0
    line_search_min_cnr: float = 0.0
    line_search_max_blur_px: float = 0.0
    line_search_min_amplitude: float = 0.0

    def __post_init__(self) -> None:
        if self.template_px < 5 or self.template_px % 2 == 0:
            raise InputError(f"template_px must be odd and >= 5, got {self.template_px}")
        if self.motion_range_mm < 0:
            raise InputError(f"motion_range_mm must be >= 0, got {self.motion_range_mm}")
        if not 1 <= self.min_groups <= self.max_groups:
            raise InputError(f"need 1 <= min_groups <= max_groups, got {self.min_groups}, {self.max_groups}")
        for name in ("line_search_min_z", "line_search_alone_min_z", "line_search_min_cnr", "raw_fit_scan_px",
                     "raw_fit_blur_px", "line_search_max_blur_px", "line_search_min_amplitude"):  # fmt: skip
            if not getattr(self, name) >= 0:
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("raw_fit_iterations", "raw_fit_first_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"{name} must be a whole number >= 1, got {value!r}")
        for name in ("raw_fit_scan_px", "raw_fit_blur_px"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"{name} must be finite, got {getattr(self, name)}")
        if not self.raw_fit_scan_max_cnr > 0:
            raise InputError(
                f"raw_fit_scan_max_cnr must be > 0 (inf: scan every marker), got {self.raw_fit_scan_max_cnr}"
            )
        if not 0 < self.line_search_step_deg <= 45:
            raise InputError(f"line_search_step_deg must be in (0, 45], got {self.line_search_step_deg}")


#: The seventh round's placement settings (docs/identification.md, "Seventh round: placing the
#: ends"): a better first pass alone on the tuning scenes, but through the second pass (whose
#: confidence was fitted on the sixth round's first-pass ends) more unflagged gross ends and a
#: worse end-to-end error there, so not the default ("The seventh round on the merged code").
PLACEMENT_SETTINGS: dict[str, Any] = {"raw_fit_first_iterations": 60, "raw_fit_scan_px": 4.0,
                                      "line_search_max_blur_px": 1.4, "line_search_min_amplitude": 0.05}  # fmt: skip


def placement_detector(**changes: Any) -> DetectorSettings:
    """The first pass with the seventh round's placement (:data:`PLACEMENT_SETTINGS`: the
    raw-image fit run to 60 evaluations, the scan of a lone marker's ends along its axis, the
    marker test of the lines the line search finds); ``changes`` as further fields."""
    return DetectorSettings(**(PLACEMENT_SETTINGS | changes))


def sixth_round_detector(**changes: Any) -> DetectorSettings:
    """The first pass as it was before the seventh round (20 evaluations of the raw-image fit,
    no scan of the ends along the axis, no marker test of the lines the line search finds):
    today's default, kept by this name; ``changes`` as further fields."""
    return DetectorSettings(**changes)


@dataclass(frozen=True)
class FrameDetection:
    """The endpoints found in one projection.

    Attributes
    ----------
    pixels : ndarray, shape (2m, 2)
        ``(col, row)`` per reference point, NaN where its marker was not found.
    confidence : ndarray, shape (2m,)
        In [0, 1], NaN where not found.
    found : ndarray of bool, shape (m,)
    threshold : float
        Final Laplacian threshold of step 4.
    n_groups : int
        Groups counted at that threshold.
    seconds : float
    diagnostics : dict
        With ``keep_diagnostics``: the ROI, Laplacian, score, orientation and group
        images (box coordinates) and the box origin, for the Fig. 3 panels.
    sd_px : ndarray, shape (2m, 2), or None
        Standard deviations ``(col, row)`` of the ends (second pass), NaN where not found.
    """

    pixels: FloatArray
    confidence: FloatArray
    found: NDArray[np.bool_]
    threshold: float
    n_groups: int
    seconds: float
    diagnostics: dict[str, Any] = field(default_factory=dict)
    sd_px: FloatArray | None = None


def identify_endpoints(
    image: ArrayLike,
    geometry: Geometry,
    reference_mm: ArrayLike,
    phi_deg: float,
    settings: DetectorSettings | None = None,
    *,
    pixel_shift: ArrayLike | None = None,
    keep_diagnostics: bool = False,
) -> FrameDetection:
    """Find the marker endpoints in one projection (steps 1-6).

    Parameters
    ----------
    image : array_like, shape (rows, columns)
        Detector intensities, markers dark (invert ``bright`` images before).
    geometry : Geometry
    reference_mm : array_like, shape (4, 3)
        Planned endpoints of two linear markers (points 0, 1 = marker A; 2, 3 = marker B).
    phi_deg : float
        kV source angle of the projection.
    pixel_shift : array_like, shape (2,), optional
        ``(col, row)`` offset of this image's projections from the geometry's (a per-image
        piercing point); the returned pixels are in the image's own coordinates.

    Returns
    -------
    FrameDetection
    """
    start = time.perf_counter()
    settings = settings or DetectorSettings()
    img = np.asarray(image)
    x = np.asarray(reference_mm, dtype=float)
    if x.shape != (4, 3):
        raise InputError(f"identification needs two linear markers (4 reference points), got shape {x.shape}")
    if img.shape != (geometry.rows, geometry.columns):
        raise InputError(
            f"image of {img.shape[1]} x {img.shape[0]} pixels, geometry says {geometry.columns} x {geometry.rows}"
        )
    ends = x.reshape(2, 2, 3)
    length_mm = float(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1).max())
    l_mm = settings.marker_length_mm if settings.marker_length_mm is not None else length_mm
    radius = roi_radius_px(geometry, l_mm, settings.motion_range_mm)
    shift = None if pixel_shift is None else np.asarray(pixel_shift, dtype=float)
    # Step 1: ROI.
    roi = marker_roi(geometry, x, phi_deg, radius, pad_px=settings.template_px // 2 + 2, pixel_shift=shift)
    h, w = roi.shape
    n_points = 4
    empty = FrameDetection(np.full((n_points, 2), np.nan), np.full(n_points, np.nan), np.zeros(2, bool), np.nan, 0, 0.0)
    if h < settings.template_px or w < settings.template_px:
        return _finish(empty, start)
    box = img[roi.row0 : roi.row0 + h, roi.col0 : roi.col0 + w]
    raw = attenuation_image(box, 0.0)
    attenuation = smooth_image(raw, settings.smoothing_px)
    fine = smooth_image(raw, settings.refine_smoothing_px) if settings.refine else attenuation
    ridges = ridge_image(attenuation, settings.tophat_px)
    # Step 2: Laplacian, masked by the ROI.
    lap = laplacian(ridges if settings.tophat_laplacian else attenuation)
    # Step 3: oriented templates.
    templates = bar_templates(settings.template_px, settings.n_orientations)
    score, orientation = match_orientations(ridges, templates)
    inner = np.zeros_like(roi.mask)
    half = settings.template_px // 2
    inner[half : h - half, half : w - half] = True
    mask = roi.mask & inner
    # Step 4: groups, threshold moved until 2-5 remain.
    groups = find_groups(
        lap, orientation, mask,
        n_orientations=settings.n_orientations, merge_max_px=settings.merge_max_px,
        merge_min_r2=settings.merge_min_r2, min_group_px=settings.min_group_px,
        min_groups=settings.min_groups, max_groups=settings.max_groups,
        score=score, min_score=settings.min_score, merge_gap_px=settings.merge_gap_px,
    )  # fmt: skip
    # Step 5: the two largest groups, their farthest-apart pixels (and refinement).
    largest = np.argsort(-groups.sizes, kind="stable")[: max(settings.max_groups, 2)]
    max_length_px = length_mm * geometry.sid_mm / (geometry.sad_mm - 2 * length_mm) / geometry.pixel_mm
    origin = np.array([roi.col0, roi.row0], dtype=float)
    planned_px = np.linalg.norm(roi.endpoints_px[:, 1] - roi.endpoints_px[:, 0], axis=1)
    shortest_px = settings.min_length_px
    full_px = length_mm * geometry.sid_mm / geometry.sad_mm / geometry.pixel_mm
    fits: list[MarkerFit] = []
    profile_args: dict[int, tuple[Any, ...]] = {}
    members = _group_members(groups.labels)
    for g in largest.tolist():
        if len(fits) == 2:
            break
        if groups.sizes[g] < settings.min_group_px or groups.r2[g] < settings.min_r2:
            continue
        rows, cols = members(g + 1)
        coarse = coarse_endpoints(cols, rows)
        refined_ok = False
        cnr = np.nan
        ends_box = coarse
        if settings.refine:
            extension = max(max_length_px - float(np.linalg.norm(coarse[1] - coarse[0])), 0.0) + 4.0
            if settings.profile_ends:
                j_near = int(np.argmin(np.linalg.norm(roi.centres_px - (coarse.mean(axis=0) + origin), axis=1)))
                lo, hi = length_range(planned_px[j_near], full_px, max_length_px, settings)
                profile_args[g + 1] = (cols, rows, coarse, extension, lo, hi)
                ends_box, cnr, refined_ok = refine_endpoints_profile(
                    fine, lap, cols, rows, coarse, extension_px=extension, min_length_px=lo, max_length_px=hi
                )
            else:
                ends_box, cnr, refined_ok = refine_endpoints(
                    attenuation, lap, cols, rows, coarse, extension_px=extension
                )
        if not np.isfinite(cnr):
            _, cnr, _ = refine_endpoints(attenuation, lap, cols, rows, coarse)
        length = float(np.linalg.norm(ends_box[1] - ends_box[0]))
        if not shortest_px <= length <= max_length_px + settings.length_slack_px:
            continue
        centre = ends_box.mean(axis=0) + origin
        near = np.linalg.norm(roi.centres_px - centre, axis=1)
        if near.min() > radius:
            continue
        j = int(np.argmin(near))  # the length check against the nearer marker's planned projection
        lo_j, hi_j = length_range(planned_px[j], full_px, max_length_px, settings)
        if not lo_j <= length <= hi_j:
            continue
        candidate = MarkerFit(
            endpoints_px=ends_box + origin, coarse_px=coarse + origin, group_id=g + 1,
            size_px=int(groups.sizes[g]), r2=float(groups.r2[g]),
            score=float(np.mean(score[rows, cols])), cnr=float(cnr), refined=refined_ok,
        )  # fmt: skip
        if candidate.confidence < settings.min_confidence and candidate.size_px < settings.confident_group_px:
            continue
        if any(_same_marker(candidate.endpoints_px, f.endpoints_px) for f in fits):
            continue  # a fragment of a marker already found (the refinement grew it)
        fits.append(candidate)
    mismatch_px = settings.max_pair_mismatch_mm * geometry.sid_mm / geometry.sad_mm / geometry.pixel_mm
    if settings.line_search_min_z > 0 and settings.refine and settings.profile_ends:
        search = _LineSearch(ridges, fine, lap, score, mask, roi, origin, radius, mismatch_px,
                             (planned_px, full_px, max_length_px), settings, raw, box)  # fmt: skip
        fits = search.complete(fits, profile_args)
    if len(fits) == 2 and settings.joint_refinement_px > 0 and all(f.group_id in profile_args for f in fits):
        fits = _refine_touching(fits, fine, lap, origin, profile_args, settings.joint_refinement_px)
    if settings.raw_fit and settings.refine and fits:
        fits = _refine_raw(fits, raw, box, origin, settings, profile_args)
    # Step 6: correspondence.
    assigned = assign_markers(fits, roi.centres_px, mismatch_px)
    pixels = np.full((n_points, 2), np.nan)
    confidence = np.full(n_points, np.nan)
    found = np.zeros(2, dtype=bool)
    v_sign = 1.0 if geometry.flip_v else -1.0
    for j, fit in enumerate(assigned):
        if fit is None:
            continue
        pixels[2 * j : 2 * j + 2] = order_ends(fit.endpoints_px, roi.endpoints_px[j], v_sign)
        confidence[2 * j : 2 * j + 2] = fit.confidence
        found[j] = True
    diagnostics: dict[str, Any] = {}
    if keep_diagnostics:
        diagnostics = {
            "origin": (roi.row0, roi.col0), "roi": box, "mask": roi.mask, "laplacian": lap * roi.mask,
            "score": score, "orientation": orientation, "labels": groups.labels,
            "selected": [f.group_id for f in fits], "fits": assigned, "centres_px": roi.centres_px,
            "radius_px": radius,
        }  # fmt: skip
    result = FrameDetection(pixels, confidence, found, groups.threshold, groups.counted, 0.0, diagnostics)
    return _finish(result, start)


def _group_members(labels: NDArray[np.integer]) -> Callable[[int], tuple[NDArray[np.intp], NDArray[np.intp]]]:
    """``members(label) -> (rows, cols)``: the pixels of one group of the label image, as
    ``np.nonzero(labels == label)`` gives them (row-major), from one pass over the image for
    all the groups asked for."""
    flat = np.flatnonzero(labels)
    by_label = flat[np.argsort(labels.ravel()[flat], kind="stable")]
    bounds = np.searchsorted(labels.ravel()[by_label], np.arange(int(labels.max(initial=0)) + 2))

    def members(label: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        pixels = by_label[bounds[label] : bounds[label + 1]] if 0 < label < bounds.size - 1 else by_label[:0]
        rows, cols = np.divmod(pixels, labels.shape[1])
        return rows, cols

    return members


def length_range(
    planned_px: float, full_px: float, max_length_px: float, settings: DetectorSettings
) -> tuple[float, float]:
    """Plausible projected length (px) of a marker whose planned projection is ``planned_px``
    long (``full_px`` its length seen side-on): ``min_length_fraction`` to
    ``max_length_fraction`` of the planned length (``+2`` px), widened to what a rotation of
    up to ``max_rotation_deg`` can make of it (``full sin(alpha -+ theta)``, ``alpha`` the
    planned angle to the ray, within 2 px), and within ``[min_length_px, max_length_px +
    length_slack_px]``. Without the widening a marker planned nearly end-on and turned by
    the motion was rejected as too long."""
    lo = settings.min_length_fraction * planned_px
    hi = settings.max_length_fraction * planned_px + 2.0
    if settings.max_rotation_deg > 0 and full_px > 0:
        alpha = float(np.arcsin(np.clip(planned_px / full_px, 0.0, 1.0)))
        theta = np.radians(settings.max_rotation_deg)
        lo = min(lo, full_px * float(np.sin(max(alpha - theta, 0.0))) - 2.0)
        hi = max(hi, full_px * float(np.sin(min(alpha + theta, np.pi / 2))) + 2.0)
    return max(settings.min_length_px, lo), min(max_length_px + settings.length_slack_px, hi)


def _refine_touching(
    fits: list[MarkerFit],
    fine: NDArray[np.float32],
    lap: NDArray[np.float32],
    origin: FloatArray,
    profile_args: dict[int, tuple[Any, ...]],
    reach_px: float,
    rounds: int = 2,
) -> list[MarkerFit]:
    """Markers that touch or cross in projection, refined each on the image with a model of
    the other subtracted (:func:`~.endpoints.subtract_marker`), ``rounds`` times in turn.

    Only done when the two found segments come within ``reach_px`` of each other: there,
    the profile along one marker runs on into the other, and its end is misplaced.
    """
    ends = [f.endpoints_px - origin for f in fits]
    if float(segment_distance_px(ends[0], ends[1])) > reach_px:
        return fits
    refined = list(fits)
    for _ in range(rounds):
        for j in (0, 1):
            other = ends[1 - j]
            cols, rows, coarse, extension, lo, hi = profile_args[fits[j].group_id]
            clean = subtract_marker(fine, other)
            new_ends, cnr, ok = refine_endpoints_profile(
                clean, lap, cols, rows, coarse, extension_px=extension, min_length_px=lo, max_length_px=hi
            )
            if ok:
                ends[j] = new_ends
                refined[j] = replace(refined[j], endpoints_px=new_ends + origin, cnr=float(cnr))
    return refined


def _refine_raw(
    fits: list[MarkerFit],
    raw: NDArray[np.float32],
    box: NDArray[Any],
    origin: FloatArray,
    settings: DetectorSettings,
    profile_args: dict[int, tuple[Any, ...]],
) -> list[MarkerFit]:
    """The found markers' ends from the raw-image model (:func:`~.rawfit.refine_markers`):
    the two together where they come within ``joint_refinement_px``, else each alone. Where
    the fit is not accepted the ends are kept and the marker is marked ``refined=False``."""
    from .rawfit import refine_markers

    ends = np.stack([f.endpoints_px - origin for f in fits])
    intensity = box if settings.raw_fit_weighted else None
    lengths = np.array([profile_args[f.group_id][4:6] if f.group_id in profile_args else (0.0, np.inf) for f in fits])
    options = first_pass_raw_fit_options(settings)
    options["scan_px"] = np.array([options["scan_px"] if f.cnr < settings.raw_fit_scan_max_cnr else 0.0 for f in fits])
    new, _, ok = refine_markers(raw, intensity, ends, together_px=settings.joint_refinement_px,
                                length_range_px=lengths, **options)  # fmt: skip
    return [
        replace(f, endpoints_px=new[j] + origin) if ok[j] else replace(f, refined=False) for j, f in enumerate(fits)
    ]


def raw_fit_options(settings: DetectorSettings) -> dict[str, Any]:
    """The keyword options of :func:`~.rawfit.refine_raw` given by ``settings`` (the second
    pass's; the first pass's are :func:`first_pass_raw_fit_options`)."""
    return {"reach_px": settings.raw_fit_reach_px, "background_degree": settings.raw_fit_degree,
            "max_nfev": settings.raw_fit_iterations, "solver": settings.raw_fit_solver,
            "fit_bend": settings.raw_fit_bend,
            "fixed_blur_px": settings.raw_fit_blur_px if settings.raw_fit_blur_px > 0 else None}  # fmt: skip


def first_pass_raw_fit_options(settings: DetectorSettings) -> dict[str, Any]:
    """:func:`raw_fit_options` with the first pass's own: ``raw_fit_first_iterations``
    evaluations and the scan of a lone marker's ends (``raw_fit_scan_px``)."""
    own = {"max_nfev": settings.raw_fit_first_iterations, "scan_px": settings.raw_fit_scan_px}
    return raw_fit_options(settings) | own


#: How far the marker test's raw-image fit may move an end of a line found by the search (px).
MARKER_TEST_MAX_MOVE_PX = 5.0


@dataclass(frozen=True)
class _LineSearch:
    """The search for a marker that steps 4-5 left missing (``line_search_min_z``): the
    matched filter of a bar of its planned projected length, in the directions a rotation
    of up to ``max_rotation_deg`` allows, near where the other marker and the planned layout
    put it (within the pair check's ``mismatch_px``), else within its ROI circle. All
    positions in box coordinates except ``roi``'s and ``origin``."""

    ridges: NDArray[np.float32]
    fine: NDArray[np.float32]
    lap: NDArray[np.float32]
    score: NDArray[np.float32]
    mask: NDArray[np.bool_]
    roi: Any
    origin: FloatArray
    radius_px: float
    mismatch_px: float
    lengths: tuple[FloatArray, float, float]  # planned_px (2,), full_px, max_length_px
    settings: DetectorSettings
    raw: NDArray[np.float32] | None = None  # the unsmoothed attenuation and the intensities (the marker test)
    box: NDArray[Any] | None = None

    def complete(self, fits: list[MarkerFit], profile_args: dict[int, tuple[Any, ...]]) -> list[MarkerFit]:
        """``fits`` with a marker added for each one the correspondence would leave missing
        (the fits it would keep, plus those found here)."""
        assigned = assign_markers(fits, self.roi.centres_px, self.mismatch_px)
        if all(f is not None for f in assigned) or (len(fits) == 1 and assigned == [None, None]):
            return fits  # both there, or one marker that fits neither place clearly: left as it is
        kept = [f for f in assigned if f is not None]
        out = list(kept)
        for j in (0, 1):
            if assigned[j] is not None:
                continue
            other = assigned[1 - j]
            if other is not None:
                centre = other.centre_px + self.roi.centres_px[j] - self.roi.centres_px[1 - j]
                reach = self.mismatch_px
            else:
                centre, reach = self.roi.centres_px[j], self.radius_px
            min_z = self.settings.line_search_min_z if other is not None else self.settings.line_search_alone_min_z
            found = self._search(j, centre - self.origin, reach, profile_args, out, min_z)
            if found is not None and not self._marker_like(found):
                profile_args.pop(found.group_id, None)
                found = None
            if found is not None and not any(_same_marker(found.endpoints_px, f.endpoints_px) for f in out):
                out.append(found)
        return out if len(out) > len(kept) else fits  # nothing found: as the correspondence would have it

    def _marker_like(self, found: MarkerFit) -> bool:
        """The marker test of a line found (``line_search_max_blur_px``,
        ``line_search_min_amplitude``): its raw-image fit accepted, with a marker's width
        and contrast."""
        max_blur, min_amplitude = self.settings.line_search_max_blur_px, self.settings.line_search_min_amplitude
        if (max_blur <= 0 and min_amplitude <= 0) or self.raw is None:
            return True
        from .rawfit import refine_raw

        intensity = self.box if self.settings.raw_fit_weighted else None
        options = first_pass_raw_fit_options(self.settings) | {"max_move_px": MARKER_TEST_MAX_MOVE_PX}
        fit = refine_raw(self.raw, (found.endpoints_px - self.origin)[None], intensity=intensity, **options)
        blur, amplitude = float(fit.blur_px[0]), float(fit.amplitude[0])
        return fit.ok and (max_blur <= 0 or blur <= max_blur) and amplitude >= min_amplitude

    def _n_angles(self) -> int:
        return max(round(180.0 / self.settings.line_search_step_deg), 4)

    def _angles(self, j: int) -> tuple[int, ...]:
        """Angle steps (of ``n`` per 180 deg) within reach of marker j's planned direction."""
        planned_px, full_px, _ = self.lengths
        n = self._n_angles()
        d = self.roi.endpoints_px[j, 1] - self.roi.endpoints_px[j, 0]
        planned = float(np.degrees(np.arctan2(-d[1], d[0]))) % 180.0
        alpha = float(np.arcsin(np.clip(planned_px[j] / max(full_px, 1e-9), 0.0, 1.0)))
        theta = np.radians(self.settings.max_rotation_deg)
        if alpha <= theta + 1e-9:
            return tuple(range(n))
        spread = (
            float(np.degrees(np.arcsin(min(1.0, np.sin(theta) / np.sin(alpha))))) + self.settings.line_search_step_deg
        )
        steps = np.arange(n) * 180.0 / n
        off = np.abs((steps - planned + 90.0) % 180.0 - 90.0)
        return tuple(int(k) for k in np.flatnonzero(off <= spread))

    def _search(
        self,
        j: int,
        centre: FloatArray,
        reach: float,
        profile_args: dict[int, tuple[Any, ...]],
        found: list[MarkerFit],
        min_z: float,
    ) -> MarkerFit | None:
        length = int(np.clip(round(0.7 * self.lengths[0][j]), 9, 25))
        h, w = self.ridges.shape
        pad = reach + length // 2 + 6
        r0, r1 = max(int(centre[1] - pad), 0), min(int(centre[1] + pad) + 1, h)
        c0, c1 = max(int(centre[0] - pad), 0), min(int(centre[0] + pad) + 1, w)
        if r1 - r0 < length or c1 - c0 < length:
            return None
        steps = self._angles(j)
        n = self._n_angles()
        yy, xx = np.mgrid[r0:r1, c0:c1]
        window = self.ridges[r0:r1, c0:c1].copy()
        for f in found:  # the markers already found are blanked, so the search cannot return to them
            window[_point_segment_px(xx, yy, f.endpoints_px - self.origin) <= 2.5] = 0.0
        disc = ((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= reach * reach) & self.mask[r0:r1, c0:c1]
        if disc.sum() < 20:
            return None
        resp = line_responses(window, length, steps, n)
        values = resp[:, disc]
        # the window's level and robust sd from every 4th position (as good, 4 times cheaper)
        sample = values[:, ::4].ravel()
        mid = float(np.median(sample))
        sd = 1.4826 * float(np.median(np.abs(sample - mid))) + 1e-12
        k, i = np.unravel_index(int(np.argmax(values)), values.shape)
        if (values[k, i] - mid) / sd < min_z:
            return None
        peak = np.array([xx[disc][i], yy[disc][i]], dtype=float)
        theta = np.pi * steps[k] / n
        axis = np.array([np.cos(theta), -np.sin(theta)])
        coarse = np.stack([peak - 0.5 * length * axis, peak + 0.5 * length * axis])
        return self._fit(j, coarse, profile_args)

    def _fit(self, j: int, coarse: FloatArray, profile_args: dict[int, tuple[Any, ...]]) -> MarkerFit | None:
        """The profile refinement of the segment ``coarse`` (box coordinates) and the checks
        of steps 5-6 on its result."""
        planned_px, full_px, max_length_px = self.lengths
        h, w = self.ridges.shape
        n_px = int(np.ceil(np.linalg.norm(coarse[1] - coarse[0]))) + 1
        pts = np.rint(coarse[0] + np.linspace(0.0, 1.0, n_px)[:, None] * (coarse[1] - coarse[0])).astype(np.int64)
        pts = np.unique(np.clip(pts, 0, [w - 1, h - 1]), axis=0)
        cols, rows = pts[:, 0], pts[:, 1]
        lo, hi = length_range(planned_px[j], full_px, max_length_px, self.settings)
        extension = max(max_length_px - float(np.linalg.norm(coarse[1] - coarse[0])), 0.0) + 4.0
        ends, cnr, ok = refine_endpoints_profile(
            self.fine, self.lap, cols, rows, coarse, extension_px=extension, min_length_px=lo, max_length_px=hi
        )
        found_length = float(np.linalg.norm(ends[1] - ends[0]))
        centre = ends.mean(axis=0) + self.origin
        if not ok or cnr < self.settings.line_search_min_cnr or not lo <= found_length <= hi:
            return None
        if np.linalg.norm(centre - self.roi.centres_px[j]) > self.radius_px:
            return None
        group_id = -(j + 1)  # not a group of step 4
        profile_args[group_id] = (cols, rows, coarse, extension, lo, hi)
        return MarkerFit(
            endpoints_px=ends + self.origin, coarse_px=coarse + self.origin, group_id=group_id,
            size_px=int(cols.size), r2=1.0, score=float(np.mean(self.score[rows, cols])), cnr=float(cnr), refined=True,
        )  # fmt: skip


def _same_marker(a_px: FloatArray, b_px: FloatArray, tolerance_px: float = 3.0) -> bool:
    """Whether two found segments, shape (2, 2), are the same marker (ends within tolerance)."""
    straight = np.linalg.norm(a_px - b_px, axis=1).max()
    swapped = np.linalg.norm(a_px - b_px[::-1], axis=1).max()
    return bool(min(straight, swapped) <= tolerance_px)


def _finish(result: FrameDetection, start: float) -> FrameDetection:
    object.__setattr__(result, "seconds", time.perf_counter() - start)
    return result


@dataclass(frozen=True)
class DetectionRun:
    """Identification over a folder of projections.

    Attributes
    ----------
    frame, time_s, gantry_deg, kv_source_deg : ndarray, shape (N,)
        The frames that were read (``kv_source_deg`` NaN where not given directly).
    detections : list of FrameDetection, length N
    failures : list of (str, str)
        ``(file, message)`` of the frames that could not be read or checked.
    first_pass, predicted : ndarray, shape (N, 4, 2), or None
        With the second pass: the first pass's pixels and the endpoints predicted from
        its reconstruction (the detections are then the second pass's).
    """

    frame: NDArray[np.int64]
    time_s: FloatArray
    gantry_deg: FloatArray
    kv_source_deg: FloatArray
    detections: list[FrameDetection]
    failures: list[tuple[str, str]]
    first_pass: FloatArray | None = None
    predicted: FloatArray | None = None

    @property
    def pixels(self) -> FloatArray:
        """``(col, row)`` in the geometry's coordinates, shape (N, 4, 2), NaN where missing."""
        return np.stack([d.pixels for d in self.detections]) if self.detections else np.zeros((0, 4, 2))

    @property
    def confidence(self) -> FloatArray:
        return np.stack([d.confidence for d in self.detections]) if self.detections else np.zeros((0, 4))


def detect_images(
    folder: str | Path,
    geometry: Geometry,
    reference_mm: ArrayLike,
    settings: DetectorSettings | None = None,
    *,
    figures_dir: str | Path | None = None,
    figure_frames: Sequence[int] | None = None,
    progress: Callable[[int, int], None] | None = None,
    second_pass: bool = False,
    second_settings: Any = None,
) -> DetectionRun:
    """Identify the endpoints in every projection of an image folder.

    Frames whose file cannot be read, or disagrees with the geometry, are listed in
    ``failures`` and skipped; the others go on. Pixels are returned in the geometry's
    coordinates: when a DICOM image's XRayImageReceptorTranslation puts its piercing
    point elsewhere than the geometry's flexmap, the difference is removed, so that
    ``pm3opt reconstruct`` with the same geometry back-projects the right rays.

    With ``figures_dir``, the Fig. 3 panels of ``figure_frames`` (default: the first
    frame) are written there as ``identification_frame_NNNNN.png``.

    With ``second_pass``, the tracking-aided second pass (:mod:`.tracking`) follows: the
    first pass is reconstructed, each frame's endpoints predicted, and every frame
    identified again around its prediction (:func:`~.tracking.second_pass`), with
    ``second_settings`` (a :class:`~.tracking.ReidentifySettings`; default: its defaults).
    """
    from .readers import read_image_folder

    frames, failures = read_image_folder(folder, geometry)
    x = np.asarray(reference_mm, dtype=float)
    kept, detections = [], []
    if figure_frames is None:  # with a figures folder: the first frame
        wanted = {frames[0].frame} if (figures_dir is not None and frames) else set()
    else:
        wanted = {int(f) for f in figure_frames}
    for index, item in enumerate(frames):
        if progress is not None:
            progress(index, len(frames))
        try:
            image = item.load()
        except InputError as exc:
            failures.append((str(item.file), str(exc)))
            continue
        phi = item.phi_deg(geometry)
        shift = item.pixel_shift(geometry)
        det = identify_endpoints(
            image, geometry, x, phi, settings, pixel_shift=shift, keep_diagnostics=item.frame in wanted
        )
        if figures_dir is not None and item.frame in wanted:
            from .figures import plot_identification

            plot_identification(
                Path(figures_dir) / f"identification_frame_{item.frame:05d}.png", det, title=f"frame {item.frame}"
            )
        if shift is not None:
            object.__setattr__(det, "pixels", det.pixels - shift)
        kept.append(item)
        detections.append(det)
    run = DetectionRun(
        frame=np.array([f.frame for f in kept], dtype=np.int64),
        time_s=np.array([f.time_s for f in kept], dtype=float),
        gantry_deg=np.array([f.gantry_deg for f in kept], dtype=float),
        kv_source_deg=np.array([f.kv_source_deg for f in kept], dtype=float),
        detections=detections,
        failures=failures,
    )
    if second_pass:
        from .tracking import second_pass as run_second_pass

        return run_second_pass(run, [item.load for item in kept], geometry, x,
                               shifts=[item.pixel_shift(geometry) for item in kept],
                               settings=second_settings)  # fmt: skip
    return run


def write_detections(path: str | Path, run: DetectionRun) -> int:
    """Write ``detections.csv`` (contract columns plus ``kv_source_deg`` when any frame
    gives it, ``confidence``, and ``col_sd_px, row_sd_px`` after the second pass); a
    frame with no marker found keeps one row with empty pixel fields. Returns the number of endpoint rows written."""
    from ..io import DETECTIONS_COLUMNS, write_csv

    with_kv = bool(np.isfinite(run.kv_source_deg).any())
    with_sd = any(d.sd_px is not None for d in run.detections)
    columns = (*DETECTIONS_COLUMNS, *(("kv_source_deg",) if with_kv else ()), "confidence",
               *(("col_sd_px", "row_sd_px") if with_sd else ()))  # fmt: skip
    rows: list[tuple[Any, ...]] = []
    n = 0
    for k, det in enumerate(run.detections):
        kv = (run.kv_source_deg[k],) if with_kv else ()
        found = False
        for i in range(det.pixels.shape[0]):
            if np.all(np.isfinite(det.pixels[i])):
                found = True
                n += 1
                sd = () if not with_sd else _sd_fields(det, i)
                rows.append((int(run.frame[k]), run.time_s[k], run.gantry_deg[k], i, *det.pixels[i], *kv,
                             round(float(det.confidence[i]), 6), *sd))  # fmt: skip
        if not found:
            empty = (None, None) if with_sd else ()
            rows.append((int(run.frame[k]), run.time_s[k], run.gantry_deg[k], "", None, None, *kv, None, *empty))
    write_csv(path, columns, rows)
    return n


def _sd_fields(det: FrameDetection, i: int) -> tuple[float | None, float | None]:
    """``col_sd_px, row_sd_px`` of point ``i`` (None where unknown)."""
    if det.sd_px is None or not np.all(np.isfinite(det.sd_px[i])):
        return None, None
    return round(float(det.sd_px[i, 0]), 6), round(float(det.sd_px[i, 1]), 6)
