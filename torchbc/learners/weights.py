"""I2S and XS: weight vectors over SPIRIT features learned from I and S (design §7, paper §3.4).

- `I2S` ("initial to success"): `w[k] = mean_{s ∈ S} |s[k] − mean(I)[k]|^λ`,
  large where successful behaviours differ from what a search starts with.
- `XS` ("across success"): `w[k] = mean_{s ∈ S} |s[k] − mean(S)[k]|^λ`,
  large where successful behaviours differ among themselves.

Both are scikit-learn transformers: `fit(X, y)` takes behaviours as rows of `X`
(SPIRIT vectors, dense or scipy-sparse; any constant shift gives the same
weights) and `y` marking the rows of S (`y == success_label`; every other row
is in I). `transform(X)` is `w ⊙ X`, and `to_bc()` gives the weighted SPIRIT BC
that novelty search uses like any hand-made BC. The arithmetic is PyTorch
float64; for sparse `X` the unstored zeros are accounted for per column, so a
forest dataset never becomes dense.
"""

from __future__ import annotations

from numbers import Real

import numpy as np
import scipy.sparse as sp
import torch
from sklearn.base import BaseEstimator, TransformerMixin, _fit_context
from sklearn.utils._param_validation import Interval
from sklearn.utils.validation import check_is_fitted, validate_data

from torchbc.core.bcs import WeightedBC

MAX_LAMBDA = 32.0


def _abs_pow(x: torch.Tensor, lam: float) -> torch.Tensor:
    return x.abs().pow(lam)


def column_mean(x: "np.ndarray | sp.csr_matrix") -> torch.Tensor:
    """float64 [D]: the mean of the rows of a dense or sparse matrix."""
    if sp.issparse(x):
        return torch.from_numpy(np.asarray(x.mean(axis=0), dtype=np.float64).reshape(-1))
    return torch.from_numpy(np.asarray(x, dtype=np.float64)).mean(0)


def mean_abs_pow_deviation(rows: "np.ndarray | sp.csr_matrix", centre: torch.Tensor, lam: float) -> torch.Tensor:
    """float64 [D]: `mean_i |rows[i, k] − centre[k]|^λ` for every column k.

    Sparse input: every unstored entry is 0, so a column with `c` stored entries
    contributes `(n − c)·|centre|^λ` plus its stored entries' terms.
    """
    n = rows.shape[0]
    if sp.issparse(rows):
        csc = rows.tocsc()
        vals = torch.from_numpy(csc.data.astype(np.float64))
        counts = torch.from_numpy(np.diff(csc.indptr)).to(torch.float64)
        cols = torch.repeat_interleave(torch.arange(rows.shape[1]), torch.from_numpy(np.diff(csc.indptr)))
        total = (n - counts) * _abs_pow(centre, lam)
        total.index_add_(0, cols, _abs_pow(vals - centre[cols], lam))
        return total / n
    dense = torch.from_numpy(np.asarray(rows, dtype=np.float64))
    total = torch.zeros(rows.shape[1], dtype=torch.float64)
    for lo in range(0, n, 1024):  # bounded memory for large sets
        total += _abs_pow(dense[lo : lo + 1024] - centre, lam).sum(0)
    return total / n


class _WeightLearner(TransformerMixin, BaseEstimator):
    """Shared machinery: validation, the S/I split, transform and the BC."""

    _parameter_constraints: dict = {
        "lam": [Interval(Real, 0, MAX_LAMBDA, closed="right")],
        "success_label": "no_validation",
    }
    reference = "I"  # whose mean the S rows are compared with

    def __init__(self, lam: float = 8.0, success_label: object = 1) -> None:
        self.lam = lam
        self.success_label = success_label

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.sparse = True
        tags.target_tags.required = True
        return tags

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y) -> "_WeightLearner":
        """Learn `weights_` [n_features] from behaviours `X` and labels `y` (S: `y == success_label`)."""
        X, y = validate_data(self, X, y, accept_sparse="csr", dtype=np.float64, y_numeric=False)
        in_s = np.asarray(y == self.success_label).reshape(-1)
        if not in_s.any():
            raise ValueError(
                f"{type(self).__name__} needs at least one successful behaviour (y == {self.success_label!r}); got none"
            )
        if self.reference == "I" and in_s.all():
            raise ValueError(
                f"{type(self).__name__} needs at least one initial behaviour (y != {self.success_label!r}); "
                f"every row is successful"
            )
        success = X[in_s]
        centre = column_mean(X[~in_s] if self.reference == "I" else success)
        self.weights_ = mean_abs_pow_deviation(success, centre, float(self.lam)).numpy()
        self.n_success_ = int(in_s.sum())
        self.n_initial_ = int((~in_s).sum())
        return self

    def transform(self, X):
        """`w ⊙ x` for every row (sparse input stays sparse)."""
        check_is_fitted(self)
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64, reset=False)
        if sp.issparse(X):
            return sp.csr_matrix(X.multiply(self.weights_[None, :]))
        return X * self.weights_[None, :]

    def state_tensors(self) -> tuple[dict, dict]:
        """The fitted state: the weight vector, and the sizes of S and I."""
        check_is_fitted(self)
        tensors = {"weights": torch.from_numpy(np.ascontiguousarray(self.weights_))}
        return tensors, {"n_success": int(self.n_success_), "n_initial": int(self.n_initial_)}

    def load_state(self, tensors: dict, fitted: dict) -> None:
        """The inverse of `state_tensors`, for `n_features_in_` features; ValueError if anything does not fit."""
        w = tensors["weights"].numpy()
        n_in = self.n_features_in_
        if w.shape != (n_in,) or w.dtype != np.float64 or not np.isfinite(w).all() or (w < 0).any():
            raise ValueError(f"weights of shape {w.shape} / dtype {w.dtype} do not fit {n_in} features")
        self.weights_ = w
        self.n_success_ = int(fitted["n_success"])
        self.n_initial_ = int(fitted["n_initial"])

    def fit_summary(self) -> dict:
        return {"nonzero_weights": int((self.weights_ > 0).sum())}

    def to_bc(self) -> WeightedBC:
        """The weighted SPIRIT BC `w ⊙ f(x)`; w is scaled to max 1, which leaves every novelty ranking unchanged."""
        check_is_fitted(self)
        w = torch.from_numpy(self.weights_)
        top = float(w.max()) if w.numel() else 0.0
        return WeightedBC("spirit", w=(w / top if top > 0 else w).to(torch.float32))


class I2S(_WeightLearner):
    """`w[k] = mean over s in S of |s[k] − mean(I)[k]|^λ` (design §7).

    lam: the exponent λ (default 8, the paper's headline; 0 < λ ≤ 32).
    success_label: the `y` value that marks rows of S; all others are I.
    """

    reference = "I"


class XS(_WeightLearner):
    """`w[k] = mean over s in S of |s[k] − mean(S)[k]|^λ` (design §7); rows of I are not used.

    lam: the exponent λ (default 8; 0 < λ ≤ 32). success_label: the `y` value of S rows.
    """

    reference = "S"
