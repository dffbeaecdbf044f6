"""pm3opt: 6-DoF Projection Marker Matching (PM3), a reference implementation.

Data flows one way: contract files -> :class:`Problem` -> solver -> :class:`Result` ->
metrics and files. Heavy dependencies (cvxpy, casadi, OpenCV, pydicom) are imported only
by the modules that need them.
"""

from .alternation import solve_alternation
from .errors import InputError, SolverError
from .geometry import Geometry, kv_source_angle_deg
from .metrics import rotation_errors, trajectory_errors
from .pm3 import pm3_translations, solve_pm3
from .problem import DEFAULT_TOLERANCE, WEIGHT_READINGS, Problem, objective, objective_terms
from .result import Result
from .so3 import angles_deg_from_matrix, horn_absolute_orientation, matrix_from_angles_deg
from .ystep import YStep

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_TOLERANCE",
    "WEIGHT_READINGS",
    "Geometry",
    "InputError",
    "Problem",
    "Result",
    "SolverError",
    "YStep",
    "angles_deg_from_matrix",
    "horn_absolute_orientation",
    "kv_source_angle_deg",
    "matrix_from_angles_deg",
    "objective",
    "objective_terms",
    "pm3_translations",
    "rotation_errors",
    "solve_alternation",
    "solve_pm3",
    "trajectory_errors",
]
