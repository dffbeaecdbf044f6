"""Fuzzing every command with broken and extreme inputs (hypothesis).

Each example starts from valid files (a small simulated arc, the shipped KIM log, a folder
of small TIFF projections), breaks one or more of them (a field replaced by a hostile
value, a line dropped, duplicated or cut, a field added or removed, bytes that are not
UTF-8, a hostile option value) and runs the command in-process. The promise checked:

- exit 0 and every output complete, or
- a non-zero exit with one line ``pm3opt CMD: error: ...`` naming a file, row or field (or
  an option), no traceback, no "internal error", and the output folder as it was before
  (a previous result left intact, nothing new written).

The default run tries a few examples per command (``FAST``); ``pytest -m slow`` runs the
full count (``FULL``). Found while building it: see the docs page "What pm3opt refuses,
and why".
"""

from __future__ import annotations

import json
import re
import shutil
import sys
import tempfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pm3opt.cli import main

KIM = Path(__file__).parents[1] / "pm3opt" / "data" / "kim"
LOG = KIM / "raw" / "Static_vert-3_Long-4_lat-5" / "MarkerLocationsGA_CouchShift_0.txt"
COORDS = KIM / "raw" / "co-ords.txt"

FAST, FULL = 6, 150
COMMON = {
    "deadline": None,
    "database": None,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.function_scoped_fixture],  # capfd is read per example
}

HOSTILE_NUMBERS = [
    "", " ", "nan", "NaN", "inf", "-inf", "1e400", "-1e400", "1e-320", "-0", "0", "-1", "1e308",
    "999999999999999999999", "abc", "1,5", "0x10", "1_0", "١", "\x00", '"', "é", "3.5", "-2.5",
]  # fmt: skip
HOSTILE_TOML = ["true", "false", '"x"', '"1000"', "nan", "inf", "-inf", "-1", "0", "1e308", "[1, 2]", "{a = 1}",
                "1024.5", "-0.0", '""', "2e-320"]  # fmt: skip


# ---------------------------------------------------------------------------- mutations of text files
def _set_field(draw: st.DrawFn, lines: list[str], k: int, cells: list[str], j: int) -> list[str]:
    cells[j] = draw(st.sampled_from(HOSTILE_NUMBERS))
    return [*lines[:k], ",".join(cells), *lines[k + 1 :]]


def _add_field(draw: st.DrawFn, lines: list[str], k: int, cells: list[str], j: int) -> list[str]:
    return [*lines[:k], ",".join([*cells[:j], draw(st.sampled_from(HOSTILE_NUMBERS[:6])), *cells[j:]]), *lines[k + 1 :]]


def _rename_column(draw: st.DrawFn, lines: list[str], k: int, cells: list[str], j: int) -> list[str]:
    header = lines[0].split(",")
    header[draw(st.integers(0, len(header) - 1))] = draw(st.sampled_from(["", "x", "frame", "point"]))
    return [",".join(header), *lines[1:]]


def _swap_rows(draw: st.DrawFn, lines: list[str], k: int, cells: list[str], j: int) -> list[str]:
    i = draw(st.integers(0, len(lines) - 1))
    lines = list(lines)
    lines[i], lines[k] = lines[k], lines[i]
    return lines


#: Mutations of a CSV table: (draw, lines, row index k, its cells, a cell index j) -> lines.
CSV_MUTATIONS: dict[str, Callable[..., list[str]]] = {
    "field": _set_field,
    "add": _add_field,
    "header": _rename_column,
    "swap": _swap_rows,
    "drop": lambda draw, lines, k, cells, j: lines[:k] + lines[k + 1 :],
    "dup": lambda draw, lines, k, cells, j: [*lines[: k + 1], *lines[k:]],
    "cut": lambda draw, lines, k, cells, j: [*lines[:k], lines[k][: draw(st.integers(0, len(lines[k])))]],
    "remove": lambda draw, lines, k, cells, j: [*lines[:k], ",".join(cells[:j] + cells[j + 1 :]), *lines[k + 1 :]],
    "blank": lambda draw, lines, k, cells, j: [*lines[:k], "", *lines[k:]],
    "empty": lambda draw, lines, k, cells, j: lines[: draw(st.integers(0, 1))],
}
CSV_KINDS = ["field", "field", "field", *CSV_MUTATIONS]


