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

Incremental learning (design §7.5): `partial_fit(X)` adds the rows to a replay
buffer of at most `replay_size` rows (reservoir sampling, so every row seen so
far is equally likely to be in it) and trains `partial_epochs` epochs on the
buffer, continuing the network and Adam's state. Features first seen in a later
chunk join the vocabulary, with zero weights in and out. The buffer, Adam's
state and the generator are kept in `stream_` and saved with the learner.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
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
from torchbc.errors import UsageError
from torchbc.learners.weights import check_stream_features, warn_no_stream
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


def init_network(
    n_inputs: int, hidden: tuple[int, ...], code_size: int, seed: int
) -> tuple[nn.Sequential, nn.Sequential]:
    """`build_network` with `U[−1/√fan_in, 1/√fan_in]` weights and biases from a generator seeded with `seed`."""
    gen = torch.Generator().manual_seed(int(seed))
    enc, dec = build_network(n_inputs, hidden, int(code_size))
    with torch.no_grad():  # deterministic initialisation from our own generator
        for m in (*enc, *dec):
            if isinstance(m, nn.Linear):
                bound = 1.0 / float(np.sqrt(m.in_features))
                m.weight.copy_(torch.rand(m.weight.shape, generator=gen) * 2 * bound - bound)
                m.bias.copy_(torch.rand(m.bias.shape, generator=gen) * 2 * bound - bound)
    return enc, dec


def used_features(X: "np.ndarray | sp.csr_matrix") -> np.ndarray:
    """int64: the features non-zero in at least one row, in increasing order."""
    if sp.issparse(X):
        return np.unique(X.indices[X.data != 0]).astype(np.int64)
    return np.flatnonzero((X != 0).any(axis=0)).astype(np.int64)


def _rng_state(rng: np.random.Generator) -> dict:
    st = rng.bit_generator.state
    if st["bit_generator"] != "PCG64":
        raise ValueError(f"cannot store a {st['bit_generator']} generator")
    return {
        "bit_generator": "PCG64",
        "state": str(st["state"]["state"]),
        "inc": str(st["state"]["inc"]),
        "has_uint32": int(st["has_uint32"]),
        "uinteger": int(st["uinteger"]),
    }


def _rng_from_state(state: dict) -> np.random.Generator:
    if state.get("bit_generator") != "PCG64":
        raise ValueError(f"unknown generator {state.get('bit_generator')!r}")
    bits = np.random.PCG64()
    bits.state = {
        "bit_generator": "PCG64",
        "state": {"state": int(state["state"]), "inc": int(state["inc"])},
        "has_uint32": int(state["has_uint32"]),
        "uinteger": int(state["uinteger"]),
    }
    return np.random.Generator(bits)


@dataclass(frozen=True, eq=False)
class ReplayStream:
    """The autoencoder's state under `partial_fit` (design §7.5).

    buffer: float64 CSR [≤ replay_size, n_features], the replay buffer (global SPIRIT layout).
    seen: how many rows all partial_fit calls have offered (the buffer holds min(seen, replay_size)).
    rng_state: the generator of reservoir draws and batch orders, as `_rng_state` gives it.
    adam: per parameter index, Adam's `step`, `exp_avg` and `exp_avg_sq` (CPU tensors).
    """

    buffer: sp.csr_matrix
    seen: int
    rng_state: dict
    adam: dict


def reservoir(
    buffer: sp.csr_matrix, seen: int, rows: sp.csr_matrix, size: int, rng: np.random.Generator
) -> sp.csr_matrix:
    """The buffer after offering `rows` to it (Vitter's Algorithm R).

    While the buffer has room, rows are appended (no draw); row number t (0-based
    over the whole stream) after that draws j uniform in 0..t and replaces slot j
    if j < size. After n rows, every one of them is in the buffer with
    probability min(1, size / n), whichever chunk it came in.
    """
    n_buf, m = buffer.shape[0], rows.shape[0]
    free = max(0, min(size - n_buf, m))
    src = np.arange(n_buf + free)
    rest = m - free
    if rest > 0:
        t = seen + free + np.arange(rest, dtype=np.int64)
        j = rng.integers(0, t + 1)
        for i in np.flatnonzero(j < size):  # in stream order: a later row replacing the same slot wins
            src[j[i]] = n_buf + free + i
    return sp.vstack([buffer, rows], format="csr", dtype=np.float64)[src]


