"""Test-session settings.

CI runs the suite in two xdist workers on two cores, and torch would give each
worker a thread per core: oversubscribed, every parallel region waits on a
descheduled thread (measured here with other work on the machine: a small search
took 35 s with 2 threads and 1.1 s with 1). So each worker computes on one
thread; the tests that are about threads set their own counts and restore them.
Results never depend on the thread count (design §5.4), which tests check.

In a fresh checkout the compiled kernels (torchbc.kernels) are not yet in
numba's on-disk cache, and every process that needs one compiles it (≈ 15 s for
all) until one has written it. So the session's first process compiles them once,
before the workers start, by running a small search of each kind (`warm_kernels`).

The test files live in subfolders that mirror the package (tests/core for torchbc/core, ...); the shared
helpers (cli_helpers.py, ray_cluster.py, reference_*.py) stay here, and this folder goes on sys.path so
that every test file imports them by name.
"""

import sys
from pathlib import Path

import torch

if str(Path(__file__).resolve().parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parent))

torch.set_num_threads(1)


def warm_kernels() -> None:
    """Compile (or load) every kernel the searches use, so that later processes find them cached."""
    from torchbc import kernels

    if not kernels.enabled():
        return
    from torchbc.core.controllers import DNNConfig, init_genomes
    from torchbc.core.policy import DNNPolicy
    from torchbc.core.rollout import rollout
    from torchbc.core.run import run_search
    from torchbc.core.search import SearchConfig
    from torchbc.core.sim import TablePolicy, World
    from torchbc.maze import get_domain

    cfg = SearchConfig(pop_size=20, n_parents=5, children_per_parent=4, max_evals=100)
    wild = DNNConfig(p_add_conn=0.6, p_add_node=0.35, p_weight=0.5)
    for domain in ("simple", "simple_forest"):
        run_search(domain, range(2), method="novelty", bc="spirit", config=cfg, dnn=wild)
        world = World.from_mazes(get_domain(domain).tasks(range(1)))
        dnn = DNNConfig(n_sensors=world.n_sensors, max_hidden=4)
        genomes = init_genomes(dnn, torch.rand(3, dnn.n_targets * dnn.n_sources))
        rollout(
            world,
            torch.zeros(3, dtype=torch.int64),
            DNNPolicy(dnn, genomes, world, torch.zeros(3, dtype=torch.int64)),
            5,
        )
        table = torch.zeros(3, world.n_states, dtype=torch.int8)
        rollout(world, torch.zeros(3, dtype=torch.int64), TablePolicy(table), max_steps=5)
        rollout(world, torch.zeros(3, dtype=torch.int64), TablePolicy(table.to(torch.int32)), max_steps=5)


def pytest_sessionstart(session) -> None:
    if not hasattr(session.config, "workerinput"):  # the controller (or a run without xdist), not each worker
        warm_kernels()
