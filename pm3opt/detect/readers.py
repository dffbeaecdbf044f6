"""Image folders for ``pm3opt detect`` (docs: coordinates, "Files").

Two layouts:

- a folder of DICOM RT Image files, one projection each. Frames are ordered by
  InstanceNumber (0020,0013); ``time_s`` comes from AcquisitionDateTime (0008,002A), else
  AcquisitionTime (0008,0032), relative to the first frame; ``gantry_deg`` from
  GantryAngle (300A,011E). RTImageSID (3002,0026), RadiationMachineSAD (3002,0022),
  ImagePlanePixelSpacing (3002,0011) and the image size are checked against the
  geometry (relative tolerance 1e-4); XRayImageReceptorTranslation (3002,000D), when
  present, gives this image's piercing point ``(u0, v0)``. A PixelIntensityRelationshipSign
  (0028,1041) of -1 is honoured (the image is inverted so that markers are dark).
- a folder of 16-bit TIFF/PNG images with ``frames.csv``
  (``frame,time_s,gantry_deg,file``, optionally ``kv_source_deg``); the geometry's
  ``marker_polarity = "bright"`` inverts them.

Problems with the folder itself (missing, empty, no DICOM and no frames.csv, a bad
frames.csv) raise :class:`~pm3opt.errors.InputError`. Problems with one file (unreadable,
not an image, wrong size or spacing, no gantry angle, missing) are returned as
``(file, message)`` failures so the other frames can go on.
"""

from __future__ import annotations

import datetime as dt
import math
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..geometry import Geometry, kv_source_angle_deg
from ..io import Table, parse_integer, parse_number, read_table

__all__ = ["ImageFrame", "read_dicom_files", "read_image_folder"]

IMAGE_SUFFIXES = (".tif", ".tiff", ".png")
_RTOL = 1e-4


@dataclass(frozen=True)
class ImageFrame:
    """One projection of an image folder, its pixels read on demand.

    Attributes
    ----------
    frame : int
    time_s, gantry_deg : float
    kv_source_deg : float
        NaN unless given directly (frames.csv column ``kv_source_deg``).
    file : Path
    piercing_mm : (float, float) or None
        ``(u0, v0)`` from the DICOM XRayImageReceptorTranslation.
    loader : callable
        Returns the image, shape (rows, columns), markers dark; raises InputError.
    """

    frame: int
    time_s: float
    gantry_deg: float
    kv_source_deg: float
    file: Path
    piercing_mm: tuple[float, float] | None
    loader: Callable[[], NDArray[Any]]

    def load(self) -> NDArray[Any]:
        return self.loader()

    def phi_deg(self, geometry: Geometry) -> float:
        """kV source angle of this frame."""
        return float(kv_source_angle_deg(np.array([self.gantry_deg]), geometry.kv_offset_deg,
                                         np.array([self.kv_source_deg]))[0])  # fmt: skip

    def pixel_shift(self, geometry: Geometry) -> NDArray[np.float64] | None:
        """``(col, row)`` by which this image's projections differ from the geometry's
        (its own piercing point against the geometry's flexmap), or None."""
        if self.piercing_mm is None:
            return None
        phi = self.phi_deg(geometry)
        u0, v0 = geometry.piercing_mm(phi)
        d_uv = np.array([self.piercing_mm[0] - float(u0), self.piercing_mm[1] - float(v0)])
        if np.allclose(d_uv, 0.0, atol=1e-9):
            return None
        shift = geometry.detector_mm_to_pixels(d_uv) - geometry.detector_mm_to_pixels(np.zeros(2))
        return np.asarray(shift, dtype=float)


