"""Pairwise distances between behaviour features, batched over independent runs.

Every function takes features `[R, n, D]` and `[R, m, D]` (R runs, compared only
within a run) and returns float32 `[R, n, m]`.
"""

from __future__ import annotations

import contextlib
import threading
import weakref
from collections.abc import Iterator

import numpy as np
import torch

from torchbc.core import kernels
from torchbc.errors import UsageError, check_choice
from torchbc.sensors import PAD_ACTION

# Up to this many features, Euclidean distances are taken from explicit
# differences; above it, from one float64 matrix product (see pairwise_euclidean).
_DIRECT_MAX_DIM = 16


def _check_pair(a: torch.Tensor, b: torch.Tensor) -> None:
    if a.ndim != 3 or b.ndim != 3 or a.shape[0] != b.shape[0] or a.shape[2] != b.shape[2]:
        raise UsageError(
            f"distance needs features [R, n, D] and [R, m, D] with the same R and D, "
            f"got {tuple(a.shape)} and {tuple(b.shape)}"
        )


PRECISIONS = {"float64": torch.float64, "float32": torch.float32}

DISTANCE_MODES = ("exact", "fast")
"""How float64 Euclidean distances of many features are summed on the CPU (design §6.4). "exact": as this
CPU's BLAS sums its dense product (reproduced by the sparse kernel where that order is known), so results
equal the dense code's on this machine. "fast": the sparse kernel for every float32 input, in the order of
MKL's AVX path (`kernels.fixed_block`, norms at FIXED_SUM64_WIDTH): the same bits on every CPU with the
kernels, equal to "exact" where MKL takes that path and torch.sum that width, and roundings apart (the last
bits of some distances) elsewhere. It needs the kernels on the CPU (require_mode)."""

_mode = threading.local()  # .value: this thread's distance mode, set by distance_mode
# The cascade width of the "fast" mode's squared norms: torch.sum's float64 width on AVX2 builds (the machines
# measured: an Intel AVX-512 VM and an AMD AVX2 one), fixed so that the norms too are the same on every CPU.
FIXED_SUM64_WIDTH = 4


def require_mode(mode: str, device: "str | torch.device" = "cpu") -> None:
    """Raise a UsageError unless distance mode `mode` can be honoured on `device` (fast: the compiled
    kernels on the CPU), so that a run recorded as "fast" never silently computes "exact"."""
    check_choice("distances", mode, DISTANCE_MODES)
    if mode != "fast":
        return
    if torch.device(device).type != "cpu":
        raise UsageError(f"distances 'fast' sums on the CPU; device {str(device)!r} allowed only with 'exact'")
    if not kernels.enabled():
        raise UsageError(
            f"distances 'fast' needs the compiled kernels, which are off here ({kernels.why_disabled()}); "
            "allowed: distances 'exact'"
        )


_prepared = threading.local()  # .entry: (key of a tensor view, its float64 values, their squared row norms)
# Novelty compares a population with itself, then with the archive: a sparse product keeps the population's
# nonzeros for the second call. `.entry`: (a weak reference to it, as a freed tensor's memory is reused at
# once; its version; its rows).
_sparse_cache = threading.local()
# The float64 copies of the dense path, reused from call to call: a copy of a forest population (3,200 ×
# 1,443 doubles, 37 MB) is above glibc's largest mmap threshold, so a fresh one is new memory from the
# system each time and its first touch (page faults) costs more than the copy (measured: 16 vs 7.6 ms).
# `.slots`: name -> flat float64 tensor; `.kept`: name -> (a weak reference to the tensor the slot holds
# now, its version, its float64 view, its squared norms), so that novelty's second call with the same
# population (against the archive, after itself) reuses them.
_scratch = threading.local()


def _scratch_of(name: str, shape: "tuple[int, ...]") -> torch.Tensor:
    """A float64 CPU tensor of `shape` from this thread's reusable slot `name` (its contents left over)."""
    slots = getattr(_scratch, "slots", None)
    if slots is None:
        slots = _scratch.slots = {}
    need = int(np.prod(shape))
    buf = slots.get(name)
    if buf is None or buf.numel() < need:
        buf = slots[name] = torch.empty(max(need, 1), dtype=torch.float64)
    return buf[:need].view(shape)


def _view_key(t: torch.Tensor) -> tuple:
    """What identifies a tensor view and its contents: storage, place, shape, strides, version."""
    return (t.data_ptr(), t.device, t.dtype, tuple(t.shape), tuple(t.stride()), t._version)


@contextlib.contextmanager
def prepared_rows(view: torch.Tensor, wide: torch.Tensor, sq: torch.Tensor) -> Iterator[None]:
    """Within the block, a float64 `pairwise_euclidean(a, view)` reads `view`'s float64 values `wide` and
    squared row norms `sq` instead of recomputing them; they must be exactly `view.to(float64)` and
    its `.square().sum(-1)` (the novelty archive keeps them so, row by row). Any change to `view`
    (its version) ends the offer."""
    old = getattr(_prepared, "entry", None)
    _prepared.entry = (_view_key(view), wide, sq)
    try:
        yield
    finally:
        _prepared.entry = old


