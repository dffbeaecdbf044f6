"""KIM log import and the real-data formulation variants (pm3opt.kim, pm3opt.variants).

The KIM files used here are copies, under their MIT licence, in ``pm3opt/data/kim``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pm3opt import variants as V
from pm3opt.cli import main
from pm3opt.errors import InputError
from pm3opt.io import read_detections, read_reference, read_trajectory
from pm3opt.kim import (
    KIM_GEOMETRY_PATH,
    import_kim,
    match_markers,
    merge_kim_logs,
    read_kim_coords,
    read_kim_log,
)
from pm3opt.pm3 import solve_pm3
from pm3opt.problem import Problem
from pm3opt.simulate import simulate

DATA = Path(__file__).resolve().parent.parent / "pm3opt" / "data" / "kim"
CASES = ["Large_SI", "Static_vert-3_Long-4_lat-5"]
LOG = "MarkerLocationsGA_CouchShift_0.txt"


def _raw(case: str) -> Path:
    return DATA / "raw" / case / LOG


# ---------------------------------------------------------------------------- import
@pytest.mark.parametrize("case", CASES)
def test_import_reproduces_converted_case(case: str, tmp_path: Path) -> None:
    out = tmp_path / case
    result = import_kim([_raw(case)], DATA / "raw" / "co-ords.txt", out)
    ref = DATA / "varian" / case
    mine = read_detections(out / "detections.csv", 3)
    theirs = read_detections(ref / "detections.csv", 3)
    assert np.array_equal(mine.frame, theirs.frame)
    assert np.array_equal(mine.pixels, theirs.pixels)  # integer pixels, exact
    assert np.array_equal(mine.time_s, theirs.time_s)
    # The converted files round the gantry to 2 and the scores to 4 decimals.
    assert np.max(np.abs(mine.gantry_deg - theirs.gantry_deg)) < 1e-9
    assert np.max(np.abs(mine.kv_source_deg - theirs.kv_source_deg)) < 1e-9
    assert np.max(np.abs(mine.extra["correlation"] - theirs.extra["correlation"])) <= 5e-5 + 1e-12
    assert np.array_equal(mine.extra["kim_frame"], theirs.extra["kim_frame"])
    assert np.array_equal(mine.extra["segment"], theirs.extra["segment"])
    kim_mine = read_trajectory(out / "kim_trajectory.csv").points_mm
    kim_theirs = read_trajectory(ref / "kim_trajectory.csv").points_mm
    assert np.max(np.abs(kim_mine - kim_theirs)) <= 5e-5 + 1e-12  # 4 decimals in the converted file
    assert np.allclose(read_reference(out / "reference.csv").points_mm, read_reference(ref / "reference.csv").points_mm)
    assert (out / "geometry.toml").read_text().startswith("sad_mm = 1000.0")
    info = (ref / "case_info.json").read_text()
    assert f'"shape_mismatch_mm": {result.summary["shape_mismatch_mm"]:.3f}' in info


def test_imported_geometry_reprojects_kim_estimate(tmp_path: Path) -> None:
    """KIM's 3D estimate lies on the rays of its own 2D detections (README: <= 3.2e-4 px)."""
    import_kim([_raw("Large_SI")], DATA / "raw" / "co-ords.txt", tmp_path)
    problem = Problem.from_files(tmp_path / "geometry.toml", tmp_path / "reference.csv", tmp_path / "detections.csv")
    kim = read_trajectory(tmp_path / "kim_trajectory.csv").points_mm
    pixels = problem.geometry.project(kim, problem.kv_source_deg[:, None])  # type: ignore[union-attr]
    # kim_trajectory.csv is written exactly, so the residual is the fit's own (well under 1e-3 px).
    assert np.max(np.abs(pixels - problem.pixels)) < 1e-3


