"""Speed of the statistical model (issue 15, item 5): the fast solver on the final problem against IPOPT.

On a simulated TRM arc of N = 60 projections (2D noise 0.388 mm, 3 s apart; seeds 0..R-1):

- the whole statistical model (:func:`pm3opt.statistical.fit_model`: outer rounds of estimation and
  solving, per-frame covariances) in milliseconds;
- on its final fixed-weight problem, the fast solver from the translation-only PM3 start
  (the cold start a cross-check uses) and IPOPT (casadi build + solve, same start): time
  of each, their ratio measured side by side in the same run, and the relative difference
  of the objectives they reach;
- one Newton step of the fast solver on that problem (the linear algebra alone) with each
  of its linear solvers, side by side: the default for these 9-point problems, the pose
  path (``"pose-schur"``: the Schur complement on the poses, refined), the banded LAPACK
  Cholesky of the whole system (``"banded"``) and block cyclic reduction
  (``"cyclic-reduction"``).

Medians over the repetitions are printed, of the wall-clock time and of the process's CPU
time (``time.process_time``, all threads): on a shared, loaded machine the wall-clock time
also counts the time the process waited for a core, the CPU time does not. No timed
assertion anywhere: this prints figures.

``--linear-solver`` chooses the fast solver's linear algebra (in the model and alone);
``--dump FILE`` saves each seed's model output (final objective, poses, standard
deviations) to an ``.npz`` file and ``--against FILE`` prints how far this run's outputs
are from such a file, so that two commits can be compared side by side (run this script
on the older commit's tree with ``PYTHONPATH`` and ``--dump``, then here with
``--against``). ``--dump`` also pickles each seed's final problem and the fast solver's
poses on it to ``FILE.final.pkl``, and ``--against`` solves those same problems again and
prints how far its poses are from them (the fast solver alone, on identical input).

Usage (from the repository root)::

    python benchmarks/bench_model.py [--frames 60] [--repeats 5] [--dump FILE] [--against FILE]
"""

from __future__ import annotations

import argparse
import pickle
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any, TypeVar

import numpy as np

from pm3opt.fast import JointHessian, solve_fast
from pm3opt.problem import Problem
from pm3opt.simulate import simulate
from pm3opt.statistical import fit_model

T = TypeVar("T")


def _timed(wall_ms: list[float], cpu_ms: list[float], run: Callable[..., T], *args: Any) -> T:
    """``run(*args)``, appending its wall-clock and CPU time in ms."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = run(*args)
    wall_ms.append(1e3 * (time.perf_counter() - wall))
    cpu_ms.append(1e3 * (time.process_time() - cpu))
    return out


def _step_times(problem: Problem, repeats: int = 50) -> dict[str, float]:
    """Median CPU time (ms) of one exact damped Newton step, per linear solver.

    At the point two steps from the PM3 start (a real step, not the rounding-level one at
    the optimum), with the damping of a first step (1e-8). Empty when the code base
    predates the banded default, and without ``"pose-schur"`` when it predates that (to run
    this script on an older commit for a side-by-side comparison).
    """
    try:
        from pm3opt.blocktridiag import single_threaded_blas
    except ImportError:
        return {}
    import pm3opt.fast

    known = getattr(pm3opt.fast, "LINEAR_SOLVERS", ("banded", "cyclic-reduction"))
    solvers = [name for name in known if name != "auto"]
    result = solve_fast(problem, max_iterations=2)
    model = JointHessian(problem)
    damping = 1e-8 * model.gauss_newton_diagonal()
    out = {}
    with single_threaded_blas():  # as solve_fast runs it
        for solver in solvers:
            grad, hessian = model.gradient_and_hessian(
                result.points_mm, result.rotations, result.translations_mm, solver
            )
            times = []
            for _ in range(repeats):
                cpu = time.process_time()
                model.step(grad, hessian, damping, solver)
                times.append(1e3 * (time.process_time() - cpu))
            out[solver] = statistics.median(times)
    return out


def _outputs(seed: int, fit: Any) -> dict[str, np.ndarray]:
    """The model's output for one seed, as arrays named ``seed/what``."""
    return {
        f"{seed}/objective": np.array([fit.solution.objective]),
        f"{seed}/translations_mm": fit.result.translations_mm,
        f"{seed}/rotations": fit.result.rotations,
        f"{seed}/pose_sd": fit.pose_sd,
    }


def _compare(mine: dict[str, np.ndarray], other: dict[str, np.ndarray]) -> None:
    """Largest differences between two runs' outputs, per seed."""
    print("  against the other commit's outputs (largest differences):")
    for seed in sorted({int(key.split("/")[0]) for key in mine}):

        def diff(what: str, seed: int = seed) -> np.ndarray:
            return np.abs(mine[f"{seed}/{what}"] - other[f"{seed}/{what}"])

        f_rel = diff("objective")[0] / abs(other[f"{seed}/objective"][0])
        sd_rel = np.max(diff("pose_sd") / other[f"{seed}/pose_sd"])
        print(
            f"    seed {seed}: F {f_rel:.1e} relative, T {np.max(diff('translations_mm')):.1e} mm, "
            f"R {np.degrees(np.max(diff('rotations'))):.1e} deg (matrix entries), sd {sd_rel:.1e} relative"
        )


