"""One registry idiom for everything looked up by name: domains, BCs, scorers, learners, methods.

A `Registry` maps the names the command lines and configs use to entries:

    BCS = Registry("BC")
    BCS.register("xy", xy_bc)                     # an error if "xy" is taken, unless replace=True
    BCS.register("mine", "mypackage.bcs:my_bc")   # lazy: imported when first asked for
    BCS.get("xy"); BCS.names(); "xy" in BCS

An unknown name is a `UsageError` that lists the known ones. A lazy entry ("module:attribute")
is imported the first time it is read (`get`, `values`, `items`), so registering costs nothing
until the entry is used; `names()` never imports. A Registry is also a read-only mapping, so
`dict(REGISTRY)`, `REGISTRY[name]` and iteration work as on a dict.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Generic, TypeVar

from torchbc.errors import UsageError

T = TypeVar("T")


def load_reference(target: str) -> Any:
    """The object a "module:attribute" reference names, imported now."""
    return _Lazy(target).load()


class _Lazy:
    """An entry not imported yet: "module:attribute"."""

    __slots__ = ("target",)

    def __init__(self, target: str) -> None:
        module, sep, attr = target.partition(":")
        if not sep or not module or not attr:
            raise UsageError(f"lazy registry entry {target!r} is not 'module:attribute'")
        self.target = target

    def load(self) -> Any:
        module, _, attr = self.target.partition(":")
        obj: Any = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj


class Registry(Mapping[str, T], Generic[T]):
    """Named entries of one kind (`what` names the kind in errors: "domain", "BC", ...).

    check: called on each entry when it is registered (eager entries) or first loaded (lazy
    ones); raise to refuse it.
    """

    def __init__(self, what: str, check: "Callable[[str, Any], None] | None" = None) -> None:
        self.what = what
        self._check = check
        self._entries: dict[str, Any] = {}

    def register(self, name: str, entry: "T | str", *, replace: bool = False, lazy: bool = False) -> "T | str":
        """Add `entry` under `name` and return it. `lazy`: `entry` is "module:attribute", imported when
        first read. A name already taken is a UsageError unless `replace`."""
        if not isinstance(name, str) or not name:
            raise UsageError(f"a {self.what} name must be a non-empty string, got {name!r}")
        if name in self._entries and not replace:
            raise UsageError(f"{self.what} {name!r} is already registered (replace=True replaces it)")
        if lazy:
            if not isinstance(entry, str):
                raise UsageError(f"lazy {self.what} {name!r} must be given as 'module:attribute', got {entry!r}")
            self._entries[name] = _Lazy(entry)
        else:
            if self._check is not None:
                self._check(name, entry)
            self._entries[name] = entry
        return entry

    def pop(self, name: str, default: Any = None) -> Any:
        """Remove `name` and return its entry (tests and plugins that registered it), or `default`."""
        entry = self._entries.pop(name, default)
        return entry.target if isinstance(entry, _Lazy) else entry

    def get(self, name: str, default: Any = ...) -> T:  # type: ignore[override]
        """The entry called `name` (imported now if lazy); an unknown name is a UsageError listing the known
        ones (or `default`, if given)."""
        if name not in self._entries:
            if default is not ...:
                return default
            known = ", ".join(self._entries) or "(none)"
            raise UsageError(f"unknown {self.what} {name!r}; known: {known}")
        entry = self._entries[name]
        if isinstance(entry, _Lazy):
            try:
                entry = entry.load()
            except (ImportError, AttributeError) as e:
                raise UsageError(f"{self.what} {name!r} ({entry.target}) cannot be loaded: {e}") from None
            if self._check is not None:
                self._check(name, entry)
            self._entries[name] = entry
        return entry

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order (nothing is imported)."""
        return tuple(self._entries)

    def __getitem__(self, name: str) -> T:
        if name not in self._entries:
            raise KeyError(name)
        return self.get(name)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(tuple(self._entries))

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.what!r}: {', '.join(self._entries)})"
