"""Figures: reconstructed against true trajectories (the paper's Fig. 5 layout)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

AXES = ("LR", "AP", "SI")


def plot_trajectories(
    path: str | Path,
    time_s: ArrayLike,
    estimate_mm: ArrayLike,
    truth_mm: ArrayLike,
    point: int = 0,
    title: str | None = None,
) -> Path:
    """Save a 2 x 3 figure: top row the trajectories of one point per axis (reconstructed
    and true), bottom row the errors (reconstructed minus true).

    Parameters
    ----------
    path : str or Path
        PNG (or any format matplotlib writes) to create.
    time_s : array_like, shape (N,)
    estimate_mm, truth_mm : array_like, shape (N, n, 3)
    point : int
        Which point to show.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(time_s, dtype=float)
    est = np.asarray(estimate_mm, dtype=float)[:, point]
    tru = np.asarray(truth_mm, dtype=float)[:, point]
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True, constrained_layout=True)
    for a, name in enumerate(AXES):
        top, bottom = axes[0, a], axes[1, a]
        top.plot(t, tru[:, a], "k-", lw=1.5, label="truth")
        top.plot(t, est[:, a], "o--", color="tab:red", ms=3, lw=1, label="6-DoF PM3")
        top.set_title(f"(a{a + 1}) {name}")
        top.set_ylabel(f"{name} position (mm)")
        bottom.plot(t, est[:, a] - tru[:, a], "o-", color="tab:blue", ms=3, lw=1)
        bottom.axhline(0.0, color="0.5", lw=0.8)
        bottom.set_xlabel("time (s)")
        bottom.set_ylabel(f"{name} error (mm)")
    axes[0, 0].legend(loc="best")
    return finish_figure(fig, path, title)


def plot_poses(
    path: str | Path,
    time_s: ArrayLike,
    translations_mm: ArrayLike,
    rotations: ArrayLike,
    pose_sd: ArrayLike | None = None,
    truth: tuple[ArrayLike, ArrayLike] | None = None,
    title: str | None = None,
) -> Path:
    """Save a 2 x 3 figure of the pose: translations (top) and contract angles (bottom) against time,
    with +-2 sd bands where ``pose_sd`` (N, 6; contract column order) is given and the truth
    ``(rotations, translations)`` as black lines where known.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .rigid import angles_deg_from_matrix

    t = np.asarray(time_s, dtype=float)
    values = np.concatenate([np.asarray(translations_mm, float), angles_deg_from_matrix(rotations)], axis=1)
    sd = None if pose_sd is None else np.asarray(pose_sd, dtype=float)
    true_values = None
    if truth is not None:
        true_values = np.concatenate([np.asarray(truth[1], float), angles_deg_from_matrix(truth[0])], axis=1)
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True, constrained_layout=True)
    labels = [f"T {a} (mm)" for a in AXES] + [f"rotation about {a} (deg)" for a in AXES]
    for j, ax in enumerate(axes.ravel()):
        if sd is not None:
            ax.fill_between(t, values[:, j] - 2 * sd[:, j], values[:, j] + 2 * sd[:, j], color="tab:red", alpha=0.2,
                            lw=0, label="±2 sd")  # fmt: skip
        if true_values is not None:
            ax.plot(t, true_values[:, j], "k-", lw=1.2, label="truth")
        ax.plot(t, values[:, j], "o-", color="tab:red", ms=2.5, lw=0.8, label="estimate")
        ax.set_ylabel(labels[j])
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(loc="best", fontsize=8)
    return finish_figure(fig, path, title)


def plot_bound(path: str | Path, kv_source_deg: ArrayLike, bounds: dict[str, Any], title: str | None = None) -> Path:
    """Save a 1 x 3 figure of per-frame bounds (:class:`~pm3opt.bound.PoseBound` by name) against the
    kV source angle: the rotation per axis and in 3D, the translation along the beam, and across it (si)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phi = np.asarray(kv_source_deg, dtype=float) % 360.0
    order = np.argsort(phi)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
    for (name, b), marker in zip(bounds.items(), ("o", "x")):
        dots = {"marker": marker, "ms": 3, "ls": "none"}
        axes[0].plot(phi[order], b.rotation_3d_deg[order], color="k", label=f"{name}: 3D", **dots)
        for j, (axis, colour) in enumerate(zip(AXES, ("tab:red", "tab:green", "tab:blue"))):
            axes[0].plot(phi[order], b.sd[order, j], color=colour, label=f"{name}: about {axis}", **dots)
        axes[1].plot(phi[order], b.along_beam_mm[order], color="k", label=name, **dots)
        axes[2].plot(phi[order], b.sd[order, 5], color="k", label=name, **dots)
    axes[0].set_ylabel("rotation sd (deg)")
    axes[1].set_ylabel("translation sd along the beam (mm)")
    axes[2].set_ylabel("translation sd along si (mm)")
    for ax in axes:
        ax.set_xlabel("kV source angle (deg)")
        ax.set_xlim(0, 360)
        ax.legend(fontsize=7)
    return finish_figure(fig, path, title)


def finish_figure(fig: object, path: str | Path, title: str | None = None) -> Path:
    """Give a matplotlib figure its title (if any), save it atomically (:func:`save_figure`),
    close it and return the path."""
    import matplotlib.pyplot as plt

    if title:
        fig.suptitle(title)  # type: ignore[attr-defined]
    path = Path(path)
    save_figure(fig, path)
    plt.close(fig)  # type: ignore[arg-type]
    return path


def save_figure(fig: object, path: Path, dpi: int = 120) -> None:
    """Save a matplotlib figure atomically (temporary file, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=dpi)  # type: ignore[attr-defined]
    tmp.replace(path)
