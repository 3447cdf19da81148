"""I2S / XS arithmetic (torchbc.learners.moments) against the plain-Python order of tests/reference_weights.py.

Every weight is defined operation by operation (the module docstring of
torchbc.learners.moments), so the tests are exact: the kernels equal the
reference bit for bit, dense and CSR input give the same bits, and the own
log / exp / power agree with libm's to the stated accuracy.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference_weights import (
    abs_pow_ref,
    column_sums_ref,
    exp_ref,
    i2s_ref,
    log_ref,
    weights_ref,
    xs_ref,
)

from torchbc.learners import I2S, XS
from torchbc.learners.moments import (
    abs_pow,
    column_mean,
    column_sums,
    column_sums_into,
    exp64,
    integer_exponent,
    log64,
    mean_abs_pow_deviation,
)

PROPS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@numba.njit
def _map_log(x, out):
    for i in range(x.shape[0]):
        out[i] = log64(x[i])


@numba.njit
def _map_exp(x, out):
    for i in range(x.shape[0]):
        out[i] = exp64(x[i])


@numba.njit
def _map_pow(x, lam, int_lam, out):
    for i in range(x.shape[0]):
        out[i] = abs_pow(x[i], lam, int_lam)


def mapped(kernel, x: np.ndarray, *args) -> np.ndarray:
    out = np.empty_like(x)
    kernel(x, *args, out)
    return out


def ulps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    return np.abs(got - want) / np.spacing(np.maximum(np.abs(want), np.finfo(np.float64).tiny))


def same(a, b) -> bool:
    return np.array_equal(np.asarray(a, np.float64).view(np.int64), np.asarray(b, np.float64).view(np.int64))


# --------------------------------------------------------------------------- log, exp, |d|^λ


def test_log_and_exp_are_the_reference_and_within_one_ulp_of_libm() -> None:
    rng = np.random.default_rng(0)
    x = np.exp(rng.uniform(-744, 709, 20_000))
    x = np.r_[x, rng.uniform(0.5, 2.0, 5000), 5e-324, 2.2250738585072014e-308, 0.5, 1.0, 2.0, np.finfo(float).max]
    got = mapped(_map_log, x)
    assert same(got, [log_ref(float(v)) for v in x])
    assert ulps(got, np.log(x)).max() <= 1.0 and got[x == 1.0][0] == 0.0
    y = np.r_[rng.uniform(-745, 709.7, 20_000), rng.uniform(-1, 1, 5000), rng.uniform(-1e-9, 1e-9, 100), 0.0, 710, -746]
    got = mapped(_map_exp, y)
    assert same(got, [exp_ref(float(v)) for v in y])
    with np.errstate(over="ignore"):
        libm = np.exp(y)
    normal = (libm > np.finfo(float).tiny) & np.isfinite(libm)
    assert ulps(got[normal], libm[normal]).max() <= 1.0
    small = libm <= np.finfo(float).tiny
    assert np.abs(got[small] - libm[small]).max() <= 5e-324  # subnormal results: one step
    assert got[y == 0.0][0] == 1.0 and got[y == 710][0] == math.inf and got[y == -746][0] == 0.0


@PROPS
@given(
    d=st.lists(st.floats(-4.0, 4.0, allow_subnormal=True), min_size=1, max_size=30),
    lam=st.one_of(st.integers(0, 32).map(float), st.floats(0.01, 32.0)),
)
def test_abs_pow_is_the_reference(d: list[float], lam: float) -> None:
    x = np.array(d)
    got = mapped(_map_pow, x, lam, integer_exponent(lam))
    assert same(got, [abs_pow_ref(v, lam) for v in d])
    want = np.abs(x) ** lam
    ok = (want > 1e-290) & (want < 1e290)
    # repeated squaring: ≤ λ roundings; exp·log: 1 ulp each, and the rounding of y = λ·log|d| (and log's
    # own ulp, times λ) moves exp(y) by up to ~2·|y| ulps
    bound = 2.0 * lam + 2.0 + 2.0 * np.abs(lam * np.log(np.where(x == 0, 1.0, np.abs(x))))
    assert (ulps(got[ok], want[ok]) <= bound[ok]).all()
    assert (got[x == 0] == (1.0 if lam == 0 else 0.0)).all()


def test_integer_lambdas_take_repeated_squaring() -> None:
    assert [integer_exponent(v) for v in (8.0, 1.0, 0.0, 2.5, 32.0, -1.0)] == [8, 1, 0, -1, 32, -1]
    a = 0.7071067811865476
    x = np.array([a, -a])
    assert same(mapped(_map_pow, x, 8.0, 8), [((a * a) * (a * a)) * ((a * a) * (a * a))] * 2)
    assert same(mapped(_map_pow, x, 3.0, 3), [a * (a * a)] * 2)


# --------------------------------------------------------------------------- column sums and weights


def matrices(draw_rows: np.ndarray) -> list:
    """The same rows dense, as CSR, as CSR with explicit zeros kept, and as CSR with unsorted duplicates."""
    csr = sp.csr_matrix(draw_rows)
    r, c = np.nonzero(np.ones_like(draw_rows))
    explicit = sp.csr_matrix((draw_rows[r, c], (r, c)), shape=draw_rows.shape)  # every entry stored
    coo = sp.coo_matrix(draw_rows)
    half = coo.data / 2  # each value as two stored halves, in reversed order: summed exactly on canonicalisation
    dup = sp.csr_matrix(
        (np.r_[half, half][::-1], (np.r_[coo.row, coo.row][::-1], np.r_[coo.col, coo.col][::-1])),
        shape=draw_rows.shape,
    )
    dup.has_canonical_format = False
    return [draw_rows, csr, explicit, dup]


GRID = 2.0**-26


def grid_rows(rng: np.random.Generator, n: int, d: int, density: float, grid: bool) -> np.ndarray:
    if grid:  # SPIRIT-like: multiples of 2⁻²⁶ in [−2/3, 2/3]
        x = rng.integers(-(2**25), 2**25, size=(n, d)) * GRID
    else:  # arbitrary floats of many magnitudes (sums are inexact: the order shows)
        x = rng.normal(size=(n, d)) * 10.0 ** rng.integers(-3, 4, size=(n, d))
    x = x * (rng.random((n, d)) < density)
    x[rng.random((n, d)) < 0.05] = -0.0
    return x


@PROPS
@given(
    n=st.integers(1, 25),
    d=st.integers(1, 9),
    density=st.floats(0.0, 1.0),
    grid=st.booleans(),
    lam=st.one_of(st.sampled_from([1.0, 2.0, 8.0]), st.floats(0.25, 12.0)),
    seed=st.integers(0, 2**31),
)
def test_sums_and_weights_are_the_reference_for_dense_and_sparse(n, d, density, grid, lam, seed) -> None:
    rng = np.random.default_rng(seed)
    x = grid_rows(rng, n, d, density, grid)
    rows = x.tolist()
    centre = rng.normal(size=d) * (rng.random(d) < 0.8)
    want_sum = column_sums_ref(rows, d)
    want_w = weights_ref(rows, centre.tolist(), lam)
    for m in matrices(x):
        assert same(column_sums(m), want_sum)
        assert same(column_mean(m), [v / n for v in want_sum])
        assert same(mean_abs_pow_deviation(m, centre, lam), want_w)
    start = rng.normal(size=d)
    assert same(column_sums_into(sp.csr_matrix(x), start.copy()), column_sums_ref(rows, d, start.tolist()))


@PROPS
@given(
    n_i=st.integers(1, 12),
    n_s=st.integers(1, 12),
    d=st.integers(1, 9),
    density=st.floats(0.0, 1.0),
    grid=st.booleans(),
    lam=st.one_of(st.sampled_from([1.0, 8.0]), st.floats(0.25, 12.0)),
    seed=st.integers(0, 2**31),
)
def test_i2s_and_xs_are_the_reference_bit_for_bit(n_i, n_s, d, density, grid, lam, seed) -> None:
    rng = np.random.default_rng(seed)
    x = grid_rows(rng, n_i + n_s, d, density, grid)
    y = rng.permutation(np.r_[np.zeros(n_i, int), np.ones(n_s, int)])
    in_s = (y == 1).tolist()
    for cls, ref in ((I2S, i2s_ref), (XS, xs_ref)):
        want = ref(x.tolist(), in_s, lam)
        for m in (x, sp.csr_matrix(x)):
            assert same(cls(lam=lam).fit(m, y).weights_, want), cls.__name__


def test_zero_rows_and_bad_centres_are_refused() -> None:
    with pytest.raises(ValueError, match="at least one row"):
        mean_abs_pow_deviation(np.zeros((0, 3)), np.zeros(3), 8.0)
    with pytest.raises(ValueError, match="centre must have 3 values"):
        mean_abs_pow_deviation(np.zeros((2, 3)), np.zeros(2), 8.0)
    with pytest.raises(ValueError, match="acc must be"):
        column_sums_into(np.zeros((2, 3)), np.zeros(2))
