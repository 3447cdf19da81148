"""Maze generation by recursive division with thick walls (design §1).

Coordinates: x to the east, y to the north; the box is 0 <= x, y < size, closed by
a ring of wall cells. `Maze.box` holds box and ring as a (size+2)² array indexed
[y + 1, x + 1]. Trees (forest domains) are a hash of (task key, x, y), so any
window of the unbounded forest can be materialised consistently.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol

import numpy as np

from torchbc import kernels
from torchbc.errors import UsageError, check_int_range
from torchbc.rng import SplitMix64, bernoulli_cells, stable_key
from torchbc.sensors import n_sensors


class DomainSpec(Protocol):
    """What generation reads of a domain (`torchbc.maze.domains.Domain`, which sits above this module)."""

    name: str
    min_complexity: int
    open: bool
    forest: bool
    p_tree: float
    size: int
    n_walls: int
    max_attempts: int
    goal_frame: str


FREE, WALL, TREE = 0, 1, 2
START = (0, 0)
START_HEADING = 0  # north


@dataclass(frozen=True, eq=False)
class Maze:
    """One task: a maze, its goal and (in forests) its trees.

    Attributes:
        domain, seed: what the maze was drawn from; together they fix it.
        size: side of the box.
        box: uint8 [size+2, size+2], 1 where a wall cell is (box and ring),
            indexed [y + 1, x + 1].
        goal: goal cell (x, y).
        complexity: moves on a shortest start→goal path (BFS).
        forest, p_tree, tree_key: tree field parameters.
        extent: (xmin, ymin, xmax, ymax), inclusive: the region materialised by
            `grid`, covering every cell an agent can reach or sense in an
            episode of `max_steps` steps.
        start_chamber: (x0, y0, x1, y1) of the leaf chamber holding the start.
        attempt: index of the accepted draw in the rejection sampler.
        goal_frame: "egocentric" or "compass" goal sensors (the domain's; it
            changes what the agent senses, never the maze).
    """

    domain: str
    seed: int
    size: int
    box: np.ndarray
    goal: tuple[int, int]
    complexity: int
    forest: bool
    p_tree: float
    tree_key: int
    extent: tuple[int, int, int, int]
    max_steps: int
    start_chamber: tuple[int, int, int, int]
    attempt: int = 0
    start: tuple[int, int] = START
    heading: int = START_HEADING
    internal_walls: tuple = field(default=(), repr=False)
    goal_frame: str = "egocentric"

    @property
    def n_sensors(self) -> int:
        return n_sensors(self.forest)

    @cached_property
    def grid(self) -> np.ndarray:
        """uint8 [H, W] over `extent`, row y - ymin, column x - xmin: 0 free, 1 wall, 2 tree."""
        xmin, ymin, xmax, ymax = self.extent
        h, w = ymax - ymin + 1, xmax - xmin + 1
        g = np.zeros((h, w), dtype=np.uint8)
        if self.forest:
            ys, xs = np.mgrid[ymin : ymax + 1, xmin : xmax + 1]
            g[bernoulli_cells(self.tree_key, xs, ys, self.p_tree)] = TREE
        # Box and ring overwrite trees: no tree inside the box or on a wall.
        bx0, by0 = -1 - xmin, -1 - ymin
        n = self.size + 2
        sub = g[by0 : by0 + n, bx0 : bx0 + n]
        inside = np.zeros((n, n), dtype=bool)
        inside[1:-1, 1:-1] = True
        sub[inside] = FREE
        sub[self.box == 1] = WALL
        g.setflags(write=False)
        return g

    def cell(self, x: int, y: int) -> int:
        """FREE, WALL or TREE for any cell of the plane (not limited to `extent`)."""
        if -1 <= x <= self.size and -1 <= y <= self.size:
            if self.box[y + 1, x + 1]:
                return WALL
            if 0 <= x < self.size and 0 <= y < self.size:
                return FREE
        if self.forest and bool(bernoulli_cells(self.tree_key, np.array(x), np.array(y), self.p_tree)):
            return TREE
        return FREE

    def wall_cells(self) -> list[list[int]]:
        """Every wall cell [x, y] (internal walls and the remaining ring), sorted."""
        ys, xs = np.nonzero(self.box)
        return sorted([int(x) - 1, int(y) - 1] for x, y in zip(xs, ys))

    def tree_cells(self) -> list[list[int]]:
        """Every tree cell [x, y] inside `extent`, sorted."""
        ys, xs = np.nonzero(self.grid == TREE)
        xmin, ymin = self.extent[:2]
        return sorted([int(x) + xmin, int(y) + ymin] for x, y in zip(xs, ys))

    def to_json(self) -> dict:
        """The export object of `torchbc maze export`."""
        return {
            "domain": self.domain,
            "seed": self.seed,
            "walls": self.wall_cells(),
            "trees": self.tree_cells(),
            "extent": list(self.extent),
            "start": list(self.start),
            "heading": "NESW"[self.heading],
            "goal": list(self.goal),
            "complexity": self.complexity,
        }


class _Chamber:
    """A rectangle of free cells, inclusive bounds; split into two children or a leaf."""

    __slots__ = ("x0", "y0", "x1", "y1", "children")

    def __init__(self, x0: int, y0: int, x1: int, y1: int) -> None:
        self.x0, self.y0, self.x1, self.y1 = x0, y0, x1, y1
        self.children: tuple[_Chamber, _Chamber] | None = None

    def leaves(self) -> "list[_Chamber]":
        if self.children is None:
            return [self]
        return self.children[0].leaves() + self.children[1].leaves()


def _wall_positions(ch: _Chamber, horizontal: bool, doors: set[tuple[int, int]]) -> list[int]:
    """Rows (horizontal) or columns (vertical) where a wall across `ch` may stand.

    The wall must leave a cell on each side, and must not cover a cell next to an
    earlier wall's door (which would close that door). Every cell next to a
    chamber cell is a chamber cell or a boundary cell, and each side of a chamber
    lies on one earlier wall, so only the two cells beyond the new wall's ends
    can be such doors.
    """
    if horizontal:
        return [r for r in range(ch.y0 + 1, ch.y1) if (ch.x0 - 1, r) not in doors and (ch.x1 + 1, r) not in doors]
    return [c for c in range(ch.x0 + 1, ch.x1) if (c, ch.y0 - 1) not in doors and (c, ch.y1 + 1) not in doors]


def _split(ch: _Chamber, rng: SplitMix64, doors: set, walls: list) -> bool:
    """Walk down to a random leaf and split it; on failure try the sibling (as in the reference)."""
    if ch.children is not None:
        first = 0 if rng.coin() else 1
        return _split(ch.children[first], rng, doors, walls) or _split(ch.children[1 - first], rng, doors, walls)
    horizontal = rng.coin()
    for orient in (horizontal, not horizontal):
        positions = _wall_positions(ch, orient, doors)
        if not positions:
            continue
        p = positions[rng.below(len(positions))]
        if orient:
            door = (ch.x0 + rng.below(ch.x1 - ch.x0 + 1), p)
            ch.children = (_Chamber(ch.x0, ch.y0, ch.x1, p - 1), _Chamber(ch.x0, p + 1, ch.x1, ch.y1))
            walls.append((True, p, ch.x0, ch.x1, door))
        else:
            door = (p, ch.y0 + rng.below(ch.y1 - ch.y0 + 1))
            ch.children = (_Chamber(ch.x0, ch.y0, p - 1, ch.y1), _Chamber(p + 1, ch.y0, ch.x1, ch.y1))
            walls.append((False, p, ch.y0, ch.y1, door))
        doors.add(door)
        return True
    return False


def _is_wall(walls: list, x: int, y: int) -> bool:
    for horizontal, p, lo, hi, door in walls:
        if (x, y) == door:
            continue
        if (horizontal and y == p and lo <= x <= hi) or (not horizontal and x == p and lo <= y <= hi):
            return True
    return False


def _room_of(leaves: "list[_Chamber]", x: int, y: int) -> int:
    return next(i for i, c in enumerate(leaves) if c.x0 <= x <= c.x1 and c.y0 <= y <= c.y1)


def _tree_path_length(leaves: "list[_Chamber]", walls: list, start: tuple, goal: tuple) -> int:
    """Shortest path length through a recursive-division maze, without a cell-level BFS.

    Rooms (leaf chambers) and doors form a tree, so the route's rooms and doors
    are unique; inside a rectangular room the shortest way between two cells on or
    next to its boundary is their Manhattan distance (no two doors share a side).
    Tests check this against `shortest_path_length` on many mazes.
    """
    adj: dict[int, list[tuple[int, tuple]]] = {i: [] for i in range(len(leaves))}
    for horizontal, _, _, _, (dx, dy) in walls:
        a, b = ((dx, dy - 1), (dx, dy + 1)) if horizontal else ((dx - 1, dy), (dx + 1, dy))
        ra, rb = _room_of(leaves, *a), _room_of(leaves, *b)
        adj[ra].append((rb, (dx, dy)))
        adj[rb].append((ra, (dx, dy)))

    def room(pt: tuple) -> int:
        for horizontal, _, _, _, door in walls:  # a door cell counts as part of a room beside it
            if pt == door:
                return _room_of(leaves, pt[0], pt[1] - 1) if horizontal else _room_of(leaves, pt[0] - 1, pt[1])
        return _room_of(leaves, *pt)

    src, dst = room(start), room(goal)
    back: dict[int, tuple] = {src: (None, None)}
    queue = deque([src])
    while queue:
        r = queue.popleft()
        for nb, door in adj[r]:
            if nb not in back:
                back[nb] = (r, door)
                queue.append(nb)
    if dst not in back:
        return -1
    points = [goal]
    r = dst
    while r != src:
        r, door = back[r]
        points.append(door)
    points.append(start)
    return sum(abs(p[0] - q[0]) + abs(p[1] - q[1]) for p, q in zip(points, points[1:]))


def shortest_path_length(box: np.ndarray, size: int, start: tuple[int, int], goal: tuple[int, int]) -> int:
    """Moves on a shortest 4-connected path through free box cells, or -1 if none."""
    if start == goal:
        return 0
    dist = {start: 0}
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        d = dist[(x, y)] + 1
        for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if 0 <= nx < size and 0 <= ny < size and not box[ny + 1, nx + 1] and (nx, ny) not in dist:
                if (nx, ny) == goal:
                    return d
                dist[(nx, ny)] = d
                queue.append((nx, ny))
    return -1


def maze_extent(size: int, open_: bool, max_steps: int) -> tuple[int, int, int, int]:
    """Region an agent can reach or sense in `max_steps` steps from the start.

    A closed maze never lets the agent past the ring. In an open maze each
    forward move changes |x| + |y| by one, so positions stay within max_steps of
    the start in both axes; sensing reaches one cell further.
    """
    if not open_:
        return (-1, -1, size, size)
    r = max(max_steps + 1, size)
    return (-r, -r, r, r)


def _draw(domain: DomainSpec, seed: int, attempt: int) -> tuple:
    """One unfiltered draw: (walls, leaves, goal, complexity)."""
    rng = SplitMix64(stable_key("torchbc-maze-v1", domain.name, seed, attempt))
    n = domain.size
    root = _Chamber(0, 0, n - 1, n - 1)
    doors: set[tuple[int, int]] = set()
    walls: list = []
    for _ in range(domain.n_walls):
        if not _split(root, rng, doors, walls):
            break
    leaves = root.leaves()
    if domain.forest:
        while True:  # uniform over free box cells other than the start
            goal = (rng.below(n), rng.below(n))
            if goal != START and not _is_wall(walls, *goal):
                break
    else:
        goal = (n - 1, n - 1)
    return walls, leaves, goal, _tree_path_length(leaves, walls, START, goal)


def _build_box(domain: DomainSpec, walls: list, start_chamber: _Chamber) -> np.ndarray:
    n = domain.size
    box = np.zeros((n + 2, n + 2), dtype=np.uint8)
    box[0, :] = box[-1, :] = box[:, 0] = box[:, -1] = 1
    for horizontal, p, lo, hi, door in walls:
        if horizontal:
            box[p + 1, lo + 1 : hi + 2] = 1
        else:
            box[lo + 1 : hi + 2, p + 1] = 1
        box[door[1] + 1, door[0] + 1] = 0
    if domain.open:
        c = start_chamber
        box[0, 0 : c.x1 + 2] = 0  # ring row y = -1 from the corner to under the chamber's east edge
        box[0 : c.y1 + 2, 0] = 0  # ring column x = -1 from the corner to beside its north edge
    return box


def generate_maze(domain: DomainSpec, seed: int, max_steps: int = 200) -> Maze:
    """Draw the task of `domain` for `seed` (rejection-sampled to `domain.min_complexity`)."""
    check_int_range("seed", seed, 0, (1 << 63) - 1)
    check_int_range("max_steps", max_steps, 1, 100_000)
    fast = domain.min_complexity > 0 and kernels.enabled()
    for attempt in range(domain.max_attempts):
        if fast:  # most draws are rejected: their complexity from a compiled copy of _draw
            key = stable_key("torchbc-maze-v1", domain.name, seed, attempt)
            quick = kernels.maze_complexity(np.uint64(key), domain.size, domain.n_walls, domain.forest)
            if quick < domain.min_complexity:  # > 0 here, so this also rejects -1 (no path)
                continue
        walls, leaves, goal, complexity = _draw(domain, seed, attempt)
        if fast and complexity != quick:  # pragma: no cover - tests compare the two on every domain
            raise RuntimeError(
                f"maze {domain.name} seed {seed} attempt {attempt}: compiled complexity {quick} != {complexity}"
            )
        if complexity < 0 or complexity < domain.min_complexity:
            continue
        start_chamber = leaves[_room_of(leaves, *START)]
        box = _build_box(domain, walls, start_chamber)
        box.setflags(write=False)
        return Maze(
            domain=domain.name,
            seed=seed,
            size=domain.size,
            box=box,
            goal=goal,
            complexity=complexity,
            forest=domain.forest,
            p_tree=domain.p_tree,
            tree_key=stable_key("torchbc-trees-v1", domain.name, seed, attempt),
            extent=maze_extent(domain.size, domain.open, max_steps),
            max_steps=max_steps,
            start_chamber=(start_chamber.x0, start_chamber.y0, start_chamber.x1, start_chamber.y1),
            attempt=attempt,
            internal_walls=tuple(walls),
            goal_frame=domain.goal_frame,
        )
    raise UsageError(
        f"domain {domain.name!r}: no maze with complexity >= {domain.min_complexity} "
        f"for seed {seed} in {domain.max_attempts} attempts"
    )
