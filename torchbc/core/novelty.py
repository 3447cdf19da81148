"""k-nearest-neighbour novelty and the novelty archive (design §5), batched over runs.

Every tensor has the run dimension first: R independent searches, each with its
own population `[R, P, D]` and its own archive rows `[R, cap, D]` (padded; the
first `size[r]` rows of run r are its archive). Nothing here draws random
numbers: `Archive.add` is given uniforms by its caller, who owns the generator,
so a run's archive never depends on which other runs share the batch.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from torchbc import kernels
from torchbc.errors import UsageError, check_float_range, check_int_range

Distance = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""[R, n, D], [R, m, D] -> [R, n, m]: pairwise distances within each run (a BC's `distance`)."""

DEFAULT_K = 15
DEFAULT_P_ADD = 0.01
DEFAULT_MAX_SIZE = 1000


def _check_features(name: str, x: torch.Tensor, n_runs: int | None = None, dim: int | None = None) -> None:
    if x.ndim != 3:
        raise UsageError(f"{name} must be [R, n, D], got shape {tuple(x.shape)}")
    if n_runs is not None and x.shape[0] != n_runs:
        raise UsageError(f"{name} has {x.shape[0]} runs, expected {n_runs}")
    if dim is not None and x.shape[2] != dim:
        raise UsageError(f"{name} has {x.shape[2]} features, expected {dim}")


def knn_novelty(
    pop: torch.Tensor,
    archive: torch.Tensor,
    archive_size: torch.Tensor,
    k: int,
    distance: Distance,
) -> torch.Tensor:
    """Mean distance of each individual to its k nearest neighbours (design §5).

    pop: [R, P, D], the current population of each run.
    archive: [R, A, D], each run's archive rows; only the first archive_size[r]
        rows of run r count (the rest is padding and is ignored).
    archive_size: int64 [R].
    k: neighbours to average over (≥ 1); an individual with fewer than k
        neighbours (the rest of its population plus its run's archive) averages
        over those it has, and one with none gets 0.
    distance: a BC's pairwise distance function.

    Returns float32 [R, P]. Brute force: all distances, the individual itself and
    padding rows excluded, then the k smallest. On the CPU (kernels.knn) the k smallest
    are summed in ascending order of distance, sequentially in float32 from +0.0, and
    divided by their count (design §5.2); a NaN distance is never among them, and an
    infinite one is not counted. On other devices the same in eager torch (topk and
    torch.sum, whose order may differ in the last bits).
    """
    check_int_range("k", k, 1)
    _check_features("pop", pop)
    n_runs, p, dim = pop.shape
    _check_features("archive", archive, n_runs, dim)
    if archive_size.shape != (n_runs,):
        raise UsageError(f"archive_size must be [R] = [{n_runs}], got shape {tuple(archive_size.shape)}")
    inf = torch.tensor(float("inf"), device=pop.device)

    d = distance(pop, pop).to(torch.float32)
    if d.shape != (n_runs, p, p):
        raise UsageError(f"distance returned shape {tuple(d.shape)}, expected {(n_runs, p, p)}")
    a_used = min(archive.shape[1], int(archive_size.max())) if n_runs else 0
    d_arc = distance(pop, archive[:, :a_used]).to(torch.float32) if a_used > 0 else None
    kk = min(k, p + a_used)
    if kk == 0:
        return torch.zeros(n_runs, p, dtype=torch.float32, device=pop.device)
    if d.device.type == "cpu":  # one compiled pass
        out = np.empty((n_runs, p), np.float32)
        arc = d_arc.contiguous().numpy() if d_arc is not None else np.zeros((n_runs, p, 0), np.float32)
        sizes = archive_size.to(torch.int64).contiguous().numpy()
        kernels.knn(d.contiguous().numpy(), arc, sizes, kk, out)
        return torch.from_numpy(out)
    d = d.masked_fill(torch.eye(p, dtype=torch.bool, device=pop.device), inf)
    if d_arc is not None:
        pad = torch.arange(a_used, device=pop.device)[None, :] >= archive_size.to(pop.device)[:, None]
        d = torch.cat([d, d_arc.masked_fill(pad[:, None, :], inf)], dim=2)
    near = d.topk(kk, dim=2, largest=False).values
    real = torch.isfinite(near)
    total = torch.where(real, near, torch.zeros_like(near)).sum(2)
    return total / real.sum(2).clamp_min(1).to(torch.float32)


