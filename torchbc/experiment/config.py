"""Strict TOML configs loaded into typed dataclasses (used by train.py / evaluate.py).

Experiment settings live in TOML files (configs/*.toml) and are read into
(frozen) dataclasses, so that a misspelt key or a value of the wrong type stops a
run before it starts, with a one-line `UsageError` that names the key by its
dotted path and says what is allowed. Precedence: dataclass defaults <- file <-
command-line overrides.

    cfg = load_config(TrainConfig, "configs/paper.toml", {"search.max_evals": 500, "runs": None})
    print(dump_toml(cfg))   # the settings actually used, as TOML

Field types understood: int, float, str, bool, X | None, tuple[X, ...],
tuple[X, Y], list[X], Literal[...] and nested dataclasses (TOML tables).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import tomllib
import types
from collections.abc import Mapping
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

from torchbc.errors import UsageError

T = TypeVar("T")

_WHAT = {int: "an integer", float: "a number", str: "a string", bool: "a boolean (true or false)"}


def _join(where: str, key: Any) -> str:
    return f"{where}.{key}" if where else str(key)


def _got(value: Any) -> str:
    """`value` for an error message: its repr (one line, shortened) and its type."""
    text = repr(value).replace("\n", " ")
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{text} ({type(value).__name__})"


def _wrong(key: str, what: str, value: Any) -> UsageError:
    return UsageError(f"config key {key!r} must be {what}, got {_got(value)}")


def _init_fields(cls: type) -> dict[str, dataclasses.Field]:
    """The fields a config sets: init fields not marked `metadata={"config": False}` (e.g. set by the domain)."""
    return {f.name: f for f in dataclasses.fields(cls) if f.init and f.metadata.get("config", True)}


def _custom_table(tp: Any) -> bool:
    """A class that reads its own table (`from_config(data, where)` / `to_config()`), e.g. registry-keyed settings."""
    return isinstance(tp, type) and hasattr(tp, "from_config") and hasattr(tp, "to_config")


def _dataclass_in(tp: Any) -> type | None:
    """The dataclass that annotation `tp` names (directly or as `X | None`), else None."""
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return tp
    if get_origin(tp) in (Union, types.UnionType):
        arms = [a for a in get_args(tp) if a is not type(None)]
        if len(arms) == 1:
            return _dataclass_in(arms[0])
    return None


def convert(tp: Any, value: Any, key: str) -> Any:
    """Check `value` against annotation `tp` and return it in the annotated form (`key` names it in errors)."""
    if tp is Any:
        return value
    if _custom_table(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise _wrong(key, "a table", value)
        return tp.from_config(value, key)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise _wrong(key, "a table", value)
        return from_dict(tp, value, key)
    origin, args = get_origin(tp), get_args(tp)
    if origin is Literal:
        for allowed in args:  # compare types too, so that True is not taken for 1
            if type(value) is type(allowed) and value == allowed:
                return allowed
        raise _wrong(key, "one of " + ", ".join(map(repr, args)), value)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        arms = [a for a in args if a is not type(None)]
        if len(arms) == 1:
            return convert(arms[0], value, key)
        for arm in arms:
            try:
                return convert(arm, value, key)
            except UsageError:
                pass
        raise _wrong(key, " or ".join(_WHAT.get(a, str(a)) for a in arms), value)
    if tp in (list, tuple) or origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise _wrong(key, "a list", value)
        container = origin or tp
        if container is tuple and args and args[-1] is not Ellipsis:  # fixed length
            if len(value) != len(args):
                raise _wrong(key, f"a list of {len(args)} items", value)
            items = [convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value))]
        else:
            item = args[0] if args else Any
            items = [convert(item, v, f"{key}[{i}]") for i, v in enumerate(value)]
        return container(items)
    if tp not in _WHAT:
        raise TypeError(f"config key {key!r}: unsupported field type {tp!r}")
    if tp is bool or tp is str:
        if isinstance(value, tp):
            return value
    elif isinstance(value, (int, float) if tp is float else int) and not isinstance(value, bool):
        try:
            return tp(value)
        except OverflowError:
            raise _wrong(key, "a number in floating-point range", value) from None
    raise _wrong(key, _WHAT[tp], value)


def from_dict(cls: type[T], data: Mapping[str, Any], where: str = "") -> T:
    """Build dataclass `cls` from `data`, checking every value against its annotation.

    Unknown keys and values of the wrong type are `UsageError`s naming the key by
    its dotted path (prefixed with `where`); missing keys take the field's
    default. A `UsageError` from `cls.__post_init__` propagates unchanged.
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"{cls!r} is not a dataclass")
    if not isinstance(data, Mapping):
        if where:
            raise _wrong(where, "a table", data)
        raise UsageError(f"config must be a table, got {_got(data)}")
    fields = _init_fields(cls)
    for key in data:
        if key not in fields:
            allowed = ", ".join(sorted(fields)) or "(none)"
            raise UsageError(f"unknown key {_join(where, key)!r} in config; allowed: {allowed}")
    hints = get_type_hints(cls)  # resolves `from __future__ import annotations` strings
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = convert(hints[name], data[name], _join(where, name))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise UsageError(f"missing config key {_join(where, name)!r}; it has no default")
    return cls(**kwargs)


