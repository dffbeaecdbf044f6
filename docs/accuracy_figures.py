"""Figures of docs/accuracy.md: the per-frame bound against the kV angle, and poses with 2-sd bands.

Run from the repository root: ``python docs/accuracy_figures.py`` (writes docs/studies/*.png).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pm3opt.bound import pose_bound
from pm3opt.figures import plot_bound, plot_poses
from pm3opt.geometry import Geometry
from pm3opt.simulate import simulate
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM
from pm3opt.statistical import fit_model

OUT = Path(__file__).resolve().parent / "studies"


def main() -> None:
    phi = np.arange(0.0, 360.0, 2.0)
    n = phi.size
    rotations = np.broadcast_to(np.eye(3), (n, 3, 3))
    bounds = {
        "0.3 px": pose_bound(Geometry(), TWO_MARKER_REFERENCE_MM, rotations, np.zeros((n, 3)), phi, 0.3),
        "1 px": pose_bound(Geometry(), TWO_MARKER_REFERENCE_MM, rotations, np.zeros((n, 3)), phi, 1.0),
    }
    plot_bound(OUT / "bound-two-markers.png", phi, bounds, title="Per-frame CRB, two 10 mm markers")
    sim = simulate("TRM", noise_mm=0.388, seed=2024)
    fit = fit_model(sim.problem, "statistical")
    plot_poses(
        OUT / "poses-statistical.png", sim.problem.time_s, fit.result.translations_mm, fit.result.rotations,
        fit.pose_sd, truth=(sim.truth_rotations, sim.truth_translations_mm),
        title="TRM, 2D noise 0.388 mm: statistical model, estimate and ±2 sd",
    )  # fmt: skip


if __name__ == "__main__":
    main()
