"""The kernels' foundation: numba (optional), torch.sum's summation order, and the self-checks that
gate every kernel."""

from __future__ import annotations

import hashlib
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


_DIR = os.path.dirname(os.path.abspath(__file__))


def package_stamp(directory: str = _DIR) -> str:
    """sha256 over the sources of every module in `directory` (this package): what a cached kernel was
    compiled from. A kernel calls kernels of other modules, which numba inlines into its machine code,
    while numba's own stamp covers only the file a function is defined in; so with numba's stamp an edit
    of one module would leave stale copies of it in the others' caches."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(directory)):
        if name.endswith(".py"):
            with open(os.path.join(directory, name), "rb") as f:
                h.update(name.encode() + b"\0" + f.read() + b"\0")
    return h.hexdigest()


def _use_package_stamp() -> bool:
    """Make numba stamp the caches of this package's kernels with `package_stamp()` (see there): each of
    numba's file-backed cache locators gets a variant, tried first, for functions defined here. False
    (kernels then compile in every process, uncached) where numba's caching is not laid out as known."""
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    mixin = getattr(caching, "_SourceFileBackedLocatorMixin", None)
    if impl is None or mixin is None or not isinstance(getattr(impl, "_locator_classes", None), list):
        return False

    try:
        stamp = package_stamp()
    except OSError:  # sources not readable as files (e.g. a zip import): compile in each process
        return False

    def variant(base: type) -> type:
        class PackageStamped(base):  # type: ignore[misc, valid-type]
            def get_source_stamp(self):
                return stamp

            @classmethod
            def from_function(cls, py_func, py_file):
                if os.path.dirname(os.path.abspath(py_file)) != _DIR:
                    return None
                return super().from_function(py_func, py_file)

        PackageStamped.__name__ = PackageStamped.__qualname__ = "TorchbcKernels" + base.__name__
        return PackageStamped

    classes = impl._locator_classes
    if not any(c.__name__.startswith("TorchbcKernels") for c in classes):
        backed = [c for c in classes if isinstance(c, type) and issubclass(c, mixin)]
        impl._locator_classes = [variant(c) for c in backed] + list(classes)
    return True


_CACHE = numba is not None and _use_package_stamp()


def _jit(fn, inline: bool = False):
    """fn compiled (cached, releasing the GIL); with `inline`, compiled into each kernel that calls it
    (for small helpers called in inner loops, where a call costs more than the work)."""
    if numba is None:
        return fn
    return numba.njit(cache=_CACHE, nogil=True, inline="always" if inline else "never")(fn)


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


def _flush_py(acc, i, level_power, lanes):
    """`_cascade`'s level flush after its i-th group (i a multiple of its level step)."""
    level_mask = (1 << level_power) - 1
    for j in range(1, 4):
        for k in range(4):
            for ln in range(lanes):
                acc[j, k, ln] = acc[j, k, ln] + acc[j - 1, k, ln]
                acc[j - 1, k, ln] = 0
        if (i & (level_mask << (j * level_power))) != 0:
            break


_flush = _jit(_flush_py)


def _join_levels_py(acc, lanes):
    """`_cascade`'s last step before the leftover items: each partial sum's levels added into its first."""
    for j in range(1, 4):
        for k in range(4):
            for ln in range(lanes):
                acc[0, k, ln] = acc[0, k, ln] + acc[j, k, ln]


_join_levels = _jit(_join_levels_py)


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
    i = 0
    while i + level_step <= size_ilp:
        for _ in range(level_step):
            _add_group(x, base + i * 4 * stride, stride, lanes, acc)
            i += 1
        _flush(acc, i, level_power, lanes)
    while i < size_ilp:
        _add_group(x, base + i * 4 * stride, stride, lanes, acc)
        i += 1
    _join_levels(acc, lanes)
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


