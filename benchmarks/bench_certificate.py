"""Timings of the global-optimality tools: building Q, one certificate, polishing, the SDP bound per N.

Goal (issue 3): one certificate at N = 40 in under 1 s. The SDP bound is timed on the
problem cut to its first N frames, for each N given.

Run::

    python benchmarks/bench_certificate.py
    python benchmarks/bench_certificate.py --sdp-frames 3 5 8 10 --repeat 5

Prints medians over ``--repeat`` runs (the machine is shared: compare figures of one run).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from functools import partial

from formulations.certificate import certify, polish
from formulations.reduced import reduced_problem
from formulations.sdp import first_frames, sdp_bound
from pm3opt.alternation import solve_alternation
from pm3opt.problem import WEIGHT_READINGS
from pm3opt.simulate import simulate


def median_seconds(function, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        tic = time.perf_counter()
        function()
        times.append(time.perf_counter() - tic)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="TRM")
    parser.add_argument("--noise-mm", type=float, default=0.388)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--sdp-frames", type=int, nargs="*", default=[3, 5, 8])
    args = parser.parse_args(argv)
    print(f"{args.scenario}, noise {args.noise_mm} mm, N = {args.frames}; medians of {args.repeat} runs")
    print(f"{'reading':>15} {'step':>28} {'seconds':>10}  note")
    for reading, weights in WEIGHT_READINGS.items():
        sim = simulate(args.scenario, noise_mm=args.noise_mm, seed=1, n_frames=args.frames,
                       temporal_weight=weights["temporal_weight"], rigid_weight=weights["rigid_weight"])  # fmt: skip
        problem = sim.problem
        result = solve_alternation(problem, max_iterations=2000, track_objective=False)
        reduced = reduced_problem(problem)
        rotations, _ = polish(reduced, result.rotations)
        verdict = certify(reduced, rotations).verdict
        steps = {
            "alternation (2000 cap)": (partial(solve_alternation, problem, max_iterations=2000,
                                               track_objective=False), 1, result.status),
            "build Q (9N+1 square)": (partial(reduced_problem, problem), args.repeat, ""),
            "certificate": (partial(certify, reduced, rotations), args.repeat, verdict),
            "certificate, plain only": (partial(certify, reduced, rotations, redundant=False), args.repeat, ""),
            "certificate incl. Q": (partial(certify, problem, rotations), args.repeat, ""),
            "polish (Riemannian Newton)": (partial(polish, reduced, result.rotations), 1, ""),
        }  # fmt: skip
        rows = [(step, median_seconds(call, repeat), note) for step, (call, repeat, note) in steps.items()]
        for n in args.sdp_frames:
            sub = reduced_problem(first_frames(problem, n))
            tic = time.perf_counter()
            bound = sdp_bound(sub)
            seconds = time.perf_counter() - tic
            value = sub.value(polish(sub, bound.rotations)[0])
            note = f"rank {bound.rank}, rel. gap {(value - bound.bound) / value:.1e}, {bound.status}"
            rows.append((f"SDP bound N={n}", seconds, note))
        for step, seconds, note in rows:
            print(f"{reading:>15} {step:>28} {seconds:10.4f}  {note}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
