"""Regression tests of the hardening issue: the defect classes A-O and the items "also seen".

Each test names its class. They run the command line as a user would (``main``) and check
the promise: exit 0 with complete outputs, or one line naming the file, row or field, a
non-zero status, no traceback, and nothing written (or the previous result intact).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from pm3opt.cli import main
from pm3opt.errors import InputError
from pm3opt.geometry import Geometry

KIM = Path(__file__).parents[1] / "pm3opt" / "data" / "kim"
LOG = KIM / "raw" / "Static_vert-3_Long-4_lat-5" / "MarkerLocationsGA_CouchShift_0.txt"
COORDS = KIM / "raw" / "co-ords.txt"
#: A small imager: images of 96 x 128 pixels read and searched in milliseconds.
SMALL = Geometry(columns=128, rows=96, center_col=63.5, center_row=47.5, pixel_mm=3.0)


def cli(capfd, *args: str) -> tuple[int, str, str]:
    """Run ``pm3opt ARGS``; exit status, stdout and stderr (file-descriptor level)."""
    capfd.readouterr()
    code = main([str(a) for a in args])
    out, err = capfd.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, *words: str) -> None:
    """Exit 2, exactly one line on stderr, no traceback, naming ``words``."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1, err
    assert "Traceback" not in err and "internal error" not in err
    for word in words:
        assert word in lines[0], lines[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones too) and its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def arc(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("arc")
    assert main(["simulate", "--scenario", "TRM", "--out", str(folder), "--noise-mm", "0.22", "--seed", "2"]) == 0
    return folder


def files(folder: Path) -> list[str]:
    return ["--geometry", str(folder / "geometry.toml"), "--reference", str(folder / "reference.csv"),
            "--detections", str(folder / "detections.csv")]  # fmt: skip


# ---------------------------------------------------------------------------- A
def test_A_fast_solver_on_the_noise_free_arc_writes_every_file(tmp_path, capfd):
    sim = tmp_path / "sim"
    assert main(["simulate", "--scenario", "TRM", "--out", str(sim)]) == 0
    code, _, err = cli(capfd, "reconstruct", *files(sim), "--solver", "fast", "--out", tmp_path / "rec")
    assert code == 0, err
    summary = json.loads((tmp_path / "rec" / "summary.json").read_text())
    assert summary["status"] == "converged"
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == ["poses.csv", "summary.json", "trajectory.csv"]


def test_A_compare_with_the_fast_solver_writes_both_files(tmp_path, capfd):
    code, _, err = cli(capfd, "compare", "--scenario", "TRM", "--formulations", "alternation,fast", "--out",
                       tmp_path / "cmp")  # fmt: skip
    assert code == 0, err
    data = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert {row["formulation"] for row in data["rows"]} == {"alternation", "fast"}
    assert (tmp_path / "cmp" / "compare.csv").read_text().count("\n") == 3


def test_fuzz_finding_a_negative_seed_is_one_line(tmp_path, capfd):
    code, _, err = cli(capfd, "demo", "--no-images", "--seed", "-1", "--out", tmp_path / "demo")
    assert_one_line_error(code, err, "seed")
    assert not (tmp_path / "demo").exists()


def test_A_a_single_exact_frame_is_converged_not_stalled():
    from pm3opt.fast import solve_fast
    from pm3opt.problem import Problem
    from pm3opt.simulate import simulate

    p = simulate("TRM", n_frames=2).problem
    assert p.pixels is not None and p.geometry is not None
    one = Problem.from_detections(p.geometry, p.reference_mm, p.pixels[:1], p.time_s[:1], p.gantry_deg[:1])
    assert solve_fast(one).status == "converged"


def test_A_json_writer_turns_infinity_into_null(tmp_path):
    from pm3opt.io import write_json

    write_json(tmp_path / "s.json", {"decrease": float("inf"), "values": np.array([1.0, np.nan])})
    assert json.loads((tmp_path / "s.json").read_text()) == {"decrease": None, "values": [1.0, None]}


# ---------------------------------------------------------------------------- B
def test_B_out_under_a_file_or_in_procfs_is_one_line_and_writes_nothing(arc, tmp_path, capfd):
    (tmp_path / "plain").write_text("x")
    for out in (tmp_path / "plain" / "rec", Path("/proc/pm3opt-test")):
        code, _, err = cli(capfd, "reconstruct", *files(arc), "--out", out)
        assert_one_line_error(code, err, str(out))
    code, _, err = cli(capfd, "evaluate", "--truth", arc / "truth.csv", "--trajectory", arc / "truth.csv",
                       "--out", "/proc/pm3opt-test.json")  # fmt: skip
    assert_one_line_error(code, err, "/proc/pm3opt-test.json", "cannot write")


def test_B_a_folder_where_summary_json_goes_is_refused_before_any_work(arc, tmp_path, capfd):
    out = tmp_path / "rec"
    (out / "summary.json").mkdir(parents=True)
    code, _, err = cli(capfd, "reconstruct", *files(arc), "--out", out)
    assert_one_line_error(code, err, "summary.json", "is a folder")
    assert [p.name for p in out.iterdir()] == ["summary.json"]


def test_B_detect_out_in_procfs(tmp_path, capfd):
    folder = _tiff_folder(tmp_path)
    code, _, err = cli(capfd, "detect", "--geometry", folder / "geometry.toml", "--reference",
                       folder / "reference.csv", "--images", folder, "--out", "/proc/pm3opt-test.csv")  # fmt: skip
    assert_one_line_error(code, err, "/proc/pm3opt-test.csv")


# ---------------------------------------------------------------------------- C
def test_C_a_failure_while_writing_leaves_the_old_result_intact(arc, tmp_path, capfd, monkeypatch):
    out = tmp_path / "rec"
    assert main(["reconstruct", *files(arc), "--out", str(out), "--temporal-weight", "0.1"]) == 0
    (out / "notes.txt").write_text("mine")
    before = snapshot(out)
    import pm3opt.io as io

    real = io.write_csv

    def failing(path, columns, rows):
        if Path(path).name == "poses.csv":
            raise OSError(28, "No space left on device")
        real(path, columns, rows)

    monkeypatch.setattr(io, "write_csv", failing)
    code, _, err = cli(capfd, "reconstruct", *files(arc), "--out", out)
    assert_one_line_error(code, err, "No space left")
    assert snapshot(out) == before
    assert [p.name for p in tmp_path.iterdir()] == ["rec"]  # no temporary left beside it


def test_C_a_rerun_replaces_the_whole_set_and_keeps_other_files(arc, tmp_path):
    out = tmp_path / "rec"
    assert main(["reconstruct", *files(arc), "--out", str(out), "--temporal-weight", "0.1"]) == 0
    (out / "notes.txt").write_text("mine")
    (out / "sub").mkdir()
    (out / "sub" / "a.txt").write_text("a")
    old = json.loads((out / "summary.json").read_text())
    assert main(["reconstruct", *files(arc), "--out", str(out), "--temporal-weight", "0.2"]) == 0
    new = json.loads((out / "summary.json").read_text())
    assert old["temporal_weight"] == 0.1 and new["temporal_weight"] == 0.2
    assert (out / "notes.txt").read_text() == "mine" and (out / "sub" / "a.txt").read_text() == "a"


def test_C_stale_temporaries_of_dead_runs_are_removed(arc, tmp_path):
    out = tmp_path / "rec"
    out.mkdir()
    dead = 2**22 + 12345  # above the kernel's default pid_max: no such process
    (tmp_path / f".rec.pm3opt-{dead}-abc").mkdir()
    (out / f".poses.csv.pm3opt-{dead}-xyz.tmp").write_text("half")
    assert main(["reconstruct", *files(arc), "--out", str(out)]) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["rec"]
    assert sorted(p.name for p in out.iterdir()) == ["poses.csv", "summary.json", "trajectory.csv"]


# ---------------------------------------------------------------------------- D
def test_D_nan_gantry_angle_fails_that_frame_only(tmp_path):
    import pydicom

    from pm3opt.detect import read_image_folder
    from pm3opt.simulate.images import write_dicom

    image = np.full((SMALL.rows, SMALL.columns), 30000, np.uint16)
    for k, gantry in enumerate([0.0, 10.0, 20.0]):
        write_dicom(tmp_path / f"f{k}.dcm", image, SMALL, instance_number=k, time_s=k * 1.0, gantry_deg=gantry)
    ds = pydicom.dcmread(str(tmp_path / "f1.dcm"))
    ds.GantryAngle = "NaN"
    ds.save_as(str(tmp_path / "f1.dcm"))
    frames, failures = read_image_folder(tmp_path, SMALL)
    assert [f.frame for f in frames] == [0, 2]
    assert "GantryAngle (300A,011E) is not finite" in failures[0][1]


def test_D_motion_range_nan_is_one_line(tmp_path, capfd):
    folder = _tiff_folder(tmp_path)
    code, _, err = cli(capfd, "detect", "--geometry", folder / "geometry.toml", "--reference", folder / "reference.csv",
                       "--images", folder, "--out", tmp_path / "d.csv", "--motion-range-mm", "nan")  # fmt: skip
    assert_one_line_error(code, err, "--motion-range-mm")
    assert not (tmp_path / "d.csv").exists()


# ---------------------------------------------------------------------------- E
def test_E_geometry_not_utf8_is_one_line(arc, tmp_path, capfd):
    bad = tmp_path / "geometry.toml"
    bad.write_bytes((arc / "geometry.toml").read_bytes() + b"# caf\xe9\n")
    code, _, err = cli(capfd, "reconstruct", "--geometry", bad, "--reference", arc / "reference.csv",
                       "--detections", arc / "detections.csv", "--out", tmp_path / "rec")  # fmt: skip
    assert_one_line_error(code, err, str(bad), "UTF-8")
    code, _, err = cli(
        capfd, "import-kim", "--log", LOG, "--coords", COORDS, "--geometry", bad, "--out", tmp_path / "k"
    )
    assert_one_line_error(code, err, str(bad), "UTF-8")
    assert not (tmp_path / "k").exists() and not (tmp_path / "rec").exists()


# ---------------------------------------------------------------------------- F
def _with_gantry(arc: Path, folder: Path, gantry) -> Path:
    """A copy of the arc whose detections carry the gantry angles ``gantry(frame)``."""
    shutil.copytree(arc, folder)
    lines = (folder / "detections.csv").read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        cells[2] = repr(float(gantry(int(cells[0]))))
        out.append(",".join(cells))
    (folder / "detections.csv").write_text("\n".join(out) + "\n")
    return folder


def test_F_identical_gantry_angles_are_refused(arc, tmp_path, capfd):
    folder = _with_gantry(arc, tmp_path / "flat", lambda k: 30.0)
    code, _, err = cli(capfd, "reconstruct", *files(folder), "--out", tmp_path / "rec")
    assert_one_line_error(code, err, "detections.csv", "span", "depth along the beam")
    assert not (tmp_path / "rec").exists()


def test_F_a_narrow_arc_is_solved_with_a_warning(arc, tmp_path, capfd):
    folder = _with_gantry(arc, tmp_path / "narrow", lambda k: 30.0 + 0.1 * k)  # 3.9 deg in all
    code, _, err = cli(capfd, "reconstruct", *files(folder), "--out", tmp_path / "rec")
    assert code == 0
    assert "warning: DepthWarning" in err and "span only 3.9 deg" in err


def test_F_angular_span_counts_angles_modulo_180():
    from pm3opt.validate import angular_span_deg

    assert angular_span_deg([0.0, 180.0, 360.0]) == 0.0
    assert angular_span_deg([170.0, 190.0]) == pytest.approx(20.0)
    assert angular_span_deg(np.arange(0.0, 720.0, 18.0)) == pytest.approx(162.0)


# ---------------------------------------------------------------------------- G
def test_G_certify_refuses_a_reconstruction_of_another_problem(arc, tmp_path, capfd):
    longer = tmp_path / "long"
    assert main(["simulate", "--scenario", "TRM", "--frames", "60", "--out", str(longer)]) == 0
    assert main(["reconstruct", *files(longer), "--out", str(longer / "rec")]) == 0
    code, _, err = cli(capfd, "certify", *files(arc), "--reconstruction", longer / "rec")
    assert_one_line_error(code, err, "poses.csv", "not in the detections")
    own = tmp_path / "own"
    assert main(["reconstruct", *files(arc), "--out", str(own)]) == 0
    summary = json.loads((own / "summary.json").read_text())
    summary["objective"] = summary["objective"] / 2
    (own / "summary.json").write_text(json.dumps(summary))
    code, _, err = cli(capfd, "certify", *files(arc), "--reconstruction", own)
    assert_one_line_error(code, err, "summary.json", "recorded objective")


# ---------------------------------------------------------------------------- H
def test_H_evaluate_refuses_trajectories_of_other_frames(arc, tmp_path, capfd):
    other = tmp_path / "other"
    assert main(["simulate", "--scenario", "TRM", "--frames", "30", "--interval-s", "0.5", "--out", str(other)]) == 0
    code, _, err = cli(capfd, "evaluate", "--truth", arc / "truth.csv", "--trajectory", other / "truth.csv")
    assert_one_line_error(code, err, "only in the truth")
    shifted = tmp_path / "shifted.csv"
    lines = (arc / "truth.csv").read_text().splitlines()
    shifted.write_text("\n".join([lines[0]] + [l.replace(",", ",", 1) for l in lines[1:5]]) + "\n")
    code, _, err = cli(capfd, "evaluate", "--truth", arc / "truth.csv", "--trajectory", shifted)
    assert_one_line_error(code, err, "only in the truth")


# ---------------------------------------------------------------------------- I
@pytest.mark.parametrize("change", ["drop", "add"])
def test_I_a_kim_row_with_a_field_too_few_or_too_many_is_refused(tmp_path, capfd, change):
    lines = LOG.read_text(encoding="utf-8").splitlines()[:6]
    cells = lines[3].split(",")
    cells = cells[:10] + cells[11:] if change == "drop" else [*cells[:10], "0.5", *cells[10:]]
    lines[3] = ",".join(cells)
    log = tmp_path / "log.txt"
    log.write_text("\n".join(lines) + "\n")
    code, _, err = cli(capfd, "import-kim", "--log", log, "--coords", COORDS, "--out", tmp_path / "k")
    assert_one_line_error(code, err, "log.txt: row 4", "fields, the header has 29")
    assert not (tmp_path / "k").exists()


# ---------------------------------------------------------------------------- J
def test_J_kim_plans_in_mm_or_with_identical_markers_are_refused(tmp_path, capfd):
    rows = [line.split() for line in COORDS.read_text().splitlines() if line.strip()]
    mm = tmp_path / "mm.txt"
    mm.write_text("\n".join(" ".join(str(10 * float(v)) for v in r) for r in rows) + "\n")
    code, _, err = cli(capfd, "import-kim", "--log", LOG, "--coords", mm, "--out", tmp_path / "k")
    assert_one_line_error(code, err, "mm.txt", "differs from KIM's", "--force")
    assert not (tmp_path / "k").exists()
    code, _, err = cli(capfd, "import-kim", "--log", LOG, "--coords", mm, "--out", tmp_path / "k", "--force")
    assert code == 0 and json.loads((tmp_path / "k" / "kim_import.json").read_text())["forced"] is True
    same = tmp_path / "same.txt"
    same.write_text("\n".join([" ".join(rows[0])] * 3 + [" ".join(rows[-1])]) + "\n")
    code, _, err = cli(capfd, "import-kim", "--log", LOG, "--coords", same, "--out", tmp_path / "k2", "--force")
    assert_one_line_error(code, err, "same.txt", "planned markers")


# ---------------------------------------------------------------------------- K
@pytest.mark.parametrize("times", [[0.0, 2.0, 1.0], [0.0, 1.0, 1.0]], ids=["swapped", "identical"])
def test_K_dicom_times_out_of_order_are_refused(tmp_path, capfd, times):
    from pm3opt.simulate.images import write_dicom

    folder = _tiff_folder(tmp_path)  # for geometry.toml and reference.csv
    dicom = tmp_path / "dicom"
    image = np.full((SMALL.rows, SMALL.columns), 30000, np.uint16)
    for k, t in enumerate(times):
        write_dicom(dicom / f"f{k}.dcm", image, SMALL, instance_number=k + 1, time_s=t, gantry_deg=10.0 * k)
    code, _, err = cli(capfd, "detect", "--geometry", folder / "geometry.toml", "--reference", folder / "reference.csv",
                       "--images", dicom, "--out", tmp_path / "d.csv")  # fmt: skip
    assert_one_line_error(code, err, "f2.dcm", "acquisition time", "not after")
    assert not (tmp_path / "d.csv").exists()


# ---------------------------------------------------------------------------- L
@pytest.mark.parametrize("kind", ["png8", "tiff8", "float"])
def test_L_images_the_contract_excludes_are_errors(tmp_path, capfd, kind):
    import cv2

    folder = _tiff_folder(tmp_path)
    name = "frame_00001.png" if kind == "png8" else "frame_00001.tif"
    bad = {"png8": np.full((SMALL.rows, SMALL.columns), 120, np.uint8),
           "tiff8": np.full((SMALL.rows, SMALL.columns), 120, np.uint8),
           "float": np.full((SMALL.rows, SMALL.columns), np.nan, np.float32)}[kind]  # fmt: skip
    (folder / "frame_00001.tif").unlink()
    assert cv2.imwrite(str(folder / name), bad)
    text = (folder / "frames.csv").read_text().replace("frame_00001.tif", name)
    (folder / "frames.csv").write_text(text)
    code, _, err = cli(capfd, "detect", "--geometry", folder / "geometry.toml", "--reference", folder / "reference.csv",
                       "--images", folder, "--out", tmp_path / "d.csv")  # fmt: skip
    assert code == 1
    assert f"{name}: expected 16-bit grey values" in err
    assert "Traceback" not in err


# ---------------------------------------------------------------------------- M
@pytest.mark.parametrize(
    ("line", "message"),
    [("u0mm = 5.0", "unknown key 'u0mm' (did you mean u0_mm?)"), ("sad_mm = true", "sad_mm must be a number"),
     ("columns = 1024.5", "columns must be an integer"), ("flip_u = 1", "flip_u must be true or false"),
     ('sid_mm = "1500"', "sid_mm must be a number")],
)  # fmt: skip
def test_M_geometry_keys_and_types_are_checked_strictly(tmp_path, line, message):
    key = line.split("=")[0].strip()
    base = [text for text in Geometry().to_toml().splitlines() if not text.startswith(key + " ")]
    path = tmp_path / "geometry.toml"
    path.write_text("\n".join([*base, line]) + "\n")
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)").replace("?", r"\?")):
        Geometry.from_toml(path)


