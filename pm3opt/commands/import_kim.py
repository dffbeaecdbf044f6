"""``pm3opt import-kim``: KIM ``MarkerLocationsGA`` logs and ``co-ords.txt`` to contract files."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from ..kim import MAX_SHAPE_MISMATCH_MM, import_kim

HELP = "convert KIM MarkerLocationsGA logs and co-ords.txt into contract files"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "import-kim",
        help=HELP,
        description=(
            HELP + ": geometry.toml, reference.csv, detections.csv (with KIM's correlation, frame "
            "number and segment), kim_trajectory.csv (KIM's own 3D estimate) and kim_import.json. "
            "Give one --log per couch-shift segment, in segment order."
        ),
    )
    p.add_argument(
        "--log", type=Path, action="append", required=True, metavar="FILE",
        help="a MarkerLocationsGA_CouchShift_<j>.txt log (repeat for several segments)",
    )  # fmt: skip
    p.add_argument("--coords", type=Path, required=True, metavar="FILE", help="co-ords.txt (planned markers, cm)")
    p.add_argument(
        "--geometry", type=Path, metavar="G",
        help="geometry.toml of the machine (default: the fitted Varian KIM geometry shipped with pm3opt)",
    )  # fmt: skip
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--force", action="store_true",
        help=f"import a marker plan whose layout differs from KIM's by more than {MAX_SHAPE_MISMATCH_MM:g} mm",
    )  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = args.out
    result = import_kim(args.log, args.coords, out, geometry=args.geometry, force=args.force)
    s = result.summary
    Console(stderr=True).print(
        f"{s['frames']} frames, {s['markers']} markers, {s['detections']} detections from {len(s['logs'])} log(s); "
        f"marker order {s['marker_order']}, shape mismatch {s['shape_mismatch_mm']:.3f} mm -> {out}"
    )
    return 0
