"""The batched simulator (torchbc.core.rollout.rollout) against the per-agent reference oracle.

Every test compares, agent by agent and step by step, what `rollout` recorded with
what tests/reference_sim.py (written from design §2, reading mazes only through
`Maze.cell`) does for the same policy.
"""

from __future__ import annotations

from collections import deque
from functools import cache

import numpy as np
import pytest
import reference_sim as ref
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchbc.core.rollout import rollout
from torchbc.core.sim import Episodes, TablePolicy, World, sense_table
from torchbc.errors import UsageError
from torchbc.maze import DOMAINS, get_domain

ALL_DOMAINS = sorted(DOMAINS)
OPEN_DOMAINS = [d for d in ALL_DOMAINS if DOMAINS[d].open]
CLOSED_DOMAINS = [d for d in ALL_DOMAINS if not DOMAINS[d].open]


# --------------------------------------------------------------------------- helpers


@cache
def maze(domain: str, seed: int, max_steps: int = 200):
    return get_domain(domain).task(seed, max_steps=max_steps)


@cache
def cells_of(domain: str, seed: int, max_steps: int = 200) -> ref.CellCache:
    return ref.CellCache(maze(domain, seed, max_steps))


def make_world(domain: str, seeds, max_steps: int = 200) -> World:
    return World.from_mazes([maze(domain, s, max_steps) for s in seeds])


class MatrixPolicy:
    """Action of agent i at step t is `actions[i, t]`; counts its calls to know t.

    `agents` are batch indices of the agents still stepped (they shrink after
    compaction), so the lookup is by agent index, never by position.
    """

    def __init__(self, actions: torch.Tensor) -> None:
        self.actions = actions
        self.t = 0
        self.calls: list[int] = []

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        assert states.shape == agents.shape
        self.calls.append(int(agents.numel()))
        out = self.actions[agents.long(), self.t]
        self.t += 1
        return out


def random_actions(b: int, steps: int, seed: int, p_forward: float = 1 / 3) -> torch.Tensor:
    """int64 [b, steps]: forward with probability p_forward, else left/right evenly."""
    rng = np.random.default_rng(seed)
    turn = rng.integers(0, 2, size=(b, steps))
    fwd = rng.random((b, steps)) < p_forward
    return torch.from_numpy(np.where(fwd, 2, turn).astype(np.int64))


def random_table(b: int, n_states: int, seed: int, p_forward: float = 1 / 3) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    turn = rng.integers(0, 2, size=(b, n_states))
    fwd = rng.random((b, n_states)) < p_forward
    return torch.from_numpy(np.where(fwd, 2, turn).astype(np.int64))


def bfs_actions(m) -> list[int]:
    """Actions (turns and forwards) along a shortest in-box path from start to goal."""
    size = m.size
    start, goal = tuple(m.start), tuple(m.goal)
    prev = {start: None}
    q = deque([start])
    while q:
        c = q.popleft()
        if c == goal:
            break
        for dx, dy in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            n = (c[0] + dx, c[1] + dy)
            if 0 <= n[0] < size and 0 <= n[1] < size and n not in prev and m.cell(*n) == ref.FREE:
                prev[n] = c
                q.append(n)
    assert goal in prev
    path = [goal]
    while prev[path[-1]] is not None:
        path.append(prev[path[-1]])
    path.reverse()
    h = m.heading
    acts: list[int] = []
    for a, b in zip(path, path[1:]):
        want = next(k for k, v in ref.HEADING_VEC.items() if v == (b[0] - a[0], b[1] - a[1]))
        if want == ref.left_of(h):
            acts.append(ref.LEFT)
        elif want == ref.right_of(h):
            acts.append(ref.RIGHT)
        elif want != h:
            acts += [ref.RIGHT, ref.RIGHT]
        h = want
        acts.append(ref.FORWARD)
    return acts


def oracle(world: World, task: torch.Tensor, act_for_agent, max_steps: int) -> list[ref.RefEpisode]:
    """Run the reference simulator for each agent; act_for_agent(i) -> act(t, state)."""
    eps = []
    for i, ti in enumerate(task.tolist()):
        m = world.mazes[ti]
        cells = cells_of(m.domain, m.seed, m.max_steps)
        assert cells.maze is m
        eps.append(ref.run_episode(m, act_for_agent(i), max_steps=max_steps, cells=cells))
    return eps


