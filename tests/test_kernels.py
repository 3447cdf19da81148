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
        ("simple", DNNConfig(init_weight=1.0)),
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
)
def test_mutation_equals_the_eager_mutation(
    seed: int, rounds: int, order: str, max_hidden: int, n_sensors: int, wild: bool
) -> None:
    """Generations of mutation from random uniforms (also 0 and near-1 draws): identical genomes."""
    extra = dict(p_add_conn=0.7, p_del_conn=0.3, p_add_node=0.7, p_del_node=0.3, p_weight=0.7) if wild else {}
    cfg = DNNConfig(n_sensors=n_sensors, max_hidden=max_hidden, mutation_order=order, **extra)
    g = torch.Generator().manual_seed(seed)
    pop = 24
    genomes = init_genomes(cfg, torch.rand(pop, cfg.n_targets * cfg.n_sources, generator=g))
    for _ in range(rounds):
        u = torch.rand(pop, N_SCALAR_DRAWS, generator=g)
        u[torch.rand(pop, N_SCALAR_DRAWS, generator=g) < 0.05] = 0.0
        u[torch.rand(pop, N_SCALAR_DRAWS, generator=g) < 0.05] = float(np.float32(1) - np.finfo(np.float32).epsneg)
        c = int(genomes.n_connections().max()) + 2 + int(torch.randint(0, 3, (1,), generator=g))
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


# --------------------------------------------------------------------------- cache stamps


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
