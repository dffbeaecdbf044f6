"""``kill -9`` during the writing of a result: the output is the old complete result or the
new complete result, never a mix, and the next run removes what the killed one left.

Each command runs in a child process whose writers announce every step on stdout and pause
there (the writer functions of :mod:`pm3opt.io` wrapped in the child, the package itself
unchanged): "WRITING" with a file's temporary open, "WROTE" after its rename, "SWAPPED"
after the result folder took the place of the old one. The test kills the child with
SIGKILL at each announced step in turn, then classifies the output.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from pm3opt.cli import main
from pm3opt.commands.simulate import SIMULATION_FILES
from pm3opt.io import RECONSTRUCTION_FILES
from pm3opt.kim import KIM_IMPORT_FILES

KIM = Path(__file__).parents[1] / "pm3opt" / "data" / "kim"
LOG = KIM / "raw" / "Static_vert-3_Long-4_lat-5" / "MarkerLocationsGA_CouchShift_0.txt"
COORDS = KIM / "raw" / "co-ords.txt"
OLD = b"old result\n"

#: The child: pm3opt with announcing, pausing writers.
CHILD = r"""
import contextlib, sys, time
import pm3opt.io as io

PAUSE_S = 0.4
real_writer, real_put = io.atomic_writer, io.ResultFolder._put_in_place

@contextlib.contextmanager
def writer(path, newline=None):
    with real_writer(path, newline) as handle:
        print("WRITING", path, flush=True)
        time.sleep(PAUSE_S)
        yield handle
    print("WROTE", path, flush=True)
    time.sleep(PAUSE_S)

def put(out, tmp):
    real_put(out, tmp)
    print("SWAPPED", out, flush=True)
    time.sleep(PAUSE_S)

