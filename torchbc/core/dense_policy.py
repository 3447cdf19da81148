"""The first, dense version of the batched DNN step: the reference arithmetic of `torchbc.core.policy`.

Every agent is padded to the batch's highest live hidden slot and its recurrent
input summed over all of them. `torchbc.core.policy.DNNPolicy` reproduces its
results bit for bit, faster; this class is its fallback (other devices, very
large weights) and the oracle its tests compare with.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from torchbc.core.controllers import DNNConfig, Genomes

if TYPE_CHECKING:
    from torchbc.core.sim import World


class DenseDNNPolicy:
    """The dense batched step (the first version): the exact reference `DNNPolicy` reproduces.

    Agent b of the rollout is genome b, running in World task `task[b]`. The
    contribution of the inputs depends only on the sensor state, so it is
    tabulated once per agent over the states that occur in its task; a step then
    adds the recurrent part (only for hidden slots up to the highest live one in
    the batch), or, when no genome has hidden neurons, is a pure table lookup.
    Hidden activations persist across steps.
    """

    def __init__(self, cfg: DNNConfig, genomes: Genomes, world: "World", task: torch.Tensor) -> None:
        dev = genomes.weight.device
        b = len(genomes)
        live = genomes.hidden.any(0).nonzero()
        hmax = int(live.max()) + 1 if live.numel() else 0
        h, ni = cfg.max_hidden, cfg.n_sensors + 1
        w = genomes.weight
        rows = torch.cat([w[:, :hmax], w[:, h:]], 1)  # [B, hmax + n_actions, n_sources]
        utask, inverse = torch.unique(task, return_inverse=True)
        states, lut = world.task_states(utask)  # [U, S] (-1 padded), [U, n_states]
        s_max = states.shape[1]
        shifts = torch.arange(cfg.n_sensors, device=dev)
        bits = ((states.to(torch.int64)[:, :, None] >> shifts) & 1).to(torch.float32)
        bits = torch.cat([bits, torch.ones_like(bits[:, :, :1])], 2)  # [U, S, ni]
        w_in = rows[:, :, :ni]
        table = torch.empty(b, s_max, rows.shape[1], device=dev)
        for lo in range(0, b, 1024):  # bound the memory of the expanded inputs
            hi = min(b, lo + 1024)
            table[lo:hi] = torch.bmm(bits[inverse[lo:hi]], w_in[lo:hi].transpose(1, 2))
        self.hmax = hmax
        self.s_max = s_max
        self.n_states = world.n_states
        self.lut = lut.reshape(-1)
        self.lut_offset = (inverse * world.n_states).to(torch.int64)
        if hmax == 0:
            self.actions = table.argmax(2).reshape(-1)
        else:
            self.table = table.reshape(b * s_max, -1)
            self.w_rec = rows[:, :, ni : ni + hmax].contiguous()
            self.state = torch.zeros(b, hmax, device=dev)

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        local = self.lut[self.lut_offset[agents] + states.clamp(min=0).to(torch.int64)]
        row = agents * self.s_max + local
        if self.hmax == 0:
            return self.actions[row]
        full = agents.shape[0] == self.state.shape[0]
        prev = self.state if full else self.state[agents]
        w = self.w_rec if full else self.w_rec[agents]
        pre = self.table[row] + (w * prev[:, None, :]).sum(2)
        act = torch.tanh(pre[:, : self.hmax])
        # Flush tiny activations (|a| < 1e-20) to zero: a decaying recurrent loop would
        # otherwise make subnormal floats, which are ~100x slower on common CPUs.
        act = torch.where(act.abs() < 1e-20, 0.0, act)
        if full:
            self.state = act
        else:
            self.state[agents] = act
        return pre[:, self.hmax :].argmax(1)
