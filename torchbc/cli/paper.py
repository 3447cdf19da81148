"""The paper's whole experiment in one command (design §8, Figure 6):

    torchbc paper run --tasks 200 --out runs/paper

trains BCs on the three sources (Complex; Simple Forest and Simple Open Forest),
evaluates every method on the six targets with the right sources for each, and
writes one combined figure (a panel per target) and one table. Every step is a
`torchbc train` / `torchbc evaluate` run in its own folder under --out, so an interrupted
experiment continues where it stopped when the same command is run again.

    torchbc paper combine --out DIR EVAL_DIR [EVAL_DIR ...]

makes the combined figure, table and summary from finished single-target
evaluations (e.g. targets run on different machines).

    torchbc paper relocate DIR --from OLD

after moving an experiment folder (e.g. `mv runs/paper results/paper`), rewrites the
learned-BC paths its evaluations recorded from OLD to DIR, so that it resumes and extends
in its new place (`torchbc.experiment.relocate`).
"""

from __future__ import annotations

import argparse
import os
import sys

from torchbc.cli.common import Parser, run_main
from torchbc.errors import UsageError, check_int_range
from torchbc.experiment.methods import PAPER_SOURCES
from torchbc.sensors import GOAL_FRAMES

# The paper reports the data it learned from, not its source runs: |I| + |S| behaviours per source.
PAPER_DATA_SIZES = {"complex": 20_649, "simple_forest": 3_836, "simple_open_forest": 2_211}
SIZE_STEP = 500  # a training to a data size grows by this many source runs until it gets there
TARGETS = tuple(PAPER_SOURCES)


def first_runs(size: int) -> int:
    """The fewest runs, in steps of SIZE_STEP, that could give `size` behaviours (a run adds at most 2: its I and S)."""
    return SIZE_STEP * -(-size // (2 * SIZE_STEP))


def _train_to_size(train_main, folder: str, fresh: list[str], size: int, args, used: bool) -> None:
    """Train `folder` until |I| + |S| >= `size`: the smallest multiple of SIZE_STEP runs that gets there.

    Each round extends the finished training by SIZE_STEP runs (`--resume --runs R`; the first runs
    are unchanged), so the result is the same however often the command was stopped. A training
    that evaluations already used (`used`) is never extended: that would change the BCs they ran with.
    """
    runs = first_runs(size)
    while True:
        have = _finished_size(folder, "runs")
        if have is not None:
            got = _finished_size(folder, "size_I") + _finished_size(folder, "size_S")
            if got >= size:
                return
            if used:
                print(f"{folder}: kept as it is at |I|+|S| = {got} < {size} (evaluations used it)", file=sys.stderr)
                return
            runs = max(runs, have + SIZE_STEP)
        elif os.path.isfile(os.path.join(folder, "config.toml")):
            _step(train_main, folder, fresh, args)  # finish the round that was stopped, at its own --runs
            continue
        _step(train_main, folder, [*fresh, "--runs", str(runs)], args, extend=("--runs", runs))


def _finished_size(folder: str, key: str) -> "int | None":
    """`key` ("tasks", "runs") of a finished step's summary.json, or None if it is not finished."""
    import json

    try:
        with open(os.path.join(folder, "summary.json"), encoding="utf-8") as f:
            return int(json.load(f)[key])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):
        raise UsageError(f"{folder!r}: summary.json is unreadable; remove the folder to redo that step") from None


def _step(main, folder: str, fresh: list[str], args, extend: "tuple[str, int] | None" = None) -> None:
    """Run one train/evaluate step: skip it if finished, resume it if started, else start it.

    extend: ("--tasks", N) for an evaluation: a finished one with fewer tasks is extended to N
    (test task i is always the same, so nothing is redone). Trainings are never extended here:
    new runs would change the BCs that finished evaluations used.
    """
    if os.path.isfile(os.path.join(folder, "summary.json")):
        if extend is None:
            if "--runs" in fresh and _finished_size(folder, "runs") != int(fresh[fresh.index("--runs") + 1]):
                print(f"{folder}: kept as it is (extending a training would change its BCs)", file=sys.stderr)
            return
        if _finished_size(folder, extend[0].lstrip("-")) >= extend[1]:
            return
    resume = os.path.isfile(os.path.join(folder, "config.toml"))
    argv = ["--out", folder, "--resume"] if resume else [*fresh, "--out", folder]
    argv += [extend[0], str(extend[1])] if extend and resume else []
    argv += ["--quiet"] if args.quiet else []
    argv += ["--threads", str(args.threads)] if args.threads else []
    argv += ["--workers", str(args.workers)] if getattr(args, "workers", None) else []
    argv += ["--ray", args.ray] if args.ray else []
    code = main(argv)
    if code != 0:
        raise UsageError(f"step {folder!r} failed (exit status {code}); fix the cause above and run the command again")


