"""Learners of BCs that change during a run (docs/beyond.md): a sequence of SPIRIT weight vectors, each from
an evaluation count on (`torchbc.core.staged.StagedBC`).

- `ScheduleLearner` ("schedule"): the paper's own suggestion, I2S early and XS later. Stage k of
  K (k = 0 … K−1) weighs `(1 − k/(K−1))·ŵ_I2S + (k/(K−1))·ŵ_XS` (each scaled to max 1) and starts
  at `k·switch_evals/(K−1)` evaluations: K = 2 switches from I2S to XS at `switch_evals`; a
  larger K blends from one to the other in K − 1 even steps.
- `SteppingStones` ("stepping", torchbc.learners.stepping) learns the stages from lineages.

Both share `StagedLearner`: the fitted `stage_weights_` (float64 [K, n_features]) and
`stage_starts_` (int64 [K]), `to_bc()`, pickle-free `state_tensors`/`load_state`,
`fit_summary`, `stages()` for the per-stage pictures (train.py draws them: figure_<name>.png),
and TensorBoard scalars of each stage when given a `log_dir`. `transform(X)` is the stage-0
weighting, `transform(X, stage=k)` stage k's.
"""

from __future__ import annotations

from numbers import Integral, Real

import numpy as np
import torch
from sklearn.base import BaseEstimator, TransformerMixin, _fit_context
from sklearn.utils._param_validation import Interval
from sklearn.utils.validation import check_is_fitted, validate_data

from torchbc.core.staged import StagedBC
from torchbc.learners.weights import I2S, MAX_LAMBDA, XS


def scaled(w: np.ndarray) -> np.ndarray:
    """`w` scaled to max 1 (unchanged if it is all zeros): the ranking of novelty scores is the same."""
    top = float(w.max()) if w.size else 0.0
    return w / top if top > 0 else w.copy()


class StagedLearner(TransformerMixin, BaseEstimator):
    """Shared machinery of the staged learners (see the module docstring); subclasses implement `fit`."""

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.sparse = True
        tags.target_tags.required = True
        return tags

    def __sklearn_is_fitted__(self) -> bool:
        return hasattr(self, "stage_weights_")

    def _set_stages(self, weights: np.ndarray, starts: np.ndarray, labels: list[str]) -> None:
        weights = np.asarray(weights, dtype=np.float64)
        starts = np.asarray(starts, dtype=np.int64)
        if weights.ndim != 2 or starts.shape != (weights.shape[0],) or weights.shape[1] != self.n_features_in_:
            raise ValueError(f"stage weights {weights.shape} and starts {starts.shape} do not fit")
        if starts[0] != 0 or np.any(np.diff(starts) <= 0):
            raise ValueError(f"stage starts must be 0 then increasing, got {starts.tolist()}")
        if not np.isfinite(weights).all() or (weights < 0).any():
            raise ValueError("stage weights must be finite and non-negative")
        self.stage_weights_, self.stage_starts_, self.stage_labels_ = weights, starts, list(labels)
        self._log()

    def stage(self, evals: int) -> int:
        """The stage a run that has spent `evals` evaluations is in."""
        check_is_fitted(self)
        return int(np.searchsorted(self.stage_starts_, int(evals), side="right") - 1)

    def transform(self, X, stage: int = 0):
        """`w_stage ⊙ x` for every row (sparse input stays sparse)."""
        import scipy.sparse as sp

        check_is_fitted(self)
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64, reset=False)
        w = self.stage_weights_[stage]
        return sp.csr_matrix(X.multiply(w[None, :])) if sp.issparse(X) else X * w[None, :]

    def to_bc(self) -> StagedBC:
        """The staged SPIRIT BC: each stage's weights scaled to max 1, from its start on."""
        check_is_fitted(self)
        w = torch.from_numpy(np.stack([scaled(w) for w in self.stage_weights_])).to(torch.float32)
        return StagedBC(w, self.stage_starts_.tolist(), base="spirit", labels=self.stage_labels_)

    def stages(self) -> list[tuple[str, int, np.ndarray]]:
        """(label, start in evaluations, weights) of every stage, for figures."""
        check_is_fitted(self)
        return [(lab, int(s), w) for lab, s, w in zip(self.stage_labels_, self.stage_starts_, self.stage_weights_)]

    def state_tensors(self) -> tuple[dict, dict]:
        check_is_fitted(self)
        tensors = {
            "stage_weights": torch.from_numpy(np.ascontiguousarray(self.stage_weights_)),
            "stage_starts": torch.from_numpy(np.ascontiguousarray(self.stage_starts_)),
        }
        return tensors, {"stage_labels": list(self.stage_labels_), **self._facts()}

    def load_state(self, tensors: dict, fitted: dict) -> None:
        w, s = tensors["stage_weights"].numpy(), tensors["stage_starts"].numpy()
        if w.dtype != np.float64 or s.dtype != np.int64:
            raise ValueError(f"stage weights / starts have dtypes {w.dtype} / {s.dtype}, not float64 / int64")
        labels = [str(x) for x in fitted["stage_labels"]]
        if len(labels) != len(s):
            raise ValueError(f"{len(labels)} stage labels for {len(s)} stages")
        self._load_facts(fitted)
        log_dir, self.log_dir = getattr(self, "log_dir", None), None  # loading logs nothing
        try:
            self._set_stages(w, s, labels)
        finally:
            self.log_dir = log_dir

    def _facts(self) -> dict:
        """Learner-specific JSON-able facts saved with the stages."""
        return {}

    def _load_facts(self, fitted: dict) -> None:
        pass

    def fit_summary(self) -> dict:
        return {
            "stages": [
                {"label": lab, "start_evals": int(s), "nonzero_weights": int((w > 0).sum())}
                for lab, s, w in self.stages()
            ],
            **self._facts(),
        }

    def _log(self) -> None:
        """TensorBoard (log_dir): each stage's start and weight concentration, by stage index."""
        log_dir = getattr(self, "log_dir", None)
        if not log_dir:
            return
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(log_dir)
        try:
            for k, (_, start, w) in enumerate(self.stages()):
                top = np.sort(w)[::-1]
                total = float(top.sum())
                writer.add_scalar("stages/start_evals", start, k)
                writer.add_scalar("stages/nonzero_weights", int((w > 0).sum()), k)
                writer.add_scalar("stages/top50_share", float(top[:50].sum()) / total if total > 0 else 0.0, k)
        finally:
            writer.close()


