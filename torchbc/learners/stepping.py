"""`SteppingStones` ("stepping"): a sequence of SPIRIT weight vectors learned from successful lineages
(docs/beyond.md has the rule, why, and the data behind it).

Training data: for every solved source run, its lineage (`torchbc.learners.lineage`): the
ancestors of the successful individual from generation 0 on, then the successful individual,
with the evaluations the run had spent when each one's generation began (its clock). A chain
of g + 1 behaviours x_0 … x_g (x_g the success) has K + 1 *anchors*: a_k = x_{⌊k·g/K + ½⌋},
k = 0 … K, the stepping stones at the fractions 0, 1/K, …, 1 of the way (a_0 = the generation-0
ancestor, a_K = the success). Lineages shorter than K generations are left out.

Stage k (k = 0 … K−1) weighs each SPIRIT feature by how far the successes lie from where the
lineages stand at anchor k, I2S-style (`toward="success"`, the default):

    w_k[j] = mean over lineages l of |a_K^l[j] − mean_l(a_k^l)[j]|^λ

or, with `toward="next"`, how far the next stepping stones lie: |a_{k+1}^l[j] − mean_l(a_k^l)[j]|^λ.
Each stage starts at the median, over the lineages, of anchor k's clock (stage 0 at 0; a start that
would not exceed the previous one is the previous one + 1). With K = 1 this is I2S with the
initial set replaced by the generation-0 ancestors; the last stage is the same for both
choices of `toward`. Why "success" is the default: docs/beyond.md (consecutive stones differ
mostly by the lineages' spread, not by a common direction). The arithmetic is that of I2S
(`torchbc.learners.moments`: float64, a fixed order), so the weights have the same bits on any CPU.

`fit(X, y, groups)`: rows of `X` are SPIRIT vectors, `y` each row's clock (int evaluations),
`groups` the run each row belongs to; a run's rows in increasing clock (its success last).
`training_data(data, pop_size)` makes them from a training's `BehaviourSet` with lineages.
"""

from __future__ import annotations

from numbers import Integral, Real

import numpy as np
import scipy.sparse as sp
from sklearn.base import _fit_context
from sklearn.utils._param_validation import Interval, StrOptions
from sklearn.utils.validation import validate_data

from torchbc.errors import UsageError
from torchbc.learners.dataset import BehaviourSet
from torchbc.learners.moments import column_mean, mean_abs_pow_deviation
from torchbc.learners.staged import StagedLearner
from torchbc.learners.weights import MAX_LAMBDA


