"""The batched DNN controllers as a simulator policy (design §4.2).

See `torchbc.core.controllers` for the network semantics. On the CPU a rollout hands the whole
batch to `kernels.dnn_rollout` (`DNNPolicy.run_episodes`): every episode in one compiled call, in
torchbc's own float32 order (the kernel's docstring), so the same bits on every CPU. Elsewhere
(a CUDA device) the rollout steps the batch with `DNNPolicy.__call__`, the same network in torch
operations: sums in the device's order and torch's tanh, so its episodes are statistically
equivalent to the CPU's, not identical (design §11). `tests/core/test_policy.py` checks the kernel
bit for bit against a NumPy reference of its order, and the torch step against it statistically.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import torch

from torchbc import kernels
from torchbc.core.controllers import DNNConfig, Genomes

if TYPE_CHECKING:
    from torchbc.core.sim import World

_BLOCK = 1024  # agents whose input tables the torch step builds at once (bounds its memory)
_MIN_PER_THREAD = 256  # fewest agents worth a thread of their own in run_episodes


class DNNPolicy:
    """The controllers of `genomes` (genome b runs in World task `task[b]`) as a policy.

    `skip_cycles`: whether the CPU kernel ends an episode early once it cycles (the same
    episodes either way; False computes every step, for tests and measurements).
    """

    skip_cycles: bool = True

    def __init__(self, cfg: DNNConfig, genomes: Genomes, world: "World", task: torch.Tensor) -> None:
        self.cfg, self.genomes, self.world, self.task = cfg, genomes, world, task
        self._eager: "_TorchStep | None" = None

    @property
    def whole_episodes(self) -> bool:
        """Whether a rollout of this policy runs its episodes in one kernel call (the CPU)."""
        return self.genomes.weight.device.type == "cpu"

    def run_episodes(self, sense: torch.Tensor, nxt: torch.Tensor, gpose: torch.Tensor, max_steps: int) -> tuple:
        """(states int32 [B, max_steps], actions int8 [B, max_steps], final pose int32 [B], length int64 [B])
        of every agent's episode from global poses `gpose`, by kernels.dnn_rollout (on up to
        torch.get_num_threads() threads, over disjoint agents: the same records whatever their number)."""
        kernels.require("a DNN rollout on the CPU")
        g = self.genomes
        b = len(g)
        weight = g.weight.to(torch.float32).contiguous().numpy()
        live = g.hidden.contiguous().numpy()
        states = torch.empty((b, max_steps), dtype=torch.int32)
        actions = torch.empty((b, max_steps), dtype=torch.int8)
        final = torch.empty(b, dtype=torch.int32)
        length = torch.empty(b, dtype=torch.int64)
        arrays = (weight, live, self.cfg.n_sensors, gpose.numpy(), sense.numpy(), nxt.numpy(), self.skip_cycles)
        out = (states.numpy(), actions.numpy(), final.numpy(), length.numpy())
        n = max(1, min(torch.get_num_threads(), b // _MIN_PER_THREAD))
        bounds = [b * i // n for i in range(n + 1)]
        if n == 1:
            kernels.dnn_rollout(*arrays, 0, b, *out)
        else:  # the kernel holds no GIL
            with ThreadPoolExecutor(n) as pool:
                for f in [
                    pool.submit(kernels.dnn_rollout, *arrays, lo, hi, *out) for lo, hi in zip(bounds, bounds[1:])
                ]:
                    f.result()
        return states, actions, final, length

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        """The actions of agents `agents` (distinct batch indices) in sensor states `states`, one step, by
        torch operations (hidden activations persist across calls): the path of devices without the kernels."""
        if self._eager is None:
            self._eager = _TorchStep(self.cfg, self.genomes, self.world, self.task)
        return self._eager(states, agents)


class _TorchStep:
    """One step of every agent in torch operations (design §4.2): the input part tabulated per agent over
    its task's states, then the recurrent part over the hidden slots up to the batch's highest live one."""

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
        shifts = torch.arange(cfg.n_sensors, device=dev)
        bits = ((states.to(torch.int64)[:, :, None] >> shifts) & 1).to(torch.float32)
        bits = torch.cat([bits, torch.ones_like(bits[:, :, :1])], 2)  # [U, S, ni]
        table = torch.empty(b, states.shape[1], rows.shape[1], device=dev)
        for lo in range(0, b, _BLOCK):
            hi = min(b, lo + _BLOCK)
            table[lo:hi] = torch.bmm(bits[inverse[lo:hi]], rows[lo:hi, :, :ni].transpose(1, 2))
        self.hmax, self.s_max = hmax, states.shape[1]
        self.lut = lut.reshape(-1)
        self.lut_offset = (inverse * world.n_states).to(torch.int64)
        self.table = table.reshape(b * self.s_max, -1)
        self.w_rec = rows[:, :, ni : ni + hmax].contiguous()
        self.h = torch.zeros(b, hmax, device=dev)

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        local = self.lut[self.lut_offset[agents] + states.clamp(min=0).to(torch.int64)]
        pre = self.table[agents * self.s_max + local]
        if self.hmax:
            prev = self.h[agents]
            pre = pre + (self.w_rec[agents] * prev[:, None, :]).sum(2)
            act = torch.tanh(pre[:, : self.hmax])
            self.h[agents] = torch.where(act.abs() < 1e-20, 0.0, act)
        return pre[:, self.hmax :].argmax(1)
