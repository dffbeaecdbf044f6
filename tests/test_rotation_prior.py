"""The statistical model's stationary rotation Gaussian: its terms, its EM, its AR(1) split, its effect."""

from __future__ import annotations

import numpy as np
import pytest

from pm3opt.problem import objective_terms
from pm3opt.simulate import simulate
from pm3opt.so3 import exp, log
from pm3opt.statistical import (
    RotationGaussian,
    StatisticalSettings,
    ar1_rotation_terms,
    estimate_pose_gaussian,
    estimate_rotation_gaussian,
    fit_model,
    statistical_problem,
)


def _rotation_rms_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(np.sum(log(np.einsum("kab,kcb->kac", estimate, truth)) ** 2, axis=1)))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lever_prior_is_the_pose_gaussian_plus_a_chordal_rotation_term(seed):
    """On rigid points the virtual points' priors are the pose Gaussian plus the chordal term.

    ``sigma^2 |c - m|^2_{Sigma^-1} + sigma^2 |R - R_bar|_F^2 / (2 s^2)``, exactly.
    """
    sim = simulate("TRM", noise_mm=0.388, seed=3, n_frames=6)
    gaussian = estimate_pose_gaussian(sim.problem)
    rng = np.random.default_rng(seed)
    rotation = RotationGaussian(exp(rng.normal(scale=0.05, size=3)), float(rng.uniform(1e-4, 1e-2)))
    final = statistical_problem(sim.problem, gaussian, StatisticalSettings(), rotation=rotation)
    rot = exp(rng.normal(scale=0.1, size=(6, 3)))
    t = rng.normal(scale=3.0, size=(6, 3))
    y = np.einsum("kab,ib->kia", rot, final.reference_mm) + t[:, None]
    centroid = y[:, sim.problem.n_points]
    noise2 = gaussian.noise_mm**2
    d = centroid - gaussian.mean_mm
    expected = noise2 * np.einsum("ka,ab,kb->", d, np.linalg.inv(gaussian.covariance_mm2), d)
    expected += noise2 * np.sum((rot - rotation.mean) ** 2) / (2.0 * rotation.variance_rad2)
    assert objective_terms(final, y, rot, t)["prior"] == pytest.approx(expected, rel=1e-10)
    assert np.all(np.linalg.eigvalsh(final.motion_prior_precision) >= -1e-12)


def test_rotation_em_recovers_the_spread_through_noise():
    """Rotations of spread 1 deg per axis seen with 3 deg noise per axis (3000 frames): s within 20 % (2.7 sd)."""
    rng = np.random.default_rng(5)
    n, s, noise = 3000, np.radians(1.0), np.radians(3.0)
    centre = exp(np.array([0.1, -0.2, 0.05]))
    true = np.einsum("kab,bc->kac", exp(rng.normal(scale=s, size=(n, 3))), centre)
    seen = np.einsum("kab,kbc->kac", exp(rng.normal(scale=noise, size=(n, 3))), true)
    cov = np.broadcast_to(noise**2 * np.eye(3), (n, 3, 3))
    vague = RotationGaussian(np.eye(3), 1e6)
    fit = estimate_rotation_gaussian(seen, cov, vague, floor_rad2=1e-10)
    assert np.sqrt(fit.variance_rad2) == pytest.approx(s, rel=0.2)
    assert np.degrees(np.linalg.norm(log(fit.mean @ centre.T))) < 0.5
    still = estimate_rotation_gaussian(np.einsum("kab,bc->kac", exp(rng.normal(scale=noise, size=(n, 3))), centre),
                                       cov, vague, floor_rad2=np.radians(0.02) ** 2)  # fmt: skip
    assert np.degrees(np.sqrt(still.variance_rad2)) < 0.5  # nothing but noise: a strong prior


