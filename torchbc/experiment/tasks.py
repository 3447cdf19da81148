"""Disjoint task-seed ranges for training and testing (design §8).

A task is (domain, seed); the same pair gives the same maze everywhere. Source
runs of `train.py` draw their tasks from `TRAIN`, `evaluate.py` from `TEST`, and
the ranges never overlap, so no test task can have been seen in training, even
when source and target are the same domain (e.g. complex → complex).
"""

from __future__ import annotations

from dataclasses import dataclass

from torchbc.errors import UsageError


@dataclass(frozen=True)
class SeedRange:
    """Task seeds [start, stop) reserved for one purpose."""

    name: str
    start: int
    stop: int

    def __len__(self) -> int:
        return self.stop - self.start

    def seeds(self, first: int, count: int) -> range:
        """Task seeds `first` .. `first + count - 1` of this range (0-based offsets into it)."""
        if isinstance(first, bool) or not isinstance(first, int) or first < 0:
            raise UsageError(f"first {self.name} task {first!r} is out of range; allowed: 0 to {len(self) - 1}")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise UsageError(f"{self.name} task count {count!r} is out of range; allowed: 1 or more")
        if first + count > len(self):
            raise UsageError(
                f"{self.name} tasks {first} to {first + count - 1} go past the {self.name} range, "
                f"which holds {len(self):,} tasks (offsets 0 to {len(self) - 1})"
            )
        return range(self.start + first, self.start + first + count)


TRAIN = SeedRange("train", 0, 1_000_000)
TEST = SeedRange("test", 1_000_000, 2_000_000)
