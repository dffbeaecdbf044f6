"""Decompose the detector's endpoint errors of a hard study: bias and random part along and
across the marker axis, and the gross errors (> 3 px) by cause.

Reads the per-arc arrays ``arc_*.npz`` that ``benchmarks/hard_detection_study.py`` saves.
For each end (markers apart: projected segments more than 3 px apart; marker longer than
15 px) the error ``detected - true`` is split into *along* (positive outward: the marker
found too long at that end) and *across* the true marker axis. Ends within 3 px (u and v)
give the bias (median) and the random part (1.4826 MAD) of each component; ends beyond
3 px are classed:

- ``missing``: no end reported;
- ``swapped``: within 3 px of the same marker's other end (ends exchanged);
- ``other marker``: within 3 px of an end of the other marker;
- ``along``: across within 1.5 px, along beyond 3 px (the end cut short or run on);
- ``off axis``: more than 1.5 px across (another structure or a wrong axis).

Run::

    python benchmarks/error_decomposition.py --study hard-project --dose demo --pass first
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from pm3opt.simulate.images import marker_separation_px


def decompose(arcs: list[dict[str, np.ndarray]], numbers: list[int], dose: str, which: str) -> dict:
    """The decomposition (module notes) of the ends of ``which`` pass at ``dose``."""
    return _summarise(classified_ends(arcs, numbers, dose, which))


def classified_ends(
    arcs: list[dict[str, np.ndarray]], numbers: list[int], dose: str, which: str
) -> list[tuple[str, float, float]]:
    """``(class, along, across)`` of every end counted by :func:`decompose`."""
    rows = []
    for arc, n in zip(arcs, numbers):
        if (n % 2 == 1) != (dose == "quarter"):
            continue
        truth, found = arc["truth"], arc[which]
        sep = marker_separation_px(truth)
        for k in range(truth.shape[0]):
            if sep[k] < 3.0:
                continue
            for j in range(2):
                a, b = truth[k, 2 * j], truth[k, 2 * j + 1]
                length = float(np.linalg.norm(b - a))
                if length < 15.0:
                    continue
                axis = (b - a) / length
                for e, outward in ((0, -axis), (1, axis)):
                    rows.append(_classify(found[k], truth[k], 2 * j + e, outward))
    return rows


def _classify(found: np.ndarray, truth: np.ndarray, i: int, outward: np.ndarray) -> tuple[str, float, float]:
    err = found[i] - truth[i]
    if not np.all(np.isfinite(err)):
        return "missing", np.nan, np.nan
    along = float(err @ outward)
    across = float(err @ np.array([-outward[1], outward[0]]))
    if np.all(np.abs(err) <= 3.0):
        return "within 3 px", along, across
    partner = i ^ 1
    others = [2, 3] if i < 2 else [0, 1]
    if np.linalg.norm(found[i] - truth[partner]) <= 3.0:
        return "swapped", along, across
    if min(np.linalg.norm(found[i] - truth[o]) for o in others) <= 3.0:
        return "other marker", along, across
    if abs(across) <= 1.5:
        return "along", along, across
    return "off axis", along, across


def _summarise(rows: list[tuple[str, float, float]]) -> dict:
    kind = np.array([r[0] for r in rows])
    along = np.array([r[1] for r in rows])
    across = np.array([r[2] for r in rows])
    good = kind == "within 3 px"

    def mad(x: np.ndarray) -> float:
        return 1.4826 * float(np.median(np.abs(x - np.median(x))))

    out = {
        "ends": len(rows),
        "within_1px_pct": 100 * float(np.mean(good & (np.abs(along) <= 1) & (np.abs(across) <= 1))),
        "along_bias_px": float(np.median(along[good])), "along_sd_px": mad(along[good]),
        "across_bias_px": float(np.median(across[good])), "across_sd_px": mad(across[good]),
        "along_rms_px": float(np.sqrt(np.mean(along[good] ** 2))),
        "along_1_to_3px_pct": 100 * float(np.mean(good & (np.abs(along) > 1))),
        "across_1_to_3px_pct": 100 * float(np.mean(good & (np.abs(across) > 1))),
    }  # fmt: skip
    for name in ("missing", "swapped", "other marker", "along", "off axis"):
        out[f"gross_{name.replace(' ', '_')}_pct"] = 100 * float(np.mean(kind == name))
    long_ = kind == "along"
    out["gross_along_outward_share"] = float(np.mean(along[long_] > 0)) if long_.any() else float("nan")
    return out


def along_figure(path: Path, curves: dict[str, np.ndarray], bound_sd_px: float | None, title: str) -> None:
    """Histograms of the along-axis errors (ends within 3 px) with the bound's normal density."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pm3opt.figures import save_figure

    fig, ax = plt.subplots(figsize=(6.0, 4.0), constrained_layout=True)
    bins = np.linspace(-3, 3, 61)
    for name, along in curves.items():
        ax.hist(
            along,
            bins=bins,
            density=True,
            histtype="step",
            lw=1.5,
            label=f"{name} (sd {1.4826 * np.median(np.abs(along - np.median(along))):.2f} px)",
        )
    if bound_sd_px:
        x = np.linspace(-3, 3, 301)
        ax.plot(x, np.exp(-0.5 * (x / bound_sd_px) ** 2) / (bound_sd_px * np.sqrt(2 * np.pi)), "k--", lw=1,
                label=f"Cramer-Rao bound (sd {bound_sd_px:.2f} px)")  # fmt: skip
    ax.axvspan(-1, 1, color="0.9", zorder=0)
    ax.set_xlabel("along-axis error of the end (px, + outward)")
    ax.set_ylabel("density")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    save_figure(fig, path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", type=Path, nargs="+", required=True, help="folders of a hard study")
    parser.add_argument("--dose", choices=("demo", "quarter"), default="demo")
    parser.add_argument("--pass", dest="which", choices=("first", "second"), default="first")
    parser.add_argument("--figure", type=Path, help="also draw the along-axis error histograms here")
    parser.add_argument("--bound-sd", type=float, help="the bound's along-axis sd (px) drawn on the figure")
    args = parser.parse_args()
    result, curves = {}, {}
    for folder in args.study:
        files = sorted(folder.glob("arc_*.npz"))
        numbers = [int(f.stem.split("_")[1]) for f in files]
        rows = classified_ends([dict(np.load(f)) for f in files], numbers, args.dose, args.which)
        result[str(folder.name)] = _summarise(rows)
        curves[str(folder.name)] = np.array([r[1] for r in rows if r[0] == "within 3 px"])
    print(json.dumps(result, indent=1))
    if args.figure:
        title = f"{args.which} pass, {args.dose} dose, markers apart: along-axis errors of the ends within 3 px"
        along_figure(args.figure, curves, args.bound_sd, title)


if __name__ == "__main__":
    main()
