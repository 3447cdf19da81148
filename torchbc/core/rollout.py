"""Stepping episodes: `rollout` runs one episode per agent of a batch in a World (design §3.2).

Every step is table lookups and the policy: the state of each agent's pose, the
action, the pose it leads to. A plain `TablePolicy` takes a fast path that reads
its table directly and steps large batches in chunks; every other policy goes
through the generic path. Both record exactly the same episodes.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch

from torchbc import kernels
from torchbc.core.sim import Episodes, Policy, TablePolicy, World
from torchbc.errors import UsageError
from torchbc.sensors import PAD_ACTION, PAD_STATE

_CHECK_EVERY = 8  # steps between checks for finished agents (each check syncs)
_INDEX_DTYPES = (torch.int8, torch.uint8, torch.int16, torch.int32, torch.int64)
_WORDS = {1: torch.int8, 2: torch.int16, 4: torch.int32, 8: torch.int64}
_GRAIN = 32768  # ATen's grain size: a smaller CPU op runs on the calling thread
_CHUNK = 4096  # most agents the table fast path steps together on the CPU
_TABLE_BLOCK = 256  # agents the compiled table path steps together (kernels.table_rollout)
_GOAL_ZERO: "weakref.WeakKeyDictionary[World, torch.Tensor | None]" = weakref.WeakKeyDictionary()


def _record(steps: int, b: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """An uninitialised record of `steps` x `b` values, stored [steps / k, b, k].

    k consecutive steps of one agent share one 8-byte word (k = 8 / itemsize,
    halved until it divides `steps`), so turning the time-major record into the
    agent-major result moves words rather than single values (`_agent_major`).
    """
    k = 8 // torch.empty((), dtype=dtype).element_size()
    while steps % k:
        k //= 2
    return torch.empty((steps // k, b, k), dtype=dtype, device=device)


def _step(rec: torch.Tensor, t: int) -> torch.Tensor:
    """The [b] (strided) view of step t of a `_record`."""
    k = rec.shape[2]
    return rec[t // k, :, t % k]


def _fill_from(rec: torch.Tensor, t0: int, value: int) -> None:
    """Set steps t0.. of a `_record` to `value`."""
    k = rec.shape[2]
    first = -(-t0 // k)
    for t in range(t0, min(first * k, rec.shape[0] * k)):
        _step(rec, t).fill_(value)
    rec[first:].fill_(value)


def _agent_major(rec: torch.Tensor, out: "torch.Tensor | None" = None) -> torch.Tensor:
    """The [b, steps] copy of a `_record`, written into `out` (contiguous) if given.

    On the CPU the copy goes in blocks of agents, each below ATen's grain size,
    so that it runs on the calling thread (a table fast path worker copies its
    own agents).
    """
    n, b, k = rec.shape
    word = _WORDS[k * rec.element_size()]
    if out is None:
        out = torch.empty((b, n * k), dtype=rec.dtype, device=rec.device)
    src, dst = rec.view(word)[:, :, 0], out.view(word)
    block = max(1, _GRAIN // max(n, 1)) if rec.device.type == "cpu" else max(b, 1)
    for b0 in range(0, b, block):
        dst[b0 : b0 + block].copy_(src[:, b0 : b0 + block].t())
    return out


def _goal_zero_sense(world: World) -> "torch.Tensor | None":
    """world.sense with 0 instead of -1 on the goal (cached per World), or None if some state is 0.

    No sensor state is 0 off the goal (exactly one goal slice fires there), so 0
    marks the goal; unlike -1 it is also a valid column of a policy table.
    """
    if world not in _GOAL_ZERO:
        sense = world.sense
        _GOAL_ZERO[world] = None if bool((sense == 0).any()) else torch.where(sense < 0, 0, sense)
    return _GOAL_ZERO[world]


def _table_fast_path(policy: object, world: World, b: int) -> "torch.Tensor | None":
    """The flat action table the table fast path reads for `policy`, or None to use the generic path.

    Only a plain TablePolicy qualifies (a subclass may act differently), on the
    World's device, with a row per agent and a column per sensor state, small
    enough for int32 indices. An int8 table is read as it is (a view); any other
    table through the int32 copy TablePolicy itself reads.
    """
    if type(policy) is not TablePolicy:
        return None
    table = policy.table
    ok = (
        table.device == world.device
        and table.shape[0] >= b
        and table.shape[1] >= world.n_states
        and table.dtype in _INDEX_DTYPES + (torch.bool,)
        and table.numel() < (1 << 31)
    )
    if not ok or _goal_zero_sense(world) is None:
        return None
    if table.dtype in (torch.int8, torch.uint8) and table.is_contiguous():
        return table.view(torch.int8).reshape(-1)
    return policy.flat


def _run_table(
    sense0: torch.Tensor,
    nxt: torch.Tensor,
    flat: torch.Tensor,
    n_cols: int,
    gpose: torch.Tensor,
    first_row: int,
    max_steps: int,
    compact_below: float,
    states_out: torch.Tensor,
    actions_out: torch.Tensor,
    final_out: torch.Tensor,
) -> None:
    """The table fast path for one chunk of agents: table rows first_row.., starting at `gpose`.

    The same episodes as the generic path with `TablePolicy.__call__`, in
    three gathers and two additions a step, all on int32 indices, written in
    place: the state of each pose (0 on the goal, `_goal_zero_sense`), the
    action at row `agent`, column `state` of the flat table (on the goal any
    column's action: the goal's poses lead to themselves whatever the action),
    and the pose it leads to (`nxt`, the World's step table). Writes the
    chunk's agent-major states and actions (goal steps still to be fixed by
    `_episodes`) and final poses into the given views.
    """
    dev, b = gpose.device, gpose.shape[0]
    states = _record(max_steps, b, torch.int32, dev)
    actions = _record(max_steps, b, torch.int8, dev)
    gp = gpose.clone()
    rowbase = torch.arange(first_row * n_cols, (first_row + b) * n_cols, n_cols, dtype=torch.int32, device=dev)
    idx, gi = torch.empty_like(gp), torch.empty_like(gp)
    direct = flat.dtype == torch.int8  # else actions are gathered as int32 and converted
    agents = None  # chunk indices (int64) of the agents still stepped, once compacted
    for t in range(max_steps):
        st, at = _step(states, t), _step(actions, t)
        if agents is None:
            s = torch.index_select(sense0, 0, gp, out=st)
        else:
            s = torch.index_select(sense0, 0, gp)
        if t and t % _CHECK_EVERY == 0:
            running = s != 0
            n_run = int(running.sum())
            if n_run == 0:
                if agents is None:
                    _fill_from(states, t + 1, 0)
                break
            if n_run < compact_below * running.shape[0]:
                if agents is None:  # row t is written in full; later rows only for the stepped agents
                    _fill_from(states, t + 1, 0)
                    agents = torch.arange(b, device=dev)
                    st = None
                keep = running.nonzero().squeeze(1)
                done = (~running).nonzero().squeeze(1)
                final_out[agents[done]] = gp[done]
                agents, gp, s, rowbase = agents[keep], gp[keep], s[keep], rowbase[keep]
                idx, gi = idx[:n_run], gi[:n_run]
        if agents is None:
            torch.add(s, rowbase, out=idx)
            if direct:
                a = torch.index_select(flat, 0, idx, out=at)
            else:
                a = at.copy_(torch.index_select(flat, 0, idx))
        else:
            if st is not None:
                st.index_copy_(0, agents, s)
            st = None
            a = torch.index_select(flat, 0, torch.add(s, rowbase, out=idx))
            at.index_copy_(0, agents, a.to(torch.int8))
        torch.index_select(nxt, 0, torch.add(a, gp, alpha=3, out=gi), out=gp)
    if agents is None:
        final_out.copy_(gp)
    else:
        final_out[agents] = gp
    _agent_major(states, states_out)
    _agent_major(actions, actions_out)


def _run_policy(
    world: World,
    policy: "Policy | Callable[[torch.Tensor, torch.Tensor], torch.Tensor]",
    gpose: torch.Tensor,
    states: torch.Tensor,
    actions: torch.Tensor,
    final: torch.Tensor,
    max_steps: int,
    compact_below: float,
) -> None:
    """The generic path: any policy, asked once a step with int32 states and int64 agent indices."""
    dev = gpose.device
    b = gpose.shape[0]
    sense, nxt = world.sense, world.step
    gp = gpose
    agents = torch.arange(b, device=dev)  # batch indices of the agents still stepped
    compacted = False
    for t in range(max_steps):
        s = torch.index_select(sense, 0, gp)
        if t and t % _CHECK_EVERY == 0:
            running = s >= 0
            n_run = int(running.sum())
            if n_run == 0:
                if not compacted:
                    _fill_from(states, t, PAD_STATE)
                break
            if n_run < compact_below * running.shape[0]:
                if not compacted:
                    _fill_from(states, t, PAD_STATE)
                    compacted = True
                keep = running.nonzero().squeeze(1)
                done = (~running).nonzero().squeeze(1)
                final[agents[done]] = gp[done]
                agents, gp, s = agents[keep], gp[keep], s[keep]
        a = policy(s, agents)
        if a.dtype not in _INDEX_DTYPES:
            a = a.to(torch.int32)
        if compacted:
            _step(states, t).index_copy_(0, agents, s)
            _step(actions, t).index_copy_(0, agents, a.to(torch.int8))
        else:
            _step(states, t).copy_(s)
            _step(actions, t).copy_(a)
        gp = torch.index_select(nxt, 0, torch.add(a, gp, alpha=3))
    if compacted:
        final[agents] = gp
    else:
        final.copy_(gp)


def _chunks(b: int, device: torch.device) -> tuple[list[int], int]:
    """How the table fast path splits the batch: chunk bounds, and the worker threads that step them.

    On the CPU a chunk holds at most _CHUNK agents, stepped together from start
    to end: their rows of the policy table and their records then stay in
    cache, and every op of the step loop is below ATen's grain size, so it
    runs on the calling thread (a parallel region per op costs more than it
    saves, and far more on a busy machine). With several torch threads, up to
    that many workers step disjoint chunks at once.
    """
    if device.type != "cpu":
        return [0, b], 1
    n = max(1, -(-b // _CHUNK))
    return [b * i // n for i in range(n + 1)], max(1, min(torch.get_num_threads(), n))


def rollout(
    world: World,
    task: torch.Tensor,
    policy: "Policy | Callable[[torch.Tensor, torch.Tensor], torch.Tensor]",
    max_steps: int = 200,
    compact_below: float = 0.5,
) -> Episodes:
    """Run one episode per entry of `task` (int64 [B], indices into the World's tasks).

    Each episode starts at its maze's start pose and lasts at most `max_steps`
    steps, ending as soon as the agent stands on the goal. Every step is two
    table lookups and the policy: the state of each agent's pose, then the pose
    its action leads to. An agent on the goal senses -1 and never moves again, so
    its actions are ignored; every few steps, once fewer than `compact_below` of
    the batch are still running, finished agents are dropped from the work.

    The policy is called as `policy(states, agents)` with int32 states and int64
    batch indices. A policy with a true `whole_episodes` (a `DNNPolicy` on the CPU)
    runs every episode itself (`policy.run_episodes`). A `TablePolicy` is not called at all: its table is read by
    a fast path (`_run_table`) that gives the same episodes; on the CPU it steps
    large batches on up to `torch.get_num_threads()` threads (`_chunks`), so on
    a machine busy with other work `torch.set_num_threads(1)` can be faster.
    """
    dev = world.device
    task = task.to(device=dev, dtype=torch.int64)
    b = task.shape[0]
    built_for = min(m.max_steps for m in world.mazes)
    if not 1 <= max_steps <= built_for:
        raise UsageError(f"max_steps={max_steps} is out of range; allowed: 1 to {built_for} (the mazes' extent)")
    ppt = world.poses_per_task
    gpose = (task * ppt + world.start_pose[task]).to(torch.int32)
    final = torch.empty_like(gpose)
    if getattr(policy, "whole_episodes", False):  # a DNNPolicy on the CPU: every episode in one kernel call
        states, actions, final, length = policy.run_episodes(world.sense, world.step, gpose, max_steps)
        return _episodes(world, task, states, actions, final, max_steps, length)
    flat = _table_fast_path(policy, world, b)
    if flat is None:
        states = _record(max_steps, b, torch.int32, dev)
        actions = _record(max_steps, b, torch.int8, dev)
        _run_policy(world, policy, gpose, states, actions, final, max_steps, compact_below)
        states, actions = _agent_major(states), _agent_major(actions)
        return _episodes(world, task, states, actions, final, max_steps)
    states = torch.empty((b, max_steps), dtype=torch.int32, device=dev)
    actions = torch.empty((b, max_steps), dtype=torch.int8, device=dev)
    sense0, n_cols = _goal_zero_sense(world), policy.table.shape[1]
    bounds, workers = _chunks(b, dev)

    compiled = dev.type == "cpu" and kernels.enabled()

    def run(lo: int, hi: int) -> None:
        chunk = (states[lo:hi], actions[lo:hi], final[lo:hi])
        if compiled:  # the same episodes in one compiled pass (no GIL held: threads step chunks at once)
            arrays = (sense0.numpy(), world.step.numpy(), flat.numpy(), n_cols, gpose[lo:hi].numpy(), lo, max_steps)
            kernels.table_rollout(*arrays, *(x.numpy() for x in chunk), _TABLE_BLOCK)
        else:
            _run_table(sense0, world.step, flat, n_cols, gpose[lo:hi], lo, max_steps, compact_below, *chunk)

    chunks = list(zip(bounds, bounds[1:]))
    if workers == 1:
        for lo, hi in chunks:
            run(lo, hi)
    else:
        inference = torch.is_inference_mode_enabled()

        def work(mine: list[tuple[int, int]]) -> None:
            with torch.inference_mode(inference):
                for lo, hi in mine:
                    run(lo, hi)

        with ThreadPoolExecutor(workers - 1) as pool:  # and this thread
            others = [pool.submit(work, chunks[w::workers]) for w in range(1, workers)]
            work(chunks[::workers])
            for f in others:
                f.result()
    return _episodes(world, task, states, actions, final, max_steps)


def _episodes(
    world: World,
    task: torch.Tensor,
    states: torch.Tensor,
    actions: torch.Tensor,
    final: torch.Tensor,
    max_steps: int,
    length: "torch.Tensor | None" = None,
) -> Episodes:
    """Episodes from agent-major records whose steps on and after the goal are not yet padded, unless
    `length` is given (then they are, and length holds the steps taken).

    Those steps hold a state <= 0 (-1 from the generic path, 0 from the table
    fast path) and any action. Only an agent that reached the goal has such
    steps (the others ran all `max_steps` steps), so only its rows are fixed.
    """
    b = task.shape[0]
    success = torch.index_select(world.sense, 0, final) < 0
    rows = success.nonzero().squeeze(1) if length is None else success.new_zeros(0, dtype=torch.int64)
    if length is None:
        length = torch.full((b,), max_steps, dtype=torch.int64, device=task.device)
    if rows.numel():
        s, a = states[rows], actions[rows]
        ended = s <= 0
        states[rows] = s.masked_fill_(ended, PAD_STATE)
        actions[rows] = a.masked_fill_(ended, PAD_ACTION)
        length[rows] = (~ended).sum(dim=1)
    x, y, hd = world.pose_xy(final.to(torch.int64) - task * world.poses_per_task)
    return Episodes(
        states=states,
        actions=actions,
        length=length,
        final_xy=torch.stack([x, y], dim=1),
        final_heading=hd,
        success=success,
        success_step=torch.where(success, length, -1),
        task=task,
    )
