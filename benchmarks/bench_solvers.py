"""The fast exact solver against the alternation and IPOPT (issue 6's acceptance figures).

Two parts, each printing a table (run from the repository root):

``python benchmarks/bench_solvers.py accuracy [--noise 0,0.388] [--readings ...]``
    Every paper scenario (40 projections; TM-0.3s has 400), noise-free and noisy, under
    both readings of the paper's weights: the final objective of the fast solver, of
    IPOPT (tol 1e-12, exact Hessian) and of the paper's alternation (tol 5e-7, at most
    20000 iterations), all from translation-only PM3. ``rel_ipopt`` is
    ``(F_fast - F_ipopt) / F_ipopt`` (the goal: <= 1e-9, negative is lower) and
    ``rel_alt`` is ``(F_fast - F_alt) / F_alt``. ``default?`` says whether the fast solver
    is both faster than the alternation and at least as good (``F_fast <= F_alt (1 +
    1e-12)``, equal up to rounding or lower) on that case.

``python benchmarks/bench_solvers.py scaling [--frames 40,400,4000] [--banded]``
    The TRM scenario with 0.388 mm noise at N = 40, 400 and 4000 projections (3 s apart),
    under both readings: time and iterations of the alternation, the fast solver (block
    cyclic reduction, its default; ``--banded`` adds it with LAPACK's banded Cholesky)
    and IPOPT, measured side by side in one run, with the ratio of each time to the fast
    solver's (``x fast``) and the time per frame (linear growth: a flat column). Runs up
    to 400 frames are repeated three times and the median is printed, for every solver
    alike.

Timings are wall-clock seconds of the whole solve (set-up included; IPOPT's includes
building the casadi expression graph, shown separately as ``setup``). On a shared
machine they are noisy; quote the ratios of one run.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from formulations.ipopt_joint import solve_ipopt
from pm3opt.alternation import solve_alternation
from pm3opt.fast import solve_fast
from pm3opt.problem import WEIGHT_READINGS, Problem
from pm3opt.result import Result
from pm3opt.simulate import SCENARIOS, simulate

#: "As good as" the alternation: not higher than its objective beyond rounding.
ROUNDING = 1e-12
#: The acceptance tolerance against IPOPT.
IPOPT_GOAL = 1e-9


def run(solver: Callable[..., Result], problem: Problem, repeat: int = 1, **options: Any) -> Result:
    """The result of ``repeat`` runs whose time is the median."""
    results = [solver(problem, **options) for _ in range(repeat)]
    results.sort(key=lambda r: r.seconds)
    return results[len(results) // 2]


def alternation(problem: Problem) -> Result:
    return solve_alternation(problem, track_objective=False)


def fast_banded(problem: Problem) -> Result:
    return solve_fast(problem, linear_solver="banded")


def accuracy(args: argparse.Namespace) -> None:
    noises = [float(v) for v in args.noise.split(",")]
    print(
        f"{'reading':15s} {'scenario':8s} {'noise':>5s} {'N':>4s} {'F_fast':>15s} {'rel_ipopt':>10s} "
        f"{'rel_alt':>10s} {'fast it':>7s} {'fast ms':>8s} {'alt it':>6s} {'alt ms':>9s} {'ipopt it':>8s} "
        f"{'ipopt ms':>9s} {'goal':>5s} {'default?':>8s}"
    )
    worst, all_default, count = -np.inf, True, 0
    for reading in args.readings:
        w_t, w_r = (WEIGHT_READINGS[reading][key] for key in ("temporal_weight", "rigid_weight"))
        for name in SCENARIOS:
            for noise in noises:
                problem = simulate(name, noise_mm=noise, seed=args.seed, temporal_weight=w_t, rigid_weight=w_r).problem
                fast = solve_fast(problem)
                reference = solve_ipopt(problem)
                alt = alternation(problem)
                rel_ipopt = (fast.objective - reference.objective) / reference.objective
                rel_alt = (fast.objective - alt.objective) / alt.objective
                goal = rel_ipopt <= IPOPT_GOAL and fast.converged and reference.converged
                default = fast.seconds < alt.seconds and rel_alt <= ROUNDING
                worst = max(worst, rel_ipopt)
                all_default &= default
                count += 1
                print(
                    f"{reading:15s} {name:8s} {noise:5.3f} {problem.n_frames:4d} {fast.objective:15.9e} "
                    f"{rel_ipopt:+10.2e} {rel_alt:+10.2e} {fast.iterations:7d} {1e3 * fast.seconds:8.1f} "
                    f"{alt.iterations:6d} {1e3 * alt.seconds:9.1f} {reference.iterations:8d} "
                    f"{1e3 * reference.seconds:9.1f} {'ok' if goal else 'FAIL':>5s} {'yes' if default else 'no':>8s}",
                    flush=True,
                )
    print(
        f"{count} cases; largest (F_fast - F_ipopt) / F_ipopt = {worst:+.2e} (goal <= {IPOPT_GOAL:g}); "
        f"faster than the alternation and at least as good on every case: {'yes' if all_default else 'no'}"
    )


def scaling(args: argparse.Namespace) -> None:
    frames = [int(v) for v in args.frames.split(",")]
    solvers: list[tuple[str, Callable[..., Result]]] = [
        ("alternation", alternation),
        ("fast", solve_fast),
        *([("fast banded", fast_banded)] if args.banded else []),
        ("ipopt", solve_ipopt),
    ]
    for reading in args.readings:
        print(f"\nTRM, noise 0.388 mm, weights {reading}")
        print(
            f"{'N':>5s} {'solver':12s} {'iter':>6s} {'seconds':>9s} {'setup s':>8s} {'us/frame':>9s} "
            f"{'objective':>16s} {'rel_ipopt':>10s} {'x fast':>8s} {'status':>16s}"
        )
        fast_per_frame = []
        for n_frames in frames:
            w_t, w_r = (WEIGHT_READINGS[reading][key] for key in ("temporal_weight", "rigid_weight"))
            problem = simulate(
                "TRM", noise_mm=0.388, seed=args.seed, n_frames=n_frames, temporal_weight=w_t, rigid_weight=w_r
            ).problem
            repeat = 3 if n_frames <= 400 else 1
            results = {label: run(solver, problem, repeat) for label, solver in solvers}
            f_ipopt = results["ipopt"].objective
            t_fast = results["fast"].seconds
            fast_per_frame.append(t_fast / n_frames)
            for label, res in results.items():
                setup = res.info.get("setup_seconds")
                print(
                    f"{n_frames:5d} {label:12s} {res.iterations:6d} {res.seconds:9.4f} "
                    f"{'' if setup is None else f'{setup:8.3f}':>8s} {1e6 * res.seconds / n_frames:9.1f} "
                    f"{res.objective:16.10e} {(res.objective - f_ipopt) / f_ipopt:+10.2e} "
                    f"{res.seconds / t_fast:8.1f} {res.status:>16s}",
                    flush=True,
                )
        times = [per_frame * n for per_frame, n in zip(fast_per_frame, frames)]
        growth = ", ".join(
            f"N {frames[i]} -> {frames[i + 1]}: time x{times[i + 1] / times[i]:.1f}" for i in range(len(frames) - 1)
        )
        print(f"fast solver growth ({reading}): {growth}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("part", choices=["accuracy", "scaling", "all"])
    parser.add_argument("--readings", nargs="+", default=sorted(WEIGHT_READINGS), choices=sorted(WEIGHT_READINGS))
    parser.add_argument("--noise", default="0,0.388", help="noise levels (mm) of the accuracy part")
    parser.add_argument("--frames", default="40,400,4000", help="numbers of projections of the scaling part")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--banded", action="store_true", help="scaling part: also the fast solver with LAPACK's banded Cholesky"
    )
    args = parser.parse_args()
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
        f"load average {os.getloadavg()[0]:.1f}, {time.strftime('%Y-%m-%d %H:%M:%S')}"
    )
    if args.part in ("accuracy", "all"):
        accuracy(args)
    if args.part in ("scaling", "all"):
        scaling(args)


if __name__ == "__main__":
    main()
