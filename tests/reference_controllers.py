"""Plain-Python readings of the DNN (design §4): the oracles for `DNNPolicy` and for `mutate` in the tests."""

from __future__ import annotations

import math

import numpy as np
import torch

from torchbc.core.controllers import DNNConfig, Genomes


def reference_action(cfg: DNNConfig, genome: Genomes, states: "list[int]") -> "list[int]":
    """Actions of one genome (a batch of one) for a sequence of states, neuron by neuron.

    A plain-Python reading of the module docstring's semantics, the oracle for
    `DNNPolicy` in the tests.
    """
    w = genome.weight[0].tolist()
    mask = genome.mask[0].tolist()
    h = cfg.max_hidden
    hid = [0.0] * h
    out = []
    for s in states:
        x = [float((s >> i) & 1) for i in range(cfg.n_sensors)] + [1.0] + hid
        pre = [sum(w[t][j] * x[j] for j in range(len(x)) if mask[t][j]) for t in range(h + cfg.n_actions)]
        hid = [math.tanh(p) for p in pre[:h]]
        o = pre[h:]
        out.append(max(range(cfg.n_actions), key=lambda k: (o[k], -k)))
    return out


def _f32(x: float) -> np.float32:
    return np.float32(x)


def reference_mutate(cfg: DNNConfig, genome: Genomes, u: "list[float]", uw: "list[list[float]]") -> Genomes:
    """One child of a one-genome batch, written from design §4.4 and §5.4 connection by connection.

    u: the child's scalar uniforms (slot by slot, §5.4); uw: its [2][C] weight uniforms. Float32
    arithmetic, one rounding per operation (as torch and the kernel compute it). The oracle for
    both of `mutate`'s paths (torch and the compiled kernel).
    """
    h, m, n = cfg.max_hidden, cfg.n_targets, cfg.n_sources
    ni = cfg.n_sensors + 1
    w = [[_f32(x) for x in row] for row in genome.weight[0].tolist()]
    mask = [list(row) for row in genome.mask[0].tolist()]
    hidden = list(genome.hidden[0].tolist())
    u = [_f32(x) for x in u]
    lim, init, step = _f32(cfg.weight_limit), _f32(cfg.init_weight), _f32(cfg.weight_step)

    def conns() -> "list[tuple[int, int]]":
        return [(t, s) for t in range(m) for s in range(n) if mask[t][s]]

    def pick(count: int, x: np.float32) -> int:
        return min(int(_f32(x * _f32(count))), count - 1)

    def draw(x: np.float32) -> np.float32:  # (2u − 1)·init_weight
        return _f32(_f32(_f32(_f32(2.0) * x) - _f32(1.0)) * init)

    def perturb() -> None:
        for i, (t, s) in enumerate(conns()):
            r = min(i, len(uw[0]) - 1)
            x = w[t][s]
            if _f32(uw[0][r]) < _f32(cfg.p_weight):
                x = _f32(x + _f32(_f32(_f32(_f32(2.0) * _f32(uw[1][r])) - _f32(1.0)) * step))
            w[t][s] = min(max(x, -lim), lim)

    if cfg.mutation_order == "weights_first":
        perturb()
    # 1. add a connection between existing neurons not yet connected
    alive_t = [t >= h or hidden[t] for t in range(m)]
    alive_s = [s < ni or hidden[s - ni] for s in range(n)]
    cand = [(t, s) for t in range(m) for s in range(n) if alive_t[t] and alive_s[s] and not mask[t][s]]
    if cand and u[0] < _f32(cfg.p_add_conn):
        t, s = cand[pick(len(cand), u[1])]
        mask[t][s], w[t][s] = True, draw(u[2])
    # 2. remove a connection
    c = conns()
    if c and u[3] < _f32(cfg.p_del_conn):
        t, s = c[pick(len(c), u[4])]
        mask[t][s], w[t][s] = False, _f32(0.0)
    if h:
        # 3. add a neuron in the lowest free slot, splitting a connection
        free = [j for j in range(h) if not hidden[j]]
        c = conns()
        if c and free and u[5] < _f32(cfg.p_add_node):
            t, s = c[pick(len(c), u[6])]
            j, x = free[0], w[t][s]
            mask[t][s], w[t][s] = False, _f32(0.0)
            mask[j][s], w[j][s] = True, x
            mask[t][ni + j], w[t][ni + j] = True, x
            hidden[j] = True
            if cfg.hidden_bias and s != cfg.bias_index:
                mask[j][cfg.bias_index], w[j][cfg.bias_index] = True, draw(u[9])
        # 4. remove a hidden neuron with its links
        live = [j for j in range(h) if hidden[j]]
        if live and u[7] < _f32(cfg.p_del_node):
            j = live[pick(len(live), u[8])]
            hidden[j] = False
            for s in range(n):
                mask[j][s] = False
            for t in range(m):
                mask[t][ni + j] = False
    if cfg.mutation_order == "structure_first":
        perturb()
    out = [[w[t][s] if mask[t][s] else _f32(0.0) for s in range(n)] for t in range(m)]
    if cfg.mutation_order == "weights_first":
        out = [[min(max(x, -lim), lim) for x in row] for row in out]
    return Genomes(
        torch.tensor(np.array(out, dtype=np.float32))[None],
        torch.tensor(mask)[None],
        torch.tensor(hidden, dtype=torch.bool)[None],
    )
