"""The head to head of issue 32 in one resumable command (docs/beyond.md):

    torchbc beyond run --tasks 1000 --out results/beyond

trains on the paper's sources with lineages (I2S, XS, the schedule and the stepping-stone
learner, `--train-runs` source runs each), then evaluates ns_spirit, ns_spirit_i2s,
ns_spirit_schedule and ns_spirit_stepping on the same test tasks of every target (paired),
into <out>/<target>/, and combines them (figure6.png, table.md, and head_to_head.md: McNemar
against ns_spirit_i2s and ns_spirit, Holm-corrected across the targets; by_budget.md: percent solved
within 500, 1,000, 2,500 and 5,000 evaluations and the full budget). Every step is a train.py /
evaluate.py run in its own folder: run the command again and it continues where it stopped;
with a larger --tasks it extends the finished evaluations.
"""

from __future__ import annotations

import os

from torchbc.cli.common import Parser, run_main
from torchbc.cli.paper import TARGETS, _step
from torchbc.errors import UsageError, check_int_range


def run(args) -> int:
    from torchbc.analysis.beyond import BUDGETS, by_budget, head_to_head, markdown
    from torchbc.cli.evaluate import main as evaluate_main
    from torchbc.cli.train import main as train_main
    from torchbc.core.search import SearchConfig
    from torchbc.experiment.beyond import plan
    from torchbc.experiment.report import combine
    from torchbc.fileio import write_atomic

    targets = tuple(args.targets.split(",")) if args.targets else TARGETS
    for t in targets:
        if t not in TARGETS:
            raise UsageError(f"unknown target {t!r}; allowed: {', '.join(TARGETS)}")
    check_int_range("--tasks", args.tasks, 1, None)
    check_int_range("--train-runs", args.train_runs, 1, None)
    os.makedirs(args.out, exist_ok=True)
    extra = ("--device", args.device)
    folders = []
    for step in plan(args.out, targets, args.tasks, args.train_runs, args.max_evals, extra):
        if step.kind == "train":
            _step(train_main, step.folder, list(step.argv), args)
        else:
            _step(evaluate_main, step.folder, list(step.argv), args, extend=("--tasks", args.tasks))
            folders.append(step.folder)
    combine(folders, args.out)
    by_target = {os.path.basename(f): f for f in folders}
    text = markdown(head_to_head(by_target))
    write_atomic(os.path.join(args.out, "head_to_head.md"), lambda f: f.write(text))
    full = args.max_evals or SearchConfig().max_evals
    table = by_budget(by_target, tuple(b for b in BUDGETS if b < full) + (full,))
    write_atomic(os.path.join(args.out, "by_budget.md"), lambda f: f.write(table))
    print(open(os.path.join(args.out, "table.md"), encoding="utf-8").read(), end="")
    print(text, end="")
    return 0


def build_parser() -> Parser:
    from torchbc.experiment.beyond import TRAIN_RUNS

    p = Parser(prog="torchbc beyond", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("run", help="train with lineages on the sources and evaluate the head to head on the targets")
    r.add_argument("--tasks", type=int, default=1000, help="test tasks per target (default 1,000); more extends")
    r.add_argument("--train-runs", type=int, default=TRAIN_RUNS, help=f"source runs per source (default {TRAIN_RUNS})")
    r.add_argument("--targets", help="comma-separated subset of the six targets (default all)")
    r.add_argument("--max-evals", type=int, help="evaluation budget per test run (default 10,000)")
    r.add_argument("--out", default="results/beyond", help="experiment folder (default results/beyond)")
    r.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:N")
    r.add_argument("--threads", type=int, help="CPU threads for torch (see torchbc train --help)")
    r.add_argument("--workers", type=int, help="worker processes of every step (default: every core)")
    r.add_argument("--ray", metavar="auto|local|ADDRESS|none", help="run every step's shards on Ray")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def _main(argv: "list[str] | None") -> int:
    return run(build_parser().parse_args(argv))


def main(argv: "list[str] | None" = None) -> int:
    return run_main(lambda: _main(argv))
