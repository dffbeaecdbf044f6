"""The one result type every solver returns, production path or cross-check."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .rigid import angles_deg_from_matrix, quaternion_from_matrix

__all__ = ["Result"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Result:
    """Solution of a :class:`~pm3opt.problem.Problem` by one solver.

    Attributes
    ----------
    solver : str
        Registry name of the solver that produced it.
    points_mm : ndarray, shape (N, n, 3)
        ``Y``, the reconstructed point positions.
    rotations : ndarray, shape (N, 3, 3)
        ``R_k``.
    translations_mm : ndarray, shape (N, 3)
        ``T_k``.
    objective : float
        ``F(Y, R, T)`` at the returned point, for the problem's weights.
    objective_history : ndarray, shape (iterations + 1,)
        ``F`` at the start and after each iteration (solvers without iterations of their
        own give what they can, at least the final value).
    iterations : int
    status : str
        ``"converged"`` or ``"max_iterations"`` for the project's own solvers; a
        modelling-language solver's own status (for example IPOPT's) otherwise.
    converged : bool
        Whether the solver's own success criterion was met.
    seconds : float
        Wall-clock time of the solve, set-up included.
    log : tuple of str
        Human-readable notes from the run.
    info : dict
        Solver-specific extras (tolerances, norms, ...), JSON-serialisable.
    """

    solver: str
    points_mm: FloatArray
    rotations: FloatArray
    translations_mm: FloatArray
    objective: float
    objective_history: FloatArray
    iterations: int
    status: str
    converged: bool
    seconds: float
    log: tuple[str, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def quaternions(self) -> FloatArray:
        """``(w, x, y, z)`` of each ``R_k``, shape (N, 4), ``w >= 0``."""
        return quaternion_from_matrix(self.rotations)

    @property
    def angles_deg(self) -> FloatArray:
        """Contract angles ``(rot_lr, rot_ap, rot_si)`` in degrees, shape (N, 3)."""
        return angles_deg_from_matrix(self.rotations)

    def summary(self) -> dict[str, Any]:
        """The JSON-ready summary (without the arrays)."""
        return {
            "solver": self.solver,
            "status": self.status,
            "converged": bool(self.converged),
            "objective": float(self.objective),
            "iterations": int(self.iterations),
            "seconds": float(self.seconds),
            "log": list(self.log),
            **self.info,
        }

    def write(
        self,
        out_dir: str | Path,
        problem: Any,
        extra_summary: dict[str, Any] | None = None,
        pose_sd: FloatArray | None = None,
    ) -> None:
        """Write ``trajectory.csv``, ``poses.csv`` and ``summary.json`` into ``out_dir``.

        Each file is written atomically.

        Parameters
        ----------
        out_dir : str or Path
            Output folder, created if missing.
        problem : Problem
            The problem this result solves (frames, times, angles and weights for the files).
        extra_summary : dict, optional
            More entries for ``summary.json`` (for example the weights reading).
        pose_sd : ndarray, shape (N, 6), optional
            Per-frame standard deviations, written as the contract's optional ``poses.csv``
            columns ``t_lr_sd_mm, ..., rot_si_sd_deg`` (:data:`~pm3opt.io.POSE_SD_COLUMNS`).
        """
        from .io import POSE_SD_COLUMNS, POSES_COLUMNS, write_csv, write_json, write_trajectory

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_trajectory(out / "trajectory.csv", problem.frame, problem.time_s, problem.gantry_deg, self.points_mm)
        angles, quats = self.angles_deg, self.quaternions
        sd = np.zeros((problem.n_frames, 0)) if pose_sd is None else np.asarray(pose_sd, dtype=float)
        rows = (
            (
                int(problem.frame[k]),
                problem.time_s[k],
                problem.gantry_deg[k],
                *self.translations_mm[k],
                *angles[k],
                *quats[k],
                *sd[k],
            )
            for k in range(problem.n_frames)
        )
        columns = POSES_COLUMNS if pose_sd is None else (*POSES_COLUMNS, *POSE_SD_COLUMNS)
        write_csv(out / "poses.csv", columns, rows)
        summary = self.summary()
        summary.update(
            {
                "temporal_weight": problem.temporal_weight,
                "rigid_weight": problem.rigid_weight,
                "frames": problem.n_frames,
                "points": problem.n_points,
                "detections": int(problem.mask.sum()),
                "frames_without_detection": problem.frames_without_detection,
            }
        )
        if extra_summary:
            summary.update(extra_summary)
        write_json(out / "summary.json", summary)
