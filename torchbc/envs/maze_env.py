"""`MazeEnv`: one torchbc maze task as a Gymnasium environment (`torchbc/Maze-v0`).

The agent, sensors and dynamics are torchbc's (design §2): three actions
(0 turn left, 1 turn right, 2 forward; `torchbc.sensors`), the sensor bits as
the observation, episodes of at most `max_steps` steps that end on the goal.
A step is one lookup in the maze's sensor table, the same table the batched
simulator (`torchbc.core.sim.World`) is built from, so for the same task and
actions the env visits exactly the poses and states `rollout` records
(tests/envs/test_gym.py checks it against `rollout` and tests/reference_sim.py).

Choices an RL user should know:

- **Observation**: `MultiBinary(n_sensors)` (10, or 16 in forest domains),
  int8, bit i of torchbc's sensor state at index i (walls 0-5, goal slices
  6-9, trees 10-15). On the goal cell no goal bit fires (the only pose where
  none does); torchbc itself records the pad state -1 there, which is never an
  observation here.
- **Reward**: 1.0 on the step that reaches the goal, else 0.0: the sparse,
  deceptive signal novelty search is about. torchbc's own objective, minus the
  current cell's distance to the goal (design §2.5), is `info["fitness"]` on
  every step, so the last step's is the episode's, however it ends (on the goal,
  at `max_steps`, or cut by a `TimeLimit` wrapper's `max_episode_steps`).
- **Termination** on reaching the goal; **truncation** after `max_steps`
  steps (200 by default, the paper's), done by the env itself (the spec sets no
  `max_episode_steps`, so no `TimeLimit` is added).
- **Tasks**: `reset(options={"task_seed": s})` plays `get_domain(domain).task(s)`;
  without it the task seed is drawn uniformly from `task_seeds` with the env's
  `np_random` (so `reset(seed=k)` fixes it): by default torchbc's training range
  0-999,999, leaving the test range 1,000,000-1,999,999 for evaluation.
- **info**: `state` (the sensor state as an int, = the observation's bits),
  `x`, `y`, `heading` (0 N, 1 E, 2 S, 3 W), `task_seed`; after a step also
  `fitness`.
- **domain** has no default: `gymnasium.make("torchbc/Maze-v0")` without
  `domain=` is an error listing the domains, not a silent choice of one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from torchbc.envs.render import ansi_frame, frame_title, rgb_frame
from torchbc.envs.tasks import (
    TaskTable,
    as_seed,
    check_max_steps,
    draw_task_seed,
    seed_pool,
    state_bits,
    task_table,
)
from torchbc.errors import UsageError, check_choice
from torchbc.maze.domains import DOMAINS, Domain, get_domain
from torchbc.maze.generate import Maze
from torchbc.sensors import ACTION_FORWARD, ACTION_LEFT, FRONT, HEADING_VECTORS, N_ACTIONS, TREE_BIT0, WALL_BIT0

RENDER_MODES = ("rgb_array", "ansi")
RESET_OPTIONS = ("task_seed",)
_FRONT_MASK = (1 << (WALL_BIT0 + FRONT)) | (1 << (TREE_BIT0 + FRONT))  # wall or tree ahead: forward does not move


def check_domain(domain: "str | Domain | None") -> Domain:
    """The `Domain` that `domain` names; a `UsageError` listing the domains when it is missing or unknown."""
    if domain is None:
        raise UsageError(
            "domain= is required, e.g. gymnasium.make('torchbc/Maze-v0', domain='complex'); "
            f"known: {', '.join(DOMAINS.names())}"
        )
    if not isinstance(domain, (str, Domain)):
        raise UsageError(f"domain must be a domain name or a Domain, got {domain!r}")
    return get_domain(domain)


def check_render_mode(render_mode: "str | None") -> "str | None":
    """`render_mode` if it is None or one of `RENDER_MODES`, else a `UsageError` naming them."""
    if render_mode is not None:
        if not isinstance(render_mode, str):
            raise UsageError(f"render_mode must be None or a string, got {render_mode!r}")
        check_choice("render_mode", render_mode, RENDER_MODES)
    return render_mode


def check_action(action: object) -> int:
    """`action` as an int in {0, 1, 2} (Python or NumPy integer, or a 0-d integer array), else a `UsageError`."""
    if isinstance(action, np.ndarray) and action.shape == () and np.issubdtype(action.dtype, np.integer):
        action = int(action)
    if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not 0 <= action < N_ACTIONS:
        raise UsageError(f"action must be 0 (left), 1 (right) or 2 (forward), got {action!r}")
    return int(action)


def check_options(options: "dict[str, Any] | None", allowed: Sequence[str] = RESET_OPTIONS) -> dict[str, Any]:
    """The reset `options` (None: empty), or a `UsageError` naming an unknown key and the known ones."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise UsageError(f"reset options must be a dict, got {options!r}")
    for key in options:
        check_choice("reset option", key, tuple(allowed))
    return options


