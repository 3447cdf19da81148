"""Gymnasium environments for torchbc's mazes (the optional extra: `pip install 'torchbc[gym]'`).

- `MazeEnv` (`gymnasium.make("torchbc/Maze-v0", domain="complex")`): one agent
  in one task at a time, torchbc's sensors and dynamics (design §2).
- `MazeVectorEnv` (`gymnasium.make_vec("torchbc/Maze-v0", num_envs=N,
  vectorization_mode="vector_entry_point")`): N of them stepped as tensors,
  NEXT_STEP autoreset, NumPy or torch output.
- `BCInfo`: puts the finished episode's BC (SPIRIT by default) into `info["bc"]`.

Importing this package registers the id (`register_envs`). Gymnasium 1.x no
longer loads plugins from package entry points, so to use the id without an
import, name the module in it: `gymnasium.make("torchbc.envs:torchbc/Maze-v0")`.
Nothing else in torchbc imports this package, so the core never needs Gymnasium.
"""

from __future__ import annotations

try:
    import gymnasium
except ModuleNotFoundError as e:  # pragma: no cover - exercised only without the extra
    raise ModuleNotFoundError(
        "torchbc.envs needs Gymnasium, an optional extra: pip install 'torchbc[gym]'", name=e.name
    ) from e

from torchbc.envs.maze_env import MazeEnv
from torchbc.envs.tasks import TASK_CACHE, preload
from torchbc.envs.vector import MazeVectorEnv
from torchbc.envs.wrappers import BCInfo, episode_from_steps

ENV_ID = "torchbc/Maze-v0"


def register_envs() -> None:
    """Register `ENV_ID` with Gymnasium (single and vector entry points); a no-op if it already is."""
    if ENV_ID in gymnasium.registry:
        return
    gymnasium.register(
        id=ENV_ID,
        entry_point="torchbc.envs.maze_env:MazeEnv",
        vector_entry_point="torchbc.envs.vector:MazeVectorEnv",
    )


register_envs()

__all__ = [
    "ENV_ID",
    "TASK_CACHE",
    "BCInfo",
    "MazeEnv",
    "MazeVectorEnv",
    "episode_from_steps",
    "preload",
    "register_envs",
]
