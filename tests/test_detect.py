"""2D marker endpoint identification: the steps, the readers' contract checks, the command."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pm3opt.cli import main
from pm3opt.detect import DetectorSettings, detect_images, identify_endpoints, read_image_folder
from pm3opt.detect.groups import group_candidates, line_r2
from pm3opt.errors import InputError
from pm3opt.geometry import Geometry
from pm3opt.io import read_detections
from pm3opt.simulate import simulate
from pm3opt.simulate.images import (
    TWO_MARKER_REFERENCE_MM,
    Anatomy,
    ImageSettings,
    marker_separation_px,
    render_projection,
    write_dicom,
    write_image,
    write_image_arc,
)

GEOMETRY = Geometry()
X = TWO_MARKER_REFERENCE_MM
#: A smooth phantom (body and soft-tissue texture only): identification must be sub-pixel.
SMOOTH = Anatomy((160.0, 115.0), (0.0, 0.0), 0.019, np.zeros((0, 8)), np.zeros((0, 5)),
                 Anatomy.random(3).blobs)  # fmt: skip


def moment_rows(cols, rows):
    x, y = np.asarray(cols, float), np.asarray(rows, float)
    return np.array([len(x), x.sum(), y.sum(), (x * x).sum(), (x * y).sum(), (y * y).sum()])


def test_line_r2_is_one_on_a_line_and_small_on_a_disc():
    t = np.arange(20.0)
    assert line_r2(moment_rows(t, 0.5 * t)) == pytest.approx(1.0)
    assert line_r2(moment_rows(np.zeros(20), t)) == pytest.approx(1.0)  # vertical: still 1
    yy, xx = np.mgrid[-5:6, -5:6]
    disc = xx**2 + yy**2 <= 25
    assert line_r2(moment_rows(xx[disc], yy[disc])) < 0.05


def test_groups_of_equal_orientation_merge_when_small_and_linear():
    lap = np.zeros((40, 40), np.float32)
    orientation = np.zeros((40, 40), np.int8)
    lap[20, 5:25] = 1.0  # a line of 20 px whose orientation flips half way
    orientation[20, 15:25] = 1
    mask = np.ones((40, 40), bool)
    merged = group_candidates(lap, orientation, mask, 0.5, merge_max_px=60)
    assert merged.counted == 1 and merged.sizes.tolist() == [20]
    split = group_candidates(lap, orientation, mask, 0.5, merge_max_px=15)  # merged group too big
    assert split.counted == 2


@pytest.mark.parametrize("phi_deg", [0.0, 45.0, 150.0, 200.0, 330.0])
def test_endpoints_within_half_a_pixel_on_a_smooth_phantom(phi_deg):
    image = render_projection(GEOMETRY, X, phi_deg, anatomy=SMOOTH, rng=np.random.default_rng(1),
                              settings=ImageSettings(i0_quanta=160000.0))  # fmt: skip
    det = identify_endpoints(image, GEOMETRY, X, phi_deg)
    truth = GEOMETRY.project(X, phi_deg)
    assert det.found.all()
    # Correspondence (step 6) right and sub-pixel accuracy from the refinement.
    assert np.abs(det.pixels - truth).max() < 0.5
    assert np.all((det.confidence > 0) & (det.confidence <= 1))


def test_refinement_beats_the_pixel_endpoints_on_a_smooth_phantom():
    errors = {True: [], False: []}
    for phi in (10.0, 100.0, 190.0, 280.0):
        image = render_projection(GEOMETRY, X, phi, anatomy=SMOOTH, rng=np.random.default_rng(2))
        for refine in errors:
            det = identify_endpoints(image, GEOMETRY, X, phi, DetectorSettings(refine=refine))
            errors[refine].append(np.abs(det.pixels - GEOMETRY.project(X, phi)))
    mean_abs = {k: float(np.nanmean(v)) for k, v in errors.items()}
    assert mean_abs[True] < 0.6 * mean_abs[False]


def test_realistic_arc_with_motion_mostly_within_one_pixel():
    sim = simulate("TRM", reference_mm=X, n_frames=8, interval_s=7.5)  # 45 deg apart
    phi = sim.problem.kv_source_deg
    anatomy = Anatomy.random(11)
    errors = []
    for k in range(sim.problem.n_frames):
        image = render_projection(
            GEOMETRY, sim.truth_points_mm[k], phi[k], anatomy=anatomy, rng=np.random.default_rng(k)
        )
        det = identify_endpoints(image, GEOMETRY, X, phi[k])
        errors.append(det.pixels - sim.pixels_exact[k])
    e = np.abs(np.concatenate(errors))
    found = np.isfinite(e[:, 0])
    assert found.mean() >= 0.9  # measured 1.0
    # 32 endpoints only: the 1000-projection study (benchmarks/detection_study.py) gives the figures.
    assert np.mean(np.all(e[found] <= 1.0, axis=1)) >= 0.7  # measured 0.75


def test_a_marker_outside_its_roi_is_left_out_never_guessed():
    moved = X.copy()
    moved[2:] += [0.0, 0.0, 70.0]  # marker B far above its ROI
    image = render_projection(GEOMETRY, moved, 20.0, anatomy=SMOOTH)
    det = identify_endpoints(image, GEOMETRY, X, 20.0)
    assert det.found.tolist() == [True, False]
    assert np.isnan(det.pixels[2:]).all() and np.isnan(det.confidence[2:]).all()
    assert np.abs(det.pixels[:2] - GEOMETRY.project(moved[:2], 20.0)).max() < 1.0


def test_an_image_without_markers_gives_no_detection():
    image = render_projection(GEOMETRY, X + np.array([0.0, 0.0, 90.0]), 60.0, anatomy=SMOOTH)
    det = identify_endpoints(image, GEOMETRY, X, 60.0)
    assert not det.found.any() and np.isnan(det.pixels).all()


def test_identification_needs_two_markers_and_the_geometry_size():
    image = np.zeros((GEOMETRY.rows, GEOMETRY.columns), np.uint16)
    with pytest.raises(InputError, match="4 reference points"):
        identify_endpoints(image, GEOMETRY, X[:3], 0.0)
    with pytest.raises(InputError, match="geometry says 1024 x 768"):
        identify_endpoints(image[:-1], GEOMETRY, X, 0.0)


# ---------------------------------------------------------------------------- readers
@pytest.fixture(scope="module")
def arc(tmp_path_factory):
    """Four projections of a TRM arc as TIFF + frames.csv, and as DICOM."""
    root = tmp_path_factory.mktemp("arc")
    sim = simulate("TRM", reference_mm=X, n_frames=4, interval_s=3.0)
    p = sim.problem
    settings = ImageSettings(i0_quanta=160000.0)
    for fmt in ("tiff", "dicom"):
        write_image_arc(root / fmt, GEOMETRY, sim.truth_points_mm, p.time_s, p.gantry_deg, image_format=fmt,
                        settings=settings, truth_path=root / f"truth_{fmt}.csv")  # fmt: skip
    (root / "geometry.toml").write_text(GEOMETRY.to_toml())
    (root / "reference.csv").write_text("point,lr_mm,ap_mm,si_mm\n" + "".join(
        f"{i},{float(a)!r},{float(b)!r},{float(c)!r}\n" for i, (a, b, c) in enumerate(X)))  # fmt: skip
    return root, sim


def test_dicom_and_tiff_folders_give_the_same_frames(arc):
    root, sim = arc
    for fmt in ("tiff", "dicom"):
        frames, failures = read_image_folder(root / fmt, GEOMETRY)
        assert failures == []
        assert [f.frame for f in frames] == [0, 1, 2, 3]
        np.testing.assert_allclose([f.time_s for f in frames], sim.problem.time_s, atol=1e-6)
        np.testing.assert_allclose([f.gantry_deg for f in frames], sim.problem.gantry_deg, atol=1e-6)
    a = read_image_folder(root / "tiff", GEOMETRY)[0][2].load()
    b = read_image_folder(root / "dicom", GEOMETRY)[0][2].load()
    assert a.shape == b.shape == (GEOMETRY.rows, GEOMETRY.columns)


def test_folder_level_errors(tmp_path):
    with pytest.raises(InputError, match="folder not found"):
        read_image_folder(tmp_path / "nope", GEOMETRY)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty folder"):
        read_image_folder(tmp_path / "empty", GEOMETRY)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("not an image")
    with pytest.raises(InputError, match=r"notes\.txt: not a readable DICOM file"):
        read_image_folder(tmp_path / "junk", GEOMETRY)


def test_bad_files_fail_one_by_one_and_the_others_go_on(tmp_path, arc):
    root, _ = arc
    folder = tmp_path / "mixed"
    folder.mkdir()
    good = sorted((root / "dicom").glob("*.dcm"))
    image = read_image_folder(root / "dicom", GEOMETRY)[0][0].load()
    for path in good[:2]:
        (folder / path.name).write_bytes(path.read_bytes())
    write_dicom(folder / "wrong_spacing.dcm", image, replace(GEOMETRY, pixel_mm=0.4), instance_number=10,
                time_s=30.0, gantry_deg=0.0)  # fmt: skip
    write_dicom(folder / "no_gantry.dcm", image, GEOMETRY, instance_number=11, time_s=33.0, gantry_deg=0.0)
    import pydicom

    ds = pydicom.dcmread(str(folder / "no_gantry.dcm"))
    del ds.GantryAngle
    ds.save_as(str(folder / "no_gantry.dcm"))
    (folder / "broken.dcm").write_bytes(b"DICM" + b"\0" * 10)
    frames, failures = read_image_folder(folder, GEOMETRY)
    assert [f.frame for f in frames] == [0, 1]
    messages = dict(failures)
    assert "ImagePlanePixelSpacing" in messages[str(folder / "wrong_spacing.dcm")]
    assert "without GantryAngle" in messages[str(folder / "no_gantry.dcm")]
    assert str(folder / "broken.dcm") in messages


def test_frames_csv_naming_a_missing_file_or_a_wrong_size_image(tmp_path, arc):
    root, _ = arc
    folder = tmp_path / "tif"
    folder.mkdir()
    for name in ("frame_00000.tif", "frame_00001.tif"):
        (folder / name).write_bytes((root / "tiff" / name).read_bytes())
    write_image(folder / "small.tif", np.zeros((100, 100), np.uint16))
    (folder / "frames.csv").write_text(
        "frame,time_s,gantry_deg,file\n0,0,0,frame_00000.tif\n1,3,18,frame_00001.tif\n2,6,36,gone.tif\n3,9,54,small.tif\n"
    )
    run = detect_images(folder, GEOMETRY, X)
    assert run.frame.tolist() == [0, 1]
    messages = [m for _, m in run.failures]
    assert any("gone.tif: file not found (frames.csv row 4)" in m for m in messages)
    assert any("small.tif: image is 100 x 100 pixels, geometry says 1024 x 768" in m for m in messages)


def test_inverted_dicom_and_bright_tiff_are_honoured(tmp_path, arc):
    root, sim = arc
    image = read_image_folder(root / "dicom", GEOMETRY)[0][1].load()
    phi = float(sim.problem.kv_source_deg[1])
    reference = identify_endpoints(image, GEOMETRY, X, phi).pixels
    folder = tmp_path / "inv"
    write_dicom(folder / "a.dcm", image, GEOMETRY, instance_number=1, time_s=0.0,
                gantry_deg=sim.problem.gantry_deg[1], intensity_sign=-1)  # fmt: skip
    run = detect_images(folder, GEOMETRY, X)
    np.testing.assert_allclose(run.pixels[0], reference, atol=1e-6)
    bright = tmp_path / "bright"
    write_image(bright / "a.tif", (65535 - image.astype(np.int64)).astype(np.uint16))
    (bright / "frames.csv").write_text(
        f"frame,time_s,gantry_deg,file\n0,0,{float(sim.problem.gantry_deg[1])!r},a.tif\n"
    )
    run = detect_images(bright, replace(GEOMETRY, marker_polarity="bright"), X)
    np.testing.assert_allclose(run.pixels[0], reference, atol=1e-6)


def test_receptor_translation_is_removed_so_the_rays_are_right(tmp_path):
    shifted = replace(GEOMETRY, u0_mm=1.94, v0_mm=-0.97)  # the imager's real piercing point: 5 px, 2.5 px
    phi = 0.0 + GEOMETRY.kv_offset_deg
    image = render_projection(shifted, X, phi, anatomy=SMOOTH, settings=ImageSettings(i0_quanta=160000.0))
    write_dicom(tmp_path / "a.dcm", image, shifted, instance_number=1, time_s=0.0, gantry_deg=0.0)
    run = detect_images(tmp_path, GEOMETRY, X)  # detection with the nominal geometry
    _, rays = GEOMETRY.backproject(run.pixels[0], phi)
    _, true_rays = shifted.backproject(shifted.project(X, phi), phi)
    assert np.degrees(np.arccos(np.clip(np.sum(rays * true_rays, axis=1), -1, 1))).max() < 0.02


# ---------------------------------------------------------------------------- command line
def test_detect_command_writes_contract_detections_and_figures(tmp_path, arc, capsys):
    root, sim = arc
    out = tmp_path / "detections.csv"
    status = main(["detect", "--geometry", str(root / "geometry.toml"), "--reference", str(root / "reference.csv"),
                   "--images", str(root / "tiff"), "--out", str(out), "--figures", str(tmp_path / "fig"),
                   "--figure-frames", "1"])  # fmt: skip
    assert status == 0
    det = read_detections(out, 4)
    assert det.frame.tolist() == [0, 1, 2, 3]
    assert "confidence" in det.extra
    found = det.mask
    assert found.mean() >= 0.9  # measured 1.0
    err = np.abs(det.pixels[found] - sim.pixels_exact[found])
    assert np.median(err) < 0.5
    assert (tmp_path / "fig" / "identification_frame_00001.png").stat().st_size > 10000


def test_detect_command_reports_failed_frames_and_bad_folders(tmp_path, arc, capsys):
    root, _ = arc
    folder = tmp_path / "imgs"
    folder.mkdir()
    (folder / "frame_00000.tif").write_bytes((root / "tiff" / "frame_00000.tif").read_bytes())
    (folder / "frames.csv").write_text("frame,time_s,gantry_deg,file\n0,0,0,frame_00000.tif\n1,3,18,missing.tif\n")
    args = ["detect", "--geometry", str(root / "geometry.toml"), "--reference", str(root / "reference.csv")]
    status = main([*args, "--images", str(folder), "--out", str(tmp_path / "d.csv")])
    err = capsys.readouterr().err
    assert status == 1
    assert "missing.tif: file not found" in err and "1 frame(s) failed: missing.tif" in err
    (tmp_path / "empty").mkdir()
    status = main([*args, "--images", str(tmp_path / "empty"), "--out", str(tmp_path / "e.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "empty folder" in err[0]


def test_touching_markers_occur_in_the_simulated_arcs():
    phis = np.arange(0.0, 360.0, 2.0)
    px = GEOMETRY.project(np.broadcast_to(X, (phis.size, 4, 3)), phis[:, None])
    sep = marker_separation_px(px)
    assert 0.03 < np.mean(sep < 3.0) < 0.3  # a few angles near 70 and 250 deg
    assert Path(__file__).name == "test_detect.py"


def test_ridge_image_keeps_a_thin_ridge_and_removes_a_step_edge():
    from pm3opt.detect.filters import ridge_image

    yy, xx = np.mgrid[0:60, 0:60].astype(np.float32)
    image = np.where(xx > 30, 1.0, 0.0).astype(np.float32) + 0.01 * yy  # a bone-like edge on a gradient
    image[:, 15] += 0.3  # a thin marker-like ridge
    ridges = ridge_image(image, 7)
    assert ridges[10:50, 15].min() == pytest.approx(0.3, abs=0.02)  # the gradient shaves a little
    assert np.abs(ridges[10:50, 25:36]).max() < 0.03  # of the unit step, only the gradient's shaving
    assert ridge_image(image, 0) is image


def test_fft_template_matching_equals_opencv():
    import cv2

    from pm3opt.detect.filters import bar_templates, match_orientations

    rng = np.random.default_rng(4)
    image = rng.normal(size=(70, 83)).astype(np.float32)
    image[30, 10:60] += 3.0
    templates = bar_templates(17, 8)
    score, orientation = match_orientations(image, templates)
    reference = np.stack([cv2.matchTemplate(image, k, cv2.TM_CCOEFF_NORMED) for k in templates])
    inner = (slice(8, 70 - 8), slice(8, 83 - 8))
    np.testing.assert_allclose(score[inner], reference.max(axis=0), atol=1e-4)
    assert np.mean(orientation[inner] == reference.argmax(axis=0)) > 0.999
    assert orientation[30, 35] == 0 and score[30, 35] > 0.3  # the horizontal bar
    assert not score[:8].any() and not score[:, -8:].any()  # where the template does not fit


def test_segment_distance_and_marker_subtraction():
    from pm3opt.detect.endpoints import subtract_marker
    from pm3opt.geometry import segment_distance_px as segment_distance

    a = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert segment_distance(a, np.array([[5.0, -3.0], [5.0, 3.0]])) == 0.0  # crossing
    assert segment_distance(a, np.array([[13.0, 4.0], [20.0, 4.0]])) == pytest.approx(5.0)
    yy, xx = np.mgrid[0:40, 0:60].astype(float)
    bar = 0.5 * np.exp(-0.5 * ((yy - 20.0) / 1.1) ** 2) * ((xx >= 15) & (xx <= 45))
    image = (bar + 0.2).astype(np.float32)
    cleaned = subtract_marker(image, np.array([[15.0, 20.0], [45.0, 20.0]]))
    assert np.abs(cleaned[15:26, 20:41] - 0.2).max() < 0.05  # the bar is gone, the background stays
    assert np.abs(cleaned[:, :8] - 0.2).max() == 0.0  # nothing drawn far from it


@pytest.mark.parametrize("phi_deg", [66.0, 72.0, 246.0, 252.0])
def test_crossing_markers_are_refined_each_with_the_other_subtracted(phi_deg):
    # The markers' projections cross at these angles (test_touching_markers_occur_in_...).
    assert marker_separation_px(GEOMETRY.project(X, phi_deg)[None])[0] < 2.0
    image = render_projection(GEOMETRY, X, phi_deg, anatomy=Anatomy.phantom(2),
                              rng=np.random.default_rng(int(phi_deg)),
                              settings=ImageSettings(i0_quanta=160000.0))  # fmt: skip
    truth = GEOMETRY.project(X, phi_deg)
    joint = identify_endpoints(image, GEOMETRY, X, phi_deg)
    alone = identify_endpoints(image, GEOMETRY, X, phi_deg, DetectorSettings(joint_refinement_px=0.0, raw_fit=False))
    assert joint.found.all()
    assert np.abs(joint.pixels - truth).max() < 1.0
    assert np.nanmax(np.abs(alone.pixels - truth)) > 0.7  # alone, an end runs on into the other marker


def test_phantom_anatomy_has_no_bone_and_no_gas():
    phantom = Anatomy.phantom(0)
    assert phantom.cylinders.shape == (0, 8) and phantom.spheres.shape == (0, 5)
    rays = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    source = np.array([0.0, -1000.0, 0.0])
    assert phantom.line_integrals(source, rays[:1])[0] == pytest.approx(0.019 * 150.0, rel=0.05)
