"""The autoencoder's own arithmetic (design §7.3, issue 29).

Exact tests: a plain NumPy/Python reference of the same model, initialisation, order
of sums and Adam update (dense input: a zero entry adds nothing to a sum that starts at
+0) gives every weight, moment and loss bit for bit. Tolerance tests: torch's
nn.Linear / MSE / torch.optim.Adam as an oracle (one forward pass within 1e-5, a few
Adam steps within 1e-4, losses decreasing alike). Also: the thread count changes no
bit, save/load keeps every bit, and older (format 1) files convert.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from safetensors import safe_open
from safetensors.torch import save as st_save

from torchbc.errors import UsageError
from torchbc.kernels import mlp as K
from torchbc.learners import SpiritAutoencoder, load_learner, save_learner
from torchbc.learners.autoencoder import _input_rows
from torchbc.learners.mlp import Network, Rows
from torchbc.rng import SplitMix64, stable_key

F32 = np.float32


def tanh32(x: np.ndarray) -> np.ndarray:
    """The network's activation (the kernel's scalar function, applied elementwise)."""
    x = np.ascontiguousarray(x, F32).reshape(-1)
    out = np.empty_like(x)
    K.tanh_into(x, out)
    return out


def ref_init(n_inputs: int, hidden: tuple, code: int, seed: int) -> list[np.ndarray]:
    """[W0, b0, W1, b1, ...] in nn.Linear's layout, drawn as the design says."""
    gen = SplitMix64(stable_key("torchbc-autoencoder", seed))
    half = [n_inputs, *hidden, code]
    sizes = [*half, *half[-2::-1]]
    params = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / math.sqrt(n_in)
        for shape in ((n_out, n_in), (n_out,)):
            vals = [F32((2.0 * ((gen.next_u64() >> 40) / 2.0**24) - 1.0) * bound) for _ in range(int(np.prod(shape)))]
            params.append(np.array(vals, F32).reshape(shape))
    return params


def ref_forward(params: list, x: np.ndarray, n_layers: int) -> list[np.ndarray]:
    """Every layer's output for the dense float32 rows x: sums over inputs ascending from +0, then the bias."""
    n_total = len(params) // 2
    code = n_total // 2 - 1
    outs, a = [], x
    for layer in range(n_layers):
        w, b = params[2 * layer], params[2 * layer + 1]
        h = np.zeros((a.shape[0], w.shape[0]), F32)
        for r in range(a.shape[0]):
            acc = np.zeros(w.shape[0], F32)
            for i in range(w.shape[1]):
                acc = acc + a[r, i] * w[:, i]
            h[r] = acc + b
        if layer not in (code, n_total - 1):
            h = tanh32(h).reshape(h.shape)
        outs.append(h)
        a = h
    return outs


def ref_step(params, m, v, t, x, lr, wd):
    """One Adam step on the dense batch x; returns the batch's float64 squared-error sum."""
    n_layers = len(params) // 2
    outs = ref_forward(params, x, n_layers)
    diff = outs[-1] - x
    loss = 0.0
    for r in range(x.shape[0]):
        for f in range(x.shape[1]):
            loss += float(diff[r, f]) * float(diff[r, f])
    delta = diff * F32(2.0 / x.size)
    grads = [None] * len(params)
    code = n_layers // 2 - 1
    for layer in range(n_layers - 1, -1, -1):
        a = x if layer == 0 else outs[layer - 1]
        w = params[2 * layer]
        gw, gb = np.zeros_like(w), np.zeros(w.shape[0], F32)
        for r in range(x.shape[0]):
            gb = gb + delta[r]
            gw = gw + np.outer(delta[r], a[r])
        grads[2 * layer], grads[2 * layer + 1] = gw, gb
        if layer:
            back = np.zeros_like(a)
            for r in range(x.shape[0]):
                acc = np.zeros(w.shape[1], F32)
                for o in range(w.shape[0]):
                    acc = acc + delta[r, o] * w[o]
                back[r] = acc if layer - 1 == code else acc * (F32(1) - a[r] * a[r])
            delta = back
    p1, p2 = 1.0, 1.0
    for _ in range(t):
        p1, p2 = p1 * 0.9, p2 * 0.999
    step, bc2 = lr / (1.0 - p1), math.sqrt(1.0 - p2)
    for k, g in enumerate(grads):
        if wd != 0:
            g = g + F32(wd) * params[k]
        m[k] = F32(0.9) * m[k] + F32(1.0 - 0.9) * g
        v[k] = F32(0.999) * v[k] + F32(1.0 - 0.999) * (g * g)
        upd = params[k].astype(np.float64) - step * (
            m[k].astype(np.float64) / (np.sqrt(v[k].astype(np.float64)) / bc2 + 1e-8)
        )
        params[k] = upd.astype(F32)
    return loss


