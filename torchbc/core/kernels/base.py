"""The kernels' foundation: numba (optional), torch.sum's summation order, and the self-checks that
gate every kernel."""

from __future__ import annotations

import os
import threading

import numpy as np
import torch

try:  # an ordinary dependency, but the toolkit must run (slower) where it cannot load
    import numba

    _NUMBA_ERROR = ""
except Exception as e:  # pragma: no cover - exercised only where numba is missing or broken
    numba = None
    _NUMBA_ERROR = f"{type(e).__name__}: {e}"

MAX_ROW = 256  # the longest row row_sum is checked for (DNNConfig.max_hidden's limit; kNN's k up to it)
_lock = threading.RLock()
_state: dict[str, object] = {}


def _jit(fn):
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True)(fn)


def _ceil_log2(x):
    """The least k with 2**k >= x (0 for x <= 1). c10's CeilLog2 differs for x <= 2 (it gives 1), which
    `max(4, k // 4)` never sees."""
    k = 0
    while (1 << k) < x:
        k += 1
    return k


_ceil_log2_j = _jit(_ceil_log2)


def _add_group_py(x, start, stride, lanes, acc):
    """Add one group of four items (each `lanes` values, the k-th at x[start + k * stride]) into acc's first level."""
    for k in range(4):
        off = start + k * stride
        for ln in range(lanes):
            acc[0, k, ln] = acc[0, k, ln] + x[off + ln]


_add_group = _jit(_add_group_py)


def _cascade_py(x, base, stride, size, lanes, acc, out):
    """ATen's `row_sum` (SumKernel.cpp) of `size` items of `lanes` values at x[base + i * stride], into out[:lanes].

    Four interleaved partial sums of items (ilp 4), each a cascade of up to four levels
    (multi_row_sum), the leftover items into the first, then the four in order. The
    accumulators are `acc` ([4 levels, 4 sums, >= lanes], float32 or float64: the precision
    torch accumulates in), zeroed here.
    """
    acc[:] = 0
    size_ilp = size // 4
    level_power = max(4, _ceil_log2_j(size_ilp) // 4)
    level_step = 1 << level_power
    level_mask = level_step - 1
    i = 0
    while i + level_step <= size_ilp:
        for _ in range(level_step):
            _add_group(x, base + i * 4 * stride, stride, lanes, acc)
            i += 1
        for j in range(1, 4):
            for k in range(4):
                for ln in range(lanes):
                    acc[j, k, ln] = acc[j, k, ln] + acc[j - 1, k, ln]
                    acc[j - 1, k, ln] = 0
            if (i & (level_mask << (j * level_power))) != 0:
                break
    while i < size_ilp:
        _add_group(x, base + i * 4 * stride, stride, lanes, acc)
        i += 1
    for j in range(1, 4):
        for k in range(4):
            for ln in range(lanes):
                acc[0, k, ln] = acc[0, k, ln] + acc[j, k, ln]
    for i in range(size_ilp * 4, size):
        off = base + i * stride
        for ln in range(lanes):
            acc[0, 0, ln] = acc[0, 0, ln] + x[off + ln]
    for k in range(1, 4):
        for ln in range(lanes):
            acc[0, 0, ln] = acc[0, 0, ln] + acc[0, k, ln]
    for ln in range(lanes):
        out[ln] = acc[0, 0, ln]


_cascade = _jit(_cascade_py)


def _sum_row_py(x, base, n, width, acc, out):
    """torch.sum of x[base : base + n] (a contiguous row), in ATen's order; acc, out: scratch of the
    accumulation dtype ([4, 4, width] and [width + 1]).

    Rows of at least `width`: vectors of `width` lanes through `_cascade`, then the scalar
    tail, then the lanes in order (vectorized_inner_sum). Shorter rows: `_cascade` over values.
    """
    if n >= width:
        nv = n // width
        _cascade(x, base, width, nv, width, acc, out)
        out[width] = 0
        for k in range(nv * width, n):
            out[width] = out[width] + x[base + k]
        for ln in range(width):
            out[width] = out[width] + out[ln]
        return out[width]
    _cascade(x, base, 1, n, 1, acc, out)
    return out[0]


_sum_row = _jit(_sum_row_py)


def _row_sum_py(x, base, m, width):
    """torch.sum of the float32 values x[base : base + m] (float32 accumulation, as torch's)."""
    return _sum_row(x, base, m, width, np.empty((4, 4, width), np.float32), np.empty(width + 1, np.float32))


row_sum = _jit(_row_sum_py)


def _row_sums_py(x, width, out):
    """out[i] = torch.sum of row i of x ([N, m], float32 or float64), accumulated in x's dtype."""
    acc = np.empty((4, 4, width), x.dtype)
    tmp = np.empty(width + 1, x.dtype)
    for i in range(x.shape[0]):
        out[i] = _sum_row(x[i], 0, x.shape[1], width, acc, tmp)


row_sums = _jit(_row_sums_py)


def _check_sums(width: int, dtype: torch.dtype, lengths: "tuple[int, ...]", seed: int) -> bool:
    """Whether row_sums(width) equals torch.sum, bit for bit, on random rows (wide magnitudes, zeros) of `lengths`."""
    rng = np.random.default_rng(seed)
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    for m in lengths:
        for n in (1, 9):
            x = (rng.standard_normal((n, m)) * np.exp(4 * rng.standard_normal((n, m)))).astype(np_dtype)
            x[rng.random((n, m)) < 0.2] = 0.0
            want = torch.from_numpy(x).sum(1).numpy()
            got = np.empty(n, np_dtype)
            row_sums(x, width, got)
            if not (np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))):
                return False
    return True