def test_ar1_split_keeps_a_smooth_rotation_and_pins_a_jittering_one():
    rotation = RotationGaussian(np.eye(3), 1e-2)
    walk, stationary = ar1_rotation_terms(1e-6, rotation)  # steps tiny against the spread: rho near 1
    assert walk == pytest.approx(1e-6, rel=1e-3) and stationary.variance_rad2 > 1e3 * rotation.variance_rad2
    walk, stationary = ar1_rotation_terms(1.0, rotation)  # steps larger than the spread: no persistence
    assert walk is None and stationary.variance_rad2 == pytest.approx(rotation.variance_rad2)


def test_rotation_prior_does_not_invent_rotation():
    """A target that does not rotate (TM, 0.388 mm, tuning seed 120): the learnt prior is strong, the error drops."""
    sim = simulate("TM", noise_mm=0.388, seed=120)
    truth = sim.truth_rotations
    with_prior = fit_model(sim.problem, "statistical")
    without = fit_model(sim.problem, "statistical", settings=StatisticalSettings(rotation_prior=False))
    info = with_prior.info["rotation_prior"]
    assert info["stationary_sd_deg"] < 0.5 and info["walk_step_deg"] is None
    error = _rotation_rms_deg(with_prior.result.rotations, truth)
    assert error < 0.8 * _rotation_rms_deg(without.result.rotations, truth)
    assert without.info["rotation_prior"] is None


def test_rotation_prior_does_not_freeze_a_smooth_rotation():
    """TRM (8 deg per axis, smooth): the stationary term is weak, the rotation error stays below the bound's scale."""
    sim = simulate("TRM", noise_mm=0.22, seed=121)
    fit = fit_model(sim.problem, "statistical")
    info = fit.info["rotation_prior"]
    assert info["spread_deg"] > 4.0 and info["stationary_sd_deg"] > 3 * info["spread_deg"]
    assert _rotation_rms_deg(fit.result.rotations, sim.truth_rotations) < 2.3  # per-frame bound at 0.22 mm


def _linearised_pose(final, gaussian, mean_rotation, rng, frames):
    """Rigid points at small rotations ``R_bar + [w]x R_bar`` (the lever terms' own linearisation)."""
    from pm3opt.so3 import hat

    w = rng.normal(scale=0.01, size=(frames, 3))
    rot = mean_rotation[None] + np.einsum("kab,bc->kac", hat(w), mean_rotation)
    offset = rng.normal(scale=2.0, size=(frames, 3))
    centre = final.reference_mm[final.n_points - 5]
    t = gaussian.mean_mm + offset - np.einsum("kab,b->ka", rot, centre)
    y = np.einsum("kab,ib->kia", rot, final.reference_mm) + t[:, None]
    return w, offset, rot, t, y


def test_coupling_on_the_lever_points_is_the_conditional_rotation_gaussian():
    """With a coupling the virtual points carry sigma^2 |c~|^2_{Sigma^-1} + sigma^2 |w - B c~|^2 / s^2 exactly."""
    from pm3opt.statistical import virtual_point_terms

    sim = simulate("TRM", noise_mm=0.388, seed=3, n_frames=6)
    gaussian = estimate_pose_gaussian(sim.problem)
    rng = np.random.default_rng(4)
    coupling = np.zeros((3, 3))
    coupling[:2, 2] = [2e-4, -1e-4]  # rotation about lr and ap following the si motion
    rotation = RotationGaussian(exp(np.array([0.05, -0.02, 0.03])), 1e-4, coupling=coupling)
    assert virtual_point_terms(sim.problem, gaussian, 0.0, None, rotation)[3] == 1.0
    final = statistical_problem(sim.problem, gaussian, StatisticalSettings(), rotation=rotation)
    w, offset, rot, t, y = _linearised_pose(final, gaussian, rotation.mean, rng, 6)
    noise2 = gaussian.noise_mm**2
    expected = noise2 * np.einsum("ka,ab,kb->", offset, np.linalg.inv(gaussian.covariance_mm2), offset)
    expected += noise2 * np.sum((w - offset @ coupling.T) ** 2) / rotation.variance_rad2
    assert objective_terms(final, y, rot, t)["prior"] == pytest.approx(expected, rel=1e-10)


