"""The coordinate figures of the documentation, computed from :class:`pm3opt.geometry.Geometry`.

Nothing here is drawn by hand: sources, detector centres, detector edges, the ``e_u``
axis and the projected test points all come from the package's geometry functions, so
the pictures change if the conventions in the code change. The docs build calls
:func:`transverse_png` and :func:`detector_png` (see ``hooks.py``); running this file
writes both PNGs into the current folder::

    python docs/figures.py
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from pm3opt.geometry import Geometry

#: Gantry angles of the transverse panels; with the default ``kv_offset_deg = 90`` their kV
#: source angles are 0, 90, 180 and 300 deg.
GANTRY_DEG = (270.0, 0.0, 90.0, 210.0)
#: Test points of the detector view: 50 mm along each patient axis from the isocentre.
TEST_POINTS_MM = {"+lr": (50.0, 0.0, 0.0), "+ap": (0.0, 50.0, 0.0), "+si": (0.0, 0.0, 50.0)}
AXIS_COLOURS = {"+lr": "tab:red", "+ap": "tab:green", "+si": "tab:blue"}


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def detector_edges_mm(geometry: Geometry, phi_deg: float) -> np.ndarray:
    """3D positions of the detector's first and last pixel column on the central row, shape (2, 3)."""
    pixels = np.array([[-0.5, geometry.center_row], [geometry.columns - 0.5, geometry.center_row]])
    uv = geometry.pixels_to_detector_mm(pixels)
    return geometry.detector_point_mm(uv, phi_deg)


def transverse_figure(geometry: Geometry | None = None, gantry_deg: tuple[float, ...] = GANTRY_DEG) -> Any:
    """Source, isocentre, detector and ``e_u`` in the transverse (lr, ap) plane, one panel per angle.

    The view is from the foot of the couch towards the gantry (head-first supine):
    ``lr`` (patient left) to the right, ``ap`` (anterior) up, ``si`` into the page,
    so ``e_v = +si`` points into the page as well.
    """
    plt = _pyplot()
    geometry = geometry or Geometry()
    fig, axes = plt.subplots(2, 2, figsize=(9, 9), constrained_layout=True)
    extent = 1.15 * geometry.sad_mm
    arrow = 0.22 * geometry.sad_mm
    for ax, gantry in zip(axes.ravel(), gantry_deg, strict=True):
        phi = float(gantry + geometry.kv_offset_deg) % 360.0
        source = geometry.source_mm(phi)
        piercing_mm = np.array(geometry.piercing_mm(phi))
        centre = geometry.detector_point_mm(piercing_mm, phi)
        edges = detector_edges_mm(geometry, phi)
        e_u = geometry.detector_point_mm(piercing_mm + np.array([1.0, 0.0]), phi) - centre  # one mm along u
        ax.plot([source[0], centre[0]], [source[1], centre[1]], ls="--", color="0.55", lw=1, label="central ray")
        ax.plot(edges[:, 0], edges[:, 1], color="black", lw=4, solid_capstyle="butt", label="detector")
        ax.plot(*source[:2], marker="*", ms=16, color="tab:orange", ls="none", label="kV source")
        ax.annotate(
            "", xy=centre[:2] + arrow * e_u[:2], xytext=centre[:2],
            arrowprops={"arrowstyle": "-|>", "color": "tab:purple", "lw": 2},
        )  # fmt: skip
        ax.text(*(centre[:2] + 1.12 * arrow * e_u[:2]), "$e_u$", color="tab:purple", ha="center", va="center")
        ax.plot(*centre[:2], marker="x", ms=9, mew=2, color="tab:purple", ls="none")
        for label, direction, colour in (("lr", (1, 0), "tab:red"), ("ap", (0, 1), "tab:green")):
            tip = 0.6 * arrow * np.asarray(direction, float)
            ax.annotate("", xy=tip, xytext=(0, 0), arrowprops={"arrowstyle": "-|>", "color": colour, "lw": 1.5})
            ax.text(*(1.25 * tip), label, color=colour, ha="center", va="center")
        ax.plot(0, 0, marker="+", ms=12, mew=2, color="black", ls="none", label="isocentre")
        ax.set_title(f"gantry {gantry:g}°, kV source angle φ = {phi:g}°")
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
        ax.set_aspect("equal")
        ax.set_xlabel("lr (mm), + patient left")
        ax.set_ylabel("ap (mm), + anterior")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="lower left", fontsize=8)
    fig.suptitle(
        f"Transverse plane seen from the foot of the couch; $e_v$ = +si points into the page\n"
        f"(SAD {geometry.sad_mm:g} mm, SID {geometry.sid_mm:g} mm, kv_offset_deg {geometry.kv_offset_deg:g})",
        fontsize=10,
    )
    return fig


