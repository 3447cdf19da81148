"""Pairwise distances between behaviour features, batched over independent runs.

Every function takes features `[R, n, D]` and `[R, m, D]` (R runs, compared only
within a run) and returns float32 `[R, n, m]`. On the CPU every distance is computed
by torchbc's own kernels (`torchbc.kernels.novelty`) in a fixed order stated
there, so the bits are the same on every x86-64 CPU and for any thread count; on
other devices (CUDA) by the eager torch formulas below, which agree with the kernels
up to floating-point rounding (statistically equivalent, not bit-identical).
"""

from __future__ import annotations

import numpy as np
import torch

from torchbc import kernels
from torchbc.errors import UsageError, check_choice
from torchbc.sensors import PAD_ACTION

# Up to this many features, Euclidean distances are taken from explicit float32
# differences; above it, from norms and dot products (see pairwise_euclidean).
_DIRECT_MAX_DIM = 16


def _check_pair(a: torch.Tensor, b: torch.Tensor) -> None:
    if a.ndim != 3 or b.ndim != 3 or a.shape[0] != b.shape[0] or a.shape[2] != b.shape[2]:
        raise UsageError(
            f"distance needs features [R, n, D] and [R, m, D] with the same R and D, "
            f"got {tuple(a.shape)} and {tuple(b.shape)}"
        )


PRECISIONS = {"float64": torch.float64, "float32": torch.float32}


