"""The optimised paths of the statistical model agree with the straightforward ones they replaced.

- the fast solver's banded LAPACK step (the default) against block cyclic reduction (the
  earlier default, kept as ``linear_solver="cyclic-reduction"``), on the statistical model's
  final problem (9 points: 4 real, 5 virtual);
- the EM of the pose Gaussian (closed-form 3x3 inverses batched over frames) against a
  reference EM written here as it was before: ``numpy.linalg.inv`` per frame and the
  expected ray distance summed over every point and frame in each iteration;
- the whole model with either linear solver.
"""

from __future__ import annotations

import numpy as np
import pytest

from pm3opt.fast import solve_fast
from pm3opt.model import ray_projectors
from pm3opt.simulate import simulate
from pm3opt.statistical import estimate_pose_gaussian, fit_model


@pytest.fixture(scope="module")
def statistical_fit():
    return fit_model(simulate("TRM", noise_mm=0.388, seed=1, n_frames=40).problem, "statistical")


def test_banded_step_reaches_the_cyclic_reduction_optimum(statistical_fit):
    """Same steps to rounding: both stop after the same number of steps at the same point.

    1e-12 on F: two exact solvers of one linear system per step; the poses to 1e-9 mm and
    rad, well below the stopping tolerance (5e-7 relative change of Y).
    """
    final = statistical_fit.problem
    banded = solve_fast(final)
    reduction = solve_fast(final, linear_solver="cyclic-reduction")
    assert banded.converged and reduction.converged
    assert banded.iterations == reduction.iterations
    assert banded.objective == pytest.approx(reduction.objective, rel=1e-12)
    np.testing.assert_allclose(banded.translations_mm, reduction.translations_mm, rtol=0, atol=1e-9)
    np.testing.assert_allclose(banded.rotations, reduction.rotations, rtol=0, atol=1e-9)


def _reference_em(problem, rotations, noise_mm, iterations=200, tol=1e-7, min_std_mm=0.05, rotation_dof=False):
    """The EM of :func:`estimate_pose_gaussian` written as before its vectorisation (the reference)."""
    projectors = ray_projectors(problem)
    centred = problem.reference_mm - problem.reference_mm.mean(axis=0)
    offsets = problem.sources_mm[:, None, :] - np.einsum("kab,ib->kia", rotations, centred)
    rhs = np.einsum("kiab,kib->ka", projectors, offsets)
    used = problem.mask & (problem.data_weights > 0)
    n_dirs = 2.0 * used.sum() - (3.0 * np.sum(used.sum(axis=1) >= 3) if rotation_dof else 0.0)
    mean, cov = np.zeros(3), np.eye(3) * 100.0
    noise2 = 1.0 if noise_mm is None else noise_mm**2

    def e_step(mean, cov, noise2):
        prior = np.linalg.inv(cov)
        a_inv = np.linalg.inv(projectors.sum(axis=1) / noise2 + prior[None])
        return np.einsum("kab,kb->ka", a_inv, rhs / noise2 + prior @ mean), a_inv

    for _ in range(iterations):
        post, a_inv = e_step(mean, cov, noise2)
        new_mean = post.mean(axis=0)
        dev = post - new_mean
        new_cov = np.mean(a_inv + dev[:, :, None] * dev[:, None, :], axis=0)
        w, v = np.linalg.eigh(0.5 * (new_cov + new_cov.T))
        new_cov = (v * np.maximum(w, min_std_mm**2)) @ v.T
        resid = offsets - post[:, None, :]
        expected = np.einsum("kia,kiab,kib->", resid, projectors, resid) + np.einsum("kiab,kba->", projectors, a_inv)
        new_noise2 = max(float(expected) / n_dirs, 1e-8) if noise_mm is None else noise2
        change = max(np.max(np.abs(new_mean - mean)), np.max(np.abs(new_cov - cov))) / (1.0 + np.max(np.abs(new_cov)))
        change = max(change, abs(new_noise2 - noise2) / new_noise2)
        mean, cov, noise2 = new_mean, new_cov, new_noise2
        if change < tol:
            break
    return mean, cov, np.sqrt(noise2), e_step(mean, cov, noise2)[0]


