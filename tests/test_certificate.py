"""Reduced problem, certificate, SDP bound, multi-start and ``pm3opt certify`` (formulations/)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from formulations.certificate import certify, multipliers, polish
from formulations.multistart import multistart
from formulations.reduced import band_fraction, reduced_problem, rotation_vector
from formulations.sdp import dual_bound, first_frames, relaxation_constraints, sdp_bound
from pm3opt.alternation import solve_alternation
from pm3opt.cli import main
from pm3opt.errors import InputError
from pm3opt.problem import WEIGHT_READINGS, objective
from pm3opt.simulate import simulate
from pm3opt.ystep import YStep


def weights(reading: str) -> dict[str, Any]:
    """Keyword weights of a reading, for :func:`simulate`."""
    return dict(WEIGHT_READINGS[reading])


RIGID = weights("paper-rigid")


@pytest.fixture(scope="module")
def rm_si():
    """Noise-free rotation about si, paper-rigid weights, its reduced problem and alternation result."""
    sim = simulate("RM-si", **RIGID)
    reduced = reduced_problem(sim.problem)
    return sim, reduced, solve_alternation(sim.problem, track_objective=False)


def _general_problem(rng):
    """TRM with noise, missing detections and non-default data, interval and axis weights."""
    sim = simulate("TRM", noise_mm=0.388, seed=2, missing_fraction=0.15, n_frames=12, **RIGID)
    p = sim.problem
    return p.with_options(
        data_weights=rng.uniform(0.2, 2.0, p.mask.shape),
        interval_weights=rng.uniform(0.5, 3.0, p.n_frames - 1),
        temporal_axis_weights=np.array([0.5, 2.0, 1.5]),
        temporal_weight=0.3,
    )


def _prior_problem(rng):
    """The general problem plus a motion prior (random mean near the reference, SPD precisions)."""
    problem = _general_problem(rng)
    a = rng.normal(size=(problem.n_points, 3, 3))
    precision = 0.5 * a @ a.transpose(0, 2, 1) + 0.05 * np.eye(3)
    mean = problem.reference_mm + rng.normal(0.0, 2.0, (problem.n_points, 3))
    return problem.with_options(motion_prior_mean_mm=mean, motion_prior_precision=precision)


@pytest.mark.parametrize("reading", ["paper-rigid", "paper-temporal", "general", "motion-prior"])
def test_quadratic_form_equals_objective_at_minimiser(reading, rng):
    if reading == "general":
        problem = _general_problem(rng)
    elif reading == "motion-prior":
        problem = _prior_problem(rng)
    else:
        problem = simulate("TRM", noise_mm=0.22, seed=1, n_frames=15, **weights(reading)).problem
    reduced = reduced_problem(problem)
    assert np.allclose(reduced.matrix, reduced.matrix.T)
    for seed in range(3):
        rotations = Rotation.random(problem.n_frames, random_state=seed).as_matrix()
        points, translations = reduced.minimiser(rotations)
        value = objective(problem, points, rotations, translations)
        # Both sides are F up to rounding of terms of size |P s|^2 ~ 1e2 per detection.
        assert reduced.value(rotations) == pytest.approx(value, rel=1e-9, abs=1e-9)
        # (Y, T) is the minimiser: no perturbation of T (with Y re-solved) lowers F.
        ystep = YStep(problem)
        for _ in range(3):
            shifted = translations + 0.05 * rng.standard_normal(translations.shape)
            assert objective(problem, ystep.solve(rotations, shifted), rotations, shifted) > value


def test_reduced_matrix_is_not_banded_but_nearly_block_diagonal(rm_si):
    _, reduced, _ = rm_si
    outside = band_fraction(reduced.matrix, reduced.n_frames, bandwidth=1)
    assert 0.0 < outside < 1e-3  # dense (every frame couples), but the coupling decays fast


def test_certificate_holds_for_noise_free_rotation(rm_si):
    _, reduced, result = rm_si
    rotations, _ = polish(reduced, result.rotations)
    cert = certify(reduced, rotations)
    assert cert.certified and cert.exact, cert.summary()
    assert cert.gradient_norm < 1e-8
    # Noise-free: F is the temporal term of the true motion only, tiny.
    assert cert.objective < 1e-4
    assert cert.lower_bound == pytest.approx(cert.objective, abs=1e-9)
    # S r = 0 at the stationary point, and r^T S r = 0 by construction.
    lam, mu, qr = multipliers(reduced, rotations)
    s_r = qr - np.concatenate([np.einsum("kcb,kba->kac", rotations, lam).reshape(-1), [mu]])
    assert np.linalg.norm(s_r) < 1e-8


def test_redundant_multipliers_certify_where_orthogonality_alone_does_not():
    """Noise-free TM under paper-rigid: the global minimum (the truth, polished) fails the plain
    test but passes with the multipliers of the redundant constraints."""
    sim = simulate("TM", n_frames=10, **RIGID)
    reduced = reduced_problem(sim.problem)
    rotations, _ = polish(reduced, sim.truth_rotations)
    plain = certify(reduced, rotations, redundant=False)
    strong = certify(reduced, rotations)
    assert not plain.certified and plain.min_eigenvalue < -1e-3
    assert strong.certified and strong.method == "redundant"
    assert strong.redundant_min_eigenvalue >= -strong.eigenvalue_floor
    assert plain.lower_bound < strong.lower_bound <= strong.objective


def test_certificate_of_paper_temporal_reading():
    sim = simulate("RM-si", **weights("paper-temporal"))
    result = solve_alternation(sim.problem)
    cert = certify(sim.problem, result)
    assert result.converged and cert.certified
    assert cert.candidate_objective == pytest.approx(result.objective)


def test_certificate_fails_at_a_worse_stationary_point(rm_si):
    """Alternation started from rotations flipped by 180 deg converges to a worse local minimum."""
    sim, reduced, result = rm_si
    flipped = np.broadcast_to(Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix(), (sim.problem.n_frames, 3, 3))
    stuck = solve_alternation(
        sim.problem, initial=(flipped, sim.truth_translations_mm), max_iterations=300, track_objective=False
    )
    rotations, _ = polish(reduced, stuck.rotations)
    # The redundant search cannot succeed here (its bound stays below the global minimum);
    # a few iterations show it, the default 50 would only cost time.
    worse = certify(reduced, rotations, max_iterations=5)
    best = certify(reduced, polish(reduced, result.rotations)[0])
    assert worse.gradient_norm < 1e-6  # a stationary point ...
    assert worse.objective > 1e3 * best.objective + 1.0  # ... far worse than the global one
    assert not worse.certified and worse.min_eigenvalue < -1.0
    assert worse.redundant_iterations >= 1 and worse.redundant_min_eigenvalue < -1e-3
    # The bound it gives stays valid: below the global minimum.
    assert worse.lower_bound <= best.objective
    assert best.certified


def test_lower_bound_is_valid_from_any_rotations(rm_si):
    _, reduced, result = rm_si
    best = reduced.value(polish(reduced, result.rotations)[0])
    for seed in range(2):
        cert = certify(reduced, Rotation.random(reduced.n_frames, random_state=seed).as_matrix(), redundant=False)
        assert not cert.certified
        assert cert.lower_bound <= best
        assert cert.objective > best


def test_certify_rejects_non_rotations(rm_si):
    _, reduced, _ = rm_si
    with pytest.raises(InputError, match="rotations"):
        certify(reduced, 2.0 * np.broadcast_to(np.eye(3), (reduced.n_frames, 3, 3)))
    with pytest.raises(InputError, match="shape"):
        certify(reduced, np.eye(3)[None])


def test_relaxation_constraints_hold_exactly_on_rotations():
    rotations = Rotation.random(4, random_state=7).as_matrix()
    constraints = relaxation_constraints(4)
    assert constraints.count == 30 * 4 + 1
    r = rotation_vector(rotations)
    assert np.abs(constraints.residuals(np.outer(r, r))).max() < 1e-14
    reflection = rotations * np.array([1.0, 1.0, -1.0])  # det = -1: the cross products must fail
    r = rotation_vector(reflection)
    assert np.abs(constraints.residuals(np.outer(r, r))).max() > 0.5
    # The operators agree with each other: r^T (sum y A) r = b^T y on rotations, apply is (sum y A) r.
    y = np.random.default_rng(0).standard_normal(constraints.count)
    r = rotation_vector(rotations)
    combination = constraints.combination(y)
    assert r @ combination @ r == pytest.approx(constraints.rhs @ y)
    assert np.allclose(constraints.apply(r) @ y, combination @ r)
    assert np.allclose(constraints.sparse() @ np.outer(r, r).reshape(-1, order="F"), constraints.rhs)


def test_dual_bound_is_below_every_rotation(rm_si):
    _, reduced, result = rm_si
    constraints = relaxation_constraints(reduced.n_frames)
    y = np.random.default_rng(3).standard_normal(constraints.count)
    bound, _ = dual_bound(reduced.matrix, constraints, y)
    assert bound <= reduced.value(result.rotations)
    for seed in range(2):
        assert bound <= reduced.value(Rotation.random(reduced.n_frames, random_state=seed).as_matrix())


def test_sdp_bound_is_tight_on_a_short_arc():
    sim = simulate("RM-si", noise_mm=0.388, seed=4, **RIGID)
    sub = first_frames(sim.problem, 3)
    reduced = reduced_problem(sub)
    bound = sdp_bound(reduced)
    local = min(reduced.value(polish(reduced, r)[0]) for r in (sim.truth_rotations[:3], bound.rotations))
    assert bound.bound <= local + 1e-9  # a lower bound (rigorous, from the dual multipliers)
    # Tight: rank one and a relative gap at the solver's accuracy (default Clarabel tolerances).
    assert bound.rank == 1
    assert (local - bound.bound) / local < 1e-3


def test_multistart_finds_and_certifies_the_minimum(rm_si):
    sim, reduced, _ = rm_si
    study = multistart(sim.problem, solvers=["alternation"], n_random=2, seed=1, reduced=reduced,
                       solver_options={"alternation": {"max_iterations": 300, "track_objective": False}})  # fmt: skip
    assert study.objectives["alternation"].shape == (3,)
    assert study.best_objective <= study.polished["alternation"].min() + 1e-15
    assert study.certificate.certified
    assert study.basin_rate("alternation") >= 1 / 3  # at least the PM3 start
    assert 0.0 <= study.reach_rate("alternation") <= study.basin_rate("alternation") + 1e-12


def test_certify_command(tmp_path, capsys):
    sim = simulate("RM-si")  # 40 frames; reconstruct and certify both use the CLI default weights
    sim.write(tmp_path)
    files = ["--geometry", str(tmp_path / "geometry.toml"), "--reference", str(tmp_path / "reference.csv"),
             "--detections", str(tmp_path / "detections.csv")]  # fmt: skip
    assert main(["reconstruct", *files, "--out", str(tmp_path / "rec")]) == 0
    capsys.readouterr()
    report = tmp_path / "cert.json"
    status = main(["certify", *files, "--reconstruction", str(tmp_path / "rec"), "--polish", "--sdp-frames", "3",
                   "--json", str(report)])  # fmt: skip
    out = capsys.readouterr().out
    assert status == 0
    assert "verdict              certified global" in out and "SDP bound" in out
    import json

    data = json.loads(report.read_text())
    assert data["certified"] is True and data["sdp_rank"] >= 1
    assert main(["certify", *files, "--reconstruction", str(tmp_path / "missing")]) == 2
    assert "poses.csv: not found" in capsys.readouterr().err
    other = "paper-temporal" if data["objective"] < 1e-3 else "paper-rigid"  # not the weights of the reconstruction
    assert main(["certify", *files, "--reconstruction", str(tmp_path / "rec"), "--weights", other]) == 2
    assert "certify it with the same weights" in capsys.readouterr().err
