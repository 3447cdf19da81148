"""DNN neuroevolution controllers (design §4), a whole population as padded tensors.

Encoding: a direct encoding of a neural network with a variable topology. Each
genome is a padded weight matrix `weight[g, target, source]` with a `mask` of
the connections that exist, and `hidden[g, j]` marking live hidden neurons.
Sources are the sensor bits, a bias, then the hidden slots; targets are the
hidden slots, then the outputs. So a connection goes from any non-output
neuron to any non-input neuron, recurrent links (hidden → hidden, a neuron to
itself) included, as in sferes2's nn2.

Activation (the project's choices, design §4.2): every neuron
updates once per time step (nn2 semantics). At step t the inputs are the current
sensor bits, hidden neurons take tanh of their weighted input from the inputs
(now) and the hidden neurons (last step), outputs take their weighted input
(no squashing: only the argmax matters), and the action is the argmax output
(first on ties). A genome without hidden neurons is thus a reactive perceptron;
each hidden neuron on a path adds one step of memory.

The number of hidden neurons is capped at `max_hidden` slots; at the cap, an
add-node mutation does nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from torchbc import kernels
from torchbc.errors import UsageError, check_choice, check_float_range, check_int_range
from torchbc.sensors import N_ACTIONS
from torchbc.setting import added_later, setting

LEGACY_DNN = {"init_weight": 1.0, "mutation_order": "structure_first", "hidden_bias": False}
"""torchbc 0.1's DNN defaults: a run folder whose saved config has no [dnn] section was made with them."""

DNN_0_2 = {"init_weight": 5.0, "mutation_order": "weights_first", "hidden_bias": False}
"""torchbc 0.2's DNN defaults (the appendix read as sferes2's nn2), by flags `--init-weight 5
--mutation-order weights_first --no-hidden-bias`."""


@dataclass(frozen=True)
class DNNConfig:
    """Parameters of the DNN encoding and its mutations (design §4 defaults).

    Attributes:
        n_sensors: binary sensor inputs (10, or 16 with tree sensors); set from the
            domain by the search, so not a config key.
        n_actions: outputs; the action is the argmax (not a config key).
        max_hidden: cap on hidden neurons (padded slots per genome).
        p_add_conn: probability per child of adding a connection.
        p_del_conn: probability per child of removing a connection.
        p_add_node: probability per child of splitting a connection with a new neuron.
        p_del_node: probability per child of removing a hidden neuron and its links.
        p_weight: probability per connection of a weight perturbation.
        weight_step: a perturbation is uniform in [-weight_step, weight_step].
        weight_limit: weights are clipped to [-weight_limit, weight_limit].
        init_weight: initial and new-connection weights are uniform in [-init_weight, init_weight]
            (1: the first author's own DNN draws U[-1, 1]; design §4.5).
        mutation_order: "weights_first" (nn2: perturb the weights, then change the
            structure) or "structure_first" (change the structure, then perturb
            every connection, new ones included).
        hidden_bias: a neuron made by add-node also gets a connection from the bias input,
            weight U[-init_weight, init_weight] (both lineages of the paper's DNN give every
            neuron a bias; design §4.4). False: torchbc before 0.3, where a hidden neuron had a
            bias only if an add-connection mutation picked the bias input.
    """

    n_sensors: int = field(default=10, metadata={"config": False})
    n_actions: int = field(default=N_ACTIONS, metadata={"config": False})
    max_hidden: int = 16
    p_add_conn: float = 0.15
    p_del_conn: float = 0.05
    p_add_node: float = 0.05
    p_del_node: float = 0.05
    p_weight: float = 0.1
    weight_step: float = 1.0
    weight_limit: float = 5.0
    init_weight: float = setting(
        1.0,
        help="initial and new-connection weights are uniform in [-W, W] (1, as in the first author's own DNN "
        "code; 5, the appendix's weight limit read as nn2's range, was torchbc 0.2's default; design 4.5)",
    )
    mutation_order: Literal["weights_first", "structure_first"] = setting(
        "weights_first",
        help="perturb the weights before changing the structure (weights_first: nn2's order) or after "
        "(structure_first: torchbc's order before 0.2)",
    )
    hidden_bias: bool = setting(
        True,
        before=False,
        help="give every neuron an add-node mutation makes a connection from the bias input (as both lineages "
        "of the paper's DNN do); --no-hidden-bias: torchbc 0.2's DNN, where a hidden neuron got a bias only if an "
        "add-connection picked it. The 0.2 DNN: --init-weight 5 --mutation-order weights_first --no-hidden-bias",
    )

    def __post_init__(self) -> None:
        check_int_range("n_sensors", self.n_sensors, 1, 30)
        check_int_range("n_actions", self.n_actions, 2, 64)
        check_int_range("max_hidden", self.max_hidden, 0, 256)
        for name in ("p_add_conn", "p_del_conn", "p_add_node", "p_del_node", "p_weight"):
            check_float_range(name, getattr(self, name), 0.0, 1.0)
        check_float_range("weight_step", self.weight_step, 0.0, None)
        check_float_range("weight_limit", self.weight_limit, 0.0, None)
        check_float_range("init_weight", self.init_weight, 0.0, None)
        check_choice("dnn.mutation_order", self.mutation_order, ("weights_first", "structure_first"))
        if not isinstance(self.hidden_bias, bool):
            raise UsageError(f"dnn.hidden_bias={self.hidden_bias!r} is not valid; allowed: true, false")

    @property
    def n_sources(self) -> int:
        return self.n_sensors + 1 + self.max_hidden

    @property
    def n_targets(self) -> int:
        return self.max_hidden + self.n_actions

    @property
    def bias_index(self) -> int:
        return self.n_sensors

    @property
    def n_scalar_draws(self) -> int:
        """Uniforms per child for the structural mutations (design §5.4): N_SCALAR_DRAWS, or one fewer
        without hidden biases (slot 9 is then never drawn, so the streams are those of torchbc 0.2)."""
        return N_SCALAR_DRAWS if self.hidden_bias else N_SCALAR_DRAWS - 1


