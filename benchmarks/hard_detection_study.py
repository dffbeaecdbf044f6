"""The hardest identification study, on two independent scene generators (slow).

Per arc: a random pair of 10 mm markers at any inclination (``random_marker_pair``: some
arcs see a marker end-on, the projections touch or cross at some angles), scenario TRM
motion (Lujan and real-liver breathing alternately), 100 projections over 360 deg (0.6 s
apart), a random bend of 0-0.4 mm; the demo's photon noise on even arcs and 4x fewer
photons on odd ones. ``--generator project``: the project's simulator with a bone edge and
a gas pocket next to the markers (``Anatomy.near_markers``, ``I0`` 40000 / 10000);
``--generator independent``: the independently written generator
(:mod:`pm3opt.simulate.independent`, 700 / 175 quanta behind the patient).

For the first pass (``identify_endpoints``) and the tracking-aided second pass (prediction
from a reconstruction of the first pass, re-identification around it) it prints the
percentage of endpoints within 1 px (u and v) where the markers are apart, touching or
crossing (projected segments within 3 px) and end-on (projected length < 15 px), the
endpoints beyond 3 px that are not flagged (confidence below ``--threshold``), the
confidence threshold keeping 98 % and the fraction within 1 px of those kept; and the
end-to-end 3D RMS and rotation error (fast solver, default weights) from the second pass's
endpoints against the exact endpoints with 0.3 px Gaussian noise (with the statistical model
also from the unflagged ends alone, ``detected_statistical_unflagged``). Writes
``hard_study.json`` and ``reliability.png`` (confidence vs fraction within 1 px).

Run::

    nice -n 10 python benchmarks/hard_detection_study.py --generator project --out hard-project
    nice -n 10 python benchmarks/hard_detection_study.py --generator independent --out hard-independent
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from pm3opt.detect import DetectorSettings, identify_endpoints
from pm3opt.detect.confidence import FLAG_THRESHOLD
from pm3opt.detect.tracking import ReidentifySettings, fourth_round_settings, reidentify_arc
from pm3opt.fast import solve_fast
from pm3opt.geometry import Geometry
from pm3opt.metrics import rotation_errors, trajectory_errors
from pm3opt.problem import Problem
from pm3opt.simulate import simulate
from pm3opt.simulate.images import (
    Anatomy,
    ImageSettings,
    iter_arc_images,
    marker_separation_px,
    random_marker_pair,
)
from pm3opt.simulate.independent import IndependentScene, render_independent
from pm3opt.statistical import fit_model


def arc_images(generator: str, geometry: Geometry, sim, arc: int, rng: np.random.Generator):  # type: ignore[no-untyped-def]
    """The images of one arc from the chosen generator (a generator of arrays)."""
    phi = sim.problem.kv_source_deg
    bend = float(rng.uniform(0, 0.4))
    low_dose = arc % 2 == 1
    if generator == "project":
        settings = ImageSettings(i0_quanta=10000.0 if low_dose else 40000.0, bend_mm=bend)
        yield from iter_arc_images(
            geometry, sim.truth_points_mm, phi, rotations=sim.truth_rotations, settings=settings,
            anatomy=Anatomy.near_markers(2000 + arc), seed=500 + arc,
        )  # fmt: skip
        return
    scene = IndependentScene(seed=3000 + arc, quanta=175.0 if low_dose else 700.0, bend_mm=bend)
    bends = rng.normal(size=(2, 3))
    for k in range(len(phi)):
        bend_directions = bends @ sim.truth_rotations[k].T
        yield render_independent(geometry, sim.truth_points_mm[k], phi[k], scene, bend_directions=bend_directions)


def parse_value(text: str) -> object:
    """A ``--set`` value: bool, int, float or else the text itself."""
    if text in ("True", "False"):
        return text == "True"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def settings_from(items: list[str], kind: type, parser: argparse.ArgumentParser) -> dict[str, object]:
    """``NAME=VALUE`` items checked against the fields of the dataclass ``kind``."""
    from dataclasses import fields

    names = {f.name for f in fields(kind)}
    out = {}
    for item in items:
        name, _, text = item.partition("=")
        if name not in names:
            parser.error(f"no {kind.__name__} field {name!r}")
        out[name] = parse_value(text)
    return out


def within(err: np.ndarray, limit: float) -> np.ndarray:
    return np.all(np.abs(err) <= limit, axis=-1)


def summarise(err: np.ndarray, conf: np.ndarray, masks: dict[str, np.ndarray], threshold: float) -> dict:
    found = np.all(np.isfinite(err), axis=-1)
    out: dict = {}
    for name, m in masks.items():
        f = found & m
        out[name] = {
            "endpoints": int(m.sum()), "found_pct": 100 * float(f.sum() / max(m.sum(), 1)),
            "within_1px_pct_of_all": 100 * float(np.sum(within(err[f], 1.0)) / max(m.sum(), 1)),
            "within_3px_pct_of_all": 100 * float(np.sum(within(err[f], 3.0)) / max(m.sum(), 1)),
        }  # fmt: skip
    bad = found & ~within(np.nan_to_num(err, nan=99), 3.0)
    flagged = ~np.isfinite(conf) | (conf < threshold)
    out["beyond_3px_unflagged"] = int(np.sum(bad & ~flagged))
    out["beyond_3px"] = int(bad.sum())
    c = np.where(found & np.isfinite(conf), conf, -1.0)
    t98 = float(np.quantile(c, 0.02))
    kept = c >= t98
    out["threshold_keeping_98pct"] = t98
    out["kept_pct"] = 100 * float(kept.mean())
    out["kept_within_1px_pct"] = 100 * float(np.mean(within(np.nan_to_num(err[kept], nan=99), 1.0)))
    kept_t = c >= threshold
    out[f"kept_at_{threshold:g}_pct"] = 100 * float(kept_t.mean())
    out[f"kept_at_{threshold:g}_within_1px_pct"] = 100 * float(np.mean(within(np.nan_to_num(err[kept_t], nan=99), 1.0)))
    return out


def reliability_plot(path: Path, curves: dict[str, tuple[np.ndarray, np.ndarray]], title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pm3opt.figures import save_figure

    fig, ax = plt.subplots(figsize=(5.5, 4.5), constrained_layout=True)
    bins = np.linspace(0, 1, 11)
    for name, (conf, ok) in curves.items():
        keep = np.isfinite(conf)
        idx = np.clip(np.digitize(conf[keep], bins) - 1, 0, 9)
        frac = [ok[keep][idx == b].mean() if np.any(idx == b) else np.nan for b in range(10)]
        ax.plot(0.5 * (bins[1:] + bins[:-1]), frac, "o-", label=name)
    ax.plot([0, 1], [0, 1], color="0.5", ls="--", lw=0.8)
    ax.set_xlabel("confidence (bin centre)")
    ax.set_ylabel("fraction within 1 px (u and v)")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    save_figure(fig, path)
    plt.close(fig)


def run_arc(
    generator: str, geometry: Geometry, arc: int, seed: int, frames: int,
    settings: DetectorSettings | None = None, second_settings: ReidentifySettings | None = None,
    compare_fourth: bool = False,
) -> dict[str, np.ndarray]:  # fmt: skip
    """One arc: images, both passes and the end-to-end reconstructions; arrays to save.
    With ``compare_fourth`` the fourth round's second pass also runs on the same images
    (arrays with the suffix ``_fourth``)."""
    rng = np.random.default_rng([seed, 0 if generator == "project" else 1, arc])
    ref = random_marker_pair(rng)
    sim = simulate(
        "TRM", reference_mm=ref, n_frames=frames, interval_s=360.0 / 6.0 / frames,
        gantry_start_deg=float(rng.uniform(0, 360)), trace="lujan" if arc % 2 == 0 else "liver",
    )  # fmt: skip
    phi, truth = sim.problem.kv_source_deg, sim.pixels_exact
    images = list(arc_images(generator, geometry, sim, arc, rng))
    first = [identify_endpoints(image, geometry, ref, phi[k], settings) for k, image in enumerate(images)]
    first_px, conf1 = np.stack([d.pixels for d in first]), np.stack([d.confidence for d in first])
    out = {"first": first_px, "conf1": conf1, "truth": truth, "t_first": np.array([d.seconds for d in first]),
           "truth_mm": sim.truth_points_mm, "truth_rot": sim.truth_rotations}  # fmt: skip
    variants = {
        "": second_settings or ReidentifySettings(),
        **({"_fourth": fourth_round_settings()} if compare_fourth else {}),
    }
    noisy = truth + np.random.default_rng([seed, arc, 99]).normal(0, 0.3, truth.shape)
    inputs = [("first_pass", first_px, None, False), ("noisy", noisy, None, False),
              ("first_pass_statistical", first_px, None, True), ("noisy_statistical", noisy, None, True)]  # fmt: skip
    for suffix, variant in variants.items():
        second = reidentify_arc([lambda im=im: im for im in images], geometry, ref, first_px, conf1,
                                sim.problem.time_s, sim.problem.gantry_deg, phi, settings=variant)  # fmt: skip
        mended = np.zeros(len(images), bool) if second.check is None else second.check.mended
        out.update({f"second{suffix}": second.pixels, f"conf2{suffix}": second.confidence,
                    f"sd2{suffix}": second.sd_px, f"t_second{suffix}": second.seconds,
                    f"mended{suffix}": mended})  # fmt: skip
        confident = np.where((np.nan_to_num(second.confidence) >= FLAG_THRESHOLD)[..., None], second.pixels, np.nan)
        inputs += [(f"detected{suffix}", second.pixels, None, False),
                   (f"detected_weighted{suffix}", second.pixels, second.confidence, False),
                   (f"detected_statistical{suffix}", second.pixels, None, True),
                   (f"detected_statistical_unflagged{suffix}", confident, None, True)]  # fmt: skip
    for name, px, weights, statistical in inputs:
        problem = Problem.from_detections(geometry, ref, px, sim.problem.time_s, sim.problem.gantry_deg, phi)
        if weights is not None:
            problem = problem.with_options(data_weights=np.nan_to_num(weights, nan=0.0))
        res = fit_model(problem, "statistical").result if statistical else solve_fast(problem)
        out[f"e2e_{name}_mm"], out[f"e2e_{name}_rot"] = res.points_mm, res.rotations
    return out


def endpoint_summary(arcs: list[dict[str, np.ndarray]], numbers: list[int], threshold: float) -> dict:
    """Both passes' endpoint figures (``summarise``) by category, the counts of touching
    and end-on projections, and the reliability curves (``_curves``)."""
    cat = {k: np.concatenate([a[k] for a in arcs]) for k in ("first", "conf1", "second", "conf2", "truth")}
    low = np.concatenate([np.full(a["truth"].shape[:2], n % 2 == 1) for a, n in zip(arcs, numbers)]).ravel()
    truth = cat["truth"]
    sep = marker_separation_px(truth)
    length = np.linalg.norm(truth[:, [1, 3]] - truth[:, [0, 2]], axis=-1)
    touch = np.repeat(sep[:, None] < 3.0, 4, axis=1).ravel()
    endon = np.repeat(length < 15.0, 2, axis=1).ravel()
    err1 = (cat["first"] - truth).reshape(-1, 2)
    err2 = (cat["second"] - truth).reshape(-1, 2)
    masks = {"all": np.ones_like(touch), "apart": ~touch, "touching_or_crossing": touch, "end_on": endon,
             "demo_dose": ~low, "demo_dose_apart": ~low & ~touch, "low_dose": low}  # fmt: skip
    return {
        "projections": int(truth.shape[0]), "touching_projections": int(np.sum(sep < 3.0)),
        "end_on_projections": int(np.sum((length < 15.0).any(axis=1))),
        "first_pass": summarise(err1, cat["conf1"].ravel(), masks, threshold),
        "second_pass": summarise(err2, cat["conf2"].ravel(), masks, threshold),
        "_curves": {"first pass": (cat["conf1"].ravel(), within(np.nan_to_num(err1, nan=99), 1.0)),
                    "second pass": (cat["conf2"].ravel(), within(np.nan_to_num(err2, nan=99), 1.0))},
    }  # fmt: skip


def along_across(arcs: list[dict[str, np.ndarray]], numbers: list[int], key: str = "second") -> dict:
    """Per dose: mean and sd (px) of the ends' errors along their marker (outward positive) and across it,
    over the markers longer than 15 px whose two ends both lie within 3 px (the placement, gross ends apart)."""
    out = {}
    for dose, parity in (("demo_dose", 0), ("low_dose", 1)):
        along, across = [], []
        for a in (a for a, n in zip(arcs, numbers) if n % 2 == parity):
            truth, est = a["truth"], a[key]
            for m in (0, 1):
                axis = truth[:, 2 * m + 1] - truth[:, 2 * m]
                length = np.linalg.norm(axis, axis=1)
                u = axis / np.where(length > 0, length, 1.0)[:, None]
                v = np.stack([-u[:, 1], u[:, 0]], axis=1)
                e0, e1 = est[:, 2 * m] - truth[:, 2 * m], est[:, 2 * m + 1] - truth[:, 2 * m + 1]
                ok = (length > 15) & (np.linalg.norm(e0, axis=1) < 3) & (np.linalg.norm(e1, axis=1) < 3)
                along += [-np.sum(e0 * u, axis=1)[ok], np.sum(e1 * u, axis=1)[ok]]
                across += [np.sum(e0 * v, axis=1)[ok], np.sum(e1 * v, axis=1)[ok]]
        if along:
            al, ac = np.concatenate(along), np.concatenate(across)
            out[dose] = {"ends": int(al.size), "along_mean_px": float(al.mean()), "along_sd_px": float(al.std()),
                         "across_mean_px": float(ac.mean()), "across_sd_px": float(ac.std())}  # fmt: skip
    return out


def summary(arcs: list[dict[str, np.ndarray]], generator: str, threshold: float, numbers: list[int]) -> dict:
    cat = {k: np.concatenate([a[k] for a in arcs]) for k in arcs[0]}
    ends = endpoint_summary(arcs, numbers, threshold)
    results = {"first_pass": ends["first_pass"], "second_pass": ends["second_pass"]}
    results["second_pass_placement"] = along_across(arcs, numbers)
    if "second_fourth" in cat:
        fourth = [dict(a, second=a["second_fourth"], conf2=a["conf2_fourth"]) for a in arcs]
        ends_fourth = endpoint_summary(fourth, numbers, threshold)
        results["second_pass_fourth_round"] = ends_fourth["second_pass"]
        ends["_curves"]["second pass, fourth round"] = ends_fourth["_curves"]["second pass"]
    for name in sorted(k[4:-3] for k in cat if k.startswith("e2e_") and k.endswith("_mm")):
        rot = rotation_errors(cat[f"e2e_{name}_rot"], cat["truth_rot"])
        results[f"end_to_end_{name}"] = {
            "rms_3d_mm": trajectory_errors(cat[f"e2e_{name}_mm"], cat["truth_mm"])["rms_3d_mm"],
            "rot_total_mean_deg": rot["rot_total_mean_deg"], "rotation": rot,
        }  # fmt: skip
    return {
        "generator": generator, "arcs": len(arcs), "projections": ends["projections"], "threshold": threshold,
        "touching_projections": ends["touching_projections"], "end_on_projections": ends["end_on_projections"],
        "first_pass_ms_median": 1000 * float(np.median(cat["t_first"])),
        "second_pass_ms_median": 1000 * float(np.median(cat["t_second"])), "results": results,
        "frames_mended": int(np.sum(cat["mended"])) if "mended" in cat else 0,
        **({"second_pass_fourth_round_ms_median": 1000 * float(np.median(cat["t_second_fourth"]))}
           if "t_second_fourth" in cat else {}),
        "_curves": ends["_curves"],
    }  # fmt: skip


def mended_against(after: Path, before: Path) -> dict:
    """The frames mended in the study saved in ``after`` (per arc) and, over their ends, how many
    are within 1 px and beyond 3 px there and in the same frames of the study saved in ``before``."""
    out: dict = {"frames": 0, "ends": 0, "before": {"within_1px": 0, "beyond_3px": 0},
                 "after": {"within_1px": 0, "beyond_3px": 0}, "per_frame": []}  # fmt: skip
    for path in sorted(after.glob("arc_*.npz")):
        a, b = np.load(path), np.load(before / path.name)
        mended = a["mended"] if "mended" in a else np.zeros(a["truth"].shape[0], bool)
        for key, arrays in (("before", b), ("after", a)):
            err = np.abs(np.nan_to_num(arrays["second"][mended] - a["truth"][mended], nan=99.0)).max(axis=-1)
            out[key]["within_1px"] += int(np.sum(err <= 1.0))
            out[key]["beyond_3px"] += int(np.sum(err > 3.0))
        for k in np.flatnonzero(mended):
            out["per_frame"].append({"arc": path.stem, "frame": int(k), **{
                key: np.round(np.abs(arrays["second"][k] - a["truth"][k]).max(axis=-1), 1).tolist()
                for key, arrays in (("before_px", b), ("after_px", a))}})  # fmt: skip
        out["frames"] += int(mended.sum())
    out["ends"] = 4 * out["frames"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generator", choices=("project", "independent"), default="project")
    parser.add_argument("--out", type=Path, default=Path("hard-study"))
    parser.add_argument("--arcs", type=int, default=10, help="arcs to run (numbers from --first-arc)")
    parser.add_argument("--first-arc", type=int, default=0)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threshold", type=float, default=FLAG_THRESHOLD, help="confidence below this is flagged")
    parser.add_argument("--summary-only", action="store_true", help="only summarise the arcs saved in --out")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a DetectorSettings field of the first pass (e.g. raw_fit=False)")  # fmt: skip
    parser.add_argument("--second-set", action="append", default=[], metavar="NAME=VALUE",
                        help="a ReidentifySettings field of the second pass (e.g. raw_fit=False)")  # fmt: skip
    parser.add_argument("--mended-against", type=Path, default=None, metavar="DIR",
                        help="with --summary-only: the frames mended in --out against the same frames of the "
                        "study saved in DIR (run with --second-set leave_out=False): their ends within 1 px "
                        "and beyond 3 px in each")  # fmt: skip
    parser.add_argument(
        "--compare-fourth",
        action="store_true",
        help="also run the fourth round's second pass (paper prediction) on the same images",
    )
    args = parser.parse_args()
    settings = DetectorSettings(**settings_from(args.set, DetectorSettings, parser))  # type: ignore[arg-type]
    second = ReidentifySettings(**settings_from(args.second_set, ReidentifySettings, parser))  # type: ignore[arg-type]
    geometry = Geometry()
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.summary_only:
        for arc in range(args.first_arc, args.first_arc + args.arcs):
            data = run_arc(args.generator, geometry, arc, args.seed, args.frames, settings, second, args.compare_fourth)
            np.savez_compressed(args.out / f"arc_{arc:03d}.npz", **data)
            ok = within(np.nan_to_num(data["second"] - data["truth"], nan=99), 1.0).mean()
            ok1 = within(np.nan_to_num(data["first"] - data["truth"], nan=99), 1.0).mean()
            print(f"arc {arc}: within 1 px, second pass {100 * ok:.1f}%, first pass {100 * ok1:.1f}%", flush=True)
    if args.mended_against is not None:
        print(json.dumps(mended_against(args.out, args.mended_against), indent=1))
        return
    saved = sorted(args.out.glob("arc_*.npz"))
    numbers = [int(f.stem.split("_")[1]) for f in saved]
    info = summary([dict(np.load(f)) for f in saved], args.generator, args.threshold, numbers)
    title = f"{args.generator} scenes, {info['projections']} projections: confidence vs fraction within 1 px"
    reliability_plot(args.out / "reliability.png", info.pop("_curves"), title)
    (args.out / "hard_study.json").write_text(json.dumps(info, indent=2, default=float) + "\n")
    print(json.dumps(info, indent=1, default=float))


if __name__ == "__main__":
    main()
