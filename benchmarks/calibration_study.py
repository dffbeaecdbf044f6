"""Calibration of the statistical model's per-frame sd on tuning cases only (seeds 100-199).

For each tuning seed: Simulation II's TRM at the four paper noise levels, the
ray-level copies of the accuracy harness's image-arc motion (rotating and still, 0.5 s
and 3 s; :func:`rotation_model_tuning.ray_arc`) and, with ``--images N``, N rendered and
identified image arcs of the harness's generator at render seeds 100, 101, ... (the
harness reports render seeds 60 and 40 only; the held-out arcs of ``image_arc_study.py``,
each with its own motion, use seeds 5000 and up). Per case family and component (t_lr,
t_ap, t_si, rot_lr, rot_ap, rot_si) it prints the share of frames whose true value lies
within 2 reported sd (acceptance 90-98 %) and the RMS of the standardised error
``err / sd`` (1 when calibrated; 0.86-1.22 is the 90-98 % band for a Gaussian).

``--diagnose`` also prints the same figures, from the same fits, for the candidates
tried (docs/accuracy.md, "Per-frame uncertainty"): the Laplace sd alone and with the
axis-spread term (widening only, and both ways), the sandwich variance over the 2D
noise, it and the Laplace sd with the priors' pull added, and the Laplace sd with the
learnt means' uncertainty.

Usage (from the repository root)::

    python benchmarks/calibration_study.py [--seeds 10] [--first-seed 100] [--images 0] [--diagnose] [--figure F.png]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pm3opt.problem import Problem
from pm3opt.simulate import PAPER_NOISE_MM, simulate
from pm3opt.statistical import ModelFit, fit_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy_harness import image_arc_truth, pose_errors, rendered_arc
from rotation_model_tuning import ray_arc

#: Where rendered images are cached by default (the system's temporary folder).
SCRATCH = Path(tempfile.gettempdir())

COMPONENTS = ("t_lr", "t_ap", "t_si", "rot_lr", "rot_ap", "rot_si")


def ray_cases(seeds: range) -> Iterator[tuple[str, Problem, np.ndarray, np.ndarray]]:
    """(family, problem, true rotations, true translations) of the ray-level tuning cases."""
    for seed in seeds:
        for noise in PAPER_NOISE_MM:
            sim = simulate("TRM", noise_mm=noise, seed=seed)
            yield f"TRM {noise:g} mm", sim.problem, sim.truth_rotations, sim.truth_translations_mm
        for n_frames, interval, noise_px in ((60, 0.5, 1.2), (40, 3.0, 0.85)):
            for still in (False, True):
                problem, points, rotations = ray_arc(n_frames, interval, noise_px, seed, still)
                centroid = problem.reference_mm.mean(axis=0)
                translations = points.mean(axis=1) - np.einsum("kab,b->ka", rotations, centroid)
                yield f"{'still ' if still else ''}arc {interval:g} s", problem, rotations, translations


def image_cases(count: int, work: Path) -> Iterator[tuple[str, Problem, np.ndarray, np.ndarray]]:
    """Rendered and identified arcs of the harness's generator at render seeds 100, 101, ..."""
    from pm3opt.geometry import Geometry
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM

    geometry, x = Geometry(), TWO_MARKER_REFERENCE_MM
    for seed in range(100, 100 + count):
        for n_frames, interval in ((60, 0.5), (40, 3.0)):
            time_s, _, rotations, translations = image_arc_truth(n_frames, interval)
            run, _, _ = rendered_arc(work / f"arc-{interval:g}s-seed{seed}", n_frames, interval, seed)
            problem = Problem.from_detections(geometry, x, run.pixels, run.time_s, run.gantry_deg, frame=run.frame)
            keep = np.searchsorted(time_s, run.time_s)
            yield f"images {interval:g} s", problem, rotations[keep], translations[keep]


