"""``pm3opt reproduce``: the paper's simulation and parameter study as a report folder."""

from __future__ import annotations

import argparse
import re
import signal
import sys
from pathlib import Path
from types import FrameType

from ..errors import InputError
from ..problem import WEIGHT_READINGS
from ..solvers import solver_names
from ._common import check_out_dir

HELP = "the paper's Simulations I-III and parameter study, with the paper's values beside ours"


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "reproduce",
        help=HELP,
        description=(
            HELP + ". Runs every case on dask.distributed (a local cluster on this machine's cores, "
            "or --scheduler ADDRESS), stores one Parquet row per case in OUT/cases/ as it finishes, "
            "so a rerun with the same options resumes where an interrupted one stopped, and writes "
            "OUT/report.md with Tables 2 and 3, the weights question, the parameter study and Figs. 5-7."
        ),
    )
    p.add_argument("--out", type=Path, default=Path("pm3opt-reproduce"), metavar="DIR",
                   help="report folder (default ./pm3opt-reproduce)")  # fmt: skip
    p.add_argument("--quick", action="store_true",
                   help="3 repetitions, a 5 x 5 x 4 parameter grid on one arc, 2000 iterations at most "
                        "(a few minutes on 2 cores)")  # fmt: skip
    p.add_argument(
        "--solver",
        default="alternation",
        metavar="NAME",
        help="registered solver (default alternation, the paper's method; see pm3opt reconstruct)",
    )
    p.add_argument("--max-iterations", type=int, metavar="N", help="iteration cap (default 2000 quick, 20000 full)")
    p.add_argument("--weights", nargs="+", choices=sorted(WEIGHT_READINGS), default=sorted(WEIGHT_READINGS),
                   metavar="READING", help="readings of the paper's weights to run (default both)")  # fmt: skip
    p.add_argument(
        "--model", nargs="+", choices=("paper-temporal", "paper-rigid", "statistical"), default=[], metavar="NAME",
        help="also (or, for the paper's readings, instead) run these models: paper-temporal, paper-rigid, "
        "statistical (pm3opt.statistical: weights estimated from each arc)",
    )  # fmt: skip
    p.add_argument(
        "--parts",
        nargs="+",
        choices=("simulations", "parameters"),
        default=["simulations", "parameters"],
        help="parts of the study to run (default both)",
    )
    p.add_argument("--scheduler", metavar="ADDRESS", help="use a running dask scheduler (tcp://host:port)")
    p.add_argument("--workers", type=int, metavar="N", help="workers of the local cluster (default: cores)")
    p.add_argument("--retry-failed", action="store_true", help="run again the cases stored as failed")
    p.add_argument("--report-only", action="store_true", help="write the report from the stored cases, run nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


#: A dask scheduler address: protocol, host and port.
SCHEDULER_ADDRESS = re.compile(r"^(tcp|tls|ws|wss|ucx)://[^\s/:]+:\d{1,5}$")


def _terminate(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from ..studies import FULL_SETTINGS, QUICK_SETTINGS, CaseStore, paper_study, read_history, run_study, write_report

    if args.solver not in solver_names():
        raise InputError(f"--solver: unknown solver {args.solver!r}; choose one of {', '.join(solver_names())}")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    if args.scheduler is not None and not SCHEDULER_ADDRESS.match(args.scheduler):
        raise InputError(f"--scheduler: expected an address like tcp://host:port, got {args.scheduler!r}")
    if args.max_iterations is not None and args.max_iterations < 1:
        raise InputError(f"--max-iterations must be >= 1, got {args.max_iterations}")
    if args.report_only and not any((args.out / "cases").glob("*.parquet")):
        raise InputError(f"{args.out / 'cases'}: no stored cases to report (--report-only runs nothing)")
    out = check_out_dir(args.out)
    plan = paper_study(
        QUICK_SETTINGS if args.quick else FULL_SETTINGS, solver=args.solver,
        readings=tuple(dict.fromkeys([*args.weights, *args.model])), parts=tuple(args.parts),
        max_iterations=args.max_iterations,
    )  # fmt: skip
    console = Console(stderr=True)
    store = CaseStore(out / "cases")
    history = out / "runs.jsonl"
    if not args.report_only:
        previous = signal.signal(signal.SIGTERM, _terminate)
        try:
            summary = run_study(
                plan.cases, store, scheduler=args.scheduler, n_workers=args.workers,
                progress=not args.no_progress, retry_failed=args.retry_failed, history=history, console=console,
            )  # fmt: skip
        finally:
            signal.signal(signal.SIGTERM, previous)
        console.print(
            f"ran {summary.ran} cases ({summary.failed} failed), skipped {len(summary.skipped)} already stored, "
            f"{summary.remaining} remaining, in {summary.seconds:.1f} s on {summary.scheduler}"
        )
    text = write_report(store.read(), plan, out, read_history(history))
    sys.stdout.write(text + "\n")
    console.print(f"report: {out / 'report.md'}")
    return 0
