"""``pm3opt reconstruct``: 6-DoF reconstruction from contract files."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from ..errors import InputError
from ..problem import Problem
from ..solvers import run as run_solver
from ..solvers import solver_names
from ._common import add_weight_options, check_out_dir, weights_from_args

HELP = "6-DoF reconstruction: trajectory.csv, poses.csv and summary.json from contract files"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "reconstruct",
        help=HELP,
        description=(
            HELP + ". Reads geometry.toml, reference.csv and detections.csv (docs: Coordinates, Files), solves "
            "the 6-DoF PM3 problem and writes the reconstructed points, the poses and a summary."
        ),
    )
    p.add_argument("--geometry", type=Path, required=True, metavar="G", help="geometry.toml")
    p.add_argument("--reference", type=Path, required=True, metavar="R", help="reference.csv")
    p.add_argument("--detections", type=Path, required=True, metavar="D", help="detections.csv")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--solver", default="alternation", choices=solver_names(),
        help=(
            "alternation: the paper's method (default); pm3: translation only; fast: damped Newton, the same "
            "minimum; ipopt: the joint problem in casadi/IPOPT (its own stopping tolerance, 1e-12); "
            "every solver takes the same --initial, --tol and --max-iterations"
        ),
    )  # fmt: skip
    p.add_argument("--initial", default="pm3", choices=["pm3", "identity"], help="starting pose (default pm3)")
    p.add_argument(
        "--max-iterations", type=int, default=None, metavar="K",
        help="iteration cap (default: the solver's own, 20000 for the alternation)",
    )  # fmt: skip
    p.add_argument(
        "--min-confidence", type=float, default=None, metavar="C",
        help="leave out detections whose confidence column (written by pm3opt detect) is below C (default: use all)",
    )  # fmt: skip
    add_weight_options(p)
    p.set_defaults(func=run)


def solver_options(args: argparse.Namespace) -> dict[str, object]:
    """The solver contract's common options from the command line (the same for every solver)."""
    return {"initial": args.initial, "tol": args.tol, "max_iterations": args.max_iterations}


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if args.min_confidence is not None and not 0.0 <= args.min_confidence <= 1.0:
        raise InputError(f"--min-confidence must be in [0, 1], got {args.min_confidence:g}")
    problem = Problem.from_files(
        args.geometry, args.reference, args.detections, min_confidence=args.min_confidence, **weights_from_args(args)
    )
    out = check_out_dir(args.out)
    with console.status(f"solving {problem.n_frames} frames x {problem.n_points} points with {args.solver}"):
        result = run_solver(args.solver, problem, **solver_options(args))
    extra = {"weights_reading": args.weights, "tol": args.tol, "min_confidence": args.min_confidence}
    result.write(out, problem, extra)
    console.print(
        f"{args.solver}: {result.status} after {result.iterations} iterations, objective {result.objective:.6g}, "
        f"{result.seconds:.3f} s; {problem.n_frames} frames ({problem.frames_without_detection} without "
        f"detections), {int(problem.mask.sum())} detections -> {out}"
    )
    return 0
