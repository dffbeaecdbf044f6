"""Motion generators of the paper's simulation protocol.

- Translations: a Lujan breathing model, or a real liver trace shipped with the package.
- Rotations: a triangle oscillation in fixed angle steps (the paper's "2 deg interval,
  14 deg amplitude"), about one axis or all three.
"""

from __future__ import annotations

from importlib import resources

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from ..so3 import matrix_from_angles_deg

__all__ = ["liver_trace_mm", "lujan_breathing_mm", "oscillation_angles_deg", "rotations_from_angles"]

FloatArray = NDArray[np.float64]

#: Peak-to-peak range of the paper's breathing trace, (lr, ap, si) mm.
PAPER_RANGE_MM = (3.5, 7.0, 8.0)


def lujan_breathing_mm(
    time_s: ArrayLike,
    range_mm: ArrayLike = PAPER_RANGE_MM,
    period_s: float = 4.0,
    power: int = 2,
    phase_s: ArrayLike = (0.3, 0.0, 0.0),
) -> FloatArray:
    """Lujan's breathing model per axis, shape (N, 3).

    ``z(t) = b (1/2 - cos^(2 power)(pi (t + phase) / period))`` with ``b`` the peak-to-peak
    range, so each axis spans ``[-b/2, b/2]`` around its mean; exhale (the cos^2n peak)
    is the longer, flatter part of the cycle, as in real breathing.

    References
    ----------
    .. [1] A. E. Lujan, E. W. Larsen, J. M. Balter, R. K. Ten Haken, "A method for
           incorporating organ motion due to breathing into 3D dose calculations",
           Med. Phys. 26(5), 715-720 (1999).
    """
    t = np.asarray(time_s, dtype=float)[:, None]
    b = np.asarray(range_mm, dtype=float)[None, :]
    phase = np.asarray(phase_s, dtype=float)[None, :]
    return b * (0.5 - np.cos(np.pi * (t + phase) / period_s) ** (2 * power))


def liver_trace_mm(time_s: ArrayLike, range_mm: ArrayLike | None = None) -> FloatArray:
    """The built-in real liver trace (KIM-QA robot trace ``LargeSI70s``) at the given times.

    Linear interpolation, periodic continuation beyond the trace's end, mean removed.
    With ``range_mm``, each axis is scaled to that peak-to-peak range.

    Returns
    -------
    translations_mm : ndarray, shape (N, 3), axes (lr, ap, si)
    """
    text = resources.files("pm3opt.data").joinpath("LiverTraj_LargeSI70s_robot.txt").read_text()
    table = np.loadtxt(text.splitlines())
    t_trace = table[:, 0]
    # Trace columns: t, x (IEC +x, patient left), y (IEC +y, superior), z (IEC +z, anterior).
    lr_ap_si = table[:, [1, 3, 2]]
    lr_ap_si = lr_ap_si - lr_ap_si.mean(axis=0)
    duration = t_trace[-1] - t_trace[0]
    t = (np.asarray(time_s, dtype=float) - t_trace[0]) % duration + t_trace[0]
    out = np.stack([np.interp(t, t_trace, lr_ap_si[:, a]) for a in range(3)], axis=1)
    if range_mm is not None:
        span = np.ptp(lr_ap_si, axis=0)
        out = out * (np.asarray(range_mm, dtype=float) / np.where(span > 0, span, 1.0))
    return out


def oscillation_angles_deg(n_frames: int, amplitude_deg: ArrayLike, steps_per_quarter: int = 7) -> FloatArray:
    """Triangle oscillation of rotation angles about (lr, ap, si), shape (N, 3).

    Each axis rises from 0 to its amplitude in ``steps_per_quarter`` equal steps, falls to
    minus the amplitude and returns (period ``4 steps_per_quarter`` frames). With the
    default 7 steps, an amplitude of 14 deg moves in the paper's 2 deg steps.
    """
    amplitude = np.asarray(amplitude_deg, dtype=float)
    if amplitude.shape != (3,):
        raise InputError(f"Expected amplitude_deg of shape (3,), got {amplitude.shape}")
    s = (np.arange(n_frames) / steps_per_quarter) % 4.0
    wave = np.where(s <= 1, s, np.where(s <= 3, 2 - s, s - 4))
    return wave[:, None] * amplitude[None, :]


def rotations_from_angles(angles_deg: ArrayLike) -> FloatArray:
    """``R = Rz(si) Ry(ap) Rx(lr)`` from contract angles, shape (N, 3) -> (N, 3, 3)."""
    return matrix_from_angles_deg(angles_deg)