@st.composite
def broken_csv(draw: st.DrawFn, text: str) -> bytes:
    """``text`` (a CSV table) with one to three mutations; sometimes bytes that are not UTF-8."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        if not lines:
            break
        k = draw(st.integers(0, len(lines) - 1))
        cells = lines[k].split(",")
        lines = CSV_MUTATIONS[draw(st.sampled_from(CSV_KINDS))](
            draw, lines, k, cells, draw(st.integers(0, len(cells) - 1))
        )
    data = ("\n".join(lines) + "\n").encode()
    if draw(st.integers(0, 9)) == 0:
        data = data[:10] + b"\xff\xfe" + data[10:]  # not UTF-8
    return data


@st.composite
def broken_toml(draw: st.DrawFn, text: str) -> bytes:
    """A geometry.toml with a key dropped, a value replaced, a key misspelled or added, or bad TOML."""
    lines = [line for line in text.splitlines() if "=" in line]
    for _ in range(draw(st.integers(1, 2))):
        k = draw(st.integers(0, len(lines) - 1))
        key, _, _ = lines[k].partition("=")
        kind = draw(st.sampled_from(["value", "value", "drop", "misspell", "unknown", "duplicate", "syntax"]))
        if kind == "value":
            lines[k] = f"{key.strip()} = {draw(st.sampled_from(HOSTILE_TOML))}"
        elif kind == "drop":
            del lines[k]
        elif kind == "misspell":
            lines[k] = lines[k].replace("_", "", 1)
        elif kind == "unknown":
            lines.append("pixel_size = 0.4")
        elif kind == "duplicate":
            lines.append(lines[k])
        else:
            lines[k] = lines[k].replace("=", "", 1)
    data = ("\n".join(lines) + "\n").encode()
    if draw(st.integers(0, 9)) == 0:
        data += b"# \xe9\n"
    return data


# ---------------------------------------------------------------------------- the promise
#: An error line names a file (a path), an option (--name) or a field (snake_case or a quoted name).
NAMES_SOMETHING = re.compile(r"/|--[a-z]|\b[a-z0-9]+_[a-z0-9_]+\b|'[^']*'|error: [a-z]+ must ")


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


#: Exit statuses seen, per command (printed at the end of the module with ``pytest -s``).
OUTCOMES: Counter[tuple[str, int]] = Counter()


@pytest.fixture(scope="module", autouse=True)
def _report_outcomes():
    yield
    for (command, code), count in sorted(OUTCOMES.items()):
        sys.__stderr__.write(f"fuzz {command}: exit {code} x {count}\n")


def run_and_check(capfd, args: list[str], out: Path, outputs: tuple[str, ...], scratch: Path) -> int:
    """Run ``pm3opt ARGS``; check the promise; return the exit status."""
    before = snapshot(out) if out.is_dir() else None
    capfd.readouterr()
    try:
        code = main(args)
    except SystemExit as exc:  # a usage error of argparse
        code = int(exc.code or 0)
    _, err = capfd.readouterr()
    OUTCOMES[(args[0], code)] += 1
    assert "Traceback" not in err and "internal error" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    if code == 0:
        for name in outputs:
            path = out / name
            assert path.is_file() and path.stat().st_size > 0, f"{path} missing after exit 0"
            if name.endswith(".json"):
                json.loads(path.read_text())
        return code
    assert code in (1, 2), (code, err)
    if code == 2:
        assert len(lines) == 1 and lines[0].startswith(f"pm3opt {args[0]}: error: "), err
        assert NAMES_SOMETHING.search(lines[0]), f"names no file, row, field or option: {lines[0]}"
        after = snapshot(out) if out.is_dir() else None
        assert after == before, f"{out} changed by a failed run"
        assert not [p for p in scratch.rglob("*") if ".pm3opt-" in p.name], "temporaries left"
    return code


@pytest.fixture(scope="module")
def arc(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("arc")
    assert main(["simulate", "--scenario", "TRM", "--frames", "12", "--noise-mm", "0.2", "--out", str(folder)]) == 0
    assert main(["reconstruct", "--geometry", str(folder / "geometry.toml"), "--reference",
                 str(folder / "reference.csv"), "--detections", str(folder / "detections.csv"), "--out",
                 str(folder / "rec")]) == 0  # fmt: skip
    return folder


def copy_arc(arc: Path, scratch: Path) -> Path:
    folder = scratch / "in"
    shutil.copytree(arc, folder)
    return folder


INPUTS = ("geometry.toml", "reference.csv", "detections.csv")


@st.composite
def broken_inputs(draw: st.DrawFn, arc: Path) -> dict[str, bytes]:
    """Replacement bytes for one to three of the contract files (possibly none: a valid run)."""
    if draw(st.integers(0, 4)) == 0:
        return {}  # valid files: the run must succeed with complete outputs
    chosen = draw(st.sets(st.sampled_from([*INPUTS, "truth.csv"]), max_size=2))
    out = {}
    for name in chosen:
        text = (arc / name).read_text()
        out[name] = draw(broken_toml(text)) if name.endswith(".toml") else draw(broken_csv(text))
    return out


def with_files(arc: Path, scratch: Path, replaced: dict[str, bytes]) -> Path:
    folder = copy_arc(arc, scratch)
    for name, data in replaced.items():
        (folder / name).write_bytes(data)
    return folder


def contract_args(folder: Path) -> list[str]:
    return ["--geometry", str(folder / "geometry.toml"), "--reference", str(folder / "reference.csv"),
            "--detections", str(folder / "detections.csv")]  # fmt: skip


WEIGHTS = st.one_of(st.just([]), st.tuples(st.sampled_from(["--temporal-weight", "--rigid-weight", "--tol"]),
                                           st.sampled_from([*HOSTILE_NUMBERS, "1", "1e-6", "0.1", "0.5", "2", "10"]))
                    .map(list))  # fmt: skip


def fuzz(examples: int) -> Callable[..., object]:
    """Hypothesis settings: the default run's few examples are derandomised (the same every
    run, so CI does not change its verdict by chance); the slow run draws new ones each time."""
    return settings(max_examples=examples, derandomize=examples == FAST, **COMMON)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- the commands
#: Output places: a folder with a previous result, a new folder named with spaces and
#: non-ASCII, a file, a path under a file, a folder where summary.json goes, a folder in /proc.
OUT_KINDS = ["previous", "previous", "previous", "unicode", "file", "under-file", "summary-dir", "procfs"]


def _out_place(folder: Path, kind: str) -> Path:
    if kind == "unicode":
        return folder / "résultat à 2"
    if kind in ("file", "under-file"):
        (folder / "plain").write_text("x")
        return folder / "plain" if kind == "file" else folder / "plain" / "rec"
    if kind == "summary-dir":
        (folder / "rec2" / "summary.json").mkdir(parents=True)
        return folder / "rec2"
    if kind == "procfs":
        return Path("/proc/pm3opt-fuzz/rec")
    return folder / "rec"  # holds a previous result


def _reconstruct(capfd, arc: Path, replaced: dict[str, bytes], extra: list[str], kind: str = "previous") -> None:
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        folder = with_files(arc, scratch, replaced)
        out = _out_place(folder, kind)
        run_and_check(capfd, ["reconstruct", *contract_args(folder), "--out", str(out), *extra], out,
                      ("trajectory.csv", "poses.csv", "summary.json"), scratch)  # fmt: skip


def _evaluate(capfd, arc: Path, replaced: dict[str, bytes], extra: list[str]) -> None:
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        folder = with_files(arc, scratch, replaced)
        trajectory = folder / "rec" / "trajectory.csv"
        args = ["evaluate", "--truth", str(folder / "truth.csv"), "--trajectory", str(trajectory),
                "--reference", str(folder / "reference.csv"), "--out", str(scratch / "out" / "m.json")]  # fmt: skip
        run_and_check(capfd, args, scratch / "out", ("m.json",), scratch)


def _compare(capfd, arc: Path, replaced: dict[str, bytes], extra: list[str]) -> None:
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        folder = with_files(arc, scratch, replaced)
        run_and_check(capfd, ["compare", *contract_args(folder), "--formulations", "alternation,fast", "--out",
                              str(scratch / "out"), *extra], scratch / "out", ("compare.csv", "compare.json"),
                      scratch)  # fmt: skip


def _certify(capfd, arc: Path, replaced: dict[str, bytes], extra: list[str]) -> None:
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        folder = with_files(arc, scratch, replaced)
        if "truth.csv" in replaced:  # use the broken table as the reconstruction's poses instead
            (folder / "rec" / "poses.csv").write_bytes(replaced["truth.csv"])
        run_and_check(capfd, ["certify", *contract_args(folder), "--reconstruction", str(folder / "rec"),
                              "--json", str(scratch / "out" / "c.json"), *extra], scratch / "out", ("c.json",),
                      scratch)  # fmt: skip


#: certify's own options (its weights must be the reconstruction's, so valid runs vary these).
CERTIFY_OPTIONS = st.one_of(
    st.just([]), st.just(["--polish"]),
    st.tuples(st.just("--relative-gap"), st.sampled_from([*HOSTILE_NUMBERS, "1e-6", "1e-3", "0.1", "1e-9"])).map(list),
    st.tuples(st.just("--sdp-frames"), st.sampled_from(["0", "2", "-1", "13", "x"])).map(list),
)  # fmt: skip
EXTRA = {"certify": CERTIFY_OPTIONS}


@fuzz(FAST)
@given(data=st.data(), kind=st.sampled_from(OUT_KINDS))
def test_fuzz_reconstruct_output_places(arc, capfd, data, kind):
    _reconstruct(capfd, arc, {}, data.draw(WEIGHTS), kind)


@pytest.mark.slow
@fuzz(FULL)
@given(data=st.data(), kind=st.sampled_from(OUT_KINDS))
def test_fuzz_reconstruct_output_places_full(arc, capfd, data, kind):
    _reconstruct(capfd, arc, data.draw(broken_inputs(arc)), data.draw(WEIGHTS), kind)


def _reconstruct_statistical(capfd, arc: Path, replaced: dict[str, bytes], extra: list[str]) -> None:
    """The statistical model (its weights are estimated: weight options must be refused in one line)."""
    _reconstruct(capfd, arc, replaced, ["--model", "statistical", *extra])


def _bound(capfd, arc: Path, replaced: dict[str, bytes], extra: list[str]) -> None:
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        folder = with_files(arc, scratch, replaced)
        poses = ["--truth", str(folder / "truth.csv")] if "truth.csv" in replaced or not extra else []
        if not poses:
            poses = ["--detections", str(folder / "detections.csv"), "--model", "paper-temporal"]
        run_and_check(capfd, ["bound", "--geometry", str(folder / "geometry.toml"), "--reference",
                              str(folder / "reference.csv"), *poses, "--out", str(folder / "rec"), *extra],
                      folder / "rec", ("bound.csv", "bound.json", "bound.png"), scratch)  # fmt: skip


def _track(capfd, arc: Path, replaced: dict[str, bytes], extra: list[str]) -> None:
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        folder = with_files(arc, scratch, replaced)
        run_and_check(capfd, ["track", *contract_args(folder), "--out", str(scratch / "out"), *extra], scratch / "out",
                      ("trajectory_causal.csv", "poses_causal.csv", "trajectory.csv", "poses.csv", "summary.json"),
                      scratch)  # fmt: skip


#: bound's own options.
BOUND_OPTIONS = st.one_of(
    st.just([]), st.just(["--posterior"]),
    st.tuples(st.just("--noise-px"), st.sampled_from([*HOSTILE_NUMBERS, "0.3", "1"])).map(list),
)  # fmt: skip
#: track's own options.
TRACK_OPTIONS = st.one_of(
    st.just([]), st.just(["--six-dof"]),
    st.tuples(st.sampled_from(["--lag-frames", "--motion-time"]), st.sampled_from([*HOSTILE_NUMBERS, "5", "0.5"]))
    .map(list),
)  # fmt: skip
EXTRA.update({"bound": BOUND_OPTIONS, "track": TRACK_OPTIONS})

COMMANDS = {
    "reconstruct": _reconstruct, "reconstruct-statistical": _reconstruct_statistical, "evaluate": _evaluate,
    "compare": _compare, "certify": _certify, "bound": _bound, "track": _track,
}  # fmt: skip


@pytest.mark.parametrize("command", sorted(COMMANDS))
@fuzz(FAST)
@given(data=st.data())
def test_fuzz_contract_files(command, arc, capfd, data):
    replaced = data.draw(broken_inputs(arc))
    extra = data.draw(EXTRA.get(command, WEIGHTS))
    COMMANDS[command](capfd, arc, replaced, extra)


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(COMMANDS))
@fuzz(FULL)
@given(data=st.data())
def test_fuzz_contract_files_full(command, arc, capfd, data):
    replaced = data.draw(broken_inputs(arc))
    extra = data.draw(EXTRA.get(command, WEIGHTS))
    COMMANDS[command](capfd, arc, replaced, extra)


# ---------------------------------------------------------------------------- simulate, demo, reproduce: options
SIM_OPTIONS = st.lists(
    st.tuples(st.sampled_from(["--noise-mm", "--frames", "--interval-s", "--missing-fraction", "--seed"]),
              st.sampled_from([*HOSTILE_NUMBERS, "2", "5", "0.5"])),
    max_size=2,
)  # fmt: skip


def _simulate(capfd, scenario: str, options: list[tuple[str, str]]) -> None:
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        out = scratch / "sim"
        flat = [v for pair in options for v in pair]
        run_and_check(capfd, ["simulate", "--scenario", scenario, "--out", str(out), *flat], out,
                      ("geometry.toml", "reference.csv", "detections.csv", "truth.csv"), scratch)  # fmt: skip


@fuzz(FAST)
@given(scenario=st.sampled_from(["TRM", "TM", "RM-si", "nope", ""]), options=SIM_OPTIONS)
def test_fuzz_simulate(capfd, scenario, options):
    _simulate(capfd, scenario, options)


@pytest.mark.slow
@fuzz(FULL)
@given(scenario=st.sampled_from(["TRM", "TM", "RM-si", "nope", ""]), options=SIM_OPTIONS)
def test_fuzz_simulate_full(capfd, scenario, options):
    _simulate(capfd, scenario, options)


DEMO_OPTIONS = st.lists(st.tuples(st.sampled_from(["--noise-mm", "--seed", "--scenario"]),
                                  st.sampled_from(["nan", "-1", "inf", "abc", "nope", "1e400"])), min_size=1,
                        max_size=2)  # fmt: skip


@fuzz(FAST)
@given(options=DEMO_OPTIONS)
def test_fuzz_demo_bad_options(capfd, options):
    """demo's options (a valid demo run takes seconds: the default run only tries bad ones)."""
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        flat = [v for pair in options for v in pair]
        code = run_and_check(capfd, ["demo", "--no-images", "--out", str(scratch / "demo"), *flat], scratch / "demo",
                             ("metrics.json", "trajectories.png"), scratch)  # fmt: skip
        assert code == 0 or not (scratch / "demo").exists()


