"""Study cases: one frozen set of parameters each, run by a pure function.

A :class:`Case` fixes everything a reconstruction depends on: scenario, 2D noise and its
seed, the weights of F, the stopping threshold epsilon, the starting point, the solver
and its iteration cap. :func:`run_case` simulates the arc, solves it and measures it
against the truth; the same case gives the same row on any machine (apart from the
timing and worker fields). :func:`paper_study` builds the grid of the paper's
Simulations I-III and its parameter study.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from ..errors import InputError
from ..metrics import angle_differences_deg, rotation_errors, trajectory_errors
from ..problem import DEFAULT_TOLERANCE, WEIGHT_READINGS
from ..simulate import PAPER_NOISE_MM, simulate
from ..solvers import get_solver
from ..solvers import run as run_solver

__all__ = [
    "FULL_SETTINGS",
    "QUICK_SETTINGS",
    "SIMULATION_I_SCENARIOS",
    "Case",
    "StudyPlan",
    "StudySettings",
    "case_from_row",
    "failure_row",
    "paper_study",
    "parameter_cases",
    "run_case",
    "run_case_or_failure",
    "simulation_cases",
]

#: Simulation I motion types (Table 2): TM, RM about ap and si, TRM with three rotations.
SIMULATION_I_SCENARIOS = ("TM", "RM-ap", "RM-si", "TRM-ap", "TRM-si", "TRM")


@dataclass(frozen=True)
class Case:
    """One reconstruction of a study.

    Attributes
    ----------
    study : str
        ``"simulation-I"``, ``"simulation-II"``, ``"simulation-III"`` or ``"parameters"``.
    scenario : str
        Name in :data:`pm3opt.simulate.SCENARIOS`.
    noise_mm : float
        Standard deviation of the Gaussian 2D noise on the detector.
    seed : int
        Seed of the noise (the repetition of Simulation II).
    reading : str
        Which reading of the paper's weights (``"paper-rigid"``, ``"paper-temporal"``),
        ``"grid"`` for a parameter-study point, or a model of :data:`MODEL_ONLY_READINGS`
        (solved by :func:`pm3opt.statistical.fit_model`, its weights estimated; ``solver`` unused).
    temporal_weight, rigid_weight : float
        The weights ``w_t`` and ``w_r`` of F.
    tol : float
        Stopping threshold epsilon.
    initial : {"pm3", "identity"}
        Starting point: translation-only PM3, or the paper's trivial start R = I, T = 0.
    solver : str
        Name in the solver registry (:func:`pm3opt.solvers.solver_names`).
    max_iterations : int or None
        Iteration cap passed to the solver (if it takes one); None leaves the solver's default.
    keep_arrays : bool
        Also return the reconstructed points and poses (for the figures).
    """

    study: str
    scenario: str
    noise_mm: float = 0.0
    seed: int = 0
    reading: str = "paper-rigid"
    temporal_weight: float = 1e-6
    rigid_weight: float = 1.0
    tol: float = DEFAULT_TOLERANCE
    initial: str = "pm3"
    solver: str = "alternation"
    max_iterations: int | None = 20000
    keep_arrays: bool = False

    @property
    def case_id(self) -> str:
        """Stable 16-hex-digit identifier: a hash of every parameter (``keep_arrays`` included)."""
        text = json.dumps(asdict(self), sort_keys=True, default=float)
        return hashlib.sha1(text.encode()).hexdigest()[:16]

    def parameters(self) -> dict[str, Any]:
        """The parameters as a flat dict (the leading columns of a result row)."""
        return {"case_id": self.case_id, **asdict(self)}


def case_from_row(row: dict[str, Any]) -> Case:
    """Rebuild the :class:`Case` of a result row (its leading columns)."""
    names = [f.name for f in fields(Case)]
    values = {name: row[name] for name in names}
    for name in ("noise_mm", "temporal_weight", "rigid_weight", "tol"):
        values[name] = float(values[name])
    values["seed"] = int(values["seed"])
    cap = values["max_iterations"]
    values["max_iterations"] = None if cap is None or (isinstance(cap, float) and np.isnan(cap)) else int(cap)
    values["keep_arrays"] = bool(values["keep_arrays"])
    return Case(**values)


#: Readings that are models of :mod:`pm3opt.statistical` with their own weights (``reproduce --model``).
MODEL_ONLY_READINGS = ("statistical",)


def _solver_options(case: Case) -> dict[str, Any]:
    """The solver contract's common options of ``case`` (the same for every solver)."""
    return {"initial": case.initial, "tol": case.tol, "max_iterations": case.max_iterations, "track_objective": False}


