"""The fast exact solver (pm3opt.fast): derivatives, the block solver, and the optimum it reaches."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from numpy.linalg import LinAlgError
from scipy.spatial.transform import Rotation

from pm3opt import WEIGHT_READINGS, objective
from pm3opt.alternation import solve_alternation
from pm3opt.blocktridiag import inverse_cholesky_factor, solve_block_tridiagonal
from pm3opt.errors import InputError
from pm3opt.fast import DEFAULT_FTOL, JointHessian, solve_fast
from pm3opt.simulate import simulate
from pm3opt.so3 import exp as rotation_exp
from pm3opt.solvers import get_solver


def simulate_with(name: str, reading: str, **options: Any) -> Any:
    """``simulate`` with the weights of one reading of the paper's alpha, beta."""
    weights = WEIGHT_READINGS[reading]
    return simulate(name, temporal_weight=weights["temporal_weight"], rigid_weight=weights["rigid_weight"], **options)


def generalised(problem, rng):
    """The problem with non-trivial data, interval and per-axis temporal weights."""
    n_frames, n = problem.n_frames, problem.n_points
    return problem.with_options(
        data_weights=rng.uniform(0.5, 2.0, (n_frames, n)),
        interval_weights=rng.uniform(0.5, 2.0, n_frames - 1),
        temporal_axis_weights=np.array([0.5, 1.0, 2.0]),
    )


def half_objective_at(problem, points, rotations, translations, step):
    """F/2 after the step (dY, w, dT) of shape (N, m), rotations updated as R Exp(w)."""
    n_frames, n = points.shape[:2]
    step = step.reshape(n_frames, -1)
    d_y = step[:, : 3 * n].reshape(n_frames, n, 3)
    w, d_t = step[:, 3 * n : 3 * n + 3], step[:, 3 * n + 3 :]
    return 0.5 * objective(problem, points + d_y, rotations @ rotation_exp(w), translations + d_t)


def dense_hessian(model, blocks):
    """The full Hessian from the diagonal blocks and the constant coupling blocks."""
    n_frames, m = blocks.shape[:2]
    dense = np.zeros((n_frames * m, n_frames * m))
    for k in range(n_frames):  # test helper: small N only
        dense[k * m : (k + 1) * m, k * m : (k + 1) * m] = blocks[k]
    for k, upper in enumerate(model.upper_blocks()):
        dense[k * m : (k + 1) * m, (k + 1) * m : (k + 2) * m] = upper
        dense[(k + 1) * m : (k + 2) * m, k * m : (k + 1) * m] = upper.T
    return dense


@pytest.fixture(scope="module")
def small_state():
    """A 4-frame problem with generalised weights and a point away from the optimum."""
    rng = np.random.default_rng(7)
    sim = simulate("TRM", noise_mm=0.4, seed=3, n_frames=4, temporal_weight=0.3, rigid_weight=0.7)
    problem = generalised(sim.problem, rng)
    points = sim.truth_points_mm + rng.normal(0, 1.0, sim.truth_points_mm.shape)
    rotations = sim.truth_rotations @ rotation_exp(rng.normal(0, 0.2, (4, 3)))
    translations = sim.truth_translations_mm + rng.normal(0, 1.0, (4, 3))
    return problem, points, rotations, translations


def test_gradient_matches_central_differences(small_state):
    problem, points, rotations, translations = small_state
    model = JointHessian(problem)
    grad, _ = model.gradient_and_blocks(points, rotations, translations)
    size, h = grad.size, 1e-5
    numeric = np.array(
        [
            (
                half_objective_at(problem, points, rotations, translations, h * e)
                - half_objective_at(problem, points, rotations, translations, -h * e)
            )
            / (2 * h)
            for e in np.eye(size)
        ]
    )
    # Central differences of a smooth function with |F| ~ 1e2: error ~ h^2 |F'''| + eps |F| / h.
    np.testing.assert_allclose(grad.reshape(-1), numeric, atol=1e-6 * np.max(np.abs(grad)))


@pytest.mark.parametrize("exact", [True, False])
def test_hessian_matches_differences_of_the_gradient(small_state, exact):
    problem, points, rotations, translations = small_state
    model = JointHessian(problem, exact=exact)
    grad, blocks = model.gradient_and_blocks(points, rotations, translations)
    hessian = dense_hessian(model, blocks)
    np.testing.assert_allclose(hessian, hessian.T, atol=1e-12)
    if exact:
        # The exact Hessian of F/2 in the chart R Exp(w): second differences of F.
        size, h = grad.size, 1e-4
        eye = np.eye(size)
        f = lambda s: half_objective_at(problem, points, rotations, translations, s)  # noqa: E731
        numeric = np.empty((size, size))
        for a in range(size):
            for b in range(a, size):
                ea, eb = h * eye[a], h * eye[b]
                numeric[a, b] = numeric[b, a] = (f(ea + eb) - f(ea - eb) - f(eb - ea) + f(-ea - eb)) / (4 * h * h)
        np.testing.assert_allclose(hessian, numeric, atol=1e-5 * np.max(np.abs(hessian)))
    else:
        # Gauss-Newton: the exact one minus the second-order rotation terms, PSD.
        exact_blocks = JointHessian(problem, exact=True).gradient_and_blocks(points, rotations, translations)[1]
        difference = dense_hessian(model, exact_blocks) - hessian
        n = problem.n_points
        mask = np.zeros(blocks.shape[1], bool)
        mask[3 * n : 3 * n + 3] = True
        outside = ~np.outer(np.tile(mask, 4), np.tile(mask, 4))
        assert np.all(difference[outside] == 0.0)
        assert np.linalg.eigvalsh(hessian).min() > 0


