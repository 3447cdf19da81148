"""A run folder (--out): the one protocol every pipeline (train, evaluate, stream, diagnose, and the
paper and settling experiments through them) writes its folder by.

1. settings: defaults <- --config <- flags, or on --resume the folder's saved ones, of which only
   the settings that do not affect results may change (`resolve_settings`);
2. the folder: new or empty, or with --resume one holding a run, or with --overwrite one that
   looks like a torchbc run folder (config.toml or summary.json), whose contents are then
   deleted; checked writable and locked against a second run (`prepare_out`);
3. config.toml first (`write_config`), then the pipeline's checkpoints (`torchbc.experiment.checkpoint`)
   as it goes;
4. summary.json last (its presence marks a finished run; it records `versions` and `peak_rss_mb`),
   then `finish`: the lock is released and its file removed, so no `.lock` stays in a finished folder.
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


_OVERWRITE: set = set()  # folders whose command asked for --overwrite (`resolve_settings`), for `prepare_out`


def looks_like_run_folder(path: str) -> bool:
    """Whether `path` holds a torchbc run (its config.toml or summary.json): what --overwrite may delete."""
    return any(os.path.isfile(os.path.join(path, name)) for name in (CONFIG, SUMMARY))


def check_overwrite(path: str, resume: bool = False) -> None:
    """UsageError unless --overwrite may delete what `path` holds (nothing, or a torchbc run folder)."""
    if resume:
        raise UsageError("give --resume (continue the run in --out) or --overwrite (start it again), not both")
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"--out {path!r} is a file; allowed: a folder (created if missing)")
    if os.path.isdir(path) and set(os.listdir(path)) - {LOCK} and not looks_like_run_folder(path):
        raise UsageError(
            f"--overwrite: {path!r} does not look like a torchbc run folder (no {CONFIG} or {SUMMARY}), so "
            "nothing in it is deleted; use another --out"
        )


def request_overwrite(path: str, resume: bool = False) -> None:
    """Check --overwrite of `path` now (before anything runs) and let `prepare_out` delete its contents later."""
    check_overwrite(path, resume)
    _OVERWRITE.add(os.path.realpath(path))


def _clear(path: str) -> None:
    """Delete everything in `path` but the lock this process holds on it."""
    import shutil

    for name in os.listdir(path):
        p = os.path.join(path, name)
        if name == LOCK:
            continue
        try:
            if os.path.isdir(p) and not os.path.islink(p):
                shutil.rmtree(p)
            else:
                os.unlink(p)
        except OSError as e:
            raise UsageError(f"--overwrite: cannot delete {p!r}: {e.strerror}") from None


def prepare_out(path: str, resume: bool, marker: str, overwrite: bool = False) -> None:
    """Make sure `path` can take a new run (absent or empty) or, with resume, holds one (has `marker`);
    with `overwrite` (or `request_overwrite`), a torchbc run folder's contents are deleted first, under the lock.
    """
    if not path:
        raise UsageError("--out is empty; allowed: a folder path")
    overwrite = overwrite or os.path.realpath(path) in _OVERWRITE
    if overwrite:
        check_overwrite(path, resume)
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"--out {path!r} is a file; allowed: a folder (created if missing)")
    if resume:
        if not os.path.isfile(os.path.join(path, marker)):
            raise UsageError(f"--resume: {path!r} holds no run to resume (no {marker}); drop --resume to start one")
    elif not overwrite and os.path.isdir(path) and set(os.listdir(path)) - {LOCK}:
        raise UsageError(
            f"--out {path!r} is not empty; use --resume to continue the run in it, --overwrite to start it again, "
            "or another folder"
        )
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
    if overwrite:
        _clear(path)
        _OVERWRITE.discard(os.path.realpath(path))
    if resume:
        _remove_stale_temporaries(path)


def write_config(path: str, cfg: Any) -> None:
    """config.toml: the settings the run in `path` is made with (written first; rewritten on a resume that
    extends the run)."""
    from torchbc.experiment.config import dump_toml
    from torchbc.fileio import write_atomic

    write_atomic(os.path.join(path, CONFIG), lambda f: f.write(dump_toml(cfg)))


def finish(path: str) -> None:
    """The run in `path` is finished (its summary written): release its lock and remove the lock file."""
    f = _held.pop(os.path.realpath(path), None)
    if f is None:
        return
    try:
        os.unlink(os.path.join(path, LOCK))
    except OSError:
        pass
    f.close()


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
    and only the `not_results` keys may change. With --overwrite (`args.overwrite`), the folder is checked
    now and its contents deleted when the pipeline takes it (`prepare_out`)."""
    from torchbc.experiment.checkpoint import result_settings
    from torchbc.experiment.config import from_dict, load_config

    if getattr(args, "overwrite", False):
        request_overwrite(args.out, args.resume)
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
