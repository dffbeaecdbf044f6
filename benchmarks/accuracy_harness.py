"""Acceptance harness: every setting on every acceptance case of the accuracy model (issue 15).

Cases (none of them was used to choose a setting: the statistical model's settings were
chosen on simulations with other seeds, 100-199, and the KIM cases were not looked at):

- ``sim1``: Simulation I, noise-free TM, TRM, RM-all, RM-ap, RM-si (seed 1000);
- ``sim2``: Simulation II, TRM at 2D noise 0.22, 0.388, 0.44, 0.776 mm, ``--seeds`` seeds
  each (1000, 1001, ...);
- ``images``: image arcs of the project's simulator (two 10 mm markers, breathing range
  1.5/5/12 mm, rotation correlated with breathing, 3 deg RMS), 60 projections 0.5 s apart
  and 40 projections 3 s apart: rendered, identified by ``pm3opt detect``'s pipeline, then
  reconstructed (the images are cached under ``--work``);
- ``kim``: the 9 Varian KIM cases as docs/kim.md counts them (``Dyn_Large_SI`` once, the
  three offset-flagged cases with the per-axis mean error removed).

For every case and setting: 3D RMS point error (mm), rotation RMS error (3D angle, deg),
mean absolute angle errors per axis (the paper's Table 3 reading), rotation error / the
per-frame Cramér–Rao bound (at the injected noise, or at the measured RMS error of the
identification against the truth), and the share of true pose components within 2
reported sd (per component; settings with per-frame uncertainty). Then one summary table
and the default rule of the issue: the mean over cases of error / best error of any
setting on that case, and the cases where a setting is worse than paper-temporal.

Usage (from the repository root)::

    python benchmarks/accuracy_harness.py [--groups sim1,sim2,images,kim] [--seeds 20]
        [--data ../shared/data/kim-qa] [--work DIR] [--json results.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from pm3opt.bound import pose_bound
from pm3opt.metrics import angle_differences_deg
from pm3opt.pm3 import solve_pm3
from pm3opt.problem import Problem
from pm3opt.statistical import LAYOUT_SD_MM, ModelFit, StatisticalSettings, fit_model

#: Where rendered images are cached by default (the system's temporary folder).
SCRATCH = Path(tempfile.gettempdir())

#: Settings of the table, by label: a function problem -> ModelFit.
SETTINGS: dict[str, Callable[[Problem], ModelFit]] = {
    "PM3 (T only)": lambda p: ModelFit("pm3", p, solve_pm3(p), float("nan")),
    "paper-temporal": lambda p: fit_model(p, "paper-temporal"),
    "paper-rigid [fast]": lambda p: fit_model(p, "paper-rigid", solver="fast"),
    "real-data (T only)": lambda p: fit_model(p, "real-data"),
    "real-data-6dof": lambda p: fit_model(p, "real-data-6dof"),
    "statistical": lambda p: fit_model(p, "statistical"),
    "statistical+layout": lambda p: fit_model(
        p, "statistical", settings=StatisticalSettings(layout_sd_mm=LAYOUT_SD_MM)
    ),
}

PAPER_TABLE3 = {0.22: (0.65, 0.49, 0.59), 0.388: (1.1, 1.2, 0.9), 0.44: (1.1, 1.1, 1.1), 0.776: (2.51, 1.90, 1.93)}


@dataclass
class Case:
    """One acceptance case: the problem, the truth and the 2D noise for the bound."""

    group: str
    name: str
    problem: Problem
    truth_points_mm: np.ndarray
    truth_rotations: np.ndarray | None
    truth_translations_mm: np.ndarray | None
    noise_px: float | None
    remove_bias: bool = False
    kim_rms_mm: float | None = None


def rotation_rms_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    """RMS over frames of the 3D angle of ``R_est R_true^T``."""
    cos = (np.einsum("kab,kab->k", estimate, truth) - 1.0) / 2.0
    return float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) ** 2)))


def rms_3d_mm(estimate: np.ndarray, truth: np.ndarray, remove_bias: bool) -> float:
    err = (estimate - truth).reshape(-1, 3)
    if remove_bias:
        err = err - err.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def bound_rms_deg(case: Case) -> float | None:
    """RMS over frames of the per-frame CRB of the 3D rotation at the truth."""
    if case.truth_rotations is None or case.noise_px is None or case.problem.geometry is None:
        return None
    p = case.problem
    b = pose_bound(
        p.geometry, p.reference_mm, case.truth_rotations, case.truth_translations_mm, p.kv_source_deg,
        case.noise_px, mask=p.mask,
    )  # fmt: skip
    ok = np.isfinite(b.rotation_3d_deg)
    return float(np.sqrt(np.mean(b.rotation_3d_deg[ok] ** 2)))


def pose_errors(result: Any, truth_rotations: np.ndarray, truth_translations_mm: np.ndarray) -> np.ndarray:
    """Per-frame pose errors in the contract's sd order, shape (N, 6): translations (mm), then
    the rotation vector of ``R_est R_true^T`` about the patient axes (deg)."""
    t_err = result.translations_mm - truth_translations_mm
    w_err = Rotation.from_matrix(result.rotations @ truth_rotations.transpose(0, 2, 1)).as_rotvec(degrees=True)
    return np.concatenate([t_err, w_err], axis=1)


def coverage(fit: ModelFit, case: Case, laplace: bool = False) -> list[float] | None:
    """Share of frames whose true pose component lies within 2 reported sd, per component.

    ``laplace``: of the uncalibrated sd (the Laplace posterior alone, as reported before the
    calibration), where the model has them.
    """
    sd = fit.pose_sd_laplace if laplace else fit.pose_sd
    if sd is None or case.truth_rotations is None or case.truth_translations_mm is None:
        return None
    err = pose_errors(fit.result, case.truth_rotations, case.truth_translations_mm)
    return np.mean(np.abs(err) <= 2.0 * sd, axis=0).tolist()


def evaluate(fit: ModelFit, case: Case, bound: float | None) -> dict[str, Any]:
    r = fit.result
    row: dict[str, Any] = {"rms_3d_mm": rms_3d_mm(r.points_mm, case.truth_points_mm, case.remove_bias)}
    # The pose applied to the plan's layout (the fitted points follow the learnt layout instead).
    posed = np.einsum("kab,ib->kia", r.rotations, case.problem.reference_mm) + r.translations_mm[:, None]
    row["rms_plan_layout_mm"] = rms_3d_mm(posed, case.truth_points_mm, case.remove_bias)
    if case.truth_rotations is not None:
        rot = rotation_rms_deg(r.rotations, case.truth_rotations)
        row.update(
            rot_rms_deg=rot,
            mean_abs_deg=np.mean(np.abs(angle_differences_deg(r.rotations, case.truth_rotations)), axis=0).tolist(),
            rot_over_bound=None if not bound else rot / bound,
            coverage=coverage(fit, case),
            coverage_laplace=coverage(fit, case, laplace=True),
        )
    row["seconds"] = r.seconds
    return row


# ---------------------------------------------------------------------------- cases
def sim1_cases() -> list[Case]:
    from pm3opt.simulate import simulate

    out = []
    for name in ("TM", "TRM", "RM-all", "RM-ap", "RM-si"):
        sim = simulate(name, seed=1000)
        out.append(Case("sim1", name, sim.problem, sim.truth_points_mm, sim.truth_rotations,
                        sim.truth_translations_mm, None))  # fmt: skip
    return out


def sim2_cases(seeds: int) -> list[Case]:
    from pm3opt.simulate import PAPER_NOISE_MM, simulate

    out = []
    for noise in PAPER_NOISE_MM:
        for seed in range(1000, 1000 + seeds):
            sim = simulate("TRM", noise_mm=noise, seed=seed)
            out.append(Case("sim2", f"TRM σ={noise:g} #{seed}", sim.problem, sim.truth_points_mm, sim.truth_rotations,
                            sim.truth_translations_mm, noise / sim.geometry.pixel_mm))  # fmt: skip
    return out


def image_arc_truth(n_frames: int, interval_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Times, gantry angles, rotations and translations of an image arc: breathing 1.5/5/12 mm,
    rotation correlated with it (per-axis weights 0.7/0.4/0.6 of the si phase, scaled to 3 deg RMS)."""
    from pm3opt.simulate import lujan_breathing_mm, rotations_from_angles

    time_s = np.arange(n_frames) * interval_s
    gantry = (6.0 * time_s) % 360.0
    translations = lujan_breathing_mm(time_s, (1.5, 5.0, 12.0))
    phase = translations[:, 2] - translations[:, 2].mean()
    lag = np.interp(time_s - 0.8, time_s, phase)  # the rotation lags the si motion a little
    angles = np.stack([0.7 * phase, 0.4 * lag, 0.6 * (phase - lag)], axis=1)
    angles *= 3.0 / np.sqrt(np.mean(np.sum(angles**2, axis=1)))
    return time_s, gantry, rotations_from_angles(angles), translations


