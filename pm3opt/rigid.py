"""Rigid transforms: the names of :mod:`pm3opt.so3` under their earlier module.

Kept so that ``from pm3opt.rigid import horn_absolute_orientation`` goes on working; new
code imports :mod:`pm3opt.so3`.
"""

from .so3 import (
    angles_deg_from_matrix,
    horn_absolute_orientation,
    matrix_from_angles_deg,
    matrix_from_quaternion,
    quaternion_from_matrix,
)

__all__ = [
    "angles_deg_from_matrix",
    "horn_absolute_orientation",
    "matrix_from_angles_deg",
    "matrix_from_quaternion",
    "quaternion_from_matrix",
]
