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
    nice -n 10 python benchmarks/tune_detection.py --cache tuning-cache --first placement --second-set = --end-to-end

With ``--noise-free STEP`` the same arcs are rendered without noise (every STEP-th frame)
and scored instead: the part of the error that is not photon noise.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
from error_decomposition import decompose
from hard_detection_study import arc_images, parse_value, settings_from, within

from pm3opt.detect import DetectorSettings, identify_endpoints
from pm3opt.detect.confidence import FLAG_THRESHOLD
from pm3opt.detect.pipeline import placement_detector
from pm3opt.detect.tracking import (
    ReidentifySettings,
    fifth_round_settings,
    fourth_round_settings,
    reidentify_arc,
    sixth_round_settings,
)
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
                    "truth": sim.pixels_exact, "number": arc + 50, "time_s": sim.problem.time_s,
                    "gantry_deg": sim.problem.gantry_deg, "truth_mm": sim.truth_points_mm,
                    "truth_rot": sim.truth_rotations})  # fmt: skip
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
    diff = np.nan_to_num(px - truth, nan=99.0)
    ok = within(diff, 1.0).ravel()
    masks = {"apart_demo": ~touch & ~low_dose, "apart_quarter": ~touch & low_dose, "touching": touch, "end_on": endon}
    masks |= {"touching_demo": touch & ~low_dose, "touching_quarter": touch & low_dose}
    out = {f"within_1px_{k}_pct": 100 * float(ok[m].mean()) for k, m in masks.items() if m.any()}
    seen, ok3 = np.isfinite(px[..., 0]).ravel(), within(diff, 3.0).ravel()
    out |= {f"found_{k}_pct": 100 * float(seen[m].mean()) for k, m in masks.items() if m.any()}
    out |= {f"within_3px_{k}_pct": 100 * float(ok3[m].mean()) for k, m in masks.items() if m.any()}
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


def separate_frames(cache: Path, n: int = 300) -> dict[str, np.ndarray]:
    """A separate simulation for the first pass's choices (neither tuning nor study scenes):
    ``n`` single frames, each a random marker pair at a random angle shifted by a few mm
    (sd 2.5 mm per axis) in the anatomy with the bone edge and gas pocket next to the markers,
    a quarter of the demo dose on odd seeds (cached in ``cache``)."""
    from pm3opt.simulate.images import Anatomy, ImageSettings, render_projection

    path = cache / f"separate_{n}.npz"
    if not path.exists():
        geometry, out = Geometry(), {"images": [], "refs": [], "phis": [], "truths": []}
        for seed in range(n):
            rng = np.random.default_rng(seed)
            ref = random_marker_pair(rng)
            phi = float(rng.uniform(0, 360))
            points = ref + rng.normal(0, 2.5, 3)
            settings = ImageSettings(i0_quanta=10000.0 if seed % 2 else 40000.0)
            image = render_projection(
                geometry, points, phi, anatomy=Anatomy.near_markers(seed), settings=settings, rng=rng
            )
            for key, value in zip(out, (image, ref, phi, geometry.project(points, phi))):
                out[key].append(value)
        np.savez_compressed(path, **{k: np.stack(v) for k, v in out.items()})
    return dict(np.load(path))


def score_separate(frames: dict[str, np.ndarray], settings: DetectorSettings) -> dict:
    """Ends within 1 px, beyond 3 px and missing (% of the ends where the markers are apart),
    per dose, on :func:`separate_frames`."""
    geometry = Geometry()
    px = np.stack([identify_endpoints(im, geometry, r, p, settings).pixels
                   for im, r, p in zip(frames["images"], frames["refs"], frames["phis"])])  # fmt: skip
    truth = frames["truths"]
    err = np.max(np.abs(px - truth), axis=-1)
    apart = np.repeat(marker_separation_px(truth)[:, None] >= 3.0, 4, axis=1)
    quarter = np.repeat((np.arange(len(truth)) % 2 == 1)[:, None], 4, axis=1)
    out = {}
    for name, m in (("quarter_apart", quarter & apart), ("demo_apart", ~quarter & apart)):
        e = err[m]
        out[name] = {
            "ends": int(m.sum()),
            "within_1px_pct": 100 * float(np.mean(e <= 1)),
            "beyond_3px_pct": 100 * float(np.mean(e > 3)),
            "missing_pct": 100 * float(np.mean(np.isnan(e))),
        }
    return out


