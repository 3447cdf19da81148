"""One torchbc maze task as a pyribs objective/measure function.

`MazeTask.evaluate(solutions)` takes a pyribs solution batch [B, n_params],
turns it into controllers (`FeedForwardController`), simulates one episode per
solution with torchbc's tensorized simulator (`World`, `rollout`), and returns
what pyribs' `Scheduler.tell` wants:

- objective: torchbc's fitness (design §2.5), minus the Euclidean distance from
  the final cell to the goal, 0 on success, so higher is better and 0 means solved;
- measures: float64 [B, dim] from the task's `MeasureMap` (`torchbc.ribs.measures`);
- fields: `{"spirit": float32 [B, L]}`, each episode's SPIRIT vector in the task's
  local layout (p − 1/3 per (state the maze can produce, action), as
  `torchbc.core.bcs.SpiritBC` computes it). `extra_fields` declares it for the
  archive, so that a learned map can be refitted on, and the archive re-embedded
  from, the behaviours the archive holds (`torchbc.ribs.archive.refit`).
  The local layout has a fixed size for one maze (a few hundred states instead
  of 1,024 or 65,536), which is what makes it storable per archive entry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from torchbc.core.bcs import SpiritBC
from torchbc.core.rollout import rollout
from torchbc.core.sim import Episodes, World
from torchbc.errors import UsageError, check_int_range
from torchbc.maze import get_domain
from torchbc.maze.generate import Maze
from torchbc.ribs.controller import FeedForwardController
from torchbc.ribs.measures import MeasureMap, measures_for
from torchbc.sensors import N_ACTIONS

SPIRIT_FIELD = "spirit"
"""The archive extra field that holds each entry's local SPIRIT vector."""


@dataclass(frozen=True, eq=False)
class Evaluation:
    """What one batch of solutions did on a task.

    Attributes:
        objective: float64 [B], torchbc's fitness (0 on success, else minus the distance to the goal).
        measures: float64 [B, dim].
        spirit: float32 [B, L], the local SPIRIT vectors (the `spirit` extra field).
        solved: bool [B], reached the goal.
        episodes: the simulated episodes (states, actions, final cells, ...).
    """

    objective: np.ndarray
    measures: np.ndarray
    spirit: np.ndarray
    solved: np.ndarray
    episodes: Episodes

    @property
    def fields(self) -> dict[str, np.ndarray]:
        """The extra fields to pass to `scheduler.tell(objective, measures, **fields)` / `archive.add`."""
        return {SPIRIT_FIELD: self.spirit}

    @property
    def first_solved(self) -> "int | None":
        """Index of the first solution in the batch that reached the goal, None if none did."""
        hit = np.flatnonzero(self.solved)
        return int(hit[0]) if hit.size else None


