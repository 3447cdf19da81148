"""pyribs archives for a `MazeTask`, and `refit`: retrain a learned BC and re-embed an archive in place.

Novelty thresholds are distances in measure space, so they depend on the
measure map's scale (a projection of SPIRIT, an autoencoder's code and random
numbers in [0, 1)^8 have unrelated scales). `calibrate_threshold` therefore sets
the threshold from the measures themselves: a fraction of the mean k-NN
distance among a sample of random controllers. `refit` keeps it consistent
when the measure space changes under the archive: see its docstring.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import KDTree

from torchbc.errors import UsageError, check_float_range, check_int_range
from torchbc.ribs.task import SPIRIT_FIELD, MazeTask

MIN_RIBS = (0, 12)
_BUILT_IN_FIELDS = ("solution", "objective", "measures", "index", "threshold")


def require_ribs() -> Any:
    """The `ribs` module (pyribs ≥ 0.12), or a UsageError that says how to install it."""
    try:
        import ribs
    except ImportError:
        raise UsageError("this needs pyribs: pip install 'torchbc[ribs]' (ribs >= 0.12)") from None
    version = tuple(int(p) for p in ribs.__version__.split(".")[:2] if p.isdigit())
    if version < MIN_RIBS:
        raise UsageError(f"pyribs {ribs.__version__} is too old; torchbc.ribs needs ribs >= 0.12")
    return ribs


def mean_knn_distance(measures: np.ndarray, k: int = 15) -> float:
    """The mean, over points, of the mean Euclidean distance to their k nearest other points.

    This is the average novelty (as ProximityArchive computes it) of the points
    against each other; 0.0 with fewer than two points.
    """
    x = np.asarray(measures, dtype=np.float64)
    if x.ndim != 2:
        raise UsageError(f"measures must be [N, dim], got shape {x.shape}")
    n = x.shape[0]
    if n < 2:
        return 0.0
    k = min(check_int_range("k", k, 1, None), n - 1)
    dist, _ = KDTree(x).query(x, k=k + 1)  # the first neighbour is the point itself
    return float(np.asarray(dist).reshape(n, -1)[:, 1:].mean())


def calibrate_threshold(
    task: MazeTask,
    sigma0: float = 1.0,
    n: int = 200,
    k: int = 15,
    fraction: float = 0.5,
    seed: int = 0,
) -> float:
    """A novelty threshold in the task's measure units: `fraction` × the mean k-NN distance of n random controllers.

    The controllers are drawn from N(0, sigma0² I) (the emitters' initial
    distribution when x0 = 0) with NumPy seed `seed`; their n evaluations are
    not counted by any search. Measuring the scale, instead of fixing a
    number, lets SPIRIT projections, autoencoder codes and random measures be
    compared with the same settings. 1e-9 if every controller behaved alike.
    """
    n = check_int_range("n", n, 2, 100_000)
    fraction = check_float_range("fraction", fraction, 0.0, None)
    rng = np.random.default_rng(seed)
    ev = task.evaluate(rng.normal(0.0, sigma0, size=(n, task.n_params)))
    return max(fraction * mean_knn_distance(ev.measures, k), 1e-9)


def novelty_archive(
    task: MazeTask, novelty_threshold: float, k_neighbors: int = 15, seed: "int | None" = None, **kwargs: Any
):
    """A `ribs.archives.ProximityArchive` for `task` (its solution and measure dimensions, the `spirit` field).

    kwargs go to ProximityArchive (e.g. `threshold_decay_rate`, `initial_capacity`).
    """
    ribs = require_ribs()
    return ribs.archives.ProximityArchive(
        solution_dim=task.n_params,
        measure_dim=task.measure_dim,
        k_neighbors=check_int_range("k_neighbors", k_neighbors, 1, None),
        novelty_threshold=check_float_range("novelty_threshold", novelty_threshold, 0.0, None),
        extra_fields=task.extra_fields,
        seed=seed,
        **kwargs,
    )


def measure_ranges(measures: np.ndarray, margin: float = 0.25) -> list[tuple[float, float]]:
    """Per-dimension (low, high) bounds of `measures` [N, dim], widened by `margin` × the span on each side."""
    x = np.asarray(measures, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise UsageError(f"measures must be a non-empty [N, dim] array, got shape {x.shape}")
    lo, hi = x.min(0), x.max(0)
    pad = np.maximum(hi - lo, 1e-6) * check_float_range("margin", margin, 0.0, None)
    return [(float(a), float(b)) for a, b in zip(lo - pad, hi + pad)]


def cvt_archive(
    task: MazeTask,
    ranges: "list[tuple[float, float]]",
    cells: int = 128,
    samples: int = 10_000,
    seed: int = 0,
    **kwargs: Any,
):
    """A `ribs.archives.CVTArchive` for `task` with `cells` centroids over `ranges` (see `measure_ranges`).

    An unbounded code (the autoencoder's) has no natural ranges: take them from
    the codes of a sample of behaviours (`measure_ranges`). Measures outside the
    ranges still land in their nearest cell. kwargs go to CVTArchive.
    """
    ribs = require_ribs()
    if len(ranges) != task.measure_dim:
        raise UsageError(f"ranges has {len(ranges)} entries; the task's measures have {task.measure_dim} dimensions")
    return ribs.archives.CVTArchive(
        solution_dim=task.n_params,
        centroids=check_int_range("cells", cells, 1, 1_000_000),
        ranges=ranges,
        samples=check_int_range("samples", samples, cells, 10_000_000),
        extra_fields=task.extra_fields,
        seed=seed,
        **kwargs,
    )


@dataclass(frozen=True)
class RefitReport:
    """What `refit` did.

    Attributes:
        entries_before, entries_after: archive sizes (equal for a ProximityArchive;
            a CVT or grid archive keeps only the best entry of a cell that several now share).
        knn_before, knn_after: mean k-NN distance among the entries in the old and the new measures.
        scale: knn_after / knn_before (1.0 if either is 0).
        threshold_before, threshold_after: the ProximityArchive's novelty threshold (None for other archives).
    """

    entries_before: int
    entries_after: int
    knn_before: float
    knn_after: float
    scale: float
    threshold_before: "float | None"
    threshold_after: "float | None"


def refit(archive: Any, task: MazeTask, k: "int | None" = None, fit: bool = True) -> RefitReport:
    """Retrain the task's learned measure map on the archive's behaviours and re-embed the archive in place.

    1. `archive.data()`: every entry, with its stored local SPIRIT vector (the `spirit` field);
    2. `task.measure_map.refit(spirit)` (e.g. a fresh autoencoder on those behaviours; skipped if `fit=False`);
    3. the new measures of every entry, `task.measure_map.from_spirit(spirit)`;
    4. `archive.clear()` and one `archive.add(...)` of every entry with its new measures.

    The distance scale. A new code has a new scale, and a ProximityArchive's
    novelty threshold is a distance: kept as it was, it would admit almost
    everything (if distances grew) or nothing (if they shrank). So the
    threshold is multiplied by the ratio of the entries' mean k-NN distances
    after and before (k: the archive's `k_neighbors`, else 15), which keeps the
    threshold at the same place relative to the archive's typical spacing. (pyribs
    has no setter for it, so this sets `ProximityArchive._novelty_threshold`.)
    Adding into an empty ProximityArchive gives every candidate a novelty equal
    to the threshold, so one batched add keeps every entry. CVT and grid
    archives keep their cells (they are built for the old code's ranges): two
    entries that now fall into one cell compete by objective.

    The map's dimension must not change (the archive's `measure_dim` is fixed).
    """
    if SPIRIT_FIELD not in archive.field_list:
        raise UsageError(f"the archive has no {SPIRIT_FIELD!r} field; build it with task.extra_fields")
    if archive.measure_dim != task.measure_dim:
        raise UsageError(f"the archive has {archive.measure_dim}-d measures; the task's map gives {task.measure_dim}")
    data = archive.data()
    n = len(data["index"])
    if n == 0:
        raise UsageError("the archive is empty: there is nothing to refit on")
    k = getattr(archive, "k_neighbors", 15) if k is None else check_int_range("k", k, 1, None)
    spirit = data[SPIRIT_FIELD]
    if fit:
        task.measure_map.refit(spirit, task.ctx)
        if task.measure_dim != archive.measure_dim:
            raise UsageError(
                f"the refitted map gives {task.measure_dim}-d measures; the archive holds {archive.measure_dim}-d"
            )
    new = task.measure_map.from_spirit(spirit, task.ctx).numpy()
    before, after = mean_knn_distance(data["measures"], k), mean_knn_distance(new, k)
    scale = after / before if before > 0 and after > 0 else 1.0
    threshold = getattr(archive, "novelty_threshold", None)
    if threshold is not None and not hasattr(archive, "_novelty_threshold"):
        raise UsageError(f"cannot rescale the novelty threshold of this {type(archive).__name__} (pyribs changed?)")
    new_threshold = None
    archive.clear()
    if threshold is not None:
        new_threshold = float(threshold) * scale
        archive._novelty_threshold = np.asarray(new_threshold, dtype=archive.dtypes["measures"])
    extra = {f: data[f] for f in data if f not in _BUILT_IN_FIELDS}
    archive.add(data["solution"], data["objective"], new, **extra)
    return RefitReport(
        entries_before=n,
        entries_after=len(archive),
        knn_before=before,
        knn_after=after,
        scale=scale,
        threshold_before=None if threshold is None else float(threshold),
        threshold_after=new_threshold,
    )
