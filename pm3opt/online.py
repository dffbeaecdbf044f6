"""Online (causal) estimation: one projection at a time, the pose of the present.

The retrospective solvers see the whole arc; gating or MLC tracking needs the pose of
the frame just acquired from the frames up to it. :class:`OnlineEstimator` holds the
state of the arc so far and takes one projection's detections at a time
(:meth:`~OnlineEstimator.update`, or :meth:`~OnlineEstimator.update_pixels` with the
imager geometry), returning the current pose with its uncertainty (:class:`OnlinePose`).

Model
-----
The state of frame k is its pose ``theta_k``: the translation ``T_k`` (mm) and, with
``six_dof``, the rotation vector ``omega_k`` (rad, ``R_k = exp([omega_k]_x)``). Over a
window of the last ``lag_frames`` frames the estimator minimises, in the data term's units
(mm^2, as the paper's F),

    sum_j sum_i w_ji |P_ji (R_j x_i + T_j - s_j)|^2                  data (rays of frame j)
  + sum_j v_j (theta_j - mu)^T Lambda (theta_j - mu)                 stationary pose model
  + sum_j (theta_{j+1} - theta_j)^T K_j (theta_{j+1} - theta_j)      random walk
  + (theta_first - theta_prev)^T B (theta_first - theta_prev)        frames before the window

with ``v_j = 1 / (1 + m_j^2 / robust_model^2)`` (``m_j`` the pose's Mahalanobis distance
to the model at the window's estimate; 1 with ``robust_model = None``: a sudden excursion
off the learnt motion is then not pulled back along its untold depth) and
the pose model of :class:`RunningGaussianModel`: ``theta ~ N(mu, Sigma)`` learnt from
the arc by incremental expectation-maximisation (as KIM learns a 3D Gaussian of the
target position; a model on the pose, not per point, so it does not invent rotation),
``Lambda = sigma^2 (Sigma + Cov(mu))^-1`` with ``sigma`` the detection noise learnt with it
and ``Cov(mu)`` the uncertainty of the learnt mean (large along the depth until the gantry
has turned), and a
random walk whose variance per second is ``Sigma / motion_time_s`` per component
(``K_j = sigma^2 motion_time_s / (dt_j Sigma_aa)``). ``B`` carries the frame that left the
window last (its estimate and covariance, plus one random-walk step). The normal equations
are block tridiagonal with d x d blocks (d = 3 or 6) and coupling ``-K_j`` exactly d places
off the diagonal: one banded Cholesky per solve. The rotation enters through
Gauss-Newton steps (linearised ``R x`` about the current estimate); the translation-only
form is linear and exact in one step. Detections are weighted by a Cauchy loss of their
robust distance (``w = 1 / (1 + (r / c)^2)``, ``c = robust_threshold * max(sigma,
min_scale_mm)``), re-evaluated for the whole window at each update. With ``robust_frame``
(the default) ``r`` is the smaller of the distance to the ray at the window's estimate and
the disagreement with the other markers of the frame: a spike disagrees with both, a
motion of the whole target with neither, so a fast excursion is never taken for spikes.

Cost of an update: the window solve is O(lag_frames); the model refreshes the E-step of
the window frames and of ``em_refresh_frames`` frames of its sliding model window (of
``model_window_frames``) in turn, and keeps running sums, so an update costs the same at
frame 100 as at frame 5000.

Warm-up: the model starts from ``N(0, initial_std_mm^2 I)`` about the planned position;
the uncertainty of the learnt mean keeps the stationary term weak where the arc has not
yet told the depth. An optional rule (off by default, ``warmup_deg = warmup_frames = 0``):
until the arc spans ``warmup_deg`` of kV source angle and ``warmup_frames`` frames, the
random walk of the translation takes the si spread for all three axes.

Depth from one frame: one projection tells the depth only through the perspective of the
marker layout, which a layout mismatch of a few tenths of a millimetre biases by
millimetres; ``perspective_depth`` can keep only a fraction of that information.

Layout mismatch (``layout_std_mm``): the rays are fitted with the plan's layout plus
per-point offsets ``delta_i`` (mean zero, prior ``N(0, layout_std_mm^2)`` per coordinate),
learnt from the rays of the model window given the poses (running sums, O(lag_frames) per
update). A frame adds to them with the weight ``(1 - q)^layout_gate_power``, ``q`` the
share of the prior left in the uncertainty of the learnt mean (1 while the arc has told
nothing about the depth): a frame whose depth is not told yet would teach the layout the
error of its depth. The output points are the poses applied to the plan's layout (the
target is defined in the plan); the learnt offsets are in ``layout_offset_mm`` and the
summary.

The defaults of :class:`OnlineSettings` were chosen on simulated KIM-like arcs
(``benchmarks/online_study.py --grid``), not on the KIM cases.

Each frame's pose as known at its own time is the causal estimate; it is refined while it
stays in the window (fixed-lag smoothing, :meth:`OnlineEstimator.lagged`), and
:meth:`OnlineEstimator.smoothed` solves the whole arc once with the final model (a
retrospective smoother of the same model).

The model is pluggable: any object with the methods of :class:`MotionModel` can replace the
running Gaussian.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_solve_banded

from .errors import InputError
from .geometry import Geometry, kv_source_angle_deg
from .model import factor_banded
from .problem import check_reference_points
from .so3 import exp as so3_exp
from .so3 import hat

__all__ = [
    "FrameStats",
    "MotionModel",
    "OnlineEstimator",
    "OnlinePose",
    "OnlineSettings",
    "RunningGaussianModel",
    "feed_problem_frame",
    "replay_problem",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


# ---------------------------------------------------------------------------- settings
def _check_number(settings: object, name: str, valid: Any, what: str) -> None:
    """Raise InputError unless the field ``name`` is a finite number for which ``valid`` holds."""
    value = getattr(settings, name)
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not (np.isfinite(number) and valid(number)):
        raise InputError(f"{name} must be {what}, got {value!r}")


@dataclass(frozen=True)
class OnlineSettings:
    """Settings of the causal estimator (see the module notes for the model).

    Attributes
    ----------
    six_dof : bool
        Estimate the rotation (6 parameters per frame) or only the translation (R = I).
    lag_frames : int
        Frames in the fixed-lag window (>= 1; 1: a filter without refinement).
    model_window_frames : int
        Frames the pose model learns from (the most recent ones).
    em_refresh_frames : int
        Model-window frames whose E-step is recomputed per update, in turn.
    motion_time_s : float
        Random walk: the variance of the pose model is reached in this time.
    warmup_frames, warmup_deg : int, float
        Warm-up: until the arc has this many frames and spans this much kV source angle, the
        random walk of the translation takes the si spread (observed in every frame) for all
        three axes, and without ``mean_uncertainty`` the stationary term is the broad
        initial model instead of the learnt one.
    initial_std_mm, initial_rotation_std_deg : float
        The initial model about the planned position (zero pose); also the prior of the
        learnt mean.
    initial_noise_mm : float
        Detection noise assumed before it is learnt.
    robust_threshold : float or None
        Cauchy loss constant in units of the noise; None: plain least squares.
    robust_frame : bool
        A detection's robust distance is the smaller of its distance to the ray at the
        window's estimate and its disagreement with the best-agreeing other marker of its
        frame (:func:`_pair_distances`): a spike is a point that disagrees with the track
        *and* with the other markers, while a motion of the whole target moves all of
        them, so it is never weighted down, however fast or far it goes. False: the
        distance to the ray only.
    min_scale_mm : float
        Floor of the robust scale.
    robust_step : float or None
        Cauchy loss constant of the random walk, in units of its learnt spread: the link
        between frames j and j+1 is weighted by ``1 / (1 + m_j^2 / robust_step^2)``, ``m_j``
        the step's Mahalanobis length at the window's estimate. A sudden move larger than the
        arc's motion so far (a cough, a push) then loosens the link in every direction, so the
        frame's own depth information is not overruled by the depth of the frames before the
        move. None: the plain Gaussian random walk.
    robust_model : float or None
        Cauchy loss constant of the stationary term, in Mahalanobis units of the learnt model
        ``N(mu, Sigma + Cov(mu))``: frame k's stationary term is weighted by
        ``1 / (1 + m_k^2 / robust_model^2)``, ``m_k`` its pose's Mahalanobis distance at the
        window's estimate. A pose far outside what the arc has shown so far (an excursion in
        a direction the target had not moved in) is then not pulled back along its untold
        depth by the model of the past. None: the plain Gaussian term.
    gauss_newton_iterations : int
        Most linearisations per window solve with ``six_dof``.
    gauss_newton_tol : float
        A window solve stops linearising once the linearisation error of the last step
        (``|d omega|^2 |x| / 2``) is at most this, mm.
    min_std_mm, min_rotation_std_deg : float
        Floors on the model's standard deviations.
    perspective_depth, model_perspective_depth : float
        Fraction (0 to 1) of each frame's own information on its depth (from the perspective
        of the marker layout, biased by a layout mismatch) kept in the window solve and in
        the model's learning; the rest is marginalised out.
    layout_std_mm : float
        Learn the marker layout's mismatch to the plan as the arc goes: a per-point offset
        ``delta_i`` (mean zero over the points, prior ``N(0, layout_std_mm^2)`` per
        coordinate) with ``y_ki = R_k (x_i + delta_i) + T_k``, estimated from the rays of
        the model window given the poses (running sums). 0: off (the plan's layout).
    layout_gate_power : float
        A frame adds to the layout's sums with the weight ``(1 - q)^power``, ``q`` the
        largest eigenvalue of ``Cov(mu) / initial_std_mm^2`` (1 while the arc has told
        nothing about the depth, towards 0 once it has).
    borrow_spread : bool
        Directions of the translation that the arc has not told yet (those where the
        learnt mean is still as uncertain as its prior, typically the depth of the first
        seconds) take the spread of the directions it has told, instead of keeping the
        initial one: a static target's depth is then tied from frame to frame by a tight
        random walk and triangulated as soon as the gantry turns.
    initial_motion_std_mm : float or None
        Initial spread of the motion (the starting ``Sigma``), if not ``initial_std_mm``
        (which then stays the prior of the learnt mean, the placement offset).
    mean_uncertainty : bool
        The stationary term is ``N(mu, Sigma + Cov(mu))`` with the uncertainty of the learnt
        mean (from its Fisher information), and ``mu`` maximises the marginal likelihood
        given ``Sigma`` (ECME); without it, ``N(mu, Sigma)`` after the warm-up and the plain
        EM mean.
    """

    six_dof: bool = False
    lag_frames: int = 20
    model_window_frames: int = 2000
    em_refresh_frames: int = 100
    motion_time_s: float = 0.25
    warmup_frames: int = 0
    warmup_deg: float = 0.0
    initial_std_mm: float = 3.0
    initial_rotation_std_deg: float = 5.0
    initial_noise_mm: float = 1.0
    robust_threshold: float | None = 5.0
    robust_frame: bool = False
    min_scale_mm: float = 0.1
    robust_model: float | None = 0.5
    robust_step: float | None = None
    gauss_newton_iterations: int = 2
    gauss_newton_tol: float = 1e-3
    min_std_mm: float = 0.3
    min_rotation_std_deg: float = 0.01
    perspective_depth: float = 1.0
    mean_uncertainty: bool = True
    model_perspective_depth: float = 1.0
    borrow_spread: bool = False
    layout_std_mm: float = 0.2
    layout_gate_power: float = 4.0
    initial_motion_std_mm: float | None = None

    def __post_init__(self) -> None:
        for name in ("lag_frames", "model_window_frames", "em_refresh_frames", "gauss_newton_iterations"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        positive = ("motion_time_s", "gauss_newton_tol", "initial_std_mm", "initial_rotation_std_deg",
                    "initial_noise_mm", "min_scale_mm", "min_std_mm", "min_rotation_std_deg")  # fmt: skip
        for name in positive:
            _check_number(self, name, lambda v: v > 0, "positive")
        for name in ("robust_threshold", "initial_motion_std_mm", "robust_model", "robust_step"):
            if getattr(self, name) is not None:
                _check_number(self, name, lambda v: v > 0, "positive or None")
        for name in ("warmup_frames", "warmup_deg", "layout_std_mm"):
            _check_number(self, name, lambda v: v >= 0, ">= 0")
        for name in ("perspective_depth", "model_perspective_depth"):
            _check_number(self, name, lambda v: 0.0 <= v <= 1.0, "in [0, 1]")

    @property
    def dof(self) -> int:
        """Parameters per frame: 6 with ``six_dof``, else 3."""
        return 6 if self.six_dof else 3

    def model_floor(self) -> FloatArray:
        """Floor of the model's standard deviation per state component, shape (d,)."""
        rot = np.radians(self.min_rotation_std_deg)
        return np.array([self.min_std_mm] * 3 + [rot] * (self.dof - 3))

    def initial_std(self) -> FloatArray:
        """Standard deviation of the warm-up model per state component, shape (d,)."""
        rot = np.radians(self.initial_rotation_std_deg)
        return np.array([self.initial_std_mm] * 3 + [rot] * (self.dof - 3))

    def initial_motion_std(self) -> FloatArray:
        """Standard deviation of the starting motion model ``Sigma`` per state component, shape (d,)."""
        std = self.initial_std()
        if self.initial_motion_std_mm is not None:
            std[:3] = self.initial_motion_std_mm
        return std


# ---------------------------------------------------------------------------- the pose model
@dataclass(frozen=True)
class FrameStats:
    """Each frame's data term as a quadratic in its pose, over the arc so far.

    ``cost_k(theta) = theta^T H_k theta - 2 h_k^T theta + c_k`` (mm^2), exact for the
    translation-only form, linearised about the frame's current estimate with rotation.

    Attributes
    ----------
    hessian : ndarray, shape (K, d, d)
    information : ndarray, shape (K, d)
    constant : ndarray, shape (K,)
    detections : ndarray, shape (K,)
        Detections with a positive weight per frame (0: the frame has no data).
    phi_deg : ndarray, shape (K,)
        kV source angle, unwrapped along the arc.
    """

    hessian: FloatArray
    information: FloatArray
    constant: FloatArray
    detections: FloatArray
    phi_deg: FloatArray


class MotionModel(Protocol):
    """What the estimator needs of a pose model (a small interface, so that models can be swapped)."""

    @property
    def noise_mm(self) -> float:
        """Standard deviation of a detection's ray distance per direction, mm."""
        ...

    @property
    def warm(self) -> bool:
        """Whether the learnt model is in use (warm-up over)."""
        ...

    def stationary(self) -> tuple[FloatArray, FloatArray]:
        """``(mu (d,), Lambda (d, d))`` of the per-frame pose term, in the data term's units."""
        ...

    def step_precision(self, dt_s: FloatArray) -> FloatArray:
        """Random-walk weights ``K_j`` (diagonal), shape (len(dt_s), d), data units."""
        ...

    def learn(self, stats: FrameStats, changed: IntArray) -> None:
        """Take the data of the arc so far; ``changed`` lists the frames whose data changed."""
        ...


class RunningGaussianModel:
    """``theta ~ N(mu, Sigma)`` with detection noise ``sigma``, by incremental EM over a sliding window.

    E-step of frame k (as :func:`pm3opt.variants.estimate_motion_prior`, on the pose):
    ``A_k = H_k / sigma^2 + Sigma^-1``, ``m_k = A_k^-1 (h_k / sigma^2 + Sigma^-1 mu)``;
    sufficient statistics ``m_k``, ``A_k^-1 + m_k m_k^T`` and the expected data cost
    ``m_k^T H_k m_k - 2 h_k^T m_k + c_k + tr(H_k A_k^-1)``, kept per frame and summed over
    the window. Each :meth:`learn` recomputes the E-step of the changed frames and of
    ``em_refresh_frames`` others in turn (incremental EM, Neal and Hinton 1998), drops the
    frames that left the window, and takes the M-step ``mu = mean m``, ``Sigma = mean
    (A^-1 + m m^T) - mu mu^T`` (eigenvalues floored), ``sigma^2`` = expected cost per
    direction (two per detection). Cost per call: O(changed + em_refresh_frames).
    """

    def __init__(self, settings: OnlineSettings) -> None:
        self.settings = settings
        d = settings.dof
        self.dof = d
        self.mean = np.zeros(d)
        self.covariance = np.diag(settings.initial_motion_std() ** 2)
        self._noise2 = settings.initial_noise_mm**2
        self._stats: dict[str, FloatArray] = {
            "s1": np.zeros((0, d)), "s2": np.zeros((0, d, d)), "cost": np.zeros(0), "directions": np.zeros(0),
            "fisher": np.zeros((0, d, d)), "vector": np.zeros((0, d)),
        }  # fmt: skip
        self._total = {key: np.zeros(value.shape[1:]) for key, value in self._stats.items()}
        self._in_window = np.zeros(0, dtype=bool)
        self._start = 0  # first frame of the model window
        self._cursor = 0
        self._frames = 0
        self._span_deg = 0.0
        self._phi_range = (np.inf, -np.inf)  # running min and max of the kV source angle
        self._count = 0  # frames in the running sums
        self._stationary: tuple[FloatArray, FloatArray] | None = None
        self._mean_cov: FloatArray | None = None

    @property
    def noise_mm(self) -> float:
        return float(np.sqrt(self._noise2))

    @property
    def warm(self) -> bool:
        s = self.settings
        return self._frames >= s.warmup_frames and self._span_deg >= s.warmup_deg

    def mean_covariance(self) -> FloatArray:
        """``Cov(mu)``: the uncertainty of the learnt mean (prior and Fisher information), shape (d, d)."""
        if self._mean_cov is None:  # computed once per learn
            information = np.diag(self.settings.initial_std() ** -2.0) + self._total["fisher"]
            self._mean_cov = np.asarray(np.linalg.inv(information))
        return self._mean_cov

    def stationary(self) -> tuple[FloatArray, FloatArray]:
        if self._stationary is None:  # computed once per learn (the window is solved twice per update)
            self._stationary = self._stationary_term()
        return self._stationary

    def _stationary_term(self) -> tuple[FloatArray, FloatArray]:
        initial = self.settings.initial_std() ** 2
        if self.settings.mean_uncertainty:  # N(mu, Sigma + Cov(mu)), Cov(mu) from the Fisher information
            cov_mean = self.mean_covariance()
            return self.mean, np.asarray(self._noise2 * np.linalg.inv(self.covariance + cov_mean), dtype=np.float64)
        if not self.warm:
            return np.zeros(self.dof), np.diag(self._noise2 / initial)
        return self.mean, np.asarray(self._noise2 * np.linalg.inv(self.covariance), dtype=np.float64)

    def step_precision(self, dt_s: FloatArray) -> FloatArray:
        variance = np.diagonal(self.covariance).copy()
        if not self.warm:  # the depth is not learnt yet: the si spread (observed in every frame) for the translation
            variance[:3] = variance[2]
        rate = variance / self.settings.motion_time_s  # variance per second
        return np.asarray(self._noise2 / (np.asarray(dt_s)[:, None] * rate[None, :]), dtype=np.float64)

    def _grow(self, count: int) -> None:
        have = self._in_window.shape[0]
        if count <= have:
            return
        size = max(count, 2 * have, 64)
        for key, value in self._stats.items():
            grown = np.zeros((size, *value.shape[1:]))
            grown[:have] = value
            self._stats[key] = grown
        self._in_window = np.concatenate([self._in_window, np.zeros(size - have, dtype=bool)])

    def _e_step(self, stats: FrameStats, index: IntArray) -> dict[str, FloatArray]:
        prior_precision = np.linalg.inv(self.covariance)
        h_mat = stats.hessian[index]
        a_inv = np.linalg.inv(h_mat / self._noise2 + prior_precision)
        rhs = stats.information[index] / self._noise2 + prior_precision @ self.mean
        m = np.einsum("kab,kb->ka", a_inv, rhs)
        cost = np.einsum("ka,kab,kb->k", m, h_mat, m) - 2.0 * np.einsum("ka,ka->k", stats.information[index], m)
        cost += stats.constant[index] + np.einsum("kab,kba->k", h_mat, a_inv)
        # The frame's marginal likelihood of mu: information J = P - P A^-1 P (= (Sigma + (H / sigma^2)^-1)^-1)
        # and vector j = P A^-1 h / sigma^2, with P = Sigma^-1.
        fisher = prior_precision - prior_precision @ a_inv @ prior_precision
        vector = np.einsum("ab,kbc,kc->ka", prior_precision, a_inv, stats.information[index] / self._noise2)
        return {"s1": m, "s2": a_inv + m[:, :, None] * m[:, None, :], "cost": cost,
                "directions": 2.0 * stats.detections[index], "fisher": 0.5 * (fisher + fisher.transpose(0, 2, 1)),
                "vector": vector}  # fmt: skip

    def _set(self, index: IntArray, values: dict[str, FloatArray] | None) -> None:
        """Replace the statistics of frames ``index`` (None: remove them from the sums)."""
        old = self._in_window[index]
        self._count += (0 if values is None else index.size) - int(np.sum(old))
        for key, table in self._stats.items():
            self._total[key] = self._total[key] - table[index][old].sum(axis=0)
            if values is None:
                table[index] = 0.0
            else:
                table[index] = values[key]
                self._total[key] = self._total[key] + values[key].sum(axis=0)
        self._in_window[index] = values is not None

    def learn(self, stats: FrameStats, changed: IntArray) -> None:
        self._stationary = self._mean_cov = None
        count = stats.constant.shape[0]
        self._grow(count)
        new = stats.phi_deg[self._frames : count]  # the frames not seen before (one per update)
        if new.size:
            self._phi_range = (min(self._phi_range[0], float(new.min())), max(self._phi_range[1], float(new.max())))
            self._span_deg = self._phi_range[1] - self._phi_range[0]
        self._frames = count
        start = max(0, count - self.settings.model_window_frames)
        if start > self._start:
            self._set(np.arange(self._start, start), None)
            self._start = start
        width = count - start
        refresh = min(self.settings.em_refresh_frames, width)
        cyclic = start + (self._cursor + np.arange(refresh)) % width
        self._cursor = (self._cursor + refresh) % max(width, 1)
        index = np.unique(np.concatenate([np.asarray(changed, dtype=np.int64), cyclic]))
        index = index[(index >= start) & (stats.detections[index] > 0)]
        if index.size:
            self._set(index, self._e_step(stats, index))
        self._m_step()

    def _m_step(self) -> None:
        n = self._count
        if n == 0:
            return
        m_mean = self._total["s1"] / n
        if self.settings.mean_uncertainty:  # mu maximising the marginal likelihood given Sigma (ECME)
            information = np.diag(1.0 / self.settings.initial_std() ** 2) + self._total["fisher"]
            mean = np.linalg.solve(information, self._total["vector"])
        else:  # the EM step
            mean = m_mean
        cov = self._total["s2"] / n - np.outer(mean, m_mean) - np.outer(m_mean, mean) + np.outer(mean, mean)
        floor = self.settings.model_floor()  # in units where every component's floor is 1 (mm and rad differ)
        w, v = np.linalg.eigh(0.5 * (cov + cov.T) / np.outer(floor, floor))
        cov = np.outer(floor, floor) * ((v * np.maximum(w, 1.0)) @ v.T)
        if self.settings.borrow_spread:
            cov = _borrow_spread(cov, self.mean_covariance(), self.settings.initial_std_mm**2)
        self.covariance = cov
        self.mean = np.asarray(mean, dtype=np.float64)
        if self._total["directions"] > 0:
            self._noise2 = max(float(self._total["cost"] / self._total["directions"]), 1e-12)


def _borrow_spread(covariance: FloatArray, mean_covariance: FloatArray, prior_var: float) -> FloatArray:
    """The translation block of ``Sigma`` with its untold directions given the spread of the told ones.

    ``Q = Cov(mu)_T / s0^2`` (eigenvalues in [0, 1]: 1 where the arc has told nothing about
    the mean, 0 where it has pinned it) splits the translation block ``S`` into
    ``(I - Q)^(1/2) S (I - Q)^(1/2) + v Q``, with ``v = tr((I - Q) S) / tr(I - Q)`` the mean
    spread of the told directions. Positive definite; ``S`` itself once every direction
    has been told. ``prior_var`` is ``s0^2``, the prior variance of the mean per axis.
    """
    w, v = np.linalg.eigh(mean_covariance[:3, :3])
    q = np.clip(w / max(prior_var, 1e-300), 0.0, 1.0)
    root_q = (v * np.sqrt(q)) @ v.T
    root_told = (v * np.sqrt(1.0 - q)) @ v.T
    told = float(np.sum(1.0 - q))
    if told < 1e-9:
        return covariance
    block = covariance[:3, :3]
    spread = float(np.trace(root_told @ block @ root_told)) / told
    out = covariance.copy()
    out[:3, :3] = root_told @ block @ root_told + spread * (root_q @ root_q)
    out[:3, 3:] = root_told @ covariance[:3, 3:]
    out[3:, :3] = out[:3, 3:].T
    return out


# ---------------------------------------------------------------------------- rotations
def _left_jacobian(rotvec: FloatArray) -> FloatArray:
    """``J_l(omega)``: ``exp([omega + d]_x) ~ exp([J_l d]_x) exp([omega]_x)``, shape (..., 3, 3)."""
    theta = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    k = hat(rotvec)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5, (1.0 - np.cos(t)) / t**2)
    b = np.where(small, 1.0 / 6.0, (t - np.sin(t)) / t**3)
    return np.asarray(np.eye(3) + a * k + b * (k @ k), dtype=np.float64)


