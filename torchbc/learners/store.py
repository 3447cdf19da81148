"""Learned BCs on disk as safetensors: tensors plus a JSON header, never pickle.

A file holds one fitted learner: its registry name, its parameters, the fitted
arrays, and (for the autoencoder) the network's weights; a learner built by
`partial_fit` also writes its stream (running statistics, replay buffer,
optimizer state: design §7.5) as more tensors, so a stream can be saved after
any chunk and continued after loading exactly as if it had never been saved.
Files without a stream (from `fit`, or older) load as before. Loading rebuilds the
learner from its class and checks every shape, so a truncated, foreign or edited
file fails with a `UsageError` that names it, and cannot run code.
"""

from __future__ import annotations

import json
import os
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save as st_save

from torchbc.errors import UsageError
from torchbc.fileio import check_format, write_atomic
from torchbc.learners.registry import RUNTIME_PARAMS, get_learner, learner_name

FORMAT = "torchbc.learner"
FORMAT_VERSION = 1


def save_learner(est: Any, path: "str | os.PathLike", extra: "dict[str, Any] | None" = None) -> None:
    """Write a fitted learner (and `extra` JSON-able facts, e.g. the source domain) atomically."""
    name = learner_name(est)
    params = {
        k: (list(v) if isinstance(v, tuple) else v) for k, v in est.get_params().items() if k not in RUNTIME_PARAMS
    }
    tensors, fitted = est.state_tensors()
    header = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "learner": name,
        "params": params,
        "fitted": {"n_features_in": int(est.n_features_in_), **fitted},
        "extra": extra or {},
    }
    blob = st_save({k: v.contiguous() for k, v in tensors.items()}, metadata={"torchbc": json.dumps(header)})
    write_atomic(path, lambda f: f.write(blob), binary=True)


def _open(path: str, what: str) -> tuple[dict, dict[str, torch.Tensor]]:
    if not os.path.isfile(path):
        raise UsageError(f"{what} {path!r} does not exist")
    try:
        with safe_open(path, framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # SafetensorError, OSError, ... : whatever a damaged file raises means "unreadable"
        why = (str(e).splitlines() or [""])[0][:200]
        raise UsageError(f"{what} {path!r} is not a readable safetensors file ({why})") from None
    try:
        header = json.loads(meta.get("torchbc", ""))
    except json.JSONDecodeError:
        header = None
    check_format(header, FORMAT, FORMAT_VERSION, path, what, "a torchbc learned BC")
    return header, tensors


def load_learner(path: "str | os.PathLike", what: str = "learned BC") -> Any:
    """The fitted learner stored at `path`; `.extra_` holds the facts saved with it, `.source_file_` the path."""
    path = os.fspath(path)
    header, t = _open(path, what)
    try:
        entry = get_learner(str(header["learner"]))
        defaults = entry.cls().get_params()
        params = {
            k: (tuple(v) if isinstance(v, list) and isinstance(defaults.get(k), tuple) else v)
            for k, v in dict(header["params"]).items()
        }
        est = entry.make(**params)
        est.n_features_in_ = int(header["fitted"]["n_features_in"])
        est.load_state(t, header["fitted"])
    except UsageError as e:
        raise UsageError(f"{what} {path!r}: {e}") from None
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError, OverflowError) as e:
        raise UsageError(
            f"{what} {path!r} is damaged or foreign ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
        ) from None
    est.extra_ = dict(header.get("extra") or {})
    est.source_file_ = path  # named by errors such as partial_fit on a learner without a stream
    return est
