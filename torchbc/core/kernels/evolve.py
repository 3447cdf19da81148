"""Mutation of DNN genomes (design §4.4) and the gather of the parents' rows."""

from __future__ import annotations

import numpy as np

from torchbc.core.kernels.base import _jit


def _pick_py(flags, base, k_len, u):
    """`controllers._pick` for one row flags[base : base + k_len]: (index, row has one) from uniform u."""
    row = flags[base : base + k_len]  # a view from 0 (faster loops: no index wraparound)
    count = 0
    for i in range(k_len):
        if row[i]:
            count += 1
    if count == 0:
        return k_len - 1, False  # searchsorted past the end, clamped (unused: ok is False)
    k = np.int32(np.float32(u * np.float32(count)))
    if k > count - 1:
        k = count - 1
    seen = 0
    for i in range(k_len):
        if row[i]:
            if seen == k:
                return i, True
            seen += 1
    return k_len - 1, True  # unreachable


_pick = _jit(_pick_py)


def _perturb_py(weight, mask, uw, g, mn, p_weight, step, limit):
    """`controllers._perturb` for genome g, in place: the i-th connection uses uw[g, :, i]; 0 elsewhere."""
    c_max = uw.shape[2] - 1
    rank = 0
    for c in range(mn):
        if mask[g, c]:
            r = rank if rank < c_max else c_max
            w = weight[g, c]
            if uw[g, 0, r] < p_weight:
                d = np.float32(np.float32(np.float32(np.float32(2.0) * uw[g, 1, r]) - np.float32(1.0)) * step)
                w = np.float32(w + d)
            if w < -limit:
                w = -limit
            if w > limit:
                w = limit
            weight[g, c] = w
            rank += 1
        else:
            weight[g, c] = np.float32(0.0)


_perturb = _jit(_perturb_py)


def _mutate_py(weight, mask, hidden, u, uw, n_sensors, n_actions, probs, step, limit, init, weights_first):
    """`controllers.mutate` in place on copies of the parents (weight [G, M·N], mask [G, M·N], hidden [G, H]).

    probs: float32 [5] = p_weight, p_add_conn, p_del_conn, p_add_node, p_del_node. The same
    float32 operations, in the same order, as the eager mutation (scalars as float32, as torch
    casts them).
    """
    g_n, mn = weight.shape
    h = hidden.shape[1]
    n = n_sensors + 1 + h
    ni = n_sensors + 1
    m = mn // n
    cand = np.empty(mn, np.bool_)
    two = np.float32(2.0)
    one = np.float32(1.0)
    for g in range(g_n):
        if weights_first:
            _perturb(weight, mask, uw, g, mn, probs[0], step, limit)
        # add a connection between existing neurons not yet connected
        for t in range(m):
            t_alive = t >= h or hidden[g, t]
            for s in range(n):
                s_alive = s < ni or hidden[g, s - ni]
                cand[t * n + s] = t_alive and s_alive and not mask[g, t * n + s]
        idx, ok = _pick(cand, 0, mn, u[g, 1])
        if ok and u[g, 0] < probs[1]:
            mask[g, idx] = True
            weight[g, idx] = np.float32(np.float32(np.float32(two * u[g, 2]) - one) * init)
        # remove a connection
        idx, ok = _pick(mask[g], 0, mn, u[g, 4])
        if ok and u[g, 3] < probs[2]:
            mask[g, idx] = False
            weight[g, idx] = np.float32(0.0)
        if h > 0:
            # add a neuron: split a connection src -> tgt into src -> new -> tgt
            idx, ok = _pick(mask[g], 0, mn, u[g, 6])
            slot = -1
            for j in range(h):
                if not hidden[g, j]:
                    slot = j
                    break
            if ok and slot >= 0 and u[g, 5] < probs[3]:
                w = weight[g, idx]
                tgt = idx // n
                src = idx % n
                mask[g, idx] = False
                weight[g, idx] = np.float32(0.0)
                mask[g, slot * n + src] = True
                weight[g, slot * n + src] = w
                mask[g, tgt * n + ni + slot] = True
                weight[g, tgt * n + ni + slot] = w
                hidden[g, slot] = True
            # remove a hidden neuron and every link to or from it
            j, ok = _pick(hidden[g], 0, h, u[g, 8])
            if ok and u[g, 7] < probs[4]:
                hidden[g, j] = False
                for s in range(n):
                    mask[g, j * n + s] = False
                for t in range(m):
                    mask[g, t * n + ni + j] = False
        if weights_first:
            for c in range(mn):
                if mask[g, c]:
                    w = weight[g, c]
                    if w < -limit:
                        w = -limit
                    if w > limit:
                        w = limit
                    weight[g, c] = w
                else:
                    weight[g, c] = np.float32(0.0)
        else:
            _perturb(weight, mask, uw, g, mn, probs[0], step, limit)


mutate = _jit(_mutate_py)


def _gather_genomes_py(weight, mask, hidden, rows, w_out, m_out, h_out):
    """Row i of the outputs = row rows[i] of weight [G, K], mask [G, K], hidden [G, H] (the children's parents)."""
    for i in range(rows.shape[0]):
        r = rows[i]
        for k in range(weight.shape[1]):
            w_out[i, k] = weight[r, k]
            m_out[i, k] = mask[r, k]
        for k in range(hidden.shape[1]):
            h_out[i, k] = hidden[r, k]


gather_genomes = _jit(_gather_genomes_py)
