"""Policy step throughput: the original dense DNN step against the fast one, side by side.

Populations are realistic: the genomes a novelty search (spirit BC, design §4-5
defaults) asks for at chosen generations, on `complex` and on
`complex_open_forest` (32 runs of 100 by default; runs that solve leave the
batch, as in `run_search`). They are evolved once, with the fast policy (its
actions are those of the original), and can be kept in a cache file.

For each snapshot both policies (the original is the copy in tests/core/test_policy.py)
run the same full rollout, alternately, `--repeats` times; the best time of each
is kept. Times are this thread's CPU time (`time.thread_time`), which a busy
machine disturbs far less than wall time (`--wall` for wall time). Reported:
building the policy (once per generation), the mean policy call (one batched
step), batched steps/s and agent-steps/s of the policy alone, and the whole
generation's simulation (build + rollout). The actions are checked to be identical.

With `--search`, also the novelty searches of benchmarks/search_throughput.py
(32 runs, 3000 evaluations, spirit BC) with the original policy and with the
new one, alternately: evaluations per CPU second and per wall second.

    python benchmarks/policy_step.py [--threads 1] [--generations 10,30,300] [--cache pops.pt] [--search]

Last line: policy_step <domain>_g<gen>_step_ratio=<old/new> <domain>_g<gen>_sim_ratio=<old/new> ...
[search_<domain>_ratio=<new/old evals per CPU second>]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "tests" / "core"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from test_policy import OriginalDNNPolicy  # noqa: E402  (the tests' oracle: the original step)

import torchbc.core.run as run_mod  # noqa: E402
from torchbc.core.bcs import get_bc, select_context  # noqa: E402
from torchbc.core.controllers import DNNConfig, Genomes  # noqa: E402
from torchbc.core.policy import DNNPolicy  # noqa: E402
from torchbc.core.rollout import rollout  # noqa: E402
from torchbc.core.run import run_search  # noqa: E402
from torchbc.core.scorers import get_scorer  # noqa: E402
from torchbc.core.search import Search, SearchConfig  # noqa: E402
from torchbc.core.sim import World  # noqa: E402
from torchbc.maze import get_domain  # noqa: E402
from torchbc.rng import run_seed  # noqa: E402


def evolve(domain: str, runs: int, generations: list[int]) -> dict[int, tuple[Genomes, torch.Tensor]]:
    """The genomes (and World task per agent) a novelty search evaluates at each listed generation."""
    dom = get_domain(domain)
    cfg = SearchConfig(max_evals=10**9)
    dnn = replace(DNNConfig(), n_sensors=dom.n_sensors)
    bc = get_bc("spirit")
    world = World.from_mazes(dom.tasks(range(runs)))
    search = Search(
        cfg, dnn, get_scorer("novelty"), [run_seed(0, s) for s in range(runs)], list(range(runs)), distance=bc.distance
    )
    tasks = torch.arange(runs)
    ctx = bc.context(world, tasks)
    p = cfg.pop_size
    snaps = {}
    t0 = time.perf_counter()
    for g in range(1, max(generations) + 1):
        genomes = search.ask()
        agent_task = tasks.repeat_interleave(p)
        if g in generations:
            snaps[g] = (genomes, agent_task)
        ep = rollout(world, agent_task, DNNPolicy(dnn, genomes, world, agent_task), cfg.max_steps)
        ended = search.tell(ep, ep.fitness(world).view(search.n_runs, p), bc.features(ep, ctx, search.n_runs))
        keep = [j for j in range(search.n_runs) if j not in set(ended)]
        search.select(keep)
        idx = torch.tensor(keep, dtype=torch.int64)
        tasks, ctx = tasks[idx], select_context(ctx, idx)
        if not search.n_runs:
            break
    print(f"  evolved {domain}: {g} generations in {time.perf_counter() - t0:.0f} s; snapshots {sorted(snaps)}")
    return snaps


CLOCK = time.thread_time


class Timed:
    """Wraps a policy: total time and agent-steps of its calls."""

    def __init__(self, policy) -> None:
        self.policy, self.seconds, self.calls, self.agent_steps = policy, 0.0, 0, 0
        self.actions: list[torch.Tensor] = []

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        t0 = CLOCK()
        a = self.policy(states, agents)
        self.seconds += CLOCK() - t0
        self.calls += 1
        self.agent_steps += agents.numel()
        self.actions.append(a)
        return a


def measure(cls, cfg: DNNConfig, genomes: Genomes, world: World, task: torch.Tensor) -> dict:
    t0 = CLOCK()
    policy = cls(cfg, genomes, world, task)
    build = CLOCK() - t0
    timed = Timed(policy)
    t0 = CLOCK()
    rollout(world, task, timed, 200)
    total = CLOCK() - t0 + build
    return dict(
        build=build,
        policy=timed.seconds,
        calls=timed.calls,
        agent_steps=timed.agent_steps,
        total=total,
        actions=timed.actions,
    )


def describe(cfg: DNNConfig, genomes: Genomes, world: World, task: torch.Tensor) -> str:
    fast = DNNPolicy(cfg, genomes, world, task)
    if fast._dense is not None:
        return "dense fallback"
    n_rec = fast._rec_agents.numel()
    dense = fast._rows3.numel() if n_rec else 0
    return (
        f"hmax={fast.hmax}, agents with reaching hidden neurons {n_rec}, reaching hidden {fast._nh_all}, "
        f"recurrent rows {fast._nh_all + cfg.n_actions * n_rec} ({dense} dense)"
    )


def compare(domain: str, gen: int, genomes: Genomes, task: torch.Tensor, repeats: int, world: World) -> dict:
    cfg = replace(DNNConfig(), n_sensors=get_domain(domain).n_sensors)
    best: dict[str, dict] = {}
    for _ in range(repeats):
        for name, cls in (("old", OriginalDNNPolicy), ("new", DNNPolicy)):
            r = measure(cls, cfg, genomes, world, task)
            if name not in best:
                best[name] = r
                continue
            if any(not torch.equal(a, b) for a, b in zip(best[name]["actions"], r["actions"])):
                raise SystemExit(f"{name}: actions changed between repeats")
            for k in ("build", "policy", "total"):
                best[name][k] = min(best[name][k], r[k])
    old, new = best["old"], best["new"]
    same = len(old["actions"]) == len(new["actions"]) and all(
        torch.equal(a, b) for a, b in zip(old["actions"], new["actions"])
    )
    if not same:
        raise SystemExit(f"{domain} generation {gen}: the new policy's actions differ from the original's")
    print(f"{domain} generation {gen}: B={len(genomes)}, {describe(cfg, genomes, world, task)}; actions identical")
    for name, r in (("old", old), ("new", new)):
        print(
            f"  {name}: build {r['build'] * 1e3:7.1f} ms  step {r['policy'] / r['calls'] * 1e6:7.0f} us  "
            f"{r['calls'] / r['policy']:7.0f} steps/s  {r['agent_steps'] / r['policy'] / 1e6:6.2f} M agent-steps/s  "
            f"build+rollout {r['total'] * 1e3:7.1f} ms"
        )
    ratio = old["policy"] / new["policy"]
    print(
        f"  ratio old/new: step x{ratio:.2f}  build x{old['build'] / new['build']:.2f}  "
        f"build+rollout x{old['total'] / new['total']:.2f}"
    )
    return dict(step=ratio, total=old["total"] / new["total"])


def search_rates(domains: list[str], runs: int, max_evals: int, repeats: int) -> dict[str, float]:
    """Evaluations per second of search_throughput's novelty searches, original policy vs new, alternately."""
    cfg = SearchConfig(max_evals=max_evals)
    run_search("simple", range(4), config=SearchConfig(max_evals=500))  # warm-up
    out = {}
    for domain in domains:
        mazes = get_domain(domain).tasks(range(runs))
        best: dict[str, tuple[float, float]] = {}
        for _ in range(repeats):
            for name, cls in (("old", OriginalDNNPolicy), ("new", DNNPolicy)):
                run_mod.DNNPolicy = cls
                try:
                    c0, w0 = time.process_time(), time.perf_counter()
                    results = run_search(domain, range(runs), method="novelty", bc="spirit", config=cfg, mazes=mazes)
                    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
                finally:
                    run_mod.DNNPolicy = DNNPolicy
                evals = sum(r.evaluations for r in results)
                print(
                    f"  search {domain} [{name}]: {evals} evals, {evals / cpu:,.0f}/s cpu, {evals / wall:,.0f}/s wall"
                )
                b = best.get(name, (0.0, 0.0))
                best[name] = (max(b[0], evals / cpu), max(b[1], evals / wall))
        (oc, ow), (nc, nw) = best["old"], best["new"]
        print(
            f"search {domain}: evals/s cpu {oc:,.0f} -> {nc:,.0f} (x{nc / oc:.2f}), wall {ow:,.0f} -> {nw:,.0f} "
            f"(x{nw / ow:.2f})"
        )
        out[domain] = nc / oc
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--domains", nargs="+", default=["complex", "complex_open_forest"])
    ap.add_argument("--runs", type=int, default=32)
    ap.add_argument("--generations", default="10,30,300", help="snapshot generations, comma-separated")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=None, help="populations file (written if missing)")
    ap.add_argument("--search", action="store_true", help="also search_throughput's evals/s, old vs new policy")
    ap.add_argument("--search-max-evals", type=int, default=3000)
    ap.add_argument("--wall", action="store_true", help="time with the wall clock instead of CPU time")
    args = ap.parse_args()
    if args.wall:
        global CLOCK
        CLOCK = time.perf_counter
    torch.set_num_threads(args.threads)
    generations = sorted(int(g) for g in args.generations.split(","))
    clock = "wall" if args.wall else "cpu"
    print(
        f"threads={torch.get_num_threads()} runs={args.runs} generations={generations} repeats={args.repeats} "
        f"clock={clock}"
    )
    pops: dict = {}
    if args.cache is not None and args.cache.exists():
        pops = torch.load(args.cache)
    key = (args.runs, tuple(generations))
    missing = [d for d in args.domains if (d, key) not in pops]
    for d in missing:
        pops[d, key] = {
            g: (gs.weight, gs.mask, gs.hidden, t) for g, (gs, t) in evolve(d, args.runs, generations).items()
        }
    if missing and args.cache is not None:
        torch.save(pops, args.cache)
    summary = []
    for d in args.domains:
        world = World.from_mazes(get_domain(d).tasks(range(args.runs)))
        for g, (w, m, h, task) in sorted(pops[d, key].items()):
            r = compare(d, g, Genomes(w, m, h), task, args.repeats, world)
            summary += [f"{d}_g{g}_step_ratio={r['step']:.3g}", f"{d}_g{g}_sim_ratio={r['total']:.3g}"]
    if args.search:
        rates = search_rates(args.domains, args.runs, args.search_max_evals, args.repeats)
        summary += [f"search_{d}_ratio={r:.3g}" for d, r in rates.items()]
    print("policy_step " + " ".join(summary))


if __name__ == "__main__":
    main()
