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

Implementation notes
--------------------
The "connected region of candidates, gaps of ``merge_gap_px`` bridged" is the
8-connected region of the candidate mask dilated by a square of side
``2 merge_gap_px + 1``: candidates chained at Chebyshev distance at most
``r = 2 merge_gap_px + 1``. The merge within a region visits its groups by decreasing
size (ties: by id) and adds each to the first earlier cluster it fits, else starts a
cluster.

Ids: before merging, groups are numbered in the scan order (rows, then columns) of the
2 x 2 pixel blocks of the image that holds the orientations side by side (orientation
``o`` in columns ``o (w + 1)`` to ``o (w + 1) + w - 1``), each group by its first block:
the order in which OpenCV's block-based labelling of that image, which this module used
before, numbers them. A merged group takes the place of its first member (the largest),
and the ids ``1..g`` follow that order.

Only the candidates are handled, as a list: groups and regions are the connected
components of one graph (:func:`scipy.sparse.csgraph.connected_components`) with a node
per candidate for its group, linked to its 8-neighbours of the same orientation, and a
node per candidate for its region, linked to the candidates at Chebyshev distance
``1..r``. Every threshold :func:`find_groups` tries lies above the 80th percentile, so it
lists the pixels above it once and selects each threshold's candidates among them.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

try:  # the compiled kernel of connected_components(connection="strong"), see _strong_components
    from scipy.sparse.csgraph._traversal import _connected_components_directed as _KERNEL
except ImportError:  # pragma: no cover - another scipy layout: the public function
    _KERNEL = None

