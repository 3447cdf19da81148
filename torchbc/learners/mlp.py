"""The SPIRIT autoencoder's network and its training, in torchbc's own arithmetic (design §7.3).

`Network` holds the parameters as one float32 vector (the layout of
`torchbc.kernels.mlp`: each layer's weight [in, out], then its bias); `AdamState`
Adam's moments in the same layout and the step count. `train_epochs` runs Adam epochs
through the kernels on the CPU, so a seed gives the same network bit for bit on any
x86-64 CPU and thread count; on a CUDA device it runs the same model and update in torch
eager ops (statistically equivalent, not the same bits). `torch_state` / `from_torch_state`
convert to and from torch's nn.Linear layout ([out, in] weights), which is how the network is
saved (design §7.3), and `torch_modules` gives an nn.Sequential copy (an inspection aid and a
test oracle: codes on the CPU never come from it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from torchbc.kernels import mlp as K
from torchbc.rng import stable_key

ENCODE_CHUNK = 4096  # rows per kernel pass when encoding (bounds the scratch memory, not the results)


@dataclass(frozen=True, eq=False)
class Rows:
    """Input rows over the vocabulary, CSR: row r's entries pos[indptr[r]:indptr[r+1]] (ascending
    vocabulary positions, no duplicates, no zeros) with float32 values val."""

    indptr: np.ndarray
    pos: np.ndarray
    val: np.ndarray

    @property
    def n(self) -> int:
        return self.indptr.size - 1


def vocab_rows(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, lut: np.ndarray) -> Rows:
    """`Rows` of a float64 CSR matrix over global features, through lut (global → vocabulary position, −1: dropped)."""
    ptr, pos, val = K.vocab_rows(
        np.ascontiguousarray(indptr, np.int64),
        np.ascontiguousarray(indices, np.int64),
        np.ascontiguousarray(data, np.float64),
        np.ascontiguousarray(lut, np.int64),
    )
    return Rows(ptr, pos, val)


class Network:
    """Encoder Linear → tanh per hidden layer → Linear to the code, and the mirrored decoder.

    sizes: [n_inputs, *hidden, code_size, *reversed(hidden), n_inputs]; theta: float32, the
    parameters in the kernels' layout (module docstring of torchbc.kernels.mlp).
    """

    def __init__(self, sizes: "tuple[int, ...] | np.ndarray", theta: np.ndarray) -> None:
        self.sizes = np.asarray(sizes, dtype=np.int64)
        n_layers = self.sizes.size - 1
        if n_layers < 2 or n_layers % 2 or not np.array_equal(self.sizes, self.sizes[::-1]):
            raise ValueError(f"layer sizes {self.sizes.tolist()} are not an autoencoder's")
        self.code_layer = n_layers // 2 - 1
        self.act = np.array([layer not in (self.code_layer, n_layers - 1) for layer in range(n_layers)], np.uint8)
        ins, outs = self.sizes[:-1], self.sizes[1:]
        block = ins * outs + outs
        self.w_off = np.concatenate([[0], np.cumsum(block)[:-1]]).astype(np.int64)
        self.b_off = self.w_off + ins * outs
        mirrored = np.where(np.arange(n_layers) > 0, ins * outs, 0)
        self.mi_off = np.concatenate([[0], np.cumsum(mirrored)[:-1]]).astype(np.int64)
        self.n_mirror = int(mirrored.sum())
        self.n_params = int(block.sum())
        theta = np.ascontiguousarray(theta, dtype=np.float32)
        if theta.shape != (self.n_params,):
            raise ValueError(f"{theta.shape} parameters do not fit layer sizes {self.sizes.tolist()}")
        self.theta = theta

    @classmethod
    def new(cls, n_inputs: int, hidden: tuple[int, ...], code_size: int, seed: int) -> "Network":
        """Weights and biases U[−1/√fan_in, 1/√fan_in) from the SplitMix64 stream keyed by
        stable_key("torchbc-autoencoder", seed): layer by layer (encoder first), each weight in
        nn.Linear's [out, in] order, then its bias."""
        half = [int(n_inputs), *map(int, hidden), int(code_size)]
        sizes = [*half, *half[-2::-1]]
        net = cls(sizes, np.zeros(_count(sizes), np.float32))
        state = np.array([stable_key("torchbc-autoencoder", int(seed))], dtype=np.uint64)
        for layer in range(len(sizes) - 1):
            bound = 1.0 / math.sqrt(sizes[layer])
            w = np.empty(sizes[layer + 1] * sizes[layer], np.float32)
            K.splitmix_uniform(state, w, bound)
            net.weight(layer)[:] = w.reshape(sizes[layer + 1], sizes[layer]).T
            K.splitmix_uniform(state, net.bias(layer), bound)
        return net

    # -- views and facts
    @property
    def n_inputs(self) -> int:
        return int(self.sizes[0])

    @property
    def code_size(self) -> int:
        return int(self.sizes[self.code_layer + 1])

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(int(v) for v in self.sizes[1 : self.code_layer + 1])

    def weight(self, layer: int, vec: "np.ndarray | None" = None) -> np.ndarray:
        """Layer `layer`'s weight [in, out] as a view of theta (or of `vec`, a vector in theta's layout)."""
        n_in, n_out = int(self.sizes[layer]), int(self.sizes[layer + 1])
        src = self.theta if vec is None else vec
        return src[self.w_off[layer] : self.w_off[layer] + n_in * n_out].reshape(n_in, n_out)

    def bias(self, layer: int, vec: "np.ndarray | None" = None) -> np.ndarray:
        n_out = int(self.sizes[layer + 1])
        src = self.theta if vec is None else vec
        return src[self.b_off[layer] : self.b_off[layer] + n_out]

    def copy(self) -> "Network":
        return Network(self.sizes.copy(), self.theta.copy())

    # -- torch's layout (files, oracle)
    def torch_params(self, vec: "np.ndarray | None" = None) -> list[np.ndarray]:
        """Per nn.Linear parameter in order (encoder then decoder; weight [out, in], bias): copies of
        theta's (or `vec`'s) values."""
        out = []
        for layer in range(self.sizes.size - 1):
            out += [np.ascontiguousarray(self.weight(layer, vec).T), self.bias(layer, vec).copy()]
        return out

    def from_torch_params(self, params: "list[np.ndarray]") -> np.ndarray:
        """The inverse of torch_params: a vector in theta's layout (ValueError naming a shape that does not fit)."""
        n_layers = self.sizes.size - 1
        if len(params) != 2 * n_layers:
            raise ValueError(f"{len(params)} parameters, but the network has {2 * n_layers}")
        vec = np.empty(self.n_params, np.float32)
        for layer in range(n_layers):
            w, b = (np.asarray(p) for p in params[2 * layer : 2 * layer + 2])
            want = (int(self.sizes[layer + 1]), int(self.sizes[layer]))
            if w.shape != want or b.shape != want[:1]:
                raise ValueError(f"layer {layer}'s parameters are {w.shape}, {b.shape}; its sizes need {want}")
            self.weight(layer, vec)[:] = w.T
            self.bias(layer, vec)[:] = b
        return vec

    def torch_state(self) -> tuple[dict, dict]:
        """(encoder, decoder) state dicts as nn.Sequential names them ("0.weight", "0.bias", "2.weight", ...)."""
        params, half = self.torch_params(), (self.sizes.size - 1) // 2
        dicts: tuple[dict, dict] = ({}, {})
        for k, p in enumerate(params):
            layer = k // 2
            part, idx = (0, layer) if layer < half else (1, layer - half)
            dicts[part][f"{2 * idx}.{'weight' if k % 2 == 0 else 'bias'}"] = torch.from_numpy(p)
        return dicts

    @classmethod
    def from_torch_state(cls, enc: dict, dec: dict) -> "Network":
        """The network whose nn.Sequential state dicts are (enc, dec); ValueError if they do not make one."""
        params: list = []
        for part in (enc, dec):
            n = len(part) // 2
            if sorted(part) != sorted(f"{2 * i}.{k}" for i in range(n) for k in ("weight", "bias")) or n == 0:
                raise ValueError(f"the network's tensors are not Linear layers: {sorted(part)[:6]}")
            for i in range(n):
                w = np.asarray(part[f"{2 * i}.weight"].detach().cpu().numpy(), np.float32)
                b = np.asarray(part[f"{2 * i}.bias"].detach().cpu().numpy(), np.float32)
                if w.ndim != 2:
                    raise ValueError(f"weight {2 * i} has shape {w.shape}")
                params += [w, b]
        sizes = [int(params[0].shape[1])] + [int(p.shape[0]) for p in params[0::2]]
        net = cls(sizes, np.zeros(_count(sizes), np.float32))
        net.theta[:] = net.from_torch_params(params)
        return net

    def torch_modules(self, device: "str | torch.device" = "cpu") -> tuple[nn.Sequential, nn.Sequential]:
        """(encoder, decoder) as nn.Sequential copies on `device` (nothing random is drawn)."""
        enc_sd, dec_sd = self.torch_state()
        half = (self.sizes.size - 1) // 2
        parts = []
        for sd, first in ((enc_sd, 0), (dec_sd, half)):
            mods: list[nn.Module] = []
            for layer in range(first, first + half):
                lin = nn.utils.skip_init(nn.Linear, int(self.sizes[layer]), int(self.sizes[layer + 1]), device=device)
                mods.append(lin)
                if self.act[layer]:
                    mods.append(nn.Tanh())
            seq = nn.Sequential(*mods)
            seq.load_state_dict(sd, strict=True)
            parts.append(seq.eval())
        return parts[0], parts[1]

    # -- growth
    def pad(self, vec: np.ndarray, n_new: int) -> np.ndarray:
        """`vec` (theta's layout) for a network with `n_new` more inputs and outputs: zero rows into
        the first layer's weight, zero columns out of the last layer's weight and bias."""
        grown = self.grown_sizes(n_new)
        out = Network(grown, np.zeros(_count(grown), np.float32))
        last = self.sizes.size - 2
        for layer in range(last + 1):
            w, b = out.weight(layer), out.bias(layer)
            w[: self.sizes[layer], : self.sizes[layer + 1]] = self.weight(layer, vec)
            b[: self.sizes[layer + 1]] = self.bias(layer, vec)
        return out.theta

    def grown_sizes(self, n_new: int) -> np.ndarray:
        sizes = self.sizes.copy()
        sizes[0] += n_new
        sizes[-1] += n_new
        return sizes

    def grown(self, n_new: int) -> "Network":
        """A copy with `n_new` more inputs and outputs (the end of a grown vocabulary), weighted zero in and out."""
        return Network(self.grown_sizes(n_new), self.pad(self.theta, n_new))

    # -- values
    def encode(self, rows: Rows, n_layers: "int | None" = None) -> np.ndarray:
        """float32 [n, width]: layer n_layers−1's output of each row (default: the code)."""
        n_layers = self.code_layer + 1 if n_layers is None else int(n_layers)
        chunk = max(1, min(ENCODE_CHUNK, rows.n))
        acts, a_off = _scratch(self.sizes, chunk)
        width = int(self.sizes[n_layers])
        out = np.zeros(rows.n * width, np.float32)
        K.encode(rows.indptr, rows.pos, rows.val, self.theta, self.sizes, self.act, self.w_off, self.b_off,
                 n_layers, acts, a_off, chunk, out)  # fmt: skip
        return out.reshape(rows.n, width)

    def sq_error(self, rows: Rows) -> float:
        """float64 sum of every row's squared reconstruction error (rows in order, features ascending)."""
        chunk = max(1, min(ENCODE_CHUNK, rows.n))
        acts, a_off = _scratch(self.sizes, chunk)
        xb = np.empty(chunk * self.n_inputs, np.float32)
        return float(K.sq_error_rows(rows.indptr, rows.pos, rows.val, self.theta, self.sizes, self.act,
                                     self.w_off, self.b_off, acts, a_off, chunk, xb))  # fmt: skip


