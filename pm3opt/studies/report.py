"""Write the reproduction report folder from a study's stored rows.

``report.md`` holds Tables 2 and 3 (ours beside the paper's, for each reading of the
weights), the weights question answered with the numbers, the parameter study and the
run history; the tables are also written as CSV, and the figures as PNG.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..io import write_json
from .cases import StudyPlan
from .figures import plot_heatmaps, plot_study_figures
from .paper import PAPER_PARAMETERS, ROTATION_ERROR_READING
from .tables import MATCH_RULE, parameter_summary, table2, table3, weights_question

__all__ = ["write_report"]


def _write_csv(path: Path, records: list[dict[str, Any]]) -> None:
    import pandas as pd

    tmp = path.with_name(f".{path.name}.tmp")
    pd.DataFrame(records).to_csv(tmp, index=False)
    tmp.replace(path)


def _verdict(records: list[dict[str, Any]], readings: tuple[str, ...]) -> str:
    lines = []
    for reading in readings:
        hits = [r for r in records if r.get(f"{reading}_matches")]
        lines.append(f"- `{reading}` reproduces {len(hits)} of {len(records)} paper values.")
    neither = [r for r in records if not any(r.get(f"{reading}_matches") for reading in readings)]
    if neither:
        items = "; ".join(
            f"{r['label']} ({r['quantity']}: paper {r['paper']:.3g}, "
            + ", ".join(f"{reading} {r[reading]:.3g}" if r[reading] is not None else f"{reading} –"
                        for reading in readings)
            + ")"
            for r in neither
        )  # fmt: skip
        lines.append(f"- Neither reading reproduces: {items}.")
    else:
        lines.append("- Every paper value is reproduced by at least one reading.")
    counts = {reading: sum(1 for r in records if r.get(f"{reading}_matches")) for reading in readings}
    best = max(counts.values()) if counts else 0
    winners = [r for r, c in counts.items() if c == best]
    if len(winners) == 1 and best > 0:
        lines.append(f"- Overall, `{winners[0]}` is the reading that reproduces the paper best ({best} values).")
    else:
        lines.append("- Overall, no single reading reproduces the paper better than the other.")
    return "\n".join(lines)


def _header(rows: Any, plan: StudyPlan, ids: set[str], cap: str) -> tuple[list[str], int, int]:
    """The report's opening lines, the failed and missing case counts."""
    settings = plan.settings
    failed = int((rows["status"] == "failed").sum()) if not rows.empty else 0
    not_converged = int((~rows["status"].isin(["converged", "failed"])).sum()) if not rows.empty else 0
    missing = len(ids) - len(rows)
    case_seconds = float(rows["seconds"].sum()) if "seconds" in rows else 0.0
    parts = [
        "# Reproduction of the paper's simulation study",
        "",
        f"Study `{settings.name}`, solver `{plan.solver}`, iteration cap {cap}, "
        f"stopping threshold epsilon {PAPER_PARAMETERS['epsilon']:g} (Simulations I-III, PM3 start), "
        f"{settings.repetitions} seeded noise realisations per level in Simulation II.",
        "",
        f"Cases: {len(ids)} in the study, {len(rows)} stored, {missing} missing, {failed} failed, "
        f"{not_converged} not converged (iteration cap, or the solver's own stop); "
        f"solver time summed over cases {case_seconds:.1f} s.",
        "",
        f"Angle errors (Table 3) are read as {ROTATION_ERROR_READING}. "
        "Cells show ours (paper's); Simulation II values are means over the repetitions.",
        "",
    ]
    return parts, failed, missing


