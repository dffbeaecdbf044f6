"""Import of KIM (kilovoltage intrafraction monitoring) marker logs into contract files.

KIM writes one ``MarkerLocationsGA_CouchShift_<j>.txt`` log per couch-shift segment of an
arc: a comma-separated table with one row per kV frame,

``Frame No, Time (sec), Gantry, Marker_<m>_AP, Marker_<m>_LR, Marker_<m>_SI, ...,
Marker_<m>_X, Marker_<m>_Y, ..., Marker_<m>_Correlation, ..., Filename``

(header names may carry trailing spaces). ``Marker_<m>_X/Y`` are the 2D detections
(0-based pixel column and row of the kV image), ``Marker_<m>_LR/AP/SI`` KIM's own 3D
estimate in mm, already in the contract's axes (lr, ap, si; docs: coordinates, "The patient frame"), and
``Marker_<m>_Correlation`` KIM's template-match score (0 to 1). ``Gantry`` is the angle
KIM used for the projection; with the fitted Varian geometry shipped in
``pm3opt/data/kim/geometry.toml`` (``kv_offset_deg = 0``) it is the kV source angle. The
angle in the image file names is ``Gantry + 180`` and is not used.

The planned marker positions come from ``co-ords.txt``: one row ``x y z`` per marker in
cm, DICOM patient axes (head-first supine), and a last row with the isocentre. In the
contract frame ``lr = 10 (x - x_iso)``, ``ap = -10 (y - y_iso)``, ``si = 10 (z - z_iso)``
mm. The order of the rows need not be KIM's marker order: reference point ``j`` is the
planned marker that matches KIM's ``Marker_j`` by layout (the permutation minimising the
distance between the centred planned layout and the centred mean KIM layout).

:func:`import_kim` writes ``geometry.toml``, ``reference.csv``, ``detections.csv`` (the
contract columns plus ``kv_source_deg``, ``correlation``, ``kim_frame`` and ``segment``),
``kim_trajectory.csv`` (KIM's estimate, trajectory format) and ``kim_import.json``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .geometry import Geometry
from .io import (
    ResultFolder,
    atomic_writer,
    parse_integer,
    parse_number,
    read_table,
    read_text,
    write_csv,
    write_json,
    write_reference,
    write_trajectory,
)
from .validate import check_reference_points

__all__ = [
    "KIM_GEOMETRY_PATH",
    "KimImport",
    "KimLog",
    "import_kim",
    "match_markers",
    "merge_kim_logs",
    "read_kim_coords",
    "read_kim_log",
]

FloatArray = NDArray[np.float64]

#: The Varian kV geometry fitted to KIM's own 3D -> 2D projections (see ``pm3opt/data/kim/README.md``).
KIM_GEOMETRY_PATH = Path(__file__).parent / "data" / "kim" / "geometry.toml"

_FIXED_COLUMNS = ("Frame No", "Time (sec)", "Gantry")


@dataclass(frozen=True)
class KimLog:
    """One or more KIM logs as arrays, frames in time order.

    Attributes
    ----------
    kim_frame : ndarray of int, shape (N,)
        KIM's ``Frame No``.
    time_s, gantry_deg : ndarray, shape (N,)
        ``Time (sec)`` and ``Gantry``.
    pixels : ndarray, shape (N, n, 2)
        ``(Marker_m_X, Marker_m_Y)``: column and row in pixels, NaN where absent.
    correlation : ndarray, shape (N, n)
        ``Marker_m_Correlation``, NaN where the log has no such column.
    kim_points_mm : ndarray, shape (N, n, 3)
        KIM's 3D estimate ``(Marker_m_LR, Marker_m_AP, Marker_m_SI)``.
    segment : ndarray of int, shape (N,)
        Index of the log (couch-shift segment) each frame came from.
    """

    kim_frame: NDArray[np.int64]
    time_s: FloatArray
    gantry_deg: FloatArray
    pixels: FloatArray
    correlation: FloatArray
    kim_points_mm: FloatArray
    segment: NDArray[np.int64]

    @property
    def n_frames(self) -> int:
        """N, the number of frames."""
        return int(self.time_s.shape[0])

    @property
    def n_markers(self) -> int:
        """n, the number of markers."""
        return int(self.pixels.shape[1])


def _log_columns(path: Path, header: list[str]) -> tuple[dict[str, int], int]:
    """Column index by name and the number of markers of a log header."""
    missing = [c for c in _FIXED_COLUMNS if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}: not a KIM MarkerLocationsGA log")
    markers = 0
    while f"Marker_{markers}_X" in header:
        markers += 1
    if markers < 3:
        raise InputError(f"{path}: found {markers} marker column group(s) Marker_<m>_X; need at least 3")
    needed = [f"Marker_{m}_{field}" for m in range(markers) for field in ("Y", "LR", "AP", "SI")]
    missing = [c for c in needed if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}")
    return {name: j for j, name in enumerate(header)}, markers


def _log_row(path: Path, line: int, row: dict[str, str], markers: int) -> tuple[Any, ...]:
    """Frame, time, gantry, pixels (n, 2), correlation (n,), KIM points (n, 3) of one data row."""
    frame = parse_integer(path, line, row, "Frame No")

    def cell(name: str) -> float:
        return parse_number(path, line, row, name, allow_empty=True) if name in row else math.nan

    pixels = [[cell(f"Marker_{m}_X"), cell(f"Marker_{m}_Y")] for m in range(markers)]
    correlation = [cell(f"Marker_{m}_Correlation") for m in range(markers)]
    points = [[cell(f"Marker_{m}_{a}") for a in ("LR", "AP", "SI")] for m in range(markers)]
    time_s = parse_number(path, line, row, "Time (sec)")
    return frame, time_s, parse_number(path, line, row, "Gantry"), pixels, correlation, points


def read_kim_log(path: str | Path, segment: int = 0) -> KimLog:
    """Read one ``MarkerLocationsGA_*.txt`` log.

    Parameters
    ----------
    path : path
        The log (comma-separated, header row first). Every data row must have as many
        fields as the header (a row with one more or one fewer would shift the columns).
    segment : int
        Couch-shift segment index recorded for its frames.

    Returns
    -------
    KimLog
        Frames in the order of the log, which must be strictly increasing in time.
    """
    path = Path(path)
    table = read_table(path, (), strict_fields=True)
    _, markers = _log_columns(path, table.header)
    rows = [_log_row(path, line, row, markers) for line, row in table.rows]
    if not rows:
        raise InputError(f"{path}: no frames (the log has only a header)")
    frames, times, gantry, pixels, corr, points = (list(c) for c in zip(*rows))
    t = np.asarray(times, dtype=float)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise InputError(
            f"{path}: row {table.rows[bad[0] + 1][0]}: Time (sec) {t[bad[0] + 1]:g} is not after the previous "
            f"row's {t[bad[0]]:g}"
        )
    return KimLog(
        kim_frame=np.asarray(frames, dtype=np.int64),
        time_s=t,
        gantry_deg=np.asarray(gantry, dtype=float),
        pixels=np.asarray(pixels, dtype=float),
        correlation=np.asarray(corr, dtype=float),
        kim_points_mm=np.asarray(points, dtype=float),
        segment=np.full(len(frames), segment, dtype=np.int64),
    )


def merge_kim_logs(logs: Sequence[KimLog], names: Sequence[str] | None = None) -> KimLog:
    """Several segments' logs as one, frames sorted by time (times must all differ).

    ``names`` (one per log) are used in the error message when two frames share a time.
    """
    if not logs:
        raise InputError("no KIM log given")
    if len({log.n_markers for log in logs}) != 1:
        raise InputError(f"the KIM logs have different numbers of markers: {[log.n_markers for log in logs]}")
    fields = ("kim_frame", "time_s", "gantry_deg", "pixels", "correlation", "kim_points_mm", "segment")
    stacked = {f: np.concatenate([getattr(log, f) for log in logs]) for f in fields}
    order = np.argsort(stacked["time_s"], kind="stable")
    t = stacked["time_s"][order]
    same = np.flatnonzero(np.diff(t) <= 0)
    if same.size:
        seg = stacked["segment"][order][[same[0], same[0] + 1]]
        labels = [names[s] if names else f"log {s}" for s in seg]
        raise InputError(f"{labels[0]} and {labels[1]} both have a frame at time {t[same[0]]:g} s")
    return KimLog(**{f: v[order] for f, v in stacked.items()})


def read_kim_coords(path: str | Path) -> FloatArray:
    """Planned marker positions from ``co-ords.txt``, contract mm relative to the isocentre.

    Parameters
    ----------
    path : path
        Rows ``x y z`` (cm, DICOM patient axes, head-first supine; blanks or commas between
        numbers), one per marker, the last row the isocentre.

    Returns
    -------
    ndarray, shape (n, 3)
        ``(lr, ap, si) = (10 dx, -10 dy, 10 dz)`` mm with ``d = row - isocentre``.
    """
    path = Path(path)
    rows = []
    for line_no, text in enumerate(read_text(path, "KIM co-ords.txt").splitlines(), start=1):
        parts = text.replace(",", " ").split()
        if not parts:
            continue
        if len(parts) != 3:
            raise InputError(f"{path}: row {line_no}: expected 3 numbers x y z (cm), got {len(parts)}")
        rows.append([parse_number(path, line_no, dict(zip("xyz", parts)), c) for c in "xyz"])
    if len(rows) < 4:
        raise InputError(f"{path}: expected at least 3 marker rows and a last isocentre row, got {len(rows)} row(s)")
    cm = np.asarray(rows)
    relative = cm[:-1] - cm[-1]
    return 10.0 * relative * np.array([1.0, -1.0, 1.0])


def match_markers(planned_mm: FloatArray, kim_points_mm: FloatArray) -> tuple[NDArray[np.int64], float]:
    """Which planned marker is KIM's ``Marker_j``, by layout.

    Parameters
    ----------
    planned_mm : ndarray, shape (n, 3)
        Planned positions (any order).
    kim_points_mm : ndarray, shape (N, n, 3)
        KIM's 3D estimates per frame.

    Returns
    -------
    order : ndarray of int, shape (n,)
        ``planned_mm[order[j]]`` is KIM's marker j: the permutation minimising
        ``sum_j |(p_order[j] - mean p) - (k_j - mean k)|^2`` with ``k_j`` the median KIM
        position of marker j.
    shape_mismatch_mm : float
        Largest difference between a planned and a KIM inter-marker distance after matching.
    """
    n = planned_mm.shape[0]
    if kim_points_mm.shape[1] != n:
        raise InputError(f"co-ords.txt has {n} markers but the KIM log has {kim_points_mm.shape[1]}")
    if n > 8:
        raise InputError(f"matching {n} markers by layout is not supported (at most 8)")
    kim = np.nanmedian(kim_points_mm, axis=0)
    if not np.all(np.isfinite(kim)):
        raise InputError("the KIM log has a marker without any 3D position: cannot match markers by layout")
    kim_c = kim - kim.mean(axis=0)
    plan_c = planned_mm - planned_mm.mean(axis=0)
    best = min(itertools.permutations(range(n)), key=lambda p: float(np.sum((plan_c[list(p)] - kim_c) ** 2)))
    order = np.asarray(best, dtype=np.int64)
    matched = planned_mm[order]

    def distances(x: FloatArray) -> FloatArray:
        return np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)

    return order, float(np.max(np.abs(distances(matched) - distances(kim))))


@dataclass(frozen=True)
class KimImport:
    """What :func:`import_kim` wrote: the merged log, reference (KIM marker order) and summary."""

    log: KimLog
    reference_mm: FloatArray
    marker_order: NDArray[np.int64]
    summary: dict[str, Any]


#: Largest difference (mm) between a planned and a KIM inter-marker distance that
#: :func:`import_kim` accepts without ``force``. The real cases shipped with pm3opt differ by
#: 0.38 and 0.41 mm; co-ords in mm instead of cm, or a wrong plan, differ by tens to hundreds.
MAX_SHAPE_MISMATCH_MM = 2.0

#: The files :func:`import_kim` writes (one result set).
KIM_IMPORT_FILES = ("geometry.toml", "reference.csv", "detections.csv", "kim_trajectory.csv", "kim_import.json")


def check_marker_plan(planned_mm: FloatArray, coords: str | Path, mismatch_mm: float, *, force: bool = False) -> None:
    """Refuse a marker plan that cannot be this patient's: coincident or collinear markers, or
    a layout that differs from KIM's by more than :data:`MAX_SHAPE_MISMATCH_MM` (unless ``force``)."""
    try:
        check_reference_points(planned_mm)
    except InputError as exc:
        raise InputError(f"{coords}: planned markers: {exc}") from None
    gaps = np.linalg.norm(planned_mm[:, None] - planned_mm[None], axis=-1)[np.triu_indices(len(planned_mm), 1)]
    if np.min(gaps) < 1.0:
        raise InputError(f"{coords}: two planned markers are {np.min(gaps):.3g} mm apart (less than 1 mm)")
    if mismatch_mm > MAX_SHAPE_MISMATCH_MM and not force:
        raise InputError(
            f"{coords}: the planned marker layout differs from KIM's by {mismatch_mm:.3g} mm (inter-marker "
            f"distance), more than {MAX_SHAPE_MISMATCH_MM:g} mm: wrong plan or units (co-ords are cm)? "
            "--force imports it anyway"
        )


