"""Emitters and the ask/tell loop of a pyribs search on one `MazeTask`, with torchbc's evaluation count.

`run` counts evaluations as torchbc's own search does (design §5.1): solutions
are counted in the order the scheduler asked for them, and the search stops at
the first one that reaches the goal, counting it and those before it, or when
`max_evals` are spent. The batch that holds the first success is still told to
the scheduler, so the archive holds the solution that solved the task.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from torchbc.errors import check_float_range, check_int_range
from torchbc.ribs.archive import RefitReport, refit, require_ribs
from torchbc.ribs.task import Evaluation, MazeTask


def es_emitters(
    archive: Any,
    n: int = 3,
    batch_size: int = 12,
    sigma0: float = 1.0,
    ranker: str = "nov",
    seed: int = 0,
    **kwargs: Any,
) -> list:
    """`n` `ribs.emitters.EvolutionStrategyEmitter`s (CMA-ES) from x0 = 0 with step size `sigma0`.

    ranker: "nov" (novelty, for a ProximityArchive: novelty search) or any pyribs
    ranker name, e.g. "2imp" for CMA-ME on a CVT archive. Emitter i is seeded
    `seed * 1000 + i`. kwargs go to every emitter (e.g. `selection_rule`, `restart_rule`).
    """
    ribs = require_ribs()
    n = check_int_range("n", n, 1, 1000)
    return [
        ribs.emitters.EvolutionStrategyEmitter(
            archive,
            x0=np.zeros(archive.solution_dim),
            sigma0=check_float_range("sigma0", sigma0, 0.0, None),
            ranker=ranker,
            batch_size=check_int_range("batch_size", batch_size, 2, 100_000),
            seed=seed * 1000 + i,
            **kwargs,
        )
        for i in range(n)
    ]


def scheduler(archive: Any, emitters: list) -> Any:
    """A `ribs.schedulers.Scheduler` over `archive` and `emitters`."""
    return require_ribs().schedulers.Scheduler(archive, emitters)


@dataclass
class RunLog:
    """The outcome of `run`.

    Attributes:
        solved: whether a solution reached the goal.
        evaluations: solutions counted (design §5.1: up to and including the first success).
        best_objective: the highest objective seen (0 once solved).
        iterations: ask/tell rounds.
        archive_size: entries in the scheduler's archive at the end.
        refits: the report of each `refit`, in order.
    """

    solved: bool = False
    evaluations: int = 0
    best_objective: float = -np.inf
    iterations: int = 0
    archive_size: int = 0
    refits: list[RefitReport] = field(default_factory=list)


def run(
    sched: Any,
    task: MazeTask,
    max_evals: int = 5_000,
    refit_every: int = 0,
    on_iteration: "Callable[[int, Evaluation, RunLog], None] | None" = None,
) -> RunLog:
    """Ask, evaluate on `task`, tell, until solved or `max_evals` solutions are spent.

    refit_every: every this many iterations, `refit` the task's learned measure
    map on the archive and re-embed it (0: never; needs a learnable map, such as
    `AutoencoderCode`). on_iteration(i, evaluation, log) is called after each tell.
    """
    max_evals = check_int_range("max_evals", max_evals, 1, None)
    refit_every = check_int_range("refit_every", refit_every, 0, None)
    log = RunLog()
    while log.evaluations < max_evals:
        solutions = sched.ask()
        ev = task.evaluate(solutions)
        counted = min(len(solutions), max_evals - log.evaluations)
        hit = ev.first_solved
        sched.tell(ev.objective, ev.measures, **ev.fields)
        log.iterations += 1
        log.best_objective = max(log.best_objective, float(ev.objective[:counted].max()))
        if hit is not None and hit < counted:
            log.evaluations += hit + 1
            log.solved = True
        else:
            log.evaluations += counted
        log.archive_size = len(sched.archive)
        if on_iteration is not None:
            on_iteration(log.iterations, ev, log)
        if log.solved:
            break
        if refit_every and log.iterations % refit_every == 0:
            log.refits.append(refit(sched.archive, task))
    log.archive_size = len(sched.archive)
    return log
