"""A second kV projection generator, written independently of :mod:`.images`.

The identification is tuned on :mod:`.images`; this generator exists so that it is never
scored only on the images it was tuned on. Everything that could be shared is done
differently:

- **markers**: a local parallel-beam model per marker instead of exact cone-beam rays.
  The 3D axis (a circular arc when bent, instead of a parabola) is projected to a 2D
  polyline; each pixel is sampled at 4 x 4 Gauss-Legendre nodes (instead of a regular
  grid) and the gold chord of each node is computed from its distance to that polyline:
  the infinite cylinder's chord ``2 sqrt(R^2 - rho^2) / sin(theta)`` (``theta`` the angle
  between the marker and the central ray through it) clipped to the part of the ray's
  axial interval that lies between the end faces. The beam is polychromatic: three
  energies with their own gold attenuation (beam hardening), instead of one effective
  coefficient.
- **anatomy**: built in projection space, not from 3D shapes: textured cylindrical
  shells around the rotation axis (1/f^2 noise, projected at the two crossings of each
  ray), rib-like curved bands with bright cortical edges that sweep across the image with
  the gantry angle, a vertebral column (two bands with sharp edges), a gas pocket (a dark
  ellipse moving like a point at depth) and a diaphragm edge.
- **detector**: a point-spread function with a long tail (a 0.45 px Gaussian core plus
  10 % glare of 6 px), scatter that falls off from the image centre plus a constant,
  Gaussian quantum noise with a Swank factor and a correlated component, a per-pixel gain
  pattern left after flat-field correction, column stripes, and 14-bit values.

The ground truth is the contract's projection of the endpoints (``Geometry.project``), as
for :mod:`.images`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from ..geometry import Geometry

__all__ = ["NOISE_MODEL", "IndependentScene", "expected_independent", "render_independent"]

FloatArray = NDArray[np.float64]

#: Polychromatic gold: (weight, attenuation per mm) of three energy bins.
GOLD_SPECTRUM = ((0.25, 2.5), (0.5, 6.0), (0.25, 13.0))
_GL_NODES = np.array([-0.861136311594053, -0.339981043584856, 0.339981043584856, 0.861136311594053]) / 2
_GL_WEIGHTS = np.array([0.347854845137454, 0.652145154862546, 0.652145154862546, 0.347854845137454]) / 2


@dataclass(frozen=True)
class IndependentScene:
    """One arc's anatomy and detector of the independent generator (drawn from ``seed``).

    Attributes
    ----------
    seed : int
    quanta : float
        Mean detected quanta per pixel behind the patient's mean path (sets the noise;
        about 700 is the demo's level, 175 four times fewer photons).
    bend_mm : float
        Sagitta of a circular-arc bend of each marker.
    """

    seed: int = 0
    quanta: float = 700.0
    bend_mm: float = 0.0
    marker_radius_mm: float = 0.14

    def __post_init__(self) -> None:
        if not (self.quanta > 0 and math.isfinite(self.quanta)) or self.bend_mm < 0 or self.marker_radius_mm <= 0:
            raise InputError("independent scene: quanta and marker_radius_mm must be > 0, bend_mm >= 0")


def _fractal(rng: np.random.Generator, shape: tuple[int, int], power: float) -> FloatArray:
    """Zero-mean, unit-sd 1/f^power noise (periodic), by FFT."""
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    spectrum = (rng.normal(size=f.shape) + 1j * rng.normal(size=f.shape)) / f ** (power / 2)
    spectrum[0, 0] = 0
    field = np.fft.irfft2(spectrum, s=shape)
    return (field - field.mean()) / (field.std() + 1e-12)


class _Arc:
    """The drawn anatomy and detector of one scene (cached per scene and geometry)."""

    def __init__(self, scene: IndependentScene, geometry: Geometry) -> None:
        rng = np.random.default_rng(scene.seed + 777_001)
        self.rng_noise = np.random.default_rng(scene.seed + 31)
        self.geometry = geometry
        self.shells = [
            (float(rng.uniform(60, 160)), 0.06 * _fractal(rng, (256, 720), 2.2), float(rng.uniform(0.5, 1.5)))
            for _ in range(3)
        ]
        self.body = (float(rng.uniform(160, 190)), float(rng.uniform(105, 130)))
        self.ribs = [
            (float(rng.uniform(50, 150)), float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(-60, 60)),
             float(rng.uniform(-0.004, 0.004)), float(rng.uniform(4, 8)))
            for _ in range(int(rng.integers(3, 6)))
        ]  # fmt: skip
        self.spine = (float(rng.uniform(60, 90)), float(rng.uniform(-0.3, 0.3) + np.pi), float(rng.uniform(16, 22)))
        self.gas = (float(rng.uniform(5, 40)), float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(-25, 25)),
                    float(rng.uniform(6, 14)), float(rng.uniform(4, 9)))  # fmt: skip
        self.diaphragm = (float(rng.uniform(30, 80)), float(rng.uniform(0.002, 0.006)))
        self.gain_pattern = 1.0 + NOISE_MODEL["gain_sd"] * rng.normal(size=(geometry.rows, geometry.columns))
        self.spr = float(rng.uniform(0.5, 1.2))

    def attenuation(self, phi_deg: float) -> FloatArray:
        """The anatomy's line integrals (dimensionless) at one angle, full image."""
        g = self.geometry
        phi = math.radians(phi_deg)
        mag = g.sid_mm / g.sad_mm
        u = (np.arange(g.columns) - g.center_col) * g.pixel_mm / mag  # at the isocentre
        z = (g.center_row - np.arange(g.rows)) * g.pixel_mm / mag
        a, b = self.body
        # Body: chord of an ellipse rotated by phi (parallel beam at the isocentre plane).
        ca, sa = math.cos(phi), math.sin(phi)
        width = np.sqrt((a * ca) ** 2 + (b * sa) ** 2)
        chord = 2 * a * b * np.sqrt(np.clip(1 - (u / width) ** 2, 0, None)) / width
        total = np.broadcast_to(0.019 * chord[None, :], (g.rows, g.columns)).copy()
        for radius, texture, weight in self.shells:
            s = np.clip(u / radius, -0.999, 0.999)
            rows_t = np.clip((z + 150.0) / 300.0 * (texture.shape[0] - 1), 0, texture.shape[0] - 1)
            for alpha in (phi + np.arcsin(s), phi + np.pi - np.arcsin(s)):
                cols_t = (alpha % (2 * np.pi)) / (2 * np.pi) * texture.shape[1]
                path = weight / np.sqrt(1 - s * s)
                total += _lookup(texture, rows_t, cols_t) * np.minimum(path, 4.0)[None, :]
        for radius, alpha, z0, curve, half_width in self.ribs:
            u_c = radius * math.sin(alpha - phi)
            centre = z0 + curve * (u - u_c) ** 2
            d = np.abs(z[:, None] - centre[None, :])
            shell = _band(d, half_width) - 0.7 * _band(d, half_width - 1.2)
            total += 0.25 * shell
        r, alpha, half = self.spine
        u_s = r * math.sin(alpha - phi)
        du = np.abs(u - u_s)
        total += (0.35 * _band(du, half) - 0.2 * _band(du, half - 3.0))[None, :]
        r, alpha, z0, ru, rz = self.gas
        u_g = r * math.sin(alpha - phi)
        inside = ((u[None, :] - u_g) / ru) ** 2 + ((z[:, None] - z0) / rz) ** 2
        total -= 0.18 * _band(np.sqrt(inside), 1.0, 0.06)
        level, curvature = self.diaphragm
        edge = level + curvature * u**2
        total -= 0.35 * (1 - _band(z[:, None] - edge[None, :] + 200, 200, 3.0))
        return total