def test_rotation_exp_equals_scipy_including_tiny_angles(rng):
    w = np.concatenate([rng.normal(0, 1.0, (20, 3)), rng.normal(0, 1e-6, (5, 3)), np.zeros((1, 3))])
    np.testing.assert_allclose(rotation_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-14)


@pytest.mark.parametrize("count", [1, 2, 3, 4, 5, 6, 7, 8, 9, 13, 40])
def test_block_tridiagonal_solve_equals_dense(count, rng):
    m = 7
    diagonal = rng.normal(size=(count, m, m))
    diagonal = diagonal @ diagonal.transpose(0, 2, 1) + 2 * m * np.eye(m)
    upper = rng.normal(size=(count - 1, m, m))
    dense = np.zeros((count * m, count * m))
    for k in range(count):
        dense[k * m : (k + 1) * m, k * m : (k + 1) * m] = diagonal[k]
    for k in range(count - 1):
        dense[k * m : (k + 1) * m, (k + 1) * m : (k + 2) * m] = upper[k]
        dense[(k + 1) * m : (k + 2) * m, k * m : (k + 1) * m] = upper[k].T
    rhs = rng.normal(size=(count, m))
    if np.linalg.eigvalsh(dense).min() <= 0:
        with pytest.raises(LinAlgError):
            solve_block_tridiagonal(diagonal, upper, rhs)
        return
    x = solve_block_tridiagonal(diagonal, upper, rhs)
    np.testing.assert_allclose(x.reshape(-1), np.linalg.solve(dense, rhs.reshape(-1)), rtol=1e-10, atol=1e-12)


def test_block_tridiagonal_solve_rejects_an_indefinite_matrix(rng):
    m, count = 5, 9
    diagonal = np.broadcast_to(2.0 * np.eye(m), (count, m, m)).copy()
    diagonal[6, 2, 2] = -1.0  # one negative pivot deep inside
    with pytest.raises(LinAlgError):
        solve_block_tridiagonal(diagonal, np.zeros((count - 1, m, m)), rng.normal(size=(count, m)))


@pytest.mark.parametrize("m", [3, 6, 7, 18, 25])
def test_inverse_cholesky_factor(m, rng):
    a = rng.normal(size=(6, m, m))
    a = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(m)
    inverse = inverse_cholesky_factor(a)
    low = np.linalg.cholesky(a)
    np.testing.assert_allclose(inverse @ low, np.broadcast_to(np.eye(m), a.shape), atol=1e-9)


@pytest.mark.parametrize("reading", ["paper-rigid", "paper-temporal"])
def test_reaches_a_stationary_point_at_least_as_low_as_the_alternation(reading):
    problem = simulate_with("TRM", reading, noise_mm=0.388, seed=0).problem
    result = solve_fast(problem)
    reference = solve_alternation(problem, max_iterations=2000, track_objective=False)
    assert result.status == "converged" and result.converged
    assert result.solver == "fast"
    # F as the solver sums it (JointHessian.evaluate) equals the problem's objective to rounding.
    expected = objective(problem, result.points_mm, result.rotations, result.translations_mm)
    assert result.objective == pytest.approx(expected, rel=1e-13)
    # Monotone acceptance: the history never rises, but for a last step the quadratic model calls
    # negligible (predicted decrease <= ftol F), by at most ftol F (F's rounding cannot tell).
    history = np.asarray(result.objective_history)
    assert np.all(np.diff(history[:-1]) <= 0.0)
    assert history[-1] <= history[-2] * (1.0 + DEFAULT_FTOL)
    assert result.objective <= reference.objective * (1 + 1e-12)
    # Stationary: the gradient is at the rounding level of the gradient's terms.
    grad, _ = JointHessian(problem).gradient_and_blocks(result.points_mm, result.rotations, result.translations_mm)
    assert np.max(np.abs(grad)) < 1e-7
    rotations = result.rotations
    np.testing.assert_allclose(
        rotations @ rotations.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rotations.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)


def test_paper_rigid_reading_beats_the_capped_alternation_in_few_steps():
    """Under paper-rigid weights the alternation creeps; the fast solver converges in a few steps."""
    problem = simulate_with("TM", "paper-rigid", noise_mm=0.388, seed=1).problem
    capped = solve_alternation(problem, max_iterations=500, track_objective=False)
    result = solve_fast(problem)
    assert capped.status == "max_iterations"
    assert result.status == "converged" and result.iterations <= 30
    assert result.objective < capped.objective


