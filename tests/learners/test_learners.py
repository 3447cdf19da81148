"""BC learners (torchbc.learners): formulas against NumPy, scikit-learn's own
estimator checks, the autoencoder's determinism and logging, the learned BCs in
search, and safe, checked storage."""

from __future__ import annotations

import os
import pickle
from functools import cache

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.utils.estimator_checks import parametrize_with_checks

from torchbc.core.bcs import spirit_vectors
from torchbc.core.rollout import rollout
from torchbc.core.run import run_search
from torchbc.core.search import SearchConfig
from torchbc.core.sim import TablePolicy, World
from torchbc.errors import UsageError
from torchbc.learners import I2S, XS, EncoderBC, SpiritAutoencoder, load_learner, make_learner, save_learner
from torchbc.learners.dataset import BehaviourSet
from torchbc.maze import get_domain

# --------------------------------------------------------------------------- scikit-learn checks

EXPECTED_FAILURES = {
    # I2S compares S with I, so it needs at least one row of each; one sample
    # cannot be both. The check wants a message about "1 sample"; ours says which
    # set is empty, which is what a user needs to know.
    "I2S": {"check_fit2d_1sample": "I2S needs an initial and a successful behaviour; one sample cannot give both"},
}


@parametrize_with_checks(
    [I2S(), XS(), SpiritAutoencoder(epochs=3, hidden=(8,), code_size=2)],
    expected_failed_checks=lambda est: EXPECTED_FAILURES.get(type(est).__name__, {}),
)
def test_sklearn_estimator_checks(estimator, check) -> None:
    check(estimator)


# --------------------------------------------------------------------------- I2S / XS formulas


def numpy_i2s(x: np.ndarray, in_s: np.ndarray, lam: float) -> np.ndarray:
    return np.mean(np.abs(x[in_s] - x[~in_s].mean(axis=0)) ** lam, axis=0)


def numpy_xs(x: np.ndarray, in_s: np.ndarray, lam: float) -> np.ndarray:
    return np.mean(np.abs(x[in_s] - x[in_s].mean(axis=0)) ** lam, axis=0)


@settings(max_examples=30, deadline=None)
@given(
    n_i=st.integers(1, 12),
    n_s=st.integers(1, 12),
    d=st.integers(1, 40),
    lam=st.floats(1.0, 10.0),
    density=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31),
)
def test_i2s_and_xs_match_numpy_on_dense_and_sparse_input(n_i, n_s, d, lam, density, seed) -> None:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1 / 3, 2 / 3, size=(n_i + n_s, d)) * (rng.random((n_i + n_s, d)) < density)
    y = np.r_[np.zeros(n_i), np.ones(n_s)]
    rng.shuffle(perm := np.arange(len(y)))
    x, y = x[perm], y[perm]
    in_s = y == 1
    for cls, ref in ((I2S, numpy_i2s), (XS, numpy_xs)):
        want = ref(x, in_s, lam)
        for data in (x, sp.csr_matrix(x)):
            got = cls(lam=lam).fit(data, y).weights_
            np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-300)


def test_weights_ignore_a_constant_shift_and_xs_ignores_initial_rows() -> None:
    rng = np.random.default_rng(1)
    x = rng.random((30, 12))
    y = np.r_[np.zeros(10), np.ones(20)]
    for cls in (I2S, XS):
        a = cls(lam=8).fit(x, y).weights_
        b = cls(lam=8).fit(x + 1 / 3, y).weights_
        np.testing.assert_allclose(a, b, rtol=1e-9)
    xs_all = XS().fit(x, y).weights_
    xs_s = XS().fit(x[10:], y[10:]).weights_
    np.testing.assert_allclose(xs_all, xs_s)


def test_lambda_and_label_conventions() -> None:
    x = np.array([[0.0, 1.0], [1.0, 1.0], [3.0, 0.0]])
    w = I2S(lam=1, success_label="win").fit(x, np.array(["start", "win", "win"])).weights_
    np.testing.assert_allclose(w, [2.0, 0.5])  # mean(I) = (0, 1); S deviations (1, 0), (3, 1)
    with pytest.raises(ValueError, match="lam"):
        I2S(lam=0).fit(x, [0, 1, 1])
    with pytest.raises(ValueError, match="lam"):
        XS(lam=33).fit(x, [0, 1, 1])
    with pytest.raises(ValueError, match="successful behaviour"):
        I2S().fit(x, [0, 0, 0])
    with pytest.raises(ValueError, match="initial behaviour"):
        I2S().fit(x, [1, 1, 1])
    assert XS().fit(x, [1, 1, 1]).weights_.shape == (2,)


