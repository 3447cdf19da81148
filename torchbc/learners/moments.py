"""The float64 arithmetic of I2S and XS (design §7.2) in a fixed order of our own: numba kernels.

A learned weight `w[k] = mean_s |s[k] − c[k]|^λ` is a result (it shapes every distance of the
learned BC), so it must have the same bits on every CPU, for dense and for CSR input, and under
`partial_fit`. Library reductions (numpy / torch sums, scipy's sparse mean) and `pow` from libm
cannot promise that, so every value that reaches a weight is computed here, in this order:

- **Column sums** (`column_sums_into`): for each column, its non-zero entries added to the
  accumulator one at a time in row order (`acc = acc + x[i, k]`, i ascending). Zeros are skipped,
  which changes no bit of a sum that started from +0.0, and makes a CSR matrix (whose unstored
  entries are zeros) give exactly the bits of the same matrix dense. The accumulator is passed in,
  so a stream of chunks continues one sum: chunk by chunk is the sum of the concatenation.
- **Column means**: the column sum over the row count, one correctly rounded division.
- **Mean |x − c|^λ** (`mean_abs_pow_deviation`): for each column, `acc` = the terms
  `|x[i, k] − c[k]|^λ` of its non-zero entries added in row order from +0.0; then
  `acc + n_zero[k] · |c[k]|^λ` for the column's zero entries (one product, added last), over the
  row count. Dense and CSR input take the same path, so they give the same bits.
- **|d|^λ** (`abs_pow`): for a non-negative integer λ (the default λ = 8 among them) by
  repeated squaring: `r = 1; b = |d|; e = λ`; while e: if e odd `r = r · b`; `e >>= 1`; if e
  `b = b · b`. So λ = 8 is `((d²)²)²`, three roundings. Otherwise `exp64(λ · log64(|d|))` (0 for
  d = 0), with `log64` and `exp64` below: FreeBSD's / musl's `log` and `exp` algorithms (minimax
  polynomials, argument reduction by `ln 2` split in a high and a low part) written out with IEEE
  `+ − × ÷` only, float64 and no libm, so no library can change them. Both are within 1 ulp of
  the true function; the product `λ·log|d|` carries a relative error of 2⁻⁵³ that `exp` turns into
  about `|λ·log|d|| · 2⁻⁵³` relative error of the power (≤ 6e-14 for SPIRIT values ≥ 2⁻²⁶ and
  λ ≤ 32). `math.frexp` and `math.ldexp` only take a float apart and put it together (exact).

The kernels run with numba's default IEEE semantics (no fastmath, so no fused multiply-add).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from torchbc.errors import UsageError
from torchbc.kernels.base import _jit

# --------------------------------------------------------------------------- log and exp (float64)

_LN2_HI = 6.93147180369123816490e-01  # ln 2's high 32 bits: k · _LN2_HI is exact for |k| < 2²⁰
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e00
_SQRT_HALF = 0.70710678118654752440
_LG1, _LG2, _LG3 = 6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01
_LG4, _LG5, _LG6 = 2.222219843214978396e-01, 1.818357216161805012e-01, 1.531383769920937332e-01
_LG7 = 1.479819860511658591e-01
_P1, _P2, _P3 = 1.66666666666666019037e-01, -2.77777777770155933842e-03, 6.61375632143793436117e-05
_P4, _P5 = -1.65339022054652515390e-06, 4.13813679705723846039e-08
_EXP_MAX, _EXP_MIN = 7.09782712893383973096e02, -7.45133219101941108420e02


def _log64_py(x: float) -> float:
    """ln(x) for a finite x > 0: x = m·2^k with m in [√½, √2), f = m − 1, s = f/(2 + f),
    ln(m) = f − f²/2 + s·(f²/2 + R(s²)) with FreeBSD's minimax R, plus k·ln 2 in two parts."""
    m, k = math.frexp(x)  # x = m·2^k, m in [0.5, 1): exact
    if m < _SQRT_HALF:
        m = m * 2.0
        k = k - 1
    f = m - 1.0  # exact (Sterbenz)
    hfsq = 0.5 * f * f
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    t1 = w * (_LG2 + w * (_LG4 + w * _LG6))
    t2 = z * (_LG1 + w * (_LG3 + w * (_LG5 + w * _LG7)))
    r = t2 + t1
    dk = float(k)
    return s * (hfsq + r) + dk * _LN2_LO - hfsq + f + dk * _LN2_HI


log64 = _jit(_log64_py, inline=True)


def _exp64_py(x: float) -> float:
    """e^x for a finite x: x = k·ln 2 + r with |r| ≤ ½ ln 2 (k·ln 2 in two parts), e^r from
    FreeBSD's minimax rational form, times 2^k; +inf above ln(max float64), 0 below the subnormals."""
    if x > _EXP_MAX:
        return math.inf
    if x < _EXP_MIN:
        return 0.0
    if abs(x) > 0.5 * _LN2_HI:
        k = int(_INV_LN2 * x + (0.5 if x >= 0.0 else -0.5))  # the nearest integer to x / ln 2
        hi = x - k * _LN2_HI
        lo = k * _LN2_LO
        r = hi - lo
    else:
        k = 0
        hi = x
        lo = 0.0
        r = x
    rr = r * r
    c = r - rr * (_P1 + rr * (_P2 + rr * (_P3 + rr * (_P4 + rr * _P5))))
    y = 1.0 + (r * c / (2.0 - c) - lo + hi)
    return y if k == 0 else math.ldexp(y, k)


exp64 = _jit(_exp64_py, inline=True)


