"""Tables 2 and 3 in the paper's layout, ours beside the paper's, and the parameter study.

All functions take the study's result rows (a pandas DataFrame as read by
:meth:`~pm3opt.studies.runner.CaseStore.read`) and return plain data plus Markdown text.
Repeated runs (Simulation II) are averaged per metric, as the paper did ("mean RMS errors
over these runs").
"""

from __future__ import annotations

import math
from typing import Any

from .paper import TABLE2, TABLE3, TABLE3_SIMULATION_I_BOUND_DEG, PaperRow

__all__ = [
    "MATCH_RULE",
    "TABLE2_COLUMNS",
    "TABLE3_AXES",
    "markdown_table",
    "matches_paper",
    "parameter_summary",
    "simulation_means",
    "table2",
    "table3",
    "weights_question",
]

#: Table 2 columns: (metric, header).
TABLE2_COLUMNS = (
    ("rms_lr_mm", "LR"), ("rms_ap_mm", "AP"), ("rms_si_mm", "SI"), ("rms_3d_mm", "3D"),
    ("pct_over_1.0mm", ">1.0 mm %"), ("pct_over_3.0mm", ">3.0 mm %"),
)  # fmt: skip
#: Table 3 axes: (axis key, header).
TABLE3_AXES = (("lr", "LR (pitch)"), ("ap", "AP (yaw)"), ("si", "SI (roll)"))

#: When a value of ours counts as reproducing the paper's.
MATCH_RULE = "|ours - paper| <= max(25 % of paper, 0.05 mm) for mm, max(25 %, 0.1 deg) for degrees"


def matches_paper(ours: float, paper: float, unit: str = "mm") -> bool:
    """Whether ``ours`` reproduces ``paper`` by :data:`MATCH_RULE`."""
    floor = 0.05 if unit == "mm" else 0.1
    return bool(abs(ours - paper) <= max(0.25 * abs(paper), floor))


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A GitHub-flavoured Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    value = float(value)
    if value != 0 and abs(value) < 10.0 ** (-digits + 1):
        return f"{value:.1e}"
    return f"{value:.{digits}f}"


def simulation_means(rows: Any) -> Any:
    """Mean of every numeric metric over the repetitions of each simulation row.

    Returns a DataFrame indexed by (study, scenario, noise_mm, reading) with the means and
    ``runs``, ``converged_runs``, ``failed_runs``, ``iterations_mean``, ``seconds_mean``.
    """
    import pandas as pd

    sims = rows[rows["study"].str.startswith("simulation")]
    keys = ["study", "scenario", "noise_mm", "reading"]
    if sims.empty:
        return pd.DataFrame(columns=[*keys, "runs"]).set_index(keys)
    ok = sims[sims["status"] != "failed"]
    numeric = [c for c in ok.columns if c not in keys and pd.api.types.is_numeric_dtype(ok[c]) and c != "seed"]
    means = ok.groupby(keys)[numeric].mean(numeric_only=True)
    counts = sims.groupby(keys).agg(
        runs=("case_id", "size"),
        converged_runs=("converged", lambda c: int(c.astype(bool).sum())),
        failed_runs=("status", lambda s: int((s == "failed").sum())),
    )
    out = counts.join(means, how="left")
    out["iterations_mean"] = out.get("iterations")
    out["seconds_mean"] = out.get("seconds")
    return out


def _lookup(means: Any, row: PaperRow, reading: str) -> Any:
    key = (row.study, row.scenario, row.noise_mm, reading)
    if key in means.index:
        return means.loc[key]
    return None


