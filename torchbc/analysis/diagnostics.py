"""BC diagnostics (design §12): measures of whether a BC is any good, from the populations a search sees.

Everything here is a pure function of tensors, batched over runs (R runs of P
individuals), with no randomness: the search driver that feeds them is
`torchbc.experiment.diagnose`. The ground truth a BC is judged against is where
an individual ends: its final cell (and pose). The measures:

- coverage: distinct final cells (and poses: cell and heading) reached by the
  evaluated individuals, and by the novelty archive;
- neighbourhood preservation: of an individual's k nearest neighbours in the BC,
  the fraction that are also among its k nearest in final position (ties in the
  ground truth, common where agents end in the same cell, count as near: a
  neighbour is near if it is no farther than the k-th nearest), beside what a
  random choice of k neighbours would score;
- novelty ↔ progress: Spearman's rank correlation, within a population, between
  novelty and fitness (minus the distance to the goal);
- archive uniformity: the coefficient of variation of the archive members'
  nearest-neighbour distances in the BC (0: evenly spread; scale-free, so BCs
  with different units compare);
- drift: how much an updated BC reorders the neighbours of a fixed set of
  behaviours (the same preservation measure, between the BC before and after).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

# Cells are coded as one int64: (x + _OFF) * _SPAN + (y + _OFF), for |x|, |y| < _OFF.
_OFF = 1 << 20
_SPAN = 1 << 21


def cell_codes(xy: torch.Tensor, heading: "torch.Tensor | None" = None) -> torch.Tensor:
    """int64 [...]: one code per cell (x, y) of xy [..., 2], or per pose if `heading` [...] (0-3) is given."""
    xy = xy.to(torch.int64)
    code = (xy[..., 0] + _OFF) * _SPAN + (xy[..., 1] + _OFF)
    return code if heading is None else code * 4 + heading.to(torch.int64)


def cell_of_code(code: "np.ndarray | torch.Tensor") -> np.ndarray:
    """int64 [n, 2]: the cells of cell codes (not pose codes)."""
    c = np.asarray(code, dtype=np.int64)
    return np.stack([c // _SPAN - _OFF, c % _SPAN - _OFF], axis=-1)


class DistinctSet:
    """Distinct int64 codes seen per owner (owners are small ints), as one sorted tensor.

    `add(owner, codes)` with owner int64 [n] and codes int64 [n]; `count(owners)`
    gives how many distinct codes each owner has.
    """

    def __init__(self) -> None:
        self.pairs = torch.zeros(0, 2, dtype=torch.int64)

    def add(self, owner: torch.Tensor, codes: torch.Tensor) -> None:
        new = torch.stack([owner.reshape(-1).cpu(), codes.reshape(-1).cpu()], 1)
        self.pairs = torch.unique(torch.cat([self.pairs, new]), dim=0)

    def count(self, owners: Sequence[int]) -> list[int]:
        if not len(owners):
            return []
        n = torch.bincount(self.pairs[:, 0], minlength=max(owners) + 1) if self.pairs.numel() else None
        return [int(n[o]) if n is not None and o < n.numel() else 0 for o in owners]

    def codes(self, owner: int) -> torch.Tensor:
        return self.pairs[self.pairs[:, 0] == owner, 1]


def neighbourhood_preservation(d_bc: torch.Tensor, d_true: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(score, chance), float64 [R] each: mean over individuals of the fraction of their k nearest
    neighbours in the BC (d_bc [R, P, P]) that are near in the ground truth (d_true [R, P, P]).

    "Near": no farther in the ground truth than the individual's k-th nearest
    there (so ground-truth ties never count against a BC). The BC's k nearest are
    taken in index order on ties. `chance`: the score of k neighbours drawn at
    random, i.e. the fraction of the others that are near. Individuals are never
    their own neighbours; k is capped at P − 1 (P < 2: nothing to measure, NaN).
    """
    r, p, _ = d_bc.shape
    kk = min(k, p - 1)
    if kk < 1:
        nan = torch.full((r,), float("nan"), dtype=torch.float64)
        return nan, nan
    eye = torch.eye(p, dtype=torch.bool, device=d_bc.device)
    inf = float("inf")
    db = d_bc.to(torch.float64).masked_fill(eye, inf)
    dt = d_true.to(torch.float64).masked_fill(eye, inf)
    radius = dt.sort(dim=2).values[:, :, kk - 1 : kk]  # [R, P, 1]
    near = (dt <= radius) & ~eye  # [R, P, P]
    order = torch.sort(db, dim=2, stable=True).indices[:, :, :kk]
    hits = near.gather(2, order).to(torch.float64).sum(2) / kk
    chance = near.to(torch.float64).sum(2) / (p - 1)
    return hits.mean(1).cpu(), chance.mean(1).cpu()