def run_case(case: Case) -> dict[str, Any]:
    """Simulate, reconstruct and evaluate one case.

    Returns
    -------
    dict
        ``case.parameters()`` followed by the solver's ``status``, ``converged``,
        ``iterations``, ``seconds`` (solver wall clock), ``objective``, the metrics of
        :func:`~pm3opt.metrics.trajectory_errors` and
        :func:`~pm3opt.metrics.rotation_errors` (signed angle errors), the absolute angle
        errors ``rot_<axis>_abs_mean_deg`` / ``_abs_std_deg`` (the paper's Table 3 reading),
        the translation RMS ``rms_translation_3d_mm``, ``error`` (empty) and ``worker``
        (host:pid). With ``keep_arrays``, ``points_mm`` (N*n*3), ``rotations`` (N*9) and
        ``translations_mm`` (N*3) flattened, with ``n_frames`` and ``n_points``.
    """
    sim = simulate(
        case.scenario, noise_mm=case.noise_mm, seed=case.seed,
        temporal_weight=case.temporal_weight, rigid_weight=case.rigid_weight,
    )  # fmt: skip
    if case.reading in MODEL_ONLY_READINGS:  # a model with its own weights and outer loop (pm3opt.statistical)
        from ..statistical import fit_model

        result = fit_model(sim.problem, case.reading).result
    else:
        result = run_solver(case.solver, sim.problem, **_solver_options(case))
    row: dict[str, Any] = case.parameters()
    row.update(
        {
            "status": str(result.status),
            "converged": bool(result.converged),
            "iterations": int(result.iterations),
            "seconds": float(result.seconds),
            "objective": float(result.objective),
            "n_frames": int(sim.problem.n_frames),
            "n_points": int(sim.problem.n_points),
        }
    )
    row.update(trajectory_errors(result.points_mm, sim.truth_points_mm))
    row.update(rotation_errors(result.rotations, sim.truth_rotations))
    diff = np.abs(angle_differences_deg(result.rotations, sim.truth_rotations))
    for a, axis in enumerate(("lr", "ap", "si")):
        row[f"rot_{axis}_abs_mean_deg"] = float(np.mean(diff[:, a]))
        row[f"rot_{axis}_abs_std_deg"] = float(np.std(diff[:, a]))
    translation_error = np.asarray(result.translations_mm) - sim.truth_translations_mm
    row["rms_translation_3d_mm"] = float(np.sqrt(np.mean(np.sum(translation_error**2, axis=1))))
    row["error"] = ""
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    if case.keep_arrays:
        row["points_mm"] = np.asarray(result.points_mm, float).ravel().tolist()
        row["rotations"] = np.asarray(result.rotations, float).ravel().tolist()
        row["translations_mm"] = np.asarray(result.translations_mm, float).ravel().tolist()
    return row


def run_case_or_failure(case: Case) -> dict[str, Any]:
    """:func:`run_case`, with an exception of the case turned into its :func:`failure_row`."""
    try:
        return run_case(case)
    except Exception as exc:  # any error of one case is recorded, the study goes on
        return failure_row(case, exc)


def failure_row(case: Case, error: BaseException | str) -> dict[str, Any]:
    """The row of a case whose run raised ``error`` (status ``"failed"``)."""
    message = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
    row = case.parameters()
    row.update({"status": "failed", "converged": False, "error": " ".join(str(message).split())[:500]})
    return row


@dataclass(frozen=True)
class StudySettings:
    """Size of a study: repetitions, grids, iteration cap.

    Attributes
    ----------
    name : str
        ``"quick"`` or ``"full"``.
    repetitions : int
        Seeded noise realisations per noise level in Simulation II.
    weight_grid : tuple of float
        Values of ``w_t`` and of ``w_r`` in the parameter study (log grid).
    tol_grid : tuple of float
        Values of epsilon in the parameter study (log grid plus the paper's 5e-7).
    parameter_scenarios : tuple of (str, float, int)
        (scenario, noise_mm, seed) of the parameter study's arcs.
    max_iterations : int or None
        Iteration cap of every case (the alternation's; None: each solver's default).
    """

    name: str
    repetitions: int
    weight_grid: tuple[float, ...]
    tol_grid: tuple[float, ...]
    parameter_scenarios: tuple[tuple[str, float, int], ...]
    max_iterations: int | None
    starts: tuple[str, ...] = ("identity", "pm3")
    noise_levels_mm: tuple[float, ...] = field(default=PAPER_NOISE_MM)


#: ``--quick``: 3 repetitions, 5 x 5 weights x 4 epsilons on one noisy TRM arc, 2000 iterations.
QUICK_SETTINGS = StudySettings(
    name="quick",
    repetitions=3,
    weight_grid=(1e-9, 1e-6, 1e-3, 1.0, 1e2),
    tol_grid=(1e-9, 5e-7, 1e-3, 1e2),
    parameter_scenarios=(("TRM", 0.388, 1),),
    max_iterations=2000,
)

