"""The compiled kernels (torchbc.core.kernels) against the eager torch code they replace, bit for bit.

Search results must not depend on whether numba is installed, so every kernel is
compared with the eager path on the same inputs: the row sums with `torch.sum`, the
SPIRIT features with the eager features, and whole searches (DNN step, SPIRIT,
mutation all at once) run both ways.
"""

from __future__ import annotations

import os
from functools import cache

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchbc.core import kernels
from torchbc.core.bcs import SpiritBC
from torchbc.core.controllers import N_SCALAR_DRAWS, DNNConfig, Genomes, init_genomes, mutate
from torchbc.core.distance import pairwise_euclidean, pairwise_hamming
from torchbc.core.novelty import knn_novelty
from torchbc.core.policy import DNNPolicy, _Structure, _structure
from torchbc.core.rollout import rollout
from torchbc.core.run import run_search
from torchbc.core.search import SearchConfig
from torchbc.core.sim import Episodes, TablePolicy, World
from torchbc.errors import UsageError
from torchbc.maze import get_domain

pytestmark = pytest.mark.skipif(not kernels.enabled(), reason=f"kernels unavailable: {kernels.why_disabled()}")
PROPS = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and torch.equal(a.view(torch.int32), b.view(torch.int32))


def eager(fn):
    """fn() with the kernels switched off (a context of its own: usable inside hypothesis tests too)."""
    with pytest.MonkeyPatch.context() as m:
        m.setattr(kernels, "enabled", lambda: False)
        return fn()


# --------------------------------------------------------------------------- row sums


@PROPS
@given(
    m=st.integers(1, kernels.MAX_ROW),
    n=st.integers(1, 40),
    seed=st.integers(0, 2**31),
    zeros=st.floats(0.0, 0.9),
)
def test_row_sum_is_torch_sum_bit_for_bit(m: int, n: int, seed: int, zeros: float) -> None:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, m, generator=g) * torch.exp(6 * torch.randn(n, m, generator=g))
    x[torch.rand(n, m, generator=g) < zeros] = 0.0
    got = np.empty(n, np.float32)
    kernels.row_sums(x.numpy(), kernels.sum_width(), got)
    assert same_bits(torch.from_numpy(got), x.sum(1))


def test_switch_and_reason() -> None:
    assert kernels.why_disabled() == "" and kernels.sum_width() in (4, 8, 16)


def test_environment_variable_turns_kernels_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TORCHBC_KERNELS", "0")
    assert not kernels.enabled() and kernels.why_disabled() == "TORCHBC_KERNELS=0"


# --------------------------------------------------------------------------- SPIRIT


@cache
def world_of(domain: str) -> World:
    return World.from_mazes(get_domain(domain).tasks(range(3)))


def traces(domain: str, seed: int, p: int, max_steps: int, run_tasks: list[int]) -> Episodes:
    """Random-length traces over each run's producible states (few: repeated visits), padded as rollout's."""
    world = world_of(domain)
    rng = np.random.default_rng(seed)
    task = np.repeat(run_tasks, p)
    b = task.size
    states = np.full((b, max_steps), -1, dtype=np.int32)
    actions = np.full((b, max_steps), 3, dtype=np.int8)
    for i in range(b):
        n = int(rng.integers(0, max_steps + 1))
        pool = world.state_sets[int(task[i])]
        pool = pool[rng.choice(len(pool), size=min(len(pool), int(rng.integers(1, 8))), replace=False)]
        states[i, :n] = rng.choice(pool, size=n)
        actions[i, :n] = rng.integers(0, 3, size=n)
    z = torch.zeros(b, dtype=torch.int64)
    return Episodes(
        states=torch.from_numpy(states),
        actions=torch.from_numpy(actions),
        length=z,
        final_xy=torch.zeros(b, 2, dtype=torch.int64),
        final_heading=z,
        success=torch.zeros(b, dtype=torch.bool),
        success_step=z - 1,
        task=torch.from_numpy(task.astype(np.int64)),
    )


@PROPS
@given(
    domain=st.sampled_from(["complex", "simple_open_forest"]),
    seed=st.integers(0, 2**31),
    p=st.integers(1, 6),
    max_steps=st.integers(1, 60),
    run_tasks=st.lists(st.integers(0, 2), min_size=1, max_size=4),
)
def test_spirit_features_equal_the_eager_features(
    domain: str, seed: int, p: int, max_steps: int, run_tasks: list[int]
) -> None:
    bc = SpiritBC()
    ctx = bc.context(world_of(domain), torch.tensor(run_tasks))
    ep = traces(domain, seed, p, max_steps, run_tasks)
    got = bc.features(ep, ctx, len(run_tasks))
    assert same_bits(got, eager(lambda: bc.features(ep, ctx, len(run_tasks))))


@pytest.mark.parametrize("domain", ["complex", "complex_open_forest"])
def test_spirit_features_of_real_rollouts(domain: str) -> None:
    world = world_of(domain)
    task = torch.tensor([2, 0, 2]).repeat_interleave(50)
    table = torch.randint(
        0, 3, (task.numel(), world.n_states), dtype=torch.int8, generator=torch.Generator().manual_seed(1)
    )
    ep = rollout(world, task, TablePolicy(table), max_steps=200)
    bc = SpiritBC()
    ctx = bc.context(world, torch.tensor([2, 0, 2]))
    got = bc.features(ep, ctx, 3)
    assert same_bits(got, eager(lambda: bc.features(ep, ctx, 3)))
    assert bool((got != 0).any())
    sub = bc.context(world, torch.tensor([0, 2, 2, 0])).select(torch.tensor([1, 3]))  # a selected context
    ep2 = rollout(world, torch.tensor([2, 0]).repeat_interleave(7), TablePolicy(table[:14]), max_steps=200)
    assert same_bits(bc.features(ep2, sub, 2), eager(lambda: bc.features(ep2, sub, 2)))


def test_spirit_kernel_rejects_states_a_task_cannot_produce() -> None:
    world = world_of("complex")
    ep = traces("complex", 0, 3, 20, [0, 1])
    alien = next(s for s in range(world.n_states) if s not in set(world.state_sets[1].tolist()))
    ep.states[4, 0] = alien  # run 1 (episodes 3-5)
    bc = SpiritBC()
    with pytest.raises(UsageError, match="cannot produce"):
        bc.features(ep, bc.context(world, torch.tensor([0, 1])), 2)


# --------------------------------------------------------------------------- whole searches

WILD = DNNConfig(p_add_conn=0.6, p_del_conn=0.2, p_add_node=0.35, p_del_node=0.1, p_weight=0.5, weight_step=2.0)


