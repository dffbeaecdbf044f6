"""Validation study on real KIM phantom data: our formulations against KIM and the robot truth.

For every case of the converted KIM-QA data (``kim-qa/varian/<case>/``: contract files,
KIM's own estimate ``kim_trajectory.csv`` and the robot truth ``robot_truth.csv``), run

- translation-only PM3 (its own temporal weight, 1.0);
- 6-DoF PM3 under both readings of the paper's weights (``paper-temporal`` by the
  alternation; ``paper-rigid`` by the fast solver when it is available, else by the
  alternation with an iteration cap, flagged);
- each formulation variant of :mod:`pm3opt.variants` alone, on translation-only PM3;
- the recommended setting :data:`pm3opt.variants.REAL_DATA_SETTING` (translation-only)
  and the same setting in 6-DoF;

- the causal estimator of :mod:`pm3opt.online` (our estimate at each frame from the
  frames up to it, as KIM's own is), its fixed-lag and its whole-arc smoothed
  trajectories, at its default setting, which was chosen on simulated KIM-like arcs
  (``benchmarks/online_study.py --grid``), not on these cases; with ``--loo`` also with
  the setting chosen by leave-one-out over the same grid (for each case, the grid setting
  with the lowest mean causal error on the other cases);

and print the 3D RMS error (mm, over points and frames) against the robot truth, with
the per-axis mean error removed on the offset-flagged cases (README of the data:
``Erratic``, ``Large_SI_AP``, ``Transient``). ``Dyn_Large_SI`` duplicates ``Large_SI``
and is left out. One setting for all cases; nothing is tuned per case.

``--simulated`` also prints the same settings on the paper's simulated scenarios.

Usage (from the repository root)::

    python benchmarks/kim_validation.py [--data ../shared/data/kim-qa] [--simulated]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pm3opt import variants as V
from pm3opt.alternation import solve_alternation
from pm3opt.errors import InputError
from pm3opt.io import read_detections, read_trajectory
from pm3opt.pm3 import solve_pm3
from pm3opt.problem import WEIGHT_READINGS, Problem
from pm3opt.result import Result
from pm3opt.solvers import get_solver, solver_names

#: Cases with the constant phantom placement offset: compared with the bias removed.
OFFSET_CASES = ("Erratic", "Large_SI_AP", "Transient")
#: Same acquisition as Large_SI.
DUPLICATE_CASES = ("Dyn_Large_SI",)
#: The second round's default of the causal estimator (the stationary term without its robust loss).
ROUND_2: dict[str, Any] = {"robust_model": None}
#: Settings of the causal estimator among which leave-one-out chooses (those of online_study.py --grid).
CAUSAL_GRID: list[dict[str, float]] = [
    {"perspective_depth": f, "model_perspective_depth": f, "min_std_mm": s, "motion_time_s": t}
    for f in (0.1, 0.3, 1.0) for s in (0.3, 0.5) for t in (1.0, 3.0)
]  # fmt: skip


@dataclass(frozen=True)
class Case:
    """One converted KIM case: problem, KIM's estimate, truth, correlation (N, n)."""

    name: str
    problem: Problem
    kim_mm: np.ndarray
    truth_mm: np.ndarray
    correlation: np.ndarray

    @property
    def offset(self) -> bool:
        return self.name in OFFSET_CASES


def load_case(folder: Path) -> Case:
    """Read one case folder."""
    problem = Problem.from_files(folder / "geometry.toml", folder / "reference.csv", folder / "detections.csv")
    det = read_detections(folder / "detections.csv", problem.n_points)
    kim = read_trajectory(folder / "kim_trajectory.csv")
    truth = read_trajectory(folder / "robot_truth.csv")
    for name, table in (("kim_trajectory.csv", kim), ("robot_truth.csv", truth)):
        if not np.array_equal(table.frame, problem.frame):
            raise InputError(f"{folder / name}: frames differ from detections.csv")
    corr = det.extra.get("correlation", np.full(problem.mask.shape, np.nan))
    return Case(folder.name, problem, kim.points_mm, truth.points_mm, corr)


def rms_3d_mm(estimate_mm: np.ndarray, truth_mm: np.ndarray, remove_bias: bool) -> float:
    """3D RMS over points and frames; with ``remove_bias`` the per-axis mean error is subtracted."""
    err = (estimate_mm - truth_mm).reshape(-1, 3)
    if remove_bias:
        err = err - err.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def paper_rigid_solver() -> tuple[str, Callable[[Problem], Result]]:
    """The fast solver if registered (or importable), else the capped alternation."""
    if "fast" in solver_names():
        return "fast", get_solver("fast")
    try:
        from pm3opt.fast import solve_fast
    except ImportError:
        return "alternation (cap 2000)", lambda p: solve_alternation(p, max_iterations=2000, track_objective=False)
    return "fast", solve_fast


