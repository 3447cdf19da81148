"""Batched search (torchbc.core.search, design §4-5): sanity against random search,
determinism and batch independence, the RunResult contract, and input checks.
"""

from __future__ import annotations

import os
from functools import cache

import numpy as np
import pytest
import torch

from torchbc.core.run import run_search
from torchbc.core.search import RunResult, SearchConfig
from torchbc.errors import UsageError
from torchbc.maze import get_domain

SMALL = SearchConfig(max_evals=1500)
# With the paper's DNN (design §4.5) few Simple tasks are solved within 1,500 evaluations;
# Simple Forest's random goals give a mix of runs that succeed within generation 0 (4, 14),
# later (8, 12) or never (0, 5) for each method (measured).
DOMAIN = "simple_forest"
SEEDS = [0, 4, 8, 12, 14, 5]
COMBOS = [("novelty", "spirit"), ("novelty", "xy"), ("fitness", None)]


@cache
def cached(method: str, bc: "str | None", seeds: tuple, max_evals: int = 1500, seed: int = 0) -> tuple:
    return tuple(
        run_search(DOMAIN, list(seeds), method=method, bc=bc, config=SearchConfig(max_evals=max_evals), seed=seed)
    )


def behaviour_equal(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return (
        np.array_equal(a.states, b.states)
        and np.array_equal(a.actions, b.actions)
        and a.final == b.final
        and a.success == b.success
    )


def assert_same_result(a: RunResult, b: RunResult) -> None:
    assert a.task_seed == b.task_seed
    assert (a.solved, a.evaluations, a.best_fitness) == (b.solved, b.evaluations, b.best_fitness)
    assert behaviour_equal(a.first, b.first)
    assert behaviour_equal(a.success, b.success)
    assert np.array_equal(a.n_connections, b.n_connections)
    assert np.array_equal(a.n_hidden, b.n_hidden)


# --------------------------------------------------------------------------- sanity


def solved_counts(n_tasks: int, max_evals: int) -> dict[str, int]:
    cfg = SearchConfig(max_evals=max_evals)
    out = {}
    for name, method, bc in [("xy", "novelty", "xy"), ("spirit", "novelty", "spirit"), ("random", "random", None)]:
        res = run_search("simple", range(n_tasks), method=method, bc=bc, config=cfg)
        out[name] = sum(r.solved for r in res)
    return out


@pytest.mark.slow
def test_novelty_beats_random_search_full_budget(request) -> None:
    """design §5.1's budget on 60 Simple tasks (measured with torchbc's own streams: xy 35, spirit 41,
    random 11 of 60; it runs only when asked for: -m slow or TORCHBC_SLOW=1)."""
    markexpr = request.config.option.markexpr or ""
    if not os.environ.get("TORCHBC_SLOW") and not ("slow" in markexpr and "not slow" not in markexpr):
        pytest.skip("full-budget sanity run; select with -m slow or TORCHBC_SLOW=1")
    n = solved_counts(60, 10_000)
    assert n["xy"] >= n["random"] + 15, n
    assert n["spirit"] >= n["random"] + 15, n


def test_novelty_beats_random_search_quick() -> None:
    """20 Simple tasks at the paper's budget (measured with torchbc's own streams: xy 11, spirit 11,
    random 4 of 20; 10 tasks are too few, xy 4 and random 2 there)."""
    n = solved_counts(20, 10_000)
    assert n["xy"] >= n["random"] + 5, n
    assert n["spirit"] >= n["random"] + 5, n


# --------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("method,bc", COMBOS)
def test_same_seed_same_results(method: str, bc: "str | None") -> None:
    a = cached(method, bc, tuple(SEEDS))
    b = run_search(DOMAIN, SEEDS, method=method, bc=bc, config=SMALL, seed=0)
    for x, y in zip(a, b):
        assert_same_result(x, y)


@pytest.mark.parametrize("method,bc", COMBOS)
def test_results_do_not_depend_on_the_batch(method: str, bc: "str | None") -> None:
    together = cached(method, bc, tuple(SEEDS))
    by_seed = {r.task_seed: r for r in together}
    # The batch must mix runs that end early with runs that go on, so dropping is exercised.
    evals = {r.evaluations for r in together}
    assert len(evals) > 2, [r.evaluations for r in together]
    for s in SEEDS:
        (alone,) = run_search(DOMAIN, [s], method=method, bc=bc, config=SMALL)
        assert_same_result(alone, by_seed[s])
    subset = [5, 12, 4]
    for r in run_search(DOMAIN, subset, method=method, bc=bc, config=SMALL):
        assert_same_result(r, by_seed[r.task_seed])
    assert [r.task_seed for r in together] == SEEDS


def test_experiment_seed_changes_results() -> None:
    a = cached("novelty", "xy", tuple(SEEDS))
    b = cached("novelty", "xy", tuple(SEEDS), seed=1)
    assert any(not behaviour_equal(x.first, y.first) or x.evaluations != y.evaluations for x, y in zip(a, b))


def test_thread_count_does_not_change_results() -> None:
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run_search("simple", [2, 8, 9], method="novelty", bc="spirit", config=SMALL)
        torch.set_num_threads(2)
        two = run_search("simple", [2, 8, 9], method="novelty", bc="spirit", config=SMALL)
    finally:
        torch.set_num_threads(before)
    for x, y in zip(one, two):
        assert_same_result(x, y)


# --------------------------------------------------------------------------- result contract


def check_episode(states: np.ndarray, actions: np.ndarray, max_steps: int) -> int:
    """The episode's length; -1 / 3 padding only after its end."""
    assert states.shape == (max_steps,) and actions.shape == (max_steps,)
    assert states.dtype == np.int32 and actions.dtype == np.int8
    pad = states < 0
    n = int((~pad).sum())
    assert not pad[:n].any() and pad[n:].all(), "padding before the end"
    assert (states[n:] == -1).all()
    assert np.isin(actions[:n], [0, 1, 2]).all() and (actions[n:] == 3).all()
    return n


@pytest.mark.parametrize("method,bc", COMBOS + [("random", None)])
def test_result_contract(method: str, bc: "str | None") -> None:
    max_evals = 1500
    results = cached(method, bc, tuple(SEEDS))
    mazes = get_domain(DOMAIN).tasks(SEEDS)
    for r, maze in zip(results, mazes):
        assert 1 <= r.evaluations <= max_evals
        assert r.solved == (r.success is not None and r.success.success)
        n_first = check_episode(r.first.states, r.first.actions, 200)
        assert n_first >= 1
        if r.solved:
            assert r.best_fitness == 0.0
            n = check_episode(r.success.states, r.success.actions, 200)
            assert tuple(r.success.final) == tuple(maze.goal)
            assert n >= 1
        else:
            assert r.success is None
            assert r.best_fitness < 0
            assert r.evaluations == max_evals
            assert r.first.success is False
        assert r.n_connections.shape == r.n_hidden.shape == (100,)


def test_first_behaviour_is_individual_zero_of_generation_zero() -> None:
    """Runs with a budget of one evaluation see exactly individual 0 of generation 0."""
    small = cached("novelty", "spirit", tuple(SEEDS))
    for method, bc in [("novelty", "spirit"), ("fitness", None)]:
        one = run_search(DOMAIN, SEEDS, method=method, bc=bc, config=SearchConfig(max_evals=1))
        for r, big in zip(one, small):
            assert r.evaluations == 1
            assert behaviour_equal(r.first, big.first)
            if r.solved:
                assert behaviour_equal(r.success, r.first)


def test_evaluations_count_up_to_the_successful_individual() -> None:
    """A solved run stops at its success: a budget one short of it leaves it unsolved,
    and that exact budget solves it with the same successful behaviour."""
    results = cached("novelty", "xy", tuple(SEEDS))
    solved = [r for r in results if r.solved and r.evaluations > 1]
    assert solved, "no solved run to check"
    r = min(solved, key=lambda r: r.evaluations)
    e = r.evaluations
    (exact,) = run_search(DOMAIN, [r.task_seed], method="novelty", bc="xy", config=SearchConfig(max_evals=e))
    assert exact.solved and exact.evaluations == e and behaviour_equal(exact.success, r.success)
    (short,) = run_search(DOMAIN, [r.task_seed], method="novelty", bc="xy", config=SearchConfig(max_evals=e - 1))
    assert not short.solved and short.evaluations == e - 1 and short.best_fitness < 0


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(k=0),
        dict(pop_size=0),
        dict(max_evals=0),
        dict(max_evals=-5),
        dict(n_parents=20, children_per_parent=4),
        dict(archive_p=1.5),
        dict(archive_p=-0.1),
        dict(max_steps=0),
    ],
)
def test_search_config_rejects_bad_values(kwargs: dict) -> None:
    with pytest.raises(UsageError):
        SearchConfig(**kwargs)