def import_kim(
    logs: Sequence[str | Path],
    coords: str | Path,
    out_dir: str | Path,
    geometry: str | Path | Geometry | None = None,
    *,
    force: bool = False,
) -> KimImport:
    """Convert KIM logs and ``co-ords.txt`` into contract files.

    Parameters
    ----------
    logs : sequence of path
        ``MarkerLocationsGA_CouchShift_<j>.txt`` files, segment j in the given order.
    coords : path
        ``co-ords.txt``.
    out_dir : path
        Output folder (created), written as one set (:class:`~pm3opt.io.ResultFolder`):
        ``geometry.toml``, ``reference.csv``, ``detections.csv``, ``kim_trajectory.csv``,
        ``kim_import.json``.
    geometry : path or Geometry, optional
        The machine's kV geometry; the fitted Varian KIM geometry by default.
    force : bool
        Import a plan whose layout differs from KIM's by more than
        :data:`MAX_SHAPE_MISMATCH_MM` (coincident or collinear markers are always refused).

    Returns
    -------
    KimImport
    """
    folder = ResultFolder(out_dir, KIM_IMPORT_FILES)
    if geometry is None:
        geometry = KIM_GEOMETRY_PATH
    geo = geometry if isinstance(geometry, Geometry) else Geometry.from_toml(geometry)
    paths = [Path(p) for p in logs]
    merged = merge_kim_logs([read_kim_log(p, segment=j) for j, p in enumerate(paths)], [str(p) for p in paths])
    planned = read_kim_coords(coords)
    order, mismatch = match_markers(planned, merged.kim_points_mm)
    check_marker_plan(planned, coords, mismatch, force=force)
    reference = planned[order]
    summary: dict[str, Any] = {
        "logs": [p.name for p in paths],
        "coords": Path(coords).name,
        "frames": merged.n_frames,
        "markers": merged.n_markers,
        "detections": int(np.sum(np.all(np.isfinite(merged.pixels), axis=-1))),
        "marker_order": order.tolist(),
        "shape_mismatch_mm": round(mismatch, 4),
        "forced": bool(force and mismatch > MAX_SHAPE_MISMATCH_MM),
        "time_span_s": [float(merged.time_s[0]), float(merged.time_s[-1])],
    }
    with folder.writing() as out:
        _write_import(out, geo, merged, reference, summary)
    return KimImport(log=merged, reference_mm=reference, marker_order=order, summary=summary)


