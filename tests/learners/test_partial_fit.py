"""Incremental BC learning (design §7.5): `partial_fit` in every learner.

I2S and XS keep running statistics, and after any chunking of the data their
weights equal `fit` on the concatenation bit for bit, dense or sparse, on the
SPIRIT grid or off it (torchbc.learners.moments: one sum in row order). The autoencoder trains on a reservoir-sampled
replay buffer, deterministically for a seed. Every learner can be saved after
any chunk and continued after loading as if it had never been saved; files
written without a stream (by `fit`, or before partial_fit existed) still load,
and `partial_fit` on them is a UsageError naming the file.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from cli_helpers import ROOT
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.exceptions import NotFittedError

from torchbc.core.rollout import rollout
from torchbc.core.sim import TablePolicy, World
from torchbc.errors import UsageError
from torchbc.learners import I2S, XS, SpiritAutoencoder, get_learner, load_learner, make_learner, save_learner
from torchbc.learners.autoencoder import _input_rows, reservoir
from torchbc.learners.dataset import BehaviourSet
from torchbc.maze import get_domain

COMMITTED = ROOT / "results" / "paper_v2" / "train_complex"  # a committed BC set (0.2, 10,542 behaviours)
GRID = 2.0**-26  # every SPIRIT value is a multiple of this (design §7.5)

# --------------------------------------------------------------------------- data


def grid_rows(rng: np.random.Generator, n: int, d: int, density: float) -> np.ndarray:
    """Rows like SPIRIT − 1/3: multiples of 2^-26 in [−2/3, 2/3], zero outside `density`."""
    x = rng.integers(-(2**25), 2**25, size=(n, d)) * GRID
    return x * (rng.random((n, d)) < density)


def split(n: int, cuts: list[int]) -> list[tuple[int, int]]:
    """Non-empty consecutive chunks [lo, hi) of range(n) at the (deduplicated) cut points."""
    edges = [0, *sorted({c for c in cuts if 0 < c < n}), n]
    return list(zip(edges[:-1], edges[1:], strict=True))


@cache
def behaviours(domain: str = "complex", n_tasks: int = 3, per_task: int = 8, seed: int = 0) -> BehaviourSet:
    """Real SPIRIT data: random table policies in the simulator, every other row in S."""
    world = World.from_mazes(get_domain(domain).tasks(range(n_tasks)))
    g = torch.Generator().manual_seed(seed)
    task = torch.arange(n_tasks).repeat_interleave(per_task)
    table = torch.randint(0, 3, (task.numel(), world.n_states), dtype=torch.int8, generator=g)
    ep = rollout(world, task, TablePolicy(table))
    n = task.numel()
    return BehaviourSet(domain, ep.states.numpy(), ep.actions.numpy(), np.arange(n) % 2 == 1, task.numpy())


def tensors_of(est) -> dict[str, np.ndarray]:
    return {k: v.numpy().copy() for k, v in est.state_tensors()[0].items()}


def assert_same_tensors(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert a[k].dtype == b[k].dtype, k


def fit_or_none(cls, lam: float, x, y: np.ndarray) -> "np.ndarray | None":
    try:
        return cls(lam=lam).fit(x, y).weights_
    except ValueError:  # fit needs an S row (and, for I2S, an I row)
        return None


def roundtrip(est, path: Path):
    save_learner(est, path)
    return load_learner(path)


# --------------------------------------------------------------------------- I2S / XS: exactness


def test_spirit_values_lie_on_the_grid_that_makes_float64_sums_exact() -> None:
    for domain in ("complex", "simple_open_forest"):
        v = behaviours(domain).spirit().data
        assert np.abs(v).max() <= 1 and np.array_equal(v / GRID, np.round(v / GRID)), domain


orders = st.sampled_from(["shuffled", "initial_first", "success_first"])


def labelled(seed: int, n: int, d: int, density: float, order: str, p_success: float):
    rng = np.random.default_rng(seed)
    x = grid_rows(rng, n, d, density)
    y = (rng.random(n) < p_success).astype(np.int64)
    if order != "shuffled":  # a first chunk empty of one class
        idx = np.argsort(y if order == "initial_first" else -y, kind="stable")
        y = y[idx]
    return x, y, rng


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 30),
    d=st.integers(1, 12),
    density=st.floats(0.0, 1.0),
    lam=st.one_of(st.sampled_from([1.0, 2.0, 8.0]), st.floats(0.25, 12.0)),
    p_success=st.floats(0.0, 1.0),
    order=orders,
    cuts=st.lists(st.integers(1, 29), max_size=8),
    seed=st.integers(0, 2**31),
)
def test_dense_partial_fit_equals_fit_bit_for_bit_after_every_chunk(
    n, d, density, lam, p_success, order, cuts, seed
) -> None:
    x, y, _ = labelled(seed, n, d, density, order, p_success)
    for cls in (I2S, XS):
        est = cls(lam=lam)
        for lo, hi in split(n, cuts):
            est.partial_fit(x[lo:hi], y[lo:hi])
            want = fit_or_none(cls, lam, x[:hi], y[:hi])
            assert est.n_success_ == int((y[:hi] == 1).sum()) and est.n_initial_ == int((y[:hi] != 1).sum())
            if want is None:
                assert not hasattr(est, "weights_")
                with pytest.raises(NotFittedError):
                    est.to_bc()
            else:
                np.testing.assert_array_equal(est.weights_, want)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 30),
    d=st.integers(1, 12),
    density=st.floats(0.0, 1.0),
    lam=st.floats(1.0, 10.0),
    p_success=st.floats(0.0, 1.0),
    order=orders,
    cuts=st.lists(st.integers(1, 29), max_size=8),
    seed=st.integers(0, 2**31),
)
def test_sparse_partial_fit_equals_fit_after_every_chunk(n, d, density, lam, p_success, order, cuts, seed) -> None:
    """Bit for bit, and the same bits as dense input (one sum of I in row order across the chunks)."""
    x, y, _ = labelled(seed, n, d, density, order, p_success)
    csr = sp.csr_matrix(x)
    for cls in (I2S, XS):
        est = cls(lam=lam)
        for lo, hi in split(n, cuts):
            est.partial_fit(csr[lo:hi], y[lo:hi])
            want = fit_or_none(cls, lam, csr[:hi], y[:hi])
            if want is None:
                assert not hasattr(est, "weights_")
            else:
                np.testing.assert_array_equal(est.weights_, want)
                np.testing.assert_array_equal(est.weights_, cls(lam=lam).fit(x[:hi], y[:hi]).weights_)


@settings(max_examples=25, deadline=None)
@given(
    log_n_initial=st.integers(0, 4),
    n_success=st.integers(1, 12),
    d=st.integers(1, 12),
    density=st.floats(0.0, 1.0),
    lam=st.floats(0.25, 12.0),
    cuts=st.lists(st.integers(1, 27), max_size=8),
    seed=st.integers(0, 2**31),
)
def test_sparse_i2s_is_bit_for_bit_for_sizes_of_i_around_powers_of_two(
    log_n_initial, n_success, d, density, lam, cuts, seed
) -> None:
    """(Where scipy's mean, which scales each entry by 1/|I| first, was exact and elsewhere: now always.)"""
    rng = np.random.default_rng(seed)
    n_initial = 2**log_n_initial + int(rng.integers(-1, 2)) if log_n_initial else 1
    n = n_initial + n_success
    x = sp.csr_matrix(grid_rows(rng, n, d, density))
    y = rng.permutation(np.r_[np.zeros(n_initial), np.ones(n_success)]).astype(int)
    est = I2S(lam=lam)
    for lo, hi in split(n, cuts):
        est.partial_fit(x[lo:hi], y[lo:hi])
    np.testing.assert_array_equal(est.weights_, I2S(lam=lam).fit(x, y).weights_)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(2, 30),
    d=st.integers(1, 10),
    lam=st.floats(1.0, 10.0),
    cuts=st.lists(st.integers(1, 29), max_size=8),
    seed=st.integers(0, 2**31),
)
def test_arbitrary_floats_are_bit_for_bit_too(n, d, lam, cuts, seed) -> None:
    """Off the grid, float64 sums of I depend on their order, and the stream keeps fit's order."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)) * 10.0 ** rng.integers(-3, 3, size=(n, d))
    y = np.r_[0, 1, rng.integers(0, 2, n - 2)]
    for cls in (I2S, XS):
        est = cls(lam=lam)
        for lo, hi in split(n, cuts):
            est.partial_fit(x[lo:hi], y[lo:hi])
        np.testing.assert_array_equal(est.weights_, cls(lam=lam).fit(x, y).weights_)
        np.testing.assert_array_equal(est.weights_, cls(lam=lam).fit(sp.csr_matrix(x), y).weights_)


def test_mixed_dense_and_sparse_chunks_equal_fit_on_the_sparse_concatenation() -> None:
    rng = np.random.default_rng(5)
    x, y = grid_rows(rng, 24, 9, 0.4), rng.integers(0, 2, 24)
    y[:2] = [0, 1]
    parts = [(x[:6], y[:6]), (sp.csr_matrix(x[6:14]), y[6:14]), (x[14:], y[14:])]
    want = XS().fit(sp.csr_matrix(x), y).weights_
    est = XS()
    est.partial_fit(*parts[0])
    assert isinstance(est.stream_.success, np.ndarray)
    for part in parts[1:]:
        est.partial_fit(*part)
    assert sp.issparse(est.stream_.success)
    np.testing.assert_array_equal(est.weights_, want)


@pytest.mark.parametrize("cls", [I2S, XS])
def test_one_chunk_equals_fit_on_real_data(cls) -> None:
    data = behaviours("simple_open_forest")
    x = data.spirit()
    for lam in (1.0, 2.5, 8.0):
        dense = x.toarray()
        np.testing.assert_array_equal(
            cls(lam=lam).partial_fit(dense, data.success).weights_, cls(lam=lam).fit(dense, data.success).weights_
        )
        got, want = cls(lam=lam).partial_fit(x, data.success).weights_, cls(lam=lam).fit(x, data.success).weights_
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got, cls(lam=lam).fit(dense, data.success).weights_)


@pytest.fixture
def one_thread():
    """Many small torch calls are ~10x slower with a thread per core on a busy 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_fit_and_a_per_task_stream_match_the_committed_weights(one_thread) -> None:
    """`fit` on the committed training set gives the committed weights (to rounding: they may predate the
    fixed order of torchbc.learners.moments); a stream with one chunk per source task gives fit's bit for bit."""
    data = BehaviourSet.load(COMMITTED / "dataset.npz")
    x = data.spirit()
    for name in ("i2s", "xs"):
        saved = load_learner(COMMITTED / "bcs" / f"{name}.safetensors")
        fitted = make_learner(name, lam=saved.lam).fit(x, data.success).weights_
        np.testing.assert_allclose(fitted, saved.weights_, rtol=1e-12, atol=1e-300)  # sums of ~10³ positive terms
        est = make_learner(name, lam=saved.lam)
        bounds = np.flatnonzero(np.diff(data.task_seed)) + 1
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(data)], strict=True):
            est.partial_fit(x[lo:hi], data.success[lo:hi])
        np.testing.assert_array_equal(est.weights_, fitted)
        np.testing.assert_allclose(est.to_bc().w.numpy(), saved.to_bc().w.numpy(), rtol=1e-6, atol=0)


