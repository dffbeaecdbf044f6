"""Properties of the SO(3) module and of F's symmetry, by hypothesis.

Rotations are drawn deliberately near the identity and near a half turn, where exp/log and
Horn's eigenproblem are most delicate; batch shapes are drawn too.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pm3opt import so3, solvers
from pm3opt.errors import InputError
from pm3opt.simulate import simulate

FINITE = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@st.composite
def rotation_vectors(draw, shape=()):
    """Rotation vectors of shape (*shape, 3): tiny, ordinary, or within 1e-6 of a half turn."""
    count = int(np.prod(shape, dtype=int))
    axes = np.array(draw(st.lists(st.tuples(FINITE, FINITE, FINITE), min_size=count, max_size=count)))
    axes = axes.reshape(count, 3)
    norms = np.linalg.norm(axes, axis=1, keepdims=True)
    axes = np.where(norms > 1e-3, axes / np.maximum(norms, 1e-300), np.array([0.0, 0.0, 1.0]))
    regime = draw(st.sampled_from(["identity", "ordinary", "half-turn"]))
    if regime == "identity":
        angles = draw(st.lists(st.floats(0.0, 1e-5), min_size=count, max_size=count))
    elif regime == "ordinary":
        angles = draw(st.lists(st.floats(1e-3, 3.0), min_size=count, max_size=count))
    else:
        angles = draw(st.lists(st.floats(np.pi - 1e-6, np.pi - 1e-9), min_size=count, max_size=count))
    return (axes * np.asarray(angles)[:, None]).reshape((*shape, 3))


SHAPES = st.sampled_from([(), (1,), (4,), (2, 3)])


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_exp_is_a_rotation_equal_to_scipys_and_log_inverts_it(data):
    shape = data.draw(SHAPES)
    w = data.draw(rotation_vectors(shape))
    r = so3.exp(w)
    assert r.shape == (*shape, 3, 3)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-14)
    np.testing.assert_allclose(r, Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(r.shape), atol=1e-14)
    back = so3.log(r)
    assert back.shape == w.shape
    # log is exact up to the matrix's rounding; near a half turn +w and -w are the same rotation.
    np.testing.assert_allclose(so3.exp(back), r, atol=1e-13)
    np.testing.assert_allclose(so3.angle_between_deg(r, so3.exp(back)), 0.0, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_horn_recovers_a_rigid_motion_near_identity_and_near_a_half_turn(data):
    frames = data.draw(st.integers(1, 5))
    w = data.draw(rotation_vectors((frames,)))
    shift = np.array(data.draw(st.lists(st.floats(-50, 50), min_size=3 * frames, max_size=3 * frames)))
    shift = shift.reshape(frames, 3)
    x = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 1.0], [0.0, 20.0, -2.0], [3.0, 4.0, 15.0]])
    truth = so3.exp(w)
    points = np.einsum("kab,ib->kia", truth, x) + shift[:, None, :]
    rotations, translations = so3.horn_absolute_orientation(x, points)
    np.testing.assert_allclose(rotations, truth, atol=1e-9)
    np.testing.assert_allclose(translations, shift, atol=1e-8)


def test_horn_checks_its_input_in_words():
    x = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(InputError, match=r"Expected `points_mm` to have shape \(N, 3, 3\), got \(2, 4, 3\)"):
        so3.horn_absolute_orientation(x, np.zeros((2, 4, 3)))
    with pytest.raises(InputError, match=r"Expected `reference_mm` to have shape \(n, 3\)"):
        so3.horn_absolute_orientation(np.zeros((3, 2)), np.zeros((1, 3, 2)))
    with pytest.raises(InputError, match="collinear"):
        line = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [5, 5, 5]])
        so3.horn_absolute_orientation(line, line[None])
    with pytest.raises(InputError, match="at least 3"):
        so3.horn_absolute_orientation(x[:2], x[None, :2])
    with pytest.raises(InputError, match="finite"):
        so3.horn_absolute_orientation(x, np.full((1, 3, 3), np.nan))
    assert issubclass(InputError, ValueError)


def test_the_other_public_functions_check_shapes():
    with pytest.raises(InputError, match=r"Expected `rotation_vectors` to have shape \(..., 3\), got \(2, 2\)"):
        so3.exp(np.zeros((2, 2)))
    with pytest.raises(InputError, match=r"Expected `rotations` to have shape \(..., 3, 3\)"):
        so3.log(np.zeros(3))
    with pytest.raises(InputError, match="equal shapes"):
        so3.angle_between_deg(np.eye(3)[None], np.broadcast_to(np.eye(3), (2, 3, 3)))


def _moved(problem, angle_rad: float, shift_si_mm: float):
    """The whole scene rotated about si by ``angle_rad`` and shifted along si."""
    q = so3.exp([0.0, 0.0, angle_rad])
    d = np.array([0.0, 0.0, shift_si_mm])
    return (
        dataclasses.replace(
            problem,
            sources_mm=problem.sources_mm @ q.T + d,
            directions=problem.directions @ q.T,
            geometry=None,
            pixels=None,
        ),
        q,
        d,
    )


@pytest.mark.parametrize("name", ["alternation", "fast"])
@settings(max_examples=6, deadline=None)
@given(angle=st.floats(-np.pi, np.pi), shift=st.floats(-30.0, 30.0))
def test_solved_poses_follow_a_rotation_about_si_and_a_shift_along_si(name, angle, shift):
    # The paper's F has this symmetry: Y' = Q Y + d, R' = Q R, T' = Q T + d leave every term
    # unchanged, so the solved poses of the moved scene are the moved poses (and F the same).
    problem = simulate("TRM", noise_mm=0.3, seed=4, n_frames=12, temporal_weight=1.0, rigid_weight=0.1).problem
    moved, q, d = _moved(problem, angle, shift)
    # Each solved from its own PM3 start (not from the moved solution): the minimum is unique here.
    base = solvers.run(name, problem, tol=1e-12)
    other = solvers.run(name, moved, tol=1e-12)
    assert other.objective == pytest.approx(base.objective, rel=1e-9)
    np.testing.assert_allclose(other.points_mm, base.points_mm @ q.T + d, atol=1e-5)
    assert np.max(so3.angle_between_deg(other.rotations, q @ base.rotations)) <= 1e-5
    np.testing.assert_allclose(other.translations_mm, base.translations_mm @ q.T + d, atol=1e-5)
