"""Moving an experiment folder: the learned-BC paths its evaluations recorded follow it.

An evaluation records the BC folders it read (`bcs` in config.toml, in summary.json's settings
and methods, and the sha256 of each BC file by path), and a resume or an extension checks them.
After `mv runs/paper results/paper` those paths name the old place; `relocate` rewrites every
path under OLD to the same path under NEW in the folder's config.toml and summary.json files and
recomputes each evaluation's `result_hash`, so `--resume` and `paper run` go on in the new place.
Results, datasets and BC files are not touched. A folder with an unfinished step (a checkpoint,
whose hash covers the paths) is refused: finish or remove that step first.
"""

from __future__ import annotations

import json
import os
from typing import Any

from torchbc.errors import UsageError
from torchbc.experiment.checkpoint import CHECKPOINT
from torchbc.fileio import CONFIG, SUMMARY, write_atomic, write_json

SKIP = {"tb"}  # TensorBoard folders: rebuilt on resume, they record no path that is checked


def _moved(value: str, old: str, new: str) -> str:
    if value == old:
        return new
    return new + value[len(old) :] if value.startswith(old + "/") else value


def _rewrite(obj: Any, old: str, new: str) -> Any:
    """`obj` (parsed JSON) with every string, keys too, under `old` moved under `new`."""
    if isinstance(obj, str):
        return _moved(obj, old, new)
    if isinstance(obj, list):
        return [_rewrite(v, old, new) for v in obj]
    if isinstance(obj, dict):
        return {_moved(k, old, new): _rewrite(v, old, new) for k, v in obj.items()}
    return obj


def _files(root: str, name: str) -> list[str]:
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d not in SKIP)
        if name in filenames:
            out.append(os.path.join(dirpath, name))
    return out


def relocate(root: str, old: str, new: str) -> list[str]:
    """Rewrite the paths under `old` to `new` in every config.toml and summary.json below `root`;
    the files changed, in walk order."""
    from torchbc.experiment import evaluate
    from torchbc.experiment.config import from_dict
    from torchbc.experiment.runfolder import saved_settings
    from torchbc.experiment.settings import EvalConfig

    if not os.path.isdir(root):
        raise UsageError(f"{root!r} is not a folder; allowed: an experiment folder (e.g. results/paper)")
    old, new = os.path.normpath(old), os.path.normpath(new)
    if unfinished := _files(root, CHECKPOINT):
        raise UsageError(f"{unfinished[0]!r}: an unfinished step (its checkpoint covers the paths); finish it first")
    changed = []
    for path in _files(root, CONFIG):
        with open(path, encoding="utf-8") as f:
            text = f.read()
        moved = text.replace(f'"{old}"', f'"{new}"').replace(f'"{old}/', f'"{new}/')
        if moved != text:
            write_atomic(path, lambda f, moved=moved: f.write(moved))
            changed.append(path)
    for path in _files(root, SUMMARY):
        with open(path, encoding="utf-8") as f:
            s = json.load(f)
        moved = _rewrite(s, old, new)
        config = os.path.join(os.path.dirname(path), CONFIG)
        if isinstance(moved, dict) and moved.get("format") == "torchbc.evaluate" and os.path.isfile(config):
            cfg = from_dict(EvalConfig, saved_settings(config))  # as a resume reads it (an old folder's DNN)
            moved["result_hash"] = evaluate.result_hash(cfg)  # it covers the BC paths
        if moved != s:
            write_json(path, moved)
            changed.append(path)
    return changed