def test_changing_lambda_mid_stream_recomputes_the_weights_from_the_kept_rows() -> None:
    rng = np.random.default_rng(3)
    x, y = grid_rows(rng, 20, 6, 0.5), np.r_[0, 1].repeat(10)
    est = I2S(lam=8).partial_fit(x[:10], y[:10])
    est.set_params(lam=2)
    est.partial_fit(x[10:], y[10:])
    np.testing.assert_array_equal(est.weights_, I2S(lam=2).fit(x, y).weights_)


# --------------------------------------------------------------------------- I2S / XS: state


@pytest.mark.parametrize("cls", [I2S, XS])
@pytest.mark.parametrize("sparse", [False, True])
def test_weight_learners_save_and_continue_at_every_point_of_a_stream(tmp_path, cls, sparse) -> None:
    rng = np.random.default_rng(11)
    x, y = grid_rows(rng, 30, 8, 0.5), rng.integers(0, 2, 30)
    y[:6], y[6] = 0, 1  # the first two chunks hold no S row: no weights yet, but a stream to save
    chunks = split(30, [3, 6, 7, 15, 22])
    data = sp.csr_matrix(x) if sparse else x
    never = cls()
    for lo, hi in chunks:
        never.partial_fit(data[lo:hi], y[lo:hi])
    for k in range(1, len(chunks)):
        est = cls()
        for lo, hi in chunks[:k]:
            est.partial_fit(data[lo:hi], y[lo:hi])
        back = roundtrip(est, tmp_path / f"{k}.safetensors")
        assert_same_tensors(tensors_of(back), tensors_of(est))
        assert hasattr(back, "weights_") == hasattr(est, "weights_") == (k > 2)  # S starts in chunk 3
        for lo, hi in chunks[k:]:
            back.partial_fit(data[lo:hi], y[lo:hi])
        assert_same_tensors(tensors_of(back), tensors_of(never))
        np.testing.assert_array_equal(back.weights_, never.weights_)


