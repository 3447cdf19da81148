"""The lineages of a training's successful runs, as arrays (what dataset.npz stores from format version 2).

For each solved source run searched with lineages (`torchbc.core.lineage`), the ancestors
of its successful individual, oldest (generation 0) first; the successful individual itself
is the run's row of S in the `BehaviourSet`. `chains` puts the two together: each run's
stepping stones from generation 0 to its success, the training data of the stepping-stone
learner (`torchbc.learners.stepping`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from torchbc.core.search import RunResult
from torchbc.errors import UsageError
from torchbc.sensors import PAD_ACTION, PAD_STATE

ARRAYS = {"lineage_task_seed": "i", "lineage_evals": "i", "lineage_states": "i", "lineage_actions": "i"}
"""The arrays of a dataset.npz with lineages, and their dtype kinds."""


@dataclass(frozen=True, eq=False)
class LineageSet:
    """Ancestor rows of every solved run, grouped by run (in run order), oldest first within a run.

    Attributes:
        runs: int64 [M], the task seed of every solved run the lineages cover (also those
            solved in generation 0, which have no ancestor row).
        task_seed: int64 [L], the run each ancestor row belongs to.
        evals: int64 [L], the evaluations the run had spent when the ancestor's generation began.
        states: int32 [L, T], actions: int8 [L, T]: the ancestors' behaviours (padded with -1 / 3).
    """

    runs: np.ndarray
    task_seed: np.ndarray
    evals: np.ndarray
    states: np.ndarray
    actions: np.ndarray

    def __post_init__(self) -> None:
        n = self.task_seed.shape[0]
        if self.states.ndim != 2 or self.actions.shape != self.states.shape or self.states.shape[0] != n:
            raise UsageError(f"lineage states {self.states.shape} and actions {self.actions.shape} must be [L, T]")
        if self.evals.shape != (n,):
            raise UsageError(f"lineage evals must have one entry per ancestor ({n})")
        if n and not np.isin(self.task_seed, self.runs).all():
            raise UsageError("every lineage row must belong to one of the lineages' runs")
        if bool((self.evals < 0).any()):
            raise UsageError("lineage evals must be ≥ 0")

    def __len__(self) -> int:
        return int(self.task_seed.shape[0])

    @classmethod
    def empty(cls) -> "LineageSet":
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), *_blank(0, 0))

    @classmethod
    def from_runs(cls, results: Sequence[RunResult]) -> "LineageSet | None":
        """The lineages of the solved runs, in the given order; None if any solved run was searched without them."""
        solved = [r for r in results if r.solved]
        if any(r.lineage is None for r in solved):
            return None
        steps = max([r.lineage.states.shape[1] for r in solved if len(r.lineage)], default=0)
        n = sum(len(r.lineage) for r in solved)
        states, actions = _blank(n, steps)
        seeds, evals, i = np.zeros(n, np.int64), np.zeros(n, np.int64), 0
        for r in solved:
            k, t = len(r.lineage), r.lineage.states.shape[1]
            states[i : i + k, :t], actions[i : i + k, :t] = r.lineage.states, r.lineage.actions
            seeds[i : i + k], evals[i : i + k] = r.task_seed, r.lineage.evals
            i += k
        return cls(np.array([r.task_seed for r in solved], np.int64), seeds, evals, states, actions)

    @classmethod
    def concat(cls, parts: Sequence["LineageSet | None"]) -> "LineageSet | None":
        """The rows of several sets in order; None if any part is None (some runs have no lineage)."""
        if any(p is None for p in parts):
            return None
        steps = max([p.states.shape[1] for p in parts if len(p)], default=0)
        n = sum(len(p) for p in parts)
        states, actions = _blank(n, steps)
        i = 0
        for p in parts:
            states[i : i + len(p), : p.states.shape[1]], actions[i : i + len(p), : p.actions.shape[1]] = (
                p.states,
                p.actions,
            )
            i += len(p)
        cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0, np.int64)  # noqa: E731
        return cls(
            cat([p.runs for p in parts]),
            cat([p.task_seed for p in parts]),
            cat([p.evals for p in parts]),
            states,
            actions,
        )

    def sorted(self) -> "LineageSet":
        """Runs in increasing task seed (a run's rows stay oldest first)."""
        order = np.argsort(self.task_seed, kind="stable")
        runs = np.sort(self.runs, kind="stable")
        if np.array_equal(order, np.arange(len(order))) and np.array_equal(runs, self.runs):
            return self
        return LineageSet(runs, self.task_seed[order], self.evals[order], self.states[order], self.actions[order])

    def keep(self, seeds: "Sequence[int] | np.ndarray") -> "LineageSet":
        """The lineages of the runs with task seeds in `seeds` only."""
        m = np.isin(self.task_seed, seeds)
        return LineageSet(
            self.runs[np.isin(self.runs, seeds)], self.task_seed[m], self.evals[m], self.states[m], self.actions[m]
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays dataset.npz (and a training's checkpoint) stores."""
        return {
            "lineage_runs": self.runs,
            "lineage_task_seed": self.task_seed,
            "lineage_evals": self.evals,
            "lineage_states": self.states,
            "lineage_actions": self.actions,
        }

    @classmethod
    def from_arrays(cls, z: Mapping[str, np.ndarray]) -> "LineageSet":
        """The inverse of `arrays` (dtypes converted; UsageError on a missing or ill-typed array)."""
        for k, kind in {**ARRAYS, "lineage_runs": "i"}.items():
            if k not in z or z[k].dtype.kind != kind:
                raise UsageError(f"lacks a valid {k!r} array")
        return cls(
            z["lineage_runs"].astype(np.int64),
            z["lineage_task_seed"].astype(np.int64),
            z["lineage_evals"].astype(np.int64),
            z["lineage_states"].astype(np.int32),
            z["lineage_actions"].astype(np.int8),
        )

    def rows_of(self, seed: int) -> np.ndarray:
        """int64: the rows of run `seed`, oldest first."""
        return np.flatnonzero(self.task_seed == seed)


def _blank(n: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    return np.full((n, steps), PAD_STATE, np.int32), np.full((n, steps), PAD_ACTION, np.int8)
