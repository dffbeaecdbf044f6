"""Per-frame uncertainty: the calibrated sd of the statistical model, and the covariance parts behind them."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pm3opt.errors import InputError
from pm3opt.simulate import simulate
from pm3opt.statistical import (
    SD_CALIBRATION,
    StatisticalSettings,
    calibrated_standard_deviations,
    fit_model,
    frame_residual_ratios,
    reported_standard_deviations,
)
from pm3opt.uncertainty import (
    _data_projectors,
    _hessian_blocks,
    _mean_jacobians,
    _on_points,
    _prior_gradient,
    _to_patient_axes,
    covariance_parts,
    learnt_mean_covariances,
    pose_covariances,
)


def _pose_errors(fit, sim) -> np.ndarray:
    """Errors in the contract's sd order: translations (mm), then the rotation vector of R_est R_true^T (deg)."""
    t_err = fit.result.translations_mm - sim.truth_translations_mm
    w_err = Rotation.from_matrix(fit.result.rotations @ sim.truth_rotations.transpose(0, 2, 1)).as_rotvec(degrees=True)
    return np.concatenate([t_err, w_err], axis=1)


def _dense(diagonal: np.ndarray, upper: np.ndarray) -> np.ndarray:
    n, m = diagonal.shape[:2]
    dense = np.zeros((n * m, n * m))
    for k in range(n):
        dense[k * m : (k + 1) * m, k * m : (k + 1) * m] = diagonal[k]
        if k + 1 < n:
            dense[k * m : (k + 1) * m, (k + 1) * m : (k + 2) * m] = upper[k]
            dense[(k + 1) * m : (k + 2) * m, k * m : (k + 1) * m] = upper[k].T
    return dense


def _pose_diagonal(dense: np.ndarray, n_frames: int, m: int, a: int) -> np.ndarray:
    return np.array([dense[k * m + a : (k + 1) * m, k * m + a : (k + 1) * m] for k in range(n_frames)])


@pytest.fixture(scope="module")
def small_fit():
    sim = simulate("TRM", noise_mm=0.388, seed=100, n_frames=10)
    return fit_model(sim.problem, "statistical")


def test_trm_arcs_with_known_noise_are_covered_within_2_sd():
    """640 frames (TRM, 0.388 and 0.776 mm, seeds 20-27): each component 80-100 % within 2 sd, RMS of err/sd 0.7-1.4.

    Measured: coverage 92.2-98.1 %, RMS of err/sd 0.84-1.17. The RMS band is what makes the
    test fail for sd off by 2x either way (checked below on the same errors: halved sd give
    1.68-2.34, doubled 0.42-0.58); coverage alone would pass doubled sd (99.7-100 %).
    """
    errors, sds = [], []
    for noise in (0.388, 0.776):
        for seed in range(20, 28):
            sim = simulate("TRM", noise_mm=noise, seed=seed)
            fit = fit_model(sim.problem, "statistical")
            assert fit.pose_sd is not None
            errors.append(_pose_errors(fit, sim))
            sds.append(fit.pose_sd)
    z = np.concatenate(errors) / np.concatenate(sds)

    def calibrated(scaled: np.ndarray) -> bool:
        cover = np.mean(np.abs(scaled) <= 2.0, axis=0)
        rms = np.sqrt(np.mean(scaled**2, axis=0))
        return bool(np.all((cover >= 0.80) & (cover <= 1.0) & (rms >= 0.7) & (rms <= 1.4)))

    assert calibrated(z), (np.mean(np.abs(z) <= 2.0, axis=0), np.sqrt(np.mean(z**2, axis=0)))
    assert not calibrated(2.0 * z) and not calibrated(0.5 * z)  # the test can fail


def test_the_estimate_and_the_laplace_sd_are_unchanged_by_the_calibration():
    """Poses, points and the Laplace sd as the model gave them before the sd were calibrated.

    The calibration touches only the reported sd, so the estimate must match the saved one to the
    whole model's reproducibility: its outer rounds amplify rounding-level differences between exact
    linear solvers to about 1e-8 mm (docs/accuracy.md), far below any change of the estimate. The
    saved estimate is the model's before its robust rotation model and scale (issue 15), which
    change the estimate by design: with both off it is reproduced.
    """
    saved = np.load(Path(__file__).parent / "data" / "statistical_poses_reference.npz")
    before = replace(StatisticalSettings(), robust_rotation=False, robust_scale=False)
    for name, noise, seed, n_frames in (("TRM", 0.388, 5, 20), ("TM", 0.776, 6, 30)):
        problem = simulate(name, noise_mm=noise, seed=seed, n_frames=n_frames).problem
        fit = fit_model(problem, "statistical", settings=before)
        key = f"{name}_{seed}"
        np.testing.assert_allclose(fit.result.rotations, saved[key + "_rotations"], rtol=0, atol=1e-7)
        np.testing.assert_allclose(fit.result.translations_mm, saved[key + "_translations_mm"], rtol=0, atol=1e-7)
        np.testing.assert_allclose(fit.result.points_mm, saved[key + "_points_mm"], rtol=0, atol=1e-7)
        np.testing.assert_allclose(fit.pose_sd_laplace, saved[key + "_laplace_sd"], rtol=1e-7)
        ratio = np.asarray((fit.info["rotation_prior"] or {}).get("axis_spread_ratio", np.ones(3)))
        reported = reported_standard_deviations(
            fit.problem, fit.final_result, fit.noise_mm, ratio, StatisticalSettings().robust_threshold
        )
        np.testing.assert_allclose(fit.pose_sd, reported)


