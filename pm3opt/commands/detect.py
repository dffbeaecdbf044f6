"""``pm3opt detect``: 2D marker endpoint identification in a folder of kV projections."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console

from ..errors import InputError
from ..geometry import Geometry
from ..io import read_reference

if TYPE_CHECKING:
    from ..detect.tracking import ReidentifySettings

HELP = "2D marker endpoint identification: detections.csv from a folder of kV projections"


def _frame_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected frame numbers separated by commas, got {text!r}") from None


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "detect",
        help=HELP,
        description=(
            HELP + ". IMAGES is a folder of DICOM RT Image files or of 16-bit TIFF/PNG images with "
            "frames.csv (docs: Coordinates, Files). The reference must hold two linear markers: points 0, 1 = "
            "marker A, 2, 3 = marker B. Writes the contract's detections.csv with a confidence column; "
            "a marker not found is left out. Exit status 1 when some frames could not be read "
            "(the others are written), 2 when nothing could."
        ),
    )
    p.add_argument("--geometry", type=Path, required=True, metavar="G", help="geometry.toml")
    p.add_argument("--reference", type=Path, required=True, metavar="R", help="reference.csv (4 points)")
    p.add_argument("--images", type=Path, required=True, metavar="DIR", help="folder of projections")
    p.add_argument("--out", type=Path, required=True, metavar="D.csv", help="detections.csv to write")
    p.add_argument("--figures", type=Path, metavar="DIR", help="write the Fig. 3 panels of chosen frames here")
    p.add_argument(
        "--figure-frames", type=_frame_list, default=None, metavar="LIST",
        help="frames to draw with --figures, e.g. 0,10,20 (default: the first frame)",
    )  # fmt: skip
    p.add_argument(
        "--motion-range-mm", type=float, default=30.0, metavar="MM",
        help="expected motion range Delta of the ROI radius (default 30, the paper's)",
    )  # fmt: skip
    p.add_argument(
        "--no-refine", action="store_true", help="keep the paper's pixel endpoints (no sub-pixel refinement)"
    )
    p.add_argument(
        "--second-pass", action="store_true",
        help="tracking-aided second pass: reconstruct the first pass, predict every frame's endpoints and "
        "identify each frame again around them (writes col_sd_px,row_sd_px and a calibrated confidence); "
        "without it every frame is read on its own",
    )  # fmt: skip
    p.add_argument(
        "--prediction", choices=("statistical", "statistical-loo", "paper"), default="statistical",
        help="with --second-pass, how each frame's endpoints are predicted from the first pass: "
        "'statistical' (default) fits the statistical model (weights estimated from the arc, a robust loss "
        "that down-weights gross detections, per-frame pose sd), predicts three rounds (each next from the "
        "second pass's own ends of confidence >= 0.3), sizes each frame's search windows by the "
        "predicted sd (3 sd, gate 1.5-5 px, searches up to 10 px across and 8 px along), places the two "
        "markers together as one template of their predicted layout and fits their ends to the raw image "
        "under a Gaussian prior on that layout (lengths, directions, offset); "
        "'statistical-loo' the same model, each frame "
        "predicted without its own detections (measured worse on the tuning scenes: the breathing between "
        "frames is not predictable to a pixel); 'paper' the fourth round's second pass (the paper's "
        "objective with temporal weight 0.01, fixed windows, one round, its confidence coefficients)",
    )  # fmt: skip
    p.add_argument(
        "--no-leave-out-check", action="store_true",
        help="with --second-pass (statistical prediction), skip the leave-out check of the final ends: by default "
        "each end is compared with the final reconstruction fitted without it (its cavity) and flagged "
        "beyond 4 sd, and a frame that the reconstruction refitted without it contradicts (an end beyond 3 sd) "
        "is identified once more around that prediction, the new ends kept where they agree with it and the "
        "image better; without the check the output is the sixth round's",
    )  # fmt: skip
    p.set_defaults(func=run)


def _second_settings(prediction: str, leave_out: bool = True) -> ReidentifySettings:
    """The second pass's settings for ``--prediction`` (and ``--no-leave-out-check``)."""
    from ..detect.tracking import ReidentifySettings, fourth_round_settings

    if prediction == "paper":
        return fourth_round_settings()
    return ReidentifySettings(prediction=prediction, leave_out=leave_out)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..detect import DetectorSettings, detect_images, write_detections
    from ..detect.confidence import FLAG_THRESHOLD

    console = Console(stderr=True)
    if not (math.isfinite(args.motion_range_mm) and args.motion_range_mm > 0):
        raise InputError(f"--motion-range-mm must be a positive number, got {args.motion_range_mm!r}")
    geometry = Geometry.from_toml(args.geometry)
    reference = read_reference(args.reference)
    if reference.points_mm.shape[0] != 4:
        raise InputError(
            f"{args.reference}: identification needs two linear markers (4 points: 0, 1 = marker A, "
            f"2, 3 = marker B), got {reference.points_mm.shape[0]} points"
        )
    if args.out.exists() and args.out.is_dir():
        raise InputError(f"{args.out}: is a folder, expected the detections.csv file to write")
    settings = DetectorSettings(motion_range_mm=args.motion_range_mm, refine=not args.no_refine)
    second_settings = _second_settings(args.prediction, not args.no_leave_out_check)
    with console.status("identifying marker endpoints"):
        run_ = detect_images(
            args.images, geometry, reference.points_mm, settings,
            figures_dir=args.figures, figure_frames=args.figure_frames, second_pass=args.second_pass,
            second_settings=second_settings,
        )  # fmt: skip
    if not run_.detections:
        first = f"; first: {run_.failures[0][1]}" if run_.failures else ""
        raise InputError(f"{args.images}: no frame could be read ({len(run_.failures)} failed{first})")
    for _, message in run_.failures:
        print(f"pm3opt detect: error: {message}", file=sys.stderr)
    rows = write_detections(args.out, run_)
    n = len(run_.detections)
    markers = sum(int(d.found.sum()) for d in run_.detections)
    none = sum(1 for d in run_.detections if not d.found.any())
    ms = 1000.0 * sum(d.seconds for d in run_.detections) / n
    console.print(
        f"{n} frames: {markers} of {2 * n} markers found ({rows} endpoints), {none} frame(s) with no marker, "
        f"{ms:.1f} ms per frame -> {args.out}"
    )
    if args.second_pass and run_.first_pass is None:
        console.print("second pass not run: it needs at least 3 frames and 6 endpoints found by the first pass")
    elif args.second_pass:
        flagged = sum(int(np.sum(d.confidence < FLAG_THRESHOLD)) for d in run_.detections)
        console.print(f"second pass: {flagged} endpoint(s) flagged (confidence below {FLAG_THRESHOLD:g})")
    if run_.failures:
        failed = ", ".join(Path(f).name for f, _ in run_.failures)
        console.print(f"{len(run_.failures)} frame(s) failed: {failed}")
        return 1
    return 0
