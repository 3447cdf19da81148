"""Evaluations per second of every method, measured, and the full experiment's time from them.

For each measured target and each method, one `evaluate.py` process (--tasks N, one
thread, --quiet, the learned-BC folders the committed evaluation in RESULTS used) is
timed by its own `search_s` (summary.json: the search, without start-up and outputs,
which 5,000 tasks make negligible); its rate is the sum of per_task.csv's
'evaluations' over that time. Methods differ: fitness computes no novelty, ns_xy's
distances are two-dimensional, SPIRIT's and the learned BCs' are sparse vectors of
hundreds to thousands of features, the autoencoder adds an encoder.

The estimate: every committed row of RESULTS/<target>/per_task.csv (all six targets,
all methods) stands for 5000 / (its task count) rows of the paper's experiment, at
the measured rate of its method on the measured target that stands for its target
(simple, complex -> complex; simple_open, complex_open -> simple_open; the forests ->
complex_open_forest). Printed: the rates, core-seconds per target, and hours on
--cores cores for all 5,000 tasks and for those not yet committed.

--repeats N runs N processes per (target, method) and pools their evaluations and seconds.

--together: each target's committed methods in one `evaluate.py` process, as `paper run` evaluates
them (a shard per block of batch_runs tasks holds every method: the block's mazes and World are built
once for all of them, and finished runs' slots go to the next (method, task), so batches are fuller);
every target is then measured itself (all six by default) and its committed evaluations are timed at
its own rate. One process per method charges each method the block's maze generation and World (on
the open mazes ≈ 26 ms a task) and searches smaller batches, so it is not the full experiment's time
(measured, 32 tasks, exact, in ABBA order: simple_open 63.1 / 61.4 s over its seven processes,
49.5 s in one after the kernels were compiled; complex_open_forest 159.3 / 145.9 s against 161.2 / 127.9 s).

Run it as the replication runs (`MKL_CBWR=AVX`, one thread per process, the other
cores idle):

    MKL_CBWR=AVX python benchmarks/method_rates.py --tasks 32 [--repeats 2]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

from torchbc.experiment.methods import BASELINES

ROOT = Path(__file__).resolve().parents[1]
STANDS_FOR = {
    "simple": "complex",
    "complex": "complex",
    "simple_open": "simple_open",
    "complex_open": "simple_open",
    "simple_open_forest": "complex_open_forest",
    "complex_open_forest": "complex_open_forest",
}


TOGETHER = "all methods"
"""The rate key of a target's methods measured in one process (--together): that target's own rate."""


def base_method(name: str) -> str:
    """ns_spirit_i2s@simple_forest -> ns_spirit_i2s."""
    return name.split("@", 1)[0]


def committed(results: Path, target: str) -> "tuple[dict[str, int], int, list[str]]":
    """Evaluations per base method, the task count, and the BC folders of RESULTS/<target>."""
    rows = list(csv.DictReader((results / target / "per_task.csv").open()))
    evals: "dict[str, int]" = defaultdict(int)
    for r in rows:
        evals[base_method(r["method"])] += int(r["evaluations"])
    summary = json.loads((results / target / "summary.json").read_text())
    bcs = [str(ROOT / b) for b in summary["settings"].get("bcs") or []]
    return dict(evals), int(summary["tasks"]), bcs


def measure(target: str, methods: "str | list[str]", tasks: int, bcs: "list[str]", threads: int) -> "tuple[int, float]":
    """(evaluations, search seconds) of one evaluate.py process running `methods` (one name or several)."""
    methods = [methods] if isinstance(methods, str) else list(methods)
    with tempfile.TemporaryDirectory(prefix="method_rates_") as tmp:
        out = Path(tmp) / "out"
        cmd = [sys.executable, str(ROOT / "evaluate.py"), "--target", target, "--tasks", str(tasks)]
        cmd += ["--methods", *methods, "--threads", str(threads), "--quiet", "--out", str(out)]
        if any(m not in BASELINES for m in methods):  # a learned BC: the committed evaluation's folders
            cmd += ["--bcs", *bcs, "--pairing", "paper"]
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if r.returncode != 0:
            tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
            raise SystemExit(f"error: {' '.join(cmd[1:])} failed (exit {r.returncode}): {tail}")
        evals = sum(int(row["evaluations"]) for row in csv.DictReader((out / "per_task.csv").open()))
        return evals, float(json.loads((out / "summary.json").read_text())["search_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, default=ROOT / "results" / "paper", help="the committed evaluation")
    ap.add_argument("--targets", nargs="+", help="targets measured (default: the three standing for the others)")
    ap.add_argument("--tasks", type=int, default=32, help="test tasks per measured run (default 32)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cores", type=int, default=os.cpu_count() or 1, help="cores for the time in hours")
    ap.add_argument("--full", type=int, default=5000, help="test tasks per target of the full experiment")
    ap.add_argument("--repeats", type=int, default=1, help="processes per (target, method), pooled (default 1)")
    ap.add_argument(
        "--together",
        action="store_true",
        help="all of a target's methods in one process, as `paper run` evaluates them (targets: all six by default)",
    )
    args = ap.parse_args()
    allowed = sorted(STANDS_FOR) if args.together else sorted(set(STANDS_FOR.values()))
    if args.targets is None:
        args.targets = allowed
    unknown = [t for t in args.targets if t not in allowed]
    if unknown:
        raise SystemExit(f"error: --targets {unknown[0]!r} is not one of {allowed}")
    print(f"MKL_CBWR={os.environ.get('MKL_CBWR', '(unset)')}, {args.tasks} tasks per run, {args.threads} thread(s)")

    if args.repeats < 1:
        raise SystemExit(f"error: --repeats {args.repeats} must be at least 1")
    rate: "dict[tuple[str, str], float]" = {}
    for target in args.targets:
        evals, _, bcs = committed(args.results, target)
        for method in [TOGETHER] if args.together else list(evals):
            total_n, total_s = 0, 0.0
            for _ in range(args.repeats):
                n, s = measure(target, list(evals) if method == TOGETHER else method, args.tasks, bcs, args.threads)
                total_n, total_s = total_n + n, total_s + s
                print(
                    f"{target:>20} {method:>18}: {n:>10,} evaluations in {s:7.1f} s = {n / s:>8,.0f} evals/s",
                    flush=True,
                )
            rate[target, method] = total_n / total_s
    report(args, rate)


def report(args: argparse.Namespace, rate: "dict[tuple[str, str], float]") -> None:
    """The full experiment's time at the measured rates."""
    print(f"\nthe full experiment ({args.full:,} tasks per target) at these rates:")
    total = remaining = 0.0
    rows = estimate(args.results, rate, args.full)
    for target, row in rows.items():
        if isinstance(row, str):
            print(f"{target:>20}: not estimated ({row})")
            continue
        n_full, core_s, left_s = row
        total, remaining = total + core_s, remaining + left_s
        how = "its methods in one process" if (target, TOGETHER) in rate else f"rates of {STANDS_FOR[target]}"
        print(f"{target:>20}: {n_full / 1e6:8.1f} M evaluations, {core_s:9,.0f} core-s ({how})")
    some = " of the estimated targets" if any(isinstance(r, str) for r in rows.values()) else ""
    print(
        f"total{some} {total:,.0f} core-s = {total / 3600:.1f} core-h: {total / 3600 / args.cores:.1f} h on "
        f"{args.cores} cores; {remaining / 3600 / args.cores:.1f} h for the tasks not yet committed"
    )


