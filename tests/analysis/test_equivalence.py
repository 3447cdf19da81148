"""torchbc.analysis.equivalence: the paired tests that judge a regenerated replication, and the
committed judgement of the own-arithmetic regeneration (results/arithmetic) re-derived from its files."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import ROOT

from torchbc.analysis.equivalence import _tost, compare, holm, pooled

ARITH = ROOT / "results" / "arithmetic"


def write(folder: Path, rows: "list[tuple[str, int, int, int]]") -> str:
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["method,task_seed,solved,evaluations"] + [f"{m},{s},{v},{e}" for m, s, v, e in rows]
    (folder / "per_task.csv").write_text("\n".join(lines) + "\n")
    return str(folder)


def test_holm_is_step_down_and_monotone() -> None:
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])
    assert holm([0.9, 0.8]) == pytest.approx([1.0, 1.0])  # capped at 1, never below an earlier step


def test_tost_accepts_small_shifts_and_rejects_large_ones() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(0.0, 1.0, 2000)
    assert _tost(d, 0.2) < 0.01
    assert _tost(d + 0.5, 0.2) > 0.5
    assert _tost(np.zeros(10), 0.1) == 0.0 and _tost(np.full(10, 0.2), 0.1) == 1.0


def test_identical_folders_are_equivalent_and_a_shift_is_different(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    seeds = range(1_000_000, 1_000_400)
    solved = rng.random(400) < 0.5
    evals = np.where(solved, rng.integers(100, 9000, 400), 10_000)
    base = [("ns_spirit", s, int(v), int(e)) for s, v, e in zip(seeds, solved, evals)]
    old = {"complex": write(tmp_path / "old", base)}
    same = {"complex": write(tmp_path / "same", base)}
    (row,) = compare(old, same, 10_000, 0.05, 0.05)
    assert row.equivalent() and not row.different() and row.solved_diff == 0.0
    worse = [(m, s, 0, 10_000) for m, s, _, _ in base]  # nothing solved any more
    (row,) = compare(old, {"complex": write(tmp_path / "worse", worse)}, 10_000, 0.05, 0.05)
    assert row.different() and not row.equivalent() and row.solved_diff < -0.4
    p = pooled(old, same, 10_000, 0.02, 0.02)
    assert p.runs == 400 and p.solved_tost_p == 0.0


def test_only_common_tasks_are_paired(tmp_path: Path) -> None:
    a = write(tmp_path / "a", [("fitness", s, 1, 500) for s in range(10)])
    b = write(tmp_path / "b", [("fitness", s, 1, 500) for s in range(5, 20)])
    (row,) = compare({"t": a}, {"t": b}, 10_000, 0.1, 0.1)
    assert row.tasks == 5


@pytest.mark.skipif(not (ARITH / "equivalence.json").exists(), reason="results/arithmetic not made yet")
def test_committed_regeneration_is_equivalent_and_rederives() -> None:
    """The committed verdict re-derives from the committed per_task.csv files, and holds: no (target,
    method) differs after Holm, and the pooled shift is within its margins."""
    spec = importlib.util.spec_from_file_location("arith_eq", ROOT / "benchmarks" / "arithmetic_equivalence.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("arith_eq", mod)
    spec.loader.exec_module(mod)
    committed = json.loads((ARITH / "equivalence.json").read_text())
    targets = [t for t in mod.TARGETS if (ARITH / t / "per_task.csv").exists()]
    assert len(targets) == 6
    again, md = mod.report(ARITH, targets, write=False)
    assert again == committed and md == (ARITH / "equivalence.md").read_text()
    assert again["verdict"]["different"] == [] and again["verdict"]["pooled_equivalent"]
    assert again["verdict"]["pairs"] >= 40 and all(r["tasks"] >= 200 for r in again["rows"])
