"""Learned BCs on disk as safetensors: tensors plus a JSON header, never pickle.

A file holds one fitted learner: its registry name, its parameters, the fitted
arrays, and (for the autoencoder) the network's weights. Loading rebuilds the
learner from its class and checks every shape, so a truncated, foreign or edited
file fails with a `UsageError` that names it, and cannot run code.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save as st_save

from torchbc.errors import UsageError
from torchbc.fileio import write_atomic

FORMAT = "torchbc.learner"
FORMAT_VERSION = 1


def save_learner(est: Any, path: "str | os.PathLike", extra: "dict[str, Any] | None" = None) -> None:
    """Write a fitted learner (and `extra` JSON-able facts, e.g. the source domain) atomically."""
    from torchbc.learners import SpiritAutoencoder, learner_name

    name = learner_name(est)
    params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in est.get_params().items()}
    params.pop("log_dir", None)  # where a loss was logged is not part of the learned BC
    tensors: dict[str, torch.Tensor] = {}
    fitted: dict[str, Any] = {"n_features_in": int(est.n_features_in_)}
    if isinstance(est, SpiritAutoencoder):
        tensors["vocab"] = torch.from_numpy(est.vocab_)
        for k, v in est.encoder_.state_dict().items():
            tensors["encoder." + k] = v.detach().cpu().contiguous()
        for k, v in est.decoder_.state_dict().items():
            tensors["decoder." + k] = v.detach().cpu().contiguous()
        fitted["loss_curve"] = list(est.loss_curve_)
    else:
        tensors["weights"] = torch.from_numpy(np.ascontiguousarray(est.weights_))
        fitted["n_success"], fitted["n_initial"] = int(est.n_success_), int(est.n_initial_)
    header = {"format": FORMAT, "version": FORMAT_VERSION, "learner": name, "params": params, "fitted": fitted,
              "extra": extra or {}}
    blob = st_save(tensors, metadata={"torchbc": json.dumps(header)})
    write_atomic(path, lambda f: f.write(blob), binary=True)


def read_header(path: "str | os.PathLike", what: str = "learned BC") -> dict:
    """The JSON header of a learner file (what `load_learner` checks first)."""
    return _open(os.fspath(path), what)[0]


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
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise UsageError(f"{what} {path!r} is not a torchbc learned BC")
    if header.get("version") != FORMAT_VERSION:
        raise UsageError(f"{what} {path!r} has format version {header.get('version')!r}; this torchbc reads {FORMAT_VERSION}")
    return header, tensors


def load_learner(path: "str | os.PathLike", what: str = "learned BC") -> Any:
    """The fitted learner stored at `path`; `.extra_` holds the facts saved with it."""
    from torchbc.learners import SpiritAutoencoder, make_learner
    from torchbc.learners.autoencoder import build_network

    path = os.fspath(path)
    header, t = _open(path, what)
    try:
        params = dict(header["params"])
        if "hidden" in params:
            params["hidden"] = tuple(params["hidden"])
        est = make_learner(str(header["learner"]), **params)
        n_in = int(header["fitted"]["n_features_in"])
        est.n_features_in_ = n_in
        if isinstance(est, SpiritAutoencoder):
            vocab = t["vocab"].numpy().astype(np.int64)
            if vocab.ndim != 1 or vocab.size == 0 or vocab.min() < 0 or vocab.max() >= n_in:
                raise ValueError("vocabulary out of range")
            enc, dec = build_network(vocab.size, est._hidden(), int(est.code_size))
            enc.load_state_dict({k[8:]: v for k, v in t.items() if k.startswith("encoder.")}, strict=True)
            dec.load_state_dict({k[8:]: v for k, v in t.items() if k.startswith("decoder.")}, strict=True)
            est.vocab_, est.encoder_, est.decoder_ = vocab, enc.eval(), dec.eval()
            est.loss_curve_ = [float(v) for v in header["fitted"].get("loss_curve", [])]
        else:
            w = t["weights"].numpy()
            if w.shape != (n_in,) or w.dtype != np.float64 or not np.isfinite(w).all() or (w < 0).any():
                raise ValueError(f"weights of shape {w.shape} / dtype {w.dtype} do not fit {n_in} features")
            est.weights_ = w
            est.n_success_ = int(header["fitted"]["n_success"])
            est.n_initial_ = int(header["fitted"]["n_initial"])
    except UsageError as e:
        raise UsageError(f"{what} {path!r}: {e}") from None
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError, OverflowError) as e:
        raise UsageError(f"{what} {path!r} is damaged or foreign ({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
    est.extra_ = dict(header.get("extra") or {})
    return est