@pytest.mark.parametrize(
    "call",
    [
        dict(method="annealing"),
        dict(bc="no_such_bc"),
        dict(task_seeds=[]),
        dict(task_seeds=[3, 1, 3]),
        dict(domain="no_such_domain"),
    ],
)
def test_run_search_rejects_bad_input_before_compute(call: dict, monkeypatch) -> None:
    import torchbc.core.run as driver

    def boom(*a, **k):
        raise AssertionError("computed before checking its input")

    monkeypatch.setattr(driver, "rollout", boom)
    args = dict(domain="simple", task_seeds=[0, 1], method="novelty", bc="spirit")
    args.update(call)
    with pytest.raises(UsageError):
        run_search(args.pop("domain"), args.pop("task_seeds"), **args)


def test_a_batch_refilled_from_a_queue_gives_the_same_runs() -> None:
    """run_jobs with fewer slots than runs, three methods in one batch: every run equals the same run
    searched alone in its own batch (a run's slot, its neighbours and when it starts never matter)."""
    from torchbc.core.run import Job, run_jobs

    methods = {"fit": ("fitness", None), "spirit": ("novelty", "spirit"), "xy": ("novelty", "xy")}
    jobs = [Job((name, s), name, s) for s in SEEDS for name in methods]
    out = run_jobs(DOMAIN, jobs, methods, slots=4, config=SMALL)
    assert len(out) == len(jobs)
    for name, (method, bc) in methods.items():
        for r in cached(method, bc, tuple(SEEDS)):
            assert_same_result(out[(name, r.task_seed)], r)