def test_import_kim_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    status = main(["import-kim", "--log", str(_raw("Static_vert-3_Long-4_lat-5")),
                   "--coords", str(DATA / "raw" / "co-ords.txt"), "--out", str(out)])  # fmt: skip
    assert status == 0
    for name in ("geometry.toml", "reference.csv", "detections.csv", "kim_trajectory.csv", "kim_import.json"):
        assert (out / name).is_file()
    capsys.readouterr()
    status = main(["import-kim", "--log", str(tmp_path / "missing.txt"),
                   "--coords", str(DATA / "raw" / "co-ords.txt"), "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) == 1 and "missing.txt: file not found" in err[0]


def _write_log(path: Path, rows: list[str]) -> Path:
    header = open(_raw("Static_vert-3_Long-4_lat-5"), encoding="utf-8").readline()
    path.write_text(header + "".join(r + "\n" for r in rows), encoding="utf-8")
    return path


def _rows(count: int, skip: int = 0) -> list[str]:
    with open(_raw("Static_vert-3_Long-4_lat-5"), encoding="utf-8") as handle:
        return [line.rstrip("\n") for line in handle.readlines()[1 + skip : 1 + skip + count]]


def test_log_errors_name_file_and_row(tmp_path: Path) -> None:
    rows = _rows(3)
    with pytest.raises(InputError, match=r"bad\.txt: row 3: Time \(sec\)"):
        read_kim_log(_write_log(tmp_path / "bad.txt", [rows[0], rows[0]]))
    broken = rows[1].split(",")
    broken[13] = " abc"
    with pytest.raises(InputError, match=r"nan\.txt: row 3: column Marker_0_Y is not a number"):
        read_kim_log(_write_log(tmp_path / "nan.txt", [rows[0], ",".join(broken)]))
    (tmp_path / "other.txt").write_text("a, b, c\n1, 2, 3\n")
    with pytest.raises(InputError, match=r"missing column.*Frame No"):
        read_kim_log(tmp_path / "other.txt")
    with pytest.raises(InputError, match="only a header"):
        read_kim_log(_write_log(tmp_path / "empty.txt", []))


def test_merge_segments_sorts_by_time(tmp_path: Path) -> None:
    first = read_kim_log(_write_log(tmp_path / "a.txt", _rows(4)), segment=0)
    second = read_kim_log(_write_log(tmp_path / "b.txt", _rows(4, skip=4)), segment=1)
    merged = merge_kim_logs([second, first])
    assert np.all(np.diff(merged.time_s) > 0)
    assert merged.segment.tolist() == [0, 0, 0, 0, 1, 1, 1, 1]
    with pytest.raises(InputError, match=r"a\.txt and a\.txt both have a frame at time"):
        merge_kim_logs([first, first], ["a.txt", "a.txt"])


def test_coords_axes_and_marker_matching(tmp_path: Path) -> None:
    (tmp_path / "c.txt").write_text("1 2 3\n-1 0 2\n0 -3 1\n0.5 1 1\n")
    planned = read_kim_coords(tmp_path / "c.txt")
    assert np.allclose(planned[0], [5.0, -10.0, 20.0])  # lr = 10 dx, ap = -10 dy, si = 10 dz
    rng = np.random.default_rng(3)
    kim = planned[[2, 0, 1]][None] + rng.normal(0, 0.1, (50, 3, 3)) + np.array([3.0, -2.0, 8.0])
    order, mismatch = match_markers(planned, kim)
    assert order.tolist() == [2, 0, 1]
    assert mismatch < 0.5
    (tmp_path / "short.txt").write_text("1 2 3\n0 0 0\n")
    with pytest.raises(InputError, match=r"short\.txt: expected at least 3 marker rows"):
        read_kim_coords(tmp_path / "short.txt")


# ---------------------------------------------------------------------------- variants
def _case(name: str) -> tuple[Problem, np.ndarray, np.ndarray, np.ndarray]:
    folder = DATA / "varian" / name
    problem = Problem.from_files(folder / "geometry.toml", folder / "reference.csv", folder / "detections.csv")
    corr = read_detections(folder / "detections.csv", 3).extra["correlation"]
    kim = read_trajectory(folder / "kim_trajectory.csv").points_mm
    truth = read_trajectory(folder / "robot_truth.csv").points_mm
    return problem, corr, kim, truth


def _rms(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((estimate - truth) ** 2, axis=-1))))