def test_calibration_widens_only_the_axes_held_too_tight():
    laplace = np.ones((4, 6))
    plain = calibrated_standard_deviations(laplace, np.ones(3))
    np.testing.assert_allclose(plain, np.broadcast_to(SD_CALIBRATION, (4, 6)))
    wider = calibrated_standard_deviations(laplace, np.array([4.0, 0.25, 1.0]))
    np.testing.assert_allclose(wider[:, 3] / plain[:, 3], 2.0)  # variance x 4: sd x 2
    np.testing.assert_allclose(wider[:, [0, 1, 2, 4, 5]], plain[:, [0, 1, 2, 4, 5]])  # 0.25: not narrowed


def test_sandwich_variance_and_pull_match_the_dense_formulas(small_fit):
    """``H^-1 M H^-1`` by the central difference of two selected inversions, and ``H^-1 g_prior``, against dense."""
    p, r = small_fit.problem, small_fit.final_result
    grad, diagonal, upper, _ = _hessian_blocks(p, r)
    n_frames, m = diagonal.shape[:2]
    a = 3 * p.n_points
    hessian = _dense(diagonal, upper)
    inverse = np.linalg.inv(hessian)
    noise = _dense(_on_points(np.zeros_like(diagonal), _data_projectors(p, 2.0)), np.zeros_like(upper))
    laplace, variance, pull = covariance_parts(p, r, 1.0)
    sandwich = _to_patient_axes(r, _pose_diagonal(inverse @ noise @ inverse, n_frames, m, a))
    # Central difference at a 1e-3 relative step: truncation ~1e-6, rounding ~1e-16 cond(S_k) / 1e-3.
    np.testing.assert_allclose(variance, sandwich, rtol=0, atol=1e-5 * np.abs(sandwich).max())
    dense_laplace = _to_patient_axes(r, _pose_diagonal(inverse, n_frames, m, a))  # cond(H) ~ 1e12: dense to ~1e-7
    np.testing.assert_allclose(laplace, dense_laplace, rtol=0, atol=1e-6 * np.abs(dense_laplace).max())
    step = (inverse @ _prior_gradient(p, r, grad).reshape(-1)).reshape(n_frames, m)[:, a:]
    expected = np.concatenate([np.einsum("kab,kb->ka", r.rotations, step[:, :3]), step[:, 3:]], axis=1)
    np.testing.assert_allclose(pull, expected, rtol=0, atol=1e-8 * np.abs(expected).max())
    assert np.all(np.einsum("kaa->ka", variance) < np.einsum("kaa->ka", laplace))  # the priors' share is positive


def test_learnt_means_term_is_the_augmented_laplace(small_fit):
    """``(H^-1 G) S^-1 (H^-1 G)^T`` is the marginal of the arrow Hessian with the prior means as unknowns."""
    p, r = small_fit.problem, small_fit.final_result
    _, diagonal, upper, _ = _hessian_blocks(p, r)
    n_frames, m = diagonal.shape[:2]
    a = 3 * p.n_points
    parts = _mean_jacobians(p)
    assert parts is not None and p.motion_prior_precision is not None
    jac, cross = parts
    h_tt = n_frames * np.einsum("iba,ibc,icd->ad", jac, p.motion_prior_precision, jac)
    hessian = _dense(diagonal, upper)
    arrow = np.block([[hessian, cross.reshape(-1, 6)], [cross.reshape(-1, 6).T, h_tt]])
    joint, alone = np.linalg.inv(arrow), np.linalg.inv(hessian)
    expected = _to_patient_axes(r, _pose_diagonal(joint, n_frames, m, a) - _pose_diagonal(alone, n_frames, m, a))
    extra = learnt_mean_covariances(p, r, 1.0)
    assert extra is not None
    np.testing.assert_allclose(extra, expected, rtol=0, atol=1e-7 * np.abs(expected).max())


def test_prior_mean_jacobian_is_the_gradient_s_derivative(small_fit):
    """``d g / d theta`` against a finite difference of the gradient with the prior means moved."""
    from dataclasses import replace

    from pm3opt.fast import JointHessian

    p, r = small_fit.problem, small_fit.final_result
    parts = _mean_jacobians(p)
    assert parts is not None and p.motion_prior_mean_mm is not None and p.motion_prior_precision is not None
    mean = p.motion_prior_mean_mm
    pivot = mean[np.any(p.motion_prior_precision != 0, axis=(1, 2))].mean(axis=0)
    base = JointHessian(p).gradient_and_blocks(r.points_mm, r.rotations, r.translations_mm)[0]
    for column in range(6):
        theta = np.zeros(6)
        theta[column] = 1e-5
        moved = replace(p, motion_prior_mean_mm=mean + theta[:3] + np.cross(theta[3:], mean - pivot))
        grad = JointHessian(moved).gradient_and_blocks(r.points_mm, r.rotations, r.translations_mm)[0]
        np.testing.assert_allclose((grad - base) / 1e-5, parts[1][..., column], rtol=0, atol=1e-6)


