"""``pm3opt bound``: the per-frame Cramér–Rao bound of the pose for a contract case."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from rich.console import Console

from ..errors import InputError
from ..geometry import Geometry, kv_source_angle_deg
from ..io import ResultFolder, read_reference, read_trajectory, write_csv, write_json

HELP = "per-frame Cramér–Rao bound of the 6 pose parameters at a given 2D noise (and the posterior bound)"

#: Columns of bound.csv after frame, time_s, gantry_deg, kv_source_deg.
BOUND_COLUMNS = (
    "rot_lr_sd_deg", "rot_ap_sd_deg", "rot_si_sd_deg", "t_lr_sd_mm", "t_ap_sd_mm", "t_si_sd_mm",
    "rotation_3d_sd_deg", "along_beam_sd_mm",
)  # fmt: skip


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "bound",
        help=HELP,
        description=(
            HELP + ". What one projection can tell: the Fisher information of the pose (3 small rotations "
            "about lr/ap/si, 3 translations) from the 2n projected endpoint coordinates with independent "
            "Gaussian noise of --noise-px pixels per coordinate, inverted per frame. The poses come from "
            "--truth (truth.csv, fitted to the reference) or from a reconstruction of --detections with "
            "--model. With --posterior, the statistical model's pose Gaussian is added as prior "
            "information (the posterior bound). Writes bound.csv, bound.json and bound.png (bound against "
            "the kV source angle) into --out; prints the median and RMS over frames."
        ),
    )
    p.add_argument("--geometry", type=Path, required=True, metavar="G", help="geometry.toml")
    p.add_argument("--reference", type=Path, required=True, metavar="R", help="reference.csv")
    p.add_argument("--truth", type=Path, metavar="T", help="truth.csv (the poses at which to evaluate the bound)")
    p.add_argument("--detections", type=Path, metavar="D", help="detections.csv (poses reconstructed by --model)")
    p.add_argument(
        "--model", default="statistical", metavar="NAME",
        help="model that reconstructs the poses from --detections (default statistical)",
    )  # fmt: skip
    p.add_argument("--noise-px", type=float, default=0.3, metavar="S", help="2D noise sd per coordinate, px (0.3)")
    p.add_argument(
        "--posterior", action="store_true", help="also the posterior bound with the statistical model's prior"
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def _poses(args: argparse.Namespace, geometry: Geometry, reference: np.ndarray) -> tuple:
    """(frame, time, gantry, kv, rotations, translations, mask, problem or None)."""
    from ..problem import Problem
    from ..rigid import horn_absolute_orientation

    if (args.truth is None) == (args.detections is None):
        raise InputError("give either --truth or --detections")
    if args.truth is not None:
        truth = read_trajectory(args.truth)
        if truth.points_mm.shape[1] != reference.shape[0] or not np.isfinite(truth.points_mm).all():
            raise InputError(f"{args.truth}: needs all {reference.shape[0]} points of the reference in every frame")
        rotations, translations = horn_absolute_orientation(reference, truth.points_mm)
        kv = kv_source_angle_deg(truth.gantry_deg, geometry.kv_offset_deg, None)
        mask = np.ones(truth.points_mm.shape[:2], bool)
        return truth.frame, truth.time_s, truth.gantry_deg, kv, rotations, translations, mask, None
    from ..statistical import fit_model

    problem = Problem.from_files(args.geometry, args.reference, args.detections)
    fit = fit_model(problem, args.model)
    r = fit.result
    return problem.frame, problem.time_s, problem.gantry_deg, problem.kv_source_deg, r.rotations, \
        r.translations_mm, problem.mask, problem  # fmt: skip


def _prior_information(args: argparse.Namespace, problem: object, reference: np.ndarray, rotations: np.ndarray):
    """Pose information of the statistical model's pose Gaussian (on the centroid), (N, 6, 6)."""
    from ..bound import point_prior_information
    from ..problem import Problem
    from ..statistical import estimate_pose_gaussian

    if problem is None:
        problem = Problem.from_files(args.geometry, args.reference, args.detections) if args.detections else None
    if problem is None:
        raise InputError("--posterior needs --detections (the prior is learnt from them)")
    assert isinstance(problem, Problem)
    gaussian = estimate_pose_gaussian(problem, rotations, rotation_dof=True)
    precision = gaussian.noise_mm**2 * np.linalg.inv(gaussian.covariance_mm2)
    centre = reference.mean(axis=0, keepdims=True)
    return point_prior_information(centre, rotations, precision[None], gaussian.noise_mm)


#: The largest 2D noise accepted (px): far beyond any imager, and below what overflows.
MAX_NOISE_PX = 100.0
#: The smallest (px): below it the Fisher information overflows.
MIN_NOISE_PX = 1e-6

#: What bound writes into its folder (one result set: old complete or new complete).
BOUND_FILES = ("bound.csv", "bound.json", "bound.png")


def run(args: argparse.Namespace) -> int:
    from ..bound import pose_bound

    if not (np.isfinite(args.noise_px) and MIN_NOISE_PX <= args.noise_px <= MAX_NOISE_PX):
        raise InputError(f"--noise-px must be in [{MIN_NOISE_PX:g}, {MAX_NOISE_PX:g}] px, got {args.noise_px:g}")
    folder = ResultFolder(args.out, BOUND_FILES)
    geometry = Geometry.from_toml(args.geometry)
    reference = read_reference(args.reference).points_mm
    frame, time_s, gantry, kv, rotations, translations, mask, problem = _poses(args, geometry, reference)
    crb = pose_bound(geometry, reference, rotations, translations, kv, args.noise_px, mask=mask)
    bounds = {"crb": crb}
    if args.posterior:
        prior = _prior_information(args, problem, reference, rotations)
        bounds["posterior"] = pose_bound(
            geometry, reference, rotations, translations, kv, args.noise_px, mask=mask, prior_information=prior
        )
    columns = ["frame", "time_s", "gantry_deg", "kv_source_deg"]
    for name in bounds:
        columns += [c if name == "crb" else f"posterior_{c}" for c in BOUND_COLUMNS]
    rows = []
    for k in range(len(frame)):
        row = [int(frame[k]), time_s[k], gantry[k], kv[k]]
        for b in bounds.values():
            row += [*b.sd[k], b.rotation_3d_deg[k], b.along_beam_mm[k]]
        rows.append(row)
    summary = {name: b.summary() for name, b in bounds.items()}
    from ..figures import plot_bound

    with folder.writing() as tmp:
        write_csv(tmp / "bound.csv", columns, rows)
        write_json(tmp / "bound.json", {"noise_px": args.noise_px, **summary})
        plot_bound(tmp / "bound.png", kv, dict(bounds), title=f"bound at {args.noise_px:g} px")
    for name, s in summary.items():
        Console().print(
            f"{name}: rotation (3D) median {s['rotation_3d_deg_median']:.3f} deg, RMS {s['rotation_3d_deg_rms']:.3f} "
            f"deg; along the beam median {s['along_beam_mm_median']:.2f} mm; si {s['sd_t_si_mm_median']:.3f} mm "
            f"({s['frames']} frames, {args.noise_px:g} px) "
        )
    out = args.out
    Console(stderr=True).print(f"-> {out / 'bound.csv'}, {out / 'bound.json'}, {out / 'bound.png'}")
    return 0
