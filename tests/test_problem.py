"""The validated Problem, the objective's terms, the contract's rotation angles, metrics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pm3opt import InputError, Problem, angles_deg_from_matrix, matrix_from_angles_deg, objective_terms
from pm3opt.metrics import rotation_errors, trajectory_errors
from pm3opt.simulate import PAPER_REFERENCE_MM


def small_problem(**changes):
    rng = np.random.default_rng(0)
    n_frames = 5
    directions = rng.normal(size=(n_frames, 4, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    arrays = dict(
        reference_mm=PAPER_REFERENCE_MM,
        sources_mm=rng.normal(size=(n_frames, 3)) * 1000,
        directions=directions,
        mask=np.ones((n_frames, 4), bool),
        time_s=np.arange(n_frames) * 3.0,
    )
    arrays.update(changes)
    return Problem(**arrays)


def test_problem_is_immutable():
    problem = small_problem()
    with pytest.raises(ValueError):
        problem.directions[0, 0, 0] = 1.0
    with pytest.raises(AttributeError):
        problem.temporal_weight = 3.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"reference_mm": PAPER_REFERENCE_MM[:2]}, "at least 3 reference points"),
        ({"reference_mm": np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]])}, "collinear"),
        ({"sources_mm": np.zeros((4, 3))}, "directions of shape"),
        ({"directions": np.ones((5, 4, 3))}, "unit vectors"),
        ({"mask": np.zeros((5, 4), bool)}, "no point is detected"),
        ({"time_s": np.array([0, 1, 1, 2, 3.0])}, "increase strictly"),
        ({"time_s": np.array([0, 1, np.nan, 2, 3.0])}, "finite"),
        ({"rigid_weight": 0.0}, "rigid_weight must be"),
        ({"temporal_weight": -1.0}, "temporal_weight must be"),
        ({"interval_weights": np.ones(3)}, "interval_weights of shape"),
        ({"data_weights": -np.ones((5, 4))}, "data_weights must be finite and >= 0"),
    ],
)
def test_invalid_problems_are_rejected_with_the_reason(changes, message):
    with pytest.raises(InputError, match=message):
        small_problem(**changes)


def test_undetected_rays_are_ignored_even_if_garbage():
    mask = np.ones((5, 4), bool)
    mask[2, 1] = False
    directions = small_problem().directions.copy()
    directions[2, 1] = np.nan
    problem = small_problem(directions=directions, mask=mask)
    assert problem.directions[2, 1].tolist() == [0.0, 0.0, 0.0]
    assert problem.data_weights[2, 1] == 0.0


def test_objective_terms_by_hand():
    problem = small_problem(temporal_weight=0.5, rigid_weight=2.0)
    y = np.zeros((5, 4, 3))
    y[1:, :, 0] = 1.0  # one step of 1 mm in lr between frames 0 and 1, for 4 points
    rotations = np.broadcast_to(np.eye(3), (5, 3, 3))
    translations = np.zeros((5, 3))
    terms = objective_terms(problem, y, rotations, translations)
    assert terms["temporal"] == pytest.approx(4.0)
    assert terms["rigid"] == pytest.approx(np.sum((y - PAPER_REFERENCE_MM) ** 2))
    expected_data = 0.0
    for k in range(5):
        for i in range(4):
            rel = y[k, i] - problem.sources_mm[k]
            e = problem.directions[k, i]
            expected_data += rel @ rel - (rel @ e) ** 2
    assert terms["data"] == pytest.approx(expected_data, rel=1e-9)
    assert terms["objective"] == pytest.approx(terms["data"] + 0.5 * 4.0 + 2.0 * terms["rigid"])


def test_contract_angles_match_scipy_zyx():
    angles = np.array([[3.0, -5.0, 12.0], [0.0, 0.0, 0.0], [-20.0, 10.0, 40.0]])  # (lr, ap, si)
    matrices = matrix_from_angles_deg(angles)
    for row, matrix in zip(angles, matrices, strict=True):
        expected = Rotation.from_euler("ZYX", [row[2], row[1], row[0]], degrees=True).as_matrix()
        np.testing.assert_allclose(matrix, expected, atol=1e-14)
        # R = Rz(si) Ry(ap) Rx(lr) on (lr, ap, si) vectors
        rz = Rotation.from_euler("z", row[2], degrees=True).as_matrix()
        ry = Rotation.from_euler("y", row[1], degrees=True).as_matrix()
        rx = Rotation.from_euler("x", row[0], degrees=True).as_matrix()
        np.testing.assert_allclose(matrix, rz @ ry @ rx, atol=1e-14)
    np.testing.assert_allclose(angles_deg_from_matrix(matrices), angles, atol=1e-12)


def test_metrics_on_known_errors():
    truth = np.zeros((10, 4, 3))
    estimate = truth.copy()
    estimate[:5, :, 2] = 2.0  # half the samples 2 mm off along si
    m = trajectory_errors(estimate, truth)
    assert m["rms_si_mm"] == pytest.approx(np.sqrt(2.0))
    assert m["rms_lr_mm"] == 0.0
    assert m["pct_over_1.0mm"] == pytest.approx(50.0) and m["pct_over_3.0mm"] == 0.0
    r_true = matrix_from_angles_deg(np.zeros((3, 3)))
    r_est = matrix_from_angles_deg(np.array([[1.0, 0, 0], [1.0, 0, 0], [4.0, 0, 0]]))
    r = rotation_errors(r_est, r_true)
    assert r["rot_lr_mean_deg"] == pytest.approx(2.0) and r["rot_ap_mean_deg"] == pytest.approx(0.0, abs=1e-12)
