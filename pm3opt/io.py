"""Contract files in and out (docs: coordinates, "Files").

Readers validate as they go and raise :class:`~pm3opt.errors.InputError` naming the file,
the row (1-based line number in the file, header = line 1) and the field. Writers are
atomic: they write a temporary file beside the target and rename it, so an interrupted
or failed run never leaves a half-written output.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError

__all__ = [
    "Detections",
    "Reference",
    "Trajectory",
    "atomic_writer",
    "read_detections",
    "read_reference",
    "read_trajectory",
    "write_csv",
    "write_json",
    "write_reference",
]

FloatArray = NDArray[np.float64]

REFERENCE_COLUMNS = ("point", "lr_mm", "ap_mm", "si_mm")
TRAJECTORY_COLUMNS = ("frame", "time_s", "gantry_deg", "point", "lr_mm", "ap_mm", "si_mm")
POSES_COLUMNS = (
    "frame", "time_s", "gantry_deg", "t_lr_mm", "t_ap_mm", "t_si_mm",
    "rot_lr_deg", "rot_ap_deg", "rot_si_deg", "qw", "qx", "qy", "qz",
)  # fmt: skip
#: Optional per-frame standard deviations of ``poses.csv`` (the contract), after its columns.
POSE_SD_COLUMNS = ("t_lr_sd_mm", "t_ap_sd_mm", "t_si_sd_mm", "rot_lr_sd_deg", "rot_ap_sd_deg", "rot_si_sd_deg")
DETECTIONS_COLUMNS = ("frame", "time_s", "gantry_deg", "point", "col_px", "row_px")


# ---------------------------------------------------------------------------- writing
@contextmanager
def atomic_writer(path: str | Path, newline: str | None = None) -> Iterator[IO[str]]:
    """Open a temporary text file beside ``path``; rename it onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline=newline) as handle:
            yield handle
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _format(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return repr(float(value))  # shortest text that reads back to the same double


def write_csv(path: str | Path, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """Write a CSV table atomically; floats are written exactly (shortest round-trip text)."""
    with atomic_writer(path, newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_format(v) for v in row])


def write_reference(path: str | Path, points_mm: ArrayLike) -> None:
    """Write ``reference.csv``: one row ``point, lr_mm, ap_mm, si_mm`` per point, numbered from 0."""
    write_csv(path, REFERENCE_COLUMNS, ((i, *xyz) for i, xyz in enumerate(np.asarray(points_mm, dtype=float))))


def write_json(path: str | Path, data: Any) -> None:
    """Write JSON atomically, converting numpy scalars and arrays."""

    def convert(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"cannot write {type(obj).__name__} as JSON")

    with atomic_writer(path) as handle:
        json.dump(data, handle, indent=2, default=convert, allow_nan=False)
        handle.write("\n")


# ---------------------------------------------------------------------------- reading
def _open_table(path: str | Path, required: Sequence[str]) -> tuple[Path, list[str], list[tuple[int, dict[str, str]]]]:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected a CSV file") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text (UTF-8) CSV file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    if not header:
        raise InputError(f"{path}: empty file, expected a header row with {', '.join(required)}")
    reader.fieldnames = header
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}")
    rows = []
    for line_no, row in enumerate(reader, start=2):
        if all((v is None or str(v).strip() == "") for v in row.values()):
            continue
        rows.append((line_no, {k: (v or "").strip() for k, v in row.items() if k is not None}))
    return path, header, rows


