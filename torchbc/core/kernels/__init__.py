"""Compiled CPU kernels (numba) for the hot loops, exact: the same floats as the torch ops they replace.

A search's time goes to a few loops of small tensor ops (the DNN step: ~17 ops per
simulator step, each over a few thousand values), so most of it is per-op cost and
memory traffic. A kernel does such a loop in one pass. Each one computes the same
IEEE float32 operations, in the same order, as the eager code it replaces, and
calls torch's own function where it cannot reproduce one: a float32 `torch.tanh` is
MKL's vmsTanh (neither libm's nor Sleef's; its floats change with MKL_CBWR), which the
rollout kernel calls inside libtorch (`tanh`: found and checked against torch.tanh once
per process, else the step-by-step path with torch.tanh runs). So search results do
not depend on whether kernels are used (`tests/test_policy.py`, `tests/test_kernels.py`
run both).

Sums of three or more terms are the one place where order matters. `row_sum`
reproduces `torch.sum` over the rows of a contiguous float32 [n, m] tensor (m up to
MAX_ROW = 256, DNNConfig.max_hidden's limit), which ATen computes as four interleaved
partial sums, each a cascade of levels, over single values or, for rows of at least a
vector's width, over vectors whose lanes are added last (SumKernel.cpp). Which width
applies depends on the CPU and the torch build, so it is not assumed: `enabled()`
compares the model with `torch.sum` on random rows of every length 1..MAX_ROW once per
process and uses the kernels only if one width reproduces every sum bit for bit.
`sum64_width()` does the same for the float64 model of the squared norms.

Kernels are used when numba imports, the tensors are on the CPU, the self-check passes
and the environment variable TORCHBC_KERNELS is not "0"; otherwise the eager code runs
(the same results, slower). numba compiles each kernel on first use (a few seconds,
cached on disk next to this file when the folder is writable).

The kernels live in submodules by what they compute (base: the summation model, the
checks and the cache stamp; rollout, structure, tanh, spirit, evolve, novelty, world); this
package names them all. A kernel's cache is stamped with the sources of the whole package
(`base.package_stamp`), as kernels are compiled together with the kernels they call.
"""

from __future__ import annotations

from torchbc.core.kernels.base import (
    MAX_ROW,
    enabled,
    numba,
    row_sum,
    row_sums,
    sum64_width,
    sum_width,
    why_disabled,
)
from torchbc.core.kernels.evolve import gather_genomes, mutate
from torchbc.core.kernels.novelty import (
    GEMM_MIN_COLS,
    GEMM_MIN_ROWS,
    direct_dists,
    fixed_block,
    gemm_block,
    hamming_packed,
    knn,
    pack_symbols,
    sparse_rows,
    sparse_sq_dists,
    sq_norms,
    sqrt_to32,
)
from torchbc.core.kernels.rollout import (
    CYCLE_EVERY,
    dnn_step,
    dnn_world_step,
    dnn_world_steps,
    fill_cycles,
    table_rollout,
)
from torchbc.core.kernels.spirit import spirit
from torchbc.core.kernels.structure import (
    TABLE_MIN,
    dnn_structure,
    dnn_view,
    fill_tables,
    in_order_tables,
    table_row,
)
from torchbc.core.kernels.tanh import tanh_into, vml_tanh
from torchbc.core.kernels.world import maze_complexity, world_tables

__all__ = [
    "CYCLE_EVERY",
    "GEMM_MIN_COLS",
    "GEMM_MIN_ROWS",
    "MAX_ROW",
    "TABLE_MIN",
    "direct_dists",
    "dnn_step",
    "dnn_structure",
    "dnn_view",
    "dnn_world_step",
    "dnn_world_steps",
    "enabled",
    "fill_cycles",
    "fill_tables",
    "fixed_block",
    "gather_genomes",
    "gemm_block",
    "hamming_packed",
    "in_order_tables",
    "knn",
    "maze_complexity",
    "mutate",
    "numba",
    "pack_symbols",
    "row_sum",
    "row_sums",
    "spirit",
    "sparse_rows",
    "sparse_sq_dists",
    "sq_norms",
    "sqrt_to32",
    "sum64_width",
    "sum_width",
    "table_rollout",
    "table_row",
    "tanh_into",
    "vml_tanh",
    "why_disabled",
    "world_tables",
]
