"""Driving searches: many runs, one per (method, task), batched so the batch stays full.

    from torchbc.core.run import run_search
    results = run_search("simple", task_seeds=range(8), method="novelty", bc="xy")
    print(sum(r.solved for r in results), "of", len(results), "solved")

`run_jobs` is the general driver: a queue of jobs (a job is one run: a method
and a task), at most `slots` of them searched at once. Each generation every
live run's genomes go through one batched rollout; each method's runs are
scored by their own `Search` (its scorer, BC and archives); a run that ends
leaves the batch at once and the next job in the queue takes its slot, of
whichever method, so the batch stays full until the queue runs dry. Since
every run draws only from its own random stream (design §5.4), when and next
to whom a run is searched never changes its result. `run_search` is the case
of one method with every run in the batch from the start.

`run_jobs(..., progress=f)` calls `f(Step(...))` once per generation with what
that generation did (evaluations, runs ended and solved, budget left unspent);
it only reads counters, so results are the same with and without it.
`run_jobs(..., observe=f)` calls `f(Generation(...))` once per method and
generation, after `tell` and before the ended runs leave: what diagnostics
read (`torchbc.experiment.diagnose`). It must not modify what it is given.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import astuple, dataclass, fields, replace
from typing import Any

import torch

from torchbc.core.bcs import BC, BCS, get_bc, select_context
from torchbc.core.controllers import DNNConfig, Genomes
from torchbc.core.policy import DNNPolicy
from torchbc.core.rollout import rollout
from torchbc.core.scorers import get_scorer
from torchbc.core.search import RunResult, Search, SearchConfig
from torchbc.core.sim import Episodes, World
from torchbc.errors import UsageError, check_int_range
from torchbc.maze import Domain, Maze, get_domain
from torchbc.rng import run_seed


@dataclass(frozen=True)
class Job:
    """One run to do: `key` names its result, `group` its method (a key of run_jobs' `methods`)."""

    key: Hashable
    group: Hashable
    task_seed: int


@dataclass(frozen=True)
class Step:
    """What some generations of searching did, for progress displays (never read back by a search).

    evaluations: evaluations counted (within each run's budget); ended: runs that
    ended; solved: how many of those solved their task; unused: the budget the
    ended runs left unspent (Σ max_evals − evaluations, > 0 only for solved runs).
    Over a whole queue of runs the steps add up to Σ evaluations of the results,
    so `runs × max_evals − Σ unused` is exactly the evaluations the queue does.
    """

    evaluations: int = 0
    ended: int = 0
    solved: int = 0
    unused: int = 0

    def __add__(self, other: "Step") -> "Step":
        return Step(*(a + b for a, b in zip(astuple(self), astuple(other))))

    def __sub__(self, other: "Step") -> "Step":
        return Step(*(a - b for a, b in zip(astuple(self), astuple(other))))

    @classmethod
    def of_results(cls, results: "Sequence[RunResult]", max_evals: int) -> "Step":
        """The step of finished runs as a whole (what their generations add up to)."""
        return cls(
            evaluations=sum(r.evaluations for r in results),
            ended=len(results),
            solved=sum(bool(r.solved) for r in results),
            unused=sum(max_evals - r.evaluations for r in results),
        )


@dataclass(frozen=True)
class Generation:
    """One method's generation, as an observer of `run_jobs` sees it (read-only).

    group: the method (a key of run_jobs' `methods`); keys: the job key of each run,
    in batch order (R runs); episodes: their [R·P] episodes, run-major; fitness:
    float32 [R, P]; features: the BC's [R, P, D] (None without a BC); search: the
    method's Search after `tell` (its `scores`, `draws`, `archive`, `config`);
    bc, ctx: the BC and its context for these runs; world: the batch's World;
    tasks: int64 [R], each run's task in `world`; ended: batch positions of the
    runs that end with this generation.
    """

    group: Hashable
    keys: list
    episodes: Episodes
    fitness: torch.Tensor
    features: "torch.Tensor | None"
    search: Search
    bc: "BC | None"
    ctx: Any
    world: World
    tasks: torch.Tensor
    ended: list


def _rows(episodes: Episodes, lo: int, hi: int) -> Episodes:
    """Episodes lo .. hi − 1 of a batch."""
    return Episodes(**{f.name: getattr(episodes, f.name)[lo:hi] for f in fields(Episodes)})


class _Group:
    """The runs of one method in the batch: their Search, BC, and World tasks."""

    def __init__(self, scorer: Any, bc: "BC | None", ctx_all: Any, device: torch.device) -> None:
        self.scorer, self.bc, self.ctx_all = scorer, bc, ctx_all
        self.search: Search | None = None
        self.tasks = torch.zeros(0, dtype=torch.int64, device=device)
        self.ctx: Any = None

    @property
    def n_runs(self) -> int:
        return self.search.n_runs if self.search is not None else 0

    def set_tasks(self, tasks: torch.Tensor) -> None:
        self.tasks = tasks
        self.ctx = select_context(self.ctx_all, tasks) if self.bc is not None else None


def run_jobs(
    domain: "str | Domain",
    jobs: Sequence[Job],
    methods: Mapping[Hashable, tuple[str, "str | BC | None"]],
    slots: int,
    config: "SearchConfig | None" = None,
    dnn: "DNNConfig | None" = None,
    seed: int = 0,
    device: "str | torch.device" = "cpu",
    mazes: "Sequence[Maze] | None" = None,
    progress: "Callable[[Step], None] | None" = None,
    observe: "Callable[[Generation], None] | None" = None,
    lineages: bool = False,
) -> dict[Hashable, RunResult]:
    """Every job's run, at most `slots` at once, refilling the batch from the queue in job order.

    methods: group → (scorer name, BC or BC name or None); jobs: in the order they
    start; mazes: the tasks of the jobs' distinct task seeds in order of first
    appearance, if already generated; progress: called once per generation with
    its `Step` (it sees counters only, so it never changes a result); observe: called
    once per method and generation with its `Generation` (read-only); lineages: record each
    successful individual's ancestry (RunResult.lineage; changes no result). A BC with
    `restage` (`torchbc.core.staged.StagedBC`) is told each run's evaluations spent before
    every generation. Returns {job key: RunResult}.
    """
    cfg = config or SearchConfig()
    dom = get_domain(domain)
    dnn = replace(dnn or DNNConfig(), n_sensors=dom.n_sensors)  # the domain sets the inputs
    check_int_range("slots", slots, 1)
    keys = [j.key for j in jobs]
    if len(set(keys)) != len(keys):
        raise UsageError("every job needs its own key")
    specs = {}
    for name, (method, bc) in methods.items():
        scorer = get_scorer(method)
        if scorer.needs_bc and bc is None:
            raise UsageError(f"method {scorer.name!r} needs a BC; known: " + ", ".join(sorted(BCS)))
        specs[name] = (scorer, (get_bc(bc) if isinstance(bc, str) else bc) if scorer.needs_bc else None)
    for j in jobs:
        if j.group not in specs:
            raise UsageError(f"job {j.key!r} names method {j.group!r}, which is not among {list(specs)}")
    seeds = list(dict.fromkeys(int(j.task_seed) for j in jobs))
    dev = torch.device(device)
    if mazes is None:
        mazes = dom.tasks(seeds, max_steps=cfg.max_steps)
    if len(mazes) != len(seeds):
        raise UsageError(f"{len(mazes)} mazes given for {len(seeds)} distinct task seeds")
    world = World.from_mazes(mazes, device=dev)
    world_task = {s: i for i, s in enumerate(seeds)}
    all_tasks = torch.arange(len(seeds), dtype=torch.int64, device=dev)
    groups = {
        name: _Group(scorer, bc, bc.context(world, all_tasks) if bc else None, dev)
        for name, (scorer, bc) in specs.items()
    }
    queue, results, p = deque(jobs), {}, cfg.pop_size

    def refill() -> None:
        start: dict[Hashable, list[Job]] = {}
        live = sum(g.n_runs for g in groups.values())
        while queue and live < slots:
            job = queue.popleft()
            start.setdefault(job.group, []).append(job)
            live += 1
        for name, new in start.items():
            g = groups[name]
            streams = [run_seed(seed, j.task_seed) for j in new]
            task_seeds = [j.task_seed for j in new]
            if g.search is None:
                g.search = Search(
                    cfg,
                    dnn,
                    g.scorer,
                    streams,
                    task_seeds,
                    keys=[j.key for j in new],
                    distance=g.bc.distance if g.bc else None,
                    device=dev,
                    lineages=lineages,
                )
            else:
                g.search.add_runs(streams, task_seeds, keys=[j.key for j in new])
            more = torch.tensor([world_task[j.task_seed] for j in new], dtype=torch.int64, device=dev)
            g.set_tasks(torch.cat([g.tasks, more]))

    refill()
    while any(g.n_runs for g in groups.values()):
        named = [(k, g) for k, g in groups.items() if g.n_runs]
        active = [g for _, g in named]
        genomes = Genomes.cat([g.search.ask() for g in active])
        agent_task = torch.cat([g.tasks.repeat_interleave(p) for g in active])
        episodes = rollout(world, agent_task, DNNPolicy(dnn, genomes, world, agent_task), cfg.max_steps)
        fitness = episodes.fitness(world)
        lo = 0
        evals_before = sum(g.search.evaluations for g in active)
        finished: list[RunResult] = []
        for name, g in named:
            n = g.n_runs
            ep = _rows(episodes, lo, lo + n * p)
            if g.bc is not None and hasattr(g.bc, "restage"):  # a BC that changes with the evaluations spent
                g.ctx = g.bc.restage(g.ctx, g.search.evaluations_now, p, g.search.archive)
            features = g.bc.features(ep, g.ctx, n) if g.bc is not None else None
            fit = fitness[lo : lo + n * p].view(n, p)
            ended = g.search.tell(ep, fit, features)
            lo += n * p
            if observe is not None:
                keys = list(g.search.keys_now)
                observe(Generation(name, keys, ep, fit, features, g.search, g.bc, g.ctx, world, g.tasks, ended))
            if ended:
                gone = set(ended)
                keep = [j for j in range(n) if j not in gone]
                for j in ended:
                    key = g.search.keys_now[j]
                    results[key] = g.search.results[key]
                    finished.append(results[key])
                g.search.select(keep)
                g.set_tasks(g.tasks[torch.tensor(keep, dtype=torch.int64, device=dev)])
        if progress is not None:
            done = Step.of_results(finished, cfg.max_evals)
            progress(replace(done, evaluations=sum(g.search.evaluations for g in active) - evals_before))
        refill()
    return results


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
    method: a registered scorer ("novelty", "fitness", "random"); bc: the BC for
    novelty (a name from torchbc.core.bcs.BCS or a BC instance; ignored by the
    other methods); config, dnn: settings (defaults: design §4-5); seed: the
    experiment seed (a run's random stream comes from (seed, task seed));
    mazes: the tasks, if already generated.
    """
    task_seeds = [int(s) for s in task_seeds]
    if not task_seeds:
        raise UsageError("task_seeds is empty; give at least one task seed")
    if len(set(task_seeds)) != len(task_seeds):
        raise UsageError("task_seeds has duplicates; each run needs its own task seed")
    jobs = [Job(s, method, s) for s in task_seeds]
    out = run_jobs(domain, jobs, {method: (method, bc)}, len(jobs), config, dnn, seed, device, mazes)
    return [out[s] for s in task_seeds]
