"""The pipeline behind `torchbc diagnose` (design §12): short searches that say whether a BC is any good.

Every method evaluate.py would run on a target (the same BC folders, the same
pairing, the same labels) runs on held-out test tasks with a short budget, and a
`Collector` watches each generation (`torchbc.core.run.run_jobs`'s observer): the
cells the evaluated individuals end in, the novelty archive (cell by cell, as
`Archive.add` records its additions), the BC's and the ground truth's neighbours,
and novelty against fitness. The runs themselves are exactly evaluate.py's runs
on those tasks (same seeds, streams and settings; only the budget is shorter), so
a diagnostic never changes what it measures.

Each target's outputs are written when it finishes (a resumed diagnosis skips
finished targets). With reference evaluations (`--reference`), the summary ranks
each diagnostic against the Figure 6 ranking of the BCs (Spearman over methods).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from torchbc.analysis.collector import METRICS, Collector
from torchbc.analysis.diagnostics import mean_rho_test, mean_se, metric_pairs, rank_correlations
from torchbc.analysis.figures_diagnose import (
    correlation_figure,
    correlation_markdown,
    coverage_figure,
    coverage_maps,
    diagnostics_figure,
    per_generation_figure,
)
from torchbc.core.run import Job, run_jobs
from torchbc.core.search import SearchConfig
from torchbc.errors import UsageError
from torchbc.experiment.evaluate import Method, check_bc_files
from torchbc.experiment.runfolder import CONFIG, SUMMARY, finish  # noqa: F401  (the run-folder protocol)
from torchbc.experiment.settings import EvalConfig
from torchbc.experiment.stream_drift import (  # noqa: F401  (diagnose --stream: the drift of a stream's BC)
    DRIFT_HEADER,
    check_stream_folder,
    stream_drift,
    write_drift,
)
from torchbc.experiment.tasks import TEST
from torchbc.fileio import read_csv, write_atomic, write_csv, write_json
from torchbc.setting import not_results, setting

EVERY = 1000  # coverage is reported every this many evaluations ("per 1,000 evaluations")
MAP_TASK = 0  # the task whose visited cells the coverage maps show

PER_TASK_HEADER = ("method", "task_index", "task_seed", "evaluations") + tuple(m for m, _, _ in METRICS)
PER_GEN_HEADER = ("method", "generation", "runs", "neighbours", "neighbours_chance", "novelty_progress")
COVERAGE_HEADER = ("method", "evaluations", "runs", "cells", "cells_stderr", "poses", "poses_stderr")


@dataclass(frozen=True)
class DiagnoseConfig(EvalConfig):
    """`torchbc diagnose`: EvalConfig's settings with short-run defaults.

    The test tasks start half-way into the test seed range (first_test 500,000),
    so a diagnosis never shares tasks with an evaluation's first 500,000; the
    budget is 2,000 evaluations (20 generations); BCs pair with targets as in
    the paper.
    """

    tasks: int = setting(32, help="test tasks to diagnose on")  # affects results: a diagnosis never extends
    first_test: int = setting(
        500_000, help="offset of the first task in the test seed range (500,000: clear of evaluations' tasks)"
    )
    pairing: str = setting("paper", help="which BC folders serve a target (as evaluate.py)")
    search: SearchConfig = setting(
        default_factory=lambda: SearchConfig(max_evals=2000), help="the search's settings ([search])"
    )


NOT_RESULTS = not_results(DiagnoseConfig)
"""Settings a resume may change (their fields say `results=False`): batch_runs and ray."""


# ----------------------------------------------------------------------------- one target


def diagnose_target(
    cfg: DiagnoseConfig, target: str, methods: list[Method], device: Any, progress: Any = None
) -> tuple[dict, Collector, dict]:
    """Run every method on the target's diagnostic tasks; returns (results {key: RunResult}, collector, labels)."""
    seeds = list(TEST.seeds(cfg.first_test, cfg.tasks))
    specs = {m.label: m.search() for m in methods}
    jobs = [Job(key=(m.label, i), group=m.label, task_seed=s) for i, s in enumerate(seeds) for m in methods]
    col = Collector(cfg.search.k, map_tasks={MAP_TASK})
    res = run_jobs(
        cfg.domain(target),
        jobs,
        specs,
        cfg.batch_runs,
        cfg.search,
        cfg.dnn,
        cfg.seed,
        device,
        progress=progress,
        observe=col,
    )
    return res, col, {m.label: m.method for m in methods}