class MazeTask:
    """A maze task for pyribs: solution vectors in, (objective, measures, fields) out.

    maze: a torchbc task (`get_domain(name).task(seed)`, or use `MazeTask.from_domain`).
    measures: a `MeasureMap`, or anything `measures_for` accepts: "spirit"
        (projected), "xy", "autoencoder", "random", a BC or a fitted learner.
    controller: the solution → policy map; default `FeedForwardController` with
        the maze's sensor count and 8 hidden units.
    max_steps: episode length (1 to the maze's `max_steps`, 200 by default).
    dim, seed: passed to `measures_for` when `measures` is not a MeasureMap.
    device: where the World and rollouts live.

    A pyribs batch is small (tens of controllers), so per-operation overheads
    dominate: `torch.set_num_threads(1)` is fastest, and several times faster
    on a machine busy with other work.
    """

    def __init__(
        self,
        maze: Maze,
        measures: Any = "spirit",
        controller: "FeedForwardController | None" = None,
        max_steps: int = 200,
        dim: int = 32,
        seed: int = 0,
        device: "str | torch.device" = "cpu",
    ) -> None:
        if not isinstance(maze, Maze):
            raise UsageError(f"MazeTask needs a torchbc Maze (Domain.task(seed)), got {type(maze).__name__}")
        self.maze = maze
        self.world = World.from_mazes([maze], device=device)
        self.controller = controller or FeedForwardController(self.world.n_sensors)
        if self.controller.n_sensors != self.world.n_sensors:
            raise UsageError(
                f"the controller reads {self.controller.n_sensors} sensors; this maze has {self.world.n_sensors}"
            )
        self.max_steps = check_int_range("max_steps", max_steps, 1, maze.max_steps)
        self.measure_map: MeasureMap = measures_for(measures, dim=dim, seed=seed)
        self.measure_map.check_world(self.world)
        self.spirit_bc = SpiritBC()
        self.ctx = self.spirit_bc.context(self.world, torch.zeros(1, dtype=torch.int64))
        self._task_index: "torch.Tensor | None" = None
        self._states = torch.from_numpy(self.world.state_sets[0]).to(torch.int64)  # the only table columns read

    @classmethod
    def from_domain(cls, domain: str, seed: int, **kwargs: Any) -> "MazeTask":
        """The task `seed` of the registered domain `domain` (test tasks are seeds 1,000,000 and up)."""
        return cls(get_domain(domain).task(seed), **kwargs)

    def __repr__(self) -> str:
        return f"MazeTask({self.maze.domain}#{self.maze.seed}, {self.measure_map!r}, {self.controller!r})"

    @property
    def n_params(self) -> int:
        """The solution dimension (pyribs' `solution_dim`)."""
        return self.controller.n_params

    @property
    def measure_dim(self) -> int:
        """The measure dimension (pyribs' `measure_dim`); an AutoencoderCode's may change on refit."""
        return self.measure_map.dim

    @property
    def spirit_dim(self) -> int:
        """Length L of the local SPIRIT vector stored per archive entry."""
        return self.ctx.max_local * N_ACTIONS

    @property
    def extra_fields(self) -> dict[str, tuple[tuple[int, ...], Any]]:
        """The `extra_fields` to build an archive with: the local SPIRIT vector, float32."""
        return {SPIRIT_FIELD: ((self.spirit_dim,), np.float32)}

    def rollout(self, solutions: "np.ndarray | torch.Tensor") -> Episodes:
        """One episode per solution vector, in order."""
        policy = self.controller.policy(solutions, self._states, device=self.world.device)
        b = policy.table.shape[0]
        if self._task_index is None or self._task_index.shape[0] != b:
            self._task_index = torch.zeros(b, dtype=torch.int64, device=self.world.device)
        return rollout(self.world, self._task_index, policy, self.max_steps)

    def spirit(self, solutions: "np.ndarray | torch.Tensor") -> np.ndarray:
        """float32 [B, L]: the local SPIRIT vector of each solution's episode (no measures)."""
        return self.spirit_bc.features(self.rollout(solutions), self.ctx, 1)[0].cpu().numpy()

    def fit_measures(self, solutions: "np.ndarray | torch.Tensor") -> None:
        """Fit a learnable measure map (e.g. an unfitted `AutoencoderCode`) on the behaviours of `solutions`.

        For a map learned on the fly: it must be fitted before the first
        evaluation, e.g. on a few hundred random controllers; `refit` then
        retrains it on the archive as the search goes.
        """
        self.measure_map.refit(self.spirit(solutions), self.ctx)

    def evaluate(self, solutions: "np.ndarray | torch.Tensor") -> Evaluation:
        """Simulate `solutions` [B, n_params] and measure them; see the module docstring."""
        ep = self.rollout(solutions)
        spirit = self.spirit_bc.features(ep, self.ctx, 1)[0].cpu()
        measures = self.measure_map.measures(ep, spirit, self.world, self.ctx)
        if tuple(measures.shape) != (spirit.shape[0], self.measure_dim):
            raise UsageError(f"{self.measure_map!r} gave measures of shape {tuple(measures.shape)}")
        return Evaluation(
            objective=ep.fitness(self.world).cpu().numpy().astype(np.float64),
            measures=measures.numpy(),
            spirit=spirit.numpy(),
            solved=ep.success.cpu().numpy(),
            episodes=ep,
        )
