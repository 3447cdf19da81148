"""The task stream's learner: its start from a train.py folder (--bcs), and how it is fed, stored and
rebuilt (torchbc.experiment.stream)."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from typing import Any

import numpy as np

from torchbc.errors import UsageError
from torchbc.experiment.stream_config import StreamConfig, sha256_file
from torchbc.learners import LEARNERS
from torchbc.maze import get_domain

# ----------------------------------------------------------------------------- the start (--bcs)


@dataclass
class Start:
    """What a stream with --bcs starts from: the train.py folder (its learner is also the frozen BC) and data."""

    folder: Any  # torchbc.experiment.evaluate.BCFolder
    learner_name: str
    learner_file: str
    dataset_file: str
    hashes: dict[str, str]  # sha256 of the learner file and dataset.npz: a resume checks they are unchanged

    @property
    def learner(self) -> Any:
        return self.folder.learners[self.learner_name]


def load_start(cfg: StreamConfig) -> "Start | None":
    """The --bcs folder checked against the stream (sensors, goal frame, learner, dataset); None without --bcs."""
    if not cfg.bcs:
        return None
    from torchbc.experiment.evaluate import load_bc_folder

    folder = load_bc_folder(cfg.bcs)
    dom = get_domain(cfg.target)
    if folder.n_states != dom.n_states:
        raise UsageError(
            f"--bcs {cfg.bcs!r} was learned on {folder.source!r} ({get_domain(folder.source).n_sensors} sensors, "
            f"{folder.n_states} sensor states), but {cfg.target!r} has {dom.n_sensors} sensors ({dom.n_states}); "
            f"allowed: BC folders learned on a domain with {dom.n_sensors} sensors"
        )
    if folder.goal_frame != cfg.goal_frame:
        raise UsageError(
            f"--bcs {cfg.bcs!r} was learned with goal_frame {folder.goal_frame!r}, but this stream uses "
            f"{cfg.goal_frame!r}; allowed: BC folders trained with --goal-frame {cfg.goal_frame}"
        )
    if cfg.learner not in folder.learners:
        raise UsageError(
            f"--bcs {cfg.bcs!r} has no learned {cfg.learner!r} BC; allowed --learner: {', '.join(folder.learners)}"
        )
    learner_file = os.path.join(cfg.bcs, "bcs", f"{cfg.learner}.safetensors")
    dataset_file = os.path.join(cfg.bcs, "dataset.npz")
    if not os.path.isfile(dataset_file):
        raise UsageError(f"--bcs {cfg.bcs!r} has no dataset.npz, which the stream starts its statistics from")
    est = folder.learners[cfg.learner]
    want = cfg.learners.params_of(cfg.learner)
    stream_only = LEARNERS[cfg.learner].fit_unused  # `fit` never reads them: a stream may set them apart
    for k, v in want.items():
        have = getattr(est, k, None)
        if k not in stream_only and have != v:
            raise UsageError(
                f"--bcs learner {learner_file!r} has {k} = {have!r}, but the stream's settings say "
                f"learners.{cfg.learner}.{k} = {v!r}; allowed: the --bcs learner's settings (set "
                f"[learners.{cfg.learner}] {k} = {have!r} in --config)"
            )
    hashes = {"learner": sha256_file(learner_file), "dataset": sha256_file(dataset_file)}
    return Start(folder, cfg.learner, learner_file, dataset_file, hashes)


# ----------------------------------------------------------------------------- learners


def make_stream_learner(cfg: StreamConfig, device: Any) -> Any:
    """A new, unfitted stream learner with the stream's settings (and where it runs)."""
    from torchbc.learners import get_learner

    entry = get_learner(cfg.learner)
    runtime = {"device": str(device), "progress": False}
    accepted = entry.cls().get_params()
    return entry.make(**cfg.learners.params_of(cfg.learner), **{k: v for k, v in runtime.items() if k in accepted})


def learned_bc(est: Any) -> Any:
    """The learner's BC, or None while it has none: unfitted, or weights that are all zero (no distance at all)."""
    from sklearn.exceptions import NotFittedError

    if est is None:
        return None
    w = getattr(est, "weights_", None)
    if w is not None and not bool(np.any(w > 0)):  # e.g. the first individual solved: S equals I
        return None
    try:
        return est.to_bc()
    except NotFittedError:
        return None


