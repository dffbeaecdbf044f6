"""``pm3opt reconstruct``: 6-DoF reconstruction from contract files."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from ..errors import InputError
from ..io import RECONSTRUCTION_FILES, ResultFolder, write_result
from ..problem import Problem
from ..solvers import solver_names
from ._common import add_model_option, add_weight_options, fit_from_args, model_from_args

HELP = "6-DoF reconstruction: trajectory.csv, poses.csv and summary.json from contract files"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "reconstruct",
        help=HELP,
        description=(
            HELP + ". Reads geometry.toml, reference.csv and detections.csv (docs: Coordinates, Files), solves "
            "the 6-DoF PM3 problem of the chosen model and writes the reconstructed points, the poses "
            "(with per-frame standard deviations when the model gives them) and a summary. The files are "
            "written as one set: DIR holds the old complete result or the new one, never a mix."
        ),
    )
    p.add_argument("--geometry", type=Path, required=True, metavar="G", help="geometry.toml")
    p.add_argument("--reference", type=Path, required=True, metavar="R", help="reference.csv")
    p.add_argument("--detections", type=Path, required=True, metavar="D", help="detections.csv")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--solver", default=None, choices=solver_names(),
        help=(
            "alternation: the paper's method (default for the paper's F); fast: damped Newton, the same "
            "minimum (default for --model statistical); pm3: translation only; ipopt: the joint problem in "
            "casadi/IPOPT (its own stopping tolerance, 1e-12); every solver takes the same --initial, --tol and "
            "--max-iterations. The real-data models use their own solver"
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
    p.add_argument("--figure", action="store_true", help="also draw poses.png: the six pose components, +-2 sd bands")
    add_weight_options(p)
    add_model_option(p)
    p.set_defaults(func=run)


def solver_options(args: argparse.Namespace) -> dict[str, object]:
    """The solver contract's common options from the command line (the same for every solver).

    The statistical model sets the start of each of its rounds itself: no ``initial``.
    """
    options: dict[str, object] = {"initial": args.initial, "tol": args.tol, "max_iterations": args.max_iterations}
    if model_from_args(args) == "statistical":
        del options["initial"]
    return options


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if args.min_confidence is not None and not 0.0 <= args.min_confidence <= 1.0:
        raise InputError(f"--min-confidence must be in [0, 1], got {args.min_confidence:g}")
    model = model_from_args(args)
    problem = Problem.from_files(args.geometry, args.reference, args.detections, min_confidence=args.min_confidence)
    files = (*RECONSTRUCTION_FILES, "poses.png") if args.figure else RECONSTRUCTION_FILES
    folder = ResultFolder(args.out, files)
    with console.status(f"solving {problem.n_frames} frames x {problem.n_points} points, model {model}"):
        options = {} if model.startswith("real-data") else solver_options(args)
        fit = fit_from_args(problem, args, args.solver, **options)
    result = fit.result
    extra = {
        "model": model, "weights_reading": args.weights, "tol": args.tol, "min_confidence": args.min_confidence,
        "points": problem.n_points, "noise_mm": fit.noise_mm, "model_info": fit.info,
        "temporal_weight": fit.problem.temporal_weight, "rigid_weight": fit.problem.rigid_weight,
    }  # fmt: skip
    # Per-frame sd are written for the statistical model only: for the paper's F they are not
    # calibrated (the accuracy page's coverage figures), and its files stay as they were.
    with folder.writing() as tmp:
        write_result(tmp, result, problem, extra, pose_sd=fit.pose_sd if model == "statistical" else None)
        if args.figure:
            from ..figures import plot_poses

            plot_poses(tmp / "poses.png", problem.time_s, result.translations_mm, result.rotations, fit.pose_sd,
                       title=f"{args.detections.name}: model {model}")  # fmt: skip
    console.print(
        f"{model} ({result.solver}): {result.status} after {result.iterations} iterations, objective "
        f"{result.objective:.6g}, {result.seconds:.3f} s; {problem.n_frames} frames "
        f"({problem.frames_without_detection} without detections), {int(problem.mask.sum())} detections -> "
        f"{args.out}"
    )
    return 0
