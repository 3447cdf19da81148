"""Property tests of maze generation (design §1), for every registered domain."""

from __future__ import annotations

import random
from collections import deque
from functools import cache

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchbc.errors import UsageError
from torchbc.maze import DOMAINS, FREE, TREE, WALL, Domain, get_domain, register_domain, shortest_path_length

ALL_DOMAINS = sorted(DOMAINS)
FOREST_DOMAINS = [d for d in ALL_DOMAINS if DOMAINS[d].forest]
OPEN_FOREST_DOMAINS = [d for d in FOREST_DOMAINS if DOMAINS[d].open]
SIZE = 20


@cache
def task(domain: str, seed: int, max_steps: int = 200):
    return get_domain(domain).task(seed, max_steps=max_steps)


def fingerprint(m, with_grid: bool = False):
    fp = (
        m.domain,
        m.seed,
        m.size,
        m.box.tobytes(),
        m.box.shape,
        tuple(m.goal),
        m.complexity,
        m.forest,
        m.p_tree,
        m.tree_key,
        m.extent,
        m.max_steps,
        m.start_chamber,
        m.attempt,
        tuple(m.start),
        m.heading,
        tuple(m.internal_walls),
    )
    if with_grid:
        fp += (m.grid.tobytes(),)
    return fp


def in_box(x: int, y: int, size: int = SIZE) -> bool:
    return 0 <= x < size and 0 <= y < size


def bfs_dist(m, start, goal, lo: int, hi: int) -> int:
    """Independent BFS over `Maze.cell` in the square [lo, hi]^2 (FREE cells only)."""
    if start == goal:
        return 0
    dist = {start: 0}
    q = deque([start])
    while q:
        c = q.popleft()
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (c[0] + dx, c[1] + dy)
            if lo <= n[0] <= hi and lo <= n[1] <= hi and n not in dist and m.cell(*n) == FREE:
                dist[n] = dist[c] + 1
                if n == goal:
                    return dist[n]
                q.append(n)
    return -1


def box_cell(m, x: int, y: int) -> int:
    return int(m.box[y + 1, x + 1])


# --------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_same_seed_same_maze(domain):
    d = get_domain(domain)
    seeds = [0, 1, 17, 123456, 2**40 + 3]
    first = {s: fingerprint(d.task(s, max_steps=40), with_grid=True) for s in seeds}
    # other seeds generated in between, global RNGs disturbed, reversed order
    random.seed(999)
    np.random.seed(999)
    d.tasks(range(50, 60), max_steps=40)
    for s in reversed(seeds):
        random.random()
        np.random.random()
        assert fingerprint(d.task(s, max_steps=40), with_grid=True) == first[s], (domain, s)
    # different seeds give different mazes (almost surely, for several seeds)
    assert len({fp[3] + bytes(str(fp[5]), "ascii") for fp in first.values()}) >= 4


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_tasks_batches_agree(domain):
    d = get_domain(domain)
    n = 12
    whole = [fingerprint(m) for m in d.tasks(range(n), max_steps=30)]
    for chunk in (1, 5, 7):
        parts = []
        for lo in range(0, n, chunk):
            parts += [fingerprint(m) for m in d.tasks(range(lo, min(n, lo + chunk)), max_steps=30)]
        assert parts == whole, chunk
    singles = [fingerprint(d.task(s, max_steps=30)) for s in reversed(range(n))][::-1]
    assert singles == whole
    assert [fingerprint(m) for m in d.tasks([5, 2, 9], max_steps=30)] == [whole[5], whole[2], whole[9]]


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_max_steps_does_not_change_the_maze(domain):
    """The maze itself (box, goal, trees) is a function of (domain, seed) only."""
    for seed in (0, 3):
        a, b = task(domain, seed, 20), task(domain, seed, 200)
        assert a.box.tobytes() == b.box.tobytes()
        assert a.goal == b.goal and a.complexity == b.complexity and a.tree_key == b.tree_key
        assert a.internal_walls == b.internal_walls and a.start_chamber == b.start_chamber
        # grids agree on the overlap of their extents
        ax0, ay0, ax1, ay1 = a.extent
        bx0, by0, bx1, by1 = b.extent
        x0, y0, x1, y1 = max(ax0, bx0), max(ay0, by0), min(ax1, bx1), min(ay1, by1)
        ga = a.grid[y0 - ay0 : y1 - ay0 + 1, x0 - ax0 : x1 - ax0 + 1]
        gb = b.grid[y0 - by0 : y1 - by0 + 1, x0 - bx0 : x1 - bx0 + 1]
        assert ga.shape == (y1 - y0 + 1, x1 - x0 + 1)
        assert np.array_equal(ga, gb)


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_grid_agrees_with_cell(domain):
    m = task(domain, 5, 60)
    g = m.grid
    xmin, ymin, xmax, ymax = m.extent
    assert g.shape == (ymax - ymin + 1, xmax - xmin + 1) and g.dtype == np.uint8
    rng = np.random.default_rng(0)
    pts = [(int(x), int(y)) for x, y in zip(rng.integers(xmin, xmax + 1, 1500), rng.integers(ymin, ymax + 1, 1500))]
    pts += [(x, y) for x in range(-2, SIZE + 2) for y in range(-2, SIZE + 2) if xmin <= x <= xmax and ymin <= y <= ymax]
    for x, y in pts:
        assert int(g[y - ymin, x - xmin]) == m.cell(x, y), (x, y)
    # cells of the box and ring: WALL exactly where the box array says so
    for y in range(-1, SIZE + 1):
        for x in range(-1, SIZE + 1):
            c = m.cell(x, y)
            if box_cell(m, x, y):
                assert c == WALL
            else:
                assert c != WALL
                if in_box(x, y):
                    assert c == FREE
    # far outside any extent: only FREE or (forests) TREE, never WALL
    for x, y in ((10**4, 7), (-(10**5), -3), (250, -250)):
        assert m.cell(x, y) in ((FREE, TREE) if m.forest else (FREE,))


