"""Latency of the causal estimator: per update (detections in, pose out) and per image (read + detect + update).

Per update: one simulated arc of 5,100 frames (TM-0.3s, 0.388 mm of 2D noise) per seed, fed
frame by frame; the latency of the updates at arc lengths 10, 100, 1000 and 5000 is the
time of updates ``[L, L + min(L, 100))`` over the seeds, taken interleaved (one update of
each length in turn, after each estimator was fed the frames before ``L``), so that the
lengths are compared side by side under the same load. Per image: a rendered arc (DICOM,
the simulator's two-marker phantom) through ``pm3opt track``'s own path (read the file,
identify the endpoints, update). Median and 99th percentile, ms. Nothing here is a test:
the figures are printed, measured on the machine at hand (2 shared cores when written).

Usage (from the repository root)::

    python benchmarks/bench_online.py [--seeds 3] [--images 200] [--six-dof [--every-linearisation]] [--round-2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from pm3opt.online import OnlineEstimator, OnlineSettings, feed_problem_frame
from pm3opt.simulate import simulate

ARC_LENGTHS = (10, 100, 1000, 5000)


def update_latencies(seeds: int, forms: dict[str, OnlineSettings]) -> dict[str, dict[int, np.ndarray]]:
    """Latency (ms) of the updates at each arc length, over ``seeds`` arcs, per form.

    One estimator per arc length is first fed the arc's frames up to that length (not
    timed); then the timed updates ``[L, L + min(L, 100))`` of all lengths and forms are
    interleaved, one update of each in turn, so that the machine's load at the time falls
    on every length alike (the ratio of two lengths is measured side by side).
    """
    samples: dict[str, dict[int, list[float]]] = {label: {n: [] for n in ARC_LENGTHS} for label in forms}
    for seed in range(seeds):
        problem = simulate("TM-0.3s", noise_mm=0.388, seed=seed, n_frames=max(ARC_LENGTHS) + 100).problem
        warm: dict[tuple[str, int], OnlineEstimator] = {}
        for label, settings in forms.items():
            for n in ARC_LENGTHS:
                estimator = OnlineEstimator(problem.reference_mm, settings, geometry=problem.geometry)
                for k in range(n):
                    feed_problem_frame(estimator, problem, k)
                warm[label, n] = estimator
        for j in range(max(min(n, 100) for n in ARC_LENGTHS)):
            for (_label, n), estimator in warm.items():
                if j < min(n, 100):
                    feed_problem_frame(estimator, problem, n + j)
        for (label, n), estimator in warm.items():
            samples[label][n].extend(estimator.causal().latency_ms[n : n + min(n, 100)].tolist())
    return {label: {n: np.array(v) for n, v in per.items()} for label, per in samples.items()}


def image_latencies(count: int, guided_roi_mm: float | None) -> np.ndarray:
    """Read + detect + update (ms) per projection of a rendered arc of ``count`` images."""
    from pm3opt.commands.track import ImageTracker
    from pm3opt.detect.readers import read_image_folder
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, write_image_arc

    sim = simulate("TM-0.3s", noise_mm=0.0, n_frames=count, reference_mm=TWO_MARKER_REFERENCE_MM)
    with tempfile.TemporaryDirectory() as tmp:
        p = sim.problem
        write_image_arc(Path(tmp), sim.geometry, sim.truth_points_mm, p.time_s, p.gantry_deg, frame=p.frame,
                        rotations=sim.truth_rotations, image_format="dicom")  # fmt: skip
        frames, _ = read_image_folder(tmp, sim.geometry)
        latencies = []
        for guided in (None, guided_roi_mm):  # side by side: the full ROI in every frame, then guided
            estimator = OnlineEstimator(p.reference_mm, geometry=sim.geometry)
            tracker = ImageTracker(estimator, guided)
            for item in frames:
                tracker.process(item)
            latencies.append(estimator.causal().latency_ms)
        return np.array(latencies)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3, help="arcs per arc-length figure (default 3)")
    parser.add_argument("--images", type=int, default=200, help="projections of the image arc (default 200)")
    parser.add_argument("--six-dof", action="store_true", help="time the 6-DoF form")
    parser.add_argument(
        "--every-linearisation", action="store_true",
        help="also time, arc by arc side by side, the form without the convergence stop (gauss_newton_tol ~ 0: the "
        "solve after the reweighting linearises gauss_newton_iterations times, as every solve of the first round did)",
    )  # fmt: skip
    parser.add_argument(
        "--round-2",
        action="store_true",
        help="also time, arc by arc side by side, the second round's default (robust_model None)",
    )
    args = parser.parse_args(argv)
    forms = {"default": OnlineSettings(six_dof=args.six_dof)}
    if args.round_2:
        forms["round 2"] = OnlineSettings(six_dof=args.six_dof, robust_model=None)
    if args.every_linearisation:
        forms["every linearisation"] = OnlineSettings(six_dof=args.six_dof, gauss_newton_tol=1e-300)
    medians = {}
    for label, per_length in update_latencies(args.seeds, forms).items():
        print(f"update latency ({'6-DoF' if args.six_dof else 'translation'}, {label}), ms:")
        for n, v in per_length.items():
            cells = f"median {np.median(v):6.3f}  p99 {np.percentile(v, 99):6.3f}"
            print(f"  arc length {n:5d}: {cells}  ({v.size} updates)")
        ratio = np.median(per_length[5000]) / np.median(per_length[100])
        print(f"  median at 5000 / median at 100: {ratio:.3f}")
        medians[label] = np.median(np.concatenate(list(per_length.values())))
    if "every linearisation" in medians:
        print(f"median over all lengths, default / every linearisation: "
              f"{medians['default'] / medians['every linearisation']:.3f}")  # fmt: skip
    if args.images > 0:
        both = image_latencies(args.images, 10.0)
        for label, v in zip(("full ROI every frame", "guided ROI (10 mm)"), both):
            print(f"read + detect + update per projection, {label}, ms: median {np.median(v):.2f}  "
                  f"p99 {np.percentile(v, 99):.2f}  ({v.size} projections)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
