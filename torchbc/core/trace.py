"""One episode of a seeded policy in one task, as a trace object (what `torchbc maze trace` writes).

A trace is `{maze, policy, policy_seed, max_steps, steps, final, success}`;
each step is `{x, y, heading, state, action}`, the pose at which the sensor
state was read, before the action. `replay` recovers the poses from the
recorded states and actions alone, checking them against the maze, and
`load_trace` / `check_trace_matches` read a trace file back for rendering.
"""

from __future__ import annotations

import json
from collections.abc import Callable

from torchbc.errors import UsageError, check_choice
from torchbc.maze.generate import FREE, Maze
from torchbc.sensors import (
    ACTION_FORWARD,
    ACTION_LEFT,
    ACTION_RIGHT,
    HEADING_VECTORS,
    HEADINGS,
    N_ACTIONS,
    front_blocked,
)

PROG = "torchbc maze"  # the command that writes trace files


class RandomPolicy:
    """Actions drawn i.i.d. uniformly from {left, right, forward}, one draw per agent per step.

    The draws come from a CPU `torch.Generator` seeded by `seed`, so an episode
    depends only on (task, seed).
    """

    def __init__(self, seed: int) -> None:
        import torch

        self._torch = torch
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, states, agents):
        a = self._torch.randint(0, N_ACTIONS, (states.shape[0],), generator=self.generator, dtype=self._torch.int64)
        return a.to(states.device)


POLICIES: dict[str, Callable[[int], Callable]] = {"random": RandomPolicy}
"""Policies `trace` can run, by name: each is built from the --policy-seed."""


def replay(maze: Maze, states: list[int], actions: list[int]) -> list[tuple[int, int, int]]:
    """Poses (x, y, heading index) before each action and after the last one.

    Starts at the maze's start pose. A forward move happens iff the recorded
    state says the cell ahead is free (`torchbc.sensors.front_blocked`); the maze's
    cell ahead is checked to agree with those bits.

    Returns len(actions) + 1 poses.
    """
    x, y = maze.start
    h = maze.heading
    poses = [(x, y, h)]
    for t, (s, a) in enumerate(zip(states, actions)):
        dx, dy = HEADING_VECTORS[h]
        blocked = front_blocked(s)
        if blocked != (maze.cell(x + dx, y + dy) != FREE):
            raise RuntimeError(
                f"step {t}: recorded state {s} says the cell ahead of ({x}, {y}) facing {HEADINGS[h]} is "
                f"{'blocked' if blocked else 'free'}, but the maze says otherwise"
            )
        if a == ACTION_LEFT:
            h = (h - 1) % 4
        elif a == ACTION_RIGHT:
            h = (h + 1) % 4
        elif a == ACTION_FORWARD:
            if not blocked:
                x, y = x + dx, y + dy
        else:
            raise RuntimeError(f"step {t}: recorded action {a} is not 0, 1 or 2")
        poses.append((x, y, h))
    return poses


def run_trace(maze: Maze, policy: str = "random", policy_seed: int = 0, max_steps: int = 200) -> dict:
    """One episode of `policy` in `maze`, through `torchbc.core.rollout.rollout`, as the trace object.

    The steps' poses are rebuilt from the recorded (state, action) pairs by
    `replay` and checked against the simulator's final cell and success.
    """
    import torch

    from torchbc.core.rollout import rollout
    from torchbc.core.sim import World

    check_choice("policy", policy, list(POLICIES))
    world = World.from_mazes([maze])
    ep = rollout(world, torch.zeros(1, dtype=torch.int64), POLICIES[policy](policy_seed), max_steps=max_steps)
    n = int(ep.length[0])
    states = [int(v) for v in ep.states[0, :n].tolist()]
    actions = [int(v) for v in ep.actions[0, :n].tolist()]
    poses = replay(maze, states, actions)
    final = [int(v) for v in ep.final_xy[0].tolist()]
    success = bool(ep.success[0])
    if list(poses[-1][:2]) != final:
        raise RuntimeError(f"replayed actions end at {list(poses[-1][:2])}, but the simulator ended at {final}")
    if success != (final == list(maze.goal)):
        raise RuntimeError(f"simulator success={success} but final cell {final} vs goal {list(maze.goal)}")
    return {
        "maze": maze.to_json(),
        "policy": policy,
        "policy_seed": policy_seed,
        "max_steps": max_steps,
        "steps": [
            {"x": px, "y": py, "heading": HEADINGS[ph], "state": s, "action": a}
            for (px, py, ph), s, a in zip(poses, states, actions)
        ],
        "final": final,
        "success": success,
    }


def load_trace(path: str, flag: str = "--trace") -> dict:
    """Read and check a trace file written by `trace`; any problem is a `UsageError`."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise UsageError(f"{flag} {path!r} cannot be read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise UsageError(
            f"{flag} {path!r} is not a text (JSON) file; allowed: a file written by '{PROG} trace'"
        ) from None
    try:
        trace = json.loads(text)
    except json.JSONDecodeError as e:
        raise UsageError(
            f"{flag} {path!r} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno}); "
            f"allowed: a file written by '{PROG} trace'"
        ) from None

    def bad(what: str) -> UsageError:
        return UsageError(f"{flag} {path!r} is not a trace: {what}; allowed: a file written by '{PROG} trace'")

    def is_int(v: object) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    if not isinstance(trace, dict):
        raise bad("the top level is not an object")
    for key in ("maze", "steps", "final", "success"):
        if key not in trace:
            raise bad(f"missing key {key!r}")
    maze = trace["maze"]
    if not isinstance(maze, dict) or not isinstance(maze.get("domain"), str) or not is_int(maze.get("seed")):
        raise bad("'maze' lacks a domain name and an integer seed")
    if not isinstance(trace["steps"], list):
        raise bad("'steps' is not a list")
    for i, st in enumerate(trace["steps"]):
        if not isinstance(st, dict) or not all(is_int(st.get(k)) for k in ("x", "y", "action")):
            raise bad(f"step {i} lacks integer x, y and action")
        if st.get("heading") not in HEADINGS or st["action"] not in (0, 1, 2):
            raise bad(f"step {i} has heading {st.get('heading')!r} / action {st['action']!r}")
    final = trace["final"]
    if not (isinstance(final, list) and len(final) == 2 and all(is_int(v) for v in final)):
        raise bad("'final' is not [x, y]")
    if not isinstance(trace["success"], bool):
        raise bad("'success' is not true/false")
    return trace


def check_trace_matches(trace: dict, maze: Maze, path: str, flag: str = "--trace") -> None:
    """Raise a `UsageError` unless `trace` was recorded in `maze`."""
    tm = trace["maze"]
    if tm["domain"] != maze.domain or tm["seed"] != maze.seed:
        raise UsageError(
            f"{flag} {path!r} is for domain {tm['domain']!r} seed {tm['seed']}, "
            f"not --domain {maze.domain!r} --seed {maze.seed}; allowed: the domain and seed the trace was made in"
        )
    ref = maze.to_json()
    for key in ("walls", "start", "heading", "goal"):
        if key in tm and tm[key] != ref[key]:
            raise UsageError(
                f"{flag} {path!r}: its maze's {key} differ from domain {maze.domain!r} seed {maze.seed} "
                f"as generated now; allowed: a trace made with this version of torchbc"
            )