def methods(corr: np.ndarray) -> dict[str, Callable[[Problem], Result]]:
    """Every column of the table (except KIM), by label."""
    rigid_name, rigid = paper_rigid_solver()
    setting = V.REAL_DATA_SETTING
    return {
        "PM3": lambda p: solve_pm3(p),
        "6DoF temporal": lambda p: solve_alternation(p.with_options(**WEIGHT_READINGS["paper-temporal"])),
        f"6DoF rigid [{rigid_name}]": lambda p: rigid(p.with_options(**WEIGHT_READINGS["paper-rigid"])),
        "PM3 si-weak": lambda p: solve_pm3(V.si_weak_temporal(p, 0.1)),
        "PM3 time-aware": lambda p: solve_pm3(V.time_aware_intervals(p)),
        "PM3 corr>=0.5": lambda p: solve_pm3(V.correlation_weights(p, corr, threshold=0.5)),
        "PM3 cauchy": lambda p: V.robust_reweighting(
            p, solve_pm3, loss="cauchy", iterations=setting["robust_iterations"]
        ),
        "PM3 prior": lambda p: V.solve_motion_prior(p.with_weights(temporal_weight=0.0), six_dof=False),
        "best (PM3)": lambda p: V.solve_real_data(p),
        "best 6DoF": lambda p: V.solve_real_data(p, six_dof=True),
    }


def causal_errors(case: Case, settings: list[dict[str, float]]) -> np.ndarray:
    """Causal, fixed-lag and smoothed 3D RMS (mm) of each setting, shape (len(settings), 3)."""
    from pm3opt.online import OnlineSettings, replay_problem

    values = []
    for setting in settings:
        estimator = replay_problem(case.problem, OnlineSettings(**setting))
        values.append([rms_3d_mm(t.points_mm, case.truth_mm, case.offset)
                       for t in (estimator.causal(), estimator.lagged(), estimator.smoothed())])  # fmt: skip
    return np.array(values)


