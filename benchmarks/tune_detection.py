"""First-pass accuracy on the tuning scenes only, for choosing detector settings (slow once).

The tuning scenes are those of ``calibrate_confidence.py``: the project's simulator,
seed 7, arc numbers 50-53 (demo dose on even arcs, a quarter of it on odd ones); none of
them is used by the reported studies (seeds 0 and 1, arcs from 0). The images are
rendered once and cached in ``--cache``; each ``--set name=value`` variant of
:class:`~pm3opt.detect.DetectorSettings` is then scored: within 1 px (u and v) where the
markers are apart (demo dose, quarter dose), touching or crossing, end-on, and the
along-axis error split of ``error_decomposition.py`` (demo dose, apart); with
``--misses``, why markers apart go missing at a quarter dose (every other frame).

Run::

    nice -n 10 python benchmarks/tune_detection.py --cache tuning-cache
    nice -n 10 python benchmarks/tune_detection.py --cache tuning-cache --set refine_smoothing_px=0.5
    nice -n 10 python benchmarks/tune_detection.py --cache tuning-cache --constant BACKGROUND_SMOOTHING_PX=0
    nice -n 10 python benchmarks/tune_detection.py --cache tuning-cache --noise-free 4 --set raw_fit=True

With ``--noise-free STEP`` the same arcs are rendered without noise (every STEP-th frame)
and scored instead: the part of the error that is not photon noise.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from error_decomposition import decompose
from hard_detection_study import arc_images, parse_value, settings_from, within

from pm3opt.detect import DetectorSettings, identify_endpoints
from pm3opt.geometry import Geometry
from pm3opt.simulate import simulate
from pm3opt.simulate.images import marker_separation_px, random_marker_pair


def tuning_arcs(cache: Path, arcs: int, seed: int = 7) -> list[dict[str, np.ndarray]]:
    """The tuning arcs (rendered and saved on first use)."""
    cache.mkdir(parents=True, exist_ok=True)
    geometry = Geometry()
    rng = np.random.default_rng(seed)
    out = []
    for arc in range(arcs):
        ref = random_marker_pair(rng)
        trace = "lujan" if arc % 2 == 0 else "liver"
        start = float(rng.uniform(0, 360))
        sim = simulate("TRM", reference_mm=ref, n_frames=100, interval_s=0.6, gantry_start_deg=start, trace=trace)
        path = cache / f"tuning_{arc + 50:03d}.npz"
        if not path.exists():
            images = np.stack(list(arc_images("project", geometry, sim, arc + 50, rng)))
            np.savez_compressed(path, images=images)
        else:
            rng.uniform(0, 0.4)  # the bend drawn by arc_images
        out.append({"images": np.load(path)["images"], "ref": ref, "phi": sim.problem.kv_source_deg,
                    "truth": sim.pixels_exact, "number": arc + 50})  # fmt: skip
    return out


def score(arcs: list[dict[str, np.ndarray]], settings: DetectorSettings) -> dict:
    geometry = Geometry()
    found, truths, low, times = [], [], [], []
    for a in arcs:
        det = [identify_endpoints(im, geometry, a["ref"], a["phi"][k], settings) for k, im in enumerate(a["images"])]
        found.append(np.stack([d.pixels for d in det]))
        times += [d.seconds for d in det]
        truths.append(a["truth"])
        low.append(np.full(a["truth"].shape[:2], a["number"] % 2 == 1))
    px, truth, low_dose = np.concatenate(found), np.concatenate(truths), np.concatenate(low).ravel()
    sep = marker_separation_px(truth)
    length = np.linalg.norm(truth[:, [1, 3]] - truth[:, [0, 2]], axis=-1)
    touch = np.repeat(sep[:, None] < 3.0, 4, axis=1).ravel()
    endon = np.repeat(length < 15.0, 2, axis=1).ravel()
    ok = within(np.nan_to_num(px - truth, nan=99.0), 1.0).ravel()
    masks = {"apart_demo": ~touch & ~low_dose, "apart_quarter": ~touch & low_dose, "touching": touch, "end_on": endon}
    out = {f"within_1px_{k}_pct": 100 * float(ok[m].mean()) for k, m in masks.items() if m.any()}
    out["ms_median"] = 1000 * float(np.median(times))
    arrays = [{"first": p, "truth": t} for p, t in zip(found, truths)]
    numbers = [a["number"] for a in arcs]
    out["demo_apart_along"] = decompose(arrays, numbers, "demo", "first")
    if any(n % 2 == 1 for n in numbers):
        out["quarter_apart_along"] = decompose(arrays, numbers, "quarter", "first")
    return out


def noise_free_arcs(cache: Path, arcs: list[dict[str, np.ndarray]], step: int) -> list[dict[str, np.ndarray]]:
    """The same tuning arcs rendered without noise (every ``step``-th frame; same anatomy,
    bend and bend directions as :func:`~hard_detection_study.arc_images`), cached in ``cache``."""
    from pm3opt.simulate.images import Anatomy, ImageSettings, _bend_directions, render_projection

    geometry = Geometry()
    rng = np.random.default_rng(7)
    out = []
    for a in arcs:
        ref = random_marker_pair(rng)
        trace = "lujan" if (a["number"] - 50) % 2 == 0 else "liver"
        start = float(rng.uniform(0, 360))
        sim = simulate("TRM", reference_mm=ref, n_frames=100, interval_s=0.6, gantry_start_deg=start, trace=trace)
        bend = float(rng.uniform(0, 0.4))
        assert np.allclose(ref, a["ref"]), "the noise-free arcs must replay the tuning arcs' draws"
        path = cache / f"tuning_noise_free_{a['number']:03d}_step{step}.npz"
        keep = np.arange(0, len(a["phi"]), step)
        if not path.exists():
            settings = ImageSettings(i0_quanta=10000.0 if a["number"] % 2 == 1 else 40000.0, bend_mm=bend)
            anatomy, local = Anatomy.near_markers(2000 + a["number"]), np.random.default_rng(500 + a["number"])
            bends = _bend_directions(local, 2)
            images = np.stack([
                render_projection(geometry, sim.truth_points_mm[k], sim.problem.kv_source_deg[k], anatomy=anatomy,
                                  settings=settings, noise=False, bend_directions=bends @ sim.truth_rotations[k].T)
                for k in keep
            ])  # fmt: skip
            np.savez_compressed(path, images=images)
        out.append(dict(a, images=np.load(path)["images"], phi=a["phi"][keep], truth=a["truth"][keep]))
    return out


def miss_causes(arcs: list[dict[str, np.ndarray]], settings: DetectorSettings, dose: str = "quarter") -> dict:
    """Why markers apart go missing at a dose: for each missed marker (every other frame),
    whether step 4 left no group on it, or which rank and size its largest group had."""
    from collections import Counter

    geometry = Geometry()
    causes: Counter[str] = Counter()
    for a in arcs:
        if (a["number"] % 2 == 1) != (dose == "quarter"):
            continue
        for k in range(0, len(a["images"]), 2):
            truth = a["truth"][k]
            if marker_separation_px(truth[None])[0] < 3.0:
                continue
            det = identify_endpoints(a["images"][k], geometry, a["ref"], a["phi"][k], settings, keep_diagnostics=True)
            labels = det.diagnostics["labels"]
            origin = np.array(det.diagnostics["origin"], dtype=float)[::-1]  # (col, row)
            for j in range(2):
                if det.found[j]:
                    causes["found"] += 1
                    continue
                seg = truth[2 * j : 2 * j + 2] - origin
                pts = np.rint(seg[0] + np.linspace(0, 1, 30)[:, None] * (seg[1] - seg[0])).astype(int)
                pts = np.clip(pts, 0, np.array(labels.shape[::-1]) - 1)
                on = labels[pts[:, 1], pts[:, 0]]
                on = on[on > 0]
                if on.size == 0:
                    causes["missed: no group on the marker"] += 1
                    continue
                size = int(np.sum(labels == np.bincount(on).argmax()))
                causes[f"missed: its largest group {'< 15' if size < 15 else '>= 15'} px"] += 1
    return dict(causes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="folder for the rendered tuning images")
    parser.add_argument("--arcs", type=int, default=4)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a DetectorSettings field")
    parser.add_argument("--constant", action="append", default=[], metavar="NAME=VALUE",
                        help="a module constant of pm3opt.detect.endpoints (e.g. BACKGROUND_SMOOTHING_PX)")  # fmt: skip
    parser.add_argument("--noise-free", type=int, default=0, metavar="STEP",
                        help="score every STEP-th frame of the same arcs rendered without noise instead")  # fmt: skip
    parser.add_argument("--misses", action="store_true", help="also: why markers apart go missing at a quarter dose")
    args = parser.parse_args()
    import pm3opt.detect.endpoints as endpoints

    for item in args.constant:
        name, _, text = item.partition("=")
        if not hasattr(endpoints, name):
            parser.error(f"--constant: no constant {name!r} in pm3opt.detect.endpoints")
        setattr(endpoints, name, parse_value(text))
    changes = settings_from(args.set, DetectorSettings, parser)
    arcs = tuning_arcs(args.cache, args.arcs)
    if args.noise_free:
        arcs = noise_free_arcs(args.cache, arcs, args.noise_free)
    settings = DetectorSettings(**changes)  # type: ignore[arg-type]
    out = {"settings": changes, "constants": args.constant, **score(arcs, settings)}
    if args.misses:
        out["quarter_dose_misses"] = miss_causes(arcs, settings)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