@contextlib.contextmanager
def distance_mode(mode: str) -> Iterator[None]:
    """Within the block, float64 `pairwise_euclidean` calls in this thread sum in `mode` (DISTANCE_MODES)."""
    check_choice("distances", mode, DISTANCE_MODES)
    old = getattr(_mode, "value", "exact")
    _mode.value = mode
    try:
        yield
    finally:
        _mode.value = old


def pairwise_euclidean(a: torch.Tensor, b: torch.Tensor, precision: str = "float64") -> torch.Tensor:
    """Euclidean distances between the rows of `a` and `b` within each run.

    a: [R, n, D], b: [R, m, D] -> float32 [R, n, m].

    For a few features (D ≤ 16) the differences are formed explicitly, one
    [R, n, m] slice per feature (on the CPU with the kernels, the same floats in one
    pass). Otherwise the distance is
    `sqrt(max(|a|² + |b|² − 2 a·b, 0))` from one batched matrix product, done in
    `precision`. In float64 (the default) it matches brute force to ~1e-6. In
    float32 the cancellation leaves identical behaviours, which are common (a
    random population of 100 SPIRIT behaviours has hundreds of duplicate pairs:
    agents that spin in place or push into a wall), about 1e-3 apart instead of
    0. float32 was about 4× faster on a 2-core CPU; on a GPU the gap depends on
    the card's float64 rate (full on H100-class cards, low on consumer cards).
    """
    _check_pair(a, b)
    dtype = PRECISIONS[check_choice("precision", precision, tuple(PRECISIONS))]
    if a.shape[2] <= _DIRECT_MAX_DIM:
        a32, b32 = a.to(torch.float32), b.to(torch.float32)
        if a.device.type == "cpu" and b.device.type == "cpu" and kernels.enabled():  # the same floats, one pass
            out = torch.empty(a.shape[0], a.shape[1], b.shape[1], dtype=torch.float32)
            kernels.direct_dists(a32.numpy(), b32.transpose(1, 2).contiguous().numpy(), out.numpy())
            return out.sqrt_()
        d2 = torch.zeros(a.shape[0], a.shape[1], b.shape[1], dtype=torch.float32, device=a.device)
        for j in range(a.shape[2]):  # one [R, n, m] difference per feature
            d2.add_((a32[:, :, j, None] - b32[:, None, :, j]).square_())
        return d2.sqrt_()
    cpu64 = dtype == torch.float64 and a.device.type == "cpu" and kernels.enabled()
    fast = cpu64 and kernels.sum64_width() > 0
    fixed = cpu64 and getattr(_mode, "value", "exact") == "fast"
    entry = getattr(_prepared, "entry", None)
    if fast or fixed:
        out = _sparse_euclidean(a, b, entry, fixed)
        if out is not None:
            return out
    ah, aa = _wide(a, dtype, fast, "a")  # ah, bh: valid until the next call (scratch)
    if b is a:  # a population against itself (novelty's first call): the same values, computed once
        bh, bb = ah, aa
    elif dtype == torch.float64 and entry is not None and entry[0] == _view_key(b):
        bh, bb = entry[1], entry[2]  # the novelty archive's kept float64 rows and norms
    else:
        bh, bb = _wide(b, dtype, fast, "b")
    d2 = torch.baddbmm(aa[:, :, None] + bb[:, None, :], ah, bh.transpose(1, 2), alpha=-2.0)
    if fast:
        out = torch.empty(d2.shape, dtype=torch.float32)
        kernels.sqrt_to32(d2.view(-1).numpy(), out.view(-1).numpy())
        return out
    return d2.clamp_min_(0.0).sqrt_().to(torch.float32)