def average_ranks(x: torch.Tensor) -> torch.Tensor:
    """float64 [R, P]: the 1-based rank of each value within its row, ties given their average rank."""
    x = x.to(torch.float64)
    less = (x[:, None, :] < x[:, :, None]).sum(2)
    equal = (x[:, None, :] == x[:, :, None]).sum(2)
    return less.to(torch.float64) + (equal.to(torch.float64) + 1) / 2


def spearman_rows(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """float64 [R]: Spearman's rank correlation of a[r] and b[r] ([R, P] each); NaN where either is
    constant or holds a NaN."""
    bad = torch.isnan(a.to(torch.float64)).any(1) | torch.isnan(b.to(torch.float64)).any(1)
    ra, rb = average_ranks(a), average_ranks(b)
    ra = ra - ra.mean(1, keepdim=True)
    rb = rb - rb.mean(1, keepdim=True)
    den = (ra.square().sum(1) * rb.square().sum(1)).sqrt()
    num = (ra * rb).sum(1)
    ok = (den > 0) & ~bad.to(den.device)
    return torch.where(ok, num / den.clamp_min(1e-300), torch.full_like(num, float("nan"))).cpu()


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rank correlation of two sequences (average ranks on ties); NaN if one is constant or n < 2."""
    if len(a) != len(b) or len(a) < 2:
        return float("nan")
    t = torch.tensor([list(a), list(b)], dtype=torch.float64)
    return float(spearman_rows(t[:1], t[1:])[0])


def uniformity_cv(d: torch.Tensor) -> float:
    """Coefficient of variation (std / mean) of each member's nearest-neighbour distance, from the
    members' pairwise distances d [A, A]; NaN for fewer than 3 members or all distances 0."""
    a = d.shape[0]
    if a < 3:
        return float("nan")
    nn = d.to(torch.float64).masked_fill(torch.eye(a, dtype=torch.bool, device=d.device), float("inf")).min(1).values
    mean = float(nn.mean())
    return float(nn.std(unbiased=False)) / mean if mean > 0 else float("nan")


def mean_se(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, standard error, n) of the finite values; NaNs for none."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    se = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else float("nan")
    return float(v.mean()), se, int(v.size)


# ----------------------------------------------------------------------------- ranking against a reference


def mean_rho_test(pairs_by_target: list[list[tuple[float, float]]], n_perm: int = 20_000, seed: int = 0) -> dict:
    """The mean over targets of Spearman's rho and its two-sided permutation p-value.

    pairs_by_target: per target, (diagnostic, reference) of each method. Under the
    null the reference ranking is unrelated to the diagnostic: each target's
    reference values are shuffled among its methods, independently per target,
    `n_perm` times (a fixed seed: the same p-value every time).
    """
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


def metric_pairs(methods: dict, reference: dict[str, float], metric: str) -> list[tuple[float, float]]:
    labels = [m for m in methods if methods[m]["method"] != "fitness" and m in reference]
    pairs = [(methods[label][metric]["mean"], reference[label]) for label in labels]
    return [(a, b) for a, b in pairs if a is not None]


def rank_correlations(methods: dict, reference: dict[str, float], metrics: "tuple[str, ...]") -> dict:
    """{metric: {"rho": Spearman over the BC methods, "n": methods}} of each diagnostic against the reference."""
    out = {}
    for m in metrics:
        pairs = metric_pairs(methods, reference, m)
        rho = spearman([a for a, _ in pairs], [b for _, b in pairs]) if len(pairs) >= 3 else float("nan")
        out[m] = {"rho": None if not math.isfinite(rho) else float(rho), "n": len(pairs)}
    return out
