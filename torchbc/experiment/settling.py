"""The settling experiment (issue 30, docs/replication.md "Settling the reading"): which reading of the
paper's DNN and goal sensors do its claims hold under?

Four cells, each a complete setting of the DNN and the goal frame, spelled out in full so that a
cell means the same whatever torchbc's defaults are (`CELLS`):

- `w1_bias_egocentric`: torchbc 0.3's defaults (initial weights U[−1, 1], a bias on every new
  hidden neuron, egocentric goal slices);
- `w1_egocentric`: the same without hidden biases (the sensitivity study's cell of that name);
- `w5_egocentric`: torchbc 0.2's DNN (U[−5, 5], no hidden biases);
- `w1_compass`: `w1_egocentric` with compass goal slices (the sensitivity study's cell).

So `w1_egocentric` is the hub of three paired comparisons: hidden biases, the initial weight
range and the goal frame, one factor each. Every cell learns its own BCs in its own setting
(`SOURCES`: Complex with I2S and the artefact control's `seen_goals`, Simple Forest with I2S)
and evaluates its methods on the same test tasks as every other cell (`TARGETS`: test task i
is always test seed 1,000,000 + i, and every method starts each task from the same population,
design §8.2), so every comparison pairs task by task. Under `w1_compass`, `complex_open` also
runs the artefact control, SPIRIT with zero weight on the goal slices the Complex source never
showed (`torchbc.learners.goal_mask`, `CONTROL`).

The folders: `OUT/<cell>/train_<source>` (train.py) and `OUT/<cell>/<target>` (evaluate.py); a
step that is finished is skipped, one that was started is resumed, and a larger `--runs` or
`--tasks` extends the step (run i and test task i never change), so the experiment runs in
chunks, one process per cell (or per target) with `--threads 1`. A training is never extended
once an evaluation of its cell has started, since that would change the BCs it used.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
from dataclasses import dataclass
from typing import Any

from torchbc.errors import UsageError, check_int_range
from torchbc.experiment.runfolder import SUMMARY  # noqa: F401  (the run-folder protocol's names)


@dataclass(frozen=True)
class Cell:
    """One setting of the DNN (design §4.5) and the goal frame (§2.3)."""

    name: str
    init_weight: float
    hidden_bias: bool
    goal_frame: str
    what: str
    mutation_order: str = "weights_first"

    def flags(self) -> list[str]:
        """The train.py / evaluate.py flags that give this cell's setting, every one spelled out."""
        return [
            "--init-weight",
            f"{self.init_weight:g}",
            "--mutation-order",
            self.mutation_order,
            "--hidden-bias" if self.hidden_bias else "--no-hidden-bias",
            "--goal-frame",
            self.goal_frame,
        ]


CELLS = {
    c.name: c
    for c in (
        Cell("w1_bias_egocentric", 1.0, True, "egocentric", "torchbc 0.3's defaults"),
        Cell("w1_egocentric", 1.0, False, "egocentric", "0.3's defaults without hidden biases"),
        Cell("w5_egocentric", 5.0, False, "egocentric", "torchbc 0.2's DNN"),
        Cell("w1_compass", 1.0, False, "compass", "w1_egocentric with compass goal slices"),
    )
}
HUB = "w1_egocentric"
COMPARISONS = (  # (a, b, what): paired a against b, one factor changed
    ("w1_bias_egocentric", HUB, "hidden biases (on vs off)"),
    ("w5_egocentric", HUB, "initial weights U[−5, 5] vs U[−1, 1]"),
    ("w1_compass", HUB, "compass vs egocentric goal slices"),
    ("w1_bias_egocentric", "w5_egocentric", "0.3's DNN vs 0.2's"),
)

