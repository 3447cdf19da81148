"""The fast batched DNN step (torchbc.core.policy.DNNPolicy) against the original dense step.

`OriginalDNNPolicy` below is a verbatim copy of the first `DNNPolicy` (before the
throughput work). Search results must stay bit-identical, so the new policy must
return exactly the same action for every agent at every step: every test runs
both on the same genomes and world and compares every call's actions, over full
rollouts (with the compacted-batch path of `rollout`) and over arbitrary
`agents` subsets, on evolved genomes with hidden neurons and recurrent links.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference_controllers import reference_action  # noqa: E402

from torchbc.core import kernels  # noqa: E402
from torchbc.core import policy as policy_mod  # noqa: E402
from torchbc.core import run as run_module  # noqa: E402
from torchbc.core.controllers import N_SCALAR_DRAWS, DNNConfig, Genomes, init_genomes, mutate  # noqa: E402
from torchbc.core.policy import DenseDNNPolicy, DNNPolicy  # noqa: E402
from torchbc.core.rollout import rollout  # noqa: E402
from torchbc.core.run import run_search  # noqa: E402
from torchbc.core.search import SearchConfig  # noqa: E402
from torchbc.core.sim import World  # noqa: E402
from torchbc.maze import FREE, get_domain  # noqa: E402


class OriginalDNNPolicy:
    """Verbatim copy of the original `DNNPolicy` (torchbc/core/policy.py before the fast step): the oracle."""

    def __init__(self, cfg: DNNConfig, genomes: Genomes, world: World, task: torch.Tensor) -> None:
        dev = genomes.weight.device
        b = len(genomes)
        live = genomes.hidden.any(0).nonzero()
        hmax = int(live.max()) + 1 if live.numel() else 0
        h, ni = cfg.max_hidden, cfg.n_sensors + 1
        w = genomes.weight
        rows = torch.cat([w[:, :hmax], w[:, h:]], 1)  # [B, hmax + n_actions, n_sources]
        utask, inverse = torch.unique(task, return_inverse=True)
        states, lut = world.task_states(utask)  # [U, S] (-1 padded), [U, n_states]
        s_max = states.shape[1]
        shifts = torch.arange(cfg.n_sensors, device=dev)
        bits = ((states.to(torch.int64)[:, :, None] >> shifts) & 1).to(torch.float32)
        bits = torch.cat([bits, torch.ones_like(bits[:, :, :1])], 2)  # [U, S, ni]
        w_in = rows[:, :, :ni]
        table = torch.empty(b, s_max, rows.shape[1], device=dev)
        for lo in range(0, b, 1024):  # bound the memory of the expanded inputs
            hi = min(b, lo + 1024)
            table[lo:hi] = torch.bmm(bits[inverse[lo:hi]], w_in[lo:hi].transpose(1, 2))
        self.hmax = hmax
        self.s_max = s_max
        self.n_states = world.n_states
        self.lut = lut.reshape(-1)
        self.lut_offset = (inverse * world.n_states).to(torch.int64)
        if hmax == 0:
            self.actions = table.argmax(2).reshape(-1)
        else:
            self.table = table.reshape(b * s_max, -1)
            self.w_rec = rows[:, :, ni : ni + hmax].contiguous()
            self.state = torch.zeros(b, hmax, device=dev)

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        local = self.lut[self.lut_offset[agents] + states.clamp(min=0).to(torch.int64)]
        row = agents * self.s_max + local
        if self.hmax == 0:
            return self.actions[row]
        full = agents.shape[0] == self.state.shape[0]
        prev = self.state if full else self.state[agents]
        w = self.w_rec if full else self.w_rec[agents]
        pre = self.table[row] + (w * prev[:, None, :]).sum(2)
        act = torch.tanh(pre[:, : self.hmax])
        # Flush tiny activations (|a| < 1e-20) to zero: a decaying recurrent loop would
        # otherwise make subnormal floats, which are ~100x slower on common CPUs.
        act = torch.where(act.abs() < 1e-20, 0.0, act)
        if full:
            self.state = act
        else:
            self.state[agents] = act
        return pre[:, self.hmax :].argmax(1)


# Mutation rates well above design §4.5's so that a few rounds give rich topologies
# (hidden neurons, recurrent links, targets with three or more recurrent inputs).
WILD = dict(p_add_conn=0.6, p_del_conn=0.2, p_add_node=0.35, p_del_node=0.1, p_weight=0.5, weight_step=2.0)

PROPS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(autouse=True, params=["kernel", "eager"])
def step_mode(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Every test runs with the compiled step (torchbc.core.kernels) and with the eager one."""
    if request.param == "kernel" and not kernels.enabled():
        pytest.skip(f"kernels unavailable: {kernels.why_disabled()}")
    monkeypatch.setattr(kernels, "enabled", (lambda: True) if request.param == "kernel" else (lambda: False))
    return request.param


