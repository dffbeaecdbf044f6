"""Varian ``.xim`` projections (TrueBeam kV frames): reading, and writing for tests.

The format, as read by pylinac's ``pylinac.core.image.XIM`` (the well-kept reader; it is
not a dependency of pm3opt because it pins pydicom below 3, which pm3opt's DICOM writer
needs), all little-endian:

1. header: 8 bytes format id, then int32 format version, width, height, bits per pixel,
   bytes per pixel, compression flag;
2. pixels, uncompressed (flag 0: int32 buffer size, then ``width * height`` values of
   ``bytes per pixel``) or compressed (flag 1: int32 size and bytes of a lookup table of
   2-bit codes, four to a byte, lowest bits first; int32 size of the compressed buffer;
   the first ``width + 1`` pixels as int32; then one difference per remaining pixel, of 1,
   2 or 4 bytes by code 0, 1, 2; then an int32 uncompressed size). Pixel ``i`` (flat, row
   by row) is ``d_i + P_{i-1} + P_{i-width} - P_{i-width-1}``;
3. int32 histogram length and the histogram (int32);
4. int32 number of properties, each: int32 name length, name, int32 type (0 int32,
   1 double, 2 string with int32 length, 4 double array and 5 int32 array with int32
   byte length), value.

What ``pm3opt detect`` takes from the properties (a frames.csv gives frame order, time and
gantry angle, as for TIFF/PNG): ``PixelWidth`` and ``PixelHeight`` (cm, at the receptor)
are checked against ``pixel_mm``, and ``GantryRtn`` (deg) against the frames.csv gantry
angle (within 0.5 deg), when present; ``KVSourceRtn`` (deg), when present, is not used
(the geometry's ``kv_offset_deg`` or the frames.csv ``kv_source_deg`` decide). This mapping
has been tested only on files written by :func:`write_xim`, not on a real clinical file.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..geometry import Geometry

__all__ = ["XimImage", "read_xim", "write_xim", "xim_loader"]

_TYPE_INT, _TYPE_DOUBLE, _TYPE_STRING, _TYPE_DOUBLE_ARRAY, _TYPE_INT_ARRAY = 0, 1, 2, 4, 5
_CODE_DTYPES = ("<i1", "<i2", "<i4")


@dataclass(frozen=True)
class XimImage:
    """Pixels (int64, shape (height, width)) and header properties of one .xim file."""

    pixels: NDArray[np.int64]
    properties: dict[str, Any] = field(default_factory=dict)
    format_id: str = ""
    version: int = 0


class _Reader:
    def __init__(self, path: Path, data: bytes) -> None:
        self.path, self.data, self.pos = path, data, 0

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise InputError(f"{self.path}: truncated .xim file (needed {n} bytes at offset {self.pos})")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def int32(self) -> int:
        return int(struct.unpack("<i", self.take(4))[0])


def _decode_pixels(reader: _Reader, width: int, height: int, bytes_per_pixel: int, compressed: bool) -> NDArray[Any]:
    n = width * height
    if not compressed:
        size = reader.int32()
        dtype = {1: "<u1", 2: "<u2", 4: "<i4"}.get(bytes_per_pixel)
        if dtype is None or size < n * bytes_per_pixel:
            raise InputError(f"{reader.path}: unsupported uncompressed .xim pixels ({bytes_per_pixel} bytes per pixel)")
        return np.frombuffer(reader.take(size), dtype=dtype, count=n).astype(np.int64)
    table = np.frombuffer(reader.take(reader.int32()), dtype=np.uint8)
    codes = ((table[:, None] >> np.array([0, 2, 4, 6], dtype=np.uint8)[None, :]) & 3).ravel()[: n - width - 1]
    if codes.size < n - width - 1 or np.any(codes == 3):
        raise InputError(f"{reader.path}: bad .xim lookup table")
    buffer = np.frombuffer(reader.take(reader.int32()), dtype=np.uint8)
    reader.int32()  # uncompressed size
    head = buffer[: 4 * (width + 1)].view("<i4").astype(np.int64)
    diffs = np.empty(n - width - 1, dtype=np.int64)
    offset = 4 * (width + 1)
    change = np.flatnonzero(np.diff(codes)) + 1
    starts = np.r_[0, change]
    stops = np.r_[change, codes.size]
    for a, b in zip(starts.tolist(), stops.tolist()):
        code = int(codes[a])
        nbytes = (b - a) << code
        if offset + nbytes > buffer.size:
            raise InputError(f"{reader.path}: truncated .xim pixel buffer")
        diffs[a:b] = buffer[offset : offset + nbytes].view(_CODE_DTYPES[code])
        offset += nbytes
    # P_i - P_{i-w} =: Q_i satisfies Q_i = Q_{i-1} + d_i (i > w), so P is a running sum over rows of Q.
    flat = np.empty(n, dtype=np.int64)
    flat[: width + 1] = head
    q = np.empty(n - width, dtype=np.int64)
    q[0] = head[width] - head[0]
    q[1:] = q[0] + np.cumsum(diffs)
    rows = np.vstack([head[:width][None, :], q.reshape(height - 1, width)])
    return np.cumsum(rows, axis=0).reshape(-1) if height > 1 else flat[:n]


def _decode_properties(reader: _Reader) -> dict[str, Any]:
    properties: dict[str, Any] = {}
    for _ in range(reader.int32()):
        name = reader.take(reader.int32()).decode("latin-1").rstrip("\0")
        kind = reader.int32()
        if kind == _TYPE_INT:
            properties[name] = reader.int32()
        elif kind == _TYPE_DOUBLE:
            properties[name] = float(struct.unpack("<d", reader.take(8))[0])
        elif kind == _TYPE_STRING:
            properties[name] = reader.take(reader.int32()).decode("latin-1").rstrip("\0")
        elif kind == _TYPE_DOUBLE_ARRAY:
            properties[name] = np.frombuffer(reader.take(reader.int32()), dtype="<f8").tolist()
        elif kind == _TYPE_INT_ARRAY:
            properties[name] = np.frombuffer(reader.take(reader.int32()), dtype="<i4").tolist()
        else:
            raise InputError(f"{reader.path}: unknown .xim property type {kind} ({name!r})")
    return properties


def read_xim(path: str | Path) -> XimImage:
    """Read one ``.xim`` file (module notes); InputError naming the file if it is not one."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    reader = _Reader(path, data)
    format_id = reader.take(8).decode("latin-1").rstrip("\0")
    if not format_id.startswith("VMS.XI"):
        raise InputError(f"{path}: not a .xim file (format id {format_id!r})")
    version, width, height, _bits, bytes_per_pixel, compression = (reader.int32() for _ in range(6))
    if width <= 0 or height <= 0:
        raise InputError(f"{path}: bad .xim image size {width} x {height}")
    flat = _decode_pixels(reader, width, height, bytes_per_pixel, bool(compression))
    reader.take(4 * reader.int32())  # histogram
    properties = _decode_properties(reader)
    return XimImage(flat.reshape(height, width), properties, format_id, version)


