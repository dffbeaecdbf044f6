"""Helpers shared by the commands: weight options, tables, paths."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..problem import DEFAULT_TOLERANCE, MAX_WEIGHT, MIN_RIGID_WEIGHT, WEIGHT_READINGS

#: Reading of the paper's weights used when none is given (docs: formulation, "The weights question"). Measured:
#: "paper-rigid" reproduces the paper's noise-free Simulation I when solved exactly, but its
#: minimiser drifts 15-56 mm along the rays once the 2D positions carry noise (simulated,
#: sigma 0.22-0.776 mm) and is worse on the real KIM phantom data; "paper-temporal" is
#: stable under noise (about 3.4 mm on the simulated arcs) and converges in 2-3 iterations.
#: A safe default for real data wins; the study of both readings is `pm3opt reproduce`.
DEFAULT_READING = "paper-temporal"


def add_weight_options(parser: argparse.ArgumentParser) -> None:
    """``--weights READING``, ``--temporal-weight``, ``--rigid-weight``, ``--tol``."""
    group = parser.add_argument_group("objective")
    group.add_argument(
        "--weights",
        choices=sorted(WEIGHT_READINGS),
        default=DEFAULT_READING,
        help=(
            "reading of the paper's alpha=1, beta=1e-6: 'paper-temporal' puts 1 on the temporal term "
            "and 1e-6 on the rigid term, 'paper-rigid' the other way round "
            f"(default {DEFAULT_READING}: stable under 2D noise; paper-rigid drifts along the rays); "
            "--temporal-weight/--rigid-weight override it"
        ),
    )
    group.add_argument("--temporal-weight", type=float, metavar="W", help="weight w_t of the temporal term")
    group.add_argument("--rigid-weight", type=float, metavar="W", help="weight w_r of the rigid term")
    group.add_argument(
        "--tol", type=float, default=DEFAULT_TOLERANCE, metavar="EPS",
        help=f"stopping threshold epsilon on the relative change of Y (default {DEFAULT_TOLERANCE:g})",
    )  # fmt: skip


def weights_from_args(args: argparse.Namespace, reading: str | None = None) -> dict[str, float]:
    """The weights of ``reading`` (default: the one chosen by ``--weights``) with the explicit overrides."""
    for option, value, low, high in (
        ("--temporal-weight", args.temporal_weight, 0.0, MAX_WEIGHT),
        ("--rigid-weight", args.rigid_weight, MIN_RIGID_WEIGHT, MAX_WEIGHT),
        ("--tol", args.tol, 0.0, 1.0),
    ):
        if value is not None and not (
            math.isfinite(value) and low <= value <= high and (option != "--tol" or value > 0)
        ):
            interval = "(0, 1]" if option == "--tol" else f"[{low:g}, {high:g}]"
            raise InputError(f"{option} must be a number in {interval}, got {value!r}")
    weights = dict(WEIGHT_READINGS[reading or args.weights])
    if args.temporal_weight is not None:
        weights["temporal_weight"] = args.temporal_weight
    if args.rigid_weight is not None:
        weights["rigid_weight"] = args.rigid_weight
    return weights


def existing_file(text: str) -> Path:
    """argparse type: a path that must exist (checked again on read, with the file named)."""
    return Path(text)


def metrics_table(rows: list[tuple[str, dict[str, Any]]], title: str = "errors") -> Any:
    """A rich table of error metrics, one row per named result."""
    from rich.table import Table

    table = Table(title=title, caption="RMS errors in mm; angle errors mean±std in degrees")
    columns = [
        ("lr", "rms_lr_mm", "{:.3f}"), ("ap", "rms_ap_mm", "{:.3f}"),
        ("si", "rms_si_mm", "{:.3f}"), ("3D", "rms_3d_mm", "{:.3f}"),
        (">1mm%", "pct_over_1.0mm", "{:.1f}"), (">3mm%", "pct_over_3.0mm", "{:.1f}"),
        ("pitch°", "rot_lr", "{}"), ("yaw°", "rot_ap", "{}"), ("roll°", "rot_si", "{}"),
    ]  # fmt: skip
    table.add_column("", no_wrap=True)
    for label, _, _ in columns:
        table.add_column(label, justify="right")
    for name, m in rows:
        cells = []
        for _, key, fmt in columns:
            if key.startswith("rot_"):
                mean, std = m.get(f"{key}_mean_deg"), m.get(f"{key}_std_deg")
                cells.append("" if mean is None else f"{mean:.2f}±{std:.2f}")
            else:
                cells.append(fmt.format(m[key]) if key in m else "")
        table.add_row(name, *cells)
    return table


def check_out_dir(path: Path) -> Path:
    """An output folder: created if missing; an existing file there is an error."""
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: exists and is not a folder")
    path.mkdir(parents=True, exist_ok=True)
    return path


def add_model_option(parser: argparse.ArgumentParser) -> None:
    """``--model NAME`` (:mod:`pm3opt.statistical`): the paper's F, the real-data setting or the statistical model."""
    from ..statistical import MODEL_NAMES

    parser.add_argument(
        "--model", choices=MODEL_NAMES, default=None, metavar="NAME",
        help=(
            f"the problem to solve, one of {', '.join(MODEL_NAMES)}. paper-temporal / paper-rigid: the paper's F "
            "(the same as --weights READING; --temporal-weight/--rigid-weight override its weights); real-data, "
            "real-data-6dof: the real-data setting of pm3opt.variants (translation-only / 6-DoF); statistical: "
            "weights estimated from the arc (noise from the residuals, a Gaussian of the pose and random walks "
            "learnt from the arc, robust weights; see the accuracy page of the docs), with per-frame standard "
            "deviations; its weights are estimated, so --temporal-weight/--rigid-weight are not accepted. "
            "Default: --weights"
        ),
    )  # fmt: skip


