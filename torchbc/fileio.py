"""Files on disk: atomic writes, and loaders that never run code from a file.

Every result file is written to a temporary name in its folder and renamed into
place, so a crash or a full disk never leaves a half-written file. Learned state
is stored as NumPy `.npz` (loaded with `allow_pickle=False`) or safetensors, so
loading a file from somebody else can at worst fail with a clear error.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import IO, Any

import numpy as np

from torchbc.errors import UsageError

CONFIG = "config.toml"
"""The settings a run folder was made with (the first file a pipeline writes)."""
SUMMARY = "summary.json"
"""A finished run folder's summary (the last file a pipeline writes)."""


def write_atomic(
    path: "str | os.PathLike", write: Callable[[IO], None], binary: bool = False, what: str = "--out"
) -> None:
    """Call `write(f)` on a temporary file next to `path`, then move it onto `path`.

    On any failure the temporary file is removed and `path` is left as it was;
    OS errors become a UsageError that names the path (`what` names its flag).
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    except OSError as e:
        raise UsageError(f"cannot write {what} {path!r}: {e.strerror}") from None
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8", "newline": "\n"})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise UsageError(f"cannot write {what} {path!r}: {e.strerror or e}") from None
        raise


def write_json(path: "str | os.PathLike", obj: Any, what: str = "--out") -> None:
    """Pretty JSON (sorted keys are not forced: the caller's order is the reader's order)."""
    write_atomic(path, lambda f: f.write(json.dumps(obj, indent=2) + "\n"), what=what)


def write_csv(
    path: "str | os.PathLike", header: Sequence[str], rows: Iterable[Sequence[Any]], what: str = "--out"
) -> None:
    def write(f: IO) -> None:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)

    write_atomic(path, write, what=what)


def read_csv(path: "str | os.PathLike", header: Sequence[str], what: str) -> list[dict[str, str]]:
    """Rows of a CSV written by `write_csv`; UsageError if missing or with another header."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8", newline="") as f:
            r = csv.reader(f)
            head = next(r, None)
            rows = list(r)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise UsageError(f"cannot read {what} {path!r}: {getattr(e, 'strerror', None) or e}") from None
    if head != list(header):
        raise UsageError(f"{what} {path!r} has columns {head}; expected {list(header)}")
    if any(len(row) != len(header) for row in rows):
        raise UsageError(f"{what} {path!r} has a row with the wrong number of columns (truncated?)")
    return [dict(zip(header, row)) for row in rows]


def save_npz(path: "str | os.PathLike", arrays: Mapping[str, np.ndarray], what: str = "--out") -> None:
    """Arrays (numeric or fixed-width unicode, never object) to an uncompressed `.npz`, atomically."""
    for k, a in arrays.items():
        if np.asarray(a).dtype == object:
            raise TypeError(f"array {k!r} has dtype object, which would need pickle")

    def write(f: IO) -> None:
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        f.write(buf.getvalue())

    write_atomic(path, write, binary=True, what=what)


def load_npz(path: "str | os.PathLike", what: str) -> dict[str, np.ndarray]:
    """All arrays of an `.npz` file, read without pickle; UsageError if it is missing, truncated or not an npz."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise UsageError(f"{what} {path!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # a damaged zip can fail in many ways inside zipfile/zlib/numpy; all mean "unreadable"
        why = (str(e).splitlines() or [""])[0][:200]
        raise UsageError(f"{what} {path!r} is not a readable .npz file ({type(e).__name__}: {why})") from None


def meta_string(arrays: Mapping[str, np.ndarray], key: str, path: str, what: str) -> str:
    """A 0-d unicode entry of an npz (how we store names and JSON headers)."""
    a = arrays.get(key)
    if a is None or a.ndim != 0 or a.dtype.kind != "U":
        raise UsageError(f"{what} {path!r} lacks its {key!r} entry; is it a torchbc file?")
    return str(a)


def check_format(header: Any, fmt: str, version: int, path: str, what: str, kind: str) -> None:
    """A file's header names format `fmt` at `version`, or a UsageError says what is wrong with `path`.

    kind: what such a file is, for the message ("a torchbc learned BC").
    """
    if not isinstance(header, Mapping) or header.get("format") != fmt:
        raise UsageError(f"{what} {path!r} is not {kind}")
    if header.get("version") != version:
        raise UsageError(f"{what} {path!r} has format version {header.get('version')!r}; this torchbc reads {version}")
