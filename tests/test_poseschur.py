"""The Newton step through the poses (pm3opt.poseschur) against the whole banded factorisation.

On the statistical model's final problem (9 points: 4 real ones, some detections missing;
5 virtual ones without data, a motion prior on those 5 only), at the PM3 start and at the
optimum, with the damping of a first and of a late step:

- the step equals the banded factorisation's (the present default's) and a dense solve of
  the same system, to the rounding of those solves;
- the whole solve reaches the banded path's optimum (F to 1e-12, poses to 1e-9);
- where it cannot vouch for a result (strong temporal coupling, an indefinite system) it
  returns None and the banded factorisation decides.
"""

from __future__ import annotations

import numpy as np
import pytest

import pm3opt
from pm3opt.fast import _start, solve_fast
from pm3opt.model import QuadraticModel
from pm3opt.pm3 import PM3_TEMPORAL_WEIGHT
from pm3opt.poseschur import MAX_COUPLING, PoseSchurStep, symmetric_inverse_3x3
from pm3opt.simulate import simulate
from pm3opt.statistical import fit_model
from pm3opt.ystep import YStep


@pytest.fixture(scope="module")
def final_problem():
    """The statistical model's final problem on an arc with 10 % of the detections missing."""
    problem = simulate("TRM", noise_mm=0.388, seed=3, n_frames=24, missing_fraction=0.1).problem
    final = fit_model(problem, "statistical").problem
    assert not final.mask.all()  # missing detections
    has_prior = np.any(final.motion_prior_precision != 0.0, axis=(1, 2))
    assert has_prior.any() and not has_prior.all()  # a prior on some points only
    return final


def _dense(model, grad, columns, damping):
    """The damped Newton matrix ``H + diag(damping)`` as a dense array."""
    blocks = model._blocks_from_columns(columns)
    n_frames, m = grad.shape
    dense = np.zeros((n_frames * m, n_frames * m))
    upper = model.upper_blocks()
    for k in range(n_frames):
        dense[k * m : (k + 1) * m, k * m : (k + 1) * m] = blocks[k]
        if k + 1 < n_frames:
            dense[k * m : (k + 1) * m, (k + 1) * m : (k + 2) * m] = upper[k]
            dense[(k + 1) * m : (k + 2) * m, k * m : (k + 1) * m] = upper[k].T
    return dense + np.diag(damping.reshape(-1))


def _states(problem):
    """(model, evaluation) at the PM3 start (after its Y-step and Horn step) and at the optimum."""
    quadratic = QuadraticModel.from_problem(problem)
    model = pm3opt.fast.JointHessian(problem, model=quadratic)
    start, _, _ = _start(model, None, PM3_TEMPORAL_WEIGHT, YStep(problem, quadratic), True)
    optimum = solve_fast(problem, linear_solver="banded")
    return model, [start, model.evaluate(optimum.points_mm, optimum.rotations, optimum.translations_mm)]


@pytest.mark.parametrize("lam", [1e-8, 1e-11])
@pytest.mark.parametrize("where", [0, 1], ids=["pm3-start", "optimum"])
def test_pose_step_is_as_exact_as_the_banded_and_the_dense_solve(final_problem, lam, where):
    """Within 1e-8 of the banded and the dense solve, and as small a residual as theirs.

    The three exact solves differ from each other by 1e-10 to 3e-9 of the step (H's
    condition number is about 1e10: the points' depth), so the step is held to 1e-8 of
    both, and the relative residual ``|(H + D) d + g| / |g|`` (1e-11 to 2e-10 for all three
    here) to 1e-9 and to 10 times the banded solve's.
    """
    model, states = _states(final_problem)
    grad, columns = model.gradient_and_hessian_at(states[where], "banded")
    damping = lam * model.gauss_newton_diagonal()
    path = PoseSchurStep(model._quadratic.point_blocks(), model._coupling)
    step = path.solve(grad, columns, damping)
    assert step is not None
    banded = model.step(grad, columns, damping, "banded")
    matrix = _dense(model, grad, columns, damping)
    dense = -np.linalg.solve(matrix, grad.reshape(-1)).reshape(grad.shape)
    scale = np.max(np.abs(dense))
    for other in (banded, dense):
        assert np.max(np.abs(step - other)) <= 1e-8 * scale

    def residual(d):
        return np.max(np.abs(matrix @ d.reshape(-1) + grad.reshape(-1))) / np.max(np.abs(grad))

    assert residual(step) <= 1e-9
    assert residual(step) <= 10.0 * residual(banded)


