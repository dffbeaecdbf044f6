"""Simulation I (noise-free) of the paper under both readings of its weights.

Per scenario and reading: RMS error per axis and 3D (mm), rotation-angle error
(mean ± std, deg, pitch/yaw/roll), iterations, status and time of the production solve.

    python benchmarks/simulation_table.py [--solver alternation] [--noise-mm 0]
"""

from __future__ import annotations

import argparse

from pm3opt import WEIGHT_READINGS, rotation_errors, trajectory_errors
from pm3opt.simulate import simulate
from pm3opt.solvers import get_solver, solver_names

SIMULATION_I = ("TM", "RM-lr", "RM-ap", "RM-si", "RM-all", "TRM-ap", "TRM-si", "TRM")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--solver", default="alternation", choices=solver_names())
    parser.add_argument("--noise-mm", type=float, default=0.0)
    parser.add_argument("--trace", default="lujan", choices=["lujan", "liver"])
    args = parser.parse_args()
    solve = get_solver(args.solver)
    header = (
        "| scenario | weights | RMS lr | RMS ap | RMS si | RMS 3D | >1 mm % | pitch err ° | yaw err ° | roll err ° "
        "| iterations | status | s |"
    )
    print(f"solver {args.solver}, noise {args.noise_mm} mm, trace {args.trace}")
    print(header)
    print("|" + "---|" * 13)
    for name in SIMULATION_I:
        for reading, weights in WEIGHT_READINGS.items():
            sim = simulate(name, noise_mm=args.noise_mm, trace=args.trace, **weights)
            result = solve(sim.problem)
            e = trajectory_errors(result.points_mm, sim.truth_points_mm)
            r = rotation_errors(result.rotations, sim.truth_rotations)
            angles = " | ".join(
                f"{r[f'rot_{a}_mean_deg']:.4f} ± {r[f'rot_{a}_std_deg']:.4f}" for a in ("lr", "ap", "si")
            )
            print(
                f"| {name} | {reading} | {e['rms_lr_mm']:.4f} | {e['rms_ap_mm']:.4f} | {e['rms_si_mm']:.4f} | "
                f"{e['rms_3d_mm']:.4f} | {e['pct_over_1.0mm']:.1f} | {angles} | {result.iterations} | "
                f"{result.status} | {result.seconds:.2f} |"
            )


if __name__ == "__main__":
    main()