def _band(d: FloatArray, half: float, soft: float = 0.4) -> FloatArray:
    """1 inside ``|d| < half``, 0 outside, with a logistic edge of width ``soft``."""
    return 1.0 / (1.0 + np.exp(np.minimum((np.abs(d) - half) / soft, 60.0)))


def _lookup(texture: FloatArray, rows: FloatArray, cols: FloatArray) -> FloatArray:
    """Texture values at (rows (R,), cols (C,)) by nearest sample, periodic along cols."""
    r = np.rint(rows).astype(int)
    c = np.floor(cols).astype(int) % texture.shape[1]
    return texture[r[:, None], c[None, :]]


def _arc_polyline(ends: FloatArray, bend_mm: float, direction: FloatArray, pieces: int = 8) -> FloatArray:
    """A marker's axis as a circular arc of sagitta ``bend_mm`` (straight when 0), (pieces+1, 3)."""
    a, b = ends
    chord = b - a
    length = float(np.linalg.norm(chord))
    t = np.linspace(0, 1, pieces + 1)
    line = a[None, :] + t[:, None] * chord[None, :]
    if bend_mm <= 0:
        return line
    axis = chord / length
    n = direction - (direction @ axis) * axis
    n /= max(float(np.linalg.norm(n)), 1e-12)
    radius = (bend_mm**2 + (length / 2) ** 2) / (2 * bend_mm)
    x = (t - 0.5) * length
    offset = np.sqrt(np.maximum(radius**2 - x**2, 0.0)) - (radius - bend_mm)
    return line + offset[:, None] * n[None, :]


