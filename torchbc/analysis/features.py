"""Reading SPIRIT weight vectors: what each feature stands for, and statistics of learned weights.

A learned BC (`i2s`, `xs`; design §7) is a weight vector over SPIRIT features,
one per (sensor state, action) pair, at index ``state * 3 + action`` (design §6).
This module decodes a feature index back into the sensors and action it stands
for (the bit layout of `torchbc.sensors`), and measures how concentrated the
weight is and how often the strongest features "go against the greedy
strategy" beside the base rate over all features with non-zero weight, so the
paper's qualitative claim about Figure 5 can be checked rather than eyeballed.
"""

from __future__ import annotations

from collections.abc import Sequence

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

# --------------------------------------------------------------------------- decoding


def _check_n_sensors(n_sensors: int) -> int:
    if (
        isinstance(n_sensors, bool)
        or not isinstance(n_sensors, (int, np.integer))
        or int(n_sensors) not in SENSOR_COUNTS
    ):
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
    the goal, design §2), but their features exist in the vector.
    """
    n_sensors = _check_n_sensors(n_sensors)
    d = N_ACTIONS * 2**n_sensors
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= int(index) < d:
        raise UsageError(
            f"feature index {index!r} is out of range; allowed: integers 0 to {d - 1} for n_sensors={n_sensors}"
        )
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
        raise UsageError(
            f"{name} contains NaN or infinite weights (at index {int(np.flatnonzero(~np.isfinite(a))[0])})"
        )
    if (a < 0).any():
        raise UsageError(
            f"{name} contains negative weights (at index {int(np.flatnonzero(a < 0)[0])}); allowed: weights >= 0"
        )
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