def test_weight_transforms() -> None:
    problem = simulate("TM", noise_mm=0.388, seed=0).problem
    assert problem.is_paper_objective
    assert np.allclose(V.si_weak_temporal(problem, 0.1).temporal_axis_weights, [1, 1, 0.1])
    even = V.time_aware_intervals(problem)  # even spacing: the paper's term
    assert even.is_paper_objective
    t = problem.time_s.copy()
    t[10:] += 30.0  # a 30 s pause
    uneven = V.time_aware_intervals(Problem.from_arrays(problem.reference_mm, problem.sources_mm,
                                                        problem.directions, t))  # fmt: skip
    dt = np.diff(t)
    assert np.allclose(uneven.interval_weights, np.median(dt) / dt)
    assert uneven.interval_weights[9] < 0.1
    corr = np.full(problem.mask.shape, 0.9)
    corr[3, 1] = 0.2
    weighted = V.correlation_weights(problem, corr, threshold=0.5)
    assert weighted.data_weights[3, 1] == 0 and np.sum(weighted.data_weights == 0) == np.sum(~problem.mask) + 1
    with pytest.raises(InputError, match="si_fraction"):
        V.si_weak_temporal(problem, 2.0)
    with pytest.raises(InputError, match="rejects every detection"):
        V.correlation_weights(problem, np.zeros(problem.mask.shape))


def _gaussian_problem(seed: int = 0) -> tuple[Problem, np.ndarray, np.ndarray, np.ndarray]:
    """Points y_k = x + T_k with T_k ~ N(mu, Sigma) (si-ap correlated), rays through y_k + noise."""
    rng = np.random.default_rng(seed)
    n_frames = 1500
    x = np.array([[-10.0, 5.0, 8.0], [12.0, -6.0, 2.0], [-3.0, 4.0, -12.0]])
    mu = np.array([1.0, -2.0, 3.0])
    sigma = np.array([[0.5, 0.3, 0.8], [0.3, 2.0, 2.5], [0.8, 2.5, 9.0]])
    translations = rng.multivariate_normal(mu, sigma, size=n_frames)
    phi = np.radians(np.linspace(0, 360, n_frames))
    sources = 1000.0 * np.stack([np.sin(phi), np.cos(phi), np.zeros_like(phi)], axis=1)
    observed = x[None] + translations[:, None, :] + rng.normal(0, 0.2, (n_frames, 3, 3))
    directions = observed - sources[:, None, :]
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    problem = Problem.from_arrays(x, sources, directions, np.arange(n_frames) * 0.2, temporal_weight=0.0)
    return problem, translations, mu, sigma


def test_motion_prior_recovers_gaussian() -> None:
    problem, _, mu, sigma = _gaussian_problem()
    prior = V.estimate_motion_prior(problem)
    # Per point: mean x_i + mu and covariance Sigma (1500 samples: a few % sampling error).
    assert np.max(np.abs(prior.mean_mm - (problem.reference_mm + mu))) < 0.3
    assert np.max(np.abs(prior.covariance_mm2 - sigma)) < 0.15 * np.max(sigma)
    # Only Sigma + sigma^2 I is identifiable from one ray per point and frame (the noise of
    # 0.2 mm adds to the variance across the ray); the sum matches along si.
    total_si = prior.covariance_mm2[:, 2, 2] + prior.noise_mm**2
    assert np.all(np.abs(total_si - (sigma[2, 2] + 0.2**2)) < 0.1 * sigma[2, 2])


def test_prior_ystep_and_pm3_are_minimisers() -> None:
    problem, _, _, _ = _gaussian_problem(1)
    problem = V.time_aware_intervals(problem.with_weights(temporal_weight=0.1, rigid_weight=1.0))
    prior = V.estimate_motion_prior(problem, iterations=20)
    rng = np.random.default_rng(5)
    n_frames = problem.n_frames
    rotations = np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy()
    translations = rng.normal(0, 1, (n_frames, 3))
    y = V.PriorYStep(problem, prior).solve(rotations, translations)
    base = V.prior_objective_terms(problem, prior, y, rotations, translations)["objective"]
    for _ in range(3):  # a convex quadratic: any step from the minimiser increases it
        step = rng.normal(0, 1e-3, y.shape)
        assert V.prior_objective_terms(problem, prior, y + step, rotations, translations)["objective"] > base
    t = V.prior_pm3_translations(problem, prior)
    pts = problem.reference_mm[None] + t[:, None, :]
    value = V.prior_objective_terms(problem, prior, pts, rotations, t)
    for _ in range(3):
        dt = rng.normal(0, 1e-3, t.shape)
        moved = V.prior_objective_terms(problem, prior, pts + dt[:, None, :], rotations, t + dt)
        # Translation-only objective: data + w_t temporal + prior (rigid term is zero there).
        assert (moved["data"] + problem.temporal_weight * moved["temporal"] + moved["prior"]
                > value["data"] + problem.temporal_weight * value["temporal"] + value["prior"])  # fmt: skip


