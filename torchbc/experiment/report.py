"""What evaluate.py writes: per-task results, curves, paired tests, Figure 6, tables, TensorBoard (design §8).

Everything here is computed from the per-task results alone, so a resumed or
combined evaluation writes exactly what an uninterrupted one would.
"""

from __future__ import annotations

import json
import os
import shutil
from itertools import combinations
from typing import Any

import numpy as np

from torchbc.analysis.curves import eval_grid, mcnemar, solved_curve, summary_stats
from torchbc.analysis.tables import table_markdown
from torchbc.errors import UsageError
from torchbc.experiment.config import to_dict
from torchbc.experiment.runfolder import (
    SUMMARY,  # noqa: F401  (the run-folder protocol's names)
    peak_rss_mb,
    versions,
)
from torchbc.experiment.settings import EvalConfig
from torchbc.experiment.tasks import TEST
from torchbc.fileio import read_csv, write_atomic, write_csv, write_json

PER_TASK_HEADER = ("method", "task_seed", "solved", "evaluations")
CURVES_HEADER = ("target", "method", "evaluations", "solved_fraction", "stderr")


def target_results(cfg: EvalConfig, target: str, methods: list, res: Any) -> dict:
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
    from torchbc.experiment.tblog import add_figure, add_hparams
    from torchbc.maze.render import save_figure

    os.makedirs(folder, exist_ok=True)
    seeds = list(TEST.seeds(cfg.first_test, cfg.tasks))
    write_csv(
        os.path.join(folder, "per_task.csv"),
        PER_TASK_HEADER,
        [
            (label, s, int(d["solved"][i]), int(d["evaluations"][i]))
            for label, d in data.items()
            for i, s in enumerate(seeds)
        ],
    )
    curves = {label: (d["grid"], d["fraction"], d["stderr"]) for label, d in data.items()}
    write_csv(os.path.join(folder, "curves.csv"), CURVES_HEADER, curve_rows(target, curves))
    fig = figure6(curves, f"{target}: {cfg.tasks} test tasks")
    write_atomic(os.path.join(folder, f"figure6_{target}.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    methods = {
        label: {
            "method": d["method"].method,
            "bcs": d["method"].folder.path if d["method"].folder else None,
            "source": d["method"].folder.source if d["method"].folder else None,
            **summary_stats(d["solved"], d["evaluations"]),
        }
        for label, d in data.items()
    }
    paired = [{"a": a, "b": b, **mcnemar(data[a]["solved"], data[b]["solved"])} for a, b in combinations(data, 2)]
    tb = os.path.join(folder, "tb")
    shutil.rmtree(tb, ignore_errors=True)  # written whole from the results, so a resume never doubles a point
    writer = SummaryWriter(tb)
    for label, d in data.items():
        for e, p in zip(d["grid"], d["fraction"]):
            writer.add_scalar(f"{target}/{label}", 100.0 * float(p), int(e))
    writer.close()
    writer = SummaryWriter(os.path.join(tb, "summary"))  # the figure, the settings and each method's result
    try:
        add_figure(writer, f"figure6/{target}", fig)
        metrics = {f"solved/{label}": m["solved_fraction"] for label, m in methods.items()}
        add_hparams(writer, {"command": "evaluate", "target": target, **to_dict(cfg)}, metrics)
    finally:
        writer.close()
    return {
        "target": target,
        "tasks": cfg.tasks,
        "test_seeds": {"range": TEST.name, "first": seeds[0], "last": seeds[-1]},
        "methods": methods,
        "paired_tests": paired,
    }


def curve_rows(target: str, curves: dict) -> list[tuple]:
    """curves.csv rows from {label: (grid, fraction, stderr)}."""
    return [
        (target, label, int(e), repr(float(p)), repr(float(s)))
        for label, (g, fr, se) in curves.items()
        for e, p, s in zip(g, fr, se)
    ]


def write_outputs(
    cfg: EvalConfig,
    plans: dict[str, list],
    res: Any,
    out: str,
    device: Any,
    result_hash: str,
    ran_on: str = "this process",
    bc_files: "dict[str, str] | None" = None,
) -> dict:
    """Per-target outputs (in --out for one target, --out/<target>/ for several), then the combined ones."""
    single = len(cfg.targets) == 1
    common = {
        "format": "torchbc.evaluate",
        "version": 1,
        "settings": to_dict(cfg),
        "result_hash": result_hash,
        "bc_files": bc_files or {},
        "search_s": round(res.elapsed, 2),
        "device": str(device),
        "ran_on": ran_on,
        "peak_rss_mb": peak_rss_mb(),
        "versions": versions(),
    }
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
    return summary


def read_target(folder: str) -> tuple[dict, dict]:
    """(summary, curves {label: (grid, fraction, stderr)}) of one finished single-target evaluation."""
    path = os.path.join(folder, SUMMARY)
    try:
        with open(path, encoding="utf-8") as f:
            s = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(
            f"{folder!r} is not a finished evaluation (cannot read summary.json: {type(e).__name__})"
        ) from None
    if not isinstance(s, dict) or s.get("format") != "torchbc.evaluate" or "methods" not in s:
        raise UsageError(f"{folder!r}: summary.json is not a single-target evaluate.py summary")
    curves: dict[str, list] = {}
    for r in read_csv(os.path.join(folder, "curves.csv"), CURVES_HEADER, "curves"):
        curves.setdefault(r["method"], []).append(
            (int(r["evaluations"]), float(r["solved_fraction"]), float(r["stderr"]))
        )
    return s, {m: tuple(np.array(c).T) for m, c in curves.items()}


def _tb_figure(tb: str, tag: str, fig: Any) -> None:
    """A TensorBoard folder `tb` whose summary/ holds just one figure (rewritten whole each time)."""
    from torch.utils.tensorboard import SummaryWriter

    from torchbc.experiment.tblog import add_figure

    shutil.rmtree(os.path.join(tb, "summary"), ignore_errors=True)
    writer = SummaryWriter(os.path.join(tb, "summary"))
    try:
        add_figure(writer, tag, fig)
    finally:
        writer.close()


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
    _tb_figure(os.path.join(out, "tb"), "figure6/all_targets", fig)  # in tb/summary, as for one target
    write_csv(
        os.path.join(out, "curves.csv"), CURVES_HEADER, [row for s, c in loaded for row in curve_rows(s["target"], c)]
    )
    write_csv(
        os.path.join(out, "table.csv"),
        (
            "target",
            "method",
            "source",
            "tasks",
            "solved",
            "solved_fraction",
            "stderr",
            "mean_evaluations_to_solve",
            "median_evaluations_to_solve",
        ),
        [
            (
                s["target"],
                label,
                m.get("source") or "",
                m["tasks"],
                m["solved"],
                repr(m["solved_fraction"]),
                repr(m["stderr"]),
                m["mean_evaluations_to_solve"],
                m["median_evaluations_to_solve"],
            )
            for s in summaries
            for label, m in s["methods"].items()
        ],
    )
    table = table_markdown(summaries)
    write_atomic(os.path.join(out, "table.md"), lambda f: f.write(table))
    summary = {
        "format": "torchbc.evaluate-combined",
        "version": 1,
        "targets": summaries,
        "folders": [os.path.relpath(f, out) for f in folders],
        "bc_files": {f: h for s in summaries for f, h in (s.get("bc_files") or {}).items()},
    }
    write_json(os.path.join(out, SUMMARY), summary)
    return summary