# ---------------------------------------------------------------------------- N
def test_N_reproduce_bad_scheduler_and_empty_report_only(tmp_path, capfd):
    code, _, err = cli(capfd, "reproduce", "--scheduler", "notanaddress", "--out", tmp_path / "r")
    assert_one_line_error(code, err, "--scheduler", "notanaddress")
    code, _, err = cli(capfd, "reproduce", "--report-only", "--out", tmp_path / "empty")
    assert_one_line_error(code, err, "no stored cases")
    assert not (tmp_path / "r").exists() and not (tmp_path / "empty").exists()


def test_N_a_scheduler_that_never_answers_times_out():
    from pm3opt.studies.runner import connect_scheduler

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    accepted: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                accepted.append(server.accept()[0])
            except OSError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        with pytest.raises(InputError, match=r"no answer within 1 s|cannot connect"):  # dask may give up first
            connect_scheduler(f"tcp://127.0.0.1:{server.getsockname()[1]}", timeout_s=1.0)
    finally:
        stop.set()
        thread.join()
        for conn in accepted:
            conn.close()
        server.close()


# ---------------------------------------------------------------------------- O
def test_O_simulate_images_failing_midway_leaves_nothing(tmp_path, capfd, monkeypatch):
    import pm3opt.simulate.images as images

    calls = []

    def failing(path, image):
        calls.append(path)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(b"")

    monkeypatch.setattr(images, "write_image", failing)
    out = tmp_path / "sim"
    code, _, err = cli(capfd, "simulate", "--scenario", "TRM", "--frames", "6", "--images", "--image-format", "png",
                       "--out", out)  # fmt: skip
    assert_one_line_error(code, err, "No space left")
    assert not out.exists() and list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- also seen