def false_markers(cache: Path, settings: DetectorSettings) -> dict:
    """Markers reported on projections with no marker in the ROI: the tuning arcs' motion,
    anatomy and angles (every 5th frame, both doses), the markers rendered 80 mm away along
    si (out of the ROI), cached in ``cache``."""
    from pm3opt.simulate.images import Anatomy, ImageSettings, render_projection

    geometry = Geometry()
    path = cache / "no_markers.npz"
    if not path.exists():
        rng = np.random.default_rng(7)
        images, refs, phis = [], [], []
        for arc in range(4):
            ref = random_marker_pair(rng)
            trace = "lujan" if arc % 2 == 0 else "liver"
            start = float(rng.uniform(0, 360))
            sim = simulate("TRM", reference_mm=ref, n_frames=100, interval_s=0.6, gantry_start_deg=start, trace=trace)
            for i0 in (40000.0, 10000.0):
                local = np.random.default_rng(900 + arc + int(i0))
                for k in range(0, 100, 5):
                    phi = sim.problem.kv_source_deg[k]
                    images.append(render_projection(
                        geometry, sim.truth_points_mm[k] + np.array([0.0, 0.0, 80.0]), phi,
                        anatomy=Anatomy.near_markers(2050 + arc), settings=ImageSettings(i0_quanta=i0), rng=local,
                    ))  # fmt: skip
                    refs.append(ref)
                    phis.append(phi)
        np.savez_compressed(path, images=np.stack(images), refs=np.stack(refs), phis=np.array(phis))
    d = np.load(path)
    found = np.array([identify_endpoints(im, geometry, r, p, settings).found
                      for im, r, p in zip(d["images"], d["refs"], d["phis"])])  # fmt: skip
    quarter = np.arange(len(found)) % 40 >= 20
    return {"projections": len(found), "marker_slots": 2 * len(found), "false_markers": int(found.sum()),
            "demo_dose": int(found[~quarter].sum()), "quarter_dose": int(found[quarter].sum())}  # fmt: skip


def placement_stages(arcs: list[dict[str, np.ndarray]], settings: DetectorSettings, dose: str) -> dict:
    """Where the first pass's ends lose at ``dose`` (markers apart): per end, the error
    along (positive outward) and across the true axis of the profile refinement alone
    (``raw_fit=False``), of the final first pass (``settings``), and of the raw-image fit
    started at the true ends (its own spread, no search); for markers longer than 15 px and
    for end-on ones (shorter). Bias: median, spread: 1.4826 MAD, of the ends within 3 px."""
    from pm3opt.detect.filters import attenuation_image
    from pm3opt.detect.pipeline import first_pass_raw_fit_options
    from pm3opt.detect.rawfit import refine_raw

    geometry, rows = Geometry(), []
    profile_only = replace(settings, raw_fit=False)
    for a in arcs:
        if (a["number"] % 2 == 1) != (dose == "quarter"):
            continue
        for k, image in enumerate(a["images"]):
            truth = a["truth"][k]
            if marker_separation_px(truth[None])[0] < 3.0:
                continue
            stages = {name: identify_endpoints(image, geometry, a["ref"], a["phi"][k], s).pixels
                      for name, s in (("profile", profile_only), ("final", settings))}  # fmt: skip
            lo = np.maximum(np.floor(truth.min(axis=0) - 20).astype(int), 0)
            box = image[lo[1] : int(truth[:, 1].max()) + 20, lo[0] : int(truth[:, 0].max()) + 20]
            raw = attenuation_image(box, 0.0)
            for j in range(2):
                options = first_pass_raw_fit_options(settings) | {"scan_px": 0.0}  # from the truth: no scan
                fit = refine_raw(raw, (truth[2 * j : 2 * j + 2] - lo)[None], intensity=box, **options)
                stages["ml_from_truth"] = np.full((4, 2), np.nan)
                if fit.ok:
                    stages["ml_from_truth"][2 * j : 2 * j + 2] = fit.ends_px[0] + lo
                rows += _end_errors(truth, j, stages)
    out = {}
    for kind in ("longer than 15 px", "end-on"):
        mine = [r for r in rows if r["end_on"] == (kind == "end-on")]
        out[kind] = {name: _error_summary(np.array([r[name] for r in mine])) for name in mine[0] if name != "end_on"}
    return out


