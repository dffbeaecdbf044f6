"""The causal estimator and ``pm3opt track``: causality, replay equivalence, --follow, scenarios, errors."""

from __future__ import annotations

import selectors
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pm3opt.cli import main
from pm3opt.errors import InputError
from pm3opt.io import read_detections, read_trajectory
from pm3opt.online import OnlineEstimator, OnlineSettings, RunningGaussianModel, replay_problem
from pm3opt.problem import Problem
from pm3opt.simulate import simulate


def _rms_mm(points_mm: np.ndarray, truth_mm: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((points_mm - truth_mm) ** 2, axis=-1))))


def _read_poses(path: Path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    return lines[0].split(","), np.array([[float(v) for v in line.split(",")] for line in lines[1:]])


@pytest.fixture(scope="module")
def breathing_arc(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 0.3 s arc with 0.388 mm of 2D noise and 10% of the detections missing, as contract files."""
    out = tmp_path_factory.mktemp("arc")
    simulate("TM-0.3s", noise_mm=0.388, seed=2, n_frames=150, missing_fraction=0.1).write(out)
    return out


def test_causal_pose_does_not_depend_on_later_frames() -> None:
    """Frame k's causal pose is the same whether the arc stops at k or goes on (bitwise)."""
    problem = simulate("TM-0.3s", noise_mm=0.388, seed=1, n_frames=60).problem
    full = replay_problem(problem).causal()
    k = 37
    part = OnlineEstimator(problem.reference_mm)
    for j in range(k + 1):
        pose = part.update(problem.time_s[j], problem.sources_mm[j], problem.directions[j], problem.mask[j],
                           frame=int(problem.frame[j]), phi_deg=float(problem.kv_source_deg[j]))  # fmt: skip
    assert np.array_equal(pose.translation_mm, full.translations_mm[k])
    assert np.array_equal(part.causal().points_mm, full.points_mm[: k + 1])


def test_replay_command_equals_feeding_frames_through_the_api(breathing_arc: Path, tmp_path: Path) -> None:
    """`pm3opt track --detections` writes the causal poses of update_pixels called frame by frame."""
    out = tmp_path / "track"
    code = main(["track", "--geometry", str(breathing_arc / "geometry.toml"), "--reference",
                 str(breathing_arc / "reference.csv"), "--detections", str(breathing_arc / "detections.csv"),
                 "--out", str(out)])  # fmt: skip
    assert code == 0
    problem = Problem.from_files(breathing_arc / "geometry.toml", breathing_arc / "reference.csv",
                                 breathing_arc / "detections.csv")  # fmt: skip
    det = read_detections(breathing_arc / "detections.csv", problem.n_points)
    estimator = OnlineEstimator(problem.reference_mm, geometry=problem.geometry)
    poses = [estimator.update_pixels(det.time_s[k], det.gantry_deg[k], det.pixels[k], frame=int(det.frame[k]))
             for k in range(det.frame.shape[0])]  # fmt: skip
    header, table = _read_poses(out / "poses_causal.csv")
    assert header[-1] == "latency_ms" and "t_ap_sd_mm" in header
    assert np.array_equal(table[:, 3:6], np.array([p.translation_mm for p in poses]))
    assert np.array_equal(table[:, header.index("t_ap_sd_mm")], np.array([p.translation_sd_mm[1] for p in poses]))
    causal = read_trajectory(out / "trajectory_causal.csv").points_mm
    assert np.array_equal(causal, np.array([p.points_mm for p in poses]))
    for name in ("trajectory.csv", "poses.csv", "summary.json"):
        assert (out / name).is_file()


def test_translating_arc_is_followed_and_smoothing_helps(breathing_arc: Path) -> None:
    """TM-0.3s, sigma 0.388 mm: once the arc spans 100 degrees the causal error is a fraction of the
    motion; the smoother is better than the causal estimate over the whole arc."""
    problem = Problem.from_files(breathing_arc / "geometry.toml", breathing_arc / "reference.csv",
                                 breathing_arc / "detections.csv")  # fmt: skip
    truth = read_trajectory(breathing_arc / "truth.csv").points_mm
    estimator = replay_problem(problem)
    causal = estimator.causal().points_mm
    smoothed = _rms_mm(estimator.smoothed().points_mm, truth)
    late = slice(60, None)  # 1.8 degrees per frame: from 108 degrees of arc on
    still = _rms_mm(np.broadcast_to(problem.reference_mm, truth[late].shape), truth[late])  # not moving at all
    assert _rms_mm(causal[late], truth[late]) < 0.25 * still  # measured 0.29 mm against 3.86 mm
    assert smoothed < _rms_mm(causal, truth)
    assert estimator.model.warm


def test_rotation_is_estimated_with_six_dof() -> None:
    """RM-all without noise, 0.3 s apart: the 6-DoF causal rotation beats reporting no rotation."""
    sim = simulate("RM-all", n_frames=200, interval_s=0.3)
    estimator = replay_problem(sim.problem, OnlineSettings(six_dof=True))
    rotations = estimator.causal().rotations
    cos = (np.einsum("kab,kab->k", rotations, sim.truth_rotations) - 1.0) / 2.0
    error_deg = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    motion_deg = np.degrees(np.arccos(np.clip((np.trace(sim.truth_rotations, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.sqrt(np.mean(error_deg[50:] ** 2)) < 0.5 * np.sqrt(np.mean(motion_deg[50:] ** 2))
    assert np.all(estimator.causal().rotation_std_deg() > 0)


def test_model_learns_from_a_bounded_window() -> None:
    """Past the model window the running sums hold exactly the window's frames."""
    problem = simulate("TM-0.3s", noise_mm=0.2, seed=4, n_frames=120).problem
    settings = OnlineSettings(model_window_frames=50, em_refresh_frames=10)
    estimator = replay_problem(problem, settings)
    model = estimator.model
    assert isinstance(model, RunningGaussianModel)
    assert int(np.sum(model._in_window)) == 50 == model._count
    assert np.all(~model._in_window[:70])


def test_bad_inputs_raise_input_errors() -> None:
    problem = simulate("TM", n_frames=5).problem
    estimator = OnlineEstimator(problem.reference_mm)
    with pytest.raises(InputError, match="directions"):
        estimator.update(0.0, problem.sources_mm[0], problem.directions[0, :2], problem.mask[0])
    estimator.update(1.0, problem.sources_mm[0], problem.directions[0], problem.mask[0])
    with pytest.raises(InputError, match="time_s must increase"):
        estimator.update(1.0, problem.sources_mm[1], problem.directions[1], problem.mask[1])
    with pytest.raises(InputError, match="geometry"):
        estimator.update_pixels(2.0, 0.0, np.zeros((4, 2)))
    with pytest.raises(InputError, match="lag_frames"):
        OnlineSettings(lag_frames=0)
    with pytest.raises(InputError, match="layout_std_mm"):
        OnlineSettings(layout_std_mm=-0.1)
    with pytest.raises(InputError, match="robust_threshold"):
        OnlineSettings(robust_threshold=float("nan"))


def test_layout_mismatch_is_learnt_as_the_arc_turns() -> None:
    """A plan whose layout is off the true one by 0.3 mm per coordinate: once the gantry has turned,
    the learnt offsets recover most of the mismatch (up to a common shift, the translation's), the
    causal poses are nearer the truth than with the plan's layout, and the points written are the
    poses applied to the plan."""
    sim = simulate("TM-0.3s", noise_mm=0.1, seed=3, n_frames=300)
    p = sim.problem
    rng = np.random.default_rng(7)
    plan = p.reference_mm + rng.normal(0.0, 0.3, p.reference_mm.shape)
    problem = Problem.from_arrays(
        plan, p.sources_mm, p.directions, p.time_s, p.mask,
        frame=p.frame, gantry_deg=p.gantry_deg, kv_source_deg=p.kv_source_deg, geometry=p.geometry,
    )  # fmt: skip
    mismatch = p.reference_mm - plan
    mismatch -= mismatch.mean(axis=0)
    learnt = replay_problem(problem)
    offsets = learnt.layout_offset_mm
    assert np.allclose(offsets.mean(axis=0), 0.0, atol=1e-9)
    assert _rms_mm(offsets, mismatch) < 0.5 * _rms_mm(np.zeros_like(mismatch), mismatch)
    plain = replay_problem(problem, OnlineSettings(layout_std_mm=0.0))
    late = slice(100, None)
    truth = plan[None] + sim.truth_translations_mm[late, None, :]  # the pose applied to the plan (TM: R = I)
    causal = learnt.causal()
    assert np.allclose(causal.points_mm, plan[None] + causal.translations_mm[:, None, :])
    assert _rms_mm(causal.points_mm[late], truth) < _rms_mm(plain.causal().points_mm[late], truth)


def _held_excursions_arc(seed: int) -> tuple[Problem, np.ndarray]:
    """A KIM-like arc (its geometry, markers spread over 80 mm, 0.133 s frames, 4.5 deg/s) of a target that
    breathes along si only and four times moves 20 mm in a random direction in 1 s, stays 9 s and comes back:
    each move leaves the line the model has learnt, with a depth that one projection does not tell."""
    from pm3opt.geometry import Geometry
    from pm3opt.kim import KIM_GEOMETRY_PATH

    rng = np.random.default_rng(seed)
    geometry = Geometry.from_toml(KIM_GEOMETRY_PATH)
    plan = rng.uniform(-40.0, 40.0, size=(3, 3))
    time_s = np.arange(900) * 0.133
    gantry = (rng.uniform(0.0, 360.0) + 4.5 * time_s) % 360.0
    motion = np.zeros((time_s.size, 3))
    motion[:, 2] = 8.0 * np.cos(np.pi * time_s / 4.0) ** 2 - 4.0
    for start in (20.0, 45.0, 70.0, 95.0):
        shift = rng.normal(size=3)
        shift *= 20.0 / np.linalg.norm(shift)
        held = np.clip(time_s - start, 0.0, 1.0) - np.clip(time_s - start - 9.0, 0.0, 1.0)
        motion += held[:, None] * shift[None]
    truth = plan[None] + motion[:, None, :]
    pixels = np.round(geometry.project(truth, gantry[:, None]) + rng.normal(0.0, 0.25, (time_s.size, 3, 2)))
    pixels[300, 1, 1] += 25.0  # one detection spike
    return Problem.from_detections(geometry, plan, pixels, time_s, gantry), truth


def test_fast_excursions_off_the_learnt_motion_are_followed_not_rejected() -> None:
    """Sudden 20 mm moves off the learnt breathing line are followed: no true detection is weighted below 0.5
    and the causal error stays within the depth's own limit (the second round's setting, without the robust
    stationary term, weighted 4.6% of them so and lost the depth: 7.8 mm causal RMS), and the spike is still
    weighted down."""
    problem, truth = _held_excursions_arc(0)
    estimator = replay_problem(problem)
    weights = estimator._arc["weights"].copy()
    assert weights[300, 1] < 0.1
    weights[300, 1] = 1.0
    assert weights.min() > 0.5
    assert _rms_mm(estimator.causal().points_mm, truth) < 2.5
    second_round = OnlineSettings(robust_model=None)
    assert _rms_mm(replay_problem(problem, second_round).causal().points_mm, truth) > 5.0


def test_frame_relative_distance_ignores_a_common_shift_and_finds_a_spike() -> None:
    """``robust_frame``'s distance: a 28 mm shift of all a frame's points across the beam leaves it below 0.1 mm
    (a depth shift does not quite: the perspective of points 80 mm apart), a 3 mm spike of one point gives that
    point about 3 / sqrt(2) mm; a point alone in its frame cannot be judged so."""
    from pm3opt.online import _pair_distances

    rng = np.random.default_rng(0)
    source = np.tile([0.0, 1000.0, 0.0], (4, 1))
    points = rng.uniform(-40.0, 40.0, (4, 3, 3))
    rays = points - source[:, None]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)

    def distances(fitted: np.ndarray, detected: np.ndarray) -> np.ndarray:
        rel = fitted - source[:, None]
        return _pair_distances(rel - np.einsum("kia,kia->ki", rel, rays)[..., None] * rays, rays, source, detected)

    both = np.ones((4, 3))
    assert np.all(distances(points + np.array([20.0, 0.0, -20.0]), both) < 0.1)
    spiked = points.copy()
    spiked[:, 0, 2] += 3.0
    found = distances(spiked, both)
    assert np.all(np.abs(found[:, 0] - 3.0 / np.sqrt(2.0)) < 0.2) and np.all(found[:, 1:] < 1e-6)
    alone = both.copy()
    alone[:, 1:] = 0.0
    assert np.all(np.isinf(distances(spiked, alone)[:, 0]))
    with pytest.raises(InputError, match="robust_model"):
        OnlineSettings(robust_model=0.0)


def test_public_dicom_reader_of_a_growing_folder(tmp_path: Path) -> None:
    """`read_dicom_files` (what `track --follow` reads new files with) lists the given DICOM files in
    InstanceNumber order with times from the first of them, and names the folder when none is usable."""
    from pm3opt.detect.readers import read_dicom_files, read_image_folder
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, write_image_arc

    sim = simulate("TM-0.3s", n_frames=4, reference_mm=TWO_MARKER_REFERENCE_MM)
    p = sim.problem
    write_image_arc(tmp_path, sim.geometry, sim.truth_points_mm, p.time_s, p.gantry_deg, frame=p.frame,
                    rotations=sim.truth_rotations, image_format="dicom")  # fmt: skip
    whole, _ = read_image_folder(tmp_path, sim.geometry)
    files = sorted(f.file for f in whole)
    part, failures = read_dicom_files([files[0], *files[2:]], sim.geometry, tmp_path)
    assert not failures and [f.frame for f in part] == [whole[0].frame, *[f.frame for f in whole[2:]]]
    assert [f.time_s for f in part] == [whole[0].time_s, *[f.time_s for f in whole[2:]]]
    (tmp_path / "note.txt").write_text("not an image")
    with pytest.raises(InputError, match="no usable DICOM image"):
        read_dicom_files([tmp_path / "note.txt"], sim.geometry, tmp_path)


def test_six_dof_stops_linearising_once_converged() -> None:
    """The converged 6-DoF window (one linearisation when the last step was small) gives the poses of
    a solve that linearises up to 5 times with a tolerance 1000 times tighter, within 0.01 mm."""
    problem = simulate("RM-all", noise_mm=0.2, n_frames=80, interval_s=0.3).problem
    fast = replay_problem(problem, OnlineSettings(six_dof=True)).causal()
    tight = replay_problem(problem, OnlineSettings(six_dof=True, gauss_newton_iterations=5, gauss_newton_tol=1e-6))
    assert np.max(np.abs(fast.points_mm - tight.causal().points_mm)) < 0.01


def test_track_command_errors(breathing_arc: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["track", "--geometry", str(breathing_arc / "geometry.toml"), "--reference",
            str(breathing_arc / "reference.csv"), "--out", str(tmp_path / "o")]  # fmt: skip
    assert main([*args, "--detections", str(breathing_arc / "detections.csv"), "--follow"]) == 2
    assert "--follow watches an image folder" in capsys.readouterr().err
    assert main([*args, "--images", str(tmp_path / "nowhere"), "--follow"]) == 2
    assert "folder not found" in capsys.readouterr().err


def _wait_for_line(process: subprocess.Popen[str], needle: str, timeout_s: float) -> bool:
    """Read the process's standard output until a line holds ``needle`` (False at the deadline or at its end)."""
    assert process.stdout is not None
    selector = selectors.DefaultSelector()
    selector.register(process.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        if selector.select(timeout=left):
            line = process.stdout.readline()
            if not line:
                return False
            if needle in line:
                return True
    return False


def test_follow_processes_images_as_they_arrive_and_stops_on_sigterm(tmp_path: Path) -> None:
    """Images written one by one (in two parts with a pause longer than --settle, so the first read of a
    half-written file fails and is retried) into a watched folder; SIGTERM ends it."""
    staging = tmp_path / "arc"
    assert main(["simulate", "--scenario", "TM-0.3s", "--frames", "8", "--images", "--out", str(staging)]) == 0
    watched = tmp_path / "incoming"
    watched.mkdir()
    out = tmp_path / "live"
    command = [sys.executable, "-m", "pm3opt", "track", "--geometry", str(staging / "geometry.toml"),
               "--reference", str(staging / "reference.csv"), "--images", str(watched), "--follow",
               "--poll", "0.05", "--settle", "0.2", "--idle-timeout", "120", "--out", str(out)]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for image in sorted((staging / "images").iterdir()):
            if image.suffix == ".csv":
                continue
            data = image.read_bytes()
            with open(watched / image.name, "wb") as handle:  # in two parts, a pause longer than --settle
                handle.write(data[: len(data) // 2])
                handle.flush()
                time.sleep(0.3)
                handle.write(data[len(data) // 2 :])
            time.sleep(0.05)
        # The live line of the last frame says it has been processed (no fixed wait: the machine may be busy).
        assert _wait_for_line(process, "frame 7 ", timeout_s=120.0), "the last frame was never reported"
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, err
    header, table = _read_poses(out / "poses_causal.csv")
    assert table[:, 0].tolist() == list(range(8)), err
    assert np.all(table[:, header.index("latency_ms")] > 0)
    reference = tmp_path / "replayed"
    assert main(["track", "--geometry", str(staging / "geometry.toml"), "--reference", str(staging / "reference.csv"),
                 "--images", str(staging / "images"), "--out", str(reference)]) == 0  # fmt: skip
    _, replayed = _read_poses(reference / "poses_causal.csv")
    assert np.allclose(replayed[:, 3:6], table[:, 3:6], atol=1e-9)  # the same frames, the same poses
    shutil.rmtree(watched)


def test_guided_region_finds_the_endpoints_as_well_as_the_full_region(tmp_path: Path) -> None:
    """Detection near the predicted markers is as close to the true endpoints as detection in the full
    region around the planned ones (14 rendered projections; the detector's own misses are in both)."""
    from pm3opt.commands.track import replay_images
    from pm3opt.geometry import Geometry

    arc = tmp_path / "arc"
    assert main(["simulate", "--scenario", "TM-0.3s", "--frames", "14", "--images", "--out", str(arc)]) == 0
    geometry = Geometry.from_toml(arc / "geometry.toml")
    reference = np.loadtxt(arc / "reference.csv", delimiter=",", skiprows=1)[:, 1:]
    truth = np.loadtxt(arc / "truth_pixels.csv", delimiter=",", skiprows=1)[:, 4:6].reshape(14, 4, 2)
    errors = []
    for guided in (None, 10.0):
        estimator = OnlineEstimator(reference, geometry=geometry)
        tracker = replay_images(estimator, arc / "images", lambda message: None, guided)
        errors.append(np.max(np.abs(np.array(tracker.pixels) - truth), axis=-1))
    full, near = errors
    assert not np.array_equal(full, near)  # the guided region was used
    assert np.median(near) <= np.median(full) + 0.1  # measured 0.586 px and 0.554 px
    assert np.sum(near > 1.0) <= np.sum(full > 1.0) + 2  # measured 14 and 16 of 56
