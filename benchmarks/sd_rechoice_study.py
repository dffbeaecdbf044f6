"""Re-choice of the statistical model's sd calibration on tuning material only (issue 15).

Tuning material: Simulation II's TRM at the four paper noise levels and the ray-level
copies of the harness's image-arc motion (``calibration_study.ray_cases``, seeds 100-149),
and rendered image arcs **with their own seeded motions** from the reserved tuning range of
``image_arc_study.py`` (0.5 s x 60 projections at seeds 300, 301, ...; 3 s x 40 at 400, 401,
...), each identified by the first and by the second pass. No held-out seed is used.

For every fit it forms the candidate sd before the per-component factors (all with the
axis-spread term of :func:`pm3opt.statistical.calibrated_standard_deviations`):

- ``laplace``: the Laplace sd (the current reported sd's base);
- ``birge weighted`` / ``birge raw``: the variance times ``max(1, chi2_k / dof_k)``, the
  frame's Birge ratio (:func:`pm3opt.statistical.frame_residual_ratios`, robust-weighted or
  unweighted squared ray distances);
- ``curvature``: the Laplace sd with the Cauchy loss's curvature in place of its IRLS weight
  in the Hessian (:func:`pm3opt.uncertainty.robust_curvature_blocks`);
- ``curvature, birge ...``: both;
- ``... misfit``: the variance of the priors' bias on the arc added
  (:func:`pm3opt.uncertainty.prior_misfit_variance`: each frame fitted from its own rays
  against the model's estimate);
- ``... jitter``: the variance of an error common to a frame's rays added
  (:func:`pm3opt.uncertainty.frame_jitter_variance`: the lag-one moment of the per-frame
  fits' steps).

Per candidate it chooses the per-component factors as ``SD_CALIBRATION`` was chosen (step
0.01, the most tuning families within 90-98 % 2-sd coverage, ties by the squared distance
from 94 %), over all families, and prints the coverage per family with them, the count
within 90-98 % and Simulation II's count alone; also the sd reported before the re-choice
(the Laplace sd with ``SD_CALIBRATION_BEFORE``) and as reported now (``curvature, birge
weighted`` with ``SD_CALIBRATION``, the candidate kept) for comparison.

Usage (from the repository root; the image arcs rendered by
``image_arc_study.py --tuning`` into the same ``--work``)::

    nice -n 15 python benchmarks/sd_rechoice_study.py [--seeds 50] [--arcs 10] [--work DIR] [--cache FILE]
"""

from __future__ import annotations

