"""Milliseconds per projection of the 2D marker endpoint identification.

Renders ``--frames`` projections of a TRM arc (two-marker reference) in memory, then times
:func:`pm3opt.detect.identify_endpoints` on each (best of ``--repeat``), then the time spent
in each step over one more pass (the step functions of :mod:`pm3opt.detect.pipeline` wrapped
by timers), the eight template matches by FFT beside eight calls of OpenCV's
``matchTemplate`` on the same box, and reading one 16-bit TIFF and one DICOM file; then the
tracking-aided second pass over the same arc (:func:`pm3opt.detect.tracking.reidentify_arc`:
the reconstruction's share and the re-identification per projection, reported separately;
the sixth round's, :func:`~pm3opt.detect.tracking.sixth_round_settings`, without the leave-out
check and the mend, and the fifth round's, :func:`~pm3opt.detect.tracking.fifth_round_settings`,
in turn with it on the same frames). The first pass is also timed with the raw-image end fit
switched off (``raw_fit=False``), frame by frame in turn with the default (each frame: the
default, then without the fit, each best of ``--repeat``), so that a change of the machine's
load falls on both alike. With ``--against REV`` the first pass of git revision ``REV`` (its
whole ``pm3opt`` package, from ``git archive``, imported beside the present one as
``pm3opt_at_rev``) is timed in the same turn, on the same frames, and the largest difference
of its ends from the present ones printed: a speed change measured before and after in one
run. Wall-clock and CPU time (``time.process_time``, this process) are printed side by side.
The paper reports about 310 ms per projection in Matlab; the project's goal is at most 10
ms. The machine is shared, so the load average is printed beside the figures.

Run: ``python benchmarks/bench_detect.py [--frames 20] [--repeat 3] [--against main] [--i0-quanta 10000]``
(``--i0-quanta 10000``: the frames at a quarter of the demo dose, where the line search for a
missing marker runs more often).
"""

from __future__ import annotations

import argparse
import importlib
import io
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
from pm3opt.detect.tracking import ReidentifySettings, fifth_round_settings, reidentify_arc, sixth_round_settings
from pm3opt.geometry import Geometry
from pm3opt.simulate import simulate
from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, ImageSettings, iter_arc_images, write_dicom, write_image


def best_of(fn, repeat: int) -> float:
    return best_of_wall_cpu(fn, repeat)[0]


