"""tanh of our own: a fixed float64 formula, the same float32 on every CPU (design §3.3).

A float32 `torch.tanh` on the CPU is MKL's or Sleef's vector code, whose last bit depends on the
CPU and the library's code path; libm's differs again. The DNN step's activations must not, so
`tanh32` computes tanh from + − × ÷ alone (IEEE, correctly rounded everywhere; numba compiles
without fastmath, so no fused multiply-adds are formed), in float64, and rounds once to float32:

    t = 2|x|;  k = round(t / ln 2);  r = t − k·ln2_hi − k·ln2_lo      (|r| ≤ ln 2 / 2, Cody–Waite)
    e = expm1(r) by its Taylor polynomial to degree 12 (Horner)
    E = 2^k·e + (2^k − 1)                                              (= e^t − 1, no cancellation)
    tanh|x| = E / (E + 2),  with the sign of x;  ±1 for |x| ≥ 20, x itself for ±0 and NaN.

The float64 result is within a few float64 ulps of the true value, so after rounding it is
the correctly rounded float32 except where the true value lies within ~1e-15 of a midpoint,
and always within 1 ulp of `torch.tanh` (tested). `tanh32_reference` is the same formula in
plain NumPy float64 scalars, the tests' oracle for the compiled one (bit for bit).
"""

from __future__ import annotations

import numpy as np

from torchbc.kernels.base import _jit

_LN2_HI = 6.93147180369123816490e-01  # ln 2 split so that k·_LN2_HI is exact for |k| < 2**20 (fdlibm)
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e00
# 1/n! for n = 12 .. 2: expm1(r) = r·(1 + r/2·(1 + r/3·(…))) written as a polynomial in r
_C = (
    2.08767569878680989792e-09,
    2.50521083854417187751e-08,
    2.75573192239858906526e-07,
    2.75573192239858906526e-06,
    2.48015873015873015873e-05,
    1.98412698412698412698e-04,
    1.38888888888888888889e-03,
    8.33333333333333333333e-03,
    4.16666666666666666667e-02,
    1.66666666666666666667e-01,
    5.00000000000000000000e-01,
)
_C12, _C11, _C10, _C9, _C8, _C7, _C6, _C5, _C4, _C3, _C2 = _C


def _tanh64_py(x):
    """tanh(x) of a float64 x by the module's formula (float64)."""
    if x != x or x == 0.0:  # NaN, ±0: themselves
        return x
    a = -x if x < 0.0 else x
    if a >= 20.0:
        y = 1.0
    else:
        t = a + a
        k = int(t * _INV_LN2 + 0.5)
        r = (t - k * _LN2_HI) - k * _LN2_LO
        p = _C12
        p = p * r + _C11
        p = p * r + _C10
        p = p * r + _C9
        p = p * r + _C8
        p = p * r + _C7
        p = p * r + _C6
        p = p * r + _C5
        p = p * r + _C4
        p = p * r + _C3
        p = p * r + _C2
        e = r + (r * r) * p  # expm1(r)
        if k > 0:
            s = float(1 << k)
            e = s * e + (s - 1.0)
        y = e / (e + 2.0)
    return -y if x < 0.0 else y


_tanh64 = _jit(_tanh64_py, inline=True)


def _tanh32_py(x):
    """float32 tanh(x) of a float32 x: the float64 formula, rounded once."""
    return np.float32(_tanh64(np.float64(x)))


tanh32 = _jit(_tanh32_py, inline=True)


def _tanh_into_py(x, out):
    """out[i] = tanh32(x[i]) for float32 arrays."""
    for i in range(x.shape[0]):
        out[i] = tanh32(x[i])


tanh_into = _jit(_tanh_into_py)


def tanh32_reference(x: float) -> np.float32:
    """tanh32's formula in NumPy float64 scalars (uncompiled): the tests' oracle for the kernel."""
    return np.float32(_tanh64_py(np.float64(np.float32(x))))


def tanh(x: np.ndarray) -> np.ndarray:
    """float32 tanh32 of every entry of a float32 array (any shape), as a new array."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    out = np.empty_like(x)
    tanh_into(x.reshape(-1), out.reshape(-1))
    return out