def _lane4_py(x, start, stride, size, z):
    """`_cascade` of `size` single values at x[start + i * stride] when no level is ever flushed
    (size // 4 < 16 <= its level step): the four partial sums in registers. z: +0 of the
    accumulation dtype; the levels' zeros are added once (x + 0 + 0 + 0 is x + 0)."""
    a0 = z
    a1 = z
    a2 = z
    a3 = z
    for i in range(size // 4):
        off = start + 4 * i * stride
        a0 = a0 + x[off]
        a1 = a1 + x[off + stride]
        a2 = a2 + x[off + 2 * stride]
        a3 = a3 + x[off + 3 * stride]
    a0 = a0 + z
    a1 = a1 + z
    a2 = a2 + z
    a3 = a3 + z
    for i in range(size // 4 * 4, size):
        a0 = a0 + x[start + i * stride]
    return ((a0 + a1) + a2) + a3


_lane4 = _jit(_lane4_py, inline=True)
SMALL_ITEMS = 64  # below this many items (vectors, or values), `_cascade` never flushes a level


def _is_small_py(n, width):
    """Whether a row of n values has fewer than SMALL_ITEMS items (vectors of `width`, or values)."""
    return (n // width if n >= width else n) < SMALL_ITEMS


_is_small = _jit(_is_small_py, inline=True)


def _small_sum_py(x, base, n, width, z):
    """`_sum_row` of a row with fewer than SMALL_ITEMS items, without scratch: the same additions in
    the same order (lanes of vectors are independent sums; then the tail, then the lanes)."""
    if n >= width:
        total = z
        for k in range(n // width * width, n):
            total = total + x[base + k]
        for ln in range(width):
            total = total + _lane4(x, base + ln, width, n // width, z)
        return total
    return _lane4(x, base, 1, n, z)


_small_sum = _jit(_small_sum_py, inline=True)


def _sum_row_py(x, base, n, width, acc, out):
    """torch.sum of x[base : base + n] (a contiguous row), in ATen's order; acc, out: scratch of the
    accumulation dtype ([4, 4, width] and [width + 1]).

    Rows of at least `width`: vectors of `width` lanes through `_cascade`, then the scalar
    tail, then the lanes in order (vectorized_inner_sum). Shorter rows: `_cascade` over values.
    Rows of fewer than SMALL_ITEMS items go through `_small_sum` (no scratch, the same order).
    """
    if _is_small(n, width):
        out[width] = 0
        return _small_sum(x, base, n, width, out[width])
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


def _sparse_sum_row_py(pos, val, count, n, width, acc, out):
    """`_sum_row` of a row of n values that are +0 except val[:count] at the increasing positions
    pos[:count], all >= +0 or NaN (squares): adding a +0 to such a sum changes no bit, so only the
    nonzeros are added, each into the accumulator `_cascade` adds it to, with every level flush done
    at its place. O(count) instead of O(n)."""
    if n < width:
        lanes, items = 1, n
    else:
        lanes, items = width, n // width
    acc[:, :, :lanes] = 0
    size_ilp = items // 4
    level_power = max(4, _ceil_log2_j(size_ilp) // 4)
    level_step = 1 << level_power
    flushes = 0  # level flushes done; the f-th comes after group f * level_step
    last = size_ilp // level_step
    joined = False
    out[width] = 0
    tail = out[width]
    for q in range(count):
        p = pos[q]
        item = p // lanes
        if item >= items:  # the scalar tail, summed after the lanes: below
            continue
        ln = p - item * lanes
        g = item // 4
        if g < size_ilp:
            while flushes < last and (flushes + 1) * level_step <= g:
                flushes += 1
                _flush(acc, flushes * level_step, level_power, lanes)
        elif not joined:  # the first leftover item: after every flush and the levels' sum
            while flushes < last:
                flushes += 1
                _flush(acc, flushes * level_step, level_power, lanes)
            _join_levels(acc, lanes)
            joined = True
        k = item % 4 if g < size_ilp else 0
        acc[0, k, ln] = acc[0, k, ln] + val[q]
    if not joined:
        while flushes < last:
            flushes += 1
            _flush(acc, flushes * level_step, level_power, lanes)
        _join_levels(acc, lanes)
    for k in range(1, 4):
        for c in range(lanes):
            acc[0, 0, c] = acc[0, 0, c] + acc[0, k, c]
    if n < width:
        return acc[0, 0, 0]
    for q in range(count):
        if pos[q] >= items * width:
            tail = tail + val[q]
    for c in range(width):
        tail = tail + acc[0, 0, c]
    return tail


_sparse_sum_row = _jit(_sparse_sum_row_py)


def _row_sum_py(x, base, m, width):
    """torch.sum of the float32 values x[base : base + m] (float32 accumulation, as torch's)."""
    if _is_small(m, width):
        return _small_sum(x, base, m, width, np.float32(0.0))
    return _sum_row(x, base, m, width, np.empty((4, 4, width), np.float32), np.empty(width + 1, np.float32))


row_sum = _jit(_row_sum_py, inline=True)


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
            if dtype == torch.float64 and not _check_sparse(x, width, rng):
                return False
    return True


def _check_sparse(x: np.ndarray, width: int, rng: np.random.Generator) -> bool:
    """Whether _sparse_sum_row gives torch.sum of the squares of x's rows, at several densities."""
    acc, tmp = np.empty((4, 4, width), np.float64), np.empty(width + 1, np.float64)
    for density in (0.02, 0.3, 1.0):
        sq = np.square(np.where(rng.random(x.shape) < density, x, 0.0))
        want = torch.from_numpy(sq).sum(1).numpy()
        for i in range(sq.shape[0]):
            pos = np.flatnonzero(sq[i])
            val = np.ascontiguousarray(sq[i, pos])
            if _sparse_sum_row(pos, val, pos.size, sq.shape[1], width, acc, tmp) != want[i]:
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
