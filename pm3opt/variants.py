"""Formulation variants for real data, kept apart from the paper's objective.

The paper's objective F (:mod:`pm3opt.problem`) stays the default and reproducible. The
options here change it in documented ways, each one either

- a **problem transform** ``Problem -> Problem`` that only sets the generalised weights
  every solver and cross-check formulation honours (``data_weights`` d_ki,
  ``interval_weights`` c_k, ``temporal_axis_weights`` a_j):

  - :func:`si_weak_temporal`: a temporal term weaker along the always-observed si axis
    than in the lr-ap plane (``a = (1, 1, si_fraction)``);
  - :func:`time_aware_intervals`: ``c_k = dt_ref / (t_{k+1} - t_k)``, the weights of a
    random-walk motion model, so that a 30 s pause in the arc no longer ties the frames
    on either side as if they were 0.13 s apart;
  - :func:`correlation_weights`: ``d_ki`` from KIM's template-match ``correlation``;

- or a **wrapper solver** (``run(problem, ...) -> Result``):

  - :func:`robust_reweighting`: iteratively reweighted least squares over ``d_ki`` with a
    Huber or Cauchy loss of the distance of each point to its ray;
  - :func:`solve_motion_prior`: the objective with one more term, a Gaussian motion
    prior estimated from the arc itself (as KIM's own 3D Gaussian model is), which cannot
    be written with the existing weights; it is the problem's optional motion-prior term
    (``motion_prior_mean_mm``, ``motion_prior_precision``; see below).

Motion prior
------------
KIM estimates a 3D Gaussian of the target position from the 2D detections of the whole
arc and takes, in each frame, the most probable position on the ray. Its strength is the
correlation it learns: the si position, observed in every frame, predicts lr and ap,
including the unobserved depth. :func:`estimate_motion_prior` fits the same kind of
model by expectation-maximisation, per point i, with the position ``y_ki`` as the latent
variable,

    y_ki ~ N(mu_i, Sigma_i),    P_ki (y_ki - s_k) = noise,  noise ~ N(0, sigma^2 / d_ki) per
    direction of the plane normal to the ray,

and :func:`solve_motion_prior` minimises

    F_prior(Y, R, T) = F(Y, R, T) + sum_k sum_i (y_ki - mu_i)^T Lambda_i (y_ki - mu_i),
    Lambda_i = sigma^2 Sigma_i^{-1},

in which ``Lambda_i`` is scaled to the data term's units (the data term is sigma^2 times
the negative log-likelihood, up to a factor 2). The model is per point, not per pose, so
it assumes no pure translation: a rotation shows up in the per-point covariances. The
term is a convex quadratic in Y that separates by point; it adds ``Lambda_i`` to the
diagonal blocks of point i's Y-step system and ``Lambda_i mu_i`` to its right-hand side,
so the banded structure (and the single factorisation) stays, and the pose step is still
Horn's. It is not expressible with ``data_weights``, ``interval_weights`` and
``temporal_axis_weights`` (those weigh existing terms; this is a new per-frame term with
a full 3x3 matrix per point), so it is an optional term of the problem itself:
:func:`with_motion_prior` sets ``Problem.motion_prior_mean_mm`` (mu) and
``Problem.motion_prior_precision`` (Lambda), and the core Y-step, translation-only PM3,
the alternation and the cvxpy and casadi cross-check formulations (there as the sum of
squares ``|C_i^T (y_ki - mu_i)|^2`` with ``Lambda_i = C_i C_i^T``) all minimise F_prior.
:func:`solve_motion_prior` is the production alternation on such a problem.

Identifiability: with one ray per point and frame, only ``Sigma_i + sigma^2 I`` is
determined by the data (the noise adds to the spread across the ray), so EM returns one
point of a flat ridge for ``sigma``; the tests check the identifiable part only.

The recommended setting for real data is :data:`REAL_DATA_SETTING`, solved by
:func:`solve_real_data`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .alternation import solve_alternation
from .errors import InputError
from .model import ray_projectors, ray_residuals_mm
from .pm3 import pm3_translations
from .problem import DEFAULT_TOLERANCE, Problem, objective_terms
from .result import Result, build_result, rebuild
from .ystep import YStep

__all__ = [
    "REAL_DATA_SETTING",
    "MotionPrior",
    "correlation_weights",
    "estimate_motion_prior",
    "prior_objective_terms",
    "ray_distances_mm",
    "robust_reweighting",
    "si_weak_temporal",
    "solve_motion_prior",
    "solve_real_data",
    "time_aware_intervals",
    "with_motion_prior",
]

FloatArray = NDArray[np.float64]
Solver = Callable[[Problem], Result]


# ---------------------------------------------------------------------------- problem transforms
def si_weak_temporal(problem: Problem, si_fraction: float = 0.1) -> Problem:
    """The temporal term weaker along si: ``temporal_axis_weights = (1, 1, si_fraction)``.

    The si axis is the gantry axis, so every projection observes it; the temporal term is
    needed only for the depth in the lr-ap plane. An isotropic term smooths the measured
    si motion as much as the unobserved depth.

    Parameters
    ----------
    problem : Problem
    si_fraction : float
        ``a_si / a_lr`` with ``a_lr = a_ap = 1``, in [0, 1].
    """
    if not (np.isfinite(si_fraction) and 0 <= si_fraction <= 1):
        raise InputError(f"si_fraction must be in [0, 1], got {si_fraction!r}")
    axes = np.array([1.0, 1.0, si_fraction]) * problem.temporal_axis_weights
    return problem.with_options(temporal_axis_weights=axes)


def time_aware_intervals(problem: Problem, reference_interval_s: float | None = None) -> Problem:
    """Interval weights of a random-walk motion: ``c_k = dt_ref / (t_{k+1} - t_k)``.

    The variance of a random walk grows with the time step, so the temporal penalty of an
    interval is inversely proportional to its length. At an even frame spacing equal to
    ``dt_ref`` this is the paper's term.

    Parameters
    ----------
    problem : Problem
    reference_interval_s : float, optional
        ``dt_ref``; the median frame interval of the problem by default, so that the
        typical interval keeps weight 1 and ``temporal_weight`` keeps its meaning.
    """
    if problem.n_frames < 2:
        return problem
    dt = np.diff(problem.time_s)
    ref = float(np.median(dt)) if reference_interval_s is None else float(reference_interval_s)
    if not (np.isfinite(ref) and ref > 0):
        raise InputError(f"reference_interval_s must be positive, got {reference_interval_s!r}")
    return problem.with_options(interval_weights=problem.interval_weights * ref / dt)


def correlation_weights(
    problem: Problem, correlation: ArrayLike, threshold: float = 0.5, power: float = 0.0
) -> Problem:
    """Data weights from KIM's template-match score.

    ``d_ki = 0`` where ``correlation < threshold`` (a rejected detection), otherwise
    ``correlation_ki ** power`` (``power = 0``: plain rejection). NaN scores (none given)
    keep weight 1.

    Parameters
    ----------
    problem : Problem
    correlation : array_like, shape (N, n)
        The ``correlation`` column of ``detections.csv`` per frame and point.
    threshold, power : float
    """
    corr = np.asarray(correlation, dtype=float)
    if corr.shape != problem.mask.shape:
        raise InputError(f"Expected correlation of shape {problem.mask.shape}, got {corr.shape}")
    known = np.isfinite(corr)
    weight = np.where(known, np.clip(np.nan_to_num(corr), 1e-12, None) ** power, 1.0)
    weight = np.where(known & (corr < threshold), 0.0, weight)
    data = problem.data_weights * weight
    if not np.any(data[problem.mask] > 0):
        raise InputError(f"correlation threshold {threshold} rejects every detection")
    return problem.with_options(data_weights=data)


# ---------------------------------------------------------------------------- residuals, robust loss
def ray_distances_mm(problem: Problem, points_mm: ArrayLike) -> FloatArray:
    """``|P_ki (y_ki - s_k)|``: distance of each point to its ray, shape (N, n), NaN where undetected."""
    return np.where(problem.mask, np.linalg.norm(ray_residuals_mm(problem, points_mm), axis=-1), np.nan)


def _robust_scale_mm(distances: FloatArray) -> float:
    """sigma of a 2D isotropic Gaussian from the median distance (median = sigma sqrt(2 ln 2))."""
    d = distances[np.isfinite(distances)]
    return float(np.median(d) / np.sqrt(2.0 * np.log(2.0))) if d.size else 0.0


def robust_reweighting(
    problem: Problem,
    solver: Solver,
    *,
    loss: Literal["huber", "cauchy"] = "cauchy",
    threshold: float = 3.0,
    scale_mm: float | None = None,
    min_scale_mm: float = 0.1,
    iterations: int = 5,
) -> Result:
    """Iteratively reweighted least squares over the data weights.

    Solve, then set ``d_ki = d0_ki * rho'(r_ki) / r_ki`` from the distances ``r_ki`` of the
    points to their rays, and solve again. Huber: weight ``min(1, c / r)``; Cauchy:
    ``1 / (1 + (r / c)^2)`` (redescending: a detection spike of tens of mm gets weight
    ~0). ``c = threshold * scale``; the scale is estimated from the first solve's median
    distance unless given, and never below ``min_scale_mm`` (a fraction of a pixel at the
    isocentre: near-exact detections must not turn every small model mismatch into an
    outlier).

    Parameters
    ----------
    problem : Problem
        Its ``data_weights`` are the base weights ``d0``.
    solver : callable
        ``solver(problem) -> Result`` (any registered solver with its options bound).
    loss : {"huber", "cauchy"}
    threshold : float
        ``c`` in units of the scale.
    scale_mm : float, optional
        Fixed scale in mm.
    min_scale_mm : float
        Floor of the estimated scale, mm.
    iterations : int
        Reweighting rounds after the first solve.

    Returns
    -------
    Result
        Of the last solve; ``info["data_weights"]`` holds the final ``d_ki`` (N, n) and
        ``info["problem"]`` the reweighted problem is not stored (rebuild it with
        ``problem.with_options(data_weights=...)``).
    """
    if loss not in ("huber", "cauchy"):
        raise InputError(f"loss must be 'huber' or 'cauchy', got {loss!r}")
    if iterations < 0 or not (np.isfinite(threshold) and threshold > 0):
        raise InputError("iterations must be >= 0 and threshold > 0")
    start = time.perf_counter()
    base = problem.data_weights
    result = solver(problem)
    scale = scale_mm
    weights = base
    for _ in range(iterations):
        r = ray_distances_mm(problem, result.points_mm)
        if scale is None:
            scale = max(_robust_scale_mm(r), min_scale_mm)
        c = threshold * max(float(scale), 1e-9)
        r = np.nan_to_num(r)
        factor = np.minimum(1.0, c / np.maximum(r, 1e-300)) if loss == "huber" else 1.0 / (1.0 + (r / c) ** 2)
        weights = base * factor
        result = solver(problem.with_options(data_weights=weights))
    info = dict(result.info)
    info.update(
        robust_loss=loss, robust_threshold=threshold, robust_scale_mm=scale, robust_iterations=iterations,
        data_weights=weights, downweighted=int(np.sum(weights[problem.mask] < 0.5 * base[problem.mask])),
    )  # fmt: skip
    return rebuild(
        result,
        f"robust({result.solver})",
        started=start,
        info=info,
        log=(*result.log, f"{loss} IRLS, {iterations} rounds, c = {threshold:g} x {scale:.3g} mm"),
    )


# ---------------------------------------------------------------------------- motion prior
@dataclass(frozen=True)
class MotionPrior:
    """A Gaussian model of each point's position, ``y_ki ~ N(mean_mm[i], covariance_mm2[i])``.

    Attributes
    ----------
    mean_mm : ndarray, shape (n, 3)
        ``mu_i`` (lr, ap, si).
    covariance_mm2 : ndarray, shape (n, 3, 3)
        ``Sigma_i``.
    noise_mm : float
        ``sigma``, the standard deviation of a detection's distance to its ray per
        direction of the plane normal to the ray, estimated with the model.
    iterations : int
        EM iterations used.
    """

    mean_mm: FloatArray
    covariance_mm2: FloatArray
    noise_mm: float
    iterations: int = 0

    def __post_init__(self) -> None:
        mu = np.asarray(self.mean_mm, dtype=float)
        cov = np.asarray(self.covariance_mm2, dtype=float)
        if mu.ndim != 2 or mu.shape[1] != 3 or cov.shape != (mu.shape[0], 3, 3):
            raise InputError(f"Expected mean (n, 3) and covariance (n, 3, 3), got {mu.shape} and {cov.shape}")
        if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(mu))):
            raise InputError("motion prior must be finite")
        cov = 0.5 * (cov + cov.transpose(0, 2, 1))
        if np.min(np.linalg.eigvalsh(cov)) <= 0:
            raise InputError("motion prior covariances must be positive definite")
        if not (np.isfinite(self.noise_mm) and self.noise_mm > 0):
            raise InputError(f"noise_mm must be positive, got {self.noise_mm!r}")
        object.__setattr__(self, "mean_mm", mu)
        object.__setattr__(self, "covariance_mm2", cov)

    @property
    def precision(self) -> FloatArray:
        """``Lambda_i = sigma^2 Sigma_i^{-1}``, shape (n, 3, 3): the prior in the data term's units."""
        return np.asarray(self.noise_mm**2 * np.linalg.inv(self.covariance_mm2), dtype=np.float64)

    @property
    def std_mm(self) -> FloatArray:
        """Standard deviations of the model per point and axis, shape (n, 3)."""
        return np.sqrt(np.diagonal(self.covariance_mm2, axis1=1, axis2=2))


