"""What the Gymnasium environments know about a task, computed once and cached.

A task is (domain, task seed) and fixes the maze (design §1.7). For stepping,
an environment needs the maze's sensor states at every pose of its extent:
`torchbc.core.sim.sense_table`, the table the simulator's `World` is built
from, kept here *raw* (on the goal cell the wall and tree bits and no goal bit,
where `World.sense` holds the pad state -1). Dynamics need nothing more: a
forward move happens iff the front wall and tree bits of the current state are
0 (design §2.1, `torchbc.sensors.front_blocked`), turns change the heading,
and the episode ends on the goal.

Building a table costs about a millisecond for a closed maze and ~100 ms for
an open one (403 x 403 cells), and drawing a `complex` maze ~3 ms, so tables
are kept in a process-wide least-recently-used cache (`TASK_CACHE`, bounded in
bytes): envs that draw from a small pool of task seeds pay for each task once.
"""

from __future__ import annotations

import operator
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from torchbc.core.sim import sense_table
from torchbc.errors import UsageError, check_int_range
from torchbc.experiment.tasks import TRAIN
from torchbc.maze.domains import Domain
from torchbc.maze.generate import Maze

MAX_SEED = (1 << 63) - 1
MAX_STEPS_LIMIT = 1000
"""Longest episode the envs accept: an open maze's table grows as (2·max_steps + 3)² poses·4."""


@dataclass(frozen=True, eq=False)
class TaskTable:
    """One task, ready to step: its maze and raw sensor table.

    Attributes:
        maze: the `Maze` (`get_domain(d).task(seed, max_steps)`).
        sense: int32 [H * W * 4], read-only: the sensor state of pose
            `(row * W + col) * 4 + heading`, row = y - ymin, col = x - xmin
            (the layout of `World`). Raw on the goal (see the module doc).
        sense_t: the same memory as a CPU torch tensor (never written).
    """

    maze: Maze
    sense: np.ndarray
    sense_t: torch.Tensor

    @property
    def origin(self) -> tuple[int, int]:
        return self.maze.extent[0], self.maze.extent[1]

    @property
    def width(self) -> int:
        return self.maze.extent[2] - self.maze.extent[0] + 1

    @property
    def nbytes(self) -> int:
        grid = self.maze.__dict__.get("grid")  # the cached grid, if it was built
        return self.sense.nbytes + (grid.nbytes if grid is not None else 0) + self.maze.box.nbytes

    def pose_index(self, x: int, y: int, heading: int) -> int:
        """Index into `sense` of the pose (x, y, heading)."""
        return ((y - self.origin[1]) * self.width + (x - self.origin[0])) * 4 + heading


class TaskCache:
    """A least-recently-used cache of `TaskTable`s keyed by (domain, task seed, max_steps), at most `max_bytes`.

    The key is the `Domain` itself (a frozen dataclass), not its name, so a
    domain re-registered with other settings never reads a stale table.
    """

    def __init__(self, max_bytes: int = 256 << 20) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple, TaskTable] = OrderedDict()
        self._bytes = 0
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def get(self, domain: Domain, seed: int, max_steps: int) -> TaskTable:
        key = (domain, seed, max_steps)
        table = self._items.get(key)
        if table is not None:
            self._items.move_to_end(key)
            self.hits += 1
            return table
        self.misses += 1
        maze = domain.task(seed, max_steps=max_steps)
        arr = np.ascontiguousarray(sense_table(maze).reshape(-1), dtype=np.int32)
        table = TaskTable(maze=maze, sense=arr, sense_t=torch.from_numpy(arr))
        arr.setflags(write=False)
        self._items[key] = table
        self._bytes += table.nbytes
        while self._bytes > self.max_bytes and len(self._items) > 1:
            _, old = self._items.popitem(last=False)
            self._bytes -= old.nbytes
        return table

    def clear(self) -> None:
        self._items.clear()
        self._bytes = 0


TASK_CACHE = TaskCache()
"""The cache every torchbc env reads tables through; set `TASK_CACHE.max_bytes` to change its bound."""


def task_table(domain: Domain, seed: int, max_steps: int) -> TaskTable:
    """The (cached) `TaskTable` of `domain`'s task `seed` for episodes of `max_steps` steps."""
    return TASK_CACHE.get(domain, seed, max_steps)


def preload(domain: Domain, seeds: Sequence[int], max_steps: int = 200) -> None:
    """Build the tables of `seeds` now (e.g. before timing), so later resets onto them are cache hits."""
    for s in seeds:
        task_table(domain, as_seed("task seed", s), max_steps)


def as_seed(name: str, value: object) -> int:
    """`value` as a task seed (an int in [0, 2**63 - 1], NumPy integers accepted), else a `UsageError`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise UsageError(f"{name} must be an integer in 0 to {MAX_SEED}, got {value!r}")
    return check_int_range(name, operator.index(value), 0, MAX_SEED)


def seed_pool(task_seeds: "Sequence[int] | range | None") -> "range | tuple[int, ...]":
    """The task seeds an env draws from at a reset without `options["task_seed"]`.

    None gives torchbc's training range (`torchbc.experiment.tasks.TRAIN`, seeds
    0 to 999,999), so the held-out test range stays unseen. A `range` is kept as
    it is; any other sequence is copied into a tuple of checked ints.
    """
    if task_seeds is None:
        return range(TRAIN.start, TRAIN.stop)
    if isinstance(task_seeds, (str, bytes)) or not isinstance(task_seeds, (Sequence, np.ndarray)):
        raise UsageError(f"task_seeds must be a range or a sequence of task seeds, got {task_seeds!r}")
    if len(task_seeds) == 0:
        raise UsageError("task_seeds is empty; give at least one task seed")
    if isinstance(task_seeds, range):
        lo, hi = min(task_seeds[0], task_seeds[-1]), max(task_seeds[0], task_seeds[-1])
        as_seed("task_seeds' smallest seed", lo)
        as_seed("task_seeds' largest seed", hi)
        return task_seeds
    return tuple(as_seed("task_seeds entry", s) for s in task_seeds)


def draw_task_seed(rng: np.random.Generator, pool: "range | tuple[int, ...]") -> int:
    """A task seed drawn uniformly from `pool` with `rng` (one `integers` draw): the rule every torchbc env uses."""
    return int(pool[int(rng.integers(len(pool)))])


def check_max_steps(max_steps: object) -> int:
    """`max_steps` if it is an int in 1 to `MAX_STEPS_LIMIT`, else a `UsageError`."""
    if isinstance(max_steps, np.integer):
        max_steps = int(max_steps)
    return check_int_range("max_steps", max_steps, 1, MAX_STEPS_LIMIT)  # type: ignore[arg-type]


_BITS: dict[int, np.ndarray] = {}


def state_bits(n_sensors: int) -> np.ndarray:
    """int8 [2**n_sensors, n_sensors], read-only: row s holds the bits of sensor state s, bit 0 first."""
    if n_sensors not in _BITS:
        s = np.arange(1 << n_sensors, dtype=np.int64)[:, None]
        bits = ((s >> np.arange(n_sensors)) & 1).astype(np.int8)
        bits.setflags(write=False)
        _BITS[n_sensors] = bits
    return _BITS[n_sensors]
