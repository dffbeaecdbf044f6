"""The paper's published results (Tables 2 and 3), as data, to set beside ours.

Source: the seed paper of this project, "6-DoF PM3" (liver tumour translation and
rotation from kV projections of two linear markers), Section 3.2.1 (simulation studies),
Table 2 ("RMS errors, 3D RMS error and percentage of time for motion errors exceeding 1.0
and 3.0 mm") and Table 3 ("Mean and standard deviation of rotational angle errors").
Only the simulation rows are kept (the phantom rows need the phantom's images).

Notes on the transcription, where the table and the text disagree or the table is blank:

- Simulation I, RM rows: the table gives one exceedance column ("0.0"); the text says "no
  reconstructed marker position with error exceeding 0.5 mm", so both percentages are 0.
- Simulation III: the SI RMS printed as "1e03" is read as 1e-3 mm (the 3D RMS is 0.1 mm).
- The text gives more digits for some 3D RMS values: TM (Simulation I) 0.465 mm,
  Simulation II 1.612 mm (sigma 0.22) and 1.672 mm (sigma 0.776), Simulation III 0.115 mm;
  and rotation errors (0.65 ± 0.43, 0.49 ± 0.37, 0.59 ± 0.37) deg at sigma 0.22 and
  (2.51 ± 1.89, 1.90 ± 1.19, 1.93 ± 1.43) deg at sigma 0.776. Those digits are used here.
- Simulation I, Table 3: "< 1e-3" deg for all motion types, kept as an upper bound.
- The Simulation II rotation errors are all positive although the noise is zero-mean, and
  their std/mean ratio (0.6-0.8) is that of a half-normal distribution, so we read them
  as mean ± std of the absolute angle error (see ``ROTATION_ERROR_READING``).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "PAPER_PARAMETERS",
    "ROTATION_ERROR_READING",
    "TABLE2",
    "TABLE3",
    "TABLE3_SIMULATION_I_BOUND_DEG",
    "PaperRow",
]


@dataclass(frozen=True)
class PaperRow:
    """One row of the paper's tables, keyed by the case that reproduces it.

    Attributes
    ----------
    study : str
        ``"simulation-I"``, ``"simulation-II"`` or ``"simulation-III"``.
    scenario : str
        Scenario name in :data:`pm3opt.simulate.SCENARIOS`.
    noise_mm : float
        Standard deviation of the 2D noise.
    label : str
        The row's label in the paper's layout.
    values : dict
        Metric name (as in :func:`pm3opt.metrics.trajectory_errors`) to the paper's value;
        ``None`` where the paper gives none.
    """

    study: str
    scenario: str
    noise_mm: float
    label: str
    values: dict[str, float | None]


def _t2(
    lr: float, ap: float, si: float, d3: float, over1: float | None, over3: float | None
) -> dict[str, float | None]:
    return {
        "rms_lr_mm": lr, "rms_ap_mm": ap, "rms_si_mm": si, "rms_3d_mm": d3,
        "pct_over_1.0mm": over1, "pct_over_3.0mm": over3,
    }  # fmt: skip


#: Table 2, simulation rows, in the paper's order.
TABLE2: tuple[PaperRow, ...] = (
    PaperRow("simulation-I", "TM", 0.0, "TM [3.5, 7, 8] mm", _t2(0.3, 0.3, 0.00, 0.465, 5.0, 0.0)),
    PaperRow("simulation-I", "RM-ap", 0.0, "RM AP 28°", _t2(6.9e-3, 3.8e-3, 8.0e-6, 7.8e-3, 0.0, 0.0)),
    PaperRow("simulation-I", "RM-si", 0.0, "RM SI 28°", _t2(7.4e-3, 5.3e-3, 1.1e-5, 9.1e-3, 0.0, 0.0)),
    PaperRow("simulation-I", "TRM-ap", 0.0, "TRM [3.5, 7, 8] mm, AP 28°", _t2(0.3, 0.3, 0.0, 0.5, 5.0, None)),
    PaperRow("simulation-I", "TRM-si", 0.0, "TRM [3.5, 7, 8] mm, SI 28°", _t2(0.3, 0.3, 0.0, 0.5, 5.0, None)),
    PaperRow("simulation-I", "TRM", 0.0, "TRM [3.5, 7, 8] mm, [24°, 20°, 40°]", _t2(0.3, 0.3, 0.0, 0.5, 5.0, None)),
    PaperRow("simulation-II", "TRM", 0.22, "TRM, 2D noise σ 0.22 mm", _t2(1.1, 1.2, 0.1, 1.612, 54.0, 10.0)),
    PaperRow("simulation-II", "TRM", 0.44, "TRM, 2D noise σ 0.44 mm", _t2(1.1, 1.2, 0.1, 1.7, 53.0, 7.5)),
    PaperRow("simulation-II", "TRM", 0.388, "TRM, 2D noise σ 0.388 mm", _t2(1.1, 1.2, 0.2, 1.6, 56.0, 7.5)),
    PaperRow("simulation-II", "TRM", 0.776, "TRM, 2D noise σ 0.776 mm", _t2(1.1, 1.3, 0.2, 1.672, 51.0, 12.0)),
    PaperRow("simulation-III", "TM-0.3s", 0.0, "TM [1, 6, 8] mm, 0.3 s interval", _t2(0.1, 0.1, 1e-3, 0.115, 0.0, 0.0)),
)


def _t3(lr: tuple[float, float], ap: tuple[float, float], si: tuple[float, float]) -> dict[str, float | None]:
    return {
        "rot_lr_abs_mean_deg": lr[0], "rot_lr_abs_std_deg": lr[1],
        "rot_ap_abs_mean_deg": ap[0], "rot_ap_abs_std_deg": ap[1],
        "rot_si_abs_mean_deg": si[0], "rot_si_abs_std_deg": si[1],
    }  # fmt: skip


#: Table 3, Simulation II rows (mean ± std of the angle errors, degrees), paper's order.
TABLE3: tuple[PaperRow, ...] = (
    PaperRow("simulation-II", "TRM", 0.22, "TRM, 2D noise σ 0.22 mm", _t3((0.65, 0.43), (0.49, 0.37), (0.59, 0.37))),
    PaperRow("simulation-II", "TRM", 0.44, "TRM, 2D noise σ 0.44 mm", _t3((1.1, 0.9), (1.1, 0.7), (1.1, 0.6))),
    PaperRow("simulation-II", "TRM", 0.388, "TRM, 2D noise σ 0.388 mm", _t3((1.1, 0.7), (1.2, 0.7), (0.9, 0.7))),
    PaperRow("simulation-II", "TRM", 0.776, "TRM, 2D noise σ 0.776 mm", _t3((2.51, 1.89), (1.90, 1.19), (1.93, 1.43))),
)

#: Table 3, Simulation I: every angle error below this bound (degrees), all motion types.
TABLE3_SIMULATION_I_BOUND_DEG = 1e-3

#: How we read the paper's rotation-error statistics (see the module notes).
ROTATION_ERROR_READING = "mean ± std over frames of |estimated angle - true angle|, averaged over runs"

#: The paper's reported best setting (Section 3.3): alpha = 1, beta = 1e-6, epsilon = 5e-7,
#: from the PM3 start; which weight is alpha is the weights question (docs: formulation, "The weights question").
PAPER_PARAMETERS = {"alpha": 1.0, "beta": 1e-6, "epsilon": 5e-7, "initial": "pm3"}