class ScheduleLearner(StagedLearner):
    """I2S early, XS later (the paper's suggestion), switched or blended by the evaluations spent.

    lam: λ of both I2S and XS (default 8; 0 < λ ≤ 32).
    switch_evals: the evaluations from which the search uses XS alone (default 5,000, half the
        default budget; with the default budget this is the switch by the run's progress, 50 %).
    n_stages: K ≥ 2; K = 2 switches at once, a larger K blends in K − 1 even steps.
    success_label: the `y` value of S rows. log_dir: TensorBoard folder (optional).
    """

    _parameter_constraints: dict = {
        "lam": [Interval(Real, 0, MAX_LAMBDA, closed="right")],
        "switch_evals": [Interval(Integral, 1, None, closed="left")],
        "n_stages": [Interval(Integral, 2, 64, closed="both")],
        "success_label": "no_validation",
        "log_dir": [str, None],
    }

    def __init__(
        self,
        lam: float = 8.0,
        switch_evals: int = 5000,
        n_stages: int = 2,
        success_label: object = 1,
        log_dir: "str | None" = None,
    ) -> None:
        self.lam = lam
        self.switch_evals = switch_evals
        self.n_stages = n_stages
        self.success_label = success_label
        self.log_dir = log_dir

    def check_settings(self) -> None:
        if self.switch_evals < self.n_stages - 1:
            raise ValueError(f"switch_evals={self.switch_evals} leaves no room for {self.n_stages} stages")

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y) -> "ScheduleLearner":
        """I2S and XS on (I, S) as their own learners fit them, then the K stages between them."""
        X, y = validate_data(self, X, y, accept_sparse="csr", dtype=np.float64, y_numeric=False)
        self.check_settings()
        w_i2s = scaled(I2S(lam=self.lam, success_label=self.success_label).fit(X, y).weights_)
        w_xs = scaled(XS(lam=self.lam, success_label=self.success_label).fit(X, y).weights_)
        k = np.arange(self.n_stages)
        alpha = k / (self.n_stages - 1)
        weights = (1.0 - alpha)[:, None] * w_i2s[None, :] + alpha[:, None] * w_xs[None, :]
        starts = (k * self.switch_evals) // (self.n_stages - 1)
        labels = [f"{1 - a:.2g}·I2S + {a:.2g}·XS" if 0 < a < 1 else ("I2S" if a == 0 else "XS") for a in alpha]
        self._set_stages(weights, starts, labels)
        return self
