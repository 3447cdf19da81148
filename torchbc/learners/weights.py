"""I2S and XS: weight vectors over SPIRIT features learned from I and S (design §7, paper §3.4).

- `I2S` ("initial to success"): `w[k] = mean_{s ∈ S} |s[k] − mean(I)[k]|^λ`,
  large where successful behaviours differ from what a search starts with.
- `XS` ("across success"): `w[k] = mean_{s ∈ S} |s[k] − mean(S)[k]|^λ`,
  large where successful behaviours differ among themselves.

Both are scikit-learn transformers: `fit(X, y)` takes behaviours as rows of `X`
(SPIRIT vectors, dense or scipy-sparse; any constant shift gives the same
weights) and `y` marking the rows of S (`y == success_label`; every other row
is in I). `transform(X)` is `w ⊙ X`, and `to_bc()` gives the weighted SPIRIT BC
that novelty search uses like any hand-made BC. The arithmetic is float64, in
the fixed order of `torchbc.learners.moments` (numba kernels): the same bits on
every CPU, and for dense and sparse `X` alike; for sparse `X` the unstored
zeros are accounted for per column, so a forest dataset never becomes dense.

Incremental learning (design §7.5): `partial_fit(X, y)` takes the same chunks
as `fit`, one after another, and keeps running statistics (`stream_`, a
`WeightStream`): every S row, and for I2S the float64 column sums and the count
of the I rows. `weights_` are recomputed from them after every chunk with the
same functions `fit` uses, so they equal `fit` on the concatenated chunks bit
for bit (the column sums of I continue one sum in row order across chunks).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from numbers import Real
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
from sklearn.base import BaseEstimator, TransformerMixin, _fit_context
from sklearn.utils._param_validation import Interval
from sklearn.utils.validation import check_is_fitted, validate_data

from torchbc.core.bcs import WeightedBC
from torchbc.errors import UsageError
from torchbc.learners.moments import column_mean, column_sums_into, mean_abs_pow_deviation

MAX_LAMBDA = 32.0


def warn_no_stream(est: object) -> None:
    """Warn that `partial_fit` on a learner fitted without running statistics starts over (naming its file)."""
    name = type(est).__name__
    source = getattr(est, "source_file_", None)
    what = f"{name} loaded from {source!r}" if source else name
    warnings.warn(
        f"{what} has no running statistics (it was fitted by fit(), which keeps none, or saved before torchbc "
        f"had partial_fit): partial_fit starts a new stream from this chunk and replaces the fitted state",
        UserWarning,
        stacklevel=4,
    )


def check_stream_features(est: object, X) -> None:
    """UsageError naming both numbers if a later `partial_fit` chunk has another feature count than the first."""
    from sklearn.utils.validation import _num_features

    try:
        n = _num_features(X)
    except TypeError:
        return  # validate_data reports what is wrong with X
    if n != est.n_features_in_:
        raise UsageError(
            f"X has {n} features, but {type(est).__name__} is expecting {est.n_features_in_} features as input "
            f"(partial_fit was started on {est.n_features_in_} features, this chunk has {n})"
        )


def stack_rows(old: "np.ndarray | sp.csr_matrix", new: "np.ndarray | sp.csr_matrix") -> "np.ndarray | sp.csr_matrix":
    """The rows of `old` then `new`: dense while both are dense, CSR (float64) as soon as one is sparse."""
    if sp.issparse(old) or sp.issparse(new):
        return sp.vstack([sp.csr_matrix(old), sp.csr_matrix(new)], format="csr", dtype=np.float64)
    return np.concatenate([old, new])


def weighted_rows(est: Any, X: Any) -> Any:
    """`est.weights_ ⊙ x` for every row of X (a fitted weight learner's transform; sparse stays sparse)."""
    check_is_fitted(est)
    X = validate_data(est, X, accept_sparse="csr", dtype=np.float64, reset=False)
    if sp.issparse(X):
        return sp.csr_matrix(X.multiply(est.weights_[None, :]))
    return X * est.weights_[None, :]


@dataclass(frozen=True, eq=False)
class WeightStream:
    """The running statistics of I2S / XS under `partial_fit` (design §7.5).

    success: every S row seen so far, in order (float64; dense while every chunk
        was dense, CSR from the first sparse chunk on). Needed because the
        weights are `mean_S |s − centre|^λ` with a centre that moves as rows
        arrive, and for a real λ no finite summary of S gives that sum.
    n_initial: how many I rows were seen.
    sum_initial: float64 [D], their column sums (I2S only; XS does not use I).
    """

    success: "np.ndarray | sp.csr_matrix"
    n_initial: int
    sum_initial: "np.ndarray | None"

    @property
    def n_success(self) -> int:
        return int(self.success.shape[0])

    @classmethod
    def empty(cls, n_features: int, sparse: bool, with_initial: bool) -> "WeightStream":
        rows = sp.csr_matrix((0, n_features), dtype=np.float64) if sparse else np.zeros((0, n_features))
        return cls(rows, 0, np.zeros(n_features) if with_initial else None)

    def extended(self, X: "np.ndarray | sp.csr_matrix", in_s: np.ndarray) -> "WeightStream":
        """A new stream with the rows of `X` added (S: `in_s`); `self` is left as it is."""
        total = self.sum_initial
        if total is not None and (~in_s).any():  # the sum of I goes on in row order: fit's sum, chunk by chunk
            total = column_sums_into(X[~in_s], np.array(total, dtype=np.float64))
        return WeightStream(stack_rows(self.success, X[in_s]), self.n_initial + int((~in_s).sum()), total)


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
        self.weights_ = mean_abs_pow_deviation(success, centre, float(self.lam))
        self.n_success_ = int(in_s.sum())
        self.n_initial_ = int((~in_s).sum())
        self.__dict__.pop("stream_", None)  # fit starts over: a stream before it is gone
        return self

    def __sklearn_is_fitted__(self) -> bool:
        return hasattr(self, "weights_")

    @_fit_context(prefer_skip_nested_validation=True)
    def partial_fit(self, X, y) -> "_WeightLearner":
        """Add a chunk of behaviours (the same `X`, `y` as `fit`) to the running statistics and update `weights_`.

        After any sequence of chunks, `weights_` equal `fit` on their concatenation,
        bit for bit (design §7.5). A chunk may lack S or I rows; `weights_` exist from the first
        chunk on after which there is an S row (and, for I2S, an I row). A learner
        fitted by `fit` (or loaded from a file written by one, or from before
        partial_fit existed) has no running statistics: partial_fit warns and
        starts a new stream, as on an unfitted learner. A chunk with another
        feature count than the first is a UsageError naming both.
        """
        stream = getattr(self, "stream_", None)
        if stream is None and hasattr(self, "weights_"):
            warn_no_stream(self)
        if stream is not None:
            check_stream_features(self, X)
        X, y = validate_data(self, X, y, accept_sparse="csr", dtype=np.float64, y_numeric=False, reset=stream is None)
        in_s = np.asarray(y == self.success_label).reshape(-1)
        if stream is None:
            stream = WeightStream.empty(X.shape[1], sp.issparse(X), self.reference == "I")
        stream = stream.extended(X, in_s)
        weights = self._stream_weights(stream)
        self.stream_ = stream
        if weights is not None:
            self.weights_ = weights
        else:  # a new stream after fit: fit's weights are gone too
            self.__dict__.pop("weights_", None)
        self.n_success_ = stream.n_success
        self.n_initial_ = stream.n_initial
        return self

    def _stream_weights(self, stream: WeightStream) -> "np.ndarray | None":
        """`fit`'s weights from the running statistics; None while S (or, for I2S, I) is empty.

        The same functions as `fit` on the same S rows, in the same order: XS
        (centre = mean of S) is bit for bit `fit`, and so is I2S, whose centre is
        the sum of the I rows (one sum in row order over every chunk, as `fit`'s
        `column_mean` adds them) over their count.
        """
        if not self._stream_weights_possible(stream):
            return None
        if self.reference == "I":
            centre = stream.sum_initial / float(stream.n_initial)
        else:
            centre = column_mean(stream.success)
        return mean_abs_pow_deviation(stream.success, centre, float(self.lam))

    def transform(self, X):
        """`w ⊙ x` for every row (sparse input stays sparse)."""
        return weighted_rows(self, X)

    def state_tensors(self) -> tuple[dict, dict]:
        """The fitted state: the weight vector, and the sizes of S and I; under partial_fit also the stream.

        A stream adds `stream.success` (dense) or `stream.success.data/indices/indptr`
        (CSR) and, for I2S, `stream.sum_initial`, with `fitted["stream"]`; before
        the first S row there is no `weights` tensor yet.
        """
        stream = getattr(self, "stream_", None)
        if stream is None:
            check_is_fitted(self)
        tensors = {}
        if hasattr(self, "weights_"):
            tensors["weights"] = torch.from_numpy(np.ascontiguousarray(self.weights_))
        fitted = {"n_success": int(self.n_success_), "n_initial": int(self.n_initial_)}
        if stream is not None:
            rows = stream.success
            if sp.issparse(rows):
                rows = sp.csr_matrix(rows)
                tensors["stream.success.data"] = torch.from_numpy(np.ascontiguousarray(rows.data, dtype=np.float64))
                tensors["stream.success.indices"] = torch.from_numpy(rows.indices.astype(np.int64))
                tensors["stream.success.indptr"] = torch.from_numpy(rows.indptr.astype(np.int64))
            else:
                tensors["stream.success"] = torch.from_numpy(np.ascontiguousarray(rows, dtype=np.float64))
            if stream.sum_initial is not None:
                tensors["stream.sum_initial"] = torch.from_numpy(np.ascontiguousarray(stream.sum_initial))
            fitted["stream"] = {
                "success_format": "csr" if sp.issparse(rows) else "dense",
                "n_success": stream.n_success,
                "n_initial": stream.n_initial,
            }
        return tensors, fitted

    def load_state(self, tensors: dict, fitted: dict) -> None:
        """The inverse of `state_tensors`, for `n_features_in_` features; ValueError if anything does not fit.

        A file without a stream (written by `fit`, or before partial_fit existed)
        loads as before; `partial_fit` on it starts a new stream (with a warning).
        """
        n_in = self.n_features_in_
        info = fitted.get("stream")
        if info is None or "weights" in tensors:
            w = tensors["weights"].numpy()
            if w.shape != (n_in,) or w.dtype != np.float64 or not np.isfinite(w).all() or (w < 0).any():
                raise ValueError(f"weights of shape {w.shape} / dtype {w.dtype} do not fit {n_in} features")
            self.weights_ = w
        self.n_success_ = int(fitted["n_success"])
        self.n_initial_ = int(fitted["n_initial"])
        if info is not None:
            self.stream_ = self._load_stream(tensors, dict(info), n_in)
            if (self.stream_.n_success, self.stream_.n_initial) != (self.n_success_, self.n_initial_):
                raise ValueError("the stream's sizes of S and I differ from the fitted ones")
            if hasattr(self, "weights_") != self._stream_weights_possible(self.stream_):
                raise ValueError("the weights do not fit the stream (present without S rows, or missing)")

    def _stream_weights_possible(self, stream: WeightStream) -> bool:
        return stream.n_success > 0 and (self.reference != "I" or stream.n_initial > 0)

    def _load_stream(self, tensors: dict, info: dict, n_in: int) -> WeightStream:
        n_s, n_i = int(info["n_success"]), int(info["n_initial"])
        if n_s < 0 or n_i < 0:
            raise ValueError("negative stream sizes")
        if info["success_format"] == "csr":
            data = tensors["stream.success.data"].numpy()
            indices = tensors["stream.success.indices"].numpy()
            indptr = tensors["stream.success.indptr"].numpy()
            if data.dtype != np.float64 or indices.dtype != np.int64 or indptr.dtype != np.int64:
                raise ValueError("stream rows have the wrong dtypes")
            rows = sp.csr_matrix((data, indices, indptr), shape=(n_s, n_in))
            rows.check_format(full_check=True)
            values = rows.data
        elif info["success_format"] == "dense":
            rows = tensors["stream.success"].numpy()
            if rows.shape != (n_s, n_in) or rows.dtype != np.float64:
                raise ValueError(f"stream rows of shape {rows.shape} do not fit {n_s} x {n_in}")
            values = rows
        else:
            raise ValueError(f"unknown stream row format {info['success_format']!r}")
        if not np.isfinite(values).all():
            raise ValueError("stream rows are not finite")
        total = None
        if self.reference == "I":
            total = tensors["stream.sum_initial"].numpy()
            if total.shape != (n_in,) or total.dtype != np.float64 or not np.isfinite(total).all():
                raise ValueError(f"stream.sum_initial of shape {total.shape} does not fit {n_in} features")
        return WeightStream(rows, n_i, total)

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
