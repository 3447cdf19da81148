"""The pipeline behind `python -m torchbc.diagnose` (design §12): short searches that say whether a BC is any good.

Every method evaluate.py would run on a target (the same BC folders, the same
pairing, the same labels) runs on held-out test tasks with a short budget, and a
`Collector` watches each generation (`torchbc.core.run.run_jobs`'s observer): the
cells the evaluated individuals end in, the novelty archive (shadowed cell by
cell from the archive's own draws), the BC's and the ground truth's neighbours,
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
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from torchbc.analysis.diagnostics import (
    DistinctSet,
    cell_codes,
    cell_of_code,
    mean_se,
    neighbourhood_preservation,
    spearman,
    spearman_rows,
    uniformity_cv,
)
from torchbc.core.run import Generation, Job, run_jobs
from torchbc.core.search import SearchConfig
from torchbc.errors import UsageError
from torchbc.experiment.evaluate import Method, check_bc_files
from torchbc.experiment.settings import EvalConfig
from torchbc.experiment.tasks import TEST
from torchbc.fileio import read_csv, write_atomic, write_csv, write_json

CONFIG = "config.toml"
SUMMARY = "summary.json"
NOT_RESULTS = ("batch_runs", "ray")
EVERY = 1000  # coverage is reported every this many evaluations ("per 1,000 evaluations")
MAP_TASK = 0  # the task whose visited cells the coverage maps show

# The diagnostics of one run, in per_task.csv order: (column, what, which way is better).
METRICS: tuple[tuple[str, str, int], ...] = (
    ("solved", "solved within the short budget (fraction)", +1),
    ("cells", "distinct final cells of the evaluated individuals", +1),
    ("poses", "distinct final poses (cell and heading)", +1),
    ("cells_per_1000", "distinct final cells per 1,000 evaluations used", +1),
    ("archive_cells", "distinct final cells of the novelty archive's members", +1),
    ("neighbours", "neighbourhood preservation: BC k-NN near in final position", +1),
    ("neighbours_excess", "neighbourhood preservation above chance", +1),
    ("novelty_progress", "Spearman(novelty, fitness) within a generation", +1),
    ("archive_cv", "archive uniformity: CV of nearest-neighbour distances (lower: more even)", -1),
)
PER_TASK_HEADER = ("method", "task_index", "task_seed", "evaluations") + tuple(m for m, _, _ in METRICS)
PER_GEN_HEADER = ("method", "generation", "runs", "neighbours", "neighbours_chance", "novelty_progress")
COVERAGE_HEADER = ("method", "evaluations", "runs", "cells", "cells_stderr", "poses", "poses_stderr")


@dataclass(frozen=True)
class DiagnoseConfig(EvalConfig):
    """`python -m torchbc.diagnose`: EvalConfig's settings with short-run defaults.

    The test tasks start half-way into the test seed range (first_test 500,000),
    so a diagnosis never shares tasks with an evaluation's first 500,000; the
    budget is 2,000 evaluations (20 generations); BCs pair with targets as in
    the paper.
    """

    tasks: int = 32
    first_test: int = 500_000
    pairing: str = "paper"
    search: SearchConfig = field(default_factory=lambda: SearchConfig(max_evals=2000))


@dataclass
class _Run:
    owner: int
    evals: int = 0
    coverage: list = field(default_factory=list)  # (evaluations, cells, poses) after each generation
    archive: list = field(default_factory=list)  # final-cell codes of the archive's members, in slot order
    neighbours: list = field(default_factory=list)
    chance: list = field(default_factory=list)
    progress: list = field(default_factory=list)
    archive_cv: float = float("nan")


class Collector:
    """The observer of one target's searches: per run (job key) coverage, archive and per-generation measures."""

    def __init__(self, k: int, map_tasks: "set | None" = None) -> None:
        self.k = k
        self.runs: dict[Any, _Run] = {}
        self.cells, self.poses = DistinctSet(), DistinctSet()
        self.map_tasks = map_tasks or set()
        self.visits: dict[Any, dict[int, int]] = {}  # key -> {cell code: individuals ending there}
        self.per_gen: dict[tuple[Any, int], list] = {}  # (group, run's generation) -> [(neighbours, chance, progress)]

    def __call__(self, g: Generation) -> None:
        search, cfg = g.search, g.search.config
        r, p = len(g.keys), cfg.pop_size
        for key in g.keys:
            if key not in self.runs:
                self.runs[key] = _Run(owner=len(self.runs))
        runs = [self.runs[key] for key in g.keys]
        evals = search.evaluations_now
        inc = torch.tensor([e - run.evals for e, run in zip(evals, runs)])
        counted = torch.arange(p)[None, :] < inc[:, None]  # [R, P]: the individuals this generation counted
        xy = g.episodes.final_xy.reshape(r, p, 2).cpu()
        cells = cell_codes(xy)
        poses = cell_codes(xy, g.episodes.final_heading.reshape(r, p).cpu())
        owner = torch.tensor([run.owner for run in runs])[:, None].expand(r, p)
        self.cells.add(owner[counted], cells[counted])
        self.poses.add(owner[counted], poses[counted])
        n_cells = self.cells.count([run.owner for run in runs])
        n_poses = self.poses.count([run.owner for run in runs])
        for j, (key, run) in enumerate(zip(g.keys, runs)):
            run.evals = evals[j]
            run.coverage.append((run.evals, n_cells[j], n_poses[j]))
            if key[1] in self.map_tasks:
                v = self.visits.setdefault(key, {})
                for c in cells[j][counted[j]].tolist():
                    v[c] = v.get(c, 0) + 1
        if g.features is None:  # no BC (fitness search): coverage only
            return
        d_bc = g.bc.distance(g.features, g.features)
        d_true = torch.cdist(xy.to(torch.float64), xy.to(torch.float64))
        nb, ch = neighbourhood_preservation(d_bc.cpu(), d_true, self.k)
        prog = spearman_rows(search.scores.cpu(), g.fitness.cpu())
        u_add, u_slot = (u.cpu() for u in search.draws)
        # the replacement slot as Archive.add computes it: floor(u · max_size) in float32
        slots = (u_slot * cfg.archive_max).floor().to(torch.int64).clamp_(0, cfg.archive_max - 1)
        for j, run in enumerate(runs):
            gen = len(run.neighbours)  # this run's own generation (runs of a method start at different times)
            self.per_gen.setdefault((g.group, gen), []).append((float(nb[j]), float(ch[j]), float(prog[j])))
            run.neighbours.append(float(nb[j]))
            run.chance.append(float(ch[j]))
            run.progress.append(float(prog[j]))
            # the archive's additions, exactly as Archive.add makes them (in candidate order)
            for i in (u_add[j] < cfg.archive_p).nonzero().squeeze(1).tolist():
                code = int(cells[j, i])
                if len(run.archive) < cfg.archive_max:
                    run.archive.append(code)
                else:
                    run.archive[int(slots[j, i])] = code
        for j in g.ended:
            members = search.archive.members(j)
            if members.shape[0] >= 3:
                runs[j].archive_cv = uniformity_cv(g.bc.distance(members[None], members[None])[0].cpu())

    def row(self, key: Any, max_evals: int, solved: bool) -> dict:
        """The diagnostics of one finished run (see METRICS)."""
        run = self.runs[key]
        cov = run.coverage
        nb, ch, pr = (mean_se(x)[0] for x in (run.neighbours, run.chance, run.progress))
        return {
            "evaluations": run.evals,
            "solved": float(solved),
            "cells": cov[-1][1],
            "poses": cov[-1][2],
            "cells_per_1000": cov[-1][1] * 1000.0 / max(run.evals, 1),
            "archive_cells": len(set(run.archive)) if run.neighbours else float("nan"),
            "neighbours": nb,
            "neighbours_excess": nb - ch,
            "novelty_progress": pr,
            "archive_cv": run.archive_cv,
        }

    def coverage_at(self, key: Any, points: list[int]) -> np.ndarray:
        """float [len(points), 2]: (cells, poses) after each evaluation count (a run that ended
        earlier, by solving its task, keeps its last figures)."""
        cov = self.runs[key].coverage
        out = np.zeros((len(points), 2))
        for i, e in enumerate(points):
            last = [c for c in cov if c[0] <= e]
            out[i] = last[-1][1:] if last else (0, 0)
        return out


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