class Archive:
    """Each run's novelty archive, kept as padded tensors; `add` updates it in place.

    Attributes:
        features: [R, cap, D]; run r's archive is features[r, :size[r]], the
            rest is padding. `cap` grows in chunks as runs fill up, never past
            `max_size`.
        size: int64 [R].
        max_size: the most members a run's archive holds (design §5: 1,000).
        chunk: the capacity grows to a multiple of this (at least doubling).
        added: what the last `add` did, (candidate, slot), int64 [R, L] each: run r's l-th
            addition wrote its candidate `candidate[r, l]` into row `slot[r, l]` (an append when
            the slot is the size it had, a replacement otherwise); `candidate[r, l] == P` marks
            no l-th addition. None before the first `add` (and in `select`/`extend` copies).
    """

    added: "tuple[torch.Tensor, torch.Tensor] | None" = None

    def __init__(
        self,
        n_runs: int,
        dim: int,
        max_size: int = DEFAULT_MAX_SIZE,
        chunk: int = 64,
        device: "str | torch.device | None" = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        check_int_range("n_runs", n_runs, 1)
        check_int_range("dim", dim, 0)
        check_int_range("max_size", max_size, 1)
        check_int_range("chunk", chunk, 1)
        self.max_size = max_size
        self.chunk = chunk
        self.features = torch.zeros(n_runs, 0, dim, dtype=dtype, device=device)
        self.size = torch.zeros(n_runs, dtype=torch.int64, device=device)

    @property
    def n_runs(self) -> int:
        return self.features.shape[0]

    @property
    def dim(self) -> int:
        return self.features.shape[2]

    @property
    def capacity(self) -> int:
        return self.features.shape[1]

    def select(self, idx: torch.Tensor) -> "Archive":
        """A new archive holding only runs `idx` (int64 [R']), in that order."""
        out = Archive.__new__(Archive)
        out.max_size, out.chunk = self.max_size, self.chunk
        out.features, out.size = self.features[idx], self.size[idx]
        return out

    def extend(self, n: int) -> "Archive":
        """A new archive with `n` more runs, empty, after the present ones."""
        out = self.select(torch.arange(self.n_runs, device=self.features.device))
        out.features = torch.cat([self.features, self.features.new_zeros(n, self.capacity, self.dim)])
        out.size = torch.cat([self.size, self.size.new_zeros(n)])
        return out

    def members(self, run: int) -> torch.Tensor:
        """[size[run], D]: the archive of one run."""
        return self.features[run, : int(self.size[run])]

    def novelty(self, pop: torch.Tensor, k: int, distance: Distance) -> torch.Tensor:
        """[R, P]: `knn_novelty` of `pop` [R, P, D] against this archive."""
        return knn_novelty(pop, self.features, self.size, k, distance)

    def _grow(self, need: int) -> None:
        need = min(need, self.max_size)
        if need <= self.capacity:
            return
        cap = -(-need // self.chunk) * self.chunk
        cap = min(self.max_size, max(cap, 2 * self.capacity))
        grown = self.features.new_zeros(self.n_runs, cap, self.dim)
        grown[:, : self.capacity] = self.features
        self.features = grown

    def add(
        self,
        candidates: torch.Tensor,
        u_add: torch.Tensor,
        u_slot: torch.Tensor,
        p_add: float = DEFAULT_P_ADD,
    ) -> "Archive":
        """Offer each run's candidates to its archive, in order (design §5); returns self.

        candidates: [R, P, D], e.g. the features of a run's evaluated individuals.
        u_add: [R, P] uniforms in [0, 1): candidate (r, i) is added iff u_add < p_add.
        u_slot: [R, P] uniforms in [0, 1): when run r's archive is full, an added
            candidate replaces member floor(u_slot · max_size).
        p_add: probability of adding each candidate, in [0, 1].

        What was added, and where, is kept in `added` (for observers such as the diagnostics).

        Additions are applied in candidate order, so a run that fills up part-way
        through a batch appends first and replaces afterwards, exactly as one at a
        time. The loop runs over the i-th addition of every run at once, so it
        takes as many steps as the largest number of additions in one run.
        """
        check_float_range("p_add", p_add, 0.0, 1.0)
        _check_features("candidates", candidates, self.n_runs, self.dim)
        n_runs, p, _ = candidates.shape
        for name, u in (("u_add", u_add), ("u_slot", u_slot)):
            if u.shape != (n_runs, p):
                raise UsageError(f"{name} must be [R, P] = [{n_runs}, {p}], got shape {tuple(u.shape)}")
        dev = self.features.device
        adds = u_add.to(dev) < p_add
        n_add = adds.sum(1)
        levels = int(n_add.max()) if p else 0
        if levels == 0:
            none = torch.zeros(n_runs, 0, dtype=torch.int64, device=dev)
            self.added = (none, none)
            return self
        self._grow(int((self.size + n_add).max()))
        cand = candidates.to(device=dev, dtype=self.features.dtype)
        pos = torch.arange(p, device=dev).expand(n_runs, p)
        order = torch.where(adds, pos, p).sort(dim=1).values[:, :levels]  # [R, L]; p = no addition
        rand_slot = (u_slot.to(dev) * self.max_size).floor().to(torch.int64).clamp_(0, self.max_size - 1)
        runs = torch.arange(n_runs, device=dev)
        size = self.size.clone()
        slots = []
        for i in range(levels):
            c = order[:, i]
            active = c < p
            c = c.clamp_max(p - 1)
            slot = torch.where(size >= self.max_size, rand_slot[runs, c], size).clamp_max_(self.capacity - 1)
            # inactive runs write their current row back, so nothing syncs on `active`
            new = torch.where(active[:, None], cand[runs, c], self.features[runs, slot])
            self.features[runs, slot] = new
            slots.append(slot)
            size = torch.where(active, (size + 1).clamp_max(self.max_size), size)
        self.size = size
        self.added = (order, torch.stack(slots, 1))
        return self
