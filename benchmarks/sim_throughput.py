"""Simulator throughput: the batched simulator against the per-agent reference loop.

Both run the same policy (a fixed random state -> action table per agent) on the
same `complex` mazes, side by side in this one process, and the ratio of their
agent-steps per second is printed. Sensing, stepping and recording are all
counted; building the mazes and their tables is not (it happens once per task).
Each batched line also gives the rate per second of this process's CPU time
(all its threads together), which a machine shared with other work disturbs
less than the wall-clock rate. A TablePolicy runs on rollout's table fast path;
--generic also times the same tables through the generic path (a policy
rollout has to call every step), as the DNN policy runs.

    python benchmarks/sim_throughput.py [--batch-sizes 1024 16384 65536] [--tasks 64] [--threads 1] [--generic]

Last line: sim_throughput agent_steps_per_s=<best batched> reference=<reference> ratio=<batched/reference>
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference_sim import run_episode  # noqa: E402  (the tests' oracle)

from torchbc.core.rollout import rollout  # noqa: E402
from torchbc.core.sim import TablePolicy, World  # noqa: E402
from torchbc.maze import get_domain  # noqa: E402


def batched(world: World, batch: int, repeats: int, device: str, generic: bool = False) -> tuple[float, float]:
    """Best agent-steps per second of wall-clock time, and of this process's CPU time."""
    g = torch.Generator().manual_seed(batch)
    table = torch.randint(0, 3, (batch, world.n_states), dtype=torch.int8, generator=g).to(device)
    task = (torch.arange(batch) % world.n_tasks).to(device)
    table_policy = TablePolicy(table)
    policy = (lambda states, agents: table_policy(states, agents)) if generic else table_policy
    rollout(world, task, policy)  # warm-up
    best = best_cpu = 0.0
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        c0, t0 = time.process_time(), time.perf_counter()
        ep = rollout(world, task, policy)
        steps = int(ep.length.sum())  # forces completion
        best = max(best, steps / (time.perf_counter() - t0))
        best_cpu = max(best_cpu, steps / max(time.process_time() - c0, 1e-9))
    return best, best_cpu


def reference(world: World, agents: int) -> float:
    g = torch.Generator().manual_seed(7)
    table = torch.randint(0, 3, (agents, world.n_states), dtype=torch.int8, generator=g).tolist()
    steps = 0
    t0 = time.perf_counter()
    for b in range(agents):
        row = table[b]
        ep = run_episode(world.mazes[b % world.n_tasks], lambda t, s: row[s])
        steps += len(ep.steps)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", default="complex")
    ap.add_argument("--tasks", type=int, default=64)
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1024, 4096, 16384, 65536])
    ap.add_argument("--reference-agents", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--generic", action="store_true", help="also time the tables through rollout's generic path")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    mazes = get_domain(args.domain).tasks(range(args.tasks))
    world = World.from_mazes(mazes, device=args.device)
    print(f"domain={args.domain} tasks={args.tasks} device={args.device} threads={torch.get_num_threads()}")
    ref = reference(world, args.reference_agents)
    print(f"reference per-agent loop: {ref:,.0f} agent-steps/s ({args.reference_agents} agents)")
    best = 0.0
    for b in args.batch_sizes:
        rate, cpu = batched(world, b, args.repeats, args.device)
        best = max(best, rate)
        print(f"batched B={b:>7}: {rate:,.0f} agent-steps/s  ({rate / ref:,.0f}x reference; {cpu:,.0f} per CPU-second)")
        if args.generic:
            rate, cpu = batched(world, b, args.repeats, args.device, generic=True)
            print(
                f"  generic path: {rate:,.0f} agent-steps/s  ({rate / ref:,.0f}x reference; {cpu:,.0f} per CPU-second)"
            )
    print(f"sim_throughput agent_steps_per_s={best:.4g} reference={ref:.4g} ratio={best / ref:.4g}")


if __name__ == "__main__":
    main()
