"""Cross-check formulations: the cvxpy QP Y-step, the casadi/IPOPT joint NLP, the registry.

Tolerances and their reasons:

- QP Y-step vs closed form: 1e-6 mm per point and 1e-9 relative in F (the issue's
  acceptance); Clarabel runs at gaps of 1e-12 (:data:`CLARABEL_SETTINGS`), so both hold
  with orders of magnitude to spare.
- Formulations against each other: the alternations stop at a relative change of Y of
  1e-10 and converge linearly, so their points are within about 1e-7 mm of the optimum;
  1e-5 mm and 1e-5 deg leave room for the slower of them, 1e-9 relative in F is the
  issue's acceptance.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from formulations import FORMULATIONS, compare_formulations, formulation_names, run_formulation
from formulations.ipopt_joint import SMALL_ANGLE_T, build_nlp, rodrigues_coefficients, solve_ipopt
from formulations.qp_ystep import QPYStep, check_status, ray_normal_bases, solve_qp_alternation
from pm3opt import solvers
from pm3opt.alternation import solve_alternation
from pm3opt.errors import InputError, SolverError
from pm3opt.problem import Problem, objective, objective_terms
from pm3opt.result import Result
from pm3opt.simulate import PAPER_NOISE_MM, SCENARIOS, simulate
from pm3opt.ystep import YStep

casadi = pytest.importorskip("casadi")
cvxpy = pytest.importorskip("cvxpy")


def generalised(problem: Problem, seed: int = 0) -> Problem:
    """The problem with random data and interval weights and uneven per-axis weights."""
    rng = np.random.default_rng(seed)
    return problem.with_options(
        data_weights=rng.uniform(0.5, 2.0, problem.mask.shape),
        interval_weights=rng.uniform(0.5, 2.0, problem.n_frames - 1),
        temporal_axis_weights=np.array([1.0, 0.5, 2.0]),
    )


def perturbed_poses(sim, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Poses near the truth: a random rotation of up to ~3 deg and a shift of ~0.5 mm per frame."""
    rng = np.random.default_rng(seed)
    n = sim.problem.n_frames
    turn = Rotation.from_rotvec(rng.normal(0, np.radians(1.5), (n, 3))).as_matrix()
    return turn @ sim.truth_rotations, sim.truth_translations_mm + rng.normal(0, 0.5, (n, 3))


def assert_qp_matches_closed_form(problem: Problem, rotations, translations) -> None:
    qp = QPYStep(problem)
    y_qp = qp.solve(rotations, translations)
    y_cf = YStep(problem).solve(rotations, translations)
    f_cf = objective(problem, y_cf, rotations, translations)
    assert qp.status == "optimal"
    assert np.max(np.linalg.norm(y_qp - y_cf, axis=-1)) <= 1e-6
    assert abs(qp.objective_value - f_cf) <= 1e-9 * abs(f_cf)
    assert abs(objective(problem, y_qp, rotations, translations) - f_cf) <= 1e-9 * abs(f_cf)


# ---------------------------------------------------------------------------- ray bases
def test_ray_normal_bases_are_orthonormal_and_span_the_projector():
    rng = np.random.default_rng(1)
    e = rng.normal(size=(200, 3))
    e = np.concatenate([e, np.eye(3), -np.eye(3), [[1, 1, 0], [0, 1, 1]]])
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    b = ray_normal_bases(e)
    assert b.shape == (e.shape[0], 2, 3)
    np.testing.assert_allclose(np.einsum("kab,kb->ka", b, e), 0, atol=1e-15)
    np.testing.assert_allclose(b @ b.transpose(0, 2, 1), np.broadcast_to(np.eye(2), (e.shape[0], 2, 2)), atol=1e-14)
    projector = np.eye(3) - e[:, :, None] * e[:, None, :]
    np.testing.assert_allclose(b.transpose(0, 2, 1) @ b, projector, atol=1e-14)
    assert np.all(ray_normal_bases(np.zeros((2, 3))) == 0)


# ---------------------------------------------------------------------------- QP Y-step
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_qp_ystep_equals_closed_form_on_paper_scenarios(name):
    for noise in (0.0, *PAPER_NOISE_MM):
        for weights in ({"temporal_weight": 1e-6, "rigid_weight": 1.0}, {"temporal_weight": 1.0, "rigid_weight": 1e-6}):
            sim = simulate(name, noise_mm=noise, seed=7, **weights)
            assert_qp_matches_closed_form(sim.problem, *perturbed_poses(sim))