def _write_import(out: Path, geo: Geometry, merged: KimLog, reference: FloatArray, summary: dict[str, Any]) -> None:
    with atomic_writer(out / "geometry.toml") as handle:
        handle.write(geo.to_toml())
    write_reference(out / "reference.csv", reference)
    frames = np.arange(merged.n_frames)
    phi = merged.gantry_deg + geo.kv_offset_deg

    def detection_rows() -> Any:
        for k in range(merged.n_frames):
            for i in range(merged.n_markers):
                col, row = merged.pixels[k, i]
                if not (math.isfinite(col) and math.isfinite(row)):
                    continue
                yield (
                    int(frames[k]), merged.time_s[k], merged.gantry_deg[k], phi[k], i, col, row,
                    merged.correlation[k, i], int(merged.kim_frame[k]), int(merged.segment[k]),
                )  # fmt: skip

    write_csv(
        out / "detections.csv",
        ("frame", "time_s", "gantry_deg", "kv_source_deg", "point", "col_px", "row_px",
         "correlation", "kim_frame", "segment"),
        detection_rows(),
    )  # fmt: skip
    write_trajectory(out / "kim_trajectory.csv", frames, merged.time_s, merged.gantry_deg, merged.kim_points_mm)
    write_json(out / "kim_import.json", summary)