def _tables(rows: Any, plan: StudyPlan, out: Path, cap: str) -> list[str]:
    """Tables 2 and 3 per reading and the weights question (CSV files written beside)."""
    parts: list[str] = []
    for reading in plan.readings:
        records2, text2 = table2(rows, reading)
        records3, text3 = table3(rows, reading)
        _write_csv(out / f"table2-{reading}.csv", records2)
        _write_csv(out / f"table3-{reading}.csv", records3)
        parts += [f"## Table 2, weights `{reading}`", "", "RMS errors (mm) and percentage of time with 3D error "
                  "above 1.0 and 3.0 mm.", "", text2, ""]  # fmt: skip
        parts += [f"## Table 3, weights `{reading}`", "", text3, ""]
    if not plan.readings:
        return parts
    records_q, text_q = weights_question(rows, plan.readings)
    _write_csv(out / "weights-question.csv", records_q)
    parts += [
        "## The weights question", "",
        "The paper gives alpha = 1, beta = 1e-6 without fixing which term each weights; "
        "`paper-rigid` puts 1 on the rigid term and 1e-6 on the temporal term, `paper-temporal` the "
        f"other way round. A value is reproduced (✓) when {MATCH_RULE}.", "",
        text_q, "", _verdict(records_q, plan.readings), "",
    ]  # fmt: skip
    sims = rows[rows["study"].str.startswith("simulation")]
    for reading in plan.readings:
        mine = sims[sims["reading"] == reading]
        capped = int((~mine["status"].isin(["converged", "failed"])).sum())
        if capped:
            parts += [
                f"Under `{reading}`, {capped} of {len(mine)} simulation cases stopped before epsilon was met "
                f"(iteration cap {cap}, or the solver's own stop): their errors are those of `{plan.solver}` "
                "stopped there, not of the minimum of F.",
                "",
            ]
    return parts


def _parameters_and_figures(rows: Any, plan: StudyPlan, out: Path) -> list[str]:
    """The parameter study's section and the figures' list (files written beside)."""
    settings = plan.settings
    per_setting, text_p = parameter_summary(rows)
    if not per_setting.empty:
        _write_csv(out / "parameters.csv", per_setting.to_dict("records"))
    scenarios = ", ".join(f"{s} noise {n:g} mm seed {seed}" for s, n, seed in settings.parameter_scenarios)
    grid = ", ".join(f"{w:g}" for w in settings.weight_grid)
    tols = ", ".join(f"{t:g}" for t in settings.tol_grid)
    parts = [
        "## Parameter study", "",
        f"w_t and w_r over {{{grid}}}, epsilon over {{{tols}}}, from the trivial start (R = I, T = 0, "
        f"`identity`) and the PM3 start, on {scenarios}; means over the arcs. Heatmaps: "
        "`parameters-<start>-<metric>.png`.", "", text_p,
    ]  # fmt: skip
    figures: list[Path] = []
    if not rows.empty:
        for reading in plan.readings:
            figures += plot_study_figures(rows, out, reading)
        figures += plot_heatmaps(per_setting, out)
    return [*parts, "## Figures", "", *[f"- `{p.name}`" for p in figures], ""]


def _runs(history: list[dict[str, Any]]) -> list[str]:
    """The table of runs."""
    parts = ["## Runs", "", "| finished (UTC) | cases | skipped | ran | failed | remaining | seconds | "
             "scheduler | workers | interrupted |", "|" + " --- |" * 10]  # fmt: skip
    for h in history:
        parts.append(
            f"| {h.get('finished_utc', '')} | {h['total']} | {h['skipped']} | {h['ran']} | {h['failed']} | "
            f"{h['remaining']} | {h['seconds']:.1f} | {h['scheduler']} | {h['workers']} | {h['interrupted']} |"
        )
    return [*parts, ""]


def write_report(rows: Any, plan: StudyPlan, out_dir: str | Path, history: list[dict[str, Any]] | None = None) -> str:
    """Write the report folder; returns the Markdown of ``report.md``.

    Parameters
    ----------
    rows : DataFrame
        The stored rows; only the cases of ``plan`` are used.
    plan : StudyPlan
    out_dir : path
        Receives ``report.md``, ``table2-<reading>.csv``, ``table3-<reading>.csv``,
        ``weights-question.csv``, ``parameters.csv``, ``study.json`` and the figures.
    history : list of dict, optional
        The run history (one entry per :func:`~pm3opt.studies.runner.run_study` call).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ids = {c.case_id for c in plan.cases}
    rows = rows[rows["case_id"].isin(ids)]
    cap = "the solver's default" if plan.settings.max_iterations is None else str(plan.settings.max_iterations)
    parts, failed, missing = _header(rows, plan, ids, cap)
    parts += _tables(rows, plan, out, cap)
    parts += _parameters_and_figures(rows, plan, out)
    if history:
        parts += _runs(history)
    text = "\n".join(parts)
    tmp = out / ".report.md.tmp"
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out / "report.md")
    write_json(out / "study.json", {**plan.describe(), "stored": len(rows), "failed": failed, "missing": missing})
    return text


def read_history(path: str | Path) -> list[dict[str, Any]]:
    """The run history written by :func:`~pm3opt.studies.runner.run_study` (JSON lines)."""
    path = Path(path)
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