@pytest.mark.parametrize("seed", range(20))
def test_qp_ystep_equals_closed_form_with_missing_detections_and_weights(seed):
    rng = np.random.default_rng(100 + seed)
    name = list(SCENARIOS)[seed % len(SCENARIOS)]
    sim = simulate(
        name, noise_mm=float(rng.choice(PAPER_NOISE_MM)), seed=seed, n_frames=int(rng.integers(5, 60)),
        missing_fraction=float(rng.uniform(0.05, 0.5)), temporal_weight=float(10 ** rng.uniform(-6, 0)),
        rigid_weight=float(10 ** rng.uniform(-6, 0)),
    )  # fmt: skip
    problem = generalised(sim.problem, seed) if seed % 2 else sim.problem
    assert problem.mask.sum() < problem.mask.size
    assert_qp_matches_closed_form(problem, *perturbed_poses(sim, seed))


def test_qp_ystep_is_dcp_dpp_and_compiled_once():
    sim = simulate("TRM", noise_mm=0.22, n_frames=10, temporal_weight=0.1, rigid_weight=1.0)
    qp = QPYStep(sim.problem)
    assert qp.cvxpy_problem.is_dcp() and qp.cvxpy_problem.is_dpp()
    rotations, translations = perturbed_poses(sim)
    y1 = qp.solve(rotations, translations)
    compiled = qp.cvxpy_problem._cache.param_prog
    assert compiled is not None
    y2 = qp.solve(rotations, translations + 1.0)
    assert qp.cvxpy_problem._cache.param_prog is compiled  # same compiled program, new parameter value
    assert qp.solves == 2 and np.max(np.abs(y2 - y1)) > 0.1
    np.testing.assert_allclose(y2, YStep(sim.problem).solve(rotations, translations + 1.0), atol=1e-9)


def test_qp_ystep_refuses_anything_but_optimal():
    with pytest.raises(SolverError, match="optimal_inaccurate"):
        check_status("optimal_inaccurate")
    with pytest.raises(SolverError, match="user_limit"):
        check_status("user_limit")
    check_status("optimal")
    sim = simulate("TRM", noise_mm=0.22, n_frames=10, temporal_weight=0.1, rigid_weight=1.0)
    # Unreachable tolerances: Clarabel stops at its iteration cap with "AlmostSolved",
    # which cvxpy reports as optimal_inaccurate; the Y-step must refuse it.
    impossible = {"max_iter": 2, "tol_gap_abs": 1e-300, "tol_gap_rel": 1e-300, "tol_feas": 1e-300}
    qp = QPYStep(sim.problem, impossible)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # cvxpy's own "may be inaccurate" warning
        with pytest.raises(SolverError, match="optimal_inaccurate"):
            qp.solve(*perturbed_poses(sim))
    assert qp.status == "optimal_inaccurate" and qp.objective_value is not None


# ---------------------------------------------------------------------------- Rodrigues
def test_rodrigues_branch_is_finite_and_smooth_at_zero_and_at_the_switch():
    t = casadi.SX.sym("t")
    a, b = rodrigues_coefficients(t)
    values = casadi.Function("ab", [t], [a, b, casadi.gradient(a, t), casadi.gradient(b, t),
                                        casadi.hessian(a, t)[0], casadi.hessian(b, t)[0]])  # fmt: skip
    at_zero = np.array([float(v) for v in values(0.0)])
    np.testing.assert_allclose(at_zero, [1, 0.5, -1 / 6, -1 / 24, 1 / 60, 1 / 360], rtol=1e-12)
    below = np.array([float(v) for v in values(SMALL_ANGLE_T * (1 - 1e-9))])
    above = np.array([float(v) for v in values(SMALL_ANGLE_T * (1 + 1e-9))])
    np.testing.assert_allclose(below, above, rtol=1e-6)


@pytest.mark.parametrize("angle_rad", [0.0, 1e-12, 1e-6, 1e-2, 0.0999, 0.1001, 0.5, 3.0])
def test_rodrigues_matches_scipy_with_finite_hessian(angle_rad):
    rng = np.random.default_rng(3)
    axis = rng.normal(size=3)
    w_value = angle_rad * axis / np.linalg.norm(axis)
    w = casadi.SX.sym("w", 3)
    angle2 = casadi.sumsqr(w)
    a, b = rodrigues_coefficients(angle2)
    cross = casadi.skew(w)
    r = casadi.SX.eye(3) + a * cross + b * (cross @ cross)
    matrix = np.array(casadi.Function("r", [w], [r])(w_value))
    np.testing.assert_allclose(matrix, Rotation.from_rotvec(w_value).as_matrix(), atol=1e-14)
    hessian = np.array(casadi.Function("h", [w], [casadi.hessian(casadi.sum1(casadi.vec(r)), w)[0]])(w_value))
    assert np.all(np.isfinite(hessian))


