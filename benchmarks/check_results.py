"""Committed-results check: regenerate a sample of results/ with the current code and
compare it with the committed files exactly, so a refactor or speed-up that changes any
result is caught.

For each target, `evaluate.py` runs on the first N test tasks (test task i is always the
i-th seed of the test range) with every method of the committed evaluation, the committed
BC folders and the committed settings (its config.toml, cross-checked with summary.json's
"settings"); every (method, task_seed) row of the new per_task.csv must equal the committed
row character for character (solved and evaluations). Then `train.py` runs the first M source
runs of results/train_complex with its settings: the new runs.csv rows must equal the first
M committed rows exactly, and dataset.npz's states / actions / success / task_seed must equal
the committed arrays restricted to those runs (same dtype, shape and values).

CPU numerics: train.py and evaluate.py run with MKL_CBWR=AVX (Intel MKL's conditional numerical
reproducibility mode: MKL's AVX code path on every CPU that has AVX) unless `--mkl-cbwr native`.
MKL picks its matrix-product code by CPU (SSE/AVX, AVX2 with FMA, AVX-512) and the paths round
differently; the searches' float64 novelty distances and float32 controller tables are MKL
products, and a rare near-tie then sends a search elsewhere. The committed results match MKL's
AVX path. Measured on an AVX-512 VM: MKL's native path changed 3 of the 950 default-sample rows
(and 2 of 224 rows at tasks 100-115 of simple_open and complex_open); MKL_CBWR=COMPATIBLE and
MKL_CBWR=AVX2 still changed some of those; MKL_CBWR=AVX reproduced all of them. On the rows
that differed, nothing else mattered: batch size (1, 16, 64 runs), 1 or 2 torch threads, Ray,
the methods run before in the same process, and nine committed code versions from ba986c2 to
23fb3ae all gave the same (native) value. On an AMD EPYC (Zen 2) VM, where MKL_CBWR=AVX is not
Intel's AVX path, 949 of the 950 rows were reproduced (README "Determinism").

Only the command line is used (`python evaluate.py ...`, `python train.py ...` as
subprocesses, run from the repository that holds this script) and plain file reading;
nothing is imported from torchbc, so the check survives moves of its internals.

    python benchmarks/check_results.py [--tasks 16] [--train-runs 64] [--targets simple complex ...]
        [--methods fitness,ns_spirit,...] [--threads 1] [--mkl-cbwr AVX|native] [--keep DIR] [--results DIR]

Prints one table (rows compared, rows differing, seconds per part), the first differing rows
of any part that differs, and exits 1 on any difference or failed run (0 when all equal).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAPER_TARGETS = ("simple", "complex", "simple_open", "complex_open", "simple_open_forest", "complex_open_forest")
# target name -> committed evaluate.py folder, relative to the results folder
EVAL_FOLDERS = {
    **{t: f"paper/{t}" for t in PAPER_TARGETS},  # the replication at the 0.2 defaults
    **{f"v1_{t}": f"paper_v1/{t}" for t in PAPER_TARGETS},  # the first one, 200 tasks, pre-0.2 DNN
    "lam1_complex_open": "lam1_complex_open",
}
TRAIN_FOLDER = "train_complex"
DATASET_ARRAYS = ("states", "actions", "success", "task_seed")
# settings that only size or schedule the sample (not what each run computes)
SAMPLE_KEYS = {"tasks", "methods", "runs", "batch_runs"}
SHOW = 5  # differing rows printed per part
MKL_CBWR = "AVX"  # MKL numerics the committed results are reproduced with (see the module docstring)
# Results committed before the [dnn] config section existed were made with the DNN defaults of that time;
# a committed config without [dnn] is regenerated with these (train.py / evaluate.py flags).
LEGACY_DNN = ["--init-weight", "1.0", "--mutation-order", "structure_first", "--no-hidden-bias"]


@dataclass
class Part:
    """One compared file: how many rows were compared, which differed, and how long it took."""

    name: str
    compared: int = 0
    diffs: list[str] = field(default_factory=list)  # one line per differing row
    error: str | None = None  # a run that failed or committed files that cannot be used
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.error is None and not self.diffs and self.compared > 0


# ----------------------------------------------------------------------------- reading


def read_lines(path: Path) -> list[str]:
    """A CSV file's lines as written, without line ends (byte-exact apart from the newline)."""
    with open(path, encoding="utf-8", newline="") as f:
        return f.read().splitlines()


