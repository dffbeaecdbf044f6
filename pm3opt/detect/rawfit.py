"""End refinement by a model fitted to the raw attenuation image (fourth round).

Around one found marker (or the two, where they touch or cross), the unsmoothed
attenuation image ``a = -log I`` (:func:`~.filters.attenuation_image` with no smoothing) is
modelled over the pixels within ``reach_px`` of the segments as a smooth local background
plus the blurred bars:

    a(x) = sum_k c_k B_k(x) + sum_j A_j exp(-e_j^2 / (2 s_j^2)) [Phi(t_j / s_j) - Phi((t_j - L_j) / s_j)]

with ``B_k`` the monomials of degree ``<= background_degree`` in the window (bone and gas
gradients are absorbed by them instead of pulling the ends), ``t_j`` the position along
marker ``j`` from its first end ``p0`` towards ``p1``, ``L_j = |p1 - p0|``, ``o_j`` the
offset across and ``e_j = o_j - 4 b_j u (1 - u)``, ``u = t_j / L_j``, the offset from a
parabolic centre line of sagitta ``b_j`` (bent markers: a straight bar fitted to a bent
marker puts its ends off the marker), ``A_j`` its amplitude and ``s_j`` its blur (one for
across and along: with a blur of its own, the step along collapsed to a sharp edge on
noisy images).
The parameters (both ends' ``(col, row)``, ``log A``, ``log s``, ``b`` per marker, then
the background coefficients) are fitted by least squares
(Levenberg-Marquardt, analytic Jacobian; by default a small Levenberg-Marquardt on the
normal equations, :func:`levenberg_marquardt`, with ``least_squares`` as the cross-check),
started from the present ends. Each pixel may be
weighted by ``sqrt(I / median I)``: the variance of ``-log I`` under Poisson noise is
``1 / I`` in quanta, so this is the Gaussian approximation of the Poisson likelihood up to a
constant.

The end covariance is Gauss-Newton's ``sigma^2 (J^T J)^-1`` at the solution, ``sigma^2`` the
weighted residual sum of squares over its degrees of freedom. A fit is accepted only when
the solver converged, every end moved at most ``max_move_px``, the amplitude is positive and
the blur and bend are sane (:func:`refine_raw`); otherwise the present ends are kept.

With a :class:`LayoutPrior` (the second pass, sixth round) Gaussian terms on the markers'
predicted layout are added to the least squares: the fit is then the maximum a posteriori
estimate and the covariance the posterior's (the residual level from the image's residuals
only).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from ..errors import InputError
from .endpoints import median
from .joint import _pixels_near

__all__ = [
    "LayoutPrior",
    "RawFit",
    "Solution",
    "bar_and_jacobian",
    "levenberg_marquardt",
    "refine_markers",
    "refine_raw",
]

FloatArray = NDArray[np.float64]
_N_BAR = 7  # x0, y0, x1, y1, log A, log s, bend (the layout of joint.marker_model)
_SQRT_2PI = float(np.sqrt(2.0 * np.pi))


@dataclass(frozen=True)
class LayoutPrior:
    """A Gaussian prior on the markers' projected layout (the second pass's MAP end fit).

    For each marker ``j`` with predicted ends ``q0, q1`` (unit direction ``u``, normal
    ``n``, length ``L``) and fitted ends ``p0, p1``, the prior terms are

        ((p1 - p0) . u - L) / sd_j        (the projected length)
        ((p1 - p0) . n) / sd_j            (the direction: the across offset of one end
                                           from the other, px)

    and, for two markers fitted together, ``(c_B - c_A - (qc_B - qc_A)) / sd_offset`` (the
    offset between the markers' centres, both components). All are linear in the ends: a
    free common translation is left to the image. The terms enter the least squares in
    units of the image residuals' robust level, so the fit is the maximum a posteriori
    estimate and Gauss-Newton's covariance the posterior's.

    Attributes
    ----------
    predicted_px : ndarray, shape (m, 2, 2)
        The predicted ends of the markers being fitted (box pixels).
    sd_px : ndarray, shape (m,)
        Each marker's layout sd (length and direction terms).
    offset_sd_px : float
        The sd of the offset between two markers (unused for one).
    """

    predicted_px: FloatArray
    sd_px: FloatArray
    offset_sd_px: float

    def __post_init__(self) -> None:
        ends = np.asarray(self.predicted_px, dtype=float)
        sd = np.asarray(self.sd_px, dtype=float)
        if ends.ndim != 3 or ends.shape[1:] != (2, 2) or sd.shape != (ends.shape[0],):
            raise InputError(f"layout prior: expected predicted_px (m, 2, 2) and sd_px (m,), got "
                             f"{ends.shape} and {sd.shape}")  # fmt: skip
        if not (np.all(np.isfinite(ends)) and np.all(sd > 0) and self.offset_sd_px > 0):
            raise InputError("layout prior: predicted_px must be finite and every sd > 0")

    def rows(self, m: int) -> tuple[FloatArray, FloatArray]:
        """The prior's terms as ``(A, b)``, residuals ``(A e - b) / sd`` with ``e`` the ends
        ``(m * 4,)`` in the fit's order (``x0, y0, x1, y1`` per marker), sd already applied."""
        q = np.asarray(self.predicted_px, dtype=float).reshape(m, 2, 2)
        rows, rhs = [], []
        for j in range(m):
            d = q[j, 1] - q[j, 0]
            length = max(float(np.hypot(*d)), 1e-6)
            u = d / length
            for vec, target in ((u, length), (np.array([-u[1], u[0]]), 0.0)):
                row = np.zeros(4 * m)
                row[4 * j : 4 * j + 4] = np.r_[-vec, vec] / self.sd_px[j]
                rows.append(row)
                rhs.append(target / self.sd_px[j])
        if m == 2:
            offset = q[1].mean(axis=0) - q[0].mean(axis=0)
            for k in range(2):
                row = np.zeros(8)
                row[[k, k + 2]] = -0.5 / self.offset_sd_px
                row[[4 + k, 6 + k]] = 0.5 / self.offset_sd_px
                rows.append(row)
                rhs.append(offset[k] / self.offset_sd_px)
        return np.array(rows), np.array(rhs)


@dataclass(frozen=True)
class RawFit:
    """The raw-image fit of one or two markers (box pixel coordinates).

    Attributes
    ----------
    ends_px : ndarray, shape (m, 2, 2)
        ``[marker, end, (col, row)]``: the fitted ends where ``ok``, else the starting ends.
    sd_px : ndarray, shape (m, 2, 2)
        Gauss-Newton standard deviations of the ends (NaN where not ``ok``).
    amplitude, blur_px : ndarray, shape (m,)
    ok : bool
        Whether the fit was accepted (converged, ends within ``max_move_px``, sane shape).
    """

    ends_px: FloatArray
    sd_px: FloatArray
    amplitude: FloatArray
    blur_px: FloatArray
    ok: bool


def bar_and_jacobian(
    params: FloatArray, x: FloatArray, y: FloatArray, out: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """One bar's model at pixels ``(x, y)`` and its Jacobian, shape (n, 7), for params
    ``x0, y0, x1, y1, log A, log s, b`` (module notes; ``b`` the sagitta of a parabolic
    centre line, the params of :func:`~.joint.marker_model`). ``out``, shape (7, n): where
    the Jacobian's transpose is written (the returned Jacobian is a view of it)."""
    jt = np.empty((_N_BAR, np.size(x))) if out is None else out
    m = _bar(params, np.stack([np.ravel(x), np.ravel(y)]), jt)
    return m, jt.T


def _bar(params: FloatArray, xy: FloatArray, jt: FloatArray | None) -> FloatArray:
    """:func:`bar_and_jacobian` on the pixel grid ``xy`` (2, n): the model, and where ``jt``
    is given its Jacobian's transpose (7, n) written there. Few array operations per call
    (the windows hold a few hundred pixels, so each operation's overhead counts): the
    along/across coordinates by one 2 x 2 product, the three Gaussians by one ``exp`` and
    the two edge integrals by one ``ndtr``, the end columns by one 4 x 4 product."""
    x0, y0, x1, y1, log_a, log_s, bend = params[:7].tolist()
    amp, s = math.exp(min(max(log_a, -30.0), 5.0)), math.exp(min(max(log_s, -3.0), 3.0))
    dx, dy = x1 - x0, y1 - y0
    length = max(math.hypot(dx, dy), 1e-6)
    ux, uy = dx / length, dy / length
    t, o = np.array([[ux, uy], [-uy, ux]]) @ (xy - np.array([[x0], [y0]]))  # along, across (n = (-uy, ux))
    q = (t * (4.0 / length**2)) * (length - t)
    z = np.empty((3, t.size))
    np.multiply(o - bend * q, 1.0 / s, out=z[0])
    np.multiply(t, 1.0 / s, out=z[1])
    np.subtract(z[1], length / s, out=z[2])
    g = np.exp(-0.5 * np.minimum(z * z, 1400.0))  # across Gaussian, f0, f1 (clamped: exp's underflow is slow)
    ag = amp * g[0]
    edges = ndtr(z[1:])
    m = ag * (edges[0] - edges[1])
    if jt is None:
        return m
    zo = z[0]
    dm_do = (m * zo) * (-1.0 / s)
    agf = ag * (g[1:] * (1.0 / (s * _SQRT_2PI)))  # ag f0, ag f1 over s sqrt(2 pi)
    w = length - 2.0 * t
    base = np.empty((4, t.size))  # d m / d t, d m / d o, d m / d L, and the p1 part (module notes)
    np.subtract(agf[0] - agf[1], dm_do * (bend * 4.0 / length**2) * w, out=base[0])
    base[1] = dm_do
    np.add(agf[1], (dm_do * (bend * 4.0 / length**3)) * (t * w), out=base[2])
    np.multiply(base[0] * o - dm_do * t, 1.0 / length, out=base[3])
    # d t / d p1 = o n / L, d o / d p1 = -t n / L, d L / d p1 = u; d / d p0 = -u resp. -n plus minus those.
    mix = np.array([-ux, uy, -ux, uy, -uy, -ux, -uy, -ux, 0.0, 0.0, ux, -uy, 0.0, 0.0, uy, ux]).reshape(4, 4)
    np.matmul(mix, base, out=jt[:4])
    jt[4] = m
    fz = g[1:] * z[1:]
    np.add(m * (zo * zo), ag * ((fz[1] - fz[0]) * (1.0 / _SQRT_2PI)), out=jt[5])
    np.multiply(dm_do, -q, out=jt[6])
    return m


def _background_basis(x: FloatArray, y: FloatArray, degree: int) -> FloatArray:
    """Monomials of degree <= ``degree`` in the window's centred, scaled coordinates, shape
    (n, k): ``1, X, Y, X^2, XY, Y^2, ...`` (``X^i Y^k``, ``i`` falling within each degree)."""
    cx, cy = x.mean(), y.mean()
    scale = max(float(x.max() - x.min()), float(y.max() - y.min()), 1.0) / 2.0
    X, Y = (x - cx) / scale, (y - cy) / scale
    if degree <= 2:  # the default, by products (equal to the powers below: x**2 is x*x, x**0 * y is y)
        cols = [np.ones_like(X), X, Y, X * X, X * Y, Y * Y][: (degree + 1) * (degree + 2) // 2]
    else:
        cols = [X**i * Y**k for n in range(degree + 1) for i in range(n, -1, -1) for k in [n - i]]
    return np.stack(cols, axis=1)


def _start(ends: FloatArray, data: FloatArray, xy: FloatArray, basis: FloatArray,
           weight: FloatArray, blur_px: float) -> FloatArray:  # fmt: skip
    """Starting params: the given ends and shape, amplitudes and background by weighted
    linear least squares (the model is linear in them; normal equations, a few columns)."""
    log_blur = math.log(blur_px)
    bars = [_bar(np.array([*seg.ravel().tolist(), 0.0, log_blur, 0.0]), xy, None) for seg in ends]
    design = np.vstack([*bars, basis.T]) * weight
    target = data * weight
    solved = _solve_positive(design @ design.T, design @ target)
    coef = np.linalg.lstsq(design.T, target, rcond=None)[0] if solved is None else solved
    floor = 1e-3 * max(float(np.std(data)), 1e-6)
    params = [[*seg.ravel().tolist(), math.log(max(float(a), floor)), log_blur, 0.0] for seg, a in zip(ends, coef)]
    return np.concatenate([np.array(params).ravel(), coef[len(ends) :]])


def refine_raw(
    attenuation: NDArray[np.floating],
    ends_px: FloatArray,
    *,
    intensity: NDArray[np.generic] | None = None,
    reach_px: float = 6.0,
    background_degree: int = 2,
    blur_px: float = 0.8,
    max_move_px: float = 2.5,
    max_nfev: int = 20,
    xtol: float = 1e-4,
    ftol: float = 1e-5,
    solver: str = "normal",
    prior: LayoutPrior | None = None,
    fixed_blur_px: float | None = None,
    fit_bend: bool = True,
    scan_px: float = 0.0,
    scan_length_px: tuple[float, float] | None = None,
) -> RawFit:
    """Fit the raw-image model (module notes) to one or two markers, ``ends_px`` shape
    (m, 2, 2) in box pixels ``(col, row)``; ``intensity`` (the same box of the raw image)
    gives the Poisson weights, None: unweighted. ``solver``: ``"normal"`` Levenberg-Marquardt
    on the normal equations (:func:`levenberg_marquardt`, the default: about 3 times
    faster), ``"scipy"`` :func:`scipy.optimize.least_squares` (MINPACK), the cross-check.
    ``prior``: the layout prior (:class:`LayoutPrior`) of the markers fitted, its terms
    scaled by the robust level of the starting residuals (MAP); None: maximum likelihood.
    ``fixed_blur_px``: the bars' blur held at this value (the marker's known width and the
    imager's blur; None: fitted, from ``blur_px``); ``fit_bend``: False holds the bend at 0
    (a straight bar). Held parameters are left out of the fit and of its covariance.
    ``scan_px``: one marker's ends are first moved along its axis to the best pair of
    shifts within ``+-scan_px`` (:func:`scan_ends`, the likelihood profiled over the
    amplitude and background on a 0.5 px grid, over the pixels near the given segment; the
    lengths within ``scan_length_px`` where given), and the
    fit starts there; the move check is then from the scanned ends (0: no scan)."""
    ends = np.asarray(ends_px, dtype=float).reshape(-1, 2, 2)
    m = ends.shape[0]
    nan = np.full((m, 2, 2), np.nan)
    keep = RawFit(ends, nan, np.full(m, np.nan), np.full(m, np.nan), False)
    scanning = scan_px > 0 and m == 1 and float(np.linalg.norm(ends[0, 1] - ends[0, 0])) >= 2.0
    x, y = _pixels_near(ends, attenuation.shape, reach_px)
    basis = _background_basis(x, y, background_degree) if x.size else np.zeros((0, 1))
    n_par = m * _N_BAR + basis.shape[1]
    if x.size < 2 * n_par or np.any(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=-1) < 2.0):
        return keep
    data, weight = _pixel_data(attenuation, intensity, x, y)
    xy = np.stack([x, y])
    start_blur = blur_px if fixed_blur_px is None else fixed_blur_px
    if scanning:
        ends = scan_ends(ends[0], data, xy, basis, weight, start_blur, scan_px, length_px=scan_length_px)[None]
        keep = RawFit(ends, nan, np.full(m, np.nan), np.full(m, np.nan), False)
    p0 = _start(ends, data, xy, basis, weight, start_blur)
    free = _free_params(m, n_par, fixed_blur_px is None, fit_bend)

    cache: dict[bytes, tuple[FloatArray, FloatArray]] = {}
    basis_t = np.ascontiguousarray(basis.T)
    weighted_basis_t = basis_t * weight

    def image_model(p: FloatArray) -> tuple[FloatArray, FloatArray]:
        jt = np.empty((n_par, x.size))
        value = p[m * _N_BAR :] @ basis_t - data
        jt[m * _N_BAR :] = weighted_basis_t
        for j in range(m):
            rows = slice(j * _N_BAR, (j + 1) * _N_BAR)
            value += _bar(p[rows], xy, jt[rows])
        jt[: m * _N_BAR] *= weight
        return weight * value, jt.T

    add_prior = _prior_terms(prior, m, n_par, image_model(p0)[0]) if prior is not None else None

    def model(q: FloatArray) -> tuple[FloatArray, FloatArray]:
        key = q.tobytes()
        if key in cache:
            return cache[key]
        p = q if free is None else _expand(p0, free, q)
        r, jac = image_model(p)
        if add_prior is not None:
            r, jac = add_prior(p, r, jac)
        cache.clear()
        cache[key] = (r, jac if free is None else jac[:, free])
        return cache[key]

    solution = _solve(model, p0 if free is None else p0[free], solver, max_nfev=max_nfev, xtol=xtol, ftol=ftol)
    if free is not None:
        solution = _full_solution(solution, p0, free)
    return _accept(solution, ends, m, x.size - (n_par if free is None else free.size), max_move_px, keep, x.size)


def _pixel_data(
    attenuation: NDArray[np.floating], intensity: NDArray[np.generic] | None, x: FloatArray, y: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The attenuation at the window's pixels and their Poisson weights ``sqrt(I / median I)``
    (ones without ``intensity``)."""
    ix, iy = x.astype(int), y.astype(int)
    data = np.asarray(attenuation[iy, ix], dtype=float)
    if intensity is None:
        return data, np.ones(x.size)
    counts = np.maximum(np.asarray(intensity[iy, ix], dtype=float), 1.0)
    return data, np.sqrt(counts / median(counts))


def _solve(
    model: Callable[[FloatArray], tuple[FloatArray, FloatArray]],
    q0: FloatArray,
    solver: str,
    **tolerances: Any,
) -> Solution:
    """The least squares of ``model`` from ``q0`` by ``solver`` (:func:`refine_raw`)."""
    if solver == "scipy":
        from scipy.optimize import least_squares

        res = least_squares(lambda p: model(p)[0], q0, jac=lambda p: model(p)[1], method="lm", **tolerances)
        return Solution(res.x, res.fun, res.jac, int(res.status) > 0)
    return levenberg_marquardt(model, q0, **tolerances)


def _free_params(m: int, n_par: int, fit_blur: bool, fit_bend: bool) -> NDArray[np.intp] | None:
    """The indices of the fitted params (None: all) when the blur or the bend is held."""
    if fit_blur and fit_bend:
        return None
    held = [j * _N_BAR + k for j in range(m) for k, fitted in ((5, fit_blur), (6, fit_bend)) if not fitted]
    return np.setdiff1d(np.arange(n_par), held)


def _expand(p0: FloatArray, free: NDArray[np.intp], q: FloatArray) -> FloatArray:
    """The full params: ``p0`` with the free ones replaced by ``q``."""
    p = p0.copy()
    p[free] = q
    return p


def _full_solution(solution: Solution, p0: FloatArray, free: NDArray[np.intp]) -> Solution:
    """A solution over the free params as one over all (held params at ``p0``'s values; their
    Jacobian columns zero, so the covariance of :func:`_accept` is the free params')."""
    jac = np.zeros((solution.jac.shape[0], p0.size))
    jac[:, free] = solution.jac
    return Solution(_expand(p0, free, solution.x), solution.fun, jac, solution.converged, free)


def scan_ends(
    ends: FloatArray,
    data: FloatArray,
    xy: FloatArray,
    basis: FloatArray,
    weight: FloatArray,
    blur_px: float,
    scan_px: float,
    step_px: float = 0.5,
    length_px: tuple[float, float] | None = None,
) -> FloatArray:
    """One straight marker's ends ``(2, 2)`` moved along its axis by the pair of shifts
    ``(d0, d1)`` (outward, ``-scan_px..scan_px`` every ``step_px``) that maximises the
    weighted least-squares fit of the bar (:func:`_bar`, blur ``blur_px``, amplitude > 0)
    plus the background ``basis`` to ``data``: the likelihood of the module's model profiled
    over the linear params. Moving an end along the axis leaves the across profile as it is,
    so the bar's column is ``g (F0[d0] - F1[d1])`` and every pair's fit follows from the two
    sets of edge columns projected off the background (a few small matrix products).
    ``length_px``: only pairs giving a length in this range (the ends kept where none does)."""
    p0, p1 = ends
    length = float(np.hypot(*(p1 - p0)))
    if length < 2.0:
        return ends
    u = (p1 - p0) / length
    t = u @ (xy - p0[:, None])
    o = np.array([-u[1], u[0]]) @ (xy - p0[:, None])
    shifts = np.arange(-scan_px, scan_px + 1e-9, step_px)
    across = np.exp(-0.5 * (o / blur_px) ** 2) * weight
    # (S, n): the edge at end 0 moved out by d0, and at end 1 by d1; computed only within 7
    # blurs of the shifted ends (beyond, Phi is 1 or 0 to 1e-11)
    reach = scan_px + 7.0 * blur_px
    first, second = np.ones((shifts.size, t.size)), np.zeros((shifts.size, t.size))
    near0, near1 = t < reach, t > length - reach
    first[:, near0] = ndtr((t[None, near0] + shifts[:, None]) / blur_px)
    second[:, near1] = ndtr((t[None, near1] - length - shifts[:, None]) / blur_px)
    first *= across
    second *= across
    # projected off the weighted background: x - B (B^T B)^-1 B^T x
    weighted = basis * weight[:, None]
    gram = weighted.T @ weighted
    target = data * weight
    for rows in (target[None, :], first, second):
        coef = _solve_positive(gram, (rows @ weighted).T)
        if coef is None:
            return ends
        rows -= coef.T @ weighted.T
    fit = (first @ target)[:, None] - (second @ target)[None, :]
    norm = np.einsum("ij,ij->i", first, first)[:, None] + np.einsum("ij,ij->i", second, second)[None, :]
    norm = norm - 2.0 * (first @ second.T)
    lengths = length + shifts[:, None] + shifts[None, :]
    lo, hi = (2.0, np.inf) if length_px is None else (max(length_px[0], 2.0), length_px[1])
    ok = (fit > 0) & (norm > 1e-12) & (lengths >= lo) & (lengths <= hi)
    gain = np.where(ok, fit * fit / np.where(ok, norm, 1.0), -np.inf)
    a, b = np.unravel_index(int(np.argmax(gain)), gain.shape)
    if not np.isfinite(gain[a, b]):
        return ends
    return np.stack([p0 - shifts[a] * u, p1 + shifts[b] * u])


#: The end coordinates' places among a marker's bar params (``x0, y0, x1, y1``).
_END_PARAMS = np.arange(4)


def _prior_terms(
    prior: LayoutPrior, m: int, n_par: int, start_residuals: FloatArray
) -> Callable[[FloatArray, FloatArray, FloatArray], tuple[FloatArray, FloatArray]]:
    """A function appending the layout prior's terms (:class:`LayoutPrior`), in units of the
    image residuals' robust level at the start (1.4826 MAD), to residuals and Jacobian."""
    level = 1.4826 * float(median(np.abs(start_residuals - median(start_residuals)))) + 1e-12
    a, b = prior.rows(m)
    idx = (np.arange(m)[:, None] * _N_BAR + _END_PARAMS[None, :]).ravel()
    jac_rows = np.zeros((a.shape[0], n_par))
    jac_rows[:, idx] = level * a
    target = level * b

    def add(p: FloatArray, r: FloatArray, jac: FloatArray) -> tuple[FloatArray, FloatArray]:
        return np.concatenate([r, jac_rows[:, idx] @ p[idx] - target]), np.vstack([jac, jac_rows])

    return add


def refine_markers(
    attenuation: NDArray[np.floating],
    intensity: NDArray[np.generic] | None,
    ends_px: FloatArray,
    *,
    together_px: float,
    prior_sd_px: FloatArray | None = None,
    predicted_px: FloatArray | None = None,
    length_range_px: FloatArray | None = None,
    **options: Any,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """:func:`refine_raw` of the markers ``ends_px`` (m, 2, 2; NaN where not found): two
    markers together where their segments come within ``together_px``, else each alone.
    Returns the ends (the given ones where the fit was not accepted), their sd (NaN there)
    and which markers' fits were accepted. With ``predicted_px`` (m, 2, 2) and
    ``prior_sd_px`` (m + 1: each marker's layout sd, then the offset's) each fit is the MAP
    fit under the layout prior (:class:`LayoutPrior`). ``length_range_px`` (m, 2): each
    marker's plausible length, for the scan of a lone marker's ends (``scan_px``, a float or
    one per marker)."""
    from ..geometry import segment_distance_px

    ends = np.asarray(ends_px, dtype=float).reshape(-1, 2, 2)
    found = [j for j in range(ends.shape[0]) if np.all(np.isfinite(ends[j]))]
    together = len(found) == 2 and float(segment_distance_px(ends[found[0]], ends[found[1]])) <= together_px
    out, sd, ok = ends.copy(), np.full(ends.shape, np.nan), np.zeros(ends.shape[0], dtype=bool)
    scan = np.broadcast_to(np.asarray(options.pop("scan_px", 0.0), dtype=float), (ends.shape[0],))
    for group in [found] if together else [[j] for j in found]:
        prior = None
        if predicted_px is not None and prior_sd_px is not None:
            layout_sd = np.asarray(prior_sd_px, dtype=float)
            prior = LayoutPrior(np.asarray(predicted_px, dtype=float)[group], layout_sd[group], float(layout_sd[-1]))
        if len(group) == 1:
            options["scan_px"] = float(scan[group[0]])
            if length_range_px is not None:
                options["scan_length_px"] = tuple(float(v) for v in np.asarray(length_range_px)[group[0]])
        fit = refine_raw(attenuation, ends[group], intensity=intensity, prior=prior, **options)
        if fit.ok:
            out[group], sd[group], ok[group] = fit.ends_px, fit.sd_px, True
    return out, sd, ok


@dataclass(frozen=True)
class Solution:
    """A least-squares solution: params, weighted residuals and Jacobian there, converged;
    ``free`` the indices of the fitted params where some were held (None: all fitted; the
    Jacobian's columns of the held ones are zero)."""

    x: FloatArray
    fun: FloatArray
    jac: FloatArray
    converged: bool
    free: NDArray[np.intp] | None = None


def levenberg_marquardt(
    model: Callable[[FloatArray], tuple[FloatArray, FloatArray]],
    p0: FloatArray,
    *,
    max_nfev: int = 20,
    xtol: float = 1e-4,
    ftol: float = 1e-6,
) -> Solution:
    """Levenberg-Marquardt with Marquardt's diagonal scaling on the normal equations
    (``model(p) -> (residuals, Jacobian)``; the problems here have 10-30 parameters and a
    few hundred residuals, so forming ``J^T J`` is cheaper than MINPACK's QR). Converged when
    an accepted step changes no parameter by more than ``xtol (|p| + xtol)`` or the cost by
    less than ``ftol`` relative, or when even a short step no longer lowers the cost."""
    p = np.asarray(p0, dtype=float)
    r, jac = model(p)
    cost, lam, converged = float(r @ r), 1e-3, False
    for _ in range(max_nfev - 1):
        jt = jac.T
        a, g = jt @ jac, jt @ r
        a.flat[:: a.shape[0] + 1] += lam * np.maximum(a.diagonal(), 1e-12)  # a + lam diag(a), in place
        step = _solve_positive(a, -g)
        if step is None:
            break
        r_new, jac_new = model(p + step)
        cost_new = float(r_new @ r_new)
        if not np.isfinite(cost_new) or cost_new >= cost:
            lam *= 4.0
            if lam > 1e4 and np.isfinite(cost_new) and cost_new - cost <= ftol * cost:
                converged = True  # no step lowers the cost: at the minimum
                break
            continue
        p, r, jac, lam = p + step, r_new, jac_new, lam / 3.0
        small = all(abs(d) <= xtol * (abs(v) + xtol) for d, v in zip(step.tolist(), p.tolist()))
        if small or cost - cost_new <= ftol * cost:
            converged = True
            break
        cost = cost_new
    return Solution(p, r, jac, converged)


def _solve_positive(a: FloatArray, b: FloatArray) -> FloatArray | None:
    """``a^-1 b`` for a symmetric positive definite ``a`` by LAPACK's Cholesky (``dposv``,
    a fraction of ``np.linalg.solve``'s overhead at this size); LU where ``a`` is not
    positive definite, None where it is singular."""
    from scipy.linalg.lapack import dposv

    _, x, info = dposv(a, b)
    if info == 0:
        return np.asarray(x, dtype=float)
    try:
        return np.asarray(np.linalg.solve(a, b), dtype=float)
    except np.linalg.LinAlgError:
        return None


def _accept(res: Solution, ends: FloatArray, m: int, dof: int, max_move_px: float, keep: RawFit, n_data: int) -> RawFit:
    """The fit's ends and covariance when it passes the checks of :func:`refine_raw`, else
    ``keep``; the residual level from the first ``n_data`` residuals (the image's: a prior's
    terms follow them)."""
    p = np.asarray(res.x, dtype=float)
    bars = p[: m * _N_BAR].reshape(m, _N_BAR)
    new = bars[:, :4].reshape(m, 2, 2)
    amp, s = np.exp(np.clip(bars[:, 4:6], -30.0, 5.0)).T
    if not (res.converged and np.all(np.isfinite(p))):
        return keep
    moves = [
        math.hypot(a[0] - b[0], a[1] - b[1]) for a, b in zip(new.reshape(-1, 2).tolist(), ends.reshape(-1, 2).tolist())
    ]
    for (x0, y0, x1, y1, _, _, bend), blur in zip(bars.tolist(), s.tolist()):
        if not (0.2 < blur < 3.0 and abs(bend) < 0.25 * math.hypot(x1 - x0, y1 - y0)):
            return keep
    if max(moves) > max_move_px:
        return keep
    jac = np.asarray(res.jac, dtype=float)
    fun = np.asarray(res.fun, dtype=float)[:n_data]
    sigma2 = float(fun @ fun) / max(dof, 1)
    fitted = np.arange(jac.shape[1]) if res.free is None else res.free
    block = _inverse_diagonal(jac[:, fitted].T @ jac[:, fitted])
    if block is None:
        return keep
    diagonal = np.zeros(jac.shape[1])
    diagonal[fitted] = block
    idx = (np.arange(m)[:, None] * _N_BAR + np.arange(4)[None, :]).ravel()
    sd = np.sqrt(np.maximum(diagonal[idx] * sigma2, 0.0)).reshape(m, 2, 2)
    return RawFit(new, sd, amp, s, True)


def _inverse_diagonal(a: FloatArray) -> FloatArray | None:
    """The diagonal of ``a^-1`` for a symmetric ``a`` (:func:`_solve_positive` of the
    identity: LAPACK's Cholesky where ``a`` is positive definite); None where ``a`` is
    singular."""
    inverse = _solve_positive(a, np.eye(a.shape[0]))
    return None if inverse is None else np.asarray(inverse.diagonal(), dtype=float)