@pytest.mark.parametrize("name", ["i2s", "xs", "autoencoder"])
def test_files_without_a_stream_load_and_give_a_bc_and_partial_fit_starts_over(tmp_path, name) -> None:
    """Files from before partial_fit (the committed results) and files written by `fit` hold no stream:
    they load and give their BC as before, and partial_fit on them warns (naming the file) and starts a new
    stream, exactly as on an unfitted learner."""
    path = COMMITTED / "bcs" / f"{name}.safetensors"
    old = load_learner(path)
    assert not hasattr(old, "stream_") and old.to_bc() is not None
    data = behaviours()
    x, y = data.spirit(), data.success
    fresh = make_learner(name, **({"epochs": 1, "hidden": (4,)} if name == "autoencoder" else {}))
    est = clone_of(fresh).fit(x, y)
    back = roundtrip(est, tmp_path / "fit.safetensors")
    assert not any(k.startswith("stream.") for k in back.state_tensors()[0])
    for fitted, source in ((old, str(path)), (est, None), (back, str(tmp_path / "fit.safetensors"))):
        if name == "autoencoder":
            fitted.set_params(**{k: fresh.get_params()[k] for k in ("epochs", "hidden", "code_size", "batch_size")})
        want = clone_of(fitted).partial_fit(x[:6], y[:6])
        what = f"{type(fitted).__name__} loaded from {source!r}" if source else type(fitted).__name__
        with pytest.warns(UserWarning, match=f"^{re.escape(what)} has no running statistics.*starts a new stream"):
            fitted.partial_fit(x[:6], y[:6])
        assert_same_tensors(tensors_of(fitted), tensors_of(want))


