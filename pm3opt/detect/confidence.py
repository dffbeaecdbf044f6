"""Calibrated confidence of the second pass's endpoints.

The confidence of an end is a logistic model of the chance that it lies within 1 px of
the truth in both u and v,

    confidence = 1 / (1 + exp(-(c0 + sum_i c_i f_i)))

with features (:func:`end_features`) that the second pass knows without the truth:

- ``moved``: distance (px) of the end from its prediction (clipped at 10);
- ``log_sd``: log of the larger of the two-marker model's standard deviations (col, row);
- ``close``: the distance between the two found markers (px, clipped at 10; touching and
  crossing markers are close to 0);
- ``short``: the marker's predicted projected length (px, clipped at 40; end-on markers
  are short);
- ``change``: distance (px) between the first and second pass's end (clipped at 10; 10
  where the first pass did not find it);
- ``first``: the first pass's confidence of the end (template score times ``min(1, CNR/10)``;
  0 where it did not find it).
- ``length_dev``: the found marker's projected length minus the predicted one, in
  absolute value (px, clipped at 10): a marker split, merged or slid along is the wrong
  length;
- ``marker_moved``: the larger distance from the prediction of the marker's two ends (px,
  clipped at 10): one gross end makes the other doubtful;
- ``log_snr``: log of the marker's amplitude over the residual level of the two-marker
  model (clipped to [0.1, 100]; 0.1 where not known);
- ``log_fit_sd`` (fifth round): log of the larger of the final sd (col, row), the raw-image
  fit's where it was accepted (the ``col_sd_px,row_sd_px`` written), clipped to [0.01, 10];
- ``z_moved`` (fifth round): the end's distance from its prediction over the combined sd,
  the larger over col and row of ``|end - prediction| / sqrt(sd_pred^2 + sd_end^2)``
  (clipped at 10; 10 where the prediction's sd is not known);
- ``log_pred_sd`` (fifth round): log of the larger sd of the prediction (clipped to
  [0.01, 10]).
- ``z_final`` (fifth round, addendum): the end's distance from the final reconstruction's
  reprojection over the combined sd, as ``z_moved`` but against the statistical model fitted
  to the second pass's own final ends (its robust loss down-weights a gross end, which then
  lies far from the reprojection; clipped at 10; 10 where not known).

Where the final reconstruction is known, an end more than :data:`FINAL_Z_CAP` combined sd
from its reprojection is also flagged (:func:`cap_by_final`): the logistic model alone can
keep such an end when everything else about it looks clean (a sharp, high-contrast end
that the prediction and the first pass agreed on).

There are five sets of coefficients (:data:`CONFIDENCE_MODELS`): ``"fifth"``
(:data:`COEFFICIENTS`, all thirteen features, the default), ``"fifth-12"``
(:data:`COEFFICIENTS_FIFTH_12`, the first twelve, the fifth round's before its addendum),
``"selection"``
(:data:`COEFFICIENTS_SELECTION`, fitted first, for the fifth round's second pass without
its selection of the ends the second round's prediction is made from, which it now makes)
``"fourth"`` (:data:`COEFFICIENTS_FOURTH`, the first nine, fitted for the fourth round's
second pass with the paper's prediction) and ``"seventh-placement"``
(:data:`COEFFICIENTS_SEVENTH_PLACEMENT`, all thirteen, fitted for the second pass started
from the placement round's first pass, :func:`~pm3opt.detect.pipeline.placement_detector`;
the caller selects it with ``ReidentifySettings(confidence_model="seventh-placement")``).
The coefficients were fitted (``benchmarks/calibrate_confidence.py``,
maximum likelihood) on scenes of the project's own simulator with seeds not used in the
reported studies; the studies report on the project's simulator and the independent
generator how well they hold (reliability plot). The documented flag threshold is
:data:`FLAG_THRESHOLD`: an end of lower confidence is "flagged".
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from ..geometry import segment_distance_px

__all__ = [
    "COEFFICIENTS",
    "COEFFICIENTS_FIFTH_12",
    "COEFFICIENTS_FOURTH",
    "COEFFICIENTS_SELECTION",
    "COEFFICIENTS_SEVENTH_PLACEMENT",
    "CONFIDENCE_MODELS",
    "FEATURES",
    "FINAL_Z_CAP",
    "FLAG_THRESHOLD",
    "calibrated_confidence",
    "cap_above",
    "cap_by_final",
    "end_features",
    "fit_logistic",
    "normalised_distance",
]

FloatArray = NDArray[np.float64]

FEATURES = ("moved", "log_sd", "close", "short", "change", "first", "length_dev", "marker_moved", "log_snr",
            "log_fit_sd", "z_moved", "log_pred_sd", "z_final")  # fmt: skip

#: The fourth round's intercept and coefficients of the first nine features.
COEFFICIENTS_FOURTH = np.array([-0.8993, -0.0797, -0.4798, 0.0660, 0.0324, -0.1418, 0.8248, -0.3250, -0.0187, 0.5308])

#: Intercept and one coefficient per feature (order of :data:`FEATURES`), fifth round's addendum.
COEFFICIENTS = np.array([-0.0108, 0.2623, -0.5144, -0.0163, 0.0301, -0.0111, 1.4265, -0.1124, 0.0237, 0.5106, -0.3537,
                         -0.6502, -0.7650, -0.9122])  # fmt: skip

#: The fifth round's intercept and coefficients of the first twelve features (before ``z_final``).
COEFFICIENTS_FIFTH_12 = np.array([0.1140, 0.1982, -0.5872, -0.0092, 0.0233, -0.0041, 1.5039, -0.2975, 0.0895, 0.3803,
                                  -0.1496, -1.0426, -0.8045])  # fmt: skip

#: The fifth round's coefficients for the second pass without ``refit_min_confidence``
#: (fitted first): they choose the ends the second round's prediction is made from.
COEFFICIENTS_SELECTION = np.array([-0.6474, 0.1238, -0.2425, 0.0580, 0.0474, -0.0208, 1.2055, -0.3402, 0.1078, 0.6347,
                                   -0.3526, -1.3501, -0.6706])  # fmt: skip

#: The seventh round's coefficients (all thirteen features) for the second pass started from the
#: placement round's first pass (:func:`~pm3opt.detect.pipeline.placement_detector`), fitted on
#: its ends on the tuning scenes (``calibrate_confidence.py --first placement``); not a default.
COEFFICIENTS_SEVENTH_PLACEMENT = np.array([-1.0757, 0.1471, 0.4927, -0.0109, 0.0422, 0.0169, 0.3988, -0.1111, 0.0851,
                                           0.7207, -1.9958, -0.7636, -0.8514, -0.5558])  # fmt: skip

_COEFFICIENT_SETS = {"fifth": COEFFICIENTS, "fifth-12": COEFFICIENTS_FIFTH_12, "fourth": COEFFICIENTS_FOURTH,
                     "selection": COEFFICIENTS_SELECTION,
                     "seventh-placement": COEFFICIENTS_SEVENTH_PLACEMENT}  # fmt: skip

#: Named coefficient sets.
CONFIDENCE_MODELS = tuple(_COEFFICIENT_SETS)

#: Ends of confidence below this are flagged.
FLAG_THRESHOLD = 0.5

#: Ends whose ``z_final`` exceeds this are flagged (:func:`cap_by_final`); chosen on the
#: tuning scenes, where it changed none of the figures (5 of 1230 ends within 1 px lie above).
FINAL_Z_CAP = 4.0


def end_features(
    pixels: ArrayLike,
    sd_px: ArrayLike,
    predicted_px: ArrayLike,
    first_px: ArrayLike | None = None,
    first_confidence: ArrayLike | None = None,
    snr: ArrayLike | None = None,
    *,
    fit_sd_px: ArrayLike | None = None,
    predicted_sd_px: ArrayLike | None = None,
    final_px: ArrayLike | None = None,
    final_sd_px: ArrayLike | None = None,
) -> FloatArray:
    """Features of each end (module notes), shape (..., 4, 13), for arrays of shape (..., 4, 2)
    (``first_confidence`` of shape (..., 4), ``snr`` of shape (..., 2)); ``sd_px`` is the
    two-marker ridge model's sd, ``fit_sd_px`` the final one (default: ``sd_px``),
    ``predicted_sd_px`` the prediction's (default: not known), ``final_px`` and
    ``final_sd_px`` the final reconstruction's reprojection and its sd (default: not known)."""
    px = np.asarray(pixels, dtype=float)
    sd = np.asarray(sd_px, dtype=float)
    pred = np.asarray(predicted_px, dtype=float)
    moved = np.clip(np.nan_to_num(np.linalg.norm(px - pred, axis=-1), nan=10.0), 0, 10)
    log_sd = _log_max_sd(sd)
    close = np.clip(np.nan_to_num(segment_distance_px(px[..., 0:2, :], px[..., 2:4, :]), nan=10.0), 0, 10)
    length = np.linalg.norm(pred[..., [1, 3], :] - pred[..., [0, 2], :], axis=-1)
    found_length = np.linalg.norm(px[..., [1, 3], :] - px[..., [0, 2], :], axis=-1)
    length_dev = np.clip(np.nan_to_num(np.abs(found_length - length), nan=10.0), 0, 10)
    if first_px is None:
        change = np.full(moved.shape, 10.0)
    else:
        change = np.clip(np.nan_to_num(np.linalg.norm(px - np.asarray(first_px, float), axis=-1), nan=10.0), 0, 10)
    first = np.zeros(moved.shape) if first_confidence is None else np.nan_to_num(np.asarray(first_confidence, float))
    marker_moved = np.maximum(moved[..., 0::2], moved[..., 1::2])
    s = np.full(length.shape, 0.1) if snr is None else np.nan_to_num(np.asarray(snr, float), nan=0.1)
    per_marker = [np.clip(length, 0, 40), length_dev, marker_moved, np.log(np.clip(s, 0.1, 100.0))]
    short, dev, mmoved, log_snr = (np.repeat(v, 2, axis=-1) for v in per_marker)
    close4 = np.repeat(close[..., None], 4, axis=-1)
    fit_sd = sd if fit_sd_px is None else np.asarray(fit_sd_px, dtype=float)
    log_fit_sd = _log_max_sd(fit_sd)
    pred_sd = np.full(px.shape, np.nan) if predicted_sd_px is None else np.asarray(predicted_sd_px, dtype=float)
    z_moved = normalised_distance(px, pred, pred_sd, fit_sd)
    if final_px is None or final_sd_px is None:
        z_final = np.full(moved.shape, 10.0)
    else:
        z_final = normalised_distance(px, np.asarray(final_px, float), np.asarray(final_sd_px, float), fit_sd)
    log_pred_sd = _log_max_sd(pred_sd)
    return np.stack([moved, log_sd, close4, short, change, first, dev, mmoved, log_snr, log_fit_sd, z_moved,
                     log_pred_sd, z_final], axis=-1)  # fmt: skip


