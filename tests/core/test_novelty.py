"""kNN novelty and the archive (torchbc.core.novelty) against scikit-learn and a one-at-a-time reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.neighbors import NearestNeighbors

from torchbc.core.bcs import pairwise_euclidean, pairwise_hamming
from torchbc.core.novelty import Archive, knn_novelty
from torchbc.errors import UsageError

# --------------------------------------------------------------------------- knn novelty


def sklearn_novelty(pop: np.ndarray, archive: np.ndarray, size: np.ndarray, k: int, metric: str = "euclidean"):
    """Per run: fit on population ∪ valid archive, neighbours of each population member, itself excluded."""
    r, p, dim = pop.shape
    out = np.zeros((r, p))
    for q in range(r):
        x = np.concatenate([pop[q], archive[q, : size[q]]]).astype(np.float64)
        n = min(k, len(x) - 1)
        if n == 0:
            continue
        nn = NearestNeighbors(n_neighbors=n, metric=metric).fit(x)
        dist, _ = nn.kneighbors()  # without X: each fitted point's neighbours, excluding itself
        if metric == "hamming":
            dist = dist * dim
        out[q] = dist[:p].mean(1)
    return out


def random_case(r: int, p: int, cap: int, dim: int, seed: int, garbage: float = 1e3):
    g = torch.Generator().manual_seed(seed)
    pop = torch.randn(r, p, dim, generator=g)
    archive = torch.randn(r, cap, dim, generator=g)
    size = torch.randint(0, cap + 1, (r,), generator=g)
    size[0] = 0
    size[-1] = cap
    pad = torch.arange(cap)[None, :] >= size[:, None]
    archive[pad] = garbage  # padding rows must be ignored
    return pop, archive, size


@pytest.mark.parametrize(
    "r,p,cap,dim,k",
    [
        (1, 10, 0, 2, 3),
        (3, 20, 15, 2, 15),
        (4, 12, 30, 25, 5),
        (2, 5, 3, 40, 15),  # fewer than k neighbours
        (5, 30, 50, 3, 1),
        (2, 1, 4, 2, 2),  # a population of one
    ],
)
def test_knn_novelty_matches_sklearn(r: int, p: int, cap: int, dim: int, k: int) -> None:
    pop, archive, size = random_case(r, p, cap, dim, seed=r * 100 + p)
    got = knn_novelty(pop, archive, size, k, pairwise_euclidean)
    assert got.shape == (r, p) and got.dtype == torch.float32
    want = sklearn_novelty(pop.numpy(), archive.numpy(), size.numpy(), k)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-5)


def test_knn_novelty_with_hamming_distance() -> None:
    g = torch.Generator().manual_seed(7)
    pop = torch.randint(0, 4, (3, 15, 12), generator=g).float()
    archive = torch.randint(0, 4, (3, 10, 12), generator=g).float()
    size = torch.tensor([0, 4, 10])
    got = knn_novelty(pop, archive, size, 6, pairwise_hamming)
    want = sklearn_novelty(pop.numpy(), archive.numpy(), size.numpy(), 6, metric="hamming")
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-6, atol=1e-5)


def test_knn_novelty_alone_is_zero_and_nan_padding_is_ignored() -> None:
    pop = torch.zeros(2, 1, 3)
    archive = torch.full((2, 4, 3), float("nan"))
    archive[1, 0] = 2.0
    got = knn_novelty(pop, archive, torch.tensor([0, 1]), 15, pairwise_euclidean)
    torch.testing.assert_close(got, torch.tensor([[0.0], [12.0**0.5]]))


def test_knn_novelty_rejects_bad_arguments() -> None:
    pop, archive, size = random_case(2, 4, 3, 2, seed=0)
    with pytest.raises(UsageError, match=r"k=0 is out of range; allowed: 1 to inf"):
        knn_novelty(pop, archive, size, 0, pairwise_euclidean)
    with pytest.raises(UsageError, match="archive has 3 features, expected 2"):
        knn_novelty(pop, torch.zeros(2, 3, 3), size, 3, pairwise_euclidean)
    with pytest.raises(UsageError, match="archive_size"):
        knn_novelty(pop, archive, size[:1], 3, pairwise_euclidean)


# --------------------------------------------------------------------------- archive


class RefArchive:
    """One run's archive, one candidate at a time, as design §5 reads."""

    def __init__(self, max_size: int) -> None:
        self.max_size = max_size
        self.rows: list[np.ndarray] = []

    def add(self, cands: np.ndarray, u_add: np.ndarray, u_slot: np.ndarray, p_add: float) -> None:
        for c, ua, us in zip(cands, u_add, u_slot):
            if ua < p_add:
                if len(self.rows) < self.max_size:
                    self.rows.append(c.copy())
                else:
                    self.rows[int(np.floor(us * self.max_size))] = c.copy()


def draws(seed: int, gens: int, p: int, dim: int):
    """One run's candidates and uniforms for `gens` generations, from the run's own generator."""
    g = torch.Generator().manual_seed(seed)
    return [
        (torch.randn(p, dim, generator=g), torch.rand(p, generator=g), torch.rand(p, generator=g)) for _ in range(gens)
    ]


