"""Contract files in and out (docs: coordinates, "Files").

Readers validate as they go and raise :class:`~pm3opt.errors.InputError` naming the file,
the row (1-based line number in the file, header = line 1) and the field. The table
parsers (:func:`read_table`, :func:`parse_number`, :func:`parse_integer`) are public so
that every reader of the package (KIM logs, frames.csv, geometry) shares them.

Writing follows two rules (see the docs page "What pm3opt refuses, and why"):

- one file (:func:`atomic_writer`, :func:`write_csv`, :func:`write_json`) is written to a
  temporary file beside the target and renamed onto it, so it is always the old or the
  new complete file;
- a result set (the files of one command, :class:`ResultFolder`) is written into a
  temporary sibling folder which then takes the place of the output folder in one atomic
  rename (Linux ``renameat2(RENAME_EXCHANGE)``); entries of the old folder that the command
  does not own are carried over as hard links. The output folder is therefore always the
  old complete result or the new complete result. Temporaries left by a killed run are
  removed by the next run writing there.

Written files and folders honour the umask (``0666 & ~umask`` and ``0777 & ~umask``).
"""

from __future__ import annotations

import csv
import ctypes
import errno
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError
from .validate import check_reference_points

__all__ = [
    "Detections",
    "Reference",
    "ResultFolder",
    "Table",
    "Trajectory",
    "atomic_writer",
    "parse_integer",
    "parse_number",
    "read_detections",
    "read_reference",
    "read_table",
    "read_text",
    "read_trajectory",
    "write_csv",
    "write_json",
    "write_reference",
    "write_result",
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

#: The files ``reconstruct`` writes (its result set).
RECONSTRUCTION_FILES = ("trajectory.csv", "poses.csv", "summary.json")

_TEMP_TAG = ".pm3opt-"

#: Largest magnitude of any number read from a file (mm, degrees, seconds, pixels): far beyond
#: any physical value here (1e12 mm is 1000 km), far below where squares overflow float64.
MAX_MAGNITUDE = 1e12

#: Largest integer (frame, point) a table may hold: every integer up to 2^53 is exact in float64.
MAX_INTEGER = 2**53


# ---------------------------------------------------------------------------- permissions, temporaries
def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Mode of a new output file: ``0o666`` less the process umask."""
    return 0o666 & ~_umask()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale(folder: Path, name: str) -> None:
    """Remove temporaries of ``name`` in ``folder`` left by runs that no longer exist."""
    pattern = re.compile(re.escape(f".{name}{_TEMP_TAG}") + r"(\d+)-")
    try:
        entries = list(folder.iterdir())
    except OSError:
        return
    for entry in entries:
        match = pattern.match(entry.name)
        if match is None or _alive(int(match.group(1))):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)


def _temp_prefix(name: str) -> str:
    return f".{name}{_TEMP_TAG}{os.getpid()}-"


def cannot_write(path: Path, exc: OSError) -> InputError:
    """The one-line error for a failed write."""
    return InputError(f"{path}: cannot write ({exc.strerror or type(exc).__name__})")


# ---------------------------------------------------------------------------- writing one file
@contextmanager
def atomic_writer(path: str | Path, newline: str | None = None) -> Iterator[IO[str]]:
    """Open a temporary text file beside ``path``; rename it onto ``path`` on success.

    Any operating-system error (no space, read-only or virtual file system, a folder in the
    way) becomes an :class:`InputError` naming ``path``; the temporary is removed.
    """
    path = Path(path)
    tmp: str | None = None
    try:
        if path.is_dir():
            raise InputError(f"{path}: is a folder, expected a file to write")
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale(path.parent, path.name)
        fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path.name), suffix=".tmp", dir=path.parent)
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, "w", encoding="utf-8", newline=newline) as handle:
            yield handle
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise cannot_write(path, exc) from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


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


def json_ready(obj: Any) -> Any:
    """``obj`` with numpy values converted and non-finite numbers as None (JSON has no inf or NaN)."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (str, int, float)):
        return obj
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def write_json(path: str | Path, data: Any) -> None:
    """Write JSON atomically, converting numpy scalars and arrays; inf and NaN are written as null."""
    text = json.dumps(json_ready(data), indent=2, allow_nan=False) + "\n"
    with atomic_writer(path) as handle:
        handle.write(text)


# ---------------------------------------------------------------------------- writing a result set
#: Most entries of an output folder, besides the result set, that a new result carries over
#: (as hard links): beyond it the folder is not a result folder (a home folder, say).
MAX_CARRIED = 10_000

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2``); False where the system cannot."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EPERM):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _link_tree(source: Path, target: Path) -> None:
    """Recreate ``source`` at ``target`` with hard links (copies where links fail)."""
    if source.is_symlink():
        os.symlink(os.readlink(source), target)
    elif source.is_dir():
        target.mkdir()
        shutil.copymode(source, target)
        for entry in source.iterdir():
            _link_tree(entry, target / entry.name)
    else:
        try:
            os.link(source, target)
        except OSError:
            shutil.copy2(source, target)


