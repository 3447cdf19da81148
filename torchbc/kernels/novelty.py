"""kNN novelty and the CPU distance kernels: sparse Euclidean, few-feature Euclidean, Hamming (design §3.3, §5.2).

Each kernel computes in a fixed order of its own, stated in its docstring, so its results are the same
bits on every x86-64 CPU and for any thread count (numba without fastmath: no contraction into fused
multiply-adds, no reassociation).
"""

from __future__ import annotations

import numpy as np

from torchbc.kernels.base import _jit, numba


def _insert_py(best, kk, v):
    """v into the ascending list best[:kk] of the kk smallest so far (kept when smaller than the last)."""
    if v < best[kk - 1]:
        m = kk - 1
        while m > 0 and best[m - 1] > v:
            best[m] = best[m - 1]
            m -= 1
        best[m] = v


_insert = _jit(_insert_py, inline=True)


def _knn_py(d, d_arc, sizes, kk, out):
    """`novelty.knn_novelty` from its distance matrices: the mean of each individual's kk (>= 1) smallest
    candidate distances.

    d: float32 [R, P, P] (population; the diagonal is skipped), d_arc: float32 [R, P, A] (archive;
    columns >= sizes[r] skipped). The kk smallest values are kept in ascending order (+inf where there
    are fewer candidates; a NaN distance is never smaller than a kept value, so it never enters). Their
    finite ones are summed sequentially in that ascending order, in float32 from +0.0 (ties are equal
    values, so which of them comes first changes nothing), and the sum is divided by how many were
    finite (at least 1), in float32.
    """
    inf = np.float32(np.inf)
    best = np.empty(kk, np.float32)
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
            total = np.float32(0.0)
            cnt = 0
            for m in range(kk):
                if np.isfinite(best[m]):
                    total = np.float32(total + best[m])
                    cnt += 1
            out[r, i] = np.float32(total / np.float32(max(cnt, 1)))


knn = _jit(_knn_py)


# ---------------------------------------------------------------- sparse Euclidean distances


def _sparse_rows_py(x, ptr, idx, val, norms):
    """The nonzero features of the rows of x ([N, D], float32 or float64) as CSR: ptr [N + 1], idx (the
    feature), val (its value, in val's dtype: the arithmetic's), and each row's squared norm in norms (of
    val's dtype): the sequential sum, from +0.0, of the squares of the row's nonzero values in feature
    order. NaN counts as nonzero (so a NaN feature makes the norm NaN), ±0 as zero (a square of ±0 is +0,
    and adding +0 to a sum >= +0 changes no bit). Returns 0, or 2 if the nonzeros do not fit in idx (the
    caller retries with room for all)."""
    n, d = x.shape
    cap = idx.shape[0]
    nnz = 0
    for i in range(n):
        ptr[i] = nnz
        norms[i] = 0.0
        s = norms[i]
        row = x[i]
        for k0 in range(0, d, 16):  # skip all-zero chunks with one vectorised test (SPIRIT rows are ~95 % zeros)
            k1 = min(k0 + 16, d)
            chunk = row[k0:k1]
            hit = False
            for q in range(k1 - k0):
                hit |= chunk[q] != 0.0  # NaN too
            if not hit:
                continue
            for k in range(k0, k1):
                if row[k] != 0.0:
                    if nnz == cap:
                        return 2
                    idx[nnz] = k
                    val[nnz] = row[k]
                    v = val[nnz]
                    s = s + v * v
                    nnz += 1
        norms[i] = s
    ptr[n] = nnz
    return 0


sparse_rows = _jit(_sparse_rows_py)


def _same_rows_py(ptr, idx, val, first, count, rep, key):
    """rep[i] = the first of rows first .. first + count - 1 (CSR, local index) with row i's exact contents.

    Identical behaviours are common (agents that spin in place, or push into one wall): ~40 % of a
    population's rows repeat an earlier row (measured on complex and complex_open_forest searches).
    Values compare as floats: equal nonzero floats have equal bits, and a NaN equals nothing (such a row
    is its own).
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


def _dist32_py(v):
    """float32(sqrt(max(v, 0))) of a squared distance (IEEE sqrt, then one rounding to float32); NaN gives
    the one quiet NaN float32(nan), whatever v's payload."""
    if v >= 0.0:
        return np.float32(np.sqrt(v))
    if v < 0.0:
        return np.float32(0.0)
    return np.float32(np.nan)


_dist32 = _jit(_dist32_py, inline=True)


