"""`python evaluate.py`: every method on held-out test tasks, and the Figure 6 curves (SPEC §7).

Each method (objective search, novelty search with a hand-made, generic or
learned BC) runs once on each of the same N test tasks, drawn from the test seed
range, which never overlaps the training range. Results per task, percent-solved
curves with standard errors, paired significance tests, figures and TensorBoard
logs go to --out. Progress is checkpointed after each batch of runs; `--resume`
finishes an interrupted evaluation with the same results.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from itertools import combinations
from typing import Any

import numpy as np

from torchbc.cli.common import (
    Parser,
    add_ray_flag,
    add_threads_flag,
    apply_threads,
    peak_rss_mb,
    prepare_out,
    resolve_settings,
    run_main,
    versions,
)
from torchbc.cli.common import result_hash as _result_hash
from torchbc.experiment.config import dump_toml, from_dict, load_toml, to_dict
from torchbc.analysis.curves import eval_grid, mcnemar, solved_curve, summary_stats
from torchbc.experiment.distributed import log, make_executor
from torchbc.experiment.resources import estimate
from torchbc.errors import UsageError
from torchbc.sensors import n_spirit_features
from torchbc.fileio import read_csv, write_atomic, write_csv, write_json
from torchbc.maze import DOMAINS, get_domain
from torchbc.cli.maze import parse_seed_range
from torchbc.experiment.settings import LEARNED, METHODS, PAPER_SOURCES, EvalConfig
from torchbc.experiment.tasks import TEST

CONFIG = "config.toml"
CHECKPOINT = "checkpoint.json"
SUMMARY = "summary.json"
PER_TASK_HEADER = ("method", "task_seed", "solved", "evaluations")
CURVES_HEADER = ("target", "method", "evaluations", "solved_fraction", "stderr")
# Settings a resume may change: batch_runs only schedules the work (runs are
# batch-independent); tasks may grow or shrink, since test task i is always
# first_test + i and each (method, task) result stands on its own, so a finished
# evaluation can be extended to more tasks without redoing any.
NOT_RESULTS = ("batch_runs", "tasks", "ray")
BASELINE_BC = {"ns_xy": "xy", "ns_action_history": "action_history", "ns_spirit": "spirit"}


# ----------------------------------------------------------------------------- learned BCs


@dataclass
class BCFolder:
    """The learned BCs of one `train.py` output folder."""

    path: str
    source: str
    n_states: int
    learners: dict[str, Any]  # learner name -> fitted learner


def load_bc_folder(path: str) -> BCFolder:
    """Read a `train.py` folder: its summary and every learned BC in bcs/ (safetensors; no code runs)."""
    from torchbc.learners import load_learner

    if not os.path.isdir(path):
        raise UsageError(f"--bcs {path!r} is not a folder; allowed: an output folder of train.py")
    sp = os.path.join(path, "summary.json")
    if not os.path.isfile(sp):
        raise UsageError(f"--bcs {path!r} has no summary.json: not a finished train.py output (resume it first?)")
    try:
        with open(sp, encoding="utf-8") as f:
            summary = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(f"--bcs {path!r}: summary.json is unreadable ({type(e).__name__})") from None
    if not isinstance(summary, dict) or summary.get("format") != "torchbc.experiment.train":
        raise UsageError(f"--bcs {path!r}: summary.json is not from torchbc's train.py")
    source = summary.get("source")
    if source not in DOMAINS:
        raise UsageError(f"--bcs {path!r}: summary.json names an unknown source domain {source!r}")
    n_states = get_domain(source).n_states
    learners = {}
    for name in LEARNED.values():
        f = os.path.join(path, "bcs", f"{name}.safetensors")
        if name in summary.get("learners", {}) and not os.path.isfile(f):
            raise UsageError(f"--bcs {path!r}: {f!r} is listed in summary.json but missing")
        if os.path.isfile(f):
            est = load_learner(f, what="--bcs file")
            if est.n_features_in_ != n_spirit_features(n_states):
                raise UsageError(f"--bcs file {f!r} has {est.n_features_in_} features; source {source!r} has {n_spirit_features(n_states)}")
            learners[name] = est
    if not learners:
        raise UsageError(f"--bcs {path!r} holds no learned BC (bcs/*.safetensors)")
    return BCFolder(path=path, source=source, n_states=n_states, learners=learners)


@dataclass(frozen=True)
class Method:
    """One line of Figure 6: a search method and, for novelty search, its BC."""

    label: str
    method: str  # one of METHODS
    folder: "BCFolder | None" = None

    def search(self) -> tuple[str, Any]:
        """(search method, BC) for run_search."""
        if self.method == "fitness":
            return "fitness", None
        if self.method in BASELINE_BC:
            return "novelty", BASELINE_BC[self.method]
        return "novelty", self.folder.learners[LEARNED[self.method]].to_bc()


def plan_methods(cfg: EvalConfig, target: str, folders: list[BCFolder]) -> list[Method]:
    """The methods run on `target`: the requested ones (or all the BCs allow), labelled by source when several."""
    n_states = get_domain(target).n_states
    usable = [f for f in folders if f.n_states == n_states]
    if cfg.pairing == "paper" and target in PAPER_SOURCES:
        usable = [f for f in usable if f.source in PAPER_SOURCES[target]]
    wanted = cfg.methods or METHODS
    out: list[Method] = []
    for m in wanted:
        if m not in LEARNED:
            out.append(Method(m, m))
            continue
        have = [f for f in usable if LEARNED[m] in f.learners]
        if not have and cfg.methods:
            if not folders:
                raise UsageError(f"method {m!r} needs learned BCs: give --bcs DIR (an output folder of train.py)")
            why = ", ".join(f"{f.path!r} (source {f.source}, {n_spirit_features(f.n_states)} features)" for f in folders)
            raise UsageError(
                f"method {m!r} on target {target!r} ({n_spirit_features(n_states)} SPIRIT features) has no usable learned BC among {why}"
            )
        sources = [f.source for f in have]
        for f in have:
            tag = f.source if sources.count(f.source) == 1 else os.path.basename(os.path.normpath(f.path))
            out.append(Method(m if len(have) == 1 else f"{m}@{tag}", m, f))
    return out


# ----------------------------------------------------------------------------- settings


def build_parser() -> Parser:
    p = Parser(
        prog="evaluate.py",
        description=__doc__.split("\n\n")[0],
        epilog="Outputs in --out (one target): curves.csv, per_task.csv, summary.json, figure6_<target>.png, tb/, "
        "config.toml. Several targets: one such folder per target, plus figure6.png, table.md, table.csv, curves.csv "
        "and summary.json over all. Methods: " + ", ".join(METHODS) + ". Domains: " + ", ".join(DOMAINS) + ".",
    )
    p.add_argument("--target", help="target domain (default: the config's targets, else simple_open)")
    p.add_argument("--bcs", nargs="+", metavar="DIR", help="train.py output folder(s) holding learned BCs")
    p.add_argument("--methods", help="comma-separated methods (default: all that the given BCs allow)")
    p.add_argument("--tasks", type=int, help="run on the first N test tasks (default 100; the paper used 5,000)")
    p.add_argument("--test-seeds", metavar="A:B", help="run on test tasks A to B-1 of the test range (which holds "
                   f"{len(TEST):,} tasks), so separate experiments can use separate tasks")
    p.add_argument("--pairing", choices=("compatible", "paper"), help="which BC folders serve a target: every one whose "
                   "sensors fit (compatible, the default) or only the target's sources in SPEC §7 (paper)")
    p.add_argument("--max-evals", type=int, help="evaluation budget per run (default 10,000)")
    p.add_argument("--out", default="runs/evaluate", help="output folder; new or empty unless --resume (default runs/evaluate)")
    p.add_argument("--config", help="a TOML settings file (e.g. configs/paper.toml); flags override it")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:N")
    p.add_argument("--seed", type=int, help="experiment seed: each run's random stream comes from (seed, task seed)")
    p.add_argument("--batch-runs", type=int, help="runs searched together; a checkpoint follows each batch (default 64)")
    p.add_argument("--resume", action="store_true", help="finish the interrupted evaluation in --out with its saved settings")
    add_ray_flag(p)
    add_threads_flag(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _overrides(args: Any) -> dict:
    first, tasks = None, args.tasks
    if args.test_seeds is not None:
        if args.tasks is not None:
            raise UsageError("give --tasks N or --test-seeds A:B, not both")
        r = parse_seed_range(args.test_seeds, "--test-seeds")
        if r.stop > len(TEST):
            raise UsageError(f"--test-seeds {args.test_seeds!r} goes past the test range; allowed: A:B with B <= {len(TEST)}")
        first, tasks = r.start, len(r)
    methods = None
    if args.methods is not None:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        if not methods:
            raise UsageError("--methods is empty; allowed: a comma-separated list from " + ", ".join(METHODS))
    return {
        "targets": [args.target] if args.target is not None else None,
        "bcs": args.bcs,
        "methods": methods,
        "tasks": tasks,
        "first_test": first,
        "search.max_evals": args.max_evals,
        "pairing": args.pairing,
        "seed": args.seed,
        "batch_runs": args.batch_runs,
        "ray.address": args.ray,
    }


def result_hash(cfg: EvalConfig) -> str:
    return _result_hash(cfg, NOT_RESULTS)


def resolve_config(args: Any) -> EvalConfig:
    return resolve_settings(EvalConfig, args, _overrides(args), NOT_RESULTS, CONFIG)


# ----------------------------------------------------------------------------- running


class Results:
    """Per-task outcomes so far, keyed by (target, label, task seed); saved atomically after each batch."""

    def __init__(self, cfg: EvalConfig) -> None:
        self.cfg = cfg
        self.rows: dict[tuple[str, str, int], tuple[bool, int]] = {}
        self.elapsed = 0.0

    def save(self, path: str) -> None:
        rows = [[t, m, s, int(v[0]), v[1]] for (t, m, s), v in self.rows.items()]
        obj = {"format": "torchbc.experiment.evaluate-checkpoint", "version": 1, "hash": result_hash(self.cfg),
               "elapsed_s": self.elapsed, "rows": rows}
        write_atomic(path, lambda f: f.write(json.dumps(obj)))

    @classmethod
    def from_outputs(cls, cfg: EvalConfig, out: str) -> "Results":
        """The results of a finished evaluation in `out`, read back from its per_task.csv files."""
        res = cls(cfg)
        for t in cfg.targets:
            folder = out if len(cfg.targets) == 1 else os.path.join(out, t)
            for r in read_csv(os.path.join(folder, "per_task.csv"), PER_TASK_HEADER, "per_task"):
                res.rows[(t, r["method"], int(r["task_seed"]))] = (r["solved"] == "1", int(r["evaluations"]))
        try:
            with open(os.path.join(out, SUMMARY), encoding="utf-8") as f:
                s = json.load(f)
            res.elapsed = float(s.get("search_s", 0.0))  # a combined summary has no total: extend from 0
        except (OSError, ValueError, TypeError, AttributeError):
            pass
        return res

    @classmethod
    def load(cls, path: str, cfg: EvalConfig) -> "Results":
        try:
            with open(path, encoding="utf-8") as f:
                obj = json.load(f)
            if obj.get("format") == "torchbc.experiment.evaluate-checkpoint" and obj.get("version") != 1:
                raise UsageError(f"checkpoint {path!r} has format version {obj.get('version')!r}; this torchbc reads 1")
            if obj.get("format") != "torchbc.experiment.evaluate-checkpoint" or obj.get("hash") != result_hash(cfg):
                raise UsageError(f"checkpoint {path!r} belongs to other settings; start again in another --out")
            res = cls(cfg)
            res.elapsed = float(obj["elapsed_s"])
            for t, m, s, solved, ev in obj["rows"]:
                res.rows[(str(t), str(m), int(s))] = (bool(solved), int(ev))
        except UsageError:
            raise
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise UsageError(f"checkpoint {path!r} is damaged ({type(e).__name__}); start again in another --out") from None
        return res


def run_all(cfg: EvalConfig, plans: dict[str, list[Method]], res: Results, out: str, executor: Any, quiet: bool) -> None:
    """Every (target, method, task) not yet in `res`, as shards of `batch_runs` runs, checkpointing after each.

    Tasks are taken a block of `batch_runs` at a time, every method on the block
    before the next: only one block's mazes are held in memory (forest mazes are
    large), and an interrupted evaluation already has paired results for its
    first blocks. Shards may finish in any order (on Ray); results are keyed by
    (target, method, task), so the order never shows in the files.
    """
    from tqdm.auto import tqdm

    from torchbc.experiment.distributed import Shard

    seeds = list(TEST.seeds(cfg.first_test, cfg.tasks))
    search = {m: cfg.search.config(m) for m in ("fitness", "novelty")}
    bcs: dict[tuple[str, str], tuple[str, Any]] = {}
    shards: list[Shard] = []
    for target, methods in plans.items():
        for lo in range(0, len(seeds), cfg.batch_runs):
            block = seeds[lo : lo + cfg.batch_runs]
            for m in methods:
                todo = tuple(s for s in block if (target, m.label, s) not in res.rows)
                if not todo:
                    continue
                if (target, m.label) not in bcs:
                    bcs[(target, m.label)] = m.search()
                kind, bc = bcs[(target, m.label)]
                shards.append(Shard(len(shards), target, todo, kind, bc, search[kind], cfg.seed, tag=(target, m.label)))
    wanted = len(seeds) * sum(len(ms) for ms in plans.values())
    bar = tqdm(total=wanted, initial=wanted - sum(len(s.seeds) for s in shards), unit="run", desc="evaluate",
               disable=quiet)
    t_last = time.perf_counter()
    try:
        for shard, runs in executor.map(shards):
            target, label = shard.tag
            for r in runs:
                res.rows[(target, label, r.task_seed)] = (r.solved, r.evaluations)
            now = time.perf_counter()
            res.elapsed += now - t_last
            t_last = now
            res.save(os.path.join(out, CHECKPOINT))
            bar.set_description(f"{target} {label}")
            bar.update(len(runs))
            bar.set_postfix(solved=sum(res.rows.get((target, label, s), (False,))[0] for s in seeds))
    finally:
        bar.close()


# ----------------------------------------------------------------------------- outputs


def target_results(cfg: EvalConfig, target: str, methods: list[Method], res: Results) -> dict:
    """Per method: solved and evaluations arrays over the test tasks (task order), curves and statistics."""
    seeds = list(TEST.seeds(cfg.first_test, cfg.tasks))
    grid = eval_grid(cfg.search.max_evals, cfg.curve_points)
    out = {}
    for m in methods:
        solved = np.array([res.rows[(target, m.label, s)][0] for s in seeds], dtype=bool)
        ev = np.array([res.rows[(target, m.label, s)][1] for s in seeds], dtype=np.int64)
        frac, se = solved_curve(solved, ev, grid)
        out[m.label] = {"method": m, "solved": solved, "evaluations": ev, "grid": grid, "fraction": frac, "stderr": se}
    return out


def write_target(cfg: EvalConfig, target: str, data: dict, folder: str) -> dict:
    """per_task.csv, curves.csv, figure6_<target>.png, TensorBoard curves and summary.json for one target."""
    from torch.utils.tensorboard import SummaryWriter

    from torchbc.analysis.figures import figure6
    from torchbc.maze.render import save_figure

    os.makedirs(folder, exist_ok=True)
    seeds = list(TEST.seeds(cfg.first_test, cfg.tasks))
    write_csv(os.path.join(folder, "per_task.csv"), PER_TASK_HEADER,
              [(label, s, int(d["solved"][i]), int(d["evaluations"][i])) for label, d in data.items()
               for i, s in enumerate(seeds)])
    curves = {label: (d["grid"], d["fraction"], d["stderr"]) for label, d in data.items()}
    write_csv(os.path.join(folder, "curves.csv"), CURVES_HEADER, curve_rows(target, curves))
    fig = figure6(curves, f"{target}: {cfg.tasks} test tasks")
    write_atomic(os.path.join(folder, f"figure6_{target}.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    tb = os.path.join(folder, "tb")
    shutil.rmtree(tb, ignore_errors=True)  # written whole from the results, so a resume never doubles a point
    writer = SummaryWriter(tb)
    for label, d in data.items():
        for e, p in zip(d["grid"], d["fraction"]):
            writer.add_scalar(f"{target}/{label}", 100.0 * float(p), int(e))
    writer.close()
    methods = {label: {"method": d["method"].method, "bcs": d["method"].folder.path if d["method"].folder else None,
                       "source": d["method"].folder.source if d["method"].folder else None,
                       **summary_stats(d["solved"], d["evaluations"])} for label, d in data.items()}
    paired = [{"a": a, "b": b, **mcnemar(data[a]["solved"], data[b]["solved"])} for a, b in combinations(data, 2)]
    return {"target": target, "tasks": cfg.tasks,
            "test_seeds": {"range": TEST.name, "first": seeds[0], "last": seeds[-1]},
            "methods": methods, "paired_tests": paired}


def curve_rows(target: str, curves: dict) -> list[tuple]:
    """curves.csv rows from {label: (grid, fraction, stderr)}."""
    return [(target, label, int(e), repr(float(p)), repr(float(s))) for label, (g, fr, se) in curves.items()
            for e, p, s in zip(g, fr, se)]


def table_markdown(summaries: list[dict]) -> str:
    """Solved fraction ± standard error per (target, method): the README / report table."""
    labels: list[str] = []
    for s in summaries:
        labels += [m for m in s["methods"] if m not in labels]
    head = "| method | " + " | ".join(f"{s['target']} (n={s['tasks']})" for s in summaries) + " |"
    lines = [head, "|---|" + "---|" * len(summaries)]
    for label in labels:
        cells = []
        for s in summaries:
            m = s["methods"].get(label)
            cells.append("" if m is None else f"{100 * m['solved_fraction']:.1f} ± {100 * m['stderr']:.1f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_outputs(cfg: EvalConfig, plans: dict[str, list[Method]], res: Results, out: str, device: Any,
                  ran_on: str = "this process") -> dict:
    """Per-target outputs (in --out for one target, --out/<target>/ for several), then the combined ones."""
    single = len(cfg.targets) == 1
    common = {"format": "torchbc.experiment.evaluate", "version": 1, "settings": to_dict(cfg), "result_hash": result_hash(cfg),
              "search_s": round(res.elapsed, 2), "device": str(device), "ran_on": ran_on,
              "peak_rss_mb": peak_rss_mb(), "versions": versions()}
    folders = []
    for target, methods in plans.items():
        data = target_results(cfg, target, methods, res)
        folder = out if single else os.path.join(out, target)
        summary = {**write_target(cfg, target, data, folder), **common}
        write_atomic(os.path.join(folder, "table.md"), lambda f: f.write(table_markdown([summary])))
        if not single:
            write_json(os.path.join(folder, SUMMARY), summary)
        folders.append(folder)
    if single:
        write_json(os.path.join(out, SUMMARY), summary)  # last: marks a finished evaluation
    else:
        summary = combine(folders, out)
    try:
        os.unlink(os.path.join(out, CHECKPOINT))
    except OSError:
        pass
    return summary


def read_target(folder: str) -> tuple[dict, dict]:
    """(summary, curves {label: (grid, fraction, stderr)}) of one finished single-target evaluation."""
    path = os.path.join(folder, SUMMARY)
    try:
        with open(path, encoding="utf-8") as f:
            s = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(f"{folder!r} is not a finished evaluation (cannot read summary.json: {type(e).__name__})") from None
    if not isinstance(s, dict) or s.get("format") != "torchbc.experiment.evaluate" or "methods" not in s:
        raise UsageError(f"{folder!r}: summary.json is not a single-target evaluate.py summary")
    curves: dict[str, list] = {}
    for r in read_csv(os.path.join(folder, "curves.csv"), CURVES_HEADER, "curves"):
        curves.setdefault(r["method"], []).append((int(r["evaluations"]), float(r["solved_fraction"]), float(r["stderr"])))
    return s, {m: tuple(np.array(c).T) for m, c in curves.items()}


def combine(folders: list[str], out: str) -> dict:
    """One figure (a panel per target, like the paper's Figure 6), table and summary over several evaluations."""
    from torchbc.analysis.figures import figure6_panels
    from torchbc.maze.render import save_figure

    loaded = [read_target(f) for f in folders]
    targets = [s["target"] for s, _ in loaded]
    if len(set(targets)) != len(targets):
        raise UsageError(f"cannot combine evaluations that repeat a target: {targets}")
    summaries = [s for s, _ in loaded]
    fig = figure6_panels({s["target"]: c for s, c in loaded})
    write_atomic(os.path.join(out, "figure6.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    write_csv(os.path.join(out, "curves.csv"), CURVES_HEADER, [row for s, c in loaded for row in curve_rows(s["target"], c)])
    write_csv(os.path.join(out, "table.csv"), ("target", "method", "source", "tasks", "solved", "solved_fraction", "stderr",
                                               "mean_evaluations_to_solve", "median_evaluations_to_solve"),
              [(s["target"], label, m.get("source") or "", m["tasks"], m["solved"], repr(m["solved_fraction"]),
                repr(m["stderr"]), m["mean_evaluations_to_solve"], m["median_evaluations_to_solve"])
               for s in summaries for label, m in s["methods"].items()])
    table = table_markdown(summaries)
    write_atomic(os.path.join(out, "table.md"), lambda f: f.write(table))
    summary = {"format": "torchbc.experiment.evaluate-combined", "version": 1, "targets": summaries,
               "folders": [os.path.relpath(f, out) for f in folders]}
    write_json(os.path.join(out, SUMMARY), summary)
    return summary


def _main(argv: "list[str] | None") -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(args)
    apply_threads(args.threads)
    folders = [load_bc_folder(p) for p in cfg.bcs]
    plans = {t: plan_methods(cfg, t, folders) for t in cfg.targets}
    need = estimate(cfg.targets, cfg.search, cfg.batch_runs, cfg.tasks)
    executor = make_executor(cfg.ray, args.device, need)  # before any output: bad device, cluster or memory fail here
    try:
        return _evaluate(args, cfg, plans, executor)
    finally:
        executor.close()


def _evaluate(args: Any, cfg: EvalConfig, plans: dict[str, list[Method]], executor: Any) -> int:
    device = executor.local_device
    prepare_out(args.out, args.resume, CONFIG)
    ckpt = os.path.join(args.out, CHECKPOINT)
    if args.resume and os.path.isfile(ckpt):
        res = Results.load(ckpt, cfg)
        write_atomic(os.path.join(args.out, CONFIG), lambda f: f.write(dump_toml(cfg)))  # tasks may have changed
    elif args.resume and os.path.isfile(os.path.join(args.out, SUMMARY)):
        res = Results.from_outputs(cfg, args.out)
        seeds = TEST.seeds(cfg.first_test, cfg.tasks)
        if all((t, m.label, s) in res.rows for t, ms in plans.items() for m in ms for s in seeds) and \
                from_dict(EvalConfig, load_toml(os.path.join(args.out, CONFIG))).tasks == cfg.tasks:
            print(f"{args.out}: evaluation already finished (summary.json exists); nothing to do")
            return 0
        write_atomic(os.path.join(args.out, CONFIG), lambda f: f.write(dump_toml(cfg)))
    else:
        write_atomic(os.path.join(args.out, CONFIG), lambda f: f.write(dump_toml(cfg)))
        res = Results(cfg)
    if not args.quiet:
        for t, ms in plans.items():
            print(f"evaluate: {t}: {', '.join(m.label for m in ms)} on test tasks {TEST.name}[{cfg.first_test}:"
                  f"{cfg.first_test + cfg.tasks}]", file=sys.stderr)
    log(executor, args.quiet)
    run_all(cfg, plans, res, args.out, executor, args.quiet)
    summary = write_outputs(cfg, plans, res, args.out, device, executor.description)
    print(table_markdown([summary] if "methods" in summary else summary["targets"]), end="")
    return 0


def main(argv: "list[str] | None" = None) -> int:
    return run_main(lambda: _main(argv))


if __name__ == "__main__":
    sys.exit(main())
