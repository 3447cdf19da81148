"""Behaviour characterizations (torchbc.core.bcs) against plain numpy references.

Episodes come from the real simulator (random table policies in `complex` and
`simple_open_forest` mazes) and, to cover early ends and padding, from synthetic
traces drawn over the sensor states each task can produce. Every registered BC
also goes through one generic contract test.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch

from torchbc.core.bcs import (
    BC,
    BCS,
    ActionHistoryBC,
    SpiritBC,
    WeightedBC,
    XyBC,
    get_bc,
    pairwise_euclidean,
    pairwise_hamming,
    spirit_sparse,
    spirit_vectors,
)
from torchbc.core.rollout import rollout
from torchbc.core.sim import Episodes, TablePolicy, World
from torchbc.errors import UsageError
from torchbc.maze import get_domain

DOMAINS = ["complex", "simple_open_forest"]
N_TASKS = 3
RUN_TASKS = [2, 0, 2]  # runs may share a task and need not be in task order
P = 6  # episodes per run


# --------------------------------------------------------------------------- fixtures


@cache
def world_of(domain: str) -> World:
    return World.from_mazes(get_domain(domain).tasks(range(N_TASKS)))


def producible_states(world: World, task: int) -> np.ndarray:
    """Reference: sorted distinct sensor states at the free-cell poses of a task (numpy)."""
    ppt = world.poses_per_task
    sense = world.sense.numpy()[task * ppt : (task + 1) * ppt].reshape(-1, 4)
    free = world.mazes[task].grid.reshape(-1) == 0
    vals = sense[free].reshape(-1)
    return np.unique(vals[vals >= 0])


@cache
def real_episodes(domain: str, seed: int = 0) -> Episodes:
    world = world_of(domain)
    g = torch.Generator().manual_seed(seed)
    task = torch.tensor(RUN_TASKS).repeat_interleave(P)
    table = torch.randint(0, 3, (task.numel(), world.n_states), dtype=torch.int8, generator=g)
    return rollout(world, task, TablePolicy(table), max_steps=200)


@cache
def synthetic_episodes(domain: str, seed: int = 0, max_steps: int = 40) -> Episodes:
    """Traces of random lengths (0 to max_steps) over each task's states, padded like rollout's."""
    world = world_of(domain)
    rng = np.random.default_rng(seed)
    task = np.repeat(RUN_TASKS, P)
    b = task.size
    states = np.full((b, max_steps), -1, dtype=np.int32)
    actions = np.full((b, max_steps), 3, dtype=np.int8)
    length = rng.integers(0, max_steps + 1, size=b)
    length[0] = max_steps
    length[1] = 0
    for i in range(b):
        pool = producible_states(world, int(task[i]))[:5]  # few states: repeated visits
        states[i, : length[i]] = rng.choice(pool, size=length[i])
        actions[i, : length[i]] = rng.integers(0, 3, size=length[i])
    success = length < max_steps
    return Episodes(
        states=torch.from_numpy(states),
        actions=torch.from_numpy(actions),
        length=torch.from_numpy(length.astype(np.int64)),
        final_xy=torch.from_numpy(rng.integers(-5, 25, size=(b, 2))),
        final_heading=torch.from_numpy(rng.integers(0, 4, size=b)),
        success=torch.from_numpy(success),
        success_step=torch.from_numpy(np.where(success, length, -1)),
        task=torch.from_numpy(task.astype(np.int64)),
    )


def episode_rows(ep: Episodes, rows: slice) -> Episodes:
    return Episodes(**{k: v[rows] for k, v in ep.__dict__.items()})


def all_episodes(domain: str) -> list[Episodes]:
    return [real_episodes(domain), synthetic_episodes(domain)]


def run_tasks() -> torch.Tensor:
    return torch.tensor(RUN_TASKS, dtype=torch.int64)


def ref_spirit(states: np.ndarray, actions: np.ndarray, n_states: int) -> np.ndarray:
    """Reference SPIRIT_o vectors, float64 [B, n_states * 3], with plain loops (design §6)."""
    out = np.empty((states.shape[0], n_states * 3))
    for i in range(states.shape[0]):
        counts = np.zeros((n_states, 3))
        for s, a in zip(states[i], actions[i]):
            if s >= 0:
                counts[s, a] += 1
        v = np.full((n_states, 3), 1.0 / 3.0)
        for j in np.nonzero(counts.sum(1))[0]:
            v[j] = counts[j] / counts[j].sum()
        out[i] = v.reshape(-1)
    return out


def ref_pairwise(x: np.ndarray, metric) -> np.ndarray:
    """[R, n, D] -> [R, n, n] with a plain double loop per run."""
    r, n, _ = x.shape
    out = np.zeros((r, n, n))
    for q in range(r):
        for i in range(n):
            for j in range(n):
                out[q, i, j] = metric(x[q, i], x[q, j])
    return out


def euclid(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.sqrt(((u - v) ** 2).sum()))


def by_run(x: np.ndarray) -> np.ndarray:
    return x.reshape(len(RUN_TASKS), P, *x.shape[1:])


# --------------------------------------------------------------------------- spirit


@pytest.mark.parametrize("domain", DOMAINS)
def test_spirit_context_lists_each_tasks_producible_states(domain: str) -> None:
    world = world_of(domain)
    ctx = SpiritBC().context(world, run_tasks())
    assert ctx.n_states == world.n_states
    for r, t in enumerate(RUN_TASKS):
        want = producible_states(world, t)
        n = int(ctx.n_local[r])
        assert n == want.size
        np.testing.assert_array_equal(ctx.states[r, :n].numpy(), want)
        assert (ctx.states[r, n:] == world.n_states).all()


@pytest.mark.parametrize("domain", DOMAINS)
def test_spirit_vectors_match_reference_and_are_distributions(domain: str) -> None:
    world = world_of(domain)
    for ep in all_episodes(domain):
        v = spirit_vectors(ep.states, ep.actions, world.n_states).numpy()
        assert v.shape == (ep.states.shape[0], world.n_states * 3) and v.dtype == np.float32
        want = ref_spirit(ep.states.numpy(), ep.actions.numpy(), world.n_states)
        np.testing.assert_allclose(v, want, atol=1e-6)
        per_state = v.reshape(v.shape[0], world.n_states, 3)
        for i in range(v.shape[0]):
            s = ep.states[i].numpy()
            visited = np.zeros(world.n_states, dtype=bool)
            visited[s[s >= 0]] = True
            np.testing.assert_allclose(per_state[i, visited].sum(1), 1.0, atol=1e-6)
            np.testing.assert_allclose(per_state[i, ~visited], 1.0 / 3.0, atol=1e-7)


@pytest.mark.parametrize("domain", DOMAINS)
def test_spirit_sparse_equals_dense(domain: str) -> None:
    world = world_of(domain)
    for ep in all_episodes(domain):
        sp = spirit_sparse(ep.states, ep.actions, world.n_states)
        assert sp.is_sparse and sp.shape == (ep.states.shape[0], world.n_states * 3)
        dense = spirit_vectors(ep.states, ep.actions, world.n_states)
        torch.testing.assert_close(sp.to_dense() + 1.0 / 3.0, dense, atol=1e-6, rtol=0)
        n_visited = sum(int(torch.unique(s[s >= 0]).numel()) for s in ep.states)
        assert sp._nnz() == 3 * n_visited


@pytest.mark.parametrize("domain", DOMAINS)
def test_spirit_local_distances_equal_full_vector_distances(domain: str) -> None:
    world = world_of(domain)
    bc = SpiritBC()
    ctx = bc.context(world, run_tasks())
    for ep in all_episodes(domain):
        f = bc.features(ep, ctx, len(RUN_TASKS))
        assert f.shape == (len(RUN_TASKS), P, ctx.max_local * 3)
        want = ref_pairwise(by_run(ref_spirit(ep.states.numpy(), ep.actions.numpy(), world.n_states)), euclid)
        np.testing.assert_allclose(bc.distance(f, f).numpy(), want, atol=1e-4, rtol=0)


def test_spirit_features_stay_small_in_forests() -> None:
    world = world_of("simple_open_forest")
    assert world.n_states == 65536
    bc = SpiritBC()
    f = bc.features(real_episodes("simple_open_forest"), bc.context(world, run_tasks()), len(RUN_TASKS))
    assert f.shape[2] <= 3 * 4096


def test_spirit_rejects_states_its_task_cannot_produce() -> None:
    world = world_of("complex")
    bc = SpiritBC()
    ctx = bc.context(world, run_tasks())
    ep = synthetic_episodes("complex")
    have = set(producible_states(world, RUN_TASKS[0]).tolist())
    alien = next(s for s in range(world.n_states) if s not in have)
    states = ep.states.clone()
    states[0, 0] = alien
    bad = Episodes(**{**ep.__dict__, "states": states})
    with pytest.raises(UsageError, match="cannot produce"):
        bc.features(bad, ctx, len(RUN_TASKS))


def test_spirit_weight_view_gathers_global_weights() -> None:
    world = world_of("complex")
    bc = SpiritBC()
    ctx = bc.context(world, run_tasks())
    w = torch.rand(world.n_states * 3, generator=torch.Generator().manual_seed(1))
    wv = bc.weight_view(w, ctx)
    assert wv.shape == (len(RUN_TASKS), ctx.max_local * 3)
    for r in range(len(RUN_TASKS)):
        for i in range(ctx.max_local):
            for k in range(3):
                s = int(ctx.states[r, i])
                want = float(w[s * 3 + k]) if i < int(ctx.n_local[r]) else 0.0
                assert float(wv[r, i * 3 + k]) == want


# --------------------------------------------------------------------------- xy, action history


@pytest.mark.parametrize("domain", DOMAINS)
def test_xy_distance_is_euclidean(domain: str) -> None:
    bc = XyBC()
    for ep in all_episodes(domain):
        f = bc.features(ep, bc.context(world_of(domain), run_tasks()), len(RUN_TASKS))
        np.testing.assert_array_equal(f.numpy(), by_run(ep.final_xy.numpy().astype(np.float32)))
        want = ref_pairwise(by_run(ep.final_xy.numpy().astype(np.float64)), euclid)
        np.testing.assert_allclose(bc.distance(f, f).numpy(), want, atol=1e-4, rtol=0)


@pytest.mark.parametrize("domain", DOMAINS)
def test_action_history_distance_is_hamming_with_padding(domain: str) -> None:
    bc = ActionHistoryBC()
    for ep in all_episodes(domain):
        f = bc.features(ep, None, len(RUN_TASKS))
        assert f.shape == (len(RUN_TASKS), P, ep.actions.shape[1])
        want = ref_pairwise(by_run(ep.actions.numpy()), lambda u, v: float(np.count_nonzero(u != v)))
        np.testing.assert_array_equal(bc.distance(f, f).numpy(), want)


def test_hamming_counts_padding_as_a_symbol() -> None:
    a = torch.tensor([[[0, 1, 3, 3]]], dtype=torch.float32)
    b = torch.tensor([[[0, 1, 2, 3], [0, 1, 3, 3], [3, 3, 3, 3]]], dtype=torch.float32)
    assert pairwise_hamming(a, b).tolist() == [[[1.0, 0.0, 2.0]]]


def test_euclidean_is_exact_for_identical_rows_and_large_offsets() -> None:
    g = torch.Generator().manual_seed(3)
    for dim in (2, 40):
        x = torch.rand(2, 5, dim, generator=g) * 0.01 + 300.0
        x[:, 1] = x[:, 0]
        d = pairwise_euclidean(x, x)
        assert (d[:, 0, 1] == 0).all() and (d.diagonal(dim1=1, dim2=2) == 0).all()
        want = (x.double()[:, :, None] - x.double()[:, None]).square().sum(-1).sqrt()
        np.testing.assert_allclose(d.numpy(), want.numpy(), atol=1e-4, rtol=0)


def test_spirit_float32_precision_is_close_and_names_are_checked() -> None:
    world = world_of("complex")
    ep = real_episodes("complex")
    exact, fast = SpiritBC(), SpiritBC(precision="float32")
    f = exact.features(ep, exact.context(world, run_tasks()), len(RUN_TASKS))
    torch.testing.assert_close(fast.distance(f, f), exact.distance(f, f), atol=3e-3, rtol=0)
    with pytest.raises(UsageError, match="unknown precision 'float16'; known: float64, float32"):
        SpiritBC(precision="float16")


# --------------------------------------------------------------------------- weighted


@pytest.mark.parametrize("domain", DOMAINS)
def test_weighted_spirit_matches_weighted_full_vectors(domain: str) -> None:
    world = world_of(domain)
    g = torch.Generator().manual_seed(2)
    w = torch.rand(world.n_states * 3, generator=g) * 2
    w[: world.n_states] = 0.0  # some zero weights
    bc = WeightedBC(SpiritBC(), w)
    ctx = bc.context(world, run_tasks())
    wn = w.numpy().astype(np.float64)
    for ep in all_episodes(domain):
        f = bc.features(ep, ctx, len(RUN_TASKS))
        full = by_run(ref_spirit(ep.states.numpy(), ep.actions.numpy(), world.n_states))
        want = ref_pairwise(full * wn, euclid)
        np.testing.assert_allclose(bc.distance(f, f).numpy(), want, atol=1e-4, rtol=0)


def test_weighted_xy_scales_each_coordinate() -> None:
    world = world_of("complex")
    bc = get_bc("weighted", base="xy", w=torch.tensor([2.0, 0.5]))
    ep = synthetic_episodes("complex")
    f = bc.features(ep, bc.context(world, run_tasks()), len(RUN_TASKS))
    want = ref_pairwise(by_run(ep.final_xy.numpy() * np.array([2.0, 0.5])), euclid)
    np.testing.assert_allclose(bc.distance(f, f).numpy(), want, atol=1e-4, rtol=0)


def test_weighted_checks_its_weights_and_base() -> None:
    world = world_of("complex")
    with pytest.raises(UsageError, match=r"5 entries.*3072 features"):
        WeightedBC(SpiritBC(), torch.ones(5)).context(world, run_tasks())
    with pytest.raises(UsageError, match="Euclidean base"):
        WeightedBC(ActionHistoryBC(), torch.ones(200))
    with pytest.raises(UsageError, match="1-D"):
        WeightedBC("xy", torch.ones(2, 1))


# --------------------------------------------------------------------------- registry and contract


def test_get_bc_lists_known_names() -> None:
    assert isinstance(get_bc("spirit"), SpiritBC)
    with pytest.raises(UsageError, match=r"unknown BC 'nope'; known: xy, action_history, spirit, weighted"):
        get_bc("nope")


def test_features_need_runs_that_divide_the_batch() -> None:
    with pytest.raises(UsageError, match="n_runs=4"):
        XyBC().features(real_episodes("complex"), None, 4)


@pytest.mark.parametrize("domain", DOMAINS)
@pytest.mark.parametrize("name", sorted(BCS))
def test_bc_contract(name: str, domain: str) -> None:
    """Every registered BC, built with its defaults: shapes, symmetry, zero self-distance, non-negativity."""
    bc = get_bc(name)
    assert isinstance(bc, BC) and bc.name == name
    world = world_of(domain)
    n_runs = len(RUN_TASKS)
    ctx = bc.context(world, run_tasks())
    for ep in all_episodes(domain):
        f = bc.features(ep, ctx, n_runs)
        assert f.ndim == 3 and f.shape[:2] == (n_runs, P) and f.dtype == torch.float32
        assert torch.isfinite(f).all()
        d = bc.distance(f, f)
        assert d.shape == (n_runs, P, P) and d.dtype == torch.float32
        assert torch.isfinite(d).all() and (d >= 0).all()
        torch.testing.assert_close(d, d.transpose(1, 2), atol=1e-5, rtol=0)
        assert (d.diagonal(dim1=1, dim2=2).abs() <= 1e-5).all()
        # rectangular calls agree with the square one
        torch.testing.assert_close(bc.distance(f[:, :2], f[:, 1:]), d[:, :2, 1:], atol=1e-5, rtol=0)
        wv = bc.weight_view(torch.ones(bc.n_features(ctx) or f.shape[2]), ctx)
        assert wv.ndim == 2 and wv.shape[0] in (1, n_runs) and wv.shape[1] == f.shape[2]
        # a run's distances do not depend on which other runs share the batch
        alone = bc.context(world, run_tasks()[1:2])
        f1 = bc.features(episode_rows(ep, slice(P, 2 * P)), alone, 1)
        torch.testing.assert_close(bc.distance(f1, f1)[0], d[1], atol=1e-5, rtol=0)