def _recover(out: Path) -> None:
    """Put back an old result set that a run killed between two renames left aside."""
    if out.exists():
        return
    pattern = re.compile(re.escape(f".{out.name}{_TEMP_TAG}") + r"(\d+)-old$")
    for entry in out.parent.iterdir():
        match = pattern.match(entry.name)
        if match and not _alive(int(match.group(1))):
            os.rename(entry, out)
            return


class ResultFolder:
    """An output folder written as one set: old complete or new complete, never a mix.

    Parameters
    ----------
    out : path
        The output folder (created with its parents if missing).
    files, folders : sequence of str
        Names of the entries the command writes. They replace entries of the same name in
        the old folder; every other entry of the old folder is kept (carried over as hard
        links). A folder where one of ``files`` goes (or a file where one of ``folders``
        goes) is refused at construction, before any work.

    Notes
    -----
    Write the set inside ``with folder.writing() as tmp:``, into ``tmp``; on success the
    temporary folder takes the place of ``out`` atomically, on error it is removed.
    """

    def __init__(self, out: str | Path, files: Sequence[str], folders: Sequence[str] = ()) -> None:
        self.out = Path(out)
        self.files, self.folders = tuple(files), tuple(folders)
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"{self.out}: exists and is not a folder")
        for parent in self.out.absolute().parents:
            if parent.exists():
                if not parent.is_dir():
                    raise InputError(f"{self.out}: cannot be made, {parent} is a file")
                break
        for name in self.files:
            if (self.out / name).is_dir():
                raise InputError(f"{self.out / name}: is a folder where pm3opt writes its {name} file; move it away")
        for name in self.folders:
            if (self.out / name).exists() and not (self.out / name).is_dir():
                raise InputError(f"{self.out / name}: is a file where pm3opt writes its {name} folder; move it away")
        if self.out.is_dir():
            self._check_dedicated()

    def _check_dedicated(self) -> None:
        """The folder is replaced as a whole: it may not be a file-system root, a mount point,
        the current folder (or hold it), nor hold more than :data:`MAX_CARRIED` other entries."""
        resolved = self.out.resolve()
        if os.path.ismount(resolved) or Path.cwd().resolve().is_relative_to(resolved):
            raise InputError(
                f"{self.out}: is a mount point or the current folder (or holds it); "
                "give a folder of its own for the result"
            )
        owned = set(self.files) | set(self.folders)
        count = 0
        for root, dirs, names in os.walk(resolved):
            if Path(root) == resolved:
                dirs[:] = [d for d in dirs if d not in owned]
                names = [n for n in names if n not in owned]
            count += len(dirs) + len(names)
            if count > MAX_CARRIED:
                raise InputError(
                    f"{self.out}: holds more than {MAX_CARRIED} entries besides the result; give a folder of its own"
                )

    @contextmanager
    def writing(self) -> Iterator[Path]:
        """A temporary sibling folder to write the set into; put in place on success."""
        out = self.out.resolve() if self.out.is_symlink() else self.out.absolute()
        tmp: Path | None = None
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            _recover(out)
            _remove_stale(out.parent, out.name)
            tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(out.name), dir=out.parent))
            os.chmod(tmp, out.stat().st_mode & 0o7777 if out.is_dir() else 0o777 & ~_umask())
            yield tmp
            self._carry_over(out, tmp)
            self._put_in_place(out, tmp)
        except OSError as exc:
            raise cannot_write(self.out, exc) from None
        finally:
            if tmp is not None and tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    def _carry_over(self, out: Path, tmp: Path) -> None:
        if not out.is_dir():
            return
        owned = set(self.files) | set(self.folders)
        for entry in out.iterdir():
            if entry.name not in owned and not (tmp / entry.name).exists() and _TEMP_TAG not in entry.name:
                _link_tree(entry, tmp / entry.name)

    @staticmethod
    def _put_in_place(out: Path, tmp: Path) -> None:
        if not out.exists():
            os.rename(tmp, out)
        elif not _exchange(tmp, out):  # two renames: a kill between them leaves out missing, the old set at old
            old = out.parent / f"{_temp_prefix(out.name)}old"
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        # after the exchange, tmp holds the old set; the caller removes it