def test_covariances_refuse_a_noise_level_that_is_not_positive(small_fit):
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(InputError, match="noise_mm must be positive"):
            pose_covariances(small_fit.problem, small_fit.final_result, bad)
        with pytest.raises(InputError, match="noise_mm must be positive"):
            covariance_parts(small_fit.problem, small_fit.final_result, bad)


def _with_gross_end(problem, frame: int, point: int, angle_rad: float):
    """The problem with one ray turned by ``angle_rad`` (a miss of about angle x 1000 mm at the marker)."""
    from dataclasses import replace

    directions = problem.directions.copy()
    u = directions[frame, point]
    side = np.cross(u, [0.0, 0.0, 1.0])
    directions[frame, point] = np.cos(angle_rad) * u + np.sin(angle_rad) * side / np.linalg.norm(side)
    return replace(problem, directions=directions)


def test_a_frame_with_a_gross_end_gets_a_wider_sd_and_exact_data_no_widening():
    """The per-frame Birge widening: a planted 5 mm miss on frame 4 widens that frame's reported sd beyond
    what the Laplace sd alone (which also grows, through sigma_d and the robust weight) give; exact rays
    have every frame's ratio below 1, so the widening does nothing there."""
    problem = simulate("TRM", noise_mm=0.388, seed=100, n_frames=10).problem
    clean = fit_model(problem, "statistical")
    gross = fit_model(_with_gross_end(problem, 4, 0, 5e-3), "statistical")
    ratios = {k: frame_residual_ratios(f.problem, f.final_result, f.noise_mm) for k, f in (("c", clean), ("g", gross))}
    assert ratios["g"][4] > 3.0 * max(ratios["c"][4], 1.0)  # the frame's residual says it is off
    widening = {k: f.pose_sd / f.pose_sd_laplace for k, f in (("c", clean), ("g", gross))}
    assert np.all(widening["g"][4] > 1.5 * widening["c"][4])
    assert np.all(gross.pose_sd[4] > clean.pose_sd[4])
    exact = fit_model(simulate("TRM", noise_mm=0.0, seed=100, n_frames=10).problem, "statistical")
    assert np.all(frame_residual_ratios(exact.problem, exact.final_result, exact.noise_mm) < 1.0)
    ratio = np.asarray((exact.info["rotation_prior"] or {}).get("axis_spread_ratio", np.ones(3)))
    from pm3opt.uncertainty import covariance_standard_deviations, robust_curvature_blocks

    final, solution, noise = exact.problem, exact.final_result, exact.noise_mm
    curvature = robust_curvature_blocks(final, solution, 3.0 * noise)
    curved = covariance_standard_deviations(pose_covariances(final, solution, noise, curvature))
    np.testing.assert_allclose(exact.pose_sd, calibrated_standard_deviations(curved, ratio), rtol=1e-12)


def test_calibration_widens_each_frame_by_its_birge_ratio_above_one():
    laplace = np.ones((3, 6))
    plain = calibrated_standard_deviations(laplace, np.ones(3))
    frames = calibrated_standard_deviations(laplace, np.ones(3), np.array([0.2, 1.0, 9.0]))
    np.testing.assert_allclose(frames[:2], plain[:2])
    np.testing.assert_allclose(frames[2], 3.0 * plain[2])


def test_the_cauchy_curvature_blocks_are_the_loss_hessian_minus_the_weighted_projector(small_fit):
    """Per ray, the block plus ``d P`` is the numeric Hessian of ``rho(|P (y - s)|)`` (Cauchy, scale c)."""
    from pm3opt.uncertainty import robust_curvature_blocks

    p, r = small_fit.problem, small_fit.final_result
    scale = 0.05  # well below the residuals of some rays: their curvature is clipped at 0, others not
    blocks = robust_curvature_blocks(p, r, scale)
    u, s = p.directions[2, 1], p.sources_mm[2]

    def rho(y):
        v = y - s
        perp = v - (v @ u) * u
        return 0.5 * scale**2 * np.log1p(perp @ perp / scale**2)

    y0, h = r.points_mm[2, 1], 1e-4
    numeric = np.array([[(rho(y0 + h * (e + f)) - rho(y0 + h * (e - f)) - rho(y0 - h * (e - f)) + rho(y0 - h * (e + f)))
                         / (4 * h * h) for f in np.eye(3)] for e in np.eye(3)])  # fmt: skip
    exact = np.maximum(np.linalg.eigvalsh(numeric), 0.0)  # rho'' clipped at 0, as the blocks do
    projector = np.eye(3) - np.outer(u, u)
    mine = np.linalg.eigvalsh(blocks[2, 1] + p.data_weights[2, 1] * projector)
    np.testing.assert_allclose(np.sort(mine), np.sort(exact), atol=1e-6)
    assert np.all(blocks[~p.mask] == 0.0)
