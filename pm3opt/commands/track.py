"""``pm3opt track``: online (causal) reconstruction, one projection at a time, in time order."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from ..errors import InputError
from ..geometry import Geometry
from ..io import ResultFolder, read_detections, read_reference
from ..online import OnlineEstimator, OnlinePose, OnlineSettings, write_online

#: The files of one online run, written as one set (:class:`~pm3opt.io.ResultFolder`).
ONLINE_FILES = ("trajectory_causal.csv", "poses_causal.csv", "trajectory.csv", "poses.csv", "summary.json")

HELP = "online reconstruction: replay detections or images frame by frame (causal and smoothed trajectories)"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "track",
        help=HELP,
        description=(
            HELP + ". Each frame is processed as if it had just been acquired: the causal estimate "
            "uses only the frames up to it (trajectory_causal.csv, poses_causal.csv with latency_ms, "
            "the time from detections in, or from the image read, to pose out). After the last frame the "
            "whole arc is smoothed with the learnt model (trajectory.csv, poses.csv, summary.json). "
            "--follow watches an image folder and processes each new image once it is completely "
            "written (unchanged for --settle seconds), printing one line per new pose as it becomes known, "
            "until SIGINT/SIGTERM or --idle-timeout; the files are then written complete."
        ),
    )
    p.add_argument("--geometry", type=Path, required=True, metavar="G", help="geometry.toml")
    p.add_argument("--reference", type=Path, required=True, metavar="R", help="reference.csv")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--detections", type=Path, metavar="D", help="detections.csv to replay")
    source.add_argument("--images", type=Path, metavar="DIR", help="folder of projections, through detect")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--follow", action="store_true", help="watch --images for new projections")
    p.add_argument("--idle-timeout", type=float, default=30.0, metavar="S",
                   help="--follow: stop after S seconds without a new image (default 30)")  # fmt: skip
    p.add_argument("--poll", type=float, default=0.2, metavar="S", help="--follow: poll interval (default 0.2 s)")
    p.add_argument(
        "--settle", type=float, default=0.5, metavar="S",
        help="--follow: an image is taken once unchanged for S seconds (default 0.5); one that cannot be read "
        "yet is tried again until unchanged for 10 S",
    )  # fmt: skip
    p.add_argument(
        "--guided-roi", type=float, default=10.0, metavar="MM",
        help="images: once the model is learnt, look for the markers within MM of their predicted positions "
        "(default 10; 0: the detector's full region around the planned positions in every frame)",
    )  # fmt: skip
    model = p.add_argument_group("model (pm3opt.online.OnlineSettings)")
    model.add_argument("--six-dof", action="store_true", help="estimate the rotation too (default: translation)")
    model.add_argument("--lag-frames", type=int, default=OnlineSettings.lag_frames, metavar="L",
                       help=f"fixed-lag window (default {OnlineSettings.lag_frames})")  # fmt: skip
    model.add_argument(
        "--motion-time", type=float, default=OnlineSettings.motion_time_s, metavar="S",
        help=f"random walk reaching the model spread in S s (default {OnlineSettings.motion_time_s:g})",
    )  # fmt: skip
    p.set_defaults(func=run)


def _settings(args: argparse.Namespace) -> OnlineSettings:
    return OnlineSettings(six_dof=args.six_dof, lag_frames=args.lag_frames, motion_time_s=args.motion_time)


def replay_detections(estimator: OnlineEstimator, path: Path) -> int:
    """Feed every frame of a detections file, in frame order; returns the number of frames."""
    det = read_detections(path, estimator.n_points)
    for k in range(det.frame.shape[0]):
        estimator.update_pixels(
            float(det.time_s[k]), float(det.gantry_deg[k]), det.pixels[k],
            kv_source_deg=float(det.kv_source_deg[k]), frame=int(det.frame[k]),
        )  # fmt: skip
    return int(det.frame.shape[0])


class ImageTracker:
    """Read, identify and update, one projection at a time (the latency counts from the read on).

    With ``guided_roi_mm``, once the model is warm and the previous projection had every
    marker, the identification looks for the markers within ``guided_roi_mm`` of their
    predicted positions (the last pose), instead of the planned positions with the
    detector's full motion range: a smaller region, a faster detection.
    """

    def __init__(self, estimator: OnlineEstimator, guided_roi_mm: float | None = 10.0) -> None:
        from dataclasses import replace

        from ..detect import DetectorSettings

        if estimator.geometry is None:
            raise InputError("identification needs the imager geometry")
        self.estimator = estimator
        self.full = DetectorSettings()
        self.guided = replace(self.full, motion_range_mm=guided_roi_mm) if guided_roi_mm else None
        self._predicted: np.ndarray | None = None
        #: ``(col, row)`` per point of each projection processed, NaN where not found.
        self.pixels: list[np.ndarray] = []

    def process(self, item: Any) -> OnlinePose:
        """One projection (an ImageFrame of the detector's readers) into the estimator; its current pose."""
        from ..detect import identify_endpoints

        start = time.perf_counter()
        estimator, geometry = self.estimator, self.estimator.geometry
        assert geometry is not None
        image = item.load()
        phi = item.phi_deg(geometry)
        shift = item.pixel_shift(geometry)
        reference, settings = estimator.reference_mm, self.full
        if self.guided is not None and self._predicted is not None and estimator.model.warm:
            reference, settings = self._predicted, self.guided
        det = identify_endpoints(image, geometry, reference, phi, settings, pixel_shift=shift)
        pixels = det.pixels if shift is None else det.pixels - shift
        self.pixels.append(pixels)
        pose = estimator.update_pixels(
            item.time_s, item.gantry_deg, pixels, kv_source_deg=item.kv_source_deg, frame=item.frame, started=start
        )
        found = bool(np.all(det.found))  # where the markers will be: the pose applied to the learnt layout
        self._predicted = pose.points_mm + estimator.layout_offset_mm @ pose.rotation.T if found else None
        return pose


def replay_images(
    estimator: OnlineEstimator, folder: Path, report: Callable[[str], None], guided_roi_mm: float | None = 10.0
) -> ImageTracker:
    """Every projection of an image folder through detect and the estimator, in frame order."""
    from ..detect.readers import read_image_folder

    assert estimator.geometry is not None
    frames, failures = read_image_folder(folder, estimator.geometry)
    tracker = ImageTracker(estimator, guided_roi_mm)
    for item in frames:
        try:
            tracker.process(item)
        except InputError as exc:
            failures.append((str(item.file), str(exc)))
    for _, message in failures:
        report(message)
    return tracker


class _Stop:
    """SIGINT/SIGTERM set a flag; the loop ends after the frame in hand."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _Stop:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


#: Files of an image folder that are not projections (frames.csv, notes, truth tables).
_NOT_IMAGES = (".csv", ".json", ".toml", ".txt", ".md", ".tmp")


class _FolderWatch:
    """The files of a watched folder: which are new and completely written, which are done.

    A file is taken once its size and modification time have not changed for ``settle_s``;
    a file that then cannot be read is tried again at the next polls (a writer may pause
    longer than that) until it has been unchanged for ``10 * settle_s``, and only then
    reported as unusable.
    """

    def __init__(self, folder: Path, settle_s: float) -> None:
        self.folder, self.settle_s = folder, settle_s
        self.done: set[str] = set()
        self._seen: dict[str, tuple[int, int, float]] = {}  # name -> (size, mtime, since)

    def stable(self) -> list[Path]:
        """New files unchanged for ``settle_s``, by name."""
        now = time.monotonic()
        current: dict[str, tuple[int, int, float]] = {}
        for path in self.folder.iterdir():
            name = path.name
            if name.startswith(".") or path.suffix.lower() in _NOT_IMAGES or name in self.done or not path.is_file():
                continue
            stat = path.stat()
            previous = self._seen.get(name)
            same = previous is not None and previous[:2] == (stat.st_size, stat.st_mtime_ns)
            current[name] = (stat.st_size, stat.st_mtime_ns, previous[2] if same and previous else now)
        self._seen = current
        return sorted(
            self.folder / n for n, (size, _, since) in current.items() if size > 0 and now - since >= self.settle_s
        )

    def failed(self, file: str | Path) -> bool:
        """A file could not be read: True (give it up) once it has been unchanged for ``10 * settle_s``."""
        entry = self._seen.get(Path(file).name)
        give_up = entry is None or time.monotonic() - entry[2] >= 10.0 * self.settle_s
        if give_up:
            self.done.add(Path(file).name)
        return give_up


def _new_frames(
    folder: Path, geometry: Geometry, files: list[Path], anchor: list[Path]
) -> tuple[list[Any], list[tuple[str, str]]]:
    """The ImageFrames of ``files`` in frame order, and the files that cannot be used.

    frames.csv folders: the rows naming them (frames.csv is read again, it may grow). DICOM:
    their headers, read with ``anchor`` (the arc's first file, kept in ``anchor[0]`` once
    known) so that times stay relative to the arc's first frame.
    """
    from ..detect.readers import read_dicom_files, read_image_folder

    names = {f.name for f in files}
    if (folder / "frames.csv").exists():
        try:
            frames, _ = read_image_folder(folder, geometry)
        except InputError:
            return [], []  # frames.csv not complete or no image yet: try again at the next poll
        return [f for f in frames if f.file.name in names], []
    try:
        frames, failures = read_dicom_files(anchor[:1] + files, geometry, folder)
    except InputError as exc:
        return [], [(str(f), str(exc)) for f in files]
    if not anchor:
        anchor.append(frames[0].file)
    return [f for f in frames if f.file.name in names], [f for f in failures if Path(f[0]).name in names]


def follow_images(
    estimator: OnlineEstimator, folder: Path, idle_timeout_s: float, poll_s: float, report: Callable[[str], None],
    guided_roi_mm: float | None = 10.0, settle_s: float = 0.5, live: Callable[[OnlinePose], None] = lambda pose: None,
) -> int:  # fmt: skip
    """Watch ``folder``; process each new projection once completely written; stop on a signal or when idle.

    ``live`` is called with each new pose as soon as it is known (the command prints it).
    """
    if not folder.is_dir():
        raise InputError(f"{folder}: folder not found (--images with --follow)")
    assert estimator.geometry is not None
    tracker = ImageTracker(estimator, guided_roi_mm)
    watch = _FolderWatch(folder, settle_s)
    anchor: list[Path] = []
    last_new, last_frame = time.monotonic(), None
    with _Stop() as stop:
        while not stop.requested and time.monotonic() - last_new < idle_timeout_s:
            files = watch.stable()
            frames, failures = _new_frames(folder, estimator.geometry, files, anchor) if files else ([], [])
            for file, message in failures:
                if watch.failed(file):
                    report(message)
            for item in frames:
                if last_frame is not None and item.frame <= last_frame:
                    watch.done.add(item.file.name)
                    report(f"{item.file}: frame {item.frame} arrived after a later frame; skipped")
                    continue
                try:
                    pose = tracker.process(item)
                except InputError as exc:
                    if watch.failed(item.file):
                        report(str(exc))
                    break  # keep the time order: this frame is tried again first
                watch.done.add(item.file.name)
                last_frame, last_new = item.frame, time.monotonic()
                live(pose)
                if stop.requested:
                    break
            time.sleep(poll_s)
    return estimator.n_frames


def _print_pose(pose: OnlinePose) -> None:
    """One line per new pose on standard output, as it becomes known (--follow)."""
    t = pose.translation_mm
    print(
        f"frame {pose.frame} t={pose.time_s:.3f} s: T = ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) mm, "
        f"latency {pose.latency_ms:.1f} ms",
        flush=True,
    )


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    geometry = Geometry.from_toml(args.geometry)
    reference = read_reference(args.reference)
    if args.follow and args.images is None:
        raise InputError("--follow watches an image folder: give --images")
    if args.guided_roi < 0:
        raise InputError(f"--guided-roi must be >= 0, got {args.guided_roi:g}")
    for name in ("idle_timeout", "poll", "settle"):
        if not getattr(args, name) > 0:
            raise InputError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name):g}")
    estimator = OnlineEstimator(reference.points_mm, _settings(args), geometry=geometry)
    out = args.out
    folder = ResultFolder(out, ONLINE_FILES)  # checked before any work; written as one set at the end

    def report(message: str) -> None:
        print(f"pm3opt track: error: {message}", file=sys.stderr)

    if args.detections is not None:
        replay_detections(estimator, args.detections)
    elif args.follow:
        console.print(f"following {args.images} (stop with Ctrl-C, or after {args.idle_timeout:g} s idle)")
        follow_images(estimator, args.images, args.idle_timeout, args.poll, report, args.guided_roi, args.settle,
                      live=_print_pose)  # fmt: skip
    else:
        replay_images(estimator, args.images, report, args.guided_roi)
    if estimator.n_frames == 0:
        raise InputError("no frame was processed; nothing written")
    with folder.writing() as tmp:
        info = write_online(tmp, estimator, {"source": str(args.detections or args.images), "follow": args.follow})
    latency = estimator.causal().latency_ms
    console.print(
        f"{estimator.n_frames} frames, latency median {np.median(latency):.2f} ms, p99 "
        f"{np.percentile(latency, 99):.2f} ms; noise {info['model_noise_mm']:.3f} mm -> {out}"
    )
    return 0
