"""Low-dimensional pyribs measures from torchbc BCs.

pyribs' archives compare measures by Euclidean distance (ProximityArchive's
k-NN novelty, CVT/grid cells), in a measure space of fixed, small dimension. A
`MeasureMap` turns a batch of episodes on one task into such measures, float64
[B, dim]. The SPIRIT-based maps compute them from the episodes' SPIRIT vectors in
the task's local layout (`torchbc.core.bcs.SpiritBC`: p − 1/3 for every
(state the task can produce, action)); that vector is what `MazeTask` stores in
the archive's `spirit` extra field, so a learned map can be refitted and the
archive re-embedded from the archive alone (`torchbc.ribs.archive.refit`).

- `ProjectedSpirit`: SPIRIT, or a weighted SPIRIT `w ⊙ SPIRIT` (I2S, XS), through a
  fixed random Gaussian projection to `dim` dimensions. torchbc compares SPIRIT
  and weighted SPIRIT by Euclidean distance (design §6: the weighted BC is
  `w ⊙ f`, Euclidean, not a weighted L1), and a Gaussian projection with
  N(0, 1/dim) entries preserves squared Euclidean distances in expectation
  (Johnson–Lindenstrauss): each squared distance is multiplied by a factor with
  mean 1 and standard deviation √(2/dim) (0.25 at the default dim = 32). It
  needs no training and is the same for every task and run of a seed, so it
  suits the hand-made SPIRIT and fixed learned weights. The weights are
  applied before projecting, so the projection approximates exactly the
  distance the weighted BC uses.
- `AutoencoderCode`: the bottleneck code (8-d by default) of torchbc's SPIRIT
  autoencoder. It is itself a learned low-dimensional BC, so it is used as is
  (no projection), and it is the map that `refit` can retrain on the
  behaviours in the archive.
- `BCMeasures`: any Euclidean torchbc BC with a few features (e.g. `xy`), as is.
- `RandomMeasures`: uniform random measures that ignore the behaviour, the
  control against which a BC's benefit is measured.

`measures_for` picks the map for a BC name, a BC or a fitted learner.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from torchbc.core.bcs import BC, SpiritBC, SpiritContext, WeightedBC, XyBC
from torchbc.core.sim import Episodes, World
from torchbc.errors import UsageError, check_int_range
from torchbc.sensors import N_ACTIONS


def local_feature_index(ctx: SpiritContext) -> tuple[torch.Tensor, torch.Tensor]:
    """The global SPIRIT index (state · 3 + action) of each local feature of a one-task context.

    Returns (index int64 [L], valid bool [L]); padding features are invalid (index 0).
    """
    if ctx.n_runs != 1:
        raise UsageError(f"a measure map works on one task at a time, got a context of {ctx.n_runs} runs")
    states = ctx.states[0].cpu()
    valid = (states < ctx.n_states)[:, None].expand(-1, N_ACTIONS).reshape(-1)
    index = states.clamp_max(ctx.n_states - 1)[:, None] * N_ACTIONS + torch.arange(N_ACTIONS)
    return torch.where(valid, index.reshape(-1), 0), valid


def spirit_to_global(spirit: "np.ndarray | torch.Tensor", ctx: SpiritContext) -> sp.csr_matrix:
    """float64 CSR [N, n_states · 3]: local SPIRIT rows (p − 1/3) in the global layout.

    The same vectors as `torchbc.learners.dataset.BehaviourSet.spirit` would give
    for those behaviours (up to explicit zeros), i.e. what the learners fit on.
    """
    x = np.asarray(spirit, dtype=np.float64)
    index, valid = local_feature_index(ctx)
    if x.ndim != 2 or x.shape[1] != valid.numel():
        raise UsageError(f"SPIRIT rows must be [N, {valid.numel()}] for this task, got shape {x.shape}")
    x = x[:, valid.numpy()]
    cols = index[valid].numpy()
    rows, j = np.nonzero(x)
    return sp.csr_matrix((x[rows, j], (rows, cols[j])), shape=(x.shape[0], ctx.n_states * N_ACTIONS))


def _spirit_tensor(spirit: "np.ndarray | torch.Tensor", ctx: SpiritContext) -> torch.Tensor:
    x = torch.as_tensor(np.asarray(spirit) if not isinstance(spirit, torch.Tensor) else spirit)
    width = ctx.max_local * N_ACTIONS
    if x.ndim != 2 or x.shape[1] != width:
        raise UsageError(f"SPIRIT rows must be [N, {width}] for this task, got shape {tuple(x.shape)}")
    return x.to(torch.float32).cpu()


class MeasureMap(ABC):
    """Episodes of one task → float64 [B, dim] measures for a pyribs archive.

    `measures(episodes, spirit, world, ctx)` is what `MazeTask.evaluate` calls:
    `spirit` is float32 [B, L], the episodes' SPIRIT in the task's local layout
    (`ctx`). Maps that depend on SPIRIT only implement `from_spirit`; a map that
    can be retrained (`learnable`) implements `refit`.
    """

    dim: int
    learnable: bool = False

    def check_world(self, world: World) -> None:
        """Raise a UsageError if this map cannot measure episodes of `world` (e.g. wrong sensor count)."""
        return None  # the default: any world

    def measures(self, episodes: Episodes, spirit: torch.Tensor, world: World, ctx: SpiritContext) -> torch.Tensor:
        return self.from_spirit(spirit, ctx)

    @abstractmethod
    def from_spirit(self, spirit: "np.ndarray | torch.Tensor", ctx: SpiritContext) -> torch.Tensor:
        """float64 [N, dim]: the measures of behaviours given by their local SPIRIT rows [N, L]."""

    def refit(self, spirit: "np.ndarray | torch.Tensor", ctx: SpiritContext) -> None:
        """Retrain on behaviours given by local SPIRIT rows [N, L] (learnable maps only)."""
        raise UsageError(f"{type(self).__name__} is fixed and cannot be refitted; use AutoencoderCode")


def _learner_weights(w: Any) -> torch.Tensor:
    """A 1-D weight vector from a fitted I2S/XS learner, a WeightedBC over spirit, or an array."""
    if isinstance(w, WeightedBC):
        if not isinstance(w.base, SpiritBC) or w.w is None:
            raise UsageError("ProjectedSpirit takes the weights of a WeightedBC over 'spirit' with a weight vector")
        w = w.w
    elif hasattr(w, "weights_"):
        w = w.weights_
    w = torch.as_tensor(np.asarray(w), dtype=torch.float64).reshape(-1)
    if w.numel() == 0 or not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
        raise UsageError("SPIRIT weights must be a non-empty vector of finite, non-negative numbers")
    top = float(w.max())
    return w / top if top > 0 else w


class ProjectedSpirit(MeasureMap):
    """(Weighted) SPIRIT through a fixed Gaussian random projection to `dim` dimensions.

    dim: measure dimensions (1 to 1024; pyribs' KD-trees get slow in high dimension).
    weights: None (plain SPIRIT), or I2S/XS weights: a fitted learner, its
        `to_bc()` (a WeightedBC over spirit) or a vector over the n_states · 3
        global SPIRIT features; scaled to max 1, as `to_bc` does.
    seed: the projection matrix, N(0, 1/dim) entries over the global SPIRIT
        features (drawn from a torch.Generator, so the same on every machine).
    """

    def __init__(self, dim: int = 32, weights: Any = None, seed: int = 0) -> None:
        self.dim = check_int_range("dim", dim, 1, 1024)
        self.seed = check_int_range("seed", seed, 0, 2**63 - 1)
        self.weights = None if weights is None else _learner_weights(weights)
        self._matrix: "torch.Tensor | None" = None

    def __repr__(self) -> str:
        kind = "weighted SPIRIT" if self.weights is not None else "SPIRIT"
        return f"ProjectedSpirit({kind}, dim={self.dim}, seed={self.seed})"

    def check_world(self, world: World) -> None:
        n = world.n_states * N_ACTIONS
        if self.weights is not None and self.weights.numel() != n:
            raise UsageError(
                f"the SPIRIT weights have {self.weights.numel()} entries; this task's SPIRIT has {n} "
                f"(a forest and a non-forest domain cannot share learned weights)"
            )

    def matrix(self, n_features: int) -> torch.Tensor:
        """float32 [n_features, dim]: the projection, drawn once per feature count."""
        if self._matrix is None or self._matrix.shape[0] != n_features:
            gen = torch.Generator().manual_seed(self.seed)
            self._matrix = torch.randn((n_features, self.dim), generator=gen) / math.sqrt(self.dim)
        return self._matrix

    def local_matrix(self, ctx: SpiritContext) -> torch.Tensor:
        """float64 [L, dim]: the projection rows of the task's local features, times the weights (0 on padding)."""
        index, valid = local_feature_index(ctx)
        m = self.matrix(ctx.n_states * N_ACTIONS)[index].to(torch.float64)
        scale = valid.to(torch.float64)
        if self.weights is not None:
            scale = scale * self.weights[index]
        return m * scale[:, None]

    def from_spirit(self, spirit: "np.ndarray | torch.Tensor", ctx: SpiritContext) -> torch.Tensor:
        return _spirit_tensor(spirit, ctx).to(torch.float64) @ self.local_matrix(ctx)


class AutoencoderCode(MeasureMap):
    """The code of torchbc's SPIRIT autoencoder (`torchbc.learners.SpiritAutoencoder`) as measures.

    learner: a fitted SpiritAutoencoder (e.g. `load_learner(".../bcs/autoencoder.safetensors")`),
        its `to_bc()` (an EncoderBC), or None to start unfitted (call `refit`, e.g.
        through `torchbc.ribs.archive.refit`, before measuring anything).
    fit_params: SpiritAutoencoder settings for `refit` (code_size, hidden, epochs,
        batch_size, lr, weight_decay, seed); by default those of `learner`, else
        the learner defaults. `refit` trains a fresh network from these
        settings: it does not fine-tune the previous one.
    """

    learnable = True

    def __init__(self, learner: Any = None, **fit_params: Any) -> None:
        from torchbc.learners import EncoderBC, SpiritAutoencoder, make_learner

        self.bc: Any = None  # the EncoderBC whose code this map gives
        self.vocab = None
        self.n_global: "int | None" = None
        base: dict = {}
        if isinstance(learner, SpiritAutoencoder):
            base = {k: v for k, v in learner.get_params().items() if k not in ("device", "log_dir", "progress")}
            bc = learner.to_bc()
        elif isinstance(learner, EncoderBC) or learner is None:
            bc = learner
        else:
            raise UsageError(
                f"AutoencoderCode takes a fitted SpiritAutoencoder, its EncoderBC or None, got {type(learner).__name__}"
            )
        self.fit_params = {**base, **fit_params}
        make_learner("autoencoder", **self.fit_params)  # a bad setting fails here, not at the first refit
        if bc is not None:
            self._set(bc)
        self.dim = int(self.fit_params.get("code_size", 8)) if bc is None else self._code_size()
        self.n_refits = 0

    def __repr__(self) -> str:
        state = f"vocabulary {self.vocab.numel()}" if self.vocab is not None else "unfitted"
        return f"AutoencoderCode(dim={self.dim}, {state}, refits={self.n_refits})"

    def _set(self, bc: Any) -> None:
        self.bc = bc
        self.vocab = bc.vocab
        self.n_global = int(bc.n_global)

    def _code_size(self) -> int:
        return int(self.bc.code_size)

    def check_world(self, world: World) -> None:
        n = world.n_states * N_ACTIONS
        if self.n_global is not None and self.n_global != n:
            raise UsageError(
                f"this autoencoder was trained on {self.n_global} SPIRIT features; the task has {n} "
                f"(a forest and a non-forest domain cannot share a learned BC)"
            )

    def from_spirit(self, spirit: "np.ndarray | torch.Tensor", ctx: SpiritContext) -> torch.Tensor:
        """The code of each row: its SPIRIT entries in the encoder's vocabulary, through the encoder.

        Features outside the vocabulary were constant in training and are dropped; the
        code is `EncoderBC.encode_local`'s (the learner's kernels: the same arithmetic as
        `transform` and the search's BC).
        """
        if self.bc is None:
            raise UsageError("this AutoencoderCode is not fitted yet: call refit() or pass a fitted autoencoder")
        x = _spirit_tensor(spirit, ctx)
        local_feature_index(ctx)  # one task at a time
        code = self.bc.encode_local(x.numpy(), ctx.states[:1].cpu().numpy(), ctx.n_states, max(1, x.shape[0]))
        return torch.from_numpy(code).to(torch.float64)

    def refit(self, spirit: "np.ndarray | torch.Tensor", ctx: SpiritContext) -> None:
        """Train a fresh autoencoder (the `fit_params` settings) on the behaviours given by SPIRIT rows."""
        from torchbc.learners import make_learner

        x = spirit_to_global(spirit, ctx)
        if x.shape[0] < 2:
            raise UsageError(f"refitting the autoencoder needs at least 2 behaviours, got {x.shape[0]}")
        est = make_learner("autoencoder", **self.fit_params).fit(x)
        self._set(est.to_bc())
        self.dim = self._code_size()
        self.n_refits += 1


class BCMeasures(MeasureMap):
    """The features of a Euclidean torchbc BC with a few of them (e.g. `xy`), used as measures as is.

    dim: the BC's feature count; taken from `bc.n_features` when it knows it.
    """

    def __init__(self, bc: BC, dim: "int | None" = None) -> None:
        if not isinstance(bc, BC) or not bc.euclidean:
            raise UsageError(f"BCMeasures needs a Euclidean torchbc BC (e.g. xy), got {bc!r}")
        if dim is None:
            try:
                dim = bc.n_features(None)
            except (AttributeError, TypeError):
                dim = None
        if dim is None:
            raise UsageError(f"give the dimension of the {bc.name!r} BC's features (dim=...)")
        self.bc = bc
        self.dim = check_int_range("dim", dim, 1, 1024)
        self._ctx: "tuple[World, Any] | None" = None

    def __repr__(self) -> str:
        return f"BCMeasures({self.bc.name}, dim={self.dim})"

    def measures(self, episodes: Episodes, spirit: torch.Tensor, world: World, ctx: SpiritContext) -> torch.Tensor:
        if self._ctx is None or self._ctx[0] is not world:
            self._ctx = (world, self.bc.context(world, torch.zeros(1, dtype=torch.int64)))
        f = self.bc.features(episodes, self._ctx[1], 1)[0]
        if f.shape[1] != self.dim:
            raise UsageError(f"the {self.bc.name!r} BC gave {f.shape[1]} features, not dim={self.dim}")
        return f.to(torch.float64).cpu()

    def from_spirit(self, spirit: "np.ndarray | torch.Tensor", ctx: SpiritContext) -> torch.Tensor:
        raise UsageError(f"the {self.bc.name!r} BC is not a function of SPIRIT; it cannot be recomputed from it")


class RandomMeasures(MeasureMap):
    """Uniform random measures in [0, 1)^dim, drawn afresh for every evaluation: a control, not a BC.

    Novelty of random measures carries no information about behaviour, so a
    search with them is a random walk of the emitters; a BC is useful if it does
    better than this with the same budget. Seeded: the same calls give the same draws.
    """

    def __init__(self, dim: int = 8, seed: int = 0) -> None:
        self.dim = check_int_range("dim", dim, 1, 1024)
        self.gen = torch.Generator().manual_seed(check_int_range("seed", seed, 0, 2**63 - 1))

    def __repr__(self) -> str:
        return f"RandomMeasures(dim={self.dim})"

    def from_spirit(self, spirit: "np.ndarray | torch.Tensor", ctx: SpiritContext) -> torch.Tensor:
        n = _spirit_tensor(spirit, ctx).shape[0]
        return torch.rand((n, self.dim), generator=self.gen, dtype=torch.float64)


NAMES = ("spirit", "xy", "autoencoder", "random")


def measures_for(bc: Any, dim: int = 32, seed: int = 0) -> MeasureMap:
    """The measure map for `bc`: a name (NAMES), a torchbc BC, a fitted learner or a MeasureMap.

    - "spirit" / SpiritBC: `ProjectedSpirit(dim, seed=seed)`;
    - a fitted I2S / XS learner, or a WeightedBC over spirit: `ProjectedSpirit` of the weighted SPIRIT;
    - "autoencoder" (unfitted, learned by `refit`), a fitted SpiritAutoencoder or an EncoderBC: `AutoencoderCode`;
    - "xy" or another Euclidean BC with a known feature count: `BCMeasures`;
    - "random": `RandomMeasures(dim=8, seed=seed)`.
    """
    from torchbc.learners import EncoderBC, SpiritAutoencoder

    if isinstance(bc, MeasureMap):
        return bc
    if isinstance(bc, str):
        if bc == "spirit":
            return ProjectedSpirit(dim, seed=seed)
        if bc == "xy":
            return BCMeasures(XyBC())
        if bc == "autoencoder":
            return AutoencoderCode(seed=seed)
        if bc == "random":
            return RandomMeasures(8, seed=seed)
        raise UsageError(f"unknown measures {bc!r}; known: {', '.join(NAMES)} (or a BC or fitted learner)")
    if isinstance(bc, (SpiritAutoencoder, EncoderBC)):
        return AutoencoderCode(bc)
    if isinstance(bc, WeightedBC) or hasattr(bc, "weights_"):
        return ProjectedSpirit(dim, weights=bc, seed=seed)
    if isinstance(bc, SpiritBC):
        return ProjectedSpirit(dim, seed=seed)
    if isinstance(bc, BC):
        return BCMeasures(bc)
    raise UsageError(
        f"cannot make measures from {type(bc).__name__}; give one of {', '.join(NAMES)}, a BC or a learner"
    )
