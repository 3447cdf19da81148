"""An autoencoder over SPIRIT vectors whose bottleneck code is the BC (paper §5's future work).

The input is a behaviour's SPIRIT vector minus 1/3 (what `BehaviourSet.spirit`
gives), restricted to the features that are non-zero in at least one training
behaviour (the "vocabulary": every other feature was constant in training, so
the network could learn nothing about it). A forest domain has 196,608 SPIRIT
features, but a few thousand behaviours touch only a small fraction of them,
and the network reads its input through one sparse matrix product, so memory
scales with the vocabulary, not with 2**16 states.

Encoder: Linear → tanh per hidden layer → Linear to `code_size`; the decoder
mirrors it. Loss: mean squared reconstruction error, Adam. With a fixed `seed`
on CPU, fitting twice gives the same network bit for bit (initialisation and
shuffling use their own generators; no global random state is touched).
"""

from __future__ import annotations

import copy
from numbers import Integral, Real
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
from sklearn.base import BaseEstimator, TransformerMixin, _fit_context
from sklearn.utils._param_validation import Interval
from sklearn.utils.validation import check_is_fitted, validate_data
from torch import nn
from tqdm.auto import tqdm

from torchbc.core.bcs import BC, SpiritBC, SpiritContext, pairwise_euclidean
from torchbc.core.sim import Episodes, World
from torchbc.sensors import N_ACTIONS, n_spirit_features


def build_network(n_inputs: int, hidden: tuple[int, ...], code_size: int) -> tuple[nn.Sequential, nn.Sequential]:
    """(encoder, decoder) for the given layer sizes."""
    sizes = [n_inputs, *hidden, code_size]
    enc: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        enc.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            enc.append(nn.Tanh())
    rev = sizes[::-1]
    dec: list[nn.Module] = []
    for i in range(len(rev) - 1):
        dec.append(nn.Linear(rev[i], rev[i + 1]))
        if i < len(rev) - 2:
            dec.append(nn.Tanh())
    return nn.Sequential(*enc), nn.Sequential(*dec)


def _rows(X: "np.ndarray | sp.csr_matrix", idx: np.ndarray, vocab: np.ndarray) -> torch.Tensor:
    sub = X[idx][:, vocab]
    dense = sub.toarray() if sp.issparse(sub) else np.asarray(sub)
    return torch.from_numpy(np.ascontiguousarray(dense, dtype=np.float32))


