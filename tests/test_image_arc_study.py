"""The held-out image-arc study (benchmarks/image_arc_study.py): its seeded motions and its pooling."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import image_arc_study as study


@pytest.mark.parametrize(("seed", "n_frames", "interval"), [(5000, 60, 0.5), (5104, 40, 3.0), (7, 120, 0.5)])
def test_a_seeded_motion_has_about_the_asked_rotation_and_is_reproducible(seed, n_frames, interval):
    motion = study.seeded_motion(seed, n_frames, interval)
    again = study.seeded_motion(seed, n_frames, interval)
    target = motion.params["rotation_rms_target_deg"]
    assert 2.5 <= target <= 3.5
    assert motion.rotation_rms_deg == pytest.approx(target, rel=0.02)  # 3D angle RMS of the matrices
    for a, b in ((motion.rotations, again.rotations), (motion.translations_mm, again.translations_mm),
                 (motion.gantry_deg, again.gantry_deg)):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    assert np.allclose(np.diff(motion.time_s), interval)
    step = np.diff(motion.gantry_deg) % 360.0
    assert np.allclose(step, 6.0 * interval)
    ranges = np.ptp(motion.translations_mm, axis=0)
    assert np.all(ranges <= 1.2 * np.array([1.5, 5.0, 12.0]) + 1e-9)
    assert ranges[2] > 0.5 * 0.8 * 12.0  # the sampled si breathing spans most of its range


def test_seeds_give_different_motions_and_the_rotation_follows_the_breathing():
    a, b = study.seeded_motion(5000, 60, 0.5), study.seeded_motion(5001, 60, 0.5)
    assert not np.allclose(a.rotations, b.rotations)
    assert a.params["start_gantry_deg"] != b.params["start_gantry_deg"]
    # Each angle is a mix of the si breathing now and lagged: regressing it on the two explains it exactly.
    from pm3opt.so3 import angles_deg_from_matrix

    angles = angles_deg_from_matrix(a.rotations)
    p = a.params
    si = [study._si_about_mean(a.time_s - lag, p["ranges_mm"][2], p["period_s"], p["phase_s"]) for lag in p["lag_s"]]
    now = study._si_about_mean(a.time_s, p["ranges_mm"][2], p["period_s"], p["phase_s"])
    for axis in range(3):
        basis = np.stack([now, si[axis]], axis=1)
        coef, *_ = np.linalg.lstsq(basis, angles[:, axis], rcond=None)
        assert np.allclose(basis @ coef, angles[:, axis], atol=1e-9)


def test_the_study_refuses_seeds_used_for_choices():
    with pytest.raises(SystemExit) as exc:
        study.main(["--arcs", "2", "--first-seed", "99"])  # 100 is a tuning image arc's seed
    assert exc.value.code == 2


def _row(err: np.ndarray, sd: float, rot: float, true: float, bound: float) -> dict:
    cell = {"rot_rms_deg": rot, "rms_3d_mm": 0.5}
    row = {s: dict(cell) for s in study.STUDY_SETTINGS}
    frames = {"err": err, "sd": np.full_like(err, sd), "laplace": np.full_like(err, 2 * sd)}
    return {**row, "true_rms_deg": true, "bound_deg": bound, "noise_px": 1.0, "case": "x",
            "_frames": {s: frames for s in study.SD_SETTINGS}}  # fmt: skip


def test_coverage_is_pooled_over_the_frames_of_all_arcs_and_summaries_count_skill():
    # Arc 1: 10 frames, 9 within 2 sd; arc 2: 30 frames, all within: pooled 39 of 40, per arc 90 and 100 %.
    e1 = np.full((10, 6), 0.1)
    e1[0] = 5.0
    rows = [_row(e1, 1.0, 2.0, 3.0, 4.0), _row(np.full((30, 6), 0.1), 1.0, 3.5, 3.0, 2.0)]
    cov = study.pooled_coverage(rows, "statistical", "sd")
    assert cov["frames"] == 40
    assert cov["pooled"] == pytest.approx([100 * 39 / 40] * 6)
    assert cov["arc_min"] == pytest.approx([90.0] * 6) and cov["arc_max"] == pytest.approx([100.0] * 6)
    summary = {(r["group"], r["setting"]): r for r in study.summary_rows({"g": rows})}
    s = summary[("g", "statistical")]
    assert s["skill"] == 1 and s["arcs"] == 2  # 2.0 < 3.0 has skill, 3.5 > 3.0 has not
    assert s["mean_over_bound"] == pytest.approx((0.5 + 1.75) / 2) and s["max_over_bound"] == pytest.approx(1.75)
    assert s["within_1p5_bound"] == 1


@pytest.mark.slow
def test_a_six_frame_arc_runs_end_to_end(tmp_path, capsys):
    groups = study.run_study(1, 5000, tmp_path, spacings=((6, 0.5, 0),))
    assert set(groups) == {"0.5 s, first pass", "0.5 s, second pass"}
    for rows in groups.values():
        (row,) = rows
        assert row["true_rms_deg"] > 0 and row["bound_deg"] > 0
        for setting in study.STUDY_SETTINGS:
            assert np.isfinite(row[setting]["rot_rms_deg"]) and np.isfinite(row[setting]["rms_3d_mm"])
        assert row["_frames"]["statistical"]["err"].shape == (6, 6)
    study.print_arcs(groups)
    study.print_summary(groups)
    study.print_coverage(groups)
    study.print_diagnosis(groups)
    study.plot(tmp_path / "f.png", groups)
    assert (tmp_path / "f.png").stat().st_size > 0
    assert "0.5 s, second pass" in capsys.readouterr().out


def test_tuning_runs_use_only_the_reserved_seeds_and_held_out_runs_never_them():
    assert study.check_seeds(10, 300, tuning=True) is None  # 300-309 and 400-409
    assert study.check_seeds(10, 5000, tuning=False) is None
    assert study.check_seeds(10, 5000, tuning=True)  # held-out seeds refused for tuning
    assert study.check_seeds(10, 100, tuning=True)  # the old tuning arcs' and harness seeds too
    assert study.check_seeds(10, 300, tuning=False)  # tuning seeds refused for a held-out report
    assert study.check_seeds(10, 395, tuning=True)  # 0.5 s arcs would run into the 3 s range's end: 495-504
    assert study.check_seeds(0, 5000, tuning=False)
    with pytest.raises(SystemExit):
        study.main(["--tuning", "--first-seed", "5000", "--arcs", "1"])
