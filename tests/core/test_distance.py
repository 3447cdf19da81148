"""The CPU distance kernels and kNN novelty against plain NumPy/Python references of their own fixed orders.

Each reference implements the order its kernel's docstring states (torchbc.kernels.novelty), with
elementwise NumPy operations only (each one IEEE operation per element, no reductions), so the kernels
must match it bit for bit on any CPU. The eager torch formula (the CUDA path) is an oracle at a stated
tolerance: it sums in BLAS's order.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchbc import kernels
from torchbc.core.distance import eager_euclidean, pairwise_euclidean, pairwise_hamming
from torchbc.core.novelty import Archive, knn_novelty

PROPS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NAN32 = np.float32(np.nan).view(np.int32)  # the one NaN the kernels write


def bits(x: "torch.Tensor | np.ndarray") -> np.ndarray:
    x = x.numpy() if isinstance(x, torch.Tensor) else x
    assert x.dtype == np.float32
    return x.view(np.int32)


# --------------------------------------------------------------------------- references


def ref_sparse(a: np.ndarray, b: np.ndarray, precision: str = "float64") -> np.ndarray:
    """kernels.sparse_dists' order, dense and elementwise: norms and dot products summed from +0.0 over the
    nonzero (common nonzero) features in feature order, d² = (|a|² + |b|²) − (dot + dot), float32 sqrt."""
    t = np.float64 if precision == "float64" else np.float32
    a, b = a.astype(t), b.astype(t)  # float32 -> float64 is exact
    runs, n, d = a.shape
    m = b.shape[1]
    with np.errstate(all="ignore"):
        na, nb = np.zeros((runs, n), t), np.zeros((runs, m), t)
        dot = np.zeros((runs, n, m), t)
        for k in range(d):
            x, y = a[:, :, k], b[:, :, k]
            na = np.where(x != 0, na + x * x, na)
            nb = np.where(y != 0, nb + y * y, nb)
            xk, yk = x[:, :, None], y[:, None, :]
            dot = np.where((xk != 0) & (yk != 0), dot + xk * yk, dot)
        d2 = (na[:, :, None] + nb[:, None, :]) - (dot + dot)
        out = np.sqrt(np.where(d2 < 0, t(0), d2)).astype(np.float32)
    return np.where(np.isnan(out), np.float32(np.nan), out)


def ref_direct(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """kernels.direct_dists' order: float32 d² = +0.0 + (a_0 − b_0)² + ..., each step rounded, float32 sqrt."""
    a, b = a.astype(np.float32), b.astype(np.float32)
    with np.errstate(all="ignore"):
        d2 = np.zeros((a.shape[0], a.shape[1], b.shape[1]), np.float32)
        for k in range(a.shape[2]):
            diff = a[:, :, None, k] - b[:, None, :, k]
            d2 = d2 + diff * diff
        return np.sqrt(d2)


def ref_knn(d: np.ndarray, d_arc: np.ndarray, sizes: np.ndarray, k: int) -> np.ndarray:
    """knn_novelty's order (design §5.2), one individual at a time in Python: the k smallest candidate
    distances (other members, then the run's archive; NaN never among them), their finite ones summed in
    ascending order in float32 from +0.0, divided by their count (at least 1)."""
    runs, p, _ = d.shape
    out = np.zeros((runs, p), np.float32)
    for r in range(runs):
        for i in range(p):
            cand = [d[r, i, j] for j in range(p) if j != i] + list(d_arc[r, i, : sizes[r]])
            near = sorted(v for v in cand if not np.isnan(v))[:k]
            total, cnt = np.float32(0.0), 0
            for v in near:
                if np.isfinite(v):
                    total = np.float32(total + v)
                    cnt += 1
            out[r, i] = np.float32(total / np.float32(max(cnt, 1)))
    return out


def ref_hamming(a: np.ndarray, b: np.ndarray, n_symbols: int) -> np.ndarray:
    """Positions that differ, a value that is not a symbol 0 .. n_symbols − 1 differing from everything."""
    sym_a = (a >= 0) & (a < n_symbols) & (a == np.floor(a))
    agree = (a[:, :, None] == b[:, None, :]) & sym_a[:, :, None]
    return (a.shape[2] - agree.sum(-1)).astype(np.float32)


# --------------------------------------------------------------------------- many-feature distances


