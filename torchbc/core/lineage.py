"""Lineages: the ancestry of a run's successful individual, kept with bounded memory (docs/beyond.md).

Novelty search here keeps no elites: every generation is the children of the `n_parents`
best-scoring individuals of the one before (design §5), so an individual's ancestors are
exactly its parent, its parent's parent, ... back to generation 0, and every ancestor was a
selected parent in its generation. A `LineageTracker` follows one run: after each selection
it keeps a node (the behaviour, its generation's evaluation clock, its parent's node) for
each selected parent, and drops at once every node that no selected parent descends from.
With truncation selection most lineages die out within a few generations, so what is kept
is the union of the present parents' ancestor paths: at most `n_parents` nodes per
generation back (the paths coalesce), in practice a few nodes per generation (docs/beyond.md
measures it). When the run succeeds, `ancestors(slot)` is the chain of the parent in `slot`.

Nothing here draws random numbers or reads anything but what the search already decided, so
a run's lineage depends only on its own stream, as every other result does (design §5.4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchbc.errors import UsageError


@dataclass(frozen=True, eq=False)
class Lineage:
    """The ancestors of one successful individual, oldest (generation 0) first; the individual itself is not in it.

    evals: int64 [L], the evaluations the run had spent when each ancestor's generation began
        (its generation × pop_size: the clock a staged BC's `stage` reads);
    states: int32 [L, T] sensor states (-1 after the end); actions: int8 [L, T] (3 after the end).
    A run solved in generation 0 has L = 0.
    """

    evals: np.ndarray
    states: np.ndarray
    actions: np.ndarray

    def __post_init__(self) -> None:
        n = self.evals.shape[0]
        if self.states.ndim != 2 or self.states.shape != self.actions.shape or self.states.shape[0] != n:
            raise UsageError(f"a lineage needs [L] evals and [L, T] states and actions, got {self.states.shape}")

    def __len__(self) -> int:
        return int(self.evals.shape[0])


class LineageTracker:
    """The ancestry of one run's present parents, pruned to the individuals with a living descendant.

    `live[s]` is the node of the parent in selection slot s (the order of `Search.parents`);
    a child c of the next generation descends from slot c // children_per_parent.
    Attributes: `peak`, the most nodes kept after any generation's pruning (the memory bound
    measured in docs/beyond.md); `n_nodes`, how many are kept now.
    """

    def __init__(self) -> None:
        self._parent: dict[int, int] = {}
        self._kids: dict[int, int] = {}
        self._data: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
        self.live: list[int] = []
        self._next = 0
        self.peak = 0

    @property
    def n_nodes(self) -> int:
        return len(self._data)

    def advance(self, evals: int, slots: "np.ndarray | None", states: np.ndarray, actions: np.ndarray) -> None:
        """Record a generation's selected parents and drop the nodes no one descends from any more.

        evals: the evaluations spent when this generation began; slots: int [n], the parent slot
        (in the previous `live`) each selected parent descends from, None in generation 0;
        states, actions: [n, T], the selected parents' behaviours (copied).
        """
        n = states.shape[0]
        if slots is not None and len(slots) != n:
            raise UsageError(f"{len(slots)} parent slots for {n} selected parents")
        new = []
        for k in range(n):
            par = self.live[int(slots[k])] if slots is not None and self.live else -1
            node = self._next
            self._next += 1
            self._parent[node], self._kids[node] = par, 0
            self._data[node] = (int(evals), np.array(states[k], dtype=np.int32), np.array(actions[k], dtype=np.int8))
            if par >= 0:
                self._kids[par] += 1
            new.append(node)
        old, self.live = self.live, new
        for node in old:
            self._release(node)
        self.peak = max(self.peak, len(self._data))

    def _release(self, node: int) -> None:
        """Drop `node` if nothing descends from it, then its ancestors that this leaves childless."""
        while node >= 0 and self._kids[node] == 0:
            par = self._parent.pop(node)
            del self._kids[node], self._data[node]
            if par >= 0:
                self._kids[par] -= 1
            node = par

    def ancestors(self, slot: int) -> Lineage:
        """The lineage of a child of the parent in `slot`: that parent and its ancestors, oldest first.

        Before the first `advance` (a success in generation 0) the lineage is empty.
        """
        chain = []
        node = self.live[slot] if self.live else -1
        while node >= 0:
            chain.append(self._data[node])
            node = self._parent[node]
        chain.reverse()
        if not chain:
            return Lineage(np.zeros(0, np.int64), np.zeros((0, 0), np.int32), np.zeros((0, 0), np.int8))
        return Lineage(
            evals=np.array([c[0] for c in chain], dtype=np.int64),
            states=np.stack([c[1] for c in chain]),
            actions=np.stack([c[2] for c in chain]),
        )
