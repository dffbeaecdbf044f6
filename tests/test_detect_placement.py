"""Seventh round: placing the ends at a quarter dose (the raw-image end fit run to
convergence, from the best pair of end positions along the axis) and the marker test of
the lines the first pass's line search finds."""

from __future__ import annotations

import numpy as np
import pytest
from test_detect_linesearch import _separate_frame

from pm3opt.detect import DetectorSettings, identify_endpoints
from pm3opt.detect.pipeline import placement_detector, sixth_round_detector
from pm3opt.errors import InputError
from pm3opt.geometry import Geometry
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, Anatomy, ImageSettings, render_projection

GEOMETRY = Geometry()
QUARTER = ImageSettings(i0_quanta=10000.0)

#: The first pass of the sixth round (main before this round) on three frames of the
#: sixth round's separate simulation, measured with that code: ``(col, row)`` of points 0-3.
SIXTH_ROUND_PIXELS = {
    1: [[507.96045686398429, 369.39778287308138], [544.89527141181975, 383.20913317382701],
        [507.95320893541231, 370.68929558538230], [506.92099002280685, 381.62886588419286]],
    7: [[512.26628909026431, 372.61580860355070], [525.05653539817297, 399.50855023384344],
        [535.87840914162541, 390.12879521611774], [546.11478296828284, 425.59757240911870]],
    25: [[501.93402122477977, 350.82815532059783], [489.05033673748198, 383.01284479448390],
         [535.12555270899099, 350.56197055689233], [514.00417110557498, 364.58283174254768]],
}  # fmt: skip


@pytest.mark.parametrize("seed", sorted(SIXTH_ROUND_PIXELS))
def test_with_the_new_settings_off_the_first_pass_is_the_sixth_rounds(seed):
    image, ref, phi, _ = _separate_frame(seed)
    det = identify_endpoints(image, GEOMETRY, ref, phi, sixth_round_detector())
    # the same operations in the same order: equal up to the last bits of floating point
    np.testing.assert_allclose(det.pixels, SIXTH_ROUND_PIXELS[seed], rtol=0, atol=1e-6)


def _single_marker(seed: int) -> tuple[np.ndarray, float, np.ndarray]:
    """Marker A of the two-marker reference alone (B is not in the image), at a random angle
    and shift, at a quarter of the demo dose beside the bone edge and gas pocket: (image,
    phi, true ends of A)."""
    rng = np.random.default_rng(100 + seed)
    phi = float(rng.uniform(0, 360))
    points = TWO_MARKER_REFERENCE_MM[:2] + rng.normal(0, 2.0, 3)
    image = render_projection(GEOMETRY, points, phi, anatomy=Anatomy.near_markers(seed), settings=QUARTER, rng=rng)
    return image, phi, GEOMETRY.project(points, phi)


def test_at_a_quarter_dose_the_new_end_fit_places_a_lone_marker_better_on_average():
    errors = {"old": [], "new": []}
    for seed in range(12):
        image, phi, truth = _single_marker(seed)
        for name, settings in (("old", sixth_round_detector()), ("new", placement_detector())):
            det = identify_endpoints(image, GEOMETRY, TWO_MARKER_REFERENCE_MM, phi, settings)
            error = np.linalg.norm(det.pixels[:2] - truth, axis=1)
            errors[name].extend(np.minimum(np.nan_to_num(error, nan=10.0), 10.0).tolist())  # missing: 10 px
    # measured: mean 4.06 against 2.98 px, within 1 px 12 against 14 of 24 ends
    assert np.mean(errors["new"]) < np.mean(errors["old"])
    assert np.sum(np.array(errors["new"]) <= 1.0) > np.sum(np.array(errors["old"]) <= 1.0)


def _planted_line_frame() -> tuple[np.ndarray, float]:
    """Marker A of the two-marker reference alone, at a quarter of the dose, and where the
    planned layout puts marker B a planted line of the anatomy instead: a ridge 2.5 px wide
    (sd; a marker's is about 0.7 px) of a marker's length, of low contrast."""
    phi = 40.0
    image = render_projection(GEOMETRY, TWO_MARKER_REFERENCE_MM[:2], phi, anatomy=Anatomy.near_markers(3),
                              settings=QUARTER, rng=np.random.default_rng(5))  # fmt: skip
    b = GEOMETRY.project(TWO_MARKER_REFERENCE_MM[2:], phi)
    yy, xx = np.mgrid[0 : GEOMETRY.rows, 0 : GEOMETRY.columns].astype(float)
    axis = (b[1] - b[0]) / np.linalg.norm(b[1] - b[0])
    along = (xx - b[0, 0]) * axis[0] + (yy - b[0, 1]) * axis[1]
    across = -(xx - b[0, 0]) * axis[1] + (yy - b[0, 1]) * axis[0]
    length = float(np.linalg.norm(b[1] - b[0]))
    ridge = 0.045 * np.exp(-0.5 * (across / 2.5) ** 2) * (np.abs(along - 0.5 * length) <= 0.5 * length)
    return (image * np.exp(-ridge)).astype(np.uint16), phi


def test_a_planted_anatomy_line_without_a_marker_is_rejected_by_the_marker_test():
    image, phi = _planted_line_frame()
    off = placement_detector(line_search_max_blur_px=0.0, line_search_min_amplitude=0.0)
    untested = identify_endpoints(image, GEOMETRY, TWO_MARKER_REFERENCE_MM, phi, off)
    tested = identify_endpoints(image, GEOMETRY, TWO_MARKER_REFERENCE_MM, phi, placement_detector())
    assert untested.found.tolist() == [True, True]  # without the test the line is reported as marker B
    assert tested.found.tolist() == [True, False]
    np.testing.assert_array_equal(tested.pixels[:2], untested.pixels[:2])


@pytest.mark.parametrize(
    "field",
    [{"raw_fit_scan_px": -1.0}, {"raw_fit_blur_px": -0.5}, {"line_search_max_blur_px": -1.0},
     {"line_search_min_amplitude": float("nan")}, {"raw_fit_first_iterations": 0}, {"raw_fit_iterations": 2.5},
     {"raw_fit_scan_px": float("inf")}, {"raw_fit_scan_max_cnr": float("nan")}],
)  # fmt: skip
def test_bad_placement_settings_are_input_errors(field):
    with pytest.raises(InputError, match=next(iter(field))):
        DetectorSettings(**field)
