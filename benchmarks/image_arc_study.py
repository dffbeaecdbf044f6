"""Image arcs, held out: K rendered arcs per spacing, each with its own seeded motion (issue 15).

The accuracy harness's image-arc figures rest on two arcs of one motion. Here every arc
has its OWN motion, drawn from a seed that no choice of the project was made on
(default seeds 5000, 5001, ... for the 0.5 s arcs and 5100, 5101, ... for the 3 s arcs;
the tuning image arcs of ``calibration_study.py`` are render seeds 100-109, the harness's
arcs 40 and 60), and its own render seed (the same integer; the motion is drawn from
``default_rng([seed, 15])``, the images from ``seed``):

- breathing (Lujan, cos^4) with peak-to-peak ranges 1.5 / 5 / 12 mm (lr / ap / si), each
  times a factor in [0.8, 1.2]; period in [3.5, 5] s; a random phase; lr leads by 0.3 s;
- the gantry starts at a random angle and turns 6 deg/s;
- a rotation correlated with the breathing: per axis ``a``,
  ``w_a (cos th_a s(t) + sin th_a s(t - lag_a))`` with ``s`` the si breathing about its
  mean, ``w_a ~ N(0, 1)``, the mix ``th_a`` in [-90, 90] deg and the lag in [0.2, 1.2] s
  (both per axis), scaled to a 3D RMS over the arc's frames drawn in [2.5, 3.5] deg.

Each arc is rendered once (``write_image_arc``, TIFF, cached under ``--work``; re-rendered
when the cached truth differs), identified by the first pass and by the tracking-aided
second pass (``detect_images(..., second_pass=True)``, whose run also holds the first
pass's pixels) and reconstructed with every 6-DoF setting of the harness. Printed: per
arc, the true rotation's RMS, the per-frame rotation bound at the measured
identification error, and per setting the rotation RMS error and 3D RMS; per spacing,
pass and setting the arcs with skill (error below the true RMS), the mean and max of
error / bound and the mean 3D RMS; the statistical models' 2-sd coverage per component
pooled over the frames of all arcs (calibrated and Laplace sd) with the per-arc range
and the RMS of err / sd. The figures are on the detector as it is in the code run.

Usage (from the repository root; about 2 minutes per arc pair on a shared 2-core machine)::

    nice -n 10 python benchmarks/image_arc_study.py [--arcs 10] [--first-seed 5000] [--tuning]
        [--work DIR] [--figure docs/studies/image-arcs-heldout.png] [--json out.json]

``--tuning`` runs tuning arcs instead, with the same generator at the seeds reserved for
choices (0.5 s at 300, 301, ...; 3 s at 400, 401, ...; only 300-499 allowed, never the
held-out or the harness's seeds; held-out runs refuse 300-499):
``benchmarks/sd_rechoice_study.py`` re-chooses the sd calibration on them.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy_harness import SETTINGS, Case, bound_rms_deg, evaluate, identified_case, pose_errors, rotation_rms_deg

#: Where rendered images are cached by default (the system's temporary folder).
SCRATCH = Path(tempfile.gettempdir())

#: The 6-DoF settings of the harness (the translation-only ones have no rotation to judge).
STUDY_SETTINGS = ("paper-temporal", "paper-rigid [fast]", "real-data-6dof", "statistical", "statistical+layout")
#: Settings with per-frame sd, whose coverage is pooled.
SD_SETTINGS = ("statistical", "statistical+layout")
COMPONENTS = ("t_lr", "t_ap", "t_si", "rot_lr", "rot_ap", "rot_si")
#: (frames, spacing s, seed offset from --first-seed): the two spacings of the issue.
SPACINGS = ((60, 0.5, 0), (40, 3.0, 100))
#: Seeds used by earlier choices or reports (tuning image arcs, harness arcs): refused here.
USED_SEEDS = frozenset(range(100, 200)) | {40, 60}
#: Seeds reserved for tuning arcs with their own motions (``--tuning``: 0.5 s at 300-399, 3 s at 400-499);
#: refused for held-out runs, and tuning runs allow nothing else.
TUNING_SEEDS = frozenset(range(300, 500))
#: The held-out seeds of the report (0.5 s at 5000-5099, 3 s at 5100-5199): refused for tuning runs.
HELD_OUT_FIRST_SEED = 5000


@dataclass(frozen=True)
class ArcMotion:
    """A seeded arc: times, gantry angles, rotations (N, 3, 3), translations (N, 3) mm and the drawn parameters."""

    seed: int
    time_s: np.ndarray
    gantry_deg: np.ndarray
    rotations: np.ndarray
    translations_mm: np.ndarray
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def rotation_rms_deg(self) -> float:
        """RMS over frames of the 3D angle of the true rotation."""
        return rotation_rms_deg(np.broadcast_to(np.eye(3), self.rotations.shape), self.rotations)


def _si_about_mean(time_s: np.ndarray, range_mm: float, period_s: float, phase_s: float) -> np.ndarray:
    """Lujan's si breathing (power 2) minus its mean over a period (the mean of cos^4 is 3/8)."""
    return range_mm * (3.0 / 8.0 - np.cos(np.pi * (time_s + phase_s) / period_s) ** 4)