def test_make_learner_names_unknown_learners_and_settings() -> None:
    with pytest.raises(UsageError, match="unknown learner 'pca'; known: i2s, xs, autoencoder"):
        make_learner("pca")
    with pytest.raises(UsageError, match="unknown setting 'lambda' for learner 'i2s'; allowed: lam, success_label"):
        make_learner("i2s", **{"lambda": 8})
    assert make_learner("xs", lam=2).get_params() == {"lam": 2, "success_label": 1}


# --------------------------------------------------------------------------- data from the real simulator


@cache
def episodes(domain: str, n_tasks: int = 3, per_task: int = 8, seed: int = 0):
    world = World.from_mazes(get_domain(domain).tasks(range(n_tasks)))
    g = torch.Generator().manual_seed(seed)
    task = torch.arange(n_tasks).repeat_interleave(per_task)
    table = torch.randint(0, 3, (task.numel(), world.n_states), dtype=torch.int8, generator=g)
    return world, task, rollout(world, task, TablePolicy(table))


def behaviour_set(domain: str, seed: int = 0) -> BehaviourSet:
    world, task, ep = episodes(domain, seed=seed)
    n = task.numel()
    return BehaviourSet(
        domain=domain,
        states=ep.states.numpy(),
        actions=ep.actions.numpy(),
        success=np.arange(n) % 2 == 1,
        task_seed=task.numpy().astype(np.int64),
    )


@pytest.mark.parametrize("domain", ["complex", "simple_open_forest"])
def test_dataset_spirit_matrix_is_spirit_minus_a_third(domain: str) -> None:
    data = behaviour_set(domain)
    dense = spirit_vectors(torch.from_numpy(data.states), torch.from_numpy(data.actions), data.n_states).numpy()
    x = data.spirit()
    assert x.shape == (len(data), 3 * 2 ** get_domain(domain).n_sensors)
    np.testing.assert_allclose(x.toarray() + 1 / 3, dense, atol=1e-6)


def test_weighted_bc_from_i2s_gives_weighted_full_vector_distances() -> None:
    data = behaviour_set("complex")
    est = I2S(lam=2).fit(data.spirit(), data.success)
    world, task, ep = episodes("complex")
    bc = est.to_bc()
    n_runs = 3
    ctx = bc.context(world, torch.arange(n_runs))
    f = bc.features(ep, ctx, n_runs)
    d = bc.distance(f, f)
    full = spirit_vectors(ep.states, ep.actions, world.n_states).numpy().reshape(n_runs, 8, -1)
    w = est.weights_ / est.weights_.max()
    ref = np.linalg.norm((full[:, :, None, :] - full[:, None, :, :]) * w, axis=-1)
    np.testing.assert_allclose(d.numpy(), ref, atol=1e-5)


def test_weighted_bc_rejects_a_domain_with_other_sensors() -> None:
    data = behaviour_set("complex")
    bc = I2S().fit(data.spirit(), data.success).to_bc()
    world, _, _ = episodes("simple_open_forest")
    with pytest.raises(UsageError, match="3072 entries"):
        bc.context(world, torch.arange(3))


# --------------------------------------------------------------------------- autoencoder


def small_ae(**kw) -> SpiritAutoencoder:
    return SpiritAutoencoder(**{"code_size": 3, "hidden": (16,), "epochs": 8, "batch_size": 8, **kw})


def test_autoencoder_is_deterministic_for_a_seed_and_learns() -> None:
    x = behaviour_set("complex").spirit()
    a, b = small_ae(seed=3).fit(x), small_ae(seed=3).fit(x)
    assert a.loss_curve_ == b.loss_curve_
    np.testing.assert_array_equal(a.transform(x), b.transform(x))
    c = small_ae(seed=4).fit(x)
    assert not np.array_equal(a.transform(x), c.transform(x))
    long = small_ae(seed=3, epochs=60).fit(x)
    assert long.loss_curve_[-1] < 0.5 * long.loss_curve_[0]
    assert long.reconstruction_error(x) == pytest.approx(long.loss_curve_[-1], rel=0.3)


def test_autoencoder_dense_and_sparse_input_agree_and_vocabulary_is_used_features() -> None:
    x = behaviour_set("complex").spirit()
    a = small_ae().fit(x)
    b = small_ae().fit(x.toarray())
    np.testing.assert_array_equal(a.vocab_, np.unique(x.indices[x.data != 0]))
    np.testing.assert_array_equal(a.vocab_, b.vocab_)
    np.testing.assert_allclose(a.transform(x), b.transform(x.toarray()), atol=1e-6)