@fuzz(FAST)
@given(
    scheduler=st.sampled_from(["notanaddress", "tcp://", "tcp://host", "http://x:1", "tcp://a b:1", "", None]),
    junk=st.sampled_from([None, b"", b"PAR1", b"not parquet at all", b"PAR1\x00\x00PAR1"]),
    workers=st.sampled_from([None, "0", "-3", "x"]),
)
def test_fuzz_reproduce_options_and_stored_cases(capfd, scheduler, junk, workers):
    """reproduce with bad addresses and workers, and --report-only on empty or junk stored cases."""
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        out = scratch / "rep"
        if junk is not None:
            (out / "cases").mkdir(parents=True)
            (out / "cases" / "part-0.parquet").write_bytes(junk)
        args = ["reproduce", "--out", str(out), "--no-progress"]
        args += ["--scheduler", scheduler] if scheduler is not None else ["--report-only"]
        args += ["--workers", workers] if workers is not None else []
        assert run_and_check(capfd, args, out, ("report.md",), scratch) != 0


# ---------------------------------------------------------------------------- import-kim
@st.composite
def broken_kim(draw: st.DrawFn) -> tuple[bytes, bytes]:
    log = LOG.read_text(encoding="utf-8").splitlines()
    log = log[: draw(st.integers(1, 40))]
    coords = COORDS.read_text()
    which = draw(st.sampled_from(["log", "log", "coords", "both", "none"]))
    log_bytes = draw(broken_csv("\n".join(log))) if which in ("log", "both") else ("\n".join(log) + "\n").encode()
    if which in ("coords", "both"):
        rows = [line.split() for line in coords.splitlines() if line.strip()]
        kind = draw(st.sampled_from(["value", "drop", "scale", "same", "extra"]))
        if kind == "value":
            rows[draw(st.integers(0, len(rows) - 1))][draw(st.integers(0, 2))] = draw(st.sampled_from(HOSTILE_NUMBERS))
        elif kind == "drop":
            del rows[draw(st.integers(0, len(rows) - 1))]
        elif kind == "scale":
            rows = [[str(10 * float(v)) for v in r] for r in rows]
        elif kind == "same":
            rows = [rows[0]] * (len(rows) - 1) + [rows[-1]]
        else:
            rows[0] = [*rows[0], "1.0"]
        coords = "\n".join(" ".join(r) for r in rows) + "\n"
    return log_bytes, coords.encode()


