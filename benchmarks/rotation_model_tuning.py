"""Tuning cases of the statistical model's rotation model (seeds 100-199 only, never a reported case).

For each tuning seed: Simulation II's TRM at 0.22 and 0.776 mm, TM (no rotation) at
0.388 mm, and ray-level copies of the accuracy harness's image-arc motion (two 10 mm
markers, 60 frames 0.5 s apart at 1.2 px and 40 frames 3 s apart at 0.85 px of 2D noise,
drawn on the exact projections; no images rendered), each once with the harness's
rotation (3 deg RMS, correlated with breathing) and once without rotation ("still").
Three settings of :class:`pm3opt.statistical.StatisticalSettings`: no rotation prior (the
earlier model), the stationary rotation Gaussian alone, and with its coupling to the si
motion (the default). Prints the mean over seeds of the 3D RMS point error (mm) and the
rotation RMS error (deg) per case and setting.

Usage (from the repository root)::

    python benchmarks/rotation_model_tuning.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pm3opt.geometry import Geometry
from pm3opt.problem import Problem
from pm3opt.simulate import simulate
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM
from pm3opt.statistical import StatisticalSettings, fit_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy_harness import image_arc_truth, rms_3d_mm, rotation_rms_deg

ROTATION_SETTINGS = {
    "no rotation prior": StatisticalSettings(rotation_prior=False, layout_sd_mm=0.0),
    "rotation Gaussian": StatisticalSettings(rotation_coupling=False, layout_sd_mm=0.0),
    "with coupling": StatisticalSettings(layout_sd_mm=0.0),
}

#: The layout study: the prior sd of the layout offsets (0: the plan's layout taken as exact).
LAYOUT_SETTINGS = {f"layout sd {sd:g} mm": StatisticalSettings(layout_sd_mm=sd) for sd in (0.0, 0.1, 0.2, 0.3, 0.5)}

#: sd per coordinate (mm) of the true layout's difference from the plan in the "layout" cases.
LAYOUT_ERROR_MM = 0.25


def layout_error_mm(reference_mm: np.ndarray, seed: int) -> np.ndarray:
    """A random difference of the true marker layout from the plan, with no net translation or rotation.

    Gaussian, ``LAYOUT_ERROR_MM`` per coordinate, its net translation and (first-order) net
    rotation removed by least squares (so the true pose of the plan's layout is the
    simulated one; its size may change) and rescaled to that sd.
    """
    x = reference_mm - reference_mm.mean(axis=0)
    n = x.shape[0]
    arm = np.stack([np.cross(np.eye(3)[a], x) for a in range(3)], axis=2).reshape(3 * n, 3)  # d/dw of w x r_i
    rigid = np.hstack([np.tile(np.eye(3), (n, 1)), arm])  # (3n, 6): net translation and rotation
    raw = np.random.default_rng(10_000 + seed).normal(scale=LAYOUT_ERROR_MM, size=3 * n)
    offsets = raw - rigid @ np.linalg.lstsq(rigid, raw, rcond=None)[0]
    offsets *= LAYOUT_ERROR_MM / np.sqrt(np.mean(offsets**2))
    return np.asarray(offsets.reshape(n, 3))


def with_layout_error(
    geometry: Geometry,
    x: np.ndarray,
    problem: Problem,
    rotations: np.ndarray,
    translations: np.ndarray,
    noise_px: float,
    seed: int,
    scale: float = 1.0,
) -> tuple[Problem, np.ndarray]:
    """Rays of markers whose true layout differs from the plan ``x`` (:func:`layout_error_mm`); the problem has ``x``.

    ``scale`` multiplies the mismatch (0: the plan is the true layout, the same noise).
    Returns the problem and the true marker points.
    """
    true = x + scale * layout_error_mm(x, seed)
    points = np.einsum("kab,ib->kia", rotations, true) + translations[:, None]
    pixels = geometry.project(points, problem.kv_source_deg[:, None])
    pixels = pixels + np.random.default_rng(seed).normal(scale=noise_px, size=pixels.shape)
    gantry = problem.kv_source_deg - geometry.kv_offset_deg
    return Problem.from_detections(geometry, x, pixels, problem.time_s, gantry), points


def ray_arc(
    n_frames: int, interval_s: float, noise_px: float, seed: int, still: bool
) -> tuple[Problem, np.ndarray, np.ndarray]:
    """The harness's image-arc motion as noisy endpoint pixels (no rendering): problem, true points, true rotations."""
    geometry, x = Geometry(), TWO_MARKER_REFERENCE_MM
    time_s, gantry, rotations, translations = image_arc_truth(n_frames, interval_s)
    if still:
        rotations = np.broadcast_to(np.eye(3), rotations.shape).copy()
    points = np.einsum("kab,ib->kia", rotations, x) + translations[:, None]
    pixels = geometry.project(points, (gantry + geometry.kv_offset_deg)[:, None])
    pixels = pixels + np.random.default_rng(seed).normal(scale=noise_px, size=pixels.shape)
    return Problem.from_detections(geometry, x, pixels, time_s, gantry), points, rotations


