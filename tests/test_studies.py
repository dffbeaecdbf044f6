"""The study runner, the reproduction report and ``pm3opt reproduce``.

The dask tests are real: a LocalCluster, a separately started ``dask scheduler`` and
``dask worker`` on 127.0.0.1, and a ``pm3opt reproduce`` process killed midway and run
again. They use small parts of the quick study so that the file stays within about a minute.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import psutil
import pytest

from pm3opt.cli import main
from pm3opt.simulate import PAPER_NOISE_MM, SCENARIOS
from pm3opt.studies import QUICK_SETTINGS, Case, CaseStore, paper_study, run_case, run_study
from pm3opt.studies.cases import case_from_row, run_case_or_failure
from pm3opt.studies.paper import TABLE2, TABLE3
from pm3opt.studies.tables import matches_paper, table2, table3, weights_question

BIN = Path(sys.executable).parent


# ---------------------------------------------------------------------------- cases
def test_quick_plan_has_the_papers_cases_once_each():
    plan = paper_study(QUICK_SETTINGS)
    ids = [c.case_id for c in plan.cases]
    assert len(set(ids)) == len(ids)
    # per reading: 6 Simulation I + 4 noise levels x 3 repetitions + 1 Simulation III;
    # parameters: 5 x 5 weights x 4 epsilons x 2 starts on one arc.
    assert len(plan.cases) == 2 * (6 + 4 * 3 + 1) + 5 * 5 * 4 * 2
    assert {c.study for c in plan.cases} == {"simulation-I", "simulation-II", "simulation-III", "parameters"}
    assert all(c.max_iterations == 2000 for c in plan.cases)
    assert paper_study(QUICK_SETTINGS, max_iterations=7).cases[0].max_iterations == 7
    # the settings' caps are the alternation's; another solver keeps its own default
    assert paper_study(QUICK_SETTINGS, solver="pm3").cases[0].max_iterations is None


def test_case_id_changes_with_every_parameter_and_round_trips():
    base = Case("simulation-II", "TRM", 0.22, seed=1)
    changes = [{"seed": 2}, {"noise_mm": 0.44}, {"tol": 1e-6}, {"initial": "identity"}, {"temporal_weight": 1.0},
               {"rigid_weight": 2.0}, {"solver": "pm3"}, {"max_iterations": 10}, {"reading": "grid"}]  # fmt: skip
    variants = [replace(base, **change) for change in changes]
    assert len({base.case_id, *(v.case_id for v in variants)}) == 1 + len(variants)
    assert base.case_id == Case("simulation-II", "TRM", 0.22, seed=1).case_id
    assert case_from_row(base.parameters()) == base


def test_paper_rows_name_existing_scenarios_and_noise_levels():
    for row in (*TABLE2, *TABLE3):
        assert row.scenario in SCENARIOS
        assert row.noise_mm == 0.0 or row.noise_mm in PAPER_NOISE_MM
    assert [r.noise_mm for r in TABLE3] == [0.22, 0.44, 0.388, 0.776]  # the paper's row order


def test_run_case_recovers_noise_free_rotation_and_keeps_arrays():
    # RM about ap, noise-free, paper-rigid weights: the alternation converges within a few hundred iterations.
    row = run_case(Case("simulation-I", "RM-ap", max_iterations=500, keep_arrays=True))
    assert row["status"] == "converged" and row["converged"]
    assert row["rms_3d_mm"] < 0.1  # measured 0.043 mm; the noise-free rotation is recovered
    assert row["rot_ap_abs_mean_deg"] < 0.01
    assert np.asarray(row["points_mm"]).shape == (row["n_frames"] * row["n_points"] * 3,)
    assert len(row["rotations"]) == row["n_frames"] * 9
    again = run_case(Case("simulation-I", "RM-ap", max_iterations=500, keep_arrays=True))
    assert again["rms_3d_mm"] == row["rms_3d_mm"]  # a pure function of the case


def test_a_failing_case_becomes_a_failed_row():
    row = run_case_or_failure(Case("simulation-I", "no-such-scenario"))
    assert row["status"] == "failed" and not row["converged"]
    assert "no-such-scenario" in row["error"]


# ---------------------------------------------------------------------------- tables
def _synthetic_rows() -> pd.DataFrame:
    rows = []
    for reading, offset in (("paper-rigid", 0.0), ("paper-temporal", 5.0)):
        for prow in TABLE2:
            for seed in (1, 2):
                r = Case(prow.study, prow.scenario, prow.noise_mm, seed=seed, reading=reading).parameters()
                r.update({k: (v if v is not None else 0.0) + offset + (0.1 if seed == 2 else -0.1)
                          for k, v in prow.values.items()})  # fmt: skip
                for axis in ("lr", "ap", "si"):
                    r[f"rot_{axis}_abs_mean_deg"], r[f"rot_{axis}_abs_std_deg"] = 1.0 + offset, 0.5
                r.update({"status": "converged", "converged": True, "iterations": 10, "seconds": 0.1})
                rows.append(r)
    return pd.DataFrame(rows)


def test_table2_averages_repetitions_and_sets_paper_values_beside():
    records, text = table2(_synthetic_rows(), "paper-rigid")
    assert len(records) == len(TABLE2)
    for record, prow in zip(records, TABLE2):
        assert record["runs"] == 2
        assert record["rms_3d_mm"] == pytest.approx(prow.values["rms_3d_mm"])  # -0.1 and +0.1 average out
    assert "1.612 (1.612)" in text
    records3, text3 = table3(_synthetic_rows(), "paper-temporal")
    assert records3[-1]["rot_lr_abs_mean_deg"] == pytest.approx(6.0)
    assert "(2.51 ± 1.89)" in text3


def test_weights_question_names_the_reading_that_matches():
    records, _ = weights_question(_synthetic_rows(), ("paper-rigid", "paper-temporal"))
    table2_records = records[: len(TABLE2)]
    assert all(r["closer"] == "paper-rigid" and r["paper-rigid_matches"] for r in table2_records)
    assert not any(r["paper-temporal_matches"] for r in table2_records)
    assert matches_paper(0.52, 0.5) and not matches_paper(0.7, 0.5) and matches_paper(0.04, 0.0078)


# ---------------------------------------------------------------------------- dask
def _cheap_cases() -> list[Case]:
    # paper-temporal weights converge in a few iterations: fast cases for the runner tests.
    return [Case("simulation-II", "TRM", 0.388, seed=s, reading="paper-temporal", temporal_weight=1.0,
                 rigid_weight=1e-6, max_iterations=50) for s in range(1, 5)]  # fmt: skip


def test_local_cluster_run_stores_rows_and_skips_them_next_time(tmp_path):
    cases = [*_cheap_cases(), Case("simulation-I", "no-such-scenario")]
    history = tmp_path / "runs.jsonl"
    first = run_study(cases, tmp_path / "cases", n_workers=1, progress=False, history=history)
    assert (first.total, first.ran, first.failed, len(first.skipped), first.remaining) == (5, 5, 1, 0, 0)
    stored = CaseStore(tmp_path / "cases").read()
    assert set(stored["case_id"]) == {c.case_id for c in cases}
    assert all(int(w.split(":")[1]) != os.getpid() for w in stored["worker"].dropna())  # ran in a worker process
    second = run_study(cases, tmp_path / "cases", n_workers=1, progress=False, history=history)
    assert (second.ran, len(second.skipped)) == (0, 5)
    third = run_study(cases, tmp_path / "cases", n_workers=1, progress=False, retry_failed=True, history=history)
    assert (third.ran, third.failed, len(third.skipped)) == (1, 1, 4)
    assert [json.loads(line)["ran"] for line in history.read_text().splitlines()] == [5, 0, 1]


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(args, stdout=log.open("wb"), stderr=subprocess.STDOUT, start_new_session=True)


def _stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=5)


def _wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def test_reproduce_on_a_separately_started_scheduler_and_worker(tmp_path):
    scheduler_file = tmp_path / "scheduler.json"
    scheduler = _start([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                        "--scheduler-file", str(scheduler_file)], tmp_path / "scheduler.log")  # fmt: skip
    worker = None
    try:
        _wait_for(scheduler_file.exists, 60, "the scheduler file")
        address = json.loads(scheduler_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker_args = ["--nworkers", "1", "--nthreads", "1", "--no-dashboard", "--local-directory", str(tmp_path / "w")]
        worker = _start([str(BIN / "dask"), "worker", address, *worker_args], tmp_path / "worker.log")
        out = tmp_path / "report"
        status = main(["reproduce", "--quick", "--parts", "simulations", "--weights", "paper-temporal",
                       "--scheduler", address, "--out", str(out), "--no-progress"])  # fmt: skip
        assert status == 0
        rows = CaseStore(out / "cases").read()
        assert len(rows) == 6 + 4 * 3 + 1 and (rows["status"] != "failed").all()
        worker_pids = {p.pid for p in psutil.Process(worker.pid).children(recursive=True)}
        assert {int(w.split(":")[1]) for w in rows["worker"]} <= worker_pids  # computed by the separate worker
        history = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
        assert history[-1]["scheduler"] == address and history[-1]["ran"] == len(rows)
        report = (out / "report.md").read_text()
        assert "## Table 2, weights `paper-temporal`" in report and "## The weights question" in report
        assert len(pd.read_csv(out / "table2-paper-temporal.csv")) == len(TABLE2)
        for name in ("fig5", "fig6", "fig7"):
            assert (out / f"{name}-paper-temporal.png").stat().st_size > 10_000
    finally:
        if worker is not None:
            _stop(worker)
        _stop(scheduler)


def test_reproduce_killed_midway_resumes_without_redoing_finished_cases(tmp_path):
    out = tmp_path / "report"
    command = [str(BIN / "pm3opt"), "reproduce", "--quick", "--parts", "simulations", "--weights", "paper-rigid",
               "--workers", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    total = 6 + 4 * 3 + 1
    first = _start(command, tmp_path / "first.log")
    children: list[psutil.Process] = []
    try:
        parts = out / "cases"
        _wait_for(lambda: len(list(parts.glob("part-*.parquet"))) >= 2 or first.poll() is not None, 120, "stored rows")
        assert first.poll() is None, "the run finished before it could be interrupted"
        children = psutil.Process(first.pid).children(recursive=True)
        first.send_signal(signal.SIGKILL)  # no chance to clean up: only whole part files may remain
        first.wait(timeout=10)
    finally:
        for child in children:
            if child.is_running():
                child.kill()
        _stop(first)
    done_before = set(CaseStore(out / "cases").read()["case_id"])
    assert 0 < len(done_before) < total
    parts_before = set((out / "cases").glob("part-*.parquet"))
    second = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr
    assert f"{len(done_before)} already stored (skipped), {total - len(done_before)} to run" in second.stderr
    new_parts = set((out / "cases").glob("part-*.parquet")) - parts_before
    rerun = set(pd.concat([pd.read_parquet(p) for p in new_parts])["case_id"])
    assert not rerun & done_before  # nothing finished was redone
    assert rerun | done_before == set(CaseStore(out / "cases").read()["case_id"])
    assert len(rerun | done_before) == total
    history = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert history[-1]["skipped"] == len(done_before) and history[-1]["remaining"] == 0


def test_reproduce_rejects_bad_options_in_one_line(tmp_path, capsys):
    assert main(["reproduce", "--solver", "nope", "--out", str(tmp_path)]) == 2
    assert main(["reproduce", "--workers", "0", "--out", str(tmp_path)]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 2 and "unknown solver 'nope'" in errors[0] and "--workers" in errors[1]