def table2(rows: Any, reading: str) -> tuple[list[dict[str, Any]], str]:
    """Table 2 for one reading of the weights: ours (paper's) per cell.

    Returns
    -------
    records : list of dict
        One per paper row: ``study``, ``label``, ``reading``, ``<metric>`` (ours, mean over
        runs), ``paper_<metric>``, ``runs``, ``converged_runs``, ``iterations_mean``.
    markdown : str
    """
    means = simulation_means(rows)
    records, lines = [], []
    for prow in TABLE2:
        ours = _lookup(means, prow, reading)
        record: dict[str, Any] = {"study": prow.study, "label": prow.label, "reading": reading}
        cells = [prow.study, prow.label]
        for metric, _ in TABLE2_COLUMNS:
            value = None if ours is None else float(ours[metric])
            record[metric] = value
            record[f"paper_{metric}"] = prow.values[metric]
            digits = 1 if metric.startswith("pct") else 3
            cells.append(f"{_fmt(value, digits)} ({_fmt(prow.values[metric], digits)})")
        record["runs"] = 0 if ours is None else int(ours["runs"])
        record["converged_runs"] = 0 if ours is None else int(ours["converged_runs"])
        record["iterations_mean"] = None if ours is None else float(ours["iterations_mean"])
        cells += [
            str(record["runs"]), str(record["converged_runs"]),
            "–" if record["iterations_mean"] is None else f"{record['iterations_mean']:.0f}",
        ]  # fmt: skip
        records.append(record)
        lines.append(cells)
    header = ["case", "motion", *[f"{h} ours (paper)" for _, h in TABLE2_COLUMNS], "runs", "converged", "iterations"]
    return records, markdown_table(header, lines)


def table3(rows: Any, reading: str) -> tuple[list[dict[str, Any]], str]:
    """Table 3 for one reading: mean ± std of the absolute angle errors, ours (paper's).

    Simulation I rows are every noise-free motion type, against the paper's bound
    (< 1e-3 deg); Simulation II rows are the four noise levels.
    """
    means = simulation_means(rows)
    records, lines = [], []
    sim1 = [p for p in TABLE2 if p.study == "simulation-I"]
    bound = f"< {TABLE3_SIMULATION_I_BOUND_DEG:g}"
    for prow in [*sim1, *TABLE3]:
        ours = _lookup(means, prow, reading)
        record: dict[str, Any] = {"study": prow.study, "label": prow.label, "reading": reading}
        cells = [prow.study, prow.label]
        for axis, _ in TABLE3_AXES:
            mean_key, std_key = f"rot_{axis}_abs_mean_deg", f"rot_{axis}_abs_std_deg"
            mean = None if ours is None else float(ours[mean_key])
            std = None if ours is None else float(ours[std_key])
            record[mean_key], record[std_key] = mean, std
            if prow.study == "simulation-I":
                paper_text = bound
                record[f"paper_{mean_key}"] = None
            else:
                record[f"paper_{mean_key}"] = prow.values[mean_key]
                record[f"paper_{std_key}"] = prow.values[std_key]
                paper_text = f"{prow.values[mean_key]:.2f} ± {prow.values[std_key]:.2f}"
            ours_text = "–" if mean is None else f"{_fmt(mean, 2)} ± {_fmt(std, 2)}"
            cells.append(f"{ours_text} ({paper_text})")
        records.append(record)
        lines.append(cells)
    header = ["case", "motion", *[f"{h} ours (paper), deg" for _, h in TABLE3_AXES]]
    return records, markdown_table(header, lines)


def weights_question(rows: Any, readings: tuple[str, ...]) -> tuple[list[dict[str, Any]], str]:
    """Which reading of the weights reproduces which paper value.

    Compares the 3D RMS of every Table 2 row and the mean absolute angle error (averaged
    over the three axes) of every Table 3 Simulation II row, under each reading, with the
    paper's value by :data:`MATCH_RULE`.
    """
    means = simulation_means(rows)
    records: list[dict[str, Any]] = []
    for prow in TABLE2:
        records.append(_question_record(means, prow, readings, "rms_3d_mm", "3D RMS, mm", "mm",
                                        prow.values["rms_3d_mm"]))  # fmt: skip
    for prow in TABLE3:
        paper = sum(float(prow.values[f"rot_{a}_abs_mean_deg"] or 0.0) for a, _ in TABLE3_AXES) / 3
        records.append(_question_record(means, prow, readings, "rot_abs_mean_deg", "angle error, deg", "deg", paper))
    header = ["case", "quantity", "paper", *readings, "closer"]
    lines = []
    for r in records:
        cells = [r["label"], r["quantity"], _fmt(r["paper"])]
        for reading in readings:
            value = r[reading]
            mark = " ✓" if r[f"{reading}_matches"] else ""
            cells.append(_fmt(value) + mark)
        cells.append(r["closer"] or "–")
        lines.append(cells)
    text = markdown_table(header, lines)
    return records, text


