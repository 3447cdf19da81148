"""kNN novelty, float64 squared norms and distances, dense epilogue and sparse products (design §3.3, §5.2)."""

from __future__ import annotations

import numpy as np
import torch

from torchbc.core.kernels.base import _jit, _lock, _sparse_sum_row, _state, numba, row_sum, sum64_width


def _insert_py(best, kk, v):
    """v into the ascending list best[:kk] of the kk smallest so far (kept when smaller than the last)."""
    if v < best[kk - 1]:
        m = kk - 1
        while m > 0 and best[m - 1] > v:
            best[m] = best[m - 1]
            m -= 1
        best[m] = v


_insert = _jit(_insert_py, inline=True)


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
            row = d[r, i]
            for j in range(row.shape[0]):  # the population (not itself), then the archive: one order
                if j != i:
                    _insert(best, kk, row[j])
            arc = d_arc[r, i]
            for j in range(n_arc):
                _insert(best, kk, arc[j])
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

    A float32 value squared is exact in float64, so only the sum's order matters: torch.sum's
    (_sum_row), over the nonzero squares only (_sparse_sum_row: the features are mostly zeros).
    """
    n, d = x.shape
    acc = np.empty((4, 4, width), np.float64)
    tmp = np.empty(width + 1, np.float64)
    pos = np.empty(d, np.int64)
    sq = np.empty(d, np.float64)
    for i in range(n):
        for j in range(d):
            wide[i, j] = np.float64(x[i, j])
        c = 0
        for j in range(d):
            v = wide[i, j]
            if v != 0.0 or v != v:
                pos[c] = j
                sq[c] = v * v
                c += 1
        norms[i] = _sparse_sum_row(pos, sq, c, d, width, acc, tmp)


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
    pos = np.empty(d, np.int64)
    sq = np.empty(d, np.float64)
    nnz = 0
    for i in range(n):
        ptr[i] = nnz
        c = 0
        row = x[i]
        for k0 in range(0, d, 16):  # skip all-zero chunks with one vectorised test (SPIRIT rows are ~95 % zeros)
            k1 = min(k0 + 16, d)
            chunk = row[k0:k1]
            hit = False
            for q in range(k1 - k0):
                hit |= chunk[q] != 0.0  # NaN too, so a non-finite value is seen
            if not hit:
                continue
            for k in range(k0, k1):
                v = np.float64(row[k])
                if v != 0.0:
                    if not np.isfinite(v):
                        return 1
                    if nnz == cap:
                        return 2
                    idx[nnz] = k
                    val[nnz] = v
                    nnz += 1
                    pos[c] = k
                    sq[c] = v * v
                    c += 1
        if want_norms:
            norms[i] = _sparse_sum_row(pos, sq, c, d, width, acc4, tmp)
    ptr[n] = nnz
    return 0


sparse_rows = _jit(_sparse_rows_py)


def _same_rows_py(ptr, idx, val, first, count, rep, key):
    """rep[i] = the first of rows first .. first + count - 1 (CSR, local index) with row i's exact contents.

    Identical behaviours are common (agents that spin in place, or push into one wall): ~40 % of a
    population's rows repeat an earlier row (measured on complex and complex_open_forest searches).
    """
    for i in range(count):
        s, e = ptr[first + i], ptr[first + i + 1]
        h = e - s
        for t in range(s, e):
            h = h * 1000003 + idx[t]
        key[i] = h
        rep[i] = i
        for j in range(i):
            if rep[j] != j or key[j] != h:
                continue
            s2, e2 = ptr[first + j], ptr[first + j + 1]
            if e2 - s2 != e - s:
                continue
            same = True
            for q in range(e - s):
                if idx[s + q] != idx[s2 + q] or val[s + q] != val[s2 + q]:
                    same = False
                    break
            if same:
                rep[i] = j
                break


_same_rows = _jit(_same_rows_py)


def _sparse_sq_dists_py(a_ptr, a_idx, a_val, aa, b_ptr, b_idx, b_val, bb, n, m, d, kc, out, same=False):
    """out[r, i, j] = torch.baddbmm(aa[:, :, None] + bb[:, None, :], a64, b64ᵀ, alpha=-2) for features given as
    CSR rows (sparse_rows; run r's rows r·n ... of a, r·m ... of b) with squared norms aa [R·n], bb [R·m], as
    MKL's dgemm computes it under MKL_CBWR=AVX: per output, the dot product in blocks of `kc` features, each
    block summed in feature order from 0, then c = c + (-2)·block, block after block (kc = 1: each product
    added onto c in turn).

    Only products with a nonzero feature of a row of a are formed, against the features that are nonzero in
    some row of b: a float32 product is exact in float64 and adding a zero product (or a block of them)
    leaves a sum unchanged, so skipping them changes no bit. Per run, b's distinct rows are laid out densely
    over the features any of them uses (`cols`: [used feature, distinct row]), so each nonzero of a row of a
    updates all its outputs in one contiguous (vectorised) pass, element by element in the model's order.
    Rows repeated within a run (_same_rows: ~40 % of a population's) are computed once and copied: an output
    depends only on its two rows' contents (their norms follow from them) and the fixed order of operations,
    so a copy has the same bits. With `same` (b is a: the same CSR rows and norms) only the outputs on and
    above the diagonal of the distinct rows are computed and the rest mirrored: out[i, j] and out[j, i] add
    the same norms (in either order: one addition) and the same nonzero products in the same feature order
    (a zero product adds nothing wherever it falls), so they have the same bits.
    """
    n_runs = out.shape[0]
    fmap = np.full(d, -1, np.int64)  # feature -> its row in cols, for the run's used features
    cols = np.empty(0, np.float64)
    c = np.empty(m, np.float64)
    acc = np.empty(m, np.float64)
    slot = np.empty(m, np.int64)  # b's row j -> its distinct row's column
    first = np.empty(m, np.int64)  # distinct column -> its first row of b
    rep_a, rep_b = np.empty(n, np.int64), np.empty(m, np.int64)
    key = np.empty(max(n, m), np.int64)
    for r in range(n_runs):
        _same_rows(a_ptr, a_idx, a_val, r * n, n, rep_a, key)
        _same_rows(b_ptr, b_idx, b_val, r * m, m, rep_b, key)
        mu = 0
        n_used = 0
        for j in range(m):
            if rep_b[j] != j:
                slot[j] = slot[rep_b[j]]
                continue
            slot[j] = mu
            first[mu] = j
            mu += 1
            for t in range(b_ptr[r * m + j], b_ptr[r * m + j + 1]):
                k = b_idx[t]
                if fmap[k] < 0:
                    fmap[k] = n_used
                    n_used += 1
        if cols.shape[0] < n_used * mu:
            cols = np.empty(n_used * mu, np.float64)
        cv = cols[: n_used * mu]
        cv[:] = 0.0
        for u in range(mu):
            j = first[u]
            for t in range(b_ptr[r * m + j], b_ptr[r * m + j + 1]):
                cv[fmap[b_idx[t]] * mu + u] = b_val[t]
        cu = c[:mu]
        au = acc[:mu]
        for i in range(n):
            if rep_a[i] != i:
                continue
            lo = slot[i] if same else 0  # b is a: this row's distinct index; the columns before it are mirrored
            w = mu - lo
            cw = cu[lo:mu]
            aw = au[lo:mu]
            ai = aa[r * n + i]
            for u in range(w):
                cw[u] = ai + bb[r * m + first[lo + u]]
            t = a_ptr[r * n + i]
            end = a_ptr[r * n + i + 1]
            while t < end:
                hi = (a_idx[t] // kc + 1) * kc  # the end of this feature's block
                started = False
                while t < end and a_idx[t] < hi:
                    f = fmap[a_idx[t]]
                    if f >= 0:
                        x = a_val[t]
                        row = cv[f * mu + lo : f * mu + mu]
                        if started:
                            for u in range(w):
                                aw[u] = aw[u] + x * row[u]
                        else:  # 0 + p is p for every product that matters (a -0 block adds nothing either way)
                            for u in range(w):
                                aw[u] = x * row[u]
                            started = True
                    t += 1
                if started:
                    for u in range(w):
                        cw[u] = cw[u] + (-2.0) * aw[u]
            for j in range(m):
                u = slot[j]
                out[r, i, j] = cu[u] if u >= lo else out[r, first[u], i]
        for i in range(n):
            if rep_a[i] != i:
                for j in range(m):
                    out[r, i, j] = out[r, rep_a[i], j]
        for u in range(mu):  # reset the run's feature map
            j = first[u]
            for t in range(b_ptr[r * m + j], b_ptr[r * m + j + 1]):
                fmap[b_idx[t]] = -1


sparse_sq_dists = _jit(_sparse_sq_dists_py)


# ---------------------------------------------------------------- Euclidean distances of a few features


def _direct_dists_py(a, bt, out):
    """The squared distances of pairwise_euclidean's direct form (D <= 16, float32) for a [R, n, D] and
    b [R, m, D], given as bt = b transposed, [R, D, m]: for each pair the same float32 operations in the
    same order as the eager slices (d2 = 0, d2 += (a_k - b_k)² for k = 0 .. D - 1, each square rounded
    before its addition), in one pass over each output row (vectorised over b's rows) instead of three
    per feature. The caller takes torch.sqrt of them: torch's float32 sqrt on the CPU is not the
    correctly rounded one (28.433014 for sqrt(808.43634), not 28.433016)."""
    m = bt.shape[2]
    for r in range(a.shape[0]):
        for i in range(a.shape[1]):
            row = out[r, i]
            for j in range(m):
                row[j] = np.float32(0.0)
            for k in range(a.shape[2]):
                x = a[r, i, k]
                col = bt[r, k]
                for j in range(m):
                    d = np.float32(x - col[j])
                    row[j] = np.float32(row[j] + np.float32(d * d))


direct_dists = _jit(_direct_dists_py)


# ---------------------------------------------------------------- Hamming distances of symbol sequences

_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)


def _popcount_py(x):
    """The number of set bits of a uint64, portably (the kernels use `_ctpop` where numba is installed)."""
    x = x - ((x >> np.uint64(1)) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return (x * _H01) >> np.uint64(56)


if numba is not None:
    from numba import types
    from numba.extending import intrinsic

    @intrinsic
    def _ctpop(typingctx, x):
        """LLVM's ctpop on an unsigned integer: one popcnt instruction where the CPU has it (LLVM does not
        recognise `_popcount_py`'s form here: measured, no popcnt in the machine code)."""
        if not isinstance(x, types.Integer) or x.signed:
            return None

        def codegen(context, builder, signature, args):
            return builder.ctpop(args[0])

        return x(x), codegen

    _popcount = _ctpop
else:
    _popcount = _popcount_py


def _pack_symbols_py(x, n_symbols, out):
    """Rows of symbols (float32 [N, S], each one of 0 .. n_symbols - 1 <= 3) as 2-bit fields, 32 a word:
    out uint64 [N, ceil(S / 32)], unused fields 0. False (out unfinished) if any value is not such a
    symbol: the one-hot form counts those as differing even from themselves, which fields cannot."""
    steps = x.shape[1]
    top = np.float32(n_symbols)
    good = True
    for i in range(x.shape[0]):
        for w in range(out.shape[1]):
            word = np.uint64(0)
            for t in range(32 * w, min(steps, 32 * w + 32)):  # branch-free: one flag for the whole input
                v = x[i, t]
                ok = (v >= np.float32(0.0)) & (v < top)  # NaN fails too
                v = v if ok else np.float32(0.0)
                c = np.uint64(v)
                good &= ok & (np.float32(c) == v)
                word |= c << np.uint64(2 * (t - 32 * w))
            out[i, w] = word
        if not good:
            return False
    return True


pack_symbols = _jit(_pack_symbols_py)


def _hamming_packed_py(pa, pb, out):
    """out[r, i, j] = the number of positions where rows pa[r, i] and pb[r, j] (`pack_symbols` words,
    uint64 [R, n, W] and [R, m, W]) hold different symbols: fields that differ in either bit."""
    for r in range(pa.shape[0]):
        for i in range(pa.shape[1]):
            for j in range(pb.shape[1]):
                c = np.uint64(0)
                for w in range(pa.shape[2]):
                    x = pa[r, i, w] ^ pb[r, j, w]
                    c += _popcount((x | (x >> np.uint64(1))) & _M1)
                out[r, i, j] = np.float32(c)


hamming_packed = _jit(_hamming_packed_py)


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


def fixed_block(d: int) -> int:
    """The block of features (kc) in which MKL's AVX path (`MKL_CBWR=AVX` on an Intel CPU) sums a float64
    product of width `d`, as `gemm_block` measured it there (design §3.3): one block up to 256 features; below
    511, blocks of half of d (rounded down) rounded up to 4 (300 -> 152, 327 -> 164, 329 -> 164 and a third
    block of one feature, 340 -> 172, 354 -> 180, 500 -> 252); blocks of 256 from there. The "fast" distances
    sum in this order on every CPU."""
    if d < 1:
        raise ValueError(f"fixed_block needs a width of at least 1, got {d}")
    if d <= 256 or d >= 511:
        return 256
    return -(-(d // 2) // 4) * 4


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
                # Two balanced blocks, rounded up to 4 (measured: 300 -> 152, 327 -> 164, 329 -> 164,
                # 340 -> 172, 500 -> 252), then the roundings to 8 of earlier measurements: in order,
                # no repeats; each is checked against baddbmm before it is used.
                tried = dict.fromkeys((256, -(-(d // 2) // 4) * 4, -(-half // 8) * 8, half // 8 * 8, 128, d))
                try:
                    kc = next((c for c in tried if c > 0 and _gemm_check(d, c, 2468 + d)), 0)
                except Exception as e:  # pragma: no cover - a numba that cannot compile here
                    _state["error"] = f"{type(e).__name__}: {e}"
            _state[key] = kc
        return int(_state[key])  # type: ignore[arg-type]
