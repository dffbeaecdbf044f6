"""The second pass's leave-out check (seventh round): a frame misplaced as a whole is seen by
its neighbours, an end by the final fit's cavity; the mend; the check off is the sixth round."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pm3opt.detect.confidence import FINAL_Z_CAP, FLAG_THRESHOLD, cap_above, normalised_distance
from pm3opt.detect.tracking import (
    ReidentifySettings,
    leave_end_out,
    leave_out_check,
    mend_frames,
    predict_with_sd,
    reidentify_arc,
    sixth_round_settings,
    trajectory_prediction,
)
from pm3opt.errors import InputError
from pm3opt.geometry import Geometry
from pm3opt.simulate import simulate
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, Anatomy, ImageSettings, render_projection

GEOMETRY = Geometry()
X = TWO_MARKER_REFERENCE_MM
N, K = 24, 12  # frames of the rendered arc (0.2 s apart: the neighbours predict a frame), the planted frame
SHIFT = 5.0 * np.array([0.6, 0.8])  # both markers of frame K moved together by 5 px


@pytest.fixture(scope="module")
def rendered():  # type: ignore[no-untyped-def]
    sim = simulate("TRM", reference_mm=X, n_frames=N, interval_s=0.2, trace="liver")
    p = sim.problem
    phi = p.gantry_deg + GEOMETRY.kv_offset_deg
    images = [render_projection(GEOMETRY, sim.truth_points_mm[k], phi[k], anatomy=Anatomy.phantom(0),
                                settings=ImageSettings(i0_quanta=160000.0)) for k in range(N)]  # fmt: skip
    first = sim.pixels_exact + np.random.default_rng(5).normal(0, 0.3, sim.pixels_exact.shape)
    loaders = [lambda im=im: im for im in images]
    arc = reidentify_arc(loaders, GEOMETRY, X, first, np.ones((N, 4)), p.time_s, p.gantry_deg, p.kv_source_deg)
    return sim, images, first, arc


def _planted(sim, arc):  # type: ignore[no-untyped-def]
    p = sim.problem
    planted = arc.pixels.copy()
    planted[K] += SHIFT
    final = predict_with_sd(GEOMETRY, X, planted, p.time_s, p.gantry_deg, p.kv_source_deg)
    check = leave_out_check(GEOMETRY, X, planted, arc.sd_px, p.time_s, p.gantry_deg, p.kv_source_deg, final=final,
                            frame_prediction="trajectory")  # fmt: skip
    return planted, final, check


def test_a_frame_shifted_as_a_whole_is_flagged_by_its_neighbours_where_the_final_fit_follows_it(rendered):
    sim, _, _, arc = rendered
    # the neighbours' trajectory (the default refit's prediction is wider, below); the frame cap
    # is off by default (tuning scenes)
    settings = ReidentifySettings(frame_prediction="trajectory", frame_z_cap=4.0)
    assert np.all(np.abs(arc.pixels - sim.pixels_exact) <= 1.0)  # the arc itself is clean
    planted, final, check = _planted(sim, arc)
    z_final = normalised_distance(planted, final.pixels, final.sd_px, arc.sd_px)
    assert np.all(z_final[K] <= FINAL_Z_CAP)  # the final fit follows the frame: z_final cannot flag it
    assert np.all(check.z_frame[K] > settings.frame_z_cap)  # its neighbours contradict it
    others = np.delete(check.z_frame, K, axis=0)
    assert np.mean(others > settings.frame_z_cap) < 0.05
    p = sim.problem
    refit = leave_out_check(GEOMETRY, X, planted, arc.sd_px, p.time_s, p.gantry_deg, p.kv_source_deg, final=final)
    assert np.all(refit.z_frame[K] < check.z_frame[K])  # the default refit's prediction is wider here
    flagged = cap_above(np.full((N, 4), 0.9), check.z_frame, settings.frame_z_cap)
    assert np.all(flagged[K] < FLAG_THRESHOLD)
    assert np.all(cap_above(np.full((N, 4), 0.9), z_final, FINAL_Z_CAP)[K] >= FLAG_THRESHOLD)


def test_the_mend_places_a_planted_misplaced_frame_back_within_1_px(rendered):
    sim, images, _, arc = rendered
    planted, _, check = _planted(sim, arc)
    settings = ReidentifySettings(frame_prediction="trajectory")
    assert check.contradicted(settings)[K]
    pixels, sd, _, _, mended = mend_frames(lambda k: images[k], planted, arc.sd_px, arc.ridge_sd_px, arc.snr, check,
                                           None, settings)  # fmt: skip
    assert mended[K]
    assert np.all(np.abs(pixels[K] - sim.pixels_exact[K]) <= 1.0)
    untouched = ~mended
    np.testing.assert_array_equal(pixels[untouched], planted[untouched])
    np.testing.assert_array_equal(sd[untouched], arc.sd_px[untouched])


def test_the_mend_handles_a_frame_whose_old_ends_lack_a_marker(rendered):
    sim, images, _, arc = rendered
    planted, _, _ = _planted(sim, arc)
    planted[K, 2:] = np.nan  # marker B of the shifted frame not found
    p = sim.problem
    final = predict_with_sd(GEOMETRY, X, planted, p.time_s, p.gantry_deg, p.kv_source_deg)
    check = leave_out_check(GEOMETRY, X, planted, arc.sd_px, p.time_s, p.gantry_deg, p.kv_source_deg, final=final,
                            frame_prediction="trajectory")  # fmt: skip
    settings = ReidentifySettings(frame_prediction="trajectory")
    pixels, _, _, _, mended = mend_frames(lambda k: images[k], planted, arc.sd_px, arc.ridge_sd_px, arc.snr, check,
                                          None, settings)  # fmt: skip
    assert not mended[K]  # left as it is: the image test cannot compare it (and no crash)
    np.testing.assert_array_equal(pixels, planted)


def test_with_the_check_off_the_output_is_the_sixth_rounds_and_the_check_only_caps(rendered):
    sim, images, first, arc = rendered
    p = sim.problem
    loaders = [lambda im=im: im for im in images]

    def run(settings: ReidentifySettings):  # type: ignore[no-untyped-def]
        return reidentify_arc(loaders, GEOMETRY, X, first, np.ones((N, 4)), p.time_s, p.gantry_deg,
                              p.kv_source_deg, settings=settings)  # fmt: skip

    off = run(sixth_round_settings())
    inert = run(replace(ReidentifySettings(), frame_z_cap=np.inf, end_z_cap=np.inf, mend=False))
    assert off.check is None and inert.check is not None
    for name in ("pixels", "sd_px", "confidence", "final_px", "final_sd_px"):
        np.testing.assert_array_equal(getattr(off, name), getattr(inert, name))
    assert arc.check is not None and not arc.check.mended.any()  # nothing to mend on the clean arc
    np.testing.assert_array_equal(arc.pixels, off.pixels)
    assert np.all(arc.confidence <= off.confidence)  # the default check can only lower a confidence


def test_the_cavity_of_an_end_without_fit_uncertainty_is_the_reprojection(rng):
    px = rng.normal(0, 1, (30, 4, 2))
    final = px + rng.normal(0, 0.5, px.shape)
    cavity, cavity_sd, z, noise = leave_end_out(px, final, np.zeros(px.shape))
    np.testing.assert_allclose(cavity, final)  # the fit without the end has nothing of it
    np.testing.assert_allclose(cavity_sd, 0.0)
    np.testing.assert_allclose(z, np.clip(np.max(np.abs(px - final), axis=-1) / noise, 0, 10))
    px[3, 1] = np.nan
    _, _, z, _ = leave_end_out(px, final, np.full(px.shape, 0.2))
    assert np.isnan(z[3, 1]) and np.all(np.isfinite(np.delete(z.ravel(), 3 * 4 + 1)))


def test_an_end_the_fit_leaves_no_redundancy_gets_the_floor_and_no_cavity():
    px = np.zeros((10, 4, 2))
    px[0, 0] = 0.5
    sd = np.full(px.shape, 0.1)
    sd[0, 0] = 5.0  # the reprojection's sd far above the arc's scatter
    cavity, cavity_sd, z, _ = leave_end_out(px, np.zeros(px.shape), sd, floor_px=0.25)
    assert np.all(np.isnan(cavity[0, 0])) and np.all(np.isnan(cavity_sd[0, 0]))
    assert z[0, 0] == pytest.approx(0.5 / 0.25)


def test_the_trajectory_prediction_needs_poses_and_the_settings_are_checked(rendered):
    sim, _, _, arc = rendered
    p = sim.problem
    bare = predict_with_sd(GEOMETRY, X, arc.pixels, p.time_s, p.gantry_deg, p.kv_source_deg)
    pixels, sd = trajectory_prediction(GEOMETRY, X, bare, p.time_s, p.gantry_deg, p.kv_source_deg)
    assert np.all(np.isfinite(pixels)) and np.all(sd > 0)
    assert np.median(np.abs(pixels - sim.pixels_exact)) < 1.0
    with pytest.raises(InputError, match="poses"):
        trajectory_prediction(GEOMETRY, X, replace(bare, rotations=None), p.time_s, p.gantry_deg)
    for bad in ({"frame_prediction": "nearest"}, {"leave_out_folds": 1}, {"frame_z_cap": 0.0},
                {"end_floor_px": -1.0}):  # fmt: skip
        with pytest.raises(InputError, match=next(iter(bad))):
            ReidentifySettings(**bad)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="frame_prediction"):
        leave_out_check(GEOMETRY, X, arc.pixels, arc.sd_px, p.time_s, p.gantry_deg, frame_prediction="x")


def test_detect_can_leave_the_check_out_and_says_so(capsys):
    from pm3opt.cli import main
    from pm3opt.commands.detect import _second_settings

    assert _second_settings("statistical", False) == sixth_round_settings()
    assert _second_settings("statistical").leave_out
    with pytest.raises(SystemExit):
        main(["detect", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--no-leave-out-check" in text and "sixth round" in text