def leave_one_out(errors: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """Per case, the errors (3,) of the grid setting best on the other cases' causal mean; and its index."""
    chosen = []
    for j in range(errors.shape[0]):
        others = np.delete(errors[:, :, 0], j, axis=0).mean(axis=0)
        chosen.append(int(np.argmin(others)))
    return np.array([errors[j, g] for j, g in enumerate(chosen)]), chosen


def print_table(title: str, labels: list[str], rows: list[tuple[str, list[float]]], note: str) -> None:
    width = max(11, *(len(lbl) for lbl in labels))
    print(f"\n{title}")
    print(f"{'case':<28}" + "".join(f"{lbl:>{width + 1}}" for lbl in labels))
    for name, values in rows:
        print(f"{name:<28}" + "".join(f"{v:>{width + 1}.3f}" for v in values))
    print(note)


def real_data_study(data: Path, causal_only: bool = False, loo: bool = False) -> int:
    folder = data / "varian"
    if not folder.is_dir():
        raise InputError(f"{folder}: not found; give --data, the kim-qa folder")
    names = sorted(p.name for p in folder.iterdir() if p.is_dir() and p.name not in DUPLICATE_CASES)
    rows: list[tuple[str, list[float]]] = []
    seconds: dict[str, float] = {}
    labels: list[str] = []
    online: list[np.ndarray] = []
    for name in names:
        case = load_case(folder / name)
        table = {} if causal_only else methods(case.correlation)
        labels = ["KIM", *table, "causal", "fixed-lag", "online smoothed", "causal, round 2"]
        values = [rms_3d_mm(case.kim_mm, case.truth_mm, case.offset)]
        for label, solve in table.items():
            start = time.perf_counter()
            result = solve(case.problem)
            seconds[label] = seconds.get(label, 0.0) + time.perf_counter() - start
            values.append(rms_3d_mm(result.points_mm, case.truth_mm, case.offset))
        start = time.perf_counter()
        values.extend(causal_errors(case, [{}])[0].tolist())
        values.append(float(causal_errors(case, [ROUND_2])[0, 0]))
        seconds["online"] = seconds.get("online", 0.0) + time.perf_counter() - start
        if loo:
            online.append(causal_errors(case, CAUSAL_GRID))
        rows.append((name + (" ‡" if case.offset else ""), values))
        print(f"  {name}: {case.problem.n_frames} frames done", file=sys.stderr, flush=True)
    chosen: list[int] = []
    if loo:
        by_loo, chosen = leave_one_out(np.array(online))
        labels.append("causal (LOO)")
        rows = [(n, [*v, float(by_loo[j, 0])]) for j, (n, v) in enumerate(rows)]
    array = np.array([v for _, v in rows])
    plain = np.array([not n.endswith("‡") for n, _ in rows])
    rows.append(("mean, all 9", array.mean(axis=0).tolist()))
    rows.append(("mean, not offset-flagged", array[plain].mean(axis=0).tolist()))
    print_table(
        "3D RMS error vs robot truth, mm (‡: offset-flagged, per-axis mean error removed)",
        labels, rows,
        "time, s (all cases): " + ", ".join(f"{k} {v:.1f}" for k, v in seconds.items()),
    )  # fmt: skip
    compared = ("best (PM3)", "causal", "causal (LOO)", "online smoothed", "causal, round 2")
    for label in [lbl for lbl in labels[1:] if lbl in compared]:
        _print_wins(label, array[:, labels.index(label)], array[:, 0], [n for n, _ in rows[: len(names)]])
    if loo:
        print("leave-one-out choices: " + "; ".join(f"{n} {CAUSAL_GRID[g]}" for n, g in zip(names, chosen)))
    return 0


def _print_wins(label: str, ours: np.ndarray, kim: np.ndarray, names: list[str]) -> None:
    """How often, and by how much on the mean, a column beats KIM."""
    wins = ours < kim
    losses = [n for n, w in zip(names, wins) if not w]
    print(
        f"{label}: lower than KIM on {int(np.sum(wins))} of {len(wins)} cases (not on: {', '.join(losses) or 'none'}); "
        f"mean {ours.mean():.3f} mm = {ours.mean() / kim.mean():.3f} x KIM's {kim.mean():.3f} mm"
    )


#: Settings compared per frame by ``--early``: the first and second rounds' defaults and the present one.
EARLY_SETTINGS: dict[str, dict[str, Any]] = {
    "causal, first round": {**ROUND_2, "layout_std_mm": 0.0, "motion_time_s": 0.5},
    "causal, round 2": ROUND_2,
    "causal": {},
}
#: Time spans (s from the first logged frame) of the ``--early`` table.
EARLY_SPANS: tuple[tuple[float, float], ...] = ((0.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, np.inf))


def per_frame_rms_mm(estimate_mm: np.ndarray, truth_mm: np.ndarray, remove_bias: bool) -> np.ndarray:
    """3D RMS over the points of each frame, shape (N,) (bias removed over the whole case as :func:`rms_3d_mm`)."""
    err = estimate_mm - truth_mm
    if remove_bias:
        err = err - err.reshape(-1, 3).mean(axis=0)
    return np.asarray(np.sqrt(np.mean(np.sum(err**2, axis=-1), axis=-1)))


def early_frames_study(data: Path, figure: Path | None) -> int:
    """Where the causal error comes from: per case, the RMS over time spans from the first frame, and a figure."""
    from pm3opt.online import OnlineSettings, replay_problem

    folder = data / "varian"
    if not folder.is_dir():
        raise InputError(f"{folder}: not found; give --data, the kim-qa folder")
    names = sorted(p.name for p in folder.iterdir() if p.is_dir() and p.name not in DUPLICATE_CASES)
    curves = {}
    spans = "  ".join(f"[{lo:g}, {hi:g}) s" for lo, hi in EARLY_SPANS)
    print(f"3D RMS (mm) over spans from the first logged frame: {spans}; then the whole case")
    for name in names:
        case = load_case(folder / name)
        t = case.problem.time_s - case.problem.time_s[0]
        series = {"KIM": per_frame_rms_mm(case.kim_mm, case.truth_mm, case.offset)}
        for label, setting in EARLY_SETTINGS.items():
            traj = replay_problem(case.problem, OnlineSettings(**setting)).causal()
            series[label] = per_frame_rms_mm(traj.points_mm, case.truth_mm, case.offset)
        curves[name] = (t, series)
        for label, err in series.items():
            cells = [np.sqrt(np.mean(err[(t >= lo) & (t < hi)] ** 2)) for lo, hi in EARLY_SPANS]
            print(
                f"  {name:<28}{label:<32}" + "".join(f"{c:8.3f}" for c in cells) + f"  | {np.sqrt(np.mean(err**2)):.3f}"
            )
    if figure is not None:
        _early_figure(curves, figure)
        print(f"figure: {figure}")
    return 0


def _early_figure(curves: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 3, figsize=(12, 9), sharex=True)
    for ax, (name, (t, series)) in zip(axes.ravel(), curves.items()):
        for (label, err), colour in zip(series.items(), ("black", "tab:orange", "tab:blue")):
            ax.plot(t, err, color=colour, lw=1.0, label=label)
        ax.set_xlim(0.0, 30.0)
        ax.set_ylim(0.0, max(3.0, float(np.percentile(np.concatenate(list(series.values())), 99))))
        ax.set_title(name + (" (bias removed)" if name in OFFSET_CASES else ""), fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time from the first logged frame, s")
    for ax in axes[:, 0]:
        ax.set_ylabel("3D error per frame, mm")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Causal error in the first 30 s of each Varian case, against KIM's own estimate")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def online_result(problem: Problem, settings: object, kind: str) -> Result:
    """The causal or smoothed trajectory of :mod:`pm3opt.online` as a Result (points and rotations)."""
    from pm3opt.online import replay_problem

    estimator = replay_problem(problem, settings)  # type: ignore[arg-type]
    traj = estimator.causal() if kind == "causal" else estimator.smoothed()
    return Result(
        solver=f"online {kind}", points_mm=traj.points_mm, rotations=traj.rotations,
        translations_mm=traj.translations_mm, objective=float("nan"), objective_history=np.zeros(1),
        iterations=0, status="converged", converged=True, seconds=0.0,
    )  # fmt: skip


def simulated_study(seeds: int) -> int:
    from pm3opt.metrics import trajectory_errors
    from pm3opt.online import OnlineSettings
    from pm3opt.simulate import PAPER_NOISE_MM, SCENARIOS, simulate

    rigid_name, rigid = paper_rigid_solver()
    table: dict[str, Callable[[Problem], Result]] = {
        "PM3": lambda p: solve_pm3(p),
        "6DoF temporal": lambda p: solve_alternation(p.with_options(**WEIGHT_READINGS["paper-temporal"])),
        f"6DoF rigid [{rigid_name}]": lambda p: rigid(p.with_options(**WEIGHT_READINGS["paper-rigid"])),
        "best (PM3)": lambda p: V.solve_real_data(p),
        "best 6DoF": lambda p: V.solve_real_data(p, six_dof=True),
        "causal": lambda p: online_result(p, OnlineSettings(), "causal"),
        "online smoothed": lambda p: online_result(p, OnlineSettings(), "smoothed"),
        "causal 6DoF": lambda p: online_result(p, OnlineSettings(six_dof=True), "causal"),
        "smoothed 6DoF": lambda p: online_result(p, OnlineSettings(six_dof=True), "smoothed"),
    }
    labels = [f"{m} {q}" for m in table for q in ("mm", "deg")]
    rows: list[tuple[str, list[float]]] = []
    for scenario in SCENARIOS:
        for noise in (0.0, PAPER_NOISE_MM[1], PAPER_NOISE_MM[3]):
            values = np.zeros(len(labels))
            for seed in range(seeds):
                sim = simulate(scenario, noise_mm=noise, seed=seed)
                for j, solve in enumerate(table.values()):
                    result = solve(sim.problem)
                    values[2 * j] += trajectory_errors(result.points_mm, sim.truth_points_mm)["rms_3d_mm"]
                    cos = (np.einsum("kab,kab->k", result.rotations, sim.truth_rotations) - 1.0) / 2.0
                    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
                    values[2 * j + 1] += float(np.sqrt(np.mean(angle**2)))
            rows.append((f"{scenario} σ={noise:g}", (values / seeds).tolist()))
    print_table(
        "Simulated paper scenarios: 3D RMS point error (mm) and RMS rotation-angle error (deg), "
        f"mean of {seeds} seed(s)",
        labels, rows, "",
    )  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "kim-qa"
    parser.add_argument("--data", type=Path, default=default, help="the kim-qa folder (default ../shared/data/kim-qa)")
    parser.add_argument("--simulated", action="store_true", help="also run the simulated paper scenarios")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per simulated scenario (default 3)")
    parser.add_argument("--no-real", action="store_true", help="skip the real-data study")
    parser.add_argument("--causal-only", action="store_true", help="real data: only KIM and the online estimator")
    parser.add_argument("--loo", action="store_true", help="real data: also the causal setting chosen by leave-one-out")
    parser.add_argument("--early", action="store_true", help="real data: only the causal error over time spans")
    parser.add_argument("--figure", type=Path, default=None, help="--early: write the per-frame figure (PNG) here")
    args = parser.parse_args(argv)
    try:
        if args.early:
            return early_frames_study(args.data, args.figure)
        if not args.no_real:
            real_data_study(args.data, args.causal_only, args.loo)
        if args.simulated:
            simulated_study(args.seeds)
    except InputError as exc:
        print(f"kim_validation: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
