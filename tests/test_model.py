"""The Cramér–Rao bound, the statistical model and the per-frame uncertainty."""

from __future__ import annotations

import numpy as np
import pytest

from pm3opt.alternation import solve_alternation
from pm3opt.bound import pose_bound, pose_fisher_information
from pm3opt.errors import InputError
from pm3opt.geometry import Geometry
from pm3opt.problem import objective_terms
from pm3opt.simulate import simulate
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM
from pm3opt.statistical import (
    MODEL_NAMES,
    N_VIRTUAL,
    StatisticalSettings,
    estimate_pose_gaussian,
    fit_model,
)
from pm3opt.uncertainty import block_tridiagonal_inverse_diagonal


def _arc_bound(noise_px: float, n_frames: int = 36):
    phi = np.arange(n_frames) * (360.0 / n_frames)
    rotations = np.broadcast_to(np.eye(3), (n_frames, 3, 3))
    return pose_bound(Geometry(), TWO_MARKER_REFERENCE_MM, rotations, np.zeros((n_frames, 3)), phi, noise_px)


def _rotation_rms_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    cos = (np.einsum("kab,kab->k", estimate, truth) - 1.0) / 2.0
    return float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) ** 2)))


def test_bound_two_markers_at_0p3px_matches_formulation():
    """The design figures: two 10 mm markers ~14 mm apart, 0.3 px: ~1 deg rotation, 5-8 mm along the beam.

    Measured over a full turn: median 1.07 deg (0.78-1.95), depth median 7.9 mm (6.1-8.9):
    the bounds below leave room for the spread over angles, not for another order of size.
    """
    summary = _arc_bound(0.3).summary()
    assert 0.8 < summary["rotation_3d_deg_median"] < 1.4
    assert 5.0 < summary["along_beam_mm_median"] < 9.0
    assert summary["sd_t_si_mm_median"] < 0.1  # the lateral (si) position: hundredths of a mm


def test_bound_scales_linearly_with_noise():
    low, high = _arc_bound(0.3), _arc_bound(1.0)
    np.testing.assert_allclose(high.sd, low.sd * (1.0 / 0.3), rtol=1e-9)
    assert 3.0 < high.summary()["rotation_3d_deg_median"] < 4.5  # FORMULATION: 3.2 deg at 1 px


def test_posterior_bound_is_below_the_crb():
    prior = np.diag([1e2, 1e2, 1e2, 0.1, 0.1, 0.1])
    crb = _arc_bound(0.3)
    phi = np.arange(36) * 10.0
    post = pose_bound(
        Geometry(), TWO_MARKER_REFERENCE_MM, np.broadcast_to(np.eye(3), (36, 3, 3)), np.zeros((36, 3)), phi, 0.3,
        prior_information=prior,
    )  # fmt: skip
    assert np.all(post.sd <= crb.sd + 1e-12)
    assert np.all(post.along_beam_mm < crb.along_beam_mm)


def test_bound_with_two_points_is_infinite():
    mask = np.array([[True, True, False, False]])
    b = pose_bound(Geometry(), TWO_MARKER_REFERENCE_MM, np.eye(3)[None], np.zeros((1, 3)), [0.0], 0.3, mask=mask)
    assert np.isinf(b.rotation_3d_deg[0])


def test_bound_rejects_bad_noise():
    with pytest.raises(InputError, match="noise_px"):
        pose_fisher_information(Geometry(), TWO_MARKER_REFERENCE_MM, np.eye(3)[None], np.zeros((1, 3)), [0.0], 0.0)


def test_selected_inversion_matches_dense_inverse():
    rng = np.random.default_rng(3)
    n_frames, m = 7, 5
    upper = rng.normal(size=(n_frames - 1, m, m)) * 0.3
    diagonal = np.empty((n_frames, m, m))
    for k in range(n_frames):
        a = rng.normal(size=(m, m))
        diagonal[k] = a @ a.T + 4.0 * m * np.eye(m)
    dense = np.zeros((n_frames * m, n_frames * m))
    for k in range(n_frames):
        dense[k * m : (k + 1) * m, k * m : (k + 1) * m] = diagonal[k]
        if k < n_frames - 1:
            dense[k * m : (k + 1) * m, (k + 1) * m : (k + 2) * m] = upper[k]
            dense[(k + 1) * m : (k + 2) * m, k * m : (k + 1) * m] = upper[k].T
    inverse = np.linalg.inv(dense)
    blocks = block_tridiagonal_inverse_diagonal(diagonal, upper)
    for k in range(n_frames):
        np.testing.assert_allclose(blocks[k], inverse[k * m : (k + 1) * m, k * m : (k + 1) * m], atol=1e-12)


