"""Command line of the core: simulate, reconstruct, evaluate, demo, and every bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pm3opt.cli import main
from pm3opt.io import read_trajectory


@pytest.fixture(scope="module")
def arc(tmp_path_factory):
    out = tmp_path_factory.mktemp("arc")
    assert main(["simulate", "--scenario", "TRM", "--out", str(out), "--noise-mm", "0.22", "--seed", "4"]) == 0
    return out


def run_reconstruct(folder, out, *extra):
    return main(
        [
            "reconstruct", "--geometry", str(folder / "geometry.toml"), "--reference", str(folder / "reference.csv"),
            "--detections", str(folder / "detections.csv"), "--out", str(out), *extra,
        ]
    )  # fmt: skip


def test_simulate_writes_the_contract_files(arc):
    for name in ("geometry.toml", "reference.csv", "detections.csv", "truth.csv"):
        assert (arc / name).is_file()
    header = (arc / "detections.csv").read_text().splitlines()[0]
    assert header == "frame,time_s,gantry_deg,point,col_px,row_px"


def test_reconstruct_then_evaluate(arc, tmp_path, capsys):
    out = tmp_path / "result"
    assert run_reconstruct(arc, out, "--temporal-weight", "0.1", "--rigid-weight", "1") == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("solver", "status", "objective", "iterations", "seconds", "temporal_weight", "rigid_weight", "tol"):
        assert key in summary
    poses = (out / "poses.csv").read_text().splitlines()
    assert poses[0] == "frame,time_s,gantry_deg,t_lr_mm,t_ap_mm,t_si_mm,rot_lr_deg,rot_ap_deg,rot_si_deg,qw,qx,qy,qz"
    assert len(poses) == 41
    capsys.readouterr()
    code = main(
        ["evaluate", "--truth", str(arc / "truth.csv"), "--trajectory", str(out / "trajectory.csv"),
         "--reference", str(arc / "reference.csv")]
    )  # fmt: skip
    assert code == 0
    metrics = json.loads(capsys.readouterr().out)
    assert 0 < metrics["rms_3d_mm"] < 5 and "rot_lr_mean_deg" in metrics


def test_trajectory_file_reproduces_the_objective(arc, tmp_path):
    """The written numbers are exact enough to recompute the objective from the files."""
    from pm3opt import Problem, objective
    from pm3opt.so3 import matrix_from_quaternion

    out = tmp_path / "result"
    assert run_reconstruct(arc, out, "--weights", "paper-temporal") == 0
    summary = json.loads((out / "summary.json").read_text())
    problem = Problem.from_files(
        arc / "geometry.toml", arc / "reference.csv", arc / "detections.csv", temporal_weight=1.0, rigid_weight=1e-6
    )
    points = read_trajectory(out / "trajectory.csv").points_mm
    table = np.genfromtxt(out / "poses.csv", delimiter=",", names=True)
    rotations = matrix_from_quaternion(np.stack([table["qw"], table["qx"], table["qy"], table["qz"]], axis=1))
    translations = np.stack([table["t_lr_mm"], table["t_ap_mm"], table["t_si_mm"]], axis=1)
    assert objective(problem, points, rotations, translations) == pytest.approx(summary["objective"], rel=1e-9)


def test_gaps_in_frame_numbers_and_empty_frames_are_accepted(arc, tmp_path):
    folder = tmp_path / "gappy"
    shutil.copytree(arc, folder)
    lines = (folder / "detections.csv").read_text().splitlines()
    kept = [lines[0]]
    for line in lines[1:]:
        fields = line.split(",")
        frame = int(fields[0])
        if frame == 7:  # frame 7: listed once with every pixel field empty
            if fields[3] == "0":
                kept.append(",".join([str(frame * 2), *fields[1:3], "", "", ""]))
            continue
        fields[0] = str(frame * 2)  # gaps in the numbering
        kept.append(",".join(fields))
    (folder / "detections.csv").write_text("\n".join(kept) + "\n")
    out = tmp_path / "out"
    assert run_reconstruct(folder, out, "--temporal-weight", "0.1", "--rigid-weight", "1") == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 40 and summary["frames_without_detection"] == 1


def edit(folder, name, transform):
    path = folder / name
    path.write_text(transform(path.read_text()))


BAD_INPUTS = {
    "missing detections file": (lambda f: (f / "detections.csv").unlink(), "detections.csv: file not found"),
    "missing column": (
        lambda f: edit(f, "detections.csv", lambda t: t.replace("col_px", "colpx", 1)),
        "missing column(s) col_px",
    ),
    "non-numeric value": (
        lambda f: edit(f, "detections.csv", lambda t: t.replace("\n0,0.0,0.0,0,", "\n0,0.0,0.0,zero,", 1)),
        "row 2: column point is not a number",
    ),
    "NaN value": (
        lambda f: edit(f, "reference.csv", lambda t: t.replace("\n0,-4.0", "\n0,nan", 1)),
        "row 2: column lr_mm is not finite",
    ),
    "duplicate (frame, point)": (
        lambda f: edit(f, "detections.csv", lambda t: t + t.splitlines()[1] + "\n"),
        "duplicate detection of point 0 in frame 0",
    ),
    "point not in reference": (
        lambda f: edit(f, "detections.csv", lambda t: t.replace("\n0,0.0,0.0,3,", "\n0,0.0,0.0,9,", 1)),
        "point 9 is not in reference.csv",
    ),
    "fewer than 3 reference points": (
        lambda f: edit(f, "reference.csv", lambda t: "\n".join(t.splitlines()[:3]) + "\n"),
        "need at least 3 reference points",
    ),
    "collinear reference points": (
        lambda f: (f / "reference.csv").write_text("point,lr_mm,ap_mm,si_mm\n0,0,0,0\n1,1,1,1\n2,2,2,2\n3,5,5,5\n"),
        "collinear",
    ),
    "time not increasing": (
        lambda f: edit(f, "detections.csv", lambda t: t.replace("\n1,3.0,", "\n1,-3.0,")),
        "time_s must increase with frame",
    ),
    "zero SAD": (
        lambda f: edit(f, "geometry.toml", lambda t: t.replace("sad_mm = 1000.0", "sad_mm = 0.0")),
        "sad_mm must be positive",
    ),
    "negative pixel": (
        lambda f: edit(f, "geometry.toml", lambda t: t.replace("pixel_mm = 0.388", "pixel_mm = -0.388")),
        "pixel_mm must be positive",
    ),
    "negative SID": (
        lambda f: edit(f, "geometry.toml", lambda t: t.replace("sid_mm = 1500.0", "sid_mm = -1.0")),
        "sid_mm must be positive",
    ),
    "SID <= SAD": (
        lambda f: edit(f, "geometry.toml", lambda t: t.replace("sid_mm = 1500.0", "sid_mm = 1000.0")),
        "sid_mm must exceed sad_mm",
    ),
    "empty detections file": (lambda f: (f / "detections.csv").write_text(""), "detections.csv: empty file"),
    "header only": (
        lambda f: (f / "detections.csv").write_text("frame,time_s,gantry_deg,point,col_px,row_px\n"),
        "no detections",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_one_line_error_and_no_output(arc, tmp_path, capsys, case):
    folder = tmp_path / "in"
    shutil.copytree(arc, folder)
    damage, message = BAD_INPUTS[case]
    damage(folder)
    out = tmp_path / "out"
    capsys.readouterr()
    code = run_reconstruct(folder, out)
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert message in lines[0]
    assert "Traceback" not in captured.err
    assert not out.exists() or not any(out.iterdir())


def test_unknown_scenario_and_debug_traceback(tmp_path, capsys):
    assert main(["simulate", "--scenario", "XYZ", "--out", str(tmp_path)]) == 2
    assert "unknown scenario 'XYZ'" in capsys.readouterr().err
    from pm3opt.errors import InputError

    with pytest.raises(InputError):
        main(["--debug", "simulate", "--scenario", "XYZ", "--out", str(tmp_path)])


def test_demo_runs_and_saves_the_figure(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 0
    assert (tmp_path / "demo" / "trajectories.png").stat().st_size > 10_000
    metrics = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert "6-DoF PM3" in metrics
    assert "6-DoF PM3" in capsys.readouterr().out


def test_min_confidence_leaves_out_the_less_confident_detections(arc, tmp_path, capsys):
    folder = tmp_path / "conf"
    shutil.copytree(arc, folder)
    lines = (folder / "detections.csv").read_text().splitlines()
    # confidence 0.9 everywhere but 0.1 on point 3 of every frame, and empty on one row
    rows = [lines[0] + ",confidence"]
    for k, line in enumerate(lines[1:]):
        point = int(line.split(",")[3])
        rows.append(line + ("," if k == 0 else (",0.1" if point == 3 else ",0.9")))
    (folder / "detections.csv").write_text("\n".join(rows) + "\n")
    assert run_reconstruct(folder, tmp_path / "all") == 0
    assert run_reconstruct(folder, tmp_path / "sure", "--min-confidence", "0.5") == 0
    summary = json.loads((tmp_path / "sure" / "summary.json").read_text())
    assert summary["min_confidence"] == 0.5
    from pm3opt.problem import Problem

    kept = Problem.from_files(folder / "geometry.toml", folder / "reference.csv", folder / "detections.csv",
                              min_confidence=0.5)  # fmt: skip
    full = Problem.from_files(folder / "geometry.toml", folder / "reference.csv", folder / "detections.csv")
    assert not kept.mask[:, 3].any() and full.mask[:, 3].all()
    assert kept.mask[:, :3].sum() == full.mask[:, :3].sum() - 1  # the row with an empty confidence
    capsys.readouterr()
    # bad uses: out of range, no confidence column, nothing left
    assert run_reconstruct(folder, tmp_path / "x", "--min-confidence", "1.5") == 2
    assert run_reconstruct(arc, tmp_path / "y", "--min-confidence", "0.5") == 2
    assert run_reconstruct(folder, tmp_path / "z", "--min-confidence", "0.95") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "[0, 1]" in err[0] and "no confidence column" in err[1] and "at least 0.95" in err[2]
    assert not (tmp_path / "y").exists() and not (tmp_path / "z").exists()