def rendered_arc(
    folder: Path, n_frames: int, interval_s: float, seed: int, second_pass: bool = False
) -> tuple[Any, np.ndarray, np.ndarray]:
    """An image arc of :func:`image_arc_truth` rendered into ``folder`` (once, then cached) and identified.

    ``second_pass``: identified as ``pm3opt detect --second-pass`` does (first pass, reconstruction,
    prediction, re-identification), else by the per-frame first pass alone (``pm3opt detect``).
    Returns the identification's run, the true points (N, n, 3) and the true gantry angles.
    """
    from pm3opt.detect import detect_images
    from pm3opt.geometry import Geometry
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, write_image_arc

    geometry, x = Geometry(), TWO_MARKER_REFERENCE_MM
    time_s, gantry, rotations, translations = image_arc_truth(n_frames, interval_s)
    truth = np.einsum("kab,ib->kia", rotations, x) + translations[:, None, :]
    if not (folder / "images" / "frames.csv").exists():
        print(f"  rendering {n_frames} projections into {folder}", file=sys.stderr, flush=True)
        write_image_arc(folder / "images", geometry, truth, time_s, gantry, rotations=rotations,
                        image_format="tiff", seed=seed)  # fmt: skip
    return detect_images(folder / "images", geometry, x, second_pass=second_pass), truth, gantry