def ref_fit(x: np.ndarray, hidden, code, epochs, batch, lr, wd, seed):
    """(params, m, v, loss curve) of `fit` on the dense float32 rows x (all features in the vocabulary)."""
    params = ref_init(x.shape[1], hidden, code, seed)
    m, v = [np.zeros_like(p) for p in params], [np.zeros_like(p) for p in params]
    rng, curve, t = np.random.default_rng(seed), [], 0
    for _ in range(epochs):
        order, total = rng.permutation(x.shape[0]), 0.0
        for lo in range(0, x.shape[0], batch):
            xb = x[order[lo : lo + batch]]
            t += 1
            loss = ref_step(params, m, v, t, xb, lr, wd)
            total += loss / xb.size * xb.shape[0]
        curve.append(total / x.shape[0])
    return params, m, v, curve


def data(seed: int, n: int, d: int, density: float = 0.5) -> np.ndarray:
    """float32-exact rows (so float64 input and the reference's float32 agree), every column used."""
    rng = np.random.default_rng(seed)
    x = (rng.uniform(-1 / 3, 2 / 3, (n, d)) * (rng.random((n, d)) < density)).astype(F32)
    x[np.arange(d) % n, np.arange(d)] = F32(0.25)
    return x.astype(np.float64)


# --------------------------------------------------------------------------- exact


def test_splitmix_kernel_is_the_rng_generator() -> None:
    key = stable_key("torchbc-autoencoder", 5)
    state, out = np.array([key], np.uint64), np.empty(50, F32)
    K.splitmix_uniform(state, out, 0.5)
    gen = SplitMix64(key)
    want = [F32((2.0 * ((gen.next_u64() >> 40) / 2.0**24) - 1.0) * 0.5) for _ in range(50)]
    np.testing.assert_array_equal(out, np.array(want, F32))
    assert int(state[0]) == gen.state and np.abs(out).max() <= 0.5


@pytest.mark.parametrize(
    "hidden, batch, wd", [((5,), 4, 0.0), ((6, 4), 3, 0.01), ((3,), 16, 0.0)], ids=["one", "two-wd", "big-batch"]
)
def test_fit_equals_the_numpy_reference_bit_for_bit(hidden, batch, wd) -> None:
    x = data(1, 11, 7)
    est = SpiritAutoencoder(code_size=2, hidden=hidden, epochs=3, batch_size=batch, lr=0.01, weight_decay=wd, seed=4)
    est.set_params(partial_epochs=3).partial_fit(x)  # the first partial_fit is fit, keeping Adam's state
    params, m, v, curve = ref_fit(x.astype(F32), hidden, 2, 3, batch, 0.01, wd, 4)
    net, adam = est.network_, est.stream_.adam
    for got, want in zip(net.torch_params(), params):
        np.testing.assert_array_equal(got, want)
    for got, want in zip(net.torch_params(adam.m) + net.torch_params(adam.v), m + v):
        np.testing.assert_array_equal(got, want)
    assert est.loss_curve_ == curve and adam.step == 3 * math.ceil(11 / batch)
    fitted = SpiritAutoencoder(code_size=2, hidden=hidden, epochs=3, batch_size=batch, lr=0.01, weight_decay=wd, seed=4)
    np.testing.assert_array_equal(fitted.fit(x).network_.theta, net.theta)


def test_codes_and_errors_equal_the_reference() -> None:
    x = data(2, 9, 6)
    est = SpiritAutoencoder(code_size=3, hidden=(5,), epochs=2, batch_size=4, seed=1).fit(x)
    params = est.network_.torch_params()
    outs = ref_forward(params, x.astype(F32), 4)
    np.testing.assert_array_equal(est.transform(x), outs[1].astype(np.float64))
    np.testing.assert_array_equal(est.transform(sp.csr_matrix(x)), outs[1].astype(np.float64))
    diff = outs[-1] - x.astype(F32)
    want = sum(float(d) * float(d) for d in diff.reshape(-1)) / diff.size
    assert est.reconstruction_error(x) == want