def _grow(
    enc: nn.Sequential, dec: nn.Sequential, adam: dict, n_new: int, hidden: tuple[int, ...], code_size: int
) -> tuple[nn.Sequential, nn.Sequential, dict]:
    """Copies of the networks and Adam's state with `n_new` more inputs and outputs (the features at the
    end of a grown vocabulary): zero weights into the encoder and out of the decoder, zero bias and zero
    Adam moments for them, so the code of every earlier row stays what it was until training moves them."""
    enc, dec = copy.deepcopy(enc), copy.deepcopy(dec)
    adam = {i: {k: v.detach().clone() for k, v in st.items()} for i, st in adam.items()}
    if n_new == 0:
        return enc, dec, adam
    new_enc, new_dec = build_network(enc[0].in_features + n_new, hidden, code_size)
    e, d = enc.state_dict(), dec.state_dict()
    w_in, w_out, b_out = e["0.weight"], d[f"{len(dec) - 1}.weight"], d[f"{len(dec) - 1}.bias"]
    e["0.weight"] = torch.cat([w_in, w_in.new_zeros(w_in.shape[0], n_new)], 1)
    d[f"{len(dec) - 1}.weight"] = torch.cat([w_out, w_out.new_zeros(n_new, w_out.shape[1])])
    d[f"{len(dec) - 1}.bias"] = torch.cat([b_out, b_out.new_zeros(n_new)])
    new_enc.load_state_dict(e, strict=True)
    new_dec.load_state_dict(d, strict=True)
    n_params = len(list(new_enc.parameters())) + len(list(new_dec.parameters()))
    for i, dim in ((0, 1), (n_params - 2, 0), (n_params - 1, 0)):  # encoder's first weight; decoder's last weight, bias
        if i in adam:
            for k in ("exp_avg", "exp_avg_sq"):
                v = adam[i][k]
                shape = list(v.shape)
                shape[dim] = n_new
                adam[i][k] = torch.cat([v, v.new_zeros(shape)], dim)
    return new_enc, new_dec, adam


def _rows(X: "np.ndarray | sp.csr_matrix", idx: np.ndarray, vocab: np.ndarray) -> torch.Tensor:
    sub = X[idx][:, vocab]
    dense = sub.toarray() if sp.issparse(sub) else np.asarray(sub)
    return torch.from_numpy(np.ascontiguousarray(dense, dtype=np.float32))


