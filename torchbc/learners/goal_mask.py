"""`SeenGoalSlices`: SPIRIT with zero weight on the goal slices a source never showed (a control, not a BC
that learns from I against S; docs/replication.md, "Settling the reading").

In a closed maze the goal is always to the north-east of the agent, so with compass goal sensors
the south and west slices never fire there (design §2.3): I2S learned on Complex gives every
SPIRIT feature of those states weight 0, because neither I nor S ever differs from anything
there. On an open target the agent can pass the box and see the goal to the south or west, and
I2S then ignores those states. Whether I2S's gain on `complex_open` comes from that zero weight
rather than from what it learned is what this control answers: its weight is 1 on every feature
of a state whose goal bits (bits 6-9, `torchbc.sensors.GOAL_BIT0`) occur in some training
behaviour, and 0 on the features of the goal-bit patterns no behaviour of I ∪ S visited.

The visits are read from the training rows' stored entries: `BehaviourSet.spirit()` (what
train.py fits on) stores the three entries of every visited (behaviour, state), zeros included,
so its sparsity pattern is exactly the visits; for dense rows a visit is a nonzero entry (a
visited state whose three actions were taken equally often is then missed). `partial_fit` takes
the union over chunks, so it equals `fit` on their concatenation.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from sklearn.base import BaseEstimator, TransformerMixin, _fit_context
from sklearn.utils.validation import check_is_fitted, validate_data

from torchbc.core.bcs import WeightedBC
from torchbc.learners.weights import check_stream_features, weighted_rows
from torchbc.sensors import GOAL_BIT0, N_ACTIONS, N_GOAL_SENSORS

N_PATTERNS = 1 << N_GOAL_SENSORS


def visited_patterns(X, n_states: int) -> np.ndarray:
    """bool [16]: which goal-bit patterns occur among the states that the rows of `X` visit."""
    if sp.issparse(X):
        cols = sp.csr_matrix(X).indices
    else:
        cols = np.nonzero(np.asarray(X))[1]
    states = np.unique(np.asarray(cols, dtype=np.int64) // N_ACTIONS)
    seen = np.zeros(N_PATTERNS, dtype=bool)
    seen[(states >> GOAL_BIT0) & (N_PATTERNS - 1)] = True
    return seen


class SeenGoalSlices(TransformerMixin, BaseEstimator):
    """Weights 1 on the SPIRIT features of states whose goal-bit pattern the training rows visit, 0 elsewhere.

    success_label: accepted for the learners' common `fit(X, y)`; I and S count alike.
    """

    _parameter_constraints: dict = {"success_label": "no_validation"}

    def __init__(self, success_label: object = 1) -> None:
        self.success_label = success_label

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.sparse = True
        return tags

    def _n_states(self, n_features: int) -> int:
        n_states = n_features // N_ACTIONS
        if n_features % N_ACTIONS or n_states < 1 << (GOAL_BIT0 + N_GOAL_SENSORS):
            raise ValueError(f"{n_features} features are not SPIRIT features of a domain with goal sensors")
        return n_states

    def _set(self, seen: np.ndarray, n_rows: int) -> None:
        n_states = self._n_states(self.n_features_in_)
        self.seen_ = seen
        self.n_rows_ = int(n_rows)
        pattern = (np.arange(n_states) >> GOAL_BIT0) & (N_PATTERNS - 1)
        self.weights_ = np.repeat(seen[pattern].astype(np.float64), N_ACTIONS)

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y=None) -> "SeenGoalSlices":
        """`weights_` [n_features] from the goal-bit patterns the rows of `X` visit."""
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64)
        self._set(visited_patterns(X, self._n_states(X.shape[1])), X.shape[0])
        return self

    def partial_fit(self, X, y=None) -> "SeenGoalSlices":
        """Add a chunk: the patterns seen so far and those of `X` (exactly `fit` on all the chunks)."""
        first = not hasattr(self, "seen_")
        if not first:
            check_stream_features(self, X)
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64, reset=first)
        seen = visited_patterns(X, self._n_states(X.shape[1]))
        if not first:
            seen = seen | self.seen_
        self._set(seen, (0 if first else self.n_rows_) + X.shape[0])
        return self

    def __sklearn_is_fitted__(self) -> bool:
        return hasattr(self, "weights_")

    def transform(self, X):
        """`w ⊙ x` for every row (sparse input stays sparse)."""
        return weighted_rows(self, X)

    def state_tensors(self) -> tuple[dict, dict]:
        """The patterns seen (bool [16]); the weights follow from them."""
        check_is_fitted(self)
        return {"seen": torch.from_numpy(self.seen_.copy())}, {"n_rows": self.n_rows_}

    def load_state(self, tensors: dict, fitted: dict) -> None:
        seen = tensors["seen"].numpy()
        if seen.shape != (N_PATTERNS,) or seen.dtype != np.bool_:
            raise ValueError(f"seen of shape {seen.shape} / dtype {seen.dtype} is not a bool [{N_PATTERNS}]")
        self._set(seen.copy(), int(fitted["n_rows"]))

    def fit_summary(self) -> dict:
        return {
            "seen_goal_patterns": [int(p) for p in np.flatnonzero(self.seen_)],
            "zero_weight_features": int((self.weights_ == 0).sum()),
        }

    def to_bc(self) -> WeightedBC:
        check_is_fitted(self)
        return WeightedBC("spirit", w=torch.from_numpy(self.weights_).to(torch.float32))
