"""`torchbc demo`: a small tour of what torchbc does today.

Generates tasks of every domain, steps 16,384 random agents through 64 Complex
mazes with the batched simulator, runs novelty search (SPIRIT BC) on 8 Simple
tasks, and writes a maze picture with a trajectory to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

from torchbc.cli.common import Parser, run_main
from torchbc.core.rollout import rollout
from torchbc.core.run import run_search
from torchbc.core.sim import TablePolicy, World
from torchbc.core.trace import run_trace
from torchbc.errors import UsageError
from torchbc.fileio import write_atomic
from torchbc.maze import DOMAINS, get_domain
from torchbc.maze.render import render_maze, save_figure


def main(argv: "list[str] | None" = None) -> int:
    return run_main(lambda: _main(argv))


def _main(argv: "list[str] | None") -> int:
    ap = Parser(
        prog="torchbc demo",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--out", default="runs/demo", help="folder for the picture and trace (created)")
    ap.add_argument("--tasks", type=int, default=8, help="Simple tasks (seeds 0 .. N-1) for the novelty-search demo")
    args = ap.parse_args(argv)
    if args.tasks < 1:
        raise UsageError(f"--tasks={args.tasks} is out of range; allowed: 1 or more")
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create --out {args.out!r}: {e.strerror}") from None

    print("1. Maze domains (10 tasks each):")
    for name in DOMAINS:
        t0 = time.perf_counter()
        mazes = get_domain(name).tasks(range(10))
        cx = [m.complexity for m in mazes]
        print(
            f"   {name:>20}: complexity {min(cx)}-{max(cx)} (mean {sum(cx) / 10:.1f}), {time.perf_counter() - t0:.2f} s"
        )

    print("2. Batched simulator: 16,384 random-table agents in 64 Complex mazes")
    world = World.from_mazes(get_domain("complex").tasks(range(64)))
    g = torch.Generator().manual_seed(0)
    table = torch.randint(0, 3, (16384, world.n_states), dtype=torch.int8, generator=g)
    t0 = time.perf_counter()
    ep = rollout(world, torch.arange(16384) % 64, TablePolicy(table))
    dt = time.perf_counter() - t0
    print(
        f"   {int(ep.length.sum()):,} agent-steps in {dt:.2f} s ({ep.length.sum().item() / dt:,.0f}/s); "
        f"{int(ep.success.sum())} reached the goal"
    )

    print(f"3. Novelty search (SPIRIT) on {args.tasks} Simple tasks, 10,000 evaluations at most each")
    t0 = time.perf_counter()
    results = run_search("simple", range(args.tasks), method="novelty", bc="spirit")
    dt = time.perf_counter() - t0
    for r in results:
        print(f"   task {r.task_seed}: {'solved' if r.solved else 'unsolved'} after {r.evaluations} evaluations")
    print(f"   {sum(r.solved for r in results)}/{len(results)} solved in {dt:.1f} s")

    maze = get_domain("simple").task(3)
    trace = run_trace(maze, "random", policy_seed=0)
    trace_path = os.path.join(args.out, "trace_simple_3.json")
    write_atomic(trace_path, lambda f: f.write(json.dumps(trace)))
    png = os.path.join(args.out, "simple_3.png")
    write_atomic(png, lambda f: save_figure(render_maze(maze, trace), f, "png"), binary=True)
    print(f"4. Wrote {png} and {trace_path}")
    return 0
