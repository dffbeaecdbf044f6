"""The first pass's helpers written for speed (issue 16) against the plain formulas they replace."""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.special import ndtr

from pm3opt.detect.endpoints import EDGE_WIDTHS_PX, _fit_edge, _smooth_along, _weighted_cov, median
from pm3opt.detect.groups import _strong_components


def test_the_strong_components_equal_scipys_public_function():
    rng = np.random.default_rng(0)
    for _ in range(30):
        n = int(rng.integers(2, 200))
        pairs = rng.integers(0, n, (int(rng.integers(0, 3 * n)), 2))
        pairs = np.unique(np.sort(pairs[pairs[:, 0] != pairs[:, 1]], axis=1), axis=0)
        both = np.concatenate([pairs, pairs[:, ::-1]])  # symmetric, each edge listed once per row
        graph = csr_matrix((np.ones(len(both)), (both[:, 0], both[:, 1])), shape=(n, n))
        graph.sort_indices()
        expected = connected_components(graph, directed=True, connection="strong")[1]
        got = _strong_components(graph.indices.astype(np.int32), graph.indptr.astype(np.int32))
        np.testing.assert_array_equal(got, expected)


def test_the_weighted_covariance_and_the_median_equal_numpys():
    rng = np.random.default_rng(1)
    for _ in range(50):
        k = int(rng.integers(3, 90))
        xy, w = rng.integers(0, 200, (2, k)).astype(float), rng.uniform(1e-6, 5.0, k)
        np.testing.assert_allclose(_weighted_cov(xy, w), np.cov(xy, aweights=w), rtol=1e-13, atol=1e-9)
        values = rng.normal(size=k)
        assert median(values) == np.median(values) and median(values[1:]) == np.median(values[1:])
    values[0] = np.nan
    assert np.isnan(median(values))


def _fit_edge_loop(t, profile, t_start, direction, window_px=6.0, search_px=3.0):
    """The blurred-step end fit as first written: one width after the other."""
    near = np.abs(t - t_start) <= window_px
    if near.sum() < 12:
        return t_start
    tt, pp = t[near], profile[near]
    t_e = t_start + np.arange(-search_px, search_px + 1e-4, 0.1)
    best_t, best_cost = t_start, np.inf
    for s in EDGE_WIDTHS_PX:
        phi = ndtr(direction * (t_e[:, None] - tt[None, :]) / s)
        n = tt.size
        sx, sy = phi.sum(axis=1), pp.sum()
        sxx, sxy = np.sum(phi * phi, axis=1), phi @ pp
        det = n * sxx - sx * sx
        amp = np.where(det > 1e-12, (n * sxy - sx * sy) / np.maximum(det, 1e-12), 0.0)
        off = (sy - amp * sx) / n
        cost = np.where(amp > 0, np.sum((pp[None, :] - off[:, None] - amp[:, None] * phi) ** 2, axis=1), np.inf)
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best_cost, best_t = float(cost[k]), float(t_e[k])
    return best_t


def test_the_edge_fit_over_both_widths_at_once_equals_the_loop():
    rng = np.random.default_rng(2)
    t = np.arange(-20.0, 20.01, 0.25)
    for _ in range(40):
        edge, blur = rng.uniform(-4, 4), rng.uniform(0.5, 1.5)
        profile = 0.3 * ndtr((edge - t) / blur) + rng.normal(0, rng.choice([0.01, 0.1, 1.0]), t.size)
        for direction in (-1, 1):
            start = float(edge + rng.uniform(-1, 1))
            assert _fit_edge(t, profile, start, direction) == _fit_edge_loop(t, profile, start, direction)
    assert _fit_edge(t, -np.abs(t), 0.0, 1) == _fit_edge_loop(t, -np.abs(t), 0.0, 1)  # no rising edge


def test_the_along_smoothing_equals_edge_padding_and_convolution():
    rng = np.random.default_rng(3)
    p = rng.normal(size=157)
    sigma = 3.0 / 0.25
    taps = np.arange(-3 * int(sigma), 3 * int(sigma) + 1)
    kernel = np.exp(-0.5 * (taps / sigma) ** 2)
    kernel /= kernel.sum()
    expected = np.convolve(np.pad(p, len(taps) // 2, mode="edge"), kernel, mode="valid")
    np.testing.assert_array_equal(_smooth_along(p, 0.25, 3.0), expected)


def test_the_percentile_equals_numpys_linear_method():
    from pm3opt.detect.groups import percentile

    rng = np.random.default_rng(4)
    for dtype in (np.float32, np.float64):
        for _ in range(400):
            n = int(rng.integers(1, 400))
            q = float(rng.choice([80.0, 0.0, 100.0, rng.uniform(0, 100)]))
            values = rng.normal(size=n).astype(dtype)
            if rng.random() < 0.3:
                values = np.round(values, 1)  # ties
            if rng.random() < 0.05:
                values[rng.integers(0, n)] = np.nan
            expected = np.percentile(values, q)
            got = percentile(values.copy(), q)
            assert got == expected or (np.isnan(got) and np.isnan(expected)), (n, q)
