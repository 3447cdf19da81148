"""The compiled kernels (torchbc.kernels) against the eager forms a CUDA device runs, bit for bit
where the computation is elementwise or integer (SPIRIT features, mutation, table rollouts, world
tables, maze rejection sampling), and the numba cache stamp. The DNN episodes are checked against a
NumPy reference of their order in test_policy.py, tanh in test_tanh.py, distances in test_distance.py.
"""

from __future__ import annotations

import os
from functools import cache

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchbc import kernels
from torchbc.core.bcs import SpiritBC
from torchbc.core.controllers import N_SCALAR_DRAWS, DNNConfig, init_genomes, mutate
from torchbc.core.rollout import rollout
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


def test_kernels_load() -> None:
    assert kernels.enabled() and kernels.why_disabled() == ""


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


def test_spirit_kernel_rejects_states_past_the_state_count() -> None:
    world = world_of("complex")
    bc = SpiritBC()
    ctx = bc.context(world, torch.tensor([0, 1]))
    for bad in (world.n_states + int(world.state_sets[1][0]), 10**6):
        ep = traces("complex", 1, 3, 20, [0, 1])
        ep.states[4, 0] = bad
        with pytest.raises(UsageError, match="cannot produce"):
            bc.features(ep, ctx, 2)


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


# --------------------------------------------------------------------------- cache stamps


def test_cached_kernels_are_stamped_with_the_whole_package(tmp_path) -> None:
    """A kernel's machine code holds the kernels it calls from other modules, so its cache must go stale
    when any module of the package changes, not only its own file (numba's stamp)."""
    from torchbc.kernels import base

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
