"""The committed results made by the current arithmetic (results/arithmetic) are reproduced exactly.

A small sample runs in CI: 2 test tasks of one open and one forest target with fitness, a
baseline novelty BC (ns_xy) and a learned BC (ns_spirit_i2s; one per source on the forest
target). The default sample of benchmarks/check_results.py (16 tasks of all six targets) is the
slow test. The comparison itself lives in benchmarks/check_results.py (used here through
importlib), so there is one implementation; the tampering tests show it cannot pass vacuously
(the training comparison on the golden sample's training, tests/golden). Training bytes are the
golden sample's and results/paper's to check (test_golden.py, and the first runs of
results/paper/train_complex here); results/paper_v2 and its training folders predate the
arithmetic and are compared statistically (results/arithmetic/equivalence.md, test_equivalence.py).
"""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import ROOT

SCRIPT = ROOT / "benchmarks" / "check_results.py"
RESULTS = ROOT / "results"

_spec = importlib.util.spec_from_file_location("check_results", SCRIPT)
cr = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("check_results", cr)  # dataclasses look their module up there
_spec.loader.exec_module(cr)

TARGETS = ["simple_open", "simple_open_forest"]  # cheap targets: BCs from a closed and from forest sources
METHODS = ["fitness", "ns_xy", "ns_spirit_i2s"]
TASKS = 2
TRAIN_RUNS = 4
ARITH = RESULTS / "arithmetic"
GOLDEN_TRAIN = ROOT / "tests" / "golden" / "files" / "train_complex"


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The CI-size check, run once; its regenerated outputs stay in `keep` for the tampering tests."""
    keep = tmp_path_factory.mktemp("regenerated")
    parts = cr.run_check(TARGETS, TASKS, 0, METHODS, threads=1, keep=keep, log=lambda s: None)
    return keep, {p.name: p for p in parts}


def test_small_sample_equals_committed(small):
    _, parts = small
    for p in parts.values():
        assert p.error is None, (p.name, p.error)
        assert p.diffs == [], (p.name, p.diffs[:5])
    # every requested row was compared, so equality is not vacuous
    assert parts["simple_open"].compared == 3 * TASKS  # fitness, ns_xy, ns_spirit_i2s
    assert parts["simple_open_forest"].compared == 4 * TASKS  # ... and ns_spirit_i2s@ each of two sources


def test_the_first_runs_of_the_committed_paper_training_regenerate_exactly(tmp_path):
    """results/paper's trainings were made with the own arithmetic: their first runs re-derive byte for byte
    (runs.csv rows and the dataset's behaviours of those runs)."""
    parts = cr.check_train(RESULTS, TRAIN_RUNS, 1, tmp_path / "train", log=lambda s: None)
    for p in parts:
        assert p.error is None and p.diffs == [] and p.compared > 0, (p.name, p.error, p.diffs[:3])


def _tamper_csv(src: Path, dst: Path, edits: dict[tuple[str, str], tuple[int, str]], drop=()) -> None:
    """Copy a CSV, replacing field `i` of the rows keyed by (column 0, column 1) and dropping rows in `drop`."""
    out = []
    for n, line in enumerate(src.read_text(encoding="utf-8").splitlines()):
        f = line.split(",")
        key = (f[0], f[1])
        if n and key in drop:
            continue
        if n and key in edits:
            i, v = edits[key]
            f[i] = v
        out.append(",".join(f))
    dst.write_text("\n".join(out) + "\n", encoding="utf-8")


def test_per_task_comparison_detects_changed_and_missing_rows(small, tmp_path):
    keep, _ = small
    committed = ARITH / "simple_open" / "per_task.csv"
    new = keep / "simple_open" / "per_task.csv"
    labels = cr.committed_labels(committed, METHODS)
    seeds = cr.task_sample(committed, TASKS)
    assert labels == METHODS and seeds == ["1000000", "1000001"]
    assert cr.compare_per_task(committed, new, labels, seeds) == (3 * TASKS, [])

    old = {tuple(line.split(",")[:2]): line.split(",") for line in committed.read_text().splitlines()[1:]}
    flipped = "0" if old["fitness", "1000000"][2] == "1" else "1"
    tampered = tmp_path / "per_task.csv"
    _tamper_csv(
        committed,
        tampered,
        {
            ("ns_spirit_i2s", "1000001"): (3, str(int(old["ns_spirit_i2s", "1000001"][3]) + 1)),
            ("fitness", "1000000"): (2, flipped),
        },
        drop={("ns_xy", "1000001")},
    )
    n, diffs = cr.compare_per_task(tampered, new, labels, seeds)
    assert n == 3 * TASKS and len(diffs) == 3, diffs
    assert any(d.startswith("ns_spirit_i2s task 1000001: committed") for d in diffs)
    assert any(d.startswith(f"fitness task 1000000: committed 'fitness,1000000,{flipped},") for d in diffs)
    assert any(d.startswith("ns_xy task 1000001: not in the committed file") for d in diffs)
    # a regenerated file that lacks a row or has one more is a difference too
    short = tmp_path / "short.csv"
    _tamper_csv(new, short, {}, drop={("ns_xy", "1000000")})
    assert [d.split(":")[0] for d in cr.compare_per_task(committed, short, labels, seeds)[1]] == ["ns_xy task 1000000"]
    assert cr.compare_per_task(committed, new, labels[:2], seeds)[1] == [
        f"ns_spirit_i2s task {s}: unexpected new row {line!r}"
        for s, line in zip(seeds, [ln for ln in new.read_text().splitlines() if ln.startswith("ns_spirit_i2s,")])
    ]


def test_train_comparison_detects_changed_runs_and_behaviours(tmp_path):
    folder = new = GOLDEN_TRAIN
    seeds = list(range(TRAIN_RUNS))
    assert cr.compare_runs(folder / "runs.csv", new / "runs.csv", TRAIN_RUNS) == (TRAIN_RUNS, [])

    lines = (folder / "runs.csv").read_text().splitlines()
    f = lines[3].split(",")
    f[2] = str(int(f[2]) + 1)
    lines[3] = ",".join(f)
    (tmp_path / "runs.csv").write_text("\n".join(lines) + "\n")
    n, diffs = cr.compare_runs(tmp_path / "runs.csv", new / "runs.csv", TRAIN_RUNS)
    assert n == TRAIN_RUNS and len(diffs) == 1 and diffs[0].startswith("run 2: committed"), diffs

    with np.load(folder / "dataset.npz", allow_pickle=False) as z:
        arrays = {k: z[k].copy() for k in z.files}
    n_compared, diffs = cr.compare_dataset(folder / "dataset.npz", new / "dataset.npz", seeds)
    assert diffs == [] and n_compared == int(np.isin(arrays["task_seed"], seeds).sum())
    arrays["actions"][1, 5] = (arrays["actions"][1, 5] + 1) % 4  # one action of run 0's second behaviour
    np.savez(tmp_path / "dataset.npz", **arrays)
    _, diffs = cr.compare_dataset(tmp_path / "dataset.npz", new / "dataset.npz", seeds)
    assert diffs == ["actions: 1 behaviours differ, first at row 1 (task_seed 0)"], diffs


def test_script_exits_nonzero_and_shows_the_row_when_a_committed_row_differs(tmp_path):
    """End to end through main(): a committed results folder with one tampered row fails the check."""
    results = tmp_path / "results"
    shutil.copytree(
        ARITH / "simple_open",
        results / "arithmetic" / "simple_open",
        ignore=shutil.ignore_patterns("*.png", "tb"),
    )
    # the BCs the committed evaluation read (its config.toml's bcs, relative to the results' parent)
    shutil.copytree(
        RESULTS / "paper_v2" / "train_complex",
        results / "paper_v2" / "train_complex",
        ignore=shutil.ignore_patterns("*.png", "tb", "dataset.npz"),
    )
    per_task = results / "arithmetic" / "simple_open" / "per_task.csv"
    row = next(ln for ln in per_task.read_text().splitlines() if ln.startswith("ns_spirit,1000000,"))
    bad = row.rsplit(",", 1)[0] + "," + str(int(row.rsplit(",", 1)[1]) + 1)
    per_task.write_text(per_task.read_text().replace(row, bad, 1))
    r = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--results",
            str(results),
            "--targets",
            "simple_open",
            "--tasks",
            "1",
            "--methods",
            "ns_spirit",
            "--train-runs",
            "0",
            "--threads",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"ns_spirit task 1000000: committed {bad!r}, new {row!r}" in r.stdout, r.stdout
    assert "DIFFERENT" in r.stdout


@pytest.mark.slow
def test_default_sample_equals_committed():
    """The script's default sample: 16 tasks of every target of results/arithmetic (~10 min, one core)."""
    r = subprocess.run(
        [sys.executable, str(SCRIPT), "--threads", "1"], capture_output=True, text=True, timeout=3 * 3600, check=False
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    for t in cr.PAPER_TARGETS:
        assert any(line.startswith(t + " ") and line.rstrip().endswith("equal") for line in r.stdout.splitlines()), t


def test_resuming_a_pre_dnn_folder_keeps_its_dnn(tmp_path):
    """A folder made before the paper's DNN defaults (config.toml without [dnn], as torchbc 0.1 wrote it) is
    resumed with the DNN it was made with: drop the last task's rows of such an evaluation and resume it; the
    recomputed rows equal a fresh run of that task with the old DNN's flags, not one with today's defaults
    (design §4.5). The folder is made here with 0.1's DNN, its [dnn] table removed (the committed 0.1
    evaluation, results/paper_v1, needs 0.1's BCs, which are no longer committed)."""
    import csv
    import os
    import re

    def evaluate(*args: str) -> None:
        cmd = [sys.executable, str(ROOT / "evaluate.py"), *args, "--quiet", "--threads", "1"]
        r = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=900, env=dict(os.environ))
        assert r.returncode == 0, r.stderr

    def rows(path: Path) -> dict:
        with open(path / "per_task.csv", newline="") as f:
            return {(r["method"], r["task_seed"]): (r["solved"], r["evaluations"]) for r in csv.DictReader(f)}

    sample = ["--target", "simple", "--methods", "fitness", "ns_spirit", "--workers", "1"]
    folder = tmp_path / "simple"
    evaluate(*sample, "--first-task", "3", "--tasks", "3", "--out", str(folder), *cr.LEGACY_DNN)
    config = (folder / "config.toml").read_text()
    (folder / "config.toml").write_text(re.sub(r"\n\[dnn\]\n(.+\n)*", "\n", config))  # as 0.1 wrote it
    assert (
        "[dnn]" not in (folder / "config.toml").read_text()
        and "init_weight" not in (folder / "config.toml").read_text()
    )
    committed = (folder / "per_task.csv").read_text().splitlines()
    last = max(int(line.split(",")[1]) for line in committed[1:])
    kept = [line for line in committed if f",{last}," not in line]
    (folder / "per_task.csv").write_text("\n".join(kept) + "\n")

    evaluate("--out", str(folder), "--resume")
    resumed = {k: v for k, v in rows(folder).items() if k[1] == str(last)}
    assert len(resumed) == 2  # every method's run on that task was recomputed
    index = last - 1_000_000
    fresh = {}
    for name, flags in (("legacy", cr.LEGACY_DNN), ("today", [])):
        out = tmp_path / name
        evaluate(*sample, "--first-task", str(index), "--tasks", "1", "--out", str(out), *flags)
        fresh[name] = rows(out)
    assert resumed == fresh["legacy"]
    assert resumed != fresh["today"]
