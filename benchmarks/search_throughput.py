"""Search throughput: evaluations per second of full novelty-search generations.

Each generation simulates every run's population, computes the BC, kNN
novelty against population + archive, selects parents and mutates them. Runs
are batched (default 32); the budget is short enough that few runs finish, so
the figure is the steady-state cost of a generation. Peak memory per run is the
growth of the process's peak resident set during the forest run, divided by the
runs.

    python benchmarks/search_throughput.py [--runs 32] [--max-evals 3000] [--vs-eager]

--vs-eager: also run each domain with the compiled kernels switched off
(TORCHBC_KERNELS=0, torchbc.core.kernels), alternating in this process (kernels,
eager, kernels, eager), and print the ratio of the best of each and whether the
runs' results (solved, evaluations, best fitness) are identical.

Last line: search_throughput complex_evals_per_s=<..> forest_evals_per_s=<..> forest_peak_mb_per_run=<..>
"""

from __future__ import annotations

import argparse
import os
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
    mode = "eager" if os.environ.get("TORCHBC_KERNELS") == "0" else "kernels"
    print(
        f"{domain:>20} bc={bc} {mode:>7}: {evals / dt:,.0f} evals/s"
        f"  ({evals} evals in {dt:.2f} s, {solved}/{runs} solved)"
    )
    if out is not None:
        out.append([(r.solved, r.evaluations, r.best_fitness) for r in results])
    return evals / dt, peak_mb


def vs_eager(domain: str, args: argparse.Namespace) -> None:
    """The same runs with and without the kernels, alternating; the ratio of the best rates."""
    rates: dict[str, list[float]] = {"kernels": [], "eager": []}
    results: list = []
    for mode in ("kernels", "eager", "kernels", "eager"):
        os.environ["TORCHBC_KERNELS"] = "0" if mode == "eager" else "1"
        rates[mode].append(measure(domain, args.runs, args.max_evals, args.bc, args.device, results)[0])
    os.environ.pop("TORCHBC_KERNELS")
    same = all(r == results[0] for r in results)
    print(
        f"{domain:>20} kernels/eager: {max(rates['kernels']) / max(rates['eager']):.2f}x "
        f"(best {max(rates['kernels']):,.0f} vs {max(rates['eager']):,.0f} evals/s), "
        f"results identical: {'yes' if same else 'NO'}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=32)
    ap.add_argument("--max-evals", type=int, default=3000)
    ap.add_argument("--bc", default="spirit")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--vs-eager", action="store_true", help="also compare with the kernels switched off")
    args = ap.parse_args()
    print(f"runs={args.runs} max_evals={args.max_evals} device={args.device} threads={torch.get_num_threads()}")
    measure("simple", 4, 500, args.bc, args.device)  # warm-up
    complex_rate, _ = measure("complex", args.runs, args.max_evals, args.bc, args.device)
    forest_rate, forest_mb = measure("complex_open_forest", args.runs, args.max_evals, args.bc, args.device)
    if args.vs_eager:
        for domain in ("complex", "complex_open_forest"):
            vs_eager(domain, args)
    print(
        f"search_throughput complex_evals_per_s={complex_rate:.4g} forest_evals_per_s={forest_rate:.4g} "
        f"forest_peak_mb_per_run={max(forest_mb, 0.0) / args.runs:.3g}"
    )


if __name__ == "__main__":
    main()
