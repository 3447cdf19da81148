"""A plain reading of the per-run uniforms (torchbc.rng, design §5.4): the oracle for RunRandom in the tests.

Written from the definition, independently of the kernel: run r's i-th uniform
(i = 0, 1, 2, ... over everything the run draws, in draw order) is
`(mix64((key + (i + 1)·GAMMA) mod 2⁶⁴) >> 40) / 2²⁴` with SplitMix64's finaliser
`mix64`. `uniforms_py` does it on Python ints (the definition itself);
`uniforms_np` the same with NumPy uint64 arrays (fast enough for whole searches,
and checked against `uniforms_py` in tests/foundation/test_rng.py).
"""

from __future__ import annotations

import numpy as np
import torch

MASK = (1 << 64) - 1
GAMMA = 0x9E3779B97F4A7C15
M1, M2 = 0xBF58476D1CE4E5B9, 0x94D049BB133111EB


def mix64_py(z: int) -> int:
    z = ((z ^ (z >> 30)) * M1) & MASK
    z = ((z ^ (z >> 27)) * M2) & MASK
    return z ^ (z >> 31)


def uniforms_py(key: int, start: int, n: int) -> "list[float]":
    """Values start .. start + n − 1 of the stream keyed by `key`, as Python floats."""
    return [(mix64_py((key + (i + 1) * GAMMA) & MASK) >> 40) / 2**24 for i in range(start, start + n)]


def uniforms_np(key: int, start: int, n: int) -> np.ndarray:
    """The same values as `uniforms_py`, float32 [n], computed with NumPy uint64 arithmetic."""
    with np.errstate(over="ignore"):
        i = np.arange(start + 1, start + n + 1, dtype=np.uint64)
        z = np.uint64(key & MASK) + i * np.uint64(GAMMA)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(M1)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(M2)
        z = z ^ (z >> np.uint64(31))
    return ((z >> np.uint64(40)).astype(np.float64) / 2**24).astype(np.float32)


class ReferenceStream:
    """One run's stream drawn shape by shape, as RunRandom draws each of its rows."""

    def __init__(self, key: int) -> None:
        self.key, self.position = key & MASK, 0

    def rand(self, *shape: int) -> torch.Tensor:
        n = int(np.prod(shape, dtype=np.int64))
        out = uniforms_np(self.key, self.position, n)
        self.position += n
        return torch.from_numpy(out).reshape(shape)
