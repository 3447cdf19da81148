"""Shards of search runs, and where they run: this process, worker processes, or Ray.

A shard is one queue of runs searched as one batch: one domain, its methods and
BCs, a list of (method, task seed) jobs. `train.py`, `evaluate.py` and the task
stream cut their work into shards (`blocks`: as equal as can be, as many as the
executor runs at once or a multiple of it, so the last ones balance) and merge
what comes back; an executor decides where the shards run:

- `LocalExecutor`: one after another in this process (`--workers 1`);
- `torchbc.experiment.pool.PoolExecutor`: on N worker processes of this machine,
  one thread each (`--workers N`, the default: every core the process may run on);
- `torchbc.experiment.distributed.RayExecutor`: on a Ray cluster (`--ray`).

Because every run's random stream comes from (experiment seed, task seed)
alone, how runs are grouped or where they run never changes a result: the files
are the same for every executor and worker count, in any order of completion.

Progress: `executor.map(shards, progress=f)` calls `f(shard, step)` as the
shard's generations go by (`torchbc.core.run.Step`); over a shard the steps add
up exactly to its results. Progress only reads counters: results are the same
with and without it.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from torchbc.core.controllers import DNNConfig
from torchbc.core.run import Job, Step, run_jobs
from torchbc.core.search import RunResult, SearchConfig

if TYPE_CHECKING:
    from torchbc.maze import Domain

Progress = Callable[["Shard", Step], None]
"""progress(shard, step): what some generations of `shard` did (see the module docstring)."""


@dataclass(frozen=True)
class Shard:
    """A queue of runs on one domain, searched as one batch that stays full (torchbc.core.run.run_jobs).

    index: its place in the caller's list; jobs: (method label, task seed) of
    every run, in the order they start; methods: (label, scorer, BC) of each
    method, the BC a registered name, a BC object or None; slots: runs searched
    at once (0: every run from the start); tag: the caller's label for it; lineages: record the
    successful individuals' ancestry (RunResult.lineage).
    """

    index: int
    domain: "str | Domain"
    jobs: tuple[tuple[Any, int], ...]
    methods: tuple[tuple[Any, str, Any], ...]
    config: SearchConfig
    seed: int
    dnn: DNNConfig = DNNConfig()
    slots: int = 0
    tag: Any = None
    lineages: bool = False

    @property
    def n_runs(self) -> int:
        return len(self.jobs)

    @property
    def domain_name(self) -> str:
        return self.domain if isinstance(self.domain, str) else self.domain.name

    def describe(self) -> str:
        """How errors name it: 'shard 3 (complex, 64 runs)'."""
        return f"shard {self.index} ({self.domain_name}, {self.n_runs} run{'s' if self.n_runs != 1 else ''})"


def run_shard(
    shard: Shard, device: "str | torch.device", progress: "Callable[[Step], None] | None" = None
) -> list[tuple[Any, RunResult]]:
    """(method label, RunResult) of every job of the shard, in job order, in this process.

    progress: called once per generation (`torchbc.core.run.run_jobs`); never changes a result.
    """
    jobs = [Job(key=(label, seed), group=label, task_seed=seed) for label, seed in shard.jobs]
    methods = {label: (scorer, bc) for label, scorer, bc in shard.methods}
    out = run_jobs(
        shard.domain,
        jobs,
        methods,
        shard.slots or len(jobs),
        shard.config,
        shard.dnn,
        shard.seed,
        device,
        progress=progress,
        lineages=shard.lineages,
    )
    return [(j.group, out[j.key]) for j in jobs]


def shard_step(shard: Shard, results: Sequence[tuple[Any, RunResult]]) -> Step:
    """The step a finished shard's generations add up to, from its results."""
    return Step.of_results([r for _, r in results], shard.config.max_evals)


WORLD_BYTES = 192 << 20  # the most a shard's World tables may take (design §8.7)


def tasks_per_shard(domain: str, most: int) -> int:
    """`most`, or fewer where the domain's World tables (§3.1: 16 bytes a pose, over the extent an
    episode can reach) for that many tasks would exceed WORLD_BYTES: an open maze's extent is 403 × 403
    cells, 10.4 MB a task, and a shard's World of 64 of them (665 MB) made a 128-task
    `complex_open_forest` evaluation slower on one core than four shards of 16 (27.9 vs 21.4 s) and kept
    two workers at 1.08× (1.79× with 16)."""
    from torchbc.maze import get_domain
    from torchbc.maze.generate import maze_extent

    d = get_domain(domain)  # the extent of every task of the domain (at 200 steps), without making one: a maze
    xmin, ymin, xmax, ymax = maze_extent(d.size, d.open, 200)  # made here would load its kernel in this process
    per_task = (xmax - xmin + 1) * (ymax - ymin + 1) * 4 * 16
    return max(1, min(most, WORLD_BYTES // per_task))


def blocks(n: int, most: int, parallel: int = 1) -> list[range]:
    """0 .. n − 1 cut into consecutive ranges of at most `most` items, their sizes as equal as can be and
    their number a multiple of `parallel` (when there are that many items).

    The one rule by which work becomes shards: with `parallel` workers taking
    shards from one queue, equal shares in a multiple of the worker count end
    together (the last shards balance), and no shard holds more than `most`
    (the caller's batch, bounding memory and what a kill can cost).
    """
    if n <= 0:
        return []
    count = math.ceil(n / max(1, most))
    count = min(n, max(1, parallel) * math.ceil(count / max(1, parallel)))
    base, extra = divmod(n, count)
    out, lo = [], 0
    for i in range(count):
        size = base + (i < extra)
        out.append(range(lo, lo + size))
        lo += size
    return out


class LocalExecutor:
    """Shards one after another in this process."""

    parallel = 1
    """Shards it runs at once (what `blocks` cuts work for)."""

    def __init__(self, device: torch.device, note: str = "") -> None:
        self.device = device
        self.local_device = device
        self.description = f"this process ({device})" + (f"; {note}" if note else "")

    def map(
        self, shards: Sequence[Shard], progress: "Progress | None" = None
    ) -> Iterator[tuple[Shard, list[tuple[Any, RunResult]]]]:
        """(shard, results) of each shard in turn; progress(shard, step) after each of its generations."""
        for s in shards:
            tick = None if progress is None else (lambda step, s=s: progress(s, step))
            yield s, run_shard(s, self.device, tick)

    def close(self) -> None:
        pass


class Later:
    """fn(*args), called in this process when its result is asked for: what `aside` gives an executor without
    idle worker processes, so that the work happens where and when it did before."""

    def __init__(self, fn: Callable[..., Any], args: tuple) -> None:
        self.fn, self.args = fn, args

    def result(self) -> Any:
        return self.fn(*self.args)


def aside(executor: Any, fn: Callable[..., Any], *args: Any) -> Any:
    """fn(*args) on an idle worker process while this process goes on (`PoolExecutor.call`), else here
    when `.result()` is asked for. fn and its arguments must pickle (a module-level function)."""
    call = getattr(executor, "call", None)
    return call(fn, *args) if call is not None else Later(fn, args)


def cores() -> int:
    """The CPU cores this process may run on (its affinity: `taskset -c 0` gives 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def log(executor: Any, quiet: bool) -> None:
    if not quiet:
        print(f"shards run in {executor.description}", file=sys.stderr)