def _number(path: Path, line: int, row: dict[str, str], column: str, *, allow_empty: bool = False) -> float:
    text = row.get(column, "")
    if text == "":
        if allow_empty:
            return math.nan
        raise InputError(f"{path}: row {line}: column {column} is empty")
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{path}: row {line}: column {column} is not a number: {text!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{path}: row {line}: column {column} is not finite: {text!r}")
    return value


def _integer(path: Path, line: int, row: dict[str, str], column: str) -> int:
    value = _number(path, line, row, column)
    if not value.is_integer():
        raise InputError(f"{path}: row {line}: column {column} must be an integer, got {row[column]!r}")
    return int(value)


@dataclass(frozen=True)
class Reference:
    """Reference points from ``reference.csv``: ids ``0..n-1`` and positions, shape (n, 3)."""

    point_ids: NDArray[np.int64]
    points_mm: FloatArray


def read_reference(path: str | Path) -> Reference:
    """Read ``reference.csv``; points must be ids 0..n-1 (any order), n >= 3, not collinear."""
    path, _, rows = _open_table(path, REFERENCE_COLUMNS)
    if not rows:
        raise InputError(f"{path}: no reference points (the table has only a header)")
    by_id: dict[int, tuple[float, float, float]] = {}
    for line, row in rows:
        pid = _integer(path, line, row, "point")
        if pid in by_id:
            raise InputError(f"{path}: row {line}: duplicate point {pid}")
        by_id[pid] = tuple(_number(path, line, row, c) for c in ("lr_mm", "ap_mm", "si_mm"))  # type: ignore[assignment]
    ids = np.array(sorted(by_id), dtype=np.int64)
    if not np.array_equal(ids, np.arange(len(ids))):
        raise InputError(f"{path}: point ids must be 0..n-1, got {ids.tolist()}")
    points = np.array([by_id[i] for i in ids.tolist()], dtype=float)
    from .problem import check_reference_points

    try:
        check_reference_points(points)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    return Reference(ids, points)


@dataclass(frozen=True)
class Detections:
    """Detections from ``detections.csv`` arranged by frame and point.

    Attributes
    ----------
    frame : ndarray of int, shape (N,)
        Frame numbers in increasing order (gaps allowed).
    time_s, gantry_deg, kv_source_deg : ndarray, shape (N,)
        Per-frame values; ``kv_source_deg`` is NaN where the table does not give it.
    pixels : ndarray, shape (N, n, 2)
        ``(col, row)`` of each point, NaN where it was not detected.
    extra : dict of str to ndarray, shape (N, n)
        Numeric extra columns per (frame, point) (for example ``correlation``), NaN where absent.
    """

    frame: NDArray[np.int64]
    time_s: FloatArray
    gantry_deg: FloatArray
    kv_source_deg: FloatArray
    pixels: FloatArray
    extra: dict[str, FloatArray]

    @property
    def mask(self) -> NDArray[np.bool_]:
        """Whether point i was detected in frame k, shape (N, n)."""
        return np.all(np.isfinite(self.pixels), axis=-1)


def read_detections(path: str | Path, n_points: int) -> Detections:
    """Read ``detections.csv`` for a reference of ``n_points`` points.

    A frame listed with every pixel field (and possibly ``point``) empty means no marker
    was found in it: it stays in the result with all points masked out.
    """
    path, header, rows = _open_table(path, ("frame", "time_s", "point", "col_px", "row_px"))
    has_gantry = "gantry_deg" in header
    has_kv = "kv_source_deg" in header
    if not (has_gantry or has_kv):
        raise InputError(f"{path}: missing column gantry_deg (or kv_source_deg)")
    if not rows:
        raise InputError(f"{path}: no detections (the table has only a header)")
    extra_names = [c for c in header if c not in DETECTIONS_COLUMNS and c not in ("kv_source_deg", "")]
    per_frame: dict[int, tuple[int, float, float, float]] = {}
    seen: dict[tuple[int, int], int] = {}
    entries: list[tuple[int, int, float, float, dict[str, float]]] = []
    for line, row in rows:
        frame = _integer(path, line, row, "frame")
        time_s = _number(path, line, row, "time_s")
        gantry = _number(path, line, row, "gantry_deg", allow_empty=has_kv) if has_gantry else math.nan
        kv = _number(path, line, row, "kv_source_deg", allow_empty=has_gantry) if has_kv else math.nan
        if math.isnan(gantry) and math.isnan(kv):
            raise InputError(f"{path}: row {line}: gantry_deg and kv_source_deg are both empty")
        previous = per_frame.get(frame)
        if previous is None:
            per_frame[frame] = (line, time_s, gantry, kv)
        else:
            p_line, p_time, p_gantry, _p_kv = previous
            if p_time != time_s or not (p_gantry == gantry or (math.isnan(p_gantry) and math.isnan(gantry))):
                raise InputError(f"{path}: row {line}: frame {frame} has time_s/gantry_deg different from row {p_line}")
        col_text, row_text = row.get("col_px", ""), row.get("row_px", "")
        if col_text == "" and row_text == "":
            continue  # a frame with no marker found at this point (or at all)
        point = _integer(path, line, row, "point")
        if not 0 <= point < n_points:
            raise InputError(f"{path}: row {line}: point {point} is not in reference.csv (ids 0..{n_points - 1})")
        if (frame, point) in seen:
            raise InputError(
                f"{path}: row {line}: duplicate detection of point {point} in frame {frame} "
                f"(first at row {seen[(frame, point)]})"
            )
        seen[(frame, point)] = line
        col = _number(path, line, row, "col_px")
        rowpx = _number(path, line, row, "row_px")
        extras = {}
        for name in extra_names:
            try:
                extras[name] = float(row.get(name, "") or "nan")
            except ValueError:
                continue  # non-numeric extra columns are allowed and ignored
        entries.append((frame, point, col, rowpx, extras))
    frames = np.array(sorted(per_frame), dtype=np.int64)
    times = np.array([per_frame[f][1] for f in frames.tolist()])
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        f0, f1 = frames[bad[0]], frames[bad[0] + 1]
        raise InputError(
            f"{path}: row {per_frame[int(f1)][0]}: time_s must increase with frame, "
            f"but frame {f1} has time {times[bad[0] + 1]:g} s after frame {f0} at {times[bad[0]]:g} s"
        )
    index = {int(f): k for k, f in enumerate(frames.tolist())}
    pixels = np.full((len(frames), n_points, 2), np.nan)
    extra = {name: np.full((len(frames), n_points), np.nan) for name in extra_names}
    for frame, point, col, rowpx, extras in entries:
        k = index[frame]
        pixels[k, point] = (col, rowpx)
        for name, value in extras.items():
            extra[name][k, point] = value
    extra = {name: values for name, values in extra.items() if np.isfinite(values).any()}
    return Detections(
        frame=frames,
        time_s=times,
        gantry_deg=np.array([per_frame[f][2] for f in frames.tolist()]),
        kv_source_deg=np.array([per_frame[f][3] for f in frames.tolist()]),
        pixels=pixels,
        extra=extra,
    )


@dataclass(frozen=True)
class Trajectory:
    """A trajectory table (``trajectory.csv`` or ``truth.csv``).

    ``points_mm`` has shape (N, n, 3), NaN where the table has no row.
    """

    frame: NDArray[np.int64]
    time_s: FloatArray
    gantry_deg: FloatArray
    points_mm: FloatArray


def read_trajectory(path: str | Path) -> Trajectory:
    """Read a table in trajectory format (``frame,time_s,gantry_deg,point,lr_mm,ap_mm,si_mm``)."""
    path, _, rows = _open_table(path, TRAJECTORY_COLUMNS)
    if not rows:
        raise InputError(f"{path}: no rows (the table has only a header)")
    data: dict[tuple[int, int], tuple[float, float, float]] = {}
    per_frame: dict[int, tuple[float, float]] = {}
    for line, row in rows:
        frame = _integer(path, line, row, "frame")
        point = _integer(path, line, row, "point")
        if point < 0:
            raise InputError(f"{path}: row {line}: point must be >= 0, got {point}")
        if (frame, point) in data:
            raise InputError(f"{path}: row {line}: duplicate row for frame {frame}, point {point}")
        data[(frame, point)] = tuple(_number(path, line, row, c) for c in ("lr_mm", "ap_mm", "si_mm"))  # type: ignore[assignment]
        per_frame.setdefault(frame, (_number(path, line, row, "time_s"), _number(path, line, row, "gantry_deg")))
    frames = np.array(sorted(per_frame), dtype=np.int64)
    n = max(p for _, p in data) + 1
    index = {int(f): k for k, f in enumerate(frames.tolist())}
    points = np.full((len(frames), n, 3), np.nan)
    for (frame, point), xyz in data.items():
        points[index[frame], point] = xyz
    return Trajectory(
        frame=frames,
        time_s=np.array([per_frame[f][0] for f in frames.tolist()]),
        gantry_deg=np.array([per_frame[f][1] for f in frames.tolist()]),
        points_mm=points,
    )


def trajectory_rows(
    frame: NDArray[np.int64], time_s: FloatArray, gantry_deg: FloatArray, points_mm: FloatArray
) -> Iterator[tuple[Any, ...]]:
    """Rows of a trajectory table, frame-major then point."""
    for k in range(points_mm.shape[0]):
        for i in range(points_mm.shape[1]):
            yield (int(frame[k]), time_s[k], gantry_deg[k], i, *points_mm[k, i])


def write_trajectory(
    path: str | Path,
    frame: NDArray[np.int64],
    time_s: FloatArray,
    gantry_deg: FloatArray,
    points_mm: FloatArray,
) -> None:
    """Write a trajectory-format table atomically."""
    write_csv(path, TRAJECTORY_COLUMNS, trajectory_rows(frame, time_s, gantry_deg, points_mm))