def best_of_wall_cpu(fn, repeat: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Shortest wall-clock and shortest CPU seconds of ``repeat`` calls of ``fn``."""
    walls, cpus = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus)


STAGES = {
    "step 1: ROI": ("marker_roi",),
    "steps 2-3: attenuation, ridge image, Laplacian": ("attenuation_image", "smooth_image", "ridge_image", "laplacian"),
    "step 3: eight template matches (FFT)": ("match_orientations",),
    "step 4: groups and threshold search": ("find_groups",),
    "step 5: ends and sub-pixel refinement": ("coarse_endpoints", "refine_endpoints_profile", "refine_endpoints"),
    "  of which touching markers refined again": ("_refine_touching",),
    "end refinement by the raw-image fit": ("_refine_raw",),
    "line search's filters (markers left missing)": ("line_responses",),
}


def first_pass_in_turn(images, phi, repeat, runners):  # type: ignore[no-untyped-def]
    """Wall-clock and CPU seconds (each best of ``repeat``), shape (len(runners), frames, 2),
    of each first pass ``runners[i](image, phi)`` on each image, the runners in turn frame by
    frame (a change of load falls on all alike)."""
    out = np.zeros((len(runners), len(images), 2))
    for k in range(len(images)):
        for i, run in enumerate(runners):
            out[i, k] = best_of_wall_cpu(lambda run=run, k=k: run(images[k], phi[k]), repeat)
    return out


def package_of_revision(revision: str, folder: Path):  # type: ignore[no-untyped-def]
    """The ``pm3opt`` package as it was at git ``revision``, extracted by ``git archive`` into
    ``folder`` and imported as ``pm3opt_at_rev`` (its imports are relative, so it runs
    beside the present package)."""
    import tarfile

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(["git", "archive", "--format=tar", revision, "pm3opt"], cwd=root, capture_output=True)
    if done.returncode != 0:
        raise SystemExit(f"--against {revision}: git archive failed: {done.stderr.decode().strip()}")
    archive = done.stdout
    target = folder / "rev"
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(target, filter="data")
    (target / "pm3opt").rename(target / "pm3opt_at_rev")
    sys.path.insert(0, str(target))
    try:
        return importlib.import_module("pm3opt_at_rev.detect"), importlib.import_module("pm3opt_at_rev.geometry")
    finally:
        sys.path.remove(str(target))


def add_revision(revision, folder, runners, labels, images, x, phi, ends):  # type: ignore[no-untyped-def]
    """Add the first pass of git ``revision`` (:func:`package_of_revision`) to ``runners`` and
    ``labels``; returns ``(revision, largest difference of its ends from the present ones)``,
    ``ends`` (frames, 4, 2) being the present first pass's."""
    rev_detect, rev_geometry = package_of_revision(revision, folder)
    rev_geo = rev_geometry.Geometry()
    runners.append(lambda im, p: rev_detect.identify_endpoints(im, rev_geo, x, p))
    labels.append(f"the first pass of {revision}")
    rev_ends = np.stack([rev_detect.identify_endpoints(im, rev_geo, x, p).pixels for im, p in zip(images, phi)])
    return revision, float(np.nanmax(np.abs(ends - rev_ends)))


def reading_seconds(image, geometry, repeat):  # type: ignore[no-untyped-def]
    """Seconds to read one 16-bit TIFF and one DICOM file (listing and pixels), best of ``repeat``."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_image(folder / "tif" / "a.tif", image)
        (folder / "tif" / "frames.csv").write_text("frame,time_s,gantry_deg,file\n0,0,0,a.tif\n")
        write_dicom(folder / "dcm" / "a.dcm", image, geometry, instance_number=1, time_s=0.0, gantry_deg=0.0)
        read_tif = best_of(lambda: read_image_folder(folder / "tif", geometry)[0][0].load(), repeat)
        read_dcm = best_of(lambda: read_image_folder(folder / "dcm", geometry)[0][0].load(), repeat)
    return read_tif, read_dcm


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


def print_first_pass(ms, labels, against) -> None:  # type: ignore[no-untyped-def]
    """The first pass's figures, ``ms`` (runners, frames, wall/CPU) milliseconds: the default
    first, then the others (``labels``) with their ratio to it, medians; ``against``:
    ``(revision, largest end difference)`` or None."""
    wall = ms[0, :, 0]
    figures = (("median per projection", np.median(wall)), ("mean per projection", wall.mean()), ("max", wall.max()))
    for label, value in figures:
        print(f"{'identification, ' + label:44s} {value:8.2f}")
    print(f"{'  CPU time, median per projection':44s} {np.median(ms[0, :, 1]):8.2f}")
    for i, label in enumerate(labels, start=1):
        w, c = np.median(ms[i], axis=0)
        print(f"{'  ' + label + ', median':44s} {w:8.2f}   ratio {np.median(wall) / w:.2f}; "
              f"CPU {c:.2f}, ratio {np.median(ms[0, :, 1]) / c:.2f}; "
              f"mean {ms[i, :, 0].mean():.2f}, ratio {wall.mean() / ms[i, :, 0].mean():.2f}")  # fmt: skip
    if against is not None:
        print(f"  ends of {against[0]} and the present differ by at most {against[1]:.1e} px")


def second_pass_in_turn(images, geometry, sim, first, repeat):  # type: ignore[no-untyped-def]
    """Milliseconds of the default, the sixth round's (no leave-out check) and the fifth round's
    second pass, in turn, best of
    ``repeat``: per projection (median of the re-identification with the reconstructions'
    share) and all included per projection, each a dict by name."""
    second_ms: dict[str, np.ndarray] = {}
    second_total_ms: dict[str, float] = {}
    x, phi = TWO_MARKER_REFERENCE_MM, sim.problem.kv_source_deg
    for _ in range(repeat):
        variants = (("", ReidentifySettings()), (", sixth round", sixth_round_settings()),
                    (", fifth round", fifth_round_settings()))  # fmt: skip
        for name, settings in variants:
            t0 = time.perf_counter()
            arc = reidentify_arc(
                [lambda im=im: im for im in images], geometry, x, np.stack([d.pixels for d in first]),
                np.stack([d.confidence for d in first]), sim.problem.time_s, sim.problem.gantry_deg, phi,
                settings=settings,
            )  # fmt: skip
            total = 1000 * (time.perf_counter() - t0) / len(images)
            if total < second_total_ms.get(name, np.inf):
                second_ms[name], second_total_ms[name] = 1000 * arc.seconds, total
    return second_ms, second_total_ms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="projections of the TRM arc rendered (default 20)")
    parser.add_argument("--repeat", type=int, default=3, help="timings per frame, the shortest kept (default 3)")
    parser.add_argument(
        "--against", metavar="REV", help="also time the first pass of git revision REV, in turn with the present one"
    )
    parser.add_argument(
        "--i0-quanta", type=float, default=None,
        help="photons per pixel of the rendered frames (default: the simulator's, the demo dose; 10000: a quarter)",
    )  # fmt: skip
    args = parser.parse_args()
    geometry = Geometry()
    sim = simulate("TRM", reference_mm=TWO_MARKER_REFERENCE_MM, n_frames=args.frames, interval_s=60.0 / args.frames)
    phi = sim.problem.kv_source_deg
    settings = ImageSettings() if args.i0_quanta is None else ImageSettings(i0_quanta=args.i0_quanta)
    images = list(
        iter_arc_images(geometry, sim.truth_points_mm, phi, rotations=sim.truth_rotations, settings=settings, seed=0)
    )
    x = TWO_MARKER_REFERENCE_MM
    identify_endpoints(images[0], geometry, x, phi[0])  # warm up OpenCV and the template cache
    no_fit = DetectorSettings(raw_fit=False)
    runners = [lambda im, p: identify_endpoints(im, geometry, x, p),
               lambda im, p: identify_endpoints(im, geometry, x, p, no_fit)]  # fmt: skip
    labels = ["the same without the raw-image fit"]
    against = None
    first = [identify_endpoints(images[k], geometry, x, phi[k]) for k in range(len(images))]
    with tempfile.TemporaryDirectory() as tmp:
        if args.against:
            ends = np.stack([d.pixels for d in first])
            against = add_revision(args.against, Path(tmp), runners, labels, images, x, phi, ends)
        seconds = first_pass_in_turn(images, phi, args.repeat, runners)
    templates = bar_templates()
    box = attenuation_image(images[0][230:430, 410:610], 1.5)

    def opencv_matching() -> None:
        import cv2

        scores = np.stack([cv2.matchTemplate(box, k, cv2.TM_CCOEFF_NORMED) for k in templates])
        scores.argmax(axis=0)

    fft_ms = 1000 * best_of(lambda: match_orientations(box, templates), args.repeat * 5)
    opencv_ms = 1000 * best_of(opencv_matching, args.repeat * 5)
    stages = time_stages(images, geometry, x, phi)
    read_tif, read_dcm = reading_seconds(images[0], geometry, args.repeat * 5)
    ms = 1000 * seconds
    second_ms, second_total_ms = second_pass_in_turn(images, geometry, sim, first, args.repeat)
    print(
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; "
        f"{len(images)} projections, best of {args.repeat}"
    )
    print(f"{'stage':44s} {'ms':>8s}")
    print_first_pass(ms, labels, against)
    print("time per projection in each step (one more pass, mean):")
    for name, value in stages.items():
        print(f"  {name:42s} {value:8.2f}")
    print(f"{'eight template matches, 200x200 box: FFT':44s} {fft_ms:8.2f}")
    print(f"{'  the same by 8 x cv2.matchTemplate':44s} {opencv_ms:8.2f}   ratio {opencv_ms / fft_ms:.2f}")
    print(f"{'read one 16-bit TIFF (listing + pixels)':44s} {1000 * read_tif:8.2f}")
    print(f"{'read one DICOM RT Image (listing + pixels)':44s} {1000 * read_dcm:8.2f}")
    for name in second_ms:
        print(f"{'second pass' + name + ', median per projection':44s} {np.median(second_ms[name]):8.2f}")
        print(f"{'second pass' + name + ', all included / projection':44s} {second_total_ms[name]:8.2f}")
    for other in (", sixth round", ", fifth round"):
        ratio = second_total_ms[""] / second_total_ms[other]
        print(f"{'second pass, all included: default / ' + other[2:]:44s} {ratio:8.2f}")
    print(
        "paper (Matlab): 310 ms per projection; goal <= 10 ms; "
        f"median speed-up over the paper {310 / np.median(ms[0, :, 0]):.0f}x"
    )


if __name__ == "__main__":
    main()