# ---------------------------------------------------------------------------- IPOPT
def test_nlp_objective_is_F_with_generalised_weights():
    sim = simulate("TRM", noise_mm=0.44, n_frames=12, missing_fraction=0.2, temporal_weight=0.3, rigid_weight=0.7)
    problem = generalised(sim.problem, 4)
    rotations, translations = perturbed_poses(sim, 4)
    points = sim.truth_points_mm + np.random.default_rng(4).normal(0, 0.5, sim.truth_points_mm.shape)
    nlp, sizes = build_nlp(problem)
    f = casadi.Function("f", [nlp["x"]], [nlp["f"]])
    z = np.concatenate([points.ravel(), Rotation.from_matrix(rotations).as_rotvec().ravel(), translations.ravel()])
    terms = objective_terms(problem, points, rotations, translations)
    assert all(terms[key] > 1 for key in ("data", "temporal", "rigid"))  # every term is exercised
    assert float(f(z)) == pytest.approx(terms["objective"], rel=1e-12)
    assert sizes == (points.size, 3 * problem.n_frames, 3 * problem.n_frames)


def test_ipopt_from_production_finds_no_lower_objective_and_from_pm3_the_same():
    # Paper-temporal weights: the alternation converges in a few iterations to the optimum.
    sim = simulate("TRM", noise_mm=0.44, seed=2, temporal_weight=1.0, rigid_weight=1e-6)
    production = solve_alternation(sim.problem, tol=1e-12)
    assert production.converged
    warm = solve_ipopt(sim.problem, initial=production)
    cold = solve_ipopt(sim.problem)
    for result in (warm, cold):
        assert result.status == "Solve_Succeeded" and result.converged
        assert result.objective >= production.objective * (1 - 1e-9)
        assert result.objective == pytest.approx(production.objective, rel=1e-9)
        assert result.info["ipopt_objective"] == pytest.approx(result.objective, rel=1e-12)
    assert warm.iterations <= cold.iterations


def test_ipopt_status_is_passed_through():
    sim = simulate("TRM", noise_mm=0.44, n_frames=10, temporal_weight=0.1, rigid_weight=1.0)
    result = solve_ipopt(sim.problem, max_iterations=1)
    assert result.status == "Maximum_Iterations_Exceeded"
    assert not result.converged and result.iterations == 1
    with pytest.raises(InputError, match="tol"):
        solve_ipopt(sim.problem, tol=0.0)


def test_ipopt_starts_from_a_given_pose_pair():
    sim = simulate("RM-all", noise_mm=0.0, n_frames=10, temporal_weight=1.0, rigid_weight=0.1)
    result = solve_ipopt(sim.problem, initial=(sim.truth_rotations, sim.truth_translations_mm))
    assert result.converged and result.info["initial"] == "given"
    assert result.rotations.shape == (10, 3, 3) and result.translations_mm.shape == (10, 3)


# ---------------------------------------------------------------------------- registry
def test_registry_holds_production_and_cross_checks_and_sees_new_registrations():
    names = formulation_names()
    assert names[0] == "alternation"
    assert {"alternation", "qp-alternation", "ipopt"} <= set(FORMULATIONS)
    assert "pm3" not in FORMULATIONS
    assert len(FORMULATIONS) == len(names) == len(set(names))
    assert FORMULATIONS["qp-alternation"] is solve_qp_alternation
    solvers.register("alternation-copy", "pm3opt.alternation:solve_alternation")
    try:
        assert "alternation-copy" in FORMULATIONS and "alternation-copy" in formulation_names()
        assert FORMULATIONS["alternation-copy"] is solve_alternation
    finally:
        solvers.unregister("alternation-copy")
    assert "alternation-copy" not in FORMULATIONS
    with pytest.raises(KeyError):
        FORMULATIONS["pm3"]
    with pytest.raises(InputError, match="unknown formulation"):
        run_formulation("nope", None)


def test_run_passes_common_options_and_the_solvers_own_and_refuses_unknown_ones():
    seen = {}

    def fake(problem, *, initial=None, tol=None, max_iterations=None, track_objective=True, mine=0):
        seen.update(problem=problem, initial=initial, tol=tol, mine=mine)
        return "ran"

    solvers.register("fake", fake, options=("mine",))
    try:
        # ipopt_tol belongs to another registered solver: fake does not get it.
        assert run_formulation("fake", "P", tol=1e-3, initial="pm3", mine=2, ipopt_tol=1e-9) == "ran"
        assert seen == {"problem": "P", "initial": "pm3", "tol": 1e-3, "mine": 2}
        with pytest.raises(InputError, match="unknown solver option"):
            run_formulation("fake", "P", tolerance=1e-3)
    finally:
        solvers.unregister("fake")