def test_a_coupling_the_points_cannot_carry_is_shrunk_and_counted_as_spread():
    from pm3opt.statistical import virtual_point_terms

    sim = simulate("TRM", noise_mm=0.388, seed=3, n_frames=6)
    gaussian = estimate_pose_gaussian(sim.problem)
    coupling = np.zeros((3, 3))
    coupling[:2, 2] = [0.05, 0.05]
    rotation = RotationGaussian(np.eye(3), 1e-6, coupling=coupling)
    _, precision, _, share = virtual_point_terms(sim.problem, gaussian, 0.0, None, rotation)
    assert share < 1.0
    assert np.all(np.linalg.eigvalsh(precision) >= -1e-12 * np.abs(precision).max())


def test_coupling_adds_at_most_the_allowed_translation_precision():
    """Where the centroid cannot give up the precision the coupling costs, at most the allowance is added."""
    from pm3opt.statistical import _excess_precision, virtual_point_terms

    sim = simulate("TRM", noise_mm=0.388, seed=3, n_frames=6)
    gaussian = estimate_pose_gaussian(sim.problem)
    coupling = np.zeros((3, 3))
    coupling[:2, 2] = [0.01, 0.002]
    rotation = RotationGaussian(np.eye(3), np.radians(1.0) ** 2, coupling=coupling)
    _, _, _, share = virtual_point_terms(sim.problem, gaussian, 0.0, None, rotation)
    assert share > 0.0  # carried only thanks to the allowance (without it: none)
    final = statistical_problem(sim.problem, gaussian, StatisticalSettings(), rotation=rotation)
    used = share * coupling
    lost = np.trace((coupling - used) @ gaussian.covariance_mm2 @ (coupling - used).T)
    q = gaussian.noise_mm**2 / (rotation.variance_rad2 + lost / 3.0)
    rng = np.random.default_rng(6)
    w, offset, rot, t, y = _linearised_pose(final, gaussian, rotation.mean, rng, 6)
    noise2 = gaussian.noise_mm**2
    wanted = noise2 * np.einsum("ka,ab,kb->", offset, np.linalg.inv(gaussian.covariance_mm2), offset)
    wanted += q * np.sum((w - offset @ used.T) ** 2)
    got = objective_terms(final, y, rot, t)["prior"]
    allowed = _excess_precision(sim.problem, gaussian) * np.sum(offset**2)
    assert wanted - 1e-9 * wanted <= got <= wanted + allowed


def test_every_formulation_agrees_on_the_coupled_final_problem():
    """The final problem with the rotation Gaussian and a carried coupling: alternation, QP alternation,
    IPOPT and the fast solver agree at 1e-9 from the model's solution; the NLP's objective is F."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from rotation_model_tuning import ray_arc

    from formulations.ipopt_joint import solve_ipopt
    from formulations.qp_ystep import solve_qp_alternation
    from pm3opt.alternation import solve_alternation
    from pm3opt.fast import solve_fast

    problem, _, _ = ray_arc(24, 0.5, 1.2, seed=130, still=False)
    fit = fit_model(problem, "statistical")
    assert fit.info["rotation_prior"]["coupling_share"] > 0  # the coupling is in the problem
    full = fit.solution
    reference = objective_terms(fit.problem, full.points_mm, full.rotations, full.translations_mm)["objective"]
    assert reference == pytest.approx(full.objective, rel=1e-12)
    for solve in (solve_fast, solve_alternation, solve_qp_alternation, solve_ipopt):
        again = solve(fit.problem, initial=full)
        assert again.objective == pytest.approx(full.objective, rel=1e-9), solve.__name__