import argparse
import pickle
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pm3opt.problem import Problem
from pm3opt.statistical import (
    ROBUST_SETTINGS,
    SD_CALIBRATION,
    ModelFit,
    StatisticalSettings,
    fit_model,
    frame_residual_ratios,
)
from pm3opt.uncertainty import (
    covariance_standard_deviations,
    frame_jitter_variance,
    pose_covariances,
    prior_misfit_variance,
    robust_curvature_blocks,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy_harness import pose_errors
from calibration_study import COMPONENTS, plot_coverage, ray_cases
from image_arc_study import TUNING_SEEDS

#: Where rendered images are cached by default (the system's temporary folder).
SCRATCH = Path(tempfile.gettempdir())

CANDIDATES = ("laplace", "birge weighted", "birge raw", "birge weighted q95", "birge raw q95", "curvature",
              "curvature, birge weighted", "curvature, birge raw", "curvature, birge weighted q95",
              "curvature, birge raw q95", "laplace, misfit", "curvature, birge weighted, misfit",
              "laplace, jitter", "curvature, birge weighted, jitter")  # fmt: skip
#: The factors on the Laplace sd (with the axis-spread term) before this re-choice, for comparison.
SD_CALIBRATION_BEFORE = (1.07, 0.94, 1.11, 0.94, 0.84, 0.85)
FACTORS = np.round(np.arange(0.5, 2.505, 0.01), 2)


def tuning_image_cases(
    arcs: int, work: Path, identified: Path | None = None
) -> Iterator[tuple[str, Problem, np.ndarray, np.ndarray]]:
    """(family, problem, true rotations, true translations) of the seeded tuning image arcs, both passes
    (identified once into ``identified``, a pickle shared with ``bad_run_study.py --cache``, when given)."""
    from bad_run_study import tuning_image_arcs

    for family, seed, problem, _, rotations, translations in tuning_image_arcs(arcs, work, identified):
        assert seed in TUNING_SEEDS
        yield f"tuning {family}", problem, rotations, translations


def candidate_bases(fit: ModelFit, problem: Problem) -> dict[str, np.ndarray]:
    """Per candidate the sd before the per-component factors, (N, 6) in the contract's order."""
    assert fit.pose_sd_laplace is not None and fit.final_result is not None
    ratio = np.asarray((fit.info.get("rotation_prior") or {}).get("axis_spread_ratio", np.ones(3)))
    axis = np.sqrt(np.maximum(np.concatenate([np.ones(3), ratio]), 1.0))
    final, solution, noise = fit.problem, fit.final_result, fit.noise_mm
    scale = StatisticalSettings().robust_threshold * noise
    curved = covariance_standard_deviations(
        pose_covariances(final, solution, noise, robust_curvature_blocks(final, solution, scale))
    )
    weighted = frame_residual_ratios(final, solution, noise)
    raw = frame_residual_ratios(final, solution, noise, weighted=False)
    q95 = 5.991 / 2.0  # the 95 % quantile of chi2 with 2 degrees of freedom over 2 (four rays, six pose unknowns)
    birge = {
        "birge weighted": np.sqrt(np.maximum(weighted, 1.0))[:, None],
        "birge raw": np.sqrt(np.maximum(raw, 1.0))[:, None],
        "birge weighted q95": np.sqrt(np.maximum(weighted / q95, 1.0))[:, None],
        "birge raw q95": np.sqrt(np.maximum(raw / q95, 1.0))[:, None],
    }
    out = {"laplace": fit.pose_sd_laplace * axis, "curvature": curved * axis}
    for key, widen in birge.items():
        out[key] = fit.pose_sd_laplace * axis * widen
        out[f"curvature, {key}"] = curved * axis * widen
    data = problem.with_options(data_weights=final.data_weights[:, : problem.n_points])
    misfit = prior_misfit_variance(data, final, solution, noise)
    out["curvature, birge weighted, misfit"] = np.sqrt(out["curvature, birge weighted"] ** 2 + misfit)
    out["laplace, misfit"] = np.sqrt(out["laplace"] ** 2 + misfit)
    jitter = frame_jitter_variance(data, final, solution, noise)
    out["curvature, birge weighted, jitter"] = np.sqrt(out["curvature, birge weighted"] ** 2 + jitter)
    out["laplace, jitter"] = np.sqrt(out["laplace"] ** 2 + jitter)
    return out


def coverage(rows: list[tuple[np.ndarray, np.ndarray]], factors: np.ndarray) -> np.ndarray:
    """2-sd coverage % per component over the frames of a family's fits, (6,)."""
    err = np.concatenate([e for e, _ in rows])
    sd = np.concatenate([s for _, s in rows]) * factors
    return np.asarray(100.0 * np.mean(np.abs(err) <= 2.0 * sd, axis=0))


def choose_factors(families: dict[str, list[tuple[np.ndarray, np.ndarray]]]) -> np.ndarray:
    """Per component the factor (step 0.01) with the most families within 90-98 %, ties by distance from 94 %."""
    z = {f: np.abs(np.concatenate([e for e, _ in rows]) / np.concatenate([s for _, s in rows]))
         for f, rows in families.items()}  # fmt: skip
    chosen = np.ones(6)
    for c in range(6):
        best: tuple[float, float] | None = None
        for factor in FACTORS:
            cover = np.array([100.0 * np.mean(v[:, c] <= 2.0 * factor) for v in z.values()])
            score = (-float(np.sum((cover >= 90.0) & (cover <= 98.0))), float(np.sum((cover - 94.0) ** 2)))
            if best is None or score < best:
                best, chosen[c] = score, factor
    return chosen


def collect(
    cases: Iterator[tuple[str, Problem, np.ndarray, np.ndarray]], settings: StatisticalSettings | None = None
) -> list[tuple[str, np.ndarray, dict[str, np.ndarray]]]:
    """(family, errors, candidate bases) of every tuning fit (the model with ``settings``, default its own)."""
    out = []
    for family, problem, rotations, translations in cases:
        fit = fit_model(problem, "statistical", settings=settings)
        out.append((family, pose_errors(fit.result, rotations, translations), candidate_bases(fit, problem)))
    return out


def report(fits: list[tuple[str, np.ndarray, dict[str, np.ndarray]]]) -> None:
    """Per candidate: the chosen factors and each family's coverage with them."""
    names = list(dict.fromkeys(f for f, _, _ in fits))
    trm = [f for f in names if f.startswith("TRM")]
    settings = [("before (the Laplace sd, SD_CALIBRATION of before)", "laplace", np.asarray(SD_CALIBRATION_BEFORE)),
                ("reported (curvature, birge weighted, SD_CALIBRATION)", "curvature, birge weighted",
                 np.asarray(SD_CALIBRATION))]  # fmt: skip
    settings += [(f"{c}, factors re-chosen", c, None) for c in CANDIDATES]
    for title, key, factors in settings:
        families = {f: [(e, b[key]) for g, e, b in fits if g == f] for f in names}
        factors = choose_factors(families) if factors is None else factors
        covers = {f: coverage(rows, factors) for f, rows in families.items()}
        within = {f: int(np.sum((v >= 90.0) & (v <= 98.0))) for f, v in covers.items()}
        print(f"\n{title}: factors {' '.join(f'{x:.2f}' for x in factors)}; within 90-98 %: "
              f"{sum(within.values())} of {6 * len(names)} (Simulation II {sum(within[f] for f in trm)} of "
              f"{6 * len(trm)})")  # fmt: skip
        print(f"  {'family':<36}" + "".join(f"{c:>8}" for c in COMPONENTS))
        for f, v in covers.items():
            print(f"  {f:<36}" + "".join(f"{x:>8.1f}" for x in v) + f"   {within[f]} of 6")


def print_widening(fits: list[tuple[str, np.ndarray, dict[str, np.ndarray]]]) -> None:
    """Per family: the share of frames the robust-weighted Birge ratio widens, its mean variance factor and
    largest sd factor."""
    print("\nPer-frame Birge widening (robust-weighted): frames widened, mean variance factor, largest sd factor")
    for family in dict.fromkeys(f for f, _, _ in fits):
        w = np.concatenate([(b["birge weighted"] / b["laplace"])[:, 0] for f, _, b in fits if f == family])
        print(f"  {family:<36}{100 * np.mean(w > 1):6.1f} %{np.mean(w**2):7.2f}{w.max():7.2f}")


def print_common_error(arcs: int, work: Path, identified: Path | None) -> None:
    """Per tuning image family: the RMS (u, v px) of the error common to a frame's four found ends (their mean
    error against the exact projections), and what independent errors of the same size would give (their RMS
    about the frame's mean over sqrt(3): the mean of four independent errors has 1/4 of their variance, their
    scatter about it 3/4). Frames with an end missing or more than 3 px off are left out."""
    from bad_run_study import tuning_image_arcs
    from image_arc_study import seeded_motion, true_points

    from pm3opt.geometry import Geometry

    geometry, table = Geometry(), {}
    for family, seed, problem, _, _, _ in tuning_image_arcs(arcs, work, identified):
        interval = 0.5 if "0.5 s" in family else 3.0
        motion = seeded_motion(seed, 60 if interval == 0.5 else 40, interval)
        keep = np.searchsorted(motion.time_s, problem.time_s)
        exact = geometry.project(true_points(motion)[keep], problem.kv_source_deg[:, None])
        assert problem.pixels is not None
        err = problem.pixels - exact
        size = np.linalg.norm(err, axis=-1)
        good = np.all(np.isfinite(size), axis=1) & (np.nanmax(np.where(np.isfinite(size), size, 0), axis=1) < 3.0)
        common = err[good].mean(axis=1)
        table.setdefault(family, []).append((common, err[good] - common[:, None]))
    print("\nError common to a frame's ends (tuning image arcs): RMS of the frame's mean end error, u / v px, "
          "against independent errors of the same scatter")  # fmt: skip
    for family, rows in table.items():
        common = np.concatenate([c for c, _ in rows])
        scatter = np.concatenate([r for _, r in rows])
        independent = np.sqrt(np.mean(scatter**2, axis=(0, 1)) * 4.0 / 3.0) / 2.0
        measured = np.sqrt(np.mean(common**2, axis=0))
        print(f"  {family:<28} common {measured[0]:.3f} / {measured[1]:.3f}   independent would give "
              f"{independent[0]:.3f} / {independent[1]:.3f}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=50, help="ray-level tuning seeds 100, 101, ... (default 50)")
    parser.add_argument("--arcs", type=int, default=10, help="tuning image arcs per spacing (default 10)")
    parser.add_argument("--work", type=Path, default=SCRATCH / "pm3opt-image-arcs", help="cache of rendered images")
    parser.add_argument("--figure", type=Path, help="draw the coverage before and as reported now to this PNG")
    parser.add_argument("--identified", type=Path, help="keep the identified tuning image arcs in this pickle")
    parser.add_argument("--robust", action="store_true", help="fit the robust model (ROBUST_SETTINGS) instead")
    parser.add_argument(
        "--common-error", action="store_true",
        help="only print the identification error common to a frame's ends on the tuning image arcs",
    )  # fmt: skip
    parser.add_argument(
        "--cache", type=Path,
        help="keep the fits' errors and candidates in CACHE-ray-S.pkl and CACHE-images-A.pkl (re-used if present)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if not (1 <= args.seeds <= 100 and 0 <= args.arcs <= 100):
        parser.error("--seeds must lie in 1-100 (tuning seeds 100-199) and --arcs in 0-100")
    if args.common_error:
        print_common_error(args.arcs, args.work, args.identified)
        return 0
    fits = []
    for part, cases in (("ray", lambda: ray_cases(range(100, 100 + args.seeds))),
                        ("images", lambda: tuning_image_cases(args.arcs, args.work, args.identified))):  # fmt: skip
        size = args.seeds if part == "ray" else args.arcs
        robust = "-robust" if args.robust else ""
        saved = None if args.cache is None else args.cache.with_name(f"{args.cache.name}-{part}-{size}{robust}.pkl")
        if saved is not None and saved.exists():
            fits += pickle.loads(saved.read_bytes())
            continue
        new = collect(cases(), ROBUST_SETTINGS if args.robust else None) if size else []
        if saved is not None:
            saved.write_bytes(pickle.dumps(new))
        fits += new
    print(f"Tuning material: ray-level seeds 100-{99 + args.seeds}, seeded image arcs 300-{299 + args.arcs} (0.5 s) "
          f"and 400-{399 + args.arcs} (3 s), first and second pass")  # fmt: skip
    report(fits)
    print_widening(fits)
    if args.figure:
        table: dict[str, dict[str, list[np.ndarray]]] = {}
        for family, err, bases in fits:
            row = table.setdefault(family, {"err": [], "before": [], "reported now": []})
            row["err"].append(err)
            row["before"].append(bases["laplace"] * np.asarray(SD_CALIBRATION_BEFORE))
            row["reported now"].append(bases["curvature, birge weighted"] * np.asarray(SD_CALIBRATION))
        plot_coverage(args.figure, table, ("before", "reported now"), "2-sd coverage on the tuning material")
    return 0


if __name__ == "__main__":
    sys.exit(main())