@pytest.mark.parametrize(
    "domain, dnn",
    [
        ("complex", DNNConfig()),
        ("complex", WILD),
        ("complex_open_forest", WILD),
        ("simple", DNNConfig(init_weight=5.0, hidden_bias=False)),  # torchbc 0.2's DNN
    ],
)
def test_searches_are_identical_with_and_without_kernels(domain: str, dnn: DNNConfig) -> None:
    config = SearchConfig(pop_size=40, n_parents=10, children_per_parent=4, max_evals=400)

    def search():
        return run_search(domain, range(4), method="novelty", bc="spirit", config=config, dnn=dnn)

    fast, slow = search(), eager(search)
    assert any(int(r.n_hidden.max()) > 0 for r in fast)
    for a, b in zip(fast, slow):
        for f in ("task_seed", "solved", "evaluations", "best_fitness"):
            assert getattr(a, f) == getattr(b, f), f
        assert np.array_equal(a.n_connections, b.n_connections) and np.array_equal(a.n_hidden, b.n_hidden)
        for x, y in ((a.first, b.first), (a.success, b.success)):
            assert (x is None) == (y is None)
            if x is not None:
                assert np.array_equal(x.states, y.states) and np.array_equal(x.actions, y.actions)


# --------------------------------------------------------------------------- mutation


@PROPS
@given(
    seed=st.integers(0, 2**31),
    rounds=st.integers(1, 12),
    order=st.sampled_from(["weights_first", "structure_first"]),
    max_hidden=st.sampled_from([0, 1, 3, 16]),
    n_sensors=st.sampled_from([10, 16]),
    wild=st.booleans(),
    hidden_bias=st.booleans(),
)
def test_mutation_equals_the_eager_mutation(
    seed: int, rounds: int, order: str, max_hidden: int, n_sensors: int, wild: bool, hidden_bias: bool
) -> None:
    """Generations of mutation from random uniforms (also 0 and near-1 draws): identical genomes, with and
    without the new neurons' bias connections (design §4.4)."""
    extra = dict(p_add_conn=0.7, p_del_conn=0.3, p_add_node=0.7, p_del_node=0.3, p_weight=0.7) if wild else {}
    cfg = DNNConfig(n_sensors=n_sensors, max_hidden=max_hidden, mutation_order=order, hidden_bias=hidden_bias, **extra)
    g = torch.Generator().manual_seed(seed)
    pop = 24
    genomes = init_genomes(cfg, torch.rand(pop, cfg.n_targets * cfg.n_sources, generator=g))
    for _ in range(rounds):
        u = torch.rand(pop, N_SCALAR_DRAWS, generator=g)
        u[torch.rand(pop, N_SCALAR_DRAWS, generator=g) < 0.05] = 0.0
        u[torch.rand(pop, N_SCALAR_DRAWS, generator=g) < 0.05] = float(np.float32(1) - np.finfo(np.float32).epsneg)
        c = int(genomes.n_connections().max()) + 1 + int(torch.randint(0, 4, (1,), generator=g))
        uw = torch.rand(pop, 2, c, generator=g)
        rows = torch.randint(0, pop, (pop,), generator=g)  # parents picked with repeats, as selection does
        got = mutate(cfg, genomes, u, uw, rows=rows)
        want = eager(lambda: mutate(cfg, genomes, u, uw, rows=rows))
        assert same_bits(eager(lambda: mutate(cfg, genomes[rows], u, uw)).weight, want.weight)
        assert same_bits(got.weight, want.weight)
        assert torch.equal(got.mask, want.mask) and torch.equal(got.hidden, want.hidden)
        genomes = got


@PROPS
@given(
    seed=st.integers(0, 2**31),
    agents=st.integers(0, 40),
    h=st.integers(0, 16),
    hmax_of_h=st.floats(0, 1),
    density=st.sampled_from([0.0, 0.1, 0.5, 1.0]),
    tasks=st.integers(1, 4),
)
def test_policy_structure_is_the_eager_one(
    seed: int, agents: int, h: int, hmax_of_h: float, density: float, tasks: int
) -> None:
    """DNNPolicy's structure from one pass over the genomes (kernels.dnn_structure) is the eager one
    (policy._structure), array for array and bit for bit: the neurons that reach an output through any
    chain, the recurrent rows, the table columns, the largest weight read; NaN weights count as
    connections (and make `top` NaN), -0.0 as none."""
    g = torch.Generator().manual_seed(seed)
    hmax, ni = round(hmax_of_h * h), 11
    m, n = h + 3, ni + h
    w = torch.randn(agents, m, n, generator=g)
    w[torch.rand(agents, m, n, generator=g) >= density] = 0.0
    if agents and hmax and seed % 3 == 0:
        w[0, -1, ni] = float("nan")
    if agents and hmax:
        w[-1, 0, ni + hmax - 1] = -0.0
        w[-1, h, ni] = -0.0
    inverse = torch.randint(0, tasks, (agents,), generator=g)
    s_task = torch.randint(1, 50, (tasks,), generator=g)
    want = _structure(w, hmax, ni, h, inverse, s_task)
    *arrays, top = kernels.dnn_structure(w.numpy(), hmax, ni, h, inverse.numpy(), s_task.numpy())
    got = _Structure(*map(torch.from_numpy, arrays), torch.tensor(top, dtype=torch.float32))
    for name, x, y in zip(_Structure._fields, got, want):
        assert x.dtype == y.dtype and x.shape == y.shape and same_bits(x, y), name


