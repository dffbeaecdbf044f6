"""Run a study's cases on dask.distributed, writing results incrementally as Parquet.

Results live in a folder of Parquet part files, one row per case (:class:`CaseStore`).
Every finished case is buffered and flushed to a new part file at least every
``flush_seconds`` (and when the run ends or is interrupted), each file written to a
temporary name and renamed, so a run killed at any moment leaves only whole files. A new
run reads the case ids already stored and submits only the others: an interrupted study
resumes without redoing finished cases (failed cases are kept, and rerun only with
``retry_failed``).

dask is imported here only, inside the functions that need it.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import warnings
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..errors import InputError
from .cases import Case, failure_row, run_case_or_failure

__all__ = ["CaseStore", "RunSummary", "run_study"]


class CaseStore:
    """A folder of Parquet part files holding one row per finished case.

    Parameters
    ----------
    folder : Path
        Created if missing. Part files are ``part-<time>-<pid>-<n>.parquet``.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        if self.folder.exists() and not self.folder.is_dir():
            raise InputError(f"{self.folder}: exists and is not a folder")
        self.folder.mkdir(parents=True, exist_ok=True)
        self._written = 0

    def parts(self) -> list[Path]:
        """The part files, oldest first."""
        return sorted(self.folder.glob("part-*.parquet"))

    def append(self, rows: Sequence[dict[str, Any]]) -> Path | None:
        """Write ``rows`` as one new part file (atomically); returns its path."""
        if not rows:
            return None
        import pandas as pd

        self._written += 1
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%f")
        path = self.folder / f"part-{stamp}-{os.getpid()}-{self._written:05d}.parquet"
        tmp = path.with_name(f".{path.name}.tmp")
        pd.DataFrame(list(rows)).to_parquet(tmp, index=False)
        tmp.replace(path)
        return path

    def read(self, columns: Sequence[str] | None = None) -> Any:
        """All stored rows as a pandas DataFrame, the latest row of each case id only.

        A part file that cannot be read is an :class:`InputError` naming it.
        """
        import pandas as pd

        frames = []
        for part in self.parts():
            try:
                frame = pd.read_parquet(part)
            except Exception as exc:  # pyarrow raises several types for a damaged file
                raise InputError(f"{part}: not a readable Parquet file ({exc})") from None
            if columns is not None:
                frame = frame[[c for c in columns if c in frame.columns]]
            frames.append(frame)
        if not frames:
            return pd.DataFrame(columns=list(columns) if columns else ["case_id", "status"])
        table = pd.concat(frames, ignore_index=True)
        return table.drop_duplicates("case_id", keep="last").reset_index(drop=True)

    def finished(self, retry_failed: bool = False) -> set[str]:
        """Case ids already stored (without the failed ones when ``retry_failed``)."""
        table = self.read(columns=["case_id", "status"])
        if retry_failed:
            table = table[table["status"] != "failed"]
        return set(table["case_id"])


@dataclass(frozen=True)
class RunSummary:
    """What one call of :func:`run_study` did.

    Attributes
    ----------
    total : int
        Cases in the study.
    skipped : tuple of str
        Case ids already stored, not run again.
    ran : int
        Cases run and stored now (failed ones included).
    failed : int
        Of those, how many failed.
    remaining : int
        Cases still missing (non-zero only after an interruption).
    seconds : float
        Wall clock of the run.
    scheduler : str
        Address of the dask scheduler used.
    workers : int
        Workers the scheduler had at the start.
    """

    total: int
    skipped: tuple[str, ...]
    ran: int
    failed: int
    remaining: int
    seconds: float
    scheduler: str
    workers: int
    interrupted: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {
            "total": self.total, "skipped": len(self.skipped), "ran": self.ran, "failed": self.failed,
            "remaining": self.remaining, "seconds": round(self.seconds, 3), "scheduler": self.scheduler,
            "workers": self.workers, "interrupted": self.interrupted,
        }  # fmt: skip


def run_study(
    cases: Sequence[Case],
    store: CaseStore | str | Path,
    *,
    scheduler: str | None = None,
    n_workers: int | None = None,
    progress: bool = True,
    retry_failed: bool = False,
    flush_seconds: float = 1.0,
    history: str | Path | None = None,
    console: Any = None,
) -> RunSummary:
    """Run every case not yet in ``store`` on dask.distributed.

    Parameters
    ----------
    cases : sequence of Case
    store : CaseStore or path
        Where the rows go (and where finished cases are looked up).
    scheduler : str, optional
        Address of a running dask scheduler (``tcp://host:port``). Without it a
        LocalCluster of ``n_workers`` single-threaded worker processes is started and
        closed again.
    n_workers : int, optional
        Workers of the LocalCluster (default: the machine's cores).
    progress : bool
        Show a progress bar (cases done, failed, remaining).
    retry_failed : bool
        Run again the cases stored as failed.
    flush_seconds : float
        Longest time a finished row waits in memory before it is written.
    history : path, optional
        A JSON-lines file to which this run's :class:`RunSummary` is appended.

    Returns
    -------
    RunSummary
    """
    if not isinstance(store, CaseStore):
        store = CaseStore(store)
    ids = [c.case_id for c in cases]
    if len(set(ids)) != len(ids):
        raise InputError("the study has duplicate cases")
    done = store.finished(retry_failed=retry_failed)
    skipped = tuple(i for i in ids if i in done)
    todo = [c for c in cases if c.case_id not in done]
    start = time.perf_counter()
    ran = failed = 0
    interrupted = False
    cluster_info: dict[str, Any] = {"address": scheduler or "", "workers": 0}
    if console is None:
        from rich.console import Console

        console = Console(stderr=True)
    _announce(console, cases, skipped, done, len(todo))
    try:
        if todo:
            ran, failed = _run_on_dask(
                todo, store, scheduler, n_workers, progress, flush_seconds, len(skipped), console, cluster_info
            )
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        stored = store.finished()
        remaining = sum(1 for i in ids if i not in stored)
        if interrupted:
            ran = len(stored & set(c.case_id for c in todo))
        summary = RunSummary(
            total=len(cases), skipped=skipped, ran=ran, failed=failed, remaining=remaining,
            seconds=time.perf_counter() - start, scheduler=cluster_info["address"], workers=cluster_info["workers"],
            interrupted=interrupted,
        )  # fmt: skip
        if history is not None:
            _append_history(history, summary)
    return summary


