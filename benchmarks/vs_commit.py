"""Throughput against an older commit: the same `evaluate.py` run, timed in COMMIT's checkout and in the working tree.

COMMIT is checked out in a temporary git worktree (`git worktree add --detach`),
removed afterwards, also after an error or Ctrl-C. For each target, the two
trees' top-level `evaluate.py` run in turn (old, new, new, old, ... for
--repeats runs each) as separate processes, each with `cwd=<tree>` and
`PYTHONPATH=<tree>` so it imports its own tree's torchbc (checked before any run:
the editable install points at one tree only). Every run gets the same flags
(--target T --tasks --max-evals --methods --threads --quiet, --bcs for learned-BC
methods) and a fresh --out folder. A run's time is its process's wall time
(interpreter start and imports included).

Reported per target: every run's time, the fastest and the median of each tree,
the speed-up old/new, evaluations per second (the sum of per_task.csv's
'evaluations' column over the run's wall time) and whether every run's
per_task.csv is byte-identical to the first old run's. Exits 1 when they differ
(the working tree must reproduce the old results) unless --allow-different.

    python benchmarks/vs_commit.py 23fb3ae --target complex --tasks 48 --max-evals 10000 --threads 1

--bcs DIR: the train.py folder for learned-BC methods (ns_spirit_i2s, ...), given
to both trees; by default each tree's committed BC set, results/paper/train_simple_forest
for forest targets and results/paper/train_complex for the others (a tree without it
needs --bcs).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE_METHODS = ("fitness", "ns_xy", "ns_action_history", "ns_spirit")  # methods that need no --bcs
FLAGS = ("--target", "--tasks", "--max-evals", "--methods", "--threads", "--quiet", "--out", "--bcs")


class Failure(Exception):
    """Reported as one line, `error: ...`, exit 2."""


def git(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise Failure(f"git {' '.join(args)}: {r.stderr.strip() or r.stdout.strip()}")
    return r


def resolve_commit(commit: str) -> str:
    if commit.startswith("-"):
        raise Failure(f"unknown commit {commit!r}")
    r = git("rev-parse", "--verify", "--quiet", f"{commit}^{{commit}}", check=False)
    if r.returncode != 0:
        raise Failure(f"unknown commit {commit!r} (not in the repository at {ROOT})")
    return r.stdout.strip()


def tree_env(tree: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tree), *filter(None, [env.get("PYTHONPATH")])])
    return env


class Child:
    """A subprocess that is killed if this process is interrupted while waiting for it."""

    @staticmethod
    def run(cmd: list[str], tree: Path) -> tuple[subprocess.CompletedProcess, float]:
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            cmd, cwd=tree, env=tree_env(tree), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            out, err = proc.communicate()
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        return subprocess.CompletedProcess(cmd, proc.returncode, out, err), time.perf_counter() - t0


PROBE = (
    "import runpy, sys\n"
    "import torchbc\n"
    "print(torchbc.__file__, flush=True)\n"
    "sys.argv = ['evaluate.py', '--help']\n"
    "runpy.run_path('evaluate.py', run_name='__main__')\n"
)


def probe(name: str, tree: Path, flags: list[str]) -> tuple[str, set[str]]:
    """Check that `tree`'s evaluate.py imports `tree`'s torchbc and accepts `flags`; (torchbc.__file__, its flags)."""
    if not (tree / "evaluate.py").is_file():
        raise Failure(f"{name} tree {tree} has no top-level evaluate.py")
    r, _ = Child.run([sys.executable, "-c", PROBE], tree)
    if r.returncode != 0 or not r.stdout.strip():
        tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise Failure(f"{name} tree: evaluate.py --help failed (exit {r.returncode}): {tail}")
    first, _, help_text = r.stdout.partition("\n")
    where = Path(first.strip()).resolve()
    if not where.is_relative_to(tree.resolve()):
        raise Failure(f"{name} tree {tree} imports torchbc from {where}, not from its own tree")
    missing = [f for f in flags if f not in help_text.split()]
    if missing:
        raise Failure(f"{name} tree's evaluate.py does not accept {', '.join(missing)}")
    return str(where), {w for w in help_text.split() if w.startswith("--")}


def learned_methods(method: str) -> list[str]:
    """The methods in the --methods value that need a learned BC (so --bcs)."""
    return [m for m in method.replace(",", " ").split() if m not in BASELINE_METHODS]


def default_bcs(target: str) -> str:
    return "results/paper/train_simple_forest" if "forest" in target else "results/paper/train_complex"


# The DNN of every commit before torchbc 0.2 (whose evaluate.py has no --init-weight): what a newer
# tree must be given to run the same searches as such an old commit.
LEGACY_DNN_FLAGS = ["--init-weight", "1", "--mutation-order", "structure_first", "--no-hidden-bias"]
# The DNN of the 0.2 commits (--init-weight, but no --hidden-bias yet).
DNN_0_2_FLAGS = ["--init-weight", "5", "--mutation-order", "weights_first", "--no-hidden-bias"]


def evaluate_cmd(
    args: argparse.Namespace, target: str, tree: Path, out: Path, extra: "list[str] | None" = None
) -> list[str]:
    cmd = [sys.executable, "evaluate.py", "--target", target, "--tasks", str(args.tasks), *(extra or [])]
    cmd += ["--max-evals", str(args.max_evals), "--methods", args.method, "--threads", str(args.threads)]
    cmd += ["--quiet", "--out", str(out)]
    learned = learned_methods(args.method)
    if args.bcs is not None:
        cmd += ["--bcs", str(Path(args.bcs).resolve())]
    elif learned:
        bcs = tree / default_bcs(target)
        if not bcs.is_dir():
            raise Failure(f"{tree} has no {default_bcs(target)} (needed by {', '.join(learned)}); pass --bcs DIR")
        cmd += ["--bcs", str(bcs)]
    return cmd


def evaluations(per_task: Path) -> int:
    with open(per_task, newline="") as f:
        return sum(int(row["evaluations"]) for row in csv.DictReader(f))


def first_difference(a: Path, b: Path) -> str:
    la, lb = a.read_text().splitlines(), b.read_text().splitlines()
    for i, (x, y) in enumerate(zip(la, lb)):
        if x != y:
            return f"line {i + 1}: old {x!r}, new {y!r}"
    return f"old has {len(la)} lines, new {len(lb)}" if len(la) != len(lb) else "line endings differ"


def measure(
    args: argparse.Namespace, target: str, trees: dict[str, Path], tmp: Path, extra: "dict[str, list[str]]"
) -> dict:
    times: dict[str, list[float]] = {"old": [], "new": []}
    outputs: dict[str, list[Path]] = {"old": [], "new": []}
    for rep in range(args.repeats):
        for name in ("old", "new") if rep % 2 == 0 else ("new", "old"):
            out = tmp / "runs" / f"{target}-{name}-{len(times[name]) + 1}"
            cmd = evaluate_cmd(args, target, trees[name], out, extra.get(name))
            r, dt = Child.run(cmd, trees[name])
            if r.returncode != 0:
                sys.stderr.write(r.stderr[-4000:])
                raise Failure(f"{target}: {name} evaluate.py failed (exit {r.returncode}): {' '.join(cmd[1:])}")
            if not (out / "per_task.csv").is_file():
                raise Failure(f"{target}: {name} evaluate.py wrote no {out / 'per_task.csv'}")
            times[name].append(dt)
            outputs[name].append(out / "per_task.csv")
            print(f"  {target:>20} {name} run {len(times[name])}: {dt:8.2f} s", flush=True)
    reference = outputs["old"][0].read_bytes()
    different = [(n, p) for n in ("old", "new") for p in outputs[n] if p.read_bytes() != reference]
    evals = {n: evaluations(outputs[n][0]) for n in ("old", "new")}
    res = {
        "target": target,
        "old_s": times["old"],
        "new_s": times["new"],
        "old_min_s": min(times["old"]),
        "new_min_s": min(times["new"]),
        "old_median_s": statistics.median(times["old"]),
        "new_median_s": statistics.median(times["new"]),
        "evaluations": evals,
        "identical": not different,
        "difference": None,
    }
    res["speedup"] = res["old_min_s"] / res["new_min_s"]
    res["speedup_median"] = res["old_median_s"] / res["new_median_s"]
    res["old_evals_per_s"] = evals["old"] / res["old_min_s"]
    res["new_evals_per_s"] = evals["new"] / res["new_min_s"]
    if different:
        name, path = different[0]
        res["difference"] = f"{name} {path.parent.name}: {first_difference(outputs['old'][0], path)}"
    return res


def report(results: list[dict]) -> None:
    print("\nfastest run of each tree (median in brackets); speed-up = old s / new s")
    head = f"{'target':>20} {'old s':>17} {'new s':>17} {'speed-up':>15} {'old evals/s':>12} {'new evals/s':>12}"
    print(head + f" {'identical':>9}")
    for r in results:
        print(
            f"{r['target']:>20} {r['old_min_s']:7.2f} ({r['old_median_s']:7.2f}) {r['new_min_s']:7.2f} "
            f"({r['new_median_s']:7.2f}) {r['speedup']:6.3f} ({r['speedup_median']:6.3f}) "
            f"{r['old_evals_per_s']:12,.0f} {r['new_evals_per_s']:12,.0f} {'yes' if r['identical'] else 'NO':>9}"
        )
    for r in results:
        if not r["identical"]:
            print(f"{r['target']}: per_task.csv differs: {r['difference']}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("commit", help="the old commit (e.g. 23fb3ae)")
    p.add_argument("--target", nargs="+", default=["simple_open"], help="target domain(s) (default simple_open)")
    p.add_argument("--tasks", type=int, default=48, help="test tasks per run (default 48)")
    p.add_argument("--max-evals", type=int, default=10000, help="evaluation budget per search (default 10000)")
    p.add_argument("--method", default="ns_spirit", help="evaluate.py --methods value (default ns_spirit)")
    p.add_argument("--threads", type=int, default=1, help="evaluate.py --threads for both trees (default 1)")
    p.add_argument("--bcs", metavar="DIR", help="train.py folder for learned-BC methods, given to both trees")
    p.add_argument("--repeats", type=int, default=2, help="runs per tree and target, alternating (default 2)")
    p.add_argument("--allow-different", action="store_true", help="report differing per_task.csv, exit 0")
    p.add_argument("--json", metavar="FILE", help="also write the measurements to FILE as JSON")
    p.add_argument(
        "--both",
        default="",
        metavar="FLAGS",
        help="more evaluate.py flags for both trees, one string (e.g. '--init-weight 5 --mutation-order "
        "weights_first', so that both run the same DNN whatever their defaults)",
    )
    return p


def _main(args: argparse.Namespace) -> int:
    for flag in ("tasks", "max_evals", "threads", "repeats"):
        if getattr(args, flag) < 1:
            raise Failure(f"--{flag.replace('_', '-')} must be at least 1")
    if args.bcs is not None and not Path(args.bcs).is_dir():
        raise Failure(f"--bcs {args.bcs}: no such folder")
    sha = resolve_commit(args.commit)
    subject = git("log", "-1", "--format=%h %s", sha).stdout.strip()
    head = git("log", "-1", "--format=%h", "HEAD").stdout.strip()
    dirty = len(git("status", "--short", "--untracked-files=no").stdout.splitlines())
    flags = [f for f in FLAGS if f != "--bcs" or args.bcs or learned_methods(args.method)]
    tmp = Path(tempfile.mkdtemp(prefix="vs_commit_"))
    old_tree = tmp / "old"
    try:
        git("worktree", "add", "--detach", str(old_tree), sha)
        trees = {"old": old_tree, "new": ROOT}
        print(f"old: {subject[:100]}")
        print(f"new: working tree {ROOT} (HEAD {head}, {dirty} modified tracked files)")
        known = {}
        for name, tree in trees.items():
            where, known[name] = probe(name, tree, flags)
            print(f"{name} imports {where}")
        both = shlex.split(args.both)
        extra: dict[str, list[str]] = {"old": list(both), "new": list(both)}
        if both:
            print(f"both get {' '.join(both)}")
        if "--init-weight" in known["new"] and "--init-weight" not in known["old"]:
            extra["new"] = LEGACY_DNN_FLAGS + both
            print(f"new also gets {' '.join(LEGACY_DNN_FLAGS)}: the old commit predates the 0.2 DNN defaults")
        elif "--no-hidden-bias" in known["new"] and "--no-hidden-bias" not in known["old"]:
            extra["new"] = DNN_0_2_FLAGS + both
            print(f"new also gets {' '.join(DNN_0_2_FLAGS)}: the old commit has the 0.2 DNN defaults")
        if args.bcs is not None:
            bcs = f"; --bcs {Path(args.bcs).resolve()} for both"
        elif learned_methods(args.method):
            bcs = f"; --bcs: each tree's {default_bcs('forest')} (forest targets) or {default_bcs('complex')}"
        else:
            bcs = ""
        print(
            f"settings: --tasks {args.tasks} --max-evals {args.max_evals} --methods {args.method} "
            f"--threads {args.threads}{bcs}; {args.repeats} runs per tree, alternating",
            flush=True,
        )
        results = [measure(args, t, trees, tmp, extra) for t in args.target]
    finally:
        cleanup(tmp, old_tree)
    report(results)
    if args.json:
        payload = {"commit": sha, "head": head, "settings": {k: v for k, v in vars(args).items() if k != "json"}}
        Path(args.json).write_text(json.dumps({**payload, "targets": results}, indent=1) + "\n")
    same = all(r["identical"] for r in results)
    print(f"per_task.csv identical: {'yes' if same else 'NO'}")
    return 0 if same or args.allow_different else 1


def cleanup(tmp: Path, worktree: Path) -> None:
    """Remove the worktree (and git's record of it) and the temporary folder; Ctrl-C is ignored meanwhile."""
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        if worktree.exists():
            git("worktree", "remove", "--force", str(worktree), check=False)
        shutil.rmtree(tmp, ignore_errors=True)
        git("worktree", "prune", check=False)
    finally:
        signal.signal(signal.SIGINT, previous)


def main(argv: "list[str] | None" = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))  # runs the clean-up, as Ctrl-C does
    try:
        return _main(args)
    except Failure as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
