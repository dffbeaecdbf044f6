"""Speed of the statistical model (issue 15, item 5): the fast solver on the final problem against IPOPT.

On a simulated TRM arc of N = 60 projections (2D noise 0.388 mm, 3 s apart; seeds 0..R-1):

- the whole statistical model (:func:`pm3opt.statistical.fit_model`: outer rounds of estimation and
  solving, per-frame covariances) in milliseconds;
- on its final fixed-weight problem, the fast solver from the translation-only PM3 start
  (the cold start a cross-check uses) and IPOPT (casadi build + solve, same start): time
  of each, their ratio measured side by side in the same run, and the relative difference
  of the objectives they reach.

Medians over the repetitions are printed. No timed assertion anywhere: this prints figures.

Usage (from the repository root)::

    python benchmarks/bench_model.py [--frames 60] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from pm3opt.fast import solve_fast
from pm3opt.simulate import simulate
from pm3opt.statistical import fit_model


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--noise-mm", type=float, default=0.388)
    args = parser.parse_args(argv)
    from formulations.ipopt_joint import solve_ipopt

    fit_ms, fast_ms, ipopt_ms, rel, fast_obj = [], [], [], [], []
    fit_model(simulate("TRM", noise_mm=args.noise_mm, seed=99, n_frames=args.frames).problem, "statistical")  # warm
    for seed in range(args.repeats):
        problem = simulate("TRM", noise_mm=args.noise_mm, seed=seed, n_frames=args.frames).problem
        start = time.perf_counter()
        fit = fit_model(problem, "statistical")
        fit_ms.append(1e3 * (time.perf_counter() - start))
        final = fit.problem
        start = time.perf_counter()
        fast = solve_fast(final)
        fast_ms.append(1e3 * (time.perf_counter() - start))
        start = time.perf_counter()
        ipopt = solve_ipopt(final)
        ipopt_ms.append(1e3 * (time.perf_counter() - start))
        rel.append(abs(fast.objective - ipopt.objective) / abs(ipopt.objective))
        fast_obj.append((fast.objective, ipopt.objective, fit.solution.objective, ipopt.status, fast.status))
    med = statistics.median
    print(f"statistical model, TRM, N = {args.frames}, 2D noise {args.noise_mm} mm, {args.repeats} seeds (medians)")
    print(f"  whole model (outer rounds, covariances):   {med(fit_ms):8.1f} ms   (max {max(fit_ms):.1f})")
    print(f"  fast solver on the final problem (PM3 start): {med(fast_ms):6.1f} ms   (max {max(fast_ms):.1f})")
    print(f"  IPOPT build + solve, same problem and start:   {med(ipopt_ms):6.1f} ms")
    print(f"  IPOPT / fast time ratio (side by side):        {med([i / f for i, f in zip(ipopt_ms, fast_ms)]):6.0f}x")
    print(f"  |F_fast - F_ipopt| / F_ipopt: median {med(rel):.2e}, max {max(rel):.2e}")
    for seed, (f, i, m, status_i, status_f) in enumerate(fast_obj):
        print(f"    seed {seed}: fast {f:.12g} ({status_f}), ipopt {i:.12g} ({status_i}), model's own {m:.12g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
