"""An autoencoder over SPIRIT vectors whose bottleneck code is the BC (paper §5's future work).

The input is a behaviour's SPIRIT vector minus 1/3 (what `BehaviourSet.spirit`
gives), restricted to the features that are non-zero in at least one training
behaviour (the "vocabulary": every other feature was constant in training, so
the network could learn nothing about it). A forest domain has 196,608 SPIRIT
features, but a few thousand behaviours touch only a small fraction of them,
and the network reads its input sparsely (only a row's stored entries), so
memory scales with the vocabulary, not with 2**16 states.

Encoder: Linear → tanh per hidden layer → Linear to `code_size`; the decoder
mirrors it. Loss: mean squared reconstruction error, Adam. On the CPU every value
(training, codes, errors) is computed by torchbc's own kernels in one fixed order
(`torchbc.kernels.mlp`, design §7.3), so with a fixed `seed` fitting gives
the same network bit for bit on any x86-64 CPU and thread count (initialisation
and shuffling use their own generators; no global random state is touched). On a
CUDA device training and codes run the same model in torch ops: statistically
equivalent, not the same bits.

Incremental learning (design §7.5): `partial_fit(X)` adds the rows to a replay
buffer of at most `replay_size` rows (reservoir sampling, so every row seen so
far is equally likely to be in it) and trains `partial_epochs` epochs on the
buffer, continuing the network and Adam's state. Features first seen in a later
chunk join the vocabulary, with zero weights in and out. The buffer, Adam's
state and the generator are kept in `stream_` and saved with the learner.
"""

from __future__ import annotations

from numbers import Integral, Real
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
from sklearn.base import BaseEstimator, TransformerMixin, _fit_context
from sklearn.utils._param_validation import Interval
from sklearn.utils.validation import check_is_fitted, validate_data
from tqdm.auto import tqdm

from torchbc.core.bcs import BC, SpiritBC, SpiritContext, pairwise_euclidean
from torchbc.core.sim import Episodes, World
from torchbc.errors import UsageError
from torchbc.kernels import mlp as mlp_kernels
from torchbc.learners.mlp import AdamState, Network, Rows, torch_encode, torch_params, train_epochs, vocab_rows
from torchbc.learners.replay import ReplayStream, load_stream, reservoir, rng_from_state, rng_state, stream_tensors
from torchbc.learners.weights import check_stream_features, warn_no_stream
from torchbc.sensors import N_ACTIONS, n_spirit_features

NETWORK_FORMAT = 2  # fitted["network"]: 2, trained by torchbc's kernels; absent: 1, trained by torch (same layout)


def used_features(X: "np.ndarray | sp.csr_matrix") -> np.ndarray:
    """int64: the features non-zero in at least one row, in increasing order."""
    if sp.issparse(X):
        return np.unique(X.indices[X.data != 0]).astype(np.int64)
    return np.flatnonzero((X != 0).any(axis=0)).astype(np.int64)


def _lut(vocab: np.ndarray, n_features: int) -> np.ndarray:
    """int64 [n_features]: each global feature's position in the vocabulary, −1 outside it."""
    lut = np.full(int(n_features), -1, dtype=np.int64)
    lut[vocab] = np.arange(vocab.size)
    return lut


def _input_rows(X: "np.ndarray | sp.csr_matrix", vocab: np.ndarray, n_features: int) -> Rows:
    """The rows of X (float64, global features) over the vocabulary, as the kernels read them."""
    X = X if sp.issparse(X) and X.format == "csr" else sp.csr_matrix(X, dtype=np.float64)
    return vocab_rows(X.indptr, X.indices, X.data, _lut(vocab, n_features))


