"""``pm3opt demo``: simulate a TRM arc, reconstruct, evaluate, print and plot."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from ..alternation import solve_alternation
from ..figures import plot_trajectories
from ..io import write_json
from ..metrics import rotation_errors, trajectory_errors
from ..pm3 import solve_pm3
from ..problem import WEIGHT_READINGS
from ..simulate import simulate
from ._common import DEFAULT_READING, check_out_dir, metrics_table

HELP = "end-to-end demo on built-in data: simulate, reconstruct, evaluate, plot"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "demo",
        help=HELP,
        description=(
            HELP + ". Simulates the paper's TRM scenario (40 projections, 18 deg apart), writes the "
            "contract files, reconstructs with the production solver, prints the error table and "
            "saves the Fig. 5-style figure trajectories.png."
        ),
    )
    p.add_argument(
        "--out", type=Path, default=Path("pm3opt-demo"), metavar="DIR", help="output folder (default ./pm3opt-demo)"
    )
    p.add_argument("--scenario", default="TRM", help="scenario (default TRM)")
    p.add_argument("--noise-mm", type=float, default=0.0, metavar="SIGMA", help="2D noise, mm (default 0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights", choices=sorted(WEIGHT_READINGS), default=DEFAULT_READING)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    console = Console(width=max(Console().width, 100))
    out = check_out_dir(args.out)
    weights = WEIGHT_READINGS[args.weights]
    sim = simulate(
        args.scenario,
        noise_mm=args.noise_mm,
        seed=args.seed,
        temporal_weight=weights["temporal_weight"],
        rigid_weight=weights["rigid_weight"],
    )
    sim.write(out / "input")
    problem = sim.problem
    with console.status("reconstructing"):
        pm3 = solve_pm3(problem)
        result = solve_alternation(problem)
    result.write(out / "reconstruction", problem, {"weights_reading": args.weights})
    rows = []
    metrics = {}
    for name, res in (("PM3 (T only)", pm3), ("6-DoF PM3", result)):
        m = trajectory_errors(res.points_mm, sim.truth_points_mm)
        m.update(rotation_errors(res.rotations, sim.truth_rotations))
        metrics[name] = m
        rows.append((name, m))
    write_json(out / "metrics.json", metrics)
    figure = plot_trajectories(
        out / "trajectories.png", problem.time_s, result.points_mm, sim.truth_points_mm,
        title=f"{sim.scenario.name}, noise {args.noise_mm} mm, weights {args.weights}",
    )  # fmt: skip
    console.print(metrics_table(rows, title=f"{sim.scenario.name}: errors against the truth (mm, deg)"))
    console.print(
        f"6-DoF PM3: {result.status} after {result.iterations} iterations in {result.seconds:.2f} s, "
        f"objective {result.objective:.6g}"
    )
    console.print(f"inputs: {out / 'input'}; reconstruction: {out / 'reconstruction'}; figure: {figure}")
    return 0
