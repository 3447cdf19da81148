"""A BC that changes during a run: weighted SPIRIT whose weights follow the evaluations spent (docs/beyond.md).

`StagedBC` holds K weight vectors and the evaluation counts at which each begins. A run at
`e` evaluations spent (counted before its present generation) uses stage `stage(e)`, the
last stage whose start is ≤ e. Runs in one batch are at different counts, so the stage is
per run: `restage` sets it in the context before each generation's features are computed
(`torchbc.core.run.run_jobs` calls it for any BC that has it), from the run's own count
only, so it is the same for every batch size, worker and resume.

The archive stays consistent: a feature vector is `[w_stage ⊙ f, f]`, the weighted features
(which the distance compares) followed by the raw base features (which it ignores), so when
a run's stage changes, `restage` re-embeds its archive members as `w_new ⊙ f` from their own
raw half, the same floats as if they had been computed under the new stage (the pyribs
archive's `refit`, done in place). Nothing here draws random numbers.

    bc = StagedBC(stages=torch.stack([w_i2s, w_xs]), starts=[0, 5000])   # I2S, then XS from 5,000
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch

from torchbc.core.bcs import BC, get_bc, select_context
from torchbc.core.sim import Episodes, World
from torchbc.errors import UsageError


@dataclass(frozen=True, eq=False)
class StagedContext:
    """The base BC's context, every stage's weights in its layout, and each run's stage now.

    weights: float32 [K, R, D]; stage: int64 [R] (0 until `restage` says otherwise).
    """

    base: Any
    weights: torch.Tensor
    stage: torch.Tensor

    @property
    def n_runs(self) -> int:
        return self.weights.shape[1]

    def select(self, idx: torch.Tensor) -> "StagedContext":
        """The context of runs `idx` only."""
        return StagedContext(select_context(self.base, idx), self.weights[:, idx], self.stage[idx])


class StagedBC(BC):
    """`w_stage(e) ⊙ f(x)` of a Euclidean base BC, the stage chosen by the evaluations e a run has spent.

    base: a Euclidean BC or its registered name (default `spirit`).
    stages: float [K, n], one weight vector over the base's global features per stage.
    starts: int [K], the evaluations at which each stage begins: starts[0] = 0, increasing.
    labels: optional names of the stages (for figures and summaries).

    Features are float32 [R, P, 2·D]: the weighted features, then the raw base features
    (see the module docstring); `distance` compares the first half with the base's distance.
    """

    name = "staged"
    euclidean = False  # the distance reads half of the features: not a base for WeightedBC

    def __init__(
        self,
        stages: "torch.Tensor | Sequence",
        starts: Sequence[int],
        base: "BC | str" = "spirit",
        labels: "Sequence[str] | None" = None,
    ) -> None:
        self.base = get_bc(base) if isinstance(base, str) else base
        if not self.base.euclidean:
            raise UsageError(f"the staged BC needs a Euclidean base BC, got {self.base.name!r}")
        w = torch.as_tensor(stages, dtype=torch.float32)
        if w.ndim != 2 or w.shape[0] < 1:
            raise UsageError(f"stages must be [K, n] with K ≥ 1, got shape {tuple(w.shape)}")
        starts = [int(s) for s in starts]
        if len(starts) != w.shape[0] or starts[0] != 0 or any(b <= a for a, b in zip(starts, starts[1:])):
            raise UsageError(f"starts must give each of the {w.shape[0]} stages a start, from 0, increasing: {starts}")
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
            raise UsageError("stage weights must be finite and non-negative")
        self.stages, self.starts = w, tuple(starts)
        self.labels = tuple(labels) if labels is not None else tuple(f"stage {k}" for k in range(len(starts)))

    @property
    def n_stages(self) -> int:
        return len(self.starts)

    def stage(self, evals: int) -> int:
        """The stage of a run that has spent `evals` evaluations (the last one whose start is ≤ evals)."""
        return max(0, bisect.bisect_right(self.starts, int(evals)) - 1)

    def context(self, world: World, tasks: torch.Tensor) -> StagedContext:
        tasks = torch.as_tensor(tasks, dtype=torch.int64).reshape(-1)
        base_ctx = self.base.context(world, tasks)
        n = self.base.n_features(base_ctx)
        if n is not None and self.stages.shape[1] != n:
            raise UsageError(
                f"the stage weights have {self.stages.shape[1]} entries; the {self.base.name!r} BC has {n}"
            )
        views = [self.base.weight_view(w.to(world.device), base_ctx).expand(tasks.numel(), -1) for w in self.stages]
        weights = torch.stack(views).to(torch.float32).contiguous()
        return StagedContext(base_ctx, weights, torch.zeros(tasks.numel(), dtype=torch.int64, device=world.device))

    def restage(self, ctx: StagedContext, evals: Sequence[int], pop_size: int, archive: Any) -> StagedContext:
        """The context for a generation whose runs have spent `evals` [R]; re-embeds the archives whose stage changed.

        A run that goes on counted exactly `pop_size` evaluations in its previous generation, so its
        archive was embedded under stage(e − pop_size); where that differs from stage(e), every
        member becomes `w_new ⊙ f` from its raw half (in place, in `archive.features`).
        """
        if len(evals) != ctx.n_runs:
            raise UsageError(f"{len(evals)} evaluation counts for {ctx.n_runs} runs")
        now = [self.stage(e) for e in evals]
        if archive is not None:
            changed = [j for j, e in enumerate(evals) if e > 0 and self.stage(e - pop_size) != now[j]]
            if changed:
                d = archive.features.shape[2] // 2
                idx = torch.tensor(changed, dtype=torch.int64, device=archive.features.device)
                w = ctx.weights[
                    torch.tensor([now[j] for j in changed], device=ctx.weights.device), idx.to(ctx.weights.device)
                ]
                rows = archive.features[idx]
                archive.features[idx] = torch.cat(
                    [rows[:, :, d:] * w.to(rows.device)[:, None, :], rows[:, :, d:]], dim=2
                )
        return replace(ctx, stage=torch.tensor(now, dtype=torch.int64, device=ctx.stage.device))

    def features(self, episodes: Episodes, ctx: StagedContext, n_runs: int) -> torch.Tensor:
        f = self.base.features(episodes, ctx.base, n_runs)
        w = ctx.weights[ctx.stage, torch.arange(ctx.n_runs, device=ctx.weights.device)]  # [R, D]
        return torch.cat([f * w[:, None, :].to(f.device), f], dim=2)

    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        d = a.shape[2] // 2
        return self.base.distance(a[:, :, :d], b[:, :, :d])

    def n_features(self, ctx: StagedContext) -> "int | None":
        return self.base.n_features(ctx.base)

    def weight_view(self, w: torch.Tensor, ctx: StagedContext) -> torch.Tensor:
        return self.base.weight_view(w, ctx.base)