def target_tables(cfg: DiagnoseConfig, target: str, res: dict, col: Collector, labels: dict) -> dict:
    """per_task rows, per-generation rows, coverage curves and per-method summaries of one target."""
    seeds = list(TEST.seeds(cfg.first_test, cfg.tasks))
    points = list(range(EVERY, cfg.search.max_evals + 1, EVERY)) or [cfg.search.max_evals]
    if points[-1] != cfg.search.max_evals:
        points.append(cfg.search.max_evals)
    per_task, coverage, methods = [], [], {}
    for label in labels:
        rows = []
        for i, s in enumerate(seeds):
            r = res[(label, i)]
            row = col.row((label, i), cfg.search.max_evals, r.solved)
            rows.append(row)
            per_task.append((label, i, s, row["evaluations"], *[_fmt(row[m]) for m, _, _ in METRICS]))
        cov = np.stack([col.coverage_at((label, i), points) for i in range(len(seeds))])  # [T, points, 2]
        se = cov.std(0, ddof=1) / math.sqrt(len(seeds)) if len(seeds) > 1 else np.full(cov.shape[1:], np.nan)
        for j, e in enumerate(points):
            coverage.append(
                (label, e, len(seeds), *_fmt4(cov[:, j, 0].mean(), se[j, 0], cov[:, j, 1].mean(), se[j, 1]))
            )
        summary = {}
        for m, _, _ in METRICS:
            mean, err, n = mean_se([row[m] for row in rows])
            summary[m] = {"mean": _num(mean), "stderr": _num(err), "n": n}
        methods[label] = {"method": labels[label], **summary}
    per_gen = []
    for (label, gen), rows in sorted(col.per_gen.items(), key=lambda kv: (list(labels).index(kv[0][0]), kv[0][1])):
        a = np.array(rows, dtype=np.float64)
        per_gen.append((label, gen, len(rows), *[_fmt(mean_se(a[:, c])[0]) for c in range(3)]))
    return {"per_task": per_task, "per_gen": per_gen, "coverage": coverage, "methods": methods, "points": points}


def _num(x: float) -> "float | None":
    return None if x is None or not math.isfinite(x) else float(x)


def _fmt(x: float) -> str:
    return "" if x is None or not math.isfinite(float(x)) else f"{float(x):.6g}"


def _fmt4(*xs: float) -> list[str]:
    return [_fmt(x) for x in xs]


# ----------------------------------------------------------------------------- the reference evaluation


def reference_solved(folder: str, target: str) -> dict[str, float]:
    """{method label: solved fraction} of a finished evaluate.py run on `target`: `folder/<target>/`
    (a paper or multi-target folder) or `folder` itself if it is that target's evaluation."""
    from torchbc.experiment.report import PER_TASK_HEADER as EVAL_HEADER
    from torchbc.experiment.report import read_target

    for f in (os.path.join(folder, target), folder):
        if os.path.isfile(os.path.join(f, "per_task.csv")) and os.path.isfile(os.path.join(f, "summary.json")):
            summary, _ = read_target(f)
            if summary.get("target") != target:
                continue
            out: dict[str, list[int]] = {}
            for r in read_csv(os.path.join(f, "per_task.csv"), EVAL_HEADER, "--reference per_task.csv"):
                out.setdefault(r["method"], []).append(int(r["solved"]))
            return {m: float(np.mean(v)) for m, v in out.items()}
    raise UsageError(
        f"--reference {folder!r} holds no finished evaluate.py run of target {target!r}; "
        "allowed: an evaluate.py output folder of that target, or a folder holding <target>/ (e.g. results/paper)"
    )


# ----------------------------------------------------------------------------- outputs


def write_target(cfg: DiagnoseConfig, target: str, tables: dict, col: Collector, folder: str, extra: dict) -> dict:
    """Every output of one target in `folder`; summary.json last (it marks the target finished)."""
    from torch.utils.tensorboard import SummaryWriter

    from torchbc.experiment.tblog import add_figure
    from torchbc.maze.render import save_figure

    os.makedirs(folder, exist_ok=True)
    write_csv(os.path.join(folder, "per_task.csv"), PER_TASK_HEADER, tables["per_task"])
    write_csv(os.path.join(folder, "per_generation.csv"), PER_GEN_HEADER, tables["per_gen"])
    write_csv(os.path.join(folder, "coverage.csv"), COVERAGE_HEADER, tables["coverage"])
    figs = {
        "coverage": coverage_figure(target, tables),
        "coverage_maps": coverage_maps(
            cfg.domain(target).task(TEST.start + cfg.first_test + MAP_TASK, max_steps=cfg.search.max_steps),
            target,
            TEST.start + cfg.first_test + MAP_TASK,
            {label: col.visits.get((label, MAP_TASK), {}) for label in tables["methods"]},
        ),
        "diagnostics": diagnostics_figure(target, tables["methods"]),
        "per_generation": per_generation_figure(target, tables["per_gen"]),
    }
    for name, fig in figs.items():
        write_atomic(os.path.join(folder, f"{name}.png"), lambda f, fig=fig: save_figure(fig, f, "png"), binary=True)
    tb = os.path.join(folder, "tb")
    import shutil

    shutil.rmtree(tb, ignore_errors=True)  # rewritten whole: a resumed target starts again
    writer = SummaryWriter(tb)
    try:
        for label, s in tables["methods"].items():
            for m, _, _ in METRICS:
                if s[m]["mean"] is not None:
                    writer.add_scalar(f"{m}/{label}", s[m]["mean"], 0)
        for label, gen, _, nb, _, pr in tables["per_gen"]:
            if nb:
                writer.add_scalar(f"per_generation/neighbours/{label}", float(nb), gen)
            if pr:
                writer.add_scalar(f"per_generation/novelty_progress/{label}", float(pr), gen)
        for label, e, _, cells, _, _, _ in tables["coverage"]:
            writer.add_scalar(f"coverage/cells/{label}", float(cells), e)
        for name, fig in figs.items():
            add_figure(writer, f"figures/{name}", fig)
    finally:
        writer.close()
    seeds = list(TEST.seeds(cfg.first_test, cfg.tasks))
    summary = {
        "format": "torchbc.diagnose",
        "version": 1,
        "target": target,
        "tasks": cfg.tasks,
        "task_seeds": {"range": "test", "first": seeds[0], "last": seeds[-1]},
        "max_evals": cfg.search.max_evals,
        "k": cfg.search.k,
        "metrics": {m: {"what": what, "better": "higher" if b > 0 else "lower"} for m, what, b in METRICS},
        "methods": tables["methods"],
        **extra,
    }
    write_json(os.path.join(folder, SUMMARY), summary)
    return summary


