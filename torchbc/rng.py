"""Every random number torchbc draws comes from here.

Two kinds, both explicit (no global random state is ever touched), both from
SplitMix64 (`mix64`), a small counter-based generator of our own, so that no
library's stream (whose algorithm may change between releases) decides a result:

- Maze generation must give the same maze for the same (domain, seed) everywhere,
  so it uses a sequential SplitMix64 keyed by a stable hash.
- Each search run r draws from its own stream with key `run_seed(seed, task_seed)`:
  its i-th uniform (i = 0, 1, 2, ... over everything the run ever draws, in draw
  order) is `(mix64(key + (i + 1)·GAMMA mod 2⁶⁴) >> 40) · 2⁻²⁴`, 24 bits, exact
  in float32, in [0, 1). Every generation draws the same shapes in the same order
  (design §5.4), so a run's random numbers never depend on how many other runs
  share its batch, on their order, or on the device: draws are made on the CPU
  (by a numba kernel, integer arithmetic only) and moved to the compute device.
"""

from __future__ import annotations

import hashlib

import numba
import numpy as np
import torch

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


_U_GAMMA, _U_M1, _U_M2 = np.uint64(_GAMMA), np.uint64(_M1), np.uint64(_M2)
_S30, _S27, _S31, _S40 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(40)
_U_ONE = np.uint64(1)
_SCALE = np.float32(2.0**-24)


@numba.njit(cache=True, nogil=True)
def _fill_uniforms(keys, counts, rows, out):  # pragma: no cover - compiled; its Python twin is tested too
    """out[j, t] = stream rows[j]'s next uniforms, t ascending; advances counts[rows[j]] by out.shape[1].

    keys: uint64, counts: int64 (the values each stream has drawn), rows: int64 [R'], out: float32 [R', n].
    Integer arithmetic (uint64, wrapping mod 2⁶⁴) and one exact scaling: the same bits on every CPU.
    The inner loop has no dependence between values, so LLVM vectorises it.
    """
    n = out.shape[1]
    for j in range(rows.shape[0]):
        r = rows[j]
        first = keys[r] + (np.uint64(counts[r]) + _U_ONE) * _U_GAMMA  # the counter of value 0 of this draw
        dst = out[j]
        for t in range(n):
            z = first + np.uint64(t) * _U_GAMMA
            z = (z ^ (z >> _S30)) * _U_M1
            z = (z ^ (z >> _S27)) * _U_M2
            z = z ^ (z >> _S31)
            # 24 bits: exact as an int32, whose conversion to float32 and scaling by 2⁻²⁴ are exact
            dst[t] = np.float32(np.int32(z >> _S40)) * _SCALE
        counts[r] += n


class RunRandom:
    """One counter-based stream per run; `rand(*shape)` gives float32 [R, *shape] uniforms in [0, 1).

    Run r's stream is keyed by its seed (`run_seed(seed, task_seed)`, reduced mod 2⁶⁴); its i-th value is
    `(mix64(key + (i + 1)·GAMMA) >> 40) · 2⁻²⁴` (module docstring). The state of a stream is its key and
    how many values it has drawn, so a draw of any shape depends only on those two numbers: drawing n1
    values and then n2 gives the same numbers as drawing n1 + n2 at once.

    `subset(keep)` shares the state with `self` (drawing from it advances the same streams, as search.ask
    relies on); `extend(other)` appends `other`'s streams at their current positions.
    """

    def __init__(self, seeds: "list[int]", device: "str | torch.device" = "cpu") -> None:
        self._keys = np.array([int(s) & MASK64 for s in seeds], dtype=np.uint64)
        self._counts = np.zeros(len(self._keys), dtype=np.int64)
        self._rows = np.arange(len(self._keys), dtype=np.int64)
        self.device = torch.device(device)

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def positions(self) -> "list[int]":
        """How many values each run's stream has drawn so far, in batch order."""
        return self._counts[self._rows].tolist()

    def rand(self, *shape: int) -> torch.Tensor:
        n_runs, n = len(self._rows), int(np.prod(shape, dtype=np.int64))
        out = torch.empty((n_runs, *shape))
        if n_runs and n:  # each run's draws straight into its row (no stack copy)
            _fill_uniforms(self._keys, self._counts, self._rows, out.view(n_runs, n).numpy())
        return out.to(self.device)

    def subset(self, keep: "list[int]") -> "RunRandom":
        """The streams of runs `keep`, shared with `self` (they continue where they are, in both)."""
        new = RunRandom([], self.device)
        new._keys, new._counts = self._keys, self._counts
        new._rows = self._rows[np.asarray(keep, dtype=np.int64)]
        return new

    def extend(self, other: "RunRandom") -> None:
        """Append the streams of `other` at their current positions (copied: use `self` from now on).

        A subset of `self` taken before no longer shares its state afterwards.
        """
        self._keys = np.concatenate([self._keys[self._rows], other._keys[other._rows]])
        self._counts = np.concatenate([self._counts[self._rows], other._counts[other._rows]])
        self._rows = np.arange(len(self._keys), dtype=np.int64)