def _question_record(
    means: Any, prow: PaperRow, readings: tuple[str, ...], metric: str, quantity: str, unit: str, paper: Any
) -> dict[str, Any]:
    record: dict[str, Any] = {"label": f"{prow.study} {prow.label}", "quantity": quantity, "paper": paper}
    best, best_gap = None, math.inf
    for reading in readings:
        ours = _lookup(means, prow, reading)
        if ours is None:
            value = None
        elif metric == "rot_abs_mean_deg":
            value = float(sum(ours[f"rot_{a}_abs_mean_deg"] for a, _ in TABLE3_AXES) / 3)
        else:
            value = float(ours[metric])
        record[reading] = value
        ok = value is not None and paper is not None and matches_paper(value, float(paper), unit)
        record[f"{reading}_matches"] = ok
        if value is not None and paper is not None and abs(value - paper) < best_gap:
            best, best_gap = reading, abs(value - paper)
    record["closer"] = best
    return record


def parameter_summary(rows: Any) -> tuple[Any, str]:
    """The parameter study: per start, the best (w_t, w_r, epsilon) and the paper's settings.

    "Best overall" is the lowest 3D RMS averaged over the parameter-study arcs; ties go
    to fewer iterations. Returns the per-setting means (DataFrame) and Markdown text.
    """
    import pandas as pd

    grid = rows[(rows["study"] == "parameters") & (rows["status"] != "failed")]
    keys = ["initial", "temporal_weight", "rigid_weight", "tol"]
    if grid.empty:
        return pd.DataFrame(columns=keys), "No parameter-study cases were run.\n"
    per = grid.groupby(keys).agg(
        rms_3d_mm=("rms_3d_mm", "mean"), rot_abs_mean_deg=("rot_lr_abs_mean_deg", "mean"),
        iterations=("iterations", "mean"), seconds=("seconds", "mean"),
        converged=("converged", lambda c: float(c.astype(bool).mean())), arcs=("case_id", "size"),
    ).reset_index()  # fmt: skip
    axes_abs = [f"rot_{axis}_abs_mean_deg" for axis, _ in TABLE3_AXES]
    rot = grid.assign(rot_abs=grid[axes_abs].mean(axis=1))
    per["rot_abs_mean_deg"] = rot.groupby(keys)["rot_abs"].mean().to_numpy()
    header = ["start", "setting", "w_t", "w_r", "epsilon", "3D RMS mm", "angle err deg", "iterations", "seconds",
              "converged"]  # fmt: skip
    lines = []

    def line(start: str, name: str, r: Any) -> list[str]:
        return [start, name, f"{r['temporal_weight']:g}", f"{r['rigid_weight']:g}", f"{r['tol']:g}",
                _fmt(r["rms_3d_mm"]), _fmt(r["rot_abs_mean_deg"], 2), f"{r['iterations']:.0f}",
                f"{r['seconds']:.3f}", f"{100 * r['converged']:.0f} %"]  # fmt: skip

    for start in sorted(per["initial"].unique()):
        sub = per[per["initial"] == start].sort_values(["rms_3d_mm", "iterations"])
        lines.append(line(start, "best", sub.iloc[0]))
        for name, w_t, w_r in (("paper-rigid", 1e-6, 1.0), ("paper-temporal", 1.0, 1e-6)):
            hit = sub[(sub["temporal_weight"] == w_t) & (sub["rigid_weight"] == w_r) & (sub["tol"] == 5e-7)]
            if not hit.empty:
                lines.append(line(start, name, hit.iloc[0]))
    best = per.sort_values(["rms_3d_mm", "iterations"]).iloc[0]
    text = markdown_table(header, lines)
    text += (
        f"\n\nBest overall: start {best['initial']}, w_t = {best['temporal_weight']:g}, "
        f"w_r = {best['rigid_weight']:g}, epsilon = {best['tol']:g}: 3D RMS {best['rms_3d_mm']:.3f} mm, "
        f"{best['iterations']:.0f} iterations, {best['seconds']:.3f} s per arc "
        f"(mean over {int(best['arcs'])} arc(s)).\n"
    )
    return per, text