def learner_bytes(est: Any, extra: dict) -> np.ndarray:
    """uint8: the learner's safetensors file (`save_learner`: tensors and JSON, never pickle)."""
    from torchbc.learners import save_learner

    if est is None:
        return np.zeros(0, dtype=np.uint8)
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "learner.safetensors")
        save_learner(est, p, extra=extra)
        with open(p, "rb") as f:
            return np.frombuffer(f.read(), dtype=np.uint8).copy()


def learner_from_bytes(blob: np.ndarray, device: Any, what: str) -> Any:
    """The inverse of `learner_bytes` (`load_learner`: every shape checked, no code run); None for no bytes."""
    from torchbc.learners import load_learner

    if blob.size == 0:
        return None
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "learner.safetensors")
        with open(p, "wb") as f:
            f.write(blob.tobytes())
        est = load_learner(p, what=what)
    est.source_file_ = what
    if "device" in est.get_params():
        est.set_params(device=str(device))
    return est


def feed(est: Any, data: Any, epochs: "int | None" = None) -> Any:
    """`partial_fit` the learner on a BehaviourSet's SPIRIT rows (y = 1 for S); `epochs` for this call only."""
    x, y = data.spirit(), data.success.astype(np.int64)
    if epochs is None:
        return est.partial_fit(x, y)
    keep = est.partial_epochs
    est.set_params(partial_epochs=epochs)
    try:
        return est.partial_fit(x, y)
    finally:
        est.set_params(partial_epochs=keep)


def start_learner(cfg: StreamConfig, start: Start, device: Any) -> tuple[Any, dict]:
    """The stream learner started from --bcs: a new learner `partial_fit` on the folder's dataset.npz.

    For I2S and XS this equals the batch fit (design §7.5; a weight off by more
    than rounding means the dataset is not the one the learner was fitted on: an
    error). The autoencoder's first call trains `epochs` epochs (not
    `partial_epochs`), which equals the batch fit exactly when the dataset fits
    the replay buffer; otherwise it is the same data through a reservoir sample.
    Returns the learner and facts about the start (sizes, how close to --bcs).
    """
    from torchbc.learners.dataset import BehaviourSet

    data = BehaviourSet.load(start.dataset_file, what="--bcs dataset")
    if data.n_states != get_domain(cfg.target).n_states:
        raise UsageError(f"--bcs dataset {start.dataset_file!r} is from {data.domain!r}, which has other sensors")
    if data.n_success == 0:
        raise UsageError(f"--bcs dataset {start.dataset_file!r} has no successful behaviour to start from")
    est = make_stream_learner(cfg, device)
    ref = start.learner
    if hasattr(est, "partial_epochs"):
        feed(est, data, epochs=int(est.epochs))
        a = np.concatenate([t.detach().numpy().ravel() for t in est.encoder_.state_dict().values()])
        b = np.concatenate([t.detach().numpy().ravel() for t in ref.encoder_.state_dict().values()])
        diff = float(np.max(np.abs(a - b))) if a.shape == b.shape else None  # another vocabulary
        equal = a.shape == b.shape and bool(np.array_equal(a, b))
    else:
        feed(est, data)
        top = float(np.max(ref.weights_)) if ref.weights_.size else 0.0
        diff = float(np.max(np.abs(est.weights_ - ref.weights_)) / top) if top > 0 else 0.0
        equal = bool(np.array_equal(est.weights_, ref.weights_))
        if diff > 1e-9:
            raise UsageError(
                f"--bcs learner {start.learner_file!r} is not the fit of its folder's dataset.npz (weights differ by "
                f"{diff:.3g} of the largest); allowed: an unedited train.py output folder"
            )
    facts = {
        "path": cfg.bcs,
        "source": start.folder.source,
        "learner_file": start.learner_file,
        "sha256": start.hashes,
        "size_I": data.n_initial,
        "size_S": data.n_success,
        "start_equals_bcs_learner": equal,
        "start_max_difference": diff,
    }
    return est, facts