def fitness(x: int, y: int, goal: tuple[int, int]) -> float:
    """torchbc's fitness of an episode ending on cell (x, y): minus the distance to the goal, 0 on it.

    A correctly rounded square root of an exact integer, so `MazeVectorEnv` computes the same float.
    """
    return -math.sqrt((x - goal[0]) ** 2 + (y - goal[1]) ** 2) if (x, y) != tuple(goal) else 0.0


class MazeEnv(gym.Env[np.ndarray, np.int64]):
    """A torchbc maze task (design §1-2) behind the Gymnasium API; see the module doc for the choices.

    Args:
        domain: a registered domain name (`torchbc.maze.DOMAINS`) or a `Domain`; required.
        render_mode: None, "rgb_array" (the Figure-3 picture with the path so
            far) or "ansi" (a text grid).
        max_steps: steps before truncation, 1 to 1000 (200 by default).
        task_seeds: the task seeds a reset draws from when no `task_seed`
            option is given: a range or sequence; None is torchbc's training range.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 8}

    def __init__(
        self,
        domain: "str | Domain | None" = None,
        render_mode: "str | None" = None,
        max_steps: int = 200,
        task_seeds: "Sequence[int] | range | None" = None,
    ) -> None:
        self.domain = check_domain(domain)
        self.render_mode = check_render_mode(render_mode)
        self.max_steps = check_max_steps(max_steps)
        self.task_seeds = seed_pool(task_seeds)
        self.n_sensors = self.domain.n_sensors
        self.observation_space = spaces.MultiBinary(self.n_sensors)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._bits = state_bits(self.n_sensors)
        self._task: "TaskTable | None" = None
        self._task_seed = -1
        self._done = True
        self._path: list[tuple[int, int]] = []

    # ------------------------------------------------------------------ API

    def reset(
        self, *, seed: "int | None" = None, options: "dict[str, Any] | None" = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode on the task `options["task_seed"]`, or on one drawn from `task_seeds` with `np_random`."""
        super().reset(seed=seed)
        opts = check_options(options)
        if "task_seed" in opts:
            task_seed = as_seed("task_seed", opts["task_seed"])
        else:
            task_seed = draw_task_seed(self.np_random, self.task_seeds)
        self._task = task_table(self.domain, task_seed, self.max_steps)
        self._task_seed = task_seed
        maze = self._task.maze
        self._x, self._y = maze.start
        self._h = maze.heading
        self._goal = tuple(maze.goal)
        self._steps = 0
        self._state = int(self._task.sense[self._task.pose_index(self._x, self._y, self._h)])
        self._done = False
        self._path = []
        return self._bits[self._state].copy(), self._info()

    def step(self, action: "int | np.integer") -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One of torchbc's steps: turn, or move forward unless a wall or tree is ahead."""
        if self._done:
            raise UsageError(
                "step() called before reset()" if self._task is None else "the episode has ended; call reset()"
            )
        a = check_action(action)
        if self.render_mode is not None:
            self._path.append((self._x, self._y))
        if a == ACTION_FORWARD:
            if not self._state & _FRONT_MASK:
                dx, dy = HEADING_VECTORS[self._h]
                self._x += dx
                self._y += dy
        elif a == ACTION_LEFT:
            self._h = (self._h - 1) % 4
        else:
            self._h = (self._h + 1) % 4
        self._steps += 1
        self._state = int(self._task.sense[self._task.pose_index(self._x, self._y, self._h)])
        terminated = (self._x, self._y) == self._goal
        truncated = not terminated and self._steps >= self.max_steps
        info = self._info()
        info["fitness"] = fitness(self._x, self._y, self._goal)
        self._done = terminated or truncated
        return self._bits[self._state].copy(), float(terminated), terminated, truncated, info

    def render(self) -> "np.ndarray | str | None":
        """The current frame in `render_mode` (None without one)."""
        if self.render_mode is None or self._task is None:
            return None
        maze, pose = self._task.maze, self.pose
        title = frame_title(maze, self._steps, self.max_steps, pose)
        if self.render_mode == "ansi":
            return ansi_frame(maze, pose, self._path, title)
        return rgb_frame(maze, pose, self._path, title, success=(pose[0], pose[1]) == self._goal)

    # ------------------------------------------------------------- helpers

    @property
    def pose(self) -> tuple[int, int, int]:
        """The agent's (x, y, heading)."""
        return self._x, self._y, self._h

    @property
    def maze(self) -> "Maze | None":
        """The current task's `Maze` (None before the first reset)."""
        return None if self._task is None else self._task.maze

    def _info(self) -> dict[str, Any]:
        return {"state": self._state, "x": self._x, "y": self._y, "heading": self._h, "task_seed": self._task_seed}