def model_from_args(args: argparse.Namespace) -> str:
    """The model named by ``--model``, else the paper's F under ``--weights``; checks the weight overrides."""
    name = getattr(args, "model", None) or args.weights
    if name not in WEIGHT_READINGS and (args.temporal_weight is not None or args.rigid_weight is not None):
        raise InputError(f"--model {name} estimates its own weights: leave out --temporal-weight and --rigid-weight")
    return str(name)


def model_weights(args: argparse.Namespace) -> dict[str, float]:
    """Weights of the paper's F for ``--model`` (a reading) or ``--weights``, with the explicit overrides."""
    name = model_from_args(args)
    return weights_from_args(args, name if name in WEIGHT_READINGS else None)


def fit_from_args(problem: Any, args: argparse.Namespace, solver: str | None, **options: Any) -> Any:
    """:func:`pm3opt.statistical.fit_model` for the model and weights on the command line (a ``ModelFit``)."""
    from ..statistical import fit_model

    name = model_from_args(args)
    if name in WEIGHT_READINGS:
        final = problem.with_options(**model_weights(args))
        return fit_model(final, name, solver=solver or "alternation", weights={}, **options)
    if name.startswith("real-data"):
        return fit_model(problem, name)
    if solver == "pm3":
        raise InputError("--solver pm3 is translation only; the statistical model needs a 6-DoF solver")
    return fit_model(problem, name, solver=solver or "fast", **options)


def final_problem_from_args(problem: Any, args: argparse.Namespace) -> tuple[Any, Any]:
    """The fixed-weight problem the model of ``--model`` finally solves (for ``compare`` and ``certify``),
    and the model's own solution of it (None for the paper's F, which has no outer loop).

    The paper's F: the problem as weighted. The statistical model: its outer loop is run
    (with the fast solver) and the final problem returned, so every formulation solves
    the same fixed-weight problem. The real-data models are not a single fixed problem
    here (the translation-only one is not a minimiser of a 6-DoF objective).
    """
    name = model_from_args(args)
    if name in WEIGHT_READINGS:
        return problem, None
    if name.startswith("real-data"):
        raise InputError(f"--model {name}: not available here; use paper-temporal, paper-rigid or statistical")
    from ..statistical import fit_model

    fit = fit_model(problem, name)
    return fit.problem, fit.solution
