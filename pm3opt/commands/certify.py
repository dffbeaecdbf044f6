"""``pm3opt certify``: global-optimality check of a solution (formulations/certificate.py)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io import parse_integer, parse_number, read_table, read_text, write_json
from ..problem import Problem
from ..so3 import matrix_from_quaternion
from ..solvers import run as run_solver
from ..solvers import solver_names
from ._common import add_model_option, add_weight_options, final_problem_from_args, model_weights

HELP = "global-optimality check of a solution: certificate, verdict, SDP bound"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "certify",
        help=HELP,
        description=(
            HELP + ". Takes the rotations of a reconstruction (poses.csv in the folder written by "
            "`pm3opt reconstruct`, with the same weights) or reruns one with --solver, eliminates Y and T "
            "(F = r^T Q r), forms the certificate matrix S = Q - Lambda from the first-order multipliers "
            "and prints its smallest eigenvalue and the verdict. --sdp-frames N also solves the Shor "
            "relaxation on the first N frames (the whole problem when N is its length)."
        ),
    )
    p.add_argument("--geometry", type=Path, required=True, metavar="G", help="geometry.toml")
    p.add_argument("--reference", type=Path, required=True, metavar="R", help="reference.csv")
    p.add_argument("--detections", type=Path, required=True, metavar="D", help="detections.csv")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--reconstruction", type=Path, metavar="DIR", help="folder with poses.csv to certify")
    source.add_argument(
        "--solver", choices=solver_names(), default="alternation",
        help="rerun this solver when no --reconstruction is given (default alternation)",
    )  # fmt: skip
    p.add_argument(
        "--max-iterations", type=int, default=None, metavar="K",
        help="iteration cap of the rerun solver (default: the solver's own, 20000 for the alternation)",
    )  # fmt: skip
    p.add_argument(
        "--polish", action="store_true",
        help="first refine the rotations by Riemannian Newton on r^T Q r (for a solve stopped early)",
    )  # fmt: skip
    p.add_argument(
        "--relative-gap", type=float, default=1e-6, metavar="DELTA",
        help="certified means proven within this relative gap of the global minimum (default 1e-6)",
    )  # fmt: skip
    p.add_argument(
        "--sdp-frames", type=int, default=0, metavar="N",
        help="also compute the SDP bound on the first N frames (about N <= 10 here; default 0: none)",
    )  # fmt: skip
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the figures as JSON")
    add_weight_options(p)
    add_model_option(p)
    p.set_defaults(func=run)


#: Largest difference of a frame's time between poses.csv and the detections (s).
TIME_TOLERANCE_S = 1e-6


def read_pose_rotations(path: Path, problem: Problem) -> np.ndarray:
    """Rotations of ``poses.csv`` (its quaternions), shape (N, 3, 3); the file must hold exactly
    the problem's frames, at the problem's times."""
    table = read_table(path, ("frame", "time_s", "qw", "qx", "qy", "qz"))
    poses: dict[int, tuple[int, float, list[float]]] = {}
    for line, row in table.rows:
        frame = parse_integer(table.path, line, row, "frame")
        if frame in poses:
            raise InputError(f"{table.path}: row {line}: duplicate frame {frame}")
        q = [parse_number(table.path, line, row, c) for c in ("qw", "qx", "qy", "qz")]
        poses[frame] = (line, parse_number(table.path, line, row, "time_s"), q)
    frames = set(int(f) for f in problem.frame)
    absent = sorted(frames - set(poses))
    extra = sorted(set(poses) - frames)
    if absent or extra:
        what = f"no pose for frame {absent[0]}" if absent else f"frame {extra[0]} is not in the detections"
        raise InputError(
            f"{table.path}: {what} ({len(poses)} poses, {problem.n_frames} frames): "
            "not a reconstruction of this problem"
        )
    for k, f in enumerate(problem.frame.tolist()):
        line, time_s, _ = poses[f]
        if abs(time_s - problem.time_s[k]) > TIME_TOLERANCE_S:
            raise InputError(
                f"{table.path}: row {line}: frame {f} at time_s {time_s:g}, the detections' at {problem.time_s[k]:g}"
            )
    quaternions = np.array([poses[f][2] for f in problem.frame.tolist()])
    if np.any(np.linalg.norm(quaternions, axis=1) == 0):
        raise InputError(f"{table.path}: quaternions must be non-zero")
    return matrix_from_quaternion(quaternions)


def _recorded_objective(folder: Path, problem: Problem, data_points: int) -> float | None:
    """The objective in the reconstruction's summary.json, after checking its weights, frames and points match.

    ``data_points`` is the number of reference points of the data (the final problem of the
    statistical model has more: its virtual points, never detected).
    """
    summary = folder / "summary.json"
    if not summary.is_file():
        return None
    try:
        data = json.loads(read_text(summary, "summary.json of pm3opt reconstruct"))
        value = data.get("objective")
    except (json.JSONDecodeError, AttributeError):
        raise InputError(f"{summary}: not a JSON object") from None
    for key in ("temporal_weight", "rigid_weight"):
        used = data.get(key)
        if used is not None and not np.isclose(float(used), getattr(problem, key), rtol=1e-12, atol=0.0):
            raise InputError(
                f"{summary}: the reconstruction used temporal_weight={data.get('temporal_weight')}, "
                f"rigid_weight={data.get('rigid_weight')}; certify it with the same weights "
                f"(--temporal-weight, --rigid-weight), not {problem.temporal_weight:g}, {problem.rigid_weight:g}"
            )
    for key, mine in (("frames", problem.n_frames), ("points", data_points), ("detections", problem.mask.sum())):
        if data.get(key) is not None and int(data[key]) != int(mine):
            raise InputError(f"{summary}: the reconstruction has {key} = {data[key]}, the problem {int(mine)}")
    return None if value is None else float(value)


def check_recorded_objective(folder: Path, recorded: float | None, objective: float) -> None:
    """The minimum over Y, T at the recorded rotations can only be at or below the recorded F."""
    if recorded is not None and objective > recorded * (1.0 + 1e-6) + 1e-9:
        raise InputError(
            f"{folder / 'summary.json'}: recorded objective {recorded:.9g} is below the minimum {objective:.9g} "
            "over Y and T at its rotations: the reconstruction is not of this problem"
        )


def _candidate(args: argparse.Namespace, problem: Problem, data_points: int) -> tuple[np.ndarray, float | None, str]:
    """Rotations to certify, the objective recorded with them, and where they come from."""
    if args.reconstruction is not None:
        if not (args.reconstruction / "poses.csv").is_file():
            raise InputError(
                f"{args.reconstruction / 'poses.csv'}: not found (expected poses.csv written by pm3opt reconstruct)"
            )
        rotations = read_pose_rotations(args.reconstruction / "poses.csv", problem)
        return rotations, _recorded_objective(args.reconstruction, problem, data_points), str(args.reconstruction)
    result = run_solver(args.solver, problem, tol=args.tol, max_iterations=args.max_iterations)
    origin = f"{args.solver} ({result.status}, {result.iterations} iterations, {result.seconds:.3f} s)"
    return result.rotations, float(result.objective), origin


def _certificate_lines(cert: Any, origin: str, polished: bool, recorded: float | None) -> list[str]:
    lines = [
        f"candidate            {origin}{' (polished)' if polished else ''}",
        f"objective            {cert.objective:.9g}  (min over Y, T at the candidate's rotations)",
    ]
    if recorded is not None:
        lines.append(f"recorded objective   {recorded:.9g}")
    lines.append(f"lambda_min(Q - L)    {cert.min_eigenvalue:.3e}  (rounding floor {cert.eigenvalue_floor:.1e})")
    if cert.redundant_iterations:
        lines.append(
            f"with redundant       {cert.redundant_min_eigenvalue:.3e}  (multipliers of rows, cross products; "
            f"{cert.redundant_iterations} L-BFGS iterations)"
        )
    lines += [
        f"suboptimality bound  {cert.suboptimality_bound:.3e}  (lower bound {cert.lower_bound:.9g}, {cert.method})",
        f"gradient norm        {cert.gradient_norm:.3e}",
    ]
    if cert.improvement > 0:
        lines.append(
            f"Newton improvement   {cert.improvement:.3e}  (two steps lower F by this much"
            f"{': not stationary, try --polish' if not cert.redundant_iterations else ''})"
        )
    lines.append(f"verdict              {cert.verdict} (relative gap {cert.relative_gap:g})")
    return lines


def _sdp_lines(check: Any) -> list[str]:
    bound, value = check.bound, check.candidate_objective
    cut = f"; candidate cut to {check.frames} frames and polished" if check.cut else ""
    return [
        f"SDP bound (N={check.frames:<3d})   {bound.bound:.9g}  ({bound.status}, rank {bound.rank}, "
        f"{bound.seconds:.2f} s)",
        f"SDP gap              {check.gap:.3e}  (relative {check.gap / abs(value) if value else check.gap:.2e}{cut})",
    ]


def run(args: argparse.Namespace) -> int:
    from formulations.certificate import certify_rotations, sdp_check

    start = time.perf_counter()
    data = Problem.from_files(args.geometry, args.reference, args.detections, **model_weights(args))
    problem, _ = final_problem_from_args(data, args)
    if args.sdp_frames < 0 or args.sdp_frames > problem.n_frames:
        raise InputError(f"--sdp-frames must be between 0 and {problem.n_frames}, got {args.sdp_frames}")
    if args.json is not None and args.json.is_dir():
        raise InputError(f"{args.json}: is a folder, expected the JSON file to write")
    rotations, recorded, origin = _candidate(args, problem, data.n_points)
    cert, reduced, rotations, build_seconds = certify_rotations(
        problem, rotations, polish_first=args.polish, relative_gap=args.relative_gap
    )
    if args.reconstruction is not None and not args.polish:
        check_recorded_objective(args.reconstruction, recorded, cert.objective)
    out: dict[str, Any] = {
        "candidate": origin, "polished": bool(args.polish), "frames": problem.n_frames,
        "recorded_objective": recorded, **cert.summary(), "build_seconds": build_seconds,
    }  # fmt: skip
    lines = _certificate_lines(cert, origin, args.polish, recorded)
    lines.append(f"certificate seconds  {cert.seconds:.3f}  (building Q {build_seconds:.3f})")
    if args.sdp_frames:
        check = sdp_check(problem, reduced, rotations, args.sdp_frames)
        out.update(check.summary())
        lines += _sdp_lines(check)
    seconds = time.perf_counter() - start
    out["total_seconds"] = seconds
    lines.append(f"total seconds        {seconds:.3f}")
    print("\n".join(lines))
    if args.json:
        write_json(args.json, out)
    sys.stdout.flush()
    return 0
