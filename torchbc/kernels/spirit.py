"""The SPIRIT features of a batch of episodes (design §6.4)."""

from __future__ import annotations

import numpy as np

from torchbc.kernels.base import _jit


def _spirit_py(states, actions, p, lut, out, touched):
    """SPIRIT deviations (see torchbc.core.bcs.SpiritBC.features) into `out` (zeros, [B, max_local * 3]).

    states int32 [B, S] (-1: no step), actions int8 [B, S]; episode e belongs to run
    e // p, whose local index of state s is lut[run, s] (-1: its task cannot produce s).
    The same float32 operations as `_spirit_counts` then `_deviation`: integer visit
    counts, then count · (1 / visits) − 1/3 for each visited state. Returns the first
    episode that visited a state its task cannot produce (or no state at all: >= n_states), or -1.
    """
    third = np.float32(1.0 / 3.0)
    one = np.float32(1.0)
    for e in range(states.shape[0]):
        run = e // p
        nt = 0
        for t in range(states.shape[1]):
            s = states[e, t]
            if s < 0:
                continue
            if s >= lut.shape[1]:
                return e
            loc = lut[run, s]
            if loc < 0:
                return e
            a = actions[e, t]
            if a >= 3:
                continue
            if a < 0:
                a = 0
            base = loc * 3
            if out[e, base] == 0 and out[e, base + 1] == 0 and out[e, base + 2] == 0:
                touched[nt] = base
                nt += 1
            out[e, base + a] += one
        for i in range(nt):
            base = touched[i]
            visits = np.float32(np.float32(out[e, base] + out[e, base + 1]) + out[e, base + 2])
            inv = np.float32(one / visits)
            for k in range(3):
                out[e, base + k] = np.float32(np.float32(out[e, base + k] * inv) - third)
    return -1


spirit = _jit(_spirit_py)
