"""A run folder (--out): checked, locked, resumed, and the facts its summary records.

Every pipeline (train, evaluate, stream, diagnose, paper, settling) writes into one
folder the same way: the folder is checked and locked (`prepare_out`), its settings
are resolved against a saved config on --resume (`resolve_settings`), and its summary
records the versions and peak memory of the run (`versions`, `peak_rss_mb`).
"""

from __future__ import annotations

import os
import platform
import sys
from typing import Any

import numpy as np
import torch

from torchbc.errors import UsageError
from torchbc.fileio import CONFIG, SUMMARY  # noqa: F401  (the names every run folder uses)

LOCK = ".lock"
_held: dict = {}  # folder -> its open lock file: released when the process ends, however it ends


def prepare_out(path: str, resume: bool, marker: str) -> None:
    """Make sure `path` can take a new run (absent or empty) or, with resume, holds one (has `marker`)."""
    if not path:
        raise UsageError("--out is empty; allowed: a folder path")
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"--out {path!r} is a file; allowed: a folder (created if missing)")
    if resume:
        if not os.path.isfile(os.path.join(path, marker)):
            raise UsageError(f"--resume: {path!r} holds no run to resume (no {marker}); drop --resume to start one")
    elif os.path.isdir(path) and set(os.listdir(path)) - {LOCK}:
        raise UsageError(f"--out {path!r} is not empty; use --resume to continue the run in it, or another folder")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create --out {path!r}: {e.strerror}") from None
    probe = os.path.join(path, ".write-test")
    try:
        with open(probe, "w") as f:
            f.write("")
        os.unlink(probe)
    except OSError as e:
        raise UsageError(f"cannot write in --out {path!r}: {e.strerror}") from None
    _lock(path)
    if resume:
        _remove_stale_temporaries(path)


def _remove_stale_temporaries(path: str) -> None:
    """Temporary files of atomic writes that a killed run left behind (never trusted; just clutter)."""
    for folder, _, files in os.walk(path):
        for name in files:
            if name.startswith(".") and name.endswith(".tmp"):
                try:
                    os.unlink(os.path.join(folder, name))
                except OSError:
                    pass


def _lock(path: str) -> None:
    """Take an exclusive lock on the folder, so two runs never write into one --out at once
    (a folder this process has locked before stays locked by it: a later step may reuse it)."""
    import fcntl

    key = os.path.realpath(path)
    if key in _held:
        return
    f = open(os.path.join(path, LOCK), "a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise UsageError(
            f"--out {path!r} is in use by another torchbc run; wait for it or use another folder"
        ) from None
    _held[key] = f


def release_inherited_locks() -> None:
    """In a worker forked from a command: close its copies of the command's folder locks, so that the
    locks end with the command (the command's own copies keep them held while it runs)."""
    for f in _held.values():
        try:
            f.close()
        except OSError:
            pass
    _held.clear()


def versions() -> dict:
    """The versions a result was made with (summary.json's "versions"). scikit-learn's is read from its
    installed metadata: importing it only for its version would cost a run that never fits a learner ≈ 1 s."""
    from importlib.metadata import version

    from torchbc import __version__

    return {
        "torchbc": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "scikit-learn": version("scikit-learn"),
        "platform": platform.platform(),
    }


def saved_settings(path: str) -> dict:
    """The settings table a run folder was made with: its config.toml, read as the version that wrote it.

    A config without [dnn] was written by torchbc 0.1, before the paper's DNN defaults:
    it means the DNN of then (`LEGACY_DNN`), not today's defaults; a [dnn] without a key
    added later (`ADDED_KEYS`: `hidden_bias`, new in 0.3) means that key's value of then.
    So a resume or an extension of an old folder never mixes two DNNs in one result.
    """
    from torchbc.core.controllers import ADDED_KEYS, LEGACY_DNN
    from torchbc.experiment.config import load_toml

    data = load_toml(path)
    if "dnn" not in data:
        data["dnn"] = dict(LEGACY_DNN)
    elif isinstance(data["dnn"], dict):
        data["dnn"] = {**ADDED_KEYS, **data["dnn"]}
    return data


def resolve_settings(cls: type, args: Any, overrides: dict, not_results: tuple[str, ...], saved_name: str) -> Any:
    """Settings: defaults <- --config <- flags; with --resume the folder's saved settings are the base,
    and only the `not_results` keys may change."""
    from torchbc.experiment.checkpoint import result_settings
    from torchbc.experiment.config import from_dict, load_config

    saved = os.path.join(args.out, saved_name)
    if args.resume and os.path.isfile(saved):
        data = saved_settings(saved)
        old = from_dict(cls, data)
        cfg = load_config(cls, args.config, overrides) if args.config else load_config(cls, None, overrides, data)
        a, b = result_settings(old, not_results), result_settings(cfg, not_results)
        diff = [f"{k} (was {a.get(k)!r}, now {b.get(k)!r})" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        if diff:
            raise UsageError(f"--resume: {args.out!r} was made with other settings: {'; '.join(diff[:3])}")
        return cfg
    return load_config(cls, args.config, overrides)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MB (Linux: ru_maxrss is in KiB)."""
    import resource

    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(kb / (1024 * 1024 if sys.platform == "darwin" else 1024), 1)