def _end_errors(truth: np.ndarray, j: int, stages: dict[str, np.ndarray]) -> list[dict]:
    """``(along, across, max |du|, |dv|)`` of marker j's two ends for each stage."""
    a, b = truth[2 * j], truth[2 * j + 1]
    length = float(np.linalg.norm(b - a))
    axis = (b - a) / max(length, 1e-9)
    out = []
    for e, outward in ((0, -axis), (1, axis)):
        normal = np.array([-outward[1], outward[0]])
        row: dict = {"end_on": length < 15.0}
        for name, px in stages.items():
            err = px[2 * j + e] - truth[2 * j + e]
            row[name] = (float(err @ outward), float(err @ normal), float(np.max(np.abs(err))))
        out.append(row)
    return out


def _error_summary(errors: np.ndarray) -> dict:
    """Found, within 1 px, beyond 3 px (% of the ends), the bias and spread along and across
    of those within 3 px, and the ends beyond 3 px along the axis (across within 1.5 px: cut
    short or run on; % and the quartiles of their along error, positive outward), from
    ``(along, across, max abs)`` rows."""
    found = np.isfinite(errors[:, 2])
    near = found & (errors[:, 2] <= 3.0)
    gross = found & ~near & (np.abs(np.nan_to_num(errors[:, 1], nan=99.0)) <= 1.5)  # cut short or run on

    def spread(x: np.ndarray) -> float:
        return 1.4826 * float(np.median(np.abs(x - np.median(x)))) if x.size else float("nan")

    return {
        "ends": len(errors), "found_pct": 100 * float(found.mean()),
        "within_1px_pct": 100 * float(np.mean(found & (errors[:, 2] <= 1.0))),
        "beyond_3px_pct": 100 * float(np.mean(found & ~near)),
        "along_bias_px": float(np.median(errors[near, 0])) if near.any() else float("nan"),
        "along_sd_px": spread(errors[near, 0]),
        "across_bias_px": float(np.median(errors[near, 1])) if near.any() else float("nan"),
        "across_sd_px": spread(errors[near, 1]),
        "gross_along_pct": 100 * float(np.mean(gross)),
        "gross_along_quartiles_px": np.percentile(errors[gross, 0], [25, 50, 75]).tolist() if gross.any() else [],
    }  # fmt: skip


#: The first passes the second pass may start from (``--first``): the default and the seventh
#: round's placement (:func:`~pm3opt.detect.pipeline.placement_detector`).
FIRST_PASSES = {"default": DetectorSettings, "placement": placement_detector}


