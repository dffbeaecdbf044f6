"""The second pass's prediction: the statistical model against the paper's, its sd, and settings."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pm3opt.detect.confidence import FEATURES, calibrated_confidence, cap_by_final, end_features
from pm3opt.detect.tracking import ReidentifySettings, fourth_round_settings, predict_with_sd, project_pose
from pm3opt.errors import InputError
from pm3opt.geometry import Geometry
from pm3opt.simulate import simulate
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM

GEOMETRY = Geometry()
X = TWO_MARKER_REFERENCE_MM


def _detections_with_gross_errors(rng: np.random.Generator):  # type: ignore[no-untyped-def]
    sim = simulate("TRM", reference_mm=X, n_frames=60, interval_s=0.6)
    px = sim.pixels_exact + rng.normal(0, 0.3, sim.pixels_exact.shape)
    gross = rng.uniform(size=px.shape[:2]) < 0.05
    px[gross] += rng.choice([-1, 1], size=(gross.sum(), 2)) * rng.uniform(8, 20, size=(gross.sum(), 2))
    px[rng.uniform(size=px.shape[:2]) < 0.05] = np.nan
    return sim, px, gross


def test_the_statistical_prediction_is_not_pulled_by_gross_detections_and_its_sd_covers_the_error(rng):
    sim, px, gross = _detections_with_gross_errors(rng)
    p = sim.problem
    stat = predict_with_sd(GEOMETRY, X, px, p.time_s, p.gantry_deg, p.kv_source_deg)
    paper = predict_with_sd(GEOMETRY, X, px, p.time_s, p.gantry_deg, p.kv_source_deg, method="paper")
    err_stat = np.abs(stat.pixels - sim.pixels_exact).max(axis=-1)
    err_paper = np.abs(paper.pixels - sim.pixels_exact).max(axis=-1)
    assert np.median(err_stat[gross]) < 0.6 * np.median(err_paper[gross])  # the robust loss
    assert np.percentile(err_stat, 90) < np.percentile(err_paper, 90)
    z = np.max(np.abs(stat.pixels - sim.pixels_exact) / stat.sd_px, axis=-1)
    assert np.all(np.isfinite(stat.sd_px)) and np.all(stat.sd_px > 0)
    assert np.mean(z <= 3.0) >= 0.95


def test_the_predicted_sd_is_the_pose_covariance_through_the_projection(rng):
    rotations = Rotation.from_rotvec(rng.normal(0, 0.05, (3, 3))).as_matrix()
    translations = rng.normal(0, 3.0, (3, 3))
    phi = np.array([10.0, 100.0, 250.0])
    scale = np.diag([0.01] * 3 + [0.5] * 3)  # rad, mm
    a = scale @ rng.normal(size=(3, 6, 6)) / np.sqrt(6)
    cov = a @ a.transpose(0, 2, 1)
    _, sd = project_pose(GEOMETRY, X, rotations, translations, phi, cov)
    samples = np.stack([rng.multivariate_normal(np.zeros(6), c, size=4000) for c in cov], axis=1)  # (S, 3, 6)
    rot = Rotation.from_rotvec(samples[..., :3].reshape(-1, 3)).as_matrix().reshape(4000, 3, 3, 3)
    points = np.einsum("skij,kjl,nl->skni", rot, rotations, X) + (translations + samples[..., 3:])[:, :, None, :]
    empirical = np.asarray(GEOMETRY.project(points, phi[None, :, None])).std(axis=0)
    np.testing.assert_allclose(sd, empirical, rtol=0.1)


def test_leaving_each_frame_out_still_predicts_every_frame(rng):
    sim, px, _ = _detections_with_gross_errors(rng)
    p = sim.problem
    loo = predict_with_sd(GEOMETRY, X, px, p.time_s, p.gantry_deg, p.kv_source_deg, method="statistical-loo")
    assert loo.pixels.shape == px.shape and np.all(np.isfinite(loo.pixels))


def test_windows_follow_the_predicted_sd_within_their_bounds():
    s = ReidentifySettings()
    tight, wide = s.for_prediction_sd(0.2), s.for_prediction_sd(5.0)
    assert tight.gate_px == s.min_gate_px and wide.gate_px == s.gate_px
    assert tight.search_px < wide.search_px <= s.max_search_px
    assert tight.end_search_px < wide.end_search_px <= s.max_end_search_px
    assert s.for_prediction_sd(float("nan")) == s
    fourth = fourth_round_settings()
    assert fourth.for_prediction_sd(5.0) == fourth and fourth.iterations == 1


@pytest.mark.parametrize(
    "change",
    [
        {"prediction": "kalman"},
        {"iterations": 0},
        {"gate_sd": -1.0},
        {"confidence_model": "x"},
        {"refit_min_confidence": 1.0},
    ],
)
def test_bad_second_pass_settings_are_refused(change):
    with pytest.raises(InputError):
        ReidentifySettings(**change)


def test_an_end_far_from_a_confident_prediction_gets_a_lower_confidence():
    px = np.array([[[10.0, 10.0], [10.0, 40.0], [30.0, 10.0], [30.0, 40.0]]])
    sd = np.full((1, 4, 2), 0.3)
    moved = px + np.array([0.0, 2.0])
    tight, loose = np.full((1, 4, 2), 0.3), np.full((1, 4, 2), 3.0)
    f_tight = end_features(moved, sd, px, px, np.ones((1, 4)), np.full((1, 2), 20.0), predicted_sd_px=tight)
    f_loose = end_features(moved, sd, px, px, np.ones((1, 4)), np.full((1, 2), 20.0), predicted_sd_px=loose)
    assert f_tight.shape == (1, 4, len(FEATURES))
    assert np.all(calibrated_confidence(f_tight) < calibrated_confidence(f_loose))


def test_detect_prediction_option_maps_to_the_settings_and_is_explained(capsys):
    from pm3opt.cli import main
    from pm3opt.commands.detect import _second_settings

    assert _second_settings("paper") == fourth_round_settings()
    assert _second_settings("statistical") == ReidentifySettings()
    assert _second_settings("statistical-loo").prediction == "statistical-loo"
    with pytest.raises(SystemExit):
        main(["detect", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--prediction" in text and "statistical" in text and "fourth round" in text


def test_the_final_reconstruction_flags_a_gross_end_that_the_prediction_and_first_pass_agreed_on():
    from pm3opt.detect.tracking import reidentify_arc
    from pm3opt.simulate.images import Anatomy, ImageSettings, render_projection

    sim = simulate("TRM", reference_mm=X, n_frames=12, interval_s=0.5)
    p = sim.problem
    phi = p.gantry_deg + GEOMETRY.kv_offset_deg
    images = [render_projection(GEOMETRY, sim.truth_points_mm[k], phi[k], anatomy=Anatomy.phantom(0),
                                settings=ImageSettings(i0_quanta=160000.0)) for k in range(12)]  # fmt: skip
    first = sim.pixels_exact + np.random.default_rng(3).normal(0, 0.3, sim.pixels_exact.shape)
    arc = reidentify_arc([lambda im=im: im for im in images], GEOMETRY, X, first, np.ones((12, 4)), p.time_s,
                         p.gantry_deg, p.kv_source_deg)  # fmt: skip
    assert arc.final_px is not None and arc.final_sd_px is not None
    k, e = 6, 1  # one end of one frame moved 10 px across its marker, where prediction and first pass put it too
    axis = sim.pixels_exact[k, e] - sim.pixels_exact[k, e - 1]
    planted = arc.pixels.copy()
    planted[k, e] += 10.0 * np.array([-axis[1], axis[0]]) / np.linalg.norm(axis)
    pred = arc.predicted.copy()
    pred[k, e] = planted[k, e]
    final = predict_with_sd(GEOMETRY, X, planted, p.time_s, p.gantry_deg, p.kv_source_deg)
    args = (planted, arc.ridge_sd_px, pred, planted, np.ones((12, 4)), arc.snr)
    features = end_features(*args, fit_sd_px=arc.sd_px, predicted_sd_px=arc.predicted_sd, final_px=final.pixels,
                            final_sd_px=final.sd_px)  # fmt: skip
    unknown = end_features(*args, fit_sd_px=arc.sd_px, predicted_sd_px=arc.predicted_sd)
    z_final = features[..., FEATURES.index("z_final")]
    assert z_final[k, e] > 5.0 and np.median(z_final) < 1.0  # the robust loss left the gross end out
    confidence = cap_by_final(calibrated_confidence(features), features)
    assert confidence[k, e] < 0.5  # flagged
    assert np.all(confidence[k, [2, 3]] >= 0.5) and np.mean(confidence >= 0.5) > 0.8  # the good ends kept
    wrong = features.copy()
    wrong[k, e, FEATURES.index("z_final")] = np.median(z_final)  # as if the reconstruction agreed with it
    assert cap_by_final(calibrated_confidence(wrong), wrong)[k, e] >= 0.5  # only z_final sees it
    assert np.all(unknown[..., FEATURES.index("z_final")] == 10.0)


def test_the_placement_rounds_coefficients_are_a_named_set_that_the_second_pass_selects():
    from pm3opt.detect.confidence import COEFFICIENTS_SEVENTH_PLACEMENT, CONFIDENCE_MODELS, uses_final

    assert "seventh-placement" in CONFIDENCE_MODELS
    assert COEFFICIENTS_SEVENTH_PLACEMENT.size == len(FEATURES) + 1 and uses_final("seventh-placement")
    features = np.random.default_rng(3).uniform(0, 3, (50, len(FEATURES)))
    chosen = calibrated_confidence(features, model="seventh-placement")
    assert np.array_equal(chosen, calibrated_confidence(features, COEFFICIENTS_SEVENTH_PLACEMENT))
    assert not np.allclose(chosen, calibrated_confidence(features, model="fifth"))
    assert ReidentifySettings(confidence_model="seventh-placement").confidence_model == "seventh-placement"
    assert ReidentifySettings().confidence_model == "fifth"  # not a default