def _m_step(m: FloatArray, a_inv: FloatArray, shared: bool, floor: float) -> tuple[FloatArray, FloatArray]:
    """EM's M-step: ``mu_i = mean_k m_ki``, ``Sigma_i = mean_k (A_ki^-1 + dev dev^T)``, eigenvalues floored."""
    new_mu = m.mean(axis=0)
    dev = m - new_mu[None]
    new_cov = (a_inv + dev[..., :, None] * dev[..., None, :]).mean(axis=0)
    if shared:
        new_cov = np.broadcast_to(new_cov.mean(axis=0), new_cov.shape).copy()
    w, v = np.linalg.eigh(0.5 * (new_cov + new_cov.transpose(0, 2, 1)))
    return new_mu, np.einsum("iab,ib,icb->iac", v, np.maximum(w, floor), v)


def _noise_variance(
    m: FloatArray, a_inv: FloatArray, projectors: FloatArray, sources: FloatArray, n_directions: float
) -> float:
    """``sigma^2``: E sum d |P (y - s)|^2 = |P (m - s)|^2_d + tr(d P A^-1), per direction."""
    rel = m - sources
    expected = float(np.einsum("kia,kiab,kib->", rel, projectors, rel))
    expected += float(np.einsum("kiab,kiba->", projectors, a_inv))
    return max(expected / n_directions, 1e-12)


