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

SETTINGS = {
    "no rotation prior": StatisticalSettings(rotation_prior=False),
    "rotation Gaussian": StatisticalSettings(rotation_coupling=False),
    "with coupling (default)": StatisticalSettings(),
}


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


def cases(seeds: range) -> Iterator[tuple[str, Problem, np.ndarray, np.ndarray]]:
    for seed in seeds:
        for noise in (0.22, 0.776):
            sim = simulate("TRM", noise_mm=noise, seed=seed)
            yield f"TRM {noise} mm", sim.problem, sim.truth_points_mm, sim.truth_rotations
        sim = simulate("TM", noise_mm=0.388, seed=seed)
        yield "TM 0.388 mm", sim.problem, sim.truth_points_mm, sim.truth_rotations
        for n_frames, interval, noise_px in ((60, 0.5, 1.2), (40, 3.0, 0.85)):
            for still in (False, True):
                label = f"{'still ' if still else ''}arc {interval:g} s"
                yield (label, *ray_arc(n_frames, interval, noise_px, seed, still))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3, help="tuning seeds 100, 101, ... (default 3; at most 100)")
    args = parser.parse_args(argv)
    if not 1 <= args.seeds <= 100:
        parser.error("--seeds must be between 1 and 100 (tuning seeds are 100-199)")
    table: dict[str, dict[str, list[list[float]]]] = {}
    for name, problem, points, rotations in cases(range(100, 100 + args.seeds)):
        for label, settings in SETTINGS.items():
            r = fit_model(problem, "statistical", settings=settings).result
            row = [rms_3d_mm(r.points_mm, points, False), rotation_rms_deg(r.rotations, rotations)]
            table.setdefault(name, {}).setdefault(label, []).append(row)
    print(f"mean over tuning seeds 100-{99 + args.seeds}: 3D RMS mm / rotation RMS deg")
    print(f"{'case':<16}" + "".join(f"{label:>26}" for label in SETTINGS))
    for name, row in table.items():
        means = {label: np.mean(row[label], axis=0) for label in SETTINGS}
        cells = "".join(f"{f'{m[0]:.3f} / {m[1]:.2f}':>26}" for m in means.values())
        print(f"{name:<16}{cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