def assert_agrees(eps: Episodes, refs: list[ref.RefEpisode], task: torch.Tensor, max_steps: int) -> None:
    b = len(refs)
    assert eps.states.shape == (b, max_steps) and eps.actions.shape == (b, max_steps)
    states = eps.states.tolist()
    actions = eps.actions.tolist()
    for i, r in enumerate(refs):
        L = r.length
        ctx = f"agent {i} task {int(task[i])}"
        assert int(eps.length[i]) == L, ctx
        if states[i][:L] != r.states:
            k = next(j for j in range(L) if states[i][j] != r.states[j])
            raise AssertionError(
                f"{ctx}: state differs at step {k} pose {r.steps[k][:3]}: sim {states[i][k]} oracle {r.states[k]}"
            )
        assert actions[i][:L] == r.actions, ctx
        assert states[i][L:] == [-1] * (max_steps - L), ctx
        assert actions[i][L:] == [3] * (max_steps - L), ctx
        assert tuple(eps.final_xy[i].tolist()) == r.final, ctx
        assert int(eps.final_heading[i]) == r.final_heading, ctx
        assert bool(eps.success[i]) == r.success, ctx
        assert int(eps.success_step[i]) == r.success_step, ctx
        assert int(eps.task[i]) == int(task[i]), ctx
        if r.success:
            assert r.success_step == L
        else:
            assert L == max_steps


def assert_same_episodes(a: Episodes, b: Episodes) -> None:
    for name in ("states", "actions", "length", "final_xy", "final_heading", "success", "success_step", "task"):
        ta, tb = getattr(a, name), getattr(b, name)
        assert ta.dtype == tb.dtype, name
        assert torch.equal(ta, tb), name


def tasks_for(n_tasks: int, per_task: int) -> torch.Tensor:
    return torch.arange(n_tasks).repeat_interleave(per_task)


# --------------------------------------------------------------------------- oracle sanity


def test_oracle_goal_slices_follow_spec():
    """The oracle's own goal slices at the exact interval boundaries (design §2)."""
    g = (0, 0)
    # Agent facing north at (x, y); goal at origin, vector (-x, -y).
    cases = {
        (0, -3): 0,  # goal straight ahead: θ = 0
        (3, -3): 3,  # goal ahead-left, θ = 45 → left slice (45 ≤ θ)
        (-3, -3): 0,  # ahead-right, θ = -45 → front (-45 ≤ θ < 45)
        (3, 3): 2,  # behind-left, θ = 135 → back
        (-3, 3): 1,  # behind-right, θ = -135 → right (-135 ≤ θ)
        (0, 3): 2,  # straight behind, θ = 180 → back
        (3, 0): 3,  # due west of the agent → left
        (-3, 0): 1,  # due east → right
    }
    for (x, y), want in cases.items():
        assert ref.goal_slice(x, y, 0, g) == want, (x, y)
    # exactly one slice off the goal, none on it, for every heading
    for h in range(4):
        assert ref.goal_slice(0, 0, h, g) is None
        for x in range(-4, 5):
            for y in range(-4, 5):
                if (x, y) != g:
                    assert ref.goal_slice(x, y, h, g) in (0, 1, 2, 3)
    # rotating agent and goal together keeps the slice
    for x in range(-4, 5):
        for y in range(-4, 5):
            if (x, y) == (0, 0):
                continue
            s = ref.goal_slice(x, y, 0, g)
            # rotate the world 90° clockwise: (x, y) -> (y, -x), north -> east
            assert ref.goal_slice(y, -x, 1, g) == s


# --------------------------------------------------------------------------- sensor tables


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_sense_table_matches_oracle(domain):
    """Every pose's sensor state (closed: whole extent; open: a window around the box)."""
    for seed in (3, 11):
        m = maze(domain, seed, 30)
        cells = cells_of(domain, seed, 30)
        table = sense_table(m)
        xmin, ymin, xmax, ymax = m.extent
        if DOMAINS[domain].open:  # a window around the box, inside the extent
            lo_x, lo_y = max(-12, xmin + 1), max(-12, ymin + 1)
            hi_x, hi_y = min(m.size + 11, xmax - 1), min(m.size + 11, ymax - 1)
        else:  # every cell an agent can stand on
            lo_x, lo_y, hi_x, hi_y = 0, 0, m.size - 1, m.size - 1
        for y in range(lo_y, hi_y + 1):
            for x in range(lo_x, hi_x + 1):
                for h in range(4):
                    want = ref.sense(m, x, y, h, cells)
                    got = int(table[y - ymin, x - xmin, h])
                    assert got == want, (domain, seed, x, y, h, got, want)


