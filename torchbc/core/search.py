"""Search as an explicit state over many independent runs: `ask` → evaluate → `tell` → `select`.

A `Search` holds R runs at once, each with its own task, population, novelty
archive, random stream and counters (design §5). Its caller evaluates what
`ask()` returns (the simulator and the BC live outside: see `torchbc.core.run`),
reports the behaviours with `tell()`, and keeps the runs that go on with
`select()`; a run stops at its first success or when its budget is spent.

Every run draws its random numbers from its own generator in one fixed order
(design §5.4), written down here and nowhere else:

1. when the run starts: the initial genomes, `rand(P, M·N)`;
2. in each `tell`: `u_add = rand(P)`, `u_slot = rand(P)` (archive additions),
   then `u_scalar = rand(P, dnn.n_scalar_draws)` (structural mutations: N_SCALAR_DRAWS,
   or 9 without hidden biases);
3. in the next `ask`: `rand(P, M·N)` for a fresh population (random search)
   or `u_weight = rand(P, 2, M·N)` (weight mutations of the children).

So a run's results depend only on its own stream, never on which other runs
share its batch, in which order, or when they end.

    search = Search(SearchConfig(), dnn, "novelty", streams, task_seeds, distance=bc.distance)
    while search.n_runs:
        genomes = search.ask()                        # [R·P] genomes, run-major
        ...evaluate them: episodes, fitness [R, P], features [R, P, D]...
        ended = search.tell(episodes, fitness, features)
        search.select([j for j in range(search.n_runs) if j not in ended])
    search.results                                    # {key: RunResult}
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from torchbc.core.controllers import DNNConfig, Genomes, init_genomes, mutate
from torchbc.core.lineage import Lineage, LineageTracker
from torchbc.core.novelty import Archive
from torchbc.core.scorers import Scorer, get_scorer
from torchbc.core.sim import Episodes
from torchbc.errors import UsageError, check_float_range, check_int_range
from torchbc.rng import RunRandom
from torchbc.setting import setting


@dataclass(frozen=True)
class SearchConfig:
    """Settings of one search run (design §4-5 defaults).

    The method (novelty, fitness or random search) is not a setting of its own:
    it is the scorer the search is built with (`torchbc.core.scorers`).

    Attributes:
        pop_size: individuals per generation (= n_parents × children_per_parent).
        n_parents: the best-scoring individuals that reproduce.
        children_per_parent: children each parent produces.
        max_evals: evaluation budget of a run.
        k: nearest neighbours in the novelty score.
        archive_p: probability that an evaluated individual joins the archive.
        archive_max: archive capacity; a newcomer then replaces a random member.
        max_steps: episode length.
    """

    pop_size: int = setting(100, help="individuals per generation (= n_parents × children_per_parent)")
    n_parents: int = setting(25, help="the best-scoring individuals that reproduce")
    children_per_parent: int = setting(4, help="children each parent produces")
    max_evals: int = setting(10_000, help="evaluation budget per run")
    k: int = setting(15, help="nearest neighbours in the novelty score")
    archive_p: float = setting(0.01, help="probability that an evaluated individual joins the novelty archive")
    archive_max: int = setting(1000, help="archive capacity; a newcomer then replaces a random member")
    max_steps: int = setting(200, help="episode length, in steps")

    def __post_init__(self) -> None:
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
    n_connections, n_hidden: topology of the final generation (int arrays);
    lineage: the successful individual's ancestors (searched with `lineages=True` and solved;
    else None); ancestors_peak: the most lineage nodes the run kept (0 without lineages).
    """

    task_seed: int
    solved: bool
    evaluations: int
    best_fitness: float
    first: Behaviour
    success: "Behaviour | None"
    n_connections: np.ndarray = field(repr=False)
    n_hidden: np.ndarray = field(repr=False)
    lineage: "Lineage | None" = field(default=None, repr=False)
    ancestors_peak: int = 0


def behaviour_of(episodes: Episodes, i: int) -> Behaviour:
    """Episode `i` of a batch as a `Behaviour` (NumPy copies)."""
    return Behaviour(
        states=episodes.states[i].cpu().numpy().copy(),
        actions=episodes.actions[i].cpu().numpy().copy(),
        final=(int(episodes.final_xy[i, 0]), int(episodes.final_xy[i, 1])),
        success=bool(episodes.success[i]),
    )


def _no_lineage() -> Lineage:
    return Lineage(np.zeros(0, np.int64), np.zeros((0, 0), np.int32), np.zeros((0, 0), np.int8))