class SpiritAutoencoder(TransformerMixin, BaseEstimator):
    """Learns a `code_size`-dimensional BC from SPIRIT vectors (labels, if given, are ignored).

    code_size: bottleneck width (the BC's dimension). hidden: widths of the hidden
    layers between input and code (depth = len(hidden) + 1 linear layers each
    way). epochs, batch_size, lr, weight_decay: Adam training. seed: initial
    weights and batch order. device: where to train ("cpu", "cuda", ...).
    log_dir: a TensorBoard folder for the per-epoch loss (None: no logging).
    progress: show a progress bar over epochs.
    """

    _parameter_constraints: dict = {
        "code_size": [Interval(Integral, 1, 4096, closed="both")],
        "hidden": [tuple, list],
        "epochs": [Interval(Integral, 1, 100_000, closed="both")],
        "batch_size": [Interval(Integral, 1, 1_000_000, closed="both")],
        "lr": [Interval(Real, 0, 10, closed="right")],
        "weight_decay": [Interval(Real, 0, None, closed="left")],
        "seed": [Interval(Integral, 0, 2**63 - 1, closed="both")],
        "device": [str],
        "log_dir": [str, None],
        "progress": ["boolean"],
    }

    def __init__(
        self,
        code_size: int = 8,
        hidden: tuple[int, ...] = (128,),
        epochs: int = 60,
        batch_size: int = 128,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        seed: int = 0,
        device: str = "cpu",
        log_dir: "str | None" = None,
        progress: bool = False,
    ) -> None:
        self.code_size = code_size
        self.hidden = hidden
        self.epochs = epochs
        self.batch_size = batch_size
        self.lr = lr
        self.weight_decay = weight_decay
        self.seed = seed
        self.device = device
        self.log_dir = log_dir
        self.progress = progress

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.sparse = True
        tags.non_deterministic = False
        return tags

    def check_settings(self) -> None:
        self._hidden()

    def state_tensors(self) -> tuple[dict, dict]:
        """The fitted state: the vocabulary and the encoder's and decoder's weights; the loss curve."""
        check_is_fitted(self)
        tensors = {"vocab": torch.from_numpy(self.vocab_)}
        for part, net in (("encoder.", self.encoder_), ("decoder.", self.decoder_)):
            for k, v in net.state_dict().items():
                tensors[part + k] = v.detach().cpu().contiguous()
        return tensors, {"loss_curve": list(self.loss_curve_)}

    def load_state(self, tensors: dict, fitted: dict) -> None:
        """The inverse of `state_tensors`; ValueError / RuntimeError if anything does not fit."""
        vocab = tensors["vocab"].numpy().astype(np.int64)
        if vocab.ndim != 1 or vocab.size == 0 or vocab.min() < 0 or vocab.max() >= self.n_features_in_:
            raise ValueError("vocabulary out of range")
        enc, dec = build_network(vocab.size, self._hidden(), int(self.code_size))
        enc.load_state_dict({k[8:]: v for k, v in tensors.items() if k.startswith("encoder.")}, strict=True)
        dec.load_state_dict({k[8:]: v for k, v in tensors.items() if k.startswith("decoder.")}, strict=True)
        self.vocab_, self.encoder_, self.decoder_ = vocab, enc.eval(), dec.eval()
        self.loss_curve_ = [float(v) for v in fitted.get("loss_curve", [])]

    def fit_summary(self) -> dict:
        return {
            "vocabulary": int(self.vocab_.size),
            "final_loss": self.loss_curve_[-1],
            "first_loss": self.loss_curve_[0],
        }

    def _hidden(self) -> tuple[int, ...]:
        h = tuple(self.hidden)
        if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= 65536 for v in h):
            raise ValueError(f"hidden={self.hidden!r} must be a list of layer widths in 1 to 65536")
        return tuple(int(v) for v in h)

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y: Any = None) -> "SpiritAutoencoder":
        """Train on the rows of `X` (dense or CSR); fitted: `vocab_`, `encoder_`, `decoder_`, `loss_curve_`."""
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64)
        hidden = self._hidden()
        dev = torch.device(self.device)
        if sp.issparse(X):
            used = np.unique(X.indices[X.data != 0])
        else:
            used = np.flatnonzero((X != 0).any(axis=0))
        self.vocab_ = used.astype(np.int64) if used.size else np.zeros(1, dtype=np.int64)
        gen = torch.Generator().manual_seed(int(self.seed))
        enc, dec = build_network(self.vocab_.size, hidden, int(self.code_size))
        with torch.no_grad():  # deterministic initialisation from our own generator
            for m in (*enc, *dec):
                if isinstance(m, nn.Linear):
                    bound = 1.0 / float(np.sqrt(m.in_features))
                    m.weight.copy_(torch.rand(m.weight.shape, generator=gen) * 2 * bound - bound)
                    m.bias.copy_(torch.rand(m.bias.shape, generator=gen) * 2 * bound - bound)
        enc, dec = enc.to(dev), dec.to(dev)
        opt = torch.optim.Adam(
            [*enc.parameters(), *dec.parameters()], lr=float(self.lr), weight_decay=float(self.weight_decay)
        )
        order_rng = np.random.default_rng(int(self.seed))
        n = X.shape[0]
        writer = None
        if self.log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(self.log_dir)
        self.loss_curve_: list[float] = []
        bar = tqdm(range(int(self.epochs)), desc="autoencoder", unit="epoch", disable=not self.progress, leave=False)
        try:
            for epoch in bar:
                order = order_rng.permutation(n)
                total = 0.0
                for lo in range(0, n, int(self.batch_size)):
                    xb = _rows(X, order[lo : lo + int(self.batch_size)], self.vocab_).to(dev)
                    loss = (dec(enc(xb)) - xb).square().mean()
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    total += float(loss.detach()) * xb.shape[0]
                self.loss_curve_.append(total / n)
                bar.set_postfix(loss=f"{total / n:.3g}")
                if writer is not None:
                    writer.add_scalar("autoencoder/loss", total / n, epoch + 1)
        finally:
            if writer is not None:
                writer.close()
        self.encoder_ = enc.cpu().eval()
        self.decoder_ = dec.cpu().eval()
        return self

    def transform(self, X) -> np.ndarray:
        """float64 [n, code_size]: the bottleneck code of each row."""
        check_is_fitted(self)
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64, reset=False)
        out = []
        with torch.no_grad():
            for lo in range(0, X.shape[0], 4096):
                out.append(self.encoder_(_rows(X, np.arange(lo, min(lo + 4096, X.shape[0])), self.vocab_)))
        code = torch.cat(out) if out else torch.zeros(0, int(self.code_size))
        return code.double().numpy()

    def reconstruction_error(self, X) -> float:
        """Mean squared reconstruction error over the vocabulary features of `X`."""
        check_is_fitted(self)
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64, reset=False)
        with torch.no_grad():
            xb = _rows(X, np.arange(X.shape[0]), self.vocab_)
            return float((self.decoder_(self.encoder_(xb)) - xb).square().mean())

    def to_bc(self) -> "EncoderBC":
        check_is_fitted(self)
        return EncoderBC(self.encoder_, self.vocab_, self.n_features_in_)