def uses_final(model: str) -> bool:
    """Whether the coefficients of ``model`` (:data:`CONFIDENCE_MODELS`) use the ``z_final``
    feature, i.e. need the final reconstruction."""
    return bool(_COEFFICIENT_SETS[model].size - 1 > FEATURES.index("z_final"))


def _log_max_sd(sd: FloatArray) -> FloatArray:
    """``log`` of the larger sd over col and row, clipped to [0.01, 10] px (10 where not known)."""
    return np.log(np.clip(np.nan_to_num(np.max(sd, axis=-1), nan=10.0, posinf=10.0), 0.01, 10.0))


def normalised_distance(px: FloatArray, ref: FloatArray, ref_sd: FloatArray, sd: FloatArray) -> FloatArray:
    """The larger over col and row of ``|px - ref| / sqrt(ref_sd^2 + sd^2)``, clipped at 10
    (10 where not known; an unknown ``sd`` counts as 10 px)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.max(np.abs(px - ref) / np.sqrt(ref_sd**2 + np.nan_to_num(sd, nan=10.0) ** 2), axis=-1)
    return np.clip(np.nan_to_num(z, nan=10.0, posinf=10.0), 0, 10)


def calibrated_confidence(
    features: ArrayLike, coefficients: ArrayLike | None = None, *, model: str = "fifth"
) -> FloatArray:
    """The logistic confidence (module notes) of features of shape (..., 13); the
    coefficients given, or those of ``model`` (:data:`CONFIDENCE_MODELS`). Coefficients
    for fewer features use the first ones."""
    if coefficients is None:
        if model not in CONFIDENCE_MODELS:
            raise InputError(f"unknown confidence model {model!r}; choose one of {', '.join(CONFIDENCE_MODELS)}")
        coefficients = _COEFFICIENT_SETS[model]
    c = np.asarray(coefficients, dtype=float)
    f = np.asarray(features, dtype=float)
    z = c[0] + f[..., : c.size - 1] @ c[1:]
    return np.asarray(1.0 / (1.0 + np.exp(-np.clip(z, -50, 50))), dtype=float)


def cap_by_final(confidence: ArrayLike, features: ArrayLike, z_cap: float = FINAL_Z_CAP) -> FloatArray:
    """``confidence`` with the ends whose ``z_final`` feature (of ``features``, shape (..., 13),
    the final reconstruction known) exceeds ``z_cap`` lowered below :data:`FLAG_THRESHOLD`."""
    return cap_above(confidence, np.asarray(features, dtype=float)[..., FEATURES.index("z_final")], z_cap)


def cap_above(confidence: ArrayLike, z: ArrayLike, z_cap: float) -> FloatArray:
    """``confidence`` with the ends whose normalised distance ``z`` (same shape) exceeds ``z_cap``
    lowered below :data:`FLAG_THRESHOLD` (NaN ``z``: unchanged); the caps of the final
    reconstruction (:func:`cap_by_final`) and of the leave-out check
    (:func:`pm3opt.detect.tracking.leave_out_check`)."""
    c = np.array(confidence, dtype=float)
    with np.errstate(invalid="ignore"):
        far = np.asarray(z, dtype=float) > z_cap
    c[far] = np.minimum(c[far], 0.99 * FLAG_THRESHOLD)
    return c


def fit_logistic(features: ArrayLike, within: ArrayLike, ridge: float = 1e-3) -> FloatArray:
    """Maximum-likelihood coefficients (intercept first) of the logistic model, with a small
    ridge penalty; ``features`` (M, F), ``within`` (M,) bool."""
    from scipy.optimize import minimize

    f = np.asarray(features, dtype=float)
    y = np.asarray(within, dtype=float)
    design = np.column_stack([np.ones(len(f)), f])

    def loss(c: FloatArray) -> tuple[float, FloatArray]:
        z = design @ c
        p = 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))
        value = float(np.sum(np.logaddexp(0.0, z) - y * z) + ridge * c[1:] @ c[1:])
        grad = design.T @ (p - y) + 2 * ridge * np.r_[0.0, c[1:]]
        return value, grad

    sol = minimize(loss, np.zeros(design.shape[1]), jac=True, method="L-BFGS-B")
    return np.asarray(sol.x, dtype=float)
