"""``pm3opt simulate``: a synthetic arc of one of the paper's scenarios."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rich.console import Console

from ..io import ResultFolder
from ..simulate import SCENARIOS, simulate

#: The files of a simulated arc (with --images also the folder images/).
SIMULATION_FILES = ("geometry.toml", "reference.csv", "detections.csv", "truth.csv", "simulation.json")

HELP = "synthetic arc of a paper scenario: geometry, reference, detections and truth"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    names = ", ".join(f"{k} ({v.description})" for k, v in SCENARIOS.items())
    p = sub.add_parser("simulate", help=HELP, description=f"{HELP}. Scenarios: {names}.")
    p.add_argument("--scenario", required=True, metavar="NAME", help=f"one of {', '.join(SCENARIOS)}")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--noise-mm", type=float, default=0.0, metavar="SIGMA", help="2D Gaussian noise, mm on the detector")
    p.add_argument("--seed", type=int, default=0, help="seed of noise and removed detections (default 0)")
    p.add_argument("--trace", choices=["lujan", "liver"], default="lujan", help="breathing model or real liver trace")
    p.add_argument("--frames", type=int, metavar="N", help="number of projections (scenario default)")
    p.add_argument("--interval-s", type=float, metavar="S", help="time between projections (scenario default)")
    p.add_argument(
        "--missing-fraction", type=float, default=0.0, metavar="F",
        help="fraction of detections removed at random (default 0)",
    )  # fmt: skip
    images = p.add_argument_group("images (issue 4)")
    images.add_argument(
        "--images", action="store_true",
        help="also render the kV projections (two 10 mm markers, TWO_MARKER_REFERENCE_MM) into DIR/images",
    )  # fmt: skip
    images.add_argument("--image-format", choices=["dicom", "tiff", "png"], default="dicom", help="default dicom")
    images.add_argument("--bend-mm", type=float, default=0.0, metavar="MM", help="marker bend (sagitta), default 0")
    images.add_argument(
        "--anatomy", choices=["abdomen", "phantom"], default="abdomen",
        help="abdomen: body with spine, ribs, lung base, bowel gas (default); phantom: a 200 x 150 mm "
        "tissue-equivalent block without bone or gas, like the paper's liver phantom",
    )  # fmt: skip
    images.add_argument(
        "--i0-quanta", type=float, default=None, metavar="Q",
        help="detected quanta per pixel without object (sets the quantum noise; default 40000)",
    )  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    reference = None
    if getattr(args, "images", False):
        from ..simulate.images import TWO_MARKER_REFERENCE_MM

        reference = TWO_MARKER_REFERENCE_MM
    folder = ResultFolder(args.out, SIMULATION_FILES, folders=("images",))
    sim = simulate(
        args.scenario,
        noise_mm=args.noise_mm,
        seed=args.seed,
        trace=args.trace,
        n_frames=args.frames,
        interval_s=args.interval_s,
        missing_fraction=args.missing_fraction,
        reference_mm=reference,
    )
    with folder.writing() as tmp:
        sim.write(tmp)
        if reference is not None:
            _render(tmp / "images", sim, args)
    out = args.out
    Console(stderr=True).print(
        f"{sim.scenario.name}: {sim.problem.n_frames} projections, {int(sim.problem.mask.sum())} detections "
        f"-> {out} (geometry.toml, reference.csv, detections.csv, truth.csv"
        + (f", images/ as {args.image_format} with truth_pixels.csv)" if reference is not None else ")")
    )
    return 0


def _render(folder: Path, sim: Any, args: argparse.Namespace) -> None:
    """The kV projections of the arc into ``folder``."""
    from dataclasses import replace

    from ..simulate.images import Anatomy, ImageSettings, write_image_arc

    settings = replace(ImageSettings(), bend_mm=args.bend_mm)
    if args.i0_quanta is not None:
        settings = replace(settings, i0_quanta=args.i0_quanta)
    p = sim.problem
    with Console(stderr=True).status(f"rendering {p.n_frames} projections"):
        write_image_arc(
            folder, sim.geometry, sim.truth_points_mm, p.time_s, p.gantry_deg, frame=p.frame,
            rotations=sim.truth_rotations, image_format=args.image_format, settings=settings, seed=args.seed,
            anatomy=Anatomy.phantom(args.seed) if args.anatomy == "phantom" else None,
        )  # fmt: skip
