"""A two-marker image model fitted to the projection: both markers at once, with end
positions and their uncertainties.

Each marker is a blurred bar on the background-removed attenuation image (the white
top-hat of ``-log I``, :func:`~.filters.ridge_image`): between its ends ``p0, p1`` (box
pixels, ``(col, row)``) and along a parabolic centre line of sagitta ``b`` (bent markers),

    m(x) = A exp(-o^2 / (2 s^2)) [Phi(t / s) - Phi((t - L) / s)]

with ``t`` the position along ``p0 -> p1``, ``L = |p1 - p0|``, ``o`` the offset across
from the centre line, ``A`` the ridge height and ``s`` the blur. The image model is a
constant plus the two markers (their attenuations add where they touch or cross), fitted
by least squares (:func:`scipy.optimize.least_squares`, Levenberg-Marquardt) to the
pixels within ``reach_px`` of either starting segment. The uncertainty of the ends is the
Gauss-Newton covariance ``sigma^2 (J^T J)^-1`` at the solution, ``sigma`` the robust
(1.4826 MAD) residual level.

Before the fit, each marker is moved by the best whole-pixel shift (within
``search_px``) of its model template over the image, one marker at a time with the other
subtracted: the narrow ridge gives the least-squares fit a basin of only about 2 px
across the marker.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "PairFit",
    "best_pair_shift",
    "best_shift",
    "end_uncertainty",
    "fit_marker_pair",
    "marker_model",
    "model_residuals",
    "ridge_height",
    "subtract_model",
]

FloatArray = NDArray[np.float64]
_N_MARKER = 7  # x0, y0, x1, y1, bend, log amplitude, log blur


@dataclass(frozen=True)
class PairFit:
    """The fitted two-marker model (box pixel coordinates).

    Attributes
    ----------
    ends_px : ndarray, shape (2, 2, 2)
        ``[marker, end, (col, row)]``.
    sd_px : ndarray, shape (2, 2, 2)
        Standard deviations of the ends, same layout.
    amplitude, blur_px, bend_px : ndarray, shape (2,)
    noise : float
        Robust residual level of the fit.
    snr : ndarray, shape (2,)
        Each marker's amplitude over ``noise``.
    ok : bool
        False when the fit failed (degenerate or non-finite).
    """

    ends_px: FloatArray
    sd_px: FloatArray
    amplitude: FloatArray
    blur_px: FloatArray
    bend_px: FloatArray
    noise: float
    snr: FloatArray
    ok: bool


def marker_model(params: FloatArray, x: FloatArray, y: FloatArray) -> FloatArray:
    """One marker's model at pixels ``(x, y)`` (module notes), params of length 7:
    ``x0, y0, x1, y1, bend, log A, log s``."""
    from scipy.special import ndtr

    x0, y0, x1, y1, bend, log_a, log_s = params
    dx, dy = x1 - x0, y1 - y0
    length = max(float(np.hypot(dx, dy)), 1e-6)
    ax, ay = dx / length, dy / length
    rx, ry = x - x0, y - y0
    t = rx * ax + ry * ay
    n = -rx * ay + ry * ax
    u = t / length
    off = n - 4.0 * bend * u * (1.0 - u)
    s = float(np.exp(np.clip(log_s, -3.0, 3.0)))
    amplitude = float(np.exp(np.clip(log_a, -30.0, 5.0)))
    return amplitude * np.exp(-0.5 * np.minimum((off / s) ** 2, 1e4)) * (ndtr(t / s) - ndtr((t - length) / s))


def _point_segment_px(x: FloatArray, y: FloatArray, seg: FloatArray) -> FloatArray:
    """Distance of points ``(x, y)`` from the segment ``seg`` (2, 2)."""
    d = seg[1] - seg[0]
    rx, ry = x - seg[0, 0], y - seg[0, 1]
    t = np.clip((rx * d[0] + ry * d[1]) / max(float(d @ d), 1e-12), 0.0, 1.0)
    return np.hypot(rx - t * d[0], ry - t * d[1])


def _pixels_near(ends: FloatArray, shape: tuple[int, int], reach_px: float) -> tuple[FloatArray, FloatArray]:
    """Pixel centres within ``reach_px`` of any of the segments ``ends`` (m, 2, 2), in the image."""
    h, w = shape
    lo = np.floor(ends.reshape(-1, 2).min(axis=0) - reach_px).astype(int)
    hi = np.ceil(ends.reshape(-1, 2).max(axis=0) + reach_px).astype(int)
    c0, r0 = max(lo[0], 0), max(lo[1], 0)
    c1, r1 = min(hi[0], w - 1), min(hi[1], h - 1)
    if c1 < c0 or r1 < r0:
        return np.zeros(0), np.zeros(0)
    yy, xx = np.mgrid[r0 : r1 + 1, c0 : c1 + 1].astype(float)
    x, y = xx.ravel(), yy.ravel()
    near = np.zeros(x.size, dtype=bool)
    for seg in ends:
        near |= _point_segment_px(x, y, seg) <= reach_px
    return x[near], y[near]


def best_shift(image: NDArray[np.float32], params: FloatArray, search_px: int) -> FloatArray:
    """A marker's params (:func:`marker_model`) moved by the whole-pixel shift (within
    ``search_px``) that best matches its template on the image."""
    import cv2

    ends = params[:4].reshape(2, 2)
    h, w = image.shape
    lo = np.floor(ends.min(axis=0) - 3).astype(int)
    hi = np.ceil(ends.max(axis=0) + 3).astype(int)
    c0, r0, c1, r1 = lo[0] - search_px, lo[1] - search_px, hi[0] + search_px, hi[1] + search_px
    if c0 < 0 or r0 < 0 or c1 >= w or r1 >= h:
        return params
    yy, xx = np.mgrid[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1].astype(float)
    local = params.copy()
    local[5] = 0.0
    template = marker_model(local, xx, yy).astype(np.float32)
    if float(template.std()) <= 0:
        return params
    region = np.ascontiguousarray(image[r0 : r1 + 1, c0 : c1 + 1])
    score = cv2.matchTemplate(region, template, cv2.TM_CCORR)
    iy, ix = np.unravel_index(int(np.argmax(score)), score.shape)
    out = params.copy()
    out[[0, 2]] += ix - search_px
    out[[1, 3]] += iy - search_px
    return out


def best_pair_shift(
    image: NDArray[np.float32], ends_px: FloatArray, search_px: int, blur_px: float = 1.0
) -> FloatArray:
    """The shift ``(dcol, drow)`` (px, sub-pixel) within ``search_px`` in both directions
    that best matches the markers ``ends_px`` (m, 2, 2) as one rigid template on ``image``.

    The template is the sum of the markers' unit-amplitude straight models
    (:func:`marker_model`, blur ``blur_px``) over a box holding all of them, so their known
    relative placement (touching or crossing included) is kept and every marker's signal is
    pooled; the match is the normalised cross-correlation of the mean-removed template
    (``cv2.TM_CCOEFF_NORMED``: insensitive to the background's level and the markers'
    contrast), its maximum refined by a parabola in each direction. Returns zeros where the
    search region leaves the image or the template is flat.
    """
    import cv2

    ends = np.asarray(ends_px, dtype=float).reshape(-1, 2, 2)
    h, w = image.shape
    lo = np.floor(ends.reshape(-1, 2).min(axis=0) - 3).astype(int)
    hi = np.ceil(ends.reshape(-1, 2).max(axis=0) + 3).astype(int)
    c0, r0, c1, r1 = lo[0] - search_px, lo[1] - search_px, hi[0] + search_px, hi[1] + search_px
    if search_px < 1 or c0 < 0 or r0 < 0 or c1 >= w or r1 >= h:
        return np.zeros(2)
    yy, xx = np.mgrid[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1].astype(float)
    log_s = float(np.log(blur_px))
    template = sum(marker_model(np.r_[seg.ravel(), 0.0, 0.0, log_s], xx, yy) for seg in ends)
    template = np.asarray(template, dtype=np.float32)
    if float(template.std()) <= 0:
        return np.zeros(2)
    region = np.ascontiguousarray(image[r0 : r1 + 1, c0 : c1 + 1], dtype=np.float32)
    score = cv2.matchTemplate(region, template, cv2.TM_CCOEFF_NORMED)
    iy, ix = np.unravel_index(int(np.argmax(score)), score.shape)
    shift = np.array([ix - search_px, iy - search_px], dtype=float)
    for axis, (i, line) in enumerate([(ix, score[iy, :]), (iy, score[:, ix])]):
        if 0 < i < line.size - 1:
            denom = float(line[i - 1] - 2 * line[i] + line[i + 1])
            if denom < 0:
                shift[axis] += 0.5 * float(line[i - 1] - line[i + 1]) / denom
    return shift


def _start_params(
    image: NDArray[np.float32], start: FloatArray, reach_px: float, search_px: int, blur_px: float
) -> FloatArray:
    """The fit's starting parameters (15: two markers and the offset), each marker moved by
    its best whole-pixel shift with the other subtracted when ``search_px > 0``."""
    params = []
    for j in range(2):
        height = ridge_height(image, start[j])
        params.append(np.r_[start[j].ravel(), 0.0, np.log(max(height, 1e-4)), np.log(blur_px)])
    for _ in range(2 if search_px > 0 else 0):
        for j in range(2):
            other = params[1 - j]
            ends_o = other[:4].reshape(2, 2)
            clean = image
            if np.linalg.norm(ends_o[1] - ends_o[0]) > 0:
                clean = subtract_model(image, other, reach_px + 2)
            params[j] = best_shift(clean, params[j], search_px)
    return np.r_[params[0], params[1], 0.0]


def fit_marker_pair(
    image: NDArray[np.float32],
    start_px: FloatArray,
    *,
    reach_px: float = 4.0,
    search_px: int = 0,
    blur_px: float = 1.0,
) -> PairFit:
    """Fit the two-marker model (module notes) from starting ends ``start_px`` (2, 2, 2).

    Parameters
    ----------
    image : ndarray of float32, shape (h, w)
        Background-removed attenuation image (box coordinates).
    start_px : ndarray, shape (2, 2, 2)
        Starting ends ``[marker, end, (col, row)]``.
    reach_px : float
        Pixels within this distance of a starting segment enter the fit.
    search_px : int
        Whole-pixel shift search of each marker before the fit (0: none).
    blur_px : float
        Starting blur ``s``.
    """
    from scipy.optimize import least_squares

    start = np.asarray(start_px, dtype=float).reshape(2, 2, 2)
    p0 = _start_params(image, start, reach_px, search_px, blur_px)
    ends_now = p0[[0, 1, 2, 3, 7, 8, 9, 10]].reshape(2, 2, 2)
    x, y = _pixels_near(ends_now, image.shape, reach_px + 1.0)
    failed = PairFit(
        start, np.full((2, 2, 2), np.inf), np.zeros(2), np.zeros(2), np.zeros(2), np.nan, np.zeros(2), False
    )
    if x.size < 2 * p0.size:
        return failed
    data = image[y.astype(int), x.astype(int)].astype(float)

    def residual(p: FloatArray) -> FloatArray:
        return marker_model(p[:7], x, y) + marker_model(p[7:14], x, y) + p[14] - data

    try:
        sol = least_squares(residual, p0, method="lm", x_scale="jac", max_nfev=60 * p0.size)
    except (ValueError, np.linalg.LinAlgError):
        return failed
    p = sol.x
    if not np.all(np.isfinite(p)):
        return failed
    r = sol.fun
    noise = 1.4826 * float(np.median(np.abs(r - np.median(r)))) + 1e-9
    jac = sol.jac
    try:
        cov = noise**2 * np.linalg.pinv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return failed
    ends = p[[0, 1, 2, 3, 7, 8, 9, 10]].reshape(2, 2, 2)
    sd = np.sqrt(np.maximum(np.diag(cov)[[0, 1, 2, 3, 7, 8, 9, 10]], 0.0)).reshape(2, 2, 2)
    amplitude = np.exp(p[[5, 12]])
    return PairFit(
        ends_px=ends, sd_px=sd, amplitude=amplitude, blur_px=np.exp(p[[6, 13]]), bend_px=p[[4, 11]],
        noise=noise, snr=amplitude / noise, ok=bool(sol.success or sol.status > 0),
    )  # fmt: skip


def ridge_height(image: NDArray[np.float32], ends: FloatArray) -> float:
    """Median image value on the segment (a starting amplitude)."""
    t = np.linspace(0.2, 0.8, 7)
    pts = ends[0][None, :] + t[:, None] * (ends[1] - ends[0])[None, :]
    h, w = image.shape
    c = np.clip(np.rint(pts[:, 0]).astype(int), 0, w - 1)
    r = np.clip(np.rint(pts[:, 1]).astype(int), 0, h - 1)
    return float(np.median(image[r, c]))


def subtract_model(image: NDArray[np.float32], params: FloatArray, reach_px: float) -> NDArray[np.float32]:
    """``image`` minus one marker's model near it."""
    if not np.isfinite(params[5]):
        return image
    x, y = _pixels_near(params[:4].reshape(1, 2, 2), image.shape, reach_px)
    out = image.copy()
    if x.size:
        out[y.astype(int), x.astype(int)] -= marker_model(params, x, y).astype(np.float32)
    return out


