"""Imaging geometry of the kV imager, exactly as the contract (section 2) states it.

Patient frame axes are ordered ``(lr, ap, si)`` in millimetres, origin at the isocentre.
For a kV source angle ``phi`` (IEC gantry convention, degrees):

- source ``s = SAD (sin phi, cos phi, 0)``;
- detector centre ``c = -(SID - SAD) (sin phi, cos phi, 0)``;
- detector axes ``e_u = (cos phi, -sin phi, 0)`` and ``e_v = (0, 0, 1)``;
- a detector point ``(u, v)`` mm lies at ``c + (u - u0) e_u + (v - v0) e_v``, with the
  piercing point ``(u0, v0)`` optionally varying with ``phi`` (flexmap);
- pixels: ``u = (col - center_col) pixel_mm``, ``v = (center_row - row) pixel_mm``,
  each negated when ``flip_u`` / ``flip_v`` is set.

All functions broadcast over frames and points: ``phi`` of shape ``(...)`` pairs with
points of shape ``(..., 3)`` or pixels of shape ``(..., 2)``.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError

__all__ = ["Geometry", "kv_source_angle_deg", "segment_distance_px"]

FloatArray = NDArray[np.float64]


def segment_distance_px(a_px: ArrayLike, b_px: ArrayLike) -> FloatArray:
    """Smallest distance between 2D segments ``a`` and ``b`` (0 where they cross).

    Parameters
    ----------
    a_px, b_px : array_like, shape (..., 2, 2)
        The two ends of each segment, ``(col, row)``.

    Returns
    -------
    ndarray, shape (...)
    """
    a = np.asarray(a_px, dtype=float)
    b = np.asarray(b_px, dtype=float)
    a0, a1, b0, b1 = a[..., 0, :], a[..., 1, :], b[..., 0, :], b[..., 1, :]

    def cross(u: FloatArray, v: FloatArray) -> FloatArray:
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    def point_segment(q: FloatArray, s0: FloatArray, s1: FloatArray) -> FloatArray:
        d = s1 - s0
        t = np.clip(np.sum((q - s0) * d, -1) / np.maximum(np.sum(d * d, -1), 1e-12), 0, 1)
        return np.linalg.norm(q - (s0 + t[..., None] * d), axis=-1)

    da, db = a1 - a0, b1 - b0
    d1, d2 = cross(db, a0 - b0), cross(db, a1 - b0)
    d3, d4 = cross(da, b0 - a0), cross(da, b1 - a0)
    crossing = (d1 * d2 < 0) & (d3 * d4 < 0)
    distance = np.minimum.reduce(
        [point_segment(a0, b0, b1), point_segment(a1, b0, b1), point_segment(b0, a0, a1), point_segment(b1, a0, a1)]
    )
    return np.where(crossing, 0.0, distance)


def kv_source_angle_deg(
    gantry_deg: ArrayLike, kv_offset_deg: float, kv_source_deg: ArrayLike | None = None
) -> FloatArray:
    """kV source angle ``phi`` of each projection, in degrees.

    Parameters
    ----------
    gantry_deg : array_like, shape (N,)
        Gantry (MV) angle of each projection.
    kv_offset_deg : float
        Angle from the gantry angle to the kV source angle (geometry setting).
    kv_source_deg : array_like, shape (N,), optional
        kV source angles given directly; where finite they win over
        ``gantry_deg + kv_offset_deg``.

    Returns
    -------
    phi_deg : ndarray, shape (N,)
    """
    phi = np.asarray(gantry_deg, dtype=float) + float(kv_offset_deg)
    if kv_source_deg is not None:
        direct = np.asarray(kv_source_deg, dtype=float)
        phi = np.where(np.isfinite(direct), direct, phi)
    return phi


#: Largest magnitude of a length (mm) or angle (degrees) in a geometry: 1e6 mm is a kilometre.
MAX_GEOMETRY_VALUE = 1e6

#: Largest image side in pixels.
MAX_PIXELS = 100_000


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _checked_float(source: str, name: str, value: Any, strict: bool) -> float:
    if isinstance(value, bool) or (strict and not isinstance(value, (int, float))):
        raise InputError(f"{source}: {name} must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{source}: {name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise InputError(f"{source}: {name} must be finite, got {value!r}")
    if abs(number) > MAX_GEOMETRY_VALUE:
        raise InputError(f"{source}: {name} is out of range (|x| <= {MAX_GEOMETRY_VALUE:g}), got {value!r}")
    return number


def _checked_int(source: str, name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{source}: {name} must be an integer, got {value!r}")
    if not (math.isfinite(float(value)) and float(value).is_integer()):
        raise InputError(f"{source}: {name} must be an integer, got {value!r}")
    if abs(float(value)) > MAX_PIXELS:
        raise InputError(f"{source}: {name} is out of range (at most {MAX_PIXELS} pixels), got {value!r}")
    return int(value)


def _checked_field(source: str, name: str, kind: str, value: Any, *, strict: bool = False) -> Any:
    """One geometry value of type ``kind`` ("float", "int", "bool" or "str"), coerced.

    ``strict`` (values read from a file) refuses a bool or a string where a number goes
    (TOML ``sad_mm = true`` or ``sad_mm = "1000"``).
    """
    if kind == "float":
        return _checked_float(source, name, value, strict)
    if kind == "int":
        return _checked_int(source, name, value)
    if kind == "bool" and not isinstance(value, bool):
        raise InputError(f"{source}: {name} must be true or false, got {value!r}")
    if kind == "str" and not isinstance(value, str):
        raise InputError(f"{source}: {name} must be a string, got {value!r}")
    return value


@dataclass(frozen=True)
class Geometry:
    """Geometry of one kV imager (the contents of ``geometry.toml``).

    Attributes
    ----------
    sad_mm, sid_mm : float
        Source-to-axis and source-to-imager distances, ``0 < SAD < SID``.
    pixel_mm : float
        Pixel pitch at the imager.
    columns, rows : int
        Image size in pixels.
    center_col, center_row : float
        Pixel coordinates of the detector centre ``c``.
    kv_offset_deg : float
        ``phi = gantry_deg + kv_offset_deg`` when no ``kv_source_deg`` is given.
    u0_mm, v0_mm, u0_amp_mm, u0_phase_deg, v0_amp_mm, v0_phase_deg : float
        Piercing-point offset and its optional sine flexmap,
        ``u0(phi) = u0_mm + u0_amp_mm sin(phi + u0_phase_deg)`` (``v0`` likewise).
    flip_u, flip_v : bool
        Negate u / v for imagers stored the other way round.
    marker_polarity : {"dark", "bright"}
        How gold markers appear in TIFF/PNG images.
    """

    sad_mm: float = 1000.0
    sid_mm: float = 1500.0
    pixel_mm: float = 0.388
    columns: int = 1024
    rows: int = 768
    center_col: float = 511.5
    center_row: float = 383.5
    kv_offset_deg: float = 90.0
    u0_mm: float = 0.0
    v0_mm: float = 0.0
    u0_amp_mm: float = 0.0
    u0_phase_deg: float = 0.0
    v0_amp_mm: float = 0.0
    v0_phase_deg: float = 0.0
    flip_u: bool = False
    flip_v: bool = False
    marker_polarity: str = "dark"

    def __post_init__(self) -> None:
        self._validate("geometry")

    # ------------------------------------------------------------------ construction
    def _validate(self, source: str) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _checked_field(source, f.name, str(f.type), getattr(self, f.name)))
        for name in ("sad_mm", "sid_mm", "pixel_mm", "columns", "rows"):
            if getattr(self, name) <= 0:
                raise InputError(f"{source}: {name} must be positive, got {getattr(self, name)!r}")
        if self.sid_mm <= self.sad_mm:
            raise InputError(
                f"{source}: sid_mm must exceed sad_mm (the imager is behind the isocentre), "
                f"got sid_mm={self.sid_mm!r} <= sad_mm={self.sad_mm!r}"
            )
        if self.marker_polarity not in ("dark", "bright"):
            raise InputError(f"{source}: marker_polarity must be 'dark' or 'bright', got {self.marker_polarity!r}")

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "geometry") -> Geometry:
        """Build from a mapping of contract keys; a key the contract does not know is an error
        (a misspelled key would otherwise do nothing), with the nearest known key suggested."""
        known = [f.name for f in fields(cls)]
        for key in values:
            if key not in known:
                near = difflib.get_close_matches(key, known, n=1)
                hint = f" (did you mean {near[0]}?)" if near else f"; known keys: {', '.join(known)}"
                raise InputError(f"{source}: unknown key {key!r}{hint}")
        required = ("sad_mm", "sid_mm", "pixel_mm", "columns", "rows", "center_col", "center_row")
        missing = [k for k in required if k not in values]
        if missing:
            raise InputError(f"{source}: missing key(s) {', '.join(missing)}")
        for key, value in values.items():
            _checked_field(source, key, str(cls.__dataclass_fields__[key].type), value, strict=True)
        try:
            return cls(**values)
        except InputError as exc:
            raise InputError(str(exc).replace("geometry:", f"{source}:", 1)) from None

    @classmethod
    def from_toml(cls, path: str | Path) -> Geometry:
        """Read and validate a ``geometry.toml`` file (UTF-8; every key must be a contract key)."""
        from .io import read_text

        path = Path(path)
        text = read_text(path, "a geometry.toml file")
        try:
            values = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{path}: not valid TOML ({_one_line(exc)})") from None
        return cls.from_dict(values, source=str(path))

    def to_toml(self) -> str:
        """The geometry as ``geometry.toml`` text (round-trips through :meth:`from_toml`)."""
        lines = []
        for key, value in asdict(self).items():
            if isinstance(value, bool):
                lines.append(f"{key} = {'true' if value else 'false'}")
            elif isinstance(value, str):
                lines.append(f'{key} = "{value}"')
            elif isinstance(value, int):
                lines.append(f"{key} = {value}")
            else:
                lines.append(f"{key} = {value!r}")
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------------------ frames of the imager
    @staticmethod
    def _unit_vectors(phi_deg: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        phi = np.deg2rad(np.asarray(phi_deg, dtype=float))
        sin, cos = np.sin(phi), np.cos(phi)
        zero = np.zeros_like(phi)
        towards_source = np.stack([sin, cos, zero], axis=-1)
        e_u = np.stack([cos, -sin, zero], axis=-1)
        e_v = np.stack([zero, zero, np.ones_like(phi)], axis=-1)
        return towards_source, e_u, e_v

    def source_mm(self, phi_deg: ArrayLike) -> FloatArray:
        """Source position ``s = SAD (sin phi, cos phi, 0)``, shape ``phi.shape + (3,)``."""
        towards_source, _, _ = self._unit_vectors(phi_deg)
        return self.sad_mm * towards_source

    def piercing_mm(self, phi_deg: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Piercing-point offsets ``(u0, v0)`` at each angle (flexmap applied)."""
        phi = np.asarray(phi_deg, dtype=float)
        u0 = self.u0_mm + self.u0_amp_mm * np.sin(np.deg2rad(phi + self.u0_phase_deg))
        v0 = self.v0_mm + self.v0_amp_mm * np.sin(np.deg2rad(phi + self.v0_phase_deg))
        return u0, v0

    # ------------------------------------------------------------------ pixels <-> detector mm
    def pixels_to_detector_mm(self, pixels: ArrayLike) -> FloatArray:
        """``(col, row)`` pixels to ``(u, v)`` detector millimetres, shape ``(..., 2)``."""
        px = np.asarray(pixels, dtype=float)
        u = (px[..., 0] - self.center_col) * self.pixel_mm
        v = (self.center_row - px[..., 1]) * self.pixel_mm
        if self.flip_u:
            u = -u
        if self.flip_v:
            v = -v
        return np.stack([u, v], axis=-1)

    def detector_mm_to_pixels(self, uv_mm: ArrayLike) -> FloatArray:
        """``(u, v)`` detector millimetres to ``(col, row)`` pixels, shape ``(..., 2)``."""
        uv = np.asarray(uv_mm, dtype=float)
        u, v = uv[..., 0], uv[..., 1]
        if self.flip_u:
            u = -u
        if self.flip_v:
            v = -v
        col = u / self.pixel_mm + self.center_col
        row = self.center_row - v / self.pixel_mm
        return np.stack([col, row], axis=-1)

    # ------------------------------------------------------------------ projection
    def project_to_detector_mm(self, points_mm: ArrayLike, phi_deg: ArrayLike) -> FloatArray:
        """Cone-beam projection of 3D points to ``(u, v)`` detector millimetres.

        Parameters
        ----------
        points_mm : array_like, shape (..., 3)
            Points in the patient frame ``(lr, ap, si)``.
        phi_deg : array_like, shape broadcastable to ``points_mm.shape[:-1]``
            kV source angle of the projection each point is seen in.

        Returns
        -------
        uv_mm : ndarray, shape (..., 2)
        """
        p = np.asarray(points_mm, dtype=float)
        if p.shape[-1:] != (3,):
            raise InputError(f"Expected points of shape (..., 3), got {p.shape}")
        phi = np.broadcast_to(np.asarray(phi_deg, dtype=float), p.shape[:-1])
        towards_source, e_u, e_v = self._unit_vectors(phi)
        depth_to_source = self.sad_mm - np.einsum("...j,...j->...", p, towards_source)
        if np.any(depth_to_source <= 0):
            raise InputError("a point lies at or behind the x-ray source; cannot project it")
        # Ray s + lam (p - s) meets the detector plane at lam = SID / (SAD - p.n).
        lam = self.sid_mm / depth_to_source
        s = self.sad_mm * towards_source
        hit = s + lam[..., None] * (p - s)
        c = -(self.sid_mm - self.sad_mm) * towards_source
        u0, v0 = self.piercing_mm(phi)
        u = np.einsum("...j,...j->...", hit - c, e_u) + u0
        v = np.einsum("...j,...j->...", hit - c, e_v) + v0
        return np.stack([u, v], axis=-1)

    def project(self, points_mm: ArrayLike, phi_deg: ArrayLike) -> FloatArray:
        """Cone-beam projection of 3D points to ``(col, row)`` pixels, shape ``(..., 2)``."""
        return self.detector_mm_to_pixels(self.project_to_detector_mm(points_mm, phi_deg))

    def detector_point_mm(self, uv_mm: ArrayLike, phi_deg: ArrayLike) -> FloatArray:
        """3D position of detector points ``(u, v)`` mm, shape ``(..., 3)``."""
        uv = np.asarray(uv_mm, dtype=float)
        phi = np.broadcast_to(np.asarray(phi_deg, dtype=float), uv.shape[:-1])
        towards_source, e_u, e_v = self._unit_vectors(phi)
        c = -(self.sid_mm - self.sad_mm) * towards_source
        u0, v0 = self.piercing_mm(phi)
        return c + (uv[..., 0] - u0)[..., None] * e_u + (uv[..., 1] - v0)[..., None] * e_v

    def backproject(self, pixels: ArrayLike, phi_deg: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Rays from the source through detected pixels.

        Parameters
        ----------
        pixels : array_like, shape (..., 2)
            ``(col, row)`` pixel positions.
        phi_deg : array_like, shape broadcastable to ``pixels.shape[:-1]``

        Returns
        -------
        source_mm : ndarray, shape (..., 3)
            Source position of each ray.
        direction : ndarray, shape (..., 3)
            Unit direction from the source towards the detected detector point.
        """
        px = np.asarray(pixels, dtype=float)
        if px.shape[-1:] != (2,):
            raise InputError(f"Expected pixels of shape (..., 2), got {px.shape}")
        phi = np.broadcast_to(np.asarray(phi_deg, dtype=float), px.shape[:-1])
        q = self.detector_point_mm(self.pixels_to_detector_mm(px), phi)
        s = self.source_mm(phi)
        d = q - s
        return s, d / np.linalg.norm(d, axis=-1, keepdims=True)
