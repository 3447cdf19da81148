"""`run_search`: many searches, one per task, driven as one batch (the simulator and the BC meet the search here).

    from torchbc.core.run import run_search
    results = run_search("simple", task_seeds=range(8), method="novelty", bc="xy")
    print(sum(r.solved for r in results), "of", len(results), "solved")

Each generation: the search asks for genomes, the batched DNN controllers run in
the mazes (one rollout for every run), the BC turns the episodes into features,
and the search is told; runs that ended leave the batch at once, so they stop
costing compute.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import torch

from torchbc.core.bcs import BC, BCS, get_bc, select_context
from torchbc.core.controllers import DNNConfig
from torchbc.core.policy import DNNPolicy
from torchbc.core.scorers import get_scorer
from torchbc.core.search import RunResult, Search, SearchConfig
from torchbc.core.sim import World, rollout
from torchbc.errors import UsageError
from torchbc.maze import Domain, Maze, get_domain
from torchbc.rng import run_seed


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
    cfg = config or SearchConfig()
    scorer = get_scorer(method)
    dom = get_domain(domain)
    dnn = replace(dnn or DNNConfig(), n_sensors=dom.n_sensors)  # the domain sets the inputs
    task_seeds = [int(s) for s in task_seeds]
    if not task_seeds:
        raise UsageError("task_seeds is empty; give at least one task seed")
    if len(set(task_seeds)) != len(task_seeds):
        raise UsageError("task_seeds has duplicates; each run needs its own task seed")
    bc_obj: BC | None = None
    if scorer.needs_bc:
        if bc is None:
            raise UsageError(f"method {scorer.name!r} needs a BC; known: " + ", ".join(sorted(BCS)))
        bc_obj = get_bc(bc) if isinstance(bc, str) else bc
    dev = torch.device(device)
    if mazes is None:
        mazes = dom.tasks(task_seeds, max_steps=cfg.max_steps)
    world = World.from_mazes(mazes, device=dev)
    search = Search(
        cfg,
        dnn,
        scorer,
        [run_seed(seed, s) for s in task_seeds],
        task_seeds,
        distance=bc_obj.distance if bc_obj else None,
        device=dev,
    )
    tasks = torch.arange(len(task_seeds), dtype=torch.int64, device=dev)  # World task of each run in the batch
    ctx = bc_obj.context(world, tasks) if bc_obj else None
    p = cfg.pop_size
    while search.n_runs:
        genomes = search.ask()
        agent_task = tasks.repeat_interleave(p)
        episodes = rollout(world, agent_task, DNNPolicy(dnn, genomes, world, agent_task), cfg.max_steps)
        features = bc_obj.features(episodes, ctx, search.n_runs) if bc_obj else None
        ended = search.tell(episodes, episodes.fitness(world).view(search.n_runs, p), features)
        if ended:
            keep = [j for j in range(search.n_runs) if j not in set(ended)]
            search.select(keep)
            idx = torch.tensor(keep, dtype=torch.int64, device=dev)
            tasks = tasks[idx]
            ctx = select_context(ctx, idx)
    return [search.results[s] for s in task_seeds]
