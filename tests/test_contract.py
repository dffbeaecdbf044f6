"""The solver contract, held by every registered solver (production, cross-checks, tools).

Parametrised over :func:`pm3opt.solvers.solver_names`, so a solver registered later (by
this project or through the ``pm3opt.solvers`` entry point) is tested here without a
new test.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from pm3opt import objective, solvers
from pm3opt.errors import InputError
from pm3opt.result import Result
from pm3opt.simulate import simulate

NAMES = solvers.solver_names()


@pytest.fixture(scope="module")
def small_problem():
    # 8 frames of TRM with noise: w_t = 1, w_r = 0.1 make every solver converge quickly.
    return simulate("TRM", noise_mm=0.3, seed=2, n_frames=8, temporal_weight=1.0, rigid_weight=0.1).problem


def test_the_registry_holds_the_production_solvers_and_the_registered_cross_checks():
    assert NAMES[:3] == ["alternation", "pm3", "fast"]
    assert {"qp-alternation", "ipopt", "polish"} <= set(NAMES)  # registered by formulations' entry point
    assert solvers.solver_names(formulation=True) == ["alternation", "fast", "qp-alternation", "ipopt"]
    with pytest.raises(InputError, match="unknown solver 'nope'"):
        solvers.get_solver("nope")


@pytest.mark.parametrize("name", NAMES)
def test_every_solver_takes_the_common_options_by_keyword(name):
    parameters = inspect.signature(solvers.get_solver(name)).parameters
    for option in solvers.COMMON_OPTIONS:
        assert option in parameters, f"{name} lacks {option}"
        assert parameters[option].kind is inspect.Parameter.KEYWORD_ONLY
    own = set(solvers.registered()[name].options)
    assert own <= set(parameters), f"{name} declares options it does not take: {own - set(parameters)}"


@pytest.mark.parametrize("name", NAMES)
def test_every_solver_returns_one_consistent_result(name, small_problem):
    p = small_problem
    result = solvers.run(name, p, initial="pm3", tol=1e-9, max_iterations=None, track_objective=False)
    assert isinstance(result, Result) and result.solver == name
    assert result.points_mm.shape == (p.n_frames, p.n_points, 3)
    assert result.rotations.shape == (p.n_frames, 3, 3) and result.translations_mm.shape == (p.n_frames, 3)
    np.testing.assert_allclose(
        result.rotations @ result.rotations.transpose(0, 2, 1),
        np.broadcast_to(np.eye(3), (p.n_frames, 3, 3)),
        atol=1e-10,
    )
    value = objective(p, result.points_mm, result.rotations, result.translations_mm)
    assert result.objective == pytest.approx(value, rel=1e-12)  # the objective is F at the returned point
    assert result.objective_history.ndim == 1 and result.objective_history.size >= 1
    assert result.seconds >= 0 and result.iterations >= 0
    assert result.converged == (result.status in ("converged", "Solve_Succeeded"))
    assert isinstance(result.summary()["log"], list)


@pytest.mark.parametrize("name", solvers.solver_names(local=True))
def test_every_local_solver_starts_from_a_given_pose(name, small_problem):
    p = small_problem
    sim = simulate("TRM", noise_mm=0.3, seed=2, n_frames=8, temporal_weight=1.0, rigid_weight=0.1)
    result = solvers.run(name, p, initial=(sim.truth_rotations, sim.truth_translations_mm), tol=1e-9)
    assert result.info["initial"] == "given"


def test_an_option_no_solver_declares_is_refused_in_one_line(small_problem):
    with pytest.raises(InputError, match="unknown solver option"):
        solvers.run("alternation", small_problem, tolerance=1e-3)