def estimate_motion_prior(
    problem: Problem,
    *,
    noise_mm: float | None = None,
    iterations: int = 200,
    tol: float = 1e-8,
    min_std_mm: float = 0.01,
    shared_covariance: bool = False,
) -> MotionPrior:
    """Fit ``y_ki ~ N(mu_i, Sigma_i)`` to the rays of the whole arc by expectation-maximisation.

    Each frame and point is taken independently (no temporal or rigid term), as KIM's
    Gaussian model does; the model needs no assumption of pure translation, so rotations
    show up in the per-point covariances. E-step, batched over frames and points:
    posterior precision ``A_ki = d_ki P_ki / sigma^2 + Sigma_i^{-1}`` and mean
    ``m_ki = A_ki^{-1} (d_ki P_ki s_k / sigma^2 + Sigma_i^{-1} mu_i)``. M-step:
    ``mu_i = mean_k m_ki``, ``Sigma_i = mean_k (A_ki^{-1} + (m_ki - mu_i)(m_ki - mu_i)^T)``,
    ``sigma^2`` the expected weighted squared ray distance per direction (unless fixed by
    ``noise_mm``). No EM iteration decreases the marginal likelihood. With one ray per
    point and frame only ``Sigma_i + sigma^2 I`` is identifiable: EM stops at one point of
    a flat ridge, which depends on its start (sigma = 1 mm, Sigma = 100 mm^2 I).

    Parameters
    ----------
    problem : Problem
        Its ``data_weights`` weigh the detections (zero: not used).
    noise_mm : float, optional
        Fix ``sigma`` (mm) instead of estimating it.
    iterations : int
        At most this many EM iterations.
    tol : float
        Stop when the largest change of ``mu`` (mm) and ``Sigma`` (mm^2), relative to
        ``1 + max |Sigma|``, is below ``tol``.
    min_std_mm : float
        Floor on the eigenvalues of ``Sigma_i`` (as a standard deviation), so that a static
        target keeps a finite precision.
    shared_covariance : bool
        One ``Sigma`` for all points (the covariance of a translation) instead of one per
        point; the means stay per point.

    Returns
    -------
    MotionPrior
    """
    if iterations < 1:
        raise InputError(f"iterations must be >= 1, got {iterations!r}")
    projectors = ray_projectors(problem)  # d_ki m_ki P_ki, (N, n, 3, 3)
    data_rhs = np.einsum("kiab,kb->kia", projectors, problem.sources_mm)  # (N, n, 3)
    used = problem.mask & (problem.data_weights > 0)
    if np.any(used.sum(axis=0) < 2):
        raise InputError("the motion prior needs every point detected in at least 2 frames")
    mu = problem.reference_mm.copy()
    cov = np.broadcast_to(np.eye(3) * 100.0, (problem.n_points, 3, 3)).copy()
    if noise_mm is not None and not (np.isfinite(noise_mm) and noise_mm > 0):
        raise InputError(f"noise_mm must be positive, got {noise_mm!r}")
    noise2 = 1.0 if noise_mm is None else float(noise_mm) ** 2
    sources = problem.sources_mm[:, None, :]  # (N, 1, 3)
    n_directions = 2.0 * float(used.sum())
    floor = min_std_mm**2
    done = 0
    while done < iterations:
        done += 1
        prior_precision = np.linalg.inv(cov)  # (n, 3, 3)
        a_inv = np.linalg.inv(projectors / noise2 + prior_precision[None])  # (N, n, 3, 3)
        m = np.einsum("kiab,kib->kia", a_inv, data_rhs / noise2 + np.einsum("iab,ib->ia", prior_precision, mu)[None])
        new_mu, new_cov = _m_step(m, a_inv, shared_covariance, floor)
        if noise_mm is None:
            noise2 = _noise_variance(m, a_inv, projectors, sources, n_directions)
        change = max(float(np.max(np.abs(new_mu - mu))), float(np.max(np.abs(new_cov - cov))))
        change /= 1.0 + float(np.max(np.abs(new_cov)))
        mu, cov = new_mu, new_cov
        if change < tol:
            break
    return MotionPrior(mean_mm=mu, covariance_mm2=cov, noise_mm=float(np.sqrt(noise2)), iterations=done)


