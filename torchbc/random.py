"""Per-run random streams for batched search.

Each search run owns a `torch.Generator` seeded from (experiment seed, run id),
and every generation draws the same shapes from it in the same order. So a
run's random numbers never depend on how many other runs share its batch or on
their order. Draws are made on the CPU and moved to the compute device, so the
random numbers are the same on every device too.
"""

from __future__ import annotations

import torch

from ._rng import stable_key


def run_seed(seed: int, run_id: int) -> int:
    """The 63-bit generator seed of run `run_id` in an experiment seeded by `seed`."""
    return stable_key("torchbc-run-v1", seed, run_id) >> 1


class RunRandom:
    """One generator per run; `rand(*shape)` gives float32 [R, *shape] uniforms in [0, 1)."""

    def __init__(self, seeds: "list[int]", device: "str | torch.device" = "cpu") -> None:
        self.generators = [torch.Generator().manual_seed(s) for s in seeds]
        self.device = torch.device(device)

    def __len__(self) -> int:
        return len(self.generators)

    def rand(self, *shape: int) -> torch.Tensor:
        out = torch.stack([torch.rand(shape, generator=g) for g in self.generators])
        return out.to(self.device)

    def subset(self, keep: "list[int]") -> "RunRandom":
        """The streams of runs `keep` (they continue where they are)."""
        new = RunRandom([], self.device)
        new.generators = [self.generators[i] for i in keep]
        return new

    def get_state(self) -> list[torch.Tensor]:
        return [g.get_state() for g in self.generators]

    def set_state(self, states: list[torch.Tensor]) -> None:
        for g, s in zip(self.generators, states):
            g.set_state(s)
