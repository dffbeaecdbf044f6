"""Step 4: marker group candidates, with the threshold moved until 2-5 groups remain.

For one threshold ``tau`` on the Laplacian image (step 2):

i.   candidate pixels: inside the ROI and ``-nabla^2 a > tau`` (and, an addition to the
     paper, a template score of at least ``min_score``: noise specks match no bar);
ii.  groups: connected regions (8-neighbourhood) of candidates with the same template
     orientation (step 3);
iii. merging: groups lying in one connected region of candidates (whatever their
     orientation; gaps of ``merge_gap_px`` bridged) are merged, greedily from the
     largest, when the merged group has fewer than ``merge_max_px`` pixels and its line
     fit has ``R^2 > merge_min_r2``.

The line fit is the total-least-squares line through the pixels, and its coefficient of
determination is ``R^2 = 1 - lambda_min / lambda_max`` with ``lambda`` the eigenvalues
of the pixel coordinates' covariance (the variance across the line relative to that along
it): 1 for pixels on a line, 0 for a round blob, and independent of the line's direction
(the regression ``R^2`` of row on column is not defined for a vertical marker).

Groups of at least ``min_group_px`` pixels are counted. The threshold search looks for
the lowest ``tau`` at which 2 to 5 groups remain (seven bisection steps between the 80th
percentile of the Laplacian in the ROI and its maximum): the lowest such threshold keeps
as much of each marker as possible while the noise still falls apart into few small groups.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Groups", "find_groups", "group_candidates", "line_r2"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def _line_r2_scalar(n: float, sx: float, sy: float, sxx: float, sxy: float, syy: float) -> float:
    """:func:`line_r2` of one pixel set, in plain floats (used in the merge loop)."""
    n = max(n, 1.0)
    mx, my = sx / n, sy / n
    cxx, cxy, cyy = sxx / n - mx * mx, sxy / n - mx * my, syy / n - my * my
    tr = cxx + cyy
    root = max((cxx - cyy) ** 2 + 4 * cxy * cxy, 0.0) ** 0.5
    lmax, lmin = 0.5 * (tr + root), 0.5 * (tr - root)
    return 1.0 - max(lmin, 0.0) / lmax if lmax > 1e-12 else 0.0


def line_r2(moments: FloatArray) -> FloatArray:
    """``R^2 = 1 - lambda_min/lambda_max`` of pixel sets from their moments.

    Parameters
    ----------
    moments : ndarray, shape (..., 6)
        ``(n, sum x, sum y, sum x^2, sum xy, sum y^2)``.
    """
    n = np.maximum(moments[..., 0], 1.0)
    mx, my = moments[..., 1] / n, moments[..., 2] / n
    cxx = moments[..., 3] / n - mx * mx
    cxy = moments[..., 4] / n - mx * my
    cyy = moments[..., 5] / n - my * my
    tr = cxx + cyy
    root = np.sqrt(np.maximum((cxx - cyy) ** 2 + 4 * cxy * cxy, 0.0))
    lmax, lmin = 0.5 * (tr + root), 0.5 * (tr - root)
    return np.where(lmax > 1e-12, 1.0 - np.maximum(lmin, 0.0) / np.maximum(lmax, 1e-12), 0.0)


@dataclass(frozen=True)
class Groups:
    """Marker group candidates at one threshold.

    Attributes
    ----------
    labels : ndarray of int32, shape (h, w)
        Group id per pixel (0: not a candidate), ids ``1..len(sizes)`` after merging.
    sizes : ndarray of int, shape (g,)
        Pixels per group (index ``id - 1``).
    r2 : ndarray, shape (g,)
        Line-fit ``R^2`` per group.
    threshold : float
    counted : int
        Groups of at least ``min_group_px`` pixels.
    """

    labels: NDArray[np.int32]
    sizes: IntArray
    r2: FloatArray
    threshold: float
    counted: int


def group_candidates(
    lap: NDArray[np.float32],
    orientation: NDArray[np.int8],
    mask: NDArray[np.bool_],
    threshold: float,
    n_orientations: int = 8,
    merge_max_px: int = 60,
    merge_min_r2: float = 0.6,
    min_group_px: int = 4,
    score: NDArray[np.float32] | None = None,
    min_score: float = 0.0,
    merge_gap_px: int = 1,
) -> Groups:
    """Sub-steps i-iii at one threshold (see the module notes)."""
    import cv2

    h, w = lap.shape
    cand = mask & (lap > threshold)
    if score is not None and min_score > 0:
        cand &= score >= min_score
    rows, cols = np.nonzero(cand)
    if rows.size == 0:
        return Groups(np.zeros((h, w), np.int32), np.zeros(0, np.int64), np.zeros(0), float(threshold), 0)
    orient = orientation[rows, cols].astype(np.int64)
    # All orientations in one labelling call: the per-orientation masks side by side,
    # separated by a blank column so that regions never join across tiles.
    tile = np.zeros((h, n_orientations * (w + 1)), dtype=np.uint8)
    tile[rows, orient * (w + 1) + cols] = 1
    _, tile_labels = cv2.connectedComponents(tile, connectivity=8, ltype=cv2.CV_32S)
    group = tile_labels[rows, orient * (w + 1) + cols].astype(np.int64)
    near: NDArray[Any] = cand.astype(np.uint8)
    if merge_gap_px > 0:
        near = cv2.dilate(near, np.ones((2 * merge_gap_px + 1,) * 2, np.uint8))
    _, blob_labels = cv2.connectedComponents(near, connectivity=8, ltype=cv2.CV_32S)
    blob = blob_labels[rows, cols].astype(np.int64)
    # Compact group ids 0..g-1 and their moments.
    ids, group = np.unique(group, return_inverse=True)
    g = ids.size
    x, y = cols.astype(float), rows.astype(float)
    moments = np.stack(
        [np.bincount(group, weights=v, minlength=g) for v in (np.ones_like(x), x, y, x * x, x * y, y * y)], axis=1
    )
    moments_list = moments.tolist()
    blob_of = np.zeros(g, dtype=np.int64)
    blob_of[group] = blob
    # Merge within blobs holding several groups (greedy, largest group first).
    parent = np.arange(g)
    order = np.argsort(blob_of * (len(x) + 1) - moments[:, 0], kind="stable")
    sorted_blobs = blob_of[order]
    starts = np.flatnonzero(np.r_[True, sorted_blobs[1:] != sorted_blobs[:-1]])
    ends = np.r_[starts[1:], order.size]
    for s, e in zip(starts, ends):
        if e - s < 2:
            continue
        members = order[s:e]
        clusters: list[int] = []
        cluster_moments: list[list[float]] = []
        for m in members.tolist():
            own = moments_list[m]
            placed = False
            for c_index, root in enumerate(clusters):
                merged = [a + b for a, b in zip(cluster_moments[c_index], own)]
                if merged[0] < merge_max_px and _line_r2_scalar(*merged) > merge_min_r2:
                    cluster_moments[c_index] = merged
                    parent[m] = root
                    placed = True
                    break
            if not placed:
                clusters.append(m)
                cluster_moments.append(list(own))
    roots, final = np.unique(parent[group], return_inverse=True)
    sizes = np.bincount(final, minlength=roots.size).astype(np.int64)
    final_moments = np.stack(
        [np.bincount(final, weights=v, minlength=roots.size) for v in (np.ones_like(x), x, y, x * x, x * y, y * y)],
        axis=1,
    )
    labels = np.zeros((h, w), dtype=np.int32)
    labels[rows, cols] = final + 1
    counted = int(np.count_nonzero(sizes >= min_group_px))
    return Groups(labels, sizes, line_r2(final_moments.astype(float)), float(threshold), counted)


def find_groups(
    lap: NDArray[np.float32],
    orientation: NDArray[np.int8],
    mask: NDArray[np.bool_],
    *,
    n_orientations: int = 8,
    merge_max_px: int = 60,
    merge_min_r2: float = 0.6,
    min_group_px: int = 4,
    min_groups: int = 2,
    max_groups: int = 5,
    iterations: int = 7,
    score: NDArray[np.float32] | None = None,
    min_score: float = 0.0,
    merge_gap_px: int = 1,
) -> Groups:
    """The threshold loop of step 4: the lowest threshold leaving 2-5 groups.

    When no threshold tried leaves ``min_groups`` to ``max_groups`` groups, the result at
    the threshold with the most groups not above ``max_groups`` is returned (possibly
    fewer than 2: a marker is then missing).
    """
    inside = lap[mask]
    if inside.size == 0:
        return group_candidates(lap, orientation, mask, np.inf, n_orientations)
    lo = float(np.percentile(inside, 80.0))
    hi = float(inside.max())
    options = dict(
        n_orientations=n_orientations,
        merge_max_px=merge_max_px,
        merge_min_r2=merge_min_r2,
        min_group_px=min_group_px,
        score=score,
        min_score=min_score,
        merge_gap_px=merge_gap_px,
    )
    best: Groups | None = None
    fallback: Groups | None = None
    for _ in range(iterations):
        tau = 0.5 * (lo + hi)
        groups = group_candidates(lap, orientation, mask, tau, **options)  # type: ignore[arg-type]
        if groups.counted > max_groups:
            lo = tau
            continue
        hi = tau
        if groups.counted >= min_groups:
            best = groups  # lower thresholds are tried next; keep the lowest that fits
        elif fallback is None or groups.counted > fallback.counted:
            fallback = groups
    if best is not None:
        return best
    if fallback is not None:
        return fallback
    return group_candidates(lap, orientation, mask, hi, **options)  # type: ignore[arg-type]