def _import_kim(capfd, broken: tuple[bytes, bytes]) -> None:
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        (scratch / "log.txt").write_bytes(broken[0])
        (scratch / "coords.txt").write_bytes(broken[1])
        out = scratch / "case"
        run_and_check(capfd, ["import-kim", "--log", str(scratch / "log.txt"), "--coords", str(scratch / "coords.txt"),
                              "--out", str(out)], out, ("geometry.toml", "reference.csv", "detections.csv",
                                                        "kim_trajectory.csv", "kim_import.json"), scratch)  # fmt: skip


@fuzz(FAST)
@given(broken=broken_kim())
def test_fuzz_import_kim(capfd, broken):
    _import_kim(capfd, broken)


@pytest.mark.slow
@fuzz(FULL)
@given(broken=broken_kim())
def test_fuzz_import_kim_full(capfd, broken):
    _import_kim(capfd, broken)


# ---------------------------------------------------------------------------- detect: images and frames.csv
SMALL_TOML = (
    "sad_mm = 1000.0\nsid_mm = 1500.0\npixel_mm = 3.0\ncolumns = 128\nrows = 96\ncenter_col = 63.5\n"
    "center_row = 47.5\nkv_offset_deg = 90.0\n"
)
IMAGE_KINDS = ["good", "good", "junk", "empty", "cut", "uint8", "float-nan", "wrong-size", "rgb", "missing"]


