"""The methods of Figure 6, by the names evaluate.py uses, and which source domains serve which target.

A method is a scorer (novelty or fitness search) and, for novelty search, the
BC it uses: a hand-made or generic one from the BC registry, or the BC that a
registered learner learned (`torchbc.learners.LEARNERS`; each learner names its
method). `method_names()` lists them in the paper's order: the baselines, then
one method per registered learner.
"""

from __future__ import annotations

from dataclasses import dataclass

from torchbc.errors import check_choice
from torchbc.learners import LEARNERS


@dataclass(frozen=True)
class MethodEntry:
    """scorer: a registered scorer's name; bc: a registered BC's name; learner: a registered learner's name."""

    name: str
    scorer: str
    bc: "str | None" = None
    learner: "str | None" = None


BASELINES: dict[str, MethodEntry] = {
    m.name: m
    for m in (
        MethodEntry("fitness", "fitness"),
        MethodEntry("ns_xy", "novelty", bc="xy"),
        MethodEntry("ns_action_history", "novelty", bc="action_history"),
        MethodEntry("ns_spirit", "novelty", bc="spirit"),
    )
}
"""The methods that need no learned BC."""


def methods() -> dict[str, MethodEntry]:
    """Every method: the baselines, then one per registered learner."""
    learned = {e.method: MethodEntry(e.method, "novelty", learner=e.name) for e in LEARNERS.values()}
    return {**BASELINES, **learned}


def method_names() -> tuple[str, ...]:
    return tuple(methods())


def get_method(name: str) -> MethodEntry:
    """The method called `name`; UsageError listing the known ones otherwise."""
    every = methods()
    return every[check_choice("method", name, tuple(every))]


PAPER_SOURCES = {
    "simple": ("complex",),
    "complex": ("complex",),
    "simple_open": ("complex",),
    "complex_open": ("complex",),
    "simple_open_forest": ("simple_forest", "simple_open_forest"),
    "complex_open_forest": ("simple_forest", "simple_open_forest"),
}
"""Which source domains' learned BCs the paper used on each target (design §8)."""