# --------------------------------------------------------------------------- start, goal, complexity


def check_start_goal_complexity(m) -> None:
    d = DOMAINS[m.domain]
    assert tuple(m.start) == (0, 0) and m.heading == 0
    assert m.cell(0, 0) == FREE and m.cell(*m.goal) == FREE
    assert in_box(*m.goal) and tuple(m.goal) != (0, 0)
    if not d.forest:
        assert tuple(m.goal) == (SIZE - 1, SIZE - 1)
    spl = shortest_path_length(m.box, m.size, tuple(m.start), tuple(m.goal))
    assert spl >= 0
    mine_box = bfs_dist(m, (0, 0), tuple(m.goal), 0, SIZE - 1)
    # through every free cell of the plane near the box (open mazes: outside too)
    mine_plane = bfs_dist(m, (0, 0), tuple(m.goal), -3, SIZE + 2)
    assert m.complexity == spl == mine_box == mine_plane, (m.domain, m.seed, m.complexity, spl, mine_box, mine_plane)
    assert m.complexity >= d.min_complexity
    assert m.complexity >= abs(m.goal[0]) + abs(m.goal[1])
    if not d.forest:
        assert m.complexity >= 2 * (SIZE - 1)  # 38: the smallest possible


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_start_goal_and_complexity(domain):
    for seed in range(25):
        check_start_goal_complexity(task(domain, seed, 30))


def test_complex_domains_have_min_complexity_80():
    for name in ALL_DOMAINS:
        d = DOMAINS[name]
        if name.startswith("complex"):
            assert d.min_complexity == 80
            assert min(task(name, s, 30).complexity for s in range(25)) >= 80
        else:
            assert d.min_complexity == 0


def test_simple_domains_reach_minimum_and_vary():
    """Simple (non-forest) mazes have complexity >= 38 and some hit the minimum of 38."""
    for name in ("simple", "simple_open"):
        cs = [task(name, s, 30).complexity for s in range(40)]
        assert min(cs) == 38, cs
        assert max(cs) > 60  # no filter: both easy and hard mazes occur


# --------------------------------------------------------------------------- wall structure