def write_xim(path: str | Path, pixels: NDArray[Any], properties: dict[str, Any] | None = None) -> None:
    """Write a compressed ``.xim`` file (module notes) with int, double and string properties."""
    p = np.asarray(pixels, dtype=np.int64)
    if p.ndim != 2 or p.shape[0] < 2 or p.shape[1] < 2:
        raise InputError(f"{path}: need a 2D image of at least 2 x 2 pixels, got shape {p.shape}")
    height, width = p.shape
    flat = p.ravel()
    i = np.arange(width + 1, flat.size)
    diffs = flat[i] - flat[i - 1] - flat[i - width] + flat[i - width - 1]
    codes = np.where(np.abs(diffs) < 128, 0, np.where(np.abs(diffs) < 32768, 1, 2)).astype(np.uint8)
    padded = np.r_[codes, np.zeros((-codes.size) % 4, dtype=np.uint8)].reshape(-1, 4)
    table = (padded[:, 0] | (padded[:, 1] << 2) | (padded[:, 2] << 4) | (padded[:, 3] << 6)).astype(np.uint8)
    body = [flat[: width + 1].astype("<i4").tobytes()]
    change = np.flatnonzero(np.diff(codes)) + 1
    for a, b in zip(np.r_[0, change].tolist(), np.r_[change, codes.size].tolist()):
        body.append(diffs[a:b].astype(_CODE_DTYPES[int(codes[a])]).tobytes())
    buffer = b"".join(body)
    out = [b"VMS.XI\0\0", struct.pack("<7i", 1, width, height, 32, 4, 1, table.size), table.tobytes(),
           struct.pack("<i", len(buffer)), buffer, struct.pack("<i", 4 * flat.size), struct.pack("<i", 0)]  # fmt: skip
    props = properties or {}
    out.append(struct.pack("<i", len(props)))
    for name, value in props.items():
        raw = name.encode("latin-1")
        out.append(struct.pack("<i", len(raw)) + raw)
        if isinstance(value, bool | int | np.integer):
            out.append(struct.pack("<ii", _TYPE_INT, int(value)))
        elif isinstance(value, float | np.floating):
            out.append(struct.pack("<id", _TYPE_DOUBLE, float(value)))
        else:
            text = str(value).encode("latin-1")
            out.append(struct.pack("<ii", _TYPE_STRING, len(text)) + text)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(b"".join(out))
    tmp.replace(path)


def xim_loader(path: Path, geometry: Geometry, gantry_deg: float) -> Callable[[], NDArray[Any]]:
    """A loader for :class:`~.readers.ImageFrame`: the pixels of a ``.xim`` file, checked
    against the geometry (size, ``PixelWidth``/``PixelHeight``) and the frames.csv gantry
    angle (``GantryRtn``) where the header holds them (module notes)."""

    def load() -> NDArray[Any]:
        image = read_xim(path)
        h, w = image.pixels.shape
        if (h, w) != (geometry.rows, geometry.columns):
            raise InputError(f"{path}: image is {w} x {h} pixels, geometry says {geometry.columns} x {geometry.rows}")
        for key in ("PixelWidth", "PixelHeight"):
            value = image.properties.get(key)
            if isinstance(value, int | float) and abs(10.0 * value - geometry.pixel_mm) > 1e-4 * geometry.pixel_mm:
                raise InputError(f"{path}: {key} {10.0 * value:g} mm, geometry says pixel_mm = {geometry.pixel_mm:g}")
        gantry = image.properties.get("GantryRtn")
        if isinstance(gantry, int | float) and np.isfinite(gantry_deg):
            diff = (float(gantry) - gantry_deg + 180.0) % 360.0 - 180.0
            if abs(diff) > 0.5:
                raise InputError(f"{path}: GantryRtn {float(gantry):g} deg, frames.csv says {gantry_deg:g} deg")
        pixels = image.pixels.astype(np.float64)
        if geometry.marker_polarity == "bright":
            return float(pixels.max()) - pixels
        return pixels

    return load
