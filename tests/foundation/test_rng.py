"""The per-run random streams (torchbc.rng.RunRandom) against the plain reference of tests/reference_rng.py.

A run's uniforms are defined value by value (design §5.4), so every test is exact:
the same bits as the definition on Python ints, for any keys and any way of
splitting the draws into shapes; subsets and extensions continue the same
streams; and a run's numbers do not depend on which other runs share its batch.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference_rng import ReferenceStream, mix64_py, uniforms_np, uniforms_py

from torchbc.rng import RunRandom, SplitMix64, mix64, run_seed

PROPS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
KEYS = st.integers(0, 2**64 - 1)


def bits(x: torch.Tensor) -> np.ndarray:
    return x.contiguous().numpy().view(np.int32)


def test_mix64_is_splitmix64() -> None:
    # SplitMix64 from state 0 (Steele, Lea & Flood 2014; the reference C code's first outputs)
    g = SplitMix64(0)
    assert [g.next_u64() for _ in range(3)] == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]
    assert all(mix64(z) == mix64_py(z) for z in (0, 1, 2**63, 2**64 - 1, 0x0123456789ABCDEF))


@PROPS
@given(key=KEYS, start=st.integers(0, 2**40), n=st.integers(0, 50))
def test_numpy_reference_is_the_definition(key: int, start: int, n: int) -> None:
    want = np.array(uniforms_py(key, start, n), dtype=np.float64)
    got = uniforms_np(key, start, n)
    assert got.dtype == np.float32 and np.array_equal(got.astype(np.float64), want)


@PROPS
@given(
    keys=st.lists(KEYS, min_size=1, max_size=4),
    sizes=st.lists(st.integers(0, 70), max_size=6),
)
def test_draws_are_the_definition_bit_for_bit_however_split(keys: list[int], sizes: list[int]) -> None:
    ours, at = RunRandom(keys), 0
    for n in sizes:
        got = ours.rand(n)
        assert got.shape == (len(keys), n) and got.dtype == torch.float32
        for r, key in enumerate(keys):
            assert got[r].tolist() == uniforms_py(key, at, n)
        at += n
    assert ours.positions == [at] * len(keys)


@PROPS
@given(key=KEYS, n1=st.integers(0, 3000), n2=st.integers(0, 3000))
def test_n1_then_n2_is_n1_plus_n2(key: int, n1: int, n2: int) -> None:
    split = RunRandom([key, key ^ 1])
    whole = RunRandom([key, key ^ 1]).rand(n1 + n2)
    assert np.array_equal(bits(torch.cat([split.rand(n1), split.rand(n2)], 1)), bits(whole))
    assert np.array_equal(bits(whole[0]), uniforms_np(key, 0, n1 + n2).view(np.int32))


def test_shapes_fill_each_row_in_order() -> None:
    keys = [run_seed(0, t) for t in range(3)]
    ours, refs = RunRandom(keys), [ReferenceStream(k) for k in keys]
    for shape in ((4,), (10, 2, 33), (0,), (2, 0), ()):
        got = ours.rand(*shape)
        assert got.shape == (3, *shape)
        assert torch.equal(got, torch.stack([r.rand(*shape) for r in refs]))
    assert RunRandom([]).rand(5).shape == (0, 5)


def test_values_are_24_bit_and_in_the_unit_interval() -> None:
    u = RunRandom([run_seed(1, t) for t in range(8)]).rand(20_000).numpy().astype(np.float64)
    assert (u >= 0).all() and (u < 1).all()
    assert np.array_equal(u * 2**24, np.floor(u * 2**24))  # multiples of 2⁻²⁴
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.005


def test_subset_shares_and_continues_the_streams() -> None:
    keys = [11, 2**63 + 5, 0]
    ours = RunRandom(keys)
    ours.rand(7)
    sub = ours.subset([2, 0])
    assert len(sub) == 2
    assert sub.rand(5)[0].tolist() == uniforms_py(0, 7, 5)  # a subset draws on from where the streams are
    after = ours.rand(3)  # and its draws advanced the streams of `ours` too
    assert after[2].tolist() == uniforms_py(0, 12, 3)
    assert after[0].tolist() == uniforms_py(11, 12, 3)
    assert after[1].tolist() == uniforms_py(2**63 + 5, 7, 3)
    assert ours.positions == [15, 10, 15] and sub.positions == [15, 15]
    nested = sub.subset([1])
    assert nested.rand(1)[0].tolist() == uniforms_py(11, 15, 1)


def test_extend_appends_streams_where_they_are() -> None:
    a, b = RunRandom([1, 2, 3]), RunRandom([9])
    a.rand(4)
    b.rand(6)
    a = a.subset([2, 0])
    a.extend(b)
    assert len(a) == 3 and a.positions == [4, 4, 6]
    got = a.rand(2)
    assert [got[j].tolist() for j in range(3)] == [uniforms_py(3, 4, 2), uniforms_py(1, 4, 2), uniforms_py(9, 6, 2)]


@PROPS
@given(
    keys=st.lists(KEYS, min_size=2, max_size=5, unique=True),
    order=st.randoms(use_true_random=False),
    n=st.integers(1, 300),
)
def test_a_runs_numbers_do_not_depend_on_its_batch(keys: list[int], order, n: int) -> None:
    alone = {k: RunRandom([k]).rand(n, 3)[0] for k in keys}
    shuffled = list(keys)
    order.shuffle(shuffled)
    batch = RunRandom(shuffled).rand(n, 3)
    for j, k in enumerate(shuffled):
        assert torch.equal(batch[j], alone[k])


def test_keys_are_reduced_mod_2_64_and_the_device_is_kept() -> None:
    assert torch.equal(RunRandom([2**64 + 3]).rand(9), RunRandom([3]).rand(9))
    r = RunRandom([1], device="cpu")
    assert r.rand(2).device == torch.device("cpu") and r.subset([0]).device == torch.device("cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_cuda_draws_are_the_cpus() -> None:
    assert torch.equal(RunRandom([1, 2], "cuda").rand(5).cpu(), RunRandom([1, 2]).rand(5))
