"""The DNN rollout kernel (torchbc.core.policy.DNNPolicy on the CPU) against references.

`reference_episode` below is a plain NumPy float32 reading of the kernel's documented order
(kernels/dnn.py): each pre-activation summed source by source from +0.0, tanh by
`tanh32_reference`, the flush, the first argmax, with every live hidden neuron computed (no
pruning, no cycle skipping). Every episode must equal it bit for bit, with and without cycle
skipping, on evolved genomes with hidden neurons and recurrent links. The torch step (the path of
devices without the kernels) is checked against the kernel statistically, and the float64 Python
oracle of tests/reference_controllers.py for the semantics.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference_controllers import reference_action

from torchbc.core.controllers import N_SCALAR_DRAWS, DNNConfig, Genomes, init_genomes, mutate
from torchbc.core.policy import DNNPolicy
from torchbc.core.rollout import rollout
from torchbc.core.sim import World
from torchbc.kernels.tanh import tanh32_reference
from torchbc.maze import FREE, get_domain

# Mutation rates well above design §4.5's so that a few rounds give rich topologies
# (hidden neurons, recurrent links, targets with three or more recurrent inputs).
WILD = dict(p_add_conn=0.6, p_del_conn=0.2, p_add_node=0.35, p_del_node=0.1, p_weight=0.5, weight_step=2.0)

PROPS = settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])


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
    so that many agents finish early and at different steps."""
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


def reference_episode(cfg: DNNConfig, genomes: Genomes, b: int, world: World, task: int, max_steps: int):
    """(states, actions, final global pose, length) of agent b's episode, in NumPy float32 scalars."""
    w = genomes.weight[b].numpy()
    live = genomes.hidden[b].numpy()
    hmax, ni = cfg.max_hidden, cfg.n_sensors + 1
    sense, nxt = world.sense.numpy(), world.step.numpy()
    g = int(task * world.poses_per_task + int(world.start_pose[task]))
    h = np.zeros(hmax, np.float32)
    states = np.full(max_steps, -1, np.int32)
    actions = np.full(max_steps, 3, np.int8)
    t = 0
    while t < max_steps and sense[g] >= 0:
        s = int(sense[g])
        x = [np.float32((s >> i) & 1) for i in range(cfg.n_sensors)] + [np.float32(1.0)]
        x += [h[j] if live[j] else np.float32(0.0) for j in range(hmax)]
        pre = []
        for row in range(hmax + cfg.n_actions):
            acc = np.float32(0.0)
            for src in range(ni + hmax):
                if w[row, src] != 0 and x[src] != 0:
                    acc = np.float32(acc + np.float32(w[row, src] * x[src]))
            pre.append(acc)
        out = pre[hmax:]
        a = 0
        for k in range(1, cfg.n_actions):
            if out[k] > out[a]:
                a = k
        for j in range(hmax):
            v = tanh32_reference(pre[j]) if live[j] else np.float32(0.0)
            h[j] = np.float32(0.0) if abs(v) < np.float32(1e-20) else v
        states[t], actions[t] = s, a
        g = int(nxt[3 * g + a])
        t += 1
    return states, actions, g, t


def kernel_episodes(cfg, genomes, world, task, max_steps=200, skip_cycles=True, monkeypatch=None):
    policy = DNNPolicy(cfg, genomes, world, task)
    policy.skip_cycles = skip_cycles
    return rollout(world, task, policy, max_steps)


def assert_reference(cfg: DNNConfig, genomes: Genomes, world: World, task: torch.Tensor, max_steps: int = 200) -> None:
    """Every episode of the kernel, with and without cycle skipping, equals the reference's bit for bit."""
    eps = [kernel_episodes(cfg, genomes, world, task, max_steps, skip) for skip in (True, False)]
    for b in range(len(genomes)):
        s, a, g, n = reference_episode(cfg, genomes, b, world, int(task[b]), max_steps)
        fx, fy, fh = world.pose_xy(torch.tensor(g - int(task[b]) * world.poses_per_task))
        for ep in eps:
            assert np.array_equal(ep.states[b].numpy(), s), b
            assert np.array_equal(ep.actions[b].numpy(), a), b
            assert int(ep.length[b]) == n
            assert ep.final_xy[b].tolist() == [int(fx), int(fy)] and int(ep.final_heading[b]) == int(fh)


@pytest.mark.parametrize("domain", ["complex", "simple_open", "complex_open_forest"])
def test_episodes_equal_the_reference_order(domain: str) -> None:
    cfg = DNNConfig(n_sensors=get_domain(domain).n_sensors, **WILD)
    genomes = population(cfg, seed=3, g=48, rounds=40)
    assert int(genomes.n_hidden().max()) >= 3, "the batch must have hidden neurons"
    task = torch.arange(len(genomes)) % 3
    assert_reference(cfg, genomes, world_for(domain, 3), task)