@pytest.fixture(scope="module")
def contract_problem() -> Problem:
    """16 frames of TRM with 15% missing detections and all three optional weight arrays.

    Weights w_t = 1, w_r = 0.1: rotations are constrained enough for the alternation to
    converge in a few dozen iterations (under the paper-rigid reading it needs thousands).
    """
    sim = simulate(
        "TRM", noise_mm=0.3, seed=3, n_frames=16, missing_fraction=0.15, temporal_weight=1.0, rigid_weight=0.1
    )
    return generalised(sim.problem, 0)


@pytest.fixture(scope="module")
def contract_optimum(contract_problem) -> Result:
    return solve_ipopt(contract_problem, ipopt_tol=1e-12)


@pytest.mark.parametrize("name", formulation_names())
def test_every_formulation_reaches_the_same_optimum(name, contract_problem, contract_optimum):
    result = run_formulation(name, contract_problem, tol=1e-10, max_iterations=5000)
    n, k = contract_problem.n_points, contract_problem.n_frames
    assert isinstance(result, Result)
    assert result.converged, result.status
    assert result.points_mm.shape == (k, n, 3) and result.rotations.shape == (k, 3, 3)
    assert result.translations_mm.shape == (k, 3) and result.seconds > 0
    value = objective(contract_problem, result.points_mm, result.rotations, result.translations_mm)
    assert result.objective == pytest.approx(value, rel=1e-12)
    assert result.objective == pytest.approx(contract_optimum.objective, rel=1e-9)
    assert np.max(np.linalg.norm(result.points_mm - contract_optimum.points_mm, axis=-1)) <= 1e-5
    angle = Rotation.from_matrix(result.rotations.transpose(0, 2, 1) @ contract_optimum.rotations).magnitude()
    assert np.degrees(angle.max()) <= 1e-5
    np.testing.assert_allclose(np.linalg.det(result.rotations), 1.0, atol=1e-12)


def test_the_optional_weights_change_the_optimum(contract_problem, contract_optimum):
    # The contract problem's weights matter: the paper's F has another optimum, so a
    # formulation that ignored them could not agree with the others above.
    plain = contract_problem.with_options(
        data_weights=contract_problem.mask.astype(float),
        interval_weights=np.ones(contract_problem.n_frames - 1), temporal_axis_weights=np.ones(3),
    )  # fmt: skip
    assert plain.is_paper_objective and not contract_problem.is_paper_objective
    other = solve_ipopt(plain, ipopt_tol=1e-12)
    assert np.max(np.linalg.norm(other.points_mm - contract_optimum.points_mm, axis=-1)) > 1e-2


def test_compare_formulations_tabulates_against_the_baseline(contract_problem):
    comparison = compare_formulations(
        contract_problem, ["ipopt", "alternation"], common={"tol": 1e-10}, options={"ipopt": {"ipopt_tol": 1e-12}}
    )
    assert [row["formulation"] for row in comparison.rows] == ["alternation", "ipopt"]
    base, ipopt = comparison.rows
    assert base["objective_rel_diff"] == 0 and base["max_point_diff_mm"] == 0 and base["max_rotation_diff_deg"] == 0
    assert abs(ipopt["objective_rel_diff"]) <= 1e-9 and ipopt["max_point_diff_mm"] <= 1e-5
    assert ipopt["status"] == "Solve_Succeeded" and comparison.results["ipopt"].solver == "ipopt"
    with pytest.raises(InputError, match="unknown formulation 'pm3'"):
        compare_formulations(contract_problem, ["pm3"])


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_ipopt_agrees_with_production_on_every_paper_scenario_paper_temporal(name):
    # The acceptance where the alternation converges (paper-temporal reading):
    # IPOPT from the production result finds no lower F (1e-9 relative), and from PM3 the same F.
    for noise in (0.0, *PAPER_NOISE_MM):
        problem = simulate(name, noise_mm=noise, seed=1, temporal_weight=1.0, rigid_weight=1e-6).problem
        production = solve_alternation(problem, track_objective=False)
        assert production.converged
        warm = solve_ipopt(problem, initial=production)
        cold = solve_ipopt(problem)
        assert warm.converged and cold.converged
        assert warm.objective >= production.objective * (1 - 1e-9)
        assert cold.objective == pytest.approx(production.objective, rel=1e-9)