def test_local_rows_encode_as_the_global_rows() -> None:
    """EncoderBC's input path (run-local layout, unsorted vocabulary) gives transform's bits."""
    rng = np.random.default_rng(3)
    n_states, per_run = 10, 4
    states = np.array([[1, 4, 7, 9, n_states], [0, 2, 4, 8, 9]], np.int64)  # run 0 has padding
    x = (rng.uniform(-0.3, 0.6, (8, 15)) * (rng.random((8, 15)) < 0.6)).astype(F32)
    x[:per_run, 12:] = 0  # padding stays zero
    vocab = rng.permutation(n_states * 3)[:20]  # unsorted, some features outside it
    net = Network.new(vocab.size, (6,), 2, 7)
    lut = np.full(n_states * 3, -1, np.int64)
    lut[vocab] = np.arange(vocab.size)
    got = net.encode(Rows(*K.local_rows(x, per_run, states, n_states, lut)))
    glob = np.zeros((8, n_states * 3))
    for r in range(8):
        for j in range(15):
            state = states[r // per_run, j // 3]
            if state < n_states:
                glob[r, state * 3 + j % 3] = x[r, j]
    np.testing.assert_array_equal(got, net.encode(_input_rows(sp.csr_matrix(glob), vocab, n_states * 3)))


def test_the_thread_count_changes_no_bit() -> None:
    x = data(4, 40, 12)
    threads = torch.get_num_threads()
    nets = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            nets.append(SpiritAutoencoder(code_size=2, hidden=(8,), epochs=3, batch_size=8).fit(x))
    finally:
        torch.set_num_threads(threads)
    np.testing.assert_array_equal(nets[0].network_.theta, nets[1].network_.theta)
    assert nets[0].loss_curve_ == nets[1].loss_curve_


# --------------------------------------------------------------------------- storage


def test_save_load_keeps_every_bit_and_continues(tmp_path) -> None:
    x = data(5, 30, 9)
    est = SpiritAutoencoder(code_size=2, hidden=(4,), batch_size=8, replay_size=12).partial_fit(x[:10])
    save_learner(est, tmp_path / "a.safetensors")
    back = load_learner(tmp_path / "a.safetensors")
    np.testing.assert_array_equal(back.network_.theta, est.network_.theta)
    for k in ("m", "v"):
        np.testing.assert_array_equal(getattr(back.stream_.adam, k), getattr(est.stream_.adam, k))
    assert back.stream_.adam.step == est.stream_.adam.step
    np.testing.assert_array_equal(back.partial_fit(x[10:]).network_.theta, est.partial_fit(x[10:]).network_.theta)


def rewrite(path, out, edit_header, edit_tensors=lambda t: t) -> None:
    with safe_open(str(path), framework="pt") as f:
        header = json.loads(f.metadata()["torchbc"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    edit_header(header)
    out.write_bytes(st_save(edit_tensors(tensors), metadata={"torchbc": json.dumps(header)}))


def test_format_1_files_convert_and_unknown_formats_are_refused(tmp_path) -> None:
    x = data(6, 20, 8)
    est = SpiritAutoencoder(code_size=2, hidden=(4,), batch_size=8).partial_fit(x[:12])
    save_learner(est, tmp_path / "new.safetensors")

    def as_format_1(t: dict) -> dict:  # torch's Adam kept a float32 step per parameter
        return {k: (v.to(torch.float32) if k.endswith(".step") else v) for k, v in t.items()}

    rewrite(
        tmp_path / "new.safetensors", tmp_path / "old.safetensors", lambda h: h["fitted"].pop("network"), as_format_1
    )
    old = load_learner(tmp_path / "old.safetensors")
    np.testing.assert_array_equal(old.network_.theta, est.network_.theta)
    assert old.stream_.adam.step == est.stream_.adam.step
    np.testing.assert_array_equal(old.partial_fit(x[12:]).network_.theta, est.partial_fit(x[12:]).network_.theta)

    rewrite(tmp_path / "new.safetensors", tmp_path / "future.safetensors", lambda h: h["fitted"].update(network=3))
    with pytest.raises(UsageError, match=r"network format 3 is not one this torchbc reads \(1 or 2\)"):
        load_learner(tmp_path / "future.safetensors")

    def uneven(t: dict) -> dict:
        return {**t, "stream.adam.1.step": torch.tensor(1.0)}

    rewrite(tmp_path / "new.safetensors", tmp_path / "uneven.safetensors", lambda h: None, uneven)
    with pytest.raises(UsageError, match="different step counts"):
        load_learner(tmp_path / "uneven.safetensors")


def test_a_stream_cannot_change_its_network_shape() -> None:
    x = data(7, 12, 6)
    est = SpiritAutoencoder(code_size=2, hidden=(4,), batch_size=4).partial_fit(x[:6])
    est.set_params(hidden=(5,))
    with pytest.raises(UsageError, match=r"hidden=\[5\], code_size=2 differ from the stream's network"):
        est.partial_fit(x[6:])


# --------------------------------------------------------------------------- torch as an oracle


def test_torch_modules_compute_the_same_codes_within_1e_5() -> None:
    x = data(8, 50, 30, density=0.3)
    est = SpiritAutoencoder(code_size=4, hidden=(16,), epochs=5, batch_size=8).fit(x)
    xt = torch.from_numpy(x.astype(F32))
    with torch.no_grad():
        code = est.encoder_(xt).numpy()
        recon = est.decoder_(est.encoder_(xt))
    np.testing.assert_allclose(est.transform(x), code, atol=1e-5)
    assert est.reconstruction_error(x) == pytest.approx(float((recon - xt).square().mean()), rel=1e-5)


def torch_fit(x: np.ndarray, hidden: tuple, code: int, epochs: int, batch: int, lr: float, seed: int):
    """(parameters, loss curve) of nn.Linear + MSE + torch.optim.Adam from the same weights on the same batches."""
    enc, dec = Network.new(x.shape[1], hidden, code, seed).torch_modules()
    model = torch.nn.Sequential(enc, dec).train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    rng, xt, curve, n = np.random.default_rng(seed), torch.from_numpy(x.astype(F32)), [], x.shape[0]
    for _ in range(epochs):
        order, total = rng.permutation(n), 0.0
        for lo in range(0, n, batch):
            xb = xt[order[lo : lo + batch]]
            loss = torch.nn.functional.mse_loss(model(xb), xb)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * xb.shape[0]
        curve.append(total / n)
    return np.concatenate([p.detach().numpy().ravel() for p in model.parameters()]), curve


def test_training_follows_torch_adam_within_tolerance() -> None:
    """A few Adam steps: every weight within 1e-4 of torch's, the losses within 1e-4 relative."""
    x = data(9, 64, 20, density=0.4)
    est = SpiritAutoencoder(code_size=3, hidden=(12,), epochs=2, batch_size=16, seed=2).fit(x)
    want, curve = torch_fit(x, (12,), 3, 2, 16, 1e-3, 2)
    got = np.concatenate([p.ravel() for p in est.network_.torch_params()])
    np.testing.assert_allclose(got, want, atol=1e-4)
    np.testing.assert_allclose(est.loss_curve_, curve, rtol=1e-4)


def test_a_longer_fit_learns_like_torch() -> None:
    """40 epochs: the loss falls as torch's does (each epoch's within 2 %), though the bits drift apart."""
    x = data(10, 120, 40, density=0.3)
    est = SpiritAutoencoder(code_size=4, hidden=(32,), epochs=40, batch_size=16, seed=0).fit(x)
    _, curve = torch_fit(x, (32,), 4, 40, 16, 1e-3, 0)
    assert est.loss_curve_[-1] < 0.6 * est.loss_curve_[0]
    np.testing.assert_allclose(est.loss_curve_, curve, rtol=0.02)


def test_the_torch_path_for_cuda_devices_runs_the_same_model() -> None:
    """What a CUDA device runs (torch eager training and codes), run here on the CPU: within tolerance."""
    from torchbc.learners import mlp

    x = data(11, 40, 15, density=0.4)
    rows = _input_rows(sp.csr_matrix(x), np.arange(15), 15)
    nets, curves = [], []
    for train in (mlp.train_epochs, mlp._train_torch):
        start = Network.new(15, (8,), 3, 1)
        net, adam, curve = start.copy(), mlp.AdamState.zeros(start.n_params), []
        args = (net, adam, rows, 3, 8, 1e-3, 0.0, np.random.default_rng(1), curve.append)
        train(*args) if train is mlp.train_epochs else train(*args, torch.device("cpu"))
        assert adam.step == 15
        nets.append(net)
        curves.append(curve)
    np.testing.assert_allclose(nets[1].theta, nets[0].theta, atol=1e-4)
    np.testing.assert_allclose(curves[1], curves[0], rtol=1e-4)
    xs = torch.from_numpy(x.astype(F32)).to_sparse()
    code = mlp.torch_encode(nets[0], mlp.torch_params(nets[0], torch.device("cpu")), xs)
    np.testing.assert_allclose(code.numpy(), nets[0].encode(rows), atol=1e-5)
