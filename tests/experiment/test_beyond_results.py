"""The committed head to head (results/beyond, issue 32) is complete, paired and consistent with results/paper.

- every target's per_task.csv has the same 1,000 test tasks for ns_spirit, ns_spirit_i2s and the two
  new learners (one per source on the forest targets);
- what does not depend on the trainings is the replication's: ns_spirit on the same test tasks is
  results/paper's row for row, and so is I2S learned from Simple Forest, whose training (the same
  2,000 source runs, now with lineages) holds the same I and S and gives the same weights;
- head_to_head.md and by_budget.md are what torchbc.analysis.beyond makes from the committed rows;
- a sample of the new learners' rows regenerates exactly from the committed BCs.
"""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest
from cli_helpers import ROOT

from torchbc.analysis.beyond import BUDGETS, by_budget, head_to_head, markdown
from torchbc.experiment.beyond import HEAD_TO_HEAD
from torchbc.experiment.methods import PAPER_SOURCES

BEYOND = ROOT / "results" / "beyond"
PAPER = ROOT / "results" / "paper"
TARGETS = list(PAPER_SOURCES)
TASKS = 1000


def _rows(folder) -> dict[tuple[str, int], tuple[str, str]]:
    with open(folder / "per_task.csv", encoding="utf-8") as f:
        return {(r["method"], int(r["task_seed"])): (r["solved"], r["evaluations"]) for r in csv.DictReader(f)}


@pytest.mark.parametrize("target", TARGETS)
def test_every_method_ran_on_the_same_1000_tasks(target) -> None:
    rows = _rows(BEYOND / target)
    sources = PAPER_SOURCES[target]
    labels = {"ns_spirit"} | {m if len(sources) == 1 else f"{m}@{s}" for m in HEAD_TO_HEAD[1:] for s in sources}
    assert {m for m, _ in rows} == labels
    for label in labels:
        assert sorted(t for m, t in rows if m == label) == list(range(1_000_000, 1_000_000 + TASKS)), label


@pytest.mark.parametrize("target", TARGETS)
def test_what_does_not_depend_on_the_training_is_the_replications(target) -> None:
    beyond, paper = _rows(BEYOND / target), _rows(PAPER / target)
    same = ["ns_spirit"] + (["ns_spirit_i2s@simple_forest"] if "simple_forest" in PAPER_SOURCES[target] else [])
    for label in same:
        for task in range(1_000_000, 1_000_000 + TASKS):
            assert beyond[label, task] == paper[label, task], (label, task)


def test_the_trainings_hold_the_replications_runs_with_lineages() -> None:
    for source, runs in (("complex", 2000), ("simple_forest", 2000)):
        a = np.load(BEYOND / f"train_{source}" / "dataset.npz")
        b = np.load(PAPER / f"train_{source}" / "dataset.npz")
        first = b["task_seed"] < runs  # the replication trained further (12,000 Complex runs)
        for k in ("states", "actions", "success", "task_seed"):
            assert np.array_equal(a[k], b[k][first]), (source, k)
        assert a["lineage_runs"].size == int(a["success"].sum())  # every solved run has its lineage
    i2s = "bcs/i2s.safetensors"
    assert (BEYOND / "train_simple_forest" / i2s).read_bytes() == (PAPER / "train_simple_forest" / i2s).read_bytes()


def test_the_tables_are_what_the_analysis_makes_from_the_rows() -> None:
    folders = {t: str(BEYOND / t) for t in TARGETS}
    assert (BEYOND / "head_to_head.md").read_text(encoding="utf-8") == markdown(head_to_head(folders))
    assert (BEYOND / "by_budget.md").read_text(encoding="utf-8") == by_budget(folders, (*BUDGETS, 10_000))


def test_a_sample_of_the_new_learners_rows_regenerates_exactly(tmp_path) -> None:
    """Two tasks of simple_open with the committed Complex BCs: the same rows as the committed run."""
    methods = "ns_spirit_schedule,ns_spirit_stepping"
    cmd = [sys.executable, str(ROOT / "evaluate.py"), "--target", "simple_open", "--bcs"]
    cmd += [str(BEYOND / "train_complex"), "--pairing", "paper", "--methods", methods, "--tasks", "2"]
    cmd += ["--out", str(tmp_path / "e"), "--quiet", "--workers", "1"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    got, committed = _rows(tmp_path / "e"), _rows(BEYOND / "simple_open")
    assert len(got) == 4
    assert all(committed[key] == value for key, value in got.items()), got