#: Seconds to wait for a dask scheduler to answer (connection and handshake).
SCHEDULER_TIMEOUT_S = 30.0


def connect_scheduler(address: str, timeout_s: float = SCHEDULER_TIMEOUT_S) -> Any:
    """A dask Client of the scheduler at ``address``, or an InputError within ``timeout_s``
    (a listener that accepts the connection and never answers would otherwise hang dask)."""
    from dask.distributed import Client

    outcome: dict[str, Any] = {}

    def connect() -> None:
        try:
            outcome["client"] = Client(address, timeout=timeout_s)
        except BaseException as exc:  # handed to the caller's thread below
            outcome["error"] = exc

    thread = threading.Thread(target=connect, name="pm3opt-connect", daemon=True)
    thread.start()
    thread.join(timeout_s + 5.0)
    if thread.is_alive():
        raise InputError(f"--scheduler {address}: no answer within {timeout_s:g} s (is it a dask scheduler?)")
    if "error" in outcome:
        exc = outcome["error"]
        raise InputError(f"--scheduler {address}: cannot connect ({type(exc).__name__}: {exc})") from None
    return outcome["client"]


def _append_history(history: str | Path, summary: RunSummary) -> None:
    """Append one JSON line with the run's summary and its finishing time to ``history``."""
    entry = {"finished_utc": datetime.now(UTC).isoformat(timespec="seconds"), **summary.as_dict()}
    with open(history, "a", encoding="utf-8") as handle:
        handle.write(json.dumps(entry) + "\n")


def _announce(console: Any, cases: Sequence[Case], skipped: tuple[str, ...], done: set[str], todo: int) -> None:
    """Print what the study will run and what it skips."""
    console.print(f"study: {len(cases)} cases, {len(skipped)} already stored (skipped), {todo} to run")
    if skipped:
        groups = Counter(f"{c.study} {c.reading}" for c in cases if c.case_id in done)
        console.print("skipped: " + ", ".join(f"{name} x{count}" for name, count in sorted(groups.items())))


def _dask_client(scheduler: str | None, n_workers: int | None) -> tuple[Any, Any]:
    """A client of ``scheduler``, or of a new local cluster (returned too, to close it)."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        return connect_scheduler(scheduler), None
    workers = n_workers or os.cpu_count() or 1
    with warnings.catch_warnings():
        # the scheduler's HTTP endpoint moves to a free port when 8787 is taken; no dashboard is used
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.CRITICAL,  # a case's failure is recorded in its row instead
        )
    return Client(cluster), cluster


def _run_on_dask(
    todo: list[Case],
    store: CaseStore,
    scheduler: str | None,
    n_workers: int | None,
    progress: bool,
    flush_seconds: float,
    already: int,
    console: Any,
    cluster_info: dict[str, Any],
) -> tuple[int, int]:
    """Submit ``todo``, store rows as they finish; returns (ran, failed).

    ``cluster_info`` receives the scheduler's ``address`` and its number of ``workers``.
    """
    from dask.distributed import as_completed
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    client, cluster = _dask_client(scheduler, n_workers)
    ran = failed = 0
    buffer: list[dict[str, Any]] = []
    last_flush = last_line = time.monotonic()
    futures: list[Any] = []
    try:
        info = client.scheduler_info()
        cluster_info.update(address=str(info.get("address", scheduler or "")), workers=len(info.get("workers", {})))
        by_key = {}
        for case in todo:
            future = client.submit(run_case_or_failure, case, key=f"pm3opt-case-{case.case_id}", pure=False)
            by_key[future.key] = case
            futures.append(future)
        columns = (
            TextColumn("[bold]cases"), BarColumn(),
            TextColumn("done {task.fields[done]} · failed {task.fields[failed]} · remaining {task.fields[remaining]}"),
            TimeElapsedColumn(),
        )  # fmt: skip
        with Progress(*columns, console=console, disable=not progress) as bar:
            task = bar.add_task("cases", total=len(todo) + already, completed=already,
                                done=already, failed=0, remaining=len(todo))  # fmt: skip
            for future in as_completed(futures):
                case = by_key[future.key]
                row = future.result() if future.status == "finished" else failure_row(case, future.exception())
                failed += row["status"] == "failed"
                buffer.append(row)
                ran += 1
                future.release()
                if time.monotonic() - last_flush >= flush_seconds:
                    store.append(buffer)
                    buffer, last_flush = [], time.monotonic()
                bar.update(task, advance=1, done=already + ran - failed, failed=failed, remaining=len(todo) - ran)
                if progress and not console.is_terminal and time.monotonic() - last_line >= 10.0:
                    # no live bar outside a terminal: a plain line every 10 s instead
                    done_now = already + ran - failed
                    console.print(f"cases done {done_now} · failed {failed} · remaining {len(todo) - ran}")
                    last_line = time.monotonic()
    finally:
        store.append(buffer)
        for future in futures:
            if not future.done():
                future.cancel()
        client.close()
        if cluster is not None:
            cluster.close()
    return ran, failed
