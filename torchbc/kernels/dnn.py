"""Whole DNN episodes in one compiled call, in torchbc's own arithmetic (design §3.3, §4.2).

Agent b runs genome b from its start pose for up to `max_steps` steps. Each step computes, for
every target t that can change an action (the outputs, and the live hidden neurons with a path
of nonzero weights to one),

    pre[t] = Σ_s w[t, s]·x_s,   summed in float32 in source order (sensor bits, bias, hidden slots),
                                starting from +0.0, skipping the terms whose w or x is 0

(x_s: the sensor bits and the bias 1, which make w[t, s]·x_s exact, then the previous step's
hidden activations), then `a = first argmax of the outputs' pre` and every kept hidden neuron's
`h = tanh32(pre)`, flushed to 0 when |h| < 1e-20. Skipping a zero term or a neuron that reaches no
output changes at most the sign of a zero, on which no action and no later nonzero value depends.
No product is fused into an add (numba compiles without fastmath), so these are the same floats
on every CPU; `tests/core/test_policy.py` checks them bit for bit against a NumPy reference.

An agent's next steps depend only on its pose and its kept activations, so once both equal what
they were λ steps before, the episode repeats those λ steps to its end: Brent's method (one
snapshot, moved forward at powers of two) finds λ, the rest of the records are copied and the
final pose read from the poses of the cycle (`skip_cycles`; the same episodes either way).

Agents are independent: a call does agents lo .. hi − 1 and holds no GIL, so threads can run
disjoint ranges at once.
"""

from __future__ import annotations

import numpy as np

from torchbc.kernels.base import _jit
from torchbc.kernels.tanh import tanh32

_SLOTS = 512  # an agent's cache of input sums by state (it senses at most max_steps ≤ 403 states)
_SLOT_MASK = _SLOTS - 1
_RING = 4  # periods up to this are found at once (the state compared with the last _RING steps'); a power of 2
FLUSH = np.float32(1e-20)  # |h| below this is flushed to 0 (subnormals are ~100x slower on common CPUs)


def _network_py(w, live, n_in, n_out, keep, win, rn, rsrc, rw, slots, reach, cidx):
    """Agent b's network in compact form, into scratch: keep[:nk] the live hidden slots with a path of
    nonzero weights to an output (slot order); compact target c (< nk: hidden keep[c], then the outputs)
    has input weights win[:, c] (sources 0 .. n_in − 1, the bias last) and rn[c] recurrent inputs
    (compact source rsrc[c, q], weight rw[c, q], in slot order). slots, reach, cidx: scratch of the
    hidden slots' size. Returns nk."""
    hmax = live.shape[0]
    nl = 0
    for j in range(hmax):  # the live slots, in order
        if live[j]:
            slots[nl] = j
            nl += 1
    for q in range(nl):
        j = slots[q]
        reach[j] = False
        for k in range(n_out):
            if w[hmax + k, n_in + j] != 0:
                reach[j] = True
    changed = nl > 0
    while changed:
        changed = False
        for q in range(nl):
            j = slots[q]
            if not reach[j]:
                for r in range(nl):
                    t = slots[r]
                    if reach[t] and w[t, n_in + j] != 0:
                        reach[j] = True
                        changed = True
                        break
    nk = 0
    for q in range(nl):
        j = slots[q]
        if reach[j]:
            keep[nk] = j
            cidx[j] = nk
            nk += 1
    for c in range(nk + n_out):
        row = keep[c] if c < nk else hmax + c - nk
        for i in range(n_in):
            win[i, c] = w[row, i]
        n = 0
        for q in range(nk):
            j = keep[q]
            if w[row, n_in + j] != 0:
                rsrc[c, n] = q
                rw[c, n] = w[row, n_in + j]
                n += 1
        rn[c] = n
    return nk


_network = _jit(_network_py, inline=True)