def _marker_chords(
    geometry: Geometry, polyline_mm: FloatArray, phi_deg: float, radius_mm: float, box: tuple[int, int, int, int]
) -> FloatArray:
    """Gold chord (mm) at the 4 x 4 Gauss-Legendre nodes of each pixel of ``box``,
    shape (h, w, 16); local parallel beam around the marker's centre."""
    row0, row1, col0, col1 = box
    px = geometry.project(polyline_mm, phi_deg)  # (P, 2)
    centre = polyline_mm.mean(axis=0)
    source, direction = geometry.backproject(geometry.project(centre[None], phi_deg), phi_deg)
    ray = direction[0] / np.linalg.norm(direction[0])
    axis = polyline_mm[-1] - polyline_mm[0]
    length = float(np.linalg.norm(axis))
    axis /= length
    cos_t = abs(float(ray @ axis))
    sin_t = max(math.sqrt(max(1 - cos_t * cos_t, 0.0)), 1e-6)
    depth = float(np.linalg.norm(centre - source[0]))
    mag = geometry.sid_mm / depth
    scale = geometry.pixel_mm / mag  # mm at the marker per detector pixel
    q_col = np.arange(col0, col1 + 1)[None, :, None, None] + _GL_NODES[None, None, None, :]
    q_row = np.arange(row0, row1 + 1)[:, None, None, None] + _GL_NODES[None, None, :, None]
    h, w = row1 - row0 + 1, col1 - col0 + 1
    q = np.stack(np.broadcast_arrays(q_col, q_row), axis=-1).reshape(h, w, 16, 2)
    # Nearest point on the projected polyline: perpendicular distance and arc length.
    seg = np.diff(px, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.r_[0.0, np.cumsum(seg_len)]
    best_d = np.full(q.shape[:-1], np.inf)
    best_s = np.zeros(q.shape[:-1])
    for k in range(seg.shape[0]):
        rel = q - px[k]
        denom = max(seg_len[k] ** 2, 1e-12)
        t_raw = (rel @ seg[k]) / denom
        t = np.clip(t_raw, 0.0, 1.0)
        d = np.linalg.norm(rel - t[..., None] * seg[k], axis=-1)
        closer = d < best_d
        best_d = np.where(closer, d, best_d)
        s_here = cum[k] + t_raw * seg_len[k]
        best_s = np.where(closer, s_here, best_s)
    rho = best_d * scale
    inside = np.maximum(radius_mm**2 - rho**2, 0.0)
    half_axial = np.sqrt(inside) * cos_t / sin_t
    a = best_s * scale / sin_t  # axial position of the ray's crossing of the axis
    lo = np.maximum(a - half_axial, 0.0)
    axial_length = max(float(cum[-1]) * scale / sin_t, length) if cos_t < 0.999 else length
    hi = np.minimum(a + half_axial, axial_length)
    if cos_t > 1e-6:
        return np.clip(hi - lo, 0.0, None) / cos_t
    return 2 * np.sqrt(inside) * ((a >= 0) & (a <= axial_length))


def expected_independent(
    geometry: Geometry,
    endpoints_mm: ArrayLike,
    phi_deg: float,
    scene: IndependentScene | None = None,
    *,
    bend_directions: ArrayLike | None = None,
) -> FloatArray:
    """The expected detected quanta per pixel (before noise, gain pattern and the 14-bit
    scaling), float64, shape (rows, columns); arguments as :func:`render_independent`.
    The noise :func:`render_independent` adds to this image is described by :data:`NOISE_MODEL`."""
    import cv2

    scene = scene or IndependentScene()
    arc = _arc(scene, geometry)
    ends = np.asarray(endpoints_mm, dtype=float).reshape(-1, 2, 3)
    body = arc.attenuation(float(phi_deg))
    mean_path = float(np.median(body[:, geometry.columns // 3 : 2 * geometry.columns // 3]))
    i0 = scene.quanta * math.exp(mean_path)
    primary = i0 * np.exp(-body)
    bends = None if bend_directions is None else np.asarray(bend_directions, dtype=float)
    for j, pair in enumerate(ends):
        direction = bends[j] if bends is not None else np.array([1.0, 0.0, 0.0])
        line = _arc_polyline(pair, scene.bend_mm, direction)
        p = geometry.project(line, phi_deg)
        box = (max(int(p[:, 1].min()) - 4, 0), min(int(p[:, 1].max()) + 4, geometry.rows - 1),
               max(int(p[:, 0].min()) - 4, 0), min(int(p[:, 0].max()) + 4, geometry.columns - 1))  # fmt: skip
        chords = _marker_chords(geometry, line, phi_deg, scene.marker_radius_mm, box)
        transmission = sum(w * np.exp(-mu * chords) for w, mu in GOLD_SPECTRUM)
        weights = np.outer(_GL_WEIGHTS, _GL_WEIGHTS).ravel()
        mean_t = transmission @ weights
        primary[box[0] : box[1] + 1, box[2] : box[3] + 1] *= mean_t
    core = cv2.GaussianBlur(primary, (0, 0), 0.45)
    glare = cv2.GaussianBlur(primary, (0, 0), 6.0)
    blurred = 0.9 * core + 0.1 * glare
    # Scatter from the patient only: the primary clipped at a few times the level behind it.
    small = cv2.resize(np.minimum(blurred, 4.0 * scene.quanta), (64, 48), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), 6.0)
    yy, xx = np.mgrid[0:48, 0:64]
    falloff = 1.0 - 0.35 * (((xx - 31.5) / 32) ** 2 + ((yy - 23.5) / 24) ** 2)
    scatter = cv2.resize(small * falloff, (geometry.columns, geometry.rows), interpolation=cv2.INTER_LINEAR)
    return np.asarray(blurred + arc.spr * scatter + 0.02 * scene.quanta, dtype=np.float64)


#: The noise model of :func:`render_independent`, in quanta: quantum noise of variance
#: ``expected / SWANK`` split into a white part (weight ``WHITE``) and a part blurred by
#: ``CORRELATED_SIGMA_PX`` (weight ``CORRELATED``), a fixed gain pattern of relative sd
#: ``GAIN_SD``, column stripes of sd ``STRIPE_SD`` times the quanta, electronic noise of
#: sd ``ELECTRONIC_SD``.
NOISE_MODEL = {"swank": 0.8, "white": 0.85, "correlated": 0.5 * 2.4, "correlated_sigma_px": 0.7,
               "gain_sd": 0.004, "stripe_sd": 0.003, "electronic_sd": 2.0}  # fmt: skip


def _arc(scene: IndependentScene, geometry: Geometry, _cache: dict[tuple[IndependentScene, int], _Arc] = {}) -> _Arc:  # noqa: B006 - one arc's drawing per scene
    key = (scene, id(geometry))
    if key not in _cache:
        if len(_cache) > 4:
            _cache.clear()
        _cache[key] = _Arc(scene, geometry)
    return _cache[key]


def render_independent(
    geometry: Geometry,
    endpoints_mm: ArrayLike,
    phi_deg: float,
    scene: IndependentScene | None = None,
    *,
    bend_directions: ArrayLike | None = None,
    noise: bool = True,
) -> NDArray[np.uint16]:
    """Render one projection (detector intensities, markers dark, 14-bit values in uint16).

    Parameters
    ----------
    geometry : Geometry
    endpoints_mm : array_like, shape (2m, 3)
        Marker endpoints (points ``2j, 2j+1`` the ends of marker j).
    phi_deg : float
        kV source angle.
    scene : IndependentScene, optional
    bend_directions : array_like, shape (m, 3), optional
        Bend direction per marker (used when ``scene.bend_mm > 0``).
    noise : bool
        False: the expected image.
    """
    import cv2

    scene = scene or IndependentScene()
    arc = _arc(scene, geometry)
    expected = expected_independent(geometry, endpoints_mm, phi_deg, scene, bend_directions=bend_directions)
    m = NOISE_MODEL
    if noise:
        rng = arc.rng_noise
        white = rng.normal(size=expected.shape)
        correlated = cv2.GaussianBlur(rng.normal(size=expected.shape), (0, 0), m["correlated_sigma_px"])
        quantum = np.sqrt(expected / m["swank"]) * (m["white"] * white + m["correlated"] * correlated)
        stripes = rng.normal(0, m["stripe_sd"] * scene.quanta, size=(1, geometry.columns))
        electronic = rng.normal(0, m["electronic_sd"], expected.shape)
        observed = (expected + quantum) * arc.gain_pattern + stripes + electronic
    else:
        observed = expected
    counts = observed * (4000.0 / scene.quanta) + 300.0
    return np.clip(np.rint(counts), 0, 16383).astype(np.uint16)
