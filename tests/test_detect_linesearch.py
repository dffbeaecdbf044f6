"""Sixth round: the first pass's line search for a marker that steps 4-5 left missing
(a matched filter of a bar of the planned length, near where the other marker and the
planned layout put it)."""

from __future__ import annotations

import numpy as np
import pytest

from pm3opt.detect import DetectorSettings, identify_endpoints
from pm3opt.detect.filters import line_kernel, line_responses
from pm3opt.errors import InputError
from pm3opt.geometry import Geometry
from pm3opt.simulate import simulate
from pm3opt.simulate.images import (
    TWO_MARKER_REFERENCE_MM,
    Anatomy,
    ImageSettings,
    iter_arc_images,
    random_marker_pair,
    render_projection,
)

GEOMETRY = Geometry()
OFF = DetectorSettings(line_search_min_z=0.0)  # the first pass before this round


@pytest.mark.parametrize("length", [9, 17, 25])
@pytest.mark.parametrize("step", [0, 5, 13])
def test_the_line_kernel_is_zero_mean_and_unit_norm(length, step):
    k = line_kernel(length, step, 36).astype(float)
    assert abs(k.sum()) < 1e-4 and abs(np.sum(k * k) - 1.0) < 1e-4


def test_the_line_filter_peaks_on_a_bar_at_its_centre_and_direction():
    y, x = np.mgrid[0:80, 0:80].astype(float)
    theta = np.radians(35.0)  # from +col towards -row, as the templates
    axis = np.array([np.cos(theta), -np.sin(theta)])
    centre = np.array([41.0, 37.0])
    along = (x - centre[0]) * axis[0] + (y - centre[1]) * axis[1]
    across = -(x - centre[0]) * axis[1] + (y - centre[1]) * axis[0]
    bar = np.exp(-0.5 * (across / 1.0) ** 2) * (np.abs(along) <= 10.0)
    noisy = (bar + np.random.default_rng(0).normal(0.0, 0.3, bar.shape)).astype(np.float32)
    steps = tuple(range(36))
    resp = line_responses(noisy, 17, steps, 36)
    k, r, c = np.unravel_index(int(np.argmax(resp)), resp.shape)
    assert abs(steps[k] * 5.0 - 35.0) <= 5.0
    assert np.hypot(c - centre[0], r - centre[1]) <= 4.0
    # on noise alone the filter's output has the noise's sd (unit-norm kernel)
    flat = line_responses(np.random.default_rng(1).normal(0.0, 1.0, (120, 120)).astype(np.float32), 17, (7,), 36)
    assert 0.85 < float(flat[0, 20:-20, 20:-20].std()) < 1.15


def _separate_frame(seed: int) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """One frame of the separate simulation used in this round (not a tuning or study scene):
    a random marker pair and angle, shifted by a few mm, the bone edge and gas pocket next
    to the markers, a quarter of the demo dose on odd seeds."""
    rng = np.random.default_rng(seed)
    ref = random_marker_pair(rng)
    phi = float(rng.uniform(0, 360))
    points = ref + rng.normal(0, 2.5, 3)
    settings = ImageSettings(i0_quanta=10000.0 if seed % 2 else 40000.0)
    image = render_projection(GEOMETRY, points, phi, anatomy=Anatomy.near_markers(seed), settings=settings, rng=rng)
    return image, ref, phi, GEOMETRY.project(points, phi)


def test_a_quarter_dose_marker_the_old_first_pass_missed_is_found_within_1px():
    image, ref, phi, truth = _separate_frame(25)
    old = identify_endpoints(image, GEOMETRY, ref, phi, OFF)
    new = identify_endpoints(image, GEOMETRY, ref, phi)
    assert old.found.tolist() == [True, False]
    assert new.found.tolist() == [True, True]
    assert np.max(np.abs(new.pixels[2:] - truth[2:])) <= 1.0
    np.testing.assert_array_equal(new.pixels[:2], old.pixels[:2])  # the marker found before is kept as it was


def test_where_both_markers_are_found_the_line_search_changes_nothing():
    sim = simulate("TRM", reference_mm=TWO_MARKER_REFERENCE_MM, n_frames=6, interval_s=10.0)
    phi = sim.problem.kv_source_deg
    images = iter_arc_images(GEOMETRY, sim.truth_points_mm, phi, rotations=sim.truth_rotations, seed=3)
    for k, image in enumerate(images):
        old = identify_endpoints(image, GEOMETRY, TWO_MARKER_REFERENCE_MM, phi[k], OFF)
        new = identify_endpoints(image, GEOMETRY, TWO_MARKER_REFERENCE_MM, phi[k])
        assert old.found.all()  # demo dose, markers apart: the old first pass finds both
        np.testing.assert_array_equal(new.pixels, old.pixels)
        np.testing.assert_array_equal(new.confidence, old.confidence)


def test_photon_noise_without_markers_gives_no_marker():
    rng = np.random.default_rng(4)
    image = rng.poisson(2500.0, (GEOMETRY.rows, GEOMETRY.columns)).astype(np.uint16)
    det = identify_endpoints(image, GEOMETRY, TWO_MARKER_REFERENCE_MM, 30.0)
    assert not det.found.any() and np.isnan(det.pixels).all()


@pytest.mark.parametrize(
    "field",
    [
        {"line_search_min_z": -1.0},
        {"line_search_min_z": float("nan")},
        {"line_search_step_deg": 0.0},
        {"line_search_alone_min_z": -2.0},
        {"line_search_min_cnr": -1.0},
    ],
)
def test_bad_line_search_settings_are_input_errors(field):
    with pytest.raises(InputError, match=next(iter(field))):
        DetectorSettings(**field)
