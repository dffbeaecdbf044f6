"""Step 1: the region of interest around each marker.

The centre of each marker's circular ROI is the cone-beam projection of the marker's
planned centre (the mean of its two reference endpoints) at the frame's kV source angle.
Its radius is the paper's

    r = (l + Delta) / 2 * SID / SAD,

with ``l`` the marker length and ``Delta`` the expected motion range (both mm at the
isocentre, magnified to the imager); ``l = 10`` mm and ``Delta = 30`` mm give 30 mm, 77
pixels of 0.388 mm. The ROI is the union of the circles of the markers; the work is done
on its bounding box, padded so that the filters of steps 2-3 see real pixels at its rim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..geometry import Geometry

__all__ = ["RegionOfInterest", "marker_roi", "roi_radius_px"]

FloatArray = NDArray[np.float64]


def roi_radius_px(geometry: Geometry, marker_length_mm: float, motion_range_mm: float) -> float:
    """The paper's ROI radius ``(l + Delta)/2 * SID/SAD``, in pixels."""
    return 0.5 * (marker_length_mm + motion_range_mm) * geometry.sid_mm / geometry.sad_mm / geometry.pixel_mm


@dataclass(frozen=True)
class RegionOfInterest:
    """The ROI of one frame.

    Attributes
    ----------
    row0, col0 : int
        Top-left pixel of the bounding box in the image.
    mask : ndarray of bool, shape (h, w)
        Union of the circles, in box coordinates.
    centres_px : ndarray, shape (m, 2)
        ``(col, row)`` of the predicted marker centres, image coordinates.
    endpoints_px : ndarray, shape (m, 2, 2)
        Predicted ``(col, row)`` of the planned marker endpoints, image coordinates.
    radius_px : float
    """

    row0: int
    col0: int
    mask: NDArray[np.bool_]
    centres_px: FloatArray
    endpoints_px: FloatArray
    radius_px: float

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.mask.shape[0]), int(self.mask.shape[1]))


def marker_roi(
    geometry: Geometry,
    reference_mm: FloatArray,
    phi_deg: float,
    radius_px: float,
    pad_px: int = 10,
    pixel_shift: FloatArray | None = None,
) -> RegionOfInterest:
    """The ROI of the markers in a projection at kV source angle ``phi_deg``.

    Parameters
    ----------
    reference_mm : ndarray, shape (2m, 3)
        Planned marker endpoints (points ``2j, 2j+1`` = marker j).
    pixel_shift : ndarray, shape (2,), optional
        ``(col, row)`` to add to the geometry's projections (a per-image piercing point).
    """
    ends = np.asarray(reference_mm, dtype=float).reshape(-1, 2, 3)
    endpoints_px = geometry.project(ends, phi_deg)
    if pixel_shift is not None:
        endpoints_px = endpoints_px + np.asarray(pixel_shift, dtype=float)
    centres = endpoints_px.mean(axis=1)
    reach = radius_px + pad_px
    col0 = int(max(np.floor(centres[:, 0].min() - reach), 0))
    col1 = int(min(np.ceil(centres[:, 0].max() + reach), geometry.columns - 1))
    row0 = int(max(np.floor(centres[:, 1].min() - reach), 0))
    row1 = int(min(np.ceil(centres[:, 1].max() + reach), geometry.rows - 1))
    h, w = max(row1 - row0 + 1, 0), max(col1 - col0 + 1, 0)
    rows = np.arange(h)[:, None] + row0
    cols = np.arange(w)[None, :] + col0
    mask = np.zeros((h, w), dtype=bool)
    for c in centres:
        mask |= (cols - c[0]) ** 2 + (rows - c[1]) ** 2 <= radius_px**2
    return RegionOfInterest(row0, col0, mask, centres, endpoints_px, float(radius_px))
