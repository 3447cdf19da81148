"""The evaluation pipeline behind `evaluate.py` (design §8): every method on the same test tasks.

`load_bc_folder` reads a train.py output; `plan_methods` turns the settings and
the BC folders into the methods of each target (labelled by source when a
target has several); `run_evaluation` runs every (target, method, task) not yet
done as shards, checkpointing after each (`Results`), and writes the outputs
(`torchbc.experiment.report`).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

import numpy as np

from torchbc.errors import UsageError
from torchbc.experiment.checkpoint import CHECKPOINT, Checkpoint
from torchbc.experiment.checkpoint import result_hash as _result_hash
from torchbc.experiment.config import from_dict, load_toml
from torchbc.experiment.methods import PAPER_SOURCES, get_method, method_names
from torchbc.experiment.report import PER_TASK_HEADER, SUMMARY, table_markdown, write_outputs
from torchbc.experiment.runfolder import CONFIG, finish, prepare_out, write_config
from torchbc.experiment.settings import EvalConfig
from torchbc.experiment.shards import log
from torchbc.experiment.tasks import TEST
from torchbc.fileio import read_csv
from torchbc.learners import LEARNERS
from torchbc.learners.registry import default_learners
from torchbc.maze import DOMAINS, get_domain
from torchbc.sensors import GOAL_FRAMES, n_spirit_features
from torchbc.setting import not_results

NOT_RESULTS = not_results(EvalConfig)
"""Settings a resume may change (declared in EvalConfig's fields, `results=False`): scheduling (batch_runs,
ray) and the task count (test task i is always first_test + i and each (method, task) result stands on its
own, so a finished evaluation can be extended to more tasks without redoing any)."""


# ----------------------------------------------------------------------------- learned BCs


@dataclass
class BCFolder:
    """The learned BCs of one `train.py` output folder."""

    path: str
    source: str
    n_states: int
    learners: dict[str, Any]  # learner name -> fitted learner
    goal_frame: str = "egocentric"  # the goal sensors the BCs were learned with
    dnn: "dict[str, Any] | None" = None  # the [dnn] settings of its source runs, as its summary.json records them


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
    if not isinstance(summary, dict) or summary.get("format") != "torchbc.train":
        raise UsageError(f"--bcs {path!r}: summary.json is not from torchbc's train.py")
    source = summary.get("source")
    if source not in DOMAINS:
        raise UsageError(f"--bcs {path!r}: summary.json names an unknown source domain {source!r}")
    n_states = get_domain(source).n_states
    learners = {}
    for name in LEARNERS:
        f = os.path.join(path, "bcs", f"{name}.safetensors")
        if name in summary.get("learners", {}) and not os.path.isfile(f):
            raise UsageError(f"--bcs {path!r}: {f!r} is listed in summary.json but missing")
        if os.path.isfile(f):
            est = load_learner(f, what="--bcs file")
            if est.n_features_in_ != n_spirit_features(n_states):
                raise UsageError(
                    f"--bcs file {f!r} has {est.n_features_in_} features; "
                    f"source {source!r} has {n_spirit_features(n_states)}"
                )
            learners[name] = est
    if not learners:
        raise UsageError(f"--bcs {path!r} holds no learned BC (bcs/*.safetensors)")
    settings = summary.get("settings")
    frame = settings.get("goal_frame", "egocentric") if isinstance(settings, dict) else "egocentric"
    if frame not in GOAL_FRAMES:
        raise UsageError(f"--bcs {path!r}: summary.json names an unknown goal_frame {frame!r}")
    dnn = settings.get("dnn") if isinstance(settings, dict) and isinstance(settings.get("dnn"), dict) else None
    return BCFolder(path=path, source=source, n_states=n_states, learners=learners, goal_frame=frame, dnn=dnn)


def dnn_notes(cfg: EvalConfig, folders: list[BCFolder]) -> list[str]:
    """A line per BC folder whose source runs used other [dnn] settings than this evaluation's searches.

    Not an error: a learned BC weights sensor states, which mean the same under any DNN, so it still
    applies; but its methods then search with a DNN its data did not come from, and a table that
    puts them beside the baselines compares more than the BCs. The line says which settings differ.
    """
    ours = asdict(cfg.dnn)
    notes = []
    for f in folders:
        diff = [k for k, v in (f.dnn or {}).items() if k in ours and ours[k] != v]
        if diff:
            theirs = ", ".join(f"{k}={f.dnn[k]}" for k in diff)
            mine = ", ".join(f"{k}={ours[k]}" for k in diff)
            notes.append(
                f"note: --bcs {f.path} was trained with {theirs}; this evaluation searches with {mine} "
                "(give the same DNN flags as its training to compare the BCs alone)"
            )
    return notes


@dataclass(frozen=True)
class Method:
    """One line of Figure 6: a search method and, for novelty search, its BC."""

    label: str
    method: str  # a name from torchbc.experiment.methods
    folder: "BCFolder | None" = None

    def search(self) -> tuple[str, Any]:
        """(scorer, BC) for run_search."""
        m = get_method(self.method)
        if m.learner is not None:
            return m.scorer, self.folder.learners[m.learner].to_bc()
        return m.scorer, m.bc


def plan_methods(cfg: EvalConfig, target: str, folders: list[BCFolder]) -> list[Method]:
    """The methods run on `target`: the requested ones (or all the BCs allow), labelled by source when several."""
    n_states = get_domain(target).n_states
    for f in folders:  # a learned BC weights sensor states: it only means something in the frame it was learned in
        if f.goal_frame != cfg.goal_frame:
            raise UsageError(
                f"--bcs {f.path!r} was learned with goal_frame {f.goal_frame!r}, but this evaluation uses "
                f"{cfg.goal_frame!r}; allowed: BC folders trained with --goal-frame {cfg.goal_frame}"
            )
    usable = [f for f in folders if f.n_states == n_states]
    if cfg.pairing == "paper" and target in PAPER_SOURCES:
        usable = [f for f in usable if f.source in PAPER_SOURCES[target]]
    wanted = cfg.methods or method_names()
    out: list[Method] = []
    for m in wanted:
        learner = get_method(m).learner
        if learner is None:
            out.append(Method(m, m))
            continue
        have = [f for f in usable if learner in f.learners]
        if not have and cfg.methods:
            if not folders:
                src = PAPER_SOURCES.get(target, ("complex",))[0]
                raise UsageError(
                    f"method {m!r} needs learned BCs: give --bcs DIR (an output folder of train.py), "
                    f"or train them first: torchbc train --source {src}"
                )
            why = ", ".join(
                f"{f.path!r} (source {f.source}, {n_spirit_features(f.n_states)} features)" for f in folders
            )
            raise UsageError(
                f"method {m!r} on target {target!r} ({n_spirit_features(n_states)} SPIRIT features) "
                f"has no usable learned BC among {why}"
            )
        sources = [f.source for f in have]
        for f in have:
            tag = f.source if sources.count(f.source) == 1 else os.path.basename(os.path.normpath(f.path))
            out.append(Method(m if len(have) == 1 else f"{m}@{tag}", m, f))
    return out


def default_out(targets: "tuple[str, ...] | list[str]") -> str:
    """Where evaluate.py writes without --out: runs/evaluate_<target>, or runs/evaluate for several targets."""
    return os.path.join("runs", f"evaluate_{targets[0]}" if len(targets) == 1 else "evaluate")


def find_trained_bcs(cfg: EvalConfig) -> tuple[list[BCFolder], str]:
    """The learned BCs evaluate.py uses when given no --bcs, and the one line that says so.

    It looks for the default train.py folders (`runs/train_<source>`) of the paper's
    sources of each target (`PAPER_SOURCES`) and takes those that hold a finished
    training (summary.json) in this evaluation's goal frame. The line names the
    folders used, or the `train.py` commands that would add the learned methods.
    """
    from torchbc.experiment.methods import methods
    from torchbc.experiment.train import default_out as train_out

    serves: dict[str, list[str]] = {}  # source -> the targets it serves
    for t in cfg.targets:
        for src in PAPER_SOURCES.get(t, ()):
            serves.setdefault(src, []).append(t)
    if not serves:
        return [], ""
    found: list[BCFolder] = []
    used: list[str] = []
    commands: list[tuple[str, str, str]] = []  # (source, the train.py command that would add it, why)
    notes: list[str] = []
    for src, targets in serves.items():
        path = train_out(src)
        why = f"the paper's source for {', '.join(targets)}"
        if not os.path.isfile(os.path.join(path, "summary.json")):
            resume = " --resume" if os.path.isfile(os.path.join(path, CONFIG)) else ""  # started, not finished
            commands.append((src, f"torchbc train --source {src}{resume}", why))
            continue
        try:
            folder = load_bc_folder(path)
        except UsageError as e:
            notes.append(f"{path} not used: {str(e).removeprefix(f'--bcs {path!r}').lstrip(': ')}")
            continue
        if folder.source != src:
            notes.append(f"{path} not used: it holds a training on {folder.source}")
            continue
        if folder.goal_frame != cfg.goal_frame:
            notes.append(f"{path} not used: learned with --goal-frame {folder.goal_frame}")
            continue
        found.append(folder)
        used.append(f"{path} ({why})")
    fitted = {LEARNERS[n].method for n in default_learners()}  # what a default training adds
    learned = [
        m for m, e in methods().items() if e.learner is not None and (m in cfg.methods if cfg.methods else m in fitted)
    ]
    if found:
        parts = [f"using learned BCs from {' and '.join(used)}"]
        parts += [f"{cmd} would add those from {src}" for src, cmd, _ in commands] + notes + ["give --bcs to choose"]
    else:
        parts = ["no learned BCs found, so only the baselines run"]
        if commands:
            cmds = " and ".join(f"{cmd} ({why})" for _, cmd, why in commands)
            parts.append(f"{cmds} would add {', '.join(learned)}")
        parts += notes + ["or give --bcs DIR"]
    return found, "; ".join(parts)


result_hash = partial(_result_hash, not_results=NOT_RESULTS)
"""result_hash(cfg): the hash of the settings that determine the results (what a checkpoint must match)."""


def bc_files(cfg: EvalConfig) -> dict[str, str]:
    """sha256 of every learned-BC file the evaluation reads, by path: what its results depend on
    beyond its settings (a training extended with --resume --runs writes new BCs into the same folder)."""
    import hashlib

    out = {}
    for folder in cfg.bcs:
        for name in sorted(LEARNERS):
            f = os.path.join(folder, "bcs", f"{name}.safetensors")
            if os.path.isfile(f):
                with open(f, "rb") as fh:
                    out[f] = hashlib.sha256(fh.read()).hexdigest()
    return out


def check_bc_files(saved: "dict | None", cfg: EvalConfig, out: str) -> None:
    """UsageError if a BC file an evaluation used has changed since (None: an older summary without the record)."""
    if not saved:
        return
    now = bc_files(cfg)
    changed = sorted(f for f in set(saved) | set(now) if saved.get(f) != now.get(f))
    if changed:
        raise UsageError(
            f"--resume: {out!r} was evaluated with other learned BCs: {changed[0]!r} has changed since "
            "(was its training extended?); evaluate into a new --out folder"
        )


def checkpoint(cfg: EvalConfig, out: str) -> Checkpoint:
    """The checkpoint of the evaluate in folder `out` (its hash covers the settings and the BC files' contents)."""
    import hashlib

    h = hashlib.sha256(json.dumps([result_hash(cfg), bc_files(cfg)], sort_keys=True).encode()).hexdigest()
    return Checkpoint(os.path.join(out, CHECKPOINT), "evaluate", h)


# ----------------------------------------------------------------------------- running


class Results:
    """Per-task outcomes so far, keyed by (target, label, task seed); saved atomically after each batch."""

    def __init__(self, cfg: EvalConfig) -> None:
        self.cfg = cfg
        self.rows: dict[tuple[str, str, int], tuple[bool, int]] = {}
        self.elapsed = 0.0
        self.bc_files: "dict | None" = None  # from a finished summary: the BC files its results used

    def save(self, ckpt: Checkpoint) -> None:
        keys = list(self.rows)
        ckpt.save(
            {"elapsed_s": self.elapsed},
            {
                "target": np.array([k[0] for k in keys], dtype=str),
                "method": np.array([k[1] for k in keys], dtype=str),
                "task_seed": np.array([k[2] for k in keys], dtype=np.int64),
                "solved": np.array([self.rows[k][0] for k in keys], dtype=bool),
                "evaluations": np.array([self.rows[k][1] for k in keys], dtype=np.int64),
            },
        )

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
            res.bc_files = s.get("bc_files")
        except (OSError, ValueError, TypeError, AttributeError):
            pass
        return res

    @classmethod
    def load(cls, ckpt: Checkpoint, cfg: EvalConfig) -> "Results":
        header, z = ckpt.load({"target": "U", "method": "U", "task_seed": "i", "solved": "b", "evaluations": "i"})
        res = cls(cfg)
        try:
            res.elapsed = float(header["elapsed_s"])
            cols = [z[k].tolist() for k in ("target", "method", "task_seed", "solved", "evaluations")]
            if len({len(c) for c in cols}) != 1:
                raise ValueError("columns of different lengths")
            for t, m, s, solved, ev in zip(*cols):
                res.rows[(str(t), str(m), int(s))] = (bool(solved), int(ev))
        except (KeyError, ValueError, TypeError) as e:
            raise ckpt.damaged(type(e).__name__) from None
        return res


def run_all(
    cfg: EvalConfig, plans: dict[str, list[Method]], res: Results, out: str, executor: Any, quiet: bool
) -> None:
    """Every (target, method, task) not yet in `res`, a shard per block of tasks, checkpointing after each.

    A target's tasks still to do are cut into blocks of at most `batch_runs`, as
    many as the executor runs at once or a multiple of it (`shards.blocks`): a
    shard holds every method on the block, searched `batch_runs` runs at once, a
    finished run's slot going to the next (method, task) so the batch stays full.
    Only one block's mazes are held in memory per worker (forest mazes are large),
    and an interrupted evaluation already has paired results for its first blocks.
    Shards may finish in any order (worker processes, Ray); results are keyed by
    (target, method, task), so the order never shows in the files.
    """
    from torchbc.experiment.progress import SearchProgress
    from torchbc.experiment.shards import Shard, blocks, tasks_per_shard

    seeds = list(TEST.seeds(cfg.first_test, cfg.tasks))
    bcs: dict[tuple[str, str], tuple[str, Any]] = {}
    shards: list[Shard] = []
    for target, methods in plans.items():
        for m in methods:
            if (target, m.label) not in bcs:
                bcs[(target, m.label)] = m.search()
        left = [s for s in seeds if any((target, m.label, s) not in res.rows for m in methods)]
        for r in blocks(len(left), tasks_per_shard(cfg.domain(target), cfg.batch_runs), executor.parallel):
            block = left[r.start : r.stop]
            jobs = tuple((m.label, s) for m in methods for s in block if (target, m.label, s) not in res.rows)
            if jobs:
                specs = tuple((m.label, *bcs[(target, m.label)]) for m in methods)
                shards.append(
                    Shard(
                        len(shards),
                        cfg.domain(target),
                        jobs,
                        specs,
                        cfg.search,
                        cfg.seed,
                        cfg.dnn,
                        slots=cfg.batch_runs,
                        tag=target,
                    )
                )
    before = [res.rows.get((t, m.label, s)) for t, ms in plans.items() for m in ms for s in seeds]
    targets = list(plans)
    bar = SearchProgress(
        sum(s.n_runs for s in shards),
        cfg.search.max_evals,
        f"evaluate {targets[0]}" if len(targets) == 1 else f"evaluate {len(targets)} targets",
        quiet,
        runs_before=sum(r is not None for r in before),
        solved_before=sum(r is not None and r[0] for r in before),
    )
    t_last = time.perf_counter()
    try:
        for shard, runs in executor.map(shards, progress=bar.callback):
            bar.shard_done(shard, runs)
            target = shard.tag
            for label, r in runs:
                res.rows[(target, label, r.task_seed)] = (r.solved, r.evaluations)
            now = time.perf_counter()
            res.elapsed += now - t_last
            t_last = now
            res.save(checkpoint(cfg, out))
    finally:
        bar.close()
    if not quiet:
        print(bar.summary(), file=sys.stderr)


def run_evaluation(
    cfg: EvalConfig,
    plans: dict[str, list[Method]],
    out: str,
    executor: Any,
    resume: bool = False,
    quiet: bool = False,
    notice: str = "",
    overwrite: bool = False,
) -> int:
    """The whole of evaluate.py once its settings and methods are resolved (or continue it with `resume`).

    notice: a line printed first (on stderr, even with quiet), once the output folder is taken:
    which learned BCs were found for an evaluation given no --bcs (`find_trained_bcs`).
    """
    device = executor.local_device
    prepare_out(out, resume, CONFIG, overwrite)
    if notice:
        print(notice, file=sys.stderr)
    ckpt = checkpoint(cfg, out)
    if resume and ckpt.exists():
        res = Results.load(ckpt, cfg)
        write_config(out, cfg)  # tasks may have changed
    elif resume and os.path.isfile(os.path.join(out, SUMMARY)):
        res = Results.from_outputs(cfg, out)
        check_bc_files(res.bc_files, cfg, out)
        seeds = TEST.seeds(cfg.first_test, cfg.tasks)
        if (
            all((t, m.label, s) in res.rows for t, ms in plans.items() for m in ms for s in seeds)
            and from_dict(EvalConfig, load_toml(os.path.join(out, CONFIG))).tasks == cfg.tasks
        ):
            print(f"{out}: evaluation already finished (summary.json exists); nothing to do")
            finish(out)
            return 0
        write_config(out, cfg)
    else:
        write_config(out, cfg)
        res = Results(cfg)
    if not quiet:
        for t, ms in plans.items():
            print(
                f"evaluate: {t}: {', '.join(m.label for m in ms)} on test tasks {TEST.name}[{cfg.first_test}:"
                f"{cfg.first_test + cfg.tasks}]",
                file=sys.stderr,
            )
    log(executor, quiet)
    run_all(cfg, plans, res, out, executor, quiet)
    summary = write_outputs(cfg, plans, res, out, device, result_hash(cfg), executor.description, bc_files(cfg))
    ckpt.remove()
    print(table_markdown([summary] if "methods" in summary else summary["targets"]), end="")
    finish(out)
    return 0
