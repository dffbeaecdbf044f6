"""The .xim reader: a file written in the format pylinac's XIM reader reads, read back."""

from __future__ import annotations

import numpy as np
import pytest

from pm3opt.detect import detect_images, read_image_folder
from pm3opt.detect.xim import read_xim, write_xim
from pm3opt.errors import InputError
from pm3opt.geometry import Geometry
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, render_projection


def test_xim_round_trip_keeps_pixels_and_header(tmp_path):
    rng = np.random.default_rng(3)
    pixels = rng.integers(0, 16384, size=(48, 64))
    pixels[5:9] += 200_000  # differences needing 2 and 4 bytes
    pixels[20, 7] = -3
    props = {"GantryRtn": 181.25, "PixelWidth": 0.0388, "PixelHeight": 0.0388, "KVKiloVolts": 100, "Label": "kV"}
    path = tmp_path / "frame.xim"
    write_xim(path, pixels, props)
    image = read_xim(path)
    assert np.array_equal(image.pixels, pixels)
    assert image.properties == props
    assert image.format_id.startswith("VMS.XI")


def test_xim_agrees_with_pylinac_when_installed(tmp_path):
    xim = pytest.importorskip("pylinac.core.image").XIM
    pixels = np.random.default_rng(1).integers(0, 4000, size=(30, 40))
    write_xim(tmp_path / "a.xim", pixels, {"GantryRtn": 10.0})
    other = xim(tmp_path / "a.xim")
    assert np.array_equal(other.array, pixels) and other.properties["GantryRtn"] == 10.0


def test_bad_xim_files_give_one_line_errors(tmp_path):
    (tmp_path / "junk.xim").write_bytes(b"not an xim file at all")
    with pytest.raises(InputError, match=r"junk\.xim: not a \.xim file"):
        read_xim(tmp_path / "junk.xim")
    write_xim(tmp_path / "cut.xim", np.ones((10, 10), dtype=int))
    data = (tmp_path / "cut.xim").read_bytes()
    (tmp_path / "cut.xim").write_bytes(data[:40])
    with pytest.raises(InputError, match="truncated"):
        read_xim(tmp_path / "cut.xim")


def test_xim_folder_is_identified_and_its_header_checked(tmp_path):
    geometry = Geometry()
    phi = 40.0
    gantry = phi - geometry.kv_offset_deg
    image = render_projection(geometry, TWO_MARKER_REFERENCE_MM, phi)
    header = {"GantryRtn": gantry % 360.0, "PixelWidth": geometry.pixel_mm / 10, "PixelHeight": geometry.pixel_mm / 10}
    write_xim(tmp_path / "f0.xim", image, header)
    write_xim(tmp_path / "f1.xim", image, {**header, "PixelWidth": 0.05})
    write_xim(tmp_path / "f2.xim", image, {**header, "GantryRtn": gantry + 3.0})
    (tmp_path / "frames.csv").write_text(
        f"frame,time_s,gantry_deg,file\n0,0.0,{gantry},f0.xim\n1,0.5,{gantry},f1.xim\n2,1.0,{gantry},f2.xim\n"
    )
    frames, failures = read_image_folder(tmp_path, geometry)
    assert len(frames) == 3 and not failures
    run = detect_images(tmp_path, geometry, TWO_MARKER_REFERENCE_MM)
    assert list(run.frame) == [0]
    messages = " ".join(m for _, m in run.failures)
    assert "PixelWidth" in messages and "GantryRtn" in messages
    truth = geometry.project(TWO_MARKER_REFERENCE_MM, phi)
    assert np.nanmax(np.abs(run.pixels[0] - truth)) < 3.0
