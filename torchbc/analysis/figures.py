"""The paper's figures: 4 (cumulative proportion of weight by feature rank), 5 (the strongest
and weakest non-zero features as small egocentric pictograms) and 6 (percent of tasks
solved against evaluations, with standard errors).

The statistics behind Figures 4 and 5 live in `torchbc.analysis.features`.

Figures are drawn on their own Agg canvas, without pyplot (as in
`torchbc.maze.render`), so importing or using this module never changes
matplotlib's global backend; write them with `torchbc.maze.render.save_figure`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from torchbc.analysis.features import (
    _check_n_sensors,
    _check_positive_int,
    _check_weights,
    cumulative_weight,
    decode_feature,
    is_against_greedy,
    strongest_weakest,
)
from torchbc.errors import UsageError
from torchbc.sensors import (
    N_ACTIONS,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

ACTIONS = ("turn left", "turn right", "forward")

# Egocentric (dx, dy) of the six local sensors in bit order (torchbc.sensors.LOCAL_NAMES); the agent faces +y.
LOCAL_OFFSETS = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (0, -1))
GOAL_OFFSETS = {"front": (0.0, 2.0), "right": (2.0, 0.0), "back": (0.0, -2.0), "left": (-2.0, 0.0)}

_WALL = (0.55, 0.55, 0.57)
_TREE = (0.2, 0.6, 0.25)
_AGAINST = "#d62728"


# --------------------------------------------------------------------------- figures


def _new_figure(figsize: tuple[float, float], dpi: int) -> "Figure":
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def figure4(curves: Mapping[str, np.ndarray], top: int = 500, dpi: int = 150) -> "Figure":
    """The paper's Figure 4: cumulative proportion of weight by feature rank, one line per weight vector.

    `curves` maps a label (e.g. "i2s λ=8") to a weight vector; each is drawn
    with `cumulative_weight` over ranks 1..`top`, next to the uniform weights
    of spirit_o (rank / D, for the D features of the first vector), which is
    what a learner that concentrated nothing would give. Returns a matplotlib
    `Figure` on an Agg canvas.
    """
    top = _check_positive_int("top", top)
    if not curves:
        raise UsageError("figure4 needs at least one labelled weight vector")
    fig = _new_figure((6.4, 4.4), dpi)
    ax = fig.add_subplot(1, 1, 1)
    d_first = None
    for label, w in curves.items():
        a = _check_weights(w, name=f"weights {label!r}")
        if d_first is None:
            d_first = a.size
        c = cumulative_weight(a, top)
        ax.plot(np.arange(1, c.size + 1), c, lw=1.8, label=str(label))
    r = np.arange(1, min(top, d_first) + 1)
    ax.plot(r, r / d_first, color="black", ls="--", lw=1.2, label="spirit_o (uniform)")
    ax.set_xlim(1, top)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("feature rank")
    ax.set_ylabel("cumulative proportion of weight")
    ax.set_title(f"Cumulative proportion of weight, top {top} features", fontsize=11)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8, frameon=False)
    fig.tight_layout()
    return fig


def _feature_panel(ax, k: int, n_sensors: int) -> bool:
    """Feature k drawn in `ax`, framed in the against-greedy colour when it is one; whether it is."""
    _draw_feature(ax, k, n_sensors)
    against = is_against_greedy(k, n_sensors)
    for spine in ax.spines.values():
        spine.set_edgecolor(_AGAINST if against else "0.6")
        spine.set_linewidth(2.0 if against else 0.8)
    return against


def _draw_feature(ax: "Axes", index: int, n_sensors: int) -> None:
    """One Figure 5 pictogram of feature `index` in the agent's frame (agent at (0, 0) facing +y)."""
    from matplotlib.patches import FancyArrowPatch, Polygon, Rectangle

    f = decode_feature(index, n_sensors)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            ax.add_patch(Rectangle((dx - 0.5, dy - 0.5), 1, 1, facecolor="white", edgecolor="0.8", lw=0.6, zorder=1))
    for (dx, dy), wall, tree in zip(LOCAL_OFFSETS, f["walls"], f["trees"]):
        if wall:
            ax.add_patch(Rectangle((dx - 0.5, dy - 0.5), 1, 1, facecolor=_WALL, edgecolor="0.35", lw=0.6, zorder=2))
        if tree:  # hatched, so a tree still shows on top of a (impossible) wall in the same cell
            ax.add_patch(
                Rectangle(
                    (dx - 0.45, dy - 0.45),
                    0.9,
                    0.9,
                    facecolor=_TREE,
                    edgecolor="#0d3d14",
                    hatch="///",
                    lw=0.6,
                    alpha=0.9,
                    zorder=3,
                )
            )
    if f["goal"] is not None:
        gx, gy = GOAL_OFFSETS[f["goal"]]
        ax.plot(gx, gy, marker="*", ms=11, color="#ffc61a", mec="black", mew=0.6, zorder=4)
    ax.add_patch(
        Polygon(
            [(0.0, 0.32), (-0.24, -0.26), (0.24, -0.26)],
            closed=True,
            facecolor="#e03a1e",
            edgecolor="black",
            lw=0.6,
            zorder=5,
        )
    )
    tip = (0.0, 0.32)
    if f["action"] == 2:
        end, style = (0.0, 1.15), "arc3"
    elif f["action"] == 0:
        end, style = (-0.95, 0.05), "arc3,rad=0.55"
    else:
        end, style = (0.95, 0.05), "arc3,rad=-0.55"
    ax.add_patch(
        FancyArrowPatch(
            tip, end, connectionstyle=style, arrowstyle="-|>", mutation_scale=14, lw=2.0, color="#1f4fd1", zorder=6
        )
    )
    ax.set_xlim(-2.6, 2.6)
    ax.set_ylim(-2.6, 2.6)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def figure5(w: np.ndarray, n_sensors: int, n: int = 10, title: str = "", dpi: int = 150) -> "Figure":
    """The paper's Figure 5: the `n` strongest (top row) and `n` weakest non-zero (bottom row) features.

    Each panel shows the feature's sensor state in the agent's frame -- the
    agent a red triangle at the centre facing up, grey squares for active
    wall sensors, hatched green squares for active tree sensors, a star in the
    direction of the active goal slice -- and a blue arrow for the action
    (curved left or right for the turns, straight up for forward). Under each
    panel: the weight and, in red with a red border, whether the
    feature goes against the greedy strategy (`is_against_greedy`); above it,
    the rank, state index and action (L, R, F). Only positive weights are
    drawn; a row with fewer than `n` leaves its last panels blank. Returns a
    matplotlib `Figure` on an Agg canvas.
    """
    n_sensors = _check_n_sensors(n_sensors)
    n = _check_positive_int("n", n)
    a = _check_weights(w, n_sensors=n_sensors)
    strongest, weakest = strongest_weakest(a, n)
    strongest = strongest[a[strongest] > 0]  # a zero weight is not a "strong" feature
    fig = _new_figure((1.35 * n + 0.6, 4.0), dpi)
    gs = fig.add_gridspec(
        2, n, left=0.06, right=0.99, top=0.86 if title else 0.92, bottom=0.09, hspace=0.55, wspace=0.12
    )
    rows = (("strongest", strongest), ("weakest non-zero", weakest))
    for row, (name, idx) in enumerate(rows):
        for col in range(n):
            ax = fig.add_subplot(gs[row, col])
            if col >= idx.size:
                ax.axis("off")
                continue
            k = int(idx[col])
            against = _feature_panel(ax, k, n_sensors)
            label = f"{a[k]:.2e}" + ("\n↺ against greedy" if against else "\n")
            ax.set_xlabel(label, fontsize=7, color=_AGAINST if against else "black", labelpad=2)
            ax.set_title(f"#{col + 1}  s={k // N_ACTIONS} {'LRF'[k % N_ACTIONS]}", fontsize=6.5, pad=2)
            if col == 0:
                ax.set_ylabel(name, fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


# --------------------------------------------------------------------------- Figure 6

# One colour per method family, fixed so every panel and report reads the same way.
METHOD_COLOURS = {
    "fitness": "#7f7f7f",
    "ns_xy": "#1f77b4",
    "ns_action_history": "#9467bd",
    "ns_spirit": "#2ca02c",
    "ns_spirit_i2s": "#d62728",
    "ns_spirit_xs": "#ff7f0e",
    "ns_autoencoder": "#8c564b",
    "ns_spirit_schedule": "#17becf",  # the stepping-stone learners (docs/beyond.md)
    "ns_spirit_stepping": "#e377c2",
}


def _draw_curves(ax: "Axes", curves: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]], title: str) -> None:
    styles = ["-", "--", ":", "-."]
    seen: dict[str, int] = {}
    for label, (grid, frac, se) in curves.items():
        base = label.split("@")[0]
        k = seen.get(base, 0)
        seen[base] = k + 1
        colour = METHOD_COLOURS.get(base)
        pct, band = 100 * np.asarray(frac), 100 * np.asarray(se)
        line = ax.plot(grid, pct, lw=1.6, ls=styles[k % len(styles)], color=colour, label=label)[0]
        ax.fill_between(grid, pct - band, pct + band, color=line.get_color(), alpha=0.18, lw=0)
    ax.set_xlim(0, max(int(np.max(g)) for g, _, _ in curves.values()))
    ax.set_ylim(0, 100)
    ax.set_xlabel("evaluations")
    ax.set_ylabel("percent of test tasks solved")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)