def test_outputs_honour_the_umask(arc, tmp_path):
    old = os.umask(0o027)
    try:
        assert main(["reconstruct", *files(arc), "--out", str(tmp_path / "rec")]) == 0
    finally:
        os.umask(old)
    assert (tmp_path / "rec").stat().st_mode & 0o777 == 0o750
    for name in ("poses.csv", "summary.json", "trajectory.csv"):
        assert (tmp_path / "rec" / name).stat().st_mode & 0o777 == 0o640


def test_frames_csv_may_not_name_files_outside_the_folder(tmp_path, capfd):
    folder = _tiff_folder(tmp_path)
    (tmp_path / "outside.tif").write_bytes((folder / "frame_00000.tif").read_bytes())
    for name in ("/etc/passwd", "../outside.tif"):
        text = (folder / "frames.csv").read_text().splitlines()
        text[1] = text[1].replace("frame_00000.tif", name)
        (folder / "frames.csv").write_text("\n".join(text) + "\n")
        code, _, err = cli(capfd, "detect", "--geometry", folder / "geometry.toml", "--reference",
                           folder / "reference.csv", "--images", folder, "--out", tmp_path / "d.csv")  # fmt: skip
        assert_one_line_error(code, err, "frames.csv: row 2", "outside the image folder")
        shutil.copy(folder / "frames.csv.orig", folder / "frames.csv")


