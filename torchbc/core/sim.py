"""A tensorized maze simulator: many (task × agent) episodes stepped at once (design §2).

Everything a maze fixes is precomputed once into a `World`: the sensor state of
every pose (cell × heading) of every task. A step is then a gather of the state,
the policy's action, and integer arithmetic on pose indices, for the whole
batch at once. Poses are `cell * 4 + heading` with `cell = row * W + col` over
the maze's extent, headings N=0, E=1, S=2, W=3.

The sensor bits, actions and headings are those of `torchbc.sensors`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch

from torchbc import kernels
from torchbc.errors import UsageError
from torchbc.maze.generate import FREE, TREE, WALL, Maze
from torchbc.sensors import (
    ACTION_FORWARD,
    ACTION_LEFT,
    ACTION_RIGHT,
    GOAL_BIT0,
    HEADING_VECTORS,
    N_ACTIONS,
    PAD_STATE,
    TREE_BIT0,
    WALL_BIT0,
)


def goal_slice(f: np.ndarray, l: np.ndarray) -> np.ndarray:
    """Which goal slice (0 front, 1 right, 2 back, 3 left) holds a goal at (forward f, left l).

    Exact integer form of design §2's half-open angle intervals; -1 on the goal.
    """
    out = np.full(np.broadcast(f, l).shape, -1, dtype=np.int64)
    out[(f > 0) & (-f <= l) & (l < f)] = 0
    out[(l < 0) & (l <= f) & (f < -l)] = 1
    out[(f < 0) & (f < l) & (l <= -f)] = 2
    out[(l > 0) & (-l < f) & (f <= l)] = 3
    return out


def sense_table(maze: Maze) -> np.ndarray:
    """int32 [H, W, 4]: the sensor state at every cell of the extent for each heading.

    The goal slices follow `maze.goal_frame`: centred on the heading
    (egocentric) or on north whatever the heading (compass).
    """
    g = maze.grid
    h, w = g.shape
    pad = np.zeros((h + 2, w + 2), dtype=np.uint8)
    pad[1:-1, 1:-1] = g
    xmin, ymin = maze.extent[:2]
    ys, xs = np.mgrid[ymin : ymin + h, xmin : xmin + w]
    gx, gy = maze.goal
    out = np.zeros((h, w, 4), dtype=np.int32)
    compass = maze.goal_frame == "compass"
    for hd, (dx, dy) in enumerate(HEADING_VECTORS):
        lx, ly = -dy, dx
        offsets = ((lx, ly), (dx + lx, dy + ly), (dx, dy), (dx - lx, dy - ly), (-lx, -ly), (-dx, -dy))
        state = np.zeros((h, w), dtype=np.int32)
        for i, (ox, oy) in enumerate(offsets):
            nb = pad[1 + oy : 1 + oy + h, 1 + ox : 1 + ox + w]
            state |= (nb == WALL).astype(np.int32) << (WALL_BIT0 + i)
            state |= (nb == TREE).astype(np.int32) << (TREE_BIT0 + i)
        vx, vy = gx - xs, gy - ys
        fx, fy = HEADING_VECTORS[0] if compass else (dx, dy)  # compass: the slices of a north-facing agent
        f = vx * fx + vy * fy
        l = vx * -fy + vy * fx
        sl = goal_slice(f, l)
        state |= np.where(sl >= 0, 1 << (GOAL_BIT0 + np.maximum(sl, 0)), 0).astype(np.int32)
        out[:, :, hd] = state
    return out


def transition_table(maze: Maze) -> np.ndarray:
    """int32 [H, W, 4, 3]: the task-local pose reached from each pose by each action.

    Turning changes the heading; forward moves one cell unless the cell ahead is
    a wall or tree (or outside the extent, which no episode reaches). The goal is
    absorbing: an agent standing on it never moves again.
    """
    g = maze.grid
    h, w = g.shape
    cell = np.arange(h * w, dtype=np.int64).reshape(h, w)
    out = np.empty((h, w, 4, N_ACTIONS), dtype=np.int64)
    for hd, (dx, dy) in enumerate(HEADING_VECTORS):
        out[:, :, hd, ACTION_LEFT] = cell * 4 + (hd - 1) % 4
        out[:, :, hd, ACTION_RIGHT] = cell * 4 + (hd + 1) % 4
        free_ahead = np.zeros((h, w), dtype=bool)
        ys, xs = slice(max(0, -dy), h - max(0, dy)), slice(max(0, -dx), w - max(0, dx))
        ahead = g[max(0, dy) : h + min(0, dy), max(0, dx) : w + min(0, dx)]
        free_ahead[ys, xs] = ahead == 0
        out[:, :, hd, ACTION_FORWARD] = np.where(free_ahead, (cell + dy * w + dx) * 4 + hd, cell * 4 + hd)
    xmin, ymin = maze.extent[:2]
    gx, gy = maze.goal[0] - xmin, maze.goal[1] - ymin
    out[gy, gx] = (gy * w + gx) * 4 + np.arange(4)[:, None]
    return out.astype(np.int32)


@dataclass(frozen=True, eq=False)
class World:
    """The fixed tensors for a batch of tasks that share one extent.

    Attributes:
        sense: int32 [T * H * W * 4], the sensor state of each (task, pose);
            -1 at the goal, where an episode has ended.
        step: int32 [T * H * W * 4 * 3], the global pose reached from each
            (task, pose) by each action; the goal's poses lead to themselves.
        goal_cell: int64 [T], the goal's cell index within its task.
        start_pose: int64 [T], the start pose index within its task.
        origin: (xmin, ymin) of the shared extent; height, width: its shape.
        n_sensors: 10, or 16 with tree sensors.
        mazes: the tasks, in order.
        state_sets: per task, the sorted sensor states an episode can sense: those
            at the free cells, the goal cell excluded (an agent there senses -1).
    """

    sense: torch.Tensor
    step: torch.Tensor
    goal_cell: torch.Tensor
    start_pose: torch.Tensor
    origin: tuple[int, int]
    height: int
    width: int
    n_sensors: int
    mazes: tuple[Maze, ...]
    state_sets: tuple[np.ndarray, ...]
    _state_cache: dict = field(default_factory=dict, repr=False)  # the last task_states answer only

    @property
    def n_tasks(self) -> int:
        return len(self.mazes)

    @property
    def poses_per_task(self) -> int:
        return self.height * self.width * 4

    @property
    def device(self) -> torch.device:
        return self.sense.device

    @property
    def n_states(self) -> int:
        return 1 << self.n_sensors

    @classmethod
    def from_mazes(cls, mazes: Sequence[Maze], device: "str | torch.device" = "cpu") -> "World":
        """Precompute the sensor tables of `mazes` (all of one extent) on `device`."""
        if len(mazes) == 0:
            raise UsageError("World.from_mazes needs at least one maze")
        extents = {m.extent for m in mazes}
        if len(extents) > 1:
            raise UsageError(f"mazes in one World must share one extent, got {sorted(extents)}")
        n_sensors = max(m.n_sensors for m in mazes)
        xmin, ymin, xmax, ymax = mazes[0].extent
        h, w = ymax - ymin + 1, xmax - xmin + 1
        goal = [(m.goal[1] - ymin) * w + (m.goal[0] - xmin) for m in mazes]
        ppt = h * w * 4
        if len(mazes) * ppt * 3 >= (1 << 31) - 1:
            raise UsageError(f"{len(mazes)} mazes of extent {h}x{w} are too many for one World; split the batch")
        sense = np.empty((len(mazes), ppt), dtype=np.int32)
        state_sets = []
        step = np.empty((len(mazes), ppt * 3), dtype=np.int32)
        fast = kernels.enabled()
        for i, m in enumerate(mazes):
            if fast:  # the same tables in one compiled pass
                seen = np.zeros(1 << 16, dtype=np.bool_)
                gx, gy = m.goal
                compass = m.goal_frame == "compass"
                kernels.world_tables(m.grid, xmin, ymin, gx, gy, compass, i * ppt, WALL, TREE, sense[i], step[i], seen)
                state_sets.append(np.flatnonzero(seen).astype(np.int32))
                continue
            sense[i] = sense_table(m).reshape(-1)
            sense[i, goal[i] * 4 : goal[i] * 4 + 4] = PAD_STATE
            free = np.repeat(m.grid.reshape(-1) == FREE, 4)  # poses are cell * 4 + heading
            state_sets.append(np.unique(sense[i][free & (sense[i] >= 0)]).astype(np.int32))
            step[i] = transition_table(m).reshape(-1) + i * ppt
        sense, step = sense.reshape(-1), step.reshape(-1)
        start = [((m.start[1] - ymin) * w + (m.start[0] - xmin)) * 4 + m.heading for m in mazes]
        dev = torch.device(device)
        return cls(
            sense=torch.from_numpy(sense).to(dev),
            step=torch.from_numpy(step).to(dev),
            goal_cell=torch.tensor(goal, dtype=torch.int64, device=dev),
            start_pose=torch.tensor(start, dtype=torch.int64, device=dev),
            origin=(xmin, ymin),
            height=h,
            width=w,
            n_sensors=n_sensors,
            mazes=tuple(mazes),
            state_sets=tuple(state_sets),
        )

    def task_states(self, tasks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The sensor states that occur at free cells of each task, and their local indices.

        Returns (states int32 [U, S] sorted, -1 padded; lut int64 [U, n_states],
        the local index of each state, 0 for states that never occur).
        """
        key = tuple(int(t) for t in tasks.tolist())
        cached = self._state_cache.get(key)
        if cached is not None:
            return cached
        sets = [self.state_sets[t] for t in key]
        s_max = max(1, max(len(s) for s in sets))
        states = torch.full((len(sets), s_max), -1, dtype=torch.int32)
        lut = torch.zeros((len(sets), self.n_states), dtype=torch.int64)
        for i, s in enumerate(sets):
            st = torch.from_numpy(s)
            states[i, : len(s)] = st
            lut[i, st.to(torch.int64)] = torch.arange(len(s))
        out = (states.to(self.device), lut.to(self.device))
        self._state_cache.clear()  # one entry: a search asks for the same live runs generation after generation
        self._state_cache[key] = out
        return out

    def pose_xy(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(x, y, heading) of task-local pose indices."""
        cell = pose // 4
        return cell % self.width + self.origin[0], cell // self.width + self.origin[1], pose % 4


class Policy(Protocol):
    """Maps the sensor states of the listed agents to actions (0 left, 1 right, 2 forward).

    `agents` are indices into the batch, so a policy can look up per-agent
    parameters even when finished agents have been dropped from the batch.
    An agent that has reached the goal may still be asked for a few steps, with
    state -1; its action is ignored, but the policy must not fail on it.
    """

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor: ...


class TablePolicy:
    """A state → action lookup table per agent: `table[agent, state]`.

    table: integer [B, n_states] with values in {0, 1, 2}.
    """

    def __init__(self, table: torch.Tensor) -> None:
        if table.ndim != 2:
            raise UsageError(f"TablePolicy needs a [B, n_states] table, got shape {tuple(table.shape)}")
        self.table = table
        self.flat = table.reshape(-1).to(torch.int32)
        self.n_states = table.shape[1]

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        return self.flat[agents.to(torch.int64) * self.n_states + states.to(torch.int64)]


@dataclass(frozen=True, eq=False)
class Episodes:
    """What a batch of episodes recorded (design §2).

    Attributes:
        states: int32 [B, max_steps], the sensor state before each action; -1 after the end.
        actions: int8 [B, max_steps], the action taken; 3 (padding) after the end.
        length: int64 [B], steps taken.
        final_xy: int64 [B, 2], the final cell.
        final_heading: int64 [B].
        success: bool [B], reached the goal.
        success_step: int64 [B], steps taken when the goal was reached; -1 if never.
        task: int64 [B], which task of the World each episode ran in.
    """

    states: torch.Tensor
    actions: torch.Tensor
    length: torch.Tensor
    final_xy: torch.Tensor
    final_heading: torch.Tensor
    success: torch.Tensor
    success_step: torch.Tensor
    task: torch.Tensor

    def fitness(self, world: World) -> torch.Tensor:
        """float32 [B]: minus the Euclidean distance from the final cell to the goal (0 on success).

        The distance is `sqrt(dx·dx + dy·dy)` of the integer offsets: the sum is exact (int64), its
        float64 square root is correctly rounded, and so is its rounding to float32 (53 ≥ 2·24 + 2 bits):
        the float32 nearest the true distance, on every CPU and device.
        """
        goals = torch.tensor([m.goal for m in world.mazes], dtype=torch.int64, device=self.final_xy.device)
        off = self.final_xy.to(torch.int64) - goals[self.task]
        dx, dy = off[:, 0], off[:, 1]
        d = (dx * dx + dy * dy).to(torch.float64).sqrt().to(torch.float32)
        return torch.where(self.success, torch.zeros_like(d), -d)