def test_episodes_that_end_on_the_goal_equal_the_reference() -> None:
    cfg = DNNConfig(n_sensors=10, max_hidden=8, **WILD)
    genomes = population(cfg, seed=7, g=64, rounds=30)
    world = near_goal_world("simple", 3)
    task = torch.arange(len(genomes)) % 3
    ep = kernel_episodes(cfg, genomes, world, task)
    assert 0 < int(ep.success.sum()) < len(genomes)
    assert_reference(cfg, genomes, world, task)


@PROPS
@given(
    seed=st.integers(0, 2**31),
    domain=st.sampled_from(["simple", "complex", "simple_open", "simple_forest", "complex_open_forest"]),
    max_hidden=st.integers(1, 16),
    rounds=st.integers(0, 60),
    max_steps=st.integers(1, 200),
    near_goal=st.booleans(),
)
def test_reference_property(
    seed: int, domain: str, max_hidden: int, rounds: int, max_steps: int, near_goal: bool
) -> None:
    cfg = DNNConfig(n_sensors=get_domain(domain).n_sensors, max_hidden=max_hidden, **WILD)
    genomes = population(cfg, seed=seed % 100_000, g=16, rounds=rounds)
    world = (near_goal_world if near_goal else world_for)(domain, 3)
    task = torch.randint(0, 3, (len(genomes),), generator=torch.Generator().manual_seed(seed))
    assert_reference(cfg, genomes, world, task, max_steps)


def test_cycles_are_found_and_change_nothing() -> None:
    """Most search-like episodes cycle (the kernel stops computing them early); the records are the same."""
    cfg = DNNConfig(n_sensors=10, **WILD)
    genomes = population(cfg, seed=11, g=200, rounds=40)
    world = world_for("complex", 4)
    task = torch.arange(len(genomes)) % 4
    a, b = (kernel_episodes(cfg, genomes, world, task, 200, skip) for skip in (True, False))
    for f in ("states", "actions", "length", "final_xy", "final_heading", "success"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f


def test_thread_count_and_batch_split_change_nothing() -> None:
    cfg = DNNConfig(n_sensors=16, max_hidden=12, **WILD)
    genomes = population(cfg, seed=19, g=600, rounds=40)
    world = world_for("complex_open_forest", 4)
    task = torch.arange(len(genomes)) % 4
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = kernel_episodes(cfg, genomes, world, task)
        torch.set_num_threads(3)
        three = kernel_episodes(cfg, genomes, world, task)
    finally:
        torch.set_num_threads(threads)
    half = kernel_episodes(cfg, genomes[torch.arange(300, 600)], world, task[300:])
    for f in ("states", "actions", "length", "final_xy"):
        assert torch.equal(getattr(one, f), getattr(three, f)), f
        assert torch.equal(getattr(one, f)[300:], getattr(half, f)), f


def test_torch_step_is_statistically_the_kernel() -> None:
    """The torch step (devices without the kernels) sums in torch's order with torch's tanh: its episodes
    differ from the kernel's only where two outputs are within rounding, so almost never."""
    cfg = DNNConfig(n_sensors=10, **WILD)
    genomes = population(cfg, seed=5, g=400, rounds=40)
    world = world_for("complex", 4)
    task = torch.arange(len(genomes)) % 4
    ours = kernel_episodes(cfg, genomes, world, task)
    policy = DNNPolicy(cfg, genomes, world, task)
    eager = rollout(world, task, policy.__call__, 200)  # a plain callable takes the generic step path
    same = (ours.states == eager.states).all(1) & (ours.actions == eager.actions).all(1)
    assert float(same.float().mean()) >= 0.98


def test_still_matches_the_neuron_by_neuron_oracle() -> None:
    """The float64 plain-Python oracle of the semantics (tests/reference_controllers.py) agrees on the
    actions wherever no two outputs are within float32 rounding of each other (here: everywhere)."""
    cfg = DNNConfig(n_sensors=10, max_hidden=6, **WILD)
    genomes = population(cfg, seed=23, g=24, rounds=25)
    world = world_for("simple", 2)
    task = torch.arange(len(genomes)) % 2
    ep = kernel_episodes(cfg, genomes, world, task)
    agree = 0
    for b in range(len(genomes)):
        n = int(ep.length[b])
        states = ep.states[b, :n].tolist()
        agree += reference_action(cfg, genomes[torch.tensor([b])], states) == ep.actions[b, :n].tolist()
    assert agree >= len(genomes) - 1