io.atomic_writer = writer
io.ResultFolder._put_in_place = staticmethod(put)
from pm3opt.cli import main
sys.exit(main(sys.argv[1:]))
"""


def child(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", CHILD, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)  # fmt: skip


def events(args: list[str]) -> list[str]:
    """The announced steps of an uninterrupted run."""
    proc = child(args)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0
    return [line.split()[0] for line in out.splitlines() if line.split()[:1] in (["WRITING"], ["WROTE"], ["SWAPPED"])]


def kill_at(args: list[str], step: int) -> None:
    """Run the child and SIGKILL it when it announces its ``step``-th step (1-based)."""
    proc = child(args)
    assert proc.stdout is not None
    seen = 0
    for line in proc.stdout:
        if line.split()[:1] in (["WRITING"], ["WROTE"], ["SWAPPED"]):
            seen += 1
            if seen == step:
                os.kill(proc.pid, signal.SIGKILL)
                break
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL


def complete(path: Path) -> bool:
    """A complete output file: JSON that parses, a CSV with a header and rows, TOML text."""
    text = path.read_text()
    if path.suffix == ".json":
        json.loads(text)
        return True
    if path.suffix == ".csv":
        lines = text.splitlines()
        return len(lines) >= 2 and all(line.count(",") == lines[0].count(",") for line in lines)
    return text.endswith("\n") and len(text) > 20


def state(paths: list[Path]) -> str:
    """'old' (every file the old bytes), 'new' (every file new and complete) or 'mix'."""
    if all(p.is_file() and p.read_bytes() == OLD for p in paths):
        return "old"
    if all(p.is_file() and p.read_bytes() != OLD and complete(p) for p in paths):
        return "new"
    return "mix: " + ", ".join(f"{p.name}={'missing' if not p.exists() else p.read_bytes()[:20]!r}" for p in paths)


def temporaries(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if ".pm3opt-" in p.name)


@pytest.fixture(scope="module")
def arc(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("arc")
    assert main(["simulate", "--scenario", "TRM", "--frames", "12", "--noise-mm", "0.2", "--out", str(folder)]) == 0
    return folder


def inputs(arc: Path) -> list[str]:
    return ["--geometry", str(arc / "geometry.toml"), "--reference", str(arc / "reference.csv"),
            "--detections", str(arc / "detections.csv")]  # fmt: skip


def _tiff(root: Path) -> Path:
    from pm3opt.geometry import Geometry
    from pm3opt.io import write_reference
    from pm3opt.simulate.images import TWO_MARKER_REFERENCE_MM, write_image

    small = Geometry(columns=128, rows=96, center_col=63.5, center_row=47.5, pixel_mm=3.0)
    folder = root / "tiff"
    folder.mkdir(exist_ok=True)
    rows = ["frame,time_s,gantry_deg,file"]
    for k in range(3):
        write_image(folder / f"f{k}.tif", np.full((small.rows, small.columns), 30000, np.uint16))
        rows.append(f"{k},{k * 0.5},{10.0 * k},f{k}.tif")
    (folder / "frames.csv").write_text("\n".join(rows) + "\n")
    (root / "geometry.toml").write_text(small.to_toml())
    write_reference(root / "reference.csv", TWO_MARKER_REFERENCE_MM)
    return folder


#: name -> (command line given the arc and a scratch folder, output folder or file, owned names)
Case = Callable[[Path, Path], tuple[list[str], Path, tuple[str, ...]]]
CASES: dict[str, Case] = {
    "reconstruct": lambda arc, tmp: (["reconstruct", *inputs(arc), "--out", str(tmp / "out")], tmp / "out",
                                     RECONSTRUCTION_FILES),
    "simulate": lambda arc, tmp: (["simulate", "--scenario", "TM", "--frames", "8", "--out", str(tmp / "out")],
                                  tmp / "out", SIMULATION_FILES),
    "import-kim": lambda arc, tmp: (["import-kim", "--log", str(LOG), "--coords", str(COORDS), "--out",
                                     str(tmp / "out")], tmp / "out", KIM_IMPORT_FILES),
    "compare": lambda arc, tmp: (["compare", *inputs(arc), "--formulations", "alternation,fast", "--out",
                                  str(tmp / "out")], tmp / "out", ("compare.csv", "compare.json")),
    "evaluate": lambda arc, tmp: (["evaluate", "--truth", str(arc / "truth.csv"), "--trajectory",
                                   str(arc / "truth.csv"), "--out", str(tmp / "out" / "m.json")], tmp / "out",
                                  ("m.json",)),
    "certify": lambda arc, tmp: (["certify", *inputs(arc), "--solver", "fast", "--json",
                                  str(tmp / "out" / "c.json")], tmp / "out", ("c.json",)),
    "bound": lambda arc, tmp: (["bound", "--geometry", str(arc / "geometry.toml"), "--reference",
                                str(arc / "reference.csv"), "--truth", str(arc / "truth.csv"), "--out",
                                str(tmp / "out")], tmp / "out", ("bound.csv", "bound.json")),
    "detect": lambda arc, tmp: (["detect", "--geometry", str(tmp / "geometry.toml"), "--reference",
                                 str(tmp / "reference.csv"), "--images", str(_tiff(tmp)), "--out",
                                 str(tmp / "out" / "d.csv")], tmp / "out", ("d.csv",)),
}  # fmt: skip


def check_kills(name: str, arc: Path, tmp: Path, steps: list[int] | None = None) -> list[str]:
    """Kill the command at each of its steps; returns the states seen (old/new)."""
    args, out, owned = CASES[name](arc, tmp)
    out.mkdir(parents=True, exist_ok=True)

    def fresh_old() -> None:
        for entry in out.iterdir():
            if entry.is_dir():
                import shutil

                shutil.rmtree(entry)
            else:
                entry.unlink()
        for file in owned:
            (out / file).write_bytes(OLD)
        (out / "notes.txt").write_text("a file of the user's")

    fresh_old()
    announced = events(args)
    assert state([out / f for f in owned]) == "new"
    seen = []
    for step in steps or range(1, len(announced) + 1):
        fresh_old()
        kill_at(args, step)
        result = state([out / f for f in owned])
        assert result in ("old", "new"), f"{name}, killed at step {step} ({announced[step - 1]}): {result}"
        assert (out / "notes.txt").read_text() == "a file of the user's"
        seen.append(result)
        assert main(args) == 0  # the next run completes and removes the killed run's temporaries
        assert state([out / f for f in owned]) == "new"
        assert temporaries(tmp) == []
    return seen


def test_kill9_reconstruct_fast_subset(arc, tmp_path):
    """The default run: reconstruct killed while its first file is open and after the swap."""
    seen = check_kills("reconstruct", arc, tmp_path, steps=[1, 7])
    assert seen == ["old", "new"]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
def test_kill9_every_step_of_every_result_writing_command(name, arc, tmp_path):
    seen = check_kills(name, arc, tmp_path)
    print(f"{name}: killed at {len(seen)} steps, {seen.count('old')} old, {seen.count('new')} new, 0 mixed")
    assert "old" in seen and "new" in seen