def with_motion_prior(problem: Problem, prior: MotionPrior) -> Problem:
    """The problem with the prior as its optional motion-prior term (mu, ``Lambda = prior.precision``).

    A prior already set on ``problem`` is replaced.
    """
    _check_prior(problem, prior)
    return problem.with_options(motion_prior_mean_mm=prior.mean_mm, motion_prior_precision=prior.precision)


def prior_objective_terms(
    problem: Problem, prior: MotionPrior, points_mm: ArrayLike, rotations: ArrayLike, translations_mm: ArrayLike
) -> dict[str, float]:
    """The terms of F (:func:`~pm3opt.problem.objective_terms`) plus ``prior``; ``objective`` includes it.

    ``prior = sum_k sum_i (y_ki - mu_i)^T Lambda_i (y_ki - mu_i)``: the core's terms of
    :func:`with_motion_prior` ``(problem, prior)``.
    """
    return objective_terms(with_motion_prior(problem, prior), points_mm, rotations, translations_mm)


def _check_prior(problem: Problem, prior: MotionPrior) -> None:
    if prior.mean_mm.shape[0] != problem.n_points:
        raise InputError(f"the motion prior has {prior.mean_mm.shape[0]} points, the problem {problem.n_points}")


def prior_pm3_translations(problem: Problem, prior: MotionPrior, temporal_weight: float | None = None) -> FloatArray:
    """Translation-only PM3 with the prior (``y_ki = x_i + T_k``): one banded solve, shape (N, 3).

    ``min_T sum_ki d_ki m_ki |P_ki (x_i + T_k - s_k)|^2 + w_t n sum_k c_k sum_j a_j (T_{k+1,j} - T_kj)^2
    + sum_ki (x_i + T_k - mu_i)^T Lambda_i (x_i + T_k - mu_i)``, ``w_t`` the problem's by default:
    :func:`~pm3opt.pm3.pm3_translations` of :func:`with_motion_prior` ``(problem, prior)``.
    """
    return pm3_translations(with_motion_prior(problem, prior), temporal_weight)


