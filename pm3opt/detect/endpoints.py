"""Steps 5 and 6: final marker groups, their endpoints, sub-pixel refinement and the
correspondence to the reference endpoints.

Step 5 keeps the two largest groups (step 4) and takes, in each, the two pixels farthest
apart (exactly, over the group's convex hull) as the coarse endpoints. A group that fails
the plausibility checks of :mod:`.pipeline`, or that the refinement shows to be a
fragment of a marker already found (both ends within 3 px), gives way to the next
largest group.

Sub-pixel refinement by an axis profile (an addition to the paper, the default,
:func:`refine_endpoints_profile`): from the group's Laplacian-weighted line, a strip of
the attenuation image (every 0.25 px along, -3..3 px across, minus the median at +-4-6
px) gives per sample the ridge's sub-pixel offset across the axis; a robust (linear, or
quadratic for groups longer than 15 px) fit of these offsets is the marker's centre
curve. Along it, the smoothed profile is split by least squares into background, plateau
and background; the plateau must lie above both, contain the group's centre and have a
length within the plausible range of the forward-projected planned marker (the length
prior). The centre curve is refitted over the plateau and the plateau found again; each
end is then refined by the blurred-step fit below (within +-1.5 px), and placed across
the axis on the centre curve.

The profile refinement samples the attenuation image smoothed by
``DetectorSettings.refine_smoothing_px`` (0.7 px), less than steps 2-4 (1.5 px), so that
the ends stay sharp. When the two markers touch or cross in projection,
:func:`subtract_marker` removes a model of one from the image before the other is refined
again (``DetectorSettings.joint_refinement_px``).

The earlier refinement (:func:`refine_endpoints`, ``DetectorSettings(profile_ends=False)``): the marker's axis is the
total-least-squares line through the group's pixels, weighted by the Laplacian. Along it,
the ridge profile ``p(t)`` of the attenuation image (its largest value within +-2 px across
the axis, minus the larger of the values at +-5 px, so that a step edge along the axis
gives no ridge) is sampled every 0.25 px, from 12 px before one coarse
end to 12 px beyond the other. With ``p_0`` the median of ``p`` over the middle half of the
marker, each end is first placed where ``p`` falls below ``p_0 / 2`` for 2 px, walking out from
the coarse end (the group's pixels lie on the marker): for a flat-ended marker blurred by a symmetric point-spread
function, the half-height point is the end face. The end's position across the axis is
the ridge's centroid over the last 2-8 px inside that end (bent markers leave the line).

Step 6 assigns the two groups to markers A and B by the permutation that best matches
the vector between the group centres to the vector between the predicted centres (a
common shift of both markers, the bulk of the motion, cancels); when even the best
permutation misses by more than ``max_pair_mismatch_mm`` (magnified to the imager), one
of the groups is not a marker, and only a group near its own predicted centre is kept.
Within each marker,
the endpoint further along +v to the reference endpoint whose projection lies further
along +v, the paper's rule.

Confidence of an endpoint, in [0, 1]: the mean template score (step 3) of the group's
pixels times ``min(1, CNR / 10)``, where CNR is the ridge height ``p_0`` over the robust
standard deviation (1.4826 MAD) of ``p`` outside the marker.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

__all__ = [
    "MarkerFit",
    "assign_markers",
    "coarse_endpoints",
    "order_ends",
    "refine_endpoints",
    "refine_endpoints_profile",
    "refine_ends_local",
    "subtract_marker",
]

FloatArray = NDArray[np.float64]

#: Widths (px) of the blurred-step end model tried by the end fit: about the detector blur
#: (0.6-0.9 px) combined with the refinement smoothing (0.7 px).
EDGE_WIDTHS_PX = (0.9, 1.2)

#: The background beside the marker (median of the samples at 4-6 px each side) is
#: smoothed along the axis by a Gaussian of this (px) before it is subtracted: unsmoothed,
#: its noise adds to the profile's (0: unsmoothed, the second round's detector).
BACKGROUND_SMOOTHING_PX = 3.0


@dataclass(frozen=True)
class MarkerFit:
    """One marker found in a frame (image pixel coordinates, ``(col, row)``).

    Attributes
    ----------
    endpoints_px : ndarray, shape (2, 2)
        The two ends (unordered until step 6).
    coarse_px : ndarray, shape (2, 2)
        The farthest-apart pixels of the group (step 5).
    group_id : int
    size_px : int
    r2 : float
    score : float
        Mean template score of the group.
    cnr : float
        Ridge height over background noise along the axis.
    refined : bool
        Whether both ends were refined (else the coarse ends are kept).
    """

    endpoints_px: FloatArray
    coarse_px: FloatArray
    group_id: int
    size_px: int
    r2: float
    score: float
    cnr: float
    refined: bool

    @property
    def confidence(self) -> float:
        return float(np.clip(self.score, 0.0, 1.0) * min(1.0, self.cnr / 10.0))

    @property
    def centre_px(self) -> FloatArray:
        return self.endpoints_px.mean(axis=0)


def coarse_endpoints(cols: NDArray[np.int64], rows: NDArray[np.int64]) -> FloatArray:
    """The two pixels of a group farthest apart, shape (2, 2) ``(col, row)``."""
    import cv2

    pts = np.stack([cols, rows], axis=1).astype(np.float32)
    if len(pts) > 3:
        hull = cv2.convexHull(pts).reshape(-1, 2).astype(float)
    else:
        hull = pts.astype(float)
    d2 = np.sum((hull[:, None, :] - hull[None, :, :]) ** 2, axis=-1)
    i, j = np.unravel_index(int(np.argmax(d2)), d2.shape)
    return np.stack([hull[i], hull[j]])


def _sample(image: NDArray[np.float32], cols: FloatArray, rows: FloatArray) -> FloatArray:
    """Bilinear samples of ``image`` at sub-pixel positions (any shape), edge replicated."""
    import cv2

    map_x = np.ascontiguousarray(cols, dtype=np.float32).reshape(1, -1)
    map_y = np.ascontiguousarray(rows, dtype=np.float32).reshape(1, -1)
    out = cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(np.shape(cols)).astype(float)


def _group_axis(
    lap: NDArray[np.float32],
    cols: NDArray[np.int64],
    rows: NDArray[np.int64],
    coarse_px: FloatArray,
    extension_px: float,
    step_px: float,
) -> tuple[FloatArray, FloatArray, FloatArray, float, float, FloatArray]:
    """A group's axis: Laplacian-weighted centre, principal direction (pointing from the
    first coarse end to the second), its normal, the coarse ends' positions ``t0, t1`` along
    it and the sample positions ``t`` from ``t0 - extension_px`` to ``t1 + extension_px``."""
    weights = np.maximum(lap[rows, cols].astype(float), 1e-6)
    x, y = cols.astype(float), rows.astype(float)
    centre = np.array([np.sum(weights * x), np.sum(weights * y)]) / weights.sum()
    cov = _weighted_cov(np.stack([x, y]), weights) if len(x) > 2 else np.eye(2)
    _, vecs = np.linalg.eigh(cov)
    axis = vecs[:, 1]
    if np.dot(coarse_px[1] - coarse_px[0], axis) < 0:
        axis = -axis
    normal = np.array([-axis[1], axis[0]])
    t0 = float(np.dot(coarse_px[0] - centre, axis))
    t1 = float(np.dot(coarse_px[1] - centre, axis))
    t = np.arange(t0 - extension_px, t1 + extension_px + step_px / 2, step_px)
    return centre, axis, normal, t0, t1, t


def _weighted_cov(xy: FloatArray, weights: FloatArray) -> FloatArray:
    """``np.cov(xy, aweights=weights)`` (rows: variables), the same operations without its
    argument handling."""
    total = weights.sum()
    centred = xy - ((xy * weights).sum(axis=1) / total)[:, None]
    return (centred @ (centred * weights).T) * (1.0 / (total - (weights * weights).sum() / total))


def refine_endpoints(
    attenuation: NDArray[np.float32],
    lap: NDArray[np.float32],
    cols: NDArray[np.int64],
    rows: NDArray[np.int64],
    coarse_px: FloatArray,
    extension_px: float = 12.0,
    step_px: float = 0.25,
    min_gap_px: float = 2.0,
) -> tuple[FloatArray, float, bool]:
    """Sub-pixel ends of one marker (module notes), box coordinates ``(col, row)``.

    Returns
    -------
    endpoints : ndarray, shape (2, 2)
    cnr : float
    refined : bool
        False when a half-height crossing was not found (coarse ends are returned).
    """
    centre, axis, normal, t0, t1, t = _group_axis(lap, cols, rows, coarse_px, extension_px, step_px)
    across = np.arange(-2.0, 2.01, 0.5)
    base = centre[None, :] + t[:, None] * axis[None, :]  # (T, 2)
    pts = base[:, None, :] + across[None, :, None] * normal[None, None, :]  # (T, A, 2)
    ridge = _sample(attenuation, pts[..., 0], pts[..., 1])
    offsets = np.array([-6.0, -5.0, -4.0, 4.0, 5.0, 6.0])
    side = base[:, None, :] + offsets[None, :, None] * normal[None, None, :]
    background = _sample(attenuation, side[..., 0], side[..., 1]).mean(axis=1)
    # Matched filter across the axis: Gaussian weights of about the marker's blurred width.
    weights_across = np.exp(-0.5 * (across / 1.2) ** 2)
    profile = ridge @ (weights_across / weights_across.sum()) - background
    # Smoothing along the axis, Gaussian of 1 px (symmetric, so the half-height point of
    # a symmetric end stays where it is).
    sigma = 1.0 / step_px
    taps = np.arange(-3 * int(sigma), 3 * int(sigma) + 1)
    kernel = np.exp(-0.5 * (taps / sigma) ** 2)
    smooth = np.convolve(np.pad(profile, len(taps) // 2, mode="edge"), kernel / kernel.sum(), mode="valid")
    length = t1 - t0
    middle = (t >= t0 + 0.25 * length) & (t <= t1 - 0.25 * length)
    if not middle.any():
        middle = (t >= t0) & (t <= t1)
    plateau = float(np.median(smooth[middle])) if middle.any() else 0.0
    outside = (t < t0 - 3) | (t > t1 + 3)
    resid = smooth[outside] if outside.sum() >= 5 else smooth
    noise = 1.4826 * float(np.median(np.abs(resid - np.median(resid)))) + 1e-9
    cnr = plateau / noise
    if plateau <= 0:
        return coarse_px.copy(), cnr, False
    half = 0.5 * plateau
    mid_index = int(np.argmin(np.abs(t - 0.5 * (t0 + t1))))
    ends = []
    run = round(min_gap_px / step_px)
    below = smooth < half
    for direction in (-1, 1):
        # Walk out from the coarse end (the group's pixels are on the marker) to the first
        # run of min_gap_px below half height.
        t_coarse = t0 if direction < 0 else t1
        i = int(np.argmin(np.abs(t - (t_coarse - direction * 1.0))))
        if smooth[i] < half:
            i = mid_index
        while True:
            j = i + direction
            if not 0 <= j < len(t):
                return coarse_px.copy(), cnr, False
            if below[j]:
                stop = j + direction * run
                window = below[min(j, stop) : max(j, stop) + 1] if 0 <= stop < len(t) else below[j::direction]
                if window.all():
                    break
            i = j
        # Linear interpolation between sample i (>= half) and j (< half).
        f = (smooth[i] - half) / max(smooth[i] - smooth[j], 1e-12)
        t_walk = t[i] + direction * step_px * f
        ends.append(_fit_edge(t, profile, t_walk, direction))
    refined = []
    for direction, t_end in zip((-1, 1), ends):
        inward = (direction * (t_end - t) >= 2.0) & (direction * (t_end - t) <= 8.0)
        offset = 0.0
        if inward.any():
            r = ridge[inward] - background[inward, None]
            r = np.maximum(r - r.min(axis=1, keepdims=True), 0.0)
            total = r.sum()
            if total > 0:
                offset = float(np.sum(r * across[None, :]) / total)
        refined.append(centre + t_end * axis + offset * normal)
    return np.stack(refined), cnr, True


def _fit_edge(
    t: FloatArray, profile: FloatArray, t_start: float, direction: int, window_px: float = 6.0, search_px: float = 3.0
) -> float:
    """Least-squares end of a marker: the step ``b + A Phi(direction (t_e - t) / s)`` (Phi the
    normal CDF) fitted to the profile within ``window_px`` of ``t_start``, by a grid over
    ``t_e`` (+-``search_px``, 0.1 px steps) and the edge width ``s``
    (:data:`EDGE_WIDTHS_PX`), ``A`` and ``b`` in closed form; ``t_start`` is returned when
    the window is too short."""
    near = np.abs(t - t_start) <= window_px
    if near.sum() < 12:
        return t_start
    tt, pp = t[near], profile[near]
    t_e = t_start + np.arange(-search_px, search_px + 1e-4, 0.1)
    widths = np.array(EDGE_WIDTHS_PX)[:, None, None]
    # All widths at once: phi (W, E, S); closed-form A, b per candidate: regression of pp on [phi, 1].
    phi = ndtr(direction * (t_e[None, :, None] - tt[None, None, :]) / widths)
    n = tt.size
    sx, sy = phi.sum(axis=2), pp.sum()
    sxx, sxy = np.sum(phi * phi, axis=2), phi @ pp
    det = n * sxx - sx * sx
    amp = np.where(det > 1e-12, (n * sxy - sx * sy) / np.maximum(det, 1e-12), 0.0)
    off = (sy - amp * sx) / n
    cost = np.sum((pp - off[:, :, None] - amp[:, :, None] * phi) ** 2, axis=2)
    cost = np.where(amp > 0, cost, np.inf)
    # The first width's best unless another's is strictly lower (the order of a loop over widths).
    best = cost.min(axis=1)
    w = int(np.argmin(best))
    if not np.isfinite(best[w]):
        return t_start
    return float(t_e[int(np.argmin(cost[w]))])


def assign_markers(
    fits: list[MarkerFit], predicted_centres_px: FloatArray, max_mismatch_px: float = np.inf
) -> list[MarkerFit | None]:
    """Step 6, part 1: which found marker is A and which B (module notes).

    Parameters
    ----------
    fits : list of MarkerFit, length 0, 1 or 2
    predicted_centres_px : ndarray, shape (2, 2)
    max_mismatch_px : float
        Largest accepted difference between the found and the predicted vector from B to
        A; beyond it the pair is inconsistent (a wrong group), and only a fit lying within
        ``max_mismatch_px / 2`` of its own predicted centre is kept.

    Returns
    -------
    list of length 2: the fit of marker A and of marker B, or None where not found.
    """
    p = np.asarray(predicted_centres_px, dtype=float)
    if len(fits) == 0:
        return [None, None]
    if len(fits) == 1:
        # One marker only: the nearer predicted centre, if clearly nearer.
        d = np.linalg.norm(p - fits[0].centre_px, axis=1)
        if abs(d[0] - d[1]) < 0.25 * float(np.linalg.norm(p[0] - p[1])):
            return [None, None]
        return [fits[0], None] if d[0] < d[1] else [None, fits[0]]
    a, b = fits[0], fits[1]
    straight = float(np.linalg.norm((a.centre_px - b.centre_px) - (p[0] - p[1])))
    swapped = float(np.linalg.norm((b.centre_px - a.centre_px) - (p[0] - p[1])))
    pair: list[MarkerFit | None] = [a, b] if straight <= swapped else [b, a]
    if min(straight, swapped) <= max_mismatch_px:
        return pair
    kept: list[MarkerFit | None] = [None, None]
    for j, fit in enumerate(pair):
        if fit is not None and np.linalg.norm(fit.centre_px - p[j]) <= 0.5 * max_mismatch_px:
            kept[j] = fit
    return kept


def order_by_v(endpoints_px: FloatArray, predicted_px: FloatArray, v_sign: float) -> FloatArray:
    """Step 6, part 2: the ends of one marker in the order of its reference endpoints.

    The end further along +v takes the reference endpoint whose projection lies further
    along +v. ``v_sign`` is ``-1`` when +v is towards row 0 (the contract's default), +1
    with ``flip_v``.
    """
    v_found = v_sign * endpoints_px[:, 1]
    v_pred = v_sign * predicted_px[:, 1]
    if (v_found[0] >= v_found[1]) == (v_pred[0] >= v_pred[1]):
        return endpoints_px
    return endpoints_px[::-1]


def order_ends(endpoints_px: FloatArray, predicted_px: FloatArray, v_sign: float) -> FloatArray:
    """Step 6, part 2, for markers at any inclination: the ends in the order of the
    reference endpoints whose planned projection points the same way (the sign of the dot
    product of the found and the planned vector from end 0 to end 1); the paper's v rule
    (:func:`order_by_v`) where the planned projection is shorter than 2 px."""
    found = endpoints_px[1] - endpoints_px[0]
    planned = predicted_px[1] - predicted_px[0]
    if float(np.linalg.norm(planned)) < 2.0:
        return order_by_v(endpoints_px, predicted_px, v_sign)
    return endpoints_px if float(found @ planned) >= 0 else endpoints_px[::-1]


def _centre_curve(t: FloatArray, offset: FloatArray, weight: FloatArray, quadratic: bool) -> FloatArray:
    """Robust weighted fit of the ridge's offset across the axis, ``c(t) = c0 + c1 t (+ c2 t^2)``.

    Returns the coefficients, shape (3,) (``c2 = 0`` for a straight fit). Two passes: the
    second drops samples more than 0.75 px from the first fit.
    """
    coeffs = np.zeros(3)
    keep = weight > 0
    for _ in range(2):
        if keep.sum() < 8:
            return coeffs
        scale = max(float(np.max(np.abs(t[keep]))), 1.0)
        u = t[keep] / scale
        wk = weight[keep]
        yk = offset[keep]
        # Weighted normal equations from the power sums (1, u, u^2 (, u^3, u^4)).
        powers = [wk, wk * u, wk * u * u]
        if quadratic:
            powers += [powers[2] * u, powers[2] * u * u]
        sums = [float(p.sum()) for p in powers]
        size = 3 if quadratic else 2
        normal_matrix = np.array([[sums[a + b] for b in range(size)] for a in range(size)])
        rhs = np.array([float(np.dot(powers[a], yk)) for a in range(size)])
        try:
            sol = np.linalg.solve(normal_matrix, rhs)
        except np.linalg.LinAlgError:
            return coeffs
        coeffs = np.zeros(3)
        coeffs[0] = sol[0]
        coeffs[1] = sol[1] / scale
        if quadratic:
            coeffs[2] = sol[2] / scale**2
        resid = offset - (coeffs[0] + coeffs[1] * t + coeffs[2] * t * t)
        keep = (weight > 0) & (np.abs(resid) <= 0.75)
    return coeffs


def _best_segment(
    t: FloatArray,
    profile: FloatArray,
    min_length_px: float,
    max_length_px: float,
    t_inside: float,
    decimate: int = 2,
) -> tuple[int, int] | None:
    """The marker's segment of a profile: the split into background, plateau and background
    (three constants, least squares) with the plateau above both backgrounds, its length
    within ``[min_length_px, max_length_px]`` and ``t_inside`` in it.

    Returns the indices ``(i, j)`` of the plateau's first and last sample, or None. The
    search runs on every ``decimate``-th sample (the ends are refined afterwards by
    :func:`_fit_edge`), which makes it ``decimate**2`` times cheaper.
    """
    if decimate > 1 and t.size >= 8 * decimate:
        found = _best_segment(t[::decimate], profile[::decimate], min_length_px, max_length_px, t_inside, 1)
        if found is None:
            return None
        return found[0] * decimate, found[1] * decimate
    n = t.size
    c1 = np.concatenate([[0.0], np.cumsum(profile)])
    step = float(t[1] - t[0]) if n > 1 else 1.0
    k_in = min(max(int(np.searchsorted(t, t_inside)), 1), n - 2) if n > 2 else 0
    i = np.arange(0, k_in + 1)[:, None]  # plateau starts at i (left background 0..i-1)
    j = np.arange(k_in, n)[None, :]  # plateau ends at j (right background j+1..n-1)
    length = (j - i) * step
    ok = (length >= min_length_px) & (length <= max_length_px) & (i >= 2) & (j <= n - 3)
    if not ok.any():
        return None
    n_left, n_in, n_right = i.astype(float), (j - i + 1).astype(float), (n - 1 - j).astype(float)
    s_left, s_in = c1[i], c1[j + 1] - c1[i]
    s_right = c1[n] - c1[j + 1]
    m_left = s_left / np.maximum(n_left, 1)
    m_in = s_in / n_in
    m_right = s_right / np.maximum(n_right, 1)
    gain = s_left * m_left + s_in * m_in + s_right * m_right  # sum of squares explained
    ok &= (m_in > m_left) & (m_in > m_right)
    if not ok.any():
        return None
    gain = np.where(ok, gain, -np.inf)
    a, b = np.unravel_index(int(np.argmax(gain)), gain.shape)
    return int(i[a, 0]), int(j[0, b])


_ACROSS = np.arange(-3.0, 3.01, 0.5)
_SIDES = np.array([-6.0, -5.0, -4.0, 4.0, 5.0, 6.0])
_GAUSS_ACROSS = np.exp(-0.5 * (np.arange(-2.0, 2.01, 0.5) / 1.0) ** 2)
_GAUSS_ACROSS /= _GAUSS_ACROSS.sum()
_OFFSETS = np.r_[_ACROSS, _SIDES]  # the samples of :func:`_strip`: across, then the sides


def _smooth_along(p: FloatArray, step_px: float, sigma_px: float = 1.0) -> FloatArray:
    """A profile smoothed along the axis by a Gaussian of ``sigma_px`` (samples ``step_px`` apart)."""
    kernel = _along_kernel(step_px, sigma_px)
    edge = kernel.size // 2  # padded by repeating the end samples (np.pad's "edge")
    padded = np.concatenate([np.full(edge, p[0]), p, np.full(edge, p[-1])])
    return np.convolve(padded, kernel, mode="valid")


@lru_cache(maxsize=16)
def _along_kernel(step_px: float, sigma_px: float) -> FloatArray:
    """The normalised Gaussian taps of :func:`_smooth_along` (read-only, cached)."""
    sigma = sigma_px / step_px
    taps = np.arange(-3 * int(sigma), 3 * int(sigma) + 1)
    kernel = np.exp(-0.5 * (taps / sigma) ** 2)
    kernel /= kernel.sum()
    kernel.setflags(write=False)
    return kernel


def median(values: FloatArray) -> float:
    """``np.median`` of a 1-D array, the same value (the middle one, or the mean of the two;
    NaN where one is NaN) at a fraction of its overhead (a partition)."""
    n = values.size
    if n == 0:
        return float(np.median(values))
    k = n // 2
    part = np.partition(values, [k - 1, k, n - 1] if n % 2 == 0 else [k, n - 1])
    if np.isnan(part[-1]):
        return float("nan")
    return float(part[k]) if n % 2 else float((part[k - 1] + part[k]) / 2.0)


def _strip(
    image: NDArray[np.float32],
    centre: FloatArray,
    axis: FloatArray,
    normal: FloatArray,
    t: FloatArray,
    coeffs: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Samples across the centre curve ``c(t) = c0 + c1 t + c2 t^2`` (offsets :data:`_ACROSS`)
    minus the median of the six side samples at +-4-6 px, and the curve's offsets."""
    shift = coeffs[0] + coeffs[1] * t + coeffs[2] * t * t
    base = centre[None, :] + t[:, None] * axis[None, :] + shift[:, None] * normal[None, :]
    # The sample points base + offset * normal, per coordinate (T, offsets).
    cols = base[:, 0, None] + _OFFSETS[None, :] * normal[0]
    rows = base[:, 1, None] + _OFFSETS[None, :] * normal[1]
    values = _sample(image, cols, rows)
    background = np.sort(values[:, _ACROSS.size :], axis=1)[:, 2:4].mean(axis=1)  # median of the six
    if BACKGROUND_SMOOTHING_PX > 0 and t.size > 1:
        background = _smooth_along(background, float(t[1] - t[0]), BACKGROUND_SMOOTHING_PX)
    return values[:, : _ACROSS.size] - background[:, None], shift


def _ridge_offsets(ridge: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Sub-pixel peak across the axis per sample (parabola through the top 3) and its height."""
    k = np.clip(np.argmax(ridge[:, 1:-1], axis=1) + 1, 1, _ACROSS.size - 2)
    r = np.arange(ridge.shape[0])
    ym, y0, yp = ridge[r, k - 1], ridge[r, k], ridge[r, k + 1]
    denom = ym - 2 * y0 + yp
    frac = np.where(denom < -1e-12, 0.5 * (ym - yp) / np.where(denom < -1e-12, denom, -1.0), 0.0)
    return _ACROSS[k] + 0.5 * np.clip(frac, -1.0, 1.0), y0


def refine_ends_local(
    attenuation: NDArray[np.float32],
    ends_px: FloatArray,
    *,
    search_px: float = 3.0,
    step_px: float = 0.25,
) -> FloatArray:
    """Sub-pixel ends of a marker whose ends are known to within ``search_px`` (the second
    pass): the centre curve fitted on the ridge between the given ends, the profile along
    it, and each end by the blurred-step fit (:func:`_fit_edge`) within ``search_px`` of
    the given end (no plateau search). Box coordinates, shape (2, 2), in the given order."""
    ends = np.asarray(ends_px, dtype=float)
    length = float(np.linalg.norm(ends[1] - ends[0]))
    centre = ends.mean(axis=0)
    axis = (ends[1] - ends[0]) / max(length, 1e-9)
    normal = np.array([-axis[1], axis[0]])
    half = 0.5 * length
    t = np.arange(-half - search_px - 6.0, half + search_px + 6.0 + step_px / 2, step_px)
    ridge, shift = _strip(attenuation, centre, axis, normal, t, np.zeros(3))
    offset, height = _ridge_offsets(ridge)
    inner = np.abs(t) <= half - 1.0
    coeffs = _centre_curve(t, offset + shift, np.where(inner, np.maximum(height, 0.0), 0.0), length > 15.0)
    ridge, _ = _strip(attenuation, centre, axis, normal, t, coeffs)
    profile = ridge[:, np.abs(_ACROSS) <= 2.0] @ _GAUSS_ACROSS
    ends_t = [
        _fit_edge(t, profile, -half, -1, search_px=search_px),
        _fit_edge(t, profile, half, 1, search_px=search_px),
    ]
    return np.stack([centre + te * axis + (coeffs[0] + coeffs[1] * te + coeffs[2] * te * te) * normal for te in ends_t])


def refine_endpoints_profile(
    attenuation: NDArray[np.float32],
    lap: NDArray[np.float32],
    cols: NDArray[np.int64],
    rows: NDArray[np.int64],
    coarse_px: FloatArray,
    *,
    extension_px: float = 12.0,
    min_length_px: float = 4.0,
    max_length_px: float = np.inf,
    step_px: float = 0.25,
) -> tuple[FloatArray, float, bool]:
    """Sub-pixel ends of one marker from a 1-D profile along its fitted axis (module notes).

    Parameters
    ----------
    attenuation, lap : ndarray of float32, shape (h, w)
        Attenuation image (step 2's input) and its negative Laplacian.
    cols, rows : ndarray of int, shape (p,)
        The group's pixels (box coordinates).
    coarse_px : ndarray, shape (2, 2)
        Farthest-apart pixels of the group, ``(col, row)``.
    extension_px : float
        How far beyond the coarse ends the profile is searched.
    min_length_px, max_length_px : float
        Plausible projected length of the marker (the length prior).

    Returns
    -------
    endpoints : ndarray, shape (2, 2)
    cnr : float
    refined : bool
        False when no plausible plateau was found (the coarse ends are returned).
    """
    centre, axis, normal, t0, t1, t = _group_axis(lap, cols, rows, coarse_px, extension_px, step_px)
    across = _ACROSS
    gauss = _GAUSS_ACROSS

    def smooth(p: FloatArray) -> FloatArray:
        return _smooth_along(p, step_px)

    def strip(coeffs: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _strip(attenuation, centre, axis, normal, t, coeffs)

    def ridge_offsets(ridge: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _ridge_offsets(ridge)

    # Pass 1: the ridge's centre line over the group's extent, on the straight axis.
    coeffs = np.zeros(3)
    ridge, shift = strip(coeffs)
    offset, height = ridge_offsets(ridge)
    inner = (t >= t0) & (t <= t1)
    quadratic = (t1 - t0) > 15.0
    coeffs = _centre_curve(t, offset + shift, np.where(inner, np.maximum(height, 0.0), 0.0), quadratic)
    # Pass 2: the profile along that curve, the plateau, then the curve over the plateau.
    ridge, shift = strip(coeffs)
    middle = np.abs(across) <= 2.0
    profile = ridge[:, middle] @ gauss
    smoothed = smooth(profile)
    segment = _best_segment(t, smoothed, min_length_px, max_length_px, 0.5 * (t0 + t1))
    if segment is None:
        noise = 1.4826 * median(np.abs(profile - median(profile))) + 1e-9
        return coarse_px.copy(), median(smoothed[inner]) / noise if inner.any() else 0.0, False
    i, j = segment

    # Pass 3: the centre line over that plateau (the group may be a fragment whose axis is
    # tilted), and the plateau again along it.
    def plateau_curve(ridge: FloatArray, shift: FloatArray, i: int, j: int) -> FloatArray:
        """The centre curve refitted over the plateau ``i..j`` (1 px in from its ends)."""
        offset, height = ridge_offsets(ridge)
        inside = (t >= t[i] + 1.0) & (t <= t[j] - 1.0)
        return _centre_curve(t, offset + shift, np.where(inside, np.maximum(height, 0.0), 0.0), (t[j] - t[i]) > 15.0)

    refit = plateau_curve(ridge, shift, i, j)
    final_curve = refit  # the curve over the final plateau (the ends are placed on it)
    on_plateau = t[i : j + 1]
    moved = np.abs(np.polyval(refit[::-1] - coeffs[::-1], on_plateau)).max() if on_plateau.size else 0.0
    if np.any(refit) and moved > 0.1:  # (a curve within 0.1 px gives the same plateau)
        ridge_new, shift_new = strip(refit)
        profile_new = ridge_new[:, middle] @ gauss
        segment_new = _best_segment(t, smooth(profile_new), min_length_px, max_length_px, 0.5 * (t[i] + t[j]))
        if segment_new is not None:
            coeffs, profile = refit, profile_new
            smoothed = smooth(profile)
            i, j = segment_new
            final_curve = plateau_curve(ridge_new, shift_new, i, j)
    on = np.zeros(t.size, dtype=bool)
    on[i : j + 1] = True
    plateau = median(smoothed[on])
    off = ~on & ((t < t[i] - 2.0) | (t > t[j] + 2.0))
    resid = profile[off] if off.sum() >= 5 else profile
    noise = 1.4826 * median(np.abs(resid - median(resid))) + 1e-9
    cnr = plateau / noise
    if plateau <= 0:
        return coarse_px.copy(), cnr, False
    ends_t = [
        _fit_edge(t, profile, float(t[i]) - 0.5 * step_px, -1, search_px=1.5),
        _fit_edge(t, profile, float(t[j]) + 0.5 * step_px, 1, search_px=1.5),
    ]
    coeffs2 = final_curve if np.any(final_curve) else coeffs
    out = [centre + te * axis + (coeffs2[0] + coeffs2[1] * te + coeffs2[2] * te * te) * normal for te in ends_t]
    return np.stack(out), cnr, True


def subtract_marker(image: NDArray[np.float32], ends_px: FloatArray, reach_px: float = 6.0) -> NDArray[np.float32]:
    """``image`` minus a model of one found marker, so that a marker touching or crossing it
    can be refined on its own (box coordinates, ``ends_px`` shape (2, 2) ``(col, row)``).

    The model is a straight blurred bar between the two ends: across the axis a Gaussian of
    height ``A`` and standard deviation ``s``, along it a step at each end blurred by the same
    ``s``. ``A`` and ``s`` are measured on the image over the middle half of the marker
    (``A``: the median ridge height above the median at 4-6 px each side; ``s`` from the
    ridge's area, ``area = A s sqrt(2 pi)``). The model is drawn within ``reach_px`` of the
    segment only.
    """
    from scipy.special import ndtr

    p0, p1 = np.asarray(ends_px, dtype=float)
    length = float(np.linalg.norm(p1 - p0))
    if length < 2.0:
        return image
    axis = (p1 - p0) / length
    normal = np.array([-axis[1], axis[0]])
    t = np.linspace(0.25, 0.75, 9) * length
    across = np.arange(-3.0, 3.01, 0.5)
    sides = np.array([-6.0, -5.0, -4.0, 4.0, 5.0, 6.0])
    offs = np.r_[across, sides]
    pts = p0[None, None, :] + t[:, None, None] * axis[None, None, :] + offs[None, :, None] * normal[None, None, :]
    values = _sample(image, pts[..., 0], pts[..., 1])
    ridge = values[:, : across.size] - np.median(values[:, across.size :], axis=1, keepdims=True)
    height = float(np.median(ridge[:, across.size // 2]))
    if height <= 0:
        return image
    area = float(np.median(np.sum(np.maximum(ridge, 0.0), axis=1) * 0.5))
    s = float(np.clip(area / (height * np.sqrt(2 * np.pi)), 0.5, 2.5))
    h, w = image.shape
    c0 = int(max(np.floor(min(p0[0], p1[0]) - reach_px), 0))
    c1 = int(min(np.ceil(max(p0[0], p1[0]) + reach_px), w - 1))
    r0 = int(max(np.floor(min(p0[1], p1[1]) - reach_px), 0))
    r1 = int(min(np.ceil(max(p0[1], p1[1]) + reach_px), h - 1))
    if c1 < c0 or r1 < r0:
        return image
    yy, xx = np.mgrid[r0 : r1 + 1, c0 : c1 + 1].astype(float)
    rel_x, rel_y = xx - p0[0], yy - p0[1]
    along = rel_x * axis[0] + rel_y * axis[1]
    off = rel_x * normal[0] + rel_y * normal[1]
    model = height * np.exp(-0.5 * (off / s) ** 2) * (ndtr(along / s) - ndtr((along - length) / s))
    out = image.copy()
    out[r0 : r1 + 1, c0 : c1 + 1] -= model.astype(np.float32)
    return out
