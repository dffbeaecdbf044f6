"""Figures: reconstructed against true trajectories (the paper's Fig. 5 layout)."""

from __future__ import annotations

from pathlib import Path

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
