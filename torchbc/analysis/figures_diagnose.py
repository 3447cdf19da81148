"""The figures of a diagnosis (design §12): coverage against evaluations, coverage maps, the
diagnostics per method, per-generation measures, the rank correlations with a reference
evaluation, and the drift of a stream's BC."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from torchbc.analysis.collector import METRICS
from torchbc.analysis.diagnostics import cell_of_code
from torchbc.analysis.figures import _new_figure


def _plt_figure(w: float, h: float) -> Any:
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


def map_window(maze: Any, visits: "dict[int, int]", keep: float = 0.95) -> tuple[tuple[int, int, int, int], int]:
    """The cells a coverage map shows: the maze (its box, and some plane around an open one) grown to
    hold the central `keep` of the visits on each axis (by count), so a few far runs on an open plane
    do not shrink the maze to a corner; and how many visits fall outside that window.

    visits: {cell code: individuals that ended there}.
    """
    from torchbc.maze.render import view_window

    x0, y0, x1, y1 = view_window(maze)
    if not visits:
        return (x0, y0, x1, y1), 0
    cells = cell_of_code(list(visits))
    w = np.array(list(visits.values()), dtype=np.float64)
    tail = (1.0 - keep) / 2

    def quantiles(v: np.ndarray) -> tuple[int, int]:
        order = np.argsort(v, kind="stable")
        c = np.cumsum(w[order]) / w.sum()
        lo = v[order][min(int(np.searchsorted(c, tail, side="left")), v.size - 1)]
        hi = v[order][min(int(np.searchsorted(c, 1.0 - tail, side="left")), v.size - 1)]
        return int(lo), int(hi)

    (qx0, qx1), (qy0, qy1) = quantiles(cells[:, 0]), quantiles(cells[:, 1])
    x0, y0, x1, y1 = min(x0, qx0 - 1), min(y0, qy0 - 1), max(x1, qx1 + 1), max(y1, qy1 + 1)
    inside = (cells[:, 0] >= x0) & (cells[:, 0] <= x1) & (cells[:, 1] >= y0) & (cells[:, 1] <= y1)
    return (x0, y0, x1, y1), int(w[~inside].sum())


def coverage_maps(maze: Any, target: str, task_seed: int, visits: "dict[str, dict[int, int]]") -> Any:
    """Where the evaluated individuals of one diagnostic task ended, one panel per method, over the maze.

    visits: {method label: {cell code: individuals that ended there}}. Every panel shows the same
    window (`map_window` over all methods' visits): the maze and where most of them went; a panel
    says how many ended outside it.
    """
    from matplotlib.colors import LogNorm

    from torchbc.maze.render import window_cells

    labels = list(visits)
    every: dict[int, int] = {}
    for v in visits.values():
        for code, count in v.items():
            every[code] = every.get(code, 0) + count
    window, _ = map_window(maze, every)
    x0, y0, x1, y1 = window
    extent = (x0 - 0.5, x1 + 0.5, y0 - 0.5, y1 + 0.5)
    cells = window_cells(maze, window)
    n = len(labels)
    cols = max(1, min(4, n))
    rows = max(1, -(-n // cols))
    fig = _plt_figure(3.2 * cols, 3.7 * rows + 0.4)
    for i, label in enumerate(labels):
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.imshow(cells == 1, origin="lower", cmap="Greys", extent=extent)
        if maze.forest:
            ax.imshow(
                np.ma.masked_where(cells != 2, cells), origin="lower", cmap="Greens", vmin=0, vmax=3, extent=extent
            )
        heat = np.zeros(cells.shape)
        outside = 0
        for code, count in visits[label].items():
            x, y = cell_of_code([code])[0]
            if x0 <= x <= x1 and y0 <= y <= y1:
                heat[y - y0, x - x0] = count
            else:
                outside += count
        if heat.any():
            norm = LogNorm(vmin=1, vmax=max(heat.max(), 2))
            ax.imshow(
                np.ma.masked_where(heat == 0, heat),
                origin="lower",
                cmap="magma_r",
                norm=norm,
                extent=extent,
                alpha=0.85,
            )
        ax.plot(*maze.start, marker="o", color="#1f6fd1", ms=5)
        ax.plot(*maze.goal, marker="*", color="#ffc61a", mec="black", ms=9)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        beyond = f", {outside} beyond the view" if outside else ""
        ax.set_title(f"{label}\n{len(visits[label])} cells{beyond}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{target}, test task {task_seed}: final cells of every evaluation", fontsize=9)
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
