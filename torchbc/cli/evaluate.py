"""`python evaluate.py`: every method on held-out test tasks, and the Figure 6 curves (design §8).

Each method (objective search, novelty search with a hand-made, generic or
learned BC) runs once on each of the same N test tasks, drawn from the test seed
range, which never overlaps the training range. Results per task, percent-solved
curves with standard errors, paired significance tests, figures and TensorBoard
logs go to --out. Progress is checkpointed after each batch of runs; `--resume`
finishes an interrupted evaluation with the same results.
"""

from __future__ import annotations

from typing import Any

from torchbc.cli import common
from torchbc.cli.maze import parse_seed_range
from torchbc.errors import UsageError
from torchbc.experiment import evaluate
from torchbc.experiment.methods import method_names
from torchbc.experiment.resources import estimate
from torchbc.experiment.settings import EvalConfig
from torchbc.experiment.tasks import TEST
from torchbc.maze import DOMAINS


def build_parser() -> common.Parser:
    p = common.Parser(
        prog="evaluate.py",
        description=__doc__.split("\n\n")[0],
        epilog="Outputs in --out (one target): curves.csv, per_task.csv, summary.json, figure6_<target>.png, tb/, "
        "config.toml. Several targets: one such folder per target, plus figure6.png, table.md, table.csv, curves.csv "
        "and summary.json over all. Methods: " + ", ".join(method_names()) + ". Domains: " + ", ".join(DOMAINS) + ".",
    )
    common.add_setting(
        p, "--target", EvalConfig, "targets", "target domain(s) (default: the config's targets, else simple_open)"
    )
    common.add_setting(
        p,
        "--bcs",
        EvalConfig,
        "bcs",
        "train.py output folder(s) holding learned BCs (default: the finished ones among runs/train_<source> "
        "for the paper's sources of each target, the folders train.py --source writes by default)",
        metavar="DIR",
    )
    common.add_setting(
        p,
        "--methods",
        EvalConfig,
        "methods",
        "methods, space- or comma-separated (default: all that the given BCs allow)",
    )
    p.add_argument("--tasks", type=int, help="run on the first N test tasks (default 100; the paper used 5,000)")
    p.add_argument(
        "--test-seeds",
        metavar="A:B",
        help="run on test tasks A to B-1 of the test range (which holds "
        f"{len(TEST):,} tasks), so separate experiments can use separate tasks",
    )
    common.add_setting(
        p,
        "--pairing",
        EvalConfig,
        "pairing",
        "which BC folders serve a target: every one whose sensors fit "
        "(compatible, the default) or only the target's sources in design §8 (paper)",
        choices=("compatible", "paper"),
    )
    common.add_setting(
        p, "--max-evals", EvalConfig, "search.max_evals", "evaluation budget per run (default 10,000)", type=int
    )
    common.add_setting(
        p, "--seed", EvalConfig, "seed", "experiment seed: each run's random stream comes from (seed, task seed)"
    )
    common.add_setting(
        p,
        "--batch-runs",
        EvalConfig,
        "batch_runs",
        "runs searched together; a checkpoint follows each batch (default 64)",
    )
    common.add_run_flags(
        p, EvalConfig, out="runs/evaluate_<target>; runs/evaluate for several targets", what="evaluation"
    )
    return p


def task_overrides(args: Any) -> dict:
    """`--tasks N` or `--test-seeds A:B` as the settings `tasks` and `first_test`."""
    if args.test_seeds is None:
        return {"tasks": args.tasks}
    if args.tasks is not None:
        raise UsageError("give --tasks N or --test-seeds A:B, not both")
    r = parse_seed_range(args.test_seeds, "--test-seeds")
    if r.stop > len(TEST):
        raise UsageError(
            f"--test-seeds {args.test_seeds!r} goes past the test range; allowed: A:B with B <= {len(TEST)}"
        )
    return {"tasks": len(r), "first_test": r.start}


def _main(argv: "list[str] | None") -> int:
    from dataclasses import replace

    from torchbc.experiment.config import load_config
    from torchbc.experiment.methods import get_method

    args = build_parser().parse_args(argv)
    overrides = {**common.setting_overrides(args), **task_overrides(args)}
    if args.out is None:  # runs/evaluate_<target> of the targets the flags and config give
        args.out = evaluate.default_out(load_config(EvalConfig, args.config, overrides).targets)
    cfg = common.resolve_settings(EvalConfig, args, overrides, evaluate.NOT_RESULTS, evaluate.CONFIG)
    common.apply_threads(args.threads)
    notice = ""
    if not cfg.bcs and not args.resume and (not cfg.methods or any(get_method(m).learner for m in cfg.methods)):
        # no --bcs: the train.py folders of the paper's sources, where they exist (saved in the
        # config, so a resume keeps them)
        folders, notice = evaluate.find_trained_bcs(cfg)
        cfg = replace(cfg, bcs=tuple(f.path for f in folders))
    else:
        folders = [evaluate.load_bc_folder(p) for p in cfg.bcs]
    plans = {t: evaluate.plan_methods(cfg, t, folders) for t in cfg.targets}
    need = estimate(cfg.targets, cfg.search, cfg.batch_runs, cfg.tasks)
    return common.run_with_executor(
        cfg.ray,
        args.device,
        need,
        lambda executor: evaluate.run_evaluation(
            cfg, plans, args.out, executor, resume=args.resume, quiet=args.quiet, notice=notice
        ),
        workers=args.workers,
    )


def main(argv: "list[str] | None" = None) -> int:
    return common.run_main(lambda: _main(argv))


if __name__ == "__main__":
    from torchbc.cli.common import script_exit

    script_exit(main())