def test_uncertified_step_is_the_preconditioner_solve(final_problem):
    """Without refinement (the steps far from the optimum; block-tridiagonal S_b, eps^2 = 4e-12 left out of S):
    the pose part within 1e-5 of the exact one (about 1e-6 measured: the left-out part against S's smallest
    eigenvalue)."""
    model, states = _states(final_problem)
    grad, columns = model.gradient_and_hessian_at(states[0], "banded")
    damping = 1e-8 * model.gauss_newton_diagonal()
    path = PoseSchurStep(model._quadratic.point_blocks(), model._coupling)
    exact, rough = path.solve(grad, columns, damping), path.solve(grad, columns, damping, certify=False)
    assert exact is not None and rough is not None
    assert np.max(np.abs(rough[:, -6:] - exact[:, -6:])) <= 1e-5 * np.max(np.abs(exact[:, -6:]))
    assert np.max(np.abs(rough - exact)) <= 1e-4 * np.max(np.abs(exact))  # d_y through D^{-1} only


def test_solve_reaches_the_banded_optimum(final_problem):
    """Same number of steps, F to 1e-12, poses to 1e-9 mm and rad (the stopping tolerance is 5e-7 relative)."""
    pose = solve_fast(final_problem, linear_solver="pose-schur")
    banded = solve_fast(final_problem, linear_solver="banded")
    assert pose.converged and banded.converged
    assert pose.info["linear_solver"] == "pose-schur" and pose.info["pose_fallbacks"] == 0
    assert solve_fast(final_problem).info["linear_solver"] == "pose-schur"  # the default for 9 points
    assert pose.iterations == banded.iterations
    assert pose.objective == pytest.approx(banded.objective, rel=1e-12)
    np.testing.assert_allclose(pose.translations_mm, banded.translations_mm, rtol=0, atol=1e-9)
    np.testing.assert_allclose(pose.rotations, banded.rotations, rtol=0, atol=1e-9)


def test_strong_temporal_coupling_is_left_to_the_banded_factorisation():
    """The paper-temporal reading (w_t = 1, w_r = 1e-6): the series for A^{-1} would not converge."""
    problem = simulate("TRM", noise_mm=0.388, seed=0, **pm3opt.WEIGHT_READINGS["paper-temporal"]).problem
    quadratic = QuadraticModel.from_problem(problem)
    path = PoseSchurStep(quadratic.point_blocks(), quadratic.coupling)
    assert path.coupling_ratio > MAX_COUPLING
    pose = solve_fast(problem, linear_solver="pose-schur")
    banded = solve_fast(problem, linear_solver="banded")
    assert pose.info["pose_fallbacks"] == pose.iterations
    assert pose.objective == banded.objective
    assert solve_fast(problem).info["linear_solver"] == "banded"  # the default for 4 points


def test_indefinite_system_returns_none(final_problem):
    """A damping that makes the pose block indefinite: the pose path declines, the banded factorisation fails too."""
    model, states = _states(final_problem)
    grad, columns = model.gradient_and_hessian_at(states[1], "banded")
    damping = 1e-8 * model.gauss_newton_diagonal()
    damping[3, -1] = -1e6  # T_si of frame 3
    path = PoseSchurStep(model._quadratic.point_blocks(), model._coupling)
    assert path.solve(grad, columns, damping) is None
    assert model.step(grad, columns, damping, "banded") is None
    assert model.step(grad, columns, damping, "pose-schur") is None


def test_symmetric_inverse_3x3_equals_numpy(rng):
    """Well-conditioned symmetric blocks: the adjugate inverse equals numpy's to 1e-13 relative."""
    a = rng.normal(size=(7, 5, 3, 3))
    blocks = a @ a.transpose(0, 1, 3, 2) + 3.0 * np.eye(3)
    inverse = symmetric_inverse_3x3(blocks)
    np.testing.assert_allclose(inverse, np.linalg.inv(blocks), rtol=0, atol=1e-13 * np.max(np.abs(inverse)))
    np.testing.assert_allclose(inverse @ blocks, np.broadcast_to(np.eye(3), blocks.shape), atol=1e-13)