def figure6(curves: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]], title: str, dpi: int = 150) -> "Figure":
    """The paper's Figure 6 for one target: percent solved against evaluations, ± one standard error.

    `curves` maps a method label to (evaluation grid, solved fraction, standard error).
    """
    if not curves:
        raise UsageError("figure6 needs at least one method's curve")
    fig = _new_figure((6.4, 4.6), dpi)
    ax = fig.add_subplot(1, 1, 1)
    _draw_curves(ax, curves, title)
    ax.legend(loc="upper left", fontsize=7, frameon=False)
    fig.tight_layout()
    return fig


def figure6_panels(
    panels: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]]], dpi: int = 150
) -> "Figure":
    """All targets side by side (two rows of three, like the paper's Figure 6); one shared legend."""
    if not panels:
        raise UsageError("figure6_panels needs at least one target")
    n = len(panels)
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig = _new_figure((4.4 * cols, 3.6 * rows + 0.8), dpi)
    handles: dict[str, object] = {}
    for i, (target, curves) in enumerate(panels.items()):
        ax = fig.add_subplot(rows, cols, i + 1)
        _draw_curves(ax, curves, target)
        for h, l in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(l, h)
    fig.legend(
        list(handles.values()),
        list(handles.keys()),
        loc="lower center",
        ncol=min(5, len(handles)),
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0.08 if rows > 1 else 0.14, 1, 1))
    return fig
