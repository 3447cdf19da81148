"""The batched DNN controllers as a simulator policy: one recurrent step for every agent at once.

See `torchbc.core.controllers` (design §4) for the network semantics this
implements; `tests/reference_controllers.py` is its neuron-by-neuron oracle.

Exactness. Search results must not depend on how a step is computed, so this
module reproduces, bit for bit, the arithmetic of the first (dense) version of
the policy, kept as `torchbc.core.dense_policy.DenseDNNPolicy` (the fallback, and the oracle
of `tests/test_policy.py`). Per agent, with `hmax` the batch's highest live
hidden slot + 1, that version computes

    pre[t] = T[state, t] + sum_j(w[t, j] * h[j])    (the sum: torch's reduction over hmax slots)
    h'     = flush(tanh(pre[:hmax]));  action = first argmax of pre[hmax:]

where `T` is the input part, tabulated once by a matrix product over the
sensor bits. The fast version changes what is computed, never how a value
that matters is rounded:

- Hidden neurons without a path to an output cannot change an action: they
  are dropped (their weights into the targets that remain are all 0). An agent
  left without hidden neurons costs a table read and its outputs' comparisons.
- A target without incoming recurrent connections (about half of them) gets
  no sum: its pre-activation is its input part (adding the zero sum could only
  change the sign of a zero).
- A target with one or two incoming recurrent connections gets its sum from
  those two products, `a + b`: a sum of one or two nonzero terms and any zeros
  is the same float in every association order (zeros are exact, `a + b` is
  commutative), so torch's reduction order does not matter for it.
- A target with three or more is summed exactly as before: a row of `hmax`
  slot-ordered products reduced by `torch.sum`, so the same reduction code on
  the same values in the same positions.
- `T` is computed by one matrix product per task over only the (agent, target)
  columns needed, instead of one per agent over all of them. Its entries are
  sums of weights picked by 0/1 bits (exact products), so only the order of
  the sum over the inputs could differ. MKL sums in input order for tables of
  at least 64 states and 64 columns, which a search's tasks have (measured
  2026-12-22; for smaller shapes its order depends on the shape, and `mm` and
  `bmm` can differ), and `tests/test_policy.py` checks every entry equals the
  dense version's, bit for bit, on search-like batches. Such tables are summed
  in that order where `kernels.in_order_tables()` confirms, once per process,
  that torch.mm does; a row of them is summed by the step that first reads it
  (`fill_tables` sums the rest), as a search's agents visit a fraction of
  their task's states.
- tanh is elementwise and does not depend on where a value sits in a tensor
  (checked for every float32 in [-10, 10]); the flush `where(|a| < 1e-20, 0, a)`
  becomes one `hardshrink` at the next float below 1e-20 (the same values,
  signed zeros included); the argmax over outputs becomes a chain of
  comparisons, first on ties, as `argmax`.

Only the signs of zeros can differ, and no action depends on them (a flushed
or tanh'd zero is +0; outputs compare -0 == +0). The fast path needs finite
pre-activations (NaN would break the comparison chain) and is used on the CPU
only; other batches, and other devices, run `DenseDNNPolicy`.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from torchbc.core import kernels
from torchbc.core.controllers import DNNConfig, Genomes
from torchbc.core.dense_policy import DenseDNNPolicy

if TYPE_CHECKING:
    from torchbc.core.sim import World

# |a| < 1e-20 (as float32) ⇔ |a| <= _SHRINK: hardshrink(a, _SHRINK) is the dense version's flush.
_SHRINK = float(torch.nextafter(torch.tensor(1e-20, dtype=torch.float32), torch.tensor(0.0)))
# Above this bound on |pre| the fast path is not used (it relies on pre-activations being finite).
_SAFE_BOUND = 1e30
_NO_CYCLES = (
    np.zeros(1, np.int64), np.zeros(0, np.int8), np.zeros(0, np.int32), np.zeros(0, np.int64),
    np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.int64),
)  # fmt: skip  # world_step's cycle arguments when nothing is tracked
_I32_MAX = 2**31 - 1


def _recurrent_edges(w: torch.Tensor, hmax: int, ni: int, h: int) -> tuple[torch.Tensor, ...]:
    """(agent, target row, source slot, weight) of the recurrent connections of genomes w [B, M, N]: the
    nonzero w[b, t, ni + s], s < hmax, of the hidden targets t < hmax, then of the outputs t >= h, each
    group in (agent, row, slot) order."""
    edges = [(w[:, :hmax, ni : ni + hmax] != 0).nonzero(), (w[:, h:, ni : ni + hmax] != 0).nonzero()]
    edges[1][:, 1] += h
    agent, row, slot = torch.cat(edges).unbind(1)
    return agent, row, slot, w[agent, row, ni + slot]


def _first_argmax(out: torch.Tensor, into: "torch.Tensor | None" = None) -> torch.Tensor:
    """int64 [...]: the index of the largest of out[0], out[1], ... (first on ties), for finite values.

    Equal to `out.argmax(0)` without NaN; a few elementwise ops instead of a reduction
    over a tiny dimension, which torch runs row by row. `into`: write the result there.
    """
    idx = torch.gt(out[1], out[0], out=into) if into is not None else out[1] > out[0]
    if out.shape[0] == 2:
        return into if into is not None else idx.to(torch.int64)
    best = torch.maximum(out[0], out[1])
    for k in range(2, out.shape[0]):
        if into is not None:
            into.masked_fill_(out[k] > best, k)
        else:
            idx = torch.where(out[k] > best, k, idx)  # int64 from the first where on
        if k + 1 < out.shape[0]:
            best = torch.maximum(best, out[k])
    return into if into is not None else idx


class _Structure(NamedTuple):
    """What a batch of policies computes with (see DNNPolicy): its neurons, recurrent rows and table columns.

    neuron_agent, neuron_slot: int64 [nh] the hidden neurons that reach an output, in (agent, slot) order;
    rec_agents: int64 [n1] the agents that have one. Recurrent rows: the nh neurons, then output k of the
    i-th recurrent agent at nh + k·n1 + i (nrr rows); src int64 [2·nrr] and w2 float32 [2, nrr] the sources
    (neuron ids) and weights of rows with at most two connections, in slot order, source-major (0 where
    unused); rows3 int64 [n3] the rows with more, w3 float32 [n3, hmax] their slot-ordered weights, src3
    int64 [n3·max(hmax, 1)] the neuron id of each slot (0 for none). Table columns: the neurons, then output
    k of agent a at nh + k·B + a; w_in float32 [C, ni] their input weights in table order (per task, its
    agents in order, each its neurons then its outputs), tbase int64 [C] each column's offset in the tables
    (task u's [S_u, C_u] block, state-major), per_task int64 [U] the C_u. top: float32 [] the largest
    |weight| a step reads (NaN if one is NaN).
    """

    neuron_agent: torch.Tensor
    neuron_slot: torch.Tensor
    rec_agents: torch.Tensor
    src: torch.Tensor
    w2: torch.Tensor
    rows3: torch.Tensor
    w3: torch.Tensor
    src3: torch.Tensor
    w_in: torch.Tensor
    tbase: torch.Tensor
    per_task: torch.Tensor
    top: torch.Tensor


def _structure(w: torch.Tensor, hmax: int, ni: int, h: int, inverse: torch.Tensor, s_task: torch.Tensor) -> _Structure:
    """The `_Structure` of genomes w [B, M, N] whose agents run in tasks `inverse` (int64 [B], into s_task,
    the states per task), by tensor ops (kernels.dnn_structure computes the same in one pass)."""
    dev = w.device
    b, na = w.shape[0], w.shape[1] - h
    # What the dense version reads: targets 0..hmax-1 (rows of w) and the outputs (rows h..),
    # from the inputs (sources :ni) and hidden slots 0..hmax-1 (sources ni..).
    hm, m = max(hmax, 1), w.shape[1]
    ks = torch.arange(na, device=dev)
    i64 = torch.int64

    # The recurrent connections (agent, target row of w, source slot), sorted, and their weights.
    e_agent, e_row, e_slot, e_w = _recurrent_edges(w, hmax, ni, h)
    e_src = e_agent * hm + e_slot  # the source neuron, as agent * hm + slot

    # Hidden neurons that reach an output, through any chain of hidden neurons.
    reach = torch.zeros(b * hm, dtype=torch.bool, device=dev)
    to_out = e_row >= h
    reach[e_src[to_out]] = True
    hid_tgt, hid_src = (e_agent * hm + e_row)[~to_out], e_src[~to_out]
    for _ in range(hmax):
        new = reach[hid_tgt] & ~reach[hid_src]
        if not bool(new.any()):
            break
        reach[hid_src[new]] = True
    rec_agents = reach.view(b, hm).any(1).nonzero().squeeze(1)  # agents with a recurrent step
    n1 = rec_agents.numel()
    neuron = reach.nonzero().squeeze(1)  # (agent, slot) flat, in that order
    nh = neuron.numel()
    nid = torch.zeros(b * hm, dtype=i64, device=dev)
    nid[neuron] = torch.arange(nh, device=dev)  # neuron id of agent * hm + slot; 0 if none
    neuron_agent, neuron_slot = neuron // hm, neuron % hm

    # Recurrent rows: the hidden neurons, then output k of the i-th recurrent agent at nh + k * n1 + i.
    nrr = nh + na * n1
    rr_of = torch.full((b * m,), -1, dtype=i64, device=dev)
    rr_agent = torch.cat([neuron_agent, rec_agents.repeat(na)])
    rr_w = torch.cat([neuron_slot, (h + ks).repeat_interleave(n1)])  # its row of w
    rr_of[rr_agent * m + rr_w] = torch.arange(nrr, device=dev)
    e_r = rr_of[e_agent * m + e_row]  # the recurrent row each connection feeds (-1: none)
    keep = e_r >= 0
    e_r, e_slot, e_w, e_src = e_r[keep], e_slot[keep], e_w[keep], nid[e_src[keep]]
    terms = torch.bincount(e_r, minlength=nrr)
    # A row's connections are adjacent and in slot order: the k-th is at its start + k.
    start = torch.ones(e_r.numel(), dtype=torch.bool, device=dev)
    start[1:] = e_r[1:] != e_r[:-1]
    pos = torch.arange(e_r.numel(), device=dev)
    k = pos - torch.where(start, pos, 0).cummax(0).values
    sparse = terms[e_r] <= 2
    src = torch.zeros(2 * nrr, dtype=i64, device=dev)  # source-major
    w2 = torch.zeros(2, nrr, device=dev)
    at = k[sparse] * nrr + e_r[sparse]
    src[at] = e_src[sparse]
    w2.view(-1)[at] = e_w[sparse]
    rows3 = (terms > 2).nonzero().squeeze(1)
    at3 = torch.full((nrr,), -1, dtype=i64, device=dev)
    at3[rows3] = torch.arange(rows3.numel(), device=dev)
    w3 = torch.zeros(rows3.numel(), hmax, device=dev)  # dense, slot-ordered
    w3[at3[e_r[~sparse]], e_slot[~sparse]] = e_w[~sparse]
    src3 = nid.view(b, hm)[rr_agent[rows3]].reshape(-1)

    # Table columns: per task, one product [S_u, ni] @ [ni, C_u] over the columns of the task's rows,
    # state-major, an agent's columns adjacent (hidden rows, then its outputs).
    col_agent = torch.cat([neuron_agent, torch.arange(b, device=dev).repeat(na)])
    col_w = torch.cat([neuron_slot, (h + ks).repeat_interleave(b)])
    col_task = inverse[col_agent]
    perm = torch.sort(col_task * b + col_agent, stable=True).indices
    w_in = w[col_agent[perm], col_w[perm], :ni]  # [C, ni], in table order
    per_task = torch.bincount(col_task, minlength=s_task.numel())  # C_u
    sizes = per_task * s_task
    task_off = sizes.cumsum(0) - sizes  # where each task's table starts
    task_first = per_task.cumsum(0) - per_task  # its first column in table order
    sorted_task = col_task[perm]
    col_base = torch.empty(col_agent.numel(), dtype=i64, device=dev)
    col_base[perm] = task_off[sorted_task] + torch.arange(perm.numel(), device=dev) - task_first[sorted_task]
    top = torch.zeros((), device=dev)  # of the weights a step reads
    for x in (w_in, e_w):
        if x.numel():
            top = torch.maximum(x.abs().amax(), top)  # NaN if one is NaN
    return _Structure(neuron_agent, neuron_slot, rec_agents, src, w2, rows3, w3, src3, w_in, col_base, per_task, top)


class _TaskTables:
    """Per task of a World: the lookup of local state indices and the sensor bits of its states.

    lut: int32 [U * (n_states + 1)], entry u·(n_states + 1) + 1 + s is the local index
    of state s in task u, and entry u·(n_states + 1) is that of state 0 (what the
    dense version uses for the goal's state -1). bits: float32 [U, S, ni], the
    sensor bits of each task's states and a bias 1; count: the real states per task.
    """

    def __init__(self, states: torch.Tensor, lut: torch.Tensor, n_sensors: int) -> None:
        lut2 = torch.cat([lut[:, :1], lut], 1)
        self.stride = lut2.shape[1]
        self.lut = lut2.to(torch.int32).reshape(-1)
        shifts = torch.arange(n_sensors, device=states.device)
        bits = ((states.to(torch.int64)[:, :, None] >> shifts) & 1).to(torch.float32)
        self.bits = torch.cat([bits, torch.ones_like(bits[:, :, :1])], 2)
        self.count = (states >= 0).sum(1).clamp(min=1).tolist()


_tables_cache: "list[tuple[weakref.ref, int, _TaskTables]]" = []  # one entry: the last World.task_states answer


def _task_tables(states: torch.Tensor, lut: torch.Tensor, n_sensors: int) -> _TaskTables:
    """The `_TaskTables` of a `World.task_states` answer, reused while the World returns the same one."""
    if _tables_cache:
        ref, ns, tables = _tables_cache[0]
        if ref() is lut and ns == n_sensors:
            return tables
    tables = _TaskTables(states, lut, n_sensors)
    _tables_cache[:] = [(weakref.ref(lut), n_sensors, tables)]
    return tables


_free_tables: "list[torch.Tensor]" = []  # float32 buffers of dead policies, for the next ones
_free_lock = threading.Lock()


def _table_buffer(owner: object, n: int, device: torch.device) -> torch.Tensor:
    """A float32 [n] buffer for `owner`'s tables, handed back for reuse when `owner` dies.

    A search builds a policy per generation; reusing the last one's memory spares the
    page faults of tens of MB of fresh memory (as costly as computing the tables).
    """
    with _free_lock:
        fits = [i for i, t in enumerate(_free_tables) if t.numel() >= n and t.device == device]
        base = _free_tables.pop(min(fits, key=lambda i: _free_tables[i].numel())) if fits else None
    if base is None:
        base = torch.empty(n + n // 4, device=device)  # headroom: tables grow over a search
    weakref.finalize(owner, _release_table, base)
    return base[:n]


def _release_table(base: torch.Tensor) -> None:
    with _free_lock:
        _free_tables.append(base)
        if len(_free_tables) > 2:  # keep the two largest
            _free_tables.sort(key=lambda t: t.numel())
            del _free_tables[0]


@dataclass(eq=False)
class _View:
    """The work of one `agents` list (n agents): indices into the policy's tables, and the hidden state.

    The pre-activations of a step are laid out as `nh` hidden rows (the present
    agents' hidden neurons that reach an output, in neuron order: the state `h`),
    then `[n_actions, n]`: output k of the agent at each position of `agents`.
    The recurrent rows (the hidden rows and the recurrent agents' outputs) get
    their recurrent sums, added at `radd`.
    """

    key: torch.Tensor  # a copy of the agents list
    agents: torch.Tensor  # the object last seen, and its version
    version: int
    off: torch.Tensor  # [n] lut offset of each agent (task row, +1 for state -1)
    row_pos: torch.Tensor  # [NR] position in agents of each row's agent
    row_cols: torch.Tensor  # [NR] the columns of its task's table: the stride of a state
    tbase: torch.Tensor  # [NR] offset of each row's column in its task's table
    nh: int = 0  # hidden rows
    nrr: int = 0  # recurrent rows
    radd: "torch.Tensor | None" = None  # int64 [nrr] where each recurrent row's sum is added
    src: "torch.Tensor | None" = None  # [2 nrr] its <= 2 sources (local neuron ids), source-major
    w2: "torch.Tensor | None" = None  # float32 [2, nrr] their weights (0 for padding)
    n3: int = 0  # recurrent rows with >= 3 inputs, summed densely
    rows3: "torch.Tensor | None" = None  # int64 [n3] (recurrent row indices)
    src3: "torch.Tensor | None" = None  # [n3 · hmax] the local neuron id of each slot (0 where unused)
    w3: "torch.Tensor | None" = None  # float32 [n3, hmax] slot-ordered weights
    hid: "torch.Tensor | None" = None  # int64 [nh] global ids of the hidden neurons
    h: "torch.Tensor | None" = None  # float32 [nh] their activations (tanh, flush pending with a kernel)
    kernel: "tuple | None" = None  # the kernel's arguments (NumPy views of the above), once built
    world: "tuple | None" = None  # world_step's per-view arrays: (gp tensor, its NumPy view, agents, scratch)
    cycles: "tuple | None" = None  # world_step's cycle state (kernels.dnn_world_step), for the records of `world`


class DNNPolicy:
    """The batched controllers of `genomes` as a simulator policy (see module docstring).

    Agent b of the rollout is genome b, running in World task `task[b]`; `agents`
    in a call are distinct indices into that batch. Gives exactly the actions
    of `DenseDNNPolicy`, step by step, for every `agents` subsequence a rollout
    uses (hidden activations persist across steps and across subsets).

    Built once per batch (cheap next to a rollout; the structure in one compiled
    pass, kernels.dnn_structure, where the kernels are used): the input part of every
    target that matters (the outputs, and the hidden neurons that reach one)
    tabulated over each task's states, state-major so that a step reads one
    short run per agent; and for the recurrent agents (those with such hidden
    neurons), each target's recurrent inputs, as <= 2 (source, weight) pairs or,
    for targets with more, a dense slot-ordered row. A step is then ~17 small
    tensor ops whose size is the number of live targets, not
    batch × (hmax + outputs) × hmax; an agent without reaching hidden neurons
    costs one table read and its outputs' comparisons.

    `world_step` also finds agents whose episode has entered a cycle (`skip_cycles`):
    an agent's next steps depend only on its pose and its hidden activations, so once
    both equal what they were some steps before, the rest of its episode repeats those
    steps exactly; it is then done (`world_done`) and `world_finish` writes the rest.
    In searches about two thirds of the agent-steps are such repeats.
    """

    skip_cycles: bool = True  # whether world_step looks for cycles (False: every step is computed)

    def __init__(self, cfg: DNNConfig, genomes: Genomes, world: "World", task: torch.Tensor) -> None:
        w = genomes.weight
        dev = w.device
        b = len(genomes)
        h, ni, na = cfg.max_hidden, cfg.n_sensors + 1, cfg.n_actions
        live = genomes.hidden.any(0).nonzero()
        hmax = int(live.max()) + 1 if live.numel() else 0
        self._dense: "DenseDNNPolicy | None" = None
        if dev.type != "cpu" or b == 0:
            self._dense = DenseDNNPolicy(cfg, genomes, world, task)
            return
        self.hmax, self.n_actions, self.n_agents = hmax, na, b
        utask, inverse = torch.unique(task, return_inverse=True)
        states, lut = world.task_states(utask)
        tt = _task_tables(states, lut, cfg.n_sensors)
        self._lut = tt.lut
        self._n_states = tt.stride - 1
        self._lut_off = inverse * tt.stride + 1
        if tt.lut.numel() <= _I32_MAX:
            self._lut_off = self._lut_off.to(torch.int32)
        s_task = torch.tensor(tt.count, dtype=torch.int64, device=dev)  # S_u
        if kernels.enabled() and w.dtype == torch.float32:
            *arrays, top = kernels.dnn_structure(w.numpy(), hmax, ni, h, inverse.numpy(), s_task.numpy())
            st = _Structure(*map(torch.from_numpy, arrays), torch.tensor(top, dtype=torch.float32))
        else:
            st = _structure(w, hmax, ni, h, inverse, s_task)
        if not bool(st.top * (ni + hmax) < _SAFE_BOUND):  # NaN, or too large to be surely finite
            self._dense = DenseDNNPolicy(cfg, genomes, world, task)
            return
        self._neuron_agent, self._neuron_slot, self._rec_agents = st.neuron_agent, st.neuron_slot, st.rec_agents
        self._nh_all = nh = st.neuron_agent.numel()
        self._src, self._w2, self._rows3, self._w3, self._src3 = st.src, st.w2, st.rows3, st.w3, st.src3
        # Rows with no recurrent connection add 0 to their input part: a view leaves them out (the same
        # floats, up to the sign of a zero, which no action depends on: see the module docstring).
        self._rr_live = (st.w2 != 0).any(0)
        self._rr_live[st.rows3] = True
        self._h_all = torch.zeros(nh, device=dev)
        self._view: "_View | None" = None
        per_task, w_in = st.per_task, st.w_in
        self._tab = _table_buffer(self, int((per_task * s_task).sum()), dev)
        # The tables of at least TABLE_MIN states and columns, where MKL sums them in input order: each row
        # is summed so (kernels.table_row) by the step that first reads it (a search's agents
        # visit a fraction of their task's states); the others are torch.mm's, here.
        compiled = kernels.enabled() and kernels.in_order_tables() and dev.type == "cpu"
        ready = np.ones(self._lut.numel(), np.uint8)  # per lut entry: its table row is filled
        meta = np.zeros((len(tt.count), 5), np.int64)  # see kernels.fill_tables
        lo = off = 0
        for u, (c, s_u) in enumerate(zip(per_task.tolist(), tt.count)):
            meta[u, :4] = (off, c, lo, u * states.shape[1])
            if c and compiled and min(c, s_u) >= kernels.TABLE_MIN:
                meta[u, 4] = s_u
                ready[u * tt.stride : (u + 1) * tt.stride] = 0
            elif c:
                torch.mm(tt.bits[u, :s_u], w_in[lo : lo + c].t(), out=self._tab[off : off + s_u * c].view(s_u, c))
            lo += c
            off += s_u * c
        if compiled:
            w_t = w_in.t().contiguous().numpy()
            t_states = states.reshape(-1).to(torch.int32).numpy()
        else:
            w_t, t_states = np.zeros((1, 0), np.float32), np.zeros(0, np.int32)
        self._lazy = (ready, meta, w_t, t_states, tt.stride)  # kernels.fill_tables' rows still to fill
        index = torch.int32 if self._tab.numel() <= _I32_MAX else torch.int64
        self._cols = per_task[inverse].to(index)  # C_u of each agent's task: the stride of a state
        self._tbase = st.tbase.to(index)  # of each row
        self._kernel = kernels.enabled()
        self._width = kernels.sum_width() if self._kernel else 0
        self._world_np: "tuple | None" = None  # world_step's NumPy views of the World and the records
        self._cycle_log: list = []  # world_step's agents found in a cycle, from the views dropped

    def fill_tables(self) -> None:
        """Fill every row of the input-part tables now (a step fills the rows it reads when it first reads
        them): for reading the tables whole."""
        if self._dense is None and not self._lazy[0].all():
            kernels.fill_tables(self._tab.numpy(), self._lazy)

    # ------------------------------------------------------------------ views

    def _view_for(self, agents: torch.Tensor) -> _View:
        """The view of `agents`: the current one if unchanged, else a new one (state carried over)."""
        v = self._view
        if v is not None:
            if agents is v.agents and agents._version == v.version:
                return v
            if agents.shape == v.key.shape and agents.dtype == v.key.dtype and torch.equal(agents, v.key):
                v.agents, v.version = agents, agents._version
                return v
            if v.nh:
                h = F.hardshrink(v.h, _SHRINK) if self._kernel else v.h
                self._h_all.index_copy_(0, v.hid, h)
            self._log_cycles(v)
        v = self._make_view(agents)
        self._view = v
        return v

    def _make_view(self, agents: torch.Tensor) -> _View:
        if self._kernel:
            return self._make_view_kernel(agents)
        return self._make_view_eager(agents)

    def _make_view_kernel(self, agents: torch.Tensor) -> _View:
        """`_make_view_eager`'s view in one compiled pass (kernels.dnn_view): the same arrays."""
        hm = max(self.hmax, 1)
        arrays = kernels.dnn_view(
            agents.to(torch.int64).numpy(), self.n_agents, self.n_actions, self._neuron_agent.numpy(),
            self._lut_off.numpy(), self._tbase.numpy(), self._cols.numpy(), self._rec_agents.numpy(),
            self._src.numpy(), self._w2.numpy(), self._rows3.numpy(), self._src3.view(-1, hm).numpy(),
            self._w3.numpy(), self._rr_live.numpy(), self._h_all.numpy(),
        )  # fmt: skip
        off, row_pos, tbase, row_cols, hid, radd, src, w2, rows3, src3, w3, h = map(torch.from_numpy, arrays)
        return _View(
            key=agents.clone(), agents=agents, version=agents._version, off=off, row_pos=row_pos,
            tbase=tbase, row_cols=row_cols, nh=hid.numel(), nrr=radd.numel(), radd=radd, src=src, w2=w2,
            n3=rows3.numel(), rows3=rows3, src3=src3, w3=w3, hid=hid, h=h,
        )  # fmt: skip

    def _make_view_eager(self, agents: torch.Tensor) -> _View:
        dev = agents.device
        ag = agents.to(torch.int64)
        n, b, na, nh_all = ag.numel(), self.n_agents, self.n_actions, self._nh_all
        ks = torch.arange(na, device=dev)
        pos = torch.full((b,), -1, dtype=torch.int64, device=dev)
        pos[ag] = torch.arange(n, device=dev)
        hid = (pos[self._neuron_agent] >= 0).nonzero().squeeze(1)  # the present agents' neurons
        nh = hid.numel()
        rows = torch.cat([hid, (nh_all + ks[:, None] * b + ag).reshape(-1)])
        v = _View(
            key=agents.clone(),
            agents=agents,
            version=agents._version,
            off=self._lut_off[ag],
            row_pos=torch.cat([pos[self._neuron_agent[hid]], torch.arange(n, device=dev).repeat(na)]),
            tbase=self._tbase[rows],
            row_cols=self._cols[torch.cat([self._neuron_agent[hid], ag.repeat(na)])],
            nh=nh,
        )
        rec_pos = pos[self._rec_agents]
        present = (rec_pos >= 0).nonzero().squeeze(1)  # the present recurrent agents (local ids)
        n1_all = self._rec_agents.numel()
        if not present.numel():
            return v
        # Their recurrent rows: hidden ones, then outputs; and where their sums go.
        rr = torch.cat([hid, (nh_all + ks[:, None] * n1_all + present).reshape(-1)])
        radd = torch.cat([torch.arange(nh, device=dev), (nh + ks[:, None] * n + rec_pos[present]).reshape(-1)])
        live = self._rr_live[rr]  # only the rows with a recurrent connection
        rr, v.radd = rr[live], radd[live]
        v.nrr = rr.numel()
        v.hid = hid
        local = torch.zeros(nh_all, dtype=torch.int64, device=dev)
        local[hid] = torch.arange(nh, device=dev)  # other neurons (weight-0 padding only) -> 0
        nrr_all = self._w2.shape[1]
        v.src = local[self._src.view(2, nrr_all)[:, rr]].reshape(-1)
        v.w2 = self._w2[:, rr]
        rr_local = torch.full((nrr_all,), -1, dtype=torch.int64, device=dev)
        rr_local[rr] = torch.arange(rr.numel(), device=dev)
        keep3 = rr_local[self._rows3] >= 0
        v.rows3 = rr_local[self._rows3[keep3]]
        v.n3 = v.rows3.numel()
        v.src3 = local[self._src3.view(-1, max(self.hmax, 1))[keep3]].reshape(-1)
        v.w3 = self._w3[keep3]
        v.h = self._h_all.index_select(0, hid)
        return v

    # ------------------------------------------------------------------ step

    def _kernel_args(self, v: _View) -> tuple:
        """The compiled step's arguments for view v (NumPy views of its tensors, and work buffers)."""
        n, na = v.off.numel(), self.n_actions
        i64 = np.zeros(0, np.int64)
        rec = v.nrr > 0
        pre = torch.empty(v.tbase.numel(), dtype=torch.float32)
        h = v.h if v.h is not None else torch.zeros(0, dtype=torch.float32)
        v.h = h
        return (
            v.off.numpy(), self._lut.numpy(), self._tab.numpy(), self._lazy, v.tbase.numpy(),
            v.row_pos.numpy(), v.row_cols.numpy(), v.nh, n, na,
            v.radd.numpy() if rec else i64, v.src.numpy() if rec else i64,
            v.w2.numpy() if rec else np.zeros((2, 0), np.float32),
            v.rows3.numpy() if rec else i64, v.src3.numpy() if rec else i64,
            v.w3.numpy() if rec else np.zeros((0, 1), np.float32),
            max(self.hmax, 1), self._width, h.numpy(), np.float32(_SHRINK),
            np.empty(n, np.int64), pre.numpy(), np.empty(max(v.nrr, 1), np.float32),
            np.empty(max(self.hmax, 1), np.float32), pre,
        )  # fmt: skip

    def _kernel_step(self, v: _View, states: torch.Tensor) -> torch.Tensor:
        """The step as one compiled pass (kernels.dnn_step) and torch.tanh: the eager step's floats."""
        if v.kernel is None:
            v.kernel = self._kernel_args(v)
        if states.numel():  # the compiled step reads its tables unchecked: a bad state fails here, as eager would
            lo, hi = torch.aminmax(states)
            if int(lo) < -1 or int(hi) >= self._n_states:
                raise IndexError(f"sensor states must be in -1 to {self._n_states - 1}, got {int(lo)} to {int(hi)}")
        *args, pre = v.kernel
        out = np.empty(v.off.numel(), np.int64)
        kernels.dnn_step(states.numpy(), *args, out)
        if v.nh:
            torch.tanh(pre[: v.nh], out=v.h)
        return torch.from_numpy(out)

    @property
    def fused(self) -> bool:
        """Whether `world_step` can run (the compiled kernels are used for this batch)."""
        return self._dense is None and self._kernel

    def world_step(
        self,
        world: "World",
        gp: torch.Tensor,
        agents: torch.Tensor,
        rec_s: torch.Tensor,
        rec_a: torch.Tensor,
        t: int,
        t_end: "int | None" = None,
    ) -> None:
        """Whole rollout steps t .. t_end - 1 (default: step t) for `agents` in compiled passes
        (rollout's generic step, the same data).

        Each step senses at the global poses gp (int32, updated in place), acts as `__call__`
        would, records that step's states and actions at the agents' rows of the rollout's
        records (`rollout._record` layout), and moves. Several steps go in one kernel call
        where compiled code can call torch.tanh's own function (`kernels.vml_tanh`), one call
        and one `torch.tanh` per step otherwise; the floats are the same. Only when `fused`.
        """
        t_end = t + 1 if t_end is None else t_end
        v = self._view_for(agents)
        if v.kernel is None:
            v.kernel = self._kernel_args(v)
        if self._world_np is None or self._world_np[0] is not rec_s:
            self._world_np = (rec_s, world.sense.numpy(), world.step.numpy(), rec_s.numpy(), rec_a.numpy())
            self._cycle_log = []  # a new rollout
        if v.world is None or v.world[0] is not gp:
            n = v.off.numel()
            v.world = (gp, gp.numpy(), agents.numpy(), np.empty(n, np.int32), np.empty(n, np.int64))
            v.cycles = self._cycle_state(v) if self.skip_cycles else None
        _, sense, step, s_np, a_np = self._world_np
        _, gp_np, ag_np, st, acts = v.world
        cyc = v.cycles[1:] if v.cycles is not None else _NO_CYCLES
        if t_end > t + 1 and kernels.vml_tanh():  # the steps and their tanh in one call: the same floats
            kernels.dnn_world_steps(sense, step, gp_np, ag_np, s_np, a_np, t, t_end, st, acts, *cyc, *v.kernel[:-1])
            return
        for u in range(t, t_end):
            kernels.dnn_world_step(sense, step, gp_np, ag_np, s_np, a_np, u, st, acts, *cyc, *v.kernel[:-1])
            if v.nh:
                torch.tanh(v.kernel[-1][: v.nh], out=v.h)

    def _cycle_state(self, v: _View) -> "tuple | None":
        """Fresh cycle state for view v (kernels.dnn_world_step's arrays, after its done flags as a tensor),
        or None where an agent's hidden rows are not one run in agent order (then nothing is skipped)."""
        n = v.off.numel()
        pos = v.row_pos[: v.nh].numpy()
        if v.nh and bool((pos[1:] < pos[:-1]).any()):
            return None
        hstart = np.searchsorted(pos, np.arange(n + 1)).astype(np.int64)
        done = torch.zeros(n, dtype=torch.int8)
        return (
            done, hstart, done.numpy(), np.zeros(n, np.int32), np.full(n, -1, np.int64),
            np.full(n, kernels.CYCLE_EVERY, np.int64), np.zeros(max(v.nh, 1), np.float32), np.zeros(n, np.int64),
        )  # fmt: skip

    def _log_cycles(self, v: _View) -> None:
        """Keep what `world_finish` needs of view v's agents found in a cycle (before v is dropped)."""
        if v.cycles is None or v.world is None:
            return
        _, _, done, _, t_at, _, _, period = v.cycles
        at = done.nonzero()[0]
        if at.size:
            self._cycle_log.append((v.world[2][at], t_at[at], period[at], v.world[1][at]))
        v.cycles = None

    def world_done(self, agents: torch.Tensor) -> "torch.Tensor | None":
        """bool [n]: which of `agents` (the last `world_step`'s) are done because their episode cycles (they
        are neither recorded nor moved any more: `world_finish` writes the rest), or None if none is tracked."""
        v = self._view_for(agents)
        return v.cycles[0].bool() if v.cycles is not None else None

    def world_finish(self, world: "World", states: torch.Tensor, actions: torch.Tensor, final: torch.Tensor) -> None:
        """Complete the episodes of the agents found in a cycle by this rollout's `world_step` calls: their
        agent-major records states / actions [B, steps] from the step the cycle was found (repeating it),
        and their final poses (int32 `final`, by batch row)."""
        if self._view is not None:
            self._log_cycles(self._view)
        log, self._cycle_log = self._cycle_log, []
        self._world_np = None  # the next world_step is another rollout's
        if log:
            rows, t_at, period, pose = (np.concatenate(x) for x in zip(*log))
            arrays = (states.numpy(), actions.numpy(), rows, t_at, period, pose, world.step.numpy(), final.numpy())
            kernels.fill_cycles(*arrays)

    def __call__(self, states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        if self._dense is not None:
            return self._dense(states, agents)
        v = self._view_for(agents)
        if self._kernel:
            return self._kernel_step(v, states)
        loc = self._lut.index_select(0, v.off + states)
        pre = self._tab.index_select(0, torch.addcmul(v.tbase, loc.index_select(0, v.row_pos), v.row_cols))
        if v.nrr:
            g = v.h.index_select(0, v.src).view(2, -1) * v.w2
            r = g[0] + g[1]
            if v.n3:
                prev = v.h.index_select(0, v.src3).view(v.n3, -1)
                r.index_copy_(0, v.rows3, (v.w3 * prev).sum(1))
            pre.index_add_(0, v.radd, r)  # input part + recurrent sum, one addition each
        if v.nh:
            v.h = F.hardshrink(torch.tanh(pre[: v.nh]), _SHRINK)
        return _first_argmax(pre[v.nh :].view(self.n_actions, -1))
