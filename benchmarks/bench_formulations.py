"""Cross-check and timing figures of the formulations (issue 2's acceptance).

Three parts, each printing a table (run from the repository root):

``python benchmarks/bench_formulations.py qp``
    The cvxpy QP Y-step against the closed form on every paper scenario, noise-free and
    at the four noise levels, under both readings of the paper's weights, and on 20
    random problems with missing detections (half of them with random optional weights).
    Poses are the truth perturbed by ~1.5 deg and ~0.5 mm per frame. Prints the largest
    point distance (mm) and relative objective difference per group.

``python benchmarks/bench_formulations.py ipopt [--readings ...]``
    IPOPT started from the production result and from translation-only PM3, against the
    production alternation (``tol`` 5e-7, at most 20000 iterations), on every paper
    scenario and noise level. ``rel`` is ``(F_ipopt - F_production) / F_production``:
    negative means IPOPT found a lower objective.

``python benchmarks/bench_formulations.py time``
    Wall-clock seconds of the production solve, the QP-based alternation and IPOPT on the
    same problems (N = 40 and N = 400, :data:`TIMED`) and their ratios to the production
    solve, measured side by side in one run (``setup`` is the part of IPOPT's time spent
    building the casadi NLP and its exact Hessian); also one Y-step, closed form against
    the QP.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from formulations.ipopt_joint import solve_ipopt
from formulations.qp_ystep import QPYStep, solve_qp_alternation
from pm3opt.alternation import solve_alternation
from pm3opt.problem import WEIGHT_READINGS, Problem, objective
from pm3opt.simulate import PAPER_NOISE_MM, SCENARIOS, simulate
from pm3opt.ystep import YStep

NOISES = (0.0, *PAPER_NOISE_MM)
READINGS: dict[str, dict[str, float]] = {
    **WEIGHT_READINGS,
    "moderate": {"temporal_weight": 0.1, "rigid_weight": 1.0},
}


def perturbed_poses(sim: Any, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = sim.problem.n_frames
    turn = Rotation.from_rotvec(rng.normal(0, np.radians(1.5), (n, 3))).as_matrix()
    return turn @ sim.truth_rotations, sim.truth_translations_mm + rng.normal(0, 0.5, (n, 3))


def qp_gap(problem: Problem, rotations: np.ndarray, translations: np.ndarray) -> tuple[float, float]:
    """Largest point distance (mm) and relative objective difference, QP against closed form."""
    qp = QPYStep(problem)
    y_qp = qp.solve(rotations, translations)
    y_cf = YStep(problem).solve(rotations, translations)
    f_cf = objective(problem, y_cf, rotations, translations)
    assert qp.objective_value is not None
    return float(np.max(np.linalg.norm(y_qp - y_cf, axis=-1))), abs(qp.objective_value - f_cf) / abs(f_cf)


def part_qp() -> None:
    print("QP Y-step (cvxpy + Clarabel) against the closed-form Y-step")
    print(f"{'group':34s} {'problems':>8s} {'max |dy| mm':>12s} {'max rel dF':>11s}")
    worst = (0.0, 0.0)
    for reading in ("paper-rigid", "paper-temporal"):
        for name in SCENARIOS:
            gaps = []
            for noise in NOISES:
                sim = simulate(name, noise_mm=noise, seed=7, **WEIGHT_READINGS[reading])
                gaps.append(qp_gap(sim.problem, *perturbed_poses(sim, 0)))
            dy, df = np.max(gaps, axis=0)
            worst = (max(worst[0], dy), max(worst[1], df))
            print(f"{name + ' / ' + reading:34s} {len(gaps):8d} {dy:12.2e} {df:11.2e}")
    gaps = []
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        name = list(SCENARIOS)[seed % len(SCENARIOS)]
        sim = simulate(
            name, noise_mm=float(rng.choice(PAPER_NOISE_MM)), seed=seed, n_frames=int(rng.integers(5, 60)),
            missing_fraction=float(rng.uniform(0.05, 0.5)), temporal_weight=float(10 ** rng.uniform(-6, 0)),
            rigid_weight=float(10 ** rng.uniform(-6, 0)),
        )  # fmt: skip
        problem = sim.problem
        if seed % 2:
            problem = problem.with_options(
                data_weights=rng.uniform(0.5, 2.0, problem.mask.shape),
                interval_weights=rng.uniform(0.5, 2.0, problem.n_frames - 1),
                temporal_axis_weights=np.array([1.0, 0.5, 2.0]),
            )
        gaps.append(qp_gap(problem, *perturbed_poses(sim, seed)))
    dy, df = np.max(gaps, axis=0)
    worst = (max(worst[0], dy), max(worst[1], df))
    print(f"{'20 random, missing detections':34s} {len(gaps):8d} {dy:12.2e} {df:11.2e}")
    print(f"{'worst of all':34s} {'':8s} {worst[0]:12.2e} {worst[1]:11.2e}")


def part_ipopt(readings: list[str], noises: tuple[float, ...]) -> None:
    print("IPOPT (casadi, exact Hessian) against the production alternation (tol 5e-7, <= 20000 iterations)")
    header = (
        f"{'scenario':8s} {'reading':15s} {'noise':>5s} {'prod status':>14s} {'iter':>6s} {'F prod':>13s} "
        f"{'rel warm':>10s} {'rel pm3':>10s} {'|dy| pm3 mm':>11s} {'warm-pm3':>9s} {'ipopt it':>8s}"
    )
    print(header)
    for reading in readings:
        for name in SCENARIOS:
            for noise in noises:
                sim = simulate(name, noise_mm=noise, seed=1, **READINGS[reading])
                production = solve_alternation(sim.problem, track_objective=False)
                warm = solve_ipopt(sim.problem, initial=production)
                cold = solve_ipopt(sim.problem)
                f = production.objective
                dy = float(np.max(np.linalg.norm(cold.points_mm - production.points_mm, axis=-1)))
                flags = "" if warm.converged and cold.converged else f" ({warm.status}/{cold.status})"
                print(
                    f"{name:8s} {reading:15s} {noise:5.3g} {production.status:>14s} {production.iterations:6d} "
                    f"{f:13.6e} {(warm.objective - f) / f:10.2e} {(cold.objective - f) / f:10.2e} {dy:11.2e} "
                    f"{(warm.objective - cold.objective) / f:9.1e} {warm.iterations:3d}/{cold.iterations:<4d}{flags}"
                )


def timed(run: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    best, out = np.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        out = run()
        best = min(best, time.perf_counter() - start)
    return best, out


#: Timed problems: (label, scenario, frames or None, readings). Only settings where the
#: production alternation converges within its cap: the QP-based alternation runs the same
#: iterations at the cost of one Clarabel solve each.
TIMED = (
    ("TRM, N=40", "TRM", None, ("paper-temporal", "moderate")),
    ("TRM, N=400 (3 s)", "TRM", 400, ("paper-temporal", "moderate")),
    ("TM-0.3s, N=400", "TM-0.3s", None, ("paper-temporal",)),
)


def part_time(repeat: int) -> None:
    print(f"Seconds (best of {repeat}), production alternation vs QP alternation vs IPOPT, one run side by side")
    print(
        f"{'problem':18s} {'reading':15s} {'prod s':>8s} {'it':>4s} {'qp s':>8s} {'it':>4s} {'ipopt s':>8s} "
        f"{'setup':>6s} {'it':>3s} {'qp/prod':>8s} {'ipopt/prod':>10s} {'F_ipopt/F_prod-1':>16s}"
    )
    for label, name, frames, readings in TIMED:
        for reading in readings:
            sim = simulate(name, noise_mm=0.44, seed=5, n_frames=frames, **READINGS[reading])
            p = sim.problem
            t_prod, prod = timed(lambda p=p: solve_alternation(p, track_objective=False), repeat)
            t_qp, qp = timed(lambda p=p: solve_qp_alternation(p), repeat)
            t_ip, ip = timed(lambda p=p: solve_ipopt(p), repeat)
            print(
                f"{label:18s} {reading:15s} {t_prod:8.3f} {prod.iterations:4d} {t_qp:8.3f} {qp.iterations:4d} "
                f"{t_ip:8.3f} {ip.info['setup_seconds']:6.2f} {ip.iterations:3d} {t_qp / t_prod:8.1f} "
                f"{t_ip / t_prod:10.1f} {ip.objective / prod.objective - 1:16.2e}"
            )
    print("One Y-step for fixed poses (best of 20 solves, QP compiled once beforehand)")
    print(f"{'problem':18s} {'closed s':>10s} {'QP s':>10s} {'QP/closed':>10s}")
    for label, name, frames, _ in TIMED:
        sim = simulate(name, noise_mm=0.44, seed=5, n_frames=frames, **READINGS["moderate"])
        rotations, translations = perturbed_poses(sim, 0)
        closed = YStep(sim.problem)
        qp = QPYStep(sim.problem)
        qp.solve(rotations, translations)
        t_cf, _ = timed(lambda c=closed, r=rotations, t=translations: c.solve(r, t), 20)
        t_qp, _ = timed(lambda q=qp, r=rotations, t=translations: q.solve(r, t), 20)
        print(f"{label:18s} {t_cf:10.2e} {t_qp:10.2e} {t_qp / t_cf:10.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("part", choices=["qp", "ipopt", "time", "all"])
    parser.add_argument("--readings", nargs="+", choices=sorted(READINGS), default=sorted(READINGS))
    parser.add_argument("--noises", nargs="+", type=float, default=list(NOISES), help="2D noise levels, mm")
    parser.add_argument("--repeat", type=int, default=2, help="timing repetitions (best is reported)")
    args = parser.parse_args()
    if args.part in ("qp", "all"):
        part_qp()
    if args.part in ("ipopt", "all"):
        part_ipopt(args.readings, tuple(args.noises))
    if args.part in ("time", "all"):
        part_time(args.repeat)


if __name__ == "__main__":
    main()