def _write_image(path: Path, kind: str) -> None:
    import cv2

    good = np.full((96, 128), 30000, np.uint16)
    if kind == "good":
        cv2.imwrite(str(path), good)
    elif kind == "junk":
        path.write_bytes(b"II*\x00" + b"\x13" * 50)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "cut":
        cv2.imwrite(str(path), good)
        path.write_bytes(path.read_bytes()[:200])
    elif kind == "uint8":
        cv2.imwrite(str(path), good.astype(np.uint8))
    elif kind == "float-nan":
        cv2.imwrite(str(path), np.full((96, 128), np.nan, np.float32))
    elif kind == "wrong-size":
        cv2.imwrite(str(path), good[:50])
    elif kind == "rgb":
        cv2.imwrite(str(path), np.dstack([good] * 3))


@st.composite
def image_folder(draw: st.DrawFn) -> tuple[list[str], bytes, bytes]:
    kinds = draw(st.lists(st.sampled_from(IMAGE_KINDS), min_size=1, max_size=4))
    rows = ["frame,time_s,gantry_deg,file", *(f"{k},{0.5 * k},{10.0 * k},f{k}.tif" for k in range(len(kinds)))]
    frames = ("\n".join(rows) + "\n").encode()
    if draw(st.booleans()):
        frames = draw(broken_csv(frames.decode()))
    geometry = draw(broken_toml(SMALL_TOML)) if draw(st.integers(0, 3)) == 0 else SMALL_TOML.encode()
    return kinds, frames, geometry


