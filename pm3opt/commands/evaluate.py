"""``pm3opt evaluate``: error metrics of a trajectory against the truth, as JSON."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import read_reference, read_trajectory, write_json
from ..metrics import rotation_errors, trajectory_errors
from ..so3 import horn_absolute_orientation

HELP = "error metrics (RMS per axis and 3D, exceedance, rotation errors) as JSON"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "evaluate",
        help=HELP,
        description=(
            HELP + ". Frames and points are matched by their ids. With --reference, the rotation of "
            "each frame is fitted (Horn) to both trajectories and the angle errors are reported too."
        ),
    )
    p.add_argument("--truth", type=Path, required=True, metavar="T", help="truth.csv")
    p.add_argument("--trajectory", type=Path, required=True, metavar="Y", help="trajectory.csv")
    p.add_argument("--reference", type=Path, metavar="R", help="reference.csv, to report rotation errors")
    p.add_argument("--out", type=Path, metavar="FILE", help="also write the JSON to this file")
    p.set_defaults(func=run)


def evaluate_files(truth: Path, trajectory: Path, reference: Path | None = None) -> dict[str, object]:
    """The metrics of ``trajectory`` against ``truth`` (see :mod:`pm3opt.metrics`)."""
    tru = read_trajectory(truth)
    est = read_trajectory(trajectory)
    common = np.intersect1d(tru.frame, est.frame)
    if common.size == 0:
        raise InputError(f"{trajectory}: no frame in common with {truth}")
    n = min(tru.points_mm.shape[1], est.points_mm.shape[1])
    t_idx = np.searchsorted(tru.frame, common)
    e_idx = np.searchsorted(est.frame, common)
    t_pts, e_pts = tru.points_mm[t_idx, :n], est.points_mm[e_idx, :n]
    result: dict[str, object] = {"frames": int(common.size), **trajectory_errors(e_pts, t_pts)}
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
    result = evaluate_files(args.truth, args.trajectory, args.reference)
    if args.out:
        write_json(args.out, result)
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0
