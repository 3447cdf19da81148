"""The task stream's figure (stream.png): the trailing-window solved curve, and solved against
evaluations in each segment of the stream."""

from __future__ import annotations

from typing import Any

import numpy as np

METHOD_COLOURS = {"stream": "#d62728", "spirit": "#1f77b4", "frozen": "#ff7f0e"}


def window_label(window: int, tasks: int) -> str:
    """What the trailing-window curve shows: the last `window` tasks, or (a stream no longer than the
    window) every task so far."""
    if tasks <= window:
        return "% solved of the tasks so far"
    return f"% solved (the last {window} tasks)"


def stream_figure(
    *,
    target: str,
    learner: str,
    wave: int,
    tasks: int,
    window_tasks: int,
    max_evals: int,
    window: dict,
    segs: list,
    seg_curves: dict,
    dpi: int = 120,
) -> Any:
    """Top: solved fraction in the trailing window (`window_tasks` tasks) against task index; below: solved vs
    evaluations per segment. window: {method: (fraction, stderr, n)}; seg_curves: {method: [(grid, p, se)]}."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    k = len(segs)
    fig = Figure(figsize=(max(8.0, 3.0 * k), 7.0), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(2, k, (1, k))
    for m, (p, se, _) in window.items():
        x = np.arange(p.size)
        ax.plot(x, 100 * p, lw=1.5, color=METHOD_COLOURS[m], label=m)
        ax.fill_between(x, 100 * (p - se), 100 * (p + se), color=METHOD_COLOURS[m], alpha=0.15, lw=0)
    ax.set_xlim(0, max(1, tasks - 1))
    ax.set_ylim(0, 100)
    ax.set_xlabel("task index in the stream")
    ax.set_ylabel(window_label(window_tasks, tasks))
    ax.set_title(f"{target}: {learner} stream of {tasks} tasks, waves of {wave}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8, frameon=False)
    for s, (lo, hi) in enumerate(segs):
        a = fig.add_subplot(2, k, k + 1 + s)
        for m, curves in seg_curves.items():
            g, p, se = curves[s]
            a.plot(g, 100 * p, lw=1.3, color=METHOD_COLOURS[m], label=m)
            a.fill_between(g, 100 * (p - se), 100 * (p + se), color=METHOD_COLOURS[m], alpha=0.15, lw=0)
        a.set_ylim(0, 100)
        a.set_xlim(0, max_evals)
        a.set_title(f"tasks {lo}-{hi - 1}", fontsize=9)
        a.set_xlabel("evaluations", fontsize=8)
        if s == 0:
            a.set_ylabel("% solved", fontsize=8)
        a.tick_params(labelsize=7)
        a.grid(alpha=0.3)
    fig.tight_layout()
    return fig
