"""Compiled CPU kernels (numba) for the hot loops, exact: the same floats as the torch ops they replace.

A search's time goes to a few loops of small tensor ops (the DNN step: ~17 ops per
simulator step, each over a few thousand values), so most of it is per-op cost and
memory traffic. A kernel does such a loop in one pass. Each one computes the same
IEEE float32 operations, in the same order, as the eager code it replaces, and
leaves to torch what it cannot reproduce (the DNN step still calls `torch.tanh`:
ATen's vectorized tanh is not libm's), so search results do not depend on whether
kernels are used (`tests/test_policy.py`, `tests/test_kernels.py` run both).

Sums of three or more terms are the one place where order matters. `row_sum`
reproduces `torch.sum` over the rows of a contiguous float32 [n, m] tensor (m up to
MAX_ROW = 256, DNNConfig.max_hidden's limit), which ATen computes as four interleaved
partial sums, each a cascade of levels, over single values or, for rows of at least a
vector's width, over vectors whose lanes are added last (SumKernel.cpp). Which width
applies depends on the CPU and the torch build, so it is not assumed: `enabled()`
compares the model with `torch.sum` on random rows of every length 1..MAX_ROW once per
process and uses the kernels only if one width reproduces every sum bit for bit.
`sum64_width()` does the same for the float64 model of the squared norms.

Kernels are used when numba imports, the tensors are on the CPU, the self-check passes
and the environment variable TORCHBC_KERNELS is not "0"; otherwise the eager code runs
(the same results, slower). numba compiles each kernel on first use (a few seconds,
cached on disk next to this file when the folder is writable).
"""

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


def _dnn_core_py(
    states, off, lut, tab, tbase, row_pos, row_cols, nh, n, na,
    radd, src, w2, rows3, src3, w3, hmax, width, h, shrink, loc, pre, r, prod, out,
):  # fmt: skip
    """One DNN step for n agents (see torchbc.core.policy): pre-activations into `pre`, actions into `out`.

    `h` holds the previous step's tanh values, flushed here on reading (|a| <= shrink -> 0).
    States must be in -1 .. n_states - 1 (the caller checks; see DNNPolicy._kernel_step).
    """
    for i in range(n):
        loc[i] = lut[off[i] + states[i]]
    for j in range(tbase.shape[0]):
        pre[j] = tab[tbase[j] + loc[row_pos[j]] * row_cols[j]]
    nrr = radd.shape[0]
    for i in range(nrr):
        a = h[src[i]]
        if abs(a) <= shrink:
            a = np.float32(0.0)
        b = h[src[nrr + i]]
        if abs(b) <= shrink:
            b = np.float32(0.0)
        r[i] = np.float32(np.float32(a * w2[0, i]) + np.float32(b * w2[1, i]))
    for j in range(rows3.shape[0]):
        for k in range(hmax):
            a = h[src3[j * hmax + k]]
            if abs(a) <= shrink:
                a = np.float32(0.0)
            prod[k] = np.float32(w3[j, k] * a)
        r[rows3[j]] = row_sum(prod, 0, hmax, width)
    for i in range(nrr):
        pre[radd[i]] = np.float32(pre[radd[i]] + r[i])
    for i in range(n):
        best = pre[nh + i]
        k = 0
        for c in range(1, na):
            v = pre[nh + c * n + i]
            if v > best:
                k = c
                best = v
        out[i] = k


_dnn_core = _jit(_dnn_core_py)


dnn_step = _dnn_core  # DNNPolicy's step for given states


