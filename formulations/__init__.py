"""Cross-check formulations of the 6-DoF PM3 problem, and the one registry of them.

:data:`FORMULATIONS` maps a name to ``run(problem, **options) -> Result``. It holds

- every production solver of the one registry, :mod:`pm3opt.solvers`, except ``"pm3"``
  (translation only, a different problem), so a solver registered there appears here too;
- ``"qp-alternation"``: the alternation with the Y-step solved as a cvxpy QP
  (:mod:`formulations.qp_ystep`);
- ``"ipopt"``: the joint problem (Y, R, T) in casadi, solved by IPOPT
  (:mod:`formulations.ipopt_joint`).

All of them minimise the same F, with the problem's optional weights
(``data_weights``, ``interval_weights``, ``temporal_axis_weights``), and return the core's
:class:`~pm3opt.result.Result`. Modules are imported only when a formulation is run, so
importing this package does not import cvxpy or casadi. This package registers its
solvers with the core through the ``pm3opt.solvers`` entry point
(:func:`~formulations.registry.register_solvers`).

Examples
--------
>>> from formulations import FORMULATIONS
>>> "alternation" in FORMULATIONS and "qp-alternation" in FORMULATIONS and "ipopt" in FORMULATIONS
True
"""

from .registry import (
    COMPARISON_COLUMNS,
    FORMULATIONS,
    Comparison,
    compare_formulations,
    formulation_names,
    register_solvers,
    run_formulation,
)

__all__ = [
    "COMPARISON_COLUMNS",
    "FORMULATIONS",
    "Comparison",
    "compare_formulations",
    "formulation_names",
    "register_solvers",
    "run_formulation",
]
