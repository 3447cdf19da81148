"""The maze command line, `python -m torchbc.maze` (design §1–2).

Subcommands:

- `export`: the tasks of a domain for a half-open seed range, one JSON object a
  line (the keys of `Maze.to_json`).
- `trace`: one episode of a seeded policy in one task, run through
  `torchbc.core.rollout.rollout`, with the pose before every action.
- `render`: a picture of one task (walls, trees, start, goal), optionally with
  a trace's trajectory drawn on it.

Bad input (an unknown name, a malformed range, a missing folder, an unreadable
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


def parse_seed_range(text: str, flag: str = "--seeds") -> range:
    """`A:B`, the half-open seed range A, A+1, ..., B-1 (needs 0 <= A < B)."""
    m = re.fullmatch(r"\s*([+-]?\d+)\s*:\s*([+-]?\d+)\s*", text)
    if m is None:
        raise UsageError(f"{flag} {text!r} is not a seed range; allowed: A:B with integers 0 <= A < B (seeds A..B-1)")
    a, b = int(m.group(1)), int(m.group(2))
    if a < 0 or b < 0:
        raise UsageError(f"{flag} {text!r} has a negative seed; allowed: A:B with integers 0 <= A < B")
    if b > MAX_SEED + 1:
        raise UsageError(f"{flag} {text!r} goes past the largest seed; allowed: B <= {MAX_SEED + 1}")
    if a >= b:
        raise UsageError(f"{flag} {text!r} is empty; allowed: A:B with A < B (half-open: seeds A..B-1)")
    return range(a, b)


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
    seeds = parse_seed_range(args.seeds)
    max_steps = check_max_steps(args.max_steps)
    out = check_out(args.out)

    def write(f: IO) -> None:
        for obj in export_tasks(args.domain, seeds, max_steps):
            f.write(_dumps(obj) + "\n")

    write_atomic(out, write)


def cmd_trace(args: argparse.Namespace) -> None:
    domain = get_domain(args.domain)
    seed = parse_seed(args.seed, "--seed")
    check_choice("policy", args.policy, list(POLICIES))
    policy_seed = parse_seed(args.policy_seed, "--policy-seed")
    max_steps = check_max_steps(args.max_steps)
    out = check_out(args.out)
    trace = run_trace(domain.task(seed, max_steps=max_steps), args.policy, policy_seed, max_steps)
    write_atomic(out, lambda f: f.write(_dumps(trace) + "\n"))


def cmd_render(args: argparse.Namespace) -> None:
    from torchbc.maze.render import check_format, render_maze, save_figure

    domain = get_domain(args.domain)
    seed = parse_seed(args.seed, "--seed")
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
    """The shared one-line-error parser that also takes `-3:5` as a value rather than an
    option, so that a negative seed range reaches `parse_seed_range` and gets a message about seeds.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\d+(:[+-]?\d+)?$|^-\d*\.\d+$")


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
        "A task is fixed by (domain, seed): the same pair gives the same maze everywhere.",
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
        sp.add_argument("--out", required=True, metavar="FILE", help=out_help)

    e = sub.add_parser(
        "export",
        formatter_class=fmt,
        epilog=_domain_help(),
        help="write tasks as JSON lines",
        description="Write one JSON object per line for each task of --domain with a seed in --seeds.\n"
        "Keys: domain, seed, walls ([x, y] wall cells: internal walls and what is left of the ring),\n"
        "trees ([x, y] within extent), extent ([xmin, ymin, xmax, ymax], inclusive), start, heading\n"
        "(N/E/S/W), goal, complexity (moves on a shortest start-goal path).",
    )
    common(e, "output file (JSON lines); written atomically")
    e.add_argument(
        "--seeds", required=True, metavar="A:B", help="half-open seed range: seeds A, A+1, ..., B-1 (0 <= A < B)"
    )
    e.set_defaults(func=cmd_export)

    t = sub.add_parser(
        "trace",
        formatter_class=fmt,
        epilog=_domain_help() + f"\n\npolicies: {', '.join(POLICIES)}",
        help="record one episode of a seeded policy",
        description="Run one episode of a policy in the task (--domain, --seed) through torchbc.core.rollout.rollout\n"
        "and write {maze, policy, policy_seed, max_steps, steps, final, success} as JSON. Each step is\n"
        "{x, y, heading, state, action}: the pose at which the sensor state was read, before the\n"
        "action (0 left, 1 right, 2 forward). 'random' draws each action uniformly from {0, 1, 2}\n"
        "with a torch.Generator seeded by --policy-seed.",
    )
    common(t, "output file (JSON); written atomically")
    t.add_argument("--seed", required=True, metavar="S", help="task seed (integer >= 0)")
    t.add_argument(
        "--policy", default="random", metavar="NAME", help=f"policy to run: {', '.join(POLICIES)} (default: random)"
    )
    t.add_argument(
        "--policy-seed", default="0", metavar="K", help="seed of the policy's random draws (integer >= 0, default: 0)"
    )
    t.set_defaults(func=cmd_trace)

    r = sub.add_parser(
        "render",
        formatter_class=fmt,
        epilog=_domain_help(),
        help="draw a task (and a trajectory) as an image",
        description="Draw the task (--domain, --seed) like the paper's Figure 3: walls dark, trees green,\n"
        "start as a triangle pointing along the heading, goal as a star. Open mazes show the box plus a\n"
        "margin, grown to hold the trajectory of --trace (a file written by 'trace' for the same task).\n"
        "The format follows the --out suffix (.png, .svg or .pdf).",
    )
    common(r, "output image (.png, .svg or .pdf); written atomically")
    r.add_argument("--seed", required=True, metavar="S", help="task seed (integer >= 0)")
    r.add_argument(
        "--trace", metavar="FILE", help="trace file whose trajectory to draw (from 'trace', same domain and seed)"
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


if __name__ == "__main__":
    raise SystemExit(main())