def _on_cpu(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.device.type == "cpu" and b.device.type == "cpu"


def pairwise_euclidean(a: torch.Tensor, b: torch.Tensor, precision: str = "float64") -> torch.Tensor:
    """Euclidean distances between the rows of `a` and `b` within each run.

    a: [R, n, D], b: [R, m, D] -> float32 [R, n, m].

    For a few features (D ≤ 16: `xy`, learned codes) in float32 from explicit
    differences, `sqrt(Σ_k (a_k − b_k)²)` summed in feature order (kernels.direct_dists).
    Otherwise (SPIRIT, weighted SPIRIT) as `sqrt(max((|a|² + |b|²) − 2 a·b, 0))` in
    `precision`, the norms and dot products summed in feature order over the nonzero
    features only (kernels.sparse_dists; dense rows are handled too, just slower). In
    float64 (the default) this matches brute force to ~1e-6 and gives identical rows a
    distance of exactly 0. In float32 the cancellation leaves nearby rows ~1e-3 apart.
    NaN and ∞ features give what these formulas give (design §3.3).
    """
    _check_pair(a, b)
    dtype = PRECISIONS[check_choice("precision", precision, tuple(PRECISIONS))]
    if a.shape[2] <= _DIRECT_MAX_DIM:
        a32, b32 = a.to(torch.float32), b.to(torch.float32)
        if _on_cpu(a, b):
            out = torch.empty(a.shape[0], a.shape[1], b.shape[1], dtype=torch.float32)
            kernels.direct_dists(a32.contiguous().numpy(), b32.transpose(1, 2).contiguous().numpy(), out.numpy())
            return out
        d2 = torch.zeros(a.shape[0], a.shape[1], b.shape[1], dtype=torch.float32, device=a.device)
        for j in range(a.shape[2]):  # one [R, n, m] difference per feature
            d2.add_((a32[:, :, j, None] - b32[:, None, :, j]).square_())
        return d2.sqrt_()
    if _on_cpu(a, b):
        return _sparse_euclidean(a, b, dtype)
    return eager_euclidean(a, b, precision)


def eager_euclidean(a: torch.Tensor, b: torch.Tensor, precision: str = "float64") -> torch.Tensor:
    """pairwise_euclidean's many-feature formula in eager torch, one batched matrix product: the path of
    CUDA tensors, and the tests' oracle for the CPU kernel (it sums in BLAS's order, so it agrees with the
    kernel up to rounding: ~1e-12 relative on d² in float64 for finite inputs of like magnitudes)."""
    _check_pair(a, b)
    dtype = PRECISIONS[check_choice("precision", precision, tuple(PRECISIONS))]
    ah = a.to(dtype)
    bh = ah if b is a else b.to(dtype)
    c = ah.square().sum(-1)[:, :, None] + bh.square().sum(-1)[:, None, :]
    return torch.baddbmm(c, ah, bh.transpose(1, 2), alpha=-2.0).clamp_min_(0.0).sqrt_().to(torch.float32)


def _csr(x: torch.Tensor, dtype: torch.dtype) -> tuple:
    """(ptr, idx, val, norms) of x's rows [R·n, D] (kernels.sparse_rows), values and norms in `dtype`.
    float32 features stay float32 for a float64 product (the kernel widens each value exactly); other
    features are converted to `dtype` first."""
    if x.dtype != dtype and not (x.dtype == torch.float32 and dtype == torch.float64):
        x = x.to(dtype)
    flat = x.reshape(-1, x.shape[2]).contiguous().numpy()
    n = flat.shape[0]
    np_dtype = np.float64 if dtype == torch.float64 else np.float32
    ptr, norms = np.empty(n + 1, np.int64), np.empty(n, np_dtype)
    # Room for 1/8 nonzero first (SPIRIT features are sparser), then for every value.
    for cap in dict.fromkeys((max(1, flat.size // 8), max(1, flat.size))):
        idx, val = np.empty(cap, np.int32), np.empty(cap, np_dtype)
        if kernels.sparse_rows(flat, ptr, idx, val, norms) == 0:
            return ptr, idx, val, norms
    raise AssertionError("sparse_rows overflowed room for every value")  # pragma: no cover


def _sparse_euclidean(a: torch.Tensor, b: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The CPU's many-feature distances (kernels.sparse_dists); a population against itself (`b is a`,
    novelty's first call) computes the upper triangle of its distinct rows and mirrors the rest."""
    n_runs, n, d = a.shape
    m = b.shape[1]
    out = torch.empty((n_runs, n, m), dtype=torch.float32)
    if out.numel() == 0:
        return out
    ca = _csr(a, dtype)
    cb = ca if b is a else _csr(b, dtype)
    kernels.sparse_dists(*ca, *cb, n, m, d, out.numpy(), cb is ca)
    return out


def pairwise_hamming(a: torch.Tensor, b: torch.Tensor, n_symbols: int = PAD_ACTION + 1) -> torch.Tensor:
    """Number of positions at which two symbol sequences differ, within each run.

    a: [R, n, S], b: [R, m, S], integer-valued symbols in [0, n_symbols) -> float32 [R, n, m].

    On the CPU, up to 4 symbols (action histories): from 2-bit fields and popcounts
    (kernels.pack_symbols, kernels.hamming_packed). Otherwise, and where a value is not a
    symbol (the one-hot form counts it as differing even from itself), as
    `S − Σ_k onehot_k(a) · onehot_k(b)ᵀ`: one matrix product per symbol, never an
    [R, n, m, S] intermediate. Both are integer counts (exact in float32 in any order), so
    the two forms give the same floats on any device.
    """
    _check_pair(a, b)
    if _on_cpu(a, b) and n_symbols <= 4:
        packed = _hamming_packed(a, b, n_symbols)
        if packed is not None:
            return packed
    agree = torch.zeros(a.shape[0], a.shape[1], b.shape[1], dtype=torch.float32, device=a.device)
    for k in range(n_symbols):
        ak = (a == k).to(torch.float32)
        bk = ak if b is a else (b == k).to(torch.float32)
        agree.baddbmm_(ak, bk.transpose(1, 2))
    return a.shape[2] - agree


def _packed(x: torch.Tensor, n_symbols: int) -> "np.ndarray | None":
    """x [R, n, S] as `kernels.pack_symbols` words [R, n, ceil(S / 32)]; None unless every value is a symbol."""
    words = max(1, -(-x.shape[2] // 32))
    rows = x.to(torch.float32).reshape(x.shape[0] * x.shape[1], x.shape[2]).contiguous().numpy()
    out = np.empty((rows.shape[0], words), np.uint64)
    if not kernels.pack_symbols(rows, n_symbols, out):
        return None
    return out.reshape(x.shape[0], x.shape[1], words)


def _hamming_packed(a: torch.Tensor, b: torch.Tensor, n_symbols: int) -> "torch.Tensor | None":
    """pairwise_hamming by 2-bit fields and popcounts (integer counts: the same floats as the one-hot
    products); None where a value is not a symbol 0 .. n_symbols - 1, which the one-hot form handles."""
    pa = _packed(a, n_symbols)
    pb = pa if b is a else _packed(b, n_symbols)
    if pa is None or pb is None:
        return None
    out = torch.empty(a.shape[0], a.shape[1], b.shape[1], dtype=torch.float32)
    kernels.hamming_packed(pa, pb, out.numpy())
    return out