# Every length where the order's structure changes (vector widths up to 16, four partial sums, the
# tail) up to 160, then a spread of the rest up to MAX_ROW.
_LENGTHS32 = (*range(1, 161), *range(161, MAX_ROW + 1, 5), MAX_ROW)
_LENGTHS64 = (*range(1, 80), 127, 128, 129, 255, 256, 257, 318, 511, 512, 513, 1023, 1024, 1025, 4096, 4149, 9001)


def _width(key: str, dtype: torch.dtype, candidates: "tuple[int, ...]", lengths: "tuple[int, ...]", seed: int) -> int:
    """The first candidate vector width at which torch.sum's order for `dtype` is reproduced (cached); 0 if none."""
    with _lock:
        if key not in _state:
            width = 0
            if numba is not None:
                try:
                    width = next((w for w in candidates if _check_sums(w, dtype, lengths, seed)), 0)
                except Exception as e:  # pragma: no cover - a numba that cannot compile here
                    _state["error"] = f"{type(e).__name__}: {e}"
            _state[key] = width
        return int(_state[key])  # type: ignore[arg-type]


def sum_width() -> int:
    """The vector width (floats) at which torch.sum's float32 order is reproduced here; 0 if none is."""
    return _width("width", torch.float32, (8, 16, 4), _LENGTHS32, 12345)


def sum64_width() -> int:
    """The vector width (doubles) at which torch.sum's float64 order is reproduced here; 0 if none is."""
    return _width("width64", torch.float64, (4, 8, 2), _LENGTHS64, 54321) if sum_width() else 0


def enabled() -> bool:
    """Whether the kernels run (numba loads, TORCHBC_KERNELS is not "0", the sum order is reproduced)."""
    if os.environ.get("TORCHBC_KERNELS", "1") == "0":
        return False
    return sum_width() > 0


def why_disabled() -> str:
    """'' when enabled(); otherwise the reason, for logs and benchmarks."""
    if os.environ.get("TORCHBC_KERNELS", "1") == "0":
        return "TORCHBC_KERNELS=0"
    if numba is None:
        return f"numba does not load ({_NUMBA_ERROR})"
    if sum_width() == 0:
        return str(_state.get("error", "torch.sum's order is not reproduced on this machine"))
    return ""