def _final_record(problem: Problem, fast: Any) -> tuple[Problem, np.ndarray, np.ndarray, float]:
    """A final problem with the fast solver's poses and objective on it."""
    return problem, fast.rotations, fast.translations_mm, fast.objective


def _compare_final(path: str) -> None:
    """The fast solver on another commit's final problems, against that commit's poses."""
    with open(path, "rb") as handle:
        records = pickle.load(handle)  # written by --dump of this script: trusted input
    print("  the fast solver on the other commit's final problems (largest differences):")
    for seed, (problem, rotations, translations, value) in enumerate(records):
        fast = solve_fast(problem)
        print(
            f"    seed {seed}: F {abs(fast.objective - value) / abs(value):.1e} relative, "
            f"T {np.max(np.abs(fast.translations_mm - translations)):.1e} mm, "
            f"R {np.max(np.abs(fast.rotations - rotations)):.1e} (matrix entries)"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--noise-mm", type=float, default=0.388)
    parser.add_argument("--linear-solver", help="the fast solver's linear_solver (its default when not given)")
    parser.add_argument("--dump", help="save the model's outputs per seed to this .npz file")
    parser.add_argument("--against", help="compare the model's outputs with a --dump file of another commit")
    args = parser.parse_args(argv)
    from formulations.ipopt_joint import solve_ipopt

    fit_ms, fast_ms, ipopt_ms, rel, fast_obj = [], [], [], [], []
    fit_cpu, fast_cpu, ipopt_cpu = [], [], []
    outputs: dict[str, np.ndarray] = {}
    finals = []
    options = {} if args.linear_solver is None else {"linear_solver": args.linear_solver}
    warm = simulate("TRM", noise_mm=args.noise_mm, seed=99, n_frames=args.frames).problem
    fit_model(warm, "statistical", **options)
    for seed in range(args.repeats):
        problem = simulate("TRM", noise_mm=args.noise_mm, seed=seed, n_frames=args.frames).problem
        fit = _timed(fit_ms, fit_cpu, partial(fit_model, **options), problem, "statistical")
        final = fit.problem
        fast = _timed(fast_ms, fast_cpu, partial(solve_fast, **options), final)
        ipopt = _timed(ipopt_ms, ipopt_cpu, solve_ipopt, final)
        rel.append(abs(fast.objective - ipopt.objective) / abs(ipopt.objective))
        fast_obj.append((fast.objective, ipopt.objective, fit.solution.objective, ipopt.status, fast.status))
        outputs.update(_outputs(seed, fit))
        finals.append(_final_record(final, fast))
    med = statistics.median
    print(f"statistical model, TRM, N = {args.frames}, 2D noise {args.noise_mm} mm, {args.repeats} seeds (medians)")
    print("                                                  wall ms    CPU ms")
    print(f"  whole model (outer rounds, covariances):       {med(fit_ms):8.1f}  {med(fit_cpu):8.1f}")
    print(f"  fast solver on the final problem (PM3 start):  {med(fast_ms):8.1f}  {med(fast_cpu):8.1f}")
    print(f"  IPOPT build + solve, same problem and start:   {med(ipopt_ms):8.1f}  {med(ipopt_cpu):8.1f}")
    ratio = med([i / f for i, f in zip(ipopt_ms, fast_ms)])
    ratio_cpu = med([i / f for i, f in zip(ipopt_cpu, fast_cpu)])
    print(f"  IPOPT / fast time ratio (side by side):        {ratio:7.0f}x  {ratio_cpu:7.0f}x")
    print(f"  |F_fast - F_ipopt| / F_ipopt: median {med(rel):.2e}, max {max(rel):.2e}")
    step_ms = _step_times(final)
    if step_ms:
        steps = ", ".join(f"{k} {v:.2f}" for k, v in step_ms.items())
        print(f"  one exact Newton step on the final problem, CPU ms: {steps}")
    for seed, (f, i, m, status_i, status_f) in enumerate(fast_obj):
        print(f"    seed {seed}: fast {f:.12g} ({status_f}), ipopt {i:.12g} ({status_i}), model's own {m:.12g}")
    if args.dump:
        np.savez(args.dump, **outputs)
        with open(f"{args.dump}.final.pkl", "wb") as handle:
            pickle.dump(finals, handle)
    if args.against:
        _compare(outputs, dict(np.load(args.against)))
        _compare_final(f"{args.against}.final.pkl")
    return 0


if __name__ == "__main__":
    sys.exit(main())
