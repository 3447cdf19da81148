"""The table-policy rollout kernel: integer lookups only (DNN episodes are kernels.dnn's)."""

from __future__ import annotations

import numpy as np

from torchbc.kernels.base import _jit

# ---------------------------------------------------------------- table-policy rollout


def _table_rollout_py(sense0, nxt, flat, n_cols, gpose, first_row, max_steps, states, actions, final, block):
    """rollout's table fast path for one chunk (see rollout._run_table): the same episodes, integer lookups only.

    Agent i (table row first_row + i) starts at global pose gpose[i]; at each step its state
    sense0[pose] (0 on the goal) is recorded, the table gives its action, `nxt` its next pose.
    An agent on the goal stays there: its remaining states are 0 and its actions are left as
    they are (rollout's `_episodes` pads both). Agents go in blocks of `block`, step by step
    within a block, so their independent lookups overlap and their records stay in cache.
    """
    b = gpose.shape[0]
    gp = np.empty(block, np.int64)
    live = np.empty(block, np.bool_)
    for lo in range(0, b, block):
        hi = min(b, lo + block)
        for i in range(lo, hi):
            gp[i - lo] = gpose[i]
            live[i - lo] = True
        n_live = hi - lo
        for t in range(max_steps):
            if n_live == 0:
                break
            for i in range(lo, hi):
                if not live[i - lo]:
                    continue
                g = gp[i - lo]
                s = sense0[g]
                states[i, t] = s
                if s == 0:  # on the goal: done
                    live[i - lo] = False
                    n_live -= 1
                    for u in range(t + 1, max_steps):
                        states[i, u] = 0
                    continue
                a = flat[(first_row + i) * n_cols + s]
                actions[i, t] = a
                gp[i - lo] = nxt[3 * g + a]
        for i in range(lo, hi):
            final[i] = gp[i - lo]


table_rollout = _jit(_table_rollout_py)
