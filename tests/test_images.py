"""The kV image simulator: analytic line integrals, rendering, writers, ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from pm3opt.geometry import Geometry
from pm3opt.simulate.images import (
    MARKER_LENGTH_MM,
    TWO_MARKER_REFERENCE_MM,
    Anatomy,
    ImageSettings,
    _segment_chords,
    marker_polylines,
    marker_separation_px,
    render_projection,
    write_dicom,
    write_image,
    write_image_arc,
)

GEOMETRY = Geometry()


def test_two_marker_reference_is_two_10mm_markers_inclined_to_si():
    ends = TWO_MARKER_REFERENCE_MM.reshape(2, 2, 3)
    lengths = np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)
    np.testing.assert_allclose(lengths, MARKER_LENGTH_MM, rtol=0, atol=1e-12)
    # The first point of each marker is its superior end, by a clear margin (order along v).
    assert np.all(ends[:, 0, 2] - ends[:, 1, 2] > 5.0)


def test_chord_through_a_cylinder_perpendicular_and_beyond_its_end():
    a, b = np.array([-5.0, 0.0, 0.0]), np.array([5.0, 0.0, 0.0])
    source = np.array([0.0, 1000.0, 0.0])
    # Rays towards -ap through points on the lr axis at lr = 0 (inside) and lr = 6 (beyond the end).
    targets = np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 0.0, 0.1]])
    d = targets - source
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    chords = _segment_chords(source, d, a, b, radius=0.14)
    assert chords[0] == pytest.approx(0.28, abs=1e-9)  # through the axis: the diameter
    assert chords[1] == 0.0
    assert chords[2] == pytest.approx(2 * np.sqrt(0.14**2 - 0.1**2), rel=1e-6)


def test_body_line_integral_is_the_ellipse_chord():
    anatomy = Anatomy((150.0, 100.0), (0.0, 0.0), 0.02, np.zeros((0, 8)), np.zeros((0, 5)), np.zeros((0, 5)))
    source = np.array([0.0, 1000.0, 0.0])
    d = np.array([[0.0, -1.0, 0.0], [1.0, -1000.0 / 1000.0, 0.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    total = anatomy.line_integrals(source, d)
    assert total[0] == pytest.approx(0.02 * 200.0, rel=1e-9)  # along ap through the centre: 2 b
    assert 0.0 <= total[1] < total[0]


def test_bent_marker_keeps_its_ends_and_bends_by_the_sagitta():
    ends = TWO_MARKER_REFERENCE_MM.reshape(2, 2, 3)
    lines = marker_polylines(ends, bend_mm=0.3, bend_directions=np.array([[1.0, 0, 0], [0, 1.0, 0]]), pieces=8)
    np.testing.assert_allclose(lines[:, 0], ends[:, 0], atol=1e-12)
    np.testing.assert_allclose(lines[:, -1], ends[:, 1], atol=1e-12)
    chord_mid = 0.5 * (ends[:, 0] + ends[:, 1])
    np.testing.assert_allclose(np.linalg.norm(lines[:, 4] - chord_mid, axis=1), 0.3, atol=1e-12)


def test_separation_of_crossing_and_parallel_projections():
    crossing = np.array([[[0, 0], [10, 10], [0, 10], [10, 0]]], dtype=float)
    parallel = np.array([[[0, 0], [10, 0], [0, 3], [10, 3]]], dtype=float)
    assert marker_separation_px(crossing)[0] == 0.0
    assert marker_separation_px(parallel)[0] == pytest.approx(3.0)


def test_rendered_projection_is_16_bit_with_dark_markers_at_the_true_endpoints():
    phi = 30.0
    image = render_projection(GEOMETRY, TWO_MARKER_REFERENCE_MM, phi, noise=False)
    assert image.dtype == np.uint16 and image.shape == (GEOMETRY.rows, GEOMETRY.columns)
    truth = GEOMETRY.project(TWO_MARKER_REFERENCE_MM, phi)
    without = render_projection(GEOMETRY, TWO_MARKER_REFERENCE_MM + np.array([0.0, 0.0, 200.0]), phi, noise=False)
    dip = without.astype(float) - image.astype(float)
    for j in range(2):
        a, b = truth[2 * j], truth[2 * j + 1]
        for f in (0.2, 0.5, 0.8):  # on the marker: a clear dip
            col, row = np.rint(a + f * (b - a)).astype(int)
            assert dip[row - 1 : row + 2, col - 1 : col + 2].max() > 0.1 * without[row, col]
        axis = (b - a) / np.linalg.norm(b - a)
        for end, sign in ((a, -1), (b, 1)):  # 3 px beyond each end: no gold
            col, row = np.rint(end + sign * 3.0 * axis).astype(int)
            assert abs(dip[row, col]) <= 2


def test_noise_is_poisson_like_and_seeded():
    settings = ImageSettings(electronic_noise=0.0, blur_px=0.0, scatter_fraction=0.0)
    rng = np.random.default_rng(5)
    a = render_projection(GEOMETRY, TWO_MARKER_REFERENCE_MM, 0.0, settings=settings, rng=rng)
    b = render_projection(GEOMETRY, TWO_MARKER_REFERENCE_MM, 0.0, settings=settings, rng=np.random.default_rng(5))
    mean = render_projection(GEOMETRY, TWO_MARKER_REFERENCE_MM, 0.0, settings=settings, noise=False)
    np.testing.assert_array_equal(a, b)
    window = (slice(100, 160), slice(100, 160))  # smooth body region
    resid = a[window].astype(float) - mean[window].astype(float)
    expected = np.sqrt(np.mean(mean[window].astype(float) - settings.offset))
    assert resid.std() == pytest.approx(expected, rel=0.15)


def test_dicom_carries_the_contract_tags(tmp_path):
    import pydicom

    image = (np.arange(GEOMETRY.rows * GEOMETRY.columns) % 60000).astype(np.uint16).reshape(GEOMETRY.rows, -1)
    path = tmp_path / "one.dcm"
    write_dicom(path, image, GEOMETRY, instance_number=7, time_s=12.5, gantry_deg=42.0)
    ds = pydicom.dcmread(str(path))
    assert int(ds.InstanceNumber) == 7
    assert float(ds.GantryAngle) == pytest.approx(42.0)
    assert float(ds.RTImageSID) == GEOMETRY.sid_mm and float(ds.RadiationMachineSAD) == GEOMETRY.sad_mm
    assert [float(v) for v in ds.ImagePlanePixelSpacing] == [GEOMETRY.pixel_mm] * 2
    assert int(ds.PixelIntensityRelationshipSign) == 1
    assert ds.AcquisitionDateTime.endswith("08001" + "2.500000")
    assert len(ds.XRayImageReceptorTranslation) == 3
    np.testing.assert_array_equal(ds.pixel_array, image)


@pytest.mark.parametrize("suffix", [".tif", ".png"])
def test_16_bit_images_round_trip(tmp_path, suffix):
    import cv2

    image = (np.arange(GEOMETRY.rows * GEOMETRY.columns) % 65536).astype(np.uint16).reshape(GEOMETRY.rows, -1)
    write_image(tmp_path / f"a{suffix}", image)
    back = cv2.imread(str(tmp_path / f"a{suffix}"), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, image)


def test_arc_writer_writes_frames_csv_and_truth_beside_the_images(tmp_path):
    pts = np.broadcast_to(TWO_MARKER_REFERENCE_MM, (2, 4, 3))
    write_image_arc(tmp_path / "images", GEOMETRY, pts, [0.0, 3.0], [0.0, 18.0], image_format="png")
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == [
        "frame_00000.png",
        "frame_00001.png",
        "frames.csv",
    ]
    lines = (tmp_path / "truth_pixels.csv").read_text().splitlines()
    assert lines[0].startswith("frame,time_s,gantry_deg,point,col_px,row_px") and len(lines) == 1 + 8


def test_simulate_command_with_images(tmp_path):
    from pm3opt.cli import main
    from pm3opt.io import read_reference

    out = tmp_path / "sim"
    assert main(["simulate", "--scenario", "TRM", "--out", str(out), "--frames", "2", "--images",
                 "--image-format", "tiff", "--bend-mm", "0.2"]) == 0  # fmt: skip
    np.testing.assert_allclose(read_reference(out / "reference.csv").points_mm, TWO_MARKER_REFERENCE_MM, atol=1e-12)
    assert (out / "images" / "frames.csv").exists() and (out / "truth_pixels.csv").exists()
    assert len(list((out / "images").glob("*.tif"))) == 2


def test_simulate_command_renders_the_phantom_anatomy(tmp_path):
    from pm3opt.cli import main
    from pm3opt.detect.readers import read_image_folder
    from pm3opt.geometry import Geometry

    for anatomy in ("abdomen", "phantom"):
        out = tmp_path / anatomy
        assert main(["simulate", "--scenario", "TRM", "--out", str(out), "--frames", "2", "--images",
                     "--image-format", "tiff", "--anatomy", anatomy]) == 0  # fmt: skip
    geometry = Geometry.from_toml(tmp_path / "phantom" / "geometry.toml")
    mean = {a: float(read_image_folder(tmp_path / a / "images", geometry)[0][0].load().mean())
            for a in ("abdomen", "phantom")}  # fmt: skip
    assert mean["phantom"] > 2 * mean["abdomen"]  # a smaller block without bone lets more x-rays through