def estimate(
    results: Path, rate: "dict[tuple[str, str], float]", full: int
) -> "dict[str, tuple[float, float, float] | str]":
    """Per target of RESULTS: (evaluations at `full` tasks, core-seconds for them, core-seconds for the tasks
    beyond those committed), each committed row scaled by full / tasks at its method's rate on the target
    standing for its own (with --together rates, keyed (target, TOGETHER): all of the row's target's evaluations at
    that target's rate); or why it cannot be estimated (a rate missing)."""
    out: "dict[str, tuple[float, float, float] | str]" = {}
    for target, stand in STANDS_FOR.items():
        evals, tasks, _ = committed(results, target)
        if any(m == TOGETHER for _, m in rate):  # --together: each target at its own rate, all methods at once
            if (target, TOGETHER) not in rate:
                out[target] = f"{target} not measured"
                continue
            core_s = sum(evals.values()) * full / tasks / rate[target, TOGETHER]
            out[target] = (sum(evals.values()) * full / tasks, core_s, core_s * max(0, full - tasks) / full)
            continue
        missing = [m for m in evals if (stand, m) not in rate]
        if missing:
            out[target] = f"{stand} not measured for {', '.join(missing)}"
            continue
        core_s = sum(e * full / tasks / rate[stand, m] for m, e in evals.items())
        out[target] = (sum(evals.values()) * full / tasks, core_s, core_s * max(0, full - tasks) / full)
    return out


if __name__ == "__main__":
    main()
