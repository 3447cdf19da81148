"""What each stage of a staged BC emphasises (docs/beyond.md): Figures 4 and 5 of the paper, one row per stage.

`stage_figure(stages, n_sensors)` draws, for every stage (label, start, weights), its `n`
strongest features as Figure 5 draws them (the sensor state in the agent's frame and the
action; red when the feature goes against the greedy strategy), and beside them the stage's
cumulative weight by rank (Figure 4). A feature that is among the strongest of the stage
before is drawn with a grey title, a new one with a black title, so the picture shows what
each stage adds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from torchbc.analysis.features import cumulative_weight, strongest_weakest
from torchbc.analysis.figures import _feature_panel, _new_figure
from torchbc.errors import UsageError
from torchbc.sensors import N_ACTIONS

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def stage_figure(
    stages: Sequence[tuple[str, int, np.ndarray]], n_sensors: int, n: int = 8, title: str = "", dpi: int = 120
) -> "Figure":
    """One row per stage: the cumulative weight by rank, then the `n` strongest features. Returns a Figure."""
    if not stages:
        raise UsageError("stage_figure needs at least one stage")
    k_st = len(stages)
    fig = _new_figure((1.3 * n + 3.2, 1.75 * k_st + 0.7), dpi)
    gs = fig.add_gridspec(
        k_st, n + 2, left=0.05, right=0.99, top=1 - 0.45 / (1.75 * k_st + 0.7), bottom=0.06, hspace=0.75, wspace=0.2
    )
    before: set[int] = set()
    for row, (label, start, w) in enumerate(stages):
        w = np.asarray(w, dtype=np.float64)
        ax = fig.add_subplot(gs[row, 0:2])
        if w.sum() > 0:
            c = cumulative_weight(w, top=200)
            ax.plot(np.arange(1, c.size + 1), c, lw=1.5)
        ax.set_ylim(0, 1.02)
        ax.set_xlim(1, 200)
        ax.tick_params(labelsize=6)
        ax.set_title(f"{label}\nfrom {start:,} evaluations", fontsize=7)
        ax.set_xlabel("feature rank", fontsize=6, labelpad=1)
        strongest, _ = strongest_weakest(w, n)
        strongest = strongest[w[strongest] > 0]
        for col in range(n):
            ax = fig.add_subplot(gs[row, col + 2])
            if col >= strongest.size:
                ax.axis("off")
                continue
            k = int(strongest[col])
            _feature_panel(ax, k, n_sensors)
            ax.set_title(
                f"#{col + 1} s={k // N_ACTIONS} {'LRF'[k % N_ACTIONS]}",
                fontsize=6,
                pad=2,
                color="0.55" if k in before else "black",
            )
        before = {int(i) for i in strongest}
    if title:
        fig.suptitle(title, fontsize=9)
    return fig