@pytest.mark.skipif(not kernels.in_order_tables(), reason="torch.mm does not sum in input order here")
@PROPS
@given(
    seed=st.integers(0, 2**31),
    ni=st.sampled_from([11, 17]),
    tasks=st.lists(st.tuples(st.integers(1, 300), st.integers(0, 200)), min_size=1, max_size=4),
)
def test_tables_in_input_order_are_torch_mm(seed: int, ni: int, tasks: list[tuple[int, int]]) -> None:
    """kernels.fill_tables (kernels.table_row, row by row) writes, for every task marked as summed in input
    order (at least TABLE_MIN states and columns), exactly torch.mm's table (bits @ w_inᵀ of each state's
    sensor bits and a bias, bit for bit: -0.0 and zero weights included), marks its lut entries filled, and
    leaves the other tasks' tables and entries alone (DNNPolicy computes those with torch.mm)."""
    rng = np.random.default_rng(seed)
    count = np.array([s for s, _ in tasks], np.int64)
    per_task = np.array([c for _, c in tasks], np.int64)
    s_max, stride = int(count.max()), 2 ** (ni - 1) + 1
    sv = rng.integers(0, 2 ** (ni - 1), (len(tasks), s_max)).astype(np.int32)
    bits = np.concatenate([(sv[..., None] >> np.arange(ni - 1)) & 1, np.ones((len(tasks), s_max, 1), np.int32)], 2)
    w_in = rng.standard_normal((int(per_task.sum()), ni)).astype(np.float32)
    w_in[rng.random(w_in.shape) < 0.4] = 0.0
    w_in[rng.random(w_in.shape) < 0.05] = -0.0
    out = np.full(int((count * per_task).sum()), np.float32(7.0))
    meta = np.zeros((len(tasks), 5), np.int64)
    lo = off = 0
    for u, (s_u, c) in enumerate(tasks):
        meta[u] = (off, c, lo, u * s_max, s_u if min(s_u, c) >= kernels.TABLE_MIN else 0)
        lo += c
        off += s_u * c
    ready = np.zeros(len(tasks) * stride, np.uint8)
    kernels.fill_tables(out, (ready, meta, np.ascontiguousarray(w_in.T), sv.reshape(-1), stride))
    for u, (s_u, c) in enumerate(tasks):
        o, lo = int(meta[u, 0]), int(meta[u, 2])
        got = out[o : o + s_u * c]
        if min(s_u, c) >= kernels.TABLE_MIN:
            x = torch.from_numpy(bits[u, :s_u].astype(np.float32))
            want = torch.mm(x, torch.from_numpy(w_in[lo : lo + c]).t())
            assert same_bits(torch.from_numpy(got.copy()), want.reshape(-1))
            assert ready[u * stride : (u + 1) * stride].all()
        else:
            assert (got == 7.0).all() and not ready[u * stride : (u + 1) * stride].any()


# --------------------------------------------------------------------------- novelty


@PROPS
@given(
    seed=st.integers(0, 2**31),
    runs=st.integers(1, 3),
    p=st.integers(1, 12),
    cap=st.integers(0, 10),
    k=st.integers(1, 16),
    dim=st.sampled_from([2, 40]),
    duplicates=st.booleans(),
)
def test_knn_novelty_equals_the_eager_novelty(
    seed: int, runs: int, p: int, cap: int, k: int, dim: int, duplicates: bool
) -> None:
    """Random populations and archives of any fill (also empty, also fewer than k neighbours), with ties."""
    g = torch.Generator().manual_seed(seed)
    pop = torch.randn(runs, p, dim, generator=g)
    if duplicates:  # identical behaviours: zero distances and ties
        pop[:, ::2] = pop[:, :1].clone()
    archive = torch.randn(runs, cap, dim, generator=g)
    sizes = torch.randint(0, cap + 1, (runs,), generator=g)
    got = knn_novelty(pop, archive, sizes, k, pairwise_euclidean)
    assert same_bits(got, eager(lambda: knn_novelty(pop, archive, sizes, k, pairwise_euclidean)))


# --------------------------------------------------------------------------- distances


@PROPS
@given(
    seed=st.integers(0, 2**31),
    runs=st.integers(1, 3),
    n=st.integers(1, 9),
    m=st.integers(1, 9),
    dim=st.sampled_from([17, 40, 318, 1383, 4149]),
    sparse=st.booleans(),
)
def test_float64_distances_equal_the_eager_distances(
    seed: int, runs: int, n: int, m: int, dim: int, sparse: bool
) -> None:
    """Norms (torch.sum's float64 order, also the long cascaded rows of forests) and the epilogue: same bits."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(runs, n, dim, generator=g) * torch.exp(2 * torch.randn(runs, n, dim, generator=g))
    b = torch.randn(runs, m, dim, generator=g)
    if sparse:  # SPIRIT-like: mostly zeros, some identical rows
        a[torch.rand(a.shape, generator=g) < 0.9] = 0.0
        b[:, :1] = a[:, :1]
    for x, y in ((a, b), (a, a), (a[:, ::2], b)):  # also a population against itself, and a strided view
        assert same_bits(pairwise_euclidean(x, y), eager(lambda: pairwise_euclidean(x, y)))


@PROPS
@given(
    seed=st.integers(0, 2**31),
    runs=st.integers(1, 3),
    n=st.integers(0, 9),
    m=st.integers(0, 12),
    dim=st.integers(1, 16),
    scale=st.sampled_from([1e-20, 1.0, 1e3, 1e20]),
)
def test_few_feature_distances_equal_the_eager_slices(
    seed: int, runs: int, n: int, m: int, dim: int, scale: float
) -> None:
    """The direct form (xy, autoencoder codes): same bits as the eager per-feature slices, also for a strided
    archive view, a population against itself, identical rows, tiny and huge values (underflow, overflow)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(runs, n, dim, generator=g) * scale
    buf = torch.randn(runs, m + 3, dim, generator=g) * scale
    if n and m:
        buf[:, :1] = a[:, :1]
    b = buf[:, :m]  # as the novelty archive: the used rows of a larger buffer
    for x, y in ((a, b), (a, a), (a.to(torch.float64), b.to(torch.float64))):
        assert same_bits(pairwise_euclidean(x, y), eager(lambda: pairwise_euclidean(x, y)))


