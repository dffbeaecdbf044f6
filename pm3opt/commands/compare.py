"""``pm3opt compare``: the same problem through every formulation, side by side."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rich.console import Console

from ..errors import InputError
from ..io import ResultFolder, write_csv, write_json
from ..problem import Problem
from ._common import add_model_option, add_weight_options, final_problem_from_args, model_weights

HELP = "same problem through every formulation (production, cvxpy QP alternation, IPOPT), side by side"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "compare",
        help=HELP,
        description=(
            HELP + ". The problem is a simulated scenario (--scenario) or contract files (--geometry, "
            "--reference, --detections). Prints status, objective, the differences to the baseline "
            "(production) result and the time of each formulation; with --out also writes "
            "compare.csv and compare.json."
        ),
    )
    source = p.add_argument_group("problem")
    source.add_argument("--scenario", metavar="NAME", help="simulate this scenario (see `pm3opt simulate --help`)")
    source.add_argument("--noise-mm", type=float, default=0.0, metavar="SIGMA", help="2D noise of the scenario, mm")
    source.add_argument("--seed", type=int, default=0, help="seed of the scenario's noise (default 0)")
    source.add_argument("--frames", type=int, metavar="N", help="number of projections (scenario default)")
    source.add_argument(
        "--missing-fraction", type=float, default=0.0, metavar="F", help="fraction of detections removed"
    )
    source.add_argument("--geometry", type=Path, metavar="G", help="geometry.toml (instead of --scenario)")
    source.add_argument("--reference", type=Path, metavar="R", help="reference.csv")
    source.add_argument("--detections", type=Path, metavar="D", help="detections.csv")
    p.add_argument(
        "--formulations", metavar="NAMES",
        help="comma-separated subset of the registry (default: all of them)",
    )  # fmt: skip
    p.add_argument(
        "--baseline", default="alternation", metavar="NAME", help="result to diff against (default alternation)"
    )
    p.add_argument(
        "--initial", default="pm3", choices=["pm3", "identity", "model"],
        help="starting pose (default pm3); model: the solution of --model's own fit (a stationarity check)",
    )  # fmt: skip
    p.add_argument(
        "--max-iterations", type=int, default=None, metavar="K",
        help="iteration cap of every formulation (default: each one's own, 20000 for the alternation)",
    )  # fmt: skip
    p.add_argument(
        "--qp-max-iterations", type=int, default=None, metavar="K",
        help="iteration cap of qp-alternation alone (default: its own, 2000; one Clarabel solve per iteration)",
    )  # fmt: skip
    p.add_argument("--ipopt-tol", type=float, metavar="TOL", help="IPOPT's own tol (default: the formulation's)")
    p.add_argument("--out", type=Path, metavar="DIR", help="also write compare.csv and compare.json here")
    add_weight_options(p)
    add_model_option(p)
    p.set_defaults(func=run)


def problem_from_args(args: argparse.Namespace) -> tuple[Problem, dict[str, Any]]:
    """The problem named on the command line and a description of it."""
    weights: dict[str, Any] = dict(model_weights(args))
    files = (args.geometry, args.reference, args.detections)
    if args.scenario is not None:
        if any(f is not None for f in files):
            raise InputError("give either --scenario or --geometry/--reference/--detections, not both")
        from ..simulate import simulate

        sim = simulate(
            args.scenario, noise_mm=args.noise_mm, seed=args.seed, n_frames=args.frames,
            missing_fraction=args.missing_fraction, **weights,
        )  # fmt: skip
        source = {"scenario": sim.scenario.name, **sim.settings}
        return sim.problem, source
    if any(f is None for f in files):
        raise InputError("give --scenario NAME, or all of --geometry, --reference and --detections")
    problem = Problem.from_files(*files, **weights)
    return problem, {
        "geometry": str(args.geometry),
        "reference": str(args.reference),
        "detections": str(args.detections),
    }


def _format(value: Any, digits: str) -> str:
    return "" if value is None else format(value, digits)


def run(args: argparse.Namespace) -> int:
    from formulations import compare_formulations, formulation_names

    problem, source = problem_from_args(args)
    problem, start = final_problem_from_args(problem, args)
    source["model"] = args.model or args.weights
    names = None
    if args.formulations:
        names = [name.strip() for name in args.formulations.split(",") if name.strip()]
        unknown = [name for name in names if name not in formulation_names()]
        if unknown:
            raise InputError(
                f"--formulations: unknown {', '.join(unknown)}; choose from {', '.join(formulation_names())}"
            )
    folder = None if args.out is None else ResultFolder(args.out, ("compare.csv", "compare.json"))
    initial: Any = args.initial
    if initial == "model":
        from ..statistical import fit_model

        initial = start if start is not None else fit_model(problem, "paper-temporal", weights={}).result
    common: dict[str, Any] = {"initial": initial, "tol": args.tol, "max_iterations": args.max_iterations}
    if args.ipopt_tol is not None:  # IPOPT's own option: only IPOPT takes it
        common["ipopt_tol"] = args.ipopt_tol
    options: dict[str, dict[str, Any]] = {}
    if args.qp_max_iterations is not None:
        options["qp-alternation"] = {"max_iterations": args.qp_max_iterations}
    console = Console(stderr=True)
    with console.status(f"comparing formulations on {problem.n_frames} frames x {problem.n_points} points"):
        comparison = compare_formulations(problem, names, baseline=args.baseline, options=options, common=common)

    from rich.table import Table

    table = Table(
        title=f"formulations on {source.get('scenario', 'contract files')} "
        f"(w_t={problem.temporal_weight:g}, w_r={problem.rigid_weight:g})",
        caption=f"differences to {comparison.baseline}: relative objective, max point distance, max rotation angle",
    )
    for label in ("formulation", "status", "objective", "rel. diff", "max Δy mm", "max ΔR deg", "iter.", "s"):
        table.add_column(label, justify="left" if label in ("formulation", "status") else "right")
    for row in comparison.rows:
        table.add_row(
            row["formulation"], row["status"], f"{row['objective']:.12g}", _format(row["objective_rel_diff"], ".2e"),
            f"{row['max_point_diff_mm']:.2e}", f"{row['max_rotation_diff_deg']:.2e}", str(row["iterations"]),
            f"{row['seconds']:.3f}",
        )  # fmt: skip
    Console(width=max(Console().width, 120)).print(table)
    if folder is not None:
        with folder.writing() as tmp:
            _write_comparison(
                tmp, comparison, problem, source, {"common": {**common, "initial": args.initial}, **options}
            )
        console.print(f"-> {args.out / 'compare.csv'}, {args.out / 'compare.json'}")
    return 0


def _write_comparison(out: Path, comparison: Any, problem: Problem, source: dict[str, Any], options: Any) -> None:
    """``compare.csv`` (one row per formulation) and ``compare.json`` into ``out``."""
    from formulations import COMPARISON_COLUMNS

    write_csv(
        out / "compare.csv", COMPARISON_COLUMNS, ([row[c] for c in COMPARISON_COLUMNS] for row in comparison.rows)
    )
    write_json(
        out / "compare.json",
        {
            "baseline": comparison.baseline,
            "problem": {
                **source, "frames": problem.n_frames, "points": problem.n_points,
                "detections": int(problem.mask.sum()), "temporal_weight": problem.temporal_weight,
                "rigid_weight": problem.rigid_weight, "paper_objective": problem.is_paper_objective,
            },
            "options": options,
            "rows": comparison.rows,
            "results": {name: result.summary() for name, result in comparison.results.items()},
        },
    )  # fmt: skip