class EncoderBC(BC):
    """The autoencoder's code of each behaviour's SPIRIT vector; Euclidean distance.

    Features are computed from SPIRIT's per-run local layout: its non-zero
    entries are mapped to the encoder's vocabulary (features outside it are
    dropped, as they were constant in training) and fed through the first layer
    as one sparse matrix product.
    """

    name = "autoencoder"
    euclidean = True

    def __init__(self, encoder: nn.Sequential, vocab: np.ndarray, n_features: int) -> None:
        self.encoder = encoder.eval()
        self.vocab = torch.as_tensor(np.asarray(vocab), dtype=torch.int64)
        self.n_global = int(n_features)
        self.spirit = SpiritBC()
        self._device = torch.device("cpu")
        # global SPIRIT feature -> position in the vocabulary (-1: not in it), built once
        self.lut = torch.full((self.n_global,), -1, dtype=torch.int64)
        self.lut[self.vocab] = torch.arange(self.vocab.numel())

    def _to(self, device: torch.device) -> None:
        if device != self._device:
            # a copy: nn.Module.to moves in place, and the encoder is the learner's `encoder_`,
            # which transform(), reconstruction_error() and the next to_bc() expect on the CPU
            self.encoder = copy.deepcopy(self.encoder).to(device)
            self.lut = self.lut.to(device)
            self._device = device

    def context(self, world: World, tasks: torch.Tensor) -> SpiritContext:
        if n_spirit_features(world.n_states) != self.n_global:
            raise ValueError(
                f"this autoencoder BC was trained on {self.n_global} SPIRIT features; the target domain has "
                f"{n_spirit_features(world.n_states)} (a forest and a non-forest domain cannot share a learned BC)"
            )
        self._to(world.device)
        return self.spirit.context(world, tasks)

    def features(self, episodes: Episodes, ctx: SpiritContext, n_runs: int) -> torch.Tensor:
        dev = self.spirit.features(episodes, ctx, n_runs)  # [R, P, L]
        r, p, _ = dev.shape
        rr, pp, ll = dev.nonzero(as_tuple=True)
        state = ctx.states[rr, ll // N_ACTIONS]
        pos = self.lut[(state.clamp_max(ctx.n_states - 1) * N_ACTIONS + ll % N_ACTIONS)]
        keep = (pos >= 0) & (state < ctx.n_states)
        first = self.encoder[0]
        x = torch.sparse_coo_tensor(
            torch.stack([(rr * p + pp)[keep], pos[keep]]),
            dev[rr, pp, ll][keep],
            (r * p, self.vocab.numel()),
            check_invariants=False,
        )
        with torch.no_grad():
            h = torch.sparse.mm(x, first.weight.t()) + first.bias
            code = self.encoder[1:](h) if len(self.encoder) > 1 else h
        return code.reshape(r, p, -1).to(torch.float32)

    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return pairwise_euclidean(a, b)