def _shapes(ends: FloatArray, x: FloatArray, y: FloatArray, log_s: float) -> FloatArray:
    """The two markers' unit-amplitude straight models at pixels ``(x, y)``, shape (n, 2)."""
    return np.column_stack([marker_model(np.r_[ends[j].ravel(), 0.0, 0.0, log_s], x, y) for j in range(2)])


def model_residuals(
    image: NDArray[np.float32], candidates: FloatArray, reach_px: float = 4.0, blur_px: float = 1.0
) -> FloatArray:
    """Residual sum of squares of the two-marker model for each candidate set of ends.

    ``candidates`` (m, 2, 2, 2): m candidate ``[marker, end, (col, row)]`` sets. All are
    scored on the same pixels (within ``reach_px`` of any candidate's segments), with the
    ends and the blur held and the two amplitudes and the offset fitted by linear least
    squares; the lower residual is the candidate the image supports better. Returns
    shape (m,), ``inf`` where there are too few pixels.
    """
    cand = np.asarray(candidates, dtype=float).reshape(-1, 2, 2, 2)
    x, y = _pixels_near(cand.reshape(-1, 2, 2), image.shape, reach_px)
    if x.size < 30:
        return np.full(cand.shape[0], np.inf)
    data = image[y.astype(int), x.astype(int)].astype(float)
    log_s = float(np.log(blur_px))
    out = np.empty(cand.shape[0])
    for i, ends in enumerate(cand):
        basis = np.column_stack([_shapes(ends, x, y, log_s), np.ones(x.size)])
        coef, *_ = np.linalg.lstsq(basis, data, rcond=None)
        out[i] = float(np.sum((data - basis @ coef) ** 2))
    return out


