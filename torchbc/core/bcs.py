"""Behaviour characterizations (design §6) as batched tensor operations.

Many independent searches ("runs") are batched, each with its own task. A BC
turns the episodes of all runs into features grouped per run, `[R, P, D]`, and
compares features only within a run: `distance(a [R, n, D], b [R, m, D]) ->
[R, n, m]`. Whatever a BC needs to know about the runs' tasks beforehand (the
sensor states a maze can produce, a weight vector laid out for them) is built
once per search by `context` and passed back to `features`.

Registered BCs (`BCS`, looked up by `get_bc`):

- `xy`: the final cell (x, y); Euclidean distance.
- `action_history`: the action sequence, padding symbol 3 after an early end;
  Hamming distance.
- `spirit` (SPIRIT_o): for every (sensor state j, action k), the fraction of the
  visits to j in which k was taken, 1/3 for states never visited; Euclidean.
  Stored per run over the states its task can produce, as deviations from 1/3,
  so a forest run has a few thousand features instead of 196,608.
- `weighted`: `w ⊙ f(x)` of a Euclidean base BC (design §6), compared by the base's
  Euclidean distance.
"""

from __future__ import annotations

import weakref
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from torchbc import kernels
from torchbc.core.distance import PRECISIONS, pairwise_euclidean, pairwise_hamming
from torchbc.core.sim import Episodes, World
from torchbc.errors import UsageError, check_choice
from torchbc.registry import Registry
from torchbc.sensors import N_ACTIONS, PAD_ACTION


def _n_per_run(episodes: Episodes, n_runs: int) -> int:
    b = episodes.states.shape[0]
    if isinstance(n_runs, bool) or not isinstance(n_runs, int) or n_runs < 1 or b % n_runs != 0:
        raise UsageError(f"n_runs={n_runs!r} must be a positive integer dividing the {b} episodes")
    return b // n_runs


class BC(ABC):
    """A behaviour characterization: features of episodes and a distance between them.

    Subclasses set `name` (the registry key) and `euclidean` (whether `distance`
    is the Euclidean distance of the features, so that weighting them is meaningful).
    """

    name: ClassVar[str]
    euclidean: ClassVar[bool] = False

    def context(self, world: World, tasks: torch.Tensor) -> Any:
        """Fixed per-run data, computed once per search.

        tasks: int64 [R], the World task index of each run's episodes. A context
        that holds per-run data must have `select(idx) -> context` keeping runs
        `idx` (int64 [R']) only: the search calls it when runs end.
        """
        return None

    @abstractmethod
    def features(self, episodes: Episodes, ctx: Any, n_runs: int) -> torch.Tensor:
        """float32 [R, P, D]: the behaviour of each episode, grouped per run.

        Episodes are ordered run-major: episode i belongs to run i // P, P = B // R.
        """

    @abstractmethod
    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """[R, n, D], [R, m, D] -> float32 [R, n, m]: pairwise distances within each run."""

    def n_features(self, ctx: Any) -> int | None:
        """Length of this BC's global feature vector (what a weight vector must match); None if unknown."""
        return None

    def weight_view(self, w: torch.Tensor, ctx: Any) -> torch.Tensor:
        """[R, D] or [1, D] (the same for every run): a global weight vector `w` [D] in this BC's feature layout.

        The default is for BCs whose features are laid out like the global vector.
        """
        return w.reshape(1, -1).to(torch.float32)


class XyBC(BC):
    """The final cell (x, y) as float32 [R, P, 2]; Euclidean distance."""

    name = "xy"
    euclidean = True

    def features(self, episodes: Episodes, ctx: Any, n_runs: int) -> torch.Tensor:
        p = _n_per_run(episodes, n_runs)
        return episodes.final_xy.to(torch.float32).reshape(n_runs, p, 2)

    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return pairwise_euclidean(a, b)

    def n_features(self, ctx: Any) -> int:
        return 2


class ActionHistoryBC(BC):
    """The action at each step, 3 (padding) after an early end: float32 [R, P, max_steps]; Hamming distance."""

    name = "action_history"

    def features(self, episodes: Episodes, ctx: Any, n_runs: int) -> torch.Tensor:
        p = _n_per_run(episodes, n_runs)
        return episodes.actions.to(torch.float32).reshape(n_runs, p, -1)

    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return pairwise_hamming(a, b, PAD_ACTION + 1)


# ---------------------------------------------------------------------- SPIRIT


