"""Both readings of the paper's weights on the simulated scenarios, as a Markdown table.

Run from the repository root::

    python docs/weights_study.py

It simulates each scenario (40 projections, 18 deg apart), reconstructs it under both
readings with a registered solver (by default the production alternation:
translation-only PM3 start, tolerance 5e-7, at most 20000 iterations; ``--solver fast``
for the fast exact solver, with its defaults), and prints one row per scenario, noise
level and reading. The tables in ``docs/formulation.md`` are this script's output.
"""

from __future__ import annotations

import argparse

from pm3opt import WEIGHT_READINGS, rotation_errors, trajectory_errors
from pm3opt.simulate import simulate
from pm3opt.solvers import get_solver, solver_names

SCENARIOS = ("TM", "RM-si", "RM-all", "TRM")
NOISE_MM = (0.0, 0.388)


def rows(
    scenarios: tuple[str, ...] = SCENARIOS,
    noise_levels: tuple[float, ...] = NOISE_MM,
    seed: int = 0,
    solver: str = "alternation",
) -> list[dict]:
    """One dict per (scenario, noise, reading): errors, iterations, status, seconds."""
    solve = get_solver(solver)
    options = {"track_objective": False} if solver == "alternation" else {}
    out = []
    for name in scenarios:
        for noise_mm in noise_levels:
            for reading, weights in WEIGHT_READINGS.items():
                sim = simulate(
                    name,
                    noise_mm=noise_mm,
                    seed=seed,
                    temporal_weight=weights["temporal_weight"],
                    rigid_weight=weights["rigid_weight"],
                )
                result = solve(sim.problem, **options)
                errors = trajectory_errors(result.points_mm, sim.truth_points_mm)
                angles = rotation_errors(result.rotations, sim.truth_rotations)
                out.append(
                    {
                        "scenario": name,
                        "noise_mm": noise_mm,
                        "reading": reading,
                        "rms_3d_mm": errors["rms_3d_mm"],
                        "rms_ap_mm": errors["rms_ap_mm"],
                        "rot_total_mean_deg": angles["rot_total_mean_deg"],
                        "iterations": result.iterations,
                        "status": result.status,
                        "seconds": result.seconds,
                    }
                )
    return out


def markdown(table: list[dict]) -> str:
    """The rows as a Markdown table."""
    lines = [
        "| scenario | noise (mm) | reading | 3D RMS (mm) | AP RMS (mm) | mean rotation error (deg) "
        "| iterations | status | time (s) |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: | --- | ---: |",
    ]
    for r in table:
        lines.append(
            f"| {r['scenario']} | {r['noise_mm']:g} | {r['reading']} | {r['rms_3d_mm']:.3f} | {r['rms_ap_mm']:.3f} "
            f"| {r['rot_total_mean_deg']:.3f} | {r['iterations']} | {r['status']} | {r['seconds']:.2f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the 2D noise (default 0)")
    parser.add_argument("--solver", default="alternation", choices=solver_names(), help="default alternation")
    args = parser.parse_args()
    print(markdown(rows(seed=args.seed, solver=args.solver)))


if __name__ == "__main__":
    main()
