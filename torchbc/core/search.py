"""Objective, novelty and random search over many independent runs at once (SPEC §3-4).

Each run has its own task, population, archive and random stream; all runs'
controllers are simulated in one batched rollout per generation. A run stops at
its first success or when its evaluation budget is spent; finished runs are
dropped from the batch as soon as they end, so they stop costing compute. A run's results depend only on (seed, task seed), never on
which other runs share its batch.

    from torchbc.core.search import SearchConfig, run_search
    results = run_search("simple", task_seeds=range(8), method="novelty", bc="xy")
    print(sum(r.solved for r in results), "of", len(results), "solved")
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import torch

from torchbc.core.bcs import BC, BCS, get_bc
from torchbc.core.controllers import (
    N_SCALAR_DRAWS,
    DNNConfig,
    DNNPolicy,
    Genomes,
    init_genomes,
    mutate,
)
from torchbc.errors import UsageError, check_choice, check_float_range, check_int_range
from torchbc.maze import Domain, Maze, get_domain
from torchbc.core.novelty import Archive
from torchbc.rng import RunRandom, run_seed
from torchbc.core.sim import Episodes, World, rollout

METHODS = ("novelty", "fitness", "random")


@dataclass(frozen=True)
class SearchConfig:
    """Settings of one search run (SPEC §3-4 defaults).

    Attributes:
        method: "novelty" (score = kNN novelty under the BC), "fitness" (score =
            minus the distance to the goal) or "random" (a control: every
            generation is a fresh random population).
        pop_size: individuals per generation (= n_parents × children_per_parent).
        n_parents: the best-scoring individuals that reproduce.
        children_per_parent: children each parent produces.
        max_evals: evaluation budget of a run.
        k: nearest neighbours in the novelty score.
        archive_p: probability that an evaluated individual joins the archive.
        archive_max: archive capacity; a newcomer then replaces a random member.
        max_steps: episode length.
    """

    method: str = "novelty"
    pop_size: int = 100
    n_parents: int = 25
    children_per_parent: int = 4
    max_evals: int = 10_000
    k: int = 15
    archive_p: float = 0.01
    archive_max: int = 1000
    max_steps: int = 200

    def __post_init__(self) -> None:
        check_choice("search method", self.method, METHODS)
        check_int_range("pop_size", self.pop_size, 1, 100_000)
        check_int_range("n_parents", self.n_parents, 1, self.pop_size)
        check_int_range("children_per_parent", self.children_per_parent, 1, 100_000)
        if self.n_parents * self.children_per_parent != self.pop_size:
            raise UsageError(
                f"n_parents × children_per_parent = {self.n_parents} × {self.children_per_parent} "
                f"must equal pop_size = {self.pop_size}"
            )
        check_int_range("max_evals", self.max_evals, 1, 10**9)
        check_int_range("k", self.k, 1, 10_000)
        check_float_range("archive_p", self.archive_p, 0.0, 1.0)
        check_int_range("archive_max", self.archive_max, 1, 1_000_000)
        check_int_range("max_steps", self.max_steps, 1, 100_000)


@dataclass(frozen=True)
class Behaviour:
    """One evaluated individual's trajectory: the raw data every BC is computed from.

    states: int32 [max_steps] (-1 after the end); actions: int8 [max_steps] (3 after
    the end); final: (x, y); success: reached the goal.
    """

    states: np.ndarray
    actions: np.ndarray
    final: tuple[int, int]
    success: bool


@dataclass(frozen=True)
class RunResult:
    """What one run reports.

    task_seed: the task; solved: reached the goal within the budget;
    evaluations: evaluations used (up to and including the first success);
    best_fitness: the best fitness seen (0 = solved); first: the behaviour of the
    first evaluated individual; success: that of the successful one (None if unsolved);
    n_connections, n_hidden: topology of the final generation (int arrays).
    """

    task_seed: int
    solved: bool
    evaluations: int
    best_fitness: float
    first: Behaviour
    success: "Behaviour | None"
    n_connections: np.ndarray = field(repr=False)
    n_hidden: np.ndarray = field(repr=False)


def _behaviour(ep: Episodes, i: int) -> Behaviour:
    return Behaviour(
        states=ep.states[i].cpu().numpy().copy(),
        actions=ep.actions[i].cpu().numpy().copy(),
        final=(int(ep.final_xy[i, 0]), int(ep.final_xy[i, 1])),
        success=bool(ep.success[i]),
    )


def _select(scores: torch.Tensor, n_parents: int) -> torch.Tensor:
    """int64 [R, n_parents]: the best-scoring indices per run, earlier index first on ties."""
    order = torch.sort(scores, dim=1, descending=True, stable=True).indices
    return order[:, :n_parents]


def run_search(
    domain: "str | Domain",
    task_seeds: Sequence[int],
    method: str = "novelty",
    bc: "str | BC | None" = "spirit",
    config: "SearchConfig | None" = None,
    dnn: "DNNConfig | None" = None,
    seed: int = 0,
    device: "str | torch.device" = "cpu",
    mazes: "Sequence[Maze] | None" = None,
) -> list[RunResult]:
    """Run one search per task seed, all batched together; results in task order.

    domain: a registered domain name (or Domain); task_seeds: one run per seed;
    method: "novelty", "fitness" or "random"; bc: the BC for novelty (a name from
    torchbc.core.bcs.BCS or a BC instance; ignored otherwise); config, dnn: settings
    (defaults: SPEC); seed: the experiment seed (a run's random stream comes from
    (seed, task seed)); mazes: the tasks, if already generated.
    """
    cfg = replace(config or SearchConfig(), method=method) if method else (config or SearchConfig())
    dom = get_domain(domain)
    dnn = dnn or DNNConfig(n_sensors=dom.n_sensors)
    if dnn.n_sensors != dom.n_sensors:
        raise UsageError(f"dnn.n_sensors={dnn.n_sensors} but domain {dom.name!r} has {dom.n_sensors} sensors")
    task_seeds = [int(s) for s in task_seeds]
    if not task_seeds:
        raise UsageError("task_seeds is empty; give at least one task seed")
    if len(set(task_seeds)) != len(task_seeds):
        raise UsageError("task_seeds has duplicates; each run needs its own task seed")
    bc_obj: BC | None = None
    if cfg.method == "novelty":
        if bc is None:
            raise UsageError("method 'novelty' needs a BC; known: " + ", ".join(sorted(BCS)))
        bc_obj = get_bc(bc) if isinstance(bc, str) else bc
    dev = torch.device(device)
    if mazes is None:
        mazes = dom.tasks(task_seeds, max_steps=cfg.max_steps)
    world = World.from_mazes(mazes, device=dev)
    return _Search(cfg, dnn, bc_obj, world, task_seeds, seed).run()


class _Search:
    """The state of a batch of runs; `run` steps generations until every run ends."""

    def __init__(self, cfg: SearchConfig, dnn: DNNConfig, bc: "BC | None", world: World, seeds: list[int], seed: int):
        self.cfg, self.dnn, self.bc, self.world = cfg, dnn, bc, world
        self.seeds = seeds
        self.dev = world.device
        n = len(seeds)
        self.live = list(range(n))  # run indices still in the batch
        self.rand = RunRandom([run_seed(seed, s) for s in seeds], self.dev)
        self.evals = [0] * n
        self.best = [-float("inf")] * n
        self.first: list[Behaviour | None] = [None] * n
        self.success: list[Behaviour | None] = [None] * n
        self.done = [False] * n
        self.topology: list[tuple[np.ndarray, np.ndarray] | None] = [None] * n
        self.genomes = self._fresh()
        self.ctx = None
        self.archive: Archive | None = None

    def _fresh(self) -> Genomes:
        p, d = self.cfg.pop_size, self.dnn
        u = self.rand.rand(p, d.n_targets * d.n_sources)
        return init_genomes(d, u.reshape(len(self.live) * p, -1))

    def _tasks(self) -> torch.Tensor:
        return torch.tensor(self.live, dtype=torch.int64, device=self.dev)

    def run(self) -> list[RunResult]:
        cfg, p = self.cfg, self.cfg.pop_size
        while self.live:
            r = len(self.live)
            tasks = self._tasks()
            agent_task = tasks.repeat_interleave(p)
            ep = rollout(self.world, agent_task, DNNPolicy(self.dnn, self.genomes, self.world, agent_task), cfg.max_steps)
            fit = ep.fitness(self.world).view(r, p)
            succ = ep.success.view(r, p)
            budget = torch.tensor([cfg.max_evals - self.evals[i] for i in self.live], device=self.dev)
            counted = torch.arange(p, device=self.dev)[None, :] < budget[:, None]  # evaluations within budget
            succ = succ & counted
            best_gen = torch.where(counted, fit, -float("inf")).max(1).values.tolist()
            any_succ = succ.any(1).tolist()
            first_succ = succ.to(torch.int8).argmax(1).tolist()
            ended = []
            for j, run in enumerate(self.live):
                if self.evals[run] == 0:
                    self.first[run] = _behaviour(ep, j * p)
                self.best[run] = max(self.best[run], best_gen[j])
                if any_succ[j]:
                    self.evals[run] += first_succ[j] + 1
                    self.success[run] = _behaviour(ep, j * p + first_succ[j])
                    self.done[run] = True
                else:
                    self.evals[run] += min(p, cfg.max_evals - self.evals[run])
                if self.done[run] or self.evals[run] >= cfg.max_evals:
                    self.topology[run] = (
                        self.genomes.n_connections()[j * p : (j + 1) * p].cpu().numpy(),
                        self.genomes.n_hidden()[j * p : (j + 1) * p].cpu().numpy(),
                    )
                    ended.append(j)
            scores = self._scores(ep, fit, tasks)
            # Every live run draws its generation's random numbers, ended or not,
            # so the streams never depend on the batch.
            parents = _select(scores, cfg.n_parents)  # [R, n_parents]
            u_scalar = self.rand.rand(p, N_SCALAR_DRAWS)
            keep = [j for j in range(r) if j not in set(ended)]
            if not keep:
                break
            if ended:
                self._drop(keep)
                parents = parents[keep]
                u_scalar = u_scalar[keep]
                r = len(keep)
            if cfg.method == "random":
                self.genomes = self._fresh()
                continue
            child_of = parents.repeat_interleave(cfg.children_per_parent, dim=1)  # [R, P]
            flat = (child_of + torch.arange(r, device=self.dev)[:, None] * p).reshape(-1)
            old = self.genomes_kept if ended else self.genomes
            par = old[flat]
            c = self.dnn.n_targets * self.dnn.n_sources  # fixed per run: streams stay batch-independent
            u_w = self.rand.rand(p, 2, c)
            self.genomes = mutate(self.dnn, par, u_scalar.reshape(r * p, -1), u_w.reshape(r * p, 2, c))
        return [
            RunResult(
                task_seed=self.seeds[i],
                solved=self.done[i],
                evaluations=self.evals[i],
                best_fitness=0.0 if self.done[i] else float(self.best[i]),
                first=self.first[i],
                success=self.success[i],
                n_connections=self.topology[i][0],
                n_hidden=self.topology[i][1],
            )
            for i in range(len(self.seeds))
        ]

    def _scores(self, ep: Episodes, fit: torch.Tensor, tasks: torch.Tensor) -> torch.Tensor:
        cfg, r, p = self.cfg, fit.shape[0], fit.shape[1]
        u_add = self.rand.rand(p)
        u_slot = self.rand.rand(p)
        if cfg.method == "fitness":
            return fit
        if cfg.method == "random":
            return torch.zeros_like(fit)
        if self.ctx is None:
            self.ctx = self.bc.context(self.world, tasks)
        feats = self.bc.features(ep, self.ctx, r)
        if self.archive is None:
            self.archive = Archive(r, feats.shape[2], max_size=cfg.archive_max, device=self.dev)
        nov = self.archive.novelty(feats, cfg.k, self.bc.distance)
        self.archive.add(feats, u_add, u_slot, p_add=cfg.archive_p)
        return nov

    def _drop(self, keep: list[int]) -> None:
        """Remove ended runs from the batch state (they never cost compute again)."""
        p = self.cfg.pop_size
        idx = torch.tensor(keep, dtype=torch.int64, device=self.dev)
        agent_idx = (idx[:, None] * p + torch.arange(p, device=self.dev)[None, :]).reshape(-1)
        self.genomes_kept = self.genomes[agent_idx]
        self.live = [self.live[j] for j in keep]
        self.rand = self.rand.subset(keep)
        if self.archive is not None:
            self.archive.features = self.archive.features[idx]
            self.archive.size = self.archive.size[idx]
        if self.ctx is not None:
            self.ctx = _subset_context(self.ctx, idx)


def _subset_context(ctx: object, idx: torch.Tensor) -> object:
    """A BC context restricted to runs `idx`: every per-run tensor field (first dim R) is indexed.

    Feature layouts (e.g. SPIRIT's padded local width) stay the same, so the
    archive's rows remain comparable.
    """
    import dataclasses

    if not dataclasses.is_dataclass(ctx):
        return ctx
    n = None
    for f in dataclasses.fields(ctx):
        v = getattr(ctx, f.name)
        if isinstance(v, torch.Tensor) and v.ndim >= 1:
            n = v.shape[0] if n is None else n
    changes = {}
    for f in dataclasses.fields(ctx):
        v = getattr(ctx, f.name)
        if isinstance(v, torch.Tensor) and v.ndim >= 1 and v.shape[0] == n:
            changes[f.name] = v[idx]
        elif dataclasses.is_dataclass(v):
            changes[f.name] = _subset_context(v, idx)
    return dataclasses.replace(ctx, **changes)