def test_motion_prior_alternation_is_monotone() -> None:
    sim = simulate("TRM", noise_mm=0.388, seed=2)
    result = V.solve_motion_prior(sim.problem.with_weights(temporal_weight=0.1, rigid_weight=1.0))
    history = result.objective_history
    assert result.converged
    assert np.all(np.diff(history) <= 1e-9 * np.abs(history[:-1]))


def test_robust_reweighting_rejects_a_spike() -> None:
    sim = simulate("TM", noise_mm=0.22, seed=4, n_frames=60, interval_s=0.5)
    p = sim.problem
    directions = p.directions.copy()
    # Move the ray of point 2 in frame 30 by about 30 mm at the isocentre (a detection spike).
    moved = directions[30, 2] + np.array([0.0, 0.0, 0.03])
    directions[30, 2] = moved / np.linalg.norm(moved)
    spiked = Problem.from_arrays(p.reference_mm, p.sources_mm, directions, p.time_s, temporal_weight=1.0)
    plain = solve_pm3(spiked)
    robust = V.robust_reweighting(spiked, solve_pm3, loss="cauchy", iterations=3)
    weights = robust.info["data_weights"]
    assert weights[30, 2] < 0.05
    assert np.argmin(weights) == np.ravel_multi_index((30, 2), weights.shape)
    assert np.median(weights) > 0.8
    err_plain = _rms(plain.points_mm[30], sim.truth_points_mm[30])
    err_robust = _rms(robust.points_mm[30], sim.truth_points_mm[30])
    assert err_robust < 0.5 * err_plain


def test_real_data_setting_beats_kim_on_packaged_cases() -> None:
    """The recommended setting against KIM's own estimate on the same 2D detections."""
    for name in CASES:
        problem, _, kim, truth = _case(name)
        result = V.solve_real_data(problem)
        ours, theirs = _rms(result.points_mm, truth), _rms(kim, truth)
        assert ours < theirs, (name, ours, theirs)
    with pytest.raises(InputError, match="unknown setting"):
        V.solve_real_data(problem, temporal=1.0)


def test_kim_geometry_ships_with_package() -> None:
    assert KIM_GEOMETRY_PATH.is_file()
    assert (DATA / "LICENSE-KIM-QA-Analysis.md").read_text().startswith("MIT License")


def test_prior_options_fixed_noise_and_shared_covariance() -> None:
    problem, _, _, sigma = _gaussian_problem(2)
    fixed = V.estimate_motion_prior(problem, noise_mm=0.2, shared_covariance=True)
    assert fixed.noise_mm == pytest.approx(0.2)
    assert np.allclose(fixed.covariance_mm2, fixed.covariance_mm2[0])  # one Sigma for every point
    assert np.max(np.abs(fixed.covariance_mm2[0] - sigma)) < 0.15 * np.max(sigma)
    with pytest.raises(InputError, match="noise_mm must be positive"):
        V.estimate_motion_prior(problem, noise_mm=0.0)
    with pytest.raises(InputError, match="the motion prior has 3 points, the problem 4"):
        V.prior_pm3_translations(simulate("TM").problem, fixed)


def test_robust_scale_floor_keeps_exact_detections() -> None:
    """Without noise the residuals are tiny; the 0.1 mm floor stops them being called outliers."""
    from pm3opt.alternation import solve_alternation

    problem = simulate("RM-lr", noise_mm=0.0, seed=0).problem
    robust = V.robust_reweighting(problem, solve_alternation, iterations=1)
    assert robust.info["robust_scale_mm"] == pytest.approx(0.1)
    assert robust.info["downweighted"] == 0