def test_autoencoder_logs_its_loss_to_tensorboard(tmp_path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    x = behaviour_set("complex").spirit()
    est = small_ae(log_dir=str(tmp_path / "tb")).fit(x)
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    events = acc.Scalars("autoencoder/loss")
    assert [e.step for e in events] == list(range(1, 9))
    np.testing.assert_allclose([e.value for e in events], est.loss_curve_, rtol=1e-6)


@pytest.mark.parametrize("domain", ["complex", "simple_open_forest"])
def test_encoder_bc_in_search_equals_transform_of_the_spirit_vectors(domain: str) -> None:
    """The BC the search uses must encode a behaviour exactly as training did."""
    train = behaviour_set(domain, seed=1)
    est = small_ae().fit(train.spirit())
    world, task, ep = episodes(domain)
    bc = est.to_bc()
    assert isinstance(bc, EncoderBC)
    ctx = bc.context(world, torch.arange(3))
    f = bc.features(ep, ctx, 3).numpy().reshape(-1, 3)
    test = BehaviourSet(domain, ep.states.numpy(), ep.actions.numpy(), np.zeros(len(task), bool), task.numpy())
    np.testing.assert_allclose(f, est.transform(test.spirit()), atol=1e-5)


def test_learned_bcs_drive_a_novelty_search() -> None:
    data = behaviour_set("complex")
    x = data.spirit()
    cfg = SearchConfig(max_evals=300)
    for est in (I2S().fit(x, data.success), XS().fit(x, data.success), small_ae().fit(x)):
        res = run_search("complex", [5, 6], method="novelty", bc=est.to_bc(), config=cfg)
        assert [r.evaluations <= 300 for r in res] == [True, True]
        again = run_search("complex", [6], method="novelty", bc=est.to_bc(), config=cfg)
        assert again[0].evaluations == res[1].evaluations and again[0].solved == res[1].solved


# --------------------------------------------------------------------------- storage


@pytest.mark.parametrize("name", ["i2s", "xs", "autoencoder"])
def test_learners_round_trip_through_safetensors(tmp_path, name: str) -> None:
    data = behaviour_set("complex")
    x = data.spirit()
    est = (small_ae() if name == "autoencoder" else make_learner(name, lam=3)).fit(x, data.success)
    path = tmp_path / f"{name}.safetensors"
    save_learner(est, path, extra={"source": "complex"})
    back = load_learner(path)
    assert type(back) is type(est) and back.get_params() == {
        **est.get_params(),
        **({"log_dir": None} if name == "autoencoder" else {}),
    }
    assert back.extra_ == {"source": "complex"}
    np.testing.assert_array_equal(
        back.transform(x[:5]).toarray() if sp.issparse(back.transform(x[:5])) else back.transform(x[:5]),
        est.transform(x[:5]).toarray() if sp.issparse(est.transform(x[:5])) else est.transform(x[:5]),
    )


def test_loading_rejects_missing_truncated_foreign_and_pickled_files(tmp_path) -> None:
    data = behaviour_set("complex")
    path = tmp_path / "i2s.safetensors"
    save_learner(I2S().fit(data.spirit(), data.success), path)
    blob = path.read_bytes()
    with pytest.raises(UsageError, match="does not exist"):
        load_learner(tmp_path / "none.safetensors")
    (tmp_path / "cut.safetensors").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(UsageError, match="not a readable safetensors file"):
        load_learner(tmp_path / "cut.safetensors")

    class Boom:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    (tmp_path / "evil.safetensors").write_bytes(pickle.dumps(Boom()))
    with pytest.raises(UsageError):
        load_learner(tmp_path / "evil.safetensors")
    torch.save({"w": Boom()}, tmp_path / "evil2.safetensors")
    with pytest.raises(UsageError):
        load_learner(tmp_path / "evil2.safetensors")
    assert not (tmp_path / "pwned").exists()
    from safetensors.torch import save_file

    save_file({"weights": torch.ones(3, dtype=torch.float64)}, tmp_path / "foreign.safetensors")
    with pytest.raises(UsageError, match="not a torchbc learned BC"):
        load_learner(tmp_path / "foreign.safetensors")


def test_dataset_round_trip_and_rejects_pickles(tmp_path) -> None:
    data = behaviour_set("simple_open_forest")
    data.save(tmp_path / "d.npz")
    back = BehaviourSet.load(tmp_path / "d.npz")
    assert back.domain == data.domain
    for k in ("states", "actions", "success", "task_seed"):
        np.testing.assert_array_equal(getattr(back, k), getattr(data, k))
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    os.replace(tmp_path / "obj.npy", tmp_path / "obj.npz")
    with pytest.raises(UsageError, match="not a readable .npz"):
        BehaviourSet.load(tmp_path / "obj.npz")
    blob = (tmp_path / "d.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(blob[:-100])
    with pytest.raises(UsageError):
        BehaviourSet.load(tmp_path / "cut.npz")
