"""Settings declared once: a settings dataclass's field says what it means and whether it affects results.

    @dataclass(frozen=True)
    class MyConfig:
        tasks: int = setting(100, help="test tasks", results=False)

- `help`: what the setting means; a command line's flag for it takes this as its help
  (`setting_help`, used by `torchbc.cli.common.add_setting`), with the default appended.
- `results=False`: the setting never changes a result (scheduling, how much of a run is done,
  what is only reported), so a `--resume` may change it and the checkpoint's hash leaves it out
  (`not_results`). A subclass that means it otherwise declares the field again.
- `before=V`: the setting was added after run folders were first written, and V is the value
  that gives the results of the versions before it (`added_later`: left out of the hash at V).
- `not_results=f`: for a field holding a table of its own (the learners'), f() names the keys
  under it that never change a result.

Nested settings dataclasses (`search`, `dnn`, ...) are walked, so the keys are dotted
("search.max_evals").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, get_type_hints

_MISSING: Any = dataclasses.MISSING


def setting(
    default: Any = _MISSING,
    *,
    default_factory: Any = _MISSING,
    help: str = "",
    results: bool = True,
    before: Any = _MISSING,
    not_results: "Callable[[], tuple[str, ...]] | None" = None,
) -> Any:
    """A dataclass field with the setting's help text and whether (or which of its keys) it affects results."""
    md: dict[str, Any] = {"help": help, "results": results}
    if before is not _MISSING:
        md["before"] = before
    if not_results is not None:
        md["not_results"] = not_results
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=md)
    return dataclasses.field(default=default, metadata=md)


def _fields(cls: type) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls) if f.init}


def _sub(cls: type, name: str) -> "type | None":
    tp = get_type_hints(cls).get(name)
    return tp if isinstance(tp, type) and dataclasses.is_dataclass(tp) else None


def field_of(cls: type, key: str) -> dataclasses.Field:
    """The field of dotted settings key `key` (KeyError if there is none)."""
    tp: Any = cls
    f = None
    for part in key.split("."):
        if not (isinstance(tp, type) and dataclasses.is_dataclass(tp)) or part not in _fields(tp):
            raise KeyError(key)
        f = _fields(tp)[part]
        tp = _sub(tp, part)
    assert f is not None
    return f


def setting_help(cls: type, key: str) -> str:
    """The help text declared for settings key `key` of `cls` ('' if none)."""
    return field_of(cls, key).metadata.get("help", "")


def default_of(cls: type, key: str) -> Any:
    """The default of settings key `key` of `cls`, as a fresh `cls()` would have it (_MISSING if it has none
    that can be read without building the settings: a table whose factory is its own class is walked by type)."""
    tp: Any = cls
    obj: Any = None  # an instance once a factory built one
    parts = key.split(".")
    for i, part in enumerate(parts):
        if obj is not None:
            obj = getattr(obj, part)
            continue
        f = _fields(tp)[part]
        last = i == len(parts) - 1
        if f.default is not _MISSING:
            obj = f.default
        elif f.default_factory is not _MISSING and (last or f.default_factory is not _sub(tp, part)):
            obj = f.default_factory()
        elif last:
            return _MISSING
        tp = _sub(tp, part)
    return obj


def flag_help(cls: type, key: str) -> str:
    """A command-line flag's help for settings key `key` of `cls`: the declared help and the default."""
    text = setting_help(cls, key)
    if not text:
        raise KeyError(f"settings key {key!r} of {cls.__name__} declares no help")
    d = default_of(cls, key)
    if d is _MISSING or "(default" in text:
        return text
    if isinstance(d, bool):
        shown = "on" if d else "off"
    elif isinstance(d, int):
        shown = f"{d:,}"
    elif isinstance(d, float):
        shown = f"{d:g}"
    elif isinstance(d, (tuple, list)):
        shown = " ".join(map(str, d)) if d else "none"
    else:
        shown = str(d) if d != "" else "none"
    return f"{text} (default {shown})"


def not_results(cls: type, prefix: str = "") -> tuple[str, ...]:
    """The dotted keys of `cls` declared not to affect results (`results=False`, and a table's `not_results`)."""
    out: list[str] = []
    for name, f in _fields(cls).items():
        key = prefix + name
        if not f.metadata.get("results", True):
            out.append(key)
            continue
        if "not_results" in f.metadata:
            out += [f"{key}.{k}" for k in f.metadata["not_results"]()]
        sub = _sub(cls, name)
        if sub is not None:
            out += not_results(sub, key + ".")
    return tuple(out)


def added_later(cls: type, prefix: str = "") -> dict[str, Any]:
    """{dotted key: the value that means what a folder written before the key existed was made with}."""
    out: dict[str, Any] = {}
    for name, f in _fields(cls).items():
        if "before" in f.metadata:
            out[prefix + name] = f.metadata["before"]
        sub = _sub(cls, name)
        if sub is not None:
            out.update(added_later(sub, prefix + name + "."))
    return out