def first_pass(cache: Path, arcs: list[dict[str, np.ndarray]], name: str = "default") -> list[dict[str, np.ndarray]]:
    """The tuning arcs with the first pass's ``first`` and ``conf1`` (saved in ``cache`` on
    first use): the default first pass (``tuning_first_NNN.npz``) or another of
    :data:`FIRST_PASSES` by name and by a hash of its settings (``tuning_first_NAME_HASH_NNN.npz``)."""
    geometry = Geometry()
    settings = FIRST_PASSES[name]()
    out = []
    for a in arcs:
        key = "" if name == "default" else f"{name}_"
        tag = hashlib.sha1(repr(settings).encode()).hexdigest()[:8]  # a changed default is not reused
        path = cache / f"tuning_first_{key}{tag}_{a['number']:03d}.npz"
        if not path.exists():
            det = [identify_endpoints(im, geometry, a["ref"], phi, settings) for im, phi in zip(a["images"], a["phi"])]
            np.savez_compressed(
                path, first=np.stack([d.pixels for d in det]), conf1=np.stack([d.confidence for d in det])
            )
        out.append(dict(a, **dict(np.load(path))))
    return out


def prediction_errors(arcs: list[dict[str, np.ndarray]], methods: list[str]) -> dict:
    """Error (px, larger of u and v) of each prediction method's ends on the tuning arcs:
    median, 90th and 99th percentile, apart and touching, per dose; and the share of ends
    whose error is within 2 and 3 predicted sd (the sd's calibration)."""
    import time

    from pm3opt.detect.tracking import predict_with_sd

    geometry = Geometry()
    out: dict = {}
    for method in methods:
        errs, zs, touch, low, secs = [], [], [], [], []
        for a in arcs:
            t0 = time.perf_counter()
            p = predict_with_sd(geometry, a["ref"], a["first"], a["time_s"], a["gantry_deg"], a["phi"], method=method)
            secs.append(time.perf_counter() - t0)
            err = np.abs(p.pixels - a["truth"])
            errs.append(err.max(axis=-1).ravel())
            zs.append(np.max(err / np.maximum(p.sd_px, 1e-9), axis=-1).ravel())
            sep = marker_separation_px(a["truth"])
            touch.append(np.repeat(sep[:, None] < 3.0, 4, axis=1).ravel())
            low.append(np.full(err.shape[0] * 4, a["number"] % 2 == 1))
        e, z, t, lo = (np.concatenate(v) for v in (errs, zs, touch, low))
        rows = {}
        masks = {"all": np.ones_like(t), "apart_demo": ~t & ~lo, "apart_quarter": ~t & lo,
                 "touching_demo": t & ~lo, "touching_quarter": t & lo}  # fmt: skip
        for name, m in masks.items():
            rows[name] = {"n": int(m.sum()), **{f"p{q}_px": float(np.percentile(e[m], q)) for q in (50, 90, 99)},
                          "within_2sd_pct": 100 * float(np.mean(z[m] <= 2)),
                          "within_3sd_pct": 100 * float(np.mean(z[m] <= 3))}  # fmt: skip
        out[method] = {"seconds_per_arc": float(np.mean(secs)), **rows}
    return out


def second_pass_arcs(arcs: list[dict[str, np.ndarray]], settings: ReidentifySettings) -> list[dict[str, np.ndarray]]:
    """The second pass on each tuning arc (from its cached first pass): the arrays of
    ``hard_detection_study.run_arc`` the summary needs, and the confidence's features."""
    from pm3opt.detect.confidence import end_features

    geometry = Geometry()
    out = []
    for a in arcs:
        r = reidentify_arc([lambda im=im: im for im in a["images"]], geometry, a["ref"], a["first"], a["conf1"],
                           a["time_s"], a["gantry_deg"], a["phi"], settings=settings)  # fmt: skip
        features = end_features(r.pixels, r.ridge_sd_px, r.predicted, a["first"], a["conf1"], r.snr,
                                fit_sd_px=r.sd_px, predicted_sd_px=r.predicted_sd, final_px=r.final_px,
                                final_sd_px=r.final_sd_px)  # fmt: skip
        out.append({"first": a["first"], "conf1": a["conf1"], "second": r.pixels, "conf2": r.confidence,
                    "truth": a["truth"], "t_second": r.seconds, "features": features,
                    "predicted": r.predicted, "mended": 0 if r.check is None else int(r.check.mended.sum()),
                    "z_frame": np.full(r.confidence.shape, np.nan) if r.check is None else r.check.z_frame,
                    "z_end": np.full(r.confidence.shape, np.nan) if r.check is None else r.check.z_end,
                    "frame_err": np.full(r.confidence.shape, np.nan) if r.check is None
                    else np.abs(r.check.frame_px - a["truth"]).max(axis=-1),
                    "frame_sd": np.full(r.confidence.shape, np.nan) if r.check is None
                    else r.check.frame_sd_px.max(axis=-1),
                    **{k: a[k] for k in _ARC_KEYS}})  # fmt: skip
    return out


