"""Rollout kernels: the DNN step, the whole fused rollout step of a DNN policy, table-policy rollouts."""

from __future__ import annotations

import numpy as np

from torchbc.core.kernels.base import _jit, row_sum
from torchbc.core.kernels.structure import table_row
from torchbc.core.kernels.tanh import vms_tanh


def _lazy_row_py(e, state, lc, off_i, tab, lazy):
    """The step's read of lut entry e (an agent at lut offset off_i in `state`, -1 on the goal, local state
    lc) found its table row not filled yet: fill it (structure.table_row) and mark e. lazy: DNNPolicy's
    (see structure.fill_tables); the state of local index lc is t_states[meta[u, 3] + lc] (for -1: the
    state whose row the lut gives the goal)."""
    ready, meta, w_t, t_states, stride = lazy
    u = (off_i - 1) // stride
    sv = state if state >= 0 else t_states[meta[u, 3] + lc]
    table_row(tab, meta[u, 0] + lc * meta[u, 1], meta[u, 1], meta[u, 2], sv, w_t)
    ready[e] = 1


_lazy_row = _jit(_lazy_row_py)


def _dnn_core_py(
    states, off, lut, tab, lazy, tbase, row_pos, row_cols, nh, n, na,
    radd, src, w2, rows3, src3, w3, hmax, width, h, shrink, loc, pre, r, prod, out,
):  # fmt: skip
    """One DNN step for n agents (see torchbc.core.policy): pre-activations into `pre`, actions into `out`.

    `h` holds the previous step's tanh values, flushed here on reading (|a| <= shrink -> 0).
    States must be in -1 .. n_states - 1 (the caller checks; see DNNPolicy._kernel_step).
    lazy: the tables' rows still to be filled, filled here when first read (`_lazy_row`).
    """
    ready = lazy[0]
    for i in range(n):
        e = off[i] + states[i]
        loc[i] = lut[e]
        if ready[e] == 0:
            _lazy_row(e, states[i], loc[i], off[i], tab, lazy)
    for j in range(tbase.shape[0]):
        pre[j] = tab[tbase[j] + loc[row_pos[j]] * row_cols[j]]
    nrr = radd.shape[0]
    for i in range(nrr):
        a = h[src[i]]
        if abs(a) <= shrink:
            a = np.float32(0.0)
        b = h[src[nrr + i]]
        if abs(b) <= shrink:
            b = np.float32(0.0)
        r[i] = np.float32(np.float32(a * w2[0, i]) + np.float32(b * w2[1, i]))
    for j in range(rows3.shape[0]):
        for k in range(hmax):
            a = h[src3[j * hmax + k]]
            if abs(a) <= shrink:
                a = np.float32(0.0)
            prod[k] = np.float32(w3[j, k] * a)
        r[rows3[j]] = row_sum(prod, 0, hmax, width)
    for i in range(nrr):
        pre[radd[i]] = np.float32(pre[radd[i]] + r[i])
    for i in range(n):
        best = pre[nh + i]
        k = 0
        for c in range(1, na):
            v = pre[nh + c * n + i]
            if v > best:
                k = c
                best = v
        out[i] = k


_dnn_core = _jit(_dnn_core_py)


dnn_step = _dnn_core  # DNNPolicy's step for given states


CYCLE_EVERY = 4  # steps between cycle tests (snapshots are taken at them too, so periods are multiples)


def _in_cycle_py(i, t, gp, h, shrink, hstart, done, snap_p, snap_t, power, snap_h, period):
    """Brent's cycle test for agent i at the start of step t (not on the goal): whether its state, its
    pose and its flushed hidden activations (everything its next steps depend on), equals the state
    snapshot taken at step snap_t[i]. Then its episode repeats with period t - snap_t[i] from there on:
    it is marked done (period[i] set, snap_t[i] = t). Else the snapshot moves to this step when
    t - snap_t[i] reaches power[i], which then doubles (snap_t[i] < 0: none taken yet)."""
    lo, hi = hstart[i], hstart[i + 1]
    if snap_t[i] >= 0 and gp[i] == snap_p[i]:
        same = True
        for q in range(lo, hi):
            a = h[q]
            if abs(a) <= shrink:
                a = np.float32(0.0)
            if a != snap_h[q]:  # flushed values: never -0.0, never NaN (DNNPolicy's bound)
                same = False
                break
        if same:
            period[i] = t - snap_t[i]
            snap_t[i] = t
            done[i] = 1
            return
    if snap_t[i] < 0 or t - snap_t[i] == power[i]:
        if snap_t[i] >= 0:
            power[i] *= 2
        snap_t[i] = t
        snap_p[i] = gp[i]
        for q in range(lo, hi):
            a = h[q]
            if abs(a) <= shrink:
                a = np.float32(0.0)
            snap_h[q] = a


