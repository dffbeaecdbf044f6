"""Fourth round: the end refinement by a model fitted to the raw attenuation image."""

from __future__ import annotations

import numpy as np

from pm3opt.detect import DetectorSettings, identify_endpoints
from pm3opt.detect.rawfit import bar_and_jacobian, refine_raw
from pm3opt.geometry import Geometry
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, Anatomy, ImageSettings, render_projection

TRUE_BAR = np.array([10.3, 12.7, 38.1, 25.4, np.log(0.5), np.log(0.8), 0.4])


def _image(params: list[np.ndarray], shape=(40, 52)) -> np.ndarray:
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    img = 0.3 + 0.01 * xx - 0.02 * yy + 1e-4 * xx * yy  # a smooth, sloped background
    for p in params:
        img = img + bar_and_jacobian(p, xx.ravel(), yy.ravel())[0].reshape(shape)
    return img


def test_the_analytic_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 40, 300), rng.uniform(0, 30, 300)
    _, jac = bar_and_jacobian(TRUE_BAR, x, y)
    step = 1e-6 * np.eye(7)
    numeric = np.stack([(bar_and_jacobian(TRUE_BAR + e, x, y)[0] - bar_and_jacobian(TRUE_BAR - e, x, y)[0]) / 2e-6
                        for e in step], axis=1)  # fmt: skip
    np.testing.assert_allclose(jac, numeric, atol=1e-7)


def test_a_noise_free_bar_on_a_sloped_background_is_recovered_from_ends_a_pixel_off():
    start = TRUE_BAR[:4].reshape(1, 2, 2) + np.array([[[0.9, -0.6], [-0.8, 0.7]]])
    fit = refine_raw(_image([TRUE_BAR]), start)
    assert fit.ok
    np.testing.assert_allclose(fit.ends_px[0], TRUE_BAR[:4].reshape(2, 2), atol=0.02)
    assert np.all(fit.sd_px < 0.01)


def test_the_gauss_newton_sd_matches_the_spread_over_noise_draws():
    rng = np.random.default_rng(1)
    clean = _image([TRUE_BAR])
    ends, sds = [], []
    for _ in range(60):
        fit = refine_raw(clean + rng.normal(0, 0.08, clean.shape), TRUE_BAR[:4].reshape(1, 2, 2))
        assert fit.ok
        ends.append(fit.ends_px[0])
        sds.append(fit.sd_px[0])
    spread, predicted = np.std(ends, axis=0), np.median(sds, axis=0)
    assert np.all(spread / predicted > 0.6) and np.all(spread / predicted < 1.6)
    assert np.all(np.abs(np.mean(ends, axis=0) - TRUE_BAR[:4].reshape(2, 2)) < 3 * spread / np.sqrt(60) + 0.01)


def test_two_crossing_bars_are_fitted_together():
    other = np.array([12.0, 30.0, 40.0, 8.0, np.log(0.5), np.log(0.8), 0.0])
    truth = np.stack([TRUE_BAR[:4].reshape(2, 2), other[:4].reshape(2, 2)])
    fit = refine_raw(_image([TRUE_BAR, other]), truth + 0.5)
    assert fit.ok
    np.testing.assert_allclose(fit.ends_px, truth, atol=0.03)


def test_a_fit_that_runs_away_is_refused_and_the_start_kept():
    start = TRUE_BAR[:4].reshape(1, 2, 2) + np.array([[[0.9, -0.6], [-0.8, 0.7]]])
    flat = np.zeros((40, 52))  # no marker at all: nothing to fit
    fit = refine_raw(flat + np.random.default_rng(2).normal(0, 0.05, flat.shape), start, max_move_px=0.5)
    assert not fit.ok
    np.testing.assert_array_equal(fit.ends_px, start)
    assert np.all(np.isnan(fit.sd_px))


def test_the_detector_with_the_raw_fit_finds_the_markers_of_a_projection():
    geometry = Geometry()
    image = render_projection(geometry, TWO_MARKER_REFERENCE_MM, 30.0, anatomy=Anatomy.near_markers(3),
                              settings=ImageSettings(), rng=np.random.default_rng(3))  # fmt: skip
    truth = geometry.project(TWO_MARKER_REFERENCE_MM, 30.0)
    det = identify_endpoints(image, geometry, TWO_MARKER_REFERENCE_MM, 30.0, DetectorSettings(raw_fit=True))
    assert det.found.all()
    assert np.max(np.abs(det.pixels - truth)) < 1.0