def select_parents(scores: torch.Tensor, n_parents: int) -> torch.Tensor:
    """int64 [R, n_parents]: the best-scoring indices per run, earlier index first on ties."""
    order = torch.sort(scores, dim=1, descending=True, stable=True).indices
    return order[:, :n_parents]


@dataclass
class _Run:
    """Counters and records of one run while it is searched."""

    key: Hashable
    task_seed: int
    evals: int = 0
    best: float = -float("inf")
    first: "Behaviour | None" = None
    success: "Behaviour | None" = None
    done: bool = False
    tracker: "LineageTracker | None" = None
    lineage: "Lineage | None" = None


@dataclass(eq=False)
class Search:
    """The state of R runs searched together; see the module docstring for the protocol.

    Args:
        config: population, selection, archive and budget settings.
        dnn: the controllers' encoding and mutation settings.
        scorer: a registered scorer's name ("novelty", "fitness", "random") or a Scorer.
        streams: one generator seed per run (`torchbc.rng.run_seed(seed, task_seed)`).
        task_seeds: each run's task seed (reported in its RunResult).
        keys: how `results` names each run (default: its task seed); unique.
        distance: the BC's pairwise distance, for scorers that need a BC.
        device: where the genomes and the archive live.
        lineages: record each successful individual's ancestry (`torchbc.core.lineage`; it
            draws nothing and changes no result).

    Attributes (run-major, R = n_runs, P = pop_size):
        genomes: the population last asked for, [R·P].
        archive: the runs' novelty archives (None until a BC's features are told).
        parents: int64 [R, n_parents], the indices selected in the last `tell`;
            child c of run r (in the next `ask`) is a mutant of parents[r, c // children_per_parent].
        results: {key: RunResult} of every run that has ended.
        scores: float32 [R, P], the scores the last `tell` selected parents by (for observers).
        draws: (u_add, u_slot) of the last `tell`, the archive's uniforms [R, P] each (for
            observers that shadow the archive; never read back by the search).
        evaluations: the evaluations counted by every `tell` so far, over all runs
            (within each run's budget; for progress displays, never read by the search).
    """

    config: SearchConfig
    dnn: DNNConfig
    scorer: "str | Scorer"
    streams: Sequence[int]
    task_seeds: Sequence[int]
    keys: "Sequence[Hashable] | None" = None
    distance: Any = None
    device: "str | torch.device" = "cpu"
    lineages: bool = False
    genomes: Genomes = field(init=False)
    archive: "Archive | None" = field(init=False, default=None)
    parents: "torch.Tensor | None" = field(init=False, default=None)
    results: dict = field(init=False, default_factory=dict)
    evaluations: int = field(init=False, default=0)
    scores: "torch.Tensor | None" = field(init=False, default=None)
    draws: "tuple[torch.Tensor, torch.Tensor] | None" = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.scorer = get_scorer(self.scorer)
        if self.scorer.needs_bc and self.distance is None:
            raise UsageError(f"the {self.scorer.name!r} search needs a BC's distance")
        keys = list(self.task_seeds) if self.keys is None else list(self.keys)
        if not (len(self.streams) == len(self.task_seeds) == len(keys)):
            raise UsageError("streams, task_seeds and keys need one entry per run")
        if len(set(keys)) != len(keys):
            raise UsageError("every run needs its own key")
        self.device = torch.device(self.device)
        self._runs = [self._new_run(k, s) for k, s in zip(keys, self.task_seeds)]
        self._rand = RunRandom(list(self.streams), self.device)
        self._u_scalar: "torch.Tensor | None" = None  # [R, P, dnn.n_scalar_draws] of the last tell
        self._pending: list[bool] = [False] * len(keys)  # told, children not yet made
        self._ended: list[int] = []
        self.genomes = self._fresh(self._rand)

    def _new_run(self, key: Hashable, task_seed: int) -> _Run:
        track = self.lineages and not self.scorer.fresh_population  # a fresh population has no parents
        return _Run(key, int(task_seed), tracker=LineageTracker() if track else None)

    @property
    def n_runs(self) -> int:
        return len(self._runs)

    @property
    def evaluations_now(self) -> list[int]:
        """The evaluations each run in the state has counted so far, in batch order."""
        return [r.evals for r in self._runs]

    @property
    def keys_now(self) -> list[Hashable]:
        """The keys of the runs in the state, in batch order."""
        return [r.key for r in self._runs]

    def _fresh(self, rand: RunRandom) -> Genomes:
        """A random initial population for each run of `rand` (draw 1 or 3b of the module docstring)."""
        p, d = self.config.pop_size, self.dnn
        u = rand.rand(p, d.n_targets * d.n_sources)
        return init_genomes(d, u.reshape(len(rand) * p, -1))

    def _rows(self, runs: torch.Tensor) -> torch.Tensor:
        """int64 [len(runs)·P]: the genome rows of batch positions `runs`."""
        p = self.config.pop_size
        return (runs[:, None] * p + torch.arange(p, device=self.device)[None, :]).reshape(-1)

    def ask(self) -> Genomes:
        """The genomes to evaluate next, [R·P] (run r's are rows r·P .. r·P + P − 1).

        Runs told since the last `ask` get their next generation; runs added since
        (`add_runs`) are evaluated with their initial population.
        """
        if self._ended:
            raise UsageError(f"runs at {self._ended} have ended; select() the runs that go on before ask()")
        pend = [j for j, due in enumerate(self._pending) if due]
        if not pend:  # not told since the last ask: the same population
            return self.genomes
        cfg, d, p = self.config, self.dnn, self.config.pop_size
        idx = torch.tensor(pend, dtype=torch.int64, device=self.device)
        rand = self._rand if len(pend) == self.n_runs else self._rand.subset(pend)
        if self.scorer.fresh_population:
            new = self._fresh(rand)
        else:
            child_of = self.parents[idx].repeat_interleave(cfg.children_per_parent, dim=1)  # [R', P]
            flat = (child_of + idx[:, None] * p).reshape(-1)
            c = d.n_targets * d.n_sources  # fixed per run: streams stay batch-independent
            u_w = rand.rand(p, 2, c)
            u_s = self._u_scalar[idx].reshape(len(pend) * p, -1)
            new = mutate(d, self.genomes, u_s, u_w.reshape(len(pend) * p, 2, c), rows=flat)
        self.genomes = new if len(pend) == self.n_runs else self.genomes.put(self._rows(idx), new)
        self._pending = [False] * self.n_runs
        return self.genomes

    def add_runs(
        self, streams: Sequence[int], task_seeds: Sequence[int], keys: "Sequence[Hashable] | None" = None
    ) -> None:
        """Start new runs in the batch (after `select`, before `ask`): their initial population is drawn now.

        A run's results do not depend on when it joins or whom it joins: it draws
        only from its own stream, in the order of the module docstring.
        """
        keys = list(task_seeds) if keys is None else list(keys)
        if not (len(streams) == len(task_seeds) == len(keys)):
            raise UsageError("streams, task_seeds and keys need one entry per run")
        known = set(self.keys_now) | set(self.results)
        if len(set(keys)) != len(keys) or known & set(keys):
            raise UsageError("every run needs its own key")
        if not keys:
            return
        rand = RunRandom(list(streams), self.device)
        n, p = len(keys), self.config.pop_size
        self.genomes = Genomes.cat([self.genomes, self._fresh(rand)])
        self._rand.extend(rand)
        self._runs += [self._new_run(k, s) for k, s in zip(keys, task_seeds)]
        self._pending += [False] * n
        if self.parents is not None:
            self.parents = torch.cat([self.parents, self.parents.new_zeros(n, self.parents.shape[1])])
        if self._u_scalar is not None:
            self._u_scalar = torch.cat([self._u_scalar, self._u_scalar.new_zeros(n, p, self.dnn.n_scalar_draws)])
        if self.archive is not None:
            self.archive = self.archive.extend(n)

    def tell(self, episodes: Episodes, fitness: torch.Tensor, features: "torch.Tensor | None" = None) -> list[int]:
        """Report the evaluation of the last `ask`; returns the batch positions of the runs that ended.

        episodes: the genomes' behaviours, [R·P] in `ask` order; fitness: float32
        [R, P]; features: float32 [R, P, D] from the BC (needed by novelty).
        Evaluations past a run's budget are not counted (nor can they succeed).
        """
        cfg, r, p = self.config, self.n_runs, self.config.pop_size
        if any(self._pending):
            raise UsageError("tell() twice without ask() in between")
        if fitness.shape != (r, p):
            raise UsageError(f"fitness must be [R, P] = [{r}, {p}], got shape {tuple(fitness.shape)}")
        if self.scorer.needs_bc and features is None:
            raise UsageError(f"the {self.scorer.name!r} search needs the BC features of the population")
        budget = torch.tensor([cfg.max_evals - run.evals for run in self._runs], device=fitness.device)
        counted = torch.arange(p, device=fitness.device)[None, :] < budget[:, None]
        succ = episodes.success.view(r, p) & counted
        best_gen = torch.where(counted, fitness, -float("inf")).max(1).values.tolist()
        any_succ = succ.any(1).tolist()
        first_succ = succ.to(torch.int8).argmax(1).tolist()
        ended = []
        before = sum(run.evals for run in self._runs)
        started = [run.evals for run in self._runs]  # each run's clock at this generation's start
        for j, run in enumerate(self._runs):
            if run.evals == 0:
                run.first = behaviour_of(episodes, j * p)
            run.best = max(run.best, best_gen[j])
            if any_succ[j]:
                run.evals += first_succ[j] + 1
                run.success = behaviour_of(episodes, j * p + first_succ[j])
                run.done = True
                if self.lineages:
                    slot = first_succ[j] // cfg.children_per_parent
                    run.lineage = run.tracker.ancestors(slot) if run.tracker is not None else _no_lineage()
            else:
                run.evals += min(p, cfg.max_evals - run.evals)
            if run.done or run.evals >= cfg.max_evals:
                ended.append(j)
                self.results[run.key] = self._result(run, j)
        self.evaluations += sum(run.evals for run in self._runs) - before
        u_add, u_slot = self._rand.rand(p), self._rand.rand(p)
        if self.scorer.needs_bc and self.archive is None:
            self.archive = Archive(r, features.shape[2], max_size=cfg.archive_max, device=self.device)
        scores = self.scorer.score(fitness, features, self.archive, self.distance, cfg.k)
        if self.scorer.needs_bc:
            self.archive.add(features, u_add, u_slot, p_add=cfg.archive_p)
        self.parents = select_parents(scores, cfg.n_parents)
        if self.lineages:
            self._track(episodes, started, ended)
        self.scores, self.draws = scores, (u_add, u_slot)
        self._u_scalar = self._rand.rand(p, self.dnn.n_scalar_draws)
        self._pending = [True] * r
        self._ended = ended
        return ended

    def _track(self, episodes: Episodes, started: list[int], ended: list[int]) -> None:
        """Add the selected parents of the runs that go on to their lineage trackers (a copy; draws nothing)."""
        gone = set(ended)
        go = [j for j, run in enumerate(self._runs) if run.tracker is not None and j not in gone]
        if not go:
            return
        cfg, p = self.config, self.config.pop_size
        idx = torch.tensor(go, dtype=torch.int64, device=self.parents.device)
        sel = self.parents[idx]  # [R', n_parents]
        rows = (sel + idx[:, None] * p).reshape(-1).to(episodes.states.device)
        steps = episodes.states.shape[1]
        states = episodes.states[rows].reshape(len(go), cfg.n_parents, steps).cpu().numpy()
        actions = episodes.actions[rows].reshape(len(go), cfg.n_parents, steps).cpu().numpy()
        slots = (sel // cfg.children_per_parent).cpu().numpy()
        for i, j in enumerate(go):
            run = self._runs[j]
            run.tracker.advance(started[j], slots[i] if started[j] > 0 else None, states[i], actions[i])

    def _result(self, run: _Run, j: int) -> RunResult:
        p = self.config.pop_size
        return RunResult(
            task_seed=run.task_seed,
            solved=run.done,
            evaluations=run.evals,
            best_fitness=0.0 if run.done else float(run.best),
            first=run.first,
            success=run.success,
            n_connections=self.genomes.n_connections()[j * p : (j + 1) * p].cpu().numpy(),
            n_hidden=self.genomes.n_hidden()[j * p : (j + 1) * p].cpu().numpy(),
            lineage=run.lineage,
            ancestors_peak=run.tracker.peak if run.tracker is not None else 0,
        )

    def select(self, keep: Sequence[int]) -> None:
        """Keep only the runs at batch positions `keep` (in that order); the others leave the state."""
        keep = [int(j) for j in keep]
        if any(not 0 <= j < self.n_runs for j in keep) or len(set(keep)) != len(keep):
            raise UsageError(f"select() needs distinct batch positions in 0 to {self.n_runs - 1}, got {keep}")
        idx = torch.tensor(keep, dtype=torch.int64, device=self.device)
        self.genomes = self.genomes[self._rows(idx)]
        self._runs = [self._runs[j] for j in keep]
        self._rand = self._rand.subset(keep)
        if self.archive is not None:
            self.archive = self.archive.select(idx)
        if self.parents is not None:
            self.parents = self.parents[idx]
        if self._u_scalar is not None:
            self._u_scalar = self._u_scalar[idx]
        self.scores = self.draws = None  # they described the runs before the selection
        self._pending = [self._pending[j] for j in keep]
        self._ended = [keep.index(j) for j in self._ended if j in keep]
