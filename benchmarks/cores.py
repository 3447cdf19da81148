"""One core against all of them: the same `evaluate.py` or `train.py` command under `taskset -c 0` and unpinned.

    python benchmarks/cores.py evaluate --target complex --methods ns_spirit --tasks 128
    python benchmarks/cores.py evaluate --target complex_open_forest --methods ns_spirit --tasks 128
    python benchmarks/cores.py train --source complex --runs 200

Everything after the command is given to it as is (plus --quiet and a fresh --out per run).
Its default worker count is the cores it may run on, so pinned it searches in its own process
and unpinned on one worker process per core: the comparison of the issue (#33). The runs
alternate pinned, unpinned, unpinned, pinned, ... (`--repeats` pairs, ABBA) so a drift of the
machine's speed hits both alike. A run's time is its process's wall time (interpreter start,
imports and outputs included); from its summary.json come the search time and, for train.py,
the learners' fit, so the fixed costs that do not spread over the cores (start-up, outputs,
fit) are reported beside, with the start-up alone (`<script> --help`, which imports the CLI).

With --ceiling each repeat also runs N copies of the pinned command at once, copy i pinned to the
i-th core (N = the cores): N independent processes are the most parallel work there is, so
N x pinned / (their wall time) is what these cores give when nothing is shared but the machine
(memory bandwidth, shared caches, the host's scheduling of the vCPUs): the ceiling to hold the
unpinned speed-up against.

Every run's outputs (evaluate: per_task.csv, curves.csv; train: runs.csv, dataset.npz, the learned
BCs) must be byte-identical to the first run's; exit status 1 if they are not.
Last line: `cores <command> pinned_s=<median> unpinned_s=<median> cores=<N> speedup=<x> identical=<yes|no>`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FILES = {
    "evaluate": ("per_task.csv", "curves.csv"),
    "train": ("runs.csv", "dataset.npz", "bcs/i2s.safetensors", "bcs/xs.safetensors", "bcs/autoencoder.safetensors"),
}


class Failure(Exception):
    """Reported as one line, `error: ...`, exit 2."""


def command(script: str, args: list[str], out: Path, pin: "str | None") -> list[str]:
    cmd = [sys.executable, str(ROOT / f"{script}.py"), *args, "--quiet", "--out", str(out)]
    return ["taskset", "-c", pin, *cmd] if pin is not None else cmd


def timed(cmd: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise Failure(f"{' '.join(cmd[-8:])} failed (exit {r.returncode}): {tail}")
    return dt


def outputs(script: str, out: Path) -> dict[str, bytes]:
    return {name: (out / name).read_bytes() for name in FILES[script] if (out / name).is_file()}


def differences(a: dict[str, bytes], b: dict[str, bytes]) -> list[str]:
    """The output files that differ (or exist in one only)."""
    return sorted(n for n in set(a) | set(b) if a.get(n) != b.get(n))


def together(script: str, args: list[str], outs: list[Path], cpus: list[int], cwd: Path) -> float:
    """Wall time of len(outs) copies of the command started at once, copy i pinned to cpus[i]."""
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(command(script, args, o, str(c)), cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        for o, c in zip(outs, cpus)
    ]
    errs = [p.communicate()[1].decode() for p in procs]
    dt = time.perf_counter() - t0
    for p, e in zip(procs, errs):
        if p.returncode != 0:
            raise Failure(f"a copy failed (exit {p.returncode}): {(e.strip().splitlines() or ['no output'])[-1]}")
    return dt


def measure(script: str, args: list[str], repeats: int, pin: str, work: Path, ceiling: bool = False) -> dict:
    """`repeats` ABBA pairs of the command pinned to `pin` and unpinned (and with `ceiling` N pinned copies
    at once); times, fixed costs, identity."""
    runs: list[dict] = []
    first: dict[str, bytes] | None = None
    different: list[str] = []
    cpus = sorted(os.sched_getaffinity(0))
    copies: list[float] = []
    for i in range(repeats):
        if ceiling:
            outs = [work / f"copies{i}_{c}" for c in cpus]
            copies.append(together(script, args, outs, cpus, work))
            print(f"copies {i + 1}: {len(cpus)} pinned copies at once {copies[-1]:7.2f} s", flush=True)
            if first is not None:
                different += [f"{o.name}/{n}" for o in outs for n in differences(first, outputs(script, o))]
            pending = outs
        for mode in ("pinned", "unpinned") if i % 2 == 0 else ("unpinned", "pinned"):
            out = work / f"run{len(runs)}_{mode}"
            wall = timed(command(script, args, out, pin if mode == "pinned" else None), work)
            s = json.loads((out / "summary.json").read_text())
            search = float(s.get("search_s") or 0.0)
            learn = float(s.get("learn_s") or 0.0)
            got = outputs(script, out)
            if first is None:
                first = got
                if not got:
                    raise Failure(f"the first run wrote none of {', '.join(FILES[script])}")
            different += [f"{out.name}/{n}" for n in differences(first, got)]
            runs.append({"mode": mode, "wall_s": wall, "search_s": search, "learn_s": learn, "ran_on": s["ran_on"]})
            print(
                f"run {len(runs)}: {mode:8s} {wall:7.2f} s (search {search:.2f} s, fit {learn:.2f} s, "
                f"rest {wall - search - learn:.2f} s) on {s['ran_on']}",
                flush=True,
            )
            shutil.rmtree(out, ignore_errors=True)
        if ceiling:
            different += [f"{o.name}/{n}" for o in pending for n in differences(first, outputs(script, o))]
            for o in pending:
                shutil.rmtree(o, ignore_errors=True)
    startup = {
        mode: timed(
            [
                *(["taskset", "-c", pin] if mode == "pinned" else []),
                sys.executable,
                str(ROOT / f"{script}.py"),
                "--help",
            ],
            work,
        )  # fmt: skip
        for mode in ("pinned", "unpinned")
    }
    med = {m: statistics.median(r["wall_s"] for r in runs if r["mode"] == m) for m in ("pinned", "unpinned")}
    rest = {
        m: statistics.median(r["wall_s"] - r["search_s"] - r["learn_s"] for r in runs if r["mode"] == m)
        for m in ("pinned", "unpinned")
    }
    fit = {m: statistics.median(r["learn_s"] for r in runs if r["mode"] == m) for m in ("pinned", "unpinned")}
    return {
        "command": script,
        "args": args,
        "cores": len(os.sched_getaffinity(0)),
        "pin": pin,
        "runs": runs,
        "pinned_s": med["pinned"],
        "unpinned_s": med["unpinned"],
        "speedup": med["pinned"] / med["unpinned"],
        "rest_s": rest,
        "fit_s": fit,
        "startup_s": startup,
        "identical": not different,
        "different": sorted(set(different)),
        **({"copies_s": copies, "ceiling": len(cpus) * med["pinned"] / statistics.median(copies)} if ceiling else {}),
    }


def main(argv: "list[str] | None" = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], usage="%(prog)s [options] {evaluate,train} ARGS")
    p.add_argument("--repeats", type=int, default=2, help="pairs of runs, alternating which goes first (default 2)")
    p.add_argument("--pin", default="0", help="the CPUs of the pinned runs, as taskset -c takes them (default 0)")
    p.add_argument("--json", help="also write the figures to this file")
    p.add_argument(
        "--ceiling", action="store_true", help="also time one pinned copy per core at once (the machine's ceiling)"
    )
    p.add_argument("script", choices=sorted(FILES), help="evaluate or train")
    a, rest = p.parse_known_args(argv)
    try:
        if a.repeats < 1:
            raise Failure(f"--repeats {a.repeats} is out of range; allowed: 1 or more")
        if shutil.which("taskset") is None:
            raise Failure("taskset is not installed (util-linux); it pins the one-core runs")
        for flag in ("--out", "--workers", "--ray", "--resume"):
            if flag in rest:
                raise Failure(f"{flag} is the benchmark's to set; give the command's other flags")
        if len(os.sched_getaffinity(0)) < 2:
            raise Failure("this process may run on one core only; nothing to compare")
        work = Path(tempfile.mkdtemp(prefix="cores_"))
        try:
            res = measure(a.script, rest, a.repeats, a.pin, work, a.ceiling)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    except Failure as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        f"{a.script}: pinned (taskset -c {a.pin}) median {res['pinned_s']:.2f} s, unpinned ({res['cores']} cores) "
        f"median {res['unpinned_s']:.2f} s: {res['speedup']:.2f}x; outputs identical: "
        f"{'yes' if res['identical'] else 'NO: ' + ', '.join(res['different'][:4])}"
    )
    print(
        f"fixed costs (wall - search - fit, median): pinned {res['rest_s']['pinned']:.2f} s, unpinned "
        f"{res['rest_s']['unpinned']:.2f} s, of which start-up ({a.script}.py --help) "
        f"{res['startup_s']['pinned']:.2f} / {res['startup_s']['unpinned']:.2f} s; learners' fit "
        f"{res['fit_s']['pinned']:.2f} / {res['fit_s']['unpinned']:.2f} s"
    )
    if a.ceiling:
        print(
            f"ceiling: {res['cores']} pinned copies at once, median {statistics.median(res['copies_s']):.2f} s: "
            f"{res['ceiling']:.2f}x the throughput of one; unpinned reaches {res['speedup'] / res['ceiling']:.0%} of it"
        )
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    print(
        f"cores {a.script} pinned_s={res['pinned_s']:.2f} unpinned_s={res['unpinned_s']:.2f} cores={res['cores']} "
        f"speedup={res['speedup']:.2f} identical={'yes' if res['identical'] else 'no'}"
    )
    return 0 if res["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