def test_the_second_pass_takes_its_final_ends_and_sd_from_the_raw_fit():
    from pm3opt.detect.tracking import ReidentifySettings, reidentify_image

    geometry = Geometry()
    image = render_projection(geometry, TWO_MARKER_REFERENCE_MM, 30.0, anatomy=Anatomy.near_markers(4),
                              settings=ImageSettings(), rng=np.random.default_rng(4))  # fmt: skip
    truth = geometry.project(TWO_MARKER_REFERENCE_MM, 30.0)
    with_fit = reidentify_image(image, truth + 0.8, first_px=truth + 0.8)
    without = reidentify_image(image, truth + 0.8, first_px=truth + 0.8, settings=ReidentifySettings(raw_fit=False))
    assert np.max(np.abs(with_fit.pixels - truth)) < 1.0
    assert np.all(np.isfinite(with_fit.sd_px)) and np.all(with_fit.sd_px < 1.0)
    np.testing.assert_array_equal(with_fit.ridge_sd_px, without.sd_px)  # the confidence's input is unchanged
    assert not np.allclose(with_fit.sd_px, without.sd_px)


def test_the_fit_gives_the_ends_of_the_reference_implementation_on_saved_windows():
    """16 windows (one of two touching markers, two refused fits) of the benchmark's arc
    (``benchmarks/bench_detect.py``'s frames, the project's own simulator), with the ends,
    sd and acceptance the fit gave before its speed-up (``tests/data/rawfit_reference.npz``):
    the faster evaluation must agree to rounding."""
    from pathlib import Path

    saved = np.load(Path(__file__).parent / "data" / "rawfit_reference.npz")
    n_cases = sum(1 for name in saved.files if name.startswith("att"))
    assert n_cases == 16
    for k in range(n_cases):
        fit = refine_raw(saved[f"att{k}"], saved[f"start{k}"], intensity=saved[f"int{k}"])
        assert fit.ok == bool(saved[f"ok{k}"])
        np.testing.assert_allclose(fit.ends_px, saved[f"ends{k}"], atol=1e-3, rtol=0)
        np.testing.assert_allclose(fit.sd_px, saved[f"sd{k}"], rtol=1e-3, atol=1e-6)


def test_the_fast_bar_agrees_with_a_direct_evaluation_of_the_model():
    """The model against a plain evaluation of the formula of the module notes."""
    from scipy.special import ndtr

    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 50, 400), rng.uniform(0, 40, 400)
    x0, y0, x1, y1, log_a, log_s, b = TRUE_BAR
    length = np.hypot(x1 - x0, y1 - y0)
    u = np.array([x1 - x0, y1 - y0]) / length
    t = (x - x0) * u[0] + (y - y0) * u[1]
    e = (y - y0) * u[0] - (x - x0) * u[1] - 4 * b * (t / length) * (1 - t / length)
    s = np.exp(log_s)
    direct = np.exp(log_a) * np.exp(-(e**2) / (2 * s**2)) * (ndtr(t / s) - ndtr((t - length) / s))
    np.testing.assert_allclose(bar_and_jacobian(TRUE_BAR, x, y)[0], direct, rtol=1e-12, atol=1e-15)


def test_the_fit_window_helpers_equal_the_plain_formulas():
    """The window's background basis and median weight (written for speed) against the powers
    ``X^i Y^k`` and ``np.median``: equal."""
    from pm3opt.detect.endpoints import median
    from pm3opt.detect.joint import _pixels_near
    from pm3opt.detect.rawfit import _background_basis

    rng = np.random.default_rng(6)
    for _ in range(40):
        ends = rng.uniform(-5, 60, (int(rng.integers(1, 3)), 2, 2))
        reach = float(rng.uniform(2, 8))
        x, y = _pixels_near(ends, (50, 56), reach)
        if x.size < 2:
            continue
        cx, cy, scale = x.mean(), y.mean(), max(float(np.ptp(x)), float(np.ptp(y)), 1.0) / 2.0
        X, Y = (x - cx) / scale, (y - cy) / scale
        for degree in (1, 2, 3):
            powers = [X**i * Y**k for n in range(degree + 1) for i in range(n, -1, -1) for k in [n - i]]
            np.testing.assert_array_equal(_background_basis(x, y, degree), np.stack(powers, axis=1))
        counts = rng.poisson(200.0, x.size).astype(float)
        assert median(counts) == np.median(counts) and median(counts[1:]) == np.median(counts[1:])
        counts[3] = np.nan
        assert np.isnan(median(counts)) and np.isnan(median(counts[1:]))