@pytest.mark.parametrize(("noise_mm", "tilt"), [(None, False), (None, True), (0.3, True)])
def test_vectorised_em_equals_the_reference(noise_mm, tilt):
    """Same iterations, same estimates to rounding (1e-9 relative: the EM is a contraction)."""
    sim = simulate("TRM", noise_mm=0.388, seed=4, n_frames=40, missing_fraction=0.1)
    n_frames = sim.problem.n_frames
    rotations = np.broadcast_to(np.eye(3), (n_frames, 3, 3))
    if tilt:
        rotations = sim.truth_rotations
    mean, cov, noise, post = _reference_em(sim.problem, rotations, noise_mm, rotation_dof=tilt)
    fit = estimate_pose_gaussian(sim.problem, rotations, rotation_dof=tilt, noise_mm=noise_mm)
    np.testing.assert_allclose(fit.mean_mm, mean, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fit.covariance_mm2, cov, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fit.posterior_mean_mm, post, rtol=1e-9, atol=1e-9)
    assert fit.noise_mm == pytest.approx(noise, rel=1e-9)


def test_whole_model_agrees_with_either_linear_solver(statistical_fit):
    """Each round's solve stops at the tolerance, so the rounds' last digits differ: 1e-7 on F, 1e-6 mm.

    (Measured: F to 4e-9 relative, poses to 5e-9 mm and 4e-8 deg on noisy arcs.)
    """
    problem = simulate("TRM", noise_mm=0.388, seed=1, n_frames=40).problem
    reduction = fit_model(problem, "statistical", linear_solver="cyclic-reduction")
    fast = statistical_fit
    assert fast.solution.objective == pytest.approx(reduction.solution.objective, rel=1e-7)
    np.testing.assert_allclose(fast.result.translations_mm, reduction.result.translations_mm, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.result.rotations, reduction.result.rotations, rtol=0, atol=1e-7)
    np.testing.assert_allclose(fast.pose_sd, reduction.pose_sd, rtol=1e-6)


@pytest.mark.parametrize("statistical", [False, True])
def test_banded_template_assembles_the_same_matrix(statistical, rng):
    """The step's lower band (template and pose columns) holds the dense blocks' entries, each one exactly."""
    from pm3opt.fast import JointHessian

    problem = simulate("TRM", noise_mm=0.388, seed=2, n_frames=12, missing_fraction=0.1).problem
    if statistical:
        problem = fit_model(problem, "statistical").problem
    result = solve_fast(problem)
    model = JointHessian(problem)
    state = (result.points_mm, result.rotations, result.translations_mm)
    grad, blocks = model.gradient_and_blocks(*state)
    damping = rng.uniform(size=(problem.n_frames, model.block))
    band_grad, columns = model.gradient_and_hessian(*state, "banded")
    np.testing.assert_array_equal(band_grad, grad)
    upper = model.banded(blocks, damping)  # ab[m + r - c, c] = H[r, c], r <= c
    m, size = model.block, upper.shape[1]
    lower = np.zeros_like(upper)  # ab[r - c, c] = H[r, c], r >= c
    for offset in range(m + 1):
        lower[offset, : size - offset] = upper[m - offset, offset:]
    np.testing.assert_array_equal(model._fill_banded(columns, damping), lower)


def test_single_threaded_blas_nests_and_restores():
    """One BLAS thread inside (also nested and from several threads), the original count after.

    Counted on numpy's and scipy's BLAS (the libraries loaded with the core, those the
    solves use); a BLAS another package loads later is not limited and not counted.
    """
    import threading

    from pm3opt import blocktridiag
    from pm3opt.blocktridiag import single_threaded_blas

    with single_threaded_blas():
        pass  # creates the controller
    controller = blocktridiag._BLAS_STATE["controller"]

    def counts():
        return [lib["num_threads"] for lib in controller.info() if lib["user_api"] == "blas"]

    before = counts()
    with single_threaded_blas():
        with single_threaded_blas():
            assert set(counts()) <= {1}
        assert set(counts()) <= {1}  # the inner exit does not lift the outer limit
    assert counts() == before

    def work():
        for _ in range(50):
            with single_threaded_blas():
                pass

    threads = [threading.Thread(target=work) for _ in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert counts() == before