def seeded_motion(seed: int, n_frames: int, interval_s: float) -> ArcMotion:
    """The arc motion of ``seed`` (module docstring): breathing, gantry and a breathing-correlated rotation."""
    from pm3opt.simulate import lujan_breathing_mm, rotations_from_angles

    rng = np.random.default_rng([seed, 15])
    ranges = np.array([1.5, 5.0, 12.0]) * rng.uniform(0.8, 1.2, 3)
    period = float(rng.uniform(3.5, 5.0))
    phase = float(rng.uniform(0.0, period))
    start = float(rng.uniform(0.0, 360.0))
    weight, mix = rng.normal(size=3), rng.uniform(-np.pi / 2, np.pi / 2, 3)
    lag = rng.uniform(0.2, 1.2, 3)
    target = float(rng.uniform(2.5, 3.5))
    time_s = np.arange(n_frames) * interval_s
    translations = lujan_breathing_mm(time_s, ranges, period, 2, (phase + 0.3, phase, phase))
    now = _si_about_mean(time_s, ranges[2], period, phase)
    angles = np.stack(
        [w * (np.cos(m) * now + np.sin(m) * _si_about_mean(time_s - d, ranges[2], period, phase))
         for w, m, d in zip(weight, mix, lag)],
        axis=1,
    )  # fmt: skip
    angles *= target / np.sqrt(np.mean(np.sum(angles**2, axis=1)))
    params = {"ranges_mm": ranges.tolist(), "period_s": period, "phase_s": phase, "start_gantry_deg": start,
              "weight": weight.tolist(), "mix_deg": np.degrees(mix).tolist(), "lag_s": lag.tolist(),
              "rotation_rms_target_deg": target}  # fmt: skip
    gantry = (start + 6.0 * time_s) % 360.0
    return ArcMotion(seed, time_s, gantry, rotations_from_angles(angles), translations, params)


def true_points(motion: ArcMotion) -> np.ndarray:
    """The two markers' endpoints moved by the motion, (N, 4, 3) mm."""
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM

    return np.einsum("kab,ib->kia", motion.rotations, TWO_MARKER_REFERENCE_MM) + motion.translations_mm[:, None]


def render(folder: Path, motion: ArcMotion) -> None:
    """Render the arc into ``folder/images`` once; re-render when the cached truth is not this motion's."""
    from pm3opt.geometry import Geometry
    from pm3opt.simulate.images import write_image_arc

    truth = true_points(motion)
    saved = folder / "truth.npy"
    if (folder / "images" / "frames.csv").exists() and saved.exists() and np.array_equal(np.load(saved), truth):
        return
    print(f"  rendering {len(truth)} projections into {folder}", file=sys.stderr, flush=True)
    write_image_arc(folder / "images", Geometry(), truth, motion.time_s, motion.gantry_deg,
                    rotations=motion.rotations, image_format="tiff", seed=motion.seed)  # fmt: skip
    np.save(saved, truth)