def summarise(errors: list[np.ndarray], sds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """2-sd coverage (%) and RMS of err / sd per component over all frames of a family."""
    err, sd = np.concatenate(errors), np.concatenate(sds)
    z = err / sd
    return 100.0 * np.mean(np.abs(z) <= 2.0, axis=0), np.sqrt(np.mean(z**2, axis=0))


def candidate_sds(fit: ModelFit) -> dict[str, np.ndarray]:
    """The reported sd and the candidates tried for it (``--diagnose``), each (N, 6) in the contract's order."""
    from pm3opt.uncertainty import covariance_parts, covariance_standard_deviations, learnt_mean_covariances

    assert fit.pose_sd is not None and fit.pose_sd_laplace is not None and fit.final_result is not None
    laplace, variance, pull = covariance_parts(fit.problem, fit.final_result, fit.noise_mm)
    means = learnt_mean_covariances(fit.problem, fit.final_result, fit.noise_mm)
    bias = np.einsum("ka,kb->kab", pull, pull)
    ratio = np.asarray((fit.info.get("rotation_prior") or {}).get("axis_spread_ratio", np.ones(3)))
    axis = np.concatenate([np.ones(3), ratio])
    return {
        "reported": fit.pose_sd,
        "laplace": fit.pose_sd_laplace,
        "laplace, axis term": fit.pose_sd_laplace * np.sqrt(np.maximum(axis, 1.0)),
        "laplace, axis term both ways": fit.pose_sd_laplace * np.sqrt(axis),
        "sandwich": covariance_standard_deviations(variance),
        "sandwich+pull^2": covariance_standard_deviations(variance + bias),
        "laplace+pull^2": covariance_standard_deviations(laplace + bias),
        "laplace+means": covariance_standard_deviations(laplace + (0.0 if means is None else means)),
    }


def plot_coverage(
    path: Path,
    table: dict[str, dict[str, list[np.ndarray]]],
    labels: tuple[str, str] = ("laplace", "reported"),
    title: str = "2-sd coverage on tuning cases",
) -> None:
    """Coverage per family and component, two sd of ``table`` (``labels``) side by side, the 90-98 % band shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families = list(table)
    fig, axes = plt.subplots(1, 6, figsize=(15, 0.35 * len(families) + 1.6), sharey=True)
    y = np.arange(len(families))
    for c, ax in enumerate(axes):
        ax.axvspan(90, 98, color="0.9", zorder=0)
        for label, marker, shift in ((labels[0], "o", 0.15), (labels[1], "s", -0.15)):
            if label not in table[families[0]]:
                continue
            cover = [summarise(table[f]["err"], table[f][label])[0][c] for f in families]
            ax.scatter(np.clip(cover, 60, 100), y + shift, marker=marker, s=18, label=label, zorder=2)
        ax.set_title(COMPONENTS[c])
        ax.set_xlim(60, 100.5)
        ax.set_xlabel("within 2 sd, %")
    axes[0].set_yticks(y, families)
    axes[0].invert_yaxis()
    axes[-1].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"{title} (grey: 90-98 %; points below 60 % drawn at 60)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10, help="tuning seeds 100, 101, ... (default 10; at most 100)")
    parser.add_argument("--first-seed", type=int, default=100, help="first tuning seed (default 100)")
    parser.add_argument("--images", type=int, default=0, help="rendered image arcs per spacing (default 0)")
    parser.add_argument("--work", type=Path, default=SCRATCH / "pm3opt-calibration", help="cache of images")
    parser.add_argument(
        "--diagnose", action="store_true",
        help="also the candidates tried: the Laplace sd alone and with the axis-spread term (widening only, and "
        "both ways), the sandwich variance, with the priors' pull, with the learnt means' uncertainty",
    )  # fmt: skip
    parser.add_argument("--figure", type=Path, help="also draw the coverage (reported and Laplace sd) to this PNG")
    args = parser.parse_args(argv)
    first, last = args.first_seed, args.first_seed + args.seeds - 1
    if args.seeds < 1 or first < 100 or last > 199:
        parser.error("the seeds must lie within the tuning seeds 100-199")
    table: dict[str, dict[str, list[np.ndarray]]] = {}
    cases = list(ray_cases(range(first, last + 1)))
    for family, problem, rotations, translations in [*cases, *image_cases(args.images, args.work)]:
        fit: ModelFit = fit_model(problem, "statistical")
        assert fit.pose_sd is not None
        row = table.setdefault(family, {"err": []})
        row["err"].append(pose_errors(fit.result, rotations, translations))
        plain = {"reported": fit.pose_sd, "laplace": fit.pose_sd_laplace}
        for label, sd in (candidate_sds(fit) if args.diagnose else plain).items():
            row.setdefault(label, []).append(sd)
    print(f"tuning seeds {first}-{last}: 2-sd coverage % / RMS of err/sd, per component")
    print(f"{'family':<48}" + "".join(f"{c:>14}" for c in COMPONENTS))
    for family, row in table.items():
        for label in row:
            if label == "err":
                continue
            cover, zrms = summarise(row["err"], row[label])
            cells = "".join(f"{f'{c:.1f}/{z:.2f}':>14}" for c, z in zip(cover, zrms))
            print(f"{family + ('' if label == 'reported' else ', ' + label):<48}{cells}")
    if args.figure:
        plot_coverage(args.figure, table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