# ----------------------------------------------------------------------------- reference ranking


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


def mean_rho_test(pairs_by_target: list[list[tuple[float, float]]], n_perm: int = 20_000, seed: int = 0) -> dict:
    """The mean over targets of Spearman's rho and its two-sided permutation p-value.

    pairs_by_target: per target, (diagnostic, reference) of each method. Under the
    null the reference ranking is unrelated to the diagnostic: each target's
    reference values are shuffled among its methods, independently per target,
    `n_perm` times (a fixed seed: the same p-value every time).
    """
    from torchbc.analysis.diagnostics import average_ranks

    usable = [p for p in pairs_by_target if len(p) >= 3]
    if not usable:
        return {"mean_rho": None, "p_value": None, "targets": 0}
    g = torch.Generator().manual_seed(seed)
    obs, null = [], torch.zeros(n_perm, dtype=torch.float64)
    for pairs in usable:
        a = average_ranks(torch.tensor([[x for x, _ in pairs]], dtype=torch.float64))[0]
        b = average_ranks(torch.tensor([[y for _, y in pairs]], dtype=torch.float64))[0]
        a, b = a - a.mean(), b - b.mean()
        den = float(a.norm() * b.norm())
        if den == 0:
            continue
        obs.append(float(a @ b) / den)
        perm = torch.argsort(torch.rand(n_perm, len(pairs), generator=g), dim=1)
        null += (b[perm] @ a) / den
    if not obs:
        return {"mean_rho": None, "p_value": None, "targets": 0}
    null /= len(obs)
    mean = float(np.mean(obs))
    p = (1 + int((null.abs() >= abs(mean) - 1e-12).sum())) / (1 + n_perm)
    return {"mean_rho": mean, "p_value": p, "targets": len(obs)}