@pytest.mark.parametrize("domain", ["complex", "complex_open_forest"])
def test_compass_goal_frame(domain):
    """The compass frame: same maze, goal slices N/E/S/W whatever the heading, walls unchanged."""
    base = get_domain(domain)
    compass = base.with_goal_frame("compass")
    goal_mask = sum(1 << bit for bit in range(6, 10))
    for seed in (3, 11):
        m, mc = base.task(seed, max_steps=30), compass.task(seed, max_steps=30)
        assert (m.box == mc.box).all() and m.goal == mc.goal and m.tree_key == mc.tree_key
        t, tc = sense_table(m), sense_table(mc)
        assert ((t & ~goal_mask) == (tc & ~goal_mask)).all()  # walls and trees do not depend on the frame
        assert (tc[:, :, :1] == t[:, :, :1]).all()  # facing north, the two frames agree
        assert ((tc & goal_mask) == (tc[:, :, :1] & goal_mask)).all()  # compass goal bits ignore the heading
        assert not ((t & goal_mask) == (t[:, :, :1] & goal_mask)).all()
        xmin, ymin = mc.extent[:2]
        cells = cells_of(domain, seed, 30)
        for y in range(0, 6):
            for x in range(0, 6):
                for h in range(4):
                    assert int(tc[y - ymin, x - xmin, h]) == ref.sense(mc, x, y, h, cells)
    with pytest.raises(UsageError, match="goal_frame 'polar'; known: egocentric, compass"):
        base.with_goal_frame("polar")


