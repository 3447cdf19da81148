"""Search throughput: evaluations per second of full novelty-search generations.

Each generation simulates every run's population, computes the BC, kNN
novelty against population + archive, selects parents and mutates them. Runs
are batched (default 32); the budget is short enough that few runs finish, so
the figure is the steady-state cost of a generation. Peak memory per run is the
growth of the process's peak resident set during the forest run, divided by the
runs.

    python benchmarks/search_throughput.py [--runs 32] [--max-evals 3000]

(There is no eager CPU path to compare with: every result-affecting operation runs in the kernels.)

Last line: search_throughput complex_evals_per_s=<..> forest_evals_per_s=<..> forest_peak_mb_per_run=<..>
"""

from __future__ import annotations

import argparse
import resource
import time

import torch

from torchbc.core.run import run_search
from torchbc.core.search import SearchConfig
from torchbc.maze import get_domain


def measure(
    domain: str, runs: int, max_evals: int, bc: str, device: str, out: "list | None" = None
) -> tuple[float, float]:
    mazes = get_domain(domain).tasks(range(runs))  # generation is not timed
    cfg = SearchConfig(max_evals=max_evals)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    results = run_search(domain, range(runs), method="novelty", bc=bc, config=cfg, device=device, mazes=mazes)
    dt = time.perf_counter() - t0
    peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    evals = sum(r.evaluations for r in results)
    solved = sum(r.solved for r in results)
    print(f"{domain:>20} bc={bc}: {evals / dt:,.0f} evals/s  ({evals} evals in {dt:.2f} s, {solved}/{runs} solved)")
    if out is not None:
        out.append([(r.solved, r.evaluations, r.best_fitness) for r in results])
    return evals / dt, peak_mb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=32)
    ap.add_argument("--max-evals", type=int, default=3000)
    ap.add_argument("--bc", default="spirit")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    print(f"runs={args.runs} max_evals={args.max_evals} device={args.device} threads={torch.get_num_threads()}")
    measure("simple", 4, 500, args.bc, args.device)  # warm-up
    complex_rate, _ = measure("complex", args.runs, args.max_evals, args.bc, args.device)
    forest_rate, forest_mb = measure("complex_open_forest", args.runs, args.max_evals, args.bc, args.device)
    print(
        f"search_throughput complex_evals_per_s={complex_rate:.4g} forest_evals_per_s={forest_rate:.4g} "
        f"forest_peak_mb_per_run={max(forest_mb, 0.0) / args.runs:.3g}"
    )


if __name__ == "__main__":
    main()
