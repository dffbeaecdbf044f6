"""Steps 2 and 3: the Laplacian of the ROI and the oriented template matching.

The ROI is first turned into an attenuation-like image ``a = -log(I)`` (gold markers
become bright ridges whose height does not depend on the local exposure), lightly smoothed
by a Gaussian of ``smoothing_px``, and then into a *ridge image*: ``a`` minus its grey
opening by a small disc (a white top-hat, :func:`ridge_image`), which keeps the thin
markers and removes the smooth anatomy and its step edges (bone, gas, the diaphragm).
Step 2 takes the negative Laplacian of the ridge image, ``-nabla^2``: large and positive
on the thin marker, near zero elsewhere. Step 3 correlates the ridge image with eight
templates of a short bar (``template_px`` square, the bar ``template_px - 4`` long and
about the marker's projected width), rotated in 22.5 deg steps, by OpenCV's normalised
cross-correlation (``TM_CCOEFF_NORMED``, computed for all templates at once by FFT), and
keeps per pixel the best score and the orientation of the template that gave it.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "attenuation_image",
    "bar_templates",
    "laplacian",
    "line_kernel",
    "line_responses",
    "match_orientations",
    "ridge_image",
    "smooth_image",
]

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]


def attenuation_image(intensity: NDArray[np.generic], smoothing_px: float = 1.0) -> Float32Array:
    """``-log(I)`` of a detector-intensity image (markers dark), mean removed, smoothed, float32."""
    a = -np.log(np.maximum(intensity.astype(np.float32), 1.0))
    # Remove the mean: a normalised correlation treats windows whose variance is tiny
    # relative to their squared mean as flat (score 0), which -log(I) ~ -7 would be.
    a -= np.float32(a.mean())
    return smooth_image(a, smoothing_px)


def smooth_image(image: Float32Array, sigma_px: float) -> Float32Array:
    """Gaussian smoothing of standard deviation ``sigma_px`` (the image itself for 0)."""
    import cv2

    if sigma_px <= 0:
        return image
    return np.asarray(cv2.GaussianBlur(image, (0, 0), sigma_px), dtype=np.float32)


def ridge_image(attenuation: Float32Array, width_px: int = 7) -> Float32Array:
    """Thin bright ridges of the attenuation image, the smooth anatomy and its edges removed:
    the white top-hat (the image minus its grey opening by a ``width_px`` square), float32.

    The opening removes every bright structure narrower than ``width_px`` (the marker's
    projection, 1-2 px wide) and keeps the slowly varying background and step edges (bone,
    gas, the diaphragm), so that what is left is the markers on noise. ``width_px = 0``
    returns the attenuation image itself.
    """
    import cv2

    if width_px <= 0:
        return attenuation
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (width_px, width_px))
    return np.asarray(cv2.morphologyEx(attenuation, cv2.MORPH_TOPHAT, kernel), dtype=np.float32)


def laplacian(attenuation: Float32Array) -> Float32Array:
    """Step 2: ``-nabla^2`` of the attenuation image (3x3 kernel), float32, same shape."""
    import cv2

    return np.asarray(-cv2.Laplacian(attenuation, cv2.CV_32F, ksize=3), dtype=np.float32)


@lru_cache(maxsize=8)
def bar_templates(size_px: int = 17, n_orientations: int = 8, width_px: float = 1.2) -> tuple[Float32Array, ...]:
    """The oriented bar templates of step 3, ``n_orientations`` arrays of shape (size, size).

    Template ``k`` is a bar at angle ``k * 180/n_orientations`` deg, measured in the image
    from the +col axis towards -row (counter-clockwise as displayed), with a Gaussian
    cross-section of ``width_px`` standard deviation and a length of ``size_px - 4``.
    """
    half = (size_px - 1) / 2
    y, x = np.mgrid[0:size_px, 0:size_px].astype(float) - half
    out = []
    for k in range(n_orientations):
        theta = np.pi * k / n_orientations
        along = x * np.cos(theta) - y * np.sin(theta)
        across = x * np.sin(theta) + y * np.cos(theta)
        half_length = (size_px - 4) / 2
        end_fade = np.clip(half_length + 0.5 - np.abs(along), 0.0, 1.0)
        out.append((np.exp(-0.5 * (across / width_px) ** 2) * end_fade).astype(np.float32))
    return tuple(out)


def match_orientations(
    image: Float32Array, templates: tuple[Float32Array, ...]
) -> tuple[Float32Array, NDArray[np.int8]]:
    """Step 3: best normalised cross-correlation and its template index, per pixel.

    The score is OpenCV's ``TM_CCOEFF_NORMED``,

        R = sum T'(i, j) I(x + i, y + j) / sqrt(sum T'^2 * sum_window (I - mean_window)^2),

    with ``T'`` the template minus its mean. It is computed for all templates at once:
    the numerators by one real FFT of the image and one inverse FFT per template
    (OpenCV's packed real DFT), the window sums of the denominator by box filters; this gives the
    same scores as ``cv2.matchTemplate`` (to float32 rounding) in about a third of the
    time of eight calls of it. Windows whose variance is negligible (flat) score 0.

    Parameters
    ----------
    image : ndarray of float32, shape (h, w)
    templates : tuple of ndarray, each shape (t, t), t odd

    Returns
    -------
    score : ndarray of float32, shape (h, w)
        Highest score over the templates, centred on each pixel (0 within ``t // 2`` of
        the border, where the template does not fit).
    orientation : ndarray of int8, shape (h, w)
        Index of the best template (angle ``index * 180 / len(templates)`` deg).
    """
    import cv2

    t = templates[0].shape[0]
    half = t // 2
    h, w = image.shape
    score = np.zeros((h, w), dtype=np.float32)
    orientation = np.zeros((h, w), dtype=np.int8)
    if h < t or w < t:
        return score, orientation
    shape = (cv2.getOptimalDFTSize(h), cv2.getOptimalDFTSize(w))
    key = tuple((k.shape, np.ascontiguousarray(k, np.float32).tobytes()) for k in templates)
    kernels = _template_spectra_ccs(key, shape)
    img = np.ascontiguousarray(image, dtype=np.float32)
    # Circular convolution with the flipped zero-mean template; the valid part does not wrap.
    # OpenCV's real DFT in its packed (CCS) layout: about twice as fast as scipy.fft here.
    padded = np.zeros(shape, dtype=np.float32)
    padded[:h, :w] = img
    spectrum = cv2.dft(padded, nonzeroRows=h)
    flags = cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE
    # Best template per pixel (a running maximum: faster than argmax over the first axis);
    # the spectra are already divided by the templates' norms.
    top = cv2.idft(cv2.mulSpectrums(spectrum, kernels[0], 0), flags=flags)[t - 1 : h, t - 1 : w].copy()
    best = np.zeros(top.shape, dtype=np.int8)
    higher, index = np.empty(top.shape, dtype=bool), np.empty(top.shape, dtype=np.int8)
    for k in range(1, len(templates)):
        numer = cv2.idft(cv2.mulSpectrums(spectrum, kernels[k], 0), flags=flags)[t - 1 : h, t - 1 : w]
        # best = k where this template scores higher: as max(best, k * higher), since k exceeds
        # every index before it (integer arithmetic; ten times faster than a masked assignment)
        np.greater(numer, top, out=higher)
        np.multiply(higher.view(np.int8), np.int8(k), out=index)
        np.maximum(best, index, out=best)
        np.maximum(top, numer, out=top)
    n = float(t * t)
    mean = cv2.boxFilter(img, cv2.CV_64F, (t, t), normalize=True, borderType=cv2.BORDER_ISOLATED)
    mean_sq = cv2.boxFilter(img.astype(np.float64) ** 2, cv2.CV_64F, (t, t), normalize=True,
                            borderType=cv2.BORDER_ISOLATED)  # fmt: skip
    var = (mean_sq - mean * mean)[half : h - half, half : w - half] * n
    scale = float(np.max(np.abs(img))) ** 2 * n
    flat = var <= max(scale, 1e-30) * 1e-9
    r = np.where(flat, 0.0, top / np.sqrt(np.where(flat, 1.0, var)))
    score[half : h - half, half : w - half] = np.clip(r, -1.0, 1.0)
    orientation[half : h - half, half : w - half] = best
    return score, orientation


@lru_cache(maxsize=32)
def _template_spectra_ccs(key: tuple[tuple[tuple[int, ...], bytes], ...], shape: tuple[int, int]) -> list[Float32Array]:
    """Spectra of the flipped zero-mean templates at a DFT size, divided by the templates'
    norms, in OpenCV's packed real-DFT (CCS) layout, float32 (``key``: each template's
    shape and float32 bytes, so that the cache sees equal templates as equal)."""
    import cv2

    out: list[Float32Array] = []
    for shp, raw in key:
        k = np.frombuffer(raw, dtype=np.float32).reshape(shp).astype(np.float64)
        zero_mean = k - k.mean()
        padded = np.zeros(shape, dtype=np.float32)
        padded[: shp[0], : shp[1]] = (zero_mean[::-1, ::-1] / np.sqrt(np.sum(zero_mean * zero_mean))).astype(np.float32)
        out.append(np.asarray(cv2.dft(padded), dtype=np.float32))
    return out


@lru_cache(maxsize=256)
def line_kernel(length_px: int, angle_step: int, n_angles: int, width_px: float = 1.2) -> Float32Array:
    """A zero-mean, unit-norm matched filter of a thin bar ``length_px`` long at the angle
    ``pi * angle_step / n_angles`` (the convention of :func:`bar_templates`), float32.

    Across the bar, a Gaussian of ``width_px`` minus the mean of the same Gaussian 4 px to
    either side (so that a local background and its linear slope cancel); along it, a box of
    ``length_px`` with soft ends. Its response to white noise of sd 1 has sd 1.
    """
    half = (length_px + 7) // 2
    y, x = np.mgrid[-half : half + 1, -half : half + 1].astype(float)
    theta = np.pi * angle_step / n_angles
    along = x * np.cos(theta) - y * np.sin(theta)
    across = x * np.sin(theta) + y * np.cos(theta)

    def gauss(d: FloatArray) -> FloatArray:
        return np.exp(-0.5 * (d / width_px) ** 2)

    section = gauss(across) - 0.5 * (gauss(across - 4.0) + gauss(across + 4.0))
    kernel = section * np.clip(0.5 * length_px + 0.5 - np.abs(along), 0.0, 1.0)
    kernel -= kernel.mean()
    return (kernel / np.sqrt(np.sum(kernel * kernel))).astype(np.float32)


def line_responses(image: Float32Array, length_px: int, angle_steps: tuple[int, ...], n_angles: int) -> Float32Array:
    """Responses of ``image`` to :func:`line_kernel` at the given angles, shape
    ``(len(angle_steps), h, w)``, float32 (each centred on its pixel; borders reflected)."""
    import cv2

    img = np.ascontiguousarray(image, dtype=np.float32)
    return np.stack([
        cv2.filter2D(img, cv2.CV_32F, line_kernel(length_px, k, n_angles), borderType=cv2.BORDER_REFLECT)
        for k in angle_steps
    ])  # fmt: skip
