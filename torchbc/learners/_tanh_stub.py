"""A stand-in for `torchbc.core.kernels.tanh.tanh32` until the lead's kernel lands (issue 29).

TODO(issue 29): delete this module and import `tanh32` from `torchbc.core.kernels.tanh` in
`torchbc.learners.mlp_kernels` (one import line). This stub rounds numba's float64 tanh (the C
library's) to float32, which is not yet the contract's own function.
"""

from __future__ import annotations

import numpy as np

from torchbc.core.kernels.base import _jit


def _tanh32_py(x):
    """float32 tanh of a float32, through float64."""
    return np.float32(np.tanh(np.float64(x)))


tanh32 = _jit(_tanh32_py, inline=True)