# --------------------------------------------------------------------------- helpers


def evolve(cfg: DNNConfig, g: int, rounds: int, seed: int) -> Genomes:
    """g independent lineages of `rounds` mutations each, from random perceptrons."""
    gen = torch.Generator().manual_seed(seed)
    genomes = init_genomes(cfg, torch.rand(g, cfg.n_targets * cfg.n_sources, generator=gen))
    for _ in range(rounds):
        c = int(genomes.n_connections().max()) + 2
        u = torch.rand(g, N_SCALAR_DRAWS, generator=gen)
        genomes = mutate(cfg, genomes, u, torch.rand(g, 2, c, generator=gen))
    return genomes


def population(cfg: DNNConfig, seed: int, g: int = 96, rounds: int = 40) -> Genomes:
    """A batch mixing lineages evolved for 0..rounds rounds, and plain perceptrons."""
    parts = [evolve(cfg, g // 4, r, seed + r) for r in (rounds // 8, rounds // 3, rounds)]
    parts.append(evolve(cfg, g - 3 * (g // 4), 0, seed + 1))
    genomes = Genomes.cat(parts)
    perm = torch.randperm(len(genomes), generator=torch.Generator().manual_seed(seed))
    return genomes[perm]


@cache
def world_for(domain: str, n: int) -> World:
    return World.from_mazes(get_domain(domain).tasks(range(n)))


@cache
def near_goal_world(domain: str, n: int) -> World:
    """The domain's first n mazes with the goal moved to a free cell 1 to 4 moves from the start,
    so that many agents finish early and at different steps: `rollout` then compacts its batch."""
    mazes = []
    for i, m in enumerate(get_domain(domain).tasks(range(n))):
        x0, y0 = m.start
        near = sorted(
            (abs(dx) + abs(dy), dx, dy)
            for dx in range(-4, 5)
            for dy in range(-4, 5)
            if 1 <= abs(dx) + abs(dy) <= 4
            and 0 <= x0 + dx < m.size
            and 0 <= y0 + dy < m.size
            and m.cell(x0 + dx, y0 + dy) == FREE
        )
        _, dx, dy = near[i % min(len(near), 3)]
        mazes.append(replace(m, goal=(x0 + dx, y0 + dy)))
    return World.from_mazes(mazes)


class Recorder:
    """Wraps a policy and keeps every call's (states, agents, actions)."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.calls: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        actions = self.policy(states, agents)
        self.calls.append((states.clone(), agents.clone(), actions.clone()))
        return actions


def assert_same_rollouts(
    cfg: DNNConfig, genomes: Genomes, world: World, task: torch.Tensor, compact_below: float = 0.5
) -> tuple[Recorder, Recorder]:
    """Roll out the original and the new policy; every call's actions and every episode must agree."""
    old, new = Recorder(OriginalDNNPolicy(cfg, genomes, world, task)), Recorder(DNNPolicy(cfg, genomes, world, task))
    ep_old = rollout(world, task, old, 200, compact_below=compact_below)
    ep_new = rollout(world, task, new, 200, compact_below=compact_below)
    assert len(old.calls) == len(new.calls)
    for t, ((s0, a0, x0), (s1, a1, x1)) in enumerate(zip(old.calls, new.calls)):
        assert torch.equal(s0, s1) and torch.equal(a0, a1), f"step {t}: the rollouts diverged before"
        assert x1.dtype == x0.dtype and x1.shape == x0.shape
        if not torch.equal(x0, x1):
            bad = (x0 != x1).nonzero().squeeze(1)
            raise AssertionError(f"step {t}: actions differ for agents {a0[bad][:10].tolist()}")
    for f in ("states", "actions", "length", "final_xy", "final_heading", "success", "success_step"):
        assert torch.equal(getattr(ep_old, f), getattr(ep_new, f)), f
    fast = new.policy
    if fast._dense is None and kernels.enabled():
        assert fast._kernel and fast._view.kernel is not None, "the compiled step was not used"
    # The bare policy: with the kernels, rollout lets it do whole steps (DNNPolicy.world_step), and
    # skips the agents whose episodes cycle (kernels.fill_cycles writes the rest: counted here).
    bare = DNNPolicy(cfg, genomes, world, task)
    assert bare.fused == (bare._dense is None and kernels.enabled())
    fill = kernels.fill_cycles
    with pytest.MonkeyPatch.context() as m:
        m.setattr(kernels, "fill_cycles", lambda *a: (CYCLES.append(len(a[2])), fill(*a)))
        ep_bare = rollout(world, task, bare, 200, compact_below=compact_below)
        if bare._dense is None:  # the table rows summed by the steps that first read them, and those never read
            lazy_tasks = bare._lazy[1][:, 4] > 0
            ready = bare._lazy[0]
            LAZY.append((int(lazy_tasks.sum()), int((ready == 0).sum()), int(ready.size)))
        m.setattr(kernels, "vml_tanh", lambda: False)  # and one step per kernel call, torch.tanh between
        ep_single = rollout(world, task, DNNPolicy(cfg, genomes, world, task), 200, compact_below=compact_below)
        m.setattr(DNNPolicy, "skip_cycles", False)  # every step computed
        ep_all = rollout(world, task, DNNPolicy(cfg, genomes, world, task), 200, compact_below=compact_below)
    for f in ("states", "actions", "length", "final_xy", "final_heading", "success", "success_step"):
        assert torch.equal(getattr(ep_old, f), getattr(ep_bare, f)), f
        assert torch.equal(getattr(ep_old, f), getattr(ep_single, f)), f
        assert torch.equal(getattr(ep_old, f), getattr(ep_all, f)), f
    return old, new


CYCLES: list[int] = []  # agents found in a cycle by each fused rollout of assert_same_rollouts
LAZY: list[tuple[int, int, int]] = []  # its tasks with rows filled when first read, lut entries never read, all


def coverage(policy: DNNPolicy) -> dict[str, int]:
    """What kinds of work a fast policy holds (white box, to check the tests reach every path)."""
    assert policy._dense is None, "the fast path was not used"
    n_rec = policy._rec_agents.numel()
    return dict(
        table_agents=policy.n_agents - n_rec,
        recurrent_agents=n_rec,
        hidden_rows=policy._nh_all,
        dense_rows=policy._rows3.numel() if n_rec else 0,
    )


# --------------------------------------------------------------------------- full rollouts


@pytest.mark.parametrize(
    "domain, max_hidden, rounds",
    [("simple", 6, 40), ("complex", 16, 60), ("complex_open", 10, 60), ("complex_open_forest", 16, 80)],
)
def test_same_actions_over_full_rollouts(domain: str, max_hidden: int, rounds: int) -> None:
    cfg = DNNConfig(n_sensors=get_domain(domain).n_sensors, max_hidden=max_hidden, **WILD)
    genomes = population(cfg, seed=len(domain) * 101 + max_hidden, rounds=rounds)
    n_tasks = 5
    world = world_for(domain, n_tasks)
    task = torch.arange(len(genomes)) % n_tasks
    cov = coverage(DNNPolicy(cfg, genomes, world, task))
    assert cov["table_agents"] >= 10 and cov["recurrent_agents"] >= 20
    assert cov["dense_rows"] >= 5, cov  # targets with >= 3 recurrent inputs: the exact dense sum
    CYCLES.clear()
    LAZY.clear()
    old, _ = assert_same_rollouts(cfg, genomes, world, task)
    assert sum(a.numel() for _, a, _ in old.calls) > len(genomes) * 50
    if kernels.enabled():
        assert CYCLES and min(CYCLES) >= len(genomes) // 10, f"too few episodes cycled to test it: {CYCLES}"
    if kernels.enabled() and kernels.in_order_tables() and domain == "complex_open_forest":
        # every task's table is filled row by row as the steps first read them (kernels.rollout._lazy_row)
        assert LAZY and LAZY[0][0] == n_tasks and 0 < LAZY[0][1] < LAZY[0][2], LAZY


@pytest.mark.parametrize("domain", ["simple", "complex_open", "simple_open_forest"])
def test_same_actions_on_the_compacted_batch(domain: str) -> None:
    """Goals next to the start: agents finish early; with compact_below=1 the batch shrinks at every check."""
    cfg = DNNConfig(n_sensors=get_domain(domain).n_sensors, max_hidden=8, **WILD)
    genomes = population(cfg, seed=7, g=128, rounds=30)
    world = near_goal_world(domain, 3)
    task = torch.arange(len(genomes)) % 3
    old, _ = assert_same_rollouts(cfg, genomes, world, task, compact_below=1.0)
    sizes = sorted({a.numel() for _, a, _ in old.calls})
    assert len(sizes) >= 2 and sizes[0] < len(genomes), f"the batch was never compacted: {sizes}"


def test_same_actions_for_search_batches() -> None:
    """Run-major batches as `run_search` builds them: tasks repeated per population."""
    cfg = DNNConfig(n_sensors=10, max_hidden=16, **WILD)
    genomes = population(cfg, seed=3, g=240, rounds=50)
    world = world_for("complex", 6)
    task = torch.arange(6).repeat_interleave(40)
    assert_same_rollouts(cfg, genomes, world, task)


def test_same_actions_with_one_thread() -> None:
    cfg = DNNConfig(n_sensors=16, max_hidden=12, **WILD)
    genomes = population(cfg, seed=19, rounds=60)
    world = world_for("complex_open_forest", 4)
    task = torch.arange(len(genomes)) % 4
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert_same_rollouts(cfg, genomes, world, task)
    finally:
        torch.set_num_threads(threads)


@PROPS
@given(
    seed=st.integers(0, 2**31),
    domain=st.sampled_from(["simple", "complex", "simple_open", "simple_forest", "complex_open_forest"]),
    max_hidden=st.integers(1, 16),
    rounds=st.integers(0, 60),
    n_tasks=st.integers(1, 4),
    near_goal=st.booleans(),
    compact_below=st.sampled_from([0.0, 0.5, 0.9, 1.0]),
)
def test_same_actions_property(
    seed: int, domain: str, max_hidden: int, rounds: int, n_tasks: int, near_goal: bool, compact_below: float
) -> None:
    cfg = DNNConfig(n_sensors=get_domain(domain).n_sensors, max_hidden=max_hidden, **WILD)
    genomes = population(cfg, seed=seed % 100_000, g=48, rounds=rounds)
    world = (near_goal_world if near_goal else world_for)(domain, 4)
    gen = torch.Generator().manual_seed(seed)
    task = torch.randint(0, n_tasks, (len(genomes),), generator=gen)
    assert_same_rollouts(cfg, genomes, world, task, compact_below=compact_below)


@pytest.mark.parametrize("domain", ["complex", "complex_open_forest"])
def test_search_results_are_identical(domain: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """End to end: whole searches (run_search) give the same results with either policy."""
    config = SearchConfig(pop_size=40, n_parents=10, children_per_parent=4, max_evals=320)
    dnn = DNNConfig(**WILD)  # rich topologies early: hidden neurons, recurrent links
    results = {}
    for name, cls in (("old", OriginalDNNPolicy), ("new", DNNPolicy)):
        monkeypatch.setattr(run_module, "DNNPolicy", cls)
        results[name] = run_search(domain, range(3), method="novelty", bc="spirit", config=config, dnn=dnn)
    for old, new in zip(results["old"], results["new"]):
        for f in ("task_seed", "solved", "evaluations", "best_fitness"):
            assert getattr(old, f) == getattr(new, f), f
        assert np.array_equal(old.n_connections, new.n_connections)
        assert np.array_equal(old.n_hidden, new.n_hidden)
        assert old.n_hidden.max() > 0
        for a, b in ((old.first, new.first), (old.success, new.success)):
            assert (a is None) == (b is None)
            if a is not None:
                assert np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions)
                assert a.final == b.final and a.success == b.success


# --------------------------------------------------------------------------- arbitrary agent subsets


def test_same_actions_for_arbitrary_agent_subsets() -> None:
    """Subsets in any order, shrinking and growing again: the hidden state of every agent persists."""
    cfg = DNNConfig(n_sensors=10, max_hidden=10, **WILD)
    genomes = population(cfg, seed=23, g=100, rounds=50)
    b = len(genomes)
    world = world_for("complex", 4)
    task = torch.arange(b) % 4
    old, new = OriginalDNNPolicy(cfg, genomes, world, task), DNNPolicy(cfg, genomes, world, task)
    gen = torch.Generator().manual_seed(0)
    sets = [torch.from_numpy(s).to(torch.int64) for s in world.state_sets]
    pools = torch.stack([s[torch.arange(64) % len(s)] for s in sets])  # [tasks, 64] states of each task
    everyone = torch.arange(b)
    agents = everyone
    for step in range(150):
        if step % 7 == 3:  # a new subset: random size and order; sometimes everyone again
            k = int(torch.randint(1, b, (1,), generator=gen))
            agents = everyone if step % 5 == 0 else torch.randperm(b, generator=gen)[:k]
        if step % 11 == 0:  # the same agents, as a new tensor
            agents = agents.clone()
        states = pools[task[agents], torch.randint(0, 64, (agents.numel(),), generator=gen)]
        states = torch.where(torch.rand(agents.numel(), generator=gen) < 0.05, -1, states).to(torch.int32)
        a0, a1 = old(states, agents), new(states, agents)
        assert torch.equal(a0, a1), f"step {step}"


# --------------------------------------------------------------------------- special batches


def test_perceptrons_only_are_table_lookups() -> None:
    cfg = DNNConfig(n_sensors=16, max_hidden=4)
    genomes = evolve(cfg, 64, 0, seed=2)
    world = world_for("complex_open_forest", 3)
    task = torch.arange(64) % 3
    policy = DNNPolicy(cfg, genomes, world, task)
    assert coverage(policy)["recurrent_agents"] == 0
    assert_same_rollouts(cfg, genomes, world, task)


def test_hidden_neurons_that_reach_no_output_are_dropped() -> None:
    cfg = DNNConfig(n_sensors=10, max_hidden=4)
    genomes = evolve(cfg, 8, 0, seed=4)
    w, m, hid = genomes.weight.clone(), genomes.mask.clone(), genomes.hidden.clone()
    ni = cfg.n_sensors + 1
    # Agent 0: a hidden neuron (slot 2) fed by a sensor and itself, feeding no output.
    hid[0, 2] = True
    for tgt, src, val in ((2, 0, 1.5), (2, ni + 2, 0.7)):
        m[0, tgt, src], w[0, tgt, src] = True, val
    # Agent 1: slot 1 feeds slot 0, which feeds output 1: both reach.
    hid[1, :2] = True
    for tgt, src, val in ((1, 3, -2.0), (0, ni + 1, 1.2), (cfg.max_hidden + 1, ni + 0, 3.0)):
        m[1, tgt, src], w[1, tgt, src] = True, val
    genomes = Genomes(w, m, hid)
    world = world_for("complex", 2)
    task = torch.arange(8) % 2
    policy = DNNPolicy(cfg, genomes, world, task)
    assert policy._rec_agents.tolist() == [1] and policy._nh_all == 2
    assert_same_rollouts(cfg, genomes, world, task)


def test_huge_weights_fall_back_to_the_dense_step() -> None:
    """Pre-activations that may overflow (and make NaN) take the original arithmetic."""
    cfg = DNNConfig(n_sensors=10, max_hidden=6, weight_limit=1e38, **WILD)
    genomes = population(cfg, seed=5, g=40, rounds=20)
    genomes = Genomes(genomes.weight * 3e37, genomes.mask, genomes.hidden)
    world = world_for("simple", 2)
    task = torch.arange(40) % 2
    assert isinstance(DNNPolicy(cfg, genomes, world, task)._dense, DenseDNNPolicy)
    assert_same_rollouts(cfg, genomes, world, task)


def test_still_matches_the_neuron_by_neuron_oracle() -> None:
    cfg = DNNConfig(n_sensors=10, max_hidden=6, **WILD)
    genomes = population(cfg, seed=31, g=40, rounds=40)
    world = world_for("complex", 4)
    task = torch.arange(40) % 4
    ep = rollout(world, task, DNNPolicy(cfg, genomes, world, task), 200)
    for b in range(len(genomes)):
        n = int(ep.length[b])
        want = reference_action(cfg, genomes[torch.tensor([b])], ep.states[b, :n].tolist())
        assert ep.actions[b, :n].tolist() == want, f"genome {b}"


# --------------------------------------------------------------------------- building blocks


def test_hardshrink_is_the_original_flush() -> None:
    tiny = torch.tensor(1e-20, dtype=torch.float32)
    below = torch.nextafter(tiny, torch.tensor(0.0))
    above = torch.nextafter(tiny, torch.tensor(1.0))
    x = torch.tensor([0.0, -0.0, 1e-45, 1e-38, 1e-30, 0.3, -0.7, 1.0, float("nan"), float("inf")])
    x = torch.cat([x, torch.stack([tiny, -tiny, below, -below, above, -above]), torch.randn(10_000) * 1e-20])
    want = torch.where(x.abs() < 1e-20, 0.0, x)
    got = torch.nn.functional.hardshrink(x, policy_mod._SHRINK)
    assert torch.equal(want.view(torch.int32), got.view(torch.int32))


def test_first_argmax_is_argmax_first_on_ties() -> None:
    gen = torch.Generator().manual_seed(1)
    for na in (2, 3, 5):
        x = torch.randint(-2, 3, (na, 4000), generator=gen).to(torch.float32)  # many ties
        x[:, :10] = -0.0
        x[0, :5] = 0.0
        assert torch.equal(policy_mod._first_argmax(x), x.argmax(0))
        into = torch.empty(4000, dtype=torch.int8)
        policy_mod._first_argmax(x, into=into)
        assert torch.equal(into.to(torch.int64), x.argmax(0))


@pytest.mark.parametrize("domain", ["complex", "complex_open_forest"])
def test_input_tables_equal_the_original_tables(domain: str) -> None:
    """White box: every tabulated input part equals the original's bmm table, bit for bit (both step modes)."""
    cfg = DNNConfig(n_sensors=get_domain(domain).n_sensors, max_hidden=12, **WILD)
    genomes = population(cfg, seed=41, g=120, rounds=50)
    world = world_for(domain, 5)
    task = torch.tensor([0, 3, 1, 4, 2, 3])[torch.arange(len(genomes)) % 6]  # unsorted, one task unused
    old, new = OriginalDNNPolicy(cfg, genomes, world, task), DNNPolicy(cfg, genomes, world, task)
    new.fill_tables()  # the rows a step would fill when it first reads them (kernels.rollout._lazy_row)
    b, hmax, na = len(genomes), new.hmax, cfg.n_actions
    table = old.table.view(b, old.s_max, hmax + na)
    utask, inverse = torch.unique(task, return_inverse=True)
    counts = [len(world.state_sets[int(u)]) for u in utask]
    # Rows: hidden neurons (agent, slot), then output k of agent a.
    agent = torch.cat([new._neuron_agent, torch.arange(b).repeat(na)])
    target = torch.cat([new._neuron_slot, hmax + torch.arange(na).repeat_interleave(b)])
    assert len(agent) == len(new._tbase)
    checked = 0
    for r in range(len(agent)):
        a, t = int(agent[r]), int(target[r])
        s_u = counts[int(inverse[a])]
        got = new._tab[int(new._tbase[r]) + torch.arange(s_u) * int(new._cols[a])]
        want = table[a, :s_u, t]
        assert torch.equal(got.view(torch.int32), want.contiguous().view(torch.int32)), (a, t)
        checked += s_u
    assert checked > b * na * 50


# --------------------------------------------------------------------------- cycles and views


@pytest.mark.skipif(not kernels.enabled(), reason="the compiled kernels are off here")
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), period=st.integers(1, 12), start=st.integers(0, 60), steps=st.integers(1, 90))
def test_fill_cycles_repeats_the_period(seed: int, period: int, start: int, steps: int) -> None:
    """kernels.fill_cycles against stepping on: an agent found at step t in the state it had `period`
    steps before repeats those steps to the end, and ends where their actions lead (a step table in
    which the cycle's actions lead back to its first pose; row 0 is left alone)."""
    rng = np.random.default_rng(seed)
    n_steps, n_poses, t = start + period + steps, 50, start + period  # the cycle: steps start .. t - 1
    states = rng.integers(0, 1000, (2, n_steps)).astype(np.int32)
    actions = rng.integers(0, 3, (2, n_steps)).astype(np.int8)
    nxt = rng.integers(0, n_poses, 3 * n_poses).astype(np.int32)
    ring = rng.permutation(n_poses)[:period]  # the cycle's poses, distinct
    for q in range(period):
        nxt[3 * ring[q] + actions[1, start + q]] = ring[(q + 1) % period]
    want_s, want_a = states.copy(), actions.copy()
    for u in range(t, n_steps):
        want_s[1, u], want_a[1, u] = want_s[1, u - period], want_a[1, u - period]
    g = int(ring[0])
    for u in range(start, n_steps):
        g = int(nxt[3 * g + int(want_a[1, u])])
    final = np.full(2, -7, np.int32)
    rows, t_at, lam, pose = np.array([1]), np.array([t]), np.array([period]), ring[:1].astype(np.int32)
    kernels.fill_cycles(states, actions, rows, t_at, lam, pose, nxt, final)
    assert (states == want_s).all() and (actions == want_a).all()
    assert final.tolist() == [-7, g]


@pytest.mark.skipif(not kernels.enabled(), reason="the compiled kernels are off here")
@pytest.mark.parametrize("domain", ["complex", "complex_open_forest"])
def test_compiled_views_equal_the_eager_ones(domain: str) -> None:
    """DNNPolicy's views from one compiled pass (kernels.dnn_view) are the eager ones, array for array,
    for the whole batch and for subsets down to a single agent (with nonzero hidden activations)."""
    cfg = DNNConfig(n_sensors=get_domain(domain).n_sensors, max_hidden=12, **WILD)
    genomes = population(cfg, seed=29, g=160, rounds=60)
    world = world_for(domain, 4)
    task = torch.arange(len(genomes)) % 4
    policy = DNNPolicy(cfg, genomes, world, task)
    assert coverage(policy)["dense_rows"] > 0
    g = torch.Generator().manual_seed(5)
    policy._h_all.copy_(torch.randn(policy._h_all.shape, generator=g))
    fields = ("off", "row_pos", "tbase", "row_cols", "nh", "nrr", "radd", "src", "w2", "n3", "rows3", "src3")
    for size in (len(genomes), 97, 10, 1):
        agents = torch.randperm(len(genomes), generator=g)[:size].sort().values
        fast, eager = policy._make_view_kernel(agents), policy._make_view_eager(agents)
        for f in (*fields, "w3", "hid", "h"):
            x, y = getattr(fast, f), getattr(eager, f)
            if isinstance(x, torch.Tensor) and y is None:  # eager leaves them unset without recurrent rows
                assert x.numel() == 0, f
            elif isinstance(x, torch.Tensor):
                assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), (f, size)
            else:
                assert x == y, (f, size)
