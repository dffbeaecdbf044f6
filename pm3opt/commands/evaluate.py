"""``pm3opt evaluate``: error metrics of a trajectory against the truth, as JSON."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import Trajectory, read_reference, read_trajectory, write_json
from ..metrics import rotation_errors, trajectory_errors
from ..so3 import horn_absolute_orientation

HELP = "error metrics (RMS per axis and 3D, exceedance, rotation errors) as JSON"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "evaluate",
        help=HELP,
        description=(
            HELP + ". Truth and trajectory must hold the same frames (numbers and times) and points, "
            "else it refuses (no silent scoring of the intersection). With --reference, the rotation of "
            "each frame is fitted (Horn) to both trajectories and the angle errors are reported too."
        ),
    )
    p.add_argument("--truth", type=Path, required=True, metavar="T", help="truth.csv")
    p.add_argument("--trajectory", type=Path, required=True, metavar="Y", help="trajectory.csv")
    p.add_argument("--reference", type=Path, metavar="R", help="reference.csv, to report rotation errors")
    p.add_argument("--out", type=Path, metavar="FILE", help="also write the JSON to this file")
    p.set_defaults(func=run)


#: Largest difference of a frame's time between truth and trajectory (s) that still counts as the same frame.
TIME_TOLERANCE_S = 1e-6


def check_same_frames(truth: Path, tru: Trajectory, trajectory: Path, est: Trajectory) -> None:
    """Truth and trajectory must hold the same frames (numbers and times) and points."""
    only_truth = np.setdiff1d(tru.frame, est.frame)
    only_est = np.setdiff1d(est.frame, tru.frame)
    if only_truth.size or only_est.size:
        which, path, frames = ("truth", truth, only_truth) if only_truth.size else ("trajectory", trajectory, only_est)
        raise InputError(
            f"{path}: frame {int(frames[0])} is only in the {which} ({frames.size} frame(s) not in both; "
            f"truth has {tru.frame.size}, trajectory {est.frame.size}): evaluate scores the same frames only"
        )
    dt = np.abs(tru.time_s - est.time_s)
    if np.any(dt > TIME_TOLERANCE_S):
        k = int(np.argmax(dt))
        raise InputError(
            f"{trajectory}: frame {int(est.frame[k])} is at time_s {est.time_s[k]:g}, the truth's at "
            f"{tru.time_s[k]:g}: not the same arc"
        )
    if tru.points_mm.shape[1] != est.points_mm.shape[1]:
        raise InputError(
            f"{trajectory}: has {est.points_mm.shape[1]} points, the truth {truth} has {tru.points_mm.shape[1]}"
        )
    holes = np.isnan(tru.points_mm[..., 0]) != np.isnan(est.points_mm[..., 0])
    if holes.any():
        k, i = (int(v) for v in np.argwhere(holes)[0])
        raise InputError(f"{trajectory}: frame {int(est.frame[k])}, point {i} is in one file but not the other")


def evaluate_files(truth: Path, trajectory: Path, reference: Path | None = None) -> dict[str, object]:
    """The metrics of ``trajectory`` against ``truth`` (see :mod:`pm3opt.metrics`); both must
    hold the same frames (numbers and times) and points."""
    tru = read_trajectory(truth)
    est = read_trajectory(trajectory)
    check_same_frames(truth, tru, trajectory, est)
    t_pts, e_pts = tru.points_mm, est.points_mm
    n = t_pts.shape[1]
    result: dict[str, object] = {"frames": int(tru.frame.size), **trajectory_errors(e_pts, t_pts)}
    if reference is not None:
        ref = read_reference(reference)
        if ref.points_mm.shape[0] != n:
            raise InputError(f"{reference}: has {ref.points_mm.shape[0]} points, the trajectories {n}")
        if not (np.isfinite(t_pts).all() and np.isfinite(e_pts).all()):
            raise InputError(f"{trajectory}: rotation errors need every point in every frame")
        r_true, _ = horn_absolute_orientation(ref.points_mm, t_pts)
        r_est, _ = horn_absolute_orientation(ref.points_mm, e_pts)
        result.update(rotation_errors(r_est, r_true))
    return result


def run(args: argparse.Namespace) -> int:
    if args.out is not None and args.out.is_dir():
        raise InputError(f"{args.out}: is a folder, expected the JSON file to write")
    result = evaluate_files(args.truth, args.trajectory, args.reference)
    if args.out:
        write_json(args.out, result)
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0