def end_uncertainty(
    image: NDArray[np.float32], ends_px: FloatArray, reach_px: float = 4.0, blur_px: float = 1.0
) -> tuple[FloatArray, FloatArray]:
    """Standard deviations of given ends under the two-marker model, without refitting them.

    With the ends and the blur held, the two amplitudes and the offset are linear least
    squares; the ends' covariance is then ``sigma^2 (J^T J)^-1`` of the full model at that
    point (finite differences over the 8 end coordinates, amplitudes and offset), ``sigma``
    the robust residual level.

    Returns
    -------
    sd_px : ndarray, shape (2, 2, 2)
        ``[marker, end, (col, row)]``.
    snr : ndarray, shape (2,)
        Each marker's fitted amplitude over ``sigma``.
    """
    ends = np.asarray(ends_px, dtype=float).reshape(2, 2, 2)
    x, y = _pixels_near(ends, image.shape, reach_px)
    if x.size < 30:
        return np.full((2, 2, 2), np.inf), np.zeros(2)
    data = image[y.astype(int), x.astype(int)].astype(float)
    log_s = float(np.log(blur_px))

    def shapes(e: FloatArray) -> FloatArray:
        return _shapes(e, x, y, log_s)

    basis = np.column_stack([shapes(ends), np.ones(x.size)])
    coef, *_ = np.linalg.lstsq(basis, data, rcond=None)
    resid = data - basis @ coef
    noise = 1.4826 * float(np.median(np.abs(resid - np.median(resid)))) + 1e-9
    columns = []
    step = 0.05
    for k in range(8):
        moved = ends.copy().reshape(-1)
        moved[k] += step
        columns.append(((shapes(moved.reshape(2, 2, 2)) @ coef[:2]) - basis[:, :2] @ coef[:2]) / step)
    jac = np.column_stack([*columns, basis])
    cov = noise**2 * np.linalg.pinv(jac.T @ jac)
    sd = np.sqrt(np.maximum(np.diag(cov)[:8], 0.0)).reshape(2, 2, 2)
    return sd, np.asarray(coef[:2], dtype=float) / noise