def _abs_pow_py(d: float, lam: float, int_lam: int) -> float:
    """|d|^λ as the module docstring says: repeated squaring when int_lam ≥ 0 (then λ = int_lam),
    else exp64(λ · log64|d|), 0 at d = 0."""
    a = abs(d)
    if int_lam >= 0:
        r = 1.0
        b = a
        e = int_lam
        while e > 0:
            if e & 1:
                r = r * b
            e = e >> 1
            if e > 0:
                b = b * b
        return r
    if a == 0.0:
        return 0.0
    return exp64(lam * log64(a))


abs_pow = _jit(_abs_pow_py, inline=True)


# --------------------------------------------------------------------------- column reductions


def _dense_sums_py(x, acc):
    for i in range(x.shape[0]):
        for k in range(x.shape[1]):
            v = x[i, k]
            if v != 0.0:
                acc[k] = acc[k] + v


_dense_sums = _jit(_dense_sums_py)


def _csr_sums_py(data, indices, indptr, acc):
    for i in range(indptr.shape[0] - 1):
        for p in range(indptr[i], indptr[i + 1]):
            v = data[p]
            if v != 0.0:
                acc[indices[p]] = acc[indices[p]] + v


_csr_sums = _jit(_csr_sums_py)


def _dense_pow_py(x, centre, lam, int_lam, acc, nonzero):
    for i in range(x.shape[0]):
        for k in range(x.shape[1]):
            v = x[i, k]
            if v != 0.0:
                acc[k] = acc[k] + abs_pow(v - centre[k], lam, int_lam)
                nonzero[k] += 1


_dense_pow = _jit(_dense_pow_py)


def _csr_pow_py(data, indices, indptr, centre, lam, int_lam, acc, nonzero):
    for i in range(indptr.shape[0] - 1):
        for p in range(indptr[i], indptr[i + 1]):
            v = data[p]
            if v != 0.0:
                k = indices[p]
                acc[k] = acc[k] + abs_pow(v - centre[k], lam, int_lam)
                nonzero[k] += 1


_csr_pow = _jit(_csr_pow_py)


def _finish_pow_py(acc, nonzero, centre, lam, int_lam, n, out):
    for k in range(acc.shape[0]):
        n_zero = n - nonzero[k]
        total = acc[k]
        if n_zero > 0:
            total = total + float(n_zero) * abs_pow(centre[k], lam, int_lam)
        out[k] = total / float(n)


_finish_pow = _jit(_finish_pow_py)


def _rows(x: "np.ndarray | sp.spmatrix") -> "np.ndarray | sp.csr_matrix":
    """float64 C-contiguous dense rows, or a canonical float64 CSR matrix (sorted, no duplicate entries)."""
    if sp.issparse(x):
        csr = sp.csr_matrix(x, dtype=np.float64)
        if not csr.has_canonical_format:
            csr = csr.copy()
            csr.sum_duplicates()
        return csr
    return np.ascontiguousarray(x, dtype=np.float64)


def column_sums_into(x: "np.ndarray | sp.spmatrix", acc: np.ndarray) -> np.ndarray:
    """`acc` (float64 [D], updated in place and returned) plus the column sums of `x`, in row order."""
    x = _rows(x)
    if x.shape[1] != acc.shape[0] or acc.dtype != np.float64 or not acc.flags.c_contiguous:
        raise UsageError(f"acc must be C-contiguous float64 [{x.shape[1]}], got {acc.dtype} {acc.shape}")
    if sp.issparse(x):
        _csr_sums(x.data, x.indices.astype(np.int64), x.indptr.astype(np.int64), acc)
    elif x.size:
        _dense_sums(x, acc)
    return acc


def column_sums(x: "np.ndarray | sp.spmatrix") -> np.ndarray:
    """float64 [D]: the column sums of `x` from +0.0, in row order (dense and CSR give the same bits)."""
    return column_sums_into(x, np.zeros(x.shape[1]))


def column_mean(x: "np.ndarray | sp.spmatrix") -> np.ndarray:
    """float64 [D]: the mean of the rows of a dense or sparse matrix (`column_sums` over the row count)."""
    return column_sums(x) / float(x.shape[0])


def integer_exponent(lam: float) -> int:
    """λ as an int when it is a non-negative integer (the repeated-squaring path), else −1."""
    lam = float(lam)
    return int(lam) if lam >= 0.0 and lam.is_integer() and lam <= 1024 else -1


def mean_abs_pow_deviation(rows: "np.ndarray | sp.spmatrix", centre: np.ndarray, lam: float) -> np.ndarray:
    """float64 [D]: `mean_i |rows[i, k] − centre[k]|^λ` for every column k, in the module docstring's order.

    A column's zero entries (unstored or stored, dense or CSR) contribute `n_zero · |centre|^λ`,
    added after the terms of its non-zero entries.
    """
    x = _rows(rows)
    n, d = x.shape
    centre = np.ascontiguousarray(centre, dtype=np.float64).reshape(-1)
    if centre.shape != (d,):
        raise UsageError(f"centre must have {d} values, got {centre.shape}")
    if n == 0:
        raise UsageError(f"mean_abs_pow_deviation needs at least one row, got shape {x.shape}")
    lam, int_lam = float(lam), integer_exponent(lam)
    acc, nonzero, out = np.zeros(d), np.zeros(d, np.int64), np.empty(d)
    if sp.issparse(x):
        _csr_pow(x.data, x.indices.astype(np.int64), x.indptr.astype(np.int64), centre, lam, int_lam, acc, nonzero)
    elif x.size:
        _dense_pow(x, centre, lam, int_lam, acc, nonzero)
    _finish_pow(acc, nonzero, centre, lam, int_lam, n, out)
    return out