# ---------------------------------------------------------------------------- reading
def read_text(path: str | Path, what: str) -> str:
    """The text of a UTF-8 file (a byte-order mark is dropped), or an InputError naming it."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"{path}: file not found ({what})") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected {what}") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a UTF-8 text file (byte {exc.start}; expected {what})") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None


@dataclass(frozen=True)
class Table:
    """A CSV table as read by :func:`read_table`.

    Attributes
    ----------
    path : Path
    header : list of str
        Column names, stripped.
    rows : list of (int, dict)
        ``(line number, {column: stripped text})`` of each non-blank data row.
    """

    path: Path
    header: list[str]
    rows: list[tuple[int, dict[str, str]]]


def read_table(path: str | Path, required: Sequence[str], *, strict_fields: bool = False) -> Table:
    """Read a CSV table with a header row holding at least the ``required`` columns.

    With ``strict_fields`` a data row with more or fewer fields than the header is an error
    (otherwise a short row reads its missing fields as empty, and extra fields are refused).
    """
    path = Path(path)
    text = read_text(path, "a CSV table")
    reader = csv.reader(text.splitlines())
    header = [h.strip() for h in next(reader, [])]
    if not any(header):
        raise InputError(f"{path}: empty file, expected a header row with {', '.join(required)}")
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}")
    rows = []
    for line_no, cells in enumerate(reader, start=2):
        if all(c.strip() == "" for c in cells):
            continue
        extra = [c for c in cells[len(header) :] if c.strip() != ""]
        if extra or (strict_fields and len(cells) != len(header)):
            raise InputError(f"{path}: row {line_no}: {len(cells)} fields, the header has {len(header)}")
        values = {name: (cells[j].strip() if j < len(cells) else "") for j, name in enumerate(header)}
        rows.append((line_no, values))
    return Table(path, header, rows)


def parse_number(path: Path, line: int, row: dict[str, str], column: str, *, allow_empty: bool = False) -> float:
    """The finite number in ``row[column]`` (NaN for an empty field when allowed)."""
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
    if abs(value) > MAX_MAGNITUDE:
        raise InputError(f"{path}: row {line}: column {column} is out of range (|x| <= {MAX_MAGNITUDE:g}): {text!r}")
    return value


def parse_integer(path: Path, line: int, row: dict[str, str], column: str) -> int:
    """The integer in ``row[column]`` (``3`` or ``3.0``, not ``3.5``)."""
    value = parse_number(path, line, row, column)
    if not value.is_integer():
        raise InputError(f"{path}: row {line}: column {column} must be an integer, got {row[column]!r}")
    if abs(value) > MAX_INTEGER:  # (not reached while MAX_MAGNITUDE < 2^53; kept for the rule)
        raise InputError(f"{path}: row {line}: column {column} is out of range (|n| <= 2^53), got {row[column]!r}")
    return int(value)


@dataclass(frozen=True)
class Reference:
    """Reference points from ``reference.csv``: ids ``0..n-1`` and positions, shape (n, 3)."""

    point_ids: NDArray[np.int64]
    points_mm: FloatArray


def read_reference(path: str | Path) -> Reference:
    """Read ``reference.csv``; points must be ids 0..n-1 (any order), n >= 3, not collinear."""
    table = read_table(path, REFERENCE_COLUMNS)
    path, rows = table.path, table.rows
    if not rows:
        raise InputError(f"{path}: no reference points (the table has only a header)")
    by_id: dict[int, tuple[float, float, float]] = {}
    for line, row in rows:
        pid = parse_integer(path, line, row, "point")
        if pid in by_id:
            raise InputError(f"{path}: row {line}: duplicate point {pid}")
        by_id[pid] = tuple(parse_number(path, line, row, c) for c in ("lr_mm", "ap_mm", "si_mm"))  # type: ignore[assignment]
    ids = np.array(sorted(by_id), dtype=np.int64)
    if not np.array_equal(ids, np.arange(len(ids))):
        raise InputError(f"{path}: point ids must be 0..n-1, got {ids.tolist()}")
    points = np.array([by_id[i] for i in ids.tolist()], dtype=float)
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


def _frame_fields(table: Table, line: int, row: dict[str, str]) -> tuple[int, float, float, float]:
    """``(frame, time_s, gantry_deg, kv_source_deg)`` of a detections row (NaN where not given)."""
    has_gantry, has_kv = "gantry_deg" in table.header, "kv_source_deg" in table.header
    path = table.path
    frame = parse_integer(path, line, row, "frame")
    time_s = parse_number(path, line, row, "time_s")
    gantry = parse_number(path, line, row, "gantry_deg", allow_empty=has_kv) if has_gantry else math.nan
    kv = parse_number(path, line, row, "kv_source_deg", allow_empty=has_gantry) if has_kv else math.nan
    if math.isnan(gantry) and math.isnan(kv):
        raise InputError(f"{path}: row {line}: gantry_deg and kv_source_deg are both empty")
    return frame, time_s, gantry, kv


def _same_frame(
    path: Path, line: int, frame: int, fields: tuple[float, float], previous: tuple[int, float, float]
) -> None:
    p_line, p_time, p_gantry = previous
    time_s, gantry = fields
    if p_time != time_s or not (p_gantry == gantry or (math.isnan(p_gantry) and math.isnan(gantry))):
        raise InputError(f"{path}: row {line}: frame {frame} has time_s/gantry_deg different from row {p_line}")


def _extras(row: dict[str, str], names: Sequence[str]) -> dict[str, float]:
    """Numeric extra columns of a row (non-numeric text is allowed and ignored)."""
    extras = {}
    for name in names:
        try:
            extras[name] = float(row.get(name, "") or "nan")
        except ValueError:
            continue
    return extras


def _check_frame_times(path: Path, frames: NDArray[np.int64], times: FloatArray, lines: dict[int, int]) -> None:
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        f0, f1 = frames[bad[0]], frames[bad[0] + 1]
        raise InputError(
            f"{path}: row {lines[int(f1)]}: time_s must increase with frame, "
            f"but frame {f1} has time {times[bad[0] + 1]:g} s after frame {f0} at {times[bad[0]]:g} s"
        )


def read_detections(path: str | Path, n_points: int) -> Detections:
    """Read ``detections.csv`` for a reference of ``n_points`` points.

    A frame listed with every pixel field (and possibly ``point``) empty means no marker
    was found in it: it stays in the result with all points masked out.
    """
    table = read_table(path, ("frame", "time_s", "point", "col_px", "row_px"))
    path = table.path
    if not ("gantry_deg" in table.header or "kv_source_deg" in table.header):
        raise InputError(f"{path}: missing column gantry_deg (or kv_source_deg)")
    if not table.rows:
        raise InputError(f"{path}: no detections (the table has only a header)")
    extra_names = [c for c in table.header if c not in DETECTIONS_COLUMNS and c not in ("kv_source_deg", "")]
    per_frame: dict[int, tuple[int, float, float, float]] = {}
    seen: dict[tuple[int, int], int] = {}
    entries: list[tuple[int, int, float, float, dict[str, float]]] = []
    for line, row in table.rows:
        frame, time_s, gantry, kv = _frame_fields(table, line, row)
        if frame in per_frame:
            _same_frame(path, line, frame, (time_s, gantry), per_frame[frame][:3])
        per_frame.setdefault(frame, (line, time_s, gantry, kv))
        if row.get("col_px", "") == "" and row.get("row_px", "") == "":
            continue  # a frame with no marker found at this point (or at all)
        point = parse_integer(path, line, row, "point")
        if not 0 <= point < n_points:
            raise InputError(f"{path}: row {line}: point {point} is not in reference.csv (ids 0..{n_points - 1})")
        if (frame, point) in seen:
            raise InputError(
                f"{path}: row {line}: duplicate detection of point {point} in frame {frame} "
                f"(first at row {seen[(frame, point)]})"
            )
        seen[(frame, point)] = line
        col, rowpx = parse_number(path, line, row, "col_px"), parse_number(path, line, row, "row_px")
        entries.append((frame, point, col, rowpx, _extras(row, extra_names)))
    frames = np.array(sorted(per_frame), dtype=np.int64)
    times = np.array([per_frame[f][1] for f in frames.tolist()])
    _check_frame_times(path, frames, times, {f: v[0] for f, v in per_frame.items()})
    index = {int(f): k for k, f in enumerate(frames.tolist())}
    pixels = np.full((len(frames), n_points, 2), np.nan)
    extra = {name: np.full((len(frames), n_points), np.nan) for name in extra_names}
    for frame, point, col, rowpx, extras in entries:
        pixels[index[frame], point] = (col, rowpx)
        for name, value in extras.items():
            extra[name][index[frame], point] = value
    return Detections(
        frame=frames,
        time_s=times,
        gantry_deg=np.array([per_frame[f][2] for f in frames.tolist()]),
        kv_source_deg=np.array([per_frame[f][3] for f in frames.tolist()]),
        pixels=pixels,
        extra={name: values for name, values in extra.items() if np.isfinite(values).any()},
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
    table = read_table(path, TRAJECTORY_COLUMNS)
    path, rows = table.path, table.rows
    if not rows:
        raise InputError(f"{path}: no rows (the table has only a header)")
    data: dict[tuple[int, int], tuple[float, float, float]] = {}
    per_frame: dict[int, tuple[float, float]] = {}
    for line, row in rows:
        frame = parse_integer(path, line, row, "frame")
        point = parse_integer(path, line, row, "point")
        if point < 0:
            raise InputError(f"{path}: row {line}: point must be >= 0, got {point}")
        if (frame, point) in data:
            raise InputError(f"{path}: row {line}: duplicate row for frame {frame}, point {point}")
        data[(frame, point)] = tuple(parse_number(path, line, row, c) for c in ("lr_mm", "ap_mm", "si_mm"))  # type: ignore[assignment]
        per_frame.setdefault(
            frame, (parse_number(path, line, row, "time_s"), parse_number(path, line, row, "gantry_deg"))
        )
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


def write_result(
    out_dir: str | Path,
    result: Any,
    problem: Any,
    extra_summary: dict[str, Any] | None = None,
    pose_sd: FloatArray | None = None,
) -> None:
    """Write a :class:`~pm3opt.result.Result` as ``trajectory.csv``, ``poses.csv``, ``summary.json``.

    Parameters
    ----------
    out_dir : str or Path
        Folder to write into (created if missing); wrap in :class:`ResultFolder` to write
        the three files as one set.
    result : Result
    problem : Problem
        The problem the result solves (frames, times, angles and weights for the files).
    extra_summary : dict, optional
        More entries for ``summary.json`` (for example the weights reading).
    pose_sd : ndarray, shape (N, 6), optional
        Per-frame standard deviations, written as the contract's optional ``poses.csv``
        columns ``t_lr_sd_mm, ..., rot_si_sd_deg`` (:data:`POSE_SD_COLUMNS`).
    """
    out = Path(out_dir)
    write_trajectory(out / "trajectory.csv", problem.frame, problem.time_s, problem.gantry_deg, result.points_mm)
    angles, quats = result.angles_deg, result.quaternions
    sd = np.zeros((problem.n_frames, 0)) if pose_sd is None else np.asarray(pose_sd, dtype=float)
    rows = (
        (int(problem.frame[k]), problem.time_s[k], problem.gantry_deg[k], *result.translations_mm[k], *angles[k],
         *quats[k], *sd[k])
        for k in range(problem.n_frames)
    )  # fmt: skip
    columns = POSES_COLUMNS if pose_sd is None else (*POSES_COLUMNS, *POSE_SD_COLUMNS)
    write_csv(out / "poses.csv", columns, rows)
    summary = result.summary()
    summary.update(
        {
            "temporal_weight": problem.temporal_weight,
            "rigid_weight": problem.rigid_weight,
            "frames": problem.n_frames,
            "points": problem.n_points,
            "detections": int(problem.mask.sum()),
            "frames_without_detection": problem.frames_without_detection,
            "first_frame": int(problem.frame[0]),
            "last_frame": int(problem.frame[-1]),
        }
    )
    summary.update(extra_summary or {})
    write_json(out / "summary.json", summary)