ADDED_KEYS = added_later(DNNConfig)
"""[dnn] keys added after [dnn] itself, with the value that means what a saved [dnn] without them was made with
(their fields' `before`: {"hidden_bias": False})."""


@dataclass(frozen=True, eq=False)
class Genomes:
    """A batch of G genomes.

    Attributes:
        weight: float32 [G, n_targets, n_sources]; 0 where no connection exists.
        mask: bool [G, n_targets, n_sources], the connections that exist.
        hidden: bool [G, max_hidden], the live hidden neurons.
    """

    weight: torch.Tensor
    mask: torch.Tensor
    hidden: torch.Tensor

    def __len__(self) -> int:
        return self.weight.shape[0]

    def __getitem__(self, idx: torch.Tensor) -> "Genomes":
        return Genomes(self.weight[idx], self.mask[idx], self.hidden[idx])

    def n_connections(self) -> torch.Tensor:
        """int64 [G]."""
        return self.mask.flatten(1).sum(1)

    def n_hidden(self) -> torch.Tensor:
        """int64 [G]."""
        return self.hidden.sum(1)

    def put(self, rows: torch.Tensor, other: "Genomes") -> "Genomes":
        """A copy with rows `rows` (int64 [len(other)]) replaced by `other`'s genomes."""
        out = []
        for f in ("weight", "mask", "hidden"):
            t = getattr(self, f).clone()
            t[rows] = getattr(other, f)
            out.append(t)
        return Genomes(*out)

    @staticmethod
    def cat(parts: "list[Genomes]") -> "Genomes":
        return Genomes(*(torch.cat([getattr(p, f) for p in parts]) for f in ("weight", "mask", "hidden")))


# Counter slots of the scalar draws a mutation makes (one uniform each).
_U_ADD_CONN, _U_ADD_CONN_PICK, _U_ADD_CONN_W, _U_DEL_CONN, _U_DEL_CONN_PICK = range(5)
_U_ADD_NODE, _U_ADD_NODE_PICK, _U_DEL_NODE, _U_DEL_NODE_PICK = range(5, 9)
_U_HIDDEN_BIAS_W = 9  # the new neuron's bias weight (drawn only with hidden_bias)
N_SCALAR_DRAWS = 10


def init_genomes(cfg: DNNConfig, u: torch.Tensor) -> Genomes:
    """Fully connected input(+bias) → output perceptrons with random weights.

    u: float32 [G, n_targets * n_sources] uniforms in [0, 1).
    """
    g = u.shape[0]
    h, m, n = cfg.max_hidden, cfg.n_targets, cfg.n_sources
    mask = torch.zeros(g, m, n, dtype=torch.bool, device=u.device)
    mask[:, h:, : cfg.n_sensors + 1] = True
    weight = torch.where(mask, (2 * u.view(g, m, n) - 1) * cfg.init_weight, 0.0)
    return Genomes(weight, mask, torch.zeros(g, h, dtype=torch.bool, device=u.device))


