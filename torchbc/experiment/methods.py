"""The methods of Figure 6, by the names evaluate.py uses, and which source domains serve which target.

A method is a scorer (novelty or fitness search) and, for novelty search, the
BC it uses: a hand-made or generic one from the BC registry, or the BC that a
registered learner learned (`torchbc.learners.LEARNERS`; each learner names its
method). `method_names()` lists them in the paper's order: the baselines, then
one method per registered learner.
"""

from __future__ import annotations

from dataclasses import dataclass

from torchbc.errors import UsageError
from torchbc.learners import LEARNERS
from torchbc.maze.domains import PAPER_SOURCES  # noqa: F401  (which sources serve each target)
from torchbc.registry import Registry


@dataclass(frozen=True)
class MethodEntry:
    """scorer: a registered scorer's name; bc: a registered BC's name; learner: a registered learner's name."""

    name: str
    scorer: str
    bc: "str | None" = None
    learner: "str | None" = None


BASELINES: Registry[MethodEntry] = Registry("method")
"""The methods that need no learned BC (`register_method` adds one)."""


def register_method(entry: MethodEntry, *, replace: bool = False) -> MethodEntry:
    """Add a method that needs no learned BC (a learned BC's method comes with its learner,
    `torchbc.learners.register_learner(..., method=...)`); a taken name is an error unless `replace`."""
    if entry.name in methods() and not (replace and entry.name in BASELINES):
        raise UsageError(f"method {entry.name!r} is already registered" + (" (replace=True replaces it)" * replace))
    return BASELINES.register(entry.name, entry, replace=replace)


def methods() -> Registry[MethodEntry]:
    """Every method: the baselines, then one per registered learner (nothing imported)."""
    every: Registry[MethodEntry] = Registry("method")
    for name, entry in BASELINES.items():
        every.register(name, entry)
    for e in LEARNERS.values():
        every.register(e.method, MethodEntry(e.method, "novelty", learner=e.name))
    return every


for _m in (
    MethodEntry("fitness", "fitness"),
    MethodEntry("ns_xy", "novelty", bc="xy"),
    MethodEntry("ns_action_history", "novelty", bc="action_history"),
    MethodEntry("ns_spirit", "novelty", bc="spirit"),
):
    register_method(_m)


def method_names() -> tuple[str, ...]:
    return methods().names()


def get_method(name: str) -> MethodEntry:
    """The method called `name`; UsageError listing the known ones otherwise."""
    return methods().get(name)