_ARC_KEYS = ("ref", "phi", "time_s", "gantry_deg", "number", "truth_mm", "truth_rot")


def end_to_end(arcs: list[dict[str, np.ndarray]], thresholds: tuple[float, ...] = (0.3, 0.5)) -> dict:
    """The statistical model's 3D RMS (mm) and mean rotation error (deg) on the tuning arcs from the
    second pass's ends: all of them, those at or above each confidence threshold only (the flagged
    ends left out, as ``pm3opt reconstruct --min-confidence``), and the exact ends with 0.3 px of
    Gaussian noise (the reference; the same noise draws as the study's). (The statistical model
    estimates its own data weights, so an sd column or confidence weights do not reach it; leaving
    ends out does.)"""
    from pm3opt.metrics import rotation_errors, trajectory_errors
    from pm3opt.problem import Problem
    from pm3opt.statistical import fit_model

    geometry = Geometry()
    inputs: dict[str, list[np.ndarray]] = {"all": [], **{f"conf>={t:g}": [] for t in thresholds}, "exact+0.3px": []}
    for a in arcs:
        inputs["all"].append(a["second"])
        for t in thresholds:
            inputs[f"conf>={t:g}"].append(np.where((np.nan_to_num(a["conf2"]) >= t)[..., None], a["second"], np.nan))
        noise = np.random.default_rng([7, int(a["number"]), 99]).normal(0, 0.3, a["truth"].shape)
        inputs["exact+0.3px"].append(a["truth"] + noise)
    out = {}
    for name, pixels in inputs.items():
        points, rots = [], []
        for a, px in zip(arcs, pixels):
            problem = Problem.from_detections(geometry, a["ref"], px, a["time_s"], a["gantry_deg"], a["phi"])
            res = fit_model(problem, "statistical").result
            points.append(res.points_mm)
            rots.append(res.rotations)
        truth_mm = np.concatenate([a["truth_mm"] for a in arcs])
        truth_rot = np.concatenate([a["truth_rot"] for a in arcs])
        rot = rotation_errors(np.concatenate(rots), truth_rot)["rot_total_mean_deg"]
        rms = trajectory_errors(np.concatenate(points), truth_mm)["rms_3d_mm"]
        out[name] = {"rms_3d_mm": rms, "rot_total_mean_deg": rot}
    return out


def score_second(arcs: list[dict[str, np.ndarray]], numbers: list[int], threshold: float) -> dict:
    """The study's figures of the second pass (and the first beside) on the tuning arcs."""
    from hard_detection_study import endpoint_summary

    out = endpoint_summary(arcs, numbers, threshold)
    out.pop("_curves")
    out["second_pass_ms_median"] = 1000 * float(np.median(np.concatenate([a["t_second"] for a in arcs])))
    err = np.concatenate([np.abs(a["predicted"] - a["truth"]).max(axis=-1).ravel() for a in arcs])
    touch = np.concatenate(
        [np.repeat(marker_separation_px(a["truth"])[:, None] < 3.0, 4, axis=1).ravel() for a in arcs]
    )
    out["last_prediction_error_px"] = {
        name: {f"p{q}": float(np.percentile(err[m], q)) for q in (50, 90, 99)}
        for name, m in {"all": np.ones_like(touch), "apart": ~touch, "touching": touch}.items()
    }
    if "z_frame" in arcs[0] and np.isfinite(arcs[0]["z_frame"]).any():
        out["leave_out_check"] = leave_out_figures(arcs, numbers)
    out["unflagged_beyond_3px_frames"] = unflagged_frames(arcs, threshold)
    out["reliability"] = reliability_bins(arcs)
    return out