def clone_of(est):
    from sklearn.base import clone

    return clone(est)


def test_fit_after_partial_fit_starts_over_and_a_chunk_without_s_drops_fits_weights() -> None:
    rng = np.random.default_rng(2)
    x, y = grid_rows(rng, 12, 5, 0.6), np.r_[0, 1].repeat(6)
    est = I2S().partial_fit(x[:6], y[:6]).partial_fit(x[6:], y[6:])
    est.fit(x[:8], y[:8])
    assert not hasattr(est, "stream_")
    np.testing.assert_array_equal(est.weights_, I2S().fit(x[:8], y[:8]).weights_)
    with pytest.warns(UserWarning, match="no running statistics"):
        est.partial_fit(x[:6], y[:6])  # only I rows: no weights, fit's are gone
    assert not hasattr(est, "weights_") and est.stream_.n_initial == 6
    est.partial_fit(x[6:], y[6:])
    np.testing.assert_array_equal(est.weights_, I2S().fit(x, y).weights_)


# --------------------------------------------------------------------------- bad input


def small_ae(**kw) -> SpiritAutoencoder:
    return SpiritAutoencoder(**{"code_size": 3, "hidden": (16,), "batch_size": 8, "partial_epochs": 2, **kw})


@pytest.mark.parametrize("make", [I2S, XS, small_ae], ids=["i2s", "xs", "autoencoder"])
def test_bad_chunks_are_errors_that_leave_the_stream_as_it_was(make) -> None:
    x = behaviours().spirit()
    y = behaviours().success
    est = make().partial_fit(x[:8], y[:8])
    before = tensors_of(est)
    with pytest.raises(UsageError, match=r"X has 3071 features, but \w+ is expecting 3072 features") as e:
        est.partial_fit(x[8:12, :-1], y[8:12])
    assert "3071" in str(e.value) and "3072" in str(e.value)
    bad = x[8:12].toarray()
    bad[1, 5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        est.partial_fit(bad, y[8:12])
    with pytest.raises(ValueError, match="NaN"):  # the same error as fit's
        make().fit(bad, y[8:12])
    with pytest.raises(ValueError, match="NaN"):
        make().partial_fit(bad, y[8:12])
    assert_same_tensors(tensors_of(est), before)


# --------------------------------------------------------------------------- autoencoder


def test_autoencoder_settings_are_registered_and_checked() -> None:
    entry = get_learner("autoencoder")
    assert {"replay_size", "partial_epochs"} <= set(entry.settings)
    s = entry.settings_class()
    assert (s.replay_size, s.partial_epochs) == (2048, 2)
    assert make_learner("autoencoder", replay_size=10, partial_epochs=3).get_params()["replay_size"] == 10
    for bad in ({"replay_size": 0}, {"partial_epochs": 0}):
        with pytest.raises(UsageError, match=next(iter(bad))):
            make_learner("autoencoder", **bad)


def test_first_partial_fit_is_fit_and_identical_streams_give_identical_networks() -> None:
    x = behaviours().spirit()
    first = small_ae(seed=3, partial_epochs=4).partial_fit(x)
    fitted = small_ae(seed=3, epochs=4).fit(x)
    assert first.loss_curve_ == fitted.loss_curve_
    t = tensors_of(first)
    assert_same_tensors({k: v for k, v in t.items() if not k.startswith("stream.")}, tensors_of(fitted))

    def stream(seed: int) -> SpiritAutoencoder:
        est = small_ae(seed=seed, replay_size=10)
        for lo in range(0, 24, 5):
            est.partial_fit(x[lo : lo + 5])
        return est

    a, b = stream(1), stream(1)
    assert_same_tensors(tensors_of(a), tensors_of(b))
    assert a.loss_curve_ == b.loss_curve_ and len(a.loss_curve_) == 5 * 2
    assert not np.array_equal(stream(2).transform(x), a.transform(x))


def test_autoencoder_saves_and_continues_at_every_point_of_a_stream(tmp_path) -> None:
    x = behaviours("simple_open_forest").spirit()
    chunks = split(24, [4, 9, 10, 16])
    never = small_ae(replay_size=7)
    for lo, hi in chunks:
        never.partial_fit(x[lo:hi])
    for k in range(1, len(chunks)):
        est = small_ae(replay_size=7)
        for lo, hi in chunks[:k]:
            est.partial_fit(x[lo:hi])
        back = roundtrip(est, tmp_path / f"{k}.safetensors")
        assert_same_tensors(tensors_of(back), tensors_of(est))
        for lo, hi in chunks[k:]:
            back.partial_fit(x[lo:hi])
        assert_same_tensors(tensors_of(back), tensors_of(never))
        assert back.loss_curve_ == never.loss_curve_


def test_replay_buffer_is_a_bounded_sample_of_every_chunk() -> None:
    data = behaviours("simple_open_forest")
    x = data.spirit()
    est = small_ae(replay_size=6)
    seen = []
    for lo in range(0, 24, 4):
        est.partial_fit(x[lo : lo + 4])
        seen.append(min(lo + 4, 6))
        assert est.stream_.buffer.shape[0] == seen[-1] and est.stream_.seen == lo + 4
    rows = {x[i].toarray().tobytes() for i in range(24)}
    assert all(est.stream_.buffer[i].toarray().tobytes() in rows for i in range(6))
    # the vocabulary is every feature some row used, the first chunk's in order, later ones appended
    used = np.unique(x.indices[x.data != 0])
    assert sorted(est.vocab_.tolist()) == used.tolist() and len(set(est.vocab_.tolist())) == est.vocab_.size
    first = np.unique(x[:4].indices[x[:4].data != 0])
    np.testing.assert_array_equal(est.vocab_[: first.size], first)


def test_reservoir_keeps_every_chunk_equally_represented() -> None:
    """Algorithm R: after n rows each is in the buffer with probability size / n, whichever chunk it came in."""
    size, n_chunks, per_chunk, trials = 20, 20, 10, 200
    counts = np.zeros(n_chunks)
    for seed in range(trials):
        rng = np.random.default_rng(seed)
        buffer, seen = sp.csr_matrix((0, 1)), 0
        for c in range(n_chunks):
            ids = np.arange(c * per_chunk, (c + 1) * per_chunk, dtype=np.float64) + 1
            buffer = reservoir(buffer, seen, sp.csr_matrix(ids[:, None]), size, rng)
            seen += per_chunk
            assert buffer.shape[0] == min(seen, size)
        kept = buffer.toarray().reshape(-1) - 1
        assert len(set(kept.tolist())) == size
        counts += np.bincount((kept // per_chunk).astype(int), minlength=n_chunks)
    share = counts / counts.sum()
    assert share.min() > 0.035 and share.max() < 0.065, share  # 1/20 each, ± 4 standard deviations


def test_growing_the_vocabulary_leaves_earlier_codes_unchanged_until_training() -> None:
    x = behaviours().spirit()
    est = small_ae().partial_fit(x[:6])
    net, n_old = est.network_, est.vocab_.size
    grown = net.grown(5)
    rows = _input_rows(x[:6], est.vocab_, x.shape[1])  # for the grown network too: its 5 new inputs are 0
    np.testing.assert_array_equal(grown.encode(rows), net.encode(rows))
    out_old, out_new = net.encode(rows, net.sizes.size - 1), grown.encode(rows, grown.sizes.size - 1)
    np.testing.assert_array_equal(out_new[:, :n_old], out_old)
    assert not out_new[:, n_old:].any()
    m = net.pad(est.stream_.adam.m, 5)
    assert m.shape == (grown.n_params,) and np.array_equal(
        grown.weight(0, m)[:n_old], net.weight(0, est.stream_.adam.m)
    )
    assert not grown.weight(0, m)[n_old:].any() and not grown.bias(grown.sizes.size - 2, m)[n_old:].any()
    assert grown.weight(0).shape == (n_old + 5, 16) and grown.bias(grown.sizes.size - 2).shape == (n_old + 5,)


@pytest.mark.parametrize("domain", ["complex", "simple_open_forest"])
def test_a_streamed_autoencoder_bc_encodes_like_transform(domain) -> None:
    """The vocabulary of a stream is not sorted; the search's encoding must still equal transform."""
    train = behaviours(domain, seed=1)
    est = small_ae()
    for lo in range(0, 24, 8):
        est.partial_fit(train.spirit()[lo : lo + 8])
    assert not np.all(np.diff(est.vocab_) > 0)
    world = World.from_mazes(get_domain(domain).tasks(range(3)))
    test = behaviours(domain, seed=0)
    task = torch.from_numpy(test.task_seed)
    ep = rollout(world, task, TablePolicy(torch.zeros((len(test), world.n_states), dtype=torch.int8)))
    bc = est.to_bc()
    f = bc.features(ep, bc.context(world, torch.arange(3)), 3).numpy().reshape(-1, 3)
    fresh = BehaviourSet(domain, ep.states.numpy(), ep.actions.numpy(), np.zeros(len(test), bool), test.task_seed)
    np.testing.assert_allclose(f, est.transform(fresh.spirit()), atol=1e-5)


def test_an_all_zero_first_chunk_saves_loads_and_continues(tmp_path) -> None:
    x = behaviours().spirit()
    est = small_ae().partial_fit(sp.csr_matrix((3, x.shape[1])))
    assert est.vocab_.tolist() == [0] and est.stream_.buffer.nnz == 0
    back = roundtrip(est, tmp_path / "zero.safetensors")
    back.partial_fit(x[:5])
    est.partial_fit(x[:5])
    assert_same_tensors(tensors_of(back), tensors_of(est))


@cache
def stream_files(folder: str) -> dict[str, bytes]:
    """Valid stream files of every learner (made once): name -> bytes."""
    x, y = behaviours().spirit(), behaviours().success
    learners = {
        "i2s_sparse": I2S().partial_fit(x[:9], y[:9]).partial_fit(x[9:], y[9:]),
        "xs_dense": XS().partial_fit(x[:9].toarray(), y[:9]),
        "i2s_no_weights": I2S().partial_fit(x[:5], np.zeros(5, int)),
        "autoencoder": small_ae(replay_size=6).partial_fit(x[:4]).partial_fit(x[4:12]),
    }
    out = {}
    for name, est in learners.items():
        path = Path(folder) / f"{name}.safetensors"
        save_learner(est, path)
        out[name] = path.read_bytes()
    return out


@settings(max_examples=80, deadline=None)
@given(
    name=st.sampled_from(["i2s_sparse", "xs_dense", "i2s_no_weights", "autoencoder"]),
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=6),
)
def test_damaged_stream_files_load_or_are_refused_by_name(tmp_path_factory, name, flips) -> None:
    blob = bytearray(stream_files(str(tmp_path_factory.getbasetemp()))[name])
    for where, bits in flips:
        blob[int(where * len(blob))] ^= bits
    path = tmp_path_factory.mktemp("bad") / f"{name}.safetensors"
    path.write_bytes(bytes(blob))
    try:
        load_learner(path)
    except UsageError as e:
        assert "\n" not in str(e) and str(path) in str(e), str(e)
