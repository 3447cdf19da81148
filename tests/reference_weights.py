"""A plain-Python reading of I2S / XS's arithmetic order (torchbc.learners.moments): the oracle in the tests.

Written from the module docstring, independently of the kernels, on Python floats
(IEEE float64, each operation correctly rounded, no fused multiply-add), with the
rows as lists of lists (a zero entry is simply a zero): column sums add the
non-zero entries in row order from +0.0; the weight of a column is the sum of the
terms of its non-zero entries in row order, plus `n_zero · |c|^λ`, over the row
count; `|d|^λ` is repeated squaring for a non-negative integer λ, else
exp(λ·log|d|) with FreeBSD's log and exp written out.
"""

from __future__ import annotations

import math

LN2_HI, LN2_LO, INV_LN2 = 6.93147180369123816490e-01, 1.90821492927058770002e-10, 1.44269504088896338700e00
LG = [
    6.666666666666735130e-01,
    3.999999999940941908e-01,
    2.857142874366239149e-01,
    2.222219843214978396e-01,
    1.818357216161805012e-01,
    1.531383769920937332e-01,
    1.479819860511658591e-01,
]
P = [
    1.66666666666666019037e-01,
    -2.77777777770155933842e-03,
    6.61375632143793436117e-05,
    -1.65339022054652515390e-06,
    4.13813679705723846039e-08,
]


def log_ref(x: float) -> float:
    m, k = math.frexp(x)
    if m < 0.70710678118654752440:
        m, k = m * 2.0, k - 1
    f = m - 1.0
    hfsq = 0.5 * f * f
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    t1 = w * (LG[1] + w * (LG[3] + w * LG[5]))
    t2 = z * (LG[0] + w * (LG[2] + w * (LG[4] + w * LG[6])))
    return s * (hfsq + (t2 + t1)) + k * LN2_LO - hfsq + f + k * LN2_HI


def exp_ref(x: float) -> float:
    if x > 7.09782712893383973096e02:
        return math.inf
    if x < -7.45133219101941108420e02:
        return 0.0
    k, hi, lo = 0, x, 0.0
    if abs(x) > 0.5 * LN2_HI:
        k = int(INV_LN2 * x + (0.5 if x >= 0 else -0.5))
        hi, lo = x - k * LN2_HI, k * LN2_LO
    r = hi - lo
    rr = r * r
    c = r - rr * (P[0] + rr * (P[1] + rr * (P[2] + rr * (P[3] + rr * P[4]))))
    y = 1.0 + (r * c / (2.0 - c) - lo + hi)
    return math.ldexp(y, k)


def abs_pow_ref(d: float, lam: float) -> float:
    a = abs(d)
    if lam >= 0 and float(lam).is_integer():
        r, b, e = 1.0, a, int(lam)
        while e:
            if e & 1:
                r = r * b
            e >>= 1
            if e:
                b = b * b
        return r
    return 0.0 if a == 0.0 else exp_ref(lam * log_ref(a))


def column_sums_ref(rows: "list[list[float]]", d: int, start: "list[float] | None" = None) -> "list[float]":
    acc = [0.0] * d if start is None else list(start)
    for row in rows:
        for k, v in enumerate(row):
            if v != 0.0:
                acc[k] = acc[k] + v
    return acc


def weights_ref(rows: "list[list[float]]", centre: "list[float]", lam: float) -> "list[float]":
    """mean_i |rows[i][k] − centre[k]|^λ per column, in the kernels' order."""
    n, out = len(rows), []
    for k, c in enumerate(centre):
        acc, n_zero = 0.0, 0
        for row in rows:
            if row[k] != 0.0:
                acc = acc + abs_pow_ref(row[k] - c, lam)
            else:
                n_zero += 1
        if n_zero:
            acc = acc + n_zero * abs_pow_ref(c, lam)
        out.append(acc / n)
    return out


def i2s_ref(rows: "list[list[float]]", in_s: "list[bool]", lam: float) -> "list[float]":
    initial = [r for r, s in zip(rows, in_s) if not s]
    centre = [v / len(initial) for v in column_sums_ref(initial, len(rows[0]))]
    return weights_ref([r for r, s in zip(rows, in_s) if s], centre, lam)


def xs_ref(rows: "list[list[float]]", in_s: "list[bool]", lam: float) -> "list[float]":
    success = [r for r, s in zip(rows, in_s) if s]
    centre = [v / len(success) for v in column_sums_ref(success, len(rows[0]))]
    return weights_ref(success, centre, lam)
