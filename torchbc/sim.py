"""A tensorized maze simulator: many (task × agent) episodes stepped at once (SPEC §2).

Everything a maze fixes is precomputed once into a `World`: the sensor state of
every pose (cell × heading) of every task. A step is then a gather of the state,
the policy's action, and integer arithmetic on pose indices, for the whole
batch at once. Poses are `cell * 4 + heading` with `cell = row * W + col` over
the maze's extent, headings N=0, E=1, S=2, W=3.

Sensor state bits (bit 0 first): walls left, front-left, front, front-right,
right, back (0-5); goal front, right, back, left (6-9); trees as walls (10-15).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np
import torch

from .errors import UsageError
from .maze.domains import ACTION_FORWARD, ACTION_LEFT, ACTION_RIGHT, HEADING_VECTORS
from .maze.generate import TREE, WALL, Maze

PAD_ACTION = 3  # recorded after an episode ends
PAD_STATE = -1


def goal_slice(f: np.ndarray, l: np.ndarray) -> np.ndarray:
    """Which goal slice (0 front, 1 right, 2 back, 3 left) holds a goal at (forward f, left l).

    Exact integer form of SPEC §2's half-open angle intervals; -1 on the goal.
    """
    out = np.full(np.broadcast(f, l).shape, -1, dtype=np.int64)
    out[(f > 0) & (-f <= l) & (l < f)] = 0
    out[(l < 0) & (l <= f) & (f < -l)] = 1
    out[(f < 0) & (f < l) & (l <= -f)] = 2
    out[(l > 0) & (-l < f) & (f <= l)] = 3
    return out


def sense_table(maze: Maze) -> np.ndarray:
    """int32 [H, W, 4]: the sensor state at every cell of the extent for each heading."""
    g = maze.grid
    h, w = g.shape
    pad = np.zeros((h + 2, w + 2), dtype=np.uint8)
    pad[1:-1, 1:-1] = g
    xmin, ymin = maze.extent[:2]
    ys, xs = np.mgrid[ymin : ymin + h, xmin : xmin + w]
    gx, gy = maze.goal
    out = np.zeros((h, w, 4), dtype=np.int32)
    for hd, (dx, dy) in enumerate(HEADING_VECTORS):
        lx, ly = -dy, dx
        offsets = ((lx, ly), (dx + lx, dy + ly), (dx, dy), (dx - lx, dy - ly), (-lx, -ly), (-dx, -dy))
        state = np.zeros((h, w), dtype=np.int32)
        for i, (ox, oy) in enumerate(offsets):
            nb = pad[1 + oy : 1 + oy + h, 1 + ox : 1 + ox + w]
            state |= (nb == WALL).astype(np.int32) << i
            state |= (nb == TREE).astype(np.int32) << (10 + i)
        vx, vy = gx - xs, gy - ys
        f = vx * dx + vy * dy
        l = vx * lx + vy * ly
        sl = goal_slice(f, l)
        state |= np.where(sl >= 0, 1 << (6 + np.maximum(sl, 0)), 0).astype(np.int32)
        out[:, :, hd] = state
    return out


@dataclass(frozen=True, eq=False)
class World:
    """The fixed tensors for a batch of tasks that share one extent.

    Attributes:
        sense: int32 [T * H * W * 4], the sensor state of each (task, pose).
        goal_cell: int64 [T], the goal's cell index within its task.
        start_pose: int64 [T], the start pose index within its task.
        origin: (xmin, ymin) of the shared extent; height, width: its shape.
        n_sensors: 10, or 16 with tree sensors.
        mazes: the tasks, in order.
    """

    sense: torch.Tensor
    goal_cell: torch.Tensor
    start_pose: torch.Tensor
    origin: tuple[int, int]
    height: int
    width: int
    n_sensors: int
    mazes: tuple[Maze, ...]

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
        sense = np.stack([sense_table(m) for m in mazes]).reshape(-1)
        goal = [(m.goal[1] - ymin) * w + (m.goal[0] - xmin) for m in mazes]
        start = [((m.start[1] - ymin) * w + (m.start[0] - xmin)) * 4 + m.heading for m in mazes]
        dev = torch.device(device)
        return cls(
            sense=torch.from_numpy(sense).to(dev),
            goal_cell=torch.tensor(goal, dtype=torch.int64, device=dev),
            start_pose=torch.tensor(start, dtype=torch.int64, device=dev),
            origin=(xmin, ymin),
            height=h,
            width=w,
            n_sensors=n_sensors,
            mazes=tuple(mazes),
        )

    def pose_xy(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(x, y, heading) of task-local pose indices."""
        cell = pose // 4
        return cell % self.width + self.origin[0], cell // self.width + self.origin[1], pose % 4


class Policy(Protocol):
    """Maps the sensor states of the listed agents to actions (0 left, 1 right, 2 forward).

    `agents` are indices into the batch, so a policy can look up per-agent
    parameters even when finished agents have been dropped from the batch.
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
        return self.flat[agents.to(states.dtype) * self.n_states + states]


@dataclass(frozen=True, eq=False)
class Episodes:
    """What a batch of episodes recorded (SPEC §2).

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
        """float32 [B]: minus the Euclidean distance from the final cell to the goal (0 on success)."""
        goals = torch.tensor([m.goal for m in world.mazes], dtype=torch.float32, device=self.final_xy.device)
        d = (self.final_xy.to(torch.float32) - goals[self.task]).norm(dim=1)
        return torch.where(self.success, torch.zeros_like(d), -d)