def identification_errors(case: Case, motion: ArcMotion, pixels: np.ndarray, run: Any) -> dict[str, Any]:
    """The identification's 2D errors against the exact projections: RMS per coordinate (px), the median of
    an end's error, the share of found ends more than 3 px off, and per frame the largest end error."""
    from pm3opt.geometry import Geometry

    geometry, keep = Geometry(), np.asarray(run.frame)
    exact = geometry.project(true_points(motion)[keep], (motion.gantry_deg[keep] + geometry.kv_offset_deg)[:, None])
    norm = np.linalg.norm(pixels - exact, axis=-1)
    found = np.isfinite(norm)
    return {"rms_px": case.noise_px, "found": float(found.mean()), "median_px": float(np.median(norm[found])),
            "over_3px": float(np.mean(norm[found] > 3.0)),
            "frame_max_px": np.where(found, norm, 0.0).max(axis=1)}  # fmt: skip


def arc_cases(folder: Path, motion: ArcMotion, name: str) -> dict[str, tuple[Case, dict[str, Any]]]:
    """The arc identified by the first pass and by the second pass: per pass the case and its
    :func:`identification_errors`."""
    from pm3opt.detect import detect_images
    from pm3opt.geometry import Geometry
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM

    render(folder, motion)
    run = detect_images(folder / "images", Geometry(), TWO_MARKER_REFERENCE_MM, second_pass=True)
    truth = true_points(motion)
    cases = {}
    for label, pixels in (("first", run.first_pass), ("second", run.pixels)):
        case = identified_case(f"{name} {label} pass", pixels, run, motion.gantry_deg, truth, motion.rotations,
                               motion.translations_mm)  # fmt: skip
        cases[label] = (case, identification_errors(case, motion, pixels, run))
    return cases


def evaluate_case(case: Case, true_rms: float, ident: dict[str, Any]) -> dict[str, Any]:
    """Every study setting on one case: the harness's figures, and per-frame errors and sd for the pooling
    (with each frame's largest end error), the statistical model's noise estimate in detector px."""
    from pm3opt.geometry import Geometry

    bound = bound_rms_deg(case)
    assert case.truth_rotations is not None and case.truth_translations_mm is not None
    row: dict[str, Any] = {"case": case.name, "noise_px": case.noise_px, "bound_deg": bound, "true_rms_deg": true_rms,
                           "identification": {k: v for k, v in ident.items() if k != "frame_max_px"}}  # fmt: skip
    frames: dict[str, dict[str, np.ndarray]] = {}
    geometry = Geometry()
    for label in STUDY_SETTINGS:
        fit = SETTINGS[label](case.problem)
        row[label] = {k: v for k, v in evaluate(fit, case, bound).items() if k in ("rms_3d_mm", "rot_rms_deg")}
        row[label]["rot_over_bound"] = row[label]["rot_rms_deg"] / bound if bound else None
        if label in SD_SETTINGS and fit.pose_sd is not None and fit.pose_sd_laplace is not None:
            err = pose_errors(fit.result, case.truth_rotations, case.truth_translations_mm)
            frames[label] = {"err": err, "sd": fit.pose_sd, "laplace": fit.pose_sd_laplace,
                             "frame_max_px": ident["frame_max_px"]}  # fmt: skip
            prior = fit.info.get("rotation_prior") or {}
            row[label].update(
                sigma_d_px=fit.noise_mm * geometry.sid_mm / geometry.sad_mm / geometry.pixel_mm,
                coupling_share=prior.get("coupling_share"), axis_spread_ratio=prior.get("axis_spread_ratio"),
            )  # fmt: skip
    row["_frames"] = frames
    return row


