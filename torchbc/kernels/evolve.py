"""Mutation of DNN genomes (design §4.4) and the gather of the parents' rows."""

from __future__ import annotations

import numpy as np

from torchbc.kernels.base import _jit


def _connections_py(mrow, mn, conn):
    """conn[:k] = the indices of mrow's connections in storage order; returns k (branch-free)."""
    k = 0
    for c in range(mn):
        conn[k] = c
        k += 1 if mrow[c] else 0
    return k


_connections = _jit(_connections_py, inline=True)


def _clip_py(wrow, mrow, mn, limit):
    """Each weight clipped to [-limit, limit] on the connections, 0 elsewhere."""
    for c in range(mn):
        w = wrow[c]
        w = -limit if w < -limit else w
        w = limit if w > limit else w
        wrow[c] = w if mrow[c] else np.float32(0.0)


_clip = _jit(_clip_py, inline=True)


def _perturb_py(wrow, mrow, uwg, mn, conn, p_weight, step, limit):
    """`controllers._perturb` for one genome, in place: its i-th connection uses uwg[:, i]; 0 elsewhere.
    Returns the number of connections, listed in conn in storage order."""
    c_max = uwg.shape[1] - 1
    nc = _connections(mrow, mn, conn)
    for c in range(mn):
        wrow[c] = wrow[c] if mrow[c] else np.float32(0.0)
    for q in range(nc):
        c = conn[q]
        r = q if q < c_max else c_max
        w = wrow[c]
        if uwg[0, r] < p_weight:
            d = np.float32(np.float32(np.float32(np.float32(2.0) * uwg[1, r]) - np.float32(1.0)) * step)
            w = np.float32(w + d)
        if w < -limit:
            w = -limit
        if w > limit:
            w = limit
        wrow[c] = w
    return nc


_perturb = _jit(_perturb_py, inline=True)


def _kth_py(count, u):
    """`controllers._pick`'s choice among `count` items from uniform u (count > 0)."""
    k = np.int32(np.float32(u * np.float32(count)))
    return count - 1 if k > count - 1 else k


_kth = _jit(_kth_py, inline=True)


def _mutate_py(weight, mask, hidden, u, uw, n_sensors, n_actions, probs, step, limit, init, weights_first, bias):
    """`controllers.mutate` in place on copies of the parents (weight [G, M·N], mask [G, M·N], hidden [G, H]).

    bias: `DNNConfig.hidden_bias`, a new neuron also gets a connection from the bias input
    (weight `(2·u[g, 9] − 1)·init`) unless the connection it splits comes from the bias.

    probs: float32 [5] = p_weight, p_add_conn, p_del_conn, p_add_node, p_del_node. The same
    float32 operations, in the same order, as the eager mutation (scalars as float32, as torch
    casts them), and the same choices: the k-th candidate in storage order (`controllers._pick`), found from the
    genome's list of connections and its live neurons instead of a scan of the whole matrix.
    """
    g_n, mn = weight.shape
    h = hidden.shape[1]
    n = n_sensors + 1 + h
    ni = n_sensors + 1
    m = mn // n
    conn = np.empty(mn + 1, np.int64)
    tgts = np.empty(m, np.int64)
    srcs = np.empty(n, np.int64)
    two = np.float32(2.0)
    one = np.float32(1.0)
    for g in range(g_n):
        wrow, mrow, hrow, ug = weight[g], mask[g], hidden[g], u[g]
        if weights_first:
            nc = _perturb(wrow, mrow, uw[g], mn, conn, probs[0], step, limit)
        else:
            nc = _connections(mrow, mn, conn)
        # add a connection between existing neurons not yet connected (candidates in storage order)
        n_t = 0
        for t in range(m):
            if t >= h or hrow[t]:
                tgts[n_t] = t
                n_t += 1
        n_s = 0
        for s in range(n):
            if s < ni or hrow[s - ni]:
                srcs[n_s] = s
                n_s += 1
        count = 0
        for a in range(n_t):
            base = tgts[a] * n
            for b in range(n_s):
                count += 0 if mrow[base + srcs[b]] else 1
        if count > 0 and ug[0] < probs[1]:
            k = _kth(count, ug[1])
            seen = 0
            idx = -1
            for a in range(n_t):
                base = tgts[a] * n
                for b in range(n_s):
                    if not mrow[base + srcs[b]]:
                        if seen == k:
                            idx = base + srcs[b]
                            break
                        seen += 1
                if idx >= 0:
                    break
            mrow[idx] = True
            wrow[idx] = np.float32(np.float32(np.float32(two * ug[2]) - one) * init)
            q = nc  # into the list, in order
            while q > 0 and conn[q - 1] > idx:
                conn[q] = conn[q - 1]
                q -= 1
            conn[q] = idx
            nc += 1
        # remove a connection
        if nc > 0 and ug[3] < probs[2]:
            q = _kth(nc, ug[4])
            idx = conn[q]
            mrow[idx] = False
            wrow[idx] = np.float32(0.0)
            nc -= 1
            for r in range(q, nc):
                conn[r] = conn[r + 1]
        if h > 0:
            # add a neuron: split a connection src -> tgt into src -> new -> tgt
            slot = -1
            for j in range(h):
                if not hrow[j]:
                    slot = j
                    break
            if nc > 0 and slot >= 0 and ug[5] < probs[3]:
                idx = conn[_kth(nc, ug[6])]
                w = wrow[idx]
                tgt = idx // n
                src = idx % n
                mrow[idx] = False
                wrow[idx] = np.float32(0.0)
                mrow[slot * n + src] = True
                wrow[slot * n + src] = w
                mrow[tgt * n + ni + slot] = True
                wrow[tgt * n + ni + slot] = w
                hrow[slot] = True
                if bias and src != n_sensors:
                    mrow[slot * n + n_sensors] = True
                    wrow[slot * n + n_sensors] = np.float32(np.float32(np.float32(two * ug[9]) - one) * init)
            # remove a hidden neuron and every link to or from it
            n_alive = 0
            for j in range(h):
                n_alive += 1 if hrow[j] else 0
            if n_alive > 0 and ug[7] < probs[4]:
                k = _kth(n_alive, ug[8])
                seen = 0
                for j in range(h):
                    if hrow[j]:
                        if seen == k:
                            hrow[j] = False
                            for s in range(n):
                                mrow[j * n + s] = False
                            for t in range(m):
                                mrow[t * n + ni + j] = False
                            break
                        seen += 1
        if weights_first:
            _clip(wrow, mrow, mn, limit)
        else:
            _perturb(wrow, mrow, uw[g], mn, conn, probs[0], step, limit)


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