SOURCES = {"complex": ("i2s", "seen_goals"), "simple_forest": ("i2s",)}
"""Each cell's sources and the learners fitted on each (seen_goals: the artefact control)."""
CLOSED_METHODS = ("fitness", "ns_spirit", "ns_spirit_i2s")
FOREST_METHODS = ("fitness", "ns_xy", "ns_action_history", "ns_spirit", "ns_spirit_i2s")
TARGETS = {
    "complex": ("complex", CLOSED_METHODS),
    "complex_open": ("complex", CLOSED_METHODS),
    "simple_open_forest": ("simple_forest", FOREST_METHODS),
    "complex_open_forest": ("simple_forest", FOREST_METHODS),
}
"""target -> (the source of its learned BCs, its methods)."""
FOREST_TARGETS = ("simple_open_forest", "complex_open_forest")
CONTROL = {("w1_compass", "complex_open"): "ns_spirit_seen_goals"}
"""The artefact control: which (cell, target) also runs it, as which method."""

DEFAULT_RUNS = {"complex": 2000, "simple_forest": 2000}
DEFAULT_TASKS = {"closed": 1500, "forest": 500}


def parse_cells(names: "list[str] | None") -> list[Cell]:
    """The cells named (default all), each checked."""
    out = []
    for n in names or list(CELLS):
        if n not in CELLS:
            raise UsageError(f"unknown cell {n!r}; allowed: {', '.join(CELLS)}")
        out.append(CELLS[n])
    return out


def parse_subset(what: str, names: "list[str] | None", allowed: "tuple[str, ...]") -> list[str]:
    for n in names or []:
        if n not in allowed:
            raise UsageError(f"unknown {what} {n!r}; allowed: {', '.join(allowed)}")
    return list(names or allowed)


def _finished(folder: str, key: str) -> "int | None":
    """`key` ("runs", "tasks") of a finished train/evaluate folder's summary.json, or None if unfinished."""
    try:
        with open(os.path.join(folder, SUMMARY), encoding="utf-8") as f:
            return int(json.load(f)[key])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):
        raise UsageError(f"{folder!r}: summary.json is unreadable; remove the folder to redo that step") from None


def _settings(cls: type, folder: str, overrides: dict, not_results: tuple, config: "str | None", fresh: dict) -> Any:
    """A step's settings: its saved ones with `overrides` (the folder holds a started step, which this
    resumes), else `fresh` over `config`'s, with `overrides`."""
    from types import SimpleNamespace

    from torchbc.experiment.config import load_config
    from torchbc.experiment.runfolder import CONFIG, resolve_settings

    if os.path.isfile(os.path.join(folder, CONFIG)):
        args = SimpleNamespace(out=folder, resume=True, config=None)
        return resolve_settings(cls, args, overrides, not_results, CONFIG), True
    return load_config(cls, config, {**fresh, **overrides}), False


def _run(folder: str, args: Any, ray: Any, device: str, need: Any, body: Any) -> None:
    """body(executor) for one step, on the executor its settings (`ray`, `device`, the memory estimate
    `need`) name, closed afterwards; an error names the step."""
    import torch

    from torchbc.experiment.executors import make_executor

    if args.threads:
        check_int_range("--threads", args.threads, 1, 4096)
        torch.set_num_threads(args.threads)
    try:
        executor = make_executor(ray, device, need)
        try:
            body(executor)
        finally:
            executor.close()
    except UsageError as e:
        raise UsageError(f"step {folder!r}: {e}") from None


def train_folder(out: str, cell: Cell, source: str) -> str:
    return os.path.join(out, cell.name, f"train_{source}")


def eval_folder(out: str, cell: Cell, target: str) -> str:
    return os.path.join(out, cell.name, target)


def _train_config(cell: Cell, source: str, runs: int, config: "str | None") -> Any:
    """The TrainConfig a fresh training of `cell` on `source` runs with."""
    from torchbc.experiment.config import load_config
    from torchbc.experiment.settings import TrainConfig

    overrides = {"source": source, "runs": runs, "learners.names": list(SOURCES[source]), **_cell_overrides(cell)}
    return load_config(TrainConfig, config, overrides)


