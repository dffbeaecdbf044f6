"""Speed of the production solve (the paper's alternation) at N = 40, 400 and 4000 frames.

Prints, per N and weight reading: time per iteration (median of repeated fixed-length
runs, objective tracking on, as `pm3opt reconstruct` runs it), iterations to the
paper's stopping rule, and the total time of the solve. Goal: time per iteration linear
in N and <= 100 us at N = 40.

    python benchmarks/bench_core.py            # all N, full solves (capped, see --max-iterations)
    python benchmarks/bench_core.py --quick    # fewer repeats, full solves only for N = 40
"""

from __future__ import annotations

import argparse
import statistics

from pm3opt import WEIGHT_READINGS, solve_alternation
from pm3opt.simulate import simulate


def per_iteration_seconds(problem, iterations: int, repeats: int, track_objective: bool = True) -> float:
    """Median over repeats of (time of a long run - time of a 1-iteration run) / extra iterations.

    The problem must not reach an exact fixed point within `iterations` (the paper-rigid
    reading never does), so the runs do the iterations asked for.
    """
    samples = []
    for _ in range(repeats):
        short = solve_alternation(problem, max_iterations=1, tol=1e-300, track_objective=track_objective)
        long = solve_alternation(problem, max_iterations=iterations + 1, tol=1e-300, track_objective=track_objective)
        assert long.iterations == iterations + 1, "reached a fixed point: pick another problem"
        samples.append((long.seconds - short.seconds) / iterations)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--max-iterations", type=int, default=20000)
    args = parser.parse_args()
    sizes = (40, 400, 4000)
    repeats = 3 if args.quick else 7
    print("time per iteration (TRM, noise 0.388 mm, paper-rigid weights; the cost does not depend on the weights)")
    print(f"{'N':>5} {'us/iter':>9} {'us/iter/frame':>14} {'us/iter untracked':>18}")
    base = None
    for n in sizes:
        sim = simulate("TRM", n_frames=n, noise_mm=0.388, seed=1, **WEIGHT_READINGS["paper-rigid"])
        iters = 400 if n < 4000 else 40
        tracked = per_iteration_seconds(sim.problem, iters, repeats)
        untracked = per_iteration_seconds(sim.problem, iters, repeats, track_objective=False)
        base = base or tracked
        print(f"{n:>5} {tracked * 1e6:>9.1f} {tracked / n * 1e6:>14.3f} {untracked * 1e6:>18.1f}")
    print()
    print("full production solves (paper's stopping rule, epsilon = 5e-7)")
    print(f"{'N':>5} {'weights':>15} {'iterations':>10} {'status':>15} {'total s':>8}")
    for n in sizes:
        for reading, weights in WEIGHT_READINGS.items():
            sim = simulate("TRM", n_frames=n, noise_mm=0.388, seed=1, **weights)
            if args.quick and n > 40:
                total, iterations, status = float("nan"), 0, "skipped"
            else:
                cap = args.max_iterations if n < 4000 else min(args.max_iterations, 2000)
                result = solve_alternation(sim.problem, max_iterations=cap)
                total, iterations, status = result.seconds, result.iterations, result.status
            print(f"{n:>5} {reading:>15} {iterations:>10} {status:>15} {total:>8.3f}")


if __name__ == "__main__":
    main()