def _pairs(methods: dict, reference: dict[str, float], metric: str) -> list[tuple[float, float]]:
    labels = [m for m in methods if methods[m]["method"] != "fitness" and m in reference]
    pairs = [(methods[label][metric]["mean"], reference[label]) for label in labels]
    return [(a, b) for a, b in pairs if a is not None]


def rank_correlations(methods: dict, reference: dict[str, float]) -> dict:
    """{metric: {"rho": Spearman over the BC methods, "n": methods}} of each diagnostic against the reference."""
    out = {}
    for m, _, _ in METRICS:
        pairs = _pairs(methods, reference, m)
        rho = spearman([a for a, _ in pairs], [b for _, b in pairs]) if len(pairs) >= 3 else float("nan")
        out[m] = {"rho": _num(rho), "n": len(pairs)}
    return out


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
        "coverage_maps": coverage_maps(cfg, target, col, list(tables["methods"])),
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


def _plt_figure(w: float, h: float) -> Any:
    from torchbc.analysis.figures import _new_figure

    return _new_figure((w, h), 110)


def coverage_figure(target: str, tables: dict) -> Any:
    """Distinct final cells (mean ± s.e. over tasks) against evaluations, one line per method."""
    fig = _plt_figure(6.5, 4.2)
    ax = fig.add_subplot(1, 1, 1)
    by: dict[str, list] = {}
    for label, e, _, cells, se, _, _ in tables["coverage"]:
        by.setdefault(label, []).append((e, float(cells), float(se) if se else 0.0))
    for label, pts in by.items():
        a = np.array(pts)
        ax.plot(a[:, 0], a[:, 1], marker="o", ms=3, label=label)
        ax.fill_between(a[:, 0], a[:, 1] - a[:, 2], a[:, 1] + a[:, 2], alpha=0.2)
    ax.set_xlabel("evaluations")
    ax.set_ylabel("distinct final cells (mean ± s.e.)")
    ax.set_title(f"{target}: coverage of the maze", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def coverage_maps(cfg: DiagnoseConfig, target: str, col: Collector, labels: list[str]) -> Any:
    """Where the evaluated individuals of diagnostic task MAP_TASK ended, one panel per method, over the maze."""
    from matplotlib.colors import LogNorm

    from torchbc.maze.render import view_window, window_cells

    maze = cfg.domain(target).task(TEST.start + cfg.first_test + MAP_TASK, max_steps=cfg.search.max_steps)
    pts = [cell_of_code(list(col.visits.get((label, MAP_TASK), {}))) for label in labels]
    allpts = np.concatenate([p for p in pts if len(p)] or [np.zeros((0, 2), dtype=np.int64)])
    window = view_window(maze, allpts if len(allpts) else None)
    x0, y0, x1, y1 = window
    cells = window_cells(maze, window)
    n = len(labels)
    cols = min(4, n)
    rows = -(-n // cols)
    fig = _plt_figure(3.2 * cols, 3.7 * rows + 0.4)
    for i, label in enumerate(labels):
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.imshow(cells == 1, origin="lower", cmap="Greys", extent=(x0 - 0.5, x1 + 0.5, y0 - 0.5, y1 + 0.5))
        if maze.forest:
            ax.imshow(
                np.ma.masked_where(cells != 2, cells),
                origin="lower",
                cmap="Greens",
                vmin=0,
                vmax=3,
                extent=(x0 - 0.5, x1 + 0.5, y0 - 0.5, y1 + 0.5),
            )
        heat = np.zeros(cells.shape)
        for code, count in col.visits.get((label, MAP_TASK), {}).items():
            x, y = cell_of_code([code])[0]
            if x0 <= x <= x1 and y0 <= y <= y1:
                heat[y - y0, x - x0] = count
        if heat.any():
            ax.imshow(
                np.ma.masked_where(heat == 0, heat),
                origin="lower",
                cmap="magma_r",
                norm=LogNorm(vmin=1, vmax=max(heat.max(), 2)),
                extent=(x0 - 0.5, x1 + 0.5, y0 - 0.5, y1 + 0.5),
                alpha=0.85,
            )
        ax.plot(*maze.start, marker="o", color="#1f6fd1", ms=5)
        ax.plot(*maze.goal, marker="*", color="#ffc61a", mec="black", ms=9)
        ax.set_title(f"{label}\n{int((heat > 0).sum())} cells", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(
        f"{target}, test task {TEST.start + cfg.first_test + MAP_TASK}: final cells of every evaluation", fontsize=9
    )
    fig.tight_layout()
    return fig


def per_generation_figure(target: str, per_gen: list[tuple]) -> Any:
    """Neighbourhood preservation (solid; chance dotted) and novelty ↔ progress against the generation."""
    fig = _plt_figure(11, 4.0)
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    by: dict[str, list] = {}
    for label, gen, _, nb, ch, pr in per_gen:
        by.setdefault(label, []).append((gen, *(float(v) if v != "" else np.nan for v in (nb, ch, pr))))
    for label, pts in by.items():
        a = np.array(pts, dtype=np.float64)
        (line,) = ax1.plot(a[:, 0], a[:, 1], label=label)
        ax1.plot(a[:, 0], a[:, 2], ls=":", color=line.get_color())
        ax2.plot(a[:, 0], a[:, 3], label=label)
    ax1.set_title(f"{target}: neighbourhood preservation (dotted: chance)", fontsize=9)
    ax2.set_title(f"{target}: Spearman(novelty, fitness)", fontsize=9)
    for ax in (ax1, ax2):
        ax.set_xlabel("generation")
    ax2.axhline(0, color="grey", lw=0.5)
    ax2.legend(fontsize=6)
    fig.tight_layout()
    return fig


def diagnostics_figure(target: str, methods: dict) -> Any:
    """One bar panel per diagnostic (mean ± s.e. over tasks), a bar per method."""
    shown = ("solved", "cells", "archive_cells", "neighbours_excess", "novelty_progress", "archive_cv")
    fig = _plt_figure(12, 6)
    labels = list(methods)
    x = np.arange(len(labels))
    for i, m in enumerate(shown):
        ax = fig.add_subplot(2, 3, i + 1)
        mean = [methods[label][m]["mean"] for label in labels]
        err = [methods[label][m]["stderr"] or 0.0 for label in labels]
        ax.bar(x, [v if v is not None else 0.0 for v in mean], yerr=err, color="#4c78a8", capsize=2)
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=6)
        ax.set_title(m, fontsize=9)
    fig.suptitle(f"{target}: BC diagnostics (mean ± s.e. over tasks)", fontsize=10)
    fig.tight_layout()
    return fig


def correlation_figure(correlations: dict) -> Any:
    """A heat map: each diagnostic's rank correlation with the reference ranking, per target and on average."""
    targets = list(correlations)
    metrics = [m for m, _, _ in METRICS]
    a = np.array(
        [
            [correlations[t][m]["rho"] if correlations[t][m]["rho"] is not None else np.nan for t in targets]
            for m in metrics
        ]
    )
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a diagnostic with no finite value has no mean
        mean = np.nanmean(a, axis=1, keepdims=True) if a.size else a
    a = np.concatenate([a, mean], 1)
    fig = _plt_figure(1.2 * len(targets) + 4, 0.45 * len(metrics) + 1.6)
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(a, cmap="RdBu", vmin=-1, vmax=1, aspect="auto")
    ax.set_xticks(range(len(targets) + 1))
    ax.set_xticklabels(targets + ["mean"], rotation=30, ha="right", fontsize=7)
    ax.set_yticks(range(len(metrics)))
    ax.set_yticklabels(metrics, fontsize=7)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if np.isfinite(a[i, j]):
                ax.text(j, i, f"{a[i, j]:+.2f}", ha="center", va="center", fontsize=6)
    fig.colorbar(im, ax=ax, fraction=0.03)
    ax.set_title("Spearman over BCs: diagnostic vs solved % of the reference evaluation", fontsize=9)
    fig.tight_layout()
    return fig


def correlation_markdown(correlations: dict, overall: "dict | None" = None) -> str:
    """The rank-correlation table (rows: diagnostics; columns: targets, their mean and its permutation p-value)."""
    targets = list(correlations)
    lines = ["| diagnostic | " + " | ".join(targets) + " | mean | p |", "|---" * (len(targets) + 3) + "|"]
    for m, _, _ in METRICS:
        vals = [correlations[t][m]["rho"] for t in targets]
        fin = [v for v in vals if v is not None]
        cells = [f"{v:+.2f}" if v is not None else "–" for v in vals]
        mean = f"{np.mean(fin):+.2f}" if fin else "–"
        p = (overall or {}).get(m, {}).get("p_value")
        pv = f"{p:.3g}" if p is not None else "–"
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {mean} | {pv} |")
    return "\n".join(lines) + "\n"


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
            corr[target] = rank_correlations(s["methods"], refs[target])
        for m, _, _ in METRICS:
            overall[m] = mean_rho_test([_pairs(s["methods"], refs[t], m) for t, s in summaries.items()])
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


# ----------------------------------------------------------------------------- drift of a stream's BC

DRIFT_HEADER = ("update", "tasks", "seen_I", "seen_S", "neighbour_drift", "weight_change", "probe")
DRIFT_PROBE = 2000  # the most stream behaviours the neighbour drift is measured on


def _weights(est: Any) -> "np.ndarray | None":
    w = getattr(est, "weights_", None)
    return None if w is None else np.array(w, dtype=np.float64)  # a copy: the learner's own may change


def _distances(est: Any, x: Any) -> torch.Tensor:
    """float64 [n, n]: the learned BC's distances between the rows of x (Euclidean in its transform),
    from sparse products when the transform is sparse (forest SPIRIT rows have 196,608 columns)."""
    import scipy.sparse as sp

    z = est.transform(x)
    if sp.issparse(z):
        g = torch.from_numpy(np.asarray((z @ z.T).todense(), dtype=np.float64))
    else:
        zt = torch.from_numpy(np.asarray(z, dtype=np.float64))
        g = zt @ zt.T
    sq = torch.diagonal(g)
    return (sq[:, None] + sq[None, :] - 2 * g).clamp_min_(0).sqrt_()


def check_stream_folder(folder: str) -> None:
    """UsageError unless `folder` holds a task stream (its config.toml and checkpoint.npz)."""
    if not all(os.path.isfile(os.path.join(folder, f)) for f in ("config.toml", "checkpoint.npz")):
        raise UsageError(
            f"--stream {folder!r} is not a task stream's folder (no config.toml and checkpoint.npz); "
            "allowed: an output folder of python -m torchbc.stream"
        )


def stream_drift(folder: str, device: Any, k: int = 15) -> tuple[list[tuple], dict]:
    """How much each update of a task stream's learner moved its BC (rows of DRIFT_HEADER, facts).

    The updates are replayed from the stream's checkpoint: its start (--bcs) and
    the stream runs' I and S fed in the same chunks, with `partial_fit`, which is
    deterministic, so the replayed learner is the stream's (checked against the
    learner the checkpoint holds). For every update, on a fixed probe (the first
    DRIFT_PROBE stream behaviours): neighbour drift = 1 − the neighbourhood
    preservation of the new BC's k nearest neighbours against the old BC's (0: no
    behaviour's neighbours changed); and for weight learners 1 − the cosine of the
    old and new weight vectors.
    """
    from torchbc.experiment.config import from_dict
    from torchbc.experiment.runfolder import saved_settings
    from torchbc.experiment.stream import (
        CONFIG as STREAM_CONFIG,
    )
    from torchbc.experiment.stream import (
        StreamConfig,
        StreamState,
        feed,
        learned_bc,
        load_start,
        make_stream_learner,
        start_learner,
    )
    from torchbc.experiment.stream import (
        checkpoint as stream_checkpoint,
    )

    check_stream_folder(folder)
    path = os.path.join(folder, STREAM_CONFIG)
    cfg = from_dict(StreamConfig, saved_settings(path))  # as the version that wrote it ([dnn] keys added later)
    st = StreamState.load(stream_checkpoint(cfg, folder), cfg, device)
    start = load_start(cfg)
    est = start_learner(cfg, start, device)[0] if start is not None else None
    data = st.behaviours()
    probe = data.spirit()[: min(DRIFT_PROBE, len(data))]
    rows, fed, prev = [], 0, est
    for u, h in enumerate(st.history[1:], 1):
        chunk = st.between(fed, h["tasks"])
        fed = h["tasks"]
        if not len(chunk):
            continue
        old_bc = learned_bc(prev)
        old_d = _distances(prev, probe) if old_bc is not None else None
        old_w = _weights(prev) if old_bc is not None else None
        if est is None:
            est = make_stream_learner(cfg, device)
        feed(est, chunk)
        nd = wc = float("nan")
        if old_d is not None and learned_bc(est) is not None and probe.shape[0] > 1:
            keep, _ = neighbourhood_preservation(_distances(est, probe)[None], old_d[None], k)
            nd = 1.0 - float(keep[0])
            w0, w1 = old_w, _weights(est)
            if w0 is not None and w1 is not None:
                den = float(np.linalg.norm(w0) * np.linalg.norm(w1))
                wc = 1.0 - float(w0 @ w1) / den if den > 0 else float("nan")
        rows.append((u, h["tasks"], h["seen_I"], h["seen_S"], _fmt(nd), _fmt(wc), probe.shape[0]))
        prev = _snapshot(est)
    same = _same_learner(est, st.learner)
    if not same:
        raise UsageError(f"--stream {folder!r}: replaying its updates did not give the learner its checkpoint holds")
    facts = {"stream": folder, "learner": cfg.learner, "tasks": st.done, "updates": len(rows), "replay_equal": same}
    return rows, facts


def _snapshot(est: Any) -> Any:
    """An independent copy of a learner (the next partial_fit must not move it)."""
    import copy

    return copy.deepcopy(est)


def _same_learner(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is None and b is None
    wa, wb = _weights(a), _weights(b)
    if wa is not None or wb is not None:
        return wa is not None and wb is not None and bool(np.array_equal(wa, wb))
    sa, sb = a.encoder_.state_dict(), b.encoder_.state_dict()
    return list(sa) == list(sb) and all(torch.equal(sa[n], sb[n]) for n in sa)


def drift_figure(rows: list[tuple], facts: dict) -> Any:
    """Neighbour drift (and weight change) against tasks seen, one point per update."""
    fig = _plt_figure(6.5, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    t = [r[1] for r in rows]
    for col, label in ((4, "neighbour drift (1 − k-NN kept)"), (5, "1 − cos(w_old, w_new)")):
        v = [float(r[col]) if r[col] != "" else np.nan for r in rows]
        if np.isfinite(v).any():
            ax.plot(t, v, marker="o", ms=3, label=label)
    ax.set_xlabel("stream tasks fed")
    ax.set_ylabel("change per update")
    ax.set_yscale("log")
    ax.set_title(f"drift of the {facts['learner']} stream BC ({facts['stream']})", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_drift(folder: str, out: str, device: Any, k: int, extra: dict) -> dict:
    """drift.csv, drift.png, TensorBoard scalars and summary.json of a stream's drift, in `out`."""
    import shutil

    from torch.utils.tensorboard import SummaryWriter

    from torchbc.experiment.tblog import add_figure
    from torchbc.maze.render import save_figure

    rows, facts = stream_drift(folder, device, k)
    write_csv(os.path.join(out, "drift.csv"), DRIFT_HEADER, rows)
    shutil.rmtree(os.path.join(out, "tb"), ignore_errors=True)  # rewritten whole
    fig = drift_figure(rows, facts)
    write_atomic(os.path.join(out, "drift.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    writer = SummaryWriter(os.path.join(out, "tb"))
    try:
        for r in rows:
            if r[4] != "":
                writer.add_scalar("drift/neighbours", float(r[4]), r[1])
            if r[5] != "":
                writer.add_scalar("drift/weights", float(r[5]), r[1])
        add_figure(writer, "figures/drift", fig)
    finally:
        writer.close()
    nd = [float(r[4]) for r in rows if r[4] != ""]
    summary = {
        "format": "torchbc.diagnose.drift",
        "version": 1,
        **facts,
        "k": k,
        "neighbour_drift": {"first": nd[0] if nd else None, "last": nd[-1] if nd else None},
        **extra,
    }
    write_json(os.path.join(out, SUMMARY), summary)
    return summary
