"""A plain, one-agent-at-a-time reference simulator: the oracle for tests/core/test_sim.py.

Written straight from design §2, independently of torchbc/sim.py. It knows the maze
only through `Maze.cell(x, y)` (FREE / WALL / TREE on the unbounded plane),
`Maze.goal`, `Maze.start`, `Maze.heading` and `Maze.forest`, keeps the pose as
Python ints, and steps with ordinary Python control flow.

design §2 in short:
- headings N=(0,1), E=(1,0), S=(0,-1), W=(-1,0), indices 0..3; left of N is W;
- wall sensors (bits 0-5): left, front-left, front, front-right, right, back;
- goal sensors (bits 6-9): front, right, back, left pie slices of the angle θ of
  the goal seen from the agent, measured from the heading, positive to the left,
  in (-180°, 180°]: front -45 <= θ < 45, left 45 <= θ < 135,
  back θ >= 135 or θ < -135, right -135 <= θ < -45; none fires on the goal;
- tree sensors (bits 10-15), forest mazes only, laid out like the wall sensors;
- actions 0 turn left, 1 turn right, 2 forward (into wall/tree: no move, the
  step still counts); the episode ends on the goal cell or after max_steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

# Cell kinds, as documented by Maze.cell (kept literal here on purpose).
FREE, WALL, TREE = 0, 1, 2

# Heading index -> unit vector (dx, dy).
HEADING_VEC = {0: (0, 1), 1: (1, 0), 2: (0, -1), 3: (-1, 0)}

LEFT, RIGHT, FORWARD = 0, 1, 2


def left_of(h: int) -> int:
    return (h + 3) % 4


def right_of(h: int) -> int:
    return (h + 1) % 4


class CellCache:
    """Memoises `maze.cell` (forest lookups hash a cell each time)."""

    def __init__(self, maze) -> None:
        self.maze = maze
        self.memo: dict[tuple[int, int], int] = {}

    def __call__(self, x: int, y: int) -> int:
        key = (x, y)
        v = self.memo.get(key)
        if v is None:
            v = int(self.maze.cell(x, y))
            assert v in (FREE, WALL, TREE), v
            self.memo[key] = v
        return v


def neighbour_cells(x: int, y: int, h: int) -> list[tuple[int, int]]:
    """Cells under the six wall/tree sensors: left, front-left, front, front-right, right, back."""
    fx, fy = HEADING_VEC[h]
    lx, ly = HEADING_VEC[left_of(h)]
    rx, ry = HEADING_VEC[right_of(h)]
    return [
        (x + lx, y + ly),
        (x + fx + lx, y + fy + ly),
        (x + fx, y + fy),
        (x + fx + rx, y + fy + ry),
        (x + rx, y + ry),
        (x - fx, y - fy),
    ]


def goal_angle(x: int, y: int, h: int, goal: tuple[int, int]) -> float:
    """θ in degrees, in (-180, 180]: direction to the goal relative to heading, left positive."""
    gx, gy = goal[0] - x, goal[1] - y
    heading_deg = math.degrees(math.atan2(HEADING_VEC[h][1], HEADING_VEC[h][0]))
    theta = math.degrees(math.atan2(gy, gx)) - heading_deg
    # Headings are multiples of 90°, so this normalisation is exact.
    while theta <= -180.0:
        theta += 360.0
    while theta > 180.0:
        theta -= 360.0
    return theta


def goal_slice(x: int, y: int, h: int, goal: tuple[int, int]) -> int | None:
    """0 front, 1 right, 2 back, 3 left (bit order of design §2), None on the goal."""
    if (x, y) == tuple(goal):
        return None
    t = goal_angle(x, y, h, goal)
    if -45.0 <= t < 45.0:
        return 0
    if -135.0 <= t < -45.0:
        return 1
    if 45.0 <= t < 135.0:
        return 3
    assert t >= 135.0 or t < -135.0, t
    return 2


def sensor_bits(
    cells: Callable[[int, int], int], forest: bool, goal, x: int, y: int, h: int, compass: bool = False
) -> list[int]:
    """The sensor readings as a list of bits, bit 0 first (10 or 16 entries)."""
    kinds = [cells(cx, cy) for cx, cy in neighbour_cells(x, y, h)]
    bits = [1 if k == WALL else 0 for k in kinds]
    sl = goal_slice(x, y, 0 if compass else h, goal)  # compass slices are a north-facing agent's
    bits += [1 if sl == i else 0 for i in range(4)]
    if forest:
        bits += [1 if k == TREE else 0 for k in kinds]
    return bits


def state_of(bits: list[int]) -> int:
    return sum(b << i for i, b in enumerate(bits))


def sense(maze, x: int, y: int, h: int, cells: Callable[[int, int], int] | None = None) -> int:
    """The sensor state integer of pose (x, y, h) in `maze`."""
    cells = cells or CellCache(maze)
    compass = getattr(maze, "goal_frame", "egocentric") == "compass"
    return state_of(sensor_bits(cells, bool(maze.forest), tuple(maze.goal), x, y, h, compass))


@dataclass
class RefEpisode:
    """What the oracle recorded for one episode.

    steps: (x, y, heading, state, action) before each action, one per step taken.
    """

    steps: list[tuple[int, int, int, int, int]]
    final: tuple[int, int]
    final_heading: int
    success: bool
    success_step: int  # steps taken when the goal was reached, -1 if never

    @property
    def length(self) -> int:
        return len(self.steps)

    @property
    def states(self) -> list[int]:
        return [s[3] for s in self.steps]

    @property
    def actions(self) -> list[int]:
        return [s[4] for s in self.steps]


def run_episode(
    maze,
    act: Callable[[int, int], int],
    max_steps: int = 200,
    cells: Callable[[int, int], int] | None = None,
) -> RefEpisode:
    """Run one agent. `act(step, state) -> action` is asked once per step (step from 0)."""
    cells = cells or CellCache(maze)
    goal = (int(maze.goal[0]), int(maze.goal[1]))
    x, y = int(maze.start[0]), int(maze.start[1])
    h = int(maze.heading)
    steps: list[tuple[int, int, int, int, int]] = []
    success_step = -1
    if (x, y) == goal:  # cannot happen in design §1 mazes; handled for completeness
        return RefEpisode(steps, (x, y), h, True, 0)
    for t in range(max_steps):
        s = state_of(sensor_bits(cells, bool(maze.forest), goal, x, y, h))
        a = int(act(t, s))
        if a not in (LEFT, RIGHT, FORWARD):
            raise ValueError(f"bad action {a}")
        steps.append((x, y, h, s, a))
        if a == LEFT:
            h = left_of(h)
        elif a == RIGHT:
            h = right_of(h)
        else:
            dx, dy = HEADING_VEC[h]
            if cells(x + dx, y + dy) == FREE:
                x, y = x + dx, y + dy
        if (x, y) == goal:
            success_step = t + 1
            break
    return RefEpisode(steps, (x, y), h, success_step >= 0, success_step)


def fitness(maze, ep: RefEpisode) -> float:
    """design §2: minus the Euclidean distance from the final cell to the goal, 0 on success."""
    if ep.success:
        return 0.0
    dx, dy = ep.final[0] - maze.goal[0], ep.final[1] - maze.goal[1]
    return -math.sqrt(dx * dx + dy * dy)  # exact integers, then one correctly rounded square root
