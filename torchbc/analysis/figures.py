"""Pictures and statistics of learned SPIRIT weight vectors (paper's Figures 4 and 5).

A learned BC (`i2s`, `xs`; SPEC §6) is a weight vector over SPIRIT features,
one per (sensor state, action) pair, at index ``state * 3 + action`` (SPEC §5).
This module

- decodes a feature index back into the sensors and action it stands for
  (bit layout of SPEC §2), so that features can be drawn and reasoned about;
- draws the paper's Figure 4 (cumulative proportion of weight by feature
  rank) and Figure 5 (the strongest and weakest non-zero features as small
  egocentric pictograms);
- measures how often the strongest features "go against the greedy
  strategy", and compares that with the base rate over all features with
  non-zero weight, so the paper's qualitative claim about Figure 5 can be
  checked rather than eyeballed.

Figures are drawn on their own Agg canvas, without pyplot (as in
`torchbc.maze.render`), so importing or using this module never changes
matplotlib's global backend; write them with `torchbc.maze.render.save_figure`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

from torchbc.errors import UsageError
from torchbc.sensors import (
    FRONT,
    GOAL_BIT0,
    GOAL_NAMES,
    N_ACTIONS,
    N_TREE_SENSORS,
    N_WALL_SENSORS,
    SENSOR_COUNTS,
    TREE_BIT0,
    WALL_BIT0,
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


# --------------------------------------------------------------------------- decoding


def _check_n_sensors(n_sensors: int) -> int:
    if isinstance(n_sensors, bool) or not isinstance(n_sensors, (int, np.integer)) or int(n_sensors) not in SENSOR_COUNTS:
        raise UsageError(f"n_sensors={n_sensors!r} is not supported; allowed: 10 (no trees) or 16 (forest domains)")
    return int(n_sensors)


def n_features(n_sensors: int) -> int:
    """Number of SPIRIT features, ``3 * 2**n_sensors``, for a sensor count of 10 or 16."""
    return N_ACTIONS * 2 ** _check_n_sensors(n_sensors)


def decode_feature(index: int, n_sensors: int) -> dict:
    """The sensor state and action that SPIRIT feature `index` stands for.

    Returns ``{"state", "action", "walls", "goal", "trees"}``: the state index,
    the action (0 turn left, 1 turn right, 2 forward), the six wall bits and
    the six tree bits as tuples of bools in the order left, front-left, front,
    front-right, right, back (trees all False when ``n_sensors == 10``), and the
    goal slice ("front", "right", "back" or "left"), or None when no or several
    goal bits are set -- such states cannot occur (exactly one slice fires off
    the goal, SPEC §2), but their features exist in the vector.
    """
    n_sensors = _check_n_sensors(n_sensors)
    d = N_ACTIONS * 2**n_sensors
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= int(index) < d:
        raise UsageError(f"feature index {index!r} is out of range; allowed: integers 0 to {d - 1} for n_sensors={n_sensors}")
    index = int(index)
    state, action = divmod(index, N_ACTIONS)
    bit = lambda i: bool((state >> i) & 1)  # noqa: E731
    walls = tuple(bit(WALL_BIT0 + i) for i in range(N_WALL_SENSORS))
    goals = [name for i, name in enumerate(GOAL_NAMES) if bit(GOAL_BIT0 + i)]
    trees = tuple(bit(TREE_BIT0 + i) for i in range(N_TREE_SENSORS)) if n_sensors > TREE_BIT0 else (False,) * 6
    return {
        "state": state,
        "action": action,
        "walls": walls,
        "goal": goals[0] if len(goals) == 1 else None,
        "trees": trees,
    }


# --------------------------------------------------------------------------- greedy strategy


def greedy_actions(feature: dict) -> set[int]:
    """The action(s) a greedy goal-seeker takes in `feature`'s sensor state.

    Our operational reading of the paper's "go against the greedy strategy"
    (§4.3, Figure 5), which the paper does not define: a greedy agent only
    looks at the goal slice and the cell in front of it.

    - goal in front and the front cell free (no wall, no tree): forward {2};
    - goal in front but the front cell blocked: either turn {0, 1};
    - goal to the left: turn left {0}; to the right: turn right {1};
    - goal behind: either turn {0, 1}.

    States with no (or several) goal bits cannot occur and have no greedy
    action: the empty set.
    """
    goal = feature["goal"]
    if goal == "front":
        blocked = feature["walls"][FRONT] or feature["trees"][FRONT]
        return {0, 1} if blocked else {2}
    if goal == "left":
        return {0}
    if goal == "right":
        return {1}
    if goal == "back":
        return {0, 1}
    return set()


def is_against_greedy(index: int, n_sensors: int) -> bool:
    """Whether feature `index`'s action is not one the greedy goal-seeker takes (see `greedy_actions`).

    Features of states that cannot occur (no single goal bit) have no greedy
    action and count as False, so they never inflate the statistic.
    """
    f = decode_feature(index, n_sensors)
    greedy = greedy_actions(f)
    return bool(greedy) and f["action"] not in greedy


def against_greedy_mask(n_sensors: int) -> np.ndarray:
    """bool [3 * 2**n_sensors]: `is_against_greedy` for every feature at once (vectorised)."""
    n_sensors = _check_n_sensors(n_sensors)
    states = np.arange(2**n_sensors, dtype=np.int64)
    bits = ((states[:, None] >> np.arange(n_sensors)) & 1).astype(bool)
    goal = bits[:, GOAL_BIT0 : GOAL_BIT0 + 4]
    defined = goal.sum(axis=1) == 1
    blocked = bits[:, WALL_BIT0 + FRONT] | (bits[:, TREE_BIT0 + FRONT] if n_sensors > TREE_BIT0 else False)
    g_front, g_right, g_back, g_left = (goal[:, i] & defined for i in range(4))
    greedy = np.zeros((len(states), N_ACTIONS), dtype=bool)
    greedy[:, 0] = g_left | g_back | (g_front & blocked)
    greedy[:, 1] = g_right | g_back | (g_front & blocked)
    greedy[:, 2] = g_front & ~blocked
    return (~greedy & defined[:, None]).reshape(-1)


# --------------------------------------------------------------------------- weight vectors


def _check_weights(w: np.ndarray, name: str = "w", n_sensors: "int | None" = None) -> np.ndarray:
    a = np.asarray(w, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise UsageError(f"{name} must be a non-empty 1-D weight vector, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise UsageError(f"{name} contains NaN or infinite weights (at index {int(np.flatnonzero(~np.isfinite(a))[0])})")
    if (a < 0).any():
        raise UsageError(f"{name} contains negative weights (at index {int(np.flatnonzero(a < 0)[0])}); allowed: weights >= 0")
    if n_sensors is not None and a.size != n_features(n_sensors):
        raise UsageError(f"{name} has {a.size} weights; n_sensors={n_sensors} needs {n_features(n_sensors)}")
    return a


def _check_positive_int(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise UsageError(f"{name}={value!r} must be a positive integer")
    return int(value)


def cumulative_weight(w: np.ndarray, top: int = 500) -> np.ndarray:
    """Cumulative proportion of total weight held by the top-ranked features (Figure 4's curve).

    Sorts the weights in descending order and returns the running sum divided
    by the total, for the first `top` ranks (fewer if `w` has fewer features):
    entry r - 1 is the share of weight held by the r strongest features. A
    vector with NaN, infinite or negative entries, or with no weight at all,
    has no such curve and raises `UsageError`.
    """
    top = _check_positive_int("top", top)
    a = _check_weights(w)
    total = a.sum()
    if total <= 0:
        raise UsageError("w has no weight (all zeros); a cumulative proportion needs a positive total")
    s = np.sort(a)[::-1][:top]
    return np.minimum(np.cumsum(s) / total, 1.0)


def strongest_weakest(w: np.ndarray, n: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the `n` largest weights (descending) and the `n` smallest non-zero ones (ascending).

    Zero weights are features the learner switched off (never-visited states
    give 0), so the "weakest" list, like the paper's Figure 5, only considers
    strictly positive weights. Ties go to the lower index (stable sort), so
    the answer is deterministic. Either array is shorter when there are too
    few features (the strongest list may contain zeros when fewer than `n`
    weights are positive).
    """
    n = _check_positive_int("n", n)
    a = _check_weights(w)
    strongest = np.argsort(-a, kind="stable")[:n]
    pos = np.flatnonzero(a > 0)
    weakest = pos[np.argsort(a[pos], kind="stable")][:n]
    return strongest.astype(np.int64), weakest.astype(np.int64)


def against_greedy_stats(w: np.ndarray, n_sensors: int, ranks: Sequence[int] = (10, 50, 100)) -> dict:
    """How often strongly weighted features go against the greedy strategy, next to the base rate.

    The paper says most of the strongest features "go against the greedy
    strategy"; whether that means anything depends on how common such
    features are in the first place. Returns a dict with, for each r in
    `ranks`, ``"top_{r}"``: the fraction of the r strongest positive-weight
    features that are against greedy (`is_against_greedy`); ``"base_rate"``:
    the fraction among all features with w > 0; ``"weakest_10"``: the
    fraction among the 10 weakest non-zero features; and ``"n_positive"``,
    the number of features with w > 0. A top-r list holds only positive
    weights, so it is shorter than r when fewer are positive.
    """
    a = _check_weights(w, n_sensors=n_sensors)
    pos = np.flatnonzero(a > 0)
    if pos.size == 0:
        raise UsageError("w has no weight (all zeros); against-greedy fractions need positive weights")
    mask = against_greedy_mask(n_sensors)
    order = pos[np.argsort(-a[pos], kind="stable")]
    out: dict = {}
    for r in ranks:
        r = _check_positive_int("rank", r)
        out[f"top_{r}"] = float(mask[order[:r]].mean())
    out["base_rate"] = float(mask[pos].mean())
    _, weakest = strongest_weakest(a, 10)
    out["weakest_10"] = float(mask[weakest].mean())
    out["n_positive"] = int(pos.size)
    return out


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
                Rectangle((dx - 0.45, dy - 0.45), 0.9, 0.9, facecolor=_TREE, edgecolor="#0d3d14", hatch="///", lw=0.6,
                          alpha=0.9, zorder=3)
            )
    if f["goal"] is not None:
        gx, gy = GOAL_OFFSETS[f["goal"]]
        ax.plot(gx, gy, marker="*", ms=11, color="#ffc61a", mec="black", mew=0.6, zorder=4)
    ax.add_patch(Polygon([(0.0, 0.32), (-0.24, -0.26), (0.24, -0.26)], closed=True, facecolor="#e03a1e",
                         edgecolor="black", lw=0.6, zorder=5))
    tip = (0.0, 0.32)
    if f["action"] == 2:
        end, style = (0.0, 1.15), "arc3"
    elif f["action"] == 0:
        end, style = (-0.95, 0.05), "arc3,rad=0.55"
    else:
        end, style = (0.95, 0.05), "arc3,rad=-0.55"
    ax.add_patch(FancyArrowPatch(tip, end, connectionstyle=style, arrowstyle="-|>", mutation_scale=14, lw=2.0,
                                 color="#1f4fd1", zorder=6))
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
    gs = fig.add_gridspec(2, n, left=0.06, right=0.99, top=0.86 if title else 0.92, bottom=0.09, hspace=0.55,
                          wspace=0.12)
    rows = (("strongest", strongest), ("weakest non-zero", weakest))
    for row, (name, idx) in enumerate(rows):
        for col in range(n):
            ax = fig.add_subplot(gs[row, col])
            if col >= idx.size:
                ax.axis("off")
                continue
            k = int(idx[col])
            _draw_feature(ax, k, n_sensors)
            against = is_against_greedy(k, n_sensors)
            for spine in ax.spines.values():
                spine.set_edgecolor(_AGAINST if against else "0.6")
                spine.set_linewidth(2.0 if against else 0.8)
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


def figure6_panels(panels: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]]], dpi: int = 150) -> "Figure":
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
    fig.legend(list(handles.values()), list(handles.keys()), loc="lower center", ncol=min(5, len(handles)), fontsize=8,
               frameon=False)
    fig.tight_layout(rect=(0, 0.08 if rows > 1 else 0.14, 1, 1))
    return fig