def read_image_folder(folder: str | Path, geometry: Geometry) -> tuple[list[ImageFrame], list[tuple[str, str]]]:
    """List the projections of an image folder (see the module notes).

    Returns
    -------
    frames : list of ImageFrame
        In frame order.
    failures : list of (str, str)
        ``(file, one-line message)`` of files that cannot be used.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"{folder}: folder not found")
    if not folder.is_dir():
        raise InputError(f"{folder}: is not a folder")
    if (folder / "frames.csv").exists():
        return _read_frames_csv(folder, geometry)
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        raise InputError(f"{folder}: empty folder, expected DICOM RT Image files or images with frames.csv")
    return _read_dicom_folder(folder, files, geometry)


def read_dicom_files(
    files: list[Path], geometry: Geometry, folder: str | Path | None = None
) -> tuple[list[ImageFrame], list[tuple[str, str]]]:
    """List the given DICOM RT Image files as projections of one arc (a folder that is still filling).

    As :func:`read_image_folder` does for a DICOM folder, but only for ``files``: frames in
    InstanceNumber order, times relative to the first of them (give the arc's first file
    among them to keep the times of a growing folder), and the files that cannot be used
    as ``(file, one-line message)``. ``folder`` names the folder in messages (default: that
    of the first file). Raises InputError if none of the files is usable.
    """
    paths = [Path(f) for f in files]
    where = Path(folder) if folder is not None else (paths[0].parent if paths else Path("."))
    return _read_dicom_folder(where, paths, geometry)


# ---------------------------------------------------------------------------- DICOM
def _dicom_time_s(ds: Any) -> float | None:
    text = str(getattr(ds, "AcquisitionDateTime", "") or "").strip()
    if text:
        base = text.split("+")[0].split("-")[0]
        for fmt in ("%Y%m%d%H%M%S.%f", "%Y%m%d%H%M%S", "%Y%m%d%H%M"):
            try:
                when = dt.datetime.strptime(base, fmt)
                return (when - dt.datetime(1970, 1, 1)).total_seconds()
            except ValueError:
                continue
    text = str(getattr(ds, "AcquisitionTime", "") or "").strip()
    if text:
        for fmt in ("%H%M%S.%f", "%H%M%S", "%H%M"):
            try:
                when = dt.datetime.strptime(text, fmt)
                return when.hour * 3600.0 + when.minute * 60.0 + when.second + when.microsecond * 1e-6
            except ValueError:
                continue
    return None


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= _RTOL * max(abs(a), abs(b), 1e-12)


def _dicom_number(path: Path, ds: Any, keyword: str, tag: str) -> float:
    """A finite number from a DICOM attribute, or an InputError naming it."""
    value = getattr(ds, keyword, None)
    if value is None or str(value).strip() == "":
        raise InputError(f"{path}: DICOM without {keyword} {tag}")
    number = float(value)
    if not (math.isfinite(number) and abs(number) <= 1e6):
        raise InputError(f"{path}: DICOM {keyword} {tag} is not finite (or beyond 1e6): {str(value)!r}")
    return number


def _check_dicom_sizes(path: Path, ds: Any, geometry: Geometry) -> None:
    """Image size, pixel spacing, SID and SAD against the geometry."""
    rows, cols = int(getattr(ds, "Rows", 0)), int(getattr(ds, "Columns", 0))
    if (rows, cols) != (geometry.rows, geometry.columns):
        raise InputError(f"{path}: image is {cols} x {rows} pixels, geometry says {geometry.columns} x {geometry.rows}")
    spacing = getattr(ds, "ImagePlanePixelSpacing", None)
    if spacing is None:
        raise InputError(f"{path}: DICOM without ImagePlanePixelSpacing (3002,0011)")
    if not all(_close(float(s), geometry.pixel_mm) for s in spacing):
        raise InputError(
            f"{path}: ImagePlanePixelSpacing {[float(s) for s in spacing]} mm disagrees with pixel_mm "
            f"{geometry.pixel_mm} of the geometry"
        )
    for keyword, tag, expected, name in (
        ("RTImageSID", "(3002,0026)", geometry.sid_mm, "sid_mm"),
        ("RadiationMachineSAD", "(3002,0022)", geometry.sad_mm, "sad_mm"),
    ):
        value = getattr(ds, keyword, None)
        if value is not None and str(value).strip() != "" and not _close(float(value), expected):
            raise InputError(
                f"{path}: {keyword} {tag} = {float(value)} mm disagrees with {name} = {expected} of the geometry"
            )


def _check_dicom_header(
    path: Path, ds: Any, geometry: Geometry
) -> tuple[int, float, float, tuple[float, float] | None, int]:
    """Checked (instance number, time, gantry angle, piercing point, intensity sign)."""
    number = getattr(ds, "InstanceNumber", None)
    if number is None or str(number).strip() == "":
        raise InputError(f"{path}: DICOM without InstanceNumber (0020,0013), cannot order the frame")
    gantry = _dicom_number(path, ds, "GantryAngle", "(300A,011E)")
    time_s = _dicom_time_s(ds)
    if time_s is None:
        raise InputError(f"{path}: DICOM without AcquisitionDateTime (0008,002A) or AcquisitionTime (0008,0032)")
    _check_dicom_sizes(path, ds, geometry)
    piercing = None
    translation = getattr(ds, "XRayImageReceptorTranslation", None)
    if translation is not None and len(translation) >= 2:
        piercing = (float(translation[0]), float(translation[1]))
        if not all(math.isfinite(v) for v in piercing):
            raise InputError(f"{path}: DICOM XRayImageReceptorTranslation (3002,000D) is not finite")
    sign = int(getattr(ds, "PixelIntensityRelationshipSign", 1) or 1)
    return int(number), float(time_s), gantry, piercing, sign


def _dicom_loader(path: Path, geometry: Geometry, sign: int) -> Callable[[], NDArray[Any]]:
    def load() -> NDArray[Any]:
        import pydicom

        try:
            ds = pydicom.dcmread(str(path))
            pixels = ds.pixel_array
        except Exception as exc:  # pydicom raises many types for broken files
            raise InputError(f"{path}: cannot read the DICOM pixel data ({type(exc).__name__}: {exc})") from None
        if pixels.shape != (geometry.rows, geometry.columns):
            raise InputError(
                f"{path}: pixel array of shape {pixels.shape}, geometry says {(geometry.rows, geometry.columns)}"
            )
        if sign < 0:
            top = float(2 ** int(getattr(ds, "BitsStored", 16)) - 1)
            pixels = top - pixels.astype(np.float64)
        return pixels

    return load


def _dicom_header(path: Path, geometry: Geometry) -> tuple[Any, ...]:
    """The checked header of one DICOM file, or an InputError naming it."""
    import pydicom

    try:
        ds = pydicom.dcmread(str(path), stop_before_pixels=True)
    except Exception as exc:  # pydicom raises many types for broken files
        raise InputError(f"{path}: not a readable DICOM file ({type(exc).__name__})") from None
    try:
        return (*_check_dicom_header(path, ds, geometry), path)
    except (TypeError, ValueError, OverflowError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: malformed DICOM value ({exc})") from None


def _check_dicom_order(folder: Path, headers: list[tuple[Any, ...]]) -> None:
    """InstanceNumbers distinct, acquisition times increasing with them."""
    for first, second in pairwise(headers):
        if first[0] == second[0]:
            raise InputError(f"{folder}: two DICOM files with InstanceNumber {first[0]}")
        if second[1] <= first[1]:
            raise InputError(
                f"{second[5]}: acquisition time {second[1] - headers[0][1]:g} s is not after that of InstanceNumber "
                f"{first[0]} ({first[5].name}, {first[1] - headers[0][1]:g} s): frames must be in time order by "
                "InstanceNumber"
            )


def _read_dicom_folder(
    folder: Path, files: list[Path], geometry: Geometry
) -> tuple[list[ImageFrame], list[tuple[str, str]]]:
    headers = []
    failures: list[tuple[str, str]] = []
    for path in files:
        try:
            headers.append(_dicom_header(path, geometry))
        except InputError as exc:
            failures.append((str(path), str(exc)))
    if not headers:
        if failures:
            raise InputError(
                f"{folder}: no usable DICOM image ({len(failures)} file(s) failed; first: {failures[0][1]})"
            )
        raise InputError(f"{folder}: no DICOM image found")
    headers.sort(key=lambda h: h[0])
    _check_dicom_order(folder, headers)
    t0 = headers[0][1]
    frames = [
        ImageFrame(number, time_s - t0, gantry, math.nan, path, piercing, _dicom_loader(path, geometry, sign))
        for number, time_s, gantry, piercing, sign, path in headers
    ]
    return frames, failures


# ---------------------------------------------------------------------------- TIFF / PNG
def _image_loader(path: Path, geometry: Geometry) -> Callable[[], NDArray[Any]]:
    def load() -> NDArray[Any]:
        import cv2

        if not path.exists():
            raise InputError(f"{path}: file not found (named in frames.csv)")
        with quiet_stderr():  # libpng/libtiff print warnings on the process's stderr
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(f"{path}: not a readable TIFF/PNG image")
        if image.ndim != 2:
            raise InputError(f"{path}: expected a single-channel (grey) image, got shape {image.shape}")
        if image.dtype != np.uint16:
            bits = {np.dtype(np.uint8): "8-bit", np.dtype(np.float32): "32-bit float"}.get(
                image.dtype, str(image.dtype)
            )
            raise InputError(f"{path}: expected 16-bit grey values (CONTRACT.md), got {bits}")
        if image.shape != (geometry.rows, geometry.columns):
            raise InputError(
                f"{path}: image is {image.shape[1]} x {image.shape[0]} pixels, geometry says "
                f"{geometry.columns} x {geometry.rows}"
            )
        if geometry.marker_polarity == "bright":
            return 65535.0 - image.astype(np.float64)
        return image

    return load


def _inside(folder: Path, table: Path, line: int, name: str) -> Path:
    """The image named in frames.csv; it must lie inside the image folder (no absolute
    path, no ``..`` or link leading out of it)."""
    path = folder / name
    if Path(name).is_absolute() or not path.resolve().is_relative_to(folder.resolve()):
        raise InputError(f"{table}: row {line}: file {name!r} is outside the image folder {folder}")
    return path


def _loader(path: Path, geometry: Geometry, gantry_deg: float) -> Callable[[], NDArray[Any]]:
    """The loader of a file named by frames.csv: ``.xim`` (:mod:`.xim`) or TIFF/PNG."""
    if path.suffix.lower() == ".xim":
        from .xim import xim_loader

        return xim_loader(path, geometry, gantry_deg)
    return _image_loader(path, geometry)


def _frames_csv_row(
    folder: Path, table: Table, line: int, row: dict[str, str]
) -> tuple[int, float, float, float, Path]:
    has_gantry, has_kv = "gantry_deg" in table.header, "kv_source_deg" in table.header
    frame = parse_integer(table.path, line, row, "frame")
    time_s = parse_number(table.path, line, row, "time_s")
    gantry = parse_number(table.path, line, row, "gantry_deg", allow_empty=has_kv) if has_gantry else math.nan
    kv = parse_number(table.path, line, row, "kv_source_deg", allow_empty=True) if has_kv else math.nan
    if math.isnan(gantry) and math.isnan(kv):
        raise InputError(f"{table.path}: row {line}: gantry_deg and kv_source_deg are both empty")
    name = row.get("file", "")
    if not name:
        raise InputError(f"{table.path}: row {line}: column file is empty")
    return frame, time_s, gantry, kv, _inside(folder, table.path, line, name)


def _read_frames_csv(folder: Path, geometry: Geometry) -> tuple[list[ImageFrame], list[tuple[str, str]]]:
    table = read_table(folder / "frames.csv", ("frame", "time_s", "file"))
    path = table.path
    if not ("gantry_deg" in table.header or "kv_source_deg" in table.header):
        raise InputError(f"{path}: missing column gantry_deg (or kv_source_deg)")
    if not table.rows:
        raise InputError(f"{path}: no frames (the table has only a header)")
    frames: list[ImageFrame] = []
    failures: list[tuple[str, str]] = []
    seen: dict[int, int] = {}
    for line, row in table.rows:
        frame, time_s, gantry, kv, image_path = _frames_csv_row(folder, table, line, row)
        if frame in seen:
            raise InputError(f"{path}: row {line}: duplicate frame {frame} (first at row {seen[frame]})")
        seen[frame] = line
        if not image_path.is_file():
            failures.append((str(image_path), f"{image_path}: file not found (frames.csv row {line})"))
            continue
        frames.append(ImageFrame(frame, time_s, gantry, kv, image_path, None, _loader(image_path, geometry, gantry)))
    frames.sort(key=lambda f: f.frame)
    for a, b in pairwise(frames):
        if b.time_s <= a.time_s:
            raise InputError(f"{path}: time_s must increase with frame, frame {b.frame} is not after frame {a.frame}")
    if not frames:
        raise InputError(f"{path}: none of the {len(table.rows)} image file(s) named exists (first: {failures[0][1]})")
    return frames, failures


@contextmanager
def quiet_stderr() -> Iterator[None]:
    """Silence the process's stderr (file descriptor 2) for a C library call that prints
    warnings there (libpng, libtiff); Python's own ``sys.stderr`` is untouched."""
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