def spirit_like(rng: np.random.Generator, shape: tuple, density: float, scale: float = 2.0) -> np.ndarray:
    """Mostly zeros (SPIRIT's `p − 1/3` features), magnitudes spread over orders, some exact duplicate rows."""
    x = rng.standard_normal(shape) * np.exp(scale * rng.standard_normal((*shape[:2], 1)))
    x[rng.random(shape) > density] = 0.0
    x = x.astype(np.float32)
    if shape[1] > 2:
        x[:, -1] = x[:, 0]  # identical behaviours
        x[:, 1, : shape[2] // 2] = -0.0  # signed zeros are zeros
    return x


@PROPS
@given(
    runs=st.integers(1, 3),
    n=st.integers(0, 11),
    m=st.integers(0, 11),
    d=st.sampled_from([17, 40, 300, 1383]),
    density=st.sampled_from([0.0, 0.02, 0.1, 0.5, 1.0]),
    layout=st.sampled_from(["other", "itself", "view", "permuted"]),
    bad=st.sampled_from([None, np.nan, np.inf, -np.inf]),
    precision=st.sampled_from(["float64", "float32"]),
    seed=st.integers(0, 2**31),
)
def test_many_feature_distances_are_the_reference_order(
    runs: int, n: int, m: int, d: int, density: float, layout: str, bad: "float | None", precision: str, seed: int
) -> None:
    """Every shape (empty, one row, odd self-products), density (dense rows too), layout (a population against
    itself, the archive's row-prefix view, permuted features), duplicate rows, NaN and ±∞: the reference's bits."""
    rng = np.random.default_rng(seed)
    store = spirit_like(rng, (runs, n + m + 3, d), density)
    if bad is not None and n + m:
        for _ in range(3):  # a few non-finite features, some where the other side is zero
            store[rng.integers(runs), rng.integers(n + m), rng.integers(d)] = bad
    x = torch.from_numpy(store)
    a = x[:, :n].contiguous()
    if layout == "itself":
        b = a
    elif layout == "view":
        b = x[:, n : n + m]  # rows of a larger store, as knn_novelty passes the archive
    elif layout == "permuted":
        b = x[:, n : n + m].transpose(1, 2).contiguous().transpose(1, 2)  # features not contiguous
    else:
        b = x[:, n : n + m].contiguous()
    got = pairwise_euclidean(a, b, precision)
    assert got.dtype == torch.float32 and got.shape == (runs, n, b.shape[1])
    np.testing.assert_array_equal(bits(got), bits(ref_sparse(a.numpy(), b.numpy(), precision)))
    if layout == "itself":  # the mirrored lower triangle is the computed one's transpose
        np.testing.assert_array_equal(bits(got), bits(got.transpose(1, 2).contiguous()))
        np.testing.assert_array_equal(bits(got), bits(pairwise_euclidean(a, a.clone(), precision)))


@pytest.mark.parametrize("threads", [1, 2])
def test_distances_do_not_depend_on_the_thread_count(threads: int) -> None:
    rng = np.random.default_rng(11)
    a = torch.from_numpy(spirit_like(rng, (4, 60, 1383), 0.05))
    b = torch.from_numpy(spirit_like(rng, (4, 90, 1383), 0.05))
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        got = [pairwise_euclidean(a, a), pairwise_euclidean(a, b), pairwise_euclidean(a[:, :, :9], b[:, :, :9])]
    finally:
        torch.set_num_threads(old)
    np.testing.assert_array_equal(bits(got[0]), bits(ref_sparse(a.numpy(), a.numpy())))
    np.testing.assert_array_equal(bits(got[1]), bits(ref_sparse(a.numpy(), b.numpy())))
    np.testing.assert_array_equal(bits(got[2]), bits(ref_direct(a[:, :, :9].numpy(), b[:, :, :9].numpy())))


def test_non_finite_features_give_what_the_formula_gives() -> None:
    """The formula's values (|a|² + |b|²) − 2·dot over common nonzero features: ∞ against 0 is ∞ (∞ · 0
    is never formed), ∞ against −∞ is ∞ + ∞ = ∞, ∞ against ∞ or any nonzero value is ∞ − ∞ = NaN, and
    NaN anywhere in a row makes its distances NaN; always the same NaN."""
    inf, nan = np.float32(np.inf), np.float32(np.nan)
    rows = np.zeros((1, 6, 20), np.float32)
    rows[0, 1, 3] = 1.0
    rows[0, 2, 3] = inf
    rows[0, 3, 3] = inf
    rows[0, 4, 3] = -inf
    rows[0, 5, [3, 7]] = [1.0, nan]
    x = torch.from_numpy(rows)
    got = pairwise_euclidean(x, x)[0].numpy()
    assert got[0, 1] == 1.0 and got[0, 2] == inf and got[2, 4] == inf and got[0, 0] == 0.0
    assert np.isnan(got[1, 2]) and np.isnan(got[2, 3]) and np.isnan(got[2, 2])  # ∞ − ∞, also against itself
    assert np.isnan(got[5]).all() and np.isnan(got[:, 5]).all()
    assert (bits(got[np.isnan(got)]) == NAN32).all()
    np.testing.assert_array_equal(bits(got), bits(ref_sparse(rows, rows)[0]))


@PROPS
@given(
    runs=st.integers(1, 3),
    n=st.integers(1, 12),
    m=st.integers(1, 12),
    d=st.sampled_from([17, 300, 1383]),
    density=st.sampled_from([0.03, 0.2, 1.0]),
    scale=st.sampled_from([0.0, 2.0]),
    seed=st.integers(0, 2**31),
)
def test_the_eager_formula_agrees_to_rounding(
    runs: int, n: int, m: int, d: int, density: float, scale: float, seed: int
) -> None:
    """The oracle: torch's baddbmm formula (the CUDA path). In float64, d² agrees to 1e-12 of |a|² + |b|²
    (the cancellation's scale), so the float32 distances agree to float32 rounding beyond that."""
    rng = np.random.default_rng(seed)
    x = spirit_like(rng, (runs, n + m, d), density, scale)
    a, b = torch.from_numpy(x[:, :n]), torch.from_numpy(x[:, n:])
    a64, b64 = a.double(), b.double()
    size = a64.square().sum(-1)[:, :, None] + b64.square().sum(-1)[:, None, :]
    eager_d2 = torch.baddbmm(size, a64, b64.transpose(1, 2), alpha=-2.0)
    ours = pairwise_euclidean(a, b).double()
    want = eager_euclidean(a, b).double()
    assert ((ours.square() - eager_d2.clamp_min(0)).abs() <= 2.5e-7 * eager_d2.abs() + 1e-12 * size).all()
    assert ((ours - want).abs() <= 1.2e-7 * want + (1e-12 * size).sqrt()).all()


def test_identical_rows_are_exactly_zero_apart_in_either_precision() -> None:
    # Their dot product is their norm's sum (the same terms in the same order), so d² is exactly 0.
    rng = np.random.default_rng(3)
    x = torch.from_numpy(spirit_like(rng, (2, 6, 300), 0.3)) + 300.0
    x[:, 2] = x[:, 4]
    for precision in ("float64", "float32"):
        d = pairwise_euclidean(x, x, precision)
        assert (d.diagonal(dim1=1, dim2=2) == 0).all() and (d[:, 2, 4] == 0).all() and (d[:, 4, 2] == 0).all()


def test_features_of_other_dtypes_are_converted_first() -> None:
    rng = np.random.default_rng(5)
    x = spirit_like(rng, (2, 7, 40), 0.3)
    x64 = torch.from_numpy(x.astype(np.float64) / 3)  # float64 features: not float32-representable
    np.testing.assert_array_equal(bits(pairwise_euclidean(x64, x64)), bits(ref_sparse(x64.numpy(), x64.numpy())))
    x16 = torch.from_numpy(x).half()
    want = ref_sparse(x16.double().numpy(), x16.double().numpy())
    np.testing.assert_array_equal(bits(pairwise_euclidean(x16, x16)), bits(want))


@pytest.mark.parametrize("value", [2.0, np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", [0, 17, 38])  # the first chunk of 16, the second, the short last one
def test_sparse_rows_find_a_value_in_any_chunk(value: float, where: int) -> None:
    x = np.zeros((2, 39), np.float32)
    x[0, 3], x[1, where] = -0.0, value  # -0.0 is a zero
    ptr, idx, val, norms = np.empty(3, np.int64), np.empty(78, np.int32), np.empty(78), np.empty(2)
    assert kernels.sparse_rows(x, ptr, idx, val, norms) == 0
    assert list(ptr) == [0, 0, 1] and idx[0] == where
    assert bits(val[:1].astype(np.float32)) == bits(x[1, where : where + 1])
    assert norms[0] == 0.0 and np.array_equal(norms[1:], [np.float64(value) ** 2], equal_nan=True)


def test_the_kernel_writes_into_any_room_and_reports_overflow() -> None:
    x = np.zeros((3, 40), np.float32)
    x[1, 5], x[2, :] = 3.0, 2.0
    ptr, idx, val, norms = np.empty(4, np.int64), np.empty(10, np.int32), np.empty(10), np.empty(3)
    assert kernels.sparse_rows(x, ptr, idx, val, norms) == 2  # 41 nonzeros, room for 10
    idx, val = np.empty(41, np.int32), np.empty(41)
    assert kernels.sparse_rows(x, ptr, idx, val, norms) == 0
    assert list(ptr) == [0, 0, 1, 41] and idx[0] == 5 and list(norms) == [0.0, 9.0, 160.0]


# --------------------------------------------------------------------------- few features, Hamming


@PROPS
@given(
    runs=st.integers(1, 3),
    n=st.integers(0, 9),
    m=st.integers(0, 12),
    dim=st.integers(0, 16),
    scale=st.sampled_from([1e-20, 1.0, 1e3, 1e20]),
    bad=st.sampled_from([None, np.nan, np.inf]),
    seed=st.integers(0, 2**31),
)
def test_few_feature_distances_are_the_reference_order(
    runs: int, n: int, m: int, dim: int, scale: float, bad: "float | None", seed: int
) -> None:
    """xy and learned codes: float32 differences in feature order, the IEEE sqrt in the kernel; also a strided
    archive view, a population against itself, float64 inputs, underflow, overflow and non-finite values."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(runs, n, dim, generator=g) * scale
    buf = torch.randn(runs, m + 3, dim, generator=g) * scale
    if n and m and dim:
        buf[:, :1] = a[:, :1]
        if bad is not None:
            a[0, -1, 0] = bad
    b = buf[:, :m]
    for x, y in ((a, b), (a, a), (a.double() / 3, b.double())):
        want = ref_direct(x.numpy(), y.numpy())
        np.testing.assert_array_equal(bits(pairwise_euclidean(x, y)), bits(want))


@PROPS
@given(
    runs=st.integers(1, 3),
    n=st.integers(0, 9),
    m=st.integers(0, 12),
    steps=st.sampled_from([1, 31, 32, 33, 64, 200, 257]),
    n_symbols=st.integers(1, 6),
    stray=st.sampled_from([None, 1.5, -1.0, 4.0, float("nan"), float("inf")]),
    seed=st.integers(0, 2**31),
)
def test_hamming_distances_count_differing_positions(
    runs: int, n: int, m: int, steps: int, n_symbols: int, stray: "float | None", seed: int
) -> None:
    """Packed 2-bit fields (up to 4 symbols) or one-hot products (more symbols, or a value that is no symbol,
    which differs even from itself): the same integer counts, any length, padded tails, repeated rows."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randint(0, n_symbols, (runs, n, steps), generator=g).float()
    b = torch.randint(0, n_symbols, (runs, m, steps), generator=g).float()
    if n and m:
        b[:, :1] = a[:, :1]
        a[:, :, steps // 2 :] = n_symbols - 1
    if stray is not None and n:
        a[0, 0, steps // 3] = stray
    for x, y in ((a, b), (a, a)):
        got = pairwise_hamming(x, y, n_symbols)
        assert got.dtype == torch.float32
        np.testing.assert_array_equal(got.numpy(), ref_hamming(x.numpy(), y.numpy(), n_symbols))


def test_hamming_distances_use_the_packed_kernel_for_symbols(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real = kernels.hamming_packed
    monkeypatch.setattr(kernels, "hamming_packed", lambda *a: calls.append(1) or real(*a))
    a = torch.tensor([[[0.0, 1.0, 2.0, 3.0], [3.0, 3.0, 3.0, 3.0]]])
    assert pairwise_hamming(a, a).tolist() == [[[0.0, 3.0], [3.0, 0.0]]] and calls == [1]
    stray = a.clone()
    stray[0, 0, 0] = 0.5  # no symbol: differs from itself in the one-hot form
    assert pairwise_hamming(stray, stray).tolist() == [[[1.0, 3.0], [3.0, 0.0]]] and calls == [1]
    assert pairwise_hamming(a, a, n_symbols=5).tolist() == [[[0.0, 3.0], [3.0, 0.0]]] and calls == [1]


# --------------------------------------------------------------------------- kNN novelty


@PROPS
@given(
    runs=st.integers(1, 3),
    p=st.integers(1, 12),
    cap=st.integers(0, 10),
    k=st.sampled_from([1, 2, 5, 15, 300]),
    dim=st.sampled_from([2, 40]),
    ties=st.booleans(),
    bad=st.sampled_from([None, np.nan, np.inf]),
    seed=st.integers(0, 2**31),
)
def test_knn_novelty_is_the_reference_mean(
    runs: int, p: int, cap: int, k: int, dim: int, ties: bool, bad: "float | None", seed: int
) -> None:
    """Any fill of the archive (also empty, also fewer than k neighbours, also k beyond 256), ties,
    and NaN or ∞ distances (never among the k / not counted): the reference's bits."""
    g = torch.Generator().manual_seed(seed)
    pop = torch.randn(runs, p, dim, generator=g)
    if ties:
        pop[:, ::2] = pop[:, :1].clone()
    archive = torch.randn(runs, cap, dim, generator=g)
    sizes = torch.randint(0, cap + 1, (runs,), generator=g)
    if bad is not None and p > 1:
        pop[0, 1, 0] = bad
    seen = []

    def distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        seen.append(pairwise_euclidean(a, b))
        return seen[-1]

    got = knn_novelty(pop, archive, sizes, k, distance)
    d_arc = seen[1].numpy() if len(seen) > 1 else np.zeros((runs, p, 0), np.float32)
    np.testing.assert_array_equal(bits(got), bits(ref_knn(seen[0].numpy(), d_arc, sizes.numpy(), k)))


def test_knn_novelty_sums_in_ascending_order() -> None:
    # In float32 the small distances first keep more of them than the large one first: a test with power.
    near = [np.float32(v) for v in (3.0, 3.0, 3.0, 3.0, 1e8)]
    asc = desc = np.float32(0.0)
    for v in near:
        asc = np.float32(asc + v)
    for v in reversed(near):
        desc = np.float32(desc + v)
    assert asc != desc
    d = torch.zeros(1, 6, 6)
    d[0, 0] = torch.tensor([0.0, 1e8, 3.0, 3.0, 3.0, 3.0])

    def distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return d if b.shape[1] == 6 else torch.zeros(1, 6, b.shape[1])

    got = knn_novelty(torch.zeros(1, 6, 2), torch.zeros(1, 0, 2), torch.tensor([0]), 5, distance)
    assert got[0, 0] == np.float32(asc / np.float32(5))


def test_archive_novelty_is_knn_novelty_of_its_members() -> None:
    g = torch.Generator().manual_seed(2)
    arc = Archive(2, 300, max_size=7, chunk=2)
    for _ in range(4):
        pop = (torch.rand(2, 9, 300, generator=g) - 1 / 3) * (torch.rand(2, 9, 300, generator=g) < 0.2)
        got = arc.novelty(pop, 4, pairwise_euclidean)
        assert torch.equal(got, knn_novelty(pop, arc.features.clone(), arc.size, 4, pairwise_euclidean))
        arc.add(pop, torch.rand(2, 9, generator=g), torch.rand(2, 9, generator=g), p_add=0.5)


def test_the_cpu_never_takes_the_eager_formulas(monkeypatch: pytest.MonkeyPatch) -> None:
    """No BLAS product and no torch sqrt on the CPU: dense rows, non-finite values, float64 features, an
    empty side, a population against itself, the kNN mean, Hamming symbols."""
    from torchbc.core import distance

    def refuse(*args, **kwargs):
        raise AssertionError("the eager path ran on the CPU")

    for name in ("baddbmm", "bmm", "matmul", "sqrt", "topk"):
        monkeypatch.setattr(torch, name, refuse)
    monkeypatch.setattr(torch.Tensor, "sqrt_", refuse)
    monkeypatch.setattr(distance, "eager_euclidean", refuse)
    rng = np.random.default_rng(1)
    dense = torch.from_numpy(rng.standard_normal((2, 9, 40)).astype(np.float32))
    dense[0, 0, 0] = np.inf
    for a, b in ((dense, dense), (dense, dense[:, :0]), (dense.double(), dense[:, :4].double()), (dense[..., :5],) * 2):
        pairwise_euclidean(a, b)
    knn_novelty(dense, dense[:, :4], torch.tensor([4, 2]), 15, pairwise_euclidean)
    pairwise_hamming(torch.zeros(1, 3, 40), torch.ones(1, 2, 40))
