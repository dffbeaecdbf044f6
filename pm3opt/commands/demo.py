"""``pm3opt demo``: simulate a TRM arc, reconstruct, evaluate, print and plot."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from ..alternation import solve_alternation
from ..fast import solve_fast
from ..figures import plot_poses, plot_trajectories
from ..io import ResultFolder, write_json, write_result
from ..metrics import rotation_errors, trajectory_errors
from ..pm3 import solve_pm3
from ..problem import WEIGHT_READINGS
from ..simulate import simulate
from ..statistical import MODEL_NAMES, fit_model
from ._common import DEFAULT_READING, metrics_table

HELP = "end-to-end demo on built-in data: simulate, reconstruct, evaluate, plot"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "demo",
        help=HELP,
        description=(
            HELP + ". Simulates the paper's TRM scenario (40 projections, 18 deg apart), writes the "
            "contract files, reconstructs with the production solver (the paper's alternation, under "
            "--weights) and, for comparison, under the other reading of the paper's weights with the "
            "fast exact solver, prints the error table and "
            "saves the Fig. 5-style figure trajectories.png. Then the image pipeline on the same "
            "scenario with two 10 mm markers: renders the kV projections (images-input/images), "
            "identifies the endpoints, reconstructs, and adds the errors from the identified and "
            "from the exact 2D positions to the table (identification.json: 2D accuracy)."
        ),
    )
    p.add_argument(
        "--out", type=Path, default=Path("pm3opt-demo"), metavar="DIR", help="output folder (default ./pm3opt-demo)"
    )
    p.add_argument("--scenario", default="TRM", help="scenario (default TRM)")
    p.add_argument("--noise-mm", type=float, default=0.0, metavar="SIGMA", help="2D noise, mm (default 0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights", choices=sorted(WEIGHT_READINGS), default=DEFAULT_READING)
    p.add_argument(
        "--model", choices=MODEL_NAMES, default=None, metavar="NAME",
        help=f"model of the main reconstruction (default: the paper's F under --weights): {', '.join(MODEL_NAMES)}",
    )  # fmt: skip
    p.add_argument(
        "--no-images", action="store_true",
        help="skip the image pipeline (render projections of two 10 mm markers, identify, reconstruct)",
    )  # fmt: skip
    p.set_defaults(func=run)


#: What the demo writes into its folder (one result set).
DEMO_FILES = ("metrics.json", "identification.json", "trajectories.png", "poses.png")
DEMO_FOLDERS = ("input", "reconstruction", "images-input")


def run(args: argparse.Namespace) -> int:
    folder = ResultFolder(args.out, DEMO_FILES, DEMO_FOLDERS)
    with folder.writing() as tmp:
        _demo(tmp, args)
    console = Console(width=max(Console().width, 132))
    console.print(
        f"inputs: {args.out / 'input'}; reconstruction: {args.out / 'reconstruction'}; "
        f"figures: {args.out / 'trajectories.png'}, {args.out / 'poses.png'}"
    )
    return 0


def _demo(out: Path, args: argparse.Namespace) -> None:
    """Everything the demo writes, into ``out``."""
    console = Console(width=max(Console().width, 132))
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
    other = next(name for name in WEIGHT_READINGS if name != args.weights)
    model = args.model or args.weights
    with console.status("reconstructing"):
        pm3 = solve_pm3(problem)
        result = solve_alternation(problem)
        # The other reading of the paper's weights, solved to its optimum by the fast solver
        # (the alternation needs thousands of iterations under paper-rigid).
        other_result = solve_fast(problem.with_weights(**WEIGHT_READINGS[other]))
        statistical = fit_model(problem, "statistical")
        main = fit_model(problem, model, weights={}) if model != "statistical" else statistical
    # Per-frame sd only for the statistical model, as in reconstruct (not calibrated for the paper's F).
    write_result(out / "reconstruction", main.result, problem, {"weights_reading": args.weights, "model": model},
                 pose_sd=main.pose_sd if model == "statistical" else None)  # fmt: skip
    rows = []
    metrics = {}
    runs = [("PM3 (T only)", pm3), ("6-DoF PM3", result), (f"6-DoF, {other} (fast)", other_result),
            ("statistical model", statistical.result)]  # fmt: skip
    if model not in (args.weights, "statistical"):
        runs.append((f"model {model}", main.result))
    for name, res in runs:
        m = trajectory_errors(res.points_mm, sim.truth_points_mm)
        m.update(rotation_errors(res.rotations, sim.truth_rotations))
        metrics[name] = m
        rows.append((name, m))
    if not getattr(args, "no_images", False):
        rows += _image_pipeline(out, args, weights, metrics, console)
    write_json(out / "metrics.json", metrics)
    plot_trajectories(
        out / "trajectories.png", problem.time_s, main.result.points_mm, sim.truth_points_mm,
        title=f"{sim.scenario.name}, noise {args.noise_mm} mm, model {model}",
    )  # fmt: skip
    plot_poses(out / "poses.png", problem.time_s, statistical.result.translations_mm, statistical.result.rotations,
               statistical.pose_sd, truth=(sim.truth_rotations, sim.truth_translations_mm),
               title=f"{sim.scenario.name}, noise {args.noise_mm} mm: statistical model, ±2 sd")  # fmt: skip
    console.print(metrics_table(rows, title=f"{sim.scenario.name}: errors against the truth (mm, deg)"))
    console.print(
        f"6-DoF PM3 ({args.weights}, alternation): {result.status} after {result.iterations} iterations in "
        f"{result.seconds:.2f} s, objective {result.objective:.6g}; {other} (fast solver): {other_result.status} "
        f"after {other_result.iterations} steps in {other_result.seconds:.2f} s"
    )


def _image_pipeline(
    out: Path, args: argparse.Namespace, weights: dict[str, float], metrics: dict[str, Any], console: Console
) -> list[tuple[str, dict[str, object]]]:
    """Images -> identification -> reconstruction -> evaluation, beside the exact-2D result,
    on the same scenario with the two-marker reference (issue 4)."""
    from ..detect import detect_images, write_detections
    from ..problem import Problem
    from ..simulate.images import TWO_MARKER_REFERENCE_MM, write_image_arc

    sim = simulate(
        args.scenario, noise_mm=0.0, seed=args.seed, reference_mm=TWO_MARKER_REFERENCE_MM,
        temporal_weight=weights["temporal_weight"], rigid_weight=weights["rigid_weight"],
    )  # fmt: skip
    folder = out / "images-input"
    sim.write(folder)
    p = sim.problem
    with console.status(f"rendering {p.n_frames} kV projections"):
        write_image_arc(folder / "images", sim.geometry, sim.truth_points_mm, p.time_s, p.gantry_deg,
                        frame=p.frame, rotations=sim.truth_rotations, image_format="tiff", seed=args.seed)  # fmt: skip
    with console.status("identifying marker endpoints"):
        run_ = detect_images(folder / "images", sim.geometry, TWO_MARKER_REFERENCE_MM)
        write_detections(folder / "detections-identified.csv", run_)
    found = np.isfinite(run_.pixels[..., 0])
    err = np.abs(run_.pixels - sim.pixels_exact)[found]
    detected = Problem.from_detections(sim.geometry, TWO_MARKER_REFERENCE_MM, run_.pixels, run_.time_s,
                                       run_.gantry_deg, frame=run_.frame, **weights)  # fmt: skip
    rows = []
    with console.status("reconstructing from exact and from identified 2D positions"):
        for name, problem in (("2 markers, exact 2D", p), ("2 markers, from images", detected)):
            res = solve_alternation(problem)
            m = trajectory_errors(res.points_mm, sim.truth_points_mm)
            m.update(rotation_errors(res.rotations, sim.truth_rotations))
            metrics[name] = m
            rows.append((name, m))
    ms = 1000.0 * float(np.mean([d.seconds for d in run_.detections]))
    write_json(
        out / "identification.json",
        {
            "endpoints_found_pct": 100.0 * float(found.mean()),
            "within_1px_u_and_v_pct": 100.0 * float(np.mean(np.all(err <= 1, 1))) if err.size else None,
            "max_error_px": float(err.max()) if err.size else None,
            "ms_per_projection": ms,
            "failures": [message for _, message in run_.failures],
        },
    )
    within = 100.0 * float(np.mean(np.all(err <= 1, 1))) if err.size else float("nan")
    console.print(
        f"identification: {100 * found.mean():.1f}% of endpoints found, {within:.1f}% within 1 px (u and v), "
        f"max error {err.max() if err.size else float('nan'):.2f} px, {ms:.1f} ms per projection"
    )
    return rows
