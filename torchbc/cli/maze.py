"""The maze command line, `torchbc maze` (design §1–2).

Subcommands:

- `export`: tasks `--first-task K --tasks N` of a domain, one JSON object a
  line (the keys of `Maze.to_json`).
- `trace`: one episode of a seeded policy in one task (`--task K`), run through
  `torchbc.core.rollout.rollout`, with the pose before every action.
- `render`: a picture of one task (walls, trees, start, goal), optionally with
  a trace's trajectory drawn on it.

A task is chosen as everywhere in torchbc: by its index K within a split of the task
seeds (`--split test`, the default, as evaluate's tasks; `--split train`, as train's),
so `maze render --domain complex --task 0` draws evaluate's first complex test task.

Bad input (an unknown name, an index out of range, a missing folder, an unreadable
trace) prints one line `error: ...` to stderr and exits with status 2; outputs
are written to a temporary file in the target folder and moved into place, so a
failed run never leaves a partial file.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from collections.abc import Iterable, Iterator
from typing import IO

from torchbc.cli.common import Parser, run_main
from torchbc.core.trace import POLICIES, PROG, check_trace_matches, load_trace, run_trace
from torchbc.errors import UsageError, check_choice, check_int_range
from torchbc.fileio import write_atomic
from torchbc.maze.domains import DOMAINS, get_domain

MAX_SEED = (1 << 63) - 1
MAX_STEPS_LIMIT = 100_000

# --------------------------------------------------------------------------- parsing


def parse_seed(text: str, flag: str = "--seed") -> int:
    """A task or policy seed: a non-negative integer (decimal)."""
    if not re.fullmatch(r"\s*[+-]?\d+\s*", text):
        raise UsageError(f"{flag} {text!r} is not an integer; allowed: an integer 0 to {MAX_SEED}")
    value = int(text)
    if value < 0:
        raise UsageError(f"{flag} {value} is negative; allowed: an integer 0 to {MAX_SEED}")
    if value > MAX_SEED:
        raise UsageError(f"{flag} {value} is too large; allowed: an integer 0 to {MAX_SEED}")
    return value


SPLITS = ("test", "train")


def split_range(name: str):
    """The task seed range of split `name` (torchbc.experiment.tasks: TEST or TRAIN)."""
    from torchbc.experiment.tasks import TEST, TRAIN

    return {"test": TEST, "train": TRAIN}[check_choice("split", name, SPLITS)]


def task_seeds(split: str, first: int, count: int, flag: str) -> range:
    """The maze seeds of tasks `first` .. `first + count - 1` of `split` (a UsageError naming `flag` out of range)."""
    seeds = split_range(split)
    try:
        return seeds.seeds(first, count)
    except UsageError as e:
        raise UsageError(f"{flag}: {e}") from None


def check_max_steps(value: int) -> int:
    return check_int_range("--max-steps", value, 1, MAX_STEPS_LIMIT)


def check_out(path: str, flag: str = "--out") -> str:
    """`path` if a file may be written there: its folder exists and it is not a folder itself."""
    if not path:
        raise UsageError(f"{flag} is empty; allowed: a file path in an existing folder")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise UsageError(f"{flag} {path!r}: folder {folder!r} does not exist; allowed: a file in an existing folder")
    if os.path.isdir(path):
        raise UsageError(f"{flag} {path!r} is a folder; allowed: a file path")
    return path


# --------------------------------------------------------------------------- output


def _dumps(obj: object) -> str:
    return json.dumps(obj, separators=(",", ":"))


# --------------------------------------------------------------------------- export


def export_tasks(domain: str, seeds: Iterable[int], max_steps: int = 200) -> Iterator[dict]:
    """The export object (`Maze.to_json()`) of each task, in seed order."""
    d = get_domain(domain)
    for s in seeds:
        yield d.task(s, max_steps=max_steps).to_json()


# --------------------------------------------------------------------------- commands


def cmd_export(args: argparse.Namespace) -> None:
    get_domain(args.domain)
    seeds = task_seeds(args.split, args.first_task, args.tasks, "--first-task/--tasks")
    max_steps = check_max_steps(args.max_steps)
    out = check_out(args.out)

    def write(f: IO) -> None:
        for obj in export_tasks(args.domain, seeds, max_steps):
            f.write(_dumps(obj) + "\n")

    write_atomic(out, write)


def cmd_trace(args: argparse.Namespace) -> None:
    domain = get_domain(args.domain)
    seed = task_seeds(args.split, args.task, 1, "--task")[0]
    check_choice("policy", args.policy, list(POLICIES))
    policy_seed = parse_seed(args.policy_seed, "--policy-seed")
    max_steps = check_max_steps(args.max_steps)
    out = check_out(args.out)
    trace = run_trace(domain.task(seed, max_steps=max_steps), args.policy, policy_seed, max_steps)
    write_atomic(out, lambda f: f.write(_dumps(trace) + "\n"))


def cmd_render(args: argparse.Namespace) -> None:
    from torchbc.maze.render import check_format, render_maze, save_figure

    domain = get_domain(args.domain)
    seed = task_seeds(args.split, args.task, 1, "--task")[0]
    max_steps = check_max_steps(args.max_steps)
    out = check_out(args.out)
    fmt = check_format(out)
    trace = load_trace(args.trace) if args.trace is not None else None
    maze = domain.task(seed, max_steps=max_steps)
    if trace is not None:
        check_trace_matches(trace, maze, args.trace)
    try:
        fig = render_maze(maze, trace)
    except UsageError as e:
        raise UsageError(f"--trace {args.trace!r}: {e}" if trace is not None else str(e)) from None
    write_atomic(out, lambda f: save_figure(fig, f, fmt), binary=True)


# --------------------------------------------------------------------------- parser


class _Parser(Parser):
    """The shared one-line-error parser that takes `-3` as a value rather than an option, so that a negative
    task index or seed reaches its check and gets a message about it."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$")


