"""The statistical model against a run of badly identified frames (issue 15): no runaway rotation."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pm3opt.errors import InputError
from pm3opt.geometry import Geometry
from pm3opt.statistical import (
    ROBUST_SETTINGS,
    StatisticalSettings,
    cauchy_consistency,
    fit_model,
    reliable_frames,
    rotation_step_variance,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bad_run_study import plant_bad_run, ray_level_arc
from harness_arc_frames import frame_angles_deg

#: Before the robust rotation model, these tuning arcs (two markers, 30 projections 0.5 s apart,
#: 0.3 px of 2D noise) ran away in the planted run: 11.0, 9.2 and 12.7 deg in one frame.
RUNAWAY_SEEDS = (320, 321, 331)
NOT_ROBUST = StatisticalSettings()  # the default


@pytest.mark.parametrize("seed", RUNAWAY_SEEDS)
def test_planted_run_of_bad_frames_does_not_turn_the_pose_far(seed: int) -> None:
    problem, rotations, _ = ray_level_arc(seed, 30, 0.5, 0.3)
    planted, run = plant_bad_run(problem, Geometry(), seed)
    clean = frame_angles_deg(fit_model(problem, "statistical", settings=ROBUST_SETTINGS).result.rotations, rotations)
    robust = frame_angles_deg(fit_model(planted, "statistical", settings=ROBUST_SETTINGS).result.rotations, rotations)
    before = frame_angles_deg(fit_model(planted, "statistical", settings=NOT_ROBUST).result.rotations, rotations)
    # The case is one that fails without the robust model (so this test can fail) ...
    assert before.max() > 8.0
    # ... and with it the planted run's worst frame stays within 2.5x the clean fit's worst (2.8 deg
    # here): measured 3.7, 3.6 and 2.9 deg.
    assert robust[run].max() < 2.5 * clean.max()
    assert robust.max() < 5.0


def test_cauchy_consistency_matches_a_gaussian_sample() -> None:
    rng = np.random.default_rng(0)
    r2 = np.sum(rng.normal(size=(400_000, 2)) ** 2, axis=1)
    weighted = np.sqrt(np.mean(r2 / (1.0 + r2 / 9.0)) / 2.0)
    assert cauchy_consistency(3.0) == pytest.approx(weighted, rel=3e-3)  # sampling error about 1e-3
    assert cauchy_consistency(np.inf) == 1.0


def test_reliable_frames_leaves_out_weak_and_outlying_frames() -> None:
    cov = np.broadcast_to(np.eye(3) * 1e-4, (8, 3, 3)).copy()
    cov[2, 0, 0] = 1.0  # a frame whose rotation about lr the data do not fix
    weights = np.ones((8, 4))
    weights[5, 1] = 0.1  # an end the robust loss reads as wrong
    keep = reliable_frames(cov, weights, np.ones((8, 4), bool))
    assert keep.tolist() == [True, True, False, True, True, False, True, True]
    weights[:, 0] = 0.1  # every frame flagged: all kept rather than none
    assert reliable_frames(cov, weights, np.ones((8, 4), bool)).all()


def test_rotation_step_variance_reads_only_the_kept_frames() -> None:
    from pm3opt.simulate import simulate

    sim = simulate("TRM", noise_mm=0.0, seed=100, n_frames=12)
    result = fit_model(sim.problem, "statistical").result
    wrong = result.rotations.copy()
    wrong[5] = wrong[5] @ np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # 90 deg off
    turned = replace(result, rotations=wrong)
    keep = np.ones(12, bool)
    keep[5] = False
    interval = float(np.median(np.diff(sim.problem.time_s)))
    clean = rotation_step_variance(sim.problem, result, interval, 1e-12)
    # one frame 90 deg off: the lag-one moment takes an isolated error for noise, but not all of it
    assert rotation_step_variance(sim.problem, turned, interval, 1e-12) > 3.0 * clean
    assert rotation_step_variance(sim.problem, turned, interval, 1e-12, frames=keep) < 1.5 * clean
    with pytest.raises(InputError, match="frames of shape"):
        rotation_step_variance(sim.problem, result, interval, 1e-12, frames=np.ones(3, bool))


def test_prior_misfit_and_jitter_are_zero_on_exact_rays() -> None:
    from pm3opt.simulate import simulate
    from pm3opt.uncertainty import frame_jitter_variance, prior_misfit_variance

    sim = simulate("TRM", noise_mm=0.0, seed=100)
    fit = fit_model(sim.problem, "statistical")
    assert fit.final_result is not None
    data = sim.problem.with_options(data_weights=fit.problem.data_weights[:, : sim.problem.n_points])
    assert np.all(prior_misfit_variance(data, fit.problem, fit.final_result, fit.noise_mm) == 0.0)
    assert np.all(frame_jitter_variance(data, fit.problem, fit.final_result, fit.noise_mm) == 0.0)


def test_prior_misfit_variance_reads_a_planted_bias() -> None:
    from pm3opt.simulate import simulate
    from pm3opt.so3 import exp
    from pm3opt.uncertainty import prior_misfit_variance

    sim = simulate("TRM", noise_mm=0.22, seed=101)
    fit = fit_model(sim.problem, "statistical")
    assert fit.final_result is not None
    n = sim.problem.n_points
    data = sim.problem.with_options(data_weights=fit.problem.data_weights[:, :n])
    honest = prior_misfit_variance(data, fit.problem, fit.final_result, fit.noise_mm)
    # Plant a bias: the model's rotations turned by 2 deg about ap and its si translations moved by
    # 0.5 mm, as if the priors had pulled every frame that far.
    turned = np.einsum("ab,kbc->kac", exp(np.radians([0.0, 2.0, 0.0])), fit.final_result.rotations)
    moved = fit.final_result.translations_mm + np.array([0.0, 0.0, 0.5])
    biased = replace(fit.final_result, rotations=turned, translations_mm=moved)
    planted = prior_misfit_variance(data, fit.problem, biased, fit.noise_mm)
    assert honest[4] < 0.5 and honest[2] < 0.05  # TRM's motion is one the priors describe
    assert planted[4] == pytest.approx(4.0, rel=0.35)  # 2 deg squared, give or take the noise part
    assert planted[2] == pytest.approx(0.25, rel=0.35)
