"""Memory a run will need, estimated before it starts, so that settings which cannot
fit are refused up front instead of dying hours later.

The model is measured, not derived: peak resident memory of one process is a
fixed part (Python, torch, torchbc, scikit-learn, TensorBoard, matplotlib, the
learned BCs, the outputs) plus a part per run searched at once, which is the
slope of measured peak memory over batch sizes (8 and 32 runs, 1 thread, the
paper's search settings; README "Memory"). Settings larger than the paper's
(population, archive, steps) scale the per-run part up. A margin covers what the
measurements did not (allocator slack, other sizes).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

from torchbc.errors import UsageError

# one train.py / evaluate.py process without its runs: 250-600 MB measured with one thread; the
# largest measured peaks (README "Memory", torch's default threads, 200-task evaluations) imply ~1.2 GB
BASE_MB = 1200.0
# a worker process (--workers N > 1) beyond its runs: forked from the command it shares the imported code
# (measured: 120-190 MB private, runs included); spawned (another OS, or other threads running) it imports
# everything again, like a command of its own (300-400 MB resident)
WORKER_MB = 400.0
# measured slope of peak memory per concurrent run, by kind of domain (the largest of its domains;
# open domains simulate a 403 x 403 world, forests carry 196,608 SPIRIT features)
PER_RUN_MB = {(False, False): 5.5, (True, False): 14.0, (False, True): 8.0, (True, True): 23.0}
MARGIN = 1.5
DEFAULT_LOAD = 400  # individuals whose BCs live at once at the paper's settings (200 population + 200 archive bound)


def per_run_mb(domain: str, search) -> float:
    """Estimated memory of one run of `domain` under `search` (a SearchSettings), with the margin."""
    from torchbc.maze import get_domain

    dom = get_domain(domain)
    family = (dom.open, dom.forest)
    pop = search.pop_size + search.n_parents * search.children_per_parent
    archive = min(search.archive_max, int(search.archive_p * search.max_evals) + search.pop_size)
    scale = max(1.0, (pop + archive) / DEFAULT_LOAD) * max(1.0, search.max_steps / 200)
    return PER_RUN_MB[family] * scale * MARGIN


@dataclass(frozen=True)
class Estimate:
    """Peak memory of a command searching `runs` runs of `domain` at once in each of `workers` processes.

    One worker searches in the command's own process (BASE_MB + its runs); with
    several, each worker process adds WORKER_MB and its runs to the parent's BASE_MB.
    """

    domain: str
    runs: int
    run_mb: float
    workers: int = 1

    @property
    def worker_mb(self) -> float:
        """What each worker adds: its runs, and its process when it is not the command's own."""
        return self.runs * self.run_mb + (WORKER_MB if self.workers > 1 else 0.0)

    @property
    def total_mb(self) -> float:
        return BASE_MB + self.workers * self.worker_mb

    def with_workers(self, workers: int) -> "Estimate":
        return replace(self, workers=max(1, workers))


def estimate(domains, search, batch_runs: int, total_runs: int) -> Estimate:
    """The largest batch any of `domains` will hold (a batch never has more runs than there are), one worker."""
    runs = max(1, min(batch_runs, total_runs))
    worst = max(domains, key=lambda d: per_run_mb(d, search))
    return Estimate(worst, runs, per_run_mb(worst, search))


def workers_that_fit(est: Estimate, available: "float | None", most: int) -> int:
    """The most workers (up to `most`) whose estimate fits in `available` MB; 0 if not even one does."""
    if available is None:
        return most
    for n in range(most, 0, -1):
        if est.with_workers(n).total_mb <= available:
            return n
    return 0


def available_mb() -> "float | None":
    """Memory this process may still use: the smaller of the machine's available memory and a
    cgroup (container) limit; None where neither can be read."""
    found = []
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    found.append(int(line.split()[1]) / 1024)
    except (OSError, ValueError, IndexError):
        try:
            found.append(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES") / 2**20)
        except (ValueError, OSError, AttributeError):
            pass
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path, encoding="ascii") as f:
                text = f.read().strip()
            if text.isdigit() and int(text) < 2**60:
                with open(
                    path.replace("memory.max", "memory.current").replace("limit_in_bytes", "usage_in_bytes"),
                    encoding="ascii",
                ) as g:
                    used = int(g.read().strip())
                found.append((int(text) - used) / 2**20)
                break
        except (OSError, ValueError):
            continue
    return min(found) if found else None


def check_fits(est: Estimate, available: "float | None", where: str = "this machine") -> None:
    """UsageError, naming the setting to lower (workers or batch size), if the estimate exceeds what is available."""
    if available is None or est.total_mb <= available:
        return
    w = est.workers
    if w > 1:
        fewer = workers_that_fit(est, available, w - 1)
        per = (available - BASE_MB) / w - WORKER_MB
        batch = int(per // est.run_mb) if per > 0 else 0
        hints = [f"--workers {fewer} or fewer would fit"] if fewer >= 1 else []
        hints += [f"--batch-runs {batch} or less with {w} workers"] if batch >= 1 else []
        hint = "; ".join(hints) or "no batch size fits; free memory first"
        what = f"{w} workers × {est.runs} runs at once"
    else:
        fit = int((available - BASE_MB) // est.run_mb)
        hint = f"--batch-runs {fit} or less would fit" if fit >= 1 else "no batch size fits; free memory first"
        what = f"--batch-runs {est.runs}"
    raise UsageError(
        f"{what} on {est.domain!r} needs about {est.total_mb / 1024:.1f} GB "
        f"({est.run_mb:.0f} MB per run at once), but {where} has {available / 1024:.1f} GB available; {hint}"
    )