class SpiritAutoencoder(TransformerMixin, BaseEstimator):
    """Learns a `code_size`-dimensional BC from SPIRIT vectors (labels, if given, are ignored).

    code_size: bottleneck width (the BC's dimension). hidden: widths of the hidden
    layers between input and code (depth = len(hidden) + 1 linear layers each
    way). epochs, batch_size, lr, weight_decay: Adam training. seed: initial
    weights and batch order. replay_size, partial_epochs: `partial_fit`'s
    replay buffer (rows) and epochs per call (design §7.5; `fit` ignores them).
    device: where to train ("cpu": torchbc's kernels, bit-reproducible; "cuda", ...: torch ops).
    log_dir: a TensorBoard folder for the per-epoch loss (None: no logging).
    progress: show a progress bar over epochs.

    Fitted: `vocab_` (int64 global features), `network_` (a `torchbc.learners.mlp.Network`),
    `loss_curve_` (each epoch's mean loss); `encoder_` / `decoder_` give torch copies of the two
    halves (nn.Sequential on the CPU, for inspection and as a test oracle).
    """

    slow_fit = True  # epochs of training: train.py fits it on an idle worker while it fits the others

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

    @property
    def encoder_(self) -> torch.nn.Sequential:
        """A torch copy of the fitted encoder (CPU nn.Sequential; codes never come from it on the CPU)."""
        if "network_" not in self.__dict__:
            raise AttributeError("encoder_: the autoencoder is not fitted")
        return self.network_.torch_modules()[0]

    @property
    def decoder_(self) -> torch.nn.Sequential:
        """A torch copy of the fitted decoder (as `encoder_`)."""
        if "network_" not in self.__dict__:
            raise AttributeError("decoder_: the autoencoder is not fitted")
        return self.network_.torch_modules()[1]

    def state_tensors(self) -> tuple[dict, dict]:
        """The fitted state: the vocabulary and the encoder's and decoder's weights (nn.Linear's layout,
        nn.Sequential's names); the loss curve and the network format.

        Under partial_fit also the stream: `stream.buffer.data/indices/indptr` (the
        replay buffer, CSR), `stream.adam.<i>.step/exp_avg/exp_avg_sq` (Adam's state
        per nn.Linear parameter, in its layout) and `fitted["stream"]` (rows seen, the
        generator's state).
        """
        check_is_fitted(self)
        tensors = {"vocab": torch.from_numpy(self.vocab_)}
        for part, sd in zip(("encoder.", "decoder."), self.network_.torch_state()):
            for k, v in sd.items():
                tensors[part + k] = v.contiguous()
        fitted: dict = {"network": NETWORK_FORMAT, "loss_curve": list(self.loss_curve_)}
        stream = getattr(self, "stream_", None)
        if stream is not None:
            more, fitted["stream"] = stream_tensors(stream, self.network_)
            tensors.update(more)
        return tensors, fitted

    def load_state(self, tensors: dict, fitted: dict) -> None:
        """The inverse of `state_tensors`; ValueError if anything does not fit.

        Files of network format 1 (from before torchbc's own arithmetic: no `network` entry)
        hold the same layout and load as they are: only their later values (codes, training)
        come from the kernels. A file without a stream (written by `fit`, or before
        partial_fit existed) loads too; `partial_fit` on it starts a new stream (with a warning).
        """
        version = fitted.get("network", 1)
        if version not in (1, NETWORK_FORMAT):
            raise ValueError(f"network format {version!r} is not one this torchbc reads (1 or {NETWORK_FORMAT})")
        vocab = tensors["vocab"].numpy().astype(np.int64)
        if vocab.ndim != 1 or vocab.size == 0 or vocab.min() < 0 or vocab.max() >= self.n_features_in_:
            raise ValueError("vocabulary out of range")
        parts = [{k[8:]: v for k, v in tensors.items() if k.startswith(p)} for p in ("encoder.", "decoder.")]
        if any(v.dtype != torch.float32 for part in parts for v in part.values()):
            raise ValueError("the network's weights are not float32")
        net = Network.from_torch_state(*parts)
        want = (vocab.size, self._hidden(), int(self.code_size))
        if (net.n_inputs, net.hidden, net.code_size) != want:
            raise ValueError(f"network sizes {net.sizes.tolist()} do not fit (vocabulary, hidden, code_size) {want}")
        if not np.isfinite(net.theta).all():
            raise ValueError("the network's weights are not finite")
        self.vocab_, self.network_ = vocab, net
        self.loss_curve_ = [float(v) for v in fitted.get("loss_curve", [])]
        if "stream" in fitted:
            self.stream_ = load_stream(
                tensors, dict(fitted["stream"]), self.network_, self.vocab_, self.n_features_in_, int(self.replay_size)
            )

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
        self, rows: Rows, epochs: int, net: Network, adam: AdamState, order_rng: np.random.Generator, curve: list
    ) -> None:
        """`epochs` epochs of Adam on `rows` in batches, shuffled by `order_rng`; appends each epoch's loss."""
        writer = None
        if self.log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(self.log_dir)
        bar = tqdm(total=int(epochs), desc="autoencoder", unit="epoch", disable=not self.progress, leave=False)

        def on_epoch(loss: float) -> None:
            curve.append(loss)
            bar.update()
            bar.set_postfix(loss=f"{loss:.3g}")
            if writer is not None:
                writer.add_scalar("autoencoder/loss", loss, len(curve))

        try:
            train_epochs(net, adam, rows, int(epochs), int(self.batch_size), float(self.lr),
                         float(self.weight_decay), order_rng, on_epoch, torch.device(self.device))  # fmt: skip
        finally:
            bar.close()
            if writer is not None:
                writer.close()

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y: Any = None) -> "SpiritAutoencoder":
        """Train on the rows of `X` (dense or CSR); fitted: `vocab_`, `network_`, `loss_curve_`."""
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64)
        hidden = self._hidden()
        torch.device(self.device)  # a bad device fails before training
        X = sp.csr_matrix(X, dtype=np.float64)
        used = used_features(X)
        vocab = used if used.size else np.zeros(1, dtype=np.int64)
        net = Network.new(vocab.size, hidden, int(self.code_size), int(self.seed))
        adam = AdamState.zeros(net.n_params)
        curve: list[float] = []
        self.__dict__.pop("stream_", None)  # fit starts over: a stream before it is gone
        self._train(_input_rows(X, vocab, self.n_features_in_), int(self.epochs), net, adam,
                    np.random.default_rng(int(self.seed)), curve)  # fmt: skip
        self.vocab_, self.network_, self.loss_curve_ = vocab, net, curve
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
        identical sequences of calls give identical networks (on the CPU, on any
        x86-64 CPU). A learner fitted by `fit` (or loaded from a file written by one,
        or from before partial_fit existed) has no buffer: partial_fit warns and starts
        a new stream, as on an unfitted learner. A chunk with another feature count
        than the first is a UsageError naming both; so is a stream's `hidden` or
        `code_size` changed with set_params.
        """
        stream = getattr(self, "stream_", None)
        if stream is None and hasattr(self, "network_"):
            warn_no_stream(self)
        if stream is not None:
            check_stream_features(self, X)
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64, reset=stream is None)
        hidden = self._hidden()
        torch.device(self.device)  # a bad device fails before anything changes
        X = sp.csr_matrix(X, dtype=np.float64)
        used = used_features(X)
        if stream is None:
            vocab = used if used.size else np.zeros(1, dtype=np.int64)
            net = Network.new(vocab.size, hidden, int(self.code_size), int(self.seed))
            adam = AdamState.zeros(net.n_params)
            order_rng = np.random.default_rng(int(self.seed))
            buffer, seen, curve = sp.csr_matrix((0, X.shape[1]), dtype=np.float64), 0, []
        else:
            if stream.buffer.shape[0] > int(self.replay_size):
                raise UsageError(
                    f"replay_size={self.replay_size} is smaller than the {stream.buffer.shape[0]} rows already "
                    f"in the replay buffer; it cannot shrink during a stream"
                )
            old = self.network_
            if (old.hidden, old.code_size) != (hidden, int(self.code_size)):
                raise UsageError(
                    f"hidden={list(hidden)}, code_size={self.code_size} differ from the stream's network "
                    f"(hidden={list(old.hidden)}, code_size={old.code_size}); they cannot change during a stream"
                )
            new = np.setdiff1d(used, self.vocab_, assume_unique=True)
            vocab = np.concatenate([self.vocab_, new])
            net = old.grown(new.size)
            adam = AdamState(old.pad(stream.adam.m, new.size), old.pad(stream.adam.v, new.size), stream.adam.step)
            order_rng = rng_from_state(stream.rng_state)
            buffer, seen, curve = stream.buffer, stream.seen, list(self.loss_curve_)
        buffer = reservoir(buffer, seen, X, int(self.replay_size), order_rng)
        seen += X.shape[0]
        rows = _input_rows(buffer, vocab, self.n_features_in_)
        self._train(rows, int(self.partial_epochs), net, adam, order_rng, curve)
        self.vocab_, self.network_, self.loss_curve_ = vocab, net, curve
        self.stream_ = ReplayStream(buffer=buffer, seen=seen, rng_state=rng_state(order_rng), adam=adam)
        return self

    def transform(self, X) -> np.ndarray:
        """float64 [n, code_size]: the bottleneck code of each row (float32 values, torchbc's kernels)."""
        check_is_fitted(self)
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64, reset=False)
        return self.network_.encode(_input_rows(X, self.vocab_, self.n_features_in_)).astype(np.float64)

    def reconstruction_error(self, X) -> float:
        """Mean squared reconstruction error over the vocabulary features of `X` (a float64 sum, rows in
        order, features ascending, / (rows · features))."""
        check_is_fitted(self)
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64, reset=False)
        rows = _input_rows(X, self.vocab_, self.n_features_in_)
        return self.network_.sq_error(rows) / (rows.n * self.vocab_.size)

    def to_bc(self) -> "EncoderBC":
        check_is_fitted(self)
        return EncoderBC(self.network_, self.vocab_, self.n_features_in_)


