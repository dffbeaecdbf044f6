"""``pm3opt compare``: every formulation on one problem, printed and written side by side."""

from __future__ import annotations

import csv
import json

import pytest

from formulations import COMPARISON_COLUMNS, formulation_names
from pm3opt.cli import main

pytest.importorskip("casadi")
pytest.importorskip("cvxpy")

#: Weights under which the alternation converges in a few dozen iterations (see
#: tests/test_formulations.py), so that all formulations reach the same optimum.
WEIGHTS = ["--temporal-weight", "1", "--rigid-weight", "0.1"]


def test_compare_on_a_scenario_prints_and_writes_every_formulation(tmp_path, capsys):
    out = tmp_path / "cmp"
    code = main(
        ["compare", "--scenario", "TRM", "--frames", "12", "--noise-mm", "0.22", "--missing-fraction", "0.1",
         *WEIGHTS, "--tol", "1e-10", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    for name in formulation_names():
        assert name in printed
    with open(out / "compare.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == COMPARISON_COLUMNS
    assert [row["formulation"] for row in rows] == formulation_names()
    report = json.loads((out / "compare.json").read_text())
    assert report["baseline"] == "alternation" and report["problem"]["scenario"] == "TRM"
    assert report["problem"]["frames"] == 12 and report["problem"]["rigid_weight"] == 0.1
    by_name = {row["formulation"]: row for row in report["rows"]}
    assert by_name["alternation"]["max_point_diff_mm"] == 0.0
    assert by_name["ipopt"]["status"] == "Solve_Succeeded"
    for row in report["rows"]:
        assert row["converged"], row
        assert abs(row["objective_rel_diff"]) <= 1e-9
        assert row["max_point_diff_mm"] <= 1e-5 and row["max_rotation_diff_deg"] <= 1e-5
        assert float(rows[[r["formulation"] for r in rows].index(row["formulation"])]["objective"]) == row["objective"]
    assert set(report["results"]) == set(by_name)


def test_compare_on_contract_files_with_a_subset(tmp_path, capsys):
    arc = tmp_path / "arc"
    assert main(["simulate", "--scenario", "RM-si", "--frames", "10", "--out", str(arc), "--noise-mm", "0.388"]) == 0
    code = main(
        ["compare", "--geometry", str(arc / "geometry.toml"), "--reference", str(arc / "reference.csv"),
         "--detections", str(arc / "detections.csv"), "--formulations", "ipopt", *WEIGHTS]
    )  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "ipopt" in printed and "alternation" in printed  # the baseline always runs
    assert "qp-alternation" not in printed


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--scenario", "TRM", "--geometry", "g.toml"], "either --scenario or"),
        (["--reference", "r.csv"], "give --scenario NAME, or all of"),
        (["--scenario", "nope"], "unknown scenario 'nope'"),
        (["--scenario", "TRM", "--formulations", "ipopt,pm3"], "--formulations: unknown pm3"),
        (["--scenario", "TRM", "--baseline", "pm3"], "unknown formulation 'pm3'"),
    ],
)
def test_compare_bad_input_is_one_line_and_exit_2(arguments, message, capsys):
    assert main(["compare", *arguments]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert err.startswith("pm3opt compare: error:")


def test_compare_reports_a_missing_file_by_name(tmp_path, capsys):
    arguments = ["--geometry", str(tmp_path / "missing.toml"), "--reference", "r.csv", "--detections", "d.csv"]
    assert main(["compare", *arguments]) == 2
    assert "missing.toml" in capsys.readouterr().err
