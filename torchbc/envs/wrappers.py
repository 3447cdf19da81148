"""`BCInfo`: the episode's behaviour characterization in `info["bc"]` when it ends.

Novelty search scores a behaviour by its BC (design §6), which torchbc computes
from an episode's states and actions. The wrapper records them as torchbc's
rollout does (the sensor state before each action, then pads: state -1,
action 3, up to the env's `max_steps`) and, on the step that terminates or
truncates the episode, puts the BC of that episode into `info["bc"]`, so an RL
or evolution-strategies loop can keep an archive and compute novelty with
`torchbc.core.novelty` / `torchbc.core.distance`.

BCs (`bc=`), each computed by torchbc's own code:

- "spirit": SPIRIT_o in the global layout, `torchbc.core.bcs.spirit_vectors`:
  float32 [2**n_sensors * 3] (3,072 values, 196,608 in forest domains),
  entry `state * 3 + action`; compare by Euclidean distance.
- "xy": the final cell, float32 [2] (`XyBC`).
- "action_history": the actions padded with 3, float32 [max_steps]
  (`ActionHistoryBC`); compare by Hamming distance.
- a callable `f(episodes) -> array` of one `torchbc.core.sim.Episodes`
  (batch of 1), for any other BC, e.g. a learned one's features.

`wrapper.last_episode` keeps the last finished episode as `Episodes`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from torchbc.core.bcs import ActionHistoryBC, XyBC, spirit_vectors
from torchbc.core.sim import Episodes
from torchbc.envs.maze_env import MazeEnv
from torchbc.errors import UsageError, check_choice
from torchbc.sensors import PAD_ACTION, PAD_STATE


def _spirit(ep: Episodes, n_states: int) -> torch.Tensor:
    return spirit_vectors(ep.states, ep.actions, n_states)[0]


def _xy(ep: Episodes, n_states: int) -> torch.Tensor:
    return XyBC().features(ep, None, 1)[0, 0]


def _action_history(ep: Episodes, n_states: int) -> torch.Tensor:
    return ActionHistoryBC().features(ep, None, 1)[0, 0]


EPISODE_BCS: dict[str, Callable[[Episodes, int], torch.Tensor]] = {
    "spirit": _spirit,
    "xy": _xy,
    "action_history": _action_history,
}
"""The BCs `BCInfo` computes by name: f(one-episode Episodes, n_states) -> 1-D tensor."""


def episode_from_steps(
    states: "list[int]", actions: "list[int]", final: tuple[int, int, int], success: bool, max_steps: int
) -> Episodes:
    """One episode as torchbc's `Episodes` (batch of 1): padded records, length, final pose, success."""
    n = len(states)
    if len(actions) != n or n > max_steps:
        raise UsageError(f"an episode needs as many states as actions, at most {max_steps}; got {n} and {len(actions)}")
    st = torch.full((1, max_steps), PAD_STATE, dtype=torch.int32)
    ac = torch.full((1, max_steps), PAD_ACTION, dtype=torch.int8)
    st[0, :n] = torch.tensor(states, dtype=torch.int32)
    ac[0, :n] = torch.tensor(actions, dtype=torch.int8)
    length = torch.tensor([n], dtype=torch.int64)
    return Episodes(
        states=st,
        actions=ac,
        length=length,
        final_xy=torch.tensor([[final[0], final[1]]], dtype=torch.int64),
        final_heading=torch.tensor([final[2]], dtype=torch.int64),
        success=torch.tensor([success]),
        success_step=torch.where(torch.tensor([success]), length, -1),
        task=torch.zeros(1, dtype=torch.int64),
    )


class BCInfo(gym.Wrapper):
    """Adds `info["bc"]` (a NumPy float32 vector) on the step that ends an episode of a torchbc `MazeEnv`.

    Args:
        env: a `MazeEnv`, possibly wrapped (e.g. by `gymnasium.make`).
        bc: "spirit" (default), "xy", "action_history", or a callable taking
            a one-episode `Episodes` and returning a 1-D array or tensor.
    """

    def __init__(self, env: gym.Env, bc: "str | Callable[[Episodes], Any]" = "spirit") -> None:
        super().__init__(env)
        if not isinstance(env.unwrapped, MazeEnv):
            raise UsageError(f"BCInfo wraps a torchbc MazeEnv, got {type(env.unwrapped).__name__}")
        if callable(bc):
            self._bc = lambda ep, n_states: bc(ep)
            self.bc_name = getattr(bc, "__name__", "custom")
        else:
            if not isinstance(bc, str):
                raise UsageError(f"bc must be a BC name or a callable, got {bc!r}")
            self._bc = EPISODE_BCS[check_choice("episode BC", bc, tuple(EPISODE_BCS))]
            self.bc_name = bc
        self.last_episode: "Episodes | None" = None
        self._states: list[int] = []
        self._actions: list[int] = []
        self._state: "int | None" = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._states, self._actions, self._state = [], [], info["state"]
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        prev = self._state
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._states.append(prev)
        self._actions.append(int(action))
        self._state = info["state"]
        if terminated or truncated:
            base: MazeEnv = self.env.unwrapped
            ep = episode_from_steps(
                self._states,
                self._actions,
                (info["x"], info["y"], info["heading"]),
                bool(terminated),
                base.max_steps,
            )
            self.last_episode = ep
            value = self._bc(ep, 1 << base.n_sensors)
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu().numpy()
            info = dict(info, bc=np.asarray(value, dtype=np.float32))
        return obs, reward, terminated, truncated, info
