"""Ray scaling: the same shards of novelty-search runs in this process (one thread) and on a
private Ray instance with one worker per core, measured side by side in one run.

speedup = Ray evals/s ÷ single-process (1 thread) evals/s; efficiency = speedup ÷ workers.
The single process with one thread per core is measured too, for comparison. Every
shard's results are compared: all three must agree run for run.

    python benchmarks/ray_scaling.py [--shards 8] [--runs-per-shard 8] [--max-evals 2000] [--workers N]

Last line: ray_scaling workers=<N> local_evals_per_s=<..> threads_evals_per_s=<..> ray_evals_per_s=<..>
speedup=<..> efficiency=<..>
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from torchbc.core.search import SearchConfig
from torchbc.experiment.distributed import LocalExecutor, RayExecutor, Shard
from torchbc.experiment.settings import RaySettings
from torchbc.experiment.tasks import TEST


def shards(n: int, per: int, max_evals: int, domain: str) -> list[Shard]:
    cfg = SearchConfig(max_evals=max_evals)
    seeds = list(TEST.seeds(0, n * per))
    spirit = (("novelty", "novelty", "spirit"),)
    return [
        Shard(i, domain, tuple(("novelty", s) for s in seeds[i * per : (i + 1) * per]), spirit, cfg, 0)
        for i in range(n)
    ]


def measure(executor, work: list[Shard]) -> tuple[float, dict]:
    t0 = time.perf_counter()
    out = {s.index: [(r.task_seed, r.solved, r.evaluations) for _, r in runs] for s, runs in executor.map(work)}
    dt = time.perf_counter() - t0
    evals = sum(e for rows in out.values() for _, _, e in rows)
    return evals / dt, out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", type=int, default=8)
    p.add_argument("--runs-per-shard", type=int, default=8)
    p.add_argument("--max-evals", type=int, default=2000)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--domain", default="complex")
    a = p.parse_args()
    work = shards(a.shards, a.runs_per_shard, a.max_evals, a.domain)
    list(LocalExecutor(torch.device("cpu")).map(work[:1]))  # untimed warm-up (imports, first allocations)
    torch.set_num_threads(a.workers)
    threads_rate, threaded = measure(LocalExecutor(torch.device("cpu")), work)
    print(f"this process, {a.workers} threads: {threads_rate:,.0f} evals/s")
    torch.set_num_threads(1)
    local_rate, local = measure(LocalExecutor(torch.device("cpu")), work)
    print(f"this process, 1 thread: {local_rate:,.0f} evals/s")
    assert threaded == local, "results differ between thread counts"
    ray_ex = RayExecutor(RaySettings(address="local", max_in_flight=a.shards), "cpu")
    try:
        # workers start lazily: one untimed warm-up shard per worker
        list(ray_ex.map(work[: a.workers]))
        ray_rate, sharded = measure(ray_ex, work)
    finally:
        ray_ex.close()
    assert sharded == local, "Ray and single-process results differ"
    speedup = ray_rate / local_rate
    print(f"Ray, {a.workers} workers: {ray_rate:,.0f} evals/s (results identical run for run)")
    print(
        f"ray_scaling workers={a.workers} local_evals_per_s={local_rate:.4g} threads_evals_per_s={threads_rate:.4g} "
        f"ray_evals_per_s={ray_rate:.4g} speedup={speedup:.2f} efficiency={speedup / a.workers:.2f}"
    )


if __name__ == "__main__":
    main()