def detector_figure(geometry: Geometry | None = None, phi_deg: tuple[float, ...] = (0.0, 90.0)) -> Any:
    """The stored image (columns right, rows down) with the ``u``/``v`` axes and three test points.

    Each panel projects the points of :data:`TEST_POINTS_MM` with :meth:`Geometry.project`
    at one kV source angle.
    """
    plt = _pyplot()
    geometry = geometry or Geometry()
    fig, axes = plt.subplots(1, len(phi_deg), figsize=(5.2 * len(phi_deg), 4.6), constrained_layout=True)
    axes = np.atleast_1d(axes)
    arrow_px = 0.12 * geometry.columns
    for ax, phi in zip(axes, phi_deg, strict=True):
        cols, rows = geometry.columns, geometry.rows
        ax.add_patch(plt.Rectangle((-0.5, -0.5), cols, rows, fill=False, color="black", lw=1.5))
        piercing_mm = np.array(geometry.piercing_mm(phi))
        arrow_mm = arrow_px * geometry.pixel_mm
        centre = geometry.detector_mm_to_pixels(piercing_mm)
        u_tip = geometry.detector_mm_to_pixels(piercing_mm + np.array([arrow_mm, 0.0]))
        v_tip = geometry.detector_mm_to_pixels(piercing_mm + np.array([0.0, arrow_mm]))
        for tip, label in ((u_tip, "u"), (v_tip, "v")):
            ax.annotate("", xy=tip, xytext=centre, arrowprops={"arrowstyle": "-|>", "color": "tab:purple", "lw": 2})
            ax.text(*(centre + 1.15 * (tip - centre)), label, color="tab:purple", ha="center", va="center")
        isocentre_px = geometry.project(np.zeros(3), phi)
        ax.plot(*isocentre_px, marker="+", ms=12, mew=2, color="black", ls="none")
        ax.text(isocentre_px[0] + 12, isocentre_px[1] + 24, "isocentre", fontsize=8)
        for label, point in TEST_POINTS_MM.items():
            col, row = geometry.project(np.asarray(point), phi)
            ax.plot(col, row, "o", color=AXIS_COLOURS[label])
            ax.text(col + 10, row - 14, f"{label} 50 mm", color=AXIS_COLOURS[label], fontsize=8)
        ax.text(4, 4, "(0, 0)", fontsize=8, va="top")
        ax.set_xlim(-40, cols + 40)
        ax.set_ylim(rows + 40, -40)  # row 0 is the top row of the stored image
        ax.set_aspect("equal")
        ax.set_xlabel("column (px)")
        ax.set_ylabel("row (px)")
        ax.set_title(f"kV source angle φ = {phi:g}°")
    fig.suptitle("Stored image: seen from the source, patient's head (+si) up", fontsize=10)
    return fig


def _png(fig: Any) -> bytes:
    plt = _pyplot()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, metadata={"Software": None})
    plt.close(fig)
    return buffer.getvalue()


def transverse_png() -> bytes:
    """PNG bytes of :func:`transverse_figure` for the default geometry."""
    return _png(transverse_figure())


def detector_png() -> bytes:
    """PNG bytes of :func:`detector_figure` for the default geometry."""
    return _png(detector_figure())


if __name__ == "__main__":
    for name, make in (("coordinates-transverse.png", transverse_png), ("coordinates-detector.png", detector_png)):
        Path(name).write_bytes(make())
        print(name)
