"""Studies: the paper's simulation and parameter study as grids of cases, run on dask.

- :mod:`~pm3opt.studies.cases`: one frozen :class:`Case` per reconstruction, the pure
  :func:`run_case`, and :func:`paper_study` (Simulations I-III and the parameter study);
- :mod:`~pm3opt.studies.runner`: :func:`run_study` on dask.distributed, results as Parquet
  (:class:`CaseStore`), resumable;
- :mod:`~pm3opt.studies.paper`: the paper's Tables 2 and 3 as data;
- :mod:`~pm3opt.studies.tables`, :mod:`~pm3opt.studies.figures`,
  :mod:`~pm3opt.studies.report`: the report folder.

dask is imported only when a study is run.
"""

from .cases import FULL_SETTINGS, QUICK_SETTINGS, Case, StudyPlan, StudySettings, paper_study, run_case
from .report import read_history, write_report
from .runner import CaseStore, RunSummary, run_study

__all__ = [
    "FULL_SETTINGS",
    "QUICK_SETTINGS",
    "Case",
    "CaseStore",
    "RunSummary",
    "StudyPlan",
    "StudySettings",
    "paper_study",
    "read_history",
    "run_case",
    "run_study",
    "write_report",
]