def run_study(
    arcs: int, first_seed: int, work: Path, spacings: tuple[tuple[int, float, int], ...] = SPACINGS
) -> dict[str, list[dict[str, Any]]]:
    """Per group (``"0.5 s, first pass"`` ...), the evaluated rows of every arc; ``spacings`` as :data:`SPACINGS`."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for n_frames, interval, offset in spacings:
        for k in range(arcs):
            seed = first_seed + offset + k
            start = time.perf_counter()
            motion = seeded_motion(seed, n_frames, interval)
            folder = work / f"arc-{interval:g}s-seed{seed}"
            cases = arc_cases(folder, motion, f"{interval:g} s seed {seed}")
            for label, (case, ident) in cases.items():
                row = evaluate_case(case, motion.rotation_rms_deg, ident)
                row["seed"] = seed
                groups.setdefault(f"{interval:g} s, {label} pass", []).append(row)
            print(f"  {interval:g} s seed {seed}: {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    return groups


# ---------------------------------------------------------------------------- printing
def print_arcs(groups: dict[str, list[dict[str, Any]]]) -> None:
    """Per arc: identification error, true RMS, bound, then per setting rotation error (deg) / 3D RMS (mm)."""
    short = {"paper-temporal": "temporal", "paper-rigid [fast]": "rigid", "real-data-6dof": "rd6dof",
             "statistical": "stat", "statistical+layout": "stat+lay"}  # fmt: skip
    print("\nPer arc: rotation RMS error deg / 3D RMS mm per setting (true: the true rotation's RMS; "
          "bound: per-frame CRB at the measured identification error)")  # fmt: skip
    print(f"{'arc':<52}{'true':>6}{'bound':>7}" + "".join(f"{short[s]:>15}" for s in STUDY_SETTINGS))
    for rows in groups.values():
        for r in rows:
            cells = "".join(f"{r[s]['rot_rms_deg']:>8.2f} /{r[s]['rms_3d_mm']:>5.2f}" for s in STUDY_SETTINGS)
            print(f"{r['case']:<52}{r['true_rms_deg']:>6.2f}{r['bound_deg']:>7.2f}{cells}")


def summary_rows(groups: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Per group and setting: arcs with skill, mean / max of error over bound, mean rotation error and 3D RMS."""
    out = []
    for group, rows in groups.items():
        for s in STUDY_SETTINGS:
            rot = np.array([r[s]["rot_rms_deg"] for r in rows])
            ratio = rot / np.array([r["bound_deg"] for r in rows])
            true = np.array([r["true_rms_deg"] for r in rows])
            out.append({"group": group, "setting": s, "arcs": len(rows), "skill": int(np.sum(rot < true)),
                        "mean_over_bound": float(ratio.mean()), "max_over_bound": float(ratio.max()),
                        "within_1p5_bound": int(np.sum(ratio <= 1.5)), "mean_rot_deg": float(rot.mean()),
                        "mean_true_deg": float(true.mean()),
                        "mean_3d_mm": float(np.mean([r[s]["rms_3d_mm"] for r in rows]))})  # fmt: skip
    return out