def _pick(cand: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniformly pick one True entry per row of cand [G, K] using u [G]; (index, row has one)."""
    cs = cand.cumsum(1, dtype=torch.int32)
    count = cs[:, -1]
    k = torch.minimum((u * count).to(torch.int32), (count - 1).clamp(min=0))
    idx = torch.searchsorted(cs, (k + 1)[:, None].contiguous()).squeeze(1)
    return idx.clamp(max=cand.shape[1] - 1), count > 0


def _valid_pairs(cfg: DNNConfig, hidden: torch.Tensor) -> torch.Tensor:
    """bool [G, M, N]: the (target, source) pairs whose neurons exist."""
    g = hidden.shape[0]
    out_alive = torch.ones(g, cfg.n_actions, dtype=torch.bool, device=hidden.device)
    tgt = torch.cat([hidden, out_alive], 1)
    src = torch.cat([torch.ones(g, cfg.n_sensors + 1, dtype=torch.bool, device=hidden.device), hidden], 1)
    return tgt[:, :, None] & src[:, None, :]


def mutate(
    cfg: DNNConfig, parents: Genomes, u: torch.Tensor, u_weight: torch.Tensor, rows: "torch.Tensor | None" = None
) -> Genomes:
    """Children of `parents`, one per row (with `rows`, int64 [G]: child i of parent `parents[rows[i]]`).

    u: float32 [G, >= cfg.n_scalar_draws] uniforms for the structural mutations (design §5.4);
    u_weight: float32 [G, 2, C] uniforms, C >= the connections + 3, for the
    weight perturbations of the connections in storage order.

    With `cfg.mutation_order == "weights_first"` (nn2's `mutate()`): perturb each
    weight with probability p_weight (clipped), then add a connection, remove a
    connection, add a neuron (splitting a connection; both halves keep its
    weight; with `cfg.hidden_bias` it also gets a connection from the bias,
    weight U[-init_weight, init_weight]), remove a hidden neuron with its links.
    With "structure_first" the structural changes come first and the child's
    connections, new ones included, are perturbed last.
    """
    m, n = cfg.n_targets, cfg.n_sources
    if u.shape[-1] < cfg.n_scalar_draws:
        raise UsageError(f"mutate needs {cfg.n_scalar_draws} scalar uniforms per child, got {u.shape[-1]}")
    compiled = parents.weight.device.type == "cpu" and u.dtype == u_weight.dtype == torch.float32
    if compiled and len(parents) and kernels.enabled():  # the same floats, in one compiled pass
        g = len(parents) if rows is None else rows.numel()
        src = (parents.weight.reshape(len(parents), m * n), parents.mask.reshape(len(parents), m * n), parents.hidden)
        weight, mask, hidden = (torch.empty((g, x.shape[1]), dtype=x.dtype) for x in src)
        pick = torch.arange(g) if rows is None else rows.to(torch.int64)
        kernels.gather_genomes(*(x.contiguous().numpy() for x in src), pick.contiguous().numpy(),
                               weight.numpy(), mask.numpy(), hidden.numpy())  # fmt: skip
        probs = np.array([cfg.p_weight, cfg.p_add_conn, cfg.p_del_conn, cfg.p_add_node, cfg.p_del_node], np.float32)
        kernels.mutate(
            weight.numpy(), mask.numpy(), hidden.numpy(),
            u.contiguous().numpy(), u_weight.contiguous().numpy(),
            cfg.n_sensors, cfg.n_actions, probs, np.float32(cfg.weight_step), np.float32(cfg.weight_limit),
            np.float32(cfg.init_weight), cfg.mutation_order == "weights_first", cfg.hidden_bias,
        )  # fmt: skip
        return Genomes(weight.view(g, m, n), mask.view(g, m, n), hidden)
    if rows is not None:
        parents = parents[rows]
    g = len(parents)
    weight = parents.weight.clone().view(g, m * n)
    mask = parents.mask.clone().view(g, m * n)
    hidden = parents.hidden.clone()
    if cfg.mutation_order == "weights_first":
        weight = _perturb(cfg, weight, mask, u_weight)
        _restructure(cfg, weight, mask, hidden, u)
        weight = torch.where(mask, weight.clamp(-cfg.weight_limit, cfg.weight_limit), 0.0)
    else:  # _perturb leaves every weight clipped and 0 off the connections
        _restructure(cfg, weight, mask, hidden, u)
        weight = _perturb(cfg, weight, mask, u_weight)
    return Genomes(weight.view(g, m, n), mask.view(g, m, n), hidden)


def _perturb(cfg: DNNConfig, weight: torch.Tensor, mask: torch.Tensor, u_weight: torch.Tensor) -> torch.Tensor:
    """Each connection's weight moved by U[-weight_step, weight_step] with probability p_weight, clipped.

    The i-th connection (in storage order) uses u_weight[:, :, i].
    """
    # Only the existing connections (a few dozen of the matrix's slots) are touched: the same
    # float operations on the same values as over the whole matrix, so the same results.
    rows, cols = mask.nonzero(as_tuple=True)  # row-major: each genome's connections in storage order
    counts = mask.sum(1)
    first = counts.cumsum(0) - counts
    rank = (torch.arange(rows.numel(), device=mask.device) - first[rows]).clamp_(0, u_weight.shape[2] - 1)
    w = weight[rows, cols]
    hit = u_weight[rows, 0, rank] < cfg.p_weight
    step = (2 * u_weight[rows, 1, rank] - 1) * cfg.weight_step
    out = torch.zeros_like(weight)
    out[rows, cols] = torch.where(hit, w + step, w).clamp(-cfg.weight_limit, cfg.weight_limit)
    return out


def _restructure(
    cfg: DNNConfig, weight: torch.Tensor, mask: torch.Tensor, hidden: torch.Tensor, u: torch.Tensor
) -> None:
    """The structural mutations, in place: add / remove a connection, add / remove a hidden neuron."""
    g = weight.shape[0]
    h, m, n = cfg.max_hidden, cfg.n_targets, cfg.n_sources
    rows = torch.arange(g, device=u.device)

    # Add a connection between existing neurons that are not yet connected.
    cand = _valid_pairs(cfg, hidden).view(g, m * n) & ~mask
    idx, ok = _pick(cand, u[:, _U_ADD_CONN_PICK])
    sel = ok & (u[:, _U_ADD_CONN] < cfg.p_add_conn)
    mask[rows[sel], idx[sel]] = True
    weight[rows[sel], idx[sel]] = (2 * u[sel, _U_ADD_CONN_W] - 1) * cfg.init_weight

    # Remove a connection.
    idx, ok = _pick(mask, u[:, _U_DEL_CONN_PICK])
    sel = ok & (u[:, _U_DEL_CONN] < cfg.p_del_conn)
    mask[rows[sel], idx[sel]] = False
    weight[rows[sel], idx[sel]] = 0.0
    if h == 0:
        return

    # Add a neuron: split a connection src → tgt into src → new → tgt.
    idx, ok = _pick(mask, u[:, _U_ADD_NODE_PICK])
    free = ~hidden
    slot = free.to(torch.int8).argmax(1)
    sel = ok & free.any(1) & (u[:, _U_ADD_NODE] < cfg.p_add_node)
    r, i, j = rows[sel], idx[sel], slot[sel]
    w = weight[r, i]
    tgt, src = i // n, i % n
    mask[r, i] = False
    weight[r, i] = 0.0
    mask[r, j * n + src] = True
    weight[r, j * n + src] = w
    new_src = cfg.n_sensors + 1 + j
    mask[r, tgt * n + new_src] = True
    weight[r, tgt * n + new_src] = w
    hidden[r, j] = True
    if cfg.hidden_bias:  # the new neuron's bias, unless the split connection came from the bias (it is then kept)
        b = cfg.bias_index
        nb = src != b
        rb, jb = r[nb], j[nb]
        mask[rb, jb * n + b] = True
        weight[rb, jb * n + b] = (2 * u[sel, _U_HIDDEN_BIAS_W][nb] - 1) * cfg.init_weight

    # Remove a hidden neuron and every link to or from it.
    j, ok = _pick(hidden, u[:, _U_DEL_NODE_PICK])
    sel = ok & (u[:, _U_DEL_NODE] < cfg.p_del_node)
    r, j = rows[sel], j[sel]
    hidden[r, j] = False
    m3 = mask.view(g, m, n)
    m3[r, j, :] = False
    m3[r, :, cfg.n_sensors + 1 + j] = False