# --------------------------------------------------------------------------- rollout vs oracle


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_rollout_table_policy_matches_oracle(domain):
    seeds = [0, 1, 2, 7]
    per_task = 6
    world = make_world(domain, seeds, 200)
    task = tasks_for(len(seeds), per_task)
    b = task.numel()
    # half the agents uniform, half biased to walk forward
    table = torch.cat(
        [
            random_table(b // 2, world.n_states, seed=ALL_DOMAINS.index(domain)),
            random_table(b - b // 2, world.n_states, seed=50 + ALL_DOMAINS.index(domain), p_forward=0.8),
        ]
    )
    eps = rollout(world, task, TablePolicy(table), max_steps=200)
    tl = table.tolist()
    refs = oracle(world, task, lambda i: lambda t, s: tl[i][s], 200)
    assert_agrees(eps, refs, task, 200)


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_rollout_matrix_policy_matches_oracle(domain):
    seeds = [4, 5, 6]
    per_task = 8
    world = make_world(domain, seeds, 200)
    task = tasks_for(len(seeds), per_task)
    b = task.numel()
    p_fwd = torch.tensor([0.34, 0.6, 0.85, 0.95]).repeat(b // 4 + 1)[:b]
    acts = torch.cat([random_actions(1, 200, seed=100 + i, p_forward=float(p_fwd[i])) for i in range(b)])
    pol = MatrixPolicy(acts)
    eps = rollout(world, task, pol, max_steps=200)
    al = acts.tolist()
    refs = oracle(world, task, lambda i: lambda t, s: al[i][t], 200)
    assert_agrees(eps, refs, task, 200)
    assert max(r.length for r in refs) <= pol.t <= 200  # at most one policy call per step


@pytest.mark.parametrize("domain", OPEN_DOMAINS)
def test_forward_biased_agents_leave_open_box_and_meet_trees(domain):
    """Open agents reach the plane; in forests they sense trees and get blocked by them."""
    seeds = [0, 1, 2, 3]
    per_task = 12
    world = make_world(domain, seeds, 200)
    task = tasks_for(len(seeds), per_task)
    b = task.numel()
    # Heading south or west first gets an agent out of the start chamber quickly:
    # a short turning prefix, then forward 90% of the time.
    acts = random_actions(b, 200, seed=42, p_forward=0.9)
    acts[:, 0] = torch.tensor([0, 1]).repeat(b // 2 + 1)[:b]
    acts[:, 1] = torch.where(torch.arange(b) % 3 == 0, 2, acts[:, 0])
    eps = rollout(world, task, MatrixPolicy(acts), max_steps=200)
    al = acts.tolist()
    refs = oracle(world, task, lambda i: lambda t, s: al[i][t], 200)
    assert_agrees(eps, refs, task, 200)

    left = [i for i, r in enumerate(refs) if any(x < 0 or y < 0 for x, y, *_ in r.steps) or min(r.final) < 0]
    assert len(left) >= b // 8, f"only {len(left)} of {b} agents left the box"
    far = max(max(abs(x) + abs(y) for x, y, *_ in r.steps) for r in refs)
    assert far > 25
    if DOMAINS[domain].forest:
        sensed = sum(any(s >> 10 for s in r.states) for r in refs)
        assert sensed >= b // 8, f"only {sensed} agents sensed a tree"
        blocked = 0
        for r in refs:
            for (x, y, _h, s, a), nxt in zip(r.steps, r.steps[1:]):
                if a == ref.FORWARD and (s >> 12) & 1:
                    blocked += 1
                    assert (nxt[0], nxt[1]) == (x, y)
        assert blocked > 0, "no agent walked into a tree"
    else:
        assert all(s < 1024 for r in refs for s in r.states)


@pytest.mark.parametrize("domain", CLOSED_DOMAINS)
def test_closed_agents_stay_in_box(domain):
    seeds = [0, 1]
    world = make_world(domain, seeds, 200)
    task = tasks_for(2, 10)
    acts = random_actions(20, 200, seed=9, p_forward=0.8)
    eps = rollout(world, task, MatrixPolicy(acts), max_steps=200)
    xy = eps.final_xy
    assert bool(((xy >= 0) & (xy < 20)).all())
    # in a closed forest the agent can never sense a tree (design §1)
    valid = eps.states[eps.states >= 0]
    assert bool((valid < 1024).all())


def test_states_have_one_goal_bit_and_fit_sensor_count():
    for domain in ALL_DOMAINS:
        world = make_world(domain, [0, 1], 60)
        task = tasks_for(2, 8)
        acts = random_actions(16, 60, seed=3, p_forward=0.7)
        eps = rollout(world, task, MatrixPolicy(acts), max_steps=60)
        s = eps.states[eps.states >= 0]
        goal_bits = (s >> 6) & 0xF
        assert bool((goal_bits.bitwise_and(goal_bits - 1) == 0).all()) and bool((goal_bits != 0).all())
        assert bool((s < world.n_states).all())
        assert world.n_states == (65536 if DOMAINS[domain].forest else 1024)


# --------------------------------------------------------------------------- success


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_bfs_path_policy_succeeds(domain):
    """Following a BFS shortest path reaches the goal exactly when the path ends."""
    seeds = list(range(8))
    world = make_world(domain, seeds, 200)
    plans = [bfs_actions(m) for m in world.mazes]
    fits = [i for i, p in enumerate(plans) if len(p) <= 200]
    assert len(fits) >= 4
    for i in range(len(seeds)):
        assert plans[i].count(ref.FORWARD) == world.mazes[i].complexity
    task = torch.tensor(fits, dtype=torch.int64)
    acts = torch.full((len(fits), 200), 2, dtype=torch.int64)
    for row, i in enumerate(fits):
        acts[row, : len(plans[i])] = torch.tensor(plans[i])
    eps = rollout(world, task, MatrixPolicy(acts), max_steps=200)
    assert bool(eps.success.all())
    want = torch.tensor([len(plans[i]) for i in fits])
    assert torch.equal(eps.success_step, want)
    assert torch.equal(eps.length, want)
    goals = torch.tensor([world.mazes[i].goal for i in fits])
    assert torch.equal(eps.final_xy, goals)
    assert bool((eps.fitness(world) == 0).all())
    al = acts.tolist()
    refs = oracle(world, task, lambda r: lambda t, s: al[r][t], 200)
    assert_agrees(eps, refs, task, 200)


def greedy_action(state: int) -> int:
    """Turn toward the goal slice; walk when the goal is ahead and the way is free."""
    goal = (state >> 6) & 0xF  # 1 front, 2 right, 4 back, 8 left
    if goal == 1:
        return 0 if ((state >> 2) | (state >> 12)) & 1 else 2
    return 0 if goal == 8 else 1


class NoisyGreedyPolicy:
    """Greedy goal seeking, replaced by `noise[i, t]` wherever that is not -1.

    Depends on both the sensor state and (agent, step), like a stochastic controller.
    """

    def __init__(self, noise: torch.Tensor) -> None:
        self.noise = noise
        self.t = 0
        s = torch.arange(1 << 16)
        self.greedy = torch.tensor([greedy_action(int(v)) for v in s.tolist()])

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        n = self.noise[agents.long(), self.t]
        self.t += 1
        return torch.where(n >= 0, n, self.greedy[states.long()])

    def oracle_act(self, i: int):
        nl = self.noise[i].tolist()
        return lambda t, s: nl[t] if nl[t] >= 0 else greedy_action(s)


def test_many_agents_sometimes_succeed():
    """Among many noisy goal seekers and random walkers, some succeed; the oracle agrees."""
    world = make_world("simple_forest", [0, 1, 2, 3], 200)
    task = tasks_for(4, 50)
    rng = np.random.default_rng(5)
    noise = np.where(rng.random((200, 200)) < 0.3, rng.integers(0, 3, size=(200, 200)), -1)
    pol = NoisyGreedyPolicy(torch.from_numpy(noise))
    eps = rollout(world, task, pol, max_steps=200)
    refs = oracle(world, task, pol.oracle_act, 200)
    assert_agrees(eps, refs, task, 200)
    greedy_hits = int(eps.success.sum())

    acts = random_actions(200, 200, seed=8, p_forward=0.5)
    eps = rollout(world, task, MatrixPolicy(acts), max_steps=200)
    random_hits = int(eps.success.sum())
    assert greedy_hits > 20 and random_hits > 0, (greedy_hits, random_hits)
    # the successful random walkers, checked against the oracle
    idx = eps.success.nonzero().squeeze(1)
    al = acts.tolist()
    refs = oracle(world, task[idx], lambda i: lambda t, s: al[int(idx[i])][t], 200)
    assert_agrees(rollout(world, task[idx], MatrixPolicy(acts[idx]), max_steps=200), refs, task[idx], 200)


# --------------------------------------------------------------------------- compaction & batching


def _mixed_batch(domain: str, seeds, max_steps: int):
    """BFS agents (finish at various steps) interleaved with random agents."""
    world = make_world(domain, seeds, max_steps)
    plans = [bfs_actions(m) for m in world.mazes]
    rows, task = [], []
    for k in range(3):
        for i, p in enumerate(plans):
            a = random_actions(1, max_steps, seed=1000 + 10 * k + i, p_forward=0.5)[0]
            if k < 2:
                cut = min(len(p), max_steps)
                a[:cut] = torch.tensor(p[:cut])
            rows.append(a)
            task.append(i)
    return world, torch.tensor(task), torch.stack(rows)


@pytest.mark.parametrize("domain", ["simple", "simple_open_forest", "complex_open"])
def test_compaction_gives_identical_episodes(domain):
    world, task, acts = _mixed_batch(domain, range(6), 200)
    runs = {}
    for cb in (0.0, 0.3, 0.5, 0.9, 1.0):
        pol = MatrixPolicy(acts)
        runs[cb] = (rollout(world, task, pol, max_steps=200, compact_below=cb), pol.calls)
    base = runs[0.0][0]
    assert bool(base.success.any()) and not bool(base.success.all())
    assert len(set(runs[0.0][1])) == 1  # never compacted
    assert min(runs[1.0][1]) < max(runs[1.0][1])  # compacted
    for e, _ in runs.values():
        assert_same_episodes(base, e)
    al = acts.tolist()
    refs = oracle(world, task, lambda i: lambda t, s: al[i][t], 200)
    assert_agrees(base, refs, task, 200)

    # the same with table policies (agent lookup through `agents` after compaction)
    table = random_table(task.numel(), world.n_states, seed=77, p_forward=0.7)
    a = rollout(world, task, TablePolicy(table), max_steps=200, compact_below=0.0)
    for cb in (0.5, 1.0):
        assert_same_episodes(a, rollout(world, task, TablePolicy(table), max_steps=200, compact_below=cb))


@pytest.mark.parametrize("domain", ["complex", "simple_open", "complex_open_forest"])
def test_results_do_not_depend_on_batch(domain):
    world, task, acts = _mixed_batch(domain, range(5), 120)
    full = rollout(world, task, MatrixPolicy(acts), max_steps=120)
    b = task.numel()
    perm = torch.randperm(b, generator=torch.Generator().manual_seed(1))
    shuffled = rollout(world, task[perm], MatrixPolicy(acts[perm]), max_steps=120)
    for name in ("states", "actions", "length", "final_xy", "final_heading", "success", "success_step", "task"):
        assert torch.equal(getattr(full, name)[perm], getattr(shuffled, name)), name
    # alone, and in a doubled batch
    for i in (0, b // 2, b - 1):
        one = rollout(world, task[i : i + 1], MatrixPolicy(acts[i : i + 1]), max_steps=120)
        for name in ("states", "actions", "length", "final_xy", "final_heading", "success", "success_step"):
            assert torch.equal(getattr(one, name)[0], getattr(full, name)[i]), (i, name)
    doubled = rollout(world, task.repeat(2), MatrixPolicy(acts.repeat(2, 1)), max_steps=120)
    for name in ("states", "actions", "length", "final_xy", "success_step"):
        assert torch.equal(getattr(doubled, name)[:b], getattr(full, name))
        assert torch.equal(getattr(doubled, name)[b:], getattr(full, name))
    # a World holding only some of the tasks (other task indices) gives the same episodes
    keep = [3, 1]
    sub_world = World.from_mazes([world.mazes[k] for k in keep])
    rows = torch.cat([(task == k).nonzero().squeeze(1) for k in keep])
    sub_task = torch.tensor([keep.index(int(task[r])) for r in rows])
    sub = rollout(sub_world, sub_task, MatrixPolicy(acts[rows]), max_steps=120)
    for name in ("states", "actions", "length", "final_xy", "final_heading", "success", "success_step"):
        assert torch.equal(getattr(sub, name), getattr(full, name)[rows]), name


def test_mixed_domains_in_one_world():
    """Closed domains share an extent, so they can share a World; open ones likewise."""
    for group, ms in ((CLOSED_DOMAINS, 200), (OPEN_DOMAINS, 50)):
        mazes = [maze(d, s, ms) for d in group for s in (0, 1)]
        world = World.from_mazes(mazes)
        assert world.n_sensors == max(m.n_sensors for m in mazes)
        task = tasks_for(len(mazes), 3)
        acts = random_actions(task.numel(), ms, seed=21, p_forward=0.75)
        eps = rollout(world, task, MatrixPolicy(acts), max_steps=ms)
        al = acts.tolist()
        refs = oracle(world, task, lambda i: lambda t, s: al[i][t], ms)
        assert_agrees(eps, refs, task, ms)


def test_shorter_episodes_are_prefixes():
    world, task, acts = _mixed_batch("simple_open_forest", range(4), 200)
    full = rollout(world, task, MatrixPolicy(acts), max_steps=200)
    for k in (1, 17, 64):
        short = rollout(world, task, MatrixPolicy(acts), max_steps=k)
        assert torch.equal(short.states, full.states[:, :k])
        assert torch.equal(short.actions, full.actions[:, :k])
        assert torch.equal(short.length, full.length.clamp(max=k))
        succ = full.success & (full.success_step <= k)
        assert torch.equal(short.success, succ)
        al = acts.tolist()
        refs = oracle(world, task, lambda i: lambda t, s: al[i][t], k)
        assert_agrees(short, refs, task, k)


# --------------------------------------------------------------------------- fitness & errors


@pytest.mark.parametrize("domain", ["simple", "simple_forest", "complex_open_forest"])
def test_fitness(domain):
    world, task, acts = _mixed_batch(domain, range(4), 200)
    eps = rollout(world, task, MatrixPolicy(acts), max_steps=200)
    fit = eps.fitness(world)
    assert fit.dtype == torch.float32 and fit.shape == task.shape
    al = acts.tolist()
    refs = oracle(world, task, lambda i: lambda t, s: al[i][t], 200)
    for i, r in enumerate(refs):
        want = ref.fitness(world.mazes[int(task[i])], r)
        assert float(fit[i]) == float(np.float32(want)), (i, float(fit[i]), want)  # correctly rounded
        assert (float(fit[i]) == 0.0) == r.success
    assert bool(eps.success.any())
    assert bool((fit <= 0).all())


def test_max_steps_out_of_range():
    world = make_world("simple", [0], 200)
    task = torch.zeros(2, dtype=torch.int64)
    pol = TablePolicy(torch.full((2, world.n_states), 2))
    for bad in (0, -1, 201, 10_000):
        with pytest.raises(UsageError):
            rollout(world, task, pol, max_steps=bad)
    rollout(world, task, pol, max_steps=200)
    rollout(world, task, pol, max_steps=1)
    # an open World built for 50 steps cannot run 51 (its extent would be too small)
    w50 = make_world("simple_open", [0, 1], 50)
    with pytest.raises(UsageError):
        rollout(w50, torch.tensor([0, 1]), TablePolicy(torch.full((2, w50.n_states), 2)), max_steps=51)
    e = rollout(w50, torch.tensor([0, 1]), TablePolicy(torch.full((2, w50.n_states), 2)), max_steps=50)
    assert e.states.shape == (2, 50)


def test_world_rejects_mixed_extents_and_empty():
    with pytest.raises(UsageError):
        World.from_mazes([maze("simple_open", 0, 50), maze("simple_open", 1, 60)])
    with pytest.raises(UsageError):
        World.from_mazes([])


# --------------------------------------------------------------------------- property test


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    domain=st.sampled_from(ALL_DOMAINS),
    seed=st.integers(0, 10**6),
    max_steps=st.integers(1, 80),
    n_agents=st.integers(1, 6),
    p_forward=st.floats(0.0, 1.0),
    policy_seed=st.integers(0, 2**31 - 1),
    use_table=st.booleans(),
    compact_below=st.sampled_from([0.0, 0.5, 1.0]),
)
def test_property_rollout_matches_oracle(
    domain, seed, max_steps, n_agents, p_forward, policy_seed, use_table, compact_below
):
    m = get_domain(domain).task(seed, max_steps=max_steps)
    world = World.from_mazes([m])
    task = torch.zeros(n_agents, dtype=torch.int64)
    cells = ref.CellCache(m)
    if use_table:
        table = random_table(n_agents, world.n_states, policy_seed, p_forward)
        eps = rollout(world, task, TablePolicy(table), max_steps=max_steps, compact_below=compact_below)
        tl = table.tolist()
        refs = [ref.run_episode(m, (lambda i: lambda t, s: tl[i][s])(i), max_steps, cells) for i in range(n_agents)]
    else:
        acts = random_actions(n_agents, max_steps, policy_seed, p_forward)
        eps = rollout(world, task, MatrixPolicy(acts), max_steps=max_steps, compact_below=compact_below)
        al = acts.tolist()
        refs = [ref.run_episode(m, (lambda i: lambda t, s: al[i][t])(i), max_steps, cells) for i in range(n_agents)]
    assert_agrees(eps, refs, task, max_steps)


# --------------------------------------------------------------------------- table fast path


import torchbc.core.rollout as sim_module  # noqa: E402


def _generic(policy: TablePolicy):
    """The same policy as a plain callable, which rollout steps on its generic path."""
    return lambda states, agents: policy(states, agents)


def _path_tables(world: World, task: torch.Tensor, seed: int) -> torch.Tensor:
    """int64 [B, n_states]: random tables, some of which walk a BFS path to the goal.

    Where the states along a maze's BFS path never ask for two different actions,
    writing the path's actions into a table makes a policy that reaches the goal
    at the path's end (every third agent of such a task); with one of those
    entries changed it strays (the next agent); the rest are random walkers. So
    agents finish at many different steps, and are padded, checked for and
    compacted away.
    """
    table = random_table(task.numel(), world.n_states, seed, p_forward=0.6)
    rng = np.random.default_rng(seed)
    paths = {}
    for ti in sorted(set(task.tolist())):
        m = world.mazes[ti]
        plan = bfs_actions(m)
        r = ref.run_episode(m, lambda t, s: plan[t] if t < len(plan) else ref.FORWARD, max_steps=m.max_steps)
        want: dict[int, int] = {}
        if r.success and all(want.setdefault(state, a) == a for state, a in zip(r.states, r.actions)):
            paths[ti] = want
    assert paths, "no maze with a table-followable path"
    for i, ti in enumerate(task.tolist()):
        if ti in paths and i % 3 < 2:
            for state, a in paths[ti].items():
                table[i, state] = a
            if i % 3 == 1:
                state = list(paths[ti])[int(rng.integers(len(paths[ti])))]
                table[i, state] = (table[i, state] + 1 + int(rng.integers(2))) % 3
    return table


@pytest.mark.parametrize("domain", ["simple", "complex", "simple_forest", "complex_open_forest"])
def test_table_fast_path_equals_generic_path(domain):
    """A TablePolicy is read by rollout's fast path; its episodes equal the generic path's, bit for bit."""
    world = make_world(domain, range(8), 200)
    task = tasks_for(8, 9)
    table = _path_tables(world, task, seed=ALL_DOMAINS.index(domain))
    successes = set()
    for dtype in (torch.int64, torch.int8):
        pol = TablePolicy(table.to(dtype))
        assert sim_module._table_fast_path(pol, world, task.numel()) is not None
        for max_steps in (200, 61, 1):  # 61: no two steps share a record word
            want = rollout(world, task, _generic(pol), max_steps=max_steps, compact_below=0.0)
            successes.add(int(want.success.sum()))
            for cb in (0.0, 0.5, 1.0):
                assert_same_episodes(rollout(world, task, pol, max_steps=max_steps, compact_below=cb), want)
    assert max(successes) > 0 and min(successes) < task.numel()


def test_table_fast_path_matches_oracle_with_successes():
    world = make_world("simple_forest", range(8), 200)
    task = tasks_for(8, 4)
    table = _path_tables(world, task, seed=3)
    eps = rollout(world, task, TablePolicy(table), max_steps=200, compact_below=1.0)
    assert bool(eps.success.any()) and not bool(eps.success.all())
    tl = table.tolist()
    refs = oracle(world, task, lambda i: lambda t, s: tl[i][s], 200)
    assert_agrees(eps, refs, task, 200)


@pytest.mark.parametrize("threads", [1, 3])
def test_table_fast_path_chunks_and_worker_threads(monkeypatch, threads):
    """Chunked (and threaded) stepping of the table fast path changes nothing, in inference mode too."""
    world = make_world("complex", range(6), 120)
    task = torch.arange(6).repeat(11)[:64]
    table = _path_tables(world, task, seed=11)
    pol = TablePolicy(table.to(torch.int8))
    want = rollout(world, task, _generic(pol), max_steps=120)
    assert bool(want.success.any())
    monkeypatch.setattr(sim_module, "_CHUNK", 9)
    monkeypatch.setattr(sim_module, "_GRAIN", 100)  # the agent-major copies go in blocks of 1 and 6 agents
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        bounds, workers = sim_module._chunks(task.numel(), world.device)
        assert workers == threads and len(bounds) - 1 == 8
        for cb in (0.0, 0.5, 1.0):
            assert_same_episodes(rollout(world, task, pol, max_steps=120, compact_below=cb), want)
        with torch.inference_mode():
            assert_same_episodes(rollout(world, task, pol, max_steps=120), want)
    finally:
        torch.set_num_threads(old)


def test_policies_other_than_plain_tables_take_the_generic_path():
    world = make_world("simple", [0, 1], 60)
    task = tasks_for(2, 4)
    table = random_table(8, world.n_states, seed=5, p_forward=0.7)

    class Shifted(TablePolicy):
        def __call__(self, states, agents):
            return (super().__call__(states, agents) + 1) % 3

    seen = []

    def spy(states, agents):
        seen.append((states.dtype, agents.dtype, states.is_contiguous(), states.shape == agents.shape))
        return TablePolicy(table)(states, agents)

    assert sim_module._table_fast_path(Shifted(table), world, 8) is None
    assert sim_module._table_fast_path(TablePolicy(table[:, :100]), world, 8) is None  # too few columns
    assert sim_module._table_fast_path(TablePolicy(table[:4]), world, 8) is None  # too few rows
    shifted = rollout(world, task, Shifted(table), max_steps=60)
    direct = rollout(world, task, lambda s, a: (TablePolicy(table)(s, a) + 1) % 3, max_steps=60)
    assert_same_episodes(shifted, direct)
    assert_same_episodes(
        rollout(world, task, spy, max_steps=60), rollout(world, task, TablePolicy(table), max_steps=60)
    )
    assert seen and all(x == (torch.int32, torch.int64, True, True) for x in seen)


@pytest.mark.parametrize("domain", ["complex", "simple_forest"])
def test_table_fast_path_when_every_agent_finishes(domain):
    """Only path walkers: the run stops early (compacted or not), padding the steps it never ran."""
    world = make_world(domain, range(8), 200)
    task = tasks_for(8, 3)
    table = _path_tables(world, task, seed=5)
    first = (torch.arange(task.numel()) % 3 == 0) & torch.isin(task, task[_generic_success(world, task, table)])
    task, table = task[first], table[first]
    assert task.numel() >= 2
    pol = TablePolicy(table)
    want = rollout(world, task, _generic(pol), max_steps=200, compact_below=0.0)
    assert bool(want.success.all()) and int(want.length.max()) < 200
    for cb in (0.0, 0.5, 1.0):
        assert_same_episodes(rollout(world, task, pol, max_steps=200, compact_below=cb), want)
    tl = table.tolist()
    assert_agrees(want, oracle(world, task, lambda i: lambda t, s: tl[i][s], 200), task, 200)


def _generic_success(world: World, task: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    return rollout(world, task, _generic(TablePolicy(table)), max_steps=200).success


def test_generic_path_takes_actions_of_any_integer_or_float_dtype():
    world = make_world("simple_forest", [0, 1], 60)
    task = tasks_for(2, 4)
    acts = random_actions(8, 60, seed=2, p_forward=0.7)
    want = rollout(world, task, MatrixPolicy(acts), max_steps=60)
    for dtype in (torch.int8, torch.uint8, torch.int16, torch.int32, torch.float32):
        assert_same_episodes(rollout(world, task, MatrixPolicy(acts.to(dtype)), max_steps=60), want)