def _spirit_counts(index: torch.Tensor, actions: torch.Tensor, n_slots: int) -> torch.Tensor:
    """float32 [B, n_slots, 3]: visits per (episode, slot, action).

    index: int64 [B, S], the slot of each step's state, -1 to skip the step;
    actions: int [B, S]. One scatter_add over all steps of all episodes.
    """
    b = index.shape[0]
    valid = (index >= 0) & (actions.to(torch.int64) < N_ACTIONS)
    rows = torch.arange(b, device=index.device)[:, None]
    flat = (rows * n_slots + index.clamp_min(0)) * N_ACTIONS + actions.to(torch.int64).clamp(0, N_ACTIONS - 1)
    dump = b * n_slots * N_ACTIONS  # invalid steps land in one extra bin, dropped below
    flat = torch.where(valid, flat, dump).reshape(-1)
    counts = torch.zeros(dump + 1, dtype=torch.float32, device=index.device)
    counts.scatter_add_(0, flat, torch.ones_like(flat, dtype=torch.float32))
    return counts[:dump].reshape(b, n_slots, N_ACTIONS)


def _deviation(counts: torch.Tensor) -> torch.Tensor:
    """p − 1/3 from visit counts [..., 3] (overwritten in place); 0 for states never visited."""
    visits = counts[..., 0] + counts[..., 1] + counts[..., 2]  # N_ACTIONS == 3 (design §2)
    uniform = (visits > 0).to(counts.dtype).mul_(1.0 / N_ACTIONS)
    inv = visits.clamp_min_(1.0).reciprocal_()
    return counts.mul_(inv[..., None]).sub_(uniform[..., None])


def _check_trace(states: torch.Tensor, actions: torch.Tensor, n_states: int) -> None:
    if states.ndim != 2 or states.shape != actions.shape:
        raise UsageError(
            f"states and actions must both be [B, S], got {tuple(states.shape)} and {tuple(actions.shape)}"
        )
    if n_states < 1:
        raise UsageError(f"n_states={n_states} is out of range; allowed: 1 to inf")


def spirit_vectors(states: torch.Tensor, actions: torch.Tensor, n_states: int) -> torch.Tensor:
    """The full SPIRIT_o vectors: float32 [B, n_states * 3].

    states: int [B, S] (-1 after the end), actions: int [B, S] (3 after the end).
    Entry j·3 + k is the fraction of the visits to state j in which action k was
    taken, or 1/3 if j was never visited. Dense: B · n_states · 3 floats (786 KB
    per episode in forests); use `spirit_sparse` or the `spirit` BC for many.
    """
    _check_trace(states, actions, n_states)
    index = torch.where(states >= 0, states.to(torch.int64), -1)
    counts = _spirit_counts(index, actions, n_states)
    return (_deviation(counts) + 1.0 / N_ACTIONS).reshape(states.shape[0], n_states * N_ACTIONS)