def _domain_help() -> str:
    rows = []
    for d in DOMAINS.values():
        feats = [f"complexity >= {d.min_complexity}" if d.min_complexity else "any complexity"]
        feats += ["open" if d.open else "closed"] + (["forest"] if d.forest else [])
        rows.append(f"  {d.name:<22}{', '.join(feats)}")
    return "domains:\n" + "\n".join(rows)


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = _Parser(
        prog=PROG,
        description="Export, trace and render the generative maze tasks of torchbc (design §1-2).\n"
        "A task is fixed by (domain, seed): the same pair gives the same maze everywhere. Tasks are chosen by\n"
        "their index within a split of the seeds (--split test, the default, or train), as in train and evaluate.",
        epilog=_domain_help() + "\n\nBad input prints one 'error: ...' line and exits with status 2.",
        formatter_class=fmt,
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    def common(sp: argparse.ArgumentParser, out_help: str) -> None:
        sp.add_argument("--domain", required=True, metavar="D", help="domain name (see the list below)")
        sp.add_argument(
            "--max-steps",
            type=int,
            default=200,
            metavar="N",
            help="episode length the task is built for; open mazes materialise cells within N+1 of the "
            "start (default: 200)",
        )
        sp.add_argument(
            "--split",
            default="test",
            metavar="test|train",
            help="which task seeds the task indices count in: test (evaluate's, the default) or train (train's)",
        )
        sp.add_argument("--out", required=True, metavar="FILE", help=out_help)

    e = sub.add_parser(
        "export",
        formatter_class=fmt,
        epilog=_domain_help(),
        help="write tasks as JSON lines",
        description="Write one JSON object a line for tasks K .. K+N-1 (--first-task K, --tasks N) of --domain.\n"
        "Keys: domain, seed, walls ([x, y] wall cells: internal walls and what is left of the ring),\n"
        "trees ([x, y] within extent), extent ([xmin, ymin, xmax, ymax], inclusive), start, heading\n"
        "(N/E/S/W), goal, complexity (moves on a shortest start-goal path).",
    )
    common(e, "output file (JSON lines); written atomically")
    e.add_argument("--first-task", type=int, default=0, metavar="K", help="index of the first task (default: 0)")
    e.add_argument("--tasks", type=int, required=True, metavar="N", help="how many tasks (1 or more)")
    e.set_defaults(func=cmd_export)

    t = sub.add_parser(
        "trace",
        formatter_class=fmt,
        epilog=_domain_help() + f"\n\npolicies: {', '.join(POLICIES)}",
        help="record one episode of a seeded policy",
        description="Run one episode of a policy in the task (--domain, --task) through torchbc.core.rollout.rollout\n"
        "and write {maze, policy, policy_seed, max_steps, steps, final, success} as JSON. Each step is\n"
        "{x, y, heading, state, action}: the pose at which the sensor state was read, before the\n"
        "action (0 left, 1 right, 2 forward). 'random' draws each action uniformly from {0, 1, 2}\n"
        "with a torch.Generator seeded by --policy-seed.",
    )
    common(t, "output file (JSON); written atomically")
    t.add_argument("--task", type=int, required=True, metavar="K", help="index of the task in --split")
    t.add_argument(
        "--policy", default="random", metavar="NAME", help=f"policy to run: {', '.join(POLICIES)} (default: random)"
    )
    t.add_argument(
        "--policy-seed", default="0", metavar="S", help="seed of the policy's random draws (integer >= 0, default: 0)"
    )
    t.set_defaults(func=cmd_trace)

    r = sub.add_parser(
        "render",
        formatter_class=fmt,
        epilog=_domain_help(),
        help="draw a task (and a trajectory) as an image",
        description="Draw the task (--domain, --task) like the paper's Figure 3: walls dark, trees green,\n"
        "start as a triangle pointing along the heading, goal as a star. Open mazes show the box plus a\n"
        "margin, grown to hold the trajectory of --trace (a file written by 'trace' for the same task).\n"
        "The format follows the --out suffix (.png, .svg or .pdf).",
    )
    common(r, "output image (.png, .svg or .pdf); written atomically")
    r.add_argument("--task", type=int, required=True, metavar="K", help="index of the task in --split")
    r.add_argument(
        "--trace", metavar="FILE", help="trace file whose trajectory to draw (from 'trace', same domain and task)"
    )
    r.set_defaults(func=cmd_render)
    return p


def main(argv: "list[str] | None" = None) -> int:
    """Run the command line; returns the exit status (0 ok, 2 bad input)."""

    def body() -> int:
        args = build_parser().parse_args(argv)
        args.func(args)
        return 0

    return run_main(body, interrupted="error: interrupted")