def split(line: str) -> list[str]:
    return next(csv.reader(io.StringIO(line)))


def committed_settings(folder: Path) -> dict:
    """config.toml of a committed folder, checked against its summary.json "settings"."""
    with open(folder / "config.toml", "rb") as f:
        cfg = tomllib.load(f)
    with open(folder / "summary.json", encoding="utf-8") as f:
        settings = json.load(f).get("settings")
    if settings is not None and settings != cfg:
        keys = sorted(k for k in set(cfg) | set(settings) if cfg.get(k) != settings.get(k))
        raise ValueError(f"{folder}: config.toml and summary.json settings disagree on {', '.join(keys)}")
    return cfg


def dnn_flags(cfg: dict) -> list[str]:
    """The DNN flags that make the committed runs: the legacy defaults without [dnn]; with a [dnn] made before
    `hidden_bias` existed (torchbc 0.2), --no-hidden-bias; else none."""
    if "dnn" not in cfg:
        return LEGACY_DNN
    return [] if "hidden_bias" in cfg["dnn"] else ["--no-hidden-bias"]


def settings_drift(committed: dict, new_summary: Path) -> list[str]:
    """Settings of the regenerated run that differ from the committed ones (sample sizes aside)."""
    try:
        with open(new_summary, encoding="utf-8") as f:
            new = json.load(f).get("settings", {})
    except (OSError, ValueError) as e:
        return [f"new summary.json unreadable ({type(e).__name__})"]
    from torchbc.experiment.checkpoint import ADDED_LATER  # settings newer than the committed runs

    for key, value in ADDED_LATER.items():  # absent from a committed section: the earlier behaviour, as hashed
        section, name = key.split(".", 1)
        old, got = committed.get(section), new.get(section)
        if isinstance(old, dict) and isinstance(got, dict) and name not in old and got.get(name) == value:
            new[section] = {k: v for k, v in got.items() if k != name}
    return [
        f"setting {k}: committed {committed[k]!r}, new {new.get(k)!r}"
        for k in committed
        if k not in SAMPLE_KEYS and new.get(k) != committed[k]
    ]


# ----------------------------------------------------------------------------- comparisons


def task_sample(committed: Path, tasks: int) -> list[str]:
    """The committed evaluation's first `tasks` test seeds (as written), ascending."""
    seeds = sorted({split(line)[1] for line in read_lines(committed)[1:]}, key=int)
    if tasks > len(seeds):
        raise ValueError(f"{committed} holds {len(seeds)} tasks; asked for {tasks}")
    return seeds[:tasks]


def committed_labels(committed: Path, methods: list[str] | None = None) -> list[str]:
    """Method labels (e.g. ns_spirit_i2s@simple_forest) of a committed per_task.csv, in file order,
    kept to those whose method is in `methods` when given."""
    labels: list[str] = []
    for line in read_lines(committed)[1:]:
        label = split(line)[0]
        if label not in labels and (methods is None or label.split("@")[0] in methods):
            labels.append(label)
    return labels


def compare_per_task(committed: Path, new: Path, labels: list[str], seeds: list[str]) -> tuple[int, list[str]]:
    """Every (label, seed) row of `new` against `committed`, exactly. Missing and unexpected
    rows count as differences. Returns (rows compared, one line per differing row)."""
    old_lines, new_lines = read_lines(committed), read_lines(new)
    diffs: list[str] = []
    if not new_lines or new_lines[0] != old_lines[0]:
        diffs.append(f"header: committed {old_lines[0]!r}, new {new_lines[0] if new_lines else ''!r}")
    old = {tuple(split(line)[:2]): line for line in old_lines[1:]}
    got: dict[tuple[str, str], str] = {}
    for line in new_lines[1:]:
        key = tuple(split(line)[:2])
        if key in got:
            diffs.append(f"{key[0]} task {key[1]}: written twice")
        got[key] = line
    want = [(label, s) for label in labels for s in seeds]
    for key in want:
        if key not in old:
            diffs.append(f"{key[0]} task {key[1]}: not in the committed file")
        elif key not in got:
            diffs.append(f"{key[0]} task {key[1]}: missing from the new file (committed {old[key]!r})")
        elif got[key] != old[key]:
            diffs.append(f"{key[0]} task {key[1]}: committed {old[key]!r}, new {got[key]!r}")
    wanted = set(want)
    extra = [k for k in got if k not in wanted]
    diffs += [f"{k[0]} task {k[1]}: unexpected new row {got[k]!r}" for k in extra]
    return len(want), diffs