def test_same_optimum_from_every_start_linear_solver_and_hessian():
    problem = simulate_with("RM-all", "paper-rigid", noise_mm=0.22, seed=2).problem
    base = solve_fast(problem)
    others = [
        solve_fast(problem, initial="identity"),
        solve_fast(problem, initial=base),
        solve_fast(problem, linear_solver="banded"),
        solve_fast(problem, hessian="gauss-newton"),
        solve_fast(problem, eliminate_points=False),
        solve_fast(problem, damping=1e-3),
    ]
    for other in others:
        assert other.converged
        assert abs(other.objective - base.objective) <= 1e-9 * base.objective
        np.testing.assert_allclose(other.points_mm, base.points_mm, atol=1e-4)
    # Started at its own optimum, it stops at once.
    assert others[1].iterations <= 2


def test_generalised_weights_and_missing_detections(rng):
    sim = simulate("TRM", noise_mm=0.388, seed=3, missing_fraction=0.2, temporal_weight=0.1, rigid_weight=1.0)
    problem = generalised(sim.problem, rng)
    mask = problem.mask.copy()
    mask[17] = False  # one frame without any detection stays in the chain
    problem = problem.with_mask(mask)
    result = solve_fast(problem)
    reference = solve_alternation(problem, tol=1e-12, max_iterations=20000, track_objective=False)
    assert result.converged
    assert result.objective <= reference.objective * (1 + 1e-10)
    grad, _ = JointHessian(problem).gradient_and_blocks(result.points_mm, result.rotations, result.translations_mm)
    assert np.max(np.abs(grad)) < 1e-7


@pytest.mark.parametrize("reading", ["paper-rigid", "paper-temporal"])
def test_agrees_with_ipopt_on_the_joint_problem(reading, rng):
    pytest.importorskip("casadi")
    from formulations.ipopt_joint import solve_ipopt

    sim = simulate_with("TRM-si", reading, noise_mm=0.44, seed=5, n_frames=16)
    problem = generalised(sim.problem, rng)
    ours, theirs = solve_fast(problem), solve_ipopt(problem)
    assert theirs.converged
    # Acceptance: equal to IPOPT's objective to 1e-9 relative, or lower.
    assert ours.objective <= theirs.objective * (1 + 1e-9)
    np.testing.assert_allclose(ours.points_mm, theirs.points_mm, atol=1e-5)


def test_registered_and_usable_from_the_command_line(tmp_path):
    from pm3opt.cli import main

    assert get_solver("fast") is solve_fast
    data = tmp_path / "case"
    assert main(["simulate", "--scenario", "RM-si", "--out", str(data), "--noise-mm", "0.22", "--seed", "1"]) == 0
    out = tmp_path / "out"
    code = main(
        [
            "reconstruct", "--solver", "fast", "--geometry", str(data / "geometry.toml"),
            "--reference", str(data / "reference.csv"), "--detections", str(data / "detections.csv"),
            "--out", str(out),
        ]
    )  # fmt: skip
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solver"] == "fast" and summary["status"] == "converged"


@pytest.mark.parametrize(
    ("options", "word"),
    [
        ({"tol": 0.0}, "tol"),
        ({"ftol": -1.0}, "ftol"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"hessian": "bfgs"}, "hessian"),
        ({"linear_solver": "dense"}, "linear_solver"),
        ({"damping": float("nan")}, "damping"),
        ({"initial": "random"}, "initial"),
    ],
)
def test_bad_options_raise_one_input_error_naming_the_option(options, word, trm_sim):
    with pytest.raises(InputError, match=word):
        solve_fast(trm_sim.problem, **options)


@pytest.mark.parametrize("with_prior", [False, True])
def test_solver_objective_equals_the_problems_objective(with_prior, rng):
    # The solver's own F (data terms only where there is data, prior terms only where there is a
    # prior) is the problem's F to rounding, at arbitrary points, with undetected points and a prior
    # on some of the points only.
    sim = simulate("TRM", noise_mm=0.388, seed=4, missing_fraction=0.2, temporal_weight=0.1, rigid_weight=1.0)
    problem = generalised(sim.problem, rng)
    n = problem.n_points
    if with_prior:
        precision = np.zeros((n, 3, 3))
        precision[1:3] = np.eye(3) * rng.uniform(0.1, 2.0, (2, 1, 1))
        problem = problem.with_options(motion_prior_mean_mm=rng.normal(size=(n, 3)), motion_prior_precision=precision)
    model = JointHessian(problem)
    for _ in range(3):
        points = problem.reference_mm + rng.normal(0.0, 5.0, (problem.n_frames, n, 3))
        rotations = rotation_exp(rng.normal(0.0, 0.1, (problem.n_frames, 3)))
        translations = rng.normal(0.0, 5.0, (problem.n_frames, 3))
        expected = objective(problem, points, rotations, translations)
        assert model.objective(points, rotations, translations) == pytest.approx(expected, rel=1e-13)