def identified_case(
    name: str,
    pixels: np.ndarray,
    run: Any,
    gantry_deg: np.ndarray,
    truth: np.ndarray,
    rotations: np.ndarray,
    translations: np.ndarray,
) -> Case:
    """An image arc's case from identified ``pixels`` (N', n, 2) of ``run``'s frames: the problem, the truth
    at those frames and the measured RMS identification error (px) against the exact projections, for the
    bound. ``name`` gets the share found and that error appended."""
    from pm3opt.geometry import Geometry
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM

    geometry, x = Geometry(), TWO_MARKER_REFERENCE_MM
    keep = np.asarray(run.frame)  # the arc's frames are numbered 0, 1, ... in time order
    exact = geometry.project(truth[keep], (gantry_deg[keep] + geometry.kv_offset_deg)[:, None])
    found = np.isfinite(pixels[..., 0])
    noise_px = float(np.sqrt(np.mean((pixels - exact)[found] ** 2)))
    problem = Problem.from_detections(geometry, x, pixels, run.time_s, run.gantry_deg, frame=run.frame)
    label = f"{name} ({100 * found.mean():.0f}% found, {noise_px:.2f} px)"
    return Case("images", label, problem, truth[keep], rotations[keep], translations[keep], noise_px)


def image_cases(work: Path, second_pass: bool = False) -> list[Case]:
    out = []
    for n_frames, interval in ((60, 0.5), (40, 3.0)):
        _, _, rotations, translations = image_arc_truth(n_frames, interval)
        folder = work / f"arc-{interval:g}s"
        run, truth, gantry = rendered_arc(folder, n_frames, interval, seed=n_frames, second_pass=second_pass)
        detector = ", second pass" if second_pass else ""
        name = f"images {interval:g} s{detector}"
        out.append(identified_case(name, run.pixels, run, gantry, truth, rotations, translations))
    return out


def kim_cases(data: Path) -> list[Case]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from kim_validation import DUPLICATE_CASES, load_case
    from kim_validation import rms_3d_mm as kim_rms

    folder = data / "varian"
    names = sorted(p.name for p in folder.iterdir() if p.is_dir() and p.name not in DUPLICATE_CASES)
    out = []
    for name in names:
        c = load_case(folder / name)
        out.append(Case("kim", name + (" ‡" if c.offset else ""), c.problem, c.truth_mm, None, None, None,
                        remove_bias=c.offset, kim_rms_mm=kim_rms(c.kim_mm, c.truth_mm, c.offset)))  # fmt: skip
    return out


# ---------------------------------------------------------------------------- running and printing
def run_cases(cases: list[Case]) -> dict[str, dict[str, dict[str, Any]]]:
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for case in cases:
        bound = bound_rms_deg(case)
        row: dict[str, dict[str, Any]] = {"_case": {"group": case.group, "bound_deg": bound, "kim": case.kim_rms_mm}}
        for label, setting in SETTINGS.items():
            start = time.perf_counter()
            fit = setting(case.problem)
            row[label] = evaluate(fit, case, bound)
            row[label]["seconds"] = time.perf_counter() - start
        results[case.name] = row
    return results