def _cell_overrides(cell: Cell) -> dict:
    """The settings keys of a cell's setting, every one spelled out (what `Cell.flags` says as flags)."""
    return {
        "goal_frame": cell.goal_frame,
        "dnn.init_weight": cell.init_weight,
        "dnn.mutation_order": cell.mutation_order,
        "dnn.hidden_bias": cell.hidden_bias,
    }


def reuse_training(src: str, dst: str, cell: Cell, source: str, runs: int, config: "str | None") -> None:
    """Start `dst` from the finished training `src` made with this cell's settings (its learners aside).

    Learners never change a source run (they are fitted on all of I and S when a training ends),
    so the copy gets this experiment's learners and `train.py --resume --runs N` extends it.
    Anything else that differs is a UsageError naming it.
    """
    from torchbc.experiment import train
    from torchbc.experiment.checkpoint import result_settings
    from torchbc.experiment.config import dump_toml, from_dict
    from torchbc.experiment.runfolder import saved_settings
    from torchbc.experiment.settings import TrainConfig
    from torchbc.fileio import write_atomic

    have = _finished(src, "runs")
    if have is None:
        raise UsageError(f"--reuse: {src!r} is not a finished training (no summary.json)")
    if have >= runs:
        raise UsageError(f"--reuse: {src!r} has {have} runs, not fewer than the {runs} asked for: nothing to extend")
    old = from_dict(TrainConfig, saved_settings(os.path.join(src, train.CONFIG)))
    want = _train_config(cell, source, runs, config)
    skip = (*train.NOT_RESULTS, "learners")
    a, b = result_settings(old, skip), result_settings(want, skip)
    diff = [f"{k} (there {a.get(k)!r}, here {b.get(k)!r})" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    if diff:
        raise UsageError(f"--reuse: {src!r} was made with other settings than cell {cell.name}: {'; '.join(diff[:3])}")
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".lock", "tb", "bcs"))  # the resume refits the BCs
    new = dataclasses.replace(old, learners=want.learners)
    write_atomic(os.path.join(dst, train.CONFIG), lambda f: f.write(dump_toml(new)))
    print(f"{dst}: started from {src} ({have} runs)", file=sys.stderr)


def train_cells(args: Any) -> None:
    """Train (or extend) each cell's sources to their run counts."""
    cells = parse_cells(args.cells)
    sources = parse_subset("source", args.sources, tuple(SOURCES))
    runs = {"complex": args.runs, "simple_forest": args.forest_runs}
    for cell in cells:
        for src in sources:
            folder = train_folder(args.out, cell, src)
            done = _finished(folder, "runs")
            if done is not None and done >= runs[src]:
                if done > runs[src]:
                    print(f"{folder}: kept at {done} runs (more than --runs {runs[src]})", file=sys.stderr)
                continue
            started = [t for t, (s, _) in TARGETS.items() if s == src and os.path.isdir(eval_folder(args.out, cell, t))]
            if done is not None and started:
                raise UsageError(
                    f"cell {cell.name}: {folder!r} has {done} runs and its BCs are already used by "
                    f"{', '.join(started)}; extending it would change them (keep --runs {done}, or remove "
                    f"those evaluation folders)"
                )
            reuse = os.path.join(args.reuse, cell.name, f"train_{src}") if args.reuse else None
            if not os.path.exists(folder) and reuse and os.path.isfile(os.path.join(reuse, SUMMARY)):
                reuse_training(reuse, folder, cell, src, runs[src], args.config)
            _train_step(folder, cell, src, runs[src], args)