def compare_runs(committed: Path, new: Path, runs: int) -> tuple[int, list[str]]:
    """The new runs.csv against the first `runs` committed rows, line for line."""
    old_lines, new_lines = read_lines(committed), read_lines(new)
    if len(old_lines) - 1 < runs:
        raise ValueError(f"{committed} holds {len(old_lines) - 1} runs; asked for {runs}")
    diffs: list[str] = []
    if not new_lines or new_lines[0] != old_lines[0]:
        diffs.append(f"header: committed {old_lines[0]!r}, new {new_lines[0] if new_lines else ''!r}")
    new_rows = new_lines[1:]
    if len(new_rows) != runs:
        diffs.append(f"new runs.csv has {len(new_rows)} runs, expected {runs}")
    for i in range(runs):
        a = old_lines[1 + i]
        b = new_rows[i] if i < len(new_rows) else None
        if a != b:
            diffs.append(f"run {i}: committed {a!r}, new {b!r}")
    return runs, diffs


def compare_dataset(committed: Path, new: Path, task_seeds: list[int]) -> tuple[int, list[str]]:
    """dataset.npz arrays of the new training against the committed behaviours of runs `task_seeds`
    (their order and values, exactly). Returns (behaviours compared, differences)."""
    with np.load(committed, allow_pickle=False) as f:
        old = {k: f[k] for k in f.files}
    with np.load(new, allow_pickle=False) as f:
        got = {k: f[k] for k in f.files}
    keep = np.isin(old["task_seed"], np.asarray(task_seeds, dtype=old["task_seed"].dtype))
    diffs: list[str] = []
    for k in DATASET_ARRAYS:
        if k not in got:
            diffs.append(f"{k}: missing from the new dataset.npz")
            continue
        a, b = old[k][keep], got[k]
        if a.dtype != b.dtype or a.shape != b.shape:
            diffs.append(f"{k}: committed {a.dtype}{list(a.shape)}, new {b.dtype}{list(b.shape)}")
        elif not np.array_equal(a, b):
            rows = np.flatnonzero((a != b).reshape(len(a), -1).any(axis=1))
            diffs.append(
                f"{k}: {len(rows)} behaviours differ, first at row {rows[0]} "
                f"(task_seed {old['task_seed'][keep][rows[0]]})"
            )
    return int(keep.sum()), diffs


# ----------------------------------------------------------------------------- running


def child_env(threads: int, mkl_cbwr: str | None = MKL_CBWR) -> dict:
    """The environment of train.py / evaluate.py: `threads` BLAS/OpenMP threads, and MKL_CBWR set
    to `mkl_cbwr` (None or "native": removed, so MKL picks its code path by CPU)."""
    env = dict(os.environ)
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[v] = str(threads)
    env.pop("MKL_CBWR", None)
    if mkl_cbwr and mkl_cbwr.lower() != "native":
        env["MKL_CBWR"] = mkl_cbwr
    return env


