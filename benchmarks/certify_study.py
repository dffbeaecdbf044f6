"""Global versus local minima over the paper's scenarios: certificate, SDP gap, multi-start.

For each scenario, noise level (noise-free and the paper's four) and weight reading:

- the best minimum found by the multi-start study (PM3 start plus ``--random`` random
  starts for the alternation and IPOPT, every end point polished), with its certificate
  (verdict, smallest eigenvalue of ``S = Q - Lambda`` with the orthogonality multipliers,
  ``lambda_min_red`` with the redundant-constraint multipliers when that search ran
  (nan: not needed), suboptimality bound);
- the SDP (Shor) bound on the problem cut to its first ``--sdp-frames`` frames, with the
  best local minimum of that sub-problem, their relative gap and the rank of the SDP solution;
- the multi-start success rates per local solver (``--solvers``; "reach": final F within
  1e-6 relative of the best; "basin": polished end point is).

Run::

    python benchmarks/certify_study.py                  # TM, RM-si, RM-all, TRM
    python benchmarks/certify_study.py --scenarios all  # all nine scenarios

Prints one table; ``--out FILE.csv`` also writes it.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from formulations.certificate import certify, polish
from formulations.multistart import multistart
from formulations.reduced import reduced_problem
from formulations.sdp import first_frames, sdp_bound
from pm3opt.problem import WEIGHT_READINGS
from pm3opt.simulate import PAPER_NOISE_MM, SCENARIOS, simulate

DEFAULT_SCENARIOS = ("TM", "RM-si", "RM-all", "TRM")

COLUMNS = [
    "scenario", "noise_mm", "weights", "best_F", "certified", "lambda_min", "lambda_min_red", "subopt_bound",
    "sdp_N", "sdp_gap_rel", "sdp_rank", "sdp_local_certified",
]  # fmt: skip

#: Short column names of the local solvers.
SHORT = {"alternation": "alt", "ipopt": "ipopt", "fast": "fast"}


def study_row(name: str, noise_mm: float, reading: str, args: argparse.Namespace) -> dict[str, object]:
    tic = time.perf_counter()
    weights = WEIGHT_READINGS[reading]
    sim = simulate(name, noise_mm=noise_mm, seed=args.seed, temporal_weight=weights["temporal_weight"],
                   rigid_weight=weights["rigid_weight"])  # fmt: skip
    problem = sim.problem
    red = reduced_problem(problem)
    study = multistart(
        problem,
        solvers=args.solvers,
        n_random=args.random,
        seed=args.seed,
        solver_options={"alternation": {"max_iterations": args.max_iterations, "track_objective": False}},
        reduced=red,
    )
    cert = study.certificate
    row: dict[str, object] = {
        "scenario": name, "noise_mm": noise_mm, "weights": reading, "best_F": study.best_objective,
        "certified": "yes" if cert.certified else "no", "lambda_min": cert.min_eigenvalue,
        "lambda_min_red": cert.redundant_min_eigenvalue,
        "subopt_bound": cert.suboptimality_bound,
    }  # fmt: skip
    for solver in args.solvers:
        row[f"{SHORT[solver]}_reach"] = study.reach_rate(solver)
        row[f"{SHORT[solver]}_basin"] = study.basin_rate(solver)
    if args.sdp_frames > 0:
        sub = first_frames(problem, args.sdp_frames)
        sub_red = reduced_problem(sub)
        bound = sdp_bound(sub_red)
        local = [polish(sub_red, study.best_rotations[: args.sdp_frames])[0], polish(sub_red, bound.rotations)[0]]
        values = [sub_red.value(r) for r in local]
        best = local[int(np.argmin(values))]
        value = min(values)
        row.update(
            sdp_N=args.sdp_frames,
            sdp_gap_rel=(value - bound.bound) / abs(value) if value else value - bound.bound,
            sdp_rank=bound.rank,
            sdp_local_certified="yes" if certify(sub_red, best).certified else "no",
        )
    row["seconds"] = time.perf_counter() - tic
    return row


def fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1e4 else f"{value:.4g}"
    return str(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=list(DEFAULT_SCENARIOS), help="names, or 'all'")
    parser.add_argument("--random", type=int, default=5, help="random starts per solver (default 5)")
    parser.add_argument("--max-iterations", type=int, default=2000, help="alternation cap (default 2000)")
    parser.add_argument("--sdp-frames", type=int, default=5, help="frames of the SDP sub-problem (0: none)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--solvers", nargs="+", default=["alternation", "ipopt"], choices=sorted(SHORT),
                        help="local solvers of the multi-start study (default alternation ipopt)")  # fmt: skip
    parser.add_argument("--out", type=Path, help="also write the table as CSV")
    args = parser.parse_args(argv)
    names = list(SCENARIOS) if args.scenarios == ["all"] else args.scenarios
    rows = []
    columns = COLUMNS + [f"{SHORT[s]}_{kind}" for s in args.solvers for kind in ("reach", "basin")] + ["seconds"]
    print(" ".join(f"{c:>12}" for c in columns))
    for name in names:
        for noise in (0.0, *PAPER_NOISE_MM):
            for reading in WEIGHT_READINGS:
                row = study_row(name, noise, reading, args)
                rows.append(row)
                print(" ".join(f"{fmt(row.get(c, '')):>12}" for c in columns), flush=True)
    if args.out:
        with open(args.out, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
