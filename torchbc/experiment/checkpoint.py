"""Checkpoints and resume: the one implementation that train.py and evaluate.py share.

A run folder's progress is `checkpoint.npz`: a JSON header (format, version,
which command wrote it, the hash of the settings that determine its results)
and NumPy arrays, written atomically after every finished batch and read back
without pickle. A resume takes it only if it was written by the same command
with the same result-determining settings; anything else (another command,
other settings, another format version, a damaged file) is a one-line
`UsageError` and nothing in the folder is touched.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from torchbc.errors import UsageError
from torchbc.experiment.settings import RunSettings
from torchbc.fileio import load_npz, meta_string, save_npz
from torchbc.setting import added_later

CHECKPOINT = "checkpoint.npz"
FORMAT = "torchbc.checkpoint"
FORMAT_VERSION = 2


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flatten(v, prefix + k + ".") if isinstance(v, Mapping) else {prefix + k: v})
    return out


# Settings added after checkpoints were first written, with the value that gives the results of the versions
# before them: left out of the hash at that value, so that those checkpoints still resume.
ADDED_LATER = added_later(RunSettings)  # the fields' `before` values: {"dnn.hidden_bias": False}


def result_settings(cfg: Any, not_results: tuple[str, ...]) -> dict:
    """The settings that determine a run's results, flattened to dotted keys: all but `not_results` (scheduling)
    and the later-added ones at their earlier behaviour (ADDED_LATER)."""
    from torchbc.experiment.config import to_dict

    return {
        k: v
        for k, v in _flatten(to_dict(cfg)).items()
        if k not in not_results
        and not any(k.startswith(n + ".") for n in not_results)
        and not (k in ADDED_LATER and ADDED_LATER[k] == v)
    }


def result_hash(cfg: Any, not_results: tuple[str, ...]) -> str:
    """sha256 of `result_settings`: what a checkpoint must match to be resumed."""
    return hashlib.sha256(json.dumps(result_settings(cfg, not_results), sort_keys=True).encode()).hexdigest()


class Checkpoint:
    """The checkpoint file at `path` (a run folder's CHECKPOINT), written by `command` for settings hashed to `hash`."""

    def __init__(self, path: str, command: str, hash: str) -> None:
        self.path = os.fspath(path)
        self.command = command
        self.hash = hash

    def exists(self) -> bool:
        return os.path.isfile(self.path)

    def save(self, header: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
        """Write `header` (JSON-able facts) and `arrays` atomically, replacing the previous checkpoint."""
        head = {"format": FORMAT, "version": FORMAT_VERSION, "command": self.command, "hash": self.hash, **header}
        save_npz(self.path, {"header": np.array(json.dumps(head)), **arrays})

    def load(self, arrays: Mapping[str, str]) -> tuple[dict, dict[str, np.ndarray]]:
        """(header, arrays) of the checkpoint, checked.

        arrays: each array it must hold, with its dtype kind ("i", "b", "U", ...).
        """
        try:
            z = load_npz(self.path, "checkpoint")
        except UsageError as e:
            raise UsageError(f"{e}; start again in another --out") from None
        try:
            header = json.loads(meta_string(z, "header", self.path, "checkpoint"))
        except json.JSONDecodeError:
            raise self.damaged("broken header") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise UsageError(f"checkpoint {self.path!r} is not a torchbc checkpoint; start again in another --out")
        if header.get("version") != FORMAT_VERSION:
            raise UsageError(
                f"checkpoint {self.path!r} has format version {header.get('version')!r}; "
                f"this torchbc reads {FORMAT_VERSION}"
            )
        if header.get("command") != self.command or header.get("hash") != self.hash:
            raise UsageError(f"checkpoint {self.path!r} belongs to other settings; start again in another --out")
        for name, kind in arrays.items():
            if name not in z or z[name].dtype.kind != kind:
                raise self.damaged(f"no valid {name!r} array")
        return header, z

    def damaged(self, why: str) -> UsageError:
        """The error for a checkpoint whose contents do not hold together."""
        return UsageError(f"checkpoint {self.path!r} is damaged ({why}); start again in another --out")

    def remove(self) -> None:
        try:
            os.unlink(self.path)
        except OSError:
            pass
