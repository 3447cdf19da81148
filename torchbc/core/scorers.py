"""How a search scores its population: novelty, fitness or nothing (random search), by name.

A scorer turns one generation's fitness and BC features into the scores that
selection ranks (higher is better). Scorers are looked up by the names the
search and the configs use (`SCORERS`, `get_scorer`); a new one is a subclass
registered with `register_scorer`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import torch

from torchbc.core.novelty import Archive
from torchbc.registry import Registry


class Scorer(ABC):
    """Scores of a generation, `[R, P]`; higher is selected first.

    Class attributes:
        name: the registry key.
        needs_bc: the scorer reads BC features (the search is told them).
        fresh_population: every generation is a new random population instead of
            the mutated children of the best (the random-search control).
    """

    name: ClassVar[str]
    needs_bc: ClassVar[bool] = False
    fresh_population: ClassVar[bool] = False

    @abstractmethod
    def score(
        self, fitness: torch.Tensor, features: "torch.Tensor | None", archive: "Archive | None", distance: Any, k: int
    ) -> torch.Tensor:
        """float32 [R, P] from fitness [R, P] and features [R, P, D] (None unless `needs_bc`).

        archive: the runs' novelty archives as they stand before this generation
        joins them; distance: the BC's pairwise distance; k: neighbours.
        """


SCORERS: Registry[type[Scorer]] = Registry("search method")


def register_scorer(cls: "type[Scorer] | None" = None, *, replace: bool = False) -> Any:
    """Class decorator: add a scorer to `SCORERS` under `cls.name` (a taken name is an error unless
    `replace`: `@register_scorer(replace=True)`)."""
    if cls is None:
        return lambda c: register_scorer(c, replace=replace)
    SCORERS.register(cls.name, cls, replace=replace)
    return cls


def get_scorer(name: "str | Scorer") -> Scorer:
    """The registered scorer called `name` (a Scorer is returned as is); UsageError for unknown names."""
    if isinstance(name, Scorer):
        return name
    return SCORERS.get(name)()


@register_scorer
class NoveltyScorer(Scorer):
    """Mean distance to the k nearest neighbours among the population and the run's archive (design §5.2)."""

    name = "novelty"
    needs_bc = True

    def score(self, fitness, features, archive, distance, k):
        return archive.novelty(features, k, distance)


@register_scorer
class FitnessScorer(Scorer):
    """Objective search: minus the distance from the final cell to the goal."""

    name = "fitness"

    def score(self, fitness, features, archive, distance, k):
        return fitness


@register_scorer
class RandomScorer(Scorer):
    """The control: no score at all, and a fresh random population every generation."""

    name = "random"
    fresh_population = True

    def score(self, fitness, features, archive, distance, k):
        return torch.zeros_like(fitness)
