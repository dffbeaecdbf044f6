"""The report's figures: Figs. 5-7 of the paper and the parameter-study heatmaps.

Figs. 5 and 7 use :func:`pm3opt.figures.plot_trajectories` (trajectories of one point and
their errors); Fig. 6 shows translations and rotation angles against the truth. The
arrays come from the rows of the cases run with ``keep_arrays``; the truth is simulated
again from the case (the simulation is a pure function of the case).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..figures import finish_figure, plot_trajectories
from ..simulate import simulate
from ..so3 import angles_deg_from_matrix
from .cases import case_from_row

__all__ = ["arrays_from_row", "plot_heatmaps", "plot_poses", "plot_study_figures"]

AXES = ("LR", "AP", "SI")


def arrays_from_row(row: Any) -> dict[str, np.ndarray]:
    """Reshape the kept arrays of a result row: ``points_mm`` (N, n, 3), ``rotations`` (N, 3, 3),
    ``translations_mm`` (N, 3)."""
    n_frames, n_points = int(row["n_frames"]), int(row["n_points"])
    return {
        "points_mm": np.asarray(row["points_mm"], float).reshape(n_frames, n_points, 3),
        "rotations": np.asarray(row["rotations"], float).reshape(n_frames, 3, 3),
        "translations_mm": np.asarray(row["translations_mm"], float).reshape(n_frames, 3),
    }


def plot_poses(
    path: str | Path,
    time_s: np.ndarray,
    translations_mm: np.ndarray,
    rotations: np.ndarray,
    truth_translations_mm: np.ndarray,
    truth_rotations: np.ndarray,
    title: str | None = None,
) -> Path:
    """Save a 2 x 3 figure (the paper's Fig. 6): translation (top) and rotation angle (bottom)
    per axis, reconstructed against the truth.

    Parameters
    ----------
    time_s : ndarray, shape (N,)
    translations_mm, truth_translations_mm : ndarray, shape (N, 3)
    rotations, truth_rotations : ndarray, shape (N, 3, 3)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    angles, truth_angles = angles_deg_from_matrix(rotations), angles_deg_from_matrix(truth_rotations)
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True, constrained_layout=True)
    for a, name in enumerate(AXES):
        for r, (est, tru, unit) in enumerate(
            ((translations_mm, truth_translations_mm, "translation (mm)"), (angles, truth_angles, "angle (deg)"))
        ):
            ax = axes[r, a]
            ax.plot(time_s, tru[:, a], "k-", lw=1.5, label="truth")
            ax.plot(time_s, est[:, a], "o--", color="tab:red", ms=3, lw=1, label="6-DoF PM3")
            ax.set_ylabel(f"{name} {unit}")
            ax.set_title(f"({'ab'[r]}{a + 1}) {name}")
        axes[1, a].set_xlabel("time (s)")
    axes[0, 0].legend(loc="best")
    return finish_figure(fig, path, title)


def plot_study_figures(rows: Any, out_dir: Path, reading: str) -> list[Path]:
    """Figs. 5-7 for one reading of the weights, from the rows that kept their arrays."""
    keep = rows[(rows["keep_arrays"].astype(bool)) & (rows["reading"] == reading) & (rows["status"] != "failed")]
    paths = []
    for _, row in keep.iterrows():
        case = case_from_row(row.to_dict())
        sim = simulate(case.scenario, noise_mm=case.noise_mm, seed=case.seed)
        arrays = arrays_from_row(row)
        label = f"{case.scenario}, noise {case.noise_mm:g} mm, weights {reading}, {case.solver}"
        if case.study == "simulation-I":
            paths.append(plot_trajectories(out_dir / f"fig5-{reading}.png", sim.problem.time_s, arrays["points_mm"],
                                           sim.truth_points_mm, title=f"Fig. 5: {label}"))  # fmt: skip
        elif case.study == "simulation-II":
            paths.append(plot_poses(out_dir / f"fig6-{reading}.png", sim.problem.time_s, arrays["translations_mm"],
                                    arrays["rotations"], sim.truth_translations_mm, sim.truth_rotations,
                                    title=f"Fig. 6: {label}"))  # fmt: skip
        elif case.study == "simulation-III":
            paths.append(plot_trajectories(out_dir / f"fig7-{reading}.png", sim.problem.time_s, arrays["points_mm"],
                                           sim.truth_points_mm, title=f"Fig. 7: {label}"))  # fmt: skip
    return sorted(paths)


HEATMAP_METRICS = (("rms_3d_mm", "3D RMS (mm)"), ("iterations", "iterations"), ("seconds", "time (s)"))


def plot_heatmaps(per_setting: Any, out_dir: Path) -> list[Path]:
    """One figure per start and metric: a w_t x w_r heatmap (log10 colour) per epsilon.

    Parameters
    ----------
    per_setting : DataFrame
        From :func:`pm3opt.studies.tables.parameter_summary`: ``initial``,
        ``temporal_weight``, ``rigid_weight``, ``tol`` and the metrics (means over arcs).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: list[Path] = []
    if per_setting.empty:
        return paths
    weights_t = np.sort(per_setting["temporal_weight"].unique())
    weights_r = np.sort(per_setting["rigid_weight"].unique())
    tols = np.sort(per_setting["tol"].unique())
    for start in sorted(per_setting["initial"].unique()):
        sub = per_setting[per_setting["initial"] == start]
        for metric, label in HEATMAP_METRICS:
            columns = min(4, len(tols))
            rows_n = int(np.ceil(len(tols) / columns))
            fig, axes = plt.subplots(rows_n, columns, figsize=(3.6 * columns, 3.2 * rows_n),
                                     squeeze=False, constrained_layout=True)  # fmt: skip
            values = np.log10(np.maximum(sub[metric].to_numpy(float), 1e-12))
            vmin, vmax = float(np.min(values)), float(np.max(values))
            image = None
            for index, tol in enumerate(tols):
                ax = axes[index // columns, index % columns]
                grid = np.full((len(weights_t), len(weights_r)), np.nan)
                part = sub[sub["tol"] == tol]
                for _, r in part.iterrows():
                    i = int(np.searchsorted(weights_t, r["temporal_weight"]))
                    j = int(np.searchsorted(weights_r, r["rigid_weight"]))
                    grid[i, j] = np.log10(max(float(r[metric]), 1e-12))
                image = ax.imshow(grid, origin="lower", vmin=vmin, vmax=vmax, cmap="viridis", aspect="auto")
                ax.set_xticks(range(len(weights_r)), [f"{np.log10(w):.0f}" for w in weights_r], fontsize=7)
                ax.set_yticks(range(len(weights_t)), [f"{np.log10(w):.0f}" for w in weights_t], fontsize=7)
                ax.set_xlabel("log10 rigid weight w_r")
                ax.set_ylabel("log10 temporal weight w_t")
                ax.set_title(f"epsilon = {tol:g}")
            for index in range(len(tols), rows_n * columns):
                axes[index // columns, index % columns].set_visible(False)
            if image is not None:
                fig.colorbar(image, ax=axes, label=f"log10 {label}", shrink=0.8)
            path = out_dir / f"parameters-{start}-{metric}.png"
            paths.append(finish_figure(fig, path, f"parameter study, start {start}: {label}"))
    return paths
