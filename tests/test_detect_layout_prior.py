"""Second pass, sixth round: the predicted layout as a rigid pair template and as a prior
of the raw-image end fit."""

from __future__ import annotations

import numpy as np
import pytest

from pm3opt.detect.joint import best_pair_shift, marker_model
from pm3opt.detect.rawfit import LayoutPrior, refine_raw
from pm3opt.detect.tracking import ReidentifySettings, fifth_round_settings, reidentify_frame
from pm3opt.errors import InputError
from pm3opt.geometry import Geometry
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, Anatomy, ImageSettings, render_projection

GEOMETRY = Geometry()
X = TWO_MARKER_REFERENCE_MM
QUARTER_DOSE = ImageSettings(i0_quanta=10000.0)  # a quarter of the hard study's demo dose


def _frame(phi_deg: float, settings: ImageSettings, seed: int) -> tuple[np.ndarray, np.ndarray]:
    image = render_projection(GEOMETRY, X, phi_deg, anatomy=Anatomy.near_markers(seed), settings=settings,
                              rng=np.random.default_rng(seed))  # fmt: skip
    return image, GEOMETRY.project(X, phi_deg)


def test_the_pair_template_finds_a_known_shift_of_two_crossing_markers(rng):
    ends = np.array([[[15.0, 10.0], [40.0, 48.0]], [[45.0, 12.0], [18.0, 50.0]]])  # crossing
    yy, xx = np.mgrid[0:70, 0:70].astype(float)
    shift = np.array([3.3, -2.6])
    image = sum(marker_model(np.r_[(e + shift).ravel(), 0.0, np.log(0.2), 0.0], xx, yy) for e in ends)
    image = (image + rng.normal(0, 0.05, image.shape)).astype(np.float32)  # each marker alone: SNR 4 per pixel
    found = best_pair_shift(image, ends, search_px=6)
    assert np.abs(found - shift).max() < 0.3  # sub-pixel by the parabola through the peak


def test_a_wide_layout_prior_leaves_the_raw_fit_as_it_was_and_a_tight_one_holds_the_length(rng):
    ends = np.array([[[12.0, 15.0], [42.0, 25.0]]])
    yy, xx = np.mgrid[0:40, 0:55].astype(float)
    image = marker_model(np.r_[ends.ravel(), 0.0, np.log(0.3), 0.0], xx, yy) + rng.normal(0, 0.02, xx.shape)
    start = ends + np.array([[[0.4, -0.3], [-1.2, 0.5]]])  # one end cut short
    plain = refine_raw(image, start)
    wide = refine_raw(image, start, prior=LayoutPrior(ends, np.array([1e6]), 1e6))
    assert plain.ok and wide.ok
    assert np.allclose(wide.ends_px, plain.ends_px, atol=1e-6)
    # a tight prior on a wrong length (4 px longer) pulls the fitted length towards it
    longer = ends.copy()
    longer[0, 1] += 4.0 * (ends[0, 1] - ends[0, 0]) / np.linalg.norm(ends[0, 1] - ends[0, 0])
    tight = refine_raw(image, start, prior=LayoutPrior(longer, np.array([0.05]), 1.0), max_move_px=8.0)
    length = [float(np.linalg.norm(f.ends_px[0, 1] - f.ends_px[0, 0])) for f in (plain, tight)]
    assert tight.ok and length[1] - length[0] > 3.0
    right = refine_raw(image, start, prior=LayoutPrior(ends, np.array([0.05]), 1.0))
    assert np.all(right.sd_px < plain.sd_px)  # the posterior's sd: the right prior adds information


def test_a_quarter_dose_frame_whose_first_pass_found_nothing_is_placed_from_the_image():
    image, truth = _frame(20.0, QUARTER_DOSE, seed=1)
    predicted = truth + np.array([7.0, -5.0])  # the layout right, the position several px off
    first = np.full((4, 2), np.nan)  # the first pass missed both markers
    sd = np.full((4, 2), 3.0)
    new, *_ = reidentify_frame(image, predicted, first_px=first, predicted_sd_px=sd,
                               settings=ReidentifySettings().for_prediction_sd(3.0))  # fmt: skip
    assert np.abs(new - truth).max() < 1.0
    old, *_ = reidentify_frame(image, predicted, first_px=first, settings=fifth_round_settings().for_prediction_sd(3.0))
    assert np.abs(old - truth).max() > 3.0  # the fifth round searched each marker across itself only


def test_crossing_markers_found_from_a_shifted_prediction_are_separated():
    image, truth = _frame(70.0, ImageSettings(i0_quanta=40000.0), seed=0)
    from pm3opt.simulate.images import marker_separation_px

    assert marker_separation_px(truth[None])[0] < 1.0  # the two segments cross in this projection
    predicted = truth + np.array([5.0, -4.0])
    new, *_ = reidentify_frame(image, predicted, first_px=np.full((4, 2), np.nan), predicted_sd_px=np.full((4, 2), 3.0),
                               settings=ReidentifySettings().for_prediction_sd(3.0))  # fmt: skip
    assert np.abs(new - truth).max() < 1.0  # each end on its own marker, none taken by the other


def test_with_the_pair_search_and_the_prior_off_the_second_pass_is_the_fifth_rounds():
    """The fifth round's output on this frame (made by the code before this round), kept here."""
    image, truth = _frame(20.0, QUARTER_DOSE, seed=1)
    first = truth + 0.1
    first[2:] = truth[2:] + np.array([[6.0, 2.0], [-3.0, 5.0]])  # marker B misplaced by the first pass
    px, sd, _, _ = reidentify_frame(image, truth + np.array([3.0, 4.0]), first_px=first,
                                    settings=fifth_round_settings().for_prediction_sd(3.0))  # fmt: skip
    expected_px = [[499.031598978, 358.355739311], [487.12522468, 390.387771583],
                   [517.959588598, 377.500169577], [538.928066724, 409.545897536]]  # fmt: skip
    expected_sd = [[0.180785504, 0.385848452], [0.174027941, 0.34316545],
                   [0.30025745, 0.424677895], [0.323536371, 0.476930991]]  # fmt: skip
    np.testing.assert_allclose(px, expected_px, atol=1e-6)  # printed to 9 decimals
    np.testing.assert_allclose(sd, expected_sd, atol=1e-6)


@pytest.mark.parametrize(
    "change",
    [
        {"prior_sd_scale": 0.0},
        {"prior_floor_px": -1.0},
        {"prior_floor_px": np.nan},
        {"prior_max_move_px": np.nan},
        {"prior_max_move_px": -1.0},
        {"prior_together_px": -1.0},
        {"pair_refine_px": -1},
        {"pair_refine_px": 1.5},
    ],
)
def test_bad_layout_prior_settings_are_refused(change):
    with pytest.raises(InputError, match=next(iter(change))):
        ReidentifySettings(**change)


def test_a_malformed_layout_prior_is_refused():
    with pytest.raises(InputError, match="expected predicted_px"):
        LayoutPrior(np.zeros((2, 2)), np.ones(1), 1.0)
    with pytest.raises(InputError, match="every sd > 0"):
        LayoutPrior(np.zeros((1, 2, 2)), np.zeros(1), 1.0)