def anchor_rows(g: int, n_stages: int) -> list[int]:
    """The chain positions of the K + 1 anchors of a chain of g + 1 behaviours: ⌊k·g/K + ½⌋ (exact, in integers)."""
    return [(2 * k * g + n_stages) // (2 * n_stages) for k in range(n_stages + 1)]


class SteppingStones(StagedLearner):
    """Stage weights from the contrasts between consecutive stepping stones of successful lineages.

    lam: λ of the contrasts (default 8, as I2S; 0 < λ ≤ 32).
    n_stages: K, the stages (default 3; docs/beyond.md).
    toward: what stage k contrasts the stones at anchor k with: "success", the successes a_K
        (the default: I2S with the initial set replaced by the stones at anchor k), or "next",
        the next anchor's stones a_{k+1}.
    log_dir: TensorBoard folder (optional).
    """

    fits_lineages = True  # train.py fits it on `training_data`, not on (I, S)

    _parameter_constraints: dict = {
        "lam": [Interval(Real, 0, MAX_LAMBDA, closed="right")],
        "n_stages": [Interval(Integral, 1, 64, closed="both")],
        "toward": [StrOptions({"next", "success"})],
        "log_dir": [str, None],
    }

    def __init__(
        self, lam: float = 8.0, n_stages: int = 3, toward: str = "success", log_dir: "str | None" = None
    ) -> None:
        self.lam = lam
        self.n_stages = n_stages
        self.toward = toward
        self.log_dir = log_dir

    @staticmethod
    def training_data(data: BehaviourSet, pop_size: int) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
        """(X, y, groups) of `fit` from a training's behaviours: each solved run's ancestors, then its success.

        The success's clock is its generation's start, (number of ancestors) × pop_size.
        """
        lin = data.lineages
        if lin is None:
            raise UsageError(
                "the stepping learner needs lineages, and this training has none (trainings record them when a "
                "learner that needs them is configured; train again with it among the learners)"
            )
        anc = BehaviourSet(data.domain, lin.states, lin.actions, np.zeros(len(lin), bool), lin.task_seed)
        x_anc = anc.spirit() if len(lin) else sp.csr_matrix((0, data.n_features))
        x_s = BehaviourSet(
            data.domain,
            data.states[data.success],
            data.actions[data.success],
            data.success[data.success],
            data.task_seed[data.success],
        ).spirit()
        s_row = {int(t): i for i, t in enumerate(data.task_seed[data.success])}
        order, clock, groups = [], [], []
        for seed in lin.runs:
            rows = lin.rows_of(seed)
            order += [int(r) for r in rows] + [len(lin) + s_row[int(seed)]]
            clock += [int(e) for e in lin.evals[rows]] + [len(rows) * int(pop_size)]
            groups += [int(seed)] * (len(rows) + 1)
        x = sp.vstack([x_anc, x_s], format="csr")[np.array(order, dtype=np.int64)]
        return sp.csr_matrix(x), np.array(clock, dtype=np.int64), np.array(groups, dtype=np.int64)

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y, groups=None) -> "SteppingStones":
        """Learn the stages from lineage rows `X` (clock `y`, run `groups`; see the module docstring)."""
        X, y = validate_data(self, X, y, accept_sparse="csr", dtype=np.float64, y_numeric=True)
        if groups is None:
            raise ValueError("SteppingStones.fit needs groups: the run (lineage) of every row")
        groups = np.asarray(groups).reshape(-1)
        y = np.asarray(y).reshape(-1)
        if groups.shape != y.shape:
            raise ValueError(f"groups has {groups.shape[0]} entries for {y.shape[0]} rows")
        k_st = int(self.n_stages)
        anchors: list[list[int]] = [[] for _ in range(k_st + 1)]  # row indices of anchor k, lineage by lineage
        clocks: list[list[int]] = [[] for _ in range(k_st)]
        _, first = np.unique(groups, return_index=True)
        n_used = 0
        for start in np.sort(first):
            rows = np.flatnonzero(groups == groups[start])
            if np.any(np.diff(y[rows]) <= 0):
                raise ValueError(f"the rows of lineage {groups[start]!r} are not in increasing clock")
            g = len(rows) - 1
            if g < k_st:
                continue
            n_used += 1
            for k, pos in enumerate(anchor_rows(g, k_st)):
                anchors[k].append(int(rows[pos]))
                if k < k_st:
                    clocks[k].append(int(y[rows[pos]]))
        if n_used == 0:
            raise ValueError(f"no lineage has at least n_stages = {k_st} generations; nothing to learn from")
        weights = []
        for k in range(k_st):
            centre = column_mean(X[np.array(anchors[k])])
            goal = anchors[k + 1] if self.toward == "next" else anchors[k_st]
            weights.append(mean_abs_pow_deviation(X[np.array(goal)], centre, float(self.lam)))
        starts = [0]
        for k in range(1, k_st):
            starts.append(max(int(np.median(np.array(clocks[k], dtype=np.float64))), starts[-1] + 1))
        self.n_lineages_ = n_used
        self.n_short_ = int(len(first) - n_used)
        end = (lambda k: k + 1) if self.toward == "next" else (lambda k: k_st)  # noqa: E731
        labels = [f"stones {k}→{end(k)} of {k_st}" for k in range(k_st)]
        self._set_stages(np.stack(weights), np.array(starts), labels)
        return self

    def _facts(self) -> dict:
        return {"n_lineages": int(self.n_lineages_), "n_short": int(self.n_short_)}

    def _load_facts(self, fitted: dict) -> None:
        self.n_lineages_, self.n_short_ = int(fitted["n_lineages"]), int(fitted["n_short"])