@PROPS
@given(
    seed=st.integers(0, 2**31),
    runs=st.integers(1, 3),
    n=st.integers(0, 9),
    m=st.integers(0, 12),
    steps=st.sampled_from([1, 31, 32, 33, 64, 200, 257]),
    n_symbols=st.integers(1, 4),
    stray=st.sampled_from([None, 1.5, -1.0, 4.0, float("nan"), float("inf")]),
)
def test_hamming_distances_equal_the_one_hot_products(
    seed: int, runs: int, n: int, m: int, steps: int, n_symbols: int, stray: "float | None"
) -> None:
    """The packed 2-bit fields and popcounts give the one-hot products' counts, for every symbol count up to 4,
    any length (word boundaries), padded tails, repeated rows; a value that is no symbol (which the one-hot
    form counts as differing even from itself) sends the call back to the one-hot form."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randint(0, n_symbols, (runs, n, steps), generator=g).float()
    b = torch.randint(0, n_symbols, (runs, m, steps), generator=g).float()
    if n and m:
        b[:, :1] = a[:, :1]  # identical behaviours: distance 0
        a[:, :, steps // 2 :] = n_symbols - 1  # an early end: the pad symbol to the end
    if stray is not None and n:
        a[0, 0, steps // 3] = stray
    for x, y in ((a, b), (a, a)):
        got = pairwise_hamming(x, y, n_symbols)
        assert got.dtype == torch.float32 and torch.equal(got, eager(lambda: pairwise_hamming(x, y, n_symbols)))


def test_hamming_distances_use_the_packed_kernel_only_for_symbols(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real = kernels.hamming_packed
    monkeypatch.setattr(kernels, "hamming_packed", lambda *a: calls.append(1) or real(*a))
    a = torch.tensor([[[0.0, 1.0, 2.0, 3.0], [3.0, 3.0, 3.0, 3.0]]])
    assert pairwise_hamming(a, a).tolist() == [[[0.0, 3.0], [3.0, 0.0]]] and calls == [1]
    stray = a.clone()
    stray[0, 0, 0] = 0.5  # no symbol: differs from itself in the one-hot form
    assert pairwise_hamming(stray, stray).tolist() == [[[1.0, 3.0], [3.0, 0.0]]] and calls == [1]
    assert pairwise_hamming(a, a, n_symbols=5).tolist() == [[[0.0, 3.0], [3.0, 0.0]]] and calls == [1]


def test_float64_row_sums_follow_torch_for_every_checked_length() -> None:
    width = kernels.sum64_width()
    assert width in (2, 4, 8)
    g = torch.Generator().manual_seed(3)
    for m in (1, 3, 4, 5, 63, 64, 65, 256, 257, 1024, 4149, 9000):
        x = torch.randn(5, m, generator=g)
        wide, norms = torch.empty(5, m, dtype=torch.float64), torch.empty(5, dtype=torch.float64)
        kernels.sq_norms(x.numpy(), wide.numpy(), norms.numpy(), width)
        assert torch.equal(wide, x.double())
        assert torch.equal(norms.view(torch.int64), x.double().square().sum(-1).view(torch.int64)), m


# --------------------------------------------------------------------------- table rollouts


@PROPS
@given(
    seed=st.integers(0, 2**31),
    domain=st.sampled_from(["simple", "complex_open", "simple_forest"]),
    b=st.integers(1, 700),
    max_steps=st.integers(1, 200),
    threads=st.sampled_from([1, 2]),
    bias=st.booleans(),
)
def test_table_rollouts_equal_the_eager_table_path(
    seed: int, domain: str, b: int, max_steps: int, threads: int, bias: bool
) -> None:
    """kernels.table_rollout against rollout's torch table path: every Episodes field, blocks and chunks of any size."""
    world = world_of(domain)
    g = torch.Generator().manual_seed(seed)
    table = torch.randint(0, 3, (b, world.n_states), dtype=torch.int8, generator=g)
    if bias:  # mostly forward: more agents reach the goal, early and at different steps
        table[torch.rand(table.shape, generator=g) < 0.7] = 2
    task = torch.randint(0, world.n_tasks, (b,), generator=g)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        got = rollout(world, task, TablePolicy(table), max_steps=max_steps)
        want = eager(lambda: rollout(world, task, TablePolicy(table), max_steps=max_steps))
    finally:
        torch.set_num_threads(old)
    for f in ("states", "actions", "length", "final_xy", "final_heading", "success", "success_step"):
        assert torch.equal(getattr(got, f), getattr(want, f)), f
    int32_table = TablePolicy(table.to(torch.int32))  # the int32 flat table, not the int8 view
    assert torch.equal(rollout(world, task, int32_table, max_steps=max_steps).states, want.states)


# --------------------------------------------------------------------------- corner cases (review findings)