class PriorYStep(YStep):
    """Closed-form minimiser of F_prior over Y for fixed (R, T), factored once.

    The core :class:`~pm3opt.ystep.YStep` of :func:`with_motion_prior` ``(problem, prior)``:
    the prior adds ``Lambda_i`` to the diagonal blocks of point i's banded system and
    ``Lambda_i mu_i`` to its right-hand side.
    """

    def __init__(self, problem: Problem, prior: MotionPrior) -> None:
        super().__init__(with_motion_prior(problem, prior))


def solve_motion_prior(
    problem: Problem,
    *,
    prior: MotionPrior | None = None,
    six_dof: bool = True,
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int = 2000,
) -> Result:
    """Minimise F_prior (the paper's F plus the Gaussian motion prior).

    Parameters
    ----------
    problem : Problem
        Weights and weight arrays as given (the prior is set on top, replacing any prior
        the problem has).
    prior : MotionPrior, optional
        Estimated from the problem by :func:`estimate_motion_prior` when not given.
    six_dof : bool
        True: the production alternation (:func:`~pm3opt.alternation.solve_alternation`)
        on :func:`with_motion_prior` ``(problem, prior)``, started from translation-only PM3
        with the prior and temporal weight ``problem.temporal_weight``. False:
        translation-only PM3 with the prior (``R_k = I``, ``y_ki = x_i + T_k``, temporal
        weight ``problem.temporal_weight``), one banded solve.
    tol, max_iterations : float, int
        Stopping threshold on the relative change of Y and the iteration cap (>= 1).

    Returns
    -------
    Result
        ``objective`` is F_prior; ``info`` has the prior (mean, covariance, noise) and the
        terms.
    """
    start = time.perf_counter()
    if prior is None:
        prior = estimate_motion_prior(problem)
    with_prior = with_motion_prior(problem, prior)
    if six_dof:
        inner = solve_alternation(
            with_prior, tol=tol, max_iterations=max_iterations, pm3_temporal_weight=with_prior.temporal_weight
        )
        points, rotations, translations = inner.points_mm, inner.rotations, inner.translations_mm
        history, iterations, status = inner.objective_history, inner.iterations, inner.status
        change = float(inner.info["final_relative_change"])
    else:
        translations = pm3_translations(with_prior)
        rotations = np.broadcast_to(np.eye(3), (problem.n_frames, 3, 3)).copy()
        points = problem.reference_mm[None] + translations[:, None, :]
        history = np.array([objective_terms(with_prior, points, rotations, translations)["objective"]])
        iterations, status, change = 0, "converged", 0.0
    terms = objective_terms(with_prior, points, rotations, translations)
    info: dict[str, Any] = {
        "prior_mean_mm": prior.mean_mm.tolist(),
        "prior_covariance_mm2": prior.covariance_mm2.tolist(),
        "prior_noise_mm": prior.noise_mm,
        "prior_em_iterations": prior.iterations,
        "terms": terms,
        "six_dof": six_dof,
        "tol": tol,
    }
    name = "motion-prior" if six_dof else "pm3-motion-prior"
    return build_result(
        name, points, rotations, translations, objective=terms["objective"], history=history,
        iterations=iterations, status=status, started=start, info=info,
        log=(
            f"motion prior: mean std {np.round(prior.std_mm.mean(axis=0), 3).tolist()} mm, "
            f"noise {prior.noise_mm:.3f} mm",
            f"{status} after {iterations} iterations, relative change {change:.3g}",
        ),
    )  # fmt: skip


