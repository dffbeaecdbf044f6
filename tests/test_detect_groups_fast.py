"""Step 4 (marker groups): the list-based implementation against a plain image-based one."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from pm3opt.detect.groups import Groups, find_groups, group_candidates

EIGHT = np.ones((3, 3), dtype=bool)


def _r2(n, sx, sy, sxx, sxy, syy):
    """Line-fit R^2 from moments, in plain floats (as the original merge loop)."""
    n = max(n, 1.0)
    mx, my = sx / n, sy / n
    cxx, cxy, cyy = sxx / n - mx * mx, sxy / n - mx * my, syy / n - my * my
    tr = cxx + cyy
    root = max((cxx - cyy) ** 2 + 4 * cxy * cxy, 0.0) ** 0.5
    lmax, lmin = 0.5 * (tr + root), 0.5 * (tr - root)
    return 1.0 - max(lmin, 0.0) / lmax if lmax > 1e-12 else 0.0


def _moments(flat, w):
    rows, cols = np.divmod(flat, w)
    x, y = cols.astype(float), rows.astype(float)
    return [float(x.size), x.sum(), y.sum(), (x * x).sum(), (x * y).sum(), (y * y).sum()]


def reference(lap, orientation, mask, threshold, n_orientations=8, merge_max_px=60, merge_min_r2=0.6,
              min_group_px=4, score=None, min_score=0.0, merge_gap_px=1):  # fmt: skip
    """Sub-steps i-iii with per-orientation image labelling, as the module notes state them."""
    h, w = lap.shape
    cand = mask & (lap > threshold)
    if score is not None and min_score > 0:
        cand &= score >= min_score
    # ii. groups: 8-connected, one orientation at a time.
    groups = []
    for o in range(n_orientations):
        lab, count = ndimage.label(cand & (orientation == o), structure=EIGHT)
        flat_lab = lab.ravel()
        order = np.argsort(flat_lab, kind="stable")
        bounds = np.searchsorted(flat_lab[order], np.arange(1, count + 2))
        for i in range(count):
            flat = order[bounds[i] : bounds[i + 1]]
            rows, cols = np.divmod(flat, w)
            # first 2 x 2 block in the image of the orientations side by side
            first = min(zip(rows // 2, (o * (w + 1) + cols) // 2))
            groups.append((first, flat))
    groups.sort(key=lambda item: item[0])
    pixel_sets = [flat for _, flat in groups]
    # iii. regions: the candidates dilated by a (2 gap + 1) square, 8-connected.
    near = cand
    if merge_gap_px > 0:
        near = ndimage.binary_dilation(cand, structure=np.ones((2 * merge_gap_px + 1,) * 2, dtype=bool))
    region_image, _ = ndimage.label(near, structure=EIGHT)
    region = [int(region_image.ravel()[flat[0]]) for flat in pixel_sets]
    moments = [_moments(flat, w) for flat in pixel_sets]
    parent = list(range(len(pixel_sets)))
    for reg in sorted(set(region)):
        members = sorted((i for i in range(len(pixel_sets)) if region[i] == reg), key=lambda i: (-moments[i][0], i))
        clusters: list[tuple[int, list[float]]] = []
        for i in members:
            for c, (root, total) in enumerate(clusters):
                merged = [a + b for a, b in zip(total, moments[i])]
                if merged[0] < merge_max_px and _r2(*merged) > merge_min_r2:
                    clusters[c] = (root, merged)
                    parent[i] = root
                    break
            else:
                clusters.append((i, list(moments[i])))
    roots = sorted(set(parent))
    labels = np.zeros(h * w, dtype=np.int32)
    final_sets = [np.concatenate([pixel_sets[i] for i in range(len(parent)) if parent[i] == root]) for root in roots]
    for gid, flat in enumerate(final_sets, start=1):
        labels[flat] = gid
    sizes = np.array([flat.size for flat in final_sets], dtype=np.int64)
    r2 = np.array([_r2(*_moments(flat, w)) for flat in final_sets])
    counted = int(np.count_nonzero(sizes >= min_group_px))
    return Groups(labels.reshape(h, w), sizes, r2, float(threshold), counted), len(pixel_sets)


def reference_find(lap, orientation, mask, *, min_groups=2, max_groups=5, iterations=7, **options):
    """The bisection of find_groups over the reference."""
    inside = lap[mask]
    lo, hi = float(np.percentile(inside, 80.0)), float(inside.max())
    best = fallback = None
    for _ in range(iterations):
        tau = 0.5 * (lo + hi)
        groups, _ = reference(lap, orientation, mask, tau, **options)
        if groups.counted > max_groups:
            lo = tau
            continue
        hi = tau
        if groups.counted >= min_groups:
            best = groups
        elif fallback is None or groups.counted > fallback.counted:
            fallback = groups
    return best or fallback or reference(lap, orientation, mask, hi, **options)[0]


def assert_same(fast: Groups, ref: Groups) -> None:
    assert fast.labels.dtype == np.int32 and fast.labels.shape == ref.labels.shape
    np.testing.assert_array_equal(fast.labels, ref.labels)
    np.testing.assert_array_equal(fast.sizes, ref.sizes)
    np.testing.assert_allclose(fast.r2, ref.r2, rtol=0, atol=1e-12)
    assert fast.threshold == ref.threshold
    assert fast.counted == ref.counted


def synthetic(seed, h=70, w=90, n_orientations=8):
    """Noise, a few line-like ridges with a consistent orientation (some flips), a ring mask."""
    rng = np.random.default_rng(seed)
    lap = (0.6 * rng.random((h, w))).astype(np.float32)
    orientation = rng.integers(0, n_orientations, (h, w)).astype(np.int8)
    for _ in range(4):
        r0, c0 = rng.uniform(10, h - 10), rng.uniform(10, w - 10)
        angle = rng.uniform(0, np.pi)
        t = np.arange(-rng.integers(6, 25), rng.integers(6, 25))
        rr = np.clip(np.round(r0 + t * np.sin(angle)).astype(int), 0, h - 1)
        cc = np.clip(np.round(c0 + t * np.cos(angle)).astype(int), 0, w - 1)
        o = int(angle / np.pi * n_orientations) % n_orientations
        for dr in (0, 1):
            lap[np.clip(rr + dr, 0, h - 1), cc] += rng.uniform(0.5, 1.0)
            orientation[np.clip(rr + dr, 0, h - 1), cc] = o
        flip = rng.random(rr.size) < 0.2  # the template orientation is noisy along a bar
        orientation[rr[flip], cc[flip]] = (o + 1) % n_orientations
    yy, xx = np.mgrid[:h, :w]
    radius = np.hypot(yy - h / 2, xx - w / 2)
    mask = (radius < 0.48 * min(h, w) + 15) & (radius > 3)
    score = rng.random((h, w)).astype(np.float32)
    return lap, orientation, mask, score


CASES = [(seed, gap) for seed in range(4) for gap in (0, 1)]


@pytest.mark.parametrize(("seed", "gap"), CASES)
def test_group_candidates_equal_the_reference(seed, gap):
    lap, orientation, mask, score = synthetic(seed)
    merged_somewhere = False
    for q in (0.55, 0.7, 0.8, 0.9, 0.97):
        tau = float(np.quantile(lap[mask], q))
        for options in (dict(), dict(merge_max_px=15, min_group_px=3), dict(score=score, min_score=0.3)):
            fast = group_candidates(lap, orientation, mask, tau, merge_gap_px=gap, **options)
            ref, n_before = reference(lap, orientation, mask, tau, merge_gap_px=gap, **options)
            assert_same(fast, ref)
            merged_somewhere |= ref.sizes.size < n_before
    assert merged_somewhere  # the inputs exercise the merge


@pytest.mark.parametrize(("seed", "gap"), CASES)
def test_find_groups_equals_the_reference(seed, gap):
    lap, orientation, mask, score = synthetic(seed)
    options = dict(merge_gap_px=gap, score=score, min_score=0.2, min_group_px=5)
    assert_same(find_groups(lap, orientation, mask, **options), reference_find(lap, orientation, mask, **options))


def test_ids_follow_the_blocks_of_the_orientation_tiles():
    # (1, 1) is in the first 2 x 2 block of the image, (0, 8) in a later block of the same
    # block row: the block order, not the raster order, numbers the groups ...
    lap = np.zeros((6, 10), np.float32)
    lap[1, 1] = lap[0, 8] = 1.0
    orientation = np.zeros((6, 10), np.int8)
    mask = np.ones((6, 10), bool)
    groups = group_candidates(lap, orientation, mask, 0.5, merge_gap_px=0)
    assert groups.labels[1, 1] == 1 and groups.labels[0, 8] == 2
    # ... in the image of the orientations side by side (orientation 1 starts at column 11),
    orientation[1, 1] = 1
    groups = group_candidates(lap, orientation, mask, 0.5, merge_gap_px=0)
    assert groups.labels[0, 8] == 1 and groups.labels[1, 1] == 2
    # ... and block rows come first.
    lap[1, 1], lap[2, 0] = 0.0, 1.0
    groups = group_candidates(lap, orientation, mask, 0.5, merge_gap_px=0)
    assert groups.labels[0, 8] == 1 and groups.labels[2, 0] == 2


@pytest.mark.parametrize("seed", range(3))
def test_ids_are_those_of_opencv_on_the_tiled_image(seed):
    """The numbering of the implementation before (OpenCV on the tiled image), unmerged."""
    cv2 = pytest.importorskip("cv2")
    lap, orientation, mask, _ = synthetic(seed, h=57, w=75)
    h, w = lap.shape
    tau = float(np.quantile(lap[mask], 0.85))
    rows, cols = np.nonzero(mask & (lap > tau))
    tiled = orientation[rows, cols].astype(np.int64) * (w + 1) + cols
    tile = np.zeros((h, 8 * (w + 1)), np.uint8)
    tile[rows, tiled] = 1
    _, tile_labels = cv2.connectedComponents(tile, connectivity=8, ltype=cv2.CV_32S)
    expected = np.zeros((h, w), np.int32)
    expected[rows, cols] = np.unique(tile_labels[rows, tiled], return_inverse=True)[1] + 1
    groups = group_candidates(lap, orientation, mask, tau, merge_max_px=0)  # nothing merges
    np.testing.assert_array_equal(groups.labels, expected)


def test_no_candidates():
    lap, orientation, mask, _ = synthetic(7)
    fast = group_candidates(lap, orientation, mask, float(lap.max()) + 1.0)
    assert fast.sizes.size == 0 and fast.r2.size == 0 and fast.counted == 0 and not fast.labels.any()
    assert_same(fast, reference(lap, orientation, mask, float(lap.max()) + 1.0)[0])
    empty = find_groups(lap, orientation, np.zeros_like(mask))
    assert empty.sizes.size == 0 and not empty.labels.any() and empty.threshold == np.inf


def test_one_pixel():
    lap = np.zeros((9, 11), np.float32)
    lap[4, 7] = 2.0
    orientation = np.full((9, 11), 3, np.int8)
    fast = group_candidates(lap, orientation, np.ones((9, 11), bool), 1.0)
    assert fast.sizes.tolist() == [1] and fast.labels[4, 7] == 1 and fast.labels.sum() == 1
    assert fast.r2.tolist() == [0.0] and fast.counted == 0
    assert_same(fast, reference(lap, orientation, np.ones((9, 11), bool), 1.0)[0])


@pytest.mark.parametrize("gap", [0, 1, 2])
@pytest.mark.parametrize("constant", [True, False])
def test_all_pixels(gap, constant):
    rng = np.random.default_rng(5)
    lap = rng.random((23, 31)).astype(np.float32)
    orientation = np.zeros((23, 31), np.int8) if constant else rng.integers(0, 8, (23, 31)).astype(np.int8)
    mask = np.ones((23, 31), bool)
    for max_px in (60, 10_000):
        options = dict(merge_max_px=max_px, merge_min_r2=0.0, merge_gap_px=gap)
        fast = group_candidates(lap, orientation, mask, -np.inf, **options)
        ref, _ = reference(lap, orientation, mask, -np.inf, **options)
        assert_same(fast, ref)
        assert fast.sizes.sum() == lap.size
    if constant:
        assert fast.sizes.tolist() == [lap.size]  # one group: every pixel
