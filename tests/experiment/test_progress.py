"""Progress of the batched search (torchbc.core.run.Step, torchbc.experiment.progress): a callback
per generation that never changes a result, steps that add up exactly to the results, and a bar
over the evaluations still to do that ends at exactly 100 %."""

from __future__ import annotations

import io

import numpy as np
import pytest

from torchbc.core.run import Job, Step, run_jobs
from torchbc.core.search import SearchConfig
from torchbc.experiment.distributed import Shard, shard_step
from torchbc.experiment.progress import SearchProgress

# Simple Forest tasks 0 and 8 are not solved within 1,500 evaluations, 4 is solved at once
# (see tests/core/test_search.py), so the steps carry unspent budget as well as full runs.
DOMAIN, SEEDS, MAX_EVALS = "simple_forest", (0, 4, 8), 1500
METHODS = {"fit": ("fitness", None), "spirit": ("novelty", "spirit")}
JOBS = [Job((name, s), name, s) for s in SEEDS for name in METHODS]


@pytest.fixture(scope="module")
def searched():
    """The same queue of runs (3 slots, so runs end and others take their place) without and with a callback."""
    cfg = SearchConfig(max_evals=MAX_EVALS)
    plain = run_jobs(DOMAIN, JOBS, METHODS, slots=3, config=cfg)
    steps: list[Step] = []
    watched = run_jobs(DOMAIN, JOBS, METHODS, slots=3, config=cfg, progress=steps.append)
    return plain, watched, steps


def test_a_progress_callback_never_changes_a_result(searched) -> None:
    plain, watched, _ = searched
    assert list(plain) == list(watched)
    for key, a in plain.items():
        b = watched[key]
        assert (a.solved, a.evaluations, a.best_fitness) == (b.solved, b.evaluations, b.best_fitness)
        np.testing.assert_array_equal(a.first.states, b.first.states)
        np.testing.assert_array_equal(a.n_connections, b.n_connections)
        assert (a.success is None) == (b.success is None)
        if a.success is not None:
            np.testing.assert_array_equal(a.success.actions, b.success.actions)
    assert any(r.solved for r in plain.values()) and not all(r.solved for r in plain.values())


def test_the_steps_of_every_generation_add_up_to_the_results(searched) -> None:
    _, watched, steps = searched
    whole = Step.of_results(list(watched.values()), MAX_EVALS)
    assert sum(steps, Step()) == whole
    assert whole.ended == len(JOBS) and whole.unused > 0
    assert len(steps) >= MAX_EVALS // 100  # one per generation: the unsolved runs alone take 15
    assert all(s.evaluations > 0 and 0 <= s.solved <= s.ended for s in steps)


def test_the_bar_counts_the_budget_still_to_do_and_ends_at_exactly_100_percent(searched) -> None:
    _, watched, steps = searched
    out = io.StringIO()
    bar = SearchProgress(len(JOBS), MAX_EVALS, "test", file=out, disable=False)
    assert bar.enabled and bar.callback is not None
    assert bar.bar.total == len(JOBS) * MAX_EVALS and bar.bar.n == 0
    totals, counts = [], []
    for s in steps:
        bar.step(None, s)
        totals.append(bar.bar.total)
        counts.append(bar.bar.n)
        assert bar.bar.n <= bar.bar.total
    assert totals == sorted(totals, reverse=True) and counts == sorted(counts)
    spent = sum(r.evaluations for r in watched.values())
    assert bar.bar.n == bar.bar.total == spent == len(JOBS) * MAX_EVALS - sum(s.unused for s in steps)
    solved = sum(r.solved for r in watched.values())
    bar.close()
    last = [line for line in out.getvalue().replace("\r", "\n").splitlines() if "%|" in line][-1]
    assert "100%|" in last and f"runs {len(JOBS)}/{len(JOBS)}, {solved} solved" in last
    assert f"test: {len(JOBS)} runs searched, {solved} solved, {spent:,} evaluations in " in bar.summary()


def test_a_resumed_bar_counts_only_the_runs_left_and_shows_all(searched) -> None:
    _, watched, steps = searched
    bar = SearchProgress(
        len(JOBS), MAX_EVALS, "test", file=io.StringIO(), disable=False, runs_before=4, solved_before=1
    )
    for s in steps:
        bar.step(None, s)
    solved = sum(r.solved for r in watched.values())
    assert bar.bar.n == bar.bar.total and f"runs {4 + len(JOBS)}/{4 + len(JOBS)}, {1 + solved} solved" in str(bar.bar)
    bar.close()


def test_without_a_bar_the_counts_come_from_finished_shards(searched) -> None:
    """Off a terminal (or with --quiet) nothing is asked per generation; each shard's results count at its end."""
    _, watched, _ = searched
    bar = SearchProgress(len(JOBS), MAX_EVALS, "test", file=io.StringIO(), disable=True)
    assert not bar.enabled and bar.callback is None
    shard = Shard(0, DOMAIN, tuple((j.group, j.task_seed) for j in JOBS), (), SearchConfig(max_evals=MAX_EVALS), 0)
    results = [(j.group, watched[j.key]) for j in JOBS]
    bar.shard_done(shard, results)
    assert bar.done == shard_step(shard, results) == Step.of_results(list(watched.values()), MAX_EVALS)
    assert bar.total == sum(r.evaluations for r in watched.values())
    bar.close()