class SpiritAutoencoder(TransformerMixin, BaseEstimator):
    """Learns a `code_size`-dimensional BC from SPIRIT vectors (labels, if given, are ignored).

    code_size: bottleneck width (the BC's dimension). hidden: widths of the hidden
    layers between input and code (depth = len(hidden) + 1 linear layers each
    way). epochs, batch_size, lr, weight_decay: Adam training. seed: initial
    weights and batch order. replay_size, partial_epochs: `partial_fit`'s
    replay buffer (rows) and epochs per call (design §7.5; `fit` ignores them).
    device: where to train ("cpu", "cuda", ...).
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
        "replay_size": [Interval(Integral, 1, 100_000_000, closed="both")],
        "partial_epochs": [Interval(Integral, 1, 100_000, closed="both")],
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
        replay_size: int = 2048,
        partial_epochs: int = 2,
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
        self.replay_size = replay_size
        self.partial_epochs = partial_epochs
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
        """The fitted state: the vocabulary and the encoder's and decoder's weights; the loss curve.

        Under partial_fit also the stream: `stream.buffer.data/indices/indptr` (the
        replay buffer, CSR), `stream.adam.<i>.step/exp_avg/exp_avg_sq` (Adam's state
        per parameter) and `fitted["stream"]` (rows seen, the generator's state).
        """
        check_is_fitted(self)
        tensors = {"vocab": torch.from_numpy(self.vocab_)}
        for part, net in (("encoder.", self.encoder_), ("decoder.", self.decoder_)):
            for k, v in net.state_dict().items():
                tensors[part + k] = v.detach().cpu().contiguous()
        fitted: dict = {"loss_curve": list(self.loss_curve_)}
        stream = getattr(self, "stream_", None)
        if stream is not None:
            buf = stream.buffer
            tensors["stream.buffer.data"] = torch.from_numpy(np.ascontiguousarray(buf.data, dtype=np.float64))
            tensors["stream.buffer.indices"] = torch.from_numpy(buf.indices.astype(np.int64))
            tensors["stream.buffer.indptr"] = torch.from_numpy(buf.indptr.astype(np.int64))
            for i, st in stream.adam.items():
                for k, v in st.items():
                    tensors[f"stream.adam.{i}.{k}"] = v.contiguous()
            fitted["stream"] = {"seen": int(stream.seen), "rows": int(buf.shape[0]), "rng": dict(stream.rng_state)}
        return tensors, fitted

    def load_state(self, tensors: dict, fitted: dict) -> None:
        """The inverse of `state_tensors`; ValueError / RuntimeError if anything does not fit.

        A file without a stream (written by `fit`, or before partial_fit existed)
        loads as before; `partial_fit` on it starts a new stream (with a warning).
        """
        vocab = tensors["vocab"].numpy().astype(np.int64)
        if vocab.ndim != 1 or vocab.size == 0 or vocab.min() < 0 or vocab.max() >= self.n_features_in_:
            raise ValueError("vocabulary out of range")
        enc, dec = build_network(vocab.size, self._hidden(), int(self.code_size))
        enc.load_state_dict({k[8:]: v for k, v in tensors.items() if k.startswith("encoder.")}, strict=True)
        dec.load_state_dict({k[8:]: v for k, v in tensors.items() if k.startswith("decoder.")}, strict=True)
        self.vocab_, self.encoder_, self.decoder_ = vocab, enc.eval(), dec.eval()
        self.loss_curve_ = [float(v) for v in fitted.get("loss_curve", [])]
        if "stream" in fitted:
            self.stream_ = self._load_stream(tensors, dict(fitted["stream"]))

    def _load_stream(self, tensors: dict, info: dict) -> ReplayStream:
        if len(np.unique(self.vocab_)) != self.vocab_.size:
            raise ValueError("the vocabulary repeats a feature")
        rows, seen = int(info["rows"]), int(info["seen"])
        if rows != min(seen, int(self.replay_size)) or rows < 1:
            raise ValueError(f"a buffer of {rows} rows does not fit {seen} rows seen (replay_size {self.replay_size})")
        data = tensors["stream.buffer.data"].numpy()
        indices = tensors["stream.buffer.indices"].numpy()
        indptr = tensors["stream.buffer.indptr"].numpy()
        if data.dtype != np.float64 or indices.dtype != np.int64 or indptr.dtype != np.int64:
            raise ValueError("the replay buffer has the wrong dtypes")
        buffer = sp.csr_matrix((data, indices, indptr), shape=(rows, self.n_features_in_))
        buffer.check_format(full_check=True)
        if not np.isfinite(buffer.data).all():
            raise ValueError("the replay buffer is not finite")
        params = [*self.encoder_.parameters(), *self.decoder_.parameters()]
        adam: dict = {}
        for i, p in enumerate(params):
            keys = [f"stream.adam.{i}.{k}" for k in ("step", "exp_avg", "exp_avg_sq")]
            present = [k in tensors for k in keys]
            if not any(present):
                continue
            if not all(present):
                raise ValueError(f"Adam's state of parameter {i} is incomplete")
            step, avg, sq = (tensors[k] for k in keys)
            if step.numel() != 1 or avg.shape != p.shape or sq.shape != p.shape:
                raise ValueError(f"Adam's state of parameter {i} does not fit its shape {tuple(p.shape)}")
            adam[i] = {"step": step.reshape(()), "exp_avg": avg, "exp_avg_sq": sq}
        extra = [k for k in tensors if k.startswith("stream.adam.") and int(k.split(".")[2]) >= len(params)]
        if extra:
            raise ValueError(f"Adam's state names a parameter the network does not have ({extra[0]})")
        rng_state = dict(info["rng"])
        _rng_from_state(rng_state)  # checks it
        return ReplayStream(buffer=buffer, seen=seen, rng_state=rng_state, adam=adam)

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

    def _train(
        self,
        X: "np.ndarray | sp.csr_matrix",
        epochs: int,
        enc: nn.Sequential,
        dec: nn.Sequential,
        opt: torch.optim.Optimizer,
        order_rng: np.random.Generator,
        curve: list,
    ) -> None:
        """`epochs` epochs of Adam on the rows of `X` in batches, shuffled by `order_rng`; appends each epoch's loss."""
        dev = torch.device(self.device)
        n = X.shape[0]
        writer = None
        if self.log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(self.log_dir)
        bar = tqdm(range(int(epochs)), desc="autoencoder", unit="epoch", disable=not self.progress, leave=False)
        try:
            for _ in bar:
                order = order_rng.permutation(n)
                total = 0.0
                for lo in range(0, n, int(self.batch_size)):
                    xb = _rows(X, order[lo : lo + int(self.batch_size)], self.vocab_).to(dev)
                    loss = (dec(enc(xb)) - xb).square().mean()
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    total += float(loss.detach()) * xb.shape[0]
                curve.append(total / n)
                bar.set_postfix(loss=f"{total / n:.3g}")
                if writer is not None:
                    writer.add_scalar("autoencoder/loss", total / n, len(curve))
        finally:
            if writer is not None:
                writer.close()

    def _adam(self, enc: nn.Sequential, dec: nn.Sequential) -> torch.optim.Adam:
        return torch.optim.Adam(
            [*enc.parameters(), *dec.parameters()], lr=float(self.lr), weight_decay=float(self.weight_decay)
        )

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y: Any = None) -> "SpiritAutoencoder":
        """Train on the rows of `X` (dense or CSR); fitted: `vocab_`, `encoder_`, `decoder_`, `loss_curve_`."""
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64)
        hidden = self._hidden()
        dev = torch.device(self.device)
        used = used_features(X)
        self.vocab_ = used if used.size else np.zeros(1, dtype=np.int64)
        enc, dec = init_network(self.vocab_.size, hidden, int(self.code_size), int(self.seed))
        enc, dec = enc.to(dev), dec.to(dev)
        opt = self._adam(enc, dec)
        order_rng = np.random.default_rng(int(self.seed))
        self.loss_curve_: list[float] = []
        self.__dict__.pop("stream_", None)  # fit starts over: a stream before it is gone
        self._train(X, int(self.epochs), enc, dec, opt, order_rng, self.loss_curve_)
        self.encoder_ = enc.cpu().eval()
        self.decoder_ = dec.cpu().eval()
        return self

    @_fit_context(prefer_skip_nested_validation=True)
    def partial_fit(self, X, y: Any = None) -> "SpiritAutoencoder":
        """Add the rows of `X` to the replay buffer and train `partial_epochs` epochs on it (design §7.5).

        The first call initialises the network as `fit` does (vocabulary from `X`,
        weights from `seed`, a new Adam, batch order from `default_rng(seed)`), so
        with all rows fitting the buffer it equals `fit` with `epochs =
        partial_epochs`. Later calls continue the network, Adam's state and the
        generator; features first non-zero in a later chunk join the end of the
        vocabulary with zero weights into the encoder and out of the decoder. Two
        identical sequences of calls give identical networks on CPU. A learner
        fitted by `fit` (or loaded from a file written by one, or from before
        partial_fit existed) has no buffer: partial_fit warns and starts a new
        stream, as on an unfitted learner. A chunk with another feature count
        than the first is a UsageError naming both.
        """
        stream = getattr(self, "stream_", None)
        if stream is None and hasattr(self, "encoder_"):
            warn_no_stream(self)
        if stream is not None:
            check_stream_features(self, X)
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64, reset=stream is None)
        hidden = self._hidden()
        dev = torch.device(self.device)
        X = sp.csr_matrix(X, dtype=np.float64)
        used = used_features(X)
        if stream is None:
            vocab = used if used.size else np.zeros(1, dtype=np.int64)
            enc, dec = init_network(vocab.size, hidden, int(self.code_size), int(self.seed))
            order_rng = np.random.default_rng(int(self.seed))
            buffer, seen, adam, curve = sp.csr_matrix((0, X.shape[1]), dtype=np.float64), 0, {}, []
        else:
            if stream.buffer.shape[0] > int(self.replay_size):
                raise UsageError(
                    f"replay_size={self.replay_size} is smaller than the {stream.buffer.shape[0]} rows already "
                    f"in the replay buffer; it cannot shrink during a stream"
                )
            new = np.setdiff1d(used, self.vocab_, assume_unique=True)
            vocab = np.concatenate([self.vocab_, new])
            enc, dec, adam = _grow(self.encoder_, self.decoder_, stream.adam, new.size, hidden, int(self.code_size))
            order_rng = _rng_from_state(stream.rng_state)
            buffer, seen, curve = stream.buffer, stream.seen, list(self.loss_curve_)
        buffer = reservoir(buffer, seen, X, int(self.replay_size), order_rng)
        seen += X.shape[0]
        enc, dec = enc.to(dev).train(), dec.to(dev).train()
        opt = self._adam(enc, dec)
        if adam:
            opt.load_state_dict({"state": adam, "param_groups": opt.state_dict()["param_groups"]})
        old_vocab = getattr(self, "vocab_", None)
        self.vocab_ = vocab  # _train reads the rows through it
        try:
            self._train(buffer, int(self.partial_epochs), enc, dec, opt, order_rng, curve)
        except BaseException:
            if old_vocab is None:
                del self.vocab_
            else:
                self.vocab_ = old_vocab
            raise
        state = {
            int(i): {k: (v.detach().cpu().clone() if torch.is_tensor(v) else torch.tensor(v)) for k, v in st.items()}
            for i, st in opt.state_dict()["state"].items()
        }
        self.encoder_ = enc.cpu().eval()
        self.decoder_ = dec.cpu().eval()
        self.loss_curve_ = curve
        self.stream_ = ReplayStream(buffer=buffer, seen=seen, rng_state=_rng_state(order_rng), adam=state)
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