# ---------------------------------------------------------------------------- the window solve
def block_tridiagonal_banded(diagonal_blocks: FloatArray, coupling: FloatArray) -> FloatArray:
    """Upper banded storage (bandwidth d) of a block-tridiagonal matrix with diagonal coupling.

    Parameters
    ----------
    diagonal_blocks : ndarray, shape (L, d, d)
        Symmetric diagonal blocks.
    coupling : ndarray, shape (L - 1, d)
        ``c`` in the off-diagonal blocks ``-diag(c_j)`` between frames j and j+1.

    Returns
    -------
    ab : ndarray, shape (d + 1, L d)
        ``ab[d + r - c, c] = A[r, c]`` for ``r <= c``, for :func:`scipy.linalg.cholesky_banded`.
        With d = 3 this is :func:`pm3opt.ystep.banded_block_tridiagonal` of one system.
    """
    n_frames, d = diagonal_blocks.shape[:2]
    ab = np.zeros((d + 1, n_frames, d))
    for offset in range(d):
        rows = np.arange(d - offset)
        ab[d - offset, :, rows + offset] = diagonal_blocks[:, rows, rows + offset].T
    ab[0, 1:, :] = -coupling
    return ab.reshape(d + 1, -1)


def _without_depth(
    hessian: FloatArray, gradient: FloatArray, cost: FloatArray, sources: FloatArray, fraction: float = 1.0
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The frame's data cost without ``fraction`` of its information on the depth (translation along its central ray).

    ``fraction = 1``: the cost minimised over the depth, by the
    Schur complement on the coordinate ``a = (u, 0)``, ``u = s_k / |s_k|``:
    ``H' = H - H a a^T H / (a^T H a)``, ``g' = g - H a (a^T g) / (a^T H a)``,
    ``e' = e - (a^T g)^2 / (a^T H a)``; a frame without detections is left as it is.
    """
    d = hessian.shape[1]
    a = np.zeros((sources.shape[0], d))
    a[:, :3] = sources / np.linalg.norm(sources, axis=1, keepdims=True)
    ha = np.einsum("kde,ke->kd", hessian, a)
    aha = np.einsum("kd,kd->k", a, ha)
    ag = np.einsum("kd,kd->k", a, gradient)
    inv = fraction * np.where(aha > 1e-12, 1.0 / np.where(aha > 1e-12, aha, 1.0), 0.0)
    hessian = hessian - inv[:, None, None] * ha[:, :, None] * ha[:, None, :]
    return hessian, gradient - (inv * ag)[:, None] * ha, cost - inv * ag**2


def _frame_quadratics(
    theta: FloatArray,
    sources: FloatArray,
    directions: FloatArray,
    weights: FloatArray,
    reference: FloatArray,
    perspective_depth: float = 1.0,
    rot: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(H, h, c)`` of each frame's data cost about ``theta`` (L, d): shapes (L, d, d), (L, d), (L,).

    ``rot``: ``exp(omega)`` of ``theta`` if known (L, 3, 3).

    Without ``perspective_depth``, each frame's own information on its depth (from the
    perspective of the marker layout) is taken out (:func:`_without_depth`).
    """
    d = theta.shape[1]
    projector = np.eye(3) - directions[..., :, None] * directions[..., None, :]  # (L, n, 3, 3)
    projector = weights[..., None, None] * projector
    if d == 3:  # y = x + T: the Jacobian is the identity
        residual = reference[None] + theta[:, None, :] - sources[:, None, :]  # (L, n, 3)
        p_residual = (projector @ residual[..., None])[..., 0]
        hessian = projector.sum(axis=1)
        gradient = p_residual.sum(axis=1)
        cost = np.sum(residual * p_residual, axis=(1, 2))
    else:
        rot = so3_exp(theta[:, 3:]) if rot is None else rot
        rx = np.einsum("kab,ib->kia", rot, reference)  # R_k x_i
        rot_jac = -hat(rx) @ _left_jacobian(theta[:, 3:])[:, None]  # d(R x)/d omega
        jac = np.concatenate([np.broadcast_to(np.eye(3), rot_jac.shape), rot_jac], axis=-1)
        residual = rx + theta[:, None, :3] - sources[:, None, :]  # (L, n, 3)
        pj = projector @ jac  # (L, n, 3, d)
        hessian = np.einsum("kiad,kiae->kde", jac, pj)
        gradient = np.einsum("kiad,kia->kd", pj, residual)
        cost = np.einsum("kia,kiab,kib->k", residual, projector, residual)
    if perspective_depth < 1.0:
        hessian, gradient, cost = _without_depth(hessian, gradient, cost, sources, 1.0 - perspective_depth)
    h_theta = (hessian @ theta[..., None])[..., 0]
    information = h_theta - gradient
    constant = cost + np.sum(theta * (h_theta - 2.0 * gradient), axis=1)
    return hessian, information, constant


def _layout_terms(
    theta: FloatArray, sources: FloatArray, directions: FloatArray, weights: FloatArray, reference: FloatArray,
    rot: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """Per frame and point, ``A_ki`` (L, n, 3, 3) and ``b_ki`` (L, n, 3) of the layout offsets (``_learn_layout``).

    With ``W = w (I - e e^T)`` and ``f = R^T e``: ``A = R^T W R = w (I - f f^T)`` and
    ``b = -R^T W r = -w (R^T r - f (e . r))``.
    """
    if theta.shape[1] == 3:
        residual = reference[None] + theta[:, None, :] - sources[:, None, :]
        local, along = residual, directions
    else:
        rot = so3_exp(theta[:, 3:]) if rot is None else rot
        residual = np.einsum("kab,ib->kia", rot, reference) + theta[:, None, :3] - sources[:, None, :]
        local = np.einsum("kba,kib->kia", rot, residual)  # R^T r
        along = np.einsum("kba,kib->kia", rot, directions)  # f = R^T e
    w = weights[..., None]
    a = w[..., None] * (np.eye(3) - along[..., :, None] * along[..., None, :])
    b = -w * (local - along * np.einsum("kia,kia->ki", directions, residual)[..., None])
    return a, b


def _pair_distances(perp: FloatArray, directions: FloatArray, sources: FloatArray, detected: FloatArray) -> FloatArray:
    """Per detection, its disagreement (mm) with the best-agreeing other detection of its frame, shape (L, n).

    ``perp`` (L, n, 3) are the residuals of the fitted points to their rays (``P_i r_i``).
    For each pair ``(i, j)`` of a frame's detections, the shift ``delta = B z`` across the
    central ray (``B`` (3, 2) spans the plane perpendicular to ``s``; the depth is kept,
    a pair cannot tell it) that best moves both fitted points onto their rays leaves
    ``min_z sum_{m in (i, j)} |perp_m + P_m B z|^2``; its root is the pair's disagreement,
    which a shift common to both points across the beam does not change (one along the beam
    does, through the perspective: about the shift times the points' separation over the
    source distance). A detection's distance is the
    smallest over its pairs; infinite without another detection in its frame.
    """
    n_frames, n = perp.shape[:2]
    out = np.full((n_frames, n), np.inf)
    if n < 2:
        return out
    u = sources / np.linalg.norm(sources, axis=1, keepdims=True)
    helper = np.where(np.abs(u[:, 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    a = np.cross(u, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    basis = np.stack([a, np.cross(u, a)], axis=-1)  # (L, 3, 2)
    pb = basis[:, None] - directions[..., :, None] * np.einsum("kia,kab->kib", directions, basis)[..., None, :]
    gram = np.einsum("kiab,kiac->kibc", pb, pb)  # M_i^T M_i, (L, n, 2, 2)
    lin = np.einsum("kiab,kia->kib", pb, perp)  # M_i^T perp_i
    sq = np.einsum("kia,kia->ki", perp, perp)
    first, second = np.triu_indices(n, 1)
    g = gram[:, first] + gram[:, second] + 1e-12 * np.eye(2)
    v = lin[:, first] + lin[:, second]
    cost = sq[:, first] + sq[:, second] - np.einsum("kpa,kpa->kp", v, np.linalg.solve(g, v[..., None])[..., 0])
    both = (detected[:, first] > 0) & (detected[:, second] > 0)
    cost = np.where(both, np.sqrt(np.maximum(cost, 0.0)), np.inf)
    for p, (i, j) in enumerate(zip(first, second)):
        out[:, i] = np.minimum(out[:, i], cost[:, p])
        out[:, j] = np.minimum(out[:, j], cost[:, p])
    return out


def _solve_window(
    hessian: FloatArray,
    information: FloatArray,
    prior: tuple[FloatArray, FloatArray],
    step: FloatArray,
    boundary: tuple[FloatArray, FloatArray] | None,
    prior_weight: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Minimiser of the window objective and the covariances of its first and last frames.

    ``prior_weight`` (L,): per-frame weights of the stationary term (default 1); ``step`` (L - 1, d)
    the random walk's precisions, link weights included. Returns ``theta (L, d)`` and the
    covariance blocks (data units) of the first and last frames, each (d, d).
    """
    n_frames, d = information.shape
    mean, precision = prior
    scale = np.ones(n_frames) if prior_weight is None else prior_weight
    blocks = hessian + scale[:, None, None] * precision[None]
    rhs = information + scale[:, None] * (precision @ mean)[None]
    degree = np.zeros((n_frames, d))
    degree[:-1] += step
    degree[1:] += step
    if boundary is not None:
        previous, weight = boundary
        blocks = blocks.copy()
        blocks[0] += weight
        rhs = rhs.copy()
        rhs[0] += weight @ previous
    blocks = blocks + degree[:, :, None] * np.eye(d)
    factor = factor_banded(block_tridiagonal_banded(blocks, step), "online window")
    unit = np.zeros((n_frames * d, 2 * d))
    unit[:d, :d] = np.eye(d)
    unit[-d:, d:] = np.eye(d)
    solved = cho_solve_banded((factor, False), np.column_stack([rhs.reshape(-1), unit]), check_finite=False)
    theta = solved[:, 0].reshape(n_frames, d)
    return theta, solved[:d, 1 : 1 + d], solved[-d:, 1 + d :]


# ---------------------------------------------------------------------------- per-frame output
@dataclass(frozen=True)
class OnlinePose:
    """The pose of one frame as the estimator knows it.

    Attributes
    ----------
    frame : int
    time_s, gantry_deg : float
    translation_mm : ndarray, shape (3,)
    rotation : ndarray, shape (3, 3)
        ``R`` (identity in the translation-only form).
    translation_sd_mm : ndarray, shape (3,)
    rotation_sd_deg : ndarray, shape (3,)
        Standard deviations of the rotation-vector components (about lr, ap, si), which
        are those of the contract angles to first order; zeros in the translation-only form.
    points_mm : ndarray, shape (n, 3)
        ``R x_i + T``.
    latency_ms : float
        Time from the detections in to this pose out.
    warm : bool
        Whether the learnt model was in use.
    """

    frame: int
    time_s: float
    gantry_deg: float
    translation_mm: FloatArray
    rotation: FloatArray
    translation_sd_mm: FloatArray
    rotation_sd_deg: FloatArray
    points_mm: FloatArray
    latency_ms: float
    warm: bool


class _Arc:
    """Growable per-frame arrays of the arc so far (amortised O(1) append)."""

    def __init__(self, n_points: int, dof: int) -> None:
        self.count = 0
        shapes: dict[str, tuple[int, ...]] = {
            "time_s": (), "gantry_deg": (), "phi_deg": (), "sources": (3,), "directions": (n_points, 3),
            "weights": (n_points,), "detected": (n_points,), "theta": (dof,), "causal": (dof,),
            "causal_var": (dof,), "lagged_var": (dof,), "hessian": (dof, dof), "information": (dof,),
            "constant": (), "detections": (), "latency_ms": (), "warm": (), "frame": (),
            "causal_points": (n_points, 3), "layout_a": (n_points, 3, 3), "layout_b": (n_points, 3),
            "model_weights": (), "step_weights": (),
        }  # fmt: skip
        self.shapes = shapes
        self.data = {key: np.zeros((16, *shape)) for key, shape in shapes.items()}

    def append(self, **values: Any) -> int:
        if self.count == self.data["time_s"].shape[0]:
            for key, value in self.data.items():
                grown = np.zeros((2 * value.shape[0], *value.shape[1:]))
                grown[: self.count] = value
                self.data[key] = grown
        for key, value in values.items():
            self.data[key][self.count] = value
        self.count += 1
        return self.count - 1

    def __getitem__(self, key: str) -> FloatArray:
        return self.data[key][: self.count]


# ---------------------------------------------------------------------------- the estimator
class OnlineEstimator:
    """Causal pose estimation, one projection at a time.

    Parameters
    ----------
    reference_mm : array_like, shape (n, 3)
        Reference points ``x_i``.
    settings : OnlineSettings, optional
    geometry : Geometry, optional
        Needed by :meth:`update_pixels`.
    model : MotionModel, optional
        The pose model; a :class:`RunningGaussianModel` of the settings by default.

    Examples
    --------
    >>> from pm3opt.simulate import simulate_problem
    >>> problem = simulate_problem("TM", noise_mm=0.2, seed=0).problem
    >>> estimator = OnlineEstimator(problem.reference_mm)
    >>> for k in range(problem.n_frames):
    ...     pose = estimator.update(problem.time_s[k], problem.sources_mm[k], problem.directions[k],
    ...                             problem.mask[k], frame=int(problem.frame[k]))
    >>> pose.frame, estimator.n_frames
    (39, 40)
    """

    def __init__(
        self,
        reference_mm: ArrayLike,
        settings: OnlineSettings | None = None,
        *,
        geometry: Geometry | None = None,
        model: MotionModel | None = None,
    ) -> None:
        self.reference_mm = check_reference_points(reference_mm)
        self.settings = settings or OnlineSettings()
        self.geometry = geometry
        self.model: MotionModel = model or RunningGaussianModel(self.settings)
        self._arc = _Arc(self.reference_mm.shape[0], self.settings.dof)
        self._boundary: tuple[FloatArray, FloatArray] | None = None  # (theta, covariance) of the last frame out
        self._quadratics: tuple[FloatArray, FloatArray, FloatArray] = (np.zeros(0), np.zeros(0), np.zeros(0))
        self._last_phi = np.nan
        n = self.reference_mm.shape[0]
        self._rotation_memo: tuple[FloatArray, FloatArray] | None = None
        self._lever_mm = float(np.max(np.linalg.norm(self.reference_mm, axis=1)))
        self.layout_offset_mm = np.zeros((n, 3))  # learnt mismatch of the layout to the plan (layout_std_mm)
        self._layout_total = (np.zeros((n, 3, 3)), np.zeros((n, 3)))
        self._layout_start = 0

    @property
    def layout_mm(self) -> FloatArray:
        """The marker layout the rays are fitted with: the plan plus the learnt offsets, shape (n, 3).

        The output points are the poses applied to the plan's layout (the target is defined
        in the plan); the learnt layout only keeps the mismatch from biasing the poses.
        """
        return np.asarray(self.reference_mm + self.layout_offset_mm, dtype=np.float64)

    @property
    def n_points(self) -> int:
        return int(self.reference_mm.shape[0])

    @property
    def n_frames(self) -> int:
        """Frames taken so far."""
        return self._arc.count

    # ------------------------------------------------------------------ input
    def update_pixels(
        self,
        time_s: float,
        gantry_deg: float,
        pixels: ArrayLike,
        *,
        kv_source_deg: float = np.nan,
        frame: int | None = None,
        started: float | None = None,
    ) -> OnlinePose:
        """Take one projection's detections in pixels (NaN where a point was not found).

        Parameters
        ----------
        time_s, gantry_deg : float
        pixels : array_like, shape (n, 2)
            ``(col, row)`` per reference point.
        kv_source_deg : float
            Wins over ``gantry_deg + kv_offset_deg`` when finite.
        frame : int, optional
            Frame number (default: the count so far).
        started : float, optional
            ``time.perf_counter()`` at which the latency starts (default: now).
        """
        start = time.perf_counter() if started is None else started
        if self.geometry is None:
            raise InputError("update_pixels needs the imager geometry (OnlineEstimator(..., geometry=...))")
        px = np.asarray(pixels, dtype=float)
        if px.shape != (self.n_points, 2):
            raise InputError(f"Expected pixels of shape ({self.n_points}, 2), got {px.shape}")
        phi = float(
            kv_source_angle_deg(np.array([gantry_deg]), self.geometry.kv_offset_deg, np.array([kv_source_deg]))[0]
        )
        mask = np.all(np.isfinite(px), axis=-1)
        sources, directions = self.geometry.backproject(np.nan_to_num(px), np.full(self.n_points, phi))
        return self.update(
            time_s, sources[0], directions, mask, frame=frame, gantry_deg=gantry_deg, phi_deg=phi, started=start
        )

    def update(
        self,
        time_s: float,
        source_mm: ArrayLike,
        directions: ArrayLike,
        mask: ArrayLike,
        *,
        frame: int | None = None,
        gantry_deg: float = np.nan,
        phi_deg: float | None = None,
        started: float | None = None,
    ) -> OnlinePose:
        """Take one projection's rays and return the current pose.

        Parameters
        ----------
        time_s : float
            Acquisition time, after the previous frame's.
        source_mm : array_like, shape (3,)
        directions : array_like, shape (n, 3)
            Unit ray directions (ignored where not detected).
        mask : array_like of bool, shape (n,)
        frame : int, optional
        gantry_deg, phi_deg : float
            For the output and the warm-up rule (``phi_deg``, the kV source angle, is
            taken from the source position when not given).
        started : float, optional
            ``time.perf_counter()`` at which the latency starts (default: now).
        """
        start = time.perf_counter() if started is None else started
        k = self._append(time_s, source_mm, directions, mask, frame, gantry_deg, phi_deg)
        self._solve(k)
        return self._pose(k, (time.perf_counter() - start) * 1000.0)

    def _append(
        self, time_s: float, source_mm: ArrayLike, directions: ArrayLike, mask: ArrayLike,
        frame: int | None, gantry_deg: float, phi_deg: float | None,
    ) -> int:  # fmt: skip
        arc = self._arc
        s = np.asarray(source_mm, dtype=float)
        e = np.asarray(directions, dtype=float)
        m = np.asarray(mask, dtype=bool)
        if s.shape != (3,) or e.shape != (self.n_points, 3) or m.shape != (self.n_points,):
            raise InputError(
                f"Expected source (3,), directions ({self.n_points}, 3), mask ({self.n_points},); "
                f"got {s.shape}, {e.shape}, {m.shape}"
            )
        e = np.where(m[:, None], e, 0.0)
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(e)) and np.isfinite(time_s)):
            raise InputError("source, directions and time_s must be finite")
        if arc.count and not time_s > arc["time_s"][-1]:
            raise InputError(f"time_s must increase: {time_s!r} is not after {arc['time_s'][-1]!r}")
        frame = arc.count if frame is None else int(frame)
        if arc.count and frame <= arc["frame"][-1]:
            raise InputError(f"frame numbers must increase: {frame} after {int(arc['frame'][-1])}")
        phi = float(np.degrees(np.arctan2(s[0], s[1]))) if phi_deg is None else float(phi_deg)
        if np.isfinite(self._last_phi):  # unwrap along the arc
            phi = self._last_phi + (phi - self._last_phi + 180.0) % 360.0 - 180.0
        self._last_phi = phi
        theta0 = arc["theta"][-1] if arc.count else np.zeros(self.settings.dof)
        return arc.append(
            time_s=time_s, gantry_deg=gantry_deg, phi_deg=phi, sources=s, directions=e, weights=m.astype(float),
            detected=m, theta=theta0, frame=frame, model_weights=1.0, step_weights=1.0,
        )  # fmt: skip

    # ------------------------------------------------------------------ solve
    def _window_weights(self, lo: int, hi: int) -> FloatArray:
        """Cauchy weights of the window's detections at the current estimates."""
        arc = self._arc
        detected = arc["detected"][lo:hi] > 0
        if self.settings.robust_threshold is None:
            return detected.astype(float)
        theta = arc["theta"][lo:hi]
        fitted = self._points(theta, self.layout_mm)  # where the markers are: the learnt layout
        rel = fitted - arc["sources"][lo:hi, None, :]
        e = arc["directions"][lo:hi]
        perp = rel - np.einsum("kia,kia->ki", rel, e)[..., None] * e
        r = np.linalg.norm(perp, axis=-1)
        if self.settings.robust_frame:  # a spike disagrees with the track and with its frame's other markers
            r = np.minimum(r, _pair_distances(perp, e, arc["sources"][lo:hi], arc["detected"][lo:hi]))
        c = self.settings.robust_threshold * max(self.model.noise_mm, self.settings.min_scale_mm)
        return np.where(detected, 1.0 / (1.0 + (r / c) ** 2), 0.0)

    def _model_weights(self, theta: FloatArray, constant: float) -> FloatArray:
        """Cauchy weights of the stationary term of poses ``theta`` (L, d): their Mahalanobis distance to the model."""
        mean, precision = self.model.stationary()  # precision in data units: sigma^2 (Sigma + Cov(mu))^-1
        diff = theta - mean[None]
        m2 = np.einsum("ka,ab,kb->k", diff, precision, diff) / self.model.noise_mm**2
        return np.asarray(1.0 / (1.0 + m2 / constant**2), dtype=np.float64)

    def _step_weights(self, lo: int, theta: FloatArray, constant: float) -> FloatArray:
        """Cauchy weights of the random-walk links of window poses ``theta`` (L, d) starting at frame lo, (L - 1,)."""
        step = self.model.step_precision(np.diff(self._arc["time_s"][lo : lo + theta.shape[0]]))  # data units
        m2 = np.sum(step * np.diff(theta, axis=0) ** 2, axis=1) / self.model.noise_mm**2
        return np.asarray(1.0 / (1.0 + m2 / constant**2), dtype=np.float64)

    def _solve_range(
        self, lo: int, hi: int, boundary: tuple[FloatArray, FloatArray] | None, rounds: int | None = None
    ) -> tuple[FloatArray, ...]:
        """Solve frames lo..hi-1 with the current weights (Gauss-Newton with rotation).

        With rotation, at most ``rounds`` (default ``gauss_newton_iterations``) linearisations,
        fewer once a step turns no frame by more than would move a point by ``gauss_newton_tol``
        through the linearisation (``|d omega|^2 |x| / 2``; the translation is linear): the
        window starts from its previous estimates, so one linearisation usually suffices.
        """
        arc = self._arc
        rounds = (self.settings.gauss_newton_iterations if rounds is None else rounds) if self.settings.six_dof else 1
        prior = self.model.stationary()
        step = self.model.step_precision(np.diff(arc["time_s"][lo:hi])) * arc["step_weights"][lo + 1 : hi, None]
        theta = arc["theta"][lo:hi]
        first = last = np.zeros((self.settings.dof, self.settings.dof))
        rays = (arc["sources"][lo:hi], arc["directions"][lo:hi], arc["weights"][lo:hi])
        for _ in range(rounds):
            rot = self._rotations(theta)
            self._quadratics = _frame_quadratics(theta, *rays, self.layout_mm, self.settings.perspective_depth, rot)
            previous = theta
            theta, first, last = _solve_window(
                *self._quadratics[:2], prior, step, boundary, arc["model_weights"][lo:hi]
            )  # fmt: skip
            turn = float(np.max(np.sum((theta[:, 3:] - previous[:, 3:]) ** 2, axis=1), initial=0.0))
            if 0.5 * turn * self._lever_mm <= self.settings.gauss_newton_tol:  # linearisation error of the points
                break
        return theta, first, last

    def _boundary_term(self, lo: int) -> tuple[FloatArray, FloatArray] | None:
        """``(theta_prev, B)`` linking the window to the frame before it, or None at the arc's start."""
        if lo == 0 or self._boundary is None:
            return None
        previous, covariance = self._boundary
        dt = np.array([self._arc["time_s"][lo] - self._arc["time_s"][lo - 1]])
        step = self.model.step_precision(dt)[0]
        return previous, np.asarray(np.linalg.inv(np.diag(1.0 / step) + covariance), dtype=np.float64)

    def _solve(self, k: int) -> None:
        arc = self._arc
        lo = max(0, k + 1 - self.settings.lag_frames)
        boundary = self._boundary_term(lo)
        s = self.settings
        robust = any(value is not None for value in (s.robust_threshold, s.robust_model, s.robust_step))
        theta, first, last = self._solve_range(lo, k + 1, boundary, rounds=1 if robust else None)
        arc.data["theta"][lo : k + 1] = theta
        if robust:  # reweight at the new estimates and solve again
            arc.data["weights"][lo : k + 1] = self._window_weights(lo, k + 1)
            if s.robust_model is not None:
                arc.data["model_weights"][lo : k + 1] = self._model_weights(theta, s.robust_model)
            if s.robust_step is not None and k > lo:  # the weight of frame j's link to frame j - 1
                arc.data["step_weights"][lo + 1 : k + 1] = self._step_weights(lo, theta, s.robust_step)
            theta, first, last = self._solve_range(lo, k + 1, boundary)
            arc.data["theta"][lo : k + 1] = theta
        noise2 = self.model.noise_mm**2
        arc.data["causal"][k] = theta[-1]
        arc.data["causal_points"][k] = self._points(theta)[-1]
        arc.data["causal_var"][k] = noise2 * np.diagonal(last)
        arc.data["lagged_var"][lo] = noise2 * np.diagonal(first)
        arc.data["lagged_var"][k] = noise2 * np.diagonal(last)
        arc.data["warm"][k] = self.model.warm
        if k + 2 - self.settings.lag_frames > 0:  # frame lo leaves the window at the next update
            self._boundary = (theta[0].copy(), first.copy())
        self._learn(lo, k + 1)

    def _learn(self, lo: int, hi: int) -> None:
        arc = self._arc
        s = self.settings
        if s.model_perspective_depth == s.perspective_depth:
            # those of the last solve, at the final weights: exact in T; with rotation, linearised about the
            # estimate before the last step (which moved no pose by more than gauss_newton_tol when converged)
            h_mat, info, const = self._quadratics
        else:
            h_mat, info, const = _frame_quadratics(
                arc["theta"][lo:hi], arc["sources"][lo:hi], arc["directions"][lo:hi], arc["weights"][lo:hi],
                self.layout_mm, s.model_perspective_depth,
            )  # fmt: skip
        arc.data["hessian"][lo:hi] = h_mat
        arc.data["information"][lo:hi] = info
        arc.data["constant"][lo:hi] = const
        arc.data["detections"][lo:hi] = np.sum(arc["weights"][lo:hi] > 0, axis=1)
        stats = FrameStats(arc["hessian"], arc["information"], arc["constant"], arc["detections"], arc["phi_deg"])
        self.model.learn(stats, np.arange(lo, hi))
        if s.layout_std_mm > 0:
            self._learn_layout(lo, hi)

    def _told_fraction(self) -> float:
        """How far the arc has told the translation's mean: 1 - the largest eigenvalue of ``Cov(mu) / s0^2``."""
        mean_covariance = getattr(self.model, "mean_covariance", None)
        if mean_covariance is None:
            return 1.0
        worst = float(np.linalg.eigvalsh(mean_covariance()[:3, :3])[-1]) / self.settings.initial_std_mm**2
        return float(np.clip(1.0 - worst, 0.0, 1.0)) ** self.settings.layout_gate_power

    def _learn_layout(self, lo: int, hi: int) -> None:
        """Update the running sums of the layout offsets with frames lo..hi-1 and solve for them.

        Frame k's rays give ``sum_i |P_ki (R_k (x_i + delta_i) + T_k - s_k)|^2``: per point
        ``A_ki = R_k^T W_ki R_k`` and ``b_ki = -R_k^T W_ki r_ki`` (``W = w P``, ``r`` the
        residual at ``delta = 0``), summed over the model window. The offsets minimise
        ``sum_i delta_i^T (A_i + lambda I) delta_i - 2 b_i^T delta_i`` with
        ``lambda = sigma^2 / layout_std_mm^2`` subject to ``sum_i delta_i = 0`` (a common
        offset is the translation's).
        """
        arc = self._arc
        total_a, total_b = self._layout_total
        start = max(0, hi - self.settings.model_window_frames)
        if start > self._layout_start:  # frames that left the model window
            total_a -= arc["layout_a"][self._layout_start : start].sum(axis=0)
            total_b -= arc["layout_b"][self._layout_start : start].sum(axis=0)
            self._layout_start = start
        lo = max(lo, start)
        total_a -= arc["layout_a"][lo:hi].sum(axis=0)
        total_b -= arc["layout_b"][lo:hi].sum(axis=0)
        rays = (arc["sources"][lo:hi], arc["directions"][lo:hi], arc["weights"][lo:hi])
        theta = arc["theta"][lo:hi]
        a_new, b_new = _layout_terms(theta, *rays, self.reference_mm, self._rotations(theta))
        told = self._told_fraction()  # frames whose depth the arc has not told yet would bias the layout
        a_new, b_new = told * a_new, told * b_new
        arc.data["layout_a"][lo:hi] = a_new
        arc.data["layout_b"][lo:hi] = b_new
        total_a += a_new.sum(axis=0)
        total_b += b_new.sum(axis=0)
        noise = max(self.model.noise_mm, self.settings.min_scale_mm)  # a noiseless arc must not free the layout
        ridge = noise**2 / self.settings.layout_std_mm**2
        inv = np.linalg.inv(total_a + ridge * np.eye(3)[None])
        lagrange = np.linalg.solve(inv.sum(axis=0), np.einsum("iab,ib->a", inv, total_b))
        self.layout_offset_mm = np.einsum("iab,ib->ia", inv, total_b - lagrange[None])

    # ------------------------------------------------------------------ output
    def _rotations(self, theta: FloatArray) -> FloatArray | None:
        """``exp(omega_k)`` of poses ``theta`` (L, d), (L, 3, 3); None without rotation. The last one is kept:
        a window solve, its reweighting and the next linearisation ask for the same poses."""
        if theta.shape[-1] == 3:
            return None
        memo = self._rotation_memo
        if memo is not None and memo[0].shape == theta.shape and np.array_equal(memo[0], theta):
            return memo[1]
        rot = np.asarray(so3_exp(theta[:, 3:]), dtype=np.float64)
        self._rotation_memo = (theta.copy(), rot)
        return rot

    def _points(self, theta: FloatArray, layout: FloatArray | None = None) -> FloatArray:
        """``R_k x_i + T_k`` of the poses ``theta`` (L, d), by default with the plan's ``x_i`` (the output)."""
        layout = self.reference_mm if layout is None else layout
        rot = self._rotations(theta)
        if rot is None:
            return np.asarray(layout[None] + theta[:, None, :], dtype=np.float64)
        return np.asarray(np.einsum("kab,ib->kia", rot, layout) + theta[:, None, :3], dtype=np.float64)

    def _pose(self, k: int, latency_ms: float) -> OnlinePose:
        arc = self._arc
        arc.data["latency_ms"][k] = latency_ms
        theta = arc["causal"][k]
        sd = np.sqrt(arc["causal_var"][k])
        rotation = np.eye(3) if theta.shape[0] == 3 else so3_exp(theta[3:])
        rot_sd = np.degrees(sd[3:]) if theta.shape[0] == 6 else np.zeros(3)
        return OnlinePose(
            frame=int(arc["frame"][k]), time_s=float(arc["time_s"][k]), gantry_deg=float(arc["gantry_deg"][k]),
            translation_mm=theta[:3].copy(), rotation=rotation, translation_sd_mm=sd[:3].copy(), rotation_sd_deg=rot_sd,
            points_mm=arc["causal_points"][k].copy(), latency_ms=latency_ms, warm=bool(arc["warm"][k]),
        )  # fmt: skip

    def causal(self) -> OnlineTrajectory:
        """Each frame's pose as it was known at its own time (points: the pose applied to the plan's layout)."""
        arc = self._arc
        return self._trajectory(arc["causal"], arc["causal_var"], "causal", arc["causal_points"].copy())

    def lagged(self) -> OnlineTrajectory:
        """Each frame's latest estimate: refined while it was in the fixed-lag window."""
        return self._trajectory(self._arc["theta"], self._arc["lagged_var"], "fixed-lag")

    def smoothed(self) -> OnlineTrajectory:
        """The whole arc solved once with the final model and weights (a retrospective smoother)."""
        if self.n_frames == 0:
            raise InputError("no frame yet")
        theta, _, _ = self._solve_range(0, self.n_frames, None)
        var = np.broadcast_to(np.full(self.settings.dof, np.nan), theta.shape)
        return self._trajectory(theta, var, "smoothed")

    def _trajectory(
        self, theta: FloatArray, var: FloatArray, kind: str, points: FloatArray | None = None
    ) -> OnlineTrajectory:
        arc = self._arc
        return OnlineTrajectory(
            kind=kind, frame=arc["frame"].astype(np.int64), time_s=arc["time_s"].copy(),
            gantry_deg=arc["gantry_deg"].copy(), theta=np.array(theta), std=np.sqrt(np.asarray(var)),
            points_mm=self._points(np.asarray(theta)) if points is None else points,
            latency_ms=arc["latency_ms"].copy(),
        )  # fmt: skip


@dataclass(frozen=True)
class OnlineTrajectory:
    """Poses of every frame of the arc so far, of one kind (causal, fixed-lag or smoothed).

    Attributes
    ----------
    kind : str
    frame : ndarray of int, shape (N,)
    time_s, gantry_deg, latency_ms : ndarray, shape (N,)
    theta : ndarray, shape (N, d)
        ``(T, omega)``: translation (mm) and, with rotation, the rotation vector (rad).
    std : ndarray, shape (N, d)
        Standard deviations of ``theta`` (NaN where not computed).
    points_mm : ndarray, shape (N, n, 3)
    """

    kind: str
    frame: IntArray
    time_s: FloatArray
    gantry_deg: FloatArray
    theta: FloatArray
    std: FloatArray
    points_mm: FloatArray
    latency_ms: FloatArray = field(default_factory=lambda: np.zeros(0))

    @property
    def translations_mm(self) -> FloatArray:
        return np.asarray(self.theta[:, :3], dtype=np.float64)

    @property
    def rotations(self) -> FloatArray:
        """``R_k``, shape (N, 3, 3)."""
        if self.theta.shape[1] == 3:
            return np.broadcast_to(np.eye(3), (self.theta.shape[0], 3, 3)).copy()
        return so3_exp(self.theta[:, 3:])

    def rotation_std_deg(self) -> FloatArray:
        """Standard deviations of the rotation about lr, ap, si, degrees, shape (N, 3) (zeros without rotation)."""
        if self.theta.shape[1] == 3:
            return np.zeros((self.theta.shape[0], 3))
        return np.asarray(np.degrees(self.std[:, 3:]), dtype=np.float64)


def replay_problem(
    problem: Any, settings: OnlineSettings | None = None, *, model: MotionModel | None = None
) -> OnlineEstimator:
    """Feed every frame of a :class:`~pm3opt.problem.Problem` to a new estimator, in time order."""
    estimator = OnlineEstimator(problem.reference_mm, settings, geometry=problem.geometry, model=model)
    for k in range(problem.n_frames):
        feed_problem_frame(estimator, problem, k)
    return estimator


def feed_problem_frame(estimator: OnlineEstimator, problem: Any, k: int) -> OnlinePose:
    """One update of ``estimator`` with the rays of frame ``k`` of a :class:`~pm3opt.problem.Problem`."""
    phi = problem.kv_source_deg[k]
    return estimator.update(
        float(problem.time_s[k]), problem.sources_mm[k], problem.directions[k], problem.mask[k],
        frame=int(problem.frame[k]), gantry_deg=float(problem.gantry_deg[k]),
        phi_deg=float(phi) if np.isfinite(phi) else None,
    )  # fmt: skip


# ---------------------------------------------------------------------------- files
#: Optional per-frame uncertainty columns of poses.csv (CONTRACT.md).
POSE_SD_COLUMNS = ("t_lr_sd_mm", "t_ap_sd_mm", "t_si_sd_mm", "rot_lr_sd_deg", "rot_ap_sd_deg", "rot_si_sd_deg")


def write_poses(path: Any, trajectory: OnlineTrajectory, *, latency: bool = False) -> None:
    """Write ``poses.csv`` (contract columns, the standard deviations and, with ``latency``, ``latency_ms``)."""
    from .io import POSES_COLUMNS, write_csv
    from .so3 import angles_deg_from_matrix, quaternion_from_matrix

    rotations = trajectory.rotations
    angles, quats = angles_deg_from_matrix(rotations), quaternion_from_matrix(rotations)
    sd = np.column_stack([trajectory.std[:, :3], trajectory.rotation_std_deg()])
    columns = (*POSES_COLUMNS, *POSE_SD_COLUMNS, *(("latency_ms",) if latency else ()))
    rows = (
        (int(trajectory.frame[k]), trajectory.time_s[k], trajectory.gantry_deg[k], *trajectory.translations_mm[k],
         *angles[k], *quats[k], *sd[k], *((trajectory.latency_ms[k],) if latency else ()))
        for k in range(trajectory.frame.shape[0])
    )  # fmt: skip
    write_csv(path, columns, rows)


def write_online(out_dir: Any, estimator: OnlineEstimator, summary: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write the causal files, the smoothed ones and ``summary.json`` of an online run into ``out_dir``.

    ``trajectory_causal.csv`` and ``poses_causal.csv`` (with ``latency_ms``): each frame as it
    was known at its own time; ``trajectory.csv`` and ``poses.csv``: the whole arc smoothed
    with the final model (:meth:`OnlineEstimator.smoothed`). Every file is written
    atomically. Returns the summary written.
    """
    from pathlib import Path

    from .io import write_json, write_trajectory

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    causal, smoothed = estimator.causal(), estimator.smoothed()
    for name, traj in (("trajectory_causal.csv", causal), ("trajectory.csv", smoothed)):
        write_trajectory(out / name, traj.frame, traj.time_s, traj.gantry_deg, traj.points_mm)
    write_poses(out / "poses_causal.csv", causal, latency=True)
    write_poses(out / "poses.csv", smoothed)
    latency = causal.latency_ms
    info: dict[str, Any] = {
        "solver": "online", "status": "converged", "objective": None, "iterations": estimator.n_frames,
        "seconds": float(latency.sum() / 1000.0), "frames": estimator.n_frames, "points": estimator.n_points,
        "settings": {k: getattr(estimator.settings, k) for k in estimator.settings.__dataclass_fields__},
        "latency_ms_median": float(np.median(latency)) if latency.size else None,
        "latency_ms_p99": float(np.percentile(latency, 99)) if latency.size else None,
        "model_noise_mm": estimator.model.noise_mm, "model_warm": bool(estimator.model.warm),
        "layout_offset_mm": estimator.layout_offset_mm.round(4).tolist(),
        "tol": None,
    }  # fmt: skip
    info.update(summary or {})
    write_json(out / "summary.json", info)
    return info