def spirit_sparse(states: torch.Tensor, actions: torch.Tensor, n_states: int) -> torch.Tensor:
    """The SPIRIT_o vectors minus 1/3, as a sparse COO tensor [B, n_states * 3] (coalesced).

    Holds the 3 entries of every visited (episode, state), as p − 1/3 (which may
    be 0); all other entries are 0, so `spirit_vectors == spirit_sparse.to_dense() + 1/3`.
    Memory is proportional to the distinct states visited, not to n_states.
    """
    _check_trace(states, actions, n_states)
    b = states.shape[0]
    key = torch.where(states >= 0, torch.arange(b, device=states.device)[:, None] * n_states + states, -1)
    uniq, inverse = torch.unique(key.reshape(-1), return_inverse=True)
    offset = int(uniq[0] < 0) if uniq.numel() else 0  # the -1 key, if present, sorts first
    slot = (inverse - offset).reshape(1, -1)
    counts = _spirit_counts(slot, actions.reshape(1, -1), uniq.numel() - offset)[0]
    dev = _deviation(counts)  # [U, 3]
    uniq = uniq[offset:]
    rows = (uniq // n_states).repeat_interleave(N_ACTIONS)
    cols = ((uniq % n_states)[:, None] * N_ACTIONS + torch.arange(N_ACTIONS, device=states.device)).reshape(-1)
    return torch.sparse_coo_tensor(
        torch.stack([rows, cols]),
        dev.reshape(-1),
        (b, n_states * N_ACTIONS),
        is_coalesced=True,
        check_invariants=False,
    )


@dataclass(frozen=True, eq=False)
class SpiritContext:
    """The sensor states each run's task can produce, for the local SPIRIT layout.

    Attributes:
        tasks: int64 [R], each run's task.
        states: int64 [R, S_max], each run's states in increasing order, padded
            with `n_states` (larger than any state).
        n_local: int64 [R], how many states each run has (S_r).
        n_states: the World's state count, 2**n_sensors.
    """

    tasks: torch.Tensor
    states: torch.Tensor
    n_local: torch.Tensor
    n_states: int

    @property
    def n_runs(self) -> int:
        return self.states.shape[0]

    @property
    def max_local(self) -> int:
        return self.states.shape[1]

    def select(self, idx: torch.Tensor) -> "SpiritContext":
        """The context of runs `idx` only; the local width stays, so archived features stay comparable."""
        return SpiritContext(
            tasks=self.tasks[idx], states=self.states[idx], n_local=self.n_local[idx], n_states=self.n_states
        )


_luts: "weakref.WeakKeyDictionary[SpiritContext, torch.Tensor]" = weakref.WeakKeyDictionary()


def _local_lut(ctx: SpiritContext) -> torch.Tensor:
    """int32 [R, n_states]: the local index of each state in each run's layout, -1 where absent (cached per ctx)."""
    lut = _luts.get(ctx)
    if lut is None:
        lut = torch.full((ctx.n_runs, ctx.n_states), -1, dtype=torch.int32)
        present = ctx.states < ctx.n_states
        rows = torch.arange(ctx.n_runs)[:, None].expand_as(ctx.states)
        cols = torch.arange(ctx.max_local, dtype=torch.int32)[None, :].expand_as(ctx.states)
        lut[rows[present], ctx.states[present]] = cols[present]
        _luts[ctx] = lut
    return lut


class SpiritBC(BC):
    """SPIRIT_o (design §6) in a per-run local layout: float32 [R, P, S_max · 3].

    Feature i·3 + k of run r is p − 1/3 for the run's i-th state (in increasing
    order of state index) and action k, 0 if the state was never visited and on
    padding. Dropping states a task cannot produce, and subtracting the constant
    1/3, leave Euclidean distances equal to those of the full `spirit_vectors`.
    """

    name = "spirit"
    euclidean = True

    def __init__(self, precision: str = "float64") -> None:
        """precision: of the distance's norms and dot products, "float64" or "float32" (see pairwise_euclidean)."""
        self.precision = check_choice("precision", precision, tuple(PRECISIONS))

    def context(self, world: World, tasks: torch.Tensor) -> SpiritContext:
        tasks = torch.as_tensor(tasks, dtype=torch.int64).reshape(-1)
        if tasks.numel() == 0 or int(tasks.min()) < 0 or int(tasks.max()) >= world.n_tasks:
            raise UsageError(f"tasks must be a non-empty list of indices in 0 to {world.n_tasks - 1}")
        per_task = {t: torch.from_numpy(world.state_sets[t]).to(torch.int64) for t in sorted(set(tasks.tolist()))}
        rows = [per_task[t] for t in tasks.tolist()]
        s_max = max(1, max(r.numel() for r in rows))
        states = torch.full((len(rows), s_max), world.n_states, dtype=torch.int64, device=world.device)
        for i, r in enumerate(rows):
            states[i, : r.numel()] = r
        n_local = torch.tensor([r.numel() for r in rows], dtype=torch.int64, device=world.device)
        return SpiritContext(tasks=tasks.to(world.device), states=states, n_local=n_local, n_states=world.n_states)

    def features(self, episodes: Episodes, ctx: SpiritContext, n_runs: int) -> torch.Tensor:
        p = _n_per_run(episodes, n_runs)
        if n_runs != ctx.n_runs:
            raise UsageError(f"n_runs={n_runs} but the spirit context was built for {ctx.n_runs} runs")
        if kernels.enabled() and episodes.states.device.type == "cpu":
            return self._features_kernel(episodes, ctx, n_runs, p)
        s = episodes.states.to(torch.int64).reshape(n_runs, -1)  # [R, P * S]
        local = torch.searchsorted(ctx.states, s).clamp_max_(ctx.max_local - 1)
        known = ctx.states.gather(1, local) == s
        visited = s >= 0
        if bool((visited & ~known).any()):
            raise UsageError(
                "an episode visited a sensor state its run's task cannot produce; "
                "were the episodes run in the tasks given to context()?"
            )
        index = torch.where(visited, local, -1).reshape(episodes.states.shape)
        counts = _spirit_counts(index, episodes.actions, ctx.max_local)
        return _deviation(counts).reshape(n_runs, p, ctx.max_local * N_ACTIONS)

    def _features_kernel(self, episodes: Episodes, ctx: SpiritContext, n_runs: int, p: int) -> torch.Tensor:
        """`features` in one compiled pass (torchbc.kernels.spirit): the same floats."""
        out = torch.zeros(episodes.states.shape[0], ctx.max_local * N_ACTIONS, dtype=torch.float32)
        touched = np.empty(episodes.states.shape[1], np.int64)
        states = episodes.states.to(torch.int32).contiguous().numpy()
        actions = episodes.actions.contiguous().numpy()
        bad = kernels.spirit(states, actions, p, _local_lut(ctx).numpy(), out.numpy(), touched)
        if bad >= 0:
            raise UsageError(
                "an episode visited a sensor state its run's task cannot produce; "
                "were the episodes run in the tasks given to context()?"
            )
        return out.reshape(n_runs, p, ctx.max_local * N_ACTIONS)

    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return pairwise_euclidean(a, b, self.precision)

    def n_features(self, ctx: SpiritContext) -> int:
        return ctx.n_states * N_ACTIONS

    def weight_view(self, w: torch.Tensor, ctx: SpiritContext) -> torch.Tensor:
        """[R, S_max · 3]: w[state · 3 + k] at each local feature, 0 on padding."""
        w = w.reshape(-1).to(device=ctx.states.device, dtype=torch.float32)
        pad = ctx.states >= ctx.n_states
        idx = ctx.states.clamp_max(ctx.n_states - 1)[:, :, None] * N_ACTIONS + torch.arange(N_ACTIONS, device=w.device)
        out = w[idx]  # [R, S_max, 3]
        out[pad] = 0.0
        return out.reshape(ctx.n_runs, -1)


# -------------------------------------------------------------------- weighted


@dataclass(frozen=True, eq=False)
class WeightedContext:
    """The base BC's context and the weights in its feature layout (weights: float32 [R, D])."""

    base: Any
    weights: torch.Tensor

    @property
    def n_runs(self) -> int:
        return self.weights.shape[0]

    def select(self, idx: torch.Tensor) -> "WeightedContext":
        """The context of runs `idx` only."""
        return WeightedContext(base=select_context(self.base, idx), weights=self.weights[idx])


class WeightedBC(BC):
    """`w ⊙ f(x)` of a Euclidean base BC, compared by Euclidean distance (design §6).

    base: a BC or its registered name (default `spirit`); it must be Euclidean.
    w: float [n] over the base's global features (for spirit n = n_states · 3,
    indexed state · 3 + action); None means all ones (the base BC itself).
    """

    name = "weighted"
    euclidean = True

    def __init__(self, base: "BC | str" = "spirit", w: "torch.Tensor | None" = None) -> None:
        self.base = get_bc(base) if isinstance(base, str) else base
        if not self.base.euclidean:
            known = ", ".join(n for n, c in BCS.items() if c.euclidean and n != "weighted")
            raise UsageError(f"the weighted BC needs a Euclidean base BC ({known}), got {self.base.name!r}")
        if w is not None:
            w = torch.as_tensor(w, dtype=torch.float32)
            if w.ndim != 1:
                raise UsageError(f"the weight vector must be 1-D, got shape {tuple(w.shape)}")
        self.w = w

    def context(self, world: World, tasks: torch.Tensor) -> WeightedContext:
        tasks = torch.as_tensor(tasks, dtype=torch.int64).reshape(-1)
        base_ctx = self.base.context(world, tasks)
        n = self.base.n_features(base_ctx)
        w = self.w
        if w is None:
            if n is None:
                raise UsageError(f"the weighted BC over {self.base.name!r} needs an explicit weight vector")
            w = torch.ones(n)
        elif n is not None and w.numel() != n:
            raise UsageError(f"the weight vector has {w.numel()} entries; the {self.base.name!r} BC has {n} features")
        w = w.to(world.device)
        weights = self.base.weight_view(w, base_ctx).to(torch.float32).expand(tasks.numel(), -1)
        return WeightedContext(base=base_ctx, weights=weights.contiguous())

    def features(self, episodes: Episodes, ctx: WeightedContext, n_runs: int) -> torch.Tensor:
        f = self.base.features(episodes, ctx.base, n_runs)
        return f * ctx.weights[:, None, :]

    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return self.base.distance(a, b)

    def n_features(self, ctx: WeightedContext) -> int | None:
        return self.base.n_features(ctx.base)

    def weight_view(self, w: torch.Tensor, ctx: WeightedContext) -> torch.Tensor:
        return self.base.weight_view(w, ctx.base)


def select_context(ctx: Any, idx: torch.Tensor) -> Any:
    """A BC context restricted to runs `idx` (None stays None)."""
    if ctx is None:
        return None
    if not hasattr(ctx, "select"):
        raise TypeError(f"BC context {type(ctx).__name__} holds per-run data but has no select(idx) method")
    return ctx.select(idx)


# -------------------------------------------------------------------- registry

BCS: Registry[type] = Registry("BC")
"""BC classes by name (`register_bc`); `get_bc` builds one."""


def register_bc(cls: type, *, replace: bool = False) -> type:
    """Add a BC class under `cls.name` (usable as a class decorator); a taken name is an error unless `replace`."""
    BCS.register(cls.name, cls, replace=replace)
    return cls


for _cls in (XyBC, ActionHistoryBC, SpiritBC, WeightedBC):
    register_bc(_cls)


def get_bc(name: str, **kwargs: Any) -> BC:
    """A new BC of the registered `name`, built with `kwargs`; UsageError for unknown names."""
    return BCS.get(name)(**kwargs)
