"""Runs of badly identified frames, planted on tuning material (issue 15): does the statistical model run away?

A run of 3-6 consecutive frames is planted on each case (:func:`plant_bad_run`): one frame
without detections, one with a marker missing, and in the others one or two ends moved by
5-20 px in a random direction. The same cases are also fitted clean. Tuning material
only (no reported case):

- Simulation II's TRM at the paper's four noise levels, seeds 100, 101, ... (the
  simulator's own pixels, planted);
- ray-level arcs with the seeded motions of ``image_arc_study.py``'s tuning range (0.5 s x
  60 projections at seeds 310, 311, ...; 3 s x 40 at 410, 411, ...), 1 px of 2D noise;
- with ``--images K`` the rendered tuning image arcs of ``image_arc_study.py --tuning``
  (K per spacing, seeds 300+ and 400+, rendered into ``--work`` if not there), identified by
  the first and the second pass (``--cache FILE`` keeps the identified arcs).

Printed per family, clean and planted: the mean rotation RMS error (deg), the mean of the
largest frame error, the mean 3D RMS (mm) and the arcs with a runaway frame (a rotation
error above 4x the arc's median frame error and above 5 deg), fitted with
:data:`pm3opt.statistical.ROBUST_SETTINGS`; with ``--compare`` also with the default model
(the earlier one) and with the reliable frames alone (``robust_scale=False``), side by side.
``--timing`` times the whole model, default and robust, side by side.

Usage (from the repository root)::

    nice -n 10 python benchmarks/bad_run_study.py [--seeds 20] [--arcs 20] [--images 10 --work DIR] [--compare]
    python benchmarks/bad_run_study.py --timing
"""

from __future__ import annotations

import argparse
import pickle
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from pm3opt.geometry import Geometry
from pm3opt.problem import Problem
from pm3opt.simulate import simulate
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM
from pm3opt.statistical import ROBUST_SETTINGS, StatisticalSettings, fit_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy_harness import rms_3d_mm
from harness_arc_frames import frame_angles_deg
from image_arc_study import TUNING_SEEDS, seeded_motion, true_points

#: Where rendered images are cached by default (the system's temporary folder).
SCRATCH = Path(tempfile.gettempdir())

PAPER_NOISE_MM = (0.22, 0.388, 0.44, 0.776)


