"""Steps 2 and 3: the Laplacian of the ROI and the oriented template matching.

The ROI is first turned into an attenuation-like image ``a = -log(I)`` (gold markers
become bright ridges whose height does not depend on the local exposure), lightly smoothed
by a Gaussian of ``smoothing_px``. Step 2 takes its negative Laplacian, ``-nabla^2 a``:
large and positive on the thin marker, near zero on smooth anatomy. Step 3 correlates the
ROI image with eight templates of a short bar (``template_px`` square, the bar
``template_px - 4`` long and about the marker's projected width), rotated in 22.5 deg
steps, by OpenCV's normalised cross-correlation (``TM_CCOEFF_NORMED``), and keeps per pixel
the best score and the orientation of the template that gave it.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

__all__ = ["attenuation_image", "bar_templates", "laplacian", "match_orientations"]

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]


def attenuation_image(intensity: NDArray[np.generic], smoothing_px: float = 1.0) -> Float32Array:
    """``-log(I)`` of a detector-intensity image (markers dark), mean removed, smoothed, float32."""
    import cv2

    a = -np.log(np.maximum(intensity.astype(np.float32), 1.0))
    # Remove the mean: OpenCV's normalised correlation treats windows whose variance is
    # tiny relative to their squared mean as flat (score 0), which -log(I) ~ -7 would be.
    a -= np.float32(a.mean())
    if smoothing_px > 0:
        a = cv2.GaussianBlur(a, (0, 0), smoothing_px)
    return a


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

    Parameters
    ----------
    image : ndarray of float32, shape (h, w)
    templates : tuple of ndarray, each shape (t, t), t odd

    Returns
    -------
    score : ndarray of float32, shape (h, w)
        Highest ``TM_CCOEFF_NORMED`` over the templates, centred on each pixel (0 within
        ``t // 2`` of the border, where the template does not fit).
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
    scores = np.stack([cv2.matchTemplate(image, template, cv2.TM_CCOEFF_NORMED) for template in templates])
    best = np.argmax(scores, axis=0)  # the first best on ties
    score[half : h - half, half : w - half] = np.take_along_axis(scores, best[None], axis=0)[0]
    orientation[half : h - half, half : w - half] = best.astype(np.int8)
    return score, orientation
