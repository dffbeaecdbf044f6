"""Milliseconds per projection of the 2D marker endpoint identification.

Renders ``--frames`` projections of a TRM arc (two-marker reference) in memory, then
times :func:`pm3opt.detect.identify_endpoints` on each (best of ``--repeat``), and
separately its filter stage (steps 2-3: Laplacian and the eight template matches) and
reading one 16-bit TIFF and one DICOM file. The paper reports about 310 ms per
projection in Matlab; the project's goal is at most 10 ms. The machine is shared, so
the load average is printed beside the figures.

Run: ``python benchmarks/bench_detect.py [--frames 20] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from pm3opt.detect import identify_endpoints
from pm3opt.detect.filters import attenuation_image, bar_templates, laplacian, match_orientations
from pm3opt.detect.readers import read_image_folder
from pm3opt.geometry import Geometry
from pm3opt.simulate import simulate
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, iter_arc_images, write_dicom, write_image


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    geometry = Geometry()
    sim = simulate("TRM", reference_mm=TWO_MARKER_REFERENCE_MM, n_frames=args.frames, interval_s=60.0 / args.frames)
    phi = sim.problem.kv_source_deg
    images = list(iter_arc_images(geometry, sim.truth_points_mm, phi, rotations=sim.truth_rotations, seed=0))
    x = TWO_MARKER_REFERENCE_MM
    identify_endpoints(images[0], geometry, x, phi[0])  # warm up OpenCV and the template cache
    total = [
        best_of(lambda k=k: identify_endpoints(images[k], geometry, x, phi[k]), args.repeat) for k in range(len(images))
    ]
    templates = bar_templates()
    box = images[0][230:430, 410:610]

    def filters() -> None:
        a = attenuation_image(box, 1.5)
        laplacian(a)
        match_orientations(a, templates)

    filt = best_of(filters, args.repeat * 5)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_image(folder / "tif" / "a.tif", images[0])
        (folder / "tif" / "frames.csv").write_text("frame,time_s,gantry_deg,file\n0,0,0,a.tif\n")
        write_dicom(folder / "dcm" / "a.dcm", images[0], geometry, instance_number=1, time_s=0.0, gantry_deg=0.0)
        read_tif = best_of(lambda: read_image_folder(folder / "tif", geometry)[0][0].load(), args.repeat * 5)
        read_dcm = best_of(lambda: read_image_folder(folder / "dcm", geometry)[0][0].load(), args.repeat * 5)
    ms = 1000 * np.array(total)
    print(
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; "
        f"{len(images)} projections, best of {args.repeat}"
    )
    print(f"{'stage':44s} {'ms':>8s}")
    print(f"{'identification, median per projection':44s} {np.median(ms):8.2f}")
    print(f"{'identification, mean per projection':44s} {ms.mean():8.2f}")
    print(f"{'identification, max':44s} {ms.max():8.2f}")
    print(f"{'  of which steps 2-3 (200x200 px box)':44s} {1000 * filt:8.2f}")
    print(f"{'read one 16-bit TIFF (listing + pixels)':44s} {1000 * read_tif:8.2f}")
    print(f"{'read one DICOM RT Image (listing + pixels)':44s} {1000 * read_dcm:8.2f}")
    print(
        "paper (Matlab): 310 ms per projection; goal <= 10 ms; "
        f"median speed-up over the paper {310 / np.median(ms):.0f}x"
    )


if __name__ == "__main__":
    main()
