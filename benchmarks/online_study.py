"""Choose the causal estimator's setting on simulated KIM-like arcs (not on the KIM cases).

Each arc imitates what the KIM phantom logs hold, without using them: the fitted Varian
geometry (``pm3opt/data/kim/geometry.toml``), about 5.5 projections per second over a
full gantry turn (1,000 frames, 0.18 s apart, 0.36 deg per frame, random start angle),
three markers at random positions within 12 mm of the isocentre, their true layout off the
plan by 0.2 mm per coordinate (as a planning CT is), a constant placement offset of the
phantom (0 to 10 mm), integer pixels after 0.25 px of detection noise, 0.5% of the
detections thrown 5-40 px away (spikes), and one of three motions: static, Lujan
breathing (period 3-6 s, peak-to-peak si 4-12 mm, ap and lr smaller) or breathing with
pauses; seeds 9-17 add transient excursions, surges (a cough: 10-25 mm in 0.3-1.5 s) and
held excursions off a breathing line with the markers spread over 40 mm as in the KIM
phantom (:func:`kim_like_arc`). The estimator sees the plan, not the true layout.

``--grid`` runs every setting of :data:`GRID` on :data:`ARCS` arcs and prints the mean
causal 3D RMS (mm) of each; ``--grid --stage 2`` then :data:`GRID_2` about the best of
those, and ``--stage 3`` :data:`GRID_3` about the best of stage 2 (and so on to stage 8, :data:`GRID_8`, the
robust terms of the third round). The best of all is :data:`CHOSEN`, the default of
:class:`pm3opt.online.OnlineSettings` and the setting of the KIM validation's ``causal``
column. ``--images N`` runs rendered arcs through the detector and the estimator.

Usage (from the repository root)::

    python benchmarks/online_study.py --grid [--stage 2] [--arcs 6]
    python benchmarks/online_study.py --images 150
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from pm3opt.geometry import Geometry
from pm3opt.kim import KIM_GEOMETRY_PATH
from pm3opt.online import OnlineSettings, replay_problem
from pm3opt.problem import Problem
from pm3opt.simulate.motion import lujan_breathing_mm

#: Arcs per setting (seeds 0..ARCS-1; the motion kind cycles static, breathing, breathing with pauses;
#: seeds 6-8 are short fast arcs, as the logs' static cases are; seeds 9-11 transient excursions;
#: seeds 12-14 surges: large fast excursions, as a cough, on breathing; seeds 15-17 held excursions off the
#: breathing line with the markers spread as in the KIM phantom).
ARCS = 18
#: The robust terms of rounds 1 and 2 (the distance to the ray only; Gaussian random walk and stationary term),
#: part of every setting of stages 1-7 so that they run as they did.
ROBUST_OFF: dict[str, bool | None] = {"robust_frame": False, "robust_step": None, "robust_model": None}
#: Settings compared on the simulations.
GRID: list[dict[str, Any]] = [
    {"perspective_depth": f, "model_perspective_depth": f, "min_std_mm": s, "motion_time_s": t, **ROBUST_OFF}
    for f, s, t in itertools.product((0.1, 0.3, 1.0), (0.3, 0.5), (1.0, 3.0))
]
#: Second stage (``--grid --stage 2``), about the best of the first: robust loss constant, warm-up rule
#: (off: ``warmup_deg = warmup_frames = 0``) and the initial model's spread.
GRID_2: list[dict[str, Any]] = [
    {"perspective_depth": 1.0, "model_perspective_depth": 1.0, "min_std_mm": 0.3, "motion_time_s": 1.0,
     "robust_threshold": r, "warmup_deg": w, "warmup_frames": 20 * (w > 0), "initial_std_mm": i, **ROBUST_OFF}
    for r, w, i in itertools.product((3.0, 5.0), (0.0, 20.0), (10.0, 20.0))
]  # fmt: skip
#: Third stage (``--grid --stage 3``), about the best of the second: the initial model's spread and the
#: random walk's time.
GRID_3: list[dict[str, Any]] = [
    {"perspective_depth": 1.0, "model_perspective_depth": 1.0, "min_std_mm": 0.3, "motion_time_s": t,
     "robust_threshold": 5.0, "warmup_deg": 0.0, "warmup_frames": 0, "initial_std_mm": i, **ROBUST_OFF}
    for i, t in itertools.product((3.0, 5.0, 10.0), (0.5, 1.0))
]  # fmt: skip
#: The setting chosen by the three stages of ``--grid`` (lowest mean causal error on the simulated arcs);
#: the defaults of :class:`pm3opt.online.OnlineSettings` are set to it.
CHOSEN_3: dict[str, Any] = {"perspective_depth": 1.0, "model_perspective_depth": 1.0, "min_std_mm": 0.3,
                            "motion_time_s": 0.5, "robust_threshold": 5.0, "warmup_deg": 0.0,
                            "warmup_frames": 0, "initial_std_mm": 3.0, **ROBUST_OFF}  # fmt: skip
#: Fourth stage (``--grid --stage 4``, second round), about the best of the third: the learnt layout
#: mismatch (off: ``layout_std_mm = 0``; its gate on the told depth) and the borrowed spread.
GRID_4: list[dict[str, Any]] = [
    {**CHOSEN_3, "layout_std_mm": s, "layout_gate_power": g, "borrow_spread": b}
    for s, g, b in [(0.0, 1.0, False), (0.0, 1.0, True), *itertools.product((0.2, 0.5), (1.0, 4.0), (False, True))]
]  # fmt: skip
#: The best of stage 4.
CHOSEN_4: dict[str, Any] = {**CHOSEN_3, "layout_std_mm": 0.2, "layout_gate_power": 4.0, "borrow_spread": False}
#: Fifth stage (``--grid --stage 5``), about the best of the fourth: the prior about the planned position
#: and the random walk's time, again (the learnt layout changes what the depth of the first frames rests on).
GRID_5: list[dict[str, Any]] = [
    {**CHOSEN_4, "initial_std_mm": i, "motion_time_s": t}
    for i, t in itertools.product((2.0, 3.0, 5.0), (0.25, 0.5, 1.0))
]
#: The best of stage 5 (the second round's default).
CHOSEN_5: dict[str, float | bool | None] = {**CHOSEN_4, "motion_time_s": 0.25}
#: Sixth stage (``--grid --stage 6``), about the best of the fifth: the starting motion spread apart from the
#: prior about the planned position (``initial_motion_std_mm``; None: ``initial_std_mm``).
GRID_6: list[dict[str, float | bool | None]] = [
    {**CHOSEN_5, "initial_std_mm": i, "initial_motion_std_mm": m}
    for i, m in itertools.product((3.0, 5.0, 10.0), (None, 1.0, 0.5))
]
#: Seventh stage (``--grid --stage 7``), after the transient arcs joined the simulations: the learnt layout
#: on and off again (robust weights relative to a frame's common shift were also tried: no difference).
GRID_7: list[dict[str, float | bool | None]] = [{**CHOSEN_5, "layout_std_mm": s} for s in (0.0, 0.2)]
#: Eighth stage (``--grid --stage 8``, third round), on all arcs with the surges and the held excursions: the
#: floor of the model's spread and the robust terms (``robust_frame``: a detection judged against its frame's
#: other markers too; ``robust_step`` and ``robust_model``: Cauchy losses on the random walk and the
#: stationary term).
ROBUST_8: list[dict[str, float | bool | None]] = [
    ROBUST_OFF,
    {"robust_frame": True, "robust_step": None, "robust_model": None},
    {"robust_frame": True, "robust_step": 1.0, "robust_model": 1.0},
    {"robust_frame": True, "robust_step": 3.0, "robust_model": 3.0},
]
GRID_8: list[dict[str, float | bool | None]] = [
    *({**CHOSEN_5, "min_std_mm": m, **r} for m, r in itertools.product((0.3, 1.0), ROBUST_8)),
    {**CHOSEN_5, "min_std_mm": 2.0, **ROBUST_8[0]},
]
#: The best of stage 8 (third round). Arc by arc it was worse than the second round's setting on the arcs without
#: excursions (the floor of 1 mm; the robust random walk too), hence stage 9.
CHOSEN_8: dict[str, float | bool | None] = {**CHOSEN_5, "min_std_mm": 1.0, **ROBUST_8[2]}
#: Ninth stage (``--grid --stage 9``): the floor back at 0.3 mm and the random walk Gaussian; the robust stationary
#: term's constant, and the frame-relative detection weights off and on.
GRID_9: list[dict[str, float | bool | None]] = [
    *({**CHOSEN_5, "robust_frame": True, "robust_step": None, "robust_model": m} for m in (0.25, 0.5, 1.0, 3.0)),
    *({**CHOSEN_5, "robust_frame": False, "robust_step": None, "robust_model": m} for m in (0.5, 1.0)),
]
#: The best of stage 9: the default of :class:`pm3opt.online.OnlineSettings`.
CHOSEN_9: dict[str, float | bool | None] = {**CHOSEN_5, "robust_frame": False, "robust_step": None, "robust_model": 0.5}
CHOSEN = CHOSEN_9


@dataclass(frozen=True)
class Arc:
    """One simulated arc: the problem (with the planned layout) and the true points (the pose applied to the plan)."""

    kind: str
    problem: Problem
    truth_mm: np.ndarray


def _held_shifts_mm(
    time_s: np.ndarray, rng: np.random.Generator, count: int, size_mm: tuple[float, float],
    ramp_s: tuple[float, float], hold_s: tuple[float, float], axis_weights: tuple[float, ...] = (1.0, 1.0, 1.0),
) -> np.ndarray:  # fmt: skip
    """``count`` shifts of ``size_mm`` in random directions (components scaled by ``axis_weights`` before
    normalising), each reached in ``ramp_s``, held ``hold_s`` and undone as fast, at random times; (N, 3)."""
    out = np.zeros((time_s.shape[0], 3))
    for start in rng.uniform(0.0, time_s[-1], count):
        direction = rng.normal(size=3) * np.asarray(axis_weights)
        shift = rng.uniform(*size_mm) * direction / np.linalg.norm(direction)
        ramp, hold = rng.uniform(*ramp_s), rng.uniform(*hold_s)
        up = np.clip((time_s - start) / ramp, 0.0, 1.0)
        down = np.clip((time_s - start - ramp - hold) / ramp, 0.0, 1.0)
        out += (up - down)[:, None] * shift[None]
    return out


def transient_excursions_mm(time_s: np.ndarray, rng: np.random.Generator, count: int = 3) -> np.ndarray:
    """Sudden excursions: ``count`` shifts of 3-8 mm in random directions, each reached in 0.5-2 s,
    held 5-20 s and undone as fast, at random times; shape (N, 3)."""
    return _held_shifts_mm(time_s, rng, count, (3.0, 8.0), (0.5, 2.0), (5.0, 20.0))


def surges_mm(time_s: np.ndarray, rng: np.random.Generator, count: int = 8) -> np.ndarray:
    """Surges, as a cough or a sudden push: ``count`` shifts of 10-25 mm in random directions
    (the si component doubled), each reached in 0.3-1.5 s, held 0-3 s and undone as fast,
    at random times; shape (N, 3). Speeds reach 7-80 mm/s, against at most 16 mm/s in
    :func:`transient_excursions_mm`."""
    return _held_shifts_mm(time_s, rng, count, (10.0, 25.0), (0.3, 1.5), (0.0, 3.0), (1.0, 1.0, 2.0))


def held_excursions_mm(time_s: np.ndarray, rng: np.random.Generator, count: int = 6) -> np.ndarray:
    """Breathing along one line with excursions off it: the target breathes along a fixed direction
    (si-dominant, 6-12 mm peak to peak, period 3-5 s) and ``count`` times moves 15-25 mm in a random
    direction in 0.5-1.5 s, stays there 2-10 s and comes back as fast; shape (N, 3).

    A model learnt from the breathing alone is narrow across the line: an excursion off it, seen in
    one projection, has an untold depth that such a model takes from the line.
    """
    line = np.array([rng.normal(0.0, 0.3), rng.normal(0.0, 0.3), 1.0])
    line /= np.linalg.norm(line)
    breathing = lujan_breathing_mm(time_s, np.full(3, rng.uniform(6.0, 12.0)), period_s=rng.uniform(3.0, 5.0),
                                   phase_s=np.zeros(3))[:, 2]  # fmt: skip
    out = (breathing - breathing.mean())[:, None] * line[None]
    return out + _held_shifts_mm(time_s, rng, count, (15.0, 25.0), (0.5, 1.5), (2.0, 10.0))


def kim_like_arc(seed: int, n_frames: int | None = None, mismatch_mm: float = 0.2, noise_px: float = 0.25) -> Arc:
    """A simulated arc of the kind of the KIM phantom logs (see the module notes).

    Seeds 0-5 (and every seed from 9 on): full turns, 1,000 frames 0.18 s apart at
    2 deg/s; seeds 6-8: short arcs as the logs' static cases are, 270 frames 0.125 s
    apart at 4.7 deg/s (34 s, 160 deg). Seeds 0-8 cycle static, breathing and breathing
    with pauses; seeds 9-11 are transient excursions on top of breathing (a motion kind of
    the KIM QA protocol), seeds 12-14 surges on top of breathing (:func:`surges_mm`), seeds
    from 15 on held excursions off a breathing line (:func:`held_excursions_mm`) with the
    markers spread over 40 mm as in the KIM phantom, 1,200 frames 0.133 s apart at 4.5 deg/s
    as in its logs.
    ``n_frames`` overrides the length.
    """
    rng = np.random.default_rng(1000 + seed)
    geometry = Geometry.from_toml(KIM_GEOMETRY_PATH)
    kind = ("static", "breathing", "pauses")[seed % 3] if seed < 9 else "transient" if seed < 12 else "surges"
    kind = "excursions" if seed >= 15 else kind
    plan = rng.uniform(-1.0, 1.0, size=(3, 3)) * (40.0 if kind == "excursions" else 12.0)
    layout = plan + mismatch_mm * rng.normal(0.0, 1.0, size=plan.shape)
    short = 6 <= seed < 9
    n_frames = n_frames or (270 if short else 1200 if kind == "excursions" else 1000)
    interval, speed = (0.125, 4.7) if short else (0.133, 4.5) if kind == "excursions" else (0.18, 2.0)
    time_s = np.arange(n_frames) * interval
    gantry = (rng.uniform(0.0, 360.0) + speed * time_s) % 360.0
    offset = rng.normal(0.0, 1.0, 3)
    offset *= rng.uniform(0.0, 10.0) / np.linalg.norm(offset)
    motion = np.zeros((n_frames, 3))
    if kind == "excursions":
        motion = held_excursions_mm(time_s, rng)
    elif kind != "static":
        si = rng.uniform(4.0, 12.0)
        span = np.array([rng.uniform(0.1, 0.4) * si, rng.uniform(0.2, 0.6) * si, si])
        motion = lujan_breathing_mm(time_s, span, period_s=rng.uniform(3.0, 6.0), phase_s=rng.uniform(0, 0.3, 3))
        motion -= motion.mean(axis=0)
        if kind == "pauses":  # breath holds: the motion frozen over a few 5-15 s spans
            for start in rng.uniform(0.0, time_s[-1], 4):
                hold = (time_s >= start) & (time_s < start + rng.uniform(5.0, 15.0))
                if hold.any():
                    motion[hold] = motion[np.argmax(hold)]
        if kind == "transient":
            motion += transient_excursions_mm(time_s, rng)
        if kind == "surges":
            motion += surges_mm(time_s, rng)
    markers = layout[None] + offset + motion[:, None, :]  # where the markers are
    truth = plan[None] + offset + motion[:, None, :]  # the pose applied to the plan, as the KIM truth files are
    pixels = geometry.project(markers, gantry[:, None])
    pixels = np.round(pixels + rng.normal(0.0, noise_px, pixels.shape))
    spikes = rng.random(pixels.shape[:2]) < 0.005
    throw = rng.uniform(5.0, 40.0, pixels.shape[:2]) * np.sign(rng.normal(size=pixels.shape[:2]))
    pixels[..., 1] += np.where(spikes, throw, 0.0)
    problem = Problem.from_detections(geometry, plan, pixels, time_s, gantry)
    return Arc(kind, problem, truth)


def causal_rms_mm(arc: Arc, settings: OnlineSettings) -> tuple[float, float]:
    """Causal and smoothed 3D RMS error (mm) of one arc."""
    estimator = replay_problem(arc.problem, settings)
    return tuple(
        float(np.sqrt(np.mean(np.sum((t.points_mm - arc.truth_mm) ** 2, axis=-1))))
        for t in (estimator.causal(), estimator.smoothed())
    )  # type: ignore[return-value]


def grid_study(arcs: int, grid: list[dict[str, Any]]) -> int:
    cases = [kim_like_arc(seed) for seed in range(arcs)]
    print(f"{arcs} simulated KIM-like arcs ({', '.join(sorted({c.kind for c in cases}))}); 3D RMS, mm")
    means = []
    for setting in grid:
        values = np.array([causal_rms_mm(c, OnlineSettings(**setting)) for c in cases])
        means.append(values[:, 0].mean())
        print(f"  {setting}: causal {values[:, 0].mean():.3f} (worst {values[:, 0].max():.3f}), "
              f"smoothed {values[:, 1].mean():.3f}", flush=True)  # fmt: skip
    best = int(np.argmin(means))
    print(f"best on the simulations: {grid[best]} (causal {means[best]:.3f} mm)")
    return 0


def image_arc_study(frames: int, scenarios: tuple[str, ...] = ("TM-0.3s", "TRM")) -> int:
    """Rendered arcs through detect and the estimator, frame by frame, against the retrospective solvers.

    Each scenario is rendered (DICOM, two 10 mm markers, the phantom anatomy, 0.3 s apart)
    and run through ``pm3opt track``'s path (read, identify, update); the retrospective
    columns solve the same detections at once (``solve_real_data``, translation-only and
    6-DoF). 3D RMS point error (mm) and RMS rotation error (deg) against the truth.
    """
    import tempfile
    from pathlib import Path

    from pm3opt.commands.track import replay_images
    from pm3opt.detect import detect_images
    from pm3opt.online import OnlineEstimator
    from pm3opt.simulate import simulate
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, Anatomy, write_image_arc
    from pm3opt.variants import solve_real_data

    print(f"image arcs ({frames} projections, 0.3 s apart, through detect): 3D RMS mm / RMS rotation deg")
    for name in scenarios:
        sim = simulate(name, n_frames=frames, interval_s=0.3, reference_mm=TWO_MARKER_REFERENCE_MM)
        p = sim.problem
        with tempfile.TemporaryDirectory() as tmp:
            write_image_arc(
                Path(tmp), sim.geometry, sim.truth_points_mm, p.time_s, p.gantry_deg, frame=p.frame,
                rotations=sim.truth_rotations, image_format="dicom", anatomy=Anatomy.phantom(0),
            )  # fmt: skip
            rows = {}
            for six_dof in (False, True):
                estimator = OnlineEstimator(p.reference_mm, OnlineSettings(**CHOSEN, six_dof=six_dof),
                                            geometry=sim.geometry)  # fmt: skip
                replay_images(estimator, Path(tmp), lambda message: None)
                tag = "6DoF" if six_dof else "T"
                rows[f"causal {tag}"] = (estimator.causal().points_mm, estimator.causal().rotations)
                rows[f"smoothed {tag}"] = (estimator.smoothed().points_mm, estimator.smoothed().rotations)
            run = detect_images(tmp, sim.geometry, p.reference_mm)
        problem = Problem.from_detections(sim.geometry, p.reference_mm, run.pixels, run.time_s, run.gantry_deg)
        for six_dof in (False, True):
            result = solve_real_data(problem, six_dof=six_dof)
            rows[f"retrospective {'6DoF' if six_dof else 'T'}"] = (result.points_mm, result.rotations)
        cells = []
        for label, (points, rotations) in rows.items():
            mm = float(np.sqrt(np.mean(np.sum((points - sim.truth_points_mm) ** 2, axis=-1))))
            cos = (np.einsum("kab,kab->k", rotations, sim.truth_rotations) - 1.0) / 2.0
            deg = float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) ** 2)))
            cells.append(f"{label} {mm:.3f} / {deg:.3f}")
        print(f"  {name}: " + "; ".join(cells), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", action="store_true", help="compare the settings of GRID")
    parser.add_argument("--arcs", type=int, default=ARCS, help=f"simulated arcs (default {ARCS})")
    parser.add_argument("--setting", default="{}", help="JSON of OnlineSettings fields over the chosen setting")
    parser.add_argument("--stage", type=int, choices=range(1, 10), default=1, help="--grid: GRID or GRID_<stage>")
    parser.add_argument("--images", type=int, default=0, metavar="N", help="image arcs of N projections")
    args = parser.parse_args(argv)
    if args.images:
        return image_arc_study(args.images)
    if args.grid:
        stages = {1: GRID, 2: GRID_2, 3: GRID_3, 4: GRID_4, 5: GRID_5, 6: GRID_6, 7: GRID_7, 8: GRID_8, 9: GRID_9}
        return grid_study(args.arcs, stages[args.stage])
    cases = [kim_like_arc(seed) for seed in range(args.arcs)]
    chosen = {**CHOSEN, **json.loads(args.setting)}
    values = np.array([causal_rms_mm(c, OnlineSettings(**chosen)) for c in cases])
    for c, (ca, sm) in zip(cases, values):
        print(f"  {c.kind:9s} causal {ca:.3f} smoothed {sm:.3f}")
    print(f"setting {chosen}: causal {values[:, 0].mean():.3f}, smoothed {values[:, 1].mean():.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
