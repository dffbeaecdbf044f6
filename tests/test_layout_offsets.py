"""The statistical model's layout offsets: the true marker layout's difference from the plan."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from pm3opt.errors import InputError
from pm3opt.simulate import simulate
from pm3opt.so3 import hat
from pm3opt.statistical import (
    LAYOUT_SD_MM,
    StatisticalSettings,
    estimate_layout_offsets,
    fit_model,
    layout_gauge_basis,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from rotation_model_tuning import layout_error_mm, with_layout_error

LAYOUT = StatisticalSettings(layout_sd_mm=LAYOUT_SD_MM)


def _in_gauge(x: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    basis = layout_gauge_basis(x)
    return (basis @ (basis.T @ offsets.ravel())).reshape(x.shape)


def _gauge_residual(x: np.ndarray, offsets: np.ndarray) -> float:
    """Largest net translation or (first-order) net rotation of the offsets."""
    net = offsets.sum(axis=0)
    turn = np.einsum("iab,ib->a", hat(x - x.mean(axis=0)), offsets)
    return float(max(np.abs(net).max(), np.abs(turn).max()))


def _mismatched(noise_mm: float, seed: int, n_frames: int = 40):
    sim = simulate("TRM", noise_mm=noise_mm, seed=seed, n_frames=n_frames)
    x = sim.problem.reference_mm
    problem, points = with_layout_error(
        sim.geometry, x, sim.problem, sim.truth_rotations, sim.truth_translations_mm,
        noise_mm / sim.geometry.pixel_mm, seed,
    )  # fmt: skip
    return sim, problem, points, layout_error_mm(x, seed)


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


@pytest.mark.parametrize("n_points", [3, 4, 6])
def test_gauge_basis_spans_the_shape_changes(n_points):
    """3n - 7 directions, orthonormal, none of them a net translation, rotation or change of size."""
    x = np.random.default_rng(n_points).normal(scale=10.0, size=(n_points, 3))
    basis = layout_gauge_basis(x)
    assert basis.shape == (3 * n_points, 3 * n_points - 7)
    np.testing.assert_allclose(basis.T @ basis, np.eye(basis.shape[1]), atol=1e-12)
    for column in basis.T:
        assert _gauge_residual(x, column.reshape(n_points, 3)) < 1e-12
        assert abs(np.sum((x - x.mean(axis=0)) * column.reshape(n_points, 3))) < 1e-12


def test_exact_layout_and_exact_rays_give_no_offsets():
    """Simulation I with the true layout: the offsets stay zero and the fit stays exact."""
    sim = simulate("RM-all", seed=3, n_frames=30)
    fit = fit_model(sim.problem, "statistical", settings=LAYOUT)
    offsets = np.array(fit.info["layout_offsets_mm"])
    assert np.abs(offsets).max() < 1e-4  # mm (the prior sd is 0.2 mm): round 1's poses are not read as a layout
    assert _rms(fit.result.points_mm, sim.truth_points_mm) < 0.01


def test_offsets_from_the_true_poses_are_the_true_layout_error():
    """Exact rays of a layout off the plan within the gauge, from the true poses: the estimate recovers
    it, whether each frame's pose is free or held by a pose prior; a prior sd shrinks it."""
    from dataclasses import replace

    sim = simulate("TRM", seed=21, n_frames=24)
    x, p = sim.problem.reference_mm, sim.problem
    truth = _in_gauge(x, layout_error_mm(x, 21))
    points = np.einsum("kab,ib->kia", sim.truth_rotations, x + truth) + sim.truth_translations_mm[:, None]
    pixels = sim.geometry.project(points, p.kv_source_deg[:, None])
    problem = type(p).from_detections(sim.geometry, x, pixels, p.time_s, p.kv_source_deg - sim.geometry.kv_offset_deg)
    some = fit_model(problem, "paper-rigid", solver="fast").result  # a Result of this arc, its poses replaced:
    at_truth = replace(some, rotations=sim.truth_rotations, translations_mm=sim.truth_translations_mm)
    for precision in (None, np.eye(6)):
        found = estimate_layout_offsets(problem, at_truth, 1e-3, 1e3, pose_precision=precision)
        np.testing.assert_allclose(found, truth, atol=1e-6)
        assert _gauge_residual(x, found) < 1e-9
    shrunk = estimate_layout_offsets(problem, at_truth, 0.3, 0.1)
    assert 0.0 < np.linalg.norm(shrunk) < np.linalg.norm(truth)


def test_offsets_recover_a_true_layout_mismatch():
    """Nearly exact rays of markers 0.25 mm per coordinate off the plan: the offsets find the mismatch,
    and the fitted points follow the true markers closer than with the plan's layout taken as exact (the
    size error, outside the gauge, stays)."""
    _, problem, points, truth = _mismatched(0.02, seed=22)
    with_offsets = fit_model(problem, "statistical", settings=LAYOUT)
    without = fit_model(problem, "statistical", settings=StatisticalSettings(layout_sd_mm=0.0))
    found = np.array(with_offsets.info["layout_offsets_mm"])
    wanted = _in_gauge(problem.reference_mm, truth)  # the layout's size is the plan's (the gauge)
    assert _rms(found, wanted) < 0.3 * _rms(np.zeros_like(wanted), wanted)
    assert _rms(with_offsets.result.points_mm, points) < 0.7 * _rms(without.result.points_mm, points)
    assert np.abs(np.array(without.info["layout_offsets_mm"])).max() == 0.0


def test_every_formulation_agrees_on_the_final_problem_with_offsets():
    """The final problem's reference is the plan plus the offsets; fast, alternation, QP alternation and
    IPOPT reach the same optimum at 1e-9 from the model's solution."""
    from formulations.ipopt_joint import solve_ipopt
    from formulations.qp_ystep import solve_qp_alternation
    from pm3opt.alternation import solve_alternation
    from pm3opt.fast import solve_fast

    _, problem, _, _ = _mismatched(0.388, seed=23, n_frames=24)
    fit = fit_model(problem, "statistical", settings=LAYOUT)
    offsets = np.array(fit.info["layout_offsets_mm"])
    assert np.abs(offsets).max() > 1e-3  # the offsets are in the final problem
    np.testing.assert_allclose(fit.problem.reference_mm[: problem.n_points], problem.reference_mm + offsets)
    full = fit.solution
    for solve in (solve_fast, solve_alternation, solve_qp_alternation, solve_ipopt):
        again = solve(fit.problem, initial=full)
        assert again.objective == pytest.approx(full.objective, rel=1e-9), solve.__name__


def test_the_default_takes_the_plan_as_exact():
    """Off by default (it did not pay on the acceptance cases): the final problem has the plan's layout."""
    _, problem, _, _ = _mismatched(0.388, seed=24, n_frames=20)
    fit = fit_model(problem, "statistical")
    assert StatisticalSettings().layout_sd_mm == 0.0
    np.testing.assert_array_equal(fit.problem.reference_mm[: problem.n_points], problem.reference_mm)
    assert not np.any(fit.info["layout_offsets_mm"])


def test_layout_sd_must_not_be_negative():
    with pytest.raises(InputError, match="layout_sd_mm"):
        StatisticalSettings(layout_sd_mm=-0.1)