def _dnn_world_step_py(
    sense, nxt, gp, agents, rec_s, rec_a, t, states, acts,
    off, lut, tab, tbase, row_pos, row_cols, nh, n, na,
    radd, src, w2, rows3, src3, w3, hmax, width, h, shrink, loc, pre, r, prod,
):  # fmt: skip
    """A whole simulator step with the DNN (rollout's generic step): sense, act, record, move, in place.

    gp: int32 [n] the agents' global poses (updated); agents: their batch rows in the
    records rec_s / rec_a ([steps / k, B, k], step t at [t // k, row, t % k]).
    """
    k = rec_s.shape[2]
    for i in range(n):
        states[i] = sense[gp[i]]
    _dnn_core(
        states, off, lut, tab, tbase, row_pos, row_cols, nh, n, na,
        radd, src, w2, rows3, src3, w3, hmax, width, h, shrink, loc, pre, r, prod, acts,
    )  # fmt: skip
    ka = rec_a.shape[2]
    for i in range(n):
        row = agents[i]
        rec_s[t // k, row, t % k] = states[i]
        rec_a[t // ka, row, t % ka] = acts[i]
        gp[i] = nxt[3 * gp[i] + acts[i]]


dnn_world_step = _jit(_dnn_world_step_py)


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


def _spirit_py(states, actions, p, lut, out, touched):
    """SPIRIT deviations (see torchbc.core.bcs.SpiritBC.features) into `out` (zeros, [B, max_local * 3]).

    states int32 [B, S] (-1: no step), actions int8 [B, S]; episode e belongs to run
    e // p, whose local index of state s is lut[run, s] (-1: its task cannot produce s).
    The same float32 operations as `_spirit_counts` then `_deviation`: integer visit
    counts, then count · (1 / visits) − 1/3 for each visited state. Returns the first
    episode that visited a state its task cannot produce (or no state at all: >= n_states), or -1.
    """
    third = np.float32(1.0 / 3.0)
    one = np.float32(1.0)
    for e in range(states.shape[0]):
        run = e // p
        nt = 0
        for t in range(states.shape[1]):
            s = states[e, t]
            if s < 0:
                continue
            if s >= lut.shape[1]:
                return e
            loc = lut[run, s]
            if loc < 0:
                return e
            a = actions[e, t]
            if a >= 3:
                continue
            if a < 0:
                a = 0
            base = loc * 3
            if out[e, base] == 0 and out[e, base + 1] == 0 and out[e, base + 2] == 0:
                touched[nt] = base
                nt += 1
            out[e, base + a] += one
        for i in range(nt):
            base = touched[i]
            visits = np.float32(np.float32(out[e, base] + out[e, base + 1]) + out[e, base + 2])
            inv = np.float32(one / visits)
            for k in range(3):
                out[e, base + k] = np.float32(np.float32(out[e, base + k] * inv) - third)
    return -1


spirit = _jit(_spirit_py)


def _pick_py(flags, base, k_len, u):
    """`controllers._pick` for one row flags[base : base + k_len]: (index, row has one) from uniform u."""
    count = 0
    for i in range(k_len):
        if flags[base + i]:
            count += 1
    if count == 0:
        return k_len - 1, False  # searchsorted past the end, clamped (unused: ok is False)
    k = np.int32(np.float32(u * np.float32(count)))
    if k > count - 1:
        k = count - 1
    seen = 0
    for i in range(k_len):
        if flags[base + i]:
            if seen == k:
                return i, True
            seen += 1
    return k_len - 1, True  # unreachable


_pick = _jit(_pick_py)


def _perturb_py(weight, mask, uw, g, mn, p_weight, step, limit):
    """`controllers._perturb` for genome g, in place: the i-th connection uses uw[g, :, i]; 0 elsewhere."""
    c_max = uw.shape[2] - 1
    rank = 0
    for c in range(mn):
        if mask[g, c]:
            r = rank if rank < c_max else c_max
            w = weight[g, c]
            if uw[g, 0, r] < p_weight:
                d = np.float32(np.float32(np.float32(np.float32(2.0) * uw[g, 1, r]) - np.float32(1.0)) * step)
                w = np.float32(w + d)
            if w < -limit:
                w = -limit
            if w > limit:
                w = limit
            weight[g, c] = w
            rank += 1
        else:
            weight[g, c] = np.float32(0.0)


_perturb = _jit(_perturb_py)


def _mutate_py(weight, mask, hidden, u, uw, n_sensors, n_actions, probs, step, limit, init, weights_first):
    """`controllers.mutate` in place on copies of the parents (weight [G, M·N], mask [G, M·N], hidden [G, H]).

    probs: float32 [5] = p_weight, p_add_conn, p_del_conn, p_add_node, p_del_node. The same
    float32 operations, in the same order, as the eager mutation (scalars as float32, as torch
    casts them).
    """
    g_n, mn = weight.shape
    h = hidden.shape[1]
    n = n_sensors + 1 + h
    ni = n_sensors + 1
    m = mn // n
    cand = np.empty(mn, np.bool_)
    two = np.float32(2.0)
    one = np.float32(1.0)
    for g in range(g_n):
        if weights_first:
            _perturb(weight, mask, uw, g, mn, probs[0], step, limit)
        # add a connection between existing neurons not yet connected
        for t in range(m):
            t_alive = t >= h or hidden[g, t]
            for s in range(n):
                s_alive = s < ni or hidden[g, s - ni]
                cand[t * n + s] = t_alive and s_alive and not mask[g, t * n + s]
        idx, ok = _pick(cand, 0, mn, u[g, 1])
        if ok and u[g, 0] < probs[1]:
            mask[g, idx] = True
            weight[g, idx] = np.float32(np.float32(np.float32(two * u[g, 2]) - one) * init)
        # remove a connection
        idx, ok = _pick(mask[g], 0, mn, u[g, 4])
        if ok and u[g, 3] < probs[2]:
            mask[g, idx] = False
            weight[g, idx] = np.float32(0.0)
        if h > 0:
            # add a neuron: split a connection src -> tgt into src -> new -> tgt
            idx, ok = _pick(mask[g], 0, mn, u[g, 6])
            slot = -1
            for j in range(h):
                if not hidden[g, j]:
                    slot = j
                    break
            if ok and slot >= 0 and u[g, 5] < probs[3]:
                w = weight[g, idx]
                tgt = idx // n
                src = idx % n
                mask[g, idx] = False
                weight[g, idx] = np.float32(0.0)
                mask[g, slot * n + src] = True
                weight[g, slot * n + src] = w
                mask[g, tgt * n + ni + slot] = True
                weight[g, tgt * n + ni + slot] = w
                hidden[g, slot] = True
            # remove a hidden neuron and every link to or from it
            j, ok = _pick(hidden[g], 0, h, u[g, 8])
            if ok and u[g, 7] < probs[4]:
                hidden[g, j] = False
                for s in range(n):
                    mask[g, j * n + s] = False
                for t in range(m):
                    mask[g, t * n + ni + j] = False
        if weights_first:
            for c in range(mn):
                if mask[g, c]:
                    w = weight[g, c]
                    if w < -limit:
                        w = -limit
                    if w > limit:
                        w = limit
                    weight[g, c] = w
                else:
                    weight[g, c] = np.float32(0.0)
        else:
            _perturb(weight, mask, uw, g, mn, probs[0], step, limit)


mutate = _jit(_mutate_py)


def _knn_py(d, d_arc, sizes, kk, width, out):
    """`novelty.knn_novelty` from its distance matrices: the mean of each individual's kk smallest distances.

    d: float32 [R, P, P] (population; the diagonal is skipped), d_arc: float32 [R, P, A]
    (archive; columns >= sizes[r] skipped). As the eager code: the kk smallest values
    in ascending order, +inf where there are fewer, infinite ones counted as 0 in a
    torch.sum-ordered sum (row_sum), divided by how many are finite (at least 1).
    """
    inf = np.float32(np.inf)
    best = np.empty(kk, np.float32)
    vals = np.empty(kk, np.float32)
    for r in range(d.shape[0]):
        n_arc = min(sizes[r], d_arc.shape[2])
        for i in range(d.shape[1]):
            for m in range(kk):
                best[m] = inf
            for j in range(d.shape[2] + n_arc):
                if j < d.shape[2]:
                    if j == i:
                        continue
                    v = d[r, i, j]
                else:
                    v = d_arc[r, i, j - d.shape[2]]
                if v < best[kk - 1]:
                    m = kk - 1
                    while m > 0 and best[m - 1] > v:
                        best[m] = best[m - 1]
                        m -= 1
                    best[m] = v
            cnt = 0
            for m in range(kk):
                if np.isfinite(best[m]):
                    vals[m] = best[m]
                    cnt += 1
                else:
                    vals[m] = np.float32(0.0)
            total = row_sum(vals, 0, kk, width)
            out[r, i] = np.float32(total / np.float32(max(cnt, 1)))


knn = _jit(_knn_py)


# ---------------------------------------------------------------- float64 squared norms


def _sq_norms_py(x, wide, norms, width):
    """wide = float64(x) and norms = wide.square().sum(-1) for rows of x (float32 [N, D]), as torch computes them.

    A float32 value squared is exact in float64, so only the sum's order matters (_sum_row).
    """
    n, d = x.shape
    acc = np.empty((4, 4, width), np.float64)
    tmp = np.empty(width + 1, np.float64)
    sq = np.empty(d, np.float64)
    for i in range(n):
        for j in range(d):
            v = np.float64(x[i, j])
            wide[i, j] = v
            sq[j] = v * v
        norms[i] = _sum_row(sq, 0, d, width, acc, tmp)


sq_norms = _jit(_sq_norms_py)


def _sqrt_to32_py(d2, out):
    """out = float32(sqrt(max(d2, 0))) elementwise (NaN stays NaN): clamp_min_, sqrt_ and .to(float32) in one pass."""
    for i in range(d2.shape[0]):
        v = d2[i]
        if v < 0.0:
            v = 0.0
        out[i] = np.float32(np.sqrt(v))


sqrt_to32 = _jit(_sqrt_to32_py)


# ---------------------------------------------------------------- sparse float64 distances


def _sparse_rows_py(x, width, want_norms, ptr, idx, val, norms):
    """The nonzeros of the rows of x (float32 [N, D]) as CSR (ptr [N + 1], idx, val: float64) and, with
    want_norms, their float64 squared norms in torch.sum's order (_sum_row). Returns 0; 1 if a value is not
    finite (inf · 0 is not 0, so such rows stay dense); 2 if they do not fit in idx (too dense to be worth it)."""
    n, d = x.shape
    cap = idx.shape[0]
    acc4 = np.empty((4, 4, width), np.float64)
    tmp = np.empty(width + 1, np.float64)
    sq = np.zeros(d, np.float64)
    nnz = 0
    for i in range(n):
        ptr[i] = nnz
        for k in range(d):
            v = np.float64(x[i, k])
            sq[k] = v * v
            if v != 0.0:
                if not np.isfinite(v):
                    return 1
                if nnz == cap:
                    return 2
                idx[nnz] = k
                val[nnz] = v
                nnz += 1
        if want_norms:
            norms[i] = _sum_row(sq, 0, d, width, acc4, tmp)
    ptr[n] = nnz
    return 0


sparse_rows = _jit(_sparse_rows_py)


def _sparse_sq_dists_py(a_ptr, a_idx, a_val, aa, b_ptr, b_idx, b_val, bb, n, m, d, kc, out):
    """out[r, i, j] = torch.baddbmm(aa[:, :, None] + bb[:, None, :], a64, b64ᵀ, alpha=-2) for features given as
    CSR rows (sparse_rows; run r's rows r·n ... of a, r·m ... of b) with squared norms aa [R·n], bb [R·m], as
    MKL's dgemm computes it under MKL_CBWR=AVX: per output, the dot product in blocks of `kc` features, each
    block summed in feature order from 0, then c = c + (-2)·block, block after block.

    Only products of two nonzero features are formed: a float32 product is exact in float64 and adding a
    zero product (or a block of them) leaves a sum unchanged, so skipping them changes no bit. Each row of
    a meets, feature by feature, the rows of b nonzero there (b's columns, built per run in row order), so
    the work is the number of common nonzero features.
    """
    n_runs = out.shape[0]
    most = 1
    for r in range(n_runs):
        most = max(most, b_ptr[(r + 1) * m] - b_ptr[r * m])
    col_start = np.empty(d + 1, np.int64)
    col_pos = np.empty(d, np.int64)
    col_rows = np.empty(most, np.int32)
    col_vals = np.empty(most, np.float64)
    acc = np.zeros(m, np.float64)
    touched = np.zeros(m, np.bool_)
    hit = np.empty(m, np.int32)
    for r in range(n_runs):
        lo, hi_b = b_ptr[r * m], b_ptr[(r + 1) * m]
        for k in range(d + 1):
            col_start[k] = 0
        for t in range(lo, hi_b):
            col_start[b_idx[t] + 1] += 1
        for k in range(d):
            col_start[k + 1] += col_start[k]
            col_pos[k] = col_start[k]
        for j in range(m):  # each column lists its rows in ascending order
            for t in range(b_ptr[r * m + j], b_ptr[r * m + j + 1]):
                k = b_idx[t]
                p = col_pos[k]
                col_rows[p] = j
                col_vals[p] = b_val[t]
                col_pos[k] = p + 1
        for i in range(n):
            ai = aa[r * n + i]
            for j in range(m):
                out[r, i, j] = ai + bb[r * m + j]
            t = a_ptr[r * n + i]
            end = a_ptr[r * n + i + 1]
            while t < end:
                hi = (a_idx[t] // kc + 1) * kc  # the end of this feature's block
                n_hit = 0
                while t < end and a_idx[t] < hi:
                    k = a_idx[t]
                    x = a_val[t]
                    for p in range(col_start[k], col_start[k + 1]):
                        j = col_rows[p]
                        if not touched[j]:
                            touched[j] = True
                            hit[n_hit] = j
                            n_hit += 1
                        acc[j] = acc[j] + x * col_vals[p]
                    t += 1
                for q in range(n_hit):
                    j = hit[q]
                    out[r, i, j] = out[r, i, j] + (-2.0) * acc[j]
                    acc[j] = 0.0
                    touched[j] = False


sparse_sq_dists = _jit(_sparse_sq_dists_py)


def _gemm_check(d: int, kc: int, seed: int) -> bool:
    """Whether sparse_sq_dists with blocks of `kc` equals torch.baddbmm bit for bit on random features of width d:
    sparse and dense rows, wide magnitudes, repeated and zero rows, b a batch-strided view or a itself."""
    rng = np.random.default_rng(seed)
    for n, m, dens, kept in ((37, 53, 0.1, True), (64, 0, 0.12, False), (8, 130, 0.02, False), (100, 4, 0.1, True)):
        x = rng.standard_normal((2, n + (m or n), d)) * np.exp(2 * rng.standard_normal((2, n + (m or n), 1)))
        x[rng.random(x.shape) > dens] = 0.0
        x[:, 1] = x[:, 0]
        x[:, 2] = 0.0
        x32 = torch.from_numpy(x.astype(np.float32))
        a = x32[:, :n].contiguous()
        ah = a.to(torch.float64)
        if not m:  # a population against itself
            b, bh = a, ah
        elif kept:  # the novelty archive: rows of a larger store, float64 rows kept beside it (prepared_rows)
            store = torch.zeros(2, m + 7, d, dtype=torch.float32)
            store[:, :m] = x32[:, n:]
            b, bh = store[:, :m], store.to(torch.float64)[:, :m]
        else:
            b = x32[:, n:].contiguous()
            bh = b.to(torch.float64)
        aa, bb = ah.square().sum(-1), bh.square().sum(-1)
        want = torch.baddbmm(aa[:, :, None] + bb[:, None, :], ah, bh.transpose(1, 2), alpha=-2.0)
        csr = []
        for x in (a, b):
            flat = x.reshape(-1, d).contiguous().numpy()
            ptr, idx, val = np.empty(flat.shape[0] + 1, np.int64), np.empty(flat.size, np.int32), np.empty(flat.size)
            norms = np.empty(flat.shape[0], np.float64)
            if sparse_rows(flat, sum64_width(), True, ptr, idx, val, norms) != 0:
                return False
            csr.append((ptr, idx, val, norms))
        (ap, ai, av, an), (bp, bi, bv, bn) = csr
        if not (np.array_equal(an, aa.reshape(-1).numpy()) and np.array_equal(bn, bb.reshape(-1).numpy())):
            return False
        got = np.empty(want.shape, np.float64)
        sparse_sq_dists(ap, ai, av, an, bp, bi, bv, bn, a.shape[1], b.shape[1], d, kc, got)
        if not np.array_equal(got, want.numpy()):
            return False
    return True


GEMM_MIN_ROWS, GEMM_MIN_COLS = 8, 4
"""The smallest [n, m] products sparse_sq_dists is used for: MKL takes other paths for fewer rows or columns
(measured under MKL_CBWR=AVX: some products with n < 8 or m < 4 differ; none from there to 200 × 1,100)."""


def gemm_block(d: int) -> int:
    """The block of features (kc) at which `sparse_sq_dists` reproduces torch.baddbmm's float64 products of
    width `d` here (cached); 0 if no block tried does, e.g. MKL's native AVX-512 path, which sums in another
    order, or more than one thread (MKL then splits a product into tiles whose edges sum otherwise): then
    distances stay dense."""
    key = ("gemm", d)
    if torch.get_num_threads() != 1:
        return 0
    with _lock:
        if key not in _state:
            kc = 0
            if numba is not None and d > 0:
                half = -(-d // 2)
                tried = dict.fromkeys((256, -(-half // 8) * 8, half // 8 * 8, 128, d))  # in order, no repeats
                try:
                    kc = next((c for c in tried if c > 0 and _gemm_check(d, c, 2468 + d)), 0)
                except Exception as e:  # pragma: no cover - a numba that cannot compile here
                    _state["error"] = f"{type(e).__name__}: {e}"
            _state[key] = kc
        return int(_state[key])  # type: ignore[arg-type]


# ---------------------------------------------------------------- per-run uniforms (torch's CPU mt19937)

MT_N, MT_M = 624, 397


def _mt_init_py(seed, state, pos):
    """The state torch.Generator().manual_seed(seed) gives its mt19937 (ATen's at::mt19937): the low 32 bits
    of the seed, then Knuth's recurrence; pos = (left, next) = (1, 0)."""
    state[0] = np.uint32(seed & 0xFFFFFFFF)
    for j in range(1, MT_N):
        prev = np.uint64(state[j - 1])
        state[j] = np.uint32((np.uint64(1812433253) * (prev ^ (prev >> np.uint64(30))) + np.uint64(j)) & 0xFFFFFFFF)
    pos[0] = 1
    pos[1] = 0


mt_init = _jit(_mt_init_py)


def _mt_twist_py(u, v):
    y = (u & np.uint32(0x80000000)) | (v & np.uint32(0x7FFFFFFF))
    r = y >> np.uint32(1)
    if v & np.uint32(1):
        r ^= np.uint32(0x9908B0DF)
    return r


_mt_twist = _jit(_mt_twist_py)


def _mt_rand_py(state, pos, out):
    """out[:] = what torch.rand(out.shape[0], generator=g) draws from g's mt19937 (state, pos), advancing it:
    each value is the next tempered 32-bit output's low 24 bits / 2**24 (ATen's uniform_real for float32,
    one output per value in order). The state is regenerated every 624 outputs, as at::mt19937 does."""
    left = pos[0]
    nxt = pos[1]
    scale = np.float32(1.0 / 16777216.0)
    n = out.shape[0]
    i = 0
    while i < n:
        if left == 1:  # at::mt19937::next_state
            for k in range(MT_N - MT_M):
                state[k] = state[k + MT_M] ^ _mt_twist(state[k], state[k + 1])
            for k in range(MT_N - MT_M, MT_N - 1):
                state[k] = state[k + MT_M - MT_N] ^ _mt_twist(state[k], state[k + 1])
            state[MT_N - 1] = state[MT_M - 1] ^ _mt_twist(state[MT_N - 1], state[0])
            left = MT_N + 1
            nxt = 0
        k = min(left - 1, n - i)
        for t in range(k):
            y = state[nxt + t]
            y ^= y >> np.uint32(11)
            y ^= (y << np.uint32(7)) & np.uint32(0x9D2C5680)
            y ^= (y << np.uint32(15)) & np.uint32(0xEFC60000)
            y ^= y >> np.uint32(18)
            out[i + t] = np.float32(y & np.uint32(0xFFFFFF)) * scale
        left -= k
        nxt += k
        i += k
    pos[0] = left
    pos[1] = nxt


mt_rand = _jit(_mt_rand_py)


# ---------------------------------------------------------------- maze rejection sampling

_U64 = np.uint64
_GAMMA64, _M1_64, _M2_64 = _U64(0x9E3779B97F4A7C15), _U64(0xBF58476D1CE4E5B9), _U64(0x94D049BB133111EB)


def _sm_next_py(st):
    """rng.SplitMix64.next_u64 on the state st[0] (uint64, wrapping)."""
    z = st[0] + _GAMMA64
    st[0] = z
    z = (z ^ (z >> _U64(30))) * _M1_64
    z = (z ^ (z >> _U64(27))) * _M2_64
    return z ^ (z >> _U64(31))


_sm_next = _jit(_sm_next_py)


def _sm_below_py(st, n):
    """rng.SplitMix64.below(n): uniform in [0, n) by rejection (no modulo bias)."""
    un = _U64(n)
    rem = (_U64(0) - un) % un  # 2**64 mod n
    while True:
        r = _sm_next(st)
        if rem == _U64(0) or r < _U64(0) - rem:
            return np.int64(r % un)


_sm_below = _jit(_sm_below_py)


def _maze_complexity_py(key, n, n_walls, forest):
    """generate._draw's complexity (the start-goal path length, -1 if none) for the draw keyed by `key`,
    drawing the same numbers in the same order: recursive division (generate._split, its recursion as a
    stack), the goal, the room tree's path length (generate._tree_path_length). generate_maze uses it to
    reject draws quickly and checks the accepted draw's complexity against the Python one."""
    st = np.empty(1, np.uint64)
    st[0] = _U64(key)
    cap = 2 * n_walls + 1
    x0 = np.zeros(cap, np.int64)
    y0 = np.zeros(cap, np.int64)
    x1 = np.zeros(cap, np.int64)
    y1 = np.zeros(cap, np.int64)
    kid = np.full((cap, 2), -1, np.int64)
    x1[0], y1[0] = n - 1, n - 1
    n_nodes = 1
    door = np.zeros((n + 2, n + 2), np.bool_)  # door[y + 1, x + 1]
    w_h = np.zeros(n_walls, np.bool_)
    w_p = np.zeros(n_walls, np.int64)
    w_lo = np.zeros(n_walls, np.int64)
    w_hi = np.zeros(n_walls, np.int64)
    w_dx = np.zeros(n_walls, np.int64)
    w_dy = np.zeros(n_walls, np.int64)
    n_w = 0
    stack = np.empty(cap, np.int64)
    pend = np.empty(cap, np.int64)  # -1 not visited, -2 both children tried, else the child still to try
    pos = np.empty(n + 1, np.int64)
    for _ in range(n_walls):
        stack[0], pend[0] = 0, -1
        sp = 1
        done = False
        while sp > 0 and not done:
            c = stack[sp - 1]
            if pend[sp - 1] == -1 and kid[c, 0] == -1:  # a leaf: split it (generate._split)
                first_h = (_sm_next(st) >> _U64(63)) != _U64(0)
                for t in range(2):
                    horizontal = first_h if t == 0 else not first_h
                    k = 0
                    if horizontal:
                        for r in range(y0[c] + 1, y1[c]):
                            if not door[r + 1, x0[c]] and not door[r + 1, x1[c] + 2]:
                                pos[k] = r
                                k += 1
                    else:
                        for q in range(x0[c] + 1, x1[c]):
                            if not door[y0[c], q + 1] and not door[y1[c] + 2, q + 1]:
                                pos[k] = q
                                k += 1
                    if k == 0:
                        continue
                    p = pos[_sm_below(st, k)]
                    a, b = n_nodes, n_nodes + 1
                    n_nodes += 2
                    if horizontal:
                        dx, dy = x0[c] + _sm_below(st, x1[c] - x0[c] + 1), p
                        x0[a], y0[a], x1[a], y1[a] = x0[c], y0[c], x1[c], p - 1
                        x0[b], y0[b], x1[b], y1[b] = x0[c], p + 1, x1[c], y1[c]
                        w_lo[n_w], w_hi[n_w] = x0[c], x1[c]
                    else:
                        dx, dy = p, y0[c] + _sm_below(st, y1[c] - y0[c] + 1)
                        x0[a], y0[a], x1[a], y1[a] = x0[c], y0[c], p - 1, y1[c]
                        x0[b], y0[b], x1[b], y1[b] = p + 1, y0[c], x1[c], y1[c]
                        w_lo[n_w], w_hi[n_w] = y0[c], y1[c]
                    kid[c, 0], kid[c, 1] = a, b
                    w_h[n_w], w_p[n_w], w_dx[n_w], w_dy[n_w] = horizontal, p, dx, dy
                    n_w += 1
                    door[dy + 1, dx + 1] = True
                    done = True
                    break
                sp -= 1
            elif pend[sp - 1] == -1:  # an inner chamber, first visit: a coin picks the child tried first
                first = 0 if (_sm_next(st) >> _U64(63)) != _U64(0) else 1
                pend[sp - 1] = kid[c, 1 - first]
                stack[sp], pend[sp] = kid[c, first], -1
                sp += 1
            elif pend[sp - 1] >= 0:  # the first child failed: the other
                nxt = pend[sp - 1]
                pend[sp - 1] = -2
                stack[sp], pend[sp] = nxt, -1
                sp += 1
            else:
                sp -= 1
        if not done:
            break
    # the leaves in generate's order (children[0] before children[1])
    leaf = np.empty(cap, np.int64)
    n_leaf = 0
    stack[0] = 0
    sp = 1
    while sp > 0:
        sp -= 1
        c = stack[sp]
        if kid[c, 0] == -1:
            leaf[n_leaf] = c
            n_leaf += 1
        else:
            stack[sp] = kid[c, 1]
            stack[sp + 1] = kid[c, 0]
            sp += 2
    if forest:
        while True:
            gx = _sm_below(st, n)
            gy = _sm_below(st, n)
            if gx == 0 and gy == 0:
                continue
            on_wall = False
            for i in range(n_w):
                if gx == w_dx[i] and gy == w_dy[i]:
                    continue
                if (w_h[i] and gy == w_p[i] and w_lo[i] <= gx <= w_hi[i]) or (
                    not w_h[i] and gx == w_p[i] and w_lo[i] <= gy <= w_hi[i]
                ):
                    on_wall = True
                    break
            if not on_wall:
                break
    else:
        gx, gy = n - 1, n - 1
    # rooms and doors form a tree: the path's rooms are unique; within a room, Manhattan distance
    nbr = np.full((n_leaf, n_w + 1), -1, np.int64)
    nbr_door = np.zeros((n_leaf, n_w + 1), np.int64)
    deg = np.zeros(n_leaf, np.int64)
    for i in range(n_w):
        if w_h[i]:
            ax, ay, bx, by = w_dx[i], w_dy[i] - 1, w_dx[i], w_dy[i] + 1
        else:
            ax, ay, bx, by = w_dx[i] - 1, w_dy[i], w_dx[i] + 1, w_dy[i]
        ra = _room_index(leaf, n_leaf, x0, y0, x1, y1, ax, ay)
        rb = _room_index(leaf, n_leaf, x0, y0, x1, y1, bx, by)
        nbr[ra, deg[ra]], nbr_door[ra, deg[ra]] = rb, i
        deg[ra] += 1
        nbr[rb, deg[rb]], nbr_door[rb, deg[rb]] = ra, i
        deg[rb] += 1
    src = _room_of_point(leaf, n_leaf, x0, y0, x1, y1, w_h, w_dx, w_dy, n_w, 0, 0)
    dst = _room_of_point(leaf, n_leaf, x0, y0, x1, y1, w_h, w_dx, w_dy, n_w, gx, gy)
    back_room = np.full(n_leaf, -2, np.int64)
    back_door = np.full(n_leaf, -1, np.int64)
    back_room[src] = -1
    queue = np.empty(n_leaf, np.int64)
    queue[0] = src
    head, tail = 0, 1
    while head < tail:
        r = queue[head]
        head += 1
        for e in range(deg[r]):
            nb = nbr[r, e]
            if back_room[nb] == -2:
                back_room[nb] = r
                back_door[nb] = nbr_door[r, e]
                queue[tail] = nb
                tail += 1
    if back_room[dst] == -2:
        return -1
    total = 0
    px, py = gx, gy
    r = dst
    while r != src:
        i = back_door[r]
        total += abs(px - w_dx[i]) + abs(py - w_dy[i])
        px, py = w_dx[i], w_dy[i]
        r = back_room[r]
    total += abs(px) + abs(py)  # to the start (0, 0)
    return total


def _room_index_py(leaf, n_leaf, x0, y0, x1, y1, x, y):
    """generate._room_of: the first leaf chamber holding cell (x, y)."""
    for i in range(n_leaf):
        c = leaf[i]
        if x0[c] <= x <= x1[c] and y0[c] <= y <= y1[c]:
            return i
    return -1


_room_index = _jit(_room_index_py)


def _room_of_point_py(leaf, n_leaf, x0, y0, x1, y1, w_h, w_dx, w_dy, n_w, x, y):
    """generate._tree_path_length's room(): a door cell counts as part of the room below or west of it."""
    for i in range(n_w):
        if x == w_dx[i] and y == w_dy[i]:
            if w_h[i]:
                return _room_index(leaf, n_leaf, x0, y0, x1, y1, x, y - 1)
            return _room_index(leaf, n_leaf, x0, y0, x1, y1, x - 1, y)
    return _room_index(leaf, n_leaf, x0, y0, x1, y1, x, y)


_room_of_point = _jit(_room_of_point_py)
maze_complexity = _jit(_maze_complexity_py)


# ---------------------------------------------------------------- world tables


def _world_tables_py(g, xmin, ymin, gx, gy, compass, base, wall, tree, sense, step, seen):
    """sim.sense_table and sim.transition_table of one maze in one pass, as World.from_mazes stores them.

    g: uint8 [h, w] grid of the extent (FREE 0, `wall`, `tree`); (gx, gy) the goal in maze coordinates;
    compass: goal slices of a north-facing agent. sense[(cell·4 + heading)] gets the sensor state (PAD_STATE
    -1 on the goal), step[pose·3 + action] the global pose reached (`base` = this task's first pose), and
    seen[state] is set for every state sensed at a free cell (World.state_sets).
    """
    h, w = g.shape
    hv = ((0, 1), (1, 0), (0, -1), (-1, 0))  # sensors.HEADING_VECTORS
    gcx, gcy = gx - xmin, gy - ymin
    for y in range(h):
        for x in range(w):
            cell = y * w + x
            vx, vy = gx - (xmin + x), gy - (ymin + y)
            for hd in range(4):
                dx, dy = hv[hd]
                lx, ly = -dy, dx
                state = 0
                for i in range(6):
                    if i == 0:
                        ox, oy = lx, ly
                    elif i == 1:
                        ox, oy = dx + lx, dy + ly
                    elif i == 2:
                        ox, oy = dx, dy
                    elif i == 3:
                        ox, oy = dx - lx, dy - ly
                    elif i == 4:
                        ox, oy = -lx, -ly
                    else:
                        ox, oy = -dx, -dy
                    nx, ny = x + ox, y + oy
                    nb = g[ny, nx] if 0 <= nx < w and 0 <= ny < h else 0
                    if nb == wall:
                        state |= 1 << i  # WALL_BIT0 = 0
                    if nb == tree:
                        state |= 1 << (10 + i)  # TREE_BIT0 = 10
                fx, fy = (0, 1) if compass else (dx, dy)
                f = vx * fx + vy * fy
                lft = vx * -fy + vy * fx
                sl = -1
                if f > 0 and -f <= lft and lft < f:
                    sl = 0
                if lft < 0 and lft <= f and f < -lft:
                    sl = 1
                if f < 0 and f < lft and lft <= -f:
                    sl = 2
                if lft > 0 and -lft < f and f <= lft:
                    sl = 3
                if sl >= 0:
                    state |= 1 << (6 + sl)  # GOAL_BIT0 = 6
                pose = cell * 4 + hd
                if x == gcx and y == gcy:
                    sense[pose] = -1
                    for a in range(3):
                        step[pose * 3 + a] = base + pose
                    continue
                sense[pose] = state
                if g[y, x] == 0:
                    seen[state] = True
                step[pose * 3] = base + cell * 4 + (hd + 3) % 4  # ACTION_LEFT
                step[pose * 3 + 1] = base + cell * 4 + (hd + 1) % 4  # ACTION_RIGHT
                ax, ay = x + dx, y + dy
                ahead_free = 0 <= ax < w and 0 <= ay < h and g[ay, ax] == 0
                step[pose * 3 + 2] = base + ((cell + dy * w + dx) * 4 + hd if ahead_free else pose)


world_tables = _jit(_world_tables_py)


# ---------------------------------------------------------------- table-policy rollout


def _table_rollout_py(sense0, nxt, flat, n_cols, gpose, first_row, max_steps, states, actions, final, block):
    """rollout's table fast path for one chunk (see rollout._run_table): the same episodes, integer lookups only.

    Agent i (table row first_row + i) starts at global pose gpose[i]; at each step its state
    sense0[pose] (0 on the goal) is recorded, the table gives its action, `nxt` its next pose.
    An agent on the goal stays there: its remaining states are 0 and its actions are left as
    they are (rollout's `_episodes` pads both). Agents go in blocks of `block`, step by step
    within a block, so their independent lookups overlap and their records stay in cache.
    """
    b = gpose.shape[0]
    gp = np.empty(block, np.int64)
    live = np.empty(block, np.bool_)
    for lo in range(0, b, block):
        hi = min(b, lo + block)
        for i in range(lo, hi):
            gp[i - lo] = gpose[i]
            live[i - lo] = True
        n_live = hi - lo
        for t in range(max_steps):
            if n_live == 0:
                break
            for i in range(lo, hi):
                if not live[i - lo]:
                    continue
                g = gp[i - lo]
                s = sense0[g]
                states[i, t] = s
                if s == 0:  # on the goal: done
                    live[i - lo] = False
                    n_live -= 1
                    for u in range(t + 1, max_steps):
                        states[i, u] = 0
                    continue
                a = flat[(first_row + i) * n_cols + s]
                actions[i, t] = a
                gp[i - lo] = nxt[3 * g + a]
        for i in range(lo, hi):
            final[i] = gp[i - lo]


table_rollout = _jit(_table_rollout_py)


def _gather_genomes_py(weight, mask, hidden, rows, w_out, m_out, h_out):
    """Row i of the outputs = row rows[i] of weight [G, K], mask [G, K], hidden [G, H] (the children's parents)."""
    for i in range(rows.shape[0]):
        r = rows[i]
        for k in range(weight.shape[1]):
            w_out[i, k] = weight[r, k]
            m_out[i, k] = mask[r, k]
        for k in range(hidden.shape[1]):
            h_out[i, k] = hidden[r, k]


gather_genomes = _jit(_gather_genomes_py)