class EncoderBC(BC):
    """The autoencoder's code of each behaviour's SPIRIT vector; Euclidean distance.

    Features are computed from SPIRIT's per-run local layout: its non-zero entries
    are mapped to the encoder's vocabulary (features outside it are dropped, as they
    were constant in training) and fed through the network. On the CPU that is the
    learner's own kernels (the same arithmetic as `transform`); on a CUDA device,
    torch ops with one sparse matrix product (statistically equivalent).
    """

    name = "autoencoder"
    euclidean = True

    def __init__(self, network: Network, vocab: np.ndarray, n_features: int) -> None:
        self.network = network.copy()
        self.vocab = torch.as_tensor(np.asarray(vocab), dtype=torch.int64)
        self.n_global = int(n_features)
        self.spirit = SpiritBC()
        # global SPIRIT feature -> position in the vocabulary (-1: not in it), built once
        self.lut = _lut(self.vocab.numpy(), self.n_global)
        self._device = torch.device("cpu")
        self._params: "list[torch.Tensor] | None" = None
        self._lut_dev: "torch.Tensor | None" = None

    @property
    def code_size(self) -> int:
        return self.network.code_size

    def _to(self, device: torch.device) -> None:
        if device != self._device:
            self._device = device
            if device.type != "cpu":
                self._params = torch_params(self.network, device)
                self._lut_dev = torch.from_numpy(self.lut).to(device)

    def context(self, world: World, tasks: torch.Tensor) -> SpiritContext:
        if n_spirit_features(world.n_states) != self.n_global:
            raise ValueError(
                f"this autoencoder BC was trained on {self.n_global} SPIRIT features; the target domain has "
                f"{n_spirit_features(world.n_states)} (a forest and a non-forest domain cannot share a learned BC)"
            )
        self._to(world.device)
        return self.spirit.context(world, tasks)

    def encode_local(self, x: np.ndarray, states: np.ndarray, n_states: int, per_run: int) -> np.ndarray:
        """float32 [N, code_size]: the codes of SPIRIT rows in a run-local layout (float32 [N, S_max·3];
        row r belongs to run r // per_run, whose local states are states[run], padded with ≥ n_states)."""
        ptr, pos, val = mlp_kernels.local_rows(
            np.ascontiguousarray(x, dtype=np.float32),
            int(per_run),
            np.ascontiguousarray(states, dtype=np.int64),
            int(n_states),
            self.lut,
        )
        return self.network.encode(Rows(ptr, pos, val))

    def features(self, episodes: Episodes, ctx: SpiritContext, n_runs: int) -> torch.Tensor:
        dev = self.spirit.features(episodes, ctx, n_runs)  # [R, P, L]
        r, p, width = dev.shape
        if dev.device.type == "cpu":
            code = self.encode_local(dev.reshape(r * p, width).numpy(), ctx.states.numpy(), ctx.n_states, p)
            return torch.from_numpy(code).reshape(r, p, -1)
        self._to(dev.device)
        rr, pp, ll = dev.nonzero(as_tuple=True)
        state = ctx.states[rr, ll // N_ACTIONS]
        pos = self._lut_dev[(state.clamp_max(ctx.n_states - 1) * N_ACTIONS + ll % N_ACTIONS)]
        keep = (pos >= 0) & (state < ctx.n_states)
        x = torch.sparse_coo_tensor(
            torch.stack([(rr * p + pp)[keep], pos[keep]]),
            dev[rr, pp, ll][keep],
            (r * p, self.vocab.numel()),
            check_invariants=False,
        )
        return torch_encode(self.network, self._params, x).reshape(r, p, -1).to(torch.float32)

    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return pairwise_euclidean(a, b)
