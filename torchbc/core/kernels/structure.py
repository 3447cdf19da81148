"""The structure of a batch of DNN policies (torchbc.core.policy.DNNPolicy): its neurons, recurrent rows
and views in one pass over the genomes, and its input-part tables."""

from __future__ import annotations

import numpy as np
import torch

from torchbc.core.kernels.base import _jit, _lock, _state


def _dnn_structure_py(w, hmax, ni, h, inverse, count):
    """policy._structure of genomes w [B, M, N] (float32; M = h + outputs): the same arrays, in one pass.

    inverse: int64 [B] each agent's task (an index into count); count: int64 [U] the states of each task.
    Returns (neuron_agent, neuron_slot, rec_agents, src, w2, rows3, w3, src3, w_in, tbase, per_task, top),
    see policy._Structure.
    """
    b_n, m = w.shape[0], w.shape[1]
    na = m - h
    hm = max(hmax, 1)
    reach = np.zeros(b_n * hm, np.bool_)
    top = np.float32(0.0)
    nan = False
    for b in range(b_n):
        base = b * hm
        for t in range(h, m):  # the neurons that feed an output
            for s in range(hmax):
                if t >= h and w[b, t, ni + s] != 0.0:
                    reach[base + s] = True
        changed = True
        while changed:  # hidden neurons that reach an output through hidden ones
            changed = False
            for t in range(hmax):
                if reach[base + t]:
                    for s in range(hmax):
                        if not reach[base + s] and w[b, t, ni + s] != 0.0:
                            reach[base + s] = True
                            changed = True
    nid = np.zeros(b_n * hm, np.int64)
    nh = 0
    n1 = 0
    for q in range(b_n * hm):
        if reach[q]:
            nid[q] = nh
            nh += 1
    neuron_agent = np.empty(nh, np.int64)
    neuron_slot = np.empty(nh, np.int64)
    is_rec = np.zeros(b_n, np.bool_)
    for q in range(b_n * hm):
        if reach[q]:
            neuron_agent[nid[q]] = q // hm
            neuron_slot[nid[q]] = q % hm
            is_rec[q // hm] = True
    for b in range(b_n):
        if is_rec[b]:
            n1 += 1
    rec_agents = np.empty(n1, np.int64)
    i = 0
    for b in range(b_n):
        if is_rec[b]:
            rec_agents[i] = b
            i += 1
    # recurrent rows: the hidden neurons, then output k of the i-th recurrent agent at nh + k * n1 + i
    nrr = nh + na * n1
    terms = np.zeros(nrr, np.int64)
    for r in range(nrr):
        if r < nh:
            b, t = neuron_agent[r], neuron_slot[r]
        else:
            b, t = rec_agents[(r - nh) % n1], h + (r - nh) // n1
        c = 0
        for s in range(hmax):
            if w[b, t, ni + s] != 0.0:
                c += 1
        terms[r] = c
    n3 = 0
    for r in range(nrr):
        if terms[r] > 2:
            n3 += 1
    src = np.zeros(2 * nrr, np.int64)
    w2 = np.zeros((2, nrr), np.float32)
    rows3 = np.empty(n3, np.int64)
    w3 = np.zeros((n3, hmax), np.float32)
    src3 = np.empty(n3 * hm, np.int64)
    j = 0
    for r in range(nrr):
        if r < nh:
            b, t = neuron_agent[r], neuron_slot[r]
        else:
            b, t = rec_agents[(r - nh) % n1], h + (r - nh) // n1
        if terms[r] <= 2:
            k = 0
            for s in range(hmax):
                v = w[b, t, ni + s]
                if v != 0.0:
                    src[k * nrr + r] = nid[b * hm + s]
                    w2[k, r] = v
                    k += 1
                    if v != v:
                        nan = True
                    elif abs(v) > top:
                        top = abs(v)
        else:
            rows3[j] = r
            for s in range(hmax):
                v = w[b, t, ni + s]
                if v != 0.0:  # a -0.0 weight is no connection: its slot stays +0.0
                    w3[j, s] = v
                    if v != v:
                        nan = True
                    elif abs(v) > top:
                        top = abs(v)
            for s in range(hm):
                src3[j * hm + s] = nid[b * hm + s]
            j += 1
    # input-part columns: per task, its agents in order, each its hidden neurons (slot order) then outputs
    n_tasks = count.shape[0]
    hid_of = np.zeros(b_n + 1, np.int64)  # each agent's first neuron id
    for r in range(nh):
        hid_of[neuron_agent[r] + 1] += 1
    for b in range(b_n):
        hid_of[b + 1] += hid_of[b]
    per_task = np.zeros(n_tasks, np.int64)
    for b in range(b_n):
        per_task[inverse[b]] += hid_of[b + 1] - hid_of[b] + na
    task_off = np.zeros(n_tasks, np.int64)  # where each task's [S_u, C_u] table starts
    task_first = np.zeros(n_tasks, np.int64)  # its first column in table order
    for u in range(1, n_tasks):
        task_off[u] = task_off[u - 1] + per_task[u - 1] * count[u - 1]
        task_first[u] = task_first[u - 1] + per_task[u - 1]
    n_cols = nh + na * b_n
    w_in = np.empty((n_cols, ni), np.float32)
    tbase = np.empty(n_cols, np.int64)
    rank = np.zeros(n_tasks, np.int64)
    for b in range(b_n):
        u = inverse[b]
        for c in range(hid_of[b], hid_of[b + 1] + na):
            if c < hid_of[b + 1]:
                col, t = c, neuron_slot[c]
            else:
                k = c - hid_of[b + 1]
                col, t = nh + k * b_n + b, h + k
            tbase[col] = task_off[u] + rank[u]
            p = task_first[u] + rank[u]
            rank[u] += 1
            for q in range(ni):
                v = w[b, t, q]
                w_in[p, q] = v
                if v != v:
                    nan = True
                elif abs(v) > top:
                    top = abs(v)
    return (
        neuron_agent, neuron_slot, rec_agents, src, w2, rows3, w3, src3, w_in, tbase, per_task,
        np.float32(np.nan) if nan else top,
    )  # fmt: skip


dnn_structure = _jit(_dnn_structure_py)


def _dnn_view_py(ag, b, na, neuron_agent, lut_off, tbase_all, cols, rec_agents, src_all, w2_all, rows3_all,
                 src3_all, w3_all, rr_live, h_all):  # fmt: skip
    """policy.DNNPolicy._make_view's arrays for the agents `ag` (distinct batch indices), in one pass:
    (off, row_pos, tbase, row_cols, hid, radd, src, w2, rows3, src3, w3, h); see policy._View."""
    n = ag.shape[0]
    nh_all = neuron_agent.shape[0]
    n1_all = rec_agents.shape[0]
    nrr_all = w2_all.shape[1]
    hm = src3_all.shape[1]
    pos = np.full(b, -1, np.int64)
    for i in range(n):
        pos[ag[i]] = i
    nh = 0
    for q in range(nh_all):
        if pos[neuron_agent[q]] >= 0:
            nh += 1
    hid = np.empty(nh, np.int64)
    local = np.zeros(nh_all, np.int64)  # neurons of absent agents (weight-0 padding only) -> 0
    j = 0
    for q in range(nh_all):
        if pos[neuron_agent[q]] >= 0:
            hid[j] = q
            local[q] = j
            j += 1
    nr = nh + na * n
    off = np.empty(n, lut_off.dtype)
    row_pos = np.empty(nr, np.int64)
    tbase = np.empty(nr, tbase_all.dtype)
    row_cols = np.empty(nr, cols.dtype)
    for i in range(n):
        off[i] = lut_off[ag[i]]
    for r in range(nh):
        a = neuron_agent[hid[r]]
        row_pos[r] = pos[a]
        tbase[r] = tbase_all[hid[r]]
        row_cols[r] = cols[a]
    for k in range(na):
        for i in range(n):
            r = nh + k * n + i
            row_pos[r] = i
            tbase[r] = tbase_all[nh_all + k * b + ag[i]]
            row_cols[r] = cols[ag[i]]
    h = np.empty(nh, np.float32)
    for r in range(nh):
        h[r] = h_all[hid[r]]
    # recurrent rows: the present neurons, then output k of each present recurrent agent (rec order);
    # only those with a connection (rr_live)
    n_pres = 0
    for e in range(n1_all):
        if pos[rec_agents[e]] >= 0:
            n_pres += 1
    present = np.empty(n_pres, np.int64)
    j = 0
    for e in range(n1_all):
        if pos[rec_agents[e]] >= 0:
            present[j] = e
            j += 1
    cap = nh + na * n_pres
    rr = np.empty(cap, np.int64)
    radd = np.empty(cap, np.int64)
    nrr = 0
    for r in range(nh):
        if rr_live[hid[r]]:
            rr[nrr] = hid[r]
            radd[nrr] = r
            nrr += 1
    for k in range(na):
        for e in range(n_pres):
            g = nh_all + k * n1_all + present[e]
            if rr_live[g]:
                rr[nrr] = g
                radd[nrr] = nh + k * n + pos[rec_agents[present[e]]]
                nrr += 1
    src = np.empty(2 * nrr, np.int64)
    w2 = np.empty((2, nrr), np.float32)
    rr_local = np.full(nrr_all, -1, np.int64)
    for i in range(nrr):
        g = rr[i]
        src[i] = local[src_all[g]]
        src[nrr + i] = local[src_all[nrr_all + g]]
        w2[0, i] = w2_all[0, g]
        w2[1, i] = w2_all[1, g]
        rr_local[g] = i
    n3 = 0
    for j in range(rows3_all.shape[0]):
        if rr_local[rows3_all[j]] >= 0:
            n3 += 1
    rows3 = np.empty(n3, np.int64)
    src3 = np.empty(n3 * hm, np.int64)
    w3 = np.empty((n3, w3_all.shape[1]), np.float32)
    m = 0
    for j in range(rows3_all.shape[0]):
        if rr_local[rows3_all[j]] >= 0:
            rows3[m] = rr_local[rows3_all[j]]
            for s in range(hm):
                src3[m * hm + s] = local[src3_all[j, s]]
            for s in range(w3_all.shape[1]):
                w3[m, s] = w3_all[j, s]
            m += 1
    return off, row_pos, tbase, row_cols, hid, radd[:nrr].copy(), src, w2, rows3, src3, w3, h


dnn_view = _jit(_dnn_view_py)


TABLE_MIN = 64  # states and columns a table needs to be summed in input order (below, MKL's order differs: measured)


def _table_row_py(tab, base, c, first, sv, w_t):
    """tab[base : base + c] = the input-part table row of sensor state sv for the c columns from `first` (in
    table order): per column, the float32 sum in input order of its input weights (w_t float32 [ni, C], by
    input) over the inputs set in sv, the bias (the last input) last. That is torch.mm's row of bits @ w_inᵀ
    where MKL sums in order (`in_order_tables`), the zero products left out (+0.0 added to a sum from +0.0
    changes no bit of it)."""
    ns = w_t.shape[0] - 1
    row = tab[base : base + c]
    for j in range(c):
        row[j] = np.float32(0.0)
    for q in range(ns + 1):
        if q == ns or (sv >> q) & 1:
            src = w_t[q, first : first + c]  # the columns by input: contiguous, vectorised adds
            for j in range(c):
                row[j] += src[j]


table_row = _jit(_table_row_py)


def _fill_tables_py(tab, lazy):
    """Fill every row of the tables of the tasks whose rows are summed in input order (`table_row`) and mark
    them filled. lazy: (ready uint8 [lut entries], meta int64 [U, 5] per task: table start, columns, first
    column in table order, first state in t_states, its state count if its rows are summed so else 0; w_t
    float32 [ni, C]; t_states int32, each task's states; the lut's stride per task), as DNNPolicy keeps them;
    a step fills the rows it reads instead (rollout._lazy_row)."""
    ready, meta, w_t, t_states, stride = lazy
    for u in range(meta.shape[0]):
        for lc in range(meta[u, 4]):
            table_row(tab, meta[u, 0] + lc * meta[u, 1], meta[u, 1], meta[u, 2], t_states[meta[u, 3] + lc], w_t)
        if meta[u, 4]:
            ready[u * stride : (u + 1) * stride] = 1


fill_tables = _jit(_fill_tables_py)


def _check_tables(seed: int) -> bool:
    """Whether `table_row` equals torch.mm(bits, w_inᵀ) bit for bit, on random sensor states (their bits and a
    bias) and random weights (zeros, -0.0, spread magnitudes), for tables of at least TABLE_MIN states and
    columns with 11 or 17 inputs (the domains' sensors + 1)."""
    rng = np.random.default_rng(seed)
    for ni in (11, 17):
        for s_u, c in ((64, 64), (65, 71), (100, 129), (333, 400), (2100, 64), (64, 1000), (517, 257)):
            sv = rng.integers(0, 2 ** (ni - 1), s_u).astype(np.int32)
            bits = np.concatenate([(sv[:, None] >> np.arange(ni - 1)) & 1, np.ones((s_u, 1), np.int32)], 1)
            w = (rng.standard_normal((c, ni)) * np.exp(rng.uniform(-8.0, 3.0, (c, ni)))).astype(np.float32)
            w[rng.random((c, ni)) < 0.3] = 0.0
            w[rng.random((c, ni)) < 0.05] = -0.0
            want = torch.mm(torch.from_numpy(bits.astype(np.float32)), torch.from_numpy(w).t()).numpy().reshape(-1)
            got = np.empty(s_u * c, np.float32)
            meta = np.array([[0, c, 0, 0, s_u]], np.int64)
            fill_tables(got, (np.zeros(1, np.uint8), meta, np.ascontiguousarray(w.T), sv, 1))
            if not (got.view(np.int32) == want.view(np.int32)).all():
                return False
    return True


def in_order_tables() -> bool:
    """Whether DNNPolicy may compute its tables of at least TABLE_MIN states and columns by `table_row`:
    torch.mm (MKL) sums them in input order here, as `_check_tables` measures once per process."""
    with _lock:
        if "in_order_tables" not in _state:
            try:
                _state["in_order_tables"] = _check_tables(2468)
            except Exception as e:  # pragma: no cover - a numba that cannot compile here
                _state["error"] = f"{type(e).__name__}: {e}"
                _state["in_order_tables"] = False
        return bool(_state["in_order_tables"])