def run_batch(seeds: list[int], gens: int, p: int, dim: int, max_size: int, p_add: float, chunk: int = 4) -> Archive:
    per_run = [draws(s, gens, p, dim) for s in seeds]
    arc = Archive(len(seeds), dim, max_size=max_size, chunk=chunk)
    for t in range(gens):
        cands, u_add, u_slot = (torch.stack([per_run[r][t][i] for r in range(len(seeds))]) for i in range(3))
        arc.add(cands, u_add, u_slot, p_add=p_add)
        assert arc.capacity <= max_size
    return arc


@settings(max_examples=25, deadline=None)
@given(
    n_runs=st.integers(1, 4),
    gens=st.integers(1, 6),
    p=st.integers(1, 12),
    max_size=st.integers(1, 9),
    p_add=st.sampled_from([0.0, 0.2, 0.5, 1.0]),
    seed=st.integers(0, 10**6),
)
def test_archive_matches_one_at_a_time_reference(n_runs, gens, p, max_size, p_add, seed) -> None:
    seeds = [seed + r for r in range(n_runs)]
    arc = run_batch(seeds, gens, p, 3, max_size, p_add)
    for r, s in enumerate(seeds):
        ref = RefArchive(max_size)
        for cands, u_add, u_slot in draws(s, gens, p, 3):
            ref.add(cands.numpy(), u_add.numpy(), u_slot.numpy(), p_add)
        assert int(arc.size[r]) == len(ref.rows)
        want = np.array(ref.rows).reshape(-1, 3)
        np.testing.assert_array_equal(arc.members(r).numpy(), want)


def test_archive_fills_in_order_then_replaces_the_drawn_slot() -> None:
    arc = Archive(2, 1, max_size=4, chunk=2)
    assert arc.capacity == 0
    cands = torch.arange(6, dtype=torch.float32).reshape(1, 6, 1).repeat(2, 1, 1)
    cands[1] += 100
    u_add = torch.tensor([[0.0, 0.9, 0.0, 0.0, 0.0, 0.0], [0.9, 0.9, 0.9, 0.9, 0.9, 0.0]])
    u_slot = torch.tensor([[0.9, 0.9, 0.9, 0.9, 0.9, 0.3], [0.0] * 6])
    arc.add(cands, u_add, u_slot, p_add=0.5)
    # run 0 appends candidates 0, 2, 3, 4, then 5 replaces slot floor(0.3 * 4) = 1
    assert arc.members(0).reshape(-1).tolist() == [0.0, 5.0, 3.0, 4.0]
    assert arc.members(1).reshape(-1).tolist() == [105.0]
    assert arc.size.tolist() == [4, 1] and arc.capacity == 4


def test_archive_grows_lazily_and_never_past_max_size() -> None:
    arc = Archive(3, 8, max_size=1000, chunk=64)
    assert arc.features.shape == (3, 0, 8)
    arc.add(torch.randn(3, 5, 8), torch.zeros(3, 5), torch.zeros(3, 5), p_add=0.5)
    assert arc.size.tolist() == [5, 5, 5] and arc.capacity == 64
    arc.add(torch.randn(3, 0, 8), torch.zeros(3, 0), torch.zeros(3, 0))  # nothing offered
    small = Archive(1, 2, max_size=10, chunk=64)
    for _ in range(5):
        small.add(torch.randn(1, 7, 2), torch.zeros(1, 7), torch.rand(1, 7), p_add=1.0)
        assert small.capacity <= 10
    assert int(small.size[0]) == 10


def test_archive_runs_do_not_depend_on_their_batch() -> None:
    kw = dict(gens=8, p=20, dim=4, max_size=6, p_add=0.1)
    together = run_batch([11, 12, 13], **kw)
    alone = run_batch([12], **kw)
    shuffled = run_batch([13, 11], **kw)
    for arc, seeds in ((alone, [12]), (shuffled, [13, 11])):
        for r, seed in enumerate(seeds):
            i = [11, 12, 13].index(seed)
            assert int(arc.size[r]) == int(together.size[i])
            torch.testing.assert_close(arc.members(r), together.members(i), rtol=0, atol=0)
    assert int(together.size.sum()) > 0


def test_archive_novelty_uses_its_members() -> None:
    arc = Archive(2, 2, max_size=5)
    arc.add(torch.randn(2, 4, 2), torch.tensor([[0.0, 1, 0, 1], [1.0, 1, 1, 1]]), torch.zeros(2, 4), p_add=0.5)
    pop = torch.randn(2, 6, 2)
    torch.testing.assert_close(
        arc.novelty(pop, 3, pairwise_euclidean), knn_novelty(pop, arc.features, arc.size, 3, pairwise_euclidean)
    )


def test_archive_rejects_bad_arguments() -> None:
    with pytest.raises(UsageError, match=r"max_size=0 is out of range; allowed: 1 to inf"):
        Archive(2, 3, max_size=0)
    arc = Archive(2, 3)
    cands, u = torch.zeros(2, 4, 3), torch.zeros(2, 4)
    with pytest.raises(UsageError, match=r"p_add=1.5 is out of range; allowed: 0.0 to 1.0"):
        arc.add(cands, u, u, p_add=1.5)
    with pytest.raises(UsageError, match=r"p_add=-0.1 is out of range"):
        arc.add(cands, u, u, p_add=-0.1)
    with pytest.raises(UsageError, match="u_slot must be"):
        arc.add(cands, u, u[:, :2])
    with pytest.raises(UsageError, match="candidates has 2 features, expected 3"):
        arc.add(torch.zeros(2, 4, 2), u, u)