def replay_chambers(m):
    """Re-derive the recursive division from `internal_walls`; returns the leaf chambers."""
    leaves = [(0, 0, m.size - 1, m.size - 1)]
    for horizontal, p, lo, hi, door in m.internal_walls:
        if horizontal:
            hits = [c for c in leaves if c[0] == lo and c[2] == hi and c[1] < p < c[3]]
        else:
            hits = [c for c in leaves if c[1] == lo and c[3] == hi and c[0] < p < c[2]]
        assert len(hits) == 1, (m.domain, m.seed, horizontal, p, lo, hi, leaves)
        c = hits[0]
        leaves.remove(c)
        x0, y0, x1, y1 = c
        if horizontal:
            assert door[1] == p and lo <= door[0] <= hi
            leaves += [(x0, y0, x1, p - 1), (x0, p + 1, x1, y1)]
        else:
            assert door[0] == p and lo <= door[1] <= hi
            leaves += [(x0, y0, p - 1, y1), (p + 1, y0, x1, y1)]
    return leaves


def check_walls(m) -> None:
    d = DOMAINS[m.domain]
    n = m.size
    walls = m.internal_walls
    assert len(walls) == d.n_walls == 5
    leaves = replay_chambers(m)
    assert len(leaves) == 6
    # the box cells that are walls are exactly the wall lines minus their doors
    expect = np.zeros((n, n), dtype=np.uint8)
    for horizontal, p, lo, hi, door in walls:
        for k in range(lo, hi + 1):
            x, y = (k, p) if horizontal else (p, k)
            if (x, y) != tuple(door):
                expect[y, x] = 1
    assert np.array_equal(m.box[1:-1, 1:-1], expect)
    for horizontal, p, lo, hi, door in walls:
        line = [(k, p) if horizontal else (p, k) for k in range(lo, hi + 1)]
        free = [c for c in line if m.cell(*c) == FREE]
        assert free == [tuple(door)], "exactly one door per wall"
        # spans its chamber: the cells beyond both ends are walls (ring or earlier wall)
        ends = [(lo - 1, p), (hi + 1, p)] if horizontal else [(p, lo - 1), (p, hi + 1)]
        for e in ends:
            assert box_cell(m, *e) == 1 or (d.open and (e[0] == -1 or e[1] == -1)), (e, m.seed)
            assert -1 <= e[0] <= n and -1 <= e[1] <= n
        # the door is open: both cells across it are free
        dx, dy = door
        across = [(dx, dy - 1), (dx, dy + 1)] if horizontal else [(dx - 1, dy), (dx + 1, dy)]
        for c in across:
            assert in_box(*c) and m.cell(*c) == FREE
    # no wall touches the start or the non-forest goal; every free box cell is reachable
    free_cells = {(x, y) for x in range(n) for y in range(n) if not m.box[y + 1, x + 1]}
    seen = {(0, 0)}
    q = deque([(0, 0)])
    while q:
        x, y = q.popleft()
        for nb in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if nb in free_cells and nb not in seen:
                seen.add(nb)
                q.append(nb)
    assert seen == free_cells, "every chamber stays reachable"
    # each leaf chamber's cells are free; the start chamber is the leaf holding (0, 0)
    for x0, y0, x1, y1 in leaves:
        assert x0 <= x1 and y0 <= y1
        assert not m.box[y0 + 1 : y1 + 2, x0 + 1 : x1 + 2].any()
    start_leaf = [c for c in leaves if c[0] <= 0 <= c[2] and c[1] <= 0 <= c[3]]
    assert start_leaf == [tuple(m.start_chamber)]


def check_ring(m) -> None:
    d = DOMAINS[m.domain]
    n = m.size
    ring = [(x, y) for x in range(-1, n + 1) for y in (-1, n)] + [(x, y) for x in (-1, n) for y in range(0, n)]
    assert len(set(ring)) == 4 * n + 4
    if not d.open:
        assert all(box_cell(m, x, y) == 1 for x, y in ring)
        return
    x0, y0, x1, y1 = m.start_chamber
    assert (x0, y0) == (0, 0)
    for x, y in ring:
        removed = (y == -1 and 0 <= x <= x1) or (x == -1 and 0 <= y <= y1)
        if (x, y) == (-1, -1):
            continue  # the corner touches the chamber only diagonally; either choice is fine
        assert box_cell(m, x, y) == (0 if removed else 1), (m.domain, m.seed, (x, y), m.start_chamber)
    # the agent can step from the start chamber onto the plane (and only from there)
    assert m.cell(0, -1) != WALL or m.forest
    assert box_cell(m, 0, -1) == 0 and box_cell(m, -1, 0) == 0


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_walls_and_ring(domain):
    for seed in range(25):
        m = task(domain, seed, 30)
        check_walls(m)
        check_ring(m)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(domain=st.sampled_from(ALL_DOMAINS), seed=st.integers(0, 2**63 - 1))
