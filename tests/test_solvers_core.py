"""The production path: Y-step, Horn, PM3, alternation, on simulated scenarios."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pm3opt import (
    WEIGHT_READINGS,
    Problem,
    YStep,
    horn_absolute_orientation,
    objective,
    objective_terms,
    rotation_errors,
    solve_alternation,
    solve_pm3,
    trajectory_errors,
)
from pm3opt.simulate import simulate


def dense_ystep(problem: Problem, rotations, translations):
    """Reference: minimise F over Y by one dense solve of the full normal equations."""
    N, n = problem.n_frames, problem.n_points
    size = 3 * N * n
    a = np.zeros((size, size))
    b = np.zeros(size)

    def idx(k, i):
        return slice(3 * (k * n + i), 3 * (k * n + i) + 3)

    eye = np.eye(3)
    for k in range(N):
        for i in range(n):
            e = problem.directions[k, i]
            p = problem.data_weights[k, i] * (eye - np.outer(e, e))
            a[idx(k, i), idx(k, i)] += p + problem.rigid_weight * eye
            b[idx(k, i)] += p @ problem.sources_mm[k] + problem.rigid_weight * (
                rotations[k] @ problem.reference_mm[i] + translations[k]
            )
    for k in range(N - 1):
        w = problem.temporal_weight * problem.interval_weights[k] * np.diag(problem.temporal_axis_weights)
        for i in range(n):
            a[idx(k, i), idx(k, i)] += w
            a[idx(k + 1, i), idx(k + 1, i)] += w
            a[idx(k, i), idx(k + 1, i)] -= w
            a[idx(k + 1, i), idx(k, i)] -= w
    return np.linalg.solve(a, b).reshape(N, n, 3)


@pytest.mark.parametrize("generalised", [False, True])
def test_ystep_equals_dense_solve(noisy_sim, rng, generalised):
    problem = noisy_sim.problem
    if generalised:
        problem = problem.with_options(
            data_weights=rng.uniform(0.2, 2.0, size=problem.mask.shape),
            interval_weights=rng.uniform(0.1, 3.0, size=problem.n_frames - 1),
            temporal_axis_weights=np.array([1.0, 2.5, 0.2]),
        )
    rotations = Rotation.random(problem.n_frames, random_state=4).as_matrix()
    translations = rng.normal(size=(problem.n_frames, 3))
    y_band = YStep(problem).solve(rotations, translations)
    y_dense = dense_ystep(problem, rotations, translations)
    np.testing.assert_allclose(y_band, y_dense, atol=1e-9)
    # And it is the minimiser: F does not decrease in any random direction.
    f0 = objective(problem, y_band, rotations, translations)
    for _ in range(5):
        d = rng.normal(scale=1e-3, size=y_band.shape)
        assert objective(problem, y_band + d, rotations, translations) >= f0


def test_horn_equals_scipy_align_vectors(rng):
    x = rng.normal(scale=5.0, size=(4, 3))
    truth = Rotation.random(60, random_state=7)
    y = np.einsum("kab,ib->kia", truth.as_matrix(), x) + rng.normal(size=(60, 1, 3))
    y += rng.normal(scale=0.3, size=y.shape)  # an imperfect fit, so the answer is not trivial
    rotations, translations = horn_absolute_orientation(x, y)
    for k in range(60):
        expected, _ = Rotation.align_vectors(y[k] - y[k].mean(0), x - x.mean(0))
        np.testing.assert_allclose(rotations[k], expected.as_matrix(), atol=1e-10)
        np.testing.assert_allclose(translations[k], y[k].mean(0) - rotations[k] @ x.mean(0), atol=1e-10)


def test_horn_near_identity_and_half_turn(rng):
    x = rng.normal(size=(5, 3))
    for rotvec in ([1e-9, 0, 0], [0, 0, np.pi - 1e-9], [0, 0, 0]):
        r = Rotation.from_rotvec(rotvec).as_matrix()
        y = (x @ r.T)[None]
        rotations, _ = horn_absolute_orientation(x, y)
        np.testing.assert_allclose(rotations[0], r, atol=1e-8)


def test_rigid_motion_of_the_whole_scene_leaves_objective_unchanged(noisy_sim, rng):
    """Move sources, rays and points by one rigid motion (G, g) and reference points by
    nothing: F is unchanged when the poses are composed with the motion."""
    p = noisy_sim.problem
    g_rot = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    g_t = np.array([5.0, -3.0, 2.0])
    moved = Problem.from_arrays(
        p.reference_mm,
        p.sources_mm @ g_rot.T + g_t,
        p.directions @ g_rot.T,
        p.time_s,
        p.mask,
        temporal_weight=p.temporal_weight,
        rigid_weight=p.rigid_weight,
    )
    rotations = Rotation.random(p.n_frames, random_state=2).as_matrix()
    translations = rng.normal(size=(p.n_frames, 3))
    y = rng.normal(scale=10.0, size=(p.n_frames, p.n_points, 3))
    before = objective_terms(p, y, rotations, translations)
    after = objective_terms(moved, y @ g_rot.T + g_t, g_rot @ rotations, translations @ g_rot.T + g_t)
    for key in before:
        assert after[key] == pytest.approx(before[key], rel=1e-10)


@pytest.mark.parametrize("reading", sorted(WEIGHT_READINGS))
def test_objective_never_increases(reading):
    sim = simulate("TRM", noise_mm=0.22, seed=1, **WEIGHT_READINGS[reading])
    result = solve_alternation(sim.problem, max_iterations=300)
    history = result.objective_history
    assert len(history) == result.iterations + 1
    # Each block step is an exact minimisation; allow only round-off (relative 1e-12).
    assert np.all(np.diff(history) <= 1e-12 * history[0])
    assert result.objective == pytest.approx(history[-1])


@pytest.mark.parametrize("name", ["RM-lr", "RM-ap", "RM-si", "RM-all"])
def test_noise_free_rotation_recovered_to_a_hundredth_of_a_degree(name):
    sim = simulate(name, **WEIGHT_READINGS["paper-rigid"])
    result = solve_alternation(sim.problem)
    assert result.status == "converged"
    errors = rotation_errors(result.rotations, sim.truth_rotations)
    worst = max(errors[f"rot_{axis}_max_abs_deg"] for axis in ("lr", "ap", "si"))
    assert worst < 0.01


def test_twenty_percent_missing_detections_still_reconstruct(noisy_sim):
    problem = noisy_sim.problem
    assert 0.15 < 1 - problem.mask.mean() < 0.25
    result = solve_alternation(problem)
    assert result.status == "converged"
    complete = simulate("TRM", noise_mm=0.388, seed=3, temporal_weight=0.1, rigid_weight=1.0)
    full = solve_alternation(complete.problem)
    e_missing = trajectory_errors(result.points_mm, noisy_sim.truth_points_mm)["rms_3d_mm"]
    e_full = trajectory_errors(full.points_mm, complete.truth_points_mm)["rms_3d_mm"]
    assert np.all(np.isfinite(result.points_mm))
    assert e_missing < 2.0 * e_full + 0.5  # fewer data, but the same quality class


def test_frame_without_any_detection_stays_in_the_chain(trm_sim):
    p = trm_sim.problem
    mask = p.mask.copy()
    mask[[5, 6, 20]] = False
    problem = p.with_mask(mask)
    assert problem.frames_without_detection == 3
    result = solve_alternation(problem)
    assert result.status == "converged"
    # The empty frames are filled in between their neighbours by the temporal and rigid terms.
    errors = np.linalg.norm(result.points_mm - trm_sim.truth_points_mm, axis=-1)
    assert np.all(np.isfinite(errors)) and errors[[5, 6, 20]].max() < 10.0


def test_pm3_is_translation_only_and_reaches_its_least_squares_optimum(trm_sim, rng):
    p = trm_sim.problem
    result = solve_pm3(p, pm3_temporal_weight=p.temporal_weight)
    np.testing.assert_allclose(result.rotations, np.broadcast_to(np.eye(3), result.rotations.shape))
    # Perturbing the translations can only increase F (rigid term is zero by construction).
    base = objective(p, result.points_mm, result.rotations, result.translations_mm)
    for _ in range(5):
        dt = rng.normal(scale=1e-2, size=result.translations_mm.shape)
        t = result.translations_mm + dt
        y = p.reference_mm[None] + t[:, None]
        assert objective(p, y, result.rotations, t) >= base


def test_result_from_truth_is_a_fixed_point():
    sim = simulate("RM-si", **WEIGHT_READINGS["paper-rigid"])
    result = solve_alternation(sim.problem, initial=(sim.truth_rotations, sim.truth_translations_mm))
    assert result.iterations <= 3
    assert trajectory_errors(result.points_mm, sim.truth_points_mm)["rms_3d_mm"] < 1e-4


def test_stopping_rule_and_status(trm_sim):
    capped = solve_alternation(trm_sim.problem, max_iterations=2, tol=1e-15)
    assert capped.status == "max_iterations" and not capped.converged and capped.iterations == 2
    loose = solve_alternation(trm_sim.problem, tol=1e-2)
    assert loose.status == "converged" and loose.info["final_relative_change"] <= 1e-2