def run_cli(script: str, args: list[str], threads: int, cwd: Path, mkl_cbwr: str | None = MKL_CBWR) -> tuple[int, str]:
    """`python <repo>/<script> args` in a fresh interpreter; returns (exit code, output tail)."""
    env = child_env(threads, mkl_cbwr)
    r = subprocess.run(
        [sys.executable, str(ROOT / script), *args, "--threads", str(threads), "--quiet"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    return r.returncode, (r.stdout + r.stderr)[-2000:]


def check_target(
    target: str,
    results: Path,
    tasks: int,
    methods: list[str] | None,
    threads: int,
    out: Path,
    log=print,
    mkl_cbwr: str | None = MKL_CBWR,
) -> Part:
    """Regenerate the first `tasks` tasks of one committed evaluation and compare them."""
    part = Part(target)
    t0 = time.perf_counter()
    try:
        folder = results / EVAL_FOLDERS[target]
        cfg = committed_settings(folder)
        committed = folder / "per_task.csv"
        if len(cfg.get("targets", [])) != 1:
            raise ValueError(f"{folder}/config.toml evaluates {cfg.get('targets')}, not one target")
        labels = committed_labels(committed, methods)
        if not labels:
            raise ValueError(f"none of the methods {methods} is in {committed}")
        seeds = task_sample(committed, tasks)
        bases = list(dict.fromkeys(label.split("@")[0] for label in labels))
        first = int(cfg.get("first_test", 0))
        sample = ["--tasks", str(tasks)] if first == 0 else ["--test-seeds", f"{first}:{first + tasks}"]
        bcs = ["--bcs", *cfg["bcs"]] if cfg.get("bcs") else []  # as committed: relative to results/..
        args = [
            "--config",
            str((folder / "config.toml").resolve()),
            "--target",
            cfg["targets"][0],
            *bcs,
            "--pairing",
            cfg["pairing"],
            "--seed",
            str(cfg["seed"]),
            "--max-evals",
            str(cfg["search"]["max_evals"]),
            "--batch-runs",
            str(cfg["batch_runs"]),
            "--methods",
            ",".join(bases),
            *sample,
            "--out",
            str(out),
            *dnn_flags(cfg),
        ]
        log(f"[{target}] evaluate.py: {len(labels)} methods x {tasks} tasks ...")
        code, tail = run_cli("evaluate.py", args, threads, results.resolve().parent, mkl_cbwr)
        if code != 0:
            part.error = f"evaluate.py exited {code}: {tail.strip()}"
        else:
            part.compared, part.diffs = compare_per_task(committed, out / "per_task.csv", labels, seeds)
            part.warnings = settings_drift(cfg, out / "summary.json")
    except (OSError, ValueError, KeyError, IndexError) as e:
        part.error = f"{type(e).__name__}: {e}"
    part.seconds = time.perf_counter() - t0
    return part


def check_train(
    results: Path, runs: int, threads: int, out: Path, log=print, mkl_cbwr: str | None = MKL_CBWR
) -> list[Part]:
    """Regenerate the first `runs` source runs of results/train_complex and compare them."""
    name = TRAIN_FOLDER
    rparts = [Part(f"{name} runs.csv"), Part(f"{name} dataset.npz")]
    t0 = time.perf_counter()
    try:
        folder = results / name
        cfg = committed_settings(folder)
        args = [
            "--config",
            str((folder / "config.toml").resolve()),
            "--source",
            cfg["source"],
            "--runs",
            str(runs),
            "--first-task",
            str(cfg["first_task"]),
            "--seed",
            str(cfg["seed"]),
            "--batch-runs",
            str(cfg["batch_runs"]),
            "--out",
            str(out),
            *dnn_flags(cfg),
        ]
        log(f"[{name}] train.py: {runs} source runs ...")
        code, tail = run_cli("train.py", args, threads, results.resolve().parent, mkl_cbwr)
        if code != 0:
            rparts[0].error = rparts[1].error = f"train.py exited {code}: {tail.strip()}"
        else:
            rparts[0].compared, rparts[0].diffs = compare_runs(folder / "runs.csv", out / "runs.csv", runs)
            seeds = [int(split(line)[0]) for line in read_lines(folder / "runs.csv")[1 : 1 + runs]]
            rparts[1].compared, rparts[1].diffs = compare_dataset(folder / "dataset.npz", out / "dataset.npz", seeds)
            rparts[0].warnings = settings_drift(cfg, out / "summary.json")
    except (OSError, ValueError, KeyError, IndexError) as e:
        rparts[0].error = rparts[1].error = f"{type(e).__name__}: {e}"
    rparts[0].seconds = time.perf_counter() - t0
    return rparts


def run_check(
    targets=PAPER_TARGETS,
    tasks: int = 16,
    train_runs: int = 64,
    methods: list[str] | None = None,
    threads: int = 1,
    keep: str | Path | None = None,
    results: str | Path = ROOT / "results",
    log=print,
    mkl_cbwr: str | None = MKL_CBWR,
) -> list[Part]:
    """The whole check; returns one Part per compared file (targets first, then training)."""
    results = Path(results)
    log(
        f"CPU: {cpu_summary()}; MKL_CBWR={child_env(threads, mkl_cbwr).get('MKL_CBWR', '(unset: native)')}, "
        f"{threads} thread(s) per run"
    )
    with tempfile.TemporaryDirectory(prefix="check_results_") as tmp:
        work = Path(keep) if keep is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        parts = [check_target(t, results, tasks, methods, threads, work / t, log, mkl_cbwr) for t in targets]
        if train_runs > 0:
            parts += check_train(results, train_runs, threads, work / TRAIN_FOLDER, log, mkl_cbwr)
    return parts


def cpu_summary() -> str:
    """The CPU model and its widest vector extension, from /proc/cpuinfo (Linux; else 'unknown')."""
    try:
        info = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return "unknown"
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "unknown")
    flags = set(next((ln.split(":", 1)[1].split() for ln in info.splitlines() if ln.startswith("flags")), []))
    isa = next((f for f in ("avx512f", "avx2", "avx") if f in flags), "no AVX")
    return f"{model} ({isa})"


def report(parts: list[Part], total_s: float, log=print) -> bool:
    """Print the table and the first differences; True when everything compared equal."""
    w = max(len(p.name) for p in parts) if parts else 4
    log(f"\n{'part':<{w}}  {'rows compared':>13}  {'rows differing':>14}  {'time':>8}  result")
    for p in parts:
        secs = f"{p.seconds:7.1f}s" if p.seconds else "        "
        verdict = "ERROR" if p.error else ("equal" if p.ok else ("DIFFERENT" if p.diffs else "nothing compared"))
        log(f"{p.name:<{w}}  {p.compared:>13}  {len(p.diffs):>14}  {secs}  {verdict}")
    log(
        f"{'total':<{w}}  {sum(p.compared for p in parts):>13}  {sum(len(p.diffs) for p in parts):>14}  {total_s:7.1f}s"
    )
    for p in parts:
        if p.error:
            log(f"\n{p.name}: {p.error}")
        if p.diffs:
            log(f"\n{p.name}: {len(p.diffs)} rows differ; first {min(SHOW, len(p.diffs))}:")
            for d in p.diffs[:SHOW]:
                log(f"  {d}")
        for wline in p.warnings:
            log(f"{p.name}: warning: {wline}")
    ok = bool(parts) and all(p.ok for p in parts)
    log(
        "\nresult: "
        + (
            "all compared rows equal the committed results"
            if ok
            else "DIFFERENCES from the committed results (or a run that failed)"
        )
    )
    return ok


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", type=int, default=16, help="test tasks per target (default 16)")
    p.add_argument(
        "--train-runs",
        type=int,
        default=64,
        help=f"source runs of results/{TRAIN_FOLDER} to regenerate; 0 skips training (default 64)",
    )
    p.add_argument(
        "--targets",
        nargs="+",
        default=list(PAPER_TARGETS),
        choices=list(EVAL_FOLDERS),
        help="committed evaluations to check (default the six of results/paper)",
    )
    p.add_argument("--methods", help="comma-separated methods to keep (default every committed method)")
    p.add_argument("--threads", type=int, default=1, help="CPU threads per train.py / evaluate.py (default 1)")
    p.add_argument(
        "--mkl-cbwr",
        default=MKL_CBWR,
        help=f"MKL_CBWR for train.py / evaluate.py, or 'native' to let MKL pick its code path by CPU "
        f"(default {MKL_CBWR}: what reproduces the committed results; see the module docstring)",
    )
    p.add_argument("--keep", help="write the regenerated outputs here instead of a temporary folder")
    p.add_argument(
        "--results",
        default=str(ROOT / "results"),
        help="the committed results folder (default the repository's results/)",
    )
    a = p.parse_args(argv)
    if a.tasks < 1 or a.train_runs < 0 or a.threads < 1:
        p.error("--tasks and --threads must be >= 1, --train-runs >= 0")
    methods = [m.strip() for m in a.methods.split(",") if m.strip()] if a.methods else None
    if a.keep and Path(a.keep).exists() and any(Path(a.keep).iterdir()):
        p.error(f"--keep {a.keep!r} must be new or empty")
    t0 = time.perf_counter()
    parts = run_check(
        a.targets,
        a.tasks,
        a.train_runs,
        methods,
        a.threads,
        a.keep,
        a.results,
        log=lambda s: print(s, flush=True),
        mkl_cbwr=a.mkl_cbwr,
    )
    return 0 if report(parts, time.perf_counter() - t0, log=lambda s: print(s, flush=True)) else 1


if __name__ == "__main__":
    sys.exit(main())
