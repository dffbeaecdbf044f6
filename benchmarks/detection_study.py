"""Accuracy of the 2D marker endpoint identification on simulated projections (slow).

Renders full arcs (360 deg) of the two-marker reference moving with breathing and
rotation (scenario TRM; Lujan and real-liver breathing traces alternately), with a
random marker bend per arc and an anatomy per arc, identifies the endpoints, and
compares them with the projected true endpoints:

- percentage of endpoints within 1 pixel along u and along v, the maximum error, and
  the percentage of endpoints found, for all frames and separately for frames where the
  two markers touch or overlap in projection (axes closer than ``--touch-px``);
- the paper's Fig. 4 histograms of the u and v errors (``fig4_histograms.png``);
- the same without the sub-pixel refinement (the paper's pixel endpoints).

Two scenes (``--anatomy``): ``abdomen`` (the default: body 300-350 x 210-250 mm with
spine, ribs, lung base and bowel gas, :meth:`Anatomy.random`) and ``phantom`` (a
200 x 150 mm tissue-equivalent block without bone or gas, like the liver phantom of the
paper's identification study, :meth:`Anatomy.phantom`).

Run::

    python benchmarks/detection_study.py --out detection-study            # 10 arcs x 100 = 1000
    python benchmarks/detection_study.py --out detection-phantom --anatomy phantom
    python benchmarks/detection_study.py --out detection-study --arcs 2 --frames 20   # a quick look
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from pm3opt.detect import DetectorSettings, identify_endpoints
from pm3opt.geometry import Geometry
from pm3opt.simulate import simulate
from pm3opt.simulate.images import (
    TWO_MARKER_REFERENCE_MM,
    Anatomy,
    ImageSettings,
    iter_arc_images,
    marker_separation_px,
)


def summarise(err_px: np.ndarray) -> dict[str, float]:
    """Metrics of endpoint errors, shape (M, 2) ``(u, v)`` px, NaN where not found."""
    found = np.all(np.isfinite(err_px), axis=1)
    e = np.abs(err_px[found])
    out = {"endpoints": len(err_px), "found_pct": 100.0 * float(found.mean()) if len(found) else float("nan")}
    if e.size:
        out.update(
            within_1px_u_pct=100.0 * float(np.mean(e[:, 0] <= 1.0)),
            within_1px_v_pct=100.0 * float(np.mean(e[:, 1] <= 1.0)),
            within_1px_both_pct=100.0 * float(np.mean(np.all(e <= 1.0, axis=1))),
            within_3px_both_pct=100.0 * float(np.mean(np.all(e <= 3.0, axis=1))),
            max_u_px=float(e[:, 0].max()), max_v_px=float(e[:, 1].max()),
            rms_u_px=float(np.sqrt(np.mean(e[:, 0] ** 2))), rms_v_px=float(np.sqrt(np.mean(e[:, 1] ** 2))),
            median_u_px=float(np.median(e[:, 0])), median_v_px=float(np.median(e[:, 1])),
        )  # fmt: skip
    return out


def plot_histograms(path: Path, err: np.ndarray, touching: np.ndarray, pixel_mm: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pm3opt.figures import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    found = np.all(np.isfinite(err), axis=1)
    bins = np.arange(-3.0, 3.0001, 0.125)
    for a, name in enumerate(("u", "v")):
        ax = axes[a]
        e_mm = np.clip(err[found, a], -3.0, 3.0) * pixel_mm
        ax.hist(e_mm, bins=bins * pixel_mm, color="tab:blue", alpha=0.8, label=f"all ({found.sum()} endpoints)")
        t = found & touching
        if t.any():
            ax.hist(np.clip(err[t, a], -3.0, 3.0) * pixel_mm, bins=bins * pixel_mm, color="tab:red", alpha=0.8,
                    label=f"markers touching/overlapping ({t.sum()})")  # fmt: skip
        for x in (-pixel_mm, pixel_mm):
            ax.axvline(x, color="0.4", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xlabel(f"error along {name} (mm; errors beyond 3 px piled at the ends)")
        ax.set_ylabel("endpoints")
        ax.set_title(f"({'ab'[a]}) {name}")
        ax.legend(loc="upper right", fontsize=8)
    save_figure(fig, path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("detection-study"))
    parser.add_argument("--arcs", type=int, default=10)
    parser.add_argument("--frames", type=int, default=100, help="projections per arc (spread over 360 deg)")
    parser.add_argument("--i0-quanta", type=float, default=ImageSettings().i0_quanta)
    parser.add_argument("--max-bend-mm", type=float, default=0.4)
    parser.add_argument("--touch-px", type=float, default=4.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--anatomy", choices=("abdomen", "phantom"), default="abdomen")
    parser.add_argument("--min-confidence", type=float, default=0.35,
                        help="also report the endpoints of at least this confidence")  # fmt: skip
    args = parser.parse_args()
    geometry = Geometry()
    rng = np.random.default_rng(args.seed)
    errors, errors_coarse, touching, seconds, render_s, confidence = [], [], [], [], 0.0, []
    interval_s = 360.0 / 6.0 / args.frames  # the gantry turns 6 deg/s
    for arc in range(args.arcs):
        sim = simulate(
            "TRM", reference_mm=TWO_MARKER_REFERENCE_MM, n_frames=args.frames, interval_s=interval_s,
            gantry_start_deg=float(rng.uniform(0, 360)), trace="lujan" if arc % 2 == 0 else "liver",
        )  # fmt: skip
        phi = sim.problem.kv_source_deg
        settings = ImageSettings(i0_quanta=args.i0_quanta, bend_mm=float(rng.uniform(0, args.max_bend_mm)))
        sep = marker_separation_px(sim.pixels_exact)
        images = iter_arc_images(
            geometry, sim.truth_points_mm, phi, rotations=sim.truth_rotations, settings=settings,
            anatomy=(Anatomy.phantom if args.anatomy == "phantom" else Anatomy.random)(1000 + arc),
            seed=args.seed * 1000 + arc,
        )  # fmt: skip
        t_render = time.perf_counter()
        for k, image in enumerate(images):
            render_s += time.perf_counter() - t_render
            for refine, sink in ((True, errors), (False, errors_coarse)):
                det = identify_endpoints(
                    image, geometry, TWO_MARKER_REFERENCE_MM, phi[k], DetectorSettings(refine=refine)
                )
                d = det.pixels - sim.pixels_exact[k]
                sink.append(np.stack([d[:, 0], -d[:, 1]], axis=1))  # (u, v) in pixels (no flips)
                if refine:
                    seconds.append(det.seconds)
                    confidence.append(det.confidence)
            touching.append(np.full(4, sep[k] < args.touch_px))
            t_render = time.perf_counter()
        print(f"arc {arc + 1}/{args.arcs}: {summarise(np.concatenate(errors[-args.frames :]))}", flush=True)
    err = np.concatenate(errors)
    err_c = np.concatenate(errors_coarse)
    touch = np.concatenate(touching)
    conf = np.concatenate(confidence)
    sure = np.isfinite(conf) & (conf >= args.min_confidence)
    table = {
        "all, refined": summarise(err),
        "touching/overlapping, refined": summarise(err[touch]),
        "not touching, refined": summarise(err[~touch]),
        f"confidence >= {args.min_confidence:g}, refined": summarise(err[sure]),
        "all, pixel endpoints (no refinement)": summarise(err_c),
        "touching/overlapping, pixel endpoints": summarise(err_c[touch]),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    plot_histograms(args.out / "fig4_histograms.png", err, touch, geometry.pixel_mm)
    info = {
        "projections": int(len(err) // 4), "arcs": args.arcs, "frames_per_arc": args.frames,
        "touching_projections": int(touch.sum() // 4), "touch_px": args.touch_px, "i0_quanta": args.i0_quanta,
        "anatomy": args.anatomy,
        "identification_ms_median": 1000 * float(np.median(seconds)),
        "render_s_per_projection": render_s / (len(err) // 4),
        "results": table,
    }  # fmt: skip
    (args.out / "detection_study.json").write_text(json.dumps(info, indent=2) + "\n")
    print(f"{info['projections']} projections ({info['touching_projections']} with the markers touching/overlapping), "
          f"i0 {args.i0_quanta:g} quanta/pixel, anatomy {args.anatomy}")  # fmt: skip
    header = (
        f"{'case':40s} {'n':>5s} {'found%':>7s} {'u<=1px%':>8s} {'v<=1px%':>8s} {'both<=3px%':>10s} "
        f"{'max u':>7s} {'max v':>7s}"
    )
    print(header)
    for name, m in table.items():
        print(f"{name:40s} {m['endpoints']:5d} {m['found_pct']:7.2f} {m.get('within_1px_u_pct', np.nan):8.2f} "
              f"{m.get('within_1px_v_pct', np.nan):8.2f} {m.get('within_3px_both_pct', np.nan):10.2f} "
              f"{m.get('max_u_px', np.nan):7.2f} {m.get('max_v_px', np.nan):7.2f}")  # fmt: skip
    print(
        f"identification: median {info['identification_ms_median']:.1f} ms per projection; "
        f"figure {args.out / 'fig4_histograms.png'}"
    )


if __name__ == "__main__":
    main()