def _dnn_rollout_py(weight, live, n_sensors, gpose, sense, nxt, skip_cycles, lo, hi, states, actions, final, length):
    """Episodes of agents lo .. hi − 1 (module docstring) into agent-major records: states int32 and
    actions int8 [B, max_steps] (−1 and 3 after the end), final int32 [B] (global pose), length int64
    [B] (steps taken). weight float32 [B, M, N] (targets: hidden slots, then outputs; sources: sensor
    bits, bias, hidden slots), live bool [B, H]; sense / nxt the World's tables; gpose the start poses."""
    hmax = live.shape[1]
    n_in = n_sensors + 1
    n_out = weight.shape[1] - hmax
    max_steps = states.shape[1]
    nt_max = hmax + n_out
    keep = np.empty(hmax, np.int64)
    slots = np.empty(hmax, np.int64)
    reach = np.zeros(hmax, np.bool_)
    cidx = np.empty(hmax, np.int64)
    win = np.empty((n_in, nt_max), np.float32)
    rn = np.empty(nt_max, np.int64)
    rsrc = np.empty((nt_max, hmax), np.int64)
    rw = np.empty((nt_max, hmax), np.float32)
    pre = np.empty(nt_max, np.float32)
    h = np.empty(hmax, np.float32)
    snap = np.empty(hmax, np.float32)
    poses = np.empty(max_steps + 1, np.int64)
    ring = np.empty((_RING, hmax), np.float32)  # the activations of the last _RING steps, by step mod _RING
    bits = np.empty(n_in, np.int64)
    cache_key = np.full(_SLOTS, -1, np.int64)  # (stamp << 20 | state) of each slot's input sums
    cache_row = np.empty((_SLOTS, nt_max), np.float32)
    cache_act = np.empty(_SLOTS, np.int64)  # with no kept hidden neuron: the state's action
    zero = np.float32(0.0)
    for b in range(lo, hi):
        stamp = b - lo  # this agent's entries in the cache; the others' are stale
        nk = _network(weight[b], live[b], n_in, n_out, keep, win, rn, rsrc, rw, slots, reach, cidx)
        nt = nk + n_out
        st, ac = states[b], actions[b]
        for k in range(nk):
            h[k] = zero
            snap[k] = zero
        g = np.int64(gpose[b])
        poses[0] = g
        for k in range(nk):
            ring[0, k] = zero
        snap_g, power, lam = g, 1, 0
        t = 0
        cycled = False
        while t < max_steps:
            s = sense[g]
            if s < 0:  # on the goal: the episode has ended
                break
            key = (stamp << 20) | s
            slot = (s * 40503) & _SLOT_MASK
            while cache_key[slot] != key and cache_key[slot] >> 20 == stamp:  # linear probing
                slot = (slot + 1) & _SLOT_MASK
            row = cache_row[slot]
            if cache_key[slot] != key:  # the first visit of state s: its input sums
                cache_key[slot] = key
                nb = 0
                for i in range(n_sensors):
                    if (s >> i) & 1:
                        bits[nb] = i
                        nb += 1
                bits[nb] = n_sensors  # the bias
                nb += 1
                for c in range(nt):
                    row[c] = zero
                for q in range(nb):  # each target's input sum, source by source (vectorised over targets)
                    wi = win[bits[q]]
                    for c in range(nt):
                        row[c] = row[c] + wi[c]
                if nk == 0:  # a perceptron: the action is the state's alone (the same comparisons)
                    a = 0
                    for k in range(1, n_out):
                        if row[k] > row[a]:
                            a = k
                    cache_act[slot] = a
            if nk == 0:
                a = cache_act[slot]
            else:
                for c in range(nt):
                    acc = row[c]
                    for q in range(rn[c]):
                        acc = acc + rw[c, q] * h[rsrc[c, q]]
                    pre[c] = acc
                a = 0
                best = pre[nk]
                for k in range(1, n_out):
                    if pre[nk + k] > best:
                        best = pre[nk + k]
                        a = k
                for k in range(nk):
                    v = tanh32(pre[k])
                    h[k] = zero if abs(v) < FLUSH else v
            st[t] = s
            ac[t] = a
            g = np.int64(nxt[3 * g + a])
            t += 1
            poses[t] = g
            if skip_cycles:
                lam += 1
                same = g == snap_g
                if same:
                    for k in range(nk):
                        if h[k] != snap[k]:
                            same = False
                            break
                if not same:  # short periods at once: the state of step t against those of steps t - 1 .. t - 4
                    for q in range(1, _RING + 1):
                        if q <= t and poses[t - q] == g:
                            hq = ring[(t - q) & (_RING - 1)]
                            same = True
                            for k in range(nk):
                                if h[k] != hq[k]:
                                    same = False
                                    break
                            if same:
                                lam = q
                                break
                hr = ring[t & (_RING - 1)]
                for k in range(nk):
                    hr[k] = h[k]
                if same:  # the state of step t is that of step t - lam: the rest repeats with period lam
                    for u in range(t, max_steps):
                        st[u] = st[u - lam]
                        ac[u] = ac[u - lam]
                    t0 = t - lam
                    g = poses[t0 + (max_steps - t0) % lam]
                    t = max_steps
                    cycled = True
                    break
                if lam == power:
                    snap_g = g
                    for k in range(nk):
                        snap[k] = h[k]
                    power *= 2
                    lam = 0
        if not cycled:
            for u in range(t, max_steps):
                st[u] = -1
                ac[u] = 3
        final[b] = g
        length[b] = t


dnn_rollout = _jit(_dnn_rollout_py)
