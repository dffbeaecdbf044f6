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
  model (clipped to [0.1, 100]; 0.1 where not known).

The coefficients :data:`COEFFICIENTS` were fitted (``benchmarks/calibrate_confidence.py``,
maximum likelihood) on scenes of the project's own simulator with seeds not used in the
reported studies; the studies report on the project's simulator and the independent
generator how well they hold (reliability plot). The documented flag threshold is
:data:`FLAG_THRESHOLD`: an end of lower confidence is "flagged".
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..geometry import segment_distance_px

__all__ = ["COEFFICIENTS", "FEATURES", "FLAG_THRESHOLD", "calibrated_confidence", "end_features", "fit_logistic"]

FloatArray = NDArray[np.float64]

FEATURES = ("moved", "log_sd", "close", "short", "change", "first", "length_dev", "marker_moved", "log_snr")

#: Intercept and one coefficient per feature (order of :data:`FEATURES`).
COEFFICIENTS = np.array([-0.8993, -0.0797, -0.4798, 0.0660, 0.0324, -0.1418, 0.8248, -0.3250, -0.0187, 0.5308])

#: Ends of confidence below this are flagged.
FLAG_THRESHOLD = 0.5


def end_features(
    pixels: ArrayLike,
    sd_px: ArrayLike,
    predicted_px: ArrayLike,
    first_px: ArrayLike | None = None,
    first_confidence: ArrayLike | None = None,
    snr: ArrayLike | None = None,
) -> FloatArray:
    """Features of each end (module notes), shape (..., 4, 9), for arrays of shape (..., 4, 2)
    (``first_confidence`` of shape (..., 4), ``snr`` of shape (..., 2))."""
    px = np.asarray(pixels, dtype=float)
    sd = np.asarray(sd_px, dtype=float)
    pred = np.asarray(predicted_px, dtype=float)
    moved = np.clip(np.nan_to_num(np.linalg.norm(px - pred, axis=-1), nan=10.0), 0, 10)
    log_sd = np.log(np.clip(np.nan_to_num(np.max(sd, axis=-1), nan=10.0, posinf=10.0), 0.01, 10.0))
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
    return np.stack([moved, log_sd, close4, short, change, first, dev, mmoved, log_snr], axis=-1)


def calibrated_confidence(features: ArrayLike, coefficients: ArrayLike | None = None) -> FloatArray:
    """The logistic confidence (module notes) of features of shape (..., 9)."""
    c = COEFFICIENTS if coefficients is None else np.asarray(coefficients, dtype=float)
    f = np.asarray(features, dtype=float)
    z = c[0] + f @ c[1:]
    return np.asarray(1.0 / (1.0 + np.exp(-np.clip(z, -50, 50))), dtype=float)


def fit_logistic(features: ArrayLike, within: ArrayLike, ridge: float = 1e-3) -> FloatArray:
    """Maximum-likelihood coefficients (intercept first) of the logistic model, with a small
    ridge penalty; ``features`` (M, 9), ``within`` (M,) bool."""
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
