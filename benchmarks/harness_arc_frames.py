"""Per-frame rotation errors of the statistical model on the accuracy harness's two image arcs.

A diagnosis, not an acceptance figure: which frames carry an arc's rotation RMS error. For
each arc (identified by the first pass, or with ``--second-pass`` as ``pm3opt detect
--second-pass`` does; images cached under ``--work`` as the harness caches them) it prints
the RMS, median and largest per-frame 3D rotation errors, the RMS without the worst
``--drop`` frames, the true rotation's RMS, the per-axis RMS and mean errors, and the
number of rays the robust loss down-weighted.

Usage (from the repository root)::

    python benchmarks/harness_arc_frames.py [--second-pass] [--drop 3] [--work DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from pm3opt.so3 import angles_deg_from_matrix
from pm3opt.statistical import fit_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy_harness import image_cases

#: Where rendered images are cached by default (the system's temporary folder).
SCRATCH = Path(tempfile.gettempdir())


def frame_angles_deg(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """3D angle of ``R_est R_true^T`` per frame, deg."""
    rel = np.einsum("kij,klj->kil", estimate, truth)
    return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--second-pass", action="store_true", help="identify as `pm3opt detect --second-pass`")
    parser.add_argument("--drop", type=int, default=3, help="worst frames left out of the second RMS (default 3)")
    parser.add_argument("--work", type=Path, default=SCRATCH / "pm3opt-harness", help="cache of rendered images")
    args = parser.parse_args()
    if args.drop < 0:
        parser.error(f"--drop must be >= 0, got {args.drop}")
    for case in image_cases(args.work, args.second_pass):
        fit = fit_model(case.problem, "statistical")
        ang = frame_angles_deg(fit.result.rotations, case.truth_rotations)
        true = frame_angles_deg(case.truth_rotations, np.broadcast_to(np.eye(3), case.truth_rotations.shape))
        worst = np.sort(ang)
        if args.drop >= worst.size:
            parser.error(f"--drop must be below the arc's {worst.size} frames, got {args.drop}")
        axes = angles_deg_from_matrix(fit.result.rotations) - angles_deg_from_matrix(case.truth_rotations)
        print(case.name)
        largest = ", ".join(f"{v:.1f}" for v in worst[::-1][:5])
        print(f"  rotation error RMS {np.sqrt(np.mean(ang**2)):.2f} deg, median {np.median(ang):.2f}, "
              f"largest {largest}; true rotation RMS {np.sqrt(np.mean(true**2)):.2f}")  # fmt: skip
        rms_axes, mean_axes = np.round(np.sqrt(np.mean(axes**2, axis=0)), 2), np.round(axes.mean(0), 2)
        kept_rms = np.sqrt(np.mean(worst[: worst.size - args.drop] ** 2))
        print(f"  RMS without the worst {args.drop} frames: {kept_rms:.2f} deg; "
              f"per axis (lr, ap, si) RMS {rms_axes}, mean {mean_axes}; "
              f"rays down-weighted {fit.result.info.get('downweighted')}")  # fmt: skip


if __name__ == "__main__":
    main()