def test_property_any_seed(domain, seed):
    m = get_domain(domain).task(seed, max_steps=10)
    check_start_goal_complexity(m)
    check_walls(m)
    check_ring(m)
    assert fingerprint(get_domain(domain).task(seed, max_steps=10)) == fingerprint(m)


# --------------------------------------------------------------------------- forests


def tree_fraction_outside_box(m) -> tuple[int, int]:
    """(trees, non-wall cells) outside the box over the extent."""
    g = m.grid
    xmin, ymin, xmax, ymax = m.extent
    ys, xs = np.mgrid[ymin : ymax + 1, xmin : xmax + 1]
    outside = ~((xs >= 0) & (xs < m.size) & (ys >= 0) & (ys < m.size))
    cand = outside & (g != WALL)
    return int((g[cand] == TREE).sum()), int(cand.sum())


@pytest.mark.parametrize("domain", OPEN_FOREST_DOMAINS)
def test_tree_density_open_forest(domain):
    tot_t = tot_c = 0
    for seed in range(4):
        m = task(domain, seed, 200)
        t, c = tree_fraction_outside_box(m)
        assert c > 150_000
        assert abs(t / c - m.p_tree) < 0.01, (seed, t / c)
        tot_t, tot_c = tot_t + t, tot_c + c
    assert abs(tot_t / tot_c - 0.25) < 0.005


def test_tree_density_closed_forest_via_cell():
    """simple_forest's extent holds only the ring, so sample the plane through `cell`."""
    tot_t = tot_c = 0
    for seed in range(5):
        m = task("simple_forest", seed, 200)
        assert m.p_tree == 0.25
        t, _ = tree_fraction_outside_box(m)
        assert t == 0  # the extent is box + ring: no tree can be sensed
        for x in range(-40, 60):
            for y in range(-40, 60):
                if -1 <= x <= m.size and -1 <= y <= m.size:
                    continue
                tot_c += 1
                tot_t += m.cell(x, y) == TREE
    assert abs(tot_t / tot_c - 0.25) < 0.01


@pytest.mark.parametrize("domain", ALL_DOMAINS)
def test_no_trees_in_box_or_on_walls(domain):
    for seed in range(6):
        m = task(domain, seed, 50)
        g = m.grid
        xmin, ymin = m.extent[:2]
        sub = g[-1 - ymin : m.size + 1 - ymin, -1 - xmin : m.size + 1 - xmin]
        assert sub.shape == (m.size + 2, m.size + 2)
        assert np.array_equal(sub == WALL, m.box == 1)
        assert not (sub[1:-1, 1:-1] == TREE).any()
        if not m.forest:
            assert not (g == TREE).any()
        else:
            assert (g == TREE).any() == DOMAINS[domain].open


@pytest.mark.parametrize("domain", FOREST_DOMAINS)
def test_forest_goal(domain):
    goals = []
    for seed in range(60):
        m = task(domain, seed, 10)
        g = tuple(m.goal)
        assert in_box(*g) and g != (0, 0) and m.cell(*g) == FREE and box_cell(m, *g) == 0
        goals.append(g)
    assert len(set(goals)) >= 30
    if not domain.startswith("complex"):
        xs, ys = zip(*goals)
        assert 6.5 < np.mean(xs) < 12.5 and 6.5 < np.mean(ys) < 12.5  # roughly uniform over the box
        assert min(xs) <= 3 and max(xs) >= 16 and min(ys) <= 3 and max(ys) >= 16


def test_trees_differ_between_tasks():
    a, b = task("simple_open_forest", 0, 30), task("simple_open_forest", 1, 30)
    assert a.tree_key != b.tree_key
    assert not np.array_equal(a.grid, b.grid)