def _detect(capfd, folder_spec: tuple[list[str], bytes, bytes], motion: str | None) -> None:
    from pm3opt.io import write_reference
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM

    kinds, frames, geometry = folder_spec
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        images = scratch / "images"
        images.mkdir()
        for k, kind in enumerate(kinds):
            _write_image(images / f"f{k}.tif", kind)
        (images / "frames.csv").write_bytes(frames)
        (scratch / "geometry.toml").write_bytes(geometry)
        write_reference(scratch / "reference.csv", TWO_MARKER_REFERENCE_MM)
        args = ["detect", "--geometry", str(scratch / "geometry.toml"), "--reference", str(scratch / "reference.csv"),
                "--images", str(images), "--out", str(scratch / "out" / "d.csv")]  # fmt: skip
        args += ["--motion-range-mm", motion] if motion is not None else []
        run_and_check(capfd, args, scratch / "out", ("d.csv",), scratch)


@fuzz(FAST)
@given(folder_spec=image_folder(), motion=st.sampled_from([None, None, "nan", "-5", "0", "inf", "1e-9"]))
def test_fuzz_detect(capfd, folder_spec, motion):
    _detect(capfd, folder_spec, motion)


@pytest.mark.slow
@fuzz(FULL)
@given(folder_spec=image_folder(), motion=st.sampled_from([None, None, "nan", "-5", "0", "inf", "1e-9"]))
def test_fuzz_detect_full(capfd, folder_spec, motion):
    _detect(capfd, folder_spec, motion)


