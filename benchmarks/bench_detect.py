"""Milliseconds per projection of the 2D marker endpoint identification.

Renders ``--frames`` projections of a TRM arc (two-marker reference) in memory, then
times :func:`pm3opt.detect.identify_endpoints` on each (best of ``--repeat``), then the
time spent in each step over one more pass (the step functions of
:mod:`pm3opt.detect.pipeline` wrapped by timers), the eight template matches by FFT
beside eight calls of OpenCV's ``matchTemplate`` on the same box, and reading one 16-bit
TIFF and one DICOM file; then the tracking-aided second pass over the same arc
(:func:`pm3opt.detect.tracking.reidentify_arc`: the reconstruction's share and the
re-identification per projection, reported separately). The first pass is also timed with
the raw-image end fit switched off (``raw_fit=False``), on the same frames right after.
With ``--against REV`` the first pass is also timed with the raw-image fit of git revision
``REV`` (its ``pm3opt/detect/rawfit.py`` loaded beside the present one), right after, on the
same frames, and the largest difference of the ends printed: a speed change of the fit
measured before and after in one run.
The paper reports about 310 ms per projection in Matlab; the project's goal is at most 10 ms. The machine is shared, so
the load average is printed beside the figures.

Run: ``python benchmarks/bench_detect.py [--frames 20] [--repeat 3] [--against main]``
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import pm3opt.detect.pipeline as pipeline
from pm3opt.detect import DetectorSettings, identify_endpoints
from pm3opt.detect.filters import attenuation_image, bar_templates, match_orientations
from pm3opt.detect.readers import read_image_folder
from pm3opt.detect.tracking import reidentify_arc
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


STAGES = {
    "step 1: ROI": ("marker_roi",),
    "steps 2-3: attenuation, ridge image, Laplacian": ("attenuation_image", "smooth_image", "ridge_image", "laplacian"),
    "step 3: eight template matches (FFT)": ("match_orientations",),
    "step 4: groups and threshold search": ("find_groups",),
    "step 5: ends and sub-pixel refinement": ("coarse_endpoints", "refine_endpoints_profile", "refine_endpoints"),
    "  of which touching markers refined again": ("_refine_touching",),
    "end refinement by the raw-image fit": ("_refine_raw",),
}


def first_pass_seconds(images, geometry, x, phi, repeat, settings=None) -> list[float]:  # type: ignore[no-untyped-def]
    """Best of ``repeat`` seconds of the first pass on each image."""
    return [best_of(lambda k=k: identify_endpoints(images[k], geometry, x, phi[k], settings), repeat)
            for k in range(len(images))]  # fmt: skip


def rawfit_of_revision(revision: str):  # type: ignore[no-untyped-def]
    """The module ``pm3opt/detect/rawfit.py`` as it was at git ``revision`` (loaded from
    ``git show`` into a temporary file, as ``pm3opt.detect._rawfit_at_revision``)."""
    root = Path(__file__).resolve().parents[1]
    text = subprocess.run(["git", "show", f"{revision}:pm3opt/detect/rawfit.py"], cwd=root, check=True,
                          capture_output=True, text=True).stdout  # fmt: skip
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(text)
    name = "pm3opt.detect._rawfit_at_revision"
    spec = importlib.util.spec_from_file_location(name, f.name)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    os.unlink(f.name)
    return module


def first_pass_with_rawfit_of(revision, images, geometry, x, phi, repeat):  # type: ignore[no-untyped-def]
    """Seconds of the first pass on each image with the raw-image fit of ``revision``
    (best of ``repeat``), and the largest difference of its ends from the present fit's."""
    import pm3opt.detect.rawfit as rawfit

    present = rawfit.refine_markers
    ends = [identify_endpoints(images[k], geometry, x, phi[k]).pixels for k in range(len(images))]
    rawfit.refine_markers = rawfit_of_revision(revision).refine_markers
    try:
        seconds = first_pass_seconds(images, geometry, x, phi, repeat)
        other = [identify_endpoints(images[k], geometry, x, phi[k]).pixels for k in range(len(images))]
    finally:
        rawfit.refine_markers = present
    return seconds, float(np.nanmax(np.abs(np.stack(ends) - np.stack(other))))


def time_stages(images: list[np.ndarray], geometry: Geometry, x: np.ndarray, phi: np.ndarray) -> dict[str, float]:
    """Mean milliseconds per projection spent in each step (module functions wrapped)."""
    spent: dict[str, float] = {}
    originals = {}
    for names in STAGES.values():
        for name in names:
            originals[name] = fn = getattr(pipeline, name)

            def timed(*a, _fn=fn, _name=name, **k):  # type: ignore[no-untyped-def]
                t = time.perf_counter()
                out = _fn(*a, **k)
                spent[_name] = spent.get(_name, 0.0) + time.perf_counter() - t
                return out

            setattr(pipeline, name, timed)
    try:
        t = time.perf_counter()
        for k in range(len(images)):
            identify_endpoints(images[k], geometry, x, phi[k])
        total = time.perf_counter() - t
    finally:
        for name, fn in originals.items():
            setattr(pipeline, name, fn)
    n = len(images)
    out = {"all steps (with the timers)": 1000 * total / n}
    for label, names in STAGES.items():
        out[label] = 1000 * sum(spent.get(name, 0.0) for name in names) / n
    out["rest (checks, correspondence)"] = out["all steps (with the timers)"] - sum(
        v for k, v in out.items() if k.startswith(("step", "end"))
    )
    return out


