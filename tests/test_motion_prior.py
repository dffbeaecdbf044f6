"""The optional motion-prior term of the problem, in the core and in every formulation.

``prior = sum_k sum_i (y_ki - mu_i)^T Lambda_i (y_ki - mu_i)`` (``Problem.motion_prior_mean_mm``,
``Problem.motion_prior_precision``). Tolerances as in ``tests/test_formulations.py``: the
closed form against a dense solve to 1e-9 mm; formulations against each other 1e-9
relative in F and 1e-5 mm / 1e-5 deg (the alternations stop at a relative change of 1e-10).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from formulations import formulation_names, run_formulation
from pm3opt import variants as V
from pm3opt.alternation import solve_alternation
from pm3opt.errors import InputError
from pm3opt.pm3 import pm3_translations, solve_pm3
from pm3opt.problem import Problem, objective, objective_terms
from pm3opt.result import Result
from pm3opt.simulate import simulate
from pm3opt.ystep import YStep

#: Formulations that refuse a problem with the prior (an InputError naming the term).
#: Every other formulation must reach the same optimum of F_prior.
PRIOR_REFUSED: frozenset[str] = frozenset()


def random_prior(problem: Problem, seed: int = 0, scale: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A mean near the reference and random symmetric positive-definite precisions, (n, 3) and (n, 3, 3)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(problem.n_points, 3, 3))
    precision = scale * a @ a.transpose(0, 2, 1) + 0.05 * np.eye(3)
    return problem.reference_mm + rng.normal(0, 2.0, (problem.n_points, 3)), precision


def with_prior(problem: Problem, seed: int = 0, scale: float = 0.5) -> Problem:
    mean, precision = random_prior(problem, seed, scale)
    return problem.with_options(motion_prior_mean_mm=mean, motion_prior_precision=precision)


def generalised(problem: Problem, seed: int = 0) -> Problem:
    """Random data and interval weights and uneven per-axis weights (as in test_formulations)."""
    rng = np.random.default_rng(seed)
    return problem.with_options(
        data_weights=rng.uniform(0.5, 2.0, problem.mask.shape),
        interval_weights=rng.uniform(0.5, 2.0, problem.n_frames - 1),
        temporal_axis_weights=np.array([1.0, 0.5, 2.0]),
    )


def perturbed_poses(sim, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = sim.problem.n_frames
    turn = Rotation.from_rotvec(rng.normal(0, np.radians(1.5), (n, 3))).as_matrix()
    return turn @ sim.truth_rotations, sim.truth_translations_mm + rng.normal(0, 0.5, (n, 3))


def dense_ystep(problem: Problem, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """argmin_Y F_prior by one dense solve, assembled entry by entry (independent of the banded code)."""
    n_frames, n_points = problem.n_frames, problem.n_points
    size = 3 * n_frames * n_points

    def index(k: int, i: int) -> slice:
        return slice(3 * (k * n_points + i), 3 * (k * n_points + i) + 3)

    hessian = np.zeros((size, size))
    rhs = np.zeros(size)
    lam = problem.motion_prior_precision
    mu = problem.motion_prior_mean_mm
    for k in range(n_frames):
        for i in range(n_points):
            block = index(k, i)
            if problem.mask[k, i]:
                e = problem.directions[k, i]
                p = problem.data_weights[k, i] * (np.eye(3) - np.outer(e, e))
                hessian[block, block] += p
                rhs[block] += p @ problem.sources_mm[k]
            hessian[block, block] += problem.rigid_weight * np.eye(3)
            rhs[block] += problem.rigid_weight * (rotations[k] @ problem.reference_mm[i] + translations[k])
            if lam is not None and mu is not None:
                hessian[block, block] += lam[i]
                rhs[block] += lam[i] @ mu[i]
            if k + 1 < n_frames:
                weight = np.diag(problem.temporal_weight * problem.interval_weights[k] * problem.temporal_axis_weights)
                nxt = index(k + 1, i)
                hessian[block, block] += weight
                hessian[nxt, nxt] += weight
                hessian[block, nxt] -= weight
                hessian[nxt, block] -= weight
    return np.linalg.solve(hessian, rhs).reshape(n_frames, n_points, 3)


# ---------------------------------------------------------------------------- the field
def test_prior_field_validation_and_defaults():
    problem = simulate("TRM", n_frames=6).problem
    assert problem.motion_prior_mean_mm is None and problem.motion_prior_precision is None
    assert not problem.has_motion_prior and problem.is_paper_objective
    mean, precision = random_prior(problem)
    q = problem.with_options(motion_prior_mean_mm=mean, motion_prior_precision=precision)
    assert q.has_motion_prior and not q.is_paper_objective
    assert not q.motion_prior_precision.flags.writeable and not q.motion_prior_mean_mm.flags.writeable
    np.testing.assert_allclose(q.motion_prior_precision, precision, rtol=1e-15)
    # The prior survives the other copies, and both None removes it.
    assert q.with_weights(temporal_weight=0.5).has_motion_prior and q.with_mask(q.mask).has_motion_prior
    plain = q.with_options(motion_prior_mean_mm=None, motion_prior_precision=None)
    assert not plain.has_motion_prior and plain.is_paper_objective
    root = q.motion_prior_root()
    np.testing.assert_allclose(root @ root.transpose(0, 2, 1), precision, atol=1e-12)
    assert np.all(problem.motion_prior_root() == 0)
    # Positive semi-definite is allowed (a point without a prior, a rank-1 prior).
    singular = precision.copy()
    singular[0] = 0.0
    singular[1] = np.outer([1.0, 2.0, 0.5], [1.0, 2.0, 0.5])
    s = problem.with_options(motion_prior_mean_mm=mean, motion_prior_precision=singular)
    root = s.motion_prior_root()
    np.testing.assert_allclose(root @ root.transpose(0, 2, 1), singular, atol=1e-12)

    negative = np.concatenate([precision[:2], -precision[2:]])
    bad = {
        "given together": {"motion_prior_mean_mm": mean},
        r"motion_prior_mean_mm of shape \(4, 3\)": {"motion_prior_mean_mm": mean[:3],
                                                     "motion_prior_precision": precision},
        r"motion_prior_precision of shape \(4, 3, 3\)": {"motion_prior_mean_mm": mean,
                                                          "motion_prior_precision": precision[:, :2]},
        "must be finite": {"motion_prior_mean_mm": np.where(mean > 0, np.nan, mean),
                           "motion_prior_precision": precision},
        "symmetric": {"motion_prior_mean_mm": mean, "motion_prior_precision": precision + np.triu(np.ones((3, 3)), 1)},
        "positive semi-definite; point 2": {"motion_prior_mean_mm": mean, "motion_prior_precision": negative},
    }  # fmt: skip
    for message, options in bad.items():
        with pytest.raises(InputError, match=message):
            problem.with_options(**options)
    with pytest.raises(InputError, match="unknown problem option"):
        problem.with_options(motion_prior=(mean, precision))


def test_objective_terms_include_the_prior_by_hand():
    sim = simulate("TRM", noise_mm=0.3, n_frames=5, temporal_weight=0.5, rigid_weight=2.0)
    problem = with_prior(sim.problem, 1)
    rng = np.random.default_rng(2)
    y = sim.truth_points_mm + rng.normal(0, 1.0, sim.truth_points_mm.shape)
    rotations, translations = sim.truth_rotations, sim.truth_translations_mm
    expected = 0.0
    for k in range(problem.n_frames):
        for i in range(problem.n_points):
            dev = y[k, i] - problem.motion_prior_mean_mm[i]
            expected += dev @ problem.motion_prior_precision[i] @ dev
    terms = objective_terms(problem, y, rotations, translations)
    plain = objective_terms(sim.problem, y, rotations, translations)
    assert expected > 1.0 and terms["prior"] == pytest.approx(expected, rel=1e-12)
    assert plain["prior"] == 0.0
    for key in ("data", "temporal", "rigid"):
        assert terms[key] == plain[key]
    assert terms["objective"] == pytest.approx(
        terms["data"] + 0.5 * terms["temporal"] + 2.0 * terms["rigid"] + expected, rel=1e-12
    )
    assert objective(problem, y, rotations, translations) == terms["objective"]


# ---------------------------------------------------------------------------- core solvers
@pytest.mark.parametrize("seed", range(4))
def test_ystep_with_prior_equals_dense_solve(seed):
    rng = np.random.default_rng(seed)
    sim = simulate(
        ["TRM", "RM-all", "TM", "TRM-si"][seed], noise_mm=0.388, seed=seed, n_frames=int(rng.integers(4, 12)),
        missing_fraction=0.2, temporal_weight=float(10 ** rng.uniform(-3, 0)),
        rigid_weight=float(10 ** rng.uniform(-2, 0)),
    )  # fmt: skip
    problem = generalised(sim.problem, seed) if seed % 2 else sim.problem
    mean, precision = random_prior(problem, seed)
    if seed == 3:  # a singular prior: none on point 0, rank 1 on point 1
        precision[0] = 0.0
        precision[1] = np.outer([0.3, -1.0, 2.0], [0.3, -1.0, 2.0])
    q = problem.with_options(motion_prior_mean_mm=mean, motion_prior_precision=precision)
    rotations, translations = perturbed_poses(sim, seed)
    y = YStep(q).solve(rotations, translations)
    y_dense = dense_ystep(q, rotations, translations)
    assert np.max(np.abs(y - y_dense)) <= 1e-9
    # The prior matters: without it the minimiser moves by much more than the tolerance.
    assert np.max(np.abs(YStep(problem).solve(rotations, translations) - y)) > 1e-3
    np.testing.assert_allclose(dense_ystep(problem, rotations, translations),
                               YStep(problem).solve(rotations, translations), atol=1e-9)  # fmt: skip


def test_pm3_translations_with_prior_have_zero_gradient():
    sim = simulate("TRM", noise_mm=0.388, seed=5, n_frames=10, missing_fraction=0.2)
    q = with_prior(generalised(sim.problem, 5), 5)
    w_t = 0.7
    translations = pm3_translations(q, w_t)
    x = q.reference_mm
    identity = np.broadcast_to(np.eye(3), (q.n_frames, 3, 3))
    scaled = q.with_weights(temporal_weight=w_t)

    def f(t: np.ndarray) -> float:  # data + w_t n temporal(T) + prior at y = x + T; rigid is exactly 0
        return objective_terms(scaled, x[None] + t[:, None, :], identity, t)["objective"]

    def gradient(t: np.ndarray, h: float = 1e-3) -> np.ndarray:  # central differences: exact for a quadratic
        g = np.zeros(t.size)
        for j in range(t.size):
            step = np.zeros(t.size)
            step[j] = h
            g[j] = (f(t + step.reshape(t.shape)) - f(t - step.reshape(t.shape))) / (2 * h)
        return g

    away = np.max(np.abs(gradient(translations + 1.0)))
    assert away > 10.0
    assert np.max(np.abs(gradient(translations))) <= 1e-7 * away
    # Without the prior the translations differ (the term is used).
    plain = q.with_options(motion_prior_mean_mm=None, motion_prior_precision=None)
    assert np.max(np.abs(pm3_translations(plain, w_t) - translations)) > 1e-2
    result = solve_pm3(q)
    assert result.objective == pytest.approx(objective(q, result.points_mm, result.rotations, result.translations_mm))


def test_alternation_with_prior_is_monotone_and_its_fixed_point_is_stationary():
    sim = simulate("TRM", noise_mm=0.388, seed=2, n_frames=20, temporal_weight=0.1, rigid_weight=1.0)
    q = with_prior(sim.problem, 2)
    result = solve_alternation(q, tol=1e-12)
    history = result.objective_history
    assert result.converged and np.all(np.diff(history) <= 1e-9 * np.abs(history[:-1]))
    assert result.objective == pytest.approx(objective(q, result.points_mm, result.rotations, result.translations_mm))
    # Y is the Y-step of the final poses (with the prior).
    y = dense_ystep(q, result.rotations, result.translations_mm)
    assert np.max(np.abs(y - result.points_mm)) <= 1e-6


# ---------------------------------------------------------------------------- cross-check formulations
def test_qp_ystep_with_prior_equals_closed_form_and_stays_dpp():
    pytest.importorskip("cvxpy")
    from formulations.qp_ystep import QPYStep

    sim = simulate(
        "TRM", noise_mm=0.44, seed=1, n_frames=12, missing_fraction=0.2, temporal_weight=0.3, rigid_weight=0.7
    )
    q = with_prior(generalised(sim.problem, 1), 1)
    qp = QPYStep(q)
    assert qp.cvxpy_problem.is_dcp() and qp.cvxpy_problem.is_dpp()
    rotations, translations = perturbed_poses(sim, 1)
    y_qp = qp.solve(rotations, translations)
    y_cf = YStep(q).solve(rotations, translations)
    f_cf = objective(q, y_cf, rotations, translations)
    assert qp.status == "optimal"
    assert np.max(np.linalg.norm(y_qp - y_cf, axis=-1)) <= 1e-6
    assert qp.objective_value == pytest.approx(f_cf, rel=1e-9)
    assert objective_terms(q, y_cf, rotations, translations)["prior"] > 0.1 * f_cf  # the term carries weight


def test_nlp_objective_includes_the_prior():
    casadi = pytest.importorskip("casadi")
    from formulations.ipopt_joint import build_nlp

    sim = simulate("TRM", noise_mm=0.44, n_frames=12, missing_fraction=0.2, temporal_weight=0.3, rigid_weight=0.7)
    q = with_prior(generalised(sim.problem, 4), 4)
    rotations, translations = perturbed_poses(sim, 4)
    points = sim.truth_points_mm + np.random.default_rng(4).normal(0, 0.5, sim.truth_points_mm.shape)
    nlp, _ = build_nlp(q)
    f = casadi.Function("f", [nlp["x"]], [nlp["f"]])
    z = np.concatenate([points.ravel(), Rotation.from_matrix(rotations).as_rotvec().ravel(), translations.ravel()])
    terms = objective_terms(q, points, rotations, translations)
    assert terms["prior"] > 1.0
    assert float(f(z)) == pytest.approx(terms["objective"], rel=1e-12)


@pytest.fixture(scope="module")
def prior_problem() -> Problem:
    """The contract problem of test_formulations (16 frames of TRM, 15% missing, all weight arrays) with a prior."""
    sim = simulate(
        "TRM", noise_mm=0.3, seed=3, n_frames=16, missing_fraction=0.15, temporal_weight=1.0, rigid_weight=0.1
    )
    return with_prior(generalised(sim.problem, 0), 0)


@pytest.fixture(scope="module")
def prior_optimum(prior_problem) -> Result:
    pytest.importorskip("casadi")
    from formulations.ipopt_joint import solve_ipopt

    return solve_ipopt(prior_problem, ipopt_tol=1e-12)


@pytest.mark.parametrize("name", formulation_names())
def test_every_formulation_reaches_the_same_optimum_with_the_prior(name, prior_problem, prior_optimum):
    if name in PRIOR_REFUSED:
        with pytest.raises(InputError, match="motion-prior term is not supported"):
            run_formulation(name, prior_problem, tol=1e-10, max_iterations=5000)
        return
    result = run_formulation(name, prior_problem, tol=1e-10, max_iterations=5000)
    assert isinstance(result, Result)
    assert result.converged, result.status
    value = objective(prior_problem, result.points_mm, result.rotations, result.translations_mm)
    assert result.objective == pytest.approx(value, rel=1e-12)
    assert result.objective == pytest.approx(prior_optimum.objective, rel=1e-9)
    assert np.max(np.linalg.norm(result.points_mm - prior_optimum.points_mm, axis=-1)) <= 1e-5
    angle = Rotation.from_matrix(result.rotations.transpose(0, 2, 1) @ prior_optimum.rotations).magnitude()
    assert np.degrees(angle.max()) <= 1e-5


def test_the_prior_changes_the_optimum(prior_problem, prior_optimum):
    # A formulation that ignored the term could not agree with the others above.
    plain = prior_problem.with_options(motion_prior_mean_mm=None, motion_prior_precision=None)
    other = solve_alternation(plain, tol=1e-10)
    assert np.max(np.linalg.norm(other.points_mm - prior_optimum.points_mm, axis=-1)) > 1e-1
    terms = objective_terms(prior_problem, prior_optimum.points_mm, prior_optimum.rotations,
                            prior_optimum.translations_mm)  # fmt: skip
    assert terms["prior"] > 0.05 * terms["objective"]


# ---------------------------------------------------------------------------- variants on the core term
def test_variants_use_the_core_term():
    sim = simulate("TRM", noise_mm=0.388, seed=2, n_frames=20)
    problem = sim.problem.with_weights(temporal_weight=0.1, rigid_weight=1.0)
    prior = V.estimate_motion_prior(problem, iterations=30)
    q = V.with_motion_prior(problem, prior)
    np.testing.assert_array_equal(q.motion_prior_mean_mm, prior.mean_mm)
    np.testing.assert_allclose(q.motion_prior_precision, prior.precision, rtol=1e-12)
    assert isinstance(V.PriorYStep(problem, prior), YStep)
    result = V.solve_motion_prior(problem, prior=prior, tol=1e-10)
    core = solve_alternation(q, tol=1e-10, max_iterations=2000, pm3_temporal_weight=problem.temporal_weight)
    assert result.iterations == core.iterations and result.converged
    np.testing.assert_array_equal(result.points_mm, core.points_mm)
    assert result.objective == core.objective == result.info["terms"]["objective"]
    pm3 = V.solve_motion_prior(problem, prior=prior, six_dof=False)
    np.testing.assert_array_equal(pm3.translations_mm, pm3_translations(q))


def test_reduced_problem_with_prior_is_min_over_points_and_translations(prior_problem, prior_optimum):
    from formulations.reduced import reduced_problem

    reduced = reduced_problem(prior_problem)
    assert reduced.value(prior_optimum.rotations) == pytest.approx(prior_optimum.objective, rel=1e-9)
    points, translations = reduced.minimiser(prior_optimum.rotations)
    assert np.max(np.linalg.norm(points - prior_optimum.points_mm, axis=-1)) <= 1e-5
    assert np.max(np.abs(translations - prior_optimum.translations_mm)) <= 1e-5
    # At other rotations r^T Q r is F at the minimising (Y, T) (with the prior).
    turn = Rotation.from_rotvec(np.random.default_rng(7).normal(0, 0.1, (prior_problem.n_frames, 3))).as_matrix()
    rotations = turn @ prior_optimum.rotations
    points, translations = reduced.minimiser(rotations)
    value = objective(prior_problem, points, rotations, translations)
    assert reduced.value(rotations) == pytest.approx(value, rel=1e-9)


def test_certificate_with_prior_certifies_the_alternation_optimum(prior_problem, prior_optimum):
    from formulations.certificate import certify

    result = solve_alternation(prior_problem, tol=1e-10)
    certificate = certify(prior_problem, result)
    assert certificate.certified
    assert certificate.candidate_objective == pytest.approx(prior_optimum.objective, rel=1e-9)
    assert certificate.lower_bound <= result.objective * (1 + 1e-12)