def reliability_bins(arcs: list[dict[str, np.ndarray]]) -> list[dict]:
    """The second pass's confidence in bins of 0.1: the ends in each, their fraction within 1 px
    and that minus the bin's mean confidence (0: calibrated)."""
    conf = np.concatenate([a["conf2"].ravel() for a in arcs])
    ok = np.concatenate([within(np.nan_to_num(a["second"] - a["truth"], nan=99.0), 1.0).ravel() for a in arcs])
    found = np.isfinite(conf)
    out = []
    for lo in np.round(np.arange(0.0, 1.0, 0.1), 1):
        m = found & (conf >= lo) & ((conf < lo + 0.1) | (lo >= 0.9))
        share = float(ok[m].mean()) if m.any() else float("nan")
        out.append({"bin": f"{lo:.1f}-{lo + 0.1:.1f}", "ends": int(m.sum()), "within_1px": share,
                    "minus_confidence": share - float(conf[m].mean()) if m.any() else float("nan")})  # fmt: skip
    return out


def unflagged_frames(arcs: list[dict[str, np.ndarray]], threshold: float) -> dict:
    """The frames with an end beyond 3 px not flagged, by how many of their four ends are beyond
    3 px (is the tail whole frames misplaced together, or single ends?), and those ends' errors."""
    counts = {str(m): 0 for m in range(1, 5)}
    errors = []
    for a in arcs:
        err = np.abs(np.nan_to_num(a["second"] - a["truth"], nan=99.0)).max(axis=-1)
        unflagged = (err > 3.0) & (np.nan_to_num(a["conf2"]) >= threshold)
        for k in np.flatnonzero(unflagged.any(axis=1)):
            counts[str(int(np.sum(err[k] > 3.0)))] += 1
        errors += err[unflagged].tolist()
    return {"frames_by_ends_beyond_3px": counts, "ends_px": sorted(round(e, 1) for e in errors)}


def leave_out_figures(arcs: list[dict[str, np.ndarray]], numbers: list[int]) -> dict:
    """Per dose: the leave-frame-out prediction's error and sd (px, larger of col and row; median),
    the ends beyond 3 and 4 sd of it and of their cavity (``z_frame``, ``z_end``), and of the
    ends beyond 3 px how many each z puts beyond 3 and 4."""
    out = {}
    for dose, parity in (("demo_dose", 0), ("quarter_dose", 1)):
        sel = [a for a, n in zip(arcs, numbers) if n % 2 == parity]
        if not sel:
            continue
        cat = {k: np.concatenate([a[k].ravel() for a in sel]) for k in ("frame_err", "frame_sd", "z_frame", "z_end")}
        gross = np.concatenate([(np.abs(np.nan_to_num(a["second"] - a["truth"], nan=99)).max(axis=-1) > 3).ravel()
                                for a in sel])  # fmt: skip
        row: dict = {"frame_prediction_error_px_median": float(np.nanmedian(cat["frame_err"])),
                     "frame_prediction_sd_px_median": float(np.nanmedian(cat["frame_sd"]))}  # fmt: skip
        with np.errstate(invalid="ignore"):
            for z in ("z_frame", "z_end"):
                for cap in (3, 4):
                    row[f"{z}_above_{cap}"] = int(np.sum(cat[z] > cap))
                    row[f"{z}_above_{cap}_of_beyond_3px"] = int(np.sum((cat[z] > cap) & gross))
        row["beyond_3px"] = int(gross.sum())
        out[dose] = row
    return out


