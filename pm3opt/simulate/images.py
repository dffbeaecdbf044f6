"""Realistic kV projection images of two linear gold markers, with known ground truth.

The renderer works in the contract geometry (docs: coordinates, "The imager"): every pixel is a ray
from the source ``s(phi)`` to its detector point, and the image is Beer-Lambert
attenuation of the line integrals along those rays,

    I(col, row) = I0 * B_det[ exp(-int mu_body) * <exp(-mu_gold * l_gold)>_pixel ] + S,

observed with Poisson (quantum) noise and a little electronic noise, and stored as
16-bit detector intensities (more x-rays, higher value: markers are dark).

- ``mu_body``: an anatomy-like phantom made of shapes whose line integrals are analytic:
  the body (an elliptic cylinder of water along si), the spine and ribs (hollow bone
  cylinders: sharp edges), the lung base above the diaphragm dome (a large sphere of
  low attenuation: a strong curved edge), a bowel-gas pocket (a small sphere of air; it is
  dark in the attenuation image, bright in raw intensity) and soft-tissue texture (3D
  Gaussian blobs). It is computed on a half-resolution grid and interpolated.
- ``l_gold``: the chord length of each sub-pixel ray through each marker, a cylinder of
  0.28 mm diameter with flat ends (10 mm long), exactly in 3D (cone beam, oblique
  incidence), optionally bent (a circular-arc-like polyline of several cylinders whose
  ends stay at the marker endpoints), averaged over ``supersample**2`` rays per pixel.
- ``B_det``: detector blur, a Gaussian of ``blur_px`` standard deviation.
- ``S``: scatter, ``scatter_fraction`` times a very wide blur of the primary image.

Ground truth is the cone-beam projection of the marker endpoints (the centres of the
flat end faces), ``Geometry.project``, in pixels.

The two-marker reference :data:`TWO_MARKER_REFERENCE_MM` is used for the image studies:
the paper's simulation points are not the ends of two 10 mm markers.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from ..geometry import Geometry, segment_distance_px

__all__ = [
    "MARKER_DIAMETER_MM",
    "MARKER_LENGTH_MM",
    "TWO_MARKER_REFERENCE_MM",
    "Anatomy",
    "ImageSettings",
    "expected_projection",
    "iter_arc_images",
    "marker_polylines",
    "marker_separation_px",
    "random_marker_pair",
    "render_projection",
    "write_dicom",
    "write_image",
    "write_image_arc",
]

FloatArray = NDArray[np.float64]

MARKER_LENGTH_MM = 10.0
MARKER_DIAMETER_MM = 0.28


def _two_marker_reference() -> FloatArray:
    """Two 10 mm markers, inclined to si (so their ends keep their order along v), about
    12 mm apart; their projections cross or touch near kV source angles of 90 and 270 deg."""
    centres = np.array([[-5.0, 0.0, 2.5], [5.0, 1.0, -2.5]])
    axes = np.array([[0.45, 0.35, 0.82], [-0.40, 0.45, 0.80]])
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    half = 0.5 * MARKER_LENGTH_MM * axes
    # Points 0, 1 = marker A (superior end first), 2, 3 = marker B.
    return np.array([centres[0] + half[0], centres[0] - half[0], centres[1] + half[1], centres[1] - half[1]])


#: Reference endpoints (mm, lr/ap/si) of two linear markers, 10 mm long: points 0, 1 are
#: the ends of marker A, 2, 3 those of marker B; the first of each pair is the superior end.
TWO_MARKER_REFERENCE_MM = _two_marker_reference()


@dataclass(frozen=True)
class ImageSettings:
    """Physics and detector settings of the renderer.

    Attributes
    ----------
    mu_gold_per_mm : float
        Effective linear attenuation of gold for the (hardened) kV beam.
    marker_diameter_mm : float
    i0_quanta : float
        Mean detected quanta per pixel without any object (sets the quantum noise).
    gain : float
        Stored value per detected quantum.
    offset : float
        Stored value added to every pixel (dark level).
    electronic_noise : float
        Standard deviation of additive Gaussian noise, in stored units.
    scatter_fraction : float
        Scatter-to-primary ratio of the (smooth) scatter image.
    blur_px : float
        Standard deviation of the Gaussian detector blur, pixels.
    bend_mm : float
        Sagitta of the marker bend (0: straight); the bend direction is random per marker.
    supersample : int
        Rays per pixel along each axis when rendering the markers.
    """

    mu_gold_per_mm: float = 6.0
    marker_diameter_mm: float = MARKER_DIAMETER_MM
    i0_quanta: float = 40000.0
    gain: float = 1.0
    offset: float = 100.0
    electronic_noise: float = 3.0
    scatter_fraction: float = 0.8
    blur_px: float = 0.6
    bend_mm: float = 0.0
    supersample: int = 5

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not math.isfinite(float(value)) or float(value) < 0:
                raise InputError(f"image settings: {name} must be finite and >= 0, got {value!r}")
        if self.supersample < 1 or self.i0_quanta <= 0 or self.gain <= 0:
            raise InputError("image settings: supersample, i0_quanta and gain must be positive")


# ---------------------------------------------------------------------------- anatomy
def _texture_blobs(
    rng: np.random.Generator,
    n: int,
    half_extent_mm: tuple[float, float, float],
    sigma_mm: tuple[float, float],
    mu_sd_per_mm: float,
) -> FloatArray:
    """``n`` soft-tissue texture blobs, rows ``(lr, ap, si, sigma_mm, mu_per_mm)``: centres
    uniform in the box ``+-half_extent_mm``, widths uniform in ``sigma_mm``, attenuation
    normal around 0 (in this order of draws)."""
    columns = [rng.uniform(-e, e, n) for e in half_extent_mm]
    columns += [rng.uniform(*sigma_mm, n), rng.normal(0.0, mu_sd_per_mm, n)]
    return np.column_stack(columns)


@dataclass(frozen=True)
class Anatomy:
    """An anatomy-like phantom whose line integrals are analytic (attenuation per mm).

    Attributes
    ----------
    body_semi_axes_mm : (float, float)
        Elliptic cylinder of water along si, semi-axes (lr, ap), centred at ``body_centre_mm``.
    cylinders : ndarray, shape (m, 8)
        ``(point lr, ap, si, axis lr, ap, si, radius_mm, mu_per_mm)`` of infinite cylinders
        (bone shells are an outer cylinder plus a negative inner one).
    spheres : ndarray, shape (p, 5)
        ``(centre lr, ap, si, radius_mm, mu_per_mm)`` (lung base, bowel gas).
    blobs : ndarray, shape (q, 5)
        ``(centre lr, ap, si, sigma_mm, mu_per_mm)`` of 3D Gaussian texture blobs.
    """

    body_semi_axes_mm: tuple[float, float]
    body_centre_mm: tuple[float, float]
    mu_water_per_mm: float
    cylinders: FloatArray
    spheres: FloatArray
    blobs: FloatArray

    @classmethod
    def random(cls, seed: int = 0) -> Anatomy:
        """An abdomen-like phantom around the liver, varied by ``seed``."""
        rng = np.random.default_rng(seed)
        cylinders = []
        # Spine: a hollow bone cylinder along si behind the isocentre.
        spine = np.array([rng.uniform(-10, 10), rng.uniform(-85, -65), 0.0, 0, 0, 1])
        cylinders += [[*spine, 20.0, 0.030], [*spine, 15.0, -0.020]]
        # Ribs: thin hollow bone cylinders across the body, tilted towards si.
        for _ in range(rng.integers(3, 6)):
            side = rng.choice([-1.0, 1.0])
            point = np.array([rng.uniform(-60, 60), side * rng.uniform(60, 100), rng.uniform(-90, 90)])
            heading = rng.uniform(0, np.pi)
            axis = np.array([np.cos(heading), np.sin(heading) * 0.3, rng.uniform(0.25, 0.6)])
            axis = axis / np.linalg.norm(axis)
            cylinders += [[*point, *axis, 6.0, 0.030], [*point, *axis, 4.0, -0.022]]
        spheres = [
            # Lung base above the diaphragm dome: much less attenuation than liver.
            [rng.uniform(-20, 40), rng.uniform(-10, 20), rng.uniform(140, 170), 110.0, -0.014],
            # Bowel gas pocket near the target region.
            [rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(-60, -10), rng.uniform(10, 20), -0.019],
        ]
        blobs = _texture_blobs(rng, 30, (120.0, 80.0, 120.0), (6.0, 30.0), 0.003)
        return cls(
            body_semi_axes_mm=(float(rng.uniform(150, 175)), float(rng.uniform(105, 125))),
            body_centre_mm=(0.0, float(rng.uniform(-10, 10))),
            mu_water_per_mm=0.019,
            cylinders=np.array(cylinders, dtype=float),
            spheres=np.array(spheres, dtype=float),
            blobs=blobs,
        )

    @classmethod
    def phantom(cls, seed: int = 0) -> Anatomy:
        """A liver phantom like the paper's (tissue-equivalent bolus material, no bone, no
        gas): an elliptic cylinder of water-like material, 200 x 150 mm, with faint texture
        (the paper's identification figures, 99.98 % / 99.91 % within one pixel, come from
        such a phantom)."""
        rng = np.random.default_rng(seed)
        blobs = _texture_blobs(rng, 12, (80.0, 60.0, 100.0), (10.0, 30.0), 0.0015)
        return cls(
            body_semi_axes_mm=(100.0, 75.0),
            body_centre_mm=(0.0, 0.0),
            mu_water_per_mm=0.019,
            cylinders=np.zeros((0, 8)),
            spheres=np.zeros((0, 5)),
            blobs=blobs,
        )

    @classmethod
    def near_markers(cls, seed: int = 0) -> Anatomy:
        """The abdomen of :meth:`random` plus a bone edge and a gas pocket next to the
        markers: a hollow rib-like bone cylinder whose outer surface passes 3-15 mm from the
        isocentre, and a gas sphere (radius 8-15 mm) whose surface lies 4-15 mm from it. The
        harder scene of the identification study."""
        base = cls.random(seed)
        rng = np.random.default_rng(10_000 + seed)
        axis = np.array([rng.normal(), rng.normal() * 0.5, rng.uniform(0.3, 1.0)])
        axis /= np.linalg.norm(axis)
        side = rng.normal(size=3)
        side -= (side @ axis) * axis
        side /= np.linalg.norm(side)
        outer = float(rng.uniform(5.0, 9.0))
        point = side * (outer + rng.uniform(3.0, 15.0))
        bone = [[*point, *axis, outer, 0.035], [*point, *axis, outer - 2.0, -0.025]]
        radius = float(rng.uniform(8.0, 15.0))
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        gas = [[*(direction * (radius + rng.uniform(4.0, 15.0))), radius, -0.019]]
        return cls(
            body_semi_axes_mm=base.body_semi_axes_mm,
            body_centre_mm=base.body_centre_mm,
            mu_water_per_mm=base.mu_water_per_mm,
            cylinders=np.vstack([base.cylinders, np.array(bone)]),
            spheres=np.vstack([base.spheres, np.array(gas)]),
            blobs=base.blobs,
        )

    def line_integrals(self, source_mm: FloatArray, directions: FloatArray) -> FloatArray:
        """Line integral of the attenuation along rays (dimensionless).

        Parameters
        ----------
        source_mm : ndarray, shape (3,)
        directions : ndarray, shape (..., 3)
            Unit ray directions from the source.

        Returns
        -------
        ndarray, shape (...)
        """
        s = np.asarray(source_mm, dtype=float)
        d = directions
        # Body: elliptic cylinder, chord from the quadratic in the ray parameter.
        a, b = self.body_semi_axes_mm
        cx, cy = self.body_centre_mm
        sx, sy = s[0] - cx, s[1] - cy
        qa = (d[..., 0] / a) ** 2 + (d[..., 1] / b) ** 2
        qb = 2 * (sx * d[..., 0] / a**2 + sy * d[..., 1] / b**2)
        qc = (sx / a) ** 2 + (sy / b) ** 2 - 1
        disc = np.maximum(qb * qb - 4 * qa * qc, 0.0)
        total = self.mu_water_per_mm * np.sqrt(disc) / qa
        for cyl in self.cylinders:
            p, w, radius, mu = cyl[:3], cyl[3:6], cyl[6], cyl[7]
            total += mu * _cylinder_chord(s - p, d, w, radius)
        for sph in self.spheres:
            c, radius, mu = sph[:3], sph[3], sph[4]
            sc = c - s
            along = d @ sc
            dist2 = np.maximum(sc @ sc - along**2, 0.0)
            total += mu * 2 * np.sqrt(np.maximum(radius**2 - dist2, 0.0))
        for blob in self.blobs:
            c, sigma, mu = blob[:3], blob[3], blob[4]
            sc = c - s
            along = d @ sc
            dist2 = np.maximum(sc @ sc - along**2, 0.0)
            total += mu * sigma * math.sqrt(2 * math.pi) * np.exp(-dist2 / (2 * sigma**2))
        return total


def _cylinder_chord(offset: FloatArray, d: FloatArray, axis: FloatArray, radius: float) -> FloatArray:
    """Chord of rays ``offset + t d`` (origin relative to a point on the axis) through an
    infinite cylinder of the given unit ``axis`` and ``radius``, shape ``d.shape[:-1]``."""
    d_perp = d - (d @ axis)[..., None] * axis
    o_perp = offset - (offset @ axis) * axis
    qa = np.einsum("...j,...j->...", d_perp, d_perp)
    qb = 2 * (d_perp @ o_perp)
    qc = o_perp @ o_perp - radius**2
    disc = np.maximum(qb * qb - 4 * qa * qc, 0.0)
    return np.sqrt(disc) / np.maximum(qa, 1e-12)


# ---------------------------------------------------------------------------- markers
def random_marker_pair(
    rng: np.random.Generator,
    *,
    length_mm: float = MARKER_LENGTH_MM,
    separation_mm: tuple[float, float] = (7.0, 15.0),
    max_si_offset_mm: float = 3.0,
) -> FloatArray:
    """A random reference of two linear markers for the harder studies, shape (4, 3).

    Each marker's axis is uniform on the sphere (every inclination, so that a marker lying
    near a transverse plane is seen end-on at some gantry angles); the centres are
    ``separation_mm`` apart, mostly in the transverse plane (si offset at most
    ``max_si_offset_mm``), so that the projections touch or cross at some angles. Points
    0, 1 are marker A (the superior end first), 2, 3 marker B.
    """
    axes = rng.normal(size=(2, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    axes *= np.where(axes[:, 2:3] < 0, -1.0, 1.0)  # superior end first
    heading = rng.uniform(0, 2 * np.pi)
    distance = rng.uniform(*separation_mm)
    offset = np.array([distance * np.cos(heading), distance * np.sin(heading), rng.uniform(-1, 1) * max_si_offset_mm])
    centre = rng.uniform(-3.0, 3.0, 3)
    centres = np.stack([centre + 0.5 * offset, centre - 0.5 * offset])
    half = 0.5 * length_mm * axes
    return np.array([centres[0] + half[0], centres[0] - half[0], centres[1] + half[1], centres[1] - half[1]])


def marker_polylines(
    endpoints_mm: ArrayLike, bend_mm: float = 0.0, bend_directions: ArrayLike | None = None, pieces: int = 8
) -> FloatArray:
    """Axis polylines of the markers, shape (m, pieces + 1, 3).

    Parameters
    ----------
    endpoints_mm : array_like, shape (m, 2, 3)
        The two ends of each marker.
    bend_mm : float
        Sagitta: the largest distance of the axis from the straight line between the ends.
    bend_directions : array_like, shape (m, 3), optional
        Direction of the bend of each marker (made perpendicular to the marker).
    """
    ends = np.asarray(endpoints_mm, dtype=float)
    t = np.linspace(0.0, 1.0, pieces + 1)
    line = ends[:, None, 0] + t[None, :, None] * (ends[:, None, 1] - ends[:, None, 0])
    if bend_mm == 0.0 or bend_directions is None:
        return line
    axis = ends[:, 1] - ends[:, 0]
    axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    bend = np.asarray(bend_directions, dtype=float)
    bend = bend - np.sum(bend * axis, axis=1, keepdims=True) * axis
    bend = bend / np.maximum(np.linalg.norm(bend, axis=1, keepdims=True), 1e-12)
    profile = 4.0 * t * (1.0 - t)  # parabola, 1 at the middle, 0 at the ends
    return line + bend_mm * profile[None, :, None] * bend[:, None, :]


def _segment_chords(source_mm: FloatArray, d: FloatArray, a: FloatArray, b: FloatArray, radius: float) -> FloatArray:
    """Chord of rays from the source (unit directions ``d``, shape (..., 3)) through the
    flat-ended cylinder from ``a`` to ``b`` of the given radius, shape ``d.shape[:-1]``."""
    length = float(np.linalg.norm(b - a))
    w = (b - a) / length
    offset = source_mm - a
    chord = _cylinder_chord(offset, d, w, radius)
    # Axial extent of the chord: centred where the ray is closest to the axis.
    dw = d @ w
    d_perp = d - dw[..., None] * w
    o_perp = offset - (offset @ w) * w
    qa = np.maximum(np.einsum("...j,...j->...", d_perp, d_perp), 1e-12)
    t_mid = -(d_perp @ o_perp) / qa  # ray parameter of the chord middle
    axial_mid = offset @ w + t_mid * dw
    half = 0.5 * chord * np.abs(dw)
    lo = np.maximum(axial_mid - half, 0.0)
    hi = np.minimum(axial_mid + half, length)
    inside = (axial_mid >= 0) & (axial_mid <= length)
    fraction = np.where(half > 1e-9, np.clip(hi - lo, 0.0, None) / np.maximum(2 * half, 1e-12), inside)
    return chord * fraction


def _pixel_box(geometry: Geometry, points_mm: FloatArray, phi_deg: float, pad: int = 4) -> tuple[int, int, int, int]:
    px = geometry.project(points_mm.reshape(-1, 3), phi_deg)
    col0 = max(int(np.floor(px[:, 0].min())) - pad, 0)
    col1 = min(int(np.ceil(px[:, 0].max())) + pad, geometry.columns - 1)
    row0 = max(int(np.floor(px[:, 1].min())) - pad, 0)
    row1 = min(int(np.ceil(px[:, 1].max())) + pad, geometry.rows - 1)
    return row0, row1, col0, col1


def marker_transmission(
    geometry: Geometry,
    polylines_mm: FloatArray,
    phi_deg: float,
    settings: ImageSettings,
) -> list[tuple[FloatArray, tuple[int, int]]]:
    """Mean transmission ``<exp(-mu l_gold)>`` over the pixels around the markers.

    Markers whose pixel boxes overlap are rendered together (their chords add ray by ray
    before the exponential), others each in its own box.

    Parameters
    ----------
    polylines_mm : ndarray, shape (m, p, 3)
        Axis polylines of the markers (see :func:`marker_polylines`).

    Returns
    -------
    list of (transmission, (row0, col0))
        Each box's transmission, shape (h, w), and its top-left pixel in the image.
    """
    boxes = [list(_pixel_box(geometry, line, phi_deg)) for line in polylines_mm]
    members = [[j] for j in range(len(boxes))]
    merged = True
    while merged:  # merge overlapping boxes
        merged = False
        for a in range(len(boxes)):
            for b in range(a + 1, len(boxes)):
                ra, rb = boxes[a], boxes[b]
                if ra[0] <= rb[1] and rb[0] <= ra[1] and ra[2] <= rb[3] and rb[2] <= ra[3]:
                    boxes[a] = [min(ra[0], rb[0]), max(ra[1], rb[1]), min(ra[2], rb[2]), max(ra[3], rb[3])]
                    members[a] += members.pop(b)
                    boxes.pop(b)
                    merged = True
                    break
            if merged:
                break
    n = settings.supersample
    sub = (np.arange(n) + 0.5) / n - 0.5
    radius = 0.5 * settings.marker_diameter_mm
    out = []
    for (row0, row1, col0, col1), group in zip(boxes, members):
        if col1 < col0 or row1 < row0:
            continue
        cols = (np.arange(col0, col1 + 1)[:, None] + sub[None, :]).ravel()
        rows = (np.arange(row0, row1 + 1)[:, None] + sub[None, :]).ravel()
        grid = np.stack(np.meshgrid(cols, rows, indexing="xy"), axis=-1)  # (h n, w n, 2)
        source, directions = geometry.backproject(grid, phi_deg)
        s = source[0, 0]
        chords = np.zeros(grid.shape[:2])
        for j in group:
            line = polylines_mm[j]
            # Maximum over the pieces of one marker: neighbouring pieces share only a joint,
            # so gold is never counted twice; different markers add (they may overlap).
            piece = np.zeros(grid.shape[:2])
            for a_mm, b_mm in pairwise(line):
                piece = np.maximum(piece, _segment_chords(s, directions, a_mm, b_mm, radius))
            chords += piece
        t = np.exp(-settings.mu_gold_per_mm * chords)
        h, w = row1 - row0 + 1, col1 - col0 + 1
        out.append((t.reshape(h, n, w, n).mean(axis=(1, 3)), (row0, col0)))
    return out


# ---------------------------------------------------------------------------- projection
def expected_projection(
    geometry: Geometry,
    endpoints_mm: ArrayLike,
    phi_deg: float,
    *,
    anatomy: Anatomy | None = None,
    settings: ImageSettings | None = None,
    bend_directions: ArrayLike | None = None,
) -> FloatArray:
    """The expected detected quanta per pixel of one projection (before noise, gain and
    offset), float64, shape (rows, columns); arguments as :func:`render_projection`.

    The Poisson variance of a pixel is this value (plus ``(electronic_noise / gain)^2``):
    what the Cramer-Rao bound of the endpoints needs
    (``benchmarks/endpoint_bound.py``)."""
    import cv2

    settings = settings or ImageSettings()
    anatomy = anatomy or Anatomy.random(0)
    ends = np.asarray(endpoints_mm, dtype=float).reshape(-1, 2, 3)
    phi = float(phi_deg)
    # Body attenuation on a half-resolution grid (pixel centres of 2x2 blocks).
    half_cols = (np.arange((geometry.columns + 1) // 2) * 2 + 0.5).astype(float)
    half_rows = (np.arange((geometry.rows + 1) // 2) * 2 + 0.5).astype(float)
    grid = np.stack(np.meshgrid(half_cols, half_rows, indexing="xy"), axis=-1)
    source, directions = geometry.backproject(grid, phi)
    body = anatomy.line_integrals(source[0, 0], directions).astype(np.float32)
    body_full = cv2.resize(body, (geometry.columns, geometry.rows), interpolation=cv2.INTER_LINEAR)
    primary = settings.i0_quanta * np.exp(-body_full.astype(np.float64))
    pieces = 6 if settings.bend_mm > 0 and bend_directions is not None else 1
    polylines = marker_polylines(ends, settings.bend_mm, bend_directions, pieces=pieces)
    for transmission, (row0, col0) in marker_transmission(geometry, polylines, phi, settings):
        h, w = transmission.shape
        primary[row0 : row0 + h, col0 : col0 + w] *= transmission
    if settings.blur_px > 0:
        primary = np.asarray(cv2.GaussianBlur(primary, (0, 0), settings.blur_px), dtype=float)
    expected = primary
    if settings.scatter_fraction > 0:
        small = cv2.resize(
            primary, (geometry.columns // 16 or 1, geometry.rows // 16 or 1), interpolation=cv2.INTER_AREA
        )
        small = cv2.GaussianBlur(small, (0, 0), 4.0)
        scatter = cv2.resize(small, (geometry.columns, geometry.rows), interpolation=cv2.INTER_LINEAR)
        expected = primary + settings.scatter_fraction * scatter
    return np.asarray(expected, dtype=np.float64)


def render_projection(
    geometry: Geometry,
    endpoints_mm: ArrayLike,
    phi_deg: float,
    *,
    anatomy: Anatomy | None = None,
    settings: ImageSettings | None = None,
    rng: np.random.Generator | None = None,
    bend_directions: ArrayLike | None = None,
    noise: bool = True,
) -> NDArray[np.uint16]:
    """Render one kV projection of the markers in the anatomy.

    Parameters
    ----------
    geometry : Geometry
    endpoints_mm : array_like, shape (2m,) + (3,)
        Marker endpoints in the patient frame (points ``2j, 2j+1`` are the ends of marker j).
    phi_deg : float
        kV source angle.
    anatomy : Anatomy, optional
        Default ``Anatomy.random(0)``.
    settings : ImageSettings, optional
    rng : numpy Generator, optional
        Noise source (default seeded 0).
    bend_directions : array_like, shape (m, 3), optional
        Bend direction of each marker, used when ``settings.bend_mm > 0``.
    noise : bool
        False gives the noise-free expected image (still rounded to 16 bits).

    Returns
    -------
    image : ndarray of uint16, shape (rows, columns)
        Detector intensities, row 0 the top row.
    """
    settings = settings or ImageSettings()
    rng = rng or np.random.default_rng(0)
    expected = expected_projection(
        geometry, endpoints_mm, phi_deg, anatomy=anatomy, settings=settings, bend_directions=bend_directions
    )
    if noise:
        counts = rng.poisson(expected).astype(np.float64)
        counts = counts * settings.gain + rng.normal(0.0, settings.electronic_noise, counts.shape)
    else:
        counts = expected * settings.gain
    return np.clip(np.rint(counts + settings.offset), 0, 65535).astype(np.uint16)


def marker_separation_px(pixels: ArrayLike) -> FloatArray:
    """Smallest 2D distance between the projected axes of marker A (points 0, 1) and marker
    B (points 2, 3), pixels, shape (N,); 0 where the projections cross.

    Parameters
    ----------
    pixels : array_like, shape (N, 4, 2)
    """
    p = np.asarray(pixels, dtype=float)
    return segment_distance_px(p[:, 0:2], p[:, 2:4])


# ---------------------------------------------------------------------------- writers
def write_image(path: str | Path, image: NDArray[np.uint16]) -> None:
    """Write a 16-bit TIFF or PNG (by suffix) atomically with OpenCV."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if not cv2.imwrite(str(tmp), image):
        raise InputError(f"{path}: OpenCV could not write this image format")
    tmp.replace(path)