def print_first_pass(ms, total_no_fit, against) -> None:  # type: ignore[no-untyped-def]
    """The first pass's figures: with the fit, without it, with that of ``against``
    (``(revision, seconds, largest end difference)`` or None)."""
    figures = (("median per projection", np.median(ms)), ("mean per projection", ms.mean()), ("max", ms.max()))
    for label, value in figures:
        print(f"{'identification, ' + label:44s} {value:8.2f}")
    no_fit_ms = 1000 * float(np.median(total_no_fit))
    print(
        f"{'  the same without the raw-image fit, median':44s} {no_fit_ms:8.2f}   ratio {np.median(ms) / no_fit_ms:.2f}"
    )
    if against is not None:
        revision, seconds, ends_diff = against
        rev_ms = 1000 * float(np.median(seconds))
        print(f"{'  the same with the fit of ' + revision + ', median':44s} {rev_ms:8.2f}   "
              f"ratio {np.median(ms) / rev_ms:.2f}; ends differ by at most {ends_diff:.1e} px")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--against", metavar="REV", help="also time the first pass with the raw-image fit of git revision REV"
    )
    args = parser.parse_args()
    geometry = Geometry()
    sim = simulate("TRM", reference_mm=TWO_MARKER_REFERENCE_MM, n_frames=args.frames, interval_s=60.0 / args.frames)
    phi = sim.problem.kv_source_deg
    images = list(iter_arc_images(geometry, sim.truth_points_mm, phi, rotations=sim.truth_rotations, seed=0))
    x = TWO_MARKER_REFERENCE_MM
    identify_endpoints(images[0], geometry, x, phi[0])  # warm up OpenCV and the template cache
    total = first_pass_seconds(images, geometry, x, phi, args.repeat)
    # the third round's first pass, same frames, right after
    total_no_fit = first_pass_seconds(images, geometry, x, phi, args.repeat, DetectorSettings(raw_fit=False))
    total_rev, ends_diff = [], 0.0
    if args.against:
        total_rev, ends_diff = first_pass_with_rawfit_of(args.against, images, geometry, x, phi, args.repeat)
    templates = bar_templates()
    box = attenuation_image(images[0][230:430, 410:610], 1.5)

    def opencv_matching() -> None:
        import cv2

        scores = np.stack([cv2.matchTemplate(box, k, cv2.TM_CCOEFF_NORMED) for k in templates])
        scores.argmax(axis=0)

    fft_ms = 1000 * best_of(lambda: match_orientations(box, templates), args.repeat * 5)
    opencv_ms = 1000 * best_of(opencv_matching, args.repeat * 5)
    stages = time_stages(images, geometry, x, phi)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_image(folder / "tif" / "a.tif", images[0])
        (folder / "tif" / "frames.csv").write_text("frame,time_s,gantry_deg,file\n0,0,0,a.tif\n")
        write_dicom(folder / "dcm" / "a.dcm", images[0], geometry, instance_number=1, time_s=0.0, gantry_deg=0.0)
        read_tif = best_of(lambda: read_image_folder(folder / "tif", geometry)[0][0].load(), args.repeat * 5)
        read_dcm = best_of(lambda: read_image_folder(folder / "dcm", geometry)[0][0].load(), args.repeat * 5)
    ms = 1000 * np.array(total)
    first = [identify_endpoints(images[k], geometry, x, phi[k]) for k in range(len(images))]
    t0 = time.perf_counter()
    arc = reidentify_arc(
        [lambda im=im: im for im in images], geometry, x, np.stack([d.pixels for d in first]),
        np.stack([d.confidence for d in first]), sim.problem.time_s, sim.problem.gantry_deg, phi,
    )  # fmt: skip
    second_total_ms = 1000 * (time.perf_counter() - t0) / len(images)
    second_ms = 1000 * arc.seconds
    print(
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; "
        f"{len(images)} projections, best of {args.repeat}"
    )
    print(f"{'stage':44s} {'ms':>8s}")
    print_first_pass(ms, total_no_fit, (args.against, total_rev, ends_diff) if args.against else None)
    print("time per projection in each step (one more pass, mean):")
    for name, value in stages.items():
        print(f"  {name:42s} {value:8.2f}")
    print(f"{'eight template matches, 200x200 box: FFT':44s} {fft_ms:8.2f}")
    print(f"{'  the same by 8 x cv2.matchTemplate':44s} {opencv_ms:8.2f}   ratio {opencv_ms / fft_ms:.2f}")
    print(f"{'read one 16-bit TIFF (listing + pixels)':44s} {1000 * read_tif:8.2f}")
    print(f"{'read one DICOM RT Image (listing + pixels)':44s} {1000 * read_dcm:8.2f}")
    print(f"{'second pass, median per projection':44s} {np.median(second_ms):8.2f}")
    print(f"{'second pass, all included / projection':44s} {second_total_ms:8.2f}")
    print(
        "paper (Matlab): 310 ms per projection; goal <= 10 ms; "
        f"median speed-up over the paper {310 / np.median(ms):.0f}x"
    )


if __name__ == "__main__":
    main()