# --------------------------------------------------------------------------- extent


@pytest.mark.parametrize("domain", ALL_DOMAINS)
@pytest.mark.parametrize("max_steps", [1, 5, 19, 21, 60, 200])
def test_extent_covers_reachable_and_sensed_cells(domain, max_steps):
    m = task(domain, 2, max_steps)
    xmin, ymin, xmax, ymax = m.extent
    assert m.max_steps == max_steps
    # always box + ring
    assert xmin <= -1 and ymin <= -1 and xmax >= m.size and ymax >= m.size
    if DOMAINS[domain].open:
        r = max_steps + 1
        assert xmin <= -r and ymin <= -r and xmax >= r and ymax >= r
    else:
        assert m.extent == (-1, -1, m.size, m.size)


@pytest.mark.parametrize("domain", [d for d in ALL_DOMAINS if DOMAINS[d].open])
def test_extent_contains_bfs_reachable_cells(domain):
    """Every cell within max_steps moves of the start, and its 8 neighbours, is in the extent."""
    max_steps = 45
    m = task(domain, 1, max_steps)
    xmin, ymin, xmax, ymax = m.extent
    dist = {(0, 0): 0}
    q = deque([(0, 0)])
    while q:
        c = q.popleft()
        if dist[c] == max_steps:
            continue
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (c[0] + dx, c[1] + dy)
            if n not in dist and m.cell(*n) == FREE:
                dist[n] = dist[c] + 1
                q.append(n)
    assert min(x for x, _ in dist) < -10 or min(y for _, y in dist) < -10  # really left the box
    for x, y in dist:
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                assert xmin <= x + dx <= xmax and ymin <= y + dy <= ymax, (x, y)


# --------------------------------------------------------------------------- registry & errors


def test_registry():
    assert set(ALL_DOMAINS) >= {
        "simple",
        "complex",
        "simple_open",
        "complex_open",
        "simple_forest",
        "simple_open_forest",
        "complex_open_forest",
    }
    table = {
        "simple": (0, False, False),
        "complex": (80, False, False),
        "simple_open": (0, True, False),
        "complex_open": (80, True, False),
        "simple_forest": (0, False, True),
        "simple_open_forest": (0, True, True),
        "complex_open_forest": (80, True, True),
    }
    for name, (mc, op, fo) in table.items():
        d = get_domain(name)
        assert (d.min_complexity, d.open, d.forest) == (mc, op, fo), name
        assert d.size == 20 and d.n_walls == 5 and d.p_tree == 0.25
        assert d.n_sensors == (16 if fo else 10) and d.n_states == 2**d.n_sensors
        assert get_domain(d) is d
    with pytest.raises(UsageError) as e:
        get_domain("nope")
    msg = str(e.value)
    assert "nope" in msg
    for name in DOMAINS:
        assert name in msg
    with pytest.raises(UsageError):
        register_domain(Domain("simple"))


def test_bad_arguments():
    d = get_domain("simple")
    for bad in (-1, 1.5, "3", True, 2**63):
        with pytest.raises(UsageError):
            d.task(bad)
    for bad in (0, -5, 2.0):
        with pytest.raises(UsageError):
            d.task(0, max_steps=bad)
    with pytest.raises(UsageError):
        Domain("x", p_tree=1.5)
    with pytest.raises(UsageError):
        Domain("x", size=2)


def test_to_json_matches_maze():
    m = task("simple_open_forest", 4, 15)
    j = m.to_json()
    walls = {tuple(c) for c in j["walls"]}
    assert walls == {(x, y) for y in range(-1, m.size + 1) for x in range(-1, m.size + 1) if box_cell(m, x, y)}
    xmin, ymin, xmax, ymax = m.extent
    trees = {tuple(c) for c in j["trees"]}
    assert trees == {(x, y) for x in range(xmin, xmax + 1) for y in range(ymin, ymax + 1) if m.cell(x, y) == TREE}
    assert j["goal"] == list(m.goal) and j["start"] == [0, 0] and j["heading"] == "N"
    assert j["complexity"] == m.complexity and j["extent"] == list(m.extent)
