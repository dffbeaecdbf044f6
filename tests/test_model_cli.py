"""Command line of the accuracy model: reconstruct/compare/certify --model, pm3opt bound."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from pm3opt.cli import main
from pm3opt.io import POSE_SD_COLUMNS, POSES_COLUMNS
from pm3opt.simulate import simulate


@pytest.fixture(scope="module")
def arc(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("arc")
    simulate("TRM", noise_mm=0.388, seed=3, n_frames=20).write(folder)
    return folder


def _files(folder: Path) -> list[str]:
    return [
        "--geometry", str(folder / "geometry.toml"), "--reference", str(folder / "reference.csv"),
        "--detections", str(folder / "detections.csv"),
    ]  # fmt: skip


def test_reconstruct_statistical_writes_sd_columns(arc: Path, tmp_path: Path) -> None:
    out = tmp_path / "rec"
    assert main(["reconstruct", *_files(arc), "--out", str(out), "--model", "statistical", "--figure"]) == 0
    with open(out / "poses.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == (*POSES_COLUMNS, *POSE_SD_COLUMNS)
    sd = np.array([[float(r[c]) for c in POSE_SD_COLUMNS] for r in rows])
    assert sd.shape == (20, 6) and np.all(sd > 0) and np.all(np.isfinite(sd))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"] == "statistical" and summary["points"] == 4
    offsets = np.array(summary["model_info"]["layout_offsets_mm"])  # the learnt layout's offsets from the plan
    assert offsets.shape == (4, 3) and np.all(np.isfinite(offsets))
    assert (out / "poses.png").exists()
    with open(out / "trajectory.csv", newline="") as handle:
        points = {int(r["point"]) for r in csv.DictReader(handle)}
    assert points == {0, 1, 2, 3}  # the model's virtual points are not written


def test_reconstruct_paper_model_is_the_weights_reading(arc: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["reconstruct", *_files(arc), "--out", str(a), "--model", "paper-temporal"]) == 0
    assert main(["reconstruct", *_files(arc), "--out", str(b), "--weights", "paper-temporal"]) == 0
    assert (a / "poses.csv").read_text() == (b / "poses.csv").read_text()


def test_statistical_model_refuses_hand_set_weights(arc: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    code = main(["reconstruct", *_files(arc), "--out", str(tmp_path), "--model", "statistical", "--rigid-weight", "2"])
    assert code == 2
    assert "estimates its own weights" in capsys.readouterr().err


def test_compare_statistical_fast_and_ipopt_agree(arc: Path, tmp_path: Path) -> None:
    """The final fixed-weight problem through two independent formulations from the PM3 start."""
    out = tmp_path / "cmp"
    args = ["compare", *_files(arc), "--model", "statistical", "--formulations", "fast,ipopt", "--baseline", "fast"]
    assert main([*args, "--out", str(out)]) == 0
    rows = {r["formulation"]: r for r in json.loads((out / "compare.json").read_text())["rows"]}
    assert abs(rows["ipopt"]["objective_rel_diff"]) < 1e-9


def test_certify_statistical_reconstruction(arc: Path, tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    assert main(["reconstruct", *_files(arc), "--out", str(rec), "--model", "statistical"]) == 0
    report = tmp_path / "cert.json"
    args = ["certify", *_files(arc), "--model", "statistical", "--reconstruction", str(rec), "--json", str(report)]
    assert main(args) == 0
    data = json.loads(report.read_text())
    assert data["certified"] is True
    assert data["objective"] == pytest.approx(data["recorded_objective"], rel=1e-7)  # poses.csv has 9 digits


def test_bound_command_from_truth(arc: Path, tmp_path: Path) -> None:
    out = tmp_path / "bound"
    args = ["bound", "--geometry", str(arc / "geometry.toml"), "--reference", str(arc / "reference.csv"),
            "--truth", str(arc / "truth.csv"), "--noise-px", "1", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    summary = json.loads((out / "bound.json").read_text())
    assert summary["noise_px"] == 1.0 and summary["crb"]["frames"] == 20
    assert (out / "bound.png").exists() and (out / "bound.csv").exists()


def test_bound_posterior_from_detections(arc: Path, tmp_path: Path) -> None:
    out = tmp_path / "post"
    args = ["bound", *_files(arc), "--posterior", "--out", str(out)]
    assert main(args) == 0
    summary = json.loads((out / "bound.json").read_text())
    assert summary["posterior"]["along_beam_mm_median"] < summary["crb"]["along_beam_mm_median"]


def test_bound_needs_one_source(arc: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    args = ["bound", "--geometry", str(arc / "geometry.toml"), "--reference", str(arc / "reference.csv")]
    assert main([*args, "--out", str(tmp_path)]) == 2
    assert "either --truth or --detections" in capsys.readouterr().err
