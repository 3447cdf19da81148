"""The per-run uniforms: torch's CPU mt19937 and float32 uniform_ (design §5.4)."""

from __future__ import annotations

import numpy as np

from torchbc.core.kernels.base import _jit

# ---------------------------------------------------------------- per-run uniforms (torch's CPU mt19937)

MT_N, MT_M = 624, 397


def _mt_init_py(seed, state, pos):
    """The state torch.Generator().manual_seed(seed) gives its mt19937 (ATen's at::mt19937): the low 32 bits
    of the seed, then Knuth's recurrence; pos = (left, next) = (1, 0)."""
    state[0] = np.uint32(seed & 0xFFFFFFFF)
    for j in range(1, MT_N):
        prev = np.uint64(state[j - 1])
        state[j] = np.uint32((np.uint64(1812433253) * (prev ^ (prev >> np.uint64(30))) + np.uint64(j)) & 0xFFFFFFFF)
    pos[0] = 1
    pos[1] = 0


mt_init = _jit(_mt_init_py)


def _mt_twist_py(u, v):
    y = (u & np.uint32(0x80000000)) | (v & np.uint32(0x7FFFFFFF))
    # the matrix's XOR where v is odd, without a branch, so that the state loops vectorize
    return (y >> np.uint32(1)) ^ (np.uint32(0x9908B0DF) * (v & np.uint32(1)))


_mt_twist = _jit(_mt_twist_py)


def _mt_rand_py(state, pos, out):
    """out[:] = what torch.rand(out.shape[0], generator=g) draws from g's mt19937 (state, pos), advancing it:
    each value is the next tempered 32-bit output's low 24 bits / 2**24 (ATen's uniform_real for float32,
    one output per value in order). The state is regenerated every 624 outputs, as at::mt19937 does."""
    left = pos[0]
    nxt = pos[1]
    scale = np.float32(1.0 / 16777216.0)
    n = out.shape[0]
    i = 0
    while i < n:
        if left == 1:  # at::mt19937::next_state
            for k in range(MT_N - MT_M):
                state[k] = state[k + MT_M] ^ _mt_twist(state[k], state[k + 1])
            for k in range(MT_N - MT_M, MT_N - 1):
                state[k] = state[k + MT_M - MT_N] ^ _mt_twist(state[k], state[k + 1])
            state[MT_N - 1] = state[MT_M - 1] ^ _mt_twist(state[MT_N - 1], state[0])
            left = MT_N + 1
            nxt = 0
        k = min(left - 1, n - i)
        src = state[nxt : nxt + k]  # views from 0: the loop below then vectorizes (measured 1.4 -> 0.5 ns/value)
        dst = out[i : i + k]
        for t in range(k):
            y = src[t]
            y ^= y >> np.uint32(11)
            y ^= (y << np.uint32(7)) & np.uint32(0x9D2C5680)
            y ^= (y << np.uint32(15)) & np.uint32(0xEFC60000)
            y ^= y >> np.uint32(18)
            # 24 bits: exact as a signed int, whose conversion to float32 is one vector instruction
            dst[t] = np.float32(np.int32(y & np.uint32(0xFFFFFF))) * scale
        left -= k
        nxt += k
        i += k
    pos[0] = left
    pos[1] = nxt


mt_rand = _jit(_mt_rand_py)
