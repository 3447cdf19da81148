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

    python benchmarks/sim_throughput.py [--batch-sizes 1024 16384 65536] [--tasks 64] [--threads 1] \
        [--generic] [--vs-eager]

--vs-eager: also time each batch with the compiled kernels off (the torch form a CUDA device runs: the
torch table path), alternating in this process, and check the episodes are identical.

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


def batched(
    world: World, batch: int, repeats: int, device: str, generic: bool = False, keep: "list | None" = None
) -> tuple[float, float]:
    """Best agent-steps per second of wall-clock time, and of this process's CPU time (`keep`: gets the episodes)."""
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
    if keep is not None:
        keep.append(ep)
    return best, best_cpu


def vs_eager(world: World, batch: int, repeats: int, device: str) -> None:
    """The compiled table path against the torch one (the form CUDA runs), alternating; identical episodes?"""
    from torchbc import kernels

    enabled = kernels.enabled
    rates: dict[str, float] = {"kernels": 0.0, "eager": 0.0}
    eps: list = []
    for mode in ("kernels", "eager", "kernels", "eager"):
        kernels.enabled = (lambda: False) if mode == "eager" else enabled
        try:
            rates[mode] = max(rates[mode], batched(world, batch, repeats, device, keep=eps)[0])
        finally:
            kernels.enabled = enabled
    fields = ("states", "actions", "length", "final_xy", "success")
    same = all(torch.equal(getattr(e, f), getattr(eps[0], f)) for e in eps for f in fields)
    print(
        f"  B={batch:>7} kernels/eager: {rates['kernels'] / rates['eager']:.2f}x "
        f"({rates['kernels']:,.0f} vs {rates['eager']:,.0f} agent-steps/s), "
        f"episodes identical: {'yes' if same else 'NO'}"
    )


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
    ap.add_argument("--vs-eager", action="store_true", help="also time each batch with the compiled kernels off")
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
        if args.vs_eager:
            vs_eager(world, b, args.repeats, args.device)
        if args.generic:
            rate, cpu = batched(world, b, args.repeats, args.device, generic=True)
            print(
                f"  generic path: {rate:,.0f} agent-steps/s  ({rate / ref:,.0f}x reference; {cpu:,.0f} per CPU-second)"
            )
    print(f"sim_throughput agent_steps_per_s={best:.4g} reference={ref:.4g} ratio={best / ref:.4g}")


if __name__ == "__main__":
    main()
