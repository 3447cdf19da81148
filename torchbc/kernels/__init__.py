"""Compiled CPU kernels (numba): every float operation that can change a result, in an order of our own.

A search's time goes to a few loops (a DNN episode, SPIRIT features, distances, kNN novelty,
mutation); each runs as one compiled pass here. Each kernel's docstring states the order of its
float operations: sums are sequential in index order unless it says otherwise, tanh is
`tanh32` (a fixed formula of + − × ÷), numba compiles without fastmath (so no fused
multiply-adds), and nothing calls BLAS, MKL or libm. The results are therefore the same bits on
every x86-64 CPU, thread count and batch composition (design §3.3, §11).

numba compiles each kernel on first use (a few seconds) and caches it on disk, stamped with the
sources of this whole package (`base.package_stamp`), since kernels compile in the kernels they
call. Submodules by what they compute: base (numba, the stamp), dnn, rollout (table policies),
tanh, spirit, evolve, novelty, world.
"""

from __future__ import annotations

from torchbc.kernels.base import enabled, numba, require, why_disabled
from torchbc.kernels.dnn import dnn_rollout
from torchbc.kernels.evolve import gather_genomes, mutate
from torchbc.kernels.novelty import (
    direct_dists,
    hamming_packed,
    knn,
    pack_symbols,
    sparse_dists,
    sparse_rows,
)
from torchbc.kernels.rollout import table_rollout
from torchbc.kernels.spirit import spirit
from torchbc.kernels.tanh import tanh32, tanh_into
from torchbc.kernels.world import maze_complexity, world_tables

__all__ = [
    "direct_dists",
    "dnn_rollout",
    "enabled",
    "gather_genomes",
    "hamming_packed",
    "knn",
    "maze_complexity",
    "mutate",
    "numba",
    "pack_symbols",
    "require",
    "sparse_dists",
    "sparse_rows",
    "spirit",
    "table_rollout",
    "tanh32",
    "tanh_into",
    "why_disabled",
    "world_tables",
]
