"""`MazeVectorEnv`: N torchbc maze envs stepped together as tensors (`make_vec(..., "vector_entry_point")`).

Each sub-env plays its own task; their sensor tables (`torchbc.envs.tasks`,
those the simulator's `World` is built from) sit in one [N, poses] tensor, and
the agents' heading, cell, pose index and step count in one [N, 6] tensor, so
a step of all N envs is a handful of tensor operations: one row of
`move_table` per agent, looked up by (heading, action, front blocked), added
to its columns, then one gather of the new sensor states. Only the sub-envs
that reset touch Python one by one (drawing a task seed, copying its table
into their row).

Each sub-env behaves exactly like a `MazeEnv` built with the same arguments and
seeded as `SyncVectorEnv` seeds its envs (`reset(seed=s)`: sub-env i gets
s + i): same observations, rewards, terminations, truncations and infos,
autoresets included (tests/envs/test_gym.py compares it with `SyncVectorEnv`).

Autoreset: `AutoresetMode.NEXT_STEP` (Gymnasium 1.x's default, declared in
`metadata["autoreset_mode"]`): the step after a sub-env terminates or is
truncated resets it, ignoring its action, and returns its first observation
with reward 0 and both flags False. `reset(options={"reset_mask": m})` resets
only the sub-envs where the boolean array `m` is True.

Output: NumPy arrays by default, like `SyncVectorEnv` (observations int8
[N, n_sensors], rewards float64, flags bool, infos as arrays with `_key`
masks). `output="torch"` returns torch tensors on `device` instead (rewards
float32) and accepts torch action tensors.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from torchbc.envs.maze_env import RENDER_MODES, check_domain, check_options, check_render_mode
from torchbc.envs.render import ansi_frame, frame_title, rgb_frame
from torchbc.envs.tasks import as_seed, check_max_steps, draw_task_seed, seed_pool, state_bits, task_table
from torchbc.errors import UsageError, check_choice, check_int_range
from torchbc.maze.domains import Domain
from torchbc.maze.generate import maze_extent
from torchbc.sensors import (
    ACTION_FORWARD,
    ACTION_LEFT,
    ACTION_RIGHT,
    FRONT,
    HEADING_VECTORS,
    N_ACTIONS,
    TREE_BIT0,
    WALL_BIT0,
)

OUTPUTS = ("numpy", "torch")
VECTOR_RESET_OPTIONS = ("task_seed", "reset_mask")


class MazeVectorEnv(gym.vector.VectorEnv):
    """`num_envs` torchbc maze envs as one tensorized vector env; see the module doc.

    Args:
        num_envs: number of sub-envs, 1 to 1,000,000.
        domain, render_mode, max_steps, task_seeds: as for `MazeEnv` (every
            sub-env draws its tasks from the same `task_seeds`).
        device: the torch device the state lives on ("cpu", "cuda", ...).
        output: "numpy" (default) or "torch".

    Memory: one sensor table per sub-env, 7.7 KB on closed mazes and 2.6 MB on
    open ones (403 x 403 cells x 4 headings at 200 steps), besides the tables
    cached for reuse (`torchbc.envs.TASK_CACHE`).
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 8, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int,
        domain: "str | Domain | None" = None,
        render_mode: "str | None" = None,
        max_steps: int = 200,
        task_seeds: "Sequence[int] | range | None" = None,
        device: "str | torch.device" = "cpu",
        output: str = "numpy",
    ) -> None:
        self.num_envs = check_int_range("num_envs", num_envs, 1, 1_000_000)
        self.domain = check_domain(domain)
        self.render_mode = check_render_mode(render_mode)
        self.max_steps = check_max_steps(max_steps)
        self.task_seeds = seed_pool(task_seeds)
        self.output = check_choice("output", output, OUTPUTS)
        self.device = torch.device(device)
        self.n_sensors = self.domain.n_sensors
        self.single_observation_space = spaces.MultiBinary(self.n_sensors)
        self.single_action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

        n, dev = self.num_envs, self.device
        xmin, ymin, xmax, ymax = maze_extent(self.domain.size, self.domain.open, self.max_steps)  # every task's
        width = xmax - xmin + 1
        self._ppt = (ymax - ymin + 1) * width * 4
        self._sense = torch.zeros((n, self._ppt), dtype=torch.int32, device=dev)  # row i: sub-env i's table
        self._sense_flat = self._sense.view(-1)
        self._bits = torch.from_numpy(state_bits(self.n_sensors).copy()).to(dev)
        front = (1 << (WALL_BIT0 + FRONT)) | (1 << (TREE_BIT0 + FRONT))
        self._blocked = ((torch.arange(1 << self.n_sensors, device=dev) & front) != 0).to(torch.int64)
        self._move = move_table(width).to(dev)
        self._agents = torch.zeros((n, len(_COLUMNS)), dtype=torch.int64, device=dev)  # see _COLUMNS
        self._state = torch.zeros(n, dtype=torch.int32, device=dev)
        self._goal_cell = np.full(n, -1, dtype=np.int64)  # global cell (global pose // 4) of each goal
        self._goal_xy = np.zeros((n, 2), dtype=np.int64)
        self._task_seed = np.full(n, -1, dtype=np.int64)
        self._tables: list = [None] * n
        self._rngs: list["np.random.Generator | None"] = [None] * n
        self._autoreset = np.zeros(n, dtype=bool)
        self._all = np.ones(n, dtype=bool)
        self._started = False

    # ------------------------------------------------------------------ API

    def reset(
        self, *, seed: "int | Sequence[int | None] | None" = None, options: "dict[str, Any] | None" = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset every sub-env (or those in `options["reset_mask"]`); seeds as `SyncVectorEnv` gives them.

        `options["task_seed"]` is one task seed for every sub-env, or a
        sequence of `num_envs` seeds, one per sub-env.
        """
        n = self.num_envs
        opts = check_options(options, VECTOR_RESET_OPTIONS)
        if seed is None:
            seeds: list = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(n)]
        elif isinstance(seed, Sequence) and not isinstance(seed, str) and len(seed) == n:
            seeds = list(seed)
        else:
            raise UsageError(f"seed must be None, an int or a list of {n} seeds (one per sub-env), got {seed!r}")
        mask = self._all
        if "reset_mask" in opts:
            mask = opts["reset_mask"]
            if not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (n,) and mask.any()):
                raise UsageError(
                    f"options['reset_mask'] must be a NumPy bool array of shape ({n},) with a True, got {mask!r}"
                )
            if not self._started:
                raise UsageError("reset(options={'reset_mask': ...}) needs a full reset() first")
        task_seeds: list = [None] * n
        if "task_seed" in opts:
            ts = opts["task_seed"]
            if isinstance(ts, (Sequence, np.ndarray)) and not isinstance(ts, str):
                if len(ts) != n:
                    raise UsageError(f"options['task_seed'] must be one task seed or {n}, got {len(ts)}")
                task_seeds = [as_seed("task_seed", s) for s in ts]
            else:
                task_seeds = [as_seed("task_seed", ts)] * n
        rows = np.flatnonzero(mask)
        for i in rows.tolist():
            if seeds[i] is not None:
                self._rngs[i], _ = seeding.np_random(seeds[i])
        self._reset_rows(rows, [task_seeds[i] for i in rows.tolist()])
        self._started = True
        self._autoreset[rows] = False
        host, state = self._host()
        return self._obs(), self._infos(host, state, mask, None)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Step every sub-env by its action; sub-envs that ended on the last step reset instead (NEXT_STEP).

        Every agent moves by one row of `move_table`, looked up by (heading,
        action, front blocked), and then senses with one gather. A sub-env that
        resets takes that step too (one cell past the end of an episode stays
        inside its extent) and is then overwritten, so its action is ignored.
        """
        if not self._started:
            raise UsageError("step() called before reset()")
        a2 = self._actions(actions)
        k = self._agents[:, 1] + a2 + self._blocked[self._state]
        self._agents += self._move[k]
        self._state = self._sense_flat[self._agents[:, 4]]
        stepped = ~self._autoreset  # the others reset instead: their infos are reset infos, without fitness
        rows = np.flatnonzero(self._autoreset)
        if rows.size:
            self._reset_rows(rows, [None] * rows.size)
        host, state = self._host()
        # A reset agent is on its start cell at t = 0, never the goal (design §1.3), so both flags are False.
        term = (host[4] >> 2) == self._goal_cell
        trunc = (host[5] >= self.max_steps) & ~term
        self._autoreset = term | trunc
        infos = self._infos(host, state, self._all, stepped)
        if self.output == "torch":
            t = torch.from_numpy(term).to(self.device)
            return self._obs(), t.to(torch.float32), t, torch.from_numpy(trunc).to(self.device), infos
        return self._obs(), term.astype(np.float64), term, trunc, infos

    def render(self) -> "tuple[np.ndarray | str, ...] | None":
        """One frame per sub-env (the maze and the agent, no path), as `SyncVectorEnv` gives them; slow for many."""
        if self.render_mode is None or not self._started:
            return None
        host, _ = self._host()
        frames = []
        for i in range(self.num_envs):
            maze, pose = self._tables[i].maze, (int(host[2, i]), int(host[3, i]), int(host[0, i]))
            title = frame_title(maze, int(host[5, i]), self.max_steps, pose)
            if self.render_mode == "ansi":
                frames.append(ansi_frame(maze, pose, [], title))
            else:
                frames.append(rgb_frame(maze, pose, [], title, success=pose[:2] == tuple(maze.goal)))
        return tuple(frames)

    # ------------------------------------------------------------- helpers

    def _actions(self, actions: Any) -> torch.Tensor:
        """Twice the actions (their offset in `move_table`), int64 [N] on the device; a `UsageError` if unusable."""
        if isinstance(actions, torch.Tensor):
            ok = actions.dtype in (torch.int8, torch.uint8, torch.int16, torch.int32, torch.int64)
            ok = ok and tuple(actions.shape) == (self.num_envs,) and bool(((actions >= 0) & (actions < 3)).all())
            a2 = actions.to(device=self.device, dtype=torch.int64) * 2 if ok else None
        else:
            arr = np.asarray(actions)
            ok = arr.dtype.kind in "iu" and arr.shape == (self.num_envs,)
            ok = ok and bool(((arr >= 0) & (arr < N_ACTIONS)).all())
            a2 = torch.from_numpy(arr.astype(np.int64) * 2).to(self.device) if ok else None
        if a2 is None:
            raise UsageError(
                f"actions must be {self.num_envs} integers, each 0 (left), 1 (right) or 2 (forward), got {actions!r}"
            )
        return a2

    def _reset_rows(self, rows: np.ndarray, task_seeds: list) -> None:
        """Start a new episode in each sub-env of `rows`, on the given task or one drawn from its generator."""
        start = np.zeros((len(rows), len(_COLUMNS)), dtype=np.int64)
        for j, (i, ts) in enumerate(zip(rows.tolist(), task_seeds)):
            if ts is None:
                if self._rngs[i] is None:
                    self._rngs[i], _ = seeding.np_random(None)
                ts = draw_task_seed(self._rngs[i], self.task_seeds)
            table = task_table(self.domain, ts, self.max_steps)
            self._sense[i].copy_(table.sense_t)
            self._tables[i] = table
            self._task_seed[i] = ts
            maze = table.maze
            (x, y), h = maze.start, maze.heading
            start[j, :5] = (h, 6 * h, x, y, i * self._ppt + table.pose_index(x, y, h))
            self._goal_cell[i] = (i * self._ppt + table.pose_index(*maze.goal, 0)) // 4
            self._goal_xy[i] = maze.goal
        r = torch.from_numpy(np.asarray(rows, dtype=np.int64)).to(self.device)
        st = torch.from_numpy(start).to(self.device)
        self._agents[r] = st
        # Out of place: an earlier step's state tensor may back arrays the caller still holds.
        self._state = self._state.index_put((r,), self._sense_flat[st[:, 4]])

    def _host(self) -> tuple[np.ndarray, np.ndarray]:
        """A NumPy copy of the agents' columns ([6, N], rows as `_COLUMNS`) and of the sensor states (int64 [N])."""
        host = self._agents.T.contiguous().cpu().numpy()
        return host, self._state.to(torch.int64).cpu().numpy()

    def _obs(self) -> Any:
        obs = self._bits[self._state]
        return obs if self.output == "torch" else obs.cpu().numpy()

    def _infos(self, host: np.ndarray, state: np.ndarray, mask: np.ndarray, stepped: "np.ndarray | None") -> dict:
        """Infos as `SyncVectorEnv` assembles them from `MazeEnv` infos: an array and a `_key` mask per key.

        `mask`: the sub-envs that report (all on a step, the reset ones on a
        partial reset); `stepped`: those that took a step rather than reset (they add `fitness`).
        """
        values = {"state": state, "x": host[2], "y": host[3], "heading": host[0], "task_seed": self._task_seed}
        full = mask is self._all
        infos: dict[str, Any] = {}
        for key, v in values.items():
            infos[key] = v.copy() if full else np.where(mask, v, 0)
            infos[f"_{key}"] = mask.copy()
        if stepped is not None and stepped.any():
            d2 = (host[2] - self._goal_xy[:, 0]) ** 2 + (host[3] - self._goal_xy[:, 1]) ** 2
            infos["fitness"] = np.where(stepped, -np.sqrt(d2.astype(np.float64)), 0.0) + 0.0  # -0.0 on the goal -> 0.0
            infos["_fitness"] = stepped.copy()
        if self.output == "torch":
            infos = {k: torch.from_numpy(v).to(self.device) for k, v in infos.items()}
        return infos


_COLUMNS = ("heading", "6 * heading", "x", "y", "global pose", "steps")
"""The columns of `MazeVectorEnv._agents`: global pose = sub-env * poses per task + (cell * 4 + heading)."""


def move_table(width: int) -> torch.Tensor:
    """int64 [24, 6]: what (heading h, action a, front blocked b), row `6h + 2a + b`, adds to each column of `_COLUMNS`.

    Turning left or right changes the heading (and the pose index by the same
    amount); forward moves one cell along the heading unless blocked (design
    §2.1), which changes the pose index by `(dy * width + dx) * 4`; every
    action adds one step.
    """
    rows = []
    for h in range(4):
        for a in range(N_ACTIONS):
            for blocked in (0, 1):
                nh = (h - 1) % 4 if a == ACTION_LEFT else (h + 1) % 4 if a == ACTION_RIGHT else h
                dx, dy = HEADING_VECTORS[h] if a == ACTION_FORWARD and not blocked else (0, 0)
                rows.append((nh - h, 6 * (nh - h), dx, dy, (dy * width + dx) * 4 + nh - h, 1))
    return torch.tensor(rows, dtype=torch.int64)
