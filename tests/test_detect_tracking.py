"""Second pass, two-marker model, calibrated confidence, harder and independent scenes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pm3opt.cli import main
from pm3opt.detect.confidence import FEATURES, calibrated_confidence, end_features, fit_logistic
from pm3opt.detect.endpoints import order_ends
from pm3opt.detect.joint import end_uncertainty, fit_marker_pair, marker_model, model_residuals
from pm3opt.detect.tracking import (
    ReidentifySettings,
    consistent_with_prediction,
    fifth_round_settings,
    reidentify_frame,
)
from pm3opt.geometry import Geometry
from pm3opt.io import read_detections
from pm3opt.simulate import simulate
from pm3opt.simulate.images import (
    MARKER_LENGTH_MM,
    TWO_MARKER_REFERENCE_MM,
    Anatomy,
    ImageSettings,
    random_marker_pair,
    render_projection,
    write_image_arc,
)
from pm3opt.simulate.independent import IndependentScene, render_independent

GEOMETRY = Geometry()
X = TWO_MARKER_REFERENCE_MM


def _pair_image(ends: np.ndarray, noise: float, rng: np.random.Generator, shape=(60, 60)) -> np.ndarray:
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    image = sum(marker_model(np.r_[e.ravel(), 0.0, np.log(0.2), 0.0], xx, yy) for e in ends)
    return (image + 0.01 + rng.normal(0, noise, shape)).astype(np.float32)


def test_two_marker_model_recovers_crossing_markers_and_its_uncertainty_scales_with_noise(rng):
    ends = np.array([[[15.0, 10.0], [40.0, 48.0]], [[45.0, 12.0], [18.0, 50.0]]])  # crossing
    start = ends + rng.normal(0, 0.7, ends.shape)
    fit = fit_marker_pair(_pair_image(ends, 0.01, rng), start)
    assert fit.ok
    assert np.abs(fit.ends_px - ends).max() < 0.3
    sd_low, _ = end_uncertainty(_pair_image(ends, 0.01, rng), ends)
    sd_high, _ = end_uncertainty(_pair_image(ends, 0.04, rng), ends)
    ratio = np.median(sd_high / sd_low)
    assert 2.5 < ratio < 6.0  # four times the noise: about four times the sd


def test_ends_are_ordered_by_the_planned_direction_at_any_inclination():
    planned = np.array([[10.0, 50.0], [40.0, 51.0]])  # nearly horizontal: the v rule is ambiguous
    found = np.array([[41.0, 52.0], [11.0, 49.0]])
    assert np.allclose(order_ends(found, planned, -1.0), found[::-1])
    assert np.allclose(order_ends(found[::-1], planned, -1.0), found[::-1])


def test_confidence_fit_recovers_a_known_logistic_model(rng):
    features = rng.uniform(0, 1, size=(4000, len(FEATURES)))
    truth = np.array([1.0, -3.0, -1.0, 0.5, 0.0, 2.0, 1.0, -1.5, 0.5, 0.0, 0.5, -1.0, 0.3, -0.8])
    p = calibrated_confidence(features, truth)
    within = rng.uniform(size=p.shape) < p
    coef = fit_logistic(features, within)
    assert np.abs(coef - truth).max() < 0.6
    px = np.zeros((1, 4, 2))
    f = end_features(px, np.full((1, 4, 2), 0.2), px + 0.5, px)
    assert f.shape == (1, 4, len(FEATURES)) and np.all(np.isfinite(f))


def test_reidentification_from_a_rough_prediction_lands_within_a_pixel():
    phi = 20.0
    image = render_projection(GEOMETRY, X, phi, anatomy=Anatomy.phantom(0), settings=ImageSettings(i0_quanta=160000))
    truth = GEOMETRY.project(X, phi)
    predicted = truth + np.array([[1.5, -1.0], [1.5, -1.0], [-1.0, 1.5], [-1.0, 1.5]])
    pixels, sd, _, moved = reidentify_frame(image, predicted)
    assert np.abs(pixels - truth).max() < 1.0
    assert np.all(np.isfinite(sd)) and np.all(sd < 1.0)
    assert np.all(moved > 0.3)


def test_the_image_model_prefers_the_true_ends_and_consistency_checks_length_and_direction(rng):
    ends = np.array([[[15.0, 10.0], [40.0, 48.0]], [[45.0, 12.0], [18.0, 50.0]]])
    image = _pair_image(ends, 0.02, rng)
    wrong = ends.copy()
    wrong[1] += np.array([2.5, 1.0])
    rss = model_residuals(image, np.stack([ends, wrong]))
    assert rss[0] < rss[1]
    settings = ReidentifySettings()
    half = ends.copy()
    half[0, 1] = 0.5 * (ends[0, 0] + ends[0, 1])  # marker A split: half its length
    turned = ends.copy()
    turned[1] = ends[1, 0] + np.array([[0.0, 0.0], [45.0, 0.0]])  # marker B pointing elsewhere
    assert consistent_with_prediction(ends + 3.0, ends, settings).all()
    assert not consistent_with_prediction(half, ends, settings)[0]
    assert not consistent_with_prediction(turned, ends, settings)[1]
    assert not consistent_with_prediction(np.full((2, 2, 2), np.nan), ends, settings).any()


@pytest.mark.parametrize("offset", [6.0, 9.0])
def test_a_consistent_first_pass_survives_a_prediction_beyond_the_gate(offset):
    phi = 20.0
    image = render_projection(GEOMETRY, X, phi, anatomy=Anatomy.phantom(0), settings=ImageSettings(i0_quanta=160000))
    truth = GEOMETRY.project(X, phi)
    first = truth + np.array([[0.2, -0.1], [0.1, 0.2], [-0.2, 0.1], [0.0, -0.2]])
    predicted = truth + np.array([offset, -0.6 * offset])  # a poor prediction, same layout
    pixels, _, kept, _ = reidentify_frame(image, predicted, first_px=first, settings=fifth_round_settings())
    assert kept.any()  # a marker keeps its first-pass ends unless the image fits the new ones better
    assert np.abs(pixels - truth).max() <= np.abs(first - truth).max() + 1e-9
    # the pair search (default since the sixth round) finds both markers again from such a prediction
    pixels, _, _, _ = reidentify_frame(image, predicted, first_px=first)
    assert np.abs(pixels - truth).max() <= np.abs(first - truth).max() + 1e-9
    unchecked = replace(fifth_round_settings(), keep_consistent=False, raw_fit=False)  # the raw fit would mend it
    old, _, _, _ = reidentify_frame(image, predicted, first_px=first, settings=unchecked)
    assert np.abs(old - truth).max() > 2.0  # without the check the poor prediction wins (the defect)


def test_detect_second_pass_writes_uncertainties_and_is_not_worse(tmp_path):
    sim = simulate("TRM", reference_mm=X, n_frames=12, interval_s=0.5)
    p = sim.problem
    write_image_arc(tmp_path / "img", GEOMETRY, sim.truth_points_mm, p.time_s, p.gantry_deg, image_format="dicom",
                    settings=ImageSettings(i0_quanta=80000.0), anatomy=Anatomy.phantom(1))  # fmt: skip
    (tmp_path / "geometry.toml").write_text(GEOMETRY.to_toml())
    (tmp_path / "reference.csv").write_text("point,lr_mm,ap_mm,si_mm\n" + "".join(
        f"{i},{float(a)!r},{float(b)!r},{float(c)!r}\n" for i, (a, b, c) in enumerate(X)))  # fmt: skip
    common = ["detect", "--geometry", str(tmp_path / "geometry.toml"), "--reference", str(tmp_path / "reference.csv"),
              "--images", str(tmp_path / "img")]  # fmt: skip
    assert main([*common, "--out", str(tmp_path / "first.csv")]) == 0
    assert main([*common, "--out", str(tmp_path / "second.csv"), "--second-pass"]) == 0
    first = read_detections(tmp_path / "first.csv", 4)
    second = read_detections(tmp_path / "second.csv", 4)
    assert "col_sd_px" in second.extra and "row_sd_px" in second.extra
    conf = np.asarray(second.extra["confidence"], dtype=float)
    assert np.all((conf >= 0) & (conf <= 1))
    err1 = np.abs(first.pixels - sim.pixels_exact).max(axis=-1)
    err2 = np.abs(second.pixels - sim.pixels_exact).max(axis=-1)
    assert second.mask.mean() >= first.mask.mean()
    assert np.mean(err2[second.mask] <= 1.0) >= np.mean(err1[first.mask] <= 1.0) - 0.05


def test_random_marker_pairs_are_two_markers_of_the_right_length(rng):
    for _ in range(20):
        ref = random_marker_pair(rng)
        lengths = np.linalg.norm(ref[[1, 3]] - ref[[0, 2]], axis=1)
        assert np.allclose(lengths, MARKER_LENGTH_MM)
        assert np.all(ref[[0, 2], 2] >= ref[[1, 3], 2])  # superior end first
        centres = 0.5 * (ref[[0, 2]] + ref[[1, 3]])
        assert 6.9 <= np.linalg.norm(centres[0] - centres[1]) <= 15.5


def test_near_marker_anatomy_adds_a_bone_edge_and_gas_next_to_the_markers():
    base, near = Anatomy.random(3), Anatomy.near_markers(3)
    assert near.cylinders.shape[0] == base.cylinders.shape[0] + 2
    assert near.spheres.shape[0] == base.spheres.shape[0] + 1
    gas = near.spheres[-1]
    assert np.linalg.norm(gas[:3]) - gas[3] <= 15.0 + 1e-9


@pytest.mark.parametrize("phi", [0.0, 75.0])
def test_independent_generator_shows_dark_markers_at_the_projected_endpoints(phi):
    scene = IndependentScene(seed=2, quanta=700.0)
    clean = render_independent(GEOMETRY, X, phi, scene, noise=False)
    assert clean.dtype == np.uint16 and clean.shape == (GEOMETRY.rows, GEOMETRY.columns)
    again = render_independent(GEOMETRY, X, phi, scene, noise=False)
    assert np.array_equal(clean, again)
    truth = GEOMETRY.project(X, phi)
    for j in range(2):
        mid = np.rint(truth[2 * j : 2 * j + 2].mean(axis=0)).astype(int)
        patch = clean[mid[1] - 8 : mid[1] + 9, mid[0] - 8 : mid[0] + 9].astype(float)
        assert clean[mid[1], mid[0]] < np.median(patch) - 0.03 * np.median(patch)  # gold is dark


def test_second_pass_keeps_the_receptor_translation_removed(tmp_path):
    from dataclasses import replace

    from pm3opt.detect import detect_images
    from pm3opt.simulate.images import write_dicom

    shifted = replace(GEOMETRY, u0_mm=1.94, v0_mm=-0.97)  # the imager's piercing point: 5 px, 2.5 px off
    sim = simulate("TRM", reference_mm=X, n_frames=6, interval_s=0.5)
    phi = sim.problem.gantry_deg + GEOMETRY.kv_offset_deg
    for k in range(6):
        image = render_projection(shifted, sim.truth_points_mm[k], phi[k], anatomy=Anatomy.phantom(0),
                                  settings=ImageSettings(i0_quanta=160000.0))  # fmt: skip
        write_dicom(tmp_path / f"f{k}.dcm", image, shifted, instance_number=k, time_s=sim.problem.time_s[k],
                    gantry_deg=sim.problem.gantry_deg[k])  # fmt: skip
    run = detect_images(tmp_path, GEOMETRY, X, second_pass=True)
    assert run.first_pass is not None
    _, rays = GEOMETRY.backproject(run.pixels, phi[:, None])
    _, true_rays = shifted.backproject(shifted.project(sim.truth_points_mm, phi[:, None]), phi[:, None])
    angle = np.degrees(np.arccos(np.clip(np.sum(rays * true_rays, axis=-1), -1, 1)))
    assert np.median(angle) < 0.02