def test_em_recovers_the_noise_level():
    """sigma_d is the 2D noise divided by the magnification SID/SAD = 1.5 (within 10 %: 160 detections)."""
    sim = simulate("TM", noise_mm=0.388, seed=11)
    gaussian = estimate_pose_gaussian(sim.problem)
    assert gaussian.noise_mm == pytest.approx(0.388 / 1.5, rel=0.1)


def test_statistical_noise_free_trm_recovers_truth():
    sim = simulate("TRM", seed=5)
    fit = fit_model(sim.problem, "statistical")
    err = fit.result.points_mm - sim.truth_points_mm
    assert np.sqrt(np.mean(np.sum(err**2, axis=-1))) < 0.5
    assert _rotation_rms_deg(fit.result.rotations, sim.truth_rotations) < 0.05
    assert fit.result.points_mm.shape == sim.truth_points_mm.shape
    assert fit.problem.n_points == sim.problem.n_points + N_VIRTUAL


@pytest.mark.parametrize("scenario", ["RM-all", "RM-si"])
def test_statistical_fits_a_noise_free_rotation_exactly(scenario):
    """Simulation I, RM: the priors scale with sigma_d^2, so exact rays are fitted exactly."""
    sim = simulate(scenario, seed=3, n_frames=30)
    fit = fit_model(sim.problem, "statistical")
    err = fit.result.points_mm - sim.truth_points_mm
    assert np.sqrt(np.mean(np.sum(err**2, axis=-1))) < 0.01
    assert _rotation_rms_deg(fit.result.rotations, sim.truth_rotations) < 0.01
    assert fit.noise_mm < 1e-3


def test_frame_fit_noise_needs_redundant_frames():
    """Four points a frame: the per-frame residual estimates the noise; three: a rigid fit is exact (inf)."""
    from dataclasses import replace

    from pm3opt.fast import solve_fast
    from pm3opt.statistical import frame_fit_noise_mm

    sim = simulate("TRM", noise_mm=0.388, seed=13, n_frames=30)
    p = sim.problem
    assert frame_fit_noise_mm(p, solve_fast) == pytest.approx(0.388 / 1.5, rel=0.25)
    three = replace(
        p, reference_mm=p.reference_mm[:3], directions=p.directions[:, :3], mask=p.mask[:, :3],
        pixels=None if p.pixels is None else p.pixels[:, :3], data_weights=p.data_weights[:, :3],
    )  # fmt: skip
    assert frame_fit_noise_mm(three, solve_fast) == np.inf


def test_min_rigid_weight_must_be_positive():
    with pytest.raises(InputError, match="min_rigid_weight"):
        StatisticalSettings(min_rigid_weight=0.0)


def test_statistical_final_problem_is_solved_exactly():
    """The final problem is an ordinary Problem: its objective matches, the alternation agrees."""
    sim = simulate("TRM", noise_mm=0.388, seed=2, n_frames=20)
    fit = fit_model(sim.problem, "statistical")
    full = fit.solution
    terms = objective_terms(fit.problem, full.points_mm, full.rotations, full.translations_mm)
    assert terms["objective"] == pytest.approx(full.objective, rel=1e-12)
    again = solve_alternation(fit.problem, initial=full, tol=1e-12, max_iterations=20000)
    assert again.objective == pytest.approx(full.objective, rel=1e-9)


def test_statistical_has_rotation_skill_under_noise():
    """At sigma 0.22 mm the per-frame bound is 2.3 deg RMS; the model does better than that (1.5 deg)."""
    sim = simulate("TRM", noise_mm=0.22, seed=7)
    fit = fit_model(sim.problem, "statistical")
    bound = pose_bound(
        sim.geometry, sim.problem.reference_mm, sim.truth_rotations, sim.truth_translations_mm,
        sim.problem.kv_source_deg, 0.22 / sim.geometry.pixel_mm,
    )  # fmt: skip
    assert _rotation_rms_deg(fit.result.rotations, sim.truth_rotations) < bound.summary()["rotation_3d_deg_rms"]
    assert fit.pose_sd is not None and fit.pose_sd.shape == (sim.problem.n_frames, 6)
    assert np.all(np.isfinite(fit.pose_sd)) and np.all(fit.pose_sd > 0)


def test_paper_models_are_the_paper_objective():
    sim = simulate("TM", noise_mm=0.22, seed=1, n_frames=10)
    for name in ("paper-temporal", "paper-rigid"):
        fit = fit_model(sim.problem, name, solver="fast")
        assert fit.problem.is_paper_objective
        assert fit.problem.n_points == sim.problem.n_points


def test_unknown_model_is_an_input_error():
    sim = simulate("TM", n_frames=5)
    with pytest.raises(InputError, match="unknown model"):
        fit_model(sim.problem, "nonsense")
    assert "statistical" in MODEL_NAMES
    with pytest.raises(InputError, match="deformation_mm"):
        StatisticalSettings(deformation_mm=0.0)