def compare_speed(arcs: list[dict[str, np.ndarray]], repeat: int) -> dict:
    """Milliseconds per projection of the fourth, fifth and sixth rounds' second pass and the
    default one, run alternately on the same first tuning arc (``repeat`` times each; median per projection of
    the best run, the reconstructions' share included), and the share of the predictions."""
    import time

    from pm3opt.detect.tracking import predict_with_sd

    geometry = Geometry()
    a = arcs[0]
    n = len(a["images"])
    variants = {"fourth": fourth_round_settings(), "fifth": fifth_round_settings(), "sixth": sixth_round_settings(),
                "default": ReidentifySettings()}  # fmt: skip
    out: dict = {name: {"ms_median": np.inf} for name in variants}
    for _ in range(repeat):
        for name, settings in variants.items():
            r = reidentify_arc([lambda im=im: im for im in a["images"]], geometry, a["ref"], a["first"], a["conf1"],
                               a["time_s"], a["gantry_deg"], a["phi"], settings=settings)  # fmt: skip
            t0 = time.perf_counter()
            predict_with_sd(geometry, a["ref"], a["first"], a["time_s"], a["gantry_deg"], a["phi"],
                            method=settings.prediction, with_sd=settings.gate_sd > 0)  # fmt: skip
            share = 1000 * (time.perf_counter() - t0) / n
            ms = 1000 * float(np.median(r.seconds))
            if ms < out[name]["ms_median"]:
                out[name] = {"ms_median": ms, "prediction_ms_per_projection": share, "rounds": settings.iterations}
    out["ratio_default_to_sixth"] = out["default"]["ms_median"] / out["sixth"]["ms_median"]
    out["ratio_default_to_fifth"] = out["default"]["ms_median"] / out["fifth"]["ms_median"]
    out["ratio_default_to_fourth"] = out["default"]["ms_median"] / out["fourth"]["ms_median"]
    out["load_average"] = os.getloadavg()[0]
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="folder for the rendered tuning images")
    parser.add_argument("--arcs", type=int, default=4)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a DetectorSettings field")
    parser.add_argument("--constant", action="append", default=[], metavar="NAME=VALUE",
                        help="a module constant of pm3opt.detect.endpoints (e.g. BACKGROUND_SMOOTHING_PX)")  # fmt: skip
    parser.add_argument("--noise-free", type=int, default=0, metavar="STEP",
                        help="score every STEP-th frame of the same arcs rendered without noise instead")  # fmt: skip
    parser.add_argument("--misses", action="store_true", help="also: why markers apart go missing at a quarter dose")
    parser.add_argument("--placement", choices=("quarter", "demo"), default=None,
                        help="instead: where the ends lose at this dose (profile refinement, final first pass, "
                        "the raw-image fit started at the true ends)")  # fmt: skip
    parser.add_argument(
        "--separate",
        action="store_true",
        help="instead: score the first pass on a separate simulation of 300 single frames",
    )
    parser.add_argument(
        "--no-markers",
        action="store_true",
        help="instead: count the markers reported on 160 projections without markers in the ROI",
    )
    parser.add_argument(
        "--second-set",
        action="append",
        default=None,
        metavar="NAME=VALUE",
        help="instead: score the second pass with these ReidentifySettings fields (may be "
        "given with no value, '--second-set ='; 'fourth=True' or 'fifth=True' for the fourth or "
        "fifth round's settings)",
    )
    parser.add_argument(
        "--compare-speed",
        type=int,
        default=0,
        metavar="REPEAT",
        help="instead: time the fourth, fifth and sixth rounds' and the default second pass alternately",
    )
    parser.add_argument("--end-to-end", action="store_true",
                        help="with --second-set: also the statistical model's 3D and rotation errors from the "
                        "second pass's ends (all, flagged ends left out) and from the exact ends + 0.3 px")  # fmt: skip
    parser.add_argument("--first", choices=tuple(FIRST_PASSES), default="default",
                        help="with --second-set: the first pass the second starts from (default: the default "
                        "first pass; 'placement': placement_detector(), cached as "
                        "tuning_first_placement_NNN.npz)")  # fmt: skip
    parser.add_argument("--predictions", nargs="+", metavar="METHOD", default=None,
                        help="instead: the second pass's prediction error of these methods (statistical, "
                        "statistical-loo, paper) from the default first pass")  # fmt: skip
    return parser