def _index_dtype(n: int) -> torch.dtype:
    """int32 pose arithmetic where it fits (faster), int64 otherwise."""
    return torch.int32 if n < (1 << 31) - 1 else torch.int64


def _step(
    sense: torch.Tensor,
    policy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    gpose: torch.Tensor,
    base: torch.Tensor,
    goal: torch.Tensor,
    running: torch.Tensor,
    agents: torch.Tensor,
    delta: torch.Tensor,
    turn: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of every agent in the batch: sense, act, move.

    Returns (new global pose, still running, state, recorded action, arrived).
    Forward into a wall or tree (front sensor bits 2 and 12) does nothing;
    agents that are not running do not move.
    """
    s = sense[gpose]
    a = policy(s, agents).to(gpose.dtype)
    h = gpose & 3
    blocked = ((s >> 2) | (s >> 12)) & 1
    fwd = (a == ACTION_FORWARD) & (blocked == 0) & running
    rot = turn[a] * running
    gpose = gpose + fwd * delta[h] + ((h + rot) & 3) - h
    arrived = running & (((gpose - base) >> 2) == goal)
    rec_s = torch.where(running, s, PAD_STATE)
    rec_a = torch.where(running, a, PAD_ACTION)
    return gpose, running & ~arrived, rec_s, rec_a, arrived


_compiled_step = None


def _get_step(compile: bool) -> Callable:
    global _compiled_step
    if not compile:
        return _step
    if _compiled_step is None:
        _compiled_step = torch.compile(_step, dynamic=None)
    return _compiled_step


def rollout(
    world: World,
    task: torch.Tensor,
    policy: "Policy | Callable[[torch.Tensor, torch.Tensor], torch.Tensor]",
    max_steps: int = 200,
    compact_below: float = 0.5,
    compile: bool = False,
) -> Episodes:
    """Run one episode per entry of `task` (int64 [B], indices into the World's tasks).

    Each episode starts at its maze's start pose and lasts at most `max_steps`
    steps, ending as soon as the agent stands on the goal. Episodes that have
    ended stop changing; once fewer than `compact_below` of the batch are still
    running, the finished ones are dropped from the per-step work. With
    `compile=True` the step is fused by `torch.compile` (same results; the first
    call pays the compile time); the eager path is the default.
    """
    dev = world.device
    task = task.to(device=dev, dtype=torch.int64)
    b = task.shape[0]
    built_for = min(m.max_steps for m in world.mazes)
    if not 1 <= max_steps <= built_for:
        raise UsageError(f"max_steps={max_steps} is out of range; allowed: 1 to {built_for} (the mazes' extent)")
    ppt = world.poses_per_task
    idt = _index_dtype(world.n_tasks * ppt)
    states = torch.full((max_steps, b), PAD_STATE, dtype=torch.int32, device=dev)
    actions = torch.full((max_steps, b), PAD_ACTION, dtype=torch.int8, device=dev)
    success_step = torch.full((b,), -1, dtype=torch.int64, device=dev)
    delta = torch.tensor([4 * world.width, 4, -4 * world.width, -4], dtype=idt, device=dev)
    turn = torch.tensor([-1, 1, 0], dtype=idt, device=dev)  # left, right, forward
    sense = world.sense.to(idt)
    step = _get_step(compile)

    agents = torch.arange(b, device=dev)  # batch indices of the agents still stepped
    base = (task * ppt).to(idt)
    gpose = base + world.start_pose[task].to(idt)
    goal = world.goal_cell[task].to(idt)
    final_pose = gpose.clone()
    running = torch.ones(b, dtype=torch.bool, device=dev)
    compacted = False
    for t in range(max_steps):
        gpose, running_next, rec_s, rec_a, arrived = step(sense, policy, gpose, base, goal, running, agents, delta, turn)
        if compacted:
            states[t, agents] = rec_s.to(torch.int32)
            actions[t, agents] = rec_a.to(torch.int8)
        else:
            states[t] = rec_s
            actions[t] = rec_a
        if bool(arrived.any()):
            success_step[agents[arrived]] = t + 1
        running = running_next
        n_run = int(running.sum())
        if n_run == 0:
            break
        if n_run < compact_below * running.shape[0] and t + 1 < max_steps:
            done = ~running
            final_pose[agents[done]] = gpose[done]
            keep = running.nonzero().squeeze(1)
            agents, gpose, base, goal, running = agents[keep], gpose[keep], base[keep], goal[keep], running[keep]
            compacted = True
    final_pose[agents] = gpose
    local = final_pose.to(torch.int64) - task * ppt
    x, y, hd = world.pose_xy(local)
    length = (actions != PAD_ACTION).sum(dim=0).to(torch.int64)
    return Episodes(
        states=states.t().contiguous(),
        actions=actions.t().contiguous(),
        length=length,
        final_xy=torch.stack([x, y], dim=1),
        final_heading=hd,
        success=success_step >= 0,
        success_step=success_step,
        task=task,
    )