_in_cycle = _jit(_in_cycle_py, inline=True)


def _dnn_world_step_py(
    sense, nxt, gp, agents, rec_s, rec_a, t, states, acts,
    hstart, done, snap_p, snap_t, power, snap_h, period,
    off, lut, tab, lazy, tbase, row_pos, row_cols, nh, n, na,
    radd, src, w2, rows3, src3, w3, hmax, width, h, shrink, loc, pre, r, prod,
):  # fmt: skip
    """A whole simulator step with the DNN (rollout's generic step): sense, act, record, move, in place.

    gp: int32 [n] the agents' global poses (updated); agents: their batch rows in the
    records rec_s / rec_a ([steps / k, B, k], step t at [t // k, row, t % k]).
    Cycles (done.size == n; size 0: not tracked): an agent whose state repeats (_in_cycle) is done,
    neither recorded nor moved from then on; `fill_cycles` writes the rest of its episode. hstart
    [n + 1]: the range of each agent's hidden rows (in h); snap_*, power, period: _in_cycle's.
    """
    k = rec_s.shape[2]
    for i in range(n):
        states[i] = sense[gp[i]]
    if done.shape[0] == n and t % CYCLE_EVERY == 0:
        for i in range(n):
            if done[i] == 0 and states[i] >= 0:
                ts = snap_t[i]
                if ts < 0 or gp[i] == snap_p[i] or t - ts == power[i]:  # else _in_cycle would do nothing
                    _in_cycle(i, t, gp, h, shrink, hstart, done, snap_p, snap_t, power, snap_h, period)
    _dnn_core(
        states, off, lut, tab, lazy, tbase, row_pos, row_cols, nh, n, na,
        radd, src, w2, rows3, src3, w3, hmax, width, h, shrink, loc, pre, r, prod, acts,
    )  # fmt: skip
    ka = rec_a.shape[2]
    # this step's record slices, taken once: indexing rec_s[t // k, row, t % k] in the loop divided
    # by k for every agent (measured: 26 -> 20 ns an agent-step without the DNN's own work)
    rs = rec_s[t // k, :, t % k]
    ra = rec_a[t // ka, :, t % ka]
    tracked = done.shape[0] == n
    for i in range(n):
        if tracked and done[i] != 0:
            continue
        row = agents[i]
        rs[row] = states[i]
        ra[row] = acts[i]
        gp[i] = nxt[3 * gp[i] + acts[i]]


dnn_world_step = _jit(_dnn_world_step_py)


def _dnn_world_steps_py(
    sense, nxt, gp, agents, rec_s, rec_a, t0, t1, states, acts,
    hstart, done, snap_p, snap_t, power, snap_h, period,
    off, lut, tab, lazy, tbase, row_pos, row_cols, nh, n, na,
    radd, src, w2, rows3, src3, w3, hmax, width, h, shrink, loc, pre, r, prod,
):  # fmt: skip
    """Steps t0 .. t1 - 1 of `dnn_world_step`, each followed by the hidden activations' tanh
    (h[:nh] = tanh(pre[:nh]) by torch.tanh's own function, kernels.tanh): one call for a stretch
    of steps. Only where kernels.vml_tanh() holds."""
    for t in range(t0, t1):
        dnn_world_step(
            sense, nxt, gp, agents, rec_s, rec_a, t, states, acts,
            hstart, done, snap_p, snap_t, power, snap_h, period,
            off, lut, tab, lazy, tbase, row_pos, row_cols, nh, n, na,
            radd, src, w2, rows3, src3, w3, hmax, width, h, shrink, loc, pre, r, prod,
        )  # fmt: skip
        if nh:
            vms_tanh(pre, h, nh)


dnn_world_steps = _jit(_dnn_world_steps_py)


def _fill_cycles_py(states, actions, rows, t_at, period, pose, nxt, final):
    """The rest of the episodes of agents found in a cycle (dnn_world_step), in agent-major records
    states, actions [B, steps]: agent j (row rows[j]) was at step t_at[j] in the state it had period[j]
    steps before, at pose pose[j], so its steps t_at[j] .. steps - 1 repeat the period before, and its
    final pose is where those actions, replayed from pose[j] to the last step, lead (final[row])."""
    n_steps = states.shape[1]
    for j in range(rows.shape[0]):
        row, t, lam = rows[j], t_at[j], period[j]
        s, a = states[row], actions[row]
        for u in range(t, n_steps):
            s[u] = s[u - lam]
            a[u] = a[u - lam]
        t0 = t - lam  # p(t0) = pose[j]; p(t0 + m·lam + q) = p(t0 + q)
        g = pose[j]
        for q in range((n_steps - t0) % lam):
            g = nxt[3 * g + a[t0 + q]]
        final[row] = g


fill_cycles = _jit(_fill_cycles_py)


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
