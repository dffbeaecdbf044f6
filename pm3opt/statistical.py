"""Named models of the problem (``--model``), and the statistical model with estimated weights.

(:mod:`pm3opt.model` is the quadratic model every solver builds its systems from; this
module decides *which* problem, with which weights, is handed to it.)

A *model* turns the measured rays into the fixed-weight problem that is finally solved,
and solves it. Every model's final problem is a :class:`~pm3opt.problem.Problem` (its
weights, weight arrays and optional motion-prior term), so every solver and cross-check
formulation (``compare``, ``certify``) works on it unchanged.

Models (:data:`MODEL_NAMES`):

- ``paper-temporal``, ``paper-rigid``: the paper's F exactly, under either reading of its
  weights (:data:`~pm3opt.problem.WEIGHT_READINGS`);
- ``real-data``, ``real-data-6dof``: :func:`pm3opt.variants.solve_real_data`
  (translation-only, and its 6-DoF form);
- ``statistical``: the weights are inverse variances estimated from the arc itself, see
  below.

The statistical model
---------------------
Every term is a negative log-likelihood in units of the data noise ``sigma_d`` (the sd
of a point's distance to its ray per direction, mm at the point): the final objective is
``sigma_d^2`` times twice the negative log-posterior,

    F_stat(Y, R, T) =   sum_ki d_ki |P_ki (y_ki - s_k)|^2                                    (data)
                      + (sigma_d^2 / sigma_r^2) sum_ki |y_ki - R_k x_i - T_k|^2              (rigid)
                      + w_t sum_k c_k sum_ij a_j (y_{k+1,ij} - y_kij)^2                      (random walk)
                      + (1 / n) sum_ki (y_ki - mu_i)^T sigma_d^2 Sigma_T^{-1} (y_ki - mu_i)   (pose Gaussian)

with ``mu_i = R_bar x_i + m_T``:

- **pose Gaussian** (KIM's 3D Gaussian of the target position, but of the *pose*): the
  translation ``T_k ~ N(m_T, Sigma_T)`` with a full 3x3 covariance learnt from the arc
  by EM (:func:`estimate_pose_gaussian`, the translation as latent variable, the rays of
  all points of a frame together). It is identifiable because the beam turns: each frame
  sees ``T`` across its ray, and the union over the arc covers every direction. Written on
  the points, the term is the same ``(Lambda, mu_i)`` motion prior for every point, with
  the means of one rigid configuration ``R_bar x_i`` (``R_bar`` the chordal mean of the
  rotations, the identity in the first round). For a rigid ``y_ki = R_k x_i + T_k`` it is
  ``|T_k - m_T + (R_k - R_bar) x_bar|^2_Lambda`` plus ``(1/n) sum_i |(R_k - R_bar)(x_i - x_bar)|^2_Lambda``:
  a prior on the translation and a chordal shrinkage of ``R_k`` towards ``R_bar``. It does
  not invent rotation (the means of all points form the rigid reference configuration,
  unlike one free mean per point);
- **random walk** with time-aware intervals: ``c_k = dt_ref / (t_{k+1} - t_k)``; the step
  variance ``q_si^2`` per ``dt_ref`` along si (the axis every projection sees) is
  estimated from the EM posterior means, corrected for their posterior variances, and
  the other axes follow the shape of ``Sigma_T``: ``a_j = Sigma_si / Sigma_jj``,
  ``w_t = gamma sigma_d^2 / (n q_si^2)`` (``gamma``: :attr:`StatisticalSettings.random_walk_scale`).
  On rigid points it is a random walk of the pose (translation and rotation together);
- **rotation Gaussian** (stationary, about the chordal mean ``R_bar``): ``R_k = Exp(w_k) R_bar``,
  ``w_k ~ N(B (c_k - m_T), s^2 I)``, the term ``sigma_d^2 |R_k - R_bar|_F^2 / (2 s^2)``
  (chordal) with the coupling ``B`` on top (:class:`RotationGaussian`). ``R_bar``, ``s^2``
  and ``B`` (the rotation's mean following the si motion) are learnt by EM from round 1's
  per-frame rotations, corrected for their posterior variances
  (:func:`estimate_rotation_gaussian`): a target that does not rotate gets a small ``s``
  (a strong prior), one that rotates a large one. Together with the rotation walk it is a
  first-order autoregression (:func:`ar1_rotation_terms`: the spread is not counted twice).
  It is carried by the four lever points (:func:`rotation_prior_terms`, exact in the
  chordal form); ``B`` only as far as their precisions stay positive semi-definite
  (:func:`virtual_point_terms`), the rest counted as spread;
- **rigid**: markers deform with sd ``sigma_r`` (:attr:`StatisticalSettings.deformation_mm`),
  never above ``sigma_d / sqrt(min_rigid_weight)`` (:attr:`StatisticalSettings.min_rigid_weight`);
- **data**: ``sigma_d`` from the EM (the expected residual per direction, corrected for
  the three rotation parameters per frame); ``d_ki`` are robust (Cauchy) weights of the
  distance to the ray, ``1 / (1 + (r / (c sigma_d))^2)``, ``c`` =
  :attr:`StatisticalSettings.robust_threshold`: an outlier is down-weighted, not deleted.
  When the residual of rigid fits of each frame alone (:func:`frame_fit_noise_mm`) is
  below :data:`NOISE_BIAS_RATIO` of the EM's ``sigma_d``, the EM has read the model's bias
  as noise (exact rays) and that residual is taken: exact rays are then fitted exactly.

**Layout offsets** (optional, :attr:`StatisticalSettings.layout_sd_mm`, off by default): the
true marker layout may differ from the plan's ``x_i``. After each round but the last,
:func:`estimate_layout_offsets` gives the MAP offsets ``delta_i`` (Gaussian prior, sd
``layout_sd_mm`` per coordinate) by Gauss-Newton jointly with every frame's pose, the
poses eliminated per frame under the curvature of the pose and rotation Gaussians, in the
gauge of :func:`layout_gauge_basis` (no net translation, rotation or size: the pose keeps
its meaning for the plan's layout); the next round's problem has the reference
``x_i + delta_i``, an ordinary fixed-weight problem of the same form. The fitted points
then follow the learnt layout; the pose is the plan layout's. ``fit.info["layout_offsets_mm"]``.

The outer loop (:func:`fit_statistical`) alternates *estimation* (EM of ``sigma_d``,
``m_T``, ``Sigma_T``, ``q`` given the current rotations; robust weights given the
current points) and *solving* the fixed-weight problem, for
:attr:`StatisticalSettings.rounds` rounds. The problem finally solved is fixed-weight,
quadratic in (Y, T), chordal in R: the certifiable class (docs: the formulation, global minima).

Pose step
---------
Because the pose model is written on the points (a prior on ``y_ki``), the pose step of
the alternation is still Horn's closed form per frame, exact: the prior enters the
Y-step's banded system only (``Lambda`` on the diagonal blocks, ``Lambda mu_i`` on the
right-hand side). A prior written directly on ``T_k`` with an anisotropic ``Sigma_T``,
or a term ``|R_{k+1} - R_k|^2`` coupling rotations, would break that closed form (the
per-frame problem would be a generalised Procrustes problem); the model avoids both.
The rotation Gaussian ``|R_k - R_bar|_F^2`` is, on the lever points, a prior
``lambda |y_kj - (m_T + R_bar L v_j)|^2`` per point: the Y-step pulls the lever points
towards the rotated configuration, and they reach ``R_k`` through Horn's cross-covariance
of all ``n + 5`` points, like the markers; the coupling ``B`` is a full 3 x 3 precision
per lever point, still a per-point term in the Y-step. Nothing new reaches the solvers:
every formulation sees an ordinary motion prior.

Python API (for online use)
---------------------------
``fit_model(problem, name, solver="fast") -> ModelFit``: ``fit.problem`` is the final
fixed-weight problem, ``fit.result`` its solution (a :class:`~pm3opt.result.Result`),
``fit.pose_sd`` the per-frame standard deviations (N, 6) in the contract's order
``t_lr, t_ap, t_si`` (mm), ``rot_lr, rot_ap, rot_si`` (deg), calibrated
(:func:`reported_standard_deviations`; ``fit.pose_sd_laplace`` the plain Laplace sd),
``fit.noise_mm`` the ``sigma_d`` they are scaled with, ``fit.info`` the estimated weights.
``estimate_pose_gaussian(problem, rotations)`` and ``statistical_problem(problem, model, ...)``
are the two halves of one round, for a caller that runs its own loop (for example on a
sliding window). ``pose_covariances(problem, result, noise_mm)`` gives the per-frame 6 x 6
covariances of any solution of any model.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .model import ray_projectors, ray_residuals_mm
from .problem import WEIGHT_READINGS, Problem, objective_terms
from .result import Result

__all__ = [
    "DEFAULT_MODEL",
    "LAYOUT_SD_MM",
    "MODEL_NAMES",
    "ROBUST_SETTINGS",
    "ModelFit",
    "PoseGaussian",
    "RotationGaussian",
    "StatisticalSettings",
    "ar1_rotation_terms",
    "cauchy_consistency",
    "chordal_mean",
    "estimate_layout_offsets",
    "estimate_pose_gaussian",
    "estimate_rotation_gaussian",
    "fit_model",
    "fit_statistical",
    "frame_residual_ratios",
    "layout_gauge_basis",
    "reliable_frames",
    "reported_standard_deviations",
    "rotation_prior_terms",
    "rotation_step_variance",
    "statistical_problem",
]

FloatArray = NDArray[np.float64]

#: The prior sd (mm per coordinate) of the layout offsets chosen on the tuning simulations
#: (``benchmarks/rotation_model_tuning.py --study layout``); ``StatisticalSettings(layout_sd_mm=LAYOUT_SD_MM)``.
LAYOUT_SD_MM = 0.2

#: Names accepted by :func:`fit_model` (and ``--model``).
MODEL_NAMES = ("paper-temporal", "paper-rigid", "real-data", "real-data-6dof", "statistical")

#: The model of ``reconstruct`` and ``demo`` when none is given (see docs/accuracy.md for the rule).
DEFAULT_MODEL = "paper-temporal"


@dataclass(frozen=True)
class StatisticalSettings:
    """The fixed settings of the statistical model (chosen on separately seeded simulations).

    Attributes
    ----------
    deformation_mm : float
        ``sigma_r``, sd of a marker endpoint's departure from the rigid configuration.
    random_walk_scale : float
        ``gamma`` on the estimated random-walk precision (0: no random-walk term).
    robust_threshold : float
        Cauchy scale ``c`` in units of ``sigma_d`` (``inf``: no robust weights).
    rounds : int
        Outer rounds (estimate, then solve); ``sigma_d`` is estimated in the first two.
    min_noise_mm : float
        Floor of ``sigma_d``.
    min_std_mm : float
        Floor of the eigenvalues of ``Sigma_T`` as a standard deviation.
    min_rotation_step_deg : float
        Floor of ``q_w`` (degrees per ``dt_ref``).
    rotation_step_fraction : float
        Floor of ``q_w^2`` as a fraction of its estimate uncorrected for the noise.
    min_rigid_weight : float
        Floor of the rigid weight ``sigma_d^2 / sigma_r^2``: the deformation is never
        believed larger than ``sigma_d / sqrt(min_rigid_weight)`` (a tenth of the noise).
        On nearly exact rays (Simulation I) a fixed ``sigma_r`` would let the pose prior
        move the poorly observed depth; the floor keeps such arcs fitted exactly.
    rotation_prior : bool
        The stationary rotation Gaussian about ``R_bar`` (:class:`RotationGaussian`), its
        spread estimated by EM from round 1's rotations; False: none.
    min_rotation_sd_deg : float
        Floor of its ``s`` (degrees per axis).
    rotation_coupling : bool
        Let the rotation's mean follow the centroid (:attr:`RotationGaussian.coupling`).
    layout_sd_mm : float
        Prior sd per coordinate of the offsets ``delta_i`` of the true marker layout from
        the plan's reference (:func:`estimate_layout_offsets`); 0 (the default): the plan's
        layout is taken as exact (no offsets). :data:`LAYOUT_SD_MM` is the value chosen on
        the tuning simulations; it is not the default because it did not pay on the
        acceptance cases (docs/accuracy.md, "The layout model").
    robust_rotation : bool
        Learn the rotation model (step, spread, coupling) from round 1's reliable frames only
        (:func:`reliable_frames`): a run of badly identified frames then does not inflate
        the rotation walk; False (the default): from every frame.
    robust_scale : bool
        Round 2's ``sigma_d`` and Cauchy weights re-estimated together to a fixed point
        (:func:`_rescaled_weights`, Fisher-consistent for Gaussian noise): gross errors no
        longer inflate the scale at which they are down-weighted; False (the default): as
        before. :data:`ROBUST_SETTINGS` sets both; they are off by default because the
        detector's second pass, which predicts from this model, identified some tuning arcs
        worse with them (docs/accuracy.md, "Robust to runs of bad frames").
    """

    deformation_mm: float = 0.01
    random_walk_scale: float = 1.0
    robust_threshold: float = 3.0
    rounds: int = 3
    min_noise_mm: float = 1e-4
    min_std_mm: float = 0.05
    min_rotation_step_deg: float = 0.1
    rotation_step_fraction: float = 0.1
    min_rigid_weight: float = 100.0
    rotation_prior: bool = True
    min_rotation_sd_deg: float = 0.02
    rotation_coupling: bool = True
    layout_sd_mm: float = 0.0
    robust_rotation: bool = False
    robust_scale: bool = False

    def __post_init__(self) -> None:
        if not (np.isfinite(self.layout_sd_mm) and self.layout_sd_mm >= 0):
            raise InputError(f"layout_sd_mm must be >= 0, got {self.layout_sd_mm!r}")
        if not (np.isfinite(self.deformation_mm) and self.deformation_mm > 0):
            raise InputError(f"deformation_mm must be positive, got {self.deformation_mm!r}")
        if not (np.isfinite(self.random_walk_scale) and self.random_walk_scale >= 0):
            raise InputError(f"random_walk_scale must be >= 0, got {self.random_walk_scale!r}")
        if not self.robust_threshold > 0:
            raise InputError(f"robust_threshold must be > 0, got {self.robust_threshold!r}")
        if not (np.isfinite(self.min_rigid_weight) and self.min_rigid_weight > 0):
            raise InputError(f"min_rigid_weight must be positive, got {self.min_rigid_weight!r}")
        if int(self.rounds) < 1:
            raise InputError(f"rounds must be >= 1, got {self.rounds!r}")


#: The statistical model robust to runs of badly identified frames (issue 15): the rotation model learnt
#: from reliable frames, round 2's scale re-estimated with the weights. Better on first-pass identifications
#: (tuning and held out), not the default (docs/accuracy.md, "Robust to runs of bad frames").
ROBUST_SETTINGS = StatisticalSettings(robust_rotation=True, robust_scale=True)


@dataclass(frozen=True)
class PoseGaussian:
    """The pose model learnt from an arc.

    Attributes
    ----------
    noise_mm : float
        ``sigma_d``.
    mean_mm : ndarray, shape (3,)
        ``m_T``.
    covariance_mm2 : ndarray, shape (3, 3)
        ``Sigma_T``.
    step_variance_mm2 : float
        ``q_si^2``, variance of the si step over ``reference_interval_s``.
    reference_interval_s : float
        ``dt_ref``, the median frame interval.
    posterior_mean_mm : ndarray, shape (N, 3)
        EM posterior means of ``T_k``.
    iterations : int
    """

    noise_mm: float
    mean_mm: FloatArray
    covariance_mm2: FloatArray
    step_variance_mm2: float
    reference_interval_s: float
    posterior_mean_mm: FloatArray
    iterations: int


def chordal_mean(rotations: FloatArray) -> FloatArray:
    """The rotation nearest (Frobenius) to the mean of ``rotations`` (N, 3, 3): the chordal L2 mean."""
    u, _, vt = np.linalg.svd(np.mean(rotations, axis=0))
    d = np.sign(np.linalg.det(u @ vt))
    return np.asarray(u @ np.diag([1.0, 1.0, d]) @ vt, dtype=np.float64)


#: Symmetric 3x3 matrices as their six entries (00, 01, 02, 11, 12, 22) along the first axis, in the EM.
_SYM_ROWS, _SYM_COLS = np.triu_indices(3)
_SYM_FULL = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])
#: Cofactor c_j = a[p] a[q] - a[r] a[s] of each entry j, for the closed-form symmetric 3x3 inverse.
_COFACTOR = np.array([(3, 5, 4, 4), (2, 4, 1, 5), (1, 4, 2, 3), (0, 5, 2, 2), (1, 2, 0, 4), (0, 3, 1, 1)]).T.ravel()
#: Weights that make ``sum_j w_j a_j b_j`` the trace of ``A B`` for symmetric A, B.
_SYM_TRACE = np.array([1.0, 2.0, 2.0, 1.0, 2.0, 1.0])


@dataclass(frozen=True)
class RotationGaussian:
    """The stationary rotation model learnt from an arc: ``R_k = Exp(w_k) R_bar``, ``w_k ~ N(0, s^2 I)``.

    Attributes
    ----------
    mean : ndarray, shape (3, 3)
        ``R_bar``.
    variance_rad2 : float
        ``s^2``, variance per axis of the rotation vector about ``R_bar`` (rad^2).
    iterations : int
        EM iterations.
    coupling : ndarray, shape (3, 3), optional
        ``B`` (rad per mm): the rotation's mean follows the centroid, ``w_k ~ N(B (c_k - m), s^2 I)``
        (the 6-DoF pose Gaussian with a translation-rotation cross-covariance, written as the
        translation's marginal and the rotation's conditional); None: no coupling.
    coupling_sd : ndarray, optional
        Standard deviations of the estimated coupling's entries.
    """

    mean: FloatArray
    variance_rad2: float
    iterations: int = 0
    coupling: FloatArray | None = None
    coupling_sd: FloatArray | None = None


#: The vague rotation prior of round 1 (sd per axis, deg): it keeps every frame's rotation
#: defined (frames with fewer than three detections) and shrinks a well-observed rotation by
#: well under 1 % (round 1's inflated ``sigma_d`` makes it several times stronger than its
#: nominal sd; at 30 deg it held TRM's 11 deg back); :func:`estimate_rotation_gaussian`
#: removes it from the information it reads.
VAGUE_ROTATION_SD_DEG = 180.0


def estimate_rotation_gaussian(
    rotations: FloatArray,
    covariances_rad2: FloatArray,
    prior: RotationGaussian,
    *,
    floor_rad2: float,
    covariates_mm: FloatArray | None = None,
    frames: NDArray[np.bool_] | None = None,
    iterations: int = 500,
    tol: float = 1e-10,
) -> RotationGaussian:
    """EM fit of ``w_k ~ N(mu, s^2 I)`` to the rotations of a fit, corrected for their posterior variance.

    ``rotations`` and ``covariances_rad2`` (rotation block of :func:`pose_covariances`,
    patient axes) are the posterior of each frame's rotation under the Gaussian ``prior``
    (round 1's vague one). Removing the prior gives each frame's likelihood information
    ``J_k = C_k^{-1} - I / s_0^2`` (clipped at zero) and ``h_k = C_k^{-1} w_k - w_0 / s_0^2``;
    then the EM of the linear-Gaussian model ``w_k = N(mu, s^2 I)`` observed with
    information ``J_k`` (E-step ``A_k = J_k + I / s^2``, M-step ``mu`` the mean of the
    posterior means, ``s^2`` their scatter plus the mean posterior variance, per axis)
    converges to the maximum-likelihood spread: a target that does not rotate gets a
    small ``s`` (a strong prior), one that rotates a large one. ``R_bar = Exp(mu) R_0``
    about the chordal mean ``R_0``. ``s^2`` is never below ``floor_rad2``. With
    ``covariates_mm`` (the centroids' departures ``c_k - m``, shape (N, 3)) the mean is
    ``mu + B (c_k - m)`` and the M-step regresses the posterior means on ``(1, c_k - m)``:
    ``B`` is the coupling of :class:`RotationGaussian`, ``s^2`` the residual spread.
    ``frames`` (boolean, shape (N,)): the others carry no information (their rotations are
    missing data to the EM; :func:`reliable_frames`).
    """
    from .so3 import exp, log

    base = chordal_mean(rotations)
    w = log(np.einsum("kab,cb->kac", rotations, base))  # R_k = Exp(w_k) R_0
    w0 = log(prior.mean @ base.T)
    eye = np.eye(3)
    posterior_info = np.linalg.inv(covariances_rad2)
    h = np.einsum("kab,kb->ka", posterior_info, w) - w0 / prior.variance_rad2
    info = posterior_info - eye / prior.variance_rad2
    val, vec = np.linalg.eigh(0.5 * (info + info.transpose(0, 2, 1)))
    info = np.einsum("kab,kb,kcb->kac", vec, np.maximum(val, 0.0), vec)
    if frames is not None:
        unused = ~np.asarray(frames, bool)
        info[unused], h[unused] = 0.0, 0.0
    design = np.ones((w.shape[0], 1))
    if covariates_mm is not None:
        design = np.column_stack([design, covariates_mm])
    coef = np.zeros((design.shape[1], 3))
    s2 = max(float(np.mean(w[frames] ** 2 if frames is not None else w**2)), floor_rad2)
    count = 0
    while count < iterations:
        count += 1
        cov = np.linalg.inv(info + eye / s2)
        post = np.einsum("kab,kb->ka", cov, h + design @ coef / s2)
        coef = np.linalg.lstsq(design, post, rcond=None)[0]
        resid = post - design @ coef
        new = max(float(np.mean(np.sum(resid**2, axis=1) + np.trace(cov, axis1=1, axis2=2))) / 3.0, floor_rad2)
        done = abs(new - s2) <= tol * s2
        s2 = new
        if done:
            break
    coupling = sd = None
    if covariates_mm is not None:
        coupling = np.ascontiguousarray(coef[1:].T)
        sd = _coefficient_sd(design, info, s2)[:, 1:]
    return RotationGaussian(np.asarray(exp(coef[0]) @ base, dtype=np.float64), s2, count, coupling, sd)


def _coefficient_sd(design: FloatArray, info: FloatArray, s2: float) -> FloatArray:
    """Standard deviations (3, p) of the regression coefficients of the rotation's mean, by generalised least squares.

    Marginally ``w_k ~ N(coef^T x_k, V_k)``, ``V_k^{-1} = J_k (I + s^2 J_k)^{-1}`` (defined
    for a singular ``J_k``); the information of ``vec(coef)`` is ``sum_k Z_k^T V_k^{-1} Z_k``
    with ``Z_k = I_3 kron x_k^T``.
    """
    eye = np.eye(3)
    v_inv = np.einsum("kab,kbc->kac", info, np.linalg.inv(eye + s2 * info))
    z = np.einsum("ab,kj->kabj", eye, design).reshape(design.shape[0], 3, -1)
    fisher = np.einsum("kax,kab,kby->xy", z, v_inv, z)
    return np.sqrt(np.diag(np.linalg.pinv(fisher))).reshape(3, design.shape[1])


def _em_step(
    summed: FloatArray, rhs: FloatArray, mean: FloatArray, cov: FloatArray, noise2: float
) -> tuple[FloatArray, FloatArray]:
    """Posterior means (3, N) and covariances (6, N) of ``T_k`` given the rays, batched over frames.

    ``summed`` (6, N): ``sum_i d_ki P_ki``; ``rhs`` (3, N). Covariances as six entries per
    frame (see :data:`_SYM_FULL`), by the closed-form inverse of the symmetric 3x3
    ``A_k = summed_k / sigma^2 + Sigma^{-1}`` (cofactors over the determinant).
    """
    prior = np.linalg.inv(cov)
    a = summed / noise2 + prior[_SYM_ROWS, _SYM_COLS][:, None]
    p, q, r, s = a[_COFACTOR].reshape(4, 6, -1)  # one gather: a[p_j], a[q_j], a[r_j], a[s_j]
    cof = p * q - r * s
    a_inv = cof / np.einsum("jk,jk->k", a[:3], cof[:3])
    post = np.einsum("abk,bk->ak", a_inv[_SYM_FULL], rhs / noise2 + (prior @ mean)[:, None])
    return post, a_inv


def estimate_pose_gaussian(
    problem: Problem,
    rotations: FloatArray | None = None,
    *,
    rotation_dof: bool = False,
    iterations: int = 200,
    tol: float = 1e-7,
    min_std_mm: float = 0.05,
    min_noise_mm: float = 1e-4,
    noise_mm: float | None = None,
    start: PoseGaussian | None = None,
) -> PoseGaussian:
    """EM fit of ``T_k ~ N(m_T, Sigma_T)`` with ``y_ki = R_k x_i + T_k`` on the rays (data weights honoured).

    E-step (batched over frames): ``A_k = sum_i d_ki P_ki / sigma^2 + Sigma^{-1}``,
    ``T_k | rays ~ N(A_k^{-1} (sum_i d_ki P_ki (s_k - R_k x_i) / sigma^2 + Sigma^{-1} m), A_k^{-1})``.
    M-step: ``m`` the mean of the posterior means, ``Sigma`` their scatter plus the mean
    posterior covariance, ``sigma^2`` the expected weighted squared ray distance per
    direction (divided by ``2 n_used - 3 N`` with ``rotation_dof``: the rotations were
    estimated from the same rays). No iteration lowers the marginal likelihood.

    Parameters
    ----------
    problem : Problem
    rotations : ndarray, shape (N, 3, 3), optional
        Fixed ``R_k`` (identity by default).
    rotation_dof : bool
        Count three parameters per frame with at least three detections as used by the rotations.
    noise_mm : float, optional
        Fix ``sigma_d`` instead of estimating it.
    start : PoseGaussian, optional
        Start the EM from this estimate (an earlier round's) instead of ``m = 0``,
        ``Sigma = 100 mm^2 I``, ``sigma_d = 1 mm``.
    """
    n_frames = problem.n_frames
    rot = np.broadcast_to(np.eye(3), (n_frames, 3, 3)) if rotations is None else np.asarray(rotations, float)
    projectors = ray_projectors(problem)  # d_ki m_ki P_ki
    centred = problem.reference_mm - problem.reference_mm.mean(axis=0)
    offsets = problem.sources_mm[:, None, :] - np.einsum("kab,ib->kia", rot, centred)
    rhs = np.einsum("kiab,kib->ka", projectors, offsets)
    used = problem.mask & (problem.data_weights > 0)
    n_dirs = 2.0 * float(used.sum())
    if rotation_dof:
        n_dirs -= 3.0 * float(np.sum(used.sum(axis=1) >= 3))
    if n_dirs <= 0 or np.sum(used.any(axis=1)) < 2:
        raise InputError("the pose model needs detections in at least 2 frames")
    mean, cov, noise2 = np.zeros(3), np.eye(3) * 100.0, 1.0
    if start is not None:
        mean, cov, noise2 = start.mean_mm, start.covariance_mm2, start.noise_mm**2
    if noise_mm is not None:
        noise2 = float(noise_mm) ** 2
    summed = projectors.sum(axis=1)[:, _SYM_ROWS, _SYM_COLS].T  # sum_i d_ki P_ki, (6, N)
    summed_trace = summed * _SYM_TRACE[:, None]
    projected = np.einsum("kiab,kib->kia", projectors, offsets)  # d_ki P_ki (s_k - R_k x_i)
    rhs_t = rhs.T
    min_var, done = min_std_mm**2, 0
    for done in range(1, iterations + 1):  # noqa: B007
        post, a_inv = _em_step(summed, rhs_t, mean, cov, noise2)
        new_mean = post.sum(axis=1) / n_frames
        dev = post - new_mean[:, None]
        new_cov = (a_inv.sum(axis=1) / n_frames)[_SYM_FULL] + dev @ dev.T / n_frames
        w, v = np.linalg.eigh(0.5 * (new_cov + new_cov.T))
        new_cov = (v * np.maximum(w, min_var)) @ v.T
        new_noise2 = noise2
        if noise_mm is None:  # expected weighted squared ray distance: |r|^2_P + tr(P A^{-1}), r = s - R x - T
            resid_p = projected - np.einsum("kiab,bk->kia", projectors, post)
            expected = np.vdot(offsets - post.T[:, None, :], resid_p) + np.vdot(summed_trace, a_inv)
            new_noise2 = max(float(expected) / n_dirs, min_noise_mm**2)
        change = max(float(np.abs(new_mean - mean).max()), float(np.abs(new_cov - cov).max()))
        change = max(change / (1.0 + float(np.abs(new_cov).max())), abs(new_noise2 - noise2) / new_noise2)
        mean, cov, noise2 = new_mean, new_cov, new_noise2
        if change < tol:
            break
    post_t, a_inv = _em_step(summed, rhs_t, mean, cov, noise2)
    post = np.ascontiguousarray(post_t.T)
    dt_ref, q2 = _step_variance(problem.time_s, post[:, 2], a_inv[5], min_std_mm)
    return PoseGaussian(
        noise_mm=float(np.sqrt(noise2)), mean_mm=mean, covariance_mm2=cov, step_variance_mm2=q2,
        reference_interval_s=dt_ref, posterior_mean_mm=post, iterations=done,
    )  # fmt: skip


def _step_variance(time_s: FloatArray, si_mm: FloatArray, si_var: FloatArray, floor_mm: float) -> tuple[float, float]:
    """``(dt_ref, q_si^2)``: the random walk's si step variance per median interval, noise-corrected.

    Robust: the median of the squared steps (scaled to ``dt_ref``) over the median of a
    chi-square with one degree of freedom (0.4549), so that a few jumps (a cough, a
    detection error) do not weaken the random walk of the whole arc.
    """
    if time_s.size < 2:
        return 1.0, floor_mm**2
    dt = np.diff(time_s)
    dt_ref = float(np.median(dt))
    steps2 = np.diff(si_mm) ** 2 * dt_ref / dt
    q2 = float(np.median(steps2)) / 0.4549 - float(np.median(si_var[1:] + si_var[:-1]))
    return dt_ref, max(q2, floor_mm**2)


#: Unit vectors to the vertices of a regular tetrahedron: ``sum_j v_j = 0``, ``sum_j v_j v_j^T = 4/3 I``.
TETRAHEDRON = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]]) / np.sqrt(3.0)

#: The per-frame fits' residual replaces the EM's ``sigma_d`` when it is below this share of it
#: (under noise the two agree to about 20 %, see docs/accuracy.md).
NOISE_BIAS_RATIO = 0.5

#: Virtual points: the centroid, then four lever points ``x_c + L v_j`` (:data:`TETRAHEDRON`).
N_VIRTUAL = 5


def with_virtual_points(problem: Problem, lever_mm: float = 0.0) -> Problem:
    """The problem with :data:`N_VIRTUAL` more reference points, never detected.

    Point ``n`` is the centroid ``x_c`` of the markers (it carries the pose Gaussian);
    points ``n + 1 .. n + 4`` are ``x_c + L v_j`` at the vertices of a regular tetrahedron
    (through the temporal term, they carry the chordal rotation random walk,
    ``sum_j |(R_{k+1} - R_k) L v_j|^2 = (4/3) L^2 |R_{k+1} - R_k|_F^2``, and, as
    ``sum_j v_j = 0``, add ``4 |c_{k+1} - c_k|^2`` for the centroid ``c``). They follow the
    pose through the rigid term like the real points.
    """
    x = problem.reference_mm
    centre = x.mean(axis=0)
    levers = centre + lever_mm * TETRAHEDRON
    n_frames, extra = problem.n_frames, N_VIRTUAL
    pixels = None
    if problem.pixels is not None:
        pixels = np.concatenate([problem.pixels, np.full((n_frames, extra, 2), np.nan)], axis=1)
    return replace(
        problem,
        reference_mm=np.vstack([x, centre, levers]),
        directions=np.concatenate([problem.directions, np.zeros((n_frames, extra, 3))], axis=1),
        mask=np.concatenate([problem.mask, np.zeros((n_frames, extra), bool)], axis=1),
        pixels=pixels,
        data_weights=np.concatenate([problem.data_weights, np.zeros((n_frames, extra))], axis=1),
        motion_prior_mean_mm=None,
        motion_prior_precision=None,
    )


def _lever_mm(problem: Problem, temporal_weight: float, noise2: float, rotation_step_rad2: float | None) -> float:
    """``L`` such that the temporal term's chordal part is ``sigma_d^2 |R_{k+1} - R_k|_F^2 / (2 q_w^2)``.

    The real points already give ``w_t sum_i |dR (x_i - x_c)|^2 ~ w_t S / 3 |dR|_F^2``
    (``S = sum_i |x_i - x_c|^2``); the lever points add ``(4/3) L^2 w_t |dR|_F^2``.
    """
    if rotation_step_rad2 is None or temporal_weight <= 0:
        return 0.0
    x = problem.reference_mm
    spread = float(np.sum((x - x.mean(axis=0)) ** 2))
    wanted = noise2 / (2.0 * rotation_step_rad2 * temporal_weight)
    return float(np.sqrt(max(wanted - spread / 3.0, 0.0) * 0.75))


def ar1_rotation_terms(step_rad2: float, rotation: RotationGaussian) -> tuple[float | None, RotationGaussian]:
    """The walk and stationary terms of a first-order autoregressive rotation with this spread and step.

    For ``w_{k+1} = rho w_k + e_k`` with stationary variance ``s^2`` per axis the step
    variance is ``d^2 = 2 s^2 (1 - rho)``, and the precision of the path splits exactly
    (up to the ends) into a random walk ``rho / q^2 |w_{k+1} - w_k|^2`` and a stationary term
    ``(1 - rho)^2 / q^2 |w_k|^2`` (``q^2 = s^2 (1 - rho^2)``, the innovation variance).
    Adding the full ``|w_k|^2 / s^2`` to a walk learnt alone would count the spread twice
    and shrink a smooth rotation far too much. So, with ``1 - rho = min(d^2 / (2 s^2), 1)``:
    the walk's step variance ``d^2 (1 + rho) / (2 rho)`` (None, no rotation walk, when
    ``rho = 0``) and the stationary variance ``s^2 (1 + rho) / (1 - rho)``. A smooth
    rotation (``rho`` near 1) keeps its walk and gets a weak stationary prior; a target
    whose rotation does not persist from frame to frame (nothing but noise) gets the full
    ``1 / s^2`` and no walk.
    """
    s2 = rotation.variance_rad2
    a = min(step_rad2 / (2.0 * s2), 1.0)  # 1 - rho
    walk = None if a >= 1.0 else step_rad2 * (2.0 - a) / (2.0 * (1.0 - a))
    return walk, replace(rotation, variance_rad2=s2 * (2.0 - a) / a)


def _prior_lever_mm(model: PoseGaussian, rotation: RotationGaussian) -> float:
    """The smallest lever ``L`` at which the rotation prior uses at most half of the centroid's precision.

    ``4 lambda <= eig_min(sigma_d^2 Sigma^{-1} + q B^T B) / 2`` with ``lambda = 3 q / (8 L^2)``,
    ``q = sigma_d^2 / s^2`` (:func:`rotation_prior_terms`); without coupling ``L^2 >= 3 Sigma_max / s^2``.
    """
    q = model.noise_mm**2 / rotation.variance_rad2
    joint = model.noise_mm**2 * np.linalg.inv(model.covariance_mm2)
    if rotation.coupling is not None:
        joint = joint + q * rotation.coupling.T @ rotation.coupling
    return float(np.sqrt(3.0 * q / float(np.linalg.eigvalsh(0.5 * (joint + joint.T))[0])))


def rotation_prior_terms(
    model: PoseGaussian, rotation: RotationGaussian | None, lever_mm: float, excess: float = 0.0
) -> tuple[FloatArray | None, FloatArray]:
    """Motion-prior precisions (5, 3, 3) and means (5, 3) of the virtual points: pose and rotation Gaussians.

    The centroid point ``c`` carries the pose Gaussian ``sigma_d^2 |c_k - m|^2_{Sigma^{-1}}``.
    The rotation Gaussian ``R_k = Exp(w) R_bar``, ``w ~ N(0, s^2 I)`` is
    ``sigma_d^2 |w|^2 / s^2 ~ sigma_d^2 |R_k - R_bar|_F^2 / (2 s^2)``, chordal; on the
    four lever points ``y_kj = c_k + R_k L v_j`` a prior ``lambda |y_kj - (m + R_bar L v_j)|^2``
    gives exactly ``4 lambda |c_k - m|^2 + (4/3) L^2 lambda |R_k - R_bar|_F^2``
    (``sum_j v_j = 0``, ``sum_j v_j v_j^T = 4/3 I``), so ``lambda = 3 sigma_d^2 / (8 L^2 s^2)``
    and the centroid's precision is lowered by ``4 lambda I`` to keep the translation
    Gaussian as estimated. With ``L^2 >= 3 Sigma_max / s^2`` (:func:`_prior_lever_mm`)
    that leaves it positive definite.
    """
    noise2 = model.noise_mm**2
    inverse = noise2 * np.linalg.inv(model.covariance_mm2)
    precision = np.zeros((N_VIRTUAL, 3, 3))
    means = np.zeros((N_VIRTUAL, 3))
    precision[0] = 0.5 * (inverse + inverse.T)
    means[0] = model.mean_mm
    if rotation is None or lever_mm <= 0:
        return precision, means
    lam = 3.0 * noise2 / (8.0 * lever_mm**2 * rotation.variance_rad2)
    levers = lever_mm * TETRAHEDRON @ rotation.mean.T  # u_j = R_bar L v_j
    precision[0] -= 4.0 * lam * np.eye(3)
    precision[1:] = lam * np.eye(3)
    means[1:] = model.mean_mm + levers
    if rotation.coupling is not None:
        q = noise2 / rotation.variance_rad2
        return _coupled_lever_precisions(precision, levers, rotation.coupling, q, excess), means
    return precision, means


def _lever_cross_map(levers: FloatArray) -> FloatArray:
    """The linear map from four vectors ``a_j`` (12 numbers) to ``sum_j u_j a_j^T [u_j]x`` (9 numbers)."""
    from .so3 import hat

    cross = hat(levers)
    columns = []
    for j in range(4):
        for a in range(3):
            vector = np.zeros(3)
            vector[a] = 1.0
            columns.append(np.outer(levers[j], vector @ cross[j]).ravel())
    return np.array(columns).T


def _coupled_lever_precisions(
    precision: FloatArray, levers: FloatArray, coupling: FloatArray, rotation_precision: float, excess: float = 0.0
) -> FloatArray | None:
    """The virtual points' precisions with the coupling ``q |w - B (c - m)|^2`` (``q = sigma_d^2 / s^2``).

    On the lever points ``e_j = y_j - mu_j = c~ - [u_j]x w~`` (small angles), per-point
    precisions ``lambda I + Delta_j`` give the cross term ``-2 c~^T (sum_j Delta_j [u_j]x) w~``
    and the rotation block ``sum_j [u_j]x^T (lambda I + Delta_j) [u_j]x``. With
    ``Delta_j = a_j u_j^T + u_j a_j^T + alpha u_j u_j^T`` (``a_j`` orthogonal to ``u_j``, the
    least-norm solution of ``sum_j u_j a_j^T [u_j]x = q B^T``) the rotation block is left
    as it was (``u_j^T [u_j]x = 0``), the cross term is the wanted one, and
    ``alpha = 2 max_j |a_j|^2 / lambda`` keeps every ``lambda I + Delta_j`` positive definite
    (its smallest eigenvalue is about ``lambda - |a_j|^2 / alpha``). The centroid's precision
    becomes ``sigma_d^2 Sigma^{-1} + q B^T B - 4 lambda I - sum_j Delta_j``, so that the
    translation block is the joint one. ``B`` must be traceless (``tr(u a^T [u]x) = 0``).
    None where the centroid's precision is not positive semi-definite (a coupling too strong
    for the pose Gaussian to give up the precision it needs).
    """
    target = (rotation_precision * coupling.T).ravel()
    solution, *_ = np.linalg.lstsq(_lever_cross_map(levers), target, rcond=None)
    a = solution.reshape(4, 3)
    unit = levers / np.linalg.norm(levers, axis=1, keepdims=True)
    a = a - np.sum(a * unit, axis=1, keepdims=True) * unit
    lam = float(precision[1, 0, 0])
    alpha = 2.0 * float(np.max(np.sum(a**2, axis=1))) / lam
    delta = (
        np.einsum("ja,jb->jab", a, levers) + np.einsum("ja,jb->jab", levers, a)
        + alpha * np.einsum("ja,jb->jab", levers, levers)
    )  # fmt: skip
    out = precision.copy()
    out[1:] += delta
    out[0] += rotation_precision * coupling.T @ coupling - delta.sum(axis=0)
    centroid = _with_si_precision(0.5 * (out[0] + out[0].T), excess)
    if centroid is None:
        return None
    out[0] = centroid
    return out


def _with_si_precision(precision: FloatArray, excess: float) -> FloatArray | None:
    """``precision + e e_si e_si^T`` with the least ``0 <= e <= excess`` that makes it positive semi-definite.

    Only along si (which every projection measures): the lr-ap block must be positive
    definite already, then ``e = max(0, b^T C^{-1} b - a)`` (Schur complement, ``a`` the si
    entry, ``b`` its coupling to lr-ap, ``C`` the lr-ap block). None when no such ``e`` exists.
    """
    block, cross, si = precision[:2, :2], precision[:2, 2], precision[2, 2]
    scale = max(float(np.max(np.abs(precision))), 1e-300)
    if np.linalg.eigvalsh(block)[0] <= 1e-12 * scale:
        return None
    extra = max(0.0, float(cross @ np.linalg.solve(block, cross)) - float(si))
    if extra > excess:
        return None
    out = precision.copy()
    out[2, 2] += extra
    return out


#: A coupling entry is kept when it is this many standard deviations from zero.
COUPLING_SIGNIFICANCE = 2.0

#: Shares of the coupling ``B`` tried, largest first, until the virtual points can carry it.
COUPLING_SHARES = (1.0, 0.8, 0.6, 0.4, 0.2, 0.0)


#: The si bias that the coupling's extra translation precision may cause, as a share of
#: one frame's si noise (:func:`_excess_precision`).
COUPLING_BIAS_SHARE = 1.0


def _excess_precision(problem: Problem, model: PoseGaussian) -> float:
    """The translation precision the coupling may add beyond the pose Gaussian's (objective units).

    An extra precision ``e`` (against ``n_d``, the median weighted detections of a frame, the
    data's information per axis) pulls a departure ``D`` from the mean by about
    ``e D / n_d``; with ``D`` at the pose Gaussian's largest sd and the bias held below
    :data:`COUPLING_BIAS_SHARE` ``c`` of a frame's noise ``sigma_d / sqrt(n_d)``:
    ``e = c sigma_d sqrt(n_d / Sigma_max)``. It scales with ``sigma_d``: exact rays get none.
    """
    weights = np.where(problem.mask, problem.data_weights, 0.0)
    detections = float(np.median(weights.sum(axis=1)))
    spread = float(np.linalg.eigvalsh(model.covariance_mm2)[-1])
    return COUPLING_BIAS_SHARE * model.noise_mm * float(np.sqrt(detections / spread))


def virtual_point_terms(
    problem: Problem,
    model: PoseGaussian,
    temporal_weight: float,
    rotation_step_rad2: float | None,
    rotation: RotationGaussian | None,
) -> tuple[float, FloatArray, FloatArray, float]:
    """Lever ``L``, precisions (5, 3, 3), means (5, 3) of the virtual points, and the share of ``B`` carried.

    The rotation model is split into walk and stationary terms (:func:`ar1_rotation_terms`);
    ``L`` is the walk's (:func:`_lever_mm`), raised where the stationary term needs more
    (:func:`_prior_lever_mm`). A coupling ``B`` that the lever points cannot carry at that
    ``L`` (their precisions would not be positive semi-definite) is shrunk to the largest
    share ``f`` in :data:`COUPLING_SHARES` they can; its trace (a rotation about the
    direction of the translation, which no per-point term can couple) is dropped. The part
    given up, ``B - B_used``, is added to the residual spread,
    ``s^2 + tr((B - B_used) Sigma (B - B_used)^T) / 3``, so that the rotation is not held
    tighter than the model can say.
    """
    noise2 = model.noise_mm**2
    shares = COUPLING_SHARES if rotation is not None and rotation.coupling is not None else (0.0,)
    excess = _excess_precision(problem, model)
    for share in shares:
        current, step = rotation, rotation_step_rad2
        if rotation is not None and rotation.coupling is not None:
            b = rotation.coupling
            used = share * (b - np.diag(np.diag(b)))  # traceless: a screw about an axis is not representable
            lost = float(np.trace((b - used) @ model.covariance_mm2 @ (b - used).T))
            current = replace(
                rotation, variance_rad2=rotation.variance_rad2 + lost / 3.0, coupling=used if share > 0 else None
            )
        if current is not None and step is not None:
            step, current = ar1_rotation_terms(step, current)
        lever = _lever_mm(problem, temporal_weight, noise2, step)
        if current is not None:
            lever = max(lever, _prior_lever_mm(model, current))
        precision, means = rotation_prior_terms(model, current, lever, excess)
        if precision is not None:
            return lever, precision, means, share if current is not None and current.coupling is not None else 0.0
    raise AssertionError("an uncoupled rotation prior is always representable")  # pragma: no cover


def statistical_problem(
    problem: Problem,
    model: PoseGaussian,
    settings: StatisticalSettings,
    data_weights: FloatArray | None = None,
    rotation_step_rad2: float | None = None,
    rotation: RotationGaussian | None = None,
) -> Problem:
    """The fixed-weight problem ``F_stat`` of the module docstring for an estimated pose model.

    Parameters
    ----------
    problem : Problem
        The rays, ``n`` points (its weights are replaced).
    model : PoseGaussian
    settings : StatisticalSettings
    data_weights : ndarray, shape (N, n), optional
        Robust ``d_ki`` (the problem's by default).
    rotation_step_rad2 : float, optional
        ``q_w^2``, variance per axis of the rotation step over ``dt_ref`` (rad^2); None:
        no rotation random walk beyond the one the real points imply.
    rotation : RotationGaussian, optional
        The stationary rotation prior, carried by the lever points (:func:`rotation_prior_terms`);
        None: none.

    Returns
    -------
    Problem
        With ``n + 5`` points: the virtual points of :func:`with_virtual_points`.
    """
    noise2 = model.noise_mm**2
    weights = problem.data_weights if data_weights is None else data_weights
    n_total = problem.n_points + N_VIRTUAL
    walk = problem.n_frames > 1 and settings.random_walk_scale > 0
    temporal = settings.random_walk_scale * noise2 / (n_total * model.step_variance_mm2) if walk else 0.0
    lever, precision, means, _ = virtual_point_terms(problem, model, temporal, rotation_step_rad2, rotation)
    augmented = with_virtual_points(problem.with_options(data_weights=weights), lever)
    precision = np.concatenate([np.zeros((problem.n_points, 3, 3)), precision])
    means = np.concatenate([np.zeros((problem.n_points, 3)), means])
    changes: dict[str, Any] = {
        "rigid_weight": max(noise2 / settings.deformation_mm**2, settings.min_rigid_weight),
        "motion_prior_mean_mm": means,
        "motion_prior_precision": precision,
        "temporal_weight": temporal,
    }
    if walk:
        changes["interval_weights"] = model.reference_interval_s / np.diff(problem.time_s)
    return augmented.with_options(**changes)


def rotation_step_variance(
    problem: Problem,
    result: Result,
    reference_interval_s: float,
    floor_rad2: float,
    raw_fraction: float = 0.1,
    frames: NDArray[np.bool_] | None = None,
) -> float:
    """``q_w^2``: variance per axis of the rotation step over ``dt_ref``, without the estimates' own noise.

    With ``z_k`` the estimated rotations, ``dz_k`` the rotation vector of
    ``R_k^T R_{k+1}`` (scaled by ``sqrt(dt_ref / dt_k)``) and independent estimation errors of
    variance ``v`` per axis, a random walk gives ``E |dz_k|^2 = 3 (q^2 + 2 v)`` and
    ``E dz_k . dz_{k+1} = -3 v``: so ``q^2 = (mean |dz_k|^2 + 2 mean dz_k . dz_{k+1}) / 3``,
    which needs no model of ``v`` (the lag-one moment estimator of the local-level model).
    Never below ``raw_fraction`` of ``mean |dz_k|^2 / 3`` (a moment estimate can reach zero
    when the per-frame noise exceeds the motion, and would then freeze the rotation) nor
    below ``floor_rad2``. ``frames`` (boolean, shape (N,)): only these frames' rotations
    are read, the steps taken between consecutive kept frames over their own intervals
    (a random walk's step over ``m`` intervals has ``m`` times the variance), so that
    badly identified frames (:func:`reliable_frames`) do not inflate it.
    """
    from .so3 import log

    keep = np.ones(problem.n_frames, bool) if frames is None else np.asarray(frames, bool)
    if keep.shape != (problem.n_frames,):
        raise InputError(f"Expected frames of shape ({problem.n_frames},), got {keep.shape}")
    if int(keep.sum()) < 3:
        return floor_rad2
    rot, time_s = result.rotations[keep], problem.time_s[keep]
    steps = log(np.einsum("kba,kbc->kac", rot[:-1], rot[1:]))
    steps = steps * np.sqrt(reference_interval_s / np.diff(time_s))[:, None]
    raw = float(np.mean(np.sum(steps**2, axis=1))) / 3.0
    lag = float(np.mean(np.sum(steps[1:] * steps[:-1], axis=1))) / 3.0
    return max(raw + 2.0 * lag, raw_fraction * raw, floor_rad2)


#: A frame whose largest rotation variance in round 1 exceeds this multiple of the arc's median
#: is too weakly observed to tell the rotation model anything (a marker missing, no detection).
WEAK_FRAME_RATIO = 10.0

#: A frame with a ray whose Cauchy weight after round 1 is below this (a distance above the Cauchy
#: scale) is read as badly identified by :func:`reliable_frames`.
OUTLIER_WEIGHT = 0.5


def reliable_frames(
    covariances_rad2: FloatArray, data_weights: FloatArray, mask: NDArray[np.bool_]
) -> NDArray[np.bool_]:
    """Frames whose round-1 rotation may teach the rotation model, boolean shape (N,).

    A frame is left out when its largest rotation variance (``covariances_rad2``, the rotation
    blocks of :func:`pose_covariances`, shape (N, 3, 3)) exceeds :data:`WEAK_FRAME_RATIO`
    times the arc's median (too few detections to fix the rotation: the vague prior or the
    start decides it) or when one of its detected rays has a robust weight (``data_weights``
    after round 1, shape (N, n)) below :data:`OUTLIER_WEIGHT`: a wrongly identified end that
    a per-frame fit turned the pose to meet. All frames are kept when fewer than half (or
    three) would be.
    """
    largest = np.linalg.eigvalsh(0.5 * (covariances_rad2 + covariances_rad2.transpose(0, 2, 1)))[:, -1]
    weak = largest > WEAK_FRAME_RATIO * float(np.median(largest))
    outlier = np.any(np.asarray(mask, bool) & (np.asarray(data_weights) < OUTLIER_WEIGHT), axis=1)
    keep = ~(weak | outlier)
    if int(keep.sum()) < max(3, keep.size // 2):
        return np.ones(keep.size, bool)
    return np.asarray(keep)


def _robust_weights(problem: Problem, points_mm: FloatArray, noise_mm: float, threshold: float) -> FloatArray:
    """Cauchy weights ``1 / (1 + (r / (c sigma_d))^2)`` of the distances to the rays (zero where undetected)."""
    if not np.isfinite(threshold):
        return np.where(problem.mask, 1.0, 0.0)
    dist = np.linalg.norm(ray_residuals_mm(problem, points_mm), axis=-1)
    return np.where(problem.mask, 1.0 / (1.0 + (dist / (threshold * noise_mm)) ** 2), 0.0)


@dataclass(frozen=True, eq=False)
class ModelFit:
    """A model's final problem, its solution and per-frame uncertainty.

    Attributes
    ----------
    model : str
    problem : Problem
        The fixed-weight problem finally solved (``compare`` and ``certify`` take it).
    result : Result
        The solution on the problem's real points (``result.objective`` is the final
        problem's objective).
    noise_mm : float
        ``sigma_d`` (mm at the point) that scales the covariances.
    pose_sd : ndarray, shape (N, 6), or None
        Standard deviations ``t_lr, t_ap, t_si`` (mm), ``rot_lr, rot_ap, rot_si`` (deg).
    info : dict
        Estimated weights and settings (JSON-ready).
    final_result : Result or None
        The solution of :attr:`problem` with every one of its points, when it has more
        than the data (the statistical model's virtual centroid point).
    pose_sd_laplace : ndarray, shape (N, 6), or None
        The statistical model's uncalibrated sd (the Laplace posterior ``sigma_d^2 H^-1``
        alone); :attr:`pose_sd` are the reported sd (:func:`reported_standard_deviations`).
    """

    model: str
    problem: Problem
    result: Result
    noise_mm: float
    pose_sd: FloatArray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    final_result: Result | None = None
    pose_sd_laplace: FloatArray | None = None

    @property
    def solution(self) -> Result:
        """The solution of :attr:`problem` itself (with the virtual point, for the statistical model)."""
        return self.result if self.final_result is None else self.final_result


def layout_gauge_basis(reference_mm: FloatArray) -> FloatArray:
    """Orthonormal basis (3n, m) of the layout offsets with no net translation, rotation or scale.

    The gauge: ``sum_i delta_i = 0`` and ``sum_i (x_i - x_c) x delta_i = 0`` (to first order, a
    rigid motion of all offsets is a change of the pose, which the offsets must not take
    over), and ``sum_i (x_i - x_c) . delta_i = 0``: the layout keeps the plan's size, which
    a projection confuses with depth (the magnification; with each frame's pose free the
    size is all but unidentifiable, and a size error moves the depth of every frame). For
    ``n`` points in general position ``m = 3n - 7`` (the layout's shape); a collinear
    layout has one rotation fewer to remove.
    """
    from .so3 import hat

    x = np.asarray(reference_mm, dtype=np.float64)
    n = x.shape[0]
    arm = hat(x - x.mean(axis=0))  # [r_i]x: r_i x delta_i = [r_i]x delta_i
    scale = (x - x.mean(axis=0)).ravel()[None, :]  # sum_i (x_i - x_c) . delta_i: the layout's size
    constraints = np.vstack([np.tile(np.eye(3), n), np.hstack(list(arm)), scale])
    _, sv, vt = np.linalg.svd(constraints)
    rank = int(np.sum(sv > 1e-9 * sv[0]))
    return np.ascontiguousarray(vt[rank:].T)


def estimate_layout_offsets(
    problem: Problem,
    result: Result,
    noise_mm: float,
    sd_mm: float,
    offsets_mm: FloatArray | None = None,
    pose_precision: FloatArray | None = None,
) -> FloatArray:
    """MAP offsets ``delta_i`` (n, 3) of the true marker layout from the plan's ``x_i``, each frame's pose marginalised.

    The rigid points ``y_ki = R_k (x_i + delta_i) + T_k``; the data term (robust weights
    honoured), a Gaussian prior ``sigma_d^2 |delta_i|^2 / sd^2`` per point and, per frame,
    a Gaussian prior on the pose about the centroid (``pose_precision``, 6 x 6 in
    objective units on (body rotation, centroid translation), centred on ``pose_mean`` =
    (``R_bar``, ``m_T``); none by default). One Gauss-Newton step of this objective
    jointly in ``delta`` and every frame's pose, from ``result``'s poses and
    ``offsets_mm`` (the layout they were fitted with), each frame's pose eliminated
    (Schur complement), the step kept in the gauge of :func:`layout_gauge_basis` (no net
    translation or rotation: the pose keeps its meaning for the plan's layout). So an
    offset is what no pose of a frame explains: exact rays of an exact layout give zero
    offsets even where the poses are a little off (a motion prior's pull), and with three
    points a frame (a pose fits any layout) only the pose prior tells the layout.
    """
    from .so3 import exp

    x = problem.reference_mm
    old = np.zeros_like(x) if offsets_mm is None else np.asarray(offsets_mm, dtype=np.float64)
    if sd_mm <= 0:
        return np.zeros_like(x)
    basis = layout_gauge_basis(x)
    if basis.shape[1] == 0:
        return np.zeros_like(x)
    rot = np.array(result.rotations, dtype=np.float64)
    centroid = np.einsum("kab,b->ka", rot, x.mean(axis=0)) + result.translations_mm
    precision = np.zeros((6, 6)) if pose_precision is None else np.asarray(pose_precision, dtype=np.float64)
    moved = np.zeros((rot.shape[0], 6))  # each frame's pose change from the result's (its prior's mean)
    for _ in range(LAYOUT_ITERATIONS):
        step, pose_step = _layout_step(problem, rot, centroid, old, moved, precision, (noise_mm / sd_mm) ** 2, basis)
        old = old + step
        rot = np.einsum("kab,kbc->kac", rot, exp(pose_step[:, :3]))
        centroid = centroid + pose_step[:, 3:]
        moved = moved + pose_step
        if float(np.abs(step).max()) < 1e-10:
            break
    return np.asarray(old, dtype=np.float64)


#: Gauss-Newton iterations of :func:`estimate_layout_offsets` (at most; it stops when a step is below 1e-10 mm).
LAYOUT_ITERATIONS = 10


def _layout_step(
    problem: Problem,
    rot: FloatArray,
    centroid: FloatArray,
    offsets: FloatArray,
    moved: FloatArray,
    pose_precision: FloatArray,
    layout_precision: float,
    basis: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """One Gauss-Newton step (layout (n, 3), poses (N, 6) as body rotation and centroid shift), poses eliminated."""
    from .so3 import hat

    x = problem.reference_mm
    n = x.shape[0]
    arm = x + offsets - x.mean(axis=0)  # r_i, the layout about the centroid
    proj = ray_projectors(problem)  # D_ki
    resid = problem.sources_mm[:, None, :] - centroid[:, None, :] - np.einsum("kab,ib->kia", rot, arm)
    eye = np.broadcast_to(np.eye(3), (rot.shape[0], n, 3, 3))
    j_pose = np.concatenate([-np.einsum("kab,ibc->kiac", rot, hat(arm)), eye], axis=3)  # d y / d (w, t)
    dj = np.einsum("kiab,kibc->kiac", proj, j_pose)  # D J, (N, n, 3, 6)
    h_bb = np.einsum("kiab,kiac->kbc", j_pose, dj) + pose_precision
    g_b = np.einsum("kiab,kia->kb", dj, resid) - moved @ pose_precision.T
    cross = np.einsum("kab,kibc->kiac", rot.transpose(0, 2, 1), dj).reshape(-1, 3 * n, 6)  # R^T D J
    h_aa = np.einsum("kba,kibc,kcd->kiad", rot, proj, rot).sum(axis=0)  # (n, 3, 3)
    g_a = np.einsum("kba,kibc,kic->ia", rot, proj, resid) - layout_precision * offsets
    regular = 1e-12 * np.eye(6) * np.trace(h_bb, axis1=1, axis2=2)[:, None, None]
    solved = np.linalg.solve(h_bb + regular, np.concatenate([cross.transpose(0, 2, 1), g_b[:, :, None]], axis=2))
    schur = -np.einsum("kab,kbc->ac", cross, solved[:, :, :-1])
    for i in range(n):
        schur[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] += h_aa[i] + layout_precision * np.eye(3)
    rhs = g_a.ravel() - np.einsum("kab,kb->a", cross, solved[:, :, -1])
    step = basis @ np.linalg.solve(basis.T @ schur @ basis, basis.T @ rhs)
    pose_step = solved[:, :, -1] - np.einsum("kab,b->ka", solved[:, :, :-1], step)
    return step.reshape(n, 3), pose_step


def _next_layout(
    problem: Problem,
    result: Result,
    layout: FloatArray,
    gaussian: PoseGaussian,
    rotation: RotationGaussian | None,
    settings: StatisticalSettings,
) -> FloatArray:
    """The layout offsets for the next round, each frame's pose marginalised under the pose and rotation Gaussians."""
    noise2 = gaussian.noise_mm**2
    precision = np.zeros((6, 6))
    precision[3:, 3:] = noise2 * np.linalg.inv(gaussian.covariance_mm2)
    if rotation is not None:
        precision[:3, :3] = noise2 / rotation.variance_rad2 * np.eye(3)
    return estimate_layout_offsets(problem, result, gaussian.noise_mm, settings.layout_sd_mm, layout, precision)


def fit_statistical(
    problem: Problem,
    *,
    solver: Callable[..., Result] | None = None,
    settings: StatisticalSettings | None = None,
    **solver_options: Any,
) -> ModelFit:
    """The statistical model: estimate the weights, solve, repeat (the module docstring's outer loop).

    Parameters
    ----------
    problem : Problem
        The rays and times (its weights are not used).
    solver : callable, optional
        ``run(problem, *, initial=None, **options) -> Result`` for the fixed-weight
        problem; the fast exact solver by default.
    settings : StatisticalSettings, optional
    **solver_options
        Passed to the solver.
    """
    from .fast import solve_fast

    start = time.perf_counter()
    settings = settings or StatisticalSettings()
    solve = solver or solve_fast
    rotations = None
    weights = np.where(problem.mask, 1.0, 0.0)
    result: Result | None = None
    base = problem.with_options(data_weights=weights)
    final = base
    gaussian: PoseGaussian | None = None
    previous_noise = np.inf
    rounds = 0
    frame_noise = max(frame_fit_noise_mm(base, solve, **solver_options), settings.min_noise_mm)
    vague = RotationGaussian(np.eye(3), np.radians(VAGUE_ROTATION_SD_DEG) ** 2)
    rotation: RotationGaussian | None = vague if settings.rotation_prior else None
    kept_step: float | None = None
    layout = np.zeros_like(problem.reference_mm)
    for round_ in range(int(settings.rounds)):
        planned = replace(problem, reference_mm=problem.reference_mm + layout) if np.any(layout) else problem
        current = planned.with_options(data_weights=weights)
        # sigma_d is estimated in rounds 1 and 2 (from rotations without a random walk), then kept:
        # re-estimated from a smoothed solution it would grow with the smoothing it causes.
        gaussian = estimate_pose_gaussian(
            current, rotations, rotation_dof=round_ > 0, min_std_mm=settings.min_std_mm,
            min_noise_mm=settings.min_noise_mm, noise_mm=None if round_ < 2 else previous_noise, start=gaussian,
        )  # fmt: skip
        if round_ == 1 and settings.robust_scale and result is not None:
            gaussian, weights = _rescaled_weights(problem, planned, result, rotations, gaussian, weights, settings)
            current = planned.with_options(data_weights=weights)
        # A per-frame rigid fit's residual far below the EM's sigma_d means the EM read the model's
        # bias (the shrunk rotations of round 1) as noise, as on exact rays: take the residual then.
        if round_ == 1 and frame_noise < NOISE_BIAS_RATIO * gaussian.noise_mm:
            gaussian = estimate_pose_gaussian(
                current, rotations, rotation_dof=True, min_std_mm=settings.min_std_mm,
                min_noise_mm=settings.min_noise_mm, noise_mm=frame_noise, start=gaussian,
            )  # fmt: skip
        rotation_step, rotation, kept_step = _rotation_round(
            round_, final, result, rotation, kept_step, previous_noise, gaussian, settings, weights
        )
        previous_noise, rounds = gaussian.noise_mm, round_ + 1
        # Round 1 knows no rotation yet (sigma_d then holds the rotation's misfit): no random
        # walk there, so that the first rotations come from each frame's own rays.
        round_settings = settings if round_ > 0 else replace(settings, random_walk_scale=0.0)
        final = statistical_problem(planned, gaussian, round_settings, weights, rotation_step, rotation)
        result = solve(final, initial=_initial(problem, gaussian, result), **solver_options)
        rotations = result.rotations
        real = result.points_mm[:, : problem.n_points]
        weights = _robust_weights(problem, real, gaussian.noise_mm, settings.robust_threshold)
        if settings.layout_sd_mm > 0 and round_ < settings.rounds - 1:  # the next round's layout, from these poses
            seen = problem.with_options(data_weights=weights)
            noise = frame_noise if frame_noise < NOISE_BIAS_RATIO * gaussian.noise_mm else gaussian.noise_mm
            layout = _next_layout(seen, result, layout, replace(gaussian, noise_mm=noise), rotation, settings)
    assert result is not None and gaussian is not None
    extra = rotation_model_info(rotation if rounds > 1 else None, kept_step)
    extra["layout_offsets_mm"] = (final.reference_mm[: problem.n_points] - problem.reference_mm).tolist()
    if rotation is not None and rotation.coupling is not None and rounds > 1 and extra["rotation_prior"]:
        extra["rotation_prior"].update(_coupling_info(problem, gaussian, final.temporal_weight, kept_step, rotation))
    return _finish_fit("statistical", final, result, gaussian, settings, rounds, time.perf_counter() - start, extra)


#: Iterations of the robust scale at round 2 (:func:`_rescaled_weights`).
NOISE_SCALE_ITERATIONS = 10

#: The share of detected rays :func:`_rescaled_weights` may down-weight (Gaussian noise: 1.1 %; chosen
#: between 0.05, 0.10 and 0.15 on planted runs of the tuning arcs 320-331 and Simulation I at seed 100).
MAX_OUTLIER_SHARE = 0.10

#: :func:`_rescaled_weights` is kept only when the scale fell below this share of the EM's (chosen on the
#: tuning material of ``benchmarks/bad_run_study.py``: clean Gaussian arcs 0.86-1.0, identified image
#: arcs 0.49-0.82, planted runs 0.58-0.94).
SCALE_CHANGE = 0.85


def cauchy_consistency(threshold: float) -> float:
    """``kappa``: the Cauchy-weighted scale of 2D Gaussian residuals over their sd, at the true sd.

    With weights ``w = 1 / (1 + |r|^2 / (c sigma)^2)`` and ``|r|^2 / sigma^2 ~ chi2_2``,
    ``kappa^2 = E[w |r|^2] / (2 sigma^2) = (a / 2) (1 - (a / 2) e^{a/2} E_1(a / 2))``,
    ``a = c^2`` (0.849 at ``c = 3``): dividing the weighted estimate by it makes the true
    sd the fixed point of the re-weighting on Gaussian data (Fisher consistency).
    """
    from scipy.special import exp1

    if not np.isfinite(threshold):
        return 1.0
    half = 0.5 * float(threshold) ** 2
    return float(np.sqrt(half * (1.0 - half * np.exp(half) * exp1(half))))


def _rescaled_weights(
    problem: Problem,
    planned: Problem,
    result: Result,
    rotations: FloatArray | None,
    gaussian: PoseGaussian,
    weights: FloatArray,
    settings: StatisticalSettings,
) -> tuple[PoseGaussian, FloatArray]:
    """Round 2's ``sigma_d`` and Cauchy weights as a joint fixed point (an M-estimate of scale).

    Round 1's weights were taken at round 1's ``sigma_d``, which gross errors inflate (every
    ray weighs 1 there): at that scale the errors keep weights of 0.1-0.5 and pull the pose.
    Re-weighting round 1's solution at the EM's new ``sigma_d`` (over
    :func:`cauchy_consistency`, so that Gaussian noise keeps its sd) and re-estimating it,
    until it changes by less than 1 %, lets the scale fall to the good rays' while the gross
    errors lose their weight. It stops before a step that would down-weight (below 0.5) more
    than :data:`MAX_OUTLIER_SHARE` of the detected rays: there the residuals are the model's
    bias, not gross errors (exact rays, where round 1's shrunk rotations miss every ray). The
    result is kept only when the scale fell below :data:`SCALE_CHANGE` of the EM's: else the
    arc shows no gross errors worth the change, and round 2 goes on as before. The consistency
    factor sets the weights' scale only: the returned Gaussian carries the EM's own ``sigma_d``
    (the option's figures in docs/accuracy.md were measured so).
    """
    real = result.points_mm[:, : problem.n_points]
    kappa = cauchy_consistency(settings.robust_threshold)
    noise = start_noise = gaussian.noise_mm
    start = (gaussian, weights)
    detected = max(int(problem.mask.sum()), 1)
    for _ in range(NOISE_SCALE_ITERATIONS):
        trial = _robust_weights(problem, real, noise, settings.robust_threshold)
        if np.sum(problem.mask & (trial < OUTLIER_WEIGHT)) > MAX_OUTLIER_SHARE * detected:
            break
        weights = trial
        before = noise
        gaussian = estimate_pose_gaussian(
            planned.with_options(data_weights=weights), rotations, rotation_dof=True,
            min_std_mm=settings.min_std_mm, min_noise_mm=settings.min_noise_mm, start=gaussian,
        )  # fmt: skip
        noise = max(gaussian.noise_mm / kappa, settings.min_noise_mm)
        if abs(noise - before) <= 0.01 * before:
            break
    return (gaussian, weights) if noise < SCALE_CHANGE * start_noise else start


def _coupling_info(
    problem: Problem, gaussian: PoseGaussian, temporal_weight: float, step: float | None, rotation: RotationGaussian
) -> dict[str, Any]:
    """The coupling's si column, the share the virtual points carry and :func:`axis_spread_ratio`, JSON-ready."""
    assert rotation.coupling is not None
    share = virtual_point_terms(problem, gaussian, temporal_weight, step, rotation)[3]
    return {
        "coupling_rad_per_mm": rotation.coupling[:, 2].tolist(),
        "coupling_share": share,
        "axis_spread_ratio": axis_spread_ratio(gaussian, rotation, share).tolist(),
    }


def axis_spread_ratio(model: PoseGaussian, rotation: RotationGaussian, share: float) -> FloatArray:
    """Per rotation axis, the spread the learnt coupling implies over the spread the model uses, shape (3,).

    The part of ``B`` the virtual points do not carry (its diagonal, and ``1 - share`` of the
    rest: :func:`virtual_point_terms`) moves the rotation by ``(B - B_used) (c - m)``, of
    variance ``l_a = ((B - B_used) Sigma (B - B_used)^T)_aa`` along axis ``a``; the model
    adds it to the spread isotropically, ``s^2 + sum_a l_a / 3``. The ratio is
    ``(s^2 + l_a) / (s^2 + sum_a l_a / 3)``: above 1 where the prior holds that axis tighter
    than the learnt motion says (all ones without a coupling).
    """
    if rotation.coupling is None:
        return np.ones(3)
    b = rotation.coupling
    given_up = b - share * (b - np.diag(np.diag(b)))
    lost = np.diag(given_up @ model.covariance_mm2 @ given_up.T)
    s2 = rotation.variance_rad2
    return np.asarray((s2 + lost) / (s2 + lost.sum() / 3.0))


def _rotation_round(
    round_: int,
    final: Problem,
    result: Result | None,
    rotation: RotationGaussian | None,
    kept_step: float | None,
    previous_noise: float,
    gaussian: PoseGaussian,
    settings: StatisticalSettings,
    weights: FloatArray | None = None,
) -> tuple[float | None, RotationGaussian | None, float | None]:
    """This round's rotation step ``q_w^2``, rotation model and the step kept for later rounds.

    The rotation model (spread, coupling and step) is learnt from round 1's per-frame
    rotations only, then kept: re-estimated from a solution it has smoothed, it would read
    its own smoothing. Without a rotation model the step is re-estimated every round. With
    :attr:`StatisticalSettings.robust_rotation` round 1's :func:`reliable_frames` (from its
    rotation covariances and the robust ``weights`` of its solution) alone teach it.
    """
    step = None
    if result is None:
        return step, rotation, kept_step
    learn = round_ == 1 and rotation is not None
    wanted = learn or (round_ == 1 and settings.robust_rotation)
    cov = _round_one_covariances(final, result, gaussian.noise_mm) if wanted else None
    frames = None
    if settings.robust_rotation and cov is not None and weights is not None:
        frames = reliable_frames(cov, weights, final.mask[:, : weights.shape[1]])
    if round_ == 1 or rotation is None:  # from the last solution
        floor = np.radians(settings.min_rotation_step_deg) ** 2
        interval = gaussian.reference_interval_s
        step = rotation_step_variance(final, result, interval, floor, settings.rotation_step_fraction, frames)
    if learn:
        assert rotation is not None
        rotation = _learn_rotation(cov, result, rotation, previous_noise, gaussian, settings, frames)
        kept_step = step
    elif round_ > 1 and rotation is not None:
        step = kept_step
    return step, rotation, kept_step


def _round_one_covariances(final: Problem, result: Result, noise_mm: float) -> FloatArray | None:
    """The rotation blocks (N, 3, 3) of :func:`pose_covariances` at round 1's solution; None when singular."""
    from .uncertainty import pose_covariances

    try:
        return np.asarray(pose_covariances(final, result, noise_mm)[:, :3, :3])
    except InputError:
        return None


def rotation_model_info(rotation: RotationGaussian | None, step_rad2: float | None) -> dict[str, Any]:
    """The learnt rotation model as JSON-ready figures (degrees): spread, step, and the final problem's terms."""
    if rotation is None or step_rad2 is None:
        return {"rotation_prior": None}
    from .so3 import log

    walk, stationary = ar1_rotation_terms(step_rad2, rotation)
    return {
        "rotation_prior": {
            "spread_deg": float(np.degrees(np.sqrt(rotation.variance_rad2))),
            "step_deg": float(np.degrees(np.sqrt(step_rad2))),
            "mean_angle_deg": float(np.degrees(np.linalg.norm(log(rotation.mean)))),
            "stationary_sd_deg": float(np.degrees(np.sqrt(stationary.variance_rad2))),
            "walk_step_deg": None if walk is None else float(np.degrees(np.sqrt(walk))),
        }
    }


def _learn_rotation(
    cov: FloatArray | None,
    result: Result,
    prior: RotationGaussian,
    fit_noise_mm: float,
    gaussian: PoseGaussian,
    settings: StatisticalSettings,
    frames: NDArray[np.bool_] | None = None,
) -> RotationGaussian | None:
    """The rotation Gaussian from round 1's solution (per-frame rotations under the vague prior).

    ``cov``: its rotation covariances at this round's ``sigma_d``; the vague prior's share of
    the information was ``sigma_fit^2 / s_0^2`` in these units. None (no rotation prior) when
    the Hessian there is singular. With :attr:`StatisticalSettings.rotation_coupling` the
    rotation's mean follows the pose Gaussian's posterior centroids (``B``). ``frames``: the
    frames that inform it (all by default).
    """
    if cov is None:
        return None
    noise_mm = gaussian.noise_mm
    seen = replace(prior, variance_rad2=prior.variance_rad2 * noise_mm**2 / fit_noise_mm**2)
    floor = np.radians(settings.min_rotation_sd_deg) ** 2
    if not settings.rotation_coupling:
        return estimate_rotation_gaussian(result.rotations, cov, seen, floor_rad2=floor, frames=frames)
    # The si motion is seen by every projection; lr and ap are partly depth, poorly known per frame.
    si = (gaussian.posterior_mean_mm - gaussian.mean_mm)[:, 2:]
    fit = estimate_rotation_gaussian(result.rotations, cov, seen, floor_rad2=floor, covariates_mm=si, frames=frames)
    assert fit.coupling is not None and fit.coupling_sd is not None
    # Keep only what the arc shows (|b| > 2 sd): a coupling learnt from noise would invent rotation.
    keep = np.where(np.abs(fit.coupling) > COUPLING_SIGNIFICANCE * fit.coupling_sd, fit.coupling, 0.0)
    lost = float(np.sum((fit.coupling - keep) ** 2)) * float(gaussian.covariance_mm2[2, 2]) / 3.0
    full = np.column_stack([np.zeros((3, 2)), keep])
    return replace(fit, variance_rad2=fit.variance_rad2 + lost, coupling=full if np.any(keep) else None)


def frame_fit_noise_mm(problem: Problem, solve: Callable[..., Result], **solver_options: Any) -> float:
    """``sigma_d`` from rigid fits of each frame alone: the data residual per direction, minus 6 per frame.

    No motion model enters (temporal weight 1e-6, rigid weight 1e4 per mm^2 of the data),
    so the residual is the noise and not a model's bias: on noise-free rays it is zero,
    and the statistical model then fits them exactly (its prior terms scale with
    ``sigma_d^2``). ``inf`` when the frames have less than one redundant direction each
    on average (three points a frame determine a rigid pose exactly: the residual would
    be zero whatever the noise).
    """
    from .pm3 import solve_pm3

    used = problem.mask & (problem.data_weights > 0)
    counts = used.sum(axis=1)
    redundant = float(np.sum(np.where(counts >= 3, 2 * counts - 6, 0)))
    if redundant < problem.n_frames:  # three points a frame (KIM): a rigid fit is exact, no noise left
        return np.inf
    rigid = problem.with_options(temporal_weight=1e-6, rigid_weight=1e4)
    return residual_noise_mm(rigid, solve(rigid, initial=solve_pm3(rigid), **solver_options))


def _initial(problem: Problem, gaussian: PoseGaussian, result: Result | None) -> Any:
    """The last solution, or ``R = I`` and the EM's centroid positions."""
    if result is not None:
        return result
    identity = np.broadcast_to(np.eye(3), (problem.n_frames, 3, 3))
    return identity, gaussian.posterior_mean_mm - problem.reference_mm.mean(axis=0)


def _finish_fit(
    name: str,
    final: Problem,
    result: Result,
    gaussian: PoseGaussian,
    settings: StatisticalSettings,
    rounds: int,
    seconds: float,
    extra: dict[str, Any] | None = None,
) -> ModelFit:
    info = {
        "model": name,
        "noise_mm": gaussian.noise_mm,
        "pose_mean_mm": gaussian.mean_mm.tolist(),
        "pose_covariance_mm2": gaussian.covariance_mm2.tolist(),
        "step_variance_mm2": gaussian.step_variance_mm2,
        "reference_interval_s": gaussian.reference_interval_s,
        "temporal_weight": final.temporal_weight,
        "rigid_weight": final.rigid_weight,
        "downweighted": int(np.sum(final.data_weights[final.mask] < 0.5)),
        "rounds": rounds,
        "settings": {k: float(v) for k, v in vars(settings).items()},
        **(extra or {}),
    }
    ratio = (extra or {}).get("rotation_prior") or {}
    axis_ratio = np.asarray(ratio.get("axis_spread_ratio", np.ones(3)))
    laplace, sd = _laplace_and_reported_sd(final, result, gaussian.noise_mm, axis_ratio, settings.robust_threshold)
    full = replace(
        result, seconds=seconds, info={**result.info, **info},
        log=(*result.log, f"statistical model: sigma_d {gaussian.noise_mm:.4f} mm, {rounds} rounds"),
    )  # fmt: skip
    real = replace(full, points_mm=np.ascontiguousarray(full.points_mm[:, : final.n_points - N_VIRTUAL]))
    return ModelFit(name, final, real, gaussian.noise_mm, sd, info, final_result=full, pose_sd_laplace=laplace)


#: Per component (``t_lr, t_ap, t_si, rot_lr, rot_ap, rot_si``), the empirical factor on the
#: statistical model's sd (after the curvature Hessian, the axis-spread term and the per-frame
#: residual widening of :func:`reported_standard_deviations`), chosen on tuning material only
#: (``benchmarks/sd_rechoice_study.py``: the ray-level families of seeds 100-149 and rendered
#: image arcs with their own seeded motions, tuning seeds 300-309 at 0.5 s and 400-409 at 3 s,
#: first and second pass): per component, the factor (step 0.01) that puts the most tuning
#: families' 2-sd coverage within 90-98 %, ties broken by the squared distance from 94 %. The
#: Laplace posterior of a model whose weights were learnt is not the estimate's error
#: distribution (docs/accuracy.md, "Per-frame uncertainty"); these factors are empirical.
SD_CALIBRATION = (0.72, 0.71, 0.74, 0.70, 0.65, 0.75)


def calibrated_standard_deviations(
    laplace_sd: FloatArray,
    axis_spread_ratio: FloatArray,
    frame_ratio: FloatArray | None = None,
) -> FloatArray:
    """The reported sd (N, 6) from a Laplace sd: the rotations widened where the prior is too tight, each
    frame widened by its residual, times :data:`SD_CALIBRATION`.

    Along rotation axis ``a`` the variance is multiplied by ``max(r_a, 1)``, ``r_a``
    :func:`axis_spread_ratio`: for a scalar Gaussian shrinkage problem (data information
    ``J``, prior precision ``1 / s^2``) whose truth varies ``r`` times more than ``s^2``, the
    mean squared error is ``var + r (post - var)`` with ``post`` the Laplace variance and
    ``var`` its noise part, at most ``r post``. Axes the model holds looser than the learnt
    coupling says (``r_a < 1``) are not narrowed (on the tuning arcs that narrowed them too much).
    Frame ``k``'s variance is multiplied by ``max(1, frame_ratio_k)`` (its Birge ratio,
    :func:`frame_residual_ratios`): a frame whose rays the solution misses by more than the
    noise level says (a grossly wrong end, down-weighted but not gone) is less certain than
    the Hessian, which sees the end only through its robust weight, says.

    Parameters
    ----------
    laplace_sd : ndarray, shape (N, 6)
        :func:`pm3opt.uncertainty.pose_standard_deviations` (or with the curvature blocks).
    axis_spread_ratio : ndarray, shape (3,)
    frame_ratio : ndarray, shape (N,), optional
        No per-frame widening when None.
    """
    widen = np.concatenate([np.ones(3), np.sqrt(np.maximum(np.asarray(axis_spread_ratio, dtype=float), 1.0))])
    sd = laplace_sd * widen
    if frame_ratio is not None:
        sd = sd * np.sqrt(np.maximum(np.asarray(frame_ratio, dtype=float), 1.0))[:, None]
    return np.asarray(sd * np.asarray(SD_CALIBRATION))


def reported_standard_deviations(
    final: Problem, result: Result, noise_mm: float, axis_spread_ratio: FloatArray, robust_threshold: float
) -> FloatArray:
    """The statistical model's reported sd (N, 6) at its solution ``result`` of ``final`` (with the virtual points).

    The Laplace sd with the Cauchy loss's curvature in place of its IRLS weight in the
    Hessian (:func:`pm3opt.uncertainty.robust_curvature_blocks`, scale ``robust_threshold
    sigma_d``), then :func:`calibrated_standard_deviations` with each frame's robust-weighted
    Birge ratio (:func:`frame_residual_ratios`). The estimate is not touched.
    """
    return _laplace_and_reported_sd(final, result, noise_mm, axis_spread_ratio, robust_threshold)[1]


def _laplace_and_reported_sd(
    final: Problem, result: Result, noise_mm: float, axis_spread_ratio: FloatArray, robust_threshold: float
) -> tuple[FloatArray, FloatArray]:
    """The plain Laplace sd and :func:`reported_standard_deviations`, from one Hessian (two selected inversions)."""
    from .uncertainty import covariance_standard_deviations, pose_covariance_pair, robust_curvature_blocks

    curvature = robust_curvature_blocks(final, result, float(robust_threshold) * noise_mm)
    plain, curved = pose_covariance_pair(final, result, noise_mm, curvature)
    ratios = frame_residual_ratios(final, result, noise_mm)
    reported = calibrated_standard_deviations(covariance_standard_deviations(curved), axis_spread_ratio, ratios)
    return covariance_standard_deviations(plain), reported


def frame_residual_ratios(problem: Problem, result: Result, noise_mm: float, *, weighted: bool = True) -> FloatArray:
    """Per frame, the Birge ratio ``chi2_k / dof_k`` of its data residual, shape (N,).

    ``chi2_k = sum_i d_ki |P_ki (y_ki - s_k)|^2 / sigma_d^2`` over the frame's detected rays
    (``d_ki`` the robust weights, or 1 with ``weighted=False``) and ``dof_k = 2 n_k - 6``
    (``n_k`` the rays used; ``2 n_k`` with fewer than three, at least 1), as
    :func:`residual_noise_mm` counts them: about 1 on a frame the model fits as well as the
    arc's noise level says, far above where an end is grossly wrong.
    """
    if not (np.isfinite(noise_mm) and noise_mm > 0):
        raise InputError(f"noise_mm must be positive, got {noise_mm!r}")
    used = problem.mask & (problem.data_weights > 0)
    perp = ray_residuals_mm(problem, result.points_mm)
    weights = problem.data_weights if weighted else np.ones_like(problem.data_weights)
    chi2 = np.sum(np.where(used, weights * np.sum(perp * perp, axis=-1), 0.0), axis=1) / float(noise_mm) ** 2
    n_used = used.sum(axis=1)
    dof = np.maximum(np.where(n_used >= 3, 2 * n_used - 6, 2 * n_used), 1)
    return np.asarray(chi2 / dof)


def residual_noise_mm(problem: Problem, result: Result) -> float:
    """``sigma_d`` from a solution's weighted data residual per direction, minus 6 parameters per frame."""
    data = objective_terms(problem, result.points_mm, result.rotations, result.translations_mm)["data"]
    used = problem.mask & (problem.data_weights > 0)
    dof = 2.0 * float(used.sum()) - 6.0 * float(np.sum(used.sum(axis=1) >= 3))
    return float(np.sqrt(max(data, 0.0) / max(dof, 1.0)))


def fit_model(
    problem: Problem,
    name: str = DEFAULT_MODEL,
    *,
    solver: str | Callable[..., Result] | None = None,
    settings: StatisticalSettings | None = None,
    weights: dict[str, float] | None = None,
    **solver_options: Any,
) -> ModelFit:
    """Fit a named model (:data:`MODEL_NAMES`) to a problem's rays.

    Parameters
    ----------
    problem : Problem
        Rays, times and (for the paper's models, when they are not named by ``name``'s
        reading) weights.
    name : str
        The model.
    solver : str or callable, optional
        Registered solver name or function for the final problem (the paper's models:
        the alternation by default; the statistical model: the fast solver).
    settings : StatisticalSettings, optional
        For ``statistical``.
    weights : dict, optional
        For the paper's models: ``temporal_weight`` and ``rigid_weight`` to set (default:
        the reading's; ``{}`` keeps the problem's own weights).
    **solver_options
        Passed to the solver.
    """
    from .solvers import get_solver

    if name not in MODEL_NAMES:
        raise InputError(f"unknown model {name!r}; choose one of {', '.join(MODEL_NAMES)}")
    solve = get_solver(solver) if isinstance(solver, str) else solver
    if name == "statistical":
        return fit_statistical(problem, solver=solve, settings=settings, **solver_options)
    if name.startswith("real-data"):
        from .variants import solve_real_data

        result = solve_real_data(problem, six_dof=name.endswith("6dof"))
        return ModelFit(name, problem, result, residual_noise_mm(problem, result), None, {"model": name})
    final = problem.with_options(**(WEIGHT_READINGS[name] if weights is None else weights))
    result = (solve or get_solver("alternation"))(final, **solver_options)
    return _fit_with_sd(name, final, result)


def _fit_with_sd(name: str, final: Problem, result: Result) -> ModelFit:
    from .uncertainty import pose_standard_deviations

    noise = residual_noise_mm(final, result)
    sd = pose_standard_deviations(final, result, noise) if noise > 0 else None
    return ModelFit(name, final, result, noise, sd, {"model": name, "noise_mm": noise})
