"""tanh32 (torchbc.kernels.tanh): our own formula, the same float32 everywhere, within 1 ulp of torch."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchbc.kernels.tanh import tanh, tanh32_reference


def spread(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    parts = [
        rng.normal(0, 3, n),
        rng.uniform(-21, 21, n),
        10.0 ** rng.uniform(-45, 1.4, n) * rng.choice([-1, 1], n),
    ]
    bits = rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32).view(np.float32)  # any bit pattern
    return np.concatenate([np.concatenate(parts).astype(np.float32), bits])


def ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance in float32 steps between finite a and b (sign-magnitude ordered as integers)."""
    ia, ib = a.view(np.int32).astype(np.int64), b.view(np.int32).astype(np.int64)
    ia = np.where(ia < 0, -(ia & 0x7FFFFFFF), ia)
    ib = np.where(ib < 0, -(ib & 0x7FFFFFFF), ib)
    return np.abs(ia - ib)


def test_within_one_ulp_of_torch() -> None:
    x = spread(500_000, 0)
    ours, theirs = tanh(x), torch.tanh(torch.from_numpy(x)).numpy()
    ok = np.isfinite(x)
    assert ulps(ours[ok], theirs[ok]).max() <= 1
    assert np.array_equal(np.isnan(ours), np.isnan(theirs))


def test_close_to_the_correctly_rounded_value() -> None:
    """Rounded once from a float64 formula: off the float64 tanh rounded to float32 on almost no input."""
    x = spread(200_000, 1)
    x = x[np.isfinite(x)]
    ours, best = tanh(x), np.tanh(x.astype(np.float64)).astype(np.float32)
    assert ulps(ours, best).max() <= 1
    assert float(np.mean(ours != best)) < 1e-5


def test_special_values() -> None:
    x = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e-45, -1e-45, 20.0, -20.0, 9.1, 3.4e38], np.float32)
    y = tanh(x)
    assert y[0] == 0 and not np.signbit(y[0]) and y[1] == 0 and np.signbit(y[1])
    assert y[2] == 1 and y[3] == -1 and np.isnan(y[4])
    assert y[5] == x[5] and y[6] == x[6]
    assert y[7] == 1 and y[8] == -1 and y[9] == 1 and y[10] == 1
    y = tanh(spread(10_000, 2))
    assert np.all(np.abs(y[~np.isnan(y)]) <= 1)


@settings(max_examples=200, deadline=None)
@given(st.floats(width=32, allow_nan=True, allow_infinity=True))
def test_the_kernel_is_the_plain_formula(v: float) -> None:
    """The compiled tanh equals the same formula in NumPy float64 scalars, bit for bit: no fused
    multiply-adds or other reassociation in the compiled code."""
    got = tanh(np.array([v], np.float32))[0]
    want = tanh32_reference(v)
    assert got.view(np.int32) == want.view(np.int32) or (np.isnan(got) and np.isnan(want))


def test_the_kernel_is_the_plain_formula_on_a_spread() -> None:
    x = spread(2_000, 3)
    want = np.array([tanh32_reference(v) for v in x], np.float32)
    got = tanh(x)
    same = (got.view(np.int32) == want.view(np.int32)) | (np.isnan(got) & np.isnan(want))
    assert same.all()