def print_summary(groups: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    rows = summary_rows(groups)
    print("\nSummary per spacing, pass and setting (skill: rotation error below the true rotation's RMS)")
    print(f"{'group':<22}{'setting':<21}{'skill':>8}{'<=1.5 bnd':>10}{'err/bnd mean':>13}{'max':>6}"
          f"{'rot deg':>9}{'true deg':>9}{'3D mm':>7}")  # fmt: skip
    for r in rows:
        print(f"{r['group']:<22}{r['setting']:<21}{r['skill']:>4} of {r['arcs']:<2}{r['within_1p5_bound']:>5} of "
              f"{r['arcs']:<2}{r['mean_over_bound']:>10.2f}{r['max_over_bound']:>7.2f}{r['mean_rot_deg']:>9.2f}"
              f"{r['mean_true_deg']:>9.2f}{r['mean_3d_mm']:>7.3f}")  # fmt: skip
    noise = {g: [r["noise_px"] for r in rs] for g, rs in groups.items()}
    for g, v in noise.items():
        print(f"  {g}: identification error {np.mean(v):.2f} px mean ({min(v):.2f}-{max(v):.2f})")
    return rows


def pooled_coverage(rows: list[dict[str, Any]], setting: str, key: str) -> dict[str, Any]:
    """2-sd coverage (%) per component over the frames of all arcs, the per-arc range and the RMS of err / sd."""
    z = [r["_frames"][setting]["err"] / r["_frames"][setting][key] for r in rows if setting in r["_frames"]]
    inside = [np.abs(zi) <= 2.0 for zi in z]
    per_arc = np.array([100.0 * i.mean(axis=0) for i in inside])
    allz = np.concatenate(z)
    return {"pooled": (100.0 * np.concatenate(inside).mean(axis=0)).tolist(), "frames": len(allz),
            "arc_min": per_arc.min(axis=0).tolist(), "arc_max": per_arc.max(axis=0).tolist(),
            "z_rms": np.sqrt(np.mean(allz**2, axis=0)).tolist()}  # fmt: skip


def print_coverage(groups: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    print("\n2-sd coverage % per component, pooled over the frames of all arcs (acceptance 90-98 % each);")
    print("  [per-arc min-max]; z: RMS of err / sd (1 when calibrated); 'laplace': the uncalibrated sd")
    print(f"{'group, setting, sd':<56}" + "".join(f"{c:>20}" for c in COMPONENTS) + "  within")
    out: dict[str, Any] = {}
    for group, rows in groups.items():
        for setting in SD_SETTINGS:
            for key in ("sd", "laplace"):
                cov = pooled_coverage(rows, setting, key)
                out[f"{group} | {setting} | {key}"] = cov
                parts = zip(cov["pooled"], cov["arc_min"], cov["arc_max"], cov["z_rms"])
                cells = "".join(f"{p:5.1f} [{lo:3.0f}-{hi:3.0f}] {z:4.2f}" for p, lo, hi, z in parts)
                inside = sum(90.0 <= p <= 98.0 for p in cov["pooled"])
                label = f"{group}, {setting}{'' if key == 'sd' else ', laplace'} ({cov['frames']} fr)"
                print(f"{label:<56}{cells}  {inside} of 6")
    return out


def print_diagnosis(groups: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Why a coverage misses: the identification error against the model's noise estimate, the coupling share
    and axis-spread ratio, and the calibrated sd's coverage on frames with every end within 3 px and the rest."""
    print("\nDiagnosis (statistical): identification error (RMS / median end error, px; share of found ends > 3 px)")
    print("  against the model's sigma_d in detector px; mean coupling share and axis-spread ratio (lr, ap, si);")
    print("  2-sd coverage of the calibrated sd on frames whose ends are all within 3 px / on the other frames")
    out: dict[str, Any] = {}
    for group, rows in groups.items():
        ident = [r["identification"] for r in rows]
        stat = [r["statistical"] for r in rows]
        share = [x["coupling_share"] for x in stat if x.get("coupling_share") is not None]
        ratio = [x["axis_spread_ratio"] for x in stat if x.get("axis_spread_ratio") is not None]
        err = np.concatenate([r["_frames"]["statistical"]["err"] for r in rows])
        sd = np.concatenate([r["_frames"]["statistical"]["sd"] for r in rows])
        clean = np.concatenate([r["_frames"]["statistical"]["frame_max_px"] for r in rows]) <= 3.0
        inside = np.abs(err) <= 2.0 * sd
        split = {k: (100.0 * inside[m].mean(axis=0)).tolist() if m.any() else None
                 for k, m in (("clean", clean), ("outlier", ~clean))}  # fmt: skip
        d = {"rms_px": float(np.mean([i["rms_px"] for i in ident])),
             "median_px": float(np.mean([i["median_px"] for i in ident])),
             "over_3px": float(np.mean([i["over_3px"] for i in ident])),
             "sigma_d_px": float(np.mean([x["sigma_d_px"] for x in stat])),
             "coupling_share": float(np.mean(share)) if share else None,
             "axis_spread_ratio": np.mean(ratio, axis=0).tolist() if ratio else None,
             "clean_frames": int(clean.sum()), "outlier_frames": int((~clean).sum()), "coverage": split}  # fmt: skip
        out[group] = d
        ax = "-" if d["axis_spread_ratio"] is None else "/".join(f"{v:.2f}" for v in d["axis_spread_ratio"])
        cs = "-" if d["coupling_share"] is None else f"{d['coupling_share']:.2f}"
        print(f"  {group}: identification {d['rms_px']:.2f} / {d['median_px']:.2f} px, {100 * d['over_3px']:.1f} % "
              f"> 3 px; sigma_d {d['sigma_d_px']:.2f} px; coupling share {cs}; axis ratio {ax}")  # fmt: skip
        for k, n in (("clean", d["clean_frames"]), ("outlier", d["outlier_frames"])):
            cov = split[k]
            cells = "-" if cov is None else " ".join(f"{c:5.1f}" for c in cov)
            print(f"    {k + ' frames':<15}({n:4d}) {cells}")
    return out


def plot(path: Path, groups: dict[str, list[dict[str, Any]]]) -> None:
    """Rotation RMS error against the true rotation's RMS, one panel per setting, one point per arc and pass."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(STUDY_SETTINGS), figsize=(3.1 * len(STUDY_SETTINGS), 3.6), sharey=True)
    style = {"0.5 s, first pass": ("o", "none", "C0"), "0.5 s, second pass": ("o", "C0", "C0"),
             "3 s, first pass": ("s", "none", "C3"), "3 s, second pass": ("s", "C3", "C3")}  # fmt: skip
    cap = 8.0  # errors above are drawn at the cap
    for ax, setting in zip(axes, STUDY_SETTINGS):
        ax.fill_between([2.3, 3.7], [2.3, 3.7], [0, 0], color="0.92", zorder=0)
        ax.plot([2.3, 3.7], [2.3, 3.7], color="0.5", lw=0.8)
        for group, rows in groups.items():
            marker, face, edge = style.get(group, ("^", "k", "k"))
            error = [min(r[setting]["rot_rms_deg"], cap) for r in rows]
            ax.scatter([r["true_rms_deg"] for r in rows], error, marker=marker, facecolors=face, edgecolors=edge,
                       s=22, label=group, zorder=2)  # fmt: skip
        ax.set_title(setting, fontsize=10)
        ax.set_xlim(2.3, 3.7)
        ax.set_ylim(0, cap * 1.03)
        ax.set_xlabel("true rotation RMS, deg")
    axes[0].set_ylabel("rotation RMS error, deg")
    axes[-1].legend(fontsize=7, loc="upper right")
    fig.suptitle("Held-out image arcs: grey = skill (error below the true rotation's RMS); points above the "
                 "8 deg line are drawn on it", fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def check_seeds(arcs: int, first_seed: int, tuning: bool) -> str | None:
    """Why these arcs' seeds may not be used (None when they may): tuning runs only within
    :data:`TUNING_SEEDS`, other runs never on :data:`USED_SEEDS` or the tuning seeds."""
    if arcs < 1:
        return "--arcs must be >= 1"
    seeds = {first_seed + off + k for _, _, off in SPACINGS for k in range(arcs)}
    if tuning and not seeds <= TUNING_SEEDS:
        return "with --tuning the seeds must lie within the reserved tuning range 300-499 (--arcs at most 100)"
    if not tuning and (seeds & (USED_SEEDS | TUNING_SEEDS) or min(seeds) < 0):
        return "the seeds must avoid 40, 60, 100-199 and the tuning range 300-499 (used for choices)"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arcs", type=int, default=10, help="arcs per spacing (default 10)")
    parser.add_argument(
        "--first-seed", type=int,
        help="seed of the first 0.5 s arc (default 5000, with --tuning 300; the 3 s arcs start 100 later); seeds "
        "40, 60 and 100-199 (the harness's and the old tuning arcs) are refused, and 300-499 unless --tuning",
    )  # fmt: skip
    parser.add_argument(
        "--tuning", action="store_true",
        help="tuning arcs: seeds only within the reserved tuning range 300-499 (0.5 s at 300+, 3 s at 400+), "
        "never the harness's or the held-out ones; for choices, not for reports",
    )  # fmt: skip
    parser.add_argument("--work", type=Path, default=SCRATCH / "pm3opt-image-arcs", help="cache of rendered images")
    parser.add_argument("--figure", type=Path, help="draw error against true rotation RMS to this PNG")
    parser.add_argument("--json", type=Path, help="also write every figure here")
    args = parser.parse_args(argv)
    if args.first_seed is None:
        args.first_seed = 300 if args.tuning else HELD_OUT_FIRST_SEED
    error = check_seeds(args.arcs, args.first_seed, args.tuning)
    if error:
        parser.error(error)
    start = time.perf_counter()
    groups = run_study(args.arcs, args.first_seed, args.work)
    kind = "Tuning" if args.tuning else "Held-out"
    print(f"{kind} image arcs: {args.arcs} per spacing, seeds {args.first_seed}+ (0.5 s, 60 projections) and "
          f"{args.first_seed + 100}+ (3 s, 40 projections)")  # fmt: skip
    print_arcs(groups)
    summary = print_summary(groups)
    coverage = print_coverage(groups)
    diagnosis = print_diagnosis(groups)
    if args.figure:
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        plot(args.figure, groups)
    if args.json:
        plain = {g: [{k: v for k, v in r.items() if k != "_frames"} for r in rows] for g, rows in groups.items()}
        everything = {"arcs": plain, "summary": summary, "coverage": coverage, "diagnosis": diagnosis}
        args.json.write_text(json.dumps(everything, indent=1))
    print(f"  (whole study: {time.perf_counter() - start:.0f} s)", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