def _plain(value: Any) -> Any:
    if _custom_table(type(value)):
        return _plain(value.to_config())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {name: _plain(getattr(value, name)) for name in _init_fields(type(value))}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value


def to_dict(obj: Any) -> dict[str, Any]:
    """The inverse of `from_dict`: nested dicts of plain values, tuples as lists (JSON-friendly)."""
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)) and not _custom_table(type(obj)):
        raise TypeError(f"to_dict needs a dataclass instance, got {type(obj).__name__}")
    return _plain(obj)


def load_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Read a TOML file; a missing, unreadable or malformed file is a `UsageError`."""
    name = os.fsdecode(path)
    if os.path.isdir(name):
        raise UsageError(f"config file {name!r} is a directory, not a TOML file")
    try:
        with open(name, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise UsageError(f"config file {name!r} not found") from None
    except OSError as e:
        raise UsageError(f"cannot read config file {name!r}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise UsageError(f"config file {name!r} is not valid TOML: not UTF-8 text (byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"config file {name!r} is not valid TOML: {' '.join(str(e).split())}") from None


def _merge(old: Any, new: Any) -> Any:
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        return {**old, **{k: _merge(old.get(k), v) for k, v in new.items()}}
    return new


def load_config(
    cls: type[T],
    path: str | os.PathLike | None = None,
    overrides: Mapping[str, Any] | None = None,
    base: Mapping[str, Any] | None = None,
) -> T:
    """Build `cls` from its defaults, then the TOML file at `path` (or the table `base`), then `overrides`.

    `overrides` maps dotted keys ("search.max_evals") to values; None values are
    skipped, so argparse options left at a default of None do not override.
    """
    data = load_toml(path) if path is not None else dict(base or {})
    for dotted, value in (overrides or {}).items():
        if value is None:
            continue
        parts, section, table = dotted.split("."), cls, data
        for i, part in enumerate(parts):
            fields = _init_fields(section)
            if part not in fields:
                allowed = ", ".join(sorted(fields)) or "(none)"
                raise UsageError(f"unknown key {dotted!r} in overrides; allowed: {allowed}")
            if i == len(parts) - 1:
                break
            hint = get_type_hints(section)[part]
            sub = _dataclass_in(hint)
            if sub is None and _custom_table(hint):  # its own from_config checks the keys below it
                inner = table.get(part)
                if inner is not None and not isinstance(inner, Mapping):
                    raise _wrong(part, "a table", inner)
                table[part] = dict(inner or {})
                table = table[part]
                for deeper in parts[i + 1 : -1]:
                    table = table.setdefault(deeper, {})
                break
            if sub is None:
                raise UsageError(f"unknown key {dotted!r} in overrides; {'.'.join(parts[: i + 1])!r} is not a table")
            inner = table.get(part)
            if inner is not None and not isinstance(inner, Mapping):
                raise _wrong(".".join(parts[: i + 1]), "a table", inner)
            table[part] = dict(inner or {})
            section, table = sub, table[part]
        table[parts[-1]] = _merge(table.get(parts[-1]), value)
    try:
        return from_dict(cls, data)
    except UsageError as e:
        if path is None or "config" in str(e):  # key and type errors already say where they are
            raise
        try:  # is the file wrong on its own? then say which file
            from_dict(cls, load_toml(path))
        except UsageError:
            raise UsageError(f"config {os.fspath(path)!r}: {e}") from None
        raise


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_value(key)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(float(value))  # shortest repr that reads back exactly; inf and nan are TOML too
    if isinstance(value, str):  # TOML basic strings take JSON's escapes; DEL must be escaped too
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list):
        return "[" + ", ".join(map(_toml_value, value)) + "]"
    if isinstance(value, Mapping):
        pairs = (f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items() if v is not None)
        return "{" + ", ".join(pairs) + "}"
    raise TypeError(f"cannot write {value!r} ({type(value).__name__}) as TOML")


def _toml_table(table: Mapping[str, Any], path: list[str], lines: list[str]) -> None:
    if path:
        lines += [""] if lines else []
        lines.append(f"[{'.'.join(path)}]")
    lines += [
        f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items() if v is not None and not isinstance(v, Mapping)
    ]
    for k, v in table.items():
        if isinstance(v, Mapping):
            _toml_table(v, path + [_toml_key(k)], lines)


def dump_toml(obj: Any) -> str:
    """`obj` (a dataclass config) as TOML text that `from_dict` reads back equal.

    Scalars come first, then one `[section]` per nested dataclass (`[a.b]` deeper
    down). None values are left out, so they read back as the field's default.
    """
    lines: list[str] = []
    _toml_table(to_dict(obj), [], lines)
    return "\n".join(lines) + "\n" if lines else ""