__all__ = ["Groups", "find_groups", "group_candidates", "line_r2"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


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


@dataclass(frozen=True)
class _Pixels:
    """The pixels that may become candidates, with what :func:`_group` needs of them.

    Attributes
    ----------
    shape : tuple of int
        ``(h, w)`` of the images.
    index : ndarray of int, shape (n,)
        Flat image index per pixel, in the block scan order of the module notes.
    lap : ndarray of float32, shape (n,)
        Laplacian per pixel.
    coords : ndarray, shape (n, 6)
        ``1, x, y, x^2, xy, y^2`` per pixel (``x`` the column, ``y`` the row).
    at : ndarray of int, shape (n,)
        Flat index per pixel in an image padded by ``r`` on each side.
    steps : ndarray of int, shape (k,)
        Offsets in the padded image to the ``k = (2 r + 1)^2 - 1`` pixels at Chebyshev
        distance ``1..r``.
    near_group : ndarray of int32, shape (n, 8)
        Per pixel, its 8-neighbours with the same orientation, as positions in ``index``
        (``n``: none).
    eights, ks : ndarray of int32, shape (n + 1,)
        ``0, 8, 16, ...`` and ``0, k, 2 k, ...``: row starts in the graph of :func:`_group`.
    node : ndarray of int32, shape ((h + 2 r) (w + 2 r),)
        Scratch image of graph nodes, 0 between the calls of :func:`_group`.
    """

    shape: tuple[int, int]
    index: IntArray
    lap: NDArray[np.float32]
    coords: FloatArray
    at: IntArray
    steps: IntArray
    near_group: NDArray[np.int32]
    eights: NDArray[np.int32]
    ks: NDArray[np.int32]
    node: NDArray[np.int32]


@dataclass(frozen=True)
class _Grouping:
    """Sub-steps i-iii at one threshold, before any image is made.

    Attributes
    ----------
    threshold : float
    active : ndarray of int, shape (m,)
        The candidates, as positions in :attr:`_Pixels.index` (increasing).
    group : ndarray of int, shape (m,)
        Group before merging per candidate, ``0..g-1`` in the order of the module notes.
    g : int
        Number of groups before merging.
    merges : ndarray of int, shape (j, 2)
        ``(group, root)``: the group is merged into the root (a group not merged).
    counted : int
    """

    threshold: float
    active: IntArray
    group: IntArray
    g: int
    merges: IntArray
    counted: int


@functools.cache
def _square(r: int) -> tuple[IntArray, IntArray, IntArray]:
    """Offsets (rows, columns) to the pixels at Chebyshev distance ``1..r``; those at 1."""
    d_row, d_col = np.divmod(np.arange((2 * r + 1) ** 2), 2 * r + 1)
    keep = (d_row != r) | (d_col != r)
    d_row, d_col = d_row[keep] - r, d_col[keep] - r
    eight = np.flatnonzero(np.maximum(abs(d_row), abs(d_col)) == 1)
    for a in (d_row, d_col, eight):
        a.setflags(write=False)
    return d_row, d_col, eight


def _pixels(
    lap: NDArray[np.float32],
    orientation: NDArray[np.int8],
    candidates: NDArray[np.bool_],
    n_orientations: int,
    merge_gap_px: int,
) -> _Pixels:
    """List the pixels of ``candidates`` (a mask) for :func:`_group`."""
    h, w = lap.shape
    flat = np.flatnonzero(candidates)
    rows, cols = np.divmod(flat, w)
    orient = orientation.ravel()[flat]
    # Block scan order of the module notes; the pixels of a block (one group) in any order.
    block = (rows // 2) * (n_orientations * (w + 1)) + (orient.astype(np.intp) * (w + 1) + cols) // 2
    order = np.argsort(block, kind="stable")
    flat, rows, cols, orient = flat[order], rows[order], cols[order], orient[order]
    n = flat.size
    r = 2 * max(merge_gap_px, 0) + 1
    width = w + 2 * r
    d_row, d_col, eight = _square(r)
    steps = d_row * width + d_col
    at = (rows + r) * width + cols + r
    # 8-neighbours with the same orientation, by look-up in a padded image of positions.
    position = np.full((h + 2 * r) * width, n, dtype=np.int32)
    position[at] = np.arange(n, dtype=np.int32)
    near = np.take(position, at[:, None] + steps[eight])
    same = np.take(np.append(orient, orient[:1]), near) == orient[:, None]  # (n stays n)
    x, y = cols.astype(float), rows.astype(float)
    return _Pixels(
        shape=(h, w),
        index=flat,
        lap=lap.ravel()[flat],
        coords=np.stack([np.ones(n), x, y, x * x, x * y, y * y], axis=1),
        at=at,
        steps=steps,
        near_group=np.where(same, near, np.int32(n)),
        eights=np.arange(0, 8 * n + 1, 8, dtype=np.int32),
        ks=np.arange(0, steps.size * n + 1, steps.size, dtype=np.int32),
        node=np.zeros(position.size, dtype=np.int32),
    )


def _group(
    pixels: _Pixels,
    threshold: float,
    merge_max_px: int,
    merge_min_r2: float,
    min_group_px: int,
) -> _Grouping:
    """Sub-steps i-iii at one threshold, the candidates taken among the listed pixels."""
    active = np.flatnonzero(pixels.lap > threshold)
    m = active.size
    if m == 0:
        empty = np.zeros(0, dtype=np.int64)
        return _Grouping(float(threshold), empty, empty, 0, np.zeros((0, 2), dtype=np.int64), 0)
    # The graph of the module notes: node 0 stands for every missing neighbour and has no
    # edges; nodes 1..m are the groups of the candidates, m + 1..2 m their regions. The
    # rows list 8 resp. k neighbours, one after the other in `indices`. The graph is
    # symmetric: its strong components are its connected components (scipy finds them
    # without the transpose its weak components need). No row may list a node twice:
    # scipy's strong components can then loop forever (scipy 1.17). Distinct offsets
    # give distinct nodes, and node 0, numbered first, is never visited again.
    k = pixels.steps.size
    indices = np.empty(m * (8 + k), dtype=np.int32)
    renumber = np.zeros(pixels.index.size + 1, dtype=np.int32)
    renumber[active] = np.arange(1, m + 1, dtype=np.int32)
    np.take(renumber, pixels.near_group[active], out=indices[: 8 * m].reshape(m, 8), mode="clip")
    at = pixels.at[active]
    node = pixels.node
    node[at] = renumber[active] + m
    np.take(node, at[:, None] + pixels.steps, out=indices[8 * m :].reshape(m, k), mode="clip")
    node[at] = 0
    indptr = np.empty(2 * m + 2, dtype=np.int32)
    indptr[0] = 0
    indptr[1 : m + 2] = pixels.eights[: m + 1]
    indptr[m + 2 :] = pixels.ks[1 : m + 1] + 8 * m
    component = _strong_components(indices, indptr)
    # scipy numbers the components in the order of their first node (checked): node 0
    # has 0 and the groups come next, in the order of their first candidate.
    group = component[1 : m + 1].astype(np.int64) - 1
    highest = np.maximum.accumulate(group)
    if group[0] == 0 and np.all(highest[1:] - highest[:-1] <= 1):
        g = int(highest[-1]) + 1
    else:
        _, first, group = np.unique(group, return_index=True, return_inverse=True)
        g = first.size
        rank = np.empty(g, dtype=np.int64)
        rank[np.argsort(first)] = np.arange(g)
        group = rank[group]
    sizes = np.bincount(group, minlength=g)
    region_of = np.empty(g, dtype=np.int64)
    region_of[group] = component[m + 1 :]
    shared = np.bincount(region_of)[region_of] >= 2
    counted = int(np.count_nonzero(sizes >= min_group_px))
    if not shared.any():
        return _Grouping(float(threshold), active, group, g, np.zeros((0, 2), dtype=np.int64), counted)
    # Merge within the regions holding several groups: by region, then decreasing size.
    members = np.flatnonzero(shared)
    members = members[np.argsort(region_of[members] * (m + 1) - sizes[members], kind="stable")]
    moments = _moments(pixels, active, group, g).tolist()
    merges, merged_sizes = _merge(members.tolist(), region_of[members].tolist(), moments, merge_max_px, merge_min_r2)
    counted += sum(n >= min_group_px for n in merged_sizes) - int(np.count_nonzero(sizes[members] >= min_group_px))
    return _Grouping(float(threshold), active, group, g, np.array(merges, dtype=np.int64).reshape(-1, 2), counted)


def _strong_components(indices: NDArray[np.int32], indptr: NDArray[np.int32]) -> NDArray[np.int32]:
    """Component label per node of the graph given in CSR form (``indices``, ``indptr``,
    int32): scipy's ``connected_components(directed=True, connection="strong")``. Its compiled
    kernel is called directly where scipy has it under the expected name (the same labels,
    without the public function's per-call conversions, about half its time at these sizes;
    ``tests/test_detect_speed.py`` holds the two equal), else the public function."""
    n = indptr.size - 1
    if _KERNEL is not None:
        labels = np.full(n, -9999, dtype=np.int32)  # scipy's NULL_IDX, as the public function fills it
        try:
            _KERNEL(indices, indptr, labels)
            return labels
        except (TypeError, ValueError):
            pass
    graph = csr_matrix((np.ones(indices.size), indices, indptr), shape=(n, n))
    return np.asarray(connected_components(graph, directed=True, connection="strong")[1], dtype=np.int32)


def _moments(pixels: _Pixels, active: IntArray, group: IntArray, g: int) -> FloatArray:
    """Moments ``(n, sum x, sum y, sum x^2, sum xy, sum y^2)`` per group, shape (g, 6).

    Sums of integers below ``2^53``: exact, whatever the order of the additions.
    """
    slot = (group[:, None] * 6 + np.arange(6)).ravel()
    sums = np.bincount(slot, weights=pixels.coords[active].ravel(), minlength=6 * g)
    return sums.astype(np.float64, copy=False).reshape(g, 6)


def _merge(
    members: list[int],
    regions: list[int],
    moments: list[list[float]],
    merge_max_px: int,
    merge_min_r2: float,
) -> tuple[list[tuple[int, int]], list[float]]:
    """The greedy merge of sub-step iii.

    Parameters
    ----------
    members : list of int
        Groups, sorted by region, then by decreasing size (ties: by id).
    regions : list of int
        Region per member.
    moments : list of list of float
        Moments per group (see :func:`line_r2`).
    merge_max_px, merge_min_r2
        As in :func:`group_candidates`.

    Returns
    -------
    merges : list of (int, int)
        ``(group, root)``: the group is merged into the root (a member not merged).
    sizes : list of float
        Pixels per cluster (one per root).
    """
    merges: list[tuple[int, int]] = []
    sizes: list[float] = []
    current = -1
    roots: list[int] = []
    sums: list[list[float]] = []
    for member, region in zip(members, regions):
        if region != current:
            sizes += [s[0] for s in sums]
            current, roots, sums = region, [], []
        own = moments[member]
        n0, sx0, sy0, sxx0, sxy0, syy0 = own
        for c, root in enumerate(roots):
            n, sx, sy, sxx, sxy, syy = sums[c]
            n += n0
            if n >= merge_max_px:
                continue
            sx += sx0
            sy += sy0
            sxx += sxx0
            sxy += sxy0
            syy += syy0
            # line_r2 of the merged moments, in plain floats (the same operations).
            mx, my = sx / n, sy / n
            cxx, cxy, cyy = sxx / n - mx * mx, sxy / n - mx * my, syy / n - my * my
            tr = cxx + cyy
            spread = max((cxx - cyy) ** 2 + 4 * cxy * cxy, 0.0) ** 0.5
            lmax, lmin = 0.5 * (tr + spread), 0.5 * (tr - spread)
            if (1.0 - max(lmin, 0.0) / lmax if lmax > 1e-12 else 0.0) > merge_min_r2:
                sums[c] = [n, sx, sy, sxx, sxy, syy]
                merges.append((member, root))
                break
        else:
            roots.append(member)
            sums.append(own)
    sizes += [s[0] for s in sums]
    return merges, sizes


def _result(pixels: _Pixels, grouping: _Grouping) -> Groups:
    """The :class:`Groups` of a grouping: label image, ids ``1..g`` and line fits."""
    h, w = pixels.shape
    labels = np.zeros(h * w, dtype=np.int32)
    if grouping.active.size == 0:
        return Groups(labels.reshape(h, w), np.zeros(0, np.int64), np.zeros(0), grouping.threshold, 0)
    parent = np.arange(grouping.g)
    parent[grouping.merges[:, 0]] = grouping.merges[:, 1]
    is_root = np.zeros(grouping.g, dtype=bool)
    is_root[parent] = True
    final = (np.cumsum(is_root) - 1)[parent][grouping.group]  # ids in the order of the roots
    g = int(np.count_nonzero(is_root))
    sizes = np.bincount(final, minlength=g).astype(np.int64)
    labels[pixels.index[grouping.active]] = final + 1
    r2 = line_r2(_moments(pixels, grouping.active, final, g))
    return Groups(labels.reshape(h, w), sizes, r2, grouping.threshold, grouping.counted)


def _candidates(
    lap: NDArray[np.float32],
    mask: NDArray[np.bool_],
    threshold: float,
    score: NDArray[np.float32] | None,
    min_score: float,
) -> NDArray[np.bool_]:
    """Sub-step i: the candidate mask at one threshold."""
    cand = mask & (lap > threshold)
    if score is not None and min_score > 0:
        cand &= score >= min_score
    return cand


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
    """Sub-steps i-iii at one threshold (see the module notes).

    Parameters
    ----------
    lap : ndarray of float32, shape (h, w)
        Laplacian image ``-nabla^2 a`` (step 2).
    orientation : ndarray of int8, shape (h, w)
        Template orientation index per pixel, ``0..n_orientations-1`` (step 3).
    mask : ndarray of bool, shape (h, w)
        The ROI.
    threshold : float
        ``tau``: candidates have ``lap > tau``.
    n_orientations : int
        Number of template orientations.
    merge_max_px : int
        Merged groups have fewer pixels than this.
    merge_min_r2 : float
        Merged groups have a line fit ``R^2`` above this.
    min_group_px : int
        Groups of at least this many pixels are counted.
    score : ndarray of float32, shape (h, w), optional
        Template score; with ``min_score > 0``, candidates have ``score >= min_score``.
    min_score : float
        See ``score``.
    merge_gap_px : int
        Gaps bridged in the regions within which groups merge.

    Returns
    -------
    Groups
    """
    cand = _candidates(lap, mask, threshold, score, min_score)
    pixels = _pixels(lap, orientation, cand, n_orientations, merge_gap_px)
    return _result(pixels, _group(pixels, threshold, merge_max_px, merge_min_r2, min_group_px))


def percentile(values: NDArray[np.floating], q: float) -> float:
    """``np.percentile(values, q)`` of a 1-D array (its default "linear" method, the same
    value: the same order statistics and the same interpolation in the array's dtype, NaN
    where ``values`` holds one), by one partition instead of numpy's four (a fifth of the time
    on the ROI's 25 000 pixels). ``values`` is partitioned in place."""
    n = values.size
    if n == 0:
        return float(np.percentile(values, q))
    virtual = (n - 1) * (q / 100.0)
    below = min(max(math.floor(virtual), 0), n - 1)
    gamma = virtual - below
    values.partition(below)
    a = values[below]
    b = values[below + 1 :].min() if below < n - 1 else a  # NaN, if any, sorts after `below`
    if np.isnan(a) or np.isnan(b):
        return float("nan")
    diff = b - a
    return float(b - diff * (1 - gamma) if gamma >= 0.5 else a + diff * gamma)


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
    fewer than 2: a marker is then missing). ``iterations`` is the number of bisection
    steps; the other parameters are those of :func:`group_candidates`.
    """
    inside = lap[mask]
    if inside.size == 0:
        return group_candidates(lap, orientation, mask, np.inf, n_orientations)
    hi = float(inside.max())
    lo = percentile(inside, 80.0)
    # Every threshold tried is at least lo: list the candidates at lo once.
    pixels = _pixels(lap, orientation, _candidates(lap, mask, lo, score, min_score), n_orientations, merge_gap_px)
    best: _Grouping | None = None
    fallback: _Grouping | None = None
    for _ in range(iterations):
        tau = 0.5 * (lo + hi)
        grouping = _group(pixels, tau, merge_max_px, merge_min_r2, min_group_px)
        if grouping.counted > max_groups:
            lo = tau
            continue
        hi = tau
        if grouping.counted >= min_groups:
            best = grouping  # lower thresholds are tried next; keep the lowest that fits
        elif fallback is None or grouping.counted > fallback.counted:
            fallback = grouping
    if best is not None:
        return _result(pixels, best)
    if fallback is not None:
        return _result(pixels, fallback)
    return _result(pixels, _group(pixels, hi, merge_max_px, merge_min_r2, min_group_px))