def _second(args: argparse.Namespace, arcs: list[dict[str, np.ndarray]], parser: argparse.ArgumentParser) -> dict:
    """``--second-set``: the second pass's scores from the ``--first`` first pass."""
    items = [i for i in args.second_set if i and i != "="]
    fourth, fifth = "fourth=True" in items, "fifth=True" in items
    items = [i for i in items if i not in ("fourth=True", "fifth=True")]
    base = fourth_round_settings() if fourth else fifth_round_settings() if fifth else ReidentifySettings()
    second = replace(base, **settings_from(items, ReidentifySettings, parser))  # type: ignore[arg-type]
    done = second_pass_arcs(first_pass(args.cache, arcs, args.first), second)
    info = score_second(done, [a["number"] for a in arcs], FLAG_THRESHOLD)
    info["frames_mended"] = int(sum(a["mended"] for a in done))
    if args.end_to_end:
        info["end_to_end_statistical"] = end_to_end(done)
    return {"first": args.first, "second_settings": items, "fourth": fourth, "fifth": fifth, **info}


def _check_and_set_constants(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """Refuse ``--set`` where it would not apply; set the ``--constant`` values."""
    import pm3opt.detect.endpoints as endpoints

    if args.set and (args.second_set is not None or args.compare_speed or args.predictions):
        parser.error("--set changes the first pass scored here, not the default first pass that "
                     "--second-set, --compare-speed and --predictions start from (cached in --cache)")  # fmt: skip
    if args.first != "default" and args.second_set is None:
        parser.error("--first chooses the first pass that --second-set starts from; give --second-set too")
    for item in args.constant:
        name, _, text = item.partition("=")
        if not hasattr(endpoints, name):
            parser.error(f"--constant: no constant {name!r} in pm3opt.detect.endpoints")
        setattr(endpoints, name, parse_value(text))


def main() -> None:
    parser = _parser()
    args = parser.parse_args()
    _check_and_set_constants(args, parser)
    changes = settings_from(args.set, DetectorSettings, parser)
    if args.separate or args.no_markers:
        fixed = DetectorSettings(**changes)  # type: ignore[arg-type]
        args.cache.mkdir(parents=True, exist_ok=True)
        info = score_separate(separate_frames(args.cache), fixed) if args.separate else false_markers(args.cache, fixed)
        print(json.dumps({"settings": changes, **info}, indent=1))
        return
    arcs = tuning_arcs(args.cache, args.arcs)
    if args.noise_free:
        arcs = noise_free_arcs(args.cache, arcs, args.noise_free)
    settings = DetectorSettings(**changes)  # type: ignore[arg-type]
    if args.compare_speed:
        print(json.dumps(compare_speed(first_pass(args.cache, arcs), args.compare_speed), indent=1))
        return
    if args.second_set is not None:
        print(json.dumps(_second(args, arcs, parser), indent=1, default=float))
        return
    if args.placement:
        print(json.dumps({"settings": changes, **placement_stages(arcs, settings, args.placement)}, indent=1))
        return
    if args.predictions:
        print(json.dumps(prediction_errors(first_pass(args.cache, arcs), args.predictions), indent=1))
        return
    out = {"settings": changes, "constants": args.constant, **score(arcs, settings)}
    if args.misses:
        out["quarter_dose_misses"] = miss_causes(arcs, settings)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