def write_dicom(
    path: str | Path,
    image: NDArray[np.uint16],
    geometry: Geometry,
    *,
    instance_number: int,
    time_s: float,
    gantry_deg: float,
    kv_source_deg: float | None = None,
    series_uid: str | None = None,
    study_uid: str | None = None,
    intensity_sign: int = 1,
) -> None:
    """Write one projection as a DICOM RT Image with the tags the contract reads.

    InstanceNumber, AcquisitionDateTime and AcquisitionTime (time_s after a fixed start),
    GantryAngle, RTImageSID, RadiationMachineSAD, ImagePlanePixelSpacing (at the receptor),
    XRayImageReceptorTranslation (u0, v0 of the geometry at this angle, and the receptor's
    distance along the beam, -(SID - SAD)) and PixelIntensityRelationshipSign.
    """
    import datetime as dt

    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import UID, ExplicitVRLittleEndian, generate_uid

    rt_image_storage = UID("1.2.840.10008.5.1.4.1.1.481.1")
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = rt_image_storage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = rt_image_storage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID = study_uid or generate_uid()
    ds.SeriesInstanceUID = series_uid or generate_uid()
    ds.Modality = "RTIMAGE"
    ds.PatientName = "PM3OPT^SIMULATION"
    ds.PatientID = "pm3opt-sim"
    ds.RTImageLabel = "kV"
    ds.InstanceNumber = int(instance_number)
    start = dt.datetime(2020, 1, 1, 8, 0, 0)
    when = start + dt.timedelta(seconds=float(time_s))
    ds.AcquisitionDateTime = when.strftime("%Y%m%d%H%M%S.%f")
    ds.AcquisitionDate = when.strftime("%Y%m%d")
    ds.AcquisitionTime = when.strftime("%H%M%S.%f")
    ds.GantryAngle = f"{float(gantry_deg) % 360.0:.6f}"
    ds.RTImageSID = f"{geometry.sid_mm:.6f}"
    ds.RadiationMachineSAD = f"{geometry.sad_mm:.6f}"
    ds.ImagePlanePixelSpacing = [f"{geometry.pixel_mm:.6f}", f"{geometry.pixel_mm:.6f}"]
    phi = float(gantry_deg) + geometry.kv_offset_deg if kv_source_deg is None else float(kv_source_deg)
    u0, v0 = geometry.piercing_mm(phi)
    ds.XRayImageReceptorTranslation = [
        f"{float(u0):.6f}",
        f"{float(v0):.6f}",
        f"{-(geometry.sid_mm - geometry.sad_mm):.6f}",
    ]
    ds.RTImagePlane = "NORMAL"
    ds.Rows, ds.Columns = image.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    ds.PixelIntensityRelationship = "LIN"
    ds.PixelIntensityRelationshipSign = int(intensity_sign)
    stored = image if intensity_sign > 0 else (65535 - image.astype(np.int64)).astype(np.uint16)
    ds.PixelData = np.ascontiguousarray(stored, dtype="<u2").tobytes()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    ds.save_as(str(tmp), enforce_file_format=True)
    tmp.replace(path)


