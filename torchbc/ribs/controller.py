"""A fixed-topology controller whose weights are one flat real vector, for pyribs' emitters.

pyribs' emitters (CMA-ES and friends) search ℝⁿ, while torchbc's own DNN
(`torchbc.core.controllers`) is a variable-topology genome evolved by
structural mutation. `FeedForwardController` fixes the topology instead:

    h = tanh(W1 · x + b1)        x: the sensor bits (0/1), 10 or 16 of them
    o = W2 · h + b2              three action scores; the action is the first argmax

(`hidden=0` drops the hidden layer: `o = W · x + b`, the reactive perceptron
every torchbc DNN genome starts from.) A solution vector holds, in this order,
W1 row-major [hidden, n_sensors], b1 [hidden], W2 row-major [3, hidden], b2 [3]
(or W [3, n_sensors], b [3] without a hidden layer); `n_params` is its length.

Why feed-forward and not recurrent: the sensor state is one of 2**n_sensors
integers, so a feed-forward net is a function of the state alone and can be
evaluated once per state into an action table (`table`, `policy`). The episode
is then a `torchbc.core.sim.TablePolicy`, which `rollout` steps on its fast path
(table lookups only, no network arithmetic per step). A recurrent net's action
depends on its hidden state, i.e. on the whole history, so it must be run at
every step of every episode; torchbc's evolved DNN already covers that case.
The price is that these controllers are reactive: they cannot count or
remember, which some mazes need (e.g. to leave a dead end they entered facing
the goal).
"""

from __future__ import annotations

import numpy as np
import torch

from torchbc.core.sim import TablePolicy
from torchbc.errors import UsageError, check_int_range
from torchbc.sensors import N_ACTIONS, SENSOR_COUNTS

_CHUNK_ELEMENTS = 1 << 22  # most float64 activations (agents x states x hidden) held at once


def sensor_bits(n_sensors: int) -> torch.Tensor:
    """float64 [2**n_sensors, n_sensors]: bit i of every sensor state, state order (design §2.4)."""
    states = torch.arange(1 << n_sensors, dtype=torch.int64)
    return ((states[:, None] >> torch.arange(n_sensors)) & 1).to(torch.float64)


class FeedForwardController:
    """A feed-forward net from the sensor bits to three action scores, weights from a flat vector.

    n_sensors: 10 (mazes) or 16 (forest mazes, with tree sensors).
    hidden: tanh units in the single hidden layer (0: a linear perceptron).
    """

    def __init__(self, n_sensors: int = 10, hidden: int = 8) -> None:
        if n_sensors not in SENSOR_COUNTS:
            raise UsageError(f"n_sensors={n_sensors!r} is not a torchbc sensor count; allowed: {SENSOR_COUNTS}")
        self.n_sensors = n_sensors
        self.hidden = check_int_range("hidden", hidden, 0, 256)
        self._bits = sensor_bits(n_sensors)

    def __repr__(self) -> str:
        return f"FeedForwardController(n_sensors={self.n_sensors}, hidden={self.hidden})"

    @property
    def n_states(self) -> int:
        """Number of sensor states, 2**n_sensors: the width of the action table."""
        return 1 << self.n_sensors

    @property
    def n_params(self) -> int:
        """Length of a solution vector (the dimension pyribs searches)."""
        s, h = self.n_sensors, self.hidden
        return (s + 1) * N_ACTIONS if h == 0 else (s + 1) * h + (h + 1) * N_ACTIONS

    def _check(self, solutions: "np.ndarray | torch.Tensor") -> torch.Tensor:
        x = torch.as_tensor(np.asarray(solutions) if not isinstance(solutions, torch.Tensor) else solutions)
        if x.ndim != 2 or x.shape[1] != self.n_params:
            raise UsageError(
                f"solutions must be [B, {self.n_params}] (one {self.n_params}-vector per controller), "
                f"got shape {tuple(x.shape)}"
            )
        x = x.to(device="cpu", dtype=torch.float64)
        if not bool(torch.isfinite(x).all()):
            raise UsageError("solutions must be finite (a NaN or infinite weight was given)")
        return x

    def unpack(self, solutions: "np.ndarray | torch.Tensor") -> tuple[torch.Tensor, ...]:
        """The weights of each controller: (W1 [B, H, S], b1 [B, H], W2 [B, 3, H], b2 [B, 3]), float64.

        Without a hidden layer: (W [B, 3, S], b [B, 3]).
        """
        x = self._check(solutions)
        b, s, h = x.shape[0], self.n_sensors, self.hidden
        if h == 0:
            return x[:, : 3 * s].reshape(b, N_ACTIONS, s), x[:, 3 * s :]
        sizes = (h * s, h, N_ACTIONS * h, N_ACTIONS)
        w1, b1, w2, b2 = torch.split(x, sizes, dim=1)
        return w1.reshape(b, h, s), b1, w2.reshape(b, N_ACTIONS, h), b2

    def scores(self, solutions: "np.ndarray | torch.Tensor", states: "torch.Tensor | None" = None) -> torch.Tensor:
        """float64 [B, S, 3]: every controller's action scores in `states` (int [S]; default all 2**n_sensors)."""
        parts = self.unpack(solutions)
        x = self._bits if states is None else self._bits[self._check_states(states)]
        if self.hidden == 0:
            w, b = parts
            return torch.einsum("bas,ns->bna", w, x) + b[:, None, :]
        w1, b1, w2, b2 = parts
        out = torch.empty((w1.shape[0], x.shape[0], N_ACTIONS), dtype=torch.float64)
        step = max(1, _CHUNK_ELEMENTS // max(x.shape[0] * self.hidden, 1))
        for lo in range(0, w1.shape[0], step):
            sl = slice(lo, lo + step)
            h = torch.tanh(torch.einsum("bhs,ns->bnh", w1[sl], x) + b1[sl, None, :])
            out[sl] = torch.einsum("bah,bnh->bna", w2[sl], h) + b2[sl, None, :]
        return out

    def _check_states(self, states: "torch.Tensor | np.ndarray") -> torch.Tensor:
        s = torch.as_tensor(np.asarray(states) if not isinstance(states, torch.Tensor) else states).to(torch.int64)
        if s.ndim != 1 or (s.numel() and (int(s.min()) < 0 or int(s.max()) >= self.n_states)):
            raise UsageError(f"states must be a 1-D list of sensor states in 0 to {self.n_states - 1}")
        return s.cpu()

    def table(
        self, solutions: "np.ndarray | torch.Tensor", states: "torch.Tensor | np.ndarray | None" = None
    ) -> torch.Tensor:
        """int8 [B, 2**n_sensors]: each controller's action in each state (first argmax, as the DNN's).

        states: compute only these columns (e.g. the states a maze can produce,
        `World.state_sets`) and leave the others 0; an episode in that maze then
        behaves exactly as with the full table, at a fraction of the cost.
        """
        if states is None:
            return self.scores(solutions).argmax(dim=2).to(torch.int8)
        cols = self._check_states(states)
        actions = self.scores(solutions, cols).argmax(dim=2).to(torch.int8)
        out = torch.zeros((actions.shape[0], self.n_states), dtype=torch.int8)
        out[:, cols] = actions
        return out

    def policy(
        self,
        solutions: "np.ndarray | torch.Tensor",
        states: "torch.Tensor | np.ndarray | None" = None,
        device: "str | torch.device" = "cpu",
    ) -> TablePolicy:
        """The simulator policy of a batch of solution vectors: agent i runs controller i (see `table`)."""
        return TablePolicy(self.table(solutions, states).to(device).contiguous())