def run_diagnosis(
    cfg: DiagnoseConfig,
    plans: dict[str, list[Method]],
    out: str,
    device: Any,
    reference: "str | None",
    quiet: bool,
    extra: dict,
) -> dict:
    """Diagnose every target not yet finished in `out`, then write the summary over all of them."""
    import json

    from torchbc.experiment.progress import SearchProgress

    summaries = {}
    for target, methods in plans.items():
        folder = os.path.join(out, target)
        done = os.path.join(folder, SUMMARY)
        if os.path.isfile(done):
            with open(done, encoding="utf-8") as f:
                summaries[target] = json.load(f)
            check_bc_files(summaries[target].get("bc_files"), cfg, out)
            continue
        bar = SearchProgress(cfg.tasks * len(methods), cfg.search.max_evals, f"diagnose {target}", quiet=quiet)
        t0 = time.perf_counter()
        res, col, labels = diagnose_target(cfg, target, methods, device, progress=lambda st: bar.step(None, st))
        bar.close()
        if not quiet:
            print(bar.summary(), flush=True)
        tables = target_tables(cfg, target, res, col, labels)
        summaries[target] = write_target(
            cfg, target, tables, col, folder, {**extra, "search_s": time.perf_counter() - t0}
        )
    corr, overall = {}, {}
    if reference:
        refs = {t: reference_solved(reference, t) for t in summaries}
        for target, s in summaries.items():
            corr[target] = rank_correlations(s["methods"], refs[target], tuple(m for m, _, _ in METRICS))
        for m, _, _ in METRICS:
            overall[m] = mean_rho_test([metric_pairs(s["methods"], refs[t], m) for t, s in summaries.items()])
    summary = {
        "format": "torchbc.diagnose",
        "version": 1,
        "targets": list(summaries),
        "reference": reference or None,
        "rank_correlations": corr,
        "rank_correlation_over_targets": overall,
        "methods": {t: s["methods"] for t, s in summaries.items()},
        **extra,
    }
    if not corr:  # a resume without --reference: no ranking files that the summary does not back
        for name in ("rank_correlation.png", "rank_correlation.md"):
            if os.path.isfile(os.path.join(out, name)):
                os.unlink(os.path.join(out, name))
    if corr:
        from torchbc.maze.render import save_figure

        fig = correlation_figure(corr)
        write_atomic(os.path.join(out, "rank_correlation.png"), lambda f: save_figure(fig, f, "png"), binary=True)
        write_atomic(os.path.join(out, "rank_correlation.md"), lambda f: f.write(correlation_markdown(corr, overall)))
    write_json(os.path.join(out, SUMMARY), summary)
    finish(out)
    return summary


def settings_dict(cfg: DiagnoseConfig) -> dict:
    """The settings as they are saved (config.toml's content, as a dict)."""
    from torchbc.experiment.config import to_dict

    return to_dict(cfg)


def summary_text(summary: dict) -> str:
    """A short table per target (the headline diagnostics), and the rank correlations if any."""
    lines = []
    head = ("solved", "cells", "archive_cells", "neighbours_excess", "novelty_progress", "archive_cv")
    for target, methods in summary["methods"].items():
        lines.append(f"{target}: " + ", ".join(head))
        for label, s in methods.items():
            vals = [s[m]["mean"] for m in head]
            lines.append(f"  {label:<34} " + "  ".join("    –" if v is None else f"{v:7.3f}" for v in vals))
    if summary.get("rank_correlations"):
        lines.append("Spearman over BCs against " + str(summary["reference"]) + ":")
        lines.append(
            correlation_markdown(summary["rank_correlations"], summary.get("rank_correlation_over_targets")).rstrip()
        )
    return "\n".join(lines) + "\n"
