"""The robust statistical model end to end on the tuning image arcs, through the detector's second pass (issue 15).

The tracking-aided second pass of ``pm3opt detect`` predicts each frame from the statistical
model (``pm3opt.detect.tracking``), so a change of the model changes the identification too.
For every rendered tuning arc (``image_arc_study.py --tuning``: 0.5 s at seeds 300, 301, ...;
3 s at 400, 401, ...) it identifies the arc twice, the second pass predicting with the
default model and with :data:`pm3opt.statistical.ROBUST_SETTINGS`, and fits each
identification with the model that predicted it. Printed per arc: the identification's RMS
error (px) of each pass and way; per family: the mean rotation RMS error (deg) and 3D RMS (mm).

Usage (from the repository root; two identifications per arc, about 25 s each)::

    nice -n 10 python benchmarks/robust_second_pass.py [--arcs 10] [--work DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from functools import partial
from pathlib import Path
from unittest import mock

import numpy as np

import pm3opt.statistical as statistical
from pm3opt.statistical import ROBUST_SETTINGS, StatisticalSettings, fit_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy_harness import Case, rms_3d_mm, rotation_rms_deg
from image_arc_study import SPACINGS, arc_cases, seeded_motion

#: Where rendered images are cached by default (the system's temporary folder).
SCRATCH = Path(tempfile.gettempdir())


def identify(folder: Path, seed: int, n_frames: int, interval: float, settings: StatisticalSettings) -> dict:
    """Per pass the case and identification errors, the second pass predicting with ``settings``."""
    robust = partial(statistical.fit_statistical, settings=settings)
    with mock.patch.object(statistical, "fit_statistical", robust):
        return arc_cases(folder, seeded_motion(seed, n_frames, interval), f"{interval:g} s seed {seed}")


def scores(case: Case, settings: StatisticalSettings) -> tuple[float, float]:
    """Rotation RMS error (deg) and 3D RMS (mm) of the model with ``settings`` on a case."""
    fit = fit_model(case.problem, "statistical", settings=settings)
    return rotation_rms_deg(fit.result.rotations, case.truth_rotations), rms_3d_mm(
        fit.result.points_mm, case.truth_points_mm, False
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arcs", type=int, default=10, help="tuning arcs per spacing (default 10)")
    parser.add_argument("--work", type=Path, default=SCRATCH / "pm3opt-image-arcs", help="cache of rendered images")
    args = parser.parse_args(argv)
    if not 1 <= args.arcs <= 100:
        parser.error("--arcs must lie in 1-100 (tuning seeds 300-399 and 400-499)")
    ways = {"default": StatisticalSettings(), "robust": ROBUST_SETTINGS}
    table: dict[str, dict[str, list[tuple[float, float]]]] = {}
    print(f"{'arc':<16}{'pass':<8}" + "".join(f"{w + ' px':>12}" for w in ways))
    for n_frames, interval, offset in SPACINGS:
        for seed in range(300 + offset, 300 + offset + args.arcs):
            folder = args.work / f"arc-{interval:g}s-seed{seed}"
            found = {w: identify(folder, seed, n_frames, interval, s) for w, s in ways.items()}
            for label in ("first", "second"):
                print(
                    f"{interval:g} s {seed:<10}{label:<8}"
                    + "".join(f"{found[w][label][1]['rms_px']:12.2f}" for w in ways)
                )
                for w, s in ways.items():
                    family = table.setdefault(f"images {interval:g} s, {label}", {})
                    family.setdefault(w, []).append(scores(found[w][label][0], s))
    print("\nPer family, each way's model on its own identification: mean rotation RMS error (deg) / 3D RMS (mm)")
    for family, rows in table.items():
        cells = "   ".join(
            f"{w} {np.mean([r for r, _ in v]):.3f} / {np.mean([d for _, d in v]):.3f}" for w, v in rows.items()
        )
        print(f"  {family:<24}{cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