#: The full study: 20 repetitions, 12 x 12 weights x 8 epsilons on two TRM arcs, 20000 iterations.
FULL_SETTINGS = StudySettings(
    name="full",
    repetitions=20,
    weight_grid=tuple(10.0**e for e in range(-9, 3)),
    tol_grid=(1e-9, 1e-7, 5e-7, 1e-5, 1e-3, 1e-1, 1e1, 1e2),
    parameter_scenarios=(("TRM", 0.0, 0), ("TRM", 0.388, 1)),
    max_iterations=20000,
)


def simulation_cases(
    settings: StudySettings, readings: tuple[str, ...], solver: str, tol: float = DEFAULT_TOLERANCE
) -> list[Case]:
    """Simulations I (noise-free motion types), II (TRM with noise, repeated) and III (0.3 s).

    Each is run under every reading of the paper's weights in ``readings``, from the PM3
    start with the paper's epsilon. The cases shown in Figs. 5-7 keep their arrays.
    """
    cases: list[Case] = []
    for reading in readings:
        if reading not in WEIGHT_READINGS and reading not in MODEL_ONLY_READINGS:
            known = ", ".join((*WEIGHT_READINGS, *MODEL_ONLY_READINGS))
            raise InputError(f"unknown weights reading or model {reading!r}; choose from {known}")
        weights = WEIGHT_READINGS.get(reading, {})
        common: dict[str, Any] = dict(
            reading=reading, tol=tol, solver=solver, max_iterations=settings.max_iterations, **weights
        )
        for name in SIMULATION_I_SCENARIOS:
            cases.append(Case("simulation-I", name, keep_arrays=name == "TRM", **common))
        for level, noise in enumerate(settings.noise_levels_mm):
            for repetition in range(settings.repetitions):
                keep = level == 0 and repetition == 0
                cases.append(Case("simulation-II", "TRM", noise, seed=1 + repetition, keep_arrays=keep, **common))
        cases.append(Case("simulation-III", "TM-0.3s", keep_arrays=True, **common))
    return cases


def parameter_cases(settings: StudySettings, solver: str) -> list[Case]:
    """The parameter study: every ``(w_t, w_r, epsilon, start)`` of the grids on each arc."""
    cases = []
    for scenario_name, noise, seed in settings.parameter_scenarios:
        for start in settings.starts:
            for tol in settings.tol_grid:
                for w_t in settings.weight_grid:
                    for w_r in settings.weight_grid:
                        cases.append(
                            Case(
                                "parameters", scenario_name, noise, seed=seed, reading="grid",
                                temporal_weight=w_t, rigid_weight=w_r, tol=tol, initial=start,
                                solver=solver, max_iterations=settings.max_iterations,
                            )
                        )  # fmt: skip
    return cases


@dataclass(frozen=True)
class StudyPlan:
    """A whole study: its settings, solver, readings and cases."""

    settings: StudySettings
    solver: str
    readings: tuple[str, ...]
    cases: tuple[Case, ...]

    def describe(self) -> dict[str, Any]:
        """JSON-ready description (for the report)."""
        s = asdict(self.settings)
        return {"solver": self.solver, "readings": list(self.readings), "cases": len(self.cases), **s}


def paper_study(
    settings: StudySettings = QUICK_SETTINGS,
    *,
    solver: str = "alternation",
    readings: tuple[str, ...] = ("paper-rigid", "paper-temporal"),
    parts: tuple[str, ...] = ("simulations", "parameters"),
    max_iterations: int | None = None,
) -> StudyPlan:
    """The paper's study as a plan of cases.

    Parameters
    ----------
    settings : StudySettings
        :data:`QUICK_SETTINGS` or :data:`FULL_SETTINGS` (or your own).
    solver : str
        Registered solver name; the paper's method is ``"alternation"``.
    readings : tuple of str
        Readings of the paper's weights to run Simulations I-III under.
    parts : tuple of {"simulations", "parameters"}
        Which parts to include.
    max_iterations : int, optional
        Override the settings' iteration cap. Without it, a solver other than the
        alternation keeps its own default cap (the settings' caps are the alternation's).
    """
    get_solver(solver)  # unknown names fail here, before any work
    unknown = set(parts) - {"simulations", "parameters"}
    if unknown:
        raise InputError(f"unknown study part(s) {', '.join(sorted(unknown))}; choose simulations, parameters")
    if max_iterations is not None:
        if max_iterations < 1:
            raise InputError(f"max_iterations must be >= 1, got {max_iterations}")
        settings = replace(settings, max_iterations=int(max_iterations))
    elif solver != "alternation":
        settings = replace(settings, max_iterations=None)
    cases: list[Case] = []
    if "simulations" in parts:
        cases += simulation_cases(settings, readings, solver)
    if "parameters" in parts:
        cases += parameter_cases(settings, solver)
    return StudyPlan(settings, solver, tuple(readings), tuple(cases))