@pytest.mark.parametrize("hidden", [40, 64, 129])
def test_wide_recurrent_sums_follow_torch_sum(hidden: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """An output fed by `hidden` recurrent inputs (max_hidden allows 256): the kernel's sum is torch.sum's.

    The other output's bias is set to the eager sum, so any rounding difference flips the action.
    """
    cfg = DNNConfig(n_sensors=get_domain("simple").n_sensors, max_hidden=hidden)
    world = world_of("simple")
    ni, m, n = cfg.n_sensors + 1, cfg.n_targets, cfg.n_sources
    g = torch.Generator().manual_seed(hidden)
    bias_h, w_rec = torch.rand(hidden, generator=g) * 2 - 1, torch.rand(hidden, generator=g) * 2 - 1

    def genomes(c: float) -> Genomes:
        w = torch.zeros(1, m, n)
        w[0, :hidden, cfg.n_sensors] = bias_h  # hidden j: its bias only
        w[0, hidden, ni : ni + hidden] = w_rec  # output 0: the sum of `hidden` recurrent products
        w[0, hidden + 1, cfg.n_sensors] = c  # output 1: a constant
        w[0, hidden + 2, cfg.n_sensors] = -100.0
        return Genomes(w, w != 0, torch.ones(1, hidden, dtype=torch.bool))

    task = torch.zeros(1, dtype=torch.int64)
    h = torch.tanh(bias_h)  # every hidden activation from step 1 on
    exact = float((w_rec * h).sum())  # torch.sum's order (the eager step's)
    eps = {}
    for mode in ("kernel", "eager"):
        with monkeypatch.context() as mp:
            if mode == "eager":
                mp.setattr(kernels, "enabled", lambda: False)
            for c in (exact, float(np.nextafter(np.float32(exact), np.float32(1))), 0.0):
                gen = genomes(c)
                eps[mode, c] = rollout(world, task, DNNPolicy(cfg, gen, world, task), 30)
    for key in [k for k in eps if k[0] == "kernel"]:
        assert torch.equal(eps[key].actions, eps["eager", key[1]].actions), key


def test_spirit_kernel_rejects_states_past_the_state_count() -> None:
    world = world_of("complex")
    bc = SpiritBC()
    ctx = bc.context(world, torch.tensor([0, 1]))
    for bad in (world.n_states + int(world.state_sets[1][0]), 10**6):
        ep = traces("complex", 1, 3, 20, [0, 1])
        ep.states[4, 0] = bad
        with pytest.raises(UsageError, match="cannot produce"):
            bc.features(ep, ctx, 2)


def test_direct_policy_calls_check_their_states() -> None:
    cfg = DNNConfig(n_sensors=10, max_hidden=4)
    world = world_of("complex")
    genomes = init_genomes(
        cfg, torch.rand(2, cfg.n_targets * cfg.n_sources, generator=torch.Generator().manual_seed(0))
    )
    pol = DNNPolicy(cfg, genomes, world, torch.zeros(2, dtype=torch.int64))
    with pytest.raises(IndexError, match="sensor states"):
        pol(torch.tensor([5, world.n_states], dtype=torch.int32), torch.arange(2))


def test_distances_of_permuted_features_equal_the_eager_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(5)
    a = torch.randn(2, 300, 50, generator=g).transpose(1, 2)  # [2, 50, 300], not contiguous
    b = a[:, :30] + 1e-4 * torch.randn(2, 30, 300, generator=g)
    got = pairwise_euclidean(a, b)
    monkeypatch.setattr(kernels, "enabled", lambda: False)
    assert same_bits(got, pairwise_euclidean(a, b))


def test_spirit_features_are_float32_whatever_the_default_dtype() -> None:
    bc = SpiritBC()
    ctx = bc.context(world_of("complex"), torch.tensor([0]))
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        assert bc.features(traces("complex", 0, 2, 10, [0]), ctx, 1).dtype == torch.float32
    finally:
        torch.set_default_dtype(old)


def test_mutation_with_float64_uniforms_fails_as_the_eager_path_does(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = DNNConfig()
    g = torch.Generator().manual_seed(0)
    genomes = init_genomes(cfg, torch.rand(4, cfg.n_targets * cfg.n_sources, generator=g))
    u = torch.rand(4, N_SCALAR_DRAWS, generator=g, dtype=torch.float64)
    uw = torch.rand(4, 2, 40, generator=g, dtype=torch.float64)
    outcomes = []
    for mode in ("kernel", "eager"):
        with monkeypatch.context() as mp:
            if mode == "eager":
                mp.setattr(kernels, "enabled", lambda: False)
            try:
                mutate(cfg, genomes, u, uw)
                outcomes.append("ok")
            except Exception as e:  # the eager path's own error, whatever it is
                outcomes.append(type(e).__name__)
    assert outcomes[0] == outcomes[1]


# --------------------------------------------------------------------------- sparse float64 distances


def blocked_model(a: np.ndarray, b: np.ndarray, kc: int) -> np.ndarray:
    """The order sparse_sq_dists reproduces, dense and in plain numpy: c = |a|² + |b|², then per block of kc
    features c = c + (-2)·(the block's products summed in feature order from 0). Norms as torch sums them.
    Each numpy op below is one IEEE float64 operation per element, so every pair gets exactly these roundings."""
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    aa = torch.from_numpy(a64).square().sum(-1).numpy()
    bb = torch.from_numpy(b64).square().sum(-1).numpy()
    out = aa[:, :, None] + bb[:, None, :]
    for k0 in range(0, a.shape[2], kc):
        acc = np.zeros_like(out)
        for k in range(k0, min(a.shape[2], k0 + kc)):
            acc = acc + a64[:, :, None, k] * b64[:, None, :, k]
        out = out + (-2.0) * acc
    return out


def csr(x: np.ndarray) -> tuple:
    flat = np.ascontiguousarray(x.reshape(-1, x.shape[-1]))
    ptr, idx, val = np.empty(flat.shape[0] + 1, np.int64), np.empty(flat.size, np.int32), np.empty(flat.size)
    norms = np.empty(flat.shape[0])
    assert kernels.sparse_rows(flat, kernels.sum64_width(), True, ptr, idx, val, norms) == 0
    return ptr, idx, val, norms


@PROPS
@given(
    d=st.integers(1, 700),
    n=st.integers(1, 9),
    m=st.integers(1, 9),
    kc=st.sampled_from([1, 8, 16, 128, 160, 256]),
    density=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31),
)
def test_sparse_distances_sum_in_the_blocked_order(d: int, n: int, m: int, kc: int, density: float, seed: int) -> None:
    # Skipping zero products changes no bit: the sparse kernel equals the dense blocked sum, on any CPU.
    rng = np.random.default_rng(seed)
    x = (rng.standard_normal((2, n + m, d)) * np.exp(3 * rng.standard_normal((2, n + m, 1)))).astype(np.float32)
    x[rng.random(x.shape) > density] = 0.0
    x[:, -1] = x[:, 0]  # a repeated row
    a, b = np.ascontiguousarray(x[:, :n]), np.ascontiguousarray(x[:, n:])
    got = np.empty((2, n, m))
    kernels.sparse_sq_dists(*csr(a), *csr(b), n, m, d, kc, got)
    want = blocked_model(a, b, kc)
    assert np.array_equal(got, want)
    a[:, -1] = a[:, 0]  # a against itself, with a repeated row: the upper triangle computed, the lower mirrored
    ca = csr(a)
    itself = np.empty((2, n, n))
    kernels.sparse_sq_dists(*ca, *ca, n, n, d, kc, itself, True)
    assert np.array_equal(itself, blocked_model(a, a, kc))
    ptr, idx, val, norms = csr(a)
    assert np.array_equal(norms, torch.from_numpy(a.astype(np.float64)).square().sum(-1).numpy().reshape(-1))
    assert np.array_equal(idx[: ptr[-1]], np.nonzero(a.reshape(-1, d))[1])


# The "fast" distances are the compiled kernel; the references below take torch.sum's squared norms, which
# equal the fixed-width ones where torch sums float64 at that width.
FAST_REFERENCE = pytest.mark.skipif(
    not kernels.enabled() or kernels.sum64_width() != 4, reason="no kernels, or torch.sum's float64 width is not 4"
)


def test_fixed_block_is_mkls_avx_block_as_measured() -> None:
    # gemm_block's measurements under MKL_CBWR=AVX on an Intel CPU (design §3.3); the AVX test below checks
    # the formula on the domains' widths wherever that path is reproduced.
    measured = {17: 256, 100: 256, 256: 256, 300: 152, 318: 160, 327: 164, 329: 164, 340: 172, 342: 172}
    measured |= {354: 180, 500: 252, 510: 256, 511: 256, 1383: 256, 1443: 256, 4149: 256}
    assert {d: kernels.fixed_block(d) for d in measured} == measured
    with pytest.raises(ValueError, match="0"):
        kernels.fixed_block(0)


@FAST_REFERENCE
@PROPS
@given(
    runs=st.integers(1, 3),
    n=st.integers(1, 13),
    m=st.integers(1, 13),
    d=st.sampled_from([17, 40, 300, 327, 600]),
    density=st.floats(0.0, 1.0),
    itself=st.booleans(),
    strided=st.booleans(),
    seed=st.integers(0, 2**31),
)
def test_fast_distances_sum_in_the_fixed_order_on_any_shape(
    runs: int, n: int, m: int, d: int, density: float, itself: bool, strided: bool, seed: int
) -> None:
    # "fast": the sparse kernel for every shape, density and layout (odd self-products, a few rows, dense
    # rows, an archive-like view), in MKL's AVX order (fixed_block), so the same bits on every CPU.
    from torchbc.core.distance import distance_mode

    rng = np.random.default_rng(seed)
    x = (rng.standard_normal((runs, n + m + 2, d)) * np.exp(2 * rng.standard_normal((runs, n + m + 2, 1)))).astype(
        np.float32
    )
    x[rng.random(x.shape) > density] = 0.0
    x[:, n - 1] = x[:, 0]  # identical behaviours (computed once, copied)
    store = torch.from_numpy(x)
    a = store[:, :n].contiguous()
    b = a if itself else (store[:, n : n + m] if strided else store[:, n : n + m].contiguous())
    with distance_mode("fast"):
        got = pairwise_euclidean(a, b)
    want = torch.from_numpy(blocked_model(a.numpy(), b.contiguous().numpy(), kernels.fixed_block(d)))
    assert torch.equal(got, want.clamp_min_(0.0).sqrt_().to(torch.float32))
    exact = pairwise_euclidean(a, b).double()  # the default: this CPU's dense product; roundings apart
    a64, b64 = a.double(), b.double()
    scale = a64.square().sum(-1)[:, :, None] + b64.square().sum(-1)[:, None, :]  # the cancellation's size
    assert ((got.double().square() - exact.square()).abs() <= 1e-6 * exact.square() + 1e-13 * scale).all()


@FAST_REFERENCE
def test_a_fast_search_equals_one_with_the_reference_distances() -> None:
    # The batched search with distances="fast" against the same search whose BC computes its distances with
    # the plain-numpy model of the fixed order (the oracle): the same runs, move for move.
    class ModelSpirit(SpiritBC):
        def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            d2 = torch.from_numpy(blocked_model(a.numpy(), b.contiguous().numpy(), kernels.fixed_block(a.shape[2])))
            return d2.clamp_min_(0.0).sqrt_().to(torch.float32)

    def outcome(bc, distances: str) -> list:
        cfg = SearchConfig(max_evals=900, distances=distances)
        res = run_search("complex", range(3), method="novelty", bc=bc, config=cfg)
        return [(r.solved, r.evaluations, r.best_fitness, r.n_connections.tolist()) for r in res]

    from torchbc.core import distance

    sparse, calls = distance._sparse_euclidean, []

    def spy(a, b, entry, fixed=False):  # every distance of the fast search takes the fixed-order kernel
        out = sparse(a, b, entry, fixed)
        calls.append((fixed, out is not None))
        return out

    distance._sparse_euclidean = spy
    try:
        fast = outcome("spirit", "fast")
    finally:
        distance._sparse_euclidean = sparse
    assert len(calls) >= 10 and set(calls) == {(True, True)}, calls
    assert fast == outcome(ModelSpirit(), "exact")


def test_bad_distance_mode_is_a_clear_error(monkeypatch) -> None:
    from torchbc.core.distance import distance_mode, require_mode

    with pytest.raises(UsageError, match="'sloppy'.*exact, fast"):
        SearchConfig(distances="sloppy")
    with pytest.raises(UsageError, match="'sloppy'"), distance_mode("sloppy"):
        pass
    # a run recorded as "fast" never computes "exact" silently: where fast cannot run, it is refused
    with pytest.raises(UsageError, match="device 'cuda'.*'exact'"):
        require_mode("fast", "cuda")
    require_mode("exact", "cuda")
    monkeypatch.setenv("TORCHBC_KERNELS", "0")
    with pytest.raises(UsageError, match="needs the compiled kernels.*TORCHBC_KERNELS=0.*'exact'"):
        run_search(
            "simple", range(1), method="novelty", bc="spirit", config=SearchConfig(max_evals=100, distances="fast")
        )


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", [0, 17, 38])  # the first chunk of 16, the second, the short last one
def test_sparse_rows_find_a_non_finite_value_in_any_chunk(bad: float, where: int) -> None:
    x = np.zeros((2, 39), np.float32)
    x[0, 3], x[1, where] = -0.0, bad  # -0.0 is a zero, as before
    ptr, idx, val, norms = np.empty(3, np.int64), np.empty(78, np.int32), np.empty(78), np.empty(2)
    assert kernels.sparse_rows(x, kernels.sum64_width(), True, ptr, idx, val, norms) == 1
    x[1, where] = 2.0
    assert kernels.sparse_rows(x, kernels.sum64_width(), True, ptr, idx, val, norms) == 0
    assert list(ptr) == [0, 0, 1] and idx[0] == where and val[0] == 2.0 and list(norms) == [0.0, 4.0]


def test_sparse_rows_report_non_finite_and_dense_inputs() -> None:
    x = np.zeros((3, 40), np.float32)
    x[1, 5] = np.inf
    ptr, idx, val, norms = np.empty(4, np.int64), np.empty(120, np.int32), np.empty(120), np.empty(3)
    assert kernels.sparse_rows(x, kernels.sum64_width(), True, ptr, idx, val, norms) == 1
    x[1, 5] = 1.0
    x[2, :] = 2.0
    assert kernels.sparse_rows(x, kernels.sum64_width(), True, ptr, idx[:10], val[:10], norms) == 2


_AVX_SCRIPT = r"""
import numpy as np, torch
torch.set_num_threads(1)
from torchbc.core import distance, kernels
from torchbc.core.run import run_search
from torchbc.core.search import SearchConfig
# 318 / 4149 / 300 / 100: widths of the first measurements; 327 ... 1443: the SPIRIT widths of the
# domains (complex, complex_open, simple_open, simple, simple_open_forest, complex_open_forest)
blocks = {d: kernels.gemm_block(d) for d in (318, 4149, 300, 100, 327, 342, 348, 354, 1413, 1443)}
print("blocks", blocks)
fixed = {d: kernels.fixed_block(d) for d in blocks}
if 0 not in blocks.values():  # the "fast" distances' order is this path's, on every width measured
    assert fixed == blocks, (fixed, blocks)
if 0 in blocks.values():
    print("UNREPRODUCED")
    raise SystemExit(0)
sparse = distance._sparse_euclidean
dense = lambda *a: None
rng = np.random.default_rng(7)
cases = ((4149, 100, 300, 0.03), (318, 100, 100, 0.1), (318, 8, 4, 0.05), (4149, 7, 40, 0.01), (1000, 30, 3, 0.02),
         (327, 100, 100, 0.1), (354, 100, 60, 0.05), (342, 9, 5, 0.1), (318, 17, 8, 0.1), (1443, 13, 9, 0.1))
for d, n, m, dens in cases:
    shape = (3, n + m + 5, d)
    x = torch.from_numpy((rng.standard_normal(shape) * (rng.random(shape) < dens)).astype(np.float32))
    a = x[:, :n].contiguous()
    for b in (a, x[:, n:n + m].contiguous(), x[:, n:n + m]):
        distance._sparse_euclidean = dense
        want = distance.pairwise_euclidean(a, b)
        distance._sparse_euclidean = sparse
        got = distance.pairwise_euclidean(a, b)
        assert torch.equal(got.view(torch.int32), want.view(torch.int32)), (d, n, m)
for d, n, m in ((1443, 100, 60), (327, 64, 30)):  # many repeated rows on both sides (identical behaviours)
    base = torch.from_numpy((rng.standard_normal((2, 12, d)) * (rng.random((2, 12, d)) < 0.05)).astype(np.float32))
    pick = torch.from_numpy(rng.integers(0, 12, n + m))
    x = base[:, pick].contiguous()
    a, b = x[:, :n].contiguous(), x[:, n:].contiguous()
    for other in (a, b):
        distance._sparse_euclidean = dense
        want = distance.pairwise_euclidean(a, other)
        distance._sparse_euclidean = sparse
        got = distance.pairwise_euclidean(a, other)
        assert torch.equal(got.view(torch.int32), want.view(torch.int32)), ("repeated", d, n, m)
for step in range(6):  # fresh tensors of one shape, each freed before the next (its memory is reused)
    x = torch.rand(2, 50, 4149, generator=torch.Generator().manual_seed(step))
    x = x * (x < 0.02)  # torch's allocator hands the same memory to consecutive tensors of one size
    distance._sparse_euclidean = sparse
    got = [distance.pairwise_euclidean(x, x), distance.pairwise_euclidean(x, x[:, :20].contiguous())]
    distance._sparse_euclidean = dense
    want = [distance.pairwise_euclidean(x, x), distance.pairwise_euclidean(x, x[:, :20].contiguous())]
    assert all(torch.equal(g, w) for g, w in zip(got, want)), step
    del x, got, want
used = []
def counted(*args):
    r = sparse(*args)
    used.append(r is not None)
    return r
out = {}
for mode in ("sparse", "dense"):
    distance._sparse_euclidean = counted if mode == "sparse" else dense
    cfg = SearchConfig(max_evals=2500)
    res = run_search("complex_open_forest", range(3), method="novelty", bc="spirit", config=cfg)
    out[mode] = [(r.solved, r.evaluations, r.best_fitness, r.n_connections.tolist(), r.n_hidden.tolist()) for r in res]
assert out["sparse"] == out["dense"], out
assert sum(used) > 20, used  # the search did take the sparse product
print("SAME")
"""


def test_sparse_distances_equal_the_dense_product_under_mkl_cbwr_avx(tmp_path) -> None:
    # The sparse kernel runs only where it reproduces MKL's dgemm (MKL_CBWR=AVX, one thread); CI's default
    # native MKL path takes the dense product, so this runs a process with the AVX path.
    import os
    import subprocess
    import sys

    env = {**os.environ, "MKL_CBWR": "AVX", "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", _AVX_SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    if "UNREPRODUCED" in r.stdout:
        pytest.skip(f"MKL's AVX path is not reproduced on this CPU: {r.stdout.strip()}")
    assert "SAME" in r.stdout


# --------------------------------------------------------------------------- world tables


@pytest.mark.parametrize("domain", ["simple", "complex_open", "simple_forest", "complex_open_forest"])
@pytest.mark.parametrize("frame", ["egocentric", "compass"])
def test_world_tables_equal_the_eager_tables(domain: str, frame: str) -> None:
    mazes = get_domain(domain).with_goal_frame(frame).tasks(range(3, 6))
    assert {m.goal_frame for m in mazes} == {frame}
    fast = World.from_mazes(mazes)
    slow = eager(lambda: World.from_mazes(mazes))
    assert torch.equal(fast.sense, slow.sense) and torch.equal(fast.step, slow.step)
    assert len(fast.state_sets) == len(slow.state_sets) == 3
    for a, b in zip(fast.state_sets, slow.state_sets):
        assert a.dtype == b.dtype and np.array_equal(a, b)


# --------------------------------------------------------------------------- maze rejection sampling


@PROPS
@given(seed=st.integers(0, 2**63 - 1), attempt=st.integers(0, 10**6))
def test_maze_complexity_equals_the_python_draw(seed: int, attempt: int) -> None:
    # generate_maze rejects draws by the compiled complexity: it must be _draw's, draw for draw.
    from torchbc.maze.domains import DOMAINS
    from torchbc.maze.generate import _draw
    from torchbc.rng import stable_key

    for dom in DOMAINS.values():
        for a in range(attempt, attempt + 12):
            *_, complexity = _draw(dom, seed, a)
            key = np.uint64(stable_key("torchbc-maze-v1", dom.name, seed, a))
            assert kernels.maze_complexity(key, dom.size, dom.n_walls, dom.forest) == complexity, (dom.name, seed, a)


def test_mazes_are_the_same_with_and_without_the_compiled_rejection() -> None:
    for name in ("complex", "simple_open", "complex_open_forest"):
        fast = get_domain(name).tasks(range(7))
        slow = eager(lambda: get_domain(name).tasks(range(7)))
        for a, b in zip(fast, slow):
            assert a.attempt == b.attempt and a.goal == b.goal and a.complexity == b.complexity
            assert np.array_equal(a.box, b.box) and a.tree_key == b.tree_key


# --------------------------------------------------------------------------- torch.tanh from compiled code


@pytest.mark.skipif(not kernels.vml_tanh(), reason="torch.tanh's function is not callable from compiled code here")
@PROPS
@given(bits=st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=300), scale=st.floats(1e-30, 50.0))
def test_compiled_tanh_is_torch_tanh_bit_for_bit(bits: list[int], scale: float) -> None:
    """kernels.tanh_into against torch.tanh: any float32 bit pattern, and spread finite values, any length."""
    raw = np.array(bits, dtype=np.uint32).view(np.float32)
    spread = (np.random.default_rng(len(bits)).standard_normal(len(bits)) * scale).astype(np.float32)
    for x in (raw, spread):
        got = np.empty_like(x)
        kernels.tanh_into(x, got, x.size)
        want = torch.tanh(torch.from_numpy(x)).numpy()
        assert np.array_equal(got.view(np.int32), want.view(np.int32)) or np.array_equal(got, want, equal_nan=True)


def test_compiled_tanh_is_checked_before_use(monkeypatch: pytest.MonkeyPatch) -> None:
    """vml_tanh() compares the call with torch.tanh: a function that differs in one value is not used."""
    from torchbc.core.kernels import tanh as ktanh

    monkeypatch.setattr(ktanh, "_state", {})
    monkeypatch.setattr(ktanh, "tanh_into", lambda src, dst, n: dst.__setitem__(slice(0, n), np.tanh(src[:n])))
    assert not ktanh.vml_tanh()  # numpy's tanh is not torch's on every value
    monkeypatch.setattr(ktanh, "_state", {})
    monkeypatch.setenv("TORCHBC_KERNELS", "0")
    assert not ktanh.vml_tanh()


@pytest.mark.parametrize("domain, dnn", [("complex", WILD), ("simple_open_forest", WILD), ("complex", DNNConfig())])
def test_stretches_of_steps_equal_single_steps(domain: str, dnn: DNNConfig, monkeypatch: pytest.MonkeyPatch) -> None:
    """Rollouts whose steps run several at a time in one kernel call (tanh inside it) equal those stepped one
    call and one torch.tanh at a time: every Episodes field, with finished agents compacted away midway."""
    world = world_of(domain)
    g = torch.Generator().manual_seed(7)
    genomes = init_genomes(dnn, torch.rand(300, dnn.n_targets * dnn.n_sources, generator=g))
    for _ in range(8):
        c = int(genomes.n_connections().max()) + 2
        genomes = mutate(dnn, genomes, torch.rand(300, N_SCALAR_DRAWS, generator=g), torch.rand(300, 2, c, generator=g))
    task = torch.randint(0, world.n_tasks, (300,), generator=g)

    def run(multi: bool):
        with monkeypatch.context() as m:
            m.setattr(kernels, "vml_tanh", lambda: multi)
            policy = DNNPolicy(dnn, genomes, world, task)
            assert policy.fused
            return rollout(world, task, policy, 200, compact_below=0.9)

    a, b = run(True), run(False)
    assert int(genomes.hidden.sum()) > 0
    for f in ("states", "actions", "length", "final_xy", "final_heading", "success", "success_step"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f


# --------------------------------------------------------------------------- sums over nonzeros, cache stamps


@PROPS
@given(
    d=st.sampled_from([1, 3, 4, 15, 16, 63, 64, 65, 255, 256, 257, 327, 1024, 1443, 4149, 9001]),
    density=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31),
)
def test_sparse_squared_norms_are_torch_sums(d: int, density: float, seed: int) -> None:
    """kernels.sq_norms sums only the nonzero squares, in torch.sum's order (every level flush at its
    place): bit for bit `x.to(float64).square().sum(-1)`, and its float64 copy is exact."""
    rng = np.random.default_rng(seed)
    x = (rng.standard_normal((7, d)) * np.exp(3 * rng.standard_normal((7, d)))).astype(np.float32)
    x[rng.random(x.shape) >= density] = 0.0
    x[0, : d // 2] = -0.0  # signed zeros square to +0 and are skipped
    wide, norms = np.empty(x.shape, np.float64), np.empty(7, np.float64)
    kernels.sq_norms(x, wide, norms, kernels.sum64_width())
    want = torch.from_numpy(x).to(torch.float64)
    assert np.array_equal(wide, want.numpy())
    assert np.array_equal(norms, want.square().sum(-1).numpy())


def test_cached_kernels_are_stamped_with_the_whole_package(tmp_path) -> None:
    """A kernel's machine code holds the kernels it calls from other modules, so its cache must go stale
    when any module of the package changes, not only its own file (numba's stamp)."""
    from torchbc.core.kernels import base

    if not base._CACHE:
        pytest.skip("numba's caching is not laid out as known: kernels are not cached")
    locator = getattr(getattr(getattr(kernels.knn, "_cache", None), "_impl", None), "locator", None)
    if locator is None:
        pytest.skip("numba's dispatcher does not expose its cache locator here")
    assert type(locator).__name__.startswith("TorchbcKernels")  # a kernel defined in another module than base
    assert locator.get_source_stamp() == base.package_stamp()
    for name in os.listdir(base._DIR):
        if name.endswith(".py"):
            (tmp_path / name).write_bytes(open(os.path.join(base._DIR, name), "rb").read())
    stamp = base.package_stamp(str(tmp_path))
    assert stamp == base.package_stamp()
    with open(tmp_path / "evolve.py", "ab") as f:
        f.write(b"\n# an edit\n")
    assert base.package_stamp(str(tmp_path)) != stamp


def test_reused_float64_scratch_never_leaks_between_calls() -> None:
    """The dense path's float64 copies live in reused scratch: results of earlier calls stay as they were,
    and equal the eager product's, whatever shapes come between (growing, shrinking, self and other)."""
    g = torch.Generator().manual_seed(3)

    def feats(r: int, n: int, d: int) -> torch.Tensor:
        x = torch.rand(r, n, d, generator=g)
        return torch.where(torch.rand(r, n, d, generator=g) < 0.2, x, torch.zeros(()))

    pairs = [(feats(2, 30, 300), feats(2, 9, 300)), (feats(3, 70, 500), None), (feats(1, 5, 40), feats(1, 6, 40))]
    got = [pairwise_euclidean(a, a if b is None else b) for a, b in pairs]
    for (a, b), d in zip(pairs, got):
        b = a if b is None else b
        ah, bh = a.double(), b.double()
        c = ah.square().sum(-1)[:, :, None] + bh.square().sum(-1)[:, None, :]
        want = torch.baddbmm(c, ah, bh.transpose(1, 2), alpha=-2.0).clamp_min_(0.0).sqrt_().float()
        assert torch.equal(d, want)


def test_a_population_kept_between_distance_calls_is_reread_after_any_change() -> None:
    """The dense path keeps a population's float64 copy for its next call (novelty: itself, then the
    archive); an in-place change, another tensor in between or a new tensor at the same place is seen."""
    g = torch.Generator().manual_seed(4)

    def feats(r: int, n: int, d: int) -> torch.Tensor:
        x = torch.rand(r, n, d, generator=g)
        return torch.where(torch.rand(r, n, d, generator=g) < 0.3, x, torch.zeros(()))

    def eager(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ah, bh = a.double(), b.double()
        c = ah.square().sum(-1)[:, :, None] + bh.square().sum(-1)[:, None, :]
        return torch.baddbmm(c, ah, bh.transpose(1, 2), alpha=-2.0).clamp_min_(0.0).sqrt_().float()

    pop, arc, other = feats(2, 40, 300), feats(2, 25, 300), feats(2, 40, 300)
    assert torch.equal(pairwise_euclidean(pop, pop), eager(pop, pop))
    assert torch.equal(pairwise_euclidean(pop, arc), eager(pop, arc))
    pop[1, 3] = torch.rand(300, generator=g)  # in place: a new version
    assert torch.equal(pairwise_euclidean(pop, arc), eager(pop, arc))
    assert torch.equal(pairwise_euclidean(other, arc), eager(other, arc))
    assert torch.equal(pairwise_euclidean(pop, arc), eager(pop, arc))
    del pop
    fresh = feats(2, 40, 300)  # may reuse the freed tensor's memory and id
    assert torch.equal(pairwise_euclidean(fresh, arc), eager(fresh, arc))
