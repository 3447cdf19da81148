"""The batched ask/tell search (torchbc.core.search) against a plain one-run-at-a-time reference.

The reference below runs a single search with its own selection, parent→child
mapping, k-NN novelty and archive, written out step by step from design §5 with
NumPy and Python lists. It shares only the parts that have oracles of their own
(the simulator, the DNN policy and the mutation operator) and the documented
order of random draws, from the plain streams of tests/reference_rng.py. The
batched search, with several runs of different lengths sharing one batch, must
agree with it generation by generation: the same parents, the same children's
parents, the same archive members, the same evaluation counts and results.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from reference_rng import ReferenceStream

from torchbc.core.bcs import get_bc, select_context
from torchbc.core.controllers import N_SCALAR_DRAWS, DNNConfig, init_genomes, mutate
from torchbc.core.policy import DNNPolicy
from torchbc.core.rollout import rollout
from torchbc.core.search import Search, SearchConfig
from torchbc.core.sim import World
from torchbc.maze import get_domain
from torchbc.rng import run_seed

CFG = SearchConfig(max_evals=1000)
SEEDS = [0, 2, 6, 8, 9, 17]  # some end in generation 0, some later, some never (within this budget)


def reference_run(domain: str, task_seed: int, method: str, cfg: SearchConfig, seed: int = 0) -> dict:
    """One search, alone: {"log": [(parents, children's parents, archive rows)], "evaluations", "solved"}."""
    rand = ReferenceStream(run_seed(seed, task_seed)).rand

    dom = get_domain(domain)
    world = World.from_mazes([dom.task(task_seed, max_steps=cfg.max_steps)])
    dnn = DNNConfig(n_sensors=dom.n_sensors)
    p, width = cfg.pop_size, dnn.n_targets * dnn.n_sources
    genomes = init_genomes(dnn, rand(p, width))
    archive: list[np.ndarray] = []
    evals, solved, log = 0, False, []
    task = torch.zeros(p, dtype=torch.int64)
    while True:
        ep = rollout(world, task, DNNPolicy(dnn, genomes, world, task), cfg.max_steps)
        fitness = ep.fitness(world).numpy()
        success = ep.success.numpy()
        counted = min(p, cfg.max_evals - evals)
        hits = [i for i in range(counted) if success[i]]
        evals += hits[0] + 1 if hits else counted
        solved = bool(hits)
        u_add, u_slot = rand(p).numpy(), rand(p).numpy()
        if method == "novelty":
            acts = ep.actions.numpy().astype(np.int64)  # the action-history BC: Hamming distance
            others = np.concatenate([acts, np.array(archive).reshape(-1, acts.shape[1])])
            dist = (acts[:, None, :] != others[None, :, :]).sum(2)
            score = []
            for i in range(p):
                row = sorted(int(d) for j, d in enumerate(dist[i]) if j != i)  # itself excluded
                near = row[: cfg.k]
                score.append(sum(near) / len(near))
            for i in range(p):  # archive additions, in candidate order
                if u_add[i] < cfg.archive_p:
                    if len(archive) < cfg.archive_max:
                        archive.append(acts[i].copy())
                    else:
                        archive[min(int(u_slot[i] * cfg.archive_max), cfg.archive_max - 1)] = acts[i].copy()
        else:
            score = [float(f) for f in fitness]
        parents = sorted(range(p), key=lambda i: (-score[i], i))[: cfg.n_parents]
        children = [parents[c // cfg.children_per_parent] for c in range(p)]
        log.append((parents, children, [a.copy() for a in archive]))
        u_scalar = rand(p, N_SCALAR_DRAWS)
        if solved or evals >= cfg.max_evals:
            return {"log": log, "evaluations": evals, "solved": solved}
        genomes = mutate(dnn, genomes[torch.tensor(children)], u_scalar, rand(p, 2, width))


def batched_runs(domain: str, seeds: list[int], method: str, cfg: SearchConfig, seed: int = 0) -> dict:
    """The same runs through one batched Search, logged per run like `reference_run`."""
    dom = get_domain(domain)
    world = World.from_mazes(dom.tasks(seeds, max_steps=cfg.max_steps))
    dnn = DNNConfig(n_sensors=dom.n_sensors)
    bc = get_bc("action_history") if method == "novelty" else None
    search = Search(cfg, dnn, method, [run_seed(seed, s) for s in seeds], seeds, distance=bc.distance if bc else None)
    tasks = torch.arange(len(seeds))
    ctx = bc.context(world, tasks) if bc else None
    logs: dict[int, list] = {s: [] for s in seeds}
    p = cfg.pop_size
    while search.n_runs:
        genomes = search.ask()
        agent_task = tasks.repeat_interleave(p)
        ep = rollout(world, agent_task, DNNPolicy(dnn, genomes, world, agent_task), cfg.max_steps)
        feats = bc.features(ep, ctx, search.n_runs) if bc else None
        ended = search.tell(ep, ep.fitness(world).view(search.n_runs, p), feats)
        for j, key in enumerate(search.keys_now):
            parents = search.parents[j].tolist()
            children = search.parents[j].repeat_interleave(cfg.children_per_parent).tolist()
            members = search.archive.members(j).numpy().astype(np.int64) if search.archive is not None else []
            logs[key].append((parents, children, list(members)))
        keep = [j for j in range(search.n_runs) if j not in ended]
        search.select(keep)
        tasks = tasks[torch.tensor(keep, dtype=torch.int64)]
        ctx = select_context(ctx, torch.tensor(keep, dtype=torch.int64))
    return {
        s: {"log": logs[s], "evaluations": search.results[s].evaluations, "solved": search.results[s].solved}
        for s in seeds
    }


@pytest.mark.parametrize("method", ["novelty", "fitness"])
def test_batched_search_matches_the_one_run_reference(method: str) -> None:
    batched = batched_runs("simple", SEEDS, method, CFG)
    lengths = {len(b["log"]) for b in batched.values()}
    assert len(lengths) > 1, "all runs ended together; the batch never changed"
    for s in SEEDS:
        ref, got = reference_run("simple", s, method, CFG), batched[s]
        assert (got["evaluations"], got["solved"]) == (ref["evaluations"], ref["solved"]), s
        assert len(got["log"]) == len(ref["log"]), s
        for g, ((rp, rc, ra), (bp, bc, ba)) in enumerate(zip(ref["log"], got["log"])):
            assert bp == rp, f"task {s} generation {g}: parents differ"
            assert bc == rc, f"task {s} generation {g}: parent→child mapping differs"
            assert len(ba) == len(ra) and all(np.array_equal(a, b) for a, b in zip(ra, ba)), (
                f"task {s} generation {g}: archives differ"
            )
    if method == "novelty":
        assert any(len(b["log"][-1][2]) > 0 for b in batched.values()), "no archive ever grew; nothing was checked"


def test_select_keeps_runs_explicitly_and_ask_refuses_ended_runs() -> None:
    dom = get_domain("simple")
    world = World.from_mazes(dom.tasks([8, 2]))
    dnn = DNNConfig(n_sensors=dom.n_sensors)
    search = Search(SearchConfig(max_evals=200), dnn, "fitness", [run_seed(0, 8), run_seed(0, 2)], [8, 2])
    task = torch.arange(2).repeat_interleave(100)
    ep = rollout(world, task, DNNPolicy(dnn, search.ask(), world, task))
    ended = search.tell(ep, ep.fitness(world).view(2, 100))
    assert 0 in ended  # task 8 is solved in generation 0
    with pytest.raises(Exception, match="select"):
        search.ask()
    search.select([j for j in range(2) if j not in ended])
    assert search.keys_now == [2] and len(search.ask()) == 100