# ---------------------------------------------------------------------------- detect: DICOM folders
DICOM_CHANGES = [
    ("good", None), ("good", None), ("GantryAngle", "NaN"), ("GantryAngle", "inf"), ("GantryAngle", "abc"),
    ("GantryAngle", "1e7"), ("GantryAngle", None), ("InstanceNumber", None), ("InstanceNumber", "1"),
    ("AcquisitionTime", "xx"), ("AcquisitionTime", "000000"), ("AcquisitionDateTime", None),
    ("ImagePlanePixelSpacing", None), ("ImagePlanePixelSpacing", [3.0, 2.0]), ("Rows", 50),
    ("RTImageSID", "NaN"), ("XRayImageReceptorTranslation", ["nan", "0", "0"]),
    ("PixelIntensityRelationshipSign", -1), ("junk", None), ("cut", None),
]  # fmt: skip


def _write_dicom(path: Path, k: int, change: tuple[str, object]) -> None:
    import warnings

    import pydicom

    from pm3opt.geometry import Geometry
    from pm3opt.simulate.images import write_dicom

    small = Geometry(columns=128, rows=96, center_col=63.5, center_row=47.5, pixel_mm=3.0)
    write_dicom(path, np.full((96, 128), 30000, np.uint16), small, instance_number=k + 1, time_s=1.0 * k,
                gantry_deg=10.0 * k)  # fmt: skip
    key, value = change
    if key == "junk":
        path.write_bytes(b"DICM" + b"\x07" * 40)
    elif key == "cut":
        path.write_bytes(path.read_bytes()[:300])
    elif key != "good":
        ds = pydicom.dcmread(str(path))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                if value is None:
                    delattr(ds, key)
                else:
                    setattr(ds, key, value)
                ds.save_as(str(path))
            except (ValueError, TypeError, AttributeError, OverflowError):
                path.write_bytes(b"not written")


def _detect_dicom(capfd, changes: list[tuple[str, object]]) -> None:
    from pm3opt.io import write_reference
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM

    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        images = scratch / "dicom"
        images.mkdir()
        for k, change in enumerate(changes):
            _write_dicom(images / f"f{k}.dcm", k, change)
        (scratch / "geometry.toml").write_text(SMALL_TOML)
        write_reference(scratch / "reference.csv", TWO_MARKER_REFERENCE_MM)
        args = ["detect", "--geometry", str(scratch / "geometry.toml"), "--reference", str(scratch / "reference.csv"),
                "--images", str(images), "--out", str(scratch / "out" / "d.csv")]  # fmt: skip
        run_and_check(capfd, args, scratch / "out", ("d.csv",), scratch)


@fuzz(FAST)
@given(changes=st.lists(st.sampled_from(DICOM_CHANGES), min_size=1, max_size=4))
def test_fuzz_detect_dicom(capfd, changes):
    _detect_dicom(capfd, changes)


@pytest.mark.slow
@fuzz(FULL)
@given(changes=st.lists(st.sampled_from(DICOM_CHANGES), min_size=1, max_size=4))
def test_fuzz_detect_dicom_full(capfd, changes):
    _detect_dicom(capfd, changes)
