"""A plain-Python reading of the DNN semantics (design §4): the oracle for `DNNPolicy` in the tests."""

from __future__ import annotations

import math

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
