"""Third round of identification accuracy: the expected images behind the Cramer-Rao bound,
the background smoothing of the end fit, and length checks that allow for rotation."""

from __future__ import annotations

import numpy as np
import pytest

import pm3opt.detect.endpoints as endpoints
from pm3opt.detect import DetectorSettings, identify_endpoints
from pm3opt.detect.pipeline import length_range
from pm3opt.geometry import Geometry
from pm3opt.simulate.images import (
    TWO_MARKER_REFERENCE_MM,
    Anatomy,
    ImageSettings,
    expected_projection,
    render_projection,
)
from pm3opt.simulate.independent import IndependentScene, expected_independent, render_independent

GEOMETRY = Geometry()
X = TWO_MARKER_REFERENCE_MM


def test_expected_images_are_the_noise_free_renders_before_rounding():
    settings = ImageSettings()
    lam = expected_projection(GEOMETRY, X, 40.0, anatomy=Anatomy.phantom(0), settings=settings)
    clean = render_projection(GEOMETRY, X, 40.0, anatomy=Anatomy.phantom(0), settings=settings, noise=False)
    assert lam.dtype == np.float64
    np.testing.assert_array_equal(clean, np.clip(np.rint(lam * settings.gain + settings.offset), 0, 65535))
    scene = IndependentScene(seed=2)
    lam_i = expected_independent(GEOMETRY, X, 40.0, scene)
    clean_i = render_independent(GEOMETRY, X, 40.0, scene, noise=False)
    np.testing.assert_array_equal(clean_i, np.clip(np.rint(lam_i * 4000.0 / scene.quanta + 300.0), 0, 16383))
    # the markers are where the expected counts dip
    px = GEOMETRY.project(X, 40.0)
    centre = np.rint(px[:2].mean(axis=0)).astype(int)
    assert lam[centre[1], centre[0]] < 0.8 * np.median(lam[centre[1] - 10 : centre[1] + 10, centre[0] + 8])


def _bar_images(n: int, rng: np.random.Generator) -> tuple[list[np.ndarray], float, float]:
    """Attenuation images of a horizontal blurred bar from col 20 to col 50 (row 30) in
    white noise, with a random bright background band crossing near it."""
    from scipy.special import ndtr

    yy, xx = np.mgrid[0:60, 0:70].astype(float)
    bar = np.exp(-0.5 * ((yy - 30.0) / 0.8) ** 2) * (ndtr((xx - 20.0) / 0.8) - ndtr((xx - 50.0) / 0.8))
    images = []
    for _ in range(n):
        band = 0.5 * ndtr((yy - 30.0 - rng.uniform(5, 8)) / 1.0) + 0.002 * xx
        images.append((bar + band + rng.normal(0, 0.25, bar.shape)).astype(np.float32))
    return images, 20.0, 50.0


def test_smoothing_the_background_along_the_axis_makes_the_ends_steadier(monkeypatch):
    images, t0, t1 = _bar_images(150, np.random.default_rng(4))
    start = np.array([[t0 + 0.6, 30.3], [t1 - 0.5, 29.8]])
    rms = {}
    for smoothing in (0.0, 3.0):
        monkeypatch.setattr(endpoints, "BACKGROUND_SMOOTHING_PX", smoothing)
        err = np.array([endpoints.refine_ends_local(im, start)[:, 0] - [t0, t1] for im in images])
        rms[smoothing] = float(np.sqrt(np.mean(err**2)))
    assert rms[3.0] < 0.9 * rms[0.0]
    assert rms[3.0] < 0.6


@pytest.mark.parametrize("alpha_deg", [5.0, 20.0, 45.0, 80.0])
def test_length_range_allows_for_a_rotation_of_the_marker(alpha_deg):
    settings = DetectorSettings()
    full = 40.0
    planned = full * np.sin(np.radians(alpha_deg))
    lo, hi = length_range(planned, full, 45.0, settings)
    for turn in (-25.0, 25.0):
        seen = full * abs(np.sin(np.radians(np.clip(alpha_deg + turn, 0.0, 90.0))))
        assert lo <= max(seen, settings.min_length_px) <= hi
    old_lo, old_hi = length_range(planned, full, 45.0, DetectorSettings(max_rotation_deg=0.0))
    assert lo <= old_lo and hi >= old_hi  # only ever wider than the fractions of the planned length
    assert hi <= 45.0 + settings.length_slack_px


def test_a_marker_planned_nearly_end_on_and_turned_by_the_motion_is_found():
    # Plan marker B nearly along the central ray at this angle; the image shows it turned.
    phi = 30.0
    _, direction = GEOMETRY.backproject(GEOMETRY.project(X[2:].mean(axis=0)[None], phi), phi)
    ray = direction[0] / np.linalg.norm(direction[0])
    centre = X[2:].mean(axis=0)
    side = np.cross(ray, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    axis_planned = np.cos(np.radians(8)) * ray + np.sin(np.radians(8)) * side
    axis_seen = np.cos(np.radians(33)) * ray + np.sin(np.radians(33)) * side
    planned = X.copy()
    planned[2:] = centre + 5.0 * np.stack([axis_planned, -axis_planned])
    seen = X.copy()
    seen[2:] = centre + 5.0 * np.stack([axis_seen, -axis_seen])
    image = render_projection(GEOMETRY, seen, phi, anatomy=Anatomy.phantom(0), settings=ImageSettings(i0_quanta=160000))
    truth = GEOMETRY.project(seen, phi)
    new = identify_endpoints(image, GEOMETRY, planned, phi)
    old = identify_endpoints(image, GEOMETRY, planned, phi, DetectorSettings(max_rotation_deg=0.0))
    assert new.found.all() and not old.found[1]
    assert np.abs(new.pixels - truth).max() < 1.0