def plant_bad_run(problem: Problem, geometry: Geometry, seed: int) -> tuple[Problem, np.ndarray]:
    """The problem with a planted run of bad frames, and the run's frame indices.

    The run (3-6 frames, starting at least 3 frames from either end) holds one frame without
    detections, one with a marker (two consecutive ends) missing and, in the others, one or two
    ends moved by 5-20 px in a random direction; ``default_rng([seed, 16])``.
    """
    if problem.pixels is None:
        raise ValueError("planting needs the problem's pixels")
    rng = np.random.default_rng([seed, 16])
    n_frames, n_points = problem.pixels.shape[:2]
    length = int(rng.integers(3, 7))
    first = int(rng.integers(3, n_frames - length - 2))
    run = np.arange(first, first + length)
    roles = rng.permutation(length)  # 0: no detections, 1: a marker missing, else moved ends
    px = problem.pixels.copy()
    for frame, role in zip(run, roles):
        if role == 0:
            px[frame] = np.nan
        elif role == 1:
            marker = 2 * int(rng.integers(0, n_points // 2))
            px[frame, marker : marker + 2] = np.nan
        else:
            ends = rng.choice(n_points, size=int(rng.integers(1, 3)), replace=False)
            angle = rng.uniform(0.0, 2.0 * np.pi, ends.size)
            px[frame, ends] += rng.uniform(5.0, 20.0, ends.size)[:, None] * np.column_stack(
                [np.cos(angle), np.sin(angle)]
            )
    planted = Problem.from_detections(
        geometry, problem.reference_mm, px, problem.time_s, np.zeros(n_frames), kv_source_deg=problem.kv_source_deg
    )
    return planted, run


def ray_level_arc(
    seed: int, n_frames: int, interval_s: float, noise_px: float
) -> tuple[Problem, np.ndarray, np.ndarray]:
    """A seeded tuning motion as noisy endpoint pixels (no rendering): problem, true rotations, translations."""
    if seed not in TUNING_SEEDS:
        raise ValueError(f"tuning seeds only (300-499), got {seed}")
    geometry, motion = Geometry(), seeded_motion(seed, n_frames, interval_s)
    pixels = geometry.project(true_points(motion), (motion.gantry_deg + geometry.kv_offset_deg)[:, None])
    pixels = pixels + np.random.default_rng(seed).normal(scale=noise_px, size=pixels.shape)
    problem = Problem.from_detections(geometry, TWO_MARKER_REFERENCE_MM, pixels, motion.time_s, motion.gantry_deg)
    return problem, motion.rotations, motion.translations_mm


Row = tuple[str, int, Problem, Geometry, np.ndarray, np.ndarray]


def tuning_cases(seeds: int, arcs: int, images: int = 0, work: Path = SCRATCH / "pm3opt-image-arcs",
                 cache: Path | None = None) -> Iterator[Row]:  # fmt: skip
    """(family, seed, problem, geometry, true rotations, true translations) of the tuning material."""
    for seed in range(100, 100 + seeds):
        for noise in PAPER_NOISE_MM:
            sim = simulate("TRM", noise_mm=noise, seed=seed)
            yield f"TRM {noise:g} mm", seed, sim.problem, sim.geometry, sim.truth_rotations, sim.truth_translations_mm
    for n_frames, interval, first in ((60, 0.5, 310), (40, 3.0, 410)):
        for seed in range(first, first + arcs):
            problem, rotations, translations = ray_level_arc(seed, n_frames, interval, 1.0)
            yield f"ray arc {interval:g} s", seed, problem, Geometry(), rotations, translations
    if images:
        yield from tuning_image_arcs(images, work, cache)


def tuning_image_arcs(arcs: int, work: Path, cache: Path | None) -> Iterator[Row]:
    """The rendered tuning image arcs (``image_arc_study.py --tuning``: 0.5 s at 300, 301, ...; 3 s at 400, ...)
    identified by the first and the second pass; identified once into ``cache`` (a pickle) when given."""
    from image_arc_study import SPACINGS, arc_cases

    rows = pickle.loads(cache.read_bytes()) if cache is not None and cache.exists() else []
    if len({seed for _, seed, *_ in rows}) < arcs * len(SPACINGS):  # fewer arcs cached than asked for
        rows = []
        for n_frames, interval, offset in SPACINGS:
            for seed in range(300 + offset, 300 + offset + arcs):
                motion = seeded_motion(seed, n_frames, interval)
                found = arc_cases(work / f"arc-{interval:g}s-seed{seed}", motion, f"{interval:g} s seed {seed}")
                for label, (case, _) in found.items():
                    rows.append((f"images {interval:g} s, {label}", seed, case.problem, case.truth_rotations,
                                 case.truth_translations_mm))  # fmt: skip
        if cache is not None:
            cache.write_bytes(pickle.dumps(rows))
    for family, seed, problem, rotations, translations, *_ in rows:
        if seed not in TUNING_SEEDS:
            raise ValueError(f"tuning image arcs only (seeds 300-499), got {seed}")
        if seed % 100 >= arcs:
            continue
        yield family, seed, problem, Geometry(), rotations, translations


def scores(problem: Problem, rotations: np.ndarray, translations: np.ndarray, settings: StatisticalSettings) -> dict:
    """Rotation RMS error, largest frame error (deg), 3D RMS (mm), runaway (bool) of one fit."""
    fit = fit_model(problem, "statistical", settings=settings)
    ang = frame_angles_deg(fit.result.rotations, rotations)
    truth = np.einsum("kab,ib->kia", rotations, problem.reference_mm) + translations[:, None]
    return {
        "rot": float(np.sqrt(np.mean(ang**2))),
        "max": float(ang.max()),
        "3d": rms_3d_mm(fit.result.points_mm, truth, False),
        "runaway": bool(ang.max() > max(4.0 * float(np.median(ang)), 5.0)),
    }


def run(cases: Iterator[Row], variants: dict[str, StatisticalSettings]) -> dict[str, dict[str, list[dict]]]:
    """Per family and 'variant, clean|planted' the scores of every case."""
    table: dict[str, dict[str, list[dict]]] = {}
    for family, seed, problem, geometry, rotations, translations in cases:
        planted, _ = plant_bad_run(problem, geometry, seed)
        for name, settings in variants.items():
            for label, prob in (("clean", problem), ("planted", planted)):
                table.setdefault(family, {}).setdefault(f"{name}, {label}", []).append(
                    scores(prob, rotations, translations, settings)
                )
    return table


def report(table: dict[str, dict[str, list[dict]]]) -> None:
    """Per family and variant: mean rotation RMS error, mean largest frame error, mean 3D RMS, runaways."""
    print(f"{'family':<26}{'variant':<36}{'rot RMS':>9}{'max frame':>11}{'3D RMS':>9}{'runaway':>10}")
    for family, variants in table.items():
        for name, rows in variants.items():
            rot, big = np.mean([r["rot"] for r in rows]), np.mean([r["max"] for r in rows])
            d3, bad = np.mean([r["3d"] for r in rows]), sum(r["runaway"] for r in rows)
            print(f"{family:<26}{name:<36}{rot:9.3f}{big:11.2f}{d3:9.3f}{bad:>6} of {len(rows)}")


def timing(repeats: int = 3) -> None:
    """CPU ms of the whole model, default and robust alternately, on Simulation II's TRM at 0.388 mm, N = 60,
    tuning seeds 100-104 (median over seeds and repeats), measured side by side in one process."""
    import time

    problems = [simulate("TRM", noise_mm=0.388, seed=seed, n_frames=60).problem for seed in range(100, 105)]
    ways = {"default": StatisticalSettings(), "robust": ROBUST_SETTINGS}
    for problem in problems:  # warm up
        fit_model(problem, "statistical")
    spent: dict[str, list[float]] = {w: [] for w in ways}
    for _ in range(repeats):
        for way, settings in ways.items():
            for problem in problems:
                start = time.process_time()
                fit_model(problem, "statistical", settings=settings)
                spent[way].append(time.process_time() - start)
    print("whole model, CPU ms (median): " + ", ".join(f"{w} {1000 * np.median(v):.1f}" for w, v in spent.items()))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=20, help="Simulation II tuning seeds 100, 101, ... (default 20)")
    parser.add_argument("--arcs", type=int, default=20, help="ray-level tuning arcs per spacing (default 20)")
    parser.add_argument("--images", type=int, default=0, help="rendered tuning image arcs per spacing (default 0)")
    parser.add_argument("--work", type=Path, default=SCRATCH / "pm3opt-image-arcs", help="cache of rendered images")
    parser.add_argument("--cache", type=Path, help="keep the identified image arcs in this pickle (re-used if present)")
    parser.add_argument("--compare", action="store_true", help="also fit as before and with the reliable frames alone")
    parser.add_argument("--timing", action="store_true", help="only time the whole model, default and robust")
    args = parser.parse_args(argv)
    if not (0 <= args.seeds <= 100 and 0 <= args.arcs <= 90 and 0 <= args.images <= 10):
        parser.error("--seeds must lie in 0-100 (tuning seeds 100-199), --arcs in 0-90 and --images in 0-10")
    if args.timing:
        timing()
        return 0
    variants = {"robust": ROBUST_SETTINGS}
    if args.compare:
        variants = {"before (the default)": StatisticalSettings(),
                    "reliable frames only": replace(ROBUST_SETTINGS, robust_scale=False), **variants}  # fmt: skip
    report(run(tuning_cases(args.seeds, args.arcs, args.images, args.work, args.cache), variants))
    return 0


if __name__ == "__main__":
    sys.exit(main())
