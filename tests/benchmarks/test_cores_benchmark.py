"""benchmarks/cores.py: the same command under `taskset -c 0` and unpinned, side by side.

The end-to-end test times a tiny evaluation (two runs, ABBA of one pair) and checks the report:
identical outputs, a positive speed-up, the fixed costs. The comparison of outputs is tested on
its own, and bad flags give one-line errors.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import ROOT, one_line_error

SCRIPT = ROOT / "benchmarks" / "cores.py"

_spec = importlib.util.spec_from_file_location("cores_benchmark", SCRIPT)
cb = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cb)


def bench(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True, timeout=600)


@pytest.mark.skipif(
    shutil.which("taskset") is None or len(os.sched_getaffinity(0)) < 2, reason="needs taskset, 2 cores"
)
def test_a_tiny_evaluation_pinned_and_unpinned(tmp_path: Path) -> None:
    report = tmp_path / "cores.json"
    r = bench(
        "--repeats", "1", "--ceiling", "--json", str(report), "evaluate",
        "--target", "simple", "--methods", "fitness", "--tasks", "4", "--max-evals", "300", "--batch-runs", "2",
        cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "outputs identical: yes" in r.stdout and "fixed costs" in r.stdout, r.stdout
    res = json.loads(report.read_text())
    assert res["identical"] and res["speedup"] > 0 and res["cores"] == len(os.sched_getaffinity(0))
    modes = [x["mode"] for x in res["runs"]]
    assert modes == ["pinned", "unpinned"]
    pinned, unpinned = res["runs"]
    assert pinned["ran_on"] == "this process (cpu)"  # one core: the command's own process searches
    assert unpinned["ran_on"].startswith(f"{res['cores']} worker processes of this machine")
    assert r.stdout.strip().splitlines()[-1].startswith("cores evaluate pinned_s=")
    assert len(res["copies_s"]) == 1 and res["ceiling"] > 0 and "pinned copies at once" in r.stdout  # --ceiling
    assert not list(tmp_path.glob("cores_*"))


def test_outputs_that_differ_are_named() -> None:
    a = {"per_task.csv": b"x", "curves.csv": b"y"}
    assert cb.differences(a, dict(a)) == []
    assert cb.differences(a, {"per_task.csv": b"x", "curves.csv": b"z"}) == ["curves.csv"]
    assert cb.differences(a, {"per_task.csv": b"x"}) == ["curves.csv"]


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--repeats", "0", "evaluate", "--tasks", "1"], "--repeats 0 is out of range"),
        (["evaluate", "--tasks", "1", "--out", "x"], "--out is the benchmark's to set"),
        (["evaluate", "--tasks", "1", "--workers", "2"], "--workers is the benchmark's to set"),
    ],
)
def test_bad_flags_are_one_line_errors(tmp_path: Path, args, needle) -> None:
    one_line_error(bench(*args, cwd=tmp_path), needle)