# ---------------------------------------------------------------------------- the recommended setting
#: One setting for every real-data case (no per-case tuning); see :func:`solve_real_data`.
#: Translation-only (``six_dof = False``): the KIM phantom data have no rotation and three
#: markers whose layout differs from the plan by up to 0.4 mm, so a 6-DoF fit adds
#: rotation noise there (docs/kim.md has both forms measured, on real and simulated data).
#: ``si_fraction = 1`` keeps the temporal term isotropic: with the motion prior, a weaker si
#: term did not help on these data. The robust scale floor is the default 0.1 mm.
REAL_DATA_SETTING: dict[str, Any] = {
    "temporal_weight": 0.1,
    "rigid_weight": 1.0,
    "time_aware_intervals": True,
    "si_fraction": 1.0,
    "motion_prior": True,
    "robust_loss": "cauchy",
    "robust_threshold": 3.0,
    "robust_iterations": 3,
    "six_dof": False,
}


def solve_real_data(problem: Problem, **overrides: Any) -> Result:
    """The recommended variant: :data:`REAL_DATA_SETTING`, with keys overridable.

    Returns a :class:`Result` whose ``objective`` is F_prior (with the motion prior) of the
    reweighted problem, not the paper's F.

    Steps: set ``temporal_weight`` and ``rigid_weight``; time-aware interval weights
    (:func:`time_aware_intervals`); per-axis temporal weights (:func:`si_weak_temporal`,
    skipped at ``si_fraction = 1``); then, in each robust round
    (:func:`robust_reweighting`), estimate the motion prior from the current data weights
    and solve F_prior (:func:`solve_motion_prior`).
    """
    unknown = set(overrides) - set(REAL_DATA_SETTING)
    if unknown:
        raise InputError(f"unknown setting(s) {', '.join(sorted(unknown))}; known: {', '.join(REAL_DATA_SETTING)}")
    s = {**REAL_DATA_SETTING, **overrides}
    p = problem.with_weights(temporal_weight=s["temporal_weight"], rigid_weight=s["rigid_weight"])
    if s["time_aware_intervals"]:
        p = time_aware_intervals(p)
    if s["si_fraction"] != 1.0:
        p = si_weak_temporal(p, s["si_fraction"])

    def solve(q: Problem) -> Result:
        if s["motion_prior"]:
            return solve_motion_prior(q, six_dof=s["six_dof"])
        from .pm3 import solve_pm3

        return solve_alternation(q) if s["six_dof"] else solve_pm3(q, pm3_temporal_weight=q.temporal_weight)

    if s["robust_loss"] is None or s["robust_iterations"] == 0:
        return solve(p)
    return robust_reweighting(
        p, solve, loss=s["robust_loss"], threshold=s["robust_threshold"], iterations=s["robust_iterations"]
    )
