"""The paper's Fig. 3 panels for one projection: ROI, Laplacian, orientation map,
groups and endpoints (matplotlib, Agg backend, written atomically)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_identification"]


def plot_identification(path: str | Path, detection: Any, title: str | None = None) -> Path:
    """Save the five panels (a)-(e) of the identification of one frame as one PNG.

    Parameters
    ----------
    path : str or Path
    detection : FrameDetection
        Computed with ``keep_diagnostics=True``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..figures import finish_figure

    d = detection.diagnostics
    if not d:
        raise ValueError("the detection was computed without keep_diagnostics=True")
    row0, col0 = d["origin"]
    h, w = d["mask"].shape
    extent = (col0 - 0.5, col0 + w - 0.5, row0 + h - 0.5, row0 - 0.5)
    fig, axes = plt.subplots(1, 5, figsize=(20, 4.6), constrained_layout=True)
    roi = np.where(d["mask"], d["roi"].astype(float), np.nan)
    axes[0].imshow(roi, cmap="gray", extent=extent)
    axes[0].set_title("(a) ROI")
    lap = d["laplacian"]
    limit = float(np.percentile(np.abs(lap[d["mask"]]), 99.5)) if d["mask"].any() else 1.0
    axes[1].imshow(lap, cmap="gray", vmin=-limit, vmax=limit, extent=extent)
    axes[1].set_title("(b) Laplacian (-∇² of -log I)")
    n_orient = int(d["orientation"].max()) + 1 if d["orientation"].size else 8
    n_orient = max(n_orient, 8)
    angles = np.where(d["mask"], d["orientation"].astype(float) * 180.0 / n_orient, np.nan)
    im = axes[2].imshow(angles, cmap="twilight", vmin=0, vmax=180, extent=extent)
    fig.colorbar(im, ax=axes[2], shrink=0.8, label="template orientation (deg)")
    axes[2].set_title("(c) orientation map")
    labels = d["labels"].astype(float)
    shown = np.where(labels > 0, labels, np.nan)
    axes[3].imshow(np.where(d["mask"], 0.0, np.nan), cmap="gray", vmin=0, vmax=1, extent=extent)
    axes[3].imshow(shown, cmap="tab20", extent=extent, interpolation="nearest")
    for gid in d["selected"]:
        rr, cc = np.nonzero(d["labels"] == gid)
        axes[3].plot(cc + col0, rr + row0, "s", ms=2, mfc="none", mec="red", mew=0.6)
    axes[3].set_title(f"(d) groups (threshold {detection.threshold:.3g}; selected in red)")
    axes[4].imshow(roi, cmap="gray", extent=extent)
    for j, fit in enumerate(d["fits"]):
        if fit is not None:
            axes[4].plot(fit.endpoints_px[:, 0], fit.endpoints_px[:, 1], "-", color="yellow", lw=0.8)
            axes[4].plot(detection.pixels[2 * j : 2 * j + 2, 0], detection.pixels[2 * j : 2 * j + 2, 1], "o",
                         ms=5, mfc="none", mec="red", mew=1.2)  # fmt: skip
            for i in (2 * j, 2 * j + 1):
                axes[4].annotate(str(i), detection.pixels[i], color="red", xytext=(4, 4), textcoords="offset points")
    for c in d["centres_px"]:
        axes[4].add_patch(plt.Circle((c[0], c[1]), d["radius_px"], fill=False, color="cyan", lw=0.6))
    axes[4].set_title("(e) endpoints (red), predicted ROI (cyan)")
    for ax in axes:
        ax.set_xlabel("column (px)")
    axes[0].set_ylabel("row (px)")
    return finish_figure(fig, path, title)