def _bend_directions(rng: np.random.Generator, m: int) -> FloatArray:
    v = rng.normal(size=(m, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def iter_arc_images(
    geometry: Geometry,
    points_mm: ArrayLike,
    kv_source_deg: ArrayLike,
    *,
    rotations: ArrayLike | None = None,
    settings: ImageSettings | None = None,
    anatomy: Anatomy | None = None,
    seed: int = 0,
) -> Iterator[NDArray[np.uint16]]:
    """Images of a whole arc, one per frame (a generator, so an arc never sits in memory).

    Parameters
    ----------
    points_mm : array_like, shape (N, 2m, 3)
        Marker endpoints per frame.
    kv_source_deg : array_like, shape (N,)
    rotations : array_like, shape (N, 3, 3), optional
        Marker rotation per frame; turns the (random, fixed in the marker) bend directions.
    seed : int
        Seeds the anatomy (when not given), the bend directions and the noise.
    """
    pts = np.asarray(points_mm, dtype=float)
    phi = np.asarray(kv_source_deg, dtype=float)
    rng = np.random.default_rng(seed)
    anatomy = anatomy or Anatomy.random(seed)
    settings = settings or ImageSettings()
    bends = _bend_directions(rng, pts.shape[1] // 2)
    rot = np.broadcast_to(np.eye(3), (pts.shape[0], 3, 3)) if rotations is None else np.asarray(rotations, float)
    for k in range(pts.shape[0]):
        yield render_projection(
            geometry, pts[k], phi[k], anatomy=anatomy, settings=settings, rng=rng,
            bend_directions=bends @ rot[k].T,
        )  # fmt: skip


def write_image_arc(
    out_dir: str | Path,
    geometry: Geometry,
    points_mm: ArrayLike,
    time_s: ArrayLike,
    gantry_deg: ArrayLike,
    *,
    frame: ArrayLike | None = None,
    rotations: ArrayLike | None = None,
    image_format: str = "dicom",
    settings: ImageSettings | None = None,
    seed: int = 0,
    truth_path: str | Path | None = None,
    anatomy: Anatomy | None = None,
) -> dict[str, Any]:
    """Render and write a whole arc, plus ``truth_pixels.csv`` (the projected endpoints,
    with the smallest distance between the two markers' projections), written to
    ``truth_path`` (default: beside the image folder, so that a DICOM folder holds only
    images).

    ``image_format`` is ``"dicom"`` (one RT Image per frame, ``frame_00000.dcm``..., InstanceNumber = frame) or
    ``"tiff"`` / ``"png"`` (16-bit images and ``frames.csv`` with
    ``frame,time_s,gantry_deg,file``). ``anatomy`` defaults to ``Anatomy.random(seed)``.
    Returns a summary of what was written.
    """
    from ..io import write_csv

    if image_format not in ("dicom", "tiff", "png"):
        raise InputError(f"image format must be dicom, tiff or png, got {image_format!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pts = np.asarray(points_mm, dtype=float)
    t = np.asarray(time_s, dtype=float)
    g = np.asarray(gantry_deg, dtype=float)
    frames = np.arange(pts.shape[0]) if frame is None else np.asarray(frame, dtype=int)
    phi = g + geometry.kv_offset_deg
    settings = settings or ImageSettings()
    from pydicom.uid import generate_uid

    series, study = generate_uid(), generate_uid()
    files = []
    images = iter_arc_images(geometry, pts, phi, rotations=rotations, settings=settings, anatomy=anatomy, seed=seed)
    for k, image in enumerate(images):
        if image_format == "dicom":
            name = f"frame_{int(frames[k]):05d}.dcm"
            write_dicom(
                out / name, image, geometry, instance_number=int(frames[k]), time_s=t[k], gantry_deg=g[k],
                series_uid=series, study_uid=study,
            )  # fmt: skip
        else:
            name = f"frame_{int(frames[k]):05d}.{'tif' if image_format == 'tiff' else 'png'}"
            write_image(out / name, image)
        files.append(name)
    if image_format != "dicom":
        write_csv(out / "frames.csv", ("frame", "time_s", "gantry_deg", "file"),
                  ((int(frames[k]), t[k], g[k], files[k]) for k in range(len(files))))  # fmt: skip
    pixels = geometry.project(pts, phi[:, None])
    separation = marker_separation_px(pixels) if pts.shape[1] == 4 else np.full(len(frames), np.nan)
    write_csv(
        Path(truth_path) if truth_path is not None else out.parent / "truth_pixels.csv",
        ("frame", "time_s", "gantry_deg", "point", "col_px", "row_px", "marker_separation_px"),
        (
            (int(frames[k]), t[k], g[k], i, *pixels[k, i], separation[k])
            for k in range(len(files))
            for i in range(pts.shape[1])
        ),
    )
    return {"images": len(files), "format": image_format, "settings": asdict(settings), "seed": seed}