def run(args) -> int:
    from torchbc.cli.evaluate import main as evaluate_main
    from torchbc.cli.train import main as train_main
    from torchbc.experiment.report import combine

    os.makedirs(args.out, exist_ok=True)
    targets = args.targets.split(",") if args.targets else list(TARGETS)
    for t in targets:
        if t not in PAPER_SOURCES:
            raise UsageError(f"unknown target {t!r}; allowed: {', '.join(TARGETS)}")
    sources = sorted({s for t in targets for s in PAPER_SOURCES[t]}, key=list(PAPER_DATA_SIZES).index)
    dnn = []  # the DNN and sensor settings every step starts with (a resumed step keeps its own)
    for flag, value in (
        ("--init-weight", args.init_weight),
        ("--mutation-order", args.mutation_order),
        ("--goal-frame", args.goal_frame),
    ):
        dnn += [flag, str(value)] if value is not None else []
    if args.hidden_bias is not None:
        dnn += ["--hidden-bias" if args.hidden_bias else "--no-hidden-bias"]
    bcs = {}
    for src in sources:
        bcs[src] = os.path.join(args.out, f"train_{src}")
        fresh = ["--source", src, "--device", args.device, *dnn]
        if args.train_runs:
            check_int_range("--train-runs", args.train_runs, 1, None)
            _step(train_main, bcs[src], [*fresh, "--runs", str(args.train_runs)], args)
        else:
            used = any(
                os.path.isfile(os.path.join(args.out, t, "config.toml")) for t in TARGETS if src in PAPER_SOURCES[t]
            )
            _train_to_size(train_main, bcs[src], fresh, PAPER_DATA_SIZES[src], args, used)
    folders = []
    for t in targets:
        folder = os.path.join(args.out, t)
        fresh = [
            "--target",
            t,
            "--bcs",
            *[bcs[s] for s in PAPER_SOURCES[t]],
            "--pairing",
            "paper",
            "--tasks",
            str(args.tasks),
            "--device",
            args.device,
            *dnn,
        ]
        if args.max_evals:
            fresh += ["--max-evals", str(args.max_evals)]
        _step(evaluate_main, folder, fresh, args, extend=("--tasks", args.tasks))
        folders.append(folder)
    combine(folders, args.out)
    print(open(os.path.join(args.out, "table.md"), encoding="utf-8").read(), end="")
    return 0


def build_parser() -> Parser:
    p = Parser(prog="torchbc paper", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("run", help="train on the sources and evaluate the six targets")
    r.add_argument(
        "--tasks",
        type=int,
        default=200,
        help="test tasks per target (the paper used 5,000; default 200); run again with more to extend",
    )
    r.add_argument(
        "--train-runs",
        type=int,
        help="source runs per source; default: train each until it holds the paper's data, |I| + |S| >= "
        + ", ".join(f"{n:,} ({s})" for s, n in PAPER_DATA_SIZES.items())
        + f", in steps of {SIZE_STEP} runs",
    )
    r.add_argument("--targets", help="comma-separated subset of the six targets (default all)")
    r.add_argument("--max-evals", type=int, help="evaluation budget per test run (default 10,000)")
    r.add_argument("--out", default="runs/paper", help="experiment folder (default runs/paper); rerun to continue")
    r.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:N")
    r.add_argument("--init-weight", type=float, help="DNN initial weight range [-W, W] (see torchbc train --help)")
    r.add_argument("--mutation-order", choices=("weights_first", "structure_first"), help="see torchbc train --help")
    r.add_argument(
        "--hidden-bias", action=argparse.BooleanOptionalAction, help="bias on new neurons (see torchbc train --help)"
    )
    r.add_argument("--goal-frame", choices=GOAL_FRAMES, help="egocentric or compass goal sensors (see torchbc train)")
    r.add_argument("--threads", type=int, help="CPU threads for torch (see torchbc train --help)")
    r.add_argument(
        "--workers", type=int, help="worker processes of every step (default: every core; see torchbc train --help)"
    )
    r.add_argument(
        "--ray", metavar="auto|local|ADDRESS|none", help="run every step's shards on Ray (see torchbc train --help)"
    )
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    c = sub.add_parser("combine", help="combine finished single-target evaluations into one figure and table")
    c.add_argument("--out", required=True, help="folder for figure6.png, table.md, table.csv, curves.csv, summary.json")
    c.add_argument("folders", nargs="+", help="`torchbc evaluate` output folders, one per target")
    m = sub.add_parser("relocate", help="after moving an experiment folder, rewrite the BC paths it recorded")
    m.add_argument("folder", help="the experiment folder in its new place (written as its BC paths will read)")
    m.add_argument("--from", dest="old", required=True, help="the folder's old path, as its files name it")
    return p


def _main(argv: "list[str] | None") -> int:
    args = build_parser().parse_args(argv)
    if args.command == "run":
        check_int_range("--tasks", args.tasks, 1, None)
        return run(args)
    if args.command == "relocate":
        from torchbc.experiment.relocate import relocate

        changed = relocate(args.folder, args.old, args.folder)
        print(f"{args.folder}: {len(changed)} files name {os.path.normpath(args.folder)} instead of {args.old}")
        return 0
    from torchbc.experiment.report import combine

    os.makedirs(args.out, exist_ok=True)
    combine(args.folders, args.out)
    print(open(os.path.join(args.out, "table.md"), encoding="utf-8").read(), end="")
    return 0


def main(argv: "list[str] | None" = None) -> int:
    return run_main(lambda: _main(argv))