def _train_step(folder: str, cell: Cell, src: str, runs: int, args: Any) -> None:
    """Train (or resume, or extend) one source of one cell in `folder` (experiment.train's pipeline)."""
    from torchbc.experiment import train
    from torchbc.experiment.resources import estimate
    from torchbc.experiment.settings import TrainConfig

    overrides = {"runs": runs, "ray.address": args.ray}
    fresh = _cell_overrides(cell) | {"source": src, "learners.names": list(SOURCES[src])}
    cfg, resume = _settings(TrainConfig, folder, overrides, train.NOT_RESULTS, args.config, fresh)
    need = estimate([cfg.source], cfg.search, cfg.batch_runs * train.SHARD_BATCHES, cfg.runs)
    device = "cpu" if resume else args.device
    _run(folder, args, cfg.ray, device, need, lambda ex: train.run_training(cfg, folder, ex, resume, args.quiet))


def evaluate_cells(args: Any) -> None:
    """Evaluate (or extend) each cell's targets on the first --tasks / --forest-tasks test tasks."""
    cells = parse_cells(args.cells)
    targets = parse_subset("target", args.targets, tuple(TARGETS))
    need = {"complex": args.runs, "simple_forest": args.forest_runs}
    for cell in cells:
        for t in targets:
            src, methods = TARGETS[t]
            bcs = train_folder(args.out, cell, src)
            done = _finished(bcs, "runs")
            if done is None or done < need[src]:
                raise UsageError(
                    f"cell {cell.name}: {t} needs the BCs of {bcs!r} trained to {need[src]} runs, which "
                    f"{'is not finished' if done is None else f'has {done}'}; run: torchbc sensitivity "
                    f"settle train --cells {cell.name} --sources {src} --runs {need[src]} --out {args.out}"
                )
            tasks = args.forest_tasks if t in FOREST_TARGETS else args.tasks
            folder = eval_folder(args.out, cell, t)
            have = _finished(folder, "tasks")
            if have is not None and have >= tasks:
                continue
            _evaluate_step(folder, cell, t, bcs, tasks, args)


def _evaluate_step(folder: str, cell: Cell, target: str, bcs: str, tasks: int, args: Any) -> None:
    """Evaluate (or resume, or extend) one target of one cell in `folder` (experiment.evaluate's pipeline)."""
    from torchbc.experiment import evaluate
    from torchbc.experiment.resources import estimate
    from torchbc.experiment.settings import EvalConfig

    methods = [*TARGETS[target][1], *([CONTROL[(cell.name, target)]] if (cell.name, target) in CONTROL else [])]
    overrides = {"tasks": tasks, "ray.address": args.ray}
    fresh = _cell_overrides(cell) | {"targets": [target], "bcs": [bcs], "methods": methods}
    fresh["search.max_evals"] = args.max_evals or None
    cfg, resume = _settings(EvalConfig, folder, overrides, evaluate.NOT_RESULTS, args.config, fresh)
    plans = {t: evaluate.plan_methods(cfg, t, [evaluate.load_bc_folder(p) for p in cfg.bcs]) for t in cfg.targets}
    need = estimate(cfg.targets, cfg.search, cfg.batch_runs, cfg.tasks)
    device = "cpu" if resume else args.device
    _run(
        folder,
        args,
        cfg.ray,
        device,
        need,
        lambda ex: evaluate.run_evaluation(cfg, plans, folder, ex, resume, args.quiet),
    )


def check_sizes(args: Any) -> None:
    """One clear error for a run count or task count that is not a positive integer."""
    for flag in ("runs", "forest_runs", "tasks", "forest_tasks", "max_evals"):
        v = getattr(args, flag, None)
        if v is not None:
            check_int_range("--" + flag.replace("_", "-"), v, 1, None)
    if getattr(args, "reuse", None) and not os.path.isdir(args.reuse):
        raise UsageError(f"--reuse {args.reuse!r} is not a folder; allowed: a settling or sensitivity study folder")
    if getattr(args, "config", None) and not os.path.isfile(args.config):
        raise UsageError(f"--config {args.config!r} does not exist; allowed: a TOML settings file")