def _csr(x: torch.Tensor, norms: "np.ndarray | None", fixed: bool = False) -> "tuple | None":
    """(ptr, idx, val, norms) of x's rows [R·n, D] (kernels.sparse_rows), `norms` if given, else summed as
    torch.sum does here (with `fixed`: at FIXED_SUM64_WIDTH); None if x is not finite or, unless `fixed`,
    more than 1/8 of it is nonzero (the dense product is cheaper then)."""
    flat = x.reshape(-1, x.shape[2]).numpy()
    n = flat.shape[0]
    ptr = np.empty(n + 1, np.int64)
    want = norms is None
    norms = np.empty(n, np.float64) if want else np.ascontiguousarray(norms.reshape(-1))
    width = FIXED_SUM64_WIDTH if fixed else kernels.sum64_width()
    for cap in (max(1, flat.size // 8), flat.size) if fixed else (max(1, flat.size // 8),):
        idx, val = np.empty(cap, np.int32), np.empty(cap, np.float64)
        code = kernels.sparse_rows(flat, width, want, ptr, idx, val, norms)
        if code != 2:  # 2: more nonzeros than cap (fixed: try again with room for all)
            break
    return (ptr, idx, val, norms) if code == 0 else None


def _sparse_euclidean(
    a: torch.Tensor, b: torch.Tensor, entry: "tuple | None", fixed: bool = False
) -> "torch.Tensor | None":
    """The float64 distances of float32 features from their common nonzero features only (kernels.
    sparse_sq_dists). Unless `fixed`, bit for bit the dense product's: None where that product's order is not
    reproduced here (kernels.gemm_block), the inputs do not fit or are not sparse, and the dense product is
    taken then. With `fixed` ("fast" distances), in MKL's AVX order (kernels.fixed_block) for any shape and
    density, the norms at FIXED_SUM64_WIDTH; None only for features that are not finite float32. A
    population's rows are kept from one call to the next (novelty compares it with itself, then with the
    archive)."""
    n_runs, n, d = a.shape
    m = b.shape[1]
    if a.dtype != torch.float32 or b.dtype != torch.float32 or n == 0 or m == 0:
        return None
    if not fixed and (
        not a.is_contiguous()
        or (b.stride(2) != 1 or b.stride(1) != d)  # rows of a contiguous [R, cap, D] store (the archive's) or a itself
        or n < kernels.GEMM_MIN_ROWS
        or m < kernels.GEMM_MIN_COLS
        or (b is a and n % 2)  # a·aᵀ of an odd row count: MKL sums the last diagonal entry otherwise (measured)
    ):
        return None
    kc = kernels.fixed_block(d) if fixed else kernels.gemm_block(d)
    if kc == 0:
        return None
    last = getattr(_sparse_cache, "entry", None)
    if last is not None and last[0]() is a and last[1] == a._version and last[3] == fixed:  # the same, unchanged
        ca = last[2]
    else:
        ca = _csr(a if a.is_contiguous() else a.contiguous(), None, fixed)
        _sparse_cache.entry = (weakref.ref(a), a._version, ca, fixed)
    if ca is None:
        return None
    if b is a:
        cb = ca
    else:
        kept = entry is not None and entry[0] == _view_key(b)  # the archive's norms, summed as torch.sum does
        kept = kept and (not fixed or kernels.sum64_width() == FIXED_SUM64_WIDTH)
        cb = _csr(b if b.is_contiguous() else b.contiguous(), entry[2].numpy() if kept else None, fixed)
        if cb is None:
            return None
    d2 = np.empty((n_runs, n, m), np.float64)
    kernels.sparse_sq_dists(*ca, *cb, n, m, d, kc, d2, cb is ca)
    out = torch.empty((n_runs, n, m), dtype=torch.float32)
    kernels.sqrt_to32(d2.reshape(-1), out.view(-1).numpy())
    return out


def _wide(x: torch.Tensor, dtype: torch.dtype, fast: bool, slot: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(x in `dtype`, its squared row norms `.square().sum(-1)`); with `fast` (float64 on the CPU) in one
    compiled pass that gives the same values (kernels.sq_norms reproduces torch.sum's order), the float64
    copy in this thread's scratch slot `slot` (valid until the next use of that slot)."""
    kept = getattr(_scratch, "kept", None)
    if kept is None:
        kept = _scratch.kept = {}
    last = kept.get(slot)
    if last is not None and last[0]() is x and last[1] == x._version:  # the same live tensor, unchanged
        return last[2], last[3]
    rows = x.shape[0] * x.shape[1]
    if (
        not fast
        or x.dtype != torch.float32
        or x.shape[2] == 0
        or not x.is_contiguous()  # `.to` would keep a permuted layout, which torch sums (and multiplies) otherwise
        or (rows == 1 and x.shape[2] >= 32768 and torch.get_num_threads() > 1)  # ATen's two-pass parallel sum
    ):
        xh = x.to(dtype)
        return xh, xh.square().sum(-1)
    xh = _scratch_of(slot, tuple(x.shape))
    sq = torch.empty(x.shape[:2], dtype=torch.float64)
    flat = x.reshape(-1, x.shape[2])
    kernels.sq_norms(
        flat.contiguous().numpy(), xh.view(-1, x.shape[2]).numpy(), sq.view(-1).numpy(), kernels.sum64_width()
    )
    kept[slot] = (weakref.ref(x), x._version, xh, sq)
    return xh, sq


def pairwise_hamming(a: torch.Tensor, b: torch.Tensor, n_symbols: int = PAD_ACTION + 1) -> torch.Tensor:
    """Number of positions at which two symbol sequences differ, within each run.

    a: [R, n, S], b: [R, m, S], integer-valued symbols in [0, n_symbols) -> float32 [R, n, m].

    Computed as `S − Σ_k onehot_k(a) · onehot_k(b)ᵀ`: one matrix product per symbol,
    never an [R, n, m, S] intermediate. Exact (integer counts in float32). On the CPU with the
    kernels, up to 4 symbols: the same counts from 2-bit fields and popcounts (design §3.3).
    """
    _check_pair(a, b)
    if a.device.type == "cpu" and b.device.type == "cpu" and n_symbols <= 4 and kernels.enabled():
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