def _sparse_dists_py(a_ptr, a_idx, a_val, aa, b_ptr, b_idx, b_val, bb, n, m, d, out, same=False):
    """Euclidean distances out[r, i, j] (float32 [R, n, m]) between the rows of a and b given as CSR rows
    (`sparse_rows`; run r's rows r·n ... of a, r·m ... of b) with their squared norms aa [R·n], bb [R·m],
    in the arithmetic of the values' dtype (float64; float32 for SpiritBC(precision="float32")), in this
    fixed order:

        dot = +0.0; dot = dot + a_k · b_k for each feature k nonzero in both rows, k ascending
        d² = (|a|² + |b|²) − (dot + dot)                  (dot + dot is 2·dot exactly)
        out = float32(sqrt(d²)) if d² >= 0, +0.0 if d² < 0, NaN if d² is NaN

    A float32 × float32 product is exact in float64, and adding a product that is ±0 to a sum that
    started at +0.0 changes no bit (a round-to-nearest sum is −0 only if every term is), so the kernel may
    add the products of a row's nonzero features with b's values whatever they are (zeros included)
    and skip the features no row of b uses: the same sum. The exception is a non-finite feature of a
    (∞ · 0 is NaN), whose products are formed only with b's nonzero values: so non-finite inputs give
    what the formula over common nonzero features gives (an ∞ or NaN feature makes its row's norm ∞ or
    NaN, so d² is ∞ or NaN; ∞ − ∞ is NaN), symmetric in a and b, whatever the other rows hold.

    Per run, b's distinct rows are laid out densely over the features any of them uses (`cols`: [used
    feature, distinct row]), so each nonzero of a row of a updates all its outputs in one contiguous
    (vectorised) pass, in the order above for each output. Rows repeated within a run (_same_rows: ~40 %
    of a population's) are computed once and copied: an output depends only on its two rows' contents and
    the fixed order. With `same` (b is a: the same CSR rows and norms) only the outputs on and above the
    diagonal of the distinct rows are computed and the rest mirrored: out[i, j] and out[j, i] add the
    same norms (one addition: commutative) and the same products (commutative) in the same feature order,
    so they have the same bits.
    """
    n_runs = out.shape[0]
    fmap = np.full(d, -1, np.int64)  # feature -> its row in cols, for the run's used features
    cols = np.empty(0, b_val.dtype)
    c = np.empty(m, aa.dtype)
    acc = np.empty(m, aa.dtype)
    res = np.empty(m, np.float32)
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
            cols = np.empty(n_used * mu, b_val.dtype)
        cv = cols[: n_used * mu]
        cv[:] = 0.0
        for u in range(mu):
            j = first[u]
            for t in range(b_ptr[r * m + j], b_ptr[r * m + j + 1]):
                cv[fmap[b_idx[t]] * mu + u] = b_val[t]
        for i in range(n):
            if rep_a[i] != i:
                continue
            lo = slot[i] if same else 0  # b is a: this row's distinct index; the columns before it are mirrored
            w = mu - lo
            cw = c[lo:mu]
            aw = acc[lo:mu]
            rw = res[lo:mu]
            ai = aa[r * n + i]
            for u in range(w):
                cw[u] = ai + bb[r * m + first[lo + u]]
                aw[u] = 0.0
            for t in range(a_ptr[r * n + i], a_ptr[r * n + i + 1]):
                f = fmap[a_idx[t]]
                if f < 0:  # no row of b has this feature
                    continue
                x = a_val[t]
                row = cv[f * mu + lo : f * mu + mu]
                if np.isfinite(x):
                    for u in range(w):
                        aw[u] = aw[u] + x * row[u]
                else:  # ∞ or NaN: only with b's nonzero values (∞ · 0 would be NaN)
                    for u in range(w):
                        y = row[u]
                        if y != 0.0:
                            aw[u] = aw[u] + x * y
            for u in range(w):
                rw[u] = _dist32(cw[u] - (aw[u] + aw[u]))
            for j in range(m):
                u = slot[j]
                out[r, i, j] = res[u] if u >= lo else out[r, first[u], i]
        for i in range(n):
            if rep_a[i] != i:
                for j in range(m):
                    out[r, i, j] = out[r, rep_a[i], j]
        for u in range(mu):  # reset the run's feature map
            j = first[u]
            for t in range(b_ptr[r * m + j], b_ptr[r * m + j + 1]):
                fmap[b_idx[t]] = -1


sparse_dists = _jit(_sparse_dists_py)


# ---------------------------------------------------------------- Euclidean distances of a few features


def _direct_dists_py(a, bt, out):
    """pairwise_euclidean's direct form (D <= 16, float32) for a [R, n, D] and b [R, m, D], given as
    bt = b transposed, [R, D, m]: for each pair, in float32, d² = +0.0, then d² = d² + (a_k − b_k)² for
    k = 0 .. D − 1 (each difference and square rounded to float32 before the addition), then
    out = sqrt(d²) (IEEE float32 sqrt, correctly rounded), in one pass over each output row (vectorised
    over b's rows). NaN and ∞ propagate as these operations do (∞ − ∞ is NaN)."""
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
            for j in range(m):
                row[j] = np.sqrt(row[j])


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