def _count(sizes: "list[int] | np.ndarray") -> int:
    s = np.asarray(sizes, np.int64)
    return int((s[:-1] * s[1:] + s[1:]).sum())


def _scratch(sizes: np.ndarray, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Activation scratch for `rows` rows of every layer, and each layer's offset in it."""
    per = sizes[1:] * rows
    return np.empty(int(per.sum()), np.float32), np.concatenate([[0], np.cumsum(per)[:-1]]).astype(np.int64)


@dataclass(eq=False)
class AdamState:
    """Adam's first and second moments (float32, theta's layout) and how many steps it took."""

    m: np.ndarray
    v: np.ndarray
    step: int = 0

    @classmethod
    def zeros(cls, n: int) -> "AdamState":
        return cls(np.zeros(n, np.float32), np.zeros(n, np.float32), 0)

    def copy(self) -> "AdamState":
        return AdamState(self.m.copy(), self.v.copy(), self.step)

    def powers(self) -> np.ndarray:
        """float64 [β1^t, β2^t] for t = step, as the kernels' running products leave them (t multiplications)."""
        p = np.ones(2, np.float64)
        for _ in range(self.step):
            if p[0] == 0.0 and p[1] == 0.0:
                break
            p[0] = p[0] * K.BETA1
            p[1] = p[1] * K.BETA2
        return p


def train_epochs(
    net: Network,
    adam: AdamState,
    rows: Rows,
    epochs: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    order_rng: np.random.Generator,
    on_epoch: Callable[[float], None],
    device: "str | torch.device" = "cpu",
) -> None:
    """`epochs` epochs of Adam on `rows` (in place: net.theta, adam), minibatches of `batch_size` in the
    order of `order_rng.permutation(n)` per epoch; `on_epoch(mean loss)` after each (the float64 sum of
    each batch's mean loss times its rows, / n)."""
    dev = torch.device(device)
    if dev.type != "cpu":
        return _train_torch(net, adam, rows, epochs, batch_size, lr, weight_decay, order_rng, on_epoch, dev)
    b = max(1, min(int(batch_size), rows.n))
    acts, a_off = _scratch(net.sizes, b)
    grad = np.empty(net.n_params, np.float32)
    mirror = np.empty(net.n_mirror, np.float32)
    K.sync_mirror(net.theta, mirror, net.sizes, net.w_off, net.mi_off)
    xb = np.empty(b * net.n_inputs, np.float32)
    d0, d1 = (np.empty(b * int(net.sizes.max()), np.float32) for _ in range(2))
    powers, steps = adam.powers(), np.array([adam.step], np.int64)
    for _ in range(int(epochs)):
        order = order_rng.permutation(rows.n).astype(np.int64)
        total = K.epoch(rows.indptr, rows.pos, rows.val, order, b, net.theta, mirror, grad, adam.m, adam.v,
                        float(lr), float(weight_decay), powers, steps, net.sizes, net.act, net.w_off, net.b_off,
                        net.mi_off, acts, a_off, xb, d0, d1)  # fmt: skip
        adam.step = int(steps[0])
        on_epoch(total / rows.n)


def _torch_forward(params: list, x: torch.Tensor, act: np.ndarray, n_layers: int) -> torch.Tensor:
    """Layers 0..n_layers−1 in torch ops (x dense or sparse [n, in]; params: [in, out] weights, biases)."""
    h = x
    for layer in range(n_layers):
        w, b = params[2 * layer], params[2 * layer + 1]
        h = (torch.sparse.mm(h, w) if h.is_sparse else h @ w) + b
        if act[layer]:
            h = torch.tanh(h)
    return h


def torch_params(net: Network, device: torch.device) -> list[torch.Tensor]:
    """theta's layers as torch tensors on `device` ([in, out] weights, biases): copies."""
    out = []
    for layer in range(net.sizes.size - 1):
        out += [
            torch.from_numpy(net.weight(layer).copy()).to(device),
            torch.from_numpy(net.bias(layer).copy()).to(device),
        ]
    return out


def torch_encode(net: Network, params: list, x: torch.Tensor) -> torch.Tensor:
    """The code of each row of x (a torch tensor on params' device), in torch ops."""
    with torch.no_grad():
        return _torch_forward(params, x, net.act, net.code_layer + 1)


def _train_torch(net, adam, rows, epochs, batch_size, lr, wd, order_rng, on_epoch, dev) -> None:
    """train_epochs on a torch device: the same model, batches and update in torch eager ops."""
    import scipy.sparse as sp

    params = [p.requires_grad_() for p in torch_params(net, dev)]
    views = [(net.weight(k // 2), net.bias(k // 2))[k % 2] for k in range(len(params))]
    moments = [[torch.from_numpy((net.weight(k // 2, vec), net.bias(k // 2, vec))[k % 2].copy()).to(dev)
                for k in range(len(params))] for vec in (adam.m, adam.v)]  # fmt: skip
    x = sp.csr_matrix((rows.val, rows.pos, rows.indptr), shape=(rows.n, net.n_inputs))
    p1, p2 = (float(v) for v in adam.powers())
    for _ in range(int(epochs)):
        order = order_rng.permutation(rows.n)
        total = 0.0
        for lo in range(0, rows.n, int(batch_size)):
            xb = torch.from_numpy(x[order[lo : lo + int(batch_size)]].toarray()).to(dev)
            diff = _torch_forward(params, xb, net.act, net.sizes.size - 1) - xb
            loss = diff.square().mean()
            for p in params:
                p.grad = None
            loss.backward()
            p1, p2 = p1 * K.BETA1, p2 * K.BETA2
            step_size, bc2 = lr / (1.0 - p1), math.sqrt(1.0 - p2)
            with torch.no_grad():
                for p, m, v in zip(params, *moments):
                    g = p.grad if wd == 0 else p.grad + float(np.float32(wd)) * p
                    m.mul_(K.BETA1).add_(g, alpha=1.0 - K.BETA1)
                    v.mul_(K.BETA2).addcmul_(g, g, value=1.0 - K.BETA2)
                    p.copy_(p.double() - step_size * (m.double() / (v.double().sqrt() / bc2 + K.EPS)))
            adam.step += 1
            total += float(diff.detach().double().square().sum()) / xb.numel() * xb.shape[0]
        on_epoch(total / rows.n)
    for k, p in enumerate(params):
        views[k][...] = p.detach().cpu().numpy()
        for vec, mom in zip((adam.m, adam.v), moments):
            (net.weight(k // 2, vec), net.bias(k // 2, vec))[k % 2][...] = mom[k].cpu().numpy()