def three_point_cases(seed: int) -> Iterator[tuple[str, Problem, np.ndarray, np.ndarray, np.ndarray]]:
    """TM and TRM at 0.388 mm with the first three reference points only, exact layout and mismatched."""
    for name in ("TM", "TRM"):
        sim = simulate(name, noise_mm=0.388, seed=seed)
        p = sim.problem
        x = p.reference_mm[:3]
        three = Problem.from_detections(
            sim.geometry, x, sim.geometry.project(sim.truth_points_mm[:, :3], p.kv_source_deg[:, None]),
            p.time_s, p.kv_source_deg - sim.geometry.kv_offset_deg,
        )  # fmt: skip
        plan = sim.truth_points_mm[:, :3]
        rotations, translations = sim.truth_rotations, sim.truth_translations_mm
        noise_px = 0.388 / sim.geometry.pixel_mm
        exact, _ = with_layout_error(sim.geometry, x, three, rotations, translations, noise_px, seed, scale=0.0)
        yield f"{name} 3 points", exact, plan, rotations, plan
        wrong, points = with_layout_error(sim.geometry, x, three, rotations, translations, noise_px, seed)
        yield f"{name} 3 points, layout", wrong, points, rotations, plan


def cases(seeds: range, layout: bool) -> Iterator[tuple[str, Problem, np.ndarray, np.ndarray, np.ndarray]]:
    """(label, problem, true points, true rotations, the plan's layout moved by the true pose) per case."""
    for seed in seeds:
        for name, noise in (("TRM", 0.22), ("TRM", 0.776), ("TM", 0.388)) if not layout else (("TRM", 0.388),):
            sim = simulate(name, noise_mm=noise, seed=seed)
            plan = sim.truth_points_mm
            yield f"{name} {noise} mm", sim.problem, plan, sim.truth_rotations, plan
            if layout:
                x, t = sim.problem.reference_mm, sim.truth_translations_mm
                problem, points = with_layout_error(
                    sim.geometry, x, sim.problem, sim.truth_rotations, t, noise / sim.geometry.pixel_mm, seed
                )
                yield f"{name} {noise} mm, layout", problem, points, sim.truth_rotations, plan
        if layout:  # three points a frame (as KIM's three markers): a pose fits any layout in one frame
            yield from three_point_cases(seed)
        for n_frames, interval, noise_px in ((60, 0.5, 1.2), (40, 3.0, 0.85)):
            for still in (False, True):
                label = f"{'still ' if still else ''}arc {interval:g} s"
                problem, points, rotations = ray_arc(n_frames, interval, noise_px, seed, still)
                yield label, problem, points, rotations, points
                if layout:
                    translations = points.mean(axis=1) - np.einsum("kab,b->ka", rotations, problem.reference_mm.mean(0))
                    wrong, true_points = with_layout_error(
                        Geometry(), problem.reference_mm, problem, rotations, translations, noise_px, seed
                    )
                    yield f"{label}, layout", wrong, true_points, rotations, points


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3, help="tuning seeds 100, 101, ... (default 3; at most 100)")
    parser.add_argument(
        "--study", choices=["rotation", "layout"], default="layout",
        help="rotation: the rotation model's settings; layout: the prior sd of the layout offsets, on cases "
        "with and without a layout mismatch (default)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if not 1 <= args.seeds <= 100:
        parser.error("--seeds must be between 1 and 100 (tuning seeds are 100-199)")
    settings = LAYOUT_SETTINGS if args.study == "layout" else ROTATION_SETTINGS
    table: dict[str, dict[str, list[list[float]]]] = {}
    for name, problem, points, rotations, plan in cases(range(100, 100 + args.seeds), args.study == "layout"):
        for label, setting in settings.items():
            r = fit_model(problem, "statistical", settings=setting).result
            posed = np.einsum("kab,ib->kia", r.rotations, problem.reference_mm) + r.translations_mm[:, None]
            row = [rms_3d_mm(r.points_mm, points, False), rotation_rms_deg(r.rotations, rotations),
                   rms_3d_mm(posed, plan, False)]  # fmt: skip
            table.setdefault(name, {}).setdefault(label, []).append(row)
    print(
        f"mean over tuning seeds 100-{99 + args.seeds}: 3D RMS of the fitted points against the true markers mm / "
        "rotation RMS deg / 3D RMS of the pose applied to the plan's layout against the plan moved truly mm"
    )
    width = 24
    print(f"{'case':<22}" + "".join(f"{label:>{width}}" for label in settings))
    for name, row in table.items():
        means = {label: np.mean(row[label], axis=0) for label in settings}
        cells = "".join(f"{f'{m[0]:.3f}/{m[1]:.2f}/{m[2]:.3f}':>{width}}" for m in means.values())
        print(f"{name:<22}{cells}")
    overall = {label: np.mean([np.mean(row[label], axis=0) for row in table.values()], axis=0) for label in settings}
    cells = "".join(f"{f'{m[0]:.3f}/{m[1]:.2f}/{m[2]:.3f}':>{width}}" for m in overall.values())
    print(f"{'mean of the cases':<22}{cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