def _cell(value: float | None, digits: int = 3) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def print_group(title: str, results: dict[str, dict[str, dict[str, Any]]], key: str, digits: int = 3) -> None:
    labels = list(SETTINGS)
    width = max(len(lbl) for lbl in labels) + 1
    print(f"\n{title}")
    print(f"{'case':<44}{'bound':>8}" + "".join(f"{lbl:>{width}}" for lbl in labels))
    for name, row in results.items():
        info = row["_case"]
        cells = "".join(f"{_cell(row[lbl].get(key), digits):>{width}}" for lbl in labels)
        print(f"{name:<44}{_cell(info['bound_deg'], 2):>8}" + cells)


def aggregate_sim2(results: dict[str, dict[str, dict[str, Any]]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Simulation II rows averaged over seeds, one per noise level."""
    levels: dict[str, list[dict[str, dict[str, Any]]]] = {}
    for name, row in results.items():
        levels.setdefault(name.split(" #")[0], []).append(row)
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for level, rows in levels.items():
        bound = float(np.mean([r["_case"]["bound_deg"] for r in rows]))
        agg: dict[str, dict[str, Any]] = {"_case": {"group": "sim2", "kim": None, "bound_deg": bound}}
        for label in SETTINGS:
            cells = [r[label] for r in rows]
            agg[label] = {
                key: (None if cells[0].get(key) is None else np.mean([c[key] for c in cells], axis=0).tolist())
                for key in (
                    "rms_3d_mm",
                    "rot_rms_deg",
                    "mean_abs_deg",
                    "rot_over_bound",
                    "coverage",
                    "coverage_laplace",
                    "seconds",
                )
            }
        out[f"{level} (mean of {len(rows)})"] = agg
    return out


def print_coverage(results: dict[str, dict[str, dict[str, Any]]]) -> None:
    print("\n2-sd coverage per component (t_lr, t_ap, t_si, rot_lr, rot_ap, rot_si), settings with per-frame sd;")
    print("  'Laplace' rows: the statistical models' uncalibrated sd (as reported before the calibration)")
    for name, row in results.items():
        for label in SETTINGS:
            for key, suffix in (("coverage", ""), ("coverage_laplace", " Laplace")):
                cov = row[label].get(key)
                if cov is not None:
                    print(f"  {name:<44}{label + suffix:<28}" + " ".join(f"{100 * c:5.1f}" for c in cov))


def print_table3(results: dict[str, dict[str, dict[str, Any]]]) -> None:
    print("\nSimulation II mean absolute angle errors (lr, ap, si) deg, beside the paper's Table 3")
    for name, row in results.items():
        noise = float(name.split("σ=")[1].split()[0])
        paper = PAPER_TABLE3[noise]
        cells = "; ".join(f"{lbl} " + "/".join(f"{v:.2f}" for v in row[lbl]["mean_abs_deg"]) for lbl in SETTINGS
                          if row[lbl].get("mean_abs_deg") is not None)  # fmt: skip
        print(f"  {name:<28} paper {'/'.join(f'{v:.2f}' for v in paper)}; {cells}")


def print_kim(results: dict[str, dict[str, dict[str, Any]]]) -> None:
    labels = list(SETTINGS)
    kim = np.array([row["_case"]["kim"] for row in results.values()])
    plain = np.array(["‡" not in name for name in results])
    print("\nKIM: 3D RMS / KIM's 3D RMS (mean over the 9 and over the 6 without offset; wins = cases below KIM)")
    for label in labels:
        ours = np.array([row[label]["rms_3d_mm"] for row in results.values()])
        ratio = ours / kim
        print(f"  {label:<20} mean {ours.mean():.3f} mm (KIM {kim.mean():.3f}) = {ours.mean() / kim.mean():.2f}x; "
              f"6 plain {ours[plain].mean() / kim[plain].mean():.2f}x; wins {int(np.sum(ratio < 1))}/{len(ratio)}; "
              f"worst ratio {ratio.max():.2f}")  # fmt: skip
    ours = np.array([row["statistical+layout"]["rms_plan_layout_mm"] for row in results.values()])
    print(f"  statistical+layout, its pose on the plan's layout (not its points): mean {ours.mean():.3f} mm = "
          f"{ours.mean() / kim.mean():.2f}x; 6 plain {ours[plain].mean() / kim[plain].mean():.2f}x; "
          f"wins {int(np.sum(ours < kim))}/{len(ours)}")  # fmt: skip


def print_summary(all_rows: dict[str, dict[str, dict[str, Any]]]) -> None:
    """The issue's default rule on the 3D RMS error of every case."""
    labels = list(SETTINGS)
    errors = np.array([[row[lbl]["rms_3d_mm"] for lbl in labels] for row in all_rows.values()])
    best = np.maximum(errors.min(axis=1, keepdims=True), 1e-6)
    ratio = errors / best
    base = labels.index("paper-temporal")
    print(f"\nSummary over {len(all_rows)} cases: mean of 3D RMS / best 3D RMS of any setting on the case")
    for j, label in enumerate(labels):
        worse = [name for name, e in zip(all_rows, errors) if e[j] > e[base] * (1 + 1e-9)]
        print(f"  {label:<20} {ratio[:, j].mean():8.2f}   worse than paper-temporal on {len(worse)}"
              + (f": {', '.join(worse)}" if worse and len(worse) <= 6 else ""))  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "kim-qa"
    parser.add_argument(
        "--groups", default="sim1,sim2,images,kim",
        help="comma-separated case groups, any of sim1 (Simulation I, noise-free), sim2 (Simulation II, TRM at "
        "the paper's four noise levels), images (the two rendered image arcs, 0.5 s and 3 s) and kim (the 9 Varian "
        "KIM cases); default all four. Split a long run by groups",
    )  # fmt: skip
    parser.add_argument("--seeds", type=int, default=20, help="seeds per Simulation II noise level (default 20)")
    parser.add_argument(
        "--data", type=Path, default=default,
        help="the KIM data folder (kim-qa) the kim group reads; default: shared/data/kim-qa beside the repository "
        "(../shared/data/kim-qa from the repository root)",
    )  # fmt: skip
    parser.add_argument("--work", type=Path, default=SCRATCH / "pm3opt-harness", help="cache of rendered images")
    parser.add_argument("--json", type=Path, help="also write every figure here")
    parser.add_argument(
        "--second-pass",
        action="store_true",
        help="identify the image arcs as `pm3opt detect --second-pass` does (default: the first pass alone)",
    )
    args = parser.parse_args(argv)
    groups = [g.strip() for g in args.groups.split(",") if g.strip()]
    summary: dict[str, dict[str, dict[str, Any]]] = {}
    everything: dict[str, Any] = {}
    for group in groups:
        start = time.perf_counter()
        if group == "sim1":
            res = run_cases(sim1_cases())
            print_group("Simulation I (noise-free): 3D RMS, mm", res, "rms_3d_mm", 4)
            print_group("Simulation I: rotation RMS error, deg", res, "rot_rms_deg", 4)
        elif group == "sim2":
            res = aggregate_sim2(run_cases(sim2_cases(args.seeds)))
            print_group("Simulation II (TRM): 3D RMS, mm (paper 1.6-1.7)", res, "rms_3d_mm")
            print_group("Simulation II: rotation RMS error, deg (bound: per-frame CRB, RMS)", res, "rot_rms_deg")
            print_group("Simulation II: rotation error / bound", res, "rot_over_bound", 2)
            print_table3(res)
        elif group == "images":
            res = run_cases(image_cases(args.work, args.second_pass))
            print_group("Image arcs, true rotation 3.00 deg RMS: 3D RMS, mm", res, "rms_3d_mm")
            print_group("Image arcs: rotation RMS error, deg (skill: below 3.00)", res, "rot_rms_deg")
            print_group("Image arcs: rotation error / bound (target <= 1.5)", res, "rot_over_bound", 2)
        elif group == "kim":
            res = run_cases(kim_cases(args.data))
            print_group("KIM (Varian, 9 cases; ‡ bias removed): 3D RMS, mm", res, "rms_3d_mm")
            print_kim(res)
        else:
            print(f"accuracy_harness: error: unknown group {group!r}", file=sys.stderr)
            return 2
        if group != "kim":
            print_coverage(res)
        print(f"  ({group}: {time.perf_counter() - start:.0f} s)", file=sys.stderr, flush=True)
        summary.update(res)
        everything[group] = res
    print_summary(summary)
    if args.json:
        args.json.write_text(json.dumps(everything, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