def test_no_library_warning_beside_the_one_line_error(tmp_path, capfd):
    import pydicom

    from pm3opt.simulate.images import write_dicom

    folder = _tiff_folder(tmp_path)
    dicom = tmp_path / "dicom"
    image = np.full((SMALL.rows, SMALL.columns), 30000, np.uint16)
    write_dicom(dicom / "a.dcm", image, SMALL, instance_number=1, time_s=0.0, gantry_deg=12.5)
    ds = pydicom.dcmread(str(dicom / "a.dcm"))
    with pytest.warns(UserWarning, match="Invalid value for VR DS"):
        ds.GantryAngle = "NaN"  # pydicom warns and logs about it again while reading it
    ds.save_as(str(dicom / "a.dcm"))
    # in a separate process: pytest itself captures warnings and log records
    run = subprocess.run(
        [sys.executable, "-m", "pm3opt", "detect", "--geometry", str(folder / "geometry.toml"), "--reference",
         str(folder / "reference.csv"), "--images", str(dicom), "--out", str(tmp_path / "d.csv")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert_one_line_error(run.returncode, run.stderr, "a.dcm")


def _tiff_folder(tmp_path: Path, n: int = 3) -> Path:
    """``n`` blank 16-bit TIFF projections of the small imager with frames.csv, geometry.toml
    and a two-marker reference.csv."""
    from pm3opt.io import write_reference
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, write_image

    folder = tmp_path / "tiff"
    folder.mkdir()
    rows = ["frame,time_s,gantry_deg,file"]
    for k in range(n):
        write_image(folder / f"frame_{k:05d}.tif", np.full((SMALL.rows, SMALL.columns), 30000, np.uint16))
        rows.append(f"{k},{k * 0.5},{10.0 * k},frame_{k:05d}.tif")
    (folder / "frames.csv").write_text("\n".join(rows) + "\n")
    shutil.copy(folder / "frames.csv", folder / "frames.csv.orig")
    (folder / "geometry.toml").write_text(SMALL.to_toml())
    write_reference(folder / "reference.csv", TWO_MARKER_REFERENCE_MM)
    return folder


def test_no_libpng_warning_beside_the_one_line_error(tmp_path):
    import struct
    import zlib

    import cv2

    folder = _tiff_folder(tmp_path, n=1)
    cv2.imwrite(str(folder / "a.png"), np.full((50, 60), 30000, np.uint16))  # the wrong size: refused
    data = (folder / "a.png").read_bytes()
    body = b"tEXtComment\x00hello"  # an ancillary chunk with a wrong CRC: libpng warns on fd 2
    chunk = struct.pack(">I", len(body) - 4) + body + struct.pack(">I", (zlib.crc32(body) ^ 1) & 0xFFFFFFFF)
    end = data.rfind(b"IEND") - 4
    (folder / "a.png").write_bytes(data[:end] + chunk + data[end:])
    (folder / "frames.csv").write_text("frame,time_s,gantry_deg,file\n0,0.0,0.0,a.png\n")
    run = subprocess.run(
        [sys.executable, "-m", "pm3opt", "detect", "--geometry", str(folder / "geometry.toml"), "--reference",
         str(folder / "reference.csv"), "--images", str(folder), "--out", str(tmp_path / "d.csv")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert_one_line_error(run.returncode, run.stderr, "a.png", "pixels")
    assert "libpng warning" not in run.stderr


def test_C_the_current_folder_or_a_crowded_one_is_not_replaced(tmp_path, capfd, monkeypatch):
    import pm3opt.io as io

    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.txt").write_text("x")
    code, _, err = cli(capfd, "simulate", "--scenario", "TM", "--out", ".")
    assert_one_line_error(code, err, "current folder")
    crowded = tmp_path / "crowded"
    crowded.mkdir()
    for k in range(5):
        (crowded / f"{k}.txt").write_text("x")
    monkeypatch.setattr(io, "MAX_CARRIED", 3)
    code, _, err = cli(capfd, "simulate", "--scenario", "TM", "--out", crowded)
    assert_one_line_error(code, err, "holds more than 3 entries")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crowded", "mine.txt"]
