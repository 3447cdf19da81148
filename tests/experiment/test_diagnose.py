"""BC diagnostics, `torchbc diagnose` (issue 15 §2, docs/diagnostics.md).

The measures against brute-force reference implementations (hypothesis); the
observer against the search it watches (it changes no result; its shadow of the
novelty archive is the archive, cell for cell, replacements included; coverage
is the set of counted individuals' cells); the command line end to end on tiny
budgets (every output read back, TensorBoard included; its runs are evaluate.py's
runs on the same tasks; resume; rank correlations against a reference; drift of
a stream's BC replayed exactly); one-line errors for bad input.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_helpers import LEARN, SEARCH, cli, one_line_error
from hypothesis import given, settings
from hypothesis import strategies as st

from torchbc.analysis.diagnostics import (
    DistinctSet,
    cell_codes,
    cell_of_code,
    neighbourhood_preservation,
    spearman_rows,
    uniformity_cv,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- the measures


def _preservation_loop(db: np.ndarray, dt: np.ndarray, k: int) -> tuple[float, float]:
    p = db.shape[0]
    kk = min(k, p - 1)
    score = chance = 0.0
    for i in range(p):
        others = [j for j in range(p) if j != i]
        radius = sorted(dt[i, j] for j in others)[kk - 1]
        near = {j for j in others if dt[i, j] <= radius}
        bc = sorted(others, key=lambda j: (db[i, j], j))[:kk]
        score += sum(j in near for j in bc) / kk
        chance += len(near) / (p - 1)
    return score / p, chance / p


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 9), st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_neighbourhood_preservation_equals_a_loop(p: int, k: int, seed: int) -> None:
    g = np.random.default_rng(seed)
    pts_bc, pts_true = g.integers(0, 4, (2, p, 2)), g.integers(0, 3, (2, p, 2))  # many ties
    db = np.linalg.norm(pts_bc[:, :, None] - pts_bc[:, None], axis=-1)
    dt = np.linalg.norm(pts_true[:, :, None] - pts_true[:, None], axis=-1)
    score, chance = neighbourhood_preservation(torch.tensor(db), torch.tensor(dt), k)
    for r in range(2):
        want = _preservation_loop(db[r], dt[r], k)
        assert float(score[r]) == pytest.approx(want[0], abs=1e-12)
        assert float(chance[r]) == pytest.approx(want[1], abs=1e-12)
    same, _ = neighbourhood_preservation(torch.tensor(dt), torch.tensor(dt), k)
    assert torch.all(same == 1.0)  # a BC that is the ground truth keeps every neighbour, ties or not


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 12), st.integers(0, 2**31 - 1))
def test_spearman_equals_scipy(p: int, seed: int) -> None:
    from scipy.stats import spearmanr

    g = np.random.default_rng(seed)
    a, b = g.integers(0, 4, (3, p)).astype(float), g.normal(size=(3, p))
    got = spearman_rows(torch.tensor(a), torch.tensor(b))
    for r in range(3):
        if np.all(a[r] == a[r][0]):
            assert np.isnan(float(got[r]))
        else:
            assert float(got[r]) == pytest.approx(spearmanr(a[r], b[r]).statistic, abs=1e-12)


def test_spearman_is_nan_for_rows_with_nan() -> None:
    a = torch.tensor([[1.0, 2.0, float("nan"), 4.0], [1.0, 2.0, 3.0, 4.0]])
    got = spearman_rows(a, torch.tensor([[1.0, 2.0, 3.0, 4.0]] * 2))
    assert torch.isnan(got[0]) and float(got[1]) == pytest.approx(1.0)


def test_uniformity_is_zero_for_evenly_spread_members_and_grows_with_clumping() -> None:
    even = torch.arange(6, dtype=torch.float64)[:, None] * 2.0
    assert uniformity_cv(torch.cdist(even, even)) == pytest.approx(0.0, abs=1e-12)
    clumped = torch.tensor([[0.0], [0.1], [5.0], [5.1], [9.0]])
    assert uniformity_cv(torch.cdist(clumped, clumped)) > 0.5
    assert np.isnan(uniformity_cv(torch.zeros(2, 2)))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(-40, 40), st.integers(-40, 40)), max_size=60))
def test_distinct_sets_count_like_python_sets(items) -> None:
    s = DistinctSet()
    half = len(items) // 2
    for part in (items[:half], items[half:]):
        if part:
            a = torch.tensor(part)
            s.add(a[:, 0], cell_codes(a[:, 1:]))
    for o in range(4):
        want = {(x, y) for oo, x, y in items if oo == o}
        assert s.count([o]) == [len(want)]
        assert {tuple(c) for c in cell_of_code(s.codes(o)).tolist()} == want


# ----------------------------------------------------------------------------- the observer


def test_the_observer_changes_nothing_and_shadows_the_archive_and_coverage_exactly() -> None:
    from torchbc.core.run import Job, run_jobs
    from torchbc.core.search import SearchConfig
    from torchbc.experiment.diagnose import Collector

    cfg = SearchConfig(max_evals=800, archive_p=0.2, archive_max=7)  # the archive fills and replaces
    seen: dict = {}
    mismatches = []

    class Checked(Collector):
        def __call__(self, g) -> None:
            super().__call__(g)
            for j, key in enumerate(g.keys):
                cells = g.episodes.final_xy.view(len(g.keys), -1, 2)[j]
                seen.setdefault(key, set()).update(map(tuple, cells.tolist()))
                if g.features is not None:  # xy: the archive's features are the members' final cells
                    want = cell_codes(g.search.archive.members(j).round().to(torch.int64)).tolist()
                    if want != self.runs[key].archive:
                        mismatches.append(key)

    jobs = [Job((m, i), m, 1_000_000 + i) for i in range(4) for m in ("ns", "fit")]
    methods = {"ns": ("novelty", "xy"), "fit": ("fitness", None)}
    plain = run_jobs("simple", jobs, methods, 3, cfg)
    col = Checked(15)
    watched = run_jobs("simple", jobs, methods, 3, cfg, observe=col)
    for key in plain:
        a, b = plain[key], watched[key]
        assert (a.solved, a.evaluations, a.best_fitness) == (b.solved, b.evaluations, b.best_fitness)
    assert not mismatches
    for key, res in watched.items():
        run = col.runs[key]
        assert run.evals == res.evaluations
        if not res.solved:  # every individual of every generation counted
            assert run.coverage[-1][1] == len(seen[key])
        assert [c[0] for c in run.coverage] == sorted(c[0] for c in run.coverage)
        if key[0] == "ns":
            assert len(run.neighbours) == len(run.coverage) and all(v == 1.0 for v in run.neighbours)  # xy is the truth
        else:
            assert not run.neighbours and not run.archive


# ----------------------------------------------------------------------------- the command line

TARGETS = ("simple_open", "complex_open")


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("diagnose")
    (tmp / "search.toml").write_text(SEARCH)
    (tmp / "train.toml").write_text("runs = 16\n" + SEARCH + LEARN)
    return tmp


@pytest.fixture(scope="module")
def trained(work: Path) -> Path:
    from torchbc.cli.train import main

    r = cli(main, "--config", "train.toml", "--source", "simple_open", "--out", "trained", "--quiet", cwd=work)
    assert r.returncode == 0, r.stderr
    return work / "trained"


def diagnose(*args: str, cwd: Path):
    from torchbc.cli.diagnose import main

    return cli(main, *args, cwd=cwd)


DIAG = ("--config", "search.toml", "--max-evals", "300", "--tasks", "3", "--pairing", "compatible", "--threads", "1")


@pytest.fixture(scope="module")
def reference(work: Path, trained: Path) -> Path:
    from torchbc.cli.evaluate import main

    args = ("--config", "search.toml", "--max-evals", "300", "--bcs", "trained", "--threads", "1", "--quiet")
    r = cli(main, *args, "--target", *TARGETS, "--first-task", "500000", "--tasks", "3", "--out", "ev", cwd=work)
    assert r.returncode == 0, r.stderr
    return work / "ev"


@pytest.fixture(scope="module")
def diagnosed(work: Path, trained: Path, reference: Path) -> Path:
    r = diagnose(*DIAG, "--target", *TARGETS, "--bcs", "trained", "--reference", "ev", "--out", "dg", cwd=work)
    assert r.returncode == 0, r.stderr
    assert "Spearman over BCs" in r.stdout
    return work / "dg"


def test_diagnose_writes_every_output(diagnosed: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torchbc.experiment.diagnose import METRICS

    top = json.loads((diagnosed / "summary.json").read_text())
    assert top["format"] == "torchbc.diagnose" and top["targets"] == list(TARGETS)
    assert (diagnosed / "rank_correlation.png").read_bytes()[:8] == PNG_MAGIC
    assert "| diagnostic |" in (diagnosed / "rank_correlation.md").read_text()
    for t in TARGETS:
        f = diagnosed / t
        for png in ("coverage.png", "coverage_maps.png", "diagnostics.png", "per_generation.png"):
            assert (f / png).read_bytes()[:8] == PNG_MAGIC
        s = json.loads((f / "summary.json").read_text())
        labels = list(s["methods"])
        assert labels[:4] == ["fitness", "ns_xy", "ns_action_history", "ns_spirit"] and "ns_spirit_i2s" in labels
        pt = rows(f / "per_task.csv")
        assert len(pt) == 3 * len(labels)
        assert {int(r["task_seed"]) for r in pt} == {1_500_000, 1_500_001, 1_500_002}
        for r in pt:
            assert 0 < int(r["evaluations"]) <= 300
            if r["method"] == "fitness":
                assert r["neighbours"] == "" and r["archive_cv"] == ""
            else:
                assert 0.0 <= float(r["neighbours"]) <= 1.0 and -1.0 <= float(r["novelty_progress"]) <= 1.0
            assert int(r["cells"]) >= int(r["archive_cells"] or 0)
        for label in labels:  # the per-method means are those of per_task.csv
            vals = [float(r["cells"]) for r in pt if r["method"] == label]
            assert s["methods"][label]["cells"]["mean"] == pytest.approx(np.mean(vals))
        cov = rows(f / "coverage.csv")
        assert {r["method"] for r in cov} == set(labels)
        gen = rows(f / "per_generation.csv")
        assert gen and "fitness" not in {r["method"] for r in gen}
        for r in gen:  # a run's own generations: at most 300 / 100 of them, at most 3 runs in each
            assert 0 <= int(r["generation"]) < 3 and 1 <= int(r["runs"]) <= 3
        ea = EventAccumulator(str(f / "tb"))
        ea.Reload()
        tags = ea.Tags()
        assert "cells/ns_spirit" in tags["scalars"] and "per_generation/neighbours/ns_spirit" in tags["scalars"]
        assert ea.Scalars("cells/ns_spirit")[0].value == pytest.approx(s["methods"]["ns_spirit"]["cells"]["mean"])
        assert "figures/coverage_maps" in tags["images"]
        for m, _, _ in METRICS:
            rho = top["rank_correlations"][t][m]["rho"]
            assert rho is None or -1.0 <= rho <= 1.0


def test_diagnostic_runs_are_evaluate_runs_on_the_same_tasks(diagnosed: Path, reference: Path) -> None:
    def results(path: Path) -> dict:
        return {(r["method"], int(r["task_seed"])): (float(r["solved"]), int(r["evaluations"])) for r in rows(path)}

    for t in TARGETS:
        assert results(diagnosed / t / "per_task.csv") == results(reference / t / "per_task.csv")


def test_a_resumed_diagnosis_redoes_only_unfinished_targets(work: Path, diagnosed: Path) -> None:
    import shutil

    out = work / "dg_resume"
    shutil.copytree(diagnosed, out, ignore=shutil.ignore_patterns(".lock"))
    (out / "summary.json").unlink()
    shutil.rmtree(out / TARGETS[1])  # as if killed during the second target
    finished = (out / TARGETS[0] / "per_task.csv").stat().st_mtime_ns
    r = diagnose("--resume", "--out", "dg_resume", "--reference", "ev", "--quiet", cwd=work)
    assert r.returncode == 0, r.stderr
    for t in TARGETS:
        for name in ("per_task.csv", "per_generation.csv", "coverage.csv"):
            assert (out / t / name).read_text() == (diagnosed / t / name).read_text(), (t, name)
    assert (out / TARGETS[0] / "per_task.csv").stat().st_mtime_ns == finished  # not redone
    a, b = (json.loads((d / "summary.json").read_text()) for d in (out, diagnosed))
    assert a["rank_correlations"] == b["rank_correlations"]
    r = diagnose("--resume", "--out", "dg_resume", "--max-evals", "400", cwd=work)
    one_line_error(r, "other settings", "max_evals")


@pytest.mark.parametrize(
    "args, needles",
    [
        (("--tasks", "0"), ("tasks",)),
        (("--target", "nowhere"), ("nowhere",)),
        (("--reference", "missing_eval"), ("--reference", "missing_eval")),
        (("--max-evals", "-5"), ("max_evals",)),
        (("--stream", "no_such_stream"), ("--stream", "no_such_stream")),
        (("--stream", "trained"), ("--stream", "trained", "not a task stream")),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(work: Path, trained: Path, args, needles) -> None:
    r = diagnose(
        "--target", "simple_open", "--bcs", "trained", "--pairing", "compatible", *args, "--out", "bad", cwd=work
    )
    one_line_error(r, *needles)
    assert not (work / "bad").exists()


def test_drift_replays_a_stream_exactly(work: Path, trained: Path) -> None:
    from torchbc.cli.stream import main as stream_main

    (work / "stream.toml").write_text(SEARCH + LEARN)
    args = ("--domain", "simple_open", "--tasks", "8", "--wave", "4", "--learners", "i2s", "--threads", "1")
    r = cli(stream_main, *args, "--bcs", "trained", "--config", "stream.toml", "--out", "st", "--quiet", cwd=work)
    assert r.returncode == 0, r.stderr
    r = diagnose("--stream", "st", "--out", "drift", cwd=work)
    assert r.returncode == 0, r.stderr
    s = json.loads((work / "drift" / "summary.json").read_text())
    assert s["replay_equal"] is True and s["tasks"] == 8
    d = rows(work / "drift" / "drift.csv")
    updates = json.loads((work / "st" / "summary.json").read_text())["stream_learner"]["updates"]
    assert len(d) == updates >= 1
    for row in d:
        assert row["neighbour_drift"] == "" or 0.0 <= float(row["neighbour_drift"]) <= 1.0
        assert row["weight_change"] == "" or 0.0 <= float(row["weight_change"]) <= 2.0
    assert (work / "drift" / "drift.png").read_bytes()[:8] == PNG_MAGIC


def test_an_open_maze_coverage_map_zooms_on_the_maze_and_where_most_runs_went() -> None:
    """A few runs far out on the open plane do not shrink the 20 x 20 maze to a corner of the map."""
    from torchbc.analysis.figures_diagnose import coverage_maps, map_window
    from torchbc.maze import get_domain

    maze = get_domain("complex_open").task(1_500_000)
    near = {int(cell_codes(torch.tensor([x, y]))): 3 for x in range(-3, 24) for y in range(-3, 24)}
    far = {int(cell_codes(torch.tensor([200, 200 + i]))): 1 for i in range(5)}
    (x0, y0, x1, y1), outside = map_window(maze, {**near, **far})
    assert x1 - x0 < 60 and y1 - y0 < 60  # the maze and where most runs went, not the 200-cell reach
    assert x0 <= -3 and x1 >= 23 and outside == 5
    fig = coverage_maps(maze, "complex_open", 1_500_000, {"ns_xy": {**near, **far}, "fitness": {}})
    assert "5 beyond the view" in fig.axes[0].get_title()
    lo, hi = fig.axes[0].get_xlim()
    assert hi - lo < 60
