"""Imager geometry: the contract's formulas, round trips, validation."""

from __future__ import annotations

import numpy as np
import pytest

from pm3opt import Geometry, InputError, kv_source_angle_deg


def test_source_and_axes_follow_the_contract():
    g = Geometry()
    np.testing.assert_allclose(g.source_mm(0.0), [0.0, 1000.0, 0.0], atol=1e-12)  # 0 deg: anterior
    np.testing.assert_allclose(g.source_mm(90.0), [1000.0, 0.0, 0.0], atol=1e-9)  # 90 deg: patient left


def test_isocentre_projects_to_detector_centre_plus_piercing_offset():
    g = Geometry(u0_mm=1.5, v0_mm=-0.5)
    uv = g.project_to_detector_mm(np.zeros(3), 37.0)
    np.testing.assert_allclose(uv, [1.5, -0.5], atol=1e-12)


def test_magnification_is_sid_over_sad():
    g = Geometry()
    # A point 10 mm along si at the isocentre lands 15 mm up the detector (v axis = +si).
    np.testing.assert_allclose(g.project_to_detector_mm([0.0, 0.0, 10.0], 123.0), [0.0, 15.0], atol=1e-12)


def test_pixels_convention_row_zero_is_top():
    g = Geometry()
    col, row = g.project([0.0, 0.0, 10.0], 0.0)
    assert col == pytest.approx(g.center_col)
    assert row < g.center_row  # superior is up, towards row 0


@pytest.mark.parametrize("flexmap", [False, True])
@pytest.mark.parametrize("flips", [(False, False), (True, False), (False, True), (True, True)])
def test_project_backproject_round_trip(rng, flexmap, flips):
    extra = dict(u0_amp_mm=0.8, u0_phase_deg=30.0, v0_amp_mm=-0.4, v0_phase_deg=-70.0) if flexmap else {}
    g = Geometry(flip_u=flips[0], flip_v=flips[1], u0_mm=0.3, v0_mm=-0.2, **extra)
    phi = rng.uniform(0, 360, size=(50, 1))
    points = rng.normal(scale=30.0, size=(50, 4, 3))
    pixels = g.project(points, phi)
    sources, directions = g.backproject(pixels, phi)
    assert pixels.shape == (50, 4, 2)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0, atol=1e-14)
    # Each point lies on its ray: the component of (p - s) normal to the ray vanishes.
    rel = points - sources
    normal = rel - np.sum(rel * directions, axis=-1, keepdims=True) * directions
    assert np.max(np.linalg.norm(normal, axis=-1)) < 1e-9


def test_kv_source_angle_prefers_direct_values():
    phi = kv_source_angle_deg([0.0, 10.0, 20.0], 90.0, [np.nan, 5.0, np.nan])
    np.testing.assert_allclose(phi, [90.0, 5.0, 110.0])


def test_geometry_toml_round_trip(tmp_path):
    g = Geometry(kv_offset_deg=-90.0, u0_amp_mm=0.5, flip_v=True, marker_polarity="bright")
    path = tmp_path / "geometry.toml"
    path.write_text(g.to_toml())
    assert Geometry.from_toml(path) == g


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("sad_mm = 0\n", "sad_mm must be positive"),
        ("sad_mm = -5\n", "sad_mm must be positive"),
        ("pixel_mm = 0\n", "pixel_mm must be positive"),
        ("sid_mm = 900\n", "sid_mm must exceed sad_mm"),
        ("sid_mm = 1000\n", "sid_mm must exceed sad_mm"),
        ("sid_mm = 'far'\n", "sid_mm must be a number"),
        ("sid_mm = nan\n", "sid_mm must be finite"),
    ],
)
def test_bad_geometry_values_name_the_field(tmp_path, text, message):
    base = Geometry().to_toml().splitlines()
    key = text.split("=")[0].strip()
    lines = [line for line in base if not line.startswith(key + " ")] + [text.strip()]
    path = tmp_path / "geometry.toml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=message) as info:
        Geometry.from_toml(path)
    assert str(path) in str(info.value)


def test_missing_geometry_file_and_key(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        Geometry.from_toml(tmp_path / "nope.toml")
    path = tmp_path / "g.toml"
    path.write_text("sad_mm = 1000.0\n")
    with pytest.raises(InputError, match="missing key"):
        Geometry.from_toml(path)
    path.write_text("sad_mm = [\n")
    with pytest.raises(InputError, match="not valid TOML"):
        Geometry.from_toml(path)
