"""Every random number torchbc draws comes from here.

Two kinds, both explicit (no global random state is ever touched):

- Maze generation must give the same maze for the same (domain, seed) everywhere,
  so it uses its own small counter-based generator (SplitMix64) keyed by a stable
  hash, instead of a library stream whose algorithm may change between releases.
- Each search run owns a `torch.Generator` seeded from (experiment seed, task
  seed), and every generation draws the same shapes from it in the same order
  (design §5), so a run's random numbers never depend on how many other runs
  share its batch, on their order, or on the device: draws are made on the CPU
  and moved to the compute device.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

from torchbc.core import kernels

MASK64 = (1 << 64) - 1
_GAMMA = 0x9E3779B97F4A7C15
_M1 = 0xBF58476D1CE4E5B9
_M2 = 0x94D049BB133111EB


def stable_key(*parts: object) -> int:
    """A 64-bit key from the text of `parts`; the same parts give the same key everywhere."""
    text = "\x1f".join(str(p) for p in parts).encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "little")


def mix64(z: int) -> int:
    """SplitMix64's finaliser: a bijective scramble of a 64-bit integer."""
    z = ((z ^ (z >> 30)) * _M1) & MASK64
    z = ((z ^ (z >> 27)) * _M2) & MASK64
    return z ^ (z >> 31)


class SplitMix64:
    """A tiny sequential generator: `state += gamma; out = mix64(state)`."""

    def __init__(self, key: int) -> None:
        self.state = key & MASK64

    def next_u64(self) -> int:
        self.state = (self.state + _GAMMA) & MASK64
        return mix64(self.state)

    def below(self, n: int) -> int:
        """A uniform integer in [0, n), without modulo bias."""
        if n <= 0:
            raise ValueError(f"below() needs n > 0, got {n}")
        limit = (1 << 64) - ((1 << 64) % n)
        while True:
            r = self.next_u64()
            if r < limit:
                return r % n

    def coin(self) -> bool:
        return bool(self.next_u64() >> 63)


def hash_cells(key: int, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """A uniform 64-bit hash of each cell (x, y) under `key`, vectorised.

    Used for forest trees, so that whether a cell holds a tree depends only on
    (task key, x, y): any window of the infinite forest can be materialised and
    always agrees with any other window.
    """
    with np.errstate(over="ignore"):
        x = (xs.astype(np.int64) + (1 << 31)).astype(np.uint64)
        y = (ys.astype(np.int64) + (1 << 31)).astype(np.uint64)
        z = np.uint64(key) ^ ((x << np.uint64(32)) | y)
        for _ in range(2):
            z = z + np.uint64(_GAMMA)
            z = (z ^ (z >> np.uint64(30))) * np.uint64(_M1)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(_M2)
            z = z ^ (z >> np.uint64(31))
    return z


def bernoulli_cells(key: int, xs: np.ndarray, ys: np.ndarray, p: float) -> np.ndarray:
    """True where hash_cells(key, x, y) falls below p·2⁶⁴: an exact Bernoulli(p) field."""
    if p <= 0.0:
        return np.zeros(np.broadcast(xs, ys).shape, dtype=bool)
    if p >= 1.0:
        return np.ones(np.broadcast(xs, ys).shape, dtype=bool)
    threshold = np.uint64(min(int(p * (1 << 64)), MASK64))
    return hash_cells(key, xs, ys) < threshold


# ----------------------------------------------------------------- search streams


def run_seed(seed: int, run_id: int) -> int:
    """The 63-bit generator seed of run `run_id` in an experiment seeded by `seed`."""
    return stable_key("torchbc-run-v1", seed, run_id) >> 1


class _Stream:
    """A run's `torch.Generator().manual_seed(seed)` stream as the compiled kernels draw it (kernels.mt_rand):
    the mt19937 state and its (left, next) position, so that a run's uniforms are torch.rand's, bit for bit."""

    __slots__ = ("state", "pos")

    def __init__(self, seed: int) -> None:
        self.state = np.empty(kernels.MT_N, np.uint32)
        self.pos = np.empty(2, np.int64)
        kernels.mt_init(seed & 0xFFFFFFFF, self.state, self.pos)


class RunRandom:
    """One generator per run; `rand(*shape)` gives float32 [R, *shape] uniforms in [0, 1).

    Each run's stream is torch's CPU generator seeded with its seed. With the compiled kernels it is
    drawn by `kernels.mt_rand` (the same numbers, about 3× faster than torch.rand), else by torch.
    """

    def __init__(self, seeds: "list[int]", device: "str | torch.device" = "cpu") -> None:
        compiled = kernels.enabled()
        self.generators: list = [_Stream(s) if compiled else torch.Generator().manual_seed(s) for s in seeds]
        self.device = torch.device(device)

    def __len__(self) -> int:
        return len(self.generators)

    def rand(self, *shape: int) -> torch.Tensor:
        out = torch.empty((len(self.generators), *shape))
        flat = out.view(len(self.generators), -1).numpy()
        for i, g in enumerate(self.generators):  # each run's draws straight into its row (no stack copy)
            if isinstance(g, _Stream):
                kernels.mt_rand(g.state, g.pos, flat[i])
            else:
                torch.rand(shape, generator=g, out=out[i])
        return out.to(self.device)

    def subset(self, keep: "list[int]") -> "RunRandom":
        """The streams of runs `keep` (they continue where they are)."""
        new = RunRandom([], self.device)
        new.generators = [self.generators[i] for i in keep]
        return new
