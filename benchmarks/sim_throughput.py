"""Simulator throughput: the batched simulator against the per-agent reference loop.

Both run the same policy (a fixed random state -> action table per agent) on the
same `complex` mazes, side by side in this one process, and the ratio of their
agent-steps per second is printed. Sensing, stepping and recording are all
counted; building the mazes and their tables is not (it happens once per task).

    python benchmarks/sim_throughput.py [--batch-sizes 1024 16384 65536] [--tasks 64]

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

from torchbc.core.sim import TablePolicy, World, rollout  # noqa: E402
from torchbc.maze import get_domain  # noqa: E402


def batched(world: World, batch: int, repeats: int, device: str) -> float:
    g = torch.Generator().manual_seed(batch)
    table = torch.randint(0, 3, (batch, world.n_states), dtype=torch.int8, generator=g).to(device)
    task = (torch.arange(batch) % world.n_tasks).to(device)
    policy = TablePolicy(table)
    rollout(world, task, policy)  # warm-up
    best = 0.0
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        ep = rollout(world, task, policy)
        steps = int(ep.length.sum())  # forces completion
        best = max(best, steps / (time.perf_counter() - t0))
    return best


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
        rate = batched(world, b, args.repeats, args.device)
        best = max(best, rate)
        print(f"batched B={b:>7}: {rate:,.0f} agent-steps/s  ({rate / ref:,.0f}x reference)")
    print(f"sim_throughput agent_steps_per_s={best:.4g} reference={ref:.4g} ratio={best / ref:.4g}")


if __name__ == "__main__":
    main()
